"""The ``qpbench`` command line: ``run``, ``export``, ``robustness``, ``sweep``, ``report``,
``bench``, ``list``, ``conformance``, one module of this package per subcommand, each with its
parser (``add_parser``) and its dispatch function (``cmd_*``); :mod:`qpbench.cli.common` holds the
options and helpers they share.

The command line parses and dispatches, nothing else: what a command prints of its result is
rendered by :mod:`qpbench.report.console`. Parsing imports nothing heavy: the modules here import
only the standard library and qpbench's light vocabulary (:mod:`qpbench.core.catalogue`,
:mod:`qpbench.core.budget`, :mod:`qpbench.core.errors`, :mod:`qpbench.core.names`), and each command
imports what it runs once the arguments are parsed and its names checked against the catalogue
(:func:`check_names`), so that ``qpbench --help``, ``qpbench list``, an argument error and a
misspelt name import neither numpy nor numba, pinocchio, MuJoCo, pyarrow or matplotlib (a test
holds this).
"""

from __future__ import annotations

import argparse
import os
import sys
import threading

from qpbench.cli import bench, conformance, export, listing, report, robustness, run, sweep
from qpbench.cli.common import DEFAULT_SOLVERS, RESULTS, default_out
from qpbench.core.catalogue import override_key_error, problem_name_error, solver_name_error
from qpbench.core.errors import QPBenchError

__all__ = ["DEFAULT_SOLVERS", "RESULTS", "build_parser", "check_names", "default_out", "main", "stray_threads"]

#: The subcommands' modules, in the order ``qpbench --help`` lists them.
SUBCOMMANDS = (run, export, robustness, sweep, report, bench, listing, conformance)


def build_parser() -> argparse.ArgumentParser:
    """The ``qpbench`` parser: one subparser per module of :data:`SUBCOMMANDS` (its ``add_parser``)."""
    parser = argparse.ArgumentParser(prog="qpbench", description="Benchmark solvers of time-varying QPs.")
    sub = parser.add_subparsers(dest="command", required=True)
    for command in SUBCOMMANDS:
        command.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command of ``argv`` (default: the process's own command line) and return its exit
    status. Called for the process's own command line (``argv`` None: the ``qpbench`` script,
    ``python -m qpbench``, ``python -m qpbench.cli``), it ends the process once the command has written everything, even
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


#: The environment variable that chooses pyarrow's default memory pool, and the pool a qpbench
#: command uses unless it is set: the C library's ``malloc``. pyarrow's own default, mimalloc,
#: keeps what a run's Parquet reads and writes freed (``release_unused`` returns little of it):
#: reading back the default run's records held 48 MiB after the read under mimalloc and 17 MiB
#: under ``system``, whose pages :func:`qpbench.core.heap.release` hands back (``malloc_trim``);
#: the peak resident memory of ``qpbench run pentagram`` fell from 531-606 to 504-506 MiB. A library user's
#: process keeps its own choice: only the command sets it, before pyarrow is imported.
ARROW_POOL_VARIABLE, ARROW_POOL = "ARROW_DEFAULT_MEMORY_POOL", "system"


def _main(argv: list[str] | None) -> int:
    os.environ.setdefault(ARROW_POOL_VARIABLE, ARROW_POOL)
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
