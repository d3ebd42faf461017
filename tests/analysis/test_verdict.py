"""One verdict, the same in every loop mode (qpbench.analysis.verdict): a rollout that breaks a limit
by more than its tolerance is never ``solved`` nor a success; the verdict names the worst violation
with its size and cause; a QP the loop made infeasible is named as the loop's doing."""

from __future__ import annotations

import numpy as np
import pytest

from qpbench import create_backend, load_problem
from qpbench.analysis.verdict import NOT_TRACKED, REFERENCE_MARGIN, judge, tracking_bound
from qpbench.analysis.violations import LIMIT_TOLERANCE
from qpbench.apps.orchestrate import RunResult, RunSpec
from qpbench.backends import Backend, Capabilities
from qpbench.core.qp import QPSnapshot
from qpbench.core.records import rollout_arrays, steps_frame
from qpbench.engine.simulate import rollout
from qpbench.engine.solver_config import SolverEntry
from qpbench.report.run import summary_frame

SHORT = ["time.duration=0.2"]


class DropsBounds(Backend):
    """Declares inequalities and reports solved, but solves without the bounds and rows; its
    ``max_iter`` (an iteration setting, so that it runs under a budget) changes nothing."""

    name = "drops-bounds"
    capabilities = Capabilities(inequalities=True)
    iteration_setting = "max_iter"
    DEFAULTS = {"max_iter": 0}

    def solve(self, qp, prepared=None):
        return create_backend("exact").solve(QPSnapshot(P=qp.P, q=qp.q, A=qp.A, b=qp.b))


MODES = {
    "ideal": [],
    "fixed": ['realtime.latency="fixed"', "realtime.delay_steps=1"],
    "measured": ['realtime.latency="measured"'],
    "budget": ["realtime.iterations=2"],
    "triggered": ['realtime.trigger="error"', "realtime.threshold=1e-6"],
}


def _row(problem, run):
    return summary_frame(problem, [run]).iloc[0]


@pytest.mark.parametrize("mode", list(MODES))
def test_a_broken_limit_is_never_solved_in_any_loop_mode(mode):
    # point-to-point-limited starts on its acceleration limits: the bound-ignoring answer passes them
    problem = load_problem("point-to-point-limited", SHORT + MODES[mode])
    run = rollout(problem, DropsBounds(max_iter=2) if mode == "budget" else DropsBounds())
    row = _row(problem, run)
    assert row["verdict"] in ("degraded", "failed") and not row["success"], (mode, row["verdict_reason"])
    assert row["worst_violation"] > LIMIT_TOLERANCE
    reason = row["verdict_reason"]
    assert "limit broken by" in reason and "step " in reason and "arm " in reason and "cause:" in reason
    if mode == "fixed":
        assert "cause: the pipeline's delayed command" in reason or "cause: a held command" in reason, reason
    if mode in ("ideal", "budget", "triggered"):
        assert "cause: the backend's answer" in reason or "cause: a budget" in reason, reason
    worst = np.nanmax([row[f"{k}_violation_rel"] for k in ("position", "velocity", "acceleration", "torque")])
    assert worst == pytest.approx(row["worst_violation"], rel=1e-9) or row["verdict"] == "failed"


def test_the_honest_solver_is_solved_in_every_loop_mode():
    for mode in ("ideal", "fixed", "budget"):
        problem = load_problem("point-to-point-limited", SHORT + MODES[mode])
        run = rollout(problem, create_backend("exact-structured"))
        row = _row(problem, run)
        assert row["worst_violation"] <= LIMIT_TOLERANCE, mode
        assert row["verdict"] in ("solved", "degraded"), mode
        if row["verdict"] == "degraded":  # a 0.2 s approach does not reach the target
            assert row["verdict_reason"].startswith(NOT_TRACKED), row["verdict_reason"]


def test_a_qp_the_loop_made_infeasible_is_named_the_loops_doing():
    # deterministic: a 3-step pipeline with a 1-period deadline and on_miss = "hold" drops every
    # answer, the arms keep zero acceleration, and pentagram-limited's elbow leaves the set from
    # which its limits can be met (the hard task becomes infeasible at step 17)
    problem = load_problem(
        "pentagram-limited",
        ["time.duration=0.1", 'realtime.latency="fixed"', "realtime.delay_steps=3", "realtime.deadline=0.001"],
    )
    for name in ("exact-structured", "osqp"):
        run = rollout(problem, create_backend(name))
        row = _row(problem, run)
        assert row["verdict"] == "failed", name
        assert "the loop made step" in row["verdict_reason"] and "not the solver's" in row["verdict_reason"], name


def test_arms_that_never_received_a_command_are_never_solved():
    problem = load_problem(
        "pentagram",
        ["time.duration=0.05", 'realtime.latency="fixed"', "realtime.delay_steps=3", "realtime.deadline=0.001"],
    )
    run = rollout(problem, create_backend("exact-structured"))
    assert run.completed and (run.realtime.applied_from == -1).all()
    row = _row(problem, run)
    assert row["verdict"] == "degraded" and "never received a command" in row["verdict_reason"]
    result = RunResult(
        RunSpec(problem, (SolverEntry("exact-structured", "exact-structured"),), mode="closed-loop"), [run]
    )
    assert result.exit_status == 3


def test_tracking_is_judged_against_the_reference_when_it_does_not_track():
    bound, basis = tracking_bound(1e-3, 0.05)
    assert bound == pytest.approx(REFERENCE_MARGIN * 0.05) and "reference loop" in basis
    assert tracking_bound(1e-3, 1e-6) == (1e-3, "metrics.success_error = 0.001 m")
    problem = load_problem("point-to-point", ["time.duration=0.2"])  # an approach: far from the target
    run = rollout(problem, create_backend("exact"))
    row = _row(problem, run)
    assert row["tracking_error_max"] > 1e-3
    assert row["verdict"] == "solved" and "reference loop" in row["verdict_reason"]
    assert judge(run, row["tracking_error_max"], 1e-3).verdict == "degraded"  # without the reference
    np.testing.assert_equal(row["success"], True)


def test_the_worst_violation_is_a_per_step_record():
    problem = load_problem("pentagram-limited", ["time.duration=0.01"])
    run = rollout(problem, create_backend("exact-structured"))
    arrays = rollout_arrays(run)
    assert {"violation", "violation_abs", "violation_kind", "violation_index"} <= set(arrays)
    frame = steps_frame(run)
    # every limit held: the largest relative excess is a margin (negative)
    assert frame["limit_violation"].max() < 0 and len(run.violation) == len(run.t)
