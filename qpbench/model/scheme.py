"""Scheme (10) of the paper as a time-varying QP in the joint accelerations ``x = qdd``.

Everything here follows ``docs/scheme.md`` (cited by section). With ``M = (L + V) kron I_m``:

Consensus error ("The consensus error")::

    eps   = M (A - 1_s kron r_d),       A = [f_1(q_1) - h_1; ...; f_s(q_s) - h_s]
    epsd  = M (Jb qd - 1_s kron rd_d)

Equality constraint ("The equality constraint"), in m/s^2::

    A_eq = M Jb
    b_eq = M (1_s kron rdd_d - Jd qd) - (1 + vs + rho + mu) epsd - (vs + rho mu) eps

so that the closed loop obeys ``epsdd + (1 + vs + rho + mu) epsd + (vs + rho mu) eps = 0``.

Objective ("The objective"): ``minimise 1/2 x'x + c'x`` with::

    c      = gamma varrho qd + omega psi(t) hjd
    hjd    = (rho_j + mu_j) qd + rho_j mu_j (q - q_d)     (rho_j, mu_j default to rho, mu)
    psi(t) = 1 - 2 sin(pi t / T)  if t < T/6 or t > 5T/6, else 0
"""

from __future__ import annotations

import copy
import math
import operator
import sys
import time
import zlib
from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp
from numba.experimental import structref

from qpbench.core._jit import Workspace, WorkspaceType, define_workspace, kernel, read_only, writable
from qpbench.core.channel import ChannelSettings
from qpbench.core.kinematics import Arm, TeamKinematics, TeamKinematicsState
from qpbench.core.paths import Path
from qpbench.core.qp import QPSnapshot
from qpbench.core.structure import SchemeStructure, consensus_arrays, equality_pattern, joint_offsets
from qpbench.core.topology import Topology
from qpbench.model.limited_task import LimitSet
from qpbench.model.terms import LocalTerms
from qpbench.spec.gains import Gains


def psi(t: float, duration: float) -> float:
    """The JDF schedule ``psi(t)`` of eq. (8a): active in the first and last sixth of the task."""
    if t < duration / 6 or t > 5 * duration / 6:
        return 1.0 - 2.0 * math.sin(math.pi * t / duration)
    return 0.0


@dataclass
class ConsensusState:
    """``eps`` (m) and ``epsd`` (m/s), each of length ``m s``, the per-arm ``A_i``, ``r_d``, and
    the largest tracking error."""

    eps: np.ndarray
    epsd: np.ndarray
    translated: np.ndarray  # (s, m): A_i = f_i(q_i) - h_i
    velocities: np.ndarray  # (s, m): J_i qd_i
    desired: np.ndarray  # (m,): r_d(t), m
    worst_error: float  # max_i ||A_i - r_d|| (m), the largest tracking error; NaN when any is
    drifts: np.ndarray | None = None  # (s, m): Jd_i qd_i (m/s^2)
    desired_rates: tuple[np.ndarray, np.ndarray] | None = None  # rd_d (m/s), rdd_d (m/s^2)


