"""One path from a checkpoint to a plan (issue 40): the method registry resolves checkpoint
folders, the planner registry builds planners by name, `vismpc plan` plans any world model with
any registered planner, shows its progress and stops cleanly on SIGTERM."""

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

from test_cli import run_cli  # the CLI run in this process, (code, stdout, stderr)
from vismpc.actions import ActionSpec
from vismpc.errors import CheckpointError, ConfigError
from vismpc.mpc import KEYPOINT, QUICK, PlanSettings, planner_config
from vismpc.planning import PLANNERS, CEMConfig, MPPIConfig, PlannerBase, make_planner, register_planner
from vismpc.registry import method_of

ASSETS = Path(__file__).resolve().parents[1] / "assets" / "demo"
SNA, SDS, REGISTRATION = ASSETS / "sna-angled", ASSETS / "top-down-sds", ASSETS / "registration-angled"
CLI = [sys.executable, "-m", "vismpc"]


def test_method_of_reads_which_method_wrote_a_checkpoint(tmp_path):
    assert method_of(SNA).name == "sna" and method_of(SNA).family == "video"
    assert method_of(SDS).name == "sds" and method_of(SDS).label == "SDS" and method_of(SDS).planner == "mppi"
    assert method_of(REGISTRATION).name == "registration" and not method_of(REGISTRATION).plans
    with pytest.raises(CheckpointError, match="no such checkpoint folder"):
        method_of(tmp_path / "missing")
    with pytest.raises(CheckpointError, match="not a checkpoint folder"):
        method_of(tmp_path)
    with pytest.raises(CheckpointError, match="give the folder above it"):
        method_of(SDS / "dynamics")


def test_settings_give_the_papers_planners_unchanged():
    """The registry path builds exactly the configs the entry points built by hand before."""
    assert planner_config(QUICK) == CEMConfig(horizon=5, population=64, elites=6, iterations=2)
    assert planner_config(PlanSettings()) == CEMConfig(horizon=5, population=200, elites=10, iterations=3)
    assert planner_config(KEYPOINT) == MPPIConfig()
    assert planner_config(QUICK.with_planner("mppi", {"samples": 50})) == MPPIConfig(horizon=5, iterations=2,
                                                                                      samples=50)


def test_unknown_planner_or_field_is_one_line():
    with pytest.raises(ConfigError, match="unknown planner 'nope': choose one of cem, icem, mppi, random, gradient"):
        QUICK.with_planner("nope")
    with pytest.raises(ConfigError, match="planner cem: unknown key"):
        QUICK.with_planner("cem", {"temperature": 3.0})


@dataclass
class ToyConfig:
    horizon: int = 5
    action: float = 0.5


class ToyPlanner(PlannerBase):
    """Always the same sequence: `action` in every continuous dim (to see it was the one used)."""

    calls = 0

    def __init__(self, spec: ActionSpec, config: ToyConfig | None = None, device="cpu", seed: int = 0) -> None:
        self.config = config or ToyConfig()
        super().__init__(spec, self.config.horizon, device, seed=seed)

    def plan(self, objective, warm_start=None):
        ToyPlanner.calls += 1
        self.reset_best()
        actions = torch.full((1, self.horizon, self.spec.size), self.config.action)
        self.evaluate(objective, actions)
        return self.best()


@pytest.fixture
def toy_planner():
    register_planner("toy", ToyPlanner, ToyConfig, "a test's planner")
    yield
    del PLANNERS["toy"]


def test_a_new_planner_is_one_class_and_one_registration(toy_planner, monkeypatch, capsys, tmp_path):
    spec = ActionSpec.box([-1, -1], [1, 1])
    assert isinstance(make_planner("toy", spec, {"horizon": 3}), ToyPlanner)
    ToyPlanner.calls = 0
    code, out, err = run_cli(monkeypatch, capsys, "plan", "--model", str(SNA), "--planner", "toy",
                             "--set", "planner.action=0.25", "--plans", "2", "--out", str(tmp_path / "toy.gif"),
                             "--device", "cpu")
    assert code == 0, err
    assert ToyPlanner.calls == 2 and (tmp_path / "toy.gif").is_file()
    assert "designated pixel to goal (ground truth)" in out


def test_plan_takes_a_keypoint_checkpoint(monkeypatch, capsys, tmp_path):
    code, out, err = run_cli(monkeypatch, capsys, "plan", "--model", str(SDS), "--seed", "1", "--plans", "3",
                             "--set", "planner.samples=64", "--set", "planner.iterations=1",
                             "--out", str(tmp_path / "kp.gif"), "--device", "cpu")
    assert code == 0, err
    assert "keypoint MPC (SDS, mppi): object pose error" in out and "in 3 steps" in out
    assert (tmp_path / "kp.gif").is_file()
    assert "plan (SDS)" in err  # the progress bar


@pytest.mark.parametrize("args, message", [
    (["--planner", "nope"], "unknown planner 'nope': choose one of cem, icem, mppi"),
    (["--set", "planner.nope=1"], "planner icem: unknown key(s) nope"),  # the pusher scene plans with iCEM
    (["--set", "population=1"], "this command takes planner.FIELD=VALUE"),
    (["--model", str(REGISTRATION)], "not a world model to plan with"),
    (["--model", str(SDS), "--cost", "goal_point"], "cost: Visual Foresight settings, not for a keypoint model"),
    (["--model", str(SDS), "--start-pixel", "3,4"], "a SDS model plans keypoint task --seed"),
])
def test_plan_refuses_bad_planning_input_in_one_line(monkeypatch, capsys, tmp_path, args, message):
    code, out, err = run_cli(monkeypatch, capsys, "plan", *args, "--plans", "1", "--out", str(tmp_path / "x.gif"))
    assert code != 0 and "Traceback" not in err
    assert message in err, err
    assert not (tmp_path / "x.gif").exists()


