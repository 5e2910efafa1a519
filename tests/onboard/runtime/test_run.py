"""``onboard run`` against the virtual Bioloid (issue 4, "Checks that must exist").

Two ways in:

* as users run it, a ``python -m onboard.cli run`` subprocess that starts the virtual King
  Spider itself (``sim bioloid``, lockstep clock): the scripted run, kill -9 and SIGTERM,
  bad input;
* in-process, a :class:`~onboard.runtime.run.Runner` on a :class:`VirtualBioloid` in this
  process, with the operator keys typed into a pseudo-terminal, so the servo tables can be
  inspected the moment the run returns: keys, cable unplugged, corrupted packets, a silent
  servo, overheating.

Every episode's return is recomputed from the IR readings in the log, with the virtual
sensor's calibration (``d = a/(b + raw)``, the curve ``sim bioloid`` reports and ``onboard
run`` puts in place of the description's). Nothing here asserts how long anything takes.
"""
from __future__ import annotations

import dataclasses
import glob
import io
import os
import pty
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

pytest.importorskip("pybullet")

from onboard import formats  # noqa: E402
from onboard.agent import Agent  # noqa: E402
from onboard.robot import ax  # noqa: E402
from onboard.robot.description import IRCalibration, RobotDescription, load_description  # noqa: E402
from onboard.robot.protocol import CommError, DynamixelBus, Retry, ServoError  # noqa: E402
from onboard.robot.robot import Robot  # noqa: E402
from onboard.runtime import run  # noqa: E402
from onboard.runtime.keys import OperatorKeys  # noqa: E402
from onboard.runtime.reward import CrawlReward  # noqa: E402
from sim.bioloid.robots import IR_CALIBRATION  # noqa: E402
from sim.bioloid.server import VirtualBioloid  # noqa: E402

ROOT = Path(__file__).resolve().parents[3]
DT = 0.1
VIRTUAL_A, VIRTUAL_B = 139.09, 23.18  # the virtual AX-S1's curve (sim/bioloid/robots.py IR_CALIBRATION)
WAIT_S = 120.0  # generous limits for waiting on other threads/processes; never an assertion on speed
SERVO_IDS = range(1, 19)


# ---------------------------------------------------------------------------------- log checks
def _records(contents: formats.LogContents, kind: str) -> list[dict]:
    return [r for r in contents.records if r["type"] == kind]


def _check_returns(contents: formats.LogContents, a: float, b: float, gain: float,
                   fall_penalty: float = 4.0) -> list[dict]:
    """Recompute every episode's rewards from its logged IR readings: ``ir_start`` pre-warms
    the filter, then every action's ``ir`` list in order. Action records of an episode cut
    off by a crash (before a ``resume`` record) belong to no episode and are skipped."""
    episodes, pending = [], []
    for record in contents.records:
        if record["type"] == "resume":
            pending = []
        elif record["type"] == "action":
            pending.append(record)
        elif record["type"] == "episode":
            assert pending, f"episode {record['index']} has no action records"
            assert all(act["episode"] == record["index"] for act in pending)
            reward = CrawlReward(dt=DT, gain=gain)
            reward(a / (b + record["ir_start"]))
            total = 0.0
            for k, act in enumerate(pending):
                rs = [reward(a / (b + raw)) for raw in act["ir"]]
                expected = sum(rs)
                if record["end_reason"] == "fell" and k == len(pending) - 1:
                    expected -= fall_penalty
                assert act["R"] == pytest.approx(expected, abs=1e-9), (record["index"], k)
                total += sum(rs)
            if record["end_reason"] == "fell":
                total -= fall_penalty
            assert record["ret"] == pytest.approx(total, abs=1e-9), record["index"]
            assert record["steps"] == len(pending)
            readings = sum(len(act["ir"]) for act in pending)
            assert record["duration"] == pytest.approx(readings * DT)  # one reading per completed tick
            episodes.append(record)
            pending = []
    return episodes


def _check_checkpoints_follow_episodes(contents: formats.LogContents) -> None:
    records = contents.records
    for i, record in enumerate(records):
        if record["type"] == "episode":
            assert i + 1 < len(records) and records[i + 1]["type"] == "checkpoint", record["index"]
            assert records[i + 1]["episode"] == record["index"] + 1
            assert records[i + 1]["agent"]["episode"] == record["index"] + 1
            assert records[i + 1]["agent"]["in_episode"] is False


# ---------------------------------------------------------------------------------- subprocesses
def _onboard(tmp_path: Path, *args: str, name: str = "run") -> subprocess.Popen:
    """``python -m onboard.cli run ARGS`` in its own session (so it and its ``sim bioloid``
    child can be found and killed as a group); stderr goes to a file."""
    err = open(tmp_path / f"{name}.stderr", "w")
    try:
        return subprocess.Popen([sys.executable, "-m", "onboard.cli", "run", *args], cwd=ROOT,
                                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err, text=True,
                                start_new_session=True)
    finally:
        err.close()


def _group_members(pgid: int) -> list[int]:
    """Live (not zombie) processes of a process group, from /proc."""
    alive = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[1].split()
        if int(fields[2]) == pgid and fields[0] != "Z":
            alive.append(int(entry))
    return alive


def _wait_group_gone(pgid: int, seconds: float = 20.0) -> list[int]:
    deadline = time.monotonic() + seconds
    while (members := _group_members(pgid)) and time.monotonic() < deadline:
        time.sleep(0.05)
    return members


