"""Peng's Q(λ) with replacing traces (SPEC §2.4), checked by hand on tiny problems.

The problem used throughout: a 1-D state, two NGnet units at q = 0 and q = 1 (the grid
rule gives σ = 0.375), and the Grid3 action space on that joint (3 actions). Every
expected number is computed here from the paper's formulas, independently of the library:

    φ(x) = softmax(−½((x − μ_k)/σ)²)              (equal σ: the normalisers cancel)
    δ'_n = R_n + γV' − Q(x_n, a_n),   δ_n = R_n + γV' − max_a Q(x_n, a)
    θ ← θ + αδ_n z + αδ'_n g_n,   z ← min(γλ(z + g_n), 1)

with both Q values of x_n those computed when a_n was chosen (before any later update).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from onboard.actions import ActionConfig, build_action_space
from onboard.agent import Agent, AgentConfig
from onboard.bfset import grid_bfset
from onboard.qlambda import FastCore, QLambdaConfig, QLambdaConfigError
from onboard.reference import ReferenceCore

CORES = {"fast": FastCore, "reference": ReferenceCore}
SIGMA = 0.375  # auto grid std for 2 units over [0, 1]
CENTERS = np.array([0.0, 1.0])
TOL = 1e-12


def phi(x: float) -> np.ndarray:
    logits = -0.5 * ((x - CENTERS) / SIGMA) ** 2
    e = np.exp(logits - logits.max())
    return e / e.sum()


def tiny_bfset():
    return grid_bfset([0.0], [1.0], [2], state_indices=(0,), names=("q",), state_dim=1)


def tiny_actions(method: str = "grid3", control_period: float = 0.1) -> ActionConfig:
    return ActionConfig(method=method, q_indices=(0,), control_period=control_period)


def exact_qconfig(**overrides) -> QLambdaConfig:
    return QLambdaConfig(**{"trace_cutoff": 0.0, **overrides})


def make_core(backend: str, qconfig: QLambdaConfig | None = None, method: str = "grid3"):
    bfset = tiny_bfset()
    space = build_action_space(tiny_actions(method), bfset)
    return CORES[backend](bfset, space, qconfig or exact_qconfig(), 0.0)


def make_agent(backend: str, qconfig: QLambdaConfig, control_period: float = 0.1, seed: int = 0) -> Agent:
    config = AgentConfig(actions=tiny_actions(control_period=control_period), qlambda=qconfig, state_dim=1,
                         state_names=("q",), feature_threshold=0.0, seed=seed, backend=backend)
    return Agent(config, tiny_bfset())


def boltzmann_by_hand(values: np.ndarray, tau: float, u: float) -> int:
    p = np.exp((values - values.max()) / tau)
    cdf = np.cumsum(p)
    return int(np.flatnonzero(cdf > u * cdf[-1])[0])


THETA0 = np.array([[0.5, 0.1, 0.2], [0.4, -0.3, 0.3]])


def test_hand_problem_features_match_the_library():
    core = make_core("fast")
    for x in (0.0, 0.3, 0.6, 1.7):
        core.observe(np.array([x]))
        idx, val = core.features()
        dense = np.zeros(2)
        dense[idx] = val
        np.testing.assert_allclose(dense, phi(x), rtol=0, atol=1e-15)


# ----------------------------------------------------------------------- one update by hand

@pytest.mark.parametrize("backend", sorted(CORES))
def test_first_update_from_zero_theta_is_alpha_R_phi_in_the_taken_column(backend):
    gamma, lam, alpha, R = 0.9, 0.9, 0.3, 0.7
    core = make_core(backend, exact_qconfig(gamma=gamma, lam=lam))
    x0, x1 = 0.3, 0.6
    core.clear()
    core.observe(np.array([x0]))
    a0 = core.choose(0.0, 0.5)  # all Q = 0: tie among 3, u = 0.5 picks the middle one
    assert a0 == 1
    core.advance()
    core.observe(np.array([x1]))
    core.choose(0.0, 0.1)
    core.learn(R, gamma, alpha, bootstrap=True)
    core.advance()
    expected = np.zeros((2, 3))
    expected[:, a0] = alpha * R * phi(x0)  # δ' = R + γ·0 − 0, trace was 0
    np.testing.assert_allclose(core.theta, expected, rtol=0, atol=TOL)
    trace = np.zeros((2, 3))
    trace[:, a0] = np.minimum(gamma * lam * phi(x0), 1.0)
    np.testing.assert_allclose(core.dense_trace(), trace, rtol=0, atol=TOL)


@pytest.mark.parametrize("backend", sorted(CORES))
def test_two_updates_by_hand(backend):
    """Start from a non-zero θ so that V', max Q and Q(x, a) all matter; the second action
    is exploratory, so δ ≠ δ' in the second update."""
    gamma, lam, alpha, tau = 0.9, 0.9, 0.3, 0.5
    R0, R1 = 0.7, -0.2
    x0, x1, x2 = 0.3, 0.6, 0.45
    u0, u1, u2 = 0.2, 0.999, 0.4
    core = make_core(backend, exact_qconfig(gamma=gamma, lam=lam))
    core.theta[...] = THETA0

    # decision 0 at x0
    core.clear()
    core.observe(np.array([x0]))
    a0 = core.choose(tau, u0)
    Q0 = phi(x0) @ THETA0
    assert a0 == boltzmann_by_hand(Q0, tau, u0)
    core.advance()

    # decision 1 at x1 (exploratory), then the update for action 0
    core.observe(np.array([x1]))
    a1 = core.choose(tau, u1)
    Q1 = phi(x1) @ THETA0  # chosen with the current (not yet updated) θ
    assert a1 == boltzmann_by_hand(Q1, tau, u1)
    assert a1 != int(np.argmax(Q1)), "the scenario needs a non-greedy second action"
    core.learn(R0, gamma, alpha, bootstrap=True)
    core.advance()
    d0_taken = R0 + gamma * Q1.max() - Q0[a0]
    g0 = np.zeros((2, 3))
    g0[:, a0] = phi(x0)
    theta1 = THETA0 + alpha * d0_taken * g0  # z = 0 at the episode start
    z1 = np.minimum(gamma * lam * g0, 1.0)
    np.testing.assert_allclose(core.theta, theta1, rtol=0, atol=TOL)
    np.testing.assert_allclose(core.dense_trace(), z1, rtol=0, atol=TOL)

    # decision 2 at x2, then the update for action 1
    core.observe(np.array([x2]))
    a2 = core.choose(tau, u2)
    Q2 = phi(x2) @ theta1
    assert a2 == boltzmann_by_hand(Q2, tau, u2)
    core.learn(R1, gamma, alpha, bootstrap=True)
    d1_max = R1 + gamma * Q2.max() - Q1.max()
    d1_taken = R1 + gamma * Q2.max() - Q1[a1]
    assert abs(d1_max - d1_taken) > 0.1
    g1 = np.zeros((2, 3))
    g1[:, a1] = phi(x1)
    theta2 = theta1 + alpha * d1_max * z1 + alpha * d1_taken * g1
    z2 = np.minimum(gamma * lam * (z1 + g1), 1.0)
    np.testing.assert_allclose(core.theta, theta2, rtol=0, atol=TOL)
    np.testing.assert_allclose(core.dense_trace(), z2, rtol=0, atol=TOL)


