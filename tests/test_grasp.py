"""The gripper scene (VF §7): the grasp reflex, lifting an object, gripper datasets."""

import numpy as np
import pytest

from vismpc.actions import ActionSpec, Continuous, Discrete
from vismpc.data.collect import collect
from vismpc.data.store import EpisodeStore
from vismpc.envs import make_env
from vismpc.envs.policy import RandomGraspConfig, RandomGraspPolicy
from vismpc.envs.tabletop import FINGER_OPEN_HALF_GAP
from vismpc.errors import ConfigError

SMALL = {"height": 32, "width": 32}


@pytest.fixture(scope="module")
def env():
    e = make_env("grasp", **SMALL)
    yield e
    e.close()


def move_to(env, xyz, close, steps):
    """Steps a proportional controller towards `xyz` with the close command; returns the last info."""
    for _ in range(steps):
        v = np.clip((np.asarray(xyz) - env.robot_state()[:3]) / env.config.dt, -0.2, 0.2)
        *_, info = env.step(np.r_[v, close])
    return info


def test_the_action_spec_of_the_gripper_has_a_discrete_close_command(env):
    spec = ActionSpec.from_space(env.action_space)
    assert [type(d) for d in spec.dims] == [Continuous] * 3 + [Discrete] and spec.dims[3] == Discrete((0.0, 1.0))
    assert np.allclose(spec.high().numpy(), [0.2, 0.2, 0.2, 1.0])
    assert env.observation_space["robot"].shape == (8,)
    env.reset(seed=0)
    env.step((np.zeros(3, np.float32), 1))  # the Gymnasium tuple form is accepted too
    assert env.robot_state()[7] == 1.0
    with pytest.raises(ConfigError, match="4 numbers"):
        env.step(np.zeros(2))


def test_the_reflex_closes_the_gripper_below_its_height_and_not_above(env):
    cfg = RandomGraspConfig()
    policy = RandomGraspPolicy(cfg, np.random.default_rng(0))
    env.reset(seed=1)
    for height, closes in ((cfg.reflex_height + 0.02, False), (cfg.reflex_height - 0.005, True)):
        env.data.qpos[2] = height
        assert policy.reflex(env, 0.0) == float(closes)
    no_reflex = RandomGraspPolicy(RandomGraspConfig(reflex=False), np.random.default_rng(0))
    assert no_reflex.reflex(env, 0.0) == 0.0
    # in the closed loop: a policy step taken low down commands the fingers closed
    policy.steps_left, policy.target = 5, np.r_[env.robot_state()[:2], 0.0]
    assert policy.act(env)[3] == 1.0


def test_a_scripted_grasp_lifts_an_object_and_the_lifted_flag_says_so(env):
    _, info = env.reset(seed=3)
    target = info["object_pose"][0, :2]
    assert not info["object_lifted"].any()
    move_to(env, [*target, 0.08], 0, 20)
    info = move_to(env, [*target, 0.004], 0, 15)
    assert not info["object_lifted"].any()  # down around it, open: not a grasp
    move_to(env, [*target, 0.004], 1, 8)
    assert env.robot_state()[6] < 2 * FINGER_OPEN_HALF_GAP - 0.01  # the fingers closed onto the object
    info = move_to(env, [*target, 0.12], 1, 20)
    assert info["object_lifted"][0] and info["object_pose"][0, 2] > 0.08
    assert not info["object_lifted"][1]
    info = move_to(env, [*target, 0.12], 0, 15)  # let go: it falls back onto the table
    assert not info["object_lifted"].any() and info["object_pose"][0, 2] < 0.03


def test_a_gripper_state_round_trips_with_its_close_command(env):
    env.reset(seed=4)
    move_to(env, [0.0, 0.0, 0.05], 1, 3)
    state = env.get_state()
    env.reset(seed=5)
    env.set_state(state)
    assert env.robot_state()[7] == 1.0