@pytest.fixture
def processes():
    """Every subprocess started through this list is gone, with its children, after the test."""
    started: list[subprocess.Popen] = []
    yield started
    leftovers = {}
    for proc in started:
        if proc.poll() is None:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait(timeout=30)
        members = _group_members(proc.pid)
        if members:
            for pid in members:
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            leftovers[proc.pid] = members
        assert not _wait_group_gone(proc.pid), f"processes of group {proc.pid} survived SIGKILL"
    assert not leftovers, f"processes left behind after the test: {leftovers}"


def _log_path(log_dir: Path, proc: subprocess.Popen | None = None) -> Path:
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        found = glob.glob(str(log_dir / "*.msgpack"))
        if found:
            assert len(found) == 1, found
            return Path(found[0])
        if proc is not None and proc.poll() is not None:
            break
        time.sleep(0.02)
    raise AssertionError(f"no log appeared in {log_dir}")


def _wait_log(path: Path, proc: subprocess.Popen, predicate, what: str) -> formats.LogContents:
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        try:
            contents = formats.read_log(path)
        except formats.FormatError:  # the header is not written yet
            contents = None
        if contents is not None and predicate(contents):
            return contents
        assert proc.poll() is None, f"onboard run exited ({proc.returncode}) before {what}"
        time.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


def _complete_episodes(contents: formats.LogContents) -> int:
    """Episodes whose record and checkpoint are both in the log."""
    checkpoints = [r["episode"] for r in _records(contents, "checkpoint") if not r["agent"]["in_episode"]]
    return max(checkpoints, default=0)


def _stderr(tmp_path: Path, name: str = "run") -> str:
    return (tmp_path / f"{name}.stderr").read_text()


# ---------------------------------------------------------------------------------- in process
def virtual_description(robot: str = "king-spider") -> RobotDescription:
    """The shipped description with the virtual sensor's calibration, as run.py puts it in place."""
    c = IR_CALIBRATION
    return dataclasses.replace(load_description(robot), ir_calibration=IRCalibration(
        c["model"], float(c["a"]), float(c["b"]), c["unit"]))


@dataclasses.dataclass(frozen=True)
class TorqueCall:
    on: bool
    sim_time: float  # when the servos had it (the broadcast is followed by a round trip)
    ok: bool  # the call went through (False: the port was gone)
    in_episode: bool  # the agent was still in the episode: before the episode's bookkeeping


class RecordingRobot(Robot):
    """A Robot that notes every torque switch and can run a hook before each state read."""

    def __init__(self, bus: DynamixelBus, description: RobotDescription, vb: VirtualBioloid, hook=None) -> None:
        super().__init__(bus, description)
        self.vb, self.hook = vb, hook
        self.agent: Agent | None = None
        self.torque_calls: list[TorqueCall] = []
        self.state_reads = 0
        self.failed_state_reads = 0

    def _note(self, on: bool, ok: bool) -> None:
        in_episode = bool(self.agent is not None and self.agent.in_episode)
        self.torque_calls.append(TorqueCall(on, self.vb.world.sim_time, ok, in_episode))

    def offs(self) -> list[TorqueCall]:
        return [c for c in self.torque_calls if not c.on]

    def torque(self, on: bool) -> None:
        try:
            super().torque(on)
        except Exception:
            self._note(on, False)
            raise
        if not on:
            try:  # the broadcast has no reply: a round trip makes sure the bus has served it
                self.bus.ping(1)
            except Exception:
                pass
        self._note(on, True)

    def read_state(self, *, alarms_ok: bool = False, deadline: float | None = None):
        self.state_reads += 1
        if self.hook is not None:
            self.hook(self.state_reads)
        try:
            return super().read_state(alarms_ok=alarms_ok, deadline=deadline)
        except CommError:
            self.failed_state_reads += 1
            raise


class Session:
    """A Runner on an in-process virtual King Spider, keys typed into a pty, run in a thread."""

    def __init__(self, vb: VirtualBioloid, log_path: Path, cfg: run.RunConfig, *, hook=None,
                 agent: Agent | None = None, resume: bool = False, out: io.StringIO | None = None) -> None:
        self.vb, self.cfg = vb, cfg
        self.description = virtual_description()
        self.master, slave = pty.openpty()
        self.slave = os.fdopen(slave, "rb", buffering=0)
        self.out = out if out is not None else io.StringIO()
        self.bus = DynamixelBus(vb.port, cfg.baud, latency_ms=50).open()
        self.robot = RecordingRobot(self.bus, self.description, vb, hook)
        self.agent = agent or Agent(run.agent_config(cfg, self.description), run.default_bfset(self.description))
        self.robot.agent = self.agent
        self.terminal_flags: list[bool] = []
        end_episode = self.agent.end_episode

        def recording_end_episode(reward, x, terminal, seconds=None):
            self.terminal_flags.append(terminal)
            return end_episode(reward, x, terminal, seconds)

        self.agent.end_episode = recording_end_episode
        self.log = formats.LogWriter(log_path, None if resume else run.log_header(cfg, self.description), resume=resume)
        self.keys = OperatorKeys(self.slave, self.out).__enter__()
        assert self.keys.enabled  # a pty is a terminal: keys are on
        self.runner = run.Runner(cfg, self.description, self.robot, self.agent, self.log, self.keys, self.out)
        self.rc: int | None = None
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        try:
            self.rc = self.runner.run()
        except BaseException as exc:  # reported by join()
            self.error = exc

    def __enter__(self) -> "Session":
        self.thread.start()
        return self

    def type(self, keys: str) -> None:
        os.write(self.master, keys.encode())

    @property
    def sim_time(self) -> float:
        return self.vb.world.sim_time

    def wait(self, predicate, what: str) -> None:
        deadline = time.monotonic() + WAIT_S
        while not predicate():
            if not self.thread.is_alive():
                raise AssertionError(f"the run ended ({self.rc}, {self.error!r}) before {what}:\n{self.out.getvalue()}")
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out waiting for {what}:\n{self.out.getvalue()}")
            time.sleep(0.002)

    def wait_sim(self, t: float) -> float:
        self.wait(lambda: self.sim_time >= t, f"simulated time {t:.1f} s")
        return self.sim_time

    def wait_text(self, text: str, count: int = 1) -> None:
        self.wait(lambda: self.out.getvalue().count(text) >= count, repr(text))

    def join(self) -> int:
        self.thread.join(WAIT_S)
        if self.thread.is_alive():
            self.type(" ")  # the emergency key ends any wait
            self.thread.join(10)
            raise AssertionError(f"the run did not end:\n{self.out.getvalue()}")
        if self.error is not None:
            raise self.error
        return self.rc

    def __exit__(self, *exc_info: object) -> None:
        if self.thread.is_alive():
            self.type(" ")
            self.thread.join(10)
        self.keys.__exit__(None, None, None)
        self.log.close()
        try:
            self.bus.close()
        except Exception:
            pass
        os.close(self.master)
        self.slave.close()

    def reported(self, field) -> list[int]:
        """``field`` as every servo reports it over the bus (an alarmed servo still sends the value)."""
        values = []
        for i in SERVO_IDS:
            try:
                values.append(self.bus.read(i, field))
            except ServoError as exc:
                values.append(exc.value)
        return values

    def torque_reported(self) -> list[int]:
        return self.reported(ax.TORQUE_ENABLE)