@pytest.mark.parametrize("backend", sorted(CORES))
def test_agent_step_applies_the_same_update(backend):
    """The agent drives the core as observe → choose → learn → advance with α(N_eps)."""
    q = exact_qconfig(tau0=0.0, alpha0=0.25)
    agent = make_agent(backend, q)
    agent.core.theta[...] = THETA0
    x0, x1, R = 0.3, 0.6, 0.4
    d0 = agent.begin_episode([x0])
    Q0, Q1 = phi(x0) @ THETA0, phi(x1) @ THETA0
    assert d0.index == int(np.argmax(Q0))
    agent.step(R, [x1])
    expected = THETA0.copy()
    expected[:, d0.index] += 0.25 * (R + 0.9 * Q1.max() - Q0[d0.index]) * phi(x0)
    np.testing.assert_allclose(agent.core.theta, expected, rtol=0, atol=TOL)


# ------------------------------------------------------------------------ replacing trace

@pytest.mark.parametrize("backend", sorted(CORES))
@pytest.mark.parametrize("gamma,lam", [(0.9, 0.9), (1.0, 1.0), (0.95, 0.5)])
def test_replacing_trace_is_capped_at_one(backend, gamma, lam):
    core = make_core(backend, exact_qconfig(gamma=gamma, lam=lam))
    theta = np.zeros((2, 3))
    theta[:, 1] = 1.0  # action 1 is the strict greedy choice, and positive R keep it so
    core.theta[...] = theta
    x0 = 0.2
    g = np.zeros((2, 3))
    g[:, 1] = phi(x0)
    core.clear()
    core.observe(np.array([x0]))
    assert core.choose(0.0, 0.5) == 1
    core.advance()
    z_hand = np.zeros((2, 3))
    for _ in range(12):
        before = core.dense_trace()
        core.observe(np.array([x0]))
        assert core.choose(0.0, 0.5) == 1
        core.learn(1.0, gamma, 0.1, bootstrap=True)
        core.advance()
        after = core.dense_trace()
        z_hand = np.minimum(gamma * lam * (z_hand + g), 1.0)
        np.testing.assert_allclose(after, np.minimum(gamma * lam * (before + g), 1.0), rtol=0, atol=TOL)
        np.testing.assert_allclose(after, z_hand, rtol=0, atol=TOL)
        assert after.max() <= 1.0
    # the cap binds for the strong unit (φ_0(0.2) ≈ 0.89) whenever its fixed point exceeds 1
    fixed_point = gamma * lam * phi(x0)[0] / (1 - gamma * lam) if gamma * lam < 1 else math.inf
    assert (after[0, 1] == 1.0) == (fixed_point > 1.0)
    assert not after[:, [0, 2]].any()  # untaken columns never get a trace


