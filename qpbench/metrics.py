"""Task and runtime metrics of a rollout: one row of ``summary.csv``.

Definitions (``e_i(t) = ||f_i(q_i) - h_i - r_d(t)||`` in m, ``t_0`` the problem's
``metrics.transient`` in s, ``K`` the last recorded step):

- ``tracking_error_max``: ``max_{i, t >= t_0} e_i(t)``; ``tracking_error_rms``: RMS of ``e_i(t)``
  over arms and ``t >= t_0``; ``tracking_error_final``: ``max_i e_i(T)``.
- ``consensus_error_max``: ``max_{t >= t_0} ||eps(t)||_2`` (m).
- ``joint_drift_max``: ``max |q(T) - q_d|`` over all joints (rad); NaN when the run stopped early.
- ``qd_norm_max`` / ``qdd_norm_max``: the largest per-arm ``||qd_i||_2`` (rad/s) and
  ``||qdd_i||_2`` (rad/s^2).
- ``solve_time_*_us``: median, 95th and 99th percentiles and maximum of the per-step solve time
  (microseconds), timed around the backend's solve alone; ``setup_time_us`` apart from it.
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
    if not rollout.completed:
        return np.full(rollout.q_desired.shape, np.nan)
    return np.abs(rollout.q[-1] - rollout.q_desired)


def _nanmax(values: np.ndarray) -> float:
    values = values[np.isfinite(values)]
    return float(values.max()) if values.size else math.nan


def summarize(rollout: Rollout, transient: float) -> dict[str, Any]:
    """The summary row of one rollout (see the module docstring for each column)."""
    after = rollout.t >= transient
    errors = rollout.tracking_error[after]
    eps_norm = np.linalg.norm(rollout.eps[after], axis=1) if after.any() else np.array([])
    solved_steps = np.isfinite(rollout.qdd).all(axis=1)
    times_us = rollout.solve_time_ns[solved_steps] / 1e3
    row: dict[str, Any] = {
        "problem": rollout.problem,
        "solver": rollout.solver,
        "status": rollout.status,
        "failed_step": rollout.failed_step if rollout.failed_step is not None else -1,
        "reason": rollout.reason,
        "steps_solved": int(solved_steps.sum()),
        "tracking_error_max": _nanmax(errors.ravel()) if errors.size else math.nan,
        "tracking_error_rms": float(np.sqrt(np.mean(errors**2))) if errors.size else math.nan,
        "tracking_error_final": float(rollout.tracking_error[-1].max()),
        "consensus_error_max": _nanmax(eps_norm),
        "joint_drift_max": float(joint_drift(rollout).max()),
        "qd_norm_max": _nanmax(arm_norms(rollout, rollout.qd).ravel()),
        "qdd_norm_max": _nanmax(arm_norms(rollout, rollout.qdd).ravel()),
    }
    for label, fn in (("median", np.median), ("p95", lambda v: np.percentile(v, 95)),
                      ("p99", lambda v: np.percentile(v, 99)), ("max", np.max)):
        row[f"solve_time_{label}_us"] = float(fn(times_us)) if times_us.size else math.nan
    its = rollout.iterations[solved_steps]
    its = its[its >= 0]
    row["iterations_mean"] = float(its.mean()) if its.size else math.nan
    row["setup_time_us"] = rollout.setup_time_ns / 1e3
    row["build_time_median_us"] = float(np.median(rollout.build_time_ns) / 1e3)
    return row
