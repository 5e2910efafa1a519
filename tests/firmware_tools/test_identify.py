"""firmware-tools identify against the virtual King Spider: nudges, answers on a pty, the written file."""
from __future__ import annotations

import io
import signal
import threading
import time

import pytest

from firmware_tools import fields as F
from firmware_tools.identify import nudge_plan
from onboard.robot.description import load_description

# One quick nudge; 50 ms packet timeouts, since the bus, its physics and the tool share two loaded cores
FAST = ("--cycles", "1", "--speed", "300", "--latency-ms", "50")


def test_nudge_plan_stays_inside_the_limits():
    assert nudge_plan(500, 400, 600, +1, 30) == (500, 530)
    assert nudge_plan(590, 400, 600, +1, 30) == (570, 600)  # no room at the limit: start back from it
    assert nudge_plan(410, 400, 600, -1, 30) == (430, 400)
    assert nudge_plan(700, 400, 600, +1, 30) == (570, 600)  # a start outside the limits is brought inside
    assert nudge_plan(500, 480, 500, +1, 30) == (480, 500)  # the range is smaller than the amplitude


def test_yes_nudges_toward_plus_dof_within_limits_and_writes_nothing(cli, vb, no_torque, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    goals = {1: set(), 2: set()}
    stop = threading.Event()

    def watch():  # every goal the servos were given, as the bus wrote them
        while not stop.is_set():
            for i in goals:
                goals[i].add(vb.world.tables[i].value("goal_position"))
            time.sleep(0.005)

    watcher = threading.Thread(target=watch)
    watcher.start()
    try:
        code, out, err = cli("identify", "--yes", "--ids", "2,13,1", "--amplitude-deg", "30", *FAST, json_out=True)
    finally:
        stop.set()
        watcher.join()
    assert code == 0, err
    by_id = {r["id"]: r for r in out["servos"]}
    assert [r["id"] for r in out["servos"]] == [1, 2, 13]  # q0's reference first
    assert all(r["followed"] and r["problem"] is None for r in by_id.values())
    assert by_id[1]["moved_deg"] > 10 and by_id[2]["moved_deg"] < -10  # +q0: gain +1 and −1
    assert by_id[13]["moved_deg"] > 5  # held at 0: toward + servo angle
    # ID 1's range is only 25° (−45..−20): the nudge spans it and no goal left it
    assert by_id[1]["target_deg"] == pytest.approx(-20, abs=0.3) and by_id[1]["centre_deg"] == pytest.approx(-45, abs=0.3)
    assert min(goals[1]) >= F.deg_to_raw(-45) and max(goals[1]) <= F.deg_to_raw(-20)
    assert min(goals[2]) >= F.deg_to_raw(20) and max(goals[2]) <= F.deg_to_raw(45)
    home = min(max(F.deg_to_raw(by_id[2]["start_deg"]), F.deg_to_raw(20)), F.deg_to_raw(45))
    assert abs(vb.world.tables[2].value("goal_position") - home) <= 1  # sent back to where it started
    assert no_torque() and out["written"] is None and list(tmp_path.iterdir()) == []
    assert "servo -30°" in err  # --json: the progress went to stderr


def test_yes_reports_a_servo_that_does_not_follow(cli, vb, no_torque):
    vb.world.inject_overload(4)
    deadline = time.monotonic() + 10
    while vb.world.tables[4].value("torque_limit") != 0 and time.monotonic() < deadline:
        time.sleep(0.05)  # the alarm shutdown comes with the next physics step: the servo goes limp
    code, out, err = cli("identify", "--yes", "--ids", "4", *FAST, json_out=True)
    assert code == 1, err
    assert not out["servos"][0]["followed"] and "did not follow" in out["servos"][0]["problem"]
    assert no_torque()


def test_bad_input_and_missing_devices(cli, vb, no_torque, monkeypatch, capsys, tmp_path):
    monkeypatch.setattr("sys.stdin", io.StringIO(""))
    code, _, err = cli("identify", "--ids", "3")
    assert code == 2 and err.count("\n") == 1 and "not a terminal" in err and "--yes" in err
    for argv, message in ((("--ids", "30"), "not servos of king-spider"), (("--ids", "300"), "out of range"),
                          (("--amplitude-deg", "90"), "small nudge"), (("--speed", "0"), "out of range"),
                          (("--robot", "hexapod"), "no such robot description")):
        code, _, err = cli("identify", "--yes", *argv)
        assert code == 2 and err.count("\n") == 1 and message in err, (argv, err)
    vb.bus.faults.silent_ids = {5}
    goal = vb.world.tables[4].value("goal_position")
    code, _, err = cli("identify", "--yes", "--ids", "4,5")
    assert code == 3 and "servo(s) 5 do not answer" in err and "scan" in err
    assert vb.world.tables[4].value("goal_position") == goal  # checked before anything moved
    from firmware_tools.cli import main
    assert main(["identify", "--yes", "--port", str(tmp_path / "ttyNOPE")]) == 3
    assert "no such port" in capsys.readouterr().err
    assert no_torque()


def test_answers_on_a_terminal_are_written_to_a_user_description(vb, spawn, no_torque, tmp_path):
    out = tmp_path / "my_spider.toml"
    s = spawn("identify", "--ids", "3,5,6", *FAST, "--out", str(out))
    # ID 3 (q1's reference, nudged first) really drives the rear-left hip: 3 and 5 are swapped
    s.expect(r"ID 3 \(hip_yaw_middle_left, q1 reference\): nudging toward \+q1")
    s.answer(r"which joint did ID 3 move\?", "elbow",
             r"'elbow' is not in the list[\s\S]*which joint did ID 3 move\?", "hip_yaw_rear_left",
             r"did it move toward \+q1, in step with hip_yaw_middle_left", "y",
             r"which joint did ID 5 move\?", "hip_yaw_rear_left",
             r"hip_yaw_rear_left was already found at ID 3[\s\S]*which joint", "3")  # no sign question: a reference
    # ID 6 turned the wrong way; "r" nudges it once more before the answer
    s.expect(r"ID 6 \(hip_yaw_rear_right, q1 gain -1\): nudging toward \+q1 \(servo -10°\)")
    s.answer(r"which joint did ID 6 move\?", "", r"did it move toward \+q1", "r",
             r"ID 6 .*nudging[\s\S]*did it move toward \+q1", "n")
    assert s.wait() == 0, s.text
    assert f"written {out}" in s.text and "hip_yaw_rear_left: ID 5 → 3" in s.text
    assert no_torque()
    mine, shipped = load_description(out), load_description("king-spider")
    joint = {s.joint: s for s in mine.servos}
    assert joint["hip_yaw_rear_left"].id == 3 and joint["hip_yaw_middle_left"].id == 5
    assert mine.sensed_ids == (1, 5, 7, 9, 15)  # q1's sensed servo follows its joint
    rear_right = joint["hip_yaw_rear_right"]  # shipped: gain −1, limits [−90, 80]°
    assert rear_right.id == 6 and rear_right.gain == 1.0
    assert (round(rear_right.min_rad, 6), round(rear_right.max_rad, 6)) == (round(-shipped.servos[5].max_rad, 6),
                                                                            round(-shipped.servos[5].min_rad, 6))
    untouched = {s.joint: s for s in shipped.servos if s.id not in (3, 5, 6)}
    assert all(joint[name] == servo for name, servo in untouched.items())
    text = out.read_text()
    assert text.startswith("# firmware-tools: Robot description written by `firmware-tools identify`")
    assert "# Working ID layout (SPEC §4)" in text  # the shipped description's comments are kept


def test_q_keeps_the_answers_so_far_and_conflicts_are_refused(vb, spawn, no_torque, tmp_path):
    out = tmp_path / "mine.toml"
    s = spawn("identify", "--ids", "3,4", *FAST, "--out", str(out))
    s.answer(r"which joint did ID 3 move\?", "", r"which joint did ID 4 move\?", "q")
    assert s.wait() == 0, s.text
    assert "stopped early" in s.text and "no changes" in s.text
    assert load_description(out).servos == load_description("king-spider").servos
    # ID 3 named as the middle-right hip, while ID 4 (that hip, by the description) is not identified;
    # that hip's + is the other way (gain −1), so ID 3 is nudged again before the sign question
    s = spawn("identify", "--robot", str(out), "--ids", "3", *FAST)
    s.answer(r"which joint did ID 3 move\?", "hip_yaw_middle_right",
             r"hip_yaw_middle_right turns the other way for \+ than hip_yaw_middle_left: nudging again\s+"
             r"ID 3 \(hip_yaw_middle_right, q1 gain -1\): nudging toward \+q1 \(servo -10°\)[\s\S]*did it move", "y")
    assert s.wait() == 1, s.text
    assert "ID 3 would drive both hip_yaw_middle_left and hip_yaw_middle_right" in s.text and "--ids 3,4" in s.text
    assert load_description(out).servos == load_description("king-spider").servos  # unchanged
    assert no_torque()


def test_end_of_input_stops_and_writes_nothing(vb, spawn, no_torque, tmp_path):
    s = spawn("identify", "--ids", "3", *FAST, "--out", str(tmp_path / "x.toml"))
    s.answer(r"which joint did ID 3 move\?", "\x04")  # Ctrl-D
    assert s.wait() == 1, s.text
    assert "standard input ended before an answer: stopped, nothing written" in s.text
    assert no_torque() and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_interrupted_mid_nudge_torque_goes_off(vb, spawn, no_torque, tmp_path, sig):
    s = spawn("identify", "--ids", "3", "--cycles", "10", "--speed", "20", "--latency-ms", "50",
              "--out", str(tmp_path / "x.toml"))
    s.expect(r"nudging")
    deadline = time.monotonic() + 30
    while vb.world.tables[3].value("torque_enable") == 0 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert vb.world.tables[3].value("torque_enable") == 1  # caught in the middle of the nudges
    s.proc.send_signal(sig)
    assert s.wait() == 130, s.text
    assert "interrupted" in s.text
    assert no_torque() and list(tmp_path.iterdir()) == []
