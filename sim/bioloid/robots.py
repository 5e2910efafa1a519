"""Robot descriptions of the virtual Bioloid and their URDF (written from dimensions, SPEC §4).

Two robots of the ROBOTIS Bioloid Comprehensive Kit:

* ``king-spider``: 18 AX-12 (6 legs × hip yaw, hip pitch, knee) and an AX-S1 (ID 100)
  facing forward on the front of the body.
* ``dinosaur``: 15 AX-12 (a biped with a neck/head and a three-joint tail) and an AX-S1
  (ID 100) on the head.

Everything here is pure Python (no PyBullet): :func:`get_robot` returns a
:class:`RobotModel`; :attr:`RobotModel.urdf_path` writes the URDF the first time it is
needed (``sim/models/<name>.urdf``, or a per-user cache directory when the source tree is
read-only, only when the file is missing or different) and is its path.

Frames and units: metres, kilograms, radians; x points forward, y to the robot's left, z up.

Servo angle convention (the one the couplings of SPEC §4 use)
-------------------------------------------------------------
*The URDF joint angle of a servo's joint is the servo angle itself*::

    q = (raw − 512) · 0.0051133        (raw 0..1023, 300° of travel)

with no per-servo sign or offset (``sign`` is +1 and ``offset`` is 0 for every servo; the
fields exist so a calibrated real robot could be described). A positive angle is the AX-12's
CCW direction (increasing raw position): the URDF joint axis points out of the servo horn.

Angle limits: the SPEC §4 degrees become the nearest raw positions (``cw_limit_raw``,
``ccw_limit_raw``: what the tables' addresses 6/8 hold and what ``onboard``'s
``rad_to_raw`` gives). The URDF's hard stops (:attr:`ServoSpec.limits_rad`) lie 3° beyond
those raw limits, where the brackets would collide: a servo commanded to its angle limit then
holds there without fighting a PyBullet joint-limit constraint (ID 1 starts at its −20° limit,
ID 13/14 at 0°).

Mirror symmetry lives in the geometry, not in the conversions: every right-side part is the
mirror image (y → −y) of its left-side twin, and each right joint axis is the mirror image of
the left one. Because a mirror reverses the sense of rotation, the mirror image of "left
joint at +θ" is "right joint at −θ". So the couplings ``1:+q0, 2:−q0, 3:+q1, 4:−q1 …`` (odd
IDs left, even IDs right) move the two sides symmetrically, and the limits of a right servo
are the negated, swapped limits of its left twin (e.g. ID 1 [−45°, −20°], ID 2 [20°, 45°]).

King Spider joint semantics (left side; the right side mirrors them):

* hip yaw (IDs 1–6), axis +z: 0 = front and middle legs pointing straight sideways, rear
  legs 30° backward of sideways (they are mounted at the rear corners, angled back);
  positive swings the leg backward, negative forward. The front legs' limits (ID 1:
  −45..−20°) keep them angled 20–45° forward.
* hip pitch (IDs 7–12), horizontal axis perpendicular to the leg (body x at zero yaw):
  0 = femur horizontal; positive lifts the leg (foot up), negative pushes the foot down
  (body up).
* knee (IDs 13–18), axis parallel to the hip pitch axis: 0 = tibia vertical (pointing down);
  positive swings the foot outward (opens the knee), negative tucks it under the body.

So at zero angles the robot stands: femurs horizontal, tibias vertical (spherical feet), the
body 8 cm off the floor. The initial pose of SPEC §4, "q1 = −q2 = −π/9, all others 0", names
the joint angles of IDs 1 and 2: ID 1 (front left hip yaw) at −π/9 and ID 2 (front right hip
yaw) at +π/9, i.e. DoF q0 = −π/9 under the couplings 1:+q0, 2:−q0. Both front legs then point
20° forward (ID 1 sits at its −20° limit, ID 2 at its +20° limit), all other joints at 0.

Dinosaur (working layout, consistent with ``onboard/robot/dinosaur.toml``; correct it with
``firmware-tools identify`` on a real robot): ID 1 neck yaw, 2 head pitch, 3/4 hip roll,
5/6 thigh (hip pitch), 7/8 knee, 9/10 ankle pitch, 11/12 foot (ankle roll), 13 tail base yaw,
14 tail mid pitch, 15 tail tip yaw; odd IDs on the left of each pair. Left-side semantics:
hip roll + = leg outward; hip pitch + = leg forward; knee + = bend (foot backward); ankle
pitch + = toes up; foot roll + = outer edge up; head + = nose up; tail pitch + = tail up;
neck / tail yaws + = counter-clockwise seen from above. The legs have a built-in crouch
(thigh 20° forward, shank 20° back at zero angles), so the all-zero initial pose
(``initial_dof = 0``) stands on flat feet (a plate on four corner pads) with bent knees, and the
knees buckle when the torque is off.

Dinosaur limits and legs (changed after the first learning runs, where DCOB fell in 80 of 80
episodes): the angle limits are SkyAI's (``benchmarks/bioloid/m/cr/z1.agent``: hip roll ±30°,
thigh [−80, 30]°, knee [−10, 30]°, foot roll [−45, 0]°, head [−90, 10]°, tail ±90°), except
the ankles: SkyAI's [10, 45]° assume its mounting, while here 0 is a flat foot (a robot held
at +10° fell over standing), so they are [0, 35]°, the same span. ID 1 (neck yaw here) keeps
±60°; SkyAI holds its ID 1 at −90°, another mounting. Thigh and shank are 5 cm (they were
8 cm, as long as the King Spider's femur + tibia, though the paper calls the Dinosaur's legs
shorter). Measured: the 243 targets of the Dinosaur's BF grid (3 per DoF over the limits),
each reached linearly in 0.6 s from the initial pose and held for 1 s, tipped the old robot
over in 191 cases and this one in 149; with the old ±60° limits and the King Spider's BF grid,
228 of 243 (in 1.2 s). Still a known gap: DCOB on this robot falls in every episode (3 runs ×
80 episodes, mostly after one or two actions); random moves topple it, mostly backwards,
without jumps (see the README).

Masses: an AX-12 is 55 g (32 × 50 × 40 mm); each link carries the servo housings bolted to it
plus its share of frames (the horn side belongs to the child link). The King Spider weighs
1.82 kg, the Dinosaur 1.54 kg (:attr:`RobotModel.total_mass`).

Proportions: no source gives the King Spider's dimensions, so these are ours. The front
and rear hips sit 11 cm ahead of and behind the middle ones (a 26 cm body), and the rear
legs are mounted 30° back. A shorter body tipped over: with the hips 7 cm apart and every
leg mounted sideways, swinging q1 45° forward put all four middle and rear feet ahead of
the centre of mass, and the body sat back on its rear edge. Uniformly random DCOB actions
(3 seeds × 4 episodes of 50 s, measured) then turned that robot over in 12 of 12 episodes,
after 5 s on average; this one turned over in 4 of 12, after 23 s on average, and touched
the wall in 7.

Collisions: links touch the floor and the wall, not each other. This is a known gap. With
PyBullet's self-collision on, DCOB's targets at the joint limits (hip yaws at ±90°, hip
pitches at ±90°) jam the box-shaped legs against each other and the body, and most
episodes ended in an AX-12 overload shutdown (10 of 12 random episodes with this layout).
The box-shaped legs here are fatter than the real thin frames, and the real geometry that
would settle this is not published. A turn-over is the King Spider's fall (``fall_tilt_deg``
90°, no fall links: its belly on the floor is no fall), which the operator reports with the
fall penalty (``onboard/robot/king_spider.toml``).

The centre IR of the AX-S1 is modelled (``sim.bioloid.actuators``) as the inverse law
``raw = gain · (a/d − b)`` with d in decimetres; :data:`IR_CALIBRATION` gives ``a``, ``b``
and the unit in the form of ``onboard``'s ``[ir_calibration]`` (``d = a/(b + raw)`` for
gain 1).
"""
from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

