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

from .._jit import kernel
from ..backends.base import Capabilities, Solution
from .base import DistributedBackend
from .runtime import Agent
from .terms import AgentView

POSITION, VELOCITY, ACTION = 0, 1, 2


@dataclass
class ArmQP:
    """Arm ``i``'s QP ``min 1/2 x'x + c'x  s.t.  J x = t`` (``x`` rad/s^2, ``t`` m/s^2).

    Equality-only: ``x = -c + J'y``, ``(J J') y = t + J c`` (:func:`_arm_qp`, a Cholesky of the
    ``m x m`` ``J J'``). Per-arm bounds ``lb_i <= x_i <= ub_i`` would enter here (an active-set
    solve of this same small QP); the agent only calls :meth:`solve`.
    """

    cost: np.ndarray
    jacobian: np.ndarray
    target: np.ndarray

    def solve(self, out: np.ndarray | None = None) -> np.ndarray:
        out = np.empty(self.jacobian.shape[1]) if out is None else out
        if not _arm_qp(self.jacobian, self.cost, self.target, out):
            raise np.linalg.LinAlgError("J_i J_i' is not positive definite (a singular arm, against Assumption 1)")
        return out


_NO_COMMAND = np.zeros(3)


class BestResponseAgent(Agent):
    """One arm of ``best-response``: its action ``a_i`` (m/s^2) and joint accelerations ``x_i``."""

    def __init__(self, index, neighbours, inbox) -> None:
        super().__init__(index, neighbours, inbox)
        self.view: AgentView | None = None
        self.a: np.ndarray | None = None
        self.x: np.ndarray | None = None
        self._message: np.ndarray | None = None

    def begin(self, view: AgentView, step: int) -> None:
        self.view = view
        m = view.position.size
        if self.a is None:
            self.a = view.drift.copy()  # x_i = 0 before the first response
            self.x = np.zeros(view.jacobian.shape[1])
            self._message = np.empty((3, m))
        self._message[POSITION] = view.position
        self._message[VELOCITY] = view.velocity
        self._message[ACTION] = self.a

    def message(self, phase: int) -> np.ndarray:
        return self._message

    def update(self, phase: int) -> None:
        v = self.view
        m = v.position.size
        command = v.command
        if command is None:
            r = rd = rdd = _NO_COMMAND
        else:
            r, rd, rdd = command.desired, command.rate, command.acceleration
        rows = self.inbox.rows(3, m)
        target = np.empty(m)
        _target(
            v.position,
            v.velocity,
            v.drift,
            self.a,
            v.weights,
            rows,
            self.inbox.heard(3),
            v.pinned,
            r,
            rd,
            rdd,
            v.diagonal,
            v.damping,
            v.stiffness,
            target,
        )
        ArmQP(v.cost, v.jacobian, target).solve(self.x)
        self.a = target + v.drift  # = J_i x_i + Jd_i qd_i
        self._message[ACTION] = self.a

    def action(self) -> np.ndarray:
        return self.x.copy()


@kernel
def _target(
    position, velocity, drift, a_own, weights, rows, heard, pinned, r, rd, rdd, diagonal, damping, stiffness, out
):  # pragma: no cover
    """``a_i^target - Jd_i qd_i`` (module docstring) into ``out``, from the neighbours' rows
    ``[A_k; Ad_k; a_k]`` (a neighbour not heard from counts as equal to arm ``i``)."""
    m = position.size
    for d in range(m):
        e = ed = acc = 0.0
        for j in range(weights.size):
            w = weights[j]
            if heard[j]:
                e += w * (position[d] - rows[j, 0, d])
                ed += w * (velocity[d] - rows[j, 1, d])
                acc += w * rows[j, 2, d]
            else:
                acc += w * a_own[d]
        g = 0.0
        if pinned > 0:
            e += pinned * (position[d] - r[d])
            ed += pinned * (velocity[d] - rd[d])
            g = pinned * rdd[d]
        out[d] = (g - damping * ed - stiffness * e + acc) / diagonal - drift[d]


@kernel
def _arm_qp(J, c, t, x):  # pragma: no cover
    """``x = -c + J'y`` with ``(J J') y = t + J c`` by a Cholesky of ``J J'``; False when it is
    not positive definite."""
    m, n = J.shape
    G = np.empty((m, m))
    y = np.empty(m)
    for i in range(m):
        acc = t[i]
        for k in range(n):
            acc += J[i, k] * c[k]
        y[i] = acc
        for j in range(i + 1):
            acc = 0.0
            for k in range(n):
                acc += J[i, k] * J[j, k]
            G[i, j] = acc
    for j in range(m):  # G = L L', L in the lower triangle
        acc = G[j, j]
        for k in range(j):
            acc -= G[j, k] * G[j, k]
        if acc <= 0.0:  # (NaN data gives NaN, reported by the caller's finiteness check)
            return False
        G[j, j] = np.sqrt(acc)
        for i in range(j + 1, m):
            acc = G[i, j]
            for k in range(j):
                acc -= G[i, k] * G[j, k]
            G[i, j] = acc / G[j, j]
    for i in range(m):
        acc = y[i]
        for k in range(i):
            acc -= G[i, k] * y[k]
        y[i] = acc / G[i, i]
    for i in range(m - 1, -1, -1):
        acc = y[i]
        for k in range(i + 1, m):
            acc -= G[k, i] * y[k]
        y[i] = acc / G[i, i]
    for k in range(n):
        acc = -c[k]
        for i in range(m):
            acc += J[i, k] * y[i]
        x[k] = acc
    return True


