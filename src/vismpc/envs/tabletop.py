"""The MuJoCo tabletop pushing scene and its Gymnasium environment.

A cylindrical pusher, commanded by an x-y velocity at 10 Hz (dt = 0.1 s), pushes objects on a
table and is watched by a list of cameras (RGB and depth). The `grasp` variant replaces the pusher
by a two-finger gripper (x-y-z velocity plus a discrete open/close command, Visual Foresight §7)
and small light objects it can lift, seen by a front and a side camera. Ground truth (object poses, fixed object
points, segmentation) is exposed for evaluation and label generation only, never as an observation.

Gymnasium conventions: the env never truncates by itself; `gym.make` wraps it in a TimeLimit of
`config.max_episode_steps` (or the `max_episode_steps` given to `gym.make`). An episode may have a
goal pose for one object (`set_goal`, or `reset(options=...)`); with one, every info reports the
keypoint paper's success criterion (`vismpc.envs.tasks.is_success`) and the reward is the negative
`vismpc.envs.tasks.pose_distance`. Reaching the goal does not terminate the episode: both papers
judge the pose after a fixed number of steps.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import gymnasium as gym
import mujoco
import numpy as np

from vismpc.config import check_finite, from_dict, override, to_dict
from vismpc.envs.cameras import CameraSpec, camera_params
from vismpc.envs.objects import ObjectSpec, mug, random_distractor, random_graspable, random_l_shape, sugar_box
from vismpc.envs.tasks import is_success, pose_distance, pose_error
from vismpc.errors import ConfigError

PUSHER_RADIUS = 0.015
PUSHER_HALF_HEIGHT = 0.03
SEG_BACKGROUND, SEG_PUSHER, SEG_FIRST_OBJECT = 0, 1, 2  # segmentation labels: object k is k + 2
RENDER_MODES = ("rgb_array", "depth_array")  # the first camera's RGB [h,w,3] uint8 / depth [h,w] float32 m
RESET_OPTIONS = ("task", "goal", "goal_pose", "goal_object")
ROBOTS = ("pusher", "gripper")
FINGER_OPEN_HALF_GAP = 0.04   # m: each finger's inner face this far from the gripper's axis when open
FINGER_TRAVEL = 0.036         # m: how far each finger slides in when closed on nothing
FINGER_LENGTH = 0.05          # m: the gripper's z coordinate is its fingertips' height above the table
LIFTED_HEIGHT = 0.01          # m: an object this far above its resting height is off the table


def top_down_cameras() -> tuple[CameraSpec, ...]:
    """Two cameras straight above the table, rotated 90 degrees from each other about z."""
    return (CameraSpec("top", (0.0, 0.0, 0.72), up=(0.0, 1.0, 0.0)),
            CameraSpec("top_rot90", (0.0, 0.0, 0.72), up=(-1.0, 0.0, 0.0)))


def grasp_cameras() -> tuple[CameraSpec, ...]:
    """A front camera low over the table (30 degrees) and a side camera at 90 degrees to it, so
    that a point's height and depth are seen apart (3-D tasks, §7)."""
    look = (0.0, 0.0, 0.04)
    return (CameraSpec("front", (0.0, -0.4, 0.27), look), CameraSpec("side", (0.4, 0.0, 0.27), look))


def angled_cameras() -> tuple[CameraSpec, ...]:
    """Two cameras on adjacent sides of the table, looking down at 45 degrees."""
    d = 0.48
    return (CameraSpec("angled_south", (0.0, -d, d)), CameraSpec("angled_east", (d, 0.0, d)))


