"""firmware-tools ir-calibrate: the fit, the checks, and a calibration of the virtual AX-S1 on a pty."""
from __future__ import annotations

import io
import json
import re
import time

import numpy as np
import pytest

from firmware_tools import descfile
from firmware_tools.ircal import check, fit_inverse, fit_quality, measure, parse_distances
from firmware_tools.link import DeviceError, Refused, UsageError
from onboard.robot.description import description_data, load_description
from sim.bioloid.actuators import ir_value
from sim.bioloid.console import _apply
from sim.bioloid.robots import IR_CALIBRATION

A, B = IR_CALIBRATION["a"], IR_CALIBRATION["b"]  # the virtual sensor's curve, d [dm] = a/(b + raw)
READS = ("--samples", "40", "--interval", "0.02", "--latency-ms", "50")


@pytest.mark.parametrize("a,b", [(A, B), (283.4, 28.4), (50.0, 0.5)])
def test_fit_recovers_a_noise_free_curve(a, b):
    d = np.array([0.8, 1.0, 1.5, 2.0, 3.0, 4.0])
    a_fit, b_fit = fit_inverse(a / d - b, d)
    assert a_fit == pytest.approx(a, rel=1e-6) and b_fit == pytest.approx(b, rel=1e-6)
    assert fit_quality(d, a_fit / (b_fit + a / d - b)) == pytest.approx((0.0, 1.0), abs=1e-9)


def point(cm, mean, lo=None, hi=None):
    return {"distance_cm": cm, "raw_mean": mean, "raw_min": lo if lo is not None else int(mean) - 2,
            "raw_max": hi if hi is not None else int(mean) + 2}


def test_check_refuses_saturation_no_reflection_and_non_monotone_readings():
    check([point(10, 115), point(20, 46), point(30, 23)])
    with pytest.raises(Refused, match="saturates at 5 cm"):
        check([point(5, 250, hi=255), point(20, 46), point(30, 23)])
    with pytest.raises(Refused, match="no reflection at 60 cm"):
        check([point(10, 115), point(20, 46), point(60, 1, lo=0)])
    with pytest.raises(Refused, match="does not fall with distance: 20 cm read 46.0 but 30 cm read 47.0"):
        check([point(30, 47), point(10, 115), point(20, 46)])  # the order typed does not matter


def test_measure_retries_a_lost_reply_once():
    class LossyLink:
        reads = 0

        def read(self, dxl_id, name):
            self.reads += 1
            if self.reads in (2, 5, 6):
                raise DeviceError("no valid reply")
            return 40 + self.reads

    m = measure(LossyLink(), 100, 3, 0.0)  # reads 41, (lost) 43, 44
    assert (m["raw_min"], m["raw_max"], m["samples"]) == (41, 44, 3) and m["raw_mean"] == pytest.approx(128 / 3, abs=1e-3)
    with pytest.raises(DeviceError):  # the 5th and 6th reads: lost twice in a row
        measure(LossyLink(), 100, 4, 0.0)


def test_parse_distances():
    assert parse_distances("10, 15,20") == [10.0, 15.0, 20.0]
    for bad in ("10,20", "10,10,20", "10,x,20", "0,10,20", ""):
        with pytest.raises(UsageError):
            parse_distances(bad)


def settle(vb):
    """Wait for a few updates of the virtual AX-S1 (every 10 ms of simulated time)."""
    t = vb.world.sim_time
    while vb.world.sim_time < t + 0.05:
        time.sleep(0.01)


def ir_mean(vb, n=30):
    settle(vb)
    values = []
    for _ in range(n):
        time.sleep(0.015)
        values.append(vb.world.tables[100].value("ir_center"))
    return float(np.mean(values))


def stand(vb):
    """Torque on and wait until the sensor is still: a limp robot sinks, and its sensor with it,
    so a wall placed in front of a sinking sensor ends up nearer than asked."""
    for dxl_id in vb.world.robot.servo_ids:
        vb.world.tables[dxl_id].set_value("torque_enable", 1)
    x, deadline = vb.world.sensor_pose()[0][0], vb.world.sim_time + 5.0
    while vb.world.sim_time < deadline:
        t = vb.world.sim_time
        while vb.world.sim_time < t + 0.2:
            time.sleep(0.01)
        previous, x = x, vb.world.sensor_pose()[0][0]
        if abs(x - previous) < 5e-4:
            return
    raise AssertionError("the virtual robot did not come to rest within 5 s of simulated time")


def place(vb, cm):
    """Put the virtual robot ``cm`` from the wall, as a user would before pressing Enter."""
    vb.world.set_wall_distance(cm / 100)
    settle(vb)


