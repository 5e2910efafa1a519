"""The emulated Dynamixel Protocol 1.0 bus, through the real dynamixel_sdk on the pty.

No physics: a tiny fake ``on_tick`` copies goal_position into present_position for every
servo, so that "sync-write 18 goals and see them applied" is observable.
"""
from __future__ import annotations

import os
import statistics
import termios
import threading
import time

import dynamixel_sdk.port_handler as sdk_port
import pytest
import serial
from dynamixel_sdk import COMM_RX_CORRUPT, COMM_RX_TIMEOUT, COMM_SUCCESS, GroupSyncWrite, PacketHandler

from onboard.robot.protocol import WaitingPort
from sim.bioloid.bus import (BROADCAST_ID, LINK_NAME, EmulatedBus, device_bps, instruction_packet,
                             measure_read_round_trip)
from sim.bioloid.controltable import (AX12_FIELDS, AXS1_FIELDS, ERR_ANGLE, ERR_CHECKSUM, ERR_INSTRUCTION,
                                      ERR_OVERHEAT, ERR_OVERLOAD, ERR_RANGE, ERR_VOLTAGE, ax12, axs1)
from sim.bioloid.faults import Faults

SERVO_IDS = list(range(1, 19))
SENSOR_ID = 100
PORT_ERRORS = (serial.SerialException, OSError, termios.error)


# dynamixel_sdk waits tx + 2·LATENCY_TIMER + 2 ms for a status packet. Patched lower (4 ms →
# misses cost 10 ms, 8 ms → 18 ms) the file ran in ≈3 s alone but failed now and then when
# three copies ran at once on a 2-core machine; at the SDK's own 16 ms (34 ms per miss) it takes
# ≈5 s. The SDK's own PortHandler busy-polls the port from the test's thread, which then holds
# the interpreter from the emulated bus's thread in the same process: with more busy processes
# than cores that failed 6 transactions in 4 runs of this file; the port onboard uses
# (WaitingPort: the same SDK, waiting in select) none.
SDK_LATENCY_TIMER_MS = 16


@pytest.fixture(autouse=True)
def sdk_timeouts(monkeypatch):
    monkeypatch.setattr(sdk_port, "LATENCY_TIMER", SDK_LATENCY_TIMER_MS)


def king_spider():
    return [ax12(i) for i in SERVO_IDS] + [axs1(SENSOR_ID)]


class Rig:
    """A started bus with its tables, a tick counter and an open SDK port."""

    def __init__(self, tables, tmp_path, faults=None, **kw):
        self.tables = tables
        self.ticks = 0
        self.faults = faults or Faults()
        self.bus = EmulatedBus(tables, faults=self.faults, on_tick=self._tick, link_dir=tmp_path, **kw)
        self.path = self.bus.start()
        self.ph = PacketHandler(1.0)
        self.port = WaitingPort(self.path)
        assert self.port.openPort()

    def _tick(self):
        self.ticks += 1
        for t in self.tables:
            if "goal_position" in t.fields:
                t.set_value("present_position", t.value("goal_position"))

    def table(self, dxl_id):
        return next(t for t in self.bus.devices() if t.dxl_id == dxl_id)

    def raw(self, dxl_id, instruction, params=()):
        """Send one instruction packet; return (status packet, result, error)."""
        packet = list(instruction_packet(dxl_id, instruction, params))
        return self.ph.txRxPacket(self.port, packet)

    def read(self, dxl_id, address, size):
        if size == 1:
            return self.ph.read1ByteTxRx(self.port, dxl_id, address)
        return self.ph.read2ByteTxRx(self.port, dxl_id, address)

    def write(self, dxl_id, address, size, value):
        if size == 1:
            return self.ph.write1ByteTxRx(self.port, dxl_id, address, value)
        return self.ph.write2ByteTxRx(self.port, dxl_id, address, value)

    def sync(self, dxl_id=None):
        """Wait until the bus has served everything sent so far (a round trip to some device)."""
        dxl_id = dxl_id if dxl_id is not None else self.bus.devices()[-1].dxl_id
        assert self.ph.ping(self.port, dxl_id)[1] == COMM_SUCCESS

    def close(self):
        self.port.is_using = False
        try:
            self.port.closePort()
        except PORT_ERRORS:
            pass
        self.bus.stop()


@pytest.fixture
def rig(tmp_path):
    r = Rig(king_spider(), tmp_path)
    yield r
    r.close()


@pytest.fixture
def small(tmp_path):
    r = Rig([ax12(1), axs1(SENSOR_ID)], tmp_path)
    yield r
    r.close()


