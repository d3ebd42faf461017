"""The per-arm QPs of a limited step of scheme (10), solved exactly (compiled; used by
``exact-structured``, :mod:`qpbench.backends.structured`).

**The split.** A limited step (:mod:`qpbench.model.limited_task`) is, with ``P = I`` for the hard task,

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
candidate that satisfies the KKT conditions (``lb_F <= x_F <= ub_F``, the signs of ``z_W`` and,
for the hard task, ``J x = d``, checked because round-off can factor the singular matrix of a set
with fewer than ``m`` free joints) is its unique minimiser; the solver only searches for that
active set, and the answer is the linear solve of the certified set (exact up to round-off). The
search: the arm's active set of the previous step, then primal-dual active-set updates from it
(free joints past a bound are fixed there, fixed joints with a multiplier of the wrong sign are
freed), then, if those do not certify, every one of the ``3^n`` sets (with ``|F| >= m`` for the
hard task). Certification uses the tolerance ``1e-11 * scale`` (``scale = 1 + |c|, |d|`` and the
finite bounds, inf norms); when none certifies, the set with the least KKT violation is taken if
that violation is below ``1e-7 * scale`` (a degenerate step where round-off decides), and
otherwise the arm's QP is declared infeasible (hard task: no active set is feasible).

**With torque rows** ``G x <= h`` (:mod:`qpbench.model.torque_limits`) the split still holds: each row
of ``G`` involves the joints of one arm only (``G = blkdiag(G_1, ..., G_s)`` up to the order of
the rows, the arms' dynamics being independent; the backend checks it), so the feasible set is
the product over the arms of ``{x_i : J_i x_i = d_i, lb_i <= x_i <= ub_i, G_i x_i <= h_i}``
and the separable cost is minimised arm by arm, as above; the duals ``y_ineq`` are the per-arm
row multipliers, and ``y = M'^{-1} lambda`` as before. Each arm's QP is then solved by
:func:`bounded_torque_arm_solves`: the dual active-set method of Goldfarb and Idnani (finite,
exact in exact arithmetic, and a proof of infeasibility when it stops on a row it cannot add;
:func:`_dual_active_set`), warm-started from the previous step's active set, with the final
point recomputed from its active set and certified by the KKT conditions with the tolerances
above. The ``3^n`` enumeration is not used there (a joint and its torque row make ``9^n`` sets).
"""

from __future__ import annotations

import numpy as np

from qpbench.backends._cholesky import factor_in_place, substitute
from qpbench.core._jit import inline_kernel, kernel

CERTIFY, ACCEPT = 1e-11, 1e-7


@inline_kernel
def _candidate(arm, c, d, box, eps, state, out, scratch):  # pragma: no cover
    """The stationary point of the arm's reduced problem for the active set ``state`` (0 free,
    1 lower, 2 upper) into ``out = (x, lam, z)`` (arm-local arrays), the arm being ``arm =
    (stacked, base, start, n, m)`` (its ``J`` the ``m x n`` row-major block of ``stacked`` from
    ``base``, its joints from ``start``) with ``box = (lb, ub)``; ``scratch = (S, rhs)``. Returns
    its KKT violation (inf when ``J_F J_F' + eps I`` is singular); for the hard task (``eps = 0``)
    the violation includes the equality residual ``|J x - d|``."""
    stacked, base, start, n, m = arm
    lb, ub = box
    x, lam, z = out
    S, rhs = scratch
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
    if eps == 0.0:
        # The hard task's equality J x = d is part of the KKT conditions. An active set with fewer
        # than m free joints makes J_F J_F' singular, but round-off can still factor it and give
        # a point that meets the bounds and signs without meeting J x = d: check it.
        for a in range(m):
            r = -d[a]
            for j in range(n):
                r += stacked[base + a * n + j] * x[j]
            r = abs(r)
            if r > violation or r != r:
                violation = r if r == r else np.inf
    for a in range(m):
        lam[a] = rhs[a]
    return violation


@kernel
def _arm_scale(c, lb, ub, d, start, n):  # pragma: no cover
    """The arm's scale of the certification: ``1 + max(|c|, |d|, the finite |lb|, |ub|)`` (inf
    norms over the arm's joints)."""
    scale = 1.0
    for j in range(n):
        scale = max(scale, 1.0 + abs(c[start + j]))
        if abs(lb[start + j]) < np.inf:
            scale = max(scale, 1.0 + abs(lb[start + j]))
        if abs(ub[start + j]) < np.inf:
            scale = max(scale, 1.0 + abs(ub[start + j]))
    for a in range(d.size):
        scale = max(scale, 1.0 + abs(d[a]))
    return scale


