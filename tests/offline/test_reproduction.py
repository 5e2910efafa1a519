"""offline.reproduction: verdicts, comparisons and learning speed on tables with known answers;
the panels of real (toy) logs; and notebooks/reproduction.ipynb executing on them and on the
committed data."""
from __future__ import annotations

import importlib.util
import shutil
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from offline import reproduction as rp
from offline.logs import Runs, load_runs
from sim.humanoid.protocol import FIG8

_spec = importlib.util.spec_from_file_location("offline_fixtures", Path(__file__).with_name("fixtures.py"))
fixtures = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = fixtures
_spec.loader.exec_module(fixtures)
toy_logs = fixtures.toy_logs
NOTEBOOK_DATA = Path(__file__).resolve().parents[2] / "notebooks" / "data" / "fig8"

_nb_spec = importlib.util.spec_from_file_location("notebook_runner", Path(__file__).with_name("test_notebooks.py"))
notebook_runner = importlib.util.module_from_spec(_nb_spec)
_nb_spec.loader.exec_module(notebook_runner)


def synthetic(curves: dict[str, list[np.ndarray]]) -> Runs:
    """Runs whose episode returns are given per method, one array per run."""
    rows, runs = [], []
    for method, per_run in curves.items():
        for seed, returns in enumerate(per_run):
            run = f"{method}-seed{seed}"
            runs.append({"run": run, "condition": "panel", "method": method, "seed": seed})
            rows += [{"run": run, "condition": "panel", "method": method, "seed": seed, "episode": e, "ret": float(r)}
                     for e, r in enumerate(returns)]
    return Runs(runs=pd.DataFrame(runs), episodes=pd.DataFrame(rows), actions=pd.DataFrame())


@pytest.mark.parametrize("diff, low, high, at_least, expected", [
    (2.0, 0.5, 3.0, False, rp.HOLDS),
    (2.0, -0.5, 3.0, False, rp.DIRECTION),
    (-1.0, -2.0, 0.5, False, rp.FAILS),
    (0.0, 0.0, 0.0, False, rp.FAILS),  # a tie is not "a beats b"
    (0.0, 0.0, 0.0, True, rp.HOLDS),  # ... but it is "a is no worse than b"
    (0.2, -1.0, 0.6, True, rp.DIRECTION),
    (-0.2, -1.0, 0.6, True, rp.FAILS),  # the mean says a is worse: not the claim's direction
    (-2.0, -3.0, -1.0, True, rp.FAILS),
    (np.nan, np.nan, np.nan, False, rp.UNTESTED),
])
def test_verdict(diff, low, high, at_least, expected):
    assert rp.verdict(diff, low, high, at_least=at_least) == expected


def test_compare_is_the_difference_of_the_final_means_with_an_interval():
    # finals (mean of the last 10 episodes) 1, 2, 3 against -1, -2, -3: the difference is 4
    runs = synthetic({"dcob": [np.r_[np.zeros(5), np.full(10, v)] for v in (1, 2, 3)],
                      "grid3": [np.r_[np.zeros(5), np.full(10, v)] for v in (-1, -2, -3)]})
    diff, low, high = rp.compare(runs, "dcob", "grid3", n_boot=2000)
    assert diff == pytest.approx(4.0) and 2.0 <= low < 4.0 < high <= 6.0
    assert np.isnan(rp.compare(runs, "dcob", "grid5")[0])
    finals = rp.final_table({"p": runs})
    assert finals.set_index("method").loc["dcob", ["runs", "mean", "sd"]].tolist() == pytest.approx([3, 2.0, 1.0])


def test_a_panel_races_and_compares_only_with_enough_runs_of_each_method():
    """Two runs of a method are too few (rp.MIN_RUNS = 3), whatever the other method has."""
    flat = [np.zeros(20)]
    runs = synthetic({"dcob": flat * 3, "grid3": flat * 2})
    assert rp.enough_runs(runs, ["dcob"]) and not rp.enough_runs(runs, ["dcob", "grid3"])
    assert not rp.enough_runs(runs) and not rp.enough_runs(runs, ["grid5"])  # a method absent has no runs
    assert rp.enough_runs(synthetic({"dcob": flat * 3, "grid3": flat * 4}))
    claim = rp.Claim("C2", ("p",), "dcob", "grid3", at_least=True)
    assert rp.claims_table({"p": runs}, [claim], n_boot=200)["verdict"].tolist() == [rp.TOO_FEW]


def test_learning_speed_of_a_step_follows_the_low_pass_closed_form():
    """A step from 0 to 10 at episode 20: start 0, best final 10, mark 5; the low-pass
    y_n = 10(1 − 0.9^(n−19)) first reaches 5 at n = 26. A flat method never does."""
    step = np.r_[np.zeros(20), np.full(30, 10.0)]
    runs = synthetic({"dcob": [step, step], "grid3": [np.zeros(50), np.zeros(50)]})
    mark, first = rp.learning_speed(runs, last=10, time_constant=10, fraction=0.5)
    start = (0.0 * 4 + 0.0 * 2) / 6  # the first 10 episodes of every run are 0
    assert mark == pytest.approx(start + 0.5 * (10 - start))
    assert first["dcob"] == 26.0 and np.isnan(first["grid3"])
    mark, first = rp.learning_speed(synthetic({"dcob": [np.zeros(30)]}))
    assert np.isnan(mark) and np.isnan(first["dcob"])  # nothing learned: no mark


