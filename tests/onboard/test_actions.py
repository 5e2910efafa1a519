"""Action spaces (Sect. 5, 7.1.4; SPEC §2.3): Table 2, the DCOB/WF-DCOB/Grid tables, the
motions a decision turns into, and the WF-DCOB constraints (Appendix C)."""
from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest

from onboard import bftrans
from onboard.actions import METHODS, ActionConfig, ActionConfigError, DisplacementMotion, build_action_space
from onboard.agent import Agent, AgentConfig
from onboard.bfset import BFSet, grid_bfset
from onboard.qlambda import QLambdaConfig
from onboard.toy import toy_agent_config, toy_bfset

PI = math.pi
I = (0.075, 0.1, 0.2)
I_R = ((0.05, 0.1), (0.1, 0.2), (0.2, 0.3))

# SkyAI's BF boxes (SPEC §3), joint dimensions in the order of the couplings
BOXES = {
    3: ([-1.57, -1.57, -2.45], [3.14, 1.57, 0.18], 5),
    4: ([-1.57, -1.57, -3.14, -3.14], [3.14, 3.14, 3.14, 3.14], 4),
    5: ([-1.57, -1.57, -1.57, -2.45, -3.14], [3.14, 1.57, 1.57, 0.18, 3.14], 3),
}


def humanoid_state(n_dof: int) -> tuple[int, tuple[int, ...], tuple[str, ...]]:
    """Eq. 8: (c0z, quaternion w x y z, q_1..N, ċ0 xyz, ω xyz, q̇_1..N)."""
    names = (["c0z", "qw", "qx", "qy", "qz"] + [f"q{i}" for i in range(1, n_dof + 1)]
             + ["vx", "vy", "vz", "wx", "wy", "wz"] + [f"dq{i}" for i in range(1, n_dof + 1)])
    return len(names), tuple(range(5, 5 + n_dof)), tuple(names)


def humanoid_grid(n_dof: int) -> tuple[BFSet, ActionConfig]:
    state_dim, q_indices, names = humanoid_state(n_dof)
    low, high, n = BOXES[n_dof]
    bfset = grid_bfset(low, high, [n] * n_dof, state_indices=q_indices, names=names[5:5 + n_dof],
                       state_dim=state_dim)
    return bfset, ActionConfig(method="dcob", q_indices=q_indices, control_period=0.005)


TABLE_2 = {  # condition: (|K|, DCOB, WF-DCOB, Grid3, WF3, Grid5, WF5); None = not in the paper
    3: (125, 375, 375, 27, 27, 125, 125),
    4: (256, 768, 768, 81, 81, 625, 625),
    5: (243, 729, 729, 243, 243, None, None),
}


@pytest.mark.parametrize("n_dof", sorted(TABLE_2))
def test_table_2(n_dof):
    bfset, base = humanoid_grid(n_dof)
    n_bfs, *counts = TABLE_2[n_dof]
    assert bfset.n_units == n_bfs
    assert base.intervals == I and base.interval_ranges == I_R  # the paper's defaults
    for method, expected in zip(("dcob", "wf-dcob", "grid3", "wf3", "grid5", "wf5"), counts):
        if expected is None:
            continue
        space = build_action_space(dataclasses.replace(base, method=method), bfset)
        assert space.n_actions == expected, method
        assert space.table.shape == (expected, n_dof + (1 if method in ("dcob", "wf-dcob") else 0))


def test_table_2_through_the_agent():
    bfset, actions = humanoid_grid(3)
    state_dim, _, names = humanoid_state(3)
    for method, n in (("dcob", 375), ("wf-dcob", 375), ("grid5", 125)):
        config = AgentConfig(actions=dataclasses.replace(actions, method=method), qlambda=QLambdaConfig(),
                             state_dim=state_dim, state_names=names)
        agent = Agent(config, bfset)
        assert agent.core.theta.shape == (125, n)
        x = np.zeros(state_dim)
        d = agent.begin_episode(x)
        assert 0 <= d.index < n


def test_dcob_index_maps_to_interval_and_centre():
    bfset, config = humanoid_grid(3)
    space = build_action_space(config, bfset)
    assert space.n_actions == len(I) * bfset.n_units
    for a in range(space.n_actions):
        k, m = divmod(a, len(I))  # a = k·|I| + m
        assert space.table[a, 0] == I[m]
        assert np.array_equal(space.table[a, 1:], bfset.centers[k])
    assert not space.uses_wires and space.uses_bftrans


def test_dcob_targets_are_projected_onto_the_controlled_joints():
    """A BF set over (q1, q2, dq1) with C_P = (q1, q2): targets are C_P(μ_k), not μ_k."""
    bfset = grid_bfset([0, 0, -1], [1, 1, 1], [2, 2, 3], state_indices=(2, 0, 4), names=("b", "a", "c"),
                       state_dim=5)
    config = ActionConfig(method="dcob", q_indices=(0, 2), control_period=0.1, intervals=(0.5,))
    space = build_action_space(config, bfset)
    assert space.table.shape == (12, 3)
    np.testing.assert_array_equal(space.table[:, 1:], bfset.centers[:, [1, 0]])


