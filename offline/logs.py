"""Load run logs into tables for learning-curve analysis (SPEC §6).

``load_runs(paths)`` reads any number of run logs (the toy demo's, the simulator's, the
robot runtime's: they all write the same records) and returns a :class:`Runs` holding
pandas tables::

    runs = load_runs(["logs/", "extra/run-7.msgpack"])
    runs.episodes      # one row per episode of every run
    runs.actions       # one row per action of every run
    runs.runs          # one row per run (path, method, condition, seed, ...)
    runs.problems      # where each cut-off log stopped

What identifies a run
    ``run``        the file stem (``toy-dcob-seed0-20260101T000000Z``); a stem seen twice
                   (same name in two folders) gets ``~2``, ``~3`` ... and a warning.
    ``method``     ``header["agent_config"]["actions"]["method"]`` (else ``header["method"]``,
                   else ``"unknown"``).
    ``condition``  ``header["condition"]`` (the simulator's, e.g. ``"5dof-grid"``), else
                   ``header["task"]`` (e.g. ``"toy-maze"``), else ``"unlabelled"``.
    ``seed``       ``header["seed"]`` (else the agent config's seed, else missing).

Evaluation logs
    A log whose header has ``evaluation`` (``onboard eval``, ``sim eval``: greedy episodes of
    a learnt policy, no learning) is no learning curve. By default it is left out of the
    tables and listed in ``Runs.evaluations`` instead (one row per log: the source run, the
    checkpoint's episode, the mean and SD of its returns), so the curves, the final performance
    and every figure are of learning runs only. ``evaluations=True`` loads such logs into the
    tables as well, marked by ``runs["evaluation"]``.

Tolerance
    A log cut off mid-record (crash, power loss, a run still being written) is loaded up to
    its last complete record; the problem text from :func:`onboard.formats.read_log` is kept
    in ``Runs.problems`` and a :class:`LogWarning` is emitted. An episode whose ``episode``
    record is missing (the run stopped mid-episode) has its actions in ``Runs.actions`` but
    no row in ``Runs.episodes``. A resumed run (``"resume"`` records) that re-ran episodes
    keeps, for each episode index, only the records written after the last resume in which
    that index occurs, so a re-done episode is counted once.

Errors (``onboard.formats.FormatError``, a ``ValueError``; the message names the file and
the fix): a path that does not exist, a directory without run logs, a file that is not a run
log (when named explicitly; inside a directory, files positively identified as another of
the project's formats, e.g. BF sets or checkpoints, are skipped with a warning and listed in
``Runs.skipped``), and a log of a newer format version (the error from ``read_log``).

Skipped with a warning naming the file, and listed in ``Runs.skipped`` (one bad file in a
folder does not stop the analysis of the others): a 0-byte log, a log cut off inside its
header, and a log without a single episode record. If nothing is left, ``FormatError``.
"""
from __future__ import annotations

import json
import os
import warnings
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pandas as pd

from offline.compact import with_bfset
from onboard.formats import LOG_FORMAT, FormatError, read_log

__all__ = ["LogWarning", "LogProblem", "Runs", "load_runs", "find_logs", "damaged_log", "expand_column", "write_csv",
           "EPISODE_COLUMNS", "ACTION_COLUMNS", "RUN_COLUMNS", "EVALUATION_COLUMNS", "UNLABELLED"]

UNLABELLED = "unlabelled"
EPISODE_COLUMNS = ("run", "method", "condition", "seed", "episode", "ret", "steps", "duration", "end_reason",
                   "alpha", "tau")
ACTION_COLUMNS = ("run", "method", "condition", "seed", "episode", "t", "action", "R", "duration", "x", "u")
RUN_COLUMNS = ("run", "path", "method", "condition", "seed", "task", "episodes", "actions", "complete", "resumes",
               "problem", "evaluation")
EVALUATION_COLUMNS = ("run", "path", "method", "condition", "seed", "source", "source_sha256", "checkpoint_episode",
                      "episodes", "mean_ret", "sd_ret")


class LogWarning(UserWarning):
    """Something about the logs that the analysis can live with but the user should know."""


@dataclass(frozen=True)
class LogProblem:
    """Where a log that could not be read to its end stopped."""

    path: Path
    run: str
    valid_bytes: int   # byte offset just after the last complete record
    records: int       # complete records read after the header
    problem: str       # read_log's text, e.g. "truncated mid-record at byte 1234 (record 57, ...)"

    def __str__(self) -> str:
        return (f"{self.path}: {self.problem}; loaded the {self.records} complete records "
                f"({self.valid_bytes} bytes) before it")


