"""ProxQP through ``proxsuite.proxqp``, dense and sparse, initialised once and updated each step.

ProxQP takes ``minimise 1/2 x'Hx + g'x  s.t.  A x = b,  l <= C x <= u``; here ``H = P``,
``g = q``, ``A, b`` the equalities, and ``C = [G; I]``, ``l = [-inf; lb]``, ``u = [h; ub]``.
``QP.init`` runs once on the first QP of the run; every later step calls ``QP.update`` with the
new data and ``QP.solve``. With ``warm_start = true`` the solve starts from the previous result
(``InitialGuess.WARM_START_WITH_PREVIOUS_RESULT``), else from no initial guess.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import proxsuite
import scipy.sparse as sp

from qpbench.backends._layout import BlockValues, StackedRows
from qpbench.backends.base import FAILED, ITERATION_LIMIT, SOLVED, Capabilities, SetupOnce, Solution
from qpbench.core.qp import QPSnapshot, dense

_proxqp = proxsuite.proxqp
_SOLVED = {_proxqp.QPSolverOutput.PROXQP_SOLVED}
_MAX_ITER = _proxqp.QPSolverOutput.PROXQP_MAX_ITER_REACHED


def _setting_names() -> set[str]:
    qp = _proxqp.dense.QP(1, 0, 0)
    return {k for k in dir(qp.settings) if not k.startswith("_")} - {"initial_guess"}


def _on(block: BlockValues, M) -> sp.csc_matrix:
    """``M`` as a CSC matrix on ``block``'s fixed pattern (its own arrays)."""
    pattern = block.pattern
    return sp.csc_matrix((np.array(block.values(M)), pattern.indices, pattern.indptr), shape=pattern.shape)


class _ProxQPBackend(SetupOnce):
    iteration_setting = "max_iter"  # the real-time loop's per-step budget (qpbench.engine.realtime)
    capabilities = Capabilities(inequalities=True, warm_start=True, structure=True)  # the equality pattern
    DEFAULTS: dict[str, Any] = {"warm_start": True, "verbose": False}
    sparse: bool = False

    @classmethod
    def known_settings(cls) -> set[str]:
        return set(cls.DEFAULTS) | _setting_names()

    @classmethod
    def setting_defaults(cls) -> dict[str, Any]:
        """ProxQP's own defaults (its numbers and flags; enumerations unchecked), for the type
        check of the settings."""
        native = _proxqp.dense.QP(1, 0, 0).settings
        values = {k: getattr(native, k) for k in _setting_names()}
        return {**{k: v for k, v in values.items() if type(v) in (bool, int, float, str)}, **cls.DEFAULTS}

    def version(self) -> str:
        return f"proxsuite {proxsuite.__version__}"

    def _build(self, qp: QPSnapshot) -> None:
        module = _proxqp.sparse if self.sparse else _proxqp.dense
        self._rows = rows = StackedRows(qp, "rows", infinity=1e20, include=("G",))
        solver = module.QP(qp.n, qp.n_eq, rows.m)
        for key, value in self.settings.items():
            if key != "warm_start":
                setattr(solver.settings, key, value)
        solver.settings.initial_guess = (
            _proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
            if self.settings["warm_start"]
            else _proxqp.InitialGuess.NO_INITIAL_GUESS
        )
        self._P_source = qp.P
        if self.sparse:
            self._H = BlockValues.of(qp, "P")
            self._A = BlockValues.of(qp, "A")
        else:  # dense: C = [G; I] in a row-major buffer of the run, its identity written once
            self._C = np.zeros((rows.m, qp.n))
            if rows.box:
                self._C[qp.n_ineq :] = np.eye(qp.n)
        H, A, C = self._matrices(qp, True)
        l, u = rows.bounds(qp)
        solver.init(H, qp.q, A, qp.b, C, l if rows.m else None, u if rows.m else None)
        self._solver = solver
        self._fresh = qp

    def _matrices(self, qp: QPSnapshot, new_H: bool):
        """``(H, A, C)`` for ProxQP (``H`` None when unchanged): dense arrays, or CSC matrices on
        the run's fixed patterns (values gathered through index arrays computed once)."""
        rows = self._rows
        if self.sparse:
            H = _on(self._H, qp.P) if new_H else None
            A = _on(self._A, qp.A) if self._A is not None else None
            if rows.m:
                rows.values(qp)
                C = rows.matrix()
            else:
                C = None
            return H, A, C
        C = None
        if rows.m:
            C = self._C
            if qp.G is not None:
                self._C[: qp.n_ineq] = dense(qp.G)
        return (dense(qp.P) if new_H else None), dense(qp.A), C

    def prepare(self, qp: QPSnapshot):
        """ProxQP's matrices (dense arrays or CSC on the fixed patterns; ``H`` only when ``P`` is
        another matrix than the previous step's) and bounds; None: initialise again."""
        if self._solver is None or qp is self._fresh:
            return None
        rows = self._rows
        if not rows.fits(qp):
            return None
        new_H = qp.P is not self._P_source
        if self.sparse and ((new_H and not self._H.fits(qp.P)) or (self._A is not None and not self._A.fits(qp.A))):
            return None
        H, A, C = self._matrices(qp, new_H)
        l, u = rows.bounds(qp)
        return H, A, C, (l if rows.m else None), (u if rows.m else None)

    def solve(self, qp: QPSnapshot, prepared=None) -> Solution:
        if prepared is None:
            self._build_unless_fresh(qp)
        else:
            H, A, C, l, u = prepared
            self._solver.update(H=H, g=qp.q, A=A, b=qp.b, C=C, l=l, u=u)
            if H is not None:
                self._P_source = qp.P
        self._fresh = None
        self._solver.solve()
        results = self._solver.results
        info = results.info
        stopped = info.status == _MAX_ITER  # the current iterate, at max_iter
        if info.status not in _SOLVED and not stopped:
            return Solution(None, FAILED, iterations=int(info.iter), reason=f"ProxQP status: {info.status.name}")
        z = np.array(results.z)  # a copy: results.z is the solver's buffer, overwritten by the next solve
        y_ineq = z[: qp.n_ineq] if qp.G is not None else None
        y_box = z[qp.n_ineq :] if (qp.lb is not None or qp.ub is not None) else None
        return Solution(
            np.array(results.x),
            ITERATION_LIMIT if stopped else SOLVED,
            reason=f"ProxQP status: {info.status.name}" if stopped else "",
            y_eq=np.array(results.y) if qp.A is not None else None,
            y_ineq=y_ineq,
            y_box=y_box,
            iterations=int(info.iter),
        )


class ProxQPDense(_ProxQPBackend):
    """ProxQP, dense backend (``proxsuite.proxqp.dense``).

    Settings: ``warm_start`` (default true) and any ProxQP setting (``eps_abs``, ``eps_rel``,
    ``max_iter``, ...) at ProxQP's defaults. Single-threaded (ProxQP parallelises batches only).
    """

    name = "proxsuite"
    densifies = True


class ProxQPSparse(_ProxQPBackend):
    """ProxQP, sparse backend (``proxsuite.proxqp.sparse``); same settings as the dense one."""

    name = "proxsuite-sparse"
    sparse = True
