"""Open-loop replay: every backend fed the same QP sequence in order, each step compared with the
exact solution.

The reference sequence is the QPs the exact backend met in closed loop. It holds what rebuilds
each step, its state ``(t, q, qd)``, and the exact solutions, not the snapshots
(:class:`RebuiltQPs`: a step's QP is built from its state when a replay reaches it, building is
deterministic, so it is the same to the bit; 0.8 kB a step instead of 22 kB on the pentagram).
It is cached on disk, keyed by the resolved problem's hash, with the same content. Each backend
is set up once, on the first QP, as in a rollout.
"""

from __future__ import annotations

import operator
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
from qpbench.analysis.violations import describe_violation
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
from qpbench.core.arguments import check_folder, check_steps
from qpbench.core.atomic import write_with
from qpbench.core.budget import Watchdog
from qpbench.core.datafile import DataFileError, read_npz
from qpbench.core.errors import QPBenchError
from qpbench.core.names import path_under
from qpbench.core.qp import QPSnapshot, all_finite
from qpbench.core.resources import dense_solver_reason
from qpbench.core.status import SOLVED, STATUSES
from qpbench.engine.admission import Admission
from qpbench.engine.simulate import NOT_APPLICABLE, rollout
from qpbench.model.collision import coupled_rows_reason, couples_arms
from qpbench.model.instance import instantiate
from qpbench.spec.problem import Problem


def default_cache_dir() -> Path:
    """``$QPBENCH_CACHE``, else ``~/.cache/qpbench``."""
    return Path(os.environ.get("QPBENCH_CACHE", Path.home() / ".cache" / "qpbench"))


class NoReferenceError(QPBenchError):
    """The open loop has no reference sequence: the exact backend's closed-loop run stopped."""


class RebuiltQPs(Sequence):
    """The QPs of a sequence as what rebuilds them: each step's time ``t`` (s), index ``step`` and
    state ``q`` (rad), ``qd`` (rad/s), built by ``problem``'s builder when asked for (the last one
    kept, so that a replay's setup and its first step, or a step read twice in a row, share it).

    Nothing a backend does to a snapshot it is handed reaches another step's: each is built
    anew; :meth:`renew` gives the builder up for a fresh one, whose shared arrays (``P``, the arm
    groups) are as built (after a backend changed them)."""

    def __init__(self, problem: Problem, t: np.ndarray, step: np.ndarray, q: np.ndarray, qd: np.ndarray) -> None:
        self.problem = problem
        self.t, self.step = np.asarray(t, dtype=float), np.asarray(step, dtype=np.int64)
        self.q, self.qd = np.asarray(q, dtype=float), np.asarray(qd, dtype=float)
        for array in (self.t, self.step, self.q, self.qd):
            array.setflags(write=False)
        self._builder = None
        self._last: tuple[int, QPSnapshot] | None = None

    def __len__(self) -> int:
        return len(self.t)

    def __getitem__(self, k):
        if isinstance(k, slice):
            return [self[i] for i in range(*k.indices(len(self)))]
        k = operator.index(k)
        if k < 0:
            k += len(self)
        if not 0 <= k < len(self):
            raise IndexError(f"step {k} is not in this sequence of {len(self)} steps")
        if self._last is not None and self._last[0] == k:
            return self._last[1]
        if self._builder is None:
            self._builder = instantiate(self.problem).builder
        # (writable copies, as the closed loop's state is: the kernels compiled for the closed loop
        # build it, not a second compilation of each for read-only arrays on a first run)
        qp = self._builder.build(float(self.t[k]), self.q[k].copy(), self.qd[k].copy(), int(self.step[k]))[0]
        self._last = (k, qp)
        return qp

    def renew(self) -> None:
        """Build the next QPs with a fresh builder (of a fresh instance of the problem)."""
        self._builder, self._last = None, None


