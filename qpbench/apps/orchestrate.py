"""One run of qpbench as data: a :class:`RunSpec` goes in, :func:`execute` runs it, a
:class:`RunResult` comes out.

Every front end runs through :func:`execute`: ``qpbench run`` (one spec, written to its output
directory), each cell of ``qpbench robustness`` (one spec per noise model, channel and amplitude,
closed loop) and of ``qpbench sweep`` (one spec per cell, closed loop), and the library
(:func:`run`, exported as ``qpbench.run``). The loop is one plain function, in the manner of
qpbenchmark's ``run``: for each solver of the spec, its closed-loop rollout
(:func:`qpbench.engine.harness.closed_loop`) and its open-loop replays
(:func:`qpbench.engine.harness.open_loop`), each guarded and, with an output directory, checkpointed so
that an interrupted run resumes; then the theory-vs-measured rows of the noise-tolerant solvers,
the solvers' metadata, and, with an output directory, the report (:mod:`qpbench.report`).

The walk from ``--solvers`` to a backend is a straight line down the layers:
:mod:`qpbench.cli` -> :mod:`qpbench.engine.solver_config` (the entries) -> :mod:`qpbench.apps.orchestrate`
-> :mod:`qpbench.engine.harness` -> :mod:`qpbench.engine.solver_config` (``SolverEntry.create``) ->
:mod:`qpbench.backends` -> the backend's module.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from threadpoolctl import threadpool_limits

from qpbench.analysis.theory import RANDOM_MODELS, theory_row
from qpbench.analysis.verdict import NOT_TRACKED
from qpbench.analysis.warm_start import active_set_changes
from qpbench.apps.settings_groups import settings_group_rows
from qpbench.backends import backend_version
from qpbench.core.catalogue import MODES
from qpbench.core.channel import ChannelSettings
from qpbench.core.compile_clock import compile_record, compile_since
from qpbench.core.errors import QPBenchError
from qpbench.core.heap import arrow_pool, frozen, release
from qpbench.core.records import Rollout, auto_record_every
from qpbench.core.resources import MemoryEstimate, check_run_memory, current_rss, dense_solver_reason, peak_rss
from qpbench.core.status import ITERATION_LIMIT, NOT_APPLICABLE, SOLVED
from qpbench.engine.admission import AdmittedEntry, admit_entries, resolve_noise
from qpbench.engine.harness import (
    Guard,
    OpenLoopRun,
    closed_loop,
    load_replay,
    load_rollout,
    open_loop,
    timer_overhead_ns,
)
from qpbench.engine.limit_cost import COST_BACKEND, limit_costs
from qpbench.engine.preflight import check_collision_work
from qpbench.engine.replay import NoReferenceError, default_cache_dir, reference_sequence, steps_and_times
from qpbench.engine.rundir import Checkpoints, OutputDirectory, OutputDirectoryError
from qpbench.engine.simulate import failed_rollout, rollout
from qpbench.engine.solver_config import SolverEntry, resolve_solvers
from qpbench.model.arms import build_arms
from qpbench.model.instance import instantiate
from qpbench.report.run import RolloutRecord, as_records, open_loop_table, render, summary_frame, write_run
from qpbench.spec.problem import Problem, check_unique_overrides, load_problem

#: Status of a rollout an interrupt (Ctrl-C) stopped before it finished.
INTERRUPTED = "interrupted"
#: ``RunSpec.cache``: the reference-sequence cache of :func:`qpbench.engine.replay.default_cache_dir`.
DEFAULT_CACHE = "default"
#: The noise models with a theory row: the closed forms (Theorems 2-3) and the bound (Theorem 4).
THEORY_MODELS = ("constant", "linear", *RANDOM_MODELS)
#: Statuses of a closed-loop rollout that are not failures.
CLOSED_OK = (SOLVED, NOT_APPLICABLE)

#: ``progress(label, total)`` -> ``tick(k)``: called once per rollout with its number of steps;
#: ``tick(k)`` after each step, ``tick(-1)`` when the rollout ends.
Progress = Callable[[str, int], Callable[[int], None]]


def _stderr(message: str) -> None:
    print(message, file=sys.stderr)


@dataclass(frozen=True)
class RunSpec:
    """Everything that determines one run.

    Attributes:
        problem: the problem (:func:`qpbench.load_problem`), overrides and seed applied.
        solvers: the solver entries (:func:`qpbench.engine.solver_config.resolve_solvers`), in order.
        mode: ``closed-loop``, ``open-loop`` or ``both``.
        guard: time budgets and process isolation of every rollout and replay.
        threads: BLAS/OpenMP threads (threadpoolctl) and the thread count recorded per solver.
        steps: open loop only: replay steps ``0..steps`` of the reference sequence (None: all).
        record_every: keep every n-th step of the per-arm and per-joint records (``arms.parquet``,
            with each joint's extremes) and of the open loop's accuracy metrics; None (the default):
            :func:`qpbench.core.records.auto_record_every`, about
            :data:`qpbench.core.records.RECORD_STEPS` steps a rollout; 1: every step. The team's
            per-step scalars (``steps.parquet``) and the summaries keep every step. The value used
            is recorded in ``run.json``.
        cache: the open loop's reference-sequence cache directory, :data:`DEFAULT_CACHE`
            (``$QPBENCH_CACHE`` or ``~/.cache/qpbench``), or None for none.
        out: the output directory (records, tables, ``report.md``), or None to write nothing.
        force: replace ``out`` even when it holds another problem's output or foreign files.
        noise: the closed loop's noise: ``"problem"`` (the problem's own ``[noise]``), a
            :class:`qpbench.core.noise.NoiseSetting` (a robustness cell), or None.
        theory: compute the theory-vs-measured rows (:mod:`qpbench.analysis.theory`) of the ``ntznn`` and
            ``znn`` solvers with linear activation when the noise is on the dynamics channel.
        limit_costs: for a problem with joint limits and a closed loop, what each limit type costs
            (:func:`qpbench.engine.limit_cost.limit_costs`: closed loops of ``exact-structured``
            without each type, one per type), recorded as ``limit_costs.csv``.
        settings_groups: open loop: qpbenchmark's settings groups whose success rates and
            shifted geometric means are reported (:mod:`qpbench.apps.settings_groups`; ``default``
            judges the run's replays, each other group replays the sequence again at its settings).

    The seeds of every random draw are the problem's (``problem.seed``; the noise model's own
    ``seed``), recorded in the result's metadata.
    """

    problem: Problem
    solvers: tuple[SolverEntry, ...]
    mode: str = "both"
    guard: Guard = field(default_factory=Guard)
    threads: int = 1
    steps: int | None = None
    record_every: int | None = None
    cache: str | Path | None = DEFAULT_CACHE
    out: Path | None = None
    force: bool = False
    noise: Any = "problem"
    theory: bool = True
    limit_costs: bool = True
    settings_groups: tuple[str, ...] = ("default",)

    def __post_init__(self) -> None:
        object.__setattr__(self, "solvers", tuple(self.solvers))
        if self.out is not None:
            object.__setattr__(self, "out", Path(self.out))
        if self.mode not in MODES:
            raise QPBenchError(f"mode must be one of {list(MODES)}, got {self.mode!r}")
        if self.record_every is None:
            object.__setattr__(self, "record_every", auto_record_every(self.problem.steps))
        if isinstance(self.record_every, bool) or not isinstance(self.record_every, int) or self.record_every < 1:
            raise QPBenchError(f"--record-every must be a positive integer, got {self.record_every}")
        if not isinstance(self.threads, int) or self.threads < 1:
            raise QPBenchError(f"--threads must be a positive integer, got {self.threads}")
        if self.steps is not None and self.steps < 0:
            raise QPBenchError(f"--steps must be a non-negative integer, got {self.steps}")
        if not self.solvers:
            raise QPBenchError("a run needs at least one solver")

    @property
    def closed(self) -> bool:
        """Whether the run has a closed loop."""
        return self.mode in ("closed-loop", "both")

    @property
    def open(self) -> bool:
        """Whether the run has an open loop."""
        return self.mode in ("open-loop", "both")

    def resume_key(self) -> dict[str, Any]:
        """What determines the finished results a resumed run may reuse (time budgets and
        isolation do not change a result that finished)."""
        return {
            "problem": self.problem.hash,
            "entries": [(e.label, e.backend, e.settings, e.cold) for e in self.solvers],
            "steps": self.steps,
            "threads": self.threads,
        }


@dataclass
class RunResult:
    """What a run produced.

    Attributes:
        spec: the run's :class:`RunSpec`.
        rollouts: one closed-loop :class:`qpbench.engine.simulate.Rollout` per solver (empty without a
            closed loop); an interrupted run has the unfinished ones with status ``interrupted``.
            With an output directory, each at the steps its records keep
            (:func:`qpbench.core.records.kept_rollout`, ``record_every``; every step at 1) from
            when it finished (:attr:`records`): the summary (:attr:`summary`) and the team's
            records of every step were made from every step before.
        replays: the open-loop runs (:class:`qpbench.engine.harness.OpenLoopRun`; warm and cold where
            a backend warm starts).
        theory: the theory-vs-measured table, or None.
        limit_costs: what each limit type costs (:func:`qpbench.engine.limit_cost.limit_costs`), or None.
        timer_overhead_ns: the cost of one timer reading, included in every time.
        notes: what the report says about the run (no open loop, interrupted).
        resumed: the rollouts and replays kept from an interrupted earlier run.
        interrupted: whether Ctrl-C stopped the run.
        out: the output directory written, or None.
        memory_estimate: the estimate the run was admitted with (with an output directory).
        admitted: the admitted entries of the closed loop, then of the open loop
            (:func:`qpbench.engine.admission.admit_entries`, decided before any loop starts): the
            backends the loops ran, which the metadata, the memory count and the theory rows read.
        kernel_compilation: what this run paid for compiling kernels, its loops done
            (:func:`qpbench.core.compile_clock.compile_since` the process's totals when
            :func:`execute` started: wall and CPU seconds, kernels; a later run in the same process
            counts only what it compiled itself); ``run.json``'s ``kernel_compilation``.
    """

    spec: RunSpec
    rollouts: list[Rollout] = field(default_factory=list)
    replays: list[OpenLoopRun] = field(default_factory=list)
    theory: pd.DataFrame | None = None
    limit_costs: pd.DataFrame | None = None
    timer_overhead_ns: float | None = None
    notes: list[str] = field(default_factory=list)
    #: qpbenchmark's metrics per settings group of the open loop (:mod:`qpbench.apps.settings_groups`)
    settings_groups: list[dict[str, Any]] = field(default_factory=list)
    #: the reference's bounds and rows entering and leaving its active set per step (open loop with limits)
    active_set_changes: dict[str, list[int]] | None = None
    resumed: int = 0
    interrupted: bool = False
    out: Path | None = None
    #: the memory estimate the run was admitted with (a run with an output directory)
    memory_estimate: MemoryEstimate | None = None
    rss_at_check: int | None = None  # bytes: this process's resident memory when it was admitted
    admitted: list[AdmittedEntry] = field(default_factory=list)
    kernel_compilation: dict[str, float | int] | None = None
    #: with an output directory, each rollout's record (:class:`qpbench.report.run.RolloutRecord`:
    #: its summary row, its team table of every step and its kept steps, made from every step as it
    #: finished), else None
    records: list[RolloutRecord] | None = field(default=None, repr=False)
    _summary: pd.DataFrame | None = field(default=None, repr=False)
    _solvers: dict[str, dict[str, Any]] | None = field(default=None, repr=False)

    @property
    def solvers(self) -> dict[str, dict[str, Any]]:
        """Per label, as recorded in ``run.json``: backend, version, settings, threads
        (:func:`solver_metadata`, made on first use: a robustness cell never needs it)."""
        if self._solvers is None:
            self._solvers = solver_metadata(
                self.spec.solvers, self.spec.threads, self.admitted, self.spec.problem.communication
            )
        return self._solvers

    @property
    def summary(self) -> pd.DataFrame:
        """The closed-loop summary, one row per rollout (:func:`qpbench.report.summary_frame`)."""
        if self._summary is None:
            records = self.records if self.records is not None else self.rollouts
            self._summary = summary_frame(self.spec.problem, records)
        return self._summary

    @property
    def open_loop_table(self) -> pd.DataFrame:
        """The open-loop table, ranked (:func:`qpbench.report.open_loop_table`)."""
        return open_loop_table(self.spec.problem, self.replays)

    @property
    def reference_missing(self) -> bool:
        """The open loop had no reference sequence (the exact backend's closed loop stopped)."""
        return any(note.startswith("no open loop") for note in self.notes)

    @property
    def ok(self) -> bool:
        """Every rollout's verdict (:mod:`qpbench.analysis.verdict`) is ``solved``, ``not-applicable``
        or ``degraded`` only by its tracking (no limit broken, commands received; docs/verdicts.md),
        every open-loop step was solved (or the backend was not applicable to the sequence, or,
        under a real-time iteration budget, stopped at it with its iterate), and the open loop had
        its reference."""
        closed = all(r.completed or r.status == NOT_APPLICABLE for r in self.rollouts)
        if closed and self.rollouts:
            summary = self.summary
            closed = all(
                verdict in (SOLVED, NOT_APPLICABLE) or str(reason).startswith(NOT_TRACKED)
                for verdict, reason in zip(summary["verdict"], summary["verdict_reason"])
            )
        replayed = all(all(status in self._answered(run.label) for status in run.result.status) for run in self.replays)
        return closed and replayed and not self.reference_missing

    def _answered(self, label: str) -> tuple[str, ...]:
        """The step statuses that answer in the replay ``label``: solved, not applicable and, when its
        admission runs it under a per-step iteration budget (:attr:`AdmittedEntry.iterations`), the
        iterate a budget stopped (``iteration-limit``)."""
        item = next((a for a in self.admitted if a.mode != "closed" and a.label == label), None)
        if item is None:  # (a result not made by execute: the problem's budget decides)
            realtime = self.spec.problem.realtime
            capped = bool(realtime and realtime.iterations)
        else:
            capped = item.iterations is not None
        return ("solved", NOT_APPLICABLE, *((ITERATION_LIMIT,) if capped else ()))

    @property
    def exit_status(self) -> int:
        """``qpbench run``'s exit status: 130 when interrupted, 0 when :attr:`ok`, else 3."""
        if self.interrupted:
            return 130
        return 0 if self.ok else 3


def solver_metadata(
    entries: Sequence[SolverEntry],
    threads: int,
    admitted: Sequence[AdmittedEntry] = (),
    communication: ChannelSettings | None = None,
) -> dict[str, dict[str, Any]]:
    """Per label: backend, version, full settings (defaults filled in; a distributed backend's
    channel resolved over the problem's ``communication``) and threads (``run.json``'s
    ``solvers``), read from the backend the run admitted for it (its closed loop's, else its first
    open-loop variant's: the settings it ran with), or from one created here for an entry
    ``admitted`` does not hold (a library call)."""
    solvers = {}
    for entry in entries:
        admitted_backend = next((a.backend for a in admitted if a.solver == entry.label), None)
        backend = admitted_backend or entry.create(communication=communication)
        solvers[entry.label] = {
            "backend": entry.backend,
            "version": backend_version(backend),
            "settings": backend.settings,
            "threads": threads,
        }
    return solvers


def linear_activation(entry: SolverEntry, backend) -> bool:
    """Whether ``entry`` is ``ntznn`` or ``znn`` with linear activation: the solvers whose
    noise-induced residual Theorems 2-4 and the classical ZNN result predict or bound."""
    activation = backend.settings.get("activation", "linear")
    kind = activation if isinstance(activation, str) else activation.get("kind")
    return entry.backend in ("ntznn", "znn") and kind == "linear"


def _theory(
    spec: RunSpec, noise, admitted: list[AdmittedEntry], rollouts: list[Rollout], instance, twins
) -> pd.DataFrame | None:
    """Theory-vs-measured rows when the noise is on the dynamics channel (constant and linear: the
    closed forms of Theorems 2-3; uniform and Gaussian: the bound of Theorem 4): each
    linear-activation ``ntznn``/``znn`` rollout (its settings read from its admitted closed-loop
    backend, ``admitted``) against its noise-free twin, rolled out here (with a backend created
    without the noise: the twin is its own run) or taken from ``twins`` (the cache a robustness
    sweep shares across its cells)."""

    if noise is None or noise.channel != "dynamics" or noise.model.kind not in THEORY_MODELS:
        return None
    twins = {} if twins is None else twins
    rows = []
    for item, run in zip(admitted, rollouts):
        entry, settings = item.entry, item.backend.settings
        if not linear_activation(entry, item.backend):
            continue
        if entry.label not in twins:
            twin = entry.create(budget=spec.guard.budget)
            twins[entry.label] = rollout(spec.problem, twin, instance=instance, noise=None)
        rows.append(
            theory_row(entry.backend, settings, noise.model.kind, noise.model.amplitude, run, twins[entry.label])
        )
    return pd.DataFrame(rows) if rows else None


def _cache(spec: RunSpec, say: Callable[[str], None]) -> Path | None:
    """The reference-sequence cache, or None; an unwritable cache is a warning, not an error."""

    if spec.cache is None or not spec.open:
        return None
    cache = (default_cache_dir() if spec.cache == DEFAULT_CACHE else Path(spec.cache)).absolute()  # (os.chdir)
    try:
        (cache / "sequences").mkdir(parents=True, exist_ok=True)
        probe = cache / "sequences" / f".probe-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        say(
            f"qpbench: warning: the cache {cache} is not writable ({exc.strerror or exc}); running without it "
            "(--cache DIR to choose another, --no-cache to silence this)"
        )
        return None
    return cache


