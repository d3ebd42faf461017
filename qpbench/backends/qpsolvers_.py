"""Any solver qpsolvers finds installed, through ``qpsolvers.solve_problem``: ``qpsolvers:<name>``.

This is the breadth backend: one uniform call per step, no setup reuse (qpsolvers sets each
solver up per call, as its users would). With ``warm_start = true`` the previous primal is passed
as ``initvals`` (used by the solvers that accept a primal warm start, ignored by the others).
Other settings are passed to the solver as keyword arguments, in the solver's own terms.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version
from typing import Any

import numpy as np
import qpsolvers
import scipy.sparse as sp

from ..errors import UnknownBackendError
from ..qp import QPSnapshot
from .base import FAILED, Backend, Capabilities, Solution

#: The distribution behind each qpsolvers solver name, for version records.
DISTRIBUTIONS = {"proxqp": "proxsuite", "highs": "highspy", "jaxopt_osqp": "jaxopt", "pyqpmad": "pyqpmad",
                 "sip": "sip-qp-python"}


class QPSolversBackend(Backend):
    """``qpsolvers:<solver>``: one :func:`qpsolvers.solve_problem` call per step.

    Settings: ``warm_start`` (default false: qpsolvers' users solve cold unless they ask) and any
    keyword the solver takes (for instance ``eps_abs`` for OSQP and ProxQP, ``tol_gap_abs`` for
    Clarabel). Matrices are given in the format the solver takes (CSC for sparse solvers, dense
    arrays for dense ones), converted before the timed call.
    """

    name = "qpsolvers"
    capabilities = Capabilities(inequalities=True, warm_start=True)
    DEFAULTS: dict[str, Any] = {"warm_start": False}

    def __init__(self, solver: str, **settings: Any) -> None:
        if solver not in qpsolvers.available_solvers:
            raise UnknownBackendError(
                f"unknown solver 'qpsolvers:{solver}'; qpsolvers has {sorted(qpsolvers.available_solvers)} installed"
            )
        self.solver = solver
        self.name = f"qpsolvers:{solver}"
        self._solver_options = {k: v for k, v in settings.items() if k != "warm_start"}
        super().__init__(**{k: v for k, v in settings.items() if k == "warm_start"})
        self.settings.update(self._solver_options)
        self._previous: np.ndarray | None = None

    def version(self) -> str:
        dist = DISTRIBUTIONS.get(self.solver, self.solver)
        try:
            solver_version = version(dist)
        except PackageNotFoundError:
            solver_version = "?"
        return f"qpsolvers {qpsolvers.__version__}, {dist} {solver_version}"

    def prepare(self, qp: QPSnapshot) -> qpsolvers.Problem:
        dense = self.solver in qpsolvers.dense_solvers and self.solver not in qpsolvers.sparse_solvers
        convert = _dense if dense else _csc
        return qpsolvers.Problem(convert(qp.P), qp.q, convert(qp.G), qp.h, convert(qp.A), qp.b, qp.lb, qp.ub)

    def solve(self, qp: QPSnapshot, prepared=None) -> Solution:
        problem = prepared if prepared is not None else self.prepare(qp)
        initvals = self._previous if self.settings["warm_start"] else None
        result = qpsolvers.solve_problem(problem, self.solver, initvals=initvals, **self._solver_options)
        if not result.found or result.x is None:
            return Solution(None, FAILED, reason=f"{self.name} found no solution")
        self._previous = np.array(result.x)
        iterations = result.extras.get("iter") if isinstance(result.extras, dict) else None
        def dual(y, present):  # qpsolvers gives empty arrays for absent constraints
            return np.asarray(y) if present and y is not None and np.size(y) else None

        return Solution(np.array(result.x), y_eq=dual(result.y, qp.A is not None),
                        y_ineq=dual(result.z, qp.G is not None),
                        y_box=dual(result.z_box, qp.lb is not None or qp.ub is not None),
                        iterations=int(iterations) if isinstance(iterations, (int, np.integer)) else None)


def _dense(M):
    if M is None:
        return None
    return M.toarray() if sp.issparse(M) else np.asarray(M, dtype=float)


def _csc(M):
    if M is None:
        return None
    return sp.csc_matrix(M)


def installed_solvers() -> list[str]:
    """The qpsolvers solvers installed here, as backend names ``qpsolvers:<name>``."""
    return [f"qpsolvers:{name}" for name in sorted(qpsolvers.available_solvers)]
