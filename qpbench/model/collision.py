"""Collision avoidance between arms as inequality rows ``G x <= h`` that couple two arms.

**Geometry.** Each arm carries capsules on some of its bodies (``[collision] links``,
:mod:`qpbench.spec.collision`): body ``j``'s capsule is the segment from joint ``j``'s origin to
joint ``j + 1``'s (the last body's, to the end-effector frame), both fixed in body ``j``, inflated
by the radius ``r`` (m). For a pair of arms ``(a, b)`` and a capsule ``u`` of ``a`` and ``v`` of
``b``, ``d(q)`` (m) is the distance between the two capsules' surfaces, computed by coal
(``coal.distance`` on ``coal.Capsule`` shapes placed by pinocchio's forward kinematics). Its
gradient is, with ``p_a``, ``p_b`` coal's nearest points (world frame) and ``n = (p_b - p_a) /
||p_b - p_a||`` (coal's normal)::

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
from qpbench.core.resources import check_collision_memory
from qpbench.core.robot import EE_FRAME
from qpbench.model.limited_task import LimitedStructure, LimitSet

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


@dataclass(frozen=True)
class Capsule:
    """Body ``body`` (1-based joint number) of an arm: its segment's far end ``end`` (m, in the
    body's joint frame; the near end is the origin), the capsule's pose ``local`` in that frame
    (centre, axis along z, as coal's ``Capsule`` has it), ``length`` (m), ``radius`` (m) and the
    coal shape."""

    body: int
    end: np.ndarray
    local: pin.SE3
    length: float
    radius: float
    shape: coal.Capsule = field(repr=False, compare=False)


class ArmGeometry:
    """One arm's capsules and its own pinocchio model and data (the model placed at the arm's
    base, built from its robot description, so that it does not share data with the builder's
    kinematics)."""

    def __init__(self, arm: Arm, bodies: tuple[int, ...], radius: float) -> None:
        robot_model = arm.robot.build_model()
        self.model = pin.appendModel(pin.Model(), robot_model, 0, arm.base)
        self.data = self.model.createData()
        self.base = np.array(arm.base.translation, dtype=float)
        self.nq = self.model.nq
        ee = self.model.frames[self.model.getFrameId(EE_FRAME)]
        capsules = []
        for body in bodies:
            if body < self.model.njoints - 1:
                end = np.array(self.model.jointPlacements[body + 1].translation, dtype=float)
            else:
                if ee.parentJoint != body:
                    raise ValueError(f"arm {arm.index}: the end-effector frame is not on body {body}")
                end = np.array(ee.placement.translation, dtype=float)
            length = float(np.linalg.norm(end))
            axis = end / length if length > 0 else np.array([0.0, 0.0, 1.0])
            rotation = pin.Quaternion.FromTwoVectors(np.array([0.0, 0.0, 1.0]), axis).matrix()
            local = pin.SE3(rotation, end / 2.0)
            capsules.append(Capsule(body, end, local, length, radius, coal.Capsule(radius, length)))
        self.capsules = tuple(capsules)
        # the farthest any joint origin or the end effector gets from the base origin: the sum of the offsets
        offsets = [np.linalg.norm(robot_model.jointPlacements[j].translation) for j in range(1, robot_model.njoints)]
        ee_robot = robot_model.frames[robot_model.getFrameId(EE_FRAME)]
        self.reach = float(sum(offsets) + np.linalg.norm(ee_robot.placement.translation) + radius)

    def poses(self, q: np.ndarray) -> list[pin.SE3]:
        """Each capsule's world pose at ``q`` (rad)."""
        pin.forwardKinematics(self.model, self.data, q)
        return [self.data.oMi[c.body] * c.local for c in self.capsules]

    def point_jacobians(self, q: np.ndarray) -> None:
        """Compute the joint Jacobians at ``q`` (then :meth:`body_jacobian`)."""
        pin.computeJointJacobians(self.model, self.data, q)

    def body_jacobian(self, body: int) -> tuple[np.ndarray, np.ndarray]:
        """``body``'s joint Jacobian (6 x n, linear rows first, ``LOCAL_WORLD_ALIGNED``) and its
        origin (m), after :meth:`point_jacobians`."""
        return pin.getJointJacobian(self.model, self.data, body, _LWA), np.array(self.data.oMi[body].translation)


