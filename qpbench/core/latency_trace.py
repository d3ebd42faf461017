"""Recorded latency sequences read without trusting them: the ``trace`` and ``profile`` files of
``[realtime]`` (:mod:`qpbench.spec.realtime`, :mod:`qpbench.engine.realtime`).

A latency file is a table with one row per control step (or per step and arm, as a run's
``steps.parquet`` has them): ``step`` (the step index ``k``, integers ``0, 1, ..., n - 1``),
``rt_latency`` (the latency of the solve that started at ``t_k``, in control periods; NaN where
no solve started) and, optionally, ``solver`` (the label of the solver that ran; a file with
several solvers is read for one of them). A Parquet file is read with pyarrow (its columns only:
nothing in it is unpickled or executed), a CSV file with pandas' C parser; any other suffix is
refused. Rows of one step (one per arm) must agree.

A measured run's ``steps.parquet`` is such a file as it is written.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

#: The columns a latency file must have, and the one it may have.
REQUIRED = ("step", "rt_latency")
OPTIONAL = ("solver",)
#: The longest latency a file may give (periods): past it no answer of a run could ever act.
MAX_PERIODS = 1e9


class LatencyFileError(ValueError):
    """A latency file that cannot be read or does not hold a latency sequence."""


def _table(path: Path) -> pd.DataFrame:
    """The file's ``step``, ``rt_latency`` and (when present) ``solver`` columns."""
    suffix = path.suffix.lower()
    try:
        if suffix == ".parquet":
            names = pq.read_schema(path).names
            missing = [c for c in REQUIRED if c not in names]
            if missing:
                raise LatencyFileError(f"{path}: has no column {missing[0]!r} (a latency file needs {list(REQUIRED)})")
            columns = [c for c in (*REQUIRED, *OPTIONAL) if c in names]
            return pq.read_table(path, columns=columns).to_pandas()
        if suffix == ".csv":
            frame = pd.read_csv(path, engine="c")
        else:
            raise LatencyFileError(
                f"{path}: a latency file is .parquet or .csv, not {suffix or 'a file without suffix'!r}"
            )
    except (OSError, ValueError) as exc:
        if isinstance(exc, LatencyFileError):
            raise
        raise LatencyFileError(f"{path}: cannot be read as a latency file ({type(exc).__name__}: {exc})") from None
    missing = [c for c in REQUIRED if c not in frame.columns]
    if missing:
        raise LatencyFileError(f"{path}: has no column {missing[0]!r} (a latency file needs {list(REQUIRED)})")
    return frame[[c for c in (*REQUIRED, *OPTIONAL) if c in frame.columns]]


def solvers_in(path: str | Path) -> list[str]:
    """The solver labels of a latency file (empty when it has no ``solver`` column)."""
    frame = _table(Path(path))
    return sorted(map(str, frame["solver"].unique())) if "solver" in frame.columns else []


def read_latencies(path: str | Path, solver: str | None = None, *, finite: bool = False) -> np.ndarray:
    """The latency sequence (periods, one per step ``0..n-1``) of ``path``, for ``solver`` when
    the file has a ``solver`` column (required then, unless the file holds one solver only).

    ``finite``: every step must have a latency (a platform profile); otherwise NaN marks a step
    where no solve started (a replayed run: skipped by its trigger or its busy solver).

    Raises :class:`LatencyFileError` naming the file, the column or the step."""
    path = Path(path)
    frame = _table(path)
    if "solver" in frame.columns:
        labels = sorted(map(str, frame["solver"].unique()))
        if solver is None or solver not in labels:
            if solver is not None or len(labels) != 1:
                raise LatencyFileError(
                    f"{path}: holds no trace of solver {solver!r} (its solvers: {', '.join(labels) or 'none'})"
                )
            solver = labels[0]
        frame = frame[frame["solver"].astype(str) == solver]
    step = frame["step"]
    if not pd.api.types.is_integer_dtype(step) or not pd.api.types.is_numeric_dtype(frame["rt_latency"]):
        raise LatencyFileError(f"{path}: column 'step' must hold integers and 'rt_latency' numbers (periods)")
    if frame.empty:
        raise LatencyFileError(f"{path}: holds no step")
    latency = frame["rt_latency"].to_numpy(dtype=float)
    steps = step.to_numpy(dtype=np.int64)
    order = np.unique(steps)
    if order[0] != 0 or not np.array_equal(order, np.arange(order.size)):
        raise LatencyFileError(f"{path}: its steps must be 0, 1, ..., n - 1 (got {order[:5].tolist()}...)")
    values = np.full(order.size, np.nan)
    seen = np.zeros(order.size, dtype=bool)
    for k, value in zip(steps, latency, strict=True):
        if seen[k] and not (values[k] == value or (np.isnan(values[k]) and np.isnan(value))):
            raise LatencyFileError(f"{path}: the rows of step {k} disagree on rt_latency ({values[k]!r}, {value!r})")
        values[k], seen[k] = value, True
    bad = ~np.isnan(values) & ~((values >= 0) & (values <= MAX_PERIODS))
    if finite:
        bad |= np.isnan(values)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        what = "a number of periods" if finite else "a number of periods or NaN (no solve)"
        raise LatencyFileError(
            f"{path}: rt_latency at step {k} is {values[k]!r}; it must be {what} in [0, {MAX_PERIODS:g}]"
        )
    return values
