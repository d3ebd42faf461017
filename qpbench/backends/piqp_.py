"""PIQP (proximal interior point) through its native interface, ``piqp.DenseSolver`` or
``piqp.SparseSolver``, set up once per run and updated each step.

PIQP takes ``minimise 1/2 x'Px + c'x  s.t.  A x = b,  h_l <= G x <= h_u,  x_l <= x <= x_u``;
here ``c = q``, ``h_l = -inf``, ``h_u = h`` and the bounds as they are (PIQP reads infinite
entries as absent). A dense snapshot goes to the dense solver (column-major arrays: ``P`` is
symmetric, so its transpose view is passed; ``A`` and ``G`` are copied to column-major order
each step), a sparse one to the sparse solver (``triu(P)``, ``A``, ``G`` as CSC matrices on
the run's fixed patterns, :mod:`qpbench.backends._layout`, whose values are gathered through
index arrays computed once). :meth:`PIQPBackend.setup` calls ``setup`` on the first QP of the
run; every later step calls ``update`` with the new data (``P`` only when it is another matrix
than the previous step's) and ``solve``. PIQP is an interior-point method: it has no warm start
(each solve starts from its own initial point), so the capability is declared false. Its
``num_threads`` setting (the parallel multistage KKT solver's threads) is set to 1 by default.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import piqp
import scipy.sparse as sp

from qpbench.backends._layout import BlockValues, UpperValues
from qpbench.backends.base import FAILED, INFEASIBLE, ITERATION_LIMIT, SOLVED, Capabilities, SetupOnce, Solution
from qpbench.core.errors import BackendSettingError
from qpbench.core.qp import QPSnapshot

#: PIQP's status -> qpbench's status (every value of ``piqp.Status``).
STATUS = {
    piqp.PIQP_SOLVED: SOLVED,
    piqp.PIQP_MAX_ITER_REACHED: ITERATION_LIMIT,
    piqp.PIQP_PRIMAL_INFEASIBLE: INFEASIBLE,
    piqp.PIQP_DUAL_INFEASIBLE: FAILED,  # unbounded below: not a QP of qpbench's (P positive definite)
    piqp.PIQP_NUMERICS: FAILED,
    piqp.PIQP_UNSOLVED: FAILED,
    piqp.PIQP_INVALID_SETTINGS: FAILED,
}
FORMATS = ("auto", "dense", "sparse")


def _setting_names() -> set[str]:
    return {k for k in dir(piqp.DenseSolver().settings) if not k.startswith("_")} - {"kkt_solver"}


def _fortran(M) -> np.ndarray | None:
    """``M`` as a column-major float array (a copy unless it is one already)."""
    if M is None:
        return None
    if sp.issparse(M):
        return np.asfortranarray(M.toarray())
    return np.asfortranarray(M, dtype=float)


def _key(qp: QPSnapshot) -> tuple:
    """What a run's solver depends on: the sizes and which blocks are present."""
    A, G = qp.A, qp.G
    return (qp.q.shape, None if A is None else A.shape, None if G is None else G.shape, qp.lb is None, qp.ub is None)


