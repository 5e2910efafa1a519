"""All numba kernels of the agent core, on plain contiguous float64/int64 arrays.

Every kernel is compiled with ``cache=True``; :func:`warm_up` compiles them with the exact
argument types the agent uses, so nothing compiles once a robot is armed. The plain numpy
twin of this maths is :mod:`onboard.reference`; tests hold the two to 1e-9.

Layouts: the parameter matrix ``theta`` and the trace ``z`` are (K, A): one row per basis
function, one column per action (DCOB, Grid) or wire (wire-fitting), so Q = φᵀθ is a sum
of contiguous rows over the few non-zero features. The trace keeps, per row, the list of
its non-zero entries (see :func:`trace_update`); every other entry is exactly zero.
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numba import njit

# Clamps that keep the log-domain NGnet finite for any finite state (SPEC §2.1).
_DIFF_CLAMP = 1e100
_WHITENED_CLAMP = 1e150


@njit(cache=True)
def _clamp(value, bound):
    if value > bound:
        return bound
    if value < -bound:
        return -bound
    return value


@njit(cache=True)
def ngnet_features(x, state_idx, centers, inv_std, whitening, log_norm, log_threshold, logits, scratch, out_idx, out_val):
    """Sparse NGnet features φ(x) (eq. 1) in the log domain; returns the number kept.

    l_k = log_norm_k − ½·maha_k; features with l_k − max(l) < log_threshold are dropped and
    the rest renormalised (log_threshold = −inf keeps all: the exact dense mode). The
    largest feature is always kept, so φ is never all-zero.
    """
    n_units, dim = centers.shape
    full = whitening.shape[0] > 0
    best = -np.inf
    for k in range(n_units):
        maha = 0.0
        if full:
            for j in range(dim):
                scratch[j] = _clamp(x[state_idx[j]] - centers[k, j], _DIFF_CLAMP)
            for i in range(dim):
                s = 0.0
                for j in range(i + 1):
                    s += whitening[k, i, j] * scratch[j]
                s = _clamp(s, _WHITENED_CLAMP)
                maha += s * s
        else:
            for j in range(dim):
                z = _clamp(_clamp(x[state_idx[j]] - centers[k, j], _DIFF_CLAMP) * inv_std[k, j], _WHITENED_CLAMP)
                maha += z * z
        logit = log_norm[k] - 0.5 * maha
        logits[k] = logit
        if logit > best:
            best = logit
    nnz = 0
    total = 0.0
    for k in range(n_units):
        shifted = logits[k] - best
        if shifted >= log_threshold:
            e = np.exp(shifted)
            out_idx[nnz] = k
            out_val[nnz] = e
            total += e
            nnz += 1
    for i in range(nnz):
        out_val[i] /= total
    return nnz


@njit(cache=True)
def linear_values(theta, phi_idx, phi_val, nnz, out):
    """out[a] = Σ_k θ[k, a] φ_k over the kept features."""
    out[:] = 0.0
    n_actions = theta.shape[1]
    for i in range(nnz):
        k = phi_idx[i]
        v = phi_val[i]
        for a in range(n_actions):
            out[a] += v * theta[k, a]


@njit(cache=True)
def boltzmann_select(values, tau, u, scratch):
    """Sample from π(a) ∝ exp((Q_a − max Q)/τ) with the uniform draw u ∈ [0, 1).

    τ = 0 is greedy with ties broken by u; a tiny τ > 0 converges to the same thing.
    """
    n = values.shape[0]
    best = values[0]
    for a in range(1, n):
        if values[a] > best:
            best = values[a]
    if tau > 0.0:
        total = 0.0
        for a in range(n):
            p = np.exp((values[a] - best) / tau)
            scratch[a] = p
            total += p
        target = u * total
        acc = 0.0
        last = 0
        for a in range(n):
            if scratch[a] > 0.0:
                acc += scratch[a]
                last = a
                if acc > target:
                    return a
        return last  # u·total rounded up to the full sum
    ties = 0
    for a in range(n):
        if values[a] == best:
            ties += 1
    pick = min(int(u * ties), ties - 1)
    for a in range(n):
        if values[a] == best:
            if pick == 0:
                return a
            pick -= 1
    return n - 1


@njit(cache=True)
def observe(x, state_idx, centers, inv_std, whitening, log_norm, log_threshold, logits, scratch, phi_idx, phi_val,
            theta, d_n, values, select, tau, u):
    """φ(x), the values of every action at x, max Q, D_N(x) (eq. 43) and, if ``select``,
    the Boltzmann choice with the uniform draw u, in one call.

    Returns (nnz, max_a Q(x, a), D_N(x), chosen index or −1).
    """
    nnz = ngnet_features(x, state_idx, centers, inv_std, whitening, log_norm, log_threshold, logits, scratch,
                         phi_idx, phi_val)
    linear_values(theta, phi_idx, phi_val, nnz, values)
    q_max = values[0]
    for a in range(1, values.shape[0]):
        if values[a] > q_max:
            q_max = values[a]
    d_n_x = 0.0
    for i in range(nnz):
        d_n_x += d_n[phi_idx[i]] * phi_val[i]
    index = boltzmann_select(values, tau, u, scratch) if select else -1
    return nnz, q_max, d_n_x, index


@njit(cache=True)
def _add_row(k, rows, row_pos, n_rows):
    row_pos[k] = n_rows[0]
    rows[n_rows[0]] = k
    n_rows[0] += 1


@njit(cache=True)
def _remove_row(k, rows, row_pos, n_rows):
    pos = row_pos[k]
    last = rows[n_rows[0] - 1]
    rows[pos] = last
    row_pos[last] = pos
    row_pos[k] = -1
    n_rows[0] -= 1


@njit(cache=True)
def _remove_entry(k, j, row_vals, row_cols, entry_slot, row_len):
    """Drop entry j of row k: the row's last entry takes its place."""
    a = row_cols[k, j]
    last = row_len[k] - 1
    moved = row_cols[k, last]
    row_cols[k, j] = moved
    row_vals[k, j] = row_vals[k, last]
    entry_slot[k, moved] = j
    entry_slot[k, a] = -1
    row_len[k] = last


