"""The bus I/O and robot layers through the real dynamixel_sdk against the emulated bus:
values or named exceptions, never the SDK's silent zeros."""
from __future__ import annotations

import os
import time

import numpy as np
import pytest

from onboard.robot import ax
from onboard.robot.description import load_description
from onboard.robot.protocol import (SYSTEM_MARGIN_S, CommError, DynamixelBus, PortError, Retry, ServoError,
                                    TimeoutPolicy, adapter_latency)
from onboard.robot.robot import MissingDevices, Robot
from sim.bioloid.bus import EmulatedBus
from sim.bioloid.controltable import ax12, axs1
from sim.bioloid.faults import Faults


@pytest.fixture
def king_spider_bus(tmp_path):
    tables = {i: ax12(i) for i in range(1, 19)} | {100: axs1(100)}
    faults = Faults()
    with EmulatedBus(tables, faults=faults, link_dir=tmp_path) as bus:
        yield bus, tables, faults


def test_reads_writes_and_pings(king_spider_bus):
    emulated, tables, _ = king_spider_bus
    with DynamixelBus(emulated.path, latency_ms=16) as bus:
        assert bus.ping(1) == 12 and bus.ping(100) == 13 and bus.ping(42) is None
        assert {i: m for i in range(1, 20) if (m := bus.ping(i)) is not None} == {i: 12 for i in range(1, 19)}
        bus.write(3, ax.GOAL_POSITION, 600)
        assert tables[3].value("goal_position") == 600 and bus.read(3, ax.GOAL_POSITION) == 600
        bus.sync_write(ax.GOAL_POSITION, {i: 500 + i for i in range(1, 19)})
        assert bus.read(18, ax.GOAL_POSITION) == 518  # the read is served after the sync write
        tables[100].set_value("ir_center", 77)
        assert bus.read(100, ax.IR_CENTER) == 77


def test_error_bits_and_silence_raise_named_errors(king_spider_bus):
    emulated, tables, faults = king_spider_bus
    with DynamixelBus(emulated.path, latency_ms=16) as bus:
        with pytest.raises(ServoError, match="range") as exc:
            bus.write(1, ax.TORQUE_ENABLE, 7)
        assert exc.value.dxl_id == 1 and exc.value.bits & 8
        tables[5].alarms = 4  # the physics reports overheating
        with pytest.raises(ServoError, match="overheating"):
            bus.read(5, ax.PRESENT_POSITION)
        tables[5].alarms = 0
        faults.silent_ids = {7}
        with pytest.raises(CommError, match="7"):
            bus.read(7, ax.PRESENT_POSITION)
        faults.silent_ids = set()
        faults.corrupt_checksum = 1.0
        with pytest.raises(CommError):
            bus.read(2, ax.PRESENT_POSITION)
        faults.corrupt_checksum = 0.0
        assert bus.read(2, ax.PRESENT_POSITION) == 512  # the port still works after failed transactions


LATE_S = 0.08  # how late a late reply comes: past every packet timeout of these tests (latency 16: ≈ 48 ms)


def _wait_for_late_replies() -> None:
    time.sleep(LATE_S + 0.05)


def test_a_late_ping_reply_is_dropped_and_counted_and_the_next_read_gets_its_own(king_spider_bus):
    """Issue 15: a ping whose status comes after its packet timeout used to leave the client one
    reply behind (the next read took the ping's data-less status: "a reply without the data
    asked for"). Now the ping is retried, and the late status is dropped before the read."""
    emulated, tables, faults = king_spider_bus
    faults.late_by_s = LATE_S
    with DynamixelBus(emulated.path, latency_ms=16) as bus:
        faults.late_next = 1
        assert bus.ping(1) == 12  # the first try timed out; the retry's reply came in time
        assert bus.comm_errors == 1 and bus.stale_replies == 0
        _wait_for_late_replies()
        tables[1].set_value("present_position", 321)
        assert bus.read(1, ax.PRESENT_POSITION) == 321  # not the ping's late status
        assert bus.stale_replies == 1


def test_a_late_read_reply_arriving_during_another_read_is_discarded_by_its_id(king_spider_bus):
    """Packet timeouts ≈ 215 ms (latency 100 ms): servo 1's first reply comes 0.3 s late, in the
    middle of the read of servo 2, whose own reply is held 0.15 s."""
    emulated, tables, faults = king_spider_bus
    faults.late_by_s = 0.3
    for i in (1, 2):
        tables[i].set_value("present_position", 100 * i)
    with DynamixelBus(emulated.path, latency_ms=100) as bus:
        faults.late_next = 1
        assert bus.read(1, ax.PRESENT_POSITION) == 100  # the retry's reply
        faults.extra_latency_s = 0.15
        assert bus.read(2, ax.PRESENT_POSITION, retry=Retry(1)) == 200  # one try: servo 1's status is skipped
        faults.extra_latency_s = 0.0
        assert bus.stale_replies == 1


