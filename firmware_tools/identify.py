"""``firmware-tools identify``: which joint each servo ID drives, and which way it turns.

No text source names the joint each King Spider ID drives (SPEC §4), so the descriptions hold a
working layout that this command checks on the real robot, one servo at a time:

1. read the present position; set the goal to it (clamped into the limits) before switching the
   torque on, so that the servo does not jump to an old goal;
2. nudge it ``--amplitude-deg`` toward **+DoF** (the servo angle ``sign(gain)·amplitude``; +servo
   angle for a servo held at 0) and back, ``--cycles`` times, at ``--speed``. The nudges stay
   inside both the description's limits and the servo's own angle limits; where the start
   leaves no room toward +, the nudges start that far back from the limit. Nudging toward +
   only, never ±, leaves no doubt about which way + is;
3. go back to the start and switch the torque off (also on Ctrl-C, SIGTERM and errors);
4. ask which joint it was (Enter = as described, or a joint name or its number in the list;
   ``r`` nudges again, ``q`` stops and keeps the answers so far), and, for a servo coupled to a
   DoF, whether it moved toward +DoF, in step with the DoF's *reference* joint (the sensed one,
   whose motion defines +DoF; left and right mirror each other). The reference servos are
   nudged first, so that the others can be compared with them; they get no sign question.

The answers are written to a user description (``--out``; by default the ``--robot`` file
itself if it is yours, else a copy in the current directory; never a packaged file):
a joint keeps its DoF, gain and limits and takes the ID that was found to drive it (the sensed
IDs follow their joints); a servo that turned the wrong way gets the opposite gain and mirrored
limits [−max, −min], because a servo mounted the other way sees every joint angle negated.
Afterwards run ``firmware-tools setup`` with the new file: the angle limits in each servo's
EEPROM belong to the joint it drives.

``--yes`` is for scripts: nudge and report whether each servo followed (exit 1 if one did not),
ask nothing, write nothing. Without ``--yes`` standard input must be a terminal.
"""
from __future__ import annotations

import argparse
import math
import textwrap
import time
from datetime import datetime, timezone

from firmware_tools import descfile
from firmware_tools import fields as F
from firmware_tools.common import (Out, go_to, open_link, parse_ids, require_terminal, sigterm_as_interrupt,
                                   torque_off_on_exit)
from firmware_tools.link import DeviceError, Link, Refused, UsageError
from onboard.robot.description import RobotDescription, Servo, parse_description

DEG_PER_UNIT = math.degrees(F.RAD_PER_UNIT)
PAUSE_S = 0.3  # between nudges, so that a person sees separate motions
MAX_AMPLITUDE_DEG = 30.0


def nudge_plan(start: int, lo: int, hi: int, direction: int, amplitude: int) -> tuple[int, int]:
    """(centre, target) raw positions of a nudge ``amplitude`` units toward ``direction`` (±1)
    inside [lo, hi]: the centre is the start clamped into the limits, moved back from the limit
    when there is no room (the amplitude shrinks to the range when the range is smaller)."""
    amplitude = min(amplitude, hi - lo)
    centre = min(max(start, lo), hi)
    centre = min(centre, hi - amplitude) if direction > 0 else max(centre, lo + amplitude)
    return centre, centre + direction * amplitude


def servo_limits(link: Link, dxl_id: int, joint: Servo) -> tuple[int, int]:
    """Raw limits of ``joint``'s description entry, inside servo ``dxl_id``'s own CW/CCW limits."""
    cw, ccw = link.read(dxl_id, "cw_angle_limit"), link.read(dxl_id, "ccw_angle_limit")
    if cw == 0 and ccw == 0:
        raise UsageError(f"servo {dxl_id} is in wheel mode (both angle limits 0); run `firmware-tools setup` first")
    return max(F.deg_to_raw(math.degrees(joint.min_rad)), cw), min(F.deg_to_raw(math.degrees(joint.max_rad)), ccw)


def direction_of(joint: Servo) -> int:
    """The servo-angle sign of +DoF (+1 for a servo held at 0)."""
    return -1 if joint.dof is not None and joint.gain < 0 else 1