class SchemeBuilder:
    """Builds the QP of scheme (10) from the live state of the arms.

    Args:
        arms: the team, in order; their joints are stacked in ``q``.
        topology: the communication graph (validated: ``L + V`` nonsingular).
        path: the command centre's desired path ``r_d(t)``.
        gains: the scheme's gains.
        duration: the task period ``T`` (s), used by ``psi``.
        q_desired: the preset configuration ``q_d`` (rad), stacked.
        matrix_format: ``"dense"``, ``"sparse"`` (CSC), or ``"auto"`` (sparse above 200 joints).
        limits: the joint limits as bounds and rows (:class:`qpbench.model.limits.LimitSet`), or
            None for the unconstrained scheme.
        communication: the problem's ``[communication]`` channel (a
            :class:`qpbench.core.channel.ChannelSettings`, carried by the per-arm terms), or None.
    """

    def __init__(
        self,
        arms: list[Arm],
        topology: Topology,
        path: Path,
        gains: Gains,
        duration: float,
        q_desired: np.ndarray,
        matrix_format: str = "auto",
        *,
        limits: LimitSet | None = None,
        communication: ChannelSettings | None = None,
    ) -> None:
        topology.validate()
        self.arms = arms
        self.topology = topology
        self.path = path
        self.gains = gains
        self.duration = float(duration)
        self.q_desired = np.asarray(q_desired, dtype=float)
        self.m = 3
        self.s = len(arms)
        self.sizes = [arm.nq for arm in arms]
        self.offsets = joint_offsets(self.sizes)
        self.N = int(self.offsets[-1])
        self.consensus = topology.consensus
        if matrix_format == "auto":
            matrix_format = "sparse" if self.N > 200 else "dense"
        if matrix_format not in ("dense", "sparse"):
            raise ValueError(f"matrix_format must be dense, sparse or auto, got {matrix_format!r}")
        self.sparse = matrix_format == "sparse"
        self.team = TeamKinematics(arms)
        self._sizes = tuple(self.sizes)
        self._h = np.array([arm.h for arm in arms])
        self._P = sp.eye(self.N, format="csc") if self.sparse else np.eye(self.N)
        # Every snapshot shares this identity (exact-structured and the dynamic solvers recognise
        # it once by identity). Like every array a backend is handed, it is read-only
        # (QPSnapshot.freeze); backends whose solver wants writable buffers copy in prepare.
        self._assembly = _Assembly(self, self.sparse)
        jr, jm = self.gains.jdf_gains
        self._jdf_sum, self._jdf_product = jr + jm, jr * jm  # the gains of hjd
        lv = sp.csr_matrix(self.consensus)  # L + V, row by row, for the compiled pass
        assembly = self._assembly
        self._workspace = SchemeWorkspace(
            self._h,
            lv.indptr.astype(np.int64),
            lv.indices.astype(np.int64),
            lv.data.astype(float),
            self.gains.damping,
            self.gains.stiffness,
            self.q_desired,
            self.gains.gamma * self.gains.varrho,
            assembly.coefficient,
            assembly.source,
            assembly.flat,
        )
        self._members = [(n, members) for n, (members, _) in self.team.groups.items()]
        for array in (topology.adjacency, topology.pinning, self.consensus):  # seen by the agents (structure.local)
            for part in consensus_arrays(array) if sp.issparse(array) else [array]:
                if isinstance(part, np.ndarray):
                    part.flags.writeable = False
        self.communication = communication  # the problem's [communication], for the local terms
        self.limits = limits  # joint limits as bounds and rows, or None
        self.kinematics_ns = 0  # time spent in pinocchio, summed over build() calls
        self.assembly_ns = 0  # time spent assembling the QP from the kinematics
        # the arrays every snapshot shares, by id (QPSnapshot.freeze leaves them out of the
        # per-step content checks; shared_digest checks them once per rollout)
        P = self._P
        shared = [P, P.data, P.indices, P.indptr] if sp.issparse(P) else [P]
        consensus = consensus_arrays(self.consensus)
        self._shared_ids = frozenset(
            id(a) for a in [*shared, self.consensus, *consensus, *(m for _, m in self._members)]
        )
        self._shared_arrays = shared  # P's arrays: those of a snapshot without structure it shares
        self._shared_structured = [*shared, *consensus, *(m for _, m in self._members)]  # with structure
        self._dense = not self.sparse
        # dense and of one arm type: each snapshot's own arrays are views of a block the builder
        # owns, made read-only once and reused once nothing holds them (_SnapshotBuffers)
        self._buffers = _SnapshotBuffers(self) if self._dense and self.team.uniform and limits is None else None

    def shared_digest(self) -> int:
        """CRC-32 of the arrays every snapshot of this builder shares (``P``, ``L + V``, the arm
        groups): unchanged over a rollout unless a backend wrote into them around numpy's
        read-only flags (:meth:`qpbench.core.qp.QPSnapshot.freeze`)."""
        crc = 0
        P = self._P
        shared = [P.data, P.indices, P.indptr] if sp.issparse(P) else [P]
        for array in shared + consensus_arrays(self.consensus) + [members for _, members in self._members]:
            crc = zlib.crc32(np.ascontiguousarray(array), crc)
        return crc

    @property
    def P(self) -> np.ndarray | sp.csc_matrix:
        """The Hessian ``P = I_N`` of scheme (10) (dimensionless, N x N; dense or CSC as the
        snapshots), shared read-only by every snapshot of this builder."""
        return self._P

    def terms(
        self, t: float, q: np.ndarray, qd: np.ndarray, kin: TeamKinematicsState
    ) -> tuple[np.ndarray | sp.csc_matrix, np.ndarray, np.ndarray, ConsensusState]:
        """The equality ``A_eq x = b_eq`` (``A_eq = M Jb`` in m/rad, ``b_eq`` in m/s^2, module
        docstring) and the cost's linear term ``c`` (rad/s^2) of scheme (10) at time ``t`` (s) and
        ``(q, qd)`` (rad, rad/s), with the consensus state, from the team's kinematics ``kin`` at
        ``(q, qd)``: what :meth:`build` puts in a snapshot, without the snapshot (for a loop that
        calls a solver's kernel directly, as ``qpbench bench`` does)."""
        return self._terms(t, q, qd, kin)

    def split(self, v: np.ndarray) -> list[np.ndarray]:
        """Split a stacked joint vector into per-arm pieces."""
        return [v[self.offsets[i] : self.offsets[i + 1]] for i in range(self.s)]

    def build(
        self, t: float, q: np.ndarray, qd: np.ndarray, step: int = 0, *, structured: bool = True
    ) -> tuple[QPSnapshot, ConsensusState]:
        """The QP of the step at time ``t`` (s) and state ``(q, qd)``, and the consensus error.

        ``structured = False`` leaves out the scheme's structure (what a backend without
        ``capabilities.structure`` is handed; the same QP as
        :meth:`~qpbench.core.qp.QPSnapshot.without_structure` of the structured one, made without
        it). A problem with limits always builds it: its limited QP is made from it."""
        start = time.perf_counter_ns()
        q, qd = writable(q), writable(qd)  # (the loop's own state; a frozen record's copied: one compilation)
        kin = self.team.evaluate(q, qd)
        kinematics_done = time.perf_counter_ns()
        if self._buffers is not None:
            snapshot, cs = self._buffers.fill(t, q, qd, step, kin, structured)
            end = time.perf_counter_ns()
            self.kinematics_ns += kinematics_done - start
            self.assembly_ns += end - kinematics_done
            return snapshot, cs
        A, b, c, cs = self._terms(t, q, qd, kin)
        q_state, qd_state = q.copy(), qd.copy()
        if structured or self.limits is not None:
            jacobians = kin.jacobians
            structure = _BuiltStructure(
                self.consensus,
                {n: (members, jacobians[n]) for n, members in self._members},
                self._sizes,
                self.m,
                kin.stacked,
                fixed_pattern=True,  # A on the run's pattern (_Assembly), P = I shared
            )
            structure.__dict__["_local_source"] = (self, cs)  # structure.local, made when first read
            snapshot = QPSnapshot(
                P=self._P, q=c, A=A, b=b, t=t, step=step, q_state=q_state, qd_state=qd_state, structure=structure
            )
            if self.limits is not None:
                snapshot = self.limits.constrain(snapshot)
                if not structured:
                    snapshot = replace(snapshot, structure=None)
                snapshot.freeze(self._shared_ids)  # read-only for the backends (qpbench.core.qp.QPSnapshot.freeze)
            elif self._dense:  # the step's own arrays are known here: frozen without walking the snapshot
                own = [c, A, b, q_state, qd_state, kin.stacked]
                for _, stack in structure.groups.values():
                    own.append(stack)
                snapshot.freeze_known(self._shared_structured, own)
            else:
                snapshot.freeze(self._shared_ids)
        else:  # the closed loop's case for a backend without structure
            snapshot = QPSnapshot(P=self._P, q=c, A=A, b=b, t=t, step=step, q_state=q_state, qd_state=qd_state)
            if self._dense:
                snapshot.freeze_known(self._shared_arrays, [c, A, b, q_state, qd_state])
            else:
                snapshot.freeze(self._shared_ids)
        end = time.perf_counter_ns()
        self.kinematics_ns += kinematics_done - start
        self.assembly_ns += end - kinematics_done
        return snapshot, cs

    def consensus_state(self, t: float, q: np.ndarray, qd: np.ndarray) -> ConsensusState:
        """``eps``, ``epsd``, the translated positions and the largest tracking error at a state
        (the terms of :meth:`build`, without the QP)."""
        return self._terms(t, q, qd, self.team.evaluate(q, qd))[3]

    def _terms(
        self, t: float, q: np.ndarray, qd: np.ndarray, kin: TeamKinematicsState
    ) -> tuple[np.ndarray | sp.csc_matrix, np.ndarray, np.ndarray, ConsensusState]:
        """``A_eq``, ``b_eq``, ``c`` and the consensus state from the kinematics ``kin`` at
        ``(q, qd)``: one pass of :func:`_scheme_terms`."""
        r, rd, rdd = self.path.evaluate(t)
        weight = self.gains.omega * psi(t, self.duration)  # the JDF term's weight; psi vanishes mid-task
        s, m = self.s, self.m
        errors = np.empty((3, m * s))
        eps, epsd, b = errors[0], errors[1], errors[2]
        translated, c = np.empty((s, m)), np.empty(self.N)
        assembly = self._assembly
        A, values = assembly.new_matrix()
        worst = _scheme_terms(
            self._workspace,
            (kin.positions, kin.velocities, kin.drifts, kin.stacked),
            (r, rd, rdd),
            (q, qd),
            (weight * self._jdf_sum, weight * self._jdf_product),
            (values, translated, errors, c),
        )
        return A, b, c, ConsensusState(eps, epsd, translated, kin.velocities, r, worst, kin.drifts, (rd, rdd))

    def _local_terms(self, cs: ConsensusState):
        """The per-arm terms of docs/scheme.md "The per-arm (distributed) form", from this step's pass
        (:class:`qpbench.model.terms.LocalTerms`; no copies)."""

        rd, rdd = cs.desired_rates
        g = self.gains
        return LocalTerms(
            cs.translated,
            cs.velocities,
            cs.drifts,
            cs.desired,
            rd,
            rdd,
            self.topology.adjacency,
            self.topology.pinning,
            g.damping,
            g.stiffness,
            self.communication,
        )

    def cost_constant(self, qd: np.ndarray) -> float:
        """``gamma varrho^2 qd'qd / 2``: the constant of the paper's cost left out of the QP
        (docs/scheme.md, "The objective"); add it to reported objective values."""
        return 0.5 * self.gains.gamma * self.gains.varrho**2 * float(qd @ qd)


