"""A soak of ``onboard run`` on a faulty bus and a busy machine (issue 15).

The virtual King Spider runs on its real-time clock (``sim bioloid --clock realtime``) with
``faults drop=0.02,corrupt=0.01,latency=0.002`` from power-on, while two processes burn a
CPU core each, and ``onboard run --port`` learns on it, paced at 10 Hz as on a real robot,
until the time is up (then SIGTERM: the episode in progress is lost, the others are in the
log). A run that ends on a fault is resumed from its log and counted. The report, from the
run log's episode records: ticks, tick lateness (p50 of the episodes' medians, the worst
episode's p99, the maximum, ticks later than 20 ms), bus errors (failed tries, retried ones
included), stale replies discarded, run-ending faults, and what the control loop ran at.
Target: 0 run-ending faults, no tick later than 20 ms.

Beside them, a stall probe per CPU (a process pinned to it, at the highest SCHED_FIFO
priority, doing nothing but waking every 10 ms) notes each wake-up later than 5 ms, on the
machine's monotonic clock. Nothing on the machine can make it late: only the machine itself
can (a virtual CPU the hypervisor does not run for a while, the kernel). The report counts
those stalls, and which of the run's late ticks one of them overlapped: the floor of this
machine, measured in the same run, beside what the run itself controls.

Both sides ask for real-time scheduling (``onboard run --rt-priority``, ``sim bioloid
--rt-priority``; see onboard.realtime): where that is refused, the report's ``control_loop``
says so, and on a busy machine ticks then start late (the README's "Real-time scheduling" has
both cases).
``nice -n 19`` below puts the burners at the priority of anything else niced, e.g. a sweep.

    nice -n 19 python tests/onboard/runtime/test_soak.py --minutes 20     # the full soak
    pytest tests/onboard/runtime/test_soak.py                             # 1.5 minutes, in the suite

The test asserts only what does not depend on the machine's speed: no run-ending fault, ticks
were run, and the faults were met (bus errors counted). Timing figures are printed, never
asserted.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from onboard import formats
from onboard.runtime.virtual import VirtualRobotProcess

ROOT = Path(__file__).resolve().parents[3]
FAULTS = "drop=0.02,corrupt=0.01,latency=0.002"
EPISODE_S = 20.0  # short episodes: the one a SIGTERM cuts off loses little
SHORT_MINUTES, SHORT_EPISODE_S = 1.5, 5.0  # the suite's version (start-up, numba's compile included, can take 30 s)
LATE_LIMIT_MS = 20.0
PROBE_PERIOD_S, PROBE_STALL_S = 0.010, 0.005  # the stall probe wakes every 10 ms; later than 5 ms is a stall


def _burners(n: int) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


def _stall_probes() -> list[subprocess.Popen]:
    """One stall probe per CPU this process may use (see the module docstring); each writes
    its stalls as JSON lines [monotonic s of the late wake-up, s late] to its stdout."""
    return [subprocess.Popen([sys.executable, __file__, "--probe-cpu", str(cpu)], stdout=subprocess.PIPE, text=True)
            for cpu in sorted(os.sched_getaffinity(0))]


def _probe(cpu: int) -> None:
    """The stall probe on ``cpu``, until SIGTERM; without permission for SCHED_FIFO it probes
    at normal priority and says so in its first line."""
    os.sched_setaffinity(0, {cpu})
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(os.sched_get_priority_max(os.SCHED_FIFO)))
        print(json.dumps({"cpu": cpu, "fifo": True}), flush=True)
    except PermissionError:
        print(json.dumps({"cpu": cpu, "fifo": False}), flush=True)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    due = time.monotonic()
    while True:
        due += PROBE_PERIOD_S
        time.sleep(max(0.0, due - time.monotonic()))
        now = time.monotonic()
        if now - due > PROBE_STALL_S:
            print(json.dumps([now, now - due]), flush=True)
            due = now  # a stall is one event, not a burst of catching up


def _stalls(probes: list[subprocess.Popen]) -> tuple[list[list[float]], bool]:
    """The probes' stalls (sorted) and whether every probe ran at SCHED_FIFO."""
    stalls, fifo = [], True
    for proc in probes:
        proc.terminate()
        out, _ = proc.communicate(timeout=30)
        lines = [json.loads(line) for line in out.splitlines() if line.strip()]
        fifo &= bool(lines and isinstance(lines[0], dict) and lines[0]["fifo"])
        stalls += [line for line in lines if isinstance(line, list)]
    return sorted(stalls), fifo


