"""Task and runtime metrics of a rollout: one row of ``summary.csv``.

Definitions (``e_i(t) = ||f_i(q_i) - h_i - r_d(t)||`` in m, ``t_0`` the problem's
``metrics.transient`` in s, ``K`` the last recorded step):

- ``tracking_error_max``: ``max_{i, t >= t_0} e_i(t)``; ``tracking_error_rms``: RMS of ``e_i(t)``
  over arms and ``t >= t_0``; ``tracking_error_final``: ``max_i e_i(T)``.
- ``consensus_error_max``: ``max_{t >= t_0} ||eps(t)||_2`` (m).
- ``joint_drift_max``: ``max |q(T) - q_d|`` over all joints (rad); NaN when the run stopped early.
- ``qd_norm_max`` / ``qdd_norm_max``: the largest per-arm ``||qd_i||_2`` (rad/s) and
  ``||qdd_i||_2`` (rad/s^2); ``qd_norm_rms`` / ``qdd_norm_rms``: their RMS over arms and steps.
- ``success``: the run completed and ``tracking_error_max <= metrics.success_error`` (m).
- ``solve_time_*_us``: median, 95th and 99th percentiles and maximum of the per-step solve time
  (microseconds), timed around the backend's solve alone, leaving out the first
  ``metrics.warmup_steps`` steps; ``setup_time_us`` apart from it.
- ``iterations_mean``: mean iterations per solved step, for solvers that report them (NaN else).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .simulate import Rollout


def arm_norms(rollout: Rollout, joints: np.ndarray) -> np.ndarray:
    """Per-arm Euclidean norms of a stacked joint array ``(steps, N)`` -> ``(steps, s)``."""
    return np.stack(
        [np.linalg.norm(joints[:, rollout.arm_slice(i)], axis=1) for i in range(rollout.arms)], axis=1
    )


def joint_drift(rollout: Rollout) -> np.ndarray:
    """``|q(T) - q_d|`` per joint (rad), NaN when the run did not reach ``T``."""
    if not rollout.completed or not len(rollout.t):
        return np.full(rollout.q_desired.shape, np.nan)
    return np.abs(rollout.q[-1] - rollout.q_desired)


def _nanmax(values: np.ndarray) -> float:
    values = values[np.isfinite(values)]
    return float(values.max()) if values.size else math.nan


def runtime_stats(times_ns: np.ndarray, warmup: int = 0, prefix: str = "solve_time") -> dict[str, float]:
    """Median, p95, p99 and max (microseconds) of per-step times, the first ``warmup`` left out."""
    times_us = np.asarray(times_ns, dtype=float)[warmup:] / 1e3
    stats = {}
    for label, fn in (("median", np.median), ("p95", lambda v: np.percentile(v, 95)),
                      ("p99", lambda v: np.percentile(v, 99)), ("max", np.max)):
        stats[f"{prefix}_{label}_us"] = float(fn(times_us)) if times_us.size else math.nan
    return stats


def summarize(rollout: Rollout, transient: float, warmup: int = 0, success_error: float = 1e-3) -> dict[str, Any]:
    """The summary row of one rollout (see the module docstring for each column)."""
    after = rollout.t >= transient
    errors = rollout.tracking_error[after]
    eps_norm = np.linalg.norm(rollout.eps[after], axis=1) if after.any() else np.array([])
    solved_steps = np.isfinite(rollout.qdd).all(axis=1) if rollout.qdd.size else np.zeros(len(rollout.t), bool)
    row: dict[str, Any] = {
        "problem": rollout.problem,
        "solver": rollout.solver,
        "status": rollout.status,
        "failed_step": rollout.failed_step if rollout.failed_step is not None else -1,
        "reason": rollout.reason,
        "steps_solved": int(solved_steps.sum()),
        "tracking_error_max": _nanmax(errors.ravel()) if errors.size else math.nan,
        "tracking_error_rms": float(np.sqrt(np.mean(errors**2))) if errors.size else math.nan,
        "tracking_error_final": float(rollout.tracking_error[-1].max()) if len(rollout.t) else math.nan,
        "consensus_error_max": _nanmax(eps_norm),
        "joint_drift_max": float(joint_drift(rollout).max()) if rollout.q_desired.size else math.nan,
    }
    for name, data in (("qd", rollout.qd), ("qdd", rollout.qdd)):
        norms = arm_norms(rollout, data).ravel() if len(rollout.t) else np.zeros(0)
        row[f"{name}_norm_max"] = _nanmax(norms)
        finite = norms[np.isfinite(norms)]
        row[f"{name}_norm_rms"] = float(np.sqrt(np.mean(finite**2))) if finite.size else math.nan
    row["success"] = bool(rollout.completed and row["tracking_error_max"] <= success_error)
    row.update(runtime_stats(rollout.solve_time_ns[solved_steps], warmup))
    row["iterations_mean"] = _iterations_mean(rollout.iterations[solved_steps])
    row["setup_time_us"] = rollout.setup_time_ns / 1e3
    row["build_time_median_us"] = float(np.median(rollout.build_time_ns) / 1e3) if len(rollout.t) else math.nan
    return row


def _iterations_mean(iterations: np.ndarray) -> float:
    """Mean iteration count over the steps that report one (``-1`` marks a solver that does not)."""
    reported = iterations[iterations >= 0]
    return float(reported.mean()) if reported.size else math.nan


def open_loop_summary(run, warmup: int = 0) -> dict[str, Any]:
    """The summary row of an open-loop replay (:class:`qpbench.harness.OpenLoopRun`).

    Accuracy columns are medians and maxima over the solved steps of the metrics of
    :mod:`qpbench.accuracy`; ``success_rate`` is the fraction of steps solved.
    """
    r = run.result
    solved = np.array([s == "solved" for s in r.status])
    row: dict[str, Any] = {"solver": run.label, "backend": run.backend, "warm_start": run.mode,
                           "steps": len(r.status), "success_rate": float(solved.mean()) if solved.size else math.nan}
    if r.status and all(s == "not-applicable" for s in r.status):  # e.g. no inequalities (qpbench.limits)
        row["success_rate"] = math.nan
        row["status"] = "not-applicable"
    for name in ("primal_error_rel", "primal_residual", "dual_residual", "duality_gap", "objective_gap_rel",
                 "kkt_residual", "bound_violation", "inequality_violation", "equality_violation", "task_residual"):
        values = r.metrics[name][solved]
        values = values[np.isfinite(values)]
        row[f"{name}_median"] = float(np.median(values)) if values.size else math.nan
        row[f"{name}_max"] = float(values.max()) if values.size else math.nan
    row.update(runtime_stats(r.solve_time_ns[solved], warmup))
    row["iterations_mean"] = _iterations_mean(r.iterations[solved])
    row["setup_time_us"] = r.setup_time_ns / 1e3
    row["convert_time_median_us"] = float(np.median(r.convert_time_ns[solved]) / 1e3) if solved.any() else math.nan
    return row


#: Relative primal errors at or below this are "exact" for the accuracy ranking: the bar the exact
#: backends meet against the reference (1e-9 relative), far above round-off (~1e-13) and far below
#: any iterative solver's tolerance in its own terms that a benchmark would compare.
RANK_TOLERANCE = 1e-9


def accuracy_rank(errors) -> "np.ndarray":
    """Ranks (1 = most accurate, ties share the lowest rank, NaN last) of relative primal errors,
    with every error at or below :data:`RANK_TOLERANCE` counted as equal to it, so that solvers
    within the comparison tolerance tie instead of being ordered by round-off."""
    import pandas as pd

    values = pd.Series(np.asarray(errors, dtype=float))
    return values.clip(lower=RANK_TOLERANCE).rank(method="min", na_option="bottom").astype(int).to_numpy()