def test_one_lucky_first_episode_does_not_pass_the_mark():
    """Returns 2, then 0 to episode 19, then 1: start 0.2 (the first 10), mark 0.2 + 0.5·0.8 = 0.6.
    The filter starts from the start: y_0 = 0.2 + 1.8/10 = 0.38 (not 2), y_19 = 0.38·0.9^19,
    then y_n = 1 − (1 − y_19)·0.9^(n−19), which first reaches 0.6 at n = 28."""
    runs = synthetic({"dcob": [np.r_[2.0, np.zeros(19), np.ones(30)]]})
    mark, first = rp.learning_speed(runs, last=10, time_constant=10, fraction=0.5)
    assert mark == pytest.approx(0.6)
    y19 = 0.38 * 0.9 ** 19
    n = 19 + int(np.ceil(np.log(0.4 / (1 - y19)) / np.log(0.9)))
    assert n == 28 and first["dcob"] == n


def test_paper_claims_of_a_panel():
    seven = rp.paper_claims("7dof-sprdmp-crawl", 7, ["dcob", "wf-dcob", "grid3"])
    assert [(c.name, c.a, c.b, c.at_least) for c in seven] == [
        ("C1", "dcob", "grid3", False), ("C2", "dcob", "grid3", False), ("C4", "wf-dcob", "dcob", False)]
    finals = pd.DataFrame({"panel": ["4dof-grid-crawl-4dof"] * 2, "method": ["dcob", "wf-dcob"], "mean": [1.0, 2.0]})
    four = rp.paper_claims("4dof-grid-crawl-4dof", 4, ["dcob", "wf-dcob", "grid3", "grid5"], finals)
    assert [(c.name, c.a, c.b, c.at_least) for c in four] == [
        ("C1", "wf-dcob", "grid3", False), ("C1", "wf-dcob", "grid5", False), ("C2", "dcob", "grid5", False),
        ("C4", "dcob", "wf-dcob", True)]
    turn = rp.paper_claims("4dof-grid-turn", 4, ["dcob", "wf-dcob", "grid3", "grid5"], finals, tested=("C1",))
    assert [c.name for c in turn] == ["C1", "C1"]
    assert rp.overall([rp.HOLDS, rp.DIRECTION, rp.UNTESTED]) == rp.DIRECTION
    assert rp.overall([rp.HOLDS, rp.FAILS]) == rp.FAILS and rp.overall([rp.UNTESTED]) == rp.UNTESTED


def test_a_panel_whose_runs_all_end_at_the_return_floor_is_not_informative():
    """Returns just below −40 differ by the last action's overshoot: the claim gets no verdict."""
    rng = np.random.default_rng(0)
    runs = synthetic({"dcob": [rng.uniform(-41, -40.5, 30) for _ in range(4)],
                      "grid3": [rng.uniform(-42.5, -42, 30) for _ in range(4)]})
    claim = [rp.Claim("C2", ("panel",), "dcob", "grid3")]
    runs.episodes["end_reason"] = rp.FLOOR_END
    at_floor = rp.claims_table({"panel": runs}, claim, n_boot=500)
    assert at_floor["verdict"].tolist() == [rp.AT_FLOOR] and at_floor["diff"].iloc[0] > 1  # the numbers stay
    runs.episodes.loc[runs.episodes.index[-1], "end_reason"] = "time-limit"  # one run's last episode lived
    assert rp.claims_table({"panel": runs}, claim, n_boot=500)["verdict"].tolist() == [rp.HOLDS]
    assert rp.overall([rp.AT_FLOOR, rp.UNTESTED]) == rp.AT_FLOOR
    assert rp.overall([rp.AT_FLOOR, rp.HOLDS]) == rp.HOLDS


def test_a_method_with_fewer_than_three_runs_gets_no_verdict():
    """One run a method gives a zero-width "interval": the numbers stay, the verdict does not."""
    rng = np.random.default_rng(1)
    claim = [rp.Claim("C4", ("panel",), "dcob", "wf-dcob", at_least=True)]
    for n_wf, expected in ((1, rp.TOO_FEW), (2, rp.TOO_FEW), (3, rp.HOLDS)):
        runs = synthetic({"dcob": [rng.normal(10, 0.1, 20) for _ in range(3)],
                          "wf-dcob": [rng.normal(0, 0.1, 20) for _ in range(n_wf)]})
        table = rp.claims_table({"panel": runs}, claim, n_boot=500)
        assert table["verdict"].tolist() == [expected] and table["diff"].iloc[0] == pytest.approx(10, abs=0.2)
    assert rp.overall([rp.TOO_FEW, rp.UNTESTED]) == rp.TOO_FEW and rp.overall([rp.TOO_FEW, rp.HOLDS]) == rp.HOLDS


