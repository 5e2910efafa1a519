"""Physics of the virtual Bioloid (SPEC §3.1, §4): robot descriptions, the AX-12 and AX-S1
models, and the world, driven through the control tables as the emulated bus drives them.

Tolerances (stated once here): a servo on the stand reaches its goal within 1.5° (raw
quantisation 0.15° + compliance margin 0.29° + the sag of a light leg); standing on the floor
within 3.5° (compliance under the body's weight); a speed limit holds within 5 %.
"""
from __future__ import annotations

import math
import threading

import numpy as np
import pybullet as p
import pytest

from sim.bioloid import robots
from sim.bioloid.actuators import OMEGA_MAX, SPEED_UNIT, AX12Bank, ir_distance, ir_value, signed
from sim.bioloid.controltable import ERR_OVERHEAT, ERR_OVERLOAD, ax12
from sim.bioloid.world import BioloidWorld, hold_pose, realtime_factor

DEG = math.pi / 180
KS_COUPLING = {1: (0, 1), 2: (0, -1), 3: (1, 1), 4: (1, -1), 5: (1, 1), 6: (1, -1), 7: (2, 1), 8: (2, -1),
               9: (3, 1), 10: (3, -1), 11: (3, 1), 12: (3, -1), 15: (4, 1), 16: (4, -1)}  # SPEC §4
LEGS = {  # leg: (hip yaw, hip pitch, knee, side) — SPEC §4 working layout
    "FL": (1, 7, 13, 1), "FR": (2, 8, 14, -1), "ML": (3, 9, 15, 1),
    "MR": (4, 10, 16, -1), "RL": (5, 11, 17, 1), "RR": (6, 12, 18, -1)}
TRIPOD_A, TRIPOD_B = ("FL", "MR", "RL"), ("FR", "ML", "RR")


@pytest.fixture(scope="module")
def spider():
    world = BioloidWorld("king-spider")
    yield world
    world.close()


@pytest.fixture(scope="module")
def stand():
    """A King Spider on a stand (fixed base, legs in the air)."""
    world = BioloidWorld("king-spider", fixed_base=True)
    yield world
    world.close()


def set_goal(world: BioloidWorld, dxl_id: int, rad: float) -> None:
    world.tables[dxl_id].set_value("goal_position", world.robot.raw_from_rad(dxl_id, rad))


def present(world: BioloidWorld, dxl_id: int) -> float:
    return float(world.robot.rad_from_raw(dxl_id, world.tables[dxl_id].value("present_position")))


def enable_all(world: BioloidWorld, on: int = 1) -> None:
    for dxl_id in world.robot.servo_ids:
        world.tables[dxl_id].set_value("torque_enable", on)


def spearman(a, b) -> float:
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


# ------------------------------------------------------------------------------------------
# descriptions
# ------------------------------------------------------------------------------------------

def test_king_spider_description():
    r = robots.get_robot("king-spider")
    assert r.servo_ids == tuple(range(1, 19)) and r.sensor_id == 100 and r.sensor_link == "ax_s1"
    assert 1.6 <= r.total_mass <= 2.0
    names = r.joint_names
    assert names[:6] == tuple(f"hip_yaw_{leg}" for leg in ("front_left", "front_right", "middle_left",
                                                          "middle_right", "rear_left", "rear_right"))
    assert all(n.startswith("hip_pitch_") for n in names[6:12]) and all(n.startswith("knee_") for n in names[12:])
    assert all(("left" in n) == (i % 2 == 1) for i, n in zip(r.servo_ids, names))  # odd IDs on the left
    lo = (-45, 20, -90, -90, -80, -90, -45, -45, -90, -90, -80, -90, 0, -45, -90, -90, -80, -90)
    hi = (-20, 45, 90, 90, 90, 80, 45, 45, 90, 90, 90, 80, 45, 0, 90, 90, 90, 80)
    assert [(s.min_deg, s.max_deg) for s in r.servos] == list(zip(lo, hi))
    # initial pose: the joint angles of IDs 1 and 2 are −π/9 and +π/9, all others 0
    assert r.initial_angles[1] == pytest.approx(-math.pi / 9) and r.initial_angles[2] == pytest.approx(math.pi / 9)
    assert all(r.initial_angles[i] == 0 for i in range(3, 19))
    for s in r.servos:  # the initial pose lies within the table limits
        assert s.cw_limit_raw <= r.raw_from_rad(s.dxl_id, s.initial_rad) <= s.ccw_limit_raw