class _States:
    """``on_qp`` of the reference loop: the state of each QP (copied: the snapshot itself is not
    held) and, for QPs of equalities only, its exact solution, solved as it comes
    (:func:`_exact_solutions`' rule)."""

    def __init__(self) -> None:
        self.t, self.step, self.q, self.qd, self.x, self.y = [], [], [], [], [], []
        self.inequalities: bool | None = None
        self.checker = None

    def __call__(self, qp: QPSnapshot) -> None:
        self.t.append(qp.t)
        self.step.append(qp.step)
        self.q.append(np.array(qp.q_state))
        self.qd.append(np.array(qp.qd_state))
        if self.inequalities is None:
            self.inequalities = qp.has_inequalities
            self.checker = None if self.inequalities else create_backend("exact-sparse" if qp.is_sparse else "exact-lu")
        if not self.inequalities:
            sol = self.checker.solve(qp, self.checker.prepare(qp))
            self.x.append(sol.x)
            self.y.append(sol.y_eq if sol.y_eq is not None else np.zeros(0))

    def sequence(self, problem: Problem) -> RebuiltQPs:
        """The QPs recorded, as :class:`RebuiltQPs` of ``problem``."""
        n = len(self.q[0]) if self.q else 0
        q = np.array(self.q).reshape(len(self.q), n)
        qd = np.array(self.qd).reshape(len(self.qd), n)
        return RebuiltQPs(problem, np.array(self.t, dtype=float), np.array(self.step, dtype=np.int64), q, qd)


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
    qps: Sequence[QPSnapshot]  # a list, or RebuiltQPs (what reference_sequence makes)
    x: np.ndarray  # (K, n) exact primal
    y: np.ndarray  # (K, p) exact equality duals
    source: Problem | None = None  # the problem, to rebuild a snapshot from its state
    digests: list[int] | None = None
    limits: Any = None  # steps with bounds: their qpbench.analysis.inequality_reference.InequalityReference

    def __len__(self) -> int:
        return len(self.qps)

    @property
    def rebuilt(self) -> bool:
        """Whether the QPs are built as they are read (:class:`RebuiltQPs`): nothing held to seal,
        :func:`replay` checks each step as it goes."""
        return isinstance(self.qps, RebuiltQPs)

    def seal(self) -> None:
        """Record the content digest of every snapshot held (:meth:`QPSnapshot.digest`)."""
        if self.digests is None:
            self.digests = [] if self.rebuilt else [qp.digest() for qp in self.qps]

    def verify(self) -> list[int]:
        """Indices of the snapshots held whose content changed since :meth:`seal`, or whose
        arrays were made writable again (none for QPs built as they are read)."""
        self.seal()
        if self.rebuilt:
            return []
        return [k for k, qp in enumerate(self.qps) if qp.tampered() is not None or qp.digest() != self.digests[k]]

    def restore(self, indices: list[int]) -> None:
        """Rebuild the snapshots at ``indices`` from the states they were built from (building
        is deterministic: the same QP to the bit), with the builder of a fresh instance of the
        problem: the arrays the old builder shares between snapshots may be what was changed."""
        if not indices:
            return
        if self.rebuilt:
            self.qps.renew()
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
    limits: its exact per-arm solve); with collision rows, which couple arms and which
    ``exact-structured`` does not take (:mod:`qpbench.model.collision`), DAQP's active set (exact to
    round-off on a feasible QP; the sequence's reference is then the inequality reference)."""
    if getattr(getattr(builder, "limits", None), "collision", None) is not None:
        return "qpsolvers:daqp"
    return "exact-structured" if builder.sparse or getattr(builder, "limits", None) is not None else "exact"


def _exact_solutions(qps: Sequence[QPSnapshot]) -> tuple[np.ndarray, np.ndarray]:
    """The exact solutions by an LU of the KKT matrix, independent of the rollout's Schur route:
    dense (``exact-lu``) for dense snapshots, SuperLU (``exact-sparse``) for sparse ones."""
    if len(qps) and qps[0].has_inequalities:  # no closed form: qpbench.analysis.inequality_reference
        reference = _inequality_reference(qps)
        return reference.x, reference.y_eq
    checker = create_backend("exact-sparse" if len(qps) and qps[0].is_sparse else "exact-lu")
    xs, ys = [], []
    for qp in qps:
        sol = checker.solve(qp, checker.prepare(qp))
        xs.append(sol.x)
        ys.append(sol.y_eq if sol.y_eq is not None else np.zeros(0))
    return np.array(xs), np.array(ys)


