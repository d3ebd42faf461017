"""The QP modelled once in cvxpy with Parameters (DPP) and re-solved each step.

The model is ``minimise 1/2 ||F x||^2 + q'x  s.t.  A x = b,  G x <= h,  lb <= x <= ub`` with
``F`` the Cholesky factor of ``P`` (``P = F'F``; for ``P = I`` the model uses ``1/2 ||x||^2`` and
no ``F``) and every matrix and vector a :class:`cvxpy.Parameter`. Because the problem is DPP,
cvxpy canonicalises it once and each step only writes the parameter values; the timed solve is
``Problem.solve`` (cvxpy's parameter mapping plus the solver), which is what a user of a
modelling language pays.
"""

from __future__ import annotations

from typing import Any

import cvxpy as cp
import numpy as np

from qpbench.backends.base import FAILED, Backend, Capabilities, Dimensions, Solution
from qpbench.core.qp import QPSnapshot, dense

_OK = {cp.OPTIMAL}


class CvxpyBackend(Backend):
    """cvxpy, DPP model built at setup, parameters updated every step.

    Settings: ``solver`` (a cvxpy solver name, default ``CLARABEL``), ``warm_start`` (passed to
    ``Problem.solve``, default true), and ``solver_options``, a table of keywords for the solver.
    """

    name = "cvxpy"
    capabilities = Capabilities(inequalities=True, warm_start=True)
    DEFAULTS: dict[str, Any] = {"solver": "CLARABEL", "warm_start": True, "solver_options": {}}

    def version(self) -> str:
        return f"cvxpy {cp.__version__} ({self.settings['solver']})"

    def setup(self, dims: Dimensions, qp: QPSnapshot | None = None) -> None:
        super().setup(dims, qp)
        self._model = None
        if qp is not None:
            self._build(qp)

    _model = None

    def _build(self, qp: QPSnapshot) -> None:
        n = qp.n
        x = cp.Variable(n)
        params: dict[str, cp.Parameter] = {"q": cp.Parameter(n)}
        P = dense(qp.P)
        identity = np.array_equal(P, np.eye(n))
        if identity:
            objective = 0.5 * cp.sum_squares(x) + params["q"] @ x
        else:
            params["F"] = cp.Parameter((n, n))
            objective = 0.5 * cp.sum_squares(params["F"] @ x) + params["q"] @ x
        constraints = []
        self._eq = self._ineq = self._lb = self._ub = None
        if qp.A is not None:
            params["A"], params["b"] = cp.Parameter(qp.A.shape), cp.Parameter(qp.n_eq)
            self._eq = params["A"] @ x == params["b"]
            constraints.append(self._eq)
        if qp.G is not None:
            params["G"], params["h"] = cp.Parameter(qp.G.shape), cp.Parameter(qp.n_ineq)
            self._ineq = params["G"] @ x <= params["h"]
            constraints.append(self._ineq)
        if qp.lb is not None:
            params["lb"] = cp.Parameter(n)
            self._lb = x >= params["lb"]
            constraints.append(self._lb)
        if qp.ub is not None:
            params["ub"] = cp.Parameter(n)
            self._ub = x <= params["ub"]
            constraints.append(self._ub)
        problem = cp.Problem(cp.Minimize(objective), constraints)
        if not problem.is_dpp():
            raise RuntimeError("the cvxpy model is not DPP")
        self._model = (problem, x, params, identity, qp.n, qp.n_eq, qp.n_ineq, qp.lb is not None, qp.ub is not None)

    def _fits(self, qp: QPSnapshot) -> bool:
        _, _, _, identity, n, n_eq, n_in, has_lb, has_ub = self._model
        if (n, n_eq, n_in, has_lb, has_ub) != (qp.n, qp.n_eq, qp.n_ineq, qp.lb is not None, qp.ub is not None):
            return False
        return not identity or np.array_equal(dense(qp.P), np.eye(qp.n))

    def prepare(self, qp: QPSnapshot) -> dict[str, np.ndarray]:
        """The parameter values of this step."""
        values = {"q": qp.q}
        if self._model is None or not self._fits(qp):
            self._build(qp)
        if not self._model[3]:
            values["F"] = np.linalg.cholesky(dense(qp.P)).T
        if qp.A is not None:
            values["A"], values["b"] = dense(qp.A), qp.b
        if qp.G is not None:
            values["G"], values["h"] = dense(qp.G), qp.h
        if qp.lb is not None:
            values["lb"] = qp.lb
        if qp.ub is not None:
            values["ub"] = qp.ub
        return values

    def solve(self, qp: QPSnapshot, prepared=None) -> Solution:
        values = prepared if prepared is not None else self.prepare(qp)
        problem, x, params, *_ = self._model
        for key, value in values.items():
            params[key].value = value
        try:
            problem.solve(
                solver=self.settings["solver"],
                warm_start=bool(self.settings["warm_start"]),
                **dict(self.settings["solver_options"]),
            )
        except cp.error.SolverError as exc:
            return Solution(None, FAILED, reason=f"cvxpy ({self.settings['solver']}): {exc}")
        if problem.status not in _OK or x.value is None:
            return Solution(None, FAILED, reason=f"cvxpy ({self.settings['solver']}) status: {problem.status}")
        y_box = None
        if self._lb is not None or self._ub is not None:
            y_box = np.zeros(qp.n)
            if self._ub is not None:
                y_box += self._ub.dual_value
            if self._lb is not None:
                y_box -= self._lb.dual_value
        stats = problem.solver_stats
        return Solution(
            np.array(x.value),
            y_eq=None if self._eq is None else np.array(self._eq.dual_value),
            y_ineq=None if self._ineq is None else np.array(self._ineq.dual_value),
            y_box=y_box,
            iterations=stats.num_iters if stats is not None and stats.num_iters is not None else None,
        )
