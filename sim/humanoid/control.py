"""Joint servos: the PD law of eq. 20, u = Kp(q_D − q) − Kd·q̇ clipped at ±1.029 Nm, in PyBullet.

Applied explicitly (a joint torque computed from the last step's state) the law is unstable
for links this light unless dt ≲ 10 µs (the head's yaw inertia is 9e-6 kg m²; SPEC §3.1). The
default scheme, ``implicit`` (SPEC §3.1 option C), hands the PD law to the constraint solver
instead: each joint gets a velocity motor, capped at the torque limit, whose target is the
velocity at which the PD law yields the torque the joint is carrying,

    v* = (Kp(q_D − q) − τ̂)/Kd,    τ̂ ← τ̂ + (dt/T_τ)(τ − τ̂),

with τ the torque the motor applied in the last step and τ̂ its low-pass (time constant
T_τ). When τ̂ = τ the solver's torque satisfies τ = Kp(q_D − q) − Kd·q̇' with the new
velocity q̇': PD with an implicit damping term, which is stable at any step. The filter keeps
the torque feedback loop stable when a joint moves the whole body (loop gain ≈ I/(T_τ·Kd));
a time constant, not a per-step factor, makes the scheme the same at every physics step.

``explicit`` applies the law as a torque (TORQUE_CONTROL): the paper's plain PD, used as the
reference of the accuracy test at a few µs per step.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet as p

from sim.humanoid.model import TORQUE_LIMIT

SCHEMES = ("implicit", "explicit")


@dataclass(frozen=True)
class ServoConfig:
    """The paper's gains (Sect. 7.1.4; SkyAI uses Kp 2.5, Kd 0.08): stable under ``implicit``."""

    scheme: str = "implicit"
    kp: float = 5.0  # Nm/rad
    kd: float = 1.6  # Nm s/rad
    torque_limit: float = TORQUE_LIMIT
    torque_filter_time: float = 0.04  # s, T_τ (SPEC §3.1's β ≈ 0.1 per 1/240 s step)

    def __post_init__(self) -> None:
        if self.scheme not in SCHEMES:
            raise ValueError(f"scheme: {self.scheme!r}; choose one of {', '.join(SCHEMES)}")
        for name in ("kp", "kd", "torque_limit", "torque_filter_time"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)}")


class Servos:
    """The servos of ``joints`` of one body. Each physics step: :meth:`command` with the state
    read after the last step, ``stepSimulation``, then :meth:`applied` on the torques read."""

    def __init__(self, config: ServoConfig, client: int, body: int, joints: list[int], dt: float) -> None:
        self.config = config
        self._client, self._body, self._joints = client, body, joints
        n = len(joints)
        self._forces = [config.torque_limit] * n
        self._beta = min(1.0, dt / config.torque_filter_time)
        self._tau_hat = np.zeros(n)
        self._u = np.zeros(n)
        self._target = np.zeros(n)
        self._explicit = config.scheme == "explicit"
        # torque control needs the default velocity motors off; the implicit scheme replaces them each step
        p.setJointMotorControlArray(body, joints, p.VELOCITY_CONTROL, targetVelocities=[0.0] * n, forces=[0.0] * n,
                                    physicsClientId=client)

    def command(self, q_target: np.ndarray, q: np.ndarray, v: np.ndarray, tau: np.ndarray) -> None:
        """Set the motors for the next step; ``tau`` is what :meth:`applied` gave for the last one."""
        cfg = self.config
        if self._explicit:
            np.clip(cfg.kp * (q_target - q) - cfg.kd * v, -cfg.torque_limit, cfg.torque_limit, out=self._u)
            p.setJointMotorControlArray(self._body, self._joints, p.TORQUE_CONTROL, forces=self._u.tolist(),
                                        physicsClientId=self._client)
            return
        tau_hat, target = self._tau_hat, self._target
        np.subtract(tau, tau_hat, out=target)  # the same operations as τ̂ += β(τ − τ̂), v* = (Kp(q_D − q) − τ̂)/Kd,
        target *= self._beta  # in buffers: this runs every physics step
        tau_hat += target
        np.subtract(q_target, q, out=target)
        target *= cfg.kp
        target -= tau_hat
        target /= cfg.kd
        p.setJointMotorControlArray(self._body, self._joints, p.VELOCITY_CONTROL, targetVelocities=target.tolist(),
                                    forces=self._forces, physicsClientId=self._client)

    def applied(self, tau_read: np.ndarray) -> np.ndarray:
        """The joint torques of the last step (PyBullet reports none under torque control)."""
        return self._u.copy() if self._explicit else tau_read
