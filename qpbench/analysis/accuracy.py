"""Per-step accuracy of a solution against the QP and its exact solution.

With ``f(x) = 1/2 x'Px + q'x``, the solution ``(x, y, z, z_box)`` and the exact ``(x*, y*)``
(norms are infinity norms unless stated; ``v^+ = max(v, 0)``, ``v^- = min(v, 0)``):

- ``primal_error`` ``||x - x*||`` (units of x: rad/s^2 for scheme (10)), ``primal_error_rel``
  ``||x - x*|| / max(1, ||x*||)``;
- ``primal_residual`` ``max(||Ax - b||, ||(Gx - h)^+||, ||(lb - x)^+||, ||(x - ub)^+||)``;
- ``dual_residual`` ``||Px + q + A'y + G'z + z_box||`` and ``duality_gap``
  ``|x'Px + q'x + b'y + h'z + lb'z_box^- + ub'z_box^+|``, as qpbenchmark defines them, so that
  numbers compare with its reports (NaN when the backend returns no duals);
- ``objective_gap`` ``f(x) - f(x*)`` and ``objective_gap_rel`` ``|f(x) - f(x*)| / max(1, |f(x*)|)``;
- ``kkt_residual`` ``||Gamma zeta - Upsilon||_2`` for an equality-constrained QP, with
  ``zeta = [x; y]`` (docs/scheme.md, "The equilibrium"); NaN without duals;
- ``bound_violation``, ``inequality_violation``, ``equality_violation``: each constraint family's
  largest violation (:mod:`qpbench.analysis.violations`), and ``task_residual``
  ``||A_eq x - b_eq||`` of scheme (10) for limited steps, hard or soft (m/s^2;
  :func:`qpbench.model.limited_task.task_residual`; for other QPs the equality residual), and
  ``active_bounds``, the number of bounds ``x`` sits on (within ``1e-9 max(1, |bound|)``), and
  ``active_rows``, the number of rows of ``G x <= h`` on their limit (the torque rows of
  :mod:`qpbench.model.torque_limits`; within ``1e-9 max(1, |h_r|)``).
"""

from __future__ import annotations

import math

import numpy as np

from qpbench.analysis.violations import active_bounds, active_rows, violations
from qpbench.backends import Solution
from qpbench.core._jit import kernel, read_only
from qpbench.core.qp import QPSnapshot
from qpbench.model.limits import task_residual

METRICS = (
    "primal_error",
    "primal_error_rel",
    "primal_residual",
    "dual_residual",
    "duality_gap",
    "objective_gap",
    "objective_gap_rel",
    "kkt_residual",
    "bound_violation",
    "inequality_violation",
    "equality_violation",
    "task_residual",
    "active_bounds",
    "active_rows",
)


def objective(qp: QPSnapshot, x: np.ndarray) -> float:
    """``f(x) = 1/2 x'Px + q'x``."""
    return float(0.5 * x @ (qp.P @ x) + qp.q @ x)


def _inf(v: np.ndarray) -> float:
    return float(np.max(np.abs(v))) if v.size else 0.0


#: The metrics :func:`_dense_equality_metrics` computes, in the order of its ``out``.
DENSE_EQUALITY_METRICS = (
    "primal_error",
    "primal_error_rel",
    "primal_residual",
    "objective_gap",
    "objective_gap_rel",
    "dual_residual",
    "duality_gap",
    "kkt_residual",
)
_NO_DUALS = np.zeros(0)


@kernel
def _dense_equality_metrics(P, q, A, b, x, x_ref, y, out):  # pragma: no cover (compiled)
    """The metrics of :data:`DENSE_EQUALITY_METRICS` of a step with dense ``P`` and ``A`` and no
    inequalities, into ``out``, by the formulas of the module docstring in one pass (what
    :func:`accuracy` computes with numpy for other QPs): ``||x - x*||``, its relative form,
    ``||Ax - b||``, ``f(x) - f(x*)`` and its relative form, and, when the duals ``y`` are given
    (``y.size == b.size``; else NaN), ``||Px + q + A'y||``, ``|x'Px + q'x + b'y|`` and
    ``||[Px + q + A'y; Ax - b]||_2``."""
    n, p = x.size, b.size
    err, ref = 0.0, 0.0
    f, f_ref, xpx = 0.0, 0.0, 0.0
    stationarity = np.empty(n)
    for i in range(n):
        err = max(err, abs(x[i] - x_ref[i]))
        ref = max(ref, abs(x_ref[i]))
        px, px_ref = 0.0, 0.0
        for j in range(n):
            px += P[i, j] * x[j]
            px_ref += P[i, j] * x_ref[j]
        xpx += x[i] * px
        f += 0.5 * x[i] * px + q[i] * x[i]
        f_ref += 0.5 * x_ref[i] * px_ref + q[i] * x_ref[i]
        stationarity[i] = px + q[i]
    residual, squares, gap = 0.0, 0.0, xpx
    for r in range(p):
        ax = 0.0
        for j in range(n):
            ax += A[r, j] * x[j]
        residual = max(residual, abs(ax - b[r]))
        squares += (ax - b[r]) ** 2
    out[0], out[1], out[2] = err, err / max(1.0, ref), residual
    out[3], out[4] = f - f_ref, abs(f - f_ref) / max(1.0, abs(f_ref))
    if y.size != p:
        out[5] = out[6] = out[7] = np.nan
        return
    for r in range(p):
        gap += b[r] * y[r]
        for j in range(n):
            stationarity[j] += A[r, j] * y[r]
    for i in range(n):
        gap += q[i] * x[i]
    dual = 0.0
    for i in range(n):
        dual = max(dual, abs(stationarity[i]))
        squares += stationarity[i] ** 2
    out[5], out[6], out[7] = dual, abs(gap), np.sqrt(squares)


