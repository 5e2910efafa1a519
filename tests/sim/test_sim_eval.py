"""``sim eval`` and ``sim run --agent`` on real humanoid runs: greedy episodes that repeat exactly,
a learner left bit for bit as it was, evaluation logs kept apart from the runs, bad input refused."""
from __future__ import annotations

import dataclasses
import importlib.util
import json
import sys
from pathlib import Path

import pytest

pytest.importorskip("pybullet")

from offline.compact import compact_logs  # noqa: E402
from offline.logs import load_runs  # noqa: E402
from onboard.agent import GreedyPolicy  # noqa: E402
from onboard.cli import main as onboard_main  # noqa: E402
from onboard.formats import file_digest, pack, read_log  # noqa: E402
from onboard.learnt import load_learnt  # noqa: E402
from sim.cli import main  # noqa: E402
from sim.experiment import RunConfig  # noqa: E402
from sim.humanoid.episode import run_episode  # noqa: E402
from sim.humanoid.runner import execute, make_env  # noqa: E402

_spec = importlib.util.spec_from_file_location(
    "log_fixtures", Path(__file__).resolve().parents[1] / "offline" / "fixtures.py")
fixtures = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = fixtures
_spec.loader.exec_module(fixtures)  # rewrite_header: a log copy with header fields changed

CONFIG = RunConfig("5dof-grid", "crawl", "dcob", seed=2, episodes=3, max_episode_seconds=1.0, action_records="none",
                   checkpoint_every=2)


@pytest.fixture(scope="module")
def run_log(tmp_path_factory) -> Path:
    return Path(execute(CONFIG, tmp_path_factory.mktemp("runs")).path)


