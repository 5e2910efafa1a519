"""Data sets {x, ũ, v} for the dynamics-based allocation (Sect. 6.3, eq. 7; SPEC §5).

"We first generate a data set {x, ũ, v} by moving the robot randomly; here, x is a state,
ũ is a command, and v is a velocity of next time step." Two sources:

- :func:`from_run_logs`: the ``"action"`` records of ``onboard``/``sim`` run logs. Two
  records that follow each other directly in the stream and belong to the same episode
  give one sample: x_n = the first record's ``x``, ũ_n = its ``u`` (the action vector the
  agent sent), v_n = (x_{n+1} − x_n)/duration_n. The last action of an episode has no
  successor state in the log and is dropped, and so is any pair with a non-action record
  between them (an ``"episode"``, ``"resume"`` or ``"checkpoint"`` record breaks the chain).
  A log cut off mid-record is read up to where it stops; that place is reported as a
  :class:`UserWarning` and in :attr:`MotionData.notes`.
- :func:`sample_random_motion`: drives any simulator through two callables with random
  commands; the humanoid's is ``sim.humanoid.motion.humanoid_random_motion`` (it needs
  PyBullet, so it lives in ``sim``), and :func:`toy_maze_random_motion` is the example on
  :class:`onboard.toy.ToyMaze`.

:meth:`MotionData.digest` (= :func:`data_digest`) is the SHA-256 that the EM allocation
writes into the BF set's provenance.
"""
from __future__ import annotations

import hashlib
import os
import warnings
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from onboard import formats


def data_digest(x: np.ndarray, u: np.ndarray | None, v: np.ndarray) -> str:
    """SHA-256 over the float64 bytes and shapes of x, u (empty if None) and v."""
    h = hashlib.sha256()
    for name, part in (("x", x), ("u", u), ("v", v)):
        arr = np.zeros((np.asarray(x).shape[0], 0)) if part is None else np.asarray(part, dtype=np.float64)
        arr = np.ascontiguousarray(arr, dtype=np.float64)
        h.update(f"{name}:{arr.shape}".encode())
        h.update(arr.tobytes())
    return h.hexdigest()


@dataclass(frozen=True, eq=False)
class MotionData:
    """N samples: states x (N, Dx), commands u (N, n_u; n_u may be 0), velocities v (N, Dv)."""

    x: np.ndarray
    u: np.ndarray
    v: np.ndarray
    notes: tuple[str, ...] = ()
    source: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        x = np.ascontiguousarray(np.asarray(self.x, dtype=np.float64))
        v = np.ascontiguousarray(np.asarray(self.v, dtype=np.float64))
        u = np.zeros((x.shape[0], 0)) if self.u is None else np.asarray(self.u, dtype=np.float64)
        u = np.ascontiguousarray(u.reshape(x.shape[0], -1) if u.ndim == 1 else u)
        if x.ndim != 2 or v.ndim != 2 or u.ndim != 2:
            raise ValueError(f"MotionData: x, u, v must be 2-d, got shapes {x.shape}, {u.shape}, {v.shape}")
        if not (x.shape[0] == u.shape[0] == v.shape[0]):
            raise ValueError(f"MotionData: x, u, v need one row per sample, "
                             f"got {x.shape[0]}, {u.shape[0]}, {v.shape[0]}")
        for name, arr in (("x", x), ("u", u), ("v", v)):
            if not np.isfinite(arr).all():
                raise ValueError(f"MotionData: {name} contains NaN or inf")
        object.__setattr__(self, "x", x)
        object.__setattr__(self, "u", u)
        object.__setattr__(self, "v", v)
        object.__setattr__(self, "notes", tuple(self.notes))
        object.__setattr__(self, "source", dict(self.source))

    def __len__(self) -> int:
        return self.x.shape[0]

    def digest(self) -> str:
        return data_digest(self.x, self.u, self.v)

    def select(self, x_indices: Sequence[int], v_indices: Sequence[int] | None = None) -> "MotionData":
        """The samples restricted to the state components a BF set reads (and, optionally,
        to some velocity components)."""
        xi = np.asarray(list(x_indices), dtype=np.int64)
        vi = np.arange(self.v.shape[1]) if v_indices is None else np.asarray(list(v_indices), dtype=np.int64)
        return MotionData(self.x[:, xi], self.u, self.v[:, vi], self.notes,
                          {**self.source, "x_indices": xi.tolist(), "v_indices": vi.tolist()})

    @staticmethod
    def concatenate(parts: Iterable["MotionData"]) -> "MotionData":
        parts = list(parts)
        if not parts:
            raise ValueError("MotionData.concatenate: nothing to concatenate")
        return MotionData(np.concatenate([p.x for p in parts]), np.concatenate([p.u for p in parts]),
                          np.concatenate([p.v for p in parts]), tuple(n for p in parts for n in p.notes),
                          {"parts": [p.source for p in parts]})


