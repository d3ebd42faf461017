"""The physical claims of the core issue, asserted on real closed-loop runs with the exact backend."""

import numpy as np
import pytest

from qpbench.analysis.metrics import joint_drift, summarize
from qpbench.backends import create_backend
from qpbench.engine.simulate import rollout
from qpbench.spec.problem import load_problem


def test_pentagram_tracks_to_1e_5_after_2_s(pentagram_run):
    problem, run = pentagram_run
    assert run.completed and len(run.t) == problem.steps + 1
    after = run.t >= 2.0
    assert run.tracking_error[after].max() < 1e-5
    # and the path really was traced: every end effector spans the pentagram's 0.38 m in x
    span = run.translated[:, :, 0].max(axis=0) - run.translated[:, :, 0].min(axis=0)
    desired_span = run.desired[:, 0].max() - run.desired[:, 0].min()
    assert desired_span > 0.38
    np.testing.assert_allclose(span, desired_span, atol=2e-5)


def test_jdf_term_curbs_joint_drift(pentagram_run, pentagram_no_jdf_run):
    _, with_jdf = pentagram_run
    _, without = pentagram_no_jdf_run
    drift = joint_drift(with_jdf).max()
    drift_free = joint_drift(without).max()
    assert drift < 1e-4
    assert drift_free > 100 * drift
    # Without the JDF term the tracking is as good: the drift is a null-space effect.
    assert without.tracking_error[without.t >= 2.0].max() < 1e-5


def test_point_to_point_converges(point_to_point_run):
    problem, run = point_to_point_run
    assert run.completed
    start = run.tracking_error[0]
    assert np.all(start > 0.05)  # random configurations start well away from the point
    late = run.tracking_error[run.t >= 0.1]
    assert np.all(np.diff(late, axis=0) < 0), "distance must decrease after the first 0.1 s"
    assert np.all(run.tracking_error[-1] < 0.01 * start)


def _consensus_residual(name, period):
    problem = load_problem(name, ["time.duration=1.0", "metrics.transient=0", f"time.period={period}"])
    run = rollout(problem, create_backend("exact"))
    g = problem.gains
    epsdd = (run.epsd[1:] - run.epsd[:-1]) / period
    residual = epsdd + g.damping * run.epsd[:-1] + g.stiffness * run.eps[:-1]
    jerk = np.abs(np.diff(epsdd, axis=0)).max() / period
    return np.abs(residual).max(), jerk, np.abs(epsdd).max()


@pytest.mark.parametrize("name", ["point-to-point", "pentagram"])
def test_consensus_error_follows_the_designed_closed_loop(name):
    """epsdd + (1 + vs + rho + mu) epsd + (vs + rho mu) eps = 0 up to the time discretisation.

    ``epsdd`` is estimated by a forward difference of the recorded ``epsd``; its truncation error
    is at most ``tau/2 max|epsddd|``, which bounds the residual (the constraint holds exactly at
    each step). That error is first order: halving ``tau`` must halve the residual.
    """
    res_1, jerk, scale = _consensus_residual(name, 0.001)
    res_half, _, _ = _consensus_residual(name, 0.0005)
    assert res_1 <= 0.001 / 2 * jerk
    assert res_1 <= 1e-3 * scale
    assert 1.8 < res_1 / res_half < 2.2


def test_summary_row_reports_the_run(pentagram_run):
    problem, run = pentagram_run
    row = summarize(run, problem.resolved["metrics"]["transient"])
    assert row["status"] == "solved" and row["failed_step"] == -1
    assert row["tracking_error_max"] == pytest.approx(run.tracking_error[run.t >= 2.0].max())
    assert row["joint_drift_max"] == pytest.approx(joint_drift(run).max())
    assert 0 < row["solve_time_median_us"] <= row["solve_time_p95_us"] <= row["solve_time_max_us"]
