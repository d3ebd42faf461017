"""The two comparison modes, over the solvers of a configuration.

- :func:`closed_loop`: each backend drives its own rollout (its errors feed back into the arms).
- :func:`open_loop`: each backend is fed the same reference QP sequence; backends that can warm
  start are run both warm (from their own previous solution) and cold, labelled
  ``<label> (warm)`` and ``<label> (cold)``.

Runtime statistics leave out the first ``metrics.warmup_steps`` steps of each run (declared in
the report), and the timer's own overhead is measured and reported with them.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from qpbench.analysis.accuracy import METRICS
from qpbench.backends import FAILED
from qpbench.core.arguments import check_steps
from qpbench.core.budget import TimeBudget
from qpbench.core.datafile import DataFileError, NpzData, json_field, text_array
from qpbench.core.heap import release
from qpbench.core.records import ROLLOUT_OPTIONAL, ROLLOUT_SCHEMA, Rollout, rollout_arrays, rollout_from_arrays
from qpbench.engine.admission import AdmittedEntry, admit_entries
from qpbench.engine.admission import run_settings as run_settings  # (re-exported: imported from here too)
from qpbench.engine.admission import warm_cold_variants as warm_cold_variants
from qpbench.engine.isolation import WorkerFailure, run_isolated
from qpbench.engine.replay import (
    REPLAY_SCHEMA,
    ReferenceSequence,
    ReplayResult,
    reference_sequence,
    replay,
    replay_arrays,
    replay_from_arrays,
    steps_and_times,
)
from qpbench.engine.rundir import Checkpoints
from qpbench.engine.simulate import failed_rollout, rollout
from qpbench.engine.solver_config import SolverEntry
from qpbench.model.instance import instantiate
from qpbench.spec.problem import Problem


def timer_overhead_ns(samples: int = 20000) -> float:
    """Median cost of one ``time.perf_counter_ns()`` reading (ns), from back-to-back calls."""
    counter = time.perf_counter_ns
    diffs = np.empty(samples, dtype=np.int64)
    for i in range(samples):
        a = counter()
        diffs[i] = counter() - a
    return float(np.median(diffs))


@dataclass
class OpenLoopRun:
    """A replay with its label and warm-start mode (``warm``, ``cold``, ``dynamic`` or ``-``)."""

    label: str
    backend: str
    mode: str
    result: ReplayResult
    settings: dict


@dataclass(frozen=True)
class Guard:
    """How the harness protects a run from its backends: time budgets (:mod:`qpbench.core.budget`)
    and process isolation (:mod:`qpbench.engine.isolation`, one worker process per backend run)."""

    budget: TimeBudget = TimeBudget()
    isolate: bool = False

    def spec(self) -> dict:
        """As recorded in ``run.json``."""
        return {**self.budget.spec(), "isolate": self.isolate}


def admitted(
    problem: Problem, entries: Sequence[SolverEntry | AdmittedEntry], role: str, guard: Guard, noise="problem"
) -> list[AdmittedEntry]:
    """``entries`` as admitted entries of the loop ``role``: those already admitted as they are,
    the others admitted here (:func:`qpbench.engine.admission.admit_entries`, under ``guard``'s
    budget), in their order."""
    out: list[AdmittedEntry] = []
    for entry in entries:
        if isinstance(entry, AdmittedEntry):
            out.append(entry)
        else:
            out.extend(admit_entries(problem, [entry], role, guard.budget, noise))
    return out


def _failed_replay(label: str, sequence: ReferenceSequence, failure: WorkerFailure) -> ReplayResult:
    """The replay of a worker that produced no result: every step failed with the reason."""
    K = len(sequence)
    metrics = {name: np.full(K, np.nan) for name in METRICS}
    return ReplayResult(
        label,
        [FAILED] * K,
        [failure.reason] * K,
        metrics,
        np.zeros(K, dtype=np.int64),
        np.zeros(K, dtype=np.int64),
        np.full(K, -1, dtype=np.int64),
        0,
        [],
        *steps_and_times(sequence.qps),
        list(sequence.limits.status) if sequence.limits is not None else None,
    )


def save_rollout(checkpoints: Checkpoints, run: Rollout) -> None:
    """Checkpoint the finished rollout ``run`` under ``closed-loop/<solver>`` (a data file)."""
    checkpoints.save(f"closed-loop/{run.solver}", rollout_arrays(run))


def load_rollout(checkpoints: Checkpoints, label: str, problem: Problem) -> Rollout | None:
    """The checkpointed rollout of ``label`` on ``problem``, or None. One that is not this
    label's, of this problem (hash, arm count, planned steps) is discarded with a warning
    (:meth:`Checkpoints.load`)."""

    def decode(data: NpzData) -> Rollout:
        run = rollout_from_arrays(data)
        if run.solver != label or run.problem_hash != problem.hash or run.problem != problem.name:
            raise DataFileError(
                f"it is the rollout of {run.solver!r} on {run.problem!r} (hash {run.problem_hash[:12]}), not of "
                f"{label!r} on {problem.name!r} (hash {problem.hash[:12]})"
            )
        if run.steps_planned != problem.steps or data.sizes["s"] != problem.arms.count:
            raise DataFileError(
                f"it plans {run.steps_planned} steps of {data.sizes['s']} arms, the problem "
                f"{problem.steps} steps of {problem.arms.count}"
            )
        return run

    return checkpoints.load(f"closed-loop/{label}", ROLLOUT_SCHEMA, decode, optional=ROLLOUT_OPTIONAL)


def save_replay(checkpoints: Checkpoints, run: OpenLoopRun) -> None:
    """Checkpoint the finished replay ``run`` under ``open-loop/<label>`` (a data file)."""
    arrays, fields = replay_arrays(run.result)
    extra = {"label": run.label, "backend": run.backend, "mode": run.mode, "settings": run.settings}
    checkpoints.save(f"open-loop/{run.label}", {**arrays, "fields": text_array({"result": fields, **extra})})


def load_replay(checkpoints: Checkpoints, label: str, problem: Problem, steps: int | None = None) -> OpenLoopRun | None:
    """The checkpointed replay of ``label`` on ``problem``'s first ``steps`` steps, or None; one
    of another label or another step count is discarded with a warning."""
    expected = (problem.steps if steps is None else min(int(steps), problem.steps)) + 1

    def decode(data: NpzData) -> OpenLoopRun:
        fields = json_field(data)
        if not isinstance(fields, dict) or set(fields) != {"result", "label", "backend", "mode", "settings"}:
            raise DataFileError("its fields are not result, label, backend, mode, settings")
        if fields["label"] != label or not isinstance(fields["settings"], dict):
            raise DataFileError(f"it is the replay of {fields['label']!r}, not of {label!r}")
        if not isinstance(fields["backend"], str) or fields["mode"] not in ("warm", "cold", "dynamic", "-"):
            raise DataFileError(f"its backend {fields['backend']!r} or mode {fields['mode']!r} is not valid")
        result = replay_from_arrays(data, fields["result"])
        return OpenLoopRun(label, fields["backend"], fields["mode"], result, fields["settings"])

    return checkpoints.load(f"open-loop/{label}", {**REPLAY_SCHEMA, "fields": ("U", ())}, decode, sizes={"K": expected})


def open_loop(
    problem: Problem,
    entries: Sequence[SolverEntry | AdmittedEntry],
    sequence: ReferenceSequence | None = None,
    steps: int | None = None,
    cache_dir=None,
    guard: Guard | None = None,
    checkpoints: Checkpoints | None = None,
    progress: Callable[[str, int], Callable[[int], None]] | None = None,
) -> list[OpenLoopRun]:
    """Replay the reference sequence through every solver (warm and cold where it applies).

    ``entries`` are the open loop's admitted entries (:func:`qpbench.engine.admission.admit_entries`,
    role ``open``: one per warm/cold variant, each backend created once), or solver entries, which
    are admitted here. The replays take each admission as it is and check nothing again.

    Each replay is guarded (``guard``: time budgets, optional process isolation) and, with
    ``checkpoints``, saved as it finishes and reused when the run is resumed. No backend can
    change what the next one sees: the snapshots are read-only, and any a backend changed anyway
    are rebuilt after its replay (:meth:`ReferenceSequence.restore`).

    ``progress(label, total)`` -> ``tick`` (as :func:`closed_loop`'s) follows the computation of
    the reference sequence (label ``reference``, or ``reference (cache)`` when it is read from
    the cache and its QPs rebuilt) and each replay (label ``open loop / <label>``); a replay in
    an isolated worker reports no steps.
    """
    check_steps("open_loop", steps)
    guard = guard or Guard()
    runs = []
    for item in admitted(problem, entries, "open", guard):
        saved = load_replay(checkpoints, item.label, problem, steps) if checkpoints is not None else None
        if saved is not None:
            runs.append(saved)
            continue
        if sequence is None:
            sequence = reference_sequence(problem, steps, cache_dir, progress=progress)
        result = _replay_guarded(item, sequence, guard, progress)
        run = OpenLoopRun(item.label, item.entry.backend, item.mode, result, dict(item.backend.settings))
        if checkpoints is not None:
            save_replay(checkpoints, run)
        runs.append(run)
    return runs


def _replay_guarded(item: AdmittedEntry, sequence: ReferenceSequence, guard: Guard, progress) -> ReplayResult:
    """The replay of the admitted ``item`` under ``guard`` (in a worker process when it isolates)."""
    backend, admission = item.backend, item.admission
    tick = progress(f"open loop / {item.label}", len(sequence)) if progress else None
    if guard.isolate:
        result = run_isolated(
            lambda tick: replay(backend, sequence, keep_solutions=False, on_step=tick, admission=admission),
            backend.budget,
        )
        if isinstance(result, WorkerFailure):
            result = _failed_replay(item.label, sequence, result)
        # (the worker's snapshots are its own: the parent's sequence is untouched)
    else:
        result = replay(backend, sequence, keep_solutions=False, on_step=tick, admission=admission)
    if tick is not None:
        tick(-1)
    return result


def closed_loop(
    problem: Problem,
    entries: Sequence[SolverEntry | AdmittedEntry],
    instance=None,
    progress: Callable[[str, int], Callable[[int], None]] | None = None,
    guard: Guard | None = None,
    checkpoints: Checkpoints | None = None,
    noise="problem",
    finished: Callable[[Rollout], Any] | None = None,
) -> list:
    """One rollout per solver, every solver from the same initial state.

    ``entries`` are the closed loop's admitted entries (:func:`qpbench.engine.admission.admit_entries`,
    role ``closed``: each backend created once with the run's settings and admitted under
    ``noise``), or solver entries, which are admitted here under ``noise`` (the problem's own
    ``[noise]`` for ``"problem"``, a :class:`qpbench.core.noise.NoiseSetting`, or None). Each
    rollout takes its admission as it is and checks nothing again.

    Each rollout is guarded (``guard``) and, with ``checkpoints``, saved as it finishes and
    reused when the run is resumed. A backend that wrote into the data every snapshot shares
    (around numpy's read-only flags) fails its rollout, and the next solver gets a fresh
    instance.

    ``finished(run)`` is what the list keeps of each finished (or resumed) rollout, made before the
    next one starts (a run with an output directory keeps its records and lets go of the rollout's
    arrays of every step: :class:`qpbench.report.run.RolloutRecord`); None keeps the rollout.
    """
    guard = guard or Guard()
    instance = instance or instantiate(problem)
    runs = []
    for item in admitted(problem, entries, "closed", guard, noise):
        saved = load_rollout(checkpoints, item.label, problem) if checkpoints is not None else None
        if saved is not None:
            runs.append(saved if finished is None else finished(saved))
            continue
        backend, admission = item.backend, item.admission
        tick = progress(item.label, problem.steps + 1) if progress else None
        shared = instance.builder.shared_digest()
        if guard.isolate:
            run = run_isolated(
                lambda report, backend=backend, instance=instance, admission=admission: rollout(
                    problem, backend, instance=instance, on_step=report, admission=admission
                ),
                backend.budget,
            )
            if isinstance(run, WorkerFailure):
                run = failed_rollout(problem, backend, run.reason, run.step + 1)
        else:
            run = rollout(problem, backend, instance=instance, on_step=tick, admission=admission)
        if instance.builder.shared_digest() != shared:
            run.status, run.failed_step = FAILED, run.failed_step if run.failed_step is not None else 0
            run.reason = (
                "the backend wrote into the QP data shared by every step (P, L + V) around numpy's "
                "read-only flags; its results are void"
            )
            instance = instantiate(problem)
        if progress:
            tick(-1)
        if checkpoints is not None:
            save_rollout(checkpoints, run)
        if finished is not None:  # (the rollout of every step goes before the next one is recorded)
            runs.append(finished(run))
            del run
            release(collect=True)  # (a loop's recorder is freed with the cycles it sits in)
        else:
            runs.append(run)
    return runs
