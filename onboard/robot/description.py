"""Robot description files: which servo does what, its limits, and how DoFs map to servos.

Shipped descriptions live beside this module (``king_spider.toml``, ``dinosaur.toml``);
a user passes their own file to override any value. Everything is validated on load, and
every error names the file, the entry and the fix.
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

SHIPPED = {"king-spider": "king_spider.toml", "dinosaur": "dinosaur.toml"}
_AX12_RANGE_DEG = 150.0  # raw 0..1023 spans ±150°


class DescriptionError(ValueError):
    """A robot description is invalid; the message names the file and the entry."""


@dataclass(frozen=True)
class Servo:
    id: int
    joint: str
    dof: int | None  # index into dof_names; None: held at 0
    gain: float  # servo angle per DoF unit (mirror sign, or e.g. 3 for the Dinosaur's tail tip)
    min_rad: float
    max_rad: float


@dataclass(frozen=True)
class IRCalibration:
    """Centre IR raw value → distance: ``inverse``: d = a/(b + raw) in ``unit``."""

    model: str
    a: float
    b: float
    unit: str

    def distance(self, raw: float) -> float:
        return self.a / (self.b + raw)


# The default BF set of `onboard run` (SkyAI's files for the robots of Sect. 7.2): "wide" is the
# King Spider's ngnet_q5_3b.dat, 3 per DoF at {-1.7, 0, 1.7} rad with sigma 0.5; "joint-limits" is the
# Dinosaur's ngnet_z_q5_3.dat, 3 per DoF from the lower to the upper limit of the DoF's sensed servo,
# sigma 0.375 of the spacing.
BF_GRIDS = ("wide", "joint-limits")


@dataclass(frozen=True)
class RobotDescription:
    name: str
    source: str
    control_period: float
    ir_sensor_id: int
    reward_gain: float
    intervals: tuple[float, ...]
    dof_names: tuple[str, ...]
    sensed_ids: tuple[int, ...]
    initial_dof: np.ndarray
    ir_calibration: IRCalibration
    servos: tuple[Servo, ...]
    operator_reports_falls: bool = False  # the task ends an episode with a penalty on a fall (Dinosaur)
    bf_grid: str = "wide"  # the default BF set: "wide" or "joint-limits" (see BF_GRIDS)

    @property
    def servo_ids(self) -> tuple[int, ...]:
        return tuple(s.id for s in self.servos)

    @property
    def n_dof(self) -> int:
        return len(self.dof_names)

    @property
    def min_rad(self) -> np.ndarray:
        return np.array([s.min_rad for s in self.servos])

    @property
    def max_rad(self) -> np.ndarray:
        return np.array([s.max_rad for s in self.servos])

    def servo_angles(self, dof: np.ndarray) -> np.ndarray:
        """Servo angles (rad, in ``servos`` order) for DoF values, clamped to the limits."""
        angles = np.array([0.0 if s.dof is None else s.gain * dof[s.dof] for s in self.servos])
        return np.clip(angles, self.min_rad, self.max_rad)

    def sensed_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """The range of each DoF (low, high) that its sensed servo's angle limits allow."""
        ends = np.array([sorted((s.min_rad / s.gain, s.max_rad / s.gain)) for s in map(self._servo, self.sensed_ids)])
        return ends[:, 0], ends[:, 1]

    def observe(self, sensed_angles: np.ndarray) -> np.ndarray:
        """The state x: each sensed servo's angle divided by its gain (in ``sensed_ids`` order)."""
        gains = np.array([self._servo(i).gain for i in self.sensed_ids])
        return np.asarray(sensed_angles, dtype=np.float64) / gains

    def _servo(self, dxl_id: int) -> Servo:
        for s in self.servos:
            if s.id == dxl_id:
                return s
        raise KeyError(dxl_id)


def load_description(name_or_path: str | Path) -> RobotDescription:
    """A shipped description by name (``king-spider``, ``dinosaur``) or a TOML file."""
    return parse_description(*description_data(name_or_path))


def description_data(name_or_path: str | Path) -> tuple[dict[str, Any], str]:
    """The unvalidated TOML table of a shipped description or a file, and its source label
    (for tools that edit a description and write it back, e.g. ``firmware-tools identify``)."""
    if str(name_or_path) in SHIPPED:
        text = resources.files("onboard.robot").joinpath(SHIPPED[str(name_or_path)]).read_text()
        source = f"shipped {name_or_path} description"
    else:
        path = Path(name_or_path)
        if not path.exists():
            raise DescriptionError(f"{path}: no such robot description; use one of {', '.join(SHIPPED)} "
                                   "or the path of a .toml file")
        text, source = path.read_text(), str(path)
    try:
        return tomllib.loads(text), source
    except tomllib.TOMLDecodeError as exc:
        raise DescriptionError(f"{source}: not valid TOML: {exc}") from None