@dataclass
class Runs:
    """Run logs as tables. All tables are sorted by condition, method, seed, run (then episode / t).

    ``episodes`` (columns :data:`EPISODE_COLUMNS`)
        ``episode`` is the record's ``index``; ``ret`` the return; ``steps`` the number of
        actions; ``duration`` seconds; ``end_reason`` e.g. ``"goal"``/``"time-limit"``;
        ``alpha``/``tau`` the step size and temperature used during the episode. ``steps`` is
        int64 when every record has it (float with NaN otherwise).
    ``actions`` (columns :data:`ACTION_COLUMNS`)
        ``t`` the start time within the episode, ``action`` the chosen index, ``R`` the
        reward, ``duration`` seconds. ``x`` (the state at the start) and ``u`` (the action
        vector) are object columns holding one numpy array per row, as logged; use
        :func:`expand_column` to get one float column per component.
    ``runs`` (columns :data:`RUN_COLUMNS`)
        one row per log: its path, labels, the header's ``task``, the number of episode and
        action records kept, whether the file was read to its end, the number of resumes,
        the problem text (``None`` when complete), and whether it is an evaluation log.
    ``evaluations`` (columns :data:`EVALUATION_COLUMNS`): the evaluation logs left out of the
        tables (see the module docstring); empty with ``evaluations=True``.
    ``headers``: run id -> the header record as stored (full agent config, BF set, ...).
    ``problems``: a :class:`LogProblem` per log that was cut off or ends in garbage.
    ``skipped``: ``(path, reason)`` for files that were left out: not run logs (inside
    directories), empty, cut off in the header, or without episodes.
    """

    runs: pd.DataFrame
    episodes: pd.DataFrame
    actions: pd.DataFrame
    headers: dict[str, dict] = field(default_factory=dict)
    problems: list[LogProblem] = field(default_factory=list)
    skipped: list[tuple[Path, str]] = field(default_factory=list)
    evaluations: pd.DataFrame = field(default_factory=lambda: pd.DataFrame(columns=list(EVALUATION_COLUMNS)))

    def __len__(self) -> int:
        return len(self.runs)

    @property
    def conditions(self) -> list[str]:
        """The conditions present, in table order."""
        return list(dict.fromkeys(self.runs["condition"]))

    @property
    def methods(self) -> list[str]:
        """The methods present, in table order."""
        return list(dict.fromkeys(self.runs["method"]))

    def __repr__(self) -> str:
        return (f"Runs({len(self)} runs, {len(self.episodes)} episodes, {len(self.actions)} actions, "
                f"conditions={self.conditions}, methods={self.methods}, problems={len(self.problems)})")


# ------------------------------------------------------------------------------ finding files

def find_logs(paths_or_dirs: str | os.PathLike | Iterable[str | os.PathLike]) -> list[tuple[Path, bool]]:
    """Expand files and directories into ``(path, explicit)`` pairs, without duplicates.

    A directory contributes every ``*.msgpack`` file below it (recursively, sorted, hidden
    files such as in-progress temp files excluded) with ``explicit=False``; a file is taken
    as is with ``explicit=True``. ``FormatError`` for a missing path or a directory without
    any ``*.msgpack`` file; ``ValueError`` for an empty argument list.
    """
    if isinstance(paths_or_dirs, (str, os.PathLike)):
        paths_or_dirs = [paths_or_dirs]
    items = [Path(p) for p in paths_or_dirs]
    if not items:
        raise ValueError("no logs given; pass run-log files (*.msgpack) or directories that contain them")
    found: dict[Path, tuple[Path, bool]] = {}
    for item in items:
        if item.is_dir():
            files = sorted(p for p in item.rglob("*.msgpack")
                           if p.is_file() and not any(part.startswith(".") for part in p.relative_to(item).parts))
            if not files:
                raise FormatError(f"{item}: no run logs (*.msgpack) in this directory or below it; "
                                  "check the path, or run something first (e.g. `onboard demo-toy`)")
            for f in files:
                found.setdefault(f.resolve(), (f, False))
        elif item.exists():
            key = item.resolve()
            found[key] = (item, True)  # named explicitly: errors are not skipped
        else:
            raise FormatError(f"{item}: no such file or directory; check the path")
    return list(found.values())


