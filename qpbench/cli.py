"""The ``qpbench`` command line: ``run``, ``export``, ``robustness``, ``sweep``, ``report``, ``list``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from threadpoolctl import threadpool_limits
from tqdm import tqdm

from .backends import available_backends
from .errors import QPBenchError
from .export import export_sequence
from .harness import closed_loop, open_loop, timer_overhead_ns
from .problem import Problem, builtin_problem_names, load_problem
from .report import render, write_run
from .solver_config import resolve_solvers, shipped_configs

SUMMARY_PRINT = ["solver", "status", "tracking_error_max", "tracking_error_final", "joint_drift_max",
                 "solve_time_median_us", "solve_time_p95_us"]
OPEN_PRINT = ["solver", "success_rate", "primal_error_rel_median", "solve_time_median_us", "iterations_mean",
              "rank_accuracy", "rank_runtime"]
MODES = ("closed-loop", "open-loop", "both")


def _bar(total: int, label: str, enabled: bool):
    return tqdm(total=total, desc=label, unit="step", file=sys.stderr, disable=not enabled, mininterval=0.5,
                leave=False)


def _load(args) -> Problem:
    return load_problem(args.problem, args.set or [])


def _theory(problem: Problem, entries, rollouts, instance):
    """Theory-vs-measured rows for ntznn/znn (linear activation) when the problem has noise in
    the dynamics channel: each is compared with a noise-free twin rollout."""
    import pandas as pd

    from .robustness import _linear
    from .simulate import rollout
    from .theory import theory_row

    noise = problem.noise
    if noise is None or noise.channel != "dynamics" or noise.model.kind not in ("constant", "linear"):
        return None
    rows = []
    for entry, run in zip(entries, rollouts):
        backend = entry.create()
        if not _linear(entry, backend):
            continue
        clean = rollout(problem, backend, instance=instance, noise=None)
        rows.append(theory_row(entry.backend, backend.settings, noise.model.kind, noise.model.amplitude, run, clean))
    return pd.DataFrame(rows) if rows else None


def cmd_run(args) -> int:
    if args.record_every < 1:
        raise QPBenchError(f"--record-every must be a positive integer, got {args.record_every}")
    problem = _load(args)
    entries = resolve_solvers(args.solvers, problem.name)  # unknown names fail before any work
    out = Path(args.out) if args.out else Path("reports") / problem.name
    instance = problem.instantiate()
    show = not args.quiet
    rollouts, open_runs, theory = [], [], None
    with threadpool_limits(limits=args.threads):
        overhead = timer_overhead_ns()
        if args.mode in ("closed-loop", "both"):
            bars = {}

            def progress(label, total):
                bars[label] = _bar(total, f"{problem.name} / {label}", show)
                return lambda k: bars[label].close() if k < 0 else bars[label].update(1)

            rollouts = closed_loop(problem, entries, instance, progress)
            for run in rollouts:
                if not run.completed:
                    where = f" at step {run.failed_step}" if run.failed_step is not None else ""
                    print(f"qpbench: {run.solver}: {run.status}{where}: {run.reason}", file=sys.stderr)
            theory = _theory(problem, entries, rollouts, instance)
        if args.mode in ("open-loop", "both"):
            if show:
                print(f"open loop: replaying the reference sequence of {problem.name} through {len(entries)} "
                      "solver(s)", file=sys.stderr)
            from .replay import default_cache_dir

            cache = None if args.no_cache else (args.cache or default_cache_dir())
            open_runs = open_loop(problem, entries, steps=args.steps, cache_dir=cache)
    solvers = {}
    for entry in entries:
        backend = entry.create()
        solvers[entry.label] = {"backend": entry.backend, "version": backend.version(),
                                "settings": backend.settings, "threads": args.threads}
    summary = write_run(out, problem, rollouts, solvers, args.threads, args.record_every, open_runs, theory,
                        overhead)
    print(f"problem {problem.name} (hash {problem.hash[:12]}, seed {problem.seed}), {problem.steps + 1} steps")
    if rollouts:
        print("closed loop:")
        print(summary[SUMMARY_PRINT].to_string(index=False, float_format=lambda v: f"{v:.3g}"))
    if open_runs:
        import pandas as pd

        table = pd.read_csv(out / "open_loop.csv")
        print("open loop:")
        print(table[OPEN_PRINT].to_string(index=False, float_format=lambda v: f"{v:.3g}"))
    print(f"wrote {out}/report.md with its tables, records and figures")
    return 0 if all(r.completed or r.status == "not-applicable" for r in rollouts) else 3


def cmd_export(args) -> int:
    problem = _load(args)
    total = problem.steps if args.steps is None else min(args.steps, problem.steps)
    bar = _bar(total + 1, f"export {problem.name}", not args.quiet)
    with threadpool_limits(limits=args.threads):
        manifest = export_sequence(problem, args.out, steps=args.steps, on_step=lambda k: bar.update(1),
                                   qp_format=args.qp_format)
    bar.close()
    print(f"wrote {manifest['steps']} QPs ({manifest['variables']} variables, {manifest['equalities']} "
          f"equalities) and manifest.json to {args.out}")
    if manifest["status"] != "solved":
        print(f"qpbench: the exact backend stopped: {manifest['status']} at step {manifest['failed_step']}: "
              f"{manifest['reason']}", file=sys.stderr)
        return 3
    return 0


def _floats(text: str, name: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise QPBenchError(f"--{name} must be comma-separated numbers, got {text!r}") from None


def cmd_robustness(args) -> int:
    from .noise import NOISE_CHANNELS, NOISE_KINDS
    from .robustness import sweep_noise, write_robustness

    problem = _load(args)
    entries = resolve_solvers(args.solvers, problem.name)
    models = [m.strip() for m in args.models.split(",") if m.strip()]
    channels = [c.strip() for c in args.channels.split(",") if c.strip()]
    for model in models:
        if model not in NOISE_KINDS:
            raise QPBenchError(f"unknown noise model {model!r}; known: {list(NOISE_KINDS)}")
    for channel in channels:
        if channel not in NOISE_CHANNELS:
            raise QPBenchError(f"unknown noise channel {channel!r}; known: {list(NOISE_CHANNELS)}")
    amplitudes = _floats(args.amplitudes, "amplitudes")
    total = len(models) * len(channels) * len(amplitudes) * len(entries)
    bar = tqdm(total=total, desc=f"robustness {problem.name}", unit="run", file=sys.stderr, disable=args.quiet)
    with threadpool_limits(limits=args.threads):
        table, theory = sweep_noise(problem, entries, models, channels, amplitudes, progress=lambda: bar.update(1))
    bar.close()
    out = Path(args.out) if args.out else Path("reports") / f"{problem.name}-robustness"
    solvers = {e.label: {"backend": e.backend, "settings": e.create().settings, "version": e.create().version(),
                         "threads": args.threads} for e in entries}
    write_robustness(out, problem, table, theory, solvers, args.threads)
    print(table[["solver", "model", "channel", "amplitude", "status", "tracking_error_max"]].to_string(
        index=False, float_format=lambda v: f"{v:.3g}"))
    if len(theory):
        print(theory.to_string(index=False, float_format=lambda v: f"{v:.3g}"))
    print(f"wrote {out}/report.md, robustness.csv and figures/")
    return 0


def cmd_sweep(args) -> int:
    import signal

    from .sweep import SweepInterrupted, count, load_sweep, pending_cells, run_sweep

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
        out = Path(args.out) if args.out else Path("reports") / f"sweep-{sweep.name}"
        todo = pending_cells(sweep, out)
        print(f"sweep {sweep.name}: {len(sweep.cells)} cells, {len(sweep.cells) - len(todo)} already done, "
              f"{len(todo)} to run ({args.executor})", file=sys.stderr)
        bar = tqdm(total=len(todo), desc=f"sweep {sweep.name}", unit="cell", file=sys.stderr, disable=args.quiet)
        interrupted = False
        try:
            results = run_sweep(sweep, out, args.executor, args.workers, args.scheduler,
                                on_cell=lambda c: bar.update(1), cells=todo, connect_timeout=args.connect_timeout)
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
        print(f"qpbench: sweep interrupted: {counts.done + counts.failed_cells} finished cell(s) kept, "
              f"{counts.interrupted} marked interrupted; run the same command again to finish", file=sys.stderr)
        return 128 + received[0]
    return 0 if counts.ok else 3


def cmd_report(args) -> int:
    path = Path(args.results)
    if (path / "sweep.json").is_file():
        from .sweep import rerender

        print(f"re-rendered {rerender(path)}")
        return 0
    if (path / "robustness.csv").is_file():
        from .robustness import render_robustness

        print(f"re-rendered {render_robustness(path)}")
        return 0
    try:
        report = render(path)
    except FileNotFoundError as exc:
        raise QPBenchError(str(exc)) from None
    print(f"re-rendered {report}")
    return 0


def cmd_bench(args) -> int:
    from .bench import run_bench

    out = Path(args.out)
    results = run_bench(out, quick=args.quick)
    print((out.with_suffix(".md")).read_text())
    print(f"wrote {out.with_suffix('.md')} and {out.with_suffix('.json')}")
    return 0 if results else 1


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
        p.add_argument("--threads", type=int, default=1, help="solver and BLAS threads (default 1; recorded)")
        p.add_argument("--quiet", action="store_true", help="no progress bar")

    solvers_help = ("a solver configuration (file or shipped name: default, high-accuracy, low-accuracy, paper) or "
                    "comma-separated backend names")
    run = sub.add_parser("run", help="compare solvers on a problem (closed loop and open-loop replay) and write a report")
    common(run)
    run.add_argument("--solvers", default="exact", help=solvers_help + " (default: exact)")
    run.add_argument("--mode", choices=MODES, default="both", help="closed-loop, open-loop or both (default)")
    run.add_argument("--out", help="output directory (default: reports/<problem>/)")
    run.add_argument("--record-every", type=int, default=1, metavar="N",
                     help="keep every N-th step in the .parquet records (default 1: all; summaries use all)")
    run.add_argument("--steps", type=int, help="open loop: replay steps 0..K of the reference sequence only")
    run.add_argument("--cache", default=None,
                     help="cache directory of the open loop's reference sequences, keyed by the problem's hash "
                          "(default: $QPBENCH_CACHE or ~/.cache/qpbench)")
    run.add_argument("--no-cache", action="store_true", help="rebuild the reference sequence, read and write no cache")
    run.set_defaults(func=cmd_run)

    export = sub.add_parser("export", help="write the QP sequence of a closed-loop run (exact solution)")
    common(export)
    export.add_argument("--out", required=True, help="output directory")
    export.add_argument("--steps", type=int, help="export steps 0..K only")
    export.add_argument("--qp-format", choices=["auto", "dense", "sparse"], default="auto",
                        help="QP files: dense (qpsolvers' Problem.save), sparse (CSC arrays), or auto "
                             "(sparse for sparse snapshots; default)")
    export.set_defaults(func=cmd_export)

    rob = sub.add_parser("robustness", help="task metrics against noise amplitude, per model and channel")
    common(rob)
    rob.add_argument("--solvers", default="paper", help=solvers_help + " (default: paper)")
    rob.add_argument("--models", default="constant,linear", help="noise models (constant, linear, uniform, gaussian)")
    rob.add_argument("--channels", default="dynamics,acceleration", help="dynamics, acceleration, measurement")
    rob.add_argument("--amplitudes", default="0.1,1,10", help="comma-separated amplitudes")
    rob.add_argument("--out", help="output directory (default: reports/<problem>-robustness/)")
    rob.set_defaults(func=cmd_robustness)

    sw = sub.add_parser("sweep", help="run the cross product of a sweep file; resumes where it stopped")
    sw.add_argument("sweep", help="the sweep file (.toml)")
    sw.add_argument("--out", help="output directory (default: reports/sweep-<name>/)")
    sw.add_argument("--executor", choices=("inprocess", "processes", "dask"), default="processes")
    sw.add_argument("--workers", type=int, default=None, help="processes or Dask workers (default: cores)")
    sw.add_argument("--scheduler", default=None, help="a Dask scheduler address tcp://HOST:PORT (implies dask)")
    sw.add_argument("--connect-timeout", type=float, default=10.0, metavar="SECONDS",
                    help="seconds to wait for the --scheduler (default 10)")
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


if __name__ == "__main__":
    sys.exit(main())
