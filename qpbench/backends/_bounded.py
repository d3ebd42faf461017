"""The per-arm QPs of a limited step of scheme (10), solved exactly (compiled; used by
``exact-structured``, :mod:`qpbench.backends.structured`).

**The split.** A limited step (:mod:`qpbench.limits.task`) is, with ``P = I`` for the hard task,

    minimise 1/2 x'x + c'x  s.t.  M Jb x = b,  lb <= x <= ub                     (hard)
    minimise 1/2 x'(I + w Jb'Jb) x + q'x  s.t.  lb <= x <= ub                    (soft)

``M = (L + V) kron I_m`` is nonsingular, so ``M Jb x = b`` holds exactly when ``Jb x = d`` with
``d = M^{-1} b``, i.e. ``J_i x_i = d_i`` for every arm: the feasible set is the product over the
arms of ``{x_i : J_i x_i = d_i, lb_i <= x_i <= ub_i}``. The cost ``1/2 x'x + c'x = sum_i (1/2
x_i'x_i + c_i'x_i)`` is a sum of per-arm terms, and so is the soft cost, since ``Jb'Jb =
blkdiag(J_i'J_i)``. A separable strictly convex function over a product set is minimised by
minimising each term over its factor, so the QP splits into ``s`` independent QPs of ``n_i``
variables: ``minimise 1/2 x_i'x_i + c_i'x_i`` over the arm's set, or ``1/2 x_i'(I + w J_i'J_i)
x_i + q_i'x_i`` over its box. The hard QP is infeasible exactly when one arm's is. The duals
follow: with the per-arm multiplier ``lambda_i`` of ``J_i x_i = d_i`` (``x_i + c_i + J_i'lambda_i
+ z_i = 0``), ``A'y = Jb'M'y = Jb'lambda`` gives ``y = M'^{-1} lambda``.

**Each arm's QP, exactly.** Write both as ``minimise 1/2 x'x + c'x + 1/(2 eps) ||J x - d||^2``
with ``eps = 1/w`` (soft; ``c = q_i``, ``d = 0``) or the limit ``eps = 0`` (hard, the
constraint ``J x = d``). For an active set (each joint free, at its lower or at its upper bound;
``F`` the free joints, ``W`` the fixed ones with ``x_W`` their bound values), the stationary point
of the reduced problem is

    (J_F J_F' + eps I) lambda = J_W x_W - J_F c_F - d,    x_F = -c_F - J_F' lambda,

an ``m x m`` Cholesky solve, and the bound multipliers are ``z_W = -(x_W + c_W + J_W'lambda)``
(qpsolvers' sign: ``z >= 0`` at an upper bound, ``<= 0`` at a lower one). The QP is convex, so a
candidate that satisfies the KKT conditions (``lb_F <= x_F <= ub_F`` and the signs of ``z_W``) is
its unique minimiser; the solver only searches for that active set, and the answer is the linear
solve of the certified set (exact up to round-off). The search: the arm's active set of the
previous step, then primal-dual active-set updates from it (free joints past a bound are fixed
there, fixed joints with a multiplier of the wrong sign are freed), then, if those do not
certify, every one of the ``3^n`` sets (with ``|F| >= m`` for the hard task). Certification uses
the tolerance ``1e-11 * scale`` (``scale = 1 + |c|, |d|`` and the finite bounds, inf norms);
when none certifies, the set with the least KKT violation is taken if that violation is below
``1e-7 * scale`` (a degenerate step where round-off decides), and otherwise the arm's QP is
declared infeasible (hard task: no active set is feasible).
"""

from __future__ import annotations

import numpy as np

from .._jit import kernel
from ._cholesky import factor_in_place, substitute

CERTIFY, ACCEPT = 1e-11, 1e-7


@kernel
def _candidate(stacked, base, start, n, m, c, d, lb, ub, eps, state, x, lam, z, S, rhs):  # pragma: no cover
    """The stationary point of the arm's reduced problem for the active set ``state`` (0 free,
    1 lower, 2 upper) into ``x``, ``lam``, ``z`` (arm-local arrays); returns its KKT violation
    (inf when ``J_F J_F' + eps I`` is singular)."""
    for j in range(n):
        if state[j] == 1:
            x[j] = lb[start + j]
        elif state[j] == 2:
            x[j] = ub[start + j]
    for a in range(m):
        acc = -d[a]
        for j in range(n):
            Jaj = stacked[base + a * n + j]
            if state[j] == 0:
                acc -= Jaj * c[start + j]
            else:
                acc += Jaj * x[j]
        rhs[a] = acc
        for b in range(a + 1):
            acc = 0.0
            for j in range(n):
                if state[j] == 0:
                    acc += stacked[base + a * n + j] * stacked[base + b * n + j]
            S[a, b] = acc + (eps if a == b else 0.0)
    if not factor_in_place(S):
        return np.inf
    substitute(S, rhs)
    violation = 0.0
    for j in range(n):
        g = 0.0
        for a in range(m):
            g += stacked[base + a * n + j] * rhs[a]
        if state[j] == 0:
            x[j] = -c[start + j] - g
            z[j] = 0.0
            v = max(lb[start + j] - x[j], x[j] - ub[start + j])
        else:
            z[j] = -(x[j] + c[start + j] + g)
            v = -z[j] if state[j] == 2 else z[j]
        if v > violation or v != v:
            violation = v if v == v else np.inf
    for a in range(m):
        lam[a] = rhs[a]
    return violation