def _dense_equality(qp: QPSnapshot, sol: Solution) -> bool:
    """Whether the step is :func:`_dense_equality_metrics`' kind: dense float ``P`` and ``A``, no
    inequalities or bounds, and the duals (if any) of the equalities only."""
    return (
        type(qp.P) is np.ndarray
        and type(qp.A) is np.ndarray
        and qp.G is None
        and qp.lb is None
        and qp.ub is None
        and sol.y_ineq is None
        and sol.y_box is None
        and qp.P.dtype == qp.A.dtype == np.float64
    )


def accuracy(qp: QPSnapshot, sol: Solution, x_ref: np.ndarray) -> dict[str, float]:
    """The metrics of the module docstring for one step (all NaN when there is no primal); a
    step with dense matrices and equalities only in one compiled pass (:func:`_dense_equality_metrics`)."""
    out = dict.fromkeys(METRICS, math.nan)
    x = sol.x
    if x is None or not sol.ok:
        return out
    if _dense_equality(qp, sol):
        y = sol.y_eq if sol.y_eq is not None and np.shape(sol.y_eq) == (qp.n_eq,) else _NO_DUALS
        values = np.empty(len(DENSE_EQUALITY_METRICS))
        inputs = map(read_only, (qp.P, qp.q, qp.A, qp.b, x, np.asarray(x_ref, dtype=float), y))  # (one compilation)
        _dense_equality_metrics(*inputs, values)
        out.update(zip(DENSE_EQUALITY_METRICS, values.tolist()))
        out["bound_violation"] = out["inequality_violation"] = out["active_bounds"] = out["active_rows"] = 0.0
        out["equality_violation"] = out["task_residual"] = out["primal_residual"]
        return out
    err = _inf(x - x_ref)
    out["primal_error"] = err
    out["primal_error_rel"] = err / max(1.0, _inf(x_ref))
    parts = [0.0]
    if qp.A is not None:
        parts.append(_inf(qp.A @ x - qp.b))
    if qp.G is not None:
        parts.append(float(np.max(np.maximum(qp.G @ x - qp.h, 0.0), initial=0.0)))
    if qp.lb is not None:
        parts.append(float(np.max(np.maximum(qp.lb - x, 0.0), initial=0.0)))
    if qp.ub is not None:
        parts.append(float(np.max(np.maximum(x - qp.ub, 0.0), initial=0.0)))
    out["primal_residual"] = max(parts)
    if qp.has_inequalities:  # the limits' metrics (qpbench.model.limits)
        out.update(violations(qp, x))
        out["task_residual"] = task_residual(qp, x)
        out["active_bounds"] = active_bounds(qp, x)
        out["active_rows"] = active_rows(qp, x)
    else:
        out["bound_violation"] = out["inequality_violation"] = 0.0
        out["equality_violation"] = out["task_residual"] = parts[1] if qp.A is not None else 0.0
        out["active_bounds"] = out["active_rows"] = 0.0
    f, f_ref = objective(qp, x), objective(qp, x_ref)
    out["objective_gap"] = f - f_ref
    out["objective_gap_rel"] = abs(f - f_ref) / max(1.0, abs(f_ref))

    def given(y, size):
        return y is not None and np.shape(y) == (size,)

    has_duals = (
        (qp.A is None or given(sol.y_eq, qp.n_eq))
        and (qp.G is None or given(sol.y_ineq, qp.n_ineq))
        and ((qp.lb is None and qp.ub is None) or given(sol.y_box, qp.n))
    )
    if not has_duals:
        return out
    Px = qp.P @ x
    stationarity = Px + qp.q
    gap = float(x @ Px + qp.q @ x)
    if qp.A is not None:
        stationarity = stationarity + qp.A.T @ sol.y_eq
        gap += float(qp.b @ sol.y_eq)
    if qp.G is not None:
        stationarity = stationarity + qp.G.T @ sol.y_ineq
        gap += float(qp.h @ sol.y_ineq)
    if given(sol.y_box, qp.n):
        stationarity = stationarity + sol.y_box
        if qp.lb is not None:
            lower = np.minimum(sol.y_box, 0.0)
            finite = np.isfinite(qp.lb)
            gap += float(qp.lb[finite] @ lower[finite])
        if qp.ub is not None:
            upper = np.maximum(sol.y_box, 0.0)
            finite = np.isfinite(qp.ub)
            gap += float(qp.ub[finite] @ upper[finite])
    out["dual_residual"] = _inf(np.asarray(stationarity))
    out["duality_gap"] = abs(gap)
    if not qp.has_inequalities and qp.A is not None:
        e = np.concatenate([stationarity, qp.A @ x - qp.b])
        out["kkt_residual"] = float(np.linalg.norm(e))
    return out
