"""Communication faults of the emulated Dynamixel bus, switchable at run time.

A :class:`Faults` object is shared by the bus and whoever wants to change it (tests, the
``sim bioloid`` console). The bus reads its fields once per status packet, so a plain
assignment (``faults.drop_status = 0.2``) takes effect from the next packet; replacing
``silent_ids`` by a new set is atomic in CPython.

What each fault looks like to a client (dynamixel_sdk):

- ``drop_status``: probability that a status packet is not sent (the instruction is still
  executed, as when the reply is lost on the wire) → ``COMM_RX_TIMEOUT``;
- ``corrupt_checksum``: probability that a status packet's checksum byte is wrong
  → ``COMM_RX_CORRUPT``;
- ``extra_latency_s``: added to every status packet's delay (a slow adapter or hub);
- ``late_status``: probability that a status packet reaches the client ``late_by_s`` (default
  0.1 s) after it would have, while the bus goes on serving (a USB adapter or an operating
  system that held the bytes): the client's request times out, and the status arrives in the
  middle of a later transaction; ``late_next``: the next that many status packets are late
  (counted down; ``late_next=1`` is a single late reply);
- ``silent_ids``: devices that are cut off the bus: they neither execute nor answer
  anything (also not broadcasts) → ``COMM_RX_TIMEOUT``, as for a missing ID;
- ``seed``: seeds the fault draws (their own ``random.Random``), so a run is repeatable.

Pulling the cable is :meth:`EmulatedBus.unplug`/:meth:`EmulatedBus.plug`; overheating and
overload are physics faults (``ControlTable.alarms`` and the temperatures).

The command-line form (``--faults``) is a comma-separated list of ``key=value``:
``drop=0.1,corrupt=0.05,latency=0.002,late=0.1,late_next=1,late_by=0.05,silent=3+7,seed=1`` (``none`` or an empty string:
no faults).
"""
from __future__ import annotations

import math
import random
from dataclasses import dataclass, field

_KEYS = {"drop": "drop_status", "corrupt": "corrupt_checksum", "latency": "extra_latency_s",
         "late": "late_status", "late_next": "late_next", "late_by": "late_by_s", "silent": "silent_ids", "seed": "seed"}
_INTEGERS = ("seed", "late_next")
# what the console's `faults SPEC` replaces (the seed and its draws stay)
SWITCHABLE = ("drop_status", "corrupt_checksum", "extra_latency_s", "late_status", "late_next", "late_by_s",
              "silent_ids")


@dataclass
class Faults:
    drop_status: float = 0.0
    corrupt_checksum: float = 0.0
    extra_latency_s: float = 0.0
    late_status: float = 0.0
    late_next: int = 0
    late_by_s: float = 0.1
    silent_ids: set[int] = field(default_factory=set)
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("drop_status", "corrupt_checksum", "late_status"):
            p = float(getattr(self, name))
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {p}")
            setattr(self, name, p)
        for name in ("extra_latency_s", "late_by_s"):
            seconds = float(getattr(self, name))
            if not (math.isfinite(seconds) and seconds >= 0.0):
                raise ValueError(f"{name} must be a finite number of seconds >= 0, got {seconds}")
            setattr(self, name, seconds)
        self.late_next = int(self.late_next)
        if self.late_next < 0:
            raise ValueError(f"late_next must be a count >= 0, got {self.late_next}")
        self.silent_ids = {int(i) for i in self.silent_ids}
        bad = sorted(i for i in self.silent_ids if not 0 <= i <= 253)
        if bad:
            raise ValueError(f"silent_ids must be Dynamixel IDs 0..253, got {bad}")
        self.seed = int(self.seed)
        self.rng = random.Random(self.seed)

    # The bus's draws (serving thread only).
    def drop(self) -> bool:
        p = self.drop_status
        return p > 0.0 and self.rng.random() < p

    def corrupt(self) -> bool:
        p = self.corrupt_checksum
        return p > 0.0 and self.rng.random() < p

    def late(self) -> bool:
        if self.late_next > 0:
            self.late_next -= 1
            return True
        p = self.late_status
        return p > 0.0 and self.rng.random() < p

    def is_silent(self, dxl_id: int) -> bool:
        ids = self.silent_ids
        return bool(ids) and dxl_id in ids

    @property
    def active(self) -> bool:
        return bool(self.drop_status or self.corrupt_checksum or self.extra_latency_s or self.late_status
                    or self.late_next or self.silent_ids)

    def spec(self) -> str:
        """The command-line form of these faults (``none`` when there are none)."""
        parts = []
        if self.drop_status:
            parts.append(f"drop={self.drop_status:g}")
        if self.corrupt_checksum:
            parts.append(f"corrupt={self.corrupt_checksum:g}")
        if self.extra_latency_s:
            parts.append(f"latency={self.extra_latency_s:g}")
        if self.late_status:
            parts.append(f"late={self.late_status:g}")
        if self.late_next:
            parts.append(f"late_next={self.late_next}")
        if (self.late_status or self.late_next) and self.late_by_s != Faults.late_by_s:
            parts.append(f"late_by={self.late_by_s:g}")
        if self.silent_ids:
            parts.append("silent=" + "+".join(str(i) for i in sorted(self.silent_ids)))
        if self.seed:
            parts.append(f"seed={self.seed}")
        return ",".join(parts) or "none"

    def __str__(self) -> str:
        return self.spec()

    @classmethod
    def from_spec(cls, spec: str) -> "Faults":
        """Parse ``drop=0.1,corrupt=0.05,latency=0.002,silent=3+7,seed=1``.

        Keys: drop, corrupt and late (probabilities 0..1), latency and late_by (seconds >= 0),
        late_next (a count), silent (IDs joined by ``+``), seed (an integer). ``none`` or an empty spec means no faults.
        Raises ValueError naming the offending item.
        """
        text = spec.strip()
        if text.lower() in ("", "none"):
            return cls()
        kwargs: dict[str, object] = {}
        for item in text.split(","):
            item = item.strip()
            key, sep, value = item.partition("=")
            key, value = key.strip().lower(), value.strip()
            if not sep or not key or not value:
                raise ValueError(f"bad fault {item!r} in {spec!r}: expected key=value with key one of "
                                 f"{', '.join(_KEYS)}")
            if key not in _KEYS:
                raise ValueError(f"unknown fault {key!r} in {spec!r}; known: {', '.join(_KEYS)}")
            name = _KEYS[key]
            if name in kwargs:
                raise ValueError(f"fault {key!r} given twice in {spec!r}")
            try:
                if name == "silent_ids":
                    kwargs[name] = {int(part) for part in value.split("+")}
                elif name in _INTEGERS:
                    kwargs[name] = int(value)
                else:
                    kwargs[name] = float(value)
            except ValueError:
                kind = "IDs joined by '+' (e.g. silent=3+7)" if name == "silent_ids" else (
                    "an integer" if name in _INTEGERS else "a number")
                raise ValueError(f"bad value {value!r} for fault {key!r} in {spec!r}: expected {kind}") from None
        try:
            return cls(**kwargs)  # type: ignore[arg-type]
        except ValueError as exc:
            raise ValueError(f"{exc} (in {spec!r})") from None
