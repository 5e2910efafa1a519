"""The fast numba core against the dense numpy reference (SPEC §2.4: 1e-9 at cutoff 0),
and Boltzmann selection (eq. 6; τ → 0 is greedy with random tie-breaking)."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard import kernels, reference
from onboard.actions import METHODS, ActionConfig
from onboard.agent import Agent, AgentConfig
from onboard.bfset import BFSet, grid_bfset
from onboard.qlambda import QLambdaConfig

STATE_DIM = 5          # (q0, q1, q2, v, w): the BFs read the three joints only
Q_INDICES = (0, 1, 2)
TOL = dict(rtol=1e-9, atol=1e-9)


BF_KINDS = ("diag", "full", "iso")


def small_bfset(kind: str = "diag") -> BFSet:
    """27 units over the three joints: the 3x3x3 grid (diagonal covariances, the grid rule), or
    27 random centres in the box with random full (correlated, as EM makes them) or iso ones."""
    grid = grid_bfset([-1.0, -1.0, -1.0], [1.0, 1.0, 1.0], [3, 3, 3], state_indices=(0, 1, 2),
                      names=("q0", "q1", "q2"), state_dim=STATE_DIM)
    if kind == "diag":
        return grid
    rng = np.random.default_rng(11)
    centers = rng.uniform(-1.0, 1.0, (27, 3))
    if kind == "iso":
        cov = rng.uniform(0.1, 0.4, 27)
    else:
        mixing = rng.normal(0.0, 0.4, (27, 3, 3))
        cov = mixing @ np.swapaxes(mixing, 1, 2) + 0.05 * np.eye(3)
    return BFSet(centers, kind, cov, grid.state_indices, grid.names, STATE_DIM, grid.box_low, grid.box_high)


def make_agent(method: str, backend: str, trace_cutoff: float = 0.0, episode_end: str = "terminal",
               seed: int = 3, bf_kind: str = "diag") -> Agent:
    actions = ActionConfig(method, q_indices=Q_INDICES, control_period=0.005)
    qlambda = QLambdaConfig(tau0=0.5, tau_decay=0.05, alpha_decay=0.05, trace_cutoff=trace_cutoff,
                            episode_end=episode_end)
    config = AgentConfig(actions=actions, qlambda=qlambda, state_dim=STATE_DIM, feature_threshold=0.0,
                         seed=seed, backend=backend)
    return Agent(config, small_bfset(bf_kind))


def script(n_steps: int, seed: int):
    """A fixed stream of events: ("begin", x), ("step", R, x), ("end", R, x, terminal).

    States lie in and around the BF box (some far outside); rewards are random; episodes have
    random lengths and end terminally or not in turn."""
    rng = np.random.default_rng(seed)
    events, steps, episode = [], 0, 0

    def state():
        x = rng.uniform(-1.5, 1.5, STATE_DIM)
        if rng.random() < 0.05:
            x[:3] *= 20.0
        return x

    while steps < n_steps:
        events.append(("begin", state()))
        for _ in range(int(rng.integers(1, 40))):
            events.append(("step", float(rng.normal()), state()))
            steps += 1
        events.append(("end", float(rng.normal()), state(), episode % 2 == 0))
        steps += 1
        episode += 1
    return events


def drive(agent: Agent, event):
    kind = event[0]
    if kind == "begin":
        return agent.begin_episode(event[1])
    if kind == "step":
        return agent.step(event[1], event[2])
    agent.end_episode(event[1], event[2], terminal=event[3])
    return None


def assert_same_learned_state(fast: Agent, ref: Agent, where: str):
    np.testing.assert_allclose(fast.core.theta, ref.core.theta, **TOL, err_msg=f"theta {where}")
    np.testing.assert_allclose(fast.core.dense_trace(), ref.core.dense_trace(), **TOL, err_msg=f"trace {where}")
    np.testing.assert_allclose(fast.core.wires, ref.core.wires, **TOL, err_msg=f"wires {where}")
    np.testing.assert_allclose(fast.core.wire_trace, ref.core.wire_trace, **TOL, err_msg=f"wire trace {where}")


@pytest.mark.parametrize("bf_kind", BF_KINDS)
@pytest.mark.parametrize("method", METHODS)
def test_fast_core_equals_reference(method, bf_kind):
    """1000 steps of the same events: identical decisions; θ, U and the trace agree to 1e-9 throughout,
    on a diagonal grid and on full-covariance and iso BF sets."""
    fast, ref = make_agent(method, "fast", bf_kind=bf_kind), make_agent(method, "reference", bf_kind=bf_kind)
    assert fast.core.backend == "fast" and ref.core.backend == "reference"
    assert fast.bfset.cov_kind == bf_kind
    n_actions = fast.space.n_actions
    assert n_actions == {"dcob": 81, "wf-dcob": 81, "grid3": 27, "grid5": 125, "wf3": 27, "wf5": 125}[method]
    chosen = set()
    for i, event in enumerate(script(1000, seed=103)):
        d_fast, d_ref = drive(fast, event), drive(ref, event)
        if d_fast is not None:
            assert d_fast.index == d_ref.index, f"decision {i}"
            np.testing.assert_allclose(d_fast.u, d_ref.u, **TOL)
            assert d_fast.motion.n_periods == d_ref.motion.n_periods
            chosen.add(d_fast.index)
        if i % 97 == 0:
            assert_same_learned_state(fast, ref, f"after event {i}")
    assert_same_learned_state(fast, ref, "at the end")
    assert fast.episode == ref.episode > 20
    assert len(chosen) > 10  # the run explored; the comparison is not trivial
    assert np.abs(fast.core.theta).max() > 0.1
    if fast.space.uses_wires:
        assert np.abs(fast.core.wires - fast.space.table).max() > 1e-3  # the wires moved


@pytest.mark.parametrize("method", ["dcob", "wf-dcob"])
def test_fast_core_equals_reference_bootstrap_mode(method):
    """SkyAI's episode end (always bootstrap) keeps the two backends equal too."""
    fast = make_agent(method, "fast", episode_end="bootstrap", seed=5)
    ref = make_agent(method, "reference", episode_end="bootstrap", seed=5)
    for event in script(300, seed=12):
        d_fast, d_ref = drive(fast, event), drive(ref, event)
        if d_fast is not None:
            assert d_fast.index == d_ref.index
    assert_same_learned_state(fast, ref, "at the end")