POSITION_RAD_PER_UNIT = 0.0051133  # SPEC §4 (same constant as controltable.POSITION_RAD_PER_UNIT)
CENTER_RAW = 512
RAW_MAX = 1023
AX12_MASS = 0.055  # kg
AXS1_MASS = 0.040  # kg
SENSOR_ID = 100
MECHANICAL_MARGIN_RAD = math.radians(3.0)  # URDF hard stops lie this far beyond the servo angle limits

# The AX-S1 centre-IR curve of the simulator, as onboard's "inverse" calibration (d = a/(b + raw),
# d in dm) for a surface gain of 1: raw = 255 at 0.5 dm (5 cm) and 0 at 6 dm (60 cm).
IR_CALIBRATION = {"model": "inverse", "a": 139.09, "b": 23.18, "unit": "dm"}


def rad_from_raw(raw, sign: float = 1.0, offset: float = 0.0):
    """Servo/joint angle (rad) from a raw AX-12 position: ``sign·(raw − 512)·0.0051133 + offset``."""
    return sign * (np.asarray(raw, dtype=np.float64) - CENTER_RAW) * POSITION_RAD_PER_UNIT + offset


def raw_from_rad(rad, sign: float = 1.0, offset: float = 0.0):
    """Nearest raw AX-12 position (int, clipped to 0..1023) for a servo/joint angle in rad."""
    raw = np.clip(np.rint((np.asarray(rad, dtype=np.float64) - offset) / sign / POSITION_RAD_PER_UNIT + CENTER_RAW),
                  0, RAW_MAX).astype(np.int64)
    return int(raw) if raw.ndim == 0 else raw


