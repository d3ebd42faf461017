"""One run as data (:mod:`qpbench.apps.orchestrate`): the command line, the robustness cells and the
library reach the backends through the same ``execute``, and its result is what each writes."""

import contextlib
import io
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import qpbench
from qpbench.apps.orchestrate import RunSpec, execute
from qpbench.apps.robustness import sweep_noise
from qpbench.cli import main
from qpbench.core.errors import QPBenchError
from qpbench.core.noise import Noise, NoiseSetting
from qpbench.engine.simulate import rollout
from qpbench.engine.solver_config import resolve_solvers
from qpbench.report.run import summary_frame

LIBRARY_PAGE = Path(__file__).resolve().parents[2] / "docs" / "library.md"  # the library page
SHORT = ["time.duration=0.2", "metrics.transient=0"]
#: Columns that are computed from the states alone (the solve times differ run to run).
PHYSICAL = ["status", "steps_solved", "tracking_error_max", "tracking_error_final", "joint_drift_max", "qdd_norm_max"]


def _physical(frame: pd.DataFrame) -> pd.DataFrame:
    return frame.set_index("solver")[PHYSICAL]


def test_readme_run_example_runs(tmp_path, monkeypatch):
    text = LIBRARY_PAGE.read_text()
    section = text[text.index("### One run as data") :]
    code = re.search(r"```python\n(.*?)```", section, re.S)[1]
    monkeypatch.chdir(tmp_path)
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        exec(compile(code, "docs/library.md (run example)", "exec"), {})
    expected = [m[1] for m in re.finditer(r"print\(.*\)  # (.*?)$", code, re.M)]
    assert printed.getvalue().splitlines() == expected
    assert not list(tmp_path.iterdir())  # no out: nothing written


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_the_command_line_writes_what_the_library_returns(tmp_path, capsys):
    """``qpbench run`` and ``qpbench.run`` are one path: the summary the command writes holds the
    numbers the library's result holds (the CSV keeps 6 significant digits: rtol 1e-5)."""
    out = tmp_path / "run"
    args = ["run", "three-axis-circle", "--solvers", "exact,osqp", "--mode", "closed-loop", "--out", str(out)]
    assert main([*args, "--quiet", *(a for s in SHORT for a in ("--set", s))]) == 0
    written = _physical(pd.read_csv(out / "summary.csv"))
    result = qpbench.run("three-axis-circle", "exact,osqp", SHORT, mode="closed-loop")
    assert result.out is None and result.exit_status == 0
    ours = _physical(result.summary)
    assert list(written.index) == list(ours.index) == ["exact", "osqp"]
    assert (written["status"] == ours["status"]).all() and (written["status"] == "solved").all()
    numbers = [c for c in PHYSICAL if c != "status"]
    np.testing.assert_allclose(written[numbers].to_numpy(float), ours[numbers].to_numpy(float), rtol=1e-5)
    assert written.loc["exact", "tracking_error_max"] < 1e-3  # a real rollout on the task (m)


def test_a_robustness_cell_is_the_rollout_with_that_noise():
    """Each robustness cell hands its noise to the rollout: the cell's metrics are those of
    ``rollout(..., noise=setting)`` (the same computation, so equal to round-off: rtol 1e-12),
    and differ from the noise-free run's: a constant acceleration offset of 2 rad/s^2 leaves a
    final tracking error over ten times the noise-free one (about 1.5e-4 m against 2e-6 m)."""
    problem = qpbench.load_problem("three-axis-circle", SHORT)
    entries = resolve_solvers("exact", problem.name)
    table, theory = sweep_noise(problem, entries, ["constant"], ["acceleration"], [2.0])
    assert len(table) == 1 and len(theory) == 0  # no theory row off the dynamics channel
    setting = NoiseSetting("acceleration", Noise("constant", 2.0, problem.seed))
    direct = summary_frame(problem, [rollout(problem, entries[0].create(), noise=setting)])
    clean = summary_frame(problem, [rollout(problem, entries[0].create(), noise=None)])
    numbers = [c for c in PHYSICAL if c not in ("status", "steps_solved")]
    np.testing.assert_allclose(table[numbers].to_numpy(float), direct[numbers].to_numpy(float), rtol=1e-12, atol=0.0)
    assert table.loc[0, "tracking_error_final"] > 10 * clean.loc[0, "tracking_error_final"]


def test_a_spec_refuses_bad_fields_before_any_work():
    problem = qpbench.load_problem("three-axis-circle", SHORT)
    entries = tuple(resolve_solvers("exact", problem.name))
    with pytest.raises(QPBenchError, match="mode must be one of"):
        RunSpec(problem, entries, mode="sideways")
    with pytest.raises(QPBenchError, match="--record-every must be a positive integer, got 0"):
        RunSpec(problem, entries, record_every=0)
    with pytest.raises(QPBenchError, match="at least one solver"):
        RunSpec(problem, ())
    with pytest.raises(AttributeError):  # a spec is data: frozen
        RunSpec(problem, entries).mode = "open-loop"


def test_execute_with_an_output_directory_writes_the_report(tmp_path):
    problem = qpbench.load_problem("three-axis-circle", SHORT)
    spec = RunSpec(problem, tuple(resolve_solvers("exact", problem.name)), mode="closed-loop", out=tmp_path / "o")
    said = []
    result = execute(spec, say=said.append)
    assert result.out == tmp_path / "o" and result.ok and not said
    assert "| exact | solved |" in (tmp_path / "o" / "report.md").read_text()
    assert result.solvers["exact"]["threads"] == 1 and result.solvers["exact"]["version"]


def test_a_backend_not_applicable_to_a_limited_problem_does_not_fail_the_run():
    """``exact`` cannot take bounds: on a limited problem it is labelled not applicable, in closed
    and open loop alike, and the run's exit status stays 0 (the open loop's not-applicable rows
    had made ``qpbench run`` exit 3 on every limited problem with the default solvers)."""
    result = qpbench.run("pentagram-limited", "exact,exact-structured", ["time.duration=0.05"], mode="both")
    statuses = {r.solver: r.status for r in result.rollouts}
    assert statuses == {"exact": "not-applicable", "exact-structured": "solved"}
    replayed = {run.label: set(run.result.status) for run in result.replays}
    assert replayed["exact"] == {"not-applicable"} and replayed["exact-structured"] == {"solved"}
    assert result.ok and result.exit_status == 0
