"""The humanoid environment: state, reward terms, falls, episode ends, determinism, and the
independence of returns from the physics step.

Stated tolerances, against the fine reference (0.625 ms, 50 solver iterations):
- a fixed 2 s scripted 5-DoF rollout gives the same return at the default 5 ms step within 0.3
  (the move term is 50·Δx, so 0.3 is 6 mm of torso travel; measured 0.16 of −3.85; the old
  2.5 ms default: 0.22);
- scripted rollouts that fall (5 seeds, 3 s) have their first two falls in the same actions,
  which start within FALL_TIME_TOLERANCE of the reference's (measured: at most 0.025 s), and
  as many falls within one (measured: 5–9 falls, the same count in 3 of 5);
- over random-target rollouts the mean return does not depend on the step (the slow test);
- the tasks that start lying (crawl-4dof at its 1.25 ms step, turn at 5 ms, both on their
  floor of friction 10), over 96 random 5 s rollouts: the mean paired return difference within
  3 SE + 0.5, half of the rollouts within LYING_ROLLOUT_TOLERANCE, the fall penalty within
  LYING_FALLS_TOLERANCE; crawl-4dof at 5 ms misses (the slow test; measured: crawl-4dof −1.00,
  0.69, 84 against 72; at 5 ms −1.78, 2.17, 60; turn +0.22, 0.35, 56 against 72).
"""
from __future__ import annotations

import dataclasses
import math
import subprocess
import sys

import numpy as np
import pytest

from onboard.actions import DisplacementMotion
from onboard.bftrans import BFTransMotion
from sim.conditions import CONTROL_PERIOD, DOF_COUPLINGS, condition, state_names
from sim.humanoid import model
from sim.humanoid.bench import learning_speed
from sim.humanoid.env import HumanoidEnv
from sim.humanoid.episode import make_agent, run_episode
from sim.humanoid.tasks import CRAWL_4DOF_PHYSICS_DT, LYING_FLOOR_FRICTION, TERMS, FallPenalty, task
from sim.humanoid import world as world_module
from sim.humanoid.world import PhysicsConfig

STEP_TOLERANCE = 0.3
FALL_TIME_TOLERANCE = 0.05  # s
FINE = PhysicsConfig(dt=0.000625, solver_iterations=50)  # the reference of the step tests
CRAWL_SCRIPT = ((0.2, (1.5, 0.3, 0.3, -0.8, 0.4)), (0.2, (2.5, 0.0, -0.3, -1.5, 0.8)),
                (0.1, (0.5, 0.5, 0.6, -0.4, -0.2)), (0.15, (1.0, -0.3, 0.0, -1.0, 0.3)))
FACE_DOWN = model.Pose((0.0, 0.0, 0.1), (math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0), (0.0,) * 17)


def bftrans(x: np.ndarray, n_dof: int, g: float, q_trg) -> BFTransMotion:
    return BFTransMotion(g, x[5:5 + n_dof], np.array(q_trg, dtype=float), np.inf, 1.0, CONTROL_PERIOD)


def hold(n_dof: int, seconds: float) -> DisplacementMotion:
    """Keep the DoF where they are (a zero grid displacement, eq. 25)."""
    return DisplacementMotion(np.zeros(n_dof), slice(5, 5 + n_dof), round(seconds / CONTROL_PERIOD), CONTROL_PERIOD)


class Constant:
    """A motion that sends the same DoF target every period."""

    def __init__(self, q: np.ndarray, seconds: float) -> None:
        self.q, self.n_periods = q, round(seconds / CONTROL_PERIOD)

    def target(self, period: int, x: np.ndarray) -> np.ndarray:
        return self.q


def scripted_rollout(env: HumanoidEnv, script, seconds: float):
    """From a reset, the script's (duration, target) BFTrans actions in turn for ``seconds`` or
    until the episode ends; yields (action index, its start time, its ActionInfo)."""
    x, k = env.reset(), 0
    while env.t < seconds - 1e-9:
        g, q_trg = script[k % len(script)]
        start = env.t
        _, x, done, info = env.run(bftrans(x, env.condition.n_dof, g, q_trg))
        yield k, start, info
        k += 1
        if done:
            break


