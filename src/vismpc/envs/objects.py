"""Pushable objects: the sugar box, random L-shapes, small distractors and procedural mugs, as MJCF bodies.

An object is a rigid union of boxes and cylinders (`parts`), plus thin visual-only marker patches
that break the object's symmetry so that its orientation can be seen. Each object also has 4 fixed `points` on its
top surface (object frame), used for evaluation and the ground-truth 3-D baseline only.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

SUGAR_BOX_HALF = (0.0875, 0.045, 0.0225)  # YCB sugar box, lying flat: 17.5 x 9 x 4.5 cm


@dataclass(frozen=True)
class BoxPart:
    """One box of an object: half extents and centre offset in the object frame (metres); with
    `shape` "cylinder" an upright cylinder of radius half[0] (= half[1]) and half height half[2]."""

    half: tuple[float, float, float]
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    shape: str = "box"

    def mjcf_size(self) -> str:
        return _fmt((self.half[0], self.half[2])) if self.shape == "cylinder" else _fmt(self.half)


@dataclass(frozen=True)
class ObjectSpec:
    """A rigid pushable object made of boxes; `rgba` colours its body, `markers` its patches."""

    name: str
    parts: tuple[BoxPart, ...]
    rgba: tuple[float, float, float, float]
    mass: float = 0.3
    friction: float = 0.5
    markers: tuple[tuple[BoxPart, tuple[float, float, float, float]], ...] = field(default_factory=tuple)
    mass_by_volume: bool = False  # spread `mass` over the parts by volume (mugs); else equally (boxes, L-shapes)

    def part_masses(self) -> list[float]:
        if not self.mass_by_volume:
            return [self.mass / len(self.parts)] * len(self.parts)
        vol = [np.pi * p.half[0] ** 2 * 2 * p.half[2] if p.shape == "cylinder" else 8 * np.prod(p.half)
               for p in self.parts]
        return [self.mass * v / sum(vol) for v in vol]

    @property
    def height(self) -> float:
        """Resting height of the object's centre above the table (object frame z = 0 at centre)."""
        return max(p.half[2] - p.offset[2] for p in self.parts)

    def points(self) -> np.ndarray:
        """[4,3] fixed points on the top surface (object frame): the footprint corners at 70% for one
        part (a cylinder first part, a mug: at 50%, inside its rim), else two points along the long
        axis of each of the first two parts."""
        def top(part: BoxPart, x: float, y: float) -> list[float]:
            return [part.offset[0] + x * part.half[0], part.offset[1] + y * part.half[1],
                    part.offset[2] + part.half[2]]

        if len(self.parts) == 1 or self.parts[0].shape == "cylinder":
            f = 0.5 if self.parts[0].shape == "cylinder" else 0.7  # inside the rim: 0.71 of the radius
            return np.asarray([top(self.parts[0], sx * f, sy * f) for sx, sy in ((1, 1), (1, -1), (-1, -1), (-1, 1))])
        pts = []
        for part in self.parts[:2]:
            along_x = part.half[0] >= part.half[1]
            pts += [top(part, s, 0.0) if along_x else top(part, 0.0, s) for s in (0.6, -0.6)]
        return np.asarray(pts)

    def to_dict(self) -> dict:
        return asdict(self)

    def mjcf(self, pos: tuple[float, float, float], quat: tuple[float, float, float, float]) -> str:
        """The object's MJCF <body> with a free joint, colliding parts and visual-only markers."""
        geoms = [
            f'<geom name="{self.name}_part{i}" type="{p.shape}" size="{p.mjcf_size()}" pos="{_fmt(p.offset)}" '
            f'rgba="{_fmt(self.rgba)}" mass="{m:.6f}" '
            f'friction="{self.friction} 0.005 0.0001" contype="3" conaffinity="3" condim="4"/>'
            for i, (p, m) in enumerate(zip(self.parts, self.part_masses(), strict=True))
        ]
        geoms += [
            f'<geom name="{self.name}_marker{i}" type="{m.shape}" size="{m.mjcf_size()}" pos="{_fmt(m.offset)}" '
            f'rgba="{_fmt(rgba)}" contype="0" conaffinity="0" mass="0" group="1"/>'
            for i, (m, rgba) in enumerate(self.markers)
        ]
        return (f'<body name="{self.name}" pos="{_fmt(pos)}" quat="{_fmt(quat)}">'
                f'<freejoint name="{self.name}_joint"/>{"".join(geoms)}</body>')


def _fmt(values) -> str:
    return " ".join(f"{float(v):.6f}" for v in values)


def _face_markers(half: tuple[float, float, float]) -> tuple:
    """Patches on the top face and the four side faces, in distinct colours, off-centre."""
    hx, hy, hz = half
    t = 0.0008  # patch thickness
    return (
        (BoxPart((0.3 * hx, 0.7 * hy, t), (0.55 * hx, 0.0, hz + t)), (0.85, 0.1, 0.1, 1.0)),    # top, red stripe
        (BoxPart((0.15 * hx, 0.25 * hy, t), (-0.5 * hx, 0.4 * hy, hz + t)), (0.1, 0.2, 0.85, 1.0)),  # top, blue dot
        (BoxPart((t, 0.5 * hy, 0.5 * hz), (hx + t, 0.0, 0.0)), (0.95, 0.85, 0.1, 1.0)),         # +x face, yellow
        (BoxPart((0.4 * hx, t, 0.5 * hz), (0.3 * hx, hy + t, 0.0)), (0.1, 0.7, 0.7, 1.0)),      # +y face, cyan
        (BoxPart((0.4 * hx, t, 0.5 * hz), (-0.3 * hx, -hy - t, 0.0)), (0.7, 0.1, 0.7, 1.0)),    # -y face, magenta
    )


