"""Scoring solvers on infeasible steps.

A hard limited task (:mod:`qpbench.limits.task`) may be infeasible at some step: the arm's
redundancy cannot absorb a limit (with ``n_i = m`` there is none: the three-axis arm's task fixes
its accelerations, so any binding limit makes the step infeasible). On a step the reference
certifies infeasible (:mod:`qpbench.limits.reference`: both the interior-point and the active-set
solver report it), a solver's outcome is

- ``detected``: it reports the step infeasible (status ``infeasible``, or a failure whose reason
  names infeasibility, in the solver's own words);
- ``wrong-point``: it returns a "solved" point, which necessarily violates a constraint (the
  violation is recorded);
- ``failed``: it fails without saying why (for instance qpsolvers' ``found no solution``, which
  hides the solver's status).
"""

from __future__ import annotations

from ..backends import SOLVED, Solution
from ..qp import QPSnapshot
from .violations import describe_violation

OUTCOMES = ("detected", "wrong-point", "failed")


def outcome(sol: Solution) -> str:
    """The outcome of a solve of an infeasible step (module docstring)."""
    if sol.status == SOLVED and sol.x is not None:
        return "wrong-point"
    if sol.status == "infeasible" or "infeasib" in sol.reason.lower():
        return "detected"
    return "failed"


def score(solutions: list[tuple[QPSnapshot, Solution]]) -> dict[str, object]:
    """Counts of each outcome over ``(step, solution)`` pairs of infeasible steps, and the worst
    violation a wrong point made (its description)."""
    counts = dict.fromkeys(OUTCOMES, 0)
    worst = ""
    for qp, sol in solutions:
        kind = outcome(sol)
        counts[kind] += 1
        if kind == "wrong-point" and not worst:
            worst = describe_violation(qp, sol.x, 0.0) or ""
    return {**counts, "steps": len(solutions), "wrong_point_example": worst}
