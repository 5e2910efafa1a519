"""``onboard run``'s input, checked before the robot is touched (issue 15): the fresh log that a
kill at any moment leaves resumable, ``--resume`` against the log's options, one-line refusals of
bad options (exit 2; 3 for a port that is not there), no log left by a run that never got an
episode, and the exit codes in every ``--help``.

Everything runs in this process through ``onboard.cli.main``; refusals come before any robot
(real or virtual) is started, so nothing here needs PyBullet except the bad-port case's
clean-up check, which needs none either.
"""
from __future__ import annotations

import signal
from pathlib import Path

import pytest

from onboard import formats
from onboard.bfset import grid_bfset
from onboard.cli import build_parser, main
from onboard.runtime import run


def _fresh_log(tmp_path, **options) -> tuple[str, run.RunConfig]:
    """A log exactly as `onboard run` leaves it when killed before its first episode."""
    cfg = run.RunConfig(log_dir=str(tmp_path / "logs"), auto_start=True, **options)
    description = run.robot_description(cfg.robot)
    _, log = run.open_learner_log(cfg, description)
    log.close()
    return str(log.path), cfg


def _refusal(capsys) -> str:
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    assert lines[0].startswith("onboard run: ") and "Traceback" not in lines[0]
    return lines[0]


@pytest.fixture
def sigterm_kept():
    previous = signal.getsignal(signal.SIGTERM)
    yield
    signal.signal(signal.SIGTERM, previous)


# ---------------------------------------------------------------------------------- the fresh log
def test_a_new_log_is_born_with_the_fresh_learners_checkpoint(tmp_path):
    path, _ = _fresh_log(tmp_path, method="grid3", seed=4, episodes=7)
    contents = formats.read_log(path)
    assert contents.complete, contents.problem
    assert [r["type"] for r in contents.records] == ["checkpoint"]
    checkpoint = contents.records[0]
    assert checkpoint["episode"] == 0 and not checkpoint["agent"]["in_episode"]
    assert contents.header["run_config"]["method"] == "grid3" and contents.header["seed"] == 4
    assert not list((tmp_path / "logs").glob("*.partial"))  # written aside, then renamed into place

    cfg = run.resumed_config(path, {"auto_start": True})  # the learning options and --episodes come from the log
    assert (cfg.method, cfg.seed, cfg.episodes, cfg.resume) == ("grid3", 4, 7, path)
    agent, log = run.open_learner_log(cfg, run.robot_description(cfg.robot))
    log.close()
    assert agent.episode == 0 and agent.config.actions.method == "grid3"
    assert [r["type"] for r in formats.read_log(path).records] == ["checkpoint", "resume"]


# ---------------------------------------------------------------------------------- --resume checks
def _other_bfset(tmp_path) -> str:
    path = tmp_path / "other.bfset"
    grid_bfset([-1.0] * 5, [1.0] * 5, [2] * 5, state_indices=range(5), state_dim=5, sigma=0.3,
               names=run.robot_description("king-spider").dof_names).save(path)
    return str(path)


MISMATCHES = [
    ("--robot", "dinosaur", "king-spider"),
    ("--method", "grid3", "dcob"),
    ("--seed", "1", "0"),
    ("--max-episode-seconds", "7.5", "50.0"),
    ("--state", "commanded", "measured"),
    ("--wall-distance", "0.6", "0.4"),
    ("--bf", None, None),  # a BF set file, where the log's learner has SkyAI's grid
]


@pytest.mark.parametrize("option, value, logged", MISMATCHES, ids=[m[0] for m in MISMATCHES])
def test_resume_refuses_each_learning_option_given_with_another_value(tmp_path, capsys, option, value, logged):
    path, _ = _fresh_log(tmp_path)
    size = len(open(path, "rb").read())
    value = value or _other_bfset(tmp_path)
    assert main(["run", "--resume", path, "--auto-start", option, value]) == 2
    line = _refusal(capsys)
    learned = f"without {option}" if logged is None else f"with {option} {logged}"
    assert line.startswith(f"onboard run: {option} {value}: {path} was learned {learned}"), line
    assert len(open(path, "rb").read()) == size  # nothing appended


def test_resume_takes_the_logs_values_again_and_lets_the_steering_options_change(tmp_path):
    bf = _other_bfset(tmp_path)
    path, _ = _fresh_log(tmp_path, bf=bf, episodes=3)
    copy = tmp_path / "same-set-elsewhere.bfset"
    copy.write_bytes(open(bf, "rb").read())
    given = dict(robot="sim", method="dcob", seed=0, bf=str(copy), max_episode_seconds=50, state_source="measured",
                 wall_distance=0.4, episodes=9, clock="realtime", link="cm5", max_temperature=60,
                 max_overloads_in_row=5, auto_start=True)
    cfg = run.resumed_config(path, given)
    run.check_resume(cfg, run.run_header(Path(path)))  # no RunError: every learning option is the log's
    assert (cfg.episodes, cfg.clock, cfg.link, cfg.max_temperature) == (9, "realtime", "cm5", 60)


def test_resume_refuses_a_log_that_is_not_an_onboard_run(tmp_path, capsys):
    toy = tmp_path / "toy.msgpack"
    formats.LogWriter(toy, {"task": "toy-maze"}).close()
    assert main(["run", "--resume", str(toy), "--auto-start"]) == 2
    assert "not a log of `onboard run`" in _refusal(capsys)
    assert main(["run", "--resume", str(tmp_path / "missing.msgpack"), "--auto-start"]) == 2
    assert "missing.msgpack" in _refusal(capsys)


