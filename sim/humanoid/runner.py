"""One learning run of the humanoid, logged and resumable (``sim run``, SPEC §6).

    config = RunConfig("5dof-grid", "crawl", "dcob", seed=0, episodes=2000)
    outcome = execute(config, Path("logs"), resume="auto")   # new, continued, or already complete

The log is the stream of ``onboard run`` (onboard.formats; offline.logs reads it unchanged):

* header: ``open_run_log``'s (agent config, BF set and its digest, seed, versions, host) plus
  ``condition``, ``task``, ``run`` (this RunConfig) and ``env`` (the HumanoidEnv's EnvConfig),
  so the run can be rebuilt from the log alone;
* ``action`` {episode, t, x, action, u, R, duration, d_n_x}, for the episodes that
  ``action_records`` selects: x is the state the action started in and d_n_x its D_N(x), so
  ``agent.space.motion(u, x, d_n_x)`` rebuilds the motion exactly;
* ``episode`` {index, ret, steps, duration, end_reason, alpha, tau, wall_s} (wall_s: the
  episode's wall-clock seconds, the only field that differs between identical runs);
* ``checkpoint`` {episode, agent: Agent.state_dict()} every ``checkpoint_every`` episodes and
  after the last one. Not after every episode: a 5dof-grid DCOB learner is 1.5 MB.

Resuming restores the last checkpoint, re-runs the episodes logged after it without writing
them, checking each return bit for bit against the log, and carries on. So a kill at any
moment loses no logged episode, only compute (the episodes since the checkpoint and the one in
progress), and the resumed run's returns are those of an uninterrupted run. A run is finished
when its learner is saved after its last episode; a log of all episodes whose final checkpoint
was cut off is resumed like any other.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Callable, Literal

from onboard.agent import Agent, GreedyPolicy
from onboard.formats import LogWriter, pack, read_log, unpack
from onboard.learnt import check_fits, load_learnt
from onboard.runlog import open_run_log, package_versions
from sim.conditions import condition as find_condition, state_names
from sim.experiment import ActionRecords, RunConfig, RunError
from sim.humanoid.env import HumanoidEnv
from sim.humanoid.episode import make_agent, run_episode, task_qlambda
from sim.humanoid.tasks import task as find_task

END_REASONS = {"time": "time-limit", "return": "return-floor"}  # the words of onboard run's logs
IDENTITY = ("condition", "task", "method", "seed", "agent")  # one log per such run in a log folder
RESULT_FIELDS = IDENTITY + ("max_episode_seconds", "physics_dt")  # what else changes the returns

Progress = Callable[[int, int, float], None]  # (episodes done, of total, the last return)


@dataclass(frozen=True)
class LoggedRun:
    """What a log holds of a run: its config, the returns so far and the last checkpoint."""

    path: Path
    header: dict
    config: RunConfig
    returns: tuple[float, ...]  # of episodes 0, 1, ...
    checkpoint: dict | None  # the last Agent.state_dict() logged
    saved: int  # the episodes it had learnt (0: no checkpoint)

    def finished(self, episodes: int) -> bool:
        """Learnt to ``episodes`` and saved: a run stopped after its last episode record but
        before its last checkpoint is not finished (resuming it re-runs and saves)."""
        return self.saved >= episodes

    def check(self, **wanted: object) -> None:
        """RunError naming every field of ``wanted`` this log's run does not have."""
        logged = dataclasses.asdict(self.config)
        wrong = [f"{k} {logged[k]!r}, not {v!r}" for k, v in wanted.items() if logged[k] != v]
        if wrong:
            raise RunError(f"{self.path} is a log of another run ({'; '.join(wrong)}); pass the options of that run, "
                           "or another log or --log-dir")


def make_env(config: RunConfig) -> HumanoidEnv:
    task = find_task(config.task)
    if config.max_episode_seconds is not None:
        task = dataclasses.replace(task, max_time=config.max_episode_seconds)
    try:
        return HumanoidEnv(config.condition, task, physics_dt=config.physics_dt, visual=False)
    except ValueError as exc:  # a physics step that does not divide the control period
        raise RunError(f"{exc}; pick another --physics-dt") from None


