"""The virtual CM-5 in front of the emulated bus: manage mode, pass-through, 57 600 baud.

No physics: the bus alone, driven through the controller with pyserial (the terminal side)
and the real dynamixel_sdk (the Protocol 1.0 side). The only timing asserted is a lower
bound the byte time guarantees, whatever the machine's load.
"""
from __future__ import annotations

import os
import subprocess
import sys
import time

import dynamixel_sdk as sdk
import pytest
import serial

from onboard.robot.protocol import WaitingPort
from sim.bioloid.bus import EmulatedBus
from sim.bioloid.cm5 import BAUD, LINK_NAME, PROMPT, TOSS_REPLY, VirtualCM5
from sim.bioloid.controltable import ax12, axs1

BYTE_S = 10 / BAUD
ADDR_GOAL, ADDR_PRESENT = 30, 36


@pytest.fixture(autouse=True)
def sdk_timeouts(monkeypatch):
    monkeypatch.setattr(sdk.port_handler, "LATENCY_TIMER", 16)  # as tests/sim/test_bus.py: holds under load


@pytest.fixture
def bus(tmp_path):
    with EmulatedBus([ax12(i) for i in range(1, 19)] + [axs1(100)], link_dir=tmp_path) as b:
        yield b


@pytest.fixture
def controller(bus):
    c = VirtualCM5(bus)
    c.start()
    yield c
    c.stop()


def _terminal(path: str, baud: int = BAUD) -> serial.Serial:
    return serial.Serial(path, baud, timeout=0.05)


def _read_until(port: serial.Serial, text: bytes, seconds: float = 5.0) -> bytes:
    got = bytearray()
    deadline = time.monotonic() + seconds
    while text not in got and time.monotonic() < deadline:
        got += port.read(256)
    return bytes(got)


def _sdk(path: str):
    # onboard's port (the SDK, waiting in select): the SDK's own busy-polls from this thread and
    # starves the controller's and the bus's threads in this process (tests/sim/test_bus.py)
    port, packet = WaitingPort(path), sdk.PacketHandler(1.0)
    assert port.openPort() and port.setBaudRate(BAUD)
    return port, packet


@pytest.fixture
def through(controller):
    """(port, packet) of dynamixel_sdk on the controller, switched to pass-through from its terminal."""
    with _terminal(controller.path) as term:
        term.write(b"t\r")
        _read_until(term, TOSS_REPLY)
    port, packet = _sdk(controller.path)
    yield port, packet
    port.is_using = False
    port.closePort()


def test_manage_mode_echoes_and_prompts_then_t_enters_pass_through(bus, controller):
    assert controller.path.endswith(LINK_NAME) and os.path.dirname(controller.path) == os.path.dirname(bus.path)
    with _terminal(controller.path) as term:
        term.write(b"help\r")
        assert _read_until(term, PROMPT) == b"help" + PROMPT  # the echo, then the prompt on a new line
        assert not controller.pass_through
        term.write(b"t\r")
        assert _read_until(term, TOSS_REPLY) == b"t" + TOSS_REPLY
        assert controller.pass_through
        term.write(b"t\r")  # in pass-through this is bytes for the servos: no echo, no prompt
        time.sleep(0.2)
        assert term.read(256) == b""
    assert bus.packets == 0  # nothing reached the servos yet


def test_pass_through_relays_protocol_1_at_the_byte_time(through):
    port, packet = through
    assert packet.ping(port, 100) == (13, sdk.COMM_SUCCESS, 0)
    sync = sdk.GroupSyncWrite(port, packet, ADDR_GOAL, 2)
    for dxl_id in range(1, 19):
        sync.addParam(dxl_id, [(500 + dxl_id) & 0xFF, (500 + dxl_id) >> 8])
    assert sync.txPacket() == sdk.COMM_SUCCESS
    time.sleep(62 * BYTE_S)  # the sync write's bytes are on the 57 600 baud cable
    assert packet.read2ByteTxRx(port, 18, ADDR_GOAL) == (518, sdk.COMM_SUCCESS, 0)
    start = time.perf_counter()
    value, result, _ = packet.read2ByteTxRx(port, 3, ADDR_PRESENT)
    elapsed = time.perf_counter() - start
    assert result == sdk.COMM_SUCCESS and value == 512
    assert elapsed >= 16 * BYTE_S  # 8 bytes out and 8 back at 174 µs each: ≥ 2.8 ms


def test_a_client_at_the_wrong_speed_is_garbage_to_the_controller(controller):
    with _terminal(controller.path, baud=1_000_000) as term:
        term.write(b"t\r")
        time.sleep(0.3)
        assert term.read(256) == b""
    assert not controller.pass_through


def test_manage_only_controller_never_enters_pass_through(bus):
    controller = VirtualCM5(bus, enters_pass_through=False)
    controller.start()
    try:
        with _terminal(controller.path) as term:
            term.write(b"t\r")
            assert _read_until(term, PROMPT) == b"t" + PROMPT
        port, packet = _sdk(controller.path)
        try:  # a ping comes back as its own echo: a "status" whose error byte is PING (1)
            model, result, error = packet.ping(port, 1)
            assert not (result == sdk.COMM_SUCCESS and error == 0)
        finally:
            port.closePort()
        assert not controller.pass_through and bus.packets == 0
    finally:
        controller.stop()


def test_the_servo_cable_can_be_pulled_behind_the_controller(bus, controller, through):
    port, packet = through
    assert packet.ping(port, 1)[1] == sdk.COMM_SUCCESS
    bus.unplug()
    assert packet.ping(port, 1)[1] == sdk.COMM_RX_TIMEOUT  # the controller's own cable is still there
    port.is_using = False
    bus.plug()
    deadline = time.monotonic() + 10
    while packet.ping(port, 1)[1] != sdk.COMM_SUCCESS:  # the relay reconnects
        port.is_using = False
        assert time.monotonic() < deadline, "the controller did not reach the plugged-in bus"
    assert controller.pass_through  # unplugging the servos is no power cycle


def test_stop_is_the_power_switch(controller):
    path = controller.path
    controller.stop()
    assert not os.path.exists(path)


def test_sim_bioloid_with_a_controller_prints_its_cable_first(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "sim.cli", "bioloid", "--clock", "lockstep", "--controller", "cm5",
                             "--link-dir", str(tmp_path)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    try:
        path = proc.stdout.readline().strip()
        assert path == str(tmp_path / LINK_NAME) and os.path.exists(path)
        with _terminal(path) as term:
            term.write(b"t\r")
            assert TOSS_REPLY in _read_until(term, TOSS_REPLY)
        proc.stdin.write("quit\n")
        proc.stdin.flush()
        assert proc.wait(timeout=30) == 0
        assert not os.path.exists(path)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
