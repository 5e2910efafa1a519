"""See an acquired motion again (Fig. 9): ``sim replay`` renders a logged episode headless,
``sim view`` shows the robot in the PyBullet GUI.

A replay rebuilds the episode from a ``sim run`` log instead of storing images: from
``env.reset()`` it runs, for each logged action of the episode, the motion
``space.motion(u, x, d_n_x)`` of the logged u and D_N(x), with x the replayed env's own
state. The physics is deterministic and every reset rebuilds the world, so x equals the
logged x bit for bit; a replay warns when it drifts by more than ``DRIFT_TOLERANCE``
(another PyBullet, or changed code). What a replay needs of the log:

* header: ``condition``, ``task`` (names), ``env_config`` or ``env`` (``EnvConfig.to_dict()``;
  sim.humanoid.runner names it ``env``), ``agent_config`` (``AgentConfig.to_dict()``) and
  ``bfset`` (``BFSet.to_payload()``), the last two as ``onboard.runlog.open_run_log`` writes them;
* per action a record of type ``"action"`` with ``episode``, ``x`` (the state the action
  started from), ``u`` and ``d_n_x``; ``t``, ``action``, ``R`` and ``duration`` go unused.
  A run may log the actions of some episodes only (``sim run --action-records``).

Frames are taken at a fixed rate: frame k at the first 5 ms control-period boundary at or
after k/fps, so an episode of T s gives floor(T·fps) + 1 frames. The camera stands beside
the robot (it walks to the right of the image) and follows the torso over a checkered
floor of 0.1 m squares; the floor and the colours are visual only (no collision shape), so
they change nothing in the physics. Left limbs are orange, right limbs green.

``sim view`` does not render into the simulated world: HumanoidWorld's client is DIRECT, so
the GUI client holds a kinematic copy of the robot that is posed at every frame, in real
time. Without a log it shows the task's start pose.
"""
from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import math
import os
import shutil
import subprocess
import sys
import textwrap
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from onboard.cliargs import EXIT_BAD_INPUT, EXIT_FAULT, whole
from onboard.formats import FormatError, read_log
from sim.conditions import CONDITIONS, CONTROL_PERIOD
from sim.humanoid.tasks import TASKS, TERMS

# pybullet (and so sim.humanoid.env, world) is imported where it is used: `sim --help` builds
# these parsers, and importing pybullet prints a banner and costs a client library load.

DRIFT_TOLERANCE = 1e-6  # max |x_replayed − x_logged| before a replay warns
DEFAULT_FPS = 25.0
BIOLOID_FPS = 10.0  # the virtual Bioloid advances one 0.1 s control tick at a time in lockstep
VIEW_FPS = 20.0  # the GUI takes three calls of ≈16 ms a frame
CAMERA = {"distance": 0.75, "yaw": 0.0, "pitch": -15.0}  # m, degrees: beside the robot, slightly above
CAMERA_HEIGHT = 0.12  # m: the camera looks at the torso's x, y at this fixed height
_FLOOR_TILE = 3.0  # m: pybullet_data's plane.obj (30 m, 15 checker tiles) scaled by 0.1
_FLOOR_TILES = 5  # per side: a 15 m square of 0.1 m squares
_FLOOR_LIFT = 0.001  # m: above the collision plane, whose own grey visual would show through
_COLOURS = {"torso": (0.3, 0.3, 0.35, 1.0), "head": (0.3, 0.3, 0.35, 1.0),
            "l": (0.95, 0.55, 0.15, 1.0), "r": (0.2, 0.65, 0.3, 1.0)}
_SIM_HEADER = ("condition", "task", "agent_config", "bfset")
_ENV_KEYS = ("env_config", "env")  # either names the EnvConfig
_ACTION_FIELDS = ("x", "u", "d_n_x")

_HELP_WIDTH = 79  # the descriptions are wrapped here: the raw formatter keeps the examples' lines
REPLAY_HELP = "render a logged episode headless to a GIF, an MP4 or PNG frames (Fig. 9); --terms: where its return went"
VIEW_HELP = "show the humanoid, or a logged episode, in the PyBullet GUI"


class ReplayError(Exception):
    """A log that cannot be replayed, or an output that cannot be written; the message says why."""


# ------------------------------------------------------------------------------------ the log
@dataclass
class LoggedEpisode:
    path: Path
    header: dict[str, Any]
    episode: Any  # as the log numbers it
    actions: list[dict[str, Any]]
    notes: list[str] = field(default_factory=list)