def _finished(spec: RunSpec, admitted: list[AdmittedEntry], checkpoints) -> tuple[list[Rollout], list[OpenLoopRun]]:
    """The rollouts and replays an interrupted run finished (from its checkpoints), the others
    recorded as ``interrupted`` (under their admitted backend's label)."""

    rollouts, replays = [], []
    for item in admitted:
        if item.mode == "closed":
            run = load_rollout(checkpoints, item.label, spec.problem) if checkpoints is not None else None
            if run is None:
                run = failed_rollout(
                    spec.problem, item.backend, "interrupted before it finished (Ctrl-C)", status=INTERRUPTED
                )
            rollouts.append(run)
        else:
            replay = load_replay(checkpoints, item.label, spec.problem, spec.steps) if checkpoints is not None else None
            if replay is not None:
                replays.append(replay)
    return rollouts, replays


def _check_memory(spec: RunSpec, result: RunResult) -> None:
    """The run's memory estimate, checked (:func:`qpbench.core.resources.check_run_memory`, which
    refuses a run that would not fit, with the way out), into ``result``. A solver that densifies
    the QP beyond the memory is recorded not-applicable (its rollout allocates nothing:
    :func:`qpbench.core.resources.dense_solver_reason`); the others are counted, read from the
    admitted backends (one per configured solver: its closed loop's, else its first variant's)."""
    problem, backends = spec.problem, {}
    for item in result.admitted:
        backends.setdefault(item.solver, item.backend)
    dense = sum(1 for b in backends.values() if b.densifies and dense_solver_reason(problem, b.label) is None)
    costs = spec.closed and spec.limit_costs and problem.limits is not None
    result.memory_estimate = check_run_memory(
        problem,
        len(spec.solvers),
        spec.record_every,
        spec.closed,
        spec.open,
        spec.steps,
        dense,
        costs,
        recorded=spec.out is not None,  # (each rollout recorded as it finishes: RolloutRecord)
    )
    result.rss_at_check = current_rss()