class _BufferSet:
    """One block of snapshot memory (:class:`_SnapshotBuffers`): ``base`` (writable, the kernel's),
    its read-only views, the two snapshots over them (with and without structure) and the
    structure, each made once; and the reference counts of those objects when only the pool
    holds them (:meth:`free`)."""

    def __init__(self, builder: SchemeBuilder, layout: np.ndarray) -> None:
        N, rows = builder.N, builder.m * builder.s
        oc, oA, ob, oq, oqd, ost, size = (int(v) for v in layout[:7])
        self.base = base = np.zeros(size)
        view = base.view()
        view.flags.writeable = False  # once: every array below is a view of this read-only one
        c, A, b = view[oc : oc + N], view[oA : oA + rows * N].reshape(rows, N), view[ob : ob + rows]
        q_state, qd_state, flat = view[oq : oq + N], view[oqd : oqd + N], view[ost : ost + builder.m * N]
        ((n, members),) = builder._members
        stack = flat.reshape(builder.s, builder.m, n)
        self.structure = structure = _BuiltStructure(
            builder.consensus, {n: (members, stack)}, builder._sizes, builder.m, flat, fixed_pattern=True
        )
        self.cached = (structure.jacobians, structure.stacked, structure.offsets)  # made now: held for good
        P = builder._P
        self.structured = QPSnapshot(P=P, q=c, A=A, b=b, q_state=q_state, qd_state=qd_state, structure=structure)
        self.structured._frozen = (
            self.structured.identity(),
            [*builder._shared_structured, c, A, b, q_state, qd_state, flat, stack],
            [c, A, b, q_state, qd_state, flat, stack],
        )
        self.plain = QPSnapshot(P=P, q=c, A=A, b=b, q_state=q_state, qd_state=qd_state)
        self.plain._frozen = (
            self.plain.identity(),
            [*builder._shared_arrays, c, A, b, q_state, qd_state],
            [c, A, b, q_state, qd_state],
        )
        block = (view, layout)
        for snapshot in (self.structured, self.plain):
            snapshot._block = block  # the compiled tamper check's block (QPSnapshot.block)
        self.views = [view, c, A, b, q_state, qd_state, flat, stack]
        # every object a caller can reach from a snapshot that leads to the block's memory
        containers = [block, structure.groups, structure.groups[n], structure.jacobians]
        self.tracked = [base, *self.views, structure, self.structured, self.plain, *containers]
        self.baseline: list[int] = []  # set by the pool once this constructor's names are gone

    def free(self) -> bool:
        """Nothing but the pool holds the block, its views, its snapshots or its structure (no
        snapshot of an earlier step is alive, no backend kept one or a view of its arrays), and
        every view is still read-only."""
        return list(map(sys.getrefcount, self.tracked)) == self.baseline and not any(map(_writeable, self.views))