@inline_kernel
def _keep_best(v, best_v, candidate, kept, n, m):  # pragma: no cover
    """``kept = (x, lam, z, state)`` becomes ``candidate`` (the same four, arm-local) when its
    violation ``v`` is below ``best_v``. Returns the lesser of the two."""
    if not v < best_v:
        return best_v
    xa, la, za, state = candidate
    xb, lb_, zb, best = kept
    for j in range(n):
        xb[j], zb[j], best[j] = xa[j], za[j], state[j]
    for a in range(m):
        lb_[a] = la[a]
    return v


@inline_kernel
def _updated_set(start, n, box, candidate, v, tol):  # pragma: no cover
    """One primal-dual active-set update of ``state`` (``candidate = (x, lam, z, state)``, the
    arm's joints from ``start``): a free joint past a bound by more than ``tol`` is fixed there,
    a fixed joint whose multiplier has the wrong sign by more than ``tol`` is freed; a singular
    reduced problem (``v`` inf) that changes nothing frees every joint. Returns whether the set
    changed."""
    lb, ub = box
    xa, _, za, state = candidate
    changed = False
    for j in range(n):
        if state[j] == 0:
            if xa[j] > ub[start + j] + tol:
                state[j] = 2
                changed = True
            elif xa[j] < lb[start + j] - tol:
                state[j] = 1
                changed = True
        elif (state[j] == 2 and za[j] < -tol) or (state[j] == 1 and za[j] > tol):
            state[j] = 0
            changed = True
    if v == np.inf and not changed:  # singular reduced problem: free everything
        for j in range(n):
            state[j] = 0
        changed = True
    return changed


@kernel
def _enumeration(arm, c, d, box, eps, scale, candidate, kept, scratch, best_v):  # pragma: no cover
    """Every one of the arm's ``3^n`` active sets (those fixing a joint at an infinite bound
    skipped, and for the hard task those with fewer than ``m`` free joints) until one certifies,
    the least violation kept in ``kept`` (:func:`_keep_best`) from ``best_v`` on. Arguments as
    :func:`_candidate`, ``candidate = (x, lam, z, state)``, ``scale`` the arm's
    (:func:`_arm_scale`). Returns the least violation."""
    _, _, start, n, m = arm
    lb, ub = box
    xa, la, za, state = candidate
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
            elif (digit == 1 and not abs(lb[start + j]) < np.inf) or (digit == 2 and not abs(ub[start + j]) < np.inf):
                skip = True
        if skip or (eps == 0.0 and free < m):
            continue
        v = _candidate(arm, c, d, box, eps, state, (xa, la, za), scratch)
        best_v = _keep_best(v, best_v, candidate, kept, n, m)
        if v <= CERTIFY * scale:
            break
    return best_v


