"""What a new user met bringing an external env (issue 43, frictions 3-7), each fixed in general:
the video model's training size, the image source and the size hint, namespaced ids, checkpoints'
dataset paths from any working directory, and a hold baseline for position-target actions."""

import json
import shutil
import sys
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest

from vismpc.data.collect import collect
from vismpc.envs.adapters import GymEnvSpec, env_action_spec, image_sources
from vismpc.errors import ConfigError, VismpcWarning

TINY = {"model.channels": (4, 8), "model.horizon": 2, "model.eval_windows": 4, "train.batch_size": 2,
        "train.eval_every": 3, "train.steps": 3}


class Slider(gym.Env):
    """A dot moved halfway to the position each action names (position targets in [-1,1]^2). The
    observation is a Dict of a small image ("pixels") and the position ("agent_pos"); `render()` draws
    a large frame with an overlay bar, as envs do for people watching."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, render_mode=None, render_size=96, observation_size=16):
        self.render_mode, self.render_size, self.size = render_mode, render_size, observation_size
        self.observation_space = gym.spaces.Dict({
            "pixels": gym.spaces.Box(0, 255, (observation_size, observation_size, 3), np.uint8),
            "agent_pos": gym.spaces.Box(-1, 1, (2,), np.float32)})
        self.action_space = gym.spaces.Box(-1, 1, (2,), np.float32)

    def _image(self, n):
        img = np.zeros((n, n, 3), np.uint8)
        r, c = np.round((self.pos + 1) / 2 * (n - 1)).astype(int)
        img[max(r - 1, 0):r + 2, max(c - 1, 0):c + 2] = 255
        return img

    def _obs(self):
        return {"pixels": self._image(self.size), "agent_pos": self.pos.astype(np.float32)}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.pos = self.np_random.uniform(-0.8, 0.8, 2)
        return self._obs(), {}

    def move(self, action):
        self.pos = self.pos + 0.5 * (np.clip(action, -1, 1) - self.pos)

    def step(self, action):
        self.move(action)
        return self._obs(), 0.0, False, False, {}

    def render(self):
        img = self._image(self.render_size)
        img[:4] = (255, 0, 0)  # the overlay
        return img


class Nudge(Slider):
    """Slider with velocity actions (the dot moves by a tenth of the action)."""

    def move(self, action):
        self.pos = np.clip(self.pos + 0.1 * np.clip(action, -1, 1), -1, 1)


class Fixed(Slider):
    """Slider whose constructor takes no size argument at all."""

    def __init__(self, render_mode=None):
        super().__init__(render_mode, 300)


for name, cls in (("VismpcSlider-v0", Slider), ("VismpcNudge-v0", Nudge), ("VismpcFixed-v0", Fixed)):
    if name not in gym.registry:
        gym.register(name, entry_point=cls)
SLIDER = GymEnvSpec("VismpcSlider-v0", proprio="agent_pos", absolute_actions=True)


def test_the_external_preset_trains_at_the_datas_image_size_and_says_so(tmp_path, capsys):
    from vismpc.api import train_method
    from vismpc.methods.video.model import data_size

    collect(SLIDER, tmp_path / "s.zarr", episodes=2, length=6, progress=False)
    capsys.readouterr()
    result = train_method("sna", tmp_path / "s.zarr", tmp_path / "sna", "external", TINY, progress=True)
    model = json.loads((result.path / "config.json").read_text())["model"]
    assert (model["height"], model["width"]) == (16, 16)  # the data's, not the preset's 32x32
    out = capsys.readouterr().out
    assert "sna trains at 16x16: the dataset's 16x16 images of camera 'pixels';" in out
    assert "--set model.height=H --set model.width=W" in out
    # larger data: its own size up to 64 px on the longer side, multiples of 4
    assert data_size(64, 64) == (64, 64) and data_size(680, 680) == (64, 64) and data_size(480, 640) == (48, 64)
    assert data_size(30, 30) == (28, 28)


def test_images_come_from_image_observations_before_render_and_the_size_hint_uses_the_envs_arguments(tmp_path):
    box = gym.spaces.Box(0, 255, (16, 16, 3), np.uint8)
    assert image_sources(box) == ("observation",)
    assert image_sources(gym.spaces.Dict({"pixels": box, "pos": gym.spaces.Box(-1, 1, (2,))})) == ("pixels",)
    assert image_sources(gym.spaces.Box(-1, 1, (7,))) == ("render",)
    env = SLIDER.make()  # images "auto": the env's own 16x16 observation, not its 96x96 render with the overlay
    assert env.images == ("pixels",) and env.reset(seed=0)[0]["rgb"]["pixels"].shape == (16, 16, 3)
    assert SLIDER.resolved().images == ("pixels",)
    rendered = replace(SLIDER, images=("render",), kwargs={"render_size": 300})
    with pytest.warns(VismpcWarning, match=r"render 300x300.*--env-kwargs '\{\"render_size\": 64\}'"):
        collect(rendered, tmp_path / "big.zarr", 1, 2, progress=False)
    with pytest.warns(VismpcWarning, match="no width/height or size argument"):
        collect(replace(rendered, id="VismpcFixed-v0", kwargs={}), tmp_path / "fixed.zarr", 1, 2, progress=False)


def test_namespaced_ids_import_their_namespace_or_say_why_not(tmp_path, monkeypatch, capsys):
    from test_cli import run_cli
    from vismpc.data.store import EpisodeStore

    (tmp_path / "vismpc_probe_ns.py").write_text(  # a package whose import registers its namespace
        "import gymnasium as gym\n"
        "gym.register('vismpc_probe_ns/Slider-v0', entry_point='test_external_frictions:Slider')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "vismpc_probe_ns", raising=False)
    code, out, err = run_cli(monkeypatch, capsys, "collect", "--env", "gym:vismpc_probe_ns/Slider-v0", "--proprio",
                             "agent_pos", "--episodes", "1", "--length", "3", "--out", str(tmp_path / "ns.zarr"))
    assert code == 0, err
    gym_attrs = EpisodeStore.open(tmp_path / "ns.zarr").attrs["gym"]
    assert gym_attrs["id"] == "vismpc_probe_ns/Slider-v0" and gym_attrs["images"] == ["pixels"]
    with pytest.raises(ConfigError, match="namespace 'nosuch_ns_zz' is not registered and no module named "
                                          "'nosuch_ns_zz' is installed.*gym:MODULE:nosuch_ns_zz/Env-v0"):
        GymEnvSpec("nosuch_ns_zz/Env-v0").make()


def test_a_module_id_finds_its_module_in_the_current_folder_as_hooks_do(tmp_path, monkeypatch):
    # the console script's sys.path holds no current folder; Gymnasium's own import would not find the file
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", ".", str(tmp_path))])
    monkeypatch.delitem(sys.modules, "vismpc_probe_mod", raising=False)
    (tmp_path / "vismpc_probe_mod.py").write_text(
        "import gymnasium as gym\n"
        "gym.register('VismpcProbeMod-v0', entry_point='test_external_frictions:Slider')\n")
    monkeypatch.chdir(tmp_path)
    env = GymEnvSpec("vismpc_probe_mod:VismpcProbeMod-v0", proprio="agent_pos").make()
    try:
        assert env.camera_names == ["pixels"]
    finally:
        env.close()
    with pytest.raises(ConfigError, match="cannot import 'nosuch_mod_zz'.*run from its folder"):
        GymEnvSpec("nosuch_mod_zz:Env-v0").make()


def test_a_checkpoint_finds_its_dataset_from_any_folder_and_says_when_it_cannot(tmp_path, monkeypatch):
    from vismpc.api import plan_env, train_method
    from vismpc.checkpoint import checkpoint_dataset

    project = tmp_path / "project"
    project.mkdir()
    monkeypatch.chdir(project)  # trained with relative paths, as from the command line
    collect(SLIDER, "data/s.zarr", episodes=2, length=6, progress=False)
    train_method("sna", "data/s.zarr", "models/sna", "external", TINY, progress=False)
    meta = json.loads((project / "models/sna/meta.json").read_text())
    assert meta["dataset_location"] == {"absolute": str((project / "data/s.zarr").resolve()),
                                        "from_checkpoint": "../../data/s.zarr"}
    monkeypatch.chdir(tmp_path)  # elsewhere: `plan --env gym:<id>` still runs the env as collected
    spec, note = plan_env("project/models/sna", GymEnvSpec.parse("gym:VismpcSlider-v0"))
    assert spec == replace(SLIDER, images=("pixels",)) and "collected with" in note
    moved = tmp_path / "moved"
    project.rename(moved)  # the checkpoint and its dataset moved together
    assert checkpoint_dataset(moved / "models/sna").resolve() == (moved / "data/s.zarr").resolve()
    del meta["dataset_location"]  # a checkpoint from before: relative to a folder above it
    (moved / "models/sna/meta.json").write_text(json.dumps(meta))
    assert checkpoint_dataset(moved / "models/sna") == moved / "data/s.zarr"
    shutil.rmtree(moved / "data")
    with pytest.raises(ConfigError, match=r"its dataset data/s.zarr \(relative to the folder it was trained from.*"
                                          r"not found from .*: the env options it was collected with are unknown"):
        plan_env(moved / "models/sna", GymEnvSpec.parse("gym:VismpcSlider-v0"))
    assert plan_env(moved / "models/sna", GymEnvSpec.parse("gym:VismpcSlider-v0"), recorded=False)[1] is None


def test_hold_keeps_position_targets_where_they_are_where_a_zero_action_moves_them():
    from vismpc.control import PolicyController, run_episode
    from vismpc.envs.baselines import BASELINES, baseline

    def final_position(spec, factory, steps=4):
        env = spec.make()
        start = env.reset(seed=3)[0]["robot"].copy()
        run_episode(env, PolicyController(factory, env, env_action_spec(env)), None, steps, seed=3)
        return start, env.unwrapped.pos

    env = SLIDER.make()
    obs, _ = env.reset(seed=3)
    assert np.allclose(obs["last_action"], obs["robot"])  # no command yet: the target it stands at, not 0
    start, end = final_position(SLIDER, baseline("hold"))
    assert np.allclose(start, end, atol=1e-6)
    start, end = final_position(SLIDER, lambda env, rng: lambda obs, info: np.zeros(2, np.float32))
    assert np.linalg.norm(end - start) > 0.1  # "zero" is a target like any other
    start, end = final_position(replace(SLIDER, id="VismpcNudge-v0", absolute_actions=False), baseline("hold"))
    assert np.allclose(start, end, atol=1e-6)  # velocity actions: hold is zero
    for name in BASELINES:
        env = SLIDER.make()
        actions = run_episode(env, PolicyController(baseline(name), env, env_action_spec(env)), None, 3, seed=0).actions
        assert actions.shape == (3, 2) and np.abs(actions).max() <= 1
    with pytest.raises(ConfigError, match="needs the current position: give --proprio.*no --proprio is given"):
        final_position(replace(SLIDER, proprio=None), baseline("hold"))
    with pytest.raises(ConfigError, match="unknown baseline 'zero'"):
        baseline("zero")