def scripted_return(env: HumanoidEnv, script, seconds: float) -> float:
    for _ in scripted_rollout(env, script, seconds):
        pass
    return env.episode_return


# ------------------------------------------------------------------------------------------ state
def test_state_of_eq8_at_the_start_poses():
    with HumanoidEnv("5dof-sprdmp", "crawl") as env:
        assert env.state_names == state_names(5) and env.state_dim == 21
        x = env.reset()
        assert x.shape == (21,)
        assert x[0] == pytest.approx(0.242095, abs=1e-12) and np.array_equal(x[1:5], [1, 0, 0, 0])
        assert np.array_equal(x[5:], np.zeros(16))
    with HumanoidEnv("4dof-grid", "turn") as env:
        x = env.reset()
        w, qx, qy, qz = model.POSES["lying"].quat_wxyz
        norm = math.sqrt(w * w + qx * qx + qy * qy + qz * qz)
        assert np.allclose(x[1:5], np.array([w, qx, qy, qz]) / norm, atol=1e-9)
        assert 0.0333 < x[0] < 0.036  # SkyAI's 0.0334, lifted the 2 mm it sinks into this model
        lying = np.array(model.POSES["lying"].joints)
        assert np.allclose(x[5:9], env.dof.dofs(lying))  # the (uncoupled) pose seen through the 4-DoF map


def test_dof_targets_reach_the_coupled_joints():
    q = np.array([0.5, 0.3, 0.2, -0.5, 0.4, -0.3, -0.3])  # 7-DoF: every coupling, both signs
    with HumanoidEnv("7dof-sprdmp", "crawl", physics=PhysicsConfig(fixed_base=True)) as env:
        env.reset()
        _, x, _, _ = env.run(Constant(q, 3.0))
        joints = env.world.q
    for d, group in enumerate(DOF_COUPLINGS[7]):
        for j, sign in group:
            assert joints[j] == pytest.approx(sign * q[d], abs=0.03), f"J{j}"  # PD sag under gravity
    assert np.abs(joints[list(env.dof.held)]).max() < 0.03
    assert np.allclose(x[5:12], q, atol=0.03) and np.allclose(x[5:12], env.dof.dofs(joints))


# ------------------------------------------------------------------------------------------ rewards
def record_steps(env: HumanoidEnv) -> list:
    """Log (velocity, ω, quaternion, joint torques) after every physics step."""
    samples = []
    step = env.world.step

    def recording(q_target):
        step(q_target)
        _, orn, lin, ang = env.world.base()
        samples.append((np.array(lin), np.array(ang), np.array(orn), env.world.tau.copy()))

    env.world.step = recording
    return samples


def by_hand(name: str, n_dof: int, samples: list, dt: float) -> dict[str, float]:
    """Σ r·dt of each term of Sect. 7.1.3, written out from the paper's equations."""
    out = dict.fromkeys(TERMS, 0.0)
    for v, w, (qx, qy, qz, qw), tau in samples:
        ez1, ez2 = 2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx)  # z column of the rotation matrix
        u = [np.mean([s * tau[j] for j, s in group]) for group in DOF_COUPLINGS[n_dof]]
        out["step_cost"] -= 2e-5 * np.linalg.norm(u) * dt  # eq. 11
        if name == "crawl":
            out["move"] += 50 * v[0] * dt  # eq. 10
        elif name == "crawl-4dof":
            out["move"] += 50 * (v[0] * ez1 + v[1] * ez2) * dt  # eq. 13
            out["rotation"] -= 5 * abs(w[2]) * dt  # eq. 14
        else:
            out["turn"] += 2.5 * w[2] * dt  # eq. 16
            out["planar"] -= 0.5 * math.hypot(v[0], v[1]) * dt  # eq. 17
    return out


