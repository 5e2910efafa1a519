"""The six action spaces behind one interface (Sect. 5 and 7.1.4, SPEC §2.3).

Every method turns a decision into an action vector u and u into a motion:

=========  ==============  ======================  ===============================
method     approximator    u                       motion
=========  ==============  ======================  ===============================
dcob       linear (NGnet)  (g_m, C_P(μ_k))         BFTrans, open-loop cubic
wf-dcob    wire-fitting    U_i = (g_i, q_i^trg)    BFTrans, open-loop cubic
grid3/5    linear (NGnet)  Δq on a grid (eq. 24)   q_D(t) = C_P(x(t)) + Δq for T_G
wf3/5      wire-fitting    U_i = Δq (continuous)   q_D(t) = C_P(x(t)) + u for T_WF
=========  ==============  ======================  ===============================

``table`` holds the fixed actions (linear methods) or the initial wires (wire-fitting);
the learner never needs to know which method it serves, and neither does a runtime.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from onboard import bftrans, kernels
from onboard.bfset import BFSet

METHODS = ("dcob", "wf-dcob", "grid3", "grid5", "wf3", "wf5")


class ActionConfigError(ValueError):
    """An action-space setting is invalid; the message names it."""


@dataclass(frozen=True)
class ActionConfig:
    """What defines an action space. Defaults are the paper's humanoid values.

    ``q_indices`` is C_P: the state components of the controlled joints (Q space).
    """

    method: str
    q_indices: tuple[int, ...]
    control_period: float
    intervals: tuple[float, ...] = (0.075, 0.1, 0.2)  # I, eq. 21
    interval_ranges: tuple[tuple[float, float], ...] = ((0.05, 0.1), (0.1, 0.2), (0.2, 0.3))  # I_R, eq. 23
    f_abbrv: float = 1.0  # eq. 22
    dont_care_std: float = 500.0  # SkyAI: eigen-directions wider than this are ignored in d_N
    grid_step: float = math.pi / 12  # Δφ, eq. 24
    grid_duration: float = 0.1  # T_G = T_WF
    wf_smoothing: float = 1e-3  # C, eq. 36
    wf_eps: float = 1e-4  # ε (SkyAI)
    wf_grad_clip: float = 1.0  # SkyAI's gradient-norm clip

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ActionConfigError(f"method: unknown method {self.method!r}; choose one of {', '.join(METHODS)}")
        object.__setattr__(self, "q_indices", tuple(int(i) for i in self.q_indices))
        object.__setattr__(self, "intervals", tuple(float(g) for g in self.intervals))
        object.__setattr__(self, "interval_ranges", tuple((float(a), float(b)) for a, b in self.interval_ranges))
        if not self.q_indices:
            raise ActionConfigError("q_indices: at least one controlled joint is needed")
        if len(set(self.q_indices)) != len(self.q_indices):
            raise ActionConfigError(f"q_indices: each controlled joint once, got {self.q_indices}")
        if not 0 < self.control_period < math.inf:
            raise ActionConfigError(f"control_period: must be > 0 s, got {self.control_period}")
        if not self.intervals or not all(math.isfinite(g) and g > 0 for g in self.intervals):
            raise ActionConfigError(f"intervals: need finite positive interval factors, got {self.intervals}")
        if not self.interval_ranges or any(not (0 < lo <= hi < math.inf) for lo, hi in self.interval_ranges):
            raise ActionConfigError(f"interval_ranges: need 0 < low <= high for each range, got {self.interval_ranges}")
        for name in ("f_abbrv", "grid_step", "grid_duration", "wf_eps", "wf_grad_clip", "dont_care_std"):
            if not 0 < getattr(self, name) < math.inf:
                raise ActionConfigError(f"{name}: must be finite and > 0, got {getattr(self, name)}")
        if not 0 <= self.wf_smoothing < math.inf:
            raise ActionConfigError(f"wf_smoothing: must be finite and >= 0, got {self.wf_smoothing}")

    @property
    def uses_wires(self) -> bool:
        return self.method.startswith("wf")

    @property
    def grid_size(self) -> int:
        return int(self.method[-1])


class Motion(Protocol):
    """What a runtime executes: ``n_periods`` control periods, each sending ``target``."""

    n_periods: int
    reads_state: bool  # whether target() uses x (a simulator may then skip building x every period)

    def target(self, period: int, x: np.ndarray) -> np.ndarray: ...


class DisplacementMotion:
    """Grid and wire-fitting-grid actions: the target moves with the robot (eq. 25, 27)."""

    __slots__ = ("delta", "q_select", "n_periods", "dt")
    reads_state = True  # the target follows the present state x

    def __init__(self, delta: np.ndarray, q_select: slice | np.ndarray, n_periods: int, dt: float) -> None:
        self.delta, self.q_select, self.n_periods, self.dt = delta, q_select, n_periods, dt

    def target(self, period: int, x: np.ndarray) -> np.ndarray:
        return x[self.q_select] + self.delta

    @property
    def seconds(self) -> float:
        return self.n_periods * self.dt


@dataclass(eq=False)
class ActionSpace:
    """An action space built from an :class:`ActionConfig` and a BF set."""

    config: ActionConfig
    table: np.ndarray  # (A, dim_u): fixed actions, or the initial wires
    d_n: np.ndarray  # d_N(k) per BF (eq. 42); used by BFTrans methods
    wire_bf: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # k_i^dcob per wire
    wire_g_low: np.ndarray = field(default_factory=lambda: np.zeros(0))
    wire_g_high: np.ndarray = field(default_factory=lambda: np.zeros(0))
    wire_anchor: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))

    @property
    def method(self) -> str:
        return self.config.method

    @property
    def n_actions(self) -> int:
        """|A| for linear methods, |W| for wire-fitting."""
        return self.table.shape[0]

    @property
    def uses_wires(self) -> bool:
        return self.config.uses_wires

    @property
    def uses_bftrans(self) -> bool:
        return self.config.method in ("dcob", "wf-dcob")

    def project(self, wires: np.ndarray) -> None:
        """Apply the WF-DCOB constraints of Appendix C in place (WF3/WF5: unconstrained)."""
        if self.config.method == "wf-dcob":
            kernels.project_dcob_wires(wires, self.wire_g_low, self.wire_g_high, self.wire_anchor, self.d_n[self.wire_bf])

    def motion(self, u: np.ndarray, x: np.ndarray, d_n_x: float) -> Motion:
        """The motion of action vector ``u`` started at state ``x``; D_N(x) (eq. 43) is
        computed with the features by the core."""
        cfg = self.config
        if self._bftrans:
            return bftrans.BFTransMotion(u[0], x[self._q_select], u[1:], d_n_x, cfg.f_abbrv, cfg.control_period)
        return DisplacementMotion(u, self._q_select, self._grid_periods, cfg.control_period)

    def __post_init__(self) -> None:
        q = self.config.q_indices
        # consecutive joints (the usual layout) are read with a slice: no fancy-index copy per action
        consecutive = list(q) == list(range(q[0], q[0] + len(q)))
        self._q_select = slice(q[0], q[0] + len(q)) if consecutive else np.asarray(q, dtype=np.int64)
        self._bftrans = self.uses_bftrans
        self._grid_periods = bftrans.period_count(self.config.grid_duration, self.config.control_period)


def build_action_space(config: ActionConfig, bfset: BFSet) -> ActionSpace:
    """Build any of the six methods; DCOB and WF-DCOB need every controlled joint spanned."""
    positions = bfset.subspace_positions(config.q_indices, "q_indices (C_P)") if config.method in ("dcob", "wf-dcob") else None
    if positions is None:
        d_n = np.zeros(bfset.n_units)
    else:
        centers_q = bfset.centers[:, positions]
        cov_q = bfset.full_covariances[:, positions][:, :, positions]
        d_n = bftrans.nearest_bf_distance(centers_q, cov_q, config.dont_care_std)
    if config.method == "dcob":
        # a = k·|I| + m  →  u = (g_m, C_P(μ_k))
        g = np.tile(np.asarray(config.intervals), bfset.n_units)
        targets = np.repeat(centers_q, len(config.intervals), axis=0)
        return ActionSpace(config, np.column_stack([g, targets]), d_n)
    if config.method == "wf-dcob":
        ranges = np.asarray(config.interval_ranges)
        n_ranges = len(ranges)
        wire_bf = np.repeat(np.arange(bfset.n_units, dtype=np.int64), n_ranges)
        g_low = np.tile(ranges[:, 0], bfset.n_units)
        g_high = np.tile(ranges[:, 1], bfset.n_units)
        anchor = np.ascontiguousarray(centers_q[wire_bf])
        table = np.column_stack([0.5 * (g_low + g_high), anchor])  # eq. 45
        return ActionSpace(config, table, d_n, wire_bf, g_low, g_high, anchor)
    n = config.grid_size
    steps = (np.arange(n) - (n - 1) / 2) * config.grid_step
    table = np.array(list(itertools.product(steps, repeat=len(config.q_indices))), dtype=np.float64)
    return ActionSpace(config, table, d_n)
