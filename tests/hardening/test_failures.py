"""A solver that fails or returns NaN stops its rollout with a recorded status; nothing crashes,
and the other solvers still run."""

import numpy as np
import pandas as pd
import pytest

from qpbench.backends import DIVERGED, FAILED, Backend, Capabilities, Solution, create_backend, guarded_solve
from qpbench.engine.simulate import rollout
from qpbench.model.instance import instantiate
from qpbench.report.run import write_run
from qpbench.spec.problem import load_problem


class Raising(Backend):
    name = "raising"

    def solve(self, qp):
        if qp.step == 7:
            raise RuntimeError("factorisation blew up")
        return create_backend("exact").solve(qp)


class NaNAfter(Backend):
    name = "nan-after"

    def solve(self, qp):
        x = create_backend("exact").solve(qp).x
        if qp.step >= 12:
            x = x.copy()
            x[3] = np.nan
        return Solution(x)


class ReturnsNone(Backend):
    name = "returns-none"
    capabilities = Capabilities()

    def solve(self, qp):
        return None


class Wild(Backend):
    """Returns a finite but huge acceleration: the arms fly away and the rollout must stop."""

    name = "wild"

    def solve(self, qp):
        return Solution(np.full(qp.n, 1e4))


@pytest.fixture(scope="module")
def short_problem():
    return load_problem("three-axis-circle", ["time.duration=0.1", "metrics.transient=0"])


def test_raising_backend_is_recorded_as_failed(short_problem):
    run = rollout(short_problem, Raising())
    assert run.status == FAILED and run.failed_step == 7
    assert "RuntimeError: factorisation blew up" in run.reason
    assert len(run.t) == 8 and np.isnan(run.qdd[7]).all() and np.isfinite(run.qdd[:7]).all()


def test_nan_is_recorded_as_diverged(short_problem):
    run = rollout(short_problem, NaNAfter())
    assert run.status == DIVERGED and run.failed_step == 12
    assert "NaN or inf" in run.reason


def test_none_is_a_failure(short_problem):
    sol = guarded_solve(ReturnsNone(), instantiate(short_problem).builder.build(0.0, *[np.zeros(12)] * 2)[0])
    assert sol.status == FAILED and "returned None" in sol.reason


def test_runaway_state_is_recorded_as_diverged(short_problem):
    run = rollout(short_problem, Wild())
    assert run.status == DIVERGED and "divergence_velocity" in run.reason
    assert run.failed_step is not None and run.failed_step < short_problem.steps


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_report_keeps_every_solver_when_one_fails(short_problem, tmp_path):
    runs = [rollout(short_problem, Raising()), rollout(short_problem, create_backend("exact"))]
    summary = write_run(tmp_path, short_problem, runs, {"raising": {}, "exact": {}}, threads=1)
    assert summary["status"].tolist() == ["failed", "solved"]
    on_disk = pd.read_csv(tmp_path / "summary.csv")
    assert on_disk.loc[0, "failed_step"] == 7 and "factorisation blew up" in on_disk.loc[0, "reason"]
    assert np.isnan(on_disk.loc[0, "joint_drift_max"]) and on_disk.loc[1, "joint_drift_max"] >= 0
    report = (tmp_path / "report.md").read_text()
    assert "## Failures" in report and "raising: failed at step 7" in report
