"""Task and runtime metrics of a rollout: one row of ``summary.csv``.

Definitions (``e_i(t) = ||f_i(q_i) - h_i - r_d(t)||`` in m, ``t_0`` the problem's
``metrics.transient`` in s, ``K`` the last recorded step):

- ``tracking_error_max``: ``max_{i, t >= t_0} e_i(t)``; ``tracking_error_rms``: RMS of ``e_i(t)``
  over arms and ``t >= t_0``; ``tracking_error_final``: ``max_i e_i(T)``.
- ``consensus_error_max``: ``max_{t >= t_0} ||eps(t)||_2`` (m).
- ``joint_drift_max``: ``max |q(T) - q_d|`` over all joints (rad); NaN when the run stopped early.
- ``task_residual_median`` / ``task_residual_max``: median and maximum over the solved steps of
  the task residual ``||A_eq x - b_eq||_inf`` (m/s^2) of scheme (10) (problems with joint limits,
  :func:`qpbench.model.limits.task_residual`: what the soft task gives up for the limits; round-off for
  the hard task); NaN for other problems.
- ``qd_norm_max`` / ``qdd_norm_max``: the largest per-arm ``||qd_i||_2`` (rad/s) and
  ``||qdd_i||_2`` (rad/s^2); ``qd_norm_rms`` / ``qdd_norm_rms``: their RMS over arms and steps.
- ``qdd_rms``: the RMS of the commanded joint accelerations over every (solved step, joint) pair,
  ``sqrt(mean_{k, j} qdd_j(k)^2)`` (rad/s^2), the per-joint scale of what the controller asks
  for (``qdd_norm_rms / sqrt(n)`` for ``n`` joints per arm).
- MuJoCo plant only: ``torque_rms``, the RMS of the applied joint torques over every (solved
  step, joint) pair, ``sqrt(mean_{k, j} tau_j(k)^2)`` (N m); ``torque_max``, the largest
  ``|tau_j(k)|`` (N m); ``saturation_fraction`` and ``saturated_steps``
  (:func:`plant_summary`). NaN for the kinematic plant.
- ``verdict``, ``verdict_reason``, ``success`` (``verdict == "solved"``: completed, every checked limit
  held, tracking within ``metrics.success_error`` m or the reference loop's error) and
  ``worst_violation`` (:func:`verdict_columns`, :mod:`qpbench.analysis.verdict`).
- ``solve_time_*_us``: median, 95th and 99th percentiles and maximum of the per-step solve time
  (microseconds), timed around the backend's solve alone, leaving out the first
  ``metrics.warmup_steps`` steps; ``setup_time_us`` apart from it.
- ``iterations_mean``: mean iterations per solved step, for solvers that report them (NaN else).
- ``warnings``: what the row's numbers should be read with (empty when nothing): a transient
  ``t_0`` not shorter than the run's duration ``T`` (a run shortened with ``--set
  time.duration=...`` under a problem's 2 s transient) is clipped to ``T / 2``, so that the
  after-transient metrics cover the second half of the run instead of being empty (NaN), and
  the clip is said here; so is a warm-up ``metrics.warmup_steps`` that would leave out every
  solved step (it is clipped to half of them).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from qpbench.analysis.accuracy import METRICS
from qpbench.analysis.infeasibility import COLUMNS, outcome_of, score_steps, step_violation
from qpbench.analysis.timing import timing_summary
from qpbench.analysis.verdict import judge
from qpbench.core.records import Rollout, arm_norms
from qpbench.core.status import ITERATION_LIMIT, NOT_APPLICABLE

#: The accuracy metrics (:data:`qpbench.analysis.accuracy.METRICS`) an open-loop summary gives medians
#: and maxima of: all but the absolute primal error and objective gap (their relative forms
#: are summarised) and the active-bound and active-row counts (reported by the limits section).
SUMMARISED_METRICS = tuple(
    m for m in METRICS if m not in ("primal_error", "objective_gap", "active_bounds", "active_rows")
)


def joint_drift(rollout: Rollout) -> np.ndarray:
    """``|q(T) - q_d|`` per joint (rad), NaN when the run did not reach ``T``."""
    if not rollout.completed or not len(rollout.t):
        return np.full(rollout.q_desired.shape, np.nan)
    return np.abs(rollout.q[-1] - rollout.q_desired)


def joint_rms(values: np.ndarray) -> float:
    """``sqrt(mean_{k, j} v_j(k)^2)`` over the steps ``k`` (rows) whose every entry is finite
    and every joint ``j`` (columns) of a ``(steps, N)`` array, in the array's units; NaN when no
    row is finite."""
    values = np.asarray(values, dtype=float)
    if values.ndim != 2:
        raise ValueError(f"joint_rms: values must be a (steps, joints) array, got shape {values.shape}")
    rows = values[np.isfinite(values).all(axis=1)] if values.size else values
    return float(np.sqrt(np.mean(rows**2))) if rows.size else math.nan


def _nanmax(values: np.ndarray) -> float:
    values = values[np.isfinite(values)]
    return float(values.max()) if values.size else math.nan


def runtime_stats(times_ns: np.ndarray, warmup: int = 0, prefix: str = "solve_time") -> dict[str, float]:
    """Median, p95, p99 and max (microseconds) of per-step times, the first ``warmup`` left out."""
    times_us = np.asarray(times_ns, dtype=float)[warmup:] / 1e3
    stats = {}
    for label, fn in (
        ("median", np.median),
        ("p95", lambda v: np.percentile(v, 95)),
        ("p99", lambda v: np.percentile(v, 99)),
        ("max", np.max),
    ):
        stats[f"{prefix}_{label}_us"] = float(fn(times_us)) if times_us.size else math.nan
    return stats


def clipped_transient(transient: float, duration: float | None) -> tuple[float, str]:
    """The transient the after-transient metrics use, and the warning when it was clipped: a
    transient not shorter than the run (``duration``, s) is clipped to half the run."""
    if duration is None or transient < duration:
        return transient, ""
    used = duration / 2
    return used, (
        f"metrics.transient = {transient:g} s is not shorter than the run ({duration:g} s): the "
        f"after-transient metrics (tracking_error_max, _rms, consensus_error_max) use t >= {used:g} s "
        "(the second half of the run); set metrics.transient below time.duration to choose"
    )


def clipped_warmup(warmup: int, solved: int) -> tuple[int, str]:
    """The warm-up the runtime statistics leave out, and the warning when it was clipped: a
    warm-up that would leave out every one of the ``solved`` steps is clipped to half of them."""
    if solved == 0 or warmup < solved:
        return warmup, ""
    used = solved // 2
    return used, (
        f"metrics.warmup_steps = {warmup} would leave out all {solved} solved step(s): the runtime "
        f"statistics leave out the first {used}"
    )


def summarize(
    rollout: Rollout, transient: float, warmup: int = 0, success_error: float = 1e-3, duration: float | None = None
) -> dict[str, Any]:
    """The summary row of one rollout (see the module docstring for each column); ``duration``
    (s), the run's planned length, lets a transient longer than the run be clipped."""
    transient, warning = clipped_transient(transient, duration)
    after = rollout.t >= transient
    errors = rollout.tracking_error[after]
    eps_norm = np.linalg.norm(rollout.eps[after], axis=1) if after.any() else np.array([])
    solved_steps = np.isfinite(rollout.qdd).all(axis=1) if rollout.qdd.size else np.zeros(len(rollout.t), bool)
    if rollout.realtime is not None:  # the steps whose QP was solved (the others held a command)
        solved_steps &= rollout.realtime.solved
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
    residual = getattr(rollout, "task_residual", None)
    residual = residual[np.isfinite(residual)] if residual is not None else np.zeros(0)
    row["task_residual_median"] = float(np.median(residual)) if residual.size else math.nan
    row["task_residual_max"] = float(residual.max()) if residual.size else math.nan
    for name, data in (("qd", rollout.qd), ("qdd", rollout.qdd)):
        norms = arm_norms(rollout, data).ravel() if len(rollout.t) else np.zeros(0)
        row[f"{name}_norm_max"] = _nanmax(norms)
        finite = norms[np.isfinite(norms)]
        row[f"{name}_norm_rms"] = float(np.sqrt(np.mean(finite**2))) if finite.size else math.nan
    row["qdd_rms"] = joint_rms(rollout.qdd) if len(rollout.t) else math.nan
    row.update(verdict_columns(rollout, row["tracking_error_max"], success_error))
    warmup, warmup_warning = clipped_warmup(warmup, int(solved_steps.sum()))
    warning = "; ".join(w for w in (warning, warmup_warning) if w)
    row.update(runtime_stats(rollout.solve_time_ns[solved_steps], warmup))
    row["iterations_mean"] = _iterations_mean(rollout.iterations[solved_steps])
    row["setup_time_us"] = rollout.setup_time_ns / 1e3
    row["build_time_median_us"] = float(np.median(rollout.build_time_ns) / 1e3) if len(rollout.t) else math.nan
    row["warnings"] = warning
    row.update(plant_summary(rollout))
    row.update(realtime_summary(rollout))
    row.update(timing_summary(rollout))  # qpbench.analysis.timing: worst cases on both clocks
    return row


