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

from ..backends import create_backend
from ..problem import load_problem

DISTRIBUTED = ("best-response", "distributed-ntznn")


def _snapshots(problem, count: int):
    inst = problem.instantiate()
    rng = np.random.default_rng(0)
    return [
        inst.builder.build(problem.period * k, inst.q0, rng.uniform(-0.1, 0.1, inst.q0.size), k)[0]
        for k in range(count)
    ]


def distributed_step(
    sizes: tuple[int, ...] = (8, 64, 256, 1024), repeats: int = 20, steps: int = 2000, fit_from: int = 64
) -> dict[str, Any]:
    """Section 5 (module docstring)."""
    from ..bench import _round_robin

    table = []
    for s in sizes:
        problem = load_problem("swarm", [f"arms.count={s}"])
        qps = _snapshots(problem, max(repeats, 3) + 1)
        row = {"arms": s}
        for name in DISTRIBUTED:
            timed = _round_robin({name: create_backend(name, channel={"rounds": 1})}, qps, problem.period, 1)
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
    timed = _round_robin(contenders, qps, problem.period, min(100, steps // 10))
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


def render(results: dict[str, Any], markdown_table) -> list[str]:
    """The section's lines of ``bench.md``."""
    import pandas as pd

    from ..report.run import growth_sentence

    if not results:
        return []
    return [
        "## 6. The distributed step (one round, all agents)",
        "",
        "Per-step time (median, us) of the distributed backends with one round per step (swarm family, grid "
        "graph): `best-response` runs the round of a perfect channel as one compiled call doing each arm's update "
        "from its own and its neighbours' rows (bit for bit the agents' arithmetic); `distributed-ntznn` runs its "
        "agents as Python objects (each arm's view, its messages through the channel, its update and action).",
        "",
        markdown_table(pd.DataFrame(results["table"]), list(results["table"][0].keys())),
        "",
        growth_sentence(results["fit_from"], results["exponents"]),
        "",
        "At 8 arms, on the pentagram snapshots, against the centralised structured exact step:",
        "",
        markdown_table(pd.DataFrame(results["pentagram"]), ["solver", "median_us", "p95_us", "vs_exact_structured"]),
        "",
    ]
