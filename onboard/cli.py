"""The ``onboard`` command."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from onboard.actions import METHODS

DEFAULT_LOG_DIR = Path("logs")


def _demo_toy(args: argparse.Namespace) -> int:
    from onboard.demo import run_toy_demo

    return run_toy_demo(args.method, args.episodes, args.seed, args.log_dir, args.backend, quiet=args.quiet)


def _run(args: argparse.Namespace) -> int:
    from onboard.robot.description import DescriptionError
    from onboard.robot.protocol import PortError
    from onboard.robot.robot import MissingDevices
    from onboard.runtime.run import RunConfig, RunError, run
    from onboard.runtime.virtual import SimulatorMissing

    config = RunConfig(robot=args.robot, port=args.port, link=args.link, baud=args.baud, method=args.method, bf=args.bf,
                       episodes=args.episodes, max_episode_seconds=args.max_episode_seconds, seed=args.seed,
                       log_dir=str(args.log_dir), auto_start=args.auto_start, resume=args.resume, clock=args.clock,
                       max_temperature=args.max_temperature, max_overloads_in_row=args.max_overloads,
                       state_source=args.state,
                       wall_distance=args.wall_distance)
    try:
        return run(config)
    except KeyboardInterrupt:
        print("\nonboard run: interrupted; torque is off, the log keeps every complete episode (--resume LOG "
              "continues)", file=sys.stderr)
        return 130
    except (MissingDevices, PortError) as exc:  # the robot is not reachable (PortError: opening the port)
        print(f"onboard run: {exc}", file=sys.stderr)
        return 3
    except (RunError, SimulatorMissing, DescriptionError, OSError, ValueError) as exc:
        print(f"onboard run: {exc}", file=sys.stderr)
        return 2


def _bench(args: argparse.Namespace) -> int:
    from onboard import bench

    if args.robot:
        return bench.robot_main(args.port, args.robot_description, args.json, args.link)
    return bench.main(args.json, args.quick, args.config)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="onboard",
        description="DCOB / WF-DCOB learning agent and Bioloid robot runtime (Yamaguchi et al. 2013).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n"
               "  onboard run --auto-start --episodes 3\n"
               "  onboard demo-toy --method dcob --episodes 300 --seed 0\n"
               "  onboard bench --json\n"
               "  onboard bench --robot --port /dev/ttyUSB0",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    demo = sub.add_parser(
        "demo-toy",
        help="learn the 2-D point-robot maze (pure numpy, seconds) and log the run",
        description="Learn the toy maze of onboard.toy: a point robot under position control must reach a goal "
                    "behind a wall. Prints progress every 25 episodes and writes a msgpack run log "
                    "(header, per-action and per-episode records, final checkpoint).",
    )
    demo.add_argument("--method", choices=METHODS, default="dcob", help="action space (default: dcob)")
    demo.add_argument("--episodes", type=int, default=300, help="number of episodes (default: 300)")
    demo.add_argument("--seed", type=int, default=0, help="seed of the agent's random generator (default: 0)")
    demo.add_argument("--log-dir", type=Path, default=DEFAULT_LOG_DIR, help="where the run log goes (default: logs/)")
    demo.add_argument("--backend", choices=("fast", "reference"), default="fast",
                      help="numba kernels or the dense numpy reference (default: fast)")
    demo.add_argument("--quiet", action="store_true", help="print only the final summary")
    demo.set_defaults(func=_demo_toy)

    run = sub.add_parser(
        "run",
        help="learn the crawling task on a Bioloid (real, or the virtual one) at 10 Hz",
        description="DCOB Q(lambda) on a tethered Bioloid (Sect. 7.2): every 0.1 s read the sensed joints and the "
                    "AX-S1 IR sensor, reward the approach to the wall (eq. 28), and send goal positions clamped to "
                    "the joint limits. Without --port the virtual King Spider (or Dinosaur) is started in its own "
                    "process (`sim bioloid`). Every run is logged to msgpack with checkpoints; --resume LOG "
                    "continues it. Operator keys (in a terminal): [s] start, [w] touched the wall, [f] fell, "
                    "[a] abort the episode (stuck; no penalty), [p] pause, [c] checkpoint, [q] quit safely, "
                    "[space] emergency torque off.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n"
               "  onboard run --auto-start --episodes 3                     # the virtual King Spider\n"
               "  onboard run --port /dev/ttyUSB0 --robot king-spider --method dcob\n"
               "  onboard run --port /dev/ttyUSB0 --link cm5               # through a CM-5 in manage mode\n"
               "  onboard run --port /dev/ttyUSB0 --resume logs/king-spider-dcob-seed0-....msgpack",
    )
    run.add_argument("--port", help="serial port of the USB2Dynamixel/U2D2, or of the CM-5's cable with --link cm5 "
                                    "(or any Protocol 1.0 device path); default: start the virtual robot")
    run.add_argument("--robot", default="king-spider",
                     help="king-spider, dinosaur, sim (the virtual King Spider) or a robot description .toml "
                          "(default: king-spider)")
    run.add_argument("--link", choices=("direct", "cm5"), default="direct",
                     help="direct: a USB2Dynamixel/U2D2 on the AX bus; cm5: the kit's CM-5/CM-510 on its serial "
                          "cable, switched to pass-through (toss) mode at start. Put the controller in manage mode "
                          "first (switch it on, press MODE until the MANAGE LED lights, press START); only a power "
                          "cycle leaves pass-through. Without --port, cm5 puts a virtual CM-5 in front of the "
                          "virtual robot (default: direct)")
    run.add_argument("--baud", type=int,
                     help="port speed in bps (default: 1000000 direct, 57600 with --link cm5)")
    run.add_argument("--method", choices=METHODS, default="dcob", help="action space (default: dcob)")
    run.add_argument("--bf", help="BF-set file (default: SkyAI's 3^5 grid at {-1.7, 0, 1.7} rad, sigma 0.5)")
    run.add_argument("--episodes", type=int, default=80,
                     help="episodes in the run, resumed ones included (default: 80, the paper's King Spider protocol "
                          "of Figs. 12-14; [q] ends the run earlier, and --resume continues it)")
    run.add_argument("--max-episode-seconds", type=float, default=50.0, help="episode time limit (default: 50)")
    run.add_argument("--seed", type=int, default=0, help="seed of the agent (default: 0)")
    run.add_argument("--log-dir", type=Path, default=DEFAULT_LOG_DIR, help="where the run log goes (default: logs/)")
    run.add_argument("--auto-start", action="store_true",
                     help="start every episode without the start key (scripted and test runs)")
    run.add_argument("--resume", metavar="LOG", help="continue the run of this log from its last checkpoint")
    run.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep",
                     help="the virtual robot's clock: lockstep runs as fast as the machine allows (default), "
                          "realtime as a real robot; ignored with --port")
    run.add_argument("--wall-distance", type=float, default=0.4,
                     help="the virtual robot's start: metres from the AX-S1 to the wall; before each episode the "
                          "virtual operator carries the robot back there, and it presses 'touched the wall' when the "
                          "robot does and 'fell' when it has turned over (or 'abort', for a description without a fall "
                          "penalty); ignored with --port (default: 0.4)")
    run.add_argument("--max-temperature", type=int, default=65,
                     help="a servo at this temperature (°C) pauses learning and relaxes the robot (default: 65)")
    run.add_argument("--max-overloads", type=int, default=3,
                     help="a servo overload (a jammed leg: the servo switches its torque off) ends the episode and its "
                          "torque limit is restored before the next one; this many episodes in a row that overload "
                          "before their first action is done stop the run (default: 3)")
    run.add_argument("--state", choices=("measured", "commanded"), default="measured",
                     help="state x from the measured joint angles (default) or from the last commanded ones")
    run.set_defaults(func=_run)

    bench = sub.add_parser(
        "bench",
        help="per-decision latency of the fast kernels against the numpy reference",
        description="Measure decide + Q(λ) update latency (p50/p99) of the numba core and of the dense numpy "
                    "reference in the same run, on problems of the size of the King Spider and the humanoid "
                    "conditions. Read the speed-up ratios: absolute times vary on shared machines.",
    )
    bench.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    bench.add_argument("--quick", action="store_true", help="short runs (a smoke test; figures are rough)")
    bench.add_argument("--config", action="append", metavar="NAME",
                       help="only this problem (repeatable); default: all")
    bench.add_argument("--robot", action="store_true",
                       help="instead: time the full control cycle (5 joint reads, the IR, a sync write) against "
                            "--port, or against the virtual robot without --port")
    bench.add_argument("--port", help="with --robot: the serial port of a real robot")
    bench.add_argument("--link", choices=("direct", "cm5"), default="direct",
                       help="with --robot: a USB2Dynamixel/U2D2 (direct), or a CM-5/CM-510 in manage mode, switched "
                            "to pass-through at 57600 baud (cm5; a virtual one without --port) (default: direct)")
    bench.add_argument("--robot-description", default="king-spider",
                       help="with --robot: king-spider, dinosaur or a .toml (default: king-spider)")
    bench.set_defaults(func=_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if getattr(args, "episodes", 1) < 1:
        print("onboard: --episodes must be at least 1", file=sys.stderr)
        return 2
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
