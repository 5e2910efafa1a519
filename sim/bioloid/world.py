"""The physical world of the virtual Bioloid: one PyBullet DIRECT client (SPEC §3.1, §4).

    world = BioloidWorld("king-spider", wall_distance=0.4)
    for dxl_id, table in world.tables.items(): ...       # the servos' and the AX-S1's tables
    world.tables[7].set_value("torque_enable", 1)
    world.step(0.1)                                      # 24 physics steps at 240 Hz
    world.distance_to_wall(), world.fallen(), world.touching_wall(), world.base_pose()
    world.carry_to_start()                               # the operator's hands between episodes

Scene: a flat floor (friction 1.0, restitution 0) and a wall (a static box, 3 m wide, 0.6 m
tall) whose near face is a plane ``x = const`` at ``wall_distance`` in front of the AX-S1's
face. The robot's surfaces have high friction (feet 1.0, so foot–floor contacts have 1.0;
PyBullet multiplies the two coefficients), no default link damping, inertia from the URDF.

Physics: ``physics_dt`` = 1/240 s, the sequential-impulse solver with ``solver_iterations``
(default 20) iterations, AX-12 motors as PyBullet ``VELOCITY_CONTROL`` motors driven by
:class:`~sim.bioloid.actuators.AX12Bank` (stable at this step, SPEC §3.1). Each physics step:
commands are read from the tables, motor targets are set, PyBullet steps, then every servo
table is updated (present position/speed/load/voltage/temperature/moving, alarms, alarm
shutdown). The AX-S1 table is updated every ``round(0.01/physics_dt)`` steps (≈ 8 ms at
240 Hz). Tables are touched only under their own ``lock`` and one table at a time, never
across a physics step, so the bus thread can read and write them concurrently. The world's
own methods (``step``, ``reset``, the queries, the fault switches) are serialised by a world
lock, because a PyBullet client must not be used from two threads at once.

Start and reset: :meth:`reset` (called by the constructor) rebuilds the world from scratch
(``resetSimulation`` + ``loadURDF``, so runs are bit-exact repeatable), puts the joints at the
initial pose (the nearest raw positions of the description's initial angles), lowers the
robot onto the floor and lets it settle for ``settle_time`` (0.3 s) with every servo holding
the initial pose. Then the tables are at their power-on values (like a real robot that was
just switched on): ``torque_enable`` = 0 (stepping without enabling the torque lets the robot
go limp), ``goal_position`` = the initial pose (so enabling the torque holds the pose),
``present_*`` = the settled state, the angle limits (addresses 6/8) from the description,
temperature 30 °C, no alarms; ``sim_time`` = 0. Table objects are kept across resets (the bus
holds references to them); all their fields, EEPROM included, are re-initialised.

``fallen()``: the body tilts more than the robot's ``fall_tilt_deg``, or a fall link touches
the floor, or the torso drops below a fraction of its standing height. The Dinosaur falls at
60° of tilt, with its torso, neck, head or AX-S1 on the floor, or below 60 % of its height;
the King Spider only by turning over (90°: it crawls on its belly). ``turned_over()``: the body
tilts beyond 90° (on its back or side), which the robot cannot undo by itself.

Fault injection: :meth:`inject_overheat` and :meth:`inject_overload` (see the actuator model;
the switches survive :meth:`reset`). :meth:`push` applies an external force to the body for a
while. Keyword extras beyond the agreed interface: ``solver_iterations``, ``fixed_base`` (the
robot hangs 15 cm above the floor on a stand, base fixed: for calibration and tests),
``ir_noise`` (σ of the IR/light noise) and ``settle_time``.

Speed: :func:`realtime_factor` measures simulated seconds per wall second. The King Spider
holding a pose runs at about 20–24× real time on one core of this 2-core machine
(``physics_dt`` 1/240 s, 20 solver iterations). 10 iterations are 9 % faster, but with them
the six loaded feet of a standing King Spider chatter, and the robot crept backwards by up
to 45 mm in 5 s. At 1/120 s the velocity servos chatter and the Dinosaur does not stand, so 1/240 s is the
default.
"""
from __future__ import annotations

