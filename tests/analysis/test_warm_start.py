"""Warm-start gains step by step (qpbench.analysis.warm_start, qpbench.report.warm_start): the
paired ratios and the active-set changes, on constructed records and on a real open loop."""

import json
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from qpbench.analysis.warm_start import active_set_changes, gain_by_changes, gain_summary, paired_steps, warm_cold_pairs


def test_changes_count_bounds_and_rows_entering_and_leaving():
    reference = SimpleNamespace(
        active_box=np.array([[0, 0, 1], [1, 0, 1], [1, 0, -1], [0, 0, 0]], dtype=np.int8),
        active_ineq=np.array([[False], [True], [True], [False]]),
    )
    changes = active_set_changes(reference)
    assert changes["bounds_in"].tolist() == [0, 1, 1, 0]  # x0 reaches a bound; x2 switches side
    assert changes["bounds_out"].tolist() == [0, 0, 1, 2]
    assert changes["rows_in"].tolist() == [0, 1, 0, 0]
    assert changes["rows_out"].tolist() == [0, 0, 0, 1]


def _frame():
    rows = []
    for k, (it_w, it_c, t_w, t_c, status) in enumerate(
        [
            (2, 8, 10.0, 40.0, "solved"),
            (4, 8, 30.0, 30.0, "solved"),
            (-1, 5, 5.0, 10.0, "solved"),
            (1, 1, 1.0, 1.0, "failed"),
        ]
    ):
        rows.append({"solver": "s (warm)", "step": k, "status": "solved", "iterations": it_w, "solve_time_us": t_w})
        rows.append({"solver": "s (cold)", "step": k, "status": status, "iterations": it_c, "solve_time_us": t_c})
    rows.append({"solver": "exact", "step": 0, "status": "solved", "iterations": -1, "solve_time_us": 1.0})
    return pd.DataFrame(rows)


def test_paired_ratios_and_their_summaries():
    frame = _frame()
    assert warm_cold_pairs(frame) == ["s"]
    changes = {
        "step": [0, 1, 2, 3],
        "bounds_in": [0, 2, 0, 0],
        "bounds_out": [0, 0, 1, 0],
        "rows_in": [0] * 4,
        "rows_out": [0] * 4,
    }
    pairs = paired_steps(frame, "s", changes)
    assert pairs["step"].tolist() == [0, 1, 2]  # step 3: the cold solve failed
    assert pairs["iteration_ratio"].tolist()[:2] == [0.25, 0.5] and np.isnan(pairs["iteration_ratio"][2])
    assert pairs["time_ratio"].tolist() == [0.25, 1.0, 0.5]
    assert pairs["changes"].tolist() == [0, 2, 1]
    summary = gain_summary(pairs, "s")
    assert summary["steps"] == 3 and summary["time_ratio_p50"] == 0.5 and summary["iteration_ratio_p50"] == 0.375
    bins = {row["changes_per_step"]: row for row in gain_by_changes(pairs, "s")}
    assert set(bins) == {"0", "1", "2-3"} and bins["2-3"]["time_ratio_median"] == 1.0


def test_a_run_reports_the_section_with_its_active_set_changes(tmp_path):
    from qpbench.cli import main

    out = tmp_path / "run"
    code = main(
        ["run", "point-to-point-limited", "--mode", "open-loop", "--solvers", "osqp", "--steps", "30", "--quiet"]
        + ["--set", "time.duration=0.05", "--out", str(out), "--no-cache"]
    )
    assert code == 0
    meta = json.loads((out / "run.json").read_text())
    changes = meta["active_set_changes"]
    listed = np.array([changes[k] for k in ("bounds_in", "bounds_out", "rows_in", "rows_out")])
    assert set(changes["step"]) <= set(range(31)) and 0 not in changes["step"]  # (step 0 has no step before)
    assert listed.shape[1] == len(changes["step"]) and (listed.sum(axis=0) > 0).all()  # only steps that changed
    report = (out / "report.md").read_text()
    assert "## Warm start against cold, step by step" in report
    row = next(line for line in report.splitlines() if line.startswith("| osqp | 31 |"))
    assert len(row.split("|")) == 10  # solver, steps and six percentiles
    assert (out / "figures" / "warm_start_gain.png").is_file()
    assert main(["report", str(out)]) == 0  # re-rendered from the directory alone
    assert "## Warm start against cold, step by step" in (out / "report.md").read_text()


@pytest.mark.parametrize("label", ["exact"])
def test_no_section_without_a_warm_and_cold_pair(label):
    from qpbench.report.warm_start import warm_start_section

    frame = _frame()
    assert warm_start_section({"problem": "p"}, frame[frame["solver"] == label], None) == ""


def test_run_json_keeps_the_changed_steps_only_and_pairs_read_them_alike():
    """``run.json`` lists the steps whose active set changed (a step not listed had none): the paired
    steps read from it are those read from every step's counts."""
    from qpbench.apps.orchestrate import changed_steps

    frame = _frame()
    steps = np.arange(int(frame["step"].max()) + 1)
    dense = {key: np.zeros(steps.size, dtype=np.int64) for key in ("bounds_in", "bounds_out", "rows_in", "rows_out")}
    dense["bounds_in"][1], dense["rows_out"][2] = 2, 1
    sparse = changed_steps(steps, dense)
    assert sparse == {"step": [1, 2], "bounds_in": [2, 0], "bounds_out": [0, 0], "rows_in": [0, 0], "rows_out": [0, 1]}
    every = {"step": steps.tolist(), **{k: v.tolist() for k, v in dense.items()}}
    base = warm_cold_pairs(frame)[0]
    pd.testing.assert_frame_equal(paired_steps(frame, base, sparse), paired_steps(frame, base, every))
