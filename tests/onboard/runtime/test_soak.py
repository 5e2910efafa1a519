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


def _burners(n: int) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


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
    report = _report(sorted(log_dir.glob("*.msgpack")), exits)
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


@pytest.mark.skipif(sys.platform != "linux", reason="the virtual robot's bus is a Linux pty")
def test_a_short_soak_has_no_run_ending_fault(tmp_path):
    pytest.importorskip("pybullet")
    report = soak(SHORT_MINUTES, episode_s=SHORT_EPISODE_S, work_dir=tmp_path)
    print(json.dumps(report, indent=1))
    assert report["episodes"] >= 1 and report["ticks"] > 0, (tmp_path / "run.stderr").read_text()
    assert report["run_ending_faults"] == 0, (tmp_path / "run.stderr").read_text()
    assert report["bus_errors"] > 0  # the faults were there, and were retried


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Soak onboard run on the virtual King Spider (see the docstring).")
    parser.add_argument("--minutes", type=float, default=20.0, help="real-time minutes (default 20)")
    parser.add_argument("--faults", default=FAULTS, help=f"the bus's faults (default {FAULTS})")
    parser.add_argument("--burners", type=int, default=2, help="CPU-burning processes beside it (default 2)")
    parser.add_argument("--work-dir", type=Path, help="where the logs go (default: a new temporary folder)")
    args = parser.parse_args(argv)
    report = soak(args.minutes, faults=args.faults, burners=args.burners, work_dir=args.work_dir)
    print(json.dumps(report, indent=1))
    met = report["run_ending_faults"] == 0 and report["ticks_late_over_20ms"] == 0 and report["ticks"] > 0
    print(f"target (0 run-ending faults, no tick later than {LATE_LIMIT_MS:g} ms): {'met' if met else 'NOT met'}")
    return 0 if met else 1


if __name__ == "__main__":
    sys.exit(main())
