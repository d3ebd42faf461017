"""A validated problem made concrete: the arms, the QP builder with its limits, the initial state.

:func:`instantiate` is the one place a :class:`qpbench.spec.problem.Problem` (the problem file's
sections, validated) becomes the objects the closed loop runs: the arms' pinocchio models, the
:class:`~qpbench.model.scheme.SchemeBuilder` with the problem's joint limits
(:func:`qpbench.model.limits.build_limit_set`) and channel, and ``q(0)``, ``qd(0) = 0``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from qpbench.core.errors import ProblemFileError
from qpbench.core.kinematics import Arm
from qpbench.core.robot import team_joint_limits
from qpbench.model.arms import build_arms, check_start, initial_configuration, problem_topology
from qpbench.model.collision import CollidingLimitSet, CollisionAvoidance
from qpbench.model.limits import build_limit_set, stacked_limits
from qpbench.model.scheme import SchemeBuilder
from qpbench.spec.problem import Problem


@dataclass
class Instance:
    """A problem made concrete: the arms, the QP builder, and the initial state."""

    arms: list[Arm]
    builder: SchemeBuilder
    q0: np.ndarray
    qd0: np.ndarray
    steps: int
    period: float


def instantiate(problem: Problem) -> Instance:
    """The arms, the builder (with the problem's limits and channel) and ``(q(0), qd(0) = 0)`` of
    ``problem``; ``q_d`` is the problem's ``initial.q_desired`` or ``q(0)``. With ``[limits]`` the start is
    solved within the position limits and refused when it passes a limit
    (:func:`qpbench.model.arms.check_start`)."""
    arms = build_arms(problem)
    team = None
    if problem.limits is not None:  # the start is solved within, and checked against, the limits
        team = stacked_limits(problem.limits, team_joint_limits([arm.robot for arm in arms]))
    q0 = initial_configuration(
        problem, arms, None if team is None else (team["position_lower"], team["position_upper"])
    )
    if team is not None:
        check_start(problem, q0, np.zeros_like(q0), team, [arm.nq for arm in arms])
    init = problem.spec.initial
    if init.q_desired is not None:
        q_desired = np.concatenate([np.array(q, dtype=float) for q in init.q_desired])
    else:
        q_desired = q0.copy()
    topology = problem_topology(problem)
    limits = None
    if problem.limits is not None:
        limits = build_limit_set(
            problem.limits, team_joint_limits([arm.robot for arm in arms]), topology.consensus, arms
        )
    if problem.collision is not None and limits is not None:  # collision rows (qpbench.model.collision)
        col = problem.collision
        fmt = problem.simulation.matrix_format  # (auto: dense up to 200 joints, qpbench.model.scheme)
        dense = fmt == "dense" or (fmt == "auto" and sum(arm.nq for arm in arms) <= 200)
        avoidance = CollisionAvoidance(
            arms, col.links, col.radius, col.margin, col.stiffness, col.damping, problem.period, col.pairs, dense
        )
        why = avoidance.check_initial(q0)
        if why is not None:
            raise ProblemFileError(problem.source, "collision", f"the arms cannot start there: {why}")
        limits = CollidingLimitSet(limits, avoidance)
    builder = SchemeBuilder(
        arms,
        topology,
        problem.path,
        problem.gains,
        problem.duration,
        q_desired,
        problem.simulation.matrix_format,
        limits=limits,
        communication=problem.communication,
    )
    return Instance(arms, builder, q0, np.zeros_like(q0), problem.steps, problem.period)
