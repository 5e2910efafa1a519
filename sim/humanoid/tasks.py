"""The humanoid's tasks (Sect. 7.1.3, SPEC §3): reward rates, fall penalties, start pose, end.

r(t) is a rate per second; the env integrates it as Σ r·dt over the physics steps (SPEC §2.6)
and adds each fall penalty at most once per action, when the filtered touch of one of its
links first crosses the threshold during that action. ũ in the step cost (eq. 11) is the
N_D-dimensional DoF torque the paper names: the signed mean of the torques the servos
applied to each DoF's joints (exactly the DoF's torque when the coupled joints agree).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

TERMS = ("move", "rotation", "turn", "planar", "step_cost")  # the integrated terms, in rate() order
# The tasks that start lying have their own floor. SkyAI's friction is infinite; on the world's
# 2.0 a limb that pushes against the floor slides, and lying that decides the outcome: the greedy
# DCOB policy of the 4-DoF crawl sank its torso onto the floor and stayed, and its runs fell from
# -7 to -39 in their last 100 episodes. At 10 nothing slides (lying rollouts return bit for bit
# what they return at 10 000), and those runs do not fall (notebooks/data/fig8/README.md).
LYING_FLOOR_FRICTION = 10.0
# On that floor the 4-DoF crawl needs a finer step than the world's 5 ms: over 96 random 5 s
# rollouts its returns were 1.8 below the 0.625 ms reference's at 5 ms (2.5 ms: 1.7) and 1.0 at
# 1.25 ms, and half of the rollouts within 2.2 (1.5) and 0.7 of it. The turn is as close at 5 ms
# (+0.2, half within 0.35) as at 1.25 ms; tests/sim/test_humanoid_env.py holds both.
CRAWL_4DOF_PHYSICS_DT = 0.00125


@dataclass(frozen=True)
class FallPenalty:
    """``penalty`` once per action in which any of ``links`` touches the floor."""

    links: tuple[str, ...]
    penalty: float


@dataclass(frozen=True)
class Task:
    """r = forward·ċ0x + heading·(ċ0x e_z1 + ċ0y e_z2) − rotation_cost·|ω_z| + turn·ω_z
    − planar_cost·‖(ċ0x, ċ0y)‖ − torque_cost·‖ũ‖, minus the fall penalties; e_z is the body's
    z axis (towards the head) in world coordinates."""

    name: str
    start: str  # a pose of sim.humanoid.model.POSES
    forward: float = 0.0  # eq. 10
    heading: float = 0.0  # eq. 13
    rotation_cost: float = 0.0  # eq. 14
    turn: float = 0.0  # eq. 16
    planar_cost: float = 0.0  # eq. 17
    torque_cost: float = 2e-5  # eq. 11
    falls: tuple[FallPenalty, ...] = ()
    max_time: float = 20.0  # s: the episode ends when t reaches it
    min_return: float = -40.0  # or when the return drops below this
    physics_dt: float | None = None  # s: the physics step this task needs (None: the world's default)
    floor_friction: float | None = None  # the floor friction this task needs (None: the world's default)

    def physics_overrides(self) -> dict[str, float]:
        """The PhysicsConfig fields this task sets (``dt``, ``floor_friction``)."""
        wanted = {"dt": self.physics_dt, "floor_friction": self.floor_friction}
        return {k: v for k, v in wanted.items() if v is not None}

    def rate(self, v: tuple[float, float, float], w: tuple[float, float, float], ez: tuple[float, float],
             torque_norm: float) -> tuple[float, ...]:
        """The terms of r(t) (per second, signed as they enter r), in the order of TERMS."""
        return (self.forward * v[0] + self.heading * (v[0] * ez[0] + v[1] * ez[1]),
                -self.rotation_cost * abs(w[2]),
                self.turn * w[2],
                -self.planar_cost * math.hypot(v[0], v[1]),
                -self.torque_cost * torque_norm)

    def weights(self) -> dict[str, float]:
        """The weight of each term of TERMS in r; 0 for the terms the task leaves out."""
        return {"move": abs(self.forward) + abs(self.heading), "rotation": self.rotation_cost, "turn": self.turn,
                "planar": self.planar_cost, "step_cost": self.torque_cost}


TASKS: dict[str, Task] = {
    # eq. 9–11: r_fd = 4 when the body or the head touches
    "crawl": Task("crawl", "standing", forward=50.0, falls=(FallPenalty(("torso", "head"), 4.0),)),
    # eq. 12–14, for the 4-DoF configuration
    "crawl-4dof": Task("crawl-4dof", "lying", heading=50.0, rotation_cost=5.0,
                       falls=(FallPenalty(("torso", "head"), 4.0),), physics_dt=CRAWL_4DOF_PHYSICS_DT,
                       floor_friction=LYING_FLOOR_FRICTION),
    # eq. 15–17: r'_fd = 4 for the body, 0.1 for the head
    "turn": Task("turn", "lying", turn=2.5, planar_cost=0.5,
                 falls=(FallPenalty(("torso",), 4.0), FallPenalty(("head",), 0.1)),
                 floor_friction=LYING_FLOOR_FRICTION),
}


def task(name: str) -> Task:
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; choose one of {', '.join(TASKS)}")
    return TASKS[name]


def default_task(n_dof: int) -> str:
    """The paper's crawling task of an N_D-DoF condition (Sect. 7.1.3)."""
    return "crawl-4dof" if n_dof == 4 else "crawl"
