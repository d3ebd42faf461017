"""Open-loop replay: one backend fed a fixed QP sequence in order, each step compared with the
exact solution.

Every backend sees the same QPs (those the exact backend met in closed loop), so accuracy and
runtime compare directly. The backend is set up once, on the first QP, as in a rollout.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .backends import FAILED, Backend, Dimensions, Solution, create_backend, guarded_setup, guarded_solve
from .problem import Problem
from .qp import QPSnapshot
from .simulate import rollout


@dataclass
class ReferenceSequence:
    """QP snapshots of a closed-loop run with the exact backend, and their exact solutions."""

    problem: str
    problem_hash: str
    period: float
    qps: list[QPSnapshot]
    x: np.ndarray  # (K, n) exact primal
    y: np.ndarray  # (K, p) exact equality duals

    def __len__(self) -> int:
        return len(self.qps)


def reference_sequence(problem: Problem, steps: int | None = None) -> ReferenceSequence:
    """The QPs of steps ``0..steps`` of ``problem`` in closed loop with ``exact``, with their
    exact solutions."""
    qps: list[QPSnapshot] = []
    xs, ys = [], []
    exact = create_backend("exact")

    def keep(qp: QPSnapshot) -> None:
        qps.append(qp)

    run = rollout(problem, exact, steps=steps, on_qp=keep)
    if not run.completed:
        raise RuntimeError(f"{problem.name}: the exact backend stopped at step {run.failed_step}: {run.reason}")
    checker = create_backend("exact-lu")
    for qp in qps:
        sol = checker.solve(qp, checker.prepare(qp))
        xs.append(sol.x)
        ys.append(sol.y_eq if sol.y_eq is not None else np.zeros(0))
    return ReferenceSequence(problem.name, problem.hash, problem.period, qps, np.array(xs), np.array(ys))


@dataclass
class ReplayResult:
    """Per-step outcome of a replay (arrays of length K)."""

    solver: str
    status: list[str]
    reasons: list[str]
    primal_error: np.ndarray  # ||x - x*||_inf
    primal_error_rel: np.ndarray  # ||x - x*||_inf / max(1, ||x*||_inf)
    equality_residual: np.ndarray  # ||A x - b||_inf
    dual_error: np.ndarray  # ||y - y*||_inf (NaN when the backend returns no duals)
    solve_time_ns: np.ndarray
    convert_time_ns: np.ndarray
    iterations: np.ndarray
    setup_time_ns: int
    solutions: list[Solution]


def replay(backend: Backend, sequence: ReferenceSequence | Sequence[QPSnapshot], period: float | None = None,
           reference: np.ndarray | None = None) -> ReplayResult:
    """Feed ``sequence`` to ``backend`` in order (setup on the first QP) and compare each step
    with the exact solution."""
    import time

    if isinstance(sequence, ReferenceSequence):
        qps, period, x_ref, y_ref = sequence.qps, sequence.period, sequence.x, sequence.y
    else:
        qps = list(sequence)
        exact = create_backend("exact")
        sols = [exact.solve(qp, exact.prepare(qp)) for qp in qps]
        x_ref = np.array([s.x for s in sols]) if reference is None else reference
        y_ref = np.array([s.y_eq if s.y_eq is not None else np.zeros(0) for s in sols])
    start = time.perf_counter_ns()
    setup_error = guarded_setup(backend, Dimensions.of(qps[0], period), qps[0])
    setup_time = time.perf_counter_ns() - start
    K = len(qps)
    out = {k: np.full(K, np.nan) for k in ("primal_error", "primal_error_rel", "equality_residual", "dual_error")}
    solve_ns = np.zeros(K, dtype=np.int64)
    convert_ns = np.zeros(K, dtype=np.int64)
    iterations = np.full(K, -1, dtype=np.int64)
    status, reasons, solutions = [], [], []
    for k, qp in enumerate(qps):
        sol = guarded_solve(backend, qp) if setup_error is None else Solution(None, FAILED, reason=setup_error)
        solutions.append(sol)
        status.append(sol.status)
        reasons.append(sol.reason)
        solve_ns[k], convert_ns[k] = sol.solve_time_ns, sol.convert_time_ns
        if sol.iterations is not None:
            iterations[k] = sol.iterations
        if sol.x is None or not sol.ok:
            continue
        err = float(np.max(np.abs(sol.x - x_ref[k])))
        out["primal_error"][k] = err
        out["primal_error_rel"][k] = err / max(1.0, float(np.max(np.abs(x_ref[k]))))
        out["equality_residual"][k] = qp.equality_residual(sol.x)
        if sol.y_eq is not None and y_ref[k].size:
            out["dual_error"][k] = float(np.max(np.abs(sol.y_eq - y_ref[k])))
    return ReplayResult(backend.name, status, reasons, solve_time_ns=solve_ns, convert_time_ns=convert_ns,
                        iterations=iterations, setup_time_ns=setup_time, solutions=solutions, **out)
