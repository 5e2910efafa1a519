"""The agent: one object for every method, on the robot and in the simulator (SPEC §2.5).

A runtime drives it as::

    decision = agent.begin_episode(x0)
    while running:
        for period in range(decision.motion.n_periods):
            send(clamp(decision.motion.target(period, x_now)))      # every control period
        decision = agent.step(R, x_next)          # R = ∫ r dt over the action (+ penalties)
    agent.end_episode(R, x_final, terminal=reached_goal_or_fell)

Everything random comes from one seeded PCG64 generator (one uniform draw per decision),
so the same seed gives the same decisions, and a checkpoint restores it exactly.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple, Sequence

import numpy as np

from onboard import formats
from onboard.actions import ActionConfig, ActionSpace, Motion, build_action_space
from onboard.bfset import BFSet
from onboard.qlambda import FastCore, QLambdaConfig
from onboard.reference import ReferenceCore

AGENT_FORMAT = "dcob-agent"
AGENT_VERSION = 1
BACKENDS = {"fast": FastCore, "reference": ReferenceCore}


class AgentInputError(ValueError):
    """A state, reward or call order the agent cannot accept; nothing was changed."""


@dataclass(frozen=True)
class AgentConfig:
    """Everything that defines a learner. Written into every log and checkpoint."""

    actions: ActionConfig
    qlambda: QLambdaConfig
    state_dim: int
    state_names: tuple[str, ...] | None = None
    feature_threshold: float = 1e-6  # relative NGnet sparsity threshold; 0 = exact dense φ
    seed: int = 0
    backend: str = "fast"

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(f"backend: {self.backend!r}; choose one of {', '.join(BACKENDS)}")
        if not 0 <= self.feature_threshold < 1:
            raise ValueError(f"feature_threshold: must lie in [0, 1), got {self.feature_threshold}")
        if self.state_names is not None:
            object.__setattr__(self, "state_names", tuple(self.state_names))
            if len(self.state_names) != self.state_dim:
                raise ValueError(f"state_names: {len(self.state_names)} names for state_dim={self.state_dim}")
        if any(not 0 <= i < self.state_dim for i in self.actions.q_indices):
            raise ValueError(f"actions.q_indices {self.actions.q_indices} must lie in [0, state_dim={self.state_dim})")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "AgentConfig":
        fields = dict(data)
        actions = dict(fields.pop("actions"))
        actions["interval_ranges"] = tuple(tuple(r) for r in actions["interval_ranges"])
        state_names = fields.pop("state_names", None)
        return cls(
            actions=ActionConfig(**actions),
            qlambda=QLambdaConfig(**fields.pop("qlambda")),
            state_names=tuple(state_names) if state_names is not None else None,
            **fields,
        )


class Decision(NamedTuple):
    """A chosen action: its index (action or wire), its vector u, and the motion to run."""

    index: int
    u: np.ndarray
    motion: Motion


class Agent:
    """DCOB, WF-DCOB, Grid3/5 and WF3/5 with Peng's Q(λ), behind one interface."""

    def __init__(self, config: AgentConfig, bfset: BFSet) -> None:
        bfset.check_state_space(config.state_dim, config.state_names)
        self.config = config
        self.bfset = bfset
        self.space: ActionSpace = build_action_space(config.actions, bfset)
        self.core = BACKENDS[config.backend](bfset, self.space, config.qlambda, config.feature_threshold)
        self.rng = np.random.Generator(np.random.PCG64(config.seed))
        self.episode = 0
        self.in_episode = False
        self._action_seconds = 0.0
        self._per_action_gamma = config.qlambda.discount == "per-action"
        self._refresh_schedules()

    # ------------------------------------------------------------------ schedules
    def _refresh_schedules(self) -> None:
        """α and τ change once per episode (Sect. 7.1.5); computed once, not per action."""
        self.alpha = self.config.qlambda.alpha(self.episode)
        self.tau = self.config.qlambda.tau(self.episode)

    # ------------------------------------------------------------------ episode API
    def begin_episode(self, x: Sequence[float]) -> Decision:
        state = self._check_state(x)
        if self.in_episode:
            raise AgentInputError("begin_episode: the previous episode was not ended; call end_episode first")
        self.core.clear()
        self.in_episode = True
        return self._decide(state)

    def step(self, reward: float, x: Sequence[float], seconds: float | None = None) -> Decision:
        """Finish the running action with its reward R and the state x' it ended in, learn,
        and decide the next action. ``seconds`` (the action's real duration) matters only
        for the semi-MDP discount; it defaults to the planned duration."""
        state, reward, seconds = self._check_state(x), self._check_reward(reward), self._check_seconds(seconds)
        self._require_episode("step")
        index = self.core.step(state, self.tau, self.rng.random(), reward, self._gamma(seconds), self.alpha)
        self.core.advance()
        return self._decision(index, state)

    def end_episode(self, reward: float, x: Sequence[float], terminal: bool, seconds: float | None = None) -> None:
        """Finish the last action and close the episode.

        ``terminal`` says the episode ended in a true terminal state (goal, fall); then
        V' = 0 under ``episode_end="terminal"``. Time limits and operator stops are not
        terminal and always bootstrap.
        """
        state, reward, seconds = self._check_state(x), self._check_reward(reward), self._check_seconds(seconds)
        self._require_episode("end_episode")
        gamma = self._gamma(seconds)
        bootstrap = not (terminal and self.config.qlambda.episode_end == "terminal")
        if bootstrap:
            self.core.observe(state)
        self.core.learn(reward, gamma, self.alpha, bootstrap=bootstrap)
        self.core.clear()
        self.in_episode = False
        self.episode += 1
        self._refresh_schedules()

    def abort_episode(self) -> None:
        """Drop the running episode without learning from its last action (a run resumed
        from a mid-episode checkpoint runs that episode again)."""
        self.core.clear()
        self.in_episode = False

    def start_over(self) -> None:
        """Make this learner the start of a new run (``--agent``): what it learnt (θ, the wires)
        and its RNG stay, the episode counter and with it the α and τ schedules go back to 0."""
        self.abort_episode()
        self.episode = 0
        self._refresh_schedules()

    # ------------------------------------------------------------------ internals
    def _decide(self, state: np.ndarray) -> Decision:
        index = self.core.decide(state, self.tau, self.rng.random())
        self.core.advance()
        return self._decision(index, state)

    def _decision(self, index: int, state: np.ndarray) -> Decision:
        decision = _chosen_decision(self.core, self.space, index, state)
        self._action_seconds = decision.motion.n_periods * self.config.actions.control_period
        return decision

    def _gamma(self, seconds: float | None) -> float:
        if self._per_action_gamma:
            return self.config.qlambda.gamma
        return self.config.qlambda.discount_for(self._action_seconds if seconds is None else seconds)

    @staticmethod
    def _check_seconds(seconds: float | None) -> float | None:
        if seconds is None:
            return None
        try:
            value = float(seconds)
        except (TypeError, ValueError):
            raise AgentInputError(f"seconds: not a number: {seconds!r}") from None
        if not 0 <= value < math.inf:
            raise AgentInputError(f"seconds: the action's duration must be finite and >= 0, got {value}")
        return value

    def _require_episode(self, what: str) -> None:
        if not self.in_episode:
            raise AgentInputError(f"{what}: no episode is running; call begin_episode first")

    def _check_state(self, x: Sequence[float]) -> np.ndarray:
        try:
            state = np.ascontiguousarray(x, dtype=np.float64)
        except (TypeError, ValueError):
            raise AgentInputError(f"state: not a numeric vector: {x!r}") from None
        if state.shape != (self.config.state_dim,):
            raise AgentInputError(f"state: expected {self.config.state_dim} values, got shape {state.shape}")
        if not math.isfinite(state.dot(state)) and not np.isfinite(state).all():  # cheap screen first
            bad = np.flatnonzero(~np.isfinite(state))
            name = self.config.state_names[bad[0]] if self.config.state_names else f"x[{bad[0]}]"
            raise AgentInputError(f"state: component {bad[0]} ({name}) is {state[bad[0]]}; check the sensor reading")
        return state

    @staticmethod
    def _check_reward(reward: float) -> float:
        try:
            value = float(reward)
        except (TypeError, ValueError):
            raise AgentInputError(f"reward: not a number: {reward!r}") from None
        if not math.isfinite(value):
            raise AgentInputError(f"reward: {value} is not finite; check the reward computation")
        return value

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        """The complete learner state: config, BF set, θ/U, traces, pending decision,
        schedules (episode counter) and the RNG state."""
        return {
            "config": self.config.to_dict(),
            "bfset": self.bfset.to_payload(),
            "core": self.core.state(),
            "rng": _stringify_big_ints(self.rng.bit_generator.state),
            "episode": self.episode,
            "in_episode": self.in_episode,
            "action_seconds": self._action_seconds,
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, Any], source: str = "checkpoint") -> "Agent":
        """Rebuild an agent from :meth:`state_dict` output; FormatError if it is incomplete."""
        missing = [k for k in ("config", "bfset", "core", "rng", "episode", "in_episode", "action_seconds")
                   if not isinstance(state, dict) or k not in state]
        if missing:
            raise formats.FormatError(f"{source}: the learner state lacks {', '.join(missing)}; "
                                      "it was not written by Agent.save/state_dict")
        try:
            return cls._restore(state)
        except (KeyError, TypeError, ValueError) as exc:
            raise formats.FormatError(f"{source}: the learner state does not fit this agent: {exc!r}") from None

    @classmethod
    def _restore(cls, state: dict[str, Any]) -> "Agent":
        agent = cls(AgentConfig.from_dict(state["config"]), BFSet.from_payload(state["bfset"], "checkpoint BF set"))
        agent.core.load(state["core"])
        agent.rng.bit_generator.state = _restore_big_ints(state["rng"])
        agent.episode = int(state["episode"])
        agent.in_episode = bool(state["in_episode"])
        agent._action_seconds = float(state["action_seconds"])
        agent._refresh_schedules()
        return agent

    def save(self, path: str | Path) -> None:
        formats.write_document(path, AGENT_FORMAT, AGENT_VERSION, self.state_dict())

    @classmethod
    def load(cls, path: str | Path) -> "Agent":
        _, payload = formats.read_document(path, AGENT_FORMAT, (AGENT_VERSION,))
        return cls.from_state_dict(payload, source=str(path))