def verdict_columns(
    rollout: Rollout, tracking_error_max: float, success_error: float, reference_error: float | None = None
) -> dict[str, Any]:
    """``verdict``, ``verdict_reason`` and ``success`` (``verdict == "solved"``) of
    :func:`qpbench.analysis.verdict.judge`, and ``worst_violation``: the largest recorded limit
    violation relative to its limit (0 when every limit held, NaN without limits)."""
    verdict = judge(rollout, tracking_error_max, success_error, reference_error)
    worst = verdict.worst
    return {
        "verdict": verdict.verdict,
        "verdict_reason": verdict.reason,
        "success": verdict.success,
        "worst_violation": math.nan if worst is None else max(worst.relative, 0.0),
    }


#: The real-time columns of a summary row (:func:`realtime_summary`).
REALTIME_COLUMNS = (
    "latency",
    "deadline_miss_rate",
    "latency_p50",
    "latency_p99",
    "budget_hit_rate",
    "solves",
    "solves_skipped",
    "busy_steps",
)


def realtime_summary(rollout: Rollout) -> dict[str, Any]:
    """The real-time columns (:class:`qpbench.core.records.RealtimeTrace`): ``latency`` (the
    model, ``none`` for the ideal loop); over the solves that started (under measured latency
    after step 0, the start-up), ``deadline_miss_rate`` (the share whose latency passed the
    deadline), ``latency_p50`` and ``latency_p99`` (in periods) and ``budget_hit_rate`` (the share
    stopped by the iteration budget); ``solves`` (solves started), ``solves_skipped`` (steps the
    event trigger skipped) and ``busy_steps`` (steps the solver was still busy)."""
    trace = rollout.realtime
    if trace is None:
        return {
            "latency": "none",
            "deadline_miss_rate": 0.0 if len(rollout.t) else math.nan,
            "latency_p50": 0.0 if len(rollout.t) else math.nan,
            "latency_p99": 0.0 if len(rollout.t) else math.nan,
            "budget_hit_rate": 0.0 if len(rollout.t) else math.nan,
            "solves": int(len(rollout.t)),
            "solves_skipped": 0,
            "busy_steps": 0,
        }
    started = trace.solved & np.isfinite(trace.latency)
    if trace.settings.get("latency") == "measured":  # step 0, the start-up, acts at once by definition
        started &= np.arange(trace.solved.size) > 0
    latencies = trace.latency[started]
    return {
        "latency": str(trace.settings.get("latency", "?")),
        "deadline_miss_rate": float(trace.miss[started].mean()) if started.any() else math.nan,
        "latency_p50": float(np.percentile(latencies, 50)) if latencies.size else math.nan,
        "latency_p99": float(np.percentile(latencies, 99)) if latencies.size else math.nan,
        "budget_hit_rate": float(trace.budget_hit[started].mean()) if started.any() else math.nan,
        "solves": int(trace.solved.sum()),
        "solves_skipped": int((trace.skip == 1).sum()),
        "busy_steps": int((trace.skip == 2).sum()),
    }