def _table_torque(vb: VirtualBioloid) -> list[int]:
    return [vb.world.tables[i].value("torque_enable") for i in SERVO_IDS]


@pytest.fixture
def vb():
    with VirtualBioloid("king-spider", clock="lockstep") as robot:
        yield robot


def _cfg(**overrides) -> run.RunConfig:
    settings = dict(auto_start=True, episodes=1, max_episode_seconds=30.0, pose_seconds=0.3)
    settings.update(overrides)
    return run.RunConfig(**settings)


def _check_in_process_log(path: Path) -> tuple[formats.LogContents, list[dict]]:
    contents = formats.read_log(path)
    assert contents.complete, contents.problem
    episodes = _check_returns(contents, VIRTUAL_A, VIRTUAL_B, gain=1.0)
    _check_checkpoints_follow_episodes(contents)
    return contents, episodes


def test_virtual_calibration_is_the_one_the_tests_use():
    assert (IR_CALIBRATION["a"], IR_CALIBRATION["b"]) == (VIRTUAL_A, VIRTUAL_B)
    shipped = load_description("king-spider").ir_calibration
    assert (shipped.a, shipped.b) != (VIRTUAL_A, VIRTUAL_B)  # so the recomputation tells them apart


# ---------------------------------------------------------------------------------- 1. end to end
def test_scripted_run_logs_returns_that_match_the_ir_readings(tmp_path, processes):
    log_dir = tmp_path / "logs"
    proc = _onboard(tmp_path, "--auto-start", "--episodes", "3", "--max-episode-seconds", "3",
                    "--log-dir", str(log_dir))
    processes.append(proc)
    assert proc.wait(timeout=WAIT_S) == 0, _stderr(tmp_path)
    contents = formats.read_log(_log_path(log_dir))
    assert contents.complete, contents.problem
    header = contents.header
    for key in ("agent_config", "run_config", "robot", "bfset_digest", "packages"):
        assert key in header, key
    assert header["robot"] == "king-spider"
    assert header["run_config"]["episodes"] == 3 and header["run_config"]["auto_start"] is True
    assert header["run_config"]["max_episode_seconds"] == 3.0
    assert header["packages"]["python"] and "numpy" in header["packages"]
    assert isinstance(header["bfset_digest"], str) and header["bfset_digest"]

    episodes = _check_returns(contents, VIRTUAL_A, VIRTUAL_B, gain=load_description("king-spider").reward_gain)
    assert [e["index"] for e in episodes] == [0, 1, 2]
    _check_checkpoints_follow_episodes(contents)
    assert contents.records[-1]["type"] == "checkpoint" and contents.records[-1]["episode"] == 3
    for e in episodes:
        assert e["end_reason"] == "time-limit" and e["fault"] == ""
        assert e["duration"] == pytest.approx(3.0)
        timing = e["timing"]
        for key in ("ticks", "overruns", "lateness_max_ms", "compute_p50_ms", "compute_p99_ms", "bus_p50_ms",
                    "bus_p99_ms", "free_fraction_p50"):
            assert key in timing, key
        readings = sum(len(a["ir"]) for a in _records(contents, "action") if a["episode"] == e["index"])
        assert 0 < timing["ticks"] <= readings
        assert isinstance(timing["overruns"], int) and timing["overruns"] >= 0
        assert timing["lateness_max_ms"] >= 0
    stderr = _stderr(tmp_path)
    assert "virtual king-spider" in stderr and "episode 2: return" in stderr
    # not a terminal: whole lines only, the robot announced once, no PyBullet banner
    assert "\r" not in stderr and stderr.count("virtual king-spider on") == 1 and "pybullet build" not in stderr


def test_the_virtual_operator_presses_wall_and_carries_the_robot_back(tmp_path, processes):
    """1 cm from the wall the virtual robot soon touches it: every episode ends by "wall" (a
    terminal state) well before the time limit, and starts again in front of the wall."""
    log_dir = tmp_path / "logs"
    proc = _onboard(tmp_path, "--auto-start", "--episodes", "3", "--max-episode-seconds", "30",
                    "--wall-distance", "0.01", "--log-dir", str(log_dir))
    processes.append(proc)
    assert proc.wait(timeout=WAIT_S) == 0, _stderr(tmp_path)
    contents = formats.read_log(_log_path(log_dir))
    assert contents.header["run_config"]["wall_distance"] == 0.01
    episodes = _check_returns(contents, VIRTUAL_A, VIRTUAL_B, gain=1.0)
    assert [e["end_reason"] for e in episodes] == ["wall"] * 3
    assert all(e["duration"] < 30.0 for e in episodes)
    # carried back: each episode starts with the sensor 1 cm from the wall again (a saturated reading)
    assert all(e["ir_start"] >= 250 for e in episodes)