# --------------------------------------------------------------------------------------------
# A tiny URDF builder
# --------------------------------------------------------------------------------------------

@dataclass
class _Shape:
    kind: str  # "box" | "sphere"
    size: tuple[float, ...]  # box (x, y, z) or sphere (r,)
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass
class _Link:
    name: str
    mass: float
    com: tuple[float, float, float]
    inertia_box: tuple[float, float, float]  # the box whose solid inertia (about com) stands for the link
    shapes: list[_Shape]
    contact: bool = False  # a foot: high friction contact parameters in the URDF


@dataclass
class _Joint:
    name: str
    kind: str  # "revolute" | "fixed"
    parent: str
    child: str
    xyz: tuple[float, float, float]
    axis: tuple[float, float, float] = (1.0, 0.0, 0.0)
    lower: float = 0.0
    upper: float = 0.0
    yaw: float = 0.0  # rad: the joint frame turned about the parent's z axis


def _box_inertia(m: float, size: tuple[float, float, float]) -> tuple[float, float, float]:
    x, y, z = size
    return m * (y * y + z * z) / 12, m * (x * x + z * z) / 12, m * (x * x + y * y) / 12


def _f(v: float) -> str:
    return f"{v:.6g}"


def _vec(v) -> str:
    return " ".join(_f(float(c)) for c in v)


def _urdf(name: str, links: list[_Link], joints: list[_Joint]) -> str:
    out = [f'<?xml version="1.0"?>', f'<!-- generated by sim/bioloid/robots.py; do not edit -->',
           f'<robot name="{name}">']
    for link in links:
        ixx, iyy, izz = _box_inertia(link.mass, link.inertia_box)
        out.append(f'  <link name="{link.name}">')
        if link.contact:
            out.append('    <contact><lateral_friction value="1.0"/><rolling_friction value="0.0"/>'
                       '<spinning_friction value="0.0"/><restitution value="0.0"/></contact>')
        out.append(f'    <inertial><origin xyz="{_vec(link.com)}" rpy="0 0 0"/><mass value="{_f(link.mass)}"/>'
                   f'<inertia ixx="{_f(ixx)}" ixy="0" ixz="0" iyy="{_f(iyy)}" iyz="0" izz="{_f(izz)}"/></inertial>')
        for tag in ("visual", "collision"):
            for s in link.shapes:
                geom = (f'<box size="{_vec(s.size)}"/>' if s.kind == "box" else f'<sphere radius="{_f(s.size[0])}"/>')
                out.append(f'    <{tag}><origin xyz="{_vec(s.xyz)}" rpy="0 0 0"/><geometry>{geom}</geometry></{tag}>')
        out.append('  </link>')
    for j in joints:
        out.append(f'  <joint name="{j.name}" type="{j.kind}">')
        out.append(f'    <parent link="{j.parent}"/><child link="{j.child}"/>')
        out.append(f'    <origin xyz="{_vec(j.xyz)}" rpy="0 0 {_f(j.yaw)}"/>')
        if j.kind == "revolute":
            out.append(f'    <axis xyz="{_vec(j.axis)}"/>')
            out.append(f'    <limit lower="{_f(j.lower)}" upper="{_f(j.upper)}" effort="1.5" velocity="6.18"/>')
            out.append('    <dynamics damping="0" friction="0"/>')
        out.append('  </joint>')
    out.append('</robot>')
    return "\n".join(out) + "\n"


