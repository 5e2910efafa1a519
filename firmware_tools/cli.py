"""The ``firmware-tools`` command: bench-side servo and sensor tools for the Bioloid (SPEC §4).

Exit codes: 0 success; 1 a check found problems (health, doctor, identify --yes, ir-calibrate's
measurements) or the user declined; 2 usage or bad input (ID out of range, impossible baud,
unknown field); 3 device errors (port missing/busy/inaccessible, a servo that does not answer,
a failed verification).

No command leaves torque on when it exits, except ``torque on`` and ``move --hold`` (and an
explicit ``write ... torque_enable 1``); the torque-off is read back (``common.torque_off``),
and a servo that does not confirm it is named, exit 3.

``identify`` and ``ir-calibrate`` live in their own modules and write a user's robot
description through :mod:`firmware_tools.descfile`.

``--link cm5`` reaches the bus through the kit's CM-5/CM-510 in pass-through mode instead of a
USB2Dynamixel/U2D2: the port then runs at 57 600 baud, the controller's rate, and the commands
that change or sweep the servos' rate (``set-baud``, ``scan --all-bauds``) are refused.
"""
from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import textwrap
import time
from pathlib import Path

from firmware_tools import fields as F
from firmware_tools import identify, ircal
from firmware_tools.common import (Out, ensure_torque_off, go_to, load_robot, open_link, parse_ids,
                                   sigterm_as_interrupt, torque_off_on_exit)
from firmware_tools.link import (LINKS, DeviceError, Link, Refused, UsageError, check_id, not_through_cm5,
                                 resolve_baud)
from onboard.robot import cm5
from onboard.robot.protocol import LINK_BAUDS, CommError, PortError, ServoError
from onboard.robot.robot import Robot

DEFAULT_PORT = os.environ.get("FIRMWARE_TOOLS_PORT", "/dev/ttyUSB0")
# The adapter latency assumed while sweeping IDs: a missing ID costs ≈6 ms. A CM-5's cable often
# ends in a USB-serial adapter that holds replies for up to 16 ms: its timeouts must outlast that.
SCAN_LATENCY_MS = {"direct": 1.0, "cm5": 10.0}
SYSFS_USB_SERIAL = Path("/sys/bus/usb-serial/devices")
UDEV_RULE = ('ACTION=="add", SUBSYSTEM=="usb-serial", DRIVER=="ftdi_sio", ATTR{latency_timer}="1"')

# What `setup` writes (status return level 2: onboard's bus layer waits for a status packet after
# every write, so level 1 would turn each write into a timeout).
STATUS_RETURN_LEVEL = 2
SETUP_RETURN_DELAY = 0
TEMP_WARN_C = 60
VOLTAGE_RANGE = (9.0, 12.6)
LOAD_WARN = 0.8  # fraction of full torque
CYCLES = Robot.CYCLE_CHECKS  # control ticks' worth of bus work that doctor times, as onboard run's start-up check
MIN_FREE_FRACTION = Robot.MIN_FREE_FRACTION  # the free share of the period below which onboard run warns too
RTT_SLACK_MS = 3.0  # doctor's round-trip warning: above a read's wire time by more than this


def describe_device(link: Link, dxl_id: int, model: int) -> dict:
    table = F.table_for(model)
    row = {"id": dxl_id, "model": model, "model_name": F.MODEL_NAMES.get(model, f"model {model}"),
           "firmware": link.read(dxl_id, "firmware_version"),
           "baud_value": link.read(dxl_id, "baud_rate"),  # its own: behind a CM-5 it is not the port's
           "return_delay": link.read(dxl_id, "return_delay_time"),
           "cw_limit": link.read(dxl_id, "cw_angle_limit") if "cw_angle_limit" in table else None,
           "ccw_limit": link.read(dxl_id, "ccw_angle_limit") if "ccw_angle_limit" in table else None,
           "status_return_level": link.read(dxl_id, "status_return_level")}
    row["baud"] = round(F.device_bps(row["baud_value"]))
    row["return_delay_us"] = 2 * row["return_delay"]
    bits = link.alarms.get(dxl_id, 0)
    row["alarms"] = F.describe_bits(bits) if bits else ""
    return row


# ------------------------------------------------------------------------------ commands
def cmd_scan(args, out: Out) -> int:
    ids = parse_ids(args.ids)
    if args.all_bauds:
        not_through_cm5(args.link, "--all-bauds")
        bauds = [F.device_bps(v) for v in F.USUAL_BAUD_VALUES]
    else:
        bauds = [args.baud]
    found: list[dict] = []
    skipped: list[str] = []
    unreadable: dict[int, str] = {}  # answered a ping, then no valid reply to the reads that describe it
    garbled: set[int] = set()  # sent corrupt replies only
    bad = 0  # corrupt, late or foreign replies discarded
    t0 = time.monotonic()
    for bps in bauds:
        value = F.baud_value(bps)
        if value is None:
            resolve_baud(bps)  # raises the one-line UsageError
        if args.all_bauds and F.port_rate(value) is None:
            skipped.append(f"{F.device_bps(value):.0f}")
            continue
        with open_link(args, baud=bps) as link:  # a CM-5 handshake's probes at the safe timeouts
            with link.sweeping(args.scan_latency_ms):  # the packet timeout counts the wire time at this rate
                hits = {}
                for _ in range(max(1, args.passes)):  # later passes: only the silent IDs (a reply lost to load)
                    for i in ids:
                        if i not in hits and (model := link.ping(i)) is not None:
                            hits[i] = model
            for i, model in sorted(hits.items()):  # the details: the patient retries of every command
                try:
                    found.append(describe_device(link, i, model))
                except DeviceError as exc:  # it answered the sweep, then not the reads: named, not fatal
                    unreadable[i] = str(exc)
            garbled.update(link.corrupt_ids - set(hits))
            bad += link.bus.corrupt_replies + link.bus.stale_replies
    elapsed = time.monotonic() - t0
    if out.json:
        out.data(found)
    else:
        out.table(found, ["id", "model_name", "model", "firmware", "baud", "return_delay_us", "cw_limit",
                          "ccw_limit", "status_return_level", "alarms"])
        n_bauds = len(bauds) - len(skipped)
        via = " through the CM-5/CM-510" if args.link == "cm5" else ""
        out.line(f"{len(found)} device(s) found on {args.port}{via} ({len(ids)} IDs × {n_bauds} baud rate(s), "
                 f"{elapsed:.2f} s)")
        if skipped:
            out.line(f"not tried (dynamixel_sdk cannot set a matching port speed): {', '.join(skipped)} bps")
        if not found:
            out.line("nothing answered: check power (the servos' LEDs blink at power-on), the cable, and "
                     + ("the servo cable between the controller and the robot; a servo at another rate than the "
                        "controller's is reached only through a USB2Dynamixel/U2D2 (`scan --all-bauds`)"
                        if args.link == "cm5" else "try --all-bauds"))
    _report_bad_replies(bad, garbled, unreadable, sys.stderr if out.json else sys.stdout)
    return 0 if found or unreadable else 3