def _inequality_reference(qps: Sequence[QPSnapshot]):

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
    if not isinstance(problem, Problem):
        raise TypeError(
            "reference_sequence(): argument 'problem' must be a qpbench Problem (qpbench.load_problem(name)), "
            f"got {type(problem).__name__} {problem!r:.60}"
        )
    check_steps("reference_sequence", steps)
    check_folder("reference_sequence", "cache_dir", cache_dir)
    total = problem.steps + 1 if steps is None else min(steps, problem.steps) + 1
    cache_file = _cache_file(problem, steps, cache_dir)
    cached = _cached_sequence(problem, cache_file, steps, progress, total)
    if cached is not None:
        return cached
    instance = instantiate(problem)
    reference = reference_backend(instance.builder)
    tick = progress("reference", total) if progress else None
    states = _States()  # (the states and exact solutions only: no snapshot is held)
    run = rollout(
        problem, create_backend(reference), instance=instance, steps=steps, on_qp=states, noise=None, on_step=tick
    )
    if tick is not None:
        tick(-1)
    qps = states.sequence(problem)
    if run.status == INFEASIBLE and problem.limits is not None and problem.limits.task == "hard":
        # a hard limited task: its QPs along the soft form's states (qpbench.analysis.infeasibility)
        qps, run = hard_sequence(problem, steps, reference)
    if not run.completed:
        raise NoReferenceError(
            f"{problem.name}: the open loop has no reference sequence: the {reference} backend's closed-loop run "
            f"stopped at step {run.failed_step} ({run.status}: {run.reason}); the QPs after it do not exist"
        )
    limits = _inequality_reference(qps) if len(qps) and qps[0].has_inequalities else None
    if limits is not None:
        x, y = limits.x, limits.y_eq
    elif states.inequalities is False and len(states.x) == len(qps):  # (solved as they came)
        x, y = np.array(states.x), np.array(states.y)
    else:
        x, y = _exact_solutions(qps)
    sequence = ReferenceSequence(problem.name, problem.hash, problem.period, qps, x, y, source=problem, limits=limits)
    if cache_file is not None:
        _write_cache(cache_file, problem, qps, x, y, limits)
    return sequence


def _cache_file(problem: Problem, steps: int | None, cache_dir: str | Path | None) -> Path | None:
    """The cache entry of ``problem``'s reference sequence of ``steps`` under ``cache_dir`` (None
    without a cache)."""
    if cache_dir is None:
        return None
    name = f"{problem.name}-{problem.hash[:16]}-{steps if steps is not None else 'all'}.npz"
    return path_under(Path(cache_dir) / "sequences", name)


def _cached_sequence(problem: Problem, cache_file: Path | None, steps, progress, total: int):
    """The cached reference sequence, checked (:func:`_load_cached`), or None when there is none or
    it is damaged (a warning: it is rebuilt and rewritten)."""
    if cache_file is None or not cache_file.is_file():
        return None
    tick = progress("reference (cache)", total) if progress else None
    try:
        return _load_cached(problem, cache_file, steps, tick)
    except DataFileError as exc:  # a damaged entry is rebuilt (and rewritten)
        warnings.warn(f"a damaged reference-sequence cache entry, rebuilt: {exc}", stacklevel=3)
        return None
    finally:
        if tick is not None:
            tick(-1)


def _write_cache(cache_file: Path, problem: Problem, qps, x, y, limits) -> None:
    """Write the sequence's states and solutions to ``cache_file`` (atomically); a warning when it
    cannot be written (the run goes on)."""

    def writer(tmp: Path) -> None:
        with open(tmp, "wb") as handle:
            extra = {} if limits is None else limits.arrays()
            np.savez(handle, hash=np.array(problem.hash), step=qps.step, t=qps.t, q=qps.q, qd=qps.qd, x=x, y=y, **extra)

    try:
        write_with(cache_file, writer)
    except OSError as exc:
        warnings.warn(
            f"could not write the reference-sequence cache {cache_file} ({exc.strerror or exc}); "
            "the run goes on without it (--cache DIR or --no-cache)",
            stacklevel=3,
        )


#: Steps of a cache entry whose KKT conditions are checked against the rebuilt QPs (evenly spread,
#: first and last included), and the relative tolerance they must meet: the reference solutions
#: are exact (an LU of the KKT matrix, about 1e-12) or certified by their own KKT error
#: (:mod:`qpbench.analysis.inequality_reference`), so 1e-6 is met by any true
#: reference by orders of magnitude and missed by any other answer.
CACHE_SAMPLE = 8
CACHE_TOLERANCE = 1e-6

