"""Faults a user can cause (issue 18): each ends in one clear line or a correct result, never a
traceback, a silent wrong result or lost data."""

import json
import os
import shutil
from pathlib import Path

import pytest
import torch

from test_cli import run_cli  # the CLI run in this process, (code, stdout, stderr)
from vismpc.actions import ActionSpec
from vismpc.checkpoint import load_checkpoint_meta, save_checkpoint
from vismpc.data.collect import collect
from vismpc.data.store import EpisodeStore
from vismpc.errors import CheckpointError, DatasetError, PlanningError
from vismpc.planning import CEMConfig, CEMPlanner, MPPIConfig, MPPIPlanner, RandomShootingConfig, RandomShootingPlanner

SHIPPED_SNA = Path(__file__).resolve().parents[1] / "assets" / "demo" / "sna-angled"
SMALL = {"height": 16, "width": 16}


def one_error_line(code, out, err, *fragments):
    """The run failed with exactly one `vismpc: error:` line (after any progress bar), naming `fragments`."""
    lines = [x for x in err.replace("\r", "\n").strip().splitlines() if "ep/s]" not in x and x.strip()]
    assert code != 0 and "Traceback" not in out + err, err
    assert len(lines) == 1 and lines[0].startswith("vismpc: error:"), err
    assert all(f in lines[0] for f in fragments), lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    return collect("top-down", tmp_path_factory.mktemp("faults") / "d.zarr", 3, 6, env_overrides=SMALL,
                   progress=False).path


@pytest.fixture
def dataset(collected, tmp_path):
    """A fresh copy of one small collected dataset per test (the tests damage it)."""
    return Path(shutil.copytree(collected, tmp_path / "d.zarr"))


# ---- NaN never passes silently -----------------------------------------------------------------
@pytest.mark.slow
def test_a_video_model_with_nan_weights_fails_to_plan_with_one_line(monkeypatch, capsys, tmp_path):
    from vismpc.methods.video.model import load_video_model

    model = load_video_model(SHIPPED_SNA)
    with torch.no_grad():
        for p in model.parameters():
            p.fill_(float("nan"))
    config = json.loads((SHIPPED_SNA / "config.json").read_text())
    save_checkpoint(tmp_path / "nan", model, config, kind="video", meta={"training": {"finished": True}})
    line = one_error_line(*run_cli(monkeypatch, capsys, "plan", "--model", str(tmp_path / "nan"), "--out",
                                   str(tmp_path / "p.gif"), "--device", "cpu"), "NaN")
    assert "plan" in line or "cost" in line
    assert not (tmp_path / "p.gif").exists()


@pytest.mark.parametrize("make", [
    lambda spec: CEMPlanner(spec, CEMConfig(horizon=3, population=16, elites=4, iterations=2)),
    lambda spec: MPPIPlanner(spec, MPPIConfig(horizon=3, samples=16, iterations=2)),
    lambda spec: RandomShootingPlanner(spec, RandomShootingConfig(horizon=3, samples=16)),
])
def test_planners_refuse_a_nan_warm_start_and_never_return_nan(make):
    spec = ActionSpec.box([-1.0, -1.0], [1.0, 1.0])
    planner = make(spec)
    warm = torch.zeros(3, 2)
    warm[1, 0] = float("nan")
    with pytest.raises(PlanningError, match="warm start holds NaN"):
        planner.plan(lambda a: a.sum((1, 2)), warm)
    planner.reset_best()  # a sample holding a NaN action never wins, even when its cost looks fine
    bad = torch.zeros(2, 3, 2)
    bad[0, 0, 0] = float("nan")
    costs = planner.evaluate(lambda a: torch.tensor([-1.0, 0.0]), bad)
    assert costs[0] == float("inf") and torch.isfinite(planner.best()).all()
    plan = planner.plan(lambda a: torch.where(torch.isnan(a).any(2).any(1), -1e9, (a ** 2).sum((1, 2))))
    assert torch.isfinite(plan).all()