@kernel
def bounded_arm_solves(stacked, offsets, c, D, lb, ub, eps, active, x, Lam, zbox, violation):  # pragma: no cover
    """Solve every arm's QP of the module docstring.

    ``stacked``: the Jacobians arm after arm (row-major ``m x n_i``); ``c`` (N): the linear
    term; ``D`` (s, m): the targets ``d_i`` (zeros for the soft task); ``lb``, ``ub`` (N);
    ``eps``: ``1/w``, 0 for the hard task; ``active`` (N, int8, in/out): the active set (0 free, 1
    lower, 2 upper), read as the warm start; outputs ``x`` (N), ``Lam`` (s, m) the per-arm
    multipliers, ``zbox`` (N) and ``violation`` (s) each arm's KKT violation relative to its
    scale (inf: infeasible). Returns the number of arms declared infeasible."""
    s, m = D.shape
    infeasible = 0
    nmax = 0
    for i in range(s):
        nmax = max(nmax, offsets[i + 1] - offsets[i])
    S = np.empty((m, m))
    rhs = np.empty(m)
    xa, za, la = np.empty(nmax), np.empty(nmax), np.empty(m)
    xb, zb, lb_ = np.empty(nmax), np.empty(nmax), np.empty(m)
    state, best = np.empty(nmax, dtype=np.int8), np.empty(nmax, dtype=np.int8)
    for i in range(s):
        start, n = offsets[i], offsets[i + 1] - offsets[i]
        base = m * start
        d = D[i]
        scale = 1.0
        for j in range(n):
            scale = max(scale, 1.0 + abs(c[start + j]))
            if abs(lb[start + j]) < np.inf:
                scale = max(scale, 1.0 + abs(lb[start + j]))
            if abs(ub[start + j]) < np.inf:
                scale = max(scale, 1.0 + abs(ub[start + j]))
        for a in range(m):
            scale = max(scale, 1.0 + abs(d[a]))
        for j in range(n):
            state[j] = active[start + j]
        best_v = np.inf
        done = False
        # warm start and primal-dual active-set updates
        for _ in range(2 * n + 2):
            v = _candidate(stacked, base, start, n, m, c, d, lb, ub, eps, state, xa, la, za, S, rhs)
            if v < best_v:
                best_v = v
                for j in range(n):
                    xb[j], zb[j], best[j] = xa[j], za[j], state[j]
                for a in range(m):
                    lb_[a] = la[a]
            if v <= CERTIFY * scale:
                done = True
                break
            changed = False
            freed = 0
            for j in range(n):
                if state[j] == 0:
                    if xa[j] > ub[start + j] + CERTIFY * scale:
                        state[j] = 2
                        changed = True
                    elif xa[j] < lb[start + j] - CERTIFY * scale:
                        state[j] = 1
                        changed = True
                elif (state[j] == 2 and za[j] < -CERTIFY * scale) or (state[j] == 1 and za[j] > CERTIFY * scale):
                    state[j] = 0
                    freed += 1
                    changed = True
            if v == np.inf and not changed:  # singular reduced problem: free everything
                for j in range(n):
                    state[j] = 0
                changed = True
            if not changed:
                break
        if not done:
            total = 1
            for _ in range(n):
                total *= 3
            for code in range(total):
                rest, free = code, 0
                skip = False
                for j in range(n):
                    digit = rest % 3
                    rest //= 3
                    state[j] = digit
                    if digit == 0:
                        free += 1
                    elif (digit == 1 and not abs(lb[start + j]) < np.inf) or (
                        digit == 2 and not abs(ub[start + j]) < np.inf
                    ):
                        skip = True
                if skip or (eps == 0.0 and free < m):
                    continue
                v = _candidate(stacked, base, start, n, m, c, d, lb, ub, eps, state, xa, la, za, S, rhs)
                if v < best_v:
                    best_v = v
                    for j in range(n):
                        xb[j], zb[j], best[j] = xa[j], za[j], state[j]
                    for a in range(m):
                        lb_[a] = la[a]
                if v <= CERTIFY * scale:
                    break
        for j in range(n):
            x[start + j] = xb[j]
            zbox[start + j] = zb[j]
            active[start + j] = best[j]
        for a in range(m):
            Lam[i, a] = lb_[a]
        violation[i] = best_v / scale
        if not best_v <= ACCEPT * scale:
            infeasible += 1
    return infeasible


@kernel
def solve_limited(inverse, stacked, offsets, c, B, lb, ub, eps, active, x, Lam, zbox, violation, y):  # pragma: no cover
    """A whole limited step for a small team (``inverse`` = ``(L + V)^{-1}``, explicit): the
    targets ``D = (L + V)^{-1} B`` (hard task; ``B`` = ``b`` as ``(s, m)``, ignored for the soft
    task, ``eps > 0``), :func:`bounded_arm_solves`, and the equality duals ``y = (L + V)'^{-1}
    Lam`` (as ``(s, m)``; zeros for the soft task). Returns ``(arms infeasible, active bounds,
    largest relative KKT violation)``."""
    s, m = B.shape
    D = np.zeros((s, m))
    if eps == 0.0:
        for i in range(s):
            for k in range(s):
                a = inverse[i, k]
                if a != 0.0:
                    for d in range(m):
                        D[i, d] += a * B[k, d]
    bad = bounded_arm_solves(stacked, offsets, c, D, lb, ub, eps, active, x, Lam, zbox, violation)
    for i in range(s):
        for d in range(m):
            y[i, d] = 0.0
    if eps == 0.0:
        for k in range(s):
            for i in range(s):
                a = inverse[k, i]
                if a != 0.0:
                    for d in range(m):
                        y[i, d] += a * Lam[k, d]
    count = 0
    for j in range(active.size):
        if active[j] != 0:
            count += 1
    worst = 0.0
    for i in range(s):
        if violation[i] > worst or violation[i] != violation[i]:
            worst = violation[i]
    return bad, count, worst