# A trace scale below this is folded into the stored entries (keeps them far from overflow).
_SCALE_FLOOR = 1e-100


@njit(cache=True)
def trace_update(theta, row_vals, scale, row_cols, entry_slot, row_len, rows, row_pos, n_rows, order,
                 phi_idx, phi_val, nnz, grad_idx, grad_val, n_grad,
                 alpha_delta, alpha_delta_prime, decay, cap, cutoff):
    """Peng's Q(λ) step on θ with the gradient g = φ ⊗ c (SPEC §2.4).

    θ ← θ + αδ·z + αδ'·g; z ← decay·(z + g); z ← min(z, cap). DCOB/Grid pass the one-hot
    c of the taken action; wire-fitting passes dQ/dq_j for every wire.

    The trace is sparse: row k (a BF) holds its non-zero entries z[k, row_cols[k, j]] =
    scale[0]·row_vals[k, j] for j < row_len[k] (``entry_slot`` maps (k, a) to j, −1 if
    absent), and ``rows[:n_rows[0]]`` lists the rows that have any. Values are contiguous per
    row, and one global scale makes decaying the trace a single multiply. Entries of the trace, and of the gradient, below ``cutoff`` are dropped
    (cutoff 0 keeps everything: exact, as the dense reference).
    """
    # θ uses the old z; entries whose decayed value falls below the cutoff leave the trace.
    step = alpha_delta * scale[0]
    scale[0] *= decay
    drop_below = cutoff / scale[0] if scale[0] > 0.0 else np.inf
    i = n_rows[0] - 1
    while i >= 0:  # backwards, so removals swap in entries and rows already visited
        k = rows[i]
        j = row_len[k] - 1
        while j >= 0:
            t = row_vals[k, j]
            theta[k, row_cols[k, j]] += step * t
            if abs(t) < drop_below:
                _remove_entry(k, j, row_vals, row_cols, entry_slot, row_len)
            j -= 1
        if row_len[k] == 0:
            _remove_row(k, rows, row_pos, n_rows)
        i -= 1
    if scale[0] < _SCALE_FLOOR:
        _fold_scale(row_vals, scale, row_len, rows, n_rows)
    # z ← decay·(old z) + decay·g, capped; in stored units the increment is decay·g/scale.
    if n_grad > 1:  # largest |c| first, so each row stops at its first negligible entry
        order[:n_grad] = np.argsort(-np.abs(grad_val[:n_grad]))
    else:
        order[0] = 0
    inv_scale = 1.0 / scale[0]
    cap_stored = cap * inv_scale
    for i in range(nnz):
        p = phi_val[i]
        if p == 0.0:
            continue
        k = phi_idx[i]
        smallest = cutoff / p
        for m in range(n_grad):
            c = grad_val[order[m]]
            if c == 0.0 or abs(c) < smallest:
                break
            a = grad_idx[order[m]]
            g = p * c
            theta[k, a] += alpha_delta_prime * g
            j = entry_slot[k, a]
            if j < 0:
                if row_len[k] == 0:
                    _add_row(k, rows, row_pos, n_rows)
                j = row_len[k]
                entry_slot[k, a] = j
                row_cols[k, j] = a
                row_vals[k, j] = 0.0
                row_len[k] += 1
            row_vals[k, j] = min(row_vals[k, j] + decay * g * inv_scale, cap_stored)


