"""The small humanoid of Sect. 7.1.1 (SkyAI's model, SPEC §3) and its URDF, written from the link table.

Pure Python (no PyBullet). Metres, kilograms, radians; x forward, y to the robot's left, z up.

Layout (our construction: SPEC §3 gives shapes and masses, not joint positions). Every link
frame sits on the joint that carries it; a capsule spans joint to joint (its length, caps
included, is the joint distance), so standing with all joints at 0 the chain from the floor
is foot box 28.52 mm → ankle sphere (centre 27 mm above the foot) → shank 57.48 → thigh
57.99 → hip sphere → 71.105 mm to the torso centre at 0.242095 m; the head box sits on the
torso, so the top is at 0.32807 m (the paper's 0.328 m). Shoulders: the pitch axis J1/J4 at
the torso's side, 12 mm below its top; a 29.61 mm shoulder capsule points outward, and the roll
axis J2/J5 and the hanging arm (upper arm 59.5, forearm 72.27) sit at its outer end, so the
hands clear the hip spheres by 8 mm. Hips 35 mm left and right of the centre plane (the feet, 61 mm
wide, are 9 mm apart). With this layout the SkyAI lying pose (SPEC §3) rests on the
forearms and the legs with the torso 10 mm above the floor, as in SkyAI.

Joint senses follow the ranges of SPEC §3: every pitch axis is −y (positive swings a limb
forward: arm raise, thigh forward, knee hyper-extension; the knee's large negative range is
flexion), every roll axis is −x (J2, J7, J11 negative and J5, J12, J16 positive move the
left/right limb outward, the sides of the large ranges), the head yaw axis is +z. Both sides
share the axes, so the SPEC couplings {J2, −J5} and {J7, −J12} are mirror-symmetric.
"""
from __future__ import annotations

import contextlib
import math
import os
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

PI = math.pi
N_JOINTS = 17
TORQUE_LIMIT = 1.029  # Nm (Sect. 7.1.1: 1.03)
TORSO_HEIGHT = 0.242095  # m, torso centre when standing (SkyAI)
URDF_NAMES = {True: "humanoid.urdf", False: "humanoid-collision.urdf"}  # with / without visual shapes


@dataclass(frozen=True)
class Shape:
    """A collision/visual primitive centred at ``xyz`` in the link frame. ``size``: box (x, y, z),
    sphere (r,), capsule (r, length with caps); a capsule lies along ``axis`` ("x", "y" or "z")."""

    kind: str
    size: tuple[float, ...]
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    axis: str = "z"


@dataclass(frozen=True)
class Link:
    name: str
    mass: float  # kg
    shape: Shape


@dataclass(frozen=True)
class Joint:
    """Hinge J_index: ``child`` turns about ``axis`` at ``xyz`` in the parent's frame."""

    index: int
    name: str
    parent: str
    child: str
    xyz: tuple[float, float, float]
    axis: tuple[float, float, float]
    lower: float  # rad
    upper: float


def _capsule(r_mm: float, l_mm: float, axis: str = "z", sign: float = -1.0) -> Shape:
    """A capsule hanging from (sign −1) or pointing along (+1) its link frame's ``axis``."""
    offset = sign * l_mm / 2000
    xyz = tuple(offset if a == axis else 0.0 for a in "xyz")
    return Shape("capsule", (r_mm / 1000, l_mm / 1000), xyz, axis)


# SPEC §3 link table (mm, g)
TORSO = (0.037, 0.10537, 0.09315)
HEAD = (0.041, 0.021, 0.0394)
FOOT = (0.100, 0.061, 0.02852)
R_JOINT_SPHERE = 0.027
SHOULDER_L, UPPER_ARM_L, FOREARM_L = 29.61, 59.5, 72.27
THIGH_L, SHANK_L = 57.99, 57.48
ARM_R, LEG_R = 12.0, 18.575
HIP_Y = 0.035
SHOULDER_Z = TORSO[2] / 2 - ARM_R / 1000
ARM_OUT = SHOULDER_L / 1000  # J1 → J2 along y: the arm hangs from the shoulder capsule's outer end
HIP_Z = -(TORSO_HEIGHT - FOOT[2] - R_JOINT_SPHERE - (SHANK_L + THIGH_L) / 1000)

Y, X, Z = (0.0, -1.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 0.0, 1.0)  # pitch, roll, yaw axes


