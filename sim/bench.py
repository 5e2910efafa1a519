"""``sim bench``: speed of the virtual Bioloid, all in one run.

- the bus round trip of one 2-byte read through dynamixel_sdk (return delay 0 and 250);
- the King Spider's physics real-time factor in lockstep mode (simulated s per wall s);
- one full 10 Hz control cycle in lockstep mode: read the five sensed joints and the IR,
  then sync-write 18 goal positions (which advances physics one period);
- for reference in the same run, the same cycle's physics step alone, so the bus's share
  is visible as a ratio.

``sim bench --humanoid`` (:func:`humanoid`) times humanoid learning instead, with
``sim.humanoid.bench.learning_speed`` in fresh processes: two seeds one after the other in one
process, then the same two seeds in two processes at once, and projects the core-hours of the
reproduction protocol (``sim.humanoid.protocol``: Fig. 8 and the turning task, 5 runs × 1 000
episodes) and the paper's (15 runs) from the measured speed. Each process also times its physics
alone on the same world (``physics_only_rtf``), in slices between its learning episodes so that
both see the same machine: the learning's share of the time is their ratio.
"""
from __future__ import annotations

import json
import multiprocessing
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from sim.humanoid import protocol

KING_SPIDER_SENSED = (1, 3, 7, 9, 15)  # SPEC §4: x = q at IDs 1, 3, 7, 9, 15
PAPER_RUNS = 15  # per condition and method (Sect. 7.1)
IR_ID = 100
ADDR_RETURN_DELAY, ADDR_TORQUE_ENABLE, ADDR_GOAL, ADDR_PRESENT = 5, 24, 30, 36
ADDR_IR_CENTER = 27


def _median_us(samples: list[float]) -> float:
    return float(np.median(samples) * 1e6)