# --------------------------------------------------------------------------------------------
# Descriptions
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ServoSpec:
    """One AX-12: its ID, the URDF joint it drives, limits (deg) and calibration."""

    dxl_id: int
    joint: str
    min_deg: float
    max_deg: float
    initial_rad: float = 0.0
    sign: float = 1.0  # raw → joint angle sign (always +1 in the simulator; see the module doc)
    offset: float = 0.0  # rad

    @property
    def min_rad(self) -> float:
        return math.radians(self.min_deg)

    @property
    def max_rad(self) -> float:
        return math.radians(self.max_deg)

    @property
    def cw_limit_raw(self) -> int:
        """CW angle limit (address 6): the nearest raw position to the lower limit."""
        return raw_from_rad(self.min_rad, self.sign, self.offset)

    @property
    def ccw_limit_raw(self) -> int:
        """CCW angle limit (address 8): the nearest raw position to the upper limit."""
        return raw_from_rad(self.max_rad, self.sign, self.offset)

    @property
    def limits_rad(self) -> tuple[float, float]:
        """Joint limits as the URDF has them: the raw angle limits converted back to rad, so that
        every raw position the table allows is reachable (within ±0.15° of the degrees)."""
        a, b = (float(rad_from_raw(r, self.sign, self.offset)) for r in (self.cw_limit_raw, self.ccw_limit_raw))
        return min(a, b) - MECHANICAL_MARGIN_RAD, max(a, b) + MECHANICAL_MARGIN_RAD