def test_conversions_follow_spec():
    r = robots.get_robot("king-spider")
    assert r.rad_from_raw(3, 512) == 0.0
    assert r.rad_from_raw(3, 1023) == pytest.approx(511 * 0.0051133)
    assert r.raw_from_rad(3, (700 - 512) * 0.0051133) == 700
    assert r.raw_from_rad(3, 10.0) == 1023 and r.raw_from_rad(3, -10.0) == 0
    raws = np.arange(0, 1024)
    assert np.array_equal(r.raw_from_rad(7, r.rad_from_raw(7, raws)), raws)


def test_urdf_limits_and_masses_match_the_description():
    r = robots.get_robot("king-spider")
    text = r.urdf_path.read_text()
    assert text == r.urdf_text() and "<robot" in text
    cid = p.connect(p.DIRECT)
    try:
        body = p.loadURDF(str(r.urdf_path), flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid)
        info = {p.getJointInfo(body, j, physicsClientId=cid)[1].decode(): p.getJointInfo(body, j, physicsClientId=cid)
                for j in range(p.getNumJoints(body, physicsClientId=cid))}
        for s in r.servos:
            lower, upper = info[s.joint][8], info[s.joint][9]
            # the URDF stops lie 3° beyond the servo limits (rounded to raw positions)
            assert lower == pytest.approx(s.min_rad - 3 * DEG, abs=0.003)
            assert upper == pytest.approx(s.max_rad + 3 * DEG, abs=0.003)
        mass = p.getDynamicsInfo(body, -1, physicsClientId=cid)[0] + sum(
            p.getDynamicsInfo(body, j, physicsClientId=cid)[0] for j in range(p.getNumJoints(body, physicsClientId=cid)))
        assert mass == pytest.approx(r.total_mass)
    finally:
        p.disconnect(cid)


def test_couplings_give_mirror_symmetric_motions():
    """Under the couplings of SPEC §4 (1:+q0, 2:−q0, …), right-side links mirror left-side links."""
    r = robots.get_robot("king-spider")
    cid = p.connect(p.DIRECT)
    try:
        body = p.loadURDF(str(r.urdf_path), useFixedBase=True, physicsClientId=cid)
        index = {p.getJointInfo(body, j, physicsClientId=cid)[1].decode(): j
                 for j in range(p.getNumJoints(body, physicsClientId=cid))}
        rng = np.random.default_rng(1)
        for _ in range(5):
            q = rng.uniform(-0.3, 0.3, 5)
            for s in r.servos:
                dof, gain = KS_COUPLING.get(s.dxl_id, (None, 0.0))
                p.resetJointState(body, index[s.joint], 0.0 if dof is None else gain * q[dof], physicsClientId=cid)
            for left, right in (("FL", "FR"), ("ML", "MR"), ("RL", "RR")):
                for k in range(3):  # coxa, femur, tibia links
                    jl, jr = index[r.servo(LEGS[left][k]).joint], index[r.servo(LEGS[right][k]).joint]
                    pl = np.array(p.getLinkState(body, jl, computeForwardKinematics=True, physicsClientId=cid)[4])
                    pr = np.array(p.getLinkState(body, jr, computeForwardKinematics=True, physicsClientId=cid)[4])
                    assert pr == pytest.approx(pl * [1, -1, 1], abs=1e-9)
        # hip pitch + lifts the leg, knee + swings the foot outward; hip yaw − swings a left leg forward
        foot = index[r.servo(13).joint]
        for s in r.servos:
            p.resetJointState(body, index[s.joint], 0.0, physicsClientId=cid)
        z0 = p.getLinkState(body, foot, computeForwardKinematics=True, physicsClientId=cid)[4]
        p.resetJointState(body, index[r.servo(7).joint], 0.3, physicsClientId=cid)
        z1 = p.getLinkState(body, foot, computeForwardKinematics=True, physicsClientId=cid)[4]
        assert z1[2] > z0[2] + 0.01
        p.resetJointState(body, index[r.servo(7).joint], 0.0, physicsClientId=cid)
        p.resetJointState(body, index[r.servo(1).joint], -math.pi / 9, physicsClientId=cid)
        z2 = p.getLinkState(body, foot, computeForwardKinematics=True, physicsClientId=cid)[4]
        assert z2[0] > z0[0] + 0.02
    finally:
        p.disconnect(cid)


