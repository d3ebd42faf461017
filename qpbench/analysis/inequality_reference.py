"""The reference solution of an inequality-constrained step: there is no closed form, so it is a
high-accuracy interior-point solve (Clarabel, ``tol_feas = tol_gap_abs = 1e-12``, relative gap 0)
cross-checked by an active-set solve (DAQP, primal and dual tolerances 1e-12) at every step.

Of the two solutions, the reference is the one with the smaller KKT error (the largest of the
primal residual, the dual residual and the complementarity ``max |z_j| dist_j``, qpbenchmark's
definitions, :mod:`qpbench.analysis.accuracy`), and ``chosen`` records which per step: on the soft task's
ill-conditioned Hessians (``I + w J'J``) Clarabel stops at a few 1e-9 of the optimum while the
active-set solution is exact to round-off, and on degenerate steps it may be the other way
round. The active set is read from DAQP's duals (a bound or row is active where its multiplier is
nonzero, which an active-set method reports exactly), and ``disagreement = ||x_clarabel -
x_daqp||_inf / max(1, ||x_ref||_inf)`` is recorded per step. A step that both solvers report
infeasible is recorded ``infeasible``; one that a single solver fails is ``disputed`` and takes
the other's solution. Equality-only steps keep the exact KKT solution (``exact-lu``) of
:mod:`qpbench.engine.replay`.

Where Clarabel stops short of ``1e-12`` (``InsufficientProgress``: on steps where torque rows
with ``h`` of a few 0.1 N m meet the bounds, its accuracy floor lies just above that), the
interior-point solve is repeated at ``1e-10`` (:data:`INTERIOR_POINT_RETRY`) so that every step
keeps its cross-check; ``chosen`` then says ``clarabel (1e-10)`` where that solve was taken.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from qpbench.analysis.accuracy import accuracy
from qpbench.backends import Dimensions, create_backend
from qpbench.core.qp import QPSnapshot

#: the solvers behind the reference, and their settings
INTERIOR_POINT = ("clarabel", {"tol_feas": 1e-12, "tol_gap_abs": 1e-12, "tol_gap_rel": 0.0, "max_iter": 400})
INTERIOR_POINT_RETRY = ("clarabel", {"tol_feas": 1e-10, "tol_gap_abs": 1e-10, "tol_gap_rel": 0.0, "max_iter": 400})
ACTIVE_SET = ("qpsolvers:daqp", {"primal_tol": 1e-12, "dual_tol": 1e-12})
NAME = "clarabel (1e-12) cross-checked by daqp (1e-12)"


@dataclass
class InequalityReference:
    """Reference solutions of a sequence of steps (row ``k`` for step ``k``).

    ``x`` (K, n) primal; ``y_eq`` (K, p) equality duals (qpsolvers' sign); ``y_box`` (K, n) bound
    duals (``> 0`` at an upper bound, ``< 0`` at a lower one); ``y_ineq`` (K, r) duals of
    ``G x <= h``; ``active_box`` (K, n) int8: 0 free, -1 at the lower bound, +1 at the upper one;
    ``active_ineq`` (K, r) bool; ``disagreement`` (K,); ``status`` per step (``solved``,
    ``infeasible``, ``disputed``, ``failed``).
    """

    x: np.ndarray
    y_eq: np.ndarray
    y_box: np.ndarray
    y_ineq: np.ndarray
    active_box: np.ndarray
    active_ineq: np.ndarray
    disagreement: np.ndarray
    status: list[str]
    chosen: list[str]
    name: str = NAME

    FIELDS = ("x", "y_eq", "y_box", "y_ineq", "active_box", "active_ineq", "disagreement")

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays, prefixed ``ref_`` (for ``.npz`` files; statuses and choices as strings)."""
        out = {f"ref_{name}": getattr(self, name) for name in self.FIELDS}
        out["ref_status"], out["ref_chosen"] = np.array(self.status), np.array(self.chosen)
        return out

    @classmethod
    def from_arrays(cls, data) -> InequalityReference:
        """Inverse of :meth:`arrays` (from an open ``.npz`` or a dict)."""
        return cls(
            *(np.array(data[f"ref_{name}"]) for name in cls.FIELDS),
            [str(v) for v in data["ref_status"]],
            [str(v) for v in data["ref_chosen"]],
        )

    @property
    def active_set_size(self) -> np.ndarray:
        """Active bounds and rows per step."""
        return np.count_nonzero(self.active_box, axis=1) + np.count_nonzero(self.active_ineq, axis=1)

    @property
    def active_set_changes(self) -> np.ndarray:
        """Constraints entering or leaving the active set between step ``k - 1`` and ``k``
        (0 at the first step)."""
        changes = np.zeros(len(self.x), dtype=np.int64)
        if len(self.x) > 1:
            changes[1:] = np.count_nonzero(np.diff(self.active_box, axis=0), axis=1) + np.count_nonzero(
                np.diff(self.active_ineq.astype(np.int8), axis=0), axis=1
            )
        return changes


def _active(y: np.ndarray | None, size: int, scale: float) -> np.ndarray:
    if y is None:
        return np.zeros(size, dtype=np.int8)
    threshold = 1e-9 * max(1.0, scale)
    return np.where(y > threshold, 1, np.where(y < -threshold, -1, 0)).astype(np.int8)


class StepReference:
    """The reference of one step at a time (the solvers are set up on the first step and kept):
    for a step with bounds or inequalities, the cross-checked solve of the module docstring; for
    an equality-only step, the exact KKT solution (``exact-lu``) cross-checked by the Schur
    complement (``exact``). :meth:`solve` returns a dict with the fields of
    :class:`InequalityReference` for that step (``x``, ``y_eq``, ``y_box``, ``y_ineq``,
    ``active_box``, ``active_ineq``, ``disagreement``, ``status``, ``chosen``)."""

    def __init__(self) -> None:
        self._ipm = self._ase = self._retry = None

    def solve(self, qp: QPSnapshot) -> dict:
        n, p, r = qp.n, qp.n_eq, qp.n_ineq
        out = {
            "x": np.full(n, np.nan),
            "y_eq": np.full(p, np.nan),
            "y_box": np.zeros(n),
            "y_ineq": np.zeros(r),
            "active_box": np.zeros(n, dtype=np.int8),
            "active_ineq": np.zeros(r, dtype=bool),
            "disagreement": np.nan,
            "status": "failed",
            "chosen": "-",
        }
        if not qp.has_inequalities:
            a = create_backend("exact-lu").solve(qp)
            b = create_backend("exact").solve(qp)
            if a.ok:
                out.update(
                    x=a.x, y_eq=a.y_eq if a.y_eq is not None else out["y_eq"], status="solved", chosen="exact-lu"
                )
                if b.ok:
                    out["disagreement"] = float(np.max(np.abs(a.x - b.x), initial=0.0)) / max(
                        1.0, float(np.max(np.abs(a.x), initial=0.0))
                    )
            return out
        if self._ipm is None:
            self._ipm = create_backend(INTERIOR_POINT[0], **INTERIOR_POINT[1])
            self._ase = create_backend(ACTIVE_SET[0], **ACTIVE_SET[1])
            self._ipm.setup(Dimensions.of(qp), qp)
            self._ase.setup(Dimensions.of(qp), qp)
        a = self._ipm.solve(qp, self._ipm.prepare(qp))
        ipm_name = INTERIOR_POINT[0]
        if not a.ok and a.reason and "InsufficientProgress" in a.reason:
            if self._retry is None:
                self._retry = create_backend(INTERIOR_POINT_RETRY[0], **INTERIOR_POINT_RETRY[1])
                self._retry.setup(Dimensions.of(qp), qp)
            a = self._retry.solve(qp, self._retry.prepare(qp))
            ipm_name = f"{INTERIOR_POINT_RETRY[0]} (1e-10)"
        b = self._ase.solve(qp, self._ase.prepare(qp))
        if not a.ok and not b.ok:
            out["status"] = "infeasible"
            return out
        best = a if not b.ok or (a.ok and kkt_error(qp, a) <= kkt_error(qp, b)) else b
        out.update(
            status="solved" if a.ok and b.ok else "disputed",
            chosen=ipm_name if best is a else ACTIVE_SET[0],
            x=best.x,
        )
        if p and best.y_eq is not None:
            out["y_eq"] = best.y_eq
        scale = float(np.max(np.abs(qp.q), initial=1.0))
        duals = b if b.ok else a  # the active set from the active-set solver when it solved
        if duals.y_box is not None:
            out["y_box"] = duals.y_box
            out["active_box"] = _active(duals.y_box, n, scale)
        if r and duals.y_ineq is not None:
            out["y_ineq"] = duals.y_ineq
            out["active_ineq"] = _active(duals.y_ineq, r, scale) != 0
        if a.ok and b.ok:
            out["disagreement"] = float(np.max(np.abs(a.x - b.x))) / max(1.0, float(np.max(np.abs(best.x))))
        return out


def inequality_reference(qps: list[QPSnapshot]) -> InequalityReference:
    """Solve each step with both solvers (each step on its own: no warm start carries from one
    step to the next) and record the reference of the module docstring."""
    solver = StepReference()
    steps = [solver.solve(qp) for qp in qps]
    n = qps[0].n if qps else 0
    p, r = (qps[0].n_eq, qps[0].n_ineq) if qps else (0, 0)

    def stack(key, shape, dtype=float):
        return np.array([step[key] for step in steps], dtype=dtype).reshape(shape)

    K = len(steps)
    return InequalityReference(
        stack("x", (K, n)),
        stack("y_eq", (K, p)),
        stack("y_box", (K, n)),
        stack("y_ineq", (K, r)),
        stack("active_box", (K, n), np.int8),
        stack("active_ineq", (K, r), bool),
        stack("disagreement", (K,)),
        [step["status"] for step in steps],
        [step["chosen"] for step in steps],
    )


def kkt_error(qp: QPSnapshot, sol) -> float:
    """The largest of the primal residual, the dual residual and the complementarity of the
    bounds and rows (``max_j |z_j| * distance of x_j to the bound z_j acts on``); inf without
    duals."""

    metrics = accuracy(qp, sol, sol.x)
    worst = max(metrics["primal_residual"], metrics["dual_residual"])
    if not worst == worst:
        return np.inf
    x = sol.x
    if sol.y_box is not None:
        lb = qp.lb if qp.lb is not None else np.full(qp.n, -np.inf)
        ub = qp.ub if qp.ub is not None else np.full(qp.n, np.inf)
        gap = np.where(sol.y_box > 0, ub - x, np.where(sol.y_box < 0, x - lb, 0.0))
        worst = max(worst, float(np.max(np.abs(sol.y_box * np.nan_to_num(gap)), initial=0.0)))
    if qp.G is not None and sol.y_ineq is not None:
        worst = max(worst, float(np.max(np.abs(sol.y_ineq * (qp.h - qp.G @ x)), initial=0.0)))
    return worst


def step_arrays(step: dict) -> dict[str, np.ndarray]:
    """One step's reference (:meth:`StepReference.solve`) as ``ref_*`` arrays for a step file:
    ``ref_x``, ``ref_y_eq``, ``ref_y_box``, ``ref_y_ineq``, ``ref_active_box`` (int8: -1 lower,
    0 free, +1 upper), ``ref_active_ineq`` (bool), ``ref_disagreement``, ``ref_status`` and
    ``ref_solver`` (strings)."""
    out = {
        f"ref_{key}": np.asarray(step[key])
        for key in ("x", "y_eq", "y_box", "y_ineq", "active_box", "active_ineq", "disagreement")
    }
    out["ref_status"] = np.array(step["status"])
    out["ref_solver"] = np.array(step["chosen"] if step["chosen"] != "-" else "none")
    return out
