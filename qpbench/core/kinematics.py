"""Per-arm kinematics from pinocchio: end-effector position, positional Jacobian, drift term.

For arm ``i`` with joint angles ``q_i`` (rad) and velocities ``qd_i`` (rad/s), all in the world
frame (docs/scheme.md, notation):

- ``f_i(q_i)`` (m): position of the end-effector frame,
- ``J_i`` (m/rad): the linear rows of the frame Jacobian in ``LOCAL_WORLD_ALIGNED``,
- ``Jd_i qd_i`` (m/s^2): the classical linear acceleration of the frame for ``qdd_i = 0``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import pinocchio as pin

from qpbench.core._jit import kernel
from qpbench.core.errors import UnreachableTargetError
from qpbench.core.resources import CHUNK_JOINTS, CHUNK_TENSOR_BYTES, chunk_joints
from qpbench.core.robot import EE_FRAME, RobotDescription
from qpbench.core.structure import arm_groups, joint_offsets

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


class ArmModel:
    """One robot description's pinocchio model and ``Data``, shared by every arm of that robot for
    its one-arm computations (position, Jacobian, inverse kinematics).

    The model is the robot's, appended to an empty world at the identity
    (``pin.appendModel(pin.Model(), robot.build_model(), 0, SE3.Identity())``, the form
    :class:`Arm` had per arm). :meth:`placed` puts it at one arm's base ``B`` before that arm's
    computation: each joint ``j`` whose parent is the world gets the placement ``B M_j`` (``M_j``
    its placement in the robot's own base frame), exactly what ``appendModel`` at ``B`` gives
    (its product ``(I B) M_j``, with ``I B = B`` exactly), so every result is the one of a model
    of its own, and the world's gravity acts in each base's frame as it would there. Memory: one
    model and one ``Data`` per robot instead of per arm (about 0.09 MiB an arm, measured).
    """

    def __init__(self, robot: RobotDescription) -> None:
        self.robot = robot
        #: the robot's model in its own base frame (what :func:`_prefixed_model` copies)
        self.robot_model = robot.build_model()
        self.model = pin.appendModel(pin.Model(), self.robot_model, 0, pin.SE3.Identity())
        self.data = self.model.createData()
        #: the joints attached to the world, and their placements in the robot's base frame
        self._roots = [j for j in range(1, self.model.njoints) if self.model.parents[j] == 0]
        self._local = [pin.SE3(self.model.jointPlacements[j]) for j in self._roots]
        self._base: pin.SE3 | None = None
        self.ee_frame = self.model.getFrameId(EE_FRAME)
        self.nq = self.model.nq

    def placed(self, base: pin.SE3) -> tuple[pin.Model, pin.Data]:
        """The model placed at ``base`` (the world placement of an arm's base) and its ``Data``."""
        if base is not self._base:
            for j, local in zip(self._roots, self._local):
                self.model.jointPlacements[j] = base * local
            self._base = base
        return self.model, self.data


class Arm:
    """One manipulator of the team: its robot placed at its base, and its offset ``h_i``.

    Args:
        index: the arm's number, 1-based as in the paper.
        robot: its description.
        base: the placement of its base in the world frame.
        h: the constant offset ``h_i`` (m) of docs/scheme.md: ``A_i = f_i(q_i) - h_i``.
        shared: the robot's :class:`ArmModel`, shared with the other arms of the same robot
            (made for this arm when not given).

    The one-arm computations run on the shared model placed at this arm's base
    (:meth:`ArmModel.placed`); :attr:`model` and :attr:`data`, a model of the arm's own at its
    base (what the dynamics and the MuJoCo plant read), are made when first read.
    """

    def __init__(
        self, index: int, robot: RobotDescription, base: pin.SE3, h: np.ndarray, shared: ArmModel | None = None
    ) -> None:
        self.index = index
        self.robot = robot
        self.base = base
        self.h = np.asarray(h, dtype=float)
        if shared is None:
            shared = ArmModel(robot)
        elif shared.robot is not robot and shared.robot != robot:
            raise ValueError(f"arm {index}: the shared model is of robot {shared.robot.name!r}, not {robot.name!r}")
        self.shared = shared
        self.ee_frame = shared.ee_frame
        self.nq = shared.nq
        self._zero = np.zeros(self.nq)

    @cached_property
    def model(self) -> pin.Model:
        """The arm's own pinocchio model, attached to the world at its base placement (frame 0 is
        the universe); made when first read."""
        return pin.appendModel(pin.Model(), self.robot.build_model(), 0, self.base)

    @cached_property
    def data(self) -> pin.Data:
        """``model.createData()``, made when first read."""
        return self.model.createData()

    @property
    def home(self) -> np.ndarray:
        """The robot's nominal configuration (zeros when the description gives none)."""
        if self.robot.home is None:
            return np.zeros(self.nq)
        return np.array(self.robot.home, dtype=float)

    def position(self, q: np.ndarray) -> np.ndarray:
        """End-effector position ``f_i(q_i)`` (m) in the world frame."""
        model, data = self.shared.placed(self.base)
        pin.forwardKinematics(model, data, q)
        return pin.updateFramePlacement(model, data, self.ee_frame).translation.copy()

    def evaluate(self, q: np.ndarray, qd: np.ndarray) -> ArmKinematics:
        """Position, positional Jacobian and drift ``Jd_i qd_i`` at ``(q_i, qd_i)``."""
        (model, data), frame = self.shared.placed(self.base), self.ee_frame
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
        frame = self.ee_frame
        for _ in range(max_iterations):
            error = target - self.position(q)
            model, data = self.shared.placed(self.base)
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
    ``Jd_i qd_i`` (m/s^2) are ``(s, 3)``; ``stacked`` holds the positional Jacobians (m/rad) arm
    after arm, each ``3 x n_i`` row-major from ``3 * offsets[i]``; ``jacobians`` maps each joint
    count ``n`` to the ``(g, 3, n)`` Jacobians of the ``g`` arms with ``n`` joints, in the order
    of :attr:`TeamKinematics.groups` (views of ``stacked`` when every arm has ``n`` joints).
    """

    positions: np.ndarray
    velocities: np.ndarray
    drifts: np.ndarray
    jacobians: dict[int, np.ndarray]
    stacked: np.ndarray


class TeamKinematics:
    """The arms of the team in a few pinocchio models (``pin.appendModel``), evaluated together.

    Each arm's model is appended to the world at its base placement with its joint and frame
    names prefixed by ``arm<i>/``, a few arms per model (:attr:`CHUNK_JOINTS`), so that the
    models' joints in order are the stacked ``q`` of docs/scheme.md. Per model, one
    ``pin.computeJointJacobiansTimeVariation(q, qd)`` gives the world-frame joint Jacobian
    ``J^W = [J_v; J_w]`` (``6 x N``, the spatial velocity at the world origin) and its time
    derivative ``dJ^W``; ``pin.updateFramePlacements`` gives the end-effector positions ``p_i``.
    The positional Jacobian and the drift of docs/scheme.md follow, with ``x`` the cross product and
    the columns of arm ``i``:

        J_i       = J_v - [p_i]x J_w                           (m/rad)
        J_i qd_i  = pd_i,    w_i = J_w qd_i                     (m/s, rad/s)
        Jd_i qd_i = dJ_v qd_i - p_i x (dJ_w qd_i) - pd_i x w_i  (m/s^2)

    (the derivative of ``J_v - [p]x J_w`` along the motion, applied to ``qd``; this equals
    pinocchio's classical acceleration of the frame with ``qdd = 0``, which the tests check
    against :meth:`Arm.evaluate`). ``J^W``, ``dJ^W`` and the frame translations are read through
    the arrays pinocchio exposes on its ``Data`` (views that follow each evaluation), and the
    algebra above is one compiled loop over the arms (:func:`team_terms`).
    """

    #: joints per pinocchio model at most: ``pin.Data`` holds several dense ``nv x nv`` matrices
    #: (the mass matrix and its relatives) and four ``nv x nv x nv`` tensors (the second-order
    #: derivatives of the dynamics, ``32 nv^3`` bytes: 27 MiB at 96 joints, measured 33 MiB a
    #: model in all), so a team of thousands of joints is split into models of a few arms each,
    #: evaluated one after the other.
    CHUNK_JOINTS = CHUNK_JOINTS
    #: bytes the chunks' cubic tensors may take in all (``32 N c^2`` for ``N`` joints in models
    #: of ``c`` joints): the models are made smaller (down to one arm) for large teams, so the
    #: kinematics' memory grows linearly with the arms (:func:`qpbench.core.resources.chunk_joints`).
    CHUNK_TENSOR_BYTES = CHUNK_TENSOR_BYTES

    def __init__(self, arms: list[Arm]) -> None:
        self.s = len(arms)
        sizes = np.array([arm.nq for arm in arms])
        self.offsets = joint_offsets(sizes)
        self.N = int(self.offsets[-1])
        self.chunk_joints = chunk_joints(self.N, self.CHUNK_JOINTS, self.CHUNK_TENSOR_BYTES)
        #: the pinocchio models, each with its arms: see :class:`_Chunk`
        self.chunks: list[_Chunk] = []
        first = 0
        while first < self.s:
            last = first + 1
            while last < self.s and self.offsets[last + 1] - self.offsets[first] <= self.chunk_joints:
                last += 1
            self.chunks.append(_Chunk(arms[first:last], first, self.offsets))
            first = last
        #: for each joint count n: (indices of its arms, (g, n) columns of their joints)
        self.groups: dict[int, tuple[np.ndarray, np.ndarray]] = arm_groups(sizes)
        self.uniform = len(self.groups) == 1
        # entries of ``stacked`` of each group's (g, 3, n) Jacobians, for mixed teams
        self._group_entries = {
            n: (3 * self.offsets[members][:, None] + np.arange(3 * n)[None, :]).reshape(-1, 3, n)
            for n, (members, _) in self.groups.items()
        }

    def evaluate(self, q: np.ndarray, qd: np.ndarray) -> TeamKinematicsState:
        """Positions, positional Jacobians, velocities and drifts of every arm at ``(q, qd)``."""
        terms = np.empty((3, self.s, 3))
        positions, velocities, drifts = terms[0], terms[1], terms[2]
        stacked = np.empty(3 * self.N)
        whole = len(self.chunks) == 1
        for chunk in self.chunks:
            joints = chunk.joints
            if whole:
                pin.computeJointJacobiansTimeVariation(chunk.model, chunk.data, q, qd)
            else:
                pin.computeJointJacobiansTimeVariation(chunk.model, chunk.data, q[joints], qd[joints])
            pin.updateFramePlacements(chunk.model, chunk.data)
            if chunk.all_translations is not None:
                _gather_rows(chunk.all_translations, chunk.frame_ids, positions[chunk.first : chunk.last])
            else:
                for i, translation in enumerate(chunk.translations, chunk.first):
                    positions[i] = translation
            team_terms(
                chunk.J, chunk.dJ, qd, self.offsets, chunk.first, chunk.last, positions, stacked, velocities, drifts
            )
        if self.uniform:
            ((n, _),) = self.groups.items()
            jacobians = {n: stacked.reshape(self.s, 3, n)}
        else:
            jacobians = {n: stacked[entries] for n, entries in self._group_entries.items()}
        return TeamKinematicsState(positions, velocities, drifts, jacobians, stacked)


class _Chunk:
    """One pinocchio model holding the arms ``first .. last - 1`` of the team (joints ``joints``
    of the stacked ``q``), its ``Data``, and the views of ``Data`` read after each evaluation:
    ``J`` and ``dJ`` (``6 x n``, world frame), each end effector's translation, and (when the
    layout allows, :func:`_translations_of`) one view over every frame's translation."""

    def __init__(self, arms: list[Arm], first: int, offsets: np.ndarray) -> None:
        model, frames = pin.Model(), []
        for arm in arms:
            model = pin.appendModel(model, _prefixed_model(arm), 0, arm.base)
            frames.append(f"arm{arm.index}/{EE_FRAME}")
        self.model, self.data = model, model.createData()
        self.first, self.last = first, first + len(arms)
        self.joints = slice(int(offsets[self.first]), int(offsets[self.last]))
        self.frames = [model.getFrameId(f) for f in frames]
        # pinocchio returns these as arrays over the Data's own memory (sized once, at
        # createData), so they show every later evaluation; the tests check that they do.
        self.J, self.dJ = self.data.J, self.data.dJ
        self.translations = [self.data.oMf[f].translation for f in self.frames]
        self.frame_ids = np.array(self.frames, dtype=np.int64)
        self.all_translations = _translations_of(self.data)


def _translations_of(data: pin.Data) -> np.ndarray | None:
    """One ``(nframes, 3)`` array over the translations of all of ``data.oMf``, or None.

    ``data.oMf`` is a ``std::vector`` of placements, one block of memory; the translation of
    each frame is an array over its place in that block, so when those places are equally
    spaced (checked here, frame by frame, against the arrays pinocchio returns) one strided
    view reads them all, and the team gathers its end effectors in one compiled call instead of
    one Python assignment per arm."""
    views = [data.oMf[f].translation for f in range(len(data.oMf))]
    if len(views) < 2:
        return None
    addresses = [view.__array_interface__["data"][0] for view in views]
    stride = addresses[1] - addresses[0]
    if (
        stride <= 0
        or any(a != addresses[0] + k * stride for k, a in enumerate(addresses))
        or any(view.strides != (8,) for view in views)
    ):
        return None
    strided = np.lib.stride_tricks.as_strided(views[0], shape=(len(views), 3), strides=(stride, 8), writeable=False)
    return strided if all(np.array_equal(strided[k], view) for k, view in enumerate(views)) else None


@kernel
def _gather_rows(source, rows, out):  # pragma: no cover
    """``out[i] = source[rows[i]]``."""
    for i in range(rows.size):
        for d in range(out.shape[1]):
            out[i, d] = source[rows[i], d]


@kernel
def team_terms(J, dJ, qd, offsets, first, last, positions, stacked, velocities, drifts):  # pragma: no cover
    """The formulas of :class:`TeamKinematics` for the arms ``first .. last - 1``, whose joints
    are the columns of ``J`` and ``dJ`` (``6 x n``, world frame, the chunk's model) from column
    0: writes ``J_i`` (row-major, from ``stacked[3 * offsets[i]]``), ``J_i qd_i`` into
    ``velocities[i]`` and ``Jd_i qd_i`` into ``drifts[i]``."""
    base = offsets[first]
    for i in range(first, last):
        px, py, pz = positions[i, 0], positions[i, 1], positions[i, 2]
        start, n = offsets[i], offsets[i + 1] - offsets[i]
        entry = 3 * start
        vx = vy = vz = wx = wy = wz = 0.0
        ax = ay = az = bx = by = bz = 0.0
        for j in range(n):
            c = start - base + j
            jvx, jvy, jvz, jwx, jwy, jwz = J[0, c], J[1, c], J[2, c], J[3, c], J[4, c], J[5, c]
            # column j of J_v - [p]x J_w
            stacked[entry + j] = jvx - (py * jwz - pz * jwy)
            stacked[entry + n + j] = jvy - (pz * jwx - px * jwz)
            stacked[entry + 2 * n + j] = jvz - (px * jwy - py * jwx)
            rate = qd[start + j]
            vx += jvx * rate
            vy += jvy * rate
            vz += jvz * rate
            wx += jwx * rate
            wy += jwy * rate
            wz += jwz * rate
            ax += dJ[0, c] * rate
            ay += dJ[1, c] * rate
            az += dJ[2, c] * rate
            bx += dJ[3, c] * rate
            by += dJ[4, c] * rate
            bz += dJ[5, c] * rate
        # pd = v_o - p x w ;  drift = dJ_v qd - p x (dJ_w qd) - pd x w
        pdx = vx - (py * wz - pz * wy)
        pdy = vy - (pz * wx - px * wz)
        pdz = vz - (px * wy - py * wx)
        velocities[i, 0], velocities[i, 1], velocities[i, 2] = pdx, pdy, pdz
        drifts[i, 0] = ax - (py * bz - pz * by) - (pdy * wz - pdz * wy)
        drifts[i, 1] = ay - (pz * bx - px * bz) - (pdz * wx - pdx * wz)
        drifts[i, 2] = az - (px * by - py * bx) - (pdx * wy - pdy * wx)


def _prefixed_model(arm: Arm) -> pin.Model:
    """The arm's model with its joint and frame names prefixed by ``arm<i>/`` (appendModel needs
    unique names)."""
    model = pin.Model(arm.shared.robot_model)  # a copy: the description is parsed once per robot
    prefix = f"arm{arm.index}/"
    for j in range(1, model.njoints):
        model.names[j] = prefix + model.names[j]
    for f in range(1, model.nframes):
        frame = model.frames[f]
        frame.name = prefix + frame.name
        model.frames[f] = frame
    return model
