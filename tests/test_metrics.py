"""PSNR known answers and SSIM against scikit-image's reference implementation."""

import numpy as np
import pytest
import torch

from vismpc.errors import ConfigError
from vismpc.metrics import SSIM_WINDOW, psnr, ssim

skm = pytest.importorskip("skimage.metrics")


def ref_ssim(x: torch.Tensor, y: torch.Tensor) -> float:
    """skimage's Wang et al. settings on one image `[C,h,w]` (float64)."""
    a, b = x.double().numpy(), y.double().numpy()
    return float(skm.structural_similarity(a, b, gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                                           data_range=1.0, channel_axis=0))


def scene(c: int, h: int, w: int, rng: np.random.Generator) -> torch.Tensor:
    """A natural-ish synthetic image `[c,h,w]` in [0,1]: shaded background, a disc, a box, a stripe."""
    rr, cc = np.mgrid[0:h, 0:w] / max(h, w)
    img = np.empty((c, h, w))
    for k in range(c):
        im = 0.3 + 0.2 * rr + 0.1 * k * cc
        cy, cx, rad = rng.uniform(0.3, 0.7), rng.uniform(0.3, 0.7), rng.uniform(0.1, 0.25)
        im[(rr - cy) ** 2 + (cc - cx) ** 2 < rad**2] = rng.uniform(0.6, 1.0)
        im[int(0.1 * h):int(0.4 * h), int(0.6 * w):int(0.9 * w)] = rng.uniform(0.0, 0.2)
        im[:, int(0.2 * w):int(0.25 * w) + 1] = 0.5 + 0.4 * np.sin(20 * rr[:, :1])
        img[k] = im
    return torch.from_numpy(img.clip(0, 1))


def blur(x: torch.Tensor) -> torch.Tensor:
    """A 3x3 box blur `[c,h,w]` (replicate border)."""
    p = torch.nn.functional.pad(x[None], (1, 1, 1, 1), mode="replicate")
    return torch.nn.functional.avg_pool2d(p, 3, stride=1)[0]


