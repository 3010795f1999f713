"""Benchmark task sampling and a tiny end-to-end closed-loop plan with the video world model."""

import copy

import numpy as np
import pytest
import torch

from vismpc.api import plan_clicked_task
from vismpc.control import Hook
from vismpc.envs.visual_tasks import make_benchmark_env, object_pixels, sample_multi_task, sample_pushing_task
from vismpc.errors import ConfigError
from vismpc.methods.video.model import VideoConfig, VideoPredictor
from vismpc.methods.video.world import VideoWorldModel
from vismpc.mpc import PlanSettings, run_pixel_task


class ActionFlow(VideoPredictor):
    """A DNA model with known physics: the whole image moves with the action as the camera sees the
    table (+x world -> +col, +y world -> -row), `gain` pixels per m/s per step."""

    gain = 8.0

    def core(self, x, action, robot, state):
        flow = torch.stack([-action[:, 1], action[:, 0]], 1) * self.gain
        flows = flow[:, None, :, None, None].expand(-1, 1, 2, *x.shape[-2:])
        return flows, x.new_zeros(x.shape[0], 0, *x.shape[-2:]), robot, state


@pytest.fixture(scope="module")
def env():
    e = make_benchmark_env()
    yield e
    e.close()


@pytest.mark.slow
@pytest.mark.parametrize("distance, band", [("paper", (20.0, 30.5)), ("short", (3.0, 20.0))])
def test_pushing_task_designates_object_and_a_distant_goal(env, distance, band):
    for seed in range(3):
        task = sample_pushing_task(env, seed, distance=distance)
        env.set_state(task.state)
        assert np.allclose(task.designated, object_pixels(env)[[0]], atol=1e-6)
        assert band[0] < np.linalg.norm(task.goals[0] - task.designated[0]) < band[1]
        again = sample_pushing_task(env, seed, distance=distance)
        assert np.allclose(again.goals, task.goals) and np.allclose(again.designated, task.designated)
    with pytest.raises(ConfigError, match="unknown pushing distance"):
        sample_pushing_task(env, 0, distance="far")


def test_multi_task_goal_lies_past_the_stationary_object(env):
    task = sample_multi_task(env, 1)
    a, b = task.designated
    assert np.allclose(task.goals[1], b)  # the obstacle must stay where it is
    assert np.dot(a - b, task.goals[0] - b) < 0  # the moved object's goal is on the obstacle's far side


class Beliefs(Hook):
    """Records the world model's designated-pixel mean at every plan."""

    def __init__(self, world):
        self.world, self.means, self.steps = world, [], 0

    def on_plan(self, event):
        self.means.append(self.world.designated_mean().numpy())

    def on_step(self, event):
        self.steps += 1


@pytest.mark.slow
def test_tiny_closed_loop_plan_moves_designated_pixel_to_goal(env):
    torch.manual_seed(0)
    model = ActionFlow(VideoConfig(model="dna", height=16, width=16, channels=(2, 4), context=1))
    world = VideoWorldModel(model, repeat=2)
    task = sample_pushing_task(env, 0)
    settings = PlanSettings(population=32, elites=4, iterations=2, blocks=2, repeat=2, plans=3)
    world.set_designated(task.designated)
    start = np.linalg.norm(world.designated_mean().numpy() - task.goals, axis=1)[0]
    beliefs = Beliefs(world)
    result = run_pixel_task(env, task, world, settings, record=True, hooks=[beliefs])
    final = np.linalg.norm(world.designated_mean().numpy() - task.goals, axis=1)[0]
    assert final < 0.5 * start
    assert result.frames.shape[0] == 3 * 2 * 2 and result.frames.dtype == np.uint8
    assert len(result.plan_times_s) == 3 and beliefs.steps == 3 * 2
    # the designated pixels are propagated after each executed block, before the next plan
    assert all(np.linalg.norm(a - b) > 0.1 for a, b in zip(beliefs.means[:-1], beliefs.means[1:], strict=True))


@pytest.mark.slow
def test_a_run_is_reproducible_and_starts_from_the_task_state(env):
    model = ActionFlow(VideoConfig(model="dna", height=16, width=16, channels=(2, 4), context=2))
    settings = PlanSettings(population=16, elites=4, iterations=1, blocks=2, repeat=2, plans=2)
    task = sample_pushing_task(env, 1)
    runs = [run_pixel_task(env, task, VideoWorldModel(model, repeat=2), settings) for _ in range(2)]
    assert runs[0].final_dist_px == runs[1].final_dist_px and runs[0].tracking_error_px == runs[1].tracking_error_px
    env.set_state(task.state)
    assert np.allclose(runs[0].start_dist_px, np.linalg.norm(task.tracked_pixels(env) - task.goals, axis=1))