# ------------------------------------------------------------------------------ run logs

def from_run_logs(paths: Sequence[str | os.PathLike] | str | os.PathLike, *, u_key: str = "u",
                  x_key: str = "x") -> MotionData:
    """{x, ũ, v} from the ``"action"`` records of one or more run logs (see the module doc).

    ``u_key``/``x_key`` name the record fields used for ũ and x. Pairs with a duration
    that is not finite and positive are dropped (counted in the notes). Truncated or
    corrupt files are read up to the last complete record, with a warning naming the
    file and the byte offset; an empty file, or one cut off in its header, is skipped with a
    warning. Raises ``ValueError`` if no sample could be formed.
    """
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    xs: list[np.ndarray] = []
    us: list[np.ndarray] = []
    vs: list[np.ndarray] = []
    notes: list[str] = []
    files = []
    for path in paths:
        try:
            contents = formats.read_log(path)
        except formats.FormatError:
            from offline.logs import damaged_log  # pandas: only when a bad file needs a reason

            damage = damaged_log(path)
            if damage is None:
                raise
            notes.append(f"{path}: skipped, {damage}")
            warnings.warn(notes[-1], UserWarning, stacklevel=2)
            continue
        if not contents.complete:
            note = f"{path}: read up to byte {contents.valid_bytes} only: {contents.problem}"
            warnings.warn(note, UserWarning, stacklevel=2)
            notes.append(note)
        used, dropped = 0, 0
        records = contents.records
        for first, second in zip(records, records[1:]):
            if first.get("type") != "action" or second.get("type") != "action":
                continue
            if first.get("episode") != second.get("episode"):
                continue
            duration = float(first.get("duration", np.nan))
            if not (np.isfinite(duration) and duration > 0.0):
                dropped += 1
                continue
            x0 = np.asarray(first[x_key], dtype=np.float64).ravel()
            x1 = np.asarray(second[x_key], dtype=np.float64).ravel()
            u = np.asarray(first.get(u_key, np.zeros(0)), dtype=np.float64).ravel()
            if x0.shape != x1.shape or (us and u.shape != us[0].shape) or (xs and x0.shape != xs[0].shape):
                dropped += 1
                continue
            xs.append(x0)
            us.append(u)
            vs.append((x1 - x0) / duration)
            used += 1
        if dropped:
            notes.append(f"{path}: dropped {dropped} action pairs (non-positive duration or inconsistent shapes)")
        files.append({"path": str(path), "samples": used, "complete": contents.complete,
                      "valid_bytes": contents.valid_bytes})
    if not xs:
        raise ValueError("from_run_logs: no consecutive action records of one episode were found; "
                         "the logs hold no motion to learn from")
    return MotionData(np.array(xs), np.array(us), np.array(vs), tuple(notes), {"kind": "run-logs", "files": files})


# ------------------------------------------------------------------------------ random motion

StepFn = Callable[[np.ndarray, np.random.Generator], tuple]
ResetFn = Callable[[np.random.Generator], np.ndarray]
VelocityFn = Callable[[np.ndarray, np.ndarray, float], np.ndarray]


