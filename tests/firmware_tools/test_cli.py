"""firmware-tools against the virtual King Spider (real dynamixel_sdk on the emulated bus's pty)."""
from __future__ import annotations

import io
import json
import re
import time
from pathlib import Path

import pytest

from firmware_tools import fields as F
from firmware_tools.cli import latency_timer_check, main
from sim.bioloid.faults import SWITCHABLE, Faults

SERVOS = range(1, 19)


def test_baud_helpers():
    assert F.baud_value(1_000_000) == 1 and F.baud_value(57600) == 34 and F.baud_value(115200) == 16
    assert F.baud_value(1_500_000) is None
    assert F.port_rate(34) == 57600 and F.port_rate(4) is None


def test_help_everywhere(capsys):
    assert main(["--help"]) == 0
    for cmd in ("scan", "read", "write", "dump", "torque", "move", "set-id", "set-baud", "setup", "health", "doctor",
                "identify", "ir-calibrate"):
        assert main([cmd, "--help"]) == 0
        text = capsys.readouterr().out
        assert "--port" in text and "--link {direct,cm5}" in text, cmd


def test_scan_finds_servos_and_the_ax_s1(cli, no_torque):
    t0 = time.monotonic()
    code, found, _ = cli("scan", "--passes", "4", json_out=True)  # later passes: replies lost to a loaded machine
    elapsed = time.monotonic() - t0
    print(f"scan of IDs 0-252 at 1 Mbps: {elapsed:.2f} s")
    assert code == 0
    by_id = {d["id"]: d for d in found}
    assert set(by_id) == set(SERVOS) | {100}
    assert by_id[100]["model"] == 13 and by_id[3]["model"] == 12
    for key in ("firmware", "baud", "return_delay", "cw_limit", "ccw_limit", "status_return_level"):
        assert key in by_id[3]
    assert by_id[3]["baud"] == 1_000_000 and by_id[100]["cw_limit"] is None
    assert no_torque()


@pytest.mark.parametrize("faults", ["drop=0.2", "corrupt=0.05", "late=0.2,late_by=0.05"])
def test_scan_on_a_faulty_bus_finds_everything_and_counts_the_bad_replies(cli, vb, faults):
    """Issue 15: with 5 % corrupt replies `scan` exited 3 and printed nothing. Faults from
    power-on; late replies come 50 ms after the sweep's ≈ 6 ms timeout, in other IDs' pings."""
    new = Faults.from_spec(faults + ",seed=2")
    for name in SWITCHABLE:
        setattr(vb.faults, name, getattr(new, name))
    code, found, err = cli("scan", "--ids", "0-30,95-105", "--passes", "8", json_out=True)
    assert code == 0, err
    assert sorted(d["id"] for d in found) == sorted(SERVOS) + [100]
    if "drop" not in faults:  # a lost reply is silence, not a bad reply; the count goes beside the JSON
        assert re.search(r"[1-9]\d* bad replies \(corrupt, late or foreign\) discarded", err), err


def test_scan_all_bauds_finds_a_moved_servo(cli, vb):
    vb.world.tables[5].set_value("baud_rate", 34)  # 57 143 bps
    code, found, _ = cli("scan", "--all-bauds", "--ids", "1-6,100", "--scan-latency-ms", "10", json_out=True)
    assert code == 0
    assert {(d["id"], d["baud"]) for d in found if d["id"] == 5} == {(5, 57143)}
    assert {d["id"] for d in found if d["baud"] == 1_000_000} == {1, 2, 3, 4, 6, 100}


def test_read_write_dump(cli, vb, no_torque):
    code, out, _ = cli("write", "--id", "3", "return_delay_time", "7")
    assert code == 0 and vb.world.tables[3].value("return_delay_time") == 7
    code, out, _ = cli("read", "--id", "3", "return_delay_time", json_out=True)
    assert code == 0 and out["value"] == 7
    code, out, _ = cli("read", "--id", "100", "ir_center", json_out=True)
    assert code == 0 and 0 <= out["value"] <= 255
    code, out, _ = cli("dump", "--id", "3", json_out=True)
    names = {r["name"]: r["value"] for r in out["fields"]}
    assert code == 0 and names["return_delay_time"] == 7 and names["model_number"] == 12 and len(names) == len(F.AX12)
    code, out, _ = cli("dump", "--id", "100")
    assert code == 0 and "ir_center" in out
    assert no_torque()