def test_dinosaur_description():
    r = robots.get_robot("dinosaur")
    assert r.servo_ids == tuple(range(1, 16)) and r.sensor_id == 100
    assert 1.2 <= r.total_mass <= 2.0
    assert all(a == 0.0 for a in r.initial_angles.values())
    assert r.servo(3).joint == "hip_left" and r.servo(4).joint == "hip_right" and r.servo(15).joint == "tail_tip"


@pytest.mark.parametrize("name", ["king-spider", "dinosaur"])
def test_descriptions_agree_with_onboard(name):
    """The simulated robot has the IDs, joint names, limits and initial pose of onboard's description."""
    description = pytest.importorskip("onboard.robot.description")
    onboard = description.load_description(name)
    r = robots.get_robot(name)
    assert onboard.servo_ids == r.servo_ids and onboard.ir_sensor_id == r.sensor_id
    initial = onboard.servo_angles(onboard.initial_dof)
    for s, o, q0 in zip(r.servos, onboard.servos, initial):
        assert (s.joint, s.min_rad, s.max_rad) == (o.joint, pytest.approx(o.min_rad), pytest.approx(o.max_rad))
        assert s.initial_rad == pytest.approx(q0)


# ------------------------------------------------------------------------------------------
# the world at power-on
# ------------------------------------------------------------------------------------------

def test_power_on_state(spider):
    spider.reset()
    r = spider.robot
    assert spider.sim_time == 0.0 and not spider.fallen()
    pos, orn = spider.base_pose()
    assert pos[2] > 0.08 and spider.tilt() < 2 * DEG  # standing on the floor at zero angles
    assert spider.distance_to_wall() == pytest.approx(0.4, abs=0.005)
    for s in r.servos:
        t = spider.tables[s.dxl_id]
        assert t.value("torque_enable") == 0
        assert (t.value("cw_angle_limit"), t.value("ccw_angle_limit")) == (s.cw_limit_raw, s.ccw_limit_raw)
        assert t.value("goal_position") == r.raw_from_rad(s.dxl_id, s.initial_rad)
        assert abs(present(spider, s.dxl_id) - s.initial_rad) < 2 * DEG
        assert t.value("present_temperature") == 30 and getattr(t, "alarms", 0) == 0
        assert 105 <= t.value("present_voltage") <= 111
    assert set(spider.tables) == set(range(1, 19)) | {100}


# ------------------------------------------------------------------------------------------
# AX-12 model
# ------------------------------------------------------------------------------------------

def test_goal_positions_drive_the_joints_on_the_stand(stand):
    stand.reset()
    enable_all(stand)
    goals = {3: 40 * DEG, 4: -40 * DEG, 9: 30 * DEG, 10: -30 * DEG, 15: -45 * DEG, 16: 45 * DEG,
             7: 20 * DEG, 13: 30 * DEG, 6: 60 * DEG, 18: -70 * DEG}
    for dxl_id, goal in goals.items():
        set_goal(stand, dxl_id, goal)
    stand.step(1.0)
    for dxl_id, goal in goals.items():
        assert present(stand, dxl_id) == pytest.approx(goal, abs=1.5 * DEG), dxl_id
        assert stand.joint_angles()[dxl_id] == pytest.approx(goal, abs=1.5 * DEG), dxl_id
    # a goal beyond the angle limits is clamped into them (ID 1: −45°..−20°)
    set_goal(stand, 1, 0.0)
    stand.step(0.5)
    assert present(stand, 1) == pytest.approx(-20 * DEG, abs=1.5 * DEG)
    set_goal(stand, 1, -80 * DEG)
    stand.step(0.5)
    assert present(stand, 1) == pytest.approx(-45 * DEG, abs=1.5 * DEG)