class _ScriptedSimulator:
    """What VirtualOperator reads from ``sim bioloid``: lines already written to its output."""

    def __init__(self, lines: list[str]) -> None:
        self.lines, self.sent = list(lines), []

    def send(self, command: str) -> None:
        self.sent.append(command)

    def read_line(self, timeout: float) -> str | None:
        return self.lines.pop(0) if self.lines else None


def test_virtual_operator_presses_fell_only_where_the_operator_reports_falls():
    from onboard.runtime.virtual import SimulatorMissing, VirtualOperator

    lines = ["event fell", "event wall", "event over", "something else"]
    assert VirtualOperator(_ScriptedSimulator(lines), presses_fell=False).poll() == ["wall", "abort"]
    assert VirtualOperator(_ScriptedSimulator(lines), presses_fell=True).poll() == ["fell", "wall", "abort"]
    # carrying back waits for the answer and drops what the last episode left
    simulator = _ScriptedSimulator(["event wall", "carried"])
    operator = VirtualOperator(simulator, presses_fell=False)
    operator.prepare_episode()
    assert simulator.sent == ["carry"] and operator.poll() == []
    with pytest.raises(SimulatorMissing, match="did not put the robot back"):
        VirtualOperator(_ScriptedSimulator([]), presses_fell=False, timeout=0.01).prepare_episode()


def test_scripted_run_through_a_virtual_cm5(tmp_path, processes):
    """--link cm5 without --port: the virtual robot behind a virtual CM-5 in manage mode, in
    real time, so the 57 600 baud byte time is in every tick (and the cycle is timed at start)."""
    log_dir = tmp_path / "logs"
    proc = _onboard(tmp_path, "--link", "cm5", "--clock", "realtime", "--auto-start", "--episodes", "2",
                    "--max-episode-seconds", "2", "--log-dir", str(log_dir))
    processes.append(proc)
    assert proc.wait(timeout=WAIT_S) == 0, _stderr(tmp_path)
    contents = formats.read_log(_log_path(log_dir))
    assert contents.complete, contents.problem
    assert (contents.header["run_config"]["link"], contents.header["run_config"]["baud"]) == ("cm5", 57_600)
    episodes = _check_returns(contents, VIRTUAL_A, VIRTUAL_B, gain=load_description("king-spider").reward_gain)
    assert [(e["index"], e["end_reason"]) for e in episodes] == [(0, "time-limit"), (1, "time-limit")]
    _check_checkpoints_follow_episodes(contents)
    assert all(e["timing"]["ticks"] > 0 for e in episodes)
    stderr = _stderr(tmp_path)
    assert "behind a virtual CM-5" in stderr and "manage mode" in stderr
    assert "link cycle (cm5, 57600 baud)" in stderr and "of the 100 ms period free" in stderr
    assert "control loop: SCHED_FIFO priority 20" in stderr or "control loop: normal priority (" in stderr
    assert "episode 1: return" in stderr


def test_in_lockstep_the_cm5_link_changes_nothing_the_robot_does(tmp_path, processes):
    """The byte time is wall time: in lockstep, simulated time moves per sync write only, so a
    run through the virtual CM-5 is the run through the bus itself, reading for reading."""
    runs = {}
    for link in ("direct", "cm5"):
        log_dir = tmp_path / link
        proc = _onboard(tmp_path, "--link", link, "--auto-start", "--episodes", "1", "--max-episode-seconds", "2", "--log-dir",
                        str(log_dir), name=link)
        processes.append(proc)
        assert proc.wait(timeout=WAIT_S) == 0, _stderr(tmp_path, link)
        contents = formats.read_log(_log_path(log_dir))
        runs[link] = [(r["action"], r["ir"]) for r in _records(contents, "action")]
    assert runs["cm5"] == runs["direct"] and runs["direct"]


def test_a_cm5_that_never_enters_pass_through_stops_the_run_before_anything_is_sent(tmp_path, capsys):
    from onboard.cli import main

    with VirtualBioloid("king-spider", clock="lockstep", controller="cm5-manage-only") as robot:
        before = {i: (robot.world.tables[i].value("goal_position"), robot.world.tables[i].value("torque_enable"))
                  for i in SERVO_IDS}
        previous = signal.getsignal(signal.SIGTERM)
        try:
            rc = main(["run", "--port", robot.port, "--link", "cm5", "--auto-start", "--log-dir", str(tmp_path)])
        finally:
            signal.signal(signal.SIGTERM, previous)
        assert rc == 3
        lines = capsys.readouterr().err.strip().splitlines()
        assert lines[-1].startswith("onboard run: ") and "did not enter pass-through" in lines[-1]
        assert "manage mode" in lines[-1] and "power-cycle" in lines[-1] and "Traceback" not in lines[-1]
        assert robot.bus.packets == 0  # not one packet reached the servos
        assert {i: (robot.world.tables[i].value("goal_position"), robot.world.tables[i].value("torque_enable"))
                for i in SERVO_IDS} == before