def _make_agent(config: RunConfig) -> Agent:
    try:
        return make_agent(config.condition, config.method, config.seed, qlambda=task_qlambda(config.task))
    except FileNotFoundError as exc:  # an allocated BF set not generated yet
        raise RunError(str(exc)) from None


def _starting_agent(config: RunConfig) -> tuple[Agent, dict]:
    """A fresh learner, or with ``config.agent`` that agent (checked against the condition, the
    method and the BF set) started over; and what the log header says of where it came from."""
    if config.agent is None:
        return _make_agent(config), {}
    cond = find_condition(config.condition)
    learnt = load_learnt(Path(config.agent))
    bfset = cond.bfset()
    check_fits(learnt, body=cond.name, state_names=state_names(cond.n_dof), what=f"the humanoid's {cond.name}",
               method=config.method, bfset_digest=bfset.digest if bfset is not None else None)
    learnt.agent.start_over()
    return learnt.agent, {"agent_source": learnt.provenance()}


def read_run(path: Path) -> LoggedRun:
    contents = read_log(path)  # FormatError for a file that is no run log at all
    header = contents.header
    if not isinstance(header.get("run"), dict) or "env" not in header:
        raise RunError(f"{path}: not a `sim run` log (its header has no run config); pass a log written by sim run")
    returns: dict[int, float] = {}
    checkpoint, saved = None, 0
    for record in contents.records:
        if record["type"] == "episode":
            returns[record["index"]] = record["ret"]  # an episode re-run after a resume is the same
        elif record["type"] == "checkpoint":
            checkpoint, saved = record["agent"], record["episode"]
    if sorted(returns) != list(range(len(returns))):
        raise RunError(f"{path}: its episode records are not numbered 0, 1, ...; the log is damaged, start a new run")
    return LoggedRun(path, header, RunConfig(**header["run"]), tuple(returns[i] for i in range(len(returns))),
                     checkpoint, saved)


def find_run(config: RunConfig, log_dir: Path) -> LoggedRun | None:
    """The most advanced log of this run (IDENTITY) in ``log_dir``; RunError if it was run otherwise."""
    runs = [read_run(p) for p in sorted(Path(log_dir).glob(f"{config.name}-*.msgpack"))]
    runs = [r for r in runs if all(getattr(r.config, k) == getattr(config, k) for k in IDENTITY)
            and "evaluation" not in r.header]  # `sim eval` logs are named after the run they evaluate
    found = max(runs, key=lambda r: (r.saved, len(r.returns)), default=None)
    if found is not None:
        found.check(**{k: getattr(config, k) for k in RESULT_FIELDS})
    return found


@dataclass(frozen=True)
class RunOutcome:
    path: str
    config: RunConfig
    status: Literal["new", "resumed", "complete"]  # complete: nothing was left to do
    returns: tuple[float, ...]

    @property
    def complete(self) -> bool:
        return len(self.returns) >= self.config.episodes

    @property
    def last10(self) -> float:
        """The performance of the acquired motion: the mean return of the last ten episodes (Fig. 14)."""
        tail = self.returns[-10:]
        return sum(tail) / len(tail) if tail else float("nan")


def execute(config: RunConfig, log_dir: Path, resume: str | Path | None = None,
            progress: Progress | None = None) -> RunOutcome:
    """Learn ``config`` in ``log_dir``. ``resume``: None starts a new log unless one of this run
    is there (complete: nothing to do; partial: RunError naming --resume); ``"auto"`` continues
    that one; a path continues that log (``config``'s RESULT_FIELDS must match it)."""
    if resume is None or resume == "auto":
        logged = find_run(config, log_dir)
        if logged is not None and not logged.finished(config.episodes) and resume is None:
            raise RunError(f"{logged.path} is this run unfinished ({len(logged.returns)} of {config.episodes} episodes "
                           f"logged, the learner saved after {logged.saved}); continue it with --resume auto (or "
                           "--resume PATH), or pass another --log-dir")
    else:
        logged = read_run(Path(resume))
        if "evaluation" in logged.header:
            raise RunError(f"{logged.path} is an evaluation log (`sim eval`), not a learning run; pass the log of the "
                           "run it evaluated")
        logged.check(**{k: getattr(config, k) for k in RESULT_FIELDS})
    if logged is None:
        return _learn(config, log_dir, None, progress)
    if logged.finished(config.episodes):
        return RunOutcome(str(logged.path), config, "complete", logged.returns)
    return _learn(config, log_dir, logged, progress)  # RESULT_FIELDS agree; the rest is this call's