@njit(cache=True)
def _fold_scale(row_vals, scale, row_len, rows, n_rows):
    s = scale[0]
    for i in range(n_rows[0]):
        k = rows[i]
        for j in range(row_len[k]):
            row_vals[k, j] *= s
    scale[0] = 1.0


@njit(cache=True)
def linear_step(x, state_idx, centers, inv_std, whitening, log_norm, log_threshold, logits, scratch, phi_idx, phi_val,
                theta, d_n, values, tau, u,
                row_vals, scale, row_cols, entry_slot, row_len, rows, row_pos, n_rows, order,
                prev_phi_idx, prev_phi_val, prev_nnz, grad_idx, grad_val, prev_q_taken, prev_q_max,
                reward, gamma, alpha, decay, cap, cutoff):
    """One DCOB/Grid decision in one call: ``observe`` (values and choice with the θ of
    before the update, as Sect. 2.1 requires), then the Q(λ) update of the previous action
    with V' = max_a Q(x', a). Returns what ``observe`` returns."""
    nnz, q_max, d_n_x, index = observe(x, state_idx, centers, inv_std, whitening, log_norm, log_threshold, logits,
                                       scratch, phi_idx, phi_val, theta, d_n, values, True, tau, u)
    target = reward + gamma * q_max
    trace_update(theta, row_vals, scale, row_cols, entry_slot, row_len, rows, row_pos, n_rows, order, prev_phi_idx,
                 prev_phi_val, prev_nnz, grad_idx, grad_val, grad_idx.shape[0], alpha * (target - prev_q_max),
                 alpha * (target - prev_q_taken), decay, cap, cutoff)
    return nnz, q_max, d_n_x, index


@njit(cache=True)
def trace_clear(row_vals, scale, row_cols, entry_slot, row_len, rows, row_pos, n_rows):
    """Empty the trace at an episode start (only the stored entries are touched)."""
    for i in range(n_rows[0]):
        k = rows[i]
        for j in range(row_len[k]):
            entry_slot[k, row_cols[k, j]] = -1
        row_len[k] = 0
        row_pos[k] = -1
    n_rows[0] = 0
    scale[0] = 1.0


@njit(cache=True)
def max_abs_diff(a, b):
    """‖a − b‖∞ without temporaries (BFTrans distances, footnote 1)."""
    out = 0.0
    for i in range(a.shape[0]):
        d = abs(a[i] - b[i])
        if d > out:
            out = d
    return out


