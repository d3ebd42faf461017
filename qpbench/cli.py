"""The ``qpbench`` command line: ``run``, ``export``, ``robustness``, ``sweep``, ``report``, ``list``,
``conformance`` (defined in :mod:`qpbench.apps.testing.runner`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from threadpoolctl import threadpool_limits
from tqdm import tqdm

from qpbench.analysis.infeasibility import COLUMNS as INFEASIBLE_COLUMNS
from qpbench.apps.export import export_sequence
from qpbench.apps.orchestrate import MODES
from qpbench.backends import available_backends
from qpbench.core.budget import DEFAULT_RUN_BUDGET, DEFAULT_STEP_BUDGET, TimeBudget
from qpbench.core.errors import QPBenchError
from qpbench.core.names import path_under
from qpbench.engine.harness import Guard
from qpbench.engine.solver_config import resolve_solvers, shipped_configs
from qpbench.spec.problem import Problem, builtin_problem_names, load_problem

SUMMARY_PRINT = [
    "solver",
    "status",
    "tracking_error_max",
    "tracking_error_final",
    "task_residual_max",
    "joint_drift_max",
    "solve_time_median_us",
    "solve_time_p95_us",
    "infeasibility",
]
#: Columns of SUMMARY_PRINT printed only when a row has them (limited problems, qpbench.model.limits)
OPTIONAL_PRINT = ("task_residual_max", "infeasibility")
#: The open-loop infeasibility scores printed for a hard task (qpbench.analysis.infeasibility.COLUMNS)
INFEASIBLE_PRINT = ["solver", *INFEASIBLE_COLUMNS]
OPEN_PRINT = [
    "solver",
    "success_rate",
    "primal_error_rel_median",
    "solve_time_median_us",
    "iterations_mean",
    "rank_accuracy",
    "rank_runtime",
]


def _bar(total: int, label: str, enabled: bool):
    return tqdm(
        total=total, desc=label, unit="step", file=sys.stderr, disable=not enabled, mininterval=0.5, leave=False
    )


def default_out(name: str) -> Path:
    """``reports/<name>``, the default output of a command, after checking that it stays inside
    ``reports/`` (:func:`qpbench.core.names.path_under`; names are checked where they are read,
    this is the last guard)."""
    path_under("reports", name)
    return Path("reports") / name


def _load(args) -> Problem:
    return load_problem(args.problem, args.set or [])


def _guard(args) -> Guard:
    try:
        budget = TimeBudget(args.step_budget, args.run_budget)
    except ValueError as exc:
        raise QPBenchError(f"--step-budget / --run-budget: {exc}") from None
    return Guard(budget, bool(args.isolate))


def _cache(args) -> str | Path | None:
    """``--cache`` / ``--no-cache`` as :attr:`qpbench.apps.orchestrate.RunSpec.cache`."""
    from qpbench.apps.orchestrate import DEFAULT_CACHE

    return None if args.no_cache else (Path(args.cache) if args.cache else DEFAULT_CACHE)


def _progress(name: str, show: bool):
    """One progress bar per rollout (:data:`qpbench.apps.orchestrate.Progress`), or None when quiet."""
    if not show:
        return None
    bars = {}

    def progress(label, total):
        bars[label] = _bar(total, f"{name} / {label}", show)
        return lambda k: bars[label].close() if k < 0 else bars[label].update(1)

    return progress


def _say(message: str) -> None:
    print(message, file=sys.stderr)


def cmd_run(args) -> int:
    from qpbench.apps.orchestrate import RunSpec, execute

    problem = _load(args)
    spec = RunSpec(
        problem,
        tuple(resolve_solvers(args.solvers, problem.name)),  # unknown names fail before any work
        mode=args.mode,
        guard=_guard(args),
        threads=args.threads,
        steps=args.steps,
        record_every=args.record_every,
        cache=_cache(args),
        out=Path(args.out) if args.out else default_out(problem.name),
        force=args.force,
    )
    result = execute(spec, progress=_progress(problem.name, not args.quiet), say=_say)
    _print_run(result)
    return result.exit_status


def _print_run(result) -> None:
    """What ``qpbench run`` prints of a :class:`qpbench.apps.orchestrate.RunResult`."""
    problem = result.spec.problem
    ran = []
    if result.rollouts:
        ran.append(f"closed loop {problem.steps + 1} steps")
    if result.replays:
        ran.append(f"open loop {len(result.replays[0].result.status)} steps")
    print(f"problem {problem.name} (hash {problem.hash[:12]}, seed {problem.seed}), {', '.join(ran) or 'no steps'}")
    if result.rollouts:
        summary = result.summary
        print("closed loop:")
        shown = [c for c in SUMMARY_PRINT if c not in OPTIONAL_PRINT or _filled(summary, c)]
        print(summary[shown].to_string(index=False, float_format=lambda v: f"{v:.3g}"))
        for warning in dict.fromkeys(w for w in summary["warnings"] if w):
            print(f"qpbench: warning: {warning}", file=sys.stderr)
    if result.replays:
        print("open loop:")
        table = result.open_loop_table
        print(table[OPEN_PRINT].to_string(index=False, float_format=lambda v: f"{v:.3g}"))
        if "infeasible_steps" in table.columns and (table["infeasible_steps"].fillna(0) > 0).any():
            print("open loop, steps the reference certifies infeasible:")
            scored = table[table["infeasible_steps"].notna()]
            print(scored[INFEASIBLE_PRINT].to_string(index=False, float_format=lambda v: f"{v:.3g}"))
    for note in result.notes:
        print(f"qpbench: note: {note}", file=sys.stderr)
    print(f"wrote {result.out}/report.md with its tables, records and figures")


def _filled(frame, column: str) -> bool:
    """Whether ``frame`` has ``column`` with a value in some row (not NaN, not empty)."""
    if column not in frame.columns:
        return False
    values = frame[column]
    return bool((values.notna() & (values.astype(str) != "")).any())


def cmd_export(args) -> int:
    from qpbench.engine.rundir import OutputDirectory

    problem = _load(args)
    output = OutputDirectory(
        args.out, "export", problem.hash, force=args.force, problem_name=problem.name
    )  # checked before any work
    if output.replaces:
        print(f"qpbench: note: {output.replaces}", file=sys.stderr)
    total = problem.steps if args.steps is None else min(args.steps, problem.steps)
    bar = _bar(total + 1, f"export {problem.name}", not args.quiet)
    try:
        with threadpool_limits(limits=args.threads):
            manifest = export_sequence(
                problem,
                output.staging,
                steps=args.steps,
                on_step=lambda k: bar.update(1),
                qp_format=args.qp_format,
                run_id=output.run_id,
            )
        output.commit()
    except BaseException:
        output.discard()
        raise
    finally:
        bar.close()
    print(
        f"wrote {manifest['steps']} QPs ({manifest['variables']} variables, {manifest['equalities']} "
        f"equalities) and manifest.json to {args.out}"
    )
    if manifest["status"] != "solved":
        print(
            f"qpbench: the exact backend stopped: {manifest['status']} at step {manifest['failed_step']}: "
            f"{manifest['reason']}",
            file=sys.stderr,
        )
        return 3
    return 0


def _floats(text: str, name: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise QPBenchError(f"--{name} must be comma-separated numbers, got {text!r}") from None


def cmd_robustness(args) -> int:
    from qpbench.apps.robustness import run_robustness

    problem = _load(args)
    entries = resolve_solvers(args.solvers, problem.name)
    models = [m.strip() for m in args.models.split(",") if m.strip()]
    channels = [c.strip() for c in args.channels.split(",") if c.strip()]
    amplitudes = _floats(args.amplitudes, "amplitudes")
    out = Path(args.out) if args.out else default_out(f"{problem.name}-robustness")
    total = len(models) * len(channels) * len(amplitudes) * len(entries)
    bar = tqdm(total=total, desc=f"robustness {problem.name}", unit="run", file=sys.stderr, disable=args.quiet)
    try:
        table, theory = run_robustness(
            problem,
            entries,
            models,
            channels,
            amplitudes,
            out,
            _guard(args),
            args.threads,
            args.force,
            progress=lambda: bar.update(1),
            say=_say,
        )
    finally:
        bar.close()
    print(
        table[["solver", "model", "channel", "amplitude", "status", "tracking_error_max"]].to_string(
            index=False, float_format=lambda v: f"{v:.3g}"
        )
    )
    if len(theory):
        print(theory.to_string(index=False, float_format=lambda v: f"{v:.3g}"))
    print(f"wrote {out}/report.md, robustness.csv and figures/")
    failed = table[table["status"].isin(["failed", "diverged"])]
    for _, row in failed.iterrows():
        print(
            f"qpbench: {row['solver']} ({row['model']} noise of amplitude {row['amplitude']:g} on the "
            f"{row['channel']} channel): {row['status']}: {row['reason']}",
            file=sys.stderr,
        )
    return 3 if len(failed) else 0


def cmd_sweep(args) -> int:
    import signal

    from qpbench.apps.sweep import SweepInterrupted, count, load_sweep, pending_cells, run_sweep

    if args.workers is not None and args.workers < 1:
        raise QPBenchError(f"--workers must be a positive integer, got {args.workers}")
    if not args.connect_timeout > 0:
        raise QPBenchError(f"--connect-timeout must be a positive number of seconds, got {args.connect_timeout}")
    received = [signal.SIGINT]

    def stop(signum, frame):  # SIGTERM stops the sweep as Ctrl-C does
        received[0] = signum
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        sweep = load_sweep(args.sweep)
        out = Path(args.out) if args.out else default_out(f"sweep-{sweep.name}")
        todo = pending_cells(sweep, out)
        print(
            f"sweep {sweep.name}: {len(sweep.cells)} cells, {len(sweep.cells) - len(todo)} already done, "
            f"{len(todo)} to run ({args.executor})",
            file=sys.stderr,
        )
        bar = tqdm(total=len(todo), desc=f"sweep {sweep.name}", unit="cell", file=sys.stderr, disable=args.quiet)
        interrupted = False
        try:
            results = run_sweep(
                sweep,
                out,
                args.executor,
                args.workers,
                args.scheduler,
                on_cell=lambda c: bar.update(1),
                cells=todo,
                connect_timeout=args.connect_timeout,
            )
        except SweepInterrupted as exc:
            results, interrupted = exc.results, True
        finally:
            bar.close()
    except KeyboardInterrupt:
        print("qpbench: sweep interrupted before any cell ran", file=sys.stderr)
        return 128 + received[0]
    finally:
        signal.signal(signal.SIGTERM, previous)
    counts = count(results)
    print(f"wrote {out}/results.csv ({len(results)} rows; {counts.describe()}) and report.md")
    if interrupted:
        print(
            f"qpbench: sweep interrupted: {counts.done + counts.failed_cells} finished cell(s) kept, "
            f"{counts.interrupted} marked interrupted; run the same command again to finish",
            file=sys.stderr,
        )
        return 128 + received[0]
    return 0 if counts.ok else 3


def cmd_report(args) -> int:
    from qpbench.apps.rerender import rerender

    print(f"re-rendered {rerender(args.results)}")
    return 0


def cmd_bench(args) -> int:
    from qpbench.apps.bench.suite import run_bench

    out = Path(args.out)
    results = run_bench(out, quick=args.quick)
    print((out.with_suffix(".md")).read_text())
    print(f"wrote {out.with_suffix('.md')} and {out.with_suffix('.json')}")
    return 0 if results else 1


def cmd_list(args) -> int:
    print("built-in problems:")
    for name in builtin_problem_names():
        problem = load_problem(name)
        print(f"  {name:20s} {problem.description}")
    print("backends:")
    from qpbench.backends import backend_class

    broken = 0
    for name, target in sorted(available_backends().items()):
        try:
            backend_class(name)
        except QPBenchError as exc:  # a plugin whose module does not import: say so, and which
            broken += 1
            print(f"  {name:20s} {target}  [does not load: {exc}]")
            continue
        print(f"  {name:20s} {target}")
        if name == "qpsolvers":
            from qpbench.backends.qpsolvers_ import installed_solvers

            print(f"  {'':20s} installed: {', '.join(installed_solvers())}")
    print("solver configurations (--solvers NAME):")
    for name in shipped_configs():
        print(f"  {name}")
    if broken:
        print(f"qpbench: warning: {broken} backend(s) do not load (see above)", file=sys.stderr)
    return 0


def guard_options(p: argparse.ArgumentParser) -> None:
    """``--isolate``, ``--step-budget``, ``--run-budget``."""
    p.add_argument(
        "--isolate",
        action="store_true",
        help="run each backend in its own worker process, so that a crash or hang in native code "
        "becomes a failed run with its reason",
    )
    p.add_argument(
        "--step-budget",
        type=float,
        default=DEFAULT_STEP_BUDGET,
        metavar="SECONDS",
        help=f"longest one solve may take (default {DEFAULT_STEP_BUDGET:g} s; recorded)",
    )
    p.add_argument(
        "--run-budget",
        type=float,
        default=DEFAULT_RUN_BUDGET,
        metavar="SECONDS",
        help=f"longest one backend's rollout or replay may take (default {DEFAULT_RUN_BUDGET:g} s; recorded)",
    )


def _count(minimum: int, what: str):
    """An argparse type: an integer >= ``minimum`` (a clear usage error otherwise, exit 2)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be {what} (>= {minimum}), got {value}")
        return value

    parse.__name__ = what  # argparse names the type in its messages
    return parse


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="qpbench", description="Benchmark solvers of time-varying QPs.")
    sub = parser.add_subparsers(dest="command", required=True)

    def common(p):
        p.add_argument("problem", help="a built-in problem name or a problem file (.toml)")
        p.add_argument(
            "--set",
            action="append",
            metavar="KEY=VALUE",
            help="override a problem field, e.g. --set arms.count=16 (repeatable)",
        )
        p.add_argument(
            "--threads",
            type=_count(1, "a positive integer"),
            default=1,
            help="solver and BLAS threads (default 1; recorded)",
        )
        p.add_argument("--quiet", action="store_true", help="no progress bar")

    solvers_help = (
        "a solver configuration (file or shipped name: default, high-accuracy, low-accuracy, paper) or "
        "comma-separated backend names"
    )
    run = sub.add_parser(
        "run", help="compare solvers on a problem (closed loop and open-loop replay) and write a report"
    )
    common(run)
    run.add_argument("--solvers", default="exact", help=solvers_help + " (default: exact)")
    run.add_argument("--mode", choices=MODES, default="both", help="closed-loop, open-loop or both (default)")
    run.add_argument("--out", help="output directory (default: reports/<problem>/)")
    run.add_argument(
        "--record-every",
        type=int,
        default=1,
        metavar="N",
        help="keep every N-th step in the .parquet records (default 1: all; summaries use all)",
    )
    run.add_argument(
        "--steps",
        type=_count(0, "a non-negative integer"),
        metavar="K",
        help="open loop: replay steps 0..K of the reference sequence only",
    )
    run.add_argument(
        "--cache",
        default=None,
        help="cache directory of the open loop's reference sequences, keyed by the problem's hash "
        "(default: $QPBENCH_CACHE or ~/.cache/qpbench)",
    )
    run.add_argument("--no-cache", action="store_true", help="rebuild the reference sequence, read and write no cache")
    run.add_argument(
        "--force",
        action="store_true",
        help="replace --out even when it holds another problem's output or files qpbench did not write",
    )
    guard_options(run)
    run.set_defaults(func=cmd_run)

    export = sub.add_parser("export", help="write the QP sequence of a closed-loop run (exact solution)")
    common(export)
    export.add_argument("--out", required=True, help="output directory")
    export.add_argument("--steps", type=_count(0, "a non-negative integer"), metavar="K", help="export steps 0..K only")
    export.add_argument(
        "--force", action="store_true", help="replace --out even when it holds another problem's export or other files"
    )
    export.add_argument(
        "--qp-format",
        choices=["auto", "dense", "sparse"],
        default="auto",
        help="QP files: dense (qpsolvers' Problem.save), sparse (CSC arrays), or auto "
        "(sparse for sparse snapshots; default)",
    )
    export.set_defaults(func=cmd_export)

    rob = sub.add_parser("robustness", help="task metrics against noise amplitude, per model and channel")
    common(rob)
    rob.add_argument("--solvers", default="paper", help=solvers_help + " (default: paper)")
    rob.add_argument("--models", default="constant,linear", help="noise models (constant, linear, uniform, gaussian)")
    rob.add_argument(
        "--channels",
        default="dynamics,acceleration",
        help="dynamics, acceleration, measurement; actuator, sensor (mujoco plant)",
    )
    rob.add_argument("--amplitudes", default="0.1,1,10", help="comma-separated amplitudes")
    rob.add_argument("--out", help="output directory (default: reports/<problem>-robustness/)")
    rob.add_argument(
        "--force", action="store_true", help="replace --out even when it holds another problem's output or other files"
    )
    guard_options(rob)
    rob.set_defaults(func=cmd_robustness)

    sw = sub.add_parser("sweep", help="run the cross product of a sweep file; resumes where it stopped")
    sw.add_argument("sweep", help="the sweep file (.toml)")
    sw.add_argument("--out", help="output directory (default: reports/sweep-<name>/)")
    sw.add_argument("--executor", choices=("inprocess", "processes", "dask"), default="processes")
    sw.add_argument("--workers", type=int, default=None, help="processes or Dask workers (default: cores)")
    sw.add_argument(
        "--scheduler",
        default=None,
        help="a Dask scheduler address tcp://HOST:PORT (implies dask); it must be trusted: its results come "
        "back as pickles, which run code when loaded (the rows are checked after)",
    )
    sw.add_argument(
        "--connect-timeout",
        type=float,
        default=10.0,
        metavar="SECONDS",
        help="seconds to wait for the --scheduler (default 10)",
    )
    sw.add_argument("--quiet", action="store_true")
    sw.set_defaults(func=cmd_sweep)

    rep = sub.add_parser("report", help="re-render report.md and the figures from saved results")
    rep.add_argument("results", help="a run, robustness or sweep output directory")
    rep.set_defaults(func=cmd_report)

    bench = sub.add_parser("bench", help="measure qpbench's own speed and its backends' (medians, ratios)")
    bench.add_argument("--out", default="reports/bench", help="output stem: writes STEM.md and STEM.json")
    bench.add_argument("--quick", action="store_true", help="fewer steps and sizes (a smoke run)")
    bench.set_defaults(func=cmd_bench)

    lst = sub.add_parser("list", help="list the built-in problems, backends and solver configurations")
    lst.set_defaults(func=cmd_list)

    from qpbench.apps.testing.runner import add_parser as add_conformance_parser  # qpbench conformance BACKEND

    add_conformance_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if getattr(args, "scheduler", None):
        args.executor = "dask"
    try:
        return args.func(args)
    except QPBenchError as exc:
        print(f"qpbench: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("qpbench: interrupted (Ctrl-C); what was finished is kept", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
