"""The onboard command line: demo-toy logs a reproducible run; bench reports its schema."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from onboard import formats
from onboard.agent import Agent, AgentConfig
from onboard.bfset import BFSet
from onboard.cli import main


def test_demo_toy_writes_a_log_that_reproduces_the_run(tmp_path, capsys):
    assert main(["demo-toy", "--method", "dcob", "--episodes", "4", "--seed", "3", "--log-dir", str(tmp_path),
                 "--quiet"]) == 0
    (path,) = tmp_path.glob("toy-dcob-seed3-*.msgpack")
    assert str(path) in capsys.readouterr().out
    log = formats.read_log(path)
    assert log.complete and log.problem is None
    episodes = [r for r in log.records if r["type"] == "episode"]
    actions = [r for r in log.records if r["type"] == "action"]
    (checkpoint,) = [r for r in log.records if r["type"] == "checkpoint"]
    assert [e["index"] for e in episodes] == [0, 1, 2, 3]
    assert sum(e["steps"] for e in episodes) == len(actions)
    for e in episodes:  # the per-action rewards add up to the episode return
        assert sum(a["R"] for a in actions if a["episode"] == e["index"]) == pytest.approx(e["ret"])
    # The header alone reproduces the learner: same config, same BF set, same decisions.
    config = AgentConfig.from_dict(log.header["agent_config"])
    bfset = BFSet.from_payload(log.header["bfset"])
    assert bfset.digest == log.header["bfset_digest"]
    from onboard import toy

    agent = Agent(config, bfset)
    replay = [toy.run_episode(agent, toy.ToyMaze()) for _ in range(4)]
    assert [r.ret for r in replay] == pytest.approx([e["ret"] for e in episodes], abs=0)
    assert np.array_equal(agent.core.theta, Agent.from_state_dict(checkpoint["agent"]).core.theta)


def test_bench_quick_json_schema():
    out = subprocess.run([sys.executable, "-m", "onboard.cli", "bench", "--json", "--quick",
                          "--config", "king-spider-dcob"], capture_output=True, text=True, check=True).stdout
    report = json.loads(out)
    (entry,) = report["configs"]
    assert entry["name"] == "king-spider-dcob"
    assert (entry["n_bfs"], entry["n_actions"]) == (243, 243)
    for backend in ("fast", "numpy", "reference"):
        assert entry[backend]["p50_us"] > 0 and entry[backend]["p99_us"] >= entry[backend]["p50_us"]
    assert entry["speedup"] == pytest.approx(entry["numpy"]["p50_us"] / entry["fast"]["p50_us"])
    assert entry["speedup_vs_twin"] == pytest.approx(entry["reference"]["p50_us"] / entry["fast"]["p50_us"])


@pytest.mark.parametrize("argv", [["demo-toy", "--method", "nope"], ["demo-toy", "--episodes", "x"], ["frobnicate"]])
def test_bad_arguments_exit_2_with_a_message(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert "error" in capsys.readouterr().err


def test_episodes_must_be_positive(capsys):
    assert main(["demo-toy", "--episodes", "0"]) == 2
    assert "--episodes" in capsys.readouterr().err


def test_two_runs_in_the_same_second_get_two_logs(tmp_path):
    for _ in range(2):
        assert main(["demo-toy", "--episodes", "1", "--log-dir", str(tmp_path), "--quiet"]) == 0
    assert len(list(tmp_path.glob("toy-dcob-seed0-*.msgpack"))) == 2


def test_bench_robot_cycle_against_the_virtual_robot():
    from onboard.bench import robot_cycle

    report = robot_cycle(None, cycles=20)
    assert report["cycles"] == 20 and 0 < report["cycle_p50_us"] <= report["cycle_p99_us"]
    assert report["reads_p50_us"] > 0 and report["write_p50_us"] > 0
    assert report["free_fraction_p50"] == pytest.approx(1 - report["cycle_p50_us"] / 100_000)