def test_repeated_late_replies_never_give_a_wrong_value(king_spider_bus):
    """A third of the replies late, on reads of changing fields, pings and sync writes between
    them: every value returned is the one asked for, and the late ones are counted."""
    emulated, tables, faults = king_spider_bus
    faults.late_by_s, faults.late_status, faults.seed = 0.03, 0.3, 1  # past the pty's ≈ 26 ms timeout
    with DynamixelBus(emulated.path, latency_ms=0) as bus:
        for k in range(40):
            dxl_id = 1 + k % 18
            tables[dxl_id].set_value("present_temperature", 30 + k % 20)
            tables[dxl_id].set_value("present_position", 400 + k)
            assert bus.read(dxl_id, ax.PRESENT_TEMPERATURE) == 30 + k % 20
            assert bus.read(dxl_id, ax.PRESENT_POSITION) == 400 + k, k
            assert bus.ping(100) == 13
            bus.sync_write(ax.GOAL_POSITION, {i: 500 + k for i in range(1, 19)})
            assert bus.read(18, ax.GOAL_POSITION) == 500 + k
    assert bus.stale_replies > 0 and bus.comm_errors > 0


def test_a_sync_write_flushes_a_late_reply_and_the_next_read_is_right(king_spider_bus):
    emulated, tables, faults = king_spider_bus
    faults.late_by_s = LATE_S
    with DynamixelBus(emulated.path, latency_ms=16) as bus:
        faults.late_next = 1
        assert bus.read(3, ax.PRESENT_POSITION) == 512
        _wait_for_late_replies()
        bus.sync_write(ax.GOAL_POSITION, {i: 600 for i in range(1, 19)})  # finds the late status pending: dropped
        assert bus.stale_replies == 1
        assert bus.read(3, ax.GOAL_POSITION) == 600
        assert all(tables[i].value("goal_position") == 600 for i in range(1, 19))


def test_lost_and_corrupt_replies_are_retried_within_the_budget(king_spider_bus):
    emulated, _, faults = king_spider_bus
    faults.drop_status, faults.corrupt_checksum, faults.seed = 0.2, 0.05, 3
    with DynamixelBus(emulated.path, latency_ms=5) as bus:
        assert [bus.ping(i) for i in range(1, 19)] == [12] * 18
        assert all(bus.read(i, ax.PRESENT_POSITION) == 512 for i in range(1, 19))
        assert bus.comm_errors > 0 and bus.corrupt_replies <= bus.comm_errors
        faults.drop_status, faults.corrupt_checksum = 1.0, 0.0
        start = time.monotonic()
        with pytest.raises(CommError):  # a tick's retry: no new try once its budget is spent
            bus.read(1, ax.PRESENT_POSITION, retry=Retry(attempts=100, budget_s=0.0))
        errors = bus.comm_errors
        bus.ping(2, retry=Retry(attempts=3))
        assert bus.comm_errors == errors + 3  # three tries, then "no device" (None)
        assert time.monotonic() - start < 60  # bounded: a few packet timeouts (generous: a loaded machine)


def test_retry_within_a_deadline_cuts_its_budget():
    tick = Retry(attempts=3, budget_s=0.05)
    assert tick.within(None) is tick
    assert tick.within(time.monotonic() + 60).budget_s == 0.05  # the shorter of the two
    assert tick.within(time.monotonic() - 1).budget_s == 0.0  # past: one try, no retry
    assert not tick.within(time.monotonic() - 1).again(1, 0.0) and tick.within(time.monotonic() - 1).attempts == 3
    assert 0 < Retry(attempts=3).within(time.monotonic() + 0.5).budget_s <= 0.5  # no budget: the time left


def test_a_ticks_reads_share_one_budget(king_spider_bus):
    """Robot.read_tick: every read of the tick is tried at least once, and none is retried once
    half the period has passed since the first (on a pty as on a serial port)."""
    emulated, _, _ = king_spider_bus
    description = load_description("king-spider")
    with DynamixelBus(emulated.path, latency_ms=5) as bus:
        tick_retry = bus.timing.tick_retry(0.1)
        assert (tick_retry.attempts, tick_retry.budget_s) == (3, 0.05)
        robot = Robot(bus, description, tick_retry=tick_retry)
        budgets, read = [], bus.read

        def slow_read(dxl_id, field, *, retry=None):
            budgets.append(retry.budget_s)
            time.sleep(0.02)  # each read takes at least 20 ms: the 50 ms are spent by the 3rd
            return read(dxl_id, field, retry=retry)

        bus.read = slow_read
        x, ir = robot.read_tick()
        assert x.shape == (description.n_dof,) and 0 <= ir <= 255
        assert len(budgets) == len(description.sensed_ids) + 1
        assert budgets[0] <= 0.05 and all(a >= b for a, b in zip(budgets, budgets[1:]))
        assert budgets[3:] == [0.0] * (len(budgets) - 3)


