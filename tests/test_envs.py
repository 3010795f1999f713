import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from vismpc.envs import ENV_IDS, VARIANTS, make_env
from vismpc.envs.cameras import project, unproject
from vismpc.envs.tabletop import SEG_FIRST_OBJECT
from vismpc.envs.tasks import pose_error, rotation_angle_deg, sample_task
from vismpc.errors import ConfigError

SMALL = {"height": 32, "width": 32}


@pytest.mark.slow
@pytest.mark.parametrize("variant", list(VARIANTS))
def test_check_env_every_variant(variant):
    env = gym.make(ENV_IDS[variant], height=32, width=32).unwrapped
    check_env(env, skip_render_check=False)
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["top-down", "multi-object"])
def test_deterministic_under_seed(variant):
    def run():
        env = make_env(variant, **SMALL)
        obs, info = env.reset(seed=7)
        out = [obs["rgb"][env.camera_names[0]].copy()]
        for k in range(15):
            obs, *_, info = env.step(np.array([0.2 * np.sin(k), 0.2 * np.cos(k)]))
            out.append(obs["rgb"][env.camera_names[0]].copy())
        env.close()
        return np.stack(out), info["object_pose"]

    (a, pa), (b, pb) = run(), run()
    assert np.array_equal(a, b) and np.array_equal(pa, pb)
    env = make_env(variant, **SMALL)
    assert not np.array_equal(env.reset(seed=7)[1]["object_pose"], env.reset(seed=8)[1]["object_pose"])


@pytest.mark.parametrize("variant", ["top-down", "l-shape"])
def test_set_state_round_trip(variant):
    env = make_env(variant, **SMALL)
    env.reset(seed=1)
    for _ in range(5):
        env.step(np.array([0.25, 0.1]))
    state = env.get_state()
    actions = [np.array([-0.2, 0.25]), np.array([0.1, -0.25]), np.array([0.25, 0.25])]

    def rollout():
        obs = [env.step(a) for a in actions]
        return np.stack([o[0]["rgb"][env.camera_names[0]] for o in obs]), obs[-1][4]["object_pose"]

    first, pose1 = rollout()
    env.reset(seed=99)  # a different scene (other L-shape) in between: set_state must rebuild it
    env.set_state(state)
    second, pose2 = rollout()
    assert np.array_equal(first, second) and np.array_equal(pose1, pose2)


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_object_points_project_onto_object_pixels(variant):
    env = make_env(variant, height=64, width=64)
    hits, total = 0, 0
    for seed in range(3):
        _, info = env.reset(seed=seed)
        for cam in env.camera_params():
            seg = env.render_camera(cam["name"], "segmentation")
            depth = env.render_camera(cam["name"], "depth")
            K, T = np.array(cam["K"]), np.array(cam["world_from_camera"])
            for k, pts in enumerate(info["object_points"]):
                rc = project(pts, K, T)
                for row, col, d in rc:
                    r, c = int(round(row)), int(round(col))
                    assert 0 <= r < 64 and 0 <= c < 64
                    total += 1
                    if seg[r, c] == SEG_FIRST_OBJECT + k:
                        hits += 1
                        # depth image agrees with the projected depth, and unprojection inverts it
                        assert abs(depth[r, c] - d) < 0.02
                        back = unproject(np.float64(row), np.float64(col), np.float64(d), K, T)
                        assert np.allclose(back, rc_to_world(pts, rc, row, col), atol=1e-6)
    # every point is on a top face, in view; a few can hide behind another object in cluttered scenes
    assert hits / total >= (0.95 if variant != "multi-object" else 0.85), (hits, total)


def rc_to_world(pts, rc, row, col):
    return pts[np.argmin(np.abs(rc[:, 0] - row) + np.abs(rc[:, 1] - col))]


def test_pusher_respects_workspace_and_speed_limits():
    env = make_env("top-down", **SMALL)
    env.reset(seed=0)
    for _ in range(40):
        obs, *_ = env.step(np.array([5.0, -5.0]))
    ws = env.config.workspace
    assert np.all(np.abs(obs["robot"][:2]) <= ws + 1e-3)
    assert obs["robot"][0] > ws - 0.01 and obs["robot"][1] < -ws + 0.01
    env.reset(seed=0)
    start = env.pusher_state()[:2].copy()
    env.step(np.array([5.0, 0.0]))
    moved = env.pusher_state()[0] - start[0]
    assert moved <= env.config.max_speed * env.config.dt * 1.05 + 1e-6


