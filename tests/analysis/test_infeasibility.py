"""Scoring solvers on infeasible steps (qpbench.analysis.infeasibility), from actual runs.

The workload: the three-axis circle (``n_i = m = 3``: no redundancy) with the shoulder stopped at
-0.6 rad, which the circle passes, for 1 s. Its hard task is infeasible wherever the limit binds,
so the closed loop stops at its first step and the open loop's sequence is the hard QPs along the
soft form's states. The counts of the tables are checked against the per-step records they come
from; the physical claims (a wrong point violates a constraint, the reference's infeasible steps
are infeasible to OSQP and Clarabel too) against the solvers' own reports.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from qpbench.analysis.infeasibility import DRIVER_WEIGHT, outcome_of
from qpbench.core.records import open_loop_frame
from qpbench.engine.harness import open_loop
from qpbench.engine.replay import driving_problem, reference_sequence
from qpbench.engine.solver_config import SolverEntry
from qpbench.model.instance import instantiate
from qpbench.report.run import open_loop_table, summary_frame, write_run
from qpbench.spec.problem import load_problem

OVERRIDES = [
    "time.duration=1.0",
    'limits.apply=["position"]',
    "limits.overrides=[{joint = 2, position_upper = -0.6}]",
]
SOLVERS = ("exact-structured", "osqp", "clarabel", "qpsolvers:daqp")


@pytest.fixture(scope="module")
def scored():
    problem = load_problem("three-axis-circle", OVERRIDES)
    sequence = reference_sequence(problem)
    entries = [SolverEntry(name, name, {}) for name in SOLVERS]
    runs = open_loop(problem, entries, sequence=sequence)
    return problem, sequence, runs, open_loop_table(problem, runs).set_index("solver")


def test_the_sequence_is_the_hard_task_along_the_soft_forms_states(scored):
    problem, sequence, _, _ = scored
    assert problem.resolved["limits"]["task"] == "hard" and "weight" not in problem.resolved["limits"]
    driver = driving_problem(problem)
    assert driver.resolved["limits"] == {**problem.resolved["limits"], "task": "soft", "weight": DRIVER_WEIGHT}
    assert len(sequence) == problem.steps + 1  # the whole run, past the infeasible steps
    assert all(qp.A is not None and qp.ub is not None for qp in sequence.qps)  # hard QPs: the equality kept
    status = np.array(sequence.limits.status)
    assert status[0] == "infeasible" and 0.05 < np.mean(status == "infeasible") < 0.5
    assert set(status) <= {"solved", "infeasible"}  # the two reference solvers agree on every step


def test_the_open_loop_table_counts_match_the_per_step_records(scored):
    _, sequence, runs, table = scored
    frame = open_loop_frame(runs)
    infeasible = int(np.sum(np.array(sequence.limits.status) == "infeasible"))
    for label, rows in frame.groupby("solver"):
        rows = rows[rows["reference_status"] == "infeasible"]
        assert len(rows) == infeasible == table.loc[label, "infeasible_steps"]
        solved = rows["status"] == "solved"
        said = (rows["status"] == "infeasible") | rows["reason"].str.lower().str.contains("infeasib")
        assert table.loc[label, "infeasible_wrong_point"] == solved.sum()
        assert table.loc[label, "infeasible_detected"] == (said & ~solved).sum()
        assert table.loc[label, "infeasible_failed"] == (~said & ~solved).sum()
        if solved.any():
            worst = rows.loc[solved, ["bound_violation", "inequality_violation", "equality_violation"]].max(axis=1)
            assert table.loc[label, "infeasible_violation_max"] == worst.max()
            assert table.loc[label, "infeasible_violation_step"] == rows.loc[worst.idxmax(), "step"]
            assert worst.min() > 1e-6  # a point "solving" an infeasible step violates a constraint
        else:
            assert np.isnan(table.loc[label, "infeasible_violation_max"])
    # what the solvers say, in their own words: OSQP and Clarabel name infeasibility, qpsolvers'
    # DAQP wrapper only "found no solution"
    assert table.loc["clarabel", "infeasible_detected"] == infeasible
    # the exact per-arm active set certifies a point only when it meets J x = d too: a set with
    # fewer free joints than task rows (singular, but factored through round-off) had given seven
    # "solved" points with violations up to 4.6 on this sequence
    assert table.loc["exact-structured", "infeasible_detected"] == infeasible
    assert table.loc["osqp (warm)", "infeasible_detected"] >= 0.9 * infeasible
    assert table.loc["qpsolvers:daqp", "infeasible_failed"] == infeasible


def test_outcomes_from_the_records():
    assert outcome_of("infeasible", "") == "detected"
    assert outcome_of("failed", "OSQP status: primal infeasible") == "detected"
    assert outcome_of("failed", "qpsolvers:daqp found no solution") == "failed"
    assert outcome_of("solved", "") == "wrong-point"
    assert outcome_of("solved", "", has_point=False) == "failed"


def test_report_and_summary_show_the_scores(scored, tmp_path):
    from qpbench.engine.harness import closed_loop

    problem, _, runs, table = scored
    entries = [SolverEntry(name, name, {}) for name in ("exact-structured", "qpsolvers:daqp")]
    rollouts = closed_loop(problem, entries, instantiate(problem))
    summary = summary_frame(problem, rollouts).set_index("solver")
    # the circle asks ~100 rad/s^2 of resting arms at t = 0: the first step is infeasible
    assert (summary["failed_step"] == 0).all()
    assert summary.loc["exact-structured", "infeasibility"] == "detected"
    assert summary.loc["qpsolvers:daqp", "infeasibility"] == "failed"
    write_run(tmp_path, problem, rollouts, {}, 1, open_runs=runs)
    text = (tmp_path / "report.md").read_text()
    assert "### Infeasible steps (open loop)" in text and "### Infeasible steps (closed loop)" in text
    on_disk = pd.read_csv(tmp_path / "open_loop.csv").set_index("solver")
    for label in table.index:
        counts = [int(on_disk.loc[label, c]) for c in ("infeasible_steps", "infeasible_detected")]
        assert f"| {label} | {counts[0]} | {counts[1]} |" in text
