"""Scoring solvers on infeasible steps.

A hard limited task (:mod:`qpbench.model.limited_task`) may be infeasible at some step: the arm's
redundancy cannot absorb a limit (with ``n_i = m`` there is none: the three-axis arm's task fixes
its accelerations, so any binding limit makes the step infeasible). On a step the reference
certifies infeasible (:mod:`qpbench.analysis.inequality_reference`: both the interior-point and the active-set
solver report it), a solver's outcome is

- ``detected``: it reports the step infeasible (status ``infeasible``, or a failure whose reason
  names infeasibility, in the solver's own words);
- ``wrong-point``: it returns a "solved" point, which necessarily violates a constraint (the
  violation is recorded: the largest of the bound, inequality and equality violations of
  :mod:`qpbench.analysis.violations`);
- ``failed``: it fails without saying why (for instance qpsolvers' ``found no solution``, which
  hides the solver's status).

**Where the scores come from.** The open loop is the place to score: every solver sees the same
steps, so the counts compare. The closed loop of the reference backend stops at the first
infeasible step of a hard task, and the QPs after it do not exist; the open loop's sequence is
then built along the states of the *soft* form of the same task (:func:`driving_problem`: the
penalty ``w/2 ||J_i x_i - d_i||^2`` with ``w =`` :data:`DRIVER_WEIGHT`, always feasible, driven
by the reference backend), and at each of those states the QP is the hard one. So the sequence
is what a hard-task controller meets along a trajectory that stays close to its task, and the
reference certifies which of its steps are infeasible. In closed loop each solver meets its own
states: a rollout stops at the first step its solver does not solve, and :func:`closed_loop_stop`
certifies that step with the reference (detected, false alarm, or failed at an infeasible step).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from qpbench.analysis.inequality_reference import StepReference
from qpbench.analysis.violations import describe_violation, violations
from qpbench.backends import INFEASIBLE, SOLVED, Solution
from qpbench.core.qp import QPSnapshot
from qpbench.core.status import DIVERGED, NOT_APPLICABLE
from qpbench.model.instance import instantiate

OUTCOMES = ("detected", "wrong-point", "failed")

#: ``w`` (rad^2/m^2) of the soft task that drives the open loop's states when the hard task's
#: closed loop stops at an infeasible step (module docstring): the residual ``||J_i x_i - d_i||``
#: scales as ``1/w`` where a limit binds, so the states stay within about 1e-4 m/s^2 of the task's.
DRIVER_WEIGHT = 1.0e4

#: The per-solver columns of the open-loop summary (:func:`qpbench.analysis.metrics.open_loop_summary`).
COLUMNS = (
    "infeasible_steps",
    "infeasible_detected",
    "infeasible_wrong_point",
    "infeasible_failed",
    "infeasible_violation_max",
    "infeasible_violation_step",
)


def outcome_of(status: str, reason: str, has_point: bool = True) -> str:
    """The outcome (module docstring) of a solve that ended with ``status`` and ``reason``."""
    if status == SOLVED and has_point:
        return "wrong-point"
    if status == INFEASIBLE or "infeasib" in (reason or "").lower():
        return "detected"
    return "failed"


def outcome(sol: Solution) -> str:
    """The outcome of a solve of an infeasible step (module docstring)."""
    return outcome_of(sol.status, sol.reason, sol.x is not None)


def score(solutions: list[tuple[QPSnapshot, Solution]]) -> dict[str, object]:
    """Counts of each outcome over ``(step, solution)`` pairs of infeasible steps, and the worst
    violation a wrong point made (its description, :func:`describe_violation`)."""
    counts = dict.fromkeys(OUTCOMES, 0)
    worst, worst_value = "", -math.inf
    for qp, sol in solutions:
        kind = outcome(sol)
        counts[kind] += 1
        if kind == "wrong-point":
            value = max(violations(qp, sol.x).values())
            if value > worst_value:
                worst_value, worst = value, describe_violation(qp, sol.x, 0.0) or ""
    return {**counts, "steps": len(solutions), "wrong_point_example": worst}


def score_steps(
    status: Sequence[str],
    reasons: Sequence[str],
    reference_status: Sequence[str] | None,
    violation: np.ndarray,
    steps: np.ndarray,
) -> dict[str, float]:
    """The :data:`COLUMNS` of one open-loop replay from its per-step records: ``status`` and
    ``reasons`` of each solve, the reference's status of each step, ``violation`` (the largest of
    the step's bound, inequality and equality violations; NaN for a step without a point) and the
    step indices. ``infeasible_violation_max`` is the largest violation of a wrong point (NaN when
    there is none) and ``infeasible_violation_step`` its step (-1)."""
    out: dict[str, float] = dict.fromkeys(COLUMNS, 0)
    out["infeasible_violation_max"], out["infeasible_violation_step"] = math.nan, -1
    if reference_status is None:
        out.update(dict.fromkeys(COLUMNS[:4], math.nan))
        return out
    for k, ref in enumerate(reference_status):
        if ref != INFEASIBLE:
            continue
        out["infeasible_steps"] += 1
        kind = outcome_of(status[k], reasons[k], bool(np.isfinite(violation[k])))
        out[f"infeasible_{kind.replace('-', '_')}"] += 1
        if kind == "wrong-point" and not violation[k] <= out["infeasible_violation_max"]:
            out["infeasible_violation_max"], out["infeasible_violation_step"] = float(violation[k]), int(steps[k])
    return out


def step_violation(metrics: dict[str, np.ndarray]) -> np.ndarray:
    """Per step, the largest of the bound, inequality and equality violations (NaN without a point)."""
    stacked = np.stack([metrics[f"{kind}_violation"] for kind in ("bound", "inequality", "equality")])
    out = np.full(stacked.shape[1], np.nan)
    has = np.isfinite(stacked).any(axis=0)
    out[has] = np.nanmax(stacked[:, has], axis=0)
    return out


def closed_loop_stop(problem, run) -> str:
    """The closed-loop outcome of a hard limited task's rollout ``run``: ``completed``; or, for a
    rollout that stopped at a step its solver did not solve, that step certified with the
    reference (:class:`~qpbench.analysis.inequality_reference.StepReference`, on the QP rebuilt from the
    recorded state): ``detected`` (reported infeasible, and it is), ``false-alarm`` (reported
    infeasible, but the reference solves it), ``failed`` (failed at an infeasible step),
    ``failed-feasible`` (failed at a feasible step); ``""`` when not a hard limited task or the
    rollout stopped otherwise (diverged, not applicable, interrupted)."""
    limits = problem.limits
    if limits is None or limits.task != "hard" or run.status in (NOT_APPLICABLE, DIVERGED, "interrupted"):
        return ""
    if run.completed:
        return "completed"
    k = run.failed_step
    if k is None or k >= len(run.t) or not np.isfinite(run.q[k]).all():
        return ""
    qp = instantiate(problem).builder.build(float(run.t[k]), run.q[k], run.qd[k], int(k))[0]
    infeasible = StepReference().solve(qp)["status"] == INFEASIBLE
    said = outcome_of(run.status, run.reason, has_point=False) == "detected"
    if said:
        return "detected" if infeasible else "false-alarm"
    return "failed" if infeasible else "failed-feasible"
