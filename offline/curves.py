"""Learning curves, their low-pass, final performance and the report (SPEC §6; paper Figs. 8, 12-14).

Pure functions on the episode table of :func:`offline.logs.load_runs` (``Runs.episodes``;
a ``Runs`` is accepted wherever a table is), returning tables and matplotlib figures; the
notebooks and ``offline curves`` use the same functions::

    runs = load_runs("logs/")
    return_curves(runs.episodes)            # Fig. 8 / 13: mean ± SD over runs per episode
    smoothed_curves(runs.episodes)          # Fig. 13: low-pass per run, then mean ± SD
    final_performance(runs.episodes)        # Fig. 14: mean ± SD of each run's last-10 mean
    plot_return_curves(runs); plot_smoothed(runs); plot_final_performance(runs)
    write_report(runs, "report/")           # PNGs + summary.csv + summary.md

Conventions
    * Groups are (condition, method); conditions keep the table's order, methods follow
      :data:`onboard.actions.METHODS` (dcob, wf-dcob, grid3, grid5, wf3, wf5), others after,
      sorted. Each method has a fixed colour in every figure.
    * "SD over runs" is the sample SD (``ddof=1``); it is NaN for a single run, and the band
      is then not drawn.
    * Runs of a group may have different lengths (a crashed run, a run still going): the
      per-episode statistics use the runs that reached that episode (``n`` says how many).
      ``common_episodes=True`` keeps only the episodes every run of the group reached, as
      the paper's Fig. 13 does (episodes 0-77, "where every run is performed").
    * Figures are ``matplotlib.figure.Figure`` objects with an Agg canvas, made without
      pyplot: no display or global state is needed, nothing piles up in pyplot, and
      notebooks show a returned figure once.
"""
from __future__ import annotations

import math
import os
import shutil
import tempfile
import textwrap
import warnings
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from offline.logs import LogWarning, Runs, load_runs
from offline.stats import compare_methods
from onboard.actions import METHODS

__all__ = [
    "method_order", "method_colors", "return_curves", "low_pass", "smooth_runs", "smoothed_curves",
    "final_per_run", "final_performance", "summary_table", "plot_return_curves", "plot_smoothed",
    "plot_final_performance", "write_report", "CURVE_COLUMNS", "FINAL_COLUMNS", "SUMMARY_COLUMNS",
    "REPORT_FIGURES",
]

CURVE_COLUMNS = ("condition", "method", "episode", "mean", "sd", "n")
FINAL_COLUMNS = ("condition", "method", "mean", "sd", "n", "episodes_min", "episodes_max")
SUMMARY_COLUMNS = ("condition", "method", "runs", "episodes_min", "episodes_max", "final_mean", "final_sd",
                   "reference", "diff", "ci_low", "ci_high")
REPORT_FIGURES = ("return_curves.png", "smoothed_curves.png", "final_performance.png")
_GROUP = ["condition", "method"]


# ----------------------------------------------------------------------------------- helpers

def _episodes(data: Runs | pd.DataFrame, *columns: str) -> pd.DataFrame:
    table = data.episodes if isinstance(data, Runs) else data
    if not isinstance(table, pd.DataFrame):
        raise TypeError(f"expected a Runs or an episode DataFrame, got {type(data).__name__}")
    missing = [c for c in ("run", "condition", "method", "episode", *columns) if c not in table.columns]
    if missing:
        raise ValueError(f"the episode table lacks column(s) {', '.join(missing)}; pass Runs.episodes "
                         "from offline.logs.load_runs")
    return table


def method_order(methods: Iterable[str]) -> list[str]:
    """The distinct ``methods`` in the paper's order (``onboard.actions.METHODS``), others after, sorted."""
    distinct = set(methods)
    known = [m for m in METHODS if m in distinct]
    return known + sorted(distinct - set(METHODS), key=str)


def method_colors(methods: Iterable[str]) -> dict[str, str]:
    """A fixed colour per method: the paper's methods always get the same tab10 colour."""
    extra = sorted(set(methods) - set(METHODS), key=str)
    colors = {m: f"C{i}" for i, m in enumerate(METHODS)}
    colors.update({m: f"C{(len(METHODS) + i) % 10}" for i, m in enumerate(extra)})
    return colors