@pytest.mark.parametrize("cond, name, script", [
    ("5dof-grid", "crawl", CRAWL_SCRIPT[:2]),
    ("4dof-grid", "crawl-4dof", ((0.2, (2.0, 1.0, 0.5, 0.0)), (0.1, (1.0, 2.0, 0.0, 0.5)))),
    ("4dof-grid", "turn", ((0.2, (2.0, 1.0, 0.5, -0.5)), (0.1, (1.0, 2.5, -0.5, 0.5)))),
])
def test_reward_terms_match_a_hand_computation(cond, name, script):
    with HumanoidEnv(cond, name) as env:
        x = env.reset()
        start = env.world.base()[0]
        samples = record_steps(env)
        totals = dict.fromkeys(TERMS, 0.0)
        for g, q_trg in script:
            before = len(samples)
            reward, x, _, info = env.run(bftrans(x, env.condition.n_dof, g, q_trg))
            assert len(samples) - before == round(info.seconds / env.world.physics.dt)
            assert reward == pytest.approx(sum(info.terms.values()) - info.fall_penalty, abs=1e-12)
            for term, value in info.terms.items():
                totals[term] += value
        expected = by_hand(name, env.condition.n_dof, samples, env.world.physics.dt)
        for term in TERMS:
            assert totals[term] == pytest.approx(expected[term], rel=1e-9, abs=1e-12), term
        assert any(abs(totals[t]) > 1e-3 for t in ("move", "turn")) and totals["step_cost"] < 0
        if name == "crawl":  # Bullet integrates positions with the new velocities: Σ v·dt = Δx exactly
            assert totals["move"] == pytest.approx(50 * (env.world.base()[0][0] - start[0]), abs=1e-9)


# ------------------------------------------------------------------------------------------ falls and ends
TURN = task("turn")
FEET = FallPenalty(("l_foot", "r_foot"), 1.0)  # a third group: each group is charged on its own


@pytest.mark.parametrize("cond, which, penalty, falls", [
    ("5dof-grid", task("crawl"), 4.0, (("torso", "head"),)),  # r_fd: body or head, 4
    ("4dof-grid", TURN, 0.1, (("head",),)),  # r'_fd: head 0.1 (the torso stays off the floor)
    ("4dof-grid", dataclasses.replace(TURN, falls=TURN.falls + (FEET,)), 1.1, (("head",), FEET.links)),
])
def test_face_down_drop_costs_the_fall_penalty_once_per_action(cond, which, penalty, falls):
    """Face down, the robot rests on its head and toes: in this model (SkyAI's shapes) the hip
    spheres and the head stand out of the torso's front, so the torso itself stays clear."""
    with HumanoidEnv(cond, which) as env:
        env.reset(FACE_DOWN)
        charged = []
        for seconds in (0.3, 0.1, 0.05, 0.2, 0.1):
            reward, _, done, info = env.run(hold(env.condition.n_dof, seconds))
            assert not done
            charged.append(info.fall_penalty)
            assert reward == pytest.approx(sum(info.terms.values()) - info.fall_penalty)
        # it lands within the first action and stays down: each penalty once per action, whatever its length
        assert charged == pytest.approx([penalty] * 5, abs=1e-12)
        assert info.falls == falls
        assert env.touch.value[list(env._fall_names).index("head")] > 0.9  # settled at 1


def test_standing_and_lying_still_cost_no_fall_penalty():
    for cond, name in (("5dof-grid", "crawl"), ("4dof-grid", "crawl-4dof")):
        with HumanoidEnv(cond, name) as env:
            env.reset()
            env.world.step = lambda q_target, step=env.world.step, q0=env.world.q.copy(): step(q0)  # hold the pose
            _, _, done, info = env.run(hold(env.condition.n_dof, 1.0))
            assert info.fall_penalty == 0.0 and not done, name


def test_episode_ends_at_the_time_limit_and_below_the_minimum_return():
    short = dataclasses.replace(task("crawl"), max_time=0.1)
    with HumanoidEnv("5dof-grid", short) as env:
        env.reset()
        _, _, done, info = env.run(hold(5, 0.06))
        assert not done and info.end is None
        _, _, done, info = env.run(hold(5, 0.2))
        assert done and info.end == "time" and info.seconds == pytest.approx(0.04) and env.t == pytest.approx(0.1)
    strict = dataclasses.replace(task("crawl"), min_return=-1.0)
    with HumanoidEnv("5dof-grid", strict) as env:
        env.reset(FACE_DOWN)
        reward, _, done, info = env.run(hold(5, 1.0))
        assert done and info.end == "return" and info.seconds < 0.3 and reward < -1.0  # cut off when it fell


