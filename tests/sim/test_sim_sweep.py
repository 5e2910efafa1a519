"""``sim sweep``: the product of conditions × methods × runs as independent runs, on local
processes and on a Dask cluster; finished runs are skipped, partial ones continued."""
from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from onboard.formats import read_log
from sim.cli import main
from sim.experiment import RunConfig
from sim.humanoid.runner import RunOutcome, read_run
from sim.humanoid.sweep import summary, sweep_configs

SWEEP = ["sweep", "--conditions", "3dof-grid,5dof-grid", "--methods", "dcob", "--runs", "2", "--episodes", "2",
         "--max-episode-seconds", "0.5"]


def test_the_product_of_conditions_methods_and_runs():
    configs = sweep_configs(["3dof-grid", "5dof-grid"], ["dcob", "grid3"], runs=3, episodes=5, max_episode_seconds=1.0)
    assert len(configs) == 12 and len(set(configs)) == 12
    assert {c.seed for c in configs} == {0, 1, 2} and {c.task for c in configs} == {"crawl"}
    assert all(c.episodes == 5 and c.max_episode_seconds == 1.0 for c in configs)
    every = sweep_configs(["3dof-grid", "5dof-grid"], None, runs=1, episodes=5)  # Table 2's methods
    assert [c.method for c in every] == ["dcob", "wf-dcob", "grid3", "grid5", "wf3", "wf5",
                                         "dcob", "wf-dcob", "grid3", "wf3"]
    with pytest.raises(ValueError, match="did not run grid5 on 5dof-grid"):
        sweep_configs(["3dof-grid", "5dof-grid"], ["grid5"], runs=1, episodes=5)


def test_the_summary_averages_the_last_ten_episodes_of_complete_runs():
    def outcome(seed: int, returns) -> RunOutcome:
        return RunOutcome("x", RunConfig("5dof-grid", seed=seed, episodes=12), "new", tuple(returns))

    rows = summary([outcome(0, [100.0] * 2 + [1.0] * 10), outcome(1, [3.0] * 12), outcome(2, [5.0] * 3)])
    assert rows == [{"condition": "5dof-grid", "task": "crawl", "method": "dcob", "runs": 3, "complete": 2,
                     "last10_mean": 2.0, "last10_sd": pytest.approx(math.sqrt(2))}]


