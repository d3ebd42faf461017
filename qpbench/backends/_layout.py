"""Shared conversions from a :class:`~qpbench.core.qp.QPSnapshot` to the layouts solvers take.

- :class:`FixedPattern` keeps one CSC sparsity pattern for a matrix that changes value every
  step, so that solvers whose setup is symbolic (OSQP, Clarabel, sparse ProxQP) can be updated
  with the new nonzero values instead of being set up again.
- :func:`stacked_rows` stacks equalities, inequalities and bounds into ``l <= C x <= u`` (OSQP's
  form), and :func:`split_duals` splits the stacked duals back.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from qpbench.core.qp import QPSnapshot


def structural_pattern(qp: QPSnapshot) -> sp.csc_matrix | None:
    """The pattern of ``A = ((L+V) kron I_m) blkdiag(J_i)`` from the snapshot's structure (None
    without one): block ``(i, k)`` is dense where ``(L+V)_ik != 0``, whatever the values of ``J_k``."""
    return None if qp.structure is None else qp.structure.pattern()


class FixedPattern:
    """A fixed CSC pattern and the extraction of a matrix's values on it.

    Args:
        pattern: a CSC matrix whose stored entries define the pattern (values ignored).
    """

    def __init__(self, pattern: sp.csc_matrix) -> None:
        pattern = sp.csc_matrix(pattern, copy=True)
        pattern.sort_indices()
        self.shape = pattern.shape
        self.indptr = pattern.indptr.copy()
        self.indices = pattern.indices.copy()
        self.cols = np.repeat(np.arange(self.shape[1]), np.diff(self.indptr))
        self.rows = self.indices
        # Column-major linear positions, ascending (CSC with sorted indices): membership by
        # binary search, with no dense mask of the matrix's shape.
        self._keys = self.cols.astype(np.int64) * self.shape[0] + self.rows

    @classmethod
    def of(cls, M, structural: sp.csc_matrix | None = None) -> FixedPattern:
        """The pattern of ``M``'s nonzeros, united with ``structural`` when given."""
        base = sp.csc_matrix(M) if sp.issparse(M) else sp.csc_matrix(np.asarray(M) != 0, dtype=float)
        base = sp.csc_matrix((np.ones(base.nnz), base.indices, base.indptr), shape=base.shape)
        if structural is not None:
            base = base + structural
        base.data[:] = 1.0
        return cls(base)

    def covers(self, M) -> bool:
        """True when every nonzero of ``M`` lies on the pattern."""
        if M.shape != self.shape:
            return False
        if sp.issparse(M):
            csc = sp.csc_matrix(M)
            if (
                csc.has_sorted_indices
                and np.array_equal(csc.indptr, self.indptr)
                and np.array_equal(csc.indices, self.indices)
            ):
                return True
            coo = csc.tocoo()
            nz = coo.data != 0
            keys = coo.col[nz].astype(np.int64) * self.shape[0] + coo.row[nz]
        else:
            rows, cols = np.nonzero(np.asarray(M).T)[::-1]  # column-major order
            keys = cols.astype(np.int64) * self.shape[0] + rows
        if keys.size == 0:
            return True
        if self._keys.size == 0:
            return False
        found = np.searchsorted(self._keys, keys)
        return bool(np.all(self._keys[np.minimum(found, self._keys.size - 1)] == keys))

    def values(self, M) -> np.ndarray:
        """``M``'s entries at the pattern's positions, in CSC order (a new, writable array)."""
        if sp.issparse(M):
            csc = sp.csc_matrix(M)
            if (
                csc.nnz == len(self.indices)
                and np.array_equal(csc.indptr, self.indptr)
                and np.array_equal(csc.indices, self.indices)
            ):
                return np.array(csc.data, dtype=float)  # a copy: the snapshot's data are read-only
            return np.asarray(csc.tocsr()[self.rows, self.cols], dtype=float).ravel()
        return np.asarray(M, dtype=float)[self.rows, self.cols]

    def matrix(self, M) -> sp.csc_matrix:
        """``M`` as a CSC matrix on this pattern (explicit zeros kept)."""
        return sp.csc_matrix((self.values(M), self.indices.copy(), self.indptr.copy()), shape=self.shape)


def equality_pattern(qp: QPSnapshot, C: sp.csc_matrix) -> FixedPattern:
    """A fixed pattern for the stacked ``C = [A; ...]`` (equalities first): the nonzeros of this
    ``C`` united with the structural pattern of ``A`` when the snapshot carries one, so that
    later steps whose Jacobians have other (numerical) zeros still fit."""
    structural = structural_pattern(qp) if qp.A is not None else None  # (no A: a soft limited step)
    if structural is not None:
        rest = sp.csc_matrix((C.shape[0] - structural.shape[0], C.shape[1]))
        structural = sp.vstack([structural, rest], format="csc")
    return FixedPattern.of(C, structural)


def upper_triangle(M) -> sp.csc_matrix:
    """The upper triangle of a symmetric matrix as CSC (OSQP and Clarabel take ``triu(P)``)."""
    return sp.triu(sp.csc_matrix(M), format="csc")


def stacked_rows(qp: QPSnapshot):
    """``C = [A; G; I]`` with ``l = [b; -inf; lb]``, ``u = [b; h; ub]`` (rows absent when empty).

    Returns ``(C, l, u)``; for an equality-only QP ``C`` is ``A`` itself (dense or sparse, not
    copied), else a sparse CSC stack.
    """
    if qp.G is None and qp.lb is None and qp.ub is None and qp.A is not None:
        return qp.A, qp.b, qp.b
    blocks, lower, upper = [], [], []
    if qp.A is not None:
        blocks.append(sp.csc_matrix(qp.A))
        lower.append(qp.b)
        upper.append(qp.b)
    if qp.G is not None:
        blocks.append(sp.csc_matrix(qp.G))
        lower.append(np.full(qp.G.shape[0], -np.inf))
        upper.append(qp.h)
    if qp.lb is not None or qp.ub is not None:
        blocks.append(sp.eye(qp.n, format="csc"))
        lower.append(qp.lb if qp.lb is not None else np.full(qp.n, -np.inf))
        upper.append(qp.ub if qp.ub is not None else np.full(qp.n, np.inf))
    if not blocks:
        return sp.csc_matrix((0, qp.n)), np.zeros(0), np.zeros(0)
    return sp.vstack(blocks, format="csc"), np.concatenate(lower), np.concatenate(upper)


def split_duals(qp: QPSnapshot, y: np.ndarray):
    """Split stacked duals ``[y_eq; y_ineq; y_box]`` (any of them None when absent)."""
    k = 0
    y_eq = y_ineq = y_box = None
    if qp.A is not None:
        y_eq, k = y[: qp.n_eq], qp.n_eq
    if qp.G is not None:
        y_ineq, k = y[k : k + qp.n_ineq], k + qp.n_ineq
    if qp.lb is not None or qp.ub is not None:
        y_box = y[k : k + qp.n]
    return y_eq, y_ineq, y_box
