"""Per-arm kinematics from pinocchio: end-effector position, positional Jacobian, drift term.

For arm ``i`` with joint angles ``q_i`` (rad) and velocities ``qd_i`` (rad/s), all in the world
frame (SCHEME.md, notation):

- ``f_i(q_i)`` (m): position of the end-effector frame,
- ``J_i`` (m/rad): the linear rows of the frame Jacobian in ``LOCAL_WORLD_ALIGNED``,
- ``Jd_i qd_i`` (m/s^2): the classical linear acceleration of the frame for ``qdd_i = 0``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from .errors import UnreachableTargetError
from .robot import EE_FRAME, RobotDescription

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


def placement(xyz, rpy) -> pin.SE3:
    """SE3 placement from a translation (m) and roll-pitch-yaw angles (rad)."""
    return pin.SE3(pin.rpy.rpyToMatrix(*map(float, rpy)), np.asarray(xyz, dtype=float))


@dataclass
class ArmKinematics:
    """Kinematic quantities of one arm at one state."""

    position: np.ndarray  # (3,) m
    jacobian: np.ndarray  # (3, n_i) m/rad
    drift: np.ndarray  # (3,) m/s^2, Jd_i qd_i


class Arm:
    """One manipulator of the team: its pinocchio model placed at its base, and its offset ``h_i``.

    Args:
        index: the arm's number, 1-based as in the paper.
        robot: its description.
        base: the placement of its base in the world frame.
        h: the constant offset ``h_i`` (m) of SCHEME.md: ``A_i = f_i(q_i) - h_i``.
    """

    def __init__(self, index: int, robot: RobotDescription, base: pin.SE3, h: np.ndarray) -> None:
        self.index = index
        self.robot = robot
        self.base = base
        self.h = np.asarray(h, dtype=float)
        arm_model = robot.build_model()
        # Attach the arm to the world at its base placement (frame 0 is the universe).
        self.model = pin.appendModel(pin.Model(), arm_model, 0, base)
        self.data = self.model.createData()
        self.ee_frame = self.model.getFrameId(EE_FRAME)
        self.nq = self.model.nq
        self._zero = np.zeros(self.nq)

    @property
    def home(self) -> np.ndarray:
        """The robot's nominal configuration (zeros when the description gives none)."""
        if self.robot.home is None:
            return np.zeros(self.nq)
        return np.array(self.robot.home, dtype=float)

    def position(self, q: np.ndarray) -> np.ndarray:
        """End-effector position ``f_i(q_i)`` (m) in the world frame."""
        pin.forwardKinematics(self.model, self.data, q)
        return pin.updateFramePlacement(self.model, self.data, self.ee_frame).translation.copy()

    def evaluate(self, q: np.ndarray, qd: np.ndarray) -> ArmKinematics:
        """Position, positional Jacobian and drift ``Jd_i qd_i`` at ``(q_i, qd_i)``."""
        model, data, frame = self.model, self.data, self.ee_frame
        pin.forwardKinematics(model, data, q, qd, self._zero)
        pin.computeJointJacobians(model, data)
        position = pin.updateFramePlacement(model, data, frame).translation.copy()
        jacobian = pin.getFrameJacobian(model, data, frame, _LWA)[:3].copy()
        drift = pin.getFrameClassicalAcceleration(model, data, frame, _LWA).linear.copy()
        return ArmKinematics(position, jacobian, drift)

    def inverse_kinematics(
        self,
        target: np.ndarray,
        q0: np.ndarray | None = None,
        *,
        tolerance: float = 1e-10,
        max_iterations: int = 500,
        damping: float = 1e-6,
    ) -> np.ndarray:
        """Joint angles that put the end effector at ``target`` (m), by damped least squares.

        Iterates ``q <- q + J' (J J' + damping I)^{-1} (target - f(q))`` from ``q0`` (the robot's
        home by default) with a step bounded to 0.5 rad. Raises
        :class:`UnreachableTargetError` with the distance it misses by when it does not reach
        ``tolerance`` (m).
        """
        target = np.asarray(target, dtype=float)
        q = (self.home if q0 is None else np.asarray(q0, dtype=float)).copy()
        best_q, best_miss = q.copy(), np.inf
        model, data, frame = self.model, self.data, self.ee_frame
        for _ in range(max_iterations):
            error = target - self.position(q)
            miss = float(np.linalg.norm(error))
            if miss < best_miss:
                best_q, best_miss = q.copy(), miss
            if miss < tolerance:
                return q
            J = pin.computeFrameJacobian(model, data, q, frame, _LWA)[:3]
            step = J.T @ np.linalg.solve(J @ J.T + damping * np.eye(3), error)
            largest = float(np.max(np.abs(step)))
            if largest > 0.5:
                step *= 0.5 / largest
            q = pin.integrate(model, q, step)
        raise UnreachableTargetError(self.index, best_miss, target, f"best joint angles {np.round(best_q, 4).tolist()}")