def damaged_log(path: str | os.PathLike) -> str | None:
    """Why a file cannot be a run log with anything in it: empty, or cut off inside its header
    (a run killed while it opened its log). None for any other file, readable or not."""
    path = Path(path)
    if path.stat().st_size == 0:
        return "empty (0 bytes)"
    with open(path, "rb") as f:
        unpacker = msgpack.Unpacker(f, raw=False, strict_map_key=False, ext_hook=lambda code, data: None,
                                    max_buffer_size=1 << 30)
        try:
            unpacker.unpack()
        except msgpack.OutOfData:
            return "its header is cut off (the run stopped while it opened the log)"
        except Exception:
            return None
    return None


def _other_format(path: Path) -> str | None:
    """The ``format`` of a file that is one of the project's other msgpack formats, else None."""
    try:
        with open(path, "rb") as f:
            first = msgpack.Unpacker(f, raw=False, strict_map_key=False, ext_hook=lambda code, data: None,
                                     max_buffer_size=1 << 30).unpack()
    except Exception:
        return None
    if isinstance(first, dict) and isinstance(first.get("format"), str) and first["format"] != LOG_FORMAT:
        return first["format"]
    return None


# ------------------------------------------------------------------------------------ labels

def _method(header: dict) -> str:
    config = header.get("agent_config")
    if isinstance(config, dict) and isinstance(config.get("actions"), dict) and config["actions"].get("method"):
        return str(config["actions"]["method"])
    return str(header.get("method") or "unknown")


def _condition(header: dict) -> str:
    for key in ("condition", "task"):
        value = header.get(key)
        if value is not None and value != "":
            return str(value)
    return UNLABELLED


def _seed(header: dict) -> int | None:
    seed = header.get("seed")
    if seed is None and isinstance(header.get("agent_config"), dict):
        seed = header["agent_config"].get("seed")
    return seed


def _fingerprint(header: dict) -> str:
    """What makes runs comparable: the agent config less its seed, plus the BF-set digest."""
    config = dict(header.get("agent_config") or {})
    config.pop("seed", None)
    return json.dumps({"config": config, "bfset": header.get("bfset_digest"), "method": _method(header)},
                      sort_keys=True, default=str)


# ----------------------------------------------------------------------------------- records

def _keep_latest_segment(records: list[dict]) -> tuple[list[dict], list[dict], int]:
    """Split records into episode and action records; drop those a later resume re-did.

    Records are numbered by segment (incremented at each ``"resume"`` record). For each
    episode index, only the records of the last segment in which that index occurs are kept.
    """
    segment, tagged = 0, []
    for order, rec in enumerate(records):
        kind = rec.get("type")
        if kind == "resume":
            segment += 1
        elif kind == "episode":
            tagged.append((segment, rec.get("index", rec.get("episode")), rec))
        elif kind == "action":
            tagged.append((segment, rec.get("episode"), rec))
    last_segment: dict[Any, int] = {}
    for seg, index, _ in tagged:
        last_segment[index] = seg
    episodes, actions = [], []
    for seg, index, rec in tagged:
        if last_segment[index] != seg:
            continue
        (episodes if rec["type"] == "episode" else actions).append(rec)
    return episodes, actions, segment


def _int_or_float(values: list) -> pd.Series:
    series = pd.to_numeric(pd.Series(values, dtype=object), errors="coerce")
    if len(series) and series.notna().all() and np.all(np.mod(series.to_numpy(dtype=float), 1) == 0):
        return series.astype("int64")
    return series.astype("float64") if len(series) else pd.Series([], dtype="int64")


def _episode_frame(rows: list[dict]) -> pd.DataFrame:
    columns = {name: [r.get(name) for r in rows] for name in EPISODE_COLUMNS}
    frame = pd.DataFrame({name: pd.Series(values, dtype=object) for name, values in columns.items()})
    frame["episode"] = _int_or_float(columns["episode"])
    frame["steps"] = _int_or_float(columns["steps"])
    for name in ("ret", "duration", "alpha", "tau"):
        frame[name] = pd.to_numeric(frame[name], errors="coerce").astype("float64")
    return frame


