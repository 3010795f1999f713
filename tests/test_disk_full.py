"""A full disk in every writer family (issue 44): GIFs, PNGs, safetensors checkpoints and training
state, TensorBoard, datasets, previews and exports through the CLI. Each ends in one line naming
the file, leaves no partial or hidden temporary file, and keeps the files finished before.

The full disk is a real one: a small tmpfs mounted for the test (root only; skipped otherwise)."""

import gc
import os
import shutil
import subprocess
import uuid
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from test_cli import run_cli  # the CLI run in this process, (code, stdout, stderr)
from vismpc.atomic import write_atomic
from vismpc.checkpoint import load_checkpoint, save_checkpoint
from vismpc.data.collect import collect
from vismpc.data.store import EpisodeStore
from vismpc.errors import VismpcWarning, WriteError
from vismpc.viz import write_gif, write_grid_image

SMALL = {"height": 16, "width": 16}
SMALL_SET = ["--set", "height=16", "--set", "width=16"]


class Disk:
    """A mounted tmpfs folder that `fill` leaves with about `free` bytes (0: none)."""

    def __init__(self, root: Path):
        self.root = root

    def fill(self, free: int = 0) -> None:
        reserve = self.root / "reserve"
        if free:
            reserve.write_bytes(b"\0" * free)
        with open(self.root / f"filler-{uuid.uuid4().hex[:6]}", "wb", buffering=0) as f:
            try:
                while True:
                    f.write(b"\0" * 4096)
            except OSError:  # full
                pass
        reserve.unlink(missing_ok=True)

    def listing(self, folder: Path | None = None) -> set[str]:
        """Every file and folder below `folder` (default the disk), fillers left out."""
        folder = folder or self.root
        return {p.relative_to(folder).as_posix() for p in folder.rglob("*") if not p.name.startswith("filler-")}


@pytest.fixture
def disk(tmp_path):
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs (a real full disk) needs root")
    root = tmp_path / "disk"
    root.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(root)], capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"mount -t tmpfs is not permitted here: {done.stderr.strip()}")
    try:
        yield Disk(root)
    finally:
        gc.collect()  # writers that hold a file open (TensorBoard) let it go before the unmount
        if subprocess.run(["umount", str(root)], capture_output=True).returncode != 0:
            subprocess.run(["umount", "-l", str(root)], capture_output=True)


def one_error(code: int, out: str, err: str, *fragments: str) -> str:
    """Exactly one `vismpc: error:` line (progress bars and warnings aside), no traceback, a non-zero exit."""
    text = (out + err).replace("\r", "\n")
    errors = [ln for ln in text.splitlines() if ln.startswith("vismpc: error:")]
    assert code != 0 and "Traceback" not in text, text
    assert len(errors) == 1, text
    assert all(f in errors[0] for f in fragments), errors[0]
    assert "failed unexpectedly" not in errors[0], errors[0]
    return errors[0]


def frames(n: int = 6, size: int = 96) -> np.ndarray:
    return np.random.default_rng(0).integers(0, 255, (n, size, size, 3), dtype=np.uint8)


# ---- the helper and the file writers ----------------------------------------------------------
def test_an_atomic_write_on_a_full_disk_names_the_path_and_keeps_the_old_file(disk):
    old = write_atomic(disk.root / "a.json", '{"a": 1}')
    disk.fill()
    with pytest.raises(WriteError, match=r"a\.json: could not be written \(No space left on device\); free some"):
        write_atomic(old, "x" * 100_000)
    assert old.read_text() == '{"a": 1}'
    assert disk.listing() == {"a.json"}


def test_a_gif_on_a_full_disk_is_one_error_no_partial_file_no_traceback(disk, capfd):
    earlier = write_gif(disk.root / "earlier.gif", frames(2, 16))
    before = earlier.read_bytes()
    disk.fill()
    with pytest.raises(WriteError, match="new.gif: could not be written"):
        write_gif(disk.root / "new.gif", frames())
    with pytest.raises(WriteError, match="earlier.gif: could not be written"):
        write_gif(earlier, frames())
    gc.collect()  # (imageio once printed a traceback here, from a writer it flushed again when collected)
    assert "Traceback" not in capfd.readouterr().err
    assert earlier.read_bytes() == before
    assert disk.listing() == {"earlier.gif"}


def test_a_png_on_a_full_disk_is_one_error_no_partial_file(disk):
    earlier = write_grid_image(disk.root / "earlier.png", frames(1, 16)[0])
    before = earlier.read_bytes()
    disk.fill()
    with pytest.raises(WriteError, match="grid.png: could not be written"):
        write_grid_image(disk.root / "grid.png", frames(1, 64)[0])
    assert earlier.read_bytes() == before
    assert disk.listing() == {"earlier.png"}


def test_a_checkpoint_on_a_full_disk_names_the_weights_and_keeps_the_old_checkpoint(disk):
    folder = save_checkpoint(disk.root / "c", {"w": torch.ones(4)}, {"a": 1}, kind="toy")
    files = disk.listing(folder)
    disk.fill()
    with pytest.raises(WriteError, match=r"c/model\.safetensors: could not be written \(No space left"):
        save_checkpoint(folder, {"w": torch.zeros(200_000)}, {"a": 2}, kind="toy")
    tensors, config, _ = load_checkpoint(folder, kind="toy")  # the old one, whole: weights, config, meta agree
    assert torch.equal(tensors["w"], torch.ones(4)) and config == {"a": 1}
    assert disk.listing(folder) == files


