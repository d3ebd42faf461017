"""The conformance suite and its pytest plugin against hostile backends and settings."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hostile_support import Answers, cli, nan_duals, one_line_error

from qpbench.apps.testing import conformance
from qpbench.apps.testing.conformance import Tolerances, standard_checks
from qpbench.apps.testing.runner import run_conformance
from qpbench.backends import Backend, Capabilities, create_backend
from qpbench.cli import main
from qpbench.core.budget import TimeBudget
from qpbench.core.qp import QPSnapshot
from qpbench.engine.harness import Guard


def test_the_command_and_the_pytest_plugin_run_the_same_twelve_checks(tmp_path):
    names = [check.name for check in standard_checks()]
    assert len(names) == len(set(names)) == 12
    assert sum(name.startswith("bounds respected, ") for name in names) == 3
    collected = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "--collect-only",
            "-q",
            "-p",
            "no:cacheprovider",
            "--qpbench-backend",
            "exact",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
    )
    ids = [line.split("[exact-", 1)[1].rstrip("]") for line in collected.stdout.splitlines() if "[exact-" in line]
    assert ids == names, collected.stdout + collected.stderr


class IgnoresBounds(Backend):
    """Exact on the equality-only QP, bounds dropped: passed the 9 checks of the command."""

    name = "ignores-bounds"
    capabilities = Capabilities(inequalities=True)

    def solve(self, qp, prepared=None):
        return create_backend("exact-lu").solve(QPSnapshot(P=qp.P, q=qp.q, A=qp.A, b=qp.b))


def test_conformance_fails_a_backend_that_ignores_bounds():
    outcomes = run_conformance(IgnoresBounds, steps=30, problems=(), bounded=("point-to-point-limited",))
    status = {o.check: o for o in outcomes}
    bounds = status["bounds respected, point-to-point-limited"]
    assert bounds.status == "FAILED" and "bound" in bounds.detail, bounds.line()


@pytest.mark.parametrize("tolerance", ["nan", "-1", "0", "inf", "-inf"])
def test_a_tolerance_that_passes_anything_is_refused(tolerance, capsys):
    assert main(["conformance", "exact", f"--tolerance={tolerance}"]) == 2
    err = capsys.readouterr().err
    assert "--tolerance must be a positive finite number" in err and "Traceback" not in err
    with pytest.raises(ValueError, match="positive finite"):
        Tolerances(primal=float(tolerance))


def _half(sol):
    sol.x = sol.x.astype(np.float16)
    return sol


@pytest.mark.parametrize("change, why", [(nan_duals, "y_eq has"), (_half, "dtype float16")])
def test_conformance_fails_nan_duals_and_half_precision(change, why):
    outcomes = run_conformance(lambda: Answers(change), steps=30, problems=("three-axis-circle",), bounded=())
    along = {o.check: o for o in outcomes}["along the sequence, three-axis-circle"]
    assert along.status == "FAILED" and why in along.detail, along.line()
    assert {o.check: o for o in run_conformance(Answers, steps=30, problems=("three-axis-circle",), bounded=())}[
        "along the sequence, three-axis-circle"
    ].status == "passed"


def test_conformance_refuses_more_steps_than_the_sequences_have(capsys):
    assert main(["conformance", "exact", "--steps", "100000000"]) == 2
    err = one_line_error(capsys)
    assert "--steps" in err and "5000" in err  # the limit: pentagram, 5 s at 1 ms
    assert main(["conformance", "exact", "--steps", "0"]) == 2
    assert "--steps" in one_line_error(capsys)


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_conformance_isolated_survives_a_segfault_and_prints_its_summary(tmp_path):
    result = cli(["conformance", "hostile-segfault", "--steps", "5", "--isolate"], tmp_path)
    assert result.returncode == 1, result.stderr
    assert "Traceback" not in result.stderr
    lines = result.stdout.splitlines()
    failed = [line for line in lines if "FAILED" in line]
    # along each sequence (step 3 is met) and the unmodified-input check (steps 0..4)
    assert len(failed) == 4 and all("died of SIGSEGV" in line for line in failed), result.stdout
    assert lines[-1] == "hostile-segfault: 5 of 9 checks pass, 4 fail (3 do not apply)"  # the bounded checks


@pytest.mark.slow
def test_conformance_isolated_kills_a_native_hang_at_the_step_budget(tmp_path):
    result = cli(["conformance", "hostile-native-hang", "--steps", "5", "--isolate", "--step-budget", "2"], tmp_path)
    assert result.returncode == 1, result.stderr
    failed = [line for line in result.stdout.splitlines() if "FAILED" in line]
    assert len(failed) == 4 and all("made no progress for 2 s" in line for line in failed), result.stdout
    assert result.stdout.splitlines()[-1] == "hostile-native-hang: 5 of 9 checks pass, 4 fail (3 do not apply)"


@pytest.mark.slow
def test_conformance_interrupts_a_python_hang_in_process(tmp_path):
    result = cli(["conformance", "hostile-sleep", "--steps", "5", "--step-budget", "1"], tmp_path)
    assert result.returncode == 1, result.stderr
    failed = [line for line in result.stdout.splitlines() if "FAILED" in line]
    assert len(failed) == 3 and all("over the per-step time budget of 1 s" in line for line in failed), result.stdout
    assert result.stdout.splitlines()[-1] == "hostile-sleep: 6 of 9 checks pass, 3 fail (3 do not apply)"


def _pytest(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=300,
        env=dict(os.environ),
    )


@pytest.mark.parametrize(
    "steps, says",
    [("100000000", "past the end of the recorded sequences"), ("-3", "must be a positive integer")],
)
def test_the_pytest_plugin_refuses_the_step_counts_qpbench_conformance_refuses(tmp_path, steps, says):
    """``--qpbench-steps`` has the limit of ``qpbench conformance --steps`` (the shortest built-in
    problem's run): beyond it, pytest's usage error (exit 4) names the option and the limit
    before a sequence is recorded (it used to start recording 100000000 steps)."""
    result = _pytest(["--qpbench-backend", "exact", "--qpbench-steps", steps], tmp_path)
    said = result.stdout + result.stderr
    assert result.returncode == pytest.ExitCode.USAGE_ERROR, said[-2000:]
    assert "--qpbench-steps" in said and says in said
    assert "Traceback" not in said


def test_conformance_records_its_sequences_outside_the_step_budget(monkeypatch):
    """The sweep's ``qpbench conformance sweep-nan --step-budget 5`` on a loaded machine: the
    exact backend's recording of the sequences (problem, kinematics, the first solve) ran under
    the checked backend's watchdog, passed the 5 s and ended the suite with "the open loop has
    no reference sequence" (exit 2). The sequences are recorded before the budgets apply."""
    real = conformance.reference_sequence

    def slow_recording(*args, **kwargs):
        time.sleep(1.5)  # (a loaded machine: longer than the step budget below)
        return real(*args, **kwargs)

    monkeypatch.setattr(conformance, "reference_sequence", slow_recording)
    budget = TimeBudget(1.0, None)
    outcomes = run_conformance(
        lambda: create_backend("exact", budget=budget),
        steps=7,  # (a step count no other test records: the cached sequences are not reused)
        problems=("three-axis-circle",),
        guard=Guard(budget),
        bounded=(),
    )
    assert [o.status for o in outcomes if o.check.endswith("three-axis-circle")] == ["passed", "passed"]


# Conformance's own calls into the backend under the guard (issue 33)


class SetupRaises(Backend):
    name = "setup-raises"

    def setup(self, dims, qp=None):
        raise ValueError("max_iter must be positive")

    def solve(self, qp, prepared=None):
        return create_backend("exact").solve(qp)


def test_the_unmodified_input_check_fails_a_setup_that_raises_with_its_reason():
    sequence = conformance.recorded_sequence("three-axis-circle", 5)
    with pytest.raises(AssertionError, match="setup failed: ValueError: max_iter must be positive"):
        conformance.check_does_not_modify_input(SetupRaises, sequence, 5)


class ToleranceRaises(SetupRaises):
    name = "tolerance-raises"
    capabilities = Capabilities(dynamic=True)

    def setup(self, dims, qp=None):
        pass

    def conformance_tolerance(self):
        raise ValueError("no tolerance today")


def test_a_backend_that_raises_in_any_call_a_check_makes_fails_that_check_not_the_run():
    outcomes = run_conformance(ToleranceRaises, steps=5)
    failed = [o for o in outcomes if "the check raised ValueError: no tolerance today" in str(o)]
    assert failed, outcomes


@pytest.mark.slow  # the twelve checks of a native backend
def test_qpalm_with_max_iter_0_gives_a_summary_not_a_traceback(capsys):
    code = main(["conformance", "qpalm", "--steps", "5", "--settings", "max_iter=0"])
    out, err = capsys.readouterr()
    assert "Traceback" not in err and code != 0
    assert "max_iter" in out + err
