"""A video checkpoint's foresight on its own dataset's held-out episodes (the metric itself, what it
measures and its window classes: `vismpc.methods.video.foresight_metric`, re-exported here).

Import order: `foresight_metric` <- `model` <- this module; nothing imports back up.
"""

from __future__ import annotations

from vismpc.checkpoint import checkpoint_dataset
from vismpc.methods.video.foresight_metric import (
    CLASSES,
    MOVED_M,
    STEPS,
    ForesightWindows,
    describe_foresight,
    foresight_error,
)
from vismpc.methods.video.model import VideoSequences, load_video_model

__all__ = ["CLASSES", "MOVED_M", "STEPS", "ForesightWindows", "checkpoint_foresight", "describe_foresight",
           "foresight_error"]


def checkpoint_foresight(path, device="cpu", per_class: int = 32, seed: int = 0) -> dict:
    """`foresight_error` of a video checkpoint on its own dataset's held-out episodes (the windows
    its training evaluated, for the same `per_class` and `seed`)."""
    model = load_video_model(path, device)
    dataset = checkpoint_dataset(path)
    data = VideoSequences(dataset, model.config)
    windows = ForesightWindows(data, dataset, model.config.camera, model.config.context, per_class, seed)
    return foresight_error(model, data, windows, device)