# ------------------------------------------------------------------------------------------ determinism
EPISODES_CODE = """
import dataclasses
from sim.humanoid.bench import learning_speed
from sim.humanoid.env import HumanoidEnv
from sim.humanoid.episode import make_agent, run_episode
from sim.humanoid.tasks import task
def returns(seed):
    agent = make_agent("5dof-sprdmp", "dcob", seed=seed)
    with HumanoidEnv("5dof-sprdmp", dataclasses.replace(task("crawl"), max_time=2.0)) as env:
        return [repr(run_episode(env, agent).episode_return) for _ in range(3)]
"""


def test_same_seed_gives_bit_identical_returns_in_process_and_in_a_fresh_one():
    scope: dict = {}
    exec(EPISODES_CODE, scope)
    first, again, other = scope["returns"](3), scope["returns"](3), scope["returns"](4)
    assert first == again and first != other
    out = subprocess.run([sys.executable, "-c", EPISODES_CODE + "print(returns(3))"], capture_output=True,
                         text=True, timeout=120, check=True)
    assert out.stdout.strip() == repr(first)  # and nothing else on stdout (Bullet's solver message is held back)


def test_run_episode_drives_an_agent():
    agent = make_agent(condition("5dof-sprdmp"), "dcob", seed=1)
    with HumanoidEnv("5dof-sprdmp", dataclasses.replace(task("crawl"), max_time=1.0)) as env:
        result = run_episode(env, agent)
    assert agent.episode == 1 and not agent.in_episode
    assert result.actions > 1 and result.end in ("time", "return") and 0 < result.seconds <= 1.0
    assert math.isfinite(result.episode_return)


# ------------------------------------------------------------------------------------------ physics step
def test_fixed_rollout_return_does_not_depend_on_the_step():
    returns = []
    for physics in (PhysicsConfig(), FINE):
        with HumanoidEnv("5dof-grid", "crawl", physics=physics) as env:
            returns.append(scripted_return(env, CRAWL_SCRIPT, 2.0))
    assert abs(returns[0]) > 1.0  # the rollout moves the robot (50·Δx)
    assert returns[0] == pytest.approx(returns[1], abs=STEP_TOLERANCE)


def random_script(cond: str, seed: int, actions: int = 30) -> list:
    """BFTrans actions of random length toward uniformly random points of the condition's BF box."""
    grid = condition(cond).grid
    rng = np.random.default_rng(100 + seed)
    return [(rng.choice([0.075, 0.1, 0.2]), rng.uniform(grid.low, grid.high)) for _ in range(actions)]


def fall_starts(physics: PhysicsConfig, script, seconds: float) -> list[tuple[int, float]]:
    """(action index, start time) of every action of the rollout that was charged a fall."""
    with HumanoidEnv("5dof-grid", "crawl", physics=physics) as env:
        return [(k, start) for k, start, info in scripted_rollout(env, script, seconds) if info.falls]


@pytest.mark.parametrize("seed", range(5))
def test_fall_events_do_not_depend_on_the_step(seed):
    """After the first falls the rollouts are chaotic (the robot flails on the floor), so the
    first two falls must agree and the count of falls only to within one."""
    script = random_script("5dof-grid", seed)
    coarse, fine = fall_starts(PhysicsConfig(), script, 3.0), fall_starts(FINE, script, 3.0)
    assert len(fine) >= 5  # these rollouts fall, get up a little and fall again
    assert [k for k, _ in coarse[:2]] == [k for k, _ in fine[:2]]
    assert max(abs(a - b) for (_, a), (_, b) in zip(coarse[:2], fine[:2])) <= FALL_TIME_TOLERANCE
    assert abs(len(coarse) - len(fine)) <= 1


