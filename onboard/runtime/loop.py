"""The control loop's clock: absolute deadlines on the monotonic clock, and tick timing.

Tick k is due at t0 + k·δt, so the loop never drifts; a tick that starts late is counted as
an overrun, and whole missed periods are skipped rather than run back to back. With a
lockstep virtual robot there is nothing to wait for (``pace=False``): the ticks follow each
other at once and only the timing is recorded.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np


class DeadlineClock:
    def __init__(self, period: float, *, pace: bool = True) -> None:
        self.period, self.pace = period, pace
        self._origin: float | None = None
        self._tick = 0
        self.skipped = 0

    def wait(self) -> float:
        """Wait for the next tick's deadline; returns how late (s) the tick starts."""
        now = time.monotonic()
        if self._origin is None:
            self._origin = now
            return 0.0
        self._tick += 1
        deadline = self._origin + self._tick * self.period
        if not self.pace:
            return 0.0
        if now < deadline:
            time.sleep(deadline - now)
            return max(0.0, time.monotonic() - deadline)
        late = now - deadline
        missed = int(late // self.period)
        if missed:  # skip whole periods instead of bursting to catch up
            self._tick += missed
            self.skipped += missed
        return late - missed * self.period

    @property
    def ticks(self) -> int:
        """Periods since the first tick, skipped ones included (the run's clock, in ticks)."""
        return self._tick

    def time_left(self) -> float:
        """Seconds until the next tick is due (a whole period before the first tick)."""
        if self._origin is None:
            return self.period
        return self._origin + (self._tick + 1) * self.period - time.monotonic()

    def reset(self) -> None:
        self._origin, self._tick = None, 0


@dataclass
class Watchdog:
    """Failed ticks in a row, counted on the run's clock: a lost tick is tolerated, a bus that
    fails for ``limit_s`` is not."""

    period: float
    limit_s: float
    failures: int = 0
    _first: int = 0  # the clock tick of the first failure in a row

    def ok(self) -> None:
        self.failures = 0

    def failed(self, tick: int) -> str:
        """A failed tick at clock tick ``tick`` (``DeadlineClock.ticks``): the fault's words once
        ticks have failed for ``limit_s``, skipped periods included, else ""."""
        if not self.failures:
            self._first = tick
        self.failures += 1
        seconds = (tick - self._first + 1) * self.period
        if round(seconds, 9) < self.limit_s:  # 10 × 0.1 s is 1 s
            return ""
        return f"{self.failures} failed ticks in a row ({seconds:.1f} s)"


LATE_S = 0.020  # a tick that starts later than this is "late" (the soak's limit)
LATE_TICKS_KEPT = 10  # late ticks described per episode


@dataclass
class TickTimes:
    """Per-tick timing of one episode: start lateness, agent compute time, bus time (s); and
    for the first late ticks, what the tick before them did (its work's length, its failed
    tries, whether it was lost), which tells a slow bus from a thread that woke up late."""

    lateness: list[float] = field(default_factory=list)
    compute: list[float] = field(default_factory=list)
    bus: list[float] = field(default_factory=list)
    period: float = 0.1
    late_ticks: list[dict] = field(default_factory=list)
    _previous: tuple[float, int, bool] | None = None  # the last tick's (work s, failed tries, lost)

    def add(self, lateness: float, compute: float, bus: float) -> None:
        self.lateness.append(lateness)
        self.compute.append(compute)
        self.bus.append(bus)

    def started(self, tick: int, lateness: float) -> None:
        """Tick ``tick`` (counting lost ones) started ``lateness`` s after its deadline, now. A
        late one keeps ``time.monotonic()`` too: the machine's clock, which tells another process
        (the soak's stall probe) when it was."""
        if lateness > LATE_S and len(self.late_ticks) < LATE_TICKS_KEPT:
            work, errors, lost = self._previous or (math.nan, 0, False)
            self.late_ticks.append({"tick": tick, "late_ms": 1e3 * lateness, "previous_work_ms": 1e3 * work,
                                    "previous_errors": errors, "previous_lost": lost,
                                    "monotonic_s": time.monotonic()})

    def ended(self, work: float, errors: int, lost: bool) -> None:
        """The tick's bus and agent work took ``work`` s, with ``errors`` failed tries."""
        self._previous = (work, errors, lost)

    def summary(self) -> dict[str, float | int]:
        if not self.lateness:
            return {"ticks": 0}
        total = np.asarray(self.compute) + np.asarray(self.bus)
        return {
            "ticks": len(self.lateness),
            "overruns": int(np.sum(total > self.period) + np.sum(np.asarray(self.lateness) > 0.2 * self.period)),
            "lateness_p50_ms": 1e3 * float(np.percentile(self.lateness, 50)),
            "lateness_p99_ms": 1e3 * float(np.percentile(self.lateness, 99)),
            "lateness_max_ms": 1e3 * float(np.max(self.lateness)),
            "late_over_20ms": int(np.sum(np.asarray(self.lateness) > LATE_S)),
            "compute_p50_ms": 1e3 * float(np.percentile(self.compute, 50)),
            "compute_p99_ms": 1e3 * float(np.percentile(self.compute, 99)),
            "bus_p50_ms": 1e3 * float(np.percentile(self.bus, 50)),
            "bus_p99_ms": 1e3 * float(np.percentile(self.bus, 99)),
            "free_fraction_p50": float(1 - np.percentile(total, 50) / self.period) if self.period else math.nan,
            "late_ticks": self.late_ticks,
        }
