"""The shared trainer: exact resume after SIGKILL, independence from machine load, finished
checkpoints that survive killed runs, bf16 against fp32, torchrun against one process."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from vismpc.checkpoint import load_checkpoint
from vismpc.config import from_dict, override, parse_sets
from vismpc.data.collect import collect
from vismpc.errors import CheckpointError, ConfigError
from vismpc.train import STATE_FILE, TrainConfig

VISMPC = [sys.executable, "-m", "vismpc"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
GT3D = ["--set", "model.hidden=[32,32]", "--set", "model.horizon=3", "--set", "train.batch_size=8",
        "--set", "train.checkpoint_every=20", "--set", "train.eval_every=100", "--set", "train.threads=1",
        "--device", "cpu"]


@pytest.fixture(scope="module")
def push_data(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "d.zarr"
    collect("top-down", path, episodes=6, length=20, seed=0, progress=False, env_overrides={"height": 16, "width": 16})
    return path


@pytest.fixture(scope="module")
def video_data(tmp_path_factory):
    path = tmp_path_factory.mktemp("vdata") / "v.zarr"
    collect("l-shape", path, episodes=4, length=10, seed=0, progress=False,
            env_overrides={"height": 16, "width": 16, "depth": False})
    return path


def train_gt3d(data, out, steps, extra=(), check=True, background=False):
    cmd = [*VISMPC, "train", "gt3d", "--data", str(data), "--out", str(out), "--steps", str(steps), *GT3D, *extra]
    if background:
        return subprocess.Popen(cmd, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return subprocess.run(cmd, env=ENV, capture_output=True, text=True, check=check)


def weights(folder: Path) -> dict:
    return load_file(str(folder / "model.safetensors"))


def assert_bitwise_equal(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def state_step(folder: Path) -> int:
    from vismpc.train import _read_state

    try:
        return _read_state(folder / STATE_FILE)[1]["step"]
    except (CheckpointError, FileNotFoundError, KeyError):
        return -1


@pytest.mark.slow
def test_sigkilled_training_resumes_to_bitwise_equal_weights(push_data, tmp_path):
    steps = 1500
    train_gt3d(push_data, tmp_path / "straight", steps)
    proc = train_gt3d(push_data, tmp_path / "killed", steps, background=True)
    folder = tmp_path / "killed" / "dynamics"
    deadline = time.time() + 120
    while state_step(folder) < 200 and proc.poll() is None and time.time() < deadline:
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_at = state_step(folder)
    assert 0 < killed_at < steps and not (folder / "meta.json").exists(), killed_at  # really killed mid-run
    train_gt3d(push_data, tmp_path / "killed", steps)  # the same command resumes
    assert_bitwise_equal(weights(tmp_path / "straight" / "dynamics"), weights(folder))
    meta = json.loads((folder / "meta.json").read_text())
    assert meta["training"]["steps"] == steps and meta["training"]["finished"] and not (folder / STATE_FILE).exists()
    again = train_gt3d(push_data, tmp_path / "killed", steps)  # finished: nothing to do, nothing changes
    assert "wrote" in again.stdout
    assert_bitwise_equal(weights(tmp_path / "straight" / "dynamics"), weights(folder))


@pytest.mark.slow
def test_a_busy_machine_gives_the_same_weights(push_data, tmp_path):
    train_gt3d(push_data, tmp_path / "quiet", 300)
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        train_gt3d(push_data, tmp_path / "busy", 300)
    finally:
        for h in hogs:
            h.kill()
    assert_bitwise_equal(weights(tmp_path / "quiet" / "dynamics"), weights(tmp_path / "busy" / "dynamics"))


@pytest.mark.slow
def test_a_finished_checkpoint_survives_a_new_run_killed_in_its_folder(push_data, tmp_path):
    train_gt3d(push_data, tmp_path / "m", 100)
    folder = tmp_path / "m" / "dynamics"
    before = {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}
    other = train_gt3d(push_data, tmp_path / "m", 200, check=False)  # another configuration: refused
    assert other.returncode != 0 and "--overwrite" in other.stderr and "Traceback" not in other.stderr
    proc = train_gt3d(push_data, tmp_path / "m", 3000, extra=["--overwrite"], background=True)
    deadline = time.time() + 120
    while state_step(folder) < 40 and proc.poll() is None and time.time() < deadline:
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert state_step(folder) > 0
    after = {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file() and p.name != STATE_FILE}
    assert after == before
    load_checkpoint(folder, "dynamics")  # still loads, hashes intact


@pytest.mark.slow
def test_bf16_video_training_reaches_a_loss_near_fp32(video_data, tmp_path):
    from vismpc.methods.video.model import VideoConfig, VideoTraining, train_video

    cfg = VideoConfig(model="sna", camera="top", height=16, width=16, channels=(4, 8), horizon=3, eval_windows=8,
                      val_fraction=0.25, ss_k=20.0)
    losses = {}
    for precision in ("fp32", "bf16"):
        run = TrainConfig(steps=60, batch_size=4, lr=3e-3, eval_every=60, precision=precision, device="cpu",
                          threads=1)
        losses[precision] = train_video(video_data, tmp_path / precision, VideoTraining(cfg, run),
                                        progress=False).metrics["val_l2"]
    assert losses["bf16"] < 1.5 * losses["fp32"], losses


@pytest.mark.slow
def test_two_process_torchrun_matches_one_process(video_data, tmp_path):
    common = ["train", "sna", "--data", str(video_data), "--preset", "small", "--steps", "8", "--device", "cpu",
              "--set", "model.camera=top", "--set", "model.height=16", "--set", "model.width=16",
              "--set", "model.channels=[4,8]", "--set", "model.horizon=3", "--set", "model.eval_windows=4",
              "--set", "model.val_fraction=0.25", "--set", "model.ss_k=0.001", "--set", "train.batch_size=4",
              "--set", "train.eval_every=8", "--set", "train.precision=fp32"]
    subprocess.run([*VISMPC, *common, "--out", str(tmp_path / "one")], env=ENV, check=True, capture_output=True)
    torchrun = shutil.which("torchrun", path=str(Path(sys.executable).parent)) or "torchrun"
    done = subprocess.run([torchrun, "--nproc_per_node", "2", "--master_port", str(29500 + os.getpid() % 1000),
                           "-m", "vismpc", *common, "--out", str(tmp_path / "two")], env=ENV, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    one, two = weights(tmp_path / "one"), weights(tmp_path / "two")
    assert one.keys() == two.keys()
    for k in one:
        assert torch.allclose(one[k], two[k], rtol=1e-4, atol=1e-5), k
    assert json.loads((tmp_path / "two" / "meta.json").read_text())["training"]["processes"] == 2


def test_strict_configs_reject_unknown_and_mistyped_keys():
    cfg = TrainConfig(steps=10)
    assert override(cfg, {"lr": 0.5}).lr == 0.5
    with pytest.raises(ConfigError, match="unknown key.*lrr"):
        override(cfg, {"lrr": 0.5})
    with pytest.raises(ConfigError, match="expected a number"):
        override(cfg, {"lr": "fast"})
    with pytest.raises(ConfigError, match="steps or of epochs"):
        TrainConfig(steps=10, epochs=3)
    with pytest.raises(ConfigError, match="unknown key"):
        from_dict(TrainConfig, {"steps": 1, "time_limit_s": 3})
    assert parse_sets(["a.b=3", "c=[1,2]", "d=sna", "e=true"]) == {"a.b": 3, "c": [1, 2], "d": "sna", "e": True}
    with pytest.raises(ConfigError, match="not key=value"):
        parse_sets(["steps"])


def test_a_checkpoint_with_files_from_two_writes_is_refused(tmp_path):
    from vismpc.checkpoint import save_checkpoint

    save_checkpoint(tmp_path / "a", {"w": torch.zeros(3)}, {"model": {}}, kind="x")
    save_checkpoint(tmp_path / "b", {"w": torch.ones(3)}, {"model": {}}, kind="x")
    shutil.copy(tmp_path / "b" / "model.safetensors", tmp_path / "a" / "model.safetensors")
    with pytest.raises(CheckpointError, match="does not match meta.json"):
        load_checkpoint(tmp_path / "a")


@pytest.mark.slow
def test_nan_loss_stops_with_one_line_and_keeps_the_resume_state(push_data, tmp_path):
    result = train_gt3d(push_data, tmp_path / "nan", 50, extra=["--set", "train.lr=1e30"], check=False)
    assert result.returncode != 0
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("vismpc: error:") and "loss became" in last, last


@pytest.mark.slow
def test_old_train_commands_name_their_new_form():
    for old in (["train", "video", "--data", "d", "--out", "o", "--model", "sna"],
                ["train", "dynamics", "--data", "d", "--out", "o", "--method", "SDS"]):
        r = subprocess.run([*VISMPC, *old], env=ENV, capture_output=True, text=True)
        assert r.returncode != 0 and "vismpc train s" in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_auto_precision_is_bf16_only_where_the_hardware_has_it(monkeypatch):
    from vismpc import device

    assert device.resolve_precision("fp32") == "fp32" and device.resolve_precision("bf16") == "bf16"
    for native, expected in ((True, "bf16"), (False, "fp32")):
        monkeypatch.setattr(device, "cpu_has_native_bf16", lambda native=native: native)
        assert device.resolve_precision("auto", "cpu") == expected
        assert device.precision_dtype("auto") == {"bf16": torch.bfloat16, "fp32": torch.float32}[expected]
    with pytest.raises(ConfigError, match="unknown precision"):
        device.resolve_precision("fp16")
    with pytest.raises(ConfigError, match="auto, fp32 or bf16"):
        TrainConfig(steps=1, precision="fp16")


class _LineRecipe:
    """y = 2x + 1 by a one-unit linear model: the smallest recipe the trainer takes."""

    kind, select, fingerprint = "line", "loss", "in-memory"

    def __init__(self):
        self.x = torch.linspace(-1, 1, 16)[:, None]
        self.y = 2 * self.x + 1

    def build(self):
        return torch.nn.Linear(1, 1)

    def steps_per_epoch(self, batch_size):
        return 1

    def batch(self, ctx):
        return self.x, self.y

    def loss(self, model, batch, ctx):
        return torch.nn.functional.mse_loss(model(batch[0]), batch[1]), {}

    def evaluate(self, model, log, step):
        return {"loss": float(self.loss(model, (self.x, self.y), None)[0])}

    def checkpoint_config(self):
        return {}


def test_in_memory_training_fits_writes_nothing_and_leaves_the_global_rng(tmp_path, monkeypatch):
    from vismpc.train import train

    monkeypatch.chdir(tmp_path)
    torch.manual_seed(123)
    before = torch.get_rng_state()
    result = train(_LineRecipe(), None, TrainConfig(steps=300, batch_size=16, lr=0.05, device="cpu"), progress=False)
    assert torch.equal(torch.get_rng_state(), before)
    assert result.path is None and list(tmp_path.iterdir()) == []
    assert result.meta["training"]["steps"] == 300
    w, b = result.model.weight.item(), result.model.bias.item()
    assert abs(w - 2) < 0.05 and abs(b - 1) < 0.05, (w, b)
    again = train(_LineRecipe(), None, TrainConfig(steps=300, batch_size=16, lr=0.05, device="cpu"), progress=False)
    assert torch.equal(again.model.weight, result.model.weight)  # same seed, same fit


class _ValleyRecipe(_LineRecipe):
    """The line, validated by |step - 50|: best at step 50, worse after (a plateau that has turned)."""

    def evaluate(self, model, log, step):
        return {"loss": float(abs(step - 50))}


def test_patience_stops_at_the_plateau_as_a_finished_run_that_names_its_machine(tmp_path):
    from vismpc.checkpoint import load_checkpoint_meta
    from vismpc.device import describe_machine
    from vismpc.train import describe_training, run_key, train

    config = TrainConfig(steps=200, batch_size=16, lr=0.05, eval_every=10, patience=3, device="cpu")
    result = train(_ValleyRecipe(), tmp_path / "m", config, progress=False)
    t = load_checkpoint_meta(tmp_path / "m")["training"]
    assert t["finished"] and t["steps"] == 80 and t["best_step"] == 50 and t["total_steps"] == 200
    assert "3 evaluations" in t["plateau"] and "step 80 of 200" in t["plateau"] and not t["cut_short"]
    assert not (tmp_path / "m" / STATE_FILE).exists()
    assert [m["cpu"] for m in t["machines"]] == [describe_machine()["cpu"]] and t["machines"][0]["device"] == "cpu"
    assert "plateau" in describe_training(result.meta) and describe_machine()["cpu"] in describe_training(result.meta)
    assert train(_ValleyRecipe(), tmp_path / "m", config, progress=False).meta["training"]["steps"] == 80  # done
    # without patience the whole budget runs, and the run key is the one written before patience existed
    full = train(_ValleyRecipe(), None, TrainConfig(steps=200, batch_size=16, lr=0.05, eval_every=10, device="cpu"),
                 progress=False)
    assert full.meta["training"]["steps"] == 200 and full.meta["training"]["plateau"] is None
    assert "patience" not in run_key(_ValleyRecipe(), TrainConfig(steps=200))
    assert run_key(_ValleyRecipe(), config) != run_key(_ValleyRecipe(), TrainConfig(steps=200, eval_every=10,
                                                                                     batch_size=16, lr=0.05))
    with pytest.raises(ConfigError, match="patience must be >= 0"):
        TrainConfig(steps=1, patience=-1)


@pytest.mark.slow
def test_train_init_starts_from_a_finished_checkpoints_weights(push_data, tmp_path):
    train_gt3d(push_data, tmp_path / "a", 100)
    start = tmp_path / "a" / "dynamics"
    train_gt3d(push_data, tmp_path / "b", 1, extra=["--set", f"train.init={start}", "--set", "train.lr=1e-12"])
    b, a = weights(tmp_path / "b" / "dynamics"), weights(start)
    assert all(torch.allclose(b[k], a[k], atol=1e-6) for k in a)  # one step at lr 1e-12: the init's weights
    train_gt3d(push_data, tmp_path / "c", 1, extra=["--set", "train.lr=1e-12"])
    c = weights(tmp_path / "c" / "dynamics")
    assert not all(torch.allclose(c[k], a[k], atol=1e-3) for k in a)  # without it: the recipe's own init
    bad = train_gt3d(push_data, tmp_path / "d", 1, check=False,
                     extra=["--set", f"train.init={start}", "--set", "model.hidden=[16,16]"])
    assert bad.returncode != 0 and "do not fit this model" in bad.stderr and "Traceback" not in bad.stderr
    missing = train_gt3d(push_data, tmp_path / "e", 1, check=False, extra=["--set", f"train.init={tmp_path}"])
    assert missing.returncode != 0 and "not a vismpc checkpoint" in missing.stderr and "Traceback" not in missing.stderr


def _tiny_video(video_data, tmp_path, name, **execution):
    from vismpc.methods.video.model import VideoConfig, VideoTraining, train_video

    cfg = VideoConfig(model="sna", camera="top", height=16, width=16, channels=(4, 8), horizon=3, eval_windows=4,
                      val_fraction=0.25, ss_k=20.0, foresight_windows=0)
    run = TrainConfig(steps=6, batch_size=4, lr=3e-3, eval_every=6, precision="fp32", device="cpu", threads=1,
                      **execution)
    return train_video(video_data, tmp_path / name, VideoTraining(cfg, run), progress=False)


def test_execution_settings_are_not_part_of_the_run_and_keep_the_weights(video_data, tmp_path):
    """channels-last (and torch.compile, the slow test below) change how a run executes, not what it
    trains: the same run key (so a resume state carries across them) and weights equal to float noise."""
    from vismpc.methods.video.model import VideoConfig, VideoRecipe
    from vismpc.train import run_key

    recipe = VideoRecipe(video_data, VideoConfig(model="sna", camera="top", height=16, width=16, channels=(4, 8),
                                                 horizon=3, val_fraction=0.25, foresight_windows=0))
    plain = TrainConfig(steps=6)
    assert run_key(recipe, plain) == run_key(recipe, override(plain, {"channels_last": True, "compile": True}))
    assert run_key(recipe, plain) != run_key(recipe, override(plain, {"lr": 2e-3}))
    nchw = weights(_tiny_video(video_data, tmp_path, "nchw").path)
    cl = weights(_tiny_video(video_data, tmp_path, "cl", channels_last=True).path)
    for k in nchw:
        assert torch.allclose(nchw[k], cl[k], rtol=1e-4, atol=1e-5), k


@pytest.mark.slow
def test_a_compiled_training_step_trains_the_eager_steps_weights(video_data, tmp_path):
    eager = weights(_tiny_video(video_data, tmp_path, "eager").path)
    compiled = weights(_tiny_video(video_data, tmp_path, "compiled", compile=True).path)
    for k in eager:
        assert torch.allclose(eager[k], compiled[k], rtol=1e-3, atol=1e-5), k


def test_a_compiled_video_step_does_not_recompile_for_each_steps_teacher_probability(video_data):
    """Scheduled sampling changes its probability every step; passed as a float, torch.compile guarded on
    its value and recompiled every step until its limit (8), which cost the compiled path its speed."""
    from torch._dynamo.utils import counters

    from vismpc.methods.video.model import VideoConfig, VideoRecipe
    from vismpc.train import StepContext

    recipe = VideoRecipe(video_data, VideoConfig(model="sna", camera="top", height=16, width=16, channels=(4, 8),
                                                 horizon=3, val_fraction=0.25, ss_k=20.0, foresight_windows=0))
    torch._dynamo.reset()
    model = torch.compile(recipe.build(), backend="eager", dynamic=False)
    frames = []
    for step in (10, 20, 30):
        ctx = StepContext(step=step, epoch=0, index=step, total_steps=40, seed=0, batch_size=2,
                          device=torch.device("cpu"))
        recipe.loss(model, recipe.batch(ctx), ctx)
        frames.append(counters["frames"]["total"])
    assert frames[2] == frames[1], frames  # the third step's new probability compiled nothing new


def test_the_same_run_named_by_another_path_to_its_data_is_the_same_run(video_data, tmp_path, monkeypatch):
    """The run key holds the data by fingerprint, not by the path it was given by: the same command
    from another folder finds its finished checkpoint; a key written with the path (before) still does."""
    from vismpc.checkpoint import load_checkpoint_meta
    from vismpc.methods.video.model import VideoConfig, VideoRecipe
    from vismpc.train import run_key, train

    cfg = VideoConfig(model="sna", camera="top", height=16, width=16, channels=(4, 8), horizon=3, eval_windows=4,
                      val_fraction=0.25, ss_k=20.0, foresight_windows=0)
    run = TrainConfig(steps=2, batch_size=4, eval_every=2, precision="fp32", device="cpu", threads=1)
    out = tmp_path / "ckpt"
    first = train(VideoRecipe(video_data, cfg), out, run, progress=False)
    monkeypatch.chdir(video_data.parent)
    relative = VideoRecipe(Path(video_data.name), cfg)
    assert run_key(relative, run) == first.meta["training"]["run_key"]
    again = train(relative, out, run, progress=False)  # nothing to do: the same finished run
    assert again.meta["training"]["train_time_s"] == first.meta["training"]["train_time_s"]
    meta_path = out / "meta.json"
    meta = json.loads(meta_path.read_text())
    meta["training"]["run_key"] = run_key(VideoRecipe(video_data, cfg), run, legacy=True)  # as written before
    meta_path.write_text(json.dumps(meta))
    load_checkpoint_meta(out)  # still a valid checkpoint
    assert train(VideoRecipe(video_data, cfg), out, run, progress=False).meta["training"]["run_key"] == \
        meta["training"]["run_key"]
    with pytest.raises(ConfigError, match="another configuration"):
        train(VideoRecipe(video_data, cfg), out, override(run, {"lr": 5e-4}), progress=False)