@dataclass(frozen=True)
class RobotModel:
    """What the physics needs to know about one robot.

    ``servos`` are in ID order; ``joint_names[i]`` is the URDF joint of ``servo_ids[i]``.
    ``sensor_link``: the AX-S1 link, whose frame origin is the centre of the sensor's front face
    with x pointing out of it. ``fall_links``: links whose floor contact means a fall
    (``base_link`` is the body/torso). ``fall_tilt_deg``: body tilt that means a fall;
    ``fall_height_fraction``: a fall also when the base height drops below this fraction of
    its standing height (0 disables).
    """

    name: str
    servos: tuple[ServoSpec, ...]
    sensor_id: int
    sensor_link: str
    base_link: str
    fall_links: tuple[str, ...]
    foot_links: tuple[str, ...]
    fall_tilt_deg: float
    fall_height_fraction: float
    links: tuple[_Link, ...] = field(repr=False)
    joints: tuple[_Joint, ...] = field(repr=False)

    # -- IDs and conversions ------------------------------------------------------------------
    @property
    def servo_ids(self) -> tuple[int, ...]:
        return tuple(s.dxl_id for s in self.servos)

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(s.joint for s in self.servos)

    def servo(self, dxl_id: int) -> ServoSpec:
        for s in self.servos:
            if s.dxl_id == dxl_id:
                return s
        raise KeyError(f"{self.name} has no servo {dxl_id}")

    @property
    def initial_angles(self) -> dict[int, float]:
        """Initial joint angle (rad) per servo ID."""
        return {s.dxl_id: s.initial_rad for s in self.servos}

    def rad_from_raw(self, dxl_id: int, raw):
        """Joint angle (rad) of servo ``dxl_id`` at a raw position (SPEC §4 conversion)."""
        s = self.servo(dxl_id)
        return rad_from_raw(raw, s.sign, s.offset)

    def raw_from_rad(self, dxl_id: int, rad):
        """Raw position (0..1023) of servo ``dxl_id`` for a joint angle in rad."""
        s = self.servo(dxl_id)
        return raw_from_rad(rad, s.sign, s.offset)

    # -- mass and URDF --------------------------------------------------------------------------
    @property
    def total_mass(self) -> float:
        return float(sum(link.mass for link in self.links))

    def urdf_text(self) -> str:
        return _urdf(self.name.replace("-", "_"), list(self.links), list(self.joints))

    @cached_property
    def urdf_path(self) -> Path:
        """Path of the robot's URDF, written on first use (see :meth:`write_urdf`)."""
        return self.write_urdf()

    def write_urdf(self, directory: str | Path | None = None) -> Path:
        """Write the URDF (only when missing or different) and return its path.

        Default directory: ``sim/models/``; when that is not writable, a per-user cache
        (``$XDG_CACHE_HOME/dcob-bioloid`` or the temporary directory). Writes are atomic, so
        concurrent processes are safe.
        """
        text = self.urdf_text()
        filename = f"{self.name.replace('-', '_')}.urdf"
        candidates = [Path(directory)] if directory is not None else [
            Path(__file__).resolve().parent.parent / "models",
            Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "dcob-bioloid",
            Path(tempfile.gettempdir()) / f"dcob-bioloid-{os.getuid() if hasattr(os, 'getuid') else 0}",
        ]
        last_error: OSError | None = None
        for folder in candidates:
            path = folder / filename
            try:
                if path.exists() and path.read_text() == text:
                    return path
                folder.mkdir(parents=True, exist_ok=True)
                fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{filename}.", suffix=".tmp")
                with os.fdopen(fd, "w") as fh:
                    fh.write(text)
                os.replace(tmp, path)
                return path
            except OSError as exc:
                last_error = exc
        raise OSError(f"cannot write the {self.name} URDF anywhere: {last_error}")


# --------------------------------------------------------------------------------------------
# King Spider
# --------------------------------------------------------------------------------------------

KS_BODY_SIZE = (0.26, 0.10, 0.045)
KS_HIP_X = {"front": 0.11, "middle": 0.0, "rear": -0.11}
KS_HIP_Y = 0.06  # lateral position of the hip yaw axes
KS_MOUNT_YAW_DEG = {"front": 0.0, "middle": 0.0, "rear": 30.0}  # leg direction at hip yaw 0, from sideways (+ backward)
KS_COXA = 0.035  # hip yaw axis → hip pitch axis
KS_FEMUR = 0.07  # hip pitch axis → knee axis
KS_TIBIA = 0.09  # knee axis → centre of the foot sphere
KS_FOOT_R = 0.012
KS_MASSES = {"body": 6 * AX12_MASS + 0.25 + 0.12,  # 6 hip-yaw servos, CM-5 + battery, frames/cables
             "coxa": AX12_MASS + 0.015, "femur": AX12_MASS + 0.020, "tibia": 0.035}
_KS_LIMITS = {  # SPEC §4, degrees (min, max) per ID
    1: (-45, -20), 2: (20, 45), 3: (-90, 90), 4: (-90, 90), 5: (-80, 90), 6: (-90, 80),
    7: (-45, 45), 8: (-45, 45), 9: (-90, 90), 10: (-90, 90), 11: (-80, 90), 12: (-90, 80),
    13: (0, 45), 14: (-45, 0), 15: (-90, 90), 16: (-90, 90), 17: (-80, 90), 18: (-90, 80),
}
_LEGS = [("front", "left"), ("front", "right"), ("middle", "left"), ("middle", "right"),
         ("rear", "left"), ("rear", "right")]


