"""Speed of the humanoid with a learning agent in the loop: simulated seconds per CPU second
(the real-time factor of one core: one DIRECT client per process, SPEC §3.1) and episodes per
hour per core, both at the measured episode lengths and for full 20 s episodes; and, on the same
world and settings, the physics alone (``stepSimulation`` while the servos hold the task's start
pose), so that the share of the agent and the Python around the physics is the ratio of the two; and
the physics steps' own share of the learning run's time, which does not depend on how much a
standing robot's step costs against a fallen one's.
"""
from __future__ import annotations

import time

from sim.humanoid.env import HumanoidEnv
from sim.humanoid.episode import make_agent, run_episode


def physics_only_rtf(env: HumanoidEnv, seconds: float = 5.0) -> float:
    """Simulated seconds per second of ``stepSimulation`` alone (the world's ``physics_seconds``),
    the robot holding the start pose of the task: the servos are commanded every step as in
    learning, but only the physics step is timed."""
    env.reset()
    world = env.world
    pose = world.q.copy()
    steps = round(seconds / world.physics.dt)
    world.physics_seconds = 0.0
    for _ in range(steps):
        world.step(pose)
    return steps * world.physics.dt / world.physics_seconds


def learning_speed(condition: str = "5dof-sprdmp", task: str | None = None, method: str = "dcob",
                   episodes: int = 20, seed: int = 0, physics_dt: float | None = None) -> dict:
    agent = make_agent(condition, method, seed=seed)
    with HumanoidEnv(condition, task, physics_dt=physics_dt, visual=False) as env:
        run_episode(env, agent)  # warm-up: numba compilation, first URDF parse
        sim = 0.0
        env.world.physics_seconds = 0.0
        cpu, wall = time.process_time(), time.perf_counter()
        for _ in range(episodes):
            sim += run_episode(env, agent).seconds
        cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
        physics_share = env.world.physics_seconds / wall
        physics_only = physics_only_rtf(env)
        max_time, dt = env.task.max_time, env.world.physics.dt
    rtf = sim / cpu
    return {"condition": condition, "method": method, "physics_dt": dt, "episodes": episodes,
            "simulated_s": sim, "cpu_s": cpu, "wall_s": wall, "rtf_per_core": rtf, "rtf_wall": sim / wall,
            "physics_only_rtf": physics_only, "learning_to_physics_ratio": rtf / physics_only,
            "physics_share_of_learning": physics_share,
            "mean_episode_s": sim / episodes, "episodes_per_hour_per_core": 3600 * episodes / cpu,
            "full_episodes_per_hour_per_core": 3600 * rtf / max_time}
