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
from .qp import arm_groups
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


@dataclass
class TeamKinematicsState:
    """Kinematic quantities of the whole team at one state, stacked by arm.

    ``positions`` ``f_i(q_i)`` (m), ``velocities`` ``J_i qd_i`` (m/s) and ``drifts``
    ``Jd_i qd_i`` (m/s^2) are ``(s, 3)``; ``jacobians`` maps each joint count ``n`` to the
    ``(g, 3, n)`` positional Jacobians (m/rad) of the ``g`` arms with ``n`` joints, in the order of
    :attr:`TeamKinematics.groups`.
    """

    positions: np.ndarray
    velocities: np.ndarray
    drifts: np.ndarray
    jacobians: dict[int, np.ndarray]


class TeamKinematics:
    """The arms of the team in a few pinocchio models (``pin.appendModel``), evaluated together.

    Each arm's model is appended to the world at its base placement with its joint and frame
    names prefixed by ``arm<i>/``, a few arms per model (:attr:`CHUNK_JOINTS`), so that the
    models' joints in order are the stacked ``q`` of SCHEME.md. Per model, one
    ``pin.computeJointJacobiansTimeVariation(q, qd)`` gives the world-frame joint Jacobian
    ``J^W = [J_v; J_w]`` (``6 x N``, the spatial velocity at the world origin) and its time
    derivative ``dJ^W``; ``pin.updateFramePlacements`` gives the end-effector positions ``p_i``.
    The positional Jacobian and the drift of SCHEME.md follow for all arms at once, with ``x``
    the cross product and the columns of arm ``i``:

        J_i       = J_v - [p_i]x J_w                           (m/rad)
        J_i qd_i  = pd_i,    w_i = J_w qd_i                     (m/s, rad/s)
        Jd_i qd_i = dJ_v qd_i - p_i x (dJ_w qd_i) - pd_i x w_i  (m/s^2)

    (the derivative of ``J_v - [p]x J_w`` along the motion, applied to ``qd``; this equals
    pinocchio's classical acceleration of the frame with ``qdd = 0``, which the tests check
    against :meth:`Arm.evaluate`). A Python loop over arms is left only for reading the ``s``
    frame placements. ``qpbench bench`` compares it with a loop over the arms' own models: about
    equal at 8 arms, twice as fast from 64.
    """

    #: joints per pinocchio model: ``pin.Data`` holds several dense ``nv x nv`` matrices (the
    #: mass matrix and its relatives), so a team of thousands of joints is split into models of
    #: at most this many joints (a few arms each), evaluated one after the other.
    CHUNK_JOINTS = 96

    def __init__(self, arms: list[Arm]) -> None:
        self.s = len(arms)
        sizes = np.array([arm.nq for arm in arms])
        offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
        self.N = int(offsets[-1])
        #: the pinocchio models: (model, data, end-effector frame ids, their arms' joint slice,
        #: their first arm)
        self.chunks: list[tuple[pin.Model, pin.Data, list[int], slice, int]] = []
        first = 0
        while first < self.s:
            last = first + 1
            while last < self.s and offsets[last + 1] - offsets[first] <= self.CHUNK_JOINTS:
                last += 1
            model, frames = pin.Model(), []
            for arm in arms[first:last]:
                model = pin.appendModel(model, _prefixed_model(arm), 0, arm.base)
                frames.append(f"arm{arm.index}/{EE_FRAME}")
            self.chunks.append((model, model.createData(), [model.getFrameId(f) for f in frames],
                                slice(int(offsets[first]), int(offsets[last])), first))
            first = last
        #: for each joint count n: (indices of its arms, (g, n) columns of their joints)
        self.groups: dict[int, tuple[np.ndarray, np.ndarray]] = arm_groups(sizes)
        self.uniform = len(self.groups) == 1
        self._Jt = np.empty((self.N, 6))
        self._dJt = np.empty((self.N, 6))

    def evaluate(self, q: np.ndarray, qd: np.ndarray) -> TeamKinematicsState:
        """Positions, positional Jacobians, velocities and drifts of every arm at ``(q, qd)``."""
        positions = np.empty((self.s, 3))
        for model, data, frames, joints, first in self.chunks:
            pin.computeJointJacobiansTimeVariation(model, data, q[joints], qd[joints])
            pin.updateFramePlacements(model, data)
            oMf = data.oMf
            for i, frame in enumerate(frames, first):
                positions[i] = oMf[frame].translation
            if len(self.chunks) == 1:
                Jt, dJt = data.J.T, data.dJ.T
            else:
                Jt, dJt = self._Jt, self._dJt
                Jt[joints] = data.J.T
                dJt[joints] = data.dJ.T
        # J' and dJ' are (N, 6) C-ordered views; arm i's joints are rows, so each group is a
        # (g, n, 6) array and the algebra below is the docstring's, transposed (``[p]x' = -[p]x``).
        velocities = np.empty((self.s, 3))
        drifts = np.empty((self.s, 3))
        jacobians = {}
        for n, (members, columns) in self.groups.items():
            g = len(members)
            if self.uniform:
                Jg, dJg, qdg, p = Jt.reshape(g, n, 6), dJt.reshape(g, n, 6), qd.reshape(g, 1, n), positions
            else:
                Jg, dJg, qdg, p = Jt[columns], dJt[columns], qd[columns][:, None, :], positions[members]
            skew_p = _skew(p)
            jac_t = Jg[:, :, :3] + Jg[:, :, 3:] @ skew_p  # (g, n, 3): J_i'
            vw = qdg @ Jg  # (g, 1, 6): [v_o; w_i]', v_o the velocity at the world origin
            dv = qdg @ dJg  # (g, 1, 6): [dJ_v qd; dJ_w qd]'
            pd = vw[:, :, :3] + vw[:, :, 3:] @ skew_p  # pd_i' = (J_i qd_i)'
            # drift' = (dJ_v qd - p x (dJ_w qd) - pd x w)', with (p x a)' = -a' [p]x
            drift = (dv[:, :, :3] + dv[:, :, 3:] @ skew_p - pd @ _skew(vw[:, 0, 3:]))[:, 0]
            if self.uniform:
                velocities, drifts = pd[:, 0], drift
            else:
                velocities[members] = pd[:, 0]
                drifts[members] = drift
            jacobians[n] = jac_t.transpose(0, 2, 1)
        return TeamKinematicsState(positions, velocities, drifts, jacobians)


def _prefixed_model(arm: Arm) -> pin.Model:
    """The arm's model with its joint and frame names prefixed by ``arm<i>/`` (appendModel needs
    unique names)."""
    model = arm.robot.build_model()
    prefix = f"arm{arm.index}/"
    for j in range(1, model.njoints):
        model.names[j] = prefix + model.names[j]
    for f in range(1, model.nframes):
        frame = model.frames[f]
        frame.name = prefix + frame.name
        model.frames[f] = frame
    return model


#: ``[p]x`` is linear in ``p``: row ``c`` holds the flattened ``[e_c]x``.
_SKEW_BASIS = np.array([[0, 0, 0, 0, 0, -1, 0, 1, 0],
                        [0, 0, 1, 0, 0, 0, -1, 0, 0],
                        [0, -1, 0, 1, 0, 0, 0, 0, 0]], dtype=float)


def _skew(p: np.ndarray) -> np.ndarray:
    """``[p]x`` for each row of ``p`` (g, 3): ``(g, 3, 3)`` with ``[p]x v = p x v``."""
    return (p @ _SKEW_BASIS).reshape(-1, 3, 3)
