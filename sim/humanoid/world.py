"""The humanoid's physical world: one PyBullet DIRECT client with a floor and the robot (SPEC §3, §3.1).

    world = HumanoidWorld(PhysicsConfig(), ServoConfig())
    world.reset(POSES["lying"])
    world.step(q_target)                  # one physics step of the 17 servos
    world.q, world.v, world.tau           # joint angles, velocities, applied torques
    world.base()                          # position, quaternion (x, y, z, w), velocity, ω

:meth:`reset` rebuilds everything (resetSimulation + loadURDF), so the same commands give
bit-identical trajectories in any process (``restoreState`` is not bit-exact). The robot's
links have friction 1 and the floor ``floor_friction`` (PyBullet multiplies the two, so the
foot–floor coefficient is ``floor_friction``; SkyAI's is infinite), restitution 0, no default
link or joint damping, inertia from the URDF, self-collision between links that are not
parent and child. A start pose that would put a link into the floor (the lying pose of
SkyAI's ODE model sinks 2 mm into ours) is lifted until it rests on it.

Step and solver (measured on this model; tests/sim/test_humanoid_env.py and
test_humanoid_control.py hold the first three against a 0.625 ms, 50-iteration reference):
the default is one 5 ms step per control period with the Dantzig LCP solver at 20 iterations.
The joints stay within 0.0037 rad of a 5 µs explicit-PD reference (2.5 ms: 0.0033); a scripted
2 s crawl returns within 0.16 of the reference (2.5 ms, 50 iterations, the old default: 0.22);
the first two falls of scripted falling rollouts land in the same actions within 0.025 s; over
random-target rollouts the returns agree in the mean. What 5 ms costs: after a fall the
rollouts are chaotic, so single random rollouts differ from the reference by several units of
return at 5 ms as at 2.5 ms, and faster motions track to 0.010 rad instead of 0.003. What it
buys: the physics runs 2× faster per simulated second, and 20 iterations instead of 50 make a
standing robot's step 1.8× cheaper at no loss in these tests (10 iterations let a standing
robot tip over). The tasks that start lying set their own floor friction, 10, at which nothing
slides, and crawl-4dof its own step, 1.25 ms (``Task.floor_friction``, ``Task.physics_dt``;
sim.humanoid.tasks says why). Bullet's
sequential-impulse solver at 50 iterations lets the robot sag and fall (it agrees only below
≈ 0.5 ms). Self-collision stays on for every pair of links that are not parent and child
(SPEC §3): switching it off entirely changed the step's cost by less than the run-to-run
noise (±10 %), so there was nothing to gain from a pair list.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import pybullet as p

from sim import c_output_silenced
from sim.humanoid import model
from sim.humanoid.control import Servos, ServoConfig

GRAVITY = 9.81
SOLVERS = {"dantzig": p.CONSTRAINT_SOLVER_LCP_DANTZIG, "si": p.CONSTRAINT_SOLVER_LCP_SI}
_LINK_INDEX = {"torso": -1, **{j.child: j.index for j in model.JOINTS}}  # URDF joint order = J0..J16
# A link this far above the floor cannot touch it: the torso's height less the link's reach, with a
# margin for Bullet's contact margin (contacts are reported a little before they close)
_CLEAR_HEIGHT = {_LINK_INDEX[name]: reach + 0.005 for name, reach in model.REACH_FROM_TORSO.items()}


@dataclass(frozen=True)
class PhysicsConfig:
    dt: float = 0.005  # s; the 5 ms control period must be a whole number of steps
    solver: str = "dantzig"  # exact LCP solves (SPEC §3.1 C); "si": Bullet's sequential impulse
    solver_iterations: int = 20  # see the module doc: 50 costs a standing robot 1.8x the time, no more accuracy
    floor_friction: float = 2.0
    fixed_base: bool = False  # hang the torso 0.5 m above the floor (control tests)

    def __post_init__(self) -> None:
        if not self.dt > 0:
            raise ValueError(f"dt: must be > 0 s, got {self.dt}")
        if self.solver not in SOLVERS:
            raise ValueError(f"solver: {self.solver!r}; choose one of {', '.join(SOLVERS)}")


def link_index(name: str) -> int:
    """PyBullet's link index of a link of the model (the torso is the base, −1)."""
    return _LINK_INDEX[name]


