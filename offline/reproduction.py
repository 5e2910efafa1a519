"""The reproduction of the humanoid claims (SPEC §7, C1–C4) from per-panel folders of run logs.

    panels = load_panels("notebooks/data/fig8", ["7dof-sprdmp-crawl", "5dof-dyn-crawl", ...])
    finals = final_table(panels.runs)                       # final-10 return per method
    table = claims_table(panels.runs, CLAIMS)               # each claim per panel, with a verdict

A panel is one condition and task (a folder of logs, one per run, as ``offline compact`` writes
them). The per-run figure is Fig. 14's: the mean return of the run's last ``last`` episodes.
A comparison of two methods is the difference of their mean figures with a percentile
bootstrap interval over runs (:func:`offline.stats.bootstrap_difference`); its verdict is

- **holds** when the interval lies on the claimed side of zero,
- **holds in direction only** when the difference does but the interval straddles zero,
- **does not hold** otherwise: the difference is on the other side (its interval may still
  reach zero; the table gives it);
- **not informative** when every run of the panel ended each of its last episodes at the
  return floor (the task's −40): the returns then differ only by how far the last action
  overshot the floor, which says nothing about the methods (see :func:`at_the_floor`);
- **too few runs** when either method has fewer than ``MIN_RUNS`` runs: a bootstrap over one or
  two runs is no interval (the numbers are still given).

"Learns fastest" and "converges faster" use the first episode at which a method's low-passed
(Figs. 12–13) mean over runs passes ``fraction`` of the way from the panel's start (the mean of
every run's first ``last`` episodes) to the best method's final figure; a panel races only when
every method has ``MIN_RUNS`` runs (:func:`enough_runs`).

What a run's final Q does without learning (``sim eval``: greedy, or Boltzmann at a fixed τ) is
read from folders of evaluation logs, ``load_panels(..., evaluations=True)``, and tabled by
:func:`evaluation_table`.
"""
from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np
import pandas as pd

from offline.curves import final_per_run, low_pass, method_order, return_curves
from offline.logs import LogWarning, Runs, load_runs
from offline.stats import bootstrap_difference

HOLDS, DIRECTION, FAILS, UNTESTED = "holds", "holds in direction only", "does not hold", "not run"
AT_FLOOR = "not informative (every run at the return floor)"
MIN_RUNS = 3  # per method, for a verdict
TOO_FEW = f"too few runs (fewer than {MIN_RUNS} a method)"
FLOOR_END = "return-floor"  # the end reason of an episode cut off below the task's minimum return
TIME_LIMIT_END = "time-limit"  # the end reason of an episode that lasted its whole length


@dataclass(frozen=True)
class Panels:
    runs: dict[str, Runs]  # panel name -> its runs, in the order asked for
    missing: list[str] = field(default_factory=list)  # panels without a folder or without logs


def load_panels(data_dir: str | os.PathLike, names: Iterable[str], *, evaluations: bool = False) -> Panels:
    """Each panel's logs from ``data_dir/<name>/``; panels without logs are listed as missing.
    ``evaluations=True`` reads folders of evaluation logs (``sim eval``), for :func:`evaluation_table`."""
    runs, missing = {}, []
    for name in names:
        folder = Path(data_dir) / name
        if not folder.is_dir() or not any(folder.rglob("*.msgpack")):
            missing.append(name)
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", LogWarning)  # a run still being written is read as far as it goes
            runs[name] = load_runs(folder, actions=False, evaluations=evaluations)
    return Panels(runs, missing)