@dataclass(frozen=True)
class EnvConfig:
    """Everything that defines a scene variant. Defaults: the keypoint paper's top-down setup."""

    variant: str = "top-down"
    height: int = 64
    width: int = 64
    cameras: tuple[CameraSpec, ...] = field(default_factory=top_down_cameras)
    depth: bool = True
    objects: str = "box"            # box | box-on-side | l-shape | multi | graspable | mug
    mug_models: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 6)  # objects "mug": the models drawn from (7-9: held out)
    n_objects: int = 1              # for l-shape / multi: number of L-shaped objects
    n_distractors: int = 0
    max_speed: float = 0.25         # m/s, per axis
    workspace: float = 0.25         # pusher moves in [-workspace, workspace]^2 metres
    object_range: float = 0.10      # initial object centres in [-object_range, object_range]^2
    placement: str = "circle"       # circle: footprint circles 1 cm apart | contact: shapes 1 cm apart
    dt: float = 0.1                 # control period (10 Hz)
    physics_timestep: float = 0.005
    max_episode_steps: int = 40     # the registered TimeLimit (gym.make); the env itself never truncates
    robot: str = "pusher"           # pusher (x-y velocity) | gripper (x-y-z velocity + open/close)
    max_height: float = 0.2         # gripper: highest fingertip height above the table, metres

    def __post_init__(self) -> None:
        """Ranges checked before a scene is built: one clear line for a value that cannot work."""
        checks = [("height", 8 <= self.height <= 1024, "8..1024"), ("width", 8 <= self.width <= 1024, "8..1024"),
                  ("n_objects", 1 <= self.n_objects <= 8, "1..8"), ("n_distractors", 0 <= self.n_distractors <= 8, "0..8"),
                  ("max_speed", 0 < self.max_speed <= 10, "in (0, 10] m/s"),
                  ("workspace", 0.05 <= self.workspace <= 1.0, "0.05..1 m"),
                  ("object_range", 0 < self.object_range < self.workspace, "in (0, workspace) m"),
                  ("dt", 0 < self.dt <= 1, "in (0, 1] s"),
                  ("physics_timestep", 0 < self.physics_timestep <= self.dt, "in (0, dt] s"),
                  ("max_episode_steps", self.max_episode_steps >= 1, ">= 1"),
                  ("max_height", 0.02 <= self.max_height <= 1, "0.02..1 m"),
                  ("mug_models", bool(self.mug_models) and all(0 <= m < 10 for m in self.mug_models),
                   "a non-empty tuple of models 0..9")]
        check_finite(self, f"env {self.variant!r}")  # every float leaf, cameras included (CameraSpec checks the rest)
        bad = [f"{name} must be {rule}, got {getattr(self, name)!r}" for name, ok, rule in checks if not ok]
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            bad.append(f"cameras must have distinct names, got {', '.join(names)}")
        if bad:
            raise ConfigError(f"env {self.variant!r}: " + "; ".join(bad))

    def to_dict(self) -> dict:
        return to_dict(self)

    @staticmethod
    def from_dict(d: dict) -> EnvConfig:
        """Strict: an unknown or mistyped option is a one-line ConfigError (vismpc.config)."""
        return from_dict(EnvConfig, d, "env config")


VARIANTS: dict[str, EnvConfig] = {
    "top-down": EnvConfig(),
    "angled": EnvConfig(variant="angled", cameras=angled_cameras()),
    "occlusions": EnvConfig(variant="occlusions", cameras=angled_cameras(), objects="box-on-side"),
    "multi-object": EnvConfig(variant="multi-object", objects="multi", n_objects=2, n_distractors=2),
    "l-shape": EnvConfig(variant="l-shape", objects="l-shape", n_objects=1),
    "mugs": EnvConfig(variant="mugs", objects="mug", n_objects=1),  # the category task: top-down, models 0-6
    "grasp": EnvConfig(variant="grasp", cameras=grasp_cameras(), depth=False, objects="graspable", n_objects=2,
                       robot="gripper", object_range=0.07, workspace=0.15, max_speed=0.2, max_height=0.15),
}


def variant_config(name: str, **overrides) -> EnvConfig:
    """The named variant's config with field overrides (e.g. height=32); clear error if unknown."""
    if name not in VARIANTS:
        raise ConfigError(f"unknown env {name!r}: choose one of {', '.join(VARIANTS)}")
    bad = set(overrides) - set(EnvConfig.__dataclass_fields__)
    if bad:
        raise ConfigError(f"unknown env option(s) {sorted(bad)} for {name!r}")
    return override(VARIANTS[name], overrides, f"env {name!r}")


def sample_objects(config: EnvConfig, rng: np.random.Generator) -> tuple[ObjectSpec, ...]:
    """The objects of one episode: fixed for the box variants, random shapes and colours otherwise."""
    if config.objects in ("box", "box-on-side"):
        objs = [sugar_box("obj0", on_side=config.objects == "box-on-side")]
    elif config.objects == "l-shape":
        objs = [random_l_shape(rng, f"obj{i}") for i in range(config.n_objects)]
    elif config.objects == "multi":
        objs = [sugar_box("obj0")] + [random_l_shape(rng, f"obj{i + 1}") for i in range(config.n_objects)]
    elif config.objects == "mug":
        objs = [mug(int(rng.choice(config.mug_models)), rng, f"obj{i}") for i in range(config.n_objects)]
    elif config.objects == "graspable":
        objs = [random_graspable(rng, f"obj{i}") for i in range(config.n_objects)]
    else:
        raise ConfigError(f"unknown objects kind {config.objects!r}: box, box-on-side, l-shape, multi, graspable "
                          f"or mug")
    objs += [random_distractor(rng, f"obj{len(objs) + i}") for i in range(config.n_distractors)]
    return tuple(objs)