@pytest.mark.slow
def test_a_compiled_world_model_predicts_what_the_eager_one_does():
    torch.manual_seed(0)
    model = VideoPredictor(VideoConfig(model="sna", height=16, width=16, channels=(4, 8), context=2))
    eager, compiled = VideoWorldModel(model, repeat=2), VideoWorldModel(copy.deepcopy(model), repeat=2, compile=True)
    rgb = np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8)
    obs = [{"rgb": {model.config.camera: rgb}, "robot": np.zeros(4, np.float32)}] * 2
    actions = torch.rand(8, 3, 2) - 0.5
    preds = []
    for world in (eager, compiled):
        world.set_designated([[20.0, 30.0]])
        preds.append(world.rollout(world.observe(obs), actions))
    assert torch.allclose(preds[0].images, preds[1].images, atol=1e-4)
    assert torch.allclose(preds[0].pixel_dists, preds[1].pixel_dists, atol=1e-5)
    assert not torch.equal(preds[0].images[0], preds[0].images[1])  # the actions matter


def test_planning_a_clicked_task_rejects_pixels_outside_the_image(tmp_path):
    with pytest.raises(ConfigError, match="must lie in the"):
        plan_clicked_task(tmp_path / "none", (70.0, 3.0), (10.0, 10.0), tmp_path / "x.gif")


def test_clicked_pixels_are_scored_with_their_object(env):
    from dataclasses import replace

    task = sample_pushing_task(env, 2)
    env.set_state(task.state)
    off = np.array([[1.5, -2.0]])
    assert np.allclose(replace(task, offsets=off).tracked_pixels(env), task.designated + off)


@pytest.mark.slow
def test_the_benchmark_suite_runs_from_a_checkpoint_and_writes_its_gif(tmp_path):
    """The benchmark's path: a worker loads the model from its checkpoint, samples configuration i
    of the suite and runs it through the episode runner; the first one's GIF panels are written."""
    from vismpc.checkpoint import save_checkpoint
    from vismpc.config import to_dict
    from vismpc.evaluate.video_push import run_suite

    torch.manual_seed(0)
    cfg = VideoConfig(model="sna", height=16, width=16, channels=(2, 4), context=2)
    save_checkpoint(tmp_path / "sna", VideoPredictor(cfg), {"model": to_dict(cfg)}, kind="video", meta={})
    settings = PlanSettings(population=8, elites=2, iterations=1, blocks=2, repeat=2, plans=2)
    out = run_suite("multi", tmp_path / "sna", 2, settings, progress=False, gif=tmp_path / "m.gif")
    assert len(out["tasks"]) == 2 and len(out["tasks"][0]["final"]) == 2  # moved object and obstacle
    assert {"moved_improvement_px", "stationary_improvement_px", "plan_time_s"} <= set(out)
    import imageio.v3 as iio

    assert iio.imread(tmp_path / "m.gif").shape[0] == 2 * 2 * 2  # plans x blocks x repeat panels
    with pytest.raises(ConfigError, match="unknown suite"):
        run_suite("juggling", tmp_path / "sna", 1, settings)


@pytest.mark.slow
def test_a_stopped_benchmark_resumes_from_its_cache_and_a_retrained_model_reruns(tmp_path):
    """Finished configurations are read back (not rerun), a torn last line is cut off, and a model
    with other weights does not match the cached results."""
    from vismpc.checkpoint import save_checkpoint
    from vismpc.config import to_dict
    from vismpc.evaluate.video_push import JobCache, job_key, run_jobs, suite_jobs

    torch.manual_seed(0)
    cfg = VideoConfig(model="dna", height=16, width=16, channels=(2, 4), context=2)
    save_checkpoint(tmp_path / "dna", VideoPredictor(cfg), {"model": to_dict(cfg)}, kind="video", meta={})
    settings = PlanSettings(population=8, elites=2, iterations=1, blocks=2, repeat=2, plans=1)
    jobs = suite_jobs("pushing", tmp_path / "dna", 2, settings)
    cache = tmp_path / "run.jobs.jsonl"
    first = run_jobs(jobs, progress=False, cache=cache)
    with cache.open("a") as f:
        f.write('{"key": "torn')  # killed mid-write
    assert set(JobCache(cache).results) == {job_key(j) for j in jobs}
    assert cache.read_text().endswith("\n")
    again = run_jobs(jobs, progress=False, cache=cache)
    assert [r.final_dist_px for r in again] == [r.final_dist_px for r in first]
    assert len(cache.read_text().splitlines()) == 2  # nothing rerun
    retrained = VideoPredictor(cfg)
    with torch.no_grad():
        next(retrained.parameters()).add_(0.1)
    save_checkpoint(tmp_path / "dna", retrained, {"model": to_dict(cfg)}, kind="video", meta={})
    run_jobs(jobs[:1], progress=False, cache=cache)
    assert len(cache.read_text().splitlines()) == 3  # new weights: rerun



