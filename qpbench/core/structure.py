"""The structure of scheme (10)'s QPs that backends and the builder share: the equality
constraint's factors (:class:`SchemeStructure`), its sparsity pattern (:func:`equality_pattern`),
the arms grouped by joint count (:func:`arm_groups`) and where each arm's joints start in the
stacked joint vector (:func:`joint_offsets`). docs/scheme.md, "The equality constraint"::

    A_eq = ((L + V) kron I_m) blkdiag(J_1, ..., J_s)

with ``L + V`` the ``s x s`` consensus matrix and ``J_i`` (``m x n_i``, m/rad) arm ``i``'s
positional Jacobian. The names stay importable from :mod:`qpbench.core.qp`, where they were first.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import scipy.sparse as sp


def joint_offsets(joints_per_arm: Sequence[int]) -> np.ndarray:
    """``[0, n_1, n_1 + n_2, ..., N]`` (int64, length ``s + 1``): arm ``i``'s joints are
    ``offsets[i]:offsets[i + 1]`` of the stacked joint vector."""
    return np.concatenate([[0], np.cumsum(np.asarray(joints_per_arm, dtype=np.int64))]).astype(np.int64)


@dataclass(frozen=True)
class SchemeStructure:
    """Structure of the equality constraint of scheme (10), docs/scheme.md "The equality constraint".

    ``A = ((L + V) kron I_m) blkdiag(J_1, ..., J_s)``, with ``consensus`` the ``s x s`` matrix
    ``L + V`` (dimensionless; dense, or sparse CSR for a large team, :func:`consensus_arrays`)
    and the positional Jacobians ``J_i`` (``m x n_i``, m/rad) kept by
    joint count: ``groups[n] = (arm indices, (g, m, n) array of their Jacobians)``, and, when the
    builder has them so, ``flat``: the same Jacobians arm after arm, each ``m x n_i`` row-major
    (:attr:`stacked` derives it from ``groups`` otherwise).
    """

    consensus: np.ndarray | sp.csr_matrix
    groups: dict[int, tuple[np.ndarray, np.ndarray]]
    joints_per_arm: tuple[int, ...]
    task_dim: int = 3
    flat: np.ndarray | None = field(default=None, repr=False, compare=False)
    #: the per-arm terms of docs/scheme.md "The per-arm (distributed) form" when the builder has them
    #: (:class:`qpbench.model.terms.LocalTerms`), for the distributed backends
    local: object | None = field(default=None, repr=False, compare=False)
    #: The builder's declaration that the matrices of every snapshot of its run lie within fixed
    #: sparsity patterns: ``A`` within :meth:`pattern`, ``P`` and ``G`` within :meth:`cost_pattern`
    #: and :meth:`row_pattern` (a sparse ``A`` stored on exactly :meth:`pattern`, sorted), and
    #: its bounds finite on the same joints at every step (those with a limit).
    #: A backend may then map each step's values through index arrays computed once, with no
    #: check per step (:mod:`qpbench.backends._layout`); False: it checks (a hand-made structure).
    fixed_pattern: bool = field(default=False, compare=False)

    @classmethod
    def from_jacobians(
        cls, jacobians: Sequence[np.ndarray], consensus: np.ndarray, task_dim: int = 3
    ) -> SchemeStructure:
        """The structure of ``A`` from the list of per-arm Jacobians ``J_1..J_s``."""
        sizes = tuple(int(J.shape[1]) for J in jacobians)
        groups = {}
        for n in sorted(set(sizes)):
            members = np.array([i for i, size in enumerate(sizes) if size == n])
            groups[n] = (members, np.stack([np.asarray(jacobians[i], dtype=float) for i in members]))
        if sp.issparse(consensus):
            return cls(sp.csr_matrix(consensus, dtype=float), groups, sizes, task_dim)
        return cls(np.asarray(consensus, dtype=float), groups, sizes, task_dim)

    @cached_property
    def jacobians(self) -> tuple[np.ndarray, ...]:
        """``(J_1, ..., J_s)``, views into :attr:`groups`."""
        out: list[np.ndarray | None] = [None] * len(self.joints_per_arm)
        for members, stack in self.groups.values():
            for slot, i in enumerate(members):
                out[int(i)] = stack[slot]
        return tuple(out)

    @cached_property
    def stacked(self) -> np.ndarray:
        """The Jacobians arm after arm, each ``m x n_i`` row-major (length ``m N``)."""
        if self.flat is not None:
            return self.flat
        return np.concatenate([np.ravel(J) for J in self.jacobians]) if self.jacobians else np.zeros(0)

    @cached_property
    def offsets(self) -> np.ndarray:
        """``[0, n_1, n_1 + n_2, ..., N]``: where each arm's joints start (int64)."""
        return joint_offsets(self.joints_per_arm)

    @property
    def arms(self) -> int:
        return len(self.joints_per_arm)

    def pattern(self) -> sp.csc_matrix:
        """The structural pattern of ``A`` (:func:`equality_pattern`)."""
        return equality_pattern(self.consensus, self.joints_per_arm, self.task_dim)

    def cost_pattern(self) -> sp.csc_matrix:
        """The structural pattern of ``P``: the identity united with one dense block per arm
        (the soft limited task adds ``w J_i' J_i`` to arm ``i``'s block, docs/scheme.md; scheme (10)'s
        ``P = I`` lies on it too)."""
        blocks = [np.ones((n, n)) for n in self.joints_per_arm]
        if not blocks:
            return sp.csc_matrix((0, 0))
        pattern = sp.block_diag(blocks, format="csc")
        pattern.sort_indices()
        return pattern

    def row_pattern(self) -> sp.csc_matrix | None:
        """The structural pattern of the torque rows ``G`` (:mod:`qpbench.model.torque_limits`):
        each of arm ``i``'s rows spans arm ``i``'s columns; None without rows (``ineq_offsets``,
        which a limited structure carries)."""
        rows = getattr(self, "ineq_offsets", None)
        if rows is None:
            return None
        offsets = self.offsets
        pieces = [np.ones((int(rows[i + 1] - rows[i]), int(offsets[i + 1] - offsets[i]))) for i in range(len(rows) - 1)]
        pattern = sp.block_diag(pieces, format="csc") if pieces else sp.csc_matrix((0, int(offsets[-1])))
        pattern = sp.csc_matrix(pattern, shape=(int(rows[-1]), int(offsets[-1])))
        pattern.sort_indices()
        return pattern