@pytest.mark.slow
def test_gripper_datasets_record_grasps_and_the_reflex_makes_them_common(tmp_path):
    fractions = {}
    for reflex in (True, False):
        store = collect("grasp", tmp_path / f"{reflex}.zarr", episodes=16, length=30, grasp_reflex=reflex,
                        env_overrides=SMALL, progress=False)
        info = store.info()
        assert info["arrays"]["action"] == [4] and info["arrays"]["robot"] == [8]
        assert info["arrays"]["object_lifted"] == [2]
        fractions[reflex] = info["grasp_episode_fraction"]
    assert fractions[True] > fractions[False] and fractions[True] >= 0.1
    assert EpisodeStore.open(tmp_path / "True.zarr").attrs["collection"]["policy"]["reflex"] is True
    with pytest.raises(ConfigError, match="not a gripper"):
        collect("top-down", tmp_path / "p.zarr", episodes=1, length=3, grasp_reflex=False, progress=False)


@pytest.mark.slow
def test_the_scripted_upper_bound_relocates_and_lifts_within_the_planners_step_budget(env):
    """The gripper benchmark's ceiling (`run_scripted_task`): from the true state it grasps object 0
    and meets both suites' success criteria in their 30 real steps; the lift is not done in 6 steps."""
    from vismpc.envs.grasp_tasks import success
    from vismpc.evaluate.video_push import SUITE_PLANS, sampler, suite_seed
    from vismpc.mpc import run_scripted_task

    for kind in ("relocate", "lift"):
        task = sampler(kind)(env, suite_seed(0, 1))
        r = run_scripted_task(env, task, SUITE_PLANS[kind] * 3, record=True)
        assert r.grasped and success(kind, r.final_dist_cm, r.lift_cm), (kind, r.final_dist_cm, r.lift_cm)
        assert r.frames.shape == (SUITE_PLANS[kind] * 3 + 1, 32, 64, 3)  # both views side by side
        assert max(r.final_dist_px) < min(r.start_dist_px)
        assert 5 < r.moved_at_step < SUITE_PLANS[kind] * 3  # the gripper has to get there first
    short = run_scripted_task(env, sampler("lift")(env, suite_seed(0, 1)), 6)
    assert not success("lift", short.final_dist_cm, short.lift_cm)


@pytest.mark.slow
def test_the_near_tasks_keep_the_scene_and_put_the_open_gripper_within_reach_of_object_0(env):
    """`relocate_near` / `lift_near`: the same objects and goal as the scene's task, the gripper moved
    2-4 cm beside object 0 and 5-7 cm up, open and at rest; the scripted ceiling then touches the
    object sooner. A position off the table is one clear error."""
    from vismpc.envs.grasp_tasks import NEAR_HEIGHT, NEAR_RANGE
    from vismpc.evaluate.video_push import sampler, suite_seed
    from vismpc.mpc import run_scripted_task

    for kind in ("relocate", "lift"):
        far = sampler(kind)(env, suite_seed(0, 2))
        far_moved = run_scripted_task(env, far, 30).moved_at_step
        near = sampler(f"{kind}_near")(env, suite_seed(0, 2))
        np.testing.assert_allclose(near.goal_point, far.goal_point, atol=1e-6)
        env.set_state(near.state)
        gripper, centre = env.robot_state(), env.object_poses()[0, :2]
        assert NEAR_RANGE[0] - 1e-6 <= np.linalg.norm(gripper[:2] - centre) <= NEAR_RANGE[1] + 1e-6
        assert NEAR_HEIGHT[0] <= gripper[2] <= NEAR_HEIGHT[1]
        assert np.allclose(gripper[3:6], 0) and gripper[7] == 0 and gripper[6] > 0.02  # at rest, open
        assert run_scripted_task(env, near, 30).moved_at_step < far_moved
    with pytest.raises(ConfigError, match="outside the workspace"):
        env.place_gripper([0.0, 0.0, -0.01])


