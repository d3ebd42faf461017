"""One verdict per rollout, computed from its records by one rule, the same in every loop mode.

The verdicts (docs/verdicts.md gives each one's exit status):

- ``not-applicable``: the solver was not run (it lacks what the problem needs; the reason says what).
- ``diverged``: the loop stopped because the tracking error or a joint speed passed its divergence
  threshold (``simulation.divergence_error``, m; ``simulation.divergence_velocity``, rad/s).
- ``failed``: the loop stopped for any other reason (a solve failed or returned no answer, a budget,
  an answer that broke a limit in the ideal loop, a crash, an interruption).
- ``degraded``: the loop completed, but a checked limit was broken by more than
  :data:`~qpbench.analysis.violations.LIMIT_TOLERANCE` of it, the arms never received a command, or
  the task was not tracked (``tracking_error_max`` above the tracking bound).
- ``solved``: the loop completed, every checked limit held within its tolerance, the arms received
  commands, and ``tracking_error_max <= `` the tracking bound.

The tracking bound is ``metrics.success_error`` (m), unless the reference closed loop (the exact
solve, ideal loop) itself does not track within it (a point-to-point approach, a short run): then it
is :data:`REFERENCE_MARGIN` times the reference's ``tracking_error_max``, and the verdict says so.

A degraded or failed verdict names the worst violation (kind, size in its unit and relative to the
limit, arm, joint, step) and its cause (:func:`cause`): the backend's answer, a budget (the iterate
at ``realtime.iterations``), a held command, a late command, the fixed pipeline's delayed command,
or a QP the loop made infeasible (:func:`loop_infeasibility`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from qpbench.analysis.violations import COLLISION, LIMIT_TOLERANCE, VIOLATION_KINDS
from qpbench.core.records import Rollout
from qpbench.core.status import DIVERGED, INFEASIBLE, NOT_APPLICABLE, SOLVED

VERDICTS = ("solved", "degraded", "failed", "diverged", "not-applicable")
#: How a ``degraded`` verdict that is only the task not tracked begins (no limit broken, commands received).
NOT_TRACKED = "the task is not tracked"
#: The reference closed loop's solvers: the exact KKT solves (qpbench.engine.replay.reference_backend).
REFERENCE_SOLVERS = ("exact", "exact-structured", "exact-lu", "exact-sparse")
#: A solver tracks as well as the reference when its error is at most 1.1 times the reference
#: loop's (the same QPs solved to a solver's tolerance move the error by far less than 10 %).
REFERENCE_MARGIN = 1.1


@dataclass(frozen=True)
class Violation:
    """The worst recorded limit violation of a rollout: ``kind`` (position, velocity, acceleration,
    torque, collision), ``size`` (in ``unit``) and ``relative`` (``size / max(1, |limit|)``; for
    the collision margin ``LIMIT_TOLERANCE size / [collision] tolerance``,
    :func:`qpbench.analysis.collision.margin_violation`), the ``arm`` and ``joint`` (1-based; for
    a torque row, the row and joint -1; for the margin, the candidate pair and -1), the ``step``
    and its ``cause``."""

    kind: str
    unit: str
    size: float
    relative: float
    arm: int
    joint: int
    step: int
    cause: str

    def describe(self) -> str:
        """One line: what, where, how much, why."""
        if self.kind == VIOLATION_KINDS[COLLISION][0]:  # (relative: LIMIT_TOLERANCE x size / the margin's tolerance)
            return (
                f"collision margin passed: two arms' capsules {self.size:.3g} {self.unit} inside it "
                f"({self.relative / LIMIT_TOLERANCE:.3g} x [collision] tolerance) at candidate pair {self.arm}, "
                f"step {self.step}; cause: {self.cause}"
            )
        where = f"arm {self.arm}, joint {self.joint}" if self.joint > 0 else f"row {self.arm}"
        return (
            f"{self.kind} limit broken by {self.size:.3g} {self.unit} ({self.relative:.3g} of the limit) at {where}, "
            f"step {self.step}; cause: {self.cause}"
        )


@dataclass(frozen=True)
class Verdict:
    """A rollout's verdict (:data:`VERDICTS`), why, its worst violation (or None) and the tracking
    bound it was judged against (m) with where that bound comes from."""

    verdict: str
    reason: str
    worst: Violation | None
    tracking_bound: float
    tracking_basis: str

    @property
    def success(self) -> bool:
        """``verdict == "solved"``."""
        return self.verdict == SOLVED

    @property
    def limit_broken(self) -> bool:
        """Whether a checked limit was passed by more than its tolerance."""
        return self.worst is not None and self.worst.relative > LIMIT_TOLERANCE


def cause(rollout: Rollout, step: int, kind: int) -> str:
    """What put the limit of ``kind`` out at ``step``: a state limit (position, velocity, the
    collision margin) by the command applied during the step before, an acceleration or torque
    limit by the step's own."""
    j = step - 1 if kind in (1, 2, COLLISION) and step > 0 else step
    trace = rollout.realtime
    if trace is None:
        return "the backend's answer"
    source = int(trace.applied_from[j])
    if source < 0:
        return f"a held command (zero acceleration at step {j}: no answer had arrived yet)"
    if source == j:
        return "a budget (the iterate at realtime.iterations)" if trace.budget_hit[j] else "the backend's answer"
    if trace.miss[source]:
        return f"a late command (the answer of step {source}, past its deadline, acting at step {j})"
    if int(trace.delay[source]) == j - source:
        return f"the pipeline's delayed command (the answer of step {source}, on time at step {j})"
    return f"a held command (the answer of step {source}, still acting at step {j})"