def _transform(pose: pin.SE3) -> coal.Transform3s:
    return coal.Transform3s(pose.rotation, pose.translation)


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


class CollisionAvoidance:
    """Distances between the capsules of neighbouring arms kept above ``margin`` by the discrete
    second-order damper of the module docstring (a limit class in the style of
    :mod:`qpbench.model.joint_limits`: :meth:`rows` gives its ``G``, ``h``).

    Args:
        arms: the team.
        bodies: the 1-based bodies that carry a capsule (every arm).
        radius: the capsules' radius ``r`` (m).
        margin: ``d_s`` (m).
        stiffness, damping: ``kp`` (1/s^2), ``kd`` (1/s).
        period: the control period ``tau`` (s).
        pairs: the 1-based arm pairs, or ``"neighbours"``: every pair whose bases are closer
            than the sum of their reaches plus ``margin`` (:attr:`ArmGeometry.reach`: no point of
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
        self.geometry = [ArmGeometry(arm, tuple(bodies), radius) for arm in arms]
        self.sizes = [g.nq for g in self.geometry]
        self.offsets = np.concatenate([[0], np.cumsum(self.sizes)]).astype(np.int64)
        self.N = int(self.offsets[-1])
        self.margin = float(margin)
        self.stiffness = float(stiffness)
        self.damping = float(damping)
        self.period = float(period)
        if isinstance(pairs, str):
            chosen = neighbour_pairs(
                np.array([g.base for g in self.geometry]), np.array([g.reach for g in self.geometry]), self.margin
            )
        else:
            chosen = [(int(a) - 1, int(b) - 1) for a, b in pairs]
        self.arm_pairs = tuple(chosen)
        capsules = [len(g.capsules) for g in self.geometry]
        count = sum(capsules[a] * capsules[b] for a, b in chosen)
        entries = sum(capsules[a] * capsules[b] * (self.sizes[a] + self.sizes[b]) for a, b in chosen)
        check_collision_memory(count, entries, self.N, dense=dense)  # before any row is built
        rows = []
        for a, b in self.arm_pairs:
            for u in range(len(self.geometry[a].capsules)):
                for v in range(len(self.geometry[b].capsules)):
                    rows.append((a, b, u, v))
        self._rows = np.array(rows, dtype=np.int64).reshape(-1, 4)
        self.pairs = np.array(
            [(a, b, self.geometry[a].capsules[u].body, self.geometry[b].capsules[v].body) for a, b, u, v in rows],
            dtype=np.int64,
        ).reshape(-1, 4)
        self.pairs.flags.writeable = False
        self.involved = sorted({a for a, _ in self.arm_pairs} | {b for _, b in self.arm_pairs})
        # the row pattern: each row spans its two arms' columns (fixed for the run)
        cols, ptr = [], [0]
        for a, b, _, _ in rows:
            cols.append(np.arange(self.offsets[a], self.offsets[a + 1]))
            cols.append(np.arange(self.offsets[b], self.offsets[b + 1]))
            ptr.append(ptr[-1] + self.sizes[a] + self.sizes[b])
        self._indices = np.concatenate(cols).astype(np.int32) if cols else np.zeros(0, dtype=np.int32)
        self._indptr = np.array(ptr, dtype=np.int32)
        self._request = coal.DistanceRequest()

    @property
    def count(self) -> int:
        """Number of rows ``R`` (one per capsule pair of every arm pair)."""
        return int(self._rows.shape[0])

    def pattern(self) -> sp.csc_matrix:
        """The structural pattern of the rows (R x N; each row spans its two arms' columns)."""
        P = sp.csr_matrix(
            (np.ones(self._indices.size), self._indices, self._indptr), shape=(self.count, self.N)
        ).tocsc()
        P.sort_indices()
        return P

    def _split(self, q: np.ndarray) -> list[np.ndarray]:
        return [q[self.offsets[i] : self.offsets[i + 1]] for i in range(len(self.geometry))]

    def _poses(self, q: np.ndarray) -> dict[int, list[coal.Transform3s]]:
        """Each involved arm's capsule poses at ``q``, as coal transforms (one per capsule)."""
        parts = self._split(q)
        return {i: [_transform(pose) for pose in self.geometry[i].poses(parts[i])] for i in self.involved}

    def _distance(self, poses, a, b, u, v) -> tuple[float, coal.DistanceResult]:
        result = coal.DistanceResult()
        d = coal.distance(
            self.geometry[a].capsules[u].shape,
            poses[a][u],
            self.geometry[b].capsules[v].shape,
            poses[b][v],
            self._request,
            result,
        )
        return float(d), result

    def distances(self, q: np.ndarray) -> np.ndarray:
        """``d(q)`` (m) of every row, the distance between the two capsules' surfaces (negative
        when they overlap)."""
        poses = self._poses(q)
        return np.array([self._distance(poses, a, b, u, v)[0] for a, b, u, v in self._rows])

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
        entries, never an R x N array (at 1000 arms that was gigabytes and minutes a step)."""
        poses = self._poses(q)
        parts = self._split(q)
        for i in self.involved:
            self.geometry[i].point_jacobians(parts[i])
        # each capsule body's joint Jacobian (6 x n, LOCAL_WORLD_ALIGNED) and origin, once per call
        frames = {
            (i, c): self.geometry[i].body_jacobian(capsule.body)
            for i in self.involved
            for c, capsule in enumerate(self.geometry[i].capsules)
        }
        R = self.count
        dist = np.empty(R)
        points = np.empty((2, R, 3))  # the nearest points on a's and b's capsules, and the origins
        origins = np.empty((2, R, 3))
        normals = np.empty((R, 3))  # from a's capsule to b's
        for r, (a, b, u, v) in enumerate(self._rows):
            d, result = self._distance(poses, a, b, u, v)
            dist[r] = d
            points[0, r], points[1, r] = result.getNearestPoint1(), result.getNearestPoint2()
            normals[r] = result.normal
            origins[0, r], origins[1, r] = frames[(a, u)][1], frames[(b, v)][1]
        # n' (J_lin - [p - o]_x J_ang) = n' J_lin + ((p - o) x n)' J_ang
        moments = np.cross(points - origins, normals[None])
        return self._entries(frames, normals, moments), dist

    def _entries(self, frames: dict, normals: np.ndarray, moments: np.ndarray) -> np.ndarray:
        """The gradient's entries in the rows' CSR order: row ``r``'s ``-(n' J_lin + m_a' J_ang)``
        in arm ``a``'s columns, then ``n' J_lin + m_b' J_ang`` in arm ``b``'s (``m``: the moments
        ``(p - o) x n``). Arms of one size (a swarm of one robot) in one batched product."""
        data = np.empty(self._indices.size)
        if self.count and len(set(self.sizes)) == 1:
            keys = {key: k for k, key in enumerate(frames)}
            J = np.stack([frames[key][0] for key in frames])  # (capsules, 6, n)
            ia = np.array([keys[(a, u)] for a, _, u, _ in self._rows])
            ib = np.array([keys[(b, v)] for _, b, _, v in self._rows])
            ga = -(np.einsum("rk,rkj->rj", normals, J[ia, :3]) + np.einsum("rk,rkj->rj", moments[0], J[ia, 3:]))
            gb = np.einsum("rk,rkj->rj", normals, J[ib, :3]) + np.einsum("rk,rkj->rj", moments[1], J[ib, 3:])
            return np.hstack([ga, gb]).ravel()
        ptr = self._indptr
        for r, (a, b, u, v) in enumerate(self._rows):
            Ja, Jb = frames[(a, u)][0], frames[(b, v)][0]
            mid = ptr[r] + self.sizes[a]
            data[ptr[r] : mid] = -(normals[r] @ Ja[:3] + moments[0, r] @ Ja[3:])
            data[mid : ptr[r + 1]] = normals[r] @ Jb[:3] + moments[1, r] @ Jb[3:]
        return data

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