# ------------------------------------------------------------------------- ping, missing IDs
def test_ping_every_id_of_a_king_spider(rig):
    for dxl_id in SERVO_IDS + [SENSOR_ID]:
        model, result, error = rig.ph.ping(rig.port, dxl_id)
        assert (result, error) == (COMM_SUCCESS, 0), dxl_id
        assert model == (13 if dxl_id == SENSOR_ID else 12)


def test_missing_id_times_out(rig):
    for dxl_id in (0, 19, 99, 253):
        assert rig.ph.ping(rig.port, dxl_id)[1] == COMM_RX_TIMEOUT
    assert rig.read(50, 36, 2)[1] == COMM_RX_TIMEOUT
    assert rig.write(50, 30, 2, 100)[0] == COMM_RX_TIMEOUT


def test_broadcast_is_executed_and_never_answered(rig):
    result, _ = rig.write(BROADCAST_ID, 25, 1, 1)  # LED on, everybody
    assert result == COMM_SUCCESS  # the SDK does not wait for broadcast
    _, result, _ = rig.raw(BROADCAST_ID, 1)
    assert result == COMM_SUCCESS
    rig.port.setPacketTimeoutMillis(20)
    assert rig.ph.rxPacket(rig.port)[1] == COMM_RX_TIMEOUT  # nobody answered
    rig.sync()
    assert all(rig.table(i).value("led") == 1 for i in SERVO_IDS)


