"""What every ``firmware-tools`` command shares: output, ID lists, descriptions, opening the
bus (directly or through a CM-5), moving one servo, switching torque off, prompting, and
SIGTERM handling."""
from __future__ import annotations

import json
import signal
import sys
import time
from contextlib import contextmanager

from firmware_tools import fields as F
from firmware_tools.link import DeviceError, Link, Refused, UsageError, check_id


class Out:
    """Human text to stdout, or one JSON document at the end."""

    def __init__(self, as_json: bool) -> None:
        self.json = as_json

    def line(self, text: str = "") -> None:
        if not self.json:
            print(text, flush=True)

    def table(self, rows: list[dict], columns: list[str]) -> None:
        if self.json or not rows:
            return
        cells = [[("" if r.get(c) is None else str(r.get(c))) for c in columns] for r in rows]
        widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(columns)]
        print("  ".join(c.ljust(w) for c, w in zip(columns, widths)))
        for row in cells:
            print("  ".join(v.ljust(w) for v, w in zip(row, widths)))

    def data(self, obj) -> None:
        if self.json:
            print(json.dumps(obj, indent=1, sort_keys=False))

    def tell(self, text: str = "") -> None:
        """Progress of an interactive command: stdout, or stderr with --json (next to the questions)."""
        print(text, file=sys.stderr if self.json else sys.stdout, flush=True)

    def prompt(self, question: str) -> str:
        """One answer line from stdin (stripped). The question goes to stderr with --json, so that
        stdout stays one JSON document. Refused at the end of input (Ctrl-D)."""
        stream = sys.stderr if self.json else sys.stdout
        stream.write(question)
        stream.flush()
        line = sys.stdin.readline()
        if not line:
            raise Refused("standard input ended before an answer: stopped, nothing written")
        return line.strip()


def parse_ids(text: str) -> list[int]:
    """'1-18,100' → [1..18, 100]."""
    out: list[int] = []
    try:
        for part in text.split(","):
            part = part.strip()
            if "-" in part:
                lo, hi = (int(x) for x in part.split("-", 1))
                out.extend(range(lo, hi + 1))
            elif part:
                out.append(int(part))
    except ValueError:
        raise UsageError(f"--ids {text!r}: expected IDs and ranges like 0-252 or 1-18,100") from None
    for i in out:
        check_id(i, "ID")
    return out


def load_robot(name_or_path: str):
    from onboard.robot.description import DescriptionError, load_description
    try:
        return load_description(name_or_path)
    except DescriptionError as exc:
        raise UsageError(str(exc)) from None


# A CM-5 already in pass-through (only a power cycle leaves it) ignores the toss command and is
# recognised by a device that answers through it: the kits' first servo and the AX-S1's factory ID.
DEFAULT_PROBE_IDS = (1, 100)


def probe_ids(args) -> tuple[int, ...]:
    """The IDs the command expects on the bus (its --id, its robot's first servo and sensor),
    then the kits' defaults."""
    ids = [args.id] if getattr(args, "id", None) is not None else []
    if getattr(args, "robot", None):
        robot = load_robot(args.robot)
        ids += [robot.servo_ids[0], robot.ir_sensor_id]
    return tuple(dict.fromkeys(ids + list(DEFAULT_PROBE_IDS)))


def open_link(args, baud: float | None = None) -> Link:
    """The bus of ``args`` (--port, --baud unless ``baud``, --latency-ms, --link), open;
    through a CM-5 it is switched to pass-through first."""
    link = Link(args.port, args.baud if baud is None else baud, latency_ms=args.latency_ms, link=args.link,
                probe_ids=probe_ids(args) if args.link == "cm5" else ())
    return link.open()


TORQUE_OFF_ROUNDS = 3  # write and read back, up to this many times for a servo that does not confirm


def torque_off(link: Link, ids) -> tuple[int, ...]:
    """Switch the torque off at every servo of ``ids`` and read it back: a servo whose write
    or read fails, or that still reads torque_enable = 1, is written again, up to
    ``TORQUE_OFF_ROUNDS`` times. One that fails must not keep the others on. Returns the IDs
    that did not confirm it (empty: every one reads 0)."""
    pending = [i for i in ids if "torque_enable" in F.table_for(link.models.get(i, F.AX12_MODEL))]
    for _ in range(TORQUE_OFF_ROUNDS):
        for i in pending:
            try:
                link.write(i, "torque_enable", 0)
            except DeviceError:
                pass  # the read-back below decides
        pending = [i for i in pending if not _reads_torque_off(link, i)]
        if not pending:
            break
    return tuple(pending)


def _reads_torque_off(link: Link, dxl_id: int) -> bool:
    try:
        return link.read(dxl_id, "torque_enable") == 0
    except DeviceError:
        return False


def not_confirmed(ids) -> str:
    return (f"torque is NOT confirmed off for ID(s) {', '.join(map(str, ids))} (no answer, or still on): switch "
            "the robot's power off")


def ensure_torque_off(link: Link, ids) -> None:
    """:func:`torque_off`; DeviceError naming the servos that did not confirm it."""
    if unconfirmed := torque_off(link, ids):
        raise DeviceError(not_confirmed(unconfirmed))


@contextmanager
def torque_off_on_exit(link: Link, ids):
    """The torque of ``ids`` off, verified, however the block ends. After a block that raised, a
    servo that did not confirm is named on stderr and the block's own error goes on; after one
    that did not, it is a DeviceError (exit 3)."""
    try:
        yield
    except BaseException:
        if unconfirmed := torque_off(link, ids):
            print(f"firmware-tools: {not_confirmed(unconfirmed)}", file=sys.stderr, flush=True)
        raise
    ensure_torque_off(link, ids)


def go_to(link: Link, dxl_id: int, goal: int, *, timeout: float, tolerance: int) -> int:
    """Write ``goal`` (torque must be on) and poll until the servo is within ``tolerance`` raw
    units or ``timeout`` s have passed; returns the last present position."""
    link.write(dxl_id, "goal_position", goal)
    deadline = time.monotonic() + timeout
    present = link.read(dxl_id, "present_position")
    while abs(present - goal) > tolerance and time.monotonic() < deadline:
        time.sleep(0.05)
        present = link.read(dxl_id, "present_position")
    return present


def require_terminal(command: str, why: str, alternative: str) -> None:
    """UsageError unless stdin is a terminal: an interactive command must not hang on, or take
    answers from, a pipe meant for something else."""
    if not sys.stdin.isatty():
        raise UsageError(f"{command} {why}, and standard input is not a terminal; run it in a terminal"
                         f"{', or ' + alternative if alternative else ''}")


@contextmanager
def sigterm_as_interrupt():
    """While the block runs, SIGTERM raises KeyboardInterrupt, so the ``finally`` clauses that
    switch the torque off after Ctrl-C also run when the process is killed politely."""
    def interrupt(signum, frame):
        raise KeyboardInterrupt

    try:
        previous = signal.signal(signal.SIGTERM, interrupt)
    except ValueError:  # not the main thread (an embedding program): leave its signals alone
        previous = None
    try:
        yield
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
