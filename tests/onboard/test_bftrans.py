"""Tests for onboard.bftrans: the BFTrans cubic (Appendix B), T_F, T_N, periods and d_N."""
from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard import bftrans
from onboard.bftrans import BFTransMotion, abbreviated_duration, nearest_bf_distance, period_count


def motion(g=0.2, q0=(0.0, 0.0), q_trg=(0.4, -1.0), d_n_x=10.0, f_abbrv=1.0, dt=0.005) -> BFTransMotion:
    return BFTransMotion(g, np.array(q0), np.array(q_trg), d_n_x, f_abbrv, dt)


# ------------------------------------------------------------------------------ the cubic

@pytest.mark.parametrize("g, q0, q_trg", [
    (0.2, (0.0, 0.0), (0.4, -1.0)),
    (0.075, (1.2, -0.3, 0.5), (-0.7, 0.9, 0.5)),
    (1.2, (0.1,), (0.35,)),
])
def test_cubic_boundary_conditions(g, q0, q_trg):
    """Eq. 40: q(0)=q0, q(T_F)=q_trg, q̇(T_F)=0, q̈(T_F)=0 (finite differences); q̇(0)=3Δ/T_F."""
    m = motion(g, q0, q_trg)
    q0, q_trg = np.array(q0), np.array(q_trg)
    delta = q_trg - q0
    T = m.t_f
    np.testing.assert_allclose(m.reference(0.0), q0, rtol=0, atol=1e-15)
    np.testing.assert_allclose(m.reference(T), q_trg, rtol=0, atol=1e-15)
    h = 1e-4 * T
    r = m.reference
    vel_end = (r(T + h) - r(T - h)) / (2 * h)
    acc_end = (r(T + h) - 2 * r(T) + r(T - h)) / h**2
    vel_end_backward = (3 * r(T) - 4 * r(T - h) + r(T - 2 * h)) / (2 * h)  # only t ≤ T_F
    scale = np.abs(delta).max()
    np.testing.assert_allclose(vel_end, 0.0, atol=1e-6 * scale / T)
    np.testing.assert_allclose(vel_end_backward, 0.0, atol=1e-6 * scale / T)
    np.testing.assert_allclose(acc_end, 0.0, atol=1e-4 * scale / T**2)
    vel_start = (r(h) - r(-h)) / (2 * h)
    np.testing.assert_allclose(vel_start, 3 * delta / T, rtol=1e-6)
    acc_start = (r(h) - 2 * r(0.0) + r(-h)) / h**2
    np.testing.assert_allclose(acc_start, -6 * delta / T**2, rtol=1e-4)


def test_cubic_coefficients_by_polyfit():
    """Eq. 39: c0=q0, c1=3Δ/T_F, c2=−3Δ/T_F², c3=Δ/T_F³ recovered by a degree-3 fit."""
    q0, q_trg = np.array([0.3, -1.1, 2.0]), np.array([1.5, -0.2, 1.0])
    m = motion(0.1, q0, q_trg)
    delta, T = q_trg - q0, m.t_f
    t = np.linspace(0.0, T, 41)
    samples = np.array([m.reference(ti) for ti in t])
    for d in range(3):
        c3, c2, c1, c0 = np.polyfit(t, samples[:, d], 3)
        np.testing.assert_allclose([c0, c1, c2, c3], [q0[d], 3 * delta[d] / T, -3 * delta[d] / T**2, delta[d] / T**3],
                                   rtol=1e-8, atol=1e-10)


def test_reference_is_monotone_between_q0_and_target():
    """No overshoot on [0, T_F]: each joint moves monotonically from q0 to q_trg."""
    m = motion(0.2, (0.0, 1.0, -0.5), (0.4, -1.0, -0.5))
    samples = np.array([m.reference(t) for t in np.linspace(0, m.t_f, 200)])
    steps = np.diff(samples, axis=0)
    assert (steps[:, 0] >= 0).all() and (steps[:, 1] <= 0).all() and (steps[:, 2] == 0).all()


# ------------------------------------------------------------------------------ durations