@pytest.mark.parametrize("name", ["scene.png", "scene.gif"])
def test_show_writes_the_png_where_out_says(monkeypatch, capsys, tmp_path, name):
    code, out, err = run_cli(monkeypatch, capsys, "plan", "--show", "--out", str(tmp_path / name))
    assert code == 0, err
    assert (tmp_path / "scene.png").is_file() and f"wrote {tmp_path / 'scene.png'}" in out


@pytest.mark.slow
def test_sigterm_mid_plan_keeps_the_partial_gif_and_the_summary(tmp_path):
    """A real process: progress lines appear while it plans; SIGTERM stops it after the current
    step with the GIF so far, the summary line and a non-zero exit, no traceback."""
    gif = tmp_path / "stopped.gif"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([*CLI, "plan", "--model", str(SNA), "--plans", "200", "--out", str(gif), "--device",
                             "cpu", "--set", "planner.population=8", "--set", "planner.elites=2",
                             "--set", "planner.iterations=1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env)
    seen, deadline = "", time.monotonic() + 300
    while "2/200" not in seen and time.monotonic() < deadline and proc.poll() is None:
        seen += os.read(proc.stderr.fileno(), 4096).decode(errors="replace")
    assert "/200" in seen and "plan=" in seen, seen  # the progress bar, with each plan's time
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    err = seen + err
    assert proc.returncode == 143, err
    assert "Traceback" not in err
    assert "stopped by SIGTERM after" in err
    assert "designated pixel to goal (ground truth)" in out and f"wrote {gif}" in out
    assert gif.is_file() and gif.stat().st_size > 0


def test_projected_robot_is_where_the_pusher_projects_and_a_negative_reach_fails():
    """The reach term's robot pixel: the model's robot x-y projected through the scene camera agrees
    with the projected pusher in the image; a negative reach weight fails."""
    import numpy as np
    import torch

    from vismpc.envs.visual_tasks import make_benchmark_env, robot_pixel, sample_anywhere_task
    from vismpc.mpc import ProjectedRobot, plan_settings, projected_robot

    env = make_benchmark_env()
    try:
        task = sample_anywhere_task(env, 123)
        env.set_state(task.state)
        world = type("W", (), {"config": type("C", (), {"camera": env.camera_names[0]})(),
                               "size": (32, 32), "obs_size": (64, 64)})()
        proj = projected_robot(env, world)
        assert isinstance(proj, ProjectedRobot)
        robot = torch.tensor(env.robot_state(), dtype=torch.float32)[None, None]  # [1,1,4]
        pix = proj(type("P", (), {"robot": robot})())[0, 0].numpy()
        np.testing.assert_allclose((pix + 0.5) / 0.5 - 0.5, robot_pixel(env), atol=1e-3)
    finally:
        env.close()
    with pytest.raises(ConfigError, match="reach"):
        plan_settings("assets/demo/sna-angled", changes={"reach": -1.0})


def test_anywhere_tasks_are_user_scenes_in_the_band_and_their_own_stream():
    import numpy as np

    from vismpc.envs.visual_tasks import make_benchmark_env, sample_anywhere_task, sample_pushing_task

    env = make_benchmark_env()
    try:
        tasks = [sample_anywhere_task(env, 10_000 + i) for i in range(4)]
        again = sample_anywhere_task(env, 10_000)
        pushing = sample_pushing_task(env, 10_000)
    finally:
        env.close()
    for t in tasks:
        assert 20.0 <= np.linalg.norm(t.designated[0] - t.goals[0]) <= 30.0
    np.testing.assert_array_equal(again.goals, tasks[0].goals)  # seeded
    assert not np.allclose(pushing.designated, tasks[0].designated)  # not the pushing suite's scene
    assert len({t.objects[0] for t in tasks}) >= 1


def test_the_reach_term_brings_the_pusher_to_the_pushing_spot_with_the_shipped_sna():
    """iCEM with a dominant reach term on an `anywhere` task: after three MPC steps the real pusher
    is nearer the spot behind the object than it started; the result counts rollouts and motion."""
    import numpy as np

    from vismpc.envs.visual_tasks import make_benchmark_env, object_pixels, robot_pixel, sample_anywhere_task
    from vismpc.mpc import REACH_OFFSET_PX, PlanSettings, load_world, run_pixel_task

    env = make_benchmark_env()
    try:
        task = sample_anywhere_task(env, 41)
        settings = PlanSettings(planner="icem", population=40, elites=6, iterations=2, plans=3, reach=10.0)
        world = load_world("assets/demo/sna-angled", settings, env=env)

        def gap():
            obj = object_pixels(env)[task.objects[0]]
            away = (task.goals[0] - obj) / np.linalg.norm(task.goals[0] - obj)
            return np.linalg.norm(robot_pixel(env) - (obj - REACH_OFFSET_PX * away))
        env.set_state(task.state)
        before = gap()
        result = run_pixel_task(env, task, world, settings)
        after = gap()
    finally:
        env.close()
    assert after < before - 3.0, (before, after)
    assert result.rollouts == [40 + 32] * 3 and result.moved_cm is not None and result.moved_cm >= 0
