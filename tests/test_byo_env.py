"""Bring your own env: Gymnasium's MuJoCo Pusher-v5 rendered to pixels and a fake Dict-image env
with position-target actions go through collection, training and the closed-loop runner; the
benchmark's two external envs (benchmarks/paper/byo_env.py): PyBullet's camera in vismpc's convention,
panda-gym's ground-truth hook and sampler, and every step of the benchmark at toy sizes."""

import json
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest
import torch

from vismpc.actions import ActionSpec
from vismpc.data.collect import collect
from vismpc.data.store import EpisodeStore
from vismpc.envs.adapters import (
    CorrelatedNoiseConfig,
    CorrelatedNoisePolicy,
    GymEnvSpec,
    PixelEnv,
    env_action_spec,
    parse_proprio,
    unflatten_action,
)
from vismpc.envs.cameras import project
from vismpc.errors import ConfigError
from vismpc.mpc import QUICK
from vismpc.planning import shift_plan

TOP_DOWN = {"distance": 1.4, "elevation": -89.0, "azimuth": 90.0, "lookat": [0.25, -0.25, -0.3]}
PUSHER = GymEnvSpec("Pusher-v5", kwargs={"width": 32, "height": 32, "default_camera_config": TOP_DOWN},
                    proprio="0:14", distance_key="-reward_dist", ground_truth_bodies=("object", "goal"))
TINY = {"model.channels": (4, 8), "model.horizon": 2, "model.eval_windows": 4, "train.batch_size": 2,
        "train.eval_every": 3, "train.steps": 3}


class DotTarget(gym.Env):
    """A dot in a 16x16 image; the action is the position it heads for (a position target in
    [-1,1]^2), a Dict observation holds the image and the dot's position, info 'reached' is success."""

    metadata = {"render_modes": []}

    def __init__(self):
        self.observation_space = gym.spaces.Dict({"image": gym.spaces.Box(0, 255, (16, 16, 3), np.uint8),
                                                  "pos": gym.spaces.Box(-1, 1, (2,), np.float32)})
        self.action_space = gym.spaces.Box(-1, 1, (2,), np.float32)
        self.goal = np.array([0.5, -0.5])

    def _obs(self):
        img = np.zeros((16, 16, 3), np.uint8)
        r, c = np.round((self.pos + 1) / 2 * 15).astype(int)
        img[max(r - 1, 0):r + 2, max(c - 1, 0):c + 2] = 255
        return {"image": img, "pos": self.pos.astype(np.float32)}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.pos = self.np_random.uniform(-0.8, 0.8, 2)
        return self._obs(), {}

    def step(self, action):
        self.pos = self.pos + 0.3 * (np.clip(action, -1, 1) - self.pos)
        return self._obs(), 0.0, False, False, {"reached": bool(np.linalg.norm(self.pos - self.goal) < 0.1)}


if "vismpc-test/DotTarget-v0" not in gym.registry:
    gym.register("vismpc-test/DotTarget-v0", entry_point=DotTarget)
DOT = GymEnvSpec("vismpc-test/DotTarget-v0", images=("image",), proprio="pos", success_key="reached",
                 absolute_actions=True)


def _train(data, out):
    from vismpc.api import train_method

    return train_method("sna", data, out, "external", TINY, progress=False)


@pytest.mark.slow
def test_pusher_collects_trains_and_plans_through_the_runner(tmp_path):
    from vismpc.api import plan_in_env

    store = collect(PUSHER, tmp_path / "pusher.zarr", episodes=3, length=8, progress=False)
    info = store.info()
    assert info["env"] == "gym:Pusher-v5" and info["arrays"]["robot"] == [14] and info["arrays"]["action"] == [7]
    assert "object_pose" not in info["arrays"] and info["arrays"]["object_pixels"] == [2, 2]  # the bodies, projected
    assert info["object_motion_from"] == "object_pixels" and 0 <= info["object_motion_fraction"] <= 1
    result = _train(tmp_path / "pusher.zarr", tmp_path / "sna")
    assert np.isfinite(result.metrics["val_l2"])
    settings = replace(QUICK, population=8, elites=2, iterations=1, blocks=2, repeat=2, plans=2)
    out = plan_in_env(tmp_path / "sna", PUSHER.make(), [[16, 16]], [[10, 12]], tmp_path / "p.gif", settings=settings,
                      device="cpu")
    episode = out["episode"]
    assert len(episode.steps) == 4 and len(episode.plans) == 2
    assert np.isfinite(episode.predicted_costs).all() and out["distance"][1] > 0
    assert (tmp_path / "p.gif").stat().st_size > 0