def parse_description(data: dict[str, Any], source: str) -> RobotDescription:
    def fail(message: str) -> DescriptionError:
        return DescriptionError(f"{source}: {message}")

    def need(table: dict, key: str, kind: type | tuple[type, ...], where: str = "") -> Any:
        if key not in table:
            raise fail(f"missing {where}{key!r}")
        value = table[key]
        if not isinstance(value, kind) or isinstance(value, bool) and kind is not bool:
            raise fail(f"{where}{key!r} must be {getattr(kind, '__name__', kind)}, got {value!r}")
        return value

    number = (int, float)
    dof_names = tuple(need(data, "dof_names", list))
    n_dof = len(dof_names)
    servos = []
    seen: set[int] = set()
    for i, entry in enumerate(need(data, "servos", list)):
        where = f"servos[{i}]."
        if not isinstance(entry, dict):
            raise fail(f"servos[{i}] must be a table like {{ id = 1, joint = \"...\", min_deg = .., max_deg = .. }}")
        dxl_id = need(entry, "id", int, where)
        if not 0 <= dxl_id <= 252:
            raise fail(f"{where}id {dxl_id} is not a Dynamixel ID (0–252)")
        if dxl_id in seen:
            raise fail(f"{where}id {dxl_id} appears twice")
        seen.add(dxl_id)
        dof = entry.get("dof")
        if dof is not None and (not isinstance(dof, int) or not 0 <= dof < n_dof):
            raise fail(f"{where}dof must be an index into dof_names (0..{n_dof - 1}), got {dof!r}")
        gain = float(entry.get("gain", 0.0 if dof is None else 1.0))
        if dof is not None and (gain == 0.0 or not math.isfinite(gain)):
            raise fail(f"{where}gain must be a non-zero number for a coupled servo")
        lo, hi = float(need(entry, "min_deg", number, where)), float(need(entry, "max_deg", number, where))
        if not -_AX12_RANGE_DEG <= lo <= hi <= _AX12_RANGE_DEG:
            raise fail(f"{where}limits [{lo}, {hi}]° must satisfy −150 ≤ min_deg ≤ max_deg ≤ 150")
        servos.append(Servo(dxl_id, str(entry.get("joint", f"id{dxl_id}")), dof, gain,
                            math.radians(lo), math.radians(hi)))
    by_id = {s.id: s for s in servos}
    sensed = tuple(need(data, "sensed_ids", list))
    if len(sensed) != n_dof:
        raise fail(f"sensed_ids has {len(sensed)} entries for {n_dof} DoFs; give one sensed servo per DoF")
    for d, dxl_id in enumerate(sensed):
        servo = by_id.get(dxl_id)
        if servo is None:
            raise fail(f"sensed_ids: servo {dxl_id} is not in servos")
        if servo.dof != d:
            raise fail(f"sensed_ids[{d}] = {dxl_id} must be coupled to DoF {d} ({dof_names[d]}), "
                       f"but it drives {servo.dof!r}")
    initial = np.asarray(need(data, "initial_dof", list), dtype=np.float64)
    if initial.shape != (n_dof,) or not np.isfinite(initial).all():
        raise fail(f"initial_dof must hold {n_dof} finite numbers")
    for s in servos:  # the initial pose must respect every limit: it is where each episode starts
        angle = 0.0 if s.dof is None else s.gain * initial[s.dof]
        if not s.min_rad - 1e-9 <= angle <= s.max_rad + 1e-9:
            raise fail(f"initial pose puts servo {s.id} ({s.joint}) at {math.degrees(angle):.1f}°, outside its "
                       f"limits [{math.degrees(s.min_rad):.1f}, {math.degrees(s.max_rad):.1f}]°")
    control_period = float(need(data, "control_period", number))
    if not 0 < control_period <= 10:
        raise fail(f"control_period must be in (0, 10] s, got {control_period}")
    intervals = tuple(float(g) for g in need(data, "intervals", list))
    if not intervals or min(intervals) <= 0:
        raise fail("intervals must be a non-empty list of positive interval factors")
    calibration = need(data, "ir_calibration", dict)
    if calibration.get("model") != "inverse":
        raise fail("ir_calibration.model must be \"inverse\" (d = a/(b + raw))")
    ir = IRCalibration("inverse", float(need(calibration, "a", number, "ir_calibration.")),
                       float(need(calibration, "b", number, "ir_calibration.")), str(calibration.get("unit", "dm")))
    if ir.a <= 0 or ir.b <= 0:
        raise fail("ir_calibration: a and b must be > 0")
    ir_id = need(data, "ir_sensor_id", int)
    if ir_id in by_id:
        raise fail(f"ir_sensor_id {ir_id} is also a servo ID")
    bf_grid = data.get("bf_grid", "wide")
    if bf_grid not in BF_GRIDS:
        raise fail(f"bf_grid must be one of {', '.join(map(repr, BF_GRIDS))}, got {bf_grid!r}")
    reports_falls = data.get("operator_reports_falls", False)
    if not isinstance(reports_falls, bool):
        raise fail(f"operator_reports_falls must be true or false, got {reports_falls!r}")
    return RobotDescription(
        name=str(need(data, "name", str)), source=source, control_period=control_period, ir_sensor_id=ir_id,
        reward_gain=float(need(data, "reward_gain", number)), intervals=intervals, dof_names=dof_names,
        sensed_ids=sensed, initial_dof=initial, ir_calibration=ir, servos=tuple(servos),
        operator_reports_falls=reports_falls, bf_grid=bf_grid,
    )