def test_evaluation_table_averages_each_run_then_the_runs():
    """Per method and temperature: each run's mean evaluation return, their mean and SD over runs."""
    rows = []
    for method, seed, tau, returns, ends in [("grid3", 0, 0.0, [-41.0], ["return-floor"]),
                                             ("dcob", 0, 0.0, [6.0], ["time-limit"]),
                                             ("dcob", 1, 0.0, [2.0], ["time-limit"]),
                                             ("dcob", 0, 0.02, [1.0, 3.0], ["time-limit", "return-floor"])]:
        run = f"{method}-seed{seed}-eval-tau{tau}"
        rows += [{"run": run, "condition": "panel", "method": method, "seed": seed, "episode": e, "ret": r,
                  "end_reason": end, "tau": tau} for e, (r, end) in enumerate(zip(returns, ends))]
    runs = Runs(runs=pd.DataFrame(), episodes=pd.DataFrame(rows), actions=pd.DataFrame())
    table = rp.evaluation_table({"panel": runs})
    assert table[["method", "tau"]].values.tolist() == [["dcob", 0.0], ["dcob", 0.02], ["grid3", 0.0]]
    table = table.set_index(["method", "tau"])
    assert table.loc[("dcob", 0.0), ["runs", "mean"]].tolist() == [2, 4.0]
    assert table.loc[("dcob", 0.0), "sd"] == pytest.approx(np.sqrt(8.0))
    assert table.loc[("dcob", 0.0), "per_run"] == [6.0, 2.0] and table.loc[("dcob", 0.0), "full_length"] == 1.0
    assert table.loc[("dcob", 0.02), "mean"] == 2.0 and table.loc[("dcob", 0.02), "full_length"] == 0.5
    assert np.isnan(table.loc[("grid3", 0.0), "sd"]) and table.loc[("grid3", 0.0), "full_length"] == 0.0


@pytest.fixture(scope="module")
def panel_dir(toy_logs, tmp_path_factory) -> Path:
    """Two panels of Fig. 8 made of real (toy-maze) logs; the others missing."""
    root = tmp_path_factory.mktemp("fig8")
    for panel in (FIG8[0].folder, FIG8[2].folder):
        (root / panel).mkdir()
        for path in toy_logs.paths:
            shutil.copy(path, root / panel)
    return root


def test_load_panels_names_the_missing_ones(panel_dir, toy_logs):
    panels = rp.load_panels(panel_dir, [p.folder for p in FIG8])
    assert list(panels.runs) == [FIG8[0].folder, FIG8[2].folder]
    assert panels.missing == [p.folder for p in FIG8 if p.folder not in panels.runs]
    assert len(panels.runs[FIG8[0].folder]) == len(toy_logs.paths)
    table = rp.claims_table(panels.runs, [rp.Claim("C2", (FIG8[0].folder, FIG8[1].folder), "dcob", "grid3")],
                            n_boot=500)
    assert table["verdict"].tolist()[1] == rp.UNTESTED and table["verdict"].tolist()[0] != rp.UNTESTED


def test_reproduction_notebook_on_some_panels(panel_dir):
    no_evaluations = panel_dir / "no-evaluations"
    notebook = notebook_runner._execute("reproduction.ipynb", {"DCOB_FIG8_DIR": str(panel_dir),
                                                               "DCOB_FIG8_EVAL_DIR": str(no_evaluations)})
    text = notebook_runner._outputs(notebook)
    assert "image/png" in text and "2 of 8 panels have runs" in text and "missing (not run yet)" in text
    assert f"{no_evaluations}: no evaluations kept" in text
    assert "C1 (learns fastest)" in text and "C2" in text


def test_reproduction_notebook_on_the_committed_data():
    committed = [p.folder for p in FIG8 if any((NOTEBOOK_DATA / p.folder).glob("*.msgpack"))]
    text = notebook_runner._outputs(notebook_runner._execute("reproduction.ipynb", {}))
    assert f"{len(committed)} of 8 panels have runs" in text
    in_progress = [panel for panel in committed
                   if not rp.enough_runs(load_runs(NOTEBOOK_DATA / panel, actions=False))]
    turn = next(p for p in FIG8 if p.task == "turn")
    assert not [line for line in text.split("\\n") if turn.folder in line and (" C2 " in line or " C4 " in line)]
    eval_data = NOTEBOOK_DATA.with_name("fig8-eval")
    evaluated = [p.folder for p in FIG8 if any((eval_data / p.folder).glob("*.msgpack"))]
    if evaluated:  # every kept evaluation log is tabled, greedy ones at tau 0
        assert f"data/fig8-eval: evaluations of {', '.join(evaluated)}" in text
        greedy = rp.evaluation_table(rp.load_panels(eval_data, evaluated, evaluations=True).runs)
        assert (greedy["tau"] == 0).any() and greedy["runs"].sum() == sum(
            len(list((eval_data / p).glob("*.msgpack"))) for p in evaluated)
    if in_progress:  # a panel committed run by run does not race before it has the runs
        assert f"no race yet (fewer than {rp.MIN_RUNS} runs of a method): {', '.join(in_progress)}" in text
