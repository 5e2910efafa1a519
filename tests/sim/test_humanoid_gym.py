"""The Gymnasium environments: registration, spaces, the API checker, and that a step is one
HumanoidEnv action holding the target (same state and reward), with its episode ends."""
from __future__ import annotations

import math
import subprocess
import sys
import warnings

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")
from gymnasium.utils.env_checker import check_env  # noqa: E402

from sim.conditions import CONTROL_PERIOD, DOF_COUPLINGS  # noqa: E402
from sim.humanoid import model  # noqa: E402
from sim.humanoid.env import HumanoidEnv  # noqa: E402
from sim.humanoid.env import HoldTarget  # noqa: E402
from sim.humanoid import gym_env  # noqa: E402
from sim.humanoid.gym_env import DEFAULT_ACTION_SECONDS, ENVS, DCOBHumanoidEnv, dof_hull  # noqa: E402

# what check_env says of physical units and an unbounded state; anything else is a failure
EXPECTED_WARNINGS = ("symmetric and normalized space", "minimum value is -infinity", "maximum value is infinity")


def test_import_sim_imports_neither_gymnasium_nor_pybullet():
    code = ("import sys, sim, sim.conditions, sim.cli; "
            "print(sorted(m for m in ('gymnasium', 'pybullet') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_one_id_per_task_and_dof_configuration_of_the_paper():
    assert ENVS == {"DCOBHumanoid-Crawl-3DoF-v0": (3, "crawl"), "DCOBHumanoid-Crawl-5DoF-v0": (5, "crawl"),
                    "DCOBHumanoid-Crawl-6DoF-v0": (6, "crawl"), "DCOBHumanoid-Crawl-7DoF-v0": (7, "crawl"),
                    "DCOBHumanoid-CrawlLying-4DoF-v0": (4, "crawl-4dof"), "DCOBHumanoid-Turn-4DoF-v0": (4, "turn")}
    for env_id in ENVS:
        assert env_id in gym.registry
    # the "module:id" form imports this module itself
    env = gym.make("sim.humanoid.gym_env:DCOBHumanoid-Turn-4DoF-v0")
    assert env.unwrapped.sim.task.name == "turn"
    env.close()


@pytest.mark.parametrize("n_dof", sorted(DOF_COUPLINGS))
def test_action_box_is_the_hull_of_the_coupled_joint_ranges(n_dof):
    low, high = dof_hull(n_dof)
    for d, group in enumerate(DOF_COUPLINGS[n_dof]):
        ends = [s * v for j, s in group for v in (model.JOINTS[j].lower, model.JOINTS[j].upper)]
        assert (low[d], high[d]) == (min(ends), max(ends))
    env = DCOBHumanoidEnv(n_dof, "crawl")
    assert env.action_space.shape == (n_dof,) and env.action_space.dtype == np.float64
    assert env.observation_space.shape == (11 + 2 * n_dof,) and env.observation_space.dtype == np.float64
    env.close()


@pytest.mark.parametrize("env_id", sorted(ENVS))
def test_passes_the_gymnasium_env_checker(env_id, monkeypatch):
    from sim.humanoid.replay import display_problem

    if display_problem():  # the checker makes the env in every render mode; "human" needs a display
        monkeypatch.setattr(DCOBHumanoidEnv, "metadata", {**DCOBHumanoidEnv.metadata, "render_modes": ["rgb_array"]})
    env = gym.make(env_id)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)  # also makes it again with render_mode="rgb_array" and renders
    unexpected = [str(w.message) for w in caught if not any(e in str(w.message) for e in EXPECTED_WARNINGS)]
    assert unexpected == []
    env.close()