class PIQPBackend(SetupOnce):
    """PIQP, native interface, set up once per run and updated in place.

    Settings: ``format`` (``"auto"``: the dense solver for a dense snapshot, the sparse one for a
    sparse snapshot; or ``"dense"``, ``"sparse"``) and any PIQP setting (``eps_abs``,
    ``eps_rel``, ``max_iter``, ``eps_duality_gap_abs``, ...) at PIQP's defaults, except
    ``verbose = false`` and ``num_threads = 1``. ``max_iter`` caps the interior-point iterations of
    one solve: a solve stopped by it returns PIQP's iterate with status ``iteration-limit``.
    """

    _P_source = None
    name = "piqp"
    capabilities = Capabilities(inequalities=True, warm_start=False, structure=True)  # the patterns
    DEFAULTS: dict[str, Any] = {"format": "auto", "verbose": False, "num_threads": 1}
    iteration_setting = "max_iter"

    def __init__(self, **settings: Any) -> None:
        super().__init__(**settings)
        if self.settings["format"] not in FORMATS:
            raise BackendSettingError(
                f"backend 'piqp': setting 'format' = {self.settings['format']!r} must be one of {', '.join(FORMATS)}"
            )

    @classmethod
    def known_settings(cls) -> set[str]:
        return set(cls.DEFAULTS) | _setting_names()

    @classmethod
    def setting_defaults(cls) -> dict[str, Any]:
        """PIQP's own defaults (its numbers and flags), for the type check of the settings."""
        native = piqp.DenseSolver().settings
        values = {k: getattr(native, k) for k in _setting_names()}
        return {**{k: v for k, v in values.items() if type(v) in (bool, int, float)}, **cls.DEFAULTS}

    def version(self) -> str:
        return f"piqp {piqp.__version__}"

    def _sparse(self, qp: QPSnapshot) -> bool:
        fmt = self.settings["format"]
        return qp.is_sparse if fmt == "auto" else fmt == "sparse"

    def _build(self, qp: QPSnapshot) -> None:
        sparse = self._sparse(qp)
        solver = piqp.SparseSolver() if sparse else piqp.DenseSolver()
        for key, value in self.settings.items():
            if key != "format":
                setattr(solver.settings, key, value)
        self._sparse_run = sparse
        self._shape = _key(qp)
        self._P_source = qp.P
        h_l = None if qp.G is None else np.full(qp.n_ineq, -np.inf)
        self._h_l = h_l
        if sparse:
            self._P = UpperValues(qp)
            self._blocks = {name: BlockValues.of(qp, name) for name in ("A", "G")}
            P = self._P.matrix(qp.P)
            A, G = (self._csc(name, getattr(qp, name)) for name in ("A", "G"))
        else:
            P, A, G = self._dense_P(qp.P), _fortran(qp.A), _fortran(qp.G)
        solver.setup(P, qp.q, A, qp.b, G, h_l, qp.h, qp.lb, qp.ub)
        self._solver = solver
        self._threads = int(solver.settings.num_threads)
        self._fresh = qp

    @staticmethod
    def _dense_P(P) -> np.ndarray:
        """``P`` column-major: its transpose view when it is a row-major array (``P`` is
        symmetric), else a copy."""
        if type(P) is np.ndarray and P.flags.c_contiguous:
            return P.T
        return _fortran(P)

    def _csc(self, name: str, M) -> sp.csc_matrix | None:
        block = self._blocks[name]
        if block is None:
            return None
        pattern = block.pattern
        return sp.csc_matrix((np.array(block.values(M)), pattern.indices, pattern.indptr), shape=pattern.shape)

    def prepare(self, qp: QPSnapshot):
        """PIQP's matrices for this step (``P`` None when unchanged); None: set up again (other
        dimensions, another format or, sparse, another pattern)."""
        if self._solver is None or qp is self._fresh:
            return None
        if _key(qp) != self._shape or (self.settings["format"] == "auto" and qp.is_sparse != self._sparse_run):
            return None
        new_P = qp.P is not self._P_source
        if self._sparse_run:
            blocks = self._blocks
            if any(block is not None and not block.fits(getattr(qp, name)) for name, block in blocks.items()):
                return None
            if new_P and not self._P.fits(qp.P):
                return None
            P = self._P.matrix(qp.P) if new_P else None
            return P, self._csc("A", qp.A), self._csc("G", qp.G)
        return (self._dense_P(qp.P) if new_P else None), _fortran(qp.A), _fortran(qp.G)

    def solve(self, qp: QPSnapshot, prepared=None) -> Solution:
        solver = self._solver
        if prepared is None:
            self._build_unless_fresh(qp)
            solver = self._solver
        else:
            P, A, G = prepared
            data = {"c": qp.q}  # (only what the QP has: every argument passed costs PIQP's update)
            for key, value in (
                ("P", P),
                ("A", A),
                ("b", qp.b),
                ("G", G),
                ("h_u", qp.h),
                ("x_l", qp.lb),
                ("x_u", qp.ub),
            ):
                if value is not None:
                    data[key] = value
            solver.update(**data)
            if P is not None:
                self._P_source = qp.P
        self._fresh = None
        status_code = solver.solve()
        result = solver.result
        iterations = int(result.info.iter)
        status = STATUS.get(status_code, FAILED)
        name = getattr(status_code, "name", str(status_code))
        if status == INFEASIBLE:
            return Solution(None, INFEASIBLE, iterations=iterations, reason=f"PIQP status: {name}")
        if status == FAILED:
            return Solution(None, FAILED, iterations=iterations, reason=f"PIQP status: {name}")
        has_box = qp.lb is not None or qp.ub is not None
        return Solution(
            np.array(result.x),
            status,
            y_eq=np.array(result.y) if qp.A is not None else None,
            y_ineq=(np.asarray(result.z_u) - np.asarray(result.z_l)) if qp.G is not None else None,
            y_box=(np.asarray(result.z_bu) - np.asarray(result.z_bl)) if has_box else None,
            iterations=iterations,
            reason="" if status == SOLVED else f"PIQP status: {name}",
            extras={"resetups": self.resetups, "threads": self._threads},
        )