def test_the_training_state_on_a_full_disk_names_the_file_and_keeps_the_last_state(disk):
    from vismpc.train import _read_state, _write_state

    path = disk.root / "train_state.safetensors"
    _write_state(path, {"w": torch.ones(3)}, {"step": 1})
    disk.fill()
    with pytest.raises(WriteError, match="train_state.safetensors: could not be written"):
        _write_state(path, {"w": torch.zeros(200_000)}, {"step": 2})
    tensors, info = _read_state(path)
    assert info == {"step": 1} and torch.equal(tensors["w"], torch.ones(3))
    assert disk.listing() == {"train_state.safetensors"}


def test_tensorboard_on_a_full_disk_warns_once_and_training_goes_on(disk, capfd):
    """The decision: TensorBoard logs are diagnostics, so a failing writer is one warning, not an error."""
    from vismpc.train import Logger

    disk.fill()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        log = Logger(disk.root / "run")
        for step in range(1, 4):
            log.scalars("train", {"loss": 1.0 / step}, step)
            log.image("val/x", frames(1, 16)[0], step)
        log.close()
    ours = [w for w in caught if issubclass(w.category, VismpcWarning)]
    assert len(ours) == 1, [str(w.message) for w in caught]
    assert "tensorboard: TensorBoard logging stopped (No space left on device)" in str(ours[0].message)
    assert log.writer is None
    assert "Traceback" not in capfd.readouterr().err


# ---- through the CLI ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    return collect("top-down", tmp_path_factory.mktemp("disk_full") / "d.zarr", 2, 6, env_overrides=SMALL,
                   progress=False).path


def test_dataset_view_on_a_full_disk_is_one_line_naming_the_gif(disk, collected, monkeypatch, capsys):
    earlier = disk.root / "earlier.gif"
    assert run_cli(monkeypatch, capsys, "dataset", "view", str(collected), "--out", str(earlier))[0] == 0
    before = earlier.read_bytes()
    disk.fill()
    out = disk.root / "v.gif"
    one_error(*run_cli(monkeypatch, capsys, "dataset", "view", str(collected), "--out", str(out), "--scale", "16"),
              str(out), "No space left on device")
    gc.collect()  # (a traceback once followed the line here: the unraisable-exception hook's, on sys.stderr)
    assert "Traceback" not in capsys.readouterr().err
    assert earlier.read_bytes() == before
    assert disk.listing() == {"earlier.gif"}


def test_dataset_export_on_a_full_disk_is_one_line_and_leaves_no_hidden_folder(disk, collected, monkeypatch,
                                                                               capsys):
    disk.fill()
    out = disk.root / "le"
    one_error(*run_cli(monkeypatch, capsys, "dataset", "export", str(collected), "--out", str(out)),
              f"{out}: could not be written", "No space left on device")
    assert disk.listing() == set()


@pytest.mark.slow
def test_collect_on_a_full_disk_keeps_the_finished_episodes(disk, collected, monkeypatch, capsys):
    store = Path(shutil.copytree(collected, disk.root / "d.zarr"))
    disk.fill()
    args = ["collect", "--episodes", "4", "--length", "6", "--out", str(store), *SMALL_SET]
    one_error(*run_cli(monkeypatch, capsys, *args), f"{store}: could not be opened to append (No space left",
              "the 2 finished episodes are kept")
    reopened = EpisodeStore.open(store)
    assert reopened.n_episodes == 2
    reopened.verify()
    assert not list(store.rglob("*.partial"))
    for filler in disk.root.glob("filler-*"):  # room for the open and an episode or so: the append fails
        filler.unlink()
    disk.fill(free=48 * 1024)
    line = one_error(*run_cli(monkeypatch, capsys, *args), f"{store}: ", "finished episodes are kept")
    kept = EpisodeStore.open(store)
    kept.verify()
    assert f"the {kept.n_episodes} finished episodes are kept" in line and kept.n_episodes >= 2
    for filler in disk.root.glob("filler-*"):  # space again: the rerun resumes
        filler.unlink()
    assert run_cli(monkeypatch, capsys, *args)[0] == 0 and EpisodeStore.open(store).n_episodes == 4
    disk.fill()
    new = disk.root / "new.zarr"  # a new store on the full disk: nothing hidden left beside it
    one_error(*run_cli(monkeypatch, capsys, "collect", "--episodes", "1", "--length", "6", "--out", str(new),
                       *SMALL_SET), str(new), "No space left on device")
    assert {p.split("/")[0] for p in disk.listing()} == {"d.zarr"}


@pytest.mark.slow
def test_train_on_a_nearly_full_disk_is_one_line_naming_the_state_file(disk, collected, monkeypatch, capsys):
    """Room for the TensorBoard events and the sample GIF, not for the training state: one line names
    it, the sample GIF written before stays whole, no temporary file is left."""
    out = disk.root / "m"
    disk.fill(free=256 * 1024)
    code, stdout, stderr = run_cli(monkeypatch, capsys, "train", "sna", "--data", str(collected), "--out", str(out),
                                   "--steps", "1", "--set", "model.camera=top", "--set", "model.height=16",
                                   "--set", "model.width=16", "--set", "model.horizon=2", "--device", "cpu")
    one_error(code, stdout, stderr, f"{out / 'train_state.safetensors'}: could not be written",
              "No space left on device")
    gif = out / "samples" / "step000001.gif"
    assert np.asarray(__import__("imageio.v3", fromlist=["imread"]).imread(gif)).shape[0] >= 1
    assert not [p for p in disk.listing(out) if p.split("/")[-1].startswith(".")]
