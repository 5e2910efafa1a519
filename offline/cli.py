"""The ``offline`` command: BF allocation and inspection."""
from __future__ import annotations

import argparse
import contextlib
import json
import sys
import warnings
from pathlib import Path

from onboard.bfset import BFSetError
from onboard.cliargs import (EXIT_BAD_INPUT, EXIT_INTERRUPTED, Parser, attach_negative_lists, number_list,
                             positive_number, whole)
from onboard.formats import FormatError

_floats, _counts, _naturals = number_list(float), number_list(int, minimum=1), number_list(int, minimum=0)
LIST_OPTIONS = ("--low", "--high", "--sigma")  # bounds that may start with a minus sign


def _alloc_grid(args: argparse.Namespace) -> int:
    from offline.alloc.grid import allocate_grid

    names = args.names.split(",") if args.names else [f"x{i}" for i in args.state_indices]
    bfset = allocate_grid(args.low, args.high, args.counts, state_dim=args.state_dim,
                          state_indices=args.state_indices, names=names, sigma=args.sigma, out=args.out)
    print(f"wrote {args.out}: {bfset.n_units} units over {', '.join(bfset.names)}")
    return 0


def _alloc_spring_damper(args: argparse.Namespace) -> int:
    from offline.alloc.spring_damper import SpringDamperConfig, allocate_to_file

    names = args.names.split(",") if args.names else [f"x{i}" for i in args.state_indices]
    config = SpringDamperConfig(max_steps=args.max_steps)
    # the bar counts the step limit of every seed; a seed that converges skips the rest of its own
    with _bar(args, len(args.seeds) * args.max_steps, "spring-damper", "step") as bar:
        bfset = allocate_to_file(args.n, args.low, args.high, seeds=args.seeds, state_dim=args.state_dim,
                                 state_indices=args.state_indices, names=names, out=args.out, config=config,
                                 on_steps=bar.update)
    p = bfset.provenance
    state = "converged" if p["converged"] else f"NOT converged within {args.max_steps} steps"
    print(f"wrote {args.out}: {bfset.n_units} units, σ = {p['sigma']:.4f} (r = {p['radius']:.4f}), best seed {p['seed']} "
          f"of {p['seeds']}, {state} after {p['steps']} steps; min centre distance {p['min_distance']:.4f}, "
          f"leftover overlap {p['overlap']:.4f}")
    return 0


def _bar(args: argparse.Namespace, total: int, desc: str, unit: str):
    """A tqdm bar (elapsed, rate, ETA) on a terminal or in a notebook; off in a pipe or with --quiet."""
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit=unit, disable=True if args.quiet else None, dynamic_ncols=True)


def _humanoid_motion(condition: str, samples: int, seed: int):
    """Random motion of the simulated humanoid; imported here because it needs PyBullet."""
    try:
        from sim.humanoid.motion import humanoid_random_motion
    except ImportError as exc:
        raise ValueError(f"--humanoid needs the simulator ({exc}); install it with `pip install -e .[sim]`") from exc
    return humanoid_random_motion(samples, seed=seed, condition=condition)


def _alloc_em(args: argparse.Namespace) -> int:
    from offline.alloc.em_ngnet import allocate_em_to_file
    from offline.alloc.motion_data import from_run_logs, toy_maze_random_motion

    if sum(map(bool, (args.logs, args.toy_samples, args.humanoid))) != 1:
        raise ValueError("give either --logs (run logs with states and commands), --toy-samples N "
                         "or --humanoid CONDITION")
    if args.humanoid:
        from sim.conditions import condition, state_names

        cond = condition(args.humanoid)
        if args.names:
            raise ValueError("--names: the humanoid's state components are named by its condition (eq. 8)")
        data = _humanoid_motion(cond.name, args.samples, args.seed)
        names = list(state_names(cond.n_dof))  # eq. 7: the BFs read the whole reduced state
    else:
        data = from_run_logs(args.logs) if args.logs else toy_maze_random_motion(args.toy_samples, seed=args.seed)
        names = args.names.split(",") if args.names else None
    for note in data.notes:
        print(f"offline: note: {note}", file=sys.stderr)
    dim = data.x.shape[1]
    names = names or [f"x{i}" for i in range(dim)]
    if len(names) != dim:
        raise ValueError(f"--names: {len(names)} names for {dim}-dimensional states")
    with _bar(args, args.max_iter + 1, "EM", "iteration") as bar:
        def iteration(it: int, units: int, loglik: float) -> None:
            bar.set_postfix_str(f"{units} units, log-likelihood {loglik:.6g}", refresh=False)
            bar.update()

        bfset = allocate_em_to_file(data.x, data.u, data.v, n_units=args.units, seed=args.seed, state_dim=dim,
                                    state_indices=range(dim), names=names, out=args.out, max_iter=args.max_iter,
                                    provenance={"data": data.source}, on_iteration=iteration)
    p = bfset.provenance
    print(f"wrote {args.out}: {p['initial_units']} units at the start, {bfset.n_units} after EM "
          f"({p['divisions']} divisions, {p['deletions']} deletions; {len(data)} samples, "
          f"{p['iterations']} iterations{', converged' if p['converged'] else ''})")
    return 0