# ---------------------------------------------------------------------------------- bad options
BAD_OPTIONS = [
    (["--baud", "0"], "--baud 0"),
    (["--baud", "-9600"], "--baud -9600"),
    (["--max-episode-seconds", "0"], "--max-episode-seconds 0"),
    (["--max-episode-seconds", "-5"], "--max-episode-seconds -5"),
    (["--max-episode-seconds", "nan"], "--max-episode-seconds nan"),
    (["--max-episode-seconds", "inf"], "--max-episode-seconds inf"),
    (["--max-overloads", "0"], "--max-overloads 0"),
    (["--max-temperature", "0"], "--max-temperature 0"),
    (["--max-temperature", "150"], "--max-temperature 150"),
    (["--episodes", "0"], "--episodes 0"),
    (["--seed", "-1"], "--seed -1"),
    (["--wall-distance", "0"], "--wall-distance 0"),
    (["--wall-distance", "nan"], "--wall-distance nan"),
    (["--bf", "no-such.bfset"], "--bf no-such.bfset"),
    (["--robot", "nonsense"], "nonsense"),
    (["--log-dir", "/proc/no-logs-here"], "--log-dir /proc/no-logs-here"),
    (["--rt-priority", "100"], "--rt-priority 100"),
    (["--rt-priority", "-1"], "--rt-priority -1"),
    (["--watchdog-seconds", "0"], "--watchdog-seconds 0"),
    (["--watchdog-seconds", "nan"], "--watchdog-seconds nan"),
]


@pytest.mark.parametrize("argv, named", BAD_OPTIONS, ids=[" ".join(a) for a, _ in BAD_OPTIONS])
def test_each_bad_option_is_refused_in_one_line_before_a_log_exists(tmp_path, capsys, argv, named):
    logs = tmp_path / "logs"
    assert main(["run", "--auto-start", "--log-dir", str(logs), *argv]) == 2  # a later --log-dir wins
    assert named in _refusal(capsys)
    assert not logs.exists()


def test_a_missing_port_is_a_device_fault_found_before_a_log_exists(tmp_path, capsys):
    logs = tmp_path / "logs"
    assert main(["run", "--auto-start", "--log-dir", str(logs), "--port", "/dev/ttyNOPE0"]) == 3
    assert "--port /dev/ttyNOPE0" in _refusal(capsys)
    assert not logs.exists()


def test_a_run_that_fails_before_its_first_episode_leaves_no_log(tmp_path, capsys, sigterm_kept):
    not_a_port = tmp_path / "not-a-serial-port"
    not_a_port.write_text("")
    logs = tmp_path / "logs"
    assert main(["run", "--auto-start", "--log-dir", str(logs), "--port", str(not_a_port)]) == 3
    err = capsys.readouterr().err
    assert "no episode ran" in err and "removed" in err and "Traceback" not in err
    assert not list(logs.glob("*"))


@pytest.mark.parametrize("argv, named", [(["demo-toy", "--episodes", "0"], "--episodes 0"),
                                         (["demo-toy", "--seed", "-3"], "--seed -3"),
                                         (["demo-toy", "--log-dir", "/proc/no-logs-here"], "--log-dir /proc/no-logs"),
                                         (["bench", "--config", "nonsense"], "--config nonsense")])
def test_the_other_commands_refuse_bad_options_in_one_line(capsys, argv, named):
    assert main(argv) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and named in lines[0]


# ---------------------------------------------------------------------------------- exit codes
def test_every_onboard_help_states_the_exit_codes():
    parser = build_parser()
    subcommands = parser._subparsers._group_actions[0].choices
    for name, sub in {"onboard": parser, **subcommands}.items():
        text = " ".join(sub.format_help().split())
        assert "exit codes: 0 done" in text and "2 bad input" in text and "130 interrupted" in text, name
    run_help = " ".join(subcommands["run"].format_help().split())
    assert "3 device or run fault" in run_help and "1 stopped by the emergency key" in run_help


# ---------------------------------------------------------------------------------- robot descriptions
def test_a_renamed_copy_of_the_king_spider_runs_on_the_virtual_robot(tmp_path, capsys, sigterm_kept):
    pytest.importorskip("pybullet")
    shipped = Path(run.__file__).parents[1] / "robot" / "king_spider.toml"
    copy = tmp_path / "my_robot.toml"
    copy.write_text(shipped.read_text().replace('name = "king-spider"', 'name = "my-robot"'))
    logs = tmp_path / "logs"
    assert main(["run", "--robot", str(copy), "--auto-start", "--episodes", "1", "--max-episode-seconds", "1",
                 "--log-dir", str(logs)]) == 0, capsys.readouterr().err
    (path,) = logs.glob("my-robot-*.msgpack")
    contents = formats.read_log(path)
    assert contents.header["robot"] == "my-robot" and contents.header["robot_source"] == str(copy)
    (episode,) = [r for r in contents.records if r["type"] == "episode"]
    assert episode["end_reason"] == "time-limit" and episode["steps"] >= 1
    # and its log resumes under its own name, or under the path of the file
    cfg = run.resumed_config(str(path), {"robot": str(copy), "auto_start": True})
    run.check_resume(cfg, run.run_header(path))
    assert main(["run", "--resume", str(path), "--robot", "king-spider", "--auto-start"]) == 2
    assert "with --robot " + str(copy) in capsys.readouterr().err
