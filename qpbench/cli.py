"""The ``qpbench`` command line: ``run``, ``export`` and ``list``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from threadpoolctl import threadpool_limits
from tqdm import tqdm

from .backends import available_backends
from .errors import QPBenchError
from .export import export_sequence
from .problem import Problem, builtin_problem_names, load_problem
from .report import write_run
from .simulate import rollout
from .solver_config import resolve_solvers, shipped_configs

SUMMARY_PRINT = ["solver", "status", "tracking_error_max", "tracking_error_final", "joint_drift_max",
                 "solve_time_median_us", "solve_time_p95_us"]


def _progress(total: int, label: str, enabled: bool):
    bar = tqdm(total=total, desc=label, unit="step", file=sys.stderr, disable=not enabled,
               mininterval=0.5, leave=False)
    return bar, (lambda k: bar.update(1))


def _load(args) -> Problem:
    return load_problem(args.problem, args.set or [])


def cmd_run(args) -> int:
    if args.record_every < 1:
        raise QPBenchError(f"--record-every must be a positive integer, got {args.record_every}")
    problem = _load(args)
    entries = resolve_solvers(args.solvers, problem.name)  # unknown names fail before any work
    out = Path(args.out) if args.out else Path("reports") / problem.name
    instance = problem.instantiate()
    rollouts, solvers = [], {}
    with threadpool_limits(limits=args.threads):
        for entry in entries:
            name = entry.label
            backend = entry.create()
            bar, tick = _progress(problem.steps + 1, f"{problem.name} / {name}", not args.quiet)
            result = rollout(problem, backend, instance=instance, on_step=tick)
            bar.close()
            rollouts.append(result)
            solvers[name] = {"backend": entry.backend, "version": backend.version(), "settings": backend.settings,
                             "threads": args.threads}
            if not result.completed:
                print(f"qpbench: {name}: {result.status} at step {result.failed_step}: {result.reason}",
                      file=sys.stderr)
    summary = write_run(out, problem, rollouts, solvers, args.threads, args.record_every)
    print(f"problem {problem.name} (hash {problem.hash[:12]}, seed {problem.seed}), {problem.steps + 1} steps")
    print(summary[SUMMARY_PRINT].to_string(index=False, float_format=lambda v: f"{v:.3g}"))
    print(f"wrote {out}/summary.csv, steps.parquet, run.json, report.md and figures/")
    return 0 if all(r.completed for r in rollouts) else 3


def cmd_export(args) -> int:
    problem = _load(args)
    total = problem.steps if args.steps is None else min(args.steps, problem.steps)
    bar, tick = _progress(total + 1, f"export {problem.name}", not args.quiet)
    with threadpool_limits(limits=args.threads):
        manifest = export_sequence(problem, args.out, steps=args.steps, on_step=tick)
    bar.close()
    print(f"wrote {manifest['steps']} QPs ({manifest['variables']} variables, {manifest['equalities']} "
          f"equalities) and manifest.json to {args.out}")
    if manifest["status"] != "solved":
        print(f"qpbench: the exact backend stopped: {manifest['status']} at step {manifest['failed_step']}: "
              f"{manifest['reason']}", file=sys.stderr)
        return 3
    return 0


def cmd_list(args) -> int:
    print("built-in problems:")
    for name in builtin_problem_names():
        problem = load_problem(name)
        print(f"  {name:20s} {problem.resolved['description']}")
    print("backends:")
    for name, target in sorted(available_backends().items()):
        print(f"  {name:20s} {target}")
        if name == "qpsolvers":
            from .backends.qpsolvers_ import installed_solvers

            print(f"  {'':20s} installed: {', '.join(installed_solvers())}")
    print("solver configurations (--solvers NAME):")
    for name in shipped_configs():
        print(f"  {name}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="qpbench", description="Benchmark solvers of time-varying QPs.")
    sub = parser.add_subparsers(dest="command", required=True)

    def common(p):
        p.add_argument("problem", help="a built-in problem name or a problem file (.toml)")
        p.add_argument("--set", action="append", metavar="KEY=VALUE",
                       help="override a problem field, e.g. --set arms.count=16 (repeatable)")
        p.add_argument("--threads", type=int, default=1, help="BLAS/OpenMP threads (default 1; recorded)")
        p.add_argument("--quiet", action="store_true", help="no progress bar")

    run = sub.add_parser("run", help="run a problem in closed loop with each solver and write a report")
    common(run)
    run.add_argument("--solvers", default="exact",
                     help="a solver configuration (file or shipped name: default, high-accuracy, low-accuracy, "
                          "paper) or comma-separated backend names (default: exact)")
    run.add_argument("--out", help="output directory (default: reports/<problem>/)")
    run.add_argument("--record-every", type=int, default=1, metavar="N",
                     help="keep every N-th step in steps.parquet (default 1: all; summaries use all)")
    run.set_defaults(func=cmd_run)

    export = sub.add_parser("export", help="write the QP sequence of a closed-loop run (exact backend)")
    common(export)
    export.add_argument("--out", required=True, help="output directory")
    export.add_argument("--steps", type=int, help="export steps 0..K only")
    export.set_defaults(func=cmd_export)

    lst = sub.add_parser("list", help="list the built-in problems and the available backends")
    lst.set_defaults(func=cmd_list)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except QPBenchError as exc:
        print(f"qpbench: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
