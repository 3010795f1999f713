"""Interaction-seeking collection (issue 43, part 2): on a tiny pure-Python env where a robot blob
pushes a block, the seeking policy's data moves the block in a clearly larger fraction of steps than
random data of the same size and seeds; the robot's region is learned from random data; the cost is
hand-checked; `vismpc collect --policy seeking --model CKPT` runs end to end and resumes, and bad
options are one line."""

import json
import re

import gymnasium as gym
import numpy as np
import pytest
import torch

from test_cli import run_cli
from vismpc.costs import interaction_cost
from vismpc.data.collect import collect
from vismpc.data.robot_region import RobotRegion
from vismpc.data.store import EpisodeStore
from vismpc.envs.adapters import GymEnvSpec, env_action_spec
from vismpc.errors import VismpcWarning
from vismpc.seeking import POOR_REGION_IOU, SeekingPolicy, attraction_map, object_motion

SIZE, STEP = 20, 1.5  # image side (px); robot motion per unit action and step (px)
HOOK = "test_seeking:block_pixel"
TINY = {"model.channels": (4, 8), "model.horizon": 2, "model.eval_windows": 4, "train.batch_size": 2,
        "train.eval_every": 3, "train.steps": 3}
CHEAP = {"policy.population": 8, "policy.elites": 2, "policy.iterations": 1, "policy.blocks": 2}


def overlaps(robot, block) -> bool:
    """The 3x3 robot and the 4x4 block (centres, (row, col)) overlap."""
    return bool(np.all(np.abs(np.asarray(robot) - np.asarray(block)) < 3.5))


def render(robot, block) -> np.ndarray:
    """`[SIZE,SIZE,3]` uint8: black floor, a red 4x4 block, the white 3x3 robot on top."""
    img = np.zeros((SIZE, SIZE, 3), np.uint8)
    r, c = np.floor(np.asarray(block) - 1.0).astype(int)
    img[max(r, 0):r + 4, max(c, 0):c + 4] = (220, 30, 30)
    r, c = np.round(robot).astype(int)
    img[max(r - 1, 0):r + 2, max(c - 1, 0):c + 2] = 255
    return img


class Nudge(gym.Env):
    """A robot blob moved by velocity actions (STEP px per unit) and a block that moves only when the
    robot pushes it (by the robot's step, when the robot's new place would overlap it). Observation:
    the image and the robot's position."""

    metadata = {"render_modes": []}

    def __init__(self):
        self.observation_space = gym.spaces.Dict({
            "image": gym.spaces.Box(0, 255, (SIZE, SIZE, 3), np.uint8),
            "position": gym.spaces.Box(0, SIZE - 1, (2,), np.float32)})
        self.action_space = gym.spaces.Box(-1, 1, (2,), np.float32)

    def _obs(self):
        return {"image": render(self.robot, self.block), "position": self.robot.astype(np.float32)}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.block = self.np_random.uniform(4, SIZE - 5, 2)
        self.robot = self.block
        while np.linalg.norm(self.robot - self.block) < 6:
            self.robot = self.np_random.uniform(1, SIZE - 2, 2)
        return self._obs(), {}

    def step(self, action):
        new = np.clip(self.robot + STEP * np.clip(action, -1, 1), 1, SIZE - 2)
        if overlaps(new, self.block):
            self.block = np.clip(self.block + new - self.robot, 1.5, SIZE - 2.5)
        self.robot = new
        return self._obs(), 0.0, False, False, {}


if "VismpcSeekNudge-v0" not in gym.registry:
    gym.register("VismpcSeekNudge-v0", entry_point=Nudge)
NUDGE = GymEnvSpec("VismpcSeekNudge-v0", images=("image",), proprio="position", ground_truth=HOOK)


def block_pixel(env):
    """The ground-truth hook: the block's (row, col)."""
    return env.unwrapped.block.copy()


