"""``qpbench run PROBLEM``: compare solvers on a problem (closed loop and open-loop replay) and
write a report (:func:`qpbench.apps.orchestrate.execute`; printed by
:func:`qpbench.report.console.print_run`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from qpbench.cli.common import (
    DEFAULT_SOLVERS,
    RESULTS,
    count,
    default_out,
    force_option,
    guard,
    guard_options,
    load,
    problem_options,
    progress_bar,
    resolve,
    say,
    shown,
    solvers_help,
)
from qpbench.core.catalogue import MODES


def add_parser(sub) -> None:
    """The ``run`` subcommand's parser."""
    run = sub.add_parser(
        "run", help="compare solvers on a problem (closed loop and open-loop replay) and write a report"
    )
    problem_options(run)
    run.add_argument(
        "--solvers",
        default=DEFAULT_SOLVERS,
        help=solvers_help() + f" (default: {DEFAULT_SOLVERS}: a solver of each kind, about a minute on the pentagram)",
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
        type=count(0, "a non-negative integer"),
        metavar="K",
        help="open loop: replay steps 0..K of the reference sequence only",
    )
    cache_options(run)
    run.add_argument(
        "--settings-groups",
        default="default",
        metavar="GROUPS",
        help="open loop: qpbenchmark's settings groups to report success rates and shifted geometric means for, "
        "comma-separated from default, high-accuracy, low-accuracy (default: default; each other group replays "
        "the sequence again with the solvers at that group's settings)",
    )
    force_option(run, "another problem's output or files qpbench did not write")
    guard_options(run)
    run.set_defaults(func=cmd_run)


def cache_options(run: argparse.ArgumentParser) -> None:
    """``--cache DIR`` and ``--no-cache``: where the open loop's reference sequences are kept."""
    run.add_argument(
        "--cache",
        default=None,
        help="cache directory of the open loop's reference sequences, keyed by the problem's hash "
        "(default: $QPBENCH_CACHE or ~/.cache/qpbench)",
    )
    run.add_argument("--no-cache", action="store_true", help="rebuild the reference sequence, read and write no cache")


def cmd_run(args) -> int:
    """Run ``args``' problem and solvers (:class:`qpbench.apps.orchestrate.RunSpec`), print its
    tables; the exit status is the result's."""
    from qpbench.apps.orchestrate import RunSpec, execute
    from qpbench.apps.settings_groups import parse_groups
    from qpbench.report.console import print_run

    problem = load(args)
    spec = RunSpec(
        problem,
        tuple(resolve(args, problem)),  # unknown names fail before any work
        mode=args.mode,
        guard=guard(args),
        threads=args.threads,
        steps=args.steps,
        record_every=args.record_every,
        cache=cache(args),
        out=Path(args.out) if args.out else default_out(problem.name),
        force=args.force,
        settings_groups=parse_groups(args.settings_groups),
    )
    result = execute(spec, progress=progress(problem.name, shown(args)), say=say)
    print_run(result)
    return result.exit_status


def cache(args) -> str | Path | None:
    """``--cache`` / ``--no-cache`` as :attr:`qpbench.apps.orchestrate.RunSpec.cache`."""
    from qpbench.apps.orchestrate import DEFAULT_CACHE

    return None if args.no_cache else (Path(args.cache) if args.cache else DEFAULT_CACHE)


def progress(name: str, show: bool):
    """One progress bar per rollout (:data:`qpbench.apps.orchestrate.Progress`), or None when quiet."""
    if not show:
        return None
    bars = {}

    def started(label, total):
        bars[label] = progress_bar(total, f"{name} / {label}", show)
        return lambda k: bars[label].close() if k < 0 else bars[label].update(1)

    return started
