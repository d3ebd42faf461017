"""The qpbenchmark test set over an export directory (qpbench/testing/qpbench_sequence.py): the
documented command runs qpbench's bounded sequence through the qpbenchmark package itself."""

import os
import subprocess
import sys

import pandas as pd
import pytest

from qpbench.apps.export import export_sequence
from qpbench.apps.testing import qpbench_sequence
from qpbench.spec.problem import load_problem


@pytest.mark.slow  # about a minute: qpbenchmark runs its four settings groups in a fresh process
def test_qpbenchmark_runs_an_exported_sequence(tmp_path):
    export_sequence(load_problem("point-to-point-limited"), tmp_path / "seq", steps=4)
    test_set = qpbench_sequence.QpbenchSequence(tmp_path / "seq")
    problems = list(test_set)
    assert [p.name for p in problems] == [f"point-to-point-limited_step_{k:06d}" for k in range(5)]
    assert all(p.lb is not None and p.ub is not None for p in problems)
    path = subprocess.run(
        [sys.executable, "-m", "qpbench.apps.testing.qpbench_sequence"], capture_output=True, text=True, check=True
    ).stdout.strip()
    results = tmp_path / "results.csv"
    env = {**os.environ, "QPBENCH_EXPORT": str(tmp_path / "seq")}
    run = subprocess.run(
        ["qpbenchmark", path, "--results-path", str(results), "run", "--solver", "daqp", "--author", "qpbench-tests"],
        env=env,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    table = pd.read_csv(results)
    high = table[table["settings"] == "high_accuracy"]
    assert len(high) == 5 and high["found"].all() and (high["primal_residual"] <= 1e-9).all()
    assert (tmp_path / "seq").is_dir() and any(tmp_path.glob("*.md"))  # qpbenchmark's own report
