"""Why a configured solver did not run a problem, or could not follow it: the closed loop's
``not-applicable`` and ``diverged`` rows of solvers whose design explains them, said in words
(the run report's "Why these rows" lines).

Each sentence follows from the recorded row by one rule:

- a ``not-applicable`` row whose reason names the dynamics noise channel: the solver keeps no
  state between steps (it solves each QP anew), and the dynamics channel perturbs the state of a
  neural-dynamics solver's own ODE, so there is nothing to perturb; the row is a label, not a
  failure;
- a ``not-applicable`` row whose reason names bounds or inequalities: the solver takes
  equality-constrained QPs only;
- a ``diverged`` row of the ``gnn`` backend: the gradient network
  ``dzeta/dt = -gamma Gamma'(Gamma zeta - Upsilon)`` has no time-derivative feedforward, so on a
  time-varying QP it lags the moving solution; the lag grows until a divergence threshold ends
  the run (its reason names which, and when).

The exit status of a run with such rows is not decided here (docs/verdicts.md).
"""

from __future__ import annotations

from typing import Any

import pandas as pd

NOISE_CHANNEL = (
    "{solver} solves each QP anew and keeps no state from one step to the next; noise on the dynamics "
    "channel perturbs the state of a neural-dynamics solver's own differential equation, so for {solver} there "
    "is nothing to perturb. The row is labelled, not run: it says nothing against {solver}."
)
EQUALITIES_ONLY = (
    "{solver} takes equality-constrained QPs only; this problem's QPs have bounds or inequality rows, so it was "
    "labelled, not run."
)
GRADIENT_LAG = (
    "{solver} is the gradient neural network (the classical baseline the paper compares with): "
    "dzeta/dt = -gamma Gamma'(Gamma zeta - Upsilon) has no time-derivative feedforward, so on a time-varying "
    "QP it lags the moving solution, and the lag grows as the path moves. Here it grew until {reason}. "
    "That is the expected behaviour of this method, not a fault of the run."
)


def explanation(row: dict[str, Any], backend: str | None) -> str | None:
    """The sentence for one summary row (its ``solver``, ``status``, ``reason``) of ``backend``,
    or None when no rule applies."""
    status, reason, solver = row.get("status"), str(row.get("reason") or ""), row.get("solver")
    if status == "not-applicable" and "noise channel" in reason:
        return NOISE_CHANNEL.format(solver=solver)
    if status == "not-applicable" and ("bounds" in reason or "inequalit" in reason):
        return EQUALITIES_ONLY.format(solver=solver)
    if status == "diverged" and backend == "gnn":
        return GRADIENT_LAG.format(solver=solver, reason=reason or "a divergence threshold stopped it")
    return None


def explanation_lines(meta: dict[str, Any], summary: pd.DataFrame | None) -> list[str]:
    """The report's "Why these rows" lines (Markdown), or nothing when no row needs one."""
    if summary is None or not len(summary):
        return []
    solvers = meta.get("solvers", {})
    said = []
    for row in summary.to_dict("records"):
        backend = solvers.get(row.get("solver"), {}).get("backend")
        text = explanation(row, backend)
        if text is not None:
            said.append(f"- **{row['solver']}** ({row['status']}): {text}")
    return ["### Why these rows", "", *said, ""] if said else []
