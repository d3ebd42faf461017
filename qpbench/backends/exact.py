"""The exact reference: the KKT system of an equality-constrained QP, solved directly.

For ``minimise 1/2 x'Px + q'x  s.t.  A x = b`` with ``P`` positive definite, the KKT conditions
``P x + q + A' y = 0``, ``A x = b`` (docs/scheme.md, "The equilibrium": ``Gamma zeta = Upsilon``) give

    y = -(A P^{-1} A')^{-1} (b + A P^{-1} q),     x = -P^{-1} (q + A' y).

For scheme (10), ``P = I``, which is ``x* = -c + A'(A A')^{-1}(b + A c)``.

Two independent variants:

- :class:`ExactCholesky` (``exact``): Cholesky of ``P`` (a division when ``P`` is diagonal, as
  in scheme (10): then the whole solve is one compiled function, :func:`diagonal_schur_solve`),
  then Cholesky of the Schur complement ``S = A P^{-1} A'`` (positive definite when ``A`` has
  full row rank, Assumption 1).
- :class:`ExactLU` (``exact-lu``): a dense LU factorisation with partial pivoting of the whole
  KKT matrix ``[[P, A'], [A, 0]]``.

Both densify the matrices: they are the reference, sized for the paper's teams (tens to a few
hundred joints).
"""

from __future__ import annotations

import warnings

import numpy as np
import scipy
import scipy.linalg as la
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.linalg import lapack

from qpbench.backends._cholesky import substitute
from qpbench.backends.base import FAILED, Backend, Capabilities, Solution
from qpbench.core._jit import compiler_version, kernel, read_only
from qpbench.core.kkt import kkt_matrix
from qpbench.core.qp import QPSnapshot, dense


class _ExactBase(Backend):
    capabilities = Capabilities(inequalities=False, warm_start=False, dynamic=False, structure=False)

    def version(self) -> str:
        return f"scipy {scipy.__version__}"

    @classmethod
    def iteration_budget(cls, n: int, settings) -> dict:
        """A direct (KKT) solve has no iterations to cap: it runs under any budget as it is."""
        return {}

    def prepare(self, qp: QPSnapshot):
        """``P`` and ``A`` as dense arrays (the conversion, timed apart)."""
        return dense(qp.P), dense(qp.A)

    def solve(self, qp: QPSnapshot, prepared=None) -> Solution:
        if qp.has_inequalities:
            return Solution(
                None,
                FAILED,
                reason=f"{self.name} solves equality-constrained QPs only; this QP has inequalities or bounds",
            )
        P, A = prepared if prepared is not None else self.prepare(qp)
        if A is None:
            c, lower = la.cho_factor(P)
            return Solution(-la.cho_solve((c, lower), qp.q))
        return self._solve_kkt(P, qp.q, A, qp.b)

    def _solve_kkt(self, P, q, A, b) -> Solution:
        raise NotImplementedError


class ExactCholesky(_ExactBase):
    """Schur complement with two Cholesky factorisations (the ``exact`` backend)."""

    name = "exact"
    densifies = True

    def version(self) -> str:
        return f"scipy {scipy.__version__}, {compiler_version()}"

    def _solve_kkt(self, P, q, A, b) -> Solution:
        if P.flags.c_contiguous and A.flags.c_contiguous:
            x, y = np.empty(P.shape[0]), np.empty(A.shape[0])
            try:
                # (the inputs read-only, as a frozen snapshot's are: one compilation for every caller)
                outcome = diagonal_schur_solve(read_only(P), read_only(A), read_only(q), read_only(b), x, y)
            except np.linalg.LinAlgError:  # numpy's Cholesky, compiled: S not positive definite
                return _rank_deficient()
            if outcome == SCHUR_SOLVED:
                return Solution(x, y_eq=y)
            if outcome == SCHUR_NOT_POSITIVE:
                return Solution(None, FAILED, reason="P is not positive definite")
            if outcome == SCHUR_RANK_DEFICIENT:
                return _rank_deficient()
        # A P that is not diagonal: LAPACK's potrf/potrs directly (scipy.linalg.cho_factor and
        # cho_solve check and copy their arguments, which costs more than the factorisations at
        # the paper's sizes).
        factor_P, info = lapack.dpotrf(P, lower=1, clean=0)
        if info != 0:
            return Solution(None, FAILED, reason="P is not positive definite")
        Pinv_At, _ = lapack.dpotrs(factor_P, A.T, lower=1)
        Pinv_q, _ = lapack.dpotrs(factor_P, q, lower=1)
        S = A @ Pinv_At
        factor_S, info = lapack.dpotrf(S, lower=1, clean=0)
        if info != 0:
            return _rank_deficient()
        pivots = np.abs(np.diag(factor_S))
        if pivots.min() <= PIVOT_RATIO * pivots.max():
            return _rank_deficient()
        y, _ = lapack.dpotrs(factor_S, b + A @ Pinv_q, lower=1)
        y = -y
        x = -(Pinv_q + Pinv_At @ y)
        return Solution(x, y_eq=y)


def _rank_deficient() -> Solution:
    return Solution(
        None,
        FAILED,
        reason="the Schur complement A P^-1 A' is not positive definite: A is rank "
        "deficient (a singular Jacobian, against Assumption 1)",
    )


#: cond(S) ~ (max pivot / min pivot)^2 for the Cholesky factor of the Schur complement; past 1e14
#: the equalities are dependent to working precision and the solve would return an answer that
#: does not satisfy them, so a pivot ratio below this is reported as rank deficiency.
PIVOT_RATIO = 1e-7