class _SnapshotBuffers:
    """The memory of a dense builder's snapshots (one arm type, no limits): each step's ``c``,
    ``A_eq``, ``b_eq``, the state ``(q, qd)`` and the stacked Jacobians are written by one
    compiled call (:func:`_fill_snapshot`) into one block, whose read-only views (made so once,
    no ``setflags`` per step) are the snapshot's arrays; the snapshot objects themselves are made
    once per block too.

    A block is reused only when it is free (:meth:`_BufferSet.free`): nothing outside the pool
    refers to it, its views, its snapshots or its structure. A snapshot or an array a caller or a
    backend keeps (a reference sequence, a backend's warm start from the QP it was set up with,
    ``qp.A[:]``) keeps its block out of reuse, so it reads its own step's values for as long as it
    lives; another block serves the next steps (at most :data:`POOL` pooled; past them each step
    gets a new one, as without the pool). In the closed loop two blocks alternate. A view made
    writable again (a tampering backend) retires its block. (Whether anything refers to a block
    is read from CPython's reference counts, ``sys.getrefcount``.)"""

    #: the most blocks kept for reuse
    POOL = 4

    def __init__(self, builder: SchemeBuilder) -> None:
        self.builder = builder
        N, rows = builder.N, builder.m * builder.s
        sizes = [N, rows * N, rows, N, N, builder.m * N]  # c, A, b, q, qd, the Jacobians
        starts = np.concatenate([[0], np.cumsum(sizes)])
        # [c, A, b, q_state, qd_state, stacked, size, rows, N]: offsets into the block
        self.layout = np.array([*starts[:6], starts[6], rows, N], dtype=np.int64)
        self.layout.flags.writeable = False
        self.sets: list[_BufferSet] = []
        self.next = 0  # where acquire() starts looking
        self.shared = builder._shared_structured  # P, L + V, the arm groups: read-only, as the blocks
        for array in self.shared:
            array.flags.writeable = False

    def __getstate__(self) -> dict:
        """Pickled (and copied) without its blocks: a copy's views would no longer be views of
        its block; the copy makes its own."""
        return {**self.__dict__, "sets": [], "next": 0}

    def __setstate__(self, state: dict) -> None:
        """The copy's layout read-only again, as made (a pickled array comes back writable, and
        :func:`_fill_snapshot` would compile a second time for it)."""
        self.__dict__.update(state)
        self.layout = read_only(self.layout)

    def acquire(self) -> _BufferSet:
        """A free block, or a new one (pooled while the pool has room)."""
        sets = self.sets
        count = len(sets)
        for turn in range(count):  # from the block after the last one handed out (they alternate)
            index = (self.next + turn) % count
            candidate = sets[index]
            if candidate.free():
                self.next = index + 1
                return candidate
            if any(map(_writeable, candidate.views)):  # tampered with: never handed out again
                del sets[index]
                break
        made = _BufferSet(self.builder, self.layout)
        if len(sets) < self.POOL:
            sets.append(made)
            made.baseline = list(map(sys.getrefcount, made.tracked))
        return made

    def fill(
        self, t: float, q: np.ndarray, qd: np.ndarray, step: int, kin: TeamKinematicsState, structured: bool
    ) -> tuple[QPSnapshot, ConsensusState]:
        """The step's snapshot (with its structure when ``structured``) and consensus state, the
        terms of :meth:`SchemeBuilder._terms` written into a free block."""
        builder = self.builder
        block = self.acquire()
        if any(map(_writeable, self.shared)):  # made writable by a backend (its step failed): again read-only
            for array in self.shared:
                array.flags.writeable = False
        r, rd, rdd = builder.path.evaluate(t)
        weight = builder.gains.omega * psi(t, builder.duration)
        s, m = builder.s, builder.m
        errors = np.empty((3, m * s))
        translated = np.empty((s, m))
        worst = _fill_snapshot(
            builder._workspace,
            (kin.positions, kin.velocities, kin.drifts, kin.stacked),
            (r, rd, rdd),
            (q, qd),
            (weight * builder._jdf_sum, weight * builder._jdf_product),
            (translated, errors),
            block.base,
            self.layout,
        )
        cs = ConsensusState(errors[0], errors[1], translated, kin.velocities, r, worst, kin.drifts, (rd, rdd))
        if structured:
            snapshot = block.structured
            state = block.structure.__dict__
            state.pop("local", None)
            state["_local_source"] = (builder, cs)  # structure.local, made when first read
        else:
            snapshot = block.plain
        snapshot.t, snapshot.step = t, step
        return snapshot, cs