# ------------------------------------------------------------------------ Peng, not Watkins

@pytest.mark.parametrize("backend", sorted(CORES))
def test_traces_are_not_cut_after_an_exploratory_action(backend):
    gamma, lam, alpha, tau = 0.9, 0.9, 0.3, 1.0
    core = make_core(backend, exact_qconfig(gamma=gamma, lam=lam))
    core.theta[...] = THETA0
    x0, x1, x2 = 0.3, 0.6, 0.5
    core.clear()
    core.observe(np.array([x0]))
    a0 = core.choose(0.0, 0.5)  # greedy
    assert a0 == int(np.argmax(phi(x0) @ THETA0)) == 0
    core.advance()
    core.observe(np.array([x1]))
    a1 = core.choose(tau, 0.9999)  # exploratory
    assert a1 != int(np.argmax(phi(x1) @ THETA0)) and a1 != a0
    core.learn(-0.1, gamma, alpha, bootstrap=True)
    core.advance()
    # Watkins's Q(λ) would zero the trace here because a1 is not greedy.
    np.testing.assert_allclose(core.dense_trace()[:, a0], gamma * lam * phi(x0), rtol=0, atol=TOL)
    theta_before = core.theta.copy()
    core.observe(np.array([x2]))
    a2 = core.choose(0.0, 0.5)
    q1 = phi(x1) @ THETA0
    v2 = (phi(x2) @ theta_before).max()
    core.learn(0.3, gamma, alpha, bootstrap=True)
    core.advance()
    trace = core.dense_trace()
    # whatever a2 is, the update just made was for (x1, a1), a1 ≠ a0: column a0 only decays
    np.testing.assert_allclose(trace[:, a0], (gamma * lam) ** 2 * phi(x0), rtol=0, atol=TOL)
    assert (trace[:, a0] > 0).all()
    # ... and θ of the earlier action a0 is still updated through it: αδ·z with δ = R + γV' − max Q(x1)
    delta = 0.3 + gamma * v2 - q1.max()
    np.testing.assert_allclose(core.theta[:, a0] - theta_before[:, a0], alpha * delta * gamma * lam * phi(x0),
                               rtol=0, atol=TOL)


# ------------------------------------------------------------------------ schedules

