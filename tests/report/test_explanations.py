"""The run report says in words why a configured solver did not run a problem or could not follow
it (qpbench.report.explanations): exact on a problem with dynamics noise, the gradient network's
divergence on a time-varying task."""

import pandas as pd
import pytest

from qpbench.cli import main
from qpbench.report.explanations import explanation, explanation_lines


def test_rows_get_the_sentence_of_their_rule_and_others_none():
    gnn = {"solver": "gnn", "status": "diverged", "reason": "joint speed 104 rad/s passed the threshold at t = 3.5 s"}
    assert "lags the moving solution" in explanation(gnn, "gnn") and "t = 3.5 s" in explanation(gnn, "gnn")
    assert explanation({**gnn, "solver": "mine"}, "osqp") is None  # another backend's divergence is not explained
    assert explanation({"solver": "x", "status": "solved", "reason": ""}, "exact") is None
    summary = pd.DataFrame([gnn, {"solver": "osqp", "status": "solved", "reason": ""}])
    lines = explanation_lines({"solvers": {"gnn": {"backend": "gnn"}, "osqp": {"backend": "osqp"}}}, summary)
    assert lines[0] == "### Why these rows" and len([line for line in lines if line.startswith("- ")]) == 1


def test_exact_on_a_noisy_problem_is_explained_in_the_report(tmp_path):
    out = tmp_path / "run"
    code = main(
        ["run", "pentagram-noisy", "--solvers", "exact,ntznn", "--mode", "closed-loop", "--quiet"]
        + ["--set", "time.duration=0.01", "--out", str(out)]
    )
    assert code in (0, 3)  # the exit status policy of a not-applicable row is the verdict's (docs/verdicts.md)
    report = (out / "report.md").read_text()
    assert "- **exact** (not-applicable): exact solves each QP anew and keeps no state" in report


@pytest.mark.slow  # the gradient network runs until it diverges (about 3.5 s of simulated time)
def test_the_paper_configuration_on_its_noisy_problem_says_why(tmp_path):
    out = tmp_path / "run"
    main(["run", "pentagram-noisy", "--solvers", "paper", "--mode", "closed-loop", "--quiet", "--out", str(out)])
    report = (out / "report.md").read_text()
    assert "- **gnn** (diverged): gnn is the gradient neural network" in report
    assert "- **exact** (not-applicable)" in report