def test_goal_positions_move_the_standing_robot(spider):
    spider.reset()
    enable_all(spider)
    spider.step(0.3)
    z0 = spider.base_pose()[0][2]
    goals = {}
    for leg, (yaw, pitch, knee, side) in LEGS.items():  # femurs 12° down, tibias kept vertical: the body rises
        goals[pitch] = side * -12 * DEG
        goals[knee] = side * 12 * DEG
    for dxl_id, goal in goals.items():
        set_goal(spider, dxl_id, goal)
    spider.step(1.0)
    for dxl_id, goal in goals.items():
        assert present(spider, dxl_id) == pytest.approx(goal, abs=3.5 * DEG), dxl_id
    assert spider.base_pose()[0][2] > z0 + 0.01
    assert not spider.fallen()


def test_torque_off_is_limp(stand, spider):
    stand.reset()
    enable_all(stand)
    set_goal(stand, 9, 40 * DEG)  # lift the middle left leg
    set_goal(stand, 10, -40 * DEG)  # and the middle right one
    stand.step(0.6)
    assert present(stand, 9) == pytest.approx(40 * DEG, abs=1.5 * DEG)
    stand.tables[9].set_value("torque_enable", 0)
    stand.step(0.6)
    assert present(stand, 9) < 0.0  # the limp leg fell under its weight
    assert present(stand, 10) == pytest.approx(-40 * DEG, abs=1.5 * DEG)  # the other one still holds
    assert stand.tables[9].value("present_load") & 0x3FF == 0 and stand.tables[9].value("moving") == 0
    # a robot left at power-on (torque off) collapses onto its belly, which is no fall for a spider
    spider.reset()
    spider.step(1.0)
    assert spider.base_pose()[0][2] < 0.06 and not spider.fallen()  # standing: 0.10
    assert p.getContactPoints(spider.body, spider.floor, linkIndexA=-1, physicsClientId=spider.client)


def test_moving_speed_limits_the_joint_speed(stand):
    for speed_units in (100, 300):
        stand.reset()
        enable_all(stand)
        stand.tables[3].set_value("moving_speed", speed_units)
        set_goal(stand, 3, 80 * DEG)  # middle left hip yaw, 0 → 80°
        samples, speeds = [], []
        for _ in range(int(80 * DEG / (speed_units * SPEED_UNIT) / 0.02) + 20):
            stand.step(0.02)
            samples.append((stand.sim_time, present(stand, 3)))
            speeds.append(signed(stand.tables[3].value("present_speed")))
        times, angles = np.array(samples).T
        mid = (angles > 20 * DEG) & (angles < 60 * DEG)
        measured = np.polyfit(times[mid], angles[mid], 1)[0]
        expected = speed_units * 0.111 * 2 * math.pi / 60
        assert measured == pytest.approx(expected, rel=0.05)
        assert np.median(np.array(speeds)[mid]) == pytest.approx(speed_units, rel=0.05)
        assert angles[-1] == pytest.approx(80 * DEG, abs=1.5 * DEG)
    # moving_speed 0: no limit, the no-load speed of the data sheet (59 rpm at 12 V), far faster
    stand.reset()
    enable_all(stand)
    set_goal(stand, 3, 80 * DEG)
    stand.step(0.35)
    assert present(stand, 3) == pytest.approx(80 * DEG, abs=1.5 * DEG)
    assert OMEGA_MAX == pytest.approx(59 * 2 * math.pi / 60)


def test_the_torque_falls_with_the_speed_as_a_dc_motor():
    """Back-EMF: with the goal far in the + direction, the force limit is the duty's torque τ_s·d
    at rest, when pushed backwards and up to a fifth of the no-load speed, then falls linearly to
    none at the no-load speed."""
    table = ax12(1)
    table.set_value("torque_enable", 1)
    table.set_value("goal_position", 1000)
    bank = AX12Bank([table])
    for d in (1.0, 512 / 1023):
        table.set_value("torque_limit", round(d * 1023))
        for speed, torque in ((0.0, 1.5 * d), (-0.5 * OMEGA_MAX, 1.5 * d), (0.2 * OMEGA_MAX, 1.5 * d),
                              (0.6 * OMEGA_MAX, 0.75 * d), (OMEGA_MAX, 0.0), (1.2 * OMEGA_MAX, 0.0)):
            targets, forces = bank.update(np.zeros(1), np.array([speed]), np.zeros(1), 0.0)
            assert targets[0] == pytest.approx(OMEGA_MAX) and forces[0] == pytest.approx(torque, abs=1e-9), (d, speed)