def load_episode(path: str | os.PathLike, episode: Any = None) -> LoggedEpisode:
    """The action records of one episode of a ``sim run`` log (default: the last episode).
    A log cut off mid-record gives the actions read before the cut, with a note."""
    path = Path(path)
    contents = read_log(path)
    missing = [k for k in _SIM_HEADER if k not in contents.header]
    if not any(k in contents.header for k in _ENV_KEYS):
        missing.insert(2, "env_config")
    if missing:
        raise ReplayError(f"{path}: not a `sim run` log (its header has no {', '.join(missing)}); "
                          "only a simulated run's log can be replayed")
    actions = [r for r in contents.records if r["type"] == "action"]
    if not actions:
        raise ReplayError(f"{path}: no action records (yet); nothing to replay")
    if any("episode" not in r for r in actions):
        raise ReplayError(f"{path}: action records without an episode number; not a `sim run` log")
    chosen_episode = actions[-1]["episode"] if episode is None else episode
    chosen = [r for r in actions if r["episode"] == chosen_episode]
    if not chosen:
        episodes = sorted({r["episode"] for r in actions})
        listed = episodes if len(episodes) <= 12 else [*episodes[:6], "…", *episodes[-3:]]
        raise ReplayError(f"{path}: no actions of episode {episode} (a run logs those of the episodes its "
                          f"--action-records picks); it has those of {len(episodes)} episode(s): "
                          f"{', '.join(map(str, listed))}")
    for i, record in enumerate(chosen):
        lacking = [k for k in _ACTION_FIELDS if k not in record]
        if lacking:
            raise ReplayError(f"{path}: action {i} of episode {chosen_episode} has no {', '.join(lacking)}; "
                              "replay needs x, u and d_n_x of every action")
    notes = []
    if not contents.complete:
        notes.append(f"{path}: {contents.problem}; replaying the {len(chosen)} action(s) of episode "
                     f"{chosen_episode} read before it")
    return LoggedEpisode(path, contents.header, chosen_episode, chosen, notes)


def rebuild(header: dict[str, Any]):
    """The HumanoidEnv and the ActionSpace of a ``sim run`` log's header."""
    from onboard.actions import build_action_space
    from onboard.agent import AgentConfig
    from onboard.bfset import BFSet
    from sim.humanoid.env import env_from_config

    try:
        env = env_from_config(next(header[k] for k in _ENV_KEYS if k in header))
        config = AgentConfig.from_dict(header["agent_config"])
        space = build_action_space(config.actions, BFSet.from_payload(header["bfset"], "the log's BF set"))
    except (KeyError, TypeError, ValueError) as exc:
        raise ReplayError(f"the log's header does not describe an environment and agent of this version: {exc!r}") \
            from None
    return env, space


# ------------------------------------------------------------------------------------ playback
class Viewer(Protocol):
    def start(self, world) -> None: ...  # right after the reset, before any physics step

    def frame(self, world, t: float) -> None: ...


@dataclass(frozen=True)
class Playback:
    frames: int
    seconds: float  # simulated
    actions: int  # replayed
    drift: float  # max |x − logged x| at the start of the replayed actions
    drift_action: int | None  # the first action whose start state drifted past DRIFT_TOLERANCE
    end: str | None  # why the replayed episode ended ("time", "return"); None: it goes on
    ret: float = 0.0  # the replayed return: Σ terms − fall_penalty
    terms: dict[str, float] = field(default_factory=dict)  # each term of r (tasks.TERMS) integrated
    fall_penalty: float = 0.0
    falls: tuple[tuple[float, tuple[str, ...]], ...] = ()  # (start time, links) of each action charged


class _FrameClock:
    """Shows the world to the viewer at the first control-period boundary at or after each k/fps."""

    def __init__(self, env, viewer: Viewer, fps: float) -> None:
        self.env, self.viewer, self.fps, self.frames = env, viewer, fps, 0

    def __call__(self) -> None:
        if self.env.t >= self.frames / self.fps - 1e-9:
            self.viewer.frame(self.env.world, self.env.t)
            self.frames += 1


class _Filmed:
    """A motion that ticks the clock at the start of each period: the moment inside
    HumanoidEnv.run at which the world sits on a period boundary."""

    __slots__ = ("motion", "clock", "n_periods")

    def __init__(self, motion, clock: _FrameClock) -> None:
        self.motion, self.clock, self.n_periods = motion, clock, motion.n_periods

    def target(self, period: int, x: np.ndarray) -> np.ndarray:
        self.clock()
        return self.motion.target(period, x)


