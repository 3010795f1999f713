"""Dataset views every method shares: the one train / held-out episode rule, image resizing and
sequence windows over a store's flattened per-step arrays (`vismpc.data.store`).

The held-out rule (`split_episodes`): the **last** `val_fraction` of a dataset's episodes (at least
one) are held out and the others train; of an aggregate (`vismpc.data.aggregate`, which records
`ORIGINAL_EPISODES`, the original data's episode count) only the original's episodes are held out,
so the episodes appended to it always train. Why the last episodes and not a seeded permutation:
the held-out set depends on the dataset alone, not on a training seed (a seed sweep compares its
models on the same episodes, and a checkpoint's held-out windows can be rebuilt from its dataset
without knowing the seed it trained with); episodes are collected with independent consecutive
seeds, so the last ones are as random a sample as any; an appended episode never moves an episode
from training into the held-out set; and it is the rule the committed video, registration and
Transporter checkpoints were trained with, whose held-out figures (foresight, prediction error,
registration error) are recomputed from their datasets at evaluation time.

Shapes: `E` episodes, `N` steps, `W` windows, `T` frames per window.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

ORIGINAL_EPISODES = "split_episodes"  # store attribute: an aggregate's original episode count


def original_episodes(store) -> int | None:
    """The episode count of the data an aggregate was made from (None: not an aggregate)."""
    first = store.attrs.get(ORIGINAL_EPISODES)
    return None if first is None else int(first)


def split_episodes(episode_ends, val_fraction: float, first: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(train, held-out) episode indices `[E_train]`, `[E_val]` (ascending) of a store with
    `episode_ends [E]`: the last `max(1, round(val_fraction * n))` of the first `n = first`
    episodes (default all) are held out and every other episode trains, appended ones included.
    At least one of the original's episodes always trains (a one-episode original: nothing is held
    out), and nothing is held out when `val_fraction <= 0` or the store has one episode."""
    e = len(np.asarray(episode_ends))
    n = e if first is None else min(max(int(first), 1), e)
    split = max(1, n - max(1, int(round(val_fraction * n)))) if val_fraction > 0 and e > 1 else n
    return np.r_[0:split, n:e].astype(np.int64), np.arange(split, n, dtype=np.int64)


def split_store(store, val_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """`split_episodes` of an `EpisodeStore` (an aggregate's appended episodes train)."""
    return split_episodes(store.episode_ends, val_fraction, original_episodes(store))


def episode_bounds(episode_ends, episodes: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(first step `[E']`, exclusive end `[E']`) of the `episodes` (indices; default all)."""
    ends = np.asarray(episode_ends, dtype=np.int64)
    starts = np.concatenate([[0], ends[:-1]]).astype(np.int64)
    if episodes is None:
        return starts, ends
    keep = np.asarray(episodes, dtype=np.int64)
    return starts[keep], ends[keep]


def window_starts(episode_ends, length: int, episodes: np.ndarray | None = None) -> np.ndarray:
    """First frames `[W]` of every window of `length` frames inside one episode, episode by episode.

    A window s..s+length-1 uses the actions at frames < s+length-1, so the last frame of an
    episode (a zero action that was never executed) is at most a target, never an input action.
    `episodes` restricts to those episode indices.
    """
    starts, ends = episode_bounds(episode_ends, episodes)
    out = [np.arange(s, e - length + 1, dtype=np.int64) for s, e in zip(starts, ends, strict=True)]
    return np.concatenate(out) if out else np.zeros(0, dtype=np.int64)


def window_index(starts, length: int, device: torch.device | str | None = None) -> Tensor:
    """Step indices `[W,T]` (T = length) of the windows starting at `starts [W]`, to index per-step arrays."""
    return torch.as_tensor(np.asarray(starts), dtype=torch.long, device=device)[:, None] + \
        torch.arange(length, device=device)


def resize_images(rgb: Tensor, height: int, width: int) -> Tensor:
    """uint8 `[N,H,W,3]` -> uint8 `[N,3,height,width]` (area averaging when shrinking), in chunks."""
    out = []
    for chunk in rgb.split(2048):
        x = chunk.permute(0, 3, 1, 2).float()
        if x.shape[-2:] != (height, width):
            x = F.interpolate(x, size=(height, width), mode="area")
        out.append(x.round().clamp(0, 255).to(torch.uint8))
    return torch.cat(out)
