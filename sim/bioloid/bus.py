"""An emulated Dynamixel Protocol 1.0 bus (AX-12 servos, AX-S1 sensor) on a pseudo-terminal.

    bus = EmulatedBus([ax12(i) for i in range(1, 19)] + [axs1(100)])
    path = bus.start()                    # e.g. /tmp/dxlbus-ab12cd/ttyDXL -> /dev/pts/7
    port = PortHandler(path)              # the real dynamixel_sdk, unchanged
    ...
    bus.stop()

The client opens ``path``, a symlink to the slave side of a pty; a daemon thread serves the
master side. ``unplug()`` pulls the cable (the pty is closed, the link removed: a client's
reads and writes fail, the path is gone); ``plug()`` makes a new pty behind the same path.

Packets (SPEC §4; ROBOTIS Protocol 1.0 e-manual): instruction ``FF FF ID LEN INST P… CHK``,
status ``FF FF ID LEN ERR P… CHK``, LEN = params + 2, CHK = ~(ID + LEN + … + last param).
Instructions: PING 1, READ 2, WRITE 3, REG_WRITE 4, ACTION 5, RESET 6, SYNC_WRITE 0x83.
Anything else (BULK_READ 0x92, SYNC_READ 0x82, …: AX servos have no bulk or sync read) is
an undefined instruction: instruction error bit (64).

Behaviours, and the choices made where the manuals are silent
-------------------------------------------------------------
Framing
  * Bytes before a ``FF FF`` header are skipped; ``FF FF FF`` skips one FF (an ID of 0xFF is
    impossible); a LEN below 2 drops the header. An incomplete packet whose bytes stop
    coming for ``PARTIAL_PACKET_TIMEOUT_S`` (10 ms) loses its first byte and the rest is
    scanned again, so garbage cannot swallow the next good packet for long.
  * A bad checksum: the addressed device (if it exists, hears the baud rate and its status
    return level would answer the claimed instruction) answers with the checksum error bit
    (16) and executes nothing; nothing for broadcast. The whole declared packet is consumed.
Replies
  * Broadcast (0xFE) is never answered. An ID no device has is never answered
    (dynamixel_sdk: COMM_RX_TIMEOUT after its packet timeout).
  * Status return level (16): 0 → only PING is answered, 1 → PING and READ, 2 → all.
    Settings are those in effect when the packet arrives: the status of a WRITE that sets
    the level to 0 is still sent (the AX-12 manual's example 14), the status of a WRITE that
    changes the ID is sent with the old ID — the ID the instruction named — which is what
    dynamixel_sdk (it discards status packets of another ID) and ROBOTIS' DynamixelWorkbench
    ``changeID`` (a writeTxRx that must succeed) rely on; the status of a WRITE that
    changes the baud rate is sent at the old rate. From the next packet on, the new ID,
    level and rate apply.
  * Timing: a status packet leaves ``t_arrival + wire + 2 µs × return_delay_time +
    faults.extra_latency_s`` after its instruction's bytes arrived, where, with
    ``wire_time=True`` (default), wire = (instruction bytes + status bytes) × 10 bits / bps:
    both packets cross the half-duplex wire before the client has its answer. A 2-byte read
    at 1 Mbps is 8 + 8 bytes = 0.16 ms on the wire, 0.66 ms with the default delay 250 (the
    SPEC §4 figures). Packets are served one at a time, in order.
  * Error byte: the instruction's own error bits OR the device's persistent alarms
    (``ControlTable.alarm_bits()``: voltage outside the limits → 1, temperature above the
    limit → 4, plus ``ControlTable.alarms`` set by the physics, e.g. overload 32). What an
    alarm does to the servo (alarm shutdown: torque limit ← 0) is the physics' business.
  * Several devices with one ID (the tools must prevent that, not the bus) all execute and
    all answer, in table order (on a real bus the answers would collide).
Access rules (a WRITE, a REG_WRITE and each device's part of a SYNC_WRITE)
  * A write is all or nothing: every byte is checked first, and if any error bit results,
    nothing of the packet is written; the status carries every error bit that applies.
  * Read-only fields and reserved bytes inside the table: instruction error (64), not
    written (Protocol 1.0 has no access-error bit). ``registered`` (44) counts as read-only,
    as in the AX-12A e-manual (the old AX-12 manual's write table lists it as 0..1 and the
    AX-S1 e-manual marks it RW, but neither says what writing it does); so does reserved
    byte 19 (listed there as 0..1, absent from the AX-12A e-manual).
  * Bytes past the end of the table (an AX-12 has 0..49, an AX-S1 0..53): range error (8).
  * Values outside a field's [low, high]: range error (8), per the AX-12 manual's "Data
    Range for Writing" table. Lock (47) is writable only as 1 (that table's range is 1..1):
    writing 0 is a range error; only a power cycle (``set_value``) clears it.
  * Lock = 1: an AX-12 then accepts writes only to addresses 24..35 (torque enable … torque
    limit; the AX-12 manual's example 20, whose refused write of punch gets the range
    error); the AX-12A e-manual's "EEPROM cannot be modified" is the EEPROM part of that.
    An AX-S1 refuses its EEPROM fields and the lock itself. Refused bytes: range error (8).
    RESET on a locked device is refused the same way.
  * Two-byte fields are handled per byte: a write that covers only one byte of a field
    (e.g. WRITE at 31, or one byte at 30) replaces that byte, keeps the other, and the
    resulting 16-bit value is range-checked (the DX/AX manuals: "each byte of a two byte
    register can be written to independently" / "both bytes need to be written at the same
    time" — the first rule is emulated; a client following the second sees no difference).
  * Goal position outside [cw_angle_limit, ccw_angle_limit] (the limits as they will be
    after the packet; a goal above 1023 gets the range error instead): angle limit error
    (2) and the goal is not written (the servo keeps its previous goal). This is checked in
    wheel mode too (limits 0, 0: only goal 0 is accepted), as AX-12+ users report.
  * ID (3), baud rate (4), status return level (16) and return delay (5) take effect from
    the next packet; the baud rate is bps = 2 000 000 / (value + 1).
Reads
  * READ(address, n) returns the raw bytes, reserved bytes as 0. A read that runs past the
    end of the table gets the range error bit and still n bytes, those past the end 0 (so a
    client that trusts the length cannot crash); n > 253 (no room in a status) gets the
    range error and no data. A READ, WRITE or REG_WRITE with too few parameters: instruction
    error.
REG_WRITE / ACTION / RESET / SYNC_WRITE
  * REG_WRITE checks the write as WRITE does; if it is valid it is stored (one per device:
    a second REG_WRITE replaces the first, as the servo has one register; a refused one
    leaves an earlier one in place) and ``registered`` (44) becomes 1. ACTION (broadcast
    or addressed) applies each hearing device's stored write and clears ``registered``; an
    addressed ACTION to a device with nothing stored gets the instruction error (64) (the
    manual's definition of that bit).
  * RESET (factory defaults, :meth:`ControlTable.factory_reset`): ID 1 on an AX-12, 100 on
    an AX-S1 (their factory IDs), baud rate value 1 (1 Mbps), lock stays 0, the stored
    REG_WRITE dropped. Its status (level 2) goes out with the old ID at the old rate.
  * SYNC_WRITE: every hearing device whose ID is in the list applies its slice (errors are
    silent: there is no status). A SYNC_WRITE whose parameter length is not 2 + n·(L + 1) is
    ignored. It is never answered, whatever its ID.
  * ``on_tick`` (the lockstep clock) runs once after every SYNC_WRITE and every ACTION with
    a good checksum — whoever heard it —, in the serving thread, after the writes are
    applied and the status (if any) is sent, outside every table lock. Its exceptions are
    logged, not raised.
Baud rates
  * A device hears a packet only when the client's port speed — read from the pty's termios
    (pyserial sets it on the slave; ``tcgetattr`` on the master reads the same settings;
    custom rates set through termios2/BOTHER are read with TCGETS2) — is within 3 % of its
    own rate (the manuals' tolerance); otherwise it sees garbage: it neither executes nor
    answers. Value → rate → matching client speed: 1 → 1 Mbps → B1000000 (the default of
    both sides); 3 → 500 kbps → B500000; 0 → 2 Mbps → B2000000; 16 → 117 647 → B115200
    (−2.1 %); 34 → 57 143 → B57600 (+0.8 %); 103 → 19 231 → B19200; 207 → 9 615 → B9600.
    400 k / 250 k / 200 k (values 4, 7, 9) have no B constant; pyserial sets them through
    BOTHER and the bus reads them, but dynamixel_sdk's ``setBaudRate`` refuses them.
    If the speed cannot be read, every device hears.
Clients
  * SYNC_WRITE and broadcast packets have no status, so ``txPacket`` returns before the
    bus has read them: observe their effects (table values, ``on_tick``) only after a
    round trip (any PING or READ), which the bus serves strictly after them.
  * dynamixel_sdk's own PortHandler busy-polls the port while it waits (onboard's bus layer
    waits in select instead). With such a client in the bus's process, the serving thread
    needs the GIL from that loop: the tail grows by up to a switch interval (5 ms) now and
    then; a loaded machine adds more, so short packet timeouts get spurious COMM_RX_TIMEOUTs
    under load.
  * A virtual CM-5 (:mod:`sim.bioloid.cm5`) may stand in front: it is a client of the pty
    like any other, at 1 Mbps, and relays to its own pty at 57 600 baud.
  * ``measure_read_round_trip(path, id, n)`` gives the median 2-byte read through
    dynamixel_sdk; ``python -m sim.bioloid.bus [N]`` prints it for return delays 0 and 250,
    with the bus in the client's process and in another one.
Locks and threads
  * Each table's ``lock`` is held while the bus reads or writes it (the physics writes the
    present values concurrently); never while sleeping or calling ``on_tick``.
  * Faults (:class:`sim.bioloid.faults.Faults`) are read per packet: silent devices are off
    the bus (neither execute nor answer), a status may be dropped (after execution) or sent
    with a wrong checksum, ``extra_latency_s`` delays it, and a late one (``late_status``,
    ``late_next``) is sent ``late_by_s`` after its time from a timer thread while the bus
    serves the next packets, so it reaches the client in the middle of a later transaction.
"""
from __future__ import annotations

