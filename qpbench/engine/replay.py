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
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from qpbench.analysis.accuracy import METRICS, accuracy
from qpbench.analysis.inequality_reference import InequalityReference, inequality_reference
from qpbench.analysis.infeasibility import DRIVER_WEIGHT
from qpbench.backends import (
    FAILED,
    INFEASIBLE,
    Backend,
    Dimensions,
    Solution,
    create_backend,
    guarded_setup,
    guarded_solve,
)
from qpbench.core.atomic import write_with
from qpbench.core.budget import Watchdog
from qpbench.core.errors import QPBenchError
from qpbench.core.qp import QPSnapshot
from qpbench.engine.simulate import NOT_APPLICABLE, rollout
from qpbench.model.instance import instantiate
from qpbench.spec.problem import Problem


def default_cache_dir() -> Path:
    """``$QPBENCH_CACHE``, else ``~/.cache/qpbench``."""
    return Path(os.environ.get("QPBENCH_CACHE", Path.home() / ".cache" / "qpbench"))


class NoReferenceError(QPBenchError):
    """The open loop has no reference sequence: the exact backend's closed-loop run stopped."""


@dataclass
class ReferenceSequence:
    """QP snapshots of a closed-loop run with the exact backend, and their exact solutions.

    Every backend of an open loop is fed these same snapshots: they are read-only
    (:meth:`qpbench.core.qp.QPSnapshot.freeze`), and :meth:`verify` finds any a backend changed
    anyway, so that :meth:`restore` rebuilds them before the next backend sees them.
    """

    problem: str
    problem_hash: str
    period: float
    qps: list[QPSnapshot]
    x: np.ndarray  # (K, n) exact primal
    y: np.ndarray  # (K, p) exact equality duals
    source: Problem | None = None  # the problem, to rebuild a snapshot from its state
    digests: list[int] | None = None
    limits: Any = None  # steps with bounds: their qpbench.analysis.inequality_reference.InequalityReference

    def __len__(self) -> int:
        return len(self.qps)

    def seal(self) -> None:
        """Record the content digest of every snapshot (:meth:`QPSnapshot.digest`)."""
        if self.digests is None:
            self.digests = [qp.digest() for qp in self.qps]

    def verify(self) -> list[int]:
        """Indices of the snapshots whose content changed since :meth:`seal`, or whose arrays
        were made writable again."""
        self.seal()
        return [k for k, qp in enumerate(self.qps) if qp.tampered() is not None or qp.digest() != self.digests[k]]

    def restore(self, indices: list[int]) -> None:
        """Rebuild the snapshots at ``indices`` from the states they were built from (building
        is deterministic: the same QP to the bit), with the builder of a fresh instance of the
        problem: the arrays the old builder shares between snapshots may be what was changed."""
        if not indices:
            return
        if self.source is None:
            raise RuntimeError("this reference sequence has no problem to rebuild its snapshots from")
        builder = instantiate(self.source).builder
        for k in indices:
            qp = self.qps[k]
            self.qps[k] = builder.build(qp.t, np.array(qp.q_state), np.array(qp.qd_state), qp.step)[0]
            self.digests[k] = self.qps[k].digest()


def reference_backend(builder) -> str:
    """The backend that drives reference runs: ``exact``, or ``exact-structured`` when the
    builder makes sparse snapshots (``exact`` densifies its matrices) or bounded ones (joint
    limits: its exact per-arm solve)."""
    return "exact-structured" if builder.sparse or getattr(builder, "limits", None) is not None else "exact"


def _exact_solutions(qps: list[QPSnapshot]) -> tuple[np.ndarray, np.ndarray]:
    """The exact solutions by an LU of the KKT matrix, independent of the rollout's Schur route:
    dense (``exact-lu``) for dense snapshots, SuperLU (``exact-sparse``) for sparse ones."""
    if qps and qps[0].has_inequalities:  # no closed form: qpbench.analysis.inequality_reference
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

    return inequality_reference(qps)