@njit(cache=True)
def wire_fitting(q, wires, u, smoothing, eps, weights, grad_q, grad_wires):
    """Wire-fitting Q(x, u) (Appendix A, eq. 35–36, ε kept finite) and its exact gradient.

    D_i = ‖u − U_i‖² + C(max_j q_j − q_i) + ε, w_i = 1/D_i, Q = Σw_i q_i / Σw_i.
    Writes dQ/dq_i to ``grad_q`` (including the path through max_j q_j) and dQ/dU_i to
    ``grad_wires``; returns Q. dQ/dθ_i = grad_q[i]·φ(x).
    """
    n_wires, dim = wires.shape
    best = 0
    for i in range(1, n_wires):
        if q[i] > q[best]:
            best = i
    q_max = q[best]
    w_sum = 0.0
    wq_sum = 0.0
    for i in range(n_wires):
        d = 0.0
        for m in range(dim):
            diff = u[m] - wires[i, m]
            d += diff * diff
        w = 1.0 / (d + smoothing * (q_max - q[i]) + eps)
        weights[i] = w
        w_sum += w
        wq_sum += w * q[i]
    value = wq_sum / w_sum
    through_max = 0.0
    for i in range(n_wires):
        w = weights[i]
        spread = w * w * (q[i] - value) / w_sum
        grad_q[i] = w / w_sum + smoothing * spread
        through_max += spread
        for m in range(dim):
            grad_wires[i, m] = 2.0 * spread * (u[m] - wires[i, m])
    grad_q[best] -= smoothing * through_max
    return value


@njit(cache=True)
def clip_wire_gradient(phi_val, nnz, grad_q, grad_wires, max_norm):
    """Scale the whole gradient (θ part φ⊗c and U part) to norm ≤ max_norm (SkyAI: 1)."""
    phi_sq = 0.0
    for i in range(nnz):
        phi_sq += phi_val[i] * phi_val[i]
    c_sq = 0.0
    for i in range(grad_q.shape[0]):
        c_sq += grad_q[i] * grad_q[i]
    u_sq = 0.0
    for i in range(grad_wires.shape[0]):
        for m in range(grad_wires.shape[1]):
            u_sq += grad_wires[i, m] * grad_wires[i, m]
    norm = np.sqrt(phi_sq * c_sq + u_sq)
    if norm > max_norm:
        scale = max_norm / norm
        grad_q *= scale
        grad_wires *= scale


@njit(cache=True)
def wire_param_update(wires, wire_trace, grad_wires, alpha_delta, alpha_delta_prime, decay):
    """U ← U + αδ·z_U + αδ'·g_U; z_U ← decay·(z_U + g_U) (no replacing cap on U)."""
    for i in range(wires.shape[0]):
        for m in range(wires.shape[1]):
            wires[i, m] += alpha_delta * wire_trace[i, m] + alpha_delta_prime * grad_wires[i, m]
            wire_trace[i, m] = decay * (wire_trace[i, m] + grad_wires[i, m])


@njit(cache=True)
def project_dcob_wires(wires, g_low, g_high, anchors, radius):
    """Appendix C: clip g_i into its range; pull q_i^trg back onto the max-norm sphere
    of radius d_N(k) around C_P(μ_k) (eq. 46–47)."""
    n_wires, dim = wires.shape
    for i in range(n_wires):
        if wires[i, 0] < g_low[i]:
            wires[i, 0] = g_low[i]
        elif wires[i, 0] > g_high[i]:
            wires[i, 0] = g_high[i]
        norm = 0.0
        for m in range(1, dim):
            d = abs(wires[i, m] - anchors[i, m - 1])
            if d > norm:
                norm = d
        if norm > radius[i]:
            scale = radius[i] / norm
            for m in range(1, dim):
                wires[i, m] = anchors[i, m - 1] + scale * (wires[i, m] - anchors[i, m - 1])