@pytest.mark.parametrize("episode", [0, 1, 10, 100, 500, 895, 896, 1000, 5000])
def test_schedules(episode):
    for preset, tau0 in ((QLambdaConfig.humanoid(), 5.0), (QLambdaConfig.bioloid(), 0.1)):
        alpha = min(0.3, max(0.05, 0.3 * math.exp(-0.002 * episode)))
        assert preset.alpha(episode) == pytest.approx(alpha, rel=1e-14)
        assert preset.tau(episode) == pytest.approx(tau0 * math.exp(-0.004 * episode), rel=1e-14)


def test_alpha_floor_and_ceiling():
    q = QLambdaConfig.humanoid()
    assert q.alpha(0) == 0.3
    assert q.alpha(10_000) == 0.05  # clipped at α_min
    assert q.alpha(500) == pytest.approx(0.3 / math.e, rel=1e-14)
    q2 = QLambdaConfig(alpha0=0.2, alpha_min=0.5)  # α_min above α0: α0 wins (clip(·, α_min, α0))
    assert q2.alpha(0) == 0.2 and q2.alpha(1000) == 0.2


def test_presets():
    h, b = QLambdaConfig.humanoid(), QLambdaConfig.bioloid()
    assert (h.gamma, h.lam, h.alpha0, h.alpha_decay, h.alpha_min, h.tau0, h.tau_decay) == (
        0.9, 0.9, 0.3, 0.002, 0.05, 5.0, 0.004)
    assert b.tau0 == 0.1
    assert dataclasses.replace(b, tau0=5.0) == h
    assert QLambdaConfig.bioloid(tau_decay=0.01).tau0 == 0.1
    assert QLambdaConfig.humanoid(tau0=1.0).tau0 == 1.0  # turning task, per SkyAI
    assert h.discount == "per-action" and h.episode_end in ("terminal", "bootstrap")


def test_agent_schedules_follow_the_episode_counter():
    q = exact_qconfig(alpha_decay=0.1, tau_decay=0.2, tau0=2.0)
    agent = make_agent("fast", q)
    for n in range(4):
        assert agent.alpha == q.alpha(n) and agent.tau == q.tau(n)
        agent.begin_episode([0.1])
        agent.step(0.0, [0.2])
        assert agent.alpha == q.alpha(n)  # per episode, not per action
        agent.end_episode(0.0, [0.3], terminal=False)
    assert agent.episode == 4


# ------------------------------------------------------------------------ episode end

@pytest.mark.parametrize("backend", sorted(CORES))
@pytest.mark.parametrize("mode", ["terminal", "bootstrap"])
@pytest.mark.parametrize("terminal", [True, False])
def test_episode_end(backend, mode, terminal):
    gamma, alpha, R = 0.9, 0.3, -0.4
    agent = make_agent(backend, exact_qconfig(tau0=0.0, episode_end=mode, gamma=gamma, alpha0=alpha))
    agent.core.theta[...] = THETA0
    x0, x1 = 0.3, 0.8
    d = agent.begin_episode([x0])
    Q0 = phi(x0) @ THETA0
    assert d.index == int(np.argmax(Q0))
    agent.end_episode(R, [x1], terminal=terminal)
    v_next = 0.0 if (terminal and mode == "terminal") else (phi(x1) @ THETA0).max()
    assert v_next != 0.0 or (terminal and mode == "terminal")
    expected = THETA0.copy()
    expected[:, d.index] += alpha * (R + gamma * v_next - Q0[d.index]) * phi(x0)
    np.testing.assert_allclose(agent.core.theta, expected, rtol=0, atol=TOL)
    assert not agent.in_episode and agent.episode == 1
    assert not agent.core.dense_trace().any()  # traces zeroed for the next episode


# ------------------------------------------------------------------------ semi-MDP discount

def test_discount_for():
    q = QLambdaConfig(discount="semi-mdp", smdp_time_unit=0.1, gamma=0.9)
    for seconds in (0.05, 0.1, 0.3, 1.25):
        assert q.discount_for(seconds) == pytest.approx(0.9 ** (seconds / 0.1), rel=1e-14)
    assert q.discount_for(0.0) == 1.0
    per_action = QLambdaConfig(gamma=0.9)
    assert per_action.discount_for(0.3) == 0.9 and per_action.discount_for(5.0) == 0.9