def _sort_groups(table: pd.DataFrame, conditions: list[str], *extra: str) -> pd.DataFrame:
    rank = {m: i for i, m in enumerate(method_order(table["method"]))}
    crank = {c: i for i, c in enumerate(conditions)}
    keys = table.assign(_c=table["condition"].map(crank), _m=table["method"].map(rank))
    return keys.sort_values(["_c", "_m", *extra], kind="stable").drop(columns=["_c", "_m"]).reset_index(drop=True)


def _common(table: pd.DataFrame) -> pd.DataFrame:
    """Only the episodes that every run of their (condition, method) group reached."""
    if table.empty:
        return table
    runs_in_group = table.groupby(_GROUP)["run"].transform("nunique")
    runs_at_episode = table.groupby(_GROUP + ["episode"])["run"].transform("nunique")
    return table[runs_at_episode == runs_in_group]


def _check_time_constant(time_constant: float) -> float:
    if not (isinstance(time_constant, (int, float, np.integer, np.floating)) and math.isfinite(time_constant)
            and time_constant >= 1):
        raise ValueError(f"time constant must be a finite number >= 1 (episodes), got {time_constant!r}")
    return float(time_constant)


def _check_last(last: int) -> int:
    if isinstance(last, bool) or not isinstance(last, (int, np.integer)) or last < 1:
        raise ValueError(f"last must be a positive whole number of episodes, got {last!r}")
    return int(last)


# ------------------------------------------------------------------------------------ curves

def return_curves(episodes: Runs | pd.DataFrame, *, value: str = "ret", common_episodes: bool = False) -> pd.DataFrame:
    """Mean and SD over runs of ``value`` (default the return) per (condition, method, episode).

    Figs. 8 and 13 (before the low-pass). Returns columns :data:`CURVE_COLUMNS`: ``mean``,
    ``sd`` (sample SD, ddof=1; NaN where only one run reached the episode) and ``n``, the
    number of runs that reached the episode. Rows with a missing ``value`` are ignored.
    """
    table = _episodes(episodes, value)
    conditions = list(dict.fromkeys(table["condition"]))
    table = table[table[value].notna()]
    if common_episodes:
        table = _common(table)
    if table.empty:
        return pd.DataFrame(columns=list(CURVE_COLUMNS))
    stats = (table.groupby(_GROUP + ["episode"], sort=False)[value]
             .agg(mean="mean", sd=lambda s: s.std(ddof=1), n="count").reset_index())
    stats["n"] = stats["n"].astype("int64")
    return _sort_groups(stats, conditions, "episode")[list(CURVE_COLUMNS)]


def low_pass(series, time_constant: float = 10):
    """First-order low-pass over episodes, time constant ``time_constant`` episodes (Figs. 12-13).

    Discretisation (exactly)::

        y_0 = x_0
        y_n = y_{n-1} + (x_n - y_{n-1}) / tau        (n >= 1)

    i.e. an exponential moving average with weight ``1/tau`` (forward-Euler step of
    ``tau dy/dn = x - y``); a step from 0 to 1 after ``x_0 = 0`` gives
    ``y_n = 1 - (1 - 1/tau)^n`` (the exact-exponential weight ``1 - exp(-1/tau)`` would
    differ by < 5 % for tau = 10). ``tau = 1`` returns the input. Samples are taken in
    order, one per episode; NaN samples are skipped (``y_n = y_{n-1}``), and the output is
    NaN until the first finite sample, which starts the filter. A ``pandas.Series`` comes
    back as a Series with the same index; anything else as a float numpy array.
    ``ValueError`` for ``tau < 1`` (the filter would overshoot) or non-finite ``tau``.
    """
    tau = _check_time_constant(time_constant)
    x = np.asarray(series, dtype=float)
    if x.ndim != 1:
        raise ValueError(f"low_pass: expected a 1-D series, got shape {x.shape}")
    y = np.full(x.shape, np.nan)
    gain, state = 1.0 / tau, np.nan
    for n, value in enumerate(x):
        if np.isfinite(value):
            state = value if np.isnan(state) else state + (value - state) * gain
        y[n] = state
    if isinstance(series, pd.Series):
        return pd.Series(y, index=series.index, name=series.name)
    return y


def smooth_runs(episodes: Runs | pd.DataFrame, time_constant: float = 10, *, value: str = "ret") -> pd.DataFrame:
    """The episode table with a ``smoothed`` column: :func:`low_pass` of ``value`` within each run.

    Each run is filtered in episode order (Fig. 12: one smoothed curve per run); the filter
    runs over the episode records present, so a gap in the indices counts as one step.
    """
    tau = _check_time_constant(time_constant)
    table = _episodes(episodes, value).sort_values(["run", "episode"], kind="stable").copy()
    table["smoothed"] = np.nan
    for _, index in table.groupby("run", sort=False).groups.items():
        table.loc[index, "smoothed"] = low_pass(table.loc[index, value].to_numpy(), tau)
    return table.sort_index()


