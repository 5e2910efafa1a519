"""What defines a learning run of the humanoid (``sim run``, ``sim sweep``): pure data, written
into every run log's header; importing it does not import PyBullet."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from onboard.actions import METHODS
from sim.conditions import condition as find_condition
from sim.humanoid.tasks import default_task, task as find_task


class RunError(ValueError):
    """A run that cannot start or continue; the message says what to do."""


@dataclass(frozen=True)
class ActionRecords:
    """Which episodes get action records: every ``every``-th (0: none of them) and the last ``last``."""

    every: int = 0
    last: int = 0

    @classmethod
    def parse(cls, text: str) -> "ActionRecords":
        every = last = 0
        for part in text.split(","):
            kind, _, count = part.strip().partition("-")
            if kind in ("all", "none") and not count:
                every = 1 if kind == "all" else every
            elif kind in ("every", "last") and count.isdigit() and int(count) > 0:
                every, last = (int(count), last) if kind == "every" else (every, int(count))
            else:
                raise ValueError(f"action records {text!r}: use all, none, every-K, last-N or a comma list "
                                 "such as every-100,last-10")
        return cls(every, last)

    def wanted(self, index: int, total: int) -> bool:
        return (self.every > 0 and index % self.every == 0) or index >= total - self.last


@dataclass(frozen=True)
class RunConfig:
    """One run; written into the log header as ``run``."""

    condition: str
    task: str | None = None  # None: the condition's crawling task (Sect. 7.1.3)
    method: str = "dcob"
    seed: int = 0
    episodes: int = 1000
    max_episode_seconds: float | None = None  # None: the task's 20 s
    physics_dt: float | None = None  # None: the task's step (sim.humanoid.tasks)
    action_records: str = "every-100,last-10"  # see ActionRecords
    checkpoint_every: int = 100
    agent: str | None = None  # start from this agent file or log's last checkpoint (sim run --agent)

    def __post_init__(self) -> None:
        cond = find_condition(self.condition)  # the ValueError lists the conditions
        if self.task is None:
            object.__setattr__(self, "task", default_task(cond.n_dof))
        find_task(self.task)
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; choose one of {', '.join(METHODS)}")
        if self.method not in cond.methods:
            raise ValueError(f"the paper did not run {self.method} on {cond.name} (Table 2 methods: "
                             f"{', '.join(cond.methods)}); choose one of those")
        ActionRecords.parse(self.action_records)
        for name in ("episodes", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name.replace('_', ' ')} must be at least 1, got {getattr(self, name)}")
        if self.max_episode_seconds is not None and not self.max_episode_seconds > 0:
            raise ValueError(f"max episode seconds must be > 0, got {self.max_episode_seconds}")

    @property
    def name(self) -> str:
        start = f"-from-{Path(self.agent).stem}" if self.agent else ""  # another run than the fresh one
        return f"humanoid-{self.condition}-{self.task}-{self.method}-seed{self.seed}{start}"
