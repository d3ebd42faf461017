"""Small dense Cholesky kernels shared by the exact backends (compiled, called from their own
compiled solves): the factorisation of an ``m x m`` block in place, for the many tiny
``J_i J_i'`` blocks of ``exact-structured`` where a LAPACK call per block would cost more than
the arithmetic, and the two triangular substitutions that follow any Cholesky factor."""

from __future__ import annotations

import numpy as np

from qpbench.core._jit import kernel


@kernel
def factor_in_place(G):  # pragma: no cover
    """``G = L L'`` with ``L`` lower triangular, written over the lower triangle of ``G`` (the
    upper one is not read). Returns False when a pivot is not positive (or NaN): ``G`` is not
    positive definite."""
    m = G.shape[0]
    for a in range(m):
        for b in range(a + 1):
            acc = G[a, b]
            for k in range(b):
                acc -= G[a, k] * G[b, k]
            if a == b:
                if not acc > 0.0:
                    return False
                G[a, a] = np.sqrt(acc)
            else:
                G[a, b] = acc / G[b, b]
    return True


@kernel
def substitute(L, v):  # pragma: no cover
    """``v <- (L L')^{-1} v`` in place, by ``L z = v`` then ``L' u = z`` (``L`` the lower
    triangle of its argument)."""
    k = v.size
    for r in range(k):
        acc = v[r]
        for c in range(r):
            acc -= L[r, c] * v[c]
        v[r] = acc / L[r, r]
    for r in range(k - 1, -1, -1):
        acc = v[r]
        for c in range(r + 1, k):
            acc -= L[c, r] * v[c]
        v[r] = acc / L[r, r]
