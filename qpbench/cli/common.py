"""What the subcommands share: the default output folder and solver configuration, the options
several commands take (the problem and its ``--set``, ``--threads``, the progress bars, the guard's
budgets), the argparse type of a count, and the dispatch helpers that turn those options into
qpbench objects (a problem, a guard, solver entries, a progress bar).

Importing this module imports only the standard library and qpbench's light vocabulary
(:mod:`qpbench.core.budget`, :mod:`qpbench.core.catalogue`, :mod:`qpbench.core.errors`,
:mod:`qpbench.core.names`); each helper imports what it builds when it is called, after parsing.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from qpbench.core.budget import DEFAULT_RUN_BUDGET, DEFAULT_STEP_BUDGET
from qpbench.core.catalogue import shipped_configs
from qpbench.core.errors import QPBenchError
from qpbench.core.names import path_under

#: Where a run, a robustness study or a sweep writes without ``--out``: ``qpbench-results/<name>``
#: in the working directory (ignored by git; never the checkout's committed ``reports/``).
RESULTS = Path("qpbench-results")
#: The solver configuration of ``qpbench run`` without ``--solvers`` (``solvers/quick.toml``).
DEFAULT_SOLVERS = "quick"
#: The end of a ``--force`` help: what it may replace.
PROTECTED = (
    "; a directory that holds a committed reference report (qpbench.report.reference) is replaced only with --force"
)


def solvers_help() -> str:
    """The help of ``--solvers`` (the shipped configurations' names read from the catalogue)."""
    return (
        f"a solver configuration (a file, or a shipped name: {', '.join(shipped_configs())}) or "
        "comma-separated backend names; a plugin as path/to/file.py:Name or package.module:Name (a Backend "
        "class or a function solve(problem, initvals=None, **settings), docs/plugins.md)"
    )


def default_out(name: str) -> Path:
    """``qpbench-results/<name>``, the default output of a command, after checking that it stays
    inside ``qpbench-results/`` (:func:`qpbench.core.names.path_under`; names are checked where
    they are read, this is the last guard)."""
    path_under(RESULTS, name)
    return RESULTS / name


def count(minimum: int, what: str):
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


def progress_options(p: argparse.ArgumentParser) -> None:
    """``--quiet`` and ``--progress``: progress bars go to stderr when it is a terminal."""
    shown = p.add_mutually_exclusive_group()
    shown.add_argument("--quiet", action="store_true", help="no progress bars")
    shown.add_argument(
        "--progress",
        action="store_true",
        help="progress bars on stderr even when it is not a terminal (by default only on a terminal)",
    )


def problem_options(p: argparse.ArgumentParser) -> None:
    """The problem (a built-in name or a file), ``--set``, ``--threads`` and the progress options."""
    p.add_argument("problem", help="a built-in problem name or a problem file (.toml)")
    p.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override a problem field, e.g. --set arms.count=16 (repeatable)",
    )
    p.add_argument(
        "--threads",
        type=count(1, "a positive integer"),
        default=1,
        help="solver and BLAS threads (default 1; recorded)",
    )
    progress_options(p)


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


def force_option(p: argparse.ArgumentParser, what: str) -> None:
    """``--force``: replace ``--out`` even when it holds ``what`` (and a reference report)."""
    p.add_argument("--force", action="store_true", help=f"replace --out even when it holds {what}" + PROTECTED)


def shown(args) -> bool:
    """Whether to draw progress bars: ``--progress``, else when stderr is a terminal, and never
    with ``--quiet``."""
    if getattr(args, "quiet", False):
        return False
    return bool(getattr(args, "progress", False)) or sys.stderr.isatty()


def progress_bar(total: int, label: str, enabled: bool, unit: str = "step"):
    """A progress bar on stderr (tqdm), or a disabled one."""
    from tqdm import tqdm

    return tqdm(total=total, desc=label, unit=unit, file=sys.stderr, disable=not enabled, mininterval=0.5, leave=False)


def load(args):
    """The problem of ``args`` (:func:`qpbench.spec.problem.load_problem`) with its ``--set``."""
    from qpbench.spec.problem import check_unique_overrides, load_problem

    check_unique_overrides(args.set or [], "--set")
    return load_problem(args.problem, args.set or [])


def guard(args):
    """The :class:`qpbench.engine.harness.Guard` of ``--step-budget``, ``--run-budget`` and ``--isolate``."""
    from qpbench.core.budget import TimeBudget
    from qpbench.engine.harness import Guard

    try:
        budget = TimeBudget(args.step_budget, args.run_budget)
    except ValueError as exc:
        raise QPBenchError(f"--step-budget / --run-budget: {exc}") from None
    return Guard(budget, bool(args.isolate))


def resolve(args, problem):
    """``--solvers`` as solver entries (:func:`qpbench.engine.solver_config.resolve_solvers`)."""
    from qpbench.engine.solver_config import resolve_solvers

    return resolve_solvers(args.solvers, problem, command_line=True)


def say(message: str) -> None:
    """A command's note to the user, on stderr."""
    print(message, file=sys.stderr)