def test_the_cache_key_holds_the_precision_the_rollouts_really_use(tmp_path, monkeypatch):
    """'auto' is keyed as what it resolves to: a cache filled in fp32 is not extended in bf16 on a CPU
    with native bf16, and 'auto' on a CPU without it finds the fp32 results."""
    from vismpc import device as device_mod
    from vismpc.checkpoint import save_checkpoint
    from vismpc.config import to_dict
    from vismpc.evaluate.video_push import job_key, suite_jobs

    cfg = VideoConfig(model="dna", height=16, width=16, channels=(2, 4), context=2)
    save_checkpoint(tmp_path / "dna", VideoPredictor(cfg), {"model": to_dict(cfg)}, kind="video", meta={})
    key = lambda precision: job_key(suite_jobs("pushing", tmp_path / "dna", 1, PlanSettings(precision=precision))[0])  # noqa: E731
    for native, resolved in ((False, "fp32"), (True, "bf16")):
        monkeypatch.setattr(device_mod, "cpu_has_native_bf16", lambda native=native: native)
        assert key("auto") == key(resolved)
        assert key("fp32") != key("bf16")
        assert f'"precision": "{resolved}"' in key("auto")

def test_table3_tasks_push_15_and_30_cm_and_come_with_a_goal_image(env):
    from vismpc.envs.wrappers import current_observation

    for distance, metres in (("15cm", 0.15), ("30cm", 0.30)):
        task = sample_pushing_task(env, 4, distance=distance, goal_image=True)
        env.set_state(task.state)
        start_xy = env.object_points().mean(1)[0, :2].copy()  # the designated pixel's point
        before = current_observation(env)["rgb"]["angled_south"]
        env.set_state(task.goal_state)
        assert abs(np.linalg.norm(env.object_points().mean(1)[0, :2] - start_xy) - metres) < 0.015
        assert np.linalg.norm(object_pixels(env)[0] - task.goals[0]) < 1.0  # the goal image shows the goal pixel
        assert np.abs(current_observation(env)["rgb"]["angled_south"].astype(int) - before).max() > 50


@pytest.mark.slow
def test_retrying_relocalises_designated_pixels_before_every_plan(env):
    """With the oracle tracker the designated pixels come from the real scene before each plan (so
    the belief at the end is the truth); with registration every designated pixel has a source in
    the start and in the goal image, weighted by eq. 10."""
    from vismpc.methods.video.registration import Registration, RegistrationConfig, RegistrationNet
    from vismpc.methods.video.tracking import OracleTracker, RegistrationTracker

    model = ActionFlow(VideoConfig(model="dna", height=16, width=16, channels=(2, 4), context=1))
    settings = PlanSettings(population=16, elites=4, iterations=1, blocks=2, repeat=2, plans=3)
    task = sample_pushing_task(env, 0, distance="15cm", goal_image=True)
    beliefs, world = Beliefs(None), VideoWorldModel(model, repeat=2)
    beliefs.world = world
    oracle = OracleTracker(lambda info: task.tracked_pixels(env, info["object_points"]))
    result = run_pixel_task(env, task, world, settings, hooks=[beliefs], tracker=oracle)
    assert result.tracking_error_px[0] < 1e-6
    registration = Registration(RegistrationNet(RegistrationConfig(channels=(2, 4, 4), height=64, width=64)))
    tracker = RegistrationTracker(registration, "angled_south")
    result = run_pixel_task(env, task, world, settings, record=True, tracker=tracker)
    assert world.dists.shape[0] == 2  # the start image's and the goal image's estimate of the one pixel
    assert len(tracker.panels()) == 2 and result.frames.shape[2] == 3 * 64 * (2 + 2 + 2)


def test_suite_success_counts_objects_brought_within_a_third_and_the_obstacle_kept():
    from vismpc.evaluate.video_push import summarize_suite
    from vismpc.mpc import PixelTaskResult

    def task(start, final):
        return PixelTaskResult(start_dist_px=start, final_dist_px=final, plan_times_s=[0.1],
                               tracking_error_px=[0.0] * len(start))

    push = summarize_suite("pushing", [task([30.0], [9.0]), task([30.0], [12.0]), task([30.0], [31.0])])
    assert push["success"] == pytest.approx(1 / 3) and push["halved"] == pytest.approx(2 / 3)
    # multi: the obstacle (goal = its start pixel) may drift at most 2 px
    multi = summarize_suite("multi", [task([30.0, 0.5], [5.0, 2.0]), task([30.0, 0.5], [5.0, 3.0])])
    assert multi["success"] == 0.5 and multi["halved"] == 0.5