def test_mujoco_free_camera_projects_the_goal_onto_its_red_disc():
    env = replace(PUSHER, kwargs={**PUSHER.kwargs, "width": 64, "height": 64}).make()
    obs, info = env.reset(seed=1)
    cam = env.camera_params()[0]
    r, c, _ = project(info["ground_truth"]["goal"], np.array(cam["K"]), np.array(cam["world_from_camera"]))
    pixel = obs["rgb"]["render"][int(round(r)), int(round(c))].astype(int)
    assert pixel[0] > 150 and pixel[0] > pixel[1] + 80  # the goal marker is red
    env.close()


@pytest.mark.slow
def test_dict_image_env_with_position_targets_goes_through_the_same_path(tmp_path):
    from vismpc.api import plan_in_env

    store = collect(DOT, tmp_path / "dot.zarr", episodes=3, length=10, progress=False)
    assert store.camera_names == ["image"] and store.specs["robot"][0] == (2,)
    _train(tmp_path / "dot.zarr", tmp_path / "sna")
    from vismpc.api import plan_env
    from vismpc.envs.adapters import GymEnvSpec

    bare = GymEnvSpec.parse(DOT.name)  # `plan --env gym:<id>` without options reuses the collection options
    assert plan_env(tmp_path / "sna", bare)[0] == DOT and "the options the model's dataset" in plan_env(
        tmp_path / "sna", bare)[1]
    assert plan_env(tmp_path / "sna", bare, recorded=False) == (bare, None)
    pusher = GymEnvSpec.parse("gym:Pusher-v5")
    assert plan_env(tmp_path / "sna", pusher) == (pusher, None)
    env = DOT.make()
    spec = env_action_spec(env)
    assert spec.absolute
    plan = torch.tensor([[0.1, 0.2], [0.3, 0.4]])
    assert torch.equal(shift_plan(plan, spec)[-1], plan[-1])  # the warm start holds the last target
    settings = replace(QUICK, population=8, elites=2, iterations=1, blocks=2, repeat=1, plans=3)
    out = plan_in_env(tmp_path / "sna", env, lambda obs, info: [[8.0, 8.0]], [[12, 4]], settings=settings,
                      device="cpu")
    assert len(out["episode"].steps) == 3 and isinstance(out["success"], bool)


def test_a_wrong_image_size_is_an_error_never_a_resize(tmp_path):
    from vismpc.mpc import load_world

    collect(DOT, tmp_path / "dot.zarr", episodes=2, length=6, progress=False)
    _train(tmp_path / "dot.zarr", tmp_path / "sna")
    world = load_world(tmp_path / "sna", QUICK)  # 64x64 images (no env given); the env gives 16x16
    world.set_designated([[8.0, 8.0]])
    obs, _ = DOT.make().reset(seed=0)
    with pytest.raises(ConfigError, match="16x16 images"):
        world.observe([obs])


def test_bad_envs_and_options_are_one_line_errors():
    with pytest.raises(ConfigError, match="render_mode='rgb_array'"):
        PixelEnv(gym.make("Pusher-v5"))
    with pytest.raises(ConfigError, match="cannot make Gymnasium env"):
        GymEnvSpec("NoSuchEnv-v0").make()
    with pytest.raises(ConfigError, match="no image key 'pixels'"):
        replace(DOT, images=("pixels",)).make().reset(seed=0)
    with pytest.raises(ConfigError, match="unbounded Box"):
        ActionSpec.from_space(gym.spaces.Box(-np.inf, np.inf, (2,)))
    with pytest.raises(ConfigError, match="proprio"):
        parse_proprio("1:2:3")
    with pytest.raises(ConfigError, match="external env"):
        collect("gym:Pusher-v5", "/nonexistent/x.zarr", 1, 4, grasp_reflex=True)


