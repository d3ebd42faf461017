"""What the commands print on the console: the tables of ``qpbench run`` (closed loop, open loop,
the infeasibility scores, qpbenchmark's settings groups) and of ``qpbench robustness``.

The command line (:mod:`qpbench.cli`) parses and dispatches; it hands the result of a command to
these functions, which write the tables to ``out`` (default: standard output, read when called)
and the warnings and notes to ``err`` (default: standard error). Numbers print with three
significant digits (``%.3g``).
"""

from __future__ import annotations

import sys
from typing import Any, TextIO

import pandas as pd

from qpbench.analysis.infeasibility import COLUMNS as INFEASIBLE_COLUMNS
from qpbench.report.open_loop import settings_groups_text

SUMMARY_PRINT = [
    "solver",
    "status",
    "verdict",  # qpbench.analysis.verdict: the claim on the row (docs/verdicts.md)
    "tracking_error_max",
    "tracking_error_final",
    "task_residual_max",
    "joint_drift_max",
    "solve_time_median_us",
    "solve_time_p95_us",
    "infeasibility",
    "limit_violation_steps",
]
#: The real-time columns printed for a problem with a [realtime] section (qpbench.engine.realtime)
REALTIME_PRINT = ["deadline_miss_rate", "latency_p50", "latency_p99", "budget_hit_rate", "solves", "solves_skipped"]
#: Columns of SUMMARY_PRINT printed only when a row has them (limited problems, qpbench.model.limits)
OPTIONAL_PRINT = ("verdict", "task_residual_max", "infeasibility", "limit_violation_steps")
OPEN_PRINT = [
    "solver",
    "success_rate",
    "primal_error_rel_median",
    "primal_error_rel_max",
    "solve_time_median_us",
    "iterations_mean",
    "rank_accuracy",
    "rank_runtime",
]
#: The open loop's infeasibility scores of a hard task (qpbench.analysis.infeasibility)
INFEASIBLE_PRINT = ["solver", *INFEASIBLE_COLUMNS]
#: The columns of ``qpbench robustness``'s table
ROBUSTNESS_PRINT = ["solver", "model", "channel", "amplitude", "status", "tracking_error_max"]


def table_text(frame: pd.DataFrame) -> str:
    """``frame`` as plain text, without its index, numbers to three significant digits."""
    return frame.to_string(index=False, float_format=lambda v: f"{v:.3g}")


def filled(frame: pd.DataFrame, column: str) -> bool:
    """Whether ``frame`` has ``column`` with a value in some row (not NaN, not empty)."""
    if column not in frame.columns:
        return False
    values = frame[column]
    return bool((values.notna() & (values.astype(str) != "")).any())


def print_run(result: Any, out: TextIO | None = None, err: TextIO | None = None) -> None:
    """What ``qpbench run`` prints of a :class:`qpbench.apps.orchestrate.RunResult`: a line naming
    the problem and what ran, the closed loop's and the open loop's tables, the notes, and where
    the report is."""
    out, err = out or sys.stdout, err or sys.stderr
    problem = result.spec.problem
    ran = []
    if result.rollouts:
        ran.append(f"closed loop {problem.steps + 1} steps")
    if result.replays:
        ran.append(f"open loop {len(result.replays[0].result.status)} steps")
    print(
        f"problem {problem.name} (hash {problem.hash[:12]}, seed {problem.seed}), {', '.join(ran) or 'no steps'}",
        file=out,
    )
    if result.rollouts:
        print_closed_loop(result.summary, problem.realtime is not None, out, err)
    if result.replays:
        print_open_loop(result.open_loop_table, result.settings_groups, out)
    for note in result.notes:
        print(f"qpbench: note: {note}", file=err)
    print(f"wrote {result.out}/report.md with its tables, records and figures", file=out)


def print_closed_loop(summary: pd.DataFrame, realtime: bool, out: TextIO, err: TextIO) -> None:
    """The closed loop's summary (the optional columns a row fills, the real-time columns when the
    problem has ``[realtime]``), why each row not solved is not, and each warning once."""
    print("closed loop:", file=out)
    columns = [c for c in SUMMARY_PRINT if c not in OPTIONAL_PRINT or filled(summary, c)]
    if realtime:
        columns += REALTIME_PRINT
    print(table_text(summary[columns]), file=out)
    if "verdict_reason" in summary.columns:  # why a row is not solved, with its worst violation
        for _, row in summary[summary["verdict"].fillna("solved") != "solved"].iterrows():
            print(f"  {row['solver']}: {row['verdict']}: {row['verdict_reason']}", file=out)
    for warning in dict.fromkeys(w for w in summary["warnings"] if w):
        print(f"qpbench: warning: {warning}", file=err)


def print_open_loop(table: pd.DataFrame, settings_groups: list[dict[str, Any]], out: TextIO) -> None:
    """The open loop's table, the infeasibility scores of the steps the reference certifies
    infeasible (when there are any), and qpbenchmark's settings groups (when the run has them)."""
    print("open loop:", file=out)
    print(table_text(table[OPEN_PRINT]), file=out)
    if "infeasible_steps" in table.columns and (table["infeasible_steps"].fillna(0) > 0).any():
        print("open loop, steps the reference certifies infeasible:", file=out)
        print(table_text(table[table["infeasible_steps"].notna()][INFEASIBLE_PRINT]), file=out)
    if settings_groups:
        print("open loop, qpbenchmark's success rate (%) and shifted geometric mean of time (to the best):", file=out)
        print(settings_groups_text(settings_groups), file=out)


def print_robustness(table: pd.DataFrame, theory: pd.DataFrame, out: TextIO | None = None) -> None:
    """What ``qpbench robustness`` prints of its table and of the noise theory's rows (if any)."""
    out = out or sys.stdout
    print(table_text(table[ROBUSTNESS_PRINT]), file=out)
    if len(theory):
        print(table_text(theory), file=out)
