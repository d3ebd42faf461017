"""``qpbench conformance BACKEND``: the conformance suite without pytest.

The same checks as ``pytest --qpbench-backend NAME`` (the one list
:func:`qpbench.apps.testing.conformance.standard_checks`), called
directly from the interpreter qpbench runs in, so that a plugin author needs neither pytest's
flags nor a pytest of the same environment. Each check prints one line; a check over a sequence
that fails says ``N of K steps fail, worst at step k (error e)``, the error being the largest
relative error of that step (primal ``||x - x*|| / max(1, ||x*||)``, the equality residual
relative to ``max(1, ||b||)``, the dual error over the dual factor; for a dynamic backend the
relative primal error). Exit status: 0 when every check passes (or does not apply), 1 when one
fails, 2 on bad input (an unknown backend or setting, a ``--tolerance`` that is not a positive
finite number).
"""

from __future__ import annotations

import argparse
import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from qpbench.apps.testing.conformance import (
    BOUNDED_SEQUENCES,
    BUILTIN_SEQUENCES,
    NotApplicable,
    Tolerances,
    standard_checks,
)
from qpbench.backends import create_backend
from qpbench.core.errors import QPBenchError

PASSED, FAILED, NOT_APPLICABLE = "passed", "FAILED", "does not apply"


@dataclass(frozen=True)
class CheckOutcome:
    """One check of the suite: its name, ``passed``, ``FAILED`` or ``does not apply``, and what
    it found."""

    check: str
    status: str
    detail: str = ""

    def line(self) -> str:
        if self.status == PASSED:
            return f"{self.check}: {PASSED}" + (f" ({self.detail})" if self.detail else "")
        return f"{self.check}: {self.status}" + (f": {self.detail}" if self.detail else "")


def parse_settings(items: list[str]) -> dict[str, Any]:
    """``key=value`` pairs, each value read as TOML (``eps_abs=1e-9``, ``warm_start=false``,
    ``noise={kind="linear", amplitude=1.0}``; a bare word is a string)."""
    settings: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise QPBenchError(f"--settings {item!r} must have the form key=value")
        try:
            value = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError:
            value = text
        settings[key.strip()] = value
    return settings


def run_conformance(
    factory: Callable[[], Any],
    steps: int = 400,
    tolerance: float = 1e-6,
    problems: tuple[str, ...] = BUILTIN_SEQUENCES,
    report: Callable[[CheckOutcome], None] | None = None,
    bounded: tuple[str, ...] = tuple(sorted(BOUNDED_SEQUENCES)),
) -> list[CheckOutcome]:
    """Run every check of the suite (:func:`~qpbench.apps.testing.conformance.standard_checks`
    over ``problems`` and the bounded windows ``bounded``) on the backends ``factory`` makes;
    ``report`` is called with each outcome as it is known. Returns the outcomes."""
    tol = Tolerances(primal=tolerance)
    outcomes: list[CheckOutcome] = []

    def record(outcome: CheckOutcome) -> None:
        outcomes.append(outcome)
        if report is not None:
            report(outcome)

    for check in standard_checks(problems, bounded):
        try:
            result = check.run(factory, steps, tol)
        except NotApplicable as exc:
            record(CheckOutcome(check.name, NOT_APPLICABLE, str(exc)))
        except AssertionError as exc:
            record(CheckOutcome(check.name, FAILED, str(exc).split("\n")[0]))
        else:
            if result is None:
                record(CheckOutcome(check.name, PASSED))
            elif result.passed:
                record(CheckOutcome(check.name, PASSED, f"{result.checked} steps"))
            else:
                record(CheckOutcome(check.name, FAILED, result.summary()))
    return outcomes


def add_parser(subparsers) -> argparse.ArgumentParser:
    """The ``conformance`` subcommand of ``qpbench`` (see :func:`cmd_conformance`)."""
    parser = subparsers.add_parser(
        "conformance",
        help="check a backend against the exact KKT solution on recorded sequences (no pytest needed)",
    )
    parser.add_argument("backend", help="a registered backend name (qpbench list shows them)")
    parser.add_argument(
        "--settings",
        nargs="+",
        action="extend",
        default=[],
        metavar="KEY=VALUE",
        help="backend settings, values in TOML (eps_abs=1e-9 warm_start=false)",
    )
    parser.add_argument("--steps", type=int, default=400, help="steps of each recorded sequence (default 400)")
    parser.add_argument(
        "--tolerance", type=float, default=1e-6, help="relative agreement required of static backends (1e-6)"
    )
    parser.set_defaults(func=cmd_conformance)
    return parser


def cmd_conformance(args) -> int:

    settings = parse_settings(args.settings)
    if not math.isfinite(args.tolerance) or args.tolerance <= 0:
        raise QPBenchError(
            f"--tolerance must be a positive finite number (a relative error, such as 1e-6), got {args.tolerance}"
        )
    if args.steps < 1:
        raise QPBenchError(f"--steps must be a positive integer, got {args.steps}")
    try:
        create_backend(args.backend, **settings)  # an unknown backend or setting fails here, clearly
    except QPBenchError:
        raise
    except Exception as exc:  # a plugin's own check of its settings
        raise QPBenchError(f"backend {args.backend!r} cannot be created with {settings}: {exc}") from None

    def factory():
        return create_backend(args.backend, **settings)

    shown = ", ".join(f"{k}={v!r}" for k, v in settings.items()) or "default settings"
    print(
        f"conformance of {args.backend} ({shown}) on {args.steps}-step sequences of "
        f"{', '.join(BUILTIN_SEQUENCES)} and the bounded windows of {', '.join(sorted(BOUNDED_SEQUENCES))}; "
        f"tolerance {args.tolerance:g}"
    )
    outcomes = run_conformance(factory, args.steps, args.tolerance, report=lambda o: print("  " + o.line(), flush=True))
    failed = [o for o in outcomes if o.status == FAILED]
    ran = [o for o in outcomes if o.status != NOT_APPLICABLE]
    print(
        f"{args.backend}: {len(ran) - len(failed)} of {len(ran)} checks pass"
        + (f", {len(failed)} fail" if failed else "")
        + (f" ({len(outcomes) - len(ran)} do not apply)" if len(ran) < len(outcomes) else "")
    )
    return 1 if failed else 0