def _king_spider() -> RobotModel:
    links: list[_Link] = [_Link("body", KS_MASSES["body"], (0, 0, 0), KS_BODY_SIZE, [_Shape("box", KS_BODY_SIZE)])]
    joints: list[_Joint] = []
    servos: list[ServoSpec] = []
    feet = []
    for k, (pos, side) in enumerate(_LEGS):
        s = 1.0 if side == "left" else -1.0
        leg = f"{pos}_{side}"
        ids = (k + 1, k + 7, k + 13)
        coxa, femur, tibia = f"coxa_{leg}", f"femur_{leg}", f"tibia_{leg}"
        links.append(_Link(coxa, KS_MASSES["coxa"], (0, s * KS_COXA / 2, 0), (0.032, KS_COXA, 0.04),
                           [_Shape("box", (0.032, KS_COXA, 0.04), (0, s * KS_COXA / 2, 0))]))
        links.append(_Link(femur, KS_MASSES["femur"], (0, s * KS_FEMUR / 2, 0), (0.032, KS_FEMUR, 0.035),
                           [_Shape("box", (0.032, KS_FEMUR - 0.01, 0.035), (0, s * KS_FEMUR / 2, 0))]))
        links.append(_Link(tibia, KS_MASSES["tibia"], (0, 0, -0.05), (0.02, 0.025, KS_TIBIA),
                           [_Shape("box", (0.02, 0.025, KS_TIBIA - 0.02), (0, 0, -(KS_TIBIA - 0.02) / 2 - 0.005)),
                            _Shape("sphere", (KS_FOOT_R,), (0, 0, -KS_TIBIA))], contact=True))
        feet.append(tibia)
        names = (f"hip_yaw_{leg}", f"hip_pitch_{leg}", f"knee_{leg}")
        joints.append(_Joint(names[0], "revolute", "body", coxa, (KS_HIP_X[pos], s * KS_HIP_Y, 0), (0, 0, 1),
                             yaw=s * math.radians(KS_MOUNT_YAW_DEG[pos])))
        joints.append(_Joint(names[1], "revolute", coxa, femur, (0, s * KS_COXA, 0), (1, 0, 0)))
        joints.append(_Joint(names[2], "revolute", femur, tibia, (0, s * KS_FEMUR, 0), (1, 0, 0)))
        for dxl_id, name in zip(ids, names):
            lo, hi = _KS_LIMITS[dxl_id]
            servos.append(ServoSpec(dxl_id, name, lo, hi))
    # the AX-S1 on the front face, facing forward; link frame = centre of the sensor face
    links.append(_Link("ax_s1", AXS1_MASS, (-0.016, 0, 0), (0.032, 0.05, 0.038),
                       [_Shape("box", (0.032, 0.05, 0.038), (-0.016, 0, 0))]))
    joints.append(_Joint("ax_s1_mount", "fixed", "body", "ax_s1", (KS_BODY_SIZE[0] / 2 + 0.032, 0, 0.004)))
    for j in joints:  # joint limits from the servo specs
        for sv in servos:
            if sv.joint == j.name:
                j.lower, j.upper = sv.limits_rad
    initial = {1: -math.pi / 9, 2: math.pi / 9}
    servos = sorted((ServoSpec(sv.dxl_id, sv.joint, sv.min_deg, sv.max_deg, initial.get(sv.dxl_id, 0.0))
                     for sv in servos), key=lambda sv: sv.dxl_id)
    # a spider crawls on its belly: only a turn-over is a fall
    return RobotModel("king-spider", tuple(servos), SENSOR_ID, "ax_s1", "body", (), tuple(feet),
                      fall_tilt_deg=90.0, fall_height_fraction=0.0, links=tuple(links), joints=tuple(joints))


# --------------------------------------------------------------------------------------------
# Dinosaur
# --------------------------------------------------------------------------------------------

DINO_TORSO_SIZE = (0.12, 0.09, 0.06)
DINO_HIP_Y = 0.045
DINO_THIGH = 0.05
DINO_SHANK = 0.05
DINO_CROUCH = math.radians(20.0)
DINO_FOOT_SIZE = (0.12, 0.075, 0.008)
DINO_PAD_R = 0.006
_DINO_LIMITS = {1: (-60, 60), 2: (-90, 10), 3: (-30, 30), 4: (-30, 30), 5: (-80, 30), 6: (-30, 80),
                7: (-10, 30), 8: (-30, 10), 9: (0, 35), 10: (-35, 0), 11: (-45, 0), 12: (0, 45),
                13: (-90, 90), 14: (-90, 90), 15: (-90, 90)}  # onboard/robot/dinosaur.toml (SkyAI's z1.agent)


