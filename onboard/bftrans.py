"""BFTrans: the action converter of Sect. 4 (Algorithm 1, Appendix B).

An input action u = (g, q_trg) started at q0 = C_P(x_n) becomes a cubic reference
trajectory of duration T_F = g·‖q_trg − q0‖∞ (eq. 2), cut short to T_N (eq. 44) so that
the motion covers about one BF spacing. Every control period δt the runtime sends
q_D(t_a + δt) to the low-level controller (Algorithm 1 step 4).

Sampling convention: the action lasts n = ⌈T_N/δt⌉ periods (at least one) and period j
(0-based) commands q_D(min((j+1)·δt, T_F)). The last command is therefore q_D(n·δt), up to
one period *past* T_N (never past T_F); SkyAI's executor stops one period earlier.
"""
from __future__ import annotations

import math
import numpy as np

from onboard import kernels

# ⌈T/δt⌉ must not round 2.0000000000000004 up to 3.
_PERIOD_ROUNDING = 1e-9


def duration(g: float, distance: float) -> float:
    """T_F = g·‖q_trg − q0‖∞ (eq. 2), given the distance ‖q_trg − q0‖∞."""
    return g * distance


def nearest_bf_distance(centers_q: np.ndarray, cov_q: np.ndarray, dont_care_std: float = 500.0) -> np.ndarray:
    """d_N(k) of eq. 41–42 on the Q space.

    The nearest other centre in the max norm, floored by √λ_max(Σ_k^Q), where Σ_k^Q is the
    covariance's Q block (footnote 9: Ĉ_P Σ Ĉ_Pᵀ). Eigen-directions with a std above
    ``dont_care_std`` (SkyAI: 500) are "don't care" dimensions and are ignored.
    A single BF has no neighbour: its d_N is the floor alone.
    """
    centers_q = np.asarray(centers_q, dtype=np.float64)
    n_units = centers_q.shape[0]
    eig = np.linalg.eigvalsh(np.asarray(cov_q, dtype=np.float64))
    eig = np.where(np.sqrt(np.maximum(eig, 0.0)) > dont_care_std, 0.0, eig)
    floor = np.sqrt(np.maximum(eig.max(axis=1), 0.0))
    if n_units == 1:
        return floor
    nearest = np.empty(n_units)
    for k in range(n_units):  # row by row: K² memory would be 600² × N_D floats at once
        dist = np.max(np.abs(centers_q - centers_q[k]), axis=1)
        dist[k] = np.inf
        nearest[k] = dist.min()
    return np.maximum(nearest, floor)


def abbreviation_distance(d_n: np.ndarray, phi: np.ndarray) -> float:
    """D_N(x) = Σ_k d_N(k)·φ_k(x) (eq. 43), for a dense φ (the fast core fuses this)."""
    return float(np.dot(d_n, phi))


def abbreviated_duration(t_f: float, d_n_x: float, distance: float, f_abbrv: float) -> float:
    """T_N = min(1, F_abbrv·D_N/‖q_trg − q0‖∞)·T_F (eq. 44); 0 when q_trg = q0."""
    if distance == 0.0:
        return 0.0
    return min(1.0, f_abbrv * d_n_x / distance) * t_f


def period_count(t_n: float, dt: float) -> int:
    """⌈T_N/δt⌉, never fewer than one period."""
    return max(1, math.ceil(t_n / dt - _PERIOD_ROUNDING))


class BFTransMotion:
    """One BFTrans action, fixed at its start and then run open loop (Algorithm 1).

    The reference is the cubic of Appendix B (eq. 39–40) in closed form,
    q_D(t) = q_trg − Δ(1 − t/T_F)³ with Δ = q_trg − q0: q(0) = q0, q(T_F) = q_trg and zero
    velocity and acceleration at T_F; the initial velocity is 3Δ/T_F.
    """

    __slots__ = ("q0", "q_trg", "delta", "t_f", "t_n", "dt", "n_periods")
    reads_state = False  # open loop: the target does not depend on the state x

    def __init__(self, g: float, q0: np.ndarray, q_trg: np.ndarray, d_n_x: float, f_abbrv: float, dt: float) -> None:
        self.q0 = np.array(q0, dtype=np.float64)  # a copy: q0 may be a view of the caller's state
        self.q_trg = np.array(q_trg, dtype=np.float64)
        self.delta = self.q_trg - self.q0
        distance = kernels.max_abs_diff(self.q_trg, self.q0)
        self.t_f = duration(float(g), distance)
        self.t_n = abbreviated_duration(self.t_f, d_n_x, distance, f_abbrv)
        self.dt = dt
        self.n_periods = period_count(self.t_n, dt)

    def reference(self, t: float) -> np.ndarray:
        """q_D(t) for t ∈ [0, T_F]; the constant q0 when T_F = 0 (zero distance)."""
        if self.t_f <= 0.0:
            return self.q0.copy()
        return self.q_trg - self.delta * (1.0 - t / self.t_f) ** 3

    def target(self, period: int, x: np.ndarray | None = None) -> np.ndarray:
        """q_D for control period ``period`` (0-based): q_D(min((period+1)·δt, T_F))."""
        return self.reference(min((period + 1) * self.dt, self.t_f))

    @property
    def seconds(self) -> float:
        return self.n_periods * self.dt