@pytest.mark.parametrize("method", ["dcob", "wf-dcob", "grid5"])
def test_trace_cutoff_is_a_small_perturbation(method):
    """With trace_cutoff 1e-6 the pruned fast core stays within ~1e-4 of the exact reference,
    and the pruned trace differs from the exact one only by entries below the cutoff."""
    fast = make_agent(method, "fast", trace_cutoff=1e-6)
    ref = make_agent(method, "reference")
    decisions_differ = 0
    for event in script(1000, seed=13):
        d_fast, d_ref = drive(fast, event), drive(ref, event)
        if d_fast is not None and d_fast.index != d_ref.index:
            decisions_differ += 1
    assert decisions_differ == 0
    np.testing.assert_allclose(fast.core.theta, ref.core.theta, rtol=0, atol=1e-4)
    np.testing.assert_allclose(fast.core.wires, ref.core.wires, rtol=0, atol=1e-4)
    # mid-episode: compare traces
    x = np.zeros(STATE_DIM)
    fast.begin_episode(x)
    ref.begin_episode(x)
    rng = np.random.default_rng(0)
    for _ in range(80):
        x = rng.uniform(-1.2, 1.2, STATE_DIM)
        r = float(rng.normal())
        assert fast.step(r, x).index == ref.step(r, x).index
    z_fast, z_ref = fast.core.dense_trace(), ref.core.dense_trace()
    dropped = (z_fast == 0) & (z_ref != 0)
    if not fast.space.uses_wires:
        # one-hot gradients: columns of actions not taken for a while fall below the cutoff
        # (wire-fitting's dense dQ/dq refreshes every column each step, so nothing is dropped there)
        assert dropped.any()
        assert np.abs(z_ref[dropped]).max() < 1e-5
    np.testing.assert_allclose(z_fast, z_ref, rtol=0, atol=1e-5)


def test_fast_core_and_reference_agree_on_features_and_dn():
    """Per decision: the sparse φ and D_N(x) of the fast core equal the reference's dense ones."""
    fast, ref = make_agent("dcob", "fast"), make_agent("dcob", "reference")
    rng = np.random.default_rng(4)
    x = rng.uniform(-1, 1, STATE_DIM)
    fast.begin_episode(x)
    ref.begin_episode(x)
    for _ in range(50):
        x = rng.uniform(-1.5, 1.5, STATE_DIM)
        r = float(rng.normal())
        fast.step(r, x)
        ref.step(r, x)
        idx, val = fast.core.features()
        phi = np.zeros(fast.bfset.n_units)
        phi[idx] = val
        np.testing.assert_allclose(phi, ref.core.features()[1], rtol=0, atol=1e-12)
        _, u_fast, dn_fast = fast.core.chosen()
        _, u_ref, dn_ref = ref.core.chosen()
        np.testing.assert_array_equal(u_fast, u_ref)
        assert dn_fast == pytest.approx(dn_ref, rel=1e-12)