def test_sim_console_place_moves_the_wall(vb):
    stand(vb)
    assert _apply(vb, "place 0.2") == "wall distance 0.200 m"
    assert vb.world.distance_to_wall() == pytest.approx(0.2, abs=1e-3)
    assert ir_mean(vb) == pytest.approx(ir_value(0.2), abs=2)
    _apply(vb, "place 0.1")
    assert ir_mean(vb) == pytest.approx(ir_value(0.1), abs=2)
    with pytest.raises(ValueError, match="distance from the AX-S1 to the wall"):
        _apply(vb, "place -1")


def calibrate(vb, session):
    """Answer each 'place … N cm' prompt by placing the virtual robot there; the exit code."""
    while match := session.expect(r"place the AX-S1's face ([\d.]+) cm", or_end=True):
        place(vb, float(match.group(1)))
        session.send("\n")
    return session.wait()


def test_calibration_recovers_the_virtual_sensor_curve(vb, spawn, tmp_path):
    out = tmp_path / "my_spider.toml"
    stand(vb)
    s = spawn("ir-calibrate", "--distances", "8,10,15,20,25,30,40", *READS, "--out", str(out))
    assert calibrate(vb, s) == 0, s.text
    cal = load_description(out).ir_calibration
    # 7 distances × 40 reads of σ = 2 noise: a within 5 %, b within 10 % (both ≈ 3× the 99th
    # percentile of the estimator's error, simulated), and the curve within 3 % of each distance
    assert cal.model == "inverse" and cal.unit == "dm"
    assert cal.a == pytest.approx(A, rel=0.05) and cal.b == pytest.approx(B, rel=0.10)
    for cm in (8, 10, 15, 20, 25, 30, 40):
        assert cal.distance(ir_value(cm / 100)) == pytest.approx(cm / 10, rel=0.03)
    fit = re.search(r"fit: d \[dm\] = [\d.]+/\([\d.]+ \+ raw\) +RMS ([\d.]+) dm .*R² ([\d.]+)", s.text)
    assert fit and float(fit.group(1)) < 0.05 and float(fit.group(2)) > 0.99, s.text
    assert f"written {out}" in s.text
    mine, shipped = load_description(out), load_description("king-spider")
    assert mine.servos == shipped.servos and mine.sensed_ids == shipped.sensed_ids  # nothing else changed


def test_dry_run_json_asks_for_the_distances(vb, spawn, tmp_path):
    stand(vb)
    stdout = tmp_path / "out.json"
    s = spawn("ir-calibrate", "--dry-run", "--json", "--samples", "10", "--latency-ms", "50", stdout=stdout)
    s.answer(r"distances from the AX-S1's face to the wall, in cm", "12, 20,30")
    assert calibrate(vb, s) == 0, s.text
    result = json.loads(stdout.read_text())
    assert [p["distance_cm"] for p in result["points"]] == [12, 20, 30] and result["written"] is None
    assert all(abs(p["residual_cm"]) < 1.5 for p in result["points"]) and result["r2"] > 0.99
    assert result["ir_calibration"]["unit"] == "dm" and list(tmp_path.iterdir()) == [stdout]


def test_saturation_is_refused_and_nothing_written(vb, spawn, tmp_path):
    stand(vb)
    s = spawn("ir-calibrate", "--distances", "3,10,20", "--samples", "5", "--latency-ms", "50",
              "--out", str(tmp_path / "x.toml"))
    assert calibrate(vb, s) == 1, s.text
    assert "refused: the IR saturates at 3 cm" in s.text and list(tmp_path.iterdir()) == []


def test_bad_input_and_devices(cli, spawn, monkeypatch, tmp_path):
    monkeypatch.setattr("sys.stdin", io.StringIO(""))
    code, _, err = cli("ir-calibrate", "--distances", "10,20,30")
    assert code == 2 and err.count("\n") == 1 and "not a terminal" in err
    code, _, err = cli("ir-calibrate", "--distances", "10,20")
    assert code == 2 and err.count("\n") == 1 and "at least three" in err
    s = spawn("ir-calibrate", "--port", str(tmp_path / "ttyNOPE"), "--distances", "10,20,30", "--dry-run")
    assert s.wait() == 3 and "no such port" in s.text
    data, _ = description_data("king-spider")  # ID 18 (a knee held at 0) made the "sensor"
    data = dict(data, ir_sensor_id=18, servos=[e for e in data["servos"] if e["id"] != 18])
    descfile.save(data, tmp_path / "mine.toml", ())
    s = spawn("ir-calibrate", "--robot", str(tmp_path / "mine.toml"), "--distances", "10,20,30", "--dry-run")
    assert s.wait() == 2 and "ID 18 (ir_sensor_id of" in s.text and "is a AX-12, not an AX-S1" in s.text
