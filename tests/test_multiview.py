"""Two-view video models (VF §7): one model over both cameras, per-view designated pixels, costs
that combine the views with per-view weights."""

import numpy as np
import pytest
import torch

from vismpc.actions import ActionSpec
from vismpc.costs import PixelDistanceCost
from vismpc.data.collect import collect
from vismpc.envs import make_env
from vismpc.errors import ConfigError, DatasetError
from vismpc.methods.video.model import VideoConfig, VideoPredictor, VideoTraining, load_video_model, train_video
from vismpc.methods.video.world import VideoPrediction, VideoWorldModel
from vismpc.nn.warp import point_distribution
from vismpc.planning import CEMConfig, CEMPlanner
from vismpc.train import TrainConfig

GRASP = {"cameras": ("front", "side"), "action_dim": 4, "robot_dim": 8, "action_from_robot": (3, 4, 5, 7)}


def two_view(**kw):
    return VideoConfig(model="sna", height=16, width=16, channels=(4, 8), context=2, **{**GRASP, **kw})


def test_a_two_view_model_predicts_every_view_and_each_view_sees_the_other():
    torch.manual_seed(0)
    net = VideoPredictor(two_view()).eval()
    g = torch.Generator().manual_seed(0)
    ctx, robot = torch.rand(3, 2, 2, 3, 16, 16, generator=g), torch.rand(3, 2, 8, generator=g)
    actions = torch.rand(3, 1 + 4, 4, generator=g)
    dists = point_distribution(torch.tensor([[5.0, 6.0], [10.0, 3.0]]), 16, 16).expand(3, 2, -1, -1)
    dists = dists.reshape(3, 2, 1, 16, 16)  # one designated pixel per view
    with torch.no_grad():
        out = net(ctx, robot, actions, dists=dists)
        assert out.images.shape == (3, 4, 2, 3, 16, 16) and out.pixel_dists.shape == (3, 4, 2, 1, 16, 16)
        assert out.robot.shape == (3, 4, 8) and out.masks.shape == (3, 4, 2, 2, 16, 16)
        assert torch.allclose(out.pixel_dists.sum((-2, -1)), torch.ones(3, 4, 2, 1), atol=1e-4)
        other = ctx.clone()
        other[:, :, 1] = torch.rand(3, 2, 3, 16, 16, generator=g)  # change only the side view
        changed = net(other, robot, actions, dists=dists)
    assert not torch.allclose(changed.images[:, :, 0], out.images[:, :, 0])  # the front view noticed
    with torch.no_grad():  # one shared context (planning) predicts what its copies do, view by view
        same = actions.clone()
        same[:, 0] = same[0, 0]
        copies = net(ctx[:1].expand(3, -1, -1, -1, -1, -1), robot[:1].expand(3, -1, -1), same,
                     dists=dists[:1].expand(3, -1, -1, -1, -1))
        shared = net(ctx[:1], robot[:1], same, dists=dists[:1])
    assert torch.allclose(shared.images, copies.images, atol=1e-5)
    assert torch.allclose(shared.pixel_dists, copies.pixel_dists, atol=1e-6)
    with pytest.raises(ConfigError, match="2-view model needs context"):
        net(ctx[:, :, 0], robot, actions)
    with pytest.raises(ConfigError, match="two or more distinct views"):
        VideoConfig(cameras=("front",))


