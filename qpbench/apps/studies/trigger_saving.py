"""What event triggering saves in compute, beside what it saves in solves.

:func:`trigger_saving` runs the always-solve loop and the event-triggered loop (``trigger =
"error"`` at ``threshold``, m) of one problem and solver in alternating turns (always, triggered,
always, ...: both see the same machine state on average), ``turns`` of each, and compares:

- ``solves_saved``: ``1 - solves_triggered / solves_always`` (the trace's own count);
- ``compute_saved``: ``1 - C_triggered / C_always``, with ``C`` a rollout's controller compute on
  the loop thread's CPU clock, build + conversion + solve, summed over its steps (the median
  over the turns). The records' own kinematics (the consensus state each step records, and the
  trigger reads) and the trigger's decision are ``record_cpu_s``, reported apart; the
  always-solve loop computes the kinematics inside its build (one pass for both);
- ``compute_saved_with_records``: the same with the triggered loop's ``record_cpu_s`` counted as
  controller compute (the trigger reads the tracking error they give: a real controller pays it);
- ``cpu_per_solve_us`` (always, triggered): the median build + conversion + solve CPU time of a
  solved step after step 0 in each loop (a solve after skipped steps may cost more: colder caches);
- ``saved_gap``: ``solves_saved - compute_saved`` (what the triggered loop still pays per step).
"""

from __future__ import annotations

import statistics
from typing import Any

import numpy as np

from qpbench.backends import create_backend
from qpbench.core.records import Rollout
from qpbench.engine.simulate import rollout
from qpbench.spec.problem import load_problem


def controller_cpu_s(run: Rollout) -> float:
    """Build + conversion + solve CPU time of ``run`` (s), over every recorded step."""
    parts = (run.build_cpu_ns, run.convert_cpu_ns, run.solve_cpu_ns)
    return float(sum(int(np.sum(p)) for p in parts if p is not None)) * 1e-9


def trigger_saving(
    problem: str, solver: str, threshold: float, turns: int = 3, overrides: tuple[str, ...] = ()
) -> dict[str, Any]:
    """The module docstring's comparison for ``problem`` (a name or file) and ``solver``."""
    always = load_problem(problem, list(overrides))
    triggered = load_problem(problem, [*overrides, 'realtime.trigger="error"', f"realtime.threshold={threshold!r}"])
    cpu: dict[str, list[float]] = {"always": [], "triggered": []}
    records: list[float] = []
    per_solve: dict[str, list[float]] = {"always": [], "triggered": []}
    solves = {}
    for _ in range(turns):
        for name, spec in (("always", always), ("triggered", triggered)):
            run = rollout(spec, create_backend(solver))
            if run.status != "solved":
                raise RuntimeError(
                    f"{solver} on {problem} ({name}): {run.status} at step {run.failed_step}: {run.reason}"
                )
            cpu[name].append(controller_cpu_s(run))
            per_solve[name].append(_per_solve_us(run))
            solves[name] = int(run.realtime.solved.sum()) if run.realtime is not None else len(run.t)
            if name == "triggered":
                records.append(float(np.sum(run.record_cpu_ns)) * 1e-9)
    c_always, c_triggered = statistics.median(cpu["always"]), statistics.median(cpu["triggered"])
    solves_saved = 1 - solves["triggered"] / solves["always"]
    compute_saved = 1 - c_triggered / c_always
    return {
        "problem": problem,
        "solver": solver,
        "threshold_m": threshold,
        "turns": turns,
        "solves_always": solves["always"],
        "solves_triggered": solves["triggered"],
        "solves_saved": solves_saved,
        "cpu_always_s": c_always,
        "cpu_triggered_s": c_triggered,
        "compute_saved": compute_saved,
        "compute_saved_with_records": 1 - (c_triggered + statistics.median(records)) / c_always,
        "saved_gap": solves_saved - compute_saved,
        "record_cpu_s": statistics.median(records),
        "cpu_per_solve_always_us": statistics.median(per_solve["always"]),
        "cpu_per_solve_triggered_us": statistics.median(per_solve["triggered"]),
    }


def _per_solve_us(run: Rollout) -> float:
    """The median build + conversion + solve CPU time (µs) of ``run``'s solved steps after step 0."""
    solved = run.realtime.solved.copy() if run.realtime is not None else np.ones(len(run.t), dtype=bool)
    solved[0] = False
    total = run.build_cpu_ns + run.convert_cpu_ns + run.solve_cpu_ns
    return float(np.median(total[solved])) / 1e3 if solved.any() else float("nan")
