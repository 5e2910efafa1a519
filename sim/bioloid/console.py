"""``sim bioloid``: run a virtual Bioloid until interrupted; faults switch at run time.

The device path is the first line of standard output, so another terminal (or a script)
can hand it to ``onboard run --port`` or ``firmware-tools``; the second line gives the
virtual IR sensor's calibration (``ir-calibration {json}``). Commands read from standard
input, one per line::

    unplug | plug                      pull / reconnect the cable (same device path)
    faults drop=0.1,corrupt=0.05,latency=0.002,silent=3+7   (faults none: clear)
    overheat ID on|off  |  overload ID on|off
    place DISTANCE_M                   put the AX-S1's face that far from the wall (IR calibration)
    carry                              put the robot back at its start in front of the wall
    status | quit

Standard output is for programs: after the two first lines it carries only ``carried`` (the
answer to ``carry``) and the operator's events, ``event wall`` (the robot touched the wall),
``event fell`` and ``event over`` (it turned over), each the first since the last carry.
Everything else goes to standard error.

It also stops when the process that started it dies (``onboard run`` killed with -9).
"""
from __future__ import annotations

import json
import os
import signal
import sys
import threading

from sim.bioloid.faults import Faults
from sim.bioloid.robots import IR_CALIBRATION
from sim.bioloid.server import VirtualBioloid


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
        for name in ("drop_status", "corrupt_checksum", "extra_latency_s", "silent_ids"):
            setattr(robot.faults, name, getattr(new, name))
        return f"faults: {robot.faults}"
    if command in ("overheat", "overload") and len(args) == 2 and args[1] in ("on", "off"):
        inject = robot.world.inject_overheat if command == "overheat" else robot.world.inject_overload
        inject(int(args[0]), args[1] == "on")
        return f"{command} {args[0]} {args[1]}"
    if command == "place" and len(args) == 1:
        robot.world.set_wall_distance(float(args[0]))
        return f"wall distance {robot.world.distance_to_wall():.3f} m"
    if command == "carry" and not args:
        robot.carry_to_start()
        _emit("carried")
        return None
    if command == "status":
        return f"t = {robot.world.sim_time:.2f} s, wall distance {robot.world.distance_to_wall():.3f} m, faults {robot.faults}"
    raise ValueError(f"unknown command {line.strip()!r}; use unplug, plug, faults SPEC|none, "
                     "overheat ID on|off, overload ID on|off, place DISTANCE_M, carry, status or quit")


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
          link_dir: str | None, controller: str | None = None, gui: bool = False) -> int:
    if gui and (problem := gui_problem()):
        print(f"sim bioloid: --gui needs a display ({problem}); run without --gui, or render a logged episode "
              "headless with `sim replay LOG --out motion.gif`", file=sys.stderr)
        return 2
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    with VirtualBioloid(robot_name, clock=clock, control_period=control_period, wall_distance=wall_distance,
                        faults=faults, seed=seed, link_dir=link_dir, controller=controller,
                        on_event=lambda event: _emit(f"event {event}")) as robot:
        _emit(robot.port)
        # The virtual AX-S1 comes calibrated: its curve, in the form of onboard's [ir_calibration].
        _emit("ir-calibration " + json.dumps(IR_CALIBRATION))
        print(f"virtual {robot_name} ({clock} clock) on {robot.port}; Ctrl-C or 'quit' stops it", file=sys.stderr)

        def read_commands() -> None:  # end of input does not stop the robot: only quit, Ctrl-C or SIGTERM
            for line in sys.stdin:
                if line.strip() == "quit":
                    done.set()
                    return
                try:
                    reply = _apply(robot, line)
                except ValueError as exc:
                    reply = f"error: {exc}"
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
