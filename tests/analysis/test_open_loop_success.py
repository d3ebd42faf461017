"""The open loop's success rule (:func:`qpbench.analysis.metrics.step_success`): a step succeeds
when qpbench finds its answer within the stated tolerance of the exact solution (or, on a step the
reference certifies infeasible, when the backend reports it so), never on the backend's word."""

import math

import numpy as np
import pandas as pd
import pytest

from qpbench.analysis.accuracy import METRICS
from qpbench.analysis.metrics import OFF_SOLUTION, SOLUTION_TOLERANCE, open_loop_summary, step_success
from qpbench.core.status import ITERATION_LIMIT
from qpbench.engine.harness import OpenLoopRun, open_loop
from qpbench.engine.replay import ReplayResult
from qpbench.engine.solver_config import SolverEntry
from qpbench.report.run import open_loop_table, open_loop_text
from qpbench.spec.problem import load_problem


def _result(status, errors, reference=None, reasons=None):
    """A replay of ``len(status)`` steps whose relative primal errors are ``errors``."""
    K = len(status)
    metrics = {name: np.full(K, np.nan) for name in METRICS}
    metrics["primal_error_rel"] = np.asarray(errors, dtype=float)
    zeros = np.zeros(K, np.int64)
    return ReplayResult(
        "s", list(status), list(reasons or [""] * K), metrics, zeros + 1000, zeros, zeros - 1, 0, [],
        np.arange(K), np.arange(K) * 1e-3, reference,
    )  # fmt: skip


def test_a_solved_answer_off_the_exact_solution_is_a_failure_with_its_size():
    result = _result(["solved"] * 4, [1e-9, 0.5, 2e-3, 1e-4])
    ok, reasons = step_success(result)
    assert ok.tolist() == [True, False, False, True]
    assert reasons[1].startswith(OFF_SOLUTION) and reasons[0] == ""
    row = open_loop_summary(OpenLoopRun("s", "s", "-", result, {}))
    assert row["reported_solved_rate"] == 1.0 and row["success_rate"] == 0.5 and row["failed_steps"] == 2
    assert row["failure_reason"] == (
        f"{OFF_SOLUTION} (primal_error_rel > {SOLUTION_TOLERANCE:g}) (2 of 4 steps, first at step 1; "
        "largest primal_error_rel 0.5 at step 1)"
    )


def test_the_tolerance_is_inclusive_and_an_unchecked_answer_does_not_succeed():
    result = _result(["solved", "solved", "solved"], [SOLUTION_TOLERANCE, math.nan, math.inf])
    ok, _ = step_success(result)
    assert ok.tolist() == [True, False, False]


def test_a_budget_iterate_is_judged_by_its_accuracy_and_a_failure_keeps_its_reason():
    result = _result([ITERATION_LIMIT, ITERATION_LIMIT, "failed"], [1e-5, 0.1, math.nan], reasons=["", "", "boom"])
    ok, reasons = step_success(result)
    assert ok.tolist() == [True, False, False]
    assert reasons[2] == "boom"


def test_at_a_step_certified_infeasible_only_detecting_it_succeeds():
    result = _result(
        ["infeasible", "solved", "failed", "solved"],
        [math.nan, 1e-12, math.nan, 1e-12],
        reference=["infeasible", "infeasible", "infeasible", "solved"],
        reasons=["", "", "primal infeasibility detected", ""],
    )
    ok, reasons = step_success(result)
    assert ok.tolist() == [True, False, True, True]  # the failure names infeasibility: detected
    assert "certifies infeasible" in reasons[1]


def test_a_dynamic_solvers_transient_counts_against_it_on_a_real_replay():
    """NTZNN starts from a zero state and reports every step solved; its first steps are far from
    the exact solution (relative errors about 1, past 1e-3 for about 160 steps). Its success rate
    is the share of steps within the tolerance, recounted here from the same replay's errors."""
    problem = load_problem("pentagram")
    runs = open_loop(problem, [SolverEntry("exact", "exact", {}), SolverEntry("ntznn", "ntznn", {})], steps=250)
    table = open_loop_table(problem, runs).set_index("solver")
    ntznn = next(r for r in runs if r.label == "ntznn").result
    within = np.asarray(ntznn.metrics["primal_error_rel"]) <= SOLUTION_TOLERANCE
    assert table.loc["ntznn", "reported_solved_rate"] == 1.0
    assert table.loc["ntznn", "success_rate"] == pytest.approx(within.mean())
    assert 0 < within.mean() < 1
    assert table.loc["exact", "success_rate"] == 1.0
    assert table.loc["exact", "rank_accuracy"] < table.loc["ntznn", "rank_accuracy"]
    assert (
        isinstance(table.loc["ntznn", "failure_reason"], str) and OFF_SOLUTION in table.loc["ntznn", "failure_reason"]
    )
    assert pd.notna(table.loc["ntznn", "primal_error_rel_max"])


def test_a_table_recorded_before_the_rule_says_what_its_column_counts():
    """``qpbench report`` on a directory whose ``open_loop.csv`` predates the rule (no
    ``reported_solved_rate``) does not describe its ``success_rate`` as checked."""
    old = open_loop_text(pd.DataFrame({"solver": ["a"], "success_rate": [1.0]}))
    new = open_loop_text(pd.DataFrame({"solver": ["a"], "success_rate": [1.0], "reported_solved_rate": [1.0]}))
    assert "unchecked against the exact solution" in old and "within" not in old.split("medians")[-1]
    assert f"within `{SOLUTION_TOLERANCE:g}` of the exact solution" in new
    # both say how the rankings order the solvers: success first, as open_loop_table ranks them
    assert all("`rank_runtime`: by `success_rate` first" in text for text in (old, new))