def smoothed_curves(episodes: Runs | pd.DataFrame, time_constant: float = 10, *, value: str = "ret",
                    common_episodes: bool = False) -> pd.DataFrame:
    """The low-pass applied per run (:func:`smooth_runs`), then mean ± SD over runs per episode (Fig. 13).

    Same columns and conventions as :func:`return_curves`.
    """
    return return_curves(smooth_runs(episodes, time_constant, value=value), value="smoothed",
                         common_episodes=common_episodes)


# ------------------------------------------------------------------------- final performance

def final_per_run(episodes: Runs | pd.DataFrame, last: int = 10, *, value: str = "ret",
                  common_episodes: bool = False) -> pd.DataFrame:
    """Each run's mean ``value`` over its last ``last`` episodes (the performance of the acquired motion).

    Returns one row per run: ``run``, ``condition``, ``method``, ``seed`` (if present),
    ``final``, ``episodes`` (how many episodes the run has) and ``window`` (how many of them
    the mean is over). "Last" is by episode index. A run with fewer than ``last`` episodes
    (a quick trial, a run still going) is averaged over all the episodes it has, with a
    :class:`~offline.logs.LogWarning` that names it: its "final" value mixes in early
    learning, so the summary says so. ``common_episodes=True`` first cuts every run of a
    group to the episodes all its runs reached, so all windows end at the same episode.
    """
    last = _check_last(last)
    table = _episodes(episodes, value)
    conditions = list(dict.fromkeys(table["condition"]))
    table = table[table[value].notna()]
    if common_episodes:
        table = _common(table)
    keys = ["run", "condition", "method"] + (["seed"] if "seed" in table.columns else [])
    rows, short = [], []
    for key, group in table.sort_values("episode", kind="stable").groupby(keys, sort=False, dropna=False):
        if len(group) < last:
            short.append(f"{key[0]} ({len(group)})")
        rows.append({**dict(zip(keys, key)), "final": float(group[value].iloc[-last:].mean()),
                     "episodes": int(len(group)), "window": int(min(last, len(group)))})
    if short:
        warnings.warn(f"{len(short)} run(s) have fewer than {last} episodes; their final performance is the mean "
                      f"of all the episodes they have: {', '.join(short)}", LogWarning, stacklevel=2)
    result = pd.DataFrame(rows, columns=keys + ["final", "episodes", "window"])
    return _sort_groups(result, conditions, *(["seed"] if "seed" in keys else []), "run") if rows else result


def final_performance(episodes: Runs | pd.DataFrame, last: int = 10, *, value: str = "ret",
                      common_episodes: bool = False) -> pd.DataFrame:
    """Per (condition, method): mean ± SD over runs of each run's last-``last``-episode mean (Fig. 14).

    Returns columns :data:`FINAL_COLUMNS`: ``mean``, ``sd`` (ddof=1, NaN for one run), ``n``
    (runs) and the shortest / longest run's episode count. Built on :func:`final_per_run`
    (same treatment of short runs).
    """
    per_run = final_per_run(episodes, last, value=value, common_episodes=common_episodes)
    if per_run.empty:
        return pd.DataFrame(columns=list(FINAL_COLUMNS))
    conditions = list(dict.fromkeys(per_run["condition"]))
    table = (per_run.groupby(_GROUP, sort=False)
             .agg(mean=("final", "mean"), sd=("final", lambda s: s.std(ddof=1)), n=("final", "count"),
                  episodes_min=("episodes", "min"), episodes_max=("episodes", "max"))
             .reset_index())
    return _sort_groups(table, conditions)[list(FINAL_COLUMNS)]


