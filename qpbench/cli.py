"""The ``qpbench`` command line: ``run``, ``export``, ``robustness``, ``sweep``, ``report``, ``list``,
``conformance`` (run by :mod:`qpbench.apps.testing.runner`).

Parsing imports nothing heavy: the modules here import only the standard library and qpbench's
light vocabulary (:mod:`qpbench.core.catalogue`, :mod:`qpbench.core.budget`,
:mod:`qpbench.core.errors`), and each command imports what it runs once the arguments are parsed,
so that ``qpbench --help``, ``qpbench list`` and an argument error import neither numpy nor
numba, pinocchio, MuJoCo, pyarrow or matplotlib (a test holds this).
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
from pathlib import Path

from qpbench.core.budget import DEFAULT_RUN_BUDGET, DEFAULT_STEP_BUDGET
from qpbench.core.catalogue import (
    MODES,
    backend_entry_points,
    builtin_problem_names,
    config_description,
    missing_module,
    override_key_error,
    problem_description,
    problem_name_error,
    shipped_configs,
    solver_name_error,
)
from qpbench.core.errors import QPBenchError
from qpbench.core.names import path_under

#: Where a run, a robustness study or a sweep writes without ``--out``: ``qpbench-results/<name>``
#: in the working directory (ignored by git; never the checkout's committed ``reports/``).
RESULTS = Path("qpbench-results")
#: The solver configuration of ``qpbench run`` without ``--solvers`` (``solvers/quick.toml``).
DEFAULT_SOLVERS = "quick"


def default_out(name: str) -> Path:
    """``qpbench-results/<name>``, the default output of a command, after checking that it stays
    inside ``qpbench-results/`` (:func:`qpbench.core.names.path_under`; names are checked where
    they are read, this is the last guard)."""
    path_under(RESULTS, name)
    return RESULTS / name


SUMMARY_PRINT = [
    "solver",
    "status",
    "verdict",  # qpbench.analysis.verdict: the claim on the row (docs/verdicts.md)
    "tracking_error_max",
    "tracking_error_final",
    "task_residual_max",
    "joint_drift_max",
    "solve_time_median_us",
    "solve_time_p95_us",
    "infeasibility",
    "limit_violation_steps",
]
#: The real-time columns printed for a problem with a [realtime] section (qpbench.engine.realtime)
REALTIME_PRINT = ["deadline_miss_rate", "latency_p50", "latency_p99", "budget_hit_rate", "solves", "solves_skipped"]
#: Columns of SUMMARY_PRINT printed only when a row has them (limited problems, qpbench.model.limits)
OPTIONAL_PRINT = ("verdict", "task_residual_max", "infeasibility", "limit_violation_steps")
OPEN_PRINT = [
    "solver",
    "success_rate",
    "primal_error_rel_median",
    "solve_time_median_us",
    "iterations_mean",
    "rank_accuracy",
    "rank_runtime",
]


def _shown(args) -> bool:
    """Whether to draw progress bars: ``--progress``, else when stderr is a terminal, and never
    with ``--quiet``."""
    if getattr(args, "quiet", False):
        return False
    return bool(getattr(args, "progress", False)) or sys.stderr.isatty()


def _bar(total: int, label: str, enabled: bool, unit: str = "step"):
    """A progress bar on stderr (tqdm), or a disabled one."""
    from tqdm import tqdm

    return tqdm(total=total, desc=label, unit=unit, file=sys.stderr, disable=not enabled, mininterval=0.5, leave=False)


def _load(args):
    """The problem of ``args`` (:func:`qpbench.spec.problem.load_problem`) with its ``--set``."""
    from qpbench.spec.problem import check_unique_overrides, load_problem

    check_unique_overrides(args.set or [], "--set")
    return load_problem(args.problem, args.set or [])


def _guard(args):
    """The :class:`qpbench.engine.harness.Guard` of ``--step-budget``, ``--run-budget`` and ``--isolate``."""
    from qpbench.core.budget import TimeBudget
    from qpbench.engine.harness import Guard

    try:
        budget = TimeBudget(args.step_budget, args.run_budget)
    except ValueError as exc:
        raise QPBenchError(f"--step-budget / --run-budget: {exc}") from None
    return Guard(budget, bool(args.isolate))


def _resolve(args, problem):
    """``--solvers`` as solver entries (:func:`qpbench.engine.solver_config.resolve_solvers`)."""
    from qpbench.engine.solver_config import resolve_solvers

    return resolve_solvers(args.solvers, problem, command_line=True)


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
    from qpbench.apps.settings_groups import parse_groups

    problem = _load(args)
    spec = RunSpec(
        problem,
        tuple(_resolve(args, problem)),  # unknown names fail before any work
        mode=args.mode,
        guard=_guard(args),
        threads=args.threads,
        steps=args.steps,
        record_every=args.record_every,
        cache=_cache(args),
        out=Path(args.out) if args.out else default_out(problem.name),
        force=args.force,
        settings_groups=parse_groups(args.settings_groups),
    )
    result = execute(spec, progress=_progress(problem.name, _shown(args)), say=_say)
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
        if problem.realtime is not None:
            shown += REALTIME_PRINT
        print(summary[shown].to_string(index=False, float_format=lambda v: f"{v:.3g}"))
        if "verdict_reason" in summary.columns:  # why a row is not solved, with its worst violation
            for _, row in summary[summary["verdict"].fillna("solved") != "solved"].iterrows():
                print(f"  {row['solver']}: {row['verdict']}: {row['verdict_reason']}")
        for warning in dict.fromkeys(w for w in summary["warnings"] if w):
            print(f"qpbench: warning: {warning}", file=sys.stderr)
    if result.replays:
        print("open loop:")
        table = result.open_loop_table
        print(table[OPEN_PRINT].to_string(index=False, float_format=lambda v: f"{v:.3g}"))
        if "infeasible_steps" in table.columns and (table["infeasible_steps"].fillna(0) > 0).any():
            from qpbench.analysis.infeasibility import COLUMNS as INFEASIBLE_COLUMNS

            INFEASIBLE_PRINT = ["solver", *INFEASIBLE_COLUMNS]  # the scores of a hard task
            print("open loop, steps the reference certifies infeasible:")
            scored = table[table["infeasible_steps"].notna()]
            print(scored[INFEASIBLE_PRINT].to_string(index=False, float_format=lambda v: f"{v:.3g}"))
        if result.settings_groups:
            from qpbench.report.open_loop import settings_groups_text

            print("open loop, qpbenchmark's success rate (%) and shifted geometric mean of time (to the best):")
            print(settings_groups_text(result.settings_groups))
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
    from threadpoolctl import threadpool_limits

    from qpbench.apps.export import export_sequence
    from qpbench.engine.rundir import OutputDirectory

    problem = _load(args)
    output = OutputDirectory(
        args.out, "export", problem.hash, force=args.force, problem_name=problem.name
    )  # checked before any work
    if output.replaces:
        print(f"qpbench: note: {output.replaces}", file=sys.stderr)
    for stale in output.removed:
        print(f"qpbench: note: removed {stale.name}, left beside --out by a run that was killed", file=sys.stderr)
    total = problem.steps if args.steps is None else min(args.steps, problem.steps)
    bar = _bar(total + 1, f"export {problem.name}", _shown(args))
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
    entries = _resolve(args, problem)
    models = [m.strip() for m in args.models.split(",") if m.strip()]
    channels = [c.strip() for c in args.channels.split(",") if c.strip()]
    amplitudes = _floats(args.amplitudes, "amplitudes")
    out = Path(args.out) if args.out else default_out(f"{problem.name}-robustness")
    total = len(models) * len(channels) * len(amplitudes) * len(entries)
    bar = _bar(total, f"robustness {problem.name}", _shown(args), unit="run")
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
    from qpbench.engine.rundir import refuse_reference_report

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
        sweep = load_sweep(args.sweep, args.set or [], args.settings_groups)
        for warning in sweep.warnings:
            print(f"qpbench: warning: {warning}", file=sys.stderr)
        out = Path(args.out) if args.out else default_out(f"sweep-{sweep.name}")
        refuse_reference_report(out, args.force)  # before the cells done are counted
        todo = pending_cells(sweep, out)
        print(
            f"sweep {sweep.name}: {len(sweep.cells)} cells ({sum(bool(c.same_as) for c in sweep.cells)} repeat "
            f"another's result), {len(sweep.cells) - len(todo)} already done or repeated, "
            f"{len(todo)} to run ({args.executor})",
            file=sys.stderr,
        )
        bar = _bar(len(todo), f"sweep {sweep.name}", _shown(args), unit="cell")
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
                force=args.force,
                say=_say,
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
    from qpbench.engine.rundir import OutputDirectoryError, refuse_own_files

    out = Path(args.out).absolute()
    for path in (out.with_suffix(".md"), out.with_suffix(".json")):  # before minutes of timing, not after
        refuse_own_files(path)
        if path.is_dir():
            raise OutputDirectoryError(f"{path}: --out {args.out} would write this file, which is a directory")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputDirectoryError(f"{out.parent}: --out cannot be written here ({exc.strerror or exc})") from None
    if not os.access(out.parent, os.W_OK):
        raise OutputDirectoryError(f"{out.parent}: --out is not writable; choose a writable --out")
    results = run_bench(out, quick=args.quick)
    print((out.with_suffix(".md")).read_text())
    print(f"wrote {out.with_suffix('.md')} and {out.with_suffix('.json')}")
    return 0 if results else 1


def cmd_list(args) -> int:
    """The built-in problems, the registered backends and the shipped solver configurations,
    from package resources and entry-point metadata: no backend is imported unless ``--load``
    (which also lists the members of the qpsolvers family installed)."""
    print("built-in problems:")
    for name in builtin_problem_names():
        print(f"  {name:24s} {problem_description(name)}")
    print("backends:")
    broken = 0
    for entry in backend_entry_points():
        reason = missing_module(entry)
        if reason is None and args.load:
            from qpbench.backends import backend_class

            try:
                backend_class(entry.name)
            except QPBenchError as exc:  # a plugin whose module does not import: say so, and which
                reason = str(exc)
        if reason is not None:
            broken += 1
            dist = f" of the distribution {entry.dist.name!r}" if entry.dist is not None else ""
            print(f"  {entry.name:24s} {entry.value}  [does not load{dist}: {reason}]")
            continue
        print(f"  {entry.name:24s} {entry.value}")
        if entry.name == "qpsolvers" and args.load:
            from qpbench.backends.qpsolvers_ import installed_solvers

            print(f"  {'':24s} installed: {', '.join(installed_solvers())}")
    print(f"solver configurations (--solvers NAME; default: {DEFAULT_SOLVERS}):")
    for name in shipped_configs():
        print(f"  {name:24s} {config_description(name)}")
    if broken:
        print(f"qpbench: warning: {broken} backend(s) do not load (see above)", file=sys.stderr)
    return 0


def cmd_conformance(args) -> int:
    """``qpbench conformance BACKEND`` (:func:`qpbench.apps.testing.runner.cmd_conformance`)."""
    from qpbench.apps.testing.runner import cmd_conformance as conformance

    return conformance(args)


def progress_options(p: argparse.ArgumentParser) -> None:
    """``--quiet`` and ``--progress``: progress bars go to stderr when it is a terminal."""
    shown = p.add_mutually_exclusive_group()
    shown.add_argument("--quiet", action="store_true", help="no progress bars")
    shown.add_argument(
        "--progress",
        action="store_true",
        help="progress bars on stderr even when it is not a terminal (by default only on a terminal)",
    )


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
        progress_options(p)

    solvers_help = (
        f"a solver configuration (a file, or a shipped name: {', '.join(shipped_configs())}) or "
        "comma-separated backend names; a plugin as path/to/file.py:Name or package.module:Name (a Backend "
        "class or a function solve(problem, initvals=None, **settings), docs/plugins.md)"
    )
    protected = (
        "; a directory that holds a committed reference report (qpbench.report.reference) is replaced only with --force"
    )
    run = sub.add_parser(
        "run", help="compare solvers on a problem (closed loop and open-loop replay) and write a report"
    )
    common(run)
    run.add_argument(
        "--solvers",
        default=DEFAULT_SOLVERS,
        help=solvers_help + f" (default: {DEFAULT_SOLVERS}: a solver of each kind, about 90 s on the pentagram)",
    )
    run.add_argument("--mode", choices=MODES, default="both", help="closed-loop, open-loop or both (default)")
    run.add_argument("--out", help=f"output directory (default: {RESULTS}/<problem>/)")
    run.add_argument(
        "--record-every",
        type=int,
        default=None,
        metavar="N",
        help="keep every N-th step of the per-arm and per-joint records (arms.parquet) and of the open loop's "
        "accuracy metrics, and each joint's extremes (default: about 1000 steps a rollout; 1: every step); "
        "steps.parquet and the summaries use every step",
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
        "--settings-groups",
        default="default",
        metavar="GROUPS",
        help="open loop: qpbenchmark's settings groups to report success rates and shifted geometric means for, "
        "comma-separated from default, high-accuracy, low-accuracy (default: default; each other group replays "
        "the sequence again with the solvers at that group's settings)",
    )
    run.add_argument(
        "--force",
        action="store_true",
        help="replace --out even when it holds another problem's output or files qpbench did not write" + protected,
    )
    guard_options(run)
    run.set_defaults(func=cmd_run)

    export = sub.add_parser("export", help="write the QP sequence of a closed-loop run (exact solution)")
    common(export)
    export.add_argument("--out", required=True, help="output directory")
    export.add_argument("--steps", type=_count(0, "a non-negative integer"), metavar="K", help="export steps 0..K only")
    export.add_argument(
        "--force",
        action="store_true",
        help="replace --out even when it holds another problem's export or other files" + protected,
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
    rob.add_argument("--out", help=f"output directory (default: {RESULTS}/<problem>-robustness/)")
    rob.add_argument(
        "--force",
        action="store_true",
        help="replace --out even when it holds another problem's output or other files" + protected,
    )
    guard_options(rob)
    rob.set_defaults(func=cmd_robustness)

    sw = sub.add_parser("sweep", help="run the cross product of a sweep file; resumes where it stopped")
    sw.add_argument("sweep", help="the sweep file (.toml)")
    sw.add_argument("--out", help=f"output directory (default: {RESULTS}/sweep-<name>/)")
    sw.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override a problem field in every cell, after the sweep file's overrides (repeatable)",
    )
    sw.add_argument("--settings-groups", metavar="GROUPS", help="settings groups each cell also replays in open loop")
    sw.add_argument("--executor", choices=("inprocess", "processes", "dask"), default="processes")
    sw.add_argument("--workers", type=int, default=None, help="processes or Dask workers (default: cores)")
    sw.add_argument(
        "--scheduler",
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
    sw.add_argument(
        "--force",
        action="store_true",
        help="write into --out even when it holds a committed reference report (qpbench.report.reference)",
    )
    progress_options(sw)
    sw.set_defaults(func=cmd_sweep)

    rep = sub.add_parser("report", help="re-render report.md and the figures from saved results")
    rep.add_argument("results", help="a run, robustness or sweep output directory")
    rep.set_defaults(func=cmd_report)

    bench = sub.add_parser("bench", help="measure qpbench's own speed and its backends' (medians, ratios)")
    bench.add_argument(
        "--out",
        default=str(RESULTS / "bench"),
        help=f"output stem: writes STEM.md and STEM.json (default {RESULTS}/bench; the reference is reports/bench)",
    )
    bench.add_argument("--quick", action="store_true", help="fewer steps and sizes (a smoke run)")
    bench.set_defaults(func=cmd_bench)

    lst = sub.add_parser("list", help="list the built-in problems, backends and solver configurations")
    lst.add_argument(
        "--load",
        action="store_true",
        help="import every backend to check that it loads (and list the qpsolvers family's members); "
        "without it nothing is imported",
    )
    lst.set_defaults(func=cmd_list)

    conformance = sub.add_parser(
        "conformance",
        help="check a backend against the exact KKT solution on recorded sequences (no pytest needed)",
    )
    conformance.add_argument(
        "backend",
        help="a registered backend name (qpbench list shows them), or a plugin file.py:Name or package.module:Name",
    )
    conformance.add_argument(
        "--settings",
        nargs="+",
        action="extend",
        default=[],
        metavar="KEY=VALUE",
        help="backend settings, values in TOML (eps_abs=1e-9 warm_start=false)",
    )
    conformance.add_argument(
        "--steps",
        type=int,
        default=400,
        help="steps of each recorded sequence (default 400; at most the shortest built-in problem's run)",
    )
    conformance.add_argument(
        "--isolate",
        action="store_true",
        help="run each check in its own worker process, so that a crash or hang in native code fails "
        "that check with its reason (as qpbench run --isolate)",
    )
    conformance.add_argument(
        "--step-budget",
        type=float,
        default=DEFAULT_STEP_BUDGET,
        metavar="SECONDS",
        help=f"longest one solve may take (default {DEFAULT_STEP_BUDGET:g} s)",
    )
    conformance.add_argument(
        "--run-budget",
        type=float,
        default=DEFAULT_RUN_BUDGET,
        metavar="SECONDS",
        help=f"longest one check's replay (or, isolated, one check) may take (default {DEFAULT_RUN_BUDGET:g} s)",
    )
    conformance.add_argument(
        "--tolerance", type=float, default=1e-6, help="relative agreement required of static backends (1e-6)"
    )
    conformance.set_defaults(func=cmd_conformance)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command of ``argv`` (default: the process's own command line) and return its exit
    status. Called for the process's own command line (``argv`` None: the ``qpbench`` script,
    ``python -m qpbench.cli``), it ends the process once the command has written everything, even
    when a backend left a non-daemon thread running (:func:`_end_past_stray_threads`)."""
    status = _main(argv)
    if argv is None:
        _end_past_stray_threads(status)
    return status


