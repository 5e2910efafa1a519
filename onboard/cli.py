"""The ``onboard`` command."""
from __future__ import annotations

import argparse
import sys
import textwrap
from pathlib import Path

from onboard.actions import METHODS

DEFAULT_LOG_DIR = Path("logs")
EXIT_CODES = ("exit codes: 0 done (also [q] quit); 1 stopped by the emergency key; 2 bad input (an option, a file: "
              "one line names it and the fix); 3 device or run fault (no robot, a dead bus, an overheated or jammed "
              "servo: torque is off, --resume LOG continues); 130 interrupted by Ctrl-C or SIGTERM (torque off, "
              "every complete episode kept)")
EXIT_CODES_OTHERS = "exit codes: 0 done; 2 bad input; 3 device fault (bench --robot); 130 interrupted by Ctrl-C"


def _demo_toy(args: argparse.Namespace) -> int:
    from onboard.demo import run_toy_demo

    try:
        return run_toy_demo(args.method, args.episodes, args.seed, args.log_dir, args.backend, quiet=args.quiet)
    except OSError as exc:
        print(f"onboard demo-toy: --log-dir {args.log_dir}: cannot write a log there ({exc.strerror}); give a folder "
              "you can write to", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace) -> int:
    from onboard.runtime.run import RunConfig, RunError, resumed_config, run

    options = dict(robot=args.robot, port=args.port, link=args.link, baud=args.baud, method=args.method, bf=args.bf,
                   episodes=args.episodes, max_episode_seconds=args.max_episode_seconds, seed=args.seed,
                   log_dir=args.log_dir and str(args.log_dir), auto_start=args.auto_start, clock=args.clock,
                   max_temperature=args.max_temperature, max_overloads_in_row=args.max_overloads,
                   state_source=args.state, wall_distance=args.wall_distance, agent=args.agent,
                   rt_priority=args.rt_priority, watchdog_s=args.watchdog_seconds)
    given = {key: value for key, value in options.items() if value is not None}  # the rest: RunConfig's defaults
    if args.agent and args.method is None:
        given["method"] = None  # the agent's

    def start() -> int:
        if args.resume and args.agent:  # before the log to resume is read
            raise RunError("--agent starts a new run and --resume continues one; pass one of them")
        return run(resumed_config(args.resume, given) if args.resume else RunConfig(**given), out=sys.stderr)

    return _on_the_robot("onboard run", start, "the log keeps every complete episode (--resume LOG continues)")


def _eval(args: argparse.Namespace) -> int:
    import json

    from onboard.learnt import summary_lines
    from onboard.runtime.evaluate import EvalConfig, evaluate

    config = EvalConfig(log=args.log, episode=args.episode, episodes=args.episodes, port=args.port, link=args.link,
                        baud=args.baud, clock=args.clock, auto_start=args.auto_start, log_dir=str(args.log_dir),
                        max_episode_seconds=args.max_episode_seconds)
    outcomes = []

    def evaluation() -> int:
        outcomes.append(evaluate(config))
        return outcomes[0].exit_code

    code = _on_the_robot("onboard eval", evaluation, "the evaluation log keeps every complete episode")
    if outcomes:
        outcome = outcomes[0]
        if args.json:
            print(json.dumps({"log": str(outcome.log), "source": args.log, "exit_code": code, **outcome.summary}))
        else:
            print("\n".join(summary_lines(outcome.summary, goal="the wall")))
    return code


def _export(args: argparse.Namespace) -> int:
    from onboard.formats import FormatError
    from onboard.learnt import LearntError, export, load_learnt

    try:
        learnt = load_learnt(args.log, args.episode)
        if args.out.exists() and args.out.samefile(args.log):
            raise LearntError(f"--out {args.out} is the log itself; pass another file")
        export(learnt, args.out)
    except (LearntError, FormatError, OSError) as exc:
        print(f"onboard export: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}: the {learnt.body or 'unknown body'}'s {learnt.agent.config.actions.method} learner after "
          f"{learnt.episode} episodes, from {args.log}")
    return 0


