"""What each type of joint limit costs a limited problem: the joint drift and the task residual of
its closed loop against the same problem without that limit type.

For a problem with a ``[limits]`` section and each limit type ``T`` it applies (position,
velocity, acceleration, torque; :data:`qpbench.analysis.binding.BOUND_TYPES`), the closed loop
is run with ``exact-structured`` (the exact solver of a limited step) twice: on the problem as
it is, and on the problem without ``T`` (``T`` left out of ``limits.apply``, or ``limits.torque
= false``; every other setting as it is, so a soft task stays soft). When ``T`` is the only
limit type, the problem without it has no ``[limits]`` section (the hard task of scheme (10)),
and its task residual is not recorded (NaN). The costs, with ``D = max_j |q_j(T) - q_d,j|``
(rad, :func:`qpbench.analysis.metrics.joint_drift`) and ``R = max_k ||A_eq x_k - b_eq||_inf``
(m/s^2, :func:`qpbench.model.limits.task_residual`):

    drift_cost = D(with) - D(without),   residual_cost = R(with) - R(without),

and, beside them, the median task residual and the largest tracking error after the transient (m)
with and without. These rollouts are made in the
run (a report renders from the run's records alone), and written as ``limit_costs.csv``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pandas as pd

from qpbench.analysis.binding import BOUND_TYPES, active_shares, rollout_activity
from qpbench.analysis.metrics import summarize
from qpbench.backends import create_backend
from qpbench.core.records import Rollout
from qpbench.engine.simulate import rollout
from qpbench.model.instance import Instance, instantiate
from qpbench.spec.problem import Problem, problem_from_dict

#: The backend whose closed loop the costs are measured with.
COST_BACKEND = "exact-structured"
COLUMNS = [
    "limit",
    "steps_active",
    "without",
    "status_without",
    "joint_drift_max",
    "joint_drift_max_without",
    "drift_cost",
    "task_residual_max",
    "task_residual_max_without",
    "residual_cost",
    "task_residual_median",
    "task_residual_median_without",
    "tracking_error_max",
    "tracking_error_max_without",
]


def applied_types(problem: Problem) -> list[str]:
    """The limit types ``problem`` applies, in the order of :data:`BOUND_TYPES` (empty without
    ``[limits]``)."""
    limits = problem.limits
    if limits is None:
        return []
    return [kind for kind in BOUND_TYPES if kind in limits.apply or (kind == "torque" and limits.torque)]


def without_limit(problem: Problem, kind: str) -> tuple[Problem, str]:
    """``problem`` without the limit type ``kind`` and a description of what is left: ``kind``
    out of ``limits.apply`` (or ``limits.torque = false``), or no ``[limits]`` section when
    ``kind`` was the only type."""
    kinds = applied_types(problem)
    if kind not in kinds:
        raise ValueError(f"problem {problem.name} does not apply {kind!r} limits (it applies {kinds})")
    resolved: dict[str, Any] = dict(problem.resolved)
    limits = dict(resolved["limits"])
    left = [k for k in kinds if k != kind]
    if not left:
        resolved.pop("limits")
        what = "no limits (hard task)"
    else:
        if kind == "torque":
            limits.pop("torque", None)
            limits.pop("torque_scale", None)
            limits["overrides"] = [
                {key: value for key, value in item.items() if key != "torque"}
                for item in limits["overrides"]
                if set(item) - {"arm", "joint", "torque"}
            ]
        else:
            limits["apply"] = [k for k in limits["apply"] if k != kind]
        resolved["limits"] = limits
        what = ", ".join(left)
    return problem_from_dict(resolved, f"{problem.source} without its {kind} limits"), what


def _largest(values: np.ndarray | None) -> float:
    if values is None or not np.isfinite(values).any():
        return math.nan
    return float(np.nanmax(values))


def _measures(problem: Problem, run: Rollout) -> dict[str, float]:
    m = problem.metrics
    row = summarize(run, m.transient, m.warmup_steps, m.success_error, problem.duration)
    return {
        "joint_drift_max": row["joint_drift_max"] if run.completed else math.nan,
        "task_residual_max": _largest(getattr(run, "task_residual", None)),
        "task_residual_median": row["task_residual_median"],
        "tracking_error_max": row["tracking_error_max"],
    }


def limit_costs(
    problem: Problem, base: Rollout | None = None, noise: Any = "problem", instance: Instance | None = None
) -> pd.DataFrame:
    """One row per limit type ``problem`` applies (columns :data:`COLUMNS`; module docstring):
    the share of steps it binds (``steps_active``, :mod:`qpbench.analysis.binding`) and the
    drift, task residual and tracking error with and without it, from closed loops of
    :data:`COST_BACKEND`. ``base`` is that backend's rollout of ``problem`` when the run has one
    (else it is rolled out here); ``noise`` as :func:`qpbench.engine.simulate.rollout` takes it.
    Empty for a problem without limits. ``instance``: the run's instance of ``problem`` to reuse
    (built here when None); each problem without a limit type gets its own, one at a time."""
    kinds = applied_types(problem)
    if not kinds:
        return pd.DataFrame(columns=COLUMNS)
    if instance is None:
        instance = instantiate(problem)
    if base is None:
        base = rollout(problem, create_backend(COST_BACKEND), instance=instance, noise=noise)
    shares = active_shares(rollout_activity(problem, base, instance))
    del instance  # (the caller's stays; one built here is freed before the loops below)
    with_limits = _measures(problem, base)
    rows = []
    for kind in kinds:
        other, what = without_limit(problem, kind)
        run = rollout(other, create_backend(COST_BACKEND), noise=noise)
        without = _measures(other, run)
        rows.append(
            {
                "limit": kind,
                "steps_active": shares[f"{kind}_active"],
                "without": what,
                "status_without": run.status,
                "joint_drift_max": with_limits["joint_drift_max"],
                "joint_drift_max_without": without["joint_drift_max"],
                "drift_cost": with_limits["joint_drift_max"] - without["joint_drift_max"],
                "task_residual_max": with_limits["task_residual_max"],
                "task_residual_max_without": without["task_residual_max"],
                "residual_cost": with_limits["task_residual_max"] - without["task_residual_max"],
                "task_residual_median": with_limits["task_residual_median"],
                "task_residual_median_without": without["task_residual_median"],
                "tracking_error_max": with_limits["tracking_error_max"],
                "tracking_error_max_without": without["tracking_error_max"],
            }
        )
    return pd.DataFrame(rows, columns=COLUMNS)
