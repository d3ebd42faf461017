"""The reference solution of an inequality-constrained step, certified by its own KKT error.

There is no closed form, so each step is solved several ways and a solution is believed only
when its KKT conditions hold, whatever status the solver that produced it printed:

- an interior-point solve (Clarabel, ``tol_feas = tol_gap_abs = 1e-12``, relative gap 0), retried
  at the next tolerance of :data:`INTERIOR_POINT_LADDER` (``1e-10``, then ``1e-8``) whenever the
  solver stops short (``AlmostSolved``, ``InsufficientProgress``, an iteration limit, a numerical
  error): the accuracy floor of an interior-point method depends on the CPU and the BLAS;
- an active-set solve (DAQP through qpsolvers, primal and dual tolerances ``1e-12``);
- the *polished* solution on the active set DAQP reports (or, when DAQP fails, the one Clarabel's
  duals show): the equality-constrained KKT system with the active bounds and rows held as
  equalities, solved by one LU factorisation (:func:`polish`), which is exact to round-off where the
  active set is right and fails the certificate (a multiplier of the wrong sign, a violated
  inactive row) where it is not.

The certificate (:func:`kkt_parts`, :func:`certified`): the primal residual ``max(|A x - b|,
(G x - h)_+, (lb - x)_+, (x - ub)_+)``, the dual residual ``|P x + q + A'y + G'z + y_box|`` together
with the multipliers' sign ``(-z)_+`` (and a bound multiplier on an infinite bound), and the
complementarity ``max_j |z_j| dist_j`` (all infinity norms), each at most
:data:`KKT_TOLERANCE` ``* s`` with the step's scale ``s = max(1, |q|, |b|, |h|, |lb|, |ub|)``
(infinity norms over the finite entries): ``kkt_bound``. The reference is the certified solution
with the smallest KKT error; ``chosen`` names the solve it came from (``clarabel (1e-12)``,
``clarabel (1e-10)``, ``clarabel (1e-8)``, ``qpsolvers:daqp`` or ``qpsolvers:daqp polished``) and
``kkt_error`` the largest of its three parts.

Steps are recorded ``solved`` (a certified solution exists, and every other certified solution
lies within :data:`AGREEMENT` of it, ``disagreement = max ||x_c - x_ref||_inf / max(1,
||x_ref||_inf)``), ``disputed`` (no solution is certified, or two certified ones disagree beyond
:data:`AGREEMENT`; the step keeps the solution with the smallest KKT error), ``infeasible`` (both
solvers fail at every tolerance and no solution exists to certify) or ``failed``. The active set
is read from the reference's duals (a bound or row is active where its multiplier exceeds
``1e-9 max(1, |q|)``). Equality-only steps keep the exact KKT solution (``exact-lu``) of
:mod:`qpbench.engine.replay`, certified the same way and cross-checked by the Schur complement
(``exact``).

Why the bounds: a correct solution of these steps reaches a KKT error of a few ``1e-12`` absolute
(``1e-15`` relative to ``s``, which is a few thousand on the soft task's ``I + w J'J``); Clarabel at
``1e-8`` still reaches ``1e-12`` relative. ``KKT_TOLERANCE = 1e-9`` thus admits every correct solve
with three orders of margin and refuses a wrong active set, whose dual residual or sign error is
of the order of the multipliers (``s``). For a strongly convex QP (``P >= I`` here) a KKT error
``e`` puts ``x`` within about ``e`` of the optimum, so two certified solutions agree to
``1e-9 s``; :data:`AGREEMENT` ``= 1e-6`` (relative) is the replay cache's check
(:data:`qpbench.engine.replay.CACHE_TOLERANCE`), met by true references by orders of magnitude.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from qpbench.backends import Dimensions, Solution, create_backend
from qpbench.backends.base import FAILED, SOLVED
from qpbench.core.qp import QPSnapshot

#: the interior-point solves, each tried when the one before stops short (module docstring)
INTERIOR_POINT_LADDER = tuple(
    ("clarabel", {"tol_feas": tol, "tol_gap_abs": tol, "tol_gap_rel": 0.0, "max_iter": 400})
    for tol in (1e-12, 1e-10, 1e-8)
)
INTERIOR_POINT = INTERIOR_POINT_LADDER[0]
ACTIVE_SET = ("qpsolvers:daqp", {"primal_tol": 1e-12, "dual_tol": 1e-12})
NAME = "KKT-certified: clarabel (1e-12, retried to 1e-8), daqp (1e-12) and its polished active set"
#: the certificate: each KKT part at most ``KKT_TOLERANCE * s`` (module docstring)
KKT_TOLERANCE = 1e-9
#: the largest relative distance ``||x_c - x_ref||_inf / max(1, ||x_ref||_inf)`` of two certified solutions
AGREEMENT = 1e-6
POLISHED = f"{ACTIVE_SET[0]} polished"


@dataclass
class InequalityReference:
    """Reference solutions of a sequence of steps (row ``k`` for step ``k``).

    ``x`` (K, n) primal; ``y_eq`` (K, p) equality duals (qpsolvers' sign); ``y_box`` (K, n) bound
    duals (``> 0`` at an upper bound, ``< 0`` at a lower one); ``y_ineq`` (K, r) duals of
    ``G x <= h``; ``active_box`` (K, n) int8: 0 free, -1 at the lower bound, +1 at the upper one;
    ``active_ineq`` (K, r) bool; ``disagreement`` (K,); ``kkt_error`` (K,) the KKT error the
    reference reached and ``kkt_bound`` (K,) the bound it had to meet (module docstring);
    ``status`` per step (``solved``, ``infeasible``, ``disputed``, ``failed``); ``chosen`` the
    solve each reference came from.
    """

    x: np.ndarray
    y_eq: np.ndarray
    y_box: np.ndarray
    y_ineq: np.ndarray
    active_box: np.ndarray
    active_ineq: np.ndarray
    disagreement: np.ndarray
    kkt_error: np.ndarray
    kkt_bound: np.ndarray
    status: list[str]
    chosen: list[str]
    name: str = NAME

    FIELDS = ("x", "y_eq", "y_box", "y_ineq", "active_box", "active_ineq", "disagreement", "kkt_error", "kkt_bound")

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
    def certified(self) -> np.ndarray:
        """Steps whose reference meets its KKT bound (bool, (K,))."""
        return np.asarray(self.kkt_error <= self.kkt_bound)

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


def _inf(v) -> float:
    v = np.asarray(v, dtype=float)
    v = v[np.isfinite(v)]
    return float(np.max(np.abs(v), initial=0.0))


def _norm(v) -> float:
    """``||v||_inf``, infinite when ``v`` holds NaN or inf (a residual is never cleaned)."""
    v = np.asarray(v, dtype=float)
    return float(np.max(np.abs(v), initial=0.0)) if np.all(np.isfinite(v)) else np.inf


def kkt_scale(qp: QPSnapshot) -> float:
    """``s = max(1, |q|, |b|, |h|, |lb|, |ub|)`` (infinity norms over the finite entries)."""
    return max(1.0, *(_inf(v) for v in (qp.q, qp.b, qp.h, qp.lb, qp.ub) if v is not None))


def kkt_parts(qp: QPSnapshot, sol) -> tuple[float, float, float]:
    """The primal residual, the dual residual (stationarity, and the multipliers' sign) and the
    complementarity of ``sol`` (module docstring; infinity norms, duals in qpbench's signs
    ``P x + q + A'y_eq + G'y_ineq + y_box = 0``); infinities where it has no primal or lacks duals."""
    x = sol.x
    if x is None or np.shape(x) != (qp.n,) or not np.all(np.isfinite(x)):
        return np.inf, np.inf, np.inf
    primal, comp = 0.0, 0.0
    stationarity = qp.P @ x + qp.q
    missing = False
    if qp.A is not None:
        primal = _norm(qp.A @ x - qp.b)
        missing |= sol.y_eq is None
        if sol.y_eq is not None:
            stationarity = stationarity + qp.A.T @ sol.y_eq
    dual = 0.0
    if qp.G is not None:
        slack = qp.h - qp.G @ x
        primal = max(primal, float(np.max(np.maximum(-slack, 0.0), initial=0.0)))
        missing |= sol.y_ineq is None
        if sol.y_ineq is not None:
            stationarity = stationarity + qp.G.T @ sol.y_ineq
            dual = float(np.max(np.maximum(-sol.y_ineq, 0.0), initial=0.0))
            comp = float(np.max(np.abs(sol.y_ineq * slack), initial=0.0))
    if qp.lb is not None or qp.ub is not None:
        lb = qp.lb if qp.lb is not None else np.full(qp.n, -np.inf)
        ub = qp.ub if qp.ub is not None else np.full(qp.n, np.inf)
        primal = max(primal, float(np.max(np.maximum(lb - x, 0.0), initial=0.0)))
        primal = max(primal, float(np.max(np.maximum(x - ub, 0.0), initial=0.0)))
        missing |= sol.y_box is None
        if sol.y_box is not None:
            stationarity = stationarity + sol.y_box
            gap = np.where(sol.y_box > 0, ub - x, np.where(sol.y_box < 0, x - lb, 0.0))
            if np.any(~np.isfinite(gap) & (sol.y_box != 0)):
                dual = np.inf  # a multiplier on a bound that does not exist
            else:
                comp = max(comp, float(np.max(np.abs(sol.y_box * gap), initial=0.0)))
    if missing:
        return primal, np.inf, np.inf
    return primal, max(dual, _norm(stationarity)), comp if comp == comp else np.inf


def kkt_error(qp: QPSnapshot, sol) -> float:
    """The largest of :func:`kkt_parts`: inf without a primal or duals."""
    return max(kkt_parts(qp, sol))


def certified(qp: QPSnapshot, sol) -> bool:
    """Whether ``sol`` meets the certificate: every KKT part at most ``KKT_TOLERANCE * kkt_scale(qp)``."""
    return kkt_error(qp, sol) <= KKT_TOLERANCE * kkt_scale(qp)


def polish(qp: QPSnapshot, active_box: np.ndarray, active_ineq: np.ndarray) -> Solution:
    """The KKT point of ``qp`` with the given active set held as equalities:
    ``[P A' E' G_a'; A 0 0 0; E 0 0 0; G_a 0 0 0] [x; y; y_b; z_a] = [-q; b; bound_a; h_a]``
    (``E`` the rows of the identity at the active bounds, the bound's value ``ub_j`` where
    ``active_box_j = +1`` and ``lb_j`` where ``-1``), by one sparse LU. The multipliers are returned
    in qpsolvers' signs (``y_box = E' y_b``, ``y_ineq`` zero off the active rows); a singular system
    (a degenerate active set) returns a failed solution."""
    n = qp.n
    box = np.flatnonzero(active_box)
    rows = np.flatnonzero(active_ineq) if qp.G is not None else np.zeros(0, dtype=int)
    rhs = [-np.asarray(qp.q, dtype=float)]
    blocks = []
    if qp.A is not None:
        blocks.append(sp.csr_matrix(qp.A))
        rhs.append(np.asarray(qp.b, dtype=float))
    if box.size:
        blocks.append(sp.csr_matrix((np.ones(box.size), (np.arange(box.size), box)), shape=(box.size, n)))
        rhs.append(np.where(np.asarray(active_box)[box] > 0, _at(qp.ub, box), _at(qp.lb, box)))
    if rows.size:
        blocks.append(sp.csr_matrix(qp.G)[rows])
        rhs.append(np.asarray(qp.h, dtype=float)[rows])
    C = sp.vstack(blocks, format="csr") if blocks else sp.csr_matrix((0, n))
    try:
        z = _kkt_solve(qp.P, C, np.concatenate(rhs))
    except (RuntimeError, ValueError, np.linalg.LinAlgError) as exc:  # a singular KKT matrix
        return Solution(None, FAILED, reason=f"polish: {exc}")
    if not np.all(np.isfinite(z)):
        return Solution(None, FAILED, reason="polish: the KKT solve is not finite")
    x, y = z[:n], z[n:]
    p = qp.n_eq
    y_box = np.zeros(n) if qp.lb is not None or qp.ub is not None else None
    if box.size:
        y_box[box] = y[p : p + box.size]
    y_ineq = None
    if qp.G is not None:
        y_ineq = np.zeros(qp.n_ineq)
        y_ineq[rows] = y[p + box.size :]
    return Solution(x, SOLVED, y_eq=y[:p] if qp.A is not None else None, y_box=y_box, y_ineq=y_ineq)


#: below this many unknowns and constraints with a dense ``P``, the KKT matrix is solved dense
DENSE_KKT = 2000


def _kkt_solve(P, C, rhs: np.ndarray) -> np.ndarray:
    """``[P C'; C 0] z = rhs``: dense LU for a small dense ``P``, else a sparse LU (SuperLU)."""
    n, m = P.shape[0], C.shape[0]
    if not sp.issparse(P) and n + m <= DENSE_KKT:
        K = np.zeros((n + m, n + m))
        K[:n, :n] = P
        K[n:, :n] = C.toarray()
        K[:n, n:] = K[n:, :n].T
        return np.linalg.solve(K, rhs)
    K = sp.bmat([[sp.csc_matrix(P), C.T], [C, None]], format="csc") if m else sp.csc_matrix(P)
    return spla.splu(K).solve(rhs)


def _at(v: np.ndarray | None, index: np.ndarray) -> np.ndarray:
    return np.full(index.size, np.nan) if v is None else np.asarray(v, dtype=float)[index]


def _empty(qp: QPSnapshot) -> dict:
    return {
        "x": np.full(qp.n, np.nan),
        "y_eq": np.full(qp.n_eq, np.nan),
        "y_box": np.zeros(qp.n),
        "y_ineq": np.zeros(qp.n_ineq),
        "active_box": np.zeros(qp.n, dtype=np.int8),
        "active_ineq": np.zeros(qp.n_ineq, dtype=bool),
        "disagreement": np.nan,
        "kkt_error": np.inf,
        "kkt_bound": KKT_TOLERANCE * kkt_scale(qp),
        "status": "failed",
        "chosen": "-",
    }


def _distance(x: np.ndarray, ref: np.ndarray) -> float:
    return float(np.max(np.abs(x - ref), initial=0.0)) / max(1.0, float(np.max(np.abs(ref), initial=0.0)))


class StepReference:
    """The reference of one step at a time (the solvers are set up on the first step and kept):
    for a step with bounds or inequalities, the certified solve of the module docstring; for an
    equality-only step, the exact KKT solution (``exact-lu``), certified and cross-checked by the
    Schur complement (``exact``). :meth:`solve` returns a dict with the fields of
    :class:`InequalityReference` for that step (``x``, ``y_eq``, ``y_box``, ``y_ineq``,
    ``active_box``, ``active_ineq``, ``disagreement``, ``kkt_error``, ``kkt_bound``, ``status``,
    ``chosen``)."""

    def __init__(self) -> None:
        self._ladder: list = [None] * len(INTERIOR_POINT_LADDER)
        self._ase = None

    def solve(self, qp: QPSnapshot) -> dict:
        if not qp.has_inequalities:
            candidates = [
                ("exact-lu", create_backend("exact-lu").solve(qp)),
                ("exact", create_backend("exact").solve(qp)),
            ]
            return judge(qp, [(name, s) for name, s in candidates if s.ok], False)
        candidates = self.interior_point(qp)
        if self._ase is None:
            self._ase = create_backend(ACTIVE_SET[0], **ACTIVE_SET[1])
            self._ase.setup(Dimensions.of(qp), qp)
        b = self._ase.solve(qp, self._ase.prepare(qp))
        if b.ok:
            candidates.append((ACTIVE_SET[0], b))
        if candidates:  # the active set DAQP reports, else the first interior point's
            source = b if b.ok else candidates[0][1]
            scale = float(np.max(np.abs(qp.q), initial=1.0))
            active_ineq = _active(source.y_ineq, qp.n_ineq, scale) != 0
            polished = polish(qp, _active(source.y_box, qp.n, scale), active_ineq)
            if polished.ok:
                candidates.append((POLISHED, polished))
        return judge(qp, candidates, True)

    def interior_point(self, qp: QPSnapshot) -> list[tuple[str, Solution]]:
        """The first interior-point solve of the ladder that reports solved (``[]`` when none
        does, or one reports the QP infeasible)."""
        for i, (name, settings) in enumerate(INTERIOR_POINT_LADDER):
            if self._ladder[i] is None:
                self._ladder[i] = create_backend(name, **settings)
                self._ladder[i].setup(Dimensions.of(qp), qp)
            solver = self._ladder[i]
            sol = solver.solve(qp, solver.prepare(qp))
            if sol.ok:
                return [(f"{name} ({settings['tol_feas']:g})", sol)]
            if "Infeasible" in (sol.reason or ""):  # PrimalInfeasible, DualInfeasible: a claim, not a stop short
                return []
        return []


def judge(qp: QPSnapshot, candidates: list[tuple[str, Solution]], bounded: bool) -> dict:
    """The step's record from its candidate solutions ``(name, solution)`` (module docstring): the
    reference is the one with the smallest KKT error (``exact-lu`` first where it is certified, for
    equality-only steps); ``solved`` when it is certified and every other certified candidate lies
    within :data:`AGREEMENT`; no candidate: ``infeasible`` for a ``bounded`` step, else ``failed``."""
    out = _empty(qp)
    if not candidates:
        out["status"] = "infeasible" if bounded else "failed"
        return out
    errors = [kkt_error(qp, sol) for _, sol in candidates]
    # the reference: exact-lu where it is certified (equality-only steps), else the smallest KKT error
    best = 0 if not bounded and errors[0] <= out["kkt_bound"] else int(np.argmin(errors))
    name, ref = candidates[best]
    good = [sol for (_, sol), e in zip(candidates, errors) if e <= out["kkt_bound"]]
    others = [_distance(sol.x, ref.x) for sol in good if sol is not ref]
    out.update(x=ref.x, kkt_error=errors[best], chosen=name)
    out["disagreement"] = max(others) if others else np.nan
    agree = not others or out["disagreement"] <= AGREEMENT
    out["status"] = "solved" if errors[best] <= out["kkt_bound"] and agree else "disputed"
    if qp.n_eq and ref.y_eq is not None:
        out["y_eq"] = ref.y_eq
    scale = float(np.max(np.abs(qp.q), initial=1.0))
    if ref.y_box is not None:
        out["y_box"] = ref.y_box
        out["active_box"] = _active(ref.y_box, qp.n, scale)
    if qp.n_ineq and ref.y_ineq is not None:
        out["y_ineq"] = ref.y_ineq
        out["active_ineq"] = _active(ref.y_ineq, qp.n_ineq, scale) != 0
    return out


def inequality_reference(qps: list[QPSnapshot]) -> InequalityReference:
    """Solve each step on its own (no warm start carries from one step to the next) and record
    the certified reference of the module docstring."""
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
        stack("kkt_error", (K,)),
        stack("kkt_bound", (K,)),
        [step["status"] for step in steps],
        [step["chosen"] for step in steps],
    )


def step_arrays(step: dict) -> dict[str, np.ndarray]:
    """One step's reference (:meth:`StepReference.solve`) as ``ref_*`` arrays for a step file:
    ``ref_x``, ``ref_y_eq``, ``ref_y_box``, ``ref_y_ineq``, ``ref_active_box`` (int8: -1 lower,
    0 free, +1 upper), ``ref_active_ineq`` (bool), ``ref_disagreement``, ``ref_kkt_error`` (the KKT
    error the reference reached), ``ref_kkt_bound`` (the bound it had to meet), ``ref_status`` and
    ``ref_solver`` (strings: the solve the reference came from)."""
    out = {f"ref_{key}": np.asarray(step[key]) for key in InequalityReference.FIELDS}
    out["ref_status"] = np.array(step["status"])
    out["ref_solver"] = np.array(step["chosen"] if step["chosen"] != "-" else "none")
    return out
