"""``qpbench conformance BACKEND``: check a backend against the exact KKT solution on recorded
sequences, without pytest (run by :func:`qpbench.apps.testing.runner.cmd_conformance`)."""

from __future__ import annotations

from qpbench.core.budget import DEFAULT_RUN_BUDGET, DEFAULT_STEP_BUDGET


def add_parser(sub) -> None:
    """The ``conformance`` subcommand's parser."""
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
    budget_options(conformance)
    conformance.add_argument(
        "--tolerance", type=float, default=1e-6, help="relative agreement required of static backends (1e-6)"
    )
    conformance.set_defaults(func=cmd_conformance)


def budget_options(conformance) -> None:
    """``--isolate``, ``--step-budget``, ``--run-budget``, worded for the checks."""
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


def cmd_conformance(args) -> int:
    """``qpbench conformance BACKEND`` (:func:`qpbench.apps.testing.runner.cmd_conformance`)."""
    from qpbench.apps.testing.runner import cmd_conformance as conformance

    return conformance(args)