def play(env, space, actions: list[dict[str, Any]], viewer: Viewer, fps: float) -> Playback:
    """Run the logged actions from ``env.reset()``, showing frames to ``viewer`` at ``fps``."""
    if not 0 < fps <= 1 / CONTROL_PERIOD:
        raise ValueError(f"fps {fps}: must lie in (0, {1 / CONTROL_PERIOD:g}], one frame per control period at most")
    x = env.reset()
    viewer.start(env.world)
    clock = _FrameClock(env, viewer, fps)
    drift, drift_action, end, replayed = 0.0, None, None, 0
    terms, fall_penalty, falls = dict.fromkeys(TERMS, 0.0), 0.0, []
    for record in actions:
        if end is not None:
            break
        logged = np.asarray(record["x"], dtype=np.float64)
        if logged.shape != x.shape:
            raise ReplayError(f"action {replayed}: the logged x has {logged.size} values, the env's state "
                              f"{x.size}; the log does not belong to this environment")
        gap = float(np.max(np.abs(x - logged)))
        if gap > DRIFT_TOLERANCE and drift_action is None:
            drift_action = replayed
        drift = max(drift, gap)
        motion = space.motion(np.asarray(record["u"], dtype=np.float64), x, float(record["d_n_x"]))
        started = env.t
        _, x, _, info = env.run(_Filmed(motion, clock))
        for name, value in info.terms.items():
            terms[name] += value
        fall_penalty += info.fall_penalty
        falls.extend((started, links) for links in info.falls)
        end = info.end
        replayed += 1
    clock()  # the state the last action ended in
    return Playback(clock.frames, env.t, replayed, drift, drift_action, end, env.episode_return, terms, fall_penalty,
                    tuple(falls))


def terms_lines(result: Playback, task, episode: Any, listed_falls: int = 6) -> list[str]:
    """The replayed return split into the task's terms of r (those it weights) and its falls:
    how many actions each fall penalty was charged in, and when the first of them started."""
    ended = {"time": "the time limit", "return": "the return floor", None: "not yet"}[result.end]
    lines = [f"episode {episode}: return {result.ret:.3f} over {result.seconds:.2f} s ({result.actions} actions; "
             f"ended: {ended})"]
    weights = task.weights()
    lines += [f"  {name.replace('_', ' '):<10} {result.terms[name]:+10.4f}" for name in TERMS if weights[name]]
    lines.append(f"  {'falls':<10} {-result.fall_penalty:+10.4f}")
    for fall in task.falls:
        starts = [t for t, links in result.falls if links == fall.links]
        when = ", ".join(f"{t:.2f}" for t in starts[:listed_falls]) + (" ..." if len(starts) > listed_falls else "")
        lines.append(f"    {'/'.join(fall.links)} ({fall.penalty:g} each): {len(starts)} of {result.actions} "
                     f"actions" + (f", starting at {when} s" if starts else ""))
    return lines


# ------------------------------------------------------------------------------------ pictures
def add_floor(client: int) -> None:
    """A checkered floor of 0.1 m squares, visual only: no collision shape, no physics."""
    import pybullet as p
    import pybullet_data

    floor = os.path.join(pybullet_data.getDataPath(), "plane.obj")
    scale = _FLOOR_TILE / 30.0
    shape = p.createVisualShape(p.GEOM_MESH, fileName=floor, meshScale=(scale, scale, 1.0), physicsClientId=client)
    half = (_FLOOR_TILES - 1) / 2
    tiles = [((i - half) * _FLOOR_TILE, (j - half) * _FLOOR_TILE, _FLOOR_LIFT)
             for i in range(_FLOOR_TILES) for j in range(_FLOOR_TILES)]
    texture = p.loadTexture(os.path.join(pybullet_data.getDataPath(), "checker_blue.png"), physicsClientId=client)
    for tile in p.createMultiBody(0, -1, shape, batchPositions=tiles, physicsClientId=client):
        p.changeVisualShape(tile, -1, textureUniqueId=texture, physicsClientId=client)


def decorate(client: int, body: int) -> None:
    """The checkered floor and colours per side, visual only: no collision shape, no physics."""
    import pybullet as p

    add_floor(client)
    for link in range(-1, p.getNumJoints(body, physicsClientId=client)):
        name = "torso" if link < 0 else p.getJointInfo(body, link, physicsClientId=client)[12].decode()
        colour = _COLOURS.get(name) or _COLOURS[name.split("_")[0]]
        p.changeVisualShape(body, link, rgbaColor=colour, physicsClientId=client)


def camera_target(torso: tuple[float, float, float]) -> tuple[float, float, float]:
    return (torso[0], torso[1], CAMERA_HEIGHT)


def _decorate_humanoid(world) -> None:
    decorate(world.client, world.body)


def _follow_humanoid(world) -> tuple[float, float, float]:
    return camera_target(world.base()[0])


