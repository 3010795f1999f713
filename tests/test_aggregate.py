"""Data aggregation: closed-loop episodes recorded as dataset episodes and added to a copy of a store."""

import numpy as np
import pytest
import torch

from vismpc.control import PlanRecord, StoreRecorder, run_episode
from vismpc.data.aggregate import aggregate
from vismpc.data.collect import collect
from vismpc.data.store import EpisodeStore
from vismpc.data.windows import ORIGINAL_EPISODES
from vismpc.errors import DatasetError

SMALL = {"height": 32, "width": 32}


class ReplayController:
    """A stand-in for MPCController that plans the given actions `[T,A]` in turn."""

    def __init__(self, actions: np.ndarray) -> None:
        self.actions = actions

    def reset(self) -> None:
        pass

    def observe(self, obs) -> None:
        pass

    def plan(self, goal, step: int = 0):
        return PlanRecord(step, torch.as_tensor(self.actions[step:step + 1]), 0.0, 0.0, np.zeros((0, 4))), None


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    path = tmp_path_factory.mktemp("agg") / "base.zarr"
    collect("grasp", path, episodes=2, length=6, env_overrides=SMALL, progress=False)
    return path


def planned_episode(length: int, steps: int, seed: int = 5):
    from vismpc.envs import make_env

    env = make_env("grasp", **SMALL)
    rng = np.random.default_rng(seed)
    actions = np.c_[rng.uniform(-0.2, 0.2, (steps, 3)), rng.integers(0, 2, steps)].astype(np.float32)
    recorder, frames = StoreRecorder(length), []

    class Frames(StoreRecorder):  # the observations the episode saw, to compare with
        def on_reset(self, obs, info, goal):
            frames.append(obs["rgb"]["front"])

        def on_step(self, event):
            frames.append(event.obs["rgb"]["front"])

        def on_end(self, record):
            pass

    run_episode(env, ReplayController(actions), None, steps, hooks=[recorder, Frames(2)], seed=seed)
    env.close()
    return recorder.episode, actions, np.stack(frames)


@pytest.mark.slow
def test_a_recorded_closed_loop_episode_is_a_store_episode_with_the_actions_it_took(base, tmp_path):
    episode, actions, frames = planned_episode(length=6, steps=7)  # 8 observations, cut to the store's 6 frames
    assert episode["action"].shape == (6, 4) and episode["rgb/front"].shape == (6, 32, 32, 3)
    np.testing.assert_array_equal(episode["action"][:5], actions[:5])
    assert not episode["action"][5].any()  # nothing is done from an episode's last frame
    np.testing.assert_array_equal(episode["rgb/front"], frames[:6])
    assert planned_episode(length=6, steps=3)[0] is None  # ended before the store's length

    out = tmp_path / "agg.zarr"
    store = aggregate(base, out, [(123, episode)])
    assert store.n_episodes == 3 and EpisodeStore.open(base).n_episodes == 2  # the base is untouched
    again = EpisodeStore.open(out)
    got = again.episode(2, ["action", "rgb/front"])
    np.testing.assert_array_equal(got["action"], episode["action"])
    np.testing.assert_array_equal(got["rgb/front"], episode["rgb/front"])
    assert int(again.episode_seeds[2]) == 123
    np.testing.assert_array_equal(again.episode(0, ["action"])["action"],
                                  EpisodeStore.open(base).episode(0, ["action"])["action"])
    assert aggregate(base, out, []).n_episodes == 3  # resuming copies nothing again

    other = tmp_path / "short.zarr"
    collect("grasp", other, episodes=1, length=4, env_overrides=SMALL, progress=False)
    with pytest.raises(DatasetError, match="not an aggregate"):
        aggregate(base, other, [])
    with pytest.raises(DatasetError, match="expected"):
        aggregate(base, out, [(1, {**episode, "action": episode["action"][:, :3]})])
    with pytest.raises(DatasetError, match="action hold NaN"):
        aggregate(base, out, [(1, {**episode, "action": np.full_like(episode["action"], np.nan)})])
    assert EpisodeStore.open(out).n_episodes == 3  # a bad episode adds nothing


def test_appended_episodes_train_and_the_held_out_episodes_stay_the_originals():
    """`split_episodes` with `first` (the `ORIGINAL_EPISODES` an aggregate records): the held-out
    episodes are the original data's last ones, and the episodes appended after it train. (Without
    it the appended planned episodes were the held-out ones, and fine-tuning never saw them.)"""
    from vismpc.data.windows import episode_bounds, split_episodes

    ends = np.arange(1, 13) * 5  # 12 episodes of 5 frames: 10 original, 2 appended
    train, val = split_episodes(ends, 0.2, first=10)
    (tr_s, _), (va_s, _) = episode_bounds(ends, train), episode_bounds(ends, val)
    assert va_s.tolist() == [40, 45] and tr_s.tolist() == [0, 5, 10, 15, 20, 25, 30, 35, 50, 55]
    assert split_episodes(ends, 0.2)[1].tolist() == [10, 11]  # a plain store: its own last episodes
    assert split_episodes(ends, 0.2, first=12)[1].tolist() == [10, 11]


def test_an_aggregate_records_the_original_split_and_its_video_windows_train_on_the_appended(base, tmp_path):
    from vismpc.methods.video.model import PRESETS, VideoSequences

    episode, _, _ = planned_episode(length=6, steps=7)
    first = aggregate(base, tmp_path / "r0.zarr", [(1, episode)])
    second = aggregate(tmp_path / "r0.zarr", tmp_path / "r1.zarr", [(2, episode)])
    assert first.attrs[ORIGINAL_EPISODES] == 2 and second.attrs[ORIGINAL_EPISODES] == 2  # rounds keep the original's
    config = PRESETS.make("grasp", {"model.horizon": 2, "model.height": 16, "model.width": 16}).model
    data = VideoSequences(tmp_path / "r1.zarr", config)
    windows = 6 - data.length + 1  # per episode of 6 frames
    assert set(data.val // 6) == {1} and set(data.train // 6) == {0, 2, 3}  # episode 1 held out (the original's last)
    assert len(data.train) == 3 * windows
    assert set(data.appended // 6) == {2, 3} and len(data.appended) == 2 * windows  # the planned episodes
    assert len(VideoSequences(base, config).appended) == 0  # a plain store appended nothing


def test_every_family_holds_out_an_aggregates_original_episodes_only(base, tmp_path):
    """The one split rule reaches every method's data: frame pairs (registration, Transporter), the
    keypoint dynamics' arrays and the store split the descriptors and the autoencoder use."""
    from vismpc.data.frame_pairs import FramePairs
    from vismpc.data.windows import split_store
    from vismpc.methods.keypoints.dynamics import gt3d_arrays

    episode, _, _ = planned_episode(length=6, steps=7)
    store = aggregate(base, tmp_path / "r0.zarr", [(1, episode), (2, episode)])  # 2 original + 2 appended
    train, val = split_store(store, 0.1)
    assert val.tolist() == [1] and train.tolist() == [0, 2, 3]
    pairs = FramePairs(tmp_path / "r0.zarr", "front", (16, 16))
    assert pairs.val[0].tolist() == [6] and pairs.train[0].tolist() == [0, 12, 18]
    assert gt3d_arrays(store).original_episodes == 2 and gt3d_arrays(EpisodeStore.open(base)).original_episodes is None