def test_skipping_the_contact_queries_of_an_upright_robot_changes_nothing(monkeypatch):
    """The world does not ask Bullet for the torso's and head's contacts while the torso is
    higher than they reach (REACH_FROM_TORSO): a rollout that stands, falls and flails gives
    bit-identical returns and falls with every query made."""
    script = random_script("5dof-grid", 1)
    queries = []
    real_query = world_module.p.getContactPoints

    def counted(*args, **kwargs):
        queries.append(1)
        return real_query(*args, **kwargs)

    def rollout() -> tuple[list, int]:
        queries.clear()
        with HumanoidEnv("5dof-grid", "crawl") as env:
            x, actions, k = env.reset(), [], 0
            while env.t < 3.0 - 1e-9:
                g, q_trg = script[k % len(script)]
                reward, x, done, info = env.run(bftrans(x, 5, g, q_trg))
                actions.append((reward, info.falls))
                k += 1
                if done:
                    break
            return actions, len(queries)

    monkeypatch.setattr(world_module.p, "getContactPoints", counted)
    skipped, asked = rollout()
    monkeypatch.setattr(world_module, "_CLEAR_HEIGHT", {})
    every, asked_all = rollout()
    assert skipped == every and any(falls for _, falls in every)
    assert 0 < asked < asked_all, (asked, asked_all)  # some steps were upright, some not


class _StateReading:
    """A BFTrans motion that claims to read x, so the env builds x every period."""

    reads_state = True

    def __init__(self, motion: BFTransMotion) -> None:
        self.motion, self.n_periods = motion, motion.n_periods

    def target(self, period: int, x: np.ndarray) -> np.ndarray:
        return self.motion.target(period, x)


def test_an_open_loop_motion_ends_in_the_same_state_without_x_every_period():
    """BFTrans motions do not read x (reads_state False), so the env builds x once per action."""
    assert not BFTransMotion.reads_state and DisplacementMotion.reads_state
    script = random_script("5dof-grid", 2, actions=12)
    outcomes = []
    for wrap in (lambda m: m, _StateReading):
        with HumanoidEnv("5dof-grid", "crawl") as env:
            x, seen = env.reset(), []
            for g, q_trg in script:
                reward, x, done, info = env.run(wrap(bftrans(x, 5, g, q_trg)))
                seen.append((reward, x.tobytes(), info.end))
                if done:
                    break
        outcomes.append(seen)
    assert outcomes[0] == outcomes[1]


@pytest.mark.slow
def test_random_rollout_returns_do_not_depend_on_the_step():
    diffs = []
    for seed in range(8):
        script = random_script("5dof-grid", seed, actions=60)
        pair = []
        for physics in (PhysicsConfig(), FINE):
            with HumanoidEnv("5dof-grid", "crawl", physics=physics) as env:
                pair.append(scripted_return(env, script, 3.0))
        diffs.append(pair[0] - pair[1])
    assert abs(np.mean(diffs)) < 3 * np.std(diffs) / math.sqrt(len(diffs)) + 0.5


def test_config_and_speed_report():
    with HumanoidEnv("5dof-sprdmp", "crawl") as env:
        config = env.config.to_dict()
    assert config["physics"]["dt"] == 0.005 and config["servo"]["scheme"] == "implicit"
    assert config["task"]["name"] == "crawl" and config["task"]["forward"] == 50.0
    report = learning_speed(episodes=1)
    assert report["rtf_per_core"] > 0 and report["full_episodes_per_hour_per_core"] > 0


def test_physics_step_must_divide_the_control_period():
    with pytest.raises(ValueError, match="divide"):
        HumanoidEnv("5dof-grid", "crawl", physics_dt=1 / 240)


def test_the_tasks_that_start_lying_have_their_own_physics_step_and_floor():
    standing = PhysicsConfig()
    for name, dt, friction in (("crawl", standing.dt, standing.floor_friction),
                               ("crawl-4dof", CRAWL_4DOF_PHYSICS_DT, LYING_FLOOR_FRICTION),
                               ("turn", standing.dt, LYING_FLOOR_FRICTION)):
        with HumanoidEnv("4dof-grid" if name != "crawl" else "5dof-grid", name, visual=False) as env:
            assert env.config.physics.dt == dt and env.substeps == round(CONTROL_PERIOD / dt)
            assert env.config.physics.floor_friction == friction
            assert env.config.to_dict()["physics"]["dt"] == dt  # into every run header
    with HumanoidEnv("4dof-grid", "turn", physics_dt=0.0025, visual=False) as env:
        assert env.config.physics.dt == 0.0025  # --physics-dt wins
    with HumanoidEnv("4dof-grid", "turn", physics=FINE, visual=False) as env:
        assert env.config.physics == FINE  # so does a whole PhysicsConfig (a replay's, from its log)