class TinyCamera:
    """Headless images with PyBullet's TinyRenderer (≈28 ms per 320×240 frame, SPEC §3.1),
    from a camera beside the robot that follows it: ``follow(world)`` is the point it looks
    at, ``view`` its distance and angles, ``dress(world)`` adds the floor and colours at the
    start (by default the humanoid's)."""

    def __init__(self, width: int = 320, height: int = 240, *, follow=_follow_humanoid, dress=_decorate_humanoid,
                 view: dict[str, float] = CAMERA) -> None:
        import pybullet as p

        self.width, self.height = width, height
        self.follow, self.dress, self.view = follow, dress, view
        self._projection = p.computeProjectionMatrixFOV(45.0, width / height, 0.01, 20.0)

    def start(self, world) -> None:
        self.dress(world)

    def image(self, world) -> np.ndarray:
        """The current picture, (height, width, 3) uint8 RGB."""
        import pybullet as p

        v = self.view
        view = p.computeViewMatrixFromYawPitchRoll(self.follow(world), v["distance"], v["yaw"], v["pitch"], 0.0, 2)
        _, _, rgba, _, _ = p.getCameraImage(self.width, self.height, view, self._projection,
                                            renderer=p.ER_TINY_RENDERER, flags=p.ER_NO_SEGMENTATION_MASK,
                                            physicsClientId=world.client)
        return np.reshape(np.asarray(rgba, dtype=np.uint8), (self.height, self.width, 4))[:, :, :3].copy()


def _pillow():
    try:
        from PIL import Image
    except ImportError:
        raise ReplayError("Pillow is needed for .gif and PNG frames: pip install pillow") from None
    return Image


class _PngFolder:
    def __init__(self, folder: Path) -> None:
        self.image = _pillow()
        folder.mkdir(parents=True, exist_ok=True)
        for old in folder.glob("frame_*.png"):  # a shorter replay must not leave frames of a longer one
            old.unlink()
        self.folder, self.count = folder, 0

    def add(self, rgb: np.ndarray) -> None:
        self.image.fromarray(rgb).save(self.folder / f"frame_{self.count:05d}.png")
        self.count += 1

    def close(self) -> None:
        pass


class _GifFile:
    """Frames kept as palette images (a third of RGB) and written at close; GIF delays are in
    10 ms units, so 25 fps plays exactly, other rates to the nearest 10 ms."""

    def __init__(self, path: Path, fps: float) -> None:
        self.image = _pillow()
        path.parent.mkdir(parents=True, exist_ok=True)
        self.file = open(path, "wb")  # fail now, not after the replay
        self.fps, self.frames = fps, []

    def add(self, rgb: np.ndarray) -> None:
        self.frames.append(self.image.fromarray(rgb).convert("P", palette=self.image.Palette.ADAPTIVE))

    def close(self) -> None:
        with self.file:
            if self.frames:
                self.frames[0].save(self.file, format="GIF", save_all=True, append_images=self.frames[1:],
                                    duration=round(1000 / self.fps), loop=0)


class _Mp4File:
    """H.264 through an ffmpeg process that reads raw RGB frames on its standard input."""

    def __init__(self, path: Path, fps: float, size: tuple[int, int]) -> None:
        ffmpeg = shutil.which("ffmpeg")
        if ffmpeg is None:
            raise ReplayError("no ffmpeg on PATH to write .mp4; use --out motion.gif or --out frames/ instead")
        path.parent.mkdir(parents=True, exist_ok=True)
        open(path, "wb").close()  # fail now, not after the replay
        self.path = path
        self.process = subprocess.Popen(
            [ffmpeg, "-loglevel", "error", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{size[0]}x{size[1]}",
             "-r", f"{fps:g}", "-i", "-", "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2",  # yuv420p wants even sizes
             "-pix_fmt", "yuv420p", "-c:v", "libx264", str(path)],
            stdin=subprocess.PIPE, stderr=subprocess.PIPE)

    def add(self, rgb: np.ndarray) -> None:
        try:
            self.process.stdin.write(rgb.tobytes())
        except BrokenPipeError:
            self.close()  # raises with ffmpeg's reason

    def close(self) -> None:
        if self.process.stdin.closed:
            return
        try:
            self.process.stdin.close()
        except BrokenPipeError:
            pass
        rc = self.process.wait()
        if rc != 0:
            reason = self.process.stderr.read().decode(errors="replace").strip().splitlines()
            raise ReplayError(f"ffmpeg failed (exit {rc}) writing {self.path}: "
                              f"{reason[-1] if reason else 'no message'}")


