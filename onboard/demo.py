"""``onboard demo-toy``: learning on the toy maze, logged like a robot run."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from onboard import kernels, toy
from onboard.agent import Agent, Decision
from onboard.runlog import open_run_log


def run_toy_demo(method: str, episodes: int, seed: int, log_dir: Path, backend: str, quiet: bool = False) -> int:
    kernels.warm_up(announce=None if quiet else print)
    agent = Agent(toy.toy_agent_config(method, seed, backend), toy.toy_bfset())
    maze = toy.ToyMaze()
    optimum = maze.optimal_seconds()
    log = open_run_log(log_dir, f"toy-{method}-seed{seed}", agent, task="toy-maze",
                       task_config=maze.config.__dict__, episodes=episodes)

    def record_action(t: float, x: np.ndarray, decision: Decision, reward: float, seconds: float) -> None:
        log.write("action", episode=agent.episode, t=t, x=x, action=decision.index, u=decision.u, R=reward,
                  duration=seconds)

    results = []
    with log:
        for _ in range(episodes):
            alpha, tau = agent.alpha, agent.tau
            result = toy.run_episode(agent, maze, record_action)
            results.append(result)
            log.write("episode", index=result.episode, ret=result.ret, steps=result.actions, duration=result.seconds,
                      end_reason="goal" if result.reached else "time-limit", alpha=alpha, tau=tau)
            if not quiet and (result.episode + 1) % 25 == 0:
                window = results[-25:]
                print(f"episode {result.episode + 1:4d}  return {np.mean([r.ret for r in window]):6.2f}  "
                      f"reached {sum(r.reached for r in window):2d}/25  "
                      f"time {np.mean([r.seconds for r in window]):5.2f} s  tau {tau:.3f}", flush=True)
        log.write("checkpoint", episode=agent.episode, agent=agent.state_dict())
        log.sync()
    tail = results[-20:]
    print(f"{method}, seed {seed}: reached the goal in {toy.success_rate(results):.0%} of the last {len(tail)} "
          f"episodes, mean time {np.mean([r.seconds for r in tail]):.2f} s (optimum {optimum:.2f} s)")
    print(f"log: {log.path}")
    return 0
