"""Gymnasium environments of the humanoid's tasks (SPEC §3), for agents from other libraries.

    import gymnasium as gym
    import sim.humanoid.gym_env
    gym.register_envs(sim.humanoid.gym_env)          # Gymnasium 1.x's idiom: says why the import is there
    env = gym.make("DCOBHumanoid-Crawl-5DoF-v0")     # or gym.make("sim.humanoid.gym_env:DCOBHumanoid-…")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

One id per task and DoF configuration where the paper runs that task (Sect. 7.1.2–7.1.3):
``DCOBHumanoid-Crawl-{3,5,6,7}DoF-v0`` (crawling from standing, eq. 9–11),
``DCOBHumanoid-CrawlLying-4DoF-v0`` (crawling from lying, eq. 12–14) and
``DCOBHumanoid-Turn-4DoF-v0`` (turning over, eq. 15–17). The id ``DCOBHumanoid-Crawl4DoF-4DoF-v0``
of the last release still makes CrawlLying, with a DeprecationWarning; it goes in the next.
Importing ``sim`` does not import gymnasium: the ids exist once this module is imported
(``gym.make("sim.humanoid.gym_env:ID")`` does that).

* A step is one action: the target held for ``action_seconds`` of simulated time (default
  0.1 s; any whole number of 5 ms control periods), or less when the episode ends within it
  (``info["seconds"]``; ``info["t"]`` is the simulated time of the episode). So a wrapper's
  episode length in steps (``RecordEpisodeStatistics``' ``l``) is the number of actions, and
  its ``t`` is wall-clock seconds, not simulated ones. The default is a typical DCOB action:
  the paper's motions last T_F = g·‖Δq‖∞ with g in I_R = [0.05, 0.3] s/rad (Appendix C),
  about 0.1 s for a step of a few tenths of a radian; one 5 ms period (the old default)
  barely moves a joint, so a random-action baseline learnt nothing from it.
* Observation: the state of eq. 8, (c0z, quaternion w x y z, q_{1:N_D}, ċ0, ω, q̇_{1:N_D}),
  as float64 — the precision the DCOB agent and the run logs use. The quaternion's bounds
  [−1, 1] are in the Box; the rest is unbounded because physics gives no hard bound: the
  torso height and the velocities have none, and PyBullet's joint limits are soft (a joint
  pushed by the ground or a fall passes its range a little), so a DoF angle bounded by
  its range would leave the Box now and then.
* Action: the target DoF angles q_D in rad, a Box over the hull of each DoF's coupled joint
  ranges (:func:`dof_hull`; a joint whose own range is narrower is clamped to it, as by
  HumanoidEnv.run): wide enough for the targets of the paper's BF boxes, e.g. ±π on the
  4-DoF leg DoF, which only the ankle reaches. The implicit PD servos run at the physics
  step underneath. Actions outside the Box are clipped to it. ``normalize_actions=True``
  gives a Box of [−1, 1] per DoF instead (what SB3 and CleanRL agents expect), mapped
  linearly onto the hull.
* Reward: R of that action, ∫ r dt over its physics steps plus the task's fall penalties
  (SPEC §2.6). ``terminated`` when the return drops below the task's −40, ``truncated`` at
  its 20 s.
* ``reset(seed=…)`` seeds ``np_random`` as the API requires; nothing here is random, the
  physics is deterministic and every reset rebuilds the world. ``options={"pose": Pose}``
  starts from another pose than the task's.
* ``render_mode="rgb_array"``: a 320×240 TinyRenderer image from a camera that follows the
  torso (``sim.humanoid.replay.TinyCamera``), ≈30 ms a frame. ``render_mode="human"``: the
  PyBullet GUI, as ``sim view`` shows it, posed after every step and paced to real time;
  it needs a display, and without one the env refuses to start (use ``rgb_array``).
"""
from __future__ import annotations

from typing import Any

import warnings

import gymnasium as gym
import numpy as np

from sim.conditions import CONDITIONS, CONTROL_PERIOD
from sim.humanoid import model
from sim.humanoid.dof import dof_map
from sim.humanoid.env import HoldTarget, HumanoidEnv

# (id part, task, DoF configurations): where the paper runs each task
_TASK_DOFS = (("Crawl", "crawl", (3, 5, 6, 7)), ("CrawlLying", "crawl-4dof", (4,)), ("Turn", "turn", (4,)))
ENVS: dict[str, tuple[int, str]] = {f"DCOBHumanoid-{part}-{n}DoF-v0": (n, task)  # id: (N_D, task)
                                    for part, task, dofs in _TASK_DOFS for n in dofs}
DEPRECATED_IDS = {"DCOBHumanoid-Crawl4DoF-4DoF-v0": "DCOBHumanoid-CrawlLying-4DoF-v0"}  # kept for one release
DEFAULT_ACTION_SECONDS = 0.1  # a typical DCOB action (see the module doc)


def dof_hull(n_dof: int) -> tuple[np.ndarray, np.ndarray]:
    """Per DoF, the lowest and highest angle any of its coupled joints can take (rad): a target
    in there moves at least one joint; outside it every joint would be clamped."""
    signs = dof_map(n_dof).to_joints  # 17 × N_D of ±1 and 0
    ends = np.stack([signs * np.array([j.lower for j in model.JOINTS])[:, None],
                     signs * np.array([j.upper for j in model.JOINTS])[:, None]])  # 2 × 17 × N_D
    coupled = signs != 0
    return (np.where(coupled, ends.min(axis=0), np.inf).min(axis=0),
            np.where(coupled, ends.max(axis=0), -np.inf).max(axis=0))


class DCOBHumanoidEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": round(1 / DEFAULT_ACTION_SECONDS)}

    def __init__(self, n_dof: int = 5, task: str = "crawl", *, action_seconds: float = DEFAULT_ACTION_SECONDS,
                 physics_dt: float | None = None, render_mode: str | None = None,
                 render_size: tuple[int, int] = (320, 240), normalize_actions: bool = False) -> None:
        periods = round(action_seconds / CONTROL_PERIOD)
        if periods < 1 or abs(periods * CONTROL_PERIOD - action_seconds) > 1e-9:
            raise ValueError(f"action_seconds {action_seconds}: must be a whole number of "
                             f"{CONTROL_PERIOD * 1000:g} ms control periods")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode {render_mode!r}: choose one of {self.metadata['render_modes']} or None")
        if render_mode == "human":
            from sim.humanoid.replay import display_problem

            problem = display_problem()  # PyBullet's own GUI connect would end the process
            if problem:
                raise ValueError(f"render_mode 'human' needs a display ({problem}); use render_mode='rgb_array'")
        # a condition only lends its DoF configuration here: no agent, no BF set
        cond = next((c for c in CONDITIONS if c.n_dof == n_dof), None)
        if cond is None:
            raise ValueError(f"no {n_dof}-DoF configuration; choose one of {sorted({c.n_dof for c in CONDITIONS})}")
        self.sim = HumanoidEnv(cond, task, physics_dt=physics_dt)
        self.periods = periods
        self.hull = dof_hull(n_dof)
        self.normalize_actions = normalize_actions
        self.action_space = (gym.spaces.Box(-1.0, 1.0, (n_dof,), dtype=np.float64) if normalize_actions
                             else gym.spaces.Box(*self.hull, dtype=np.float64))
        high = np.full(self.sim.state_dim, np.inf)
        high[1:5] = 1.0  # the unit quaternion; nothing else has a hard bound (see the module doc)
        self.observation_space = gym.spaces.Box(-high, high, dtype=np.float64)
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": round(1 / action_seconds)}
        self._camera = self._gui = None
        if render_mode == "rgb_array":
            from sim.humanoid.replay import TinyCamera  # Pillow and rendering only when asked for

            self._camera = TinyCamera(*render_size)
        elif render_mode == "human":
            from sim.humanoid.replay import GuiMirror

            self._gui = GuiMirror()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        x = self.sim.reset((options or {}).get("pose"))
        if self._camera is not None:
            self._camera.start(self.sim.world)  # the reset rebuilt the world: decorate it again
        if self._gui is not None:
            self._gui.start(self.sim.world)
            self.render()
        return x, {"t": 0.0}

    def target(self, action: np.ndarray) -> np.ndarray:
        """The DoF targets (rad) an action stands for: clipped to the Box, and with
        ``normalize_actions`` mapped from [−1, 1] onto the hull."""
        a = np.clip(np.asarray(action, dtype=np.float64), self.action_space.low, self.action_space.high)
        if not self.normalize_actions:
            return a
        low, high = self.hull
        return 0.5 * ((1.0 - a) * low + (1.0 + a) * high)  # exactly low at −1 and high at +1

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        reward, x, _, info = self.sim.run(HoldTarget(self.target(action), self.periods))
        details = {"t": info.t, "seconds": info.seconds, "terms": info.terms, "falls": info.falls,
                   "fall_penalty": info.fall_penalty, "episode_return": self.sim.episode_return}
        if self._gui is not None:
            self.render()  # Gymnasium's convention: human mode draws at every step
        return x, reward, info.end == "return", info.end == "time", details

    def render(self) -> np.ndarray | None:
        if self._gui is not None:
            self._gui.frame(self.sim.world, self.sim.t)  # posed after the world, paced to real time
            return None
        if self._camera is None:
            return None
        return self._camera.image(self.sim.world)

    def close(self) -> None:
        self.sim.close()
        if self._gui is not None:
            import pybullet as p

            p.disconnect(self._gui.client)
            self._gui = None


def _deprecated(old_id: str):
    """The entry point of an id of the last release: warns, then makes its new id's env."""
    def make(**kwargs: Any) -> DCOBHumanoidEnv:
        warnings.warn(f"{old_id} is now {DEPRECATED_IDS[old_id]}; the old id goes in the next release",
                      DeprecationWarning, stacklevel=3)
        return DCOBHumanoidEnv(**kwargs)

    return make


for _id, (_n, _task) in ENVS.items():
    if _id not in gym.registry:  # a reload must not register again (gymnasium warns on overrides)
        gym.register(_id, entry_point=f"{__name__}:DCOBHumanoidEnv", kwargs={"n_dof": _n, "task": _task})
for _old, _new in DEPRECATED_IDS.items():
    if _old not in gym.registry:
        gym.register(_old, entry_point=_deprecated(_old), kwargs=dict(zip(("n_dof", "task"), ENVS[_new])))
