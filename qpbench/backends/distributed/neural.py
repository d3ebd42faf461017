"""``distributed-ntznn`` and ``distributed-znn``: model (14) and the ZNN per arm, with the
neighbours' messages in place of the global ``Gamma^{-1}`` (a block-Jacobi form).

The centralised models (``qpbench.backends.neural``) advance ``zeta = [x; theta]`` by
``zeta_dot = Gamma^{-1} bracket`` with ``bracket = -Gamma_dot zeta + Upsilon_dot - alpha F(e) -
beta F(e + alpha I)`` (``ntznn``) or ``... - gamma F(e)`` (``znn``), ``e = Gamma zeta - Upsilon``
(docs/scheme.md, "The neural-dynamics solver"). Write ``p = M theta`` (``M = (L + V) kron I_m`` is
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

Each arm's arithmetic is a few compiled per-arm kernels (:func:`_arm_terms`, :func:`_arm_bracket`,
:func:`_jacobi_round`, :func:`_arm_advance`: ``p_dot`` by a Cholesky of the ``m x m`` ``J_i J_i'``).
The agents (:class:`NeuralAgent`) call them from their views and inboxes, for any channel; with
the perfect channel (Jacobi order, no delay, loss or quantisation: every message arrives in its
round, unchanged) the whole step of all arms is one compiled call (:func:`_team_step`) that runs
the same kernels on the same data, the neighbours' rows read from the team's arrays instead of
the inboxes: bit for bit the agents' step.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numba.experimental import structref

from qpbench.backends._cholesky import substitute
from qpbench.backends.base import FAILED, Capabilities, Solution
from qpbench.backends.distributed.base import DistributedBackend
from qpbench.backends.distributed.runtime import Agent
from qpbench.core._jit import Workspace, WorkspaceType, define_workspace, inline_kernel, kernel
from qpbench.core.activations import activate, make_activation
from qpbench.model.terms import AgentView

POSITION, VELOCITY, ACTION, CHANGE = 0, 1, 2, 3


class NeuralAgent(Agent):
    """One arm's share of the dynamics: ``x_i`` (rad/s^2), ``p_i`` (its block of ``M theta``),
    the integral ``I_i`` (``ntznn``) and the Jacobi iterate ``w_i``. Its arithmetic is that of
    the compiled per-arm kernels (:func:`_arm_terms`, :func:`_arm_bracket`,
    :func:`_jacobi_round`, :func:`_arm_advance`), which the compiled team step
    (:func:`_team_step`) runs for every arm from the same data."""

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
        self.a, self.da = np.empty(m), np.empty(m)
        J = np.ascontiguousarray(view.jacobian)
        J0, drift0 = (J, view.drift) if self.previous is None else self.previous[0::2]
        _arm_terms(J, view.drift, J0, drift0, self.previous is not None, self.x, self.a, self.da)

    def message(self, phase: int) -> np.ndarray:
        v = self.view
        if phase == 0:
            return np.stack([v.position, v.velocity, self.a, self.da])
        return self.w[None, :]

    def _rows(self, own: np.ndarray) -> np.ndarray:
        """``(deg, F, m)``: the neighbours' latest ``F``-row payloads (own values for a neighbour
        not heard from)."""
        F, m = own.shape
        rows = self.inbox.rows(F, m)
        heard = self.inbox.heard(F)
        return np.where(heard[:, None, None], rows, own[None, :, :])

    def update(self, phase: int) -> None:
        v = self.view
        if phase == 1:
            m = self.w.size
            self.w = _jacobi_round(self.r2, v.weights, self.inbox.rows(1, m), self.inbox.heard(1), self.w, v.diagonal)
            return
        rows = self._rows(self.message(0))
        J, n, m = np.ascontiguousarray(v.jacobian), v.jacobian.shape[1], v.jacobian.shape[0]
        if self.previous is None:
            J0, c0, g0 = J, v.cost, np.zeros(m)
        else:
            J0, c0, _, g0 = self.previous
        command = v.command
        if command is None:
            r = rd = rdd = np.zeros(m)
        else:
            r, rd, rdd = command.desired, command.rate, command.acceleration
        self.e, self.bracket, self.Fe, g = np.empty(n + m), np.empty(n + m), np.empty(n + m), np.empty(m)
        code, a, b = self.F.code, *self.F.parameters
        gains = (*self.gains, 0.0)[:2]
        _arm_bracket(
            (v.position, v.velocity, J, v.cost, self.a, self.da),
            (v.weights, rows, v.pinned, v.diagonal),
            (r, rd, rdd),
            (v.damping, v.stiffness),
            (self.x, self.p, self.integral),
            (J0, c0, g0, self.previous is not None),
            (_NTZNN if self.model == "ntznn" else _ZNN, gains[0], gains[1], code, a, b, self.tau),
            _NO_NOISE if self.disturbance is None else self.disturbance,
            (self.e, self.bracket, self.Fe, g),
        )
        self.r1, self.r2 = self.bracket[:n], self.bracket[n:]
        self.previous = (J, v.cost, v.drift, g)

    def action(self) -> np.ndarray:
        out = self.x.copy()
        if not _arm_advance(
            np.ascontiguousarray(self.view.jacobian),
            self.r1,
            self.w,
            self.Fe,
            self.tau,
            self.model == "ntznn",
            self.x,
            self.p,
            self.integral,
        ):
            raise np.linalg.LinAlgError("J_i J_i' is not positive definite (a singular arm, against Assumption 1)")
        return out


_NTZNN, _ZNN = 0, 1  # the models of the compiled kernels
_NO_NOISE = np.zeros(0)


@kernel
def _arm_terms(J, drift, J0, drift0, has_previous, x, a, da):  # pragma: no cover
    """Arm ``i``'s task acceleration ``a_i = J_i x_i + Jd_i qd_i`` and its change since the last
    step ``da_i = (J_i - J_i^prev) x_i + (Jd_i qd_i - Jd_i qd_i^prev)`` (0 at the first step),
    into ``a`` and ``da`` (m/s^2)."""
    m, n = J.shape
    for d in range(m):
        acc = drift[d]
        change = drift[d] - drift0[d]
        for j in range(n):
            acc += J[d, j] * x[j]
            change += (J[d, j] - J0[d, j]) * x[j]
        a[d] = acc
        da[d] = change if has_previous else 0.0


@kernel
def _arm_bracket(own, neighbours, reference, gains, state, previous, dynamics, noise, out):  # pragma: no cover
    """Arm ``i``'s error ``e_i`` and bracket (module docstring) from its own data ``own =
    (A_i, Ad_i, J_i, c_i, a_i, da_i)`` and state ``state = (x_i, p_i, I_i)``, its neighbours'
    rows ``neighbours = (W_ik, rows, v_i, d_i + v_i)`` with ``rows[j] = [A_k; Ad_k; a_k; da_k]``
    (``reference = (r, rd, rdd)`` read only when ``v_i > 0``), ``gains = (kappa_1, kappa_2)``, the
    last step's ``previous = (J_i, c_i, g_i, whether there is one)`` and ``dynamics = (model,
    gain1, gain2, code, act_a, act_b, tau)`` (:class:`TeamWorkspace`), into ``out = (e, bracket,
    Fe, g)``: ``e``, ``bracket`` (``[r1_i; r2_i]``), ``Fe`` (``F(e_i)``) and ``g`` (``g_i``,
    m/s^2):

        eps_i = sum_k W_ik (A_i - A_k) + v_i (A_i - r_d),  epsd_i likewise with Ad,
        g_i = v_i rdd_d - kappa_1 epsd_i - kappa_2 eps_i,
        e_i = [x_i + J_i' p_i + c_i;  (d_i + v_i) a_i - sum_k W_ik a_k - g_i],
        d_i = (e_i(QP_{k-1}) - e_i) / tau   (0 at the first step),
        bracket = d_i - alpha F(e_i) - beta F(e_i + alpha I_i)  (ntznn)  or  d_i - gamma F(e_i)  (znn),

    plus ``noise`` (error space, none when empty)."""
    position, velocity, J, cost, a, da = own
    weights, rows, pinned, diagonal = neighbours
    r, rd, rdd = reference
    damping, stiffness = gains
    x, p, integral = state
    J0, c0, g0, has_previous = previous
    model, gain1, gain2, code, act_a, act_b, tau = dynamics
    e, bracket, Fe, g = out
    m, n = J.shape
    degree = rows.shape[0]
    for d in range(m):
        eps = epsd = acc = old = 0.0
        for j in range(degree):
            w = weights[j]
            eps += w * (position[d] - rows[j, 0, d])
            epsd += w * (velocity[d] - rows[j, 1, d])
            acc += w * rows[j, 2, d]
            old += w * (rows[j, 2, d] - rows[j, 3, d])
        offset = -damping * epsd - stiffness * eps
        if pinned > 0:
            eps += pinned * (position[d] - r[d])
            epsd += pinned * (velocity[d] - rd[d])
            offset = -damping * epsd - stiffness * eps + pinned * rdd[d]
        g[d] = offset
        e[n + d] = diagonal * a[d] - acc - offset
        if has_previous:
            bracket[n + d] = (diagonal * (a[d] - da[d]) - old - g0[d] - e[n + d]) / tau
        else:
            bracket[n + d] = 0.0
    for j in range(n):
        acc = old = 0.0
        for d in range(m):
            acc += J[d, j] * p[d]
            old += J0[d, j] * p[d]
        e[j] = x[j] + acc + cost[j]
        bracket[j] = (x[j] + old + c0[j] - e[j]) / tau if has_previous else 0.0
    for k in range(n + m):
        v = e[k]
        F = activate(code, act_a, act_b, v)
        Fe[k] = F
        if model == _NTZNN:
            bracket[k] = bracket[k] - gain1 * F - gain2 * activate(code, act_a, act_b, v + gain1 * integral[k])
        else:
            bracket[k] = bracket[k] - gain1 * F
        if noise.size:
            bracket[k] += noise[k]


@kernel
def _jacobi_round(r2, weights, rows, heard, w, diagonal):  # pragma: no cover
    """``(r2_i + sum_k W_ik w_k) / (d_i + v_i)`` (a neighbour not heard from counts as ``w_i``)."""
    out = np.empty(w.size)
    _jacobi_round_into(r2, weights, rows, heard, w, diagonal, out)
    return out


@kernel
def _jacobi_round_into(r2, weights, rows, heard, w, diagonal, out):  # pragma: no cover
    """:func:`_jacobi_round` into ``out``."""
    for d in range(w.size):
        acc = r2[d]
        for j in range(weights.size):
            acc += weights[j] * (rows[j, 0, d] if heard[j] else w[d])
        out[d] = acc / diagonal
    return out


@kernel
def _arm_advance(J, r1, w, Fe, tau, integral_too, x, p, integral):  # pragma: no cover
    """:func:`_arm_advance_into` with its own scratch."""
    m = J.shape[0]
    return _arm_advance_into(J, r1, w, Fe, tau, integral_too, x, p, integral, np.empty((m, m)), np.empty(m))


@kernel
def _arm_advance_into(J, r1, w, Fe, tau, integral_too, x, p, integral, G, rhs):  # pragma: no cover
    """Arm ``i``'s Euler step in place: ``p_dot = (J_i J_i')^{-1} (J_i r1_i - w_i)`` (a
    Cholesky of the ``m x m`` block), ``x_dot = r1_i - J_i' p_dot``, ``x += tau x_dot``,
    ``p += tau p_dot`` and, for ``ntznn``, ``I += tau F(e_i)``. False when ``J_i J_i'`` is not
    positive definite (a pivot not positive; NaN data goes through as NaN). ``G`` (m, m) and
    ``rhs`` (m) are scratch."""
    m, n = J.shape
    for d in range(m):
        acc = 0.0
        for j in range(n):
            acc += J[d, j] * r1[j]
        rhs[d] = acc - w[d]
        for c in range(d + 1):
            acc = 0.0
            for j in range(n):
                acc += J[d, j] * J[c, j]
            G[d, c] = acc
    for d in range(m):  # G = L L', L in the lower triangle
        for c in range(d + 1):
            acc = G[d, c]
            for k in range(c):
                acc -= G[d, k] * G[c, k]
            if d == c:
                if acc <= 0.0:  # (NaN data gives NaN, as a dense solve would)
                    return False
                G[d, d] = np.sqrt(acc)
            else:
                G[d, c] = acc / G[c, c]
    substitute(G, rhs)
    for j in range(n):
        acc = r1[j]
        for d in range(m):
            acc -= J[d, j] * rhs[d]
        x[j] += tau * acc
    for d in range(m):
        p[d] += tau * rhs[d]
    if integral_too:
        for k in range(Fe.size):
            integral[k] += tau * Fe[k]
    return True


@structref.register
class _TeamWorkspaceType(WorkspaceType):
    pass


class TeamWorkspace(Workspace):
    """The constants, state and buffers of the compiled team step (numba structref,
    :mod:`qpbench.core._jit`), five fields: ``graph = (offsets, indptr, indices, weights,
    degrees)`` (``offsets`` where each arm's joints start, the neighbours and ``W_ik`` as CSR rows,
    ``degrees`` ``d_i``); ``dynamics = (model, gain1, gain2, code, act_a, act_b, tau)`` (``model``
    0 ``ntznn`` / 1 ``znn``, the gains in 1/s, the activation's ``code`` and parameters, ``tau`` in
    s); ``rounds``; ``state = (X, Pm, W, integral, E, A, dA, g)`` (``X`` (N), ``Pm`` and ``W`` (s,
    m), ``integral`` and ``E`` (``n_i + m`` per arm, arm after arm), ``A``, ``dA`` (this step's
    ``a_i``, ``da_i``) and ``g`` (the last step's ``g_i``)); and ``buffers = (brackets, Fe, rows,
    rows1, arm_noise, heard, next_w)``, the buffers of a step (``brackets``, ``Fe`` like ``E``;
    ``rows`` and ``rows1`` of the neighbours' payloads, ``arm_noise``, ``heard``, ``next_w`` (s,
    m))."""

    FIELDS = ("graph", "dynamics", "rounds", "state", "buffers")


@kernel
def _new_team_workspace(graph, dynamics, rounds, state, buffers):  # pragma: no cover
    return TeamWorkspace(graph, dynamics, rounds, state, buffers)


define_workspace(TeamWorkspace, _TeamWorkspaceType, _new_team_workspace)


@inline_kernel
def _team_terms(ws, kinematics, previous):  # pragma: no cover
    """Each arm's rows ``A_i``, ``Ad_i`` of the team's terms into ``ws.state`` from its own
    ``J_i``, drift and state (:func:`_arm_terms`; arguments as :func:`_team_step`)."""
    offsets = ws.graph[0]
    X, A, dA = ws.state[0], ws.state[5], ws.state[6]
    _, _, drifts, stacked = kinematics
    previous_stacked, _, previous_drifts, has_previous = previous
    s, m = A.shape
    for i in range(s):
        lo, hi = offsets[i], offsets[i + 1]
        n = hi - lo
        J = stacked[m * lo : m * hi].reshape((m, n))
        J0 = previous_stacked[m * lo : m * hi].reshape((m, n))
        _arm_terms(J, drifts[i], J0, previous_drifts[i], has_previous, X[lo:hi], A[i], dA[i])


@inline_kernel
def _team_brackets(ws, kinematics, c, pinning, reference, gains, previous, noise):  # pragma: no cover
    """Each arm's error and bracket (:func:`_arm_bracket`) from its neighbours' ``[A_k; Ad_k;
    a_k; da_k]`` (the CSR rows of ``ws.graph``), its own terms and ``r_d`` when pinned; its
    ``g_i`` of the last step kept in ``ws.buffers``' ``new`` (free until the Jacobi rounds)
    (arguments as :func:`_team_step`)."""
    offsets, indptr, indices, weights, degrees = ws.graph
    X, Pm, W, integral, E, A, dA, g = ws.state
    brackets, Fe, rows_buffer, _, arm_noise, _, new = ws.buffers
    positions, velocities, _, stacked = kinematics
    previous_stacked, previous_c, _, has_previous = previous
    s, m = positions.shape
    N = offsets[s]
    for i in range(s):
        lo, hi = offsets[i], offsets[i + 1]
        n = hi - lo
        start, stop = indptr[i], indptr[i + 1]
        rows = rows_buffer[: stop - start]
        for j in range(start, stop):
            k = indices[j]
            for d in range(m):
                rows[j - start, 0, d] = positions[k, d]
                rows[j - start, 1, d] = velocities[k, d]
                rows[j - start, 2, d] = A[k, d]
                rows[j - start, 3, d] = dA[k, d]
        own_noise = arm_noise[: n + m] if noise.size else arm_noise[:0]
        if noise.size:
            own_noise[:n] = noise[lo:hi]
            own_noise[n:] = noise[N + m * i : N + m * (i + 1)]
        J = stacked[m * lo : m * hi].reshape((m, n))
        J0 = previous_stacked[m * lo : m * hi].reshape((m, n))
        base = lo + m * i
        g_old = new[i]
        g_old[:] = g[i]
        _arm_bracket(
            (positions[i], velocities[i], J, c[lo:hi], A[i], dA[i]),
            (weights[start:stop], rows, pinning[i], degrees[i] + pinning[i]),
            reference,
            gains,
            (X[lo:hi], Pm[i], integral[base : base + n + m]),
            (J0, previous_c[lo:hi], g_old, has_previous),
            ws.dynamics,
            own_noise,
            (E[base : base + n + m], brackets[base : base + n + m], Fe[base : base + n + m], g[i]),
        )


@inline_kernel
def _team_rounds(ws, pinning):  # pragma: no cover
    """The ``ws.rounds`` Jacobi rounds of every arm's ``w_i`` (:func:`_jacobi_round_into`), each
    reading its neighbours' ``w_k`` of the round before (the CSR rows of ``ws.graph``)."""
    offsets, indptr, indices, weights, degrees = ws.graph
    W = ws.state[2]
    brackets, heard, new = ws.buffers[0], ws.buffers[5], ws.buffers[6]
    rows1_buffer = ws.buffers[3]
    s, m = W.shape
    for _ in range(ws.rounds):
        for i in range(s):
            lo, hi = offsets[i], offsets[i + 1]
            start, stop = indptr[i], indptr[i + 1]
            rows = rows1_buffer[: stop - start]
            for j in range(start, stop):
                for d in range(m):
                    rows[j - start, 0, d] = W[indices[j], d]
            base = lo + m * i
            n = hi - lo
            _jacobi_round_into(
                brackets[base + n : base + n + m],
                weights[start:stop],
                rows,
                heard[start:stop],
                W[i],
                degrees[i] + pinning[i],
                new[i],
            )
        W[:, :] = new