def checkerboard(c: int, h: int, w: int, cell: int, shift: int = 0) -> torch.Tensor:
    r, q = torch.meshgrid(torch.arange(h), torch.arange(w + shift), indexing="ij")
    board = (((r // cell) + (q // cell)) % 2).double()[:, shift:]
    return board.expand(c, h, w).clone()


SIZES = [(16, 16), (32, 48), (64, 64), (11, 11), (11, 20)]


def pairs(c: int, h: int, w: int):
    """Named (pred, target) pairs `[c,h,w]` float64 covering random and structured content."""
    rng = np.random.default_rng(1000 * c + h + w)
    gen = torch.Generator().manual_seed(int(rng.integers(1 << 30)))
    rand = lambda: torch.rand(c, h, w, generator=gen, dtype=torch.float64)  # noqa: E731
    s = scene(c, h, w, rng)
    noisy = (blur(s) + 0.05 * torch.randn(c, h, w, generator=gen, dtype=torch.float64)).clamp(0, 1)
    grad_r = torch.linspace(0, 1, h, dtype=torch.float64)[:, None].expand(c, h, w).clone()
    grad_c = torch.linspace(1, 0, w, dtype=torch.float64)[None, :].expand(c, h, w).clone()
    return {
        "random": (rand(), rand()),
        "random_vs_close": (lambda a: (a, (a + 0.1 * rand()).clamp(0, 1)))(rand()),
        "gradients": (grad_r, grad_c),
        "gradient_vs_dimmed": (grad_r, 0.7 * grad_r + 0.1),
        "checkerboard_shifted": (checkerboard(c, h, w, 3), checkerboard(c, h, w, 3, shift=1)),
        "checkerboard_vs_noisy": (checkerboard(c, h, w, 4), (checkerboard(c, h, w, 4) + 0.2 * rand()).clamp(0, 1)),
        "scene_blurred_noisy": (s, noisy),
        "scene_vs_constant": (s, torch.full((c, h, w), 0.5, dtype=torch.float64)),
    }


@pytest.mark.parametrize("c", [1, 3])
@pytest.mark.parametrize("h,w", SIZES)
def test_ssim_matches_skimage(c, h, w):
    for name, (x, y) in pairs(c, h, w).items():
        want = ref_ssim(x, y)
        got64 = float(ssim(x, y))
        got32 = float(ssim(x.float(), y.float()))
        assert got64 == pytest.approx(want, abs=1e-6), name
        assert got32 == pytest.approx(want, abs=1e-3), name


def test_ssim_batched_shapes_match_per_image():
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(2, 3, 3, 16, 20, generator=gen)
    y = (x + 0.2 * torch.rand(x.shape, generator=gen)).clamp(0, 1)
    s = ssim(x, y)
    assert s.shape == (2, 3) and s.dtype == torch.float32
    for i in range(2):
        for j in range(3):
            assert float(s[i, j]) == pytest.approx(ref_ssim(x[i, j], y[i, j]), abs=1e-3)
    assert ssim(x[0, 0], y[0, 0]).shape == ()
    assert psnr(x, y).shape == (2, 3) and psnr(x[0, 0], y[0, 0]).shape == ()


def test_ssim_identical_is_one_and_bounds():
    x = torch.rand(4, 3, 16, 16, generator=torch.Generator().manual_seed(1))
    assert torch.allclose(ssim(x, x), torch.ones(4), atol=1e-6)
    flat = torch.full((1, 1, 12, 12), 0.3)
    assert float(ssim(flat, flat)) == pytest.approx(1.0, abs=1e-6)
    s = ssim(x, torch.rand(4, 3, 16, 16, generator=torch.Generator().manual_seed(2)))
    assert torch.all(s < 0.5) and torch.all(s > -1)
    board = checkerboard(1, 16, 16, 2)
    assert float(ssim(board, 1 - board)) < -0.9  # anti-correlated structure


def test_ssim_bf16_is_computed_in_float32():
    x = torch.rand(2, 3, 16, 16, generator=torch.Generator().manual_seed(3))
    y = (x + 0.1 * torch.randn(x.shape, generator=torch.Generator().manual_seed(4))).clamp(0, 1)
    xb, yb = x.bfloat16(), y.bfloat16()
    got = ssim(xb, yb)
    assert got.dtype == torch.float32
    for i in range(2):
        assert float(got[i]) == pytest.approx(ref_ssim(xb[i].float(), yb[i].float()), abs=1e-4)
    assert psnr(xb, yb).dtype == torch.float32


def test_ssim_is_differentiable():
    x = torch.rand(1, 3, 16, 16, generator=torch.Generator().manual_seed(5), requires_grad=True)
    y = torch.rand(1, 3, 16, 16, generator=torch.Generator().manual_seed(6))
    ssim(x, y).sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0


def test_ssim_data_range():
    x = torch.rand(3, 16, 16, generator=torch.Generator().manual_seed(7), dtype=torch.float64)
    y = torch.rand(3, 16, 16, generator=torch.Generator().manual_seed(8), dtype=torch.float64)
    want = skm.structural_similarity((255 * x).numpy(), (255 * y).numpy(), gaussian_weights=True, sigma=1.5,
                                     use_sample_covariance=False, data_range=255.0, channel_axis=0)
    assert float(ssim(255 * x, 255 * y, data_range=255.0)) == pytest.approx(want, abs=1e-6)
    assert float(ssim(255 * x, 255 * y, data_range=255.0)) == pytest.approx(float(ssim(x, y)), abs=1e-6)


def test_ssim_errors():
    assert SSIM_WINDOW == 11
    with pytest.raises(ConfigError, match="at least 11x11"):
        ssim(torch.rand(1, 3, 10, 16), torch.rand(1, 3, 10, 16))
    with pytest.raises(ValueError):  # skimage raises for these too
        skm.structural_similarity(np.zeros((10, 16)), np.zeros((10, 16)), gaussian_weights=True, data_range=1.0)
    with pytest.raises(ConfigError, match="shapes differ"):
        ssim(torch.rand(3, 16, 16), torch.rand(3, 16, 17))
    with pytest.raises(ConfigError, match=r"\[...,C,h,w\]"):
        ssim(torch.rand(16, 16), torch.rand(16, 16))


def test_psnr_known_answers():
    x = torch.rand(2, 3, 8, 8, generator=torch.Generator().manual_seed(9)) * 0.8
    assert torch.allclose(psnr(x, x), torch.full((2,), 100.0))  # mse clamped at 1e-10
    assert torch.allclose(psnr(x, x + 0.1), torch.full((2,), 20.0), atol=1e-3)
    assert torch.allclose(psnr(x, x - 0.01), torch.full((2,), 40.0), atol=1e-2)
    assert torch.allclose(psnr(255 * x, 255 * x + 25.5, peak=255.0), torch.full((2,), 20.0), atol=1e-3)
    zeros, half = torch.zeros(1, 1, 4, 4), torch.full((1, 1, 4, 4), 0.5)
    assert float(psnr(zeros, half)) == pytest.approx(10 * np.log10(4.0), abs=1e-5)
