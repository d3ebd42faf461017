"""The objects a validated problem's team is made of: its arms (pinocchio models), its graph and
its initial configuration ``q(0)``, from the ``[arms]``, ``[topology]`` and ``[initial]`` sections
(:mod:`qpbench.spec.arms`, :mod:`qpbench.spec.topology`, :mod:`qpbench.spec.initial`)."""

from __future__ import annotations

import weakref

import numpy as np
import scipy.sparse as sp
from scipy.optimize import lsq_linear

from qpbench.core.errors import ProblemFileError, UnreachableTargetError
from qpbench.core.kinematics import Arm, ArmModel, placement
from qpbench.core.topology import DENSE_TOPOLOGY_ARMS, Topology
from qpbench.spec.problem import Problem

#: Each problem's graph, made on first use (:func:`problem_topology`) and kept as long as the problem.
_TOPOLOGIES: weakref.WeakKeyDictionary[Problem, Topology] = weakref.WeakKeyDictionary()


def problem_topology(problem: Problem) -> Topology:
    """The graph of the ``[topology]`` section (``problem.spec.topology``): the graph validation
    built (sparse), made dense on first use for a team of at most :data:`DENSE_TOPOLOGY_ARMS` arms
    and kept sparse (CSR) above (an ``s x s`` array is 800 MB at 10000 arms); kept, read-only,
    shared by every instance of the problem."""
    topology = _TOPOLOGIES.get(problem)
    if topology is None:
        built = problem.spec.topology.graph_built
        W = built.adjacency
        if sp.issparse(W) and W.shape[0] > DENSE_TOPOLOGY_ARMS:
            W = sp.csr_matrix(W, dtype=float)
            W.sort_indices()
            arrays = [W.data, W.indices, W.indptr]
        else:
            W = W.toarray() if sp.issparse(W) else np.array(W, dtype=float)
            arrays = [W]
        v = np.array(built.pinning, dtype=float)
        for array in (*arrays, v):
            array.flags.writeable = False
        topology = _TOPOLOGIES[problem] = Topology(W, v)
    return topology


def build_arms(problem: Problem) -> list[Arm]:
    """The arms of ``[arms]``, each at its base; the arms of one robot share one pinocchio model
    for their one-arm computations (:class:`qpbench.core.kinematics.ArmModel`)."""
    a = problem.spec.arms
    shared = {name: ArmModel(problem.robots[name]) for name in dict.fromkeys(a.robot)}
    return [
        Arm(
            i + 1,
            problem.robots[a.robot[i]],
            placement(list(a.bases[i]), list(a.base_rpy)),
            np.array(a.h[i]),
            shared[a.robot[i]],
        )
        for i in range(a.count)
    ]


def initial_configuration(
    problem: Problem, arms: list[Arm], bounds: tuple[np.ndarray, np.ndarray] | None = None
) -> np.ndarray:
    """``q(0)`` of ``problem``'s ``arms``: given, drawn around each robot's home from the problem's
    seed, or solved by inverse kinematics so that ``f_i(q_i(0)) - h_i = r_d(0)`` (docs/scheme.md,
    "The objective"). With ``bounds`` (the team's position limits ``(lower, upper)``, rad, stacked
    over the arms) an inverse-kinematics start that passes them is solved again within them
    (:func:`bounded_inverse_kinematics`); an arm with no such start is refused
    (:class:`~qpbench.core.errors.ProblemFileError`, naming the arm, the joint, the limit and the
    value). A given or random start is returned as it is (:func:`check_start` refuses it)."""
    init = problem.spec.initial
    if init.q is not None:
        return np.concatenate([np.array(q, dtype=float) for q in init.q])
    if init.mode == "random":
        rng = np.random.default_rng(problem.seed)
        return np.concatenate([arm.home + rng.uniform(-init.spread, init.spread, arm.nq) for arm in arms])
    r0 = problem.path.position(0.0)
    out, offset = [], 0
    for arm in arms:
        q = arm.inverse_kinematics(r0 + arm.h)
        if bounds is not None:
            lower, upper = bounds[0][offset : offset + arm.nq], bounds[1][offset : offset + arm.nq]
            if not ((q >= lower) & (q <= upper)).all():
                try:
                    q = bounded_inverse_kinematics(arm, r0 + arm.h, lower, upper, np.clip(q, lower, upper))
                except UnreachableTargetError as exc:
                    j = int(np.argmax(np.maximum(lower - q, q - upper)))
                    side = "position_upper" if q[j] > upper[j] else "position_lower"
                    limit = upper[j] if q[j] > upper[j] else lower[j]
                    raise ProblemFileError(
                        problem.source,
                        "initial",
                        f"no start within the joint limits puts arm {arm.index} on r_d(0): its inverse kinematics "
                        f"gives joint {j + 1} = {q[j]:.6g} rad past {side} = {limit:.6g} rad, and the solve "
                        f"within the limits misses r_d(0) by {exc.miss:.3g} m (give initial.q, or widen the limit)",
                    ) from None
        out.append(q)
        offset += arm.nq
    return np.concatenate(out)


