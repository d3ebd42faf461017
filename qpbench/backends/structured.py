"""``exact-structured``: the exact solution of scheme (10) from its structure, in O(s) work.

With ``M = (L + V) kron I_m`` (``L + V`` nonsingular: every arm hears the command centre, which
the problem loader guarantees), ``Jb = blkdiag(J_1..J_s)`` of full row rank (Assumption 1) and
``P = I``, the QP ``minimise 1/2 x'x + c'x  s.t.  M Jb x = b`` has (docs/scheme.md, "The
equilibrium")

    x* = -c + A'(A A')^{-1}(b + A c),   A = M Jb.

Proof that the steps below give the same ``x*``. Since ``A A' = M (Jb Jb') M'`` with ``M`` and
``Jb Jb' = blkdiag(J_i J_i')`` nonsingular, ``(A A')^{-1} = M'^{-1} (Jb Jb')^{-1} M^{-1}``. Then

    A'(A A')^{-1}(b + A c) = Jb' M' M'^{-1} (Jb Jb')^{-1} M^{-1} (b + M Jb c)
                           = Jb' (Jb Jb')^{-1} (M^{-1} b + Jb c).

So, with ``u = M^{-1} b + Jb c`` and ``v = (Jb Jb')^{-1} u``:

1. ``M^{-1} b``: one solve with the ``s x s`` matrix ``L + V`` for the ``m`` columns of ``b``
   reshaped to ``s x m`` (``M^{-1} = (L + V)^{-1} kron I_m``); it is factorised once per run
   (:class:`ConsensusFactor`: the inverse for small teams, a banded Cholesky for large ones);
2. per arm ``i``: ``u_i = [(L+V)^{-1} B]_i + J_i c_i`` and ``v_i = (J_i J_i')^{-1} u_i``, an
   ``m x m`` Cholesky solve;
3. ``x*_i = -c_i + J_i' v_i``.

The equality duals (qpsolvers' sign, ``x + c + A'y = 0``) are ``y = -M'^{-1} v``: one more solve
with ``(L + V)'``. :meth:`ExactStructured.solve_kkt` does the same for any right-hand side of
``Gamma``, which the neural-dynamics solvers use for their ``Gamma^{-1}`` at every step. Steps 2
and 3 are one compiled loop over the arms (:func:`_arm_solves`; for small teams, with the two
products by ``(L + V)^{-1}``, :func:`solve_structured_dense`); the cost grows linearly with the number
of arms for a sparse graph.

**Limited steps** (joint limits as bounds, :mod:`qpbench.model.limits`; the snapshot carries a
:class:`~qpbench.model.limited_task.LimitedStructure`): the bounded QP splits into one small QP per arm,
hard or soft task, each solved exactly by a certified active set (proof and method in
:mod:`qpbench.backends._bounded`); the arm's active set is kept from step to step as the next
step's first guess. A hard step that some arm cannot meet is reported ``infeasible``. Torque
limits add rows ``G x <= h`` that are block diagonal per arm (:mod:`qpbench.model.torque_limits`;
checked on each step): the split holds with each arm's rows in its own QP, solved by a
warm-started dual active set certified by its KKT conditions (:mod:`qpbench.backends._bounded`).
"""

from __future__ import annotations

import functools

import numpy as np
import scipy
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.linalg import cho_solve_banded, cholesky_banded, lapack
from scipy.sparse.csgraph import reverse_cuthill_mckee

from qpbench.backends._bounded import bounded_arm_solves, bounded_torque_arm_solves, solve_limited
from qpbench.backends._cholesky import factor_in_place, substitute
from qpbench.backends.base import FAILED, INFEASIBLE, Backend, Capabilities, Dimensions, Solution
from qpbench.backends.exact import ExactCholesky
from qpbench.core._jit import compiler_version, kernel, read_only
from qpbench.core.qp import QPSnapshot
from qpbench.model.limited_task import LimitedStructure

DENSE_LIMIT = 64  # arms; above this L + V is factorised as a sparse matrix