def summary_table(episodes: Runs | pd.DataFrame, last: int = 10, *, reference: str | None = None,
                  n_boot: int = 10000, ci: float = 0.95, seed: int = 0) -> pd.DataFrame:
    """What ``summary.csv`` holds: final performance per (condition, method) and the comparison to the best.

    Columns :data:`SUMMARY_COLUMNS`: ``runs``, the episode range, ``final_mean``/``final_sd``
    (:func:`final_performance`), the ``reference`` (best method of the condition by final
    mean, or ``reference``) and ``diff`` = final mean − reference's with its bootstrap
    interval ``ci_low``/``ci_high`` (:func:`offline.stats.compare_methods`).
    """
    per_run = final_per_run(episodes, last)
    if per_run.empty:
        return pd.DataFrame(columns=list(SUMMARY_COLUMNS))
    conditions = list(dict.fromkeys(per_run["condition"]))
    extent = (per_run.groupby(_GROUP, sort=False)["episodes"]
              .agg(episodes_min="min", episodes_max="max").reset_index())
    comparison = compare_methods(per_run, reference, n_boot=n_boot, ci=ci, seed=seed)
    table = comparison.merge(extent, on=_GROUP).rename(columns={"n": "runs", "mean": "final_mean",
                                                                "sd": "final_sd"})
    return _sort_groups(table, conditions)[list(SUMMARY_COLUMNS)]


# ----------------------------------------------------------------------------------- figures

def _figure(conditions: list[str], title: str) -> tuple[Figure, list]:
    if not conditions:
        raise ValueError("nothing to plot: the episode table has no rows")
    cols = min(len(conditions), 3)
    rows = math.ceil(len(conditions) / cols)
    fig = Figure(figsize=(5.2 * cols, 3.8 * rows), layout="constrained")
    FigureCanvasAgg(fig)
    axes = list(fig.subplots(rows, cols, squeeze=False).ravel())
    for ax in axes[len(conditions):]:
        fig.delaxes(ax)
    # Wrapped to the figure's width (about 10 characters an inch at suptitle size): a one-panel
    # figure is narrower than the long titles, and constrained layout does not shrink text.
    fig.suptitle(textwrap.fill(title, width=int(10 * fig.get_figwidth())))
    for ax, condition in zip(axes, conditions):
        ax.set_title(str(condition))
        ax.grid(True, alpha=0.3)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # episodes are whole numbers
    return fig, axes[:len(conditions)]


def _draw_curves(fig: Figure, axes: list, curves: pd.DataFrame, conditions: list[str], ylabel: str) -> Figure:
    colors = method_colors(curves["method"])
    for ax, condition in zip(axes, conditions):
        part = curves[curves["condition"] == condition]
        for method in method_order(part["method"]):
            c = part[part["method"] == method]
            runs = int(c["n"].max()) if len(c) else 0
            ax.plot(c["episode"], c["mean"], color=colors[method], lw=1.5, label=f"{method} (n={runs})")
            ax.fill_between(c["episode"].to_numpy(dtype=float), (c["mean"] - c["sd"]).to_numpy(dtype=float),
                            (c["mean"] + c["sd"]).to_numpy(dtype=float), color=colors[method], alpha=0.2, lw=0)
        ax.set_xlabel("episode")
        ax.set_ylabel(ylabel)
        ax.legend(fontsize="small")
    return fig


def plot_return_curves(episodes: Runs | pd.DataFrame, *, value: str = "ret", common_episodes: bool = False,
                       title: str = "Return per episode (mean ± 1 SD over runs)") -> Figure:
    """Fig. 8: the mean return per episode with a ±1 SD band per method, one panel per condition."""
    table = _episodes(episodes, value)
    conditions = list(dict.fromkeys(table["condition"]))
    fig, axes = _figure(conditions, title)
    curves = return_curves(table, value=value, common_episodes=common_episodes)
    return _draw_curves(fig, axes, curves, conditions, "return" if value == "ret" else value)


