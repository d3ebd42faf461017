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
   reshaped to ``s x m`` (``M^{-1} = (L + V)^{-1} kron I_m``); it is factorised once per run
   (:class:`ConsensusFactor`: the inverse for small teams, a banded Cholesky for large ones);
2. per arm ``i``: ``u_i = [(L+V)^{-1} B]_i + J_i c_i`` and ``v_i = (J_i J_i')^{-1} u_i``, an
   ``m x m`` solve (all arms at once, :class:`SPDBlocks`);
3. ``x*_i = -c_i + J_i' v_i``.

The equality duals (qpsolvers' sign, ``x + c + A'y = 0``) are ``y = -M'^{-1} v``: one more solve
with ``(L + V)'``. :meth:`ExactStructured.solve_kkt` does the same for any right-hand side of
``Gamma``, which the neural-dynamics solvers use for their ``Gamma^{-1}`` at every step. Every
step is a batched numpy operation over the arms with the same joint count; the cost grows
linearly with the number of arms for a sparse graph.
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

    Small teams: the explicit inverse (LAPACK ``getrf``, ``getri`` once; a product per solve).
    Large teams: ``L + V`` is symmetric positive definite (a connected, pinned graph), so it is
    reordered by reverse Cuthill-McKee to a small bandwidth and factorised by a banded Cholesky: a
    solve then costs ``O(s * bandwidth)``, for a grid ``O(s^1.5)`` at worst and far less in
    practice; a general sparse LU is the fallback for an unsymmetric or wide-band matrix.
    """

    def __init__(self, consensus: np.ndarray) -> None:
        self._source = consensus
        self.matrix = np.array(consensus, dtype=float)
        s = self.matrix.shape[0]
        self.kind = "dense"
        if s <= DENSE_LIMIT:
            # The explicit inverse, from LAPACK's LU once per run: each solve is then one small
            # matrix product, cheaper than any solver call's overhead at this size; L + V is well
            # conditioned (a pinned Laplacian: cond grows like s^2 on a chain), so the product is
            # as accurate as a triangular solve to a few ulps times that.
            lu, piv, info = lapack.dgetrf(self.matrix)
            if info != 0:
                raise np.linalg.LinAlgError("L + V is singular")
            inverse, info = lapack.dgetri(lu, piv)
            self._inverse_dense = inverse
            self._inverse_dense_t = np.ascontiguousarray(inverse.T)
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
            return (self._inverse_dense_t if transpose else self._inverse_dense) @ rhs
        if self.kind == "banded-cholesky":  # symmetric: the transpose is the same matrix
            return cho_solve_banded((self._chol, False), rhs[self._perm], check_finite=False)[self._inverse]
        return self._splu.solve(rhs, trans="T" if transpose else "N")

    def matches(self, consensus: np.ndarray) -> bool:
        return consensus is self._source or np.array_equal(consensus, self.matrix)


#: from this many arms on, the 3 x 3 solves use the closed-form Cholesky below (numpy's batched
#: solve costs about 0.15 us per 3 x 3 system; the closed form about 0.03 us at 1000 arms, but
#: its thirty array operations cost more than one batched call for a few arms).
CLOSED_FORM_FROM = 32


class SPDBlocks:
    """Solves ``matrices[g] v[g] = rhs[g]`` for a stack of ``G`` symmetric positive definite
    ``m x m`` matrices (the ``J_i J_i'`` of one group of arms), the cheapest way for its size:

    - up to 96 unknowns in all: one LAPACK ``dposv`` on the block-diagonal matrix (a buffer whose
      off-diagonal blocks stay zero), one call instead of numpy's per-call overhead;
    - ``m = 3`` and at least :data:`CLOSED_FORM_FROM` blocks: the closed-form Cholesky of
      :func:`_cholesky3_solve`, thirty array operations whatever ``G``;
    - otherwise numpy's batched solve.

    Raises ``LinAlgError`` when a block is singular (the two Cholesky modes: not positive
    definite).
    """

    def __init__(self, count: int, m: int) -> None:
        self.count, self.m = count, m
        self.mode = "batched"
        if count * m <= 96:
            self.mode = "block-diagonal"
            size = count * m
            blocks = np.arange(count)[:, None, None] * m
            rows = blocks + np.arange(m)[None, :, None]
            cols = blocks + np.arange(m)[None, None, :]
            self._slots = (rows * size + cols).ravel()
            self._buffer = np.zeros((size, size))
        elif m == 3 and count >= CLOSED_FORM_FROM:
            self.mode = "closed-form"

    def solve(self, matrices: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        if self.mode == "block-diagonal":
            self._buffer.flat[self._slots] = matrices.ravel()
            _, v, info = lapack.dposv(self._buffer, rhs.ravel())
            if info != 0:
                raise np.linalg.LinAlgError("a J_i J_i' block is not positive definite")
            return v.reshape(self.count, self.m)
        if self.mode == "closed-form":
            return _cholesky3_solve(matrices, rhs)
        return np.linalg.solve(matrices, rhs[:, :, None])[:, :, 0]


def _cholesky3_solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a = L L'`` by the Cholesky recurrences written out for ``3 x 3`` (``L`` lower, rows
    ``l00; l10 l11; l20 l21 l22``), then ``L y = b`` and ``L' x = y``, for every matrix at once."""
    with np.errstate(invalid="ignore", divide="ignore"):
        l00 = np.sqrt(a[:, 0, 0])
        l10 = a[:, 0, 1] / l00
        l20 = a[:, 0, 2] / l00
        l11 = np.sqrt(a[:, 1, 1] - l10 * l10)
        l21 = (a[:, 1, 2] - l20 * l10) / l11
        l22 = np.sqrt(a[:, 2, 2] - l20 * l20 - l21 * l21)
        y0 = b[:, 0] / l00
        y1 = (b[:, 1] - l10 * y0) / l11
        y2 = (b[:, 2] - l20 * y0 - l21 * y1) / l22
        x = np.empty_like(b)
        x[:, 2] = y2 / l22
        x[:, 1] = (y1 - l21 * x[:, 2]) / l11
        x[:, 0] = (y0 - l10 * x[:, 1] - l20 * x[:, 2]) / l00
    if not (np.min(l00) > 0 and np.min(l11) > 0 and np.min(l22) > 0):  # also catches NaN
        raise np.linalg.LinAlgError("a 3 x 3 block is not positive definite")
    return x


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
        self._sizes = st.joints_per_arm
        sizes = np.array(self._sizes)
        offsets = np.concatenate([[0], np.cumsum(sizes)])
        self._groups = {n: (members, offsets[members][:, None] + np.arange(n)[None, :])
                        for n, (members, _) in st.groups.items()}
        self._blocks = {n: SPDBlocks(len(members), st.task_dim) for n, (members, _) in st.groups.items()}
        # One group holding every arm in order: the joint vector reshapes to (s, n) in place.
        self._uniform = len(st.groups) == 1 and np.array_equal(next(iter(st.groups.values()))[0],
                                                                np.arange(len(sizes)))

    def _ready_for(self, st) -> bool:
        """The factorisation and the arm groups fit this structure (same L + V, same arms)."""
        if self._factor is None or not self._factor.matches(st.consensus):
            return False
        return st.joints_per_arm is self._sizes or st.joints_per_arm == self._sizes

    _identity_P = None  # the last P found to be the identity (the builder shares one object)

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
        s = len(self._sizes)
        W = self._factor.solve(r2.reshape(s, m))  # M^{-1} r2 as (s, m)
        if self._uniform:
            ((n, (_, J)),) = st.groups.items()  # J: (s, m, n)
            R = r1.reshape(s, -1, 1)
            V = self._blocks[n].solve(J @ J.transpose(0, 2, 1), (J @ R)[:, :, 0] - W)
            u = r1 - (V[:, None, :] @ J).ravel()
        else:
            u = np.empty_like(r1)
            V = np.empty((s, m))
            for n, (members, columns) in self._groups.items():
                J = st.groups[n][1]  # (g, m, n)
                R = r1[columns][:, :, None]
                v = self._blocks[n].solve(J @ J.transpose(0, 2, 1), (J @ R)[:, :, 0] - W[members])
                V[members] = v
                u[columns] = R[:, :, 0] - (v[:, None, :] @ J)[:, 0]
        w = self._factor.solve(V, transpose=True).ravel()
        return u, w
