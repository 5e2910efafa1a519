"""``sim run``: one humanoid learning run, its log (what offline reads, what replay needs), and
resuming a run stopped at any moment to the returns of an uninterrupted one."""
from __future__ import annotations

import dataclasses
import os
import re
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from offline.logs import LogWarning, load_runs
from onboard.agent import Agent, AgentConfig
from onboard.bfset import BFSet
from onboard.formats import LogWriter, pack, read_log
from sim.cli import main
from sim.experiment import ActionRecords, RunConfig
from sim.humanoid.runner import RunError, execute, make_env, read_run

# short episodes (the first ones end at the −40 floor after ≈ 1.5 s anyway), a checkpoint every
# other episode, so that resuming has logged episodes to re-run after its checkpoint
CONFIG = RunConfig("5dof-grid", "crawl", "dcob", seed=3, episodes=6, max_episode_seconds=1.0,
                   action_records="all", checkpoint_every=2)
RUN_ARGS = ["run", "--condition", "5dof-grid", "--method", "dcob", "--seed", "3", "--max-episode-seconds", "1",
            "--action-records", "all", "--checkpoint-every", "2"]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted run: (outcome, log path)."""
    outcome = execute(CONFIG, tmp_path_factory.mktemp("reference"))
    return outcome, Path(outcome.path)


def records(path: Path, kind: str) -> list[dict]:
    return [r for r in read_log(path).records if r["type"] == kind]


def test_the_log_holds_the_whole_config_and_what_offline_reads(reference):
    outcome, path = reference
    assert outcome.status == "new" and len(outcome.returns) == 6
    header = read_log(path).header
    assert header["condition"] == "5dof-grid" and header["task"] == "crawl" and header["seed"] == 3
    assert RunConfig(**header["run"]) == CONFIG
    assert header["env"]["task"]["max_time"] == 1.0 and header["env"]["physics"]["dt"] == 0.005
    assert header["agent_config"]["actions"]["method"] == "dcob"
    assert BFSet.from_payload(header["bfset"]).digest == header["bfset_digest"]
    assert {"pybullet", "numpy", "numba"} <= header["packages"].keys()
    episodes = records(path, "episode")
    assert [e["index"] for e in episodes] == list(range(6))
    assert {e["end_reason"] for e in episodes} <= {"time-limit", "return-floor"}
    assert [e["episode"] for e in records(path, "checkpoint")] == [2, 4, 6]
    runs = load_runs(path)
    row = runs.runs.iloc[0]
    assert (row.condition, row.method, row.seed, row.task, row.episodes, row.complete) == (
        "5dof-grid", "dcob", 3, "crawl", 6, True)
    assert list(runs.episodes["ret"]) == list(outcome.returns)
    assert len(runs.actions) == runs.episodes["steps"].sum()


def test_the_action_records_rebuild_every_motion_exactly(reference):
    _, path = reference
    log = read_log(path)
    space = Agent(AgentConfig.from_dict(log.header["agent_config"]), BFSet.from_payload(log.header["bfset"])).space
    actions = [r for r in log.records if r["type"] == "action"]
    for episode in (0, 5):
        steps = [a for a in actions if a["episode"] == episode]
        with make_env(RunConfig(**log.header["run"])) as env:
            x = env.reset()
            for step in steps:
                assert np.array_equal(x, step["x"]) and env.t == step["t"]
                reward, x, _, info = env.run(space.motion(step["u"], step["x"], step["d_n_x"]))
                assert reward == step["R"] and info.seconds == step["duration"]


def test_action_records_select_episodes():
    assert ActionRecords.parse("all") == ActionRecords(every=1)
    assert ActionRecords.parse("none") == ActionRecords()
    policy = ActionRecords.parse("every-100,last-10")
    assert [i for i in range(2000) if policy.wanted(i, 2000)] == list(range(0, 1901, 100)) + list(range(1990, 2000))
    for bad in ("some", "every-0", "last-x", "all-3"):
        with pytest.raises(ValueError, match="every-K, last-N"):
            ActionRecords.parse(bad)


def record_spans(path: Path) -> list[tuple[dict, int, int]]:
    """(record, first byte, end) of every record after the header (packing them again gives their bytes)."""
    log = read_log(path)
    spans, start = [], len(pack(log.header))
    for record in log.records:
        spans.append((record, start, start + len(pack(record))))
        start = spans[-1][2]
    assert start == path.stat().st_size
    return spans


def cut_points(path: Path) -> dict[str, int]:
    """Where a kill can leave the log: one byte offset per kind of moment."""
    spans = record_spans(path)

    def first(kind: str, **fields) -> tuple[int, int]:
        return next((a, b) for r, a, b in spans if r["type"] == kind and fields.items() <= r.items())

    return {"in episode 0, no checkpoint yet": sum(first("action", episode=0)) // 2,
            "mid-action after checkpoint 2": sum(first("action", episode=3)) // 2 + 40,
            "after episode 3, before its checkpoint": first("episode", index=3)[1],
            "mid-checkpoint 4": sum(first("checkpoint", episode=4)) // 2,
            "mid-final checkpoint": first("checkpoint", episode=6)[1] - 1}


def test_a_log_cut_at_any_moment_resumes_to_the_uninterrupted_returns(reference, tmp_path):
    outcome, path = reference
    data = path.read_bytes()
    for moment, offset in cut_points(path).items():
        cut = tmp_path / moment.replace(" ", "-") / path.name
        cut.parent.mkdir()
        cut.write_bytes(data[:offset])
        assert not read_run(cut).finished(6)
        resumed = execute(CONFIG, cut.parent, resume="auto")
        assert resumed.status == "resumed" and resumed.returns == outcome.returns, moment
        assert read_run(cut).finished(6)
        with warnings.catch_warnings():
            warnings.simplefilter("error", LogWarning)  # the resumed log reads to its end
            runs = load_runs(cut)
        assert list(runs.episodes["ret"]) == list(outcome.returns)  # re-run episodes counted once
        assert len(runs.actions) == runs.episodes["steps"].sum()  # so are the actions of the cut-off episode


def test_a_run_stopped_and_extended_equals_the_uninterrupted_run(reference, tmp_path):
    outcome, _ = reference
    first = execute(dataclasses.replace(CONFIG, episodes=3), tmp_path)
    assert first.returns == outcome.returns[:3]
    assert execute(CONFIG, tmp_path, resume="auto").returns == outcome.returns
    assert execute(CONFIG, tmp_path, resume="auto").status == "complete"
    assert len(list(tmp_path.glob("*.msgpack"))) == 1


def test_resume_refuses_a_log_the_code_does_not_reproduce(reference, tmp_path):
    _, path = reference
    log = read_log(path)
    header = {k: v for k, v in log.header.items() if k not in ("type", "format", "version")}
    kept = [r for r in log.records if r["type"] != "checkpoint" or r["episode"] < 6]

    def rewrite(name: str, header: dict, change=lambda r: r) -> Path:
        with LogWriter(tmp_path / name, header) as out:
            for record in kept:
                out.write(record["type"], **{k: v for k, v in change(record).items() if k != "type"})
        return tmp_path / name

    friction = dict(header, env={**header["env"], "physics": {**header["env"]["physics"], "floor_friction": 3.0}})
    with pytest.raises(RunError, match=r"another environment .*floor_friction: 3.0 in the log, 2.0 here"):
        execute(CONFIG, tmp_path, resume=rewrite("friction.msgpack", friction))
    tampered = rewrite("ret.msgpack", header, lambda r: {**r, "ret": 1.0} if r.get("index") == 5 else r)
    with pytest.raises(RunError, match="episode 5 returns .* the log says 1.0"):
        execute(CONFIG, tmp_path, resume=tampered)


def run_cli(args: list[str], capsys) -> tuple[int, str, str]:
    code = main(args)
    out, err = capsys.readouterr()
    return code, out, err


def test_sim_run_says_a_complete_run_is_complete_and_refuses_to_redo_a_partial_one(reference, tmp_path, capsys):
    outcome, path = reference
    code, out, _ = run_cli(RUN_ARGS + ["--episodes", "6", "--log-dir", str(path.parent)], capsys)
    assert code == 0 and "already complete: 6 episodes" in out
    code, _, err = run_cli(RUN_ARGS + ["--episodes", "8", "--log-dir", str(path.parent)], capsys)
    assert code == 2 and "--resume auto" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("args, message", [
    (["--condition", "9dof-grid"], "unknown condition '9dof-grid'; choose one of"),
    (["--condition", "5dof-grid", "--method", "dcobb"], "unknown method 'dcobb'; choose one of"),
    (["--condition", "5dof-grid", "--method", "grid5"], "did not run grid5 on 5dof-grid .*choose one of"),
    (["--condition", "5dof-grid", "--task", "swim"], "unknown task 'swim'; choose one of"),
    (["--method", "dcob"], "--condition is required"),
    (["--condition", "5dof-grid", "--action-records", "some"], "action records 'some': use all, none"),
    (["--condition", "5dof-grid", "--physics-dt", "0.003"], "must divide the control period.*--physics-dt"),
])
def test_sim_run_bad_options_give_one_line_naming_the_fix(args, message, tmp_path, capsys):
    code, _, err = run_cli(["run", "--log-dir", str(tmp_path)] + args, capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert re.search(message, err), err


def test_sim_run_bad_logs_to_resume_give_one_line_naming_the_fix(reference, tmp_path, capsys):
    _, path = reference
    data = path.read_bytes()
    first_record = len(pack(read_log(path).header))  # the header as written
    bad = {
        "garbage.msgpack": (b"not a log at all", "not msgpack|not a 'dcob-log' header"),
        "header.msgpack": (data[:first_record // 2], "header is truncated"),
        "middle.msgpack": (data[:first_record] + b"\xc1" * 8 + data[first_record:], r"cannot resume.*truncate -s"),
    }
    for name, (content, message) in bad.items():
        (tmp_path / name).write_bytes(content)
        code, _, err = run_cli(["run", "--resume", str(tmp_path / name)], capsys)
        assert code == 2 and len(err.strip().splitlines()) == 1, (name, err)
        assert re.search(message, err), (name, err)
    with LogWriter(tmp_path / "toy.msgpack", {"task": "toy-maze"}):
        pass
    code, _, err = run_cli(["run", "--resume", str(tmp_path / "toy.msgpack")], capsys)
    assert code == 2 and "not a `sim run` log" in err
    code, _, err = run_cli(["run", "--resume", str(path), "--condition", "3dof-grid"], capsys)
    assert code == 2 and "log of another run (condition '5dof-grid', not '3dof-grid')" in err


def _episodes_logged(log_dir: Path) -> int:
    try:
        (path,) = log_dir.glob("humanoid-*.msgpack")
        return len(records(path, "episode"))
    except ValueError:  # no log yet, or its header is not written yet (FormatError is a ValueError)
        return 0


@pytest.mark.parametrize("how", [signal.SIGKILL, signal.SIGTERM], ids=["SIGKILL", "SIGTERM"])
def test_sim_run_killed_mid_run_resumes_bit_identically(how, tmp_path):
    """A real process, stopped while it learns; the resumed run equals an uninterrupted one."""
    episodes = 14
    expected = execute(dataclasses.replace(CONFIG, episodes=episodes), tmp_path / "expected").returns
    args = [sys.executable, "-m", "sim.cli"] + RUN_ARGS + ["--episodes", str(episodes), "--log-dir", str(tmp_path)]
    process = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while _episodes_logged(tmp_path) < 3:
        assert process.poll() is None and time.monotonic() < deadline, process.communicate()
        time.sleep(0.01)
    os.kill(process.pid, how)
    _, err = process.communicate(timeout=60)
    (path,) = tmp_path.glob("humanoid-*.msgpack")
    assert len(records(path, "episode")) < episodes
    if how == signal.SIGTERM:  # the Ctrl-C way out: a message naming the way back
        assert process.returncode == 130 and "--resume auto" in err
    resumed = subprocess.run(args + ["--resume", "auto"], capture_output=True, text=True, timeout=120)
    assert resumed.returncode == 0, resumed.stderr
    assert "resumed and learnt 14 episodes" in resumed.stdout
    assert read_run(path).returns == expected


def _on_a_terminal(args: list[str], timeout: float = 120.0) -> tuple[str, str, int]:
    """Run ``args`` with standard error on a pseudo-terminal of 120 x 40 (a progress bar needs
    a size) and standard output on a pipe; returns what each showed and the exit status."""
    import fcntl
    import pty
    import select
    import struct
    import termios

    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 120, 0, 0))
    process = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=slave)
    os.close(slave)
    shown, deadline = b"", time.monotonic() + timeout
    while time.monotonic() < deadline:
        if select.select([master], [], [], 0.2)[0]:
            try:
                chunk = os.read(master, 65536)
            except OSError:  # the child closed the terminal
                break
            if not chunk:
                break
            shown += chunk
        elif process.poll() is not None:
            break
    os.close(master)
    out, _ = process.communicate(timeout=30)
    return shown.decode(errors="replace"), out.decode(), process.returncode


def test_sim_run_draws_a_progress_bar_on_a_terminal_and_none_in_a_pipe(tmp_path):
    args = [sys.executable, "-m", "sim.cli"] + RUN_ARGS + ["--episodes", "3"]
    shown, out, rc = _on_a_terminal(args + ["--log-dir", str(tmp_path / "tty")])
    assert rc == 0 and "learnt 3 episodes" in out
    bars = re.findall(r"5dof-grid crawl dcob seed 3: +(\d+)%\|[^|]*\| (\d)/3 \[[\d:]+<[\d:?]+, +[\d.?]+ ?(?:s/)?episode",
                      shown)
    assert bars and bars[-1] == ("100", "3"), shown  # elapsed < ETA, and the rate
    assert "return " in shown and "pybullet build" not in shown
    piped = subprocess.run(args + ["--log-dir", str(tmp_path / "pipe")], capture_output=True, text=True, timeout=120)
    assert piped.returncode == 0 and piped.stderr == "", piped.stderr
    quiet, _, rc = _on_a_terminal(args + ["--log-dir", str(tmp_path / "quiet"), "--quiet"])
    assert rc == 0 and "episode" not in quiet, quiet


@pytest.mark.parametrize("task_name, tau0", [("turn", 1.0), ("crawl-4dof", 5.0)])
def test_the_turning_task_starts_its_temperature_at_1(tmp_path, task_name, tau0):
    """SPEC §2: τ0 = 5 for the humanoid, 1 for turning (SkyAI); into the header and the episodes."""
    config = RunConfig("4dof-grid", task_name, "dcob", seed=0, episodes=2, max_episode_seconds=0.1,
                       action_records="none", checkpoint_every=2)
    contents = read_log(execute(config, tmp_path).path)
    assert contents.header["agent_config"]["qlambda"]["tau0"] == tau0
    taus = [r["tau"] for r in contents.records if r["type"] == "episode"]
    assert taus == pytest.approx([tau0, tau0 * np.exp(-0.004)])