def test_duration_is_g_times_max_norm():
    """Eq. 2: T_F = g·‖q_trg − q0‖∞ (the max norm, not L2)."""
    m = motion(0.2, (0.0, 0.0), (0.4, -1.0))
    assert m.t_f == pytest.approx(0.2 * 1.0, rel=1e-15)
    m = motion(0.075, (1.0, 2.0, 3.0), (1.5, 1.0, 3.7))
    assert m.t_f == pytest.approx(0.075 * 1.0, rel=1e-15)
    assert bftrans.duration(0.3, 2.0) == pytest.approx(0.6)


@pytest.mark.parametrize("g, q_trg, d_n_x, f_abbrv, expected_tn", [
    (0.2, (0.4, -1.0), 0.3, 1.0, 0.3 * 0.2),          # ratio 0.3 < 1: T_N = 0.3·T_F = 0.06
    (0.2, (0.4, -1.0), 0.3, 0.5, 0.15 * 0.2),         # F_abbrv 0.5 halves it: 0.03
    (0.2, (0.4, -1.0), 2.0, 0.5, 0.2),                # ratio exactly 1: T_N = T_F
    (0.2, (0.4, -1.0), 5.0, 0.5, 0.2),                # ratio 2.5 > 1: capped at T_F
    (0.1, (2.0, 0.5), 1.5, 1.0, 0.75 * 0.2),          # ‖Δ‖∞ = 2, T_F = 0.2, ratio 0.75
    (0.1, (2.0, 0.5), 1.5, 0.5, 0.375 * 0.2),
])
def test_abbreviated_duration_eq44(g, q_trg, d_n_x, f_abbrv, expected_tn):
    """Eq. 44: T_N = min(1, F_abbrv·D_N/‖Δ‖∞)·T_F on hand-computed cases."""
    m = motion(g, (0.0, 0.0), q_trg, d_n_x=d_n_x, f_abbrv=f_abbrv)
    assert m.t_n == pytest.approx(expected_tn, rel=1e-12)
    assert m.t_n <= m.t_f
    # the stand-alone function, given T_F and ‖Δ‖∞ by hand (T_F = g·‖Δ‖∞, eq. 2), gives the same hand value
    max_step = max(abs(v) for v in q_trg)
    assert abbreviated_duration(g * max_step, d_n_x, max_step, f_abbrv) == pytest.approx(expected_tn, rel=1e-12)


@pytest.mark.parametrize("t_n, dt, n", [
    (0.2, 0.1, 2), (0.3, 0.1, 3), (0.7, 0.1, 7), (0.1, 0.005, 20), (0.06, 0.005, 12), (0.075, 0.005, 15),
    (0.21, 0.1, 3), (0.2 + 1e-6, 0.1, 3), (0.05, 0.1, 1), (0.1, 0.1, 1), (0.0, 0.1, 1), (1e-12, 0.1, 1),
    (0.6, 0.2, 3), (0.9, 0.3, 3),
])
def test_period_count_ceil_with_exact_multiples(t_n, dt, n):
    """⌈T_N/δt⌉, exact multiples not rounded up (0.2/0.1 → 2, not 3), never fewer than 1."""
    assert period_count(t_n, dt) == n


@settings(deadline=None)
@given(k=st.integers(1, 400), dt=st.sampled_from([0.005, 0.01, 0.02, 0.1, 0.05, 0.003]))
def test_period_count_exact_multiples_property(k, dt):
    """k·δt computed in floating point still counts as k periods; a bit more gives k+1."""
    assert period_count(k * dt, dt) == k
    assert period_count(sum([dt] * k), dt) == k  # accumulated sums, as a runtime would
    assert period_count(k * dt * (1 + 1e-6), dt) == k + 1


def test_motion_period_count_uses_t_n():
    m = motion(0.2, (0.0,), (1.0,), d_n_x=10.0, dt=0.1)  # T_N = T_F = 0.2
    assert m.t_n == pytest.approx(0.2) and m.n_periods == 2
    assert m.seconds == pytest.approx(0.2)
    m = motion(0.2, (0.0,), (1.0,), d_n_x=0.3, dt=0.005)  # T_N = 0.06
    assert m.n_periods == 12