@kernel
def bounded_arm_solves(stacked, offsets, c, D, box, eps, active, outputs):  # pragma: no cover
    """Solve every arm's QP of the module docstring.

    ``stacked``: the Jacobians arm after arm (row-major ``m x n_i``); ``c`` (N): the linear
    term; ``D`` (s, m): the targets ``d_i`` (zeros for the soft task); ``box = (lb, ub)`` (N
    each); ``eps``: ``1/w``, 0 for the hard task; ``active`` (N, int8, in/out): the active set (0
    free, 1 lower, 2 upper), read as the warm start; ``outputs = (x, Lam, zbox, violation)``:
    ``x`` (N), ``Lam`` (s, m) the per-arm multipliers, ``zbox`` (N) and ``violation`` (s) each
    arm's KKT violation relative to its scale (inf: infeasible). Each arm: its warm start and
    primal-dual active-set updates from it (:func:`_updated_set`), then, if none certifies, the
    enumeration (:func:`_enumeration`). Returns the number of arms declared infeasible."""
    lb, ub = box
    x, Lam, zbox, violation = outputs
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
        scale = _arm_scale(c, lb, ub, d, start, n)
        for j in range(n):
            state[j] = active[start + j]
        best_v = np.inf
        done = False
        for _ in range(2 * n + 2):
            v = _candidate((stacked, base, start, n, m), c, d, box, eps, state, (xa, la, za), (S, rhs))
            if v < best_v:
                best_v = v
                for j in range(n):
                    xb[j], zb[j], best[j] = xa[j], za[j], state[j]
                for a in range(m):
                    lb_[a] = la[a]
            if v <= CERTIFY * scale:
                done = True
                break
            if not _updated_set(start, n, box, (xa, la, za, state), v, CERTIFY * scale):
                break
        if not done:
            arm, candidate, kept = (stacked, base, start, n, m), (xa, la, za, state), (xb, lb_, zb, best)
            best_v = _enumeration(arm, c, d, box, eps, scale, candidate, kept, (S, rhs), best_v)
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
def solve_limited(inverse, stacked, offsets, c, B, box, eps, active, outputs):  # pragma: no cover
    """A whole limited step for a small team (``inverse`` = ``(L + V)^{-1}``, explicit): the
    targets ``D = (L + V)^{-1} B`` (hard task; ``B`` = ``b`` as ``(s, m)``, ignored for the soft
    task, ``eps > 0``), :func:`bounded_arm_solves` (its arguments as there, ``outputs = (x, Lam,
    zbox, violation, y)``), and the equality duals ``y = (L + V)'^{-1} Lam`` (as ``(s, m)``; zeros
    for the soft task). Returns ``(arms infeasible, active bounds, largest relative KKT
    violation)``."""
    x, Lam, zbox, violation, y = outputs
    s, m = B.shape
    D = np.zeros((s, m))
    if eps == 0.0:
        for i in range(s):
            for k in range(s):
                a = inverse[i, k]
                if a != 0.0:
                    for d in range(m):
                        D[i, d] += a * B[k, d]
    bad = bounded_arm_solves(stacked, offsets, c, D, box, eps, active, (x, Lam, zbox, violation))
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


# ---------------------------------------------------------------- arms with torque rows


@kernel
def _factor_active(Pinv, C, W, k, n, Y, S):  # pragma: no cover
    """For the active rows ``W[:k]`` of ``C``: ``Y = P^{-1} C_W'`` (``n x k``) and the Cholesky
    factor of ``S = C_W P^{-1} C_W'`` in the lower triangle of ``S[:k, :k]``. Returns False when
    ``S`` is not positive definite (dependent active rows)."""
    for t in range(k):
        row = W[t]
        for a in range(n):
            acc = 0.0
            for b in range(n):
                acc += Pinv[a, b] * C[row, b]
            Y[a, t] = acc
    for t in range(k):
        for v in range(t + 1):
            acc = 0.0
            for a in range(n):
                acc += C[W[t], a] * Y[a, v]
            S[t, v] = acc
    if k == 0:
        return True
    return factor_in_place(S[:k, :k])


@kernel
def _active_point(Pinv, C, e, W, k, n, x0, Y, S, x, u):  # pragma: no cover
    """The minimiser of the arm's cost with the rows ``W[:k]`` held as equalities (``S`` factored
    by :func:`_factor_active`): ``S u = C_W x0 - e_W``, ``x = x0 - Y u`` (``x0 = -P^{-1} c``)."""
    for t in range(k):
        acc = -e[W[t]]
        for a in range(n):
            acc += C[W[t], a] * x0[a]
        u[t] = acc
    if k:
        substitute(S[:k, :k], u[:k])
    for a in range(n):
        acc = x0[a]
        for t in range(k):
            acc -= Y[a, t] * u[t]
        x[a] = acc


@inline_kernel
def _most_violated(C, e, meq, nc, n, inW, x, tol):  # pragma: no cover
    """The inequality row ``p`` of ``C[meq:nc] x <= e[meq:nc]`` outside the working set (``inW``)
    with the largest violation ``a_p x - e_p`` above ``tol`` (rows with an infinite ``e_p``
    skipped); -1 when none is (:func:`_dual_active_set`)."""
    p, worst = -1, tol
    for row in range(meq, nc):
        if inW[row] or not abs(e[row]) < np.inf:
            continue
        v = -e[row]
        for a in range(n):
            v += C[row, a] * x[a]
        if v > worst:
            worst, p = v, row
    return p


