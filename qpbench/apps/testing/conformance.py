"""The standard checks every backend should pass, on recorded QP sequences of the built-in problems.

Tolerances (all relative, ``||v||`` being the infinity norm):

- static backends: ``||x - x*|| <= tol max(1, ||x*||)``, ``||A x - b|| <= tol max(1, ||b||)``,
  and, where duals are returned, ``||y - y*|| <= 10 tol max(1, ||y*||)`` (duals of first-order
  methods converge an order slower); ``tol`` defaults to 1e-6, which every built-in solver meets
  with the ``high-accuracy`` settings while a wrong sign or a stale matrix misses it by orders
  of magnitude;
- dynamic backends: the same primal check after a transient of ``transient_steps`` steps, with
  the tolerance the backend's discretisation predicts (:meth:`Backend.conformance_tolerance`).

``x*`` and ``y*`` are the exact KKT solutions (``exact-lu``) of the same snapshots. On the
bound-constrained sequences (:data:`BOUNDED_SEQUENCES`: two with bounds only, one with torque
rows ``G x <= h`` as well) ``x*`` is the reference of :mod:`qpbench.analysis.inequality_reference` and every
bound and row must hold to ``tol`` (:func:`check_respects_bounds`; a miss names the step and the
constraint, for a torque row its arm, joint and side).
"""

from __future__ import annotations

import copy
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from qpbench.analysis.inequality_reference import inequality_reference
from qpbench.analysis.violations import describe_violation
from qpbench.backends import SOLVED, Backend, Dimensions, Solution, create_backend, guarded_setup, guarded_solve
from qpbench.core.qp import QPSnapshot
from qpbench.engine.replay import ReferenceSequence, reference_sequence, replay
from qpbench.engine.simulate import rollout
from qpbench.spec.problem import load_problem

BUILTIN_SEQUENCES = ("pentagram", "point-to-point", "three-axis-circle")
#: Bound-constrained sequences (joint limits, qpbench.model.limits): (problem, first step, steps), windows
#: where the bounds enter the active set (the pentagram's elbow reaches its limit at step 1769; the
#: limited point-to-point starts on its acceleration limits; in pentagram-torque the elbows' torque
#: rows enter the active set at step 2863, inequality-constrained: G x <= h with the bounds).
BOUNDED_SEQUENCES = {
    "pentagram-limited": (1740, 60),
    "point-to-point-limited": (0, 60),
    "pentagram-torque": (2840, 60),
}
BackendFactory = Callable[[], Backend]


class NotApplicable(Exception):
    """A check that does not apply to this backend (the reason says why)."""


@dataclass(frozen=True)
class Tolerances:
    """The suite's tolerances: ``primal`` (relative, see the module docstring), the factor the
    duals get over it, and the transient of a dynamic backend (steps). A tolerance that is not a
    positive finite number would pass anything (``nan``: every comparison false) or nothing."""

    primal: float = 1e-6
    dual_factor: float = 10.0
    transient_steps: int = 300

    def __post_init__(self) -> None:
        for name in ("primal", "dual_factor"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"the {name} tolerance must be a positive finite number, got {value!r}")


@functools.cache
def recorded_sequence(problem: str, steps: int = 400) -> ReferenceSequence:
    """The first ``steps + 1`` QPs of a built-in problem in closed loop with the exact backend."""
    return reference_sequence(load_problem(problem), steps)


@functools.cache
def bounded_sequence(problem: str) -> ReferenceSequence:
    """The window :data:`BOUNDED_SEQUENCES` names of a limited built-in problem (closed loop with
    ``exact-structured``), with its reference (:mod:`qpbench.analysis.inequality_reference`)."""

    start, count = BOUNDED_SEQUENCES[problem]
    resolved = load_problem(problem)
    qps: list[QPSnapshot] = []
    rollout(resolved, create_backend("exact-structured"), steps=start + count - 1, on_qp=qps.append, noise=None)
    qps = qps[start:]
    reference = inequality_reference(qps)
    return ReferenceSequence(
        resolved.name,
        resolved.hash,
        resolved.period,
        qps,
        reference.x,
        reference.y_eq,
        source=resolved,
        limits=reference,
    )


