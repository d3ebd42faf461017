"""``qpbench sweep FILE``: run the cross product of a sweep file, resuming where it stopped
(:func:`qpbench.apps.sweep.run_sweep`)."""

from __future__ import annotations

import sys
from pathlib import Path

from qpbench.cli.common import RESULTS, default_out, progress_bar, progress_options, say, shown
from qpbench.core.errors import QPBenchError


def add_parser(sub) -> None:
    """The ``sweep`` subcommand's parser."""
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
    sw.add_argument(
        "--force",
        action="store_true",
        help="write into --out even when it holds a committed reference report (qpbench.report.reference)",
    )
    progress_options(sw)
    sw.set_defaults(func=cmd_sweep)


def check_options(args) -> None:
    """``--workers`` positive, ``--connect-timeout`` a positive number of seconds."""
    if args.workers is not None and args.workers < 1:
        raise QPBenchError(f"--workers must be a positive integer, got {args.workers}")
    if not args.connect_timeout > 0:
        raise QPBenchError(f"--connect-timeout must be a positive number of seconds, got {args.connect_timeout}")


def cmd_sweep(args) -> int:
    """Run the sweep's pending cells; SIGTERM stops it as Ctrl-C does (exit 128 + the signal,
    the finished cells kept); exit status 3 when a cell failed."""
    import signal

    from qpbench.apps.sweep import SweepInterrupted, count, load_sweep, pending_cells, run_sweep
    from qpbench.engine.rundir import refuse_reference_report

    check_options(args)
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
        bar = progress_bar(len(todo), f"sweep {sweep.name}", shown(args), unit="cell")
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
                say=say,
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