import array
import errno
import fcntl
import logging
import os
import select
import shutil
import statistics
import sys
import tempfile
import termios
import threading
import time
import tty
from collections.abc import Callable, Iterable
from pathlib import Path

from onboard import realtime
from sim.bioloid.controltable import (AX12_MODEL, ERR_ANGLE, ERR_CHECKSUM, ERR_INSTRUCTION, ERR_RANGE,
                                      ControlTable)
from sim.bioloid.faults import Faults

log = logging.getLogger(__name__)

BROADCAST_ID = 0xFE
INST_PING, INST_READ, INST_WRITE, INST_REG_WRITE, INST_ACTION, INST_RESET = 1, 2, 3, 4, 5, 6
INST_SYNC_WRITE = 0x83
LINK_NAME = "ttyDXL"
PARTIAL_PACKET_TIMEOUT_S = 0.010
BAUD_TOLERANCE = 0.03
RETURN_DELAY_UNIT_S = 2e-6
_SPIN_S = 150e-6
_LOCKED_WRITABLE_AX12 = range(24, 36)  # AX-12 manual example 20: only 0x18..0x23 while locked
_MAX_READ = 253  # a status LEN byte is n + 2 <= 255

# termios speed constants -> bits per second
_SPEEDS = {getattr(termios, n): int(n[1:]) for n in dir(termios) if n.startswith("B") and n[1:].isdigit()}
_BOTHER = 0o010000
_TCGETS2 = 0x802C542A  # Linux x86/arm; struct termios2: c_ispeed, c_ospeed are ints 9 and 10


