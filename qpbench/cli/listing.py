"""``qpbench list``: the built-in problems, the registered backends and the shipped solver
configurations, read from package resources and entry-point metadata (:mod:`qpbench.core.catalogue`):
no backend is imported unless ``--load``."""

from __future__ import annotations

import sys

from qpbench.cli.common import DEFAULT_SOLVERS
from qpbench.core.catalogue import (
    backend_entry_points,
    builtin_problem_names,
    config_description,
    missing_module,
    problem_description,
    shipped_configs,
)
from qpbench.core.errors import QPBenchError


def add_parser(sub) -> None:
    """The ``list`` subcommand's parser."""
    lst = sub.add_parser("list", help="list the built-in problems, backends and solver configurations")
    lst.add_argument(
        "--load",
        action="store_true",
        help="import every backend to check that it loads (and list the qpsolvers family's members); "
        "without it nothing is imported",
    )
    lst.set_defaults(func=cmd_list)


def cmd_list(args) -> int:
    """The built-in problems, the registered backends and the shipped solver configurations,
    from package resources and entry-point metadata: no backend is imported unless ``--load``
    (which also lists the members of the qpsolvers family installed)."""
    print("built-in problems:")
    for name in builtin_problem_names():
        print(f"  {name:24s} {problem_description(name)}")
    print("backends:")
    broken = sum(not print_backend(entry, args.load) for entry in backend_entry_points())
    print(f"solver configurations (--solvers NAME; default: {DEFAULT_SOLVERS}):")
    for name in shipped_configs():
        print(f"  {name:24s} {config_description(name)}")
    if broken:
        print(f"qpbench: warning: {broken} backend(s) do not load (see above)", file=sys.stderr)
    return 0


def print_backend(entry, load: bool) -> bool:
    """One backend's line (its entry point, or why it does not load); with ``load``, import it
    first (and list the qpsolvers family's members). Whether it loads."""
    reason = missing_module(entry)
    if reason is None and load:
        from qpbench.backends import backend_class

        try:
            backend_class(entry.name)
        except QPBenchError as exc:  # a plugin whose module does not import: say so, and which
            reason = str(exc)
    if reason is not None:
        dist = f" of the distribution {entry.dist.name!r}" if entry.dist is not None else ""
        print(f"  {entry.name:24s} {entry.value}  [does not load{dist}: {reason}]")
        return False
    print(f"  {entry.name:24s} {entry.value}")
    if entry.name == "qpsolvers" and load:
        from qpbench.backends.qpsolvers_ import installed_solvers

        print(f"  {'':24s} installed: {', '.join(installed_solvers())}")
    return True
