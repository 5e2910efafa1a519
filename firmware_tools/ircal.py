"""``firmware-tools ir-calibrate``: the AX-S1 centre-IR distance curve of your robot and wall.

The AX-S1 has no published distance curve, so it is calibrated per surface (SPEC §4):

1. for each distance (``--distances`` in cm from the AX-S1's face to the wall; asked for when not
   given), place the robot facing the wall squarely at that distance and press Enter;
2. the tool averages ``--samples`` reads of ``ir_center`` (address 27, the reading onboard's
   runtime turns into distance), ``--interval`` s apart;
3. it checks the readings: a sample at 255 is saturated (too close: the AX-S1 saturates within
   ≈5 cm), a sample at 0 saw no reflection (too far for this surface), and the mean must fall
   strictly as the distance grows. A failed check refuses the calibration (exit 1) and names
   the distance to change;
4. it fits onboard's model ``inverse``, d = a/(b + raw), by least squares on the distance (for
   a given b the best a is linear, so only b is searched: a log grid over 1e-3..1e4 refined by
   golden section). With a, b > 0 the curve falls monotonically for every raw ≥ 0;
5. it reports a, b, the RMS error and R² over the distances, each point's residual, and the
   RMS error of the description's previous curve on the same points;
6. it saves the curve as the ``[ir_calibration]`` table of a user description, which
   ``onboard run --robot FILE`` loads (``--out``; by default the ``--robot`` file itself if it
   is yours, else a copy in the current directory; never a packaged file); ``--dry-run``
   writes nothing.

Unit: distances are typed in cm; the curve is stored in the unit of the description's
``[ir_calibration]`` (dm in the shipped ones, which keeps the crawl reward at the paper's scale,
SPEC §4), and the report states it. Standard input must be a terminal. The servos are not
touched.
"""
from __future__ import annotations

import argparse
import math
import time
from datetime import datetime, timezone

import numpy as np

from firmware_tools import descfile
from firmware_tools import fields as F
from firmware_tools.common import Out, open_link, require_terminal
from firmware_tools.link import DeviceError, Link, Refused, UsageError
from onboard.robot.description import parse_description

CM_PER_UNIT = {"mm": 0.1, "cm": 1.0, "dm": 10.0, "m": 100.0}
SUGGESTED_CM = "10,15,20,30,40"
RAW_MAX = 255
POOR_R2 = 0.98
_B_GRID = np.geomspace(1e-3, 1e4, 400)
_GOLDEN = (math.sqrt(5) - 1) / 2


def parse_distances(text: str) -> list[float]:
    """'10,15,20' (cm) → [10.0, 15.0, 20.0]: at least three distinct positive distances."""
    try:
        distances = [float(x) for x in text.replace(" ", "").split(",") if x]
    except ValueError:
        raise UsageError(f"distances {text!r}: expected numbers in cm separated by commas, e.g. {SUGGESTED_CM}") from None
    if len(set(distances)) < 3 or min(distances) <= 0 or len(set(distances)) != len(distances):
        raise UsageError(f"distances {text!r}: give at least three different positive distances in cm, each once "
                         f"(two numbers a and b need a third point to show the fit), e.g. {SUGGESTED_CM}")
    return distances


def measure(link: Link, sensor_id: int, samples: int, interval: float) -> dict:
    """``samples`` reads of the centre IR, ``interval`` s apart: mean, spread and the limit hits."""
    values = []
    for k in range(samples):
        if k:
            time.sleep(interval)
        try:
            values.append(link.read(sensor_id, "ir_center"))
        except DeviceError:  # one retry: a reply lost to noise should not cost the whole calibration
            values.append(link.read(sensor_id, "ir_center"))
    v = np.array(values, dtype=np.float64)
    return {"raw_mean": round(float(v.mean()), 3), "raw_std": round(float(v.std()), 3), "raw_min": int(v.min()),
            "raw_max": int(v.max()), "samples": samples}


