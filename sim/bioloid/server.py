"""The virtual Bioloid: a PyBullet robot behind an emulated Dynamixel bus on a pty.

    with VirtualBioloid("king-spider", clock="lockstep") as robot:
        port = PortHandler(robot.port)          # the real dynamixel_sdk, unchanged
        ...

Clocks:
- ``realtime``: physics advances with the wall clock, as a robot does, in a thread; with
  ``rt_priority`` the bus's serving thread runs in SCHED_FIFO at that priority and the physics
  just below it (:mod:`onboard.realtime`), so that, like hardware, the robot answers on time
  however busy the machine is;
- ``lockstep``: physics advances one control period per tick, a tick being each SYNC_WRITE
  or ACTION on the bus (the 10 Hz loop ends every cycle with one sync write), so learning
  and tests run as fast as the machine allows and are repeatable.

Controllers (``controller``): none (``port`` is the bus itself, as through a USB2Dynamixel),
``cm5`` (a CM-5 in manage mode in front of the bus: ``port`` is its serial cable at 57 600
baud; see :mod:`sim.bioloid.cm5`) or ``cm5-manage-only`` (one that never enters
pass-through). The controller's byte time is wall time on both clocks.

The operator's eyes (``on_event``): after every lockstep tick (every 10 ms of realtime
physics) the first wall touch, the first fall and the first turn-over since the last
:meth:`carry_to_start` are reported as ``on_event("wall")`` / ``on_event("fell")`` /
``on_event("over")``, from the physics thread. In lockstep the tick runs in the bus thread
before it serves the next packet, so a client gets the reply to its next read only after the
event of the tick its sync write started was reported.
"""
from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Callable

from onboard import realtime
from sim.bioloid.bus import EmulatedBus
from sim.bioloid.cm5 import VirtualCM5
from sim.bioloid.faults import Faults
from sim.bioloid.robots import kit_name
from sim.bioloid.world import BioloidWorld

CLOCKS = ("realtime", "lockstep")
CONTROLLERS = ("cm5", "cm5-manage-only")
_REALTIME_CHUNK = 0.01  # s of simulated time per physics call in realtime mode
_BUS_SHARE_S = 0.001  # realtime mode, physics behind the wall clock: the pause after each call, for the bus


class VirtualBioloid:
    """World + bus + clock; a context manager. ``port`` is the device path to open."""

    def __init__(self, robot: str = "king-spider", *, clock: str = "lockstep", control_period: float = 0.1,
                 wall_distance: float = 0.4, faults: Faults | None = None, seed: int = 0,
                 link_dir: str | Path | None = None, controller: str | None = None,
                 on_event: Callable[[str], None] | None = None, rt_priority: int = 0) -> None:
        robot = kit_name(robot)  # a description file stands for the kit it describes
        if clock not in CLOCKS:
            raise ValueError(f"clock: {clock!r}; choose one of {', '.join(CLOCKS)}")
        if controller not in (None, *CONTROLLERS):
            raise ValueError(f"controller: {controller!r}; choose one of {', '.join(CONTROLLERS)}")
        if not control_period > 0:
            raise ValueError(f"control_period must be > 0 s, got {control_period}")
        self.robot, self.clock, self.control_period = robot, clock, control_period
        self.world = BioloidWorld(robot, wall_distance=wall_distance, seed=seed)
        self.faults = faults or Faults()
        # realtime clock: the bus thread at rt_priority, the physics just below it (onboard.realtime)
        self.rt_priority = rt_priority if clock == "realtime" else 0
        self.scheduling: realtime.Scheduling | None = None  # the physics thread's (the bus thread asks on each plug)
        self.bus = EmulatedBus(self.world.tables, faults=self.faults,
                               on_tick=self._tick if clock == "lockstep" else None, link_dir=link_dir,
                               rt_priority=self.rt_priority)
        self.controller = (VirtualCM5(self.bus, enters_pass_through=controller == "cm5")
                           if controller else None)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._physics_lock = threading.Lock()
        self.lag_s = 0.0  # realtime mode: how far physics fell behind the wall clock at worst
        self.on_event = on_event
        self._reported: set[str] = set()

    @property
    def port(self) -> str:
        """What a client opens: the controller's serial cable, or the bus."""
        return self.controller.path if self.controller else self.bus.path

    def start(self) -> str:
        path = self.bus.start()
        if self.controller:
            path = self.controller.start()
        if self.clock == "realtime":
            realtime.freeze_heap()  # a full collection would hold the GIL, and the bus, for tens of ms
            self._thread = threading.Thread(target=self._run_realtime, name="bioloid-physics", daemon=True)
            self._thread.start()
            if self.rt_priority:
                self.scheduling = realtime.request_fifo(max(1, self.rt_priority - 1), self._thread.native_id)
        return path

    def tick(self, periods: int = 1) -> None:
        """Advance physics by whole control periods (lockstep; also usable from tests)."""
        for _ in range(periods):
            self._tick()

    def _tick(self) -> None:
        with self._physics_lock:
            self.world.step(self.control_period)
            self._watch()

    def _watch(self) -> None:
        if self.on_event is None:
            return
        for event, happened in (("wall", self.world.touching_wall), ("fell", self.world.fallen),
                                ("over", self.world.turned_over)):
            if event not in self._reported and happened():
                self._reported.add(event)
                self.on_event(event)

    def carry_to_start(self) -> None:
        """Put the robot back at its start in front of the wall (see BioloidWorld.carry_to_start)
        and watch for a new wall touch, fall and turn-over."""
        with self._physics_lock:
            self.world.carry_to_start()
            self._reported.clear()

    def _run_realtime(self) -> None:
        start_wall, start_sim = time.monotonic(), self.world.sim_time
        while not self._stop.is_set():
            behind = (time.monotonic() - start_wall) - (self.world.sim_time - start_sim)
            if behind > 0:
                with self._physics_lock:
                    self.world.step(_REALTIME_CHUNK)
                    self._watch()
                self.lag_s = max(self.lag_s, behind - _REALTIME_CHUNK)
                # PyBullet holds the GIL for a whole step: a thread that catches up step after step
                # would leave the bus's serving thread none, and the client's packets time out
                self._stop.wait(_BUS_SHARE_S)
            else:
                self._stop.wait(-behind)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        if self.controller:
            self.controller.stop()
        self.bus.stop()
        self.world.close()

    def __enter__(self) -> "VirtualBioloid":
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
