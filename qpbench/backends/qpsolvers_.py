"""Any solver qpsolvers finds installed, as ``qpsolvers.solve_problem`` calls it: ``qpsolvers:<name>``.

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
from qpsolvers.solvers import solve_function

from qpbench.backends.base import FAILED, SOLVED, Backend, Capabilities, Solution
from qpbench.core.errors import UnknownBackendError
from qpbench.core.qp import QPSnapshot, csc, dense

#: The distribution behind each qpsolvers solver name, for version records.
DISTRIBUTIONS = {
    "proxqp": "proxsuite",
    "highs": "highspy",
    "jaxopt_osqp": "jaxopt",
    "pyqpmad": "pyqpmad",
    "sip": "sip-qp-python",
}


#: qpsolvers solvers whose interface ignores ``initvals`` (it says so in a warning or its docstring;
#: read from qpsolvers 4.x's ``solvers/*.py``): for these a warm start is no warm start, so the
#: backend declares ``capabilities.warm_start = False`` and the open loop runs them once.
IGNORES_INITVALS = frozenset(
    {
        "clarabel",
        "copt",
        "daqp",
        "ecos",
        "gurobi",
        "jaxopt_osqp",
        "piqp",
        "qpax",
        "qpoases",
        "qpswift",
        "qtqp",
        "quadprog",
    }
)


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
        self.capabilities = self.member_capabilities(solver)  # the warm start is real for some members only
        self.densifies = solver in qpsolvers.dense_solvers and solver not in qpsolvers.sparse_solvers
        self._solver_options = {k: v for k, v in settings.items() if k != "warm_start"}
        self._verbose = bool(self._solver_options.get("verbose", False))
        self._call_options = {k: v for k, v in self._solver_options.items() if k != "verbose"}
        super().__init__(**{k: v for k, v in settings.items() if k == "warm_start"})
        self.settings.update(self._solver_options)
        self._previous: np.ndarray | None = None

    @classmethod
    def member_capabilities(cls, member: str) -> Capabilities:
        """No warm start for the solvers whose interface ignores ``initvals`` (:data:`IGNORES_INITVALS`)."""
        if member in IGNORES_INITVALS:
            return Capabilities(inequalities=True, warm_start=False)
        return cls.capabilities

    def version(self) -> str:
        dist = DISTRIBUTIONS.get(self.solver, self.solver)
        try:
            solver_version = version(dist)
        except PackageNotFoundError:
            solver_version = "?"
        return f"qpsolvers {qpsolvers.__version__}, {dist} {solver_version}"

    def prepare(self, qp: QPSnapshot) -> qpsolvers.Problem:
        """The :class:`qpsolvers.Problem` in the solver's format, checked as ``solve_problem``
        checks it (``Problem.check_constraints``): the conversion, timed apart from the solve."""
        problem = solver_problem(qp, self.solver)
        problem.check_constraints()
        return problem

    def solve(self, qp: QPSnapshot, prepared=None) -> Solution:
        problem = prepared if prepared is not None else self.prepare(qp)
        initvals = self._previous if self.settings["warm_start"] else None
        # What qpsolvers.solve_problem does after its check (done in prepare): the solver's own
        # <solver>_solve_problem function, from qpsolvers' table of them.
        result = solve_function[self.solver](problem, initvals=initvals, verbose=self._verbose, **self._call_options)
        x = result.x
        if x is None or not result.found:
            return Solution(None, FAILED, reason=f"{self.name} found no solution")
        self._previous = x  # (the solver's own array: nothing writes into a solution's x)
        solution = Solution(x, SOLVED, _dual(result.y, qp.A))
        if qp.G is not None:
            solution.y_ineq = _dual(result.z, qp.G)
        if qp.lb is not None or qp.ub is not None:
            solution.y_box = _dual(result.z_box, True)
        extras = result.extras
        if extras:
            iterations = extras.get("iter")
            if isinstance(iterations, (int, np.integer)):
                solution.iterations = int(iterations)
        return solution


def _dual(y, constraint) -> np.ndarray | None:
    """A dual vector as a float array, or None when its constraint is absent (``constraint is
    None``; qpsolvers gives empty arrays for those). Some solvers' duals come as lists
    (qpsolvers' Clarabel interface), hence the conversion."""
    if constraint is None or y is None:
        return None
    y = np.asarray(y, dtype=float).ravel()
    return y if y.size else None


def solver_problem(qp: QPSnapshot, solver: str) -> qpsolvers.Problem:
    """``qp`` as a :class:`qpsolvers.Problem` with its matrices in the format ``solver`` takes:
    dense arrays for a dense-only solver, CSC matrices otherwise. Every array is a private,
    writable copy: the snapshot's are read-only, and some solvers (DAQP, quadprog) take only
    writable buffers (and may write into them)."""
    dense_only = solver in qpsolvers.dense_solvers and solver not in qpsolvers.sparse_solvers

    def matrix(M):
        if M is None:
            return None
        return dense(M, copy=True) if dense_only else csc(M).copy()

    def vector(v):
        return None if v is None else np.array(v, dtype=float)

    return qpsolvers.Problem(
        matrix(qp.P), vector(qp.q), matrix(qp.G), vector(qp.h), matrix(qp.A), vector(qp.b), vector(qp.lb), vector(qp.ub)
    )


def installed_solvers() -> list[str]:
    """The qpsolvers solvers installed here, as backend names ``qpsolvers:<name>``."""
    return [f"qpsolvers:{name}" for name in sorted(qpsolvers.available_solvers)]
