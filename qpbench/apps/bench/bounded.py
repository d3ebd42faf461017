"""The bench of the bounded problems (``qpbench bench``, section 8): per-step solve time of every
inequality-capable backend on bounded sequences, round-robin on the same snapshots (as the rest
of :mod:`qpbench.apps.bench.suite`), and the structured bounded solve against the unconstrained one, per
number of arms.

- ``bounded_solvers``: the ``high-accuracy`` backends that take bounds, on the window of
  ``pentagram-limited`` where the elbows reach their limit and on the start of
  ``point-to-point-limited`` (the soft task), and on ``pentagram-torque`` from just before its
  elbows' torque rows enter the active set (``G x <= h`` with the bounds); ratio to
  ``exact-structured``.
- ``bounded_scaling``: ``exact-structured`` on the ``swarm`` family (grid graph) with the UR5's
  velocity and acceleration limits (soft task, ``w = 1000``; random joint speeds so that bounds
  bind) against the unconstrained QP of the same states (scheme (10) as built without limits),
  with the fitted growth exponent.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from qpbench.apps.bench.timing import growth_exponents, random_snapshots, round_robin
from qpbench.backends import create_backend
from qpbench.core.qp import QPSnapshot
from qpbench.engine.simulate import rollout
from qpbench.engine.solver_config import load_solver_config
from qpbench.model.instance import instantiate
from qpbench.spec.problem import load_problem

WINDOWS = {"pentagram-limited": (1700, None), "point-to-point-limited": (0, None), "pentagram-torque": (2840, None)}


def window(problem: str, start: int, steps: int) -> tuple[list[QPSnapshot], float]:
    """The QPs of steps ``start .. start + steps - 1`` of ``problem``'s closed loop with
    ``exact-structured`` (the sequences the bench times: :data:`WINDOWS`), and its control period (s)."""
    resolved = load_problem(problem)
    qps: list[QPSnapshot] = []
    rollout(resolved, create_backend("exact-structured"), steps=start + steps - 1, on_qp=qps.append, noise=None)
    return qps[start:], resolved.period


def bounded_solvers(steps: int = 1000, warmup: int = 100) -> list[dict[str, Any]]:
    rows = []
    for problem, (start, _) in WINDOWS.items():
        qps, period = window(problem, start, steps)
        contenders = {}
        for entry in load_solver_config("high-accuracy", problem):
            backend = entry.create()
            if backend.capabilities.inequalities and not backend.capabilities.dynamic:
                contenders[entry.label] = backend
        timed = round_robin(contenders, qps, period, warmup)
        base = timed["exact-structured"]["median_us"]
        for label, stats in timed.items():
            rows.append(
                {
                    "problem": problem,
                    "solver": label,
                    "median_us": stats["median_us"],
                    "p95_us": stats["p95_us"],
                    "vs_exact_structured": stats["median_us"] / base,
                }
            )
    return rows


def bounded_row(s: int, repeats: int = 5) -> dict[str, Any]:
    """exact-structured on ``repeats`` bounded snapshots of the ``s``-arm swarm (soft task,
    velocity and acceleration limits) against the same snapshots' unconstrained QPs (the task's
    ``A``, ``b`` and cost without the bounds): medians (us), their ratio, the active share."""
    problem = load_problem(
        "swarm",
        [
            f"arms.count={s}",
            'limits.apply=["velocity", "acceleration"]',
            "limits.velocity_gain=100.0",
            'limits.task="soft"',
            "limits.weight=1000.0",
        ],
    )
    inst = instantiate(problem)
    qps = random_snapshots(inst, repeats + 1, 2.0)
    plain = [
        QPSnapshot(
            P=inst.builder.P,
            q=qp.structure.cost,
            A=qp.structure.task_A,
            b=qp.structure.task_b,
            t=qp.t,
            step=qp.step,
            structure=qp.structure,
        )
        for qp in qps
    ]
    bounded = round_robin({"bounded": create_backend("exact-structured")}, qps, problem.period, 1)["bounded"]
    unconstrained = round_robin({"plain": create_backend("exact-structured")}, plain, problem.period, 1)["plain"]
    active = np.mean([create_backend("exact-structured").solve(qp).extras["active_set_size"] / qp.n for qp in qps])
    return {
        "arms": s,
        "joints": inst.builder.N,
        "bounded_us": bounded["median_us"],
        "unconstrained_us": unconstrained["median_us"],
        "ratio": bounded["median_us"] / unconstrained["median_us"],
        "active_share": float(active),
    }


def bounded_scaling(
    sizes: tuple[int, ...] = (8, 64, 256, 1024), repeats: int = 5, fit_from: int = 64
) -> dict[str, Any]:
    """:func:`bounded_row` at each size, and the bounded solve's growth exponent."""
    table = [bounded_row(s, repeats) for s in sizes]
    exponent = growth_exponents(table, ["bounded_us"], fit_from).get("bounded_us")
    return {"table": table, "exponent": exponent, "fit_from": fit_from}