def test_fast_linear_values_keep_exact_ties():
    """kernels.linear_values: identical θ columns give bit-identical values (ties stay ties)."""
    rng = np.random.default_rng(0)
    K, A = 27, 125
    for _ in range(50):
        theta = rng.normal(size=(K, A))
        theta[:, 124] = theta[:, 104]
        phi = rng.dirichlet(np.ones(K))
        out = np.zeros(A)
        kernels.linear_values(theta, np.arange(K, dtype=np.int64), phi, K, out)
        assert out[104] == out[124]
        np.testing.assert_allclose(out, phi @ theta, rtol=1e-12, atol=1e-15)


def test_reference_values_keep_exact_ties():
    """The reference's values φᵀθ for identical θ columns are equal too (a symmetric wire
    grid such as WF5's produces exact ties, and the argmax must agree with the kernel's)."""
    rng = np.random.default_rng(0)
    core = make_agent("wf5", "reference").core
    K, A = core.theta.shape
    for _ in range(50):
        theta = rng.normal(size=(K, A))
        theta[:, 124] = theta[:, 104]
        core.theta = theta
        core.observe(rng.uniform(-1, 1, STATE_DIM))
        core.choose(1.0, 0.5)
        values = core.decision["values"]
        assert values[104] == values[124]


def test_wire_fitting_ties_put_the_max_path_on_the_first_maximum():
    """At an exact tie both implementations give the max_j q_j term to the first maximal wire; one
    ulp moves it to the other, a jump of C·Σ_i w_i²(q_i − Q)/Σw in dQ/dq (why ties must stay ties)."""
    q = np.array([0.2, 0.5, -0.1, 0.5])
    wires = np.array([[0.0], [0.3], [0.6], [0.9]])
    u = np.array([0.1])
    C = 0.5
    args = (np.zeros(4), np.zeros(4), np.zeros((4, 1)))
    kernels.wire_fitting(q, wires, u, C, 1e-4, *args)
    grad_tie = args[1].copy()
    _, ref_grad, _ = reference.wire_fitting(q, wires, u, C, 1e-4)
    np.testing.assert_allclose(grad_tie, ref_grad, rtol=1e-13)
    q_up = q.copy()
    q_up[3] = np.nextafter(0.5, 1.0)
    kernels.wire_fitting(q_up, wires, u, C, 1e-4, *args)
    w = args[0]
    value = float(np.dot(w, q_up) / w.sum())
    jump = C * np.sum(w**2 * (q_up - value)) / w.sum()
    assert abs(jump) > 1e-3
    np.testing.assert_allclose(args[1][1] - grad_tie[1], jump, rtol=1e-6)
    np.testing.assert_allclose(args[1][3] - grad_tie[3], -jump, rtol=1e-6)


# ------------------------------------------------------------------------------ Boltzmann

def select(values, tau, u):
    values = np.ascontiguousarray(values, dtype=np.float64)
    return int(kernels.boltzmann_select(values, float(tau), float(u), np.zeros(values.shape[0])))


def test_greedy_ties_are_uniform():
    """τ = 0: only maxima are picked, uniformly over u ∈ [0, 1) (each of the 4 ties gets N/4)."""
    values = np.array([0.1, 0.7, -2.0, 0.7, 0.7, 0.3, 0.7])
    ties = [1, 3, 4, 6]
    n = 4000
    picks = [select(values, 0.0, (i + 0.5) / n) for i in range(n)]
    counts = np.bincount(picks, minlength=len(values))
    assert set(np.flatnonzero(counts)) == set(ties)
    assert (np.abs(counts[ties] - n / 4) <= 1).all()
    rng = np.random.default_rng(0)
    random_counts = np.bincount([select(values, 0.0, u) for u in rng.random(4000)], minlength=len(values))
    assert (np.abs(random_counts[ties] - 1000) < 150).all()  # ≈ 5σ of a binomial(4000, 1/4)
    assert select(values, 0.0, 0.0) == 1 and select(values, 0.0, np.nextafter(1.0, 0.0)) == 6
    assert select(np.array([3.0, 1.0]), 0.0, 0.99) == 0  # a unique maximum wins for every u