def _preflight(spec: RunSpec, result: RunResult, instance, say: Callable[[str], None]):
    """With collision rows, the run's work estimated on its instance (built here, and returned
    for the closed loop) and the run refused before any rollout when it would not finish in its
    time budgets (:func:`qpbench.engine.preflight.check_collision_work`; a solver's cost model
    only for an entry at its backend's default settings); the estimate said."""
    if spec.problem.collision is None:
        return instance
    instance = instance or instantiate(spec.problem)
    backends = {  # (the cost models are measured at the backends' default settings)
        item.label: item.backend.name
        for item in result.admitted
        if item.admission.admitted and not item.entry.settings and item.iterations is None
    }
    work = check_collision_work(spec.problem, instance, backends, spec.guard.budget)
    if work is not None:
        say(f"pre-flight: {work.describe()}")
    return instance if spec.closed else None


def execute(
    spec: RunSpec,
    progress: Progress | None = None,
    say: Callable[[str], None] = _stderr,
    twins: dict[str, Rollout] | None = None,
    instance=None,
) -> RunResult:
    """Run ``spec``: the closed loop, the open loop, the theory rows, the metadata and, when
    ``spec.out`` is set, the output directory (checked before any work, written atomically).

    ``progress`` (:data:`Progress`) follows each rollout; ``say`` receives what the command line
    prints as it happens (a rollout that failed, a replaced output, a resumed run). ``twins``
    caches the noise-free twin rollouts of the theory rows across runs of one problem;
    ``instance`` is the problem's instance to start every rollout from (built when None).

    A run whose open loop has no reference, or whose rollouts fail, still returns its result
    (see :attr:`RunResult.ok`). With ``spec.out``, Ctrl-C ends the run with what was finished
    (:attr:`RunResult.interrupted`), written so that the same spec resumes from its checkpoints;
    without it, ``KeyboardInterrupt`` propagates. Bad input raises
    :class:`qpbench.core.errors.QPBenchError` before any work.
    """

    compiled = compile_record()  # the process's totals so far: this run reports what it adds
    problem = spec.problem
    output = checkpoints = None
    result = RunResult(spec)
    # what runs in each loop, with which settings, or why not: decided once, before any loop
    closed = admit_entries(problem, spec.solvers, "closed", spec.guard.budget, spec.noise) if spec.closed else []
    result.admitted = closed + (admit_entries(problem, spec.solvers, "open", spec.guard.budget) if spec.open else [])
    if spec.out is not None:
        _check_memory(spec, result)  # refuses, with the way out, a run that would not fit in memory
    instance = _preflight(spec, result, instance, say)  # refuses a run with collision rows past its budgets
    if spec.out is not None:
        output = _output(spec, say)
    try:  # the staging folder goes with any error (and Ctrl-C with no checkpoint to keep)
        with frozen():  # (what is alive now is left out of the collector's scans: qpbench.core.heap.frozen)
            cache = _cache(spec, say)
            if output is not None:
                checkpoints = Checkpoints(spec.out, spec.resume_key())
            noise = resolve_noise(problem, spec.noise)
            with threadpool_limits(limits=spec.threads):
                result.timer_overhead_ns = timer_overhead_ns()
                try:
                    if spec.closed:
                        loop = ClosedLoopRun(spec, closed, progress, checkpoints, say)
                        loop.run(result, instance or instantiate(problem), noise, twins)
                    if spec.open:
                        _open_loop(spec, result, cache, progress, checkpoints, say)
                    _say_resumed(result, checkpoints, say)
                except KeyboardInterrupt:
                    if checkpoints is None:  # nowhere to keep what finished: the caller's Ctrl-C
                        raise
                    _say_resumed(result, checkpoints, say)
                    result.interrupted = True
                    result.rollouts, result.replays = _finished(spec, result.admitted, checkpoints)
                    result.records = None  # (made from the finished rollouts when written)
                    result.notes.append(
                        "interrupted (Ctrl-C): the rows marked interrupted were not run; run the same command "
                        "again to resume from the finished ones"
                    )
            result.kernel_compilation = compile_since(compiled)
            if output is not None:
                _write(result, output)
                if not result.interrupted:
                    checkpoints.clear()
    except BaseException:
        if output is not None:
            output.discard()
        raise
    return result