def check_respects_bounds(factory: BackendFactory, sequence: ReferenceSequence, tol: Tolerances) -> None:
    """On a bound-constrained sequence, fed in order: every step solved, every bound and
    inequality met to ``tol`` (relative to ``max(1, |bound|)``; the message names the step and the
    constraint), and the primal within ``tol`` of the reference."""

    backend = factory()
    if not backend.capabilities.inequalities:
        raise NotApplicable(f"{backend.name} declares no inequalities (capabilities.inequalities is false)")
    if backend.capabilities.dynamic:
        raise NotApplicable(f"{backend.name} is dynamic")
    result = replay(backend, sequence)
    for k, (sol, qp) in enumerate(zip(result.solutions, sequence.qps)):
        where = f"{backend.name} on {sequence.problem}"
        assert sol.status == SOLVED, f"{where} step {qp.step}: status {sol.status}: {sol.reason}"
        violated = describe_violation(qp, sol.x, tol.primal)
        assert violated is None, f"{where}: {violated}"
        err = float(np.max(np.abs(sol.x - sequence.x[k])))
        assert err <= tol.primal * _scale(sequence.x[k]), (
            f"{where} step {qp.step}: primal error {err:.3g} against the reference > {tol.primal:g} x "
            f"{_scale(sequence.x[k]):.3g}"
        )
        missed = _dual_miss(sol, sequence.y[k], tol) or dual_sign_miss(sol, qp, tol)
        assert missed is None, f"{where} step {qp.step}: {missed}"


def _dual_miss(sol: Solution, y_ref: np.ndarray, tol: Tolerances) -> str | None:
    """What is wrong with the equality duals of ``sol`` against ``y_ref`` (checked like the
    primal: finite, within ``dual_factor tol max(1, ||y*||)``), or None (also when it returns none)."""
    if sol.y_eq is None or y_ref is None or not np.size(y_ref):
        return None
    derr = float(np.max(np.abs(sol.y_eq - y_ref)))
    bound = tol.dual_factor * tol.primal * _scale(y_ref)
    if not derr <= bound:  # (NaN misses too)
        return f"dual error {derr:.3g} > {bound:.3g}" + _opposite(sol.y_eq, y_ref, bound)
    return None


#: The sign convention every backend's duals follow (qpsolvers'), quoted by the sign checks.
SIGNS = "qpsolvers' signs: P x + q + A'y + G'z + z_box = 0, z >= 0, z_box > 0 at an upper bound, < 0 at a lower"


def _opposite(y: np.ndarray, y_ref: np.ndarray, bound: float) -> str:
    """A note when ``y`` is ``-y_ref`` within ``bound`` (and ``y_ref`` is not zero): the duals
    have the opposite sign."""
    if float(np.max(np.abs(y_ref))) > bound and float(np.max(np.abs(y + y_ref))) <= bound:
        return f" (the equality duals have the opposite sign; {SIGNS})"
    return ""


def dual_sign_miss(sol: Solution, qp: QPSnapshot, tol: Tolerances) -> str | None:
    """What is wrong with the signs of the inequality and bound duals of ``sol``, or None.

    With qpsolvers' convention (:data:`SIGNS`), complementarity says that a row's dual ``z_i`` is
    not negative, and a bound's dual ``z_box_i`` is positive only where ``x_i`` is at its upper
    bound and negative only where it is at its lower. A dual counts as nonzero past
    ``dual_factor tol max(1, ||z||)``; ``x_i`` is at a bound within ``dual_factor tol max(1, |bound|)``
    (the slack the primal check allows, times the duals' factor). A backend that returns the
    duals with the opposite sign fails wherever a row or bound is active."""
    eps = tol.dual_factor * tol.primal
    if sol.y_ineq is not None and qp.G is not None:
        z = sol.y_ineq
        negative = np.flatnonzero(z < -eps * _scale(z))
        if negative.size:
            i = int(negative[np.argmin(z[negative])])
            return f"inequality dual z[{i}] = {z[i]:.3g} < 0 ({SIGNS})"
    if sol.y_box is not None and sol.x is not None:
        z, x, floor = sol.y_box, sol.x, eps * _scale(sol.y_box)
        for side, lit, bound, at in (
            ("upper", z > floor, qp.ub, lambda v: v - x),
            ("lower", z < -floor, qp.lb, lambda v: x - v),
        ):
            if not lit.any():
                continue
            slack = at(bound) if bound is not None else np.full(x.shape, np.inf)
            off = np.flatnonzero(lit & ~(slack <= eps * np.maximum(1.0, np.abs(bound if bound is not None else 0.0))))
            if off.size:
                i = int(off[0])
                return (
                    f"bound dual z_box[{i}] = {z[i]:.3g} is {'positive' if side == 'upper' else 'negative'} but x[{i}] "
                    f"is not at its {side} bound (slack {slack[i]:.3g}; {SIGNS})"
                )
    return None