class ConsensusFactor:
    """A factorisation of ``L + V`` (and so of its transpose) reused for every step.

    Small teams: the explicit inverse (LAPACK ``getrf``, ``getri`` once; a product per solve).
    Large teams: ``L + V`` is symmetric positive definite (a connected, pinned graph), so it is
    reordered by reverse Cuthill-McKee to a small bandwidth and factorised by a banded Cholesky: a
    solve then costs ``O(s * bandwidth)``, for a grid ``O(s^1.5)`` at worst and far less in
    practice; a general sparse LU is the fallback for an unsymmetric or wide-band matrix.
    """

    def __init__(self, consensus: np.ndarray | sp.spmatrix) -> None:
        self._source = consensus
        s = consensus.shape[0]
        sparse = sp.issparse(consensus) and s > DENSE_LIMIT
        #: ``L + V``: dense, or CSR when given sparse for a large team (no ``s x s`` array formed)
        self.matrix = sp.csr_matrix(consensus, dtype=float) if sparse else _dense(consensus)
        self.kind = "dense"
        if s <= DENSE_LIMIT:
            # The explicit inverse, from LAPACK's LU once per run: each solve is then one small
            # matrix product, cheaper than any solver call's overhead at this size; L + V is well
            # conditioned (a pinned Laplacian: cond grows like s^2 on a chain), so the product is
            # as accurate as a triangular solve to a few ulps times that.
            lu, piv, info = lapack.dgetrf(self.matrix)
            if info != 0:
                raise np.linalg.LinAlgError("L + V is singular")
            inverse, info = lapack.dgetri(lu, piv)
            self.inverse = inverse
            #: the same, row-major, for the compiled solves (every caller hands them one layout,
            #: so that each compiles once; LAPACK returns column-major)
            self.row_inverse = np.ascontiguousarray(inverse)
            return
        csr = self.matrix if sparse else sp.csr_matrix(self.matrix)
        if (abs(csr - csr.T) > 0).nnz == 0:
            perm = reverse_cuthill_mckee(csr, symmetric_mode=True)
            # the same entries, permuted, whether L + V came dense or sparse
            permuted = csr[perm][:, perm] if sparse else self.matrix[np.ix_(perm, perm)]
            rows, cols = permuted.nonzero() if sparse else np.nonzero(permuted)
            bandwidth = int(np.max(np.abs(rows - cols)))
            if bandwidth < s // 4:
                banded = np.zeros((bandwidth + 1, s))
                for k in range(bandwidth + 1):  # upper form: banded[bw - k, j] = M[j - k, j]
                    banded[bandwidth - k, k:] = permuted.diagonal(k) if sparse else np.diagonal(permuted, k)
                self._chol = cholesky_banded(banded, lower=False, check_finite=False)
                self._perm = perm
                self._inverse = np.argsort(perm)
                self.kind = "banded-cholesky"
                return
        self._splu = spla.splu(sp.csc_matrix(self.matrix))
        self.kind = "sparse-lu"

    def solve(self, rhs: np.ndarray, transpose: bool = False) -> np.ndarray:
        """``(L+V)^{-1} rhs`` or ``(L+V)'^{-1} rhs`` for an ``s x k`` right-hand side."""
        if self.kind == "dense":
            return (self.inverse.T if transpose else self.inverse) @ rhs
        if self.kind == "banded-cholesky":  # symmetric: the transpose is the same matrix
            return cho_solve_banded((self._chol, False), rhs[self._perm], check_finite=False)[self._inverse]
        return self._splu.solve(rhs, trans="T" if transpose else "N")

    def matches(self, consensus: np.ndarray | sp.spmatrix) -> bool:
        """``consensus`` is the factorised ``L + V`` (the same object, or equal entries)."""
        if consensus is self._source:
            return True
        if consensus.shape != self.matrix.shape:
            return False
        if sp.issparse(consensus) or sp.issparse(self.matrix):
            return (sp.csr_matrix(consensus) != sp.csr_matrix(self.matrix)).nnz == 0
        return np.array_equal(consensus, self.matrix)


def _dense(matrix: np.ndarray | sp.spmatrix) -> np.ndarray:
    """``matrix`` as a dense float array (a copy)."""
    return matrix.toarray().astype(float) if sp.issparse(matrix) else np.array(matrix, dtype=float)


