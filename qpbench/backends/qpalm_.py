"""QPALM (proximal augmented Lagrangian) through its native interface, ``qpalm.Solver``, set up
once per run and updated in place.

QPALM takes ``minimise 1/2 x'Qx + q'x  s.t.  bmin <= A_c x <= bmax``; here ``Q = triu(P)``
(QPALM reads the upper triangle), ``A_c = [A; G; I]``, ``bmin = [b; -inf; lb]`` and
``bmax = [b; h; ub]`` (infinite entries clipped to QPALM's infinity, ``QPALM_INFTY = 1e20``).
:meth:`QPALMBackend.setup` builds the solver on the first QP of the run (``qpalm.Data`` and
``qpalm.Solver``: scaling and the symbolic factorisation); every later step passes the new linear
term (``update_q``), the new bounds (``update_bounds``) and, when the matrices changed, their
nonzero values on the run's fixed patterns (``update_Q_A``; :class:`qpbench.backends._layout.StackedRows`,
index arrays computed once). With ``warm_start = true`` each solve starts from the previous
step's primal and dual (``Solver.warm_start(x, y)``); with ``false`` from QPALM's own cold start.
QPALM is single-threaded.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import qpalm

from qpbench.backends._layout import StackedRows, UpperValues
from qpbench.backends.base import FAILED, INFEASIBLE, ITERATION_LIMIT, SOLVED, Capabilities, SetupOnce, Solution
from qpbench.core.qp import QPSnapshot

#: QPALM's infinity (``QPALM_INFTY``): bounds beyond it are absent.
INFINITY = 1e20

_INFO = qpalm.Info
#: QPALM's ``status_val`` -> qpbench's status (every value of ``qpalm.Info``).
STATUS = {
    _INFO.SOLVED: SOLVED,
    _INFO.DUAL_TERMINATED: FAILED,  # stopped on its dual objective limit: no solution
    _INFO.MAX_ITER_REACHED: ITERATION_LIMIT,
    _INFO.PRIMAL_INFEASIBLE: INFEASIBLE,
    _INFO.DUAL_INFEASIBLE: FAILED,  # unbounded below: not a QP of qpbench's (P positive definite)
    _INFO.TIME_LIMIT_REACHED: FAILED,
    _INFO.USER_CANCELLATION: FAILED,
    _INFO.UNSOLVED: FAILED,
    _INFO.ERROR: FAILED,
}


def _setting_names() -> set[str]:
    return {k for k in dir(qpalm.Settings()) if not k.startswith("_")} - {"warm_start"}


class QPALMBackend(SetupOnce):
    """QPALM, native interface, with setup reuse and optional warm start.

    Settings: ``warm_start`` (bool, default true) and any ``qpalm.Settings`` attribute
    (``eps_abs``, ``eps_rel``, ``max_iter``, ``eps_prim_inf``, ...) at QPALM's defaults, except
    ``verbose = 0``. ``max_iter`` caps the (outer and inner) iterations of one solve: a solve
    stopped by it returns its iterate with status ``iteration-limit``.
    """

    _P_source = None
    name = "qpalm"
    capabilities = Capabilities(inequalities=True, warm_start=True, structure=True)  # the patterns
    DEFAULTS: dict[str, Any] = {"warm_start": True, "verbose": 0}
    iteration_setting = "max_iter"

    @classmethod
    def known_settings(cls) -> set[str]:
        return set(cls.DEFAULTS) | _setting_names()

    @classmethod
    def setting_defaults(cls) -> dict[str, Any]:
        """QPALM's own defaults (``qpalm.Settings()``), for the type check of the settings."""
        native = qpalm.Settings()
        return {**{k: getattr(native, k) for k in _setting_names()}, **cls.DEFAULTS}

    def version(self) -> str:
        return f"qpalm {qpalm.__version__}"

    def _settings(self) -> qpalm.Settings:
        settings = qpalm.Settings()
        for key, value in self.settings.items():
            if key != "warm_start":
                setattr(settings, key, value)
        return settings

    def _build(self, qp: QPSnapshot) -> None:
        rows = StackedRows(qp, "rows", infinity=INFINITY)
        self._Q = UpperValues(qp)
        self._P_source = qp.P
        self._rows = rows
        data = qpalm.Data(qp.n, rows.m)
        data.Q = self._Q.matrix(qp.P)
        self._Qx = self._Q.values(qp.P)
        data.q = np.array(qp.q)
        rows.values(qp)
        data.A = rows.matrix()
        lower, upper = rows.bounds(qp)
        data.bmin, data.bmax = lower.copy(), upper.copy()
        self._solver = qpalm.Solver(data, self._settings())
        self._previous = None
        self._fresh = qp

    def prepare(self, qp: QPSnapshot):
        """The new values of ``triu(P)`` (None when ``P`` is the previous step's matrix) and of
        ``A_c`` on the run's patterns, and the bounds; None: set up again (another pattern)."""
        if self._solver is None or qp is self._fresh:
            return None
        rows = self._rows
        if not rows.fits(qp):
            return None
        Qx = None
        if qp.P is not self._P_source:
            if not self._Q.fits(qp.P):
                return None
            Qx = self._Q.values(qp.P)
        Ax = rows.values(qp) if rows.blocks else None
        lower, upper = rows.bounds(qp)
        return Qx, Ax, lower, upper

    def solve(self, qp: QPSnapshot, prepared=None) -> Solution:
        solver = self._solver
        if prepared is None:
            self._build_unless_fresh(qp)
            solver = self._solver
        else:
            Qx, Ax, lower, upper = prepared
            solver.update_q(qp.q)
            solver.update_bounds(lower, upper)
            if Qx is not None or Ax is not None:
                if Qx is not None:
                    self._Qx, self._P_source = Qx, qp.P
                solver.update_Q_A(self._Qx, self._rows.last_values if Ax is None else Ax)
        self._fresh = None
        if self.settings["warm_start"] and self._previous is not None:
            solver.warm_start(*self._previous)
        solver.solve(asynchronous=False)
        info = solver.info
        status = STATUS.get(info.status_val, FAILED)
        iterations = int(info.iter)
        if status == INFEASIBLE:
            return Solution(None, INFEASIBLE, iterations=iterations, reason="QPALM status: primal infeasible")
        if status == FAILED:
            self._previous = None
            return Solution(None, FAILED, iterations=iterations, reason=f"QPALM status: {info.status}")
        x = np.array(solver.solution.x)
        y = np.array(solver.solution.y)
        self._previous = (x, y)
        n_eq, n_ineq = qp.n_eq, qp.n_ineq
        return Solution(
            x.copy(),
            status,
            y_eq=y[:n_eq].copy() if qp.A is not None else None,
            y_ineq=y[n_eq : n_eq + n_ineq].copy() if qp.G is not None else None,
            y_box=y[n_eq + n_ineq :].copy() if (qp.lb is not None or qp.ub is not None) else None,
            iterations=iterations,
            reason="" if status == SOLVED else f"QPALM status: {info.status}",
            extras={"resetups": self.resetups},
        )