#: How far (rad, rad/s) a cache entry's initial state may lie from the problem's and still be its
#: sequence. The start is computed (inverse kinematics for ``initial.mode = "ik"``) and its last bits
#: depend on the process's floating-point path (import order, BLAS kernels): a CLI run and a library
#: process were measured 1.0e-17 rad apart. 1e-12 is four orders above that round-off and far below
#: any start a user would call another one (the smallest change the tests make is 1e-9 rad).
CACHE_START_TOLERANCE = 1e-12


def _cache_schema(limited: bool) -> dict:
    """The arrays of a cache entry: ``K`` steps of ``N`` joints, ``n`` unknowns, ``p`` equality
    duals, and, with bounds, the reference of :class:`InequalityReference` (``r`` rows of ``G``)."""
    schema = {
        "hash": ("U", ()),
        "step": ("i", ("K",)),
        "t": ("f", ("K",)),
        "q": ("f", ("K", "N")),
        "qd": ("f", ("K", "N")),
        "x": ("f", ("K", "n")),
        "y": ("f", ("K", "p")),
    }
    if limited:
        schema.update(
            {
                "ref_x": ("f", ("K", "n")),
                "ref_y_eq": ("f", ("K", "p")),
                "ref_y_box": ("f", ("K", "n")),
                "ref_y_ineq": ("f", ("K", "r")),
                "ref_active_box": ("i", ("K", "n")),
                "ref_active_ineq": ("b", ("K", "r")),
                "ref_disagreement": ("f", ("K",)),
                "ref_kkt_error": ("f", ("K",)),
                "ref_kkt_bound": ("f", ("K",)),
                "ref_status": ("U", ("K",)),
                "ref_chosen": ("U", ("K",)),
            }
        )
    return schema


def _load_cached(
    problem: Problem, path: Path, steps: int | None = None, tick: Callable[[int], None] | None = None
) -> ReferenceSequence:
    """The cached reference sequence of ``problem`` at ``path``, checked before it is believed:
    the arrays against :func:`_cache_schema` with the problem's step count (so a header claiming
    millions of steps is refused before anything is read or built), the hash, the step indices,
    times and initial state, the shapes against the rebuilt QPs, and the KKT conditions of
    :data:`CACHE_SAMPLE` steps (:func:`_check_reference`). Raises
    :class:`~qpbench.core.datafile.DataFileError` when any of them fails."""
    instance = instantiate(problem)
    builder = instance.builder
    K = (instance.steps if steps is None else min(int(steps), instance.steps)) + 1
    limited = getattr(builder, "limits", None) is not None
    data = read_npz(path, _cache_schema(limited), sizes={"K": K, "N": len(instance.q0)})
    if str(data["hash"][()]) != problem.hash:
        raise DataFileError(f"{path}: holds the sequence of another problem hash")
    if not np.array_equal(data["step"], np.arange(K)) or not np.allclose(data["t"], np.arange(K) * problem.period):
        raise DataFileError(f"{path}: its steps and times are not 0..{K - 1} at the period {problem.period:g} s")
    off = float(np.abs(np.concatenate([data["q"][0] - instance.q0, data["qd"][0] - instance.qd0])).max())
    if not off <= CACHE_START_TOLERANCE:  # (NaN is never within it)
        raise DataFileError(
            f"{path}: its initial state is not the problem's (off by {off:.3g}, "
            f"more than {CACHE_START_TOLERANCE:g} rad or rad/s)"
        )
    if not (all_finite(data["q"]) and all_finite(data["qd"])):
        raise DataFileError(f"{path}: its states hold NaN or inf")
    qps = RebuiltQPs(problem, data["t"].copy(), data["step"].copy(), data["q"].copy(), data["qd"].copy())
    first = builder.build(float(data["t"][0]), data["q"][0], data["qd"][0], 0)[0]
    if tick is not None:
        tick(K - 1)
    if data.sizes["n"] != first.n or data.sizes["p"] != first.n_eq or (limited and data.sizes["r"] != first.n_ineq):
        raise DataFileError(f"{path}: its solutions do not have the sizes of the problem's QPs")
    limits = InequalityReference.from_arrays(data) if limited else None
    sequence = ReferenceSequence(
        problem.name,
        problem.hash,
        problem.period,
        qps,
        data["x"].copy(),
        data["y"].copy(),
        source=problem,
        limits=limits,
    )
    wrong = _check_reference(sequence)
    if wrong is not None:
        raise DataFileError(f"{path}: {wrong}")
    return sequence