def _links() -> tuple[Link, ...]:
    links = [Link("torso", 0.3563, Shape("box", TORSO)),
             Link("head", 0.0524, Shape("box", HEAD, (0.0, 0.0, HEAD[2] / 2)))]
    for side, s in (("l", 1.0), ("r", -1.0)):
        links += [Link(f"{side}_shoulder", 0.00883, _capsule(ARM_R, SHOULDER_L, "y", s)),
                  Link(f"{side}_upper_arm", 0.06515, _capsule(ARM_R, UPPER_ARM_L)),
                  Link(f"{side}_forearm", 0.06067, _capsule(ARM_R, FOREARM_L))]
    for side in ("l", "r"):
        links += [Link(f"{side}_hip", 0.01452, Shape("sphere", (R_JOINT_SPHERE,))),
                  Link(f"{side}_thigh", 0.11006, _capsule(LEG_R, THIGH_L)),
                  Link(f"{side}_shank", 0.06515, _capsule(LEG_R, SHANK_L)),
                  Link(f"{side}_ankle", 0.01452, Shape("sphere", (R_JOINT_SPHERE,))),
                  Link(f"{side}_foot", 0.05678, Shape("box", FOOT, (0.0, 0.0, -R_JOINT_SPHERE - FOOT[2] / 2)))]
    return tuple(links)


def _joints() -> tuple[Joint, ...]:
    """J0..J16 in index order (PyBullet then numbers them the same); ranges in units of π (SPEC §3)."""
    joints = [Joint(0, "J0_head_yaw", "torso", "head", (0, 0, TORSO[2] / 2), Z, -.5 * PI, .5 * PI)]
    for side, s, arm, leg in (("l", 1.0, 1, 7), ("r", -1.0, 4, 12)):
        outward = (-.99, 1 / 12) if s > 0 else (-1 / 12, .99)  # the large side of a roll range is outward
        hip_outward = (-.5, 1 / 9) if s > 0 else (-1 / 9, .5)
        chain = (  # index, name, parent, child, origin in the parent's frame, axis, range
            (arm, "shoulder_pitch", "torso", "shoulder", (0, s * TORSO[1] / 2, SHOULDER_Z), Y, (-.5, .99)),
            (arm + 1, "shoulder_roll", "shoulder", "upper_arm", (0, s * ARM_OUT, 0), X, outward),
            (arm + 2, "elbow", "upper_arm", "forearm", (0, 0, -UPPER_ARM_L / 1000), Y, (-.5, .5)),
            (leg, "hip_roll", "torso", "hip", (0, s * HIP_Y, HIP_Z), X, hip_outward),
            (leg + 1, "hip_pitch", "hip", "thigh", (0, 0, 0), Y, (-.5, .5)),
            (leg + 2, "knee", "thigh", "shank", (0, 0, -THIGH_L / 1000), Y, (-.78, 1 / 18)),
            (leg + 3, "ankle_pitch", "shank", "ankle", (0, 0, -SHANK_L / 1000), Y, (-1, 1)),
            (leg + 4, "ankle_roll", "ankle", "foot", (0, 0, 0), X, (-1, 1)),
        )
        for i, name, parent, child, xyz, axis, (lo, hi) in chain:
            parent = parent if parent == "torso" else f"{side}_{parent}"
            joints.append(Joint(i, f"J{i}_{side}_{name}", parent, f"{side}_{child}", xyz, axis, lo * PI, hi * PI))
    return tuple(sorted(joints, key=lambda j: j.index))


LINKS: tuple[Link, ...] = _links()
JOINTS: tuple[Joint, ...] = _joints()


def _box_reach(shape: Shape) -> float:
    """The farthest corner of a box shape from its link frame's origin."""
    return math.dist((0.0, 0.0, 0.0), [abs(c) + h / 2 for c, h in zip(shape.xyz, shape.size)])


def _reach_from_torso() -> dict[str, float]:
    """For the torso and each link hinged on it with a box shape: how far (m) any point of the
    link's collision box can get from the torso's centre of mass (its frame's origin), at any
    joint angle: |joint origin| + the box's farthest corner from the joint (triangle inequality)."""
    shapes = {link.name: link.shape for link in LINKS}
    reach = {"torso": _box_reach(shapes["torso"])}
    for joint in JOINTS:
        if joint.parent == "torso" and shapes[joint.child].kind == "box":
            reach[joint.child] = math.dist((0.0, 0.0, 0.0), joint.xyz) + _box_reach(shapes[joint.child])
    return reach


REACH_FROM_TORSO: dict[str, float] = _reach_from_torso()  # torso 0.073 m, head 0.092 m
JOINT_NAMES: tuple[str, ...] = tuple(j.name for j in JOINTS)
TOTAL_MASS = sum(link.mass for link in LINKS)


@dataclass(frozen=True)
class Pose:
    """A start pose: base position, orientation (w, x, y, z) and J0..J16."""

    base: tuple[float, float, float]
    quat_wxyz: tuple[float, float, float, float]
    joints: tuple[float, ...]


POSES = {
    "standing": Pose((0.0, 0.0, TORSO_HEIGHT), (1.0, 0.0, 0.0, 0.0), (0.0,) * N_JOINTS),
    # SkyAI's lying pose (SPEC §3): face down, arms forward over the head, knees bent
    "lying": Pose((0.0, 0.0, 0.0333726), (0.746079, 0.0, 0.665857, 0.000213249),
                  (0, 2.59599, 0, 0.432102, 2.59599, 0, 0.432102, 0, 0.0398151, -0.646982, 0.199234, 0,
                   0, 0.0398151, -0.646982, 0.199234, 0)),
}


