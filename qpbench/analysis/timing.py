"""The worst cases of a closed loop's timing, on both clocks (the ``timing`` columns of a summary).

Per rollout, over the solves after step 0 (the start-up solve carries one-time costs: compiled
kernels loaded, workspaces allocated) that started (under ``[realtime]``, the steps the trigger or
the busy solver did not skip):

- ``cpu_time_p99_us``, ``cpu_time_p999_us``, ``cpu_time_max_us``: the solver's compute on the loop
  thread's CPU clock (``time.thread_time_ns``), conversion plus solve, in microseconds (p99,
  p99.9 and the maximum); ``cpu_time_max_step``, ``iterations_at_cpu_max`` (-1: not reported by the
  backend) at the maximum; ``build_cpu_max_us`` the build's worst case;
- ``miss_rate_1khz``: the share of those solves whose whole compute, build + conversion + solve on
  the CPU clock, passes 1 ms (what a 1 kHz loop on an unloaded core of this machine would miss);
- under ``[realtime]``: ``latency_p999`` and ``latency_max`` (periods, the latency that counted,
  :class:`qpbench.core.records.RealtimeTrace`), ``latency_max_step`` and, at that step,
  ``iterations_at_max`` and ``active_changes_at_max`` (inequality rows whose activity changed since
  the previous solve; -1 without inequality duals); ``fallback_steps`` (steps driven by a held or
  zero command that stands in for a missed answer) and ``zeroed_steps`` (those at zero acceleration).

A rollout recorded before the CPU clocks existed has NaN in the CPU columns.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from qpbench.core.records import Rollout

#: The columns of :func:`timing_summary`.
TIMING_COLUMNS = (
    "cpu_time_p99_us",
    "cpu_time_p999_us",
    "cpu_time_max_us",
    "cpu_time_max_step",
    "iterations_at_cpu_max",
    "build_cpu_max_us",
    "miss_rate_1khz",
    "latency_p999",
    "latency_max",
    "latency_max_step",
    "iterations_at_max",
    "active_changes_at_max",
    "fallback_steps",
    "zeroed_steps",
)
#: The deadline of :data:`TIMING_COLUMNS`' ``miss_rate_1khz`` (s).
KHZ_DEADLINE = 1e-3


def started_solves(rollout: Rollout) -> np.ndarray:
    """The steps after step 0 whose solve started and returned an answer (bool per step)."""
    n = len(rollout.t)
    solved = np.isfinite(rollout.qdd).all(axis=1) if rollout.qdd.size else np.zeros(n, dtype=bool)
    if rollout.realtime is not None:
        solved &= rollout.realtime.solved
    return solved & (np.arange(n) > 0)


def _worst(values: np.ndarray, steps: np.ndarray, iterations: np.ndarray) -> dict[str, Any]:
    if values.size == 0:
        return {"p99": math.nan, "p999": math.nan, "max": math.nan, "step": -1, "iterations": -1}
    at = int(np.argmax(values))
    return {
        "p99": float(np.percentile(values, 99)),
        "p999": float(np.percentile(values, 99.9)),
        "max": float(values[at]),
        "step": int(steps[at]),
        "iterations": int(iterations[at]),
    }


def timing_summary(rollout: Rollout) -> dict[str, Any]:
    """The :data:`TIMING_COLUMNS` of ``rollout`` (module docstring)."""
    mask = started_solves(rollout)
    steps = np.flatnonzero(mask)
    row: dict[str, Any] = dict.fromkeys(TIMING_COLUMNS, math.nan)
    if rollout.solve_cpu_ns is not None and rollout.convert_cpu_ns is not None:
        cpu = (rollout.solve_cpu_ns[mask] + rollout.convert_cpu_ns[mask]) / 1e3
        worst = _worst(cpu, steps, rollout.iterations[mask])
        row.update(
            cpu_time_p99_us=worst["p99"],
            cpu_time_p999_us=worst["p999"],
            cpu_time_max_us=worst["max"],
            cpu_time_max_step=worst["step"],
            iterations_at_cpu_max=worst["iterations"],
        )
        if rollout.build_cpu_ns is not None:
            build = rollout.build_cpu_ns[mask] / 1e3
            row["build_cpu_max_us"] = float(build.max()) if build.size else math.nan
            whole = cpu + build
            row["miss_rate_1khz"] = float((whole > KHZ_DEADLINE * 1e6).mean()) if whole.size else math.nan
    trace = rollout.realtime
    if trace is not None:
        timed = mask & np.isfinite(trace.latency)
        worst = _worst(trace.latency[timed], np.flatnonzero(timed), rollout.iterations[timed])
        row.update(
            latency_p999=worst["p999"],
            latency_max=worst["max"],
            latency_max_step=worst["step"],
            iterations_at_max=worst["iterations"],
            active_changes_at_max=int(trace.active_changes[worst["step"]]) if worst["step"] >= 0 else -1,
            fallback_steps=int((trace.fallback > 0).sum()),
            zeroed_steps=int((trace.fallback == 2).sum()),
        )
    else:
        row.update(fallback_steps=0, zeroed_steps=0)
    return row
