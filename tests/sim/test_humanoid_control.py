"""The servo scheme (sim.humanoid.control): the PD law of eq. 20 as the implicit velocity-motor
scheme at the default 5 ms step, against the plain explicit PD at 5 µs.

Stated tolerance: joint angles within 0.005 rad of the 5 µs explicit-PD reference over a
0.235 s motion of every DoF in the air (measured: 0.0037 rad at 5 ms, 0.0033 rad at 2.5 ms;
over 0.5 s of faster sinusoids on all 17 joints 0.010 rad at 5 ms and 0.0028 rad at 2.5 ms).
"""
from __future__ import annotations

import numpy as np
import pytest

from onboard.bftrans import BFTransMotion
from sim.conditions import CONTROL_PERIOD
from sim.humanoid import model
from sim.humanoid.control import ServoConfig
from sim.humanoid.env import HumanoidEnv
from sim.humanoid.world import PhysicsConfig

TRACKING_TOLERANCE = 0.005  # rad
MOTION = ((0.1, (1.2, 0.5, 0.6, -1.0, 0.5)), (0.075, (-0.4, -0.3, -0.5, -0.2, -0.6)), (0.1, (0.8, 0.0, 0.2, -0.6, 0.3)))


class Recorded:
    """A motion that logs the 17 joint angles at the start of every control period."""

    def __init__(self, motion, env: HumanoidEnv, log: list) -> None:
        self.motion, self.env, self.log = motion, env, log
        self.n_periods = motion.n_periods

    def target(self, period: int, x: np.ndarray) -> np.ndarray:
        self.log.append(self.env.world.q.copy())
        return self.motion.target(period, x)


def run_in_air(dt: float, servo: ServoConfig) -> tuple[np.ndarray, np.ndarray]:
    """The MOTION's BFTrans actions on the 5-DoF robot hanging in the air; joint angles and targets."""
    log, targets = [], []
    with HumanoidEnv("5dof-grid", "crawl", physics=PhysicsConfig(dt=dt, fixed_base=True), servo=servo) as env:
        x = env.reset()
        for g, q_trg in MOTION:
            motion = BFTransMotion(g, x[5:10], np.array(q_trg), np.inf, 1.0, CONTROL_PERIOD)
            targets += [env.dof.joints(motion.target(k, x)) for k in range(motion.n_periods)]
            _, x, _, _ = env.run(Recorded(motion, env, log))
    return np.array(log), np.array(targets)


def test_implicit_scheme_tracks_the_explicit_pd_reference():
    q, targets = run_in_air(PhysicsConfig().dt, ServoConfig())
    q_ref, _ = run_in_air(5e-6, ServoConfig(scheme="explicit"))
    assert q.shape == q_ref.shape and len(q) > 40
    assert np.ptp(q_ref, axis=0).max() > 0.25  # the joints move ...
    assert np.abs(q_ref - np.roll(targets, 1, axis=0))[1:].max() > 0.5  # ... and PD lags well behind the targets
    assert np.abs(q - q_ref).max() < TRACKING_TOLERANCE


def test_holding_under_load_has_the_pd_compliance():
    """At rest τ = Kp(q_D − q): the implicit scheme yields like a PD servo (a position servo would not)."""
    pose = model.POSES["standing"]
    arms_forward = list(pose.joints)
    arms_forward[1] = arms_forward[4] = np.pi / 2  # gravity pulls each arm down with ≈ 0.075 Nm
    with HumanoidEnv("5dof-grid", "crawl", physics=PhysicsConfig(fixed_base=True)) as env:
        env.reset(model.Pose(pose.base, pose.quat_wxyz, tuple(arms_forward)))
        target = np.array(arms_forward)
        for _ in range(800):  # 2 s, many filter time constants
            env.world.step(target)
        tau, q = env.world.tau, env.world.q
        kp = ServoConfig().kp
        assert abs(tau[1]) > 0.05
        assert np.allclose(tau[[1, 4]], kp * (target - q)[[1, 4]], atol=2e-3)
        assert np.abs(env.world.v).max() < 1e-3


def test_torques_stay_within_the_limit():
    limit = model.TORQUE_LIMIT
    with HumanoidEnv("5dof-grid", "crawl") as env:
        x = env.reset()
        peak = 0.0
        for q_trg in ((3.0, 1.5, 1.5, -2.4, 3.0), (-1.5, -1.5, -1.5, 0.1, -3.0)):
            motion = BFTransMotion(0.075, x[5:10], np.array(q_trg), np.inf, 1.0, CONTROL_PERIOD)
            for k in range(motion.n_periods):
                for _ in range(env.substeps):
                    env.world.step(np.clip(env.dof.joints(motion.target(k, x)), -3.0, 3.0))
                    peak = max(peak, np.abs(env.world.tau).max())
    assert limit - 1e-3 < peak <= limit + 1e-9  # saturated, never beyond


def test_servo_config_is_checked():
    with pytest.raises(ValueError, match="scheme"):
        ServoConfig(scheme="pd")
    with pytest.raises(ValueError, match="kd"):
        ServoConfig(kd=0.0)