@inline_kernel
def _projections(Pinv, Y, C, p, k, n, q, r):  # pragma: no cover
    """The first directions of :func:`_dual_active_set` for adding row ``p`` of ``C`` (``a_p``) to
    the working set ``W[:k]``: ``q = P^{-1} a_p`` and ``r = Y' a_p`` (``Y = P^{-1} C_W'``, of
    :func:`_factor_active`; the caller then solves ``S r <- r``)."""
    for a in range(n):
        acc = 0.0
        for b in range(n):
            acc += Pinv[a, b] * C[p, b]
        q[a] = acc
    for t in range(k):
        acc = 0.0
        for a in range(n):
            acc += Y[a, t] * C[p, a]
        r[t] = acc


@inline_kernel
def _direction(Y, C, e, p, k, n, x, q, r, z):  # pragma: no cover
    """The primal direction of :func:`_dual_active_set`, ``z = q - Y r = P^{-1}(a_p - C_W' r)``
    (so ``C_W z = 0``, with ``r = S^{-1} C_W P^{-1} a_p``). Returns ``(a_p'q, a_p'z, a_p x -
    e_p)``: the curvatures of the step and the row's violation at ``x``."""
    apq, apz, slack = 0.0, 0.0, -e[p]
    for a in range(n):
        acc = q[a]
        for t in range(k):
            acc -= Y[a, t] * r[t]
        z[a] = acc
        apq += C[p, a] * q[a]
        apz += C[p, a] * acc
        slack += C[p, a] * x[a]
    return apq, apz, slack


@inline_kernel
def _ratio_test(W, k, meq, u, r):  # pragma: no cover
    """The partial step of :func:`_dual_active_set`: ``t1 = min u_j / r_j`` over the inequality
    rows of ``W[:k]`` with ``r_j > 1e-14`` (the first to reach a zero multiplier), and that row's
    position in ``W``; inf and -1 when there is none."""
    t1, block = np.inf, -1
    for t in range(k):
        if W[t] >= meq and r[t] > 1e-14:
            ratio = u[t] / r[t]
            if ratio < t1:
                t1, block = ratio, t
    return t1, block


@inline_kernel
def _dual_active_set(problem, working, factors, iterate, scratch, tol):  # pragma: no cover
    """Goldfarb and Idnani's dual active-set method for ``minimise 1/2 x'Px + c'x`` subject to
    ``C[:meq] x = e[:meq]`` and ``C[meq:nc] x <= e[meq:nc]`` (``P`` positive definite; ``problem =
    (P^{-1}, C, e, meq, nc, n, x0)``, ``x0 = -P^{-1} c``), started from the active set ``W[:k]``
    of ``working = (W, k, inW)`` (the equalities first; see :func:`bounded_torque_arm_solves`),
    with ``factors = (Y, S)`` of :func:`_factor_active`, ``iterate = (x, u)`` and ``scratch =
    (q, r, z)``.

    The invariant: ``x`` minimises the cost with the rows of ``W`` held as equalities and their
    multipliers ``u`` (qpsolvers' sign, ``P x + c + C_W' u = 0``) are ``>= 0`` for the
    inequalities. Each pass adds the most violated row ``p`` (:func:`_most_violated`): along ``z =
    P^{-1}(a_p - C_W' r)``, ``r = S^{-1} C_W P^{-1} a_p`` (``C_W z = 0``; :func:`_projections`,
    :func:`_direction`), ``x <- x - t z``, ``u <- u - t r``, ``u_p <- t`` keeps the stationarity;
    the full step ``t2 = (a_p x - e_p) / a_p'z`` makes ``p`` active, the partial step ``t1 = min
    u_j / r_j`` (``r_j > 0``; :func:`_ratio_test`) drops the blocking row ``j`` first. The dual
    objective rises at every step, so the method ends in finitely many steps: at the optimum when
    no row is violated, or with the proof of infeasibility when a violated row admits neither step
    (``a_p`` in the span of the active rows with ``r <= 0``). Returns ``(k, status)``: status 0
    optimal, 1 infeasible, 2 iteration limit, 3 dependent equalities."""
    Pinv, C, e, meq, nc, n, x0 = problem
    W, k, inW = working
    Y, S = factors
    x, u = iterate
    q, r, z = scratch
    if not _factor_active(Pinv, C, W, k, n, Y, S):
        return k, 3
    _active_point(Pinv, C, e, W, k, n, x0, Y, S, x, u)
    # dual feasibility of the start: drop warm-start rows whose multiplier has the wrong sign
    while True:
        worst, drop = 0.0, -1
        for t in range(k):
            if W[t] >= meq and u[t] < worst:
                worst, drop = u[t], t
        if drop < 0:
            break
        inW[W[drop]] = False
        for t in range(drop, k - 1):
            W[t] = W[t + 1]
        k -= 1
        _factor_active(Pinv, C, W, k, n, Y, S)
        _active_point(Pinv, C, e, W, k, n, x0, Y, S, x, u)
    for _ in range(10 * (nc + 1)):
        p = _most_violated(C, e, meq, nc, n, inW, x, tol)
        if p < 0:
            return k, 0
        up = 0.0
        while True:
            _projections(Pinv, Y, C, p, k, n, q, r)
            if k:
                substitute(S[:k, :k], r[:k])
            apq, apz, slack = _direction(Y, C, e, p, k, n, x, q, r, z)
            t1, block = _ratio_test(W, k, meq, u, r)
            t2 = slack / apz if apz > 1e-13 * apq else np.inf
            if t1 == np.inf and t2 == np.inf:
                return k, 1
            step = min(t1, t2)
            for a in range(n):
                x[a] -= step * z[a]
            for t in range(k):
                u[t] -= step * r[t]
            up += step
            if t2 <= t1:
                W[k], u[k] = p, up
                inW[p] = True
                k += 1
                _factor_active(Pinv, C, W, k, n, Y, S)
                break
            inW[W[block]] = False
            for t in range(block, k - 1):
                W[t], u[t] = W[t + 1], u[t + 1]
            k -= 1
            _factor_active(Pinv, C, W, k, n, Y, S)
    return k, 2