def open_output(out: str, fps: float, size: tuple[int, int]):
    """The frame sink ``--out`` names: a .gif, an .mp4, or a folder of numbered PNGs."""
    path = Path(out)
    suffix = path.suffix.lower()
    above = next(a for a in (path, *path.parents) if a.exists())
    if above != path and not above.is_dir():  # the OS would say "File exists" of the mkdir
        raise ReplayError(f"cannot write --out {out}: {above} is not a folder")
    try:
        if suffix == ".gif":
            return _GifFile(path, fps)
        if suffix == ".mp4":
            return _Mp4File(path, fps, size)
        if suffix and not out.endswith(("/", os.sep)) and not path.is_dir():
            raise ReplayError(f"--out {out}: write a .gif or an .mp4 file, or name a folder for PNG frames "
                              "(e.g. frames/)")
        return _PngFolder(path)
    except OSError as exc:
        raise ReplayError(f"cannot write --out {out}: {exc.strerror or exc}") from None


class StripImage:
    """Evenly spaced frames of an episode side by side, the time under each (the paper's Figs.
    9, 15, 17): frame k is the first one shown at or after k·T/(n − 1), T the episode's length."""

    GAP = 4  # px of white between frames
    LABEL_HEIGHT = 22  # px of the band with the times

    def __init__(self, path: Path, seconds: float, count: int) -> None:
        self.image = _pillow()
        if path.suffix.lower() != ".png":
            raise ReplayError(f"--strip {path}: the strip is one PNG image; name a .png file")
        path.parent.mkdir(parents=True, exist_ok=True)
        open(path, "wb").close()  # fail now, not after the replay
        self.path = path
        self.times = [seconds * k / (count - 1) for k in range(count)]
        self.frames: list[tuple[float, np.ndarray]] = []

    def wants(self, t: float) -> bool:
        return len(self.frames) < len(self.times) and t >= self.times[len(self.frames)] - 1e-9

    def add(self, rgb: np.ndarray, t: float) -> None:
        self.frames.append((t, rgb))

    def close(self) -> None:
        """Write the frames taken (fewer than asked when the replay ended early)."""
        if not self.frames:
            return
        from PIL import ImageDraw

        height, width = self.frames[0][1].shape[:2]
        n = len(self.frames)
        strip = self.image.new("RGB", (n * width + (n - 1) * self.GAP, height + self.LABEL_HEIGHT), "white")
        draw = ImageDraw.Draw(strip)
        for k, (t, rgb) in enumerate(self.frames):
            left = k * (width + self.GAP)
            strip.paste(self.image.fromarray(rgb), (left, 0))
            label = f"{t:.1f} s"
            box = draw.textbbox((0, 0), label)
            draw.text((left + (width - (box[2] - box[0])) / 2, height + (self.LABEL_HEIGHT - (box[3] - box[1])) / 2 - 1),
                      label, fill="black")
        strip.save(self.path)


class Recording:
    """A viewer that renders a frame only when the video (every frame shown) or the strip wants it."""

    def __init__(self, camera: TinyCamera, sink=None, strip: StripImage | None = None) -> None:
        self.camera, self.sink, self.strip = camera, sink, strip

    def start(self, world) -> None:
        self.camera.start(world)

    def frame(self, world, t: float) -> None:
        for_strip = self.strip is not None and self.strip.wants(t)
        if self.sink is None and not for_strip:
            return
        rgb = self.camera.image(world)
        if self.sink is not None:
            self.sink.add(rgb)
        if for_strip:
            self.strip.add(rgb, t)

    def close(self) -> None:
        for output in (self.sink, self.strip):
            if output is not None:
                output.close()


class Paced:
    """Passes on the frames at the first moment at or after each k/fps (a viewer shown every tick)."""

    def __init__(self, viewer, fps: float) -> None:
        self.viewer, self.fps, self.shown = viewer, fps, 0

    def start(self, world) -> None:
        self.viewer.start(world)

    def frame(self, world, t: float) -> None:
        if t >= self.shown / self.fps - 1e-9:
            self.viewer.frame(world, t)
            self.shown += 1


# ------------------------------------------------------------------------------------ sim replay
def _fps(text: str) -> float:
    value = float(text)
    if not 0 < value <= 1 / CONTROL_PERIOD:
        raise argparse.ArgumentTypeError(f"must lie in (0, {1 / CONTROL_PERIOD:g}] (one frame per 5 ms period at most)")
    return value


def _size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: write WIDTHxHEIGHT, e.g. 320x240") from None
    if not (16 <= width <= 4096 and 16 <= height <= 4096):
        raise argparse.ArgumentTypeError(f"{text!r}: width and height must lie in [16, 4096]")
    return width, height


def _strip_count(text: str) -> int:
    value = int(text)
    if not 2 <= value <= 16:
        raise argparse.ArgumentTypeError("must lie in [2, 16]")
    return value