def _check_reference(sequence: ReferenceSequence) -> str | None:
    """What is wrong with the reference solutions of ``sequence`` at :data:`CACHE_SAMPLE` evenly
    spread steps, or None: the KKT conditions of each (with the bound and row duals of an
    :class:`InequalityReference`, at the steps it solved), stationarity
    ``||P x + q + A'y + G'y_ineq + y_box|| <= tol max(1, ||q||)``, ``||A x - b|| <= tol max(1, ||b||)``
    and the bounds and rows met to ``tol`` (:data:`CACHE_TOLERANCE`, relative)."""
    K = len(sequence)
    limits = sequence.limits
    for k in np.unique(np.linspace(0, K - 1, min(K, CACHE_SAMPLE)).round().astype(int)):
        qp, x, y = sequence.qps[k], sequence.x[k], sequence.y[k]
        if limits is not None and limits.status[k] != SOLVED:
            continue  # (an infeasible or disputed step has no solution to check)
        if not (all_finite(x) and all_finite(y)):
            return f"the reference of step {k} holds NaN or inf"
        gradient = qp.P @ x + qp.q
        if qp.A is not None:
            gradient = gradient + qp.A.T @ y
            if not qp.equality_residual(x) <= CACHE_TOLERANCE * max(1.0, float(np.max(np.abs(qp.b)))):
                return f"the reference of step {k} does not meet A x = b"
        if limits is not None:
            if qp.G is not None:
                gradient = gradient + qp.G.T @ limits.y_ineq[k]
            if qp.lb is not None or qp.ub is not None:
                gradient = gradient + limits.y_box[k]
            if describe_violation(qp, x, CACHE_TOLERANCE) is not None:
                return f"the reference of step {k} breaks its bounds"
        if not float(np.max(np.abs(gradient))) <= CACHE_TOLERANCE * max(1.0, float(np.max(np.abs(qp.q)))):
            return f"the reference of step {k} is not stationary (KKT residual {float(np.max(np.abs(gradient))):.3g})"
    return None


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


#: The arrays of a :class:`ReplayResult` in a data file (``K`` steps; each accuracy metric as
#: ``metric_<name>``); its texts (statuses, reasons) are JSON (:func:`replay_arrays`).
REPLAY_SCHEMA = {
    "solve_time_ns": ("i", ("K",)),
    "convert_time_ns": ("i", ("K",)),
    "iterations": ("i", ("K",)),
    "step": ("i", ("K",)),
    "t": ("f", ("K",)),
    **{f"metric_{name}": ("f", ("K",)) for name in METRICS},
}


def replay_arrays(result: ReplayResult) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """``result`` as arrays (:data:`REPLAY_SCHEMA`) and JSON fields, for a data file; the
    solutions it kept are not saved (:func:`replay_from_arrays` is the inverse)."""
    arrays = {name: np.asarray(getattr(result, name)) for name in REPLAY_SCHEMA if not name.startswith("metric_")}
    arrays.update({f"metric_{name}": np.asarray(result.metrics[name], dtype=float) for name in METRICS})
    fields = {
        "solver": result.solver,
        "status": [str(v) for v in result.status],
        "reasons": [str(v) for v in result.reasons],
        "setup_time_ns": int(result.setup_time_ns),
        "reference_status": None if result.reference_status is None else [str(v) for v in result.reference_status],
    }
    return arrays, fields