def nudge(link: Link, dxl_id: int, joint: Servo, args) -> dict:
    """Nudge servo ``dxl_id`` toward +DoF of ``joint``, inside ``joint``'s limits, and back;
    torque off afterwards whatever happens. What was commanded and measured, in degrees."""
    lo, hi = servo_limits(link, dxl_id, joint)
    start = link.read(dxl_id, "present_position")
    direction = direction_of(joint)
    centre, target = nudge_plan(start, lo, hi, direction, round(args.amplitude_deg / DEG_PER_UNIT))
    result = {"start_deg": round(F.raw_to_deg(start), 1), "centre_deg": round(F.raw_to_deg(centre), 1),
              "target_deg": round(F.raw_to_deg(target), 1), "moved_deg": 0.0, "followed": False, "problem": None}
    if target == centre:
        result["problem"] = f"no room to move: limits {F.raw_to_deg(lo):+.1f}..{F.raw_to_deg(hi):+.1f}°"
        return result
    home = min(max(start, lo), hi)
    move = {"timeout": args.timeout, "tolerance": args.tolerance}
    moved = []
    with torque_off_on_exit(link, [dxl_id]):
        link.write(dxl_id, "moving_speed", args.speed)
        link.write(dxl_id, "goal_position", home)  # hold still when the torque comes on
        link.write(dxl_id, "torque_enable", 1)
        at_centre = go_to(link, dxl_id, centre, **move)
        for _ in range(args.cycles):
            moved.append(go_to(link, dxl_id, target, **move) - at_centre)
            time.sleep(PAUSE_S)
            at_centre = go_to(link, dxl_id, centre, **move)
            time.sleep(PAUSE_S)
        go_to(link, dxl_id, home, **move)
    result["moved_deg"] = round(moved[0] * DEG_PER_UNIT, 1)
    # followed: every nudge went the commanded way by at least half the amplitude
    result["followed"] = all(m * direction >= 0.5 * abs(target - centre) for m in moved)
    if not result["followed"]:
        result["problem"] = (f"did not follow: moved {result['moved_deg']:+.1f}° of "
                             f"{F.raw_to_deg(target) - F.raw_to_deg(centre):+.1f}°; check its load, cable and "
                             "torque_limit (`firmware-tools health`)")
    return result


# ------------------------------------------------------------------------------ questions
class _Stop(Exception):
    """The user typed q: stop nudging, keep the answers so far."""


