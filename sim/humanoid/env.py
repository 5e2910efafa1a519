"""The humanoid environment: a condition's DoF configuration, a task, and the world (SPEC §3).

    env = HumanoidEnv("5dof-sprdmp", "crawl")
    x = env.reset()                                   # the state of eq. 8
    R, x, done, info = env.run(decision.motion)       # one agent action

:meth:`run` executes a motion as the robot's runtime does: every control period (5 ms,
``sim.conditions.CONTROL_PERIOD``) it sends ``motion.target(period, x)`` (x: the state at
the start of the period) through the DoF map to the joints, clamped to their ranges, and
steps the physics ``CONTROL_PERIOD/dt`` times; after every physics step it integrates the
task's reward rate and advances the touch filters. The action ends after ``n_periods``
periods, or earlier when the episode ends: at ``task.max_time`` (20 s) or when the return
drops below ``task.min_return`` (−40), checked every control period.

Nothing in the environment is random: the same commands give bit-identical returns, in
any process, because :meth:`reset` rebuilds the world.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from onboard.actions import Motion
from sim.conditions import CONTROL_PERIOD, Condition, condition as find_condition, state_names
from sim.humanoid import model
from sim.humanoid.control import ServoConfig
from sim.humanoid.dof import dof_map
from sim.humanoid.tasks import TERMS, FallPenalty, Task, default_task, task as find_task
from sim.humanoid.touch import TouchConfig, TouchFilter
from sim.humanoid.world import HumanoidWorld, PhysicsConfig, link_index

_LOWER = np.array([j.lower for j in model.JOINTS])
_UPPER = np.array([j.upper for j in model.JOINTS])


class HoldTarget:
    """A motion that sends one fixed DoF target for ``n_periods`` control periods (random
    motion for the allocators, a Gymnasium action)."""

    __slots__ = ("q", "n_periods")
    reads_state = False  # the target does not depend on x

    def __init__(self, q: np.ndarray, n_periods: int = 1) -> None:
        self.q, self.n_periods = q, n_periods

    def target(self, period: int, x: np.ndarray) -> np.ndarray:
        return self.q


@dataclass(frozen=True)
class EnvConfig:
    """Everything that defines an environment; ``to_dict`` goes into run headers."""

    condition: str
    task: Task
    physics: PhysicsConfig = PhysicsConfig()
    servo: ServoConfig = ServoConfig()
    touch: TouchConfig = TouchConfig()

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class ActionInfo:
    """What :meth:`HumanoidEnv.run` reports besides R: the integrated terms of r (TERMS), the
    fall penalties charged, and why the episode ended (None: it goes on)."""

    seconds: float
    terms: dict[str, float]
    falls: tuple[tuple[str, ...], ...]
    fall_penalty: float
    end: str | None = None  # "time" | "return"
    t: float = 0.0


def env_from_config(config: dict[str, Any], visual: bool = True, **task_changes: Any) -> "HumanoidEnv":
    """The environment an ``EnvConfig.to_dict()`` describes (a run log's ``env``), with
    ``task_changes`` (e.g. ``max_time``) applied to its task. KeyError, TypeError or
    ValueError for a dict this code does not read."""
    falls = tuple(FallPenalty(tuple(f["links"]), f["penalty"]) for f in config["task"]["falls"])
    task = Task(**{**config["task"], "falls": falls, **task_changes})
    return HumanoidEnv(config["condition"], task, physics=PhysicsConfig(**config["physics"]),
                       servo=ServoConfig(**config["servo"]), touch=TouchConfig(**config["touch"]), visual=visual)


class HumanoidEnv:
    def __init__(self, condition: str | Condition, task: str | Task | None = None, *,
                 physics_dt: float | None = None, physics: PhysicsConfig | None = None,
                 servo: ServoConfig = ServoConfig(), touch: TouchConfig = TouchConfig(), visual: bool = True) -> None:
        cond = find_condition(condition) if isinstance(condition, str) else condition
        self.task: Task = find_task(task or default_task(cond.n_dof)) if not isinstance(task, Task) else task
        if physics is None:  # the world's settings, with the task's own step and floor friction
            physics = PhysicsConfig(**self.task.physics_overrides())
        if physics_dt is not None:
            physics = dataclasses.replace(physics, dt=physics_dt)
        self.config = EnvConfig(cond.name, self.task, physics, servo, touch)
        self.condition = cond
        self.dof = dof_map(cond.n_dof)
        self.state_dim = cond.state_dim
        self.state_names = state_names(cond.n_dof)
        self.substeps = round(CONTROL_PERIOD / physics.dt)
        if self.substeps < 1 or abs(self.substeps * physics.dt - CONTROL_PERIOD) > 1e-12:
            raise ValueError(f"physics_dt {physics.dt} s must divide the control period {CONTROL_PERIOD} s")
        self.max_periods = round(self.task.max_time / CONTROL_PERIOD)
        # fall links, each once, and per penalty the positions of its links among them
        self._fall_names = tuple(dict.fromkeys(n for f in self.task.falls for n in f.links))
        self._fall_links = [link_index(n) for n in self._fall_names]
        self._fall_groups = [[self._fall_names.index(n) for n in f.links] for f in self.task.falls]
        self.world = HumanoidWorld(physics, servo, visual=visual)
        self.touch = TouchFilter(len(self._fall_links), physics.dt, touch)
        self.periods = 0
        self.episode_return = 0.0
        self._x = np.zeros(self.state_dim)

    @property
    def t(self) -> float:
        """Simulated seconds since the reset (control periods × 5 ms)."""
        return self.periods * CONTROL_PERIOD

    def reset(self, pose: model.Pose | None = None) -> np.ndarray:
        """Start an episode in the task's start pose (or ``pose``); returns x."""
        self.world.reset(pose or model.POSES[self.task.start])
        self.touch.reset()
        self.periods = 0
        self.episode_return = 0.0
        self._x = self._state()
        return self._x.copy()

    def _state(self) -> np.ndarray:
        """eq. 8: (c0z, quaternion w x y z, q_{1:N_D}, ċ0, ω, q̇_{1:N_D}); c0 is the torso's centre of mass."""
        pos, (qx, qy, qz, qw), lin, ang = self.world.base()
        return np.concatenate(((pos[2], qw, qx, qy, qz), self.dof.dofs(self.world.q), lin, ang,
                               self.dof.dofs(self.world.v)))

    def run(self, motion: Motion) -> tuple[float, np.ndarray, bool, ActionInfo]:
        """Execute one action; returns (R, x', done, info)."""
        world, task, dof, dt = self.world, self.task, self.dof, self.world.physics.dt
        step, base, dofs, rate = world.step, world.base, dof.dofs, task.rate  # the per-step calls
        terms = [0.0] * len(TERMS)
        charged = [False] * len(task.falls)
        lump = 0.0
        end = None
        x = self._x
        reads_state = getattr(motion, "reads_state", True)  # BFTrans and held targets do not: x at the end only
        n = 0
        while n < motion.n_periods and end is None:
            q_target = np.minimum(np.maximum(dof.joints(motion.target(n, x)), _LOWER), _UPPER)
            for _ in range(self.substeps):
                step(q_target)
                _, (qx, qy, qz, qw), lin, ang = base()
                ez = (2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx))  # the body's z axis: the rotation's 3rd column
                u = dofs(world.tau)  # ũ of eq. 11
                rates = rate(lin, ang, ez, math.sqrt(u.dot(u)))
                terms = [a + r * dt for a, r in zip(terms, rates)]
                if self._fall_links:
                    lump += self._charge_falls(charged)
            n += 1
            self.periods += 1
            if reads_state:
                x = self._state()
            if self.periods >= self.max_periods:
                end = "time"
            elif self.episode_return + sum(terms) - lump < task.min_return:
                end = "return"
        if not reads_state:
            x = self._state()
        self._x = x
        reward = sum(terms) - lump
        self.episode_return += reward
        info = ActionInfo(n * CONTROL_PERIOD, dict(zip(TERMS, terms)),
                          tuple(f.links for f, c in zip(self.task.falls, charged) if c), lump, end, self.t)
        return reward, x.copy(), end is not None, info

    def _charge_falls(self, charged: list[bool]) -> float:
        """Advance the touch filters by one physics step; the penalties of the falls that began
        now, each at most once per action (r_fd of eq. 9 and 15), marking them in ``charged``."""
        touching = self.touch.update(self.world.touching(self._fall_links))
        if not any(touching):
            return 0.0
        penalty = 0.0
        for g, (fall, members) in enumerate(zip(self.task.falls, self._fall_groups)):
            if not charged[g] and any(touching[i] for i in members):
                charged[g] = True
                penalty += fall.penalty
        return penalty

    def close(self) -> None:
        self.world.close()

    def __enter__(self) -> "HumanoidEnv":
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
