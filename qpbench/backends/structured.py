"""``exact-structured``: the exact solution of scheme (10) from its structure, in O(s) work.

With ``M = (L + V) kron I_m`` (``L + V`` nonsingular: every arm hears the command centre, which
the problem loader guarantees), ``Jb = blkdiag(J_1..J_s)`` of full row rank (Assumption 1) and
``P = I``, the QP ``minimise 1/2 x'x + c'x  s.t.  M Jb x = b`` has (SCHEME.md, "The
equilibrium")

    x* = -c + A'(A A')^{-1}(b + A c),   A = M Jb.

Proof that the steps below give the same ``x*``. Since ``A A' = M (Jb Jb') M'`` with ``M`` and
``Jb Jb' = blkdiag(J_i J_i')`` nonsingular, ``(A A')^{-1} = M'^{-1} (Jb Jb')^{-1} M^{-1}``. Then

    A'(A A')^{-1}(b + A c) = Jb' M' M'^{-1} (Jb Jb')^{-1} M^{-1} (b + M Jb c)
                           = Jb' (Jb Jb')^{-1} (M^{-1} b + Jb c).

So, with ``u = M^{-1} b + Jb c`` and ``v = (Jb Jb')^{-1} u``:

1. ``M^{-1} b``: one solve with the ``s x s`` matrix ``L + V`` for the ``m`` columns of ``b``
   reshaped to ``s x m`` (``M^{-1} = (L + V)^{-1} kron I_m``); its factorisation is computed once
   per run (sparse LU for large teams);
2. per arm ``i``: ``u_i = [(L+V)^{-1} B]_i + J_i c_i`` and ``v_i = (J_i J_i')^{-1} u_i``, an
   ``m x m`` solve;
3. ``x*_i = -c_i + J_i' v_i``.

The equality duals (qpsolvers' sign, ``x + c + A'y = 0``) are ``y = -M'^{-1} v``: one more solve
with ``(L + V)'``. :meth:`ExactStructured.solve_kkt` does the same for any right-hand side of
``Gamma``, which the neural-dynamics solvers use for their ``Gamma^{-1}`` at every step. Every step is a batched numpy operation over the arms with the same joint
count; the cost grows linearly with the number of arms for a sparse graph.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.linalg import cho_solve_banded, cholesky_banded, lapack
from scipy.sparse.csgraph import reverse_cuthill_mckee
import scipy.sparse.linalg as spla

from ..qp import QPSnapshot
from .base import FAILED, Backend, Capabilities, Dimensions, Solution
from .exact import ExactCholesky

DENSE_LIMIT = 64  # arms; above this L + V is factorised as a sparse matrix


class ConsensusFactor:
    """A factorisation of ``L + V`` (and so of its transpose) reused for every step.

    Small teams: LAPACK's LU (``getrf`` once, ``getrs`` per solve). Large teams: ``L + V`` is
    symmetric positive definite (a connected, pinned graph), so it is reordered by reverse
    Cuthill-McKee to a small bandwidth and factorised by a banded Cholesky: a solve then costs
    ``O(s * bandwidth)``, for a grid ``O(s^1.5)`` at worst and far less in practice; a general
    sparse LU is the fallback for an unsymmetric or wide-band matrix.
    """

    def __init__(self, consensus: np.ndarray) -> None:
        self._source = consensus
        self.matrix = np.array(consensus, dtype=float)
        s = self.matrix.shape[0]
        self.kind = "dense"
        if s <= DENSE_LIMIT:
            # LAPACK's getrf/getrs directly: the per-step solve is a few microseconds of work,
            # which scipy.linalg.lu_solve's argument handling would multiply.
            lu, piv, info = lapack.dgetrf(self.matrix)
            if info != 0:
                raise np.linalg.LinAlgError("L + V is singular")
            self._lu = (lu, piv)
            return
        csr = sp.csr_matrix(self.matrix)
        if (abs(csr - csr.T) > 0).nnz == 0:
            perm = reverse_cuthill_mckee(csr, symmetric_mode=True)
            permuted = self.matrix[np.ix_(perm, perm)]
            rows, cols = np.nonzero(permuted)
            bandwidth = int(np.max(np.abs(rows - cols)))
            if bandwidth < s // 4:
                banded = np.zeros((bandwidth + 1, s))
                for k in range(bandwidth + 1):  # upper form: banded[bw - k, j] = M[j - k, j]
                    banded[bandwidth - k, k:] = np.diagonal(permuted, k)
                self._chol = cholesky_banded(banded, lower=False, check_finite=False)
                self._perm = perm
                self._inverse = np.argsort(perm)
                self.kind = "banded-cholesky"
                return
        self._splu = spla.splu(sp.csc_matrix(self.matrix))
        self.kind = "sparse-lu"

    def solve(self, rhs: np.ndarray, transpose: bool = False) -> np.ndarray:
        """``(L+V)^{-1} rhs`` or ``(L+V)'^{-1} rhs`` for an ``s x k`` right-hand side."""
        if self.kind == "dense":
            x, info = lapack.dgetrs(self._lu[0], self._lu[1], rhs, trans=1 if transpose else 0)
            return x
        if self.kind == "banded-cholesky":  # symmetric: the transpose is the same matrix
            return cho_solve_banded((self._chol, False), rhs[self._perm], check_finite=False)[self._inverse]
        return self._splu.solve(rhs, trans="T" if transpose else "N")

    def matches(self, consensus: np.ndarray) -> bool:
        return consensus is self._source or np.array_equal(consensus, self.matrix)


