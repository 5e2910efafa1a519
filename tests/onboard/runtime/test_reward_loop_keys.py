"""Runtime pieces without a robot: the IR reward (eq. 28), the deadline clock, the keys."""
from __future__ import annotations

import io
import os
import pty
import termios
import time

import numpy as np
import pytest

from onboard.runtime import loop
from onboard.runtime.keys import OperatorKeys, legend
from onboard.runtime.reward import CrawlReward, FilterState, LowPass2, TIME_PENALTY_PER_SECOND


def test_filter_is_prewarmed_and_has_unit_dc_gain():
    f = FilterState(LowPass2(0.5, 0.8, 0.1))
    assert [f(7.0) for _ in range(5)] == pytest.approx([7.0] * 5)  # no start-up transient
    out = [f(3.0) for _ in range(300)]
    assert out[-1] == pytest.approx(3.0, abs=1e-9)  # DC gain 1
    b0, b1, b2, a1, a2 = LowPass2(0.5, 0.8, 0.1).coefficients()
    assert (b0 + b1 + b2) / (1 + a1 + a2) == pytest.approx(1.0)


def test_filter_attenuates_above_its_cutoff():
    dt = 0.1
    t = np.arange(0, 60, dt)
    for hz, expected in ((0.05, 1.0), (2.0, 0.04)):
        f = FilterState(LowPass2(0.5, 0.8, dt))
        y = np.array([f(v) for v in np.sin(2 * np.pi * hz * t)])
        assert np.abs(y[-100:]).max() == pytest.approx(expected, rel=0.3, abs=0.02)


def test_reward_is_approach_speed_minus_time_penalty():
    dt, gain, speed = 0.1, 2.0, 0.5  # approaching at 0.5 dm/s
    reward = CrawlReward(dt, gain)
    assert reward(10.0) == pytest.approx(-TIME_PENALTY_PER_SECOND * dt)  # first reading: no speed yet
    rewards = [reward(10.0 - speed * dt * k) for k in range(1, 200)]
    assert reward.speed == pytest.approx(speed, rel=1e-6)
    # the gain scales the approach, not the time penalty (SkyAI's libbioloid.h)
    assert rewards[-1] == pytest.approx((gain * speed - TIME_PENALTY_PER_SECOND) * dt, rel=1e-6)
    with pytest.raises(ValueError, match="not finite"):
        reward(float("nan"))


class FakeTime:
    def __init__(self):
        self.now = 100.0

    def monotonic(self):
        return self.now

    def sleep(self, seconds):
        assert seconds >= 0
        self.now += seconds


def test_deadlines_are_absolute_and_missed_periods_skipped(monkeypatch):
    clock_time = FakeTime()
    monkeypatch.setattr(loop.time, "monotonic", clock_time.monotonic)
    monkeypatch.setattr(loop.time, "sleep", clock_time.sleep)
    clock = loop.DeadlineClock(0.1)
    assert clock.wait() == 0.0
    starts = []
    for work in (0.03, 0.05, 0.02):  # work shorter than the period: no drift
        clock_time.now += work
        clock.wait()
        starts.append(clock_time.now)
    assert np.allclose(np.diff([100.0, *starts]), 0.1)
    clock_time.now += 0.35  # a stall past the ticks due at +0.4, +0.5 and +0.6: run once, skip two
    late = clock.wait()
    assert clock.skipped == 2 and late == pytest.approx(0.05)
    assert clock.wait() == 0.0 and clock_time.now == pytest.approx(100.0 + 0.1 * 7)


def test_time_left_counts_down_to_the_next_deadline(monkeypatch):
    clock_time = FakeTime()
    monkeypatch.setattr(loop.time, "monotonic", clock_time.monotonic)
    monkeypatch.setattr(loop.time, "sleep", clock_time.sleep)
    clock = loop.DeadlineClock(0.1)
    assert clock.time_left() == pytest.approx(0.1)  # not started: a whole period
    clock.wait()
    clock_time.now += 0.03
    assert clock.time_left() == pytest.approx(0.07)
    clock.wait()  # sleeps to the deadline
    clock_time.now += 0.06
    assert clock.time_left() == pytest.approx(0.04)


class _Thermometer:
    """A robot that only answers temperature reads."""

    def __init__(self):
        self.polled: list[int] = []

    def read_temperature(self, dxl_id):
        self.polled.append(dxl_id)
        return 40


