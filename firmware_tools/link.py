"""The tool's view of the bus: onboard's DynamixelBus plus named fields, alarm-tolerant reads
and one-line errors (Refused → exit 1, UsageError → exit 2, DeviceError → exit 3).

Links (``link``): ``direct``, a USB2Dynamixel/U2D2 on the AX bus, or ``cm5``, the kit's
CM-5/CM-510 in pass-through mode (onboard.robot.cm5): opening such a link switches the
controller to pass-through, and a controller that does not confirm is a DeviceError.
"""
from __future__ import annotations

from contextlib import contextmanager

from firmware_tools import fields as F
from onboard.robot.protocol import (LINK_BAUDS, SWEEP_RETRY, SYSTEM_MARGIN_S, CommError, DynamixelBus, PortError,
                                    Retry, ServoError)

LINKS = tuple(LINK_BAUDS)
CM5_RATE_WHY = ("the port speed is the controller's, and it talks to the servos at its own rate (1 Mbps in the "
                "kit), so a servo at another rate cannot be reached through it; connect a USB2Dynamixel/U2D2 for that")


class UsageError(Exception):
    """Bad input: exit code 2."""


class DeviceError(Exception):
    """The port or a device failed: exit code 3."""


class Refused(Exception):
    """A check failed or the user stopped: exit code 1 (the message is the whole story)."""


def check_id(dxl_id: int, what: str = "--id") -> int:
    if not 0 <= dxl_id <= F.MAX_ID:
        raise UsageError(f"{what} {dxl_id} is out of range: Dynamixel IDs are 0..{F.MAX_ID} "
                         f"(254 is the broadcast ID); try `firmware-tools scan` to list the IDs on the bus")
    return dxl_id


def resolve_baud(bps: float, what: str = "--baud") -> tuple[int, int]:
    """(register value, port speed) for a requested rate; UsageError when the AX hardware cannot
    run it (not 2e6/(v+1) within 3 %) or dynamixel_sdk cannot set a matching port speed."""
    usual = ", ".join(str(round(F.device_bps(v))) for v in F.USUAL_BAUD_VALUES if F.port_rate(v))
    value = F.baud_value(bps)
    if value is None:
        raise UsageError(f"{what} {bps:g}: an AX servo cannot run at that rate (rates are 2000000/(v+1) within 3 %); "
                         f"try one of {usual}")
    rate = F.port_rate(value)
    if rate is None:
        raise UsageError(f"{what} {bps:g}: the servo can run at {F.device_bps(value):.0f} bps (value {value}) but "
                         f"dynamixel_sdk cannot set a serial port to a matching speed; try one of {usual}")
    return value, rate


def not_through_cm5(link: str, what: str) -> None:
    """UsageError for what makes no sense when the port speed is a CM-5's, not the servos'."""
    if link == "cm5":
        raise UsageError(f"{what} makes no sense through a CM-5/CM-510: {CM5_RATE_WHY}")


