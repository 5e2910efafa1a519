"""``onboard eval``: the acquired motion, run again without learning, on the robot or the virtual one.

The learner of a run log's checkpoint acts greedily (:class:`~onboard.agent.GreedyPolicy`: τ = 0,
no update) for a few episodes, reached exactly as ``onboard run`` reaches the robot
(:func:`~onboard.runtime.run.prepare`, :func:`~onboard.runtime.run.drive`): the same keys,
safety checks, episode ends and torque-off paths, under the source run's own episode settings
(time limit, return floor, fall penalty, wall distance). The new log's header carries
``evaluation`` {source, source_sha256, episode, policy, episodes}; it holds action and episode
records but no checkpoints (the learner does not change: the source log has it).
"""
from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from onboard.agent import GreedyPolicy
from onboard.formats import read_log
from onboard.learnt import LearntError, check_fits, evaluation_header, load_learnt, summarize
from onboard.runlog import open_run_log
from onboard.runtime.run import RunConfig, Runner, RunError, drive, log_header, prepare

# what an evaluation takes from the command line; the rest of the RunConfig is the source run's
REACH_OPTIONS = ("port", "link", "baud", "clock", "auto_start", "log_dir")


@dataclass(frozen=True)
class EvalConfig:
    log: str
    episode: int | None = None  # None: the last checkpoint
    episodes: int = 5
    port: str | None = None
    link: str = "direct"
    baud: int | None = None
    clock: str = "lockstep"
    auto_start: bool = False
    log_dir: str = "logs"
    max_episode_seconds: float | None = None  # None: the source run's


@dataclass(frozen=True)
class EvalOutcome:
    exit_code: int
    log: Path
    summary: dict[str, Any]


class EvalRunner(Runner):
    """``onboard run``'s loop; the learner is the source log's and does not change, so the
    checkpoints of a learning run only flush the log."""

    def checkpoint(self) -> None:
        self.log.sync()

    def next_step(self) -> str:
        return f"evaluate again (`onboard eval` of the source log); {self.log.path} keeps the episodes done"


def source_run_config(header: dict, path: Path) -> RunConfig:
    """The RunConfig an ``onboard run`` log was written with (fields this code lacks are ignored)."""
    logged = header.get("run_config")
    if not isinstance(logged, dict) or "robot" not in header:
        raise RunError(f"{path}: not a log of `onboard run` (its header has no robot run config); for a humanoid "
                       "log use `sim eval`")
    known = {f.name for f in dataclasses.fields(RunConfig)}
    return RunConfig(**{k: v for k, v in logged.items() if k in known})


def evaluate(cfg: EvalConfig, out: TextIO = sys.stderr) -> EvalOutcome:
    """Run ``cfg.episodes`` greedy episodes of the learner in ``cfg.log``; RunError/LearntError for bad input."""
    if cfg.episodes < 1:
        raise RunError(f"--episodes {cfg.episodes}: evaluate at least 1 episode")
    path = Path(cfg.log)
    learnt = load_learnt(path, cfg.episode)
    if learnt.header is None:
        raise LearntError(f"{path}: an agent file has no robot run to repeat; evaluate the log it came from, or "
                          "start a run from it with `onboard run --agent`")
    source = source_run_config(learnt.header, path)
    reach = {name: getattr(cfg, name) for name in REACH_OPTIONS}
    run_cfg = dataclasses.replace(source, **reach, episodes=cfg.episodes, resume=None, agent=None, latency_ms=None,
                                  max_episode_seconds=cfg.max_episode_seconds or source.max_episode_seconds)
    run_cfg, description = prepare(run_cfg)
    method = learnt.agent.config.actions.method
    check_fits(learnt, body=description.name, state_names=description.dof_names, what=f"the {description.name}",
               method=source.method,
               bfset_digest=learnt.header.get("bfset_digest"))
    log = open_run_log(Path(cfg.log_dir), f"{description.name}-{method}-seed{run_cfg.seed}-eval", learnt.agent,
                       **log_header(run_cfg, description), evaluation=evaluation_header(learnt, cfg.episodes))
    print(f"evaluating the learner of {path} after {learnt.episode} episodes, greedily; log: {log.path}",
          file=out, flush=True)
    code = drive(run_cfg, description, GreedyPolicy(learnt.agent), log, out, runner=EvalRunner)
    return EvalOutcome(code, log.path, summarize(read_log(log.path).records, goal_end="wall"))