# ---------------------------------------------------------------------------------- 2. keys
def test_keys_start_checkpoint_wall_fell_and_abort(vb, tmp_path):
    path = tmp_path / "keys.msgpack"
    with Session(vb, path, _cfg(auto_start=False, episodes=3)) as s:
        s.wait_text("episode 0: robot in its initial pose; press [s] to start")
        waiting = s.sim_time
        s.type("x")  # unknown: ignored, with a hint
        s.wait_text("unknown key 'x'")
        assert s.sim_time == waiting  # no episode without the start key (lockstep: no commands, no time)
        assert not _records(formats.read_log(path), "action")
        s.type("s")
        t = s.wait_sim(waiting + 1.0)
        s.type("c")
        s.wait_text("checkpoint saved")
        s.wait_sim(t + 0.5)
        s.type("w")
        s.wait_text("episode 1: robot in its initial pose; press [s] to start")
        s.type("s")
        s.wait_sim(s.sim_time + 1.0)
        s.type("f")
        s.wait_text("episode 2: robot in its initial pose; press [s] to start")
        s.type("s")
        s.wait_sim(s.sim_time + 1.0)
        s.type("a")
        assert s.join() == run.EXIT_OK
    contents, episodes = _check_in_process_log(path)
    assert [(e["index"], e["end_reason"]) for e in episodes] == [(0, "wall"), (1, "fell"), (2, "abort")]
    assert s.terminal_flags == [True, True, False]  # an abort cuts the episode short: bootstrapped, no penalty
    assert all(e["duration"] < 30.0 for e in episodes)
    # [c]: a checkpoint in the middle of episode 0, after some of its actions
    types = [r["type"] for r in contents.records]
    first_episode = types.index("episode")
    mid = [i for i, r in enumerate(contents.records[:first_episode]) if r["type"] == "checkpoint"]
    assert len(mid) == 1 and "action" in types[:mid[0]]
    assert contents.records[mid[0]]["episode"] == 0 and contents.records[mid[0]]["agent"]["in_episode"] is True
    Agent.from_state_dict(contents.records[mid[0]]["agent"])  # a usable learner state
    # [f]: the fall penalty is in the return and in the last action's reward (checked by _check_returns)
    last_action = [r for r in contents.records if r["type"] == "action" and r["episode"] == 1][-1]
    assert last_action["R"] < 0


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_live_status_line_on_a_terminal(vb, tmp_path):
    """On a terminal the run shows, in place, episode, time, return, action, IR distance,
    lateness p99, bus errors and the hottest servo; the numbers follow the run."""
    with Session(vb, tmp_path / "live.msgpack", _cfg(max_episode_seconds=3.0), out=_Terminal()) as s:
        assert s.join() == run.EXIT_OK
    text = s.out.getvalue()
    # the status line is redrawn in place (carriage return, erase to the end of the line); the
    # episode's line replaces it whole, so no tail of the status line is left glued to it
    assert "\r\x1b[Kepisode 0: return" in text and text.endswith("\n")
    pattern = re.compile(r"\r\x1b\[Kep +0  t +([\d.]+) s  return +(-?[\d.]+)  action +(\d+)  IR +([\d.]+) dm  "
                         r"late p99 +([\d.]+) ms  bus errors (\d+)  hottest +(\d+|nan) °C")
    lines = pattern.findall(text)
    assert len(lines) >= 5
    times = [float(line[0]) for line in lines]
    assert times == sorted(times) and times[-1] == pytest.approx(3.0, abs=0.51)
    assert all(0 < float(line[3]) < 7 for line in lines)  # the virtual sensor reads 0.4 m as about 4 dm
    assert all(float(line[4]) >= 0 for line in lines)
    assert lines[-1][6] != "nan"  # by then a temperature has been polled
    episode = _records(formats.read_log(tmp_path / "live.msgpack"), "episode")[0]
    assert times[-1] <= episode["duration"] + 1e-9
    bus_errors = [int(line[5]) for line in lines]  # a loaded machine may lose a reply: counted, never reset
    assert bus_errors == sorted(bus_errors) and bus_errors[-1] <= episode["bus_errors"]


def test_quit_key_records_the_episode_and_turns_torque_off(vb, tmp_path):
    path = tmp_path / "quit.msgpack"
    with Session(vb, path, _cfg(episodes=3)) as s:
        s.wait_sim(1.5)
        assert all(_table_torque(vb))  # armed while the episode runs
        s.type("q")
        assert s.join() == run.EXIT_OK
        assert s.torque_reported() == [0] * 18
    assert _table_torque(vb) == [0] * 18
    contents, episodes = _check_in_process_log(path)
    assert [(e["index"], e["end_reason"]) for e in episodes] == [(0, "quit")]
    assert contents.records[-1]["type"] == "checkpoint" and contents.records[-1]["episode"] == 1
    assert s.agent.episode == 1  # the other two episodes were not run
    assert s.terminal_flags == [False]  # an operator stop is not a terminal state


def test_emergency_key_turns_torque_off_within_one_tick(vb, tmp_path):
    path = tmp_path / "emergency.msgpack"
    with Session(vb, path, _cfg(episodes=3)) as s:
        s.wait_sim(1.5)
        s.type(" ")
        pressed = s.sim_time  # at or after the moment the key was typed
        assert s.join() == run.EXIT_STOPPED
        assert s.torque_reported() == [0] * 18  # the servos say so over the bus
    assert _table_torque(vb) == [0] * 18
    first = s.robot.offs()[0]
    assert first.ok and first.in_episode, s.robot.torque_calls  # straight out of the loop, before the log
    assert first.sim_time - pressed <= DT + 1e-9  # at most the tick in progress went on
    contents, episodes = _check_in_process_log(path)
    assert [(e["index"], e["end_reason"]) for e in episodes] == [(0, "emergency")]