@inline_kernel
def _team_advance(ws, stacked, out):  # pragma: no cover
    """The actions (``out``: the ``x`` before the step) and every arm's state advanced over the
    period (:func:`_arm_advance_into`). False when a ``J_i J_i'`` is not positive definite."""
    offsets = ws.graph[0]
    X, Pm, W, integral = ws.state[0], ws.state[1], ws.state[2], ws.state[3]
    brackets, Fe = ws.buffers[0], ws.buffers[1]
    dynamics = ws.dynamics
    s, m = W.shape
    for k in range(offsets[s]):
        out[k] = X[k]
    G, rhs = np.empty((m, m)), np.empty(m)
    for i in range(s):
        lo, hi = offsets[i], offsets[i + 1]
        n = hi - lo
        base = lo + m * i
        if not _arm_advance_into(
            stacked[m * lo : m * hi].reshape((m, n)),
            brackets[base : base + n],
            W[i],
            Fe[base : base + n + m],
            dynamics[6],
            dynamics[0] == _NTZNN,
            X[lo:hi],
            Pm[i],
            integral[base : base + n + m],
            G,
            rhs,
        ):
            return False
    return True


@kernel
def _team_step(ws, kinematics, c, pinning, reference, gains, previous, noise, out):  # pragma: no cover
    """One control step of every arm with the perfect channel (Jacobi order, no delay, loss or
    quantisation), as the agents take it (:class:`NeuralAgent`), the same per-arm kernels on the
    same data (``kinematics = (A, Ad, drifts, stacked)`` of the team, ``c``, ``pinning`` ``v_i``,
    ``reference = (r, rd, rdd)``, ``gains = (kappa_1, kappa_2)``, ``previous = (stacked, c,
    drifts, whether there is one)`` of the last step): arm ``i`` reads its own row of the team's
    terms, its own ``J_i``, ``c_i`` and state, its neighbours' ``[A_k; Ad_k; a_k; da_k]`` and, in each of the ``ws.rounds`` Jacobi
    rounds, their ``w_k`` (the CSR rows of ``ws``), and ``r_d`` only when pinned. The state of
    ``ws`` (:class:`TeamWorkspace`) is updated in place, its ``E`` receives the error and its
    ``g`` this step's ``g_i``. ``noise``: the team's error-space noise (``N`` joint rows, then
    ``s m`` task rows; none when empty). ``out`` receives the actions (the ``x`` before the
    step). False when a ``J_i J_i'`` is not positive definite. The phases, arm after arm each:
    :func:`_team_terms`, :func:`_team_brackets`, :func:`_team_rounds`, :func:`_team_advance`."""
    _team_terms(ws, kinematics, previous)
    _team_brackets(ws, kinematics, c, pinning, reference, gains, previous, noise)
    _team_rounds(ws, pinning)
    return _team_advance(ws, kinematics[3], out)


