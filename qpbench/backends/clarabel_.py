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

from qpbench.backends._layout import StackedRows, UpperValues
from qpbench.backends.base import FAILED, ITERATION_LIMIT, SOLVED, Capabilities, SetupOnce, Solution
from qpbench.core.qp import QPSnapshot

_SOLVED = {"Solved"}
_FORCED = {"presolve_enable": False, "input_sparse_dropzeros": False}


def _setting_names() -> set[str]:
    return {k for k in dir(clarabel.DefaultSettings()) if not k.startswith("_") and k != "default"}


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
        self._rows = rows = StackedRows(qp, "split")
        self._P = UpperValues(qp)
        self._P_source = qp.P
        rows.values(qp)
        _, b_c = rows.bounds(qp)
        n_nonneg = rows.m - qp.n_eq
        cones = ([clarabel.ZeroConeT(qp.n_eq)] if qp.n_eq else []) + (
            [clarabel.NonnegativeConeT(n_nonneg)] if n_nonneg else []
        )
        self._layout = (qp.n_eq, qp.n_ineq, rows.upper_rows, rows.lower_rows)
        self._solver = clarabel.DefaultSolver(
            self._P.matrix(qp.P), qp.q, rows.matrix(), b_c.copy(), cones, self._settings()
        )
        self._fresh = qp

    def prepare(self, qp: QPSnapshot):
        """The new values of ``A_c`` and ``b_c`` on the run's fixed pattern, gathered through index
        arrays computed once (:class:`qpbench.backends._layout.StackedRows`; no pattern check when
        the builder declares it fixed), ``triu(P)``'s only when ``P`` is another matrix than the
        previous step's. None: set up again (another pattern, other finite bounds)."""
        if self._solver is None or qp is self._fresh:
            return None
        rows = self._rows
        if not rows.fits(qp) or not self._solver.is_data_update_allowed():
            return None
        Px = None
        if qp.P is not self._P_source:
            if not self._P.fits(qp.P):
                return None
            Px = self._P.values(qp.P)
        _, b_c = rows.bounds(qp)
        return Px, rows.values(qp) if rows.blocks else None, b_c

    def solve(self, qp: QPSnapshot, prepared=None) -> Solution:
        if prepared is None:
            self._build_unless_fresh(qp)
        else:
            Px, Ax, b_c = prepared
            update = {"q": qp.q, "b": b_c}
            if Ax is not None:
                update["A"] = Ax
            if Px is not None:
                update["P"] = Px
                self._P_source = qp.P
            self._solver.update(**update)
        self._fresh = None
        result = self._solver.solve()
        status = str(result.status).split(".")[-1]
        # at max_iter Clarabel returns its current iterate, as "MaxIterations" or, when it meets
        # its reduced tolerances, "AlmostSolved": both are an iterate stopped by the budget
        limit = self.settings.get("max_iter")
        stopped = status == "MaxIterations" or (
            status == "AlmostSolved" and limit is not None and int(result.iterations) >= limit
        )
        if status not in _SOLVED and not stopped:
            return Solution(None, FAILED, iterations=int(result.iterations), reason=f"Clarabel status: {status}")
        z = np.asarray(result.z)
        n_eq, n_in, upper, lower = self._layout
        y_eq = z[:n_eq] if qp.A is not None else None
        y_ineq = z[n_eq : n_eq + n_in] if qp.G is not None else None
        y_box = None
        if qp.lb is not None or qp.ub is not None:
            y_box = np.zeros(qp.n)
            k = n_eq + n_in
            y_box[upper] += z[k : k + upper.size]
            y_box[lower] -= z[k + upper.size : k + upper.size + lower.size]
        return Solution(
            np.fromiter(result.x, float, qp.n),  # (a new array: Clarabel returns lists)
            ITERATION_LIMIT if stopped else SOLVED,
            reason=f"Clarabel status: {status}" if stopped else "",
            y_eq=y_eq,
            y_ineq=y_ineq,
            y_box=y_box,
            iterations=int(result.iterations),
            extras={"resetups": self.resetups},
        )
