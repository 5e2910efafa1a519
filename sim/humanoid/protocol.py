"""The reproduction protocol of the humanoid experiments (Sect. 7.1, Fig. 8; SPEC §7): which
condition, task and methods make up each panel, in the order the runs answer the claims.

One list for everyone: ``sim bench --humanoid`` projects its core-hours, the sweep commands
of ``notebooks/data/fig8/README.md`` run it, and ``notebooks/reproduction.ipynb`` reads its
results from ``notebooks/data/fig8/<condition>-<task>/``.
"""
from __future__ import annotations

from dataclasses import dataclass

RUNS = 5  # per condition and method: the minimum (the paper ran 15)
EPISODES = 1000  # per run, as Fig. 8's curves


@dataclass(frozen=True)
class Panel:
    condition: str
    task: str
    methods: tuple[str, ...]
    claims: tuple[str, ...]  # of SPEC §7 that this panel tests

    @property
    def folder(self) -> str:
        return f"{self.condition}-{self.task}"


_THREE = ("dcob", "wf-dcob", "grid3")
_WITH_GRID5 = _THREE + ("grid5",)  # Table 2 has Grid5 in 3-DoF-Grid, 4-DoF-Grid and 5-DoF-Dyn

FIG8: tuple[Panel, ...] = (
    Panel("7dof-sprdmp", "crawl", _THREE, ("C1", "C2", "C4")),
    Panel("6dof-sprdmp", "crawl", _THREE, ("C1", "C2", "C4")),
    Panel("5dof-dyn", "crawl", _WITH_GRID5, ("C1", "C3", "C4")),
    Panel("4dof-grid", "crawl-4dof", _WITH_GRID5, ("C1", "C2", "C4")),
    Panel("4dof-grid", "turn", _WITH_GRID5, ("C1",)),
    Panel("5dof-sprdmp", "crawl", _THREE, ("C1", "C3", "C4")),
    Panel("3dof-grid", "crawl", _WITH_GRID5, ("C1", "C4")),
    Panel("5dof-grid", "crawl", _THREE, ("C1", "C3", "C4")),
)


def runs_in_protocol(runs: int = RUNS) -> int:
    return runs * sum(len(panel.methods) for panel in FIG8)
