"""Bus I/O: Dynamixel Protocol 1.0 through the real ``dynamixel_sdk`` (SPEC §4).

One :class:`DynamixelBus` wraps a ``PortHandler`` and ``PacketHandler(1.0)`` and turns the
SDK's (value, result, error) triples into values or exceptions:

- :class:`PortError`: the port cannot be opened (missing, no permission, busy) or vanished;
- :class:`CommError`: no reply or a corrupt reply, after every retry;
- :class:`ServoError`: the servo answered with error bits (overheating, overload, …).

Transactions resynchronise (issue 15). Protocol 1.0 has no sequence numbers, so a status
packet that arrives after its request timed out is read by whatever request comes next. Every
request therefore (1) starts on an empty input buffer (the SDK's ``txPacket`` flushes it),
(2) accepts only a status whose ID and, for a read, length match the request; any other is
discarded and counted in ``stale_replies`` (a stale reply of the very same ID and length, to a
retry of the same read, carries the same field a few ms older: it is taken), and (3) is tried
again on a lost or corrupt reply, as its :class:`Retry` allows (a tick's: 3 tries within 50 ms;
set-up's and the tools': 10 tries and at least a second); every
failed try is counted in ``comm_errors``. The same holds through a CM-5 (it relays the same
packets). The SDK's ``txRxPacket`` cannot do (2): it takes any status of the right ID, and
its ``read*TxRx`` index the data before checking its length (an IndexError on a late ping
reply). So requests are sent with the SDK's ``txPacket`` and status packets framed by its
``rxPacket``, and the matching and retrying is this module's thin layer on top.

The SDK's ``PortHandler`` opens pyserial with ``timeout=0`` and its ``rxPacket`` loops on
``readPort`` until the packet timeout: a busy wait that took ≈ 60 % of a core (two thirds of
it system time) in a lockstep run, starving the emulator on a 2-core machine. ``WaitingPort``
makes ``readPort`` wait in ``select`` until a byte comes or the packet deadline passes.

Packet timeouts come from the link (:class:`TimeoutPolicy`): both packets' wire time at the
port's baud rate, the servos' return delay, twice the USB adapter's latency (an FTDI holds
received bytes up to its ``latency_timer``, read from sysfs; other USB-serial chips are
assumed to hold them 16 ms, dynamixel_sdk's figure; a pty holds nothing), the CM-5's relay
and a margin for the operating system: 3 ms on a serial port, 25 ms on a pty (the device is
an emulator, a process that a busy machine may not schedule for a while). On the virtual
robot's lockstep clock the reply to a read after a sync write waits for a physics period:
nothing there is real time, so the margin is 2 s, which no scheduling delay reaches.

Links (``link``): ``direct``, a USB2Dynamixel/U2D2 on the AX bus (1 Mbps by default), or
``cm5``, the kit's CM-5/CM-510 in pass-through mode (57 600 baud by default;
:mod:`onboard.robot.cm5`): ``open()`` then switches the controller to pass-through first,
and raises :class:`PassThroughError` (a PortError) when it does not confirm. A controller
already in pass-through (an earlier run; only a power cycle leaves it) does not answer the
command; it is recognised when one of ``probe_ids`` answers a ping through it.
"""
from __future__ import annotations

import dataclasses
import errno
import os
import select
import termios
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Mapping, Sequence

import dynamixel_sdk as sdk

from onboard.robot import ax, cm5