import functools
import math
import threading
import time

import numpy as np
import pybullet as p

from sim.bioloid.actuators import AX12Bank, AXS1Sensor
from sim.bioloid.controltable import ControlTable, ax12, axs1
from sim.bioloid.robots import RobotModel, get_robot, raw_from_rad, rad_from_raw

GRAVITY = 9.81
FLOOR_GAIN = 0.3  # IR gain of the floor
ROBOT_GAIN = 0.5  # IR gain of the robot's own parts
SENSOR_PERIOD = 0.01  # s
WALL_HALF_EXTENTS = (0.025, 1.5, 0.3)  # m: 5 cm thick, 3 m wide, 0.6 m tall


def _locked(method):
    """Run a method under the world's lock: PyBullet clients are not thread-safe, so a query from
    another thread (a console's status line) waits for the current ``step`` call to end."""
    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        with self._world_lock:
            return method(self, *args, **kwargs)
    return wrapper


class BioloidWorld:
    """A King Spider or Dinosaur on a floor in front of a wall (see the module docstring)."""

    def __init__(self, robot: str = "king-spider", *, wall_distance: float = 0.4, physics_dt: float = 1 / 240,
                 wall_gain: float = 1.0, seed: int = 0, solver_iterations: int = 20, fixed_base: bool = False,
                 ir_noise: float = 2.0, settle_time: float = 0.3) -> None:
        if not physics_dt > 0:
            raise ValueError(f"physics_dt must be > 0, got {physics_dt}")
        self.robot: RobotModel = get_robot(robot)
        self.wall_distance = float(wall_distance)
        self.physics_dt = float(physics_dt)
        self.wall_gain = float(wall_gain)
        self.seed = int(seed)
        self.solver_iterations = int(solver_iterations)
        self.fixed_base = bool(fixed_base)
        self.ir_noise = float(ir_noise)
        self.settle_time = float(settle_time)
        self._urdf = str(self.robot.urdf_path)
        self.tables: dict[int, ControlTable] = {i: ax12(i) for i in self.robot.servo_ids}
        self.tables[self.robot.sensor_id] = axs1(self.robot.sensor_id)
        self._servo_tables = [self.tables[i] for i in self.robot.servo_ids]
        self._index_of = {dxl_id: k for k, dxl_id in enumerate(self.robot.servo_ids)}
        self._sensor_every = max(1, round(SENSOR_PERIOD / self.physics_dt))
        self._world_lock = threading.RLock()
        self.client = p.connect(p.DIRECT)
        self._closed = False
        self.bank = AX12Bank(self._servo_tables)
        self._inject_heat = np.zeros(len(self._servo_tables), dtype=bool)
        self._inject_overload = np.zeros(len(self._servo_tables), dtype=bool)
        self.reset()

    # -- building ------------------------------------------------------------------------------------
    def _init_tables(self) -> None:
        for dxl_id, t in self.tables.items():
            with t.lock:
                for f in t.fields.values():
                    t.set_value(f.name, f.default)
                t.set_value("model_number", t.model)
                t.set_value("id", dxl_id)
        for s in self.robot.servos:
            t = self.tables[s.dxl_id]
            with t.lock:
                t.set_value("cw_angle_limit", min(s.cw_limit_raw, s.ccw_limit_raw))
                t.set_value("ccw_angle_limit", max(s.cw_limit_raw, s.ccw_limit_raw))
                t.set_value("goal_position", self._initial_raw[s.dxl_id])
                t.set_value("present_position", self._initial_raw[s.dxl_id])
                t.alarms = 0
        self.tables[self.robot.sensor_id].alarms = 0

    @_locked
    def reset(self) -> None:
        """Rebuild the world in the initial pose (bit-exact: resetSimulation + loadURDF)."""
        c = self.client
        r = self.robot
        p.resetSimulation(physicsClientId=c)
        p.setGravity(0, 0, -GRAVITY, physicsClientId=c)
        p.setPhysicsEngineParameter(fixedTimeStep=self.physics_dt, numSolverIterations=self.solver_iterations,
                                    numSubSteps=0, deterministicOverlappingPairs=1, physicsClientId=c)
        self.rng = np.random.default_rng(self.seed)
        plane = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=c)
        self.floor = p.createMultiBody(0, plane, physicsClientId=c)
        p.changeDynamics(self.floor, -1, lateralFriction=1.0, restitution=0.0, physicsClientId=c)
        flags = p.URDF_USE_INERTIA_FROM_FILE
        self.body = p.loadURDF(self._urdf, [0, 0, 0.5], flags=flags, useFixedBase=self.fixed_base,
                               physicsClientId=c)
        names = {}
        link_names = {p.getBodyInfo(self.body, physicsClientId=c)[0].decode(): -1}
        for j in range(p.getNumJoints(self.body, physicsClientId=c)):
            info = p.getJointInfo(self.body, j, physicsClientId=c)
            names[info[1].decode()] = j
            link_names[info[12].decode()] = j
        self._joints = [names[n] for n in r.joint_names]
        self._sensor_link = link_names[r.sensor_link]
        self._links = list(link_names.values())
        self._fall_links = [link_names[n] for n in r.fall_links]
        for link in link_names.values():
            foot = link in [link_names[n] for n in r.foot_links]
            p.changeDynamics(self.body, link, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0,
                             lateralFriction=1.0 if foot else 0.8, restitution=0.0, physicsClientId=c)
        # initial pose (nearest raw positions), motors off until the bank drives them
        self._initial_raw = {s.dxl_id: raw_from_rad(s.initial_rad, s.sign, s.offset) for s in r.servos}
        self._initial_q = [float(rad_from_raw(self._initial_raw[s.dxl_id], s.sign, s.offset)) for s in r.servos]
        for j, q in zip(self._joints, self._initial_q):
            p.resetJointState(self.body, j, q, 0.0, physicsClientId=c)
        p.setJointMotorControlArray(self.body, self._joints, p.VELOCITY_CONTROL, targetVelocities=[0.0] * len(self._joints),
                                    forces=[0.0] * len(self._joints), physicsClientId=c)
        # put the lowest point on the floor (or hang the robot 15 cm above it on a fixed base)
        pos, orn = p.getBasePositionAndOrientation(self.body, physicsClientId=c)
        lowest = min(p.getAABB(self.body, link, physicsClientId=c)[0][2] for link in link_names.values())
        z = pos[2] - lowest + (0.15 if self.fixed_base else 0.0005)
        if self.fixed_base:  # a fixed base cannot be moved after loading: load it again at its height
            p.removeBody(self.body, physicsClientId=c)
            self.body = p.loadURDF(self._urdf, [0, 0, z], flags=flags, useFixedBase=True, physicsClientId=c)
            for link in link_names.values():
                p.changeDynamics(self.body, link, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0,
                                 restitution=0.0, physicsClientId=c)
            for j, q in zip(self._joints, self._initial_q):
                p.resetJointState(self.body, j, q, 0.0, physicsClientId=c)
            p.setJointMotorControlArray(self.body, self._joints, p.VELOCITY_CONTROL,
                                        targetVelocities=[0.0] * len(self._joints),
                                        forces=[0.0] * len(self._joints), physicsClientId=c)
        else:
            p.resetBasePositionAndOrientation(self.body, [0, 0, z], [0, 0, 0, 1], physicsClientId=c)
        # the wall: near face at wall_distance in front of the sensor face
        sensor_x = p.getLinkState(self.body, self._sensor_link, computeForwardKinematics=True,
                                  physicsClientId=c)[4][0]
        self.wall_x = sensor_x + self.wall_distance
        box = p.createCollisionShape(p.GEOM_BOX, halfExtents=WALL_HALF_EXTENTS, physicsClientId=c)
        self.wall = p.createMultiBody(0, box, basePosition=self._wall_centre(), physicsClientId=c)
        p.changeDynamics(self.wall, -1, lateralFriction=0.8, restitution=0.0, physicsClientId=c)
        # models
        self._init_tables()
        self.bank.reset()
        self._apply_injections()
        self.sensor = AXS1Sensor(c, self.body, self._sensor_link, self.tables[r.sensor_id], self.rng,
                                 {self.wall: self.wall_gain, self.floor: FLOOR_GAIN, self.body: ROBOT_GAIN},
                                 noise=self.ir_noise)
        self._push: tuple[list[float], int] | None = None
        self._steps = 0
        self._pending_dt = 0.0
        self._read_state()
        # settle with the torque holding the initial pose, then power-on table values
        if self.settle_time > 0:
            for t in self._servo_tables:
                t.set_value("torque_enable", 1)
            self._run(max(1, round(self.settle_time / self.physics_dt)))
            for t in self._servo_tables:
                t.set_value("torque_enable", 0)
        self.bank.reset()  # power-on thermal/overload state (the tables keep the settled present values)
        self._apply_injections()
        self.rng = np.random.default_rng(self.seed)
        self.sensor.rng = self.rng
        self._steps = 0
        self._pending_dt = 0.0
        self._start_base = p.getBasePositionAndOrientation(self.body, physicsClientId=c)
        self._base_height0 = self._start_base[0][2]
        self._tau = np.zeros_like(self._tau)  # power-on: no motor torque yet
        self._publish()
        self.sensor.update(self.bank.voltage)

    # -- stepping ------------------------------------------------------------------------------------
    def _read_state(self) -> None:
        states = p.getJointStates(self.body, self._joints, physicsClientId=self.client)
        self._q = np.array([s[0] for s in states])
        self._v = np.array([s[1] for s in states])
        self._tau = np.array([s[3] for s in states])

    def _publish(self) -> tuple[list, list]:
        """Advance the servo models over the pending time, write the tables, read the commands."""
        out = self.bank.update(self._q, self._v, self._tau, self._pending_dt)
        self._pending_dt = 0.0
        return out

    def _run(self, n: int) -> None:
        c, body, joints, bank = self.client, self.body, self._joints, self.bank
        vel = p.VELOCITY_CONTROL
        dt = self.physics_dt
        every = self._sensor_every
        for _ in range(n):
            target, force = self._publish()
            p.setJointMotorControlArray(body, joints, vel, targetVelocities=target, forces=force, physicsClientId=c)
            if self._push is not None:
                force_xyz, left = self._push
                pos = p.getBasePositionAndOrientation(body, physicsClientId=c)[0]
                p.applyExternalForce(body, -1, force_xyz, pos, p.WORLD_FRAME, physicsClientId=c)
                self._push = (force_xyz, left - 1) if left > 1 else None
            p.stepSimulation(physicsClientId=c)
            self._steps += 1
            self._pending_dt = dt
            self._read_state()
            if self._steps % every == 0:
                self.sensor.update(bank.voltage)
        if n > 0:
            self._publish()  # the tables show the state after the last step

    @_locked
    def step(self, seconds: float) -> None:
        """Advance by ``round(seconds/physics_dt)`` physics steps (models and tables every step)."""
        self._check_open()
        self._run(int(round(seconds / self.physics_dt)))

    @property
    def sim_time(self) -> float:
        """Simulated seconds since the last reset (physics steps × physics_dt)."""
        return self._steps * self.physics_dt

    # -- observation -----------------------------------------------------------------------------------
    @_locked
    def base_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Body position (m) and orientation quaternion (x, y, z, w; PyBullet order)."""
        pos, orn = p.getBasePositionAndOrientation(self.body, physicsClientId=self.client)
        return np.array(pos), np.array(orn)

    @_locked
    def base_velocity(self) -> tuple[np.ndarray, np.ndarray]:
        lin, ang = p.getBaseVelocity(self.body, physicsClientId=self.client)
        return np.array(lin), np.array(ang)

    @_locked
    def sensor_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The AX-S1 face centre (m) and orientation (x, y, z, w)."""
        ls = p.getLinkState(self.body, self._sensor_link, physicsClientId=self.client)
        return np.array(ls[4]), np.array(ls[5])

    @_locked
    def distance_to_wall(self) -> float:
        """Distance (m) from the AX-S1 face centre to the wall plane (negative: through it)."""
        return float(self.wall_x - self.sensor_pose()[0][0])

    def joint_pose(self) -> tuple[list[int], list[float]]:
        """The URDF joint indices of the servos and their present angles (rad), in servo order:
        what a copy of the robot (a GUI mirror) is posed with."""
        return list(self._joints), [float(q) for q in self._q]

    def wall_position(self) -> list[float]:
        """The centre of the wall's box (m)."""
        return self._wall_centre()

    def joint_angles(self) -> dict[int, float]:
        """Present joint angle (rad) per servo ID (the physics' value, not the quantised table)."""
        return {dxl_id: float(q) for dxl_id, q in zip(self.robot.servo_ids, self._q)}

    def joint_velocities(self) -> dict[int, float]:
        return {dxl_id: float(v) for dxl_id, v in zip(self.robot.servo_ids, self._v)}

    @_locked
    def tilt(self) -> float:
        """Angle (rad) between the body's z axis and the vertical."""
        orn = p.getBasePositionAndOrientation(self.body, physicsClientId=self.client)[1]
        zz = p.getMatrixFromQuaternion(orn)[8]
        return math.acos(max(-1.0, min(1.0, zz)))

    @_locked
    def fallen(self) -> bool:
        """Body tilt above the robot's limit, a fall link on the floor, or (Dinosaur) the body too low."""
        if self.tilt() > math.radians(self.robot.fall_tilt_deg):
            return True
        c = self.client
        for link in self._fall_links:
            if p.getContactPoints(self.body, self.floor, linkIndexA=link, physicsClientId=c):
                return True
        frac = self.robot.fall_height_fraction
        if frac > 0 and not self.fixed_base:
            z = p.getBasePositionAndOrientation(self.body, physicsClientId=c)[0][2]
            if z < frac * self._base_height0:
                return True
        return False

    def turned_over(self) -> bool:
        """The body lies on its back or side: its z axis points below the horizontal, a pose the
        robot cannot get out of by itself (a problem the operator ends the episode for)."""
        return self.tilt() > math.pi / 2

    @_locked
    def touching_wall(self) -> bool:
        """Any part of the robot in contact with the wall (what the operator's "touched the wall" key means)."""
        return bool(p.getContactPoints(self.body, self.wall, physicsClientId=self.client))

    @_locked
    def carry_to_start(self) -> None:
        """What the operator does by hand between episodes: put the robot back where it started,
        facing the wall (which stays where it is), with every joint at its goal position (the
        runtime has commanded the initial pose), and let it settle for ``settle_time``. Setting
        the joints, not keeping the present angles, is the person straightening the legs: a leg
        whose servo went limp after an overload would otherwise stay where it dropped.
        Unlike :meth:`reset` the servos keep their tables, torque, temperatures and alarms, as a
        robot that is carried keeps its power; the simulated clock runs on through the settling."""
        c = self.client
        position, orientation = self._start_base
        p.resetBasePositionAndOrientation(self.body, position, orientation, physicsClientId=c)
        p.resetBaseVelocity(self.body, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], physicsClientId=c)
        for j, q in zip(self._joints, self._goal_angles()):
            p.resetJointState(self.body, j, q, 0.0, physicsClientId=c)
        # the pose may differ a little from the start's: rest the lowest point on the floor again
        lowest = min(p.getAABB(self.body, link, physicsClientId=c)[0][2] for link in self._links)
        position = [position[0], position[1], position[2] - lowest + 0.0005]
        p.resetBasePositionAndOrientation(self.body, position, orientation, physicsClientId=c)
        self._run(max(1, round(self.settle_time / self.physics_dt)))

    def _goal_angles(self) -> list[float]:
        """Each servo's goal position, clamped into its angle limits, as a joint angle (rad); a
        servo in wheel mode (both limits 0) has no goal and keeps its present angle."""
        angles = []
        for s, present in zip(self.robot.servos, self._q):
            t = self.tables[s.dxl_id]
            with t.lock:
                cw, ccw, goal = t.value("cw_angle_limit"), t.value("ccw_angle_limit"), t.value("goal_position")
            wheel = cw == ccw == 0
            angles.append(float(present) if wheel else float(rad_from_raw(min(max(goal, cw), ccw), s.sign, s.offset)))
        return angles

    def _wall_centre(self) -> list[float]:
        return [self.wall_x + WALL_HALF_EXTENTS[0], 0.0, WALL_HALF_EXTENTS[2]]

    @_locked
    def set_wall_distance(self, distance_m: float) -> None:
        """Move the wall so that its near face is ``distance_m`` in front of the AX-S1's face as it
        is now: the virtual counterpart of placing the robot at a measured distance (IR
        calibration). Moving the wall, not the robot, leaves the robot's physics undisturbed."""
        if not 0 < distance_m < 10:
            raise ValueError(f"wall distance must be in (0, 10) m, got {distance_m}")
        self._place_wall(distance_m)

    def _place_wall(self, distance_m: float) -> None:
        self.wall_distance = float(distance_m)
        self.wall_x = float(self.sensor_pose()[0][0]) + self.wall_distance
        p.resetBasePositionAndOrientation(self.wall, self._wall_centre(), [0, 0, 0, 1], physicsClientId=self.client)

    # -- disturbances and faults -------------------------------------------------------------------------
    @_locked
    def push(self, force: tuple[float, float, float], seconds: float = 0.1) -> None:
        """Apply ``force`` (N, world frame) at the body's origin during the next ``seconds``."""
        n = max(1, int(round(seconds / self.physics_dt)))
        self._push = ([float(f) for f in force], n)

    def _apply_injections(self) -> None:
        for k in range(len(self._servo_tables)):
            self.bank.set_injection(k, overheat=bool(self._inject_heat[k]), overload=bool(self._inject_overload[k]))

    def _servo_index(self, dxl_id: int) -> int:
        if dxl_id not in self._index_of:
            raise KeyError(f"{self.robot.name} has no AX-12 with ID {dxl_id}")
        return self._index_of[dxl_id]

    @_locked
    def inject_overheat(self, dxl_id: int, on: bool = True) -> None:
        """Heat servo ``dxl_id`` by an extra 10 °C/s while on (it crosses 70 °C within ~4 s)."""
        self._inject_heat[self._servo_index(dxl_id)] = bool(on)
        self._apply_injections()

    @_locked
    def inject_overload(self, dxl_id: int, on: bool = True) -> None:
        """Raise the overload alarm of servo ``dxl_id`` while on (it latches; see the actuator model)."""
        self._inject_overload[self._servo_index(dxl_id)] = bool(on)
        self._apply_injections()

    # -- lifetime --------------------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("this BioloidWorld is closed")

    @_locked
    def close(self) -> None:
        if not self._closed:
            self._closed = True
            try:
                p.disconnect(physicsClientId=self.client)
            except p.error:
                pass

    def __enter__(self) -> "BioloidWorld":
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            if not self._closed:
                self._closed = True
                p.disconnect(physicsClientId=self.client)
        except Exception:
            pass


def hold_pose(world: BioloidWorld) -> None:
    """Enable every servo's torque; the goals stay as they are (after a reset: the initial pose)."""
    for dxl_id in world.robot.servo_ids:
        world.tables[dxl_id].set_value("torque_enable", 1)


def realtime_factor(world: BioloidWorld, seconds: float = 2.0) -> float:
    """Simulated seconds per wall-clock second while every servo holds its pose.

    Enables the torque of all servos (goals unchanged), warms up for 0.1 s, then times
    ``world.step(seconds)``. Leaves the torque on.
    """
    hold_pose(world)
    world.step(0.1)
    start = time.perf_counter()
    world.step(seconds)
    return seconds / (time.perf_counter() - start)
