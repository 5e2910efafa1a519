"""The virtual Bioloid as users start it: the context manager, both clocks, and the
`sim bioloid` command printing its device path first, driven by the real dynamixel_sdk."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import dynamixel_sdk as sdk
import pybullet as p
import pytest

from onboard.robot.protocol import WaitingPort
from sim.bioloid.robots import kit_name
from sim.bioloid.server import VirtualBioloid
from sim.cli import main as sim_main

ADDR_TORQUE_ENABLE, ADDR_GOAL, ADDR_PRESENT = 24, 30, 36


@pytest.fixture
def fast_timeouts(monkeypatch):
    # The SDK's own 16 ms (34 ms per packet timeout): lower values time out on a loaded
    # 2-core machine, where the SDK's busy polling and the emulated bus share the CPU.
    monkeypatch.setattr(sdk.port_handler, "LATENCY_TIMER", 16)


def _open(path: str):
    port, packet = WaitingPort(path), sdk.PacketHandler(1.0)  # onboard's: waits in select, no spinning
    assert port.openPort() and port.setBaudRate(1_000_000)
    return port, packet


def _read_position(packet, port, dxl_id: int) -> int:
    value, result, _ = packet.read2ByteTxRx(port, dxl_id, ADDR_PRESENT)
    assert result == sdk.COMM_SUCCESS, packet.getTxRxResult(result)
    return value


def test_lockstep_physics_moves_only_on_sync_writes(fast_timeouts):
    with VirtualBioloid("king-spider", clock="lockstep") as robot:
        port, packet = _open(robot.port)
        try:
            start = robot.world.sim_time
            for dxl_id in range(1, 19):
                assert packet.write1ByteTxRx(port, dxl_id, ADDR_TORQUE_ENABLE, 1)[0] == sdk.COMM_SUCCESS
            before = _read_position(packet, port, 13)
            assert robot.world.sim_time == start  # reads and plain writes do not advance time
            sync = sdk.GroupSyncWrite(port, packet, ADDR_GOAL, 2)
            goal = before + 60
            for dxl_id in range(1, 19):
                sync.addParam(dxl_id, [goal & 0xFF, goal >> 8])
            for _ in range(10):
                assert sync.txPacket() == sdk.COMM_SUCCESS
            expected = start + 10 * robot.control_period
            deadline = time.monotonic() + 10  # a sync write has no reply: wait for the bus to serve all ten
            while robot.world.sim_time < expected - 1e-9 and time.monotonic() < deadline:
                time.sleep(0.01)
            time.sleep(0.05)
            assert robot.world.sim_time == pytest.approx(expected)  # ten ticks, and no more
            assert abs(_read_position(packet, port, 13) - goal) < abs(before - goal)
        finally:
            port.closePort()


def test_realtime_clock_follows_the_wall_clock():
    with VirtualBioloid("king-spider", clock="realtime") as robot:
        start_sim, start_wall = robot.world.sim_time, time.monotonic()
        time.sleep(0.5)
        elapsed_sim, elapsed_wall = robot.world.sim_time - start_sim, time.monotonic() - start_wall
    assert elapsed_sim == pytest.approx(elapsed_wall, abs=0.15)


@pytest.mark.skipif(not hasattr(os, "sched_getscheduler"), reason="no POSIX scheduling here")
def test_realtime_clock_runs_the_bus_and_the_physics_in_fifo_where_permitted():
    with VirtualBioloid("king-spider", clock="realtime", rt_priority=30) as robot:
        deadline = time.monotonic() + 5
        while robot.bus.scheduling is None and time.monotonic() < deadline:
            time.sleep(0.01)
        if not robot.scheduling.fifo:
            pytest.skip(f"this machine: {robot.scheduling}")
        assert robot.bus.scheduling.fifo
        for thread, priority in ((robot.bus._thread, 30), (robot._thread, 29)):
            assert os.sched_getscheduler(thread.native_id) == os.SCHED_FIFO
            assert os.sched_getparam(thread.native_id).sched_priority == priority
    with VirtualBioloid("king-spider", clock="lockstep", rt_priority=30) as robot:
        assert robot.scheduling is None and robot.bus.rt_priority == 0  # lockstep keeps no deadline


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="robot"):
        VirtualBioloid("hexapod")
    with pytest.raises(ValueError, match="clock"):
        VirtualBioloid(clock="fast")


def test_sim_bioloid_command_prints_the_device_path_first(fast_timeouts, tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "sim.cli", "bioloid", "--clock", "lockstep", "--link-dir",
                             str(tmp_path)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        path = proc.stdout.readline().strip()
        assert path == str(tmp_path / "ttyDXL") and os.path.exists(path)
        port, packet = _open(path)
        try:
            model, result, _ = packet.ping(port, 100)
            assert result == sdk.COMM_SUCCESS and model == 13
            proc.stdin.write("unplug\n")
            proc.stdin.flush()
            deadline = time.monotonic() + 5
            while os.path.exists(path) and time.monotonic() < deadline:
                time.sleep(0.05)
            assert not os.path.exists(path)
        finally:
            port.closePort()
        proc.stdin.write("plug\n")
        proc.stdin.flush()
        deadline = time.monotonic() + 5
        while not os.path.exists(path) and time.monotonic() < deadline:
            time.sleep(0.05)
        port, packet = _open(path)
        try:
            assert packet.ping(port, 1)[1] == sdk.COMM_SUCCESS
        finally:
            port.closePort()
        proc.stdin.write("bogus command\n")
        proc.stdin.flush()
        time.sleep(0.5)  # let the command thread answer before the stop
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
        assert "unknown command" in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()


def test_wall_touch_is_reported_once_until_the_robot_is_carried_back():
    events: list[str] = []
    with VirtualBioloid("king-spider", clock="lockstep", on_event=events.append) as robot:
        for dxl_id in robot.world.robot.servo_ids:  # holding the initial pose (limp, it would lie down: a fall)
            robot.world.tables[dxl_id].set_value("torque_enable", 1)
        robot.tick(3)
        assert events == []  # 0.4 m from the wall, standing
        robot.world.set_wall_distance(0.005)
        robot.world.push((40.0, 0.0, 0.0), seconds=0.3)  # shoved into the wall
        robot.tick(3)
        assert events == ["wall"]
        robot.tick(3)
        assert events == ["wall"]  # still touching: no second press
        robot.carry_to_start()
        robot.tick(3)
        assert events == ["wall"]  # back at 5 mm from the wall, not touching
        robot.world.push((40.0, 0.0, 0.0), seconds=0.3)
        robot.tick(3)
        assert events == ["wall", "wall"]


def test_a_turn_over_is_reported_once_until_the_robot_is_carried_back():
    events: list[str] = []
    with VirtualBioloid("king-spider", clock="lockstep", on_event=events.append) as robot:
        for dxl_id in robot.world.robot.servo_ids:
            robot.world.tables[dxl_id].set_value("torque_enable", 1)
        robot.tick(3)
        assert not robot.world.turned_over() and events == []
        robot.world.push((0.0, 0.0, 60.0), seconds=0.05)  # tossed up ...
        robot.tick(1)
        linear = p.getBaseVelocity(robot.world.body, physicsClientId=robot.world.client)[0]
        p.resetBaseVelocity(robot.world.body, linear, [25.0, 0.0, 0.0], physicsClientId=robot.world.client)  # ... rolling
        robot.tick(10)
        assert robot.world.turned_over()
        assert events.count("over") == 1 and "fell" in events  # on its back: fallen too, each reported once
        robot.carry_to_start()
        robot.tick(3)
        assert not robot.world.turned_over() and events.count("over") == 1


# ---------------------------------------------------------------------------------- issue 15
SHIPPED_DESCRIPTIONS = Path(__file__).resolve().parents[2] / "onboard" / "robot"


def _renamed_copy(tmp_path, kit: str, new_name: str) -> Path:
    text = (SHIPPED_DESCRIPTIONS / f"{kit.replace('-', '_')}.toml").read_text()
    copy = tmp_path / f"{new_name}.toml"
    copy.write_text(text.replace(f'name = "{kit}"', f'name = "{new_name}"'))
    return copy


def test_a_renamed_description_stands_for_the_kit_it_describes(tmp_path):
    spider, dino = _renamed_copy(tmp_path, "king-spider", "my-robot"), _renamed_copy(tmp_path, "dinosaur", "rex")
    assert (kit_name(str(spider)), kit_name(str(dino)), kit_name("king_spider")) == ("king-spider", "dinosaur",
                                                                                      "king-spider")
    with VirtualBioloid(str(spider), clock="lockstep") as robot:  # the real path: world, bus, tables
        assert robot.robot == "king-spider" and sorted(robot.world.tables) == [*range(1, 19), 100]
    other = tmp_path / "other.toml"
    other.write_text(spider.read_text().replace("{ id = 18,", "{ id = 42,"))
    with pytest.raises(ValueError, match=f"{other}: its servo IDs .* not those of a kit"):
        kit_name(str(other))


BAD_BIOLOID_OPTIONS = [(["--robot", "nonsense"], "--robot nonsense"), (["--control-period", "0"], "--control-period 0"),
                       (["--control-period", "nan"], "--control-period nan"),
                       (["--wall-distance", "-1"], "--wall-distance -1"), (["--seed", "-2"], "--seed -2"),
                       (["--link-dir", "/no/such/dir"], "--link-dir /no/such/dir"),
                       (["--faults", "drop=2"], "--faults drop=2"), (["--rt-priority", "100"], "--rt-priority 100")]


@pytest.mark.parametrize("argv, named", BAD_BIOLOID_OPTIONS, ids=[" ".join(a) for a, _ in BAD_BIOLOID_OPTIONS])
def test_sim_bioloid_refuses_each_bad_option_in_one_line(capsys, argv, named):
    assert sim_main(["bioloid", *argv]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"sim bioloid: {named}"), lines


def test_sim_bioloid_help_states_the_exit_codes():
    from sim.cli import build_parser

    bioloid = build_parser()._subparsers._group_actions[0].choices["bioloid"]
    text = " ".join(bioloid.format_help().split())
    assert "exit codes: 0 stopped by quit, Ctrl-C or SIGTERM" in text and "2 bad input" in text


BAD_COMMANDS = ["overheat 100 on", "overload 100 off", "overheat x on", "overheat 19 on", "overheat 3 maybe",
                "place -1", "place nan", "place far", "faults drop=5", "faults", "carry now", "bogus", "status now"]


def test_the_console_answers_every_bad_command_with_an_error_line_and_quit_still_works(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "sim.cli", "bioloid", "--clock", "lockstep", "--link-dir",
                             str(tmp_path)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout.readline().strip() == str(tmp_path / "ttyDXL")
        # after every bad command a good one: its answer shows the command thread lived on
        script = "".join(f"{bad}\noverheat 3 off\n" for bad in BAD_COMMANDS) + "status\nquit\n"
        _, err = proc.communicate(script, timeout=60)  # quit ends the process by itself
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0
    assert "Traceback" not in err
    errors = [line for line in err.splitlines() if line.startswith("error: ")]
    assert len(errors) == len(BAD_COMMANDS), errors
    assert "100 is not an AX-12 of the virtual king-spider" in errors[0]
    assert err.count("overheat 3 off") == len(BAD_COMMANDS) and "t = " in err