def finite_difference(x: np.ndarray, x_next: np.ndarray, duration: float) -> np.ndarray:
    return (x_next - x) / duration


def sample_random_motion(step_fn: StepFn, reset_fn: ResetFn, n_samples: int, rng: np.random.Generator, *,
                         episode_steps: int | None = None, velocity: VelocityFn = finite_difference) -> MotionData:
    """Collect ``n_samples`` samples by random motion of any simulator.

    ``reset_fn(rng) -> x0`` starts an episode; ``step_fn(x, rng) -> (u, x_next, duration)``
    or ``(u, x_next, duration, done)`` draws a random command u for state x, executes it
    for ``duration`` seconds and returns the state reached. Each call gives one sample
    (x, u, velocity(x, x_next, duration)), by default v = (x_next − x)/duration; a state
    that holds its own velocities can give those of x_next instead. The episode restarts
    when ``done`` is true or after ``episode_steps`` steps (None: never, unless done).
    """
    if n_samples < 1:
        raise ValueError(f"sample_random_motion: n_samples must be >= 1, got {n_samples}")
    xs, us, vs = [], [], []
    x = np.asarray(reset_fn(rng), dtype=np.float64).ravel()
    steps, episodes = 0, 1
    while len(xs) < n_samples:
        out = step_fn(x, rng)
        u, x_next, duration = out[0], out[1], float(out[2])
        done = bool(out[3]) if len(out) > 3 else False
        x_next = np.asarray(x_next, dtype=np.float64).ravel()
        if not (np.isfinite(duration) and duration > 0.0):
            raise ValueError(f"sample_random_motion: step_fn returned duration {duration}; it must be > 0")
        xs.append(x)
        us.append(np.asarray(u, dtype=np.float64).ravel())
        vs.append(np.asarray(velocity(x, x_next, duration), dtype=np.float64).ravel())
        steps += 1
        ended = done or (episode_steps is not None and steps >= episode_steps)
        if ended and len(xs) < n_samples:  # no new episode after the last sample
            x = np.asarray(reset_fn(rng), dtype=np.float64).ravel()
            steps, episodes = 0, episodes + 1
        else:
            x = x_next
    return MotionData(np.array(xs), np.array(us), np.array(vs), (),
                      {"kind": "random-motion", "episodes": episodes, "episode_steps": episode_steps})


def toy_maze_random_motion(n_samples: int, seed: int = 0, *, hold_periods: int = 2,
                           episode_steps: int = 50) -> MotionData:
    """Random motion of the toy maze (:class:`onboard.toy.ToyMaze`).

    An episode starts at a uniformly random free point of the arena; each step draws a
    target uniformly in [0, 1]² (the command ũ, the toy's q_D) and applies it for
    ``hold_periods`` control periods. Reaching the goal disc ends the episode (the toy
    stops moving there). v is in arena units per second.
    """
    from onboard.toy import ToyMaze

    maze = ToyMaze()

    def reset(rng: np.random.Generator) -> np.ndarray:
        while True:
            p = rng.uniform(0.0, 1.0, size=2)
            if not maze._blocked(p) and float(np.hypot(*(p - np.asarray(maze.config.goal)))) > maze.config.goal_radius:
                break
        maze.reset()
        maze.position = p
        return p.copy()

    def step(x: np.ndarray, rng: np.random.Generator):
        target = rng.uniform(0.0, 1.0, size=2)
        start = maze.seconds
        reached = False
        for _ in range(hold_periods):
            x_next, _, reached = maze.apply(target)
            if reached:
                break
        return target, x_next, maze.seconds - start, reached

    data = sample_random_motion(step, reset, n_samples, np.random.default_rng(seed), episode_steps=episode_steps)
    return MotionData(data.x, data.u, data.v, data.notes,
                      {**data.source, "task": "toy-maze", "seed": seed, "hold_periods": hold_periods})
