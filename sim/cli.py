"""The ``sim`` command."""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys

from onboard.cliargs import EXIT_INTERRUPTED, Parser, positive_number, whole
from sim import conditions


def _table2(args: argparse.Namespace) -> int:
    table = conditions.table2()
    if args.json:
        print(json.dumps(table, indent=2))
        return 0
    header = f"{'condition':14} {'BFs':>5} " + " ".join(f"{m:>8}" for m in conditions.TABLE2_COLUMNS)
    print(header)
    for name, row in table.items():
        if row is None:
            cond = conditions.condition(name)
            print(f"{name:14} (BF set not generated yet: `offline alloc {cond.allocator}`)")
            continue
        cells = " ".join(f"{'-' if row[m] is None else row[m]:>8}" for m in conditions.TABLE2_COLUMNS)
        print(f"{name:14} {row['bfs']:5d} {cells}")
    return 0


def _bioloid_option_problem(args: argparse.Namespace) -> str | None:
    """What is wrong with ``sim bioloid``'s options (the option and the fix), or None."""
    from sim.bioloid.robots import kit_name

    try:
        kit_name(args.robot)
    except ValueError as exc:
        return f"--robot {exc}"  # the message begins with the file or name
    if not (math.isfinite(args.control_period) and 0 < args.control_period <= 10):
        return f"--control-period {args.control_period}: give the seconds of physics per tick, 0–10 (0.1 for 10 Hz)"
    if not (math.isfinite(args.wall_distance) and 0 < args.wall_distance < 10):
        return f"--wall-distance {args.wall_distance}: give 0–10 m between the IR sensor and the wall"
    if args.seed < 0:
        return f"--seed {args.seed}: seeds are integers from 0"
    if not 0 <= args.rt_priority <= 99:
        return f"--rt-priority {args.rt_priority}: give 1–99 (SCHED_FIFO), or 0 for the normal scheduling policy"
    if args.link_dir is not None and not os.path.isdir(args.link_dir):
        return f"--link-dir {args.link_dir}: no such directory; create it, or leave --link-dir out"
    return None


