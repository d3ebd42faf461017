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


def declared_fixed(qp: QPSnapshot) -> bool:
    """True when the snapshot's builder declares its run's sparsity patterns fixed
    (:attr:`qpbench.core.structure.SchemeStructure.fixed_pattern`): a backend then maps each
    step's values through index arrays computed once and checks no pattern per step."""
    return qp.structure is not None and bool(getattr(qp.structure, "fixed_pattern", False))


def _diagonal(M) -> bool:
    """Whether the square matrix ``M`` has no nonzero off its diagonal."""
    if sp.issparse(M):
        coo = sp.coo_matrix(M)
        return bool(np.all((coo.row == coo.col) | (coo.data == 0)))
    M = np.asarray(M)
    return bool(np.count_nonzero(M) == np.count_nonzero(np.diagonal(M)))


def _block_pattern(qp: QPSnapshot, name: str) -> FixedPattern | None:
    """The fixed pattern of the snapshot's matrix ``name`` (``"P"``, ``"A"`` or ``"G"``): its
    nonzeros united with the structural pattern the snapshot's structure gives (None: absent)."""
    M = getattr(qp, name)
    if M is None:
        return None
    st = qp.structure
    structural = None
    if st is not None:
        if name == "A":
            structural = st.pattern()
        elif name == "P" and not _diagonal(M):  # (a diagonal P, the hard task's I, keeps its own pattern)
            structural = st.cost_pattern() + sp.eye(qp.n, format="csc")
        elif name == "G" and hasattr(st, "row_pattern"):
            structural = st.row_pattern()
    if structural is not None and structural.shape != M.shape:
        structural = None  # a structure that does not describe this matrix (a hand-made snapshot)
    return FixedPattern.of(M, structural)


class BlockValues:
    """One matrix's values on its fixed pattern, step after step, into a buffer kept for the run.

    ``values(M)`` is ``M``'s entries at the pattern's positions (CSC order): for a dense ``M``
    one gather through the flat indices computed once; for a sparse ``M`` stored on exactly the
    pattern (the builder's case), its ``data``. With ``trusted`` (the builder declared the
    pattern fixed, :func:`declared_fixed`) nothing is checked; otherwise :meth:`fits` says
    whether ``M`` lies on the pattern (the caller sets up again when it does not).
    """

    def __init__(self, pattern: FixedPattern, trusted: bool) -> None:
        self.pattern = pattern
        self.trusted = trusted
        self.nnz = int(pattern.indices.size)
        self.flat = (pattern.rows.astype(np.int64) * pattern.shape[1] + pattern.cols).astype(np.intp)

    @classmethod
    def of(cls, qp: QPSnapshot, name: str) -> BlockValues | None:
        """The values of the snapshot's matrix ``name`` (``"P"``, ``"A"``, ``"G"``) on its fixed
        pattern (:func:`_block_pattern`), trusted when the builder declares it (None: absent)."""
        pattern = _block_pattern(qp, name)
        return None if pattern is None else cls(pattern, declared_fixed(qp))

    def fits(self, M) -> bool:
        """Whether ``M`` lies on the pattern (True without a check when trusted)."""
        return self.trusted or self.pattern.covers(M)

    def values(self, M) -> np.ndarray:
        """``M``'s values on the pattern (CSC order; a view of ``M``'s data for a sparse ``M`` on
        exactly the pattern, a new array otherwise; read-only input is never written)."""
        if type(M) is np.ndarray:
            if M.flags.c_contiguous:
                return M.reshape(-1).take(self.flat)
            return np.asarray(M, dtype=float)[self.pattern.rows, self.pattern.cols]
        if sp.issparse(M) and M.format == "csc" and M.nnz == self.nnz and M.has_sorted_indices:
            if self.trusted or (
                np.array_equal(M.indptr, self.pattern.indptr) and np.array_equal(M.indices, self.pattern.indices)
            ):
                return M.data
        return self.pattern.values(M)


