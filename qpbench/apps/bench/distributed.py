"""``qpbench bench``, section 6: the distributed step, and the dynamic solvers of inequality QPs.

- the per-step time of ``best-response``, ``distributed-ntznn`` and ``distributed-znn`` with one
  round per step (all agents: with the perfect channel each one compiled call doing every arm's
  update from its own and its neighbours' rows), and of ``fb-znn`` and ``fb-ntznn`` (compiled,
  through the scheme's structure), against the number of arms on the grid ``swarm`` family,
  every contender taking turns with the centralised ``exact-structured`` on the same snapshots
  (:func:`~qpbench.apps.bench.timing.round_robin`), with the ratio to it and the fitted growth
  exponent;
- at 8 arms (the pentagram), the same contenders on a longer sequence of snapshots, with the
  ratio to ``exact-structured``.
"""

from __future__ import annotations

from typing import Any

from qpbench.apps.bench.timing import growth_exponents, random_snapshots, round_robin
from qpbench.backends import Backend, create_backend
from qpbench.model.instance import instantiate
from qpbench.spec.problem import load_problem

#: the distributed backends, timed with one round per step
DISTRIBUTED = ("best-response", "distributed-ntznn", "distributed-znn")
#: the dynamic solvers of inequality-constrained QPs (perturbed Fischer-Burmeister), default settings
FISCHER_BURMEISTER = ("fb-znn", "fb-ntznn")
BASELINE = "exact-structured"
CONTENDERS = (BASELINE, *DISTRIBUTED, *FISCHER_BURMEISTER)


def _snapshots(problem, count: int):
    """``count`` snapshots of ``problem`` at steps ``0..count-1``, from its initial joint
    positions and joint speeds drawn uniformly in ``[-0.1, 0.1]`` rad/s (seed 0)."""
    return random_snapshots(instantiate(problem), count, 0.1, problem.period)


def contenders() -> dict[str, Backend]:
    """Fresh backends of :data:`CONTENDERS` (the distributed ones with one round per step)."""
    out = {BASELINE: create_backend(BASELINE)}
    out.update({name: create_backend(name, channel={"rounds": 1}) for name in DISTRIBUTED})
    out.update({name: create_backend(name) for name in FISCHER_BURMEISTER})
    return out


def distributed_step(
    sizes: tuple[int, ...] = (8, 64, 256, 1024), repeats: int = 20, steps: int = 2000, fit_from: int = 64
) -> dict[str, Any]:
    """Section 6 (module docstring): per size, the median per-step solve time (us) of every
    contender (``table``) and its ratio to ``exact-structured`` (``ratios``), the growth
    exponents fitted from ``fit_from`` arms, and the 8-arm pentagram rows (``pentagram``)."""
    if repeats < 1 or steps < 10:
        raise ValueError(f"distributed_step: repeats must be >= 1 and steps >= 10, got {repeats}, {steps}")
    table, ratios = [], []
    for s in sizes:
        problem = load_problem("swarm", [f"arms.count={s}"])
        qps = _snapshots(problem, max(repeats, 3) + 1)
        timed = round_robin(contenders(), qps, problem.period, 1)
        base = timed[BASELINE]["median_us"]
        table.append({"arms": s, **{name: timed[name]["median_us"] for name in CONTENDERS}})
        ratios.append({"arms": s, **{name: timed[name]["median_us"] / base for name in CONTENDERS[1:]}})
    exponents = growth_exponents(table, CONTENDERS, fit_from)
    problem = load_problem("pentagram", [f"time.duration={steps * 0.001}"])
    qps = _snapshots(problem, steps)
    timed = round_robin(contenders(), qps, problem.period, min(100, steps // 10))
    base = timed[BASELINE]["median_us"]
    at8 = [
        {
            "solver": key,
            "median_us": v["median_us"],
            "p95_us": v["p95_us"],
            "vs_exact_structured": v["median_us"] / base,
        }
        for key, v in timed.items()
    ]
    return {
        "contenders": list(CONTENDERS),
        "table": table,
        "ratios": ratios,
        "exponents": exponents,
        "fit_from": fit_from,
        "pentagram": at8,
    }