def _bioloid(args: argparse.Namespace) -> int:
    from sim.bioloid.console import serve
    from sim.bioloid.faults import Faults

    problem = _bioloid_option_problem(args)
    try:
        faults = Faults.from_spec(args.faults) if args.faults else Faults()
    except ValueError as exc:
        problem = problem or f"--faults {args.faults}: {exc}"
    if problem:
        print(f"sim bioloid: {problem}", file=sys.stderr)
        return 2
    try:
        return serve(args.robot, args.clock, args.control_period, args.wall_distance, faults, args.seed,
                     args.link_dir, controller=args.controller, gui=args.gui, rt_priority=args.rt_priority)
    except OSError as exc:  # no pseudo-terminal, an unwritable link directory
        print(f"sim bioloid: the virtual robot could not start: {exc}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:  # Ctrl-C while it starts: stopped, as after it started
        return 0


def _bench(args: argparse.Namespace) -> int:
    from sim import bench

    if args.humanoid:
        return bench.humanoid_main(args.condition, args.method, args.episodes, args.json)
    return bench.main(args.json)


def _run(args: argparse.Namespace) -> int:
    from sim.commands import run_command

    return run_command(args)


def _sweep(args: argparse.Namespace) -> int:
    from sim.commands import sweep_command

    return sweep_command(args)


def _eval(args: argparse.Namespace) -> int:
    from sim.commands import eval_command

    return eval_command(args)


def _run_options(parser: argparse.ArgumentParser, defaults: dict[str, str]) -> None:
    """The options of a run that ``sim run`` and ``sim sweep`` share (None: RunConfig's default)."""
    parser.add_argument("--max-episode-seconds", type=positive_number,
                        help="end each episode after this many simulated seconds (default: the task's 20 s; "
                             "smaller for quick checks)")
    parser.add_argument("--physics-dt", type=positive_number,
                        help="physics step in s; must divide the 5 ms control period (default: the task's step, "
                             "5 ms; 1.25 ms for crawl-4dof)")
    parser.add_argument("--action-records", metavar="WHICH",
                        help="episodes whose actions are logged: all, none, every-K, last-N, or a comma list "
                             f"(default: {defaults['action_records']}: the learning's progress and the acquired "
                             "motion; an action record is about 330 bytes, 50 KB an episode of 20 s)")
    parser.add_argument("--checkpoint-every", type=whole(1), metavar="N",
                        help=f"log the learner every N episodes and after the last (default: "
                             f"{defaults['checkpoint_every']}); a resume re-runs, unlogged, the episodes since the "
                             "last checkpoint, so smaller N resumes faster and makes bigger logs (1.5 MB a "
                             "checkpoint for 5dof-grid DCOB)")
    parser.add_argument("--log-dir", default="logs", help="folder of the logs (default: logs)")
    parser.add_argument("--quiet", action="store_true",
                        help="no progress bars (they are drawn only on a terminal anyway)")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="sim",
        description="Simulated experiments of the DCOB paper (PyBullet humanoid; virtual Bioloid).",
        epilog="example:\n  sim table2 --json",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    table2 = sub.add_parser(
        "table2",
        help="Table 2 of the paper: BFs, actions and wires per condition and method",
        description="Compute Table 2 (number of BFs, DCOB/Grid actions and wire-fitting wires) from the actual "
                    "conditions and BF sets. Conditions whose BF set comes from the offline allocators are listed "
                    "as missing until their BF file exists.",
    )
    table2.add_argument("--json", action="store_true", help="print JSON (null for conditions without a BF set)")
    table2.set_defaults(func=_table2)

    bioloid = sub.add_parser(
        "bioloid", exit_codes=False,
        help="run a virtual King Spider or Dinosaur behind an emulated Dynamixel bus",
        description="Start a PyBullet Bioloid behind an emulated Dynamixel Protocol 1.0 bus on a pseudo-terminal. "
                    "The device path is the first line of standard output; open it with onboard or "
                    "firmware-tools (--port PATH) or any dynamixel_sdk program. Runs until Ctrl-C, SIGTERM or the "
                    "'quit' command. Commands on standard input switch faults at run time: unplug, plug, "
                    "faults SPEC|none, overheat ID on|off, overload ID on|off, place DISTANCE_M, carry, status. "
                    "After the first two lines (device path, IR calibration) standard output carries only "
                    "'carried' and the operator's events 'event wall' and 'event fell'.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n  sim bioloid --robot king-spider --clock realtime\n"
               "  sim bioloid --clock lockstep --faults drop=0.05,silent=13\n"
               "  sim bioloid --controller cm5        # open the printed path with --link cm5 (57600 baud)\n"
               "  sim bioloid --robot my_robot.toml   # a robot description with a kit's servo and IR IDs\n"
               "  sim bioloid --gui --clock realtime  # watch it in the PyBullet GUI (needs a display)\n\n"
               "exit codes: 0 stopped by quit, Ctrl-C or SIGTERM (Ctrl-C is how it is meant to stop);\n"
               "2 bad input (one line names the option and the fix); 3 the virtual robot could not start",
    )
    bioloid.add_argument("--robot", default="king-spider",
                         help="king-spider, dinosaur, or a robot description .toml (a copy of "
                              "onboard/robot/king_spider.toml, a user's own) with one kit's servo and IR sensor IDs: "
                              "that kit is simulated (default: king-spider)")
    bioloid.add_argument("--clock", choices=("realtime", "lockstep"), default="realtime",
                         help="realtime: physics follows the wall clock; lockstep: one control period per sync "
                              "write (default: realtime)")
    bioloid.add_argument("--control-period", type=float, default=0.1,
                         help="seconds of physics per lockstep tick (default: 0.1)")
    bioloid.add_argument("--wall-distance", type=float, default=0.4,
                         help="distance from the IR sensor to the wall in metres (default: 0.4)")
    bioloid.add_argument("--faults", metavar="SPEC",
                         help="faults at start, e.g. drop=0.1,corrupt=0.05,latency=0.002,silent=3+7; late=P (or "
                              "late_next=N) sends replies late_by seconds (default 0.1) late, past the client's timeout")
    bioloid.add_argument("--seed", type=int, default=0, help="seed of the sensor noise and faults (default: 0)")
    bioloid.add_argument("--gui", action="store_true",
                         help="show the robot live in the PyBullet GUI (needs a display: $DISPLAY; without one it "
                              "says so and exits 2); closing the window stops it")
    bioloid.add_argument("--rt-priority", type=int, default=30,
                         help="with --clock realtime, the bus's serving thread asks for real-time scheduling "
                              "(SCHED_FIFO at this priority, the physics one below; above onboard run's 20) so that "
                              "the virtual servos answer on time on a busy machine, as hardware does; without "
                              "permission it says so on standard error and runs at normal priority; 0: do not ask "
                              "(default: 30)")
    bioloid.add_argument("--link-dir", help="directory for the stable device link (default: a new temporary one)")
    bioloid.add_argument("--controller", choices=("cm5", "cm5-manage-only"),
                         help="put a virtual CM-5 in front of the bus: it starts in manage mode, enters pass-through "
                              "on 't' + Enter and relays at 57600 baud (174 us a byte); the printed path is its "
                              "serial cable. cm5-manage-only never enters pass-through (default: none, the bus "
                              "itself, as through a USB2Dynamixel)")
    bioloid.set_defaults(func=_bioloid)

    bench = sub.add_parser(
        "bench",
        help="speed of the virtual Bioloid (bus, physics, 10 Hz cycle), or with --humanoid of humanoid learning",
        description="Measure, in one run, the dynamixel_sdk round trip of a 2-byte read, the King Spider's physics "
                    "real-time factor in lockstep mode, and one full 10 Hz control cycle (5 joint reads, the IR "
                    "read, an 18-servo sync write and its physics period). With --humanoid, instead: the humanoid "
                    "learning from a fresh learner (DCOB on 5dof-grid crawling by default) in fresh processes, the "
                    "same work (two seeds) in one process and in two, and the paper's full protocol projected "
                    "from the measured speed.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n  sim bench\n  sim bench --humanoid --episodes 40\n"
               "  sim bench --humanoid --condition 7dof-sprdmp --method wf-dcob --json",
    )
    bench.add_argument("--json", action="store_true", help="print one JSON object")
    bench.add_argument("--humanoid", action="store_true",
                       help="instead, the humanoid learning with an agent in the loop: real-time factor per core, "
                            "episodes per hour per core, the speed-up of 2 processes over 1 on the same work, and the "
                            "projected core-hours of the paper's full protocol")
    bench.add_argument("--condition", default="5dof-grid", help="with --humanoid: the condition (default: 5dof-grid)")
    bench.add_argument("--method", default="dcob", help="with --humanoid: the method (default: dcob)")
    bench.add_argument("--episodes", type=whole(1), default=20,
                       help="with --humanoid: timed episodes per process and seed, from a fresh learner (default: 20)")
    bench.set_defaults(func=_bench)

    from sim.experiment import RunConfig

    defaults = {f.name: f.default for f in dataclasses.fields(RunConfig)}
    run = sub.add_parser(
        "run",
        help="learn one run on the simulated humanoid, logged and resumable",
        description="Learn one run (condition, task, method, seed) on the PyBullet humanoid and write its msgpack log "
                    "(SPEC §6): a header with the whole configuration, action records, one record per episode and "
                    "checkpoints of the learner. The log is named after the run, in --log-dir. If a complete log of "
                    "the same run is there, nothing is run; a partial one is continued with --resume auto. A run "
                    "stopped at any moment (Ctrl-C, kill) loses only the episode in progress, and its resumed "
                    "returns are bit-identical to an uninterrupted run's. On a terminal a progress bar shows the episodes, elapsed time, rate, ETA and the latest return "
                    "(--quiet turns it off).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n  sim run --condition 5dof-grid --task crawl --method dcob --episodes 2000 --seed 0\n"
               "  sim run --condition 5dof-grid --method dcob --episodes 2000 --resume auto\n"
               "  sim run --resume logs/humanoid-5dof-grid-crawl-dcob-seed0-20260101T000000Z.msgpack\n"
               "  offline curves logs/          # learning curves of the logged runs",
    )
    run.add_argument("--condition", help="a condition of Table 2 (see `sim table2`); required unless --resume LOG")
    run.add_argument("--task", help="crawl, crawl-4dof or turn (default: the condition's crawl task)")
    run.add_argument("--method", help=f"dcob, wf-dcob, grid3, grid5, wf3 or wf5, one the condition has in Table 2 "
                                      f"(default: {defaults['method']})")
    run.add_argument("--episodes", type=whole(1), help=f"episodes to learn in all, a resumed run included (default: "
                                                  f"{defaults['episodes']}; a resumed log: its own)")
    run.add_argument("--seed", type=whole(0), help=f"seed of the learner (default: {defaults['seed']})")
    run.add_argument("--resume", metavar="LOG|auto",
                     help="continue a log from its last checkpoint: LOG, or auto: this run's log in --log-dir if "
                          "there is one (else a new run). The run's options come from the log; options given must "
                          "agree with it, except --episodes (which may extend it), --action-records and "
                          "--checkpoint-every")
    run.add_argument("--agent", metavar="FILE",
                     help="start from a learnt agent: an agent file of `onboard export`, or a run log (its last "
                          "checkpoint), of the same condition, method and BF set. It keeps what it learnt (theta, "
                          "wires), its episodes and the alpha and tau schedules start from 0; the log is "
                          "<run name>-from-<FILE stem>, its header's agent_source names FILE, its SHA-256 and episode")
    _run_options(run, defaults)
    run.set_defaults(func=_run)

    sweep = sub.add_parser(
        "sweep",
        help="learn every run of conditions × tasks × methods × runs, on local processes or a Dask cluster",
        description="Run the Cartesian product of conditions, tasks, methods and runs (run r has seed r) as "
                    "independent `sim run`s: complete logs in --log-dir are skipped, partial ones continued, so a "
                    "stopped sweep is finished by running it again. Runs go to local processes (one per core, each a "
                    "fresh interpreter with its own PyBullet client) or, with --scheduler, to a Dask distributed "
                    "cluster whose workers share --log-dir (start them with --nthreads 1). Prints a line per finished "
                    "run and, at the end, per condition and method: runs done and the mean ± SD of the last-10 "
                    "return. On a terminal a bar shows the sweep's runs and, with local processes, one bar each "
                    "the episodes of the runs in progress (elapsed time, rate, ETA; --quiet turns them off).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n  sim sweep --conditions 3dof-grid,5dof-grid --methods dcob,wf-dcob,grid3 --runs 5 "
               "--episodes 300\n"
               "  dask scheduler &  dask worker tcp://127.0.0.1:8786 --nthreads 1 --nworkers 4 &\n"
               "  sim sweep --conditions 5dof-grid --runs 15 --episodes 1000 --scheduler tcp://127.0.0.1:8786",
    )
    sweep.add_argument("--conditions", required=True, help="comma-separated conditions of Table 2")
    sweep.add_argument("--methods", help="comma-separated methods (default: each condition's methods of Table 2)")
    sweep.add_argument("--tasks", help="comma-separated tasks (default: each condition's crawl task)")
    sweep.add_argument("--runs", type=whole(1), default=15, help="runs per condition, task and method (default: 15)")
    sweep.add_argument("--episodes", type=whole(1), default=defaults["episodes"],
                       help=f"episodes per run (default: {defaults['episodes']})")
    sweep.add_argument("--workers", type=whole(1), help="local processes (default: one per core)")
    sweep.add_argument("--scheduler", metavar="ADDRESS", help="a Dask scheduler, e.g. tcp://host:8786 (needs dask[distributed])")
    _run_options(sweep, defaults)
    sweep.set_defaults(func=_sweep)

    from sim.humanoid import replay  # argument definitions only: no PyBullet until a command runs
    evaluation = sub.add_parser(
        "eval", help="run a humanoid run's learnt motion again, greedily (or at a fixed --tau) and without learning",
        description="Load the learner of a `sim run` / `sim sweep` log's last checkpoint (or --episode N's) and run "
                    "--episodes episodes, greedy unless --tau is given, in the run's own environment (condition, task, "
                    "episode length, physics step): the action of highest Q at every decision (tau = 0; ties to the lowest action "
                    "index), no update. Writes <run name>-eval-<UTC time>.msgpack into --log-dir, its header naming "
                    "the source log, its SHA-256 and the checkpoint's episode, with every action recorded (for `sim "
                    "replay`); prints each episode's return, end reason and length, and the mean ± SD of the returns. "
                    "The physics is deterministic: every greedy episode of one checkpoint is the same. With --tau T "
                    "the learner acts as it learns, but at that fixed temperature and without an update: Boltzmann "
                    "selection, pi(a) proportional to exp((Q_a - max Q)/T) (eq. 6), draws seeded by --seed; it shows "
                    "what a learner does at a temperature its schedule passed or has not reached yet (the humanoid's "
                    "tau falls from 5 to 0.09 over 1 000 episodes).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n  sim eval logs/humanoid-5dof-grid-crawl-dcob-seed0-20260101T000000Z.msgpack\n"
               "  sim eval logs/humanoid-5dof-grid-crawl-dcob-seed0-20260101T000000Z.msgpack --episode 500 --json\n"
               "  sim eval LOG --episode 1000 --tau 0.3 --episodes 6 --seed 1     # Boltzmann at tau 0.3, Q frozen")
    evaluation.add_argument("log", help="a log of `sim run` or `sim sweep` with at least one checkpoint")
    evaluation.add_argument("--episode", type=whole(0), metavar="N",
                            help="the checkpoint after N learnt episodes (default: the log's last)")
    evaluation.add_argument("--episodes", type=whole(1), default=5, metavar="K", help="episodes to run (default: 5)")
    evaluation.add_argument("--tau", type=positive_number, metavar="T",
                            help="act by Boltzmann selection at this fixed temperature instead of greedily")
    evaluation.add_argument("--seed", type=whole(0), default=0,
                            help="seed of the --tau policy's draws (default: 0); a greedy evaluation draws nothing")
    evaluation.add_argument("--max-episode-seconds", type=positive_number,
                            help="episode length in simulated seconds (default: the run's)")
    evaluation.add_argument("--log-dir", default="logs", help="where the evaluation log goes (default: logs/)")
    evaluation.add_argument("--json", action="store_true",
                            help="print one JSON object (log, source, episodes, mean_return, sd_return) on stdout")
    evaluation.set_defaults(func=_eval)
    replay.add_replay_arguments(sub.add_parser("replay", help=replay.REPLAY_HELP))
    replay.add_view_arguments(sub.add_parser("view", help=replay.VIEW_HELP))
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except KeyboardInterrupt:  # the commands that write something handle it themselves
        print(f"sim {args.command}: stopped (Ctrl-C)", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
