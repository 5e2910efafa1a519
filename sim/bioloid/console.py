"""``sim bioloid``: run a virtual Bioloid until interrupted; faults switch at run time.

The device path is the first line of standard output, so another terminal (or a script)
can hand it to ``onboard run --port`` or ``firmware-tools``; the second line gives the
virtual IR sensor's calibration (``ir-calibration {json}``). Commands read from standard
input, one per line::

    unplug | plug                      pull / reconnect the cable (same device path)
    faults drop=0.1,corrupt=0.05,latency=0.002,late=0.1,late_next=1,late_by=0.05,silent=3+7
                                       (faults none: clear; late: replies that come after the timeout)
    overheat ID on|off  |  overload ID on|off
    place DISTANCE_M                   put the AX-S1's face that far from the wall (IR calibration)
    carry                              put the robot back at its start in front of the wall
    status | quit

A bad command (a typo, an ID that is not one of the robot's AX-12s, a distance outside 0–10 m)
gets one ``error: ...`` line on standard error; the robot runs on and ``quit`` always works.
``--robot`` is a kit name or a robot description file with one kit's servo and IR sensor IDs.

Standard output is for programs: after the two first lines it carries only ``carried`` (the
answer to ``carry``) and the operator's events, ``event wall`` (the robot touched the wall),
``event fell`` and ``event over`` (it turned over), each the first since the last carry.
Everything else goes to standard error.

It also stops when the process that started it dies (``onboard run`` killed with -9).
"""
from __future__ import annotations

import json
import math
import os
import signal
import sys
import threading

from sim.bioloid.faults import SWITCHABLE, Faults
from sim.bioloid.robots import IR_CALIBRATION
from sim.bioloid.server import VirtualBioloid


USAGE = ("use unplug, plug, faults SPEC|none, overheat ID on|off, overload ID on|off, place DISTANCE_M, carry, "
         "status or quit")


def _servo_id(robot: VirtualBioloid, text: str) -> int:
    """The ID of one of the robot's AX-12s (the AX-S1 neither heats nor overloads)."""
    ids = robot.world.robot.servo_ids
    if not text.isdigit() or int(text) not in ids:
        raise ValueError(f"{text} is not an AX-12 of the virtual {robot.robot}; its servos are IDs "
                         f"{ids[0]}–{ids[-1]}")
    return int(text)


def _distance(text: str) -> float:
    try:
        distance = float(text)
    except ValueError:
        distance = math.nan
    if not 0 < distance < 10:  # False for nan
        raise ValueError(f"place {text}: give the distance from the AX-S1 to the wall in metres, 0–10")
    return distance


def _apply(robot: VirtualBioloid, line: str) -> str | None:
    words = line.split()
    if not words:
        return None
    command, args = words[0], words[1:]
    if command == "unplug":
        robot.bus.unplug()
        return "unplugged"
    if command == "plug":
        robot.bus.plug()
        return f"plugged back at {robot.port}"
    if command == "faults" and len(args) == 1:
        new = Faults() if args[0] == "none" else Faults.from_spec(args[0])
        for name in SWITCHABLE:
            setattr(robot.faults, name, getattr(new, name))
        return f"faults: {robot.faults}"
    if command in ("overheat", "overload") and len(args) == 2 and args[1] in ("on", "off"):
        inject = robot.world.inject_overheat if command == "overheat" else robot.world.inject_overload
        inject(_servo_id(robot, args[0]), args[1] == "on")
        return f"{command} {args[0]} {args[1]}"
    if command == "place" and len(args) == 1:
        robot.world.set_wall_distance(_distance(args[0]))
        return f"wall distance {robot.world.distance_to_wall():.3f} m"
    if command == "carry" and not args:
        robot.carry_to_start()
        _emit("carried")
        return None
    if command == "status" and not args:
        return f"t = {robot.world.sim_time:.2f} s, wall distance {robot.world.distance_to_wall():.3f} m, faults {robot.faults}"
    raise ValueError(f"unknown command {line.strip()!r}; {USAGE}")


_stdout_lock = threading.Lock()


def _emit(line: str) -> None:
    """One line for the program that started us (from the bus or the command thread)."""
    with _stdout_lock:
        print(line, flush=True)


