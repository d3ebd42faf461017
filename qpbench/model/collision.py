"""Collision avoidance between arms as inequality rows ``G x <= h`` that couple two arms.

**Geometry.** Each arm carries capsules on some of its bodies (``[collision] links``,
:mod:`qpbench.spec.collision`): body ``j``'s capsule is the segment from joint ``j``'s origin to
joint ``j + 1``'s (the last body's, to the end-effector frame), both fixed in body ``j``, inflated
by the radius ``r`` (m). For a pair of arms ``(a, b)`` and a capsule ``u`` of ``a`` and ``v`` of
``b``, ``d(q)`` (m) is the distance between the two capsules' surfaces: the distance between
their segments (placed by pinocchio's forward kinematics) less ``2 r``, computed for every pair
of the step at once (:func:`capsule_contacts`; what ``coal.distance`` gives on ``coal.Capsule``
shapes, against which the tests check it). Its gradient is, with ``p_a``, ``p_b`` the nearest
points (world frame) and ``n = (p_b - p_a) / ||p_b - p_a||`` the normal::

    dd/dq_a = -n' J_a(p_a),    dd/dq_b = n' J_b(p_b),    dd/dq_k = 0 for every other arm k,

``J_a(p)`` (m/rad) the Jacobian of the point ``p`` held fixed in body ``u`` (pinocchio's joint
Jacobian in ``LOCAL_WORLD_ALIGNED``, shifted from the joint's origin ``o`` to ``p``: ``J_lin -
[p - o]_x J_ang``). This is the envelope theorem: ``d`` is the minimum of ``||x_b - x_a||`` over
points of the two segments (minus ``2 r``), and where the minimiser is unique its derivative is
that of the distance between the minimising points, held fixed on their bodies.

**The damper, in the closed loop's discrete time.** The loop integrates by semi-implicit Euler
with period ``tau`` (docs/scheme.md, "The robot update"): ``qd_{k+1} = qd_k + tau qdd_k``, ``q_{k+1} =
q_k + tau qd_{k+1}``; so ``q_{k-1} = q_k - tau qd_k`` and ``q_{k+1} = qbar_k + tau^2 qdd_k`` with
``qbar_k = q_k + tau qd_k`` (where the arms coast to with ``qdd = 0``): both follow from the state
``(q_k, qd_k)`` of the step alone. With the margin ``d_s`` (m), let::

    e_k = d(q_k) - d_s,       u_k = (e_k - e_{k-1}) / tau   (e_{k-1} = d(q_k - tau qd_k) - d_s),
    ebar_k = d(qbar_k) - d_s, gbar_k = dd/dq (qbar_k).

Then ``e_{k+1} = ebar_k + tau^2 gbar_k' qdd_k + rho_k`` with the remainder ``rho_k = O(tau^4
||qdd_k||^2)`` (``d`` twice differentiable between changes of the nearest features). Each row is
the discrete second-order damper ``(u_{k+1} - u_k) / tau >= -kp e_k - kd u_k`` with the remainder
dropped::

    -gbar_k' qdd_k <= kp e_k + kd u_k + (ebar_k - 2 e_k + e_{k-1}) / tau^2         (m/s^2)

(the last term is the second difference of the distance along the coasting motion, the
discrete ``qd' (d^2 d / dq^2) qd``). Its entries couple the columns of arm ``a`` and arm ``b``.

**Invariance (proof).** Write ``c = 1 - kd tau > 0`` and let ``beta > 0`` be a root of ``c beta^2 +
(tau kp - kd) beta + kp = 0`` (it exists under the conditions of
:func:`qpbench.spec.limits.position_gains_problem`, checked on the section; the larger root is
:func:`qpbench.model.joint_limits.invariance_rate`). Suppose every step's answer meets its row and
``rho_k = 0``. Then ``u_{k+1} = u_k + tau a_k >= c u_k - tau kp e_k`` with ``a_k = (u_{k+1} -
u_k)/tau``, and ``e_{k+1} = e_k + tau u_{k+1}`` holds by the definition of ``u``. For ``w_k = beta
e_k + u_k``::

    w_{k+1} = beta e_k + (1 + beta tau) u_{k+1} >= (1 + beta tau) c u_k + (beta - (1 + beta tau) tau kp) e_k
            = (1 + beta tau) c w_k,

since ``beta - (1 + beta tau) tau kp = (1 + beta tau) c beta`` is the quadratic above. So ``w_0 >=
0`` gives ``w_k >= 0`` for every ``k``, i.e. ``u_{k+1} >= -beta e_{k+1}``, and ``e_{k+1} = e_k +
tau u_{k+1} >= e_k - tau beta e_{k+1}`` gives ``e_{k+1} >= e_k / (1 + beta tau)``: by induction
``e_k >= 0``, the capsules stay at least ``d_s`` apart at every step. At the first step ``qd_0 = 0``
gives ``u_0 = 0`` and ``w_0 = beta e_0``, so the arms must start outside the margin (checked,
:meth:`CollisionAvoidance.check_initial`). What the proof does not cover: the remainder ``rho_k``
(of order ``tau^4 ||qdd||^2`` times the distance's curvature: below 1e-9 m per step at ``tau = 1
ms``), a solver that meets the row only to ``delta`` (m/s^2; the distance then moves by ``O(delta /
kp)``, as for :class:`~qpbench.model.joint_limits.PositionLimit`), and a plant that is not this
integrator (MuJoCo). The closed loop's recorded distances are therefore checked against ``d_s``
with a tolerance (:mod:`qpbench.analysis.collision`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import coal
import numpy as np
import pinocchio as pin
import scipy.sparse as sp
from scipy.spatial import cKDTree

from qpbench.core.kinematics import Arm
from qpbench.core.qp import QPSnapshot
from qpbench.core.resources import COLLISION_CHUNK_ROWS, check_collision_memory
from qpbench.core.robot import EE_FRAME
from qpbench.model.limited_task import LimitedStructure, LimitSet

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


@dataclass(frozen=True)
class Capsule:
    """Body ``body`` (1-based joint number) of an arm: its segment's far end ``end`` (m, in the
    body's joint frame; the near end is the origin), the capsule's pose ``local`` in that frame
    (centre, axis along z, as coal's ``Capsule`` has it), ``length`` (m), ``radius`` (m) and the
    coal shape (the reference the batched distances are checked against)."""

    body: int
    end: np.ndarray
    local: pin.SE3
    length: float
    radius: float
    shape: coal.Capsule = field(repr=False, compare=False)


class RobotGeometry:
    """One robot's capsules on its own pinocchio model (in the robot's base frame; every arm of
    that robot shares it, placed at its base by :class:`CollisionAvoidance`), with a ``Data`` of
    its own (the builder's kinematics keep theirs).

    Args:
        robot_model: the robot's pinocchio model in its own base frame, with the end-effector
            frame (:attr:`qpbench.core.kinematics.ArmModel.robot_model`).
        bodies: the 1-based bodies that carry a capsule.
        radius: the capsules' radius ``r`` (m).
        label: the robot, for the error of a body without a segment.
    """

    def __init__(self, robot_model: pin.Model, bodies: tuple[int, ...], radius: float, label: str) -> None:
        self.model = robot_model
        self.data = robot_model.createData()
        self.nq = robot_model.nq
        ee = robot_model.frames[robot_model.getFrameId(EE_FRAME)]
        capsules = []
        for body in bodies:
            if body < robot_model.njoints - 1:
                end = np.array(robot_model.jointPlacements[body + 1].translation, dtype=float)
            else:
                if ee.parentJoint != body:
                    raise ValueError(f"{label}: the end-effector frame is not on body {body}")
                end = np.array(ee.placement.translation, dtype=float)
            length = float(np.linalg.norm(end))
            axis = end / length if length > 0 else np.array([0.0, 0.0, 1.0])
            rotation = pin.Quaternion.FromTwoVectors(np.array([0.0, 0.0, 1.0]), axis).matrix()
            local = pin.SE3(rotation, end / 2.0)
            capsules.append(Capsule(body, end, local, length, radius, coal.Capsule(radius, length)))
        self.capsules = tuple(capsules)
        self.bodies = tuple(c.body for c in capsules)
        #: (c, 3) each capsule's far end in its body's frame (m)
        self.ends = np.array([c.end for c in capsules], dtype=float).reshape(-1, 3)
        # the farthest any joint origin or the end effector gets from the base origin: the sum of the offsets
        offsets = [np.linalg.norm(robot_model.jointPlacements[j].translation) for j in range(1, robot_model.njoints)]
        self.reach = float(sum(offsets) + np.linalg.norm(ee.placement.translation) + radius)

    def frames(self, q: np.ndarray, jacobians: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Each capsule body's origin (c, 3; m) and rotation (c, 3, 3) in the robot's base frame
        at ``q`` (rad); with ``jacobians`` (c, 6, >= n), their joint Jacobians (linear rows first,
        ``LOCAL_WORLD_ALIGNED`` in the base frame, m/rad and 1) written into its first n columns."""
        if jacobians is None:
            pin.forwardKinematics(self.model, self.data, q)
        else:
            pin.computeJointJacobians(self.model, self.data, q)  # (its forward pass places oMi too)
        origins = np.empty((len(self.bodies), 3))
        rotations = np.empty((len(self.bodies), 3, 3))
        for k, body in enumerate(self.bodies):
            placement = self.data.oMi[body]
            origins[k] = placement.translation
            rotations[k] = placement.rotation
            if jacobians is not None:
                jacobians[k, :, : self.nq] = pin.getJointJacobian(self.model, self.data, body, _LWA)
        return origins, rotations


def segment_closest_points(
    p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The closest points of the segments ``[p0, p1]`` and ``[q0, q1]`` (each (R, 3), m), all
    rows at once: ``c1 = p0 + s d1``, ``c2 = q0 + t d2`` (``d1 = p1 - p0``, ``d2 = q1 - q0``)
    with ``(s, t)`` in ``[0, 1]^2`` minimising ``||c2 - c1||``.

    With ``r = p0 - q0``, ``a = d1'd1``, ``e = d2'd2``, ``b = d1'd2``, ``c = d1'r``, ``f = d2'r``:
    the unconstrained minimiser along the first segment is ``s = (b f - c e) / (a e - b^2)``
    clamped to ``[0, 1]`` (``s = 0`` for parallel segments, ``a e - b^2 <= 1e-12 a e``), then ``t
    = (b s + f) / e``; a ``t`` outside ``[0, 1]`` is clamped and ``s`` recomputed for it, ``s =
    (b t - c) / a`` clamped (the convex problem's minimiser lies on that edge). A degenerate
    segment (``a`` or ``e`` below 1e-24 m^2, a point) takes ``s = 0`` or ``t = 0``. (Ericson,
    *Real-Time Collision Detection*, 5.1.9.) Where the minimiser is not unique (parallel
    overlapping segments) one of the minimisers is returned; the distance is the same."""
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a = np.einsum("ij,ij->i", d1, d1)
    e = np.einsum("ij,ij->i", d2, d2)
    b = np.einsum("ij,ij->i", d1, d2)
    c = np.einsum("ij,ij->i", d1, r)
    f = np.einsum("ij,ij->i", d2, r)
    tiny = 1e-24
    point1, point2 = a <= tiny, e <= tiny
    safe_a, safe_e = np.where(point1, 1.0, a), np.where(point2, 1.0, e)
    denom = a * e - b * b
    general = denom > 1e-12 * a * e
    s = np.where(general, np.clip((b * f - c * e) / np.where(general, denom, 1.0), 0.0, 1.0), 0.0)
    t = (b * s + f) / safe_e
    low, high = t < 0.0, t > 1.0
    t = np.clip(t, 0.0, 1.0)
    s = np.where(low, np.clip(-c / safe_a, 0.0, 1.0), np.where(high, np.clip((b - c) / safe_a, 0.0, 1.0), s))
    # a point on either side: the other segment's closest point to it
    s = np.where(point1, 0.0, np.where(point2, np.clip(-c / safe_a, 0.0, 1.0), s))
    t = np.where(point2, 0.0, np.where(point1, np.clip(f / safe_e, 0.0, 1.0), t))
    return p0 + s[:, None] * d1, q0 + t[:, None] * d2


@dataclass(frozen=True)
class CapsuleContact:
    """Per row, the distance ``d`` (R,; m, negative when the capsules overlap) between two
    capsules' surfaces, their nearest surface points ``first``, ``second`` (R, 3; m, world) and
    the unit normal ``normal`` (R, 3) from the first to the second."""

    distance: np.ndarray
    first: np.ndarray
    second: np.ndarray
    normal: np.ndarray


def capsule_contacts(p0, p1, q0, q1, radius: float) -> CapsuleContact:
    """The contact of the capsules of radius ``radius`` (m) around the segments ``[p0, p1]`` and
    ``[q0, q1]`` (each (R, 3), m) of every row at once: with the closest points ``c1``, ``c2`` of
    the segments (:func:`segment_closest_points`), ``d = ||c2 - c1|| - 2 r``, ``n = (c2 - c1) /
    ||c2 - c1||`` and the surface points ``c1 + r n``, ``c2 - r n``; where the segments meet
    (``||c2 - c1|| <= 1e-12`` m) ``n`` is the unit z axis (the gradient is not defined there).

    This is what ``coal.distance`` gives for two ``coal.Capsule`` shapes (the tests check it
    against coal), written in numpy because coal computes one pair a call: a 10 000-arm swarm has
    985 050 capsule pairs, 3 s of Python calls for each of the three configurations of a step
    (:meth:`CollisionAvoidance.rows`), and coal's broad-phase managers report per pair only
    through a Python callback (``DistanceCallBackBase``) or keep only the least distance
    (``DistanceCallBackDefault``), not the per-pair distances and points the rows need."""
    c1, c2 = segment_closest_points(p0, p1, q0, q1)
    gap = c2 - c1
    length = np.sqrt(np.einsum("ij,ij->i", gap, gap))
    apart = length > 1e-12
    normal = np.where(apart[:, None], gap / np.where(apart, length, 1.0)[:, None], np.array([0.0, 0.0, 1.0]))
    return CapsuleContact(length - 2.0 * radius, c1 + radius * normal, c2 - radius * normal, normal)


def neighbour_pairs(bases: np.ndarray, reaches: np.ndarray, margin: float) -> list[tuple[int, int]]:
    """The pairs ``(a, b)``, ``a < b``, in lexicographic order, of arms whose bases are closer than
    ``reach_a + reach_b + margin`` (m): no point of two arms farther apart can come within the
    margin.

    A broad phase finds them in near-linear time: a k-d tree of the bases
    (:meth:`scipy.spatial.cKDTree.query_pairs`) gives every pair closer than the largest bound
    ``2 max(reach) + margin``, O(n log n + candidates), and the exact bound of each pair keeps or
    drops it (checking every pair was O(n^2) in Python: 5e7 pairs at 10000 arms)."""
    n = len(bases)
    if n < 2:
        return []
    reach = np.asarray(reaches, dtype=float)
    candidates = cKDTree(np.asarray(bases, dtype=float)).query_pairs(
        float(2 * reach.max() + margin), output_type="ndarray"
    )
    if len(candidates) == 0:
        return []
    a, b = candidates[:, 0], candidates[:, 1]
    near = np.linalg.norm(bases[a] - bases[b], axis=1) < reach[a] + reach[b] + margin
    kept = candidates[near]
    kept = kept[np.lexsort((kept[:, 1], kept[:, 0]))]
    return [(int(i), int(j)) for i, j in kept]


@dataclass(frozen=True)
class CollisionRows:
    """The collision rows of one step: ``G`` (R x N, dense or CSC), ``h`` (R,) m/s^2; ``pairs``
    (R, 4) int: per row the arms ``a``, ``b`` (0-based) and their bodies ``u``, ``v`` (1-based);
    ``distance`` (R,) ``d(q_k)`` (m) and ``rate`` (R,) ``u_k`` (m/s) of the module docstring."""

    G: np.ndarray | sp.csc_matrix
    h: np.ndarray
    pairs: np.ndarray
    distance: np.ndarray
    rate: np.ndarray


#: Rows whose contacts and gradient entries are computed at once (:meth:`CollisionAvoidance.rows`):
#: the batched temporaries, about 2 kB a row, stay bounded (64 MiB) however many rows there are
#: (counted in :func:`qpbench.core.resources.collision_estimate`).
CHUNK_ROWS = COLLISION_CHUNK_ROWS


def concatenated_ranges(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """``concatenate([arange(s, s + n) for s, n in zip(starts, lengths)])`` in one pass (int64)."""
    lengths = np.asarray(lengths, dtype=np.int64)
    total = int(lengths.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    ends = np.cumsum(lengths)
    shift = np.repeat(np.asarray(starts, dtype=np.int64) - (ends - lengths), lengths)
    return np.arange(total, dtype=np.int64) + shift


class CollisionAvoidance:
    """Distances between the capsules of neighbouring arms kept above ``margin`` by the discrete
    second-order damper of the module docstring (a limit class in the style of
    :mod:`qpbench.model.joint_limits`: :meth:`rows` gives its ``G``, ``h``).

    Every capsule pair of the step is computed at once (:func:`capsule_contacts`, in chunks of
    :data:`CHUNK_ROWS` rows): a step costs one pinocchio pass per arm and configuration, and
    numpy work linear in the rows.

    Args:
        arms: the team.
        bodies: the 1-based bodies that carry a capsule (every arm).
        radius: the capsules' radius ``r`` (m).
        margin: ``d_s`` (m).
        stiffness, damping: ``kp`` (1/s^2), ``kd`` (1/s).
        period: the control period ``tau`` (s).
        pairs: the 1-based arm pairs, or ``"neighbours"``: every pair whose bases are closer
            than the sum of their reaches plus ``margin`` (:attr:`RobotGeometry.reach`: no point of
            two arms farther apart can come within the margin).
        dense: whether the QP's ``G`` is dense (``simulation.matrix_format``): its R x N rows are
            then counted in the memory estimate (:func:`qpbench.core.resources.collision_estimate`).
    """

    def __init__(
        self,
        arms: list[Arm],
        bodies: tuple[int, ...],
        radius: float,
        margin: float,
        stiffness: float,
        damping: float,
        period: float,
        pairs: str | tuple[tuple[int, int], ...] = "neighbours",
        dense: bool = False,
    ) -> None:
        robots: dict[int, int] = {}
        self.robots: list[RobotGeometry] = []
        for arm in arms:  # one geometry per robot, shared by its arms
            if id(arm.shared) not in robots:
                robots[id(arm.shared)] = len(self.robots)
                label = f"arm {arm.index} (robot {arm.robot.name!r})"
                self.robots.append(RobotGeometry(arm.shared.robot_model, tuple(bodies), radius, label))
        self.kind = np.array([robots[id(arm.shared)] for arm in arms], dtype=np.int64)
        self.radius = float(radius)
        self.sizes = [arm.nq for arm in arms]
        self.offsets = np.concatenate([[0], np.cumsum(self.sizes)]).astype(np.int64)
        self.N = int(self.offsets[-1])
        self.margin = float(margin)
        self.stiffness = float(stiffness)
        self.damping = float(damping)
        self.period = float(period)
        self._base_rotation = np.array([arm.base.rotation for arm in arms], dtype=float).reshape(-1, 3, 3)
        self._base = np.array([arm.base.translation for arm in arms], dtype=float).reshape(-1, 3)
        self._ends = np.stack([self.robots[k].ends for k in self.kind]) if arms else np.zeros((0, 0, 3))
        if isinstance(pairs, str):
            reach = np.array([self.robots[k].reach for k in self.kind])
            chosen = neighbour_pairs(self._base, reach, self.margin)
        else:
            chosen = [(int(a) - 1, int(b) - 1) for a, b in pairs]
        self.arm_pairs = tuple(chosen)
        self._build_rows(np.array(chosen, dtype=np.int64).reshape(-1, 2), tuple(bodies), dense)

    def _build_rows(self, arm_pairs: np.ndarray, bodies: tuple[int, ...], dense: bool) -> None:
        """The rows' table (per row ``a``, ``b`` and the capsules ``u``, ``v``: every capsule of
        ``a`` against every capsule of ``b``, pair by pair) and their pattern, checked against the
        memory first (:func:`qpbench.core.resources.check_collision_memory`)."""
        c = len(bodies)
        sizes = np.array(self.sizes, dtype=np.int64)
        a, b = np.repeat(arm_pairs[:, 0], c * c), np.repeat(arm_pairs[:, 1], c * c)
        lengths = sizes[a] + sizes[b]
        check_collision_memory(int(a.size), int(lengths.sum()), self.N, dense=dense)  # before any row is built
        u = np.tile(np.repeat(np.arange(c), c), len(arm_pairs))
        v = np.tile(np.tile(np.arange(c), c), len(arm_pairs))
        self._rows = np.stack([a, b, u, v], axis=1).astype(np.int64).reshape(-1, 4)
        body = np.array(bodies, dtype=np.int64)
        self.pairs = np.stack([a, b, body[u], body[v]], axis=1).reshape(-1, 4) if c else np.zeros((0, 4), np.int64)
        self.pairs.flags.writeable = False
        self.involved = np.unique(arm_pairs).astype(np.int64)
        # the row pattern: each row spans its two arms' columns (fixed for the run), a's then b's
        starts = np.stack([self.offsets[a], self.offsets[b]], axis=1).ravel()
        self._indices = concatenated_ranges(starts, np.stack([sizes[a], sizes[b]], axis=1).ravel()).astype(np.int32)
        self._indptr = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32)

    @property
    def count(self) -> int:
        """Number of rows ``R`` (one per capsule pair of every arm pair)."""
        return int(self._rows.shape[0])

    @property
    def entries(self) -> int:
        """Stored entries of the rows' gradient, ``sum over rows of n_a + n_b``."""
        return int(self._indices.size)

    def pattern(self) -> sp.csc_matrix:
        """The structural pattern of the rows (R x N; each row spans its two arms' columns)."""
        P = sp.csr_matrix(
            (np.ones(self._indices.size), self._indices, self._indptr), shape=(self.count, self.N)
        ).tocsc()
        P.sort_indices()
        return P

    def _capsules(self, q: np.ndarray, jacobians: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Every involved arm's capsule segments at ``q`` (rad): their near ends (the body
        origins) and far ends (s, c, 3; m, world): ``B (o + R_j end)`` with the arm's base ``B``;
        with ``jacobians`` (s, c, 6, n_max), the bodies' joint Jacobians in each arm's base frame
        (:meth:`RobotGeometry.frames`)."""
        s, c = self._ends.shape[:2]
        origins, rotations = np.zeros((s, c, 3)), np.zeros((s, c, 3, 3))
        for i in self.involved:
            q_i = q[self.offsets[i] : self.offsets[i + 1]]
            origins[i], rotations[i] = self.robots[self.kind[i]].frames(
                q_i, None if jacobians is None else jacobians[i]
            )
        far = origins + np.einsum("skij,skj->ski", rotations, self._ends)
        R, t = self._base_rotation, self._base[:, None, :]
        return t + np.einsum("sij,skj->ski", R, origins), t + np.einsum("sij,skj->ski", R, far)

    def _contacts(self, near: np.ndarray, far: np.ndarray, r0: int, r1: int) -> CapsuleContact:
        a, b, u, v = self._rows[r0:r1].T
        return capsule_contacts(near[a, u], far[a, u], near[b, v], far[b, v], self.radius)

    def distances(self, q: np.ndarray) -> np.ndarray:
        """``d(q)`` (m) of every row, the distance between the two capsules' surfaces (negative
        when they overlap)."""
        near, far = self._capsules(q)
        out = np.empty(self.count)
        for r0 in range(0, self.count, CHUNK_ROWS):
            r1 = min(r0 + CHUNK_ROWS, self.count)
            out[r0:r1] = self._contacts(near, far, r0, r1).distance
        return out

    def gradient(self, q: np.ndarray, sparse: bool = False) -> np.ndarray | sp.csc_matrix:
        """``dd/dq`` (R x N, m/rad) of every row at ``q`` (module docstring): a dense array, or
        CSC with ``sparse`` (each row's entries in its two arms' columns, :meth:`pattern`)."""
        matrix = self._matrix(self._gradient(q)[0])
        return matrix.tocsc() if sparse else matrix.toarray()

    def _matrix(self, data: np.ndarray) -> sp.csr_matrix:
        """The R x N CSR matrix of the rows' pattern holding ``data`` (in the pattern's order)."""
        return sp.csr_matrix((data, self._indices.copy(), self._indptr.copy()), shape=(self.count, self.N))

    def _gradient(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The gradient's stored entries (in the CSR order of :meth:`pattern`: each row's arm ``a``
        columns, then arm ``b``'s) and the distances. Linear in the rows: ``R (n_a + n_b)``
        entries, never an R x N array (at 1000 arms that was gigabytes and minutes a step).

        Row ``r``'s entries are ``-(n' J_lin + m_a' J_ang)`` in arm ``a``'s columns and ``n' J_lin
        + m_b' J_ang`` in arm ``b``'s, with ``m = (p - o) x n`` the moment of the nearest point
        ``p`` about its body's origin ``o`` (``n' (J_lin - [p - o]_x J_ang)``), ``n`` and ``m``
        taken into each arm's base frame (``B_R' n``), where its Jacobians are."""
        s, c = self._ends.shape[:2]
        width = max(self.sizes, default=0)
        jac = np.zeros((s, c, 6, width))
        near, far = self._capsules(q, jac)
        sizes, R = np.array(self.sizes, dtype=np.int64), self._base_rotation
        data, dist, columns = np.empty(self._indices.size), np.empty(self.count), np.arange(width)
        for r0 in range(0, self.count, CHUNK_ROWS):
            r1 = min(r0 + CHUNK_ROWS, self.count)
            a, b, u, v = self._rows[r0:r1].T
            hit = self._contacts(near, far, r0, r1)
            dist[r0:r1] = hit.distance
            local = [np.einsum("rji,rj->ri", R[k], x) for k, x in ((a, hit.normal), (b, hit.normal))]
            moments = [
                np.einsum("rji,rj->ri", R[a], np.cross(hit.first - near[a, u], hit.normal)),
                np.einsum("rji,rj->ri", R[b], np.cross(hit.second - near[b, v], hit.normal)),
            ]
            Ja, Jb = jac[a, u], jac[b, v]
            ga = -(np.einsum("rk,rkj->rj", local[0], Ja[:, :3]) + np.einsum("rk,rkj->rj", moments[0], Ja[:, 3:]))
            gb = np.einsum("rk,rkj->rj", local[1], Jb[:, :3]) + np.einsum("rk,rkj->rj", moments[1], Jb[:, 3:])
            mask = np.hstack([columns < sizes[a][:, None], columns < sizes[b][:, None]])
            data[self._indptr[r0] : self._indptr[r1]] = np.hstack([ga, gb])[mask]
        return data, dist

    def rows(self, q: np.ndarray, qd: np.ndarray, sparse: bool = False) -> CollisionRows:
        """``G``, ``h`` of the step at the state ``(q, qd)`` (rad, rad/s; module docstring); ``G``
        CSC with ``sparse``, else dense (a dense QP's)."""
        tau, kp, kd, ds = self.period, self.stiffness, self.damping, self.margin
        e = self.distances(q) - ds
        e_prev = self.distances(q - tau * qd) - ds
        gbar, dbar = self._gradient(q + tau * qd)
        ebar = dbar - ds
        u = (e - e_prev) / tau
        h = kp * e + kd * u + (ebar - 2.0 * e + e_prev) / tau**2
        G = self._matrix(-gbar)
        return CollisionRows(G.tocsc() if sparse else G.toarray(), h, self.pairs, e + ds, u)

    def check_initial(self, q0: np.ndarray) -> str | None:
        """Why the team cannot start at ``q0`` (a capsule pair within the margin, where the
        invariance of the module docstring has no start), or None."""
        d = self.distances(q0)
        bad = np.flatnonzero(d < self.margin)
        if not bad.size:
            return None
        r = int(bad[np.argmin(d[bad])])
        return f"{describe_pair(self.pairs, r)} start {d[r]:.4g} m apart, within the margin {self.margin} m"