class ExactStructured(Backend):
    """The exact solution of scheme (10) from its structure (see the module docstring).

    Needs snapshots that carry their structure and have ``P = I`` and no inequalities; for any
    other QP it falls back to :class:`~qpbench.backends.exact.ExactCholesky` (and says so in the
    solution's extras).
    """

    name = "exact-structured"
    # inequalities: the bounds and per-arm rows (torque limits) of limited steps (LimitedStructure);
    # a G x <= h that couples arms (collision rows, qpbench.model.collision) is not applicable: its
    # per-arm split would need a coupled system for the active rows and an active set over them,
    # which is not implemented (coupled_rows false)
    capabilities = Capabilities(inequalities=True, structure=True, coupled_rows=False)
    #: the factorisation of the consensus matrix ``L + V`` of the last structure
    #: (:meth:`prepare_structure`); the dynamic solvers of :mod:`qpbench.backends.neural` that
    #: share this backend's structured solve read it too
    factor: ConsensusFactor | None = None

    @classmethod
    def iteration_budget(cls, n: int, settings) -> dict:
        """A direct (KKT) solve has no iterations to cap: it runs under any budget as it is."""
        return {}

    def version(self) -> str:

        return f"scipy {scipy.__version__}, {compiler_version()}"

    def setup(self, dims: Dimensions, qp: QPSnapshot | None = None) -> None:
        super().setup(dims, qp)
        self._active = None
        self.factor = None
        self._groups = None
        if qp is not None and qp.structure is not None:
            self.prepare_structure(qp)

    def prepare_structure(self, qp: QPSnapshot) -> None:
        """Factorise ``L + V`` of ``qp``'s structure (:attr:`factor`) and keep its arms'
        sizes and joint offsets (:attr:`offsets`, ``N_i`` joints of arm ``i`` from
        ``offsets[i]``): done once per structure, when :meth:`ready_for` says it does not fit."""
        st = qp.structure
        self.factor = ConsensusFactor(st.consensus)
        self._sizes = st.joints_per_arm
        self.offsets = st.offsets

    def ready_for(self, st) -> bool:
        """The factorisation and the arm groups fit this structure (same L + V, same arms)."""
        if self.factor is None or not self.factor.matches(st.consensus):
            return False
        return st.joints_per_arm is self._sizes or st.joints_per_arm == self._sizes

    _identity_P = None  # the last P found to be the identity (the builder shares one object)

    def applies(self, qp: QPSnapshot) -> bool:
        """Whether the structured equality solve applies to ``qp``: a structure, equalities, no
        inequalities and ``P = I`` (the identity found once is recognised by identity)."""
        if qp.structure is None or qp.has_inequalities or qp.A is None:
            return False
        P = qp.P
        if P is self._identity_P:
            return True
        n = qp.n
        if sp.issparse(P):
            if P.nnz != n or not np.all(P.diagonal() == 1.0):
                return False
        elif not (P.shape == (n, n) and np.array_equal(P, np.eye(n))):
            return False
        self._identity_P = P
        return True

    def solve(self, qp: QPSnapshot, prepared=None) -> Solution:
        if isinstance(qp.structure, LimitedStructure) and qp.has_inequalities:
            return self._solve_limited(qp)
        if not self.applies(qp):
            fallback = ExactCholesky()
            sol = fallback.solve(qp, fallback.prepare(qp))
            sol.extras["fallback"] = "exact (no structure, P != I or inequalities)"
            return sol
        if not self.ready_for(qp.structure):
            self.prepare_structure(qp)
        try:
            x, theta = self.solve_kkt(qp, -qp.q, qp.b)
        except np.linalg.LinAlgError:
            return Solution(
                None, FAILED, reason="a Jacobian J_i is rank deficient (J_i J_i' singular), against Assumption 1"
            )
        return Solution(x, y_eq=theta)

    _active = None  # the per-joint active set of the previous limited step (0 free, 1 lower, 2 upper)

    def _solve_limited(self, qp: QPSnapshot) -> Solution:
        """A limited step: one exact QP per arm (:mod:`qpbench.backends._bounded`)."""
        st = qp.structure
        if qp.G is not None:
            return self._solve_rows(qp)
        if not self.ready_for(st):
            self.prepare_structure(qp)
        s, m, n = st.arms, st.task_dim, qp.n
        lb, ub = _box(qp)
        if self._active is None or self._active.size != n:
            self._active = np.zeros(n, dtype=np.int8)
        x, Lam, z, violation = np.empty(n), np.empty((s, m)), np.empty(n), np.empty(s)
        if self.factor.kind == "dense":  # small teams: the whole step in one compiled call
            y = np.empty(s * m)
            hard = st.task == "hard"
            bad, active, worst = solve_limited(
                self.factor.row_inverse,
                st.stacked,
                self.offsets,
                read_only(qp.q),
                read_only(qp.b.reshape(s, m)) if hard else _frozen(0.0, (s, m)),
                (lb, ub),
                0.0 if hard else 1.0 / st.weight,
                self._active,
                (x, Lam, z, violation, y.reshape(s, m)),
            )
            extras = {"active_set_size": active, "kkt_violation": worst}
            if bad:
                return self._infeasible(qp, violation, extras)
            return Solution(x, y_eq=y if hard else None, y_box=z, extras=extras)
        if st.task == "hard":
            D = self.factor.solve(qp.b.reshape(s, m))
            bad = bounded_arm_solves(
                st.stacked,
                self.offsets,
                read_only(qp.q),
                np.ascontiguousarray(D),
                (lb, ub),
                0.0,
                self._active,
                (x, Lam, z, violation),
            )
        else:
            bad = bounded_arm_solves(
                st.stacked,
                self.offsets,
                read_only(qp.q),
                np.zeros((s, m)),
                (lb, ub),
                1.0 / st.weight,
                self._active,
                (x, Lam, z, violation),
            )
        active = int(np.count_nonzero(self._active))
        extras = {"active_set_size": active, "kkt_violation": float(np.max(violation, initial=0.0))}
        if bad:
            return self._infeasible(qp, violation, extras)
        y = self.factor.solve(Lam, transpose=True).ravel() if st.task == "hard" else None
        return Solution(x, y_eq=y, y_box=z, extras=extras)

    _active_rows = None  # the rows of G active at the previous limited step (1 active)

    def _solve_rows(self, qp: QPSnapshot) -> Solution:
        """A limited step with rows ``G x <= h`` (torque limits): one exact QP per arm with its own
        rows (:func:`~qpbench.backends._bounded.bounded_torque_arm_solves`), when ``G`` is block
        diagonal per arm as the structure's ``ineq_offsets`` say (checked)."""
        st = qp.structure
        blocks = _row_blocks(qp.G, st.ineq_offsets, st.offsets) if st.ineq_offsets is not None else None
        if blocks is None:
            return Solution(
                None,
                FAILED,
                reason=f"{self.name}: G x <= h is not block diagonal per arm (rows ineq_offsets of the "
                "structure); only per-arm rows keep the QP split",
            )
        if not self.ready_for(st):
            self.prepare_structure(qp)
        s, m, n, R = st.arms, st.task_dim, qp.n, qp.n_ineq
        lb, ub = _box(qp)
        if self._active is None or self._active.size != n:
            self._active = np.zeros(n, dtype=np.int8)
        if self._active_rows is None or self._active_rows.size != R:
            self._active_rows = np.zeros(R, dtype=np.int8)
        hard = st.task == "hard"
        D = np.ascontiguousarray(self.factor.solve(qp.b.reshape(s, m))) if hard else np.zeros((s, m))
        x, Lam, z, zr, violation = np.empty(n), np.empty((s, m)), np.empty(n), np.empty(R), np.empty(s)
        bad = bounded_torque_arm_solves(
            st.stacked,
            self.offsets,
            read_only(qp.q),
            D,
            (lb, ub),
            0.0 if hard else 1.0 / st.weight,
            (blocks, read_only(np.asarray(st.ineq_offsets, dtype=np.int64)), read_only(qp.h)),
            (self._active, self._active_rows),
            (x, Lam, z, zr, violation),
        )
        active = int(np.count_nonzero(self._active) + np.count_nonzero(self._active_rows))
        extras = {"active_set_size": active, "kkt_violation": float(np.max(violation, initial=0.0))}
        if bad:
            self._active_rows[:] = 0
            return self._infeasible(qp, violation, extras)
        y = self.factor.solve(Lam, transpose=True).ravel() if hard else None
        return Solution(
            x, y_eq=y, y_box=z if qp.lb is not None or qp.ub is not None else None, y_ineq=zr, extras=extras
        )

    def _infeasible(self, qp: QPSnapshot, violation: np.ndarray, extras: dict) -> Solution:
        arms = [int(i) + 1 for i in np.flatnonzero(~(violation <= 1e-7))]
        self._active[:] = 0
        return Solution(
            None,
            INFEASIBLE,
            reason=f"step {qp.step}: the hard task is infeasible within the bounds for arm(s) {arms}",
            extras=extras,
        )

    def solve_kkt(
        self, qp: QPSnapshot, r1: np.ndarray, r2: np.ndarray, u: np.ndarray | None = None, w: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Solve ``Gamma [u; w] = [r1; r2]`` with ``Gamma = [[I, A'], [A, 0]]``, ``A = M Jb``
        (into ``u`` and ``w`` when given: contiguous vectors).

        ``u = r1 - A'w`` and ``A u = r2`` give ``w = (A A')^{-1} (A r1 - r2)
        = M'^{-1} (Jb Jb')^{-1} (Jb r1 - M^{-1} r2)``, so ``u = r1 - Jb' v`` with
        ``v = (Jb Jb')^{-1} (Jb r1 - M^{-1} r2)`` and ``w = M'^{-1} v``. The exact solution of the
        QP is ``(r1, r2) = (-c, b)``: ``x* = -c + Jb' v``, ``y* = w`` (``x* + c + A' y* = 0``).
        """
        st = qp.structure
        m = st.task_dim
        s = len(self._sizes)
        given_u, given_w = u, w
        u = u if u is not None and u.flags.c_contiguous else np.empty_like(r1)
        w = w if w is not None and w.flags.c_contiguous else np.empty(s * m)
        V = np.empty((s, m))
        factor = self.factor
        if factor.kind == "dense":
            ok = solve_structured_dense(
                factor.row_inverse, st.stacked, self.offsets, r1, r2.reshape(s, m), u, V, w.reshape(s, m)
            )
        else:
            ok = _arm_solves(st.stacked, self.offsets, r1, np.ascontiguousarray(factor.solve(r2.reshape(s, m))), u, V)
            w[:] = factor.solve(V, transpose=True).ravel()
        if not ok:
            raise np.linalg.LinAlgError("a J_i J_i' block is not positive definite")
        if given_u is not None and given_u is not u:
            given_u[:] = u
        if given_w is not None and given_w is not w:
            given_w[:] = w
        return u, w


@kernel
def _arm_solves(stacked, offsets, r1, W, u, V):  # pragma: no cover
    """Steps 2 and 3 of the module docstring for every arm ``i``, with ``J_i`` the ``m x n_i``
    row-major block of ``stacked`` from ``m * offsets[i]`` and ``W = M^{-1} r2`` as ``(s, m)``:
    ``V[i] = (J_i J_i')^{-1} (J_i r1_i - W[i])`` by a Cholesky factorisation of the ``m x m``
    ``J_i J_i'``, and ``u_i = r1_i - J_i' V[i]``. Returns False when a ``J_i J_i'`` is not
    positive definite (a pivot is not positive, or NaN)."""
    s, m = W.shape
    G = np.empty((m, m))
    rhs = np.empty(m)
    for i in range(s):
        start, n = offsets[i], offsets[i + 1] - offsets[i]
        base = m * start
        for a in range(m):
            acc = 0.0
            for j in range(n):
                acc += stacked[base + a * n + j] * r1[start + j]
            rhs[a] = acc - W[i, a]
            for b in range(a + 1):
                acc = 0.0
                for j in range(n):
                    acc += stacked[base + a * n + j] * stacked[base + b * n + j]
                G[a, b] = acc
        if not factor_in_place(G):
            return False
        substitute(G, rhs)
        for a in range(m):
            V[i, a] = rhs[a]
        for j in range(n):
            acc = r1[start + j]
            for a in range(m):
                acc -= stacked[base + a * n + j] * rhs[a]
            u[start + j] = acc
    return True


@kernel
def solve_structured_dense(inverse, stacked, offsets, r1, R2, u, V, w):  # pragma: no cover
    """:func:`_arm_solves` with ``W = (L + V)^{-1} R2`` and ``w = (L + V)'^{-1} V`` (both
    ``(s, m)``) as products with the explicit inverse (:class:`ConsensusFactor`, small teams)."""
    s, m = R2.shape
    W = np.zeros((s, m))
    for i in range(s):
        for k in range(s):
            a = inverse[i, k]
            if a != 0.0:
                for d in range(m):
                    W[i, d] += a * R2[k, d]
    if not _arm_solves(stacked, offsets, r1, W, u, V):
        return False
    for i in range(s):
        for d in range(m):
            w[i, d] = 0.0
    for k in range(s):
        for i in range(s):
            a = inverse[k, i]  # (L + V)'_ik
            if a != 0.0:
                for d in range(m):
                    w[i, d] += a * V[k, d]
    return True


def _box(qp: QPSnapshot) -> tuple[np.ndarray, np.ndarray]:
    """The snapshot's bounds ``(lb, ub)`` as the compiled solves take them: read-only (as a frozen
    snapshot's are, :func:`~qpbench.core._jit.read_only`), -inf and inf where it has none."""
    lb = read_only(qp.lb) if qp.lb is not None else _frozen(-np.inf, (qp.n,))
    ub = read_only(qp.ub) if qp.ub is not None else _frozen(np.inf, (qp.n,))
    return lb, ub


@functools.cache
def _frozen(value: float, shape: tuple[int, ...]) -> np.ndarray:
    """A read-only array of ``shape`` filled with ``value``, made once (what the compiled solves
    take in place of a field the snapshot does not have)."""
    out = np.full(shape, value)
    out.flags.writeable = False
    return out


def _row_blocks(G, row_offsets: np.ndarray, col_offsets: np.ndarray) -> np.ndarray | None:
    """Each arm's block of ``G`` (rows ``row_offsets[i]:row_offsets[i + 1]``, columns of its own
    joints), row-major, arm after arm; None when ``G`` has an entry outside those blocks (it is
    not block diagonal per arm) or the offsets do not fit its shape."""
    s = len(col_offsets) - 1
    if len(row_offsets) != s + 1 or row_offsets[-1] != G.shape[0] or col_offsets[-1] != G.shape[1]:
        return None
    if not sp.issparse(G):
        ok, out = _dense_row_blocks(np.asarray(G, dtype=float), np.asarray(row_offsets, dtype=np.int64), col_offsets)
        return out if ok else None
    rows = np.diff(row_offsets)
    cols = np.diff(col_offsets)
    csr = G.tocsr()
    csr.sum_duplicates()
    row_of = np.repeat(np.arange(G.shape[0]), np.diff(csr.indptr))
    arm = np.searchsorted(row_offsets, row_of, side="right") - 1
    local = csr.indices - col_offsets[arm]
    if np.any((local < 0) | (local >= cols[arm])):
        return None
    base = np.concatenate([[0], np.cumsum(rows * cols)])[:-1]
    out = np.zeros(int(np.sum(rows * cols)))
    out[base[arm] + (row_of - row_offsets[arm]) * cols[arm] + local] = csr.data
    return out


@kernel
def _dense_row_blocks(G, row_offsets, col_offsets):  # pragma: no cover
    """:func:`_row_blocks` for a dense ``G``: ``(ok, blocks)``, ok False when an entry outside
    the blocks is nonzero."""
    s = col_offsets.size - 1
    size = 0
    for i in range(s):
        size += (row_offsets[i + 1] - row_offsets[i]) * (col_offsets[i + 1] - col_offsets[i])
    out = np.empty(size)
    k = 0
    for i in range(s):
        c0, c1 = col_offsets[i], col_offsets[i + 1]
        for r in range(row_offsets[i], row_offsets[i + 1]):
            for c in range(G.shape[1]):
                v = G[r, c]
                if c0 <= c < c1:
                    out[k] = v
                    k += 1
                elif v != 0.0:
                    return False, out
    return True, out
