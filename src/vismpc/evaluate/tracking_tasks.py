"""Trajectory tracking of one demonstration (Keypoints into the Future §3.4 eq. 19, §4.4, Fig. 4/6/7,
Appendix): MPC with the tracking cost Σ_t ||z_t - z_t*||² over a receding window of a recorded
reference, from initial object poses perturbed in x, y and yaw.

The four references re-create Fig. 6's kinds in the top-down scene (sugar box at the origin,
yaw 0, long axis along x) as scripted pusher paths whose result the simulator records — the
"demonstration" is whatever the box did:

    straight        push the short face through the centre: ~16 cm along +x, little rotation
    offset          push the short face 3 cm off-centre: translation with a turn
    side            push the long face near one end (+y): mostly rotation
    arc             push through the centre while the push direction turns 60°: a curved path

Success (Appendix): the final object pose within 3 cm and 30° of the demonstration's final pose;
Fig. 7's colour is `cost = Δpos/3 + Δangle/30` (cm, degrees).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from vismpc.actions import ActionSpec
from vismpc.control import run_episode
from vismpc.costs import TrackingCost, reference_window
from vismpc.envs.tasks import is_success, pose_distance, pose_error
from vismpc.errors import ConfigError
from vismpc.mpc import KEYPOINT, PlanSettings, make_controller

SPEED = 0.1  # m/s of the scripted pusher (the env's limit is 0.25)


def _path(direction_deg_start: float, direction_deg_end: float, steps: int) -> np.ndarray:
    angles = np.radians(np.linspace(direction_deg_start, direction_deg_end, steps))
    return SPEED * np.stack([np.cos(angles), np.sin(angles)], 1)


# name: (pusher start x-y in the world (box at the origin, yaw 0), pusher velocities [T,2])
REFERENCES: dict[str, tuple[tuple[float, float], np.ndarray]] = {
    "straight": ((-0.115, 0.0), _path(0, 0, 24)),
    "offset": ((-0.115, 0.03), _path(0, 0, 24)),
    "side": ((0.05, -0.07), _path(90, 90, 20)),
    "arc": ((-0.115, 0.0), _path(0, 60, 28)),
}


@dataclass
class Demonstration:
    """A recorded reference: its observations `[T+1]` (through the evaluation's env wrapper), the
    object poses `[T+1,7]`, the scripted actions `[T,2]` and the pusher's start."""

    name: str
    observations: list
    object_poses: np.ndarray
    actions: np.ndarray
    pusher: np.ndarray

    @property
    def final_pose(self) -> np.ndarray:
        return self.object_poses[-1]


def start_state(env, pose_xy_yaw, pusher):
    """The top-down scene's box at x-y-yaw `pose_xy_yaw [3]` and the pusher at `pusher [2]`, settled
    (on the bare env `env.unwrapped`); returns its EnvState."""
    base = env.unwrapped
    if not base.arrange(base.objects, np.asarray(pose_xy_yaw, float)[None], np.random.default_rng(0),
                        np.asarray(pusher, float)):
        raise ConfigError(f"the box at {pose_xy_yaw} touches another object")
    return base.get_state()


def record_demonstration(env, name: str) -> Demonstration:
    """Runs reference `name`'s scripted pusher path in `env` (a `wrap_env` env of the top-down scene)."""
    if name not in REFERENCES:
        raise ConfigError(f"unknown reference {name!r}: {', '.join(REFERENCES)}")
    pusher, actions = REFERENCES[name]
    obs, _ = env.reset(options={"state": start_state(env, (0.0, 0.0, 0.0), pusher)})
    observations, poses = [obs], [env.unwrapped.object_poses()[0]]
    for a in actions:
        obs, *_ = env.step(a.astype(np.float32))
        observations.append(obs)
        poses.append(env.unwrapped.object_poses()[0])
    return Demonstration(name, observations, np.stack(poses), actions, np.asarray(pusher))


def perturbations(n: int, seed: int, max_xy_cm: float = 4.0, max_yaw_deg: float = 30.0) -> np.ndarray:
    """`[n,3]` initial-pose offsets (x m, y m, yaw rad), uniform in ±max (row 0: no offset)."""
    rng = np.random.default_rng([seed, 14])
    offsets = rng.uniform(-1, 1, (n, 3)) * np.array([max_xy_cm / 100, max_xy_cm / 100, np.radians(max_yaw_deg)])
    offsets[0] = 0.0
    return offsets


@dataclass
class TrackResult:
    reference: str
    offset: list[float]        # x cm, y cm, yaw deg
    final_cm: float
    final_deg: float
    success: bool
    cost: float                # Fig. 7: final_cm / 3 + final_deg / 30
    plan_time_s: float


def track(env, model, demo: Demonstration, offset, settings: PlanSettings | None = None, seed: int = 0,
          extra_steps: int = 10) -> TrackResult:
    """MPC with eq. 19 towards `demo`'s latent trajectory (encoded by `model`) from the demo's start
    with the box offset by `offset [3]`, for the demo's length plus `extra_steps`, with the planner
    of `settings` (default `vismpc.mpc.KEYPOINT`: the paper's MPPI) seeded `seed`; scored against
    the demo's final pose."""
    from dataclasses import replace

    reference = torch.stack([model.encode(o) for o in demo.observations])  # [T+1,dz]
    state = start_state(env, np.asarray(offset, float), demo.pusher)
    controller = make_controller(model, replace(settings or KEYPOINT, seed=seed),
                                 ActionSpec.from_space(env.action_space), TrackingCost())
    horizon = controller.planner.horizon
    episode = run_episode(env, controller, None, len(demo.actions) + extra_steps, options={"state": state},
                          goal_fn=lambda t: reference_window(reference, t, horizon))
    pos_cm, angle = pose_error(episode.final_info["object_pose"][0], demo.final_pose)
    o = np.asarray(offset, float)
    return TrackResult(demo.name, [100 * o[0], 100 * o[1], float(np.degrees(o[2]))], pos_cm, angle,
                       is_success(pos_cm, angle), pose_distance(pos_cm, angle), float(np.mean(episode.plan_times_s)))
