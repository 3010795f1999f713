import sys

import pytest

from vismpc.cli import main


def run_cli(monkeypatch, capsys, *args):
    monkeypatch.setattr(sys, "argv", ["vismpc", *args])
    code = 0
    try:
        main()
    except SystemExit as exc:
        code = exc.code or 0
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    from vismpc.data.collect import collect

    path = tmp_path_factory.mktemp("cli") / "d.zarr"
    collect("top-down", path, 2, 5, seed=0, env_overrides={"height": 16, "width": 16}, progress=False)
    return path


@pytest.mark.parametrize("args, message", [
    (["collect", "--env", "nope", "--episodes", "1"], "unknown env 'nope'"),
    (["collect", "--episodes", "0"], "Invalid value for '--episodes'"),
    (["collect", "--length", "x"], "Invalid value for '--length'"),
    (["collect", "--bogus"], "No such option: --bogus"),
    (["collect", "--set", "height"], "is not key=value"),
    (["collect", "--set", "colour=red", "--episodes", "1"], "unknown env option"),
    (["dataset", "info", "/definitely/missing.zarr"], "no such dataset"),
    (["dataset", "info"], "Missing argument"),
    (["dataset", "view", "/definitely/missing.zarr"], "no such dataset"),
    (["frobnicate"], "No such command"),
    (["plan", "--start-pixel", "3"], "'3' is not row,col"),
    (["plan", "--record", "episode.txt"], "a recording file ends in .rrd"),
    (["plan", "--goal-images", "/definitely/missing"], "no such folder"),
    (["plan", "--goal-images", ".", "--goal-scorer", "telepathy"], "unknown goal scorer"),
    (["dataset", "goals", "--out", "goals.txt"], "goal examples are written as .npz"),
    (["train", "classifier", "--data", "/definitely/missing.npz", "--out", "x"], "no goal-example file"),
    (["evaluate", "--record", "episode.mp4"], "a recording file ends in .rrd"),
    (["serve", "--models", "/definitely/missing"], "no such folder"),
    (["plan", "--start-pixel", "100,3"], "pixels must lie in the 64x64 image"),
    (["plan", "--tracker", "psychic"], "unknown tracker 'psychic'"),
    (["plan", "--run-reflex"], "the grasp reflex needs the gripper scene"),
    (["plan", "--cost", "vibes"], "unknown cost 'vibes'"),
    (["plan", "--tracker", "registration", "--registration", "/definitely/missing"], "no such checkpoint folder"),
    (["plan", "--goal-image", "/definitely/missing.png"], "no such file"),
    (["demo", "--tracker", "psychic"], "unknown tracker 'psychic'"),
    (["plan", "--model", "/definitely/missing"], "no such checkpoint"),
    (["evaluate", "--suite", "nope"], "unknown suite 'nope'"),
    (["evaluate", "--task", "cups"], "unknown task 'cups' for keypoints-push"),
    (["evaluate", "--task-start", "nowhere"], "unknown task start 'nowhere'"),
    (["train", "sds", "--data", "/definitely/missing.zarr", "--out", "/tmp/x", "--descriptors", "/tmp/d"],
     "no such checkpoint folder"),
    (["train", "gt3d", "--data", "/definitely/missing.zarr", "--out", "/tmp/x"], "no such dataset"),
    (["train", "sds", "--data", "/definitely/missing.zarr", "--out", "/tmp/x"], "sds needs --descriptors"),
    (["train", "frobnicator", "--data", "/definitely/missing.zarr", "--out", "/tmp/x"], "unknown method"),
    (["train", "sna", "--data", "/definitely/missing.zarr", "--out", "/tmp/x", "--set", "train.stepz=3"],
     "unknown key(s) stepz"),
    (["train", "sna", "--data", "/definitely/missing.zarr", "--out", "/tmp/x", "--set", "model.model=dna"],
     "fixed by the method"),
    (["train", "descriptors", "--data", "/definitely/missing.zarr", "--out", "/tmp/x", "--preset", "huge"],
     "unknown preset 'huge'"),
    (["train", "sna", "--data", "/definitely/missing.zarr", "--out", "/tmp/x", "--preset", "tpu"],
     "unknown preset 'tpu'"),
    (["train", "video", "--data", "/definitely/missing.zarr", "--out", "/tmp/x"], "vismpc train dna"),
    (["demo", "--method", "telepathy", "--episodes", "1"], "unknown demo method"),
])
def test_bad_input_prints_one_line_and_fails(monkeypatch, capsys, args, message):
    code, out, err = run_cli(monkeypatch, capsys, *args)
    assert code != 0
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vismpc: error:") and message in lines[0], err
    assert "Traceback" not in err + out


