"""``sim eval``: the acquired motion of a humanoid run, repeated without learning.

    outcome = evaluate(Path("logs/humanoid-5dof-grid-crawl-dcob-seed0-....msgpack"), episodes=5)
    outcome.summary["mean_return"]

The learner of the log's last checkpoint (or ``episode``'s) acts as
:class:`~onboard.agent.GreedyPolicy` (τ = 0, ties to the lowest index, no update) in the
environment the run learnt in, rebuilt from the log's ``env`` (condition, task, episode length,
physics step and floor, servos, touch filter), so a log evaluates alike under later code. The
physics is deterministic, so every greedy episode of one checkpoint is the same episode. With
``tau`` > 0 it acts as :class:`~onboard.agent.BoltzmannPolicy` instead: the selection of
learning at that fixed τ, Q frozen, its draws seeded with ``seed``. The new log,
``<run name>-eval-<UTC time>.msgpack`` beside the others, has the header of a ``sim run`` log
plus ``evaluation`` {source, source_sha256, episode, policy, episodes} and the action records of
every episode (what ``sim replay`` renders); ``sim run`` and ``sim sweep`` never take it for the
run itself.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from onboard.agent import BoltzmannPolicy, GreedyPolicy
from onboard.formats import read_log
from onboard.learnt import GREEDY, check_fits, evaluation_header, load_learnt, summarize
from onboard.runlog import open_run_log
from sim.conditions import condition as find_condition, state_names
from sim.experiment import RunError
from sim.humanoid.env import env_from_config
from sim.humanoid.runner import logged_episode, logged_versions, read_run


@dataclass(frozen=True)
class EvalOutcome:
    log: Path
    summary: dict[str, Any]


def evaluate(path: Path, episode: int | None = None, episodes: int = 5, log_dir: Path = Path("logs"),
             max_episode_seconds: float | None = None, tau: float = 0.0, seed: int = 0) -> EvalOutcome:
    """Run ``episodes`` episodes of the learner in the ``sim run`` log ``path`` and log them:
    greedy, or at ``tau`` > 0 Boltzmann with draws seeded by ``seed``."""
    if episodes < 1:
        raise RunError(f"--episodes {episodes}: evaluate at least 1 episode")
    if not tau >= 0:
        raise RunError(f"--tau {tau}: give 0 (greedy) or a temperature > 0")
    logged = read_run(path)  # RunError for a log that is not of `sim run`
    learnt = load_learnt(path, episode)
    config = logged.config
    if max_episode_seconds is not None:
        config = dataclasses.replace(config, max_episode_seconds=max_episode_seconds)
    n_dof = find_condition(config.condition).n_dof
    check_fits(learnt, body=config.condition, state_names=state_names(n_dof), what=f"the humanoid's {config.condition}",
               method=config.method, bfset_digest=logged.header.get("bfset_digest"))
    changes = {} if max_episode_seconds is None else {"max_time": max_episode_seconds}
    try:  # the run's own world, as logged
        env = env_from_config(logged.header["env"], visual=False, **changes)
    except (KeyError, TypeError, ValueError) as exc:
        raise RunError(f"{path}: its header's env does not describe an environment of this version ({exc!r}); "
                       "evaluate it with the package versions of its header") from None
    with env:
        log = open_run_log(Path(log_dir), f"{config.name}-eval", learnt.agent, condition=config.condition,
                           task=config.task, run=dataclasses.asdict(config), env=env.config.to_dict(),
                           episodes=episodes, packages=logged_versions(),
                           evaluation=evaluation_header(learnt, episodes, policy_text(tau, seed)))
        policy = BoltzmannPolicy(learnt.agent, tau, seed) if tau > 0 else GreedyPolicy(learnt.agent)
        with log:
            for _ in range(episodes):
                logged_episode(env, policy, log, with_actions=True)
    return EvalOutcome(log.path, summarize(read_log(log.path).records))


def policy_text(tau: float, seed: int) -> str:
    """What the evaluation log's header says of the policy."""
    return GREEDY if tau == 0 else f"boltzmann: tau = {tau:g} fixed, draws seeded with {seed}, no update"
