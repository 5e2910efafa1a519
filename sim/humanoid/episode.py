"""One learning episode of an onboard Agent in the humanoid environment (SPEC §2.5).

    agent = make_agent("5dof-sprdmp", "dcob", seed=1)
    with HumanoidEnv("5dof-sprdmp", "crawl") as env:
        result = run_episode(env, agent)

The agent learns as it would on the robot: R of each action is ∫ r dt plus the fall
penalties, x' the state it ended in. An episode cut off below the minimum return ends
as terminal (a failure, V' = 0 under the agent's "terminal" episode end); one that reaches
the time limit bootstraps.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from onboard.agent import Agent, AgentConfig, Decision
from onboard.bfset import BFSet
from onboard.qlambda import QLambdaConfig
from sim.conditions import Condition, condition as find_condition, state_names
from sim.humanoid.env import HumanoidEnv


@dataclass(frozen=True)
class EpisodeResult:
    episode_return: float
    actions: int
    seconds: float  # simulated
    end: str  # "time" | "return"


# Sect. 7.1.5 gives every humanoid condition the same schedules; SkyAI's turning task starts the
# Boltzmann temperature at tau0 = 1 instead of 5 (SPEC §2), the rest as for crawling.
TASK_QLAMBDA: dict[str, dict[str, float]] = {"turn": {"tau0": 1.0}}


def task_qlambda(task_name: str) -> QLambdaConfig:
    """The humanoid's Q(λ) parameters for learning ``task_name``."""
    return QLambdaConfig.humanoid(**TASK_QLAMBDA.get(task_name, {}))


def make_agent(condition: str | Condition, method: str = "dcob", seed: int = 0, bfset: BFSet | None = None,
               qlambda: QLambdaConfig = QLambdaConfig()) -> Agent:
    """An agent of the paper's humanoid setup (Sect. 7.1.4–7.1.5) on the condition's BF set."""
    cond = find_condition(condition) if isinstance(condition, str) else condition
    bfset = bfset or cond.bfset()
    if bfset is None:
        raise FileNotFoundError(f"{cond.name}: no BF set at {cond.bf_file}; run `offline alloc {cond.allocator}`")
    config = AgentConfig(actions=cond.action_config(method), qlambda=qlambda, state_dim=cond.state_dim,
                         state_names=state_names(cond.n_dof), seed=seed)
    return Agent(config, bfset)


ActionObserver = Callable[[float, np.ndarray, Decision, float, float], None]  # as onboard.toy's


def run_episode(env: HumanoidEnv, agent: Agent, on_action: ActionObserver | None = None) -> EpisodeResult:
    """One episode; ``on_action(t_start, x_start, decision, R, seconds)`` is called after every
    action, before the agent learns from it (so ``agent.core.chosen()`` is still that action's)."""
    x = env.reset()
    decision = agent.begin_episode(x)
    actions = 0
    while True:
        t = env.t
        reward, x_next, done, info = env.run(decision.motion)
        actions += 1
        if on_action is not None:
            on_action(t, x, decision, reward, info.seconds)
        x = x_next
        if done:
            agent.end_episode(reward, x, terminal=info.end == "return", seconds=info.seconds)
            return EpisodeResult(env.episode_return, actions, env.t, info.end)
        decision = agent.step(reward, x, seconds=info.seconds)
