"""What waiting for replies costs the client's CPU (issue 15), on the lockstep virtual robot.

    python tests/onboard/robot/bus_cpu.py [TICKS]

Runs TICKS control ticks (the sensed joints and the IR read, one sync write of the initial
pose: a physics period each) against ``sim bioloid --clock lockstep`` twice, in the same run:
with onboard's bus layer as it is (replies awaited in ``select``) and with the same layer on
dynamixel_sdk's own ``readPort``, which returns at once and makes the SDK's ``rxPacket`` spin
until the reply is there (the reference: what the bus layer did before). Prints, for each,
the client's CPU (user and system) as a share of wall time, the emulator's CPU, and ticks a
second. Not a test: the figures depend on the machine.
"""
from __future__ import annotations

import json
import os
import sys
import time

import dynamixel_sdk as sdk

from onboard.robot.description import load_description
from onboard.robot.protocol import DynamixelBus, Retry, WaitingPort
from onboard.robot.robot import Robot
from onboard.runtime.virtual import VirtualRobotProcess


class SpinningPort(WaitingPort):
    """The reference: dynamixel_sdk's readPort (non-blocking, so rxPacket busy-polls)."""

    def readPort(self, length):
        return sdk.PortHandler.readPort(self, length)


def _process_cpu(pid: int) -> float:
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime


def measure(port_class, ticks: int) -> dict:
    description = load_description("king-spider")
    virtual = VirtualRobotProcess("king-spider", clock="lockstep")
    with virtual as path:
        sim_pid = virtual.process.pid
        bus = DynamixelBus(path, lockstep=True)
        bus._port = port_class(path)  # the one difference between the two measurements
        with bus:
            robot = Robot(bus, description, tick_retry=Retry(3))
            robot.check_devices()
            pose = description.initial_dof
            t0, c0, s0 = time.monotonic(), os.times(), _process_cpu(sim_pid)
            for _ in range(ticks):
                robot.read_state(alarms_ok=True)
                robot.read_ir()
                robot.command(pose)
            wall, c1, s1 = time.monotonic() - t0, os.times(), _process_cpu(sim_pid)
    return {"port": port_class.__name__, "ticks": ticks, "wall_s": round(wall, 2),
            "ticks_per_s": round(ticks / wall, 1),
            "client_user_pct": round(100 * (c1.user - c0.user) / wall, 1),
            "client_system_pct": round(100 * (c1.system - c0.system) / wall, 1),
            "emulator_pct": round(100 * (s1 - s0) / wall, 1),
            "stale_replies": bus.stale_replies, "comm_errors": bus.comm_errors}


def main() -> int:
    ticks = int(sys.argv[1]) if len(sys.argv) > 1 else 300
    results = [measure(SpinningPort, ticks), measure(WaitingPort, ticks)]
    print(json.dumps(results, indent=1))
    spin, wait = results
    ratio = (spin["client_user_pct"] + spin["client_system_pct"]) / max(
        0.1, wait["client_user_pct"] + wait["client_system_pct"])
    print(f"client CPU while waiting for replies: {ratio:.1f}x less with select than with the SDK's busy poll; "
          f"ticks/s {spin['ticks_per_s']} -> {wait['ticks_per_s']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
