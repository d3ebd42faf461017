"""OSQP through its native interface (``osqp.OSQP``), set up once per rollout.

The QP is given to OSQP as ``minimise 1/2 x'Px + q'x  s.t.  l <= C x <= u`` with
``C = [A; G; I]``, ``l = [b; -inf; lb]``, ``u = [b; h; ub]``. :meth:`OSQPBackend.setup` calls
``OSQP.setup`` on the first QP of the run; every later step passes the new vectors and the new
nonzero values of ``triu(P)`` and ``C`` to ``OSQP.update`` (the sparsity pattern is fixed from
the scheme's structure, so it never changes). With ``warm_start = true`` OSQP starts each solve
from its previous solution (its ``warm_starting`` option); with ``false`` every solve starts cold.
"""

from __future__ import annotations

from typing import Any

import osqp

from qpbench.backends._layout import StackedRows, UpperValues, split_duals
from qpbench.backends.base import FAILED, ITERATION_LIMIT, SOLVED, Capabilities, SetupOnce, Solution
from qpbench.core.qp import QPSnapshot

_SOLVED = osqp.SolverStatus.OSQP_SOLVED
_MAX_ITER = osqp.SolverStatus.OSQP_MAX_ITER_REACHED
_INACCURATE = osqp.SolverStatus.OSQP_SOLVED_INACCURATE


def _osqp_setting_names() -> set[str]:
    return {k for k in osqp.ext_builtin.OSQPSettings.__dict__ if not k.startswith("_")} - {"device"}


class OSQPBackend(SetupOnce):
    """OSQP (ADMM), native interface, with setup reuse and optional warm start.

    Settings: ``warm_start`` (bool, default true) and any OSQP setting (``eps_abs``, ``eps_rel``,
    ``max_iter``, ``polishing``, ``adaptive_rho``, ...), at OSQP's own defaults unless given.
    OSQP's builtin algebra is single-threaded.
    """

    _P_source = None
    name = "osqp"
    iteration_setting = "max_iter"  # the real-time loop's per-step budget (qpbench.engine.realtime)
    capabilities = Capabilities(inequalities=True, warm_start=True, structure=True)  # the equality pattern
    DEFAULTS: dict[str, Any] = {"warm_start": True, "verbose": False}

    @classmethod
    def known_settings(cls) -> set[str]:
        return set(cls.DEFAULTS) | (_osqp_setting_names() - {"warm_starting"})

    @classmethod
    def setting_defaults(cls) -> dict[str, Any]:
        """OSQP's own defaults (``osqp_set_default_settings``; its C flags read as booleans),
        the numbers and flags among them, for the type check of the settings."""
        native = osqp.ext_builtin.OSQPSettings()
        osqp.ext_builtin.osqp_set_default_settings(native)
        flags = {"verbose", "polishing", "adaptive_rho", "rho_is_vec", "scaled_termination", "check_dualgap"}
        defaults = {}
        for key in _osqp_setting_names():
            value = getattr(native, key)
            if key in flags:
                defaults[key] = bool(value)
            elif type(value) in (int, float):
                defaults[key] = value
        return {**defaults, **cls.DEFAULTS}

    def version(self) -> str:
        return f"osqp {osqp.__version__}"

    def _solver_settings(self) -> dict[str, Any]:
        settings = {k: v for k, v in self.settings.items() if k != "warm_start"}
        settings["warm_starting"] = bool(self.settings["warm_start"])
        return settings

    def _build(self, qp: QPSnapshot) -> None:
        self._rows = rows = StackedRows(qp, "rows")
        self._P = UpperValues(qp)
        self._P_source = qp.P
        rows.values(qp)
        l, u = rows.bounds(qp)
        self._solver = osqp.OSQP()
        self._solver.setup(
            P=self._P.matrix(qp.P), q=qp.q, A=rows.matrix(), l=l.copy(), u=u.copy(), **self._solver_settings()
        )
        self._fresh = qp

    def prepare(self, qp: QPSnapshot):
        """The bounds and the new nonzero values of ``C`` on the run's fixed pattern, gathered
        through index arrays computed once (:class:`qpbench.backends._layout.StackedRows`; no
        pattern check when the builder declares it fixed); ``triu(P)``'s values only when ``P``
        is another matrix than the previous step's. None: set up again (another pattern)."""
        if self._solver is None or qp is self._fresh:
            return None
        rows = self._rows
        if not rows.fits(qp):
            return None
        Px = None
        if qp.P is not self._P_source:
            if not self._P.fits(qp.P):
                return None
            Px = self._P.values(qp.P)
        l, u = rows.bounds(qp)
        return l, u, Px, rows.values(qp) if rows.blocks else None

    def solve(self, qp: QPSnapshot, prepared=None) -> Solution:
        if prepared is None:
            self._build_unless_fresh(qp)
        else:
            l, u, Px, Ax = prepared
            update = {"q": qp.q, "l": l, "u": u}
            if Ax is not None:
                update["Ax"] = Ax
            if Px is not None:
                update["Px"] = Px
                self._P_source = qp.P
            self._solver.update(**update)
        self._fresh = None
        result = self._solver.solve(raise_error=False)
        info = result.info
        # at max_iter OSQP returns its current iterate, as "maximum iterations reached" or, when it
        # meets the relaxed tolerances, "solved inaccurate": both are an iterate stopped by the budget
        limit = self.settings.get("max_iter")
        stopped = info.status_val == _MAX_ITER or (
            info.status_val == _INACCURATE and limit is not None and int(info.iter) >= limit
        )
        if info.status_val != _SOLVED and not stopped:
            return Solution(None, FAILED, iterations=int(info.iter), reason=f"OSQP status: {info.status}")
        y_eq, y_ineq, y_box = split_duals(qp, result.y)
        return Solution(
            result.x.copy(),
            ITERATION_LIMIT if stopped else SOLVED,
            reason=f"OSQP status: {info.status}" if stopped else "",
            y_eq=y_eq,
            y_ineq=y_ineq,
            y_box=y_box,
            iterations=int(info.iter),
            extras={"resetups": self.resetups, "osqp_solve_time": info.solve_time},
        )