def check(points: list[dict]) -> None:
    """Refused unless no sample hit a limit of 0..255 and the mean falls strictly with distance."""
    for p in points:
        if p["raw_max"] >= RAW_MAX:
            raise Refused(f"refused: the IR saturates at {p['distance_cm']:g} cm (readings at {RAW_MAX}): too close "
                          "for the AX-S1; replace that distance with a larger one")
        if p["raw_min"] <= 0:
            raise Refused(f"refused: no reflection at {p['distance_cm']:g} cm (readings at 0): too far for this "
                          "surface; replace that distance with a smaller one")
    ordered = sorted(points, key=lambda p: p["distance_cm"])
    for near, far in zip(ordered, ordered[1:]):
        if not far["raw_mean"] < near["raw_mean"]:
            raise Refused(f"refused: the IR does not fall with distance: {near['distance_cm']:g} cm read "
                          f"{near['raw_mean']:.1f} but {far['distance_cm']:g} cm read {far['raw_mean']:.1f}; check "
                          "that the sensor faces the wall squarely at each distance and nothing else is in view")


def fit_inverse(raw: np.ndarray, distance: np.ndarray) -> tuple[float, float]:
    """Least-squares a, b > 0 of distance = a/(b + raw) (see the module docstring)."""
    raw, distance = np.asarray(raw, dtype=np.float64), np.asarray(distance, dtype=np.float64)

    def best_a(b: float) -> float:
        g = 1.0 / (b + raw)
        return float(g @ distance / (g @ g))

    def sse(b: float) -> float:
        return float(((distance - best_a(b) / (b + raw)) ** 2).sum())

    k = int(np.argmin([sse(b) for b in _B_GRID]))
    lo, hi = _B_GRID[max(k - 1, 0)], _B_GRID[min(k + 1, len(_B_GRID) - 1)]
    for _ in range(100):
        left, right = hi - _GOLDEN * (hi - lo), lo + _GOLDEN * (hi - lo)
        if sse(left) < sse(right):
            hi = right
        else:
            lo = left
    b = float(lo + hi) / 2
    return best_a(b), b


def fit_quality(distance: np.ndarray, fitted: np.ndarray) -> tuple[float, float]:
    """(RMS error, R²) of ``fitted`` against ``distance``."""
    residual = distance - fitted
    rms = float(np.sqrt(np.mean(residual ** 2)))
    r2 = float(1 - (residual ** 2).sum() / ((distance - distance.mean()) ** 2).sum())
    return rms, r2