def add_replay_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = textwrap.fill(
        "Render one episode of a run log headless with PyBullet's TinyRenderer (about 30 ms a 320x240 frame), as in "
        "Figs. 9, 15 and 17 of the paper: a `sim run` or `sim eval` log of the humanoid, or an `onboard run` or "
        "`onboard eval` log of the virtual King Spider or Dinosaur. The episode is rebuilt, not stored. Humanoid: "
        "from the reset, every logged action's motion is run again; the physics is deterministic, and a replay whose "
        f"states drift from the logged ones by more than {DRIFT_TOLERANCE:g} says so. Bioloid: the virtual robot "
        "is driven in lockstep with the logged goal positions, tick by tick, from the start of the run (the "
        "episodes before the chosen one are run without pictures), and a replay whose IR readings differ from "
        "the logged ones says so. The camera stands beside the robot and follows it (the Bioloid's wall in view). "
        "A log still being written, or cut off, replays as far as it goes.", _HELP_WIDTH)
    parser.epilog = textwrap.fill(
        "--out decides the format: NAME.gif (Pillow), NAME.mp4 (needs an ffmpeg on PATH) or a folder of numbered "
        "PNGs (frame_00000.png ...; old frame_*.png in it are replaced). --strip writes one PNG of evenly spaced "
        "frames side by side with the time under each. --terms prints the humanoid episode's return split into "
        "its task's terms of r (Sect. 7.1.3: move, rotation, turn, planar, step cost) and its fall penalties, with "
        "the actions charged and when they started; it needs no --out. Give --out, --strip, --terms or several.",
        _HELP_WIDTH) + (
        "\n\nexamples:\n"
        "  sim replay logs/humanoid-5dof-grid-crawl-dcob-seed0-20250101T120000Z.msgpack --out motion.gif\n"
        "  sim replay LOG --episode 0 --out first.gif           # the first episode, before learning\n"
        "  sim replay LOG --out frames/ --fps 50 --size 640x480\n"
        "  sim replay LOG --strip strip.png --strip-frames 6   # one picture, as Fig. 9\n"
        "  sim replay LOG --episode 990 --terms                # where the return went: terms and falls\n"
        "  sim replay logs/king-spider-dcob-seed0-eval-20250101T120000Z.msgpack --out crawl.mp4 --strip crawl.png")
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("log", help="a run log of `sim run`/`sim eval`, or of `onboard run`/`onboard eval` on the "
                                    "virtual robot")
    parser.add_argument("--episode", type=whole(0), metavar="N",
                        help="which episode (default: the last one whose actions the log holds)")
    parser.add_argument("--out", metavar="PATH", help="motion.gif, motion.mp4 or a folder such as frames/")
    parser.add_argument("--strip", metavar="PNG", help="one image of evenly spaced frames with their times")
    parser.add_argument("--strip-frames", type=_strip_count, default=8, metavar="N",
                        help="frames in the strip, 2-16 (default: 8)")
    parser.add_argument("--fps", type=_fps, metavar="FPS",
                        help=f"frames per simulated second (default: {DEFAULT_FPS:g} for the humanoid; the Bioloid's "
                             f"{BIOLOID_FPS:g}, one per control tick, is also its most)")
    parser.add_argument("--size", type=_size, default=(320, 240), metavar="WxH",
                        help="image size in pixels (default: 320x240)")
    parser.add_argument("--terms", action="store_true",
                        help="print the return split into the task's reward terms and falls (humanoid logs)")
    parser.add_argument("--quiet", action="store_true",
                        help="no progress bar (it is drawn only on a terminal anyway)")
    parser.set_defaults(func=cmd_replay)


def _report_playback(command: str, logged: LoggedEpisode, result: Playback) -> None:
    """The replay's notes on standard error: drift, and an episode that ends early or not at all."""
    if result.drift_action is not None:
        print(f"{command}: warning: the replayed state drifts from the logged one from action {result.drift_action} "
              f"on (max |dx| {result.drift:.3g} > {DRIFT_TOLERANCE:g}); another PyBullet or changed code?",
              file=sys.stderr)
    if result.end is not None and result.actions < len(logged.actions):
        print(f"{command}: warning: the replayed episode ended ({result.end}) after {result.actions} of the "
              f"{len(logged.actions)} logged actions", file=sys.stderr)
    if result.end is None:
        print(f"{command}: note: episode {logged.episode} stops at t = {result.seconds:.3f} s, before its end "
              "(the run was stopped there, or is still being written)", file=sys.stderr)


def _outputs(args: argparse.Namespace, fps: float, seconds: float, camera: TinyCamera) -> Recording:
    """The video and the strip asked for; the strip spans the frames at ``fps`` up to the last one."""
    shown = math.floor(seconds * fps + 1e-6) / fps
    strip = StripImage(Path(args.strip), shown, args.strip_frames) if args.strip else None
    return Recording(camera, open_output(args.out, fps, args.size) if args.out else None, strip)


