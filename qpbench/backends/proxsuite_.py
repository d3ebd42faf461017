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

from qpbench.backends._layout import FixedPattern, structural_pattern
from qpbench.backends.base import FAILED, ITERATION_LIMIT, SOLVED, Capabilities, SetupOnce, Solution
from qpbench.core.qp import QPSnapshot, dense

_proxqp = proxsuite.proxqp
_SOLVED = {_proxqp.QPSolverOutput.PROXQP_SOLVED}
_MAX_ITER = _proxqp.QPSolverOutput.PROXQP_MAX_ITER_REACHED


def _setting_names() -> set[str]:
    qp = _proxqp.dense.QP(1, 0, 0)
    return {k for k in dir(qp.settings) if not k.startswith("_")} - {"initial_guess"}


def inequality_rows(qp: QPSnapshot):
    """``(C, l, u)`` of the module docstring, or ``(None, None, None)`` without inequalities."""
    blocks, lower, upper = [], [], []
    if qp.G is not None:
        blocks.append(sp.csc_matrix(qp.G))
        lower.append(np.full(qp.n_ineq, -1e20))
        upper.append(qp.h)
    if qp.lb is not None or qp.ub is not None:
        blocks.append(sp.eye(qp.n, format="csc"))
        lower.append(np.maximum(qp.lb, -1e20) if qp.lb is not None else np.full(qp.n, -1e20))
        upper.append(np.minimum(qp.ub, 1e20) if qp.ub is not None else np.full(qp.n, 1e20))
    if not blocks:
        return None, None, None
    return sp.vstack(blocks, format="csc"), np.concatenate(lower), np.concatenate(upper)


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

    def _matrix(self, M, pattern: FixedPattern | None):
        if M is None:
            return None
        if self.sparse:
            return pattern.matrix(M)
        return dense(M)

    def _build(self, qp: QPSnapshot) -> None:
        C, l, u = inequality_rows(qp)
        module = _proxqp.sparse if self.sparse else _proxqp.dense
        solver = module.QP(qp.n, qp.n_eq, 0 if C is None else C.shape[0])
        for key, value in self.settings.items():
            if key != "warm_start":
                setattr(solver.settings, key, value)
        solver.settings.initial_guess = (
            _proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
            if self.settings["warm_start"]
            else _proxqp.InitialGuess.NO_INITIAL_GUESS
        )
        self._patterns = {}
        if self.sparse:
            self._patterns = {
                "H": FixedPattern.of(qp.P),
                "A": FixedPattern.of(qp.A, structural_pattern(qp)) if qp.A is not None else None,
                "C": FixedPattern.of(C) if C is not None else None,
            }
        solver.init(
            self._matrix(qp.P, self._patterns.get("H")),
            qp.q,
            self._matrix(qp.A, self._patterns.get("A")),
            qp.b,
            self._matrix(C, self._patterns.get("C")),
            l,
            u,
        )
        self._solver = solver
        self._fresh = qp

    def _fits(self, qp: QPSnapshot, C) -> bool:
        if not self.sparse:
            return True
        pats = self._patterns
        return (
            pats["H"].covers(qp.P) and (qp.A is None or pats["A"].covers(qp.A)) and (C is None or pats["C"].covers(C))
        )

    def prepare(self, qp: QPSnapshot):
        """ProxQP's matrices (dense arrays or CSC on the fixed patterns); None: initialise again."""
        C, l, u = inequality_rows(qp)
        if self._solver is None or not self._fits(qp, C):
            return None
        pats = self._patterns
        return (
            self._matrix(qp.P, pats.get("H")),
            self._matrix(qp.A, pats.get("A")),
            self._matrix(C, pats.get("C")),
            l,
            u,
        )

    def solve(self, qp: QPSnapshot, prepared=None) -> Solution:
        if prepared is None:
            self._build(qp)
        elif qp is not self._fresh:
            H, A, C, l, u = prepared
            self._solver.update(H=H, g=qp.q, A=A, b=qp.b, C=C, l=l, u=u)
        self._fresh = None
        self._solver.solve()
        results = self._solver.results
        info = results.info
        stopped = info.status == _MAX_ITER  # the current iterate, at max_iter
        if info.status not in _SOLVED and not stopped:
            return Solution(None, FAILED, iterations=int(info.iter), reason=f"ProxQP status: {info.status.name}")
        z = np.asarray(results.z)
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


class ProxQPSparse(_ProxQPBackend):
    """ProxQP, sparse backend (``proxsuite.proxqp.sparse``); same settings as the dense one."""

    name = "proxsuite-sparse"
    sparse = True
