"""``kill -9`` of ``onboard run`` at any moment leaves a log that ``--resume`` accepts, losing at
most the episode in progress (issue 15).

One log, ten kills: a run on the virtual King Spider (lockstep, ``--auto-start``, 3 s episodes)
is killed, resumed, killed again, ... at moments from a fraction of a second after the start
(imports, the virtual robot starting, the log appearing, the resume record) to a few episodes in
(mid-episode, right after an episode record); then a last resume runs to the end. After every
kill the log is resumed the real way on a copy (``resumed_config`` + ``open_learner_log``) and
checked: every episode before the learner's checkpoint is recorded, at most one episode record
lies beyond it (the one whose checkpoint the kill cut off), and nothing kept before is lost.
Nothing here asserts how long anything takes: the moments are where the run happens to be.
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("pybullet")

from onboard import formats  # noqa: E402
from onboard.runtime import run  # noqa: E402

ROOT = Path(__file__).resolve().parents[3]
WAIT_S = 180.0  # generous: a loaded 2-core machine; never an assertion on speed
EPISODES = 14
EPISODE_S = 3.0  # a few actions an episode, so that an action can end mid-episode
COMMON = ["--auto-start", "--max-episode-seconds", str(EPISODE_S)]

# (what the kill interrupts, when): seconds after the process started, or an event in the log
# since it started: "log" (the log appears, or the resume record of a resumed run),
# "mid-episode" (an action that ended before the time limit: the episode goes on),
# "episode" (an episode record: its checkpoint follows it), "episode2" (two of them).
MOMENTS = [("imports", 0.2), ("start-up", 0.6), ("start-up", 1.0), ("the log appearing", "log"),
           ("start-up", 2.0), ("an episode under way", "mid-episode"), ("an episode's record", "episode"),
           ("a resumed run's start-up", 0.5), ("a few episodes in", "episode2"), ("mid-run", 4.0)]


def _records(path: Path) -> list[dict]:
    try:
        return formats.read_log(path).records
    except formats.FormatError:  # no log yet
        return []


def _happened(event: str, new: list[dict], resumed: bool) -> bool:
    if event == "log":
        return bool(new) and (not resumed or any(r["type"] == "resume" for r in new))
    if event == "mid-episode":
        return any(r["type"] == "action" and r["t"] + r["duration"] < EPISODE_S - 0.15 for r in new)
    episodes = sum(r["type"] == "episode" for r in new)
    return episodes >= (2 if event == "episode2" else 1)


def _start(log_dir: Path, path: Path | None, err) -> subprocess.Popen:
    argv = ["--resume", str(path)] if path else ["--episodes", str(EPISODES)]
    return subprocess.Popen([sys.executable, "-m", "onboard.cli", "run", *argv, *COMMON, "--log-dir", str(log_dir)],
                            cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err,
                            start_new_session=True)


def _kill_at(proc: subprocess.Popen, moment, path_of, before: int, resumed: bool) -> None:
    """SIGKILL ``onboard run`` alone (as `kill -9 PID`) at ``moment``, then its orphaned simulator."""
    start, deadline = time.monotonic(), time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        assert proc.poll() is None, f"onboard run exited ({proc.returncode}) before the kill at {moment}"
        if isinstance(moment, float):
            if time.monotonic() - start >= moment:
                break
        else:
            path = path_of()
            if path is not None and _happened(moment, _records(path)[before:], resumed):
                break
        time.sleep(0.005)
    else:
        raise AssertionError(f"timed out waiting for {moment}")
    os.kill(proc.pid, signal.SIGKILL)
    assert proc.wait(timeout=30) == -signal.SIGKILL
    _kill_group(proc.pid)


def _kill_group(pgid: int) -> None:
    try:
        os.killpg(pgid, signal.SIGKILL)  # the `sim bioloid` child, on its own now
    except ProcessLookupError:
        return
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.05)
    raise AssertionError(f"processes of group {pgid} survived SIGKILL")


def _check_resumable(path: Path, tmp_path: Path, kept_before: int) -> int:
    """Resume a copy of the killed log the real way; returns the episode the learner goes on from."""
    records = formats.read_log(path).records
    copy = tmp_path / "copy.msgpack"
    shutil.copyfile(path, copy)
    cfg = run.resumed_config(str(copy), {"auto_start": True})
    agent, log = run.open_learner_log(cfg, run.robot_description(cfg.robot))
    log.close()
    resume_from = agent.episode
    recorded = {r["index"] for r in records if r["type"] == "episode"}
    assert set(range(resume_from)) <= recorded  # every episode the learner has learned from is in the log
    assert recorded - set(range(resume_from)) <= {resume_from}  # beyond it at most the one being saved
    assert resume_from >= kept_before  # nothing kept at an earlier kill was lost
    return resume_from


def test_kill_9_at_ten_moments_every_log_resumes_losing_at_most_the_episode_in_progress(tmp_path):
    log_dir = tmp_path / "logs"
    path: Path | None = None
    kept, story = 0, []

    def path_of() -> Path | None:
        found = sorted(log_dir.glob("*.msgpack"))
        return found[0] if found else None

    for number, (what, moment) in enumerate(MOMENTS):
        with open(tmp_path / f"kill{number}.stderr", "w") as err:
            before = len(_records(path)) if path else 0
            proc = _start(log_dir, path, err)
            try:
                _kill_at(proc, moment, path_of, before, resumed=path is not None)
            finally:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
                _kill_group(proc.pid)
        path = path_of()
        if path is None:  # killed before the log existed: nothing learned, nothing to resume
            story.append((what, moment, "no log yet"))
            continue
        assert len(list(log_dir.glob("*.msgpack"))) == 1
        kept = _check_resumable(path, tmp_path, kept)
        story.append((what, moment, f"resumes from episode {kept}"))
    assert path is not None, story
    assert sum("resumes" in s[2] for s in story) >= 7, story  # most kills hit a run that had its log

    with open(tmp_path / "final.stderr", "w") as err:
        final = _start(log_dir, path, err)
        try:
            assert final.wait(timeout=10 * WAIT_S) == 0, (tmp_path / "final.stderr").read_text()
        finally:
            if final.poll() is None:
                final.kill()
                final.wait()
            _kill_group(final.pid)
    contents = formats.read_log(path)
    assert contents.complete, contents.problem
    last_resume = max(i for i, r in enumerate(contents.records) if r["type"] == "resume")
    after = [r["index"] for r in contents.records[last_resume:] if r["type"] == "episode"]
    assert after == list(range(kept, EPISODES)), story  # the last run went on from the checkpoint
    indices = [r["index"] for r in contents.records if r["type"] == "episode"]
    assert set(indices) == set(range(EPISODES))
    lost = len(indices) - EPISODES  # episodes recorded twice: each cut off between its record and checkpoint
    assert lost <= len(MOMENTS), story
    assert contents.records[-1]["type"] == "checkpoint" and contents.records[-1]["agent"]["episode"] == EPISODES
