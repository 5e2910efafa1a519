"""Greedy evaluation of a learnt agent (``onboard eval``, ``onboard export``, ``onboard run --agent``).

The toy maze (real learning by ``onboard demo-toy``'s code) shows that evaluating leaves the
learner bit for bit as it was and that the greedy policy of a trained agent beats a random one;
the virtual King Spider (a real ``onboard run`` log, then ``onboard eval`` as users run it)
shows the evaluation log, that a greedy run repeats exactly in lockstep, and the one-line
refusals of bad input.
"""
from __future__ import annotations

import contextlib
import importlib.util
import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from onboard import toy
from onboard.agent import Agent, AgentInputError, BoltzmannPolicy, GreedyPolicy
from onboard.cli import main
from onboard.demo import run_toy_demo
from onboard.formats import file_digest, pack, read_log, write_document
from onboard.learnt import LearntError, export, load_learnt

_spec = importlib.util.spec_from_file_location(
    "log_fixtures", Path(__file__).resolve().parents[1] / "offline" / "fixtures.py")
fixtures = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = fixtures
_spec.loader.exec_module(fixtures)  # rewrite_header: a log copy with header fields changed

ROOT = Path(__file__).resolve().parents[2]
TRAINED_EPISODES = 300  # the demo's default: the dcob learner reaches the goal in ≥ 90 % of the last 20
MARGIN = 5.0  # the greedy return must beat the random policy's mean by this much (returns: −1/s, +5 at the goal)


def _learner_bytes(agent: Agent) -> bytes:
    """θ, the wires, the traces, the RNG and the schedules, packed bit for bit (all but the
    decision slots, which hold the last choice)."""
    core = {k: v for k, v in agent.core.state().items() if k not in ("prev", "next")}
    return pack({"core": core, "rng": agent.state_dict()["rng"], "episode": agent.episode, "alpha": agent.alpha,
                 "tau": agent.tau})


@pytest.fixture(scope="module")
def toy_log(tmp_path_factory) -> Path:
    directory = tmp_path_factory.mktemp("toy")
    with contextlib.redirect_stdout(io.StringIO()):
        run_toy_demo("dcob", TRAINED_EPISODES, 0, directory, "fast", quiet=True)
    [log] = directory.glob("*.msgpack")
    return log


def test_an_evaluation_leaves_the_learner_bit_for_bit_as_it_was(toy_log):
    learnt = load_learnt(toy_log)
    before = _learner_bytes(learnt.agent)
    policy = GreedyPolicy(learnt.agent)
    results = [toy.run_episode(policy, toy.ToyMaze()) for _ in range(3)]
    assert policy.episode == 3 and all(r.actions > 0 for r in results)
    assert _learner_bytes(learnt.agent) == before
    logged = read_log(toy_log).records[-1]["agent"]["core"]["theta"]
    assert pack(learnt.agent.state_dict()["core"]["theta"]) == pack(logged)


def test_a_greedy_episode_repeats_exactly_and_beats_a_random_policy(toy_log):
    learnt = load_learnt(toy_log)
    greedy = [toy.run_episode(GreedyPolicy(learnt.agent), toy.ToyMaze()) for _ in range(2)]
    assert greedy[0] == greedy[1] and greedy[0].reached
    fresh = Agent(learnt.agent.config, learnt.agent.bfset)
    assert not fresh.core.theta.any()  # every action has the same value: any τ > 0 is uniform
    random_returns = [toy.run_episode(BoltzmannPolicy(fresh, 1.0, seed), toy.ToyMaze()).ret for seed in range(20)]
    assert greedy[0].ret >= np.mean(random_returns) + MARGIN, (greedy[0].ret, random_returns)


def test_a_boltzmann_policy_draws_by_eq_6_and_leaves_the_learner_as_it_was(toy_log):
    """At a fixed state the choices' frequencies follow π(a) ∝ exp((Q_a − max Q)/τ) (a χ² bound
    far in the tail), the same seed repeats an episode, and θ, traces, RNG and schedules stay."""
    learnt = load_learnt(toy_log)
    agent, tau, x = learnt.agent, 0.5, [0.2, 0.2]
    before = _learner_bytes(agent)
    agent.core.observe(np.asarray(x))
    q = agent.core.decision.values.copy()
    expected = np.exp((q - q.max()) / tau)
    expected /= expected.sum()
    assert 0.1 < expected.max() < 0.9  # neither greedy nor uniform: a test of the weights
    policy, n = BoltzmannPolicy(agent, tau, seed=4), 6000
    picks = []
    for _ in range(n):
        picks.append(policy.begin_episode(x).index)
        policy.abort_episode()
    counts = np.bincount(picks, minlength=q.size)
    big = n * expected >= 5
    observed = np.append(counts[big], counts[~big].sum())
    wanted = np.append(n * expected[big], n * expected[~big].sum())
    keep = wanted > 0
    chi2 = float((((observed - wanted) ** 2)[keep] / wanted[keep]).sum())
    df = int(keep.sum()) - 1
    assert chi2 < df + 6 * np.sqrt(2 * df), (chi2, df)
    runs = [toy.run_episode(BoltzmannPolicy(agent, tau, seed=7), toy.ToyMaze()) for _ in range(2)]
    assert runs[0] == runs[1]
    assert _learner_bytes(agent) == before