class UpperValues:
    """The values of ``triu(P)`` of a symmetric ``P``, step after step, on the upper triangle of
    ``P``'s fixed pattern (what OSQP, QPALM and PIQP's sparse solver read): the entries of the full
    pattern (:class:`BlockValues`) at the positions ``row <= column``, selected by an index array
    computed once, so that no triangle is cut per step."""

    def __init__(self, qp: QPSnapshot) -> None:
        self.full = BlockValues.of(qp, "P")
        keep = self.full.pattern.rows <= self.full.pattern.cols
        self.keep = np.flatnonzero(keep).astype(np.intp)
        self._flat_upper = self.full.flat[self.keep]
        full = self.full.pattern
        upper = sp.csc_matrix((np.ones(full.indices.size), full.indices, full.indptr), shape=full.shape)
        self.pattern = FixedPattern(sp.triu(upper, format="csc"))
        self.trusted = self.full.trusted

    def fits(self, P) -> bool:
        return self.full.fits(P)

    def values(self, P) -> np.ndarray:
        """``triu(P)``'s values in the CSC order of :attr:`pattern` (a new array)."""
        if type(P) is np.ndarray and P.flags.c_contiguous:
            return P.reshape(-1).take(self._flat_upper)
        return self.full.values(P).take(self.keep)

    def matrix(self, P) -> sp.csc_matrix:
        """``triu(P)`` as a CSC matrix on :attr:`pattern` (its own arrays)."""
        return sp.csc_matrix(
            (self.values(P), self.pattern.indices.copy(), self.pattern.indptr.copy()), shape=self.pattern.shape
        )


