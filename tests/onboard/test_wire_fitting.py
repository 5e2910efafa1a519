"""Tests for wire-fitting (Appendix A, eq. 35–38), its gradient, clipping and the WF-DCOB
constraints (Appendix C, eq. 46–47)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard import kernels, reference
from onboard.actions import ActionConfig, build_action_space
from onboard.bfset import grid_bfset

EPS = 1e-4


def wf(q, wires, u, C, eps=EPS):
    """kernels.wire_fitting with fresh output buffers: (Q, dQ/dq, dQ/dU, weights)."""
    W, dim = wires.shape
    weights, grad_q, grad_wires = np.zeros(W), np.full(W, np.nan), np.full((W, dim), np.nan)
    value = kernels.wire_fitting(np.ascontiguousarray(q, float), np.ascontiguousarray(wires, float),
                                 np.ascontiguousarray(u, float), float(C), float(eps), weights, grad_q, grad_wires)
    return value, grad_q, grad_wires, weights


def q_direct(q, wires, u, C, eps=EPS):
    """Eq. 35–36 written out in plain Python (ε kept finite)."""
    best = max(q)
    num = den = 0.0
    for qi, Ui in zip(q, wires):
        w = 1.0 / (float(np.sum((u - Ui) ** 2)) + C * (best - qi) + eps)
        num += w * qi
        den += w
    return num / den


def random_problem(seed: int, W: int, dim: int, u_at_wire: bool):
    """Random q, wires and u, with a clear argmax (no near-ties) and u away from the wires
    unless u_at_wire (then u is a wire, as in Boltzmann selection)."""
    rng = np.random.default_rng(seed)
    while True:
        q = rng.uniform(-1, 1, W)
        top2 = np.sort(q)[-2:] if W > 1 else q
        if W == 1 or top2[1] - top2[0] > 0.05:
            break
    wires = rng.uniform(-1, 1, (W, dim))
    if u_at_wire:
        return q, wires, wires[rng.integers(W)].copy()
    while True:
        u = rng.uniform(-1.2, 1.2, dim)
        if (np.sum((u - wires) ** 2, axis=1) > 0.02).all():
            return q, wires, u


def central_difference(f, x, h=1e-5):
    """Five-point central difference (error O(h⁴)) of a scalar f at every entry of x."""
    g = np.zeros_like(x)
    for i in np.ndindex(x.shape):
        def at(steps):
            y = x.copy()
            y[i] += steps * h
            return f(y)
        g[i] = (-at(2) + 8 * at(1) - 8 * at(-1) + at(-2)) / (12 * h)
    return g


# ------------------------------------------------------------------------------ value and gradient

@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), W=st.integers(2, 12), dim=st.integers(1, 4),
       C=st.sampled_from([0.001, 0.5]), u_at_wire=st.booleans())
def test_gradient_matches_central_differences(seed, W, dim, C, u_at_wire):
    """dQ/dq (including the path through max_j q_j) and dQ/dU vs central differences, 1e-6 relative."""
    q, wires, u = random_problem(seed, W, dim, u_at_wire)
    value, grad_q, grad_wires, _ = wf(q, wires, u, C)
    fd_q = central_difference(lambda qq: wf(qq, wires, u, C)[0], q)
    fd_u = central_difference(lambda ww: wf(q, ww, u, C)[0], wires)
    scale_q = max(np.abs(grad_q).max(), 1e-3)
    scale_u = max(np.abs(grad_wires).max(), 1e-3 * scale_q)
    np.testing.assert_allclose(grad_q, fd_q, rtol=0, atol=1e-6 * scale_q)
    np.testing.assert_allclose(grad_wires, fd_u, rtol=0, atol=1e-6 * scale_u)
    assert value == pytest.approx(q_direct(q, wires, u, C), rel=1e-13, abs=1e-15)


def test_max_path_of_the_gradient_matters_when_C_is_large():
    """With C = 0.5, dropping the max_j q_j term would give a visibly wrong dQ/dq_best."""
    q, wires, u = random_problem(7, 5, 2, False)
    best = int(np.argmax(q))
    _, grad_q, _, weights = wf(q, wires, u, 0.5)
    value = wf(q, wires, u, 0.5)[0]
    spread = weights**2 * (q - value) / weights.sum()
    naive = weights / weights.sum() + 0.5 * spread  # no path through the max
    assert abs(naive[best] - grad_q[best]) > 1e-3
    assert grad_q[best] == pytest.approx(naive[best] - 0.5 * spread.sum(), rel=1e-12)
    fd = central_difference(lambda qq: wf(qq, wires, u, 0.5)[0], q)
    assert grad_q[best] == pytest.approx(fd[best], rel=1e-6)


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), W=st.integers(1, 12), dim=st.integers(1, 4),
       C=st.sampled_from([0.0, 0.001, 0.5]), u_at_wire=st.booleans())
def test_kernel_equals_reference(seed, W, dim, C, u_at_wire):
    """kernels.wire_fitting and reference.wire_fitting agree to 1e-12; Q is a convex combination of q."""
    q, wires, u = random_problem(seed, W, dim, u_at_wire)
    value, grad_q, grad_wires, weights = wf(q, wires, u, C)
    r_value, r_grad_q, r_grad_wires = reference.wire_fitting(q, wires, u, C, EPS)
    assert value == pytest.approx(r_value, rel=1e-12, abs=1e-12)
    np.testing.assert_allclose(grad_q, r_grad_q, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(grad_wires, r_grad_wires, rtol=1e-12, atol=1e-12)
    assert q.min() - 1e-15 <= value <= q.max() + 1e-15
    assert (weights > 0).all()
    # dQ/dq sums to 1: adding a constant to every q_i adds it to Q (and leaves every D_i alone)
    assert grad_q.sum() == pytest.approx(1.0, rel=1e-9)


def test_ties_in_q_are_harmless():
    """Equal q_i: Q is that value and the gradient is finite."""
    q = np.array([0.3, 0.3, 0.3])
    wires = np.array([[0.0], [0.5], [1.0]])
    value, grad_q, grad_wires, _ = wf(q, wires, np.array([0.2]), 0.001)
    assert value == pytest.approx(0.3, rel=1e-15)
    np.testing.assert_allclose(grad_wires, 0.0, atol=1e-12)  # q_i − Q = 0
    assert np.isfinite(grad_q).all() and grad_q.sum() == pytest.approx(1.0)


# ------------------------------------------------------------------------------ Fig. 18

def fig18():
    """Appendix A, Fig. 18: BFs at −1, 0, 1 (σ = 0.5); θ1 = (0, .6, 0), U1 = −0.5; θ2 = (0, .3, .6), U2 = 0.5."""
    bf = grid_bfset([-1.0], [1.0], [3], state_indices=(0,), names=("x",), state_dim=1, sigma=0.5)
    theta = np.array([[0.0, 0.0], [0.6, 0.3], [0.0, 0.6]])  # (K, W): one column per wire
    wires = np.array([[-0.5], [0.5]])
    return bf, theta, wires


def test_fig18_greedy_action_is_the_wire_of_the_largest_q():
    """Eq. 37–38: max_u Q(x,u) = max_i q_i(x) and argmax_u Q = U_{argmax q_i}; checked on a dense u grid."""
    bf, theta, wires = fig18()
    np.testing.assert_array_equal(bf.centers[:, 0], [-1.0, 0.0, 1.0])
    us = np.linspace(-1, 1, 801)
    seen = set()
    for x in np.linspace(-1, 1, 41):
        q = reference.features(bf, np.array([x])) @ theta
        greedy = wires[np.argmax(q), 0]
        seen.add(greedy)
        if abs(q[0] - q[1]) < 1e-3:
            continue  # at the crossing either wire is greedy
        Q = np.array([wf(q, wires, np.array([u]), 0.001)[0] for u in us])
        # Q is a convex combination of the q_i, so never above max q; at U_best it is within
        # ε·(q_max − q_min)/‖U1 − U2‖² of it (the other wire's weight is ≈ 1 against 1/ε).
        assert Q.max() <= q.max() + 1e-15
        assert Q.max() >= q.max() - 2 * EPS * (q.max() - q.min()) / 1.0**2 - 1e-12
        assert us[np.argmax(Q)] == pytest.approx(greedy, abs=1e-12)
        assert wf(q, wires, wires[np.argmax(q)], 0.001)[0] == pytest.approx(Q.max(), abs=1e-15)
        assert greedy == (-0.5 if x < FIG18_SWITCH else 0.5)
    assert seen == {-0.5, 0.5}  # U1 wins on the left, U2 on the right
    q_left = reference.features(bf, np.array([-1.0])) @ theta
    q_right = reference.features(bf, np.array([1.0])) @ theta
    assert q_left[0] > q_left[1] and q_right[1] > q_right[0]


# q1 = q2 where 0.6 φ_0 = 0.3 φ_0 + 0.6 φ_1, i.e. G_0/G_1 = 2 for Gaussians at 0 and 1 with
# σ = 0.5 (the normalisation cancels): 2((x−1)² − x²) = ln 2, so x* = (2 − ln 2)/4 ≈ 0.327.
FIG18_SWITCH = (2 - math.log(2)) / 4


def test_fig18_greedy_switches_once_where_the_closed_form_says():
    """q1 − q2 changes sign exactly once on [−1, 1], at x* = (2 − ln 2)/4: U1 left of it, U2 right."""
    bf, theta, wires = fig18()
    xs = np.linspace(-1, 1, 2001)
    q = np.array([reference.features(bf, np.array([x])) @ theta for x in xs])
    greedy = np.where(q[:, 0] > q[:, 1], wires[0, 0], wires[1, 0])
    switches = np.flatnonzero(np.diff(greedy))
    assert len(switches) == 1
    assert (greedy[: switches[0] + 1] == -0.5).all() and (greedy[switches[0] + 1:] == 0.5).all()
    assert xs[switches[0]] < FIG18_SWITCH <= xs[switches[0] + 1]
    for x, wire in ((FIG18_SWITCH - 1e-9, -0.5), (FIG18_SWITCH + 1e-9, 0.5)):  # either side of x*, by far less
        q_x = reference.features(bf, np.array([x])) @ theta                  # than the grid's spacing
        assert wires[np.argmax(q_x), 0] == wire
        assert abs(q_x[0] - q_x[1]) < 1e-8


# ------------------------------------------------------------------------------ clipping

@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), K=st.integers(1, 10), W=st.integers(1, 10), dim=st.integers(1, 4),
       scale=st.sampled_from([1e-3, 0.1, 1.0, 10.0, 1e4]), max_norm=st.sampled_from([0.5, 1.0, 3.0]))
def test_clip_wire_gradient(seed, K, W, dim, scale, max_norm):
    """The whole gradient (θ part φ⊗c, norm ‖φ‖‖c‖, and the U part) ends with norm ≤ max_norm,
    scaled by one factor (direction unchanged); a small one is left alone."""
    rng = np.random.default_rng(seed)
    phi = rng.dirichlet(np.ones(K))
    nnz = int(rng.integers(1, K + 1))
    grad_q = rng.normal(scale=scale, size=W)
    grad_wires = rng.normal(scale=scale, size=(W, dim))
    gq, gw = grad_q.copy(), grad_wires.copy()
    kernels.clip_wire_gradient(phi, nnz, gq, gw, max_norm)
    norm_before = math.sqrt(np.sum(phi[:nnz] ** 2) * np.sum(grad_q**2) + np.sum(grad_wires**2))
    norm_after = math.sqrt(np.sum(np.outer(phi[:nnz], gq) ** 2) + np.sum(gw**2))
    if norm_before <= max_norm:
        np.testing.assert_array_equal(gq, grad_q)
        np.testing.assert_array_equal(gw, grad_wires)
    else:
        assert norm_after == pytest.approx(max_norm, rel=1e-12)
        s = max_norm / norm_before
        np.testing.assert_allclose(gq, s * grad_q, rtol=1e-14)
        np.testing.assert_allclose(gw, s * grad_wires, rtol=1e-14)
    assert norm_after <= max_norm * (1 + 1e-12)


# ------------------------------------------------------------------------------ WF-DCOB constraints

def wf_dcob_space(f_abbrv=1.0):
    bf = grid_bfset([-1, -1], [1, 1], [3, 3], state_indices=(0, 1), names=("a", "b"), state_dim=3)
    config = ActionConfig("wf-dcob", q_indices=(0, 1), control_period=0.005, f_abbrv=f_abbrv)
    return build_action_space(config, bf)


def test_wf_dcob_initial_wires_eq45():
    """Eq. 45: g_i = midpoint of its I_R range, q_i^trg = C_P(μ_k); one wire per DCOB action."""
    space = wf_dcob_space()
    assert space.n_actions == 9 * 3
    np.testing.assert_allclose(space.table[:3, 0], [0.075, 0.15, 0.25], rtol=1e-15)
    np.testing.assert_array_equal(space.table[:3, 1:], [[-1, -1]] * 3)
    np.testing.assert_array_equal(space.table[3 * 5:3 * 6, 1:], [[0, 1]] * 3)  # unit 5 = (0, 1)
    np.testing.assert_allclose(space.d_n, 1.0, rtol=1e-15)  # grid spacing 1 > σ = 0.375


def test_project_dcob_wires_closed_form():
    """g clipped into (g^S, g^E); q^trg outside the ‖·‖∞ ball of radius d_N(k) goes onto its surface
    along diff (eq. 46–47); inside it is left bit-exactly alone."""
    space = wf_dcob_space()
    wires = space.table.copy()
    anchor = space.wire_anchor
    wires[0, 0] = 0.01      # below (0.05, 0.1)
    wires[1, 0] = 0.9       # above (0.1, 0.2)
    wires[2, 0] = 0.21      # inside (0.2, 0.3)
    wires[0, 1:] = anchor[0] + [3.0, -1.5]   # ‖diff‖∞ = 3 > d_N = 1
    wires[1, 1:] = anchor[1] + [0.4, -0.9]   # inside
    wires[2, 1:] = anchor[2] + [-1.0, 0.2]   # on the surface: unchanged
    before = wires.copy()
    space.project(wires)
    assert wires[0, 0] == 0.05 and wires[1, 0] == 0.2 and wires[2, 0] == 0.21
    np.testing.assert_allclose(wires[0, 1:], anchor[0] + [1.0, -0.5], rtol=1e-15)
    np.testing.assert_array_equal(wires[1, 1:], before[1, 1:])
    np.testing.assert_array_equal(wires[2, 1:], before[2, 1:])
    np.testing.assert_array_equal(wires[3:], before[3:])


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), spread=st.sampled_from([0.1, 1.0, 5.0]))
def test_project_dcob_wires_matches_reference(seed, spread):
    """kernels.project_dcob_wires == reference.project_dcob; afterwards every wire satisfies the constraints."""
    space = wf_dcob_space()
    rng = np.random.default_rng(seed)
    wires = space.table + rng.normal(scale=spread, size=space.table.shape)
    fast, ref = wires.copy(), wires.copy()
    kernels.project_dcob_wires(fast, space.wire_g_low, space.wire_g_high, space.wire_anchor, space.d_n[space.wire_bf])
    reference.project_dcob(space, ref)
    np.testing.assert_allclose(fast, ref, rtol=1e-15, atol=1e-15)
    assert (fast[:, 0] >= space.wire_g_low).all() and (fast[:, 0] <= space.wire_g_high).all()
    diff = fast[:, 1:] - space.wire_anchor
    radius = space.d_n[space.wire_bf]
    assert (np.abs(diff).max(axis=1) <= radius * (1 + 1e-12)).all()
    inside = np.abs(wires[:, 1:] - space.wire_anchor).max(axis=1) <= radius
    np.testing.assert_array_equal(fast[inside, 1:], wires[inside, 1:])
    outside = ~inside
    # projected along diff: the direction from the anchor is unchanged
    old = wires[outside, 1:] - space.wire_anchor[outside]
    np.testing.assert_allclose(diff[outside] * np.abs(old).max(axis=1, keepdims=True) / radius[outside, None], old,
                               rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.abs(diff[outside]).max(axis=1), radius[outside], rtol=1e-12)


def test_wf_grid_wires_are_unconstrained():
    """WF3/WF5 (eq. 27): U is not constrained, project() leaves it alone."""
    bf = grid_bfset([-1, -1], [1, 1], [3, 3], state_indices=(0, 1), names=("a", "b"), state_dim=2)
    space = build_action_space(ActionConfig("wf3", q_indices=(0, 1), control_period=0.005), bf)
    wires = space.table * 100
    before = wires.copy()
    space.project(wires)
    np.testing.assert_array_equal(wires, before)
