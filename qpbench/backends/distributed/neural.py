"""``distributed-ntznn`` and ``distributed-znn``: model (14) and the ZNN per arm, with the
neighbours' messages in place of the global ``Gamma^{-1}`` (a block-Jacobi form).

The centralised models (``qpbench.backends.neural``) advance ``zeta = [x; theta]`` by
``zeta_dot = Gamma^{-1} bracket`` with ``bracket = -Gamma_dot zeta + Upsilon_dot - alpha F(e) -
beta F(e + alpha I)`` (``ntznn``) or ``... - gamma F(e)`` (``znn``), ``e = Gamma zeta - Upsilon``
(SCHEME.md, "The neural-dynamics solver"). Write ``p = M theta`` (``M = (L + V) kron I_m`` is
symmetric). Then block ``i`` of ``e`` is local:

    e1_i = x_i + J_i' p_i + c_i                                   (rad/s^2)
    e2_i = (d_i + v_i) a_i - sum_k W_ik a_k - g_i                 (m/s^2; a_i = J_i x_i + Jd_i qd_i)

with ``g_i = v_i rdd_d - kappa_1 epsd_i - kappa_2 eps_i`` (:mod:`.terms`), and so is its backward
difference ``-Gamma_dot zeta + Upsilon_dot = (e(QP_{k-1}, zeta_k) - e(QP_k, zeta_k)) / tau``
given the neighbours' ``a_k`` and ``da_k = (J_k - J_k^{prev}) x_k + (Jd_k qd_k - Jd_k
qd_k^{prev})``. The solve ``Gamma [x_dot; theta_dot] = [r1; r2]`` is (the algebra of
``exact-structured``): ``w = (L + V)^{-1} r2`` per task component, then per arm
``p_dot_i = (J_i J_i')^{-1} (J_i r1_i - w_i)``, ``x_dot_i = r1_i - J_i' p_dot_i``. The only
coupled part, ``(L + V) w = r2``, is solved by ``rounds`` Jacobi rounds
``w_i <- (r2_i + sum_k W_ik w_k) / (d_i + v_i)``, warm from the previous step. Then
``x_i += tau x_dot_i``, ``p_i += tau p_dot_i``, ``I_i += tau F(e_i)`` (Euler).

Convergence. The Jacobi rounds converge because ``rho((D + V)^{-1} W) < 1`` on every validated
graph (``D + V - W = L + V`` and ``D + V + W`` are both positive definite when every arm is
reachable from a pinned one); with ``rounds`` finite the dynamics use an inexact inverse, and on
a frozen QP with the linear activation the constraint error, in the eigenbasis of
``S = (D + V)^{-1/2} W (D + V)^{-1/2}`` (eigenvalue ``lambda``, ``mu = 1 - lambda``), evolves by
a small matrix per mode (:func:`~.theory.neural_mode_matrix`); the condition relied on is that
its spectral radius is below 1 for every eigenvalue of the graph, checked by
:func:`~.theory.neural_factor` (and in the tests against a measured decay). With enough rounds
the step is the centralised one: the backend reproduces ``ntznn`` / ``znn`` (Euler, first-order
differences, ``initial = zero``).

Messages: phase 0 (one round) ``[A_i; Ad_i; a_i; da_i]``, phase 1 (``rounds`` rounds) ``w_i``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from qpbench.backends.base import Capabilities
from qpbench.backends.distributed.base import DistributedBackend
from qpbench.backends.distributed.runtime import Agent
from qpbench.core._jit import kernel
from qpbench.core.activations import make_activation
from qpbench.model.terms import AgentView

POSITION, VELOCITY, ACTION, CHANGE = 0, 1, 2, 3


class NeuralAgent(Agent):
    """One arm's share of the dynamics: ``x_i`` (rad/s^2), ``p_i`` (its block of ``M theta``),
    the integral ``I_i`` (``ntznn``) and the Jacobi iterate ``w_i``."""

    phases = 2

    def __init__(self, index, neighbours, inbox, *, model: str, gains: tuple[float, ...], activation, tau: float):
        super().__init__(index, neighbours, inbox)
        self.model, self.gains, self.F, self.tau = model, gains, activation, tau
        self.view: AgentView | None = None
        self.x = self.p = self.integral = self.w = None
        self.previous: tuple | None = None  # (J_i, c_i, Jd_i qd_i, g_i) of the last step
        self.disturbance: np.ndarray | None = None  # noise in error space, (n_i + m,), set by the backend

    def begin(self, view: AgentView, step: int) -> None:
        self.view = view
        n, m = view.jacobian.shape[1], view.jacobian.shape[0]
        if self.x is None:
            self.x, self.p = np.zeros(n), np.zeros(m)
            self.integral, self.w = np.zeros(n + m), np.zeros(m)
        self.a = view.jacobian @ self.x + view.drift
        if self.previous is None:
            self.da = np.zeros(m)
        else:
            J0, _, drift0, _ = self.previous
            self.da = (view.jacobian - J0) @ self.x + (view.drift - drift0)

    def message(self, phase: int) -> np.ndarray:
        v = self.view
        if phase == 0:
            return np.stack([v.position, v.velocity, self.a, self.da])
        return self.w[None, :]

    def _rows(self, own: np.ndarray) -> np.ndarray:
        """``(F, deg, m)``: the neighbours' latest ``F``-row payloads (own values for a neighbour
        not heard from)."""
        F, m = own.shape
        rows = self.inbox.rows(F, m)
        heard = self.inbox.heard(F)
        out = np.where(heard[:, None, None], rows, own[None, :, :])
        return out.transpose(1, 0, 2)

    def update(self, phase: int) -> None:
        v = self.view
        if phase == 1:
            m = self.w.size
            self.w = _jacobi_round(self.r2, v.weights, self.inbox.rows(1, m), self.inbox.heard(1), self.w, v.diagonal)
            return
        rows = self._rows(self.message(0))
        eps, epsd = v.consensus_errors(rows[POSITION], rows[VELOCITY])
        g = v.offset(eps, epsd)
        J, x, p = v.jacobian, self.x, self.p
        e = np.concatenate([x + J.T @ p + v.cost, v.diagonal * self.a - v.weights @ rows[ACTION] - g])
        if self.previous is None:
            difference = np.zeros_like(e)
        else:
            J0, c0, _, g0 = self.previous
            old = np.concatenate(
                [x + J0.T @ p + c0, v.diagonal * (self.a - self.da) - v.weights @ (rows[ACTION] - rows[CHANGE]) - g0]
            )
            difference = (old - e) / self.tau
        Fe = self.F(e)
        if self.model == "ntznn":
            alpha, beta = self.gains
            bracket = difference - alpha * Fe - beta * self.F(e + alpha * self.integral)
        else:
            bracket = difference - self.gains[0] * Fe
        if self.disturbance is not None:
            bracket = bracket + self.disturbance
        n = x.size
        self.r1, self.r2, self.Fe, self.e = bracket[:n], bracket[n:], Fe, e
        self.previous = (J, v.cost, v.drift, g)

    def action(self) -> np.ndarray:
        J, tau = self.view.jacobian, self.tau
        p_dot = np.linalg.solve(J @ J.T, J @ self.r1 - self.w)
        x_dot = self.r1 - J.T @ p_dot
        out = self.x
        self.x = self.x + tau * x_dot
        self.p = self.p + tau * p_dot
        if self.model == "ntznn":
            self.integral = self.integral + tau * self.Fe
        return out


@kernel
def _jacobi_round(r2, weights, rows, heard, w, diagonal):  # pragma: no cover
    """``(r2_i + sum_k W_ik w_k) / (d_i + v_i)`` (a neighbour not heard from counts as ``w_i``)."""
    out = np.empty(w.size)
    for d in range(w.size):
        acc = r2[d]
        for j in range(weights.size):
            acc += weights[j] * (rows[j, 0, d] if heard[j] else w[d])
        out[d] = acc / diagonal
    return out


class _DistributedNeural(DistributedBackend):
    capabilities = Capabilities(inequalities=False, warm_start=False, dynamic=True, structure=True)
    _MODEL = ""
    _GAINS: tuple[str, ...] = ()

    def __init__(self, **settings: Any) -> None:
        super().__init__(**settings)
        self.settings = {"activation": "linear", "noise": {}, "period": None, **self.settings}
        self.activation = make_activation(self.settings["activation"])

    @classmethod
    def known_settings(cls) -> set[str]:
        return super().known_settings() | {"activation", "noise", "period"}

    def _phase_rounds(self, rounds: int) -> list[int]:
        return [1, rounds]

    def _build(self, qp) -> None:
        tau = self.dims.period if self.dims is not None and self.dims.period else self.settings["period"]
        if not tau or tau <= 0:
            raise ValueError(
                f"{self.name} needs the control period: run it through a rollout or replay, or set "
                "its 'period' setting (s)"
            )
        self._tau = float(tau)
        super()._build(qp)

    def _agent(self, index, neighbours, inbox):
        gains = tuple(float(self.settings[g]) for g in self._GAINS)
        return NeuralAgent(
            index, neighbours, inbox, model=self._MODEL, gains=gains, activation=self.activation, tau=self._tau
        )

    def solve(self, qp, prepared=None):
        if self.network is None and qp.structure is not None and qp.structure.local is not None:
            self._build(qp)
        if self.noise is not None and self.network is not None:
            st = qp.structure
            N, m = int(st.offsets[-1]), st.task_dim
            noise = self.noise.sample(qp.t, qp.step, N + m * st.arms)
            for i, agent in enumerate(self.network.agents):
                agent.disturbance = np.concatenate(
                    [noise[st.offsets[i] : st.offsets[i + 1]], noise[N + m * i : N + m * (i + 1)]]
                )
        return super().solve(qp, prepared)

    def setup(self, dims, qp=None) -> None:
        self.dims = dims
        super().setup(dims, qp)


class DistributedNTZNN(_DistributedNeural):
    """Model (14) per arm (module docstring); gains ``alpha``, ``beta`` (1/s)."""

    name = "distributed-ntznn"
    DEFAULTS = {"alpha": 70.0, "beta": 70.0}
    _MODEL = "ntznn"
    _GAINS = ("alpha", "beta")


class DistributedZNN(_DistributedNeural):
    """The ZNN ``de/dt = -gamma F(e)`` per arm (module docstring); gain ``gamma`` (1/s)."""

    name = "distributed-znn"
    DEFAULTS = {"gamma": 70.0}
    _MODEL = "znn"
    _GAINS = ("gamma",)