def plot_smoothed(episodes: Runs | pd.DataFrame, time_constant: float = 10, *, per_run: bool = False,
                  value: str = "ret", common_episodes: bool = False, title: str | None = None) -> Figure:
    """Figs. 12-13: the low-passed return, one panel per condition.

    ``per_run=False`` (Fig. 13): mean ± 1 SD over runs of the per-run low-passed curves.
    ``per_run=True`` (Fig. 12): every run's raw return (thin, faint) and its low-passed
    curve, coloured by method.
    """
    tau = _check_time_constant(time_constant)
    table = _episodes(episodes, value)
    conditions = list(dict.fromkeys(table["condition"]))
    if title is None:
        title = (f"Return per run, low-pass τ = {tau:g} episodes" if per_run
                 else f"Low-passed return (τ = {tau:g} episodes), mean ± 1 SD over runs")
    fig, axes = _figure(conditions, title)
    ylabel = "return" if value == "ret" else value
    if not per_run:
        curves = smoothed_curves(table, tau, value=value, common_episodes=common_episodes)
        return _draw_curves(fig, axes, curves, conditions, ylabel)
    smoothed = smooth_runs(table, tau, value=value)
    if common_episodes:
        smoothed = _common(smoothed)
    colors = method_colors(smoothed["method"])
    for ax, condition in zip(axes, conditions):
        part = smoothed[smoothed["condition"] == condition]
        for method in method_order(part["method"]):
            for i, (_, run) in enumerate(part[part["method"] == method].groupby("run", sort=False)):
                run = run.sort_values("episode")
                ax.plot(run["episode"], run[value], color=colors[method], lw=0.6, alpha=0.3)
                ax.plot(run["episode"], run["smoothed"], color=colors[method], lw=1.4,
                        label=method if i == 0 else None)
        ax.set_xlabel("episode")
        ax.set_ylabel(ylabel)
        ax.legend(fontsize="small")
    return fig


def plot_final_performance(episodes: Runs | pd.DataFrame, last: int = 10, *, value: str = "ret",
                           common_episodes: bool = False, title: str | None = None) -> Figure:
    """Fig. 14: per method, the mean ± 1 SD over runs of the last-``last``-episode mean, with each run as a dot."""
    per_run = final_per_run(episodes, last, value=value, common_episodes=common_episodes)
    if per_run.empty:
        raise ValueError("nothing to plot: the episode table has no rows")
    conditions = list(dict.fromkeys(per_run["condition"]))
    window = f"the last {last} episodes" + (", or all of a shorter run" if (per_run["window"] < last).any() else "")
    fig, axes = _figure(conditions, title or f"Performance of the acquired motion (mean of {window}; "
                                             "mean ± 1 SD over runs)")
    colors = method_colors(per_run["method"])
    for ax, condition in zip(axes, conditions):
        part = per_run[per_run["condition"] == condition]
        methods = method_order(part["method"])
        for i, method in enumerate(methods):
            values = part.loc[part["method"] == method, "final"].to_numpy()
            sd = values.std(ddof=1) if values.size > 1 else 0.0
            ax.bar(i, values.mean(), yerr=sd, color=colors[method], alpha=0.6, capsize=5, width=0.6)
            offsets = np.linspace(-0.15, 0.15, values.size) if values.size > 1 else np.zeros(1)
            ax.plot(i + offsets, values, "o", color="black", ms=3)
        ax.set_xticks(range(len(methods)), [f"{m}\n(n={(part['method'] == m).sum()})" for m in methods])
        ax.set_ylabel(f"mean {'return' if value == 'ret' else value}, last {last} episodes")
        ax.axhline(0, color="black", lw=0.5)
    return fig


# ------------------------------------------------------------------------------------ report

def _fmt(value: float) -> str:
    return "–" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.4g}"


def _md_cell(text: object) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _markdown(runs: Runs, summary: pd.DataFrame, short: list[str], *, time_constant: float, last: int,
              reference: str | None, ci: float, n_boot: int, seed: int, figures: Iterable[str]) -> str:
    pct = f"{ci * 100:g} %"
    lines = [
        "# Learning-curve summary",
        "",
        f"{len(runs)} runs ({len(runs.episodes)} episodes) in {len(runs.conditions)} condition(s). Final "
        f"performance: the mean return of each run's last {last} episodes, then mean ± SD (ddof=1) over runs. "
        f"Δ: final mean minus {'the best method' if reference is None else 'the reference ' + repr(reference)}"
        f"'s in the same condition, with a {pct} percentile-bootstrap interval over runs ({n_boot} resamples, "
        f"seed {seed}; – where either side has fewer than two runs). Curves low-passed with a time constant of "
        f"{time_constant:g} episodes.",
        "",
        f"| condition | method | runs | episodes | final (mean ± SD) | Δ to {_md_cell(reference or 'best')} "
        f"[{pct} CI] |",
        "|---|---|---:|---:|---|---|",
    ]
    for row in summary.itertuples(index=False):
        episodes = (f"{row.episodes_min}" if row.episodes_min == row.episodes_max
                    else f"{row.episodes_min}–{row.episodes_max}")
        if row.method == row.reference:
            delta = "reference" if reference is not None else "best"
        else:
            delta = f"{_fmt(row.diff)} [{_fmt(row.ci_low)}, {_fmt(row.ci_high)}]"
        lines.append(f"| {_md_cell(row.condition)} | {_md_cell(row.method)} | {row.runs} | {episodes} | "
                     f"{_fmt(row.final_mean)} ± {_fmt(row.final_sd)} | {delta} |")
    if short:
        lines += ["", f"Runs with fewer than {last} episodes (their final performance is the mean of all the "
                      "episodes they have, so it mixes in early learning):", ""]
        lines += [f"- {_md_cell(run)}" for run in short]
    if runs.problems:
        lines += ["", "Logs that were cut off (loaded up to their last complete record):", ""]
        lines += [f"- {_md_cell(p)}" for p in runs.problems]
    if runs.skipped:
        lines += ["", "Files skipped:", ""]
        lines += [f"- {_md_cell(path)}: {_md_cell(reason)}" for path, reason in runs.skipped]
    lines += ["", "Figures:", ""] + [f"![{name}]({name})" for name in figures] + [""]
    return "\n".join(lines)


