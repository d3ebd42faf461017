"""``qpbench conformance BACKEND``: the conformance suite without pytest.

The same checks as ``pytest --qpbench-backend NAME`` (the one list
:func:`qpbench.apps.testing.conformance.standard_checks`), called
directly from the interpreter qpbench runs in, so that a plugin author needs neither pytest's
flags nor a pytest of the same environment. Each check prints one line; a check over a sequence
that fails says ``N of K steps fail, worst at step k (error e)``, the error being the largest
relative error of that step (primal ``||x - x*|| / max(1, ||x*||)``, the equality residual
relative to ``max(1, ||b||)``, the dual error over the dual factor; for a dynamic backend the
relative primal error). Exit status: 0 when every check passes (or does not apply), 1 when one
fails, 2 on bad input (an unknown backend or setting, a step count past the sequences' length, a
``--tolerance`` that is not a positive finite number).

It runs under the same guard as ``qpbench run`` (:class:`qpbench.engine.harness.Guard`): the
backends are created with the time budgets (``--step-budget``, ``--run-budget``: a Python-level
hang is interrupted and fails its step), and with ``--isolate`` each check runs in a worker
process of its own (:func:`qpbench.engine.isolation.run_isolated`), so that a crash (``abort``, a
segmentation fault) or a native hang fails that check, with its reason, and the suite goes on to
the next check and prints its summary. The worker counts each guarded call of the backend as
progress (:func:`qpbench.core.budget.listening`): one that does not return within the per-step
budget, or a check past the run budget, is killed.
"""

from __future__ import annotations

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
    bounded_sequence,
    recorded_sequence,
    standard_checks,
)
from qpbench.backends import create_backend
from qpbench.backends.plugins import is_code, load_plugin
from qpbench.core.budget import (
    BudgetExceeded,
    TimeBudget,
    Watchdog,
    listening,
)
from qpbench.core.errors import QPBenchError
from qpbench.engine.harness import Guard
from qpbench.engine.isolation import WorkerFailure, run_isolated
from qpbench.spec.problem import load_problem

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


def sequence_limit(problems: tuple[str, ...] = BUILTIN_SEQUENCES) -> int:
    """The most steps a conformance run can take: the shortest of the built-in problems' runs
    (``time.duration / time.period`` steps; a sequence of ``steps`` holds ``steps + 1`` QPs); with
    no problem named (the bounded windows alone), that of the built-in sequences."""
    return min(load_problem(problem).steps for problem in problems or BUILTIN_SEQUENCES)


def check_steps(steps: int, problems: tuple[str, ...] = BUILTIN_SEQUENCES, option: str = "--steps (steps)") -> int:
    """``steps`` if it is an integer from 1 to :func:`sequence_limit`; else a
    :class:`QPBenchError` naming ``option`` (``--steps`` of ``qpbench conformance``, the pytest
    plugin's ``--qpbench-steps``: one limit for both) and the limit."""
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise QPBenchError(f"{option} must be a positive integer, got {steps!r}")
    limit = sequence_limit(problems)
    if steps > limit:
        raise QPBenchError(
            f"{option} = {steps} is past the end of the recorded sequences: the shortest built-in "
            f"problem ({', '.join(problems)}) runs {limit} steps; give at most {limit}"
        )
    return steps


def _attempt(call: Callable[[], Any]) -> tuple[str, Any]:
    """``call()`` as ``("ok", its value)``, or ``("n/a", reason)`` for :class:`NotApplicable`,
    ``("assert", message)`` for an ``AssertionError``, ``("budget", message)`` for a check its time
    budget interrupted outside a solve (a picklable outcome, for a worker). Any other exception
    (one the backend raised in a call a check makes itself: its construction, its declared
    tolerance, a setup) fails the check as ``("assert", message)`` naming the exception: a check
    of a backend never takes the run down."""
    try:
        return "ok", call()
    except NotApplicable as exc:
        return "n/a", str(exc)
    except AssertionError as exc:
        return "assert", str(exc).split("\n")[0]
    except BudgetExceeded as exc:
        return "budget", exc.message
    except Exception as exc:  # a backend's own code, reached outside the guard
        return "assert", f"the check raised {type(exc).__name__}: {(str(exc).splitlines() or [''])[0][:200]}"


def _watched(call: Callable[[], Any], budget: TimeBudget) -> tuple[str, Any]:
    """:func:`_attempt` of ``call`` under a watchdog (:class:`qpbench.core.budget.Watchdog`) whose
    clock restarts at every guarded call of the backend that returns: a call that does not
    return within the per-step budget, or a check past the run budget, is interrupted where the
    watchdog reaches it (Python code; a native hang needs ``--isolate``)."""
    watchdog = Watchdog(budget)
    with watchdog, listening(lambda: watchdog.begin("a call of the backend")):
        watchdog.begin("a call of the backend")
        try:
            return _attempt(call)
        finally:
            watchdog.end()


