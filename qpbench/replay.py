"""Open-loop replay: every backend fed the same QP sequence in order, each step compared with the
exact solution.

The reference sequence is the QPs the exact backend met in closed loop. It is cached on disk,
keyed by the resolved problem's hash: the cache holds the states ``(t, q, qd)`` and the exact
solutions, and the QPs are rebuilt from the states (building is deterministic, so they are the
same to the bit). Each backend is set up once, on the first QP, as in a rollout.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .accuracy import METRICS, accuracy
from .atomic import write_with
from .backends import FAILED, Backend, Dimensions, Solution, create_backend, guarded_setup, guarded_solve
from .problem import Problem
from .qp import QPSnapshot
from .simulate import rollout


def default_cache_dir() -> Path:
    """``$QPBENCH_CACHE``, else ``~/.cache/qpbench``."""
    return Path(os.environ.get("QPBENCH_CACHE", Path.home() / ".cache" / "qpbench"))


@dataclass
class ReferenceSequence:
    """QP snapshots of a closed-loop run with the exact backend, and their exact solutions."""

    problem: str
    problem_hash: str
    period: float
    qps: list[QPSnapshot]
    x: np.ndarray  # (K, n) exact primal
    y: np.ndarray  # (K, p) exact equality duals
    limits: Any = None  # steps with bounds: their qpbench.limits.reference.InequalityReference

    def __len__(self) -> int:
        return len(self.qps)


def reference_backend(builder) -> str:
    """The backend that drives reference runs: ``exact``, or ``exact-structured`` when the
    builder makes sparse snapshots (``exact`` densifies its matrices) or bounded ones (joint
    limits: its exact per-arm solve)."""
    return "exact-structured" if builder.sparse or getattr(builder, "limits", None) is not None else "exact"


def _exact_solutions(qps: list[QPSnapshot]) -> tuple[np.ndarray, np.ndarray]:
    """The exact solutions by an LU of the KKT matrix, independent of the rollout's Schur route:
    dense (``exact-lu``) for dense snapshots, SuperLU (``exact-sparse``) for sparse ones."""
    if qps and qps[0].has_inequalities:  # no closed form: qpbench.limits.reference
        reference = _inequality_reference(qps)
        return reference.x, reference.y_eq
    checker = create_backend("exact-sparse" if qps and qps[0].is_sparse else "exact-lu")
    xs, ys = [], []
    for qp in qps:
        sol = checker.solve(qp, checker.prepare(qp))
        xs.append(sol.x)
        ys.append(sol.y_eq if sol.y_eq is not None else np.zeros(0))
    return np.array(xs), np.array(ys)


def _inequality_reference(qps: list[QPSnapshot]):
    from .limits.reference import inequality_reference

    return inequality_reference(qps)


def reference_sequence(problem: Problem, steps: int | None = None, cache_dir: str | Path | None = None,
                       ) -> ReferenceSequence:
    """The QPs of steps ``0..steps`` of ``problem`` in closed loop with the exact solution
    (:func:`reference_backend`), with their exact solutions (``exact-lu``); read from / written to ``cache_dir`` when given."""
    cache_file = None
    if cache_dir is not None:
        cache_file = Path(cache_dir) / "sequences" / f"{problem.name}-{problem.hash[:16]}-{steps if steps is not None else 'all'}.npz"
        if cache_file.is_file():
            try:
                return _load_cached(problem, cache_file)
            except (OSError, ValueError, KeyError):
                pass  # a damaged cache entry is rebuilt below
    qps: list[QPSnapshot] = []
    instance = problem.instantiate()
    run = rollout(problem, create_backend(reference_backend(instance.builder)), instance=instance, steps=steps,
                  on_qp=qps.append, noise=None)
    if not run.completed:
        raise RuntimeError(f"{problem.name}: the exact backend stopped at step {run.failed_step}: {run.reason}")
    limits = _inequality_reference(qps) if qps and qps[0].has_inequalities else None
    x, y = (limits.x, limits.y_eq) if limits is not None else _exact_solutions(qps)
    sequence = ReferenceSequence(problem.name, problem.hash, problem.period, qps, x, y, limits)
    if cache_file is not None:
        def writer(tmp: Path) -> None:
            with open(tmp, "wb") as handle:
                np.savez(handle, hash=np.array(problem.hash), step=np.array([qp.step for qp in qps]),
                         t=np.array([qp.t for qp in qps]), q=np.array([qp.q_state for qp in qps]),
                         qd=np.array([qp.qd_state for qp in qps]), x=x, y=y,
                         **({} if limits is None else limits.arrays()))

        write_with(cache_file, writer)
    return sequence


def _load_cached(problem: Problem, path: Path) -> ReferenceSequence:
    with np.load(path) as data:
        if str(data["hash"]) != problem.hash:
            raise ValueError("hash mismatch")
        builder = problem.instantiate().builder
        qps = [builder.build(float(t), q, qd, int(k))[0]
               for k, t, q, qd in zip(data["step"], data["t"], data["q"], data["qd"])]
        limits = None
        if qps and qps[0].has_inequalities:
            from .limits.reference import InequalityReference

            limits = InequalityReference.from_arrays(data)
        return ReferenceSequence(problem.name, problem.hash, problem.period, qps, data["x"].copy(), data["y"].copy(),
                                 limits)


@dataclass
class ReplayResult:
    """Per-step outcome of a replay (arrays of length K); see :mod:`qpbench.accuracy` for the
    accuracy metrics, each an attribute of the same name."""

    solver: str
    status: list[str]
    reasons: list[str]
    metrics: dict[str, np.ndarray]
    solve_time_ns: np.ndarray
    convert_time_ns: np.ndarray
    iterations: np.ndarray
    setup_time_ns: int
    solutions: list[Solution]
    step: np.ndarray
    t: np.ndarray

    def __getattr__(self, name: str):
        metrics = self.__dict__.get("metrics", {})
        if name in metrics:
            return metrics[name]
        raise AttributeError(name)

    @property
    def equality_residual(self) -> np.ndarray:
        return self.metrics["primal_residual"]


def replay(backend: Backend, sequence: ReferenceSequence | Sequence[QPSnapshot], period: float | None = None,
           keep_solutions: bool = True) -> ReplayResult:
    """Feed ``sequence`` to ``backend`` in order (set up on the first QP) and measure each step
    against the exact solution."""
    if isinstance(sequence, ReferenceSequence):
        qps, period, x_ref = sequence.qps, sequence.period, sequence.x
    else:
        qps = list(sequence)
        x_ref, _ = _exact_solutions(qps)
    if qps and qps[0].has_inequalities and not backend.capabilities.inequalities:  # labelled, not run
        from .simulate import NOT_APPLICABLE

        K = len(qps)
        return ReplayResult(backend.name, [NOT_APPLICABLE] * K, [f"{backend.name} cannot take bounds or "
                            "inequalities"] * K, {name: np.full(K, np.nan) for name in METRICS},
                            np.zeros(K, dtype=np.int64), np.zeros(K, dtype=np.int64), np.full(K, -1, dtype=np.int64),
                            0, [], np.array([qp.step for qp in qps]), np.array([qp.t for qp in qps]))
    start = time.perf_counter_ns()
    setup_error = guarded_setup(backend, Dimensions.of(qps[0], period), qps[0])
    setup_time = time.perf_counter_ns() - start
    K = len(qps)
    metrics = {name: np.full(K, np.nan) for name in METRICS}
    solve_ns = np.zeros(K, dtype=np.int64)
    convert_ns = np.zeros(K, dtype=np.int64)
    iterations = np.full(K, -1, dtype=np.int64)
    status, reasons, solutions = [], [], []
    for k, qp in enumerate(qps):
        sol = guarded_solve(backend, qp) if setup_error is None else Solution(None, FAILED, reason=setup_error)
        if keep_solutions:
            solutions.append(sol)
        status.append(sol.status)
        reasons.append(sol.reason)
        solve_ns[k], convert_ns[k] = sol.solve_time_ns, sol.convert_time_ns
        if sol.iterations is not None:
            iterations[k] = sol.iterations
        for name, value in accuracy(qp, sol, x_ref[k]).items():
            metrics[name][k] = value
    return ReplayResult(backend.name, status, reasons, metrics, solve_ns, convert_ns, iterations, setup_time,
                        solutions, np.array([qp.step for qp in qps]), np.array([qp.t for qp in qps]))