def _dino_foot_shapes() -> list[_Shape]:
    """A foot plate on four rubber pads (spheres at the corners: clean four-point contacts)."""
    fx, fy, fz = DINO_FOOT_SIZE
    cx, cz = 0.01, -0.01  # plate centre below the ankle-roll axis
    r = DINO_PAD_R
    pads = [_Shape("sphere", (r,), (cx + sx * (fx / 2 - r), sy * (fy / 2 - r), cz - fz / 2 - r + 0.002))
            for sx in (1, -1) for sy in (1, -1)]
    return [_Shape("box", DINO_FOOT_SIZE, (cx, 0, cz))] + pads


def _dinosaur() -> RobotModel:
    tx, ty, tz = DINO_TORSO_SIZE
    # torso: CM-5 + battery + frames, and the housings of the hip-roll (3, 4), neck (1) and tail-base (13) servos
    links = [_Link("torso", 0.35 + 4 * AX12_MASS, (0, 0, 0), DINO_TORSO_SIZE, [_Shape("box", DINO_TORSO_SIZE)])]
    joints: list[_Joint] = []
    servos: list[ServoSpec] = []

    def add(name, parent, child, xyz, axis, dxl_id, mass, com, box, shapes, contact=False):
        links.append(_Link(child, mass, com, box, shapes, contact))
        joints.append(_Joint(name, "revolute", parent, child, xyz, axis))
        lo, hi = _DINO_LIMITS[dxl_id]
        servos.append(ServoSpec(dxl_id, name, lo, hi))

    # head and neck: ID 1 neck yaw at the torso front, ID 2 head pitch
    add("neck", "torso", "neck_link", (tx / 2, 0, 0.01), (0, 0, 1), 1, AX12_MASS + 0.015, (0.025, 0, 0),
        (0.05, 0.032, 0.04), [_Shape("box", (0.04, 0.032, 0.04), (0.025, 0, 0))])
    add("head", "neck_link", "head_link", (0.05, 0, 0), (0, -1, 0), 2, 0.05, (0.045, 0, 0),
        (0.08, 0.05, 0.045), [_Shape("box", (0.08, 0.05, 0.045), (0.045, 0, 0))])
    links.append(_Link("ax_s1", AXS1_MASS, (-0.016, 0, 0), (0.032, 0.05, 0.038),
                       [_Shape("box", (0.032, 0.05, 0.038), (-0.016, 0, 0))]))
    joints.append(_Joint("ax_s1_mount", "fixed", "head_link", "ax_s1", (0.085 + 0.032, 0, 0.0)))
    # legs
    sa, ca = math.sin(DINO_CROUCH), math.cos(DINO_CROUCH)
    knee = (DINO_THIGH * sa, 0, -DINO_THIGH * ca)
    feet = []
    for k, side in enumerate(("left", "right")):
        s = 1.0 if side == "left" else -1.0
        hip, thigh, shank, ankle, foot = (f"{n}_{side}" for n in ("hip_link", "thigh_link", "shank_link",
                                                                  "ankle_link", "foot_link"))
        add(f"hip_{side}", "torso", hip, (0, s * DINO_HIP_Y, -tz / 2), (1, 0, 0), 3 + k, AX12_MASS + 0.015,
            (0, 0, -0.02), (0.04, 0.032, 0.04), [_Shape("box", (0.04, 0.032, 0.03), (0, 0, -0.02))])
        add(f"thigh_{side}", hip, thigh, (0, 0, -0.035), (0, -s, 0), 5 + k, AX12_MASS + 0.02,
            tuple(c / 2 for c in knee), (0.032, 0.035, DINO_THIGH),
            [_Shape("box", (0.03, 0.035, 0.03), tuple(c / 2 for c in knee))])
        add(f"knee_{side}", thigh, shank, knee, (0, s, 0), 7 + k, AX12_MASS + 0.02, (-knee[0] / 2, 0, knee[2] / 2),
            (0.032, 0.035, DINO_SHANK), [_Shape("box", (0.03, 0.035, 0.03), (-knee[0] / 2, 0, knee[2] / 2))])
        add(f"ankle_{side}", shank, ankle, (-knee[0], 0, knee[2]), (0, -s, 0), 9 + k, AX12_MASS + 0.015,
            (0, 0, -0.015), (0.04, 0.032, 0.04), [_Shape("box", (0.035, 0.03, 0.025), (0, 0, -0.012))])
        add(f"foot_{side}", ankle, foot, (0, 0, -0.03), (1, 0, 0), 11 + k, 0.035, (0.01, 0, -0.01),
            DINO_FOOT_SIZE, _dino_foot_shapes(), contact=True)
        feet.append(foot)
    # tail: ID 13 base yaw, ID 14 mid pitch, ID 15 tip yaw
    add("tail_base", "torso", "tail_base_link", (-tx / 2, 0, 0.005), (0, 0, 1), 13, AX12_MASS + 0.01,
        (-0.03, 0, 0), (0.06, 0.032, 0.035), [_Shape("box", (0.05, 0.032, 0.035), (-0.03, 0, 0))])
    add("tail_mid", "tail_base_link", "tail_mid_link", (-0.06, 0, 0), (0, 1, 0), 14, AX12_MASS + 0.01,
        (-0.03, 0, 0), (0.06, 0.032, 0.035), [_Shape("box", (0.05, 0.032, 0.035), (-0.03, 0, 0))])
    add("tail_tip", "tail_mid_link", "tail_tip_link", (-0.06, 0, 0), (0, 0, 1), 15, 0.03,
        (-0.04, 0, 0), (0.08, 0.02, 0.02), [_Shape("box", (0.08, 0.02, 0.02), (-0.045, 0, 0))])
    for j in joints:
        for sv in servos:
            if sv.joint == j.name:
                j.lower, j.upper = sv.limits_rad
    servos.sort(key=lambda sv: sv.dxl_id)
    return RobotModel("dinosaur", tuple(servos), SENSOR_ID, "ax_s1", "torso", ("torso", "neck_link", "head_link", "ax_s1"),
                      tuple(feet), fall_tilt_deg=60.0, fall_height_fraction=0.6, links=tuple(links),
                      joints=tuple(joints))


