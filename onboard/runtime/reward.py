"""The crawling reward of the Bioloid task (eq. 28, SPEC §4).

r(t) = g·v_IR(t) − 0.15 per second, where d_IR is the centre IR reading converted to a
distance (decimetres by default) and low-pass filtered, v_IR is its filtered approach speed
−Δd/δt, and g is the robot's reward gain (1 for the King Spider, 5 for the Dinosaur, which
is slower). The gain scales the approach only, as in SkyAI (benchmarks/bioloid/libbioloid.h:
the task reward RewardGain·speed, the environment's time penalty −0.15·δt unscaled): a gain on
the time penalty too would make every second of the Dinosaur cost five times as much, and a
fall (penalty 4) cheaper than 6 s of standing. The filter is SkyAI's: second order,
f = 0.5 Hz, q = 0.8, pre-warmed on the first reading so an episode does not start with a
spurious jump. Each control period contributes r·δt; an action's reward R_n is the sum over
its periods.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

TIME_PENALTY_PER_SECOND = 0.15


@dataclass(frozen=True)
class LowPass2:
    """A second-order low-pass biquad (RBJ cookbook form) at sample rate 1/dt."""

    cutoff_hz: float
    q: float
    dt: float

    def coefficients(self) -> tuple[float, float, float, float, float]:
        w0 = 2 * math.pi * self.cutoff_hz * self.dt
        alpha = math.sin(w0) / (2 * self.q)
        cos_w0 = math.cos(w0)
        a0 = 1 + alpha
        b0 = (1 - cos_w0) / 2 / a0
        return b0, 2 * b0, b0, -2 * cos_w0 / a0, (1 - alpha) / a0


class FilterState:
    """Direct form I state of :class:`LowPass2`, pre-warmed on its first input (DC gain 1)."""

    def __init__(self, spec: LowPass2) -> None:
        self.b0, self.b1, self.b2, self.a1, self.a2 = spec.coefficients()
        self.history: tuple[float, float, float, float] | None = None  # x1, x2, y1, y2

    def __call__(self, x: float) -> float:
        if self.history is None:
            self.history = (x, x, x, x)
        x1, x2, y1, y2 = self.history
        y = self.b0 * x + self.b1 * x1 + self.b2 * x2 - self.a1 * y1 - self.a2 * y2
        self.history = (x, x1, y, y1)
        return y


class CrawlReward:
    """Per-period reward from the IR distance; one instance per episode."""

    def __init__(self, dt: float, gain: float = 1.0, cutoff_hz: float = 0.5, q: float = 0.8) -> None:
        self.dt, self.gain = dt, gain
        self._filter = FilterState(LowPass2(cutoff_hz, q, dt))
        self._previous: float | None = None
        self.distance = math.nan  # filtered d_IR
        self.speed = 0.0  # v_IR

    def __call__(self, distance: float) -> float:
        """The reward of one control period given this period's (unfiltered) IR distance."""
        if not math.isfinite(distance):
            raise ValueError(f"IR distance {distance} is not finite; check the sensor and its calibration")
        filtered = self._filter(distance)
        self.speed = 0.0 if self._previous is None else -(filtered - self._previous) / self.dt
        self._previous = filtered
        self.distance = filtered
        return (self.gain * self.speed - TIME_PENALTY_PER_SECOND) * self.dt