_writeable = operator.attrgetter("flags.writeable")


@kernel
def _fill_snapshot(ws, kinematics, reference, state, jdf, outputs, block, layout):  # pragma: no cover
    """:func:`_scheme_terms` into a snapshot block (:class:`_SnapshotBuffers`, offsets ``layout``),
    its arguments as there but for ``outputs = (translated, errors)``:
    every entry of the block is written (``A_eq`` zeros off its pattern; ``c``, ``b_eq``, the
    state ``(q, qd)`` and the stacked Jacobians), so no value of an earlier step survives.
    ``errors`` gets ``eps`` and ``epsd`` (and ``b_eq``, copied into the block). Returns the
    largest tracking error (m), NaN when any is NaN."""
    oc, oA, ob, oq, oqd, ost, rows, N = (
        layout[0],
        layout[1],
        layout[2],
        layout[3],
        layout[4],
        layout[5],
        layout[7],
        layout[8],
    )
    translated, errors = outputs
    q, qd = state
    stacked = kinematics[3]
    values = block[oA : oA + rows * N]
    for e in range(values.size):
        values[e] = 0.0
    worst = _scheme_terms(ws, kinematics, reference, state, jdf, (values, translated, errors, block[oc : oc + N]))
    for i in range(rows):
        block[ob + i] = errors[2, i]
    for j in range(N):
        block[oq + j] = q[j]
        block[oqd + j] = qd[j]
    for e in range(stacked.size):
        block[ost + e] = stacked[e]
    return worst