def test_nothing_slides_on_the_lying_tasks_floor():
    """SkyAI's floor friction is infinite. On the floor of the tasks that start lying, random
    rollouts return bit for bit what they return at 1000x that friction: no contact ever reaches
    its friction limit. On the standing world's floor (2.0) limbs pushing against it slide, and
    the same rollouts return otherwise."""
    for task_name in ("crawl-4dof", "turn"):
        returns = {}
        for friction in (PhysicsConfig().floor_friction, LYING_FLOOR_FRICTION, 1000 * LYING_FLOOR_FRICTION):
            physics = PhysicsConfig(**{**task(task_name).physics_overrides(), "floor_friction": friction})
            with HumanoidEnv("4dof-grid", task_name, physics=physics, visual=False) as env:
                returns[friction] = [scripted_return(env, random_script("4dof-grid", seed, actions=60), 3.0)
                                     for seed in range(3)]
        assert returns[LYING_FLOOR_FRICTION] == returns[1000 * LYING_FLOOR_FRICTION], (task_name, returns)
        slid = np.subtract(returns[PhysicsConfig().floor_friction], returns[LYING_FLOOR_FRICTION])
        assert np.abs(slid).max() > 0.5, (task_name, returns)


LYING_ROLLOUTS = range(96)  # single rollouts are chaotic; only 6-7 of these 96 fall at all
LYING_ROLLOUT_TOLERANCE = 1.0  # half of the rollouts' returns within this of the reference's (0.2 SD of crawl-4dof's)
LYING_FALLS_TOLERANCE = 0.3  # of the reference's fall penalty: each falling rollout is 5-20 % of it


def lying(physics: PhysicsConfig) -> PhysicsConfig:
    """``physics`` on the floor of the tasks that start lying."""
    return dataclasses.replace(physics, floor_friction=LYING_FLOOR_FRICTION)


def lying_rollouts(task_name: str, physics: PhysicsConfig, seconds: float = 5.0) -> tuple[np.ndarray, float]:
    """The returns of random BFTrans rollouts of a task that starts lying, and the fall penalty
    charged over all of them."""
    returns, penalty = [], 0.0
    with HumanoidEnv("4dof-grid", task_name, physics=physics, visual=False) as env:
        for seed in LYING_ROLLOUTS:
            for _, _, info in scripted_rollout(env, random_script("4dof-grid", seed, actions=200), seconds):
                penalty += info.fall_penalty
            returns.append(env.episode_return)
    return np.array(returns), penalty


def lying_step_misses(ours: tuple[np.ndarray, float], reference: tuple[np.ndarray, float]) -> list[str]:
    """What rollouts at a step miss of the reference's: the mean of the paired return differences
    within 3 SE + 0.5 (the standing crawl's test), half of them within LYING_ROLLOUT_TOLERANCE,
    the fall penalty within LYING_FALLS_TOLERANCE."""
    (returns, penalty), (ref_returns, ref_penalty) = ours, reference
    diff = returns - ref_returns
    misses = []
    if abs(diff.mean()) >= 3 * diff.std(ddof=1) / math.sqrt(diff.size) + 0.5:
        misses.append(f"mean return difference {diff.mean():+.2f}")
    if np.median(np.abs(diff)) > LYING_ROLLOUT_TOLERANCE:
        misses.append(f"median |return difference| {np.median(np.abs(diff)):.2f}")
    if abs(penalty - ref_penalty) > LYING_FALLS_TOLERANCE * ref_penalty:
        misses.append(f"fall penalty {penalty:g} against {ref_penalty:g}")
    return misses


@pytest.mark.slow
@pytest.mark.parametrize("task_name", ["turn", "crawl-4dof"])
def test_lying_rollouts_do_not_depend_on_the_step(task_name):
    """At each lying task's own step, 96 random 5 s rollouts against the reference (0.625 ms, 50
    iterations, the same floor). crawl-4dof needs its 1.25 ms: at the world's 5 ms it misses."""
    reference = lying_rollouts(task_name, lying(FINE))
    assert reference[1] >= 40  # these rollouts do fall
    assert lying_step_misses(lying_rollouts(task_name, PhysicsConfig(**task(task_name).physics_overrides())),
                             reference) == []
    if task_name == "crawl-4dof":
        assert lying_step_misses(lying_rollouts(task_name, lying(PhysicsConfig())), reference)