class Identification:
    """One run: the description, the servos to nudge, and the answers."""

    def __init__(self, robot: RobotDescription, ids: list[int], args, out: Out) -> None:
        self.robot, self.args, self.out = robot, args, out
        self.by_id = {s.id: s for s in robot.servos}
        self.by_joint = {s.joint: s for s in robot.servos}
        self.names = [s.joint for s in robot.servos]
        self.references = {self.by_id[i].joint for i in robot.sensed_ids}
        self.reference_of = {d: self.by_id[i].joint for d, i in enumerate(robot.sensed_ids)}
        self.order = sorted(ids, key=lambda i: (self.by_id[i].joint not in self.references, i))
        self.found: dict[str, int] = {}  # joint → the ID found to drive it
        self.flipped: set[int] = set()  # IDs that turned against +DoF

    def describe(self, joint: Servo) -> str:
        if joint.dof is None:
            return f"{joint.joint}, held at 0"
        dof = self.robot.dof_names[joint.dof]
        return f"{joint.joint}, {dof} {'reference' if joint.joint in self.references else f'gain {joint.gain:+g}'}"

    def toward(self, joint: Servo) -> str:
        servo = f"(servo {direction_of(joint) * self.args.amplitude_deg:+g}°)"
        return f"+ {servo}" if joint.dof is None else f"+{self.robot.dof_names[joint.dof]} {servo}"

    def ask_joint(self, dxl_id: int, described: str) -> str | None:
        """The joint that ID ``dxl_id`` drives; None: nudge again."""
        while True:
            answer = self.out.prompt(f"  which joint did ID {dxl_id} move? [Enter = {described}; a name or number "
                                     "from the list; r = again; q = stop] ")
            if answer.lower() == "q":
                raise _Stop
            if answer.lower() == "r":
                return None
            if answer == "":
                joint = described
            elif answer.isdigit() and 1 <= int(answer) <= len(self.names):
                joint = self.names[int(answer) - 1]
            elif answer in self.by_joint:
                joint = answer
            else:
                self.out.tell(f"  {answer!r} is not in the list of joints above; type its name or number")
                continue
            if self.found.get(joint, dxl_id) != dxl_id:
                self.out.tell(f"  {joint} was already found at ID {self.found[joint]}; choose another joint")
                continue
            return joint

    def ask_sign(self, joint: Servo) -> bool | None:
        """True: it moved toward +DoF; False: the other way; None: nudge again."""
        dof = self.robot.dof_names[joint.dof]
        while True:
            answer = self.out.prompt(f"  did it move toward +{dof}, in step with {self.reference_of[joint.dof]} "
                                     "(left and right mirror each other)? [Y/n; r = again; q = stop] ").lower()
            if answer in ("", "y", "yes", "n", "no"):
                return answer in ("", "y", "yes")
            if answer == "q":
                raise _Stop
            if answer == "r":
                return None
            self.out.tell("  answer y or n (r nudges again, q stops)")

    def one(self, link: Link, dxl_id: int, interactive: bool) -> dict:
        """Nudge one servo (again when asked) and, interactively, record its joint and sign."""
        described = self.by_id[dxl_id]
        joint, joint_known = described, False
        record = {"id": dxl_id, "described": described.joint}
        while True:
            self.out.tell(f"ID {dxl_id} ({self.describe(joint)}): nudging toward {self.toward(joint)} and back, "
                          f"{self.args.cycles}×")
            record.update(nudge(link, dxl_id, joint, self.args))
            self.out.tell(f"  start {record['start_deg']:+.1f}°, nudges {record['centre_deg']:+.1f}° → "
                          f"{record['target_deg']:+.1f}°: moved {record['moved_deg']:+.1f}°; back, torque off"
                          + (f"; {record['problem']}" if record["problem"] else ""))
            if not interactive:
                return record
            if not joint_known:
                answer = self.ask_joint(dxl_id, described.joint)
                if answer is None:
                    continue
                joint_known, previous, joint = True, joint, self.by_joint[answer]
                if direction_of(joint) != direction_of(previous):
                    self.out.tell(f"  {joint.joint} turns the other way for + than {previous.joint}: nudging again")
                    continue
            sign = None
            if joint.dof is not None and joint.joint not in self.references:
                sign = self.ask_sign(joint)
                if sign is None:
                    continue
            self.found[joint.joint] = dxl_id
            if sign is False:
                self.flipped.add(dxl_id)
            record.update(joint=joint.joint, reference=joint.joint in self.references,
                          sign=None if sign is None else ("as described" if sign else "flipped"))
            return record

    def edited(self, data: dict) -> tuple[dict, list[str]]:
        """The description with the answers applied, and the changes in words."""
        id_of = {s.joint: s.id for s in self.robot.servos} | self.found
        for dxl_id in set(id_of.values()):
            joints = [j for j, i in id_of.items() if i == dxl_id]
            if len(joints) > 1:  # a joint found at an ID that the description gives to a joint not identified now
                raise Refused(f"not written: ID {dxl_id} would drive both {' and '.join(joints)}; identify every ID "
                              f"involved in one run, e.g. --ids {','.join(str(self.by_joint[j].id) for j in joints)}")
        changes, servos = [], []
        for entry, joint in zip(data["servos"], self.robot.servos):
            new = dict(entry, id=id_of[joint.joint], joint=joint.joint)  # the name explicit: it no longer follows the ID
            if new["id"] != joint.id:
                changes.append(f"{joint.joint}: ID {joint.id} → {new['id']}")
            if new["id"] in self.flipped:
                new["gain"] = -joint.gain
                new["min_deg"], new["max_deg"] = -entry["max_deg"], -entry["min_deg"]
                changes.append(f"{joint.joint} (ID {new['id']}): gain {joint.gain:+g} → {-joint.gain:+g}, limits "
                               f"[{entry['min_deg']}, {entry['max_deg']}]° → [{new['min_deg']}, {new['max_deg']}]°")
            servos.append(new)
        sensed = [id_of[self.by_id[i].joint] for i in self.robot.sensed_ids]
        return dict(data, servos=sorted(servos, key=lambda e: e["id"]), sensed_ids=sensed), changes


# ------------------------------------------------------------------------------ command
def check_args(args) -> None:
    if not 0 < args.amplitude_deg <= MAX_AMPLITUDE_DEG:
        raise UsageError(f"--amplitude-deg {args.amplitude_deg:g} is out of range: use a small nudge, "
                         f"0 < amplitude ≤ {MAX_AMPLITUDE_DEG:g}°")
    if not 1 <= args.cycles <= 10:
        raise UsageError(f"--cycles {args.cycles} is out of range 1..10")
    if not 1 <= args.speed <= 1023:
        raise UsageError(f"--speed {args.speed} is out of range 1..1023 (≈0.111 rpm per unit; 0 would mean full "
                         "speed, which a nudge must not use)")