def test_pause_key_holds_the_pose_and_resumes(vb, tmp_path):
    path = tmp_path / "pause.msgpack"
    with Session(vb, path, _cfg()) as s:
        s.wait_sim(1.5)
        s.type("p")
        s.wait_text("paused")
        held = s.sim_time
        time.sleep(0.3)  # a paused loop sends nothing: in lockstep the physics does not move
        assert s.sim_time == held
        assert all(_table_torque(vb))  # holding, not limp
        s.type("w")  # not a pause key: ignored while paused
        time.sleep(0.1)
        assert s.thread.is_alive() and s.sim_time == held
        s.type("p")
        s.wait_sim(held + 0.5)  # running again
        s.type("w")
        assert s.join() == run.EXIT_OK
    contents, episodes = _check_in_process_log(path)
    assert [(e["index"], e["end_reason"]) for e in episodes] == [(0, "wall")]
    assert episodes[0]["duration"] >= 1.5


# ---------------------------------------------------------------------------------- 3. faults
def test_unplugged_cable_ends_the_episode_as_fault_and_resume_continues(vb, tmp_path):
    """Issue 15: unplugged mid-episode, the run waits for the cable to come back and then
    switches the torque off, verified servo by servo (it used to say "torque is off" while
    servos still held torque after the re-plug)."""
    path = tmp_path / "unplug.msgpack"
    with Session(vb, path, _cfg(episodes=2, max_episode_seconds=3.0)) as s:
        s.wait_sim(1.0)
        vb.bus.unplug()
        s.wait_text("vanished: plug the cable back in")
        assert _table_torque(vb) == [1] * 18  # the servos heard nothing yet
        vb.bus.plug()
        assert s.join() == run.EXIT_FAULT
    out = s.out.getvalue()
    assert "--resume" in out and "torque is off (every servo confirmed it)" in out
    assert _table_torque(vb) == [0] * 18
    offs = s.robot.offs()
    assert offs and offs[0].in_episode and not offs[0].ok  # tried at once; the port was gone ...
    assert any(c.ok for c in offs)  # ... and again once it was back
    contents = formats.read_log(path)
    assert contents.complete, contents.problem
    episodes = _check_returns(contents, VIRTUAL_A, VIRTUAL_B, gain=1.0)
    assert [(e["index"], e["end_reason"]) for e in episodes] == [(0, "fault")]
    assert episodes[0]["fault"]
    assert contents.records[-1]["type"] == "checkpoint" and contents.records[-1]["episode"] == 1
    before = len(contents.records)

    previous = signal.getsignal(signal.SIGTERM)
    try:  # the real resume path; with a port the loop is paced at 10 Hz, so keep it short
        rc = run.run(run.RunConfig(resume=str(path), port=vb.port, auto_start=True, episodes=2,
                                   max_episode_seconds=3.0, pose_seconds=0.3, latency_ms=50), out=io.StringIO())
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert rc == run.EXIT_OK
    contents = formats.read_log(path)
    assert contents.complete, contents.problem
    assert contents.records[before]["type"] == "resume"
    resumed = [r for r in contents.records[before:] if r["type"] == "episode"]
    assert [e["index"] for e in resumed] == [1]
    assert [e["index"] for e in _records(contents, "episode")] == [0, 1]  # every episode once
    shipped = load_description("king-spider").ir_calibration  # run.run with --port: the description's curve
    tail = formats.LogContents(contents.header, contents.records[before:], True, 0, None)
    _check_returns(tail, shipped.a, shipped.b, gain=1.0)
    _check_checkpoints_follow_episodes(contents)


def test_a_cable_that_stays_unplugged_is_not_reported_as_torque_off(vb, tmp_path):
    path = tmp_path / "gone.msgpack"
    with Session(vb, path, _cfg(episodes=1, max_episode_seconds=3.0)) as s:
        s.robot.replug_wait_s = 0.5
        s.wait_sim(1.0)
        vb.bus.unplug()
        assert s.join() == run.EXIT_FAULT
    out = s.out.getvalue()
    assert "torque is NOT confirmed off for servo(s) " + ", ".join(map(str, SERVO_IDS)) in out
    assert "switch the robot's power off" in out and "torque is off (" not in out
    vb.bus.plug()
    assert _table_torque(vb) == [1] * 18  # it was right not to claim it


@pytest.mark.parametrize("fault", ["drop_status", "corrupt_checksum"])
def test_start_up_succeeds_with_lost_or_corrupt_replies_from_power_on(vb, tmp_path, fault):
    """Issue 15: with 20 % of the replies lost, start-up always stopped at the ping or the
    link-timing read. Here the whole set-up (pings, model, return-delay and max-torque reads,
    torque on) and the verified torque-off run on that bus; no episode (episodes=0)."""
    setattr(vb.faults, fault, 0.2 if fault == "drop_status" else 0.05)
    with Session(vb, tmp_path / "startup.msgpack", _cfg(episodes=0)) as s:
        assert s.join() == run.EXIT_OK, s.out.getvalue()
    assert s.robot.comm_errors > 0  # the faults were met
    setattr(vb.faults, fault, 0.0)
    assert _table_torque(vb) == [0] * 18 and s.runner.max_torques == {i: 1023 for i in SERVO_IDS}