@pytest.mark.parametrize("backend", sorted(CORES))
@pytest.mark.parametrize("seconds", [None, 0.25])
def test_semi_mdp_discount_in_the_update(backend, seconds):
    gamma, lam, alpha, unit, dt = 0.9, 0.8, 0.3, 0.05, 0.1
    q = exact_qconfig(tau0=0.0, gamma=gamma, lam=lam, alpha0=alpha, discount="semi-mdp", smdp_time_unit=unit)
    agent = make_agent(backend, q, control_period=dt)
    agent.core.theta[...] = THETA0
    x0, x1, R = 0.3, 0.6, 0.2
    d = agent.begin_episode([x0])
    assert d.motion.n_periods == 1  # T_G = 0.1 s at δt = 0.1 s: the planned duration is 0.1 s
    agent.step(R, [x1], seconds=seconds)
    T = 0.1 if seconds is None else seconds
    g_eff = gamma ** (T / unit)
    Q0, Q1 = phi(x0) @ THETA0, phi(x1) @ THETA0
    expected = THETA0.copy()
    expected[:, d.index] += alpha * (R + g_eff * Q1.max() - Q0[d.index]) * phi(x0)
    np.testing.assert_allclose(agent.core.theta, expected, rtol=0, atol=TOL)
    trace = np.zeros((2, 3))
    trace[:, d.index] = g_eff * lam * phi(x0)  # the trace decays with the same γ
    np.testing.assert_allclose(agent.core.dense_trace(), trace, rtol=0, atol=TOL)


@pytest.mark.parametrize("backend", sorted(CORES))
def test_per_action_discount_ignores_the_duration(backend):
    q = exact_qconfig(tau0=0.0, gamma=0.9, alpha0=0.3)
    agent = make_agent(backend, q)
    agent.core.theta[...] = THETA0
    d = agent.begin_episode([0.3])
    agent.step(0.2, [0.6], seconds=3.0)
    expected = THETA0.copy()
    Q0, Q1 = phi(0.3) @ THETA0, phi(0.6) @ THETA0
    expected[:, d.index] += 0.3 * (0.2 + 0.9 * Q1.max() - Q0[d.index]) * phi(0.3)
    np.testing.assert_allclose(agent.core.theta, expected, rtol=0, atol=TOL)


# ------------------------------------------------------------------------ greedy choice

@pytest.mark.parametrize("backend", sorted(CORES))
def test_tau_zero_is_greedy_with_distinct_values(backend):
    core = make_core(backend)
    core.theta[...] = THETA0
    for x in (0.0, 0.3, 0.6, 1.0):
        core.observe(np.array([x]))
        best = int(np.argmax(phi(x) @ THETA0))
        for u in np.linspace(0.0, 0.999999, 17):
            assert core.choose(0.0, float(u)) == best


@pytest.mark.parametrize("backend", sorted(CORES))
def test_tau_zero_breaks_ties_at_random_among_the_maxima(backend):
    core = make_core(backend)
    theta = np.zeros((2, 3))
    theta[:, 0] = theta[:, 2] = 0.5  # actions 0 and 2 tie for the maximum, 1 is worse
    core.theta[...] = theta
    core.observe(np.array([0.4]))
    picks = {core.choose(0.0, float(u)) for u in np.linspace(0.0, 0.999999, 25)}
    assert picks == {0, 2}
    core.theta[...] = 0.0  # a three-way tie
    core.observe(np.array([0.4]))
    assert [core.choose(0.0, u) for u in (0.1, 0.5, 0.9)] == [0, 1, 2]


def test_tau_zero_tie_breaking_depends_on_the_seed():
    q = exact_qconfig(tau0=0.0)
    firsts = set()
    for seed in range(16):
        agent = make_agent("fast", q, seed=seed)
        agent.core.theta[:, 0] = agent.core.theta[:, 2] = 0.5
        firsts.add(agent.begin_episode([0.4]).index)
    assert firsts == {0, 2}