class Link:
    """An open bus at one baud. Reads and writes raise DeviceError with a fix; the state alarm
    bits (voltage, overheating, overload) that come with every status of an alarmed servo do not
    fail a transaction: they are collected in ``alarms``. ``baud`` is the port's speed (None:
    the link's own, 57 600 through a CM-5); ``probe_ids`` are IDs expected to answer, by which
    a CM-5 left in pass-through by an earlier run is recognised. Every transaction is tried
    again on a lost, corrupt or late reply (the bus layer's set-up retries: bounded tries of
    one packet timeout each); ``latency_ms`` overrides the adapter latency read from sysfs."""

    def __init__(self, port: str, baud: float | None = None, *, latency_ms: float | None = None, link: str = "direct",
                 probe_ids: tuple[int, ...] = (1,)) -> None:
        self.value, self.rate = resolve_baud(baud or LINK_BAUDS[link])
        self.port = port
        self.link = link
        self.latency_ms = latency_ms
        self.bus = DynamixelBus(port, self.rate, latency_ms=latency_ms, link=link, probe_ids=probe_ids)
        self.alarms: dict[int, int] = {}
        self.models: dict[int, int] = {}
        self._ping_retry: Retry | None = None  # a sweep's: one try per ID and pass
        self.corrupt_ids: set[int] = set()  # IDs that sent a corrupt reply and, at that ping, no good one

    def open(self) -> "Link":
        try:
            self.bus.open()
        except PortError as exc:
            raise DeviceError(str(exc)) from None
        return self

    def close(self) -> None:
        self.bus.close()

    def __enter__(self) -> "Link":
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @contextmanager
    def sweeping(self, latency_ms: float):
        """While the block runs, pings are a sweep over IDs: one try each, timed as if the
        adapter held replies ``latency_ms`` with the margin of a serial port (a missing ID
        costs a few ms); later passes of the sweep try the silent IDs again. A device that
        answers has its model read with the patient retries."""
        timing = self.bus.timing
        self.bus.set_adapter_latency(latency_ms, SYSTEM_MARGIN_S["serial"])
        self._ping_retry = SWEEP_RETRY
        try:
            yield self
        finally:
            self.bus.timing, self._ping_retry = timing, None

    @property
    def where(self) -> str:
        return f"{self.port} at {self.rate} bps" + (" through a CM-5/CM-510" if self.link == "cm5" else "")

    @property
    def scan_hint(self) -> str:
        """The command that finds devices on this link (through a CM-5 only its own rate exists)."""
        return "`firmware-tools scan --link cm5`" if self.link == "cm5" else "`firmware-tools scan --all-bauds`"

    def _servo_error(self, dxl_id: int, exc: ServoError, what: str):
        self.alarms[dxl_id] = self.alarms.get(dxl_id, 0) | (exc.bits & F.STATE_BITS)
        if exc.bits & ~F.STATE_BITS:
            raise DeviceError(f"servo {dxl_id}: {what} rejected: {F.describe_bits(exc.bits & ~F.STATE_BITS)} "
                              f"error (bits {exc.bits:#04x}); check the value against the field's range") from None
        return exc.value

    def ping(self, dxl_id: int) -> int | None:
        try:
            model = self.bus.ping(dxl_id, retry=self._ping_retry)
        except ServoError as exc:
            model = self._servo_error(dxl_id, exc, "ping")
        except CommError:
            self.corrupt_ids.add(dxl_id)
            return None  # corrupt replies only: absent for now; the caller may try again
        except PortError as exc:
            raise DeviceError(str(exc)) from None
        if model is not None:
            self.models[dxl_id] = model
        return model

    def require(self, dxl_id: int) -> int:
        """The model of ``dxl_id``; DeviceError when it does not answer."""
        model = self.ping(dxl_id)  # the bus layer's retries: a reply lost to load is tried again
        if model is None:
            raise DeviceError(f"servo {dxl_id} does not answer on {self.where}; check its power and cable, "
                              f"or find it with {self.scan_hint}")
        return model

    def field(self, dxl_id: int, name: str) -> F.Field:
        model = self.models.get(dxl_id)
        if model is None:
            model = self.require(dxl_id)
        table = F.table_for(model)
        if name not in table:
            raise UsageError(f"unknown field {name!r} for a {F.MODEL_NAMES.get(model, model)} (ID {dxl_id}); "
                             f"fields: {', '.join(table)}")
        return table[name]

    def read(self, dxl_id: int, name: str) -> int:
        f = self.field(dxl_id, name)
        return self.read_addr(dxl_id, f.addr, name)

    def read_addr(self, dxl_id: int, addr: tuple[int, int], what: str = "read") -> int:
        try:
            return self.bus.read(dxl_id, addr)
        except ServoError as exc:
            return self._servo_error(dxl_id, exc, f"read of {what}")
        except CommError as exc:
            raise DeviceError(f"servo {dxl_id}: no valid reply to a read of {what} on {self.where} ({exc}); "
                              f"check the cable, power and baud rate") from None
        except PortError as exc:
            raise DeviceError(str(exc)) from None

    def write(self, dxl_id: int, name: str, value: int, *, check_range: bool = True) -> None:
        f = self.field(dxl_id, name)
        if not f.writable:
            raise UsageError(f"field {name!r} is read-only")
        if check_range and not f.low <= value <= f.high:
            raise UsageError(f"{name} = {value} is out of range {f.low}..{f.high}")
        self.write_addr(dxl_id, f.addr, value, name)

    def write_addr(self, dxl_id: int, addr: tuple[int, int], value: int, what: str = "write") -> None:
        try:
            self.bus.write(dxl_id, addr, value)
        except ServoError as exc:
            self._servo_error(dxl_id, exc, f"write of {what} = {value}")
        except CommError as exc:
            raise DeviceError(f"servo {dxl_id}: no valid reply to a write of {what} on {self.where} ({exc}); "
                              f"check the cable and that status_return_level is 2") from None
        except PortError as exc:
            raise DeviceError(str(exc)) from None

    def broadcast(self, addr: tuple[int, int], value: int) -> None:
        try:
            self.bus.write(F.BROADCAST_ID, addr, value)
        except CommError:
            pass  # a broadcast has no status; the SDK reports nothing to wait for
        except PortError as exc:
            raise DeviceError(str(exc)) from None

    def sync_write(self, addr: tuple[int, int], values: dict[int, int]) -> None:
        try:
            self.bus.sync_write(addr, values)
        except (CommError, PortError) as exc:
            raise DeviceError(f"sync write failed on {self.where}: {exc}") from None
