"""The bench's timing: contenders timed in alternating turns on the same QP sequence.

Every section of ``qpbench bench`` times its contenders with :func:`round_robin` (backends
through :func:`qpbench.backends.guarded_solve`, whose solve time excludes the conversion of the
snapshot; baselines as callables timing their own call) and summarises with :func:`stats`.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

from qpbench.backends import Backend, Dimensions, guarded_solve
from qpbench.core.qp import QPSnapshot


def stats(ns: list[int] | np.ndarray) -> dict[str, float]:
    """Median, 95th percentile (microseconds) and count of timings given in nanoseconds."""
    us = np.asarray(ns, dtype=float) / 1e3
    return {"median_us": float(np.median(us)), "p95_us": float(np.percentile(us, 95)), "samples": int(us.size)}


def round_robin(
    contenders: dict[str, Any], qps: list[QPSnapshot], period: float, warmup: int, chunk: int = 100
) -> dict[str, dict[str, float]]:
    """Time the contenders in turns of ``chunk`` consecutive snapshots each: every contender sees
    the whole sequence in order (warm starts and dynamic states carry on) with its caches warm
    within a turn, and a slow spell of the machine, which lasts longer than a round of turns, hits
    all of them alike. (Turns of one snapshot evict each contender's caches between its calls and
    double every time; one contender after the other lets the machine's drift into the ratios.)
    The order of the turns is reversed every other round: a turn finds the caches warm from the
    turn before it when the two share the snapshots' arrays (a backend and its qpsolvers twin),
    so no contender may always come second.
    A contender is a backend (set up on the first snapshot; its solve and its conversion timed by
    :func:`guarded_solve`) or a callable ``f(k) -> ns`` (a baseline timing its own call on
    snapshot ``k``). Returns each one's statistics over the steps after ``warmup``."""
    backends = {key: c for key, c in contenders.items() if isinstance(c, Backend)}
    for backend in backends.values():
        backend.setup(Dimensions.of(qps[0], period), qps[0])
    solve: dict[str, list[int]] = {key: [] for key in contenders}
    total: dict[str, list[int]] = {key: [] for key in backends}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        order = list(contenders.items())
        for round_, first in enumerate(range(0, len(qps), chunk)):
            for key, contender in order if round_ % 2 == 0 else order[::-1]:
                for k in range(first, min(first + chunk, len(qps))):
                    time_one(key, contender, k, qps[k], key in backends, warmup, solve, total)
    out = {}
    for key in contenders:
        out[key] = stats(solve[key])
        if key in backends:
            out[key]["with_conversion_median_us"] = stats(total[key])["median_us"]
    return out


def time_one(
    key,
    contender,
    k: int,
    qp: QPSnapshot,
    is_backend: bool,
    warmup: int,
    solve: dict[str, list[int]],
    total: dict[str, list[int]],
) -> None:
    if is_backend:
        sol = guarded_solve(contender, qp)
        if not sol.ok:
            raise RuntimeError(f"{contender.name} failed at step {qp.step}: {sol.reason}")
        elapsed, converted = sol.solve_time_ns, sol.solve_time_ns + sol.convert_time_ns
    else:
        elapsed = converted = contender(k)
    if k >= warmup:
        solve[key].append(elapsed)
        if is_backend:
            total[key].append(converted)


def growth_exponents(table: list[dict[str, Any]], columns: Sequence[str], fit_from: int) -> dict[str, float]:
    """Per column, the exponent ``p`` of ``time ~ arms^p`` fitted by least squares in log-log over
    the rows of ``table`` with ``arms >= fit_from`` and a finite time; a column with fewer than
    two such rows has none."""
    out = {}
    for name in columns:
        pts = [(r["arms"], r[name]) for r in table if r["arms"] >= fit_from and np.isfinite(r[name])]
        if len(pts) >= 2:
            out[name] = float(np.polyfit(np.log([p[0] for p in pts]), np.log([p[1] for p in pts]), 1)[0])
    return out


def random_snapshots(instance: Any, count: int, speed: float, period: float = 0.001) -> list[QPSnapshot]:
    """``count`` snapshots of ``instance`` at steps ``0..count-1`` (``t = k period``, s), at its
    initial joint positions with joint speeds drawn uniformly in ``[-speed, speed]`` rad/s
    (seed 0, one draw per snapshot): QPs of a team's real size, without running a loop."""
    rng = np.random.default_rng(0)
    q0 = instance.q0
    return [instance.builder.build(period * k, q0, rng.uniform(-speed, speed, q0.size), k)[0] for k in range(count)]