@kernel
def _arm_rows(stacked, D, lb, ub, Gflat, h, C, e, dims, scale):  # pragma: no cover
    """Arm ``i``'s rows of :func:`_dual_active_set` into ``C`` and ``e``: the equalities ``J_i x =
    d_i`` (``meq`` rows, none for the soft task; ``J_i`` from ``stacked[base]``, ``d_i = D[i]``),
    then ``x_j <= ub_j``, then ``-x_j <= -lb_j``, then its ``ri`` rows ``G_i x <= h_i`` (from
    ``Gflat[gbase]`` and ``h[r0]``); ``dims = (i, base, start, n, meq, gbase, r0, ri)`` (the arm's
    joints from ``start``). Returns ``scale`` (:func:`_arm_scale`) raised by the finite ``|h|``."""
    i, base, start, n, meq, gbase, r0, ri = dims
    for a in range(meq):
        for j in range(n):
            C[a, j] = stacked[base + a * n + j]
        e[a] = D[i, a]
    for j in range(n):
        for b in range(n):
            C[meq + j, b] = 0.0
            C[meq + n + j, b] = 0.0
        C[meq + j, j] = 1.0
        C[meq + n + j, j] = -1.0
        e[meq + j] = ub[start + j]
        e[meq + n + j] = -lb[start + j]
    for t in range(ri):
        for b in range(n):
            C[meq + 2 * n + t, b] = Gflat[gbase + t * n + b]
        e[meq + 2 * n + t] = h[r0 + t]
        if abs(h[r0 + t]) < np.inf:
            scale = max(scale, 1.0 + abs(h[r0 + t]))
    return scale


@kernel
def _arm_cost(stacked, c, eps, Pm, Pinv, x0, col, dims):  # pragma: no cover
    """The arm's ``P`` into ``Pm`` (``I`` for the hard task, ``I + J_i'J_i / eps`` for the soft
    one), its inverse into ``Pinv`` (a Cholesky factor and ``n`` substitutions through ``col``)
    and ``x0 = -P^{-1} c_i``; ``dims = (base, start, n, m, hard)`` (``J_i`` from
    ``stacked[base]``, the arm's joints from ``start``)."""
    base, start, n, m, hard = dims
    for a in range(n):
        for b in range(n):
            acc = 1.0 if a == b else 0.0
            if not hard:
                for d in range(m):
                    acc += stacked[base + d * n + a] * stacked[base + d * n + b] / eps
            Pm[a, b] = acc
    if hard:
        for a in range(n):
            for b in range(n):
                Pinv[a, b] = 1.0 if a == b else 0.0
    else:
        factor_in_place(Pm[:n, :n])
        for b in range(n):
            for a in range(n):
                col[a] = 1.0 if a == b else 0.0
            substitute(Pm[:n, :n], col[:n])
            for a in range(n):
                Pinv[a, b] = col[a]
    for a in range(n):
        acc = 0.0
        for b in range(n):
            acc -= Pinv[a, b] * c[start + b]
        x0[a] = acc