def test_bad_input_is_one_line_exit_2(cli):
    for argv in (("read", "--id", "300", "goal_position"), ("read", "--id", "3", "no_such_field"),
                 ("write", "--id", "3", "present_position", "3"), ("write", "--id", "3", "torque_enable", "7"),
                 ("scan", "--baud", "1500000"), ("set-baud", "--id", "3", "--baud", "400000"),
                 ("write", "--id", "3", "id", "4")):
        code, _, err = cli(*argv)
        assert code == 2, argv
        assert err.count("\n") == 1 and "error" in err, argv
    assert main(["read", "--id", "x", "goal_position"]) == 2


def test_missing_port_and_missing_servo_exit_3(cli, vb, capsys, tmp_path):
    assert main(["read", "--port", str(tmp_path / "ttyNOPE"), "--id", "3", "goal_position"]) == 3
    assert "no such port" in capsys.readouterr().err
    vb.bus.faults.silent_ids = {5}
    code, _, err = cli("read", "--id", "5", "goal_position")
    assert code == 3 and "servo 5 does not answer" in err and "scan" in err
    code, _, err = cli("setup", "--yes")
    assert code == 3 and "5" in err
    assert vb.world.tables[1].value("return_delay_time") == 250  # nothing written


def test_torque_on_off(cli, vb, no_torque):
    assert cli("torque", "on", "--id", "4")[0] == 0
    assert vb.world.tables[4].value("torque_enable") == 1  # asked for: stays on
    assert cli("torque", "on", "--all", "--robot", "king-spider")[0] == 0
    assert all(vb.world.tables[i].value("torque_enable") == 1 for i in SERVOS)
    assert cli("torque", "off", "--all")[0] == 0
    assert no_torque()


def test_move_clamps_and_leaves_torque_off(cli, vb, no_torque):
    code, out, _ = cli("move", "--id", "1", "--deg", "10", "--speed", "300", json_out=True)
    cw, ccw = vb.world.tables[1].value("cw_angle_limit"), vb.world.tables[1].value("ccw_angle_limit")
    assert code == 0 and out["clamped"] and out["goal"] == ccw and out["cw_limit"] == cw
    assert vb.world.tables[1].value("goal_position") == ccw
    assert vb.world.tables[1].value("moving_speed") == 300
    assert no_torque()
    code, out, _ = cli("move", "--id", "3", "--deg", "20", "--hold", json_out=True)
    assert code == 0 and not out["clamped"] and vb.world.tables[3].value("torque_enable") == 1
    assert abs(out["present"] - F.deg_to_raw(20)) <= 8


def _losing_torque_off_writes(monkeypatch, dxl_id: int, lost: int | None):
    """Link.write with the first ``lost`` torque-off writes to ``dxl_id`` lost on the way (None:
    all of them): the servo keeps its torque, as one whose packets a bad cable drops would."""
    from firmware_tools.link import Link

    write, dropped = Link.write, []

    def lossy(self, i, name, value, **kwargs):
        if i == dxl_id and name == "torque_enable" and value == 0 and (lost is None or len(dropped) < lost):
            dropped.append(i)
            return
        write(self, i, name, value, **kwargs)

    monkeypatch.setattr(Link, "write", lossy)
    return dropped


def test_torque_off_is_read_back_and_written_again(cli, vb, monkeypatch, no_torque):
    dropped = _losing_torque_off_writes(monkeypatch, 3, lost=1)
    code, out, err = cli("move", "--id", "3", "--deg", "20", json_out=True)
    assert code == 0 and out["torque"] == "off" and dropped == [3], err
    assert no_torque()  # the read-back saw torque on and wrote it again


def test_torque_off_that_never_confirms_is_a_device_fault_naming_the_servo(cli, vb, monkeypatch):
    dropped = _losing_torque_off_writes(monkeypatch, 3, lost=None)
    code, _, err = cli("move", "--id", "3", "--deg", "20")
    assert code == 3 and len(dropped) == 3 and vb.world.tables[3].value("torque_enable") == 1
    assert err.count("\n") == 1 and "torque is NOT confirmed off for ID(s) 3" in err and "power off" in err
    monkeypatch.undo()
    assert cli("torque", "off", "--all")[0] == 0


