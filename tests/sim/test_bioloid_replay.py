"""`sim replay` of `onboard run` logs of the virtual Bioloid: the episode rebuilt in lockstep from
the logged goal positions gives the logged IR readings, one frame per tick of a moving robot, a
strip of evenly spaced frames, clear errors for logs that cannot be replayed; `sim bioloid
--gui` without a display, and its mirror posed like the world (on a DIRECT client: no display here)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from onboard.formats import LogWriter, read_log
from sim.bioloid import replay as bioloid
from sim.humanoid import replay

PIL = pytest.importorskip("PIL.Image")

SECONDS = 3.0  # two short episodes of the virtual King Spider


@pytest.fixture(scope="module")
def log_path(tmp_path_factory) -> Path:
    """A real `onboard run` on the virtual King Spider (its own `sim bioloid` process, lockstep)."""
    folder = tmp_path_factory.mktemp("ks")
    done = subprocess.run([sys.executable, "-m", "onboard.cli", "run", "--auto-start", "--episodes", "2",
                           "--max-episode-seconds", str(SECONDS), "--seed", "1", "--log-dir", str(folder)],
                          capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr
    return next(folder.glob("*.msgpack"))


def readings(path: Path, episode: int) -> list[int]:
    return [v for r in read_log(path).records if r["type"] == "action" and r["episode"] == episode for v in r["ir"]]


def run_replay(argv: list[str]) -> int:
    parser = replay.argparse.ArgumentParser(prog="sim")
    replay.add_replay_arguments(parser)
    return replay.cmd_replay(parser.parse_args(argv))


def rewrite(source: Path, target: Path, change) -> Path:
    """A copy of the log whose records pass through ``change(record) -> record``."""
    contents = read_log(source)
    header = {k: v for k, v in contents.header.items() if k not in ("type", "format", "version")}
    with LogWriter(target, header) as log:
        for record in contents.records:
            record = change(dict(record))
            log.write(record.pop("type"), **record)
    return target


def test_every_tick_is_a_frame_and_the_ir_readings_are_the_logged_ones(log_path, tmp_path, capsys):
    out = tmp_path / "frames"
    assert run_replay([str(log_path), "--out", f"{out}/", "--size", "96x72"]) == 0
    frames = sorted(out.glob("frame_*.png"))
    assert len(frames) == len(readings(log_path, 1)) == round(SECONDS / 0.1)  # the last episode, a frame a tick
    images = [np.asarray(PIL.open(f)) for f in frames]
    assert all(im.shape == (72, 96, 3) for im in images)
    assert all(im.std() > 10 for im in images)  # pictures, not blank
    assert np.abs(images[0].astype(int) - images[-1]).mean() > 1.0
    captured = capsys.readouterr()
    assert "IR readings as logged" in captured.out
    assert "running the 1 episode(s) before it first" in captured.err
    assert "warning" not in captured.err


def test_the_body_moves_in_the_replayed_frames(log_path):
    logged = bioloid.load_bioloid_episode(log_path, 0)

    class Positions:
        def __init__(self):
            self.seen = []

        def start(self, world):
            pass

        def frame(self, world, t):
            self.seen.append((t, world.base_pose()[0].copy()))

    viewer = Positions()
    world, description = bioloid.build_world(logged)
    with world:
        result = bioloid.play(logged, world, description, viewer)
    assert result.mismatches == 0 and result.readings == len(readings(log_path, 0))
    times = [t for t, _ in viewer.seen]
    assert times == pytest.approx([0.1 * k for k in range(len(times))])
    path = np.array([p for _, p in viewer.seen])
    assert np.linalg.norm(path[-1, :2] - path[0, :2]) > 0.005 or np.ptp(path[:, 2]) > 0.005  # it moved


def test_a_reading_that_differs_is_reported(log_path, tmp_path, capsys):
    def change(record):
        if record["type"] == "action" and record["episode"] == 1 and record["ir"]:
            record["ir"] = [record["ir"][0] + 7] + record["ir"][1:]
        return record

    changed = rewrite(log_path, tmp_path / "changed.msgpack", change)
    assert run_replay([str(changed), "--strip", str(tmp_path / "s.png"), "--size", "32x24"]) == 0
    err = capsys.readouterr().err
    assert "does not reproduce the logged IR readings" in err and "up to 7 raw" in err


def test_strip_of_a_bioloid_episode(log_path, tmp_path, capsys):
    strip = tmp_path / "strip.png"
    assert run_replay([str(log_path), "--episode", "0", "--strip", str(strip), "--strip-frames", "7",
                       "--size", "80x60"]) == 0
    image = np.asarray(PIL.open(strip))
    gap, band = replay.StripImage.GAP, replay.StripImage.LABEL_HEIGHT
    assert image.shape == (60 + band, 7 * 80 + 6 * gap, 3)
    frames = [image[:60, k * (80 + gap):k * (80 + gap) + 80] for k in range(7)]
    assert all(f.std() > 10 for f in frames)
    last = capsys.readouterr().out.strip().splitlines()[-1]
    times = [float(v) for v in last.split(" at ")[1].removesuffix(" s").split(", ")]
    shown = 0.1 * (len(readings(log_path, 0)) - 1)
    assert last.startswith(f"{strip}: 7 frames side by side") and len(times) == 7
    assert times[0] == 0.0 and times[-1] == pytest.approx(shown, abs=0.051)


def test_terms_are_refused_for_a_bioloid_log(log_path, capsys):
    """Its reward is the IR sensor's, with no terms to split: one line, exit 2."""
    assert run_replay([str(log_path), "--terms"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("sim replay: --terms splits a humanoid's reward") and err.endswith("leave --terms out")
    assert "\n" not in err


def test_a_log_without_goal_positions_is_refused(log_path, tmp_path, capsys):
    def drop_goals(record):
        record.pop("goals", None)
        return record

    old = rewrite(log_path, tmp_path / "old.msgpack", drop_goals)
    assert run_replay([str(old), "--out", str(tmp_path / "m.gif")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("sim replay: ") and "have no goal positions" in err and len(err.splitlines()) == 1


def test_a_missing_episode_and_too_many_frames_a_second(log_path, tmp_path, capsys):
    assert run_replay([str(log_path), "--episode", "5", "--out", str(tmp_path / "m.gif")]) == 2
    assert "no actions of episode 5; it has episodes 0–1" in capsys.readouterr().err
    assert run_replay([str(log_path), "--fps", "25", "--out", str(tmp_path / "m.gif")]) == 2
    assert "at most 10 frames a second" in capsys.readouterr().err


def test_gui_without_a_display_says_so_in_one_line():
    env = {k: v for k, v in os.environ.items() if k != "DISPLAY"}
    done = subprocess.run([sys.executable, "-m", "sim.cli", "bioloid", "--gui"], capture_output=True, text=True,
                          env=env, timeout=300)
    assert done.returncode == 2
    lines = [line for line in done.stderr.splitlines() if not line.startswith("pybullet build time")]
    assert lines == ["sim bioloid: --gui needs a display ($DISPLAY is not set); run without --gui, or render a "
                     "logged episode headless with `sim replay LOG --out motion.gif`"]
    assert done.stdout == ""


def test_the_gui_mirror_is_posed_like_the_world():
    import pybullet as p

    from sim.bioloid.console import GuiMirror
    from sim.bioloid.world import BioloidWorld, hold_pose

    with BioloidWorld("king-spider") as world:
        for dxl_id in (7, 8, 9):  # lift three legs a little
            world.tables[dxl_id].set_value("goal_position", 600)
        hold_pose(world)
        world.step(0.5)
        mirror = GuiMirror(world, connection=p.DIRECT)
        try:
            assert mirror.show(world)
            joints, angles = world.joint_pose()
            copied = [s[0] for s in p.getJointStates(mirror.body, joints, physicsClientId=mirror.client)]
            assert copied == pytest.approx(angles, abs=1e-12)
            here = p.getBasePositionAndOrientation(mirror.body, physicsClientId=mirror.client)[0]
            assert here == pytest.approx(world.base_pose()[0].tolist(), abs=1e-12)
            for link in (joints[0], joints[-1]):
                a = p.getLinkState(mirror.body, link, computeForwardKinematics=True, physicsClientId=mirror.client)[4]
                b = p.getLinkState(world.body, link, computeForwardKinematics=True, physicsClientId=world.client)[4]
                assert a == pytest.approx(b, abs=1e-9)
        finally:
            mirror.close()


def test_an_episode_after_a_resume_starts_from_the_resumed_robot(tmp_path, capsys):
    """`--resume` starts a new virtual robot: the replay of a later episode starts there too."""
    run = [sys.executable, "-m", "onboard.cli", "run", "--auto-start", "--max-episode-seconds", "2", "--seed", "2",
           "--log-dir", str(tmp_path)]
    assert subprocess.run(run + ["--episodes", "1"], capture_output=True, timeout=900).returncode == 0
    log = next(tmp_path.glob("*.msgpack"))
    assert subprocess.run(run + ["--episodes", "2", "--resume", str(log)], capture_output=True,
                          timeout=900).returncode == 0
    logged = bioloid.load_bioloid_episode(log, 1)
    assert [e.index for e in logged.episodes] == [1]
    assert any("after a resume" in note for note in logged.notes)
    assert run_replay([str(log), "--strip", str(tmp_path / "s.png"), "--size", "32x24"]) == 0
    assert "IR readings as logged" in capsys.readouterr().out
