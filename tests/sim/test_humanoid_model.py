"""The humanoid model against SPEC §3: links, masses, joints, height, contacts; DoF couplings."""
from __future__ import annotations

import math

import numpy as np
import pybullet as p
import pytest

from sim.conditions import DOF_COUPLINGS
from sim.humanoid import model
from sim.humanoid.dof import dof_map
from sim.humanoid.world import HumanoidWorld, PhysicsConfig, link_index

# SPEC §3 link table: geometry (mm; capsule: radius, length with caps) and mass (g)
SPEC_LINKS = {
    "torso": ("box", (37, 105.37, 93.15), 356.3), "head": ("box", (41, 21, 39.4), 52.4),
    "shoulder": ("capsule", (12, 29.61), 8.83), "upper_arm": ("capsule", (12, 59.5), 65.15),
    "forearm": ("capsule", (12, 72.27), 60.67), "hip": ("sphere", (27,), 14.52),
    "thigh": ("capsule", (18.575, 57.99), 110.06), "shank": ("capsule", (18.575, 57.48), 65.15),
    "ankle": ("sphere", (27,), 14.52), "foot": ("box", (100, 61, 28.52), 56.78),
}
# SPEC §3 joint ranges, units of π, J0..J16
SPEC_RANGES = [(-.5, .5), (-.5, .99), (-.99, 1 / 12), (-.5, .5), (-.5, .99), (-1 / 12, .99), (-.5, .5),
               (-.5, 1 / 9), (-.5, .5), (-.78, 1 / 18), (-1, 1), (-1, 1),
               (-1 / 9, .5), (-.5, .5), (-.78, 1 / 18), (-1, 1), (-1, 1)]
GEOM = {p.GEOM_BOX: "box", p.GEOM_SPHERE: "sphere", p.GEOM_CAPSULE: "capsule"}


@pytest.fixture(scope="module")
def world():
    with HumanoidWorld(PhysicsConfig()) as w:
        w.reset(model.POSES["standing"])
        yield w


def spec_of(link: str):
    return SPEC_LINKS[link.split("_", 1)[1] if link[:2] in ("l_", "r_") else link]


def test_links_shapes_and_masses_as_loaded(world):
    names = ["torso"] + [j.child for j in model.JOINTS]
    assert len(names) == 18
    total = 0.0
    for name in names:
        kind, size_mm, mass_g = spec_of(name)
        link = link_index(name)
        (shape,) = p.getCollisionShapeData(world.body, link, physicsClientId=world.client)
        mass = p.getDynamicsInfo(world.body, link, physicsClientId=world.client)[0]
        total += mass
        assert GEOM[shape[2]] == kind and mass == pytest.approx(mass_g / 1000, abs=1e-9), name
        dims = shape[3]
        got = {"box": dims, "sphere": dims[:1], "capsule": (dims[1], dims[0] + 2 * dims[1])}[kind]  # PyBullet: (h, r)
        assert np.allclose(got, np.array(size_mm) / 1000, atol=1e-9), name
    assert total == pytest.approx(1.20, abs=1e-3) and model.TOTAL_MASS == pytest.approx(total)


def test_joints_axes_and_ranges(world):
    assert p.getNumJoints(world.body, physicsClientId=world.client) == model.N_JOINTS == 17
    for i, (lo, hi) in enumerate(SPEC_RANGES):
        info = p.getJointInfo(world.body, i, physicsClientId=world.client)
        assert info[1].decode().startswith(f"J{i}_") and info[2] == p.JOINT_REVOLUTE
        assert info[8] == pytest.approx(lo * math.pi, abs=1e-8) and info[9] == pytest.approx(hi * math.pi, abs=1e-8)
        assert info[13] in ((0, 0, 1), (0, -1, 0), (-1, 0, 0))  # yaw, pitch, roll (module docstring)


def test_standing_height_and_torso_centre(world):
    links = range(-1, model.N_JOINTS)
    low = min(p.getAABB(world.body, i, physicsClientId=world.client)[0][2] for i in links)
    high = max(p.getAABB(world.body, i, physicsClientId=world.client)[1][2] for i in links)
    assert low == pytest.approx(0.0, abs=1e-9)
    assert high == pytest.approx(0.328, abs=5e-4)
    assert world.base()[0][2] == pytest.approx(0.242095, abs=1e-9)