def replay_from_arrays(data, fields: Any) -> ReplayResult:
    """The :class:`ReplayResult` of arrays read against :data:`REPLAY_SCHEMA` and the JSON
    ``fields`` of :func:`replay_arrays`; raises :class:`~qpbench.core.datafile.DataFileError` when
    they do not fit (a field missing or of the wrong type, a status list of another length, an
    unknown status)."""
    K = data.sizes["K"]
    if not isinstance(fields, dict) or set(fields) != {
        "solver",
        "status",
        "reasons",
        "setup_time_ns",
        "reference_status",
    }:
        raise DataFileError("the replay's fields are not solver, status, reasons, setup_time_ns, reference_status")
    lists = [fields["status"], fields["reasons"]]
    if fields["reference_status"] is not None:
        lists.append(fields["reference_status"])
    if not isinstance(fields["solver"], str) or not all(
        isinstance(v, list) and len(v) == K and all(isinstance(e, str) for e in v) for v in lists
    ):
        raise DataFileError(f"the replay's statuses and reasons are not {K} strings each")
    if not set(fields["status"]) <= {*STATUSES, NOT_APPLICABLE}:
        raise DataFileError(f"the replay has unknown statuses {sorted(set(fields['status']) - set(STATUSES))}")
    setup = fields["setup_time_ns"]
    if not isinstance(setup, int) or isinstance(setup, bool):
        raise DataFileError(f"the replay's setup_time_ns is {setup!r}")
    return ReplayResult(
        fields["solver"],
        fields["status"],
        fields["reasons"],
        {name: data[f"metric_{name}"] for name in METRICS},
        data["solve_time_ns"],
        data["convert_time_ns"],
        data["iterations"],
        setup,
        [],
        data["step"],
        data["t"],
        fields["reference_status"],
    )


def replay(
    backend: Backend,
    sequence: ReferenceSequence | Sequence[QPSnapshot],
    period: float | None = None,
    keep_solutions: bool = True,
    on_step: Callable[[int], None] | None = None,
    admission: Admission | None = None,
) -> ReplayResult:
    """Feed ``sequence`` to ``backend`` in order (set up on the first QP) and measure each step
    against the exact solution; the result is labelled with the backend's ``label``.

    ``admission`` (the harness's, made once before any loop: :func:`qpbench.engine.admission.admit_replay`)
    is taken as it is; None: the QPs decide it here (inequalities, coupled rows, a dense solve's
    memory); one not admitted gets every step ``not-applicable`` with the reason. With a ``budget``
    (:mod:`qpbench.core.budget`), a solve over the step budget fails that step and a replay over the
    run budget stops, its remaining steps failed. A backend without ``capabilities.structure`` is
    handed each QP without the scheme's structure. A step whose snapshot the backend changed is
    recorded failed; a :class:`ReferenceSequence`'s are rebuilt (:meth:`ReferenceSequence.restore`)."""
    qps, period, x_ref = _replay_inputs(backend, sequence, period)
    refused = _replay_refusal(backend, qps, sequence) if admission is None else admission.reason  # labelled, not run
    if refused is not None:
        return _refused_replay(backend, qps, sequence, refused)
    structured = backend.capabilities.structure
    K = len(qps)
    metrics = {name: np.full(K, np.nan) for name in METRICS}
    solve_ns, convert_ns, iterations = np.zeros(K, np.int64), np.zeros(K, np.int64), np.full(K, -1, np.int64)
    status, reasons, solutions = [], [], []
    watchdog = Watchdog(backend.budget)
    rebuilt = isinstance(sequence, ReferenceSequence) and sequence.rebuilt
    if isinstance(sequence, ReferenceSequence):
        sequence.seal()
    first = qps[0] if structured else qps[0].without_structure()  # (the arrays shared)
    sealed = qps[0].digest() if rebuilt else None  # (with the arrays the builder shares)
    changed: list[int] = []
    stopped: str | None = None  # (why the run budget stopped the replay)
    with watchdog:  # (the setup counts against the run budget)
        start = time.perf_counter_ns()
        setup_error = guarded_setup(backend, Dimensions.of(first, period), first, watchdog)
        setup_time = time.perf_counter_ns() - start
        for k in range(K):
            qp = qps[k]
            handed = qp if structured else qp.without_structure()
            before = qp.content() if rebuilt else None
            if stopped is None and k and watchdog.expired():
                stopped = watchdog.budget.run_message(k)
            if stopped is not None:
                sol = Solution(None, FAILED, reason=stopped)
            elif setup_error is not None:
                sol = Solution(None, FAILED, reason=setup_error)
            else:
                sol = guarded_solve(backend, handed, watchdog)
            if keep_solutions:
                solutions.append(sol)
            status.append(sol.status)
            reasons.append(sol.reason)
            solve_ns[k], convert_ns[k] = sol.solve_time_ns, sol.convert_time_ns
            if sol.iterations is not None:
                iterations[k] = sol.iterations
            for name, value in accuracy(qp, sol, x_ref[k]).items():
                metrics[name][k] = value
            if rebuilt and (qp.tampered() is not None or handed.tampered() is not None or qp.content() != before):
                changed.append(k)  # (the step's own arrays: the next steps are built afresh)
            if on_step is not None:
                on_step(k)
    if rebuilt and qps[0].digest() != sealed:  # the arrays every step shares (P, the groups) changed
        changed = list(range(K))
    _fail_changed(sequence, changed, status, reasons, metrics)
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
        *steps_and_times(qps),
        _reference_status(sequence),
    )