def _output(spec: RunSpec, say: Callable[[str], None]) -> OutputDirectory:
    """``spec.out`` as an :class:`OutputDirectory` (checked before any work), saying what it
    replaces and which stale staging folders it removed."""
    problem = spec.problem
    output = OutputDirectory(spec.out, "run", problem.hash, force=spec.force, problem_name=problem.name)
    if output.replaces:
        say(f"qpbench: note: {output.replaces}")
    for stale in output.removed:
        say(f"qpbench: note: removed {stale.name}, left beside --out by a run that was killed")
    return output


@dataclass
class ClosedLoopRun:
    """The closed loop of a run: its admitted entries' rollouts, then the theory rows and the
    limits' costs the spec asks for, into a :class:`RunResult`."""

    spec: RunSpec
    admitted: list
    progress: Progress | None
    checkpoints: Checkpoints | None
    say: Callable[[str], None]

    def run(self, result: RunResult, instance, noise, twins: dict[str, Rollout] | None) -> None:
        """Run every admitted entry from ``instance``, say each rollout that did not complete, and
        add the theory rows (of the resolved ``noise``; ``twins``: the noise-free twins' cache)
        and the limits' costs. With an output directory, each rollout is kept as its
        :class:`~qpbench.report.run.RolloutRecord` once it finishes (those the theory rows or the
        limits' costs read whole, once they are made)."""
        spec, problem = self.spec, self.spec.problem
        whole = self.read_whole(noise)
        finished = None
        if spec.out is not None:
            arms = build_arms(problem) if problem.limits is not None else None

            def finished(run: Rollout):
                return run if run.solver in whole else RolloutRecord.of(problem, run, spec.record_every, arms)

        kept = closed_loop(
            problem, self.admitted, instance, self.progress, spec.guard, self.checkpoints, finished=finished
        )
        rollouts = [item.rollout if isinstance(item, RolloutRecord) else item for item in kept]
        for run in rollouts:
            if not run.completed:
                where = f" at step {run.failed_step}" if run.failed_step is not None else ""
                self.say(f"qpbench: {run.solver}: {run.status}{where}: {run.reason}")
        if spec.theory:
            result.theory = _theory(spec, noise, self.admitted, rollouts, instance, twins)
        if self.costs:
            base = next((run for item, run in zip(self.admitted, rollouts) if _cost_base(item)), None)
            result.limit_costs = limit_costs(problem, base, noise=spec.noise, instance=instance)
        result.rollouts = rollouts
        if spec.out is not None:  # (the ones read whole, recorded now)
            result.records = as_records(problem, kept, spec.record_every)
            result.rollouts = [record.rollout for record in result.records]

    @property
    def costs(self) -> bool:
        """Whether the run measures what each limit type costs (cost loops: exact-structured)."""
        problem = self.spec.problem
        return self.spec.limit_costs and problem.limits is not None and problem.collision is None

    def read_whole(self, noise) -> set[str]:
        """The labels of the rollouts the theory rows (:func:`_theory`: linear-activation ``ntznn``
        and ``znn`` under dynamics noise) or the limits' costs (their base) read at every step."""
        theory = (
            self.spec.theory and noise is not None and noise.channel == "dynamics" and noise.model.kind in THEORY_MODELS
        )
        return {
            item.backend.label
            for item in self.admitted
            if (theory and linear_activation(item.entry, item.backend)) or (self.costs and _cost_base(item))
        }