def stray_threads() -> list[threading.Thread]:
    """The non-daemon threads still running besides the main thread: each would keep the process
    alive after the command returns."""
    main_thread = threading.main_thread()
    return [t for t in threading.enumerate() if t is not main_thread and not t.daemon and t.is_alive()]


def _end_past_stray_threads(status: int) -> None:
    """When a non-daemon thread (a backend's, a plugin's) is still running after the command
    returned, name it on stderr and end the process with ``status`` at once (``os._exit``, after
    flushing stdout and stderr): the command has written and committed all its files by then, and
    the interpreter's own exit would wait for the thread forever."""
    stray = stray_threads()
    if not stray:
        return
    names = ", ".join(repr(t.name) for t in stray)
    print(
        f"qpbench: warning: {len(stray)} non-daemon thread(s) left running (by a backend or a plugin): {names}; "
        "everything is written, so qpbench exits without waiting for them",
        file=sys.stderr,
    )
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(status)


def check_names(args) -> None:
    """The names of ``args`` checked against the catalogue before any command imports its
    modules (numpy, pinocchio, the solvers): the problem, each ``--set`` key, the ``--solvers``
    (or conformance's backend); a :class:`QPBenchError` naming the closest valid choice
    (:func:`qpbench.core.catalogue.did_you_mean`) for the first unknown one."""
    problem = getattr(args, "problem", None)
    errors = [problem_name_error(problem) if isinstance(problem, str) else None]
    errors += [override_key_error(item) for item in getattr(args, "set", None) or []]
    for spec in (getattr(args, "solvers", None), getattr(args, "backend", None)):
        errors.append(solver_name_error(spec) if isinstance(spec, str) else None)
    for error in errors:
        if error is not None:
            raise QPBenchError(error)


def _main(argv: list[str] | None) -> int:
    args = build_parser().parse_args(argv)
    if getattr(args, "scheduler", None):
        args.executor = "dask"
    try:
        check_names(args)
        return args.func(args)
    except QPBenchError as exc:
        print(f"qpbench: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("qpbench: interrupted (Ctrl-C); what was finished is kept", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