def _report_bad_replies(bad: int, garbled: set[int], unreadable: dict[int, str], stream) -> None:
    """What a scan found wrong on the wire: how many replies were bad, and the devices it could
    not read (to stderr beside --json, so that stdout stays one JSON document)."""
    lines = []
    if bad:
        lines.append(f"{bad} bad replies (corrupt, late or foreign) discarded and tried again")
    if garbled:
        lines.append(f"ID(s) {', '.join(map(str, sorted(garbled)))} answered only with corrupt replies: check the "
                     "cable and the baud rate, and scan again")
    for i, why in sorted(unreadable.items()):
        lines.append(f"ID {i} answered a ping but not the reads that describe it: {why}")
    for line in lines:
        print(line, file=stream, flush=True)


def cmd_read(args, out: Out) -> int:
    check_id(args.id)
    with open_link(args) as link:
        link.require(args.id)
        value = link.read(args.id, args.field)
    out.data({"id": args.id, "field": args.field, "value": value})
    out.line(f"ID {args.id} {args.field} = {value}{human_unit(args.field, value)}")
    return 0


def human_unit(name: str, value: int) -> str:
    if name in ("goal_position", "present_position", "cw_angle_limit", "ccw_angle_limit"):
        return f"  ({F.raw_to_deg(value):+.1f}°)"
    if name == "present_voltage" or name.endswith("limit_voltage"):
        return f"  ({value / 10:.1f} V)"
    if name == "present_temperature" or name == "highest_limit_temperature":
        return f"  ({value} °C)"
    if name == "baud_rate":
        return f"  ({F.device_bps(value):.0f} bps)"
    if name == "return_delay_time":
        return f"  ({2 * value} µs)"
    if name in ("present_load", "present_speed"):
        return f"  ({F.signed(value):+d})"
    return ""


def cmd_write(args, out: Out) -> int:
    check_id(args.id)
    if args.field == "id":
        raise UsageError("change an ID with `firmware-tools set-id --id OLD --new NEW` (it checks for clashes)")
    if args.field == "baud_rate":
        raise UsageError("change a baud rate with `firmware-tools set-baud --id N --baud BPS` (it verifies)")
    with open_link(args) as link:
        link.require(args.id)
        link.write(args.id, args.field, args.value)
        back = link.read(args.id, args.field)
    out.data({"id": args.id, "field": args.field, "value": back, "written": args.value})
    if back != args.value:
        out.line(f"ID {args.id} {args.field}: wrote {args.value}, reads back {back}")
        raise DeviceError(f"servo {args.id}: {args.field} reads back {back} after writing {args.value} "
                          "(is lock = 1? power-cycle to unlock)")
    out.line(f"ID {args.id} {args.field} = {back}{human_unit(args.field, back)}")
    return 0


def cmd_dump(args, out: Out) -> int:
    check_id(args.id)
    with open_link(args) as link:
        model = link.require(args.id)
        rows = []
        for f in F.table_for(model).values():
            v = link.read(args.id, f.name)
            rows.append({"address": f.address, "name": f.name, "value": v, "area": "EEPROM" if f.eeprom else "RAM",
                         "access": "rw" if f.writable else "r", "meaning": human_unit(f.name, v).strip(" ()")})
    out.data({"id": args.id, "model": model, "fields": rows})
    out.line(f"ID {args.id}: {F.MODEL_NAMES.get(model, model)} control table")
    out.table(rows, ["address", "name", "value", "meaning", "area", "access"])
    return 0


def _targets(args, link: Link) -> list[int]:
    if args.all:
        if args.robot:
            return [s.id for s in load_robot(args.robot).servos]
        with link.sweeping(args.scan_latency_ms):
            return [i for i in range(F.MAX_ID + 1) if link.ping(i) == F.AX12_MODEL]
    if args.id is None:
        raise UsageError("give --id N or --all")
    return [check_id(args.id)]


def cmd_torque(args, out: Out) -> int:
    on = args.state == "on"
    with open_link(args) as link:
        ids = _targets(args, link)
        if not args.all:
            link.require(ids[0])
        if args.all and not on:
            link.broadcast(F.TABLES[F.AX12_MODEL]["torque_enable"].addr, 0)
        else:
            for i in ids:
                link.write(i, "torque_enable", int(on))
        state = {i: link.read(i, "torque_enable") for i in ids}
    bad = [i for i, v in state.items() if v != int(on)]
    out.data({"torque": args.state, "ids": ids, "failed": bad})
    out.line(f"torque {args.state}: ID(s) {', '.join(map(str, ids)) or 'none'}")
    if bad:
        raise DeviceError(f"torque did not switch {args.state} on ID(s) {', '.join(map(str, bad))}")
    return 0