def test_pushing_moves_the_box():
    env = make_env("top-down", **SMALL)
    env.reset(seed=0)
    pose0 = env.object_poses()[0].copy()
    env.data.qpos[:2] = pose0[:2] + np.array([-0.15, 0.0])  # pusher left of the box
    for _ in range(10):
        env.step(np.array([0.25, 0.0]))
    pose1 = env.object_poses()[0]
    assert pose1[0] - pose0[0] > 0.05  # pushed in +x by several centimetres
    assert abs(pose1[2] - pose0[2]) < 0.005  # still on the table


def test_bad_env_inputs():
    with pytest.raises(ConfigError, match="unknown env 'nope'"):
        make_env("nope")
    with pytest.raises(ConfigError, match="unknown env option"):
        make_env("top-down", colour="red")
    with pytest.raises(ConfigError, match="height must be 8..1024, got 2; width must be 8..1024"):
        make_env("top-down", height=2, width=2)
    with pytest.raises(ConfigError, match="unknown placement 'touching'"):
        make_env("angled", placement="touching")
    env = make_env("top-down", **SMALL)
    env.reset(seed=0)
    with pytest.raises(ConfigError, match="finite"):
        env.step(np.array([np.nan, 0.0]))


@pytest.mark.slow
def test_contact_placement_starts_objects_closer_without_touching():
    """'contact' placement tests the shapes, not their footprint circles: L-shapes start closer
    (median centre distance over 20 resets) and never in contact with each other (seed 13 needed a
    new yaw per attempt). 'circle' falls back to an overlapping spot after 200 failed attempts (4 of 100
    seeds with two L-shapes); it stays as it is so that existing datasets regenerate exactly."""
    seps = {}
    for placement in ("circle", "contact"):
        env = make_env("angled", objects="l-shape", n_objects=2, depth=False, placement=placement, **SMALL)
        seps[placement] = []
        for seed in range(20):
            env.reset(seed=seed)
            xy = env.object_poses()[:, :2]
            seps[placement].append(np.linalg.norm(xy[0] - xy[1]))
            if placement == "contact":
                labels = env._geom_label[env.data.contact.geom[:env.data.ncon]] - SEG_FIRST_OBJECT
                assert not ((labels >= 0).all(1) & (labels[:, 0] != labels[:, 1])).any(), f"seed {seed}"
        env.close()
    assert np.median(seps["contact"]) < np.median(seps["circle"]) - 0.03
    close = {k: np.mean(np.array(v) < 0.15) for k, v in seps.items()}  # fraction starting < 15 cm apart
    assert close["contact"] >= 0.25 and close["circle"] <= 0.1, close