def test_a_two_view_cost_with_one_views_weight_near_zero_follows_the_other_view():
    """An analytic two-view world: action (x, y, z) moves the designated pixel by (-z, x) in the
    front view and by (-z, y) in the side view. The views' goals disagree on the height."""
    spec = ActionSpec.box([-1.0] * 3, [1.0] * 3)
    start = torch.tensor([[8.0, 8.0], [8.0, 8.0]])  # [V*P,2] (row, col): front, side
    goals = torch.tensor([[4.0, 10.0], [12.0, 6.0]])  # front wants up and right, side down and left

    def rollout(actions):  # [B,H,3] -> pixel distributions [B,H,2,16,16] of the moved points
        a = actions.cumsum(1)
        front = start[0] + torch.stack([-a[..., 2], a[..., 0]], -1)
        side = start[1] + torch.stack([-a[..., 2], a[..., 1]], -1)
        pts = torch.stack([front, side], 2)  # [B,H,2,2]
        return VideoPrediction(None, point_distribution(pts.reshape(-1, 2), 16, 16).reshape(*pts.shape[:3], 16, 16),
                               None)

    ends = {}
    for weights in ((1.0, 1e-3), (1e-3, 1.0)):
        cost = PixelDistanceCost(weights=weights)
        plan = CEMPlanner(spec, CEMConfig(horizon=4, population=400, elites=20, iterations=5), seed=0).plan(
            lambda a, cost=cost: cost(rollout(a), goals))
        ends[weights] = plan.sum(0)  # total displacement (x, y, z)
    front_led, side_led = ends[(1.0, 1e-3)], ends[(1e-3, 1.0)]
    assert front_led[2] > 3.0 and front_led[0] > 1.5   # up and right: the front view's goal
    assert side_led[2] < -3.0 and side_led[1] < -1.5   # down and left: the side view's goal


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny two-view SNA trained a few steps on a few grasp episodes: (folder, dataset, train result)."""
    tmp = tmp_path_factory.mktemp("two_view")
    data = collect("grasp", tmp / "g.zarr", episodes=6, length=12, env_overrides={"height": 32, "width": 32},
                   progress=False)
    cfg = two_view(horizon=3, eval_windows=4, foresight_windows=0)
    res = train_video(data.path, tmp / "m", VideoTraining(cfg, TrainConfig(steps=6, batch_size=4, eval_every=6,
                                                                         lr=3e-3, threads=1)), progress=False)
    return tmp / "m", data.path, res


@pytest.mark.slow
def test_a_two_view_model_trains_on_grasp_data_and_plans_through_the_world_model(trained, tmp_path):
    folder, data, res = trained
    with pytest.raises(DatasetError, match="action has 4 dims, the model 2"):
        train_video(data, tmp_path / "bad", VideoTraining(VideoConfig(camera="front"), TrainConfig(steps=1)),
                    progress=False)
    assert np.isfinite(res.metrics["val_l2"]) and len(res.metrics["psnr_per_step"]) == 3
    model = load_video_model(folder)
    assert model.config.views == ("front", "side")
    env = make_env("grasp", height=32, width=32)
    obs, _ = env.reset(seed=0)
    world = VideoWorldModel(model, obs_size=(32, 32), repeat=1)
    world.set_designated([[[16.0, 16.0]], [[12.0, 20.0]]])  # [V,P,2]
    pred = world.rollout(world.observe([obs, obs]), torch.zeros(5, 4, 4))
    assert pred.images.shape == (5, 4, 2, 3, 16, 16) and pred.pixel_dists.shape == (5, 4, 2, 16, 16)
    assert world.designated_mean().shape == (2, 2)
    with pytest.raises(ConfigError, match="same number of designated pixels"):
        world.set_designated([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])


@pytest.mark.slow
def test_relocate_and_lift_tasks_run_through_the_benchmark_loop_and_are_scored_in_cm(trained, tmp_path):
    from vismpc.envs.grasp_tasks import LIFT_HEIGHT, sample_lift_task
    from vismpc.evaluate.video_push import run_jobs, suite_jobs
    from vismpc.mpc import PlanSettings

    env = make_env("grasp")
    task = sample_lift_task(env, 3)
    assert task.designated.shape == (2, 2) and task.views == (0, 1)
    assert np.all(task.goals[:, 0] < task.designated[:, 0] - 5)  # the goal is higher up in both views
    assert np.isclose(task.goal_point[2] - env.object_poses()[0, 2], LIFT_HEIGHT)
    settings = PlanSettings(population=8, elites=2, iterations=1, blocks=2, repeat=2, plans=2)
    jobs = [*suite_jobs("relocate", trained[0], 1, settings, gif=True),
            *suite_jobs("lift", trained[0], 1, PlanSettings(planner="uniform", blocks=2, repeat=2, plans=2))]
    results = run_jobs(jobs, progress=False, cache=tmp_path / "c.jsonl")
    for r in results:
        assert len(r.final_dist_px) == 2 and r.final_dist_cm > 0 and r.grasped in (True, False)
    assert results[0].frames.shape[1] == 2 * 3 * 64  # one row per view in the GIF
    with pytest.raises(ConfigError, match="unknown planner"):
        run_jobs(suite_jobs("lift", trained[0], 1, PlanSettings(planner="nope", plans=1)), progress=False)


@pytest.mark.slow
def test_vismpc_plan_runs_the_grasp_scene_from_a_sampled_task_or_pixels_per_view(trained, tmp_path, monkeypatch,
                                                                                 capsys):
    import sys

    from vismpc.cli import main

    def cli(*args):
        monkeypatch.setattr(sys, "argv", ["vismpc", "plan", "--env", "grasp", "--model", str(trained[0]), *args])
        try:
            main()
        except SystemExit as exc:
            assert not exc.code, capsys.readouterr().err
        return capsys.readouterr().out

    out = cli("--show", "--out", str(tmp_path / "scene.gif"), "--seed", "2")  # writes scene.png
    assert "cameras front, side" in out and (tmp_path / "scene.png").is_file()
    out = cli("--task", "lift", "--plans", "1", "--seed", "3", "--out", str(tmp_path / "lift.gif"),
              "--record", str(tmp_path / "lift.rrd"))
    assert "grasp scene, lift: designated pixel to goal per view (front, side)" in out and "lifted" in out
    assert (tmp_path / "lift.gif").is_file()
    from vismpc.recording import read_recording

    rows = read_recording(tmp_path / "lift.rrd")  # both views: real images, beliefs, goals, predictions, truth
    for cam in ("front", "side"):
        assert rows[f"/camera/{cam}"] == 4 and rows[f"/camera/{cam}/true_designated"] == 4  # reset + 3 steps
        assert rows[f"/camera/{cam}/designated"] == rows[f"/camera/{cam}/goal"] == rows[f"/prediction/{cam}/h0"] == 1
    out = cli("--start-pixel", "40,30", "--start-pixel", "40,34", "--goal-pixel", "30,30", "--goal-pixel", "30,34",
              "--plans", "1", "--out", str(tmp_path / "pixels.gif"))
    assert "grasp scene, pixels" in out and (tmp_path / "pixels.gif").is_file()
    from vismpc.api import plan_gripper_task

    with pytest.raises(ConfigError, match="one designated and one goal pixel per camera view"):
        plan_gripper_task(trained[0], tmp_path / "x.gif", pixels=([[40, 30]], [[30, 30]]))
    with pytest.raises(ConfigError, match="unknown gripper task 'juggle'"):
        plan_gripper_task(trained[0], tmp_path / "x.gif", task="juggle")