def _scale(v: np.ndarray) -> float:
    return max(1.0, float(np.max(np.abs(v)))) if v.size else 1.0


@dataclass(frozen=True)
class StepFailure:
    """One step that misses the checks: its step number, its worst relative error (``inf`` when
    the solver did not return a solved status) and the message that says what missed."""

    step: int
    error: float
    message: str


@dataclass(frozen=True)
class SequenceCheck:
    """The outcome of a check over the steps of a recorded sequence."""

    backend: str
    problem: str
    checked: int
    failures: tuple[StepFailure, ...]

    @property
    def passed(self) -> bool:
        return not self.failures

    def summary(self) -> str:
        """``passed (K steps)``, or ``N of K steps fail, worst at step k (error e)``."""
        if self.passed:
            return f"passed ({self.checked} steps)"
        worst = max(self.failures, key=lambda f: f.error)
        return (
            f"{len(self.failures)} of {self.checked} steps fail, worst at step {worst.step} "
            f"(error {worst.error:.3g}): {worst.message}"
        )


def _step_failure(sol, qp: QPSnapshot, x_ref, y_ref, tol: float, dual_factor: float, where: str) -> StepFailure | None:
    """The step's failure, if it has one: a status other than solved, or a relative error
    (primal, equality residual, dual over ``dual_factor``) above ``tol``. The error reported is
    the largest of those relative errors."""
    if sol.status != SOLVED:
        return StepFailure(qp.step, math.inf, f"{where}: status {sol.status}: {sol.reason}")
    misses, worst = [], 0.0

    def relative(error: float, scale: float) -> float:
        return error / scale if math.isfinite(error) else math.inf  # NaN is the worst error

    err = float(np.max(np.abs(sol.x - x_ref)))
    worst = max(worst, relative(err, _scale(x_ref)))
    if not err <= tol * _scale(x_ref):  # (NaN misses too)
        misses.append(f"primal error {err:.3g} > {tol:g} x {_scale(x_ref):.3g}")
    if qp.A is not None:
        res = qp.equality_residual(sol.x)
        worst = max(worst, relative(res, _scale(qp.b)))
        if not res <= tol * _scale(qp.b):
            misses.append(f"equality residual {res:.3g} > {tol:g} x {_scale(qp.b):.3g}")
        if sol.y_eq is not None:
            derr = float(np.max(np.abs(sol.y_eq - y_ref)))
            bound = dual_factor * tol * _scale(y_ref)
            worst = max(worst, relative(derr, dual_factor * _scale(y_ref)))
            if not derr <= bound:
                misses.append(f"dual error {derr:.3g} > {bound:.3g}" + _opposite(sol.y_eq, y_ref, bound))
    return StepFailure(qp.step, worst, f"{where}: " + "; ".join(misses)) if misses else None


def cold_solves(
    factory: BackendFactory, sequence: ReferenceSequence, tol: Tolerances, every: int = 25
) -> SequenceCheck:
    """A fresh backend per QP (set up on it, then solved), every ``every``-th step, against the
    exact solution. Raises :class:`NotApplicable` for a dynamic backend."""
    probe = factory()
    if probe.capabilities.dynamic:
        raise NotApplicable(f"{probe.name} is dynamic: it has no one-shot solve to check")
    failures = []
    steps = range(0, len(sequence), every)
    for k in steps:
        qp = sequence.qps[k]
        backend, sol = _single(factory, qp, sequence.period)
        failure = _step_failure(
            sol,
            qp,
            sequence.x[k],
            sequence.y[k],
            tol.primal,
            tol.dual_factor,
            f"{backend.name} on {sequence.problem} step {qp.step} (cold)",
        )
        if failure is not None:
            failures.append(failure)
    return SequenceCheck(probe.name, sequence.problem, len(steps), tuple(failures))


