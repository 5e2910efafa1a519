"""AX-12 servo and AX-S1 sensor models of the virtual Bioloid (SPEC §3.1, §4).

Both models talk to the world only through :class:`~sim.bioloid.controltable.ControlTable`
objects (the very objects the emulated bus reads and writes) and are driven once per physics
step by :class:`sim.bioloid.world.BioloidWorld`.

AX-12 model (:class:`AX12Bank`: all servos of one robot)
--------------------------------------------------------
Every physics step each table is visited once, under its lock: the present values are
written and the commanded fields are copied (parsed again only when a byte changed, and then
the targets are recomputed at once). The numbers are crunched for all servos together in one
numba kernel (:func:`_servo_kernel`). Tables are accessed through their byte image ``raw`` at
the addresses their ``fields`` give (``set_value``/``value`` when a table has no ``raw``).
Per servo, with U = 0.0051133 rad per raw unit, τ_s = 1.5 Nm (stall torque) and
ω_0 = 59 rpm (the data sheet's no-load speed at 12 V, full duty; ``moving_speed`` 0):

* **Goal**: ``goal_position`` clamped into ``[cw_angle_limit, ccw_angle_limit]``;
  e = goal − q. The CCW (e > 0, raw position increasing) or CW margin and slope apply.
* **Compliance** (the AX-12's margin/slope/punch, approximated as a P controller with a
  dead band and a minimum torque):

  - dead band: inside ``|e| ≤ margin·U`` the servo holds (target speed 0) with at most
    the punch torque;
  - outside it the ramp r = (|e| − margin·U)/(slope·U), clipped to 1, gives the target
    speed ``min(r·ω_0, speed limit)`` towards the goal (a P gain of ω_0/(slope·U) =
    73 s⁻¹ at slope 32) and the torque available ``τ_s·min(punch/1023 + r, d_max)``:
    punch is the minimum torque, and the full torque is reached ``slope`` units beyond
    the margin.

  The motor is a PyBullet ``VELOCITY_CONTROL`` motor (an implicit velocity constraint,
  stable at 240 Hz, SPEC §3.1) with that target speed and a force limit ``τ_s·d`` (d the
  duty) that falls with the speed toward the goal, as a DC motor's torque does (back-EMF):
  above a = ω/ω_0 = 0.2 it is ``τ_s·d·(1 − a)/0.8``, none at the no-load speed. The
  mechanical power at full duty then peaks at 0.3·τ_s·ω_0 ≈ 2.8 W, near the exact
  ``τ_s·(1 − a)`` law's 2.3 W. (A motor whose full torque lasts up to full speed has more
  than twice that power at half speed: it made the virtual King Spider kick itself off the
  floor.) The full torque up to 0.2·ω_0 is a choice, made while the world ran 10 solver
  iterations: then the exact law also at low speed ratcheted a standing robot backwards,
  12 mm in 3 s. With the 20 iterations of today the exact law holds it too (< 1 mm in 5 s),
  but the King Spider's learning figures were measured with this one, so it stays. So an unloaded
  servo runs to its goal as a P controller, and a loaded one settles where the available
  torque equals the load: under a static load τ_L > punch it sags by
  ``margin + slope·(τ_L/τ_s − punch/1023)`` units, as compliance does on the real servo
  (e.g. 1.9° at 0.3 Nm with the defaults). A stiff servo that held every pose exactly would
  make six legs on the ground fight each other through the floor.
* **Torque limit**: d_max = min(max_torque, torque_limit)/1023 caps the torque
  (τ_max = 1.5 Nm·d_max) and, in wheel mode, the duty.
* **Speed limit**: ``moving_speed`` × 0.111 rpm (0 = no limit, i.e. ω_0 = 59 rpm; the
  register reaches 114 rpm, which a 12 V AX-12 cannot). The target speed is clipped to it,
  and the servo holds it while the torque suffices.
* **torque_enable = 0** (or a torque limit of 0): force limit 0, the joint is limp (no
  torque, no friction).
* **Wheel mode** (both angle limits 0): ``moving_speed`` bits 0–9 are the duty d and bit 10
  the direction (1 = CW): target speed d·ω_0, the force limit as above; no position loop.

Written back every physics step: ``present_position`` (nearest raw), ``present_speed``
(|ω| in 0.111 rpm units, bit 10 set for CW = decreasing position), ``present_load``
(|applied motor torque|/τ_s × 1023, bit 10 set for a CW torque; the torque PyBullet reports
is bounded by the step's force limit, as it reports a stale value for a motor of force 0),
``present_voltage`` (one
11.1 V battery with 0.05 Ω internal resistance; each servo draws 0.05 A + 1.45 A × its
load fraction), ``present_temperature`` and ``moving`` (1 while the torque is on and the
goal is more than the margin away or the present speed is non-zero; a loaded servo that
sags past its margin therefore reports 1, as it keeps correcting).

* **Temperature** (°C, first order): dT/dt = (80·L² − (T − 30))/300 s, L the load fraction:
  a servo stalled at full torque would settle 80 °C above the 30 °C ambient with a 5-minute
  time constant (≈ 3.5 min to the default 70 °C limit). :meth:`inject_overheat` adds
  10 °C/s: the limit is crossed about 4 s later.
* **Alarms** (``table.alarms``: status error bits, the agreed interface): overheat (4)
  while T > ``highest_limit_temperature``; overload (32) once the servo has been at its
  torque limit (full duty and |torque| ≥ 95 % of τ_max) for more than 1 s, or while
  overload injection is on; it latches until the user writes a non-zero ``torque_limit``
  after the shutdown. Input voltage (1) while the voltage is outside the EEPROM limits.
* **Alarm shutdown**: when an active alarm bit is also set in ``alarm_shutdown`` (address
  18, default 36 = overheat | overload), ``torque_limit`` is set to 0 (the servo goes limp)
  and stays 0 until the user writes it again; a write while the alarm is still active is
  undone at the next physics step.

AX-S1 model (:class:`AXS1Sensor`)
---------------------------------
Three rays (``rayTestBatch``) from the centre of the sensor face, 1 m long, at +30° (left),
0° (centre) and −30° (right) about the sensor's z axis. For a hit at distance d (m) on a
surface of gain g: ``ir = g·(13.909/d − 23.18)`` (255 at 5 cm, 0 at 60 cm for g = 1; onboard's
"inverse" calibration d[dm] = a/(b + raw) with a = 139.09, b = 23.18 inverts it exactly),
plus N(0, σ²) noise (σ = 2 by default) from the world's seeded RNG, rounded and clipped to
0..255; no hit reads 0 + noise. Surface gains: the wall ``wall_gain`` (default 1), the
floor 0.3, the robot's own parts 0.5. Light (29–31): an ambient 200 lowered by up to 60 %
by a close surface in that direction, plus noise. ``obstacle_detection_flag`` (32): bit 0
left, bit 1 centre, bit 2 right, set while that IR value exceeds
``obstacle_detected_compare`` (52); ``luminosity_detection_flag`` (33) likewise with
``light_detected_compare`` (53). ``present_voltage`` follows the battery.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet as p

from sim.bioloid.controltable import ERR_OVERHEAT, ERR_OVERLOAD, ERR_VOLTAGE, ControlTable

try:
    from numba import njit as _njit

    def _jit(fn):
        return _njit(cache=True)(fn)
except ImportError:  # pragma: no cover - numba is a project dependency; plain Python still works
    def _jit(fn):
        return fn

U = 0.0051133  # rad per raw position unit
TAU_STALL = 1.5  # Nm, AX-12 stall torque
OMEGA_MAX = 59.0 * 2 * math.pi / 60  # rad/s: the data sheet's no-load speed at 12 V (moving_speed 0)
BACK_EMF_FROM = 0.2  # fraction of OMEGA_MAX below which a servo keeps its full torque
SPEED_UNIT = 0.111 * 2 * math.pi / 60  # rad/s per moving/present speed unit
LOAD_UNIT = TAU_STALL / 1023.0  # Nm per present_load unit
AMBIENT_C = 30.0
THERMAL_TAU_S = 300.0
THERMAL_RISE_FULL_LOAD_C = 80.0
INJECTED_HEAT_C_PER_S = 10.0
OVERLOAD_SATURATION_S = 1.0
BATTERY_V = 11.1
BATTERY_R_OHM = 0.05
SERVO_IDLE_A, SERVO_STALL_A = 0.05, 1.45

_CMD_FIELDS = ("cw_angle_limit", "ccw_angle_limit", "highest_limit_temperature", "lowest_limit_voltage",
               "highest_limit_voltage", "max_torque", "alarm_shutdown", "torque_enable", "cw_compliance_margin",
               "ccw_compliance_margin", "cw_compliance_slope", "ccw_compliance_slope", "goal_position",
               "moving_speed", "torque_limit", "punch")

def signed(raw: int) -> int:
    """An AX speed/load register as a signed magnitude (bit 10 set = CW = negative)."""
    magnitude = int(raw) & 0x3FF
    return -magnitude if int(raw) & 0x400 else magnitude


# rows of the parameter matrix P (parsed commands), the state matrix S and the output matrix O
(P_GOAL_RAD, P_GOAL_RAW, P_M_CCW, P_M_CW, P_S_CCW, P_S_CW, P_MR_CCW, P_MR_CW, P_PUNCH, P_DUTY_MAX, P_VMAX,
 P_ENABLE, P_WHEEL, P_WHEEL_DUTY, P_TEMP_LIMIT, P_VOLT_LO, P_VOLT_HI, P_SHUTDOWN) = range(18)
N_P = 18
S_TEMP, S_SAT, S_LATCH, S_INJ_HEAT, S_INJ_OVL, S_DUTY, S_APPLIED = range(7)
N_S = 7
O_TARGET, O_FORCE, O_MOVING, O_ALARMS, O_ACTIVE = range(5)
N_O = 5


@_jit
def _servo_kernel(q, v, tau, dt, P, S, O, block):
    """One physics step of every AX-12 (see the module docstring); returns the battery voltage.

    Integrates the thermal and overload state over ``dt`` (the step just simulated, with its
    applied torques ``tau``, which are clipped in place to that step's force limits), fills the present-value bytes (``block``: position, speed, load,
    voltage, temperature per servo), ``moving``, the alarm bits and whether an alarm asks for a
    shutdown, then the target velocities and force limits for the next step.
    """
    n = q.shape[0]
    if dt > 0.0:  # a step was simulated with the duty computed last time
        for i in range(n):
            S[S_APPLIED, i] = S[S_DUTY, i]
    # the motor torque of that step, bounded by its force limit (PyBullet reports a stale torque for
    # a motor with force 0)
    for i in range(n):
        bound = 1.5 * S[S_APPLIED, i]
        if tau[i] > bound:
            tau[i] = bound
        elif tau[i] < -bound:
            tau[i] = -bound
    total_load = 0.0
    for i in range(n):
        load = abs(tau[i]) / 1.5
        if load > 1.0:
            load = 1.0
        total_load += load
    voltage = 11.1 - 0.05 * (n * 0.05 + 1.45 * total_load)
    volt_raw = int(round(voltage * 10.0))
    if volt_raw < 0:
        volt_raw = 0
    if volt_raw > 255:
        volt_raw = 255
    for i in range(n):
        load = abs(tau[i]) / 1.5
        if load > 1.0:
            load = 1.0
        tau_max = 1.5 * P[P_DUTY_MAX, i]
        if dt > 0.0:
            heat = 80.0 * load * load - (S[S_TEMP, i] - 30.0)
            S[S_TEMP, i] += dt * (heat / 300.0 + 10.0 * S[S_INJ_HEAT, i])
            if tau_max > 0.0 and S[S_DUTY, i] >= P[P_DUTY_MAX, i] and abs(tau[i]) >= 0.95 * tau_max:
                S[S_SAT, i] += dt
            else:
                S[S_SAT, i] = 0.0
            if S[S_SAT, i] > 1.0:
                S[S_LATCH, i] = 1.0
        if S[S_INJ_OVL, i] > 0.0:
            S[S_LATCH, i] = 1.0
        alarms = 0
        if S[S_TEMP, i] > P[P_TEMP_LIMIT, i]:
            alarms |= 4
        if S[S_LATCH, i] > 0.0:
            alarms |= 32
        if volt_raw < P[P_VOLT_LO, i] or volt_raw > P[P_VOLT_HI, i]:
            alarms |= 1
        O[O_ALARMS, i] = alarms
        O[O_ACTIVE, i] = 1.0 if (alarms & int(P[P_SHUTDOWN, i])) != 0 else 0.0
        # present values
        pos = int(round(q[i] / 0.0051133 + 512.0))
        if pos < 0:
            pos = 0
        if pos > 1023:
            pos = 1023
        sp = int(round(abs(v[i]) / 0.011623892818282235))
        if sp > 1023:
            sp = 1023
        spd = sp | 1024 if (v[i] < 0.0 and sp > 0) else sp
        ld = int(round(abs(tau[i]) / (1.5 / 1023.0)))
        if ld > 1023:
            ld = 1023
        ldv = ld | 1024 if (tau[i] < 0.0 and ld > 0) else ld
        temp = int(round(S[S_TEMP, i]))
        if temp < 0:
            temp = 0
        if temp > 255:
            temp = 255
        block[i, 0] = pos & 255
        block[i, 1] = pos >> 8
        block[i, 2] = spd & 255
        block[i, 3] = spd >> 8
        block[i, 4] = ldv & 255
        block[i, 5] = ldv >> 8
        block[i, 6] = volt_raw
        block[i, 7] = temp
        goal_raw = P[P_GOAL_RAW, i]
        margin_raw = P[P_MR_CCW, i] if goal_raw >= pos else P[P_MR_CW, i]
        enabled = P[P_ENABLE, i] > 0.0
        O[O_MOVING, i] = 1.0 if enabled and (abs(goal_raw - pos) > margin_raw or sp > 0) else 0.0
        # control for the next step
        dmax = P[P_DUTY_MAX, i]
        if P[P_WHEEL, i] > 0.0:
            wd = P[P_WHEEL_DUTY, i]
            d = abs(wd)
            if d > dmax:
                d = dmax
            duty = d
            sgn = 1.0 if wd >= 0.0 else -1.0
            O[O_TARGET, i] = d * OMEGA_MAX * sgn
        else:
            e = P[P_GOAL_RAD, i] - q[i]
            if e >= 0.0:
                excess = e - P[P_M_CCW, i]
                slope = P[P_S_CCW, i]
                sgn = 1.0
            else:
                excess = -e - P[P_M_CW, i]
                slope = P[P_S_CW, i]
                sgn = -1.0
            ramp = 0.0
            if excess > 0.0:
                ramp = excess / slope
                if ramp > 1.0:
                    ramp = 1.0
            punch = P[P_PUNCH, i]
            if punch > dmax:
                punch = dmax
            duty = punch + ramp
            if duty > dmax:
                duty = dmax
            speed = ramp * OMEGA_MAX
            if speed > P[P_VMAX, i]:
                speed = P[P_VMAX, i]
            O[O_TARGET, i] = sgn * speed
        S[S_DUTY, i] = duty
        # back-EMF: above a fifth of the no-load speed toward the goal, the torque falls to none at it
        along = sgn * v[i] / OMEGA_MAX
        force = duty
        if along > BACK_EMF_FROM:
            force = duty * (1.0 - along) / (1.0 - BACK_EMF_FROM) if along < 1.0 else 0.0
        O[O_FORCE, i] = force * 1.5
    return voltage


class AX12Bank:
    """The AX-12 servos of one robot (the model is in the module docstring).

    ``tables`` are in the order of the joints. Before each physics step call :meth:`update`
    with the joint state and the time simulated since the last call; it returns the target
    velocities and force limits for ``setJointMotorControlArray(..., VELOCITY_CONTROL)``.
    Fault injection: :meth:`set_injection`.
    """

    def __init__(self, tables: list[ControlTable]) -> None:
        self.tables = list(tables)
        self.n = len(self.tables)
        t0 = self.tables[0]
        self._addr = {name: (t0.fields[name].address, t0.fields[name].size) for name in _CMD_FIELDS}
        pp = t0.fields["present_position"].address
        contiguous = [t0.fields[nm].address for nm in ("present_position", "present_speed", "present_load",
                                                       "present_voltage", "present_temperature")] == \
            [pp, pp + 2, pp + 4, pp + 6, pp + 7]
        # fast path: slices of the tables' byte images (addresses taken from the tables' fields)
        self._fast = contiguous and all(isinstance(getattr(t, "raw", None), bytearray) for t in self.tables)
        self._pp = pp
        self._moving_addr = t0.fields["moving"].address
        # the snapshot covers the command fields only, in two byte ranges around the present values
        # that the physics writes (36..46 on an AX-12)
        below = [(a, a + size) for a, size in self._addr.values() if a < pp]
        above = [(a, a + size) for a, size in self._addr.values() if a >= pp]
        self._ranges = [(min(a for a, _ in below), max(b for _, b in below))]
        self._ranges.append((min(a for a, _ in above), max(b for _, b in above)) if above else (0, 0))
        base, offsets = 0, {}
        for a0, a1 in self._ranges:
            for name, (a, size) in self._addr.items():
                if a0 <= a < a1:
                    offsets[name] = base + a - a0
            base += a1 - a0
        self._offsets = offsets
        self.P = np.zeros((N_P, self.n))
        self.S = np.zeros((N_S, self.n))
        self.O = np.zeros((N_O, self.n))
        self.block = np.zeros((self.n, 8), dtype=np.uint8)
        self.reset()

    # -- state ---------------------------------------------------------------------------------
    def reset(self) -> None:
        self.S[:] = 0.0
        self.S[S_TEMP] = AMBIENT_C
        self.O[:] = 0.0
        self.shut = [False] * self.n
        self._last_alarms_arr = np.full(self.n, -1.0)  # forces the first write of table.alarms
        self._shut_arr = np.zeros(self.n, dtype=bool)
        self.voltage = BATTERY_V
        self._snapshot: bytes | None = None
        self.read_commands()

    @property
    def temperature(self) -> np.ndarray:
        return self.S[S_TEMP]

    @property
    def alarms(self) -> np.ndarray:
        return self.O[O_ALARMS].astype(np.int64)

    def set_injection(self, index: int, overheat: bool | None = None, overload: bool | None = None) -> None:
        if overheat is not None:
            self.S[S_INJ_HEAT, index] = float(overheat)
        if overload is not None:
            self.S[S_INJ_OVL, index] = float(overload)

    # -- commands --------------------------------------------------------------------------------
    def _snap(self, t: ControlTable) -> bytes:
        """The command bytes of one table (its lock held)."""
        if self._fast:
            raw = t.raw
            return b"".join(raw[r0:r1] for r0, r1 in self._ranges)
        return b"".join(t.value(nm).to_bytes(self._addr[nm][1], "little") for nm in _CMD_FIELDS)

    def read_commands(self) -> None:
        """Snapshot the commanded fields (each table under its lock) and parse them when changed."""
        chunks = []
        for t in self.tables:
            with t.lock:
                chunks.append(self._snap(t))
        self._parse(b"".join(chunks))

    def _parse(self, snap: bytes) -> bool:
        if snap == self._snapshot:
            return False
        self._snapshot = snap
        arr = np.frombuffer(snap, dtype=np.uint8).reshape(self.n, -1).astype(np.int64)
        cmd = {}
        off = 0
        for name in _CMD_FIELDS:
            addr, size = self._addr[name]
            at = self._offsets[name] if self._fast else off
            cmd[name] = arr[:, at] if size == 1 else arr[:, at] | (arr[:, at + 1] << 8)
            off += size
        cw, ccw = cmd["cw_angle_limit"], cmd["ccw_angle_limit"]
        goal_raw = np.clip(cmd["goal_position"], np.minimum(cw, ccw), np.maximum(cw, ccw))
        enable = (cmd["torque_enable"] & 1).astype(np.float64)
        P = self.P
        P[P_GOAL_RAW] = goal_raw
        P[P_GOAL_RAD] = (goal_raw - 512) * U
        P[P_M_CCW] = cmd["ccw_compliance_margin"] * U
        P[P_M_CW] = cmd["cw_compliance_margin"] * U
        P[P_S_CCW] = np.maximum(cmd["ccw_compliance_slope"], 1) * U
        P[P_S_CW] = np.maximum(cmd["cw_compliance_slope"], 1) * U
        P[P_MR_CCW] = cmd["ccw_compliance_margin"]
        P[P_MR_CW] = cmd["cw_compliance_margin"]
        P[P_PUNCH] = np.minimum(cmd["punch"], 1023) / 1023.0
        P[P_DUTY_MAX] = np.minimum(cmd["max_torque"], cmd["torque_limit"]) / 1023.0 * enable
        speed = cmd["moving_speed"] & 0x3FF
        P[P_VMAX] = np.where(speed == 0, OMEGA_MAX, np.minimum(OMEGA_MAX, speed * SPEED_UNIT))
        P[P_ENABLE] = enable
        P[P_WHEEL] = (cw == 0) & (ccw == 0)
        P[P_WHEEL_DUTY] = np.where(cmd["moving_speed"] & 0x400, -speed, speed) / 1023.0
        P[P_TEMP_LIMIT] = cmd["highest_limit_temperature"]
        P[P_VOLT_LO] = cmd["lowest_limit_voltage"]
        P[P_VOLT_HI] = cmd["highest_limit_voltage"]
        P[P_SHUTDOWN] = cmd["alarm_shutdown"]
        return True

    @property
    def goal_rad(self) -> np.ndarray:
        """The clamped goals (rad) in effect."""
        return self.P[P_GOAL_RAD].copy()

    # -- one step ---------------------------------------------------------------------------------
    def update(self, q: np.ndarray, v: np.ndarray, tau: np.ndarray, dt: float) -> tuple[list, list]:
        """One physics step of the servo models.

        Advances the thermal/overload state by ``dt`` (the step just simulated; 0 when no time
        passed), writes the present values and alarms into the tables and, under the same lock,
        takes the command snapshot; when a command changed, the targets are computed again from
        it. Returns (target velocities, force limits) for the next physics step.
        """
        self.voltage = float(_servo_kernel(q, v, tau, float(dt), self.P, self.S, self.O, self.block))
        O = self.O
        moving = O[O_MOVING].astype(np.uint8).tolist()
        chunks = []
        if self._fast:
            data = self.block.tobytes()
            pp, pe, ma = self._pp, self._pp + 8, self._moving_addr
            (a0, a1), (b0, b1) = self._ranges
            k = 0
            for t, mv in zip(self.tables, moving):
                with t.lock:
                    raw = t.raw
                    raw[pp:pe] = data[k:k + 8]
                    raw[ma] = mv
                    chunks.append(raw[a0:a1] + raw[b0:b1])
                k += 8
        else:
            for i, t in enumerate(self.tables):
                row = self.block[i]
                with t.lock:
                    t.set_value("present_position", int(row[0]) | int(row[1]) << 8)
                    t.set_value("present_speed", int(row[2]) | int(row[3]) << 8)
                    t.set_value("present_load", int(row[4]) | int(row[5]) << 8)
                    t.set_value("present_voltage", int(row[6]))
                    t.set_value("present_temperature", int(row[7]))
                    t.set_value("moving", moving[i])
                    chunks.append(self._snap(t))
        # alarms and alarm shutdown (only servos with something to do)
        alarms = O[O_ALARMS]
        attention = np.flatnonzero((O[O_ACTIVE] > 0) | (alarms != self._last_alarms_arr) | self._shut_arr)
        for i in attention.tolist():
            t = self.tables[i]
            with t.lock:
                bits = int(alarms[i])
                if self.shut[i] or O[O_ACTIVE, i] > 0:
                    bits = self._shutdown(i, t, bits)
                t.alarms = bits
                self._last_alarms_arr[i] = bits
                self._shut_arr[i] = self.shut[i]
                chunks[i] = self._snap(t)
        if self._parse(b"".join(chunks)):  # a command changed (or a shutdown): targets from the new commands
            _servo_kernel(q, v, tau, 0.0, self.P, self.S, self.O, self.block)
        return O[O_TARGET].tolist(), O[O_FORCE].tolist()

    def _shutdown(self, i: int, t: ControlTable, alarms: int) -> int:
        """Alarm-shutdown bookkeeping of servo i (its lock held); returns its alarm bits."""
        limit = t.value("torque_limit")
        if self.shut[i] and limit != 0:  # the user wrote the torque limit again
            self.shut[i] = False
            if not self.S[S_INJ_OVL, i]:
                self.S[S_LATCH, i] = 0.0
                self.S[S_SAT, i] = 0.0
                alarms &= ~ERR_OVERLOAD
        if not self.shut[i] and alarms & t.value("alarm_shutdown"):
            t.set_value("torque_limit", 0)
            self.shut[i] = True
        self.O[O_ALARMS, i] = alarms
        return alarms


# --------------------------------------------------------------------------------------------
# AX-S1
# --------------------------------------------------------------------------------------------

IR_A_M = 13.909  # ir = gain·(IR_A_M/d − IR_B), d in m: 255 at 5 cm, 0 at 60 cm
IR_B = 23.18
IR_RAY_LENGTH = 1.0
IR_RAY_START = 0.002  # rays start just in front of the sensor face
IR_ANGLES_DEG = (30.0, 0.0, -30.0)  # left, centre, right (positive: to the robot's left)
AMBIENT_LIGHT = 200.0
LIGHT_DIMMING = 0.6


def ir_signal(distance_m: float, gain: float = 1.0) -> float:
    """The reflected IR of a surface of ``gain`` at ``distance_m`` in reading units, before the
    sensor's converter saturates it at 255 (closer than 5 cm it is above 255)."""
    if not distance_m < math.inf or gain <= 0:
        return 0.0
    return max(0.0, gain * (IR_A_M / max(distance_m, 1e-6) - IR_B))