def cmd_move(args, out: Out) -> int:
    check_id(args.id)
    if not 0 <= args.speed <= 1023:
        raise UsageError(f"--speed {args.speed} is out of range 0..1023 (≈0.111 rpm per unit; 0 = no speed control)")
    with open_link(args) as link:
        model = link.require(args.id)
        if model != F.AX12_MODEL:
            raise UsageError(f"ID {args.id} is a {F.MODEL_NAMES.get(model, model)}, not a servo")
        cw, ccw = link.read(args.id, "cw_angle_limit"), link.read(args.id, "ccw_angle_limit")
        if cw == 0 and ccw == 0:
            raise UsageError(f"ID {args.id} is in wheel mode (both angle limits 0); set cw/ccw_angle_limit first")
        wanted = F.deg_to_raw(args.deg)
        goal = min(max(wanted, cw), ccw)
        clamped = goal != wanted or abs(args.deg) > 150
        with torque_off_on_exit(link, [] if args.hold else [args.id]):
            link.write(args.id, "moving_speed", args.speed)
            link.write(args.id, "torque_enable", 1)
            present = go_to(link, args.id, goal, timeout=args.timeout, tolerance=args.tolerance)
    reached = abs(present - goal) <= args.tolerance
    result = {"id": args.id, "requested_deg": args.deg, "goal": goal, "goal_deg": round(F.raw_to_deg(goal), 2),
              "clamped": clamped, "cw_limit": cw, "ccw_limit": ccw, "present": present,
              "present_deg": round(F.raw_to_deg(present), 2), "reached": reached, "torque": "on" if args.hold else "off"}
    out.data(result)
    if clamped:
        out.line(f"clamped: {args.deg:+.1f}° is outside ID {args.id}'s limits [{F.raw_to_deg(cw):+.1f}°, "
                 f"{F.raw_to_deg(ccw):+.1f}°] (raw {cw}..{ccw}); moving to {F.raw_to_deg(goal):+.1f}°")
    out.line(f"ID {args.id}: goal {goal} ({F.raw_to_deg(goal):+.1f}°), now at {present} ({F.raw_to_deg(present):+.1f}°)"
             f"{'' if reached else ' — not reached in time'}; torque {'left on (--hold)' if args.hold else 'off'}")
    return 0


def cmd_set_id(args, out: Out) -> int:
    check_id(args.id, "--id")
    check_id(args.new, "--new")
    if args.id == args.new:
        raise UsageError(f"--new {args.new} is the same as --id; nothing to do")
    with open_link(args) as link:
        model = link.require(args.id)
        other = link.ping(args.new) or link.ping(args.new)
        if other is not None:
            raise UsageError(f"ID {args.new} is already taken by a {F.MODEL_NAMES.get(other, other)} on {link.where}; "
                             "choose a free ID (`firmware-tools scan` lists the used ones) or unplug the other device")
        try:
            link.write(args.id, "id", args.new)
        except DeviceError:
            pass  # some firmwares answer with the new ID: verify below
        old_answers = link.ping(args.id) is not None
        new_model = link.ping(args.new) or link.ping(args.new)
    ok = new_model == model and not old_answers
    out.data({"old": args.id, "new": args.new, "model": model, "verified": ok})
    if not ok:
        raise DeviceError(f"ID change {args.id} → {args.new} not verified (old answers: {old_answers}, new answers: "
                          f"{new_model is not None}); run `firmware-tools scan` to see the bus")
    out.line(f"ID {args.id} → {args.new}: done, verified (ID {args.id} silent, ID {args.new} answers as "
             f"{F.MODEL_NAMES.get(model, model)})")
    return 0


def cmd_set_baud(args, out: Out) -> int:
    not_through_cm5(args.link, "set-baud")
    check_id(args.id)
    new_value, new_rate = resolve_baud(args.baud, "--baud")
    with open_link(args, baud=args.current_baud) as link:
        if new_value == link.value:
            raise UsageError(f"ID {args.id} already runs at {F.device_bps(new_value):.0f} bps (--current-baud)")
        model = link.require(args.id)
    with open_link(args, baud=args.baud) as link:
        other = link.ping(args.id)
        if other is not None:
            raise UsageError(f"ID {args.id} is already used at {F.device_bps(new_value):.0f} bps by a "
                             f"{F.MODEL_NAMES.get(other, other)}: the change would create an ID clash; "
                             "change one of the IDs first (`firmware-tools set-id`)")
    with open_link(args, baud=args.current_baud) as link:
        try:
            link.write(args.id, "baud_rate", new_value)
        except DeviceError:
            pass  # the status may come at the new rate: verify below
        old_answers = link.ping(args.id) is not None
    with open_link(args, baud=args.baud) as link:
        new_model = link.ping(args.id) or link.ping(args.id)
    ok = new_model == model and not old_answers
    out.data({"id": args.id, "baud": round(F.device_bps(new_value)), "baud_value": new_value, "port_rate": new_rate,
              "verified": ok})
    if not ok:
        raise DeviceError(f"baud change of ID {args.id} not verified (answers at the old rate: {old_answers}, at the "
                          f"new: {new_model is not None}); run `firmware-tools scan --all-bauds`")
    out.line(f"ID {args.id}: baud rate → {F.device_bps(new_value):.0f} bps (value {new_value}); verified: it answers "
             f"at {new_rate} and not at {args.current_baud:.0f}. Use --baud {new_rate} from now on")
    return 0


# ------------------------------------------------------------------------------ setup
def wanted_settings(robot, args) -> dict[int, dict[str, int]]:
    wanted: dict[int, dict[str, int]] = {}
    for s in robot.servos:
        wanted[s.id] = {
            "return_delay_time": SETUP_RETURN_DELAY, "status_return_level": STATUS_RETURN_LEVEL,
            "cw_angle_limit": F.deg_to_raw(math.degrees(s.min_rad)),
            "ccw_angle_limit": F.deg_to_raw(math.degrees(s.max_rad)),
            "max_torque": args.torque_limit,
            "cw_compliance_margin": args.margin, "ccw_compliance_margin": args.margin,
            "cw_compliance_slope": args.slope, "ccw_compliance_slope": args.slope,
            "torque_limit": args.torque_limit,
        }
    wanted[robot.ir_sensor_id] = {"return_delay_time": SETUP_RETURN_DELAY, "status_return_level": STATUS_RETURN_LEVEL}
    return wanted