def test_torque_off_on_exit_after_an_error_names_the_servo_and_keeps_the_error(vb, monkeypatch, capsys):
    from firmware_tools.common import torque_off_on_exit
    from firmware_tools.link import Link

    _losing_torque_off_writes(monkeypatch, 3, lost=None)
    with Link(vb.port, 1_000_000, latency_ms=50).open() as link:
        link.write(3, "torque_enable", 1)
        with pytest.raises(RuntimeError, match="the block's own"):
            with torque_off_on_exit(link, [1, 3]):
                raise RuntimeError("the block's own error")
    assert "torque is NOT confirmed off for ID(s) 3 " in capsys.readouterr().err
    assert vb.world.tables[1].value("torque_enable") == 0  # the other one went off


def test_set_id_takes_effect_and_refuses_clash(cli):
    code, _, err = cli("set-id", "--id", "5", "--new", "6")
    assert code == 2 and "already taken" in err
    code, out, _ = cli("set-id", "--id", "5", "--new", "30", json_out=True)
    assert code == 0 and out["verified"]
    assert cli("read", "--id", "5", "model_number")[0] == 3  # old ID silent
    code, out, _ = cli("read", "--id", "30", "model_number", json_out=True)
    assert code == 0 and out["value"] == 12


def test_set_baud_takes_effect(cli, vb):
    code, out, _ = cli("set-baud", "--id", "7", "--baud", "57600", json_out=True)
    assert code == 0 and out["verified"] and vb.world.tables[7].value("baud_rate") == 34
    assert cli("read", "--id", "7", "id")[0] == 3  # silent at 1 Mbps
    code, out, _ = cli("read", "--baud", "57600", "--id", "7", "id", json_out=True)
    assert code == 0 and out["value"] == 7
    code, _, err = cli("set-baud", "--id", "3", "--baud", "1200000")
    assert code == 2 and "cannot run" in err


def test_set_baud_refuses_an_id_clash_at_the_new_rate(cli, vb):
    vb.world.tables[8].set_value("id", 9)
    vb.world.tables[8].set_value("baud_rate", 3)  # another "ID 9" at 500 kbps
    code, _, err = cli("set-baud", "--id", "9", "--baud", "500000")
    assert code == 2 and "clash" in err
    assert vb.world.tables[9].value("baud_rate") == 1


def _unset(vb):
    for i in SERVOS:
        t = vb.world.tables[i]
        t.set_value("cw_angle_limit", 0)
        t.set_value("status_return_level", 2)
        t.set_value("cw_compliance_slope", 64)


def test_setup_diff_prompt_no_writes_nothing(cli, vb, monkeypatch, no_torque):
    _unset(vb)
    monkeypatch.setattr("sys.stdin", io.StringIO("n\n"))
    code, out, _ = cli("setup", "--robot", "king-spider")
    assert code == 1 and "nothing written" in out and "cw_angle_limit" in out and "[y/N]" in out
    assert vb.world.tables[1].value("cw_angle_limit") == 0
    assert vb.world.tables[1].value("return_delay_time") == 250
    assert no_torque()


def test_setup_prompt_yes_writes_and_verifies(cli, vb, monkeypatch, no_torque):
    _unset(vb)
    monkeypatch.setattr("sys.stdin", io.StringIO("y\n"))
    code, out, _ = cli("setup", "--robot", "king-spider")
    assert code == 0 and "verified" in out
    t1 = vb.world.tables[1]
    assert t1.value("cw_angle_limit") == F.deg_to_raw(-45) and t1.value("ccw_angle_limit") == F.deg_to_raw(-20)
    assert all(vb.world.tables[i].value("return_delay_time") == 0 for i in [*SERVOS, 100])
    assert all(vb.world.tables[i].value("cw_compliance_slope") == 32 for i in SERVOS)
    assert no_torque()
    code, out, _ = cli("setup", "--yes", json_out=True)  # idempotent
    assert code == 0 and out["changes"] == [] and out["verified"]