class GreedyPolicy:
    """A learner's greedy policy, for evaluation: the episode API of :class:`Agent`, deciding
    argmax_a Q(x, a) (τ = 0, eq. 6 for wires) and never learning.

    Ties go to the lowest action index (the selection's uniform draw is fixed at 0), so an
    episode in a deterministic world repeats exactly. θ, the wires, the traces, the RNG and the
    schedules of ``learner`` are left as they are; ``episode`` counts the evaluation episodes
    and ``alpha``/``tau`` are 0, as the log records them.
    """

    alpha = 0.0
    tau = 0.0

    def __init__(self, learner: Agent) -> None:
        self.learner = learner
        self.config, self.bfset, self.space, self.core = learner.config, learner.bfset, learner.space, learner.core
        self.episode = 0
        self.in_episode = False

    def begin_episode(self, x: Sequence[float]) -> Decision:
        state = self.learner._check_state(x)
        if self.in_episode:
            raise AgentInputError("begin_episode: the previous episode was not ended; call end_episode first")
        self.in_episode = True
        return self._decide(state)

    def step(self, reward: float, x: Sequence[float], seconds: float | None = None) -> Decision:
        state = self._check_step("step", reward, x, seconds)
        return self._decide(state)

    def end_episode(self, reward: float, x: Sequence[float], terminal: bool, seconds: float | None = None) -> None:
        self._check_step("end_episode", reward, x, seconds)
        self.in_episode = False
        self.episode += 1

    def abort_episode(self) -> None:
        self.in_episode = False

    def state_dict(self) -> dict[str, Any]:
        """The learner's state, unchanged by the evaluation."""
        return self.learner.state_dict()

    def _check_step(self, what: str, reward: float, x: Sequence[float], seconds: float | None) -> np.ndarray:
        state = self.learner._check_state(x)
        self.learner._check_reward(reward)
        self.learner._check_seconds(seconds)
        if not self.in_episode:
            raise AgentInputError(f"{what}: no episode is running; call begin_episode first")
        return state

    def _decide(self, state: np.ndarray) -> Decision:
        index = self._select(state)
        self.core.advance()
        return _chosen_decision(self.core, self.space, index, state)

    def _select(self, state: np.ndarray) -> int:
        # τ = 0 and the draw 0: the first of the maxima. decide() observes with θ and selects; θ, the
        # wires and the traces change only in the core's step/learn, which are never called here.
        return self.core.decide(state, 0.0, 0.0)