def scene_xml(config: EnvConfig, objects: tuple[ObjectSpec, ...]) -> str:
    """MJCF of the whole scene. Rendering is tuned for speed: no shadows, no multisampling."""
    cams = "".join(f'<camera name="{c.name}" pos="{c.pos[0]} {c.pos[1]} {c.pos[2]}" xyaxes="{c.mjcf_xyaxes()}" '
                   f'fovy="{c.fovy_deg}"/>' for c in config.cameras)
    bodies = "".join(o.mjcf((0.0, 0.0, o.height + 0.3 * i), (1.0, 0.0, 0.0, 0.0)) for i, o in enumerate(objects))
    robot, actuators = (_gripper_mjcf if config.robot == "gripper" else _pusher_mjcf)(config)
    size = max(config.height, config.width, 64)
    return f"""<mujoco model="vismpc_tabletop">
  <option timestep="{config.physics_timestep}" integrator="implicitfast"/>
  <visual><quality shadowsize="0" offsamples="0"/><global offwidth="{size}" offheight="{size}"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0 0 0"/></visual>
  <worldbody>
    <light pos="0.3 -0.3 1.5" dir="-0.2 0.2 -1" directional="true" castshadow="false" diffuse="0.4 0.4 0.4"/>
    <geom name="table" type="plane" size="3 3 0.01" rgba="0.45 0.42 0.4 1" contype="1" conaffinity="1"
          friction="0.5 0.005 0.0001"/>
    {robot}
    {bodies}
    {cams}
  </worldbody>
  <actuator>{actuators}</actuator>
</mujoco>"""


def _velocity_actuators(config: EnvConfig, joints: str) -> str:
    s = config.max_speed
    return "".join(f'<velocity name="v{a}" joint="{config.robot}_{a}" kv="400" ctrlrange="{-s} {s}" ctrllimited="true"/>'
                   for a in joints)


def _pusher_mjcf(config: EnvConfig) -> tuple[str, str]:
    """The pusher body (slides in x and y, never touches the table) and its velocity actuators."""
    ws = config.workspace
    body = f"""<body name="pusher" pos="0 0 {PUSHER_HALF_HEIGHT + 0.004}">
      <joint name="pusher_x" type="slide" axis="1 0 0" range="{-ws} {ws}" limited="true" damping="0.1"/>
      <joint name="pusher_y" type="slide" axis="0 1 0" range="{-ws} {ws}" limited="true" damping="0.1"/>
      <geom name="pusher" type="cylinder" size="{PUSHER_RADIUS} {PUSHER_HALF_HEIGHT}" mass="2"
            rgba="0.15 0.75 0.2 1" contype="2" conaffinity="2" friction="0.2 0.005 0.0001"/>
    </body>"""
    return body, _velocity_actuators(config, "xy")


def _gripper_mjcf(config: EnvConfig) -> tuple[str, str]:
    """A two-finger gripper: a palm on x, y, z slides (gravity compensated; z = the fingertips'
    height above the table) and two fingers on x slides driven by position actuators, plus its
    actuators (x, y, z velocity; both fingers to open or closed)."""
    ws, o, t = config.workspace, FINGER_OPEN_HALF_GAP, 0.006  # finger half thickness
    fl = FINGER_LENGTH / 2
    finger = ('<body name="finger_{side}" pos="{x} 0 0" gravcomp="1"><joint name="gripper_finger_{side}" type="slide" '
              'axis="{axis} 0 0" range="0 {FINGER_TRAVEL}" limited="true" damping="2"/><geom name="finger_{side}" '
              'type="box" size="{t} 0.014 {fl}" pos="0 0 {fl}" mass="0.05" rgba="0.3 0.3 0.34 1" contype="2" '
              'conaffinity="2" condim="4" friction="1.5 0.02 0.0001"/></body>')
    fingers = "".join(finger.format(side=side, x=sign * (o + t), axis=-sign, FINGER_TRAVEL=FINGER_TRAVEL, t=t, fl=fl)
                      for side, sign in (("left", -1), ("right", 1)))
    body = f"""<body name="gripper" pos="0 0 0" gravcomp="1">
      <joint name="gripper_x" type="slide" axis="1 0 0" range="{-ws} {ws}" limited="true" damping="0.1"/>
      <joint name="gripper_y" type="slide" axis="0 1 0" range="{-ws} {ws}" limited="true" damping="0.1"/>
      <joint name="gripper_z" type="slide" axis="0 0 1" range="0.002 {config.max_height}" limited="true" damping="0.1"/>
      <geom name="palm" type="box" size="{o + 2 * t} 0.016 0.01" pos="0 0 {FINGER_LENGTH + 0.01}" mass="1"
            rgba="0.22 0.22 0.26 1" contype="2" conaffinity="2"/>
      {fingers}
    </body>"""
    fingers_act = "".join(f'<position name="finger_{side}" joint="gripper_finger_{side}" kp="300" '
                          f'ctrlrange="0 {FINGER_TRAVEL}" ctrllimited="true"/>' for side in ("left", "right"))
    return body, _velocity_actuators(config, "xyz") + fingers_act