def cmd_ir_calibrate(args, out: Out) -> int:
    if not 1 <= args.samples <= 1000:
        raise UsageError(f"--samples {args.samples} is out of range 1..1000")
    if not 0 <= args.interval <= 1:
        raise UsageError(f"--interval {args.interval:g} s is out of range 0..1")
    distances = parse_distances(args.distances) if args.distances else None
    data, source = descfile.read_data(args.robot)
    robot = parse_description(data, source)
    unit = robot.ir_calibration.unit
    if unit not in CM_PER_UNIT:
        raise UsageError(f"{source}: [ir_calibration] unit {unit!r} is not one of {', '.join(CM_PER_UNIT)}")
    target = None if args.dry_run else descfile.target_path(args.robot, args.out)
    require_terminal("ir-calibrate", "waits for Enter at each distance", "")
    sensor = robot.ir_sensor_id
    with open_link(args) as link:
        model = link.require(sensor)
        if model != F.AXS1_MODEL:
            raise UsageError(f"ID {sensor} (ir_sensor_id of {source}) is a {F.MODEL_NAMES.get(model, model)}, not an "
                             "AX-S1; fix ir_sensor_id or find the sensor with `firmware-tools scan`")
        out.tell(f"ir-calibrate: AX-S1 ID {sensor} on {link.where}; {args.samples} reads per distance")
        if distances is None:
            distances = parse_distances(out.prompt(f"distances from the AX-S1's face to the wall, in cm, "
                                                   f"comma-separated [{SUGGESTED_CM}]: ") or SUGGESTED_CM)
        points = []
        for k, d in enumerate(distances, 1):
            answer = out.prompt(f"[{k}/{len(distances)}] place the AX-S1's face {d:g} cm from the wall, facing it "
                                "squarely; press Enter to measure (q = stop) ")
            if answer.lower() == "q":
                raise Refused("stopped: nothing written")
            point = {"distance_cm": d} | measure(link, sensor, args.samples, args.interval)
            points.append(point)
            out.tell(f"  {d:g} cm: raw {point['raw_mean']:.1f} ± {point['raw_std']:.1f} "
                     f"(min {point['raw_min']}, max {point['raw_max']})")
    check(points)
    raw = np.array([p["raw_mean"] for p in points])
    dist = np.array([p["distance_cm"] for p in points]) / CM_PER_UNIT[unit]
    a, b = fit_inverse(raw, dist)
    fitted = a / (b + raw)
    rms, r2 = fit_quality(dist, fitted)
    old = robot.ir_calibration
    old_rms, _ = fit_quality(dist, old.a / (old.b + raw))
    for p, f in zip(points, fitted):
        p["fitted_cm"] = round(float(f) * CM_PER_UNIT[unit], 2)
        p["residual_cm"] = round(p["fitted_cm"] - p["distance_cm"], 2)
    calibration = {"model": "inverse", "a": round(a, 4), "b": round(b, 4), "unit": unit}
    result = {"robot": robot.name, "source": source, "sensor_id": sensor, "points": points,
              "ir_calibration": calibration, "rms": round(rms, 4), "rms_cm": round(rms * CM_PER_UNIT[unit], 2),
              "r2": round(r2, 5), "previous": {"a": old.a, "b": old.b, "rms": round(old_rms, 4)},
              "written": None}
    if not args.dry_run:
        stamp = datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
        header = (f"Robot description written by `firmware-tools ir-calibrate` on {stamp} from: {source}.",
                  f"[ir_calibration] fitted to {len(points)} distances, {min(distances):g}..{max(distances):g} cm, "
                  f"RMS {rms:.3g} {unit}, R² {r2:.4f}.")
        descfile.save(dict(data, ir_calibration=dict(data["ir_calibration"], **calibration)), target, header,
                      edited=args.robot)
        result["written"] = str(target)
    out.data(result)
    out.table(points, ["distance_cm", "raw_mean", "raw_std", "fitted_cm", "residual_cm"])
    out.line(f"fit: d [{unit}] = {a:.4g}/({b:.4g} + raw)   RMS {rms:.3g} {unit} ({rms * CM_PER_UNIT[unit]:.2g} cm), "
             f"R² {r2:.4f}; the previous curve ({old.a:g}/({old.b:g} + raw)) had RMS {old_rms:.3g} {unit}")
    if r2 < POOR_R2:
        out.line(f"warning: a poor fit (R² < {POOR_R2}); check the distances and that nothing but the wall is in view")
    out.line(f"written {target}: use it with `onboard run --robot {target}`" if target
             else "nothing written (--dry-run)")
    return 0


def add_parser(sub, parent: argparse.ArgumentParser) -> None:
    p = descfile.add_command(
        sub, parent, "ir-calibrate", summary="fit the AX-S1's IR distance curve at known distances; writes a "
                                             "description",
        doc=__doc__, robot_help=": its ir_sensor_id and [ir_calibration] unit", examples=(
            "firmware-tools ir-calibrate --port /dev/ttyUSB0 --robot my_spider.toml --distances 10,15,20,30,40",
            "firmware-tools ir-calibrate --port /dev/ttyUSB0 --robot king-spider --out my_spider.toml --samples 50",
            "firmware-tools ir-calibrate --port /dev/ttyUSB0 --dry-run --json"))
    p.add_argument("--distances", help=f"distances in cm from the AX-S1's face to the wall, e.g. {SUGGESTED_CM} "
                                       "(default: asked)")
    p.add_argument("--samples", type=int, default=20, help="reads averaged per distance (default 20)")
    p.add_argument("--interval", type=float, default=0.02,
                   help="seconds between reads (default 0.02)")
    p.add_argument("--dry-run", action="store_true", help="measure, fit and report; write nothing")
    p.set_defaults(func=cmd_ir_calibrate)
