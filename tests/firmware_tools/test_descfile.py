"""The description writer: what it writes reads back the same, and it never writes where it must not."""
from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_tools import descfile
from firmware_tools.link import UsageError
from onboard.robot.description import SHIPPED, description_data, load_description


def same_description(a, b) -> bool:
    return (a.name, a.control_period, a.ir_sensor_id, a.reward_gain, a.intervals, a.dof_names, a.sensed_ids,
            a.ir_calibration, a.servos) == (b.name, b.control_period, b.ir_sensor_id, b.reward_gain, b.intervals,
                                            b.dof_names, b.sensed_ids, b.ir_calibration, b.servos) \
        and np.array_equal(a.initial_dof, b.initial_dof)


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_shipped_descriptions_round_trip(name, tmp_path):
    data, _ = description_data(name)
    text = descfile.dumps(data, ("a header", "of two lines"))
    assert text.startswith("# a header\n# of two lines\n") and "[ir_calibration]" in text
    assert tomllib.loads(text) == data
    path = tmp_path / "mine.toml"
    descfile.save(data, path, ("header",))
    assert same_description(load_description(path), load_description(name))
    assert oct(path.stat().st_mode & 0o777) == "0o644"


scalars = (st.integers(-2**63, 2**63 - 1) | st.floats(allow_nan=False, allow_infinity=False) | st.booleans()
           | st.text(max_size=12))
keys = st.text(max_size=8)
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=4)
                      | st.dictionaries(keys, inner, max_size=3), max_leaves=10)


@settings(max_examples=200, deadline=None)
@given(st.dictionaries(keys, values | st.lists(st.dictionaries(keys, scalars, max_size=4), min_size=1, max_size=3),
                       max_size=6))
def test_dumps_reads_back_as_the_same_data(data):
    assert tomllib.loads(descfile.dumps(data)) == data


def test_dumps_writes_numpy_floats_as_numbers():
    assert tomllib.loads(descfile.dumps({"a": np.float64(0.1), "b": [np.float64(-2.5)]})) == {"a": 0.1, "b": [-2.5]}


def test_dumps_refuses_what_toml_cannot_hold():
    with pytest.raises(UsageError, match="finite"):
        descfile.dumps({"a": math.inf})
    with pytest.raises(UsageError, match="cannot write a"):
        descfile.dumps({"a": object()})


def test_target_path_rules(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert descfile.target_path("king-spider", None).name == "king_spider.toml"  # a copy here
    assert descfile.target_path("dinosaur", "d.toml").name == "d.toml"
    (tmp_path / "king_spider.toml").write_text("")
    with pytest.raises(UsageError, match="--robot king_spider.toml to update it"):
        descfile.target_path("king-spider", None)  # would replace an earlier copy with the shipped one
    mine = tmp_path / "mine.toml"
    mine.write_text("")
    assert descfile.target_path(str(mine), None) == mine  # the user's own file: in place
    assert descfile.target_path(str(mine), str(mine)) == mine
    with pytest.raises(UsageError, match="not the description being edited"):
        descfile.target_path(str(mine), "king_spider.toml")
    packaged = descfile.PACKAGE_DIR / "king_spider.toml"
    for robot, out in ((str(packaged), None), ("king-spider", str(packaged)),
                       ("king-spider", str(packaged.parent / "x.toml"))):
        with pytest.raises(UsageError, match="packaged description"):
            descfile.target_path(robot, out)
    with pytest.raises(UsageError, match="does not exist"):
        descfile.target_path("king-spider", str(tmp_path / "no" / "dir.toml"))


def test_save_validates_and_writes_nothing_invalid(tmp_path):
    data, _ = description_data("king-spider")
    path = tmp_path / "bad.toml"
    broken = dict(data, ir_calibration=dict(data["ir_calibration"], b=-1.0))
    with pytest.raises(UsageError, match="not written.*a and b must be > 0"):
        descfile.save(broken, path, ())
    assert list(tmp_path.iterdir()) == []  # neither the file nor a temporary one


def test_an_edit_keeps_the_users_comments_and_replaces_only_the_header(tmp_path):
    mine = tmp_path / "mine.toml"
    original = descfile._original_text("king-spider").replace(
        'name = "king-spider"', 'name = "king-spider"   # my spider, the one with the bent leg')
    mine.write_text(original)
    data, _ = description_data(mine)
    data["ir_calibration"]["a"] = 1.2345
    data["servos"][3]["min_deg"] = -80
    descfile.save(data, mine, ("first write",), edited=str(mine))
    text = mine.read_text()
    assert text.startswith("# firmware-tools: first write\n") and tomllib.loads(text) == data
    assert "# my spider, the one with the bent leg" in text and "# Working ID layout (SPEC §4)" in text
    changed = [line for line in text.splitlines()[1:] if line not in original.splitlines()]
    assert len(changed) == 2 and any("min_deg = -80" in line for line in changed), changed
    data["reward_gain"] = 2.0
    descfile.save(data, mine, ("second write",), edited=str(mine))
    again = mine.read_text()
    assert again.count("# firmware-tools:") == 1 and again.startswith("# firmware-tools: second write\n")
    assert "# my spider" in again and tomllib.loads(again)["reward_gain"] == 2.0


def test_a_copy_of_a_shipped_description_keeps_its_comments(tmp_path):
    data, _ = description_data("dinosaur")
    descfile.save(data, tmp_path / "dino.toml", ("copied",), edited="dinosaur")
    text = (tmp_path / "dino.toml").read_text()
    shipped = descfile._original_text("dinosaur")
    assert text == "# firmware-tools: copied\n" + shipped and same_description(load_description(tmp_path / "dino.toml"),
                                                                                 load_description("dinosaur"))


def test_an_edit_tomlkit_cannot_place_is_written_plainly_and_says_so(tmp_path):
    data, _ = description_data("king-spider")
    assert descfile.edit_text("this is = = not toml", data, ("h",)) is None
    mine = tmp_path / "mine.toml"
    mine.write_text("this is = = not toml")  # unreadable as a text to edit: the table is written whole
    descfile.save(data, mine, ("h",), edited=str(mine))
    text = mine.read_text()
    assert text.startswith("# firmware-tools: h\n# firmware-tools: the original's comments could not be kept\n")
    assert tomllib.loads(text) == data
