"""qpbenchmark's metrics per settings group: success rates and shifted geometric means of time.

qpbenchmark (``qpbenchmark/results.py``, ``report.py``, ``test_set.py``, version 2.7) judges
every solve of a test set against the tolerances of a settings group and averages runtimes with
a shifted geometric mean. The same rules here, on the steps of an open-loop replay, so that
qpbench's figures compare with its reports:

- a step **succeeds** in group ``g`` when the backend found a solution (status ``solved``) and
  ``primal_residual < primal_g``, ``dual_residual < dual_g`` and ``duality_gap < gap_g`` (strict,
  NaN fails: a backend that returns no duals cannot succeed), the residuals as
  :mod:`qpbench.analysis.accuracy` computes them with qpbenchmark's definitions; the success
  rate is the percentage of steps that succeed;
- the **shifted geometric mean** of the runtimes ``t_k`` (s) is
  ``sgm = exp(mean(log(t_k + sh))) - sh`` with ``sh = 10`` (:data:`SHIFT`), where a step not
  found counts the time limit, ``10 s`` (:data:`TIME_LIMIT`, qpbenchmark's default
  ``runtime`` tolerance); the table gives each solver's ``sgm`` divided by the best solver's, as
  qpbenchmark does. The runtime of a step is qpbench's solve time plus its conversion time
  (``solve_time_ns + convert_time_ns``: qpbenchmark times the whole ``solve_problem`` call, the
  conversion to the solver's format included).

The groups (:data:`GROUPS`) are qpbenchmark's ``default`` (tolerances 1 on the three
residuals), ``high_accuracy`` (1e-9) and ``low_accuracy`` (1e-3), spelled ``default``,
``high-accuracy`` and ``low-accuracy`` as qpbench's solver configurations that set each solver's
own tolerances for them (``solvers/high-accuracy.toml``, ``low-accuracy.toml``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from qpbench.core.status import SOLVED

#: qpbenchmark's shift of the runtime's shifted geometric mean (s; ``report.py``).
SHIFT = 10.0
#: The runtime a step that was not found counts (s): qpbenchmark's default time limit
#: (``TestSet.define_tolerances(runtime=10.0)``).
TIME_LIMIT = 10.0


@dataclass(frozen=True)
class Tolerance:
    """A settings group's tolerances on the primal residual, the dual residual and the duality gap."""

    primal: float
    dual: float
    gap: float


#: qpbenchmark's settings groups and their tolerances (``qpbenchmark/test_set.py``).
GROUPS: dict[str, Tolerance] = {
    "default": Tolerance(1.0, 1.0, 1.0),
    "high-accuracy": Tolerance(1e-9, 1e-9, 1e-9),
    "low-accuracy": Tolerance(1e-3, 1e-3, 1e-3),
}


def successes(
    status: Sequence[str], primal: np.ndarray, dual: np.ndarray, gap: np.ndarray, tol: Tolerance
) -> np.ndarray:
    """Per step, whether it succeeds in the group of ``tol`` (found, and the three residuals
    strictly below their tolerances; NaN fails)."""
    found = np.array([s == SOLVED for s in status], dtype=bool)
    with np.errstate(invalid="ignore"):
        return found & (np.asarray(primal) < tol.primal) & (np.asarray(dual) < tol.dual) & (np.asarray(gap) < tol.gap)


def shifted_geometric_mean(values: np.ndarray, shift: float = SHIFT) -> float:
    """``exp(mean(log(v + shift))) - shift`` of non-negative ``values`` (qpbenchmark's ``shgeom``);
    NaN for no values."""
    values = np.asarray(values, dtype=float)
    if not values.size:
        return math.nan
    if (values < 0).any() or shift < 1.0:
        raise ValueError(f"a shifted geometric mean needs non-negative values and a shift >= 1, got shift {shift}")
    return float(np.exp(np.sum(np.log(values + shift)) / values.size) - shift)


def runtimes(status: Sequence[str], solve_time_ns: np.ndarray, convert_time_ns: np.ndarray) -> np.ndarray:
    """Per step, the runtime qpbenchmark would average (s): solve plus conversion time when the
    step was found, :data:`TIME_LIMIT` when it was not."""
    found = np.array([s == SOLVED for s in status], dtype=bool)
    seconds = (np.asarray(solve_time_ns, dtype=float) + np.asarray(convert_time_ns, dtype=float)) / 1e9
    return np.where(found, seconds, TIME_LIMIT)


def group_row(replay, group: str, warmup: int = 0) -> dict[str, float]:
    """The group's figures of one replay (:class:`qpbench.engine.replay.ReplayResult`):
    ``success_rate`` (%) over every step, ``shgeom_time_s`` (the shifted geometric mean of its
    runtimes after the first ``warmup`` steps, ``metrics.warmup_steps``, at most half of them) and
    the number of steps. The warm-up is left out as in every runtime statistic of qpbench: with
    qpbenchmark's shift of 10 s the mean is nearly the arithmetic mean, and a first solve that
    loads or compiles a kernel (2 s for a structured exact solve, 3 s for NTZNN, against about
    10 us a step after it) would decide the ratio of a 3000-step sequence alone."""
    tol = GROUPS[group]
    ok = successes(
        replay.status,
        replay.metrics["primal_residual"],
        replay.metrics["dual_residual"],
        replay.metrics["duality_gap"],
        tol,
    )
    times = runtimes(replay.status, replay.solve_time_ns, replay.convert_time_ns)
    times = times[min(max(int(warmup), 0), times.size // 2) :]
    return {
        "success_rate": 100.0 * float(ok.mean()) if ok.size else math.nan,
        "shgeom_time_s": shifted_geometric_mean(times),
        "steps": int(ok.size),
    }


def relative_to_best(values: Sequence[float]) -> list[float]:
    """Each value divided by the smallest finite one (qpbenchmark's normalisation: the best is 1)."""
    finite = [v for v in values if math.isfinite(v)]
    best = min(finite) if finite else math.nan
    return [v / best if math.isfinite(v) and best > 0 else math.nan for v in values]
