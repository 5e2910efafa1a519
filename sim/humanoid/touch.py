"""Ground touch (SPEC §3): a per-step contact flag (1.0 while a link touches the floor) through
a second-order low-pass filter, 10 Hz, Q 0.8 (SkyAI's); a link "touches" while the filtered
value exceeds 0.1. A contact must last about 3 ms to count (a 3.2 ms pulse peaks at 0.1),
and a steady one counts after 8 ms, so grazes and single-step bounces are ignored.

The filter is a biquad from the bilinear transform of H(s) = ω0²/(s² + (ω0/Q)s + ω0²)
(the audio-EQ cookbook low-pass), designed for the physics step, so it is the same
continuous filter at every step. Plain floats: it runs every physics step on two links.
"""
from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class TouchConfig:
    cutoff_hz: float = 10.0
    q: float = 0.8
    threshold: float = 0.1


class TouchFilter:
    """Filtered contact flags of ``n`` links, advanced once per physics step of ``dt``."""

    def __init__(self, n: int, dt: float, config: TouchConfig = TouchConfig()) -> None:
        if not 0 < config.cutoff_hz < 0.5 / dt:
            raise ValueError(f"cutoff {config.cutoff_hz} Hz must lie below the Nyquist frequency {0.5 / dt:g} Hz")
        w0 = 2 * math.pi * config.cutoff_hz * dt
        alpha = math.sin(w0) / (2 * config.q)
        a0 = 1 + alpha
        b = (1 - math.cos(w0)) / 2 / a0
        self._b = (b, 2 * b, b)
        self._a = (-2 * math.cos(w0) / a0, (1 - alpha) / a0)
        self.threshold = config.threshold
        self.n = n
        self.reset()

    def reset(self) -> None:
        self._state = [(0.0, 0.0, 0.0, 0.0)] * self.n  # x[n-1], x[n-2], y[n-1], y[n-2] per link
        self.value = [0.0] * self.n
        self._at_rest = True  # no contact since the reset: every state is exactly 0, and stays so without one
        self._none = [False] * self.n

    def update(self, flags: list[float]) -> list[bool]:
        """Advance by one step with this step's flags; returns which links touch now."""
        if self._at_rest:
            if not any(flags):
                return self._none
            self._at_rest = False
        (b0, b1, b2), (a1, a2) = self._b, self._a
        for i, (x, (x1, x2, y1, y2)) in enumerate(zip(flags, self._state)):
            y = b0 * x + b1 * x1 + b2 * x2 - a1 * y1 - a2 * y2
            self._state[i] = (x, x1, y, y1)
            self.value[i] = y
        return [y > self.threshold for y in self.value]