LINK_BAUDS = {"direct": 1_000_000, "cm5": cm5.BAUD}  # each link's default port speed
Field = tuple[int, int]  # (address, size in bytes)
# What a vanished port raises from inside the SDK: pyserial's SerialException is an OSError;
# a tcflush on a closed pty raises termios.error.
_PORT_FAILURES = (OSError, termios.error)
SYSFS_USB_SERIAL = Path("/sys/bus/usb-serial/devices")
INST_PING, INST_READ, INST_WRITE = 1, 2, 3
STATUS_BYTES = 6  # FF FF ID LEN ERR CHK, without parameters
MAX_RETURN_DELAY_US = 508  # return_delay_time 254 × 2 µs: what a servo not yet read may take
UNKNOWN_USB_LATENCY_S = 0.016  # a USB-serial chip whose buffering is unknown: dynamixel_sdk's LATENCY_TIMER
CM5_RELAY_S = 0.002  # the controller's store-and-forward, both ways
SYSTEM_MARGIN_S = {"serial": 0.003, "pty": 0.025, "lockstep": 2.0}  # scheduling slack on top of the link


class PortError(RuntimeError):
    """The serial port cannot be used; the message says what to try."""


class PassThroughError(PortError):
    """A CM-5/CM-510 link whose controller did not enter pass-through mode."""


class CommError(RuntimeError):
    """A transaction failed on the wire (no reply, corrupt reply)."""

    def __init__(self, message: str, result: int) -> None:
        super().__init__(message)
        self.result = result


class ServoError(RuntimeError):
    """A device answered with error bits set."""

    def __init__(self, dxl_id: int, bits: int, value: int | None = None) -> None:
        super().__init__(f"servo {dxl_id} reports {ax.describe_error(bits)} (error bits {bits:#04x})")
        self.dxl_id, self.bits, self.value = dxl_id, bits, value


@dataclass(frozen=True)
class Retry:
    """How often a transaction is tried: ``attempts`` times, and more while less than
    ``patience_s`` has passed since the first try (an emulator the machine does not schedule
    for a while); never a new try once ``budget_s`` has passed (None: no such limit). The
    total is bounded: max(attempts × timeout, patience_s + timeout)."""

    attempts: int
    budget_s: float | None = None
    patience_s: float = 0.0

    def again(self, attempt: int, elapsed: float) -> bool:
        """Whether try ``attempt`` + 1 may follow ``attempt`` failed ones, ``elapsed`` s after the first."""
        if self.budget_s is not None and elapsed >= self.budget_s:
            return False
        return attempt < self.attempts or elapsed < self.patience_s

    def within(self, deadline: float | None) -> "Retry":
        """These retries with their budget cut to what is left until ``deadline`` (a
        ``time.monotonic()`` instant; None: as they are): the reads of one tick share one budget."""
        if deadline is None:
            return self
        left = max(0.0, deadline - time.monotonic())
        return replace(self, budget_s=left if self.budget_s is None else min(self.budget_s, left))


# set-up and tools: 0.2¹⁰ ≈ 1e-7 with 20 % of the replies lost, and a second of patience
SETUP_RETRY = Retry(attempts=10, patience_s=1.0)
TICK_RETRY = Retry(attempts=3, budget_s=0.05)  # a tick's reads: half the 10 Hz period at most, all of them
SWEEP_RETRY = Retry(attempts=1)  # a scan's sweep of IDs: later passes try the silent ones again


def adapter_latency(port: str, sysfs: Path = SYSFS_USB_SERIAL) -> tuple[float, str]:
    """(seconds the port's adapter may hold a reply, where that figure comes from)."""
    device = os.path.realpath(port)
    tty = os.path.basename(device)
    if device.startswith("/dev/pts/"):
        return 0.0, "a pty (no adapter)"
    path = sysfs / tty / "latency_timer"
    try:
        return int(path.read_text().strip()) / 1e3, f"FTDI latency_timer {path}"
    except (OSError, ValueError):
        return UNKNOWN_USB_LATENCY_S, f"{tty}: not an FTDI (no {path}): assumed"