@pytest.mark.parametrize("tau", [0.0, -1.0, float("inf"), float("nan")])
def test_a_boltzmann_policy_needs_a_finite_positive_tau(toy_log, tau):
    with pytest.raises(AgentInputError, match="finite tau > 0"):
        BoltzmannPolicy(load_learnt(toy_log).agent, tau)


def test_ties_go_to_the_lowest_action_index(toy_log):
    fresh = load_learnt(toy_log).agent
    fresh.core.theta[:] = 0.0  # every action ties
    decision = GreedyPolicy(fresh).begin_episode([0.2, 0.2])
    assert decision.index == 0


def test_export_writes_an_agent_file_that_names_its_origin(toy_log, tmp_path, capsys):
    out = tmp_path / "agent.msgpack"
    assert main(["export", str(toy_log), "--out", str(out)]) == 0
    assert "after 300 episodes" in capsys.readouterr().out
    learnt = load_learnt(out)
    assert learnt.episode == TRAINED_EPISODES and learnt.body == "toy-maze"
    assert learnt.exported_from["source_sha256"] == file_digest(toy_log)
    assert _learner_bytes(learnt.agent) == _learner_bytes(Agent.load(out))  # Agent.load reads it too
    assert _learner_bytes(learnt.agent) == _learner_bytes(load_learnt(toy_log).agent)


