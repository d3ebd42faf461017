"""Joint torque limits as general inequalities ``G x <= h`` on the joint accelerations ``x = qdd``.

For arm ``i`` at the state ``(q_i, qd_i)`` (rad, rad/s), the torque its motors must give for the
accelerations ``qdd_i`` (rad/s^2) is the inverse dynamics ``tau_i = M_i(q_i) qdd_i + n_i(q_i,
qd_i)`` (N m; :mod:`qpbench.core.dynamics`: ``M_i`` by pinocchio's CRBA, kg m^2, ``n_i`` the Coriolis,
centrifugal and gravity torques by its RNEA). The limit ``|tau_ij| <= tau_max_ij`` is linear in
``qdd``:

    -tau_max_i <= M_i(q_i) qdd_i + n_i(q_i, qd_i) <= tau_max_i

and is written as **one-sided rows**, two per limited joint: for each joint ``j`` of arm ``i``
with a finite limit, the upper row ``M_i[j, :] qdd_i <= tau_max_ij - n_ij`` and the lower row
``-M_i[j, :] qdd_i <= tau_max_ij + n_ij`` (rows of ``G`` in kg m^2, i.e. N m per rad/s^2; ``h`` in
N m). Row order: arm after arm; within an arm, the upper rows of its limited joints in joint
order, then their lower rows. A joint without a torque limit (``inf``) has no rows. ``G`` is
block diagonal per arm (the rows of arm ``i`` touch only its own joints: the arms' dynamics do
not interact), which keeps the QP split into one small QP per arm
(:mod:`qpbench.backends._bounded`). ``M_i`` is positive definite, so the two rows of a joint are
never active together unless its limit is zero.

Unlike the position and velocity conversions (:mod:`qpbench.model.joint_limits`), this is no
conversion: the torque limit is itself a constraint on ``qdd`` at the step's state, met exactly
by any ``qdd`` that meets its rows (the torque the plant applies over the step is evaluated at
the state the QP was built from).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from qpbench.core.dynamics import TeamDynamics


@dataclass(frozen=True)
class TorqueRows:
    """The rows of one step: ``G x <= h`` and what each row is.

    ``G`` (R x N; dense, or CSC for a sparse QP), ``h`` (R,) N m; ``offsets`` (s + 1,): where
    each arm's rows start; ``joint`` (R,): the stacked joint index of each row; ``side`` (R,):
    +1 for an upper row, -1 for a lower one; ``limit`` (R,): that joint's ``tau_max`` (N m).
    """

    G: np.ndarray | sp.csc_matrix
    h: np.ndarray
    offsets: np.ndarray
    joint: np.ndarray
    side: np.ndarray
    limit: np.ndarray


class TorqueLimit:
    """``-tau_max <= M(q) qdd + n(q, qd) <= tau_max`` per arm (N m), as the rows of the module
    docstring.

    Args:
        dynamics: the team's dynamics (each arm's pinocchio model with its inertias).
        limit: ``tau_max`` (N), N m per stacked joint, positive (inf: no limit on that joint).
    """

    def __init__(self, dynamics: TeamDynamics, limit: np.ndarray) -> None:
        limit = np.asarray(limit, dtype=float)
        if limit.shape != (dynamics.N,):
            raise ValueError(f"{limit.size} torque limits for {dynamics.N} joints")
        if np.any(~(limit > 0)):
            raise ValueError("torque limits must be positive (inf: none)")
        self.dynamics = dynamics
        self.limit = limit
        offsets = dynamics.offsets
        joint, side, row_offsets = [], [], [0]
        self._local = []  # per arm: the limited joints, local indices
        for i in range(len(offsets) - 1):
            local = np.flatnonzero(np.isfinite(limit[offsets[i] : offsets[i + 1]]))
            self._local.append(local)
            joint += [offsets[i] + local, offsets[i] + local]
            side += [np.ones(local.size, dtype=np.int8), -np.ones(local.size, dtype=np.int8)]
            row_offsets.append(row_offsets[-1] + 2 * local.size)
        self.joint = np.concatenate(joint).astype(np.int64) if joint else np.zeros(0, dtype=np.int64)
        self.side = np.concatenate(side) if side else np.zeros(0, dtype=np.int8)
        self.offsets = np.array(row_offsets, dtype=np.int64)
        self.rows_limit = limit[self.joint]
        for array in (self.joint, self.side, self.offsets, self.rows_limit):
            array.flags.writeable = False
        # the sparsity pattern of G (row r of arm i: the n_i columns of arm i), fixed for the run
        cols, counts = [], []
        for i, local in enumerate(self._local):
            n_i = int(offsets[i + 1] - offsets[i])
            for _ in range(2 * local.size):
                cols.append(np.arange(offsets[i], offsets[i + 1]))
                counts.append(n_i)
        self._indices = np.concatenate(cols).astype(np.int32) if cols else np.zeros(0, dtype=np.int32)
        self._indptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)

    @property
    def count(self) -> int:
        """Number of rows ``R``."""
        return int(self.offsets[-1])

    def rows(self, q: np.ndarray, qd: np.ndarray, sparse: bool = False) -> TorqueRows:
        """``G``, ``h`` at the state ``(q, qd)`` (rad, rad/s); ``G`` as CSC when ``sparse``."""
        blocks = self.dynamics.mass_blocks(q)
        nle = self.dynamics.nonlinear_effects(q, qd)
        h = np.empty(self.count)
        pieces = []
        offsets = self.dynamics.offsets
        for i, (M, local) in enumerate(zip(blocks, self._local)):
            r0, k = int(self.offsets[i]), local.size
            rows = M[local]  # (k, n_i): M_i[j, :] for the limited joints
            n_i = nle[offsets[i] + local]
            tau = self.limit[offsets[i] + local]
            h[r0 : r0 + k] = tau - n_i
            h[r0 + k : r0 + 2 * k] = tau + n_i
            pieces += [rows, -rows]
        if sparse:
            data = np.concatenate([p.ravel() for p in pieces]) if pieces else np.zeros(0)
            # CSR rows of block-diagonal pieces are CSC columns of G'; build G as CSR, then CSC
            G = sp.csr_matrix((data, self._indices, self._indptr), shape=(self.count, self.dynamics.N)).tocsc()
        else:
            G = np.zeros((self.count, self.dynamics.N))
            for i in range(len(blocks)):
                r0, r1 = int(self.offsets[i]), int(self.offsets[i + 1])
                k = (r1 - r0) // 2
                if k:
                    c0, c1 = int(offsets[i]), int(offsets[i + 1])
                    G[r0 : r0 + k, c0:c1] = pieces[2 * i]
                    G[r0 + k : r1, c0:c1] = pieces[2 * i + 1]
        return TorqueRows(G, h, self.offsets, self.joint, self.side, self.rows_limit)


def describe_row(joint: np.ndarray, side: np.ndarray, arm_offsets: np.ndarray, r: int) -> str:
    """``torque upper limit of arm i, joint j`` for row ``r`` (1-based arm and joint)."""
    j = int(joint[r])
    arm = int(np.searchsorted(arm_offsets, j, side="right")) - 1
    which = "upper" if side[r] > 0 else "lower"
    return f"torque {which} limit of arm {arm + 1}, joint {j - int(arm_offsets[arm]) + 1}"