def _replay_humanoid(args: argparse.Namespace) -> tuple[str, Recording]:
    logged = load_episode(args.log, args.episode)
    for note in logged.notes:
        print(f"sim replay: note: {note}", file=sys.stderr)
    fps = args.fps or DEFAULT_FPS
    env, space = rebuild(logged.header)
    with env:
        recording = _outputs(args, fps, sum(float(r.get("duration", 0.0)) for r in logged.actions),
                             TinyCamera(*args.size))
        from sim.progress import progress_bar

        bar = progress_bar(len(logged.actions), f"episode {logged.episode}", quiet=args.quiet, unit="action",
                           iterable=logged.actions)
        try:
            result = play(env, space, bar, recording, fps)
        finally:
            bar.close()
            recording.close()
    _report_playback("sim replay", logged, result)
    if args.terms:
        print("\n".join(terms_lines(result, env.task, logged.episode)))
    return (f"{result.frames} frames of episode {logged.episode} ({result.actions} actions, {result.seconds:.2f} s) "
            f"at {fps:g} fps, {args.size[0]}x{args.size[1]}; max |x - logged x| {result.drift:.3g}"), recording


def _replay_bioloid(args: argparse.Namespace) -> tuple[str, Recording]:
    from sim.bioloid import replay as bioloid

    fps = args.fps or BIOLOID_FPS
    if fps > BIOLOID_FPS:
        raise ReplayError(f"--fps {fps:g}: the virtual Bioloid moves one control tick at a time, at most "
                          f"{BIOLOID_FPS:g} frames a second")
    logged = bioloid.load_bioloid_episode(args.log, args.episode)
    for note in logged.notes:
        print(f"sim replay: note: {note}", file=sys.stderr)
    if len(logged.episodes) > 1:
        print(f"sim replay: note: running the {len(logged.episodes) - 1} episode(s) before it first (the virtual robot "
              "carries over from one episode to the next)", file=sys.stderr)
    world, description = bioloid.build_world(logged)
    with world:
        camera = TinyCamera(*args.size, follow=bioloid.follow, dress=bioloid.decorate, view=bioloid.CAMERA)
        recording = _outputs(args, fps, logged.seconds(description.control_period), camera)
        try:
            result = bioloid.play(logged, world, description, Paced(recording, fps))
        finally:
            recording.close()
    bioloid.report("sim replay", logged, result)
    same = "as logged" if not result.mismatches else f"{result.mismatches} of {result.readings} differ"
    return (f"{result.frames} ticks of episode {logged.chosen.index} ({logged.chosen.end or 'cut off'}, "
            f"{result.seconds:.1f} s) at {fps:g} fps, {args.size[0]}x{args.size[1]}; IR readings {same}"), recording


def _is_onboard_log(path: str) -> bool:
    from sim.bioloid.replay import is_onboard_log

    try:
        return is_onboard_log(read_log(path).header)
    except FormatError:
        return False  # the humanoid path says what is wrong with the file