def test_dataset_errors_name_the_file(monkeypatch, capsys, small_dataset, tmp_path):
    bad = tmp_path / "bad.zarr"
    bad.mkdir()
    (bad / "zarr.json").write_text("{oops")
    code, _, err = run_cli(monkeypatch, capsys, "dataset", "info", str(bad))
    assert code == 1 and f"{bad}/zarr.json" in err and len(err.strip().splitlines()) == 1
    code, _, err = run_cli(monkeypatch, capsys, "dataset", "view", str(small_dataset), "--episode", "7")
    assert code == 1 and "episode 7 out of range (dataset has 2)" in err
    code, _, err = run_cli(monkeypatch, capsys, "collect", "--out", str(small_dataset), "--episodes", "3")
    assert code == 1 and "other collection settings" in err


def test_info_and_view(monkeypatch, capsys, small_dataset, tmp_path):
    code, out, _ = run_cli(monkeypatch, capsys, "dataset", "info", str(small_dataset), "--verify")
    assert code == 0 and "episodes  2" in out and "top 16x16" in out
    gif = tmp_path / "v.gif"
    code, out, _ = run_cli(monkeypatch, capsys, "dataset", "view", str(small_dataset), "--episode", "1",
                           "--out", str(gif), "--scale", "2")
    assert code == 0 and gif.exists()
    import imageio.v3 as iio
    frames = iio.imread(gif)
    # 5 frames; two cameras side by side (+2 px gap), RGB above depth, each 16 px scaled by 2
    assert frames.shape[0] == 5 and frames.shape[1] == 2 * 32 and frames.shape[2] == (2 * 16 + 2) * 2


def test_help_everywhere(monkeypatch, capsys):
    for args in (["--help"], ["collect", "--help"], ["dataset", "info", "--help"], ["dataset", "view", "--help"],
                 ["demo", "--help"], ["envs", "--help"], ["train", "--help"],
                 ["train", "sna", "--help"], ["evaluate", "--help"],
                 ["plan", "--help"]):
        code, out, _ = run_cli(monkeypatch, capsys, *args)
        assert code == 0 and "Usage" in out


def test_a_goal_image_of_the_wrong_size_or_kind_is_one_line(monkeypatch, capsys, tmp_path):
    import imageio.v3 as iio
    import numpy as np

    iio.imwrite(tmp_path / "small.png", np.zeros((32, 32, 3), np.uint8))
    (tmp_path / "text.png").write_text("not an image")
    for name, message in (("small.png", "must be a 64x64 RGB image"), ("text.png", "not a readable image")):
        code, _, err = run_cli(monkeypatch, capsys, "plan", "--goal-image", str(tmp_path / name))
        assert code != 0 and message in err and "Traceback" not in err, err


@pytest.mark.slow
def test_plan_show_writes_a_grid_image_and_off_object_pixels_are_found(tmp_path, monkeypatch, capsys):
    from vismpc.api import pixels_off_objects
    from vismpc.envs.visual_tasks import make_benchmark_env, object_pixels

    code, out, _ = run_cli(monkeypatch, capsys, "plan", "--show", "--seed", "1", "--out", str(tmp_path / "p.gif"))
    assert code == 0 and "give --start-pixel" in out and (tmp_path / "p.png").stat().st_size > 1000
    env = make_benchmark_env()
    env.reset(seed=1)
    on_object = object_pixels(env)[0]
    assert pixels_off_objects(env, [[0.0, 0.0], on_object]) == [(0.0, 0.0)]  # a corner of the table, an object
    env.close()


@pytest.mark.slow
def test_train_transporter_through_the_shared_trainer(tmp_path, monkeypatch, capsys, small_dataset):
    import torch

    from vismpc.methods.transporter.model import load_transporter

    code, out, err = run_cli(monkeypatch, capsys, "train", "transporter", "--data", str(small_dataset), "--out",
                             str(tmp_path / "tr"), "--preset", "small", "--steps", "3", "--set", "model.keypoints=2",
                             "--set", "model.max_gap=2", "--set", "model.eval_pairs=4", "--device", "cpu")
    assert code == 0, err
    net = load_transporter(tmp_path / "tr")
    kp = net.keypoints(torch.rand(2, 3, 16, 16))
    assert kp.shape == (2, 2, 2) and (kp >= 0).all() and (kp <= 1).all()
