"""The humanoid's random motion for the dynamics-based allocation (Sect. 6.3, eq. 7): the
samples {x, ũ, v} have the shapes of the 5-DoF state of eq. 8, are finite, repeat per seed,
and v is the next period's velocity; a small EM on them gives a BF file that the offline
tools and the 5dof-dyn condition read."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from offline.cli import main as offline_main
from onboard.bfset import BFSet
from sim import conditions
from sim.conditions import CONTROL_PERIOD, joint_state_indices, velocity_state_indices
from sim.humanoid.model import TORQUE_LIMIT
from sim.humanoid.motion import dof_ranges, humanoid_random_motion
from sim.humanoid.world import PhysicsConfig

EPISODE = 100  # samples per episode at episode_time 0.5 s


@pytest.fixture(scope="module")
def data():
    return humanoid_random_motion(4 * EPISODE, seed=3, episode_time=EPISODE * CONTROL_PERIOD,
                                  starts=("standing", "lying"))


def test_samples_have_the_shapes_of_the_5dof_state_and_are_finite(data):
    assert data.x.shape == (4 * EPISODE, 21) and data.u.shape == (4 * EPISODE, 5) and data.v.shape == (4 * EPISODE, 11)
    assert all(np.isfinite(a).all() for a in (data.x, data.u, data.v))
    assert np.abs(data.u).max() <= TORQUE_LIMIT + 1e-9  # ũ: the DoF torques the servos applied
    assert data.source["episodes"] == 4 and data.source["condition"] == "5dof-dyn"
    assert data.source["physics"]["dt"] == PhysicsConfig().dt  # the motion depends on the step it was made at


def test_the_shipped_dyn_bf_set_was_allocated_at_the_present_physics_step():
    source = conditions.condition("5dof-dyn").bfset().provenance["data"]
    assert source["physics"] == dataclasses.asdict(PhysicsConfig())


def test_dof_ranges_keep_every_coupled_joint_in_its_range():
    low, high = dof_ranges(5)
    # SPEC §3: {J1, J4} [−.5π, .99π], {J3, J6} and {J8, J13} [−.5π, .5π], {J9, J14} [−.78π, π/18], {J10, J15} [−π, π]
    assert low == pytest.approx(np.pi * np.array([-0.5, -0.5, -0.5, -0.78, -1.0]), abs=1e-9)
    assert high == pytest.approx(np.pi * np.array([0.99, 0.5, 0.5, 1 / 18, 1.0]), abs=1e-9)


def test_the_same_seed_gives_the_same_data():
    a = humanoid_random_motion(150, seed=5, episode_time=0.4)
    b = humanoid_random_motion(150, seed=5, episode_time=0.4)
    c = humanoid_random_motion(150, seed=6, episode_time=0.4)
    assert a.digest() == b.digest() != c.digest()
    targets = humanoid_random_motion(150, seed=5, episode_time=0.4, command="target")
    assert np.array_equal(targets.x, a.x)  # the same motion, recorded with the targets as ũ
    low, high = dof_ranges(5)
    assert (targets.u >= low).all() and (targets.u <= high).all()


def test_v_is_the_velocity_one_period_later_and_matches_finite_differences(data):
    within = np.ones(len(data) - 1, dtype=bool)
    within[EPISODE - 1::EPISODE] = False  # the next sample starts a new episode
    vel = list(velocity_state_indices(5))
    assert np.array_equal(data.v[:-1][within], data.x[1:][within][:, vel])
    # positions (c0z, q) advance by about v·Δt: over one 5 ms period the velocity changes
    # little except at impacts and joint stops, hence the median
    pos = [0, *joint_state_indices(5)]  # c0z, q
    rates = [2, 6, 7, 8, 9, 10]  # ċ0z, q̇ in v
    diff = (data.x[1:, pos] - data.x[:-1, pos])[within] / CONTROL_PERIOD
    error = np.abs(diff - data.v[:-1][within][:, rates])
    assert np.abs(diff).mean() > 0.1 and np.median(error) < 0.01 * np.abs(diff).mean()


def test_bad_arguments_are_refused():
    for kwargs in ({"command": "voltage"}, {"hold": (0.5, 0.1)}, {"starts": ("sitting",)}, {"starts": ()}):
        with pytest.raises(ValueError):
            humanoid_random_motion(10, **kwargs)


def test_small_em_on_humanoid_motion_gives_a_bf_file_for_5dof_dyn(tmp_path, capsys):
    out = tmp_path / "dyn.msgpack"
    assert offline_main(["alloc", "em", "--humanoid", "5dof-dyn", "--samples", "1500", "--units", "6",
                         "--max-iter", "8", "-o", str(out)]) == 0
    assert "6 units at the start" in capsys.readouterr().out
    assert offline_main(["info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["dim"] == info["state_dim"] == 21
    bfset = BFSet.load(out)
    cond = conditions.condition("5dof-dyn")
    bfset.check_state_space(cond.state_dim, conditions.state_names(5))
    p = bfset.provenance
    assert p["initial_units"] == 6 and p["n_samples"] == 1500 and p["command_dim"] == 5 and p["output_dim"] == 11
    assert p["data"]["robot"] == "humanoid" and p["data"]["command"] == "torque"
    row = conditions.table2({"5dof-dyn": bfset}, names=["5dof-dyn"])["5dof-dyn"]
    assert row["bfs"] == bfset.n_units and row["dcob"] == 3 * bfset.n_units