@pytest.mark.parametrize("case", ["missing", "not-an-agent", "no-such-episode", "onto-the-log"])
def test_export_bad_input_is_one_line_exit_2(toy_log, tmp_path, capsys, case):
    out = tmp_path / "agent.msgpack"
    args, needle = {
        "missing": ([str(tmp_path / "nope.msgpack"), "--out", str(out)], "file not found"),
        "not-an-agent": ([str(_bfset_file(tmp_path)), "--out", str(out)], "expected a 'dcob-agent' file"),
        "no-such-episode": ([str(toy_log), "--episode", "7", "--out", str(out)], "no checkpoint after 7 episodes"),
        "onto-the-log": ([str(toy_log), "--out", str(toy_log)], "is the log itself"),
    }[case]
    before = toy_log.read_bytes()
    assert main(["export", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err, err
    assert toy_log.read_bytes() == before and not out.exists()


def _bfset_file(tmp_path: Path) -> Path:
    path = tmp_path / "bf.msgpack"
    write_document(path, "bfset", 1, {"note": "not an agent"})
    return path


def test_a_learnt_agent_of_a_body_is_refused_for_another(toy_log):
    from onboard.learnt import check_fits

    learnt = load_learnt(toy_log)
    with pytest.raises(LearntError, match="learnt on the toy-maze, not on the king-spider"):
        check_fits(learnt, body="king-spider", state_names=("q0", "q1"), what="the king-spider")
    with pytest.raises(LearntError, match="method is dcob, not grid3"):
        check_fits(learnt, body="toy-maze", state_names=toy.STATE_NAMES, what="the maze", method="grid3")
    with pytest.raises(LearntError, match="another BF set"):
        check_fits(learnt, body="toy-maze", state_names=toy.STATE_NAMES, what="the maze", bfset_digest="0" * 64)
    check_fits(learnt, body="toy-maze", state_names=toy.STATE_NAMES, what="the maze", method="dcob",
               bfset_digest=learnt.agent.bfset.digest)


# ------------------------------------------------------------------ the virtual King Spider

def _onboard(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "onboard.cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=600)


@pytest.fixture(scope="module")
def spider_log(tmp_path_factory) -> Path:
    pytest.importorskip("pybullet")
    logs = tmp_path_factory.mktemp("spider")
    done = _onboard("run", "--auto-start", "--episodes", "2", "--max-episode-seconds", "2", "--log-dir", str(logs))
    assert done.returncode == 0, done.stderr
    [log] = logs.glob("*.msgpack")
    return log


def _actions(log: Path) -> list[tuple[int, int]]:
    return [(r["episode"], r["action"]) for r in read_log(log).records if r["type"] == "action"]


def test_onboard_eval_on_the_virtual_robot_logs_greedy_episodes_that_repeat_exactly(spider_log, tmp_path):
    digest = file_digest(spider_log)
    outcomes = []
    for k in range(2):
        done = _onboard("eval", str(spider_log), "--auto-start", "--episodes", "2", "--json",
                        "--log-dir", str(tmp_path / f"eval{k}"))
        assert done.returncode == 0, done.stderr
        outcomes.append(json.loads(done.stdout))
    assert file_digest(spider_log) == digest  # the source log, its checkpoints included, is untouched
    first, second = outcomes
    assert [e["ret"] for e in first["episodes"]] == [e["ret"] for e in second["episodes"]]  # lockstep: bit for bit
    assert _actions(Path(first["log"])) == _actions(Path(second["log"]))
    contents = read_log(first["log"])
    evaluation = contents.header["evaluation"]
    assert evaluation["source_sha256"] == digest and evaluation["episode"] == 2 and evaluation["episodes"] == 2
    assert contents.header["run_config"]["max_episode_seconds"] == 2.0  # the source run's episode settings
    episodes = [r for r in contents.records if r["type"] == "episode"]
    assert [e["index"] for e in episodes] == [0, 1] and all(e["tau"] == 0 for e in episodes)
    assert not any(r["type"] == "checkpoint" for r in contents.records)
    returns = [e["ret"] for e in first["episodes"]]
    assert first["mean_return"] == pytest.approx(np.mean(returns))
    assert first["sd_return"] == pytest.approx(np.std(returns, ddof=1))

    from offline.logs import load_runs

    runs = load_runs([spider_log, first["log"]])
    assert list(runs.runs["run"]) == [spider_log.stem] and list(runs.evaluations["checkpoint_episode"]) == [2]
    both = load_runs([spider_log, first["log"]], evaluations=True)
    assert sorted(both.runs["evaluation"]) == [False, True]


def test_onboard_eval_prints_a_table_and_takes_an_earlier_checkpoint(spider_log, tmp_path):
    done = _onboard("eval", str(spider_log), "--auto-start", "--episodes", "1", "--episode", "1",
                    "--log-dir", str(tmp_path))
    assert done.returncode == 0, done.stderr
    assert "to the wall" in done.stdout and "mean return" in done.stdout and "after 1 episodes" in done.stderr
    [log] = tmp_path.glob("*-eval-*.msgpack")
    assert read_log(log).header["evaluation"]["episode"] == 1


def test_onboard_run_from_an_agent_starts_a_new_run_with_its_own_log(spider_log, tmp_path):
    agent = tmp_path / "agent.msgpack"
    assert main(["export", str(spider_log), "--out", str(agent)]) == 0
    done = _onboard("run", "--agent", str(agent), "--auto-start", "--episodes", "1", "--max-episode-seconds", "1",
                    "--log-dir", str(tmp_path / "logs"))
    assert done.returncode == 0, done.stderr
    [log] = (tmp_path / "logs").glob("*.msgpack")
    contents = read_log(log)
    assert contents.header["agent_source"]["source_sha256"] == file_digest(agent)
    assert contents.header["agent_source"]["exported_from"]["episode"] == 2
    first = next(r for r in contents.records if r["type"] == "action")
    assert first["episode"] == 0  # a new run: the episodes count from 0
    source_theta = load_learnt(spider_log).agent.core.theta
    assert contents.header["bfset_digest"] == load_learnt(spider_log).agent.bfset.digest and source_theta.any()


@pytest.mark.parametrize("case", ["missing", "compact-copy", "humanoid-or-toy-log", "other-bf-set", "agent-file",
                                  "no-such-episode"])
def test_onboard_eval_bad_input_is_one_line_exit_2(spider_log, toy_log, tmp_path, case):
    from offline.compact import compact_logs

    if case == "missing":
        log, needle = tmp_path / "nope.msgpack", "file not found"
    elif case == "compact-copy":
        log, needle = compact_logs([spider_log], tmp_path)[0].target, "compact copy"
    elif case == "humanoid-or-toy-log":
        log, needle = toy_log, "not a log of `onboard run`"
    elif case == "other-bf-set":
        log = fixtures.rewrite_header(spider_log, tmp_path / spider_log.name, bfset_digest="0" * 64)
        needle = "another BF set"
    elif case == "agent-file":
        log, needle = tmp_path / "agent.msgpack", "an agent file has no robot run"
        export(load_learnt(spider_log), log)
    else:
        log, needle = spider_log, "no checkpoint after 9 episodes; --episode can be 0, 1, 2"  # 0: the fresh learner
    args = ["eval", str(log), "--auto-start", "--log-dir", str(tmp_path / "eval")]
    done = _onboard(*args, *(["--episode", "9"] if case == "no-such-episode" else []))
    assert done.returncode == 2
    err = done.stderr.strip()
    assert err.startswith("onboard eval: ") and len(err.splitlines()) == 1 and needle in err, err
    assert not (tmp_path / "eval").exists()


@pytest.mark.parametrize("args, needle", [
    (["--robot", "dinosaur"], "learnt on the king-spider, not on the dinosaur"),
    (["--method", "grid3"], "method is dcob, not grid3"),
    (["--bf", str(ROOT / "sim/bfsets/5dof-dyn.msgpack")], "another BF set"),
    (["--resume", "x.msgpack"], "--agent starts a new run"),
])
def test_onboard_run_refuses_an_agent_that_does_not_fit(spider_log, tmp_path, args, needle):
    done = _onboard("run", "--agent", str(spider_log), "--auto-start", "--log-dir", str(tmp_path / "logs"), *args)
    assert done.returncode == 2
    err = done.stderr.strip()
    assert err.startswith("onboard run: ") and len(err.splitlines()) == 1 and needle in err, err
    assert not (tmp_path / "logs").exists()