def loop_infeasibility(rollout: Rollout) -> str | None:
    """Why a stop was the loop's doing, or None: the step's QP was infeasible and the command
    applied the step before was not that step's own answer (held, late or delayed), so the state
    had left the set from which the limits can be met under the commands the loop applied."""
    k = rollout.failed_step
    trace = rollout.realtime
    infeasible = rollout.status == INFEASIBLE or "infeasible" in rollout.reason.lower()  # (OSQP: failed)
    if not infeasible or trace is None or k is None or k < 1:
        return None
    source = int(trace.applied_from[k - 1])
    if source == k - 1:
        return None
    applied = "zero acceleration (no answer yet)" if source < 0 else f"the answer of step {source}"
    return (
        f"the loop made step {k}'s QP infeasible: it applied {applied} during step {k - 1}, not that step's own "
        "answer, and the state left the set from which the limits can be met (the loop's doing, not the solver's)"
    )


def worst_recorded(rollout: Rollout) -> Violation | None:
    """The largest recorded violation (:attr:`Rollout.violation`, relative), or None without records."""
    rel = getattr(rollout, "violation", None)
    if rel is None or not rel.size or not np.isfinite(np.nan_to_num(rel, nan=-np.inf)).any():
        return None
    k = int(np.nanargmax(np.where(np.isnan(rel), -np.inf, rel)))
    kind = int(rollout.violation_kind[k])
    if kind == 0:
        return None
    index = int(rollout.violation_index[k])
    name, unit = VIOLATION_KINDS[kind]
    if kind == 4:
        arm, joint = index, -1
    elif kind == COLLISION:  # (the candidate pair's row, 1-based)
        arm, joint = index + 1, -1
    else:
        offsets = np.concatenate([[0], np.cumsum(rollout.joints_per_arm)])
        a = int(np.searchsorted(offsets, index, side="right")) - 1
        arm, joint = a + 1, index - int(offsets[a]) + 1
    size = float(rollout.violation_abs[k])
    return Violation(name, unit, size, float(rel[k]), arm, joint, int(rollout.step[k]), cause(rollout, k, kind))


def tracking_bound(success_error: float, reference_error: float | None) -> tuple[float, str]:
    """The tracking bound (m) and its basis (module docstring)."""
    if reference_error is not None and math.isfinite(reference_error) and reference_error > success_error:
        return REFERENCE_MARGIN * reference_error, (
            f"{REFERENCE_MARGIN} x the reference loop's error {reference_error:.3g} m (the reference itself does "
            f"not track within metrics.success_error = {success_error:g} m)"
        )
    return success_error, f"metrics.success_error = {success_error:g} m"


@dataclass(frozen=True)
class Evidence:
    """What a verdict reads of a rollout's steps, gathered once from every step (:meth:`of`): its
    ``status`` and ``reason``, its worst recorded violation (:func:`worst_recorded`), why a stop
    was the loop's doing (:func:`loop_infeasibility`) and whether the arms never received a command
    (every step's applied answer ``-1``). A run keeps it for a rollout whose per-step arrays it lets
    go before the reference loop, which the verdict also reads, has run."""

    status: str
    reason: str
    worst: Violation | None
    infeasibility: str | None
    never_commanded: bool

    @classmethod
    def of(cls, rollout: Rollout) -> Evidence:
        """The evidence of ``rollout``'s records (every step it holds)."""
        trace = rollout.realtime
        never = trace is not None and len(trace.applied_from) and bool((trace.applied_from < 0).all())
        return cls(rollout.status, rollout.reason, worst_recorded(rollout), loop_infeasibility(rollout), bool(never))


def judge(
    rollout: Rollout | Evidence, tracking_error_max: float, success_error: float, reference_error: float | None = None
) -> Verdict:
    """The verdict of ``rollout`` (module docstring; a rollout or its :class:`Evidence`);
    ``tracking_error_max`` its after-transient maximum (m,
    :func:`qpbench.analysis.metrics.summarize`), ``reference_error`` the reference closed loop's
    (None when the run has none)."""
    bound, basis = tracking_bound(success_error, reference_error)
    evidence = rollout if isinstance(rollout, Evidence) else Evidence.of(rollout)
    worst = evidence.worst
    broken = worst is not None and worst.relative > LIMIT_TOLERANCE
    named = f"; worst violation: {worst.describe()}" if broken else ""
    if evidence.status == NOT_APPLICABLE:
        return Verdict(NOT_APPLICABLE, evidence.reason, None, bound, basis)
    if evidence.status == DIVERGED:
        return Verdict(DIVERGED, evidence.reason + named, worst, bound, basis)
    if evidence.status != SOLVED:
        why = evidence.infeasibility
        reason = f"{why}; {evidence.reason}" if why else evidence.reason
        return Verdict("failed", reason + named, worst, bound, basis)
    if evidence.never_commanded:
        return Verdict(
            "degraded", "the arms never received a command (every answer dropped)" + named, worst, bound, basis
        )
    if broken:
        return Verdict("degraded", worst.describe(), worst, bound, basis)
    if not tracking_error_max <= bound:  # also NaN
        return Verdict(
            "degraded", f"{NOT_TRACKED}: error {tracking_error_max:.3g} m above {basis}", worst, bound, basis
        )
    return Verdict(SOLVED, f"completed, every checked limit held, tracking within {basis}", worst, bound, basis)