def plant_summary(rollout: Rollout) -> dict[str, Any]:
    """The plant's columns: ``plant``; for the MuJoCo plant ``saturation_fraction`` (the share
    of (step, joint) pairs whose commanded torque passed its limit), ``saturated_steps`` (steps
    with any joint saturated), ``torque_max`` (the largest applied ``|tau_j|``, N m) and
    ``torque_rms`` (:func:`joint_rms` of the applied torques, N m)."""
    row: dict[str, Any] = {"plant": rollout.plant.get("plant", "kinematic")}
    if rollout.torque is not None and rollout.saturated is not None:
        solved = np.isfinite(rollout.torque).all(axis=1)
        sat = rollout.saturated[solved]
        row["saturation_fraction"] = float(sat.mean()) if sat.size else math.nan
        row["saturated_steps"] = int(sat.any(axis=1).sum())
        row["torque_max"] = float(np.abs(rollout.torque[solved]).max()) if solved.any() else math.nan
        row["torque_rms"] = joint_rms(rollout.torque)
    else:
        row.update(saturation_fraction=math.nan, saturated_steps=0, torque_max=math.nan, torque_rms=math.nan)
    return row


def _iterations_mean(iterations: np.ndarray) -> float:
    """Mean iteration count over the steps that report one (``-1`` marks a solver that does not)."""
    reported = iterations[iterations >= 0]
    return float(reported.mean()) if reported.size else math.nan