def test_late_replies_during_episodes_are_dropped_and_counted_and_the_run_goes_on(vb, tmp_path):
    """3 % of the status packets come 0.3 s late, past the packet timeout (≈ 0.13 s here), in
    the middle of later transactions: the reads are retried, the late packets discarded."""
    vb.faults.late_status, vb.faults.late_by_s, vb.faults.seed = 0.03, 0.3, 4
    path = tmp_path / "late.msgpack"
    s = Session(vb, path, _cfg(episodes=2, max_episode_seconds=2.0))
    s.robot.tick_retry = Retry(3)  # as onboard run's in lockstep: tries, no time budget
    with s:
        assert s.join() == run.EXIT_OK, s.out.getvalue()
    contents, episodes = _check_in_process_log(path)
    assert [e["end_reason"] for e in episodes] == ["time-limit"] * 2
    assert sum(e["stale_replies"] for e in episodes) > 0 and sum(e["bus_errors"] for e in episodes) > 0


def test_corrupt_packets_and_a_briefly_silent_servo_are_retried_and_counted(vb, tmp_path):
    vb.faults.corrupt_checksum = 0.05  # from the first ping on

    def silence(n: int) -> None:  # servo 3 (sensed) cut off for six ticks in a row (0.6 s), mid-episode
        vb.faults.silent_ids = {3} if 15 <= n < 21 else set()

    path = tmp_path / "noisy.msgpack"
    with Session(vb, path, _cfg(episodes=2, max_episode_seconds=3.0), hook=silence) as s:
        assert s.join() == run.EXIT_OK, s.out.getvalue()
    assert s.robot.failed_state_reads >= 6  # the silent ticks did fail ...
    contents, episodes = _check_in_process_log(path)
    assert [(e["end_reason"], e["fault"]) for e in episodes] == [("time-limit", "")] * 2  # ... and were tolerated
    assert episodes[0]["bus_errors"] >= 2 and episodes[1]["bus_errors"] > 0  # counted, corrupt replies too
    assert not _records(contents, "fault")


@pytest.mark.parametrize("watchdog_s", [1.0, 0.3])
def test_a_servo_silent_for_the_watchdog_time_ends_the_run_as_a_fault(vb, tmp_path, watchdog_s):
    """The watchdog counts seconds of the 10 Hz clock, not ticks: servo 3 falls silent at the
    15th state read and stays silent; the run stops at the tick that has failed for
    ``watchdog_s``, with a checkpoint."""
    def silence(n: int) -> None:
        vb.faults.silent_ids = {3} if n >= 15 else set()

    path = tmp_path / "dead.msgpack"
    with Session(vb, path, _cfg(episodes=2, max_episode_seconds=5.0, watchdog_s=watchdog_s), hook=silence) as s:
        assert s.join() == run.EXIT_FAULT, s.out.getvalue()
    ticks = round(watchdog_s / 0.1)
    assert s.robot.failed_state_reads == ticks
    contents, episodes = _check_in_process_log(path)
    assert [e["end_reason"] for e in episodes] == ["fault"]
    assert episodes[0]["fault"].startswith(f"{ticks} failed ticks in a row ({watchdog_s:.1f} s): servo 3: read")
    assert contents.records[-1]["type"] == "checkpoint"


def test_overheating_servo_pauses_learning(vb, tmp_path):
    vb.world.inject_overheat(3)  # +10 °C/s: past 65 °C a few seconds into the episode
    path = tmp_path / "hot.msgpack"
    with Session(vb, path, _cfg(episodes=3, max_episode_seconds=20.0)) as s:
        assert s.join() == run.EXIT_FAULT
        assert s.torque_reported() == [0] * 18
    out = s.out.getvalue()
    assert "overheating servos [3]" in out and "--resume" in out
    contents, episodes = _check_in_process_log(path)
    assert [(e["index"], e["end_reason"]) for e in episodes] == [(0, "overheat")]
    assert episodes[0]["duration"] < 20.0
    assert episodes[0]["temperatures"][3] >= 65
    assert s.agent.episode == 1  # no further episode
    offs = s.robot.offs()
    assert offs and offs[0].ok and offs[0].in_episode  # relaxed as soon as the heat was seen


def test_an_overloaded_servo_ends_the_episode_and_gets_its_torque_back(vb, tmp_path):
    def jam(n: int) -> None:  # servo 3 (sensed) overloads once, mid-episode: its alarm latches and shuts it down
        vb.world.inject_overload(3, n == 15)

    path = tmp_path / "jam.msgpack"
    with Session(vb, path, _cfg(episodes=2, max_episode_seconds=3.0), hook=jam) as s:
        assert s.join() == run.EXIT_OK, s.out.getvalue()
        limits = s.reported(ax.TORQUE_LIMIT)
    assert "servo 3 reports overload" in s.out.getvalue() and "torque limit is restored" in s.out.getvalue()
    contents, episodes = _check_in_process_log(path)
    assert [e["end_reason"] for e in episodes] == ["overload", "time-limit"]  # the next episode ran in full
    assert "servo 3 reports overload" in episodes[0]["fault"] and episodes[0]["duration"] < 3.0
    assert s.terminal_flags == [False, False]  # an overload cuts the episode short: bootstrapped, no penalty
    assert limits == [1023] * 18 and vb.world.tables[3].alarms == 0  # given back; the servo holds torque again
    assert not _records(contents, "fault")


def test_a_servo_that_stays_overloaded_stops_the_run_with_torque_off(vb, tmp_path):
    vb.world.inject_overload(3)  # a leg jammed for good: the alarm comes back each time the limit is restored
    path = tmp_path / "stuck.msgpack"
    with Session(vb, path, _cfg(episodes=6, max_episode_seconds=3.0)) as s:
        assert s.join() == run.EXIT_FAULT, s.out.getvalue()
        assert s.torque_reported() == [0] * 18
    assert "3 episodes in a row ended by a servo overload before their first action" in s.out.getvalue()
    contents, episodes = _check_in_process_log(path)
    assert [(e["end_reason"], e["steps"]) for e in episodes] == [("overload", 1)] * 3