def _fail_changed(sequence, changed: list[int], status: list, reasons: list, metrics: dict) -> None:
    """Fail the steps whose QP the backend changed in place (``changed``, and those a
    :class:`ReferenceSequence` finds by its own check), and rebuild them for the next backend."""
    if not isinstance(sequence, ReferenceSequence):
        return
    changed = sorted({*changed, *sequence.verify()})
    for k in changed:
        status[k] = FAILED
        reasons[k] = "the backend changed this step's QP in place (found after the replay; the QP was rebuilt)"
        for name in metrics:
            metrics[name][k] = np.nan
    sequence.restore(changed)


def steps_and_times(qps: Sequence[QPSnapshot]) -> tuple[np.ndarray, np.ndarray]:
    """The step indices and times (s) of a sequence's QPs (read from the states of
    :class:`RebuiltQPs`, without building them)."""
    if isinstance(qps, RebuiltQPs):
        return np.array(qps.step), np.array(qps.t)
    return np.array([qp.step for qp in qps]), np.array([qp.t for qp in qps])


def _replay_inputs(backend, sequence, period):
    """``(qps, period, x_ref)`` of a replay's arguments, checked (a Backend, a non-empty
    ReferenceSequence or list of QPSnapshot; the exact solutions computed for a plain list)."""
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
    return qps, period, x_ref


def _replay_refusal(backend: Backend, qps: list[QPSnapshot], sequence) -> str | None:
    """Why ``backend`` cannot take the sequence (inequalities, coupled rows, a dense solve's memory), or None."""
    refused = None
    if qps and qps[0].has_inequalities and not backend.capabilities.inequalities:
        refused = f"{backend.label} cannot take bounds or inequalities"
    elif qps and couples_arms(qps[0]) and not backend.capabilities.coupled_rows:  # qpbench.model.collision
        refused = coupled_rows_reason(backend)
    elif backend.densifies and isinstance(sequence, ReferenceSequence) and sequence.source is not None:
        refused = dense_solver_reason(sequence.source, backend.label)  # (qpbench.core.resources)
    return refused


def _refused_replay(backend: Backend, qps: list[QPSnapshot], sequence, refused: str) -> ReplayResult:
    """The labelled not-applicable replay (every step ``not-applicable`` with the reason)."""
    K = len(qps)
    return ReplayResult(
        backend.label,
        [NOT_APPLICABLE] * K,
        [refused] * K,
        {name: np.full(K, np.nan) for name in METRICS},
        np.zeros(K, dtype=np.int64),
        np.zeros(K, dtype=np.int64),
        np.full(K, -1, dtype=np.int64),
        0,
        [],
        *steps_and_times(qps),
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


def hard_sequence(problem, steps: int | None, backend: str) -> tuple[RebuiltQPs, object]:
    """The hard QPs of ``problem`` at the states of its soft form's closed loop (module
    docstring), driven by ``backend``; returns the QPs (:class:`RebuiltQPs` of ``problem``) and
    the driving rollout."""
    driver = driving_problem(problem)
    if driver is None:
        raise ValueError(f"{problem.name}: not a hard limited task; no soft form drives it")
    states = _States()
    states.inequalities = True  # (its own QPs are not the sequence's: nothing to solve as they come)
    run = rollout(driver, create_backend(backend), steps=steps, on_qp=states, noise=None)
    return states.sequence(problem), run