def _on_the_robot(command: str, call, interrupted: str) -> int:
    """Run ``call`` (which reaches the robot) and turn each way out into its exit status and one line."""
    from onboard.formats import FormatError
    from onboard.learnt import LearntError
    from onboard.robot.description import DescriptionError
    from onboard.robot.protocol import PortError
    from onboard.robot.robot import MissingDevices
    from onboard.runtime.run import RunError
    from onboard.runtime.virtual import SimulatorMissing

    try:
        return call()
    except KeyboardInterrupt:
        print(f"\n{command}: interrupted; {interrupted}", file=sys.stderr)
        return 130
    except (MissingDevices, PortError) as exc:  # the robot is not reachable (PortError: opening the port)
        print(f"{command}: {exc}", file=sys.stderr)
        return 3
    except (RunError, LearntError, FormatError, SimulatorMissing, DescriptionError, OSError, ValueError) as exc:
        print(f"{command}: {exc}", file=sys.stderr)
        return 2


def _bench(args: argparse.Namespace) -> int:
    from onboard import bench
    from onboard.robot.description import DescriptionError
    from onboard.robot.protocol import CommError, PortError, ServoError
    from onboard.robot.robot import MissingDevices
    from onboard.runtime.virtual import SimulatorMissing

    if not args.robot:
        names = [problem.name for problem in bench.problems()]
        unknown = [name for name in args.config or () if name not in names]
        if unknown:
            print(f"onboard bench: --config {unknown[0]}: no such problem; use one of {', '.join(names)}",
                  file=sys.stderr)
            return 2
        return bench.main(args.json, args.quick, args.config)
    try:
        return bench.robot_main(args.port, args.robot_description, args.json, args.link)
    except (DescriptionError, SimulatorMissing) as exc:
        print(f"onboard bench: {exc}", file=sys.stderr)
        return 2
    except (MissingDevices, PortError, CommError, ServoError) as exc:
        print(f"onboard bench: {exc}", file=sys.stderr)
        return 3


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="onboard",
        description="DCOB / WF-DCOB learning agent and Bioloid robot runtime (Yamaguchi et al. 2013).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n"
               "  onboard run --auto-start --episodes 3\n"
               "  onboard eval logs/king-spider-dcob-seed0-....msgpack --auto-start\n"
               "  onboard export logs/king-spider-dcob-seed0-....msgpack --out agent.msgpack\n"
               "  onboard run --port /dev/ttyUSB0 --agent agent.msgpack --episodes 20\n"
               "  onboard demo-toy --method dcob --episodes 300 --seed 0\n"
               "  onboard bench --json\n"
               "  onboard bench --robot --port /dev/ttyUSB0\n\n" + textwrap.fill(EXIT_CODES, 79),
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    demo = sub.add_parser(
        "demo-toy",
        help="learn the 2-D point-robot maze (pure numpy, seconds) and log the run",
        description="Learn the toy maze of onboard.toy: a point robot under position control must reach a goal "
                    "behind a wall. Prints progress every 25 episodes and writes a msgpack run log "
                    "(header, per-action and per-episode records, final checkpoint).",
        epilog=EXIT_CODES_OTHERS,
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
               "  onboard run --port /dev/ttyUSB0 --resume logs/king-spider-dcob-seed0-....msgpack\n\n"
               + textwrap.fill(EXIT_CODES, 79),
    )
    run.add_argument("--port", help="serial port of the USB2Dynamixel/U2D2, or of the CM-5's cable with --link cm5 "
                                    "(or any Protocol 1.0 device path); default: start the virtual robot")
    run.add_argument("--robot",
                     help="king-spider, dinosaur, sim (the virtual King Spider) or a robot description .toml; "
                          "without --port, the virtual robot is the kit whose servo and IR sensor IDs the file has "
                          "(a copy of onboard/robot/king_spider.toml is the King Spider) (default: king-spider)")
    run.add_argument("--link", choices=("direct", "cm5"),
                     help="direct: a USB2Dynamixel/U2D2 on the AX bus; cm5: the kit's CM-5/CM-510 on its serial "
                          "cable, switched to pass-through (toss) mode at start. Put the controller in manage mode "
                          "first (switch it on, press MODE until the MANAGE LED lights, press START); only a power "
                          "cycle leaves pass-through. Without --port, cm5 puts a virtual CM-5 in front of the "
                          "virtual robot (default: direct)")
    run.add_argument("--baud", type=int,
                     help="port speed in bps (default: 1000000 direct, 57600 with --link cm5)")
    run.add_argument("--method", choices=METHODS, help="action space (default: dcob; with --agent the agent's)")
    run.add_argument("--bf", help="BF-set file (default: SkyAI's 3^5 grid at {-1.7, 0, 1.7} rad, sigma 0.5)")
    run.add_argument("--episodes", type=int,
                     help="episodes in the run, resumed ones included (default: 80, the paper's King Spider protocol "
                          "of Figs. 12-14, and [q] ends the run earlier; with --resume, the log's)")
    run.add_argument("--max-episode-seconds", type=float, help="episode time limit (default: 50)")
    run.add_argument("--seed", type=int, help="seed of the agent (default: 0)")
    run.add_argument("--log-dir", type=Path, help="where the run log goes (default: logs/)")
    run.add_argument("--auto-start", action="store_true",
                     help="start every episode without the start key (scripted and test runs)")
    run.add_argument("--resume", metavar="LOG",
                     help="continue the run of this log from its last checkpoint (a run killed at any moment loses "
                          "at most the episode in progress). The robot, --method, --bf, --seed, "
                          "--max-episode-seconds, --state and --wall-distance are the log's: leave them out, or give "
                          "the log's values (another is refused); --episodes defaults to the log's; the other "
                          "options only steer the run and are as given now")
    run.add_argument("--agent", metavar="FILE",
                     help="start a new run (its own log) from a learnt agent: an agent file of `onboard export`, or a "
                          "run log (its last checkpoint), e.g. carry what the virtual robot learnt to the real one. The "
                          "learner keeps what it learnt (theta, wires) and its random generator; its episodes, and the "
                          "alpha and tau schedules, start again from 0 as in a fresh run. The header's agent_source "
                          "names the file, its SHA-256 and episode. Refused for an agent of another robot, or of "
                          "another method or BF set than --method / --bf when given")
    run.add_argument("--clock", choices=("lockstep", "realtime"),
                     help="the virtual robot's clock: lockstep runs as fast as the machine allows (default), "
                          "realtime as a real robot; ignored with --port")
    run.add_argument("--wall-distance", type=float,
                     help="the virtual robot's start: metres from the AX-S1 to the wall; before each episode the "
                          "virtual operator carries the robot back there, and it presses 'touched the wall' when the "
                          "robot does and 'fell' when it has turned over (or 'abort', for a description without a fall "
                          "penalty); ignored with --port (default: 0.4)")
    run.add_argument("--max-temperature", type=int,
                     help="a servo at this temperature (°C) pauses learning and relaxes the robot (default: 65)")
    run.add_argument("--max-overloads", type=int,
                     help="a servo overload (a jammed leg: the servo switches its torque off) ends the episode and its "
                          "torque limit is restored before the next one; this many episodes in a row that overload "
                          "before their first action is done stop the run (default: 3)")
    run.add_argument("--watchdog-seconds", type=float,
                     help="a tick whose reads fail is skipped (its goals go out with the next tick); ticks failing in "
                          "a row for this long (s of the run's 10 Hz clock) end the episode as a fault and stop the "
                          "run, with a checkpoint to resume from (default: 1.0)")
    run.add_argument("--state", choices=("measured", "commanded"),
                     help="state x from the measured joint angles (default) or from the last commanded ones")
    run.add_argument("--rt-priority", type=int,
                     help="a paced run (a robot, or --clock realtime) asks for real-time scheduling (SCHED_FIFO at "
                          "this priority, 1-99) once armed, so that other programs cannot delay its ticks; without "
                          "permission it says so and runs at normal priority; 0: do not ask (default: 20)")
    run.set_defaults(func=_run)

    evaluation = sub.add_parser(
        "eval",
        help="run a learnt motion again, greedily and without learning, on the robot or the virtual one",
        description="Load the learner of a run log's last checkpoint (or --episode N's) and run --episodes greedy "
                    "episodes: the action of highest Q at every decision (tau = 0; ties to the lowest action index), "
                    "no update, theta and traces untouched. The robot is reached exactly as `onboard run` reaches it "
                    "(without --port the virtual robot), with the same keys, safety checks and torque-off paths, "
                    "under the source run's episode settings (time limit, return floor, fall penalty, wall "
                    "distance). Writes a new log (<robot>-<method>-seed<seed>-eval-<UTC time>.msgpack) whose "
                    "header's 'evaluation' names the source log, its SHA-256 and the checkpoint's episode; prints "
                    "each episode's return, end reason and time to the wall, and the mean ± SD of the returns.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n"
               "  onboard eval logs/king-spider-dcob-seed0-....msgpack --auto-start            # the virtual robot\n"
               "  onboard eval logs/king-spider-dcob-seed0-....msgpack --episode 40 --episodes 10 --auto-start --json\n"
               "  onboard eval logs/king-spider-dcob-seed0-....msgpack --port /dev/ttyUSB0\n\n"
               + textwrap.fill(EXIT_CODES, 79),
    )
    evaluation.add_argument("log", help="a log of `onboard run` with at least one checkpoint")
    evaluation.add_argument("--episode", type=int, metavar="N",
                            help="the checkpoint after N learnt episodes (default: the log's last)")
    evaluation.add_argument("--episodes", type=int, default=5, metavar="K", help="greedy episodes to run (default: 5)")
    evaluation.add_argument("--port", help="serial port of the robot, as for `onboard run` (default: start the "
                                           "virtual robot of the log)")
    evaluation.add_argument("--link", choices=("direct", "cm5"), default="direct",
                            help="the link to the robot, as for `onboard run` (default: direct)")
    evaluation.add_argument("--baud", type=int, help="port speed in bps (default: the link's)")
    evaluation.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep",
                            help="the virtual robot's clock (default: lockstep); ignored with --port")
    evaluation.add_argument("--auto-start", action="store_true", help="start every episode without the start key")
    evaluation.add_argument("--max-episode-seconds", type=float,
                            help="episode time limit (default: the source run's)")
    evaluation.add_argument("--log-dir", type=Path, default=DEFAULT_LOG_DIR,
                            help="where the evaluation log goes (default: logs/)")
    evaluation.add_argument("--json", action="store_true",
                            help="print one JSON object (log, source, episodes, mean_return, sd_return, ...) on stdout")
    evaluation.set_defaults(func=_eval)

    export = sub.add_parser(
        "export", help="write the learner of a run log's checkpoint to an agent file (for --agent)",
        description="Write the learner of a run log's last checkpoint (or --episode N's) as an agent file "
                    "(a 'dcob-agent' msgpack document: Agent.save, plus where it came from: the log, its SHA-256, "
                    "the episode and the robot or humanoid condition). `onboard run --agent` and `sim run --agent` "
                    "start a new run from it; Agent.load reads it in Python.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n  onboard export logs/king-spider-dcob-seed0-....msgpack --out agent.msgpack\n"
               "  onboard export logs/humanoid-5dof-grid-crawl-dcob-seed0-....msgpack --episode 500 --out h.msgpack\n\n"
               + EXIT_CODES_OTHERS,
    )
    export.add_argument("log", type=Path,
                        help="a run log with at least one checkpoint (onboard run, sim run, demo-toy)")
    export.add_argument("--episode", type=int, metavar="N",
                        help="the checkpoint after N learnt episodes (default: the log's last)")
    export.add_argument("--out", type=Path, required=True, help="the agent file to write (replaced if it exists)")
    export.set_defaults(func=_export)

    bench = sub.add_parser(
        "bench",
        help="per-decision latency of the fast kernels against the numpy reference",
        description="Measure decide + Q(λ) update latency (p50/p99) of the numba core and of the dense numpy "
                    "reference in the same run, on problems of the size of the King Spider and the humanoid "
                    "conditions. Read the speed-up ratios: absolute times vary on shared machines.",
        epilog=EXIT_CODES_OTHERS,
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
    for option, least in (("episodes", 1), ("seed", 0)):
        value = getattr(args, option, None)
        if value is not None and value < least:
            print(f"onboard {args.command}: --{option} {value}: give at least {least}", file=sys.stderr)
            return 2
    try:
        return args.func(args)
    except KeyboardInterrupt:  # `onboard run` says more itself
        print(f"onboard {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
