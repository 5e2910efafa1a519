"""`sim replay` and `sim view`: an episode of a run log rebuilt from its actions (the replayed
states equal the logged ones), frames at a fixed rate in every output format, and clear
errors for logs and outputs that do not fit. The GUI itself is not tested (no display here)."""
from __future__ import annotations

import argparse
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from onboard.formats import LogWriter, pack, read_log
from onboard.runlog import open_run_log
from sim.humanoid import replay
from sim.humanoid.env import HumanoidEnv
from sim.humanoid.episode import make_agent

PIL = pytest.importorskip("PIL.Image")

CONDITION = "3dof-grid"
EPISODE_ACTIONS = (6, 9)  # two short episodes, each stopped before its end
SIZE = (96, 72)  # small frames: rendering is the slow part


def write_log(folder: Path) -> Path:
    """A log as `sim run` writes it: the run header, then a record per action."""
    agent = make_agent(CONDITION, "dcob", seed=3)
    with HumanoidEnv(CONDITION) as env:
        log = open_run_log(folder, "crawl-3dof-grid", agent, condition=CONDITION, task=env.task.name,
                           env_config=env.config.to_dict())
        with log:
            for episode, n_actions in enumerate(EPISODE_ACTIONS):
                x = env.reset()
                decision = agent.begin_episode(x)
                for _ in range(n_actions):
                    _, u, d_n_x = agent.core.chosen()
                    t = env.t
                    reward, x_next, _, info = env.run(decision.motion)
                    log.write("action", episode=episode, t=t, x=x, action=decision.index, u=u, d_n_x=d_n_x, R=reward,
                              duration=info.seconds)
                    x = x_next
                    decision = agent.step(reward, x, seconds=info.seconds)
                agent.abort_episode()
    return log.path


@pytest.fixture(scope="module")
def log_path(tmp_path_factory) -> Path:
    return write_log(tmp_path_factory.mktemp("logs"))


def episode_seconds(path: Path, episode: int) -> float:
    return sum(r["duration"] for r in read_log(path).records if r["type"] == "action" and r["episode"] == episode)


def parse(adder, argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="sim")
    adder(parser)
    return parser.parse_args(argv)


def run_replay(argv: list[str]) -> int:
    return replay.cmd_replay(parse(replay.add_replay_arguments, argv))


def expected_frames(seconds: float, fps: float) -> int:
    return int(seconds * fps + 1e-6) + 1  # frames at 0, 1/fps, … up to the episode's end


# ------------------------------------------------------------------------------------- replay
def test_frames_folder_at_a_fixed_rate_of_a_moving_robot(log_path, tmp_path, capsys):
    out = tmp_path / "frames"
    assert run_replay([str(log_path), "--out", f"{out}/", "--fps", "20", "--size", "96x72"]) == 0
    frames = sorted(out.glob("frame_*.png"))
    seconds = episode_seconds(log_path, 1)  # the default: the last episode
    assert len(frames) == expected_frames(seconds, 20)
    images = [np.asarray(PIL.open(f)) for f in frames]
    assert all(im.shape == (72, 96, 3) for im in images)
    assert np.abs(images[0].astype(int) - images[-1]).mean() > 1.0  # the robot moved (and the camera with it)
    assert all(not np.array_equal(a, b) for a, b in zip(images, images[1:]))
    captured = capsys.readouterr()
    assert f"{len(frames)} frames of episode 1 ({EPISODE_ACTIONS[1]} actions" in captured.out
    assert captured.out.rstrip().endswith("max |x - logged x| 0")
    assert "warning" not in captured.err
    # a shorter replay into the same folder replaces the old frames
    assert run_replay([str(log_path), "--out", str(out), "--fps", "5", "--size", "96x72"]) == 0
    assert len(list(out.glob("frame_*.png"))) == expected_frames(seconds, 5)