@kernel
def _warm_set(lb, ub, h, active, active_rows, W, inW, dims):  # pragma: no cover
    """The warm start of the arm's working set ``W`` (``inW`` its indicator over the ``nc``
    rows): the ``meq`` equalities, then the bounds and rows active at the previous step
    (``active``, ``active_rows``; a bound or row at infinity is never active); ``dims = (start,
    n, meq, nc, r0, ri)``. Returns its size ``k``."""
    start, n, meq, nc, r0, ri = dims
    for t in range(nc):
        inW[t] = False
    k = 0
    for a in range(meq):
        W[k] = a
        inW[a] = True
        k += 1
    for j in range(n):
        if active[start + j] == 2 and abs(ub[start + j]) < np.inf:
            W[k] = meq + j
            inW[meq + j] = True
            k += 1
        elif active[start + j] == 1 and abs(lb[start + j]) < np.inf:
            W[k] = meq + n + j
            inW[meq + n + j] = True
            k += 1
    for t in range(ri):
        if active_rows[r0 + t] == 1 and abs(h[r0 + t]) < np.inf:
            W[k] = meq + 2 * n + t
            inW[meq + 2 * n + t] = True
            k += 1
    return k


@inline_kernel
def _kkt_violation(stacked, c, eps, Pm, C, e, W, u, xa, dims):  # pragma: no cover
    """The KKT violation of the arm's point ``xa`` with the active rows ``W[:k]`` and their
    multipliers ``u``: the largest of the rows' excess ``a_row x - e_row`` (finite ``e_row``), the
    negative parts of the inequality multipliers and the stationarity residual ``|P x + c_i + C_W'
    u|`` (``P x = x`` + ``J_i'(J_i x) / eps`` for the soft task, ``Pm x`` with ``Pm = I`` for the
    hard one); inf when it is NaN. ``dims = (base, start, n, m, meq, nc, k, hard)``."""
    base, start, n, m, meq, nc, k, hard = dims
    v = 0.0
    for row in range(meq, nc):
        if abs(e[row]) < np.inf:
            g = -e[row]
            for a in range(n):
                g += C[row, a] * xa[a]
            v = max(v, g)
    for t in range(k):
        if W[t] >= meq:
            v = max(v, -u[t])
    for a in range(n):  # stationarity P x + c + C_W' u
        g = c[start + a]
        for b in range(n):
            g += Pm[a, b] * xa[b] if hard else 0.0
        if not hard:
            g += xa[a]
            for d in range(m):
                acc = 0.0
                for b in range(n):
                    acc += stacked[base + d * n + b] * xa[b]
                g += stacked[base + d * n + a] * acc / eps
        for t in range(k):
            g += C[W[t], a] * u[t]
        v = max(v, abs(g))
    if v != v:
        v = np.inf
    return v


@inline_kernel
def _store_arm(xa, u, W, x, Lam, zbox, zrows, active, active_rows, dims):  # pragma: no cover
    """Arm ``i``'s point ``xa`` into ``x`` and the multipliers ``u`` of its final working set
    ``W[:k]`` into the outputs: an equality row's into ``Lam[i]``, an upper bound's ``+u`` and a
    lower bound's ``-u`` into ``zbox`` (``active`` 2 and 1), a row's into ``zrows``
    (``active_rows`` 1), the others 0; ``dims = (i, start, n, m, meq, k, r0, ri)``."""
    i, start, n, m, meq, k, r0, ri = dims
    for j in range(n):
        x[start + j] = xa[j]
        zbox[start + j] = 0.0
        active[start + j] = 0
    for t in range(ri):
        zrows[r0 + t] = 0.0
        active_rows[r0 + t] = 0
    for a in range(m):
        Lam[i, a] = 0.0
    for t in range(k):
        row = W[t]
        if row < meq:
            Lam[i, row] = u[t]
        elif row < meq + n:
            zbox[start + row - meq] += u[t]
            active[start + row - meq] = 2
        elif row < meq + 2 * n:
            zbox[start + row - meq - n] -= u[t]
            active[start + row - meq - n] = 1
        else:
            zrows[r0 + row - meq - 2 * n] = u[t]
            active_rows[r0 + row - meq - 2 * n] = 1