def _action_frame(rows: list[dict]) -> pd.DataFrame:
    columns = {name: [r.get(name) for r in rows] for name in ACTION_COLUMNS}
    frame = pd.DataFrame({name: pd.Series(values, dtype=object) for name, values in columns.items()})
    frame["episode"] = _int_or_float(columns["episode"])
    frame["action"] = _int_or_float(columns["action"])
    for name in ("t", "R", "duration"):
        frame[name] = pd.to_numeric(frame[name], errors="coerce").astype("float64")
    return frame


def _label_columns(frame: pd.DataFrame) -> pd.DataFrame:
    for name in ("run", "method", "condition"):
        frame[name] = frame[name].astype(str)
    frame["seed"] = _int_or_float(list(frame["seed"])) if len(frame) else frame["seed"]
    return frame


# -------------------------------------------------------------------------------------- load

def load_runs(paths_or_dirs: str | os.PathLike | Iterable[str | os.PathLike], *, actions: bool = True,
              evaluations: bool = False) -> Runs:
    """Read run logs (files, and directories searched recursively for ``*.msgpack``) into :class:`Runs`.

    ``actions=False`` leaves ``Runs.actions`` empty (faster and smaller for long robot runs
    when only the learning curves are needed). ``evaluations=True`` loads evaluation logs into
    the tables too (by default they are only listed in ``Runs.evaluations``). See the module docstring for how runs are
    labelled, what is tolerated and what raises. Warnings (:class:`LogWarning`): a log cut
    off mid-way, a skipped non-log file, a run id seen twice, and unlabelled runs of
    different methods or configurations (they would all be grouped as ``"unlabelled"``).
    """
    run_rows, episode_rows, action_rows, evaluation_rows = [], [], [], []
    headers: dict[str, dict] = {}
    problems: list[LogProblem] = []
    skipped: list[tuple[Path, str]] = []

    def skip(path: Path, reason: str) -> None:
        skipped.append((path, reason))
        warnings.warn(f"{path}: skipped, {reason}", LogWarning, stacklevel=3)

    for path, explicit in find_logs(paths_or_dirs):
        try:
            contents = read_log(path)
        except FormatError as exc:
            damage = damaged_log(path)
            if damage is not None:
                skip(path, damage)
                continue
            kind = _other_format(path)
            if kind is None:
                raise  # read_log's message names the file and the fix (newer version, empty, not msgpack)
            reason = f"a {kind!r} file, not a run log"
            if explicit:
                raise FormatError(f"{path}: is {reason}; pass run logs ({LOG_FORMAT!r} files written by a "
                                  "run) or directories that contain them") from exc
            skip(path, reason)
            continue
        try:  # a compact log keeps a large BF set in a file beside it (offline.compact)
            header = with_bfset(contents.header, path)
        except ValueError as exc:  # the curves do not need it
            warnings.warn(f"{exc}; its header keeps the reference", LogWarning, stacklevel=2)
            header = contents.header
        if isinstance(header.get("evaluation"), dict) and not evaluations:
            evaluation_rows.append(_evaluation_row(path, header, contents.records))
            continue
        episodes, acts, resumes = _keep_latest_segment(contents.records)
        if not episodes:
            skip(path, "no episodes (the run stopped before its first episode ended)")
            continue
        run = path.stem
        if run in headers:
            serial = 2
            while f"{run}~{serial}" in headers:
                serial += 1
            warnings.warn(f"{path}: run id {run!r} is already taken by another file; calling this run "
                          f"{run}~{serial}", LogWarning, stacklevel=2)
            run = f"{run}~{serial}"
        headers[run] = header
        labels = {"run": run, "method": _method(header), "condition": _condition(header), "seed": _seed(header)}
        for rec in episodes:
            episode_rows.append({**rec, **labels, "episode": rec.get("index", rec.get("episode"))})
        if actions:
            action_rows.extend({**rec, **labels} for rec in acts)
        if not contents.complete:
            problem = LogProblem(path, run, contents.valid_bytes, len(contents.records), contents.problem)
            problems.append(problem)
            warnings.warn(str(problem), LogWarning, stacklevel=2)
        run_rows.append({**labels, "path": str(path), "task": header.get("task"), "episodes": len(episodes),
                         "actions": len(acts), "complete": contents.complete, "resumes": resumes,
                         "problem": contents.problem, "evaluation": isinstance(header.get("evaluation"), dict),
                         "_fingerprint": _fingerprint(header)})
    if not run_rows and evaluation_rows:
        raise FormatError(f"only evaluation logs (onboard eval / sim eval) among the given paths "
                          f"({', '.join(r['path'] for r in evaluation_rows)}); learning curves need the logs of "
                          "learning runs (load_runs(..., evaluations=True) reads these)")
    if not run_rows:
        where = "; ".join(f"{p}: {reason}" for p, reason in skipped)
        raise FormatError(f"no run logs among the given paths (skipped {where}); pass run logs with episodes "
                          "or directories that contain them")

    runs = pd.DataFrame(run_rows)
    unlabelled = runs[runs["condition"] == UNLABELLED]
    if unlabelled["_fingerprint"].nunique() > 1:
        warnings.warn(f"{len(unlabelled)} runs have no condition or task label but different methods or "
                      f"configurations ({', '.join(unlabelled['run'])}); their curves will all be grouped under "
                      f"condition {UNLABELLED!r}; add a \"condition\" to the headers or load them separately",
                      LogWarning, stacklevel=2)
    runs = _label_columns(runs.drop(columns="_fingerprint"))
    order = ["condition", "method", "seed", "run"]
    runs = runs.sort_values(order, kind="stable", na_position="last").reset_index(drop=True)[list(RUN_COLUMNS)]

    episodes = _label_columns(_episode_frame(episode_rows))
    episodes = episodes.sort_values(order + ["episode"], kind="stable", na_position="last").reset_index(drop=True)
    acts = _label_columns(_action_frame(action_rows))
    acts = acts.sort_values(order + ["episode"], kind="stable", na_position="last").reset_index(drop=True)
    evaluated = pd.DataFrame(evaluation_rows, columns=list(EVALUATION_COLUMNS))
    return Runs(runs=runs, episodes=episodes, actions=acts, headers=headers, problems=problems, skipped=skipped,
                evaluations=evaluated.sort_values(["condition", "method", "run"], kind="stable").reset_index(drop=True))


