"""Sweeps: the cross product runs on every executor with the same results, resumes after being
killed half-way without losing or duplicating a cell, and records a failing cell."""

import signal
import subprocess
import sys
import textwrap
import time
from importlib.resources import files

import pandas as pd
import pytest

from qpbench.sweep import SweepFileError, load_sweep, pending_cells, run_sweep

SWEEP = textwrap.dedent("""
    name = "small"
    problems = ["pentagram", "point-to-point", "three-axis-circle"]
    solvers = ["exact,osqp", "ntznn"]
    seeds = [0, 1]
    overrides = ["time.duration=0.05", "metrics.transient=0"]
""")
TIMINGS = ["solve_time_median_us", "solve_time_p95_us", "solve_time_p99_us", "solve_time_max_us", "setup_time_us",
           "build_time_median_us"]


def comparable(results: pd.DataFrame) -> pd.DataFrame:
    return results.drop(columns=[c for c in TIMINGS if c in results.columns]).sort_values(
        ["cell", "solver"]).reset_index(drop=True)


@pytest.fixture(scope="module")
def sweep_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("sweep") / "small.toml"
    path.write_text(SWEEP)
    return path


@pytest.fixture(scope="module")
def inprocess(sweep_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("inprocess")
    return run_sweep(load_sweep(sweep_file), out, executor="inprocess"), out


def test_cross_product(sweep_file, inprocess):
    sweep = load_sweep(sweep_file)
    assert len(sweep.cells) == 3 * 2 * 2
    assert len({c.id for c in sweep.cells}) == 12
    results, out = inprocess
    assert results["cell"].nunique() == 12 and len(results) == 3 * 2 * (2 + 1)
    assert (results["status"] == "solved").all()
    assert (out / "report.md").read_text().count("| ") > 20
    assert (out / "figures" / "performance_profile.png").exists()
    # the seed reaches the random initial configurations of the point-to-point task
    p2p = results[(results["problem"] == "point-to-point") & (results["solver"] == "exact")]
    assert p2p["tracking_error_final"].nunique() == 2


def test_dask_local_cluster_matches_inprocess(sweep_file, inprocess, tmp_path):
    results, _ = inprocess
    distributed = run_sweep(load_sweep(sweep_file), tmp_path / "dask", executor="dask", workers=2)
    pd.testing.assert_frame_equal(comparable(distributed), comparable(results), check_exact=True)


def test_local_processes_match_inprocess(sweep_file, inprocess, tmp_path):
    results, _ = inprocess
    pooled = run_sweep(load_sweep(sweep_file), tmp_path / "pool", executor="processes", workers=2)
    pd.testing.assert_frame_equal(comparable(pooled), comparable(results), check_exact=True)


def test_killed_sweep_resumes_where_it_stopped(tmp_path):
    """A sweep killed half-way keeps its finished cells; run again, it runs only the others and
    ends with every cell exactly once, equal to an uninterrupted run."""
    path = tmp_path / "slow.toml"
    path.write_text(SWEEP.replace("time.duration=0.05", "time.duration=0.4"))
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "qpbench.cli", "sweep", str(path), "--out", str(out),
                             "--executor", "inprocess", "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    while time.time() < deadline and len(list((out / "cells").glob("*.csv"))) < 3:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = len(list((out / "cells").glob("*.csv")))
    assert 3 <= done < 12, f"{done} cells done when killed"
    assert not (out / "results.csv").exists()
    sweep = load_sweep(path)
    assert len(pending_cells(sweep, out)) == 12 - done
    ran = []
    resumed = run_sweep(sweep, out, executor="inprocess", on_cell=ran.append)
    assert len(ran) == 12 - done
    assert resumed["cell"].nunique() == 12 and not resumed.duplicated(["cell", "solver"]).any()
    fresh = run_sweep(load_sweep(path), tmp_path / "fresh", executor="inprocess")
    pd.testing.assert_frame_equal(comparable(resumed), comparable(fresh), check_exact=True)


def test_a_failing_cell_is_recorded_not_fatal(tmp_path):
    """A problem whose path is out of the arms' reach fails in inverse kinematics: its cells are
    recorded with the reason, and every other cell still runs."""
    path = tmp_path / "bad.toml"
    path.write_text(SWEEP.replace('solvers = ["exact,osqp", "ntznn"]', 'solvers = ["exact"]').replace(
        '"three-axis-circle"]', f'"{tmp_path / "unreachable.toml"}"]'))
    (tmp_path / "unreachable.toml").write_text(
        (files("qpbench.problems") / "three-axis-circle.toml").read_text().replace("centre = [0.1, -0.1, 0.08]", "centre = [0.1, -0.1, 1.08]").replace(
            'name = "three-axis-circle"', 'name = "unreachable"'))
    results = run_sweep(load_sweep(path), tmp_path / "out", executor="inprocess")
    failed = results[results["status"] == "cell-failed"]
    assert len(failed) == 2  # both seeds of the unreachable problem
    assert failed["reason"].str.contains("UnreachableTargetError: arm 1").all()
    assert (results[results["status"] != "cell-failed"]["status"] == "solved").all()
    assert len(list((tmp_path / "out" / "cells").glob("*.failed.json"))) == 2
    assert "## Failed cells" in (tmp_path / "out" / "report.md").read_text()


def test_bad_sweep_file_is_a_clear_error(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('name = "x"\nproblems = ["pentagram"]\nsolvers = ["gurobi"]\n')
    with pytest.raises(Exception, match="unknown solver 'gurobi'"):
        load_sweep(path)
    path.write_text('name = "x"\nproblems = ["pentagram"]\nsolvers = ["exact"]\nseeds = [-1]\n')
    with pytest.raises(SweepFileError, match="field 'seeds'"):
        load_sweep(path)