def device_bps(baud_value: int) -> float:
    """The rate of a Protocol 1.0 device whose baud rate field holds ``baud_value``."""
    return 2_000_000 / (baud_value + 1)


def port_speed(master: int) -> float | None:
    """The speed (bps) the client set on the slave side of a pty, read through its master;
    None when it cannot be read."""
    try:
        attrs = termios.tcgetattr(master)
    except (termios.error, OSError, ValueError):
        return None
    if attrs[2] & termios.CBAUD == _BOTHER:
        try:
            buf = array.array("i", [0] * 64)
            fcntl.ioctl(master, _TCGETS2, buf)
            return float(buf[10])
        except OSError:
            return None
    return _SPEEDS.get(attrs[5])


def open_linked_pty(link: Path, speed: int) -> tuple[int, int]:
    """A raw pty at termios ``speed`` whose slave ``link`` points to (replaced atomically);
    returns (master, slave); the master does not block."""
    master, slave = os.openpty()
    try:
        tty.setraw(slave)
        attrs = termios.tcgetattr(slave)
        attrs[4] = attrs[5] = speed
        termios.tcsetattr(slave, termios.TCSANOW, attrs)
        fl = fcntl.fcntl(master, fcntl.F_GETFL)
        fcntl.fcntl(master, fcntl.F_SETFL, fl | os.O_NONBLOCK)
        tmp = link.with_name(f".{link.name}.{os.getpid()}.tmp")
        if tmp.is_symlink() or tmp.exists():
            tmp.unlink()
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, link)
    except BaseException:
        os.close(master)
        os.close(slave)
        raise
    return master, slave


