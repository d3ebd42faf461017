"""``best-response``: each arm answers its neighbours' latest actions with its own small QP
(SCHEME.md, "The per-arm (distributed) form").

Arm ``i``'s best response to its neighbours' task-space accelerations ``a_k`` is

    min 1/2 x_i'x_i + c_i'x_i   s.t.   J_i x_i = a_i^target - Jd_i qd_i,
    a_i^target = (v_i rdd_d + sum_k W_ik a_k - kappa_1 epsd_i - kappa_2 eps_i) / (d_i + v_i),

(:class:`ArmQP`), after which its action is ``a_i = J_i x_i + Jd_i qd_i = a_i^target``. Jacobi
rounds iterate ``a <- (D + V)^{-1} (W a + g)`` (per task component), which converges at the rate
``rho((D + V)^{-1} W) < 1`` whenever every arm is reachable from a pinned one; its fixed point
solves ``(L + V) a = g``, row block ``i`` of ``A_eq x = b_eq``, so the per-arm QPs then give the
centralised ``x*`` (the cost is separable and ``M`` is nonsingular). Gauss-Seidel rounds update
colour after colour. The iterate is warm from the previous control step; an arm that has not yet
heard from a neighbour takes that neighbour's ``A_k``, ``Ad_k``, ``a_k`` equal to its own (no
relative term). Messages: ``[A_i; Ad_i; a_i]`` (3 x m floats).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..backends.base import Capabilities
from .base import DistributedBackend
from .runtime import Agent
from .terms import AgentView

POSITION, VELOCITY, ACTION = 0, 1, 2


@dataclass
class ArmQP:
    """Arm ``i``'s QP ``min 1/2 x'x + c'x  s.t.  J x = t`` (``x`` rad/s^2, ``t`` m/s^2).

    Equality-only: ``x = -c + J'y``, ``(J J') y = t + J c``. Per-arm bounds
    ``lb_i <= x_i <= ub_i`` would enter here (an active-set solve of this same small QP); the
    callers only use :meth:`solve`.
    """

    cost: np.ndarray
    jacobian: np.ndarray
    target: np.ndarray

    def solve(self) -> np.ndarray:
        J = self.jacobian
        y = np.linalg.solve(J @ J.T, self.target + J @ self.cost)
        return J.T @ y - self.cost


class BestResponseAgent(Agent):
    """One arm of ``best-response``: its action ``a_i`` (m/s^2) and joint accelerations ``x_i``."""

    def __init__(self, index, neighbours, inbox) -> None:
        super().__init__(index, neighbours, inbox)
        self.view: AgentView | None = None
        self.a: np.ndarray | None = None
        self.x: np.ndarray | None = None

    def begin(self, view: AgentView, step: int) -> None:
        self.view = view
        if self.a is None:
            self.a = view.drift.copy()  # x_i = 0 before the first response
            self.x = np.zeros(view.jacobian.shape[1])

    def message(self, phase: int) -> np.ndarray:
        v = self.view
        return np.stack([v.position, v.velocity, self.a])

    def neighbour_rows(self) -> np.ndarray:
        """``(3, deg, m)``: the neighbours' ``A_k``, ``Ad_k``, ``a_k`` from the inbox (own values
        for a neighbour not yet heard from)."""
        own = self.message(0)
        return np.stack([self.inbox.get(k, own) for k in self.neighbours], axis=1) if self.neighbours else \
            np.zeros((3, 0, own.shape[1]))

    def update(self, phase: int) -> None:
        v = self.view
        rows = self.neighbour_rows()
        eps, epsd = v.consensus_errors(rows[POSITION], rows[VELOCITY])
        target = (v.offset(eps, epsd) + v.weights @ rows[ACTION]) / v.diagonal
        self.x = ArmQP(v.cost, v.jacobian, target - v.drift).solve()
        self.a = v.jacobian @ self.x + v.drift

    def action(self) -> np.ndarray:
        return self.x


class BestResponse(DistributedBackend):
    """Distributed best responses (module docstring); settings: ``channel``, ``order``."""

    name = "best-response"
    capabilities = Capabilities(inequalities=False, warm_start=False, dynamic=False, structure=True)
    DEFAULTS: dict = {}

    def _agent(self, index, neighbours, inbox):
        return BestResponseAgent(index, neighbours, inbox)
