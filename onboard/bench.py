"""``onboard bench``: per-decision latency of the fast core against two numpy versions of
the same maths, measured in the same run (these machines are shared and noisy, so the ratio
is the figure to trust).

* fast: ``agent.step(R, x')`` on the numba core: NGnet features, the values of every action,
  the Boltzmann choice, the Q(λ) update and the planning of the next motion.
* numpy (the fair reference, :class:`DenseDecision`): one decision as a compact vectorised
  numpy program would write it: features, Q = φᵀθ, the Boltzmann choice (and wire fitting for
  the WF methods), Peng's update with dense θ and z as whole-array operations, in place. It
  leaves out what ``agent.step`` adds (input checks, the motion plan), so the speed-up
  against it is, if anything, low.
* twin: ``agent.step`` on :class:`onboard.reference.ReferenceCore`, the exact, deliberately
  plain twin that the correctness tests check the kernels against; slow by design.

States follow a random walk through the BF box; episodes of 200 actions reset the traces as
a run would.
"""
from __future__ import annotations

import json
import math
import platform
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from onboard import kernels, reference
from onboard.actions import ActionConfig, ActionSpace
from onboard.agent import Agent, AgentConfig
from onboard.bfset import BFSet, grid_bfset
from onboard.qlambda import QLambdaConfig

EPISODE_ACTIONS = 200
# SPEC §3: the 5-DoF joint box and the 5-DoF-Grid std of SkyAI's file.
HUMANOID_5DOF_LOW = (-1.57, -1.57, -1.57, -2.45, -3.14)
HUMANOID_5DOF_HIGH = (3.14, 1.57, 1.57, 0.18, 3.14)
HUMANOID_5DOF_GRID_STD = (0.667, 0.5, 0.5, 0.354, 0.894)
HUMANOID_7DOF_LOW = HUMANOID_5DOF_LOW + (-0.5 * math.pi, -0.99 * math.pi)
HUMANOID_7DOF_HIGH = HUMANOID_5DOF_HIGH + (0.5 * math.pi, math.pi / 12)


@dataclass(frozen=True)
class BenchProblem:
    """A problem of the size of one experiment condition."""

    name: str
    method: str
    state_dim: int
    q_indices: tuple[int, ...]
    make_bfset: Callable[[], BFSet]
    intervals: tuple[float, ...] = (0.075, 0.1, 0.2)
    control_period: float = 0.005
    qlambda: QLambdaConfig = QLambdaConfig.humanoid()


def _humanoid_q_indices(n_dof: int) -> tuple[int, ...]:
    # eq. 8: (c0z, quaternion w x y z, q_{1:N_D}, ċ0, ω, q̇_{1:N_D})
    return tuple(range(5, 5 + n_dof))


def _random_bfset(n_units: int, low, high, state_dim: int, q_indices, cov_kind: str, std: float, seed: int) -> BFSet:
    """Units of the size an allocator would give (spring-damper: iso; EM: full)."""
    rng = np.random.default_rng(seed)
    low, high = np.asarray(low), np.asarray(high)
    centers = rng.uniform(low, high, size=(n_units, len(low)))
    if cov_kind == "iso":
        cov = np.full(n_units, std**2)
    else:
        a = rng.normal(scale=std, size=(n_units, len(low), len(low)))
        cov = np.einsum("kij,klj->kil", a, a) / len(low) + np.eye(len(low)) * (0.1 * std) ** 2
    return BFSet(centers, cov_kind, cov, q_indices, [f"q{i}" for i in range(len(low))], state_dim, low, high,
                 {"method": "bench-random", "seed": seed})


def problems() -> list[BenchProblem]:
    h5, h7 = _humanoid_q_indices(5), _humanoid_q_indices(7)
    return [
        BenchProblem(
            "king-spider-dcob", "dcob", 5, tuple(range(5)),
            lambda: grid_bfset([-1.7] * 5, [1.7] * 5, [3] * 5, state_indices=range(5),
                               names=[f"q{i}" for i in range(5)], state_dim=5, sigma=0.5),
            intervals=(0.5,), control_period=0.1, qlambda=QLambdaConfig.bioloid(),
        ),
        BenchProblem(
            "humanoid-5dof-grid-dcob", "dcob", 21, h5,
            lambda: grid_bfset(HUMANOID_5DOF_LOW, HUMANOID_5DOF_HIGH, [3] * 5, state_indices=h5,
                               names=[f"q{i}" for i in range(5)], state_dim=21, sigma=HUMANOID_5DOF_GRID_STD),
        ),
        BenchProblem(
            "humanoid-7dof-sprdmp-wf-dcob", "wf-dcob", 25, h7,
            lambda: _random_bfset(600, HUMANOID_7DOF_LOW, HUMANOID_7DOF_HIGH, 25, h7, "iso", 0.701, seed=7),
        ),
        BenchProblem(
            "humanoid-5dof-dyn-grid5", "grid5", 21, h5,
            lambda: _random_bfset(202, HUMANOID_5DOF_LOW, HUMANOID_5DOF_HIGH, 21, h5, "full", 0.6, seed=5),
        ),
    ]