def test_nan_distributions_stay_nan_and_zero_ones_become_uniform():
    from vismpc.nn.warp import normalise

    d = torch.zeros(2, 4, 4)
    d[1, 0, 0] = float("nan")
    out = normalise(d)
    assert torch.allclose(out[0], torch.full((4, 4), 1 / 16)) and torch.isnan(out[1]).all()


# ---- bad options: one line, nothing written ------------------------------------------------------
@pytest.mark.parametrize("sets, message", [
    (["n_objects=-1", "objects=l-shape"], "n_objects must be 1..8"),
    (["n_objects=500", "objects=l-shape"], "n_objects must be 1..8"),
    (["max_speed=0"], "max_speed must be"),
    (["height=4"], "height must be 8..1024"),
    (["physics_timestep=0.5"], "physics_timestep must be"),
    (["depth=maybe"], "expected true or false"),
    (["height=abc"], "expected an integer"),
    (["height=32.5"], "expected an integer"),
])
def test_env_options_out_of_range_are_one_line_and_write_nothing(monkeypatch, capsys, tmp_path, sets, message):
    args = ["collect", "--episodes", "1", "--length", "3", "--out", str(tmp_path / "d.zarr")]
    for s in sets:
        args += ["--set", s]
    one_error_line(*run_cli(monkeypatch, capsys, *args), message)
    assert not (tmp_path / "d.zarr").exists()


def test_an_output_path_under_a_file_is_one_line(monkeypatch, capsys, tmp_path):
    (tmp_path / "afile").write_text("x")
    one_error_line(*run_cli(monkeypatch, capsys, "collect", "--episodes", "1", "--length", "3", "--out",
                            str(tmp_path / "afile" / "d.zarr")), "Not a directory")


def test_collect_takes_the_gymnasium_ids_its_help_promises(monkeypatch, capsys, tmp_path):
    code, out, err = run_cli(monkeypatch, capsys, "collect", "--env", "vismpc/TopDownPush-v0", "--episodes", "1",
                             "--length", "3", "--out", str(tmp_path / "d.zarr"), "--set", "height=16",
                             "--set", "width=16")
    assert code == 0 and EpisodeStore.open(tmp_path / "d.zarr").attrs["env"] == "top-down", err


def test_demo_never_trains_into_an_incomplete_models_folder(monkeypatch, capsys, tmp_path):
    (tmp_path / "models" / "descriptors").mkdir(parents=True)
    one_error_line(*run_cli(monkeypatch, capsys, "demo", "--method", "keypoints", "--models", str(tmp_path / "models"),
                            "--out", str(tmp_path / "demo")), "not a keypoint model folder", "keypoints, dynamics")
    assert not (tmp_path / "demo").exists() and os.listdir(tmp_path / "models") == ["descriptors"]


# ---- the last-resort handler -------------------------------------------------------------------
def test_an_unexpected_exception_is_one_line_naming_the_command(monkeypatch, capsys, tmp_path):
    import vismpc.data.collect as collect_module

    def broken(*a, **k):
        raise RuntimeError("something nobody expected")

    monkeypatch.setattr(collect_module, "collect", broken)
    line = one_error_line(*run_cli(monkeypatch, capsys, "collect", "--out", str(tmp_path / "d.zarr")),
                          "collect failed unexpectedly", "RuntimeError", "--debug")
    assert "something nobody expected" in line


@pytest.mark.slow
def test_a_full_disk_mid_collection_is_one_line_and_the_finished_episodes_resume(monkeypatch, capsys, tmp_path):
    real, calls = EpisodeStore.append, []

    def append(self, episode, seed):
        calls.append(seed)
        if len(calls) == 3:
            raise OSError(28, "No space left on device", str(self.path / "data"))
        return real(self, episode, seed)

    monkeypatch.setattr(EpisodeStore, "append", append)
    args = ["collect", "--episodes", "4", "--length", "3", "--out", str(tmp_path / "d.zarr"), "--set", "height=16",
            "--set", "width=16"]
    one_error_line(*run_cli(monkeypatch, capsys, *args), "No space left on device", "finished work so far is kept")
    assert EpisodeStore.open(tmp_path / "d.zarr").n_episodes == 2
    monkeypatch.setattr(EpisodeStore, "append", real)
    assert run_cli(monkeypatch, capsys, *args)[0] == 0
    assert EpisodeStore.open(tmp_path / "d.zarr").n_episodes == 4