def ask(question: str) -> bool:
    try:
        answer = input(f"{question} [y/N] ")
    except EOFError:
        return False
    return answer.strip().lower() in ("y", "yes")


def cmd_setup(args, out: Out) -> int:
    robot = load_robot(args.robot)
    for name, v, lo, hi in (("--margin", args.margin, 0, 254), ("--slope", args.slope, 1, 254),
                            ("--torque-limit", args.torque_limit, 0, 1023)):
        if not lo <= v <= hi:
            raise UsageError(f"{name} {v} is out of range {lo}..{hi}")
    wanted = wanted_settings(robot, args)
    with open_link(args) as link:
        missing = [i for i in wanted if link.ping(i) is None and link.ping(i) is None]
        if missing:
            raise DeviceError(f"ID(s) {', '.join(map(str, missing))} of {robot.name} do not answer on {link.where}; "
                              f"fix them first ({link.scan_hint}, `set-id`, `set-baud`)")
        rows = []
        for i, fields in wanted.items():
            table = F.table_for(link.models[i])
            for name, value in fields.items():
                current = link.read(i, name)
                if current != value:
                    rows.append({"id": i, "field": name, "current": current, "wanted": value,
                                 "area": "EEPROM" if table[name].eeprom else "RAM"})
        out.line(f"setup of {robot.name} ({robot.source}) on {link.where}: status return level {STATUS_RETURN_LEVEL}, "
                 f"return delay {SETUP_RETURN_DELAY}, limits from the description, compliance margin {args.margin}, "
                 f"slope {args.slope}, torque limit {args.torque_limit}")
        out.table(rows, ["id", "field", "current", "wanted", "area"])
        result = {"robot": robot.name, "changes": rows, "written": False, "verified": None}
        if not rows:
            out.line("nothing to change: every device already has the wanted values")
            ensure_torque_off(link, [s.id for s in robot.servos])
            result["verified"] = True
            out.data(result)
            return 0
        n_eeprom = sum(r["area"] == "EEPROM" for r in rows)
        if not args.yes and not ask(f"write {len(rows)} change(s) ({n_eeprom} to EEPROM) to "
                                    f"{len({r['id'] for r in rows})} device(s)?"):
            out.line("nothing written")
            out.data(result)
            return 1
        servo_ids = [s.id for s in robot.servos]
        ensure_torque_off(link, servo_ids)  # before EEPROM writes: limits change under a holding servo
        for r in rows:
            link.write(r["id"], r["field"], r["wanted"])
        result["written"] = True
        bad = [r | {"now": now} for r in rows if (now := link.read(r["id"], r["field"])) != r["wanted"]]
        ensure_torque_off(link, servo_ids)
    result["verified"] = not bad
    result["mismatches"] = bad
    out.data(result)
    if bad:
        raise DeviceError("verification failed: " + "; ".join(f"ID {r['id']} {r['field']} = {r['now']} (wanted "
                                                              f"{r['wanted']})" for r in bad)
                          + ". Is lock = 1? Power-cycle the robot and run setup again")
    out.line(f"written and verified {len(rows)} change(s); torque off")
    return 0


# ------------------------------------------------------------------------------ health
def read_health(link: Link, dxl_id: int) -> dict:
    model = link.ping(dxl_id) or link.ping(dxl_id)
    if model is None:
        return {"id": dxl_id, "answers": False, "problems": ["no answer"]}
    table = F.table_for(model)
    row = {"id": dxl_id, "answers": True, "model": model, "model_name": F.MODEL_NAMES.get(model, model)}
    row["voltage"] = link.read(dxl_id, "present_voltage") / 10
    row["temperature"] = link.read(dxl_id, "present_temperature")
    if "present_load" in table:
        row["load"] = F.signed(link.read(dxl_id, "present_load"))
        row["torque_limit"] = link.read(dxl_id, "torque_limit")
        row["torque_enable"] = link.read(dxl_id, "torque_enable")
        shutdown_mask = link.read(dxl_id, "alarm_shutdown")
    else:
        shutdown_mask = 0
    bits = link.alarms.get(dxl_id, 0)
    row["alarm_bits"] = bits
    row["alarms"] = F.describe_bits(bits) if bits else ""
    row["shutdown"] = bool("torque_limit" in row and row["torque_limit"] == 0 and bits & shutdown_mask)
    problems = []
    if row["temperature"] >= TEMP_WARN_C:
        problems.append(f"temperature {row['temperature']} °C ≥ {TEMP_WARN_C}")
    if not VOLTAGE_RANGE[0] <= row["voltage"] <= VOLTAGE_RANGE[1]:
        problems.append(f"voltage {row['voltage']:.1f} V outside [{VOLTAGE_RANGE[0]}, {VOLTAGE_RANGE[1]}]")
    if "load" in row and abs(row["load"]) > LOAD_WARN * 1023:
        problems.append(f"load {row['load']} > {LOAD_WARN:.0%}")
    if bits:
        problems.append(f"alarm: {row['alarms']}")
    if row["shutdown"]:
        problems.append("alarm shutdown (torque_limit 0): let it cool / fix the cause, then write torque_limit 1023")
    row["problems"] = problems
    return row