# --------------------------------------------------------------------------------------------
# inertia and URDF
# --------------------------------------------------------------------------------------------

def principal_inertia(shape: Shape, m: float) -> tuple[float, float, float]:
    """Solid-body inertia about the shape's centre, (Ixx, Iyy, Izz) in the link frame."""
    if shape.kind == "box":
        x, y, z = shape.size
        return m * (y * y + z * z) / 12, m * (x * x + z * z) / 12, m * (x * x + y * y) / 12
    if shape.kind == "sphere":
        i = 0.4 * m * shape.size[0] ** 2
        return i, i, i
    r, total = shape.size
    h = total - 2 * r  # cylinder part
    v_cyl, v_caps = PI * r * r * h, 4 / 3 * PI * r ** 3
    m_cyl, m_caps = m * v_cyl / (v_cyl + v_caps), m * v_caps / (v_cyl + v_caps)
    axial = m_cyl * r * r / 2 + m_caps * 0.4 * r * r
    transverse = m_cyl * (r * r / 4 + h * h / 12) + m_caps * (0.4 * r * r + 0.375 * r * h + 0.25 * h * h)
    return tuple(axial if a == shape.axis else transverse for a in "xyz")


_CAPSULE_RPY = {"x": (0.0, PI / 2, 0.0), "y": (PI / 2, 0.0, 0.0), "z": (0.0, 0.0, 0.0)}


def _vec(v) -> str:
    return " ".join(f"{float(c):.9g}" for c in v)


def _geometry(parent: ET.Element, tag: str, shape: Shape) -> None:
    rpy = _CAPSULE_RPY[shape.axis] if shape.kind == "capsule" else (0.0, 0.0, 0.0)
    el = ET.SubElement(parent, tag)
    ET.SubElement(el, "origin", xyz=_vec(shape.xyz), rpy=_vec(rpy))
    geom = ET.SubElement(el, "geometry")
    if shape.kind == "box":
        ET.SubElement(geom, "box", size=_vec(shape.size))
    elif shape.kind == "sphere":
        ET.SubElement(geom, "sphere", radius=_vec(shape.size))
    else:  # PyBullet's capsule length is the cylinder part, without the caps
        ET.SubElement(geom, "capsule", radius=_vec(shape.size[:1]), length=_vec([shape.size[1] - 2 * shape.size[0]]))


def urdf_text(visual: bool = True) -> str:
    """The URDF; without ``visual`` it has collision shapes only, which PyBullet loads in 40 %
    less time (the learning runs rebuild the world every episode and never render it)."""
    robot = ET.Element("robot", name="humanoid")
    for link in LINKS:
        el = ET.SubElement(robot, "link", name=link.name)
        inertial = ET.SubElement(el, "inertial")
        ET.SubElement(inertial, "origin", xyz=_vec(link.shape.xyz), rpy="0 0 0")
        ET.SubElement(inertial, "mass", value=_vec([link.mass]))
        ixx, iyy, izz = principal_inertia(link.shape, link.mass)
        ET.SubElement(inertial, "inertia", ixx=_vec([ixx]), ixy="0", ixz="0", iyy=_vec([iyy]), iyz="0",
                      izz=_vec([izz]))
        if visual:
            _geometry(el, "visual", link.shape)
        _geometry(el, "collision", link.shape)
    for j in JOINTS:
        el = ET.SubElement(robot, "joint", name=j.name, type="revolute")
        ET.SubElement(el, "parent", link=j.parent)
        ET.SubElement(el, "child", link=j.child)
        ET.SubElement(el, "origin", xyz=_vec(j.xyz), rpy="0 0 0")
        ET.SubElement(el, "axis", xyz=_vec(j.axis))
        ET.SubElement(el, "limit", lower=_vec([j.lower]), upper=_vec([j.upper]), effort=_vec([TORQUE_LIMIT]),
                      velocity="100")
        ET.SubElement(el, "dynamics", damping="0", friction="0")
    ET.indent(robot)
    return ('<?xml version="1.0"?>\n<!-- generated by sim/humanoid/model.py from SPEC §3; do not edit -->\n'
            + ET.tostring(robot, encoding="unicode") + "\n")


def urdf_path(visual: bool = True) -> Path:
    """The URDF's path in sim/models/ (or, where that is read-only, the temporary directory),
    written when missing or out of date; a write goes through a per-process temporary file and
    a rename, so concurrent processes never read half a file."""
    text, name = urdf_text(visual), URDF_NAMES[visual]
    for folder in (Path(__file__).resolve().parent.parent / "models", Path(tempfile.gettempdir()) / "dcob-humanoid"):
        path = folder / name
        with contextlib.suppress(OSError):
            if not (path.is_file() and path.read_text() == text):
                folder.mkdir(parents=True, exist_ok=True)
                partial = folder / f".{name}.{os.getpid()}"
                partial.write_text(text)
                partial.replace(path)
            return path
    raise OSError(f"cannot write {name} into sim/models/ or {tempfile.gettempdir()}")