def test_zero_distance_is_one_period_holding_q0():
    """q_trg = q0: T_F = 0, one period that holds q0, and no division by zero."""
    q0 = np.array([0.3, -0.2, 1.0])
    with warnings.catch_warnings(), np.errstate(all="raise"):
        warnings.simplefilter("error")
        m = BFTransMotion(0.2, q0, q0.copy(), 0.5, 1.0, 0.005)
        assert m.t_f == 0.0 and m.t_n == 0.0 and m.n_periods == 1
        np.testing.assert_array_equal(m.target(0, None), q0)
        np.testing.assert_array_equal(m.reference(0.0), q0)
        np.testing.assert_array_equal(m.target(3, None), q0)
        m0 = BFTransMotion(0.2, q0, q0.copy(), 0.0, 1.0, 0.005)  # D_N = 0 too
        assert m0.n_periods == 1
    out = m.target(0, None)
    out[0] = 99.0  # targets are copies: the motion's q0 is not aliased
    np.testing.assert_array_equal(m.target(0, None), q0)


@pytest.mark.parametrize("d_n_x, dt", [(10.0, 0.005), (0.3, 0.005), (0.3, 0.007), (10.0, 0.03), (0.05, 0.1)])
def test_target_samples(d_n_x, dt):
    """Period j commands q_D(min((j+1)δt, T_F)); the last command is at n·δt ∈ [T_N, T_N + δt)."""
    m = motion(0.2, (0.1, -0.3), (0.6, 0.7), d_n_x=d_n_x, dt=dt)
    for j in range(m.n_periods + 5):
        np.testing.assert_array_equal(m.target(j, np.zeros(5)), m.reference(min((j + 1) * dt, m.t_f)))
    last = m.n_periods * dt
    assert m.t_n - 1e-12 <= last < m.t_n + dt
    if m.n_periods * dt >= m.t_f:
        np.testing.assert_allclose(m.target(m.n_periods - 1, None), m.q_trg, atol=1e-15)


def test_motion_copies_its_start_state():
    """Open loop (Algorithm 1): the cubic is fixed at the start, whatever happens to the state vector."""
    q0, q_trg = np.array([0.0, 0.0]), np.array([1.0, 1.0])
    m = BFTransMotion(0.2, q0, q_trg, 1.0, 1.0, 0.01)
    q0[:] = 5.0
    np.testing.assert_array_equal(m.reference(0.0), [0.0, 0.0])
    np.testing.assert_array_equal(m.reference(m.t_f), [1.0, 1.0])


# ------------------------------------------------------------------------------ d_N

def iso_cov(K: int, d: int, sigma: float) -> np.ndarray:
    return np.tile(np.eye(d) * sigma**2, (K, 1, 1))


def test_nearest_distance_uses_the_max_norm():
    """Eq. 41: nearest neighbour in ‖·‖∞. Here the L2-nearest and ∞-nearest of unit 0 differ."""
    centers = np.array([[0.0, 0.0],
                        [1.0, 1.0],    # ∞-dist 1.0, L2 1.414
                        [1.2, 0.0]])   # ∞-dist 1.2, L2 1.2  (L2-nearest of unit 0)
    d_n = nearest_bf_distance(centers, iso_cov(3, 2, 0.01))
    np.testing.assert_allclose(d_n, [1.0, 1.0, 1.0], rtol=1e-15)  # unit 2: ∞-dist to unit 1 is 1.0
    l2 = np.linalg.norm(centers[1:] - centers[0], axis=1)
    assert np.argmin(l2) == 1  # sanity: the L2 choice would be 1.2


def test_nearest_distance_brute_force():
    rng = np.random.default_rng(3)
    centers = rng.uniform(-2, 2, (30, 3))
    d_n = nearest_bf_distance(centers, iso_cov(30, 3, 1e-3))
    for k in range(30):
        others = np.delete(centers, k, axis=0)
        assert d_n[k] == np.abs(others - centers[k]).max(axis=1).min()