class BestResponse(DistributedBackend):
    """Distributed best responses (module docstring); settings: ``channel``, ``order``,
    ``compiled``.

    With ``compiled`` (the default) and a perfect channel (Jacobi order, no delay, loss or
    quantisation), the rounds run as one compiled call (:func:`_jacobi_rounds`) that performs, arm
    after arm, the same arithmetic as :class:`BestResponseAgent` from the same data: arm ``i``
    reads its own row of the team's terms, its own ``J_i`` and ``c_i``, its neighbours' rows of
    the last round (the messages) and ``r_d`` only when ``v_i > 0``. The tests check it bit for bit
    against the object runtime; ``compiled = false`` runs the agents as objects always.
    """

    name = "best-response"
    capabilities = Capabilities(inequalities=False, warm_start=False, dynamic=False, structure=True)
    DEFAULTS: dict = {"compiled": True}

    def _agent(self, index, neighbours, inbox):
        return BestResponseAgent(index, neighbours, inbox)

    def _build(self, qp) -> None:
        super()._build(qp)
        ch = self.channel_settings
        self._fast = (
            bool(self.settings["compiled"])
            and self.settings["order"] == "jacobi"
            and ch.delay == 0
            and ch.loss == 0
            and ch.quantisation == 0
        )
        if self._fast:
            nbrs = [h[0] for h in self._hoods]
            self._indptr = np.concatenate([[0], np.cumsum([len(n) for n in nbrs])]).astype(np.int64)
            self._indices = np.array([k for n in nbrs for k in n], dtype=np.int64)
            self._weights = np.array([w for h in self._hoods for w in h[1]], dtype=float)
            self._a = None
            self._edges = int(self._indices.size)

    def solve(self, qp, prepared=None):
        if (
            not getattr(self, "_fast", False)
            or self.network is None
            or qp.structure is None
            or qp.structure.local is None
            or qp.has_inequalities
        ):
            return super().solve(qp, prepared)
        st, terms = qp.structure, qp.structure.local
        if self._a is None:
            self._a = np.array(terms.drifts, dtype=float)  # x_i = 0 before the first response
        x = np.empty(qp.n)
        ok = _jacobi_rounds(
            terms.translated,
            terms.velocities,
            terms.drifts,
            st.stacked,
            st.offsets,
            qp.q,
            self._indptr,
            self._indices,
            self._weights,
            terms.pinning,
            terms.desired,
            terms.rate,
            terms.acceleration,
            terms.damping,
            terms.stiffness,
            self._a,
            self.channel_settings.rounds,
            x,
        )
        if not ok:
            raise np.linalg.LinAlgError("J_i J_i' is not positive definite (a singular arm, against Assumption 1)")
        messages = self.channel_settings.rounds * self._edges
        self.network.channel.posted += messages
        self._step += 1
        return Solution(x, iterations=self.channel_settings.rounds, extras={"messages": messages, "lost": 0})


@kernel
def _jacobi_rounds(
    positions,
    velocities,
    drifts,
    stacked,
    offsets,
    c,
    indptr,
    indices,
    weights,
    pinning,
    r,
    rd,
    rdd,
    damping,
    stiffness,
    a,
    rounds,
    x,
):  # pragma: no cover
    """``rounds`` synchronous Jacobi rounds of every arm's best response (the arithmetic of
    :class:`BestResponseAgent`: :func:`_target`, then :func:`_arm_qp`), with the perfect
    channel: in each round arm ``i`` reads its own rows, its neighbours' ``[A_k; Ad_k; a_k]``
    (``indices[indptr[i]:indptr[i + 1]]``, weights ``W_ik``) and ``r_d`` only when pinned.
    ``a`` (s, m) is updated in place; ``x`` receives the last round's accelerations."""
    s, m = positions.shape
    new = np.empty_like(a)
    target = np.empty(m)
    for _ in range(rounds):
        for i in range(s):
            start, stop = indptr[i], indptr[i + 1]
            degree = 0.0
            for j in range(start, stop):
                degree += weights[j]
            pinned = pinning[i]
            diagonal = degree + pinned
            for d in range(m):
                e = ed = acc = 0.0
                for j in range(start, stop):
                    k, w = indices[j], weights[j]
                    e += w * (positions[i, d] - positions[k, d])
                    ed += w * (velocities[i, d] - velocities[k, d])
                    acc += w * a[k, d]
                g = 0.0
                if pinned > 0:
                    e += pinned * (positions[i, d] - r[d])
                    ed += pinned * (velocities[i, d] - rd[d])
                    g = pinned * rdd[d]
                target[d] = (g - damping * ed - stiffness * e + acc) / diagonal - drifts[i, d]
            lo, hi = offsets[i], offsets[i + 1]
            n = hi - lo
            J = stacked[m * lo : m * hi].reshape((m, n))
            if not _arm_qp(J, c[lo:hi], target, x[lo:hi]):
                return False
            for d in range(m):
                new[i, d] = target[d] + drifts[i, d]
        a[:, :] = new
    return True
