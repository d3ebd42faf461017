"""qpbenchmark's metrics per settings group (qpbench.analysis.settings_groups): qpbench's success
rates and shifted geometric means equal qpbenchmark's own computation (its ``Results`` class) on
the same replayed sequence, and ``qpbench run --settings-groups`` prints them."""

import math

import numpy as np
import pandas as pd
import pytest

from qpbench.analysis import settings_groups as sg
from qpbench.apps.settings_groups import group_entries, group_runs, parse_groups, rows_of
from qpbench.core.errors import QPBenchError
from qpbench.engine.harness import open_loop
from qpbench.engine.replay import reference_sequence
from qpbench.engine.solver_config import resolve_solvers
from qpbench.spec.problem import load_problem

qpbenchmark_results = pytest.importorskip("qpbenchmark.results")

#: qpbenchmark's names of the groups
NAMES = {"default": "default", "high-accuracy": "high_accuracy", "low-accuracy": "low_accuracy"}
STEPS = 25


@pytest.fixture(scope="module")
def groups():
    problem = load_problem("point-to-point-limited", ["time.duration=0.05"])
    entries = resolve_solvers("osqp,qpsolvers:quadprog,clarabel", problem)
    sequence = reference_sequence(problem, STEPS)
    replays = open_loop(problem, entries, sequence=sequence)
    return group_runs(problem, entries, list(sg.GROUPS), replays, sequence)


def _qpbenchmark(runs_by_group, first: int = 0):
    """qpbenchmark's Results over the same steps from ``first`` on: one row per (step, solver, settings)."""
    records = []
    for group, (runs, _) in runs_by_group.items():
        for run in runs:
            r = run.result
            times = (r.solve_time_ns + r.convert_time_ns) / 1e9
            for k in range(first, len(r.status)):
                records.append(
                    {
                        "problem": f"step_{k}",
                        "solver": run.label,
                        "settings": NAMES[group],
                        "runtime": times[k],
                        "found": r.status[k] == "solved",
                        "primal_residual": r.metrics["primal_residual"][k],
                        "dual_residual": r.metrics["dual_residual"][k],
                        "duality_gap": r.metrics["duality_gap"][k],
                    }
                )
    results = qpbenchmark_results.Results.__new__(qpbenchmark_results.Results)
    results.df = pd.DataFrame(records)
    tol = {NAMES[g]: t.primal for g, t in sg.GROUPS.items()}
    success = results.build_success_rate_df(tol, tol, tol)
    runtime = results.build_shgeom_df("runtime", shift=10.0, not_found_values={n: 10.0 for n in tol})
    return success, runtime


def test_the_figures_are_qpbenchmarks(groups):
    success, runtime = _qpbenchmark(groups)
    rows = rows_of(groups)
    assert {r["group"] for r in rows} == set(sg.GROUPS) and len(rows) == 4 * 3  # osqp warm and cold
    for row in rows:
        name = NAMES[row["group"]]
        assert row["success_rate"] == pytest.approx(success.loc[row["solver"], name], abs=1e-12)
        assert row["shgeom_time_ratio"] == pytest.approx(runtime.loc[row["solver"], name], rel=1e-12)


def test_the_runtimes_leave_out_the_warm_up_steps(groups):
    """With ``warmup`` steps left out (``metrics.warmup_steps``: the first solves load or compile
    kernels), the time ratios are qpbenchmark's over the steps after them; the success rates still
    count every step."""
    success, _ = _qpbenchmark(groups)
    _, runtime = _qpbenchmark(groups, first=5)
    for row in rows_of(groups, warmup=5):
        name = NAMES[row["group"]]
        assert row["shgeom_time_ratio"] == pytest.approx(runtime.loc[row["solver"], name], rel=1e-12)
        assert row["success_rate"] == pytest.approx(success.loc[row["solver"], name], abs=1e-12)


def test_each_group_runs_the_solvers_at_its_settings():
    problem = load_problem("point-to-point-limited")
    entries = resolve_solvers("osqp,qpsolvers:highs", problem)
    (osqp, source), (highs, other) = group_entries(entries, "high-accuracy", problem)
    assert source == "high-accuracy.toml" and osqp.settings["eps_abs"] == 1e-9
    assert other == "own" and highs.settings == {}  # not in high-accuracy.toml: its own settings


def test_a_failed_step_counts_the_time_limit_and_fails_every_group():
    status = ["solved", "failed"]
    times = sg.runtimes(status, np.array([1000, 2000]), np.array([0, 0]))
    assert times.tolist() == [1e-6, sg.TIME_LIMIT]
    ok = sg.successes(
        status, np.array([0.0, 0.0]), np.array([math.nan, 0.0]), np.array([0.0, 0.0]), sg.GROUPS["default"]
    )
    assert ok.tolist() == [False, False]  # no duals (NaN): not a success; not found: not a success
    # (1e-12: the round-off of exp(log 10) - 10)
    assert sg.shifted_geometric_mean(np.array([0.0, 0.0])) == pytest.approx(0.0, abs=1e-12)


def test_groups_parse_with_default_first_and_unknown_refused():
    assert parse_groups("high-accuracy") == ("default", "high-accuracy")
    with pytest.raises(QPBenchError, match="unknown group 'hi'; the groups are default, high-accuracy, low-accuracy"):
        parse_groups("hi")


def test_the_run_prints_and_reports_the_three_groups(tmp_path, capsys):
    from qpbench.cli import main

    code = main(
        ["run", "point-to-point-limited", "--mode", "open-loop", "--solvers", "osqp", "--steps", "10", "--quiet"]
        + ["--set", "time.duration=0.05", "--settings-groups", "default,high-accuracy,low-accuracy"]
        + ["--out", str(tmp_path / "run"), "--no-cache"]
    )
    out = capsys.readouterr().out
    assert code == 0, out
    printed = out.split("shifted geometric mean of time (to the best):")[1]
    for group in ("default", "high-accuracy", "low-accuracy"):
        assert f"{group}             osqp (warm)" in printed or f"{group} osqp (warm)" in " ".join(printed.split())
    assert "### qpbenchmark's metrics per settings group" in (tmp_path / "run" / "report.md").read_text()