def test_actions_unflatten_to_the_space_structure_and_proprio_parses():
    space = gym.spaces.Tuple((gym.spaces.Box(-1, 1, (3,)), gym.spaces.Discrete(3, start=1)))
    box, disc = unflatten_action(space, np.array([0.1, -0.2, 0.3, 2.2]))
    assert np.allclose(box, [0.1, -0.2, 0.3]) and disc == 2
    assert parse_proprio("0:14") == (None, slice(0, 14))
    assert parse_proprio("state[2:5]") == ("state", slice(2, 5))
    assert parse_proprio("qpos") == ("qpos", None)


def test_correlated_noise_policy_stays_in_bounds_and_is_temporally_correlated():
    spec = ActionSpec.from_space(gym.spaces.Box(np.array([-2.0, 0.0], np.float32), np.array([2.0, 1.0], np.float32)))
    policy = CorrelatedNoisePolicy(spec, CorrelatedNoiseConfig(), np.random.default_rng(0))
    a = np.stack([policy(None, None) for _ in range(2000)])
    assert (a >= spec.low().numpy() - 1e-6).all() and (a <= spec.high().numpy() + 1e-6).all()
    lag1 = np.corrcoef(a[1:, 0], a[:-1, 0])[0, 1]
    assert lag1 > 0.5  # n_t = beta u_t + (1 - beta) n_{t-1}, beta 0.3: lag-1 correlation 0.7


def test_data_normalisation_is_per_dimension_from_the_training_episodes(tmp_path):
    from vismpc.methods.video.model import VideoConfig, resolve_from_data

    actions = torch.tensor([[0.0, 10.0], [2.0, 10.0], [4.0, 10.0]])
    robot = torch.tensor([[1.0], [3.0], [100.0]])
    cfg = resolve_from_data(VideoConfig(action_dim=0, robot_dim=0, normalise="data", action_from_robot=()),
                            actions, robot, n_train=2)
    assert (cfg.action_dim, cfg.robot_dim) == (2, 1)
    assert np.allclose(cfg.action_mean, [1.0, 10.0]) and np.allclose(cfg.action_std, [np.sqrt(2), 1.0])
    assert np.allclose(cfg.robot_mean, [2.0])  # the held-out row (100) is not used
    offset, scale = cfg.normaliser()
    assert torch.allclose(offset, torch.tensor([1.0, 10.0, 2.0])) and torch.allclose(scale[1], torch.tensor(1.0))
    with pytest.raises(ConfigError, match="normalise"):
        VideoConfig(normalise="minmax")


def test_external_store_exports_to_lerobot_and_back(tmp_path):
    pytest.importorskip("pyarrow")
    from vismpc.data.lerobot import export_lerobot, import_lerobot

    store = collect(DOT, tmp_path / "dot.zarr", episodes=2, length=5, progress=False)
    export_lerobot(tmp_path / "dot.zarr", tmp_path / "lr", progress=False)
    back = import_lerobot(tmp_path / "lr", tmp_path / "back.zarr", progress=False)
    assert isinstance(back, EpisodeStore) and back.n_episodes == 2
    assert np.array_equal(back.array("rgb/image"), store.array("rgb/image"))
    assert np.array_equal(back.array("action"), store.array("action"))



@pytest.mark.slow
def test_gymnasium_render_observation_wrappers_are_read_as_cameras():
    base = lambda: gym.make("Pusher-v5", render_mode="rgb_array", width=16, height=16)  # noqa: E731
    image_only = PixelEnv(gym.wrappers.AddRenderObservation(base(), render_only=True), images=("observation",))
    obs, _ = image_only.reset(seed=0)
    assert obs["rgb"]["observation"].shape == (16, 16, 3) and obs["robot"].shape == (7,)  # no proprio: last action
    both = PixelEnv(gym.wrappers.AddRenderObservation(base(), render_only=False), images=("pixels",),
                    proprio="state[0:14]")
    obs, _ = both.reset(seed=0)
    assert obs["rgb"]["pixels"].shape == (16, 16, 3) and obs["robot"].shape == (14,)
    obs, *_ = both.step(np.zeros(7, np.float32))
    assert obs["last_action"].shape == (7,)


