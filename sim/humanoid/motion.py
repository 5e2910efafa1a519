"""Random motion of the humanoid: the data set {x, ũ, v} of the dynamics-based allocation
(Sect. 6.3, eq. 7; SPEC §5), made "by moving the robot randomly".

    data = humanoid_random_motion(50_000, seed=0)     # offline.alloc.motion_data.MotionData

How the robot is moved: each episode starts in the crawl task's standing pose (or a pose of
``starts``, drawn per episode) and lasts ``episode_time`` seconds; a uniformly random target
inside the coupled joints' ranges (:func:`dof_ranges`) is sent to the servos and held for a
random time, uniform in ``hold`` seconds, then replaced. A fall does not end the episode: the
crawl task goes on on the ground (Sect. 7.1.3), so its BFs need those states too.

One sample per control period Δt = 5 ms, the step at which the robot takes a command:
- x: the state of eq. 8 at the start of the period (21-D for 5-DoF);
- ũ: the N_D DoF torques the servos applied in the period's last physics step, the paper's
  command ("the command input ũ is a N_D-dimensional joint torque", Sect. 7.1.2; the same ũ
  as the step cost of eq. 11), or with ``command="target"`` the DoF targets sent;
- v: "a velocity of next time step": the velocity part of eq. 8 at the end of the period,
  (ċ0, ω, q̇_{1:N_D}) (11-D for 5-DoF). Predicting it from x (which holds the present
  velocity) and ũ is the robot's dynamics over one step, and its residual variance is in
  (m/s)², (rad/s)², the units of SkyAI's division threshold σ² > 1.
"""
from __future__ import annotations

import dataclasses
import math
from functools import lru_cache
from typing import Sequence

import numpy as np

from offline.alloc.motion_data import MotionData, sample_random_motion
from sim.conditions import CONTROL_PERIOD, velocity_state_indices
from sim.humanoid import model
from sim.humanoid.dof import dof_map
from sim.humanoid.env import HoldTarget, HumanoidEnv
from sim.humanoid.tasks import Task

COMMANDS = ("torque", "target")


@lru_cache(maxsize=None)
def dof_ranges(n_dof: int) -> tuple[np.ndarray, np.ndarray]:
    """The range of each DoF in which every joint of its group stays within its own range."""
    to_joints = dof_map(n_dof).to_joints
    lower = np.array([j.lower for j in model.JOINTS])
    upper = np.array([j.upper for j in model.JOINTS])
    low, high = np.full(n_dof, -np.inf), np.full(n_dof, np.inf)
    for joint, dof in zip(*np.nonzero(to_joints)):
        sign = to_joints[joint, dof]
        a, b = sorted((sign * lower[joint], sign * upper[joint]))
        low[dof], high[dof] = max(low[dof], a), min(high[dof], b)
    return low, high


def humanoid_random_motion(n_samples: int, seed: int = 0, *, condition: str = "5dof-dyn",
                           hold: tuple[float, float] = (0.05, 0.5), episode_time: float = 5.0,
                           starts: Sequence[str] = ("standing",), command: str = "torque") -> MotionData:
    """``n_samples`` samples {x, ũ, v} of random motion in ``condition``'s DoF configuration
    (see the module doc); the same seed gives the same data."""
    if command not in COMMANDS:
        raise ValueError(f"command: {command!r}; choose one of {', '.join(COMMANDS)}")
    if not 0 < hold[0] <= hold[1]:
        raise ValueError(f"hold: need 0 < min <= max seconds, got {hold}")
    unknown = [s for s in starts if s not in model.POSES]
    if not starts or unknown:
        raise ValueError(f"starts: {unknown or 'none given'}; choose from {', '.join(model.POSES)}")
    # no reward and no fall penalty: only the time limit ends an episode
    task = Task("random-motion", starts[0], torque_cost=0.0, max_time=episode_time, min_return=-math.inf)
    hold_periods = (max(1, round(hold[0] / CONTROL_PERIOD)), max(1, round(hold[1] / CONTROL_PERIOD)))
    with HumanoidEnv(condition, task, visual=False) as env:
        n_dof = env.condition.n_dof
        low, high = dof_ranges(n_dof)
        velocity = np.asarray(velocity_state_indices(n_dof))
        motion = HoldTarget(np.zeros(n_dof))
        left = 0  # periods the present target is still held

        def reset(rng: np.random.Generator) -> np.ndarray:
            nonlocal left
            left = 0
            return env.reset(model.POSES[starts[int(rng.integers(len(starts)))]])

        def step(x: np.ndarray, rng: np.random.Generator):
            nonlocal left
            if left == 0:
                motion.q = rng.uniform(low, high)
                left = int(rng.integers(hold_periods[0], hold_periods[1] + 1))
            left -= 1
            _, x_next, done, info = env.run(motion)
            u = env.dof.dofs(env.world.tau) if command == "torque" else motion.q
            return u, x_next, info.seconds, done

        data = sample_random_motion(step, reset, n_samples, np.random.default_rng(seed),
                                    velocity=lambda x, x_next, seconds: x_next[velocity])
        physics = dataclasses.asdict(env.world.physics)  # the motion, and so the BFs, depend on the step
    return MotionData(data.x, data.u, data.v, data.notes,
                      {**data.source, "robot": "humanoid", "condition": condition, "seed": seed, "physics": physics,
                       "sample_period": CONTROL_PERIOD, "hold": list(hold), "episode_time": episode_time,
                       "starts": list(starts), "command": command, "v": "velocity part of eq. 8 one period later"})