class BoltzmannPolicy(GreedyPolicy):
    """A learner's Boltzmann policy at a fixed τ > 0, for evaluation: the selection learning
    uses (eq. 6; π(a) ∝ exp((Q_a − max Q)/τ)) with θ and the wires frozen, drawing from its
    own generator seeded with ``seed``, so an evaluation repeats exactly. It shows what a
    learner does at a temperature its schedule passed or has not reached yet."""

    def __init__(self, learner: Agent, tau: float, seed: int = 0) -> None:
        if not (math.isfinite(tau) and tau > 0):
            raise AgentInputError(f"tau {tau}: a Boltzmann policy needs a finite tau > 0 (tau = 0 is the greedy policy)")
        super().__init__(learner)
        self.tau = tau
        self.rng = np.random.Generator(np.random.PCG64(seed))

    def _select(self, state: np.ndarray) -> int:
        return self.core.decide(state, self.tau, self.rng.random())


def _chosen_decision(core, space: ActionSpace, index: int, state: np.ndarray) -> Decision:
    _, u, d_n_x = core.chosen()
    return Decision(index, u, space.motion(u, state, d_n_x))


# PCG64's state holds 128-bit integers, which msgpack cannot store.
def _stringify_big_ints(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _stringify_big_ints(v) for k, v in value.items()}
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) >= 2**63:
        return {"bigint": str(value)}
    return value


def _restore_big_ints(value: Any) -> Any:
    if isinstance(value, dict):
        if set(value) == {"bigint"}:
            return int(value["bigint"])
        return {k: _restore_big_ints(v) for k, v in value.items()}
    return value
