"""The bodies of ``sim run`` and ``sim sweep``: parsed options in, progress and tables out,
every expected failure as one line that names the fix (exit status 2)."""
from __future__ import annotations

import argparse
import dataclasses
import signal
import sys
import time
from pathlib import Path
from typing import TextIO

from onboard.formats import FormatError
from onboard.learnt import LearntError
from sim.experiment import RunConfig, RunError
from sim.humanoid.runner import RunOutcome, execute, find_run, read_run

RUN_OPTIONS = ("condition", "task", "method", "seed", "episodes", "max_episode_seconds", "physics_dt",
               "action_records", "checkpoint_every", "agent")
EXIT_OK, EXIT_STOPPED, EXIT_USAGE = 0, 1, 2


class ProgressLine:
    """A bar with the latest return, redrawn with a carriage return on a terminal; silent
    anywhere else (a file, a pipe, a sweep's workers)."""

    WIDTH = 24

    def __init__(self, label: str, stream: TextIO | None = None) -> None:
        self.label, self.stream = label, stream or sys.stderr
        self.live = self.stream.isatty()
        self.drawn = False

    def __call__(self, done: int, total: int, ret: float) -> None:
        if not self.live:
            return
        filled = self.WIDTH * done // total
        print(f"\r{self.label} [{'#' * filled}{'.' * (self.WIDTH - filled)}] {done}/{total}  return {ret:9.3f}",
              end="", file=self.stream, flush=True)
        self.drawn = True

    def close(self) -> None:
        if self.drawn:
            print(file=self.stream, flush=True)
            self.drawn = False


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def run_command(args: argparse.Namespace) -> int:
    given = {name: getattr(args, name) for name in RUN_OPTIONS if getattr(args, name) is not None}
    log_dir = Path(args.log_dir)
    try:
        if args.resume not in (None, "auto") and args.agent:
            raise RunError("--agent starts a new run and --resume LOG continues one; pass one of them")
        if args.resume not in (None, "auto"):
            config = dataclasses.replace(read_run(Path(args.resume)).config, **given)
        elif "condition" not in given:
            raise RunError("--condition is required (or --resume LOG to continue a log)")
        else:
            config = RunConfig(**given)
    except (ValueError, FormatError) as exc:  # RunConfig's checks, an unreadable log
        return _usage("sim run", exc)
    signal.signal(signal.SIGTERM, _interrupt)  # a kill takes the Ctrl-C way out: the log is closed
    progress = ProgressLine(f"{config.condition} {config.task} {config.method} seed {config.seed}")
    try:
        outcome = execute(config, log_dir, args.resume, progress)
    except (RunError, LearntError, FormatError) as exc:
        progress.close()
        return _usage("sim run", exc)
    except KeyboardInterrupt:
        progress.close()
        logged = read_run(Path(args.resume)) if args.resume not in (None, "auto") else find_run(config, log_dir)
        done = len(logged.returns) if logged else 0
        print(f"sim run: stopped after {done} episodes, only the one in progress is lost; continue with the same "
              "command and --resume auto", file=sys.stderr)
        return EXIT_STOPPED
    progress.close()
    print(_outcome_line(outcome))
    return EXIT_OK


def eval_command(args: argparse.Namespace) -> int:
    import json

    from onboard.learnt import summary_lines
    from sim.humanoid.evaluate import evaluate

    signal.signal(signal.SIGTERM, _interrupt)
    try:
        outcome = evaluate(Path(args.log), args.episode, args.episodes, Path(args.log_dir), args.max_episode_seconds)
    except (RunError, LearntError, FormatError, ValueError) as exc:
        return _usage("sim eval", exc)
    except KeyboardInterrupt:
        print("sim eval: stopped; the evaluation log keeps every complete episode", file=sys.stderr)
        return EXIT_STOPPED
    if args.json:
        print(json.dumps({"log": str(outcome.log), "source": args.log, **outcome.summary}))
    else:
        print(f"{outcome.log}: greedy episodes of {args.log}")
        print("\n".join(summary_lines(outcome.summary)))
    return EXIT_OK


def _outcome_line(outcome: RunOutcome) -> str:
    done = {"new": "learnt", "resumed": "resumed and learnt", "complete": "already complete:"}[outcome.status]
    return (f"{outcome.path}: {done} {len(outcome.returns)} episodes; mean return of the last 10 episodes "
            f"{outcome.last10:.3f}")


def _usage(command: str, exc: Exception) -> int:
    print(f"{command}: {exc}", file=sys.stderr)
    return EXIT_USAGE


def sweep_command(args: argparse.Namespace) -> int:
    from sim.humanoid.sweep import run_sweep, summary, sweep_configs, sweep_executor

    options = {name: getattr(args, name) for name in ("max_episode_seconds", "physics_dt", "action_records",
                                                      "checkpoint_every") if getattr(args, name) is not None}
    try:
        configs = sweep_configs(_names(args.conditions), _names(args.methods) if args.methods else None, args.runs,
                                args.episodes, _names(args.tasks) if args.tasks else (None,), **options)
    except ValueError as exc:
        return _usage("sim sweep", exc)
    where = f"the Dask cluster at {args.scheduler}" if args.scheduler else "local processes"
    print(f"sim sweep: {len(configs)} runs on {where}; logs in {args.log_dir}", flush=True)
    start = time.monotonic()

    def done(config: RunConfig, outcome: RunOutcome | BaseException) -> None:
        text = _outcome_line(outcome) if isinstance(outcome, RunOutcome) else f"{config.name}: failed: {outcome}"
        print(f"[{time.monotonic() - start:7.0f} s] {text}", flush=True)

    try:
        with sweep_executor(args.workers, args.scheduler) as executor:
            outcomes, failures = run_sweep(configs, Path(args.log_dir), executor, done)
    except KeyboardInterrupt:
        print("sim sweep: stopped; run the same command again to finish it (complete runs are skipped, partial ones "
              "continued)", file=sys.stderr)
        return EXIT_STOPPED
    except OSError as exc:  # a scheduler that cannot be reached
        return _usage("sim sweep", f"{exc}; check --scheduler (e.g. tcp://host:8786) or leave it out to run locally")
    print(_summary_table(summary(outcomes)))
    if failures:
        print(f"sim sweep: {len(failures)} runs failed (see above); fix the cause and run the same command again",
              file=sys.stderr)
        return EXIT_STOPPED
    return EXIT_OK


def _names(text: str) -> list[str]:
    return [name.strip() for name in text.split(",") if name.strip()]


def _summary_table(rows: list[dict]) -> str:
    lines = [f"{'condition':14} {'task':11} {'method':8} {'runs done':>9}  last-10 return, mean ± SD over runs"]
    for r in rows:
        lines.append(f"{r['condition']:14} {r['task']:11} {r['method']:8} {r['complete']:>4}/{r['runs']:<4} "
                     f"{r['last10_mean']:11.3f} ± {r['last10_sd']:6.3f}")
    return "\n".join(lines)
