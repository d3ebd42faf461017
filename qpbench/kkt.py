"""The equilibrium of an equality-constrained QP (SCHEME.md, "The equilibrium").

For ``minimise 1/2 x'Px + q'x  s.t.  A x = b``::

    Gamma zeta = Upsilon,   Gamma = [[P, A'], [A, 0]],   zeta = [x; theta],   Upsilon = [-q; b]

(``theta`` the equality duals with qpsolvers' sign). The dynamic solvers integrate towards it,
the exact backends solve it, and the closed loop records the error ``Gamma zeta - Upsilon`` of
every solution.
"""

from __future__ import annotations

import math

import numpy as np

from .qp import Matrix, QPSnapshot, dense


def kkt_matrix(P: Matrix, A: Matrix | None) -> np.ndarray:
    """``Gamma = [[P, A'], [A, 0]]``, dense (``P`` alone when there is no ``A``)."""
    P = dense(P)
    if A is None:
        return P
    A = dense(A)
    n, p = P.shape[0], A.shape[0]
    K = np.zeros((n + p, n + p))
    K[:n, :n] = P
    K[:n, n:] = A.T
    K[n:, :n] = A
    return K


def kkt_rhs(qp: QPSnapshot) -> np.ndarray:
    """``Upsilon = [-q; b]``."""
    return -qp.q if qp.A is None else np.concatenate([-qp.q, qp.b])


def kkt_apply(qp: QPSnapshot, zeta: np.ndarray) -> np.ndarray:
    """``Gamma zeta = [P x + A' theta; A x]`` without forming ``Gamma``."""
    n = qp.n
    x = zeta[:n]
    if qp.A is None:
        return qp.P @ x
    return np.concatenate([qp.P @ x + qp.A.T @ zeta[n:], qp.A @ x])


def kkt_error(qp: QPSnapshot, zeta: np.ndarray, identity_P: bool = False) -> np.ndarray:
    """``e = Gamma zeta - Upsilon = [P x + A' theta + q; A x - b]`` in one pass (``P x = x`` when
    the caller knows ``P = I``)."""
    n = qp.n
    x = zeta[:n]
    Px = x if identity_P else qp.P @ x
    if qp.A is None:
        return Px + qp.q
    e = np.empty_like(zeta)
    e[:n] = Px + qp.A.T @ zeta[n:] + qp.q
    e[n:] = qp.A @ x - qp.b
    return e


def kkt_residual(qp: QPSnapshot, x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """The 2-norm and the mean of ``Gamma zeta - Upsilon`` at ``zeta = [x; y]``."""
    e = kkt_error(qp, np.concatenate([x, y]))
    return math.sqrt(e @ e), float(e.mean())
