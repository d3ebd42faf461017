"""The exact reference: the KKT system of an equality-constrained QP, solved directly.

For ``minimise 1/2 x'Px + q'x  s.t.  A x = b`` with ``P`` positive definite, the KKT conditions
``P x + q + A' y = 0``, ``A x = b`` (SCHEME.md, "The equilibrium": ``Gamma zeta = Upsilon``) give

    y = -(A P^{-1} A')^{-1} (b + A P^{-1} q),     x = -P^{-1} (q + A' y).

For scheme (10), ``P = I``, which is ``x* = -c + A'(A A')^{-1}(b + A c)``.

Two independent variants:

- :class:`ExactCholesky` (``exact``): Cholesky of ``P`` (a division when ``P`` is diagonal, as
  in scheme (10)), then Cholesky of the Schur complement ``S = A P^{-1} A'`` (positive definite
  when ``A`` has full row rank, Assumption 1).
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
from scipy.linalg import lapack

from ..kkt import kkt_matrix
from ..qp import QPSnapshot, dense
from .base import FAILED, Backend, Capabilities, Solution


class _ExactBase(Backend):
    capabilities = Capabilities(inequalities=False, warm_start=False, dynamic=False, structure=False)

    def version(self) -> str:
        return f"scipy {scipy.__version__}"

    def prepare(self, qp: QPSnapshot):
        """Dense copies of ``P`` and ``A`` (the conversion, timed apart)."""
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

    def _solve_kkt(self, P, q, A, b) -> Solution:
        # LAPACK's potrf/potrs directly (scipy.linalg.cho_factor/cho_solve check and copy their
        # arguments, which costs more than the factorisations at the paper's sizes).
        d = np.diagonal(P)
        if np.count_nonzero(P) == np.count_nonzero(d):  # P diagonal (scheme (10): P = I)
            if not np.all(d > 0):
                return Solution(None, FAILED, reason="P is not positive definite")
            Pinv_At = A.T / d[:, None]
            Pinv_q = q / d
        else:
            factor_P, info = lapack.dpotrf(P, lower=1, clean=0)
            if info != 0:
                return Solution(None, FAILED, reason="P is not positive definite")
            Pinv_At, _ = lapack.dpotrs(factor_P, A.T, lower=1)
            Pinv_q, _ = lapack.dpotrs(factor_P, q, lower=1)
        S = A @ Pinv_At
        rank_deficient = Solution(
            None,
            FAILED,
            reason="the Schur complement A P^-1 A' is not positive definite: A is rank "
            "deficient (a singular Jacobian, against Assumption 1)",
        )
        factor_S, info = lapack.dpotrf(S, lower=1, clean=0)
        if info != 0:
            return rank_deficient
        pivots = np.abs(np.diag(factor_S))
        # cond(S) ~ (max pivot / min pivot)^2; past 1e14 the equalities are dependent to working
        # precision and the solve would return an answer that does not satisfy them.
        if pivots.min() <= 1e-7 * pivots.max():
            return rank_deficient
        y, _ = lapack.dpotrs(factor_S, b + A @ Pinv_q, lower=1)
        y = -y
        x = -(Pinv_q + Pinv_At @ y)
        return Solution(x, y_eq=y)


class ExactLU(_ExactBase):
    """Dense LU of the full KKT matrix (the ``exact-lu`` backend), independent of the Schur route."""

    name = "exact-lu"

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
        import scipy.sparse.linalg as spla

        if qp.has_inequalities:
            return Solution(None, FAILED, reason=f"{self.name} solves equality-constrained QPs only; this QP has "
                            "inequalities or bounds")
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
