"""Robot description files: the shipped King Spider and Dinosaur match SPEC §4, and bad
files are refused with a message naming the file and entry."""
from __future__ import annotations

import math
import tomllib
from importlib import resources

import numpy as np
import pytest

from onboard.robot import ax
from onboard.robot.description import DescriptionError, load_description, parse_description

KING_SPIDER_COUPLING = {1: (0, 1), 2: (0, -1), 3: (1, 1), 4: (1, -1), 5: (1, 1), 6: (1, -1), 7: (2, 1), 8: (2, -1),
                        9: (3, 1), 10: (3, -1), 11: (3, 1), 12: (3, -1), 15: (4, 1), 16: (4, -1)}
KS_MAX_DEG = (-20, 45, 90, 90, 90, 80, 45, 45, 90, 90, 90, 80, 45, 0, 90, 90, 90, 80)
KS_MIN_DEG = (-45, 20, -90, -90, -80, -90, -45, -45, -90, -90, -80, -90, 0, -45, -90, -90, -80, -90)


def test_king_spider_matches_spec():
    d = load_description("king-spider")
    assert d.servo_ids == tuple(range(1, 19)) and d.ir_sensor_id == 100
    assert d.sensed_ids == (1, 3, 7, 9, 15) and d.intervals == (0.5,) and d.control_period == 0.1
    for s in d.servos:
        expected = KING_SPIDER_COUPLING.get(s.id)
        assert (s.dof, s.gain) == (expected if expected else (None, 0.0)), s.id
        assert math.degrees(s.min_rad) == pytest.approx(KS_MIN_DEG[s.id - 1])
        assert math.degrees(s.max_rad) == pytest.approx(KS_MAX_DEG[s.id - 1])
    angles = np.degrees(d.servo_angles(d.initial_dof))
    assert angles[0] == pytest.approx(-20) and angles[1] == pytest.approx(20)  # q1 = −q2 = −π/9
    assert np.allclose(angles[2:], 0)
    assert d.ir_calibration.distance(255) == pytest.approx(1.0) and d.ir_calibration.distance(0) > 9.9


def test_dinosaur_matches_spec():
    d = load_description("dinosaur")
    assert d.servo_ids == tuple(range(1, 16)) and d.sensed_ids == (3, 5, 7, 9, 11)
    assert d.reward_gain == 5.0 and d.intervals == (1.2,)
    by_id = {s.id: s for s in d.servos}
    assert (by_id[15].dof, by_id[15].gain) == (0, 3.0) and (by_id[14].dof, by_id[14].gain) == (1, 1.0)
    assert by_id[13].dof is None and (by_id[2].dof, by_id[2].gain) == (2, 1.0)
    assert d.operator_reports_falls and load_description("king-spider").operator_reports_falls  # its fall: a turn-over


def test_observe_inverts_the_coupling_for_sensed_servos():
    d = load_description("king-spider")
    dof = np.array([-0.5, 0.3, -0.2, 0.4, 0.1])
    angles = dict(zip(d.servo_ids, d.servo_angles(dof)))
    assert np.allclose(d.observe([angles[i] for i in d.sensed_ids]), dof)


def test_commands_are_clamped_to_the_limits():
    d = load_description("king-spider")
    angles = d.servo_angles(np.full(5, 10.0))
    assert (angles <= d.max_rad + 1e-12).all() and (angles >= d.min_rad - 1e-12).all()


def _ks_data():
    return tomllib.loads(resources.files("onboard.robot").joinpath("king_spider.toml").read_text())


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d.pop("servos"), "missing 'servos'"),
    (lambda d: d["servos"].append(dict(d["servos"][0])), "appears twice"),
    (lambda d: d["servos"][2].update(dof=7), "dof must be an index"),
    (lambda d: d["servos"][2].update(min_deg=-170), "−150 ≤ min_deg"),
    (lambda d: d["servos"][0].update(min_deg=-10, max_deg=10), "initial pose puts servo 1"),
    (lambda d: d.update(sensed_ids=[1, 3, 7, 9]), "one sensed servo per DoF"),
    (lambda d: d.update(sensed_ids=[1, 3, 7, 9, 13]), "must be coupled to DoF 4"),
    (lambda d: d.update(control_period=0), "control_period"),
    (lambda d: d.update(ir_sensor_id=3), "also a servo ID"),
    (lambda d: d["ir_calibration"].update(model="table"), "ir_calibration.model"),
    (lambda d: d["servos"][0].update(id="one"), "'id' must be int"),
    (lambda d: d.update(operator_reports_falls="yes"), "operator_reports_falls must be true or false"),
])
def test_bad_descriptions_name_the_entry(mutate, message):
    data = _ks_data()
    mutate(data)
    with pytest.raises(DescriptionError, match=message) as exc:
        parse_description(data, "my_robot.toml")
    assert "my_robot.toml" in str(exc.value)


def test_files_load_and_errors_name_them(tmp_path):
    path = tmp_path / "robot.toml"
    path.write_text(resources.files("onboard.robot").joinpath("king_spider.toml").read_text())
    assert load_description(path).name == "king-spider"
    path.write_text("name = \"x\"\nservos = [")
    with pytest.raises(DescriptionError, match="not valid TOML") as exc:
        load_description(path)
    assert str(path) in str(exc.value)
    with pytest.raises(DescriptionError, match="no such robot description"):
        load_description(tmp_path / "missing.toml")


def test_position_conversion_round_trip():
    assert ax.rad_to_raw(0.0) == 512
    assert ax.raw_to_rad(1023) == pytest.approx(511 * 0.0051133)
    raw = np.arange(0, 1024)
    assert np.array_equal(ax.rad_to_raw(ax.raw_to_rad(raw)), raw)
    assert ax.rad_to_raw(10.0) == 1023 and ax.rad_to_raw(-10.0) == 0


def test_speed_and_load_direction_bit_and_error_names():
    assert ax.signed_magnitude(0x400 | 100) == -100 and ax.signed_magnitude(100) == 100
    assert ax.describe_error(4 | 32) == "overheating, overload" and ax.describe_error(0) == ""
    assert ax.baud_rate_bps(1) == 1_000_000 and ax.baud_rate_bps(34) == pytest.approx(57142.86, rel=1e-4)