def _cost_base(item: AdmittedEntry) -> bool:
    """Whether ``item`` is the limits' costs' base rollout (:data:`COST_BACKEND`, its defaults)."""
    return item.entry.backend == COST_BACKEND and not item.entry.settings


def _open_loop(
    spec: RunSpec,
    result: RunResult,
    cache,
    progress: Progress | None,
    checkpoints: Checkpoints | None,
    say: Callable[[str], None],
) -> None:
    """The open loop of a run: the reference sequence (from ``cache`` when it holds it) replayed
    through the admitted entries, the settings groups' rows and the reference's active-set
    changes, into ``result``; a sequence without a reference is a note, not an error."""
    problem = spec.problem
    if progress is not None:
        say(f"open loop: replaying the reference sequence of {problem.name} through {len(spec.solvers)} solver(s)")
    try:
        sequence = reference_sequence(problem, spec.steps, cache, progress=progress)
        result.replays = open_loop(
            problem,
            [item for item in result.admitted if item.mode != "closed"],
            sequence=sequence,
            steps=spec.steps,
            cache_dir=cache,
            guard=spec.guard,
            checkpoints=checkpoints,
            progress=progress,
        )
    except NoReferenceError as exc:
        result.notes.append(f"no open loop: {exc}")
        say(f"qpbench: {exc}")
        return
    result.settings_groups = settings_group_rows(
        problem, list(spec.solvers), spec.settings_groups, result.replays, sequence, spec.guard
    )
    if sequence.limits is not None:  # the reference's active set (qpbench.analysis.warm_start)
        result.active_set_changes = changed_steps(steps_and_times(sequence.qps)[0], active_set_changes(sequence.limits))