_BUILDERS = {"king-spider": _king_spider, "dinosaur": _dinosaur}
_CACHE: dict[str, RobotModel] = {}
ROBOTS = tuple(_BUILDERS)


def kit_name(robot: str) -> str:
    """The kit that ``robot`` names: ``king-spider``, ``dinosaur``, or a robot description file
    (one of ``onboard/robot/*.toml``, a renamed copy, a user's own) whose servo IDs and IR sensor
    ID are one kit's. The virtual robot simulates the kits' bodies, whatever a description calls
    them; ValueError (naming the file) for a file that is neither kit."""
    key = robot.replace("_", "-").lower()
    if key in _BUILDERS:
        return key
    from onboard.robot.description import load_description  # only for a file: the kit names need no onboard

    description = load_description(robot)  # DescriptionError (a ValueError) names the file and the fix
    for name in _BUILDERS:
        model = get_robot(name)
        if set(model.servo_ids) == set(description.servo_ids) and model.sensor_id == description.ir_sensor_id:
            return name
    raise ValueError(f"{robot}: its servo IDs {sorted(description.servo_ids)} and IR sensor ID "
                     f"{description.ir_sensor_id} are not those of a kit the virtual robot simulates "
                     f"({', '.join(_BUILDERS)}); give one of those names, or a description with a kit's IDs")


def get_robot(name: str) -> RobotModel:
    """The description of ``king-spider`` or ``dinosaur`` (``_`` accepted for ``-``)."""
    key = name.replace("_", "-").lower()
    if key not in _BUILDERS:
        raise ValueError(f"robot: {name!r}; choose one of {', '.join(_BUILDERS)}")
    if key not in _CACHE:
        _CACHE[key] = _BUILDERS[key]()
    return _CACHE[key]
