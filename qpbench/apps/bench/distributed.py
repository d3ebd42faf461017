"""``qpbench bench``, section 6: the distributed step.

- the per-step time of ``best-response`` and ``distributed-ntznn`` with one round per step (all
  agents: their views, the round's messages through the channel, their updates and actions),
  against the number of arms on the grid ``swarm`` family, with the fitted growth exponent;
- at 8 arms (the pentagram), the ratio of that step to the centralised ``exact-structured`` step
  on the same snapshots (the contenders taking turns, as in the other sections).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from qpbench.apps.bench.timing import round_robin
from qpbench.backends import create_backend
from qpbench.model.instance import instantiate
from qpbench.spec.problem import load_problem

DISTRIBUTED = ("best-response", "distributed-ntznn")


def _snapshots(problem, count: int):
    inst = instantiate(problem)
    rng = np.random.default_rng(0)
    return [
        inst.builder.build(problem.period * k, inst.q0, rng.uniform(-0.1, 0.1, inst.q0.size), k)[0]
        for k in range(count)
    ]


def distributed_step(
    sizes: tuple[int, ...] = (8, 64, 256, 1024), repeats: int = 20, steps: int = 2000, fit_from: int = 64
) -> dict[str, Any]:
    """Section 5 (module docstring)."""
    table = []
    for s in sizes:
        problem = load_problem("swarm", [f"arms.count={s}"])
        qps = _snapshots(problem, max(repeats, 3) + 1)
        row = {"arms": s}
        for name in DISTRIBUTED:
            timed = round_robin({name: create_backend(name, channel={"rounds": 1})}, qps, problem.period, 1)
            row[name] = timed[name]["median_us"]
        table.append(row)
    exponents = {}
    for name in DISTRIBUTED:
        pts = [(r["arms"], r[name]) for r in table if r["arms"] >= fit_from]
        if len(pts) >= 2:
            exponents[name] = float(np.polyfit(np.log([p[0] for p in pts]), np.log([p[1] for p in pts]), 1)[0])
    problem = load_problem("pentagram", [f"time.duration={steps * 0.001}"])
    qps = _snapshots(problem, steps)
    contenders = {"exact-structured": create_backend("exact-structured")}
    contenders.update({name: create_backend(name, channel={"rounds": 1}) for name in DISTRIBUTED})
    timed = round_robin(contenders, qps, problem.period, min(100, steps // 10))
    base = timed["exact-structured"]["median_us"]
    at8 = [
        {
            "solver": key,
            "median_us": v["median_us"],
            "p95_us": v["p95_us"],
            "vs_exact_structured": v["median_us"] / base,
        }
        for key, v in timed.items()
    ]
    return {"table": table, "exponents": exponents, "fit_from": fit_from, "pentagram": at8}
