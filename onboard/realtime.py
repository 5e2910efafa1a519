"""Real-time scheduling for the threads that keep a deadline (the 10 Hz loop; the virtual
robot's bus and physics, which stand in for hardware).

Under Linux's default scheduler a thread that wakes from its sleep waits behind whatever else
runs: with two CPU-burning processes on a 2-core laptop, the 10 Hz loop's ticks then start a
median 5 ms and at worst about 100 ms late (measured: README, "Real-time scheduling"). A thread in
``SCHED_FIFO`` runs as soon as it wakes, ahead of every normal process, which is what robot
controllers on a desktop OS do (ros2_control asks for it the same way). It needs permission:
root, ``CAP_SYS_NICE`` (``sudo setcap cap_sys_nice+ep $(readlink -f $(which python3))``) or an
``rtprio`` limit (``@realtime - rtprio 50`` in ``/etc/security/limits.conf``). Without it the
thread keeps the normal policy, and :func:`request_fifo` says so in one line. The kernel's
real-time throttling (``/proc/sys/kernel/sched_rt_runtime_us``: 95 % by default) leaves the
rest of the machine some time even if such a thread spun.

The other pause of a Python loop is the garbage collector's: a full collection walks every
object the process holds (107 000 after ``onboard run``'s start-up, 52 000 in the virtual
robot), holding the GIL for 80–140 ms on a loaded 2-core machine: one such pause made the only
late tick of a 20-minute soak. :func:`freeze_heap` moves the start-up objects out of the
collector's sight (``gc.freeze``); a collection then walks only what was made since.
"""
from __future__ import annotations

import gc
import os
from typing import NamedTuple

MAX_PRIORITY = 99  # SCHED_FIFO priorities are 1..99; 0 means "do not ask"
WHY_NOT = ("no permission for real-time scheduling (root, CAP_SYS_NICE or an rtprio limit; see the README, "
           "\"Real-time scheduling\"), so a busy machine may delay ticks")


class Scheduling(NamedTuple):
    fifo: bool  # the thread runs in SCHED_FIFO
    text: str  # for the console: "SCHED_FIFO priority 20", or why it stays at normal priority

    def __str__(self) -> str:
        return self.text


def request_fifo(priority: int, native_id: int = 0) -> Scheduling:
    """Put a thread (``native_id``: its ``threading.get_native_id()``; 0: the calling thread)
    into ``SCHED_FIFO`` at ``priority`` (1..99; 0 leaves it alone)."""
    if not 0 <= priority <= MAX_PRIORITY:
        raise ValueError(f"real-time priority: 0 (off) or 1..{MAX_PRIORITY}, got {priority}")
    if priority == 0:
        return Scheduling(False, "normal priority (real-time scheduling not asked for)")
    if not hasattr(os, "sched_setscheduler"):
        return Scheduling(False, "normal priority (this system has no SCHED_FIFO)")
    try:
        os.sched_setscheduler(native_id, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        return Scheduling(False, f"normal priority ({WHY_NOT})")
    except OSError as exc:
        return Scheduling(False, f"normal priority (SCHED_FIFO refused: {exc.strerror})")
    return Scheduling(True, f"SCHED_FIFO priority {priority}")


def request_normal(native_id: int = 0) -> None:
    """Back to the normal policy (after the deadline work: saving logs needs no priority)."""
    if hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(native_id, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass


def freeze_heap() -> None:
    """Collect once, then exempt every object alive now from later collections (call it once
    the start-up is done, before the deadline work begins)."""
    gc.collect()
    gc.freeze()
