"""``sim replay`` of an ``onboard run`` / ``onboard eval`` log of the virtual King Spider or Dinosaur.

The episode is rebuilt, not stored: a fresh :class:`~sim.bioloid.world.BioloidWorld` (the
run's robot, wall distance and seed) is driven in lockstep by ``onboard``'s own
:class:`~onboard.robot.robot.Robot` through :class:`TableBus`, which applies each write to
the servo tables as the emulated bus does and advances physics one control period per
SYNC_WRITE. So every tick of the run is sent again in its order: the torque switched on,
and before each episode the smooth move to the initial pose, the operator's carry back to
the start (and the torque limits given back after an overload), then the episode's logged
goal positions (``goals`` of the action records, one DoF vector per tick). Physics is
deterministic, so the AX-S1 readings come out as logged; a replay whose readings differ
(another PyBullet, changed code, a run on the realtime clock) says how much.

A process of the virtual robot lives from the start of a run (or of ``--resume``: a
``resume`` record) to its end, and its world carries over from one episode to the next
(servo temperatures, the IR noise's random stream, the robot where the operator put it). A
replay therefore runs every episode of that stretch before the chosen one, without
pictures: a late episode of a long run takes a while (about the run's physics time).

What a replay needs of the log: the header's ``robot``, ``robot_source`` and ``run_config``
(``wall_distance``, ``seed``, ``pose_seconds``, ``clock``), and per action record
``episode``, ``ir`` and ``goals``; the ``episode`` records say how each episode ended (an
overload: the torque limits are given back before the next).
"""
from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from onboard.formats import read_log

CAMERA = {"distance": 1.0, "yaw": 0.0, "pitch": -20.0}  # m, degrees: beside the robot, which walks to the right
CAMERA_LEAD = 0.15  # m: the camera looks this far ahead of the body, so that the wall comes into view
CAMERA_HEIGHT = 0.06  # m
_COLOURS = {"body": (0.3, 0.3, 0.35, 1.0), "ax_s1": (0.85, 0.2, 0.2, 1.0), "left": (0.95, 0.55, 0.15, 1.0),
            "right": (0.2, 0.65, 0.3, 1.0), "middle": (0.45, 0.45, 0.5, 1.0)}
_WALL_COLOUR = (0.75, 0.75, 0.8, 1.0)


class BioloidReplayError(Exception):
    """A log that cannot be replayed on the virtual Bioloid; the message says why."""


def is_onboard_log(header: dict[str, Any]) -> bool:
    """A log of ``onboard run`` or ``onboard eval`` (a robot's run config in the header)."""
    return "robot" in header and isinstance(header.get("run_config"), dict)


# ------------------------------------------------------------------------------------ the log
@dataclass
class LoggedEpisode:
    """One episode's ticks: ``readings[k]`` (raw centre IR) came before ``goals[k]`` (DoF targets,
    None where the write failed); one reading more than goals when a key or a limit ended it."""

    index: int
    readings: list[int]
    goals: list[list[float] | None]
    end: str  # end_reason of its episode record ("" for one cut off)


@dataclass
class BioloidLog:
    path: Path
    header: dict[str, Any]
    episodes: list[LoggedEpisode]  # the virtual robot's process from its start to the chosen one, in order
    notes: list[str] = field(default_factory=list)

    @property
    def chosen(self) -> LoggedEpisode:
        return self.episodes[-1]

    def seconds(self, control_period: float) -> float:
        """The chosen episode from its first to its last reading (a control period a tick)."""
        return max(0, len(self.chosen.readings) - 1) * control_period