def run(cycles: int = 200, reads: int = 300) -> dict:
    import dynamixel_sdk as sdk

    from sim.bioloid.server import VirtualBioloid

    report: dict = {}
    with VirtualBioloid("king-spider", clock="lockstep", control_period=0.1) as robot:
        port, packet = sdk.PortHandler(robot.port), sdk.PacketHandler(1.0)
        if not port.openPort() or not port.setBaudRate(1_000_000):
            raise RuntimeError(f"cannot open {robot.port}")
        try:
            for delay in (250, 0):
                packet.write1ByteTxRx(port, 1, ADDR_RETURN_DELAY, delay)
                samples = []
                for _ in range(reads):
                    start = time.perf_counter()
                    _, result, _ = packet.read2ByteTxRx(port, 1, ADDR_PRESENT)
                    samples.append(time.perf_counter() - start)
                    if result != sdk.COMM_SUCCESS:
                        raise RuntimeError(f"read failed: {packet.getTxRxResult(result)}")
                report[f"read_round_trip_us_delay{delay}"] = _median_us(samples)
            for dxl_id in list(range(1, 19)):
                packet.write1ByteTxRx(port, dxl_id, ADDR_RETURN_DELAY, 0)
                packet.write1ByteTxRx(port, dxl_id, ADDR_TORQUE_ENABLE, 1)
            sync = sdk.GroupSyncWrite(port, packet, ADDR_GOAL, 2)
            cycle, physics = [], []
            for i in range(cycles):
                start = time.perf_counter()
                for dxl_id in KING_SPIDER_SENSED:
                    packet.read2ByteTxRx(port, dxl_id, ADDR_PRESENT)
                packet.read1ByteTxRx(port, IR_ID, ADDR_IR_CENTER)
                sync.clearParam()
                goal = int(512 + 100 * np.sin(i / 5))
                for dxl_id in range(1, 19):
                    sync.addParam(dxl_id, [goal & 0xFF, goal >> 8])
                sync.txPacket()  # lockstep: advances physics by one control period
                cycle.append(time.perf_counter() - start)
            for _ in range(max(10, cycles // 4)):
                start = time.perf_counter()
                robot.tick()
                physics.append(time.perf_counter() - start)
        finally:
            port.closePort()
        report["control_cycle_us"] = _median_us(cycle)
        report["physics_tick_us"] = _median_us(physics)
        report["realtime_factor"] = robot.control_period / float(np.median(physics))
        report["cycle_realtime_factor"] = robot.control_period / float(np.median(cycle))
        report["bus_share_of_cycle"] = 1.0 - report["physics_tick_us"] / report["control_cycle_us"]
    return report


def main(as_json: bool) -> int:
    report = run()
    if as_json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"2-byte read round trip (dynamixel_sdk): {report['read_round_trip_us_delay250']:.0f} µs at return delay "
          f"250, {report['read_round_trip_us_delay0']:.0f} µs at return delay 0")
    print(f"King Spider physics, lockstep: {report['realtime_factor']:.1f}× real time "
          f"({report['physics_tick_us'] / 1000:.1f} ms per 0.1 s period)")
    print(f"full 10 Hz cycle (5 reads + IR + sync write + physics): {report['control_cycle_us'] / 1000:.2f} ms, "
          f"{report['cycle_realtime_factor']:.1f}× real time; the bus is {report['bus_share_of_cycle']:.0%} of it")
    return 0


def _timed_learning(job: tuple[str, str, int, int]) -> dict:
    """learning_speed in this process, and when it ended (time.time: comparable across processes)."""
    from sim.humanoid.bench import learning_speed

    condition, method, episodes, seed = job
    report = learning_speed(condition, None, method, episodes, seed)
    return {**report, "ended": time.time()}


def humanoid(condition: str = "5dof-grid", method: str = "dcob", episodes: int = 20) -> dict:
    """Learning speed per core, the speed-up of 2 processes over 1 on the same work (seeds 0 and 1,
    ``episodes`` timed episodes each after a warm-up one) and the projected protocol."""
    from sim.conditions import condition as find_condition
    from sim.humanoid.tasks import default_task, task

    max_time = task(default_task(find_condition(condition).n_dof)).max_time
    jobs = [(condition, method, episodes, seed) for seed in (0, 1)]
    spawn = multiprocessing.get_context("spawn")  # fresh interpreters: one PyBullet client each
    with ProcessPoolExecutor(1, mp_context=spawn) as pool:
        alone = list(pool.map(_timed_learning, jobs))
    with ProcessPoolExecutor(2, mp_context=spawn) as pool:
        side_by_side = list(pool.map(_timed_learning, jobs))
    simulated, cpu = sum(r["simulated_s"] for r in alone), sum(r["cpu_s"] for r in alone)
    one_process_wall = sum(r["wall_s"] for r in alone)
    # from the first timed start to the last end: the two timed spans need not start together
    two_process_wall = max(r["ended"] for r in side_by_side) - min(r["ended"] - r["wall_s"] for r in side_by_side)
    rtf = simulated / cpu
    physics_only = sum(r["physics_only_rtf"] for r in alone) / len(alone)
    physics_share = sum(r["physics_share_of_learning"] for r in alone) / len(alone)
    report = {"condition": condition, "method": method, "seeds": 2, "episodes_per_seed": episodes,
              "physics_dt": alone[0]["physics_dt"], "mean_episode_s": simulated / (2 * episodes),
              "rtf_per_core": rtf, "physics_only_rtf": physics_only, "learning_to_physics_ratio": rtf / physics_only,
              "physics_share_of_learning": physics_share, "rtf_wall_one_process": simulated / one_process_wall,
              "episodes_per_hour_per_core": 3600 * 2 * episodes / cpu,
              "full_episode_s": max_time, "full_episodes_per_hour_per_core": 3600 * rtf / max_time,
              "one_process_wall_s": one_process_wall, "two_process_wall_s": two_process_wall,
              "two_process_speedup": one_process_wall / two_process_wall, "cores": os.cpu_count()}
    report["protocol"] = _projection(report, protocol.runs_in_protocol(), len(protocol.FIG8))
    report["paper_protocol"] = _projection(report, protocol.runs_in_protocol(PAPER_RUNS), len(protocol.FIG8))
    return report


def _projection(report: dict, runs: int, panels: int) -> dict:
    """Core-hours of ``runs`` runs of ``protocol.EPISODES`` episodes at the measured speed."""
    episodes = runs * protocol.EPISODES
    return {"panels": panels, "runs": runs, "episodes_per_run": protocol.EPISODES, "episodes": episodes,
            "core_hours_full_episodes": episodes / report["full_episodes_per_hour_per_core"],
            "core_hours_measured_mean": episodes / report["episodes_per_hour_per_core"]}


def humanoid_main(condition: str, method: str, episodes: int, as_json: bool) -> int:
    from sim.experiment import RunConfig

    try:
        RunConfig(condition, method=method)  # the same checks and one-line messages as sim run
    except ValueError as exc:
        print(f"sim bench: {exc}", file=sys.stderr)
        return 2
    if episodes < 1:
        print(f"sim bench: --episodes must be at least 1, got {episodes}", file=sys.stderr)
        return 2
    r = humanoid(condition, method, episodes)
    if as_json:
        print(json.dumps(r, indent=2))
        return 0
    print(f"humanoid learning, {condition} {method}, from a fresh learner: 2 seeds x {episodes} episodes, mean "
          f"{r['mean_episode_s']:.2f} s simulated, physics step {r['physics_dt'] * 1e3:g} ms")
    print(f"real-time factor per core: {r['rtf_per_core']:.1f}x (simulated s per CPU s; "
          f"{r['rtf_wall_one_process']:.1f}x of wall time in one process)")
    print(f"physics alone (stepSimulation, the start pose held): {r['physics_only_rtf']:.1f}x; learning runs at "
          f"{r['learning_to_physics_ratio']:.2f} of it; inside the learning run the physics steps take "
          f"{r['physics_share_of_learning']:.0%} of the time (the agent and the Python around them the rest)")
    print(f"episodes per hour per core: {r['episodes_per_hour_per_core']:,.0f} at the measured mean, "
          f"{r['full_episodes_per_hour_per_core']:,.0f} of full {r['full_episode_s']:g} s episodes")
    print(f"the same work in 2 processes: {r['two_process_speedup']:.2f}x the speed of 1 process "
          f"({r['one_process_wall_s']:.1f} s vs {r['two_process_wall_s']:.1f} s; {r['cores']} cores)")
    for key, name in (("protocol", "the reproduction protocol"), ("paper_protocol", "the paper's protocol")):
        p = r[key]
        print(f"{name} ({p['panels']} panels of Fig. 8 and the turn, {p['runs']} runs x {p['episodes_per_run']:,} "
              f"episodes = {p['episodes']:,} episodes): {p['core_hours_full_episodes']:,.0f} core-hours of full "
              f"episodes, {p['core_hours_measured_mean']:,.0f} at the measured mean episode")
    return 0