class RobotOnlyPredictor:
    """A world model that knows how the robot moves and nothing of the block (what a model trained on
    random data learns first): the image now with the robot drawn where the actions take it."""

    size, context, repeat = (SIZE, SIZE), 1, 1

    def observe(self, obs):
        last = obs[-1]
        scene = last["rgb"]["image"].copy()
        r, c = np.round(last["robot"]).astype(int)
        scene[max(r - 1, 0):r + 2, max(c - 1, 0):c + 2] = 0  # the robot erased
        return torch.from_numpy(scene).permute(2, 0, 1).float() / 255, torch.as_tensor(last["robot"])

    def positions(self, start: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Robot positions `[B,H,2]` after each action (clipped as the env clips them)."""
        out, p = [], start.expand(actions.shape[0], 2)
        for t in range(actions.shape[1]):
            p = (p + STEP * actions[:, t].clamp(-1, 1)).clamp(1, SIZE - 2)
            out.append(p)
        return torch.stack(out, 1)

    def draw(self, images: torch.Tensor, corners: torch.Tensor, side: int, colour) -> torch.Tensor:
        """`images [B,H,3,h,w]` with squares of `side` px from `corners [B,H,2]` (integers) painted `colour`."""
        grid = torch.arange(SIZE, dtype=torch.float32)
        rows, cols = ((grid >= corners[..., i:i + 1]) & (grid < corners[..., i:i + 1] + side) for i in (0, 1))
        inside = (rows[..., :, None] & cols[..., None, :])[:, :, None]  # [B,H,1,h,w]
        return torch.where(inside, torch.tensor(colour, dtype=torch.float32).view(3, 1, 1), images)

    def rollout(self, state, actions):
        scene, robot = state
        robots = self.positions(robot, actions.float())
        images = scene.expand(*robots.shape[:2], 3, SIZE, SIZE)
        return Prediction(self.draw(images, robots.round() - 1, 3, (1.0, 1.0, 1.0)), robots)


class PushPredictor(RobotOnlyPredictor):
    """A world model that knows the pushes too (the env's rule, the block found by its colour)."""

    def observe(self, obs):
        scene, robot = super().observe(obs)
        red = (scene[0] > 0.5) & (scene[1] < 0.5)
        block = torch.nonzero(red).float().mean(0) if red.any() else torch.full((2,), -100.0)
        return scene * ~red, robot, block

    def rollout(self, state, actions):
        scene, robot, block = state
        robots = self.positions(robot, actions.float())
        before = torch.cat([robot.expand(len(robots), 1, 2), robots[:, :-1]], 1)
        blocks, b = [], block.expand(len(robots), 2)
        for t in range(robots.shape[1]):
            push = ((robots[:, t] - b).abs() < 3.5).all(-1, keepdim=True)
            b = torch.where(push, (b + robots[:, t] - before[:, t]).clamp(1.5, SIZE - 2.5), b)
            blocks.append(b)
        images = scene.expand(*robots.shape[:2], 3, SIZE, SIZE)
        images = self.draw(images, (torch.stack(blocks, 1) - 1).floor(), 4, (220 / 255, 30 / 255, 30 / 255))
        return Prediction(self.draw(images, robots.round() - 1, 3, (1.0, 1.0, 1.0)), robots)


class Prediction:
    def __init__(self, images, robot):
        self.images, self.robot = images, robot


@pytest.fixture(scope="module")
def random_data(tmp_path_factory):
    """Random Nudge episodes (the env's collection policy) and the robot region learned from them."""
    root = tmp_path_factory.mktemp("seeking")
    store = collect(NUDGE, root / "random.zarr", episodes=24, length=20, progress=False)
    return root, store, RobotRegion.fit(store, (SIZE, SIZE), "image")


def test_the_robot_region_is_learned_from_random_data_without_labels(random_data, tmp_path):
    _, _, region = random_data
    assert region.quality > 0.6  # held-out frames: where the robot is, from its position alone
    mask = region(torch.tensor([[5.0, 12.0]]))[0]
    assert mask[5, 12] > 0.8 and mask[15, 3] < 0.05 and mask.sum() < 40  # the 3x3 robot, grown by 1 px
    assert region.background.abs().max() < 0.05  # the floor: robot and blocks gone from the median
    # without a proprio the robot vector is the last action: it cannot say where the robot is
    blind = collect(GymEnvSpec("VismpcSeekNudge-v0", images=("image",)), tmp_path / "b.zarr", episodes=12, length=20,
                    progress=False)
    assert RobotRegion.fit(blind, (SIZE, SIZE)).quality < POOR_REGION_IOU


def test_novelty_is_about_one_for_visited_robot_states_and_grows_beyond_them(random_data):
    from types import SimpleNamespace

    from vismpc.costs import InteractionCost

    _, _, region = random_data
    visited = region.robot[:50] * region.std + region.mean  # the references themselves, in the env's units
    far = region.mean + 10 * region.std  # ten standard deviations from the mean in every entry
    nu_visited, nu_far = region.novelty(visited), region.novelty(far[None])
    assert nu_visited.shape == (50,) and 0 < nu_visited.median() <= 1.5
    assert nu_far[0] > 10 * nu_visited.median()
    # the cost's term: a plan predicted into an unvisited state costs less, capped
    images = torch.zeros(2, 1, 3, SIZE, SIZE)
    goal = SimpleNamespace(image=torch.zeros(3, SIZE, SIZE), robot_mask=torch.zeros(SIZE, SIZE),
                           attraction=torch.zeros(SIZE, SIZE))
    pred = SimpleNamespace(images=images, robot=torch.stack([visited[:1], far[None]]))  # [2,1,R]
    off, on = InteractionCost(region), InteractionCost(region, novelty=1.0, novelty_cap=3.0)
    assert off(pred, goal).abs().max() < 1e-6  # no images moved, no contact, novelty off
    cost = on(pred, goal)
    assert cost[1] == pytest.approx(-3.0) and cost[0] > cost[1]


def test_the_interaction_cost_by_hand():
    image, mask = torch.zeros(3, 2, 2), torch.tensor([[1.0, 0.0], [0.0, 0.0]])  # the robot at (0, 0) now
    attraction = torch.tensor([[0.0, 0.0], [0.0, 1.0]])  # an object at (1, 1)
    pred = torch.zeros(3, 1, 3, 2, 2)
    pred[1, 0, :, 1, 0] = 0.5  # plan 1 changes (1, 0), a pixel that is no robot's: 0.45 over 4 pixels
    pred[2, 0, :, 0, 0] = 1.0  # plan 2 changes only the robot's own pixel now: nothing
    masks = torch.zeros(3, 1, 2, 2)
    masks[0, 0, 1, 1] = 1.0  # plan 0 puts the robot on the object
    masks[:, :, 0, 0] += torch.tensor([0.0, 1.0, 1.0]).view(3, 1)
    cost = interaction_cost(pred, masks, image, mask, attraction, change=1.0, contact=2.0, tol=0.05)
    assert torch.allclose(cost, torch.tensor([-2.0 / 4, -0.45 / 4, 0.0]))
    att = attraction_map(torch.ones(3, 5, 5) * torch.tensor([1.0, 0, 0]).view(3, 1, 1), torch.zeros(3, 5, 5),
                         torch.zeros(5, 5), sigma=0.0)
    assert att.sum() == 25  # everything differs from the background: all objects


@pytest.mark.parametrize("predictor", [RobotOnlyPredictor, PushPredictor], ids=["knows-the-robot-only", "knows-pushes"])
def test_seeking_data_moves_the_block_far_more_often_than_random_data(random_data, predictor):
    """Measured: random 0.005, seeking 0.35 (robot only: the contact term pays) and 0.50 (pushes too).
    The change term alone (contact 0) pays only when the block is within the horizon's reach: 0.07-0.17
    over seeds, against random's 0.01-0.05, too close to assert."""
    from vismpc.costs import InteractionCost
    from vismpc.mpc import PlanSettings

    root, _, region = random_data

    def seeking(env, rng):
        settings = PlanSettings(population=32, elites=4, iterations=2, blocks=3, repeat=1, seed=int(rng.integers(99)))
        cost = InteractionCost(region, change=1.0, contact=1.0)
        return SeekingPolicy(predictor(), region, "image", env_action_spec(env), settings, cost)

    name = predictor.__name__
    collect(NUDGE, root / f"{name}.zarr", episodes=10, length=20, seed=1, policy=seeking, progress=False)
    collect(NUDGE, root / "same-size.zarr", episodes=10, length=20, seed=1, progress=False)
    motion = object_motion({"random": root / "same-size.zarr", "seeking": root / f"{name}.zarr"})
    assert motion["seeking"] >= 0.25 and motion["seeking"] >= 3 * motion["random"], motion


@pytest.fixture(scope="module")
def tiny_model(random_data):
    from vismpc.api import train_method

    root, store, _ = random_data
    train_method("sna", store.path, root / "sna", "external", TINY, progress=False)
    return root / "sna"


def test_collect_with_the_seeking_policy_runs_end_to_end_and_resumes(tiny_model, tmp_path, monkeypatch, capsys):
    out = tmp_path / "seek.zarr"
    args = ["collect", "--env", "gym:VismpcSeekNudge-v0", "--image", "image", "--proprio", "position", "--ground-truth",
            HOOK, "--policy", "seeking", "--model", str(tiny_model), "--episodes", "1", "--length", "5", "--device",
            "cpu", "--out", str(out), *[f"--set={k}={v}" for k, v in CHEAP.items()]]
    code, stdout, err = run_cli(monkeypatch, capsys, *args)
    assert code == 0, err
    assert "an object moves in" in stdout
    store = EpisodeStore.open(out)
    recorded = store.attrs["collection"]["policy"]
    assert recorded["model"] == str(tiny_model.resolve()) and recorded["population"] == 8
    assert recorded["data"] == str((tiny_model.parent / "random.zarr").resolve())
    first = store.array("action").copy()
    args[args.index("--episodes") + 1] = "2"  # resumed: the first episode kept, the second added
    code, stdout, err = run_cli(monkeypatch, capsys, *args)
    assert code == 0, err
    store = EpisodeStore.open(out)
    assert store.n_episodes == 2 and np.array_equal(store.array("action")[:5], first)
    fresh = [a if a != str(out) else str(tmp_path / "fresh.zarr") for a in args]  # both episodes at once
    assert run_cli(monkeypatch, capsys, *fresh)[0] == 0
    assert np.array_equal(EpisodeStore.open(tmp_path / "fresh.zarr").array("action"), store.array("action"))
    other = [a.replace("population=8", "population=16") for a in args]  # another policy: not this dataset's
    code, stdout, err = run_cli(monkeypatch, capsys, *other)
    assert code == 1 and "exists with other collection settings" in err


def test_seeking_collects_in_vismpcs_own_scenes(tmp_path):
    from vismpc.api import train_method
    from vismpc.seeking import seeking_config

    small = {"height": 32, "width": 32}
    collect("top-down", tmp_path / "r.zarr", episodes=2, length=6, env_overrides=small, progress=False)
    train_method("sna", tmp_path / "r.zarr", tmp_path / "sna", "small", {**TINY, "model.camera": "top"}, progress=False)
    policy = seeking_config(tmp_path / "sna", {k.removeprefix("policy."): v for k, v in CHEAP.items()}, "cpu")
    with pytest.warns(VismpcWarning, match="locates the robot poorly"):  # two 6-frame episodes: too little motion
        store = collect("top-down", tmp_path / "s.zarr", episodes=1, length=5, env_overrides=small, policy=policy,
                        progress=False)
    assert store.n_steps == 5 and 0 <= store.object_motion_fraction() <= 1
    assert store.attrs["collection"]["policy"]["model"] == str((tmp_path / "sna").resolve())


def test_compare_collection_gives_both_fractions(tiny_model, tmp_path):
    from vismpc.seeking import compare_collection

    options = {k.removeprefix("policy."): v for k, v in CHEAP.items()}
    result = compare_collection(NUDGE, tiny_model, tmp_path, episodes=1, length=4, options=options, device="cpu",
                                progress=False)
    assert set(result) == {"random", "seeking", "steps", "seeking_policy"} and result["steps"] == 4
    assert 0 <= result["random"] <= 1 and 0 <= result["seeking"] <= 1
    json.dumps(result)


@pytest.mark.parametrize("extra, message", [
    (["--policy", "greedy"], "unknown collection policy 'greedy': choose random or seeking"),
    (["--policy", "seeking"], "give --model CKPT"),
    (["--model", "MODEL"], "--model: only for --policy seeking"),
    (["--set", "policy.population=8"], r"--set policy\.\*: only for --policy seeking"),
    (["--policy", "seeking", "--model", "MODEL", "--set", "policy.horizon=3"], "unknown seeking policy option"),
    (["--policy", "seeking", "--model", "MODEL", "--set", "policy.population=0"], "population 0"),
    (["--policy", "seeking", "--model", "MODEL", "--set", "policy.planner=nope"], "nope"),
    (["--policy", "seeking", "--model", "/no/such/model"], "no such checkpoint folder"),
    (["--policy", "seeking", "--model", "MODEL", "--set", "policy.data=/no/such.zarr"], "no such dataset"),
])
def test_bad_seeking_options_are_one_line(tiny_model, tmp_path, monkeypatch, capsys, extra, message):
    extra = [str(tiny_model) if a == "MODEL" else a for a in extra]
    code, out, err = run_cli(monkeypatch, capsys, "collect", "--env", "gym:VismpcSeekNudge-v0", "--image", "image",
                             "--episodes", "1", "--length", "3", "--out", str(tmp_path / "d.zarr"), *extra)
    assert code == 1 and len(err.strip().splitlines()) == 1 and err.startswith("vismpc: error: "), err
    assert re.search(message, err), err
    assert not (tmp_path / "d.zarr").exists()