def changed_steps(steps: np.ndarray, changes: dict[str, np.ndarray]) -> dict[str, list[int]]:
    """``run.json``'s ``active_set_changes``: the steps at which the reference's active set changed
    and each kind's count there (a step not listed had none, as
    :func:`qpbench.analysis.warm_start.paired_steps` reads it), so that the record grows with the
    changes (38 of a 4001-step pentagram-fast), not with the steps (20 000 lines of JSON)."""
    moved = np.flatnonzero(np.any([changes[key] != 0 for key in changes], axis=0)) if changes else np.zeros(0, int)
    return {"step": steps[moved].tolist(), **{key: value[moved].tolist() for key, value in changes.items()}}


def _say_resumed(result: RunResult, checkpoints: Checkpoints | None, say: Callable[[str], None]) -> None:
    """Record and say how many finished rollouts and replays came from an interrupted run's
    checkpoints: those that passed their checks (a discarded one is computed again, not counted)."""
    result.resumed = 0 if checkpoints is None else checkpoints.loaded
    if result.resumed:
        say(f"qpbench: resuming: {result.resumed} finished rollout(s) or replay(s) kept from an interrupted run")


def _memory_record(result: RunResult) -> dict[str, Any]:
    """``run.json``'s ``memory``: the peak resident memory (MiB) of the run's process and of its
    largest worker process, measured before the report is written, the resident memory when the
    run was admitted, and the estimate it was admitted with (MiB, by part; what the run adds to
    the resident memory it had then, :func:`qpbench.core.resources.check_run_memory`)."""
    peak = peak_rss()
    estimate = result.memory_estimate
    return {
        "peak_rss_mib": round(peak["self"] / 2**20, 1),
        "rss_at_check_mib": None if result.rss_at_check is None else round(result.rss_at_check / 2**20, 1),
        "peak_rss_children_mib": round(peak["children"] / 2**20, 1),
        "estimate_mib": None if estimate is None else round(estimate.total / 2**20, 1),
        "estimate_parts_mib": None
        if estimate is None
        else {part: round(nbytes / 2**20, 1) for part, nbytes in estimate.parts.items()},
        "arrow_pool": arrow_pool(),
    }