def test_wheel_mode(stand):
    stand.reset()
    enable_all(stand)
    t = stand.tables[3]
    t.set_value("cw_angle_limit", 0)
    t.set_value("ccw_angle_limit", 0)  # endless turn: moving_speed is the duty, bit 10 the direction
    t.set_value("moving_speed", 200)
    stand.step(0.1)
    a0 = stand.joint_angles()[3]
    stand.step(0.2)
    assert (stand.joint_angles()[3] - a0) / 0.2 == pytest.approx(200 / 1023 * OMEGA_MAX, rel=0.05)
    assert t.value("present_speed") == pytest.approx(200 * OMEGA_MAX / (1023 * SPEED_UNIT), rel=0.05)


def test_present_speed_and_load_directions(stand):
    stand.reset()
    enable_all(stand)
    set_goal(stand, 3, -60 * DEG)  # CW: decreasing raw position
    stand.step(0.05)
    assert stand.tables[3].value("present_speed") & 0x400 and stand.tables[3].value("moving") == 1
    stand.step(1.0)
    assert stand.tables[3].value("moving") == 0
    # a lifted left leg: gravity pulls the foot down (negative hip pitch), the servo pushes CCW
    set_goal(stand, 9, 30 * DEG)
    stand.step(0.8)
    load = stand.tables[9].value("present_load")
    assert not load & 0x400 and 20 < load & 0x3FF < 300
    assert 100 <= stand.tables[9].value("present_voltage") <= 111


def test_overheat_injection_raises_the_alarm_and_shuts_down(stand):
    stand.reset()
    enable_all(stand)
    t = stand.tables[9]
    limit = t.value("highest_limit_temperature")
    stand.inject_overheat(9)
    temps = []
    for _ in range(40):
        stand.step(0.25)
        temps.append(t.value("present_temperature"))
        if t.alarms & ERR_OVERHEAT:
            break
    assert temps[-1] > limit and stand.sim_time < 10.0  # crossed within seconds
    assert all(b >= a for a, b in zip(temps, temps[1:]))
    assert t.alarms & ERR_OVERHEAT and t.value("torque_limit") == 0  # alarm shutdown (address 18 = 36)
    assert stand.tables[10].alarms == 0 and stand.tables[10].value("torque_limit") == 1023
    stand.step(0.2)
    t.set_value("torque_limit", 1023)  # still too hot: the shutdown comes back at once
    stand.step(0.01)
    assert t.value("torque_limit") == 0
    stand.inject_overheat(9, False)
    stand.step(0.5)
    assert t.value("torque_limit") == 0  # stays 0 until written again
    stand.reset()
    assert t.value("present_temperature") == 30 and t.alarms == 0


def test_overload_injection_and_real_overload(stand):
    stand.reset()
    enable_all(stand)
    t = stand.tables[4]
    stand.inject_overload(4)
    stand.step(0.02)
    assert t.alarms & ERR_OVERLOAD and t.value("torque_limit") == 0
    stand.inject_overload(4, False)
    stand.step(0.5)
    assert t.alarms & ERR_OVERLOAD  # latched
    t.set_value("torque_limit", 1023)  # the user re-arms the servo
    stand.step(0.02)
    assert not t.alarms & ERR_OVERLOAD and t.value("torque_limit") == 1023
    # with alarm_shutdown cleared the alarm is reported but the torque stays
    t = stand.tables[11]
    t.set_value("alarm_shutdown", 0)
    stand.inject_overload(11)
    stand.step(0.1)
    assert t.alarms & ERR_OVERLOAD and t.value("torque_limit") == 1023
    stand.inject_overload(11, False)
    stand.reset()
    assert t.alarms == 0 and t.value("alarm_shutdown") == 36