def test_gif_of_the_chosen_episode(log_path, tmp_path):
    out = tmp_path / "sub" / "motion.gif"
    assert run_replay([str(log_path), "--episode", "0", "--out", str(out), "--size", "96x72"]) == 0
    with PIL.open(out) as gif:
        assert gif.size == SIZE and gif.n_frames == expected_frames(episode_seconds(log_path, 0), 25)
        assert gif.info["duration"] == 40 and gif.info["loop"] == 0


def test_replayed_states_equal_the_logged_ones(log_path):
    logged = replay.load_episode(log_path, 0)
    env, space = replay.rebuild(logged.header)
    seen = []

    class Recorder:
        def start(self, world):
            pass

        def frame(self, world, t):
            seen.append(t)

    with env:
        result = replay.play(env, space, logged.actions, Recorder(), 25.0)
    assert result.drift == 0.0 and result.drift_action is None  # deterministic physics: bit for bit
    assert result.actions == EPISODE_ACTIONS[0] and result.end is None
    assert result.seconds == pytest.approx(episode_seconds(log_path, 0))
    assert seen == pytest.approx([0.04 * k for k in range(len(seen))], abs=1e-9)  # 40 ms: 8 control periods
    assert len(seen) == expected_frames(result.seconds, 25)


def test_drift_from_the_logged_states_is_reported(log_path, tmp_path, capsys):
    contents = read_log(log_path)
    header = {k: v for k, v in contents.header.items() if k not in ("type", "format", "version")}
    tampered = tmp_path / "tampered.msgpack"
    with LogWriter(tampered, header) as log:
        for i, record in enumerate(r for r in contents.records if r["episode"] == 0):
            fields = {k: v for k, v in record.items() if k != "type"}
            if i == 3:
                fields["x"] = fields["x"] + 0.01
            log.write("action", **fields)
    assert run_replay([str(tampered), "--out", str(tmp_path / "f"), "--fps", "5", "--size", "32x24"]) == 0
    err = capsys.readouterr().err
    assert "drifts from the logged one from action 3 on (max |dx| 0.01" in err


def test_a_truncated_log_replays_what_it_holds(log_path, tmp_path, capsys):
    cut = tmp_path / "cut.msgpack"
    data = log_path.read_bytes()
    cut.write_bytes(data[:-7])  # the last action record loses its tail, as in a crash
    assert run_replay([str(cut), "--out", str(tmp_path / "f"), "--fps", "10", "--size", "32x24"]) == 0
    captured = capsys.readouterr()
    note = [line for line in captured.err.splitlines() if "truncated mid-record" in line]
    assert len(note) == 1 and f"replaying the {EPISODE_ACTIONS[1] - 1} action(s) of episode 1" in note[0]
    assert f"({EPISODE_ACTIONS[1] - 1} actions" in captured.out


def test_a_log_of_sim_run_replays_to_its_end(tmp_path, capsys):
    """The runner's own log (its header names the EnvConfig ``env``); its episodes end at the time limit."""
    runner = pytest.importorskip("sim.humanoid.runner")
    from sim.experiment import RunConfig

    config = RunConfig(CONDITION, episodes=2, max_episode_seconds=0.3, action_records="all", checkpoint_every=2)
    path = runner.execute(config, tmp_path).path
    assert "env" in read_log(path).header
    assert run_replay([path, "--out", str(tmp_path / "f"), "--fps", "10", "--size", "32x24"]) == 0
    captured = capsys.readouterr()
    assert captured.err == ""  # no drift, and the episode ended: no note
    assert captured.out.startswith(f"{tmp_path / 'f'}: {expected_frames(0.3, 10)} frames of episode 1 (")