def test_the_run_time_reflex_closes_the_robot_low_down_and_the_planned_rollouts_predict_when():
    """`ReflexActions` overrides an open command below the reflex height (and says so in the info a
    `StoreRecorder` keeps); `GraspReflex.plan` predicts from the planned z velocity the same steps."""
    import torch

    from vismpc.control import StepEvent, StepRecord, StoreRecorder
    from vismpc.envs.reflex import REFLEX_HEIGHT, GraspReflex, ReflexActions

    env = ReflexActions(make_env("grasp", **SMALL))
    obs, info = env.reset(seed=2)
    env.unwrapped.data.qpos[2] = 0.05  # fingertips 5 cm up, open
    robot = env.unwrapped.robot_state().copy()
    actions = np.tile(np.float32([0.0, 0.0, -0.05, 0.0]), (14, 1))  # down 5 mm a step, the plan says "open"
    real = []
    for a in actions:
        obs, _, _, _, info = env.step(a)
        real.append(info["applied_action"][3])
    real = np.asarray(real)
    assert real[0] == 0.0 and real[-1] == 1.0 and env.unwrapped.robot_state()[7] == 1.0
    assert env.unwrapped.robot_state()[2] < REFLEX_HEIGHT
    planned = GraspReflex.for_env(env).plan(torch.from_numpy(robot), torch.from_numpy(actions)[None])[0, :, 3].numpy()
    assert abs(int(np.argmax(planned)) - int(np.argmax(real))) <= 1, (planned, real)
    assert planned[np.argmax(planned):].all()  # closed from then on, as the robot is
    recorder = StoreRecorder(3)  # a dataset episode keeps what the robot ran, not the plan's "open"
    recorder.on_reset(obs, info, None)
    obs, _, _, _, info = env.step(actions[0])
    recorder.on_step(StepEvent(0, StepRecord(actions[0], 0.0, False, False, info), obs))
    assert recorder.frames["action"][0][3] == 1.0
    # above the height the plan's own close command stands, and the reflex needs a gripper
    up = torch.tensor([[[0.0, 0.0, 0.05, 1.0], [0.0, 0.0, 0.05, 0.0]]])
    assert GraspReflex().plan(torch.tensor([0, 0, 0.05]), up)[0, :, 3].tolist() == [1.0, 0.0]
    with pytest.raises(ConfigError, match="gripper"):
        ReflexActions(make_env("top-down"))
    env.close()


@pytest.mark.slow
def test_a_task_restarted_midway_through_the_scripted_lift_holds_the_object_and_continues_the_script(env):
    """`scripted_midway` (the drop test's start): after 12 scripted steps of a near lift the object is
    held off the table, the restarted task's designated pixels are where it now is, the context has
    the 13 observations, and its continuation keeps it up while the same steps opened let it fall."""
    from vismpc.envs.grasp_tasks import scripted_midway
    from vismpc.envs.wrappers import ResetToState
    from vismpc.evaluate.video_push import sampler, suite_seed

    task = sampler("lift_near")(env, suite_seed(0, 0))
    later, history, rest = scripted_midway(env, task, 12, 6)
    assert len(history) == 13 and rest.shape == (6, 4)
    _, info = ResetToState(env).reset(options={"state": later.state})
    assert env.object_lifted()[task.objects[0]]
    np.testing.assert_allclose(later.designated, task.tracked_pixels(env, info["object_points"]))
    assert np.linalg.norm(later.designated - task.designated, axis=1).min() > 1.0  # it rose in the images
    for close, held in ((rest[:, 3], True), (np.zeros(6), False)):
        ResetToState(env).reset(options={"state": later.state})
        for a, c in zip(rest, close, strict=True):
            env.step(np.r_[a[:3], c])
        assert bool(env.object_lifted()[task.objects[0]]) == held