# ---- data integrity ------------------------------------------------------------------------------
def test_a_deleted_chunk_is_an_error_never_zeros(monkeypatch, capsys, dataset):
    (dataset / "data" / "action" / "c" / "1" / "0").unlink()
    with pytest.raises(DatasetError, match="data/action: chunk 1 .* is missing"):
        EpisodeStore.open(dataset).array("action")
    one_error_line(*run_cli(monkeypatch, capsys, "dataset", "info", str(dataset), "--verify"), "chunk 1")


def test_a_flipped_byte_in_a_chunk_is_detected(monkeypatch, capsys, dataset):
    chunk = dataset / "data" / "robot" / "c" / "2" / "0"
    raw = bytearray(chunk.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    chunk.write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match="data/robot: corrupt"):
        EpisodeStore.open(dataset).verify()
    one_error_line(*run_cli(monkeypatch, capsys, "dataset", "info", str(dataset), "--verify"), "data/robot")


def test_a_lost_episode_ends_chunk_is_an_error_not_an_empty_dataset(dataset):
    (dataset / "meta" / "episode_ends" / "c" / "0").unlink()
    with pytest.raises(DatasetError, match="episode_ends: chunk 0 is missing"):
        EpisodeStore.open(dataset)


def test_all_zero_arrays_are_stored_and_read_back(dataset):
    store = EpisodeStore.open(dataset)
    store.verify()  # object_contacts is all zeros in these short episodes: still chunks on disk, not gaps
    assert (dataset / "data" / "object_contacts" / "c" / "0" / "0" / "0").is_file()


# ---- checkpoints ----------------------------------------------------------------------------------
def test_checkpoint_files_are_readable_by_the_team(tmp_path):
    old = os.umask(0o022)
    try:
        save_checkpoint(tmp_path / "c", {"w": torch.zeros(2)}, {"a": 1}, kind="toy")
    finally:
        os.umask(old)
    for name in ("model.safetensors", "config.json", "meta.json"):
        assert (tmp_path / "c" / name).stat().st_mode & 0o777 == 0o644, name


def test_a_checkpoint_config_that_does_not_fit_its_weights_fails_before_building(tmp_path):
    import hashlib

    from vismpc.methods.video.model import load_video_model

    folder = tmp_path / "huge"
    shutil.copytree(SHIPPED_SNA, folder)
    config = json.loads((folder / "config.json").read_text())
    config["model"]["channels"] = [6000, 6000]  # would allocate ~10 GB if built before the check
    (folder / "config.json").write_text(json.dumps(config))
    meta = load_checkpoint_meta(folder)
    meta["files_sha256"]["config.json"] = hashlib.sha256((folder / "config.json").read_bytes()).hexdigest()
    (folder / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="do not fit config.json"):
        load_video_model(folder)


def test_an_edited_checkpoint_config_is_refused(tmp_path):
    from vismpc.methods.video.model import load_video_model

    folder = tmp_path / "edited"
    shutil.copytree(SHIPPED_SNA, folder)
    config = json.loads((folder / "config.json").read_text())
    config["model"]["height"] = 64  # a 32-pixel model claiming 64
    (folder / "config.json").write_text(json.dumps(config))
    with pytest.raises(CheckpointError, match="does not match meta.json"):
        load_video_model(folder)


def test_an_unreachable_ray_cluster_is_one_line_within_seconds_and_writes_nothing(monkeypatch, capsys, tmp_path):
    import time

    start = time.perf_counter()
    one_error_line(*run_cli(monkeypatch, capsys, "collect", "--episodes", "2", "--workers", "2", "--ray-address",
                            "127.0.0.1:1", "--out", str(tmp_path / "d.zarr")), "cannot reach the Ray cluster")
    assert time.perf_counter() - start < 30 and not (tmp_path / "d.zarr").exists()
    one_error_line(*run_cli(monkeypatch, capsys, "collect", "--ray-address", "nonsense", "--out",
                            str(tmp_path / "d.zarr")), "is not host:port")


