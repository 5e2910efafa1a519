"""Real-time scheduling of the deadline threads (onboard.realtime)."""
from __future__ import annotations

import os
import threading

import pytest

from onboard import realtime

linux_only = pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="no POSIX scheduling here")


def _fifo_permitted() -> bool:
    result: list[bool] = []

    def probe() -> None:
        result.append(realtime.request_fifo(1).fifo)

    thread = threading.Thread(target=probe)
    thread.start()
    thread.join()
    return result[0]


def _in_a_thread(call):
    """Run ``call(native_id)`` in a fresh thread and return (its result, the thread's policy then)."""
    out: dict = {}

    def body() -> None:
        out["result"] = call(threading.get_native_id())
        out["policy"] = os.sched_getscheduler(0)

    thread = threading.Thread(target=body)
    thread.start()
    thread.join()
    return out["result"], out["policy"]


def test_priority_zero_asks_for_nothing():
    granted = realtime.request_fifo(0)
    assert not granted.fifo and "not asked for" in str(granted)


@pytest.mark.parametrize("priority", [-1, 100])
def test_a_priority_outside_1_to_99_is_refused(priority):
    with pytest.raises(ValueError, match="1..99"):
        realtime.request_fifo(priority)


@linux_only
def test_a_thread_runs_in_fifo_and_goes_back_to_normal():
    if not _fifo_permitted():
        pytest.skip("no permission for SCHED_FIFO on this machine")
    granted, policy = _in_a_thread(lambda tid: realtime.request_fifo(7))
    assert granted.fifo and str(granted) == "SCHED_FIFO priority 7" and policy == os.SCHED_FIFO

    def and_back(tid):
        realtime.request_fifo(7)
        realtime.request_normal()

    _, policy = _in_a_thread(and_back)
    assert policy == os.SCHED_OTHER


@linux_only
def test_another_thread_is_set_by_its_native_id():
    if not _fifo_permitted():
        pytest.skip("no permission for SCHED_FIFO on this machine")
    ready, done = threading.Event(), threading.Event()
    seen: list[int] = []

    def worker() -> None:
        ready.set()
        done.wait()
        seen.append(os.sched_getscheduler(0))

    thread = threading.Thread(target=worker)
    thread.start()
    ready.wait()
    assert realtime.request_fifo(5, thread.native_id).fifo
    done.set()
    thread.join()
    assert seen == [os.SCHED_FIFO]


@linux_only
def test_without_permission_it_stays_normal_and_says_how_to_get_it(monkeypatch):
    def refuse(*args):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    granted = realtime.request_fifo(20)
    assert not granted.fifo
    assert str(granted).startswith("normal priority (no permission") and "CAP_SYS_NICE" in str(granted)


def test_a_frozen_heap_is_not_walked_by_later_collections():
    import gc

    keep = [[i] for i in range(50_000)]  # objects alive at "start-up"
    try:
        realtime.freeze_heap()
        assert gc.get_freeze_count() >= len(keep)  # in the permanent generation: no collection walks them
    finally:
        gc.unfreeze()