def _guarded(call: Callable[[], Any], guard: Guard) -> tuple[str, Any]:
    """:func:`_watched` ``call``, in a worker process of its own under ``guard.isolate``
    (``("worker", reason)`` when the worker crashed, raised or was killed at its budget)."""
    if not guard.isolate:
        return _watched(call, guard.budget)
    calls = [0]

    def work(tick: Callable[[int], None]) -> tuple[str, Any]:
        def returned() -> None:
            calls[0] += 1
            tick(calls[0])  # (the number of calls that returned)

        with listening(returned):
            return _watched(call, guard.budget)

    result = run_isolated(work, guard.budget, unit="backend call")
    if isinstance(result, WorkerFailure):
        return "worker", result.reason
    return result


def run_conformance(
    factory: Callable[[], Any],
    steps: int = 400,
    tolerance: float = 1e-6,
    problems: tuple[str, ...] = BUILTIN_SEQUENCES,
    report: Callable[[CheckOutcome], None] | None = None,
    guard: Guard | None = None,
    bounded: tuple[str, ...] = tuple(sorted(BOUNDED_SEQUENCES)),
) -> list[CheckOutcome]:
    """Run every check of the suite (:func:`~qpbench.apps.testing.conformance.standard_checks`
    over ``problems`` and the bounded windows ``bounded``) on the backends ``factory`` makes;
    ``report`` is called with each outcome as it is known. Returns the outcomes.

    ``steps`` may not pass the shortest built-in problem (:func:`check_steps`). Under ``guard``
    (default: no isolation) with ``isolate``, each check runs in a worker process held to
    ``guard.budget``; a worker that crashes or is killed fails its check with the reason. The
    budgets reach in-process solves through the backends ``factory`` creates (their ``budget``
    setting, as ``qpbench conformance`` creates them)."""
    check_steps(steps, problems)
    guard = guard or Guard(TimeBudget(None, None))
    tol = Tolerances(primal=tolerance)
    outcomes: list[CheckOutcome] = []

    def record(outcome: CheckOutcome) -> None:
        outcomes.append(outcome)
        if report is not None:
            report(outcome)

    def outcome(name: str, kind: str, payload: Any) -> CheckOutcome:
        if kind == "n/a":
            return CheckOutcome(name, NOT_APPLICABLE, payload)
        if kind in ("assert", "worker", "budget"):
            return CheckOutcome(name, FAILED, payload)
        if payload is None:  # a check that asserts (infeasible, malformed, unmodified)
            return CheckOutcome(name, PASSED)
        if payload.passed:
            return CheckOutcome(name, PASSED, f"{payload.checked} steps")
        return CheckOutcome(name, FAILED, payload.summary())

    # qpbench's own work first, outside the budgets: the recorded sequences (the exact backend's
    # closed loops, cached) are not the checked backend's calls, and an isolated check's worker
    # inherits them
    for problem in dict.fromkeys((*problems, "pentagram")):
        recorded_sequence(problem, steps)
    for problem in bounded:
        bounded_sequence(problem)
    for check in standard_checks(problems, bounded):
        record(outcome(check.name, *_guarded(lambda check=check: check.run(factory, steps, tol), guard)))
    return outcomes


def cmd_conformance(args) -> int:
    """``qpbench conformance BACKEND`` (its arguments are parsed by :mod:`qpbench.cli`)."""
    settings = parse_settings(args.settings)
    if "budget" in settings:
        raise QPBenchError("--settings budget=...: give the time budgets with --step-budget and --run-budget")
    if not math.isfinite(args.tolerance) or args.tolerance <= 0:
        raise QPBenchError(
            f"--tolerance must be a positive finite number (a relative error, such as 1e-6), got {args.tolerance}"
        )
    check_steps(args.steps)
    try:
        budget = TimeBudget(args.step_budget, args.run_budget)
    except ValueError as exc:
        raise QPBenchError(f"--step-budget / --run-budget: {exc}") from None
    guard = Guard(budget, bool(args.isolate))
    if is_code(args.backend):  # file.py:Name or package.module:Name, from this command line
        args.backend = load_plugin(args.backend)
    try:
        create_backend(args.backend, **settings)  # an unknown backend or setting fails here, clearly
    except QPBenchError:
        raise
    except Exception as exc:  # a plugin's own check of its settings
        raise QPBenchError(f"backend {args.backend!r} cannot be created with {settings}: {exc}") from None

    def factory():
        return create_backend(args.backend, budget=budget, **settings)

    shown = ", ".join(f"{k}={v!r}" for k, v in settings.items()) or "default settings"
    print(
        f"conformance of {args.backend} ({shown}) on {args.steps}-step sequences of "
        f"{', '.join(BUILTIN_SEQUENCES)} and the bounded windows of {', '.join(sorted(BOUNDED_SEQUENCES))}; "
        f"tolerance {args.tolerance:g}"
    )
    outcomes = run_conformance(
        factory, args.steps, args.tolerance, report=lambda o: print("  " + o.line(), flush=True), guard=guard
    )
    failed = [o for o in outcomes if o.status == FAILED]
    ran = [o for o in outcomes if o.status != NOT_APPLICABLE]
    print(
        f"{args.backend}: {len(ran) - len(failed)} of {len(ran)} checks pass"
        + (f", {len(failed)} fail" if failed else "")
        + (f" ({len(outcomes) - len(ran)} do not apply)" if len(ran) < len(outcomes) else "")
    )
    return 1 if failed else 0