def test_eigenvalue_floor():
    """Eq. 42: d_N = max(nearest, √λ_max(Σ^Q)); an isotropic σ above the spacing wins."""
    centers = np.array([[0.0], [0.5], [1.0]])
    np.testing.assert_allclose(nearest_bf_distance(centers, iso_cov(3, 1, 0.8)), [0.8, 0.8, 0.8], rtol=1e-14)
    np.testing.assert_allclose(nearest_bf_distance(centers, iso_cov(3, 1, 0.2)), [0.5, 0.5, 0.5], rtol=1e-14)
    # full covariance: the largest eigenvalue, not the largest diagonal entry
    rot = np.array([[np.cos(0.4), -np.sin(0.4)], [np.sin(0.4), np.cos(0.4)]])
    cov = rot @ np.diag([2.0**2, 0.1**2]) @ rot.T  # diagonal entries < 4
    assert cov.diagonal().max() < 3.9
    centers2 = np.array([[0.0, 0.0], [0.5, 0.0]])
    np.testing.assert_allclose(nearest_bf_distance(centers2, np.stack([cov, cov])), [2.0, 2.0], rtol=1e-12)
    # per unit floors
    covs = np.stack([np.eye(2) * 0.01, np.eye(2) * 1.0])
    np.testing.assert_allclose(nearest_bf_distance(centers2, covs), [0.5, 1.0], rtol=1e-14)


def test_dont_care_directions_are_ignored():
    """An eigen-direction with std > 500 (SkyAI's don't-care threshold) does not set the floor."""
    centers = np.array([[0.0, 0.0], [0.3, 0.0]])
    cov = np.diag([0.6**2, 1000.0**2])
    np.testing.assert_allclose(nearest_bf_distance(centers, np.stack([cov, cov])), [0.6, 0.6], rtol=1e-12)
    rot = np.array([[np.cos(1.0), -np.sin(1.0)], [np.sin(1.0), np.cos(1.0)]])
    rotated = rot @ cov @ rot.T  # the wide direction is not axis-aligned
    np.testing.assert_allclose(nearest_bf_distance(centers, np.stack([rotated, rotated])), [0.6, 0.6], rtol=1e-6)
    # just below the threshold it counts; another threshold can be given
    cov499 = np.diag([0.01, 499.0**2])
    np.testing.assert_allclose(nearest_bf_distance(centers, np.stack([cov499, cov499])), [499.0, 499.0], rtol=1e-12)
    np.testing.assert_allclose(nearest_bf_distance(centers, np.stack([cov499, cov499]), dont_care_std=100.0),
                               [0.3, 0.3], rtol=1e-12)
    # every direction don't-care: only the neighbour distance remains
    wide = np.eye(2) * 1e7
    np.testing.assert_allclose(nearest_bf_distance(centers, np.stack([wide, wide])), [0.3, 0.3], rtol=1e-15)


def test_single_bf_gets_the_floor():
    """One BF has no neighbour: d_N is √λ_max alone (and 0 if every direction is don't-care)."""
    np.testing.assert_allclose(nearest_bf_distance(np.array([[0.2, 0.3]]), np.diag([0.09, 0.25])[None]), [0.5])
    np.testing.assert_allclose(nearest_bf_distance(np.array([[0.2]]), np.array([[[1e6]]])), [0.0])


def test_abbreviation_distance_eq43():
    """D_N(x) = Σ_k d_N(k)·φ_k(x)."""
    d_n = np.array([0.5, 1.0, 2.0])
    phi = np.array([0.2, 0.5, 0.3])
    assert bftrans.abbreviation_distance(d_n, phi) == pytest.approx(0.1 + 0.5 + 0.6, rel=1e-15)


@settings(max_examples=50, deadline=None)  # the first call may compile a numba kernel
@given(g=st.floats(0.01, 2.0), d=st.floats(1e-3, 5.0), d_n_x=st.floats(0.0, 5.0), f=st.sampled_from([0.5, 1.0]),
       dt=st.sampled_from([0.005, 0.1]))
def test_duration_properties(g, d, d_n_x, f, dt):
    """0 ≤ T_N ≤ T_F; n_periods ≥ 1 and n·δt covers T_N by less than one period."""
    m = BFTransMotion(g, np.zeros(2), np.array([d, -0.5 * d]), d_n_x, f, dt)
    assert m.t_f == pytest.approx(g * d, rel=1e-15)
    assert 0.0 <= m.t_n <= m.t_f * (1 + 1e-15)
    assert m.t_n == pytest.approx(min(1.0, f * d_n_x / d) * m.t_f, rel=1e-12, abs=1e-300)
    assert m.n_periods >= 1
    assert m.n_periods * dt >= m.t_n - 1e-9 * dt
    assert m.n_periods == 1 or (m.n_periods - 1) * dt < m.t_n
    assert math.isfinite(m.seconds)
