"""Where a notebook's run logs come from when the folder it was pointed at holds none.

A fresh clone has an empty ``logs/``; the notebooks should still open and show something
real. :func:`log_source` picks, in order: the given folder (if it holds ``*.msgpack``
files), the committed example logs in ``notebooks/data/`` (if that folder exists and holds
some), else a fresh 30-episode ``onboard demo-toy`` pair (DCOB and Grid-3, seed 0), learnt
into a temporary folder with the same code as the command (about 10 s). It says which.
"""
from __future__ import annotations

import contextlib
import io
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

__all__ = ["LogSource", "log_source", "NOTEBOOK_DATA", "DEMO_METHODS", "DEMO_EPISODES"]

NOTEBOOK_DATA = Path(__file__).resolve().parents[1] / "notebooks" / "data"
DEMO_METHODS = ("dcob", "grid3")
DEMO_EPISODES = 30


@dataclass(frozen=True)
class LogSource:
    """A folder of run logs and a sentence saying where they came from."""

    directory: Path
    description: str

    def __str__(self) -> str:
        return f"{self.description}: {self.directory}"


def _has_logs(directory: Path) -> bool:
    return directory.is_dir() and any(p.is_file() for p in directory.rglob("*.msgpack"))


def log_source(log_dir: str | os.PathLike | None) -> LogSource:
    """The folder of run logs to analyse: ``log_dir`` if it holds logs, else the fallbacks above."""
    if log_dir is not None and _has_logs(Path(log_dir)):
        return LogSource(Path(log_dir), "run logs from LOG_DIR")
    empty = f"{log_dir} holds no run logs" if log_dir is not None else "no LOG_DIR given"
    if _has_logs(NOTEBOOK_DATA):
        return LogSource(NOTEBOOK_DATA, f"{empty}; using the example logs committed in notebooks/data")
    from onboard.demo import run_toy_demo

    directory = Path(tempfile.mkdtemp(prefix="dcob-demo-logs-"))
    with contextlib.redirect_stdout(io.StringIO()):  # the demo's summary lines
        for method in DEMO_METHODS:
            run_toy_demo(method, DEMO_EPISODES, seed=0, log_dir=directory, backend="fast", quiet=True)
    return LogSource(directory, f"{empty}; learnt a {DEMO_EPISODES}-episode `onboard demo-toy` run of "
                                f"{' and '.join(DEMO_METHODS)} (toy maze, seed 0) for this notebook")