class _DeferredLocal:
    """``local`` of :class:`_BuiltStructure`: the per-arm terms (:meth:`SchemeBuilder._local_terms`),
    made from the step's consensus state when first read (only the distributed backends read
    them), then kept; a value given (``dataclasses.replace(structure, local=...)``) is kept as is."""

    def __get__(self, structure, owner=None):
        if structure is None:
            return None  # the field's default
        state = structure.__dict__
        source = state.pop("_local_source", None)
        if source is not None:
            builder, cs = source
            state["local"] = builder._local_terms(cs)
        return state.get("local")

    def __set__(self, structure, value) -> None:
        structure.__dict__.pop("_local_source", None)
        structure.__dict__["local"] = value


class _BuiltStructure(SchemeStructure):
    """The :class:`~qpbench.core.qp.SchemeStructure` of the builder's snapshots, whose per-arm terms
    are made when first read (:class:`_DeferredLocal`)."""

    local = _DeferredLocal()

    def __getstate__(self) -> dict:
        local = self.local  # made now: a pickled structure does not carry the builder
        return {**self.__dict__, "local": local}


class _Assembly:
    """``A_eq = ((L + V) kron I_m) Jb`` from the Jacobians, on the pattern of the run: block
    ``(i, k)`` is dense where ``(L + V)_ik != 0``, and each of its entries is one product
    ``(L + V)_ik [J_k]_rj`` (entry ``e``: ``coefficient[e] * stacked[source[e]]``, with
    ``stacked`` the Jacobians arm after arm, row-major). The pattern is computed once; each step
    fills a new matrix (:meth:`new_matrix`; :func:`_scheme_terms` writes the values): dense, into
    zeros at the flat positions ``flat``; sparse, as the data of a CSC matrix with sorted
    indices, so that no dense ``m s x N`` array is formed."""

    def __init__(self, builder: SchemeBuilder, sparse: bool) -> None:
        m, N = builder.m, builder.N
        LV = builder.consensus
        sizes = np.asarray(builder.sizes)
        pattern = equality_pattern(LV, builder.sizes, m)
        rows = pattern.indices
        columns = np.repeat(np.arange(N), np.diff(pattern.indptr))
        arm = np.repeat(np.arange(builder.s), sizes)[columns]  # k, the arm owning the column
        joint = columns - builder.offsets[arm]  # j
        entries = LV[rows // m, arm]  # (L + V)_ik (a 1 x nnz matrix when L + V is sparse)
        self.coefficient = np.ascontiguousarray(np.asarray(entries, dtype=float).ravel())
        self.source = (m * builder.offsets[arm] + (rows % m) * sizes[arm] + joint).astype(np.int64)  # [J_k]_rj
        self._shape = (m * builder.s, N)
        self.sparse = sparse
        if sparse:
            self._indices = pattern.indices.astype(np.int32)
            self._indptr = pattern.indptr.astype(np.int32)
            self.flat = np.zeros(0, dtype=np.int64)  # values are the CSC data, in pattern order
            # the pattern as a CSC matrix, validated by scipy once; each step's matrix is a
            # shallow copy of it given its own arrays (scipy's constructor checks them each time)
            self._template = sp.csc_matrix(
                (np.zeros(self.coefficient.size), self._indices, self._indptr), shape=self._shape
            )
            self._template.has_sorted_indices = True
        else:
            self.flat = (rows * N + columns).astype(np.int64)

    def new_matrix(self):
        """A fresh ``A_eq`` for one step and the array its values go into (the dense matrix
        itself, raveled, or the CSC data)."""
        if not self.sparse:
            A = np.zeros(self._shape)
            return A, A.reshape(-1)
        # Each matrix owns its index arrays (a solver may write into what it is given).
        values = np.empty(self.coefficient.size)
        A = copy.copy(self._template)
        A.data, A.indices, A.indptr = values, self._indices.copy(), self._indptr.copy()
        return A, values


@structref.register
class _SchemeWorkspaceType(WorkspaceType):
    pass


class SchemeWorkspace(Workspace):
    """The constants of a builder's run, as :func:`_scheme_terms` takes them (numba structref,
    :mod:`qpbench.core._jit`): ``h`` (s, m) the offsets ``h_i`` (m); ``lv_indptr``, ``lv_indices``,
    ``lv_data`` the rows of ``L + V`` (CSR); ``damping`` ``1 + vs + rho + mu`` (1/s) and
    ``stiffness`` ``vs + rho mu`` (1/s^2); ``q_desired`` ``q_d`` (rad); ``mvn`` ``gamma
    varrho`` (1/s); ``coefficient``, ``source``, ``flat`` the pattern of ``A_eq``
    (:class:`_Assembly`)."""

    FIELDS = (
        "h",
        "lv_indptr",
        "lv_indices",
        "lv_data",
        "damping",
        "stiffness",
        "q_desired",
        "mvn",
        "coefficient",
        "source",
        "flat",
    )


@kernel
def _new_scheme_workspace(
    h, lv_indptr, lv_indices, lv_data, damping, stiffness, q_desired, mvn, coefficient, source, flat
):  # pragma: no cover
    return SchemeWorkspace(
        h, lv_indptr, lv_indices, lv_data, damping, stiffness, q_desired, mvn, coefficient, source, flat
    )


define_workspace(SchemeWorkspace, _SchemeWorkspaceType, _new_scheme_workspace)


@kernel
def _scheme_terms(ws, kinematics, reference, state, jdf, outputs):  # pragma: no cover
    """The step's terms of scheme (10) (the module docstring's formulas) with the constants of
    the run in ``ws`` (:class:`SchemeWorkspace`), from the team's ``kinematics = (positions,
    velocities, drifts, stacked)`` (:class:`~qpbench.core.kinematics.TeamKinematicsState`), the
    ``reference = (r, rd, rdd)`` of the path, the ``state = (q, qd)`` and ``jdf = (jdf_velocity,
    jdf_position)``, written into ``outputs = (values, translated, errors, c)``: ``translated =
    f - h`` (s, m); ``eps``, ``epsd`` and ``b`` (m s; the rows of ``errors``) from one sweep over
    the rows of ``L + V`` (CSR); ``c = gamma varrho qd + omega psi hjd`` with ``jdf_velocity =
    omega psi (rho_j + mu_j)`` and ``jdf_position = omega psi rho_j mu_j``; the values of
    ``A_eq`` (:class:`_Assembly`), at ``values[flat[e]]`` if ``flat`` is given, else at
    ``values[e]``. Returns the largest tracking error ``max_i ||f_i - h_i - r_d||`` (m), NaN
    when any of them is NaN."""
    positions, velocities, drifts, stacked = kinematics
    r, rd, rdd = reference
    q, qd = state
    jdf_velocity, jdf_position = jdf
    values, translated, errors, c = outputs
    h, lv_indptr, lv_indices, lv_data = ws.h, ws.lv_indptr, ws.lv_indices, ws.lv_data
    damping, stiffness, q_desired, mvn = ws.damping, ws.stiffness, ws.q_desired, ws.mvn
    coefficient, source, flat = ws.coefficient, ws.source, ws.flat
    eps, epsd, b = errors[0], errors[1], errors[2]
    s, m = positions.shape
    worst, has_nan = 0.0, False
    for i in range(s):
        squares = 0.0
        for d in range(m):
            translated[i, d] = positions[i, d] - h[i, d]
            squares += (translated[i, d] - r[d]) ** 2
        if squares > worst:
            worst = squares
        has_nan |= squares != squares
    for i in range(s):
        for d in range(m):
            e = ed = ebd = 0.0
            for k in range(lv_indptr[i], lv_indptr[i + 1]):
                j, w = lv_indices[k], lv_data[k]
                e += w * (translated[j, d] - r[d])
                ed += w * (velocities[j, d] - rd[d])
                ebd += w * (rdd[d] - drifts[j, d])
            row = m * i + d
            eps[row], epsd[row] = e, ed
            b[row] = ebd - damping * ed - stiffness * e
    for j in range(qd.size):
        c[j] = mvn * qd[j]
    if jdf_velocity != 0.0 or jdf_position != 0.0:
        for j in range(qd.size):
            c[j] += jdf_velocity * qd[j] + jdf_position * (q[j] - q_desired[j])
    if flat.size:
        for e in range(source.size):
            values[flat[e]] = coefficient[e] * stacked[source[e]]
    else:
        for e in range(source.size):
            values[e] = coefficient[e] * stacked[source[e]]
    return np.nan if has_nan else np.sqrt(worst)