def test_health_poll_uses_only_the_idle_half_of_the_period(monkeypatch):
    from onboard.robot.description import load_description
    from onboard.runtime import run

    clock_time = FakeTime()
    monkeypatch.setattr(loop.time, "monotonic", clock_time.monotonic)
    monkeypatch.setattr(loop.time, "sleep", clock_time.sleep)
    robot = _Thermometer()
    runner = run.Runner(run.RunConfig(port="/dev/robot"), load_description("king-spider"), robot, None, None, None,
                        io.StringIO())
    runner.clock.wait()
    for work, polled in ((0.03, [1]), (0.06, [1]), (0.02, [1, 2])):  # a slow tick (60 ms of work): no poll
        clock_time.now += work
        assert runner._poll_health() == ("", "")
        assert robot.polled == polled
        runner.clock.wait()


def test_lockstep_clock_never_sleeps(monkeypatch):
    monkeypatch.setattr(loop.time, "sleep", lambda s: pytest.fail("slept"))
    clock = loop.DeadlineClock(0.1, pace=False)
    assert [clock.wait() for _ in range(5)] == [0.0] * 5


def test_tick_summary_counts_overruns():
    times = loop.TickTimes(period=0.1)
    for compute, bus in ((0.001, 0.01), (0.002, 0.12), (0.001, 0.01)):
        times.add(0.0, compute, bus)
    summary = times.summary()
    assert summary["ticks"] == 3 and summary["overruns"] == 1
    assert summary["bus_p50_ms"] == pytest.approx(10.0)


def test_a_late_tick_is_described_by_the_tick_before_it():
    times = loop.TickTimes(period=0.1)
    times.started(0, 0.0)
    times.ended(0.150, errors=4, lost=False)  # a slow tick: its retries ran past the period
    times.started(1, 0.050)
    times.ended(0.010, errors=0, lost=True)
    times.started(2, 0.001)  # on time: not described
    times.ended(0.010, errors=0, lost=False)
    before = time.monotonic()
    times.started(3, 0.025)  # late after a short tick: the thread woke up late
    when = [tick.pop("monotonic_s") for tick in times.late_ticks]
    assert times.late_ticks == [
        {"tick": 1, "late_ms": pytest.approx(50.0), "previous_work_ms": pytest.approx(150.0), "previous_errors": 4,
         "previous_lost": False},
        {"tick": 3, "late_ms": pytest.approx(25.0), "previous_work_ms": pytest.approx(10.0), "previous_errors": 0,
         "previous_lost": False}]
    assert when[0] <= before <= when[1] <= time.monotonic()  # when they started, on the machine's clock
    for tick in range(4, 30):
        times.started(tick, 0.5)
    assert len(times.late_ticks) == loop.LATE_TICKS_KEPT


def test_the_watchdog_counts_seconds_of_the_clock_skipped_periods_included():
    dog = loop.Watchdog(period=0.1, limit_s=1.0)
    assert [dog.failed(t) for t in range(5)] == [""] * 5
    dog.ok()  # a good tick: the count starts again
    assert [dog.failed(t) for t in range(10, 19)] == [""] * 9
    assert dog.failed(19) == "10 failed ticks in a row (1.0 s)"
    dog.ok()
    assert dog.failed(30) == "" and dog.failed(39) == "2 failed ticks in a row (1.0 s)"  # 8 periods skipped


def test_keys_in_a_pseudo_terminal():
    master, slave = pty.openpty()
    stream, out = os.fdopen(slave, "r"), io.StringIO()
    before = termios.tcgetattr(slave)
    try:
        with OperatorKeys(stream, out) as keys:
            assert keys.enabled
            assert not termios.tcgetattr(slave)[3] & termios.ICANON  # cbreak: keys arrive one by one
            os.write(master, b"sWx q")
            assert keys.poll() == ["start", "wall", "emergency", "quit"]
            assert "unknown key 'x'" in out.getvalue() and "[s] start" in out.getvalue()
            assert keys.poll() == []
            os.write(master, b"c")
            assert keys.wait_for("checkpoint") == "checkpoint"
        assert termios.tcgetattr(slave) == before  # the terminal is restored
    finally:
        stream.close()
        os.close(master)


def test_keys_are_disabled_without_a_terminal():
    with OperatorKeys(io.StringIO("s"), io.StringIO()) as keys:
        assert not keys.enabled and keys.poll() == []
    assert "[space] EMERGENCY" in legend()