def reference_sequence(
    problem: Problem,
    steps: int | None = None,
    cache_dir: str | Path | None = None,
    progress: Callable[[str, int], Callable[[int], None]] | None = None,
) -> ReferenceSequence:
    """The QPs of steps ``0..steps`` of ``problem`` in closed loop with the exact solution
    (:func:`reference_backend`), with their exact solutions (``exact-lu``); read from / written to ``cache_dir`` when given.

    ``progress(label, total)`` -> ``tick(k)`` (``tick(-1)`` at the end) follows the closed loop
    that records the sequence (label ``reference``) or the rebuilding of a cached one
    (``reference (cache)``)."""
    total = problem.steps + 1 if steps is None else min(steps, problem.steps) + 1
    cache_file = None
    if cache_dir is not None:
        cache_file = (
            Path(cache_dir)
            / "sequences"
            / f"{problem.name}-{problem.hash[:16]}-{steps if steps is not None else 'all'}.npz"
        )
        if cache_file.is_file():
            tick = progress("reference (cache)", total) if progress else None
            try:
                return _load_cached(problem, cache_file, tick)
            except (OSError, ValueError, KeyError):
                pass  # a damaged cache entry is rebuilt below
            finally:
                if tick is not None:
                    tick(-1)
    qps: list[QPSnapshot] = []
    instance = instantiate(problem)
    reference = reference_backend(instance.builder)
    tick = progress("reference", total) if progress else None
    run = rollout(
        problem, create_backend(reference), instance=instance, steps=steps, on_qp=qps.append, noise=None, on_step=tick
    )
    if tick is not None:
        tick(-1)
    if run.status == INFEASIBLE and problem.limits is not None and problem.limits.task == "hard":
        # a hard limited task: its QPs along the soft form's states (qpbench.analysis.infeasibility)
        qps, run = hard_sequence(problem, steps, reference)
    if not run.completed:
        raise NoReferenceError(
            f"{problem.name}: the open loop has no reference sequence: the {reference} backend's closed-loop run "
            f"stopped at step {run.failed_step} ({run.status}: {run.reason}); the QPs after it do not exist"
        )
    limits = _inequality_reference(qps) if qps and qps[0].has_inequalities else None
    x, y = (limits.x, limits.y_eq) if limits is not None else _exact_solutions(qps)
    sequence = ReferenceSequence(problem.name, problem.hash, problem.period, qps, x, y, source=problem, limits=limits)
    if cache_file is not None:

        def writer(tmp: Path) -> None:
            with open(tmp, "wb") as handle:
                np.savez(
                    handle,
                    hash=np.array(problem.hash),
                    step=np.array([qp.step for qp in qps]),
                    t=np.array([qp.t for qp in qps]),
                    q=np.array([qp.q_state for qp in qps]),
                    qd=np.array([qp.qd_state for qp in qps]),
                    x=x,
                    y=y,
                    **({} if limits is None else limits.arrays()),
                )

        try:
            write_with(cache_file, writer)
        except OSError as exc:
            warnings.warn(
                f"could not write the reference-sequence cache {cache_file} ({exc.strerror or exc}); "
                "the run goes on without it (--cache DIR or --no-cache)",
                stacklevel=2,
            )
    return sequence


def _load_cached(problem: Problem, path: Path, tick: Callable[[int], None] | None = None) -> ReferenceSequence:
    with np.load(path) as data:
        if str(data["hash"]) != problem.hash:
            raise ValueError("hash mismatch")
        builder = instantiate(problem).builder
        qps = []
        for k, t, q, qd in zip(data["step"], data["t"], data["q"], data["qd"]):
            qps.append(builder.build(float(t), q, qd, int(k))[0])
            if tick is not None:
                tick(int(k))
        limits = None
        if qps and qps[0].has_inequalities:
            limits = InequalityReference.from_arrays(data)
        return ReferenceSequence(
            problem.name,
            problem.hash,
            problem.period,
            qps,
            data["x"].copy(),
            data["y"].copy(),
            source=problem,
            limits=limits,
        )