def _segments(records: list[dict[str, Any]]) -> list[list[LoggedEpisode]]:
    """The log's stretches of one virtual robot process each (split at ``resume`` records);
    in each, the episodes in order, their ticks gathered from the action records."""
    segments: list[list[LoggedEpisode]] = [[]]
    current: LoggedEpisode | None = None
    for record in records:
        kind = record["type"]
        if kind == "resume":
            segments.append([])
            current = None
        elif kind == "action":
            if "goals" not in record:
                raise BioloidReplayError("its action records have no goal positions (`goals`, logged since sim replay "
                                         "rebuilds Bioloid episodes): run the episode again with this version, e.g. "
                                         "`onboard eval LOG`")
            if current is None or current.index != record["episode"]:
                current = LoggedEpisode(int(record["episode"]), [], [], "")
                segments[-1].append(current)
            current.readings.extend(int(v) for v in record["ir"])
            current.goals.extend(record["goals"])
        elif kind == "episode":
            if current is not None and current.index == record["index"]:
                current.end = str(record.get("end_reason", ""))
            current = None
    return segments


def load_bioloid_episode(path: str | Path, episode: int | None = None) -> BioloidLog:
    """The chosen episode (default: the last with action records) of an onboard log, with the
    episodes before it that the same virtual robot process ran."""
    path = Path(path)
    contents = read_log(path)
    header = contents.header
    if not is_onboard_log(header):
        raise BioloidReplayError(f"{path}: not a log of `onboard run` or `onboard eval`")
    try:
        segments = _segments(contents.records)
    except BioloidReplayError as exc:
        raise BioloidReplayError(f"{path}: {exc}") from None
    found = [(s, k) for s, segment in enumerate(segments) for k, e in enumerate(segment)
             if episode is None or e.index == episode]
    if not found:
        listed = sorted({e.index for segment in segments for e in segment})
        what = "no action records (yet)" if not listed else \
            f"no actions of episode {episode}; it has episodes {listed[0]}–{listed[-1]}"
        raise BioloidReplayError(f"{path}: {what}")
    s, k = found[-1]  # a re-run episode (after a resume) replaces the cut-off one
    notes = []
    if not contents.complete:
        notes.append(f"{path}: {contents.problem}; replaying what was read before it")
    if header["run_config"].get("clock", "lockstep") != "lockstep":
        notes.append("the run used the realtime clock: its physics followed the wall clock, so the replay (in "
                     "lockstep) shows the logged commands but will not give the logged IR readings")
    if s > 0:
        notes.append(f"episode {segments[s][k].index} was run after a resume: the replay starts there")
    return BioloidLog(path, header, segments[s][:k + 1], notes)


# ------------------------------------------------------------------------------------ the bus
class TableBus:
    """What :class:`~onboard.robot.robot.Robot` needs of a ``DynamixelBus``, on the world's tables:
    writes follow the emulated bus's access rules, and every SYNC_WRITE is a lockstep tick."""

    link, baud = "replay", 0
    retry = None  # the tables always answer: nothing to retry, nothing lost or stale
    comm_errors = stale_replies = 0

    def __init__(self, world, control_period: float) -> None:
        self.world, self.control_period = world, control_period
        self.port_name = "the replayed world"

    def read(self, dxl_id: int, field: tuple[int, int], *, retry=None) -> int:
        address, size = field
        table = self.world.tables[dxl_id]
        with table.lock:
            return int.from_bytes(table.raw[address:address + size], "little")

    def write(self, dxl_id: int, field: tuple[int, int], value: int, *, retry=None) -> None:
        from onboard.robot import ax
        from sim.bioloid.bus import write_bytes

        address, size = field
        targets = self.world.tables.values() if dxl_id == ax.BROADCAST_ID else [self.world.tables[dxl_id]]
        for table in targets:
            write_bytes(table, address, int(value).to_bytes(size, "little"), apply=True)

    def sync_write(self, field: tuple[int, int], values: dict[int, int]) -> None:
        from sim.bioloid.bus import write_bytes

        address, size = field
        for dxl_id, value in values.items():
            write_bytes(self.world.tables[dxl_id], address, int(value).to_bytes(size, "little"), apply=True)
        self.world.step(self.control_period)


# ------------------------------------------------------------------------------------ playback
@dataclass(frozen=True)
class BioloidPlayback:
    frames: int
    seconds: float  # of the chosen episode
    ticks: int  # of the chosen episode
    readings: int  # compared
    mismatches: int  # readings that differ from the logged ones
    first_mismatch: int | None  # the tick of the first
    max_ir_error: int  # the largest |replayed − logged| raw IR