def test_small_tau_concentrates_on_the_best_action():
    core = make_core("fast")
    core.theta[...] = THETA0
    core.observe(np.array([0.3]))
    best = int(np.argmax(phi(0.3) @ THETA0))
    assert all(core.choose(1e-3, float(u)) == best for u in np.linspace(0, 0.999999, 50))
    picks = {core.choose(1e6, float(u)) for u in np.linspace(0, 0.999999, 50)}  # huge τ: uniform
    assert picks == {0, 1, 2}


# ------------------------------------------------------------------------ wire-fitting update

def wf_value(q, wires, u, C=1e-3, eps=1e-4):
    d = np.sum((u - wires) ** 2, axis=1) + C * (q.max() - q) + eps
    w = 1.0 / d
    return float(w @ q / w.sum())


@pytest.mark.parametrize("backend", sorted(CORES))
def test_wire_fitting_update_uses_the_exact_gradient(backend):
    """WF3 on the tiny problem: θ ← θ + αδ'·φ(x0)⊗dQ/dq with dQ/dq from finite differences
    of eq. 35–36 (including the path through max_j q_j)."""
    gamma, alpha = 0.9, 0.3
    core = make_core(backend, exact_qconfig(), method="wf3")
    theta = np.array([[0.2, 0.1, 0.25], [0.05, 0.3, -0.1]])
    core.theta[...] = theta
    wires0 = core.wires.copy()
    x0, x1, R = 0.3, 0.7, 0.5
    core.clear()
    core.observe(np.array([x0]))
    a0 = core.choose(0.5, 0.5)
    q0 = phi(x0) @ theta
    u = wires0[a0]
    grad = np.empty(3)
    for i in range(3):
        h = np.zeros(3)
        h[i] = 1e-6
        grad[i] = (wf_value(q0 + h, wires0, u) - wf_value(q0 - h, wires0, u)) / 2e-6
    core.advance()
    core.observe(np.array([x1]))
    core.choose(0.5, 0.5)
    core.learn(R, gamma, alpha, bootstrap=True)
    delta_taken = R + gamma * (phi(x1) @ theta).max() - wf_value(q0, wires0, u)
    expected = theta + alpha * delta_taken * np.outer(phi(x0), grad)
    np.testing.assert_allclose(core.theta, expected, rtol=0, atol=1e-8)
    assert np.abs(core.theta - theta).max() > 1e-3


# ------------------------------------------------------------------------ config validation

@pytest.mark.parametrize("field,value,message", [
    ("gamma", 1.5, "gamma"), ("gamma", -0.1, "gamma"), ("gamma", float("nan"), "gamma"),
    ("lam", 2.0, "lam"), ("lam", -1.0, "lam"),
    ("alpha0", 0.0, "alpha0"), ("alpha0", -0.3, "alpha0"), ("alpha_min", -0.1, "alpha_min"),
    ("alpha_decay", -1e-3, "alpha_decay"),
    ("tau0", -1.0, "tau0"), ("tau_decay", -0.004, "tau_decay"),
    ("trace_cutoff", -1e-6, "trace_cutoff"),
    ("episode_end", "goal", "episode_end"), ("episode_end", "Terminal", "episode_end"),
    ("discount", "smdp", "discount"), ("discount", "", "discount"),
    ("smdp_time_unit", 0.0, "smdp_time_unit"), ("smdp_time_unit", -0.1, "smdp_time_unit"),
])
def test_config_validation(field, value, message):
    with pytest.raises(QLambdaConfigError, match=message):
        QLambdaConfig(**{field: value})


def test_config_error_lists_the_choices():
    with pytest.raises(QLambdaConfigError, match="terminal, bootstrap"):
        QLambdaConfig(episode_end="never")
    with pytest.raises(QLambdaConfigError, match="per-action, semi-mdp"):
        QLambdaConfig(discount="gamma^t")
    assert issubclass(QLambdaConfigError, ValueError)


@pytest.mark.parametrize("field", ["gamma", "lam", "alpha0", "alpha_decay", "alpha_min", "tau0", "tau_decay",
                                   "trace_cutoff", "smdp_time_unit"])
def test_config_rejects_nan(field):
    """Regression: checks written as `x < 0` once let NaN through (False for NaN)."""
    with pytest.raises(QLambdaConfigError, match=field):
        QLambdaConfig(**{field: float("nan")})