def sugar_box(name: str = "obj0", on_side: bool = False) -> ObjectSpec:
    """The sugar box, lying flat or resting on its long side (then 9 cm tall, 4.5 cm deep)."""
    hx, hy, hz = SUGAR_BOX_HALF
    half = (hx, hz, hy) if on_side else (hx, hy, hz)
    return ObjectSpec(name, (BoxPart(half),), (0.92, 0.9, 0.82, 1.0), mass=0.5, markers=_face_markers(half))


def random_color(rng: np.random.Generator) -> tuple[float, float, float, float]:
    """A saturated random colour (HSV with high saturation and value) so it stands out on the table."""
    h, s, v = rng.uniform(0, 1), rng.uniform(0.6, 1.0), rng.uniform(0.6, 1.0)
    i, f = int(h * 6) % 6, h * 6 - int(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    rgb = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i]
    return (*rgb, 1.0)


def random_l_shape(rng: np.random.Generator, name: str) -> ObjectSpec:
    """An L made of two boxes with random arm lengths, widths and a random colour."""
    width = rng.uniform(0.02, 0.03)
    long_arm, short_arm = rng.uniform(0.05, 0.08), rng.uniform(0.035, 0.06)
    hz = rng.uniform(0.015, 0.025)
    arm_a = BoxPart((long_arm, width, hz), (0.0, 0.0, 0.0))
    arm_b = BoxPart((width, short_arm, hz), (long_arm - width, short_arm + width, 0.0))
    # centre the footprint's bounding box on the body origin
    lo = np.min([np.subtract(p.offset, p.half) for p in (arm_a, arm_b)], axis=0)
    hi = np.max([np.add(p.offset, p.half) for p in (arm_a, arm_b)], axis=0)
    shift = -(lo + hi) / 2
    shift[2] = 0.0
    parts = tuple(BoxPart(p.half, tuple(np.add(p.offset, shift))) for p in (arm_a, arm_b))
    return ObjectSpec(name, parts, random_color(rng), mass=0.2)


def random_distractor(rng: np.random.Generator, name: str) -> ObjectSpec:
    """A small random cube-like box in a random colour."""
    half = tuple(rng.uniform(0.015, 0.025, size=3))
    return ObjectSpec(name, (BoxPart(half),), random_color(rng), mass=0.15)


def random_graspable(rng: np.random.Generator, name: str) -> ObjectSpec:
    """A small light object a two-finger gripper can lift: a cube, a bar or a short L, 2.4-4.4 cm
    across the narrow side, in a random colour (the grasp scene's objects)."""
    kind = rng.integers(3)
    hz = rng.uniform(0.012, 0.02)
    if kind == 0:  # cube-like
        h = rng.uniform(0.012, 0.02)
        parts = (BoxPart((h, h, hz)),)
    elif kind == 1:  # bar
        parts = (BoxPart((rng.uniform(0.025, 0.04), rng.uniform(0.012, 0.018), hz)),)
    else:  # short L: a bar with a stub
        w, arm = rng.uniform(0.01, 0.014), rng.uniform(0.025, 0.035)
        stub = rng.uniform(0.012, 0.02)
        parts = (BoxPart((arm, w, hz), (0.0, -stub / 2, 0.0)), BoxPart((w, stub, hz), (arm - w, w, 0.0)))
    return ObjectSpec(name, parts, random_color(rng), mass=float(rng.uniform(0.04, 0.08)), friction=1.0)


MUG_MODELS = 10  # the category task's mugs: models 0-6 train, 7-9 held out (keypoint paper §4, "mugs")


def mug(model: int, rng: np.random.Generator, name: str) -> ObjectSpec:
    """Mug `model` (0..9) of the category task: its shape (body radius 3.5-5 cm and height 7-11 cm,
    the handle's height, reach, thickness and vertical placement) is fixed per model; its colour and
    a coloured band around the body (the texture) are drawn from `rng` every episode. The handle
    points along +x of the object frame."""
    if not 0 <= model < MUG_MODELS:
        raise ValueError(f"mug model must be in 0..{MUG_MODELS - 1}, got {model}")
    shape = np.random.default_rng([21, model])
    radius, half_h = shape.uniform(0.035, 0.05), shape.uniform(0.035, 0.055)
    handle_h, reach, thick = shape.uniform(0.4, 0.8) * half_h, shape.uniform(0.02, 0.035), shape.uniform(0.005, 0.009)
    centre_z = shape.uniform(-0.25, 0.25) * (half_h - handle_h)
    x_out = radius + reach
    handle = (BoxPart((thick, thick * 1.5, handle_h), (x_out, 0.0, centre_z)),               # the grip
              BoxPart((reach / 2, thick * 1.5, thick), (radius + reach / 2, 0.0, centre_z + handle_h)),  # top arm
              BoxPart((reach / 2, thick * 1.5, thick), (radius + reach / 2, 0.0, centre_z - handle_h)))  # bottom arm
    body = BoxPart((radius, radius, half_h), shape="cylinder")
    colour, band = random_color(rng), random_color(rng)
    band_z = rng.uniform(-0.5, 0.5) * half_h
    markers = ((BoxPart((radius + 0.0008, radius + 0.0008, 0.006), (0.0, 0.0, band_z), "cylinder"), band),
               (BoxPart((0.3 * radius, 0.15 * radius, 0.0008), (-0.5 * radius, 0.0, half_h + 0.0008)),
                (0.1, 0.1, 0.1, 1.0)))  # a dark patch on the top, off-centre, opposite the handle
    return ObjectSpec(name, (body, *handle), colour, mass=0.25, friction=0.6, markers=markers, mass_by_volume=True)
