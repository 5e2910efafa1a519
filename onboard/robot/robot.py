"""The robot layer: a described Bioloid on a Dynamixel bus, in DoF units.

Reads the sensed joints and the IR sensor, writes clamped goal positions for every servo in
one SYNC_WRITE, and switches torque. Torque-off uses a broadcast write, so a single packet
reaches every servo, including ones the description does not list; :meth:`Robot.torque_off`
then reads every servo's torque_enable back and writes the ones still on again, and waits a
bounded time for a vanished port (a re-plugged cable) to come back.

A tick's read whose reply is lost, late or corrupt is tried again by the bus layer as
``tick_retry`` allows (``protocol.TICK_RETRY``: 3 tries, and no new one once half the 10 Hz
period has passed since the tick's first read (:meth:`Robot.read_tick`): a corrupt reply
costs a fraction of a millisecond, a silent servo a whole packet timeout, and the retries of
a tick's many reads must not eat its period; in lockstep nothing is real time and only the
tries count).
Set-up reads use the bus's own, more patient retries. Every failed try, retried or not, is
counted in ``comm_errors``; late or foreign replies discarded in ``stale_replies``.
"""
from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from onboard.robot import ax
from onboard.robot.description import RobotDescription
from onboard.robot.protocol import TICK_RETRY, CommError, DynamixelBus, PortError, Retry, ServoError

HEALTH_RETRY = Retry(attempts=1)  # a temperature poll: at most one packet timeout, within the half period it may use


class MissingDevices(RuntimeError):
    """Servos or the sensor of the description do not answer."""


@dataclass(frozen=True)
class TorqueOff:
    """What a verified torque-off achieved: the servos that read torque_enable = 0 back, and
    the others (no answer, or still on)."""

    confirmed: tuple[int, ...]
    unconfirmed: tuple[int, ...]

    @property
    def ok(self) -> bool:
        return not self.unconfirmed

    def describe(self) -> str:
        if self.ok:
            return "torque is off (every servo confirmed it)"
        on = ", ".join(map(str, self.unconfirmed))
        done = f"torque is off for servo(s) {', '.join(map(str, self.confirmed))}; " if self.confirmed else ""
        return (f"{done}torque is NOT confirmed off for servo(s) {on} (no answer or still on): switch the robot's "
                "power off")