def test_wf_dcob_initial_wires():
    bfset, config = humanoid_grid(4)
    space = build_action_space(dataclasses.replace(config, method="wf-dcob"), bfset)
    K = bfset.n_units
    assert space.n_actions == 3 * K and space.uses_wires
    mids = np.array([0.075, 0.15, 0.25])  # eq. 45: midpoints of I_R
    np.testing.assert_allclose(space.table[:, 0], np.tile(mids, K), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(space.table[:, 1:], np.repeat(bfset.centers, 3, axis=0))
    np.testing.assert_array_equal(space.wire_bf, np.repeat(np.arange(K), 3))
    np.testing.assert_array_equal(space.wire_g_low, np.tile([0.05, 0.1, 0.2], K))
    np.testing.assert_array_equal(space.wire_g_high, np.tile([0.1, 0.2, 0.3], K))
    np.testing.assert_array_equal(space.wire_anchor, np.repeat(bfset.centers, 3, axis=0))  # eq. 45: at the BF


@pytest.mark.parametrize("n_dof", [1, 2, 3])
@pytest.mark.parametrize("size", [3, 5])
def test_grid_action_sets(n_dof, size):
    bfset = grid_bfset([0.0] * n_dof, [1.0] * n_dof, [2] * n_dof, state_indices=tuple(range(n_dof)),
                       names=[f"q{i}" for i in range(n_dof)], state_dim=n_dof)
    steps = {3: (0.0, -PI / 12, PI / 12), 5: (0.0, -PI / 12, PI / 12, -PI / 6, PI / 6)}[size]
    expected = np.array(sorted(itertools.product(steps, repeat=n_dof)))
    for method in (f"grid{size}", f"wf{size}"):
        config = ActionConfig(method=method, q_indices=tuple(range(n_dof)), control_period=0.005)
        space = build_action_space(config, bfset)
        assert space.n_actions == size ** n_dof
        got = np.array(sorted(map(tuple, space.table)))
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-15)
        assert len({tuple(row) for row in space.table}) == size ** n_dof  # no duplicates
        assert not space.uses_bftrans and space.uses_wires == method.startswith("wf")


def test_wf_grid_wires_are_unconstrained():
    space = build_action_space(ActionConfig(method="wf3", q_indices=(0, 1), control_period=0.05), toy_bfset())
    wires = np.random.default_rng(0).normal(0, 10, size=space.table.shape)
    before = wires.copy()
    space.project(wires)
    np.testing.assert_array_equal(wires, before)


# ------------------------------------------------------------------------------ motions

@pytest.mark.parametrize("dt,periods", [(0.005, 20), (0.05, 2), (0.1, 1), (0.03, 4)])
@pytest.mark.parametrize("method", ["grid3", "grid5", "wf3"])
def test_displacement_motion(method, dt, periods):
    bfset, _ = humanoid_grid(3)
    state_dim, q_indices, names = humanoid_state(3)
    actions = ActionConfig(method=method, q_indices=q_indices, control_period=dt)
    config = AgentConfig(actions=actions, qlambda=QLambdaConfig(tau0=1e6), state_dim=state_dim, state_names=names)
    agent = Agent(config, bfset)
    rng = np.random.default_rng(1)
    x = rng.normal(0, 0.5, state_dim)
    d = agent.begin_episode(x)
    assert isinstance(d.motion, DisplacementMotion)
    assert d.motion.n_periods == periods  # ⌈T_G/δt⌉ with T_G = 0.1 s
    assert d.motion.seconds == pytest.approx(periods * dt)
    np.testing.assert_array_equal(d.u, agent.space.table[d.index])
    for period in range(d.motion.n_periods):
        x_now = rng.normal(0, 0.5, state_dim)  # the target moves with the robot: C_P(x(t)) + Δq
        np.testing.assert_array_equal(d.motion.target(period, x_now), x_now[list(q_indices)] + d.u)


def dcob_1d_agent(seed: int, dt: float = 0.005, tau0: float = 1e9) -> Agent:
    """Three units at q = 0, 0.2, 1 (σ 0.1): d_N = (0.2, 0.2, 0.8), so D_N(x) varies with x."""
    bfset = BFSet(centers=[[0.0], [0.2], [1.0]], cov_kind="diag", cov=[[0.01]] * 3, state_indices=(0,),
                  names=("q",), state_dim=1, box_low=[0.0], box_high=[1.0])
    actions = ActionConfig(method="dcob", q_indices=(0,), control_period=dt)
    config = AgentConfig(actions=actions, qlambda=QLambdaConfig(tau0=tau0, tau_decay=0.0), state_dim=1,
                         feature_threshold=0.0, seed=seed)
    return Agent(config, bfset)


