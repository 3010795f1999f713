"""Ground truth and evaluation for any env (issue 43, part 1): a user's ground-truth hook in each of
its forms, `vismpc evaluate --env gym:<id>` with every row on a tiny pure-Python env, one-line
errors for bad hooks, and `dataset info`'s object motion from the recorded ground truth."""

import json
import re
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest

from test_cli import run_cli
from vismpc.data.collect import collect
from vismpc.envs.adapters import GymEnvSpec
from vismpc.envs.ground_truth import object_pixels, pixel_task_truth
from vismpc.errors import ConfigError
from vismpc.mpc import QUICK

TINY = {"model.channels": (4, 8), "model.horizon": 2, "model.eval_windows": 4, "train.batch_size": 2,
        "train.eval_every": 3, "train.steps": 3}
HOOK = "test_external_evaluate:block_pixel"


class Block(gym.Env):
    """A 16x16 image observation: a white agent dot moved by velocity actions (2 px per unit) pushes
    a red block (moved by the agent's step while the agent is within 2.5 px of it)."""

    metadata = {"render_modes": []}

    def __init__(self):
        self.observation_space = gym.spaces.Box(0, 255, (16, 16, 3), np.uint8)
        self.action_space = gym.spaces.Box(-1, 1, (2,), np.float32)

    def _obs(self):
        img = np.zeros((16, 16, 3), np.uint8)
        r, c = np.round(self.block).astype(int)
        img[max(r - 1, 0):r + 2, max(c - 1, 0):c + 2] = (255, 0, 0)
        r, c = np.round(self.agent).astype(int)
        img[r, c] = 255
        return img

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.agent, self.block, self.t = self.np_random.uniform(2, 13, 2), self.np_random.uniform(5, 10, 2), 0
        return self._obs(), {}

    def step(self, action):
        move = 2.0 * np.clip(action, -1, 1)
        self.agent = np.clip(self.agent + move, 0, 15)
        if np.linalg.norm(self.agent - self.block) < 2.5:
            self.block = np.clip(self.block + move, 0, 15)
        self.t += 1
        return self._obs(), 0.0, False, False, {}


class Drifter(Block):
    """Block whose block moves 1 px right at every second step, whatever the agent does, and whose
    agent moves 1.5 px right at every step (wrapping round), so the image changes at every step."""

    def step(self, action):
        self.agent = np.array([self.agent[0], (self.agent[1] + 1.5) % 15])
        self.t += 1
        if self.t % 2 == 0:
            self.block = self.block + np.array([0.0, 1.0])
        return self._obs(), 0.0, False, False, {}


for name, cls in (("VismpcBlock-v0", Block), ("VismpcDrifter-v0", Drifter)):
    if name not in gym.registry:
        gym.register(name, entry_point=cls)
BLOCK = GymEnvSpec("VismpcBlock-v0")


def block_pixel(env):
    """The ground-truth hook: the block's (row, col), one object."""
    return env.unwrapped.block.copy()


def bad_shape(env):
    return np.zeros((1, 4))


def nan_pixel(env):
    return [np.nan, 1.0]


def near_block(env, seed):
    """A task sampler: the designated pixel on the block, its goal 3 px to the right (inside the image)."""
    r, c = env.object_pixels()[0]
    return {"designated": [[r, c]], "goals": [[r, min(c + 3.0, 15.0)]]}


def action_pixel(env, world):
    """A robot-pixel hook: the robot's pixel from the predicted robot state (Block's: the last action, in
    [-1,1]^2) spread over the model's image; the pushing spot 1 px behind the block."""
    size = world.size[0]
    return (lambda pred: (pred.robot[..., :2].float() + 1) * (size - 1) / 2), 1.0