def test_a_step_is_one_action_holding_the_target():
    """Same states and rewards as HumanoidEnv.run with the target held for action_seconds."""
    env = DCOBHumanoidEnv(5, "crawl", action_seconds=0.05)
    reference = HumanoidEnv("5dof-grid", "crawl")
    obs, info = env.reset(seed=7)
    assert np.array_equal(obs, reference.reset()) and info == {"t": 0.0}
    rng = np.random.default_rng(0)
    for k in range(6):
        q = rng.uniform(env.action_space.low, env.action_space.high)
        obs, reward, terminated, truncated, info = env.step(q)
        r_ref, x_ref, _, _ = reference.run(HoldTarget(q, 10))
        assert np.array_equal(obs, x_ref) and reward == r_ref
        assert not terminated and not truncated
        assert info["seconds"] == pytest.approx(0.05) and info["t"] == pytest.approx(0.05 * (k + 1))
        assert info["episode_return"] == pytest.approx(reference.episode_return)
    env.close()
    reference.close()


def test_actions_outside_the_box_are_clipped():
    env = DCOBHumanoidEnv(3, "crawl")
    env.reset()
    beyond = env.step(env.action_space.high + 1.0)
    env.reset()
    at_edge = env.step(env.action_space.high)
    assert np.array_equal(beyond[0], at_edge[0]) and beyond[1] == at_edge[1]
    env.close()


def test_reset_is_deterministic_and_takes_a_start_pose():
    env = DCOBHumanoidEnv(4, "turn")
    first, _ = env.reset(seed=1)
    env.step(env.action_space.sample())
    again, _ = env.reset(seed=2)  # the seed changes nothing: there is no randomness
    assert np.array_equal(first, again)
    standing, _ = env.reset(options={"pose": model.POSES["standing"]})
    assert standing[0] == pytest.approx(model.TORSO_HEIGHT) and not np.array_equal(standing, first)
    env.close()


def test_terminated_when_the_return_drops_below_minus_40():
    env = DCOBHumanoidEnv(5, "crawl", action_seconds=0.1)
    env.reset()
    fold = env.action_space.low  # every DoF at its lowest: it folds up and lies on its torso
    for _ in range(200):
        _, _, terminated, truncated, info = env.step(fold)
        if terminated or truncated:
            break
    assert terminated and not truncated
    assert info["episode_return"] < -40 and info["t"] < 20.0 and info["falls"] == (("torso", "head"),)
    env.close()


def test_truncated_at_20_s():
    env = DCOBHumanoidEnv(5, "crawl", action_seconds=1.0)
    env.reset()
    stand = np.zeros(5)  # the start pose: it stands still, paying only the torque cost
    steps = 0
    while True:
        _, _, terminated, truncated, info = env.step(stand)
        steps += 1
        if terminated or truncated:
            break
    assert truncated and not terminated and steps == 20
    assert info["t"] == pytest.approx(20.0) and info["episode_return"] > -40
    env.close()


def test_rgb_array_render_changes_nothing_in_the_physics():
    plain = DCOBHumanoidEnv(5, "crawl", action_seconds=0.05)
    shown = DCOBHumanoidEnv(5, "crawl", action_seconds=0.05, render_mode="rgb_array", render_size=(64, 48))
    assert plain.render() is None and shown.metadata["render_fps"] == 20
    plain.reset()
    shown.reset()
    first = shown.render()
    assert first.shape == (48, 64, 3) and first.dtype == np.uint8
    q = plain.action_space.high * 0.5
    for _ in range(4):
        a, b = plain.step(q), shown.step(q)
        assert np.array_equal(a[0], b[0]) and a[1] == b[1]
    assert not np.array_equal(first, shown.render())  # the robot moved
    plain.close()
    shown.close()


@pytest.mark.parametrize("kwargs, message", [
    ({"action_seconds": 0.007}, "whole number"),
    ({"action_seconds": 0.0}, "whole number"),
    ({"n_dof": 8}, "no 8-DoF"),
    ({"render_mode": "video"}, "render_mode"),
])
def test_bad_settings_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        DCOBHumanoidEnv(**{"n_dof": 5, "task": "crawl", **kwargs})


