"""Joint limits of the arms as constraints of the QP of each step (pink-style: one small class per
limit, in :mod:`qpbench.model.joint_limits`), assembled into the builder's :class:`LimitSet`.

- :mod:`qpbench.model.joint_limits`: position, velocity and acceleration limits as bounds on
  ``qdd`` (the acceleration-level conversion, with its discrete-time proof);
- :mod:`qpbench.model.torque_limits`: torque limits ``-tau_max <= M(q) qdd + n(q, qd) <= tau_max``
  as rows ``G x <= h``;
- :mod:`qpbench.model.collision`: collision avoidance between arms, rows ``G x <= h`` that couple two
  arms (capsule distances by coal, a discrete second-order damper with its invariance proof), added
  to the limited QP by :class:`~qpbench.model.collision.CollidingLimitSet` (``[collision]``,
  :mod:`qpbench.spec.collision`);
- :mod:`qpbench.spec.limits`: the validated ``[limits]`` section of a problem file;
- :mod:`qpbench.model.limited_task`: the limited QP of a step, hard or soft task (:class:`LimitSet`);
- :mod:`qpbench.analysis.inequality_reference`: the reference solution of an inequality-constrained
  QP (an interior point cross-checked by an active set), with duals and active sets;
- :mod:`qpbench.analysis.violations`: constraint violations and the check that catches a backend
  ignoring bounds.
"""

from __future__ import annotations

import numpy as np

from qpbench.core.dynamics import TeamDynamics
from qpbench.model.joint_limits import AccelerationLimit, JointLimits, PositionLimit, VelocityLimit
from qpbench.model.limited_task import LimitedStructure, LimitSet, task_residual
from qpbench.model.torque_limits import TorqueLimit, TorqueRows
from qpbench.spec.limits import LimitsSection, team_limits, torque_limits, validate_limits

__all__ = [
    "AccelerationLimit",
    "JointLimits",
    "LimitSet",
    "LimitedStructure",
    "PositionLimit",
    "TorqueLimit",
    "TorqueRows",
    "VelocityLimit",
    "build_limit_set",
    "task_residual",
    "team_limits",
    "validate_limits",
]


def stacked_limits(section: LimitsSection, robot_limits: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """The team's limits (rad, rad/s, rad/s^2, N m) after the section's overrides, stacked over the
    arms (length ``N`` each), with the kinds not in ``section.apply`` left out (infinite)."""
    arms = team_limits(section.overrides, robot_limits)
    out = {key: np.concatenate([arm[key] for arm in arms]) for key in arms[0]}
    if "position" not in section.apply:
        out["position_lower"], out["position_upper"] = (
            -np.inf * np.ones_like(out["velocity"]),
            np.inf * np.ones_like(out["velocity"]),
        )
    for kind in ("velocity", "acceleration"):
        if kind not in section.apply:
            out[kind] = np.full_like(out[kind], np.inf)
    if "torque" in out:
        out["torque"] = (
            torque_limits(section.overrides, section.torque_scale, robot_limits)
            if section.torque
            else np.full_like(out["torque"], np.inf)
        )
    return out


def build_limit_set(
    section: LimitsSection,
    robot_limits: list[dict[str, np.ndarray]],
    consensus: np.ndarray,
    arms: list | None = None,
) -> LimitSet:
    """The builder's :class:`LimitSet` from a problem's ``[limits]`` section and each arm's robot
    limits: the position, velocity and acceleration limits as bounds on ``qdd``
    (:mod:`qpbench.model.joint_limits`), the torque limits as rows ``G x <= h``
    (:mod:`qpbench.model.torque_limits`); ``arms`` (the team's
    :class:`~qpbench.core.kinematics.Arm`, for their dynamics) when the section has
    ``torque = true``; a soft task without a ``weight`` has an infinite one."""
    team = stacked_limits(section, robot_limits)
    limits = []
    if "acceleration" in section.apply:
        limits.append(AccelerationLimit(team["acceleration"]))
    if "velocity" in section.apply:
        limits.append(VelocityLimit(team["velocity"], section.velocity_gain))
    if "position" in section.apply:
        limits.append(
            PositionLimit(
                team["position_lower"],
                team["position_upper"],
                section.position_stiffness,
                section.position_damping,
            )
        )
    torque = None
    if section.torque:
        if arms is None:
            raise ValueError("torque limits need the team's arms (their dynamics)")
        torque = TorqueLimit(TeamDynamics(arms), team["torque"])
    weight = np.inf if section.weight is None else section.weight
    return LimitSet(JointLimits(tuple(limits)), section.task, weight, consensus, torque)
