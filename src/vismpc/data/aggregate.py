"""Data aggregation: the controller's own closed-loop episodes added to a copy of a dataset.

A video model trained on random-policy data is judged by the planner on the action sequences the
planner picks, and those are where it is wrong most (in the gripper scene CEM's plans are
mispredicted by ~7 px, `benchmarks/diagnose/grasp_diagnosis.py`). Recording the planner's episodes as
dataset episodes and fine-tuning on the mix (DAgger, Ross et al. 2011; not in the Visual Foresight
paper, which collects more random data instead) trains the model where the planner goes.

`vismpc.control.StoreRecorder` keeps a closed-loop episode as the store keeps it; `aggregate` copies
a store once and appends such episodes to the copy, resumably.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import zarr

from vismpc.data.store import EpisodeStore
from vismpc.data.windows import ORIGINAL_EPISODES, original_episodes
from vismpc.errors import DatasetError


def aggregate(base: str | Path, out: str | Path, episodes: Iterable[tuple[int, dict]]) -> EpisodeStore:
    """Appends `episodes` ((seed, arrays) each, e.g. `vismpc.control.StoreRecorder.episode`s) to
    `out`, first made as a copy of the store `base` (copied into a hidden sibling and renamed, so
    `out` is never half a copy; the copy records `ORIGINAL_EPISODES`, the original data's episode
    count, so every model's held-out episodes stay the original's and the appended ones train:
    `vismpc.data.windows.split_episodes`).
    An episode with a non-finite number is refused (DatasetError) before anything of it is written;
    each append is durable when it returns. Returns `out` opened for appending; resuming is the
    caller's (skip the episodes `out` already holds)."""
    base, out = Path(base), Path(out)
    source = EpisodeStore.open(base)
    if not out.exists():
        building = out.with_name(f".{out.name}.copying-{os.getpid()}")
        shutil.rmtree(building, ignore_errors=True)
        shutil.copytree(base, building)
        group = zarr.open_group(str(building), mode="r+", zarr_format=3)
        # the held-out split stays the original data's: appended episodes train (data.windows.split_episodes)
        first = original_episodes(source)
        group.attrs[ORIGINAL_EPISODES] = source.n_episodes if first is None else first
        os.rename(building, out)
    store = EpisodeStore.open(out, mode="a")
    length, base_length = store.attrs["episode_length"], source.attrs["episode_length"]
    if store.n_episodes < source.n_episodes or length != base_length:
        raise DatasetError(f"{out}: not an aggregate of {base} ({store.n_episodes} episodes of {length} frames; "
                           f"the base: {source.n_episodes} of {base_length})")
    for seed, arrays in episodes:
        bad = [k for k, v in arrays.items() if np.issubdtype(np.asarray(v).dtype, np.floating)
               and not np.isfinite(v).all()]
        if bad:
            raise DatasetError(f"episode of seed {seed}: {', '.join(bad)} hold NaN or inf; not added to {out}")
        store.append(arrays, seed=seed)
    return store
