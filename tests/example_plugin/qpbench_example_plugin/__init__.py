"""The null-space method for ``minimise 1/2 x'Px + q'x  s.t.  A x = b``, as a qpbench backend.

With ``A = U S V'`` (SVD), a particular solution ``x_p = V_r S_r^{-1} U_r' b`` and a basis ``Z``
of the null space of ``A`` (the last ``n - r`` columns of ``V``), every feasible ``x`` is
``x_p + Z w``, and the optimum has ``(Z'PZ) w = -Z'(q + P x_p)``. The equality duals solve
``A' y = -(P x + q)`` in the least-squares sense.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp

from qpbench.backends import Backend, Capabilities, Solution


def _dense(M):
    return M.toarray() if sp.issparse(M) else np.asarray(M, dtype=float)


class NullSpaceBackend(Backend):
    """``example-nullspace``: the null-space method (dense SVD).

    Settings: ``rank_tolerance`` (relative to the largest singular value, default 1e-10).
    """

    name = "example-nullspace"
    capabilities = Capabilities(inequalities=False)
    DEFAULTS = {"rank_tolerance": 1e-10}

    def prepare(self, qp):
        return _dense(qp.P), None if qp.A is None else _dense(qp.A)

    def solve(self, qp, prepared=None):
        if qp.has_inequalities:
            return Solution(None, "failed", reason="example-nullspace handles equality constraints only")
        P, A = prepared if prepared is not None else self.prepare(qp)
        if A is None:
            return Solution(la.solve(P, -qp.q, assume_a="pos"))
        U, s, Vt = la.svd(A)
        rank = int(np.sum(s > self.settings["rank_tolerance"] * s[0]))
        if rank < A.shape[0]:
            residual = U[:, rank:].T @ qp.b
            if np.linalg.norm(residual) > 1e-9 * max(1.0, np.linalg.norm(qp.b)):
                return Solution(None, "failed", reason="the equality constraints are inconsistent")
        x_p = Vt[:rank].T @ ((U[:, :rank].T @ qp.b) / s[:rank])
        Z = Vt[rank:].T
        w = la.solve(Z.T @ P @ Z, -Z.T @ (qp.q + P @ x_p), assume_a="pos") if Z.shape[1] else np.zeros(0)
        x = x_p + Z @ w
        y = np.linalg.lstsq(A.T, -(P @ x + qp.q), rcond=None)[0]
        return Solution(x, y_eq=y)