def _bench(args: argparse.Namespace) -> int:
    from offline import bench

    return bench.main(args.json, args.quick)


def _info(args: argparse.Namespace) -> int:
    from offline.info import describe, format_description
    from onboard.bfset import BFSet

    info = describe(BFSet.load(args.file))
    print(json.dumps(info, indent=2) if args.json else format_description(info))
    return 0


@contextlib.contextmanager
def _warnings_on_stderr():
    """Each distinct warning once, as an ``offline: warning:`` line, also when the body fails."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            yield
        finally:
            for message in dict.fromkeys(str(w.message) for w in caught):
                print(f"offline: warning: {message}", file=sys.stderr)


def _load_runs_reporting_warnings(logs: list[Path], *, actions: bool):
    from offline.logs import load_runs

    with _warnings_on_stderr():
        return load_runs(logs, actions=actions)


def _curves(args: argparse.Namespace) -> int:
    from offline.curves import write_report

    runs = _load_runs_reporting_warnings(args.logs, actions=False)
    with _warnings_on_stderr():
        try:
            paths = write_report(runs, args.out, time_constant=args.time_constant, last=args.last,
                                 reference=args.reference)
        except OSError as exc:
            where = exc.filename if exc.filename is not None else args.out
            raise ValueError(f"{where}: {exc.strerror or exc}; check the path and its permissions") from exc
    print(f"{len(runs)} runs from {len(runs.conditions)} condition(s); wrote:")
    for row in runs.evaluations.itertuples():
        print(f"left out the evaluation log {row.path} (greedy episodes of {row.source} after {row.checkpoint_episode} "
              f"episodes: return {row.mean_ret:.3f} ± {row.sd_ret:.3f} over {row.episodes})", file=sys.stderr)
    for path in paths:
        print(path)
    return 0


def _export(args: argparse.Namespace) -> int:
    from offline.logs import write_csv

    runs = _load_runs_reporting_warnings(args.logs, actions=args.actions)
    try:
        paths = write_csv(runs, args.csv, actions=args.actions)
    except OSError as exc:
        raise ValueError(f"--csv {args.csv}: {exc.strerror or exc}; check the path and its permissions") from exc
    print(f"{len(runs)} runs, {len(runs.episodes)} episodes; wrote:")
    for path in paths:
        print(path)
    return 0


def _compact(args: argparse.Namespace) -> int:
    from offline.compact import compact_logs
    from offline.logs import find_logs

    try:
        results = compact_logs([path for path, _ in find_logs(args.logs)], args.out)
    except OSError as exc:
        where = exc.filename if exc.filename is not None else args.out
        raise ValueError(f"{where}: {exc.strerror or exc}; check the path and its permissions") from exc
    for r in results:
        dropped = ", ".join(f"{n} {kind}" for kind, n in sorted(r.dropped.items())) or "nothing"
        cut = f" (the source is cut off: {r.problem})" if r.problem else ""
        print(f"{r.target}: {r.kept} records kept, dropped {dropped}; {r.source_bytes / 1e6:.2f} MB -> "
              f"{r.target_bytes / 1e6:.3f} MB{cut}")
    shared = sorted({r.shared_bfset for r in results if r.shared_bfset is not None})
    for path in shared:
        print(f"{path}: the BF set their headers refer to, written once ({path.stat().st_size / 1e6:.3f} MB)")
    total = sum(r.target_bytes for r in results) + sum(path.stat().st_size for path in shared)
    print(f"{len(results)} logs compacted into {args.out} ({total / 1e6:.3f} MB in all)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="offline",
        description="Offline tools: BF-set allocation (grid, spring-damper, EM dynamics-based), inspection, "
                    "speed benchmark, learning curves and CSV export of run logs.",
        epilog="examples:\n"
               "  offline alloc grid --low=-1.7,-1.7 --high=1.7,1.7 --counts 3,3 --state-dim 2 "
               "--state-indices 0,1 --names q0,q1 -o bf.msgpack\n"
               "  offline alloc spring-damper --low=-1.57,-1.57,-1.57,-2.45,-3.14 --high=3.14,1.57,1.57,0.18,3.14 "
               "--n 300 --state-dim 21 --state-indices 5,6,7,8,9 -o 5dof-sprdmp.msgpack\n"
               "  offline alloc em --humanoid 5dof-dyn --samples 50000 --units 200 -o 5dof-dyn.msgpack\n"
               "  offline info bf.msgpack --json\n"
               "  offline curves logs/ --out report/\n"
               "  offline compact logs/5dof-grid-crawl-*.msgpack --out notebooks/data/fig8/5dof-grid-crawl/\n"
               "  offline export logs/ --csv tables/ --actions\n"
               "Lists of bounds take '--low=-1,-2' or '--low -1,-2'.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    alloc = sub.add_parser("alloc", help="allocate a BF set and write it to a file",
                           description="Allocate a BF set and write a versioned BF-set file.")
    methods = alloc.add_subparsers(dest="method", required=True, metavar="METHOD")
    grid = methods.add_parser("grid", help="grid allocation (Sect. 6.1)",
                              description="N points per dimension over a box; σ_d = 0.375 × spacing unless --sigma.")
    grid.add_argument("--low", type=_floats, required=True, help="comma-separated lower bounds, one per dimension")
    grid.add_argument("--high", type=_floats, required=True, help="comma-separated upper bounds")
    grid.add_argument("--counts", type=_counts, required=True, help="comma-separated points per dimension")
    grid.add_argument("--state-dim", type=whole(), required=True, help="length of the full state vector")
    grid.add_argument("--state-indices", type=_naturals, required=True,
                      help="comma-separated state components the BFs read")
    grid.add_argument("--names", help="comma-separated names of those components (default x<i>)")
    grid.add_argument("--sigma", type=_floats, help="comma-separated std per dimension (default: automatic rule)")
    grid.add_argument("-o", "--out", type=Path, required=True, help="output BF-set file (.msgpack)")
    grid.set_defaults(func=_alloc_grid)
    spring = methods.add_parser(
        "spring-damper", help="spring-damper allocation (Sect. 6.2)",
        description="N isotropic BFs spread by spring-damper pseudo-dynamics within the box (SkyAI's constants); "
                    "several seeds, the one with the largest minimum centre distance is kept.")
    for name, kind, text in (("--low", _floats, "comma-separated lower bounds (e.g. joint minima)"),
                             ("--high", _floats, "comma-separated upper bounds"),
                             ("--state-indices", _naturals, "comma-separated state components the BFs read")):
        spring.add_argument(name, type=kind, required=True, help=text)
    spring.add_argument("--n", type=whole(), required=True, help="number of BFs")
    spring.add_argument("--state-dim", type=whole(), required=True, help="length of the full state vector")
    spring.add_argument("--names", help="comma-separated names of those components (default x<i>)")
    spring.add_argument("--seeds", type=_naturals, default=[0, 1, 2], help="comma-separated seeds (default 0,1,2)")
    spring.add_argument("--max-steps", type=whole(), default=20000, help="step limit per seed (default 20000)")
    spring.add_argument("-o", "--out", type=Path, required=True, help="output BF-set file (.msgpack)")
    spring.add_argument("--quiet", action="store_true", help="no progress bar (drawn only on a terminal anyway)")
    spring.set_defaults(func=_alloc_spring_damper)
    em = methods.add_parser(
        "em", help="dynamics-based allocation: EM for the NGnet dynamics model (Sect. 6.3, eq. 7)",
        description="Fit v = sum_k (A_k [x; u] + b_k) phi_k(x) by batch EM with unit deletion and division, started "
                    "from --units units, on {x, u, v} from run logs (consecutive action records: v = dx / duration), "
                    "from random motion of the simulated humanoid or of the toy maze; write the units' centres and "
                    "covariances as a BF set.")
    em.add_argument("--logs", nargs="+", type=Path, help="run logs with per-action states and commands")
    em.add_argument("--toy-samples", type=whole(), help="instead of logs: this many samples of toy-maze random motion")
    em.add_argument("--humanoid", metavar="CONDITION",
                    help="instead of logs: random motion of the simulated humanoid in this condition's DoF "
                         "configuration (e.g. 5dof-dyn; needs pybullet): x = the state of eq. 8, u = the DoF "
                         "torques, v = the velocities one 5 ms control period later")
    em.add_argument("--samples", type=whole(), default=50000,
                    help="with --humanoid: samples, one per 5 ms control period (default 50000)")
    em.add_argument("--units", type=whole(), default=200, help="units to start from (default 200, the paper's)")
    em.add_argument("--seed", type=whole(0), default=0, help="seed of the initialisation and divisions (default 0)")
    em.add_argument("--max-iter", type=whole(), default=100, help="EM iterations at most (default 100)")
    em.add_argument("--names", help="comma-separated names of the state components (default x<i>)")
    em.add_argument("-o", "--out", type=Path, required=True, help="output BF-set file (.msgpack)")
    em.add_argument("--quiet", action="store_true",
                    help="no progress bar of the iterations (drawn only on a terminal anyway)")
    em.set_defaults(func=_alloc_em)
    info = sub.add_parser("info", help="describe a BF-set file",
                          description="Print K, dimensions, subspace names, the box, the minimum centre distance, "
                                      "d_N statistics and how the set was made.")
    info.add_argument("file", type=Path, help="a BF-set file")
    info.add_argument("--json", action="store_true", help="print JSON")
    info.set_defaults(func=_info)
    bench = sub.add_parser(
        "bench", help="allocator speed: numba kernels against plain numpy, in one run",
        description="Time one spring-damper force step for 600 BFs in 7-D and one EM iteration on 50 000 samples x "
                    "200 units, each against a straightforward numpy version measured in the same run.")
    bench.add_argument("--json", action="store_true", help="print one JSON object")
    bench.add_argument("--quick", action="store_true", help="small problems (a smoke test; figures are rough)")
    bench.set_defaults(func=_bench)
    curves = sub.add_parser(
        "curves", help="learning curves and final performance from run logs",
        description="Load run logs (files, or directories searched recursively for *.msgpack), group the runs by "
                    "condition (header 'condition', else 'task') and method, and write a report into --out: "
                    "return_curves.png (mean ± 1 SD over runs per episode, Fig. 8), smoothed_curves.png "
                    "(first-order low-pass per run, then mean ± 1 SD, Fig. 13), final_performance.png (mean ± SD "
                    "of each run's last-N-episode mean, Fig. 14), summary.csv and summary.md (with a bootstrap "
                    "95% interval of each method's difference to the best). Logs cut off mid-record are used up "
                    "to their last complete record and reported. Evaluation logs (onboard eval, sim eval: no learning) are "
                    "left out of the curves and listed, with their mean return, on standard error.")
    curves.add_argument("logs", nargs="+", type=Path, metavar="LOG_OR_DIR", help="run logs or directories of them")
    curves.add_argument("--out", type=Path, required=True, metavar="DIR", help="output directory (created)")
    curves.add_argument("--time-constant", type=positive_number, default=10.0, metavar="EPISODES",
                        help="low-pass time constant in episodes (default 10)")
    curves.add_argument("--last", type=whole(), default=10, metavar="N",
                        help="final performance = mean return of each run's last N episodes (default 10)")
    curves.add_argument("--reference", metavar="METHOD",
                        help="compare every method with this one (default: the best method of each condition)")
    curves.set_defaults(func=_curves)
    export = sub.add_parser(
        "export", help="write the tables of run logs as CSV, for analysis elsewhere",
        description="Load run logs as `offline curves` does (offline.logs.load_runs) and write their tables into "
                    "--csv: runs.csv (one row per log: path, labels, episodes, whether it was read to its end), "
                    "episodes.csv (one row per episode: run, method, condition, seed, episode, ret, steps, duration, "
                    "end_reason, alpha, tau) and, with --actions, actions.csv (one row per action: run, ..., "
                    "episode, t, action, R, duration, then the state x and the action vector u one column per "
                    "component, x0 x1 ... u0 u1 ...).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n  offline export logs/ --csv tables/\n  offline export run.msgpack --csv tables/ --actions")
    export.add_argument("logs", nargs="+", type=Path, metavar="LOG_OR_DIR", help="run logs or directories of them")
    export.add_argument("--csv", type=Path, required=True, metavar="DIR", help="output directory (created)")
    export.add_argument("--actions", action="store_true", help="also write actions.csv (large for long runs)")
    export.set_defaults(func=_export)
    compact = sub.add_parser(
        "compact", help="copy run logs with only their header and episode records (small enough for git)",
        description="Write each run log (files, or directories searched recursively for *.msgpack) into --out under "
                    "its own file name, in the same log format, keeping the header and the episode, resume and fault "
                    "records and dropping action records and checkpoints; a last 'compacted' record names the "
                    "source and its SHA-256. `offline curves`, offline.logs.load_runs and the notebooks read the "
                    "result as they read the source (the action table is empty). A compact log has no checkpoint: "
                    "it cannot be resumed or evaluated. A BF set of more than 64 kB of arrays (5-DoF-Dyn's, with full "
                    "covariances) is written once into --out as bfset-<digest>.bfset, which the headers name and "
                    "the readers load back: keep it beside the logs. An existing file in --out is replaced, never "
                    "an input.")
    compact.add_argument("logs", nargs="+", type=Path, metavar="LOG_OR_DIR", help="run logs or directories of them")
    compact.add_argument("--out", type=Path, required=True, metavar="DIR",
                         help="output directory (created); must not be an input's own folder")
    compact.set_defaults(func=_compact)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser().parse_args(attach_negative_lists(argv, LIST_OPTIONS))
    try:
        return args.func(args)
    except (BFSetError, FormatError, ValueError) as exc:
        print(f"offline: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("offline: stopped (Ctrl-C)", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
