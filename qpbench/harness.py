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
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .problem import Problem
from .replay import ReferenceSequence, ReplayResult, reference_sequence, replay
from .simulate import Rollout, rollout
from .solver_config import SolverEntry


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


def warm_cold_variants(entry: SolverEntry) -> list[tuple[str, str, SolverEntry]]:
    """``(label, mode, entry)`` pairs: warm and cold for warm-startable backends, else one."""
    backend = entry.create()
    caps = backend.capabilities
    if caps.dynamic:
        return [(entry.label, "dynamic", entry)]
    if caps.warm_start and "warm_start" in backend.settings:
        warm = SolverEntry(f"{entry.label} (warm)", entry.backend, {**entry.settings, "warm_start": True})
        cold = SolverEntry(f"{entry.label} (cold)", entry.backend, {**entry.settings, "warm_start": False})
        return [(warm.label, "warm", warm), (cold.label, "cold", cold)]
    return [(entry.label, "-", entry)]


def open_loop(problem: Problem, entries: list[SolverEntry], sequence: ReferenceSequence | None = None,
              steps: int | None = None, cache_dir=None) -> list[OpenLoopRun]:
    """Replay the reference sequence through every solver (warm and cold where it applies)."""
    if sequence is None:
        sequence = reference_sequence(problem, steps, cache_dir)
    runs = []
    for entry in entries:
        for label, mode, variant in warm_cold_variants(entry):
            backend = variant.create()
            backend.name = label
            if problem.noise is not None and problem.noise.channel == "dynamics" and backend.capabilities.dynamic:
                backend.noise = problem.noise.model
                backend.settings["noise"] = problem.noise.model.spec()
            result = replay(backend, sequence, keep_solutions=False)
            runs.append(OpenLoopRun(label, variant.backend, mode, result, dict(backend.settings)))
    return runs


def closed_loop(problem: Problem, entries: list[SolverEntry], instance=None,
                progress: Callable[[str, int], Callable[[int], None]] | None = None) -> list[Rollout]:
    """One rollout per solver, every solver from the same initial state."""
    instance = instance or problem.instantiate()
    runs = []
    for entry in entries:
        backend = entry.create()
        tick = progress(entry.label, problem.steps + 1) if progress else None
        runs.append(rollout(problem, backend, instance=instance, on_step=tick))
        if progress:
            tick(-1)
    return runs