def _write(result: RunResult, output) -> None:
    """The run's records, tables, ``run.json`` and ``report.md`` in ``output``'s staging
    directory, then the staging directory in place of the output (discarded on any error)."""
    spec = result.spec
    if result.records is None:
        result.records = as_records(spec.problem, result.rollouts, spec.record_every)
    try:
        result._summary = write_run(
            output.staging,
            spec.problem,
            result.records,
            result.solvers,
            spec.threads,
            spec.record_every,
            result.replays,
            result.theory,
            result.timer_overhead_ns,
            run_id=output.run_id,
            extra={
                "guard": spec.guard.spec(),
                "notes": result.notes,
                "resumed": result.resumed,
                "memory": _memory_record(result),
                "kernel_compilation": result.kernel_compilation,
                "settings_groups": result.settings_groups,
                "active_set_changes": result.active_set_changes,
            },
            limit_costs=result.limit_costs,
            draw=False,
        )
        result.rollouts = [record.rollout for record in result.records]  # (at their kept steps)
        for record in result.records:  # (written: steps.parquet holds the team tables)
            record.team = None
        release(collect=True)  # (the loops' garbage, the reference sequence's among it, before the report)
        render(output.staging)  # (from the files, as qpbench report DIR)
        output.commit()
    except OSError as exc:  # a full disk, a folder gone read-only: the finished pieces stay checkpointed
        output.discard()
        raise OutputDirectoryError(
            f"{output.target}: cannot write the run's output ({exc.strerror or exc}"
            + (f": {exc.filename}" if exc.filename else "")
            + "); the rollouts and replays checkpointed are kept: run the same command again, once there is "
            "room, to resume from them"
        ) from None
    except BaseException:
        output.discard()
        raise
    result.out = spec.out


