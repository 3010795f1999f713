"""Benchmark task sampling and a tiny end-to-end closed-loop plan with the video world model."""

import numpy as np
import pytest
import torch

from vismpc.errors import ConfigError
from vismpc.evaluate.video_push import (PlanSettings, make_benchmark_env, object_pixels, plan_one_task, run_task,
                                        sample_multi_task, sample_pushing_task)
from vismpc.methods.video.model import VideoConfig, VideoPredictor
from vismpc.methods.video.world import VideoWorldModel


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


def test_pushing_task_designates_object_and_a_distant_goal(env):
    task = sample_pushing_task(env, 3)
    env.set_state(task.state)
    assert np.allclose(task.designated, object_pixels(env)[[0]], atol=1e-6)
    assert 3.0 < np.linalg.norm(task.goals[0] - task.designated[0]) < 20.0
    again = sample_pushing_task(env, 3)
    assert np.allclose(again.goals, task.goals) and np.allclose(again.designated, task.designated)


def test_multi_task_goal_lies_past_the_stationary_object(env):
    task = sample_multi_task(env, 1)
    a, b = task.designated
    assert np.allclose(task.goals[1], b)  # the obstacle must stay where it is
    assert np.dot(a - b, task.goals[0] - b) < 0  # the moved object's goal is on the obstacle's far side


def test_tiny_closed_loop_plan_moves_designated_pixel_to_goal(env):
    torch.manual_seed(0)
    model = ActionFlow(VideoConfig(model="dna", height=16, width=16, channels=(2, 4), context=1))
    world = VideoWorldModel(model, repeat=2)
    task = sample_pushing_task(env, 0)
    settings = PlanSettings(population=32, elites=4, iterations=2, blocks=2, repeat=2, plans=3)
    world.set_designated(task.designated)
    start = np.linalg.norm(world.designated_mean().numpy() - task.goals, axis=1)[0]
    result = run_task(env, task, world, settings, record=True)
    final = np.linalg.norm(world.designated_mean().numpy() - task.goals, axis=1)[0]
    assert final < 0.5 * start
    assert result.frames.shape[0] == 3 * 2 * 2 and result.frames.dtype == np.uint8
    assert len(result.plan_times_s) == 3


def test_plan_one_task_rejects_pixels_outside_the_image(tmp_path):
    with pytest.raises(ConfigError, match="must lie in the"):
        plan_one_task(tmp_path / "none", (70.0, 3.0), (10.0, 10.0), tmp_path / "x.gif")


def test_clicked_pixels_are_scored_with_their_object(env):
    from dataclasses import replace

    task = sample_pushing_task(env, 2)
    env.set_state(task.state)
    off = np.array([[1.5, -2.0]])
    assert np.allclose(replace(task, offsets=off).tracked_pixels(env), task.designated + off)
