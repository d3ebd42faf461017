"""Warm-start gains, step by step: what a warm start saves, against the active-set changes that predict it.

For a solver replayed warm and cold on the same QPs (the open loop's ``<label> (warm)`` and
``<label> (cold)``), at every step ``k`` both solved:

- the **iteration ratio** ``r_it(k) = it_warm(k) / it_cold(k)`` (steps where the cold solve took
  at least one iteration and both report a count) and the **time ratio**
  ``r_t(k) = t_warm(k) / t_cold(k)`` (solve times, s/s); below 1 the warm start gains;
- the **active-set changes** of the reference (:class:`qpbench.analysis.inequality_reference.InequalityReference`)
  from step ``k - 1`` to ``k``: bounds entering (``x_i`` reaches a bound it was off, or switches
  side) and leaving, rows of ``G x <= h`` entering and leaving (0 at the first step).

The summaries are percentiles (10th, 50th, 90th) of each ratio over the paired steps, overall and
by the number of changes per step (:data:`CHANGE_BINS`).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

#: The bins of active-set changes per step: ``(low, high, label)``, inclusive.
CHANGE_BINS = ((0, 0, "0"), (1, 1, "1"), (2, 3, "2-3"), (4, 7, "4-7"), (8, 10**9, "8+"))
#: The percentiles of the ratios.
PERCENTILES = (10, 50, 90)


def active_set_changes(reference) -> dict[str, np.ndarray]:
    """Per step, the bounds and rows entering and leaving the reference's active set:
    ``bounds_in``, ``bounds_out``, ``rows_in``, ``rows_out`` (int arrays of the sequence's
    length; a bound whose side switches counts once in each)."""
    box = np.asarray(reference.active_box, dtype=np.int8)
    rows = np.asarray(reference.active_ineq, dtype=bool).astype(np.int8)
    K = len(box)
    out = {key: np.zeros(K, dtype=np.int64) for key in ("bounds_in", "bounds_out", "rows_in", "rows_out")}
    for name, active in (("bounds", box), ("rows", rows)):
        if K < 2 or active.ndim != 2 or not active.shape[1]:
            continue
        prev, now = active[:-1], active[1:]
        changed = now != prev
        out[f"{name}_in"][1:] = np.count_nonzero(changed & (now != 0), axis=1)
        out[f"{name}_out"][1:] = np.count_nonzero(changed & (prev != 0), axis=1)
    return out


def warm_cold_pairs(frame: pd.DataFrame) -> list[str]:
    """The labels ``X`` with both ``X (warm)`` and ``X (cold)`` replays in the per-step frame
    (``open_loop.parquet``), in the frame's order."""
    labels = list(dict.fromkeys(frame["solver"]))
    return [
        label[: -len(" (warm)")] for label in labels if label.endswith(" (warm)") and label[:-7] + " (cold)" in labels
    ]


def paired_steps(frame: pd.DataFrame, base: str, changes: dict[str, list[int]] | None = None) -> pd.DataFrame:
    """Per step both solved: ``step``, ``iteration_ratio`` (NaN where a count is missing or the
    cold count is 0), ``time_ratio`` and, with ``changes`` (by step index, as
    :func:`active_set_changes`, with a ``step`` list), ``changes`` (all four summed) and each kind."""
    warm = frame[frame["solver"] == f"{base} (warm)"].set_index("step")
    cold = frame[frame["solver"] == f"{base} (cold)"].set_index("step")
    steps = warm.index.intersection(cold.index)
    warm, cold = warm.loc[steps], cold.loc[steps]
    both = (warm["status"] == "solved") & (cold["status"] == "solved")
    warm, cold = warm[both], cold[both]
    it_w, it_c = warm["iterations"].astype(float), cold["iterations"].astype(float)
    usable = (it_w >= 0) & (it_c > 0)  # (a missing count is recorded as -1)
    out = pd.DataFrame(
        {
            "step": warm.index.to_numpy(),
            "iteration_ratio": np.where(usable, it_w / it_c.where(it_c > 0, np.nan), np.nan),
            "time_ratio": (warm["solve_time_us"] / cold["solve_time_us"]).to_numpy(),
        }
    )
    if changes is not None:
        index = {int(s): i for i, s in enumerate(changes["step"])}
        where = [index.get(int(s)) for s in out["step"]]
        total = np.zeros(len(out), dtype=np.int64)
        for key in ("bounds_in", "bounds_out", "rows_in", "rows_out"):
            values = np.array([changes[key][i] if i is not None else 0 for i in where], dtype=np.int64)
            out[key] = values
            total += values
        out["changes"] = total
    return out


def _percentiles(values: pd.Series, prefix: str) -> dict[str, float]:
    values = values.dropna()
    return {f"{prefix}_p{p}": float(np.percentile(values, p)) if len(values) else float("nan") for p in PERCENTILES}


def gain_summary(pairs: pd.DataFrame, base: str) -> dict[str, float]:
    """One row of a solver's paired ratios: steps compared and the percentiles of each ratio."""
    return {
        "solver": base,
        "steps": len(pairs),
        **_percentiles(pairs["iteration_ratio"], "iteration_ratio"),
        **_percentiles(pairs["time_ratio"], "time_ratio"),
    }


def gain_by_changes(pairs: pd.DataFrame, base: str) -> list[dict[str, float]]:
    """The medians of the ratios per bin of active-set changes per step (:data:`CHANGE_BINS`),
    bins without steps left out."""
    rows = []
    for low, high, label in CHANGE_BINS:
        part = pairs[(pairs["changes"] >= low) & (pairs["changes"] <= high)]
        if not len(part):
            continue
        rows.append(
            {
                "solver": base,
                "changes_per_step": label,
                "steps": len(part),
                "iteration_ratio_median": float(part["iteration_ratio"].median()),
                "time_ratio_median": float(part["time_ratio"].median()),
            }
        )
    return rows