class StackedRows:
    """``C = [A; G; I]`` (each block present when the snapshot has it: equalities, inequality
    rows, bounds) on one fixed CSC pattern for the run, with ``l = [b; -inf; lb]`` and
    ``u = [b; h; ub]``: the form of OSQP and QPALM, ``l <= C x <= u``; or, with
    ``bounds = "split"``, ``C = [A; G; I_u; -I_l]`` with the rows of the finite upper and lower
    bounds only and the right-hand side ``[b; h; ub_u; -lb_l]`` (Clarabel's conic form).

    The pattern is that of each block (:func:`_block_pattern`) stacked; ``perm`` maps the
    concatenated block values ``[A values; G values; bound rows' +-1]`` (each block in its own
    CSC order) to ``C``'s CSC order, computed once, so that each step's ``C`` values are one
    gather (:meth:`values`), written into a buffer of the run.

    Args:
        qp: the run's first snapshot.
        bounds: ``"rows"`` (the bounds as the rows ``I``), ``"split"`` (as ``I_u`` and ``-I_l``)
            or ``"none"`` (the solver takes them apart).
        infinity: the magnitude the solver reads as infinite (``inf`` bounds are clipped to it).
        include: the matrices stacked above the bounds (``("G",)``: the inequalities alone, for
            a solver that takes the equalities apart).
    """

    def __init__(
        self, qp: QPSnapshot, bounds: str = "rows", infinity: float = np.inf, include: tuple[str, ...] = ("A", "G")
    ) -> None:
        if bounds not in ("rows", "split", "none"):
            raise ValueError(f"bounds must be rows, split or none, got {bounds!r}")
        self.trusted = declared_fixed(qp)
        self.mode = bounds
        self.box = qp.lb is not None or qp.ub is not None
        self.n, self.n_eq, self.n_ineq = qp.n, qp.n_eq if "A" in include else 0, qp.n_ineq
        self.infinity = float(infinity)
        self.blocks: list[tuple[str, BlockValues]] = []
        labelled = []
        offset = 0
        for name in include:
            block = BlockValues.of(qp, name)
            if block is None:
                continue
            pattern = block.pattern
            self.blocks.append((name, block))
            labelled.append(
                sp.csc_matrix(
                    (np.arange(offset, offset + block.nnz, dtype=float) + 1.0, pattern.indices, pattern.indptr),
                    shape=pattern.shape,
                )
            )
            offset += block.nnz
        self.values_of_blocks = offset
        constants = []
        self.upper_rows = self.lower_rows = np.zeros(0, dtype=np.intp)
        if self.box and bounds == "rows":
            pieces = [(np.arange(qp.n), 1.0)]
        elif self.box and bounds == "split":
            self.upper_rows = np.flatnonzero(np.isfinite(qp.ub)) if qp.ub is not None else self.upper_rows
            self.lower_rows = np.flatnonzero(np.isfinite(qp.lb)) if qp.lb is not None else self.lower_rows
            pieces = [(self.upper_rows, 1.0), (self.lower_rows, -1.0)]
        else:
            pieces = []
        for columns, sign in pieces:
            k = columns.size
            labels = np.arange(offset, offset + k, dtype=float) + 1.0
            labelled.append(sp.csc_matrix((labels, (np.arange(k), columns)), shape=(k, qp.n)))
            constants.append(np.full(k, sign))
            offset += k
        stacked = sp.vstack(labelled, format="csc") if labelled else sp.csc_matrix((0, qp.n))
        stacked.sort_indices()
        self.perm = (stacked.data.astype(np.int64) - 1).astype(np.intp)
        self.pattern = FixedPattern(stacked)
        self.m = stacked.shape[0]
        self._concat = np.empty(offset)
        self._concat[self.values_of_blocks :] = np.concatenate(constants) if constants else np.zeros(0)
        self._values = np.empty(self.perm.size)
        # one block in its own CSC order (an equality-only C = A): its values are C's, one gather
        self._single = (
            self.blocks[0][1]
            if len(self.blocks) == 1
            and offset == self.perm.size
            and np.array_equal(self.perm, np.arange(self.perm.size))
            else None
        )
        self._lower = np.empty(self.m)
        self._upper = np.empty(self.m)
        if self.n_ineq:
            self._lower[self.n_eq : self.n_eq + self.n_ineq] = -self.infinity
        self._key = self._shape_key(qp)

    def _shape_key(self, qp: QPSnapshot) -> tuple:
        A, G = qp.A, qp.G
        return (
            qp.q.shape,
            None if A is None else A.shape,
            None if G is None else G.shape,
            qp.lb is None,
            qp.ub is None,
        )

    def fits(self, qp: QPSnapshot) -> bool:
        """Whether ``qp``'s blocks lie on the run's pattern, with the same rows (True without a
        pattern check when trusted; with split bounds, the same finite bounds, which a builder that
        declares its patterns fixed declares too)."""
        if self._shape_key(qp) != self._key:
            return False
        if self.mode == "split" and self.box and not self.trusted:
            for bound, rows in ((qp.ub, self.upper_rows), (qp.lb, self.lower_rows)):
                if bound is not None and np.count_nonzero(np.isfinite(bound)) != rows.size:
                    return False
                if bound is not None and rows.size and not np.all(np.isfinite(bound[rows])):
                    return False
        if self.trusted:
            return True
        return all(block.fits(getattr(qp, name)) for name, block in self.blocks)

    def matrix(self) -> sp.csc_matrix:
        """The last :meth:`values` as a CSC matrix on the pattern (a new matrix, its own arrays)."""
        return sp.csc_matrix(
            (self._values.copy(), self.pattern.indices.copy(), self.pattern.indptr.copy()), shape=self.pattern.shape
        )

    @property
    def last_values(self) -> np.ndarray:
        """The values the last :meth:`values` call gave (the run's buffer, not a copy): what a
        solver's matrix update passes again when only another block (``P``) changed."""
        return self._values

    def values(self, qp: QPSnapshot) -> np.ndarray:
        """``C``'s values at this step in its CSC order (the run's buffer, overwritten each step)."""
        single = self._single
        if single is not None:
            M = getattr(qp, self.blocks[0][0])
            if type(M) is np.ndarray and M.flags.c_contiguous:
                return M.reshape(-1).take(single.flat, out=self._values)
        offset = 0
        concat = self._concat
        for name, block in self.blocks:
            concat[offset : offset + block.nnz] = block.values(getattr(qp, name))
            offset += block.nnz
        return concat.take(self.perm, out=self._values)

    def bounds(self, qp: QPSnapshot) -> tuple[np.ndarray, np.ndarray]:
        """``(l, u)`` at this step (the run's buffers), infinite entries clipped to ``infinity``
        (for ``bounds = "split"``, ``u`` is the conic right-hand side and ``l`` is not used)."""
        lower, upper, k = self._lower, self._upper, self.n_eq
        if k:
            lower[:k] = qp.b
            upper[:k] = qp.b
        if self.n_ineq:
            upper[k : k + self.n_ineq] = qp.h
        if not self.box or self.mode == "none":
            return lower, upper
        k += self.n_ineq
        big = self.infinity
        if self.mode == "split":
            u = self.upper_rows.size
            if u:
                upper[k : k + u] = qp.ub[self.upper_rows]
            if self.lower_rows.size:
                np.negative(qp.lb[self.lower_rows], out=upper[k + u :])
            return lower, upper
        if qp.lb is not None:
            np.maximum(qp.lb, -big, out=lower[k:])
        else:
            lower[k:] = -big
        if qp.ub is not None:
            np.minimum(qp.ub, big, out=upper[k:])
        else:
            upper[k:] = big
        return lower, upper
