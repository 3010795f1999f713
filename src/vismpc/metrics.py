"""Image-quality metrics for video prediction: PSNR and SSIM of images `[...,C,h,w]` -> `[...]`;
`mean_std`, how every benchmark reports a set of figures; and `ridge_r2`, the held-out R² of a
linear probe (what a learnt latent carries of a ground-truth quantity).

Both are pure, differentiable torch functions, batched over any leading dims, and compute in
float32 (float64 if given float64) whatever the input dtype, so bf16 predictions are scored exactly.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from vismpc.errors import ConfigError

__all__ = ["SSIM_WINDOW", "mean_std", "psnr", "ridge_r2", "ssim"]

SSIM_SIGMA = 1.5
SSIM_RADIUS = int(3.5 * SSIM_SIGMA + 0.5)  # skimage: truncate=3.5 -> radius 5
SSIM_WINDOW = 2 * SSIM_RADIUS + 1  # 11, as in Wang et al. 2004


def _work_dtype(*xs: Tensor) -> torch.dtype:
    return torch.float64 if any(x.dtype == torch.float64 for x in xs) else torch.float32


def _check(pred: Tensor, target: Tensor, name: str) -> None:
    if pred.shape != target.shape:
        raise ConfigError(f"{name}: pred and target shapes differ: {tuple(pred.shape)} vs {tuple(target.shape)}")
    if pred.ndim < 3:
        raise ConfigError(f"{name}: images must be [...,C,h,w], got shape {tuple(pred.shape)}")


def psnr(pred: Tensor, target: Tensor, peak: float = 1.0) -> Tensor:
    """Peak signal-to-noise ratio in dB of images `[...,C,h,w]` (float in [0,`peak`]): `[...]`.

    `10 log10(peak^2 / mse)` with the mean squared error over C,h,w clamped at 1e-10 (so identical
    images give 100 dB at peak 1 instead of infinity).
    """
    _check(pred, target, "psnr")
    dt = _work_dtype(pred, target)
    mse = ((pred.to(dt) - target.to(dt)) ** 2).mean((-3, -2, -1)).clamp_min(1e-10)
    return 20.0 * math.log10(peak) - 10.0 * torch.log10(mse)


def ssim(pred: Tensor, target: Tensor, data_range: float = 1.0) -> Tensor:
    """Mean SSIM (Wang et al. 2004) of images `[...,C,h,w]`: `[...]`, 1 for identical images.

    The standard definition, equal to `skimage.metrics.structural_similarity(x, y,
    gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=data_range,
    channel_axis=...)`: an 11x11 Gaussian window (sigma 1.5, separable, normalised), population
    (co)variances, C1 = (0.01 L)^2, C2 = (0.03 L)^2, the SSIM map averaged over the pixels at least
    5 px from every border (skimage filters with mode 'reflect' and then crops those 5 px, which
    leaves exactly the window positions fully inside the image, so this filters the valid region),
    then averaged over channels. Images smaller than 11x11 raise `ConfigError` (as skimage raises).
    """
    _check(pred, target, "ssim")
    h, w = pred.shape[-2:]
    if h < SSIM_WINDOW or w < SSIM_WINDOW:
        raise ConfigError(f"ssim needs images of at least {SSIM_WINDOW}x{SSIM_WINDOW} px, got {h}x{w}")
    dt = _work_dtype(pred, target)
    lead = pred.shape[:-3]
    x = pred.to(dt).reshape(-1, 1, h, w)  # [N*C,1,h,w]
    y = target.to(dt).reshape(-1, 1, h, w)
    r = torch.arange(-SSIM_RADIUS, SSIM_RADIUS + 1, dtype=dt, device=x.device)
    g = torch.exp(-0.5 * (r / SSIM_SIGMA) ** 2)
    g = g / g.sum()
    z = torch.cat([x, y, x * x, y * y, x * y], dim=1)  # [N*C,5,h,w]
    z = F.conv2d(z, g.view(1, 1, -1, 1).expand(5, 1, -1, 1), groups=5)  # rows, valid
    z = F.conv2d(z, g.view(1, 1, 1, -1).expand(5, 1, 1, -1), groups=5)  # cols, valid
    ux, uy, uxx, uyy, uxy = z.unbind(1)
    vx, vy, vxy = uxx - ux * ux, uyy - uy * uy, uxy - ux * uy
    c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    s = ((2 * ux * uy + c1) * (2 * vxy + c2)) / ((ux * ux + uy * uy + c1) * (vx + vy + c2))  # [N*C,h-10,w-10]
    return s.mean((-2, -1)).reshape(*lead, pred.shape[-3]).mean(-1)


def mean_std(xs) -> list[float]:
    """[mean, std] of a set of figures, rounded to 3 decimals (the benchmarks' JSON form)."""
    import numpy as np

    return [round(float(np.mean(xs)), 3), round(float(np.std(xs)), 3)]


def ridge_r2(x_fit, y_fit, x_test, y_test, alpha: float = 1e-2):
    """Held-out R² `[D]` (numpy) of a ridge regression from features `[N,F]` to targets `[N,D]`, fit on
    (x_fit, y_fit) and scored on (x_test, y_test); features standardised on the fit set, alpha
    relative to its size. 1: the targets are a linear function of the features; <= 0: no better
    than the test set's mean."""
    import numpy as np

    x_fit, y_fit, x_test, y_test = (np.asarray(v, dtype=np.float64) for v in (x_fit, y_fit, x_test, y_test))
    mu, sd = x_fit.mean(0), x_fit.std(0) + 1e-8
    a, b = (x_fit - mu) / sd, (x_test - mu) / sd
    a1, b1 = np.c_[a, np.ones(len(a))], np.c_[b, np.ones(len(b))]
    w = np.linalg.solve(a1.T @ a1 + alpha * len(a) * np.eye(a1.shape[1]), a1.T @ y_fit)
    resid = ((b1 @ w - y_test) ** 2).sum(0)
    return 1.0 - resid / np.maximum(((y_test - y_test.mean(0)) ** 2).sum(0), 1e-12)