def run(
    problem: str | Path | Problem,
    solvers: str | Sequence[SolverEntry] = "exact",
    overrides: Sequence[str] = (),
    **spec: Any,
) -> RunResult:
    """The library's entry point: load ``problem`` (a built-in name, a problem file or a
    :class:`qpbench.spec.problem.Problem`) with ``overrides`` (``"arms.count=16"``, as ``--set``),
    resolve ``solvers`` (a configuration name or file, comma-separated backend names, or
    entries), and :func:`execute` the :class:`RunSpec` made with the other keyword arguments
    (``mode``, ``guard``, ``threads``, ``steps``, ``record_every``, ``cache``, ``out``, ...).
    Nothing is written unless ``out`` is given; nothing is printed unless ``say`` is given.
    An argument of the wrong type is a ``TypeError`` naming it."""
    if not isinstance(problem, (str, Path, Problem)):
        raise TypeError(
            f"run(): argument 'problem' must be a built-in problem name, a problem file or a Problem, "
            f"got {type(problem).__name__} {problem!r:.60}"
        )
    if isinstance(overrides, (str, bytes)) or not all(isinstance(item, str) for item in overrides):
        raise TypeError(
            f"run(): argument 'overrides' must be a list of 'key=value' strings (as --set takes), got {overrides!r:.60}"
        )
    if not isinstance(solvers, str) and (
        not isinstance(solvers, Sequence) or not all(isinstance(entry, SolverEntry) for entry in solvers)
    ):
        raise TypeError(
            "run(): argument 'solvers' must be a configuration name or file, comma-separated backend names "
            f"(a string, 'exact,osqp'), or a list of SolverEntry, got {type(solvers).__name__} {solvers!r:.60}"
        )
    if not isinstance(problem, Problem):
        check_unique_overrides(list(overrides), "run(): argument 'overrides'")
        problem = load_problem(str(problem), list(overrides))
    elif overrides:
        raise QPBenchError("overrides apply to a problem loaded by name or file, not to a loaded Problem")
    entries = resolve_solvers(solvers, problem) if isinstance(solvers, str) else list(solvers)
    say = spec.pop("say", lambda message: None)
    progress = spec.pop("progress", None)
    return execute(RunSpec(problem, tuple(entries), **spec), progress=progress, say=say)