def _learn(config: RunConfig, log_dir: Path, logged: LoggedRun | None, progress: Progress | None) -> RunOutcome:
    with make_env(config) as env:
        if logged is None:
            agent, origin = _starting_agent(config)
            log = open_run_log(Path(log_dir), config.name, agent, condition=config.condition,
                               task=config.task, run=dataclasses.asdict(config), env=env.config.to_dict(),
                               episodes=config.episodes, packages=logged_versions(), **origin)
            returns: list[float] = []
        else:
            agent = (Agent.from_state_dict(logged.checkpoint, str(logged.path)) if logged.checkpoint
                     else _starting_agent(config)[0])
            _check_unchanged(logged, env, agent)
            log = LogWriter(logged.path, resume=True)  # trims a record cut off by the kill
            returns = list(logged.returns)
        records = ActionRecords.parse(config.action_records)
        with log:
            while agent.episode < config.episodes:
                index = agent.episode
                if index < len(returns):  # logged after the checkpoint: re-run, unlogged, and compare
                    ret = run_episode(env, agent).episode_return
                    if ret != returns[index]:
                        raise RunError(f"{log.path}: episode {index} returns {ret!r} on resume, the log says "
                                       f"{returns[index]!r}; resume it with the package versions of its header")
                else:
                    returns.append(logged_episode(env, agent, log, records.wanted(index, config.episodes)))
                if agent.episode % config.checkpoint_every == 0 or agent.episode == config.episodes:
                    log.write("checkpoint", episode=agent.episode, agent=agent.state_dict())
                    log.sync()
                _report(progress, agent.episode, config.episodes, returns[index])
    return RunOutcome(str(log.path), config, "new" if logged is None else "resumed", tuple(returns))


def logged_episode(env: HumanoidEnv, agent: Agent | GreedyPolicy, log: LogWriter, with_actions: bool) -> float:
    """Run one episode and log it: its action records if ``with_actions``, then its episode record."""
    index, alpha, tau = agent.episode, agent.alpha, agent.tau

    def record(t, x, decision, reward, seconds) -> None:
        log.write("action", episode=index, t=t, x=x, action=decision.index, u=decision.u, R=reward,
                  duration=seconds, d_n_x=agent.core.chosen()[2])

    start = time.perf_counter()
    result = run_episode(env, agent, record if with_actions else None)
    log.write("episode", index=index, ret=result.episode_return, steps=result.actions, duration=result.seconds,
              end_reason=END_REASONS[result.end], alpha=alpha, tau=tau, wall_s=time.perf_counter() - start)
    return result.episode_return


def _check_unchanged(logged: LoggedRun, env: HumanoidEnv, agent: Agent) -> None:
    """This code must build the environment and the learner the log was written with."""
    header = logged.header
    for what, ours, theirs in (("environment", env.config.to_dict(), header["env"]),
                               ("agent", agent.config.to_dict(), header["agent_config"]),
                               ("BF set", agent.bfset.digest, header["bfset_digest"])):
        where = _first_difference(unpack(pack(ours)), theirs)  # through msgpack: tuples come back as lists
        if where is not None:
            raise RunError(f"{logged.path}: this code builds another {what} than the log's ({where}); resume it "
                           "with the package versions of its header")


def _first_difference(ours: object, theirs: object, where: str = "") -> str | None:
    if isinstance(ours, dict) and isinstance(theirs, dict):
        for key in sorted(ours.keys() | theirs.keys(), key=str):
            found = _first_difference(ours.get(key), theirs.get(key), f"{where}.{key}" if where else str(key))
            if found is not None:
                return found
        return None
    return None if ours == theirs else f"{where or 'value'}: {theirs!r} in the log, {ours!r} here"


def logged_versions() -> dict[str, str]:
    return {**package_versions(), "pybullet": metadata.version("pybullet")}


def _report(progress: Progress | None, done: int, total: int, ret: float) -> None:
    if progress is not None:
        progress(done, total, ret)