@kernel
def bounded_torque_arm_solves(stacked, offsets, c, D, box, eps, rows, warm, outputs):  # pragma: no cover
    """Every arm's QP with its bounds and its rows ``G_i x_i <= h_i`` (torque limits), exactly.

    Arguments as :func:`bounded_arm_solves`, and ``rows = (Gflat, goff, h)``: ``Gflat`` each
    arm's block of ``G`` (its rows ``goff[i]:goff[i + 1]``, its own joints' columns), row-major,
    arm after arm, ``h`` (R); ``warm = (active, active_rows)`` with ``active_rows`` (R, int8,
    in/out: 1 active); ``outputs = (x, Lam, zbox, zrows, violation)``, with ``zrows`` (R) the
    multipliers of the rows (``>= 0``).

    Each arm: ``minimise 1/2 x'P x + c'x`` with ``P = I`` and ``J x = d`` (hard, ``eps = 0``) or
    ``P = I + J'J / eps`` (soft), ``lb <= x <= ub``, ``G_i x <= h_i`` (the rows by
    :func:`_arm_rows`, ``P`` by :func:`_arm_cost`), by the dual active-set method of
    :func:`_dual_active_set` warm-started from the previous step's active set
    (:func:`_warm_set`), then the point of the final active set recomputed from scratch and
    certified by its KKT conditions (:func:`_kkt_violation`: primal feasibility, the multipliers'
    signs, stationarity), as the bounds-only solve does. Returns the number of arms declared
    infeasible (violation inf) or not certified."""
    lb, ub = box
    Gflat, goff, h = rows
    active, active_rows = warm
    x, Lam, zbox, zrows, violation = outputs
    s, m = D.shape
    nmax, rmax = 0, 0
    for i in range(s):
        nmax = max(nmax, offsets[i + 1] - offsets[i])
        rmax = max(rmax, goff[i + 1] - goff[i])
    ncmax = m + 2 * nmax + rmax
    C = np.zeros((ncmax, nmax))
    e = np.empty(ncmax)
    W = np.empty(ncmax, dtype=np.int64)
    inW = np.zeros(ncmax, dtype=np.bool_)
    Y = np.empty((nmax, ncmax))
    S = np.empty((ncmax, ncmax))
    u = np.empty(ncmax)
    xa, x0, q, r, z = np.empty(nmax), np.empty(nmax), np.empty(nmax), np.empty(ncmax), np.empty(nmax)
    Pm = np.empty((nmax, nmax))
    Pinv = np.empty((nmax, nmax))
    col = np.empty(nmax)
    bad = 0
    gbase = np.int64(0)  # (typed: a literal 0 would compile _arm_rows once more for it)
    for i in range(s):
        start, n = offsets[i], offsets[i + 1] - offsets[i]
        base = m * start
        r0, ri = goff[i], goff[i + 1] - goff[i]
        hard = eps == 0.0
        meq = m if hard else 0
        nc = meq + 2 * n + ri
        scale = _arm_scale(c, lb, ub, D[i], start, n)
        scale = _arm_rows(stacked, D, lb, ub, Gflat, h, C, e, (i, base, start, n, meq, gbase, r0, ri), scale)
        _arm_cost(stacked, c, eps, Pm, Pinv, x0, col, (base, start, n, m, hard))
        k = _warm_set(lb, ub, h, active, active_rows, W, inW, (start, n, meq, nc, r0, ri))
        if not _factor_active(Pinv, C, W, k, n, Y, S):  # dependent warm start: the equalities only
            for t in range(meq, nc):
                inW[t] = False
            k = meq
        tol = CERTIFY * scale
        k, status = _dual_active_set((Pinv, C, e, meq, nc, n, x0), (W, k, inW), (Y, S), (xa, u), (q, r, z), tol)
        v = np.inf
        if (status == 0 or status == 2) and _factor_active(Pinv, C, W, k, n, Y, S):
            # the point of the final active set, from scratch, and its KKT violation
            _active_point(Pinv, C, e, W, k, n, x0, Y, S, xa, u)
            v = _kkt_violation(stacked, c, eps, Pm, C, e, W, u, xa, (base, start, n, m, meq, nc, k, hard))
        _store_arm(xa, u, W, x, Lam, zbox, zrows, active, active_rows, (i, start, n, m, meq, k, r0, ri))
        violation[i] = v / scale
        if not v <= ACCEPT * scale:
            bad += 1
        gbase += ri * n
    return bad