@dataclass
class EnvState:
    """An exact snapshot: the episode's objects, MuJoCo's integration state and the step count."""

    objects: tuple[ObjectSpec, ...]
    physics: np.ndarray
    step: int


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix [3,3] of a unit quaternion (w, x, y, z) [4]."""
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(q, dtype=np.float64))
    return mat.reshape(3, 3)


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


class TabletopPushEnv(gym.Env):
    """Pushing on a table, observed by cameras.

    Action: pusher x-y velocity [2] in m/s, within [-max_speed, max_speed]; with the gripper
    (config.robot 'gripper') a Tuple space (x-y-z velocity Box [3], open 0 / close 1 Discrete(2)),
    also accepted flat as [4] (the close command >= 0.5 closes; `vismpc.actions.ActionSpec.from_space`).
    Observation: {"rgb": {camera: [h,w,3] uint8}, "depth": {camera: [h,w] float32 metres along the
    optical axis} (if config.depth), "robot": float32 pusher (x, y, vx, vy) [4], or gripper (x, y, z,
    vx, vy, vz, finger gap in m, close command) [8]}.
    Info: "object_pose" [O,7] (x, y, z, qw, qx, qy, qz), "object_points" [O,4,3] world points,
    "pusher" [2] (the robot's x, y); with the gripper also "gripper" [3] (x, y, z) and
    "object_lifted" [O] bool (off the table and held between both fingers); ground truth for
    evaluation and baselines only. With a goal (`set_goal`) also
    "goal_pose" [7], "goal_object" (its object index), "pose_error" (cm, degrees) and "success" (bool).
    Reward: -pose_distance(*pose_error) with a goal, else 0. Never terminates or truncates by itself.
    render(): per render_mode, the first camera's RGB [h,w,3] uint8 ("rgb_array"), its depth [h,w]
    float32 metres ("depth_array") or None (render_mode None); other views: `render_camera`.
    """

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 10}  # 10 Hz control (dt = 0.1 s)

    def __init__(self, config: EnvConfig | str = "top-down", render_mode: str | None = None, **overrides):
        self.config = variant_config(config, **overrides) if isinstance(config, str) else override(config, overrides)
        if not self.config.cameras:
            raise ConfigError("an env needs at least one camera")
        if self.config.placement not in ("circle", "contact"):
            raise ConfigError(f"unknown placement {self.config.placement!r}: circle or contact")
        if self.config.robot not in ROBOTS:
            raise ConfigError(f"unknown robot {self.config.robot!r}: {' or '.join(ROBOTS)}")
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ConfigError(f"unknown render_mode {render_mode!r}: None, {' or '.join(map(repr, RENDER_MODES))}")
        self.render_mode = render_mode
        fps = 1.0 / self.config.dt
        self.metadata = {**type(self).metadata, "render_fps": round(fps) if abs(fps - round(fps)) < 1e-9 else fps}
        self.camera_names = [c.name for c in self.config.cameras]
        h, w = self.config.height, self.config.width
        s = self.config.max_speed
        self.gripper = self.config.robot == "gripper"
        if self.gripper:
            self.action_space = gym.spaces.Tuple((gym.spaces.Box(-s, s, shape=(3,), dtype=np.float32),
                                                  gym.spaces.Discrete(2)))
        else:
            self.action_space = gym.spaces.Box(-s, s, shape=(2,), dtype=np.float32)
        self.robot_dim = 8 if self.gripper else 4
        spaces = {"rgb": gym.spaces.Dict({n: gym.spaces.Box(0, 255, (h, w, 3), np.uint8) for n in self.camera_names}),
                  "robot": gym.spaces.Box(-10.0, 10.0, (self.robot_dim,), np.float32)}
        if self.config.depth:
            spaces["depth"] = gym.spaces.Dict({n: gym.spaces.Box(0.0, 100.0, (h, w), np.float32)
                                               for n in self.camera_names})
        self.observation_space = gym.spaces.Dict(spaces)
        self.model: mujoco.MjModel | None = None
        self.data: mujoco.MjData | None = None
        self._renderer: mujoco.Renderer | None = None
        self.objects: tuple[ObjectSpec, ...] = ()
        self._step = 0
        self._goal: np.ndarray | None = None  # [7] goal pose of object self._goal_obj
        self._goal_obj = 0
        self._close = 0  # the gripper's current open (0) / close (1) command
        self._build(sample_objects(self.config, np.random.default_rng(0)))

    # ---- scene -------------------------------------------------------------------------------
    def _build(self, objects: tuple[ObjectSpec, ...]) -> None:
        """(Re)compiles the model when the objects change; keeps it (and the renderer) otherwise."""
        if objects == self.objects and self.model is not None:
            return
        self.close()
        self.objects = objects
        self.model = mujoco.MjModel.from_xml_string(scene_xml(self.config, objects))
        self.data = mujoco.MjData(self.model)
        self._n_substeps = max(1, round(self.config.dt / self.config.physics_timestep))
        self._obj_qpos = [self.model.jnt_qposadr[self.model.joint(f"{o.name}_joint").id] for o in objects]
        self._obj_qvel = [self.model.jnt_dofadr[self.model.joint(f"{o.name}_joint").id] for o in objects]
        self._obj_points = [o.points() for o in objects]
        body_label = np.full(self.model.nbody, SEG_BACKGROUND, dtype=np.int16)
        for body in (("gripper", "finger_left", "finger_right") if self.gripper else ("pusher",)):
            body_label[self.model.body(body).id] = SEG_PUSHER
        for k, o in enumerate(objects):
            body_label[self.model.body(o.name).id] = SEG_FIRST_OBJECT + k
        self._geom_label = body_label[self.model.geom_bodyid]
        self._finger_geoms = ({self.model.geom("finger_left").id: 0, self.model.geom("finger_right").id: 1}
                              if self.gripper else {})

    @property
    def renderer(self) -> mujoco.Renderer:
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.config.height, self.config.width)
        return self._renderer

    def camera_params(self) -> list[dict]:
        """Per camera: name, height, width, K [3,3] and world_from_camera [4,4] (see cameras.py)."""
        return [camera_params(c, self.config.height, self.config.width) for c in self.config.cameras]

    # ---- Gymnasium API -----------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """A new random scene (and no goal), then `options`, all optional: "task" (a PushTask: start
        at its init state with its goal), "goal" or "goal_pose" (anything `set_goal` takes) and
        "goal_object" (the object index it is for)."""
        options = dict(options or {})
        bad = sorted(set(options) - set(RESET_OPTIONS))
        if bad:
            raise ConfigError(f"unknown reset option(s) {bad}: choose from {', '.join(RESET_OPTIONS)}")
        if "goal" in options and "goal_pose" in options:
            raise ConfigError("give reset either 'goal' or 'goal_pose', not both")
        super().reset(seed=seed)
        self._goal = None
        rng = self.np_random
        self._build(sample_objects(self.config, rng))
        mujoco.mj_resetData(self.model, self.data)
        self._place_objects(rng)
        self._place_pusher(rng)
        mujoco.mj_forward(self.model, self.data)
        self._settle()
        self._step = 0
        task = options.get("task")
        if task is not None:
            self.set_state(task.init_state)
        goal = options.get("goal", options.get("goal_pose", task))
        if goal is not None:
            self.set_goal(goal, options.get("goal_object"))
        return self._observation(), self._info()

    def step(self, action):
        action = self._flat_action(action)
        if not np.all(np.isfinite(action)):
            raise ConfigError(f"action must be finite, got {action.tolist()}")
        n = 3 if self.gripper else 2
        self.data.ctrl[:n] = np.clip(action[:n], -self.config.max_speed, self.config.max_speed)
        if self.gripper:
            self.set_gripper(action[3] >= 0.5)
        mujoco.mj_step(self.model, self.data, nstep=self._n_substeps)
        self._step += 1
        info = self._info()
        reward = -pose_distance(*info["pose_error"]) if self._goal is not None else 0.0
        return self._observation(), reward, False, False, info

    def _flat_action(self, action) -> np.ndarray:
        """The action as a flat float vector: [2] (pusher) or [4] (gripper; from a (Box, int) tuple too)."""
        if self.gripper and isinstance(action, tuple | list) and len(action) == 2 and np.size(action[0]) == 3:
            action = [*np.asarray(action[0], dtype=np.float64).reshape(3), float(action[1])]
        size = 4 if self.gripper else 2
        action = np.asarray(action, dtype=np.float64)
        if action.size != size:
            raise ConfigError(f"an action of this env has {size} numbers, got shape {list(action.shape)}")
        return action.reshape(size)

    def set_gripper(self, close: bool) -> None:
        """Commands both fingers closed (True) or open (False); they move during the next steps."""
        self._close = int(bool(close))
        self.data.ctrl[3:5] = FINGER_TRAVEL if self._close else 0.0

    def place_gripper(self, xyz) -> None:
        """Moves the open gripper's fingertips to `xyz [3]` (m; z above the table) at rest, the objects
        untouched (a task's start; the caller keeps it clear of them)."""
        if not self.gripper:
            raise ConfigError("place_gripper needs the gripper (robot='gripper')")
        xyz = np.asarray(xyz, dtype=np.float64).reshape(3)
        ws = self.config.workspace
        if not (np.all(np.isfinite(xyz)) and np.all(np.abs(xyz[:2]) <= ws) and 0 < xyz[2] <= self.config.max_height):
            raise ConfigError(f"gripper position {xyz.tolist()} is outside the workspace (|x|, |y| <= {ws}, "
                              f"0 < z <= {self.config.max_height})")
        self.data.qpos[:3], self.data.qpos[3:5], self.data.qvel[:5] = xyz, 0.0, 0.0
        self.set_gripper(False)
        self.data.ctrl[:3] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def render(self):
        """Per render_mode: "rgb_array" the first camera's RGB [h,w,3] uint8, "depth_array" its depth
        [h,w] float32 metres, None: None (Gymnasium's convention)."""
        if self.render_mode is None:
            return None
        return self.render_camera(self.camera_names[0], "rgb" if self.render_mode == "rgb_array" else "depth")

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ---- goal --------------------------------------------------------------------------------
    def set_goal(self, goal, obj: int | None = None) -> None:
        """Sets this episode's goal for object `obj` (default 0, or a PushTask's own object): a pose
        [7] (x, y, z, qw, qx, qy, qz), poses [O,7], an EnvState (e.g. `PushTask.goal_state`) or a
        PushTask (its goal_pose); None clears it. The next reset clears it too."""
        if goal is None:
            self._goal = None
            return
        if hasattr(goal, "goal_pose") and hasattr(goal, "init_state"):  # a PushTask
            obj = getattr(goal, "obj", 0) if obj is None else obj
            goal = goal.goal_pose
        obj = 0 if obj is None else int(obj)
        if not 0 <= obj < len(self.objects):
            raise ConfigError(f"goal object {obj} is out of range: the scene has {len(self.objects)} object(s)")
        if isinstance(goal, EnvState):
            goal = self._state_object_poses(goal)
        pose = np.asarray(goal, dtype=np.float64)
        if pose.ndim == 2 and pose.shape[1] == 7 and obj < pose.shape[0]:
            pose = pose[obj]
        if pose.shape != (7,) or not np.all(np.isfinite(pose)) or np.linalg.norm(pose[3:]) < 1e-6:
            raise ConfigError(f"a goal pose is [7] (x, y, z, qw, qx, qy, qz) or [O,7] with a unit quaternion, "
                              f"got shape {list(pose.shape)}")
        self._goal, self._goal_obj = pose.copy(), obj

    @property
    def goal(self) -> np.ndarray | None:
        """The goal pose [7] of object `goal_object`, or None."""
        return None if self._goal is None else self._goal.copy()

    @property
    def goal_object(self) -> int:
        """Index of the object the goal is for."""
        return self._goal_obj

    def _state_object_poses(self, state: EnvState) -> np.ndarray:
        """[O,7] object poses held in an EnvState of a scene with as many objects as this one."""
        size = mujoco.mj_stateSize(self.model, mujoco.mjtState.mjSTATE_INTEGRATION)
        if len(state.objects) != len(self.objects) or np.size(state.physics) != size:
            raise ConfigError(f"the goal state has {len(state.objects)} object(s), this scene {len(self.objects)}")
        qpos = np.asarray(state.physics, dtype=np.float64)[1:1 + self.model.nq]  # layout: time, qpos, qvel, ...
        return np.stack([qpos[a:a + 7] for a in self._obj_qpos])

    # ---- state -------------------------------------------------------------------------------
    def get_state(self) -> EnvState:
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        physics = np.empty(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(self.model, self.data, physics, spec)
        return EnvState(self.objects, physics, self._step)

    def set_state(self, state: EnvState) -> None:
        self._build(tuple(state.objects))
        mujoco.mj_setState(self.model, self.data, np.asarray(state.physics, dtype=np.float64),
                           mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(self.model, self.data)
        self._step = state.step
        self._close = int(self.gripper and self.data.ctrl[3] > FINGER_TRAVEL / 2)  # ctrl is part of the state

    # ---- sensing -----------------------------------------------------------------------------
    def render_camera(self, camera: str, kind: str = "rgb") -> np.ndarray:
        """One camera image: 'rgb' [h,w,3] uint8, 'depth' [h,w] float32 metres, or 'segmentation'
        [h,w] int16 labels (0 table, 1 pusher, k+2 object k; evaluation and labels only)."""
        r = self.renderer
        r.update_scene(self.data, camera)
        return self._render_current(kind)

    def _render_current(self, kind: str) -> np.ndarray:
        r = self.renderer
        if kind == "rgb":
            return r.render().copy()
        if kind == "depth":
            r.enable_depth_rendering()
            try:
                return r.render().astype(np.float32)
            finally:
                r.disable_depth_rendering()
        if kind == "segmentation":
            r.enable_segmentation_rendering()
            try:
                seg = r.render()
            finally:
                r.disable_segmentation_rendering()
            geom = seg[..., 0]
            labels = np.where((seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM) & (geom >= 0),
                              self._geom_label[np.clip(geom, 0, None)], SEG_BACKGROUND)
            return labels.astype(np.int16)
        raise ConfigError(f"unknown image kind {kind!r}: rgb, depth or segmentation")

    def _observation(self) -> dict:
        rgb, depth = {}, {}
        for name in self.camera_names:
            self.renderer.update_scene(self.data, name)
            rgb[name] = self._render_current("rgb")
            if self.config.depth:
                depth[name] = self._render_current("depth")
        obs = {"rgb": rgb, "robot": self.robot_state().astype(np.float32)}
        if self.config.depth:
            obs["depth"] = depth
        return obs

    def pusher_state(self) -> np.ndarray:
        """[4] pusher (or gripper) x, y, vx, vy."""
        return np.concatenate([self.data.qpos[:2], self.data.qvel[:2]])

    def robot_state(self) -> np.ndarray:
        """The observation's robot vector: [4] pusher x, y, vx, vy, or [8] gripper x, y, z (fingertips
        above the table), vx, vy, vz, the gap between the fingers (m) and the close command (0/1)."""
        if not self.gripper:
            return self.pusher_state()
        gap = 2 * FINGER_OPEN_HALF_GAP - self.data.qpos[3] - self.data.qpos[4]
        return np.concatenate([self.data.qpos[:3], self.data.qvel[:3], [gap, self._close]])

    def object_lifted(self) -> np.ndarray:
        """[O] bool: the object is off the table (its centre `LIFTED_HEIGHT` above its resting
        height) while both fingers touch it: a grasp. Ground truth, for evaluation only."""
        if not self.gripper:
            return np.zeros(len(self.objects), bool)
        lifted = self.object_poses()[:, 2] > np.array([o.height for o in self.objects]) + LIFTED_HEIGHT
        fingers = self._finger_geoms
        touch = np.zeros((len(self.objects), 2), bool)
        for g1, g2 in self.data.contact.geom[:self.data.ncon]:
            for a, b in ((g1, g2), (g2, g1)):
                k = self._geom_label[b] - SEG_FIRST_OBJECT
                if a in fingers and k >= 0:
                    touch[k, fingers[a]] = True
        return lifted & touch.all(1)

    def object_poses(self) -> np.ndarray:
        """[O,7] object position (x, y, z) and orientation quaternion (w, x, y, z)."""
        return np.stack([self.data.qpos[a:a + 7] for a in self._obj_qpos])

    def object_points(self) -> np.ndarray:
        """[O,4,3] world positions of each object's fixed points."""
        poses = self.object_poses()
        return np.stack([pts @ quat_to_mat(p[3:]).T + p[:3] for pts, p in zip(self._obj_points, poses, strict=False)])

    def object_contacts(self) -> np.ndarray:
        """[O,2] uint8 per object: (touching the pusher, touching another object) in the current
        physics state (MuJoCo's active contacts); ground truth for evaluation only."""
        n = self.data.ncon
        out = np.zeros((len(self.objects), 2), dtype=np.uint8)
        if n == 0:
            return out
        labels = self._geom_label[self.data.contact.geom[:n]]  # [n,2] segmentation labels
        for a, b in (labels.T, labels[:, ::-1].T):
            obj = a >= SEG_FIRST_OBJECT
            out[a[obj & (b == SEG_PUSHER)] - SEG_FIRST_OBJECT, 0] = 1
            out[a[obj & (b >= SEG_FIRST_OBJECT) & (b != a)] - SEG_FIRST_OBJECT, 1] = 1
        return out

    def ground_truth(self) -> dict:
        """The simulator's ground truth for the current state: the info entries without the goal's
        (object_pose, object_points, object_contacts, pusher; gripper, object_lifted with a gripper)."""
        return self._info(with_goal=False)

    def _info(self, with_goal: bool = True) -> dict:
        info = {"object_pose": self.object_poses(), "object_points": self.object_points(),
                "object_contacts": self.object_contacts(), "pusher": self.data.qpos[:2].copy()}
        if self.gripper:
            info.update(gripper=self.data.qpos[:3].copy(), object_lifted=self.object_lifted())
        if with_goal and self._goal is not None:
            err = pose_error(info["object_pose"][self._goal_obj], self._goal)
            info.update(goal_pose=self._goal.copy(), goal_object=self._goal_obj, pose_error=err,
                        success=is_success(*err))
        return info

    # ---- initial configuration ---------------------------------------------------------------
    def footprint_radius(self, obj: ObjectSpec) -> float:
        """Radius (m) of the circle around the object's origin that holds its footprint."""
        return max(np.hypot(abs(p.offset[0]) + p.half[0], abs(p.offset[1]) + p.half[1]) for p in obj.parts)

    def _place_objects(self, rng: np.random.Generator) -> None:
        """Random non-overlapping x-y positions and yaws within object_range (rejection sampling).
        placement 'circle': footprint circles (conservative: L-shapes start ~20 cm apart);
        'contact': the shapes themselves stay 1 cm apart (MuJoCo's collision test), so objects can
        start close, nested or side by side, and random pushes often push one into another."""
        placed: list[tuple[np.ndarray, float]] = []
        r_max = self.config.object_range
        contact = self.config.placement == "contact"
        for k, obj in enumerate(self.objects):
            radius = self.footprint_radius(obj)
            a = self._obj_qpos[k]
            yaw = None  # contact placement draws one per attempt; circle placement once the spot is found
            for attempt in range(200):
                spread = r_max if attempt < 100 else self.config.workspace - radius
                xy = rng.uniform(-spread, spread, size=2)
                if contact:
                    yaw = rng.uniform(-np.pi, np.pi)
                    self.data.qpos[a:a + 7] = (xy[0], xy[1], obj.height + 0.0005, *_yaw_quat(yaw))
                    if not self._touches_earlier_object(k):
                        break
                elif all(np.linalg.norm(xy - c) > radius + r + 0.01 for c, r in placed):
                    break
            placed.append((xy, radius))
            self.data.qpos[a:a + 3] = (xy[0], xy[1], obj.height + 0.0005)
            self.data.qpos[a + 3:a + 7] = _yaw_quat(rng.uniform(-np.pi, np.pi) if yaw is None else yaw)

    def arrange(self, objects: tuple[ObjectSpec, ...], poses: np.ndarray, rng: np.random.Generator,
                pusher: np.ndarray | None = None, gap: float = 0.01) -> bool:
        """A scene by hand: `objects` (the scene is rebuilt when they differ from the current ones) at
        x-y-yaw `poses [O,3]` (m, rad), the pusher at `pusher [2]` or a random clear spot from `rng`,
        then settled. Returns False, with nothing simulated, when two objects would come within `gap` m."""
        objects = tuple(objects)
        poses = np.asarray(poses, dtype=np.float64).reshape(len(objects), 3)
        if objects != self.objects:
            self._build(objects)
        mujoco.mj_resetData(self.model, self.data)
        for k, (obj, (x, y, yaw)) in enumerate(zip(objects, poses, strict=True)):
            a = self._obj_qpos[k]
            self.data.qpos[a:a + 7] = (x, y, obj.height + 0.0005, *_yaw_quat(yaw))
            if self._touches_earlier_object(k, gap):
                return False
        if pusher is None:
            self._place_pusher(rng)
        else:
            self.data.qpos[:2] = pusher
        mujoco.mj_forward(self.model, self.data)
        self._settle()
        self._step, self._goal = 0, None
        return True

    def _touches_earlier_object(self, k: int, gap: float = 0.01) -> bool:
        """Whether object k's geometry comes within `gap` metres of objects 0..k-1 (qpos as set)."""
        margin = self.model.geom_margin.copy()
        self.model.geom_margin[:] = gap
        try:
            mujoco.mj_forward(self.model, self.data)
        finally:
            self.model.geom_margin[:] = margin
        n = self.data.ncon
        labels = self._geom_label[self.data.contact.geom[:n]] - SEG_FIRST_OBJECT  # [n,2] object index or < 0
        hit = ((labels == k) & (labels[:, ::-1] >= 0) & (labels[:, ::-1] < k)).any(1)
        return bool(hit.any())

    def _place_pusher(self, rng: np.random.Generator) -> None:
        """A random pusher position in the workspace, clear of every object."""
        ws = self.config.workspace - PUSHER_RADIUS
        centres = [(self.data.qpos[a:a + 2].copy(), self.footprint_radius(o))
                   for a, o in zip(self._obj_qpos, self.objects, strict=False)]
        for _ in range(500):
            xy = rng.uniform(-ws, ws, size=2)
            if all(np.linalg.norm(xy - c) > r + PUSHER_RADIUS + 0.01 for c, r in centres):
                break
        self.data.qpos[:2] = xy
        if self.gripper:  # above the objects, fingers open
            self.data.qpos[2] = rng.uniform(0.06, self.config.max_height)
            self.data.qpos[3:5] = 0.0
            self.set_gripper(False)

    def _settle(self, steps: int = 10) -> None:
        """Lets objects come to rest on the table with the pusher held still."""
        self.data.ctrl[:] = 0.0
        mujoco.mj_step(self.model, self.data, nstep=steps)
        self.data.qvel[:] = 0.0
        mujoco.mj_forward(self.model, self.data)
