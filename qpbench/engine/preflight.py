"""The pre-flight check of a run with collision rows: its work estimated, and the run refused
before any rollout when it would not finish in its time budgets.

The rows grow with the arm pairs in reach of each other (:mod:`qpbench.model.collision`), and
the solvers' cost with the QP's nonzeros faster than linearly; a first solve in native code past
the per-step budget cannot be interrupted by the watchdog (:mod:`qpbench.core.budget`): a
10 000-arm swarm's first Clarabel solve took 118 s against the 60 s budget. So before the loop,
:func:`collision_work` builds the first step's QP on the run's instance (timed: the measured part
of the estimate; the builder's timing counters are left as they were), counts the candidate arm
pairs, the collision rows, their entries and the QP's nonzeros ``z``, and estimates each
admitted solver's set-up and first solve from its measured cost model
(:data:`qpbench.core.resources.SOLVE_COSTS`; a solver without one is held to its budgets by the
watchdog alone); :func:`check_collision_work` refuses the run by
:func:`qpbench.core.resources.work_refusal`'s rule, with the estimate in the message.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp

from qpbench.core.budget import TimeBudget
from qpbench.core.qp import QPSnapshot
from qpbench.core.resources import WorkBudgetError, WorkEstimate, solve_estimates, work_refusal
from qpbench.model.instance import Instance
from qpbench.spec.problem import Problem


def qp_nonzeros(qp: QPSnapshot) -> int:
    """The stored nonzeros ``z`` of a QP as the cost models count them: ``P``'s upper triangle,
    ``A``, ``G`` and the finite bounds (a dense matrix's nonzero entries)."""

    def count(M) -> int:
        if M is None:
            return 0
        return int(M.nnz) if sp.issparse(M) else int(np.count_nonzero(M))

    upper = sp.triu(qp.P) if sp.issparse(qp.P) else np.triu(qp.P)
    bounds = sum(int(np.isfinite(v).sum()) for v in (qp.lb, qp.ub) if v is not None)
    return count(upper) + count(qp.A) + count(qp.G) + bounds


def collision_work(problem: Problem, instance: Instance, backends: dict[str, str]) -> WorkEstimate | None:
    """The :class:`~qpbench.core.resources.WorkEstimate` of a run of ``problem`` on ``instance``
    with the ``backends`` (label to backend name), or None without collision rows."""
    limits = instance.builder.limits
    avoidance = getattr(limits, "collision", None)
    if problem.collision is None or avoidance is None:
        return None
    builder = instance.builder
    counters = builder.kinematics_ns, builder.assembly_ns
    start = time.perf_counter()
    qp, _ = builder.build(0.0, instance.q0, instance.qd0, 0)
    build_s = time.perf_counter() - start
    builder.kinematics_ns, builder.assembly_ns = counters  # (the rollouts' builds alone)
    nonzeros = qp_nonzeros(qp)
    constraints = sum(0 if M is None else M.shape[0] for M in (qp.A, qp.G))
    return WorkEstimate(
        pairs=len(avoidance.arm_pairs),
        rows=avoidance.count,
        entries=avoidance.entries,
        variables=qp.P.shape[0],
        constraints=constraints,
        nonzeros=nonzeros,
        steps=instance.steps + 1,
        build_s=build_s,
        solves=solve_estimates(nonzeros, backends),
    )


def check_collision_work(
    problem: Problem, instance: Instance, backends: dict[str, str], budget: TimeBudget | None
) -> WorkEstimate | None:
    """:func:`collision_work`, refused (:class:`~qpbench.core.resources.WorkBudgetError`, field
    ``arms.count``) when it does not fit in ``budget`` (None: unbounded)."""
    work = collision_work(problem, instance, backends)
    if work is None:
        return None
    budget = budget or TimeBudget(None, None)
    why = work_refusal(work, budget.step, budget.run)
    if why is not None:
        raise WorkBudgetError(problem.source, "arms.count", why)
    return work