@dataclass
class ReplayResult:
    """Per-step outcome of a replay (arrays of length K); see :mod:`qpbench.analysis.accuracy` for the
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
    #: the reference's status of each step (``solved``, ``infeasible``, ...; qpbench.analysis.inequality_reference), None
    #: for equality-only sequences
    reference_status: list[str] | None = None

    def __getattr__(self, name: str):
        metrics = self.__dict__.get("metrics", {})
        if name in metrics:
            return metrics[name]
        raise AttributeError(name)

    @property
    def equality_residual(self) -> np.ndarray:
        return self.metrics["primal_residual"]


def replay(
    backend: Backend,
    sequence: ReferenceSequence | Sequence[QPSnapshot],
    period: float | None = None,
    keep_solutions: bool = True,
    on_step: Callable[[int], None] | None = None,
) -> ReplayResult:
    """Feed ``sequence`` to ``backend`` in order (set up on the first QP) and measure each step
    against the exact solution; the result is labelled with the backend's ``label``.

    With the backend's ``budget`` setting (:mod:`qpbench.core.budget`), a solve over the step budget
    fails that step and a replay over the run budget stops, its remaining steps recorded as
    failed. A backend without ``capabilities.structure`` is handed each QP without the scheme's
    structure (:meth:`~qpbench.core.qp.QPSnapshot.without_structure`). After the
    replay, a step whose snapshot the backend changed (read-only arrays made writable, or data
    changed around them) is recorded as failed; the snapshots of a
    :class:`ReferenceSequence` are then rebuilt (:meth:`ReferenceSequence.restore`) so that no
    backend changes what the next one sees."""
    if not isinstance(backend, Backend):
        hint = f" (create it: qpbench.create_backend({backend!r}))" if isinstance(backend, str) else ""
        raise TypeError(
            f"replay(): argument 'backend' must be a qpbench Backend{hint}, got {type(backend).__name__} {backend!r:.60}"
        )
    if isinstance(sequence, ReferenceSequence):
        qps, period, x_ref = sequence.qps, sequence.period, sequence.x
    else:
        if isinstance(sequence, (str, bytes)) or not isinstance(sequence, Sequence):
            raise TypeError(
                "replay(): argument 'sequence' must be a ReferenceSequence or a list of QPSnapshot, "
                f"got {type(sequence).__name__}"
            )
        qps = list(sequence)
        wrong = next((i for i, qp in enumerate(qps) if not isinstance(qp, QPSnapshot)), None)
        if wrong is not None:
            raise TypeError(
                f"replay(): argument 'sequence' must hold QPSnapshot objects; item {wrong} is a "
                f"{type(qps[wrong]).__name__} ({qps[wrong]!r:.60})"
            )
        x_ref, _ = _exact_solutions(qps)
    if not qps:
        raise ValueError("replay(): argument 'sequence' is empty; a replay needs at least one QP")
    if qps and qps[0].has_inequalities and not backend.capabilities.inequalities:  # labelled, not run
        K = len(qps)
        return ReplayResult(
            backend.label,
            [NOT_APPLICABLE] * K,
            [f"{backend.label} cannot take bounds or inequalities"] * K,
            {name: np.full(K, np.nan) for name in METRICS},
            np.zeros(K, dtype=np.int64),
            np.zeros(K, dtype=np.int64),
            np.full(K, -1, dtype=np.int64),
            0,
            [],
            np.array([qp.step for qp in qps]),
            np.array([qp.t for qp in qps]),
            _reference_status(sequence),
        )
    structured = backend.capabilities.structure
    handed = qps if structured else [qp.without_structure() for qp in qps]  # (the arrays shared)
    K = len(qps)
    metrics = {name: np.full(K, np.nan) for name in METRICS}
    solve_ns = np.zeros(K, dtype=np.int64)
    convert_ns = np.zeros(K, dtype=np.int64)
    iterations = np.full(K, -1, dtype=np.int64)
    status, reasons, solutions = [], [], []
    watchdog = Watchdog(backend.budget)
    if isinstance(sequence, ReferenceSequence):
        sequence.seal()
    stopped: str | None = None
    with watchdog:  # (the setup counts against the run budget)
        start = time.perf_counter_ns()
        setup_error = guarded_setup(backend, Dimensions.of(handed[0], period), handed[0], watchdog)
        setup_time = time.perf_counter_ns() - start
        for k, qp in enumerate(qps):
            if stopped is None and k and watchdog.expired():
                stopped = watchdog.budget.run_message(k)
            if stopped is not None:
                sol = Solution(None, FAILED, reason=stopped)
            elif setup_error is not None:
                sol = Solution(None, FAILED, reason=setup_error)
            else:
                sol = guarded_solve(backend, handed[k], watchdog)
            if keep_solutions:
                solutions.append(sol)
            status.append(sol.status)
            reasons.append(sol.reason)
            solve_ns[k], convert_ns[k] = sol.solve_time_ns, sol.convert_time_ns
            if sol.iterations is not None:
                iterations[k] = sol.iterations
            for name, value in accuracy(qp, sol, x_ref[k]).items():
                metrics[name][k] = value
            if on_step is not None:
                on_step(k)
    if isinstance(sequence, ReferenceSequence):
        changed = sequence.verify()
        for k in changed:
            status[k] = FAILED
            reasons[k] = "the backend changed this step's QP in place (found after the replay; the QP was rebuilt)"
            for name in metrics:
                metrics[name][k] = np.nan
        sequence.restore(changed)
    return ReplayResult(
        backend.label,
        status,
        reasons,
        metrics,
        solve_ns,
        convert_ns,
        iterations,
        setup_time,
        solutions,
        np.array([qp.step for qp in qps]),
        np.array([qp.t for qp in qps]),
        _reference_status(sequence),
    )


def _reference_status(sequence) -> list[str] | None:
    """The reference's per-step statuses of a sequence with bounds (None otherwise)."""
    limits = getattr(sequence, "limits", None)
    return list(limits.status) if limits is not None else None


def driving_problem(problem):
    """The soft form of a hard limited ``problem`` (``limits.task = "soft"``, ``weight =``
    :data:`DRIVER_WEIGHT`), whose closed loop drives the open loop's states (module docstring);
    None for a problem without limits or with a soft task."""
    limits = problem.limits
    if limits is None or limits.task != "hard":
        return None
    spec = replace(problem.spec, limits=replace(limits, task="soft", weight=DRIVER_WEIGHT))
    return Problem(spec, f"{problem.source} (soft form, w = {DRIVER_WEIGHT:g}, driving the states)")


def hard_sequence(problem, steps: int | None, backend: str) -> tuple[list[QPSnapshot], object]:
    """The hard QPs of ``problem`` at the states of its soft form's closed loop (module
    docstring), driven by ``backend``; returns the snapshots and the driving rollout."""
    driver = driving_problem(problem)
    if driver is None:
        raise ValueError(f"{problem.name}: not a hard limited task; no soft form drives it")
    states: list[QPSnapshot] = []
    run = rollout(driver, create_backend(backend), steps=steps, on_qp=states.append, noise=None)
    builder = instantiate(problem).builder
    qps = [builder.build(qp.t, qp.q_state, qp.qd_state, qp.step)[0] for qp in states]
    return qps, run