def check_sweep(log_dir: Path, executor_args: list[str], where: str, capsys) -> None:
    """Run the sweep, again (all skipped), then again after cutting one log (that one resumed)."""
    args = SWEEP + ["--log-dir", str(log_dir)] + executor_args
    assert main(args) == 0
    out = capsys.readouterr().out
    assert f"4 runs on {where}" in out
    logs = sorted(log_dir.glob("humanoid-*.msgpack"))
    assert len(logs) == 4 and out.count(": learnt 2 episodes") == 4
    runs = {p: read_run(p) for p in logs}
    assert all(r.finished(2) and read_log(p).complete for p, r in runs.items())
    assert {(r.config.condition, r.config.seed) for r in runs.values()} == {
        (c, s) for c in ("3dof-grid", "5dof-grid") for s in (0, 1)}
    for condition in ("3dof-grid", "5dof-grid"):
        assert f"{condition:14} crawl       dcob        2/2" in out

    assert main(args) == 0
    assert capsys.readouterr().out.count("already complete: 2 episodes") == 4

    cut = logs[0]
    data = cut.read_bytes()
    cut.write_bytes(data[:len(data) // 2])  # inside the final checkpoint: the run is unfinished
    assert main(args) == 0
    out = capsys.readouterr().out
    assert out.count("already complete") == 3 and f"{cut}: resumed and learnt 2 episodes" in out
    assert read_run(cut).returns == runs[cut].returns and read_run(cut).finished(2)


def test_a_sweep_on_local_processes(tmp_path, capsys):
    check_sweep(tmp_path, ["--workers", "2"], "local processes", capsys)


def test_a_sweep_on_a_dask_cluster(tmp_path, capsys):
    distributed = pytest.importorskip("dask.distributed")
    with distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None) as cluster:
        address = cluster.scheduler_address
        check_sweep(tmp_path, ["--scheduler", address], f"the Dask cluster at {address}", capsys)


def test_sweep_bad_options_give_one_line_naming_the_fix(tmp_path, capsys):
    for args, message in ((["--conditions", "5dof-grid", "--methods", "grid5"], "did not run grid5 on 5dof-grid"),
                          (["--conditions", "8dof-grid"], "unknown condition '8dof-grid'")):
        assert main(["sweep", "--log-dir", str(tmp_path)] + args) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("argv, message", [
    (["sweep", "--conditions", "5dof-grid", "--runs", "0"], "argument --runs: must be at least 1, got 0"),
    (["sweep", "--conditions", "5dof-grid", "--workers", "two"], "argument --workers: 'two' is not a whole number"),
    (["run", "--condition", "5dof-grid", "--episodes", "-3"], "argument --episodes: must be at least 1, got -3"),
    (["run", "--condition", "5dof-grid", "--max-episode-seconds", "nan"],
     "argument --max-episode-seconds: must be a finite number > 0, got 'nan'"),
    (["run", "--condition", "5dof-grid", "--physics-dt", "0"], "argument --physics-dt: must be a finite number > 0"),
    (["run", "--condition", "5dof-grid", "--checkpoint-every", "0"], "argument --checkpoint-every: must be at least 1"),
    (["run", "--condition", "5dof-grid", "--seed", "-1"], "argument --seed: must be at least 0, got -1"),
    (["bench", "--humanoid", "--episodes", "0"], "argument --episodes: must be at least 1, got 0"),
    (["replay", "log.msgpack", "--out", "m.gif", "--episode", "-2"], "argument --episode: must be at least 0"),
    (["view", "--episode", "x"], "argument --episode: 'x' is not a whole number"),
    (["table2", "--jsn"], "unrecognized arguments: --jsn"),
])
def test_bad_option_values_are_one_line_naming_the_option(argv, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(argv + (["--log-dir", str(tmp_path)] if argv[0] in ("run", "sweep") else []))
    err = capsys.readouterr().err
    prefix = "sim: error: " if "unrecognized" in message else f"sim {argv[0]}: error: "  # the top parser's
    assert exit_.value.code == 2 and err.count("\n") == 1 and err.startswith(prefix)
    assert message in err, err
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("command", [[], ["table2"], ["run"], ["sweep"], ["bench"], ["replay"], ["view"]])
def test_help_states_the_exit_codes(command, capsys):
    with pytest.raises(SystemExit):
        main(command + ["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "exit codes: 0 done, 2 bad input" in text and "3 device or run fault, 130 stopped by Ctrl-C" in text


@pytest.mark.parametrize("command", ["run", "sweep", "bench", "bioloid", "replay", "view"])
def test_every_command_has_help_with_an_example(command, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([command, "--help"])
    assert exit_.value.code == 0 and "example" in capsys.readouterr().out


def test_bench_humanoid_reports_the_speeds_and_the_projected_protocol(capsys):
    """One episode a seed (the schema and the arithmetic, not the speed)."""
    assert main(["bench", "--humanoid", "--episodes", "1", "--json"]) == 0  # 5dof-grid: it falls within 2 s
    report = json.loads(capsys.readouterr().out)
    assert report["two_process_speedup"] > 0 and report["rtf_per_core"] > 0 and report["cores"] >= 1
    assert report["full_episodes_per_hour_per_core"] == pytest.approx(3600 * report["rtf_per_core"] / 20)
    assert report["learning_to_physics_ratio"] == pytest.approx(report["rtf_per_core"] / report["physics_only_rtf"])
    assert 0 < report["physics_share_of_learning"] < 1
    # 8 panels (7 crawls and the turn): 3 methods each, Grid5 too in 4 of them; 5 runs of 1000 episodes
    ours, papers = report["protocol"], report["paper_protocol"]
    assert (ours["panels"], ours["runs"], ours["episodes"]) == (8, 28 * 5, 28 * 5 * 1000)
    assert (papers["runs"], papers["episodes"]) == (28 * 15, 28 * 15 * 1000)
    assert ours["core_hours_full_episodes"] == pytest.approx(ours["episodes"] / report["full_episodes_per_hour_per_core"])
    assert main(["bench", "--humanoid", "--condition", "5dof-grid", "--method", "grid5"]) == 2
    assert "did not run grid5 on 5dof-grid" in capsys.readouterr().err