#: An open-loop step's answer succeeds within this relative primal error of the exact solution,
#: ``||x - x*||_inf / max(1, ||x*||_inf)`` (dimensionless; :func:`step_success`): the accuracy the
#: default settings of the iterative solvers reach on scheme (10) (OSQP and ProxQP within 2e-4 on the
#: pentagram), qpbenchmark's low-accuracy tolerance (1e-3) put on the distance to the exact solution,
#: and a distance at which a controller's command is the scheme's command to three digits.
SOLUTION_TOLERANCE = 1e-3
#: The reason recorded for an answered step whose answer is off the exact solution (:func:`step_success`).
OFF_SOLUTION = "answer off the exact solution"


def answered_steps(result) -> np.ndarray:
    """The steps with an answer: solved, or stopped at the real-time iteration budget with its
    iterate (``iteration-limit``)."""
    return np.array([s in ("solved", ITERATION_LIMIT) for s in result.status], dtype=bool)


def step_success(result, tolerance: float = SOLUTION_TOLERANCE) -> tuple[np.ndarray, list[str]]:
    """Which steps of an open-loop replay succeeded, checked by qpbench, and why each other failed.

    The rule (``tolerance`` dimensionless, :data:`SOLUTION_TOLERANCE` by default): on a step the
    reference certifies infeasible (:mod:`qpbench.analysis.infeasibility`), success is reporting it
    infeasible (``detected``); on any other step, success is an answer (solved, or the iterate a
    real-time iteration budget stopped) whose relative primal error against the exact KKT solution
    ``||x - x*||_inf / max(1, ||x*||_inf)`` is at most ``tolerance``. A backend's own ``solved`` is
    never enough: an answer off the exact solution fails with the reason :data:`OFF_SOLUTION`, and
    a step without a finite error (no exact solution to check against) is not a success."""
    error = np.asarray(result.metrics["primal_error_rel"], dtype=float)
    answered = answered_steps(result)
    reference = getattr(result, "reference_status", None)
    infeasible = (
        np.array([s == "infeasible" for s in reference], dtype=bool) if reference else np.zeros(len(error), bool)
    )
    ok = answered & ~infeasible & np.isfinite(error) & (error <= tolerance)
    reasons = []
    for k, (status, reason) in enumerate(zip(result.status, result.reasons)):
        if infeasible[k]:
            detected = outcome_of(status, reason) == "detected"
            ok[k] = detected
            reasons.append("" if detected else f"{status} at a step the reference certifies infeasible")
        elif ok[k]:
            reasons.append("")
        elif answered[k]:
            reasons.append(f"{OFF_SOLUTION} (primal_error_rel > {tolerance:g})")
        else:
            reasons.append(reason or status)
    return ok, reasons