class ExactStructured(Backend):
    """The exact solution of scheme (10) from its structure (see the module docstring).

    Needs snapshots that carry their structure and have ``P = I`` and no inequalities; for any
    other QP it falls back to :class:`~qpbench.backends.exact.ExactCholesky` (and says so in the
    solution's extras).
    """

    name = "exact-structured"
    capabilities = Capabilities(inequalities=False, structure=True)
    _factor: ConsensusFactor | None = None

    def version(self) -> str:
        import scipy

        return f"scipy {scipy.__version__}"

    def setup(self, dims: Dimensions, qp: QPSnapshot | None = None) -> None:
        super().setup(dims, qp)
        self._factor = None
        self._groups = None
        if qp is not None and qp.structure is not None:
            self._prepare_structure(qp)

    def _prepare_structure(self, qp: QPSnapshot) -> None:
        st = qp.structure
        self._factor = ConsensusFactor(st.consensus)
        sizes = np.array(st.joints_per_arm)
        offsets = np.concatenate([[0], np.cumsum(sizes)])
        groups = {}
        for n in np.unique(sizes):
            arms = np.flatnonzero(sizes == n)
            columns = (offsets[arms][:, None] + np.arange(n)[None, :])  # (arms, n)
            groups[int(n)] = (arms, columns)
        self._groups = groups
        self._sizes = tuple(st.joints_per_arm)

    def _ready_for(self, st) -> bool:
        """The factorisation and the arm groups fit this structure (same L + V, same arms)."""
        if self._factor is None or not self._factor.matches(st.consensus) or len(st.jacobians) != len(self._sizes):
            return False
        return all(st.jacobians[i].shape[1] == self._sizes[i] for i in (0, len(self._sizes) - 1))

    _identity_P = None  # the last P found to be the identity (the builder reuses one object)

    def _applies(self, qp: QPSnapshot) -> bool:
        if qp.structure is None or qp.has_inequalities or qp.A is None:
            return False
        P = qp.P
        if P is self._identity_P:
            return True
        n = qp.n
        if sp.issparse(P):
            if P.nnz != n or not np.all(P.diagonal() == 1.0):
                return False
        elif not (P.shape == (n, n) and np.array_equal(P, np.eye(n))):
            return False
        self._identity_P = P
        return True

    def solve(self, qp: QPSnapshot, prepared=None) -> Solution:
        if not self._applies(qp):
            fallback = ExactCholesky()
            sol = fallback.solve(qp, fallback.prepare(qp))
            sol.extras["fallback"] = "exact (no structure, P != I or inequalities)"
            return sol
        if not self._ready_for(qp.structure):
            self._prepare_structure(qp)
        try:
            x, theta = self.solve_kkt(qp, -qp.q, qp.b)
        except np.linalg.LinAlgError:
            return Solution(None, FAILED, reason="a Jacobian J_i is rank deficient (J_i J_i' singular), "
                            "against Assumption 1")
        return Solution(x, y_eq=theta)

    def solve_kkt(self, qp: QPSnapshot, r1: np.ndarray, r2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Solve ``Gamma [u; w] = [r1; r2]`` with ``Gamma = [[I, A'], [A, 0]]``, ``A = M Jb``.

        ``u = r1 - A'w`` and ``A u = r2`` give ``w = (A A')^{-1} (A r1 - r2)
        = M'^{-1} (Jb Jb')^{-1} (Jb r1 - M^{-1} r2)``, so ``u = r1 - Jb' v`` with
        ``v = (Jb Jb')^{-1} (Jb r1 - M^{-1} r2)`` and ``w = M'^{-1} v``. The exact solution of the
        QP is ``(r1, r2) = (-c, b)``: ``x* = -c + Jb' v``, ``y* = w`` (``x* + c + A' y* = 0``).
        """
        st = qp.structure
        m = st.task_dim
        s = len(st.jacobians)
        W = self._factor.solve(r2.reshape(s, m))  # M^{-1} r2 as (s, m)
        u = np.empty_like(r1)
        V = np.empty((s, m))
        for n, (arms, columns) in self._groups.items():
            J = st.stacked(n, arms)  # (g, m, n)
            ri = r1[columns]
            rhs = np.einsum("gmn,gn->gm", J, ri) - W[arms]
            JJt = np.einsum("gmn,gkn->gmk", J, J)
            v = np.linalg.solve(JJt, rhs[..., None])[..., 0]
            V[arms] = v
            u[columns] = ri - np.einsum("gmn,gm->gn", J, v)
        w = self._factor.solve(V, transpose=True).ravel()
        return u, w