class HumanoidWorld:
    """``visual=False`` loads the robot without visual shapes (nothing to render, a faster
    rebuild); the physics is the same either way."""

    def __init__(self, physics: PhysicsConfig = PhysicsConfig(), servo: ServoConfig = ServoConfig(), *,
                 visual: bool = True) -> None:
        self.physics, self.servo_config = physics, servo
        self._urdf = str(model.urdf_path(visual))
        self._joints = list(range(model.N_JOINTS))
        self.client = p.connect(p.DIRECT)
        self.body = self.floor = -1
        self.servos: Servos | None = None
        self.q = self.v = self.tau = np.zeros(model.N_JOINTS)
        self.physics_seconds = 0.0
        self._base: tuple[tuple, tuple, tuple, tuple] = ((0.0,) * 3, (0.0, 0.0, 0.0, 1.0), (0.0,) * 3, (0.0,) * 3)

    def reset(self, pose: model.Pose) -> None:
        c, cfg = self.client, self.physics
        p.resetSimulation(physicsClientId=c)
        p.setGravity(0, 0, -GRAVITY, physicsClientId=c)
        p.setPhysicsEngineParameter(fixedTimeStep=cfg.dt, numSolverIterations=cfg.solver_iterations, numSubSteps=0,
                                    deterministicOverlappingPairs=1, physicsClientId=c)
        with c_output_silenced(1):  # Bullet prints two lines whenever the solver type is set
            p.setPhysicsEngineParameter(constraintSolverType=SOLVERS[cfg.solver], physicsClientId=c)
        self.floor = p.createMultiBody(0, p.createCollisionShape(p.GEOM_PLANE, physicsClientId=c), physicsClientId=c)
        p.changeDynamics(self.floor, -1, lateralFriction=cfg.floor_friction, restitution=0.0, physicsClientId=c)
        flags = (p.URDF_USE_INERTIA_FROM_FILE | p.URDF_USE_SELF_COLLISION
                 | p.URDF_USE_SELF_COLLISION_EXCLUDE_PARENT)
        w, x, y, z = pose.quat_wxyz
        base = (0.0, 0.0, 0.5) if cfg.fixed_base else pose.base
        self.body = p.loadURDF(self._urdf, base, (x, y, z, w), flags=flags, useFixedBase=cfg.fixed_base,
                               physicsClientId=c)
        for link in _LINK_INDEX.values():
            p.changeDynamics(self.body, link, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0,
                             lateralFriction=1.0, restitution=0.0, physicsClientId=c)
        for j, q in zip(self._joints, pose.joints):
            p.resetJointState(self.body, j, q, 0.0, physicsClientId=c)
        if not cfg.fixed_base:
            lowest = min(p.getAABB(self.body, link, physicsClientId=c)[0][2] for link in _LINK_INDEX.values())
            if lowest < 0:
                p.resetBasePositionAndOrientation(self.body, (base[0], base[1], base[2] - lowest), (x, y, z, w),
                                                  physicsClientId=c)
        self.servos = Servos(self.servo_config, c, self.body, self._joints, cfg.dt)
        self._refresh()
        self.tau = np.zeros(model.N_JOINTS)

    def _refresh(self) -> None:
        """Read the state after a physics step: joints in one batched call, the base in two, once
        per step for everyone who asks."""
        c = self.client
        q, v, _, tau = zip(*p.getJointStates(self.body, self._joints, physicsClientId=c))
        self.q, self.v = np.array(q), np.array(v)
        self.tau = self.servos.applied(np.array(tau))
        pos, orn = p.getBasePositionAndOrientation(self.body, physicsClientId=c)
        lin, ang = p.getBaseVelocity(self.body, physicsClientId=c)
        self._base = (pos, orn, lin, ang)

    def step(self, q_target: np.ndarray) -> None:
        """One physics step with the servos driving the joints towards ``q_target`` (17 angles);
        ``physics_seconds`` adds up the wall time of the physics step alone (``sim bench``)."""
        self.servos.command(q_target, self.q, self.v, self.tau)
        start = time.perf_counter()
        p.stepSimulation(physicsClientId=self.client)
        self.physics_seconds += time.perf_counter() - start
        self._refresh()

    def base(self) -> tuple[tuple, tuple, tuple, tuple]:
        """Torso position, quaternion (x, y, z, w; PyBullet's order), velocity and ω (world frame),
        as read after the last step or reset."""
        return self._base

    def touching(self, links: list[int]) -> list[float]:
        """1.0 for each link in contact with the floor (a contact point at distance ≤ 0), else 0.0.
        One query per link: a robot lying on the floor has many contacts, and only these count;
        none for a link whose whole shape is above the floor (the torso and the head, by their
        reach from the torso's centre), which is what an upright robot's steps are."""
        c, body, floor = self.client, self.body, self.floor
        height = self._base[0][2]
        return [0.0 if height > _CLEAR_HEIGHT.get(link, math.inf) else
                float(any(pt[8] <= 0.0 for pt in p.getContactPoints(body, floor, linkIndexA=link, physicsClientId=c)))
                for link in links]

    def close(self) -> None:
        if self.client >= 0:
            try:
                p.disconnect(physicsClientId=self.client)
            except p.error:
                pass
            self.client = -1

    def __enter__(self) -> "HumanoidWorld":
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