class DotSteps(DotTarget):
    """DotTarget with a Discrete(5) action: stay, or step up, down, left or right by 0.2."""

    MOVES = np.array([[0, 0], [-0.2, 0], [0.2, 0], [0, -0.2], [0, 0.2]])

    def __init__(self):
        super().__init__()
        self.action_space = gym.spaces.Discrete(5)

    def step(self, action):
        self.pos = np.clip(self.pos + self.MOVES[int(action)], -1, 1)
        return self._obs(), 0.0, False, False, {"reached": bool(np.linalg.norm(self.pos - self.goal) < 0.1)}


if "vismpc-test/DotSteps-v0" not in gym.registry:
    gym.register("vismpc-test/DotSteps-v0", entry_point=DotSteps)


def test_a_discrete_action_env_collects_trains_and_plans_with_discrete_cem(tmp_path):
    from vismpc.api import plan_in_env

    spec = replace(DOT, id="vismpc-test/DotSteps-v0", absolute_actions=False)
    store = collect(spec, tmp_path / "steps.zarr", episodes=3, length=10, progress=False)
    actions = store.array("action")
    assert set(np.unique(actions[:, 0])) <= {0.0, 1.0, 2.0, 3.0, 4.0} and len(np.unique(actions)) > 1
    _train(tmp_path / "steps.zarr", tmp_path / "sna")
    env = spec.make()
    assert env_action_spec(env).discrete_index == [0]
    settings = replace(QUICK, population=8, elites=2, iterations=1, blocks=2, repeat=1, plans=3)
    out = plan_in_env(tmp_path / "sna", env, [[8.0, 8.0]], [[4, 12]], settings=settings, device="cpu")
    executed = out["episode"].actions
    assert executed.shape == (3, 1) and set(executed[:, 0]) <= {0.0, 1.0, 2.0, 3.0, 4.0}


@pytest.mark.slow
def test_the_free_camera_does_not_depend_on_which_episode_a_process_renders_first():
    """Gymnasium aims a MuJoCo env's free camera at its first rendered scene (unless the camera
    config fixes lookat); the adapter renders a fixed scene first, so workers see alike."""
    spec = GymEnvSpec("Pusher-v5", kwargs={"width": 16, "height": 16}, proprio="0:14")
    a, b = spec.make(), spec.make()
    b.reset(seed=7)
    assert np.array_equal(a.reset(seed=5)[0]["rgb"]["render"], b.reset(seed=5)[0]["rgb"]["render"])


@pytest.mark.slow
def test_collecting_large_renders_warns_once_with_the_fix(tmp_path):
    from vismpc.errors import VismpcWarning

    with pytest.warns(VismpcWarning, match="render 300x300.*width"):
        collect(GymEnvSpec("Pusher-v5", kwargs={"width": 300, "height": 300}), tmp_path / "big.zarr", 1, 2,
                progress=False)


# ---- benchmarks/paper/byo_env.py: two external envs, Pusher-v5 and panda-gym's PandaPush-v3 -----------
def _byo():
    """benchmarks/paper/byo_env.py as a module (it puts benchmarks/paper on sys.path: byo_hooks)."""
    from bench_loader import load_benchmark

    return load_benchmark("paper/byo_env")


def _look_at_view(eye, target, up):
    """gluLookAt's view matrix (world -> OpenGL eye), column-major 16 floats as PyBullet gives it."""
    f = np.subtract(target, eye) / np.linalg.norm(np.subtract(target, eye))
    s = np.cross(f, up) / np.linalg.norm(np.cross(f, up))
    u = np.cross(s, f)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = s, u, -f
    m[:3, 3] = -m[:3, :3] @ np.asarray(eye, float)
    return m.T.reshape(-1)