#: The outcomes of :func:`diagonal_schur_solve` (its return codes).
SCHUR_SOLVED, SCHUR_NOT_DIAGONAL, SCHUR_NOT_POSITIVE, SCHUR_RANK_DEFICIENT = 0, 1, 2, 3


@kernel
def diagonal_schur_solve(P, A, q, b, x, y):  # pragma: no cover
    """The module docstring's formulas for a diagonal ``P = D``, into ``x`` and ``y``:
    ``S = A D^{-1} A'`` (a BLAS product), ``S = L L'`` (numpy's Cholesky, LAPACK), then
    ``L L' y = -(b + A D^{-1} q)`` by two triangular substitutions (:func:`substitute`) and
    ``x = -D^{-1}(q + A'y)``.
    Returns ``SCHUR_SOLVED``, ``SCHUR_NOT_DIAGONAL`` (``P`` has an off-diagonal entry: nothing written),
    ``SCHUR_NOT_POSITIVE`` (a diagonal entry is not positive) or ``SCHUR_RANK_DEFICIENT`` (a pivot of
    ``L`` below :data:`PIVOT_RATIO` times the largest); a Schur complement that is not positive
    definite raises ``LinAlgError`` from the Cholesky."""
    n, k = P.shape[0], A.shape[0]
    off_diagonal = 0.0  # sum of |P_ij|, i != j (branch-free loops over each side of the diagonal)
    for i in range(n):
        for j in range(i):
            off_diagonal += abs(P[i, j])
        for j in range(i + 1, n):
            off_diagonal += abs(P[i, j])
    if off_diagonal != 0.0:
        return SCHUR_NOT_DIAGONAL
    d = np.empty(n)
    for i in range(n):
        d[i] = P[i, i]
    for i in range(n):
        if not d[i] > 0.0:
            return SCHUR_NOT_POSITIVE
    scaled = np.empty((k, n))  # A D^{-1}
    for r in range(k):
        for j in range(n):
            scaled[r, j] = A[r, j] / d[j]
    L = np.linalg.cholesky(scaled @ A.T)
    largest, smallest = 0.0, np.inf
    for r in range(k):
        pivot = abs(L[r, r])
        largest, smallest = max(largest, pivot), min(smallest, pivot)
    if not smallest > PIVOT_RATIO * largest:
        return SCHUR_RANK_DEFICIENT
    for r in range(k):  # y = -(L L')^{-1} (b + A D^{-1} q)
        acc = b[r]
        for j in range(n):
            acc += scaled[r, j] * q[j]
        y[r] = -acc
    substitute(L, y)
    for j in range(n):
        acc = q[j]
        for r in range(k):
            acc += A[r, j] * y[r]
        x[j] = -acc / d[j]
    return SCHUR_SOLVED


class ExactLU(_ExactBase):
    """Dense LU of the full KKT matrix (the ``exact-lu`` backend), independent of the Schur route."""

    name = "exact-lu"
    densifies = True

    def _solve_kkt(self, P, q, A, b) -> Solution:
        n = P.shape[0]
        K = kkt_matrix(P, A)
        rhs = np.concatenate([-q, b])
        with warnings.catch_warnings():  # a singular K is reported below, not warned about
            warnings.simplefilter("ignore", la.LinAlgWarning)
            lu, piv = la.lu_factor(K, check_finite=False)
        diagonal = np.abs(np.diag(lu))
        if diagonal.min() <= 1e-13 * max(diagonal.max(), 1.0):
            return Solution(None, FAILED, reason="the KKT matrix is singular (A is rank deficient)")
        z = la.lu_solve((lu, piv), rhs, check_finite=False)
        return Solution(z[:n], y_eq=z[n:])


class ExactSparseLU(_ExactBase):
    """A general sparse LU (SuperLU, ``scipy.sparse.linalg.splu``) of the KKT matrix
    ``[[P, A'], [A, 0]]`` (the ``exact-sparse`` backend): the exact solution without forming a
    dense matrix, for large teams; it exploits sparsity but not the scheme's structure."""

    name = "exact-sparse"

    def prepare(self, qp: QPSnapshot):
        """The sparse KKT matrix (CSC)."""
        if qp.A is None:
            return sp.csc_matrix(qp.P), None
        K = sp.bmat([[sp.csc_matrix(qp.P), sp.csc_matrix(qp.A).T], [sp.csc_matrix(qp.A), None]], format="csc")
        return K, True

    def solve(self, qp: QPSnapshot, prepared=None) -> Solution:

        if qp.has_inequalities:
            return Solution(
                None,
                FAILED,
                reason=f"{self.name} solves equality-constrained QPs only; this QP has inequalities or bounds",
            )
        K, constrained = prepared if prepared is not None else self.prepare(qp)
        rhs = -qp.q if not constrained else np.concatenate([-qp.q, qp.b])
        try:
            z = spla.splu(K).solve(rhs)
        except RuntimeError as exc:  # SuperLU reports an exactly singular factor this way
            return Solution(None, FAILED, reason=f"the KKT matrix is singular (A is rank deficient): {exc}")
        if not np.all(np.isfinite(z)):
            return Solution(None, FAILED, reason="the KKT matrix is singular (A is rank deficient)")
        n = qp.n
        return Solution(z[:n], y_eq=z[n:] if constrained else None)
