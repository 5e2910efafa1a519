"""Dynamics-based BF allocation (Sect. 6.3, eq. 7; SPEC §5): batch EM for the NGnet.

The model (eq. 7) is v = Σ_k (A_k [x; ũ] + b_k) φ_k(x), fitted as in Sato & Ishii (2000)
on the joint density of input and output. Write z = [x; ũ] (P = D + n_u components) and
y = v (Dy components). Unit k has a prior weight π_k, an input Gaussian over x only, a
linear map W_k = [A_k, b_k] (Dy × (P + 1), acting on [x; ũ; 1]) and an isotropic output
variance σ_k²:

    p(x, y, k) = π_k · N(x; μ_k, Σ_k) · N(y; A_k z + b_k, σ_k² 1).

Its conditional mean E[y | x, ũ] is eq. 7 with φ_k(x) ∝ π_k N(x; μ_k, Σ_k). The RL keeps
only {μ_k, Σ_k} (eq. 1 has no π). Sato & Ishii's own joint density uses the uniform prior
1/M; ``EMConfig(priors="uniform")`` gives that, the default learns π_k.

One EM iteration (:func:`fit_em`; the hot loops are numba kernels in
:mod:`offline.kernels`, the plain numpy twin is :mod:`offline.em_reference`):

- E-step: l_nk = log p(x_n, y_n, k), posteriors r_nk = exp(l_nk − logsumexp_k l_nk) and the
  log-likelihood Σ_n logsumexp_k l_nk, all in the log domain (never NaN for finite data).
- M-step, per unit with N_k = Σ_n r_nk: π_k = N_k/N; μ_k and Σ_k the weighted mean and
  covariance of x, eigenvalues clipped to [cov_floor, cov_ceiling]; [A_k, b_k] by weighted
  ridge least squares on the centred inputs (the intercept is not penalised):
  A_kᵀ = (C_zz + λ1)⁻¹ C_zy, b_k = ȳ_k − A_k z̄_k; σ_k² = (SSR_k + λ‖A_k‖²)/(Dy N_k),
  floored at var_floor. With λ > 0 this is MAP-EM with the conjugate prior
  A_k ~ N(0, σ_k²/λ): the penalised objective ``objective`` = loglik − Σ_k λ‖A_k‖²/(2σ_k²)
  cannot decrease between iterations without a unit event (clipping the eigenvalues and
  flooring σ² are the exact constrained maximisers, so they keep that guarantee); the plain
  ``loglik`` can dip by at most the change of the tiny penalty. λ = 0 is plain ML-EM.
- Unit deletion (before the M-step): a unit whose N_k < ``delete_below`` (SkyAI: 1e-100)
  or N_k < ``min_count`` (default D + 1, the fewest samples a full D × D covariance can be
  estimated from; 0 disables) is removed, and the E-step is redone without it. The unit
  with the largest N_k is never removed.
- Unit division (after the M-step): each unit with σ_k² > ``divide_above`` (SkyAI: 1, in
  the units of v²) splits with probability ``divide_prob`` (SkyAI: 0.1; one draw per
  candidate from the seeded generator) as long as there are fewer than ``max_units``
  units: with λ, v the largest eigenvalue/eigenvector of Σ_k (in the data's own units),
  the children sit at μ_k ± ½√λ·v, their covariance is Σ_k − ¾λ·vvᵀ (the variance along v
  quartered), σ² is halved, W is copied and π is split equally. The "+" child keeps
  index k, the "−" child is appended.

Events are recorded with the iteration whose E-step preceded them, so loglik[t + 1] ≥
loglik[t] (objective, exactly) whenever no event carries iteration t. The run stops when
the mean log-likelihood per sample changes by less than ``tol`` after an event-free
iteration with no division pending (a unit above the threshold that the coin did not
split yet), or after ``max_iter`` M-steps; the last loglik entry belongs to the returned
parameters.

Choices (all documented in :class:`EMConfig`):
- Internally every component of z is centred and divided by its standard deviation (1 for
  a constant component) and y by one common scale (the RMS of its standard deviations, so
  the isotropic σ² stays isotropic). This is an exact reparametrisation of the model;
  ``cov_floor``/``cov_ceiling``, ``var_floor`` and ``ridge`` act in these standardised
  units, i.e. relative to the data scale. Everything returned is in the data's units.
- Initialisation: centres by k-means++ seeding (D² sampling) on the standardised x, or
  ``init="random"`` (distinct random samples); every Σ_k = s · cov(x) with
  s = K^(−2/D) (``init_scale``), W_k the global ridge regression, σ_k² its residual
  variance, π_k = 1/K. A given ``init`` (mu, cov, and optionally pi, W, sigma2) overrides it.
- The M-step kernels skip posteriors ≤ ``skip_below`` (default 1e-15); a unit whose skipped
  mass exceeds 1e-12 of its N_k is recomputed over every sample, so the statistics are
  exact to ~1e-12 relative.
- Cholesky factors of Σ_k are computed with a jitter fallback (1e-12 · tr Σ/D, growing ×10).
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from offline import kernels
from offline.alloc.motion_data import data_digest
from onboard.bfset import BFSet

_LOG_2PI = math.log(2.0 * math.pi)
_REDO_DENSE = 1e-12  # skipped responsibility mass (relative to N_k) above which a unit is recomputed densely


@dataclass(frozen=True)
class EMConfig:
    """Settings of :func:`fit_em` (SkyAI's values where it has one)."""

    max_iter: int = 100            # most M-steps
    tol: float = 1e-6              # stop when |Δ loglik| / N < tol (nats per sample)
    priors: str = "learned"        # "learned" π_k = N_k/N, or "uniform" π_k = 1/K (Sato & Ishii)
    ridge: float = 1e-6            # λ on A_k, standardised units (prior std of A_k = σ_k/√λ)
    cov_floor: float = 1e-12       # eigenvalue clip of Σ_k, standardised units (SPEC: [1e-12, 1e12])
    cov_ceiling: float = 1e12
    var_floor: float = 1e-12       # floor of σ_k², standardised units of v
    delete_below: float = 1e-100   # SkyAI: delete a unit whose N_k < 1e-100
    min_count: float | None = None  # delete if N_k < min_count; None → D + 1; 0 disables
    divide_above: float = 1.0      # SkyAI: divide if σ_k² > 1 (units of v²); inf disables
    divide_prob: float = 0.1       # SkyAI: probability per candidate and iteration
    max_units: int | None = None   # no division beyond this; None → 2 × the initial number
    init: str = "kmeans++"         # "kmeans++" or "random" (ignored when init= is given)
    init_scale: float | None = None  # initial Σ_k = init_scale · cov(x); None → K^(−2/D)
    skip_below: float = 1e-15      # M-step kernels skip r_nk ≤ this (see the module doc)
    block: int = 128               # samples per E-step block (SIMD inner loops, parallel blocks)

    def __post_init__(self) -> None:
        if self.priors not in ("learned", "uniform"):
            raise ValueError(f"priors: {self.priors!r}; use 'learned' or 'uniform'")
        if self.init not in ("kmeans++", "random"):
            raise ValueError(f"init: {self.init!r}; use 'kmeans++' or 'random'")
        if self.max_iter < 0 or self.block < 1:
            raise ValueError("max_iter must be >= 0 and block >= 1")
        if not (0.0 < self.cov_floor < self.cov_ceiling) or self.var_floor <= 0.0:
            raise ValueError("need 0 < cov_floor < cov_ceiling and var_floor > 0")
        if self.ridge < 0.0 or self.tol < 0.0 or self.skip_below < 0.0:
            raise ValueError("ridge, tol and skip_below must be >= 0")
        if not 0.0 <= self.divide_prob <= 1.0:
            raise ValueError(f"divide_prob: must lie in [0, 1], got {self.divide_prob}")


# ------------------------------------------------------------------------------ internals

@dataclass
class _Data:
    """Standardised data: z = [x; u] (N, P) and y (N, Dy), also transposed for the E-step."""

    z: np.ndarray
    y: np.ndarray
    zt: np.ndarray
    yt: np.ndarray
    dim_x: int


@dataclass(frozen=True)
class _Scaling:
    mz: np.ndarray
    sz: np.ndarray
    my: np.ndarray
    sy: float
    dim_x: int

    def log_jacobian(self, n: int) -> float:
        """log-likelihood(standardised) − log-likelihood(original) for n samples."""
        return n * (float(np.log(self.sz[: self.dim_x]).sum()) + self.my.shape[0] * math.log(self.sy))


@dataclass
class _Units:
    """Parameters in standardised units: A acts on z, b is the intercept, var = σ²."""

    mu: np.ndarray   # (K, D)
    cov: np.ndarray  # (K, D, D)
    pi: np.ndarray   # (K,)
    a: np.ndarray    # (K, Dy, P)
    b: np.ndarray    # (K, Dy)
    var: np.ndarray  # (K,)

    @property
    def n(self) -> int:
        return self.mu.shape[0]

    def take(self, idx: np.ndarray) -> "_Units":
        return _Units(*(np.ascontiguousarray(getattr(self, f)[idx]) for f in ("mu", "cov", "pi", "a", "b", "var")))

    def copy(self) -> "_Units":
        return self.take(np.arange(self.n))


def _prepare(x: Any, u: Any, v: Any) -> tuple[_Data, _Scaling]:
    x = np.asarray(x, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    if v.ndim == 1:
        v = v[:, None]
    n = x.shape[0]
    u = np.zeros((n, 0)) if u is None else np.asarray(u, dtype=np.float64)
    if u.ndim == 1:
        u = u[:, None]
    if x.ndim != 2 or u.ndim != 2 or v.ndim != 2 or not (u.shape[0] == v.shape[0] == n):
        raise ValueError(f"x, u, v need one row per sample: shapes {x.shape}, {u.shape}, {v.shape}")
    if n < 2 or x.shape[1] < 1 or v.shape[1] < 1:
        raise ValueError(f"need at least 2 samples and one x and one v component, got x {x.shape}, v {v.shape}")
    for name, arr in (("x", x), ("u", u), ("v", v)):
        if not np.isfinite(arr).all():
            raise ValueError(f"{name} contains NaN or inf")
    z = np.hstack([x, u])
    mz = z.mean(axis=0)
    sz = z.std(axis=0)
    sz = np.where(sz > 0.0, sz, 1.0)
    my = v.mean(axis=0)
    sy = float(np.sqrt(np.mean(v.var(axis=0))))
    sy = sy if sy > 0.0 else 1.0
    zs = np.ascontiguousarray((z - mz) / sz)
    ys = np.ascontiguousarray((v - my) / sy)
    data = _Data(zs, ys, np.ascontiguousarray(zs.T), np.ascontiguousarray(ys.T), x.shape[1])
    return data, _Scaling(mz, sz, my, sy, x.shape[1])


def clip_eigenvalues(cov: np.ndarray, low: float, high: float) -> np.ndarray:
    """Symmetrise (…, D, D) matrices and clip their eigenvalues to [low, high]."""
    cov = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    lam, vec = np.linalg.eigh(cov)
    out = (vec * np.clip(lam, low, high)[..., None, :]) @ np.swapaxes(vec, -1, -2)
    return 0.5 * (out + np.swapaxes(out, -1, -2))


def cholesky_jitter(cov: np.ndarray) -> np.ndarray:
    """Lower Cholesky factors of (K, D, D) covariances, adding 1e-12·tr/D·10^j to a failing one."""
    try:
        return np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        pass
    out = np.empty_like(cov)
    eye = np.eye(cov.shape[-1])
    for k in range(cov.shape[0]):
        scale = max(float(np.trace(cov[k])) / cov.shape[-1], 1e-300)
        jitter = 0.0
        for attempt in range(40):
            try:
                out[k] = np.linalg.cholesky(cov[k] + jitter * eye)
                break
            except np.linalg.LinAlgError:
                jitter = scale * 1e-12 * 10.0**attempt
        else:
            raise np.linalg.LinAlgError(f"unit {k}: covariance cannot be factorised even with jitter")
    return out


def _ridge_solve(reg: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Batched solve reg X = rhs; a singular system (ridge 0) falls back to least squares."""
    try:
        return np.linalg.solve(reg, rhs)
    except np.linalg.LinAlgError:
        out = np.empty(rhs.shape)
        for k in range(reg.shape[0]):
            out[k] = np.linalg.lstsq(reg[k], rhs[k], rcond=None)[0]
        return out


def _const_terms(units: _Units, dim_y: int, logdet: np.ndarray, priors: str) -> np.ndarray:
    log_pi = np.full(units.n, -math.log(units.n)) if priors == "uniform" else np.log(np.maximum(units.pi, 1e-300))
    d = units.mu.shape[1]
    return log_pi - 0.5 * d * _LOG_2PI - 0.5 * logdet - 0.5 * dim_y * (_LOG_2PI + np.log(units.var))


def _penalty(units: _Units, ridge: float) -> float:
    if ridge == 0.0:
        return 0.0
    return float((ridge * (units.a**2).sum(axis=(1, 2)) / (2.0 * units.var)).sum())


def _priors(total: np.ndarray, priors: str) -> np.ndarray:
    if priors == "uniform":
        return np.full(total.shape[0], 1.0 / total.shape[0])
    return total / total.sum()


class FastBackend:
    """The numba E-step and M-step (offline.kernels); responsibilities are (K, N)."""

    name = "fast"

    def e_step(self, data: _Data, units: _Units, config: EMConfig) -> tuple[np.ndarray, float, np.ndarray]:
        chol = cholesky_jitter(units.cov)
        linv = np.ascontiguousarray(np.tril(np.linalg.inv(chol)))
        logdet = 2.0 * np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(axis=1)
        const = np.ascontiguousarray(_const_terms(units, data.y.shape[1], logdet, config.priors))
        n = data.z.shape[0]
        resp = np.empty((units.n, n))
        loglik = np.empty(n)
        kernels.em_estep(data.zt, data.yt, data.dim_x, np.ascontiguousarray(units.mu), linv,
                         np.ascontiguousarray(units.a), np.ascontiguousarray(units.b), const,
                         np.ascontiguousarray(1.0 / units.var), config.block, resp, loglik)
        return resp, float(loglik.sum()), resp.sum(axis=1)

    def m_step(self, data: _Data, resp: np.ndarray, units: _Units, config: EMConfig) -> _Units:
        k_units, (n, p), dy, d = resp.shape[0], data.z.shape, data.y.shape[1], data.dim_x
        idx = np.arange(k_units, dtype=np.int64)
        total, wsum = np.empty(k_units), np.empty(k_units)
        zbar, ybar = np.empty((k_units, p)), np.empty((k_units, dy))
        czz, czy = np.empty((k_units, p, p)), np.empty((k_units, p, dy))
        skips = np.full(k_units, config.skip_below)
        kernels.em_moments(data.z, data.y, resp, idx, skips, total, wsum, zbar, ybar, czz, czy)
        redo = np.nonzero(total - wsum > _REDO_DENSE * total)[0].astype(np.int64)
        if redo.size:  # too much mass below skip_below: recompute those units over every sample
            skips[redo] = -1.0
            outs = [np.empty((redo.size,) + arr.shape[1:]) for arr in (total, wsum, zbar, ybar, czz, czy)]
            kernels.em_moments(data.z, data.y, resp, redo, skips[redo], *outs)
            for arr, out in zip((total, wsum, zbar, ybar, czz, czy), outs):
                arr[redo] = out
        wsafe = np.maximum(wsum, 1e-300)
        cov = clip_eigenvalues(czz[:, :d, :d] / wsafe[:, None, None], config.cov_floor, config.cov_ceiling)
        at = _ridge_solve(czz + config.ridge * np.eye(p), czy)
        a = np.ascontiguousarray(np.swapaxes(at, 1, 2))
        b = np.ascontiguousarray(ybar - np.einsum("kop,kp->ko", a, zbar))
        ssr = np.empty(k_units)
        kernels.em_residuals(data.z, data.y, resp, idx, skips, a, b, ssr)
        var = np.maximum((ssr + config.ridge * (a**2).sum(axis=(1, 2))) / (dy * wsafe), config.var_floor)
        return _Units(np.ascontiguousarray(zbar[:, :d]), np.ascontiguousarray(cov), _priors(total, config.priors),
                      a, b, var)


# ------------------------------------------------------------------------------ units ↔ data units

def _to_original(units: _Units, s: _Scaling) -> dict[str, np.ndarray]:
    d = s.dim_x
    sx, mx = s.sz[:d], s.mz[:d]
    cov = units.cov * sx[None, :, None] * sx[None, None, :]
    cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    lin = s.sy * units.a / s.sz[None, None, :]
    bias = s.sy * units.b + s.my[None, :] - np.einsum("kop,p->ko", lin, s.mz)
    return {"mu": mx + units.mu * sx, "cov": cov, "pi": units.pi.copy(),
            "W": np.concatenate([lin, bias[:, :, None]], axis=2), "sigma2": units.var * s.sy**2}


def _from_original(params: Mapping[str, Any], s: _Scaling, fallback: _Units | None) -> _Units:
    d, p, dy = s.dim_x, s.sz.shape[0], s.my.shape[0]
    mu = np.atleast_2d(np.asarray(params["mu"], dtype=np.float64))
    k = mu.shape[0]
    cov = np.asarray(params["cov"], dtype=np.float64).reshape(k, d, d)
    sx, mx = s.sz[:d], s.mz[:d]
    mu_s = (mu - mx) / sx
    cov_s = cov / (sx[None, :, None] * sx[None, None, :])
    cov_s = 0.5 * (cov_s + np.swapaxes(cov_s, 1, 2))
    pi = np.asarray(params["pi"], dtype=np.float64) if params.get("pi") is not None else np.full(k, 1.0 / k)
    if params.get("W") is not None:
        w = np.asarray(params["W"], dtype=np.float64).reshape(k, dy, p + 1)
        a = w[:, :, :p] * s.sz[None, None, :] / s.sy
        b = (np.einsum("kop,p->ko", w[:, :, :p], s.mz) + w[:, :, p] - s.my[None, :]) / s.sy
    else:
        a, b = np.repeat(fallback.a[:1], k, axis=0), np.repeat(fallback.b[:1], k, axis=0)
    if params.get("sigma2") is not None:
        var = np.asarray(params["sigma2"], dtype=np.float64).reshape(k) / s.sy**2
    else:
        var = np.repeat(fallback.var[:1], k)
    return _Units(np.ascontiguousarray(mu_s), np.ascontiguousarray(cov_s), pi / pi.sum(), np.ascontiguousarray(a),
                  np.ascontiguousarray(b), var)


def split_along_principal_axis(mu: np.ndarray,
                               cov: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, np.ndarray]:
    """Unit division geometry (SPEC §5): (μ + ½√λ v, μ − ½√λ v, Σ − ¾λ vvᵀ, λ, v) for the
    largest eigenvalue λ of Σ and its unit eigenvector v."""
    cov = 0.5 * (cov + cov.T)
    lam, vec = np.linalg.eigh(cov)
    lam_max, axis = float(lam[-1]), vec[:, -1].copy()
    step = 0.5 * math.sqrt(max(lam_max, 0.0)) * axis
    child = cov - 0.75 * lam_max * np.outer(axis, axis)
    return mu + step, mu - step, 0.5 * (child + child.T), lam_max, axis


def _global_fit(data: _Data, config: EMConfig) -> tuple[np.ndarray, np.ndarray, float]:
    """Ridge regression of y on z over all samples: (A, b, σ²) in standardised units."""
    n, p = data.z.shape
    dy = data.y.shape[1]
    zbar, ybar = data.z.mean(axis=0), data.y.mean(axis=0)
    zc, yc = data.z - zbar, data.y - ybar
    at = _ridge_solve((zc.T @ zc + config.ridge * np.eye(p))[None], (zc.T @ yc)[None])[0]
    a = at.T
    b = ybar - a @ zbar
    ssr = float(((data.y - data.z @ a.T - b) ** 2).sum())
    var = max((ssr + config.ridge * float((a**2).sum())) / (dy * n), config.var_floor)
    return a, b, var


def _seed_centres(x: np.ndarray, k: int, rng: np.random.Generator, how: str) -> np.ndarray:
    n = x.shape[0]
    if how == "random":
        return np.sort(rng.choice(n, size=k, replace=False))
    chosen = [int(rng.integers(n))]
    d2 = ((x - x[chosen[0]]) ** 2).sum(axis=1)
    for _ in range(1, k):
        total = d2.sum()
        if total > 0.0:
            nxt = int(rng.choice(n, p=d2 / total))
        else:  # every point coincides with a chosen centre (duplicated data): pick uniformly
            nxt = int(rng.integers(n))
        chosen.append(nxt)
        d2 = np.minimum(d2, ((x - x[nxt]) ** 2).sum(axis=1))
    return np.asarray(chosen, dtype=np.int64)


def _initial_units(data: _Data, n_units: int, rng: np.random.Generator, config: EMConfig,
                   init: Mapping[str, Any] | None, scaling: _Scaling) -> _Units:
    a, b, var = _global_fit(data, config)
    base = _Units(np.zeros((1, data.dim_x)), np.eye(data.dim_x)[None], np.ones(1), a[None], b[None], np.array([var]))
    if init is not None:
        return _from_original(init, scaling, base)
    x = data.z[:, : data.dim_x]
    d = data.dim_x
    idx = _seed_centres(x, n_units, rng, config.init)
    scale = config.init_scale if config.init_scale is not None else n_units ** (-2.0 / d)
    cov0 = clip_eigenvalues(np.cov(x.T, bias=True).reshape(d, d) * scale, config.cov_floor, config.cov_ceiling)
    return _Units(np.ascontiguousarray(x[idx]), np.repeat(cov0[None], n_units, axis=0), np.full(n_units, 1.0 / n_units),
                  np.repeat(a[None], n_units, axis=0), np.repeat(b[None], n_units, axis=0), np.full(n_units, var))


def _divide(units: _Units, s: _Scaling, config: EMConfig, rng: np.random.Generator, max_units: int,
            iteration: int) -> tuple[_Units, list[dict], bool]:
    """Unit division after an M-step; returns (units, events, a candidate is still waiting)."""
    sigma2 = units.var * s.sy**2
    events: list[dict] = []
    pending = False
    mu, cov, pi = list(units.mu), list(units.cov), list(units.pi)
    a, b, var = list(units.a), list(units.b), list(units.var)
    d = s.dim_x
    sx, mx = s.sz[:d], s.mz[:d]
    for k in range(units.n):
        if not sigma2[k] > config.divide_above:
            continue
        if len(mu) >= max_units:
            break
        if rng.random() >= config.divide_prob:
            pending = True
            continue
        mu_o = mx + units.mu[k] * sx
        cov_o = units.cov[k] * np.outer(sx, sx)
        plus, minus, child, lam, axis = split_along_principal_axis(mu_o, cov_o)
        child_s = child / np.outer(sx, sx)
        child_s = 0.5 * (child_s + child_s.T)
        mu[k], cov[k], pi[k], var[k] = (plus - mx) / sx, child_s, units.pi[k] / 2, units.var[k] / 2
        mu.append((minus - mx) / sx), cov.append(child_s.copy()), pi.append(units.pi[k] / 2)
        a.append(units.a[k].copy()), b.append(units.b[k].copy()), var.append(units.var[k] / 2)
        events.append({"iteration": iteration, "kind": "divide", "unit": k, "new_unit": len(mu) - 1,
                       "sigma2": float(sigma2[k]), "eigenvalue": lam, "axis": axis.tolist(), "mean": mu_o.tolist(),
                       "means": [plus.tolist(), minus.tolist()], "child_cov": child.tolist()})
    if not events:
        return units, events, pending
    new = _Units(*(np.ascontiguousarray(np.array(v)) for v in (mu, cov, pi, a, b, var)))
    if config.priors == "uniform":
        new.pi = np.full(new.n, 1.0 / new.n)
    return new, events, pending


def _deletions(counts: np.ndarray, config: EMConfig, min_count: float, iteration: int) -> tuple[np.ndarray, list[dict]]:
    keep = np.ones(counts.shape[0], dtype=bool)
    events = []
    best = int(np.argmax(counts))
    for k, c in enumerate(counts):
        if k == best:
            continue
        if c < config.delete_below or c < min_count:
            keep[k] = False
            reason = "count < delete_below" if c < config.delete_below else "count < min_count"
            events.append({"iteration": iteration, "kind": "delete", "unit": k, "count": float(c), "reason": reason})
    return keep, events


# ------------------------------------------------------------------------------ result

@dataclass(frozen=True, eq=False)
class EMResult:
    """A fitted eq. 7 model, in the data's units.

    mu (K, D), cov (K, D, D), pi (K,), W (K, Dy, P + 1) acting on [x; ũ; 1], sigma2 (K,);
    loglik/objective one entry per E-step (the last one is the returned parameters');
    events: dicts with "iteration", "kind" ("divide"/"delete"), "unit" and details.
    """

    mu: np.ndarray
    cov: np.ndarray
    pi: np.ndarray
    W: np.ndarray
    sigma2: np.ndarray
    loglik: np.ndarray
    objective: np.ndarray
    events: tuple[dict, ...]
    iterations: int
    converged: bool
    n_initial: int
    seed: int
    config: EMConfig
    data_digest: str
    n_samples: int
    dim_u: int
    x_low: np.ndarray
    x_high: np.ndarray
    init_method: str
    backend: str
    seconds: float
    extra: dict = field(default_factory=dict)

    @property
    def n_units(self) -> int:
        return self.mu.shape[0]

    @property
    def event_iterations(self) -> set[int]:
        return {int(e["iteration"]) for e in self.events}

    def gates(self, x: np.ndarray) -> np.ndarray:
        """ψ_k(x) ∝ π_k N(x; μ_k, Σ_k), normalised over k (N, K), log domain."""
        x = np.atleast_2d(np.asarray(x, dtype=np.float64))
        chol = cholesky_jitter(self.cov)
        logp = np.empty((x.shape[0], self.n_units))
        for k in range(self.n_units):
            sol = np.linalg.solve(chol[k], (x - self.mu[k]).T)
            logp[:, k] = (np.log(np.maximum(self.pi[k], 1e-300)) - np.log(np.diag(chol[k])).sum()
                          - 0.5 * (sol**2).sum(axis=0))
        logp -= logp.max(axis=1, keepdims=True)
        g = np.exp(logp)
        return g / g.sum(axis=1, keepdims=True)

    def predict(self, x: np.ndarray, u: np.ndarray | None = None) -> np.ndarray:
        """E[v | x, ũ] = Σ_k ψ_k(x) W_k [x; ũ; 1] (eq. 7)."""
        x = np.atleast_2d(np.asarray(x, dtype=np.float64))
        u = np.zeros((x.shape[0], 0)) if u is None else np.atleast_2d(np.asarray(u, dtype=np.float64))
        zt = np.hstack([x, u, np.ones((x.shape[0], 1))])
        local = np.einsum("kop,np->nko", self.W, zt)
        return np.einsum("nk,nko->no", self.gates(x), local)

    def to_bfset(self, *, state_indices: Sequence[int], names: Sequence[str], state_dim: int,
                 box_low: Sequence[float] | None = None, box_high: Sequence[float] | None = None,
                 provenance: Mapping[str, Any] | None = None) -> BFSet:
        """The BF set {μ_k, Σ_k} (cov_kind "full") over ``state_indices``; the box defaults
        to the range of the training x."""
        cov = 0.5 * (self.cov + np.swapaxes(self.cov, 1, 2))
        jittered = 0
        for k in range(cov.shape[0]):  # BFSet needs strictly positive eigenvalues, onboard a Cholesky
            scale = max(float(np.trace(cov[k])) / cov.shape[1], 1e-300)
            for attempt in range(40):
                try:
                    np.linalg.cholesky(cov[k])
                    if np.linalg.eigvalsh(cov[k])[0] > 0.0:
                        break
                except np.linalg.LinAlgError:
                    pass
                cov[k] = cov[k] + scale * 1e-12 * 10.0**attempt * np.eye(cov.shape[1])
                jittered += attempt == 0
        low = self.x_low if box_low is None else np.asarray(box_low, dtype=np.float64)
        high = self.x_high if box_high is None else np.asarray(box_high, dtype=np.float64)
        counts = {"divide": 0, "delete": 0}
        for e in self.events:
            counts[e["kind"]] += 1
        info = {
            "method": "em",
            "model": "NGnet eq. 7, joint density of (x, v) (Sato & Ishii 2000), batch EM with unit manipulation",
            "config": asdict(self.config),
            "seed": self.seed,
            "init": self.init_method,
            "initial_units": self.n_initial,
            "final_units": self.n_units,
            "iterations": self.iterations,
            "converged": self.converged,
            "loglik": float(self.loglik[-1]),
            "loglik_per_sample": float(self.loglik[-1]) / self.n_samples,
            "divisions": counts["divide"],
            "deletions": counts["delete"],
            "data_digest": self.data_digest,
            "n_samples": self.n_samples,
            "input_dim": int(self.mu.shape[1]),
            "command_dim": self.dim_u,
            "output_dim": int(self.W.shape[1]),
            "backend": self.backend,
            "export_jitter_units": jittered,
        }
        info.update(provenance or {})
        return BFSet(self.mu, "full", cov, tuple(state_indices), tuple(names), state_dim, low, high, info)


# ------------------------------------------------------------------------------ driver

def fit_em(x: np.ndarray, u: np.ndarray | None, v: np.ndarray, *, n_units: int, seed: int = 0,
           config: EMConfig = EMConfig(), init: Mapping[str, Any] | None = None,
           backend: Any = "fast", on_iteration: Callable[[int, int, float], None] | None = None) -> EMResult:
    """Fit eq. 7 by batch EM with unit deletion and division (see the module doc).

    x (N, D): the states in the subspace the BFs read; u (N, n_u) the commands ũ or None;
    v (N, Dy) the velocities. ``init`` (optional) gives starting parameters in data units:
    "mu" (K, D), "cov" (K, D, D) and optionally "pi", "W" (K, Dy, P + 1), "sigma2"; then
    ``n_units`` is ignored. ``backend`` is "fast" (numba) or an object with the
    ``e_step``/``m_step`` methods of :class:`FastBackend` (e.g. the numpy reference).
    ``on_iteration(iteration, units, loglik)`` is called after each E-step (a progress bar).
    """
    start = time.perf_counter()
    if backend == "fast":
        backend = FastBackend()
    elif backend == "reference":
        from offline.em_reference import ReferenceBackend

        backend = ReferenceBackend()
    data, scaling = _prepare(x, u, v)
    n = data.z.shape[0]
    if init is None and not 1 <= n_units <= n:
        raise ValueError(f"n_units: need 1 <= n_units <= N = {n}, got {n_units}")
    rng = np.random.Generator(np.random.PCG64(seed))
    units = _initial_units(data, n_units, rng, config, init, scaling)
    n_initial = units.n
    max_units = config.max_units if config.max_units is not None else 2 * n_initial
    min_count = float(data.dim_x + 1) if config.min_count is None else float(config.min_count)
    jac = scaling.log_jacobian(n)
    loglik: list[float] = []
    objective: list[float] = []
    events: list[dict] = []
    pending = False
    converged = False
    iterations = 0
    for it in range(config.max_iter + 1):
        resp, ll, counts = backend.e_step(data, units, config)
        loglik.append(ll - jac)
        objective.append(ll - jac - _penalty(units, config.ridge))
        if on_iteration is not None:
            on_iteration(it, units.n, loglik[-1])
        if it > 0 and not pending and (not events or events[-1]["iteration"] < it - 1) \
                and abs(loglik[-1] - loglik[-2]) < config.tol * n:
            converged = True
            break
        if it == config.max_iter:
            break
        keep, deleted = _deletions(counts, config, min_count, it)
        if deleted:
            events.extend(deleted)
            units = units.take(np.nonzero(keep)[0])
            units.pi = _priors(units.pi, config.priors)
            resp, _, counts = backend.e_step(data, units, config)
        units = backend.m_step(data, resp, units, config)
        iterations += 1
        del resp
        units, divided, pending = _divide(units, scaling, config, rng, max_units, it)
        events.extend(divided)
    params = _to_original(units, scaling)
    xs = np.asarray(x, dtype=np.float64).reshape(n, -1)
    return EMResult(
        params["mu"], params["cov"], params["pi"], params["W"], params["sigma2"], np.array(loglik),
        np.array(objective), tuple(events), iterations, converged, n_initial, seed, config,
        data_digest(np.asarray(x, dtype=np.float64), None if u is None else np.asarray(u, dtype=np.float64),
                    np.asarray(v, dtype=np.float64)),
        n, data.z.shape[1] - data.dim_x, xs.min(axis=0), xs.max(axis=0),
        "given" if init is not None else config.init, backend.name, time.perf_counter() - start,
    )


def allocate_em_to_file(x: np.ndarray, u: np.ndarray | None, v: np.ndarray, *, n_units: int, seed: int,
                        state_dim: int, state_indices: Sequence[int], names: Sequence[str], out: str | Path,
                        provenance: Mapping[str, Any] | None = None,
                        on_iteration: Callable[[int, int, float], None] | None = None, **config: Any) -> BFSet:
    """Fit eq. 7 (:func:`fit_em`, ``EMConfig(**config)``) and write the BF set {μ_k, Σ_k}.

    x is (N, len(state_indices)): the subspace the BFs read; u the commands (N, n_u) or
    None; v the targets (N, n_v); ``provenance`` is added to the file's (e.g. how the data
    were made). Returns the BF set written to ``out``.
    """
    result = fit_em(x, u, v, n_units=n_units, seed=seed, config=EMConfig(**config), on_iteration=on_iteration)
    bfset = result.to_bfset(state_indices=state_indices, names=names, state_dim=state_dim, provenance=provenance)
    bfset.save(out)
    return bfset


# ------------------------------------------------------------------------------ benchmark

def synthetic_local_linear(n_samples: int, n_centres: int, dim: int, n_u: int, n_v: int, *, seed: int = 0,
                           noise: float = 0.05, spread: float = 3.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """Samples of a known mixture of local linear models: x from n_centres Gaussians
    (centres N(0, spread²), unit-scale random covariances), u ~ N(0, 1), v = A_c[x; u] + b_c
    + noise for the cluster c each sample came from. Returns (x, u, v, truth)."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(0.0, spread, size=(n_centres, dim))
    factors = rng.normal(0.0, 1.0 / math.sqrt(dim), size=(n_centres, dim, dim)) * 0.5
    maps = rng.normal(0.0, 1.0, size=(n_centres, n_v, dim + n_u + 1))
    label = rng.integers(n_centres, size=n_samples)
    x = centres[label] + np.einsum("nij,nj->ni", factors[label], rng.normal(size=(n_samples, dim)))
    u = rng.normal(size=(n_samples, n_u))
    zt = np.hstack([x, u, np.ones((n_samples, 1))])
    v = np.einsum("nop,np->no", maps[label], zt) + noise * rng.normal(size=(n_samples, n_v))
    truth = {"centres": centres, "cov": factors @ np.swapaxes(factors, 1, 2), "W": maps, "label": label}
    return x, (u if n_u else None), v, truth


def benchmark(n_samples: int = 50000, n_units: int = 200, dim: int = 21, n_u: int = 5, n_v: int = 5,
              iterations: int = 3, *, reference_samples: int | None = None, seed: int = 0) -> dict:
    """Seconds per EM iteration (E-step + M-step, no unit manipulation) of the numba version
    and of the numpy reference (:mod:`offline.em_reference`) from the same start.

    The reference runs on ``reference_samples`` samples (default: all of them); if fewer,
    its time is scaled by n_samples/reference_samples (both are linear in N) and the dict
    says so. Compilation is excluded (a small warm-up fit runs first). Times are means over
    the iterations (also listed one by one): the first iteration from the broad initial
    units has dense posteriors, later ones are sparse and their M-step is much cheaper.
    """
    from offline.em_reference import ReferenceBackend
    import numba

    x, u, v, _ = synthetic_local_linear(n_samples, n_units, dim, n_u, n_v, seed=seed)
    config = EMConfig()
    fit_em(x[:500], None if u is None else u[:500], v[:500], n_units=3, seed=0, config=replace(config, max_iter=2))

    def time_backend(be: Any, n: int) -> tuple[list[float], list[float]]:
        data, scaling = _prepare(x[:n], None if u is None else u[:n], v[:n])
        units = _initial_units(data, n_units, np.random.Generator(np.random.PCG64(seed)), config, None, scaling)
        e_times, m_times = [], []
        for _i in range(iterations):
            t0 = time.perf_counter()
            resp, _ll, _c = be.e_step(data, units, config)
            t1 = time.perf_counter()
            units = be.m_step(data, resp, units, config)
            t2 = time.perf_counter()
            e_times.append(t1 - t0)
            m_times.append(t2 - t1)
            del resp
        return e_times, m_times

    fe, fm = time_backend(FastBackend(), n_samples)
    n_ref = n_samples if reference_samples is None else min(int(reference_samples), n_samples)
    re_, rm = time_backend(ReferenceBackend(), n_ref)
    scale = n_samples / n_ref
    fast_all = np.add(fe, fm)
    ref_all = np.add(re_, rm) * scale
    fast, ref = float(fast_all.mean()), float(ref_all.mean())
    return {
        "n_samples": n_samples, "n_units": n_units, "dim": dim, "n_u": n_u, "n_v": n_v, "iterations": iterations,
        "numba_threads": numba.get_num_threads(),
        "fast_s_per_iter": fast, "fast_estep_s": float(np.mean(fe)), "fast_mstep_s": float(np.mean(fm)),
        "fast_s_each_iter": fast_all.tolist(),
        "reference_samples": n_ref, "reference_scaled": n_ref != n_samples,
        "reference_s_per_iter": ref, "reference_estep_s": float(np.mean(re_)) * scale,
        "reference_mstep_s": float(np.mean(rm)) * scale, "reference_s_each_iter": ref_all.tolist(),
        "speedup": ref / fast,
    }