def per_run_finals(runs: Runs, last: int = 10) -> pd.DataFrame:
    """One row per run: method, seed, final (mean of its last ``last`` episodes), episodes."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LogWarning)
        return final_per_run(runs, last)


def final_table(panels: Mapping[str, Runs], last: int = 10) -> pd.DataFrame:
    """Per panel and method: runs, the episodes the shortest run reached, mean and SD of the finals."""
    rows = []
    for name, runs in panels.items():
        for method, group in per_run_finals(runs, last).groupby("method", sort=False):
            rows.append({"panel": name, "method": method, "runs": len(group),
                         "episodes": int(group["episodes"].min()), "mean": group["final"].mean(),
                         "sd": group["final"].std(ddof=1) if len(group) > 1 else np.nan})
    return pd.DataFrame(rows, columns=["panel", "method", "runs", "episodes", "mean", "sd"])


def evaluation_table(panels: Mapping[str, Runs]) -> pd.DataFrame:
    """What each run's learnt Q does without learning (``sim eval`` logs, one or more per run):
    per panel, method and policy temperature (0: greedy), the runs evaluated, the mean and SD
    over runs of each run's mean evaluation return, each run's figure (by seed), and the share
    of the episodes that lasted to the time limit (none cut off at the return floor)."""
    rows = []
    for name, runs in panels.items():
        episodes = runs.episodes
        for method in method_order(episodes["method"]):  # the paper's order, then τ ascending
            for tau, group in episodes[episodes["method"] == method].groupby("tau"):
                per_run = group.groupby("seed")["ret"].mean()
                rows.append({"panel": name, "method": method, "tau": tau, "runs": len(per_run),
                             "mean": per_run.mean(), "sd": per_run.std(ddof=1) if len(per_run) > 1 else np.nan,
                             "per_run": [round(float(r), 2) for r in per_run],
                             "full_length": (group["end_reason"] == TIME_LIMIT_END).mean()})
    return pd.DataFrame(rows, columns=["panel", "method", "tau", "runs", "mean", "sd", "per_run", "full_length"])


def verdict(diff: float, low: float, high: float, *, at_least: bool = False) -> str:
    """The claim "a > b" (``at_least``: "a ≥ b") from the difference a − b and its interval."""
    if not np.isfinite(diff):
        return UNTESTED
    if at_least:  # a tie is "no worse": zero is on the claimed side
        return HOLDS if low >= 0 else DIRECTION if diff >= 0 else FAILS
    return HOLDS if low > 0 else DIRECTION if diff > 0 else FAILS


def compare(runs: Runs, a: str, b: str, last: int = 10, *, n_boot: int = 10000, seed: int = 0
            ) -> tuple[float, float, float]:
    """mean(final of a) − mean(final of b) with its 95 % bootstrap interval; NaNs if either is absent."""
    finals = per_run_finals(runs, last)
    x, y = (finals.loc[finals["method"] == m, "final"].to_numpy() for m in (a, b))
    if not len(x) or not len(y):
        return np.nan, np.nan, np.nan
    return bootstrap_difference(x, y, n_boot=n_boot, seed=seed)


def learning_speed(runs: Runs, last: int = 10, time_constant: float = 10, fraction: float = 0.5
                   ) -> tuple[float, dict[str, float]]:
    """The panel's pass mark and, per method, the first episode at which the low-passed mean
    over runs reaches it (NaN: never). Where no method's final beats the start, nothing was
    learned and the mark is NaN. The filter starts from the panel's start, as if the episode
    before the first had returned it: started at the first episode (``low_pass``'s y_0 = x_0),
    one lucky first episode would pass a mark that the turn's small returns put near the start."""
    start = runs.episodes.loc[runs.episodes["episode"] < last, "ret"].mean()
    best = per_run_finals(runs, last).groupby("method")["final"].mean().max()
    curves = return_curves(runs)
    methods = list(dict.fromkeys(curves["method"]))
    if not best > start:
        return np.nan, dict.fromkeys(methods, np.nan)
    mark = start + fraction * (best - start)
    first = {}
    for method in methods:
        curve = curves[curves["method"] == method].sort_values("episode")
        smoothed = low_pass(np.r_[start, curve["mean"].to_numpy()], time_constant)[1:]
        passed = np.flatnonzero(smoothed >= mark)
        first[method] = float(curve["episode"].iloc[passed[0]]) if passed.size else np.nan
    return float(mark), first


def at_the_floor(runs: Runs, last: int = 10) -> bool:
    """Whether every run's last ``last`` episodes all ended at the return floor."""
    episodes = runs.episodes
    if episodes.empty or "end_reason" not in episodes:
        return False
    tail = episodes.sort_values("episode").groupby("run").tail(last)
    return bool((tail["end_reason"] == FLOOR_END).all())


@dataclass(frozen=True)
class Claim:
    """"``a`` beats ``b``" in ``panels`` (``at_least``: "is no worse than")."""

    name: str
    panels: tuple[str, ...]
    a: str
    b: str
    at_least: bool = False
    text: str = ""


def claims_table(panels: Mapping[str, Runs], claims: Sequence[Claim], last: int = 10, *, n_boot: int = 10000
                 ) -> pd.DataFrame:
    """Every claim in every panel it names: the difference, its interval and the verdict."""
    rows = []
    for claim in claims:
        for name in claim.panels:
            runs = panels.get(name)
            diff, low, high = compare(runs, claim.a, claim.b, last, n_boot=n_boot) if runs else (np.nan,) * 3
            said = verdict(diff, low, high, at_least=claim.at_least)
            if said != UNTESTED and not enough_runs(runs, (claim.a, claim.b)):
                said = TOO_FEW
            elif said != UNTESTED and at_the_floor(runs, last):
                said = AT_FLOOR
            rows.append({"claim": claim.name, "panel": name, "comparison": f"{claim.a} {'≥' if claim.at_least else '>'} "
                         f"{claim.b}", "diff": diff, "ci_low": low, "ci_high": high, "verdict": said})
    return pd.DataFrame(rows, columns=["claim", "panel", "comparison", "diff", "ci_low", "ci_high", "verdict"])


def enough_runs(runs: Runs, methods: Iterable[str] | None = None) -> bool:
    """Whether each of ``methods`` (default: every method of the panel) has ``MIN_RUNS`` runs or more,
    so that a comparison or a race between them says more than one run's luck."""
    counts = runs.runs["method"].value_counts()
    methods = counts.index if methods is None else list(methods)
    return all(counts.get(m, 0) >= MIN_RUNS for m in methods)


def overall(verdicts: Iterable[str]) -> str:
    """A claim over several panels: holds if it holds in each, in direction if each points its way."""
    verdicts = list(verdicts)
    tested = [v for v in verdicts if v not in (UNTESTED, AT_FLOOR, TOO_FEW)]
    if not tested:
        return next((v for v in (AT_FLOOR, TOO_FEW) if v in verdicts), UNTESTED)
    if all(v == HOLDS for v in tested):
        return HOLDS
    return DIRECTION if all(v in (HOLDS, DIRECTION) for v in tested) else FAILS


BASELINES = ("grid3", "grid5", "wf3", "wf5")


def paper_claims(panel: str, n_dof: int, methods: Iterable[str], finals: pd.DataFrame | None = None,
                 tested: Iterable[str] | None = None) -> list[Claim]:
    """SPEC §7's final-return claims that a humanoid panel of ``n_dof`` DoF with ``methods`` can test,
    of those named in ``tested`` (default: all; the protocol's panel says which its figure bears on,
    e.g. the 4-DoF turn only C1: the paper's C2 and C4 speak of the 4-DoF crawl, Fig. 8b).

    C1: the better of DCOB and WF-DCOB (by mean final, from ``finals`` of :func:`final_table`)
    beats every baseline run; C2: DCOB beats Grid3 at 6 and 7 DoF, Grid5 at 4 DoF (same
    action-set size); C4: DCOB ≥ WF-DCOB at 3–5 DoF, WF-DCOB > DCOB at 6–7 DoF.
    """
    methods = set(methods)
    claims = []
    ours = [m for m in ("dcob", "wf-dcob") if m in methods]
    if ours:
        best = ours[0]
        if finals is not None and len(ours) == 2:
            means = finals[finals["panel"] == panel].set_index("method")["mean"]
            best = max(ours, key=lambda m: means.get(m, -np.inf))
        claims += [Claim("C1", (panel,), best, b, text="DCOB or WF-DCOB beats the grid baselines")
                   for b in BASELINES if b in methods]
    rival = {6: "grid3", 7: "grid3", 4: "grid5"}.get(n_dof)
    if rival in methods and "dcob" in methods:
        claims.append(Claim("C2", (panel,), "dcob", rival, text="BFTrans matters at the same action-set size"))
    if {"dcob", "wf-dcob"} <= methods:
        claims.append(Claim("C4", (panel,), "dcob", "wf-dcob", at_least=True, text="DCOB ≥ WF-DCOB at 3–5 DoF")
                      if n_dof <= 5 else Claim("C4", (panel,), "wf-dcob", "dcob", text="WF-DCOB > DCOB at 6–7 DoF"))
    if tested is None:
        return claims
    tested = set(tested)
    return [c for c in claims if c.name in tested]
