"""Clarabel (interior point) through its native interface, ``clarabel.DefaultSolver``.

The QP becomes the conic program ``minimise 1/2 x'Px + q'x  s.t.  A_c x + s = b_c,  s in K`` with
``A_c = [A; G; I; -I]``, ``b_c = [b; h; ub; -lb]`` and ``K`` a zero cone (the equalities) times a
nonnegative cone (inequalities and the finite bounds). The solver is built once per run; later
steps pass the new values through ``DefaultSolver.update`` (which needs presolve off and
structural zeros kept: qpbench sets ``presolve_enable = false`` and
``input_sparse_dropzeros = false``). Clarabel has no warm start: an interior-point method starts
from its own central point, so the capability is declared false.
"""

from __future__ import annotations

from typing import Any

import clarabel
import numpy as np
import scipy.sparse as sp

from qpbench.backends._layout import FixedPattern, equality_pattern, upper_triangle
from qpbench.backends.base import FAILED, ITERATION_LIMIT, SOLVED, Capabilities, SetupOnce, Solution
from qpbench.core.qp import QPSnapshot

_SOLVED = {"Solved"}
_FORCED = {"presolve_enable": False, "input_sparse_dropzeros": False}


def _setting_names() -> set[str]:
    return {k for k in dir(clarabel.DefaultSettings()) if not k.startswith("_") and k != "default"}


def conic_form(qp: QPSnapshot):
    """``(A_c, b_c, cones, layout)`` of the module docstring; ``layout`` records which rows are
    which so that duals can be split back. An equality-only QP gives ``A_c = A`` itself."""
    n_eq = qp.n_eq
    empty = np.zeros(0, dtype=int)
    if qp.G is None and qp.lb is None and qp.ub is None and qp.A is not None:
        return qp.A, qp.b, [clarabel.ZeroConeT(n_eq)], (n_eq, 0, empty, empty)
    blocks, rhs = [], []
    if qp.A is not None:
        blocks.append(sp.csc_matrix(qp.A))
        rhs.append(qp.b)
    n_in = 0
    if qp.G is not None:
        blocks.append(sp.csc_matrix(qp.G))
        rhs.append(qp.h)
        n_in += qp.G.shape[0]
    upper = np.flatnonzero(np.isfinite(qp.ub)) if qp.ub is not None else np.zeros(0, dtype=int)
    lower = np.flatnonzero(np.isfinite(qp.lb)) if qp.lb is not None else np.zeros(0, dtype=int)
    eye = sp.eye(qp.n, format="csr")
    if upper.size:
        blocks.append(eye[upper].tocsc())
        rhs.append(qp.ub[upper])
    if lower.size:
        blocks.append(-eye[lower].tocsc())
        rhs.append(-qp.lb[lower])
    n_nonneg = n_in + upper.size + lower.size
    A_c = sp.vstack(blocks, format="csc") if blocks else sp.csc_matrix((0, qp.n))
    b_c = np.concatenate(rhs) if rhs else np.zeros(0)
    cones = []
    if n_eq:
        cones.append(clarabel.ZeroConeT(n_eq))
    if n_nonneg:
        cones.append(clarabel.NonnegativeConeT(n_nonneg))
    return A_c, b_c, cones, (n_eq, n_in, upper, lower)