def test_nearest_bf_distance_of_the_1d_set():
    agent = dcob_1d_agent(0)
    np.testing.assert_allclose(agent.space.d_n, [0.2, 0.2, 0.8], rtol=0, atol=1e-15)


def test_bftrans_motion_of_a_dcob_decision_covers_ceil_tn_over_dt_periods():
    dt, centres, d_n = 0.005, np.array([0.0, 0.2, 1.0]), np.array([0.2, 0.2, 0.8])
    agent = dcob_1d_agent(3, dt)
    abbreviated = full = 0
    for x in np.linspace(-0.3, 1.3, 41):
        d = agent.begin_episode([x])
        k, m = divmod(d.index, len(I))
        assert d.u[0] == I[m] and d.u[1] == centres[k]
        logits = -0.5 * ((x - centres) / 0.1) ** 2
        phi = np.exp(logits - logits.max())
        phi /= phi.sum()
        dist = abs(centres[k] - x)
        t_f = I[m] * dist
        t_n = min(1.0, d_n @ phi / dist) * t_f if dist > 0 else 0.0
        assert d.motion.t_f == pytest.approx(t_f, abs=1e-15)
        assert d.motion.t_n == pytest.approx(t_n, rel=1e-12, abs=1e-15)
        assert d.motion.n_periods == max(1, math.ceil(t_n / dt - 1e-9))
        abbreviated += t_n < t_f - 1e-12
        full += t_n == pytest.approx(t_f)
        # the commands follow the cubic q_trg − Δ(1 − t/T_F)³ up to the last period
        last = d.motion.n_periods - 1
        if t_f > 0:
            t = min((last + 1) * dt, t_f)
            expected = centres[k] - (centres[k] - x) * (1 - t / t_f) ** 3
            np.testing.assert_allclose(d.motion.target(last, None), [expected], rtol=0, atol=1e-12)
        agent.end_episode(0.0, [x], terminal=True)
    assert abbreviated > 3 and full > 3  # both sides of eq. 44 were exercised


def test_bftrans_zero_distance_is_one_period_holding_q0():
    agent = dcob_1d_agent(0, tau0=0.0)
    agent.core.theta[...] = -1.0
    agent.core.theta[:, 1 * 3 + 2] = 1.0  # greedy: a = k·|I| + m with k = 1 (μ = 0.2), m = 2 (g = 0.2)
    d = agent.begin_episode([0.2])
    assert d.index == 5 and d.u[0] == 0.2 and d.u[1] == 0.2
    assert d.motion.t_f == 0.0 and d.motion.n_periods == 1
    np.testing.assert_array_equal(d.motion.target(0, None), [0.2])


def test_toy_dcob_decision_motion():
    agent = Agent(toy_agent_config("dcob", 0), toy_bfset())
    d = agent.begin_episode([0.2, 0.2])
    assert isinstance(d.motion, bftrans.BFTransMotion)
    assert d.motion.n_periods == bftrans.period_count(d.motion.t_n, 0.05)
    np.testing.assert_array_equal(d.motion.q0, [0.2, 0.2])


# ------------------------------------------------------------------------------ WF-DCOB constraints

def assert_wf_dcob_constraints(agent: Agent) -> tuple[int, int]:
    space, wires = agent.space, agent.core.wires
    g = wires[:, 0]
    assert (g >= space.wire_g_low).all() and (g <= space.wire_g_high).all()
    radius = np.abs(wires[:, 1:] - space.wire_anchor).max(axis=1)
    assert (radius <= space.d_n[space.wire_bf] * (1 + 1e-12)).all()
    on_g_bound = int(((g == space.wire_g_low) | (g == space.wire_g_high)).sum())
    on_sphere = int((np.abs(radius - space.d_n[space.wire_bf]) < 1e-12).sum())
    return on_g_bound, on_sphere


@pytest.mark.parametrize("backend", ["fast", "reference"])
def test_wf_dcob_wires_stay_within_their_constraints(backend):
    """Large rewards push the wires hard; after every update g stays in its range of I_R
    and ‖q_trg − C_P(μ_k)‖∞ ≤ d_N(k) (eq. 46–47), and the bounds are really reached."""
    agent = Agent(toy_agent_config("wf-dcob", 0, backend), toy_bfset())
    initial = agent.core.wires.copy()
    rng = np.random.default_rng(1)
    g_hits = sphere_hits = 0
    for _ in range(10):
        agent.begin_episode(rng.uniform(0, 1, 2))
        for _ in range(25):
            wires_at_choice = agent.core.wires.copy()  # a step chooses first, then learns
            d = agent.step(rng.normal(0, 20), rng.uniform(0, 1, 2))
            a, b = assert_wf_dcob_constraints(agent)
            g_hits, sphere_hits = g_hits + a, sphere_hits + b
            np.testing.assert_array_equal(d.u, wires_at_choice[d.index])  # the chosen action is U_i
        agent.end_episode(rng.normal(0, 20), rng.uniform(0, 1, 2), terminal=False)
        assert_wf_dcob_constraints(agent)
    assert np.abs(agent.core.wires - initial).max() > 0.1
    assert g_hits > 0 and sphere_hits > 0