# ---------------------------------------------------------------------------------- 4. kill, SIGTERM
def test_kill_9_then_resume_loses_no_complete_episode(tmp_path, processes):
    log_dir = tmp_path / "logs"
    common = ["--auto-start", "--max-episode-seconds", "2", "--log-dir", str(log_dir)]
    proc = _onboard(tmp_path, "--episodes", "4", *common, name="first")
    processes.append(proc)
    path = _log_path(log_dir, proc)

    def next_episode_running(c: formats.LogContents) -> bool:
        done = _complete_episodes(c)
        return done >= 1 and any(r["type"] == "action" and r["episode"] == done for r in c.records)

    _wait_log(path, proc, next_episode_running, "an episode complete and the next one under way")
    os.kill(proc.pid, signal.SIGKILL)  # onboard only, as `kill -9 PID` would
    assert proc.wait(timeout=30) == -signal.SIGKILL
    for pid in _group_members(proc.pid):  # its `sim bioloid` child is on its own now
        os.kill(pid, signal.SIGKILL)
    assert not _wait_group_gone(proc.pid)

    killed = formats.read_log(path)
    done = _complete_episodes(killed)
    kept = [r for r in _records(killed, "episode") if r["index"] < done]
    assert [e["index"] for e in kept] == list(range(done))
    last_checkpoint = [r for r in _records(killed, "checkpoint") if not r["agent"]["in_episode"]][-1]
    assert last_checkpoint["episode"] == done

    total = done + 2  # a larger --episodes
    again = _onboard(tmp_path, "--resume", str(path), "--episodes", str(total), *common, name="resume")
    processes.append(again)
    assert again.wait(timeout=WAIT_S) == 0, _stderr(tmp_path, "resume")
    final = formats.read_log(path)
    assert final.complete, final.problem
    resumes = [i for i, r in enumerate(final.records) if r["type"] == "resume"]
    assert len(resumes) == 1
    before, after = final.records[:resumes[0]], final.records[resumes[0] + 1:]
    # the records of the complete episodes are still there, unchanged
    assert [r for r in before if r["type"] == "episode" and r["index"] < done] == kept
    resumed = [r for r in after if r["type"] == "episode"]
    assert [e["index"] for e in resumed] == list(range(done, total))  # from the same episode index on
    assert [e["index"] for e in _records(final, "episode")] == list(range(total))  # every episode once
    # the resumed learner starts where the checkpoint left it
    restored = Agent.from_state_dict(last_checkpoint["agent"])
    assert resumed[0]["alpha"] == pytest.approx(restored.alpha) and resumed[0]["tau"] == pytest.approx(restored.tau)
    assert final.records[-1]["type"] == "checkpoint" and final.records[-1]["agent"]["episode"] == total
    _check_returns(final, VIRTUAL_A, VIRTUAL_B, gain=1.0)
    _check_checkpoints_follow_episodes(formats.LogContents(final.header, after, True, 0, None))


def test_sigterm_exits_130_and_keeps_every_complete_episode(tmp_path, processes):
    log_dir = tmp_path / "logs"
    proc = _onboard(tmp_path, "--auto-start", "--episodes", "5", "--max-episode-seconds", "2", "--log-dir",
                    str(log_dir))
    processes.append(proc)
    path = _log_path(log_dir, proc)
    seen = _wait_log(path, proc, lambda c: _complete_episodes(c) >= 1, "a complete episode")
    seen_episodes = _records(seen, "episode")
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=WAIT_S) == 130
    assert not _wait_group_gone(proc.pid), "the virtual robot outlived onboard run"
    assert "interrupted" in _stderr(tmp_path)
    final = formats.read_log(path)
    assert final.complete, final.problem
    episodes = _check_returns(final, VIRTUAL_A, VIRTUAL_B, gain=1.0)
    assert [e["index"] for e in episodes] == list(range(len(episodes)))
    assert episodes[:len(seen_episodes)] == seen_episodes
    _check_checkpoints_follow_episodes(final)


# ---------------------------------------------------------------------------------- 5. bad input
def test_unknown_robot_is_a_one_line_error(tmp_path, processes):
    proc = _onboard(tmp_path, "--robot", "nonsense", "--auto-start", "--log-dir", str(tmp_path / "logs"))
    processes.append(proc)
    assert proc.wait(timeout=WAIT_S) == 2
    lines = _stderr(tmp_path).strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("onboard run: ") and "nonsense" in lines[0], lines
    assert "king-spider" in lines[0]  # says what would work
    assert not (tmp_path / "logs").exists()


def test_without_auto_start_and_no_terminal_it_asks_for_auto_start(tmp_path, processes):
    proc = _onboard(tmp_path, "--episodes", "1", "--log-dir", str(tmp_path / "logs"))
    processes.append(proc)
    assert proc.wait(timeout=WAIT_S) == 2
    err = _stderr(tmp_path)
    assert "--auto-start" in err and "Traceback" not in err
    assert not glob.glob(str(tmp_path / "logs" / "*"))  # no log left behind


def test_resume_of_a_log_without_checkpoints_is_refused_clearly(tmp_path, processes):
    path = tmp_path / "empty.msgpack"
    with formats.LogWriter(path, run.log_header(run.RunConfig(), load_description("king-spider"))) as log:
        log.write("action", episode=0, R=0.0, ir=[1, 2])
    size = path.stat().st_size
    proc = _onboard(tmp_path, "--resume", str(path), "--auto-start", "--log-dir", str(tmp_path / "logs"))
    processes.append(proc)
    assert proc.wait(timeout=WAIT_S) == 2
    err = _stderr(tmp_path)
    assert "no checkpoint" in err and str(path) in err and "Traceback" not in err
    assert path.stat().st_size == size  # nothing appended