def test_the_timeout_policy_follows_the_link(tmp_path):
    ftdi = tmp_path / "sys" / "ttyUSB7"
    ftdi.mkdir(parents=True)
    (ftdi / "latency_timer").write_text("1\n")
    port = tmp_path / "ttyUSB7"
    port.write_text("")
    assert adapter_latency(str(port), sysfs=tmp_path / "sys") == (0.001, f"FTDI latency_timer {ftdi}/latency_timer")
    (ftdi / "latency_timer").write_text("16\n")
    assert adapter_latency(str(port), sysfs=tmp_path / "sys")[0] == 0.016
    assert adapter_latency(str(tmp_path / "ttyACM0"), sysfs=tmp_path / "sys")[0] == 0.016  # unknown chip: assumed
    fast = TimeoutPolicy(1_000_000, 0.001, "ftdi", SYSTEM_MARGIN_S["serial"])
    # a 2-byte read: 8 + 8 bytes at 1 Mbps, return delay ≤ 0.508 ms, 2 × 1 ms adapter, 3 ms margin
    assert fast.timeout_s(8, 8) == pytest.approx(16e-5 + 508e-6 + 0.002 + 0.003)
    cm5 = TimeoutPolicy(57_600, 0.016, "unknown", SYSTEM_MARGIN_S["serial"], relay_s=0.002, return_delay_s=0.0)
    assert cm5.timeout_s(8, 8) == pytest.approx(160 / 57_600 + 16e-5 + 0.032 + 0.002 + 0.003)
    master, slave = os.openpty()
    try:
        pty_path = os.ttyname(slave)
        assert adapter_latency(pty_path)[0] == 0.0
        assert TimeoutPolicy.for_link(pty_path, 1_000_000).margin_s == SYSTEM_MARGIN_S["pty"]
        assert TimeoutPolicy.for_link(pty_path, 1_000_000, lockstep=True).timeout_s(8, 8) > 1.0
    finally:
        os.close(master)
        os.close(slave)


def test_waiting_for_a_reply_does_not_spin(king_spider_bus):
    """A read of a silent servo waits its packet timeouts in select: far less CPU than wall time
    (dynamixel_sdk's own rxPacket loop burns the whole wait)."""
    emulated, _, faults = king_spider_bus
    faults.silent_ids = {4}
    with DynamixelBus(emulated.path, latency_ms=50) as bus:
        wall, cpu = time.monotonic(), time.process_time()
        with pytest.raises(CommError):
            bus.read(4, ax.PRESENT_POSITION, retry=Retry(attempts=3))
        wall, cpu = time.monotonic() - wall, time.process_time() - cpu
    assert wall >= 3 * 0.1  # three timeouts of 2 × 50 ms at least
    assert cpu < 0.5 * wall


def test_unplugged_cable_and_missing_port(king_spider_bus, tmp_path):
    emulated, _, _ = king_spider_bus
    with DynamixelBus(emulated.path, latency_ms=16) as bus:
        emulated.unplug()
        with pytest.raises(PortError, match="unplugged|vanished|plugged"):
            bus.read(1, ax.PRESENT_POSITION)
    with pytest.raises(PortError, match="no such port"):
        DynamixelBus(str(tmp_path / "ttyNOPE")).open()
    locked = tmp_path / "locked"
    locked.write_text("")
    os.chmod(locked, 0)
    if os.geteuid() != 0:  # root may open anything
        with pytest.raises(PortError, match="dialout"):
            DynamixelBus(str(locked)).open()


def test_robot_checks_devices_and_clamps_commands(king_spider_bus):
    emulated, tables, faults = king_spider_bus
    description = load_description("king-spider")
    with DynamixelBus(emulated.path, latency_ms=16) as bus:
        robot = Robot(bus, description)
        assert len(robot.check_devices()) == 19
        raw = robot.command(np.full(5, 3.0))  # far past every limit
        assert (ax.raw_to_rad(raw) <= description.max_rad + ax.RAD_PER_UNIT).all()
        assert bus.read(1, ax.GOAL_POSITION) == ax.rad_to_raw(description.max_rad[0])
        for i in range(1, 19):
            tables[i].set_value("present_position", ax.rad_to_raw(0.2 * (i % 3)))
        assert np.allclose(robot.read_state(), description.observe(ax.raw_to_rad(
            [tables[i].value("present_position") for i in description.sensed_ids])))
        robot.torque(True)
        bus.ping(1)  # sync writes have no reply: this waits until the bus has served it
        assert all(tables[i].value("torque_enable") == 1 for i in range(1, 19))
        robot.torque(False)
        bus.ping(1)  # the broadcast has no reply; this waits for it to be served
        assert all(tables[i].value("torque_enable") == 0 for i in range(1, 19))
        faults.silent_ids = {13, 100}
        with pytest.raises(MissingDevices, match="13, 100"):
            robot.check_devices()