def test_wf_dcob_constraints_hold_while_learning_the_toy():
    from onboard.toy import ToyMaze, run_episode
    agent, maze = Agent(toy_agent_config("wf-dcob", 2), toy_bfset()), ToyMaze()
    initial = agent.core.wires.copy()
    for _ in range(60):
        run_episode(agent, maze)
        assert_wf_dcob_constraints(agent)
    assert np.abs(agent.core.wires - initial).max() > 1e-3


def test_project_pulls_targets_back_onto_the_sphere():
    space = build_action_space(ActionConfig(method="wf-dcob", q_indices=(0, 1), control_period=0.05,
                                            interval_ranges=((0.25, 0.75),)), toy_bfset())
    wires = space.table.copy()
    wires[0, 0] = 5.0
    wires[1, 0] = -1.0
    wires[2, 1:] = space.wire_anchor[2] + np.array([0.5, -0.25])  # ‖·‖∞ = 0.5 > d_N = 0.25
    wires[3, 1:] = space.wire_anchor[3] + np.array([0.1, 0.2])  # inside: untouched
    space.project(wires)
    assert wires[0, 0] == 0.75 and wires[1, 0] == 0.25
    np.testing.assert_allclose(wires[2, 1:], space.wire_anchor[2] + np.array([0.25, -0.125]), rtol=0, atol=1e-15)
    np.testing.assert_allclose(wires[3, 1:], space.wire_anchor[3] + np.array([0.1, 0.2]), rtol=0, atol=1e-15)


# ------------------------------------------------------------------------------ validation

@pytest.mark.parametrize("overrides,field", [
    ({"method": "grid4"}, "method"),
    ({"method": "DCOB"}, "method"),
    ({"method": ""}, "method"),
    ({"q_indices": ()}, "q_indices"),
    ({"control_period": 0.0}, "control_period"),
    ({"control_period": -0.1}, "control_period"),
    ({"control_period": float("nan")}, "control_period"),
    ({"intervals": ()}, "intervals"),
    ({"intervals": (0.1, 0.0)}, "intervals"),
    ({"intervals": (-0.1,)}, "intervals"),
    ({"interval_ranges": ()}, "interval_ranges"),
    ({"interval_ranges": ((0.2, 0.1),)}, "interval_ranges"),
    ({"interval_ranges": ((0.0, 0.1),)}, "interval_ranges"),
    ({"interval_ranges": ((0.1, float("nan")),)}, "interval_ranges"),
    ({"f_abbrv": 0.0}, "f_abbrv"),
    ({"grid_step": -PI / 12}, "grid_step"),
    ({"grid_duration": 0.0}, "grid_duration"),
    ({"wf_eps": 0.0}, "wf_eps"),
    ({"wf_grad_clip": -1.0}, "wf_grad_clip"),
])
def test_action_config_validation(overrides, field):
    kwargs = {"method": "dcob", "q_indices": (0, 1), "control_period": 0.05, **overrides}
    with pytest.raises(ActionConfigError, match=rf"^{field}: "):
        ActionConfig(**kwargs)


def test_action_config_accepts_every_method_and_names_them_on_error():
    for method in METHODS:
        assert ActionConfig(method=method, q_indices=(0,), control_period=0.1).method == method
    with pytest.raises(ActionConfigError, match=", ".join(METHODS)):
        ActionConfig(method="wf7", q_indices=(0,), control_period=0.1)
    assert issubclass(ActionConfigError, ValueError)


@pytest.mark.parametrize("intervals", [(float("nan"), 0.1), (0.1, float("nan"))])
def test_action_config_rejects_nan_intervals(intervals):
    """Regression: `min(intervals) <= 0` once let NaN through, and a DCOB decision then
    failed later (⌈NaN⌉) with the agent left inside its episode."""
    with pytest.raises(ActionConfigError, match="intervals"):
        ActionConfig(method="dcob", q_indices=(0,), control_period=0.1, intervals=intervals)


def test_action_config_rejects_duplicate_joints():
    """Regression: duplicates were once accepted, so C_P listed a joint twice."""
    with pytest.raises(ActionConfigError, match="q_indices"):
        ActionConfig(method="grid3", q_indices=(0, 0), control_period=0.1)