def test_setup_through_a_pseudo_terminal(vb, spawn, no_torque):
    """The prompt as a user sees it: the command in a child process on a pty; 'y' is typed."""
    _unset(vb)
    session = spawn("setup")
    session.answer(r"\[y/N\]", "y")
    assert session.wait() == 0, session.text
    assert "verified" in session.text
    assert vb.world.tables[1].value("cw_angle_limit") == F.deg_to_raw(-45)
    assert no_torque()


def test_health_flags_alarm_shutdown(cli, vb, no_torque):
    code, rows, _ = cli("health", "--robot", "king-spider", json_out=True)
    assert code == 0 and all(r["problems"] == [] for r in rows) and len(rows) == 19
    t3 = vb.world.tables[3]
    vb.world.inject_overheat(3)  # +10 °C/s: past the 70 °C limit within seconds → alarm shutdown
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not (t3.value("torque_limit") == 0 and t3.alarm_bits() & 4):
        time.sleep(0.2)
    assert t3.value("torque_limit") == 0
    code, rows, _ = cli("health", "--robot", "king-spider", json_out=True)
    r3 = next(r for r in rows if r["id"] == 3)
    assert code == 1 and r3["shutdown"] and "overheating" in r3["alarms"] and r3["problems"]
    assert all(r["problems"] == [] for r in rows if r["id"] != 3)
    assert no_torque()


def test_health_flags_voltage(cli, vb, monkeypatch, no_torque):
    volts = vb.world.tables[4].value("present_voltage") / 10  # the physics owns it: move the range instead
    monkeypatch.setattr("firmware_tools.cli.VOLTAGE_RANGE", (volts + 0.5, 12.6))
    code, out, _ = cli("health", "--robot", "king-spider")
    assert code == 1 and f"voltage {volts:.1f} V outside" in out
    assert no_torque()


def test_health_reports_a_silent_servo(cli, vb):
    vb.bus.faults.silent_ids = {5}
    code, out, err = cli("health", "--robot", "king-spider")
    assert code == 3 and "no answer" in out and "5" in err


def test_doctor_on_the_pty(cli, vb, no_torque):
    code, checks, _ = cli("doctor", json_out=True)
    by = {c["check"]: c for c in checks}
    assert by["port"]["status"] == "ok" and by["latency_timer"]["status"] == "n/a"
    assert by["devices"]["status"] == "ok" and "median_ms" in by["round_trip"]
    assert code in (0, 1)  # round trip may warn on a loaded machine; return delay 250 warns
    assert by["return_delay"]["status"] == "warn"
    cycle = by["cycle"]  # the tick's bus work at 1 Mbps: wire time 157 bytes × 10 µs at least
    assert cycle["link"] == "direct" and cycle["status"] in ("ok", "warn") and cycle["cycle_p50_us"] >= 1570
    assert no_torque()
    vb.bus.faults.silent_ids = {13}
    code, out, _ = cli("doctor")
    assert code == 3 and "13" in out and "fix:" in out
    assert main(["doctor", "--port", "/dev/ttyNOPE0"]) == 3


def test_doctor_does_not_time_the_cycle_with_torque_on(cli, vb):
    """The measurement writes goals: with torque on somewhere it is skipped, and torque stays as it was."""
    t3 = vb.world.tables[3]
    t3.set_value("torque_enable", 1)
    goals = {i: vb.world.tables[i].value("goal_position") for i in SERVOS}
    code, checks, _ = cli("doctor", "--reads", "5", "--latency-ms", "50", json_out=True)
    cycle = {c["check"]: c for c in checks}.get("cycle")
    assert cycle, checks
    assert code == 1 and cycle["status"] == "warn" and "not measured" in cycle["detail"] and "torque off" in cycle["fix"]
    assert t3.value("torque_enable") == 1 and {i: vb.world.tables[i].value("goal_position") for i in SERVOS} == goals