def describe_pair(pairs: np.ndarray, r: int) -> str:
    """``arm a body u and arm b body v`` for row ``r`` (1-based arms and bodies)."""
    a, b, u, v = (int(x) for x in pairs[r])
    return f"arm {a + 1} body {u} and arm {b + 1} body {v}"


@dataclass(frozen=True)
class CollisionStructure(LimitedStructure):
    """:class:`~qpbench.model.limited_task.LimitedStructure` of a step with collision rows: the rows
    of ``G`` from ``collision_start`` on are the collision rows (after the torque rows), with
    ``collision_pairs`` (R, 4: arms ``a``, ``b`` 0-based, bodies 1-based), ``collision_distance``
    (R,) ``d(q_k)`` (m) and ``collision_margin`` ``d_s`` (m)."""

    collision_start: int = 0
    collision_pairs: np.ndarray | None = field(default=None, repr=False, compare=False)
    collision_distance: np.ndarray | None = field(default=None, repr=False, compare=False)
    collision_margin: float = 0.0
    collision_pattern: sp.csc_matrix | None = field(default=None, repr=False, compare=False)

    def row_pattern(self) -> sp.csc_matrix | None:
        """The torque rows' pattern (each in its arm's columns) over the collision rows' (each in
        its two arms' columns)."""
        torque = super().row_pattern()
        if self.collision_pattern is None:
            return torque
        if torque is None:
            return self.collision_pattern
        out = sp.vstack([torque, self.collision_pattern], format="csc")
        out.sort_indices()
        return out