def ir_value(distance_m: float, gain: float = 1.0) -> float:
    """Noise-free IR reading (0..255) of a surface of ``gain`` at ``distance_m``."""
    return min(255.0, ir_signal(distance_m, gain))


def ir_distance(raw: float, gain: float = 1.0) -> float:
    """Inverse of :func:`ir_value` (m), meaningful between 5 and 60 cm."""
    return IR_A_M / (raw / gain + IR_B)


@dataclass
class SensorReading:
    ir: tuple[int, int, int]
    light: tuple[int, int, int]
    distance: tuple[float, float, float]  # m along each ray (inf: no hit)


class AXS1Sensor:
    """The AX-S1 on ``link`` of ``body``; ``gains`` maps PyBullet body ids to surface gains."""

    def __init__(self, client: int, body: int, link: int, table: ControlTable, rng: np.random.Generator,
                 gains: dict[int, float], *, default_gain: float = 0.5, noise: float = 2.0) -> None:
        self.client, self.body, self.link, self.table = client, body, link, table
        self.rng, self.gains, self.default_gain, self.noise = rng, gains, default_gain, noise
        self._dirs = [(math.cos(math.radians(a)), math.sin(math.radians(a))) for a in IR_ANGLES_DEG]
        self.last: SensorReading | None = None
        names = ("ir_left", "ir_center", "ir_right", "light_left", "light_center", "light_right",
                 "obstacle_detection_flag", "luminosity_detection_flag")
        at = [table.fields[nm].address for nm in names]
        self._ir_at, self._volt_at = at[0], table.fields["present_voltage"].address
        # fast path: one slice of the table's byte image (addresses from its fields)
        self._fast = (at == list(range(at[0], at[0] + 8)) and all(table.fields[nm].size == 1 for nm in names)
                      and isinstance(getattr(table, "raw", None), bytearray))

    def update(self, voltage: float) -> SensorReading:
        ls = p.getLinkState(self.body, self.link, physicsClientId=self.client)
        px, py, pz = ls[4]
        r = p.getMatrixFromQuaternion(ls[5])
        starts, ends = [], []
        for ca, sa in self._dirs:  # the ray direction (ca, sa, 0) in the sensor frame, rotated to the world
            dx, dy, dz = r[0] * ca + r[1] * sa, r[3] * ca + r[4] * sa, r[6] * ca + r[7] * sa
            starts.append((px + IR_RAY_START * dx, py + IR_RAY_START * dy, pz + IR_RAY_START * dz))
            ends.append((px + IR_RAY_LENGTH * dx, py + IR_RAY_LENGTH * dy, pz + IR_RAY_LENGTH * dz))
        hits = p.rayTestBatch(starts, ends, physicsClientId=self.client)
        noise = (self.rng.standard_normal(6) * self.noise).tolist()
        dist, ir, light = [], [], []
        for k, h in enumerate(hits):
            if h[0] < 0:
                d, clean = math.inf, 0.0
            else:
                d = IR_RAY_START + h[2] * (IR_RAY_LENGTH - IR_RAY_START)
                clean = ir_signal(d, self.gains.get(h[0], self.default_gain))
            dist.append(d)
            # the noise comes before the converter: a sensor closer than 5 cm reads 255, steadily
            ir.append(min(255, max(0, round(clean + noise[k]))))
            dimming = LIGHT_DIMMING * min(clean, 255.0) / 255.0
            light.append(min(255, max(0, round(AMBIENT_LIGHT * (1.0 - dimming) + noise[3 + k]))))
        t = self.table
        with t.lock:
            obstacle = t.value("obstacle_detected_compare")
            bright = t.value("light_detected_compare")
            flags = (sum(1 << k for k in range(3) if ir[k] > obstacle), sum(1 << k for k in range(3) if light[k] > bright))
            volt = min(255, max(0, int(round(voltage * 10))))
            if self._fast:
                raw = t.raw
                raw[self._ir_at:self._ir_at + 8] = bytes(ir + light + list(flags))
                raw[self._volt_at] = volt
                self.last = SensorReading(tuple(ir), tuple(light), tuple(dist))
                return self.last
            t.set_value("ir_left", ir[0])
            t.set_value("ir_center", ir[1])
            t.set_value("ir_right", ir[2])
            t.set_value("light_left", light[0])
            t.set_value("light_center", light[1])
            t.set_value("light_right", light[2])
            t.set_value("obstacle_detection_flag", flags[0])
            t.set_value("luminosity_detection_flag", flags[1])
            t.set_value("present_voltage", volt)
        self.last = SensorReading(tuple(ir), tuple(light), tuple(dist))
        return self.last