@dataclass(frozen=True)
class TimeoutPolicy:
    """The packet timeout of a link (see the module docstring):
    wire + return delay + 2 × adapter latency + relay + margin."""

    baud: int
    adapter_latency_s: float
    adapter: str  # where the latency figure comes from
    margin_s: float
    relay_s: float = 0.0  # a CM-5's store-and-forward
    return_delay_s: float = MAX_RETURN_DELAY_US * 1e-6
    device: str = "serial"  # a key of SYSTEM_MARGIN_S: serial, pty (an emulator) or lockstep (its lockstep clock)

    @classmethod
    def for_link(cls, port: str, baud: int, link: str = "direct", *, latency_ms: float | None = None,
                 lockstep: bool = False) -> "TimeoutPolicy":
        """The policy of ``port``; ``latency_ms`` overrides the adapter's latency (sysfs)."""
        latency, adapter = adapter_latency(port)
        if latency_ms is not None:
            latency, adapter = latency_ms / 1e3, "given"
        device = "lockstep" if lockstep else "pty" if os.path.realpath(port).startswith("/dev/pts/") else "serial"
        return cls(baud, latency, adapter, SYSTEM_MARGIN_S[device], CM5_RELAY_S if link == "cm5" else 0.0, device=device)

    def timeout_s(self, request_bytes: int, reply_bytes: int) -> float:
        wire = (request_bytes + reply_bytes) * 10.0 / self.baud  # 8N1, half duplex: both packets
        if self.relay_s:  # behind a CM-5 both packets cross the AX bus at 1 Mbps too
            wire += (request_bytes + reply_bytes) * 10.0 / LINK_BAUDS["direct"]
        return wire + self.return_delay_s + 2 * self.adapter_latency_s + self.relay_s + self.margin_s

    def tick_retry(self, period: float) -> Retry:
        """The retries of a control tick's reads: within half the period, on a serial port and
        on a pty alike, so that a tick whose replies are lost ends early, as a lost tick, and
        the next starts on time (an emulator a busy machine leaves unscheduled for a while
        costs lost ticks, which the run's watchdog tolerates for ``RunConfig.watchdog_s``);
        in lockstep nothing is real time and only the tries count."""
        if self.device == "lockstep":
            return Retry(TICK_RETRY.attempts)
        return Retry(TICK_RETRY.attempts, 0.5 * period)

    def describe(self) -> str:
        read = self.timeout_s(8, 8)
        return (f"packet timeout {read * 1e3:.1f} ms for a 2-byte read at {self.baud} baud: wire, return delay "
                f"{self.return_delay_s * 1e3:.2f} ms, 2 × adapter latency {self.adapter_latency_s * 1e3:g} ms "
                f"({self.adapter}){f', CM-5 relay {self.relay_s * 1e3:g} ms' if self.relay_s else ''}, margin "
                f"{self.margin_s * 1e3:g} ms")


class WaitingPort(sdk.PortHandler):
    """dynamixel_sdk's PortHandler that counts the flushes that drop something, and whose
    ``readPort`` sleeps in ``select`` until a byte is there or the packet deadline has passed
    instead of returning at once: the SDK's ``rxPacket`` calls it in a loop, which otherwise
    spins on the CPU for the whole wait."""

    flushes = 0  # requests that found bytes in the input buffer (a late reply), dropped unread

    def clearPort(self):
        if self.ser.in_waiting:
            self.flushes += 1
        self.ser.reset_input_buffer()

    def readPort(self, length):
        if not self.ser.in_waiting:
            left_ms = self.packet_timeout - self.getTimeSinceStart()
            if left_ms > 0:
                select.select([self.ser.fileno()], [], [], left_ms / 1e3)
        return self.ser.read(length)