class Robot:
    torque_off_s = 5.0  # how long a torque-off goes on writing and reading back
    replug_wait_s = 30.0  # ... and waits for a vanished port to come back (a re-plugged cable)

    def __init__(self, bus: DynamixelBus, description: RobotDescription, *, tick_retry: Retry = TICK_RETRY) -> None:
        self.bus, self.description = bus, description
        self.tick_retry = tick_retry
        self._sensed = description.sensed_ids
        self._servo_ids = description.servo_ids

    @property
    def comm_errors(self) -> int:
        """Failed transactions (no reply, corrupt reply), retried ones included."""
        return self.bus.comm_errors

    @property
    def stale_replies(self) -> int:
        """Late or foreign status packets the bus discarded."""
        return self.bus.stale_replies

    def _read(self, dxl_id: int, field, *, alarms_ok: bool = False, retry: Retry | None = None,
              deadline: float | None = None) -> int:
        try:
            tick = self.tick_retry  # None in patient(): the bus's own retries
            return self.bus.read(dxl_id, field, retry=retry or (tick and tick.within(deadline)))
        except ServoError as exc:  # the reply carries the value, and an alarm bit
            if alarms_ok and exc.value is not None:
                return exc.value
            raise

    def _ping(self, dxl_id: int) -> int | None:
        """Set-up, the bus's patient retries; an alarmed device still gives its model."""
        try:
            return self.bus.ping(dxl_id)
        except ServoError as exc:
            return exc.value

    def check_devices(self) -> dict[int, int]:
        """Ping every servo and the sensor; MissingDevices names the ones that are silent or wrong."""
        expected = {i: ax.AX12_MODEL for i in self._servo_ids} | {self.description.ir_sensor_id: ax.AXS1_MODEL}
        found = {i: model for i in expected if (model := self._ping(i)) is not None}
        missing = sorted(set(expected) - set(found))
        wrong = sorted(i for i, model in found.items() if model != expected[i])
        if missing or wrong:
            parts = []
            if missing:
                parts.append(f"no answer from ID(s) {', '.join(map(str, missing))}")
            if wrong:
                parts.append("unexpected model at " + ", ".join(f"ID {i} ({found[i]})" for i in wrong))
            raise MissingDevices(f"{'; '.join(parts)} on {self.bus.port_name}. Check the cables and power, then "
                                 "`firmware-tools scan` to see what answers")
        # the packet timeout counts the servos' real return delay from now on (the largest: 2 µs a unit)
        self.bus.adopt_return_delay(2.0 * max(self._setup_read(i, ax.RETURN_DELAY) for i in found))
        return found

    def read_sensed(self, *, alarms_ok: bool = False, deadline: float | None = None) -> np.ndarray:
        """Angles (rad) of the sensed servos, in ``sensed_ids`` order (one 2-byte read each; no
        retry after ``deadline``, a ``time.monotonic()`` instant). A servo reporting an alarm
        raises ServoError, unless ``alarms_ok``."""
        return ax.raw_to_rad([self._read(i, ax.PRESENT_POSITION, alarms_ok=alarms_ok, deadline=deadline)
                              for i in self._sensed])

    def read_state(self, *, alarms_ok: bool = False, deadline: float | None = None) -> np.ndarray:
        """The state x: the DoF values seen by the sensed servos."""
        return self.description.observe(self.read_sensed(alarms_ok=alarms_ok, deadline=deadline))

    def read_tick(self) -> tuple[np.ndarray, int]:
        """A control tick's reads, the state x and the IR reading, retried within one budget
        (``tick_retry.budget_s`` from the first read): each read is tried at least once, none
        again once the budget is spent. CommError: the tick is lost."""
        budget = self.tick_retry and self.tick_retry.budget_s
        deadline = None if budget is None else time.monotonic() + budget
        return self.read_state(deadline=deadline), self.read_ir(deadline=deadline)

    def read_max_torques(self) -> dict[int, int]:
        """Every servo's max torque (EEPROM, address 14): the torque limit it powers up with."""
        return {i: self._setup_read(i, ax.MAX_TORQUE) for i in self._servo_ids}

    def restore_torque_limits(self, max_torques: dict[int, int]) -> None:
        """Set every torque limit back to its power-up value in one SYNC_WRITE: an AX-12 that
        an alarm shut down (torque limit 0, e.g. after an overload) takes torque again (SPEC §4)."""
        self.bus.sync_write(ax.TORQUE_LIMIT, max_torques)

    def read_temperature(self, dxl_id: int) -> int:
        """One try (HEALTH_RETRY): the health poll runs in the rest of a tick's period, and a
        retry after a lost reply could run into the next tick; the servo's turn comes again."""
        return self._read(dxl_id, ax.PRESENT_TEMPERATURE, retry=HEALTH_RETRY)

    def read_ir(self, *, deadline: float | None = None) -> int:
        return self._read(self.description.ir_sensor_id, ax.IR_CENTER, deadline=deadline)

    def command(self, dof: np.ndarray) -> np.ndarray:
        """Send DoF targets as goal positions, clamped to every servo's limits; returns the raw goals."""
        raw = ax.rad_to_raw(self.description.servo_angles(np.asarray(dof, dtype=np.float64)))
        self.bus.sync_write(ax.GOAL_POSITION, dict(zip(self._servo_ids, raw.tolist())))
        return raw

    MIN_FREE_FRACTION = 0.3  # of the control period, left by a tick's bus work: less is worth a warning
    CYCLE_CHECKS = 20  # ticks' worth of bus work timed by a cycle check

    def time_cycle(self, dof: np.ndarray, cycles: int = CYCLE_CHECKS) -> dict:
        """The bus work of ``cycles`` control ticks, timed: the sensed joints and the IR read,
        then every goal of ``dof`` sync-written (its wire time included); p50/p99 and the free
        fraction of the control period."""
        reads, writes = np.empty(cycles), np.empty(cycles)
        for k in range(cycles):
            start = time.perf_counter()
            self.read_tick()
            middle = time.perf_counter()
            self.command(dof)
            reads[k], writes[k] = middle - start, time.perf_counter() - middle
        total = (reads + writes) * 1e6
        period_us = self.description.control_period * 1e6
        return {"cycles": cycles, "reads_p50_us": float(np.percentile(reads * 1e6, 50)),
                "write_p50_us": float(np.percentile(writes * 1e6, 50)),
                "cycle_p50_us": float(np.percentile(total, 50)), "cycle_p99_us": float(np.percentile(total, 99)),
                "period_us": period_us, "free_fraction_p50": 1 - float(np.percentile(total, 50)) / period_us}

    def torque(self, on: bool) -> None:
        if on:
            self.bus.sync_write(ax.TORQUE_ENABLE, {i: 1 for i in self._servo_ids})
        else:
            self.bus.write(ax.BROADCAST_ID, ax.TORQUE_ENABLE, 0)

    def torque_off(self) -> TorqueOff:
        """Torque off, verified by read-back: the broadcast, then every servo's torque_enable
        read; one still on gets an addressed write and is read again, for ``torque_off_s``.
        A vanished port is reopened as soon as it is back, for up to ``replug_wait_s``."""
        pending = set(self._servo_ids)
        start = time.monotonic()
        while True:
            try:
                self.torque(False)
                self._confirm_off(pending)
            except PortError:
                if time.monotonic() - start >= self.replug_wait_s:
                    break
                self._try_reopen()
                continue
            if not pending or time.monotonic() - start >= self.torque_off_s:
                break
        return TorqueOff(tuple(i for i in self._servo_ids if i not in pending), tuple(sorted(pending)))

    def _confirm_off(self, pending: set[int]) -> None:
        """Read torque_enable of the ``pending`` servos; drop the ones that read 0, write 0 again to the others."""
        for i in sorted(pending):
            try:
                try:
                    on = self.bus.read(i, ax.TORQUE_ENABLE)
                except ServoError as exc:  # an alarmed servo still reports the value
                    on = exc.value
                if on == 0:
                    pending.discard(i)
                else:
                    self.bus.write(i, ax.TORQUE_ENABLE, 0)
            except (CommError, ServoError):
                pass  # read again in the next round

    def _try_reopen(self) -> None:
        time.sleep(0.2)
        try:
            self.bus.reopen()
        except PortError:
            pass

    def move_to(self, dof: np.ndarray, seconds: float, period: float, *, sleep: bool = True) -> np.ndarray:
        """Move smoothly (linear in DoF space, one command per period) from the present pose;
        returns the state reached. Without ``sleep`` (a lockstep virtual robot, where each
        command advances physics one period) each command is followed by a state read, so
        commands never queue up ahead of the physics."""

        def read():  # a servo's alarm does not hide where it is: the episode loop acts on alarms
            with self.patient():
                return self.read_state(alarms_ok=True)

        start = read()
        steps = max(1, int(round(seconds / period)))
        state = start
        for k in range(1, steps + 1):
            self.command(start + (np.asarray(dof) - start) * k / steps)
            if sleep:
                time.sleep(period)
            else:
                state = read()
        return state if not sleep else read()

    def _setup_read(self, dxl_id: int, field) -> int:
        """A set-up read with the bus's patient retries; a servo reporting an alarm still gives its value."""
        try:
            return self.bus.read(dxl_id, field)
        except ServoError as exc:
            if exc.value is None:
                raise
            return exc.value

    @contextmanager
    def patient(self):
        """Reads in the block retry as set-up's do (between episodes there is no deadline)."""
        tick_retry = self.tick_retry
        self.tick_retry = self.bus.retry
        try:
            yield self
        finally:
            self.tick_retry = tick_retry
