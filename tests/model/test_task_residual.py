"""The task residual ``||A_eq x - b_eq||`` next to the tracking error (closed loop, summary.csv and
report.md), from actual runs: the soft point-to-point task gives way to its speed and acceleration
limits in the transient (a residual far above round-off), the hard pentagram-limited task keeps its
equality to round-off. Each summary figure is checked against the residual recomputed from the
QPs the rollout met and the accelerations it applied."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from qpbench.backends import create_backend
from qpbench.core.qp import QPSnapshot
from qpbench.engine.simulate import rollout
from qpbench.model.limits import task_residual
from qpbench.report.run import summary_frame, write_run
from qpbench.spec.problem import load_problem


def _run(name: str, overrides: list[str]):
    problem = load_problem(name, overrides)
    qps: list[QPSnapshot] = []
    run = rollout(problem, create_backend("exact-structured"), on_qp=qps.append)
    recomputed = np.array([task_residual(qp, x) for qp, x in zip(qps, run.qdd)])
    return problem, run, recomputed


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_soft_task_residual_in_the_summary_and_the_report(tmp_path):
    problem, run, recomputed = _run("point-to-point-limited", ["time.duration=0.3"])
    assert run.completed and problem.resolved["limits"]["task"] == "soft"
    np.testing.assert_array_equal(run.task_residual, recomputed)
    row = summary_frame(problem, [run]).iloc[0]
    assert row["task_residual_max"] == recomputed.max() and row["task_residual_median"] == np.median(recomputed)
    # the limits bind from the first step (the arms start at rest, 10-50 cm from the point): the
    # residual is the task's give, orders of magnitude above the round-off of a hard task
    assert recomputed[0] > 1e-3
    write_run(tmp_path, problem, [run], {}, 1)
    on_disk = pd.read_csv(tmp_path / "summary.csv").iloc[0]
    assert np.isclose(on_disk["task_residual_max"], recomputed.max(), rtol=1e-5)
    text = (tmp_path / "report.md").read_text()
    header = next(line for line in text.splitlines() if line.startswith("| solver | status | verdict | success"))
    assert "| tracking_error_final | task_residual_median | task_residual_max |" in header


def test_hard_task_keeps_its_equality_and_other_problems_have_no_residual_column(tmp_path):
    problem, run, recomputed = _run("pentagram-limited", ["time.duration=0.2"])
    assert run.completed
    row = summary_frame(problem, [run]).iloc[0]
    scale = max(1.0, float(np.max(np.abs(run.qdd))))
    assert row["task_residual_max"] == recomputed.max() <= 1e-9 * scale
    plain = load_problem("three-axis-circle", ["time.duration=0.05"])
    run = rollout(plain, create_backend("exact"))
    assert run.task_residual is None and np.isnan(summary_frame(plain, [run]).iloc[0]["task_residual_max"])
    write_run(tmp_path, plain, [run], {}, 1)
    assert "task_residual" not in (tmp_path / "report.md").read_text()