def test_a_servo_at_its_torque_limit_for_a_second_overloads(stand):
    stand.reset()
    enable_all(stand)
    stand.step(0.3)
    t = stand.tables[9]  # the middle left hip pitch, its CW limit opened: the goal lies beyond the bracket's stop
    t.set_value("torque_limit", 100)
    t.set_value("cw_angle_limit", 0)
    t.set_value("goal_position", 0)
    stand.step(0.8)
    assert not t.alarms & ERR_OVERLOAD and t.value("torque_limit") == 100
    assert t.value("present_load") & 0x3FF == pytest.approx(100, abs=2)  # saturated: pressing on the stop
    stand.step(0.5)
    assert t.alarms & ERR_OVERLOAD and t.value("torque_limit") == 0
    assert stand.tables[11].alarms == 0


# ------------------------------------------------------------------------------------------
# AX-S1 model
# ------------------------------------------------------------------------------------------

def test_ir_curve():
    assert ir_value(0.03) == 255 and ir_value(0.05) == pytest.approx(255, abs=0.5)
    assert ir_value(0.6) == pytest.approx(0, abs=0.5) and ir_value(1.0) == 0
    d = np.linspace(0.05, 0.6, 50)
    values = [ir_value(x) for x in d]
    assert all(a > b for a, b in zip(values, values[1:]))
    assert ir_distance(ir_value(0.25)) == pytest.approx(0.25)
    # onboard's inverse calibration d[dm] = a/(b + raw) inverts the simulator's curve
    cal = robots.IR_CALIBRATION
    assert cal["a"] / (cal["b"] + ir_value(0.3)) == pytest.approx(3.0, rel=1e-3)


def test_ir_reading_at_the_start_and_with_wall_gain():
    readings = {}
    for gain in (1.0, 2.0):
        with BioloidWorld("king-spider", wall_gain=gain, seed=3) as world:
            hold_pose(world)  # standing still: a limp robot sinks and tilts the ray
            world.step(0.3)
            values = []
            for _ in range(50):
                world.step(0.01)
                values.append(world.tables[100].value("ir_center"))
            readings[gain] = np.mean(values)
            assert np.mean(values) == pytest.approx(ir_value(world.distance_to_wall(), gain), abs=1.5)
            assert np.std(values) > 0.5  # noisy
            t = world.tables[100]
            assert t.value("light_center") < 200 and t.value("ir_left") < t.value("ir_center") + 6
            t.set_value("obstacle_detected_compare", 5)
            world.step(0.02)
            assert t.value("obstacle_detection_flag") & 0b010
    assert readings[2.0] == pytest.approx(2 * readings[1.0], rel=0.25)


def test_ir_saturates_steadily_closer_than_5_cm():
    """The noise is before the converter: a saturated AX-S1 reads 255 every time, not 253-255
    (ir-calibrate refuses a distance by its readings at 255)."""
    with BioloidWorld("king-spider", seed=5) as world:
        hold_pose(world)
        world.step(0.3)
        world.set_wall_distance(0.03)
        values = []
        for _ in range(100):
            world.step(0.01)
            values.append(world.tables[100].value("ir_center"))
        assert set(values) == {255}
        world.set_wall_distance(0.052)  # just beyond: ir_value 245, within noise of 255 at times
        values = []
        for _ in range(100):
            world.step(0.01)
            values.append(world.tables[100].value("ir_center"))
        assert 240 < np.mean(values) < 252 and max(values) < 255


# ------------------------------------------------------------------------------------------
# walking to the wall, standing and falling
# ------------------------------------------------------------------------------------------