def new_trace(n_units: int, n_actions: int) -> tuple[np.ndarray, ...]:
    """An empty sparse trace: (row_vals, scale, row_cols, entry_slot, row_len, rows, row_pos, n_rows, order),
    the argument order of :func:`trace_update`; every page is written now (no page faults later)."""
    return (np.full((n_units, n_actions), 0.0), np.ones(1), np.full((n_units, n_actions), 0, dtype=np.int32),
            np.full((n_units, n_actions), -1, dtype=np.int32), np.full(n_units, 0, dtype=np.int64),
            np.full(n_units, 0, dtype=np.int64), np.full(n_units, -1, dtype=np.int64), np.full(1, 0, dtype=np.int64),
            np.full(n_actions, 0, dtype=np.int64))


COMPILING_NOTE = "compiling the agent's kernels (first run only, about 15 s)"


def warm_up(announce: Callable[[str], None] | None = None) -> None:
    """Compile (or load from numba's cache) every kernel with the agent's exact argument types.

    Loading from the cache takes about a second; compiling, on a fresh install, about 15 s.
    ``announce`` (e.g. ``print``) is given :data:`COMPILING_NOTE` when this call has to compile
    the first kernel (a new miss in numba's ``stats.cache_misses``), so only a real compile is
    announced, once per process."""
    K, D, A, dim_u = 3, 2, 4, 3
    f8 = np.float64
    x = np.zeros(D)
    idx = np.arange(D, dtype=np.int64)
    centers = np.zeros((K, D))
    phi_idx = np.zeros(K, dtype=np.int64)
    phi_val = np.zeros(K)
    scratch = np.zeros(max(K, A, D))
    for inv_std, whitening in ((np.ones((K, D)), np.zeros((0, 0, 0))), (np.zeros((0, 0)), np.ones((K, D, D)))):
        misses = sum(ngnet_features.stats.cache_misses.values())
        nnz = ngnet_features(x, idx, centers, inv_std, whitening, np.zeros(K), f8(-np.inf), np.zeros(K), scratch, phi_idx, phi_val)
        if announce is not None and sum(ngnet_features.stats.cache_misses.values()) > misses:
            announce(COMPILING_NOTE)
            announce = None
    theta = np.zeros((K, A))
    values = np.zeros(A)
    for select in (True, False):
        nnz, _, _, _ = observe(x, idx, centers, np.ones((K, D)), np.zeros((0, 0, 0)), np.zeros(K), f8(-np.inf),
                               np.zeros(K), scratch, phi_idx, phi_val, theta, np.zeros(K), values, select, f8(0.5), f8(0.3))
    boltzmann_select(values, f8(0.5), f8(0.3), np.zeros(A))
    boltzmann_select(values, f8(0.0), f8(0.3), np.zeros(A))
    trace = new_trace(K, A)
    grad_idx = np.arange(A, dtype=np.int64)
    grad_val = np.ones(A)
    for n_grad in (1, A):
        trace_update(theta, *trace, phi_idx, phi_val, nnz, grad_idx, grad_val, n_grad, f8(0.1), f8(0.1), f8(0.81),
                     f8(1.0), f8(1e-6))
    linear_step(x, idx, centers, np.ones((K, D)), np.zeros((0, 0, 0)), np.zeros(K), f8(-np.inf), np.zeros(K), scratch,
                phi_idx, phi_val, theta, np.zeros(K), values, f8(0.5), f8(0.3), *trace, phi_idx.copy(),
                phi_val.copy(), nnz, grad_idx[:1].copy(), grad_val[:1].copy(), f8(0.0), f8(0.0), f8(0.1), f8(0.9),
                f8(0.3), f8(0.81), f8(1.0), f8(1e-6))
    trace_clear(*trace[:-1])
    wires = np.ones((A, dim_u))
    grad_wires = np.zeros((A, dim_u))
    wire_fitting(values, wires, np.zeros(dim_u), f8(1e-3), f8(1e-4), np.zeros(A), grad_val, grad_wires)
    clip_wire_gradient(phi_val, nnz, grad_val, grad_wires, f8(1.0))
    max_abs_diff(x, x)
    wire_param_update(wires, np.zeros((A, dim_u)), grad_wires, f8(0.1), f8(0.1), f8(0.81))
    project_dcob_wires(wires, np.zeros(A), np.ones(A), np.zeros((A, dim_u - 1)), np.ones(A))
