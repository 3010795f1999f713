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


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_check_env_every_variant(variant):
    env = gym.make(ENV_IDS[variant], height=32, width=32).unwrapped
    check_env(env, skip_render_check=False)
    env.close()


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
    with pytest.raises(ConfigError, match="too small"):
        make_env("top-down", height=2, width=2)
    with pytest.raises(ConfigError, match="unknown placement 'touching'"):
        make_env("angled", placement="touching")
    env = make_env("top-down", **SMALL)
    env.reset(seed=0)
    with pytest.raises(ConfigError, match="finite"):
        env.step(np.array([np.nan, 0.0]))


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