@settings(max_examples=200, deadline=None)
@given(values=st.lists(st.floats(-50, 50), min_size=1, max_size=40),
       tau=st.sampled_from([0.0, 1e-3, 0.05, 0.5, 5.0, 1e3]), u=st.floats(0.0, 1.0, exclude_max=True))
def test_boltzmann_matches_reference_draw(values, tau, u):
    """The kernel's inverse-CDF draw equals reference.boltzmann for the same u."""
    values = np.array(values)
    a = select(values, tau, u)
    assert a == reference.boltzmann(values, tau, u)
    assert 0 <= a < len(values)
    if tau == 0.0:
        assert values[a] == values.max()


def test_boltzmann_frequencies_follow_the_softmax():
    """Over a fine grid of u, action a is picked with frequency exp((Q_a − max Q)/τ)/Σ (eq. 6)."""
    values = np.array([0.0, 0.5, 1.0, -0.3, 0.9])
    tau = 0.4
    p = np.exp((values - values.max()) / tau)
    p /= p.sum()
    n = 20000
    counts = np.bincount([select(values, tau, (i + 0.5) / n) for i in range(n)], minlength=5)
    np.testing.assert_allclose(counts / n, p, atol=2 / n)


def test_huge_tau_is_nearly_uniform():
    values = np.array([5.0, -3.0, 0.0, 100.0, 1.0, 2.0])
    n = 6000
    counts = np.bincount([select(values, 1e12, (i + 0.5) / n) for i in range(n)], minlength=6)
    assert (np.abs(counts - n / 6) <= 2).all()


def test_tiny_tau_is_greedy():
    values = np.array([0.2, 0.9, 0.5])
    assert all(select(values, 1e-6, u) == 1 for u in np.linspace(0, 1, 50, endpoint=False))
    # exp underflows for every non-maximal action, the u = 1⁻ edge included
    assert select(values, 1e-300, np.nextafter(1.0, 0.0)) == 1


@pytest.mark.parametrize("method", ["dcob", "grid3"])
def test_long_episode_folds_the_trace_scale_and_stays_exact(method):
    """The fast trace is stored as scale·z_stored; after ~1100 actions in one episode the
    scale (0.81^n) is folded into the entries. Across the fold the fast core still equals the
    dense reference. (Linear methods: unconstrained wire-fitting grids amplify rounding
    chaotically over such long runs, ~10× per 100 actions, fold or not.)"""
    fast, ref = make_agent(method, "fast"), make_agent(method, "reference")
    rng = np.random.default_rng(5)
    x = rng.uniform(-1, 1, STATE_DIM)
    for agent in (fast, ref):
        agent.begin_episode(x)
    n_steps = 1300
    for _ in range(n_steps):
        x, reward = rng.uniform(-1, 1, STATE_DIM), rng.normal()
        assert fast.step(reward, x).index == ref.step(reward, x).index
    scale = fast.core._trace[1][0]
    assert scale > 0.81**n_steps  # unfolded it would be 1e-119, below the 1e-100 floor
    assert_same_learned_state(fast, ref, f"after {n_steps} actions in one episode")


@pytest.mark.parametrize("bf_kind", BF_KINDS)
@pytest.mark.parametrize("method", METHODS)
def test_the_bench_numpy_reference_computes_what_the_twin_does(method, bf_kind):
    """``onboard bench``'s fair numpy reference is the same maths: on the same inputs it makes the
    same choices, and θ, the trace and the wires agree with the exact twin (features unpruned)."""
    from onboard.bench import DenseDecision

    ref = make_agent(method, "reference", bf_kind=bf_kind)
    ref.core.threshold = 0.0  # the dense reference keeps every feature
    dense = DenseDecision(ref.bfset, ref.space, ref.config.qlambda)
    rng = np.random.default_rng(17)
    chosen = set()
    for i in range(400):
        if i % 60 == 0:
            ref.core.clear()
            dense.clear()
        x, u, reward = rng.uniform(-1.5, 1.5, STATE_DIM), rng.random(), float(rng.normal())
        a = ref.core.step(x, 0.3, u, reward, 0.9, 0.2)
        ref.core.advance()
        assert dense.step(x, 0.3, u, reward, 0.9, 0.2) == a, f"decision {i}"
        chosen.add(a)
    np.testing.assert_allclose(dense.theta, ref.core.theta, **TOL)
    np.testing.assert_allclose(dense.trace, ref.core.trace, **TOL)
    if ref.space.uses_wires:
        np.testing.assert_allclose(dense.wires, ref.core.wires, **TOL)
    assert len(chosen) > 10 and np.abs(dense.theta).max() > 0.1