def along_sequence(factory: BackendFactory, sequence: ReferenceSequence, tol: Tolerances) -> SequenceCheck:
    """One backend fed the whole sequence in order (warm-started, or dynamic, as its settings
    say) against the exact solution at every step (after the transient, for dynamic backends,
    with the bound they declare). Raises :class:`NotApplicable` for a dynamic backend that
    declares no bound."""
    backend = factory()
    dynamic = backend.capabilities.dynamic
    bound, start = tol.primal, 0
    if dynamic:
        bound = backend.conformance_tolerance()
        if bound is None:
            raise NotApplicable(f"{backend.name} declares no accuracy bound for time-varying QPs")
        start = tol.transient_steps
    result = replay(backend, sequence)
    failures = []
    for k in range(start, len(sequence)):
        sol, qp = result.solutions[k], sequence.qps[k]
        where = f"{backend.name} on {sequence.problem} step {qp.step} (sequence)"
        if dynamic:
            err = float(result.primal_error_rel[k])
            if sol.status != SOLVED:
                failures.append(StepFailure(qp.step, math.inf, f"{where}: status {sol.status}: {sol.reason}"))
            elif not err <= bound:
                failures.append(StepFailure(qp.step, err, f"{where}: relative primal error {err:.3g} > {bound:g}"))
        else:
            failure = _step_failure(sol, qp, sequence.x[k], sequence.y[k], tol.primal, tol.dual_factor, where)
            if failure is not None:
                failures.append(failure)
    return SequenceCheck(backend.name, sequence.problem, len(sequence) - start, tuple(failures))


def check_cold_solves(factory: BackendFactory, sequence: ReferenceSequence, tol: Tolerances, every: int = 25) -> None:
    """A fresh backend per QP (set up on it, then solved) agrees with the exact solution."""
    outcome = cold_solves(factory, sequence, tol, every)
    assert outcome.passed, outcome.failures[0].message


def check_along_sequence(factory: BackendFactory, sequence: ReferenceSequence, tol: Tolerances) -> None:
    """One backend fed the whole sequence in order (warm-started, or dynamic, as its settings
    say) agrees at every step (after the transient, for dynamic backends)."""
    outcome = along_sequence(factory, sequence, tol)
    assert outcome.passed, outcome.failures[0].message


def _single(factory: BackendFactory, qp: QPSnapshot, period: float = 0.001):
    backend = factory()
    error = guarded_setup(backend, Dimensions.of(qp, period), qp)
    if error is not None:
        return backend, Solution(None, "failed", reason=error)
    return backend, guarded_solve(backend, qp)


def infeasible_qp() -> QPSnapshot:
    """Two contradictory equalities, ``x_0 + x_1 = 0`` and ``x_0 + x_1 = 1``."""
    return QPSnapshot(P=np.eye(3), q=np.ones(3), A=np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 0.0]]), b=np.array([0.0, 1.0]))


def check_reports_infeasible(factory: BackendFactory) -> None:
    """An infeasible QP gives a failure, not a 'solved' wrong answer."""
    if factory().capabilities.dynamic:
        raise NotApplicable("a dynamic solver returns its current estimate; one step cannot detect infeasibility")
    backend, sol = _single(factory, infeasible_qp())
    assert sol.status != SOLVED, f"{backend.name} reported an infeasible QP as solved (x = {sol.x})"


