"""The dataset views every method shares (`vismpc.data.windows`): the one held-out rule, windows, resizing."""

import ast
from pathlib import Path

import numpy as np
import torch

from vismpc.data.windows import episode_bounds, resize_images, split_episodes, window_index, window_starts

SRC = Path(__file__).resolve().parents[1] / "src" / "vismpc"


def test_the_last_fraction_of_episodes_is_held_out():
    ends = np.arange(1, 11) * 3  # 10 episodes
    train, val = split_episodes(ends, 0.1)
    assert val.tolist() == [9] and train.tolist() == list(range(9))
    assert split_episodes(ends, 0.25)[1].tolist() == [8, 9]  # round(2.5) = 2
    assert split_episodes(ends, 0.01)[1].tolist() == [9]  # at least one
    assert split_episodes(ends, 0.0)[1].tolist() == []  # none asked for
    assert split_episodes(ends, 0.95)[0].tolist() == [0]  # at least one trains
    assert split_episodes(ends[:1], 0.5)[1].tolist() == []  # one episode: nothing held out
    assert split_episodes(ends, 0.5, first=1)[0].tolist() == list(range(10))  # a one-episode original
    assert all(x.dtype == np.int64 for x in split_episodes(ends, 0.1))


def test_windows_stay_inside_their_episode():
    ends = np.array([5, 9, 10])
    assert window_starts(ends, 3).tolist() == [0, 1, 2, 5, 6]  # the one-frame episode has none
    assert window_starts(ends, 3, np.array([1])).tolist() == [5, 6]
    assert window_starts(ends, 3, np.zeros(0, np.int64)).tolist() == []
    starts, stops = episode_bounds(ends, np.array([0, 2]))
    assert starts.tolist() == [0, 9] and stops.tolist() == [5, 10]
    assert window_index(np.array([5, 6]), 3).tolist() == [[5, 6, 7], [6, 7, 8]]


def test_resize_area_averages_and_keeps_uint8():
    rgb = torch.zeros(1, 4, 4, 3, dtype=torch.uint8)
    rgb[0, :2, :2] = 200  # the top-left 2x2 block
    out = resize_images(rgb, 2, 2)
    assert out.dtype == torch.uint8 and out.shape == (1, 3, 2, 2)
    assert out[0, 0].tolist() == [[200, 0], [0, 0]]
    assert resize_images(rgb, 4, 4).permute(0, 2, 3, 1).equal(rgb)  # the same size: untouched


def _imports(path: Path) -> set[str]:
    """Every module `path` imports, at its top or inside functions."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return out


def test_no_method_imports_another_method_for_data_views_and_the_video_model_has_no_cycle():
    names = {"resize_images", "split_episodes", "window_starts", "split_store"}
    for path in (SRC / "methods").rglob("*.py"):
        family = path.relative_to(SRC / "methods").parts[0]
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and names & {a.name for a in node.names}:
                assert node.module == "vismpc.data.windows" or (
                    node.module.startswith(f"vismpc.methods.{family}")), (path, node.module)
    data = {p.name: _imports(p) for p in (SRC / "data").glob("*.py")}
    assert not any(m.startswith("vismpc.methods") for ms in data.values() for m in ms)
    video = SRC / "methods" / "video"
    assert "vismpc.methods.video.foresight" not in _imports(video / "model.py")
    assert "vismpc.methods.video.model" not in _imports(video / "foresight_metric.py")