def cmd_identify(args, out: Out) -> int:
    check_args(args)
    data, source = descfile.read_data(args.robot)
    robot = parse_description(data, source)
    names = [s.joint for s in robot.servos]
    if len(set(names)) != len(names):
        twice = sorted({n for n in names if names.count(n) > 1})
        raise UsageError(f"{source}: joint names must be unique to identify joints; {', '.join(twice)} appear "
                         "more than once")
    ids = parse_ids(args.ids) if args.ids else list(robot.servo_ids)
    strangers = [i for i in ids if i not in robot.servo_ids]
    if strangers:
        raise UsageError(f"ID(s) {', '.join(map(str, strangers))} are not servos of {robot.name} ({source}); "
                         f"its servos are {', '.join(map(str, robot.servo_ids))}")
    interactive = not args.yes
    target = None
    if interactive:
        target = descfile.target_path(args.robot, args.out)  # refuse a bad --out before anything moves
        require_terminal("identify", "asks which joint moved after each nudge",
                         "pass --yes to only nudge and report (nothing is written)")
    session = Identification(robot, ids, args, out)
    records: list[dict] = []
    stopped = False
    with open_link(args) as link, sigterm_as_interrupt():
        missing = [i for i in ids if link.ping(i) is None and link.ping(i) is None]
        if missing:
            raise DeviceError(f"servo(s) {', '.join(map(str, missing))} do not answer on {link.where}; check power "
                              "and cables, or find them with `firmware-tools scan --all-bauds`")
        if interactive:
            out.tell(f"identify {robot.name} ({source}) on {link.where}; the joints:")
            out.tell(textwrap.fill("  ".join(f"{k}:{n}" for k, n in enumerate(names, 1)), 100,
                                   initial_indent="  ", subsequent_indent="  ", break_on_hyphens=False))
        with torque_off_on_exit(link, ids):
            for dxl_id in session.order:
                try:
                    records.append(session.one(link, dxl_id, interactive))
                except _Stop:
                    stopped = True
                    break
    result = {"robot": robot.name, "source": source, "servos": records, "stopped": stopped, "changes": [],
              "written": None}
    if not interactive:
        out.data(result)
        problems = [str(r["id"]) for r in records if r["problem"]]
        out.line(f"{len(records)} servo(s) nudged; problems: {', '.join(problems) or 'none'}; nothing written "
                 "(--yes); torque off")
        return 1 if problems else 0
    new_data, result["changes"] = session.edited(data)
    stamp = datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    header = (f"Robot description written by `firmware-tools identify` on {stamp} ({len(session.found)} servo(s) "
              f"identified) from: {source}.",)
    descfile.save(new_data, target, header, edited=args.robot)
    result["written"] = str(target)
    out.data(result)
    out.line("changes:" if result["changes"] else "no changes: the servos are as described")
    for change in result["changes"]:
        out.line(f"  {change}")
    out.line(f"{'stopped early; ' if stopped else ''}written {target}: use it with `onboard run --robot {target}`, "
             f"and run `firmware-tools setup --robot {target}` to write the angle limits of the joints to the servos")
    return 0


def add_parser(sub, parent: argparse.ArgumentParser) -> None:
    p = descfile.add_command(
        sub, parent, "identify", summary="nudge each servo so you can check its joint and sign; writes a description",
        doc=__doc__, robot_help="", examples=(
            "firmware-tools identify --port /dev/ttyUSB0 --robot king-spider --out my_spider.toml",
            "firmware-tools identify --port /dev/ttyUSB0 --robot my_spider.toml --ids 3,5",
            "firmware-tools identify --port /dev/ttyUSB0 --yes --json      # nudge and report only"))
    p.add_argument("--ids", help="only these servos of the description, e.g. 3,5 or 1-6 (default: all)")
    p.add_argument("--amplitude-deg", type=float, default=10.0,
                   help=f"size of a nudge in servo degrees, clamped to the limits (default 10, at most "
                        f"{MAX_AMPLITUDE_DEG:g})")
    p.add_argument("--cycles", type=int, default=2, help="nudges per servo (default 2)")
    p.add_argument("--speed", type=int, default=60,
                   help="moving_speed raw 1..1023 (≈0.111 rpm per unit; default 60 ≈ 40°/s)")
    p.add_argument("--timeout", type=float, default=3.0, help="seconds allowed per move (default 3)")
    p.add_argument("--tolerance", type=int, default=8, help="raw units counted as arrived (default 8)")
    p.add_argument("--yes", action="store_true",
                   help="no questions (stdin need not be a terminal): nudge, report, write nothing")
    p.set_defaults(func=cmd_identify)
