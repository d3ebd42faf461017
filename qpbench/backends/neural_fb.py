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
s_{k-2}``, truncation ``O(tau^3)``; Euler for the first two steps). Each step solves one dense
LU of ``J`` (LAPACK); the QP's matrices are densified. When the set of rows changes (a bound
appearing or disappearing), the differences and the formula's history restart.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import scipy
import scipy.linalg as la

from qpbench.backends import create_backend
from qpbench.backends.base import Backend, Capabilities, Dimensions, Solution
from qpbench.backends.neural import _advance, _Dynamic, check_common_settings, missing_period
from qpbench.core.qp import QPSnapshot, dense
from qpbench.core.version import __version__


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
    added in error space), ``period`` (s; only when not run by qpbench's loops, which give it).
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
    known_settings = _Dynamic.__dict__["known_settings"]
    setting_defaults = _Dynamic.__dict__["setting_defaults"]

    def version(self) -> str:

        return f"qpbench {__version__} ({self.settings['discretisation']}), scipy {scipy.__version__}"

    def _reset(self) -> None:
        self._states: list[np.ndarray] = []  # s_k, s_{k-1}, s_{k-2}, newest first (one row layout)
        self._previous: list[Rows] = []  # the rows of the QPs of steps k-1, k-2 (same layout)
        self._tau: float | None = None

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
        rows = Rows(qp)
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
        _advance(tau, rate, s0, s1, s2, four_instant, new)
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
