"""Spring-damper BF allocation (Sect. 6.2; SkyAI's "bubble" allocator, SPEC §5).

N spheres of one shared radius r start uniformly in the box and move by explicit Euler
pseudo-dynamics (dt = 0.1): overlapping spheres repel, walls push back centres that come
closer than 0.2·r, every centre is damped, and the radius grows by a constant internal
force against the largest contact force. The run stops when the 100-step moving average of
the largest acceleration falls below 2e-4 of its first value. Several seeds are run and the
one with the largest minimum centre distance is kept. The BFs are isotropic with
σ = 0.6·r (Σ = σ²·1), in the box's own units.
"""
from __future__ import annotations

import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from offline import kernels
from onboard.bfset import BFSet


@dataclass(frozen=True)
class SpringDamperConfig:
    """SkyAI's constants (SPEC §5)."""

    dt: float = 0.1
    spring: float = 1.0  # k
    damping: float = 2.0  # b
    radius_damping: float = 10.0  # b_r
    mass: float = 5.0
    internal_force: float = 0.1  # f_int
    wall_margin: float = 0.2  # m
    sigma_factor: float = 0.6  # σ = 0.6·r
    window: int = 100
    tolerance: float = 2e-4
    max_steps: int = 20000


@dataclass(frozen=True)
class SpringDamperResult:
    centers: np.ndarray
    radius: float
    steps: int
    converged: bool
    min_distance: float
    overlap: float  # max(0, 2r − d_min): how far the closest pair still overlaps
    seed: int


PROGRESS_EVERY = 100  # steps between calls of ``on_steps``


def allocate(n_units: int, low: Sequence[float], high: Sequence[float], seed: int = 0,
             config: SpringDamperConfig = SpringDamperConfig(),
             on_steps: Callable[[int], None] | None = None) -> SpringDamperResult:
    """Spread ``n_units`` spheres in the box by the pseudo-dynamics; ``on_steps(n)`` is told of
    every :data:`PROGRESS_EVERY` steps done and, at the end, of the steps of ``max_steps`` left
    unused, so a bar over ``max_steps`` per seed ends full."""
    low, high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    if n_units < 2:
        raise ValueError(f"n_units: spring-damper allocation needs at least 2 units, got {n_units}")
    if low.shape != high.shape or low.ndim != 1 or not (high > low).all():
        raise ValueError("box: low and high need one value per dimension with low < high")
    rng = np.random.default_rng(seed)
    x = rng.uniform(low, high, size=(n_units, low.shape[0]))
    v = np.zeros_like(x)
    forces = np.zeros_like(x)
    radius = 0.5 * float(np.mean(high - low)) / n_units ** (1.0 / low.shape[0])
    radius_speed = 0.0
    history = np.zeros(config.window)
    first = None
    steps, converged = 0, False
    for steps in range(1, config.max_steps + 1):
        contact = kernels.spring_damper_forces(x, v, radius, low, high, config.spring, config.damping,
                                               config.wall_margin, forces)
        accel = forces / config.mass
        radius_accel = (config.internal_force - contact - config.radius_damping * radius_speed) / config.mass
        x += v * config.dt
        v += accel * config.dt
        radius += radius_speed * config.dt
        radius_speed += radius_accel * config.dt
        largest = max(float(np.sqrt((accel * accel).sum(axis=1)).max()), abs(radius_accel))
        first = largest if first is None else first
        history[steps % config.window] = largest
        if steps >= config.window and history.mean() < config.tolerance * first:
            converged = True
            break
        if on_steps is not None and steps % PROGRESS_EVERY == 0:
            on_steps(PROGRESS_EVERY)
    if on_steps is not None:
        on_steps(config.max_steps - steps // PROGRESS_EVERY * PROGRESS_EVERY)
    d_min = float(kernels.min_pair_distance(x))
    return SpringDamperResult(x, radius, steps, converged, d_min, max(0.0, 2 * radius - d_min), seed)


def allocate_best(n_units: int, low: Sequence[float], high: Sequence[float], seeds: Sequence[int],
                  config: SpringDamperConfig = SpringDamperConfig(), on_steps: Callable[[int], None] | None = None,
                  ) -> tuple[SpringDamperResult, list[SpringDamperResult]]:
    """Run every seed; the best has the largest minimum centre distance."""
    results = [allocate(n_units, low, high, seed, config, on_steps) for seed in seeds]
    return max(results, key=lambda r: r.min_distance), results


def to_bfset(result: SpringDamperResult, config: SpringDamperConfig, *, low, high, state_dim: int,
             state_indices: Sequence[int], names: Sequence[str], all_results: list[SpringDamperResult]) -> BFSet:
    sigma = config.sigma_factor * result.radius
    provenance = {
        "method": "spring-damper", "n_units": result.centers.shape[0], "seed": result.seed,
        "seeds": [r.seed for r in all_results], "config": asdict(config), "radius": result.radius,
        "sigma": sigma, "steps": result.steps, "converged": result.converged,
        "min_distance": result.min_distance, "overlap": result.overlap,
    }
    return BFSet(result.centers, "iso", np.full(result.centers.shape[0], sigma**2), tuple(state_indices),
                 tuple(names), state_dim, low, high, provenance)


class OverpackedBox(UserWarning):
    """More BFs than the box holds at SkyAI's constants: the spheres cannot spread apart."""


def allocate_to_file(n_units: int, low, high, *, seeds: Sequence[int], state_dim: int, state_indices: Sequence[int],
                     names: Sequence[str], out: Path, config: SpringDamperConfig = SpringDamperConfig(),
                     on_steps: Callable[[int], None] | None = None) -> BFSet:
    best, results = allocate_best(n_units, low, high, seeds, config, on_steps)
    if best.overlap > 0.5 * best.radius:
        # At rest the overlap is about f_int/k whatever N is; once that is comparable to the
        # radius the spheres sit inside each other and the set is not a spread allocation.
        warnings.warn(f"{n_units} BFs are more than this box holds at these constants: the closest spheres still "
                      f"overlap by {best.overlap:.3g} with radius {best.radius:.3g}; use fewer BFs, or scale the box "
                      "up (e.g. work in degrees)", OverpackedBox, stacklevel=2)
    bfset = to_bfset(best, config, low=low, high=high, state_dim=state_dim, state_indices=state_indices,
                     names=names, all_results=results)
    bfset.save(out)
    return bfset