def test_missing_episode(log_path, tmp_path, capsys):
    assert run_replay([str(log_path), "--episode", "7", "--out", str(tmp_path / "m.gif")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (f"sim replay: {log_path}: no actions of episode 7 (a run logs those of the episodes its "
                   "--action-records picks); it has those of 2 episode(s): 0, 1")
    assert not (tmp_path / "m.gif").exists()


def test_missing_episode_among_many(log_path, tmp_path):
    header = {k: v for k, v in read_log(log_path).header.items() if k not in ("type", "format", "version")}
    sparse = tmp_path / "sparse.msgpack"
    with LogWriter(sparse, header) as log:
        for episode in range(0, 1500, 100):  # every-100: 15 episodes with actions
            log.write("action", episode=episode, x=np.zeros(17), u=np.zeros(4), d_n_x=0.0)
    listed = r"15 episode\(s\): 0, 100, 200, 300, 400, 500, …, 1200, 1300, 1400$"
    with pytest.raises(replay.ReplayError, match=listed):
        replay.load_episode(sparse, 150)
    assert replay.load_episode(sparse).episode == 1400


def test_a_log_that_is_not_from_sim_run(tmp_path, capsys):
    robot_log = tmp_path / "robot.msgpack"
    with LogWriter(robot_log, {"agent_config": {}, "seed": 0}) as log:
        log.write("action", episode=0, t=0.0, x=np.zeros(3), R=0.0, duration=0.1)
    assert run_replay([str(robot_log), "--out", str(tmp_path / "a.gif")]) == 2
    err = capsys.readouterr().err
    assert "not a `sim run` log (its header has no condition, task, env_config, bfset)" in err
    garbage = tmp_path / "garbage.msgpack"
    garbage.write_bytes(pack({"hello": 1}))
    assert run_replay([str(garbage), "--out", str(tmp_path / "a.gif")]) == 2
    assert "is not a 'dcob-log' header" in capsys.readouterr().err
    assert run_replay([str(tmp_path / "absent.msgpack"), "--out", str(tmp_path / "a.gif")]) == 2
    assert "file not found" in capsys.readouterr().err


@pytest.mark.parametrize("out", ["a_file/motion.gif", "a_file/motion.mp4", "a_file/frames/"])
def test_an_unwritable_out_fails_before_the_replay(log_path, tmp_path, capsys, monkeypatch, out):
    (tmp_path / "a_file").write_text("not a folder")
    monkeypatch.setenv("PATH", str(fake_ffmpeg(tmp_path)))
    assert run_replay([str(log_path), "--out", str(tmp_path / out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"sim replay: cannot write --out {tmp_path / out}: {tmp_path / 'a_file'} is not a folder"


def test_out_of_another_kind(log_path, tmp_path, capsys):
    assert run_replay([str(log_path), "--out", str(tmp_path / "motion.avi")]) == 2
    assert "write a .gif or an .mp4 file, or name a folder for PNG frames" in capsys.readouterr().err


def fake_ffmpeg(folder: Path) -> Path:
    """An ``ffmpeg`` that copies its standard input to its last argument."""
    bin_dir = folder / "bin"
    bin_dir.mkdir(exist_ok=True)
    script = bin_dir / "ffmpeg"
    script.write_text(f"#!{sys.executable}\nimport shutil, sys\n"
                      "with open(sys.argv[-1], 'wb') as f:\n    shutil.copyfileobj(sys.stdin.buffer, f)\n")
    script.chmod(script.stat().st_mode | stat.S_IEXEC)
    return bin_dir


def test_mp4_pipes_raw_frames_to_ffmpeg(log_path, tmp_path, monkeypatch):
    monkeypatch.setenv("PATH", str(fake_ffmpeg(tmp_path)))
    out = tmp_path / "motion.mp4"
    assert run_replay([str(log_path), "--episode", "0", "--out", str(out), "--fps", "10", "--size", "32x24"]) == 0
    assert out.stat().st_size == expected_frames(episode_seconds(log_path, 0), 10) * 32 * 24 * 3


def test_mp4_without_ffmpeg(log_path, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("PATH", str(tmp_path))
    assert run_replay([str(log_path), "--out", str(tmp_path / "motion.mp4")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "sim replay: no ffmpeg on PATH to write .mp4; use --out motion.gif or --out frames/ instead"


@pytest.mark.parametrize("argv", [["--fps", "0"], ["--fps", "500"], ["--size", "320"], ["--size", "8x8"],
                                  ["--episode", "last"], ["--strip-frames", "1"], ["--strip-frames", "17"]])
def test_replay_arguments_are_checked(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        parse(replay.add_replay_arguments, ["log.msgpack", "--out", "m.gif"] + argv)
    assert exc.value.code == 2


def test_replay_needs_an_out_a_strip_or_terms(log_path, capsys):
    assert run_replay([str(log_path)]) == 2
    assert capsys.readouterr().err.strip() == ("sim replay: give --out (a .gif, an .mp4 or a folder), --strip (a .png), "
                                               "--terms or several")


# ------------------------------------------------------------------------------------- --terms
def learnt_episode(folder: Path, condition: str, task: str, seed: int, seconds: float) -> tuple[Path, dict, list]:
    """A one-episode `sim run` log with every action recorded; its episode and action records."""
    from sim.experiment import RunConfig
    from sim.humanoid import runner

    config = RunConfig(condition, task, "dcob", seed=seed, episodes=1, max_episode_seconds=seconds,
                       action_records="all", checkpoint_every=1)
    path = runner.execute(config, folder).path
    records = read_log(path).records
    return path, next(r for r in records if r["type"] == "episode"), [r for r in records if r["type"] == "action"]


def terms_printed(out: str) -> tuple[list[str], dict[str, float], list[str]]:
    """The header line, the terms (name: value) and the fall lines that --terms printed."""
    lines = out.splitlines()
    terms = {}
    for line in lines[1:]:
        if line.startswith("  ") and not line.startswith("    "):
            name, value = line.strip().rsplit(" ", 1)
            terms[name.strip()] = float(value)
    return lines[0], terms, [line.strip() for line in lines if line.startswith("    ")]


def test_terms_split_the_logged_return_and_date_the_falls(tmp_path, capsys):
    """3-DoF-Grid standing crawl, seed 3: the robot falls within 2 s. The terms add up to the
    return the learning run logged, and every fall is dated at the start of a logged action."""
    path, episode, actions = learnt_episode(tmp_path, CONDITION, "crawl", seed=3, seconds=2.0)
    assert run_replay([str(path), "--terms"]) == 0
    captured = capsys.readouterr()
    assert captured.err == "" and not list(tmp_path.glob("*.png"))  # no pictures asked, none made
    header, terms, falls = terms_printed(captured.out)
    assert header.startswith(f"episode 0: return {episode['ret']:.3f} over {episode['duration']:.2f} s "
                             f"({len(actions)} actions; ended: the return floor)")
    assert list(terms) == ["move", "step cost", "falls"]  # eq. 9-11: no rotation, turn or planar term
    assert sum(terms.values()) == pytest.approx(episode["ret"], abs=3e-4)
    assert terms["falls"] < 0 and terms["move"] > 0
    (fall,) = falls
    count = int(fall.split(": ")[1].split(" of ")[0])
    assert fall.startswith("torso/head (4 each): ") and count * 4.0 == pytest.approx(-terms["falls"])
    starts = [float(t) for t in fall.split("starting at ")[1].rstrip(" .s").split(", ")]
    logged_starts = [round(r["t"], 2) for r in actions]
    assert len(starts) == min(count, 6) and all(t in logged_starts for t in starts)
    assert fall.endswith(" ... s") == (count > 6)


def test_terms_of_the_lying_turn_name_its_own_penalties(tmp_path, capsys):
    """The turning task (eq. 15-17) weighs turn, planar motion and the step cost, and charges the
    torso and the head apart."""
    path, episode, actions = learnt_episode(tmp_path, "4dof-grid", "turn", seed=0, seconds=1.0)
    assert run_replay([str(path), "--terms"]) == 0
    header, terms, falls = terms_printed(capsys.readouterr().out)
    assert list(terms) == ["turn", "planar", "step cost", "falls"]
    assert sum(terms.values()) == pytest.approx(episode["ret"], abs=3e-4)
    assert terms["planar"] <= 0
    assert [f.split(":")[0] for f in falls] == ["torso (4 each)", "head (0.1 each)"]
    assert f"({len(actions)} actions; ended: the time limit)" in header


def test_strip_of_evenly_spaced_frames_with_their_times(log_path, tmp_path, capsys):
    strip = tmp_path / "strip.png"
    assert run_replay([str(log_path), "--strip", str(strip), "--strip-frames", "6", "--size", "96x72"]) == 0
    image = np.asarray(PIL.open(strip))
    gap, band = replay.StripImage.GAP, replay.StripImage.LABEL_HEIGHT
    assert image.shape == (72 + band, 6 * 96 + 5 * gap, 3)
    frames = [image[:72, k * (96 + gap):k * (96 + gap) + 96] for k in range(6)]
    assert all(f.std() > 10 for f in frames)  # pictures, not blank
    assert all(not np.array_equal(a, b) for a, b in zip(frames, frames[1:]))  # the robot moves
    assert (image[72:, :, :] < 128).any()  # the times are written under the frames
    last = capsys.readouterr().out.strip().splitlines()[-1]
    shown = (expected_frames(episode_seconds(log_path, 1), 25) - 1) / 25  # the last frame at 25 fps
    times = [float(v) for v in last.split(" at ")[1].removesuffix(" s").split(", ")]
    assert last.startswith(f"{strip}: 6 frames side by side")
    assert len(times) == 6 and times[0] == 0.0 and times[-1] == pytest.approx(shown, abs=0.051)
    assert np.diff(times) == pytest.approx([shown / 5] * 5, abs=1 / 25 + 0.1)  # a frame at 25 fps, printed to 0.1


def test_strip_must_be_a_png(log_path, tmp_path, capsys):
    assert run_replay([str(log_path), "--strip", str(tmp_path / "strip.jpg")]) == 2
    assert "name a .png file" in capsys.readouterr().err


def test_help_has_examples():
    for adder in (replay.add_replay_arguments, replay.add_view_arguments):
        parser = argparse.ArgumentParser(prog="sim x")
        adder(parser)
        text = parser.format_help()
        assert "examples:" in text and "sim " in text.split("examples:")[1]


def test_the_cli_module_does_not_import_pybullet():
    code = "import sys, sim.humanoid.replay; print('pybullet' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


# --------------------------------------------------------------------------------------- view
def run_view(argv: list[str]) -> int:
    return replay.cmd_view(parse(replay.add_view_arguments, argv))


@pytest.mark.parametrize("argv", [[], ["--condition", "4dof-grid", "--task", "turn"], ["--log", "LOG"],
                                  ["--log", "LOG", "--episode", "0"]])
def test_view_without_a_display_suggests_replay(argv, log_path, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    assert run_view([str(log_path) if a == "LOG" else a for a in argv]) == 3  # the machine has no display
    err = capsys.readouterr().err.strip()
    assert err == ("sim view: no display ($DISPLAY is not set); render the motion headless instead: "
                   "sim replay LOG --out motion.gif")


def test_view_with_an_unreachable_display_fails_cleanly(monkeypatch, capsys):
    """PyBullet's own GUI connect would end the process; the X probe answers first."""
    monkeypatch.setenv("DISPLAY", ":987")
    assert replay.display_problem() is not None
    assert run_view([]) == 3
    assert "sim replay LOG --out motion.gif" in capsys.readouterr().err


def test_view_arguments(log_path, tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    assert run_view(["--episode", "0"]) == 2
    assert capsys.readouterr().err.strip() == "sim view: --episode needs --log"
    assert run_view(["--log", str(log_path), "--condition", "5dof-grid"]) == 2
    assert "drop --condition/--task" in capsys.readouterr().err
    assert run_view(["--log", str(log_path), "--episode", "9"]) == 2  # the log is checked before the display
    assert "no actions of episode 9" in capsys.readouterr().err
    for bad in (["--condition", "9dof"], ["--task", "swim"]):
        with pytest.raises(SystemExit):
            parse(replay.add_view_arguments, bad)


def test_view_and_replay_defaults_are_wired():
    assert parse(replay.add_replay_arguments, ["L", "--out", "m.gif"]).func is replay.cmd_replay
    args = parse(replay.add_view_arguments, [])
    assert args.func is replay.cmd_view and args.condition is None and args.log is None
