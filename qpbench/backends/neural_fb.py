"""``fb-znn`` and ``fb-ntznn``: zeroing neural dynamics for inequality-constrained time-varying
QPs on the perturbed Fischer-Burmeister reformulation of their KKT conditions (after Jin, Zhang,
Li and Zhang, "Modified ZNN for time-varying quadratic programming with inherent tolerance to
noises and its application to kinematic redundancy resolution of robot manipulators", IEEE
Trans. Ind. Electron. 63(11), 2016, whose model this module follows in its own notation below).

**The QP and its KKT conditions.** ``minimise 1/2 x'Px + q'x  s.t.  A x = b,  G x <= h,
lb <= x <= ub``. Every finite bound is an inequality row, so all of them read
``g(x) = Gt x - ht <= 0`` with ``Gt = [G; I_u; -I_l]`` and ``ht = [h; ub_u; -lb_l]`` (``I_u``,
``I_l``: the rows of the identity at the finite upper and lower bounds). With multipliers ``mu``
(equalities) and ``lam >= 0`` (inequalities), the KKT conditions are

    P x + q + A' mu + Gt' lam = 0,   A x - b = 0,   lam >= 0,  -g >= 0,  lam_i (-g_i) = 0.

**The perturbed Fischer-Burmeister function.** For ``eps > 0`` (units: those of ``lam`` times
those of ``g``; (rad/s^2)^2 for scheme (10))

    phi_eps(a, b) = a + b - sqrt(a^2 + b^2 + 2 eps),

and ``phi_eps(a, b) = 0`` holds exactly when ``a > 0, b > 0, a b = eps``: squaring
``a + b = sqrt(a^2 + b^2 + 2 eps)`` (whose right side is positive, so ``a + b > 0``) gives
``2 a b = 2 eps``, so ``a`` and ``b`` have one sign, which is ``+``. Applied to ``(lam, -g)``
row by row, the complementarity conditions become the smooth equations
``phi_eps(lam_i, -g_i(x)) = 0``: at a zero, **every multiplier is positive, every inequality
strictly satisfied, and the complementarity gap is exactly** ``lam_i (-g_i) = eps`` (the central
path of an interior-point method at ``eps``). The KKT map of ``y = (x, mu, lam)`` is

    F(y, t) = [P x + q + A' mu + Gt' lam;  A x - b;  phi_eps(lam, h_t - Gt x)],

with Jacobian ``J = dF/dy = [[P, A', Gt'], [A, 0, 0], [-D_b Gt, 0, D_a]]``,
``D_a = diag(1 - a/r)``, ``D_b = diag(1 - b/r)``, ``r = sqrt(a^2 + b^2 + 2 eps)``, both in
``(0, 2)``. ``J`` is nonsingular when ``P`` is positive definite on the null space of ``A`` and
``A`` has full row rank (``J dy = 0`` gives ``dlam = D_a^-1 D_b Gt dx``, then
``dx'(P + Gt' D_a^-1 D_b Gt) dx = 0`` with ``A dx = 0``, so ``dx = 0``, ``dlam = 0``, ``dmu = 0``),
as for scheme (10) with its limits.

**The residual bound.** Let ``(x*, mu*, lam*)`` be a KKT point and ``(x_e, mu_e, lam_e)`` a zero
of ``F``; ``k`` the number of inequality rows. Subtracting the stationarity rows and multiplying
by ``dx = x_e - x*`` (``A dx = 0``, ``Gt dx = g_e - g*``)::

    dx' P dx = -(g_e - g*)'(lam_e - lam*) = k eps + g_e' lam* + g*' lam_e <= k eps,

since ``g_e' lam_e = -k eps``, ``g*' lam* = 0`` and ``g_e, g* <= 0 <= lam_e, lam*``. So
``||x_e - x*||_2 <= sqrt(k eps / sigma_min(P))``: the smoothing costs at most ``O(sqrt(eps))``
(``O(eps)`` where strict complementarity holds; ``sqrt(eps)`` is reached where an inequality
changes between active and inactive, ``lam* = g* = 0``). The zero is strictly feasible, so a
converged state never violates an inequality.

**The dynamics.** (``n(t)``: noise injected in error space, where qpbench's other neural solvers
put it, :mod:`qpbench.backends.neural`.)

- ``fb-znn``, the zeroing dynamics ``dF/dt = -gamma F``, i.e. ``J y_dot = -gamma F - dF/dt|_y +
  n(t)`` (``dF/dt|_y``: the time derivative of the QP's data at fixed ``y``). With constant
  noise ``n`` the residual settles at ``F = n / gamma``.
- ``fb-ntznn``, the noise-tolerant (modified) model ``dF/dt = -gamma F - lambda int_0^t F``:
  ``J y_dot = -gamma F - lambda I - dF/dt|_y + n(t)``, ``dI/dt = F``. With constant noise the
  residual obeys ``F'' + gamma F' + lambda F = 0`` and goes to zero (``I -> n / lambda``);
  ``lambda = gamma^2 / 4`` (the default) damps it critically.

**The discretisation** is that of :mod:`qpbench.backends.neural`: the QP of step ``k`` is held
over the control period ``tau``; ``dF/dt|_y`` is a backward difference of ``F`` at the current
``y`` against the QPs of steps ``k-1`` (first order, ``O(tau)``) and ``k-2`` (second order,
``O(tau^2)``), zero at the first step; ``s = (y, I)`` advances by Euler (``s_{k+1} = s_k +
tau s_dot_k``) or the four-instant formula (``s_{k+1} = tau s_dot_k + 3/2 s_k - s_{k-1} + 1/2
s_{k-2}``, truncation ``O(tau^3)``; Euler for the first two steps). When the set of rows changes
(a bound appearing or disappearing), the differences and the formula's history restart.

**The compiled step** (setting ``compiled``, default true). On a QP of scheme (10) with bounds
only (``P = I``, ``A = M Jb`` with ``M = (L + V) kron I_m`` and ``Jb = blkdiag(J_i)`` from the
snapshot's structure, no ``G``), the rows are ``Gt = [I_U; -I_L]`` and ``J y_dot = r`` is solved
through the structure, in O(s) work: the last block row gives ``dlam = D_a^{-1} (r_3 + D_b Gt
dx)``, which leaves ``H dx + A' dmu = r_1 - Gt' D_a^{-1} r_3``, ``A dx = r_2`` with ``H = I + Gt'
D_a^{-1} D_b Gt`` *diagonal* (each bounded joint adds ``D_b/D_a > 0``); then, as in
``exact-structured`` with ``H`` for ``I`` (``A H^{-1} A' = M (Jb H^{-1} Jb') M'``),
``v_i = (J_i H_i^{-1} J_i')^{-1} (J_i H_i^{-1} r1_i - [M^{-1} r_2]_i)`` per arm,
``dx_i = H_i^{-1} (r1_i - J_i' v_i)`` and ``dmu = M'^{-1} v``. The residuals use the same
structure (``A x = M (Jb x)``, ``A' mu = Jb' (M' mu)``). Up to 64 arms the whole step
(residuals, differences, bracket, solve, update) is one compiled call with the explicit
``(L + V)^{-1}``; above, the same kernels run around the banded factor's solves
(:class:`qpbench.backends.structured.ConsensusFactor`). The result is the dense step's to
rounding (the tests hold them to 1e-10 relative on the pentagram and pentagram-limited
sequences; measured up to 1.3e-12). Any other QP (rows ``G x <= h``, ``P != I``, no structure),
and a step whose block ``J_i H_i^{-1} J_i'`` is not positive definite in floating point (a
diverging state, ``H`` overflowing), takes the dense step: one LU of the densified ``J``
(LAPACK).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import scipy
import scipy.linalg as la
import scipy.sparse as sp

from qpbench.backends import create_backend
from qpbench.backends._cholesky import factor_in_place, substitute
from qpbench.backends.base import Backend, Capabilities, Dimensions, Solution
from qpbench.backends.neural import DynamicBackend, advance, check_common_settings, missing_period
from qpbench.backends.structured import ConsensusFactor
from qpbench.core._jit import compiler_version, kernel
from qpbench.core.qp import QPSnapshot, dense
from qpbench.core.version import __version__

_NO_NOISE = np.zeros(0)  # the noise of the compiled step when none is injected
_NO_ROWS = np.zeros(0, dtype=np.int64)  # no bound rows


class Rows:
    """The inequality rows ``Gt x <= ht`` of one QP (its ``G`` rows, then its finite upper
    bounds, then its finite lower bounds), and the QP's dense data."""

    def __init__(self, qp: QPSnapshot) -> None:
        n = qp.n
        self.n, self.m = n, qp.n_eq
        self.P = dense(qp.P)
        self.q = qp.q
        self.A = dense(qp.A) if qp.A is not None else np.zeros((0, n))
        self.b = qp.b if qp.b is not None else np.zeros(0)
        G = dense(qp.G) if qp.G is not None else np.zeros((0, n))
        h = qp.h if qp.h is not None else np.zeros(0)
        self.upper = np.flatnonzero(np.isfinite(qp.ub)) if qp.ub is not None else np.zeros(0, dtype=int)
        self.lower = np.flatnonzero(np.isfinite(qp.lb)) if qp.lb is not None else np.zeros(0, dtype=int)
        self.n_ineq = G.shape[0]
        eye = np.eye(n)
        self.Gt = np.vstack([G, eye[self.upper], -eye[self.lower]])
        self.ht = np.concatenate(
            [h, qp.ub[self.upper] if qp.ub is not None else [], -qp.lb[self.lower] if qp.lb is not None else []]
        )
        self.k = self.Gt.shape[0]
        self.size = n + self.m + self.k
        self.key = (n, self.m, self.n_ineq, self.upper.tobytes(), self.lower.tobytes())

    def slack(self, x: np.ndarray) -> np.ndarray:
        """``-g(x) = ht - Gt x``."""
        return self.ht - self.Gt @ x

    def residual(self, y: np.ndarray, eps: float) -> np.ndarray:
        """``F(y)`` of the module docstring."""
        n, m = self.n, self.m
        x, mu, lam = y[:n], y[n : n + m], y[n + m :]
        out = np.empty(self.size)
        out[:n] = self.P @ x + self.q + self.A.T @ mu + self.Gt.T @ lam
        out[n : n + m] = self.A @ x - self.b
        out[n + m :] = fischer_burmeister(lam, self.slack(x), eps)
        return out

    def jacobian(self, y: np.ndarray, eps: float) -> np.ndarray:
        """``J = dF/dy`` of the module docstring."""
        n, m = self.n, self.m
        x, lam = y[:n], y[n + m :]
        da, db = fischer_burmeister_slopes(lam, self.slack(x), eps)
        J = np.zeros((self.size, self.size))
        J[:n, :n] = self.P
        J[:n, n : n + m] = self.A.T
        J[:n, n + m :] = self.Gt.T
        J[n : n + m, :n] = self.A
        J[n + m :, :n] = -db[:, None] * self.Gt
        J[n + m :, n + m :] = np.diag(da)
        return J

    def duals(self, y: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
        """``(y_eq, y_ineq, y_box)`` in qpsolvers' signs (``P x + q + A'y_eq + G'y_ineq + y_box =
        0``): ``mu``, the ``G`` rows' ``lam``, and the upper minus the lower bounds' ``lam``."""
        n, m, ni = self.n, self.m, self.n_ineq
        lam = y[n + m :]
        y_box = None
        if self.upper.size or self.lower.size:
            y_box = np.zeros(n)
            y_box[self.upper] += lam[ni : ni + self.upper.size]
            y_box[self.lower] -= lam[ni + self.upper.size :]
        return (y[n : n + m].copy() if m else None), (lam[:ni].copy() if ni else None), y_box


def fischer_burmeister(a: np.ndarray, b: np.ndarray, eps: float) -> np.ndarray:
    """``phi_eps(a, b) = a + b - sqrt(a^2 + b^2 + 2 eps)`` elementwise; where ``a + b > 0`` as
    ``2 (a b - eps) / (a + b + r)`` (the same number, without the cancellation)."""
    r = np.sqrt(a * a + b * b + 2.0 * eps)
    s = a + b
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(s > 0, 2.0 * (a * b - eps) / (s + r), s - r)


def fischer_burmeister_slopes(a: np.ndarray, b: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """``(d phi/da, d phi/db) = (1 - a/r, 1 - b/r)``, each in ``(0, 2)`` for ``eps > 0``, with
    ``r - a = (b^2 + 2 eps) / (r + a)`` for ``a > 0`` (and the same for ``b``) against cancellation."""
    r = np.sqrt(a * a + b * b + 2.0 * eps)
    with np.errstate(divide="ignore", invalid="ignore"):
        ra = np.where(a > 0, (b * b + 2.0 * eps) / (r + a), r - a)
        rb = np.where(b > 0, (a * a + 2.0 * eps) / (r + b), r - b)
    return ra / r, rb / r


def smoothed_zero(qp: QPSnapshot, eps: float, start: np.ndarray | None = None, iterations: int = 100) -> np.ndarray:
    """The zero ``y = (x, mu, lam)`` of ``F`` for one QP by Newton's method with backtracking on
    ``||F||`` (from ``start``, else ``x = 0, mu = 0, lam = 1``), to round-off."""
    rows = Rows(qp)
    y = np.zeros(rows.size) if start is None else np.array(start, dtype=float)
    if start is None:
        y[rows.n + rows.m :] = 1.0
    F = rows.residual(y, eps)
    norm = np.linalg.norm(F)
    for _ in range(iterations):
        step = la.solve(rows.jacobian(y, eps), F, check_finite=False)
        t = 1.0
        while True:
            trial = y - t * step
            Ft = rows.residual(trial, eps)
            if np.linalg.norm(Ft) < (1 - 1e-4 * t) * norm or t < 1e-10:
                break
            t *= 0.5
        if np.linalg.norm(Ft) >= norm:
            break
        y, F, norm = trial, Ft, np.linalg.norm(Ft)
    return y


class _FischerBurmeisterDynamics(Backend):
    """Shared machinery of ``fb-znn`` and ``fb-ntznn`` (the module docstring).

    Settings: ``gamma`` (1/s, default 500), ``epsilon`` (the smoothing ``eps``, default 1e-4),
    ``discretisation`` (``euler``, ``four-instant``), ``difference_order`` (1 or 2),
    ``initial`` (``zero``: ``x = 0, mu = 0, lam = 0``; ``exact``: the zero of ``F`` of the first
    QP, by Newton's method from an exact solve), ``noise`` (a table ``{kind, amplitude, seed}``
    added in error space), ``period`` (s; only when not run by qpbench's loops, which give it),
    ``compiled`` (default true: the compiled step through the scheme's structure where it applies,
    module docstring; false: the dense step always).
    """

    capabilities = Capabilities(inequalities=True, dynamic=True, structure=True)
    COMMON: dict[str, Any] = {
        "gamma": 500.0,
        "epsilon": 1.0e-4,
        "discretisation": "euler",
        "difference_order": 1,
        "initial": "zero",
        "noise": {},
        "period": None,
        "compiled": True,
    }
    SETTING_TYPES = {"period": (int, float, type(None))}
    _integral = False  # fb-ntznn carries the integral I of F

    def __init__(self, **settings: Any) -> None:
        super().__init__(**settings)
        self.settings = {**self.COMMON, **self.settings}
        s = self.settings
        check_common_settings(self.name, s)
        if not float(s["epsilon"]) > 0:
            raise ValueError(f"{self.name}: epsilon must be positive, got {s['epsilon']!r}")
        if not float(s["gamma"]) > 0:
            raise ValueError(f"{self.name}: gamma must be positive, got {s['gamma']!r}")
        self._reset()

    # the settings are DEFAULTS and COMMON, as for the equality-only neural solvers
    known_settings = DynamicBackend.__dict__["known_settings"]
    setting_defaults = DynamicBackend.__dict__["setting_defaults"]

    def version(self) -> str:
        return (
            f"qpbench {__version__} ({self.settings['discretisation']}), scipy {scipy.__version__}, "
            f"{compiler_version()}"
        )

    def _reset(self) -> None:
        self._states: list[np.ndarray] = []  # s_k, s_{k-1}, s_{k-2}, newest first (one row layout)
        self._previous: list[Rows | StructuredRows] = []  # the rows of the QPs of steps k-1, k-2 (same layout)
        self._tau: float | None = None
        self._consensus = None  # (L + V as given, its ConsensusFactor, its CSR rows) of the compiled path
        self._identity_P = None  # the last P found to be the identity (the builder shares one object)
        self._sizes, self._offsets = None, None  # the joints per arm of the compiled path, and their offsets

    def _structured_rows(self, qp: QPSnapshot) -> StructuredRows | None:
        """The QP's rows for the compiled step (:class:`StructuredRows`), when it applies: the
        ``compiled`` setting, the scheme's structure, ``P = I``, equality rows and no ``G``."""
        st = qp.structure
        if not self.settings["compiled"] or st is None or qp.G is not None or qp.A is None:
            return None
        sizes = getattr(st, "joints_per_arm", None)
        if sizes is None or not hasattr(st, "stacked"):
            return None
        if sizes is not self._sizes and sizes != self._sizes:  # the arms' joint offsets, kept for the run
            self._sizes, self._offsets = sizes, np.asarray(st.offsets, dtype=np.int64)
        n = qp.n
        if qp.A.shape[0] != len(sizes) * st.task_dim or n != self._offsets[-1]:
            return None
        P = qp.P
        if P is not self._identity_P:
            if sp.issparse(P):
                if P.shape != (n, n) or P.nnz != n or not np.all(P.diagonal() == 1.0):
                    return None
            elif not (P.shape == (n, n) and np.array_equal(P, np.eye(n))):
                return None
            self._identity_P = P
        cached = self._consensus
        if cached is None or not cached[1].matches(st.consensus):
            factor = ConsensusFactor(st.consensus)
            csr = sp.csr_matrix(factor.matrix)
            csr.sort_indices()
            cached = self._consensus = (
                st.consensus,
                factor,
                (csr.indptr.astype(np.int64), csr.indices.astype(np.int64), csr.data.astype(float)),
            )
        return StructuredRows(qp, cached[2], self._offsets)

    def setup(self, dims: Dimensions, qp: QPSnapshot | None = None) -> None:
        super().setup(dims, qp)
        self._reset()
        self._tau = dims.period if dims.period is not None else self.settings["period"]

    def _gains(self) -> tuple[float, float]:
        return float(self.settings["gamma"]), 0.0

    def _start(self, qp: QPSnapshot, rows: Rows, eps: float) -> np.ndarray:
        y = np.zeros(rows.size)
        if self.settings["initial"] == "exact":
            name = "exact-structured" if qp.structure is not None and qp.G is None else "qpsolvers:daqp"
            backend = create_backend(name)
            sol = backend.solve(qp, backend.prepare(qp))
            if sol.ok:
                n, m, ni = rows.n, rows.m, rows.n_ineq
                y[:n] = sol.x
                if m and sol.y_eq is not None:
                    y[n : n + m] = sol.y_eq
                lam = np.full(rows.k, math.sqrt(eps))
                if ni and sol.y_ineq is not None:
                    lam[:ni] = np.maximum(sol.y_ineq, lam[:ni])
                if sol.y_box is not None:
                    u = ni + rows.upper.size
                    lam[ni:u] = np.maximum(sol.y_box[rows.upper], lam[ni:u])
                    lam[u:] = np.maximum(-sol.y_box[rows.lower], lam[u:])
                y[n + m :] = lam
            y = smoothed_zero(qp, eps, y)
        return y

    def solve(self, qp: QPSnapshot, prepared=None) -> Solution:
        tau = self._tau
        failed = missing_period(self.name, tau)
        if failed is not None:
            return failed
        eps = float(self.settings["epsilon"])
        rows = self._structured_rows(qp) or Rows(qp)
        size = rows.size
        if self._previous and self._previous[0].key != rows.key:
            # the rows changed: carry x (and mu), restart lam, the differences and the history
            old = self._states[0]
            n, m = rows.n, rows.m
            restart = np.zeros(self._state_size(size))
            if self._previous[0].n == n and self._previous[0].m == m:
                restart[: n + m] = old[: n + m]
            self._states, self._previous = [restart], []
        if not self._states:
            state = np.zeros(self._state_size(size))
            state[:size] = self._start(qp, rows, eps)
            self._states = [state]
        if isinstance(rows, StructuredRows):
            if all(isinstance(r, StructuredRows) for r in self._previous):
                sol = self._compiled_solve(qp, rows, eps, tau)
                if sol is not None:
                    return sol
            # after a QP of the other kind, or a block J_i H_i^-1 J_i' not positive definite in
            # floating point (H's entries overflow on a diverging state): the dense step
            rows = Rows(qp)
        state = self._states[0]
        y = state[:size]
        F = rows.residual(y, eps)
        # -dF/dt at fixed y by a backward difference over the QPs seen so far
        previous = self._previous
        if not previous:
            feed = np.zeros(size)
        elif self.settings["difference_order"] == 2 and len(previous) >= 2:
            feed = (4.0 * previous[0].residual(y, eps) - 3.0 * F - previous[1].residual(y, eps)) / (2.0 * tau)
        else:
            feed = (previous[0].residual(y, eps) - F) / tau
        gamma, lam_gain = self._gains()
        rhs = feed - gamma * F
        if self._integral:
            rhs -= lam_gain * state[size:]
        if self.noise is not None:
            rhs += self.noise.sample(qp.t, qp.step, size)
        rate = np.empty(state.size)
        rate[:size] = la.solve(rows.jacobian(y, eps), rhs, check_finite=False)
        if self._integral:
            rate[size:] = F  # dI/dt = F
        four_instant = self.settings["discretisation"] == "four-instant" and len(self._states) >= 3
        s0, s1, s2 = self._states[:3] if four_instant else (state, state, state)
        new = np.empty_like(state)
        advance(tau, rate, s0, s1, s2, four_instant, new)
        self._states = [new, *self._states[:2]]
        self._previous = [rows, *previous[:1]]
        y_eq, y_ineq, y_box = rows.duals(y)
        n, m = rows.n, rows.m
        slack = rows.slack(y[:n])
        gap = y[n + m :] * slack
        return Solution(
            y[:n].copy(),
            y_eq=y_eq,
            y_ineq=y_ineq,
            y_box=y_box,
            iterations=1,
            extras={
                "residual": float(np.linalg.norm(F)),
                "complementarity_gap_max": float(np.max(np.abs(gap - eps))) if gap.size else 0.0,
            },
        )

    def _state_size(self, size: int) -> int:
        return 2 * size if self._integral else size

    def _compiled_solve(self, qp: QPSnapshot, rows: StructuredRows, eps: float, tau: float) -> Solution | None:
        """The step of :meth:`solve` through the structure (module docstring, "The compiled
        step"): one compiled call for a small team (:func:`_fb_dense_step`), the same kernels
        around the consensus factor's solves for a large one. None (nothing changed) when a
        block ``J_i H_i^{-1} J_i'`` is not positive definite in floating point."""
        state, previous = self._states[0], self._previous
        if not previous:
            mode, r1, r2 = 0, rows, rows
        elif self.settings["difference_order"] == 2 and len(previous) >= 2:
            mode, r1, r2 = 2, previous[0], previous[1]
        else:
            mode, r1, r2 = 1, previous[0], previous[0]
        gamma, lam_gain = self._gains()
        four_instant = self.settings["discretisation"] == "four-instant" and len(self._states) >= 3
        s0, s1, s2 = self._states[:3] if four_instant else (state, state, state)
        noise = self.noise.sample(qp.t, qp.step, rows.size) if self.noise is not None else _NO_NOISE
        n, m = rows.n, rows.m
        y_box = np.empty(n if rows.k else 0)
        factor = self._consensus[1]
        graph, bounds = (rows.offsets, *rows.consensus), (rows.upper, rows.lower)
        data = tuple((r.stacked, r.q, r.b, r.ht) for r in (rows, r1, r2))
        dynamics = (mode, tau, gamma, lam_gain, self._integral)
        if factor.kind == "dense":
            new, norm, gap, ok = _fb_dense_step(
                graph, factor.inverse, bounds, eps, data, dynamics, noise, (s0, s1, s2), four_instant, y_box
            )
        else:
            F, rhs, norm, gap = _fb_rhs(graph, bounds, eps, data, dynamics, noise, s0, y_box)
            size, k = rows.size, rows.k
            h, r1v, Da, Db = np.empty(n), np.empty(n), np.empty(k), np.empty(k)
            _eliminate(s0, rows.ht, rows.upper, rows.lower, eps, rhs, n, m, h, r1v, Da, Db)
            s_, d_ = rows.offsets.size - 1, m // (rows.offsets.size - 1)
            W = np.ascontiguousarray(factor.solve(rhs[n : n + m].reshape(s_, d_)))
            rate, V = np.empty(state.size), np.empty((s_, d_))
            ok = _weighted_arm_solves(rows.stacked, rows.offsets, h, r1v, W, rate[:n], V)
            rate[n : n + m] = factor.solve(V, transpose=True).ravel()
            _back_substitute(rhs, rows.upper, rows.lower, Da, Db, n, m, rate)
            if self._integral:
                rate[size:] = F
            new = np.empty_like(state)
            advance(tau, rate, s0, s1, s2, four_instant, new)
        if not ok:
            return None
        self._states = [new, *self._states[:2]]
        self._previous = [rows, *previous[:1]]
        return Solution(
            state[:n].copy(),
            y_eq=state[n : n + m].copy() if m else None,
            y_box=y_box if rows.k else None,
            iterations=1,
            extras={"residual": float(norm), "complementarity_gap_max": float(gap)},
        )


class FischerBurmeisterZNN(_FischerBurmeisterDynamics):
    """``fb-znn``: the zeroing dynamics ``dF/dt = -gamma F`` on the perturbed Fischer-Burmeister
    KKT map (module docstring); settings of :class:`_FischerBurmeisterDynamics`."""

    name = "fb-znn"
    DEFAULTS: dict[str, Any] = {}


class FischerBurmeisterNTZNN(_FischerBurmeisterDynamics):
    """``fb-ntznn``: the noise-tolerant model ``dF/dt = -gamma F - lambda int F`` (module
    docstring). Settings: ``integral_gain`` (``lambda``, 1/s^2; default None, meaning
    ``gamma^2 / 4``, critical damping) and those of :class:`_FischerBurmeisterDynamics`."""

    name = "fb-ntznn"
    DEFAULTS: dict[str, Any] = {"integral_gain": None}
    SETTING_TYPES = {**_FischerBurmeisterDynamics.SETTING_TYPES, "integral_gain": (int, float, type(None))}
    _integral = True

    def _gains(self) -> tuple[float, float]:
        gamma = float(self.settings["gamma"])
        lam = self.settings["integral_gain"]
        return gamma, gamma * gamma / 4.0 if lam is None else float(lam)


class StructuredRows:
    """The inequality rows of one QP of scheme (10) with bounds only (``P = I``, ``A = M Jb``,
    no ``G``; :mod:`qpbench.core.structure`) as the compiled step takes them: the finite upper
    bounds ``upper`` (joint indices), then the finite lower bounds ``lower``, with
    ``ht = [ub_U; -lb_L]`` (rad/s^2), and the QP's ``q``, ``b`` and stacked Jacobians; the
    products with ``A`` go through the structure (``consensus``: ``L + V`` as CSR rows, shared
    by the run). Attributes as :class:`Rows` (``n``, ``m``, ``n_ineq = 0``, ``k``, ``size``,
    ``key``)."""

    def __init__(
        self, qp: QPSnapshot, consensus: tuple[np.ndarray, np.ndarray, np.ndarray], offsets: np.ndarray
    ) -> None:
        st = qp.structure
        n = qp.n
        self.n, self.m, self.n_ineq = n, qp.A.shape[0], 0
        self.q, self.b = qp.q, qp.b
        self.stacked, self.offsets = st.stacked, offsets
        self.consensus = consensus
        if qp.lb is None and qp.ub is None:
            self.upper = self.lower = _NO_ROWS
            self.ht = _NO_NOISE
        else:
            self.upper, self.lower, self.ht = _bound_rows(
                _NO_NOISE if qp.lb is None else qp.lb, _NO_NOISE if qp.ub is None else qp.ub
            )
        self.k = self.ht.size
        self.size = n + self.m + self.k
        self.key = (n, self.m, 0, self.upper.tobytes(), self.lower.tobytes())

    def residual(self, y: np.ndarray, eps: float) -> np.ndarray:
        """``F(y)`` of the module docstring (:func:`_structured_residual`)."""
        out = np.empty(self.size)
        _structured_residual(
            (self.offsets, *self.consensus),
            (self.upper, self.lower),
            (self.stacked, self.q, self.b, self.ht),
            y,
            eps,
            out,
        )
        return out


@kernel
def _bound_rows(lb, ub):  # pragma: no cover
    """The rows of the finite bounds (either array empty when absent): ``upper`` (the joints
    with a finite ``ub``, increasing), ``lower`` (those with a finite ``lb``) and ``ht = [ub_U;
    -lb_L]``, as :class:`Rows` orders them."""
    nu = nl = 0
    for j in range(ub.size):
        nu += np.isfinite(ub[j])
    for j in range(lb.size):
        nl += np.isfinite(lb[j])
    upper, lower, ht = np.empty(nu, np.int64), np.empty(nl, np.int64), np.empty(nu + nl)
    r = 0
    for j in range(ub.size):
        if np.isfinite(ub[j]):
            upper[r], ht[r] = j, ub[j]
            r += 1
    for j in range(lb.size):
        if np.isfinite(lb[j]):
            lower[r - nu], ht[r] = j, -lb[j]
            r += 1
    return upper, lower, ht


@kernel
def _phi(a, b, eps):  # pragma: no cover
    """:func:`fischer_burmeister` for one pair."""
    r = np.sqrt(a * a + b * b + 2.0 * eps)
    s = a + b
    return 2.0 * (a * b - eps) / (s + r) if s > 0 else s - r


@kernel
def _phi_slopes(a, b, eps):  # pragma: no cover
    """:func:`fischer_burmeister_slopes` for one pair: ``(1 - a/r, 1 - b/r)``."""
    r = np.sqrt(a * a + b * b + 2.0 * eps)
    ra = (b * b + 2.0 * eps) / (r + a) if a > 0 else r - a
    rb = (a * a + 2.0 * eps) / (r + b) if b > 0 else r - b
    return ra / r, rb / r


@kernel
def _structured_residual(graph, bounds, data, y, eps, out):  # pragma: no cover
    """``F(y)`` (module docstring) of a QP with ``P = I``, ``A = M Jb`` (``M = (L + V) kron
    I_m``; ``graph = (offsets, lv_ptr, lv_idx, lv_val)``: ``L + V`` as CSR rows, ``J_i`` the
    ``m x n_i`` row-major block of ``stacked`` from ``m * offsets[i]``) and the rows ``[I_U; -I_L]
    x <= ht`` (``bounds = (upper, lower)``), the step's ``data = (stacked, q, b, ht)``, into
    ``out``: ``[x + q + Jb'(L + V)' mu + Gt' lam;  (L + V)(Jb x) - b;  phi_eps(lam, ht - Gt x)]``."""
    offsets, lv_ptr, lv_idx, lv_val = graph
    upper, lower = bounds
    stacked, q, b, ht = data
    n, mt = q.size, b.size
    s = offsets.size - 1
    m = mt // s
    nu, nl = upper.size, lower.size
    T = np.zeros((s, m))  # (L + V)' mu
    for i in range(s):
        for j in range(lv_ptr[i], lv_ptr[i + 1]):
            k, v = lv_idx[j], lv_val[j]
            for d in range(m):
                T[k, d] += v * y[n + m * i + d]
    Z = np.empty((s, m))  # Jb x
    for i in range(s):
        lo, hi = offsets[i], offsets[i + 1]
        ni, base = hi - lo, m * lo
        for d in range(m):
            acc = 0.0
            for j in range(ni):
                acc += stacked[base + d * ni + j] * y[lo + j]
            Z[i, d] = acc
        for j in range(ni):
            acc = 0.0
            for d in range(m):
                acc += stacked[base + d * ni + j] * T[i, d]
            out[lo + j] = y[lo + j] + q[lo + j] + acc
    if nu + nl:
        t = np.zeros(n)  # Gt' lam
        for r in range(nu):
            t[upper[r]] += y[n + mt + r]
        for r in range(nl):
            t[lower[r]] -= y[n + mt + nu + r]
        for j in range(n):
            out[j] += t[j]
    for i in range(s):
        for d in range(m):
            acc = 0.0
            for j in range(lv_ptr[i], lv_ptr[i + 1]):
                acc += lv_val[j] * Z[lv_idx[j], d]
            out[n + m * i + d] = acc - b[m * i + d]
    for r in range(nu):
        out[n + mt + r] = _phi(y[n + mt + r], ht[r] - y[upper[r]], eps)
    for r in range(nl):
        out[n + mt + nu + r] = _phi(y[n + mt + nu + r], ht[nu + r] + y[lower[r]], eps)


@kernel
def _fb_rhs(graph, bounds, eps, data, dynamics, noise, state, y_box):  # pragma: no cover
    """At ``y = state[:size]``: ``F`` (:func:`_structured_residual`; ``graph``, ``bounds`` as
    there, ``data = (QP_k, QP_{k-1}, QP_{k-2})`` each ``(stacked, q, b, ht)``), the feed
    ``-dF/dt|_y`` by ``mode`` (0 none; 1 first order ``(F_1 - F) / tau``; 2 second order ``(4 F_1 -
    3 F - F_2) / (2 tau)``, ``F_j`` the residual of ``y`` against the QP of step ``k - j``) and the
    right-hand side of the Newton system ``feed - gamma F - lambda I + n`` (``dynamics = (mode,
    tau, gamma, lambda, integral)``; ``- lambda I`` when ``integral``, from ``state[size:]``; ``n``
    the noise, none when empty). Fills ``y_box`` (``lam`` of the upper minus that of the lower bounds, when
    it is not empty). Returns ``(F, rhs, ||F||_2, max |lam (-g) - eps|)``."""
    upper, lower = bounds
    current, first, second = data
    q, b, ht = current[1], current[2], current[3]
    mode, tau, gamma, lam_gain, integral = dynamics
    n, mt, nu = q.size, b.size, upper.size
    size = n + mt + upper.size + lower.size
    y = state[:size]
    F = np.empty(size)
    _structured_residual(graph, bounds, current, y, eps, F)
    rhs = np.empty(size)
    if mode == 0:
        for i in range(size):
            rhs[i] = 0.0
    else:
        F1 = np.empty(size)
        _structured_residual(graph, bounds, first, y, eps, F1)
        if mode == 1:
            for i in range(size):
                rhs[i] = (F1[i] - F[i]) / tau
        else:
            F2 = np.empty(size)
            _structured_residual(graph, bounds, second, y, eps, F2)
            for i in range(size):
                rhs[i] = (4.0 * F1[i] - 3.0 * F[i] - F2[i]) / (2.0 * tau)
    squares = 0.0
    for i in range(size):
        squares += F[i] * F[i]
        rhs[i] = rhs[i] - gamma * F[i]
        if integral:
            rhs[i] -= lam_gain * state[size + i]
        if noise.size:
            rhs[i] += noise[i]
    gap = 0.0
    for r in range(nu + lower.size):
        j = upper[r] if r < nu else lower[r - nu]
        slack = ht[r] - y[j] if r < nu else ht[r] + y[j]
        gap = max(gap, abs(y[n + mt + r] * slack - eps))
    if y_box.size:
        for j in range(n):
            y_box[j] = 0.0
        for r in range(nu):
            y_box[upper[r]] += y[n + mt + r]
        for r in range(lower.size):
            y_box[lower[r]] -= y[n + mt + nu + r]
    return F, rhs, np.sqrt(squares), gap


@kernel
def _eliminate(y, ht, upper, lower, eps, rhs, n, mt, h, r1, Da, Db):  # pragma: no cover
    """The inequality rows of ``J dy = rhs`` eliminated (module docstring, ``J``): ``dlam =
    (rhs3 + D_b Gt dx) / D_a`` leaves ``H dx + A' dmu = r1``, ``A dx = rhs2`` with ``H = I + Gt'
    D_a^-1 D_b Gt`` diagonal (``h``) and ``r1 = rhs1 - Gt' D_a^-1 rhs3``; ``Da``, ``Db`` receive
    the slopes of the rows (:func:`_phi_slopes` at ``(lam, ht - Gt x)``)."""
    nu = upper.size
    for j in range(n):
        h[j] = 1.0
        r1[j] = rhs[j]
    for r in range(nu + lower.size):
        j = upper[r] if r < nu else lower[r - nu]
        slack = ht[r] - y[j] if r < nu else ht[r] + y[j]
        da, db = _phi_slopes(y[n + mt + r], slack, eps)
        Da[r], Db[r] = da, db
        h[j] += db / da
        if r < nu:
            r1[j] -= rhs[n + mt + r] / da
        else:
            r1[j] += rhs[n + mt + r] / da


@kernel
def _weighted_arm_solves(stacked, offsets, h, r1, W, dx, V):  # pragma: no cover
    """Per arm ``i``, with ``W = M^{-1} rhs2`` as ``(s, m)`` and ``H_i = diag(h_i)``:
    ``V[i] = (J_i H_i^{-1} J_i')^{-1} (J_i H_i^{-1} r1_i - W[i])`` (a Cholesky of the ``m x m``
    block) and ``dx_i = H_i^{-1} (r1_i - J_i' V[i])``: the solution of ``H dx + A' dmu = r1``,
    ``A dx = rhs2`` is this ``dx`` with ``dmu = M'^{-1} V`` (``A = M Jb``, as in
    :meth:`qpbench.backends.structured.ExactStructured.solve_kkt` with ``H = I``). False when a
    block is not positive definite."""
    s, m = W.shape
    G = np.empty((m, m))
    rhs = np.empty(m)
    for i in range(s):
        lo, ni = offsets[i], offsets[i + 1] - offsets[i]
        base = m * lo
        for a in range(m):
            acc = 0.0
            for j in range(ni):
                acc += stacked[base + a * ni + j] * r1[lo + j] / h[lo + j]
            rhs[a] = acc - W[i, a]
            for c in range(a + 1):
                acc = 0.0
                for j in range(ni):
                    acc += stacked[base + a * ni + j] * stacked[base + c * ni + j] / h[lo + j]
                G[a, c] = acc
        if not factor_in_place(G):
            return False
        substitute(G, rhs)
        for a in range(m):
            V[i, a] = rhs[a]
        for j in range(ni):
            acc = r1[lo + j]
            for a in range(m):
                acc -= stacked[base + a * ni + j] * rhs[a]
            dx[lo + j] = acc / h[lo + j]
    return True


@kernel
def _back_substitute(rhs, upper, lower, Da, Db, n, mt, rate):  # pragma: no cover
    """``dlam = (rhs3 + D_b Gt dx) / D_a`` (:func:`_eliminate`) into ``rate[n + mt:]``, ``dx``
    read from ``rate[:n]``."""
    nu = upper.size
    for r in range(nu + lower.size):
        gx = rate[upper[r]] if r < nu else -rate[lower[r - nu]]
        rate[n + mt + r] = (rhs[n + mt + r] + Db[r] * gx) / Da[r]


@kernel
def _fb_dense_step(graph, inverse, bounds, eps, data, dynamics, noise, states, four_instant, y_box):  # pragma: no cover
    """One whole step from the state ``s0`` of ``states = (s0, s1, s2)`` (:func:`_fb_rhs`, its
    arguments as there; ``y_dot = J^{-1} rhs`` by
    :func:`_eliminate`, the products with ``(L + V)^{-1}`` as products with the explicit
    ``inverse`` around :func:`_weighted_arm_solves`, :func:`_back_substitute`; ``dI/dt = F``
    when ``integral``; then :func:`~qpbench.backends.neural.advance`). Returns ``(s_{k+1},
    ||F||, gap, ok)``."""
    s0, s1, s2 = states
    offsets = graph[0]
    upper, lower = bounds
    stacked, q, b, ht = data[0]
    tau, integral = dynamics[1], dynamics[4]
    F, rhs, norm, gap = _fb_rhs(graph, bounds, eps, data, dynamics, noise, s0, y_box)
    n, mt, size = q.size, b.size, F.size
    s = offsets.size - 1
    m = mt // s
    k = size - n - mt
    h, r1, Da, Db = np.empty(n), np.empty(n), np.empty(k), np.empty(k)
    _eliminate(s0, ht, upper, lower, eps, rhs, n, mt, h, r1, Da, Db)
    W = np.zeros((s, m))
    for i in range(s):
        for j in range(s):
            a = inverse[i, j]
            if a != 0.0:
                for d in range(m):
                    W[i, d] += a * rhs[n + m * j + d]
    rate = np.empty(s0.size)
    V = np.empty((s, m))
    new = np.empty(s0.size)
    if not _weighted_arm_solves(stacked, offsets, h, r1, W, rate[:n], V):
        return new, norm, gap, False
    for i in range(mt):
        rate[n + i] = 0.0
    for j in range(s):
        for i in range(s):
            a = inverse[j, i]  # (L + V)'_ij
            if a != 0.0:
                for d in range(m):
                    rate[n + m * i + d] += a * V[j, d]
    _back_substitute(rhs, upper, lower, Da, Db, n, mt, rate)
    if integral:
        for i in range(size):
            rate[size + i] = F[i]
    advance(tau, rate, s0, s1, s2, four_instant, new)
    return new, norm, gap, True