def check_reports_malformed(factory: BackendFactory, sequence: ReferenceSequence) -> None:
    """A QP with NaN in its data, or with mismatched shapes, gives a failure, not an answer."""
    qp = sequence.qps[0]
    nan_q = copy.copy(qp)
    nan_q.q = qp.q.copy()
    nan_q.q[0] = np.nan
    backend, sol = _single(factory, nan_q, sequence.period)
    assert sol.status != SOLVED, f"{backend.name} solved a QP with NaN in q"
    bad_shape = copy.copy(qp)
    bad_shape.b = qp.b[:-1].copy()
    backend, sol = _single(factory, bad_shape, sequence.period)
    assert sol.status != SOLVED, f"{backend.name} solved a QP whose b is one entry short"


def check_does_not_modify_input(factory: BackendFactory, sequence: ReferenceSequence, steps: int = 5) -> None:
    """Solving leaves every array of the snapshots as it was."""
    backend = factory()
    qps = sequence.qps[:steps]
    error = guarded_setup(backend, Dimensions.of(qps[0], sequence.period), qps[0])
    assert error is None, f"{backend.name}: {error}"
    for qp in qps:
        before = {name: copy.deepcopy(getattr(qp, name)) for name in ("P", "q", "A", "b", "G", "h", "lb", "ub")}
        guarded_solve(backend, qp)
        for name, value in before.items():
            now = getattr(qp, name)
            if value is None:
                assert now is None, f"{backend.name} set {name}"
                continue
            a = value.toarray() if hasattr(value, "toarray") else value
            b = now.toarray() if hasattr(now, "toarray") else now
            assert np.array_equal(a, b, equal_nan=True), f"{backend.name} modified {name} of step {qp.step}"


@dataclass(frozen=True)
class Check:
    """One check of the suite, as both ``qpbench conformance`` and the pytest plugin run it:
    ``run(factory, steps, tol)`` returns a :class:`SequenceCheck` (a check over a recorded
    sequence) or None, raises ``AssertionError`` when the backend fails it and
    :class:`NotApplicable` when it does not apply."""

    name: str
    run: Callable[[BackendFactory, int, Tolerances], SequenceCheck | None]


def standard_checks(
    problems: tuple[str, ...] = BUILTIN_SEQUENCES, bounded: tuple[str, ...] = tuple(sorted(BOUNDED_SEQUENCES))
) -> list[Check]:
    """The one list of checks of the suite: agreement with the exact solution over the recorded
    sequences of ``problems`` (cold solves and along the sequence), the infeasible and malformed
    QPs, the input left unmodified, and the bounds and rows respected on the bounded sequences
    ``bounded`` (:data:`BOUNDED_SEQUENCES`)."""
    checks = []
    for problem in problems:
        checks.append(
            Check(
                f"cold solves, {problem}",
                lambda f, steps, tol, p=problem: cold_solves(f, recorded_sequence(p, steps), tol),
            )
        )
        checks.append(
            Check(
                f"along the sequence, {problem}",
                lambda f, steps, tol, p=problem: along_sequence(f, recorded_sequence(p, steps), tol),
            )
        )
    checks += [
        Check("infeasible QP reported as a failure", lambda f, steps, tol: check_reports_infeasible(f)),
        Check(
            "malformed QP reported as a failure",
            lambda f, steps, tol: check_reports_malformed(f, recorded_sequence("pentagram", steps)),
        ),
        Check(
            "input QP left unmodified",
            lambda f, steps, tol: check_does_not_modify_input(f, recorded_sequence("pentagram", steps)),
        ),
    ]
    for problem in bounded:
        checks.append(
            Check(
                f"bounds respected, {problem}",
                lambda f, steps, tol, p=problem: check_respects_bounds(f, bounded_sequence(p), tol),
            )
        )
    return checks


def check_passes(check: Check, factory: BackendFactory, steps: int, tol: Tolerances) -> None:
    """Run ``check``, raising ``AssertionError`` (with its first failing step) when it fails."""
    outcome = check.run(factory, steps, tol)
    if outcome is not None:
        assert outcome.passed, outcome.failures[0].message


def run_or_skip(check, *args) -> None:
    """Run a check under pytest, turning :class:`NotApplicable` into a skip with its reason."""
    import pytest  # noqa: PLC0415 (optional: pytest is not a dependency of qpbench, only of its test extra)

    try:
        check(*args)
    except NotApplicable as exc:
        pytest.skip(f"does not apply: {exc}")