def sleep_until(deadline: float, halted: Callable[[], bool]) -> None:
    """Sleep, then spin the last ``_SPIN_S``: time.sleep overshoots by ~0.1 ms, which would
    be most of a 0.16 ms read. Returns early once ``halted()``."""
    while not halted():
        dt = deadline - time.perf_counter()
        if dt <= 0:
            return
        if dt > 0.02:
            time.sleep(0.01)  # stay responsive to stop/unplug during long injected latencies
        elif dt > _SPIN_S:
            time.sleep(dt - _SPIN_S)


def checksum(body: bytes | bytearray) -> int:
    """~(ID + LEN + INST/ERR + params) & 0xFF over the bytes after the header."""
    return ~sum(body) & 0xFF


def status_packet(dxl_id: int, error: int, params: bytes | bytearray = b"") -> bytes:
    body = bytes((dxl_id, len(params) + 2, error & 0xFF)) + bytes(params)
    return b"\xff\xff" + body + bytes((checksum(body),))


def instruction_packet(dxl_id: int, instruction: int, params: bytes | bytearray | Iterable[int] = b"") -> bytes:
    params = bytes(params)
    body = bytes((dxl_id, len(params) + 2, instruction)) + params
    return b"\xff\xff" + body + bytes((checksum(body),))


def _answers(level: int, instruction: int) -> bool:
    if instruction == INST_PING:
        return True
    if instruction == INST_READ:
        return level >= 1
    return level >= 2


