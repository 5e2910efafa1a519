"""Progress bars of the long ``sim`` commands: tqdm bars with elapsed time, rate and ETA.

They are drawn on a terminal (and as widgets in a notebook, through ``tqdm.auto``), and are
off in a pipe, in a file and with ``--quiet``: ``disable=None`` is tqdm's "off unless the
stream is a terminal".
"""
from __future__ import annotations

from tqdm.auto import tqdm

__all__ = ["progress_bar", "EpisodeBar"]


def progress_bar(total: int, desc: str, *, quiet: bool = False, unit: str = "episode", initial: int = 0,
                 position: int | None = None, leave: bool = True, iterable=None) -> tqdm:
    """A bar to ``update()``, or over ``iterable`` when one is given."""
    return tqdm(iterable, total=total, desc=desc, unit=unit, initial=initial, position=position, leave=leave,
                disable=True if quiet else None, dynamic_ncols=True)


class EpisodeBar:
    """The ``progress(done, total, ret)`` callback of :func:`sim.humanoid.runner.execute` as a
    bar of episodes with the latest return. A resumed run's bar starts where the run stands."""

    def __init__(self, desc: str, *, quiet: bool = False, position: int | None = None, leave: bool = True) -> None:
        self.desc, self.quiet, self.position, self.leave = desc, quiet, position, leave
        self.bar: tqdm | None = None

    def __call__(self, done: int, total: int, ret: float) -> None:
        if self.bar is None:
            self.bar = progress_bar(total, self.desc, quiet=self.quiet, initial=done - 1, position=self.position,
                                    leave=self.leave)
        self.bar.set_postfix_str(f"return {ret:.3f}", refresh=False)
        self.bar.update(done - self.bar.n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
