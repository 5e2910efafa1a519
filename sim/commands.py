"""The bodies of ``sim run`` and ``sim sweep``: parsed options in, progress and tables out,
every expected failure as one line that names the fix (exit status 2), a run that fails as
exit status 3, Ctrl-C or SIGTERM as 130."""
from __future__ import annotations

import argparse
import dataclasses
import itertools
import signal
import sys
import time
from pathlib import Path

from onboard import kernels
from onboard.cliargs import EXIT_BAD_INPUT, EXIT_FAULT, EXIT_INTERRUPTED, EXIT_OK
from onboard.formats import FormatError
from onboard.learnt import LearntError
from sim.experiment import RunConfig, RunError
from sim.humanoid.runner import RunOutcome, execute, find_run, read_run
from sim.progress import EpisodeBar, progress_bar

RUN_OPTIONS = ("condition", "task", "method", "seed", "episodes", "max_episode_seconds", "physics_dt",
               "action_records", "checkpoint_every", "agent")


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
    kernels.warm_up(announce=None if args.quiet else lambda note: print(f"sim run: {note}", file=sys.stderr))
    progress = EpisodeBar(f"{config.condition} {config.task} {config.method} seed {config.seed}", quiet=args.quiet)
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
        return EXIT_INTERRUPTED
    progress.close()
    print(_outcome_line(outcome))
    return EXIT_OK


def eval_command(args: argparse.Namespace) -> int:
    import json

    from onboard.learnt import summary_lines
    from sim.humanoid.evaluate import evaluate

    signal.signal(signal.SIGTERM, _interrupt)
    try:
        outcome = evaluate(Path(args.log), args.episode, args.episodes, Path(args.log_dir), args.max_episode_seconds,
                           tau=args.tau or 0.0, seed=args.seed)
    except (RunError, LearntError, FormatError, ValueError) as exc:
        return _usage("sim eval", exc)
    except KeyboardInterrupt:
        print("sim eval: stopped; the evaluation log keeps every complete episode", file=sys.stderr)
        return EXIT_INTERRUPTED
    if args.json:
        print(json.dumps({"log": str(outcome.log), "source": args.log, **outcome.summary}))
    else:
        kind = f"Boltzmann episodes (tau {args.tau:g}, Q frozen, seed {args.seed})" if args.tau else "greedy episodes"
        print(f"{outcome.log}: {kind} of {args.log}")
        print("\n".join(summary_lines(outcome.summary)))
    return EXIT_OK


def _outcome_line(outcome: RunOutcome) -> str:
    done = {"new": "learnt", "resumed": "resumed and learnt", "complete": "already complete:"}[outcome.status]
    return (f"{outcome.path}: {done} {len(outcome.returns)} episodes; mean return of the last 10 episodes "
            f"{outcome.last10:.3f}")


def _usage(command: str, exc: Exception | str) -> int:
    print(f"{command}: {exc}", file=sys.stderr)
    return EXIT_BAD_INPUT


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

    overall = progress_bar(len(configs), "sweep", quiet=args.quiet, unit="run", position=0)

    def done(config: RunConfig, outcome: RunOutcome | BaseException) -> None:
        text = _outcome_line(outcome) if isinstance(outcome, RunOutcome) else f"{config.name}: failed: {outcome}"
        overall.write(f"[{time.monotonic() - start:7.0f} s] {text}", file=sys.stdout)
        overall.update()

    try:
        with sweep_executor(args.workers, args.scheduler) as executor, \
                RunBars(quiet=args.quiet or args.scheduler is not None) as bars:
            outcomes, failures = run_sweep(configs, Path(args.log_dir), executor, done, bars.queue)
    except KeyboardInterrupt:
        overall.close()
        print("sim sweep: stopped; run the same command again to finish it (complete runs are skipped, partial ones "
              "continued)", file=sys.stderr)
        return EXIT_INTERRUPTED
    except OSError as exc:  # a scheduler that cannot be reached
        return _usage("sim sweep", f"{exc}; check --scheduler (e.g. tcp://host:8786) or leave it out to run locally")
    overall.close()
    print(_summary_table(summary(outcomes)))
    if failures:
        print(f"sim sweep: {len(failures)} runs failed (see above); fix the cause and run the same command again",
              file=sys.stderr)
        return EXIT_FAULT
    return EXIT_OK


class RunBars:
    """A bar per run in progress, below the sweep's: the local workers put ``(name, done, total,
    return)`` on :attr:`queue` after each episode, and a thread here draws them. ``queue`` is
    None when quiet (and on a Dask cluster, whose workers cannot reach this process's queue)."""

    def __init__(self, quiet: bool) -> None:
        self.quiet, self.queue, self._manager, self._thread = quiet, None, None, None

    def __enter__(self) -> "RunBars":
        if not self.quiet and sys.stderr.isatty():
            import multiprocessing
            import threading

            self._manager = multiprocessing.get_context("spawn").Manager()
            self.queue = self._manager.Queue()
            self._thread = threading.Thread(target=self._draw, daemon=True)
            self._thread.start()
        return self

    def _draw(self) -> None:
        bars: dict[str, EpisodeBar] = {}
        while (item := self.queue.get()) is not None:
            name, done, total, ret = item
            if name not in bars:  # the lowest free line under the sweep's bar
                taken = {b.position for b in bars.values()}
                bars[name] = EpisodeBar(name, position=next(i for i in itertools.count(1) if i not in taken),
                                        leave=False)
            bar = bars[name]
            bar(done, total, ret)
            if done >= total:
                bars.pop(name).close()
        for bar in bars.values():
            bar.close()

    def __exit__(self, *exc_info) -> None:
        if self.queue is not None:
            self.queue.put(None)
            self._thread.join(timeout=5)
            self._manager.shutdown()


def _names(text: str) -> list[str]:
    return [name.strip() for name in text.split(",") if name.strip()]


def _summary_table(rows: list[dict]) -> str:
    lines = [f"{'condition':14} {'task':11} {'method':8} {'runs done':>9}  last-10 return, mean ± SD over runs"]
    for r in rows:
        lines.append(f"{r['condition']:14} {r['task']:11} {r['method']:8} {r['complete']:>4}/{r['runs']:<4} "
                     f"{r['last10_mean']:11.3f} ± {r['last10_sd']:6.3f}")
    return "\n".join(lines)