def _commonest_reason(result, success: np.ndarray, reasons: list[str]) -> str:
    """The most frequent reason among the failed steps of a replay, with its count and first step,
    and for answers off the exact solution the largest error and its step (``""`` when every
    step succeeded)."""
    failed = np.flatnonzero(~success)
    if not failed.size:
        return ""
    chosen = [reasons[k] for k in failed]
    values, counts = np.unique(chosen, return_counts=True)
    best = values[int(np.argmax(counts))]
    first = int(result.step[failed[chosen.index(best)]])
    text = f"{best} ({int(counts.max())} of {len(success)} steps, first at step {first}"
    if best.startswith(OFF_SOLUTION):  # (an answered step off the solution has a finite error or NaN)
        off = np.array([k for k in failed if reasons[k] == best])
        errors = np.nan_to_num(np.asarray(result.metrics["primal_error_rel"], dtype=float)[off], nan=-np.inf)
        worst = int(off[int(np.argmax(errors))])
        text += f"; largest primal_error_rel {float(errors.max()):.3g} at step {int(result.step[worst])}"
    return text + ")"


def open_loop_summary(run, warmup: int = 0, tolerance: float = SOLUTION_TOLERANCE) -> dict[str, Any]:
    """The summary row of an open-loop replay (:class:`qpbench.engine.harness.OpenLoopRun`).

    ``success_rate`` is the fraction of steps that succeeded by the rule of :func:`step_success`
    (answers checked against the exact solution at ``tolerance``, :data:`SOLUTION_TOLERANCE`),
    ``failed_steps`` the others and ``failure_reason`` their commonest reason, with its size;
    ``reported_solved_rate`` is the fraction the backend itself reported solved (its claim,
    unchecked). Accuracy columns are medians and maxima over the answered steps (solved, or
    stopped at the real-time iteration budget with its iterate, ``iteration-limit``) of the
    metrics of :mod:`qpbench.analysis.accuracy`; ``budget_hit_steps`` the number stopped at the
    budget; runtimes cover the steps the backend solved. When the reference certifies steps
    infeasible, the row has the scores of :data:`qpbench.analysis.infeasibility.COLUMNS` (steps,
    detected, wrong point with the largest violation and its step, failed).
    """
    r = run.result
    solved = np.array([s == "solved" for s in r.status], dtype=bool)
    success, reasons = step_success(r, tolerance)
    row: dict[str, Any] = {
        "solver": run.label,
        "backend": run.backend,
        "warm_start": run.mode,
        "steps": len(r.status),
        "success_rate": float(success.mean()) if success.size else math.nan,
        "reported_solved_rate": float(solved.mean()) if solved.size else math.nan,
        "failed_steps": int((~success).sum()),
        "failure_reason": _commonest_reason(r, success, reasons),
        "budget_hit_steps": int(sum(s == ITERATION_LIMIT for s in r.status)),
    }
    answered = answered_steps(r)
    if r.status and all(s == NOT_APPLICABLE for s in r.status):  # e.g. no inequalities (qpbench.model.limits)
        row["success_rate"] = row["reported_solved_rate"] = math.nan
        row["status"] = NOT_APPLICABLE
        row["failed_steps"], row["failure_reason"] = 0, ""
    for name in SUMMARISED_METRICS:
        values = r.metrics[name][answered]
        values = values[np.isfinite(values)]
        row[f"{name}_median"] = float(np.median(values)) if values.size else math.nan
        row[f"{name}_max"] = float(values.max()) if values.size else math.nan
    reference_status = getattr(r, "reference_status", None)
    if reference_status is not None and "infeasible" in reference_status:  # qpbench.analysis.infeasibility
        if row.get("status") == NOT_APPLICABLE:
            row.update(dict.fromkeys(COLUMNS, math.nan))
        else:
            row.update(score_steps(r.status, r.reasons, reference_status, step_violation(r.metrics), r.step))
    warmup, row["warnings"] = clipped_warmup(warmup, int(solved.sum()))
    row.update(runtime_stats(r.solve_time_ns[solved], warmup))
    row["iterations_mean"] = _iterations_mean(r.iterations[solved])
    row["setup_time_us"] = r.setup_time_ns / 1e3
    row["convert_time_median_us"] = float(np.median(r.convert_time_ns[solved]) / 1e3) if solved.any() else math.nan
    return row


#: Relative primal errors at or below this are "exact" for the accuracy ranking: the bar the exact
#: backends meet against the reference (1e-9 relative), far above round-off (~1e-13) and far below
#: any iterative solver's tolerance in its own terms that a benchmark would compare.
RANK_TOLERANCE = 1e-9