def test_pose_error_hand_values():
    yaw = np.deg2rad(30)
    a = np.array([0.0, 0.0, 0.02, 1.0, 0.0, 0.0, 0.0])
    b = np.array([0.03, 0.04, 0.02, np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
    pos, ang = pose_error(a, b)
    assert pos == pytest.approx(5.0) and ang == pytest.approx(30.0)
    assert rotation_angle_deg(b[3:], -b[3:]) == pytest.approx(0.0, abs=1e-4)  # q and -q: same rotation


@pytest.mark.slow
def test_task_sampling_rejects_close_pairs_and_is_deterministic():
    env = make_env("top-down", **SMALL)
    tasks = []
    for s in range(4):
        t = sample_task(env, seed=s, min_pos_cm=4.0, min_angle_deg=10.0)
        tasks.append(t)
        pos, ang = t.displacement()
        assert pos >= 4.0 and ang >= 10.0
        assert np.array_equal(env.object_poses(), t.init_pose)  # env left at the initial state
        env.set_state(t.goal_state)
        assert np.allclose(env.object_poses(), t.goal_pose)
    again = sample_task(env, seed=0, min_pos_cm=4.0, min_angle_deg=10.0)
    assert np.array_equal(again.goal_pose, tasks[0].goal_pose)
    with pytest.raises(ConfigError, match="no init/goal pair"):
        sample_task(env, seed=0, min_pos_cm=500.0, max_tries=2)


@pytest.mark.slow
def test_contact_start_puts_the_pusher_behind_the_object_and_pushes_it_further():
    env = make_env("top-down", **SMALL)
    gaps, moved = {"contact": [], "reset": []}, {"contact": [], "reset": []}
    for start in gaps:
        for s in range(6):
            t = sample_task(env, seed=s, start=start, min_pos_cm=0.0, min_angle_deg=0.0)
            env.set_state(t.init_state)
            gap = np.linalg.norm(env.data.qpos[:2] - t.init_pose[0, :2]) - env.footprint_radius(env.objects[0])
            gaps[start].append(gap)
            moved[start].append(t.displacement()[0])
    assert max(gaps["contact"]) < 0.04  # within the collector's standoff (2 cm) plus its 1 cm waypoint tolerance
    assert np.mean(gaps["reset"]) > 0.05
    assert np.mean(moved["contact"]) > 1.5 * np.mean(moved["reset"])
    with pytest.raises(ConfigError, match="unknown task start"):
        sample_task(env, seed=0, start="nowhere")


# ---- Gymnasium conventions: TimeLimit, render modes, goals ------------------------------------

FAST = {"height": 16, "width": 16, "depth": False}


def _steps_until_truncated(env, limit=1000):
    env.reset(seed=0)
    for n in range(1, limit + 1):
        *_, terminated, truncated, _ = env.step(np.zeros(2, dtype=np.float32))
        assert not terminated
        if truncated:
            return n
    return None


@pytest.mark.slow
def test_gym_make_truncates_at_the_registered_or_requested_episode_length():
    env = gym.make(ENV_IDS["top-down"], **FAST)
    assert env.spec.max_episode_steps == VARIANTS["top-down"].max_episode_steps == 40
    assert _steps_until_truncated(env) == 40
    env.close()
    env = gym.make(ENV_IDS["l-shape"], max_episode_steps=100, **FAST)
    assert _steps_until_truncated(env) == 100  # the env itself no longer stops at 40
    env.close()
    assert _steps_until_truncated(make_env("top-down", **FAST), limit=60) is None  # bare env: never truncates


def test_render_honours_render_mode():
    env = make_env("angled", render_mode="rgb_array", **SMALL)
    obs, _ = env.reset(seed=3)
    frame = env.render()
    assert frame.shape == (32, 32, 3) and frame.dtype == np.uint8
    assert np.array_equal(frame, obs["rgb"][env.camera_names[0]])  # the first camera
    env = make_env("angled", render_mode="depth_array", **SMALL)
    obs, _ = env.reset(seed=3)
    depth = env.render()
    assert depth.shape == (32, 32) and depth.dtype == np.float32
    assert np.array_equal(depth, obs["depth"][env.camera_names[0]])
    env = make_env("angled", **SMALL)
    env.reset(seed=3)
    assert env.render() is None
    assert env.metadata["render_modes"] == ["rgb_array", "depth_array"] and env.metadata["render_fps"] == 10
    assert make_env("top-down", dt=0.05, **FAST).metadata["render_fps"] == 20
    with pytest.raises(ConfigError, match="unknown render_mode 'human'") as err:
        make_env("top-down", render_mode="human", **FAST)
    assert "\n" not in str(err.value)
    env = gym.make(ENV_IDS["top-down"], render_mode="rgb_array", **FAST)
    env.reset(seed=0)
    assert env.render().shape == (16, 16, 3)


def _yawed(pose, deg, dx=0.0):
    """pose [7] moved by dx metres in x and turned by `deg` degrees about z."""
    yaw = np.deg2rad(deg)
    q = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
    w1, x1, y1, z1 = q
    w2, x2, y2, z2 = pose[3:]
    quat = [w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2]
    return np.array([pose[0] + dx, pose[1], pose[2], *quat])


def test_goal_gives_success_pose_error_and_reward_in_every_info():
    from gymnasium.utils.passive_env_checker import env_step_passive_checker

    from vismpc.envs.tasks import SUCCESS_ANGLE_DEG, SUCCESS_POS_CM, pose_distance

    assert (SUCCESS_POS_CM, SUCCESS_ANGLE_DEG) == (3.0, 30.0)
    env = make_env("top-down", **FAST)
    _, info = env.reset(seed=0)
    assert "success" not in info and "pose_error" not in info and env.goal is None  # no goal, nothing faked
    _, reward, _, _, info = env.step(np.zeros(2))
    assert reward == 0.0 and "success" not in info
    pose = env.object_poses()[0].copy()
    cases = [((0.02, 0.0), True), ((0.04, 0.0), False), ((0.0, 20.0), True), ((0.0, 35.0), False)]
    for (dx, deg), success in cases:
        env.set_goal(_yawed(pose, deg, dx))
        _, reward, terminated, _, info = env.step(np.zeros(2))  # the pusher is far away: the box stays put
        pos_cm, angle_deg = info["pose_error"]
        assert pos_cm == pytest.approx(100 * dx, abs=0.05) and angle_deg == pytest.approx(deg, abs=0.1)
        assert info["success"] is success and not terminated
        assert reward == pytest.approx(-(pos_cm / 3.0 + angle_deg / 30.0)) == -pose_distance(pos_cm, angle_deg)
        assert np.array_equal(info["goal_pose"], env.goal) and info["goal_object"] == 0
    env_step_passive_checker(env, env.action_space.sample())  # Gymnasium's checks of step's returns, with a goal
    env.set_goal(None)
    assert "success" not in env.step(np.zeros(2))[4]
    env.set_goal(_yawed(pose, 0.0))
    assert "success" not in env.reset(seed=1)[1]  # a reset clears the goal


def test_goal_from_a_push_task_via_reset_options_or_set_goal():
    env = make_env("top-down", **FAST)
    task = sample_task(env, seed=0)
    _, info = env.reset(seed=5, options={"task": task})  # starts at the task's initial state with its goal
    assert np.array_equal(info["object_pose"], task.init_pose)
    assert info["pose_error"] == pytest.approx(task.displacement()) and not info["success"]
    env.set_state(task.goal_state)
    for goal in (task, task.goal_state, task.goal_pose, task.goal_pose[0]):
        env.set_goal(goal)
        assert np.allclose(env.goal, task.goal_pose[0])
    _, info = env.reset(seed=5, options={"goal_pose": task.goal_pose[0]})
    assert info["pose_error"] == pose_error(info["object_pose"][0], task.goal_pose[0])  # a fresh scene, same goal
    # the multi-object scene: the goal is for one chosen object
    env = make_env("multi-object", **FAST)
    _, info = env.reset(seed=2)
    _, info = env.reset(seed=2, options={"goal": info["object_pose"], "goal_object": 2})
    assert info["goal_object"] == 2 and info["success"] and info["pose_error"][0] < 1e-6


def test_bad_goals_and_reset_options():
    env = make_env("top-down", **FAST)
    env.reset(seed=0)
    with pytest.raises(ConfigError, match="a goal pose is"):
        env.set_goal(np.zeros(3))
    with pytest.raises(ConfigError, match="a goal pose is"):
        env.set_goal(np.zeros(7))  # no rotation
    with pytest.raises(ConfigError, match="goal object 1 is out of range"):
        env.set_goal(env.object_poses()[0], obj=1)
    with pytest.raises(ConfigError, match="the goal state has 5 object"):
        env.set_goal(make_env("multi-object", **FAST).get_state())
    with pytest.raises(ConfigError, match=r"unknown reset option\(s\) \['goal_pos'\]"):
        env.reset(options={"goal_pos": np.zeros(7)})
    with pytest.raises(ConfigError, match="either 'goal' or 'goal_pose'"):
        env.reset(options={"goal": env.object_poses()[0], "goal_pose": env.object_poses()[0]})


def test_check_env_with_a_render_mode():
    env = gym.make(ENV_IDS["top-down"], render_mode="rgb_array", **FAST).unwrapped
    check_env(env, skip_render_check=False)
    env.close()