class _DistributedNeural(DistributedBackend):
    """Settings: ``activation``, ``noise``, ``period``, the model's gains, ``channel``, ``order``
    and ``compiled``.

    With ``compiled`` (the default) and a perfect channel (Jacobi order, no delay, loss or
    quantisation), a step runs as one compiled call (:func:`_team_step`) that performs, arm after
    arm, the arithmetic of :class:`NeuralAgent` (the same per-arm kernels) from the same data:
    arm ``i`` reads its own row of the team's terms, its own ``J_i``, ``c_i`` and state, its
    neighbours' rows of the round (the messages) and ``r_d`` only when ``v_i > 0``. The agents
    then hold views of the team's state arrays (``x``, ``p``, ``integral``, ``w``, ``e``), so
    that they read as after an object step. The tests check it bit for bit against the object
    runtime; ``compiled = false`` runs the agents as objects always (as any other channel does).
    """

    capabilities = Capabilities(inequalities=False, warm_start=False, dynamic=True, structure=True)
    _MODEL = ""
    _GAINS: tuple[str, ...] = ()

    def __init__(self, **settings: Any) -> None:
        super().__init__(**settings)
        self.settings = {"activation": "linear", "noise": {}, "period": None, "compiled": True, **self.settings}
        self.activation = make_activation(self.settings["activation"])

    @classmethod
    def known_settings(cls) -> set[str]:
        return super().known_settings() | {"activation", "noise", "period", "compiled"}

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
        ch = self.channel_settings
        self._fast = (
            bool(self.settings["compiled"])
            and self.settings["order"] == "jacobi"
            and ch.delay == 0
            and ch.loss == 0
            and ch.quantisation == 0
        )
        if self._fast:
            self._build_team(qp)

    def _build_team(self, qp) -> None:
        """The team's workspace of the compiled step (:class:`TeamWorkspace`), and the agents'
        views of its state arrays."""
        st = qp.structure
        s, m, off = st.arms, st.task_dim, np.asarray(st.offsets, dtype=np.int64)
        N = int(off[-1])
        nbrs = [h[0] for h in self._hoods]
        indptr = np.concatenate([[0], np.cumsum([len(n) for n in nbrs])]).astype(np.int64)
        indices = np.array([k for n in nbrs for k in n], dtype=np.int64)
        weights = np.array([w for h in self._hoods for w in h[1]], dtype=float)
        degrees = np.array([float(h[1].sum()) for h in self._hoods])  # as AgentView.degree
        self._edges = int(indices.size)
        widest = max(max(len(n) for n in nbrs), int(np.max(np.diff(off))) + m)
        gains = (*(float(self.settings[g]) for g in self._GAINS), 0.0)[:2]
        code, a, b = self.activation.code, *self.activation.parameters
        self._X, self._P, self._W = np.zeros(N), np.zeros((s, m)), np.zeros((s, m))
        self._I, self._E = np.zeros(N + s * m), np.zeros(N + s * m)
        self._ws = TeamWorkspace(
            (off, indptr, indices, weights, degrees),
            (_NTZNN if self._MODEL == "ntznn" else _ZNN, gains[0], gains[1], int(code), float(a), float(b), self._tau),
            int(self.channel_settings.rounds),
            (self._X, self._P, self._W, self._I, self._E, np.zeros((s, m)), np.zeros((s, m)), np.zeros((s, m))),
            (
                np.zeros(N + s * m),
                np.zeros(N + s * m),
                np.zeros((widest, 4, m)),
                np.zeros((widest, 1, m)),
                np.zeros(widest),
                np.ones(indices.size, dtype=np.bool_),
                np.zeros((s, m)),
            ),
        )
        self._messages = (1 + int(self.channel_settings.rounds)) * self._edges
        self._last = None  # (stacked, c, drifts) of the previous step
        for i, agent in enumerate(self.network.agents):
            lo, hi, base = int(off[i]), int(off[i + 1]), int(off[i]) + m * i
            agent.x, agent.p, agent.w = self._X[lo:hi], self._P[i], self._W[i]
            agent.integral, agent.e = self._I[base : base + hi - lo + m], self._E[base : base + hi - lo + m]

    def _agent(self, index, neighbours, inbox):
        gains = tuple(float(self.settings[g]) for g in self._GAINS)
        return NeuralAgent(
            index, neighbours, inbox, model=self._MODEL, gains=gains, activation=self.activation, tau=self._tau
        )

    def solve(self, qp, prepared=None):
        mismatch = self.channel_mismatch(qp)  # (created for another problem's [communication])
        if mismatch:
            return Solution(None, FAILED, reason=mismatch)
        local = qp.structure is not None and qp.structure.local is not None
        if self.network is None and local:
            self._build(qp)
        noise = None
        if self.noise is not None and self.network is not None:
            st = qp.structure
            N, m = int(st.offsets[-1]), st.task_dim
            noise = self.noise.sample(qp.t, qp.step, N + m * st.arms)
            if not self._fast:
                for i, agent in enumerate(self.network.agents):
                    agent.disturbance = np.concatenate(
                        [noise[st.offsets[i] : st.offsets[i + 1]], noise[N + m * i : N + m * (i + 1)]]
                    )
        if not (self._fast and local) or qp.has_inequalities:
            return super().solve(qp, prepared)
        return self._team_solve(qp, noise)

    _fast = False

    def _team_solve(self, qp, noise) -> Solution:
        """The compiled step (:func:`_team_step`)."""
        terms = qp.structure.local
        stacked, c, drifts = qp.structure.stacked, qp.q, terms.drifts
        last = self._last
        previous = (stacked, c, drifts) if last is None else last
        x = np.empty(qp.n)
        ok = _team_step(
            self._ws,
            (terms.translated, terms.velocities, drifts, stacked),
            c,
            terms.pinning,
            (terms.desired, terms.rate, terms.acceleration),
            (terms.damping, terms.stiffness),
            (*previous, last is not None),
            _NO_NOISE if noise is None else noise,
            x,
        )
        if not ok:
            raise np.linalg.LinAlgError("J_i J_i' is not positive definite (a singular arm, against Assumption 1)")
        self._last = (stacked, c, drifts)
        messages = self._messages
        self.network.channel.posted += messages
        self._step += 1
        return Solution(x, iterations=1 + self._ws.rounds, extras={"messages": messages, "lost": 0})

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