def _perspective(fovy_deg, aspect, near=0.1, far=100.0):
    f = 1 / np.tan(np.deg2rad(fovy_deg) / 2)
    m = np.zeros((4, 4))
    m[0, 0], m[1, 1] = f / aspect, f
    m[2, 2], m[2, 3], m[3, 2] = (far + near) / (near - far), 2 * far * near / (near - far), -1
    return m.T.reshape(-1)


def test_opengl_camera_matches_vismpcs_own_camera_of_the_same_pose():
    from vismpc.envs.cameras import CameraSpec, extrinsics, intrinsics
    from vismpc.envs.pybullet_truth import opengl_camera

    eye, target, up = (0.8, -0.3, 0.9), (0.0, 0.1, 0.0), (0.0, 0.0, 1.0)
    cam = opengl_camera(_look_at_view(eye, target, up), _perspective(60, 64 / 48), 48, 64)
    spec = CameraSpec("c", eye, target, up, fovy_deg=60)
    assert np.allclose(cam["K"], intrinsics(60, 48, 64)) and np.allclose(cam["world_from_camera"], extrinsics(spec))
    with pytest.raises(ConfigError, match="16 finite numbers"):
        opengl_camera(np.zeros(9), _perspective(60, 1), 8, 8)


def _green(pixel) -> bool:
    r, g, b = (int(v) for v in pixel)
    return g > 120 and g > r + 60 and g > b + 60


def test_panda_hook_projects_the_cube_and_the_goal_onto_their_green_pixels():
    pytest.importorskip("panda_gym")
    byo = _byo()
    from vismpc.envs.adapters import RENDER

    for width, height in ((64, 64), (80, 48)):  # a wider image too: the aspect and both principal points
        spec = replace(byo.PANDA, kwargs={**byo.PANDA.kwargs, "render_width": width, "render_height": height})
        env = spec.make()
        for seed in (1, 2, 5):
            obs, info = env.reset(seed=seed)
            image = obs["rgb"][RENDER]
            assert image.shape == (height, width, 3)
            for r, c in info["object_pixels"]:  # the cube, then the goal marker (drawn opaque by Tiny)
                assert _green(image[int(round(r)), int(round(c))]), (width, seed, r, c)
            assert not _green(image[0, 0])
        env.close()


@pytest.mark.parametrize("env_key", ["Pusher-v5", "PandaPush-v3"])
def test_robot_pixel_hooks_project_the_end_effectors_x_y_at_the_objects_height(env_key):
    from types import SimpleNamespace

    from vismpc.envs.cameras import project
    from vismpc.mpc import robot_pixel_hook

    if env_key == "PandaPush-v3":
        pytest.importorskip("panda_gym")
    byo = _byo()
    import byo_hooks

    setup = byo.ENVS[env_key]
    env = setup.spec.make()
    try:
        obs, _ = env.reset(seed=3)
        world = SimpleNamespace(size=(32, 32), obs_size=tuple(env.sizes[env.camera_names[0]]))  # the model at 32x32
        robot, offset = robot_pixel_hook(setup.robot_pixel, env, world)
        state = np.asarray(obs["robot"], float)
        if env_key == "Pusher-v5":  # proprio 0:17: the fingertip's world position is entries 14-16
            tip = env.unwrapped.get_body_com("tips_arm")
            assert np.allclose(state[14:17], tip, atol=1e-6)
            point, cam = [tip[0], tip[1], byo_hooks.PUSHER_OBJECT_HEIGHT], env.camera_params()[0]
        else:  # the end effector's position is entries 0-2
            point = [state[0], state[1], byo_hooks.PANDA_PUSH_HEIGHT]
            cam = byo_hooks.panda_gym_camera(env)
        expected = (project(np.asarray(point), np.asarray(cam["K"]), np.asarray(cam["world_from_camera"]))[:2] + 0.5) \
            * 32 / world.obs_size[0] - 0.5
        got = robot(SimpleNamespace(robot=torch.tensor(state, dtype=torch.float32)[None, None]))[0, 0].numpy()
        assert np.allclose(got, expected, atol=1e-3) and 0 < offset < 16
    finally:
        env.close()


