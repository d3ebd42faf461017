"""Aggregates across problems, as qpbenchmark defines them.

- Success rate: the fraction of problems a solver solved (its rollout completed and met
  ``metrics.success_error``).
- Shifted geometric mean of a per-problem cost ``c_p`` (here the median solve time per step, in
  microseconds) with shift ``sh``: ``sgm = exp(mean_p log(c_p + sh)) - sh``. The shift (10 us)
  keeps problems solved in a few microseconds from dominating. A problem the solver failed counts
  at a penalty of 10 times the largest cost any solver had on it. Reported as the ratio to the best
  solver's value (1 = best), as qpbenchmark reports it.
- Dolan-More performance profile: with ``r_ps = c_ps / min_s c_ps`` the ratio of solver ``s`` to
  the best on problem ``p`` (infinite when ``s`` failed), ``rho_s(tau)`` is the fraction of
  problems with ``r_ps <= tau``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from qpbench.core.status import NOT_APPLICABLE, SOLVED

SHIFT_US = 10.0
FAILURE_PENALTY = 10.0


def shifted_geometric_means(costs: pd.DataFrame, shift: float = SHIFT_US) -> pd.Series:
    """``costs``: rows = problems, columns = solvers, NaN where the solver failed. Returns the
    shifted geometric mean of each solver divided by the best solver's."""
    penalised = costs.copy()
    worst = costs.max(axis=1, skipna=True)
    for column in penalised.columns:
        penalised[column] = penalised[column].fillna(FAILURE_PENALTY * worst)
    sgm = np.exp(np.log(penalised + shift).mean(axis=0)) - shift
    return sgm / sgm.min()


def performance_profiles(costs: pd.DataFrame) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``{solver: (taus, rho)}`` step functions of the Dolan-More profiles of ``costs``."""
    best = costs.min(axis=1, skipna=True)
    ratios = costs.div(best, axis=0)
    finite = ratios.to_numpy(dtype=float)
    finite = finite[np.isfinite(finite)]
    top = float(finite.max()) * 1.5 if finite.size else 2.0
    out = {}
    for solver in costs.columns:
        r = np.sort(ratios[solver].to_numpy(dtype=float))
        r = np.where(np.isfinite(r), r, np.inf)
        taus = np.concatenate([[1.0], r[np.isfinite(r)], [max(top, 1.0)]])
        rho = np.array([(r <= tau).mean() for tau in taus])
        out[solver] = (taus, rho)
    return out


def success_rates(success: pd.DataFrame) -> pd.Series:
    """``success``: rows = problems, columns = solvers, booleans. Fraction solved per solver."""
    return success.astype(float).mean(axis=0)


#: Statuses of a whole cell (its one row in the results), as opposed to a solver run's status.
CELL_FAILED, INTERRUPTED, PENDING = "cell-failed", "interrupted", "pending"
CELL_STATUSES = (CELL_FAILED, INTERRUPTED, PENDING)
#: Solver-run statuses that are not failures (see ``qpbench run``'s exit code).
RUN_OK = (SOLVED, NOT_APPLICABLE)


@dataclass(frozen=True)
class SweepCounts:
    """What a sweep's results hold: cells by state, and the solver runs inside finished cells by
    status (``failed_runs``: every status but solved and not-applicable, diverged included)."""

    cells: int
    done: int
    failed_cells: int
    interrupted: int
    pending: int
    runs: int
    solved: int
    diverged: int
    failed_runs: int

    @property
    def ok(self) -> bool:
        """No failed cell and no failed or diverged solver run."""
        return self.failed_cells == 0 and self.failed_runs == 0

    def describe(self) -> str:
        text = f"{self.cells} cells: {self.done} done, {self.failed_cells} failed"
        if self.interrupted:
            text += f", {self.interrupted} interrupted"
        if self.pending:
            text += f", {self.pending} not run"
        text += (
            f"; {self.runs} solver runs in the done cells: {self.solved} solved, "
            f"{self.failed_runs - self.diverged} failed, {self.diverged} diverged"
        )
        return text


def count(results: pd.DataFrame) -> SweepCounts:
    """The :class:`SweepCounts` of a results table."""
    if not len(results):
        return SweepCounts(0, 0, 0, 0, 0, 0, 0, 0, 0)
    status = results["status"].astype(str)
    per_cell = results.assign(status=status).groupby("cell", sort=False)["status"].first()
    runs = status[~status.isin(CELL_STATUSES)]
    return SweepCounts(
        cells=int(results["cell"].nunique()),
        done=int((~per_cell.isin(CELL_STATUSES)).sum()),
        failed_cells=int((per_cell == CELL_FAILED).sum()),
        interrupted=int((per_cell == INTERRUPTED).sum()),
        pending=int((per_cell == PENDING).sum()),
        runs=int(len(runs)),
        solved=int((runs == "solved").sum()),
        diverged=int((runs == "diverged").sum()),
        failed_runs=int((~runs.isin(RUN_OK)).sum()),
    )
