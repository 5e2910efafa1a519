"""Start the virtual Bioloid (``sim bioloid``) as a separate process.

``onboard`` never imports PyBullet: the simulator runs in its own process and is reached
through its emulated Dynamixel bus, exactly like a real robot on a serial port.

The :class:`VirtualOperator` does for the virtual robot what the operator does by hand for
a real one, through the simulator's standard input and output: between episodes it carries
the robot back to its start in front of the wall, and during one it presses "touched the
wall", "abort" (the robot turned over) and, for robots whose falls the operator reports,
"fell" when the simulator sees that happen. In lockstep the simulator reports an
event before it answers the next read, so the key arrives at the same tick in every run.
"""
from __future__ import annotations

import importlib.util
import json
import os
import select
import subprocess
import sys
import time


class SimulatorMissing(RuntimeError):
    pass


class VirtualRobotProcess:
    """``with VirtualRobotProcess("king-spider") as port: ...`` (the port path); the virtual
    IR sensor's calibration is in ``ir_calibration`` once started. With ``controller="cm5"``
    the port is a virtual CM-5's serial cable (57 600 baud, manage mode at start); ``faults``
    switches the bus's faults on from power-on (``drop=0.02,corrupt=0.01``)."""

    def __init__(self, robot: str, *, clock: str = "lockstep", control_period: float = 0.1,
                 wall_distance: float = 0.4, seed: int = 0, controller: str | None = None, faults: str | None = None,
                 startup_timeout: float = 60.0) -> None:
        self.args = ["--robot", robot, "--clock", clock, "--control-period", str(control_period),
                     "--wall-distance", str(wall_distance), "--seed", str(seed)]
        if controller:
            self.args += ["--controller", controller]
        if faults:  # the bus's faults from power-on (sim.bioloid.faults syntax), e.g. for a soak
            self.args += ["--faults", faults]
        self.startup_timeout = startup_timeout
        self.process: subprocess.Popen | None = None
        self.port = ""
        self.ir_calibration: dict | None = None  # the virtual sensor's curve, as sim bioloid reports it
        self._pending = b""  # bytes of standard output not yet split into lines

    def __enter__(self) -> str:
        if importlib.util.find_spec("sim") is None or importlib.util.find_spec("pybullet") is None:
            raise SimulatorMissing("the virtual Bioloid needs the simulator: install it with "
                                   "`pip install '.[sim]'` in the checkout (or use --port for a real robot)")
        self.process = subprocess.Popen([sys.executable, "-m", "sim.cli", "bioloid", *self.args],
                                        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        deadline = time.monotonic() + self.startup_timeout
        self.port = self.read_line(self.startup_timeout) or ""
        second = self.read_line(max(0.0, deadline - time.monotonic())) or ""
        if second.startswith("ir-calibration "):
            self.ir_calibration = json.loads(second.split(" ", 1)[1])
        while not (self.port and os.path.exists(self.port)):
            if self.process.poll() is not None or time.monotonic() > deadline:
                self.__exit__()
                raise SimulatorMissing("the virtual Bioloid did not start: `sim bioloid` says why just above (run it "
                                       "by hand to see more)")
            time.sleep(0.05)
        return self.port

    def send(self, command: str) -> None:
        self.process.stdin.write(command + "\n")
        self.process.stdin.flush()

    def read_line(self, timeout: float) -> str | None:
        """The next line of the simulator's standard output, or None after ``timeout`` s (0: only
        what has arrived). Raw reads of the pipe, so select() sees everything not yet consumed."""
        deadline = time.monotonic() + timeout
        fd = self.process.stdout.fileno()
        while b"\n" not in self._pending:
            left = deadline - time.monotonic()
            if not select.select([fd], [], [], max(0.0, left))[0]:
                return None
            chunk = os.read(fd, 4096)
            if not chunk:  # the simulator exited
                return None
            self._pending += chunk
        line, self._pending = self._pending.split(b"\n", 1)
        return line.decode().strip()

    def __exit__(self, *exc_info: object) -> None:
        if self.process is None:
            return
        if self.process.poll() is None:
            try:
                self.send("quit")
                self.process.wait(timeout=10)
            except (OSError, subprocess.TimeoutExpired):
                self.process.kill()
                self.process.wait()
        self.process = None


class VirtualOperator:
    """The operator's part for the virtual robot (see the module docstring): ``prepare_episode``
    before the start key, ``poll`` every tick beside the keyboard's."""

    EVENTS = {"event wall": "wall", "event fell": "fell", "event over": "abort"}

    def __init__(self, robot: VirtualRobotProcess, *, presses_fell: bool, timeout: float = 60.0) -> None:
        self.robot, self.presses_fell, self.timeout = robot, presses_fell, timeout

    def prepare_episode(self) -> None:
        """Carry the robot back to its start; events of the last episode are dropped."""
        self.robot.send("carry")
        deadline = time.monotonic() + self.timeout
        while (line := self.robot.read_line(max(0.0, deadline - time.monotonic()))) != "carried":
            if line is None:
                raise SimulatorMissing("the virtual Bioloid did not put the robot back at its start; "
                                       "run `sim bioloid` by hand to see why")

    def poll(self) -> list[str]:
        keys = []
        while (line := self.robot.read_line(0.0)) is not None:
            key = self.EVENTS.get(line)
            if key in ("wall", "abort") or (key == "fell" and self.presses_fell):
                keys.append(key)
        return keys