def _evaluation_row(path: Path, header: dict, records: list[dict]) -> dict:
    returns = pd.Series([r.get("ret") for r in records if r.get("type") == "episode"], dtype="float64")
    evaluation = header["evaluation"]
    return {"run": path.stem, "path": str(path), "method": _method(header), "condition": _condition(header),
            "seed": _seed(header), "source": evaluation.get("source"), "source_sha256": evaluation.get("source_sha256"),
            "checkpoint_episode": evaluation.get("episode"), "episodes": len(returns), "mean_ret": returns.mean(),
            "sd_ret": returns.std()}


def expand_column(actions: pd.DataFrame, column: str = "x", names: Iterable[str] | None = None) -> pd.DataFrame:
    """Return ``actions`` with the array column ``column`` replaced by one float column per component.

    The new columns are ``names`` if given (e.g. the header's ``agent_config["state_names"]``),
    else ``<column>0``, ``<column>1``, ... Rows whose arrays are shorter are padded with NaN.
    """
    values = [np.atleast_1d(np.asarray(v, dtype=float)) if v is not None else np.empty(0)
              for v in actions[column]]
    width = max((len(v) for v in values), default=0)
    names = list(names) if names is not None else [f"{column}{i}" for i in range(width)]
    if len(names) < width:
        raise ValueError(f"expand_column: {len(names)} names for {width} components of {column!r}")
    matrix = np.full((len(values), len(names)), np.nan)
    for i, v in enumerate(values):
        matrix[i, :len(v)] = v
    expanded = pd.DataFrame(matrix, columns=names, index=actions.index)
    position = list(actions.columns).index(column)
    left, right = actions.iloc[:, :position], actions.iloc[:, position + 1:]
    return pd.concat([left, expanded, right], axis=1)


def write_csv(runs: Runs, out_dir: str | os.PathLike, *, actions: bool = False) -> list[Path]:
    """Write ``runs``'s tables into ``out_dir`` (created) and return the paths written.

    ``runs.csv`` and ``episodes.csv`` as :class:`Runs` holds them; with ``actions=True`` also
    ``actions.csv``, whose array columns ``x`` and ``u`` are spread by :func:`expand_column`
    into ``x0 x1 ...`` and ``u0 u1 ...`` (one float column per component).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tables = {"runs.csv": runs.runs, "episodes.csv": runs.episodes}
    if actions:
        tables["actions.csv"] = expand_column(expand_column(runs.actions, "x"), "u")
    paths = []
    for name, table in tables.items():
        table.to_csv(out_dir / name, index=False)
        paths.append(out_dir / name)
    return paths
