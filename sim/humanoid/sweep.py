"""``sim sweep``: the Cartesian product of conditions, tasks, methods and runs, as independent
runs on a ``concurrent.futures`` executor (SPEC §6).

    configs = sweep_configs(["3dof-grid", "5dof-grid"], ["dcob", "grid3"], runs=5, episodes=300)
    with sweep_executor(workers=2) as executor:           # or scheduler="tcp://host:8786"
        outcomes, failures = run_sweep(configs, Path("logs"), executor)

Each run is :func:`sim.humanoid.runner.execute` with ``resume="auto"``: a complete log is
skipped, a partial one continued, so a sweep that was stopped is finished by starting it again.
Run r has seed r. Locally every worker is a fresh interpreter (spawn), because PyBullet wants one
DIRECT client per process and forking a parent that has loaded it is not safe; on Dask, start
the workers with one thread each (``dask worker tcp://host:8786 --nthreads 1``).
"""
from __future__ import annotations

import contextlib
import math
import multiprocessing
import os
import statistics
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Callable, Iterator, Sequence

from sim.conditions import condition as find_condition
from sim.experiment import RunConfig
from sim.humanoid.runner import RunOutcome, execute


def sweep_configs(conditions: Sequence[str], methods: Sequence[str] | None, runs: int, episodes: int,
                  tasks: Sequence[str | None] = (None,), **options) -> list[RunConfig]:
    """Every (condition, task, method, seed); ``methods=None``: each condition's methods of Table 2.
    ValueError, before anything runs, for a method a condition does not have."""
    if runs < 1:
        raise ValueError(f"runs must be at least 1, got {runs}")
    return [RunConfig(name, task, method, seed, episodes, **options)
            for name in conditions for task in tasks for method in (methods or find_condition(name).methods)
            for seed in range(runs)]


def run_task(config: RunConfig, log_dir: str, progress_queue=None) -> RunOutcome:
    """One run of a sweep; module-level so that executors pickle it by name. With a
    ``progress_queue`` (a multiprocessing Manager's queue), ``(name, done, total, return)`` is put
    on it after each episode."""
    def report(done: int, total: int, ret: float) -> None:
        progress_queue.put((config.name, done, total, ret))

    return execute(config, Path(log_dir), resume="auto", progress=report if progress_queue is not None else None)


@contextlib.contextmanager
def sweep_executor(workers: int | None = None, scheduler: str | None = None) -> Iterator[Executor]:
    """Local processes (one per core by default), or the Dask cluster at ``scheduler``."""
    if scheduler is not None:
        from dask.distributed import Client

        with Client(scheduler) as client:
            yield client.get_executor(pure=False)  # pure=False: a resubmitted run is run, not looked up
        return
    pool = ProcessPoolExecutor(workers or os.cpu_count(), mp_context=multiprocessing.get_context("spawn"))
    try:
        yield pool
    finally:
        pool.shutdown(cancel_futures=True)  # on Ctrl-C, do not start the queued runs first


def run_sweep(configs: Sequence[RunConfig], log_dir: Path, executor: Executor,
              on_done: Callable[[RunConfig, RunOutcome | BaseException], None] | None = None,
              progress_queue=None) -> tuple[list[RunOutcome], list[tuple[RunConfig, BaseException]]]:
    """Run every config; a failed run is reported and the others go on. ``progress_queue``:
    see :func:`run_task`."""
    futures = {executor.submit(run_task, config, str(log_dir), progress_queue): config for config in configs}
    outcomes, failures = [], []
    for future in as_completed(futures):
        config = futures[future]
        try:
            outcome = future.result()
        except Exception as exc:  # one bad run must not stop the sweep
            failures.append((config, exc))
            outcome = exc
        else:
            outcomes.append(outcome)
        if on_done is not None:
            on_done(config, outcome)
    return outcomes, failures


def summary(outcomes: Sequence[RunOutcome]) -> list[dict]:
    """Per (condition, task, method): runs complete, and the mean ± SD over them of the
    last-ten-episode return."""
    groups: dict[tuple[str, str, str], list[RunOutcome]] = {}
    for o in outcomes:
        groups.setdefault((o.config.condition, o.config.task, o.config.method), []).append(o)
    rows = []
    for (cond, task, method), group in sorted(groups.items()):
        last10 = [o.last10 for o in group if o.complete]
        rows.append({"condition": cond, "task": task, "method": method, "runs": len(group), "complete": len(last10),
                     "last10_mean": statistics.fmean(last10) if last10 else math.nan,
                     "last10_sd": statistics.stdev(last10) if len(last10) > 1 else math.nan})
    return rows