def write_report(runs: Runs | str | os.PathLike | Iterable[str | os.PathLike], out_dir: str | os.PathLike, *,
                 time_constant: float = 10, last: int = 10, reference: str | None = None,
                 n_boot: int = 10000, ci: float = 0.95, seed: int = 0, dpi: int = 120) -> list[Path]:
    """Write the learning-curve report into ``out_dir`` and return the written paths.

    Files: ``return_curves.png`` (Fig. 8), ``smoothed_curves.png`` (Fig. 13),
    ``final_performance.png`` (Fig. 14), ``summary.csv`` (:func:`summary_table`) and
    ``summary.md`` (a markdown table: condition, method, runs, episodes, final performance
    mean ± SD, and the bootstrap interval of the difference to the best method, or to
    ``reference``; plus the logs that were cut off). ``runs`` is a :class:`~offline.logs.Runs`
    or paths for :func:`~offline.logs.load_runs`.

    Atomic as a whole, as far as the file system allows: everything is rendered into a
    hidden staging folder inside ``out_dir`` first, then each file is renamed into place,
    ``summary.md`` last. If anything fails, the files this call already moved into place,
    the staging folder and an (empty) ``out_dir`` this call created are removed, and the error is
    raised; existing files of the same names are replaced only by complete new ones.
    Runs shorter than ``last`` are averaged over the episodes they have (see
    :func:`final_per_run`) and listed in ``summary.md``.
    """
    tau = _check_time_constant(time_constant)
    last = _check_last(last)
    if not isinstance(runs, Runs):
        runs = load_runs(runs)
    summary = summary_table(runs, last, reference=reference, n_boot=n_boot, ci=ci, seed=seed)
    if summary.empty:
        raise ValueError("the runs hold no episode records, so there is nothing to report")
    with warnings.catch_warnings():  # summary_table has reported the short runs already
        warnings.simplefilter("ignore", LogWarning)
        per_run = final_per_run(runs, last)
    short = [f"{row.run} ({row.episodes} episodes)" for row in per_run.itertuples() if row.window < last]
    out_dir = Path(out_dir)
    created = not out_dir.exists()
    out_dir.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".report-", suffix=".tmp", dir=out_dir))
    moved: list[Path] = []
    try:
        figures = {
            REPORT_FIGURES[0]: plot_return_curves(runs),
            REPORT_FIGURES[1]: plot_smoothed(runs, tau),
        }
        with warnings.catch_warnings():  # short runs were already reported by summary_table
            warnings.simplefilter("ignore", LogWarning)
            figures[REPORT_FIGURES[2]] = plot_final_performance(runs, last)
        for name, fig in figures.items():
            fig.savefig(staging / name, format="png", dpi=dpi)
        summary.to_csv(staging / "summary.csv", index=False)
        (staging / "summary.md").write_text(
            _markdown(runs, summary, short, time_constant=tau, last=last, reference=reference, ci=ci, n_boot=n_boot, seed=seed,
                      figures=figures), encoding="utf-8")
        for name in (*figures, "summary.csv", "summary.md"):  # summary.md last: it marks a complete report
            target = out_dir / name
            os.replace(staging / name, target)
            moved.append(target)
    except BaseException:
        for path in moved:
            path.unlink(missing_ok=True)
        shutil.rmtree(staging, ignore_errors=True)
        if created:
            try:
                out_dir.rmdir()  # only if empty: never removes what someone else put there
            except OSError:
                pass
        raise
    shutil.rmtree(staging, ignore_errors=True)
    return moved