def bounded_inverse_kinematics(
    arm: Arm,
    target: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    q0: np.ndarray,
    *,
    tolerance: float = 1e-10,
    max_iterations: int = 500,
    damping: float = 1e-6,
) -> np.ndarray:
    """Joint angles within ``lower <= q <= upper`` (rad) that put ``arm``'s end effector at
    ``target`` (m): from ``q0`` (within the bounds), each step is the bounded damped least-squares
    problem ``min ||J dq - e||^2 + damping ||dq||^2`` over ``max(lower - q, -0.5) <= dq <=
    min(upper - q, 0.5)`` (scipy's ``lsq_linear``; ``e = target - f(q)``, ``J`` the positional
    Jacobian), so every iterate stays within the bounds. Raises
    :class:`~qpbench.core.errors.UnreachableTargetError` when it does not reach ``tolerance`` (m)."""
    target = np.asarray(target, dtype=float)
    q = np.clip(np.asarray(q0, dtype=float), lower, upper)
    best_q, best_miss = q.copy(), np.inf
    zero = np.zeros(arm.nq)
    penalty = np.sqrt(damping) * np.eye(arm.nq)
    for _ in range(max_iterations):
        kin = arm.evaluate(q, zero)
        error = target - kin.position
        miss = float(np.linalg.norm(error))
        if miss < best_miss:
            best_q, best_miss = q.copy(), miss
        if miss < tolerance:
            return q
        low = np.maximum(lower - q, -0.5)
        high = np.minimum(upper - q, 0.5)
        high = np.maximum(high, low)  # (a rounding at a bound: an empty box becomes a point)
        step = lsq_linear(
            np.vstack([kin.jacobian, penalty]), np.concatenate([error, zero]), bounds=(low, high), method="bvls"
        ).x
        q = np.clip(q + step, lower, upper)
    raise UnreachableTargetError(
        arm.index, best_miss, target, f"best joint angles within the limits {np.round(best_q, 4).tolist()}"
    )


def check_start(
    problem: Problem, q0: np.ndarray, qd0: np.ndarray, team: dict[str, np.ndarray], joints_per_arm: list[int]
) -> None:
    """Refuse (:class:`~qpbench.core.errors.ProblemFileError` on ``initial``) a start ``(q(0),
    qd(0))`` that passes a limit of ``team`` (:func:`qpbench.model.limits.stacked_limits`: the
    position limits in rad, the velocity limits in rad/s) by more than ``1e-9 max(1, |limit|)``
    (round-off), naming the arm, the joint, the limit and the value: the loop would start outside
    the set its limits keep it in, in every loop mode alike."""
    offsets = np.concatenate([[0], np.cumsum(joints_per_arm)])
    checks = (
        ("position_upper", q0 - team["position_upper"], q0, team["position_upper"], "rad"),
        ("position_lower", team["position_lower"] - q0, q0, team["position_lower"], "rad"),
        ("velocity", np.abs(qd0) - team["velocity"], qd0, team["velocity"], "rad/s"),
    )
    for name, excess, value, limit, unit in checks:
        scale = np.maximum(1.0, np.abs(np.nan_to_num(limit, posinf=1.0, neginf=1.0)))
        over = np.flatnonzero(np.nan_to_num(excess, nan=np.inf) > 1e-9 * scale)
        if over.size:
            j = int(over[np.argmax(excess[over])])
            arm = int(np.searchsorted(offsets, j, side="right")) - 1
            raise ProblemFileError(
                problem.source,
                "initial",
                f"the start is outside the joint limits: arm {arm + 1}, joint {j - int(offsets[arm]) + 1} starts at "
                f"{value[j]:.6g} {unit}, past its {name} limit {limit[j]:.6g} {unit} (limits.apply, limits.overrides): "
                "give a start within the limits",
            )
