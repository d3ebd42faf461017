"""Which type of joint limit binds, step by step, along a closed-loop rollout.

A limited step (:mod:`qpbench.model.limited_task`) bounds ``x = qdd`` (rad/s^2) by the box of
each limit type (:mod:`qpbench.model.joint_limits`) at the step's state ``(q_k, qd_k)``:

- acceleration: ``-a <= qdd <= a``;
- velocity: ``kv (-v - qd_k) <= qdd <= kv (v - qd_k)``;
- position: ``kp (q_min - q_k) - kd qd_k <= qdd <= kp (q_max - q_k) - kd qd_k``;

and, with torque limits (:mod:`qpbench.model.torque_limits`), by the rows
``-tau_max <= tau_k = M(q_k) qdd_k + n(q_k, qd_k) <= tau_max`` (N m; ``tau_k`` by RNEA).

A type is **active** at step ``k`` when some joint's ``qdd_k`` lies on that type's own bound (or,
for torque, ``|tau_k|`` on ``tau_max``) within ``tolerance * max(1, |bound|)`` (rad/s^2, N m;
:data:`TOLERANCE` by default), or beyond it. Each type is tested against its own bound, not the
intersected box: a joint held by its acceleration limit is an acceleration activity even where
the velocity interval would allow more. The share of steps a type binds is the fraction of the
rollout's solved steps (``qdd`` recorded) with that type active.
"""

from __future__ import annotations

import numpy as np

from qpbench.core.dynamics import TeamDynamics
from qpbench.core.records import Rollout
from qpbench.core.robot import team_joint_limits
from qpbench.model.arms import build_arms, problem_topology
from qpbench.model.joint_limits import AccelerationLimit, PositionLimit, VelocityLimit
from qpbench.model.limits import build_limit_set
from qpbench.spec.limits import LimitsSection

#: The limit types, in the order the reports list them.
BOUND_TYPES = ("position", "velocity", "acceleration", "torque")
#: Relative distance (of ``max(1, |bound|)``) within which a bound counts as active.
TOLERANCE = 1e-6
_CLASSES = {"acceleration": AccelerationLimit, "velocity": VelocityLimit, "position": PositionLimit}


def _on_bound(x: np.ndarray, lb: np.ndarray, ub: np.ndarray, tolerance: float) -> np.ndarray:
    """Per entry: ``x`` within ``tolerance max(1, |bound|)`` of ``lb`` or ``ub``, or beyond."""
    with np.errstate(invalid="ignore"):
        low = x <= lb + tolerance * np.maximum(1.0, np.abs(lb))
        high = x >= ub - tolerance * np.maximum(1.0, np.abs(ub))
    return (low & np.isfinite(lb)) | (high & np.isfinite(ub))


def active_by_type(
    limits: LimitsSection,
    robot_limits: list[dict[str, np.ndarray]],
    consensus: np.ndarray,
    arms: list,
    q: np.ndarray,
    qd: np.ndarray,
    qdd: np.ndarray,
    tolerance: float = TOLERANCE,
) -> dict[str, np.ndarray]:
    """Per limit type that applies, a ``(K, N)`` boolean array: joint ``j`` on that type's bound
    at step ``k`` (module docstring).

    Args:
        limits: a problem's ``[limits]`` section (:class:`qpbench.spec.limits.LimitsSection`).
        robot_limits: each arm's robot limits (:meth:`RobotDescription.joint_limits`).
        consensus: ``L + V`` (s x s) of the problem's topology.
        arms: the team's arms (their dynamics, for torque limits).
        q, qd, qdd: ``(K, N)`` states (rad, rad/s) and accelerations (rad/s^2) of ``K`` steps.
        tolerance: relative tolerance of the test.
    """
    if not tolerance >= 0:
        raise ValueError(f"tolerance must be non-negative, got {tolerance!r}")
    q, qd, qdd = (np.atleast_2d(np.asarray(a, dtype=float)) for a in (q, qd, qdd))
    if not (q.shape == qd.shape == qdd.shape):
        raise ValueError(f"q, qd and qdd must have one shape, got {q.shape}, {qd.shape}, {qdd.shape}")
    limit_set = build_limit_set(limits, robot_limits, consensus, arms)
    out: dict[str, np.ndarray] = {}
    for limit in limit_set.limits.limits:
        kind = next(k for k, cls in _CLASSES.items() if isinstance(limit, cls))
        lb, ub = limit.bounds(q, qd)
        out[kind] = _on_bound(qdd, np.broadcast_to(lb, qdd.shape), np.broadcast_to(ub, qdd.shape), tolerance)
    if limit_set.torque is not None:
        dynamics: TeamDynamics = limit_set.torque.dynamics
        tau_max = limit_set.torque.limit
        tau = np.array([dynamics.inverse_dynamics(q[k], qd[k], qdd[k]) for k in range(q.shape[0])])
        tau = tau.reshape(qdd.shape)
        out["torque"] = _on_bound(
            tau, np.broadcast_to(-tau_max, tau.shape), np.broadcast_to(tau_max, tau.shape), tolerance
        )
    return {kind: out[kind] for kind in BOUND_TYPES if kind in out}


def rollout_activity(
    problem, rollout: Rollout, instance=None, tolerance: float = TOLERANCE, arms: list | None = None
) -> dict[str, np.ndarray]:
    """:func:`active_by_type` over the solved steps of ``rollout`` of the limited ``problem``
    (a :class:`qpbench.spec.problem.Problem`); the team's arms are ``arms``, or ``instance``'s
    (:class:`~qpbench.model.instance.Instance`), or built. Empty for a problem without limits."""
    if problem.limits is None or rollout.qdd.size == 0:
        return {}
    solved = np.all(np.isfinite(rollout.qdd), axis=1)
    if arms is None:
        arms = instance.arms if instance is not None else build_arms(problem)
    return active_by_type(
        problem.limits,
        team_joint_limits([arm.robot for arm in arms]),
        problem_topology(problem).consensus,
        arms,
        rollout.q[solved],
        rollout.qd[solved],
        rollout.qdd[solved],
        tolerance,
    )


def active_shares(activity: dict[str, np.ndarray]) -> dict[str, float]:
    """``{type}_active``: the share of steps with some joint on that type's bound, NaN for a type
    that does not apply (or a rollout without solved steps)."""
    out = {}
    for kind in BOUND_TYPES:
        on = activity.get(kind)
        out[f"{kind}_active"] = float(on.any(axis=1).mean()) if on is not None and on.shape[0] else float("nan")
    return out