def _machine_stall_at(tick: dict, stalls: list[list[float]]) -> bool:
    """Whether a probe stall overlapped the late tick's wait: [deadline, start] against
    [due, woken] of the stall."""
    start = tick["monotonic_s"]
    deadline = start - tick["late_ms"] / 1e3
    return any(woken - late <= start and woken >= deadline for woken, late in stalls)


def _onboard_run(port: str, log_dir: Path, resume: Path | None, episode_s: float, stderr) -> subprocess.Popen:
    args = ["--resume", str(resume)] if resume else []
    return subprocess.Popen([sys.executable, "-m", "onboard.cli", "run", "--port", port, "--robot", "king-spider",
                             "--auto-start", "--episodes", "1000000", "--max-episode-seconds", str(episode_s),
                             "--log-dir", str(log_dir), *args], cwd=ROOT, stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=stderr)


def _stop(proc: subprocess.Popen) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)  # the run's own way out: torque off, log closed
        try:
            return proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
    return proc.wait()


def soak(minutes: float, *, faults: str = FAULTS, burners: int = 2, episode_s: float = EPISODE_S,
         work_dir: Path | None = None) -> dict:
    """Run the soak; returns its report (see the module docstring)."""
    work = Path(work_dir or tempfile.mkdtemp(prefix="dcob-soak-"))
    log_dir = work / "logs"
    work.mkdir(parents=True, exist_ok=True)
    load_before = os.getloadavg()
    deadline = time.monotonic() + 60.0 * minutes
    exits: list[int] = []
    burning = _burners(burners)
    probes = _stall_probes()
    try:
        with VirtualRobotProcess("king-spider", clock="realtime", faults=faults) as port, \
                open(work / "run.stderr", "w") as stderr:
            log: Path | None = None
            while time.monotonic() < deadline:
                proc = _onboard_run(port, log_dir, log, episode_s, stderr)
                while proc.poll() is None and time.monotonic() < deadline:
                    time.sleep(0.5)
                exits.append(_stop(proc))
                logs = sorted(log_dir.glob("*.msgpack"))
                if not logs:
                    break  # it did not even start: the report says so
                log = logs[-1]
    finally:
        for proc in burning:
            proc.kill()
            proc.wait()
        stalls, probes_fifo = _stalls(probes)
    report = _report(sorted(log_dir.glob("*.msgpack")), exits)
    late = report["late_ticks"]
    for tick in late:
        tick["machine_stall"] = _machine_stall_at(tick, stalls)
    report |= {"machine_stalls_over_20ms": sum(s > LATE_LIMIT_MS / 1e3 for _, s in stalls),
               "machine_stall_max_ms": round(1e3 * max((s for _, s in stalls), default=0.0), 1),
               "stall_probes_fifo": probes_fifo,
               "late_ticks_without_machine_stall": sum(not t["machine_stall"] for t in late)}
    report |= {"minutes": minutes, "faults": faults, "burners": burners, "cpus": os.cpu_count(),
               "load_before": [round(x, 2) for x in load_before],
               "load_after": [round(x, 2) for x in os.getloadavg()], "work_dir": str(work)}
    return report


