"""The command line: run writes every output with the documented columns; errors are clear."""

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from qpbench.cli import main

REQUIRED_SUMMARY = [
    "solver",
    "status",
    "tracking_error_max",
    "tracking_error_final",
    "joint_drift_max",
    "solve_time_median_us",
    "solve_time_p95_us",
]
REQUIRED_STEPS = ["solver", "step", "t", "tracking_error_max", "consensus_error_max", "solve_time_ns", "iterations"]
REQUIRED_ARMS = ["solver", "step", "t", "arm", "tracking_error", "q_0", "qdd_0"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    code = main(
        [
            "run",
            "three-axis-circle",
            "--solvers",
            "exact,exact-lu",
            "--out",
            str(out),
            "--quiet",
            "--set",
            "time.duration=2.5",
        ]
    )
    assert code == 0
    return out


def test_run_writes_every_output(run_dir):
    summary = pd.read_csv(run_dir / "summary.csv")
    assert set(REQUIRED_SUMMARY) <= set(summary.columns)
    assert summary["solver"].tolist() == ["exact", "exact-lu"] and (summary["status"] == "solved").all()
    steps = pd.read_parquet(run_dir / "steps.parquet")  # the team's scalars: every step
    assert set(REQUIRED_STEPS) <= set(steps.columns)
    assert len(steps) == 2 * 2501  # solvers x steps
    assert steps["tracking_error_max"].max() < 1e-3
    arms = pd.read_parquet(run_dir / "arms.parquet")  # per arm: every 3rd step (auto), the last, the extremes
    assert set(REQUIRED_ARMS) <= set(arms.columns)
    for _, rows in arms.groupby("solver"):  # (each solver's extremes are its own)
        kept = set(rows["step"])
        assert set(range(0, 2501, 3)) | {2500} <= kept and len(kept) < 2501 and len(rows) == 4 * len(kept)
    full = steps[steps.solver == "exact"].set_index("step")
    # the per-arm records' worst arm is the team table's scalar at every kept step
    worst = arms[arms.solver == "exact"].groupby("step")["tracking_error"].max()
    assert np.array_equal(worst.to_numpy(), full.loc[worst.index, "tracking_error_max"].to_numpy())
    # the two exact variants drive the arms along the same trajectory
    a, b = (arms[arms.solver == s].set_index(["step", "arm"]) for s in ("exact", "exact-lu"))
    both = a.index.intersection(b.index)  # (the steps both kept)
    assert len(both) > 4 * 800 and (a.loc[both, "q_0"] - b.loc[both, "q_0"]).abs().max() < 1e-9
    meta = json.loads((run_dir / "run.json").read_text())
    for key in ("numpy", "pin", "qpsolvers", "osqp", "clarabel", "proxsuite"):
        assert meta["packages"][key], key
    assert meta["machine"]["cpu_count"] >= 1 and meta["seed"] == 0 and len(meta["problem_hash"]) == 64
    assert meta["solvers"]["exact"]["threads"] == 1
    report = (run_dir / "report.md").read_text()
    for fig in ("fig3_exact.png", "fig4_exact.png", "fig3_exact-lu.png", "fig4_exact-lu.png"):
        assert f"figures/{fig}" in report
        assert (run_dir / "figures" / fig).stat().st_size > 10_000
    assert meta["problem_hash"] in report


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_point_to_point_draws_fig1(tmp_path):
    assert (
        main(
            [
                "run",
                "point-to-point",
                "--solvers",
                "exact",
                "--out",
                str(tmp_path),
                "--quiet",
                "--set",
                "time.duration=0.2",
            ]
        )
        == 0
    )
    assert (tmp_path / "figures" / "fig1_exact.png").exists()
    assert "figures/fig1_exact.png" in (tmp_path / "report.md").read_text()


def test_unknown_solver_is_a_clear_error(capsys, tmp_path):
    assert main(["run", "three-axis-circle", "--solvers", "exact,gurobi-ish", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "unknown solver 'gurobi-ish'" in err and "exact" in err
    assert not (tmp_path / "summary.csv").exists()  # nothing ran, nothing written


def test_bad_problem_is_a_clear_error(capsys):
    assert main(["run", "three-axis-circle", "--set", "gains.mu=-1"]) == 2
    assert "field 'gains.mu': must be non-negative" in capsys.readouterr().err


def test_list_and_console_script():
    out = subprocess.run([sys.executable, "-m", "qpbench.cli", "list"], capture_output=True, text=True, check=True)
    assert "pentagram" in out.stdout and "exact-lu" in out.stdout
    # python -m qpbench is the same command: the same listing, the same one-line error and exit 2
    same = subprocess.run([sys.executable, "-m", "qpbench", "list"], capture_output=True, text=True, check=True)
    assert same.stdout == out.stdout
    typo = subprocess.run([sys.executable, "-m", "qpbench", "run", "pentagramm"], capture_output=True, text=True)
    assert typo.returncode == 2 and typo.stderr.startswith("qpbench: error: unknown problem 'pentagramm'")


def test_export_command(tmp_path):
    assert main(["export", "pentagram", "--out", str(tmp_path), "--steps", "3", "--quiet"]) == 0
    assert len(list(tmp_path.glob("step_*.npz"))) == 4 and (tmp_path / "manifest.json").exists()


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_record_every_thins_the_records_not_the_summary(tmp_path, run_dir):
    assert (
        main(
            [
                "run",
                "three-axis-circle",
                "--solvers",
                "exact",
                "--out",
                str(tmp_path),
                "--quiet",
                "--set",
                "time.duration=2.5",
                "--record-every",
                "10",
            ]
        )
        == 0
    )
    assert len(pd.read_parquet(tmp_path / "steps.parquet")) == 2501  # the team's scalars: every step
    kept = set(pd.read_parquet(tmp_path / "arms.parquet")["step"])
    assert set(range(0, 2501, 10)) | {2500} <= kept < set(range(2501))
    thin = pd.read_csv(tmp_path / "summary.csv").iloc[0]
    full = pd.read_csv(run_dir / "summary.csv").iloc[0]
    assert thin["tracking_error_max"] == full["tracking_error_max"]
    assert thin["joint_drift_max"] == full["joint_drift_max"]
    assert json.loads((tmp_path / "run.json").read_text())["record_every"] == 10
