"""Section 10 of ``qpbench bench``: warm start against cold on the time-varying sequences.

Per solver that warm starts (the high-accuracy entries of OSQP, ProxQP and QPALM), each
problem's reference sequence is replayed warm and cold in this process, one after the other on
the same QPs, as the warm-start study does (:func:`qpbench.apps.studies.warm_start.run_problem`,
the ratios of :mod:`qpbench.analysis.warm_start`): at every step both solved, the ratio warm/cold
of the iterations and of the solve time, their 10th, 50th and 90th percentiles over the steps,
and their medians per number of bounds and rows entering or leaving the reference's active set
at the step. Below 1 the warm start gains.
"""

from __future__ import annotations

from typing import Any

from qpbench.apps.studies.warm_start import PROBLEMS, SOLVERS, run_problem


def warm_start_gains(
    problems: tuple[str, ...] = PROBLEMS, steps: int | None = 2000, solvers: tuple[str, ...] = SOLVERS
) -> dict[str, Any]:
    """The section's figures: ``summary`` (one row per problem and solver: ``steps`` paired,
    ``iteration_ratio_p10/50/90``, ``time_ratio_p10/50/90``), ``by_changes`` (per problem, solver
    and bin of active-set changes per step: the steps and the median ratios), and the replayed
    ``steps`` (steps 0..``steps`` of each sequence; None: all) and ``problems``."""
    summary: list[dict[str, Any]] = []
    by_changes: list[dict[str, Any]] = []
    for name in problems:
        rows, binned = run_problem(name, solvers, steps)
        summary += rows
        by_changes += binned
    return {"problems": list(problems), "steps": steps, "summary": summary, "by_changes": by_changes}
