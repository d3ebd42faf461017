"""``best-response``: each arm answers its neighbours' latest actions with its own small QP
(docs/scheme.md, "The per-arm (distributed) form").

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

**Per-arm bounds** (joint limits, :mod:`qpbench.model.limits`; every limit in qpbench is per arm). On a
limited step arm ``i``'s best response to the target ``t_i = a_i^target - Jd_i qd_i`` is its
bounded QP, solved exactly by the per-arm active set of :mod:`qpbench.backends._bounded`:

    hard:  min 1/2 x_i'x_i + c_i'x_i                     s.t.  J_i x_i = t_i,  lb_i <= x_i <= ub_i
    soft:  min 1/2 x_i'x_i + c_i'x_i + w/2 ||J_i x_i - t_i||^2   s.t.  lb_i <= x_i <= ub_i

(``c_i`` the arm's block of the cost ``c`` of scheme (10); ``lb_i``, ``ub_i`` from the arm's own
state and limits). *Claim: the fixed point still solves the bounded scheme, whenever the hard
step is feasible.* Proof. (1) The iteration does not involve the ``x_i``: the action an arm
announces is ``a_i = t_i + Jd_i qd_i``, computed from the neighbours' actions before its QP is
solved, so ``a <- (D + V)^{-1} (W a + g)`` is the same linear iteration with or without bounds,
converges at the same rate ``rho((D + V)^{-1} W)``, and its fixed point solves ``(L + V) a = g``,
i.e. ``t = d = M^{-1} b_eq`` (per arm; docs/scheme.md, :mod:`qpbench.model.limited_task`). (2) At ``t = d``,
arm ``i``'s QP above is exactly factor ``i`` of the split of the centralised bounded QP (hard and
soft; proof in :mod:`qpbench.backends._bounded`: separable cost, feasible set a product over the
arms, ``Jb'Jb`` block diagonal), so the arms' responses together are its unique minimiser ``x*``.
(3) After ``R`` rounds ``||t - d|| <= C rho^R`` (warm start), and the minimiser of a strongly
convex QP is a Lipschitz function of the right-hand side of its linear constraints on the set where
it is feasible (it is piecewise affine there), so ``||x - x*|| <= L_i C rho^R``: the same geometric
convergence as the equality-only case, with a constant. What it needs: the hard step feasible
(``d_i`` in the reachable set ``{J_i x : lb_i <= x <= ub_i}`` of every arm), and the truncated
target ``t_i`` feasible too; where ``d_i`` lies on the boundary of that set a truncated ``t_i``
may fall outside it, and the step is reported ``infeasible`` naming the arms (as it is when the
step itself is infeasible). For the soft task the arm's QP is always feasible and there is no
condition. In the soft form the announced ``a_i`` is the task acceleration the arm aims at, not
the one it achieves (they differ by the residual the limits force): ``d`` depends only on the
states, so that is what the arms must agree on. General inequalities (torque rows ``G x <= h``)
are not handled (their per-arm active set is not in :mod:`qpbench.backends._bounded`): such a step
fails with that reason.

**Rows shared by two arms** (collision rows ``G x <= h``, :mod:`qpbench.model.collision`; each row
has nonzeros in the columns of its two arms only). The arms negotiate them by dual decomposition
(:func:`negotiate`). With multipliers ``lambda >= 0`` (one per row, kept by both of its arms), the
Lagrangian of the centralised limited QP (``t = d``) is separable: arm ``i``'s part is its bounded
QP above with the cost ``c_i + G_i' lambda``, whose minimiser ``x_i(lambda)`` it computes alone. The
dual function ``q(lambda) = min_x L(x, lambda)`` is concave with gradient ``G x(lambda) - h``, and
since every arm's Hessian is at least ``I`` (``I``, or ``I + w J_i'J_i``, on the arm's feasible set)
that gradient is Lipschitz with ``||G x(l1) - G x(l2)|| <= ||G G'|| ||l1 - l2||`` in the metric of
``D = diag(sum_s |G_r . G_s|)`` (``D - G G'`` is diagonally dominant, so ``D >= G G'``): the
projected gradient step ``lambda <- max(0, lambda + D^{-1} (G x - h))`` with Nesterov's
extrapolation converges to a maximiser ``lambda*`` at the rate ``O(1/k^2)`` in the dual value, and
``x(lambda*)`` is the centralised minimiser (strong duality holds for a feasible convex QP with linear
constraints; ``x(lambda)`` is unique and continuous in ``lambda``). Each ``D_rr`` needs only the
rows that share an arm with row ``r``, and each round the two arms of a row exchange ``G_ri x_i``
(two messages per row). The multipliers are warm from the previous step; the negotiation stops at
``dual_tolerance`` (feasibility and complementarity, relative to ``max(1, |h|)``) or after
``dual_rounds`` rounds. The rows are negotiated after the consensus rounds, on their targets: at
convergence of both, the answer is the centralised one, and it depends on the neighbours through the
rows (unlike the equality-only scheme, whose equilibrium is per arm). Torque rows together with
collision rows are not handled (the step fails with the reason).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from qpbench.backends._bounded import bounded_arm_solves
from qpbench.backends.base import FAILED, INFEASIBLE, Capabilities, Solution
from qpbench.backends.distributed.base import DistributedBackend
from qpbench.backends.distributed.runtime import Agent
from qpbench.core._jit import kernel, read_only
from qpbench.model.collision import couples_arms
from qpbench.model.terms import AgentView

POSITION, VELOCITY, ACTION = 0, 1, 2


@dataclass
class ArmQP:
    """Arm ``i``'s QP ``min 1/2 x'x + c'x  s.t.  J x = t`` (``x`` rad/s^2, ``t`` m/s^2), with the
    arm's bounds ``lower <= x <= upper`` when given (hard task, ``eps = 0``), or the soft task's
    ``min 1/2 x'x + c'x + 1/(2 eps) ||J x - t||^2`` over the bounds (``eps = 1/w``).

    Equality-only: ``x = -c + J'y``, ``(J J') y = t + J c`` (:func:`_arm_qp`, a Cholesky of the
    ``m x m`` ``J J'``). With bounds: the exact per-arm active set of
    :func:`qpbench.backends._bounded.bounded_arm_solves` (``active``: the arm's active set, read
    as the warm start and updated).
    """

    cost: np.ndarray
    jacobian: np.ndarray
    target: np.ndarray
    lower: np.ndarray | None = None
    upper: np.ndarray | None = None
    eps: float = 0.0
    active: np.ndarray | None = None

    def solve(self, out: np.ndarray | None = None) -> np.ndarray:
        out = np.empty(self.jacobian.shape[1]) if out is None else out
        if self.lower is not None:
            if not self.solve_bounded(out):
                raise np.linalg.LinAlgError("the arm's bounded QP is infeasible at this target")
            return out
        if not _arm_qp(self.jacobian, self.cost, self.target, out):
            raise np.linalg.LinAlgError("J_i J_i' is not positive definite (a singular arm, against Assumption 1)")
        return out

    def solve_bounded(self, out: np.ndarray) -> bool:
        """The bounded QP into ``out``; False when it is infeasible (``out`` then holds the
        candidate of least KKT violation)."""
        m, n = self.jacobian.shape
        if self.active is None:
            self.active = np.zeros(n, dtype=np.int8)
        bad = bounded_arm_solves(
            np.ascontiguousarray(self.jacobian, dtype=float).ravel(),
            np.array([0, n], dtype=np.int64),
            np.ascontiguousarray(self.cost, dtype=float),
            np.ascontiguousarray(self.target, dtype=float).reshape(1, m),
            (np.ascontiguousarray(self.lower, dtype=float), np.ascontiguousarray(self.upper, dtype=float)),
            float(self.eps),
            self.active,
            (out, np.empty((1, m)), np.empty(n), np.empty(1)),
        )
        return bad == 0


@dataclass(frozen=True)
class BoundedView(AgentView):
    """Arm ``i``'s view of a limited step: the :class:`~.terms.AgentView` with the arm's own
    bounds ``lower``, ``upper`` (rad/s^2, from its own state and limits) and ``eps = 1/w`` of the
    soft task (0 for the hard one); ``cost`` is the arm's block of the scheme's ``c`` (for the soft
    task not the QP's ``q = c - w Jb'd``, which holds the team's ``d``)."""

    lower: np.ndarray | None = None
    upper: np.ndarray | None = None
    eps: float = 0.0


_NO_COMMAND = np.zeros(3)


class BestResponseAgent(Agent):
    """One arm of ``best-response``: its action ``a_i`` (m/s^2) and joint accelerations ``x_i``."""

    def __init__(self, index, neighbours, inbox) -> None:
        super().__init__(index, neighbours, inbox)
        self.view: AgentView | None = None
        self.a: np.ndarray | None = None
        self.x: np.ndarray | None = None
        self._message: np.ndarray | None = None
        self.active: np.ndarray | None = None  # the arm's active set (bounded steps), kept across steps
        self.infeasible = False  # the last response's bounded QP was infeasible at its target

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
            (v.position, v.velocity, v.drift, self.a),
            (v.weights, rows, self.inbox.heard(3), v.pinned, v.diagonal),
            (r, rd, rdd),
            (v.damping, v.stiffness),
            target,
        )
        if isinstance(v, BoundedView) and v.lower is not None:  # per-arm bounds (module docstring)
            arm = ArmQP(v.cost, v.jacobian, target, v.lower, v.upper, v.eps, self.active)
            self.infeasible = not arm.solve_bounded(self.x)
            self.active = arm.active
        else:
            ArmQP(v.cost, v.jacobian, target).solve(self.x)
        self.a = target + v.drift  # = J_i x_i + Jd_i qd_i (hard task, feasible target)
        self._message[ACTION] = self.a

    def action(self) -> np.ndarray:
        return self.x.copy()


@kernel
def _target(own, neighbours, reference, gains, out):  # pragma: no cover
    """``a_i^target - Jd_i qd_i`` (module docstring) into ``out``, from the arm's ``own = (A_i,
    Ad_i, Jd_i qd_i, a_i)``, ``neighbours = (W_ik, rows, heard, v_i, d_i + v_i)`` with the rows
    ``[A_k; Ad_k; a_k]`` (a neighbour not heard from counts as equal to arm ``i``), ``reference
    = (r, rd, rdd)`` (read only when ``v_i > 0``) and ``gains = (kappa_1, kappa_2)``."""
    position, velocity, drift, a_own = own
    weights, rows, heard, pinned, diagonal = neighbours
    r, rd, rdd = reference
    damping, stiffness = gains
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
    #: per-arm bounds (joint limits) yes; general inequalities G x <= h fail the step with the reason
    capabilities = Capabilities(inequalities=True, warm_start=False, dynamic=False, structure=True)
    DEFAULTS: dict = {"compiled": True, "dual_rounds": 5000, "dual_tolerance": 1e-10}

    def _agent(self, index, neighbours, inbox):
        return BestResponseAgent(index, neighbours, inbox)

    def _build(self, qp) -> None:
        super()._build(qp)
        self._active = None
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

    def views(self, qp) -> list:
        """Each arm's view; on a limited step with its bounds (:class:`BoundedView`)."""
        views = super().views(qp)
        if not qp.has_inequalities:
            return views
        off = qp.structure.offsets
        lb, ub, c, eps = _bounds(qp)
        return [
            BoundedView(
                **{**{f.name: getattr(v, f.name) for f in fields(AgentView)}, "cost": c[off[i] : off[i + 1]]},
                lower=lb[off[i] : off[i + 1]],
                upper=ub[off[i] : off[i + 1]],
                eps=eps,
            )
            for i, v in enumerate(views)
        ]

    def solve(self, qp, prepared=None):
        mismatch = self.channel_mismatch(qp)  # (created for another problem's [communication])
        if mismatch:
            return Solution(None, FAILED, reason=mismatch)
        if qp.has_inequalities and qp.G is not None and couples_arms(qp) and qp.structure.collision_start == 0:
            return self._solve_collision(qp, prepared)
        if qp.has_inequalities and qp.G is not None:
            return Solution(
                None,
                FAILED,
                reason=f"{self.name} takes per-arm bounds; general inequalities G x <= h (torque rows) are not "
                "implemented",
            )
        if (
            not getattr(self, "_fast", False)
            or self.network is None
            or qp.structure is None
            or qp.structure.local is None
        ):
            sol = super().solve(qp, prepared)
            if sol.ok and qp.has_inequalities and self.network is not None:
                arms = [a.index + 1 for a in self.network.agents if a.infeasible]
                if arms:
                    return _infeasible(self.name, qp, arms, sol)
            return sol
        st, terms = qp.structure, qp.structure.local
        x, messages = self._compiled_rounds(qp, qp.q)
        sol = Solution(x, iterations=self.channel_settings.rounds, extras={"messages": messages, "lost": 0})
        if qp.has_inequalities:  # the last round's responses with the arms' bounds (module docstring)
            lb, ub, c, eps = _bounds(qp)
            if self._active is None or self._active.size != qp.n:
                self._active = np.zeros(qp.n, dtype=np.int8)
            s, m = st.arms, st.task_dim
            violation = np.empty(s)
            bounded_arm_solves(
                st.stacked,
                st.offsets,
                c,
                np.ascontiguousarray(self._a - terms.drifts),  # the targets t_i of the last round
                (lb, ub),
                eps,
                self._active,
                (x, np.empty((s, m)), np.empty(qp.n), violation),
            )
            arms = [int(i) + 1 for i in np.flatnonzero(~(violation <= 1e-7))]  # _bounded's ACCEPT
            if arms:
                self._active[:] = 0
                return _infeasible(self.name, qp, arms, sol)
        return sol

    def _compiled_rounds(self, qp, cost: np.ndarray) -> tuple[np.ndarray, int]:
        """This step's consensus rounds on a perfect channel in one compiled call
        (:func:`_jacobi_rounds`, the responses to ``cost``'s linear term): the last round's
        answer ``x`` (rad/s^2) and the messages the rounds took; the actions ``a_i`` stay in
        ``self._a`` for the next step's warm start."""
        st, terms = qp.structure, qp.structure.local
        if self._a is None:
            self._a = np.array(terms.drifts, dtype=float)  # x_i = 0 before the first response
        x, cost = np.empty(qp.n), read_only(cost)  # (read-only as qp.q: one compilation for every cost)
        ok = _jacobi_rounds(
            (terms.translated, terms.velocities, terms.drifts, st.stacked, st.offsets, cost),
            (self._indptr, self._indices, self._weights, terms.pinning),
            (terms.desired, terms.rate, terms.acceleration),
            (terms.damping, terms.stiffness),
            self._a,
            self.channel_settings.rounds,
            x,
        )
        if not ok:
            raise np.linalg.LinAlgError("J_i J_i' is not positive definite (a singular arm, against Assumption 1)")
        messages = self.channel_settings.rounds * self._edges
        self.network.channel.posted += messages
        self._step += 1
        return x, messages

    _active = None  # the per-joint active set of the last bounded step (compiled path)
    _multipliers = None  # the collision rows' multipliers of the last step (the negotiation's warm start)

    def _targets(self, qp, prepared=None) -> tuple[np.ndarray, int, int] | Solution:
        """The per-arm targets ``t_i = a_i - Jd_i qd_i`` (s x m, m/s^2) after this step's consensus
        rounds (compiled or by the agents), the rounds and the messages they took; a failed
        :class:`Solution` when the agents' step fails."""
        st, terms = qp.structure, qp.structure.local
        if self.network is None:
            self._build(qp)
        if getattr(self, "_fast", False):
            _, messages = self._compiled_rounds(qp, qp.q if st.task == "hard" else st.cost)
            return np.ascontiguousarray(self._a - terms.drifts), self.channel_settings.rounds, messages
        sol = DistributedBackend.solve(self, qp, prepared)
        if not sol.ok:
            return sol
        actions = np.array([agent.a for agent in self.network.agents])
        return np.ascontiguousarray(actions - terms.drifts), sol.iterations, sol.extras["messages"]

    def _solve_collision(self, qp, prepared=None) -> Solution:
        """A step with collision rows (:mod:`qpbench.model.collision`): the consensus rounds give
        the targets, then the two arms of each row negotiate it by dual decomposition (module
        docstring, "Rows shared by two arms")."""
        found = self._targets(qp, prepared)
        if isinstance(found, Solution):
            return found
        targets, rounds, messages = found
        st = qp.structure
        lb, ub, c, eps = _bounds(qp)
        G = qp.G.toarray() if hasattr(qp.G, "toarray") else np.asarray(qp.G)
        h = np.asarray(qp.h)
        if self._multipliers is None or self._multipliers.size != h.size:
            self._multipliers = np.zeros(h.size)
        if self._active is None or self._active.size != qp.n:
            self._active = np.zeros(qp.n, dtype=np.int8)
        x, lam, dual_rounds, worst = negotiate(
            G,
            h,
            st.stacked,
            st.offsets,
            c,
            targets,
            lb,
            ub,
            eps,
            self._multipliers,
            self._active,
            int(self.settings["dual_rounds"]),
            float(self.settings["dual_tolerance"]),
        )
        self._multipliers = lam
        messages += 2 * h.size * dual_rounds  # per round, each arm of a row sends the other its G_ri x_i
        self.network.channel.posted += 2 * h.size * dual_rounds
        extras = {"messages": messages, "lost": 0, "dual_rounds": dual_rounds, "kkt_violation": worst}
        if x is None:
            return Solution(
                None,
                INFEASIBLE,
                reason=f"step {qp.step}: {self.name}: an arm's bounded QP is infeasible at its target while the "
                "collision rows are negotiated",
                iterations=rounds + dual_rounds,
                extras=extras,
            )
        return Solution(x, y_ineq=lam.copy(), iterations=rounds + dual_rounds, extras=extras)


def _bounds(qp) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """``lb``, ``ub`` (infinite where absent), the scheme's cost ``c`` and ``eps = 1/w`` (0 for
    the hard task) of a limited step (:class:`qpbench.model.limited_task.LimitedStructure`)."""
    st = qp.structure
    lb = qp.lb if qp.lb is not None else np.full(qp.n, -np.inf)
    ub = qp.ub if qp.ub is not None else np.full(qp.n, np.inf)
    soft = getattr(st, "task", "hard") == "soft"
    cost = getattr(st, "cost", None)
    if soft and cost is None:
        raise ValueError("a soft limited step without the scheme's cost c (LimitedStructure.cost)")
    return lb, ub, (cost if cost is not None else qp.q), (1.0 / st.weight if soft else 0.0)


def _infeasible(name: str, qp, arms: list[int], sol: Solution) -> Solution:
    return Solution(
        None,
        INFEASIBLE,
        reason=f"step {qp.step}: {name}: the best response of arm(s) {arms} is infeasible within the arm's bounds "
        "at the last round's target (the step itself, or a target not yet converged: module docstring)",
        iterations=sol.iterations,
        extras=sol.extras,
    )


@kernel
def _jacobi_rounds(team, graph, reference, gains, a, rounds, x):  # pragma: no cover
    """``rounds`` synchronous Jacobi rounds of every arm's best response (the arithmetic of
    :class:`BestResponseAgent`: :func:`_target`, then :func:`_arm_qp`), with the perfect
    channel, from the ``team = (A, Ad, drifts, stacked, offsets, c)`` (the rows of every arm),
    the ``graph = (indptr, indices, W_ik, pinning)``, ``reference = (r, rd, rdd)`` and ``gains =
    (kappa_1, kappa_2)``: in each round arm ``i`` reads its own rows, its neighbours' ``[A_k;
    Ad_k; a_k]`` (``indices[indptr[i]:indptr[i + 1]]``, weights ``W_ik``) and ``r_d`` only when
    pinned. ``a`` (s, m) is updated in place; ``x`` receives the last round's accelerations."""
    positions, velocities, drifts, stacked, offsets, c = team
    indptr, indices, weights, pinning = graph
    r, rd, rdd = reference
    damping, stiffness = gains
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


def negotiate(
    G: np.ndarray,
    h: np.ndarray,
    stacked: np.ndarray,
    offsets: np.ndarray,
    cost: np.ndarray,
    targets: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    eps: float,
    multipliers: np.ndarray,
    active: np.ndarray,
    rounds: int,
    tolerance: float,
) -> tuple[np.ndarray | None, np.ndarray, int, float]:
    """The dual decomposition of the rows ``G x <= h`` shared by two arms (module docstring, "Rows
    shared by two arms"): ``(x, lambda, rounds used, largest KKT violation)``; ``x`` None when an
    arm's bounded QP is infeasible at its target.

    Each round every arm ``i`` solves its own bounded QP with the cost ``c_i + G_i' mu``
    (:func:`qpbench.backends._bounded.bounded_arm_solves`; ``G_i`` the arm's columns of the rows),
    the two arms of each row exchange ``G_ri x_i``, and both update ``lambda_r <- max(0, mu_r +
    theta_r (G_r x - h_r) / kappa_r)``: ``kappa_r`` is the row's curvature of the dual, ``G_r dx /
    dlambda_r`` measured by each of its two arms on its own QP (one more solve with ``lambda_r +
    delta``; where it vanishes, the Gershgorin bound ``sum_s |G_r . G_s|``), ``theta_r = 1 / k_r``
    with ``k_r`` the rows of the candidate set (``mu > 0`` or violated) sharing an arm with row ``r``
    (for a PSD dual Hessian ``H``, ``H <= k diag(H)``, so the step is within ``1 / L`` in the metric
    of ``diag(H)``), and ``mu`` the Nesterov extrapolation, restarted when the dual residual grows.
    Stops when the rows are met to ``tolerance max(1, |h|)`` (m/s^2), the multipliers are
    complementary to that accuracy and a round changes them by at most ``tolerance``, or after
    ``rounds`` rounds."""
    R = h.size
    gershgorin = np.maximum(np.abs(G @ G.T).sum(axis=1), 1e-300)
    scale = np.maximum(1.0, np.abs(h))
    s = targets.shape[0]
    arms_of = [np.flatnonzero([np.any(G[r, offsets[i] : offsets[i + 1]] != 0) for i in range(s)]) for r in range(R)]
    responses = _BestResponses(G, stacked, offsets, cost, targets, (lower, upper), eps, active)
    lam = np.maximum(np.asarray(multipliers, dtype=float), 0.0)
    mu = lam.copy()
    momentum = 1.0
    x, trial = np.empty(cost.size), np.empty(cost.size)
    used, worst = 0, np.inf
    for used in range(1, rounds + 1):
        if not responses(mu, x):
            return None, lam, used, float(np.max(responses.violation))
        new = _row_steps(G @ x - h, mu, (x, trial), responses, arms_of, gershgorin)
        if new is None:
            return None, lam, used, float(np.max(responses.violation))
        change = float(np.max(np.abs(new - lam), initial=0.0))
        following = (1.0 + np.sqrt(1.0 + 4.0 * momentum**2)) / 2.0
        mu = new + ((momentum - 1.0) / following) * (new - lam)
        momentum = following
        lam = new
        if change <= tolerance:
            responses(lam, x)
            worst = _kkt_violation(G @ x - h, lam, scale)
            if worst <= tolerance:
                break
            mu, momentum = lam.copy(), 1.0  # restart the extrapolation
    else:
        responses(lam, x)
        worst = _kkt_violation(G @ x - h, lam, scale)
    return x.copy(), lam, used, worst


class _BestResponses:
    """Every arm's bounded QP at the cost ``c + G' y`` for the multipliers ``y`` of the shared
    rows (:func:`qpbench.backends._bounded.bounded_arm_solves`, warm-started from ``active``, which
    it updates): ``responses(y, out)`` writes the arms' solutions into ``out`` and says whether
    every arm's QP was feasible; :attr:`violation` holds each arm's KKT violation."""

    def __init__(self, G, stacked, offsets, cost, targets, box, eps: float, active) -> None:
        s, m = targets.shape
        self.G, self.stacked, self.offsets, self.cost, self.targets = G, stacked, offsets, cost, targets
        self.box, self.eps, self.active = box, eps, active
        self.Lam, self.zbox, self.violation = np.empty((s, m)), np.empty(cost.size), np.empty(s)

    def __call__(self, y: np.ndarray, out: np.ndarray) -> bool:
        outputs = (out, self.Lam, self.zbox, self.violation)
        cost = self.cost + self.G.T @ y
        return (
            bounded_arm_solves(self.stacked, self.offsets, cost, self.targets, self.box, self.eps, self.active, outputs)
            == 0
        )


def _row_steps(residual, mu, points, responses: _BestResponses, arms_of, gershgorin) -> np.ndarray | None:
    """One projected step of the shared rows' multipliers from ``mu`` (:func:`negotiate`'s
    rule): ``lambda_r = max(0, mu_r + residual_r / (kappa_r k_r))`` for the candidate rows (``mu
    > 0`` or violated: ``residual = G x - h > 0``, m/s^2), zero for the others, ``kappa_r`` measured by
    one more best response at ``mu_r + delta`` (``points = (x, trial)``: the arms' responses at
    ``mu`` and the scratch of the probe). None when a probe's QP is infeasible."""
    G = responses.G
    x, trial = points
    candidates = np.flatnonzero((mu > 0) | (residual > 0))
    new = np.zeros(residual.size)
    if not candidates.size:
        return new
    shared = np.zeros(len(responses.targets))
    for r in candidates:
        shared[arms_of[r]] += 1
    for r in candidates:
        delta = 1e-3 * max(1.0, mu[r])
        probe = mu.copy()
        probe[r] += delta
        if not responses(probe, trial):
            return None
        kappa = float(G[r] @ (x - trial)) / delta
        kappa = kappa if kappa > 1e-12 * gershgorin[r] else gershgorin[r]
        k = float(np.max(shared[arms_of[r]]))
        new[r] = max(0.0, mu[r] + residual[r] / (kappa * k))
    return new


def _kkt_violation(residual: np.ndarray, y: np.ndarray, scale: np.ndarray) -> float:
    """The largest of the rows' violation ``max(G x - h) / scale`` and of the complementarity
    ``|y min(G x - h, 0)| / scale`` (``scale = max(1, |h|)``)."""
    feasibility = float(np.max(residual / scale, initial=0.0))
    slack = float(np.max(np.abs(y * np.minimum(residual, 0.0)) / scale, initial=0.0))
    return max(feasibility, slack)