def test_a_typical_dcob_action_is_the_default_step():
    """0.1 s: T_F = g·‖Δq‖∞ with g in I_R = [0.05, 0.3] s/rad (Appendix C) for a few tenths of a rad."""
    assert DEFAULT_ACTION_SECONDS == 0.1 and 0.05 * 0.3 <= DEFAULT_ACTION_SECONDS <= 0.3 * 0.5
    env = gym.make("DCOBHumanoid-Crawl-5DoF-v0")
    env.reset()
    assert env.step(np.zeros(5))[4]["seconds"] == pytest.approx(0.1)
    assert env.unwrapped.periods == round(0.1 / CONTROL_PERIOD) == 20 and env.metadata["render_fps"] == 10
    env.close()


def test_the_gymnasium_1x_idiom_and_the_old_id():
    gym.register_envs(gym_env)  # a no-op that documents why the module is imported
    env = gym.make("DCOBHumanoid-CrawlLying-4DoF-v0")
    assert env.unwrapped.sim.task.name == "crawl-4dof"
    env.close()
    with pytest.warns(DeprecationWarning, match="Crawl4DoF-4DoF-v0 is now DCOBHumanoid-CrawlLying-4DoF-v0"):
        old = gym.make("DCOBHumanoid-Crawl4DoF-4DoF-v0", action_seconds=0.05)
    assert old.unwrapped.sim.task.name == "crawl-4dof" and old.unwrapped.periods == 10
    old.close()


def test_an_env_step_is_one_action_and_wrappers_count_them():
    """RecordEpisodeStatistics' l is the number of actions; their seconds add up to the simulated
    time (its t is wall-clock time, which is a different thing)."""
    env = gym.wrappers.RecordEpisodeStatistics(gym.make("DCOBHumanoid-Crawl-5DoF-v0", action_seconds=0.5))
    env.reset()
    fold, steps, seconds = env.unwrapped.action_space.low, 0, 0.0
    while True:
        _, _, terminated, truncated, info = env.step(fold)
        steps, seconds = steps + 1, seconds + info["seconds"]
        if terminated or truncated:
            break
    assert info["episode"]["l"] == steps and seconds == pytest.approx(info["t"])
    assert steps == math.ceil(info["t"] / 0.5 - 1e-9) and info["seconds"] <= 0.5  # the last may end early
    env.close()


def test_normalized_actions_map_onto_the_hull():
    plain, unit = DCOBHumanoidEnv(5, "crawl"), DCOBHumanoidEnv(5, "crawl", normalize_actions=True)
    low, high = dof_hull(5)
    assert np.array_equal(unit.action_space.low, -np.ones(5)) and np.array_equal(unit.action_space.high, np.ones(5))
    np.testing.assert_array_equal(unit.target(-np.ones(5)), low)
    np.testing.assert_array_equal(unit.target(np.ones(5)), high)
    np.testing.assert_allclose(unit.target(np.zeros(5)), (low + high) / 2, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(unit.target(np.full(5, 3.0)), high)  # clipped first
    a = np.linspace(-0.8, 0.6, 5)
    plain.reset()
    unit.reset()
    for _ in range(3):  # the same physics as the unnormalised env given the mapped target
        x_plain, r_plain, *_ = plain.step(0.5 * ((1 - a) * low + (1 + a) * high))
        x_unit, r_unit, *_ = unit.step(a)
        assert np.array_equal(x_plain, x_unit) and r_plain == r_unit
    plain.close()
    unit.close()


def test_observations_bound_the_quaternion_only():
    env = DCOBHumanoidEnv(5, "crawl")
    space = env.observation_space
    assert np.array_equal(space.low[1:5], -np.ones(4)) and np.array_equal(space.high[1:5], np.ones(4))
    assert np.isinf(np.delete(space.high, range(1, 5))).all() and np.isinf(np.delete(space.low, range(1, 5))).all()
    obs, _ = env.reset()
    assert np.linalg.norm(obs[1:5]) == pytest.approx(1.0) and space.contains(obs)
    env.close()


def test_human_render_mode_needs_a_display(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    assert "human" in DCOBHumanoidEnv.metadata["render_modes"]
    with pytest.raises(ValueError, match=r"render_mode 'human' needs a display \(\$DISPLAY is not set\); "
                                         "use render_mode='rgb_array'"):
        DCOBHumanoidEnv(5, "crawl", render_mode="human")