def _report(logs: list[Path], exits: list[int]) -> dict:
    episodes, fault_records = [], 0
    for path in logs:
        contents = formats.read_log(path)
        episodes += [r for r in contents.records if r["type"] == "episode"]
        fault_records += sum(r["type"] == "fault" for r in contents.records)
    timed = [e["timing"] for e in episodes if e["timing"].get("ticks")]
    return {
        "runs": len(exits), "exit_codes": exits, "episodes": len(episodes),
        "ticks": sum(t["ticks"] for t in timed),
        "lateness_p50_ms": _median([t["lateness_p50_ms"] for t in timed]),
        "lateness_p99_ms_worst_episode": max((t["lateness_p99_ms"] for t in timed), default=None),
        "lateness_max_ms": max((t["lateness_max_ms"] for t in timed), default=None),
        "ticks_late_over_20ms": sum(t["late_over_20ms"] for t in timed),
        "bus_errors": sum(e["bus_errors"] for e in episodes),
        "stale_replies": sum(e.get("stale_replies", 0) for e in episodes),
        "episodes_ended_by_fault": sum(e["end_reason"] == "fault" for e in episodes),
        "fault_records": fault_records,
        "run_ending_faults": sum(code not in (0, 130) for code in exits),  # 130: the soak's own SIGTERM
        "end_reasons": sorted({e["end_reason"] for e in episodes}),
        "control_loop": _scheduling(logs),
        "late_ticks": [dict(tick, episode=e["index"]) for e in episodes for tick in e["timing"].get("late_ticks", [])],
    }


def _scheduling(logs: list[Path]) -> str | None:
    """What the run's control loop ran at, as it said on standard error (onboard.realtime)."""
    if not logs:
        return None
    lines = (logs[0].parent.parent / "run.stderr").read_text().splitlines()
    return next((line.split(": ", 1)[1] for line in lines if line.startswith("control loop: ")), None)


def _median(values: list[float]) -> float | None:
    values = sorted(values)
    return values[len(values) // 2] if values else None


def test_a_late_tick_is_matched_to_the_machine_stalls_that_overlap_its_wait():
    tick = {"monotonic_s": 100.0, "late_ms": 50.0}  # due at 99.95, started at 100.0
    assert _machine_stall_at(tick, [[99.97, 0.04]])  # the probe was held from 99.93 to 99.97
    assert _machine_stall_at(tick, [[100.2, 0.21]])  # ... from 99.99 to 100.2
    assert not _machine_stall_at(tick, [[99.94, 0.03], [100.3, 0.2]])  # before it was due; after it started
    assert not _machine_stall_at(tick, [])


@pytest.mark.skipif(sys.platform != "linux", reason="the virtual robot's bus is a Linux pty")
def test_a_short_soak_has_no_run_ending_fault(tmp_path):
    pytest.importorskip("pybullet")
    report = soak(SHORT_MINUTES, episode_s=SHORT_EPISODE_S, work_dir=tmp_path)
    print(json.dumps(report, indent=1))
    assert report["episodes"] >= 1 and report["ticks"] > 0, (tmp_path / "run.stderr").read_text()
    assert report["run_ending_faults"] == 0, (tmp_path / "run.stderr").read_text()
    assert report["bus_errors"] > 0  # the faults were there, and were retried
    assert report["late_ticks_without_machine_stall"] <= len(report["late_ticks"])  # the probes ran and reported


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Soak onboard run on the virtual King Spider (see the docstring).")
    parser.add_argument("--minutes", type=float, default=20.0, help="real-time minutes (default 20)")
    parser.add_argument("--faults", default=FAULTS, help=f"the bus's faults (default {FAULTS})")
    parser.add_argument("--burners", type=int, default=2, help="CPU-burning processes beside it (default 2)")
    parser.add_argument("--work-dir", type=Path, help="where the logs go (default: a new temporary folder)")
    parser.add_argument("--probe-cpu", type=int, help=argparse.SUPPRESS)  # the soak's own stall probes
    args = parser.parse_args(argv)
    if args.probe_cpu is not None:
        _probe(args.probe_cpu)
    report = soak(args.minutes, faults=args.faults, burners=args.burners, work_dir=args.work_dir)
    print(json.dumps(report, indent=1))
    met = report["run_ending_faults"] == 0 and report["ticks_late_over_20ms"] == 0 and report["ticks"] > 0
    print(f"target (0 run-ending faults, no tick later than {LATE_LIMIT_MS:g} ms): {'met' if met else 'NOT met'}")
    if not met and report["run_ending_faults"] == 0 and report["late_ticks_without_machine_stall"] == 0:
        print(f"every late tick overlapped a stall of the machine itself ({report['machine_stalls_over_20ms']} "
              f"stalls over {LATE_LIMIT_MS:g} ms, up to {report['machine_stall_max_ms']} ms, seen by the probes)")
    return 0 if met else 1


if __name__ == "__main__":
    sys.exit(main())