def no_offset(env, world):
    return lambda pred: pred.robot[..., :2], float("nan")


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny SNA on Block episodes collected without ground truth (evaluate adds it)."""
    from vismpc.api import train_method

    root = tmp_path_factory.mktemp("external")
    collect(BLOCK, root / "block.zarr", episodes=2, length=6, progress=False)
    train_method("sna", root / "block.zarr", root / "sna", "external", TINY, progress=False)
    return root


def test_ground_truth_forms_become_pixels_of_the_first_camera():
    camera = {"name": "cam", "K": [[10.0, 0, 8], [0, 10.0, 8], [0, 0, 1]], "world_from_camera": np.eye(4).tolist()}
    ask = lambda: camera  # noqa: E731
    assert np.allclose(object_pixels([3.0, 4.0], ask), [[3, 4]])
    assert np.allclose(object_pixels(np.array([[1.0, 2.0], [5.0, 6.0]]), ask), [[1, 2], [5, 6]])
    # world points (x right, y down, z forward in this camera): row = 8 + 10 y / z, col = 8 + 10 x / z
    assert np.allclose(object_pixels([[0.2, -0.1, 1.0]], ask), [[7, 10]])
    other = {**camera, "K": [[20.0, 0, 8], [0, 20.0, 8], [0, 0, 1]]}
    assert np.allclose(object_pixels(([[0.2, -0.1, 1.0]], other), lambda: None), [[6, 12]])
    assert np.allclose(object_pixels({"a": [0.0, 0.0, 2.0], "b": [0.2, 0.2, 1.0]}, ask), [[8, 8], [10, 10]])
    for value, message in (([[1.0, 2.0, 3.0, 4.0]], r"returned shape \[1, 4\]"), ([], r"returned shape"),
                           ({"a": [1, 2], "b": [1, 2, 3]}, "sizes"), ([np.inf, 2.0], "non-finite"),
                           ("abc", "not numbers"), (([[1.0, 2.0]], camera), "a camera is for world points")):
        with pytest.raises(ConfigError, match=message):
            object_pixels(value, ask, "h")
    with pytest.raises(ConfigError, match="has no K and world_from_camera"):
        object_pixels([[0.0, 0.0, 1.0]], lambda: {"name": "pixels"}, "h")
    truth = pixel_task_truth([[0, 1]], [[0, 4]], [[0, 0], [9, 9]], [[0, 3], [9, 9]])  # follows object 0, +1 col
    assert truth["start_dist_px"].tolist() == [3.0] and truth["final_dist_px"].tolist() == [0.0]


def test_the_hook_output_is_in_every_info_and_recorded_and_dataset_info_counts_object_motion(tmp_path, monkeypatch,
                                                                                             capsys):
    from vismpc.data.store import EpisodeStore

    env = GymEnvSpec("VismpcBlock-v0", ground_truth=HOOK).make()
    _, info = env.reset(seed=0)
    assert np.allclose(info["object_pixels"], [env.unwrapped.block]) and env.object_pixels().shape == (1, 2)
    code, out, err = run_cli(monkeypatch, capsys, "collect", "--env", "gym:VismpcDrifter-v0", "--ground-truth", HOOK,
                             "--episodes", "2", "--length", "5", "--out", str(tmp_path / "d.zarr"))
    assert code == 0, err
    store = EpisodeStore.open(tmp_path / "d.zarr")
    assert store.array("object_pixels").shape == (10, 1, 2) and store.attrs["gym"]["ground_truth"] == HOOK
    info = store.info()  # the block moves at steps 2 and 4 of the 4 per episode; the agent at every step
    assert info["object_motion_fraction"] == 0.5 and info["object_motion_from"] == "object_pixels"
    assert store.image_motion_fraction() == 1.0  # the image: the agent's motion counts
    code, out, err = run_cli(monkeypatch, capsys, "dataset", "info", str(tmp_path / "d.zarr"))
    assert code == 0 and "an object moves in 50.0% of steps (ground truth: the objects' pixels" in out
    collect(BLOCK, tmp_path / "none.zarr", episodes=1, length=3, progress=False)
    code, out, err = run_cli(monkeypatch, capsys, "dataset", "info", str(tmp_path / "none.zarr"))
    assert "the image changes in" in out and "--ground-truth module:function" in out


@pytest.mark.parametrize("hook, message", [
    ("test_external_evaluate", "name it as module:function"),
    ("no_such_module_zz:f", "cannot import 'no_such_module_zz'"),
    ("test_external_evaluate:nothing_here", "has no 'nothing_here'"),
    ("test_external_evaluate:bad_shape", r"returned shape \[1, 4\]: give \[O,2\] pixels"),
    ("test_external_evaluate:nan_pixel", "returned a non-finite position"),
])
def test_a_bad_ground_truth_hook_is_one_line(tmp_path, monkeypatch, capsys, hook, message):
    code, out, err = run_cli(monkeypatch, capsys, "collect", "--env", "gym:VismpcBlock-v0", "--ground-truth", hook,
                             "--episodes", "1", "--length", "3", "--out", str(tmp_path / "d.zarr"))
    assert code == 1 and len(err.strip().splitlines()) == 1 and err.startswith("vismpc: error: ")
    assert re.search(message, err), err
    assert not (tmp_path / "d.zarr").exists()


def test_evaluate_on_an_external_env_writes_every_row_scored_by_the_users_ground_truth(trained, monkeypatch, capsys):
    out = trained / "report"
    code, stdout, err = run_cli(
        monkeypatch, capsys, "evaluate", "--env", "gym:VismpcBlock-v0", "--model", str(trained / "sna"),
        "--ground-truth", HOOK, "--task-sampler", "test_external_evaluate:near_block", "--pairs", "2",
        "--steps", "1", "--set", "planner.population=8", "--set", "planner.elites=2", "--device", "cpu",
        "--out", str(out))
    assert code == 0, err
    report = json.loads(out.with_suffix(".json").read_text())
    assert list(report["rows"]) == ["video", "random", "collection_policy", "hold"]
    for name, row in report["rows"].items():
        assert {"final_dist", "start_dist", "gain", "success_rate", "belief_error", "plan_s", "n"} <= set(row)
        assert row["n"] == 2 and len(row["final_dist"]) == 2 and 0 <= row["success_rate"] <= 1
        assert (row["belief_error"] is None) == (name != "video")
        assert row["start_dist"][0] == pytest.approx(3.0)  # every row starts from the same tasks
    assert report["steps"] == 3 and report["ground_truth"] == HOOK and report["success_px"] == 1.6
    assert report["success"] == "final distance <= 1.6 px"  # the env reports no success of its own
    assert [t["seed"] for t in report["tasks"]] == [0, 1]
    table = out.with_suffix(".md").read_text()
    for label in ("video (sna + cem)", "| random |", "| collection_policy |", "| hold |"):
        assert label in table and label in stdout
    assert f"wrote {out}.json, {out}.md" in stdout

    from vismpc.api import plan_in_env  # `plan` scores with the same ground truth

    env = GymEnvSpec("VismpcBlock-v0", ground_truth=HOOK).make()
    r, c = env.reset(seed=0)[1]["object_pixels"][0]
    result = plan_in_env(trained / "sna", env, [[r, c]], [[r, min(c + 3, 15)]], seed=0, device="cpu",
                         settings=replace(QUICK, population=8, elites=2, plans=1))
    assert result["true_dist_px"][0] == pytest.approx([3.0]) and "(ground truth)" in result["summary"]


def test_evaluate_says_in_one_line_what_is_missing(trained, monkeypatch, capsys):
    model = str(trained / "sna")
    base = ["evaluate", "--env", "gym:VismpcBlock-v0", "--model", model, "--device", "cpu"]
    for extra, message in (
            (["--start-pixel", "5,5", "--goal-pixel", "5,8"], "needs the env's ground truth: give --ground-truth"),
            (["--ground-truth", "test_external_evaluate:nan_pixel", "--start-pixel", "5,5", "--goal-pixel", "5,8"],
             "non-finite position"),
            (["--ground-truth", HOOK], "give tasks as --task-sampler module:function or as --start-pixel"),
            (["--ground-truth", HOOK, "--start-pixel", "5,5", "--goal-pixel", "5,30"], "outside the 16x16 image"),
            (["--ground-truth", HOOK, "--task-sampler", "test_external_evaluate:block_pixel"],
             "task sampler test_external_evaluate:block_pixel raised TypeError")):
        code, out, err = run_cli(monkeypatch, capsys, *base, *extra)
        assert code != 0 and len(err.strip().splitlines()) == 1 and message in err, (extra, err)
    code, out, err = run_cli(monkeypatch, capsys, "evaluate", "--model", model)
    assert code == 1 and "--model: only with --env gym:<id>" in err


def test_evaluate_retries_with_registration_and_reaches_through_a_robot_pixel_hook(trained, monkeypatch, capsys):
    registration = trained / "registration"
    train = ["train", "registration", "--data", str(trained / "block.zarr"), "--out", str(registration), "--steps",
             "2", "--set", "model.channels=[4,8,8]", "--set", "train.batch_size=2", "--set", "train.eval_every=2",
             "--set", "model.eval_pairs=4"]
    code, _, err = run_cli(monkeypatch, capsys, *train)
    assert code != 0 and "no camera 'angled_south' (has " in err and "choose one with --camera" in err
    code, _, err = run_cli(monkeypatch, capsys, *train, "--camera", BLOCK.resolved().images[0])
    assert code == 0, err
    base = ["evaluate", "--env", "gym:VismpcBlock-v0", "--model", str(trained / "sna"), "--ground-truth", HOOK,
            "--task-sampler", "test_external_evaluate:near_block", "--pairs", "1", "--steps", "2",
            "--set", "planner.population=8", "--set", "planner.elites=2", "--device", "cpu"]
    out = trained / "retrying"
    code, stdout, err = run_cli(monkeypatch, capsys, *base, "--tracker", "registration", "--registration",
                                str(registration), "--reach", "1", "--robot-pixel",
                                "test_external_evaluate:action_pixel", "--out", str(out))
    assert code == 0, err
    report = json.loads(out.with_suffix(".json").read_text())
    settings = report["settings"]
    assert (settings["tracker"], settings["registration"], settings["reach"]) == ("registration", str(registration),
                                                                                 1.0)
    assert report["rows"]["video"]["belief_error"] is not None  # registration's estimate, scored against the truth
    assert "| video (sna + cem + reach, registration) |" in stdout
    for extra, message in (
            (["--reach", "1"], "the reach term on an external env needs where the robot is in the image"),
            (["--tracker", "registration"], "tracker 'registration' needs a registration network trained on the env"),
            (["--tracker", "oracle"], "tracker 'oracle' on an external env: choose one of propagation, registration"),
            (["--reach", "1", "--robot-pixel", "test_external_evaluate:no_offset"],
             "robot pixel hook test_external_evaluate:no_offset: the offset must be a finite number")):
        code, _, err = run_cli(monkeypatch, capsys, *base, *extra, "--out", str(trained / "bad"))
        errors = [line for line in err.splitlines() if "error" in line]  # (the hook's answer: after the bar starts)
        assert code != 0 and len(errors) == 1 and message in errors[0], (extra, err)
    code, _, err = run_cli(monkeypatch, capsys, *base, "--reach", "1", "--robot-pixel", "test_external_evaluate:nosuch")
    assert code != 0 and len(err.strip().splitlines()) == 1 and "has no 'nosuch'" in err  # before any episode
    code, stdout, err = run_cli(  # `plan` retries the same way
        monkeypatch, capsys, "plan", "--env", "gym:VismpcBlock-v0", "--model", str(trained / "sna"), "--ground-truth",
        HOOK, "--start-pixel", "8,8", "--goal-pixel", "8,11", "--seed", "0", "--plans", "1", "--tracker",
        "registration", "--registration", str(registration), "--set", "planner.population=8", "--set",
        "planner.elites=2", "--device", "cpu", "--out", str(trained / "plan.gif"))
    assert code == 0 and (trained / "plan.gif").is_file(), err
    code, _, err = run_cli(monkeypatch, capsys, "plan", "--env", "gym:VismpcBlock-v0", "--model", str(trained / "sna"),
                           "--start-pixel", "8,8", "--goal-pixel", "8,11", "--tracker", "registration")
    assert code != 0 and "needs a registration network trained on the env's data" in err  # not the shipped one
    code, _, err = run_cli(monkeypatch, capsys, "evaluate", "--tracker", "registration")
    assert code == 1 and "--tracker: only with --env gym:<id>" in err


def test_success_is_the_envs_own_flag_where_it_reports_one():
    from vismpc.control import EpisodeRecord
    from vismpc.evaluate.external import PixelGoalTask, score

    task = PixelGoalTask(0, ((0.0, 1.0),), ((0.0, 4.0),))
    moved = {"object_pixels": np.array([[0.0, 3.0]])}
    episode = EpisodeRecord([], [], False, {"object_pixels": np.array([[0.0, 0.0]])}, {**moved, "success": False})
    s = score(episode, task, success_px=1.0)
    assert (s["start_dist"], s["final_dist"], s["gain"]) == (3.0, 0.0, 3.0)
    assert s["success"] is False and s["success_from_env"]  # the env's flag wins over the distance
    episode.final_info = moved
    assert score(episode, task, success_px=1.0)["success"] is True