def consensus_arrays(consensus: np.ndarray | sp.spmatrix) -> list[np.ndarray]:
    """The arrays holding ``L + V``: the matrix itself when dense, its ``data``, ``indices`` and
    ``indptr`` when sparse (what the read-only flags and the content digests cover)."""
    if sp.issparse(consensus):
        return [consensus.data, consensus.indices, consensus.indptr]
    return [consensus]


def arm_groups(joints_per_arm: Sequence[int]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """The arms grouped by joint count: ``{n: (indices of the arms with n joints, (g, n) array
    of their columns in the stacked joint vector)}``, in increasing ``n``."""
    sizes = np.asarray(joints_per_arm, dtype=int)
    offsets = joint_offsets(sizes)
    groups = {}
    for n in np.unique(sizes):
        members = np.flatnonzero(sizes == n)
        groups[int(n)] = (members, offsets[members][:, None] + np.arange(n)[None, :])
    return groups


def equality_pattern(consensus: np.ndarray, joints_per_arm: Sequence[int], m: int = 3) -> sp.csc_matrix:
    """The pattern of ``A = ((L + V) kron I_m) blkdiag(J_1..J_s)`` whatever the Jacobians' values:
    block ``(i, k)`` (``m x n_k``) is stored where ``(L + V)_ik != 0``. CSC with sorted indices and
    every stored value 1: ``((L + V != 0) kron 1_m) E``, with ``E`` (``s x N``) the arms' columns."""
    sizes = np.asarray(joints_per_arm, dtype=int)
    nonzero = consensus != 0 if sp.issparse(consensus) else np.asarray(consensus) != 0
    talks = sp.kron(sp.csr_matrix(nonzero, dtype=float), np.ones((m, 1)), format="csr")
    owner = np.repeat(np.arange(len(sizes)), sizes)
    columns = sp.csr_matrix((np.ones(owner.size), (owner, np.arange(owner.size))), shape=(len(sizes), owner.size))
    pattern = (talks @ columns).tocsc()
    pattern.sort_indices()
    return pattern