def build_world(log: BioloidLog):
    """The virtual robot of the log's run, as ``sim bioloid`` builds it, and its description."""
    from onboard.robot.description import DescriptionError, load_description
    from sim.bioloid.world import BioloidWorld

    header, cfg = log.header, log.header["run_config"]
    try:
        description = load_description(header.get("robot_source") or header["robot"])
    except DescriptionError:  # the file the run was given is not here: the shipped one of that name
        description = load_description(header["robot"])
    world = BioloidWorld(description.name, wall_distance=float(cfg.get("wall_distance", 0.4)),
                         seed=int(cfg.get("seed", 0)))
    return world, description


def play(log: BioloidLog, world, description, viewer) -> BioloidPlayback:
    """Send the run's ticks again (see the module docstring); ``viewer.frame(world, t)`` sees the
    chosen episode at every tick (t: seconds since its start), after ``viewer.start(world)``."""
    from onboard.robot import ax
    from onboard.robot.robot import Robot

    cfg = log.header["run_config"]
    dt = description.control_period
    robot = Robot(TableBus(world, dt), description)
    max_torques = robot.read_max_torques()
    robot.torque(True)
    overloaded = False
    viewer.start(world)
    frames = mismatches = compared = max_error = 0
    first = None
    for episode in log.episodes:
        chosen = episode is log.chosen
        if overloaded:
            robot.restore_torque_limits(max_torques)
        robot.move_to(description.initial_dof, float(cfg.get("pose_seconds", 2.0)), dt, sleep=False)
        world.carry_to_start()
        if overloaded:
            robot.restore_torque_limits(max_torques)
        for tick, logged in enumerate(episode.readings):
            if chosen:
                replayed = robot.bus.read(description.ir_sensor_id, ax.IR_CENTER)
                compared += 1
                if replayed != logged:
                    mismatches += 1
                    first = tick if first is None else first
                    max_error = max(max_error, abs(replayed - logged))
                viewer.frame(world, tick * dt)
                frames += 1
            if tick < len(episode.goals) and episode.goals[tick] is not None:
                robot.command(np.asarray(episode.goals[tick], dtype=np.float64))
        overloaded = episode.end == "overload"
    chosen = log.chosen
    return BioloidPlayback(frames, log.seconds(dt), len(chosen.goals), compared, mismatches, first, max_error)


def report(command: str, log: BioloidLog, result: BioloidPlayback) -> None:
    """The replay's notes on standard error: readings that differ from the logged ones."""
    if result.mismatches:
        print(f"{command}: warning: the replay does not reproduce the logged IR readings: {result.mismatches} of "
              f"{result.readings} differ, from tick {result.first_mismatch} on (up to {result.max_ir_error} raw); "
              "another PyBullet, changed code or robot description, or a realtime run?", file=sys.stderr)


# ------------------------------------------------------------------------------------ pictures
def decorate(world) -> None:
    """The checkered floor of the humanoid replays, the robot's left parts orange and right parts
    green, the AX-S1 red and the wall light grey: visual only, no physics."""
    import pybullet as p

    from sim.humanoid.replay import add_floor

    client, body = world.client, world.body
    add_floor(client)
    for link in range(-1, p.getNumJoints(body, physicsClientId=client)):
        name = "body" if link < 0 else p.getJointInfo(body, link, physicsClientId=client)[12].decode()
        side = next((s for s in ("left", "right") if s in name), "ax_s1" if name == "ax_s1" else
                    "body" if link < 0 or name == "torso" else "middle")
        p.changeVisualShape(body, link, rgbaColor=_COLOURS[side], physicsClientId=client)
    # the wall has no visual shape of its own: PyBullet draws its collision box, in this colour
    p.changeVisualShape(world.wall, -1, rgbaColor=_WALL_COLOUR, physicsClientId=client)


def follow(world) -> tuple[float, float, float]:
    """Where the camera looks: a little ahead of the body (toward the wall), at a fixed height."""
    position = world.base_pose()[0]
    return (float(position[0]) + CAMERA_LEAD, float(position[1]), CAMERA_HEIGHT)