def couples_arms(qp: QPSnapshot) -> bool:
    """Whether the step has inequality rows that couple two arms (collision rows)."""
    st = qp.structure
    return isinstance(st, CollisionStructure) and st.collision_pairs is not None and len(st.collision_pairs) > 0


def coupled_rows_reason(backend) -> str:
    """Why ``backend`` (``capabilities.coupled_rows`` false) is not applicable to collision rows."""
    return (
        f"{backend.label} cannot take rows of G x <= h that couple two arms (capabilities.coupled_rows is "
        "false: it splits the QP per arm, or takes no G); the problem has collision rows ([collision])"
    )


class CollidingLimitSet(LimitSet):
    """A :class:`~qpbench.model.limited_task.LimitSet` whose limited QP also carries the collision
    rows of :class:`CollisionAvoidance` (after any torque rows) and a :class:`CollisionStructure`.

    Args:
        base: the problem's limit set (joint limits, task form, torque rows).
        collision: the collision rows.
    """

    def __init__(self, base: LimitSet, collision: CollisionAvoidance) -> None:
        self.__dict__.update(base.__dict__)
        self.collision = collision
        self._pattern = collision.pattern()

    def constrain(self, qp: QPSnapshot) -> QPSnapshot:
        limited = super().constrain(qp)
        sparse = sp.issparse(limited.P)
        rows = self.collision.rows(qp.q_state, qp.qd_state, sparse=sparse)
        st = limited.structure
        start = 0 if limited.G is None else limited.G.shape[0]
        if limited.G is None:
            G, h = rows.G, rows.h
        elif sparse:
            G, h = sp.vstack([limited.G, rows.G], format="csc"), np.concatenate([limited.h, rows.h])
        else:
            G, h = np.vstack([limited.G, rows.G]), np.concatenate([limited.h, rows.h])
        values = {f.name: getattr(st, f.name) for f in fields(st)}
        structure = CollisionStructure(
            **values,
            collision_start=start,
            collision_pairs=rows.pairs,
            collision_distance=rows.distance,
            collision_margin=self.collision.margin,
            collision_pattern=self._pattern,
        )
        return replace(limited, G=G, h=h, structure=structure)