def cmd_health(args, out: Out) -> int:
    with open_link(args) as link:
        if args.robot:
            robot = load_robot(args.robot)
            ids = [s.id for s in robot.servos] + [robot.ir_sensor_id]
        else:
            with link.sweeping(args.scan_latency_ms):
                ids = [i for i in range(F.MAX_ID + 1) if link.ping(i) is not None]
        link.alarms.clear()
        rows = [read_health(link, i) for i in ids]
    for r in rows:
        r["status"] = "OK" if not r["problems"] else "; ".join(r["problems"])
    out.data(rows)
    out.table(rows, ["id", "model_name", "voltage", "temperature", "load", "torque_enable", "torque_limit", "alarms",
                     "shutdown", "status"])
    missing = [r["id"] for r in rows if not r["answers"]]
    flagged = [r["id"] for r in rows if r["problems"] and r["answers"]]
    out.line(f"{len(rows)} device(s): {len(flagged)} flagged, {len(missing)} not answering")
    if missing:
        raise DeviceError(f"ID(s) {', '.join(map(str, missing))} do not answer on {link.where}; check cables and "
                          f"power, or {link.scan_hint}")
    return 1 if flagged else 0


# ------------------------------------------------------------------------------ doctor
ADAPTER = {"direct": "the USB2Dynamixel/U2D2", "cm5": "the CM-5/CM-510's serial cable (its USB-serial adapter)"}
CYCLE_FIX = {
    "direct": "set the adapter's latency_timer to 1 ms (see the latency_timer check) and return_delay_time to 0 "
              "(`firmware-tools setup`)",
    "cm5": "the tick cannot read less (the state needs every sensed joint and the IR), so: connect a "
           "USB2Dynamixel/U2D2 to the AX bus instead of the CM-5 (1 Mbps, `--link direct`); if the CM-5 cable's USB "
           "adapter is an FTDI, set its latency_timer to 1 (see the latency_timer check); and set return_delay_time "
           "to 0 (`firmware-tools setup --link cm5`)",
}


def latency_timer_check(port: str, sysfs: Path = SYSFS_USB_SERIAL, link: str = "direct") -> dict:
    tty = os.path.basename(os.path.realpath(port))
    if not tty.startswith("ttyUSB"):
        return {"check": "latency_timer", "status": "n/a",
                "detail": f"{port} ({tty}) is not a USB serial (FTDI) port, e.g. a pty: the latency_timer "
                          "does not apply"}
    path = sysfs / tty / "latency_timer"
    if link == "cm5" and not path.exists():
        # a U2D2 is always an FTDI; a CM-5 cable's adapter is often another chip, fine as it is
        return {"check": "latency_timer", "status": "n/a",
                "detail": f"{tty} is not an FTDI adapter (no {path}): its buffering cannot be set; the cycle "
                          "check shows what it costs"}
    try:
        value = int(path.read_text().strip())
    except (OSError, ValueError) as exc:
        return {"check": "latency_timer", "status": "warn", "detail": f"cannot read {path}: {exc}",
                "fix": "check that the adapter uses the ftdi_sio driver (`dmesg | grep ttyUSB`)"}
    if value <= 1:
        return {"check": "latency_timer", "status": "ok", "detail": f"{path} = {value} ms"}
    return {"check": "latency_timer", "status": "warn", "detail": f"{path} = {value} ms (each read waits up to that)",
            "fix": f"now: `echo 1 | sudo tee {path}`; permanently: put\n    {UDEV_RULE}\n  into "
                   "/etc/udev/rules.d/99-ftdi-latency.rules and run `sudo udevadm control --reload-rules`, "
                   "then replug the adapter"}


def port_checks(port: str, link: str = "direct") -> list[dict]:
    if not os.path.exists(port):
        return [{"check": "port", "status": "fail", "detail": f"{port}: no such port",
                 "fix": f"plug in {ADAPTER[link]}; list candidates with `ls /dev/ttyUSB* /dev/serial/by-id/`"}]
    checks = [{"check": "port", "status": "ok", "detail": f"{port} exists"}]
    if os.access(port, os.R_OK | os.W_OK):
        checks.append({"check": "access", "status": "ok", "detail": f"{port} is readable and writable"})
    else:
        import grp
        try:
            group = grp.getgrgid(os.stat(port).st_gid).gr_name
        except KeyError:
            group = "dialout"
        checks.append({"check": "access", "status": "fail", "detail": f"{port}: permission denied (group {group})",
                       "fix": f"`sudo usermod -aG {group} $USER`, then log out and in again"})
    return checks


def round_trip_check(link: Link, dxl_id: int, reads: int, max_ms: float | None) -> dict:
    times = []
    for _ in range(reads):
        t = time.perf_counter()
        link.read(dxl_id, "present_voltage")
        times.append(time.perf_counter() - t)
    med = statistics.median(times) * 1e3
    if max_ms is None:  # a 1-byte read is 8 + 7 bytes on the wire: 0.15 ms at 1 Mbps, 2.6 ms at 57 600 baud
        max_ms = RTT_SLACK_MS + 15 * link.bus.byte_time * 1e3
    entry = {"check": "round_trip", "status": "ok" if med <= max_ms else "warn",
             "detail": f"median read round trip {med:.2f} ms over {len(times)} reads of ID {dxl_id} "
                       f"(max {max(times) * 1e3:.2f} ms; warn above {max_ms:.2f} ms)", "median_ms": round(med, 3)}
    if entry["status"] == "warn":
        entry["fix"] = ("set the FTDI latency_timer to 1 ms and return_delay_time to 0 (`setup`); "
                        "a 10 Hz loop needs ≈6 reads per period")
    return entry


