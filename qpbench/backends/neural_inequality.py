"""``pdnn``: the projection-type primal-dual neural network for QPs with bounds, the classical
baseline of the neural dynamics for inequality-constrained time-varying QPs (Zhang and Wang,
2002; in the linear-variational-inequality form of Zhang, Wang and Xia, IEEE TNN 14(3), 2003).

For ``minimise 1/2 x'Px + q'x  s.t.  A x = b,  lb <= x <= ub`` let ``u = [x; lambda]``,
``Omega = {u : lb <= x <= ub, lambda free}``, ``H = [[P, -A'], [A, 0]]`` and ``p = [q; -b]``.
The QP's KKT conditions are the linear variational inequality "find ``u* in Omega`` with
``(u - u*)'(H u* + p) >= 0`` for all ``u in Omega``", i.e. the projection equation
``P_Omega(u - (H u + p)) = u`` (``P_Omega`` clips ``x`` to its bounds). The network

    du/dt = gamma (I + H') (P_Omega(u - (H u + p)) - u)

is globally convergent to ``u*`` for a positive semidefinite ``P`` (the cited papers' theorem),
at a rate set by the design gain ``gamma`` (1/s). It is a dynamic solver (docs/scheme.md, "The
neural-dynamics solver"): its state ``u`` is carried from one control step to the next, the QP of
the step held constant over the step, and the network is integrated over the control period
``tau`` by ``substeps`` Euler steps of ``tau / substeps`` (compiled); the ``x`` returned is the
current estimate, not a converged solve. Unlike the zeroing dynamics it has no time-derivative
feed-forward, so on a moving QP it lags the solution by about (rate of change) / (gamma times its
slowest mode). Duals in qpsolvers' sign: ``y_eq = -lambda`` and ``y_box = -(P x + q - A'lambda)``.
General inequalities ``G x <= h`` are refused (the network here has bounds only).
"""

from __future__ import annotations

import numpy as np

from qpbench.backends import create_backend
from qpbench.backends.base import FAILED, Backend, Capabilities, Dimensions, Solution
from qpbench.core._jit import kernel
from qpbench.core.qp import QPSnapshot, dense


@kernel
def _integrate(H, p, lower, upper, u, gain, steps):  # pragma: no cover
    """``steps`` Euler steps of ``du = gain (I + H') (P(u - (H u + p)) - u)`` in place
    (``gain`` = gamma dt), with ``P`` the clip of the first ``lower.size`` entries."""
    k = u.size
    nb = lower.size
    e = np.empty(k)
    for _ in range(steps):
        for r in range(k):
            acc = p[r]
            for c in range(k):
                acc += H[r, c] * u[c]
            v = u[r] - acc
            if r < nb:
                if v < lower[r]:
                    v = lower[r]
                elif v > upper[r]:
                    v = upper[r]
            e[r] = v - u[r]
        for r in range(k):
            acc = e[r]
            for c in range(k):
                acc += H[c, r] * e[c]
            u[r] += gain * acc


class ProjectionNetwork(Backend):
    """The projection-type primal-dual network of the module docstring.

    Settings: ``gamma`` (1/s, default 1e4), ``substeps`` (Euler steps per control period, default
    100: ``gamma tau / substeps`` must stay well below ``2 / ||(I + H')(I + H)||``),
    ``initial`` (``zero``: start from ``u = 0``; ``exact``: from the first QP's solution by the
    exact backends, as the other dynamic solvers allow), ``noise`` (the dynamics channel: a table
    ``{kind, amplitude, seed}`` added to ``du/dt``, ``n(t)`` of size ``n + m`` held over the
    control period, so ``u`` moves by ``tau n(t)`` a step).
    """

    name = "pdnn"
    # its exact initial state; no G x <= h at all, so no collision rows (coupled_rows false)
    capabilities = Capabilities(inequalities=True, dynamic=True, structure=True, coupled_rows=False)
    DEFAULTS = {"gamma": 1.0e4, "substeps": 100, "initial": "zero"}

    def setup(self, dims: Dimensions, qp: QPSnapshot | None = None) -> None:
        super().setup(dims, qp)
        if self.settings["initial"] not in ("zero", "exact"):
            raise ValueError(f"pdnn: initial must be 'zero' or 'exact', got {self.settings['initial']!r}")
        self._u = None
        self._period = dims.period if dims is not None and dims.period else 1e-3

    def solve(self, qp: QPSnapshot, prepared=None) -> Solution:
        if qp.G is not None:
            return Solution(None, FAILED, reason="pdnn takes bounds and equalities, not G x <= h")
        n, m = qp.n, qp.n_eq
        P = dense(qp.P)
        H = np.zeros((n + m, n + m))
        H[:n, :n] = P
        p = np.concatenate([qp.q, -qp.b]) if m else qp.q.copy()
        if m:
            A = dense(qp.A)
            H[:n, n:] = -A.T
            H[n:, :n] = A
        lower = qp.lb if qp.lb is not None else np.full(n, -np.inf)
        upper = qp.ub if qp.ub is not None else np.full(n, np.inf)
        if getattr(self, "_u", None) is None or self._u.size != n + m:
            self._u = self._start(qp, n, m)
        steps = int(self.settings["substeps"])
        gain = float(self.settings["gamma"]) * getattr(self, "_period", 1e-3) / steps
        _integrate(
            H,
            p,
            np.ascontiguousarray(lower, dtype=float),
            np.ascontiguousarray(upper, dtype=float),
            self._u,
            gain,
            steps,
        )
        if self.noise is not None:  # du/dt + n(t), held over the control period like the QP
            self._u += getattr(self, "_period", 1e-3) * self.noise.sample(qp.t, qp.step, n + m)
        x = self._u[:n].copy()
        lam = self._u[n:]
        z = -(P @ x + qp.q + (H[:n, n:] @ lam if m else 0.0))  # H[:n, n:] = -A'
        return Solution(
            x,
            y_eq=-lam.copy() if m else None,
            y_box=z if (qp.lb is not None or qp.ub is not None) else None,
            iterations=steps,
        )

    def _start(self, qp: QPSnapshot, n: int, m: int) -> np.ndarray:
        if self.settings["initial"] == "zero":
            return np.zeros(n + m)

        sol = create_backend("exact-structured" if qp.structure is not None else "qpsolvers:daqp").solve(qp)
        u = np.zeros(n + m)
        if sol.ok:
            u[:n] = sol.x
            if m and sol.y_eq is not None:
                u[n:] = -sol.y_eq
        return u