def cmd_replay(args: argparse.Namespace) -> int:
    from sim.bioloid.replay import BioloidReplayError

    if not (args.out or args.strip or args.terms):
        print("sim replay: give --out (a .gif, an .mp4 or a folder), --strip (a .png), --terms or several",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    onboard_log = _is_onboard_log(args.log)
    if onboard_log and args.terms:
        print(f"sim replay: --terms splits a humanoid's reward into its terms; {args.log} is a Bioloid log, whose "
              "reward is the IR sensor's alone: leave --terms out", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        summary, recording = (_replay_bioloid if onboard_log else _replay_humanoid)(args)
    except (ReplayError, BioloidReplayError, FormatError) as exc:
        print(f"sim replay: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as exc:
        print(f"sim replay: cannot write {args.out or args.strip}: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.out or args.strip:
        print(f"{args.out or args.strip}: {summary}")
    if recording.strip is not None:
        times = ", ".join(f"{t:.1f}" for t, _ in recording.strip.frames)
        print(f"{args.strip}: {len(recording.strip.frames)} frames side by side, at {times} s")
    return 0


# ------------------------------------------------------------------------------------ sim view
def display_problem() -> str | None:
    """Why no GUI can open here, or None. PyBullet's own GUI connect ends the whole process
    when the X server is unreachable, so the display is opened once with Xlib first."""
    display = os.environ.get("DISPLAY")
    if not display:
        return "$DISPLAY is not set"
    try:
        xlib = ctypes.CDLL(ctypes.util.find_library("X11") or "libX11.so.6")
    except OSError:
        return "libX11 is not installed"
    xlib.XOpenDisplay.restype = ctypes.c_void_p
    xlib.XOpenDisplay.argtypes = [ctypes.c_char_p]
    xlib.XCloseDisplay.argtypes = [ctypes.c_void_p]
    handle = xlib.XOpenDisplay(None)
    if not handle:
        return f"cannot open the X display {display!r}"
    xlib.XCloseDisplay(handle)
    return None


class GuiMirror:
    """A GUI client with a kinematic copy of the robot, posed from the simulated world at every
    frame and paced to real time; the camera follows the torso from the side."""

    def __init__(self) -> None:
        import pybullet as p

        from sim.humanoid import model

        self.client = p.connect(p.GUI)
        if self.client < 0:
            raise ReplayError("the PyBullet GUI did not open; use `sim replay LOG --out motion.gif` instead")
        p.configureDebugVisualizer(p.COV_ENABLE_GUI, 0, physicsClientId=self.client)
        # every GUI call waits for the window to draw (≈16 ms): build the scene with drawing off
        p.configureDebugVisualizer(p.COV_ENABLE_RENDERING, 0, physicsClientId=self.client)
        self.body = p.loadURDF(str(model.urdf_path()), physicsClientId=self.client)
        self.joints = list(range(model.N_JOINTS))
        decorate(self.client, self.body)
        p.configureDebugVisualizer(p.COV_ENABLE_RENDERING, 1, physicsClientId=self.client)
        self.started = 0.0

    def start(self, world) -> None:
        self.started = time.monotonic()

    def frame(self, world, t: float) -> None:
        import pybullet as p

        c = self.client
        pos, orn, _, _ = world.base()
        p.resetBasePositionAndOrientation(self.body, pos, orn, physicsClientId=c)
        # one call for all joints, three calls a frame in all
        p.resetJointStatesMultiDof(self.body, self.joints, [[q] for q in world.q], physicsClientId=c)
        # fixed angles: getDebugVisualizerCamera answers a frame late, so keeping the user's would fight them
        p.resetDebugVisualizerCamera(CAMERA["distance"], CAMERA["yaw"], CAMERA["pitch"], camera_target(pos),
                                     physicsClientId=c)
        delay = self.started + t - time.monotonic()
        if delay > 0:
            time.sleep(delay)

    def wait_closed(self) -> None:
        import pybullet as p

        while p.isConnected(self.client):
            time.sleep(0.1)


def add_view_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = textwrap.fill(
        "Show the simulated humanoid in the PyBullet GUI: a condition's DoF configuration in a task's start pose, "
        "or, with --log, one episode of a `sim run` log replayed in real time (as `sim replay` rebuilds it). "
        "While the episode plays, the camera follows the torso from the side; afterwards drag to turn it and "
        "scroll to zoom. Close the window or press Ctrl-C to end. "
        "Needs a display ($DISPLAY); without one, `sim replay` renders the same motion to a file.", _HELP_WIDTH)
    parser.epilog = (
        "examples:\n"
        "  sim view                                  # 5dof-grid standing, at the start of crawl\n"
        "  sim view --condition 4dof-grid --task turn\n"
        "  sim view --log LOG                        # the last episode of a run\n"
        "  sim view --log LOG --episode 0")
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("--condition", choices=[c.name for c in CONDITIONS],
                        help="the DoF configuration to show (default: 5dof-grid; with --log: the log's)")
    parser.add_argument("--task", choices=list(TASKS),
                        help="whose start pose to show (default: the condition's crawl task; with --log: the log's)")
    parser.add_argument("--log", help="a run log written by `sim run`: replay one of its episodes")
    parser.add_argument("--episode", type=whole(0), metavar="N", help="with --log: which episode (default: the last)")
    parser.set_defaults(func=cmd_view)


def cmd_view(args: argparse.Namespace) -> int:
    if args.episode is not None and args.log is None:
        print("sim view: --episode needs --log", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.log is not None and (args.condition or args.task):
        print("sim view: with --log the condition and the task are the log's; drop --condition/--task", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        if args.log is not None:
            logged = load_episode(args.log, args.episode)
            env, space = rebuild(logged.header)
        else:
            from sim.humanoid.env import HumanoidEnv

            logged, space = None, None
            env = HumanoidEnv(args.condition or "5dof-grid", args.task)
    except (ReplayError, FormatError) as exc:
        print(f"sim view: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    with env:
        problem = display_problem()
        if problem:
            print(f"sim view: no display ({problem}); render the motion headless instead: "
                  "sim replay LOG --out motion.gif", file=sys.stderr)
            return EXIT_FAULT  # the machine, not the input
        try:
            gui = GuiMirror()
            result = play(env, space, logged.actions if logged else [], gui, VIEW_FPS)
            if logged:
                _report_playback("sim view", logged, result)
            gui.wait_closed()
        except ReplayError as exc:  # the GUI did not open
            print(f"sim view: {exc}", file=sys.stderr)
            return EXIT_FAULT
        except KeyboardInterrupt:
            pass
    return 0