def _eval(capsys, *args: str) -> dict:
    assert main(["eval", *args, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def _actions(log: str) -> bytes:
    return pack([(r["episode"], r["action"], r["x"], r["u"]) for r in read_log(log).records if r["type"] == "action"])


def test_sim_eval_logs_greedy_episodes_that_repeat_exactly(run_log, tmp_path, capsys):
    digest = file_digest(run_log)
    first = _eval(capsys, str(run_log), "--episodes", "2", "--log-dir", str(tmp_path))
    second = _eval(capsys, str(run_log), "--episodes", "2", "--log-dir", str(tmp_path))
    returns = [e["ret"] for e in first["episodes"]]
    assert returns[0] == returns[1] == [e["ret"] for e in second["episodes"]][0]  # deterministic physics, τ = 0
    assert _actions(first["log"]) == _actions(second["log"]) and _actions(first["log"])  # every action recorded
    assert file_digest(run_log) == digest
    contents = read_log(first["log"])
    assert Path(first["log"]).name.startswith(f"{CONFIG.name}-eval-")
    assert contents.header["evaluation"]["source_sha256"] == digest and contents.header["evaluation"]["episode"] == 3
    assert all(r["tau"] == 0 for r in contents.records if r["type"] == "episode")
    assert first["sd_return"] == 0.0 and first["mean_return"] == returns[0]


def test_sim_eval_at_a_fixed_tau_repeats_with_its_seed(run_log, tmp_path, capsys):
    """--tau: Boltzmann episodes, logged with their τ; the same --seed gives the same actions,
    another seed other ones (5-DoF-Grid DCOB has 729 actions to draw from)."""
    digest = file_digest(run_log)
    runs = [_eval(capsys, str(run_log), "--episodes", "2", "--tau", "0.5", "--seed", seed, "--log-dir", str(tmp_path))
            for seed in ("3", "3", "4")]
    assert _actions(runs[0]["log"]) == _actions(runs[1]["log"]) != _actions(runs[2]["log"])
    contents = read_log(runs[0]["log"])
    assert contents.header["evaluation"]["policy"] == "boltzmann: tau = 0.5 fixed, draws seeded with 3, no update"
    assert all(r["tau"] == 0.5 and r["alpha"] == 0 for r in contents.records if r["type"] == "episode")
    assert file_digest(run_log) == digest
    with pytest.raises(SystemExit) as refused:
        main(["eval", str(run_log), "--tau", "0"])
    assert refused.value.code == 2
    assert "argument --tau: must be a finite number > 0" in capsys.readouterr().err


def test_sim_eval_runs_in_the_world_its_log_names(run_log, tmp_path, capsys):
    """The environment is rebuilt from the log's env, not from this code's defaults: a log whose
    floor was another is evaluated on that floor (and returns otherwise), one whose env this
    code cannot build is refused in one line."""
    env = read_log(run_log).header["env"]
    other = fixtures.rewrite_header(run_log, tmp_path / "floor.msgpack",
                                    env={**env, "physics": {**env["physics"], "floor_friction": 0.3}})
    as_run = _eval(capsys, str(run_log), "--episodes", "1", "--log-dir", str(tmp_path))
    slippery = _eval(capsys, str(other), "--episodes", "1", "--log-dir", str(tmp_path))
    assert read_log(slippery["log"]).header["env"]["physics"]["floor_friction"] == 0.3
    assert read_log(as_run["log"]).header["env"] == env
    assert slippery["mean_return"] != as_run["mean_return"]
    broken = fixtures.rewrite_header(run_log, tmp_path / "broken.msgpack", env={**env, "physics": {"dt": "fast"}})
    assert main(["eval", str(broken), "--log-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "its header's env does not describe an environment of this version" in err and "\n" not in err


def test_an_earlier_checkpoint_and_the_text_table(run_log, tmp_path, capsys):
    assert main(["eval", str(run_log), "--episode", "2", "--episodes", "1", "--log-dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "mean return" in out and "time-limit" in out
    [log] = tmp_path.glob("*.msgpack")
    assert read_log(log).header["evaluation"]["episode"] == 2


def test_greedy_episodes_leave_the_learner_bit_for_bit_as_it_was(run_log):
    learnt = load_learnt(run_log)
    agent = learnt.agent
    def learnt_state() -> bytes:  # all but the decision slots, which hold the last choice
        core = {k: v for k, v in agent.core.state().items() if k not in ("prev", "next")}
        return pack([core, agent.state_dict()["rng"], agent.episode, agent.alpha, agent.tau])

    before = learnt_state()
    policy = GreedyPolicy(agent)
    with make_env(CONFIG) as env:
        results = [run_episode(env, policy) for _ in range(2)]
    assert results[0] == results[1] and policy.episode == 2
    assert learnt_state() == before


def test_evaluation_logs_are_not_taken_for_the_run(run_log, tmp_path, capsys):
    logs = tmp_path / "logs"
    logs.mkdir()
    source = logs / run_log.name
    source.write_bytes(run_log.read_bytes())
    evaluated = _eval(capsys, str(source), "--episodes", "4", "--log-dir", str(logs))  # more episodes than the run
    outcome = execute(CONFIG, logs, resume="auto")
    assert outcome.status == "complete" and Path(outcome.path) == source
    assert main(["run", "--resume", evaluated["log"]]) == 2
    assert "is an evaluation log" in capsys.readouterr().err
    runs = load_runs(logs)
    assert list(runs.runs["run"]) == [source.stem] and len(runs.evaluations) == 1


def test_sim_run_from_an_agent_is_a_new_run(run_log, tmp_path, capsys):
    agent = tmp_path / "h.msgpack"
    assert onboard_main(["export", str(run_log), "--out", str(agent)]) == 0
    config = dataclasses.replace(CONFIG, episodes=1, agent=str(agent))
    outcome = execute(config, tmp_path / "logs")
    assert Path(outcome.path).name.startswith(f"{CONFIG.name}-from-h-") and outcome.status == "new"
    contents = read_log(outcome.path)
    assert contents.header["agent_source"]["exported_from"]["source_sha256"] == file_digest(run_log)
    assert [r["index"] for r in contents.records if r["type"] == "episode"] == [0]
    assert load_runs(tmp_path / "logs").runs["episodes"].tolist() == [1]


@pytest.mark.parametrize("args, needle", [
    (["--condition", "3dof-grid"], "learnt on the 5dof-grid, not on the humanoid's 3dof-grid"),
    (["--condition", "5dof-grid", "--method", "grid3"], "method is dcob, not grid3"),
])
def test_sim_run_refuses_an_agent_that_does_not_fit(run_log, tmp_path, capsys, args, needle):
    assert main(["run", "--agent", str(run_log), *args, "--episodes", "1", "--log-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err, err
    assert not list(tmp_path.glob("*.msgpack"))


@pytest.mark.parametrize("case", ["missing", "compact-copy", "robot-log", "no-such-episode", "other-bf-set"])
def test_sim_eval_bad_input_is_one_line_exit_2(run_log, tmp_path, capsys, case):
    extra = []
    if case == "missing":
        log, needle = tmp_path / "nope.msgpack", "file not found"
    elif case == "compact-copy":
        log, needle = compact_logs([run_log], tmp_path / "c")[0].target, "compact copy"
    elif case == "robot-log":
        log, needle = fixtures.rewrite_header(run_log, tmp_path / "r.msgpack", run=None), "not a `sim run` log"
    elif case == "no-such-episode":
        log, needle, extra = run_log, "no checkpoint after 1 episodes; --episode can be 2, 3", ["--episode", "1"]
    else:
        log, needle = fixtures.rewrite_header(run_log, tmp_path / "b.msgpack", bfset_digest="0" * 64), "another BF set"
    assert main(["eval", str(log), *extra, "--log-dir", str(tmp_path / "eval")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("sim eval: ") and len(err.splitlines()) == 1 and needle in err, err
    assert not (tmp_path / "eval").exists()