def cycle_check(link: Link, robot, args) -> dict:
    """The 10 Hz tick's bus work on this link, timed by onboard's Robot.time_cycle (the sensed
    joints and the IR read, one sync write of every goal), and whether the period leaves
    MIN_FREE_FRACTION free. The sync write holds the present pose, which moves nothing only
    while the torque is off: a robot with torque on is not measured (a coupled servo that is
    not where its DoF puts it would move). The torque is switched off again afterwards, in case
    a goal write switched it on."""
    entry = {"check": "cycle", "link": link.link, "baud": link.rate}
    held = [i for i in robot.servo_ids if link.read(i, "torque_enable")]
    if held:
        return entry | {"status": "warn",
                        "detail": f"not measured: torque is on at ID(s) {', '.join(map(str, held))}, and the "
                                  "measurement writes goal positions",
                        "fix": f"`firmware-tools torque off --all --robot {args.robot}` (support a standing robot), "
                               "then run doctor again"}
    body = Robot(link.bus, robot)
    with sigterm_as_interrupt(), torque_off_on_exit(link, robot.servo_ids):
        try:
            timing = body.time_cycle(body.read_state(), args.cycles)
        except (CommError, ServoError, PortError) as exc:
            return entry | {"status": "fail", "detail": f"a transaction of the measurement failed: {exc}",
                            "fix": "check the cables and power; `firmware-tools health` shows alarms"}
    free, ms = timing["free_fraction_p50"], {k.removesuffix("_us"): v / 1e3 for k, v in timing.items()
                                             if k.endswith("_us")}
    hz = 1e3 / ms["period"]
    feasible = free >= MIN_FREE_FRACTION
    verdict = (f"{hz:g} Hz is feasible" if feasible else f"{hz:g} Hz is tight: ticks will run late" if free > 0
               else f"{hz:g} Hz is not feasible: the bus work takes longer than the period")
    entry |= {k: round(v, 1) for k, v in timing.items() if k.endswith("_us")}
    entry |= {"cycles": timing["cycles"], "free_fraction_p50": round(free, 4), "min_free_fraction": MIN_FREE_FRACTION,
              "feasible": feasible, "comm_errors": body.comm_errors,
              "status": "ok" if feasible else "warn",
              "detail": f"{len(robot.sensed_ids)} sensed joints + IR {ms['reads_p50']:.1f} ms, sync write "
                        f"{ms['write_p50']:.1f} ms; cycle p50 {ms['cycle_p50']:.1f} ms, p99 {ms['cycle_p99']:.1f} ms "
                        f"over {timing['cycles']} cycles on {link.where}: {free:.0%} of the {ms['period']:.0f} ms "
                        f"period free ({MIN_FREE_FRACTION:.0%} wanted): {verdict}"}
    if not feasible:
        entry["fix"] = CYCLE_FIX[link.link]
    return entry


def cmd_doctor(args, out: Out) -> int:
    if not 1 <= args.cycles <= 1000:
        raise UsageError(f"--cycles {args.cycles} is out of range 1..1000")
    checks = port_checks(args.port, args.link)
    if all(c["status"] != "fail" for c in checks):
        checks.append(latency_timer_check(args.port, link=args.link))
        robot = load_robot(args.robot)
        ids = [s.id for s in robot.servos] + [robot.ir_sensor_id]
        try:
            with open_link(args) as link:
                checks.append({"check": "open", "status": "ok", "detail": f"opened {link.where}"})
                missing = [i for i in ids if link.ping(i) is None and link.ping(i) is None]
                if missing:
                    checks.append({"check": "devices", "status": "fail",
                                   "detail": f"ID(s) {', '.join(map(str, missing))} of {robot.name} do not answer",
                                   "fix": f"check cables and power; {link.scan_hint} lists what answers"})
                else:
                    checks.append({"check": "devices", "status": "ok",
                                   "detail": f"all {len(ids)} devices of {robot.name} answer"})
                present = [i for i in ids if i not in missing]
                slow = [i for i in present if link.read(i, "return_delay_time") != 0]
                if slow:
                    checks.append({"check": "return_delay", "status": "warn",
                                   "detail": f"return_delay_time ≠ 0 on ID(s) {', '.join(map(str, slow))}",
                                   "fix": f"`firmware-tools setup --robot {args.robot}` sets it to 0"})
                if present:
                    checks.append(round_trip_check(link, present[0], args.reads, args.max_rtt_ms))
                if not missing:  # the cycle reads every sensed joint and the sensor
                    checks.append(cycle_check(link, robot, args))
        except DeviceError as exc:
            fix = f"close other programs using the port (`fuser {args.port}`)"
            if args.link == "cm5":
                fix += (f"; put the controller in manage mode ({cm5.MANAGE_MODE_STEPS}), or power-cycle it if it "
                        "no longer answers")
            checks.append({"check": "open", "status": "fail", "detail": str(exc), "fix": fix})
    out.data(checks)
    for c in checks:
        out.line(f"[{c['status']:>4}] {c['check']}: {c['detail']}")
        if c.get("fix"):
            out.line(f"       fix: {c['fix']}")
    if any(c["status"] == "fail" for c in checks):
        return 3
    return 1 if any(c["status"] == "warn" for c in checks) else 0