def tripod_goals(t: float, amp: float = 12.0, lift: float = 25.0) -> dict[int, float]:
    """A hand-written tripod gait at 1 Hz: each tripod swings (lifted) for half a cycle and pushes
    back on the ground for the other half. Left legs swing forward with negative hip yaw."""
    goals = {}
    for group, offset in ((TRIPOD_A, 0.0), (TRIPOD_B, 0.5)):
        x = (t + offset) % 1.0
        s = (x if x < 0.5 else x - 0.5) / 0.5
        swing, up = (-math.cos(math.pi * s), math.sin(math.pi * s)) if x < 0.5 else (math.cos(math.pi * s), 0.0)
        for leg in group:
            yaw, pitch, knee, side = LEGS[leg]
            centre = -32.5 if leg in ("FL", "FR") else 0.0  # front legs stay within their 20°–45° limits
            goals[yaw] = side * (centre - amp * swing) * DEG
            goals[pitch] = side * lift * up * DEG
            goals[knee] = 0.0
    return goals


def walk(world: BioloidWorld, seconds: float, period: float = 0.02) -> tuple[list, list]:
    initial = world.robot.initial_angles
    enable_all(world)
    irs, dists = [], []
    for k in range(int(round(seconds / period))):
        t = k * period
        ramp = min(1.0, t / 0.5)  # blend in from the initial pose
        for dxl_id, goal in tripod_goals(t).items():
            set_goal(world, dxl_id, initial[dxl_id] + ramp * (goal - initial[dxl_id]))
        world.step(period)
        irs.append(world.tables[100].value("ir_center"))
        dists.append(world.distance_to_wall())
    return irs, dists


def test_a_standing_spider_stays_where_it_stands():
    """Six loaded feet must not chatter the robot along the floor. With 10 solver iterations
    this pose (limp for 0.1 s, then the torque on and the legs straightened) crept 43 mm
    backwards in 5 s."""
    with BioloidWorld("king-spider") as world:
        world.step(0.1)
        hold_pose(world)
        world.carry_to_start()
        x0 = world.sensor_pose()[0][0]
        world.step(5.0)
        assert abs(world.sensor_pose()[0][0] - x0) < 0.003


@pytest.mark.parametrize("q1_deg", [-60, 60])
def test_middle_and_rear_legs_swung_together_keep_the_spider_level(spider, q1_deg):
    """q1 swings the four middle and rear legs together (SPEC §4): slowly, so this is statics.
    Their feet stay on both sides of the centre of mass, so the body stays level; with a short
    body and sideways rear legs, 45° forward already sat the robot back on its rear edge."""
    spider.reset()
    enable_all(spider)
    for dxl_id, (dof, sign) in KS_COUPLING.items():
        if dof == 1:
            spider.tables[dxl_id].set_value("moving_speed", 100)  # 11 rpm
            set_goal(spider, dxl_id, sign * q1_deg * DEG)
    spider.step(2.5)
    assert present(spider, 3) == pytest.approx(q1_deg * DEG, abs=5 * DEG)
    assert spider.tilt() < 10 * DEG


def test_tripod_gait_walks_to_the_wall(spider):
    spider.reset()
    d0 = spider.distance_to_wall()
    irs, dists = walk(spider, 3.5)
    assert not spider.fallen()
    assert d0 - dists[-1] > 0.15  # ≈ 7 cm/s
    assert abs(spider.base_pose()[0][1]) < 0.05  # roughly straight
    third = len(irs) // 3
    assert np.mean(irs[-third:]) > np.mean(irs[:third]) + 15
    assert spearman(np.arange(len(irs)), irs) > 0.7
    assert spearman(dists, irs) < -0.7


def test_dinosaur_stands_and_falls():
    with BioloidWorld("dinosaur") as dino:
        hold_pose(dino)
        z0 = dino.base_pose()[0][2]
        for _ in range(6):
            dino.step(0.5)
            assert not dino.fallen()
        assert dino.base_pose()[0][2] == pytest.approx(z0, abs=0.01) and dino.tilt() < 10 * DEG
        enable_all(dino, 0)  # torque off: the knees buckle
        dino.step(1.5)
        assert dino.fallen()
        dino.reset()
        hold_pose(dino)
        dino.step(0.5)
        assert not dino.fallen()
        dino.push((0.0, 15.0, 0.0), 0.2)  # a shove from the right
        dino.step(1.5)
        assert dino.fallen()


# ------------------------------------------------------------------------------------------
# determinism, threads, speed
# ------------------------------------------------------------------------------------------