def _make_agent(problem: BenchProblem, bfset: BFSet, backend: str) -> Agent:
    actions = ActionConfig(method=problem.method, q_indices=problem.q_indices, control_period=problem.control_period,
                           intervals=problem.intervals)
    config = AgentConfig(actions=actions, qlambda=problem.qlambda, state_dim=problem.state_dim, seed=0, backend=backend)
    return Agent(config, bfset)


def _state_walk(problem: BenchProblem, bfset: BFSet, n: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    low, high = bfset.box_low, bfset.box_high
    q = rng.uniform(low, high)
    states = rng.normal(scale=0.1, size=(n, problem.state_dim))
    for i in range(n):
        q = np.clip(q + rng.normal(scale=0.08 * (high - low)), low, high)
        states[i, list(bfset.state_indices)] = q
    return states


class DenseDecision:
    """The agent's decision and Peng's Q(λ) update as whole-array numpy operations (the fair
    numpy reference; the same maths as :class:`onboard.reference.ReferenceCore` with exactly
    its results, see the tests). ``step`` has ReferenceCore's signature; ``advance`` is a no-op.

    The |K|×|A| arrays are allocated once and updated in place (``out=``): a fresh 1.4 MB
    temporary per decision costs more in page faults than the arithmetic on it."""

    def __init__(self, bfset: BFSet, space: ActionSpace, config: QLambdaConfig) -> None:
        K, A = bfset.n_units, space.n_actions
        self.space, self.lam = space, config.lam
        self.index = np.asarray(bfset.state_indices)
        self.centers, self.full = bfset.centers, bfset.cov_kind == "full"
        self.inv_std, self.whitening, self.log_norm = bfset.evaluation_arrays
        self.theta, self.trace, self.scratch = np.zeros((K, A)), np.zeros((K, A)), np.zeros((K, A))
        self.grads = [np.zeros((K, A)), np.zeros((K, A))]  # this decision's and the running action's
        self.wires = np.array(space.table, dtype=np.float64) if space.uses_wires else None
        self.wire_trace = np.zeros_like(self.wires) if space.uses_wires else None
        self.prev: tuple | None = None  # (grad, grad_wires, q_taken, q_max) of the running action

    def features(self, x: np.ndarray) -> np.ndarray:
        d = np.clip(x[self.index] - self.centers, -1e100, 1e100)  # eq. 1, log-domain as the kernels
        z = np.einsum("kij,kj->ki", self.whitening, d) if self.full else d * self.inv_std
        logits = self.log_norm - 0.5 * np.einsum("ki,ki->k", z, z)
        phi = np.exp(logits - logits.max())
        return phi / phi.sum()

    def step(self, x: np.ndarray, tau: float, u: float, reward: float, gamma: float, alpha: float) -> int:
        phi = self.features(x)
        # einsum, not BLAS: OpenBLAS would spread this over threads, and the fast core is one thread
        values = np.einsum("k,ka->a", phi, self.theta)
        index = reference.boltzmann(values, tau, u)  # eq. 6: exp, cumsum, one search
        grad_wires = None
        if self.wires is not None:
            cfg = self.space.config
            q_taken, grad_q, grad_wires = reference.wire_fitting(values, self.wires, self.wires[index].copy(),
                                                                 cfg.wf_smoothing, cfg.wf_eps)
            norm = math.sqrt(np.dot(phi, phi) * np.dot(grad_q, grad_q) + np.einsum("ij,ij->", grad_wires, grad_wires))
            scale = min(1.0, cfg.wf_grad_clip / norm) if norm > 0 else 1.0
            grad = np.multiply(phi[:, None], grad_q * scale, out=self.grads[0])
            grad_wires = grad_wires * scale
        else:
            q_taken, grad = values[index], self.grads[0]
            grad.fill(0.0)
            grad[:, index] = phi
        if self.prev is not None:
            self._learn(reward + gamma * values.max(), gamma, alpha)
        self.prev = (grad, grad_wires, q_taken, values.max())
        self.grads.reverse()  # the next decision writes into the other buffer
        return index

    def _learn(self, target: float, gamma: float, alpha: float) -> None:
        grad, grad_wires, q_taken, q_max = self.prev
        decay = gamma * self.lam
        self.theta += np.multiply(self.trace, alpha * (target - q_max), out=self.scratch)
        self.theta += np.multiply(grad, alpha * (target - q_taken), out=self.scratch)
        self.trace += grad
        self.trace *= decay
        np.minimum(self.trace, 1.0, out=self.trace)  # the replacing cap
        if grad_wires is not None:
            self.wires += alpha * (target - q_max) * self.wire_trace + alpha * (target - q_taken) * grad_wires
            self.wire_trace += grad_wires
            self.wire_trace *= decay
            if self.space.method == "wf-dcob":
                reference.project_dcob(self.space, self.wires)

    def advance(self) -> None:
        pass

    def clear(self) -> None:
        self.trace[:] = 0.0
        if self.wire_trace is not None:
            self.wire_trace[:] = 0.0
        self.prev = None


def measure_dense(dense: DenseDecision, agent: Agent, states: np.ndarray, rewards: np.ndarray,
                  warmup: int) -> np.ndarray:
    """Latencies (µs) of :meth:`DenseDecision.step` on the walk :func:`measure` times, with the
    agent's α, τ and γ."""
    rng, gamma = np.random.default_rng(3), agent.config.qlambda.gamma
    latencies = np.full(len(states), math.nan)
    clock = time.perf_counter
    for i in range(len(states)):
        if i % EPISODE_ACTIONS == 0:
            dense.clear()
        u = rng.random()
        start = clock()
        dense.step(states[i], agent.tau, u, rewards[i], gamma, agent.alpha)
        latencies[i] = (clock() - start) * 1e6
    latencies = latencies[warmup:]
    return latencies[~np.isnan(latencies)]


def measure(agent: Agent, states: np.ndarray, rewards: np.ndarray, warmup: int) -> np.ndarray:
    """Latencies (µs) of ``agent.step`` after ``warmup`` decisions."""
    latencies = np.empty(len(states))
    agent.begin_episode(states[0])
    clock = time.perf_counter
    for i in range(1, len(states)):
        if i % EPISODE_ACTIONS == 0:
            agent.end_episode(rewards[i], states[i], terminal=False)
            agent.begin_episode(states[i])
            latencies[i] = math.nan
            continue
        start = clock()
        agent.step(rewards[i], states[i])
        latencies[i] = (clock() - start) * 1e6
    latencies = latencies[warmup:]
    return latencies[~np.isnan(latencies)]


def first_decision(problem: BenchProblem, bfset: BFSet, states: np.ndarray, repeats: int = 5) -> float:
    """Median latency (µs) of the first ``step`` of fresh agents after warm-up: a kernel
    compiled at that point would cost milliseconds, so this shows that none is."""
    firsts = []
    for _ in range(repeats):
        agent = _make_agent(problem, bfset, "fast")
        agent.begin_episode(states[0])
        start = time.perf_counter()
        agent.step(0.0, states[1])
        firsts.append((time.perf_counter() - start) * 1e6)
    return float(np.median(firsts))


def _summary(latencies: np.ndarray) -> dict[str, float]:
    return {"p50_us": float(np.percentile(latencies, 50)), "p99_us": float(np.percentile(latencies, 99)),
            "n": int(latencies.size)}


def run(quick: bool = False, names: list[str] | None = None) -> dict:
    """Measure every problem (or those named); ``quick`` shortens the runs (for tests)."""
    compile_start = time.perf_counter()
    kernels.warm_up()
    report = {
        "warm_up_s": time.perf_counter() - compile_start,
        "machine": {"python": platform.python_version(), "platform": platform.platform(), "processor": platform.machine()},
        "configs": [],
    }
    n_fast, n_dense, n_ref = (300, 100, 40) if quick else (3000, 1000, 300)
    for problem in problems():
        if names and problem.name not in names:
            continue
        bfset = problem.make_bfset()
        entry: dict = {"name": problem.name, "method": problem.method, "state_dim": problem.state_dim,
                       "n_bfs": bfset.n_units}
        for backend, n in (("fast", n_fast), ("reference", n_ref)):
            agent = _make_agent(problem, bfset, backend)
            states = _state_walk(problem, bfset, n + 1)
            rewards = np.random.default_rng(2).normal(size=n + 1)
            latencies = measure(agent, states, rewards, warmup=min(100, n // 4))
            entry["n_actions"] = agent.space.n_actions
            entry[backend] = _summary(latencies)
            if backend == "fast":
                entry["first_decision_us"] = first_decision(problem, bfset, states)
                dense = DenseDecision(bfset, agent.space, problem.qlambda)
                walk = _state_walk(problem, bfset, n_dense + 1)
                entry["numpy"] = _summary(measure_dense(dense, agent, walk, rewards[:n_dense + 1],
                                                        warmup=min(100, n_dense // 4)))
        entry["speedup"] = entry["numpy"]["p50_us"] / entry["fast"]["p50_us"]  # against the fair reference
        entry["speedup_vs_twin"] = entry["reference"]["p50_us"] / entry["fast"]["p50_us"]
        entry["first_over_p50"] = entry["first_decision_us"] / entry["fast"]["p50_us"]
        report["configs"].append(entry)
    return report


def format_table(report: dict) -> str:
    lines = [f"kernels warm-up (compile or cache load): {report['warm_up_s']:.2f} s",
             "per decision, µs (p50 / p99); speed-up = numpy p50 / fast p50 (numpy: the same maths as whole-array "
             "numpy operations; twin: the exact plain reference of the tests)",
             f"{'config':32} {'BFs':>5} {'actions':>7} {'fast':>15} {'numpy':>15} {'speed-up':>8} {'twin':>15} "
             f"{'vs twin':>7} {'1st/p50':>7}"]
    for c in report["configs"]:
        cells = [f"{c[k]['p50_us']:7.1f}/{c[k]['p99_us']:7.1f}" for k in ("fast", "numpy", "reference")]
        lines.append(f"{c['name']:32} {c['n_bfs']:5d} {c['n_actions']:7d} {cells[0]:>15} {cells[1]:>15} "
                     f"{c['speedup']:7.1f}× {cells[2]:>15} {c['speedup_vs_twin']:6.1f}× {c['first_over_p50']:7.2f}")
    return "\n".join(lines)


def main(as_json: bool, quick: bool, names: list[str] | None) -> int:
    report = run(quick=quick, names=names)
    print(json.dumps(report, indent=2) if as_json else format_table(report))
    return 0


def robot_cycle(port: str | None, robot: str = "king-spider", cycles: int = 300, baud: int | None = None,
                link: str = "direct") -> dict:
    """The full 10 Hz control cycle against a port: read the sensed joints and the IR, then
    sync-write every goal. Without a port the virtual robot is started (real-time clock, so
    its physics runs on its own and the cycle is bus time only, as on hardware), behind a
    virtual CM-5 with ``link="cm5"``."""
    from onboard.robot.description import load_description
    from onboard.robot.protocol import DynamixelBus
    from onboard.robot.robot import Robot
    from onboard.runtime.virtual import VirtualRobotProcess

    description = load_description(robot)

    def measure_on(path: str, latency_ms: float) -> dict:
        with DynamixelBus(path, baud, latency_ms=latency_ms, link=link,
                          probe_ids=(description.servo_ids[0], description.ir_sensor_id)) as bus:
            bot = Robot(bus, description)
            bot.check_devices()
            report = bot.time_cycle(description.initial_dof, cycles)
            return {"port": path, "link": link, "baud": bus.baud, **report}

    if port is not None:
        return measure_on(port, 1.0)
    with VirtualRobotProcess(robot, clock="realtime", controller="cm5" if link == "cm5" else None) as path:
        return measure_on(path, 16.0)


def robot_main(port: str | None, robot: str, as_json: bool, link: str = "direct") -> int:
    report = robot_cycle(port, robot, link=link)
    if as_json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"control cycle on {report['port']} ({report['link']} link, {report['baud']} baud, {report['cycles']} "
          f"cycles): 5 joint reads + IR {report['reads_p50_us']:.0f} µs, "
          f"sync write {report['write_p50_us']:.0f} µs; cycle p50 {report['cycle_p50_us']:.0f} µs, p99 "
          f"{report['cycle_p99_us']:.0f} µs; {report['free_fraction_p50']:.0%} of the {report['period_us'] / 1000:.0f} ms "
          "period left free")
    return 0
