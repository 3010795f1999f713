import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from vismpc.data.collect import RandomPushConfig, collect
from vismpc.data.store import EpisodeStore
from vismpc.errors import ConfigError, DatasetError
from vismpc.parallel import gpu_share, parallel_imap, parallel_map

SMALL = {"height": 16, "width": 16}
CLI = [sys.executable, "-m", "vismpc", "collect", "--env", "top-down", "--length", "10", "--seed", "11",
       "--set", "height=16", "--set", "width=16"]


def _episodes_equal(a: EpisodeStore, b: EpisodeStore) -> bool:
    return (a.n_episodes == b.n_episodes and np.array_equal(a.episode_seeds, b.episode_seeds)
            and all(np.array_equal(a.episode(k)[n], b.episode(k)[n]) for k in range(a.n_episodes) for n in a.specs))


def _committed(path) -> int:
    try:
        return EpisodeStore.open(path).n_episodes
    except DatasetError:
        return 0


@pytest.mark.slow
def test_sigkill_mid_run_then_resume_gives_exact_dataset(tmp_path):
    path, total = tmp_path / "crash.zarr", 60
    proc = subprocess.Popen([*CLI, "--episodes", str(total), "--out", str(path)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while _committed(path) < 5 and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    crashed = EpisodeStore.open(path)
    n_before = crashed.n_episodes
    assert 5 <= n_before < total, "the collector must have been killed mid-run"
    crashed.verify()  # every committed episode is intact

    result = subprocess.run([*CLI, "--episodes", str(total), "--out", str(path)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    resumed = EpisodeStore.open(path)
    assert resumed.n_episodes == total and len(set(resumed.episode_seeds.tolist())) == total

    clean = collect("top-down", tmp_path / "clean.zarr", total, 10, seed=11, env_overrides=SMALL, progress=False)
    assert _episodes_equal(resumed, clean)


@pytest.mark.slow
def test_ray_workers_give_the_same_dataset_as_one_worker(tmp_path):
    one = collect("top-down", tmp_path / "one.zarr", 4, 6, workers=1, seed=2, env_overrides=SMALL, progress=False)
    two = collect("top-down", tmp_path / "two.zarr", 4, 6, workers=2, seed=2, env_overrides=SMALL, progress=False)
    assert _episodes_equal(one, two)


@pytest.mark.slow
def test_random_policy_mostly_moves_the_object(tmp_path):
    store = collect("top-down", tmp_path / "m.zarr", 8, 40, seed=0, env_overrides=SMALL, progress=False)
    assert store.object_motion_fraction() > 0.25
    pose = store.array("object_pose")
    moved = [np.linalg.norm(pose[s.stop - 1, 0, :2] - pose[s.start, 0, :2]) > 0.01
             for s in map(store.episode_slice, range(store.n_episodes))]
    assert np.mean(moved) >= 0.75  # most episodes push the box by more than a centimetre
    actions = store.array("action")
    assert np.all(np.abs(actions) <= 0.25 + 1e-6)


@pytest.mark.slow
def test_aimless_policy_moves_the_object_less(tmp_path):
    from vismpc.data.collect import collect_episode
    from vismpc.envs import make_env

    env = make_env("top-down", **SMALL)

    def motion(cfg):
        eps = [collect_episode(env, s, 30, cfg)["object_pose"] for s in range(6)]
        return np.mean([np.linalg.norm(np.diff(p[:, 0, :2], axis=0), axis=-1).sum() for p in eps])

    assert motion(RandomPushConfig()) > 2 * motion(RandomPushConfig(p_aim=0.0))


class _Square:
    """A `vismpc.parallel` worker that records its calls and whether it was closed."""

    closed = 0

    def __call__(self, job: int) -> int:
        return job * job

    def close(self) -> None:
        type(self).closed += 1


def test_parallel_map_in_process_keeps_job_order_and_closes_the_worker():
    assert parallel_map(_Square, [3, 1, 2]) == [9, 1, 4] and _Square.closed == 1
    it = parallel_imap(_Square, range(5))
    assert next(it) == 0
    it.close()  # a consumer that stops early (e.g. a failed store append) still closes the worker
    assert _Square.closed == 2
    with pytest.raises(ConfigError):
        parallel_map(_Square, [1], workers=0)
    assert gpu_share("cuda:0", 4) == 0.25 and gpu_share("cpu", 4) == 0.0
