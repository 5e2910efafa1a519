"""Learning-curve analysis (SPEC §6): loading run logs, curves, low-pass, final performance,
bootstrap comparison, the report and ``offline curves``, on real toy-maze logs."""
from __future__ import annotations

import importlib.util
import shutil
import sys
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from offline import curves as curves_module
from offline.cli import main
from offline.curves import (REPORT_FIGURES, SUMMARY_COLUMNS, final_per_run, final_performance, low_pass,
                            method_order, plot_final_performance, plot_return_curves, plot_smoothed,
                            return_curves, smooth_runs, smoothed_curves, summary_table, write_report)
from offline.logs import EPISODE_COLUMNS, UNLABELLED, LogWarning, Runs, expand_column, load_runs
from offline.stats import bootstrap_difference, compare_methods
from onboard.formats import LogWriter, FormatError, pack, read_log


def _load_fixtures():
    spec = importlib.util.spec_from_file_location("offline_test_fixtures", Path(__file__).with_name("fixtures.py"))
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


fixtures = _load_fixtures()
toy_logs = fixtures.toy_logs  # the session-scoped fixture: six real 30-episode runs, made once

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="session")
def runs(toy_logs):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # clean logs load without any warning
        return load_runs(toy_logs.directory)


def _matrix(episodes: pd.DataFrame, method: str, column: str = "ret") -> np.ndarray:
    """runs × episodes array of ``column`` for one method (all runs the same length)."""
    part = episodes[episodes["method"] == method]
    return part.pivot(index="run", columns="episode", values=column).to_numpy(dtype=float)


# --------------------------------------------------------------------------------- loading

def test_load_directory_files_and_both(toy_logs, runs):
    assert len(runs) == 6 and runs.problems == [] and runs.skipped == []
    assert set(runs.runs["run"]) == {p.stem for p in toy_logs.paths}
    assert method_order(runs.methods) == ["dcob", "grid3"] and runs.conditions == ["toy-maze"]
    assert sorted(zip(runs.runs["method"], runs.runs["seed"])) == sorted(
        (m, s) for m in toy_logs.methods for s in toy_logs.seeds)
    assert runs.runs["complete"].all() and (runs.runs["episodes"] == toy_logs.episodes).all()
    assert list(runs.episodes.columns) == list(EPISODE_COLUMNS)
    assert len(runs.episodes) == 6 * toy_logs.episodes

    from_files = load_runs([str(p) for p in toy_logs.paths])
    pd.testing.assert_frame_equal(from_files.episodes, runs.episodes)
    both = load_runs([toy_logs.directory, toy_logs.paths[0]])  # the same file twice counts once
    assert len(both) == 6 and len(both.episodes) == len(runs.episodes)


def test_recursive_directories_and_duplicate_stems(toy_logs, tmp_path):
    for i, sub in enumerate(("a/deep", "b")):
        (tmp_path / sub).mkdir(parents=True)
        shutil.copy(toy_logs.paths[0], tmp_path / sub / toy_logs.paths[0].name)
    with pytest.warns(LogWarning, match="already taken"):
        loaded = load_runs(tmp_path)
    stem = toy_logs.paths[0].stem
    assert sorted(loaded.runs["run"]) == [stem, f"{stem}~2"]
    assert loaded.episodes.groupby("run").size().tolist() == [toy_logs.episodes] * 2


def test_episode_table_matches_the_log_records_exactly(toy_logs, runs):
    for path in toy_logs.paths:
        contents = read_log(path)
        records = [r for r in contents.records if r["type"] == "episode"]
        table = runs.episodes[runs.episodes["run"] == path.stem]
        assert len(table) == len(records) == toy_logs.episodes
        assert table["episode"].tolist() == [r["index"] for r in records]
        for column, key in (("ret", "ret"), ("steps", "steps"), ("duration", "duration"),
                            ("end_reason", "end_reason"), ("alpha", "alpha"), ("tau", "tau")):
            assert table[column].tolist() == [r[key] for r in records], column
        method = contents.header["agent_config"]["actions"]["method"]
        assert set(table["method"]) == {method} and set(table["seed"]) == {contents.header["seed"]}
        assert set(table["condition"]) == {"toy-maze"}
    assert runs.episodes["steps"].dtype == np.int64 and runs.episodes["episode"].dtype == np.int64