# ------------------------------------------------------------------------- table-driven access
def _in_range_value(f):
    if f.name == "lowest_limit_voltage":  # stay below the present 11.1 V: no voltage alarm
        return 100
    if f.name == "highest_limit_voltage":
        return 200
    for v in (f.high, f.low, (f.low + f.high) // 2):
        if v != f.default:
            return v
    return f.default


def _fields(fields, model_id):
    skip = {"id", "baud_rate", "status_return_level", "lock"}  # changing them changes the link: own tests
    return [pytest.param(model_id, f, id=f"{'ax12' if model_id == 1 else 'axs1'}-{f.name}")
            for f in fields if f.name not in skip]


@pytest.mark.parametrize("dxl_id,f", _fields(AX12_FIELDS, 1) + _fields(AXS1_FIELDS, SENSOR_ID))
def test_every_documented_field(small, dxl_id, f):
    t = small.table(dxl_id)
    value, result, error = small.read(dxl_id, f.address, f.size)
    assert (result, error) == (COMM_SUCCESS, 0)
    assert value == t.value(f.name)
    if f.writable:
        v = _in_range_value(f)
        assert small.write(dxl_id, f.address, f.size, v) == (COMM_SUCCESS, 0)
        assert small.read(dxl_id, f.address, f.size)[0] == v == t.value(f.name)
        if f.high < 256 ** f.size - 1:
            assert small.write(dxl_id, f.address, f.size, f.high + 1) == (COMM_SUCCESS, ERR_RANGE)
            assert t.value(f.name) == v
        if f.low > 0:
            assert small.write(dxl_id, f.address, f.size, f.low - 1) == (COMM_SUCCESS, ERR_RANGE)
            assert t.value(f.name) == v
    else:
        before = bytes(t.raw)
        other = (value + 1) % min(256 ** f.size, f.high + 1)
        assert small.write(dxl_id, f.address, f.size, other) == (COMM_SUCCESS, ERR_INSTRUCTION)
        assert bytes(t.raw) == before


@pytest.mark.parametrize("dxl_id", [1, SENSOR_ID])
def test_reads_return_raw_bytes_reserved_as_zero(small, dxl_id):
    t = small.table(dxl_id)
    data, result, error = small.ph.readTxRx(small.port, dxl_id, 0, t.size)
    assert (result, error) == (COMM_SUCCESS, 0)
    assert bytes(data) == bytes(t.raw)
    owned = {f.address + k for f in t.fields.values() for k in range(f.size)}
    reserved = [a for a in range(t.size) if a not in owned]
    assert reserved  # both tables have gaps (e.g. 10, 19..23 on the AX-12)
    for a in reserved:
        assert small.read(dxl_id, a, 1) == (0, COMM_SUCCESS, 0)
        assert small.write(dxl_id, a, 1, 1) == (COMM_SUCCESS, ERR_INSTRUCTION)
        assert t.raw[a] == 0


def test_reads_and_writes_past_the_end_of_the_table(small):
    data, result, error = small.ph.readTxRx(small.port, 1, 48, 4)  # punch, then 2 bytes past the end
    assert (result, error) == (COMM_SUCCESS, ERR_RANGE)
    assert data == [32, 0, 0, 0]
    assert small.read(1, 60, 1) == (0, COMM_SUCCESS, ERR_RANGE)
    assert small.write(1, 50, 1, 1) == (COMM_SUCCESS, ERR_RANGE)
    assert small.write(SENSOR_ID, 54, 1, 1) == (COMM_SUCCESS, ERR_RANGE)


def test_two_byte_field_written_per_byte(small):
    t = small.table(1)  # goal 512 = 0x0200
    assert small.write(1, 31, 1, 0x01) == (COMM_SUCCESS, 0)  # high byte alone
    assert t.value("goal_position") == 0x0100
    assert small.write(1, 30, 1, 0x34) == (COMM_SUCCESS, 0)  # low byte alone
    assert t.value("goal_position") == 0x0134
    assert small.write(1, 31, 1, 0x04) == (COMM_SUCCESS, ERR_RANGE)  # 0x0434 > 1023
    assert t.value("goal_position") == 0x0134
    # a 2-byte write at 31 covers goal high and moving speed low
    assert small.ph.writeTxRx(small.port, 1, 31, 2, [0x02, 0x10]) == (COMM_SUCCESS, 0)
    assert (t.value("goal_position"), t.value("moving_speed")) == (0x0234, 0x10)


def test_a_write_is_all_or_nothing(small):
    t = small.table(1)
    before = bytes(t.raw)
    # goal 100, speed 200, torque limit 2000 (out of range): nothing is written
    data = [100, 0, 200, 0, 2000 & 0xFF, 2000 >> 8]
    assert small.ph.writeTxRx(small.port, 1, 30, 6, data) == (COMM_SUCCESS, ERR_RANGE)
    assert bytes(t.raw) == before
    # a write that also covers a read-only byte: instruction error, nothing written
    assert small.ph.writeTxRx(small.port, 1, 34, 4, [0, 2, 0, 0]) == (COMM_SUCCESS, ERR_INSTRUCTION)
    assert bytes(t.raw) == before
    data[4:6] = [0, 2]
    assert small.ph.writeTxRx(small.port, 1, 30, 6, data) == (COMM_SUCCESS, 0)
    assert (t.value("goal_position"), t.value("moving_speed"), t.value("torque_limit")) == (100, 200, 512)


# ------------------------------------------------------------------------- lock, angle limits
def test_lock_protects_eeprom_until_power_off(small):
    t = small.table(1)
    assert small.write(1, 47, 1, 0) == (COMM_SUCCESS, ERR_RANGE)  # lock is writable only as 1
    assert small.write(1, 47, 1, 1) == (COMM_SUCCESS, 0)
    for address, size, value in ((3, 1, 9), (5, 1, 0), (6, 2, 10), (14, 2, 500), (16, 1, 1), (18, 1, 0)):
        before = bytes(t.raw)
        assert small.write(1, address, size, value) == (COMM_SUCCESS, ERR_RANGE), address
        assert bytes(t.raw) == before
    assert small.write(1, 47, 1, 0) == (COMM_SUCCESS, ERR_RANGE)
    assert t.value("lock") == 1
    assert small.write(1, 48, 2, 64) == (COMM_SUCCESS, ERR_RANGE)  # AX-12: only 24..35 while locked
    assert small.write(1, 30, 2, 300) == (COMM_SUCCESS, 0)
    assert small.write(1, 24, 1, 1) == (COMM_SUCCESS, 0)
    assert small.ph.factoryReset(small.port, 1) == (COMM_SUCCESS, ERR_RANGE)
    assert t.value("id") == 1 and t.value("goal_position") == 300
    t.set_value("lock", 0)  # power cycle
    assert small.write(1, 5, 1, 0) == (COMM_SUCCESS, 0)


def test_lock_on_the_ax_s1(small):
    t = small.table(SENSOR_ID)
    assert small.write(SENSOR_ID, 47, 1, 1) == (COMM_SUCCESS, 0)
    assert small.write(SENSOR_ID, 20, 1, 50) == (COMM_SUCCESS, ERR_RANGE)
    assert small.write(SENSOR_ID, 3, 1, 42) == (COMM_SUCCESS, ERR_RANGE)
    assert small.write(SENSOR_ID, 40, 1, 10) == (COMM_SUCCESS, 0)  # RAM still writable
    assert (t.value("obstacle_detected_compare_value"), t.dxl_id, t.value("buzzer_index")) == (32, SENSOR_ID, 10)


def test_goal_outside_angle_limits(small):
    t = small.table(1)
    assert small.write(1, 6, 2, 200) == (COMM_SUCCESS, 0)
    assert small.write(1, 8, 2, 800) == (COMM_SUCCESS, 0)
    assert small.write(1, 30, 2, 900) == (COMM_SUCCESS, ERR_ANGLE)
    assert small.write(1, 30, 2, 100) == (COMM_SUCCESS, ERR_ANGLE)
    assert t.value("goal_position") == 512  # not written
    assert small.write(1, 30, 2, 800) == (COMM_SUCCESS, 0)
    assert small.write(1, 30, 2, 200) == (COMM_SUCCESS, 0)
    # wheel mode (both limits 0): only goal 0 passes the check
    assert small.ph.writeTxRx(small.port, 1, 6, 4, [0, 0, 0, 0]) == (COMM_SUCCESS, 0)
    assert small.write(1, 30, 2, 10) == (COMM_SUCCESS, ERR_ANGLE)
    assert small.write(1, 30, 2, 0) == (COMM_SUCCESS, 0)
    # limits and goal in one packet: checked against the new limits
    assert small.ph.writeTxRx(small.port, 1, 6, 4, [0, 0, 0xFF, 0x03]) == (COMM_SUCCESS, 0)
    assert small.write(1, 30, 2, 1000) == (COMM_SUCCESS, 0)


# ------------------------------------------------------------------------- REG_WRITE / ACTION / RESET
def test_reg_write_then_action(rig):
    for dxl_id in (1, 2, 3):
        goal = dxl_id * 100
        assert rig.ph.regWriteTxRx(rig.port, dxl_id, 30, 2, [goal & 0xFF, goal >> 8]) == (COMM_SUCCESS, 0)
        assert rig.read(dxl_id, 44, 1)[0] == 1  # registered
        assert rig.read(dxl_id, 30, 2)[0] == 512  # not yet
    assert rig.ph.regWriteTxRx(rig.port, 3, 30, 2, [0x10, 0x04]) == (COMM_SUCCESS, ERR_RANGE)  # refused
    assert rig.ticks == 0
    assert rig.ph.action(rig.port, BROADCAST_ID) == COMM_SUCCESS
    rig.sync()
    assert rig.ticks == 1
    for dxl_id in (1, 2, 3):
        assert rig.read(dxl_id, 30, 2)[0] == dxl_id * 100
        assert rig.read(dxl_id, 36, 2)[0] == dxl_id * 100  # the fake physics ran after the writes
        assert rig.read(dxl_id, 44, 1)[0] == 0
    _, result, error = rig.raw(1, 5)  # addressed ACTION, nothing registered
    assert (result, error) == (COMM_SUCCESS, ERR_INSTRUCTION)
    rig.sync()  # the status comes before the tick: wait until the bus has served the ACTION
    assert rig.ticks == 2


def test_reg_write_keeps_the_last_one(rig):
    rig.ph.regWriteTxRx(rig.port, 4, 30, 2, [100, 0])
    rig.ph.regWriteTxRx(rig.port, 4, 32, 2, [50, 0])
    _, result, error = rig.raw(4, 5)
    assert (result, error) == (COMM_SUCCESS, 0)
    t = rig.table(4)
    assert (t.value("goal_position"), t.value("moving_speed")) == (512, 50)


def test_reset_restores_factory_defaults(tmp_path):
    r = Rig([ax12(7), axs1(42)], tmp_path)
    try:
        servo, sensor = r.table(7), r.table(42)
        assert r.write(7, 5, 1, 0) == (COMM_SUCCESS, 0)
        assert r.write(7, 30, 2, 100) == (COMM_SUCCESS, 0)
        assert r.write(7, 4, 1, 3) == (COMM_SUCCESS, 0)  # 500 kbps
        r.ph.regWriteTxRx(r.port, 42, 40, 1, [5])
        assert r.port.setBaudRate(500000)
        assert r.ph.factoryReset(r.port, 7) == (COMM_SUCCESS, 0)  # answered by ID 7 at 500 kbps
        assert r.port.setBaudRate(1000000)
        assert r.ph.ping(r.port, 7)[1] == COMM_RX_TIMEOUT
        assert r.ph.ping(r.port, 1)[:2] == (12, COMM_SUCCESS)
        assert (servo.dxl_id, servo.value("return_delay_time"), servo.value("goal_position"),
                servo.value("baud_rate")) == (1, 250, 512, 1)
        assert r.ph.factoryReset(r.port, 42) == (COMM_SUCCESS, 0)
        assert r.ph.ping(r.port, SENSOR_ID)[:2] == (13, COMM_SUCCESS)  # the AX-S1's factory ID
        assert sensor.value("registered") == 0
        _, result, error = r.raw(SENSOR_ID, 5)
        assert (result, error) == (COMM_SUCCESS, ERR_INSTRUCTION)  # the stored write was dropped
    finally:
        r.close()


# ------------------------------------------------------------------------- status return level
def test_status_return_level(rig):
    t = rig.table(5)
    assert rig.write(5, 16, 1, 1) == (COMM_SUCCESS, 0)  # answered: the old level applies
    assert rig.read(5, 36, 2)[1:] == (COMM_SUCCESS, 0)
    assert rig.write(5, 30, 2, 300)[0] == COMM_RX_TIMEOUT
    assert t.value("goal_position") == 300  # executed all the same
    assert rig.ph.ping(rig.port, 5)[1] == COMM_SUCCESS
    assert rig.write(5, 16, 1, 0)[0] == COMM_RX_TIMEOUT
    assert rig.read(5, 36, 2)[1] == COMM_RX_TIMEOUT
    assert rig.ph.ping(rig.port, 5)[:2] == (0, COMM_RX_TIMEOUT)  # the SDK's ping reads the model too
    _, result, _ = rig.raw(5, 1)
    assert result == COMM_SUCCESS  # but the PING itself is answered
    assert rig.write(5, 16, 1, 2)[0] == COMM_RX_TIMEOUT
    assert rig.write(5, 30, 2, 400) == (COMM_SUCCESS, 0)
    assert rig.ph.ping(rig.port, 6)[:2] == (12, COMM_SUCCESS)  # the others are unaffected


# ------------------------------------------------------------------------- ID and baud changes
def test_id_change_takes_effect(rig):
    assert rig.write(1, 3, 1, 30) == (COMM_SUCCESS, 0)  # the status comes with the old ID
    assert rig.ph.ping(rig.port, 1)[1] == COMM_RX_TIMEOUT
    assert rig.ph.ping(rig.port, 30)[:2] == (12, COMM_SUCCESS)
    assert 30 in [t.dxl_id for t in rig.bus.devices()]
    assert rig.write(30, 3, 1, 254) == (COMM_SUCCESS, ERR_RANGE)  # the broadcast ID is no ID
    assert rig.write(30, 3, 1, 1) == (COMM_SUCCESS, 0)
    assert rig.ph.ping(rig.port, 1)[1] == COMM_SUCCESS


def test_baud_change_takes_effect(rig):
    assert device_bps(1) == 1_000_000 and round(device_bps(34)) == 57143
    assert rig.write(5, 4, 1, 3) == (COMM_SUCCESS, 0)  # 500 kbps; the status still at 1 Mbps
    assert rig.ph.ping(rig.port, 5)[1] == COMM_RX_TIMEOUT
    assert rig.ph.ping(rig.port, 6)[1] == COMM_SUCCESS
    assert rig.port.setBaudRate(500000)
    assert rig.ph.ping(rig.port, 5)[:2] == (12, COMM_SUCCESS)
    assert rig.ph.ping(rig.port, 6)[1] == COMM_RX_TIMEOUT
    assert rig.write(5, 4, 1, 34) == (COMM_SUCCESS, 0)  # 57 143 bps, 0.8 % from 57 600: matches
    assert rig.ph.ping(rig.port, 5)[1] == COMM_RX_TIMEOUT
    assert rig.port.setBaudRate(57600)
    assert rig.ph.ping(rig.port, 5)[:2] == (12, COMM_SUCCESS)
    assert rig.write(5, 4, 1, 16) == (COMM_SUCCESS, 0)  # 117 647 bps, 2.1 % from 115 200
    assert rig.port.setBaudRate(115200)
    assert rig.ph.ping(rig.port, 5)[:2] == (12, COMM_SUCCESS)
    assert rig.write(5, 4, 1, 1) == (COMM_SUCCESS, 0)
    assert rig.port.setBaudRate(1000000)
    assert rig.ph.ping(rig.port, 5)[:2] == (12, COMM_SUCCESS)


def test_mismatched_baud_device_ignores_writes(rig):
    rig.table(8).set_value("baud_rate", 3)
    assert rig.write(BROADCAST_ID, 30, 2, 700)[0] == COMM_SUCCESS
    rig.sync()
    assert rig.table(8).value("goal_position") == 512
    assert rig.table(9).value("goal_position") == 700


# ------------------------------------------------------------------------- sync write, unknown instructions
def test_sync_write_of_18_goals_is_applied_and_ticks(rig):
    group = GroupSyncWrite(rig.port, rig.ph, 30, 2)
    goals = {dxl_id: 300 + 20 * dxl_id for dxl_id in SERVO_IDS}
    for dxl_id, goal in goals.items():
        assert group.addParam(dxl_id, [goal & 0xFF, goal >> 8])
    assert group.txPacket() == COMM_SUCCESS
    for dxl_id, goal in goals.items():
        value, result, error = rig.read(dxl_id, 36, 2)
        assert (value, result, error) == (goal, COMM_SUCCESS, 0)
    assert rig.ticks == 1
    assert rig.table(SENSOR_ID).value("light_center") == 0  # the AX-S1's address 30 is not touched


def test_sync_write_applies_per_device_rules(rig):
    rig.table(2).set_value("ccw_angle_limit", 400)
    group = GroupSyncWrite(rig.port, rig.ph, 30, 2)
    group.addParam(1, [0xF4, 0x01])  # 500
    group.addParam(2, [0xF4, 0x01])  # beyond ID 2's limit: refused silently
    group.addParam(77, [0xF4, 0x01])  # nobody
    assert group.txPacket() == COMM_SUCCESS
    assert rig.read(1, 30, 2)[0] == 500
    assert rig.read(2, 30, 2)[0] == 512


@pytest.mark.parametrize("instruction", [0x92, 0x82, 0x08, 0x55])
def test_unknown_instructions_get_the_instruction_error(rig, instruction):
    _, result, error = rig.raw(3, instruction, [0x00, 0x02, 3, 36])
    assert (result, error) == (COMM_SUCCESS, ERR_INSTRUCTION)


# ------------------------------------------------------------------------- framing
def _send_raw(rig, data):
    rig.port.clearPort()
    rig.port.writePort(bytes(data))
    rig.port.setPacketTimeoutMillis(50)
    rx, result = rig.ph.rxPacket(rig.port)
    return rx, result


def test_bad_checksum_gets_the_checksum_error(rig):
    packet = bytearray(instruction_packet(4, 3, [30, 100, 0]))
    packet[-1] ^= 0x5A
    rx, result = _send_raw(rig, packet)
    assert result == COMM_SUCCESS and rx[2] == 4 and rx[4] == ERR_CHECKSUM
    assert rig.table(4).value("goal_position") == 512  # not executed
    broadcast = bytearray(instruction_packet(BROADCAST_ID, 3, [30, 100, 0]))
    broadcast[-1] ^= 0x01
    assert _send_raw(rig, broadcast)[1] == COMM_RX_TIMEOUT
    rig.sync()
    assert rig.table(5).value("goal_position") == 512


def test_resynchronises_on_garbage(rig):
    garbage = b"\x00\x13\xff\x42\xff\xff\xff"  # ends in FF FF FF: the next header follows
    rx, result = _send_raw(rig, garbage + instruction_packet(6, 2, [0, 2])[2:])
    assert result == COMM_SUCCESS and rx[2] == 6 and rx[5:7] == [12, 0]
    rx, result = _send_raw(rig, b"\xff\xff\x00" + b"\x12\x34" + instruction_packet(7, 1))
    assert result == COMM_SUCCESS and rx[2] == 7
    # an incomplete packet is dropped after its bytes stop: the bus is usable again
    rig.port.writePort(b"\xff\xff\x03\x20\x03")
    time.sleep(0.05)
    assert rig.ph.ping(rig.port, 3)[:2] == (12, COMM_SUCCESS)


# ------------------------------------------------------------------------- alarms
def test_alarm_conditions_are_in_every_status(rig):
    t = rig.table(9)
    t.alarms = ERR_OVERLOAD
    assert rig.ph.ping(rig.port, 9)[1:] == (COMM_SUCCESS, ERR_OVERLOAD)
    t.set_value("present_temperature", 75)
    assert rig.read(9, 36, 2)[1:] == (COMM_SUCCESS, ERR_OVERLOAD | ERR_OVERHEAT)
    t.alarms = 0
    t.set_value("present_temperature", 40)
    t.set_value("present_voltage", 55)  # 5.5 V < 6.0 V
    assert rig.write(9, 25, 1, 1) == (COMM_SUCCESS, ERR_VOLTAGE)
    assert rig.write(9, 30, 2, 2000) == (COMM_SUCCESS, ERR_VOLTAGE | ERR_RANGE)
    t.set_value("present_voltage", 120)
    assert rig.ph.ping(rig.port, 9)[1:] == (COMM_SUCCESS, 0)


# ------------------------------------------------------------------------- faults
def test_fault_drop_status(rig):
    rig.faults.drop_status = 1.0
    assert rig.ph.ping(rig.port, 1)[1] == COMM_RX_TIMEOUT
    assert rig.write(2, 30, 2, 100)[0] == COMM_RX_TIMEOUT
    assert rig.table(2).value("goal_position") == 100  # executed, only the answer was lost
    rig.faults.drop_status = 0.5
    results = [rig.ph.read2ByteTxRx(rig.port, 1, 36)[1] for _ in range(16)]
    assert 0 < results.count(COMM_RX_TIMEOUT) < 16
    assert set(results) == {COMM_SUCCESS, COMM_RX_TIMEOUT}
    rig.faults.drop_status = 0.0
    assert rig.ph.ping(rig.port, 1)[1] == COMM_SUCCESS


def test_fault_corrupt_checksum(rig):
    rig.faults.corrupt_checksum = 1.0
    assert rig.read(1, 36, 2)[1] == COMM_RX_CORRUPT
    assert rig.ph.ping(rig.port, 2)[1] == COMM_RX_CORRUPT
    rig.faults.corrupt_checksum = 0.0
    assert rig.read(1, 36, 2)[1] == COMM_SUCCESS


def test_fault_silent_ids(rig):
    rig.faults.silent_ids = {3, 7}
    assert rig.ph.ping(rig.port, 3)[1] == COMM_RX_TIMEOUT
    assert rig.ph.ping(rig.port, 7)[1] == COMM_RX_TIMEOUT
    assert rig.ph.ping(rig.port, 4)[1] == COMM_SUCCESS
    group = GroupSyncWrite(rig.port, rig.ph, 30, 2)
    for dxl_id in (3, 4):
        group.addParam(dxl_id, [100, 0])
    group.txPacket()
    rig.sync()
    assert (rig.table(3).value("goal_position"), rig.table(4).value("goal_position")) == (512, 100)
    rig.faults.silent_ids = set()
    assert rig.ph.ping(rig.port, 3)[1] == COMM_SUCCESS


def _fastest_ping(rig, dxl_id, n=15):
    """The shortest of ``n`` pings (s): a load on the machine only makes pings slower, and the
    emulator never answers before the status's due time, so the fastest is its lower bound."""
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        assert rig.raw(dxl_id, 1)[1] == COMM_SUCCESS
        times.append(time.perf_counter() - t0)
    return min(times)


def test_fault_extra_latency_and_return_delay(rig, monkeypatch):
    monkeypatch.setattr(sdk_port, "LATENCY_TIMER", 16)  # ≥ 34 ms of patience for 10 ms of latency
    rig.table(1).set_value("return_delay_time", 0)
    fast = _fastest_ping(rig, 1)
    rig.table(1).set_value("return_delay_time", 250)
    default = _fastest_ping(rig, 1)
    assert default >= 500e-6 and default > fast  # 250 × 2 µs of return delay, never less
    rig.faults.extra_latency_s = 0.010
    slow = _fastest_ping(rig, 1, n=5)
    assert slow >= 0.0105  # and 10 ms of extra latency on top
    rig.faults.extra_latency_s = 0.0


def test_faults_from_spec():
    f = Faults.from_spec("drop=0.1,corrupt=0.05,latency=0.002,silent=3+7")
    assert (f.drop_status, f.corrupt_checksum, f.extra_latency_s, f.silent_ids) == (0.1, 0.05, 0.002, {3, 7})
    assert Faults.from_spec(str(f)) == f
    assert Faults.from_spec("none") == Faults() == Faults.from_spec(" ")
    assert Faults.from_spec("seed=4, silent=13").seed == 4
    for bad, words in [("drop=2", "probability"), ("bogus=1", "unknown fault"), ("silent=3,x", "key=value"),
                       ("silent=a+b", "IDs joined"), ("latency=-1", ">= 0"), ("drop", "key=value"),
                       ("silent=300", "0..253"), ("drop=0.1,drop=0.2", "twice"), ("latency=inf", "finite")]:
        with pytest.raises(ValueError, match=words):
            Faults.from_spec(bad)


def test_late_reply_faults_from_spec_and_the_late_reply_itself(small):
    f = Faults.from_spec("late=0.25,late_next=2,late_by=0.05")
    assert (f.late_status, f.late_next, f.late_by_s) == (0.25, 2, 0.05) and Faults.from_spec(str(f)) == f
    for bad, words in [("late=1.5", "probability"), ("late_next=-1", ">= 0"), ("late_by=-0.1", ">= 0"),
                       ("late_next=x", "an integer")]:
        with pytest.raises(ValueError, match=words):
            Faults.from_spec(bad)
    small.faults.late_by_s, small.faults.late_next = 0.2, 1  # past the SDK's 34 ms timeout
    assert small.ph.ping(small.port, 1)[1] == COMM_RX_TIMEOUT  # its status is still to come ...
    small.port.is_using = False
    time.sleep(0.3)
    assert small.port.getBytesAvailable() == 6  # ... and came later: one 6-byte status
    assert small.ph.ping(small.port, 1)[1] == COMM_SUCCESS and small.faults.late_next == 0


def test_faults_are_repeatable_with_a_seed(tmp_path):
    outcomes = []
    for _ in range(2):
        r = Rig([ax12(1)], tmp_path, faults=Faults(drop_status=0.5, seed=11))
        try:
            outcomes.append([r.raw(1, 1)[1] for _ in range(12)])
        finally:
            r.close()
    assert outcomes[0] == outcomes[1]
    assert COMM_SUCCESS in outcomes[0] and COMM_RX_TIMEOUT in outcomes[0]


# ------------------------------------------------------------------------- cable
def test_unplug_and_plug(rig):
    path = rig.path
    assert os.path.realpath(path).startswith("/dev/pts/")
    assert rig.ph.ping(rig.port, 1)[1] == COMM_SUCCESS
    rig.bus.unplug()
    assert not os.path.lexists(path)
    try:
        result = rig.ph.ping(rig.port, 1)[1]
    except PORT_ERRORS:
        result = None
    assert result != COMM_SUCCESS
    rig.port.is_using = False
    other = WaitingPort(path)
    with pytest.raises(serial.SerialException):
        other.openPort()
    rig.bus.unplug()  # idempotent
    rig.bus.plug()
    assert os.path.lexists(path) and rig.bus.path == path
    rig.port.closePort()
    assert rig.port.openPort()
    assert rig.ph.ping(rig.port, 1)[:2] == (12, COMM_SUCCESS)


def test_lifecycle(tmp_path):
    bus = EmulatedBus({1: ax12(1)}, link_dir=tmp_path / "dev")
    assert bus.path == str(tmp_path / "dev" / LINK_NAME)
    with bus:
        assert os.path.lexists(bus.path)
        assert bus.start() == bus.path  # idempotent
    assert not os.path.lexists(tmp_path / "dev" / LINK_NAME)
    bus.stop()  # idempotent
    with EmulatedBus([ax12(1)]) as own:
        path = own.path
        assert os.path.lexists(path)
    assert not os.path.exists(os.path.dirname(path))  # its own temporary directory is removed
    with pytest.raises(RuntimeError):
        EmulatedBus([ax12(1)]).path
    with pytest.raises(TypeError):
        EmulatedBus([object()])


def test_on_tick_runs_outside_table_locks(tmp_path):
    tables = [ax12(1), ax12(2)]
    free = []

    def on_tick():
        def probe():
            ok = all(t.lock.acquire(timeout=1.0) for t in tables)
            for t in tables:
                t.lock.release()
            free.append(ok)
        th = threading.Thread(target=probe)
        th.start()
        th.join()

    bus = EmulatedBus(tables, on_tick=on_tick, link_dir=tmp_path)
    port = WaitingPort(bus.start())
    try:
        assert port.openPort()
        ph = PacketHandler(1.0)
        group = GroupSyncWrite(port, ph, 30, 2)
        group.addParam(1, [0, 1])
        group.txPacket()
        assert ph.ping(port, 1)[1] == COMM_SUCCESS  # served after the tick
        assert free == [True]
    finally:
        port.closePort()
        bus.stop()


def test_concurrent_physics_writes(rig):
    t = rig.table(1)
    stop = threading.Event()

    def physics():
        k = 0
        while not stop.is_set():
            with t.lock:
                t.set_value("present_position", k % 1024)
                t.set_value("present_load", k % 2048)
            k += 1
            time.sleep(0.0002)

    th = threading.Thread(target=physics)
    th.start()
    try:
        for _ in range(50):
            data, result, error = rig.ph.readTxRx(rig.port, 1, 36, 6)
            assert (result, error) == (COMM_SUCCESS, 0)
            assert data[0] | data[1] << 8 <= 1023
    finally:
        stop.set()
        th.join()


def test_measure_read_round_trip(rig):
    rig.table(1).set_value("return_delay_time", 0)
    rt = measure_read_round_trip(rig.path, 1, 30, warmup=5)
    assert 0.16e-3 <= rt < 0.1  # at least the 16 bytes on the wire at 1 Mbps