class ClarabelBackend(SetupOnce):
    """Clarabel, native interface, set up once per run and updated in place.

    Settings: any ``clarabel.DefaultSettings`` attribute (``tol_gap_abs``, ``tol_gap_rel``,
    ``tol_feas``, ``max_iter``, ...) at Clarabel's defaults, except ``verbose = false`` and
    ``max_threads = 1`` (Clarabel's automatic threading is slower on small machines; set it to
    change).
    """

    _P_source = None
    name = "clarabel"
    iteration_setting = "max_iter"  # the real-time loop's per-step budget (qpbench.engine.realtime)
    capabilities = Capabilities(inequalities=True, warm_start=False, structure=True)  # the equality pattern
    DEFAULTS: dict[str, Any] = {"verbose": False, "max_threads": 1}

    @classmethod
    def known_settings(cls) -> set[str]:
        return set(cls.DEFAULTS) | _setting_names()

    @classmethod
    def setting_defaults(cls) -> dict[str, Any]:
        """Clarabel's own defaults (``DefaultSettings``), for the type check of the settings."""
        native = clarabel.DefaultSettings()
        return {**{k: getattr(native, k) for k in _setting_names()}, **cls.DEFAULTS}

    def version(self) -> str:
        return f"clarabel {clarabel.__version__}"

    def _settings(self):
        settings = clarabel.DefaultSettings()
        for key, value in {**self.settings, **_FORCED}.items():
            setattr(settings, key, value)
        return settings

    def _build(self, qp: QPSnapshot) -> None:
        A_c, b_c, cones, layout = conic_form(qp)
        P = upper_triangle(qp.P)
        self._P = FixedPattern.of(P)
        self._P_source = qp.P
        self._A = equality_pattern(qp, A_c)
        self._layout_key = (layout[0], layout[1], tuple(layout[2]), tuple(layout[3]))
        self._solver = clarabel.DefaultSolver(
            self._P.matrix(P), qp.q, self._A.matrix(A_c), b_c, cones, self._settings()
        )
        self._fresh = qp

    def prepare(self, qp: QPSnapshot):
        """The conic form and its new values on the fixed patterns (values None: set up again).
        ``P`` is passed again only when it is another matrix than the previous step's."""
        A_c, b_c, cones, layout = conic_form(qp)
        key = (layout[0], layout[1], tuple(layout[2]), tuple(layout[3]))
        if (
            self._solver is None
            or key != self._layout_key
            or not self._A.covers(A_c)
            or not self._solver.is_data_update_allowed()
        ):
            return layout, None
        Px = None
        if qp.P is not self._P_source:
            P = upper_triangle(qp.P)
            if not self._P.covers(P):
                return layout, None
            Px = self._P.values(P)
        return layout, (Px, self._A.values(A_c), b_c)

    def solve(self, qp: QPSnapshot, prepared=None) -> Solution:
        layout, values = prepared if prepared is not None else self.prepare(qp)
        if values is None:
            if self._solver is not None:
                self.resetups += 1
            self._build(qp)
        elif qp is not self._fresh:
            Px, Ax, b_c = values
            if Px is None:
                self._solver.update(q=qp.q, A=Ax, b=b_c)
            else:
                self._solver.update(P=Px, q=qp.q, A=Ax, b=b_c)
                self._P_source = qp.P
        self._fresh = None
        result = self._solver.solve()
        status = str(result.status).split(".")[-1]
        stopped = status == "MaxIterations"  # the current iterate, at max_iter
        if status not in _SOLVED and not stopped:
            return Solution(None, FAILED, iterations=int(result.iterations), reason=f"Clarabel status: {status}")
        z = np.asarray(result.z)
        n_eq, n_in, upper, lower = layout
        y_eq = z[:n_eq] if qp.A is not None else None
        y_ineq = z[n_eq : n_eq + n_in] if qp.G is not None else None
        y_box = None
        if qp.lb is not None or qp.ub is not None:
            y_box = np.zeros(qp.n)
            k = n_eq + n_in
            y_box[upper] += z[k : k + upper.size]
            y_box[lower] -= z[k + upper.size : k + upper.size + lower.size]
        return Solution(
            np.asarray(result.x).copy(),
            ITERATION_LIMIT if stopped else SOLVED,
            reason=f"Clarabel status: {status}" if stopped else "",
            y_eq=y_eq,
            y_ineq=y_ineq,
            y_box=y_box,
            iterations=int(result.iterations),
            extras={"resetups": self.resetups},
        )
