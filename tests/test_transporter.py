"""The Transporter keypoint autoencoder (the keypoint paper's baseline): keypoints follow what moves."""

import numpy as np
import pytest
import torch

from vismpc.errors import ConfigError
from vismpc.methods.transporter.model import Transporter, TransporterConfig, gaussian_maps, transporter_loss


def blob_video(n: int, rng: np.random.Generator, size: int = 32) -> tuple[torch.Tensor, np.ndarray]:
    """n frames `[n,3,size,size]`: a bright 5x5 blob at random positions on a fixed textured background."""
    bg = np.random.default_rng(0).uniform(0.1, 0.3, (3, size, size)).astype(np.float32)
    centres = rng.integers(4, size - 4, (n, 2))
    frames = np.repeat(bg[None], n, 0)
    for i, (r, c) in enumerate(centres):
        frames[i, :, r - 2:r + 3, c - 2:c + 3] = [[[0.95]], [[0.9]], [[0.2]]]
    return torch.from_numpy(frames), centres


def test_gaussian_maps_peak_at_the_keypoint():
    maps = gaussian_maps(torch.tensor([[[2.0, 5.0]]]), 8, 8, 0.1)
    assert maps.shape == (1, 1, 8, 8) and maps[0, 0, 2, 5] == 1.0 and maps[0, 0].argmax() == 2 * 8 + 5


def test_a_tiny_transporter_puts_its_keypoint_on_the_moving_blob():
    torch.manual_seed(0)
    cfg = TransporterConfig(height=32, width=32, keypoints=1, channels=(8, 16, 16), sigma=0.1)
    net = Transporter(cfg)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    rng = np.random.default_rng(0)
    first = None
    for _ in range(300):
        source, _ = blob_video(16, rng)
        target, _ = blob_video(16, rng)
        loss = transporter_loss(net, source, target)
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.5 * first
    net.eval()
    frames, centres = blob_video(64, np.random.default_rng(1))
    with torch.no_grad():
        kp = net.keypoints(frames)[:, 0].numpy() * 31  # [64,2] pixels
    offset = kp - centres  # an unsupervised keypoint sits at some fixed place on the object, not its centre
    assert np.linalg.norm(offset.mean(0)) < 5.0  # on or beside the 5x5 blob
    spread = np.median(np.linalg.norm(offset - offset.mean(0), axis=1))
    assert spread < 2.0, spread  # ... and the same place wherever the blob is
    assert np.corrcoef(kp[:, 0], centres[:, 0])[0, 1] > 0.9 and np.corrcoef(kp[:, 1], centres[:, 1])[0, 1] > 0.9


def test_transporter_config_checks():
    with pytest.raises(ConfigError, match="multiples of 4"):
        TransporterConfig(height=30, width=32)
    with pytest.raises(ConfigError, match="keypoints >= 1"):
        TransporterConfig(keypoints=0)