def test_panda_continuing_env_runs_past_success_and_its_sampler_clicks_cube_and_goal():
    pytest.importorskip("panda_gym")
    byo = _byo()
    import byo_hooks

    env = byo.PANDA.make()
    seed = next(s for s in range(200) if env.reset(seed=s)[1]["is_success"])  # a scene that starts solved
    env.reset(seed=seed)
    _, _, terminated, truncated, info = env.step(np.zeros(3, np.float32))
    assert info["success"] and not terminated and not truncated  # PandaPush-v3 would have ended here
    env.reset(seed=3)
    task = byo_hooks.object_to_marker(env, 3)
    assert np.allclose(task["designated"], [env.object_pixels()[0]]) and np.allclose(task["goals"],
                                                                                     [env.object_pixels()[1]])
    env.close()


def _check_env_entry(entry: dict, rows=("video", "video_retrying", "random", "collection_policy", "hold")):
    assert tuple(entry["rows"]) == rows
    for row in rows:
        r = entry["rows"][row]
        for k in ("final_dist", "gain", "plan_s", "final_dist_m", "gain_m"):
            assert len(r[k]) == 2 and all(np.isfinite(r[k])), (row, k)
        assert 0 <= r["success_rate"] <= 1 and r["n"] == 1
        assert (r["belief_error"] is None) == (row not in ("video", "video_retrying"))
    assert set(entry["object_motion"]) == {"random", "seeking"}
    assert all(0 <= v <= 1 for v in entry["object_motion"].values())
    assert all(t["seed"] >= 50_000 for t in entry["tasks"])


@pytest.mark.slow
def test_byo_env_runs_every_step_on_pusher_at_toy_sizes_and_resumes(tmp_path):
    byo = _byo()
    cache = tmp_path / "tasks.jsonl"
    result = byo.run(["Pusher-v5"], byo.SMOKE, tmp_path / "work", tmp_path / "byo_env", cache, progress=False)
    entry = result["envs"]["Pusher-v5"]
    _check_env_entry(entry)
    assert entry["rows"]["video"]["env_final_distance"] and "reward_dist" in entry["success"]
    assert entry["settings"]["video"]["planner"] == "icem" and entry["settings"]["video"]["reach"] > 0
    assert entry["settings"]["video_retrying"]["tracker"] == "registration"
    written = json.loads((tmp_path / "byo_env.json").read_text())
    assert set(written["envs"]) == {"Pusher-v5"} and "commit" in written
    assert len(cache.read_text().splitlines()) == 5  # one line per (row, task)
    again = byo.run(["Pusher-v5"], byo.SMOKE, tmp_path / "work", None, cache, progress=False)
    assert again["envs"]["Pusher-v5"]["rows"] == entry["rows"] and len(cache.read_text().splitlines()) == 5
    assert written["envs"]["Pusher-v5"]["provenance"]["commit"] == written["commit"]
    written["envs"]["Earlier-v0"] = written["envs"]["Pusher-v5"]  # an env run in an earlier session
    (tmp_path / "byo_env.json").write_text(json.dumps(written))
    byo.run(["Pusher-v5"], byo.SMOKE, tmp_path / "work", tmp_path / "byo_env", cache, progress=False, merge=True)
    merged = json.loads((tmp_path / "byo_env.json").read_text())
    assert list(merged["envs"]) == ["Earlier-v0", "Pusher-v5"]
    assert "## Earlier-v0" in (tmp_path / "byo_env.md").read_text()


@pytest.mark.slow
def test_byo_env_runs_every_step_on_panda_push_at_toy_sizes(tmp_path):
    pytest.importorskip("panda_gym")
    byo = _byo()
    result = byo.run(["PandaPush-v3"], byo.SMOKE, tmp_path / "work", None, tmp_path / "tasks.jsonl", progress=False)
    entry = result["envs"]["PandaPush-v3"]
    _check_env_entry(entry)
    assert entry["settings"]["video"]["reach"] > 0 and "is_success" in entry["success"]
    assert all(s["success_from_env"] for scores in entry["episodes"].values() for s in scores)