def test_action_table_matches_the_log_records(toy_logs, runs):
    path = toy_logs.paths[0]
    records = [r for r in read_log(path).records if r["type"] == "action"]
    table = runs.actions[runs.actions["run"] == path.stem]
    assert len(table) == len(records)
    assert table["R"].tolist() == [r["R"] for r in records]
    assert table["action"].tolist() == [r["action"] for r in records]
    assert table["episode"].tolist() == [r["episode"] for r in records]
    assert all(np.array_equal(a, r["x"]) for a, r in zip(table["x"], records))
    # steps in the episode record = number of action records of that episode
    counts = table.groupby("episode").size()
    steps = runs.episodes[runs.episodes["run"] == path.stem].set_index("episode")["steps"]
    assert (counts == steps).all()
    wide = expand_column(table, "x", names=["p_x", "p_y"])
    assert wide["p_x"].tolist() == [float(r["x"][0]) for r in records] and "x" not in wide.columns
    assert load_runs(path, actions=False).actions.empty


def test_truncated_log_is_loaded_up_to_its_last_complete_record(toy_logs, tmp_path):
    source = toy_logs.paths[0]
    n_records = len(read_log(source).records)
    cut = fixtures.truncate_copy(source, tmp_path / "cut.msgpack", records=n_records // 2, partial_bytes=9)
    for path in toy_logs.paths[1:]:
        shutil.copy(path, tmp_path / path.name)
    with pytest.warns(LogWarning, match="truncated mid-record"):
        loaded = load_runs(tmp_path)
    assert len(loaded) == 6 and len(loaded.problems) == 1
    problem = loaded.problems[0]
    assert problem.path == cut and problem.run == "cut" and problem.records == n_records // 2
    assert "truncated mid-record" in problem.problem and str(cut) in str(problem)
    assert problem.valid_bytes == fixtures.record_offsets(source)[n_records // 2]
    kept = [r for r in read_log(source).records[:n_records // 2] if r["type"] == "episode"]
    table = loaded.episodes[loaded.episodes["run"] == "cut"]
    assert 0 < len(table) < toy_logs.episodes
    assert table["ret"].tolist() == [r["ret"] for r in kept]
    row = loaded.runs.set_index("run").loc["cut"]
    assert not row["complete"] and "truncated" in row["problem"]
    # the shorter run counts only at the episodes it reached
    curve = return_curves(loaded)
    method = read_log(source).header["agent_config"]["actions"]["method"]
    n = curve[curve["method"] == method].set_index("episode")["n"]
    assert n.iloc[0] == 3 and n.iloc[-1] == 2
    common = return_curves(loaded, common_episodes=True)
    assert common[common["method"] == method]["episode"].max() == len(table) - 1
    assert (common["n"] == 3).all()


def test_condition_labels_from_header(toy_logs, tmp_path):
    fixtures.rewrite_header(toy_logs.paths[0], tmp_path / "a.msgpack", condition="5dof-grid")
    fixtures.rewrite_header(toy_logs.paths[1], tmp_path / "b.msgpack", condition="4dof-grid", task=None)
    fixtures.rewrite_header(toy_logs.paths[2], tmp_path / "c.msgpack", task=None)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a single unlabelled run is not ambiguous: no warning
        loaded = load_runs(tmp_path)
    labels = loaded.runs.set_index("run")["condition"].to_dict()
    assert labels == {"a": "5dof-grid", "b": "4dof-grid", "c": UNLABELLED}


def test_labelled_mixed_conditions_do_not_warn(toy_logs, tmp_path):
    for i, path in enumerate(toy_logs.paths):
        fixtures.rewrite_header(path, tmp_path / path.name, condition="A" if i % 2 else "B")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        loaded = load_runs(tmp_path)
    assert sorted(loaded.conditions) == ["A", "B"]


def test_unlabelled_runs_of_different_methods_warn(toy_logs, tmp_path):
    dcob = next(p for p in toy_logs.paths if "-dcob-" in p.name)
    grid = next(p for p in toy_logs.paths if "-grid3-" in p.name)
    fixtures.rewrite_header(dcob, tmp_path / "one.msgpack", task=None)
    fixtures.rewrite_header(grid, tmp_path / "two.msgpack", task=None)
    with pytest.warns(LogWarning, match="grouped under condition 'unlabelled'"):
        loaded = load_runs(tmp_path)
    assert set(loaded.episodes["condition"]) == {UNLABELLED}


def test_resumed_run_counts_a_redone_episode_once(toy_logs, tmp_path):
    path = tmp_path / "resumed.msgpack"
    shutil.copy(toy_logs.paths[0], path)
    with LogWriter(path, resume=True) as log:  # pretend the run resumed from a checkpoint before episode 29
        log.write("action", episode=29, t=0.0, x=np.zeros(2), action=0, u=np.zeros(3), R=7.0, duration=1.0)
        log.write("episode", index=29, ret=7.0, steps=1, duration=1.0, end_reason="goal", alpha=0.1, tau=0.1)
    loaded = load_runs(path)
    assert len(loaded.episodes) == toy_logs.episodes and loaded.runs["resumes"].iloc[0] == 1
    assert loaded.episodes.set_index("episode").loc[29, "ret"] == 7.0
    assert loaded.actions[loaded.actions["episode"] == 29]["R"].tolist() == [7.0]


# ----------------------------------------------------------------------------- bad inputs

def test_directory_without_logs(tmp_path):
    (tmp_path / "notes.txt").write_text("nothing here")
    with pytest.raises(FormatError, match=r"no run logs \(\*\.msgpack\)") as info:
        load_runs(tmp_path)
    assert str(tmp_path) in str(info.value)
    with pytest.raises(FormatError, match="no such file or directory"):
        load_runs(tmp_path / "missing")
    with pytest.raises(ValueError, match="no logs given"):
        load_runs([])


def test_non_log_msgpack_files(toy_logs, tmp_path):
    plain = fixtures.write_non_log(tmp_path / "plain.msgpack")
    with pytest.raises(FormatError, match="not a 'dcob-log' header") as info:
        load_runs(plain)
    assert str(plain) in str(info.value)
    bfset = fixtures.write_non_log(tmp_path / "sub" / "bf.msgpack", kind="bfset")
    with pytest.raises(FormatError, match="is a 'bfset' file, not a run log"):
        load_runs(bfset)
    with pytest.raises(FormatError, match="no run logs among"):  # a directory holding only a BF set
        with pytest.warns(LogWarning):
            load_runs(tmp_path / "sub")
    shutil.copy(toy_logs.paths[0], tmp_path / "sub" / "run.msgpack")
    with pytest.warns(LogWarning, match="skipped, a 'bfset' file"):
        loaded = load_runs(tmp_path / "sub")  # next to logs, a BF set is skipped
    assert len(loaded) == 1 and loaded.skipped == [(bfset, "a 'bfset' file, not a run log")]
    with pytest.raises(FormatError, match="not a 'dcob-log' header"):  # unknown msgpack inside a directory
        load_runs(tmp_path)


def test_newer_version_log(toy_logs, tmp_path):
    newer = tmp_path / "newer.msgpack"
    newer.write_bytes(pack({"type": "header", "format": "dcob-log", "version": 99, "task": "toy-maze"}))
    shutil.copy(toy_logs.paths[0], tmp_path / "ok.msgpack")
    for target in (newer, tmp_path):
        with pytest.raises(FormatError, match="version 99 is not supported") as info:
            load_runs(target)
        assert str(newer) in str(info.value) and "upgrade" in str(info.value)
    assert fixtures.write_newer_version_log(tmp_path / "n2.msgpack").exists()
    with pytest.raises(FormatError, match="version 99"):
        load_runs(tmp_path / "n2.msgpack")


# ------------------------------------------------------------------------------- curves

def test_return_curves_equal_numpy(runs, toy_logs):
    table = return_curves(runs.episodes)
    assert list(table.columns) == ["condition", "method", "episode", "mean", "sd", "n"]
    assert table["method"].tolist() == ["dcob"] * 30 + ["grid3"] * 30
    for method in toy_logs.methods:
        m = _matrix(runs.episodes, method)
        part = table[table["method"] == method]
        assert part["episode"].tolist() == list(range(toy_logs.episodes))
        np.testing.assert_allclose(part["mean"], m.mean(axis=0), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(part["sd"], m.std(axis=0, ddof=1), rtol=1e-12, atol=1e-12)
        assert (part["n"] == 3).all()
    steps = return_curves(runs, value="steps")
    np.testing.assert_allclose(steps[steps["method"] == "dcob"]["mean"],
                               _matrix(runs.episodes, "dcob", "steps").mean(axis=0))


def test_low_pass_closed_forms():
    for tau in (1, 2.5, 10):
        n = np.arange(60)
        step = np.where(n == 0, 0.0, 1.0)
        np.testing.assert_allclose(low_pass(step, tau), 1 - (1 - 1 / tau) ** n, rtol=0, atol=1e-12)
        np.testing.assert_allclose(low_pass(np.full(40, -3.25), tau), -3.25, rtol=0, atol=1e-14)
    x = pd.Series([1.0, 5.0, np.nan, 2.0], index=[10, 11, 12, 13], name="ret")
    y = low_pass(x, 2)
    assert isinstance(y, pd.Series) and list(y.index) == [10, 11, 12, 13] and y.name == "ret"
    np.testing.assert_allclose(y.to_numpy(), [1.0, 3.0, 3.0, 2.5])  # NaN holds the state
    np.testing.assert_array_equal(low_pass([np.nan, 4.0, 0.0], 4), [np.nan, 4.0, 3.0])
    assert low_pass([], 10).shape == (0,)
    for bad in (0.5, 0, -1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="time constant"):
            low_pass([1.0, 2.0], bad)


def test_smoothed_curves_are_the_mean_of_per_run_low_passes(runs, toy_logs):
    table = smoothed_curves(runs.episodes, time_constant=10)
    per_run = smooth_runs(runs, 10)
    for method in toy_logs.methods:
        m = _matrix(runs.episodes, method)
        smoothed = np.array([low_pass(row, 10) for row in m])
        np.testing.assert_allclose(_matrix(per_run, method, "smoothed"), smoothed, rtol=1e-12)
        part = table[table["method"] == method]
        np.testing.assert_allclose(part["mean"], smoothed.mean(axis=0), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(part["sd"], smoothed.std(axis=0, ddof=1), rtol=1e-12, atol=1e-12)


def test_final_performance_is_mean_and_sd_of_last_ten_means(runs, toy_logs):
    per_run = final_per_run(runs.episodes, last=10)
    assert len(per_run) == 6 and (per_run["episodes"] == 30).all()
    table = final_performance(runs.episodes, last=10)
    assert table["method"].tolist() == ["dcob", "grid3"]
    for method in toy_logs.methods:
        lasts = _matrix(runs.episodes, method)[:, -10:].mean(axis=1)
        row = table[table["method"] == method].iloc[0]
        assert row["mean"] == pytest.approx(lasts.mean(), abs=1e-12)
        assert row["sd"] == pytest.approx(lasts.std(ddof=1), abs=1e-12)
        assert row["n"] == 3 and row["episodes_min"] == row["episodes_max"] == 30
        got = per_run[per_run["method"] == method].sort_values("seed")["final"].to_numpy()
        runs_by_seed = runs.episodes[runs.episodes["method"] == method].sort_values(["seed", "episode"])
        expected = runs_by_seed.groupby("seed")["ret"].apply(lambda s: s.iloc[-10:].mean()).to_numpy()
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)
    five = final_performance(runs.episodes, last=5)
    assert five.loc[0, "mean"] == pytest.approx(_matrix(runs.episodes, "dcob")[:, -5:].mean(), abs=1e-12)


def test_short_runs_are_averaged_over_what_they_have(runs):
    cut = runs.runs["run"][0]
    short = runs.episodes[~((runs.episodes["run"] == cut) & (runs.episodes["episode"] >= 5))]
    with pytest.warns(LogWarning, match=f"fewer than 10 episodes.*{cut} \\(5\\)"):
        per_run = final_per_run(short)
    assert len(per_run) == 6
    row = per_run[per_run["run"] == cut].iloc[0]
    first_five = runs.episodes[(runs.episodes["run"] == cut) & (runs.episodes["episode"] < 5)]["ret"]
    assert row["window"] == row["episodes"] == 5 and row["final"] == pytest.approx(first_five.mean(), abs=1e-12)
    assert (per_run[per_run["run"] != cut]["window"] == 10).all()
    with pytest.raises(ValueError, match="last must be"):
        final_per_run(runs.episodes, last=0)


# ---------------------------------------------------------------------------- bootstrap

def test_bootstrap_matches_the_normal_approximation():
    rng = np.random.default_rng(42)
    a, b = rng.normal(3.0, 2.0, 400), rng.normal(1.0, 1.0, 300)
    diff, low, high = bootstrap_difference(a, b, n_boot=20000, ci=0.95, seed=1)
    assert diff == pytest.approx(a.mean() - b.mean(), abs=1e-12)
    half = 1.959964 * np.sqrt(a.var(ddof=1) / a.size + b.var(ddof=1) / b.size)
    assert (high - low) / 2 == pytest.approx(half, rel=0.10)
    assert (low + high) / 2 == pytest.approx(diff, abs=0.1 * half)
    d90 = bootstrap_difference(a, b, ci=0.90, seed=1)
    assert (d90[2] - d90[1]) / 2 == pytest.approx(1.644854 / 1.959964 * half, rel=0.10)


def test_bootstrap_is_seeded_and_validates():
    a, b = [1.0, 2.0, 4.0, 3.5], [0.5, 1.0, 0.0, 1.5, 0.7]
    assert bootstrap_difference(a, b, seed=3) == bootstrap_difference(a, b, seed=3)
    assert bootstrap_difference(a, b, seed=3) != bootstrap_difference(a, b, seed=4)
    diff, low, high = bootstrap_difference(a, b, n_boot=2000)
    assert low <= diff <= high
    assert bootstrap_difference([2.0, 2.0], [1.0, 1.0]) == (1.0, 1.0, 1.0)
    for args, message in ((([], [1.0]), "empty"), (([1.0, np.nan], [1.0]), "NaN"),
                          (([1.0], [1.0], 0), "n_boot"), (([1.0], [1.0], 10, 1.5), "ci")):
        with pytest.raises(ValueError, match=message):
            bootstrap_difference(*args)


def test_compare_methods(runs):
    per_run = final_per_run(runs)
    table = compare_methods(per_run, n_boot=2000)
    best = final_performance(runs).sort_values("mean").iloc[-1]["method"]
    assert set(table["reference"]) == {best}
    ref = table.set_index("method").loc[best]
    assert ref["diff"] == 0 and np.isnan(ref["ci_low"])
    other = table[table["method"] != best].iloc[0]
    a = per_run[per_run["method"] == other["method"]]["final"].to_numpy()
    b = per_run[per_run["method"] == best]["final"].to_numpy()
    assert (other["diff"], other["ci_low"], other["ci_high"]) == bootstrap_difference(a, b, n_boot=2000)
    fixed = compare_methods(per_run, reference="grid3", n_boot=2000)
    assert set(fixed["reference"]) == {"grid3"}
    with pytest.raises(ValueError, match="reference method 'wf5' has no runs"):
        compare_methods(per_run, reference="wf5")
    one = compare_methods(pd.DataFrame({"method": ["x", "y", "y"], "final": [1.0, 2.0, 3.0]}))
    assert one["ci_low"].isna().all() and one.set_index("method").loc["x", "diff"] == -1.5


# -------------------------------------------------------------------------- figures, report

def test_plots_return_figures(runs):
    for fig in (plot_return_curves(runs), plot_smoothed(runs), plot_smoothed(runs.episodes, per_run=True),
                plot_final_performance(runs)):
        assert len(fig.axes) == 1 and fig.axes[0].get_title() == "toy-maze"
    two = runs.episodes.assign(condition=np.where(runs.episodes["seed"] == 0, "A", "B"))
    assert [ax.get_title() for ax in plot_return_curves(two).axes] == ["A", "B"]


def _check_report(paths, out):
    assert [p.name for p in paths] == [*REPORT_FIGURES, "summary.csv", "summary.md"]
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in paths)  # no staging left
    for png in paths[:3]:
        data = png.read_bytes()
        assert data.startswith(PNG_SIGNATURE) and len(data) > 10_000


def test_write_report(runs, tmp_path):
    out = tmp_path / "report" / "nested"
    paths = write_report(runs, out, n_boot=2000)
    _check_report(paths, out)
    summary = pd.read_csv(out / "summary.csv")
    assert list(summary.columns) == list(SUMMARY_COLUMNS)
    final = final_performance(runs)
    assert summary["method"].tolist() == final["method"].tolist() == ["dcob", "grid3"]
    np.testing.assert_allclose(summary["final_mean"], final["mean"], rtol=1e-9)
    np.testing.assert_allclose(summary["final_sd"], final["sd"], rtol=1e-9)
    assert (summary["runs"] == 3).all() and (summary["episodes_min"] == 30).all()
    expected = summary_table(runs, n_boot=2000)
    np.testing.assert_allclose(summary[["diff", "ci_low", "ci_high"]].to_numpy(dtype=float),
                               expected[["diff", "ci_low", "ci_high"]].to_numpy(dtype=float), rtol=1e-9)
    markdown = (out / "summary.md").read_text()
    rows = [line for line in markdown.splitlines() if line.startswith("| toy-maze |")]
    assert len(rows) == 2
    for line, row in zip(rows, summary.itertuples()):
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert cells[:4] == ["toy-maze", row.method, "3", "30"]
        assert cells[4] == f"{row.final_mean:.4g} ± {row.final_sd:.4g}"
        if row.method == row.reference:
            assert cells[5] == "best"
        else:
            assert cells[5].startswith(f"{row.diff:.4g} [") and cells[5].endswith("]")
    assert "| condition | method | runs | episodes | final (mean ± SD) | Δ to best [95 % CI] |" in markdown
    again = write_report(runs, out, n_boot=2000)  # rewriting over an old report
    _check_report(again, out)


def test_write_report_lists_problems_and_conditions(toy_logs, tmp_path):
    for i, path in enumerate(toy_logs.paths):
        fixtures.rewrite_header(path, tmp_path / "logs" / path.name, condition="A" if i % 2 else "B")
    fixtures.truncate_copy(tmp_path / "logs" / toy_logs.paths[0].name, tmp_path / "logs" / "cut.msgpack",
                           records=300)
    with pytest.warns(LogWarning, match="truncated"):
        loaded = load_runs(tmp_path / "logs")
    with pytest.warns(LogWarning, match="fewer than 10 episodes"):  # the cut run has 6
        paths = write_report(loaded, tmp_path / "out", n_boot=500, reference="grid3")
    assert "Runs with fewer than 10 episodes" in paths[4].read_text() and "- cut (6 episodes)" in paths[4].read_text()
    summary = pd.read_csv(paths[3])
    assert set(zip(summary["condition"], summary["method"])) == {(c, m) for c in "AB" for m in ("dcob", "grid3")}
    markdown = paths[4].read_text()
    assert "cut.msgpack" in markdown and "truncated mid-record" in markdown and "Δ to grid3" in markdown


def test_write_report_removes_partial_output_on_error(runs, tmp_path, monkeypatch):
    out = tmp_path / "report"
    real_replace = curves_module.os.replace

    def failing_replace(src, dst):
        if Path(dst).name == "summary.md":
            raise OSError("disk full")
        real_replace(src, dst)

    monkeypatch.setattr(curves_module.os, "replace", failing_replace)
    with pytest.raises(OSError, match="disk full"):
        write_report(runs, out, n_boot=100)
    assert not out.exists()
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(OSError):
        write_report(runs, out, n_boot=100)
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    monkeypatch.undo()
    with pytest.raises(ValueError, match="no episode records"):
        write_report(Runs(runs.runs.iloc[:0], runs.episodes.iloc[:0], runs.actions.iloc[:0]), tmp_path / "never")
    assert not (tmp_path / "never").exists()


# ---------------------------------------------------------------------------------- CLI

def test_cli_curves_end_to_end(toy_logs, tmp_path, capsys):
    out = tmp_path / "cli-report"
    assert main(["curves", str(toy_logs.directory), "--out", str(out), "--time-constant", "5", "--last", "8"]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert printed[0].startswith("6 runs from 1 condition")
    assert printed[1:] == [str(out / name) for name in (*REPORT_FIGURES, "summary.csv", "summary.md")]
    markdown = (out / "summary.md").read_text()
    assert "last 8 episodes" in markdown and "time constant of 5 episodes" in markdown
    summary = pd.read_csv(out / "summary.csv")
    np.testing.assert_allclose(summary["final_mean"], final_performance(load_runs(toy_logs.directory), 8)["mean"])


def test_cli_curves_bad_input_is_a_one_line_error(toy_logs, tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    cases = [
        ([str(empty)], "no run logs"),
        ([str(fixtures.write_non_log(tmp_path / "x.msgpack"))], "not a 'dcob-log' header"),
        ([str(fixtures.write_newer_version_log(tmp_path / "v99.msgpack"))], "version 99"),
        ([str(toy_logs.directory), "--time-constant", "0.2"], "time constant"),
    ]
    for args, message in cases:
        assert main(["curves", *args[:1], "--out", str(tmp_path / "out"), *args[1:]]) == 2
        err = capsys.readouterr().err
        assert err.startswith("offline: ") and message in err and err.count("\n") == 1, err
    for option, value, message in (("--last", "0", "must be at least 1, got 0"),
                                   ("--time-constant", "nan", "must be a finite number > 0, got 'nan'"),
                                   ("--last", "3.5", "'3.5' is not a whole number")):
        with pytest.raises(SystemExit) as info:
            main(["curves", str(toy_logs.directory), "--out", str(tmp_path / "out"), option, value])
        err = capsys.readouterr().err
        assert info.value.code == 2 and err.count("\n") == 1, err
        assert err.startswith(f"offline curves: error: argument {option}: {message}"), err
    assert not (tmp_path / "out").exists()


def test_cli_curves_on_runs_shorter_than_last(toy_logs, tmp_path, capsys):
    logs = tmp_path / "short"
    logs.mkdir()
    for path in toy_logs.paths[:3] + toy_logs.paths[3:4]:
        fixtures.truncate_copy(path, logs / path.name, records=120)  # a few episodes each, cut mid-episode
    out = tmp_path / "out"
    assert main(["curves", str(logs), "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "fewer than 10 episodes; their final performance is the mean of all the episodes they have" in err
    per_run = final_per_run(load_runs(logs))
    assert (per_run["window"] == per_run["episodes"]).all() and (per_run["episodes"] < 10).all()
    summary = pd.read_csv(out / "summary.csv")
    dcob = per_run[per_run["method"] == "dcob"]["final"]
    assert summary.loc[summary["method"] == "dcob", "final_mean"].item() == pytest.approx(dcob.mean(), abs=1e-12)
    for name in REPORT_FIGURES:
        assert (out / name).read_bytes().startswith(PNG_SIGNATURE)
    assert "Runs with fewer than 10 episodes" in (out / "summary.md").read_text()


def test_cli_curves_skips_empty_header_cut_and_episodeless_logs(toy_logs, tmp_path, capsys):
    logs = tmp_path / "logs"
    logs.mkdir()
    for path in toy_logs.paths:
        shutil.copy(path, logs / path.name)
    (logs / "empty.msgpack").write_bytes(b"")
    header_end = fixtures.record_offsets(toy_logs.paths[0])[0]
    (logs / "header-cut.msgpack").write_bytes(toy_logs.paths[0].read_bytes()[:header_end // 2])
    fixtures.truncate_copy(toy_logs.paths[0], logs / "no-episodes.msgpack", records=5)
    out = tmp_path / "out"
    assert main(["curves", str(logs), "--out", str(out)]) == 0
    err = capsys.readouterr().err
    for name, reason in (("empty.msgpack", "empty (0 bytes)"), ("header-cut.msgpack", "its header is cut off"),
                         ("no-episodes.msgpack", "no episodes")):
        assert f"offline: warning: {logs / name}: skipped, {reason}" in err, err
    assert pd.read_csv(out / "summary.csv")["runs"].sum() == len(toy_logs.paths)
    assert "empty.msgpack: empty (0 bytes)" in (out / "summary.md").read_text()
    assert main(["curves", str(logs / "empty.msgpack"), "--out", str(out)]) == 2
    assert "no run logs among the given paths" in capsys.readouterr().err


def test_cli_export_writes_the_tables_of_load_runs(toy_logs, tmp_path, capsys):
    out = tmp_path / "csv"
    assert main(["export", str(toy_logs.directory), "--csv", str(out), "--actions"]) == 0
    loaded = load_runs(toy_logs.directory)
    episodes = pd.read_csv(out / "episodes.csv")
    assert list(episodes.columns) == list(EPISODE_COLUMNS) and len(episodes) == len(loaded.episodes)
    np.testing.assert_array_equal(episodes["ret"], loaded.episodes["ret"])
    actions = pd.read_csv(out / "actions.csv")
    assert len(actions) == len(loaded.actions)
    np.testing.assert_array_equal(actions[["x0", "x1"]].to_numpy(), np.stack(loaded.actions["x"]))
    u_columns = [c for c in actions.columns if c.startswith("u")]
    np.testing.assert_array_equal(actions[u_columns].to_numpy(), expand_column(loaded.actions, "u")[u_columns])
    assert pd.read_csv(out / "runs.csv")["episodes"].tolist() == loaded.runs["episodes"].tolist()


def test_cli_curves_help(capsys):
    with pytest.raises(SystemExit) as info:
        main(["curves", "--help"])
    assert info.value.code == 0
    text = capsys.readouterr().out
    for option in ("--out", "--time-constant", "--last", "--reference", "LOG_OR_DIR", "summary.md"):
        assert option in text
    with pytest.raises(SystemExit) as info:
        main(["curves", "logs/"])  # --out is required
    assert info.value.code == 2


@pytest.mark.parametrize("plot", [plot_return_curves, plot_smoothed, plot_final_performance],
                         ids=lambda f: f.__name__)
def test_figures_hold_their_titles_and_labels(runs, plot):
    """Everything drawn lies inside the saved image: one panel (the narrowest figure, where a
    long title used to be clipped on both sides) and four panels on two rows."""
    four = runs.episodes.assign(condition=runs.episodes["run"].map(
        {run: f"condition {i % 4}" for i, run in enumerate(runs.runs["run"])}))
    for table in (runs.episodes, four):
        fig = plot(table)
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        drawn, image = fig.get_tightbbox(renderer), fig.bbox_inches
        assert fig.get_layout_engine() is not None and fig._suptitle.get_text()
        title = fig._suptitle.get_window_extent(renderer)
        assert 0 <= title.x0 and title.x1 <= fig.bbox.width and title.y1 <= fig.bbox.height, title
        assert (image.x0 - 1e-6 <= drawn.x0 and drawn.x1 <= image.x1 + 1e-6
                and image.y0 - 1e-6 <= drawn.y0 and drawn.y1 <= image.y1 + 1e-6), (drawn, image)