def test_latency_timer_check(tmp_path):
    d = tmp_path / "ttyUSB0"
    d.mkdir()
    (d / "latency_timer").write_text("16\n")
    port = tmp_path / "dev" / "ttyUSB0"
    port.parent.mkdir()
    port.write_text("")
    c = latency_timer_check(str(port), sysfs=tmp_path)
    assert c["status"] == "warn" and 'ATTR{latency_timer}="1"' in c["fix"]
    (d / "latency_timer").write_text("1\n")
    assert latency_timer_check(str(port), sysfs=tmp_path)["status"] == "ok"
    (d / "latency_timer").unlink()  # not an FTDI: wrong for a U2D2, common on a CM-5's cable
    assert latency_timer_check(str(port), sysfs=tmp_path)["status"] == "warn"
    assert latency_timer_check(str(port), sysfs=tmp_path, link="cm5")["status"] == "n/a"


# ---------------------------------------------------------------------------------- issue 15
BAD_OPTIONS = [
    (["scan", "--baud", "0"], "--baud 0"), (["scan", "--baud", "nan"], "--baud nan"),
    (["scan", "--passes", "0"], "--passes 0"), (["scan", "--latency-ms", "-1"], "--latency-ms -1"),
    (["scan", "--scan-latency-ms", "0"], "--scan-latency-ms 0"),
    (["set-baud", "--id", "1", "--baud", "57600", "--current-baud", "0"], "--current-baud 0"),
    (["move", "--id", "1", "--deg", "nan"], "--deg nan"), (["move", "--id", "1", "--deg", "0", "--timeout", "0"],
                                                         "--timeout 0"),
    (["move", "--id", "1", "--deg", "0", "--tolerance", "-1"], "--tolerance -1"),
    (["setup", "--margin", "300"], "--margin 300"), (["setup", "--slope", "0"], "--slope 0"),
    (["setup", "--torque-limit", "2000"], "--torque-limit 2000"),
    (["doctor", "--reads", "0"], "--reads 0"), (["doctor", "--cycles", "0"], "--cycles 0"),
    (["doctor", "--max-rtt-ms", "-3"], "--max-rtt-ms -3"),
    (["identify", "--amplitude-deg", "0"], "--amplitude-deg 0"), (["identify", "--cycles", "0"], "--cycles 0"),
    (["ir-calibrate", "--interval", "-1"], "--interval -1"),
]


@pytest.mark.parametrize("argv, named", BAD_OPTIONS, ids=[" ".join(a) for a, _ in BAD_OPTIONS])
def test_each_bad_option_is_refused_in_one_line_before_the_port_is_opened(capsys, argv, named):
    assert main([*argv, "--port", "/dev/ttyNOPE0"]) == 2  # a port that is not there: the option is checked first
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"firmware-tools {argv[0]}: error: {named}: give"), lines


def test_every_firmware_tools_help_states_the_exit_codes():
    from firmware_tools.cli import build_parser

    parser = build_parser()
    for name, sub in {"firmware-tools": parser, **parser._subparsers._group_actions[0].choices}.items():
        text = " ".join(sub.format_help().split())
        assert "exit codes: 0 done; 1 a check found problems" in text and "2 bad input" in text, name
        assert "3 device error" in text and "130 interrupted by Ctrl-C" in text, name


def test_a_renamed_copy_of_the_king_spider_sets_up_the_robot_as_the_original_would(tmp_path, capsys):
    from sim.bioloid.server import VirtualBioloid

    shipped = Path(__file__).resolve().parents[2] / "onboard" / "robot" / "king_spider.toml"
    copy = tmp_path / "my_robot.toml"
    copy.write_text(shipped.read_text().replace('name = "king-spider"', 'name = "my-robot"'))

    def setup(robot: str, port: str) -> dict:
        # --latency-ms 50: replies late on a loaded machine are the bus layer's matter, not this test's
        argv = ["setup", "--port", port, "--robot", robot, "--yes", "--json", "--latency-ms", "50"]
        assert main(argv) == 0, capsys.readouterr().err
        return json.loads(capsys.readouterr().out)

    # lockstep: the physics waits, so the bus alone answers (setup moves nothing)
    with VirtualBioloid(str(copy), clock="lockstep") as vb:
        _unset(vb)
        report = setup(str(copy), vb.port)
        assert report["robot"] == "my-robot" and report["changes"] and report["verified"]
        assert setup("king-spider", vb.port)["changes"] == []  # the copy set exactly what the original asks for
        assert all(vb.world.tables[i].value("torque_enable") == 0 for i in SERVOS)