def test_valid_edge_configs_are_accepted_and_behave_at_the_edge():
    low = QLambdaConfig(gamma=0.0, lam=0.0, tau0=0.0, tau_decay=0.0, alpha_decay=0.0, alpha_min=0.0,
                        trace_cutoff=0.0)
    assert [low.tau(n) for n in (0, 10, 10**6)] == [0.0, 0.0, 0.0]            # greedy from the start
    assert [low.alpha(n) for n in (0, 10, 10**6)] == [low.alpha0] * 3         # no decay: α0 throughout
    assert low.discount_for(0.7) == 0.0
    high = QLambdaConfig(gamma=1.0, lam=1.0, episode_end="bootstrap", discount="semi-mdp")
    assert high.discount_for(0.35) == 1.0 and high.episode_end == "bootstrap"
    semi = QLambdaConfig(gamma=0.9, discount="semi-mdp", smdp_time_unit=0.1)
    assert semi.discount_for(0.2) == pytest.approx(0.81, rel=1e-12)          # γ^(T/0.1)
    for just_outside in ({"gamma": 1.0 + 1e-12}, {"lam": -1e-12}, {"alpha0": 0.0}, {"tau0": -1e-12}):
        with pytest.raises(QLambdaConfigError, match=next(iter(just_outside))):
            QLambdaConfig(**just_outside)


# ------------------------------------------------------------------------ the agent's fused path

@pytest.mark.parametrize("backend", sorted(CORES))
def test_replacing_trace_through_the_agent(backend):
    """The same cap, driven by Agent.step (the fast core fuses decide + learn there)."""
    gamma, lam = 1.0, 1.0
    agent = make_agent(backend, exact_qconfig(tau0=0.0, gamma=gamma, lam=lam, alpha0=0.1))
    agent.core.theta[:, 1] = 1.0
    x0 = 0.2
    g = np.zeros((2, 3))
    g[:, 1] = phi(x0)
    z = np.zeros((2, 3))
    assert agent.begin_episode([x0]).index == 1
    for _ in range(12):
        assert agent.step(1.0, [x0]).index == 1
        z = np.minimum(gamma * lam * (z + g), 1.0)
        np.testing.assert_allclose(agent.core.dense_trace(), z, rtol=0, atol=TOL)
    assert agent.core.dense_trace().max() == 1.0


@pytest.mark.parametrize("method", ["dcob", "wf-dcob", "grid3", "wf3"])
def test_fast_and_reference_agents_agree_when_exact(method):
    """SPEC §2.4: with trace_cutoff 0 (and dense φ) the fast core equals the dense
    reference to 1e-9; same seed, same made-up inputs, so the same decisions too."""
    from onboard.toy import toy_agent_config, toy_bfset
    agents = []
    for backend in ("fast", "reference"):
        config = toy_agent_config(method, 4, backend)
        config = dataclasses.replace(config, feature_threshold=0.0,
                                     qlambda=dataclasses.replace(config.qlambda, trace_cutoff=0.0, tau0=0.5))
        agents.append(Agent(config, toy_bfset()))
    rng = np.random.default_rng(3)
    xs, rewards = rng.uniform(0, 1, (60, 2)), rng.normal(0, 0.5, 60)
    decisions, traces = [[], []], [None, None]
    for i, agent in enumerate(agents):
        n = 0
        for episode in range(3):
            decisions[i].append(agent.begin_episode(xs[n]).index)
            for _ in range(15):
                n += 1
                decisions[i].append(agent.step(rewards[n], xs[n]).index)
            traces[i] = agent.core.dense_trace()
            n += 1
            agent.end_episode(rewards[n], xs[n], terminal=episode == 0)
    fast, ref = agents
    assert decisions[0] == decisions[1]
    assert np.abs(ref.core.theta).max() > 0.05
    np.testing.assert_allclose(fast.core.theta, ref.core.theta, rtol=0, atol=1e-9)
    np.testing.assert_allclose(fast.core.wires, ref.core.wires, rtol=0, atol=1e-9)
    assert np.abs(traces[1]).max() > 0.1
    np.testing.assert_allclose(traces[0], traces[1], rtol=0, atol=1e-9)