def _replay(world: BioloidWorld) -> tuple[list[int], np.ndarray, list[int]]:
    walk(world, 1.0)
    return ([world.tables[i].value("present_position") for i in world.robot.servo_ids],
            world.base_pose()[0], [world.tables[100].value(n) for n in ("ir_left", "ir_center", "ir_right")])


def test_determinism_across_fresh_worlds_and_reset():
    with BioloidWorld("king-spider", seed=7) as a, BioloidWorld("king-spider", seed=7) as b:
        ra, rb = _replay(a), _replay(b)
        assert ra[0] == rb[0] and np.array_equal(ra[1], rb[1]) and ra[2] == rb[2]
        a.reset()
        rc = _replay(a)
        assert rc[0] == ra[0] and np.array_equal(rc[1], ra[1]) and rc[2] == ra[2]


def test_tables_can_be_used_from_another_thread(stand):
    stand.reset()
    enable_all(stand)
    stop = threading.Event()
    errors = []

    def bus():
        k = 0
        try:
            while not stop.is_set():
                t = stand.tables[3 + k % 2]
                with t.lock:
                    t.set_value("goal_position", 512 + (k % 100))
                    t.value("present_position")
                k += 1
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    thread = threading.Thread(target=bus)
    thread.start()
    try:
        stand.step(0.5)
    finally:
        stop.set()
        thread.join()
    assert not errors and stand.sim_time == pytest.approx(0.5, abs=stand.physics_dt)


def test_realtime_factor_is_reported(capsys):
    with BioloidWorld("king-spider") as world:
        factor = realtime_factor(world, seconds=1.0)
        assert factor > 0 and not world.fallen()
    with capsys.disabled():
        print(f"\nKing Spider, all servos holding: {factor:.1f}× real time (physics_dt 1/240 s, 20 solver iterations)")


def test_the_tripod_gait_touches_the_wall_and_carry_puts_the_robot_back(spider):
    """The operator's part on the virtual robot: a touch is a contact with the wall, and carrying
    the robot back restores its start (in front of the wall) without a power cycle."""
    spider.reset()
    start_position, start_orientation = spider.base_pose()
    d0 = spider.distance_to_wall()
    assert not spider.touching_wall()
    walk(spider, 8.0)  # ≈ 7 cm/s: the 0.4 m to the wall take about 6 s
    assert spider.touching_wall()
    spider.tables[3].set_value("moving_speed", 100)  # a setting the carry must not reset
    raw_goals = {i: spider.tables[i].value("goal_position") for i in spider.robot.servo_ids}
    spider.carry_to_start()
    position, orientation = spider.base_pose()
    assert not spider.touching_wall()
    assert np.linalg.norm(position[:2] - start_position[:2]) < 0.01
    assert position[2] == pytest.approx(start_position[2], abs=0.01)
    assert abs(np.dot(orientation, start_orientation)) > math.cos(math.radians(3) / 2)  # within 3°
    assert spider.distance_to_wall() == pytest.approx(d0, abs=0.005)  # the sensor is back in front of the wall
    assert all(spider.tables[i].value("torque_enable") == 1 for i in spider.robot.servo_ids)
    assert spider.tables[3].value("moving_speed") == 100
    assert {i: spider.tables[i].value("goal_position") for i in spider.robot.servo_ids} == raw_goals


def test_carry_puts_a_limp_leg_back_at_its_goal():
    """The person straightens the legs: a servo that went limp (an overload shut it down) is set
    down at its goal, not where its leg dropped."""
    with BioloidWorld("king-spider", settle_time=1 / 240) as world:  # look at the pose the carry sets down
        for i in world.robot.servo_ids:
            world.tables[i].set_value("torque_enable", 1)
        world.tables[15].set_value("torque_limit", 0)  # middle left knee: limp, as after an alarm shutdown
        world.tables[15].set_value("goal_position", world.robot.raw_from_rad(15, math.radians(40)))
        world.step(0.5)
        assert abs(world.joint_angles()[15]) < math.radians(10)  # the foot stays on the floor
        world.carry_to_start()
        assert world.joint_angles()[15] == pytest.approx(math.radians(40), abs=math.radians(1))
