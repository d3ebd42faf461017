"""The limited QP of one step: scheme (10) with the joint limits as bounds, hard or soft task.

With ``M = (L + V) kron I_m`` nonsingular (docs/scheme.md, "Notation"), ``A_eq x = b_eq`` is
``M (Jb x - d) = 0`` with the per-arm targets ``d = M^{-1} b_eq`` (m/s^2), i.e.
``J_i x_i = d_i`` for every arm ``i``: the residual ``A_eq x - b_eq = M r`` of the task is ``M``
times the per-arm residual ``r_i = J_i x_i - d_i``.

- ``task = "hard"``: ``minimise 1/2 x'x + c'x  s.t.  A_eq x = b_eq,  lb <= x <= ub`` (and
  ``G x <= h`` with torque limits, :mod:`qpbench.model.torque_limits`). It may be infeasible (a limit
  the arm's redundancy cannot absorb): that is a recorded outcome.
- ``task = "soft"``: ``minimise 1/2 x'x + c'x + w/2 ||Jb x - d||^2  s.t.  lb <= x <= ub``, always
  feasible. This is the *penalty* form of the slack problem ``minimise 1/2 x'x + c'x + w/2
  ||sigma||^2  s.t.  Jb x - sigma = d`` (eliminate ``sigma``; the two have the same ``x``). The
  penalty acts on the per-arm residual ``r``, not on ``A_eq x - b_eq = M r``: a penalty on the
  latter has the Hessian ``I + w Jb' M'M Jb``, which couples every pair of arms that ``M'M``
  links, whereas ``I + w Jb'Jb = blkdiag(I + w J_i'J_i)`` keeps the problem split into one QP
  per arm (the structured backend's split). The penalty form rather than the slack form keeps
  the decision variable ``x = qdd`` (``N`` entries, what the closed loop integrates and every
  backend returns), so the snapshot is ``P = I + w Jb'Jb``, ``q = c - w Jb' d``, no equality,
  the bounds and the torque rows ``G x <= h`` (the limits stay hard: only the task is
  softened). ``w`` (rad^2/m^2) trades the task for the limits: ``||r||`` scales as ``1/w`` where
  the limits bind and vanishes where they do not.

Each snapshot carries a :class:`LimitedStructure` with the task data (``A_eq``, ``b_eq``, ``d``,
``w``) so that metrics report the task residual ``||A_eq x - b_eq||`` for both forms.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from qpbench.core.qp import Matrix, QPSnapshot
from qpbench.core.structure import SchemeStructure
from qpbench.model.joint_limits import JointLimits
from qpbench.model.torque_limits import TorqueLimit


@dataclass(frozen=True)
class LimitedStructure(SchemeStructure):
    """:class:`~qpbench.core.qp.SchemeStructure` of a limited step, with the task it came from.

    ``task``: ``"hard"`` or ``"soft"``; ``weight``: ``w`` of the soft task (inf for the hard
    one); ``task_A``, ``task_b``: ``A_eq``, ``b_eq`` of scheme (10); ``task_rhs``: ``d = M^{-1}
    b_eq`` (``m s``, m/s^2); ``fallbacks``: joints where a converted interval missed the
    acceleration limit (:class:`~qpbench.model.joint_limits.JointLimits`); ``cost``: the linear term
    ``c`` of scheme (10) (the soft QP's ``q`` is ``c - w Jb'd``).
    """

    task: str = "hard"
    weight: float = math.inf
    task_A: Matrix | None = field(default=None, repr=False, compare=False)
    task_b: np.ndarray | None = field(default=None, repr=False, compare=False)
    task_rhs: np.ndarray | None = field(default=None, repr=False, compare=False)
    fallbacks: int = 0
    cost: np.ndarray | None = field(default=None, repr=False, compare=False)  # c of scheme (10)
    #: torque rows (qpbench.model.torque_limits): where each arm's rows of G start (s + 1), and per row
    #: its stacked joint index, its side (+1 upper, -1 lower) and the joint's tau_max (N m)
    ineq_offsets: np.ndarray | None = field(default=None, repr=False, compare=False)
    torque_joint: np.ndarray | None = field(default=None, repr=False, compare=False)
    torque_side: np.ndarray | None = field(default=None, repr=False, compare=False)
    torque_limit: np.ndarray | None = field(default=None, repr=False, compare=False)


class LimitSet:
    """Turns the builder's snapshot of scheme (10) into the limited QP of the module docstring.

    Args:
        limits: the team's joint limits (bounds on ``qdd`` per step).
        task: ``"hard"`` or ``"soft"``.
        weight: ``w`` of the soft task (rad^2/m^2).
        consensus: ``L + V`` (s x s), for ``d = M^{-1} b_eq``: its inverse when dense, a sparse LU
            (``scipy.sparse.linalg.splu``) when sparse (a large team).
        torque: the torque limits as rows ``G x <= h`` (:class:`~qpbench.model.torque_limits.TorqueLimit`),
            or None.
    """

    def __init__(
        self,
        limits: JointLimits,
        task: str,
        weight: float,
        consensus: np.ndarray,
        torque: TorqueLimit | None = None,
    ) -> None:
        if task not in ("hard", "soft"):
            raise ValueError(f"task must be 'hard' or 'soft', got {task!r}")
        self.limits = limits
        self.task = task
        self.weight = float(weight) if task == "soft" else math.inf
        if sp.issparse(consensus):  # a large team: a sparse LU of L + V, no s x s array
            self._inverse = None
            self._lu = spla.splu(sp.csc_matrix(consensus, dtype=float))
        else:
            self._inverse = np.linalg.inv(np.asarray(consensus, dtype=float))
        self.torque = torque

    def constrain(self, qp: QPSnapshot) -> QPSnapshot:
        """The limited QP of the step ``qp`` (built from ``qp.q_state``, ``qp.qd_state``)."""
        lb, ub, fallbacks = self.limits.bounds(qp.q_state, qp.qd_state)
        st = qp.structure
        s, m = st.arms, st.task_dim
        B = qp.b.reshape(s, m)
        d = (self._inverse @ B if self._inverse is not None else self._lu.solve(np.ascontiguousarray(B))).ravel()
        rows = None
        if self.torque is not None:
            rows = self.torque.rows(qp.q_state, qp.qd_state, sparse=sp.issparse(qp.P))
        box = {} if not self.limits.limits else {"lb": lb, "ub": ub}
        ineq = {} if rows is None else {"G": rows.G, "h": rows.h}
        structure = LimitedStructure(
            st.consensus,
            st.groups,
            st.joints_per_arm,
            st.task_dim,
            st.stacked,
            task=self.task,
            weight=self.weight,
            task_A=qp.A,
            task_b=qp.b,
            task_rhs=d,
            fallbacks=fallbacks,
            cost=qp.q,
            local=st.local,  # the per-arm terms, for the distributed backends (qpbench.backends.distributed)
            fixed_pattern=st.fixed_pattern,  # P per arm block, G per arm rows (torque_limits), as the builder's A
            **(
                {}
                if rows is None
                else {
                    "ineq_offsets": rows.offsets,
                    "torque_joint": rows.joint,
                    "torque_side": rows.side,
                    "torque_limit": rows.limit,
                }
            ),
        )
        if self.task == "hard":
            return replace(qp, **box, **ineq, structure=structure)
        w = self.weight
        blocks = [w * (J.T @ J) for J in st.jacobians]
        jtd = np.concatenate([J.T @ d[m * i : m * (i + 1)] for i, J in enumerate(st.jacobians)])
        if sp.issparse(qp.P):
            P = (sp.eye(qp.n, format="csc") + sp.block_diag(blocks, format="csc")).tocsc()
        else:
            P = np.eye(qp.n)
            for i, block in enumerate(blocks):
                a, b = st.offsets[i], st.offsets[i + 1]
                P[a:b, a:b] += block
        return replace(qp, P=P, q=qp.q - w * jtd, A=None, b=None, **box, **ineq, structure=structure)


def task_residual(qp: QPSnapshot, x: np.ndarray) -> float:
    """``||A_eq x - b_eq||_inf`` (m/s^2) of the step's task, whichever form the QP has (NaN
    without the task data)."""
    st = qp.structure
    if isinstance(st, LimitedStructure) and st.task_A is not None:
        return float(np.max(np.abs(st.task_A @ x - st.task_b)))
    if qp.A is not None:
        return float(np.max(np.abs(qp.A @ x - qp.b)))
    return math.nan
