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


PHYSICS_ONLY_S = 5.0  # simulated seconds of physics alone per measurement, spread over the learning episodes


def held_pose_physics(env: HumanoidEnv, seconds: float) -> tuple[float, float]:
    """(simulated s, s of ``stepSimulation``) of the robot holding the task's start pose: the
    servos are commanded every step as in learning, and only the physics step is timed (the
    world's ``physics_seconds``)."""
    env.reset()
    world = env.world
    pose = world.q.copy()
    steps = max(1, round(seconds / world.physics.dt))
    world.physics_seconds = 0.0
    for _ in range(steps):
        world.step(pose)
    return steps * world.physics.dt, world.physics_seconds


def learning_speed(condition: str = "5dof-sprdmp", task: str | None = None, method: str = "dcob",
                   episodes: int = 20, seed: int = 0, physics_dt: float | None = None) -> dict:
    """Each learning episode is followed by its share of the physics-only measurement, so that
    both see the same machine: a shared host's speed drifts by tens of per cent within minutes,
    which would otherwise show up in their ratio."""
    agent = make_agent(condition, method, seed=seed)
    with HumanoidEnv(condition, task, physics_dt=physics_dt, visual=False) as env:
        run_episode(env, agent)  # warm-up: numba compilation, first URDF parse
        sim = cpu = wall = learning_physics = held_sim = held_physics = 0.0
        for _ in range(episodes):
            env.world.physics_seconds = 0.0
            cpu_start, wall_start = time.process_time(), time.perf_counter()
            sim += run_episode(env, agent).seconds
            cpu += time.process_time() - cpu_start
            wall += time.perf_counter() - wall_start
            learning_physics += env.world.physics_seconds
            simulated, physics = held_pose_physics(env, PHYSICS_ONLY_S / episodes)
            held_sim, held_physics = held_sim + simulated, held_physics + physics
        max_time, dt = env.task.max_time, env.world.physics.dt
    rtf, physics_only = sim / cpu, held_sim / held_physics
    return {"condition": condition, "method": method, "physics_dt": dt, "episodes": episodes,
            "simulated_s": sim, "cpu_s": cpu, "wall_s": wall, "rtf_per_core": rtf, "rtf_wall": sim / wall,
            "physics_only_rtf": physics_only, "learning_to_physics_ratio": rtf / physics_only,
            "physics_share_of_learning": learning_physics / wall,
            "mean_episode_s": sim / episodes, "episodes_per_hour_per_core": 3600 * episodes / cpu,
            "full_episodes_per_hour_per_core": 3600 * rtf / max_time}