# ------------------------------------------------------------------------------ parser
def _baud(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of bits per second (e.g. 1000000)") from None
    return value


def _finite_positive(v: float) -> bool:
    return math.isfinite(v) and v > 0


# Numeric options every command checks before it opens the port:
# (attribute, option, accepted?, what to give instead). A command without the option skips its rule.
OPTION_RULES = (
    ("baud", "--baud", _finite_positive, "a rate in bps, e.g. 1000000 (57600 through a CM-5)"),
    ("current_baud", "--current-baud", _finite_positive, "the rate the device runs at now in bps, e.g. 1000000"),
    ("latency_ms", "--latency-ms", lambda v: math.isfinite(v) and 0 < v <= 1000, "0–1000 ms (16 by default)"),
    ("scan_latency_ms", "--scan-latency-ms", lambda v: math.isfinite(v) and 0 < v <= 1000, "0–1000 ms"),
    ("passes", "--passes", lambda v: v >= 1, "at least 1 sweep"),
    ("deg", "--deg", math.isfinite, "an angle in degrees, −150..150"),
    ("timeout", "--timeout", _finite_positive, "seconds, more than 0"),
    ("tolerance", "--tolerance", lambda v: 0 <= v <= 1023, "raw units 0..1023"),
    ("margin", "--margin", lambda v: 0 <= v <= 255, "a compliance margin 0..255 (1 by default)"),
    ("slope", "--slope", lambda v: 1 <= v <= 254, "a compliance slope 1..254 (32 by default)"),
    ("torque_limit", "--torque-limit", lambda v: 0 <= v <= 1023, "0..1023 (1023: full torque)"),
    ("reads", "--reads", lambda v: v >= 1, "at least 1 read"),
    ("max_rtt_ms", "--max-rtt-ms", _finite_positive, "milliseconds, more than 0"),
    ("cycles", "--cycles", lambda v: v >= 1, "at least 1"),
    ("amplitude_deg", "--amplitude-deg", lambda v: math.isfinite(v) and 0 < v <= 150, "degrees, 0–150 (10 by "
                                                                                        "default)"),
    ("interval", "--interval", lambda v: math.isfinite(v) and v >= 0, "seconds, 0 or more"),
)


def check_options(args) -> None:
    """UsageError naming the first numeric option out of range, and what to give."""
    for attribute, option, accepted, give in OPTION_RULES:
        value = getattr(args, attribute, None)
        if value is not None and not accepted(value):
            raise UsageError(f"{option} {value:g}: give {give}")


EXIT_CODES = ("exit codes: 0 done; 1 a check found problems, or the user declined; 2 bad input (an option, an ID, "
              "a field, a file: one line names it and the fix); 3 device error (port missing or busy, a device "
              "that does not answer or refuses a write); 130 interrupted by Ctrl-C or SIGTERM (torque is "
              "switched off first)")


def build_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--port", default=DEFAULT_PORT,
                        help=f"serial port of the USB2Dynamixel/U2D2, or of the CM-5's cable with --link cm5 "
                             f"(default {DEFAULT_PORT}; env FIRMWARE_TOOLS_PORT)")
    common.add_argument("--link", choices=LINKS, default="direct",
                        help="direct: a USB2Dynamixel/U2D2 on the AX bus (default); cm5: through the kit's "
                             "CM-5/CM-510 in pass-through (toss) mode, at 57600 baud unless --baud is given. The "
                             f"controller must be in manage mode ({cm5.MANAGE_MODE_STEPS}), or still in "
                             "pass-through from an earlier run (only a power cycle leaves it)")
    common.add_argument("--json", action="store_true", help="machine-readable output (JSON on stdout)")
    common.add_argument("--latency-ms", type=float,
                        help="the USB adapter's latency in ms (default: an FTDI's latency_timer from sysfs, 16 for "
                             "another USB-serial chip, 0 for a pty); the packet timeout is the wire time + return "
                             "delay + 2×this + 3 ms (25 ms on a pty); every transaction is tried 10 times and for at least 1 s")
    common.add_argument("--scan-latency-ms", type=float,
                        help=f"adapter latency assumed while sweeping IDs (default {SCAN_LATENCY_MS['direct']:g}: "
                             "≈6 ms per "
                             f"missing ID; {SCAN_LATENCY_MS['cm5']:g} with --link cm5, whose cable's USB-serial "
                             "adapter may hold a reply up to 16 ms)")
    with_baud = argparse.ArgumentParser(add_help=False, parents=[common])
    with_baud.add_argument("--baud", type=_baud,
                           help=f"port speed in bps (default {LINK_BAUDS['direct']}, or {LINK_BAUDS['cm5']} with "
                                "--link cm5); AX rates are 2000000/(v+1)")

    parser = argparse.ArgumentParser(
        prog="firmware-tools",
        description="Bench-side tools for the Bioloid's AX-12 servos and AX-S1 sensor (Dynamixel Protocol 1.0).",
        epilog=EXIT_CODES)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("scan", parents=[with_baud], help="find every device on the bus",
                       description="Ping IDs at one baud (or all usual AX bauds) and list ID, model, firmware, baud, "
                                   "return delay, angle limits and status return level. Through a CM-5 "
                                   "(--link cm5) it finds the devices at the controller's rate.")
    p.add_argument("--all-bauds", action="store_true",
                   help="try 2000000/(v+1) for v in " + ", ".join(map(str, F.USUAL_BAUD_VALUES))
                        + " (not through a CM-5: the port speed is the controller's)")
    p.add_argument("--ids", default=f"0-{F.MAX_ID}", help=f"IDs to ping, e.g. 1-18,100 (default 0-{F.MAX_ID})")
    p.add_argument("--passes", type=int, default=2,
                   help="sweeps; each later one pings only the IDs still silent (default 2)")
    p.set_defaults(func=cmd_scan)

    p = sub.add_parser("read", parents=[with_baud], help="read one control-table field by name",
                       description="Read one field, e.g. `read --id 3 present_position`. Fields: "
                                   + ", ".join(F.ALL_NAMES))
    p.add_argument("--id", type=int, required=True, help="device ID (0..252)")
    p.add_argument("field", help="field name, e.g. goal_position, return_delay_time, torque_enable")
    p.set_defaults(func=cmd_read)

    p = sub.add_parser("write", parents=[with_baud], help="write one control-table field by name",
                       description="Write one field and read it back, e.g. `write --id 3 return_delay_time 0`. "
                                   "id and baud_rate: use set-id / set-baud.")
    p.add_argument("--id", type=int, required=True, help="device ID (0..252)")
    p.add_argument("field", help="field name")
    p.add_argument("value", type=int, help="raw value")
    p.set_defaults(func=cmd_write)

    p = sub.add_parser("dump", parents=[with_baud], help="the whole control table with names",
                       description="Read every field of a device's control table.")
    p.add_argument("--id", type=int, required=True, help="device ID (0..252)")
    p.set_defaults(func=cmd_dump)

    p = sub.add_parser("torque", parents=[with_baud], help="switch torque on or off",
                       description="Switch torque of one servo (--id) or all (--all: the servos of --robot, or every "
                                   "AX-12 found by a scan; off is one broadcast). Torque stays as set.")
    p.add_argument("state", choices=("on", "off"))
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--id", type=int, help="servo ID")
    g.add_argument("--all", action="store_true", help="every servo")
    p.add_argument("--robot", help="with --all: the servos of this description (king-spider, dinosaur or a .toml)")
    p.set_defaults(func=cmd_torque)

    p = sub.add_parser("move", parents=[with_baud], help="move one servo to an angle (clamped to its limits)",
                       description="Move a servo to --deg (0 = centre, rad = (raw − 512)·0.0051133), clamped to the "
                                   "CW/CCW limits read from the servo. Torque is on for the move and off afterwards "
                                   "unless --hold.")
    p.add_argument("--id", type=int, required=True, help="servo ID")
    p.add_argument("--deg", type=float, required=True, help="target angle in degrees (−150..150)")
    p.add_argument("--speed", type=int, default=100, help="moving_speed raw 0..1023 (≈0.111 rpm/unit; default 100)")
    p.add_argument("--hold", action="store_true", help="leave torque on after the move")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the move (default 5)")
    p.add_argument("--tolerance", type=int, default=8, help="raw units counted as arrived (default 8)")
    p.set_defaults(func=cmd_move)

    p = sub.add_parser("set-id", parents=[with_baud], help="change a device's ID (refuses clashes, verifies)",
                       description="Change ID OLD to NEW: NEW must be free; afterwards OLD must be silent and NEW "
                                   "answer.")
    p.add_argument("--id", type=int, required=True, help="current ID")
    p.add_argument("--new", type=int, required=True, help="new ID (0..252)")
    p.set_defaults(func=cmd_set_id)

    p = sub.add_parser("set-baud", parents=[common], help="change a device's baud rate (verifies)",
                       description="Change the baud rate of ID N to --baud (2000000/(v+1) within 3 %, and one "
                                   "dynamixel_sdk can set), refusing an ID clash at the new rate; verifies by "
                                   "pinging at the new rate. Not through a CM-5 (--link cm5): the controller "
                                   "talks to the servos at its own rate.")
    p.add_argument("--id", type=int, required=True, help="device ID")
    p.add_argument("--baud", type=_baud, required=True, help="new rate in bps, e.g. 500000 or 57600")
    p.add_argument("--current-baud", type=_baud, default=1_000_000, help="the rate it runs at now (default 1000000)")
    p.set_defaults(func=cmd_set_baud)

    p = sub.add_parser("setup", parents=[with_baud], help="apply what learning needs to every servo of a robot",
                       description="For every device of the description: return delay 0, status return level "
                                   f"{STATUS_RETURN_LEVEL} (onboard waits for a status after each write), CW/CCW "
                                   "angle limits from the description, compliance margin/slope, max torque and "
                                   "torque limit. Shows a diff, asks before writing (unless --yes), verifies, "
                                   "leaves torque off. Margin, slope and torque limit are RAM: lost at power-off.")
    p.add_argument("--robot", default="king-spider", help="king-spider, dinosaur or a description .toml")
    p.add_argument("--yes", action="store_true", help="write without asking")
    p.add_argument("--margin", type=int, default=1, help="compliance margin, both directions (default 1)")
    p.add_argument("--slope", type=int, default=32, help="compliance slope, both directions (default 32)")
    p.add_argument("--torque-limit", type=int, default=1023, help="max_torque and torque_limit (default 1023)")
    p.set_defaults(func=cmd_setup)

    p = sub.add_parser("health", parents=[with_baud], help="voltage, temperature, load, alarms of every device",
                       description=f"Flags temperature ≥ {TEMP_WARN_C} °C, voltage outside {VOLTAGE_RANGE} V, load > "
                                   f"{LOAD_WARN:.0%}, alarm bits and alarm shutdown (torque_limit 0). Exit 1 when "
                                   "anything is flagged, 3 when a device does not answer.")
    p.add_argument("--robot", help="the devices of this description (default: every device a scan finds)")
    p.set_defaults(func=cmd_health)

    p = sub.add_parser("doctor", parents=[with_baud],
                       help="check port, latency timer, devices, round trip, and the 10 Hz cycle on this link",
                       description="Checks the port exists and is accessible (dialout), the FTDI latency_timer "
                                   "(recommends 1 ms, prints the udev rule), that every device of the description "
                                   "answers, the median read round trip, and the control tick's bus work on this "
                                   "link (the sensed joints and the IR read, one sync write of the present pose as "
                                   "goals: p50/p99 and the free share of the period; a warning with a fix when "
                                   f"less than {MIN_FREE_FRACTION:.0%} is free). The cycle is measured only with "
                                   "torque off, and torque is off afterwards. Prints fixes; --json gives the numbers.")
    p.add_argument("--robot", default="king-spider", help="king-spider, dinosaur or a description .toml")
    p.add_argument("--reads", type=int, default=50, help="reads for the round-trip median (default 50)")
    p.add_argument("--max-rtt-ms", type=float,
                   help=f"warn above this median (default: {RTT_SLACK_MS:g} ms more than a read's wire time, "
                        "3.15 ms at 1 Mbps, 5.60 ms at 57600 baud)")
    p.add_argument("--cycles", type=int, default=CYCLES, help=f"control ticks timed (default {CYCLES})")
    p.set_defaults(func=cmd_doctor)

    identify.add_parser(sub, with_baud)
    ircal.add_parser(sub, with_baud)
    exit_codes = textwrap.fill(EXIT_CODES, 79)  # filled here for the commands whose epilog is laid out by hand
    for command in sub.choices.values():
        command.epilog = f"{command.epilog}\n\n{exit_codes}" if command.epilog else exit_codes
    return parser


def link_defaults(args) -> None:
    """--baud and --scan-latency-ms default to what --link needs (set-baud's --baud is required)."""
    if getattr(args, "baud", 0) is None:
        args.baud = LINK_BAUDS[args.link]
    if args.scan_latency_ms is None:
        args.scan_latency_ms = SCAN_LATENCY_MS[args.link]


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    out = Out(args.json)
    try:
        check_options(args)
        link_defaults(args)
        return args.func(args, out)
    except Refused as exc:
        print(f"firmware-tools {args.command}: {exc}", file=sys.stderr)
        return 1
    except UsageError as exc:
        print(f"firmware-tools {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except DeviceError as exc:
        print(f"firmware-tools {args.command}: error: {exc}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print(f"firmware-tools {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
