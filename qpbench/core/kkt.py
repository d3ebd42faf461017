"""The equilibrium of an equality-constrained QP (docs/scheme.md, "The equilibrium").

For ``minimise 1/2 x'Px + q'x  s.t.  A x = b``::

    Gamma zeta = Upsilon,   Gamma = [[P, A'], [A, 0]],   zeta = [x; theta],   Upsilon = [-q; b]

(``theta`` the equality duals with qpsolvers' sign). The dynamic solvers integrate towards it,
the exact backends solve it, and the closed loop records the error ``Gamma zeta - Upsilon`` of
every solution.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp

from qpbench.core._jit import kernel
from qpbench.core.qp import Matrix, QPSnapshot, dense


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


def kkt_apply(qp: QPSnapshot, zeta: np.ndarray, identity_P: bool = False) -> np.ndarray:
    """``Gamma zeta = [P x + A' theta; A x]`` without forming ``Gamma`` (``P x = x`` when the
    caller knows ``P = I``)."""
    n = qp.n
    x = zeta[:n]
    if has_dense_operands(qp):
        out = np.empty_like(zeta)
        dense_kkt_error(qp.P, qp.A, qp.q, qp.b, x, zeta[n:], identity_P, 0.0, out)
        return out
    Px = x if identity_P else qp.P @ x
    if qp.A is None:
        return Px
    return np.concatenate([Px + qp.A.T @ zeta[n:], qp.A @ x])


def kkt_error(qp: QPSnapshot, zeta: np.ndarray, identity_P: bool = False) -> np.ndarray:
    """``e = Gamma zeta - Upsilon = [P x + A' theta + q; A x - b]`` in one pass (``P x = x`` when
    the caller knows ``P = I``); one compiled loop (:func:`dense_kkt_error`) when ``P`` and
    ``A`` are dense."""
    n = len(qp.q)
    e = np.empty_like(zeta)
    if has_dense_operands(qp):
        dense_kkt_error(qp.P, qp.A, qp.q, qp.b, zeta[:n], zeta[n:], identity_P, 1.0, e)
        return e
    x = zeta[:n]
    Px = x if identity_P else qp.P @ x
    if qp.A is None:
        return Px + qp.q
    e[:n] = Px + qp.A.T @ zeta[n:] + qp.q
    e[n:] = qp.A @ x - qp.b
    return e


def kkt_residual(qp: QPSnapshot, x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """The 2-norm and the mean of ``Gamma zeta - Upsilon`` at ``zeta = [x; y]``; one compiled
    pass when ``P`` and ``A`` are dense (:func:`dense_kkt_error`) or both CSC
    (:func:`csc_kkt_error`)."""
    if has_dense_operands(qp):
        e = np.empty(x.size + y.size)
        squares, total = dense_kkt_error(qp.P, qp.A, qp.q, qp.b, x, y, False, 1.0, e)
    elif _csc(qp.P) and _csc(qp.A):
        P, A = qp.P, qp.A
        e = np.empty(x.size + y.size)
        squares, total = csc_kkt_error(P.data, P.indices, P.indptr, A.data, A.indices, A.indptr, qp.q, qp.b, x, y, e)
    else:
        e = kkt_error(qp, np.concatenate([x, y]))
        squares, total = float(e @ e), float(e.sum())
    return math.sqrt(squares), total / e.size


def _csc(M) -> bool:
    """``M`` is a scipy CSC matrix or array of float64 values."""
    return M is not None and sp.issparse(M) and M.format == "csc" and M.dtype == np.float64


@kernel
def csc_kkt_error(P_data, P_indices, P_indptr, A_data, A_indices, A_indptr, q, b, x, y, e):  # pragma: no cover
    """``e = Gamma zeta - Upsilon = [P x + A' y + q; A x - b]`` for ``P`` (``n x n``) and ``A``
    (``k x n``) in CSC form (their ``data``, ``indices``, ``indptr``), column by column:
    column ``j`` adds ``P[:, j] x_j`` to the head, ``A[:, j] x_j`` to the tail and
    ``A[:, j]' y`` to ``e_j``. Returns ``(sum e_i^2, sum e_i)``."""
    n, k = q.size, b.size
    for j in range(n):
        e[j] = q[j]
    for r in range(k):
        e[n + r] = -b[r]
    for j in range(n):
        xj = x[j]
        for p in range(P_indptr[j], P_indptr[j + 1]):
            e[P_indices[p]] += P_data[p] * xj
        acc = 0.0
        for p in range(A_indptr[j], A_indptr[j + 1]):
            r, value = A_indices[p], A_data[p]
            e[n + r] += value * xj
            acc += value * y[r]
        e[j] += acc
    squares, total = 0.0, 0.0
    for i in range(n + k):
        squares += e[i] * e[i]
        total += e[i]
    return squares, total


def has_dense_operands(qp: QPSnapshot) -> bool:
    """``P`` and ``A`` are row-major numpy arrays (what the compiled loop takes)."""
    P, A = qp.P, qp.A
    return type(A) is np.ndarray and type(P) is np.ndarray and A.flags.c_contiguous and P.flags.c_contiguous


@kernel
def dense_kkt_error(P, A, q, b, x, theta, identity_P, rhs, e):  # pragma: no cover
    """``e = Gamma zeta - rhs Upsilon`` for dense row-major ``P`` (``n x n``) and ``A``
    (``k x n``): :func:`kkt_error` with ``rhs = 1``, :func:`kkt_apply` with ``rhs = 0``; returns
    ``(sum e_i^2, sum e_i)``."""
    n, k = P.shape[0], A.shape[0]
    for j in range(n):
        e[j] = rhs * q[j] + (x[j] if identity_P else 0.0)
    if not identity_P:
        for i in range(n):
            acc = 0.0
            for j in range(n):
                acc += P[i, j] * x[j]
            e[i] += acc
    for r in range(k):
        dual, acc = theta[r], 0.0
        for j in range(n):
            e[j] += A[r, j] * dual
            acc += A[r, j] * x[j]
        e[n + r] = acc - rhs * b[r]
    squares = total = 0.0
    for v in e:
        squares += v * v
        total += v
    return squares, total


@kernel
def guard_pass(P, block, private, layout, x, y, with_residual, e):  # pragma: no cover
    """The closed loop's check of a step after its solve, in one pass: whether the snapshot's
    block (:attr:`qpbench.core.qp.QPSnapshot.block`) still holds, bit for bit, the copy
    ``private`` the loop made of it before the solve (the tamper check: a backend that wrote into
    its QP around numpy's read-only flags); and, when ``with_residual``, the KKT error ``e =
    Gamma zeta - Upsilon`` at ``zeta = [x; y]`` of the QP as built (``q``, ``A``, ``b`` read from
    ``private`` at the offsets ``layout[0..2]``, ``A`` of ``layout[7] x layout[8]``; the shared
    ``P``), as :func:`dense_kkt_error` computes it. Returns ``(changed, sum e_i^2, sum e_i)``
    (zeros without the residual)."""
    changed = False
    now, then = block.view(np.int64), private.view(np.int64)
    for i in range(now.size):
        changed |= now[i] != then[i]
    squares = total = 0.0
    if with_residual:
        oc, oA, ob, rows, n = layout[0], layout[1], layout[2], layout[7], layout[8]
        A = private[oA : oA + rows * n].reshape(rows, n)
        squares, total = dense_kkt_error(P, A, private[oc : oc + n], private[ob : ob + rows], x, y, False, 1.0, e)
    return changed, squares, total