class GuiMirror:
    """The robot live in the PyBullet GUI: a kinematic copy in a GUI client of its own, posed from
    the simulated world (whose client stays DIRECT) about 20 times a second, the camera beside it."""

    FRAME_S = 0.05

    def __init__(self, world, connection: int | None = None) -> None:
        """``connection``: PyBullet's GUI (default), or DIRECT for a check without a display."""
        import types

        import pybullet as p

        from sim.bioloid.replay import CAMERA, decorate
        from sim.bioloid.world import WALL_HALF_EXTENTS

        self.client = p.connect(p.GUI if connection is None else connection)
        if self.client < 0:
            raise RuntimeError("the PyBullet GUI did not open")
        c = self.client
        p.configureDebugVisualizer(p.COV_ENABLE_GUI, 0, physicsClientId=c)
        p.configureDebugVisualizer(p.COV_ENABLE_RENDERING, 0, physicsClientId=c)  # build the scene without drawing
        self.body = p.loadURDF(str(world.robot.urdf_path), physicsClientId=c)
        wall = p.createMultiBody(0, p.createCollisionShape(p.GEOM_BOX, halfExtents=WALL_HALF_EXTENTS, physicsClientId=c),
                                 basePosition=world.wall_position(), physicsClientId=c)
        decorate(types.SimpleNamespace(client=c, body=self.body, wall=wall))
        p.configureDebugVisualizer(p.COV_ENABLE_RENDERING, 1, physicsClientId=c)
        self.camera = CAMERA

    def close(self) -> None:
        import pybullet as p

        if p.isConnected(self.client):
            p.disconnect(self.client)

    def show(self, world) -> bool:
        """Pose the copy as the world is now; False once the window has been closed."""
        import pybullet as p

        from sim.bioloid.replay import follow

        c = self.client
        if not p.isConnected(c):
            return False
        position, orientation = world.base_pose()
        joints, angles = world.joint_pose()
        try:
            p.resetBasePositionAndOrientation(self.body, position.tolist(), orientation.tolist(), physicsClientId=c)
            p.resetJointStatesMultiDof(self.body, joints, [[q] for q in angles], physicsClientId=c)
            p.resetDebugVisualizerCamera(self.camera["distance"], self.camera["yaw"], self.camera["pitch"],
                                         follow(world), physicsClientId=c)
        except p.error:  # the window was closed between the check and the calls
            return False
        return True


def gui_problem() -> str | None:
    """Why ``--gui`` cannot show the robot here (no display), or None."""
    from sim.humanoid.replay import display_problem

    return display_problem()


def serve(robot_name: str, clock: str, control_period: float, wall_distance: float, faults: Faults, seed: int,
          link_dir: str | None, controller: str | None = None, gui: bool = False, rt_priority: int = 0) -> int:
    if gui and (problem := gui_problem()):
        print(f"sim bioloid: --gui needs a display ({problem}); run without --gui, or render a logged episode "
              "headless with `sim replay LOG --out motion.gif`", file=sys.stderr)
        return 2
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    with VirtualBioloid(robot_name, clock=clock, control_period=control_period, wall_distance=wall_distance,
                        faults=faults, seed=seed, link_dir=link_dir, controller=controller,
                        on_event=lambda event: _emit(f"event {event}"), rt_priority=rt_priority) as robot:
        if robot.scheduling and not robot.scheduling.fifo:
            print(f"sim bioloid: the virtual robot runs at {robot.scheduling}", file=sys.stderr, flush=True)
        if sys.stdin.isatty():  # for a person at a terminal; a program that started us announces us itself
            print(f"virtual {robot_name} ({clock} clock) on {robot.port}; Ctrl-C or 'quit' stops it", file=sys.stderr,
                  flush=True)
        _emit(robot.port)
        # The virtual AX-S1 comes calibrated: its curve, in the form of onboard's [ir_calibration].
        _emit("ir-calibration " + json.dumps(IR_CALIBRATION))

        def read_commands() -> None:  # end of input does not stop the robot: only quit, Ctrl-C or SIGTERM
            for line in sys.stdin:
                if line.strip() == "quit":
                    done.set()
                    return
                try:
                    reply = _apply(robot, line)
                except ValueError as exc:  # a bad command: it says what to type
                    reply = f"error: {exc}"
                except Exception as exc:  # anything else must not end this thread: it is the one that reads quit
                    reply = f"error: {line.strip()!r} failed: {type(exc).__name__}: {exc}"
                if reply:
                    print(reply, file=sys.stderr, flush=True)

        if sys.stdin is not None and not sys.stdin.closed:
            threading.Thread(target=read_commands, daemon=True).start()
        parent = os.getppid()

        def watch_parent() -> None:  # a parent killed with -9 must not leave the robot running
            while not done.wait(0.5):
                if os.getppid() != parent:
                    done.set()

        threading.Thread(target=watch_parent, daemon=True).start()
        try:
            if gui:  # the main thread draws; closing the window stops the robot like 'quit'
                mirror = GuiMirror(robot.world)
                while not done.wait(GuiMirror.FRAME_S) and mirror.show(robot.world):
                    pass
            else:
                done.wait()
        except KeyboardInterrupt:
            pass
    return 0