class EmulatedBus:
    """A set of Protocol 1.0 devices served over a pty; a context manager (see module doc)."""

    def __init__(self, tables: dict[int, ControlTable] | list[ControlTable], *, faults: Faults | None = None,
                 on_tick: Callable[[], None] | None = None, link_dir: str | Path | None = None,
                 wire_time: bool = True, rt_priority: int = 0) -> None:
        tables = list(tables.values()) if isinstance(tables, dict) else list(tables)
        for t in tables:
            if not isinstance(t, ControlTable):
                raise TypeError(f"tables: expected ControlTable objects, got {type(t).__name__}")
        self._tables = tables
        self.faults = faults if faults is not None else Faults()
        self.on_tick = on_tick
        self.wire_time = wire_time
        self.rt_priority = rt_priority  # SCHED_FIFO for the serving thread (onboard.realtime); 0: normal
        self.scheduling: realtime.Scheduling | None = None  # what the serving thread got, once it runs
        self._link_dir_arg = Path(link_dir) if link_dir is not None else None
        self._link_dir: Path | None = None
        self._own_dir = False
        self._pending: dict[int, tuple[int, bytes]] = {}  # id(table) -> stored REG_WRITE
        self._ctl = threading.RLock()
        self._started = False
        self._thread: threading.Thread | None = None
        self._master = self._slave = -1
        self._wake_r = self._wake_w = -1
        self._halt = False
        self._bus_free_at = 0.0
        self._write_lock = threading.Lock()
        self.packets = 0  # instruction packets seen (good checksum), for tests and benchmarks

    # ----------------------------------------------------------------- lifecycle
    @property
    def path(self) -> str:
        """The stable device path (a symlink to the current pty slave)."""
        if self._link_dir is None:
            if self._link_dir_arg is None:
                raise RuntimeError("EmulatedBus.path: the bus has not been started yet")
            return str(self._link_dir_arg / LINK_NAME)
        return str(self._link_dir / LINK_NAME)

    @property
    def plugged(self) -> bool:
        return self._thread is not None

    def devices(self) -> list[ControlTable]:
        return list(self._tables)

    def start(self) -> str:
        with self._ctl:
            if not self._started:
                if self._link_dir_arg is None:
                    self._link_dir = Path(tempfile.mkdtemp(prefix="dxlbus-"))
                    self._own_dir = True
                else:
                    self._link_dir = self._link_dir_arg
                    self._link_dir.mkdir(parents=True, exist_ok=True)
                self._started = True
                self._plug()
            return self.path

    def stop(self) -> None:
        with self._ctl:
            if not self._started:
                return
            self._unplug()
            self._started = False
            if self._own_dir and self._link_dir is not None:
                shutil.rmtree(self._link_dir, ignore_errors=True)
            self._link_dir = None
            self._own_dir = False

    def unplug(self) -> None:
        """Pull the cable: the pty closes, the path disappears; clients get I/O errors."""
        with self._ctl:
            if self._started:
                self._unplug()

    def plug(self) -> None:
        """Plug the cable back: a new pty behind the same path."""
        with self._ctl:
            if not self._started:
                raise RuntimeError("EmulatedBus.plug: start the bus first")
            if self._thread is None:
                self._plug()

    def __enter__(self) -> "EmulatedBus":
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    def _plug(self) -> None:
        master, slave = open_linked_pty(self._link_dir / LINK_NAME, termios.B1000000)  # the devices' default rate
        self._master, self._slave = master, slave
        self._wake_r, self._wake_w = os.pipe()
        self._halt = False
        self._bus_free_at = 0.0
        self._thread = threading.Thread(target=self._serve, args=(master, self._wake_r),
                                        name="dxl-bus", daemon=True)
        self._thread.start()

    def _unplug(self) -> None:
        thread = self._thread
        if thread is None:
            return
        self._halt = True
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass
        if thread is not threading.current_thread():
            thread.join()
        self._thread = None
        for fd in (self._master, self._slave, self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass
        self._master = self._slave = self._wake_r = self._wake_w = -1
        if self._link_dir is not None:
            link = self._link_dir / LINK_NAME
            try:
                link.unlink()
            except FileNotFoundError:
                pass

    # ----------------------------------------------------------------- serving
    def _serve(self, master: int, wake_r: int) -> None:
        if self.rt_priority:  # the devices answer like hardware, whatever else the machine runs
            self.scheduling = realtime.request_fifo(self.rt_priority)
        poller = select.poll()
        poller.register(master, select.POLLIN)
        poller.register(wake_r, select.POLLIN)
        buf = bytearray()
        last_rx = 0.0
        while not self._halt:
            timeout_ms = None
            if buf:
                timeout_ms = max(0.0, (last_rx + PARTIAL_PACKET_TIMEOUT_S - time.perf_counter()) * 1000.0)
            try:
                events = poller.poll(timeout_ms)
            except InterruptedError:
                continue
            if self._halt:
                break
            got = False
            for fd, ev in events:
                if fd == master:
                    try:
                        data = os.read(master, 4096)
                    except BlockingIOError:
                        continue
                    except OSError as exc:
                        if exc.errno == errno.EIO:  # no slave open (cannot happen: we hold one)
                            time.sleep(0.001)
                            continue
                        if not self._halt:
                            log.error("emulated bus: reading the pty failed (%s); the bus stops serving", exc)
                        return
                    if data:
                        buf += data
                        last_rx = time.perf_counter()
                        got = True
            if got:
                self._consume(buf, last_rx)
            elif buf and time.perf_counter() - last_rx >= PARTIAL_PACKET_TIMEOUT_S:
                del buf[0]  # a stale incomplete packet: drop a byte, look for a header again
                self._consume(buf, last_rx)

    def _consume(self, buf: bytearray, t_rx: float) -> None:
        """Execute every complete packet at the start of ``buf``; keep an incomplete tail."""
        while True:
            start = buf.find(b"\xff\xff")
            if start < 0:
                if buf and buf[-1] == 0xFF:
                    del buf[:-1]
                else:
                    buf.clear()
                return
            if start:
                del buf[:start]
            if len(buf) < 4:
                return
            pid, length = buf[2], buf[3]
            if pid == 0xFF:
                del buf[0]
                continue
            if length < 2:
                del buf[:2]
                continue
            total = length + 4
            if len(buf) < total:
                return
            packet = bytes(buf[:total])
            del buf[:total]
            try:
                self._packet(packet, t_rx)
            except Exception:  # a bug must not take the bus down
                log.exception("emulated bus: error while handling packet %s", packet.hex(" "))

    def _hearing(self, client_bps: float | None) -> list[tuple[ControlTable, int]]:
        """(table, ID) of the devices that receive the current packet: not silenced, baud
        rate matching the client's."""
        out = []
        faults = self.faults
        for t in self._tables:
            with t.lock:
                dxl_id, baud = t.raw[3], t.raw[4]
            if faults.is_silent(dxl_id):
                continue
            if client_bps is not None:
                rate = device_bps(baud)
                if abs(client_bps - rate) > BAUD_TOLERANCE * rate:
                    continue
            out.append((t, dxl_id))
        return out

    def _packet(self, packet: bytes, t_rx: float) -> None:
        pid, inst = packet[2], packet[4]
        params = packet[5:-1]
        bps = port_speed(self._master)
        hearing = self._hearing(bps)
        if checksum(packet[2:-1]) != packet[-1]:
            if pid == BROADCAST_ID:
                return
            replies = []
            for t, dxl_id in hearing:
                if dxl_id != pid:
                    continue
                with t.lock:
                    level, delay, rate = t.raw[16], t.raw[5], device_bps(t.raw[4])
                if _answers(level, inst):
                    replies.append((t, ERR_CHECKSUM, b"", delay, rate))
            self._reply(pid, replies, len(packet), t_rx, bps)
            return
        self.packets += 1
        if inst == INST_SYNC_WRITE:
            self._sync_write(params, hearing)
            self._tick()
            return
        replies = []
        for t, dxl_id in hearing:
            if pid != BROADCAST_ID and dxl_id != pid:
                continue
            with t.lock:
                level, delay, rate = t.raw[16], t.raw[5], device_bps(t.raw[4])
                error, data = self._execute(t, inst, params)
            if pid != BROADCAST_ID and _answers(level, inst):
                replies.append((t, error, data, delay, rate))
        if replies:
            self._reply(pid, replies, len(packet), t_rx, bps)
        if inst == INST_ACTION:
            self._tick()

    def _reply(self, pid: int, replies: list, n_in: int, t_rx: float, client_bps: float | None) -> None:
        faults = self.faults
        for t, error, data, delay, rate in replies:
            status = bytearray(status_packet(pid, error | t.alarm_bits(), data))
            if faults.drop():
                continue
            if faults.corrupt():
                status[-1] = (status[-1] + 1 + faults.rng.randrange(255)) & 0xFF
            bps = client_bps or rate
            wire = (n_in + len(status)) * 10.0 / bps if self.wire_time else 0.0
            start = max(t_rx, self._bus_free_at)
            deadline = start + wire + delay * RETURN_DELAY_UNIT_S + faults.extra_latency_s
            if faults.late():  # on the wire in time, held on the way to the client: the bus goes on
                self._deliver_late(bytes(status), deadline + faults.late_by_s)
                continue
            sleep_until(deadline, lambda: self._halt)
            if self._halt:
                return
            self._write_out(bytes(status))
            self._bus_free_at = time.perf_counter()
            n_in = 0  # a second answer (duplicate IDs) follows the first on the wire

    def _deliver_late(self, status: bytes, when: float) -> None:
        """Send ``status`` at ``when`` from a timer thread (``faults.late_status``)."""
        master = self._master

        def send() -> None:
            if not self._halt and self._master == master:  # not after a stop or an unplug
                self._write_out(status)

        timer = threading.Timer(max(0.0, when - time.perf_counter()), send)
        timer.daemon = True
        timer.start()

    def _write_out(self, data: bytes) -> None:
        try:
            with self._write_lock:  # the serving thread and late deliveries
                os.write(self._master, data)
        except BlockingIOError:
            log.debug("emulated bus: pty buffer full, status packet lost")
        except OSError as exc:
            log.debug("emulated bus: status not sent: %s", exc)

    def _tick(self) -> None:
        if self.on_tick is None:
            return
        try:
            self.on_tick()
        except Exception:
            log.exception("emulated bus: on_tick raised")

    # ----------------------------------------------------------------- instructions
    def _execute(self, t: ControlTable, inst: int, params: bytes) -> tuple[int, bytes]:
        """Run one instruction on one device (``t.lock`` held); return (error bits, data)."""
        if inst == INST_PING:
            return 0, b""
        if inst == INST_READ:
            if len(params) != 2:
                return ERR_INSTRUCTION, b""
            address, n = params
            if n > _MAX_READ:
                return ERR_RANGE, b""
            size = t.size
            data = bytes(t.raw[address:min(address + n, size)]) if address < size else b""
            error = ERR_RANGE if address + n > size else 0
            return error, data + bytes(n - len(data))
        if inst in (INST_WRITE, INST_REG_WRITE):
            if len(params) < 2:
                return ERR_INSTRUCTION, b""
            address, data = params[0], bytes(params[1:])
            error = write_bytes(t, address, data, apply=inst == INST_WRITE)
            if inst == INST_REG_WRITE and not error:
                self._pending[id(t)] = (address, data)
                _set_registered(t, 1)
            return error, b""
        if inst == INST_ACTION:
            stored = self._pending.pop(id(t), None)
            if stored is None:
                return ERR_INSTRUCTION, b""
            _set_registered(t, 0)
            return write_bytes(t, stored[0], stored[1], apply=True), b""
        if inst == INST_RESET:
            if _locked(t):
                return ERR_RANGE, b""
            t.factory_reset()
            self._pending.pop(id(t), None)
            return 0, b""
        return ERR_INSTRUCTION, b""

    def _sync_write(self, params: bytes, hearing: list[tuple[ControlTable, int]]) -> None:
        if len(params) < 2:
            return
        address, n = params[0], params[1]
        body = params[2:]
        if n == 0 or len(body) % (n + 1):
            return
        for k in range(0, len(body), n + 1):
            dxl_id, data = body[k], bytes(body[k + 1:k + 1 + n])
            for t, heard_id in hearing:
                if heard_id == dxl_id:
                    write_bytes(t, address, data, apply=True)


def _locked(t: ControlTable) -> bool:
    f = t.fields.get("lock")
    return f is not None and t.raw[f.address] == 1


def _set_registered(t: ControlTable, value: int) -> None:
    f = t.fields.get("registered")
    if f is not None:
        t.raw[f.address] = value


def _writable_while_locked(t: ControlTable, address: int, eeprom: bool) -> bool:
    if t.model == AX12_MODEL:
        return address in _LOCKED_WRITABLE_AX12
    return not eeprom and address != t.fields["lock"].address


def write_bytes(t: ControlTable, address: int, data: bytes, *, apply: bool) -> int:
    """Check (and with ``apply``, perform) a Protocol 1.0 write of ``data`` at ``address``.

    All or nothing: returns the error bits; the table changes only when they are 0 and
    ``apply`` is set. See the module docstring for the rules.
    """
    with t.lock:
        end = address + len(data)
        if end > t.size:
            return ERR_RANGE
        error = 0
        locked = _locked(t)
        merged: dict[str, tuple[object, bytearray]] = {}
        for k, byte in enumerate(data):
            a = address + k
            owner = t.field_at(a)
            if owner is None or not owner[0].writable:
                error |= ERR_INSTRUCTION
                continue
            f, offset = owner
            if locked and not _writable_while_locked(t, a, f.eeprom):
                error |= ERR_RANGE
                continue
            entry = merged.get(f.name)
            if entry is None:
                entry = merged[f.name] = (f, bytearray(t.raw[f.address:f.address + f.size]))
            entry[1][offset] = byte
        values = {name: int.from_bytes(raw, "little") for name, (f, raw) in merged.items()}
        out_of_range = set()
        for name, (f, raw) in merged.items():
            v = values[name]
            if not (v == 1 if name == "lock" else f.low <= v <= f.high):
                out_of_range.add(name)
                error |= ERR_RANGE
        if "goal_position" in values and "goal_position" not in out_of_range and "cw_angle_limit" in t.fields:
            cw = values.get("cw_angle_limit", t.value("cw_angle_limit"))
            ccw = values.get("ccw_angle_limit", t.value("ccw_angle_limit"))
            if not cw <= values["goal_position"] <= ccw:
                error |= ERR_ANGLE
        if error or not apply:
            return error
        for f, raw in merged.values():
            t.raw[f.address:f.address + f.size] = raw
        return 0


# --------------------------------------------------------------------- measurement
def measure_read_round_trip(path: str, dxl_id: int, n: int, *, address: int = 36, baudrate: int = 1_000_000,
                            warmup: int = 20) -> float:
    """Median wall time (s) of one 2-byte READ (``read2ByteTxRx``) through dynamixel_sdk.

    Opens its own PortHandler on ``path`` (closed again before returning); failed reads are
    not timed; raises RuntimeError if more than half of them fail.
    """
    from dynamixel_sdk import COMM_SUCCESS, PacketHandler, PortHandler

    port = PortHandler(path)
    if not port.openPort():
        raise RuntimeError(f"cannot open {path}")
    try:
        if not port.setBaudRate(baudrate):
            raise RuntimeError(f"dynamixel_sdk refuses baud rate {baudrate}")
        ph = PacketHandler(1.0)
        times = []
        failures = 0
        for k in range(warmup + n):
            t0 = time.perf_counter()
            _, result, _ = ph.read2ByteTxRx(port, dxl_id, address)
            dt = time.perf_counter() - t0
            port.is_using = False
            if result != COMM_SUCCESS:
                failures += 1
                continue
            if k >= warmup:
                times.append(dt)
        if not times or failures > (warmup + n) // 2:
            raise RuntimeError(f"{failures} of {warmup + n} reads of ID {dxl_id} failed")
        return statistics.median(times)
    finally:
        port.closePort()


def _serve_forever(delay: int, ready, stop) -> None:  # child process of _main
    from sim.bioloid.controltable import ax12, axs1

    tables = [ax12(i) for i in range(1, 19)] + [axs1(100)]
    for t in tables:
        t.set_value("return_delay_time", delay)
    with EmulatedBus(tables) as bus:
        ready.put(bus.path)
        stop.wait()


def _main(argv: list[str] | None = None) -> int:
    """``python -m sim.bioloid.bus [N]``: print the median 2-byte read round trip."""
    import multiprocessing as mp

    from sim.bioloid.controltable import ax12, axs1

    args = sys.argv[1:] if argv is None else argv
    n = int(args[0]) if args else 500
    for delay in (0, 250):
        tables = [ax12(i) for i in range(1, 19)] + [axs1(100)]
        for t in tables:
            t.set_value("return_delay_time", delay)
        with EmulatedBus(tables) as bus:
            same = measure_read_round_trip(bus.path, 1, n)
        ctx = mp.get_context("spawn")
        ready, stop = ctx.Queue(), ctx.Event()
        proc = ctx.Process(target=_serve_forever, args=(delay, ready, stop), daemon=True)
        proc.start()
        try:
            other = measure_read_round_trip(ready.get(timeout=30), 1, n)
        finally:
            stop.set()
            proc.join(10)
        print(f"return delay {delay:3d} ({delay * 2} us): median 2-byte read round trip "
              f"{same * 1e3:.3f} ms (bus in the client's process), {other * 1e3:.3f} ms (bus in another process)")
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