@pytest.mark.parametrize("edit, message", [
    (lambda a: a["cameras"].append(dict(a["cameras"][0], name="ghost")), "camera 'ghost' has no rgb array"),
    (lambda a: a.update(arrays={"action": 5}), "'arrays' must map names"),
    (lambda a: a.update(episode_length="long"), "'episode_length' must be a positive integer"),
    (lambda a: a["arrays"].pop("robot"), "no action or robot array"),
])
def test_a_malformed_dataset_header_is_one_line(monkeypatch, capsys, dataset, edit, message):
    meta = json.loads((dataset / "zarr.json").read_text())
    edit(meta["attributes"])
    (dataset / "zarr.json").write_text(json.dumps(meta))
    for command in ("info", "view"):
        one_error_line(*run_cli(monkeypatch, capsys, "dataset", command, str(dataset)), message)


@pytest.mark.parametrize("out, message", [("noext", "must end in .gif"), ("out.txt", "must end in .gif"),
                                          ("folder.gif", "is a folder")])
def test_gif_outputs_without_a_gif_name_are_one_line_before_any_work(monkeypatch, capsys, dataset, tmp_path, out,
                                                                     message):
    (tmp_path / "folder.gif").mkdir()
    for args in (["dataset", "view", str(dataset), "--out", str(tmp_path / out)],
                 ["plan", "--out", str(tmp_path / out), "--model", "/definitely/missing"]):
        one_error_line(*run_cli(monkeypatch, capsys, *args), message)


@pytest.mark.parametrize("part, edit, message", [
    ("dynamics", lambda c: c["model"].update(wings=3), "unknown key"),
    ("dynamics", lambda c: c["model"].update(hidden="wide"), "expected a list"),
    ("descriptors", lambda c: c["loss"].update(eta="x"), "expected a number"),
])
def test_edited_keypoint_checkpoint_configs_are_one_clear_error(tmp_path, part, edit, message):
    import hashlib

    from vismpc.errors import VismpcError
    from vismpc.methods.keypoints.descriptors import load_descriptor_net
    from vismpc.methods.keypoints.dynamics import load_dynamics

    folder = tmp_path / part
    shutil.copytree(SHIPPED_SNA.parent / "top-down-sds" / part, folder)
    config = json.loads((folder / "config.json").read_text())
    edit(config)
    (folder / "config.json").write_text(json.dumps(config))
    meta = load_checkpoint_meta(folder)  # as if both files were edited: the digest no longer guards it
    meta["files_sha256"]["config.json"] = hashlib.sha256((folder / "config.json").read_bytes()).hexdigest()
    (folder / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(VismpcError, match=message):
        (load_dynamics if part == "dynamics" else load_descriptor_net)(folder)


def test_training_again_into_a_finished_model_of_another_configuration_is_refused_and_keeps_it(monkeypatch, capsys,
                                                                                             dataset, tmp_path):
    from vismpc.checkpoint import weights_digest

    shutil.copytree(SHIPPED_SNA, tmp_path / "m")
    before = weights_digest(tmp_path / "m")
    args = ["train", "sna", "--data", str(dataset), "--out", str(tmp_path / "m"), "--steps", "1", "--set",
            "model.camera=top", "--set", "model.height=16", "--set", "model.width=16", "--set", "model.horizon=2"]
    one_error_line(*run_cli(monkeypatch, capsys, *args), "holds a finished video checkpoint of another configuration")
    assert weights_digest(tmp_path / "m") == before
    one_error_line(*run_cli(monkeypatch, capsys, "train", "sna", "--data", str(dataset), "--out", str(tmp_path / "x"),
                            "--time-limit", "-5"), "--time-limit` was renamed")