def test_contact_parameters_and_self_collision():
    with HumanoidWorld(PhysicsConfig(fixed_base=True)) as w:
        pose = model.POSES["standing"]
        bent = list(pose.joints)
        bent[2] = model.JOINTS[2].upper  # left shoulder rolled inward: the forearm meets the hip and thigh
        bent[9] = -1.5  # left knee bent: thigh and shank overlap at the knee (adjacent, no contact)
        w.reset(model.Pose(pose.base, pose.quat_wxyz, tuple(bent)))
        c, b = w.client, w.body
        for link in range(-1, model.N_JOINTS):
            info = p.getDynamicsInfo(b, link, physicsClientId=c)
            assert info[1] == 1.0 and info[5] == 0.0  # lateral friction, restitution
        floor = p.getDynamicsInfo(w.floor, -1, physicsClientId=c)
        assert floor[1] == PhysicsConfig().floor_friction and floor[5] == 0.0
        p.performCollisionDetection(physicsClientId=c)
        pairs = {tuple(sorted(pt[3:5])) for pt in p.getContactPoints(b, b, physicsClientId=c)}
        forearm, hip, thigh, shank = (link_index(n) for n in ("l_forearm", "l_hip", "l_thigh", "l_shank"))
        assert pairs & {(forearm, hip), (forearm, thigh)}
        assert (thigh, shank) not in pairs


def test_no_default_damping():
    """A free joint keeps its speed: no link or joint damping (PyBullet's default 0.04 would
    remove ≈ 7.5 % per second)."""
    with HumanoidWorld(PhysicsConfig(fixed_base=True)) as w:
        w.reset(model.POSES["standing"])
        p.resetJointState(w.body, 0, 0.0, 1.0, physicsClientId=w.client)  # head yaw: gravity has no moment about it
        for _ in range(round(1.0 / w.physics.dt)):  # 1 s: 1 rad, inside the head's ±π/2
            p.stepSimulation(physicsClientId=w.client)
        assert p.getJointState(w.body, 0, physicsClientId=w.client)[1] == pytest.approx(1.0, abs=1e-6)


def test_start_poses_rest_on_the_floor():
    with HumanoidWorld(PhysicsConfig()) as w:
        for name, torso_clear in (("standing", 0.19), ("lying", 0.005)):
            w.reset(model.POSES[name])
            lows = [p.getAABB(w.body, i, physicsClientId=w.client)[0][2] for i in range(-1, model.N_JOINTS)]
            assert min(lows) == pytest.approx(0.0, abs=1e-6), name  # lifted out of the floor, not above it
            assert lows[0] > torso_clear, name  # the torso (index −1 → position 0) does not touch
            assert p.getJointState(w.body, 9, physicsClientId=w.client)[0] == model.POSES[name].joints[9]


@pytest.mark.parametrize("n_dof", sorted(DOF_COUPLINGS))
def test_couplings_map_both_ways(n_dof):
    m = dof_map(n_dof)
    groups = DOF_COUPLINGS[n_dof]
    q = np.linspace(-1.0, 1.3, n_dof)
    joints = m.joints(q)
    expected = np.zeros(model.N_JOINTS)
    for d, group in enumerate(groups):
        for j, sign in group:
            expected[j] = sign * q[d]
    assert np.array_equal(joints, expected)  # DoF → joints, signs as in sim.conditions
    assert np.allclose(m.dofs(joints), q, atol=1e-15)  # → DoF again
    coupled = {j for group in groups for j, _ in group}
    assert set(m.held) == set(range(model.N_JOINTS)) - coupled
    # joints that disagree: a DoF is the mean of its joints' signed angles
    j, sign = groups[0][0]
    skewed = joints.copy()
    skewed[j] += sign * 0.4
    assert m.dofs(skewed)[0] == pytest.approx(q[0] + 0.4 / len(groups[0]))


def _random_quaternion(rng: np.random.Generator) -> tuple[float, float, float, float]:
    q = rng.normal(size=4)
    return tuple(q / np.linalg.norm(q))


@pytest.mark.parametrize("name", ["torso", "head"])
def test_reach_from_the_torso_bounds_every_pose(world, name):
    """REACH_FROM_TORSO (what lets the world skip contact queries of an upright robot) is an
    upper bound on how far below the torso's centre of mass the link's shape can reach, and a
    tight one: over random orientations and joint angles the deepest point comes within 5 %."""
    rng = np.random.default_rng(7)
    c, body, link, height = world.client, world.body, link_index(name), 0.5
    deepest = 0.0
    try:
        for _ in range(400):
            p.resetBasePositionAndOrientation(body, (0.0, 0.0, height), _random_quaternion(rng), physicsClientId=c)
            for j in model.JOINTS:
                p.resetJointState(body, j.index, rng.uniform(j.lower, j.upper), physicsClientId=c)
            (gap,) = {pt[8] for pt in p.getClosestPoints(body, world.floor, 1.0, linkIndexA=link, physicsClientId=c)}
            deepest = max(deepest, height - gap)
    finally:
        world.reset(model.POSES["standing"])
    assert deepest <= model.REACH_FROM_TORSO[name]
    assert deepest >= 0.95 * model.REACH_FROM_TORSO[name]