class DynamixelBus:
    """A Protocol 1.0 bus on one serial port; a context manager that closes the port.

    ``latency_ms`` overrides the adapter latency read from sysfs; ``lockstep``: the virtual
    robot's lockstep clock (long timeouts, see the module docstring); ``retry``: the default
    retries of every transaction (set-up's); a call may pass its own (a tick's)."""

    def __init__(self, port: str, baud: int | None = None, *, latency_ms: float | None = None, link: str = "direct",
                 probe_ids: Sequence[int] = (1,), lockstep: bool = False, retry: Retry = SETUP_RETRY) -> None:
        if link not in LINK_BAUDS:
            raise ValueError(f"link {link!r}: use one of {', '.join(LINK_BAUDS)}")
        self.port_name, self.link, self.probe_ids = port, link, tuple(probe_ids)
        self.baud = baud or LINK_BAUDS[link]
        self.byte_time = 10.0 / self.baud  # 8N1: ten bits a byte
        self.timing = TimeoutPolicy.for_link(port, self.baud, link, latency_ms=latency_ms, lockstep=lockstep)
        self.retry = retry
        self._port = WaitingPort(port)
        self._packet = sdk.PacketHandler(1.0)
        self._open = False
        self.comm_errors = 0  # failed tries (no reply, corrupt reply), the retried ones included
        self.corrupt_replies = 0  # of those, the ones whose status came corrupt (checksum, cut short)
        self._discarded = 0  # status packets of another ID or length than the request's

    @property
    def stale_replies(self) -> int:
        """Late or foreign replies dropped: read and discarded, or flushed before a request."""
        return self._discarded + self._port.flushes

    def open(self) -> "DynamixelBus":
        if not os.path.exists(self.port_name):
            adapter = "the CM-5's serial cable" if self.link == "cm5" else "the USB2Dynamixel/U2D2"
            raise PortError(f"{self.port_name}: no such port. Is {adapter} plugged in? "
                            "List candidates with `ls /dev/ttyUSB* /dev/serial/by-id/`")
        if not os.access(self.port_name, os.R_OK | os.W_OK):
            raise PortError(f"{self.port_name}: permission denied. Add yourself to the dialout group "
                            "(`sudo usermod -aG dialout $USER`, then log in again)")
        try:
            opened = self._port.openPort()
        except OSError as exc:
            raise self._port_error(exc) from None
        except Exception as exc:  # pyserial raises SerialException (an OSError subclass on most versions)
            raise PortError(f"{self.port_name}: cannot open: {exc}") from None
        if not opened or not self._port.setBaudRate(self.baud):
            raise PortError(f"{self.port_name}: cannot open at {self.baud} baud; check the baud rate "
                            "(the AX-12 default is 1 000 000) and that no other program holds the port")
        self._open = True
        if self.link == "cm5":
            try:
                self._enter_pass_through()
            except BaseException:
                self.close()
                raise
        return self

    def reopen(self) -> None:
        """Open the port again behind the same path (a re-plugged cable); PortError while it
        is not back. Through a CM-5 the controller is still in pass-through (only its power
        cycle leaves it), which ``open`` recognises."""
        self.close()
        self.open()

    def _enter_pass_through(self) -> None:
        try:
            cm5.enter_pass_through(self._port.ser)
        except cm5.NoPassThrough as exc:
            # in pass-through already, since an earlier run? Twice each: one lost reply is not an answer
            if any(self._answers(i) for _ in range(2) for i in self.probe_ids):
                return
            said = repr(exc.said[-60:]) if exc.said.strip() else "nothing"
            ids = ", ".join(map(str, self.probe_ids))
            raise PassThroughError(f"{self.port_name}: the CM-5/CM-510 did not enter pass-through (toss) mode: "
                                   f"it answered {said} to t + Enter at {self.baud} baud, and servo(s) {ids} do not "
                                   f"answer through it. {cm5.MANAGE_MODE_HELP}") from None

    def _answers(self, dxl_id: int) -> bool:
        """A clean ping reply. A controller in manage mode echoes the ping: an echo has the
        ID and length of a ping's status, but its error byte is the instruction code (1)."""
        try:
            return self.ping(dxl_id, retry=SWEEP_RETRY) is not None
        except (CommError, ServoError):
            return False

    def _port_error(self, exc: OSError) -> PortError:
        if exc.errno in (errno.EBUSY, errno.EAGAIN):
            return PortError(f"{self.port_name}: busy; another program holds the port (close it, "
                             f"or find it with `fuser {self.port_name}`)")
        return PortError(f"{self.port_name}: {exc.strerror or exc}")

    def close(self) -> None:
        if self._open:
            try:
                self._port.closePort()
            except _PORT_FAILURES:
                pass
            self._open = False

    def __enter__(self) -> "DynamixelBus":
        return self.open()

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # ------------------------------------------------------------------ transactions
    def _vanished(self, exc: BaseException) -> PortError:
        detail = getattr(exc, "strerror", None) or exc
        return PortError(f"{self.port_name}: {detail}; the port vanished (cable unplugged?): plug it back in")

    def _require_open(self) -> None:
        """PortError while the port is closed (it vanished, and has not been reopened yet)."""
        if not self._open:
            raise PortError(f"{self.port_name}: not open (the port vanished; plug the cable back in)")

    def _failed(self, what: str, result: int) -> CommError | PortError:
        """The error of a failed try: PortError when the port has vanished meanwhile."""
        self._port.is_using = False
        if not os.path.exists(self.port_name):
            return self._vanished(OSError("no such port"))
        return CommError(f"{what}: {self._packet.getTxRxResult(result)}", result)

    def _exchange(self, dxl_id: int, instruction: int, params: Sequence[int], n_data: int, what: str) -> tuple[list, int]:
        """One try: send the request, wait for its status; (data, error bits).

        Status packets of another ID, or of another length than ``n_data`` data bytes, are
        stale or foreign: discarded and counted; the wait goes on to the same deadline."""
        self._require_open()
        self._port.is_using = False  # a transaction cut short (Ctrl-C) leaves it set; one thread uses the port
        request = [0xFF, 0xFF, dxl_id, len(params) + 2, instruction, *params, 0]
        try:
            result = self._packet.txPacket(self._port, request)  # flushes the input, sets the checksum
            if result != sdk.COMM_SUCCESS:
                raise self._failed(what, result)
            self._port.setPacketTimeoutMillis(1e3 * self.timing.timeout_s(len(request), STATUS_BYTES + n_data))
            while True:
                status, result = self._packet.rxPacket(self._port)
                if result != sdk.COMM_SUCCESS:
                    raise self._failed(what, result)
                if status[2] == dxl_id and status[3] == n_data + 2:
                    return status[5:5 + n_data], status[4]
                self._discarded += 1
        except _PORT_FAILURES as exc:
            self._port.is_using = False
            raise self._vanished(exc) from None

    def _transact(self, dxl_id: int, instruction: int, params: Sequence[int], n_data: int, what: str,
                  retry: Retry | None) -> tuple[list, int]:
        """``_exchange`` tried again on a lost or corrupt reply, as ``retry`` (or the bus's) allows."""
        retry = retry or self.retry
        start = time.monotonic()
        attempt = 0
        while True:
            attempt += 1
            try:
                return self._exchange(dxl_id, instruction, params, n_data, what)
            except CommError as exc:
                self.comm_errors += 1
                self.corrupt_replies += exc.result == sdk.COMM_RX_CORRUPT
                if not retry.again(attempt, time.monotonic() - start):
                    raise

    def ping(self, dxl_id: int, *, retry: Retry | None = None) -> int | None:
        """The model number, or None when nothing answers at that ID (after every try that
        ``retry`` allows; the model is read with the bus's own retries)."""
        try:
            _, error = self._transact(dxl_id, INST_PING, (), 0, f"servo {dxl_id}: ping", retry)
        except CommError as exc:
            if exc.result == sdk.COMM_RX_TIMEOUT:
                return None
            raise
        model = self._read_raw(dxl_id, ax.MODEL_NUMBER, None)  # it answered: read its model patiently
        if error:
            raise ServoError(dxl_id, error, model)
        return model

    def _read_raw(self, dxl_id: int, field: Field, retry: Retry | None) -> int:
        address, size = field
        data, error = self._transact(dxl_id, INST_READ, (address, size), size, f"servo {dxl_id}: read address "
                                     f"{address}", retry)
        value = int.from_bytes(bytes(data), "little")
        if error:
            raise ServoError(dxl_id, error, value)
        return value

    def read(self, dxl_id: int, field: Field, *, retry: Retry | None = None) -> int:
        return self._read_raw(dxl_id, field, retry)

    def write(self, dxl_id: int, field: Field, value: int, *, retry: Retry | None = None) -> None:
        address, size = field
        raw = int(value)
        data = [raw & 0xFF] if size == 1 else [raw & 0xFF, (raw >> 8) & 0xFF]
        if dxl_id == ax.BROADCAST_ID:  # no status: send, and hold the wire until it has left
            self._send_only(dxl_id, INST_WRITE, [address, *data])
            return
        _, error = self._transact(dxl_id, INST_WRITE, [address, *data], 0, f"servo {dxl_id}: write address "
                                  f"{address}", retry)
        if error:
            raise ServoError(dxl_id, error)

    def _send_only(self, dxl_id: int, instruction: int, params: Sequence[int]) -> None:
        self._require_open()
        self._port.is_using = False
        request = [0xFF, 0xFF, dxl_id, len(params) + 2, instruction, *params, 0]
        sent = time.perf_counter()
        try:
            result = self._packet.txPacket(self._port, request)
        except _PORT_FAILURES as exc:
            self._port.is_using = False
            raise self._vanished(exc) from None
        self._port.is_using = False
        if result != sdk.COMM_SUCCESS:
            raise self._failed(f"servo {dxl_id}: write", result)
        self._hold_wire(len(request), sent)

    def sync_write(self, field: Field, values: Mapping[int, int]) -> None:
        """One SYNC_WRITE packet of ``field`` for several servos (no replies; the SDK's
        ``txPacket`` flushes the input buffer first, as for every request)."""
        self._require_open()
        self._port.is_using = False
        address, size = field
        sent = time.perf_counter()
        group = sdk.GroupSyncWrite(self._port, self._packet, address, size)
        for dxl_id, value in values.items():
            raw = int(value)
            group.addParam(dxl_id, [raw & 0xFF] if size == 1 else [raw & 0xFF, (raw >> 8) & 0xFF])
        try:
            result = group.txPacket()
        except _PORT_FAILURES as exc:
            self._port.is_using = False
            raise self._vanished(exc) from None
        self._port.is_using = False
        if result != sdk.COMM_SUCCESS:
            self.comm_errors += 1
            raise self._failed("sync write", result)
        self._hold_wire(8 + len(values) * (size + 1), sent)  # FF FF FE LEN INST ADDR L (ID data)… CHK

    def _hold_wire(self, n_bytes: int, sent: float) -> None:
        """Wait until a packet without a reply has left: the SDK returns as soon as the port
        has the bytes, and a request sent behind them would wait past its packet timeout,
        which counts only its own bytes (an 18-servo sync write is 62 bytes: 0.6 ms at
        1 Mbps, 11 ms at 57 600 baud)."""
        left = sent + n_bytes * self.byte_time - time.perf_counter()
        if left > 0:
            time.sleep(left)

    def adopt_return_delay(self, return_delay_us: float) -> None:
        """Time replies by the servos' real return delay (the largest on the bus), once read."""
        self.timing = dataclasses.replace(self.timing, return_delay_s=return_delay_us * 1e-6)

    def set_adapter_latency(self, latency_ms: float, margin_s: float | None = None) -> None:
        """Time replies as if the adapter held them ``latency_ms`` (a scan's sweep: short)."""
        margin = self.timing.margin_s if margin_s is None else margin_s
        self.timing = dataclasses.replace(self.timing, adapter_latency_s=latency_ms / 1e3, adapter="given",
                                          margin_s=margin)
