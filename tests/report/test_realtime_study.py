"""The real-time study (qpbench.apps.studies.realtime): a small study file run end to end, its
report rendered from the files alone, and the frontiers computed from the rows."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from qpbench.apps.studies.realtime import StudyFileError, load_study, main
from qpbench.report.realtime import (
    accuracy_classes,
    largest_slowdown,
    largest_stable_period,
    realtime_table,
    render_study,
    smallest_budget,
)

STUDY = """
name = "small"
solvers = ["exact-structured", "osqp", "qpsolvers:daqp"]
[problems]
pentagram = ["time.duration=0.08"]
[period]
periods_ms = [1, 16]
[budget]
iterations = [1, 50]
[speed]
speeds = [1.0, 1e-6]
[trigger]
solvers = ["exact-structured"]
thresholds = [0.0, 1e-4]
[precision]
problem = "pentagram"
steps = 20
[precision.settings]
osqp = [{ eps_abs = 1e-3, eps_rel = 1e-3 }, { eps_abs = 1e-9, eps_rel = 0.0, check_dualgap = false, max_iter = 100000 }]
exact-structured = [{}]
"""


def test_a_small_study_runs_and_renders_from_its_files(tmp_path):
    path = tmp_path / "study.toml"
    path.write_text(STUDY)
    out = tmp_path / "out"
    assert main([str(path), "--out", str(out)]) == 0
    for sweep in ("period", "budget", "speed", "trigger", "precision"):
        assert (out / f"{sweep}.csv").is_file() and (out / f"{sweep}.json").is_file(), sweep
    assert (out / "report.md").is_file()
    period = pd.read_csv(out / "period.csv")
    assert set(period["period_ms"]) == {1.0, 16.0}
    budget = pd.read_csv(out / "budget.csv")
    daqp = budget[budget["solver"] == "qpsolvers:daqp"]
    assert (daqp["status"] == "not-applicable").all()  # no iteration setting: labelled, not run
    osqp = budget[(budget["solver"] == "osqp") & (budget["value"] == 1)].iloc[0]
    assert osqp["budget_hit_rate"] == 1.0
    speed = pd.read_csv(out / "speed.csv")
    slow = speed[speed["value"] == 1e-6]
    assert (slow["deadline_miss_rate"] == 1.0).all()  # 1e-6: every solve past its 1 ms deadline
    record = json.loads((out / "budget.json").read_text())
    assert len(record["loads"]) == 2 and record["finished"]  # one load average per cell
    assert json.loads((out / "precision.json").read_text())["default_tolerances"]["osqp"]["eps_abs"] > 0
    # a rerun of a finished sweep with the same configuration resumes: no cell is run again
    rows = (out / "period.csv").read_text()
    assert main([str(path), "--out", str(out), "--only", "period"]) == 0
    assert (out / "period.csv").read_text() == rows
    report = (out / "report.md").read_text()
    for heading in (
        "control-rate frontier",
        "budget frontier",
        "Measured latency",
        "Work-precision",
        "Event-triggered",
    ):
        assert heading in report
    assert "Not bit-reproducible" in report
    before = report
    (out / "report.md").unlink()
    assert main([str(path), "--out", str(out), "--render"]) == 0
    assert (out / "report.md").read_text() == before  # from the files alone
    precision = accuracy_classes(pd.read_csv(out / "precision.csv"))
    tight = precision[precision["settings"].str.contains("1e-09")].iloc[0]
    loose = precision[precision["settings"].str.contains("0.001")].iloc[0]
    assert tight["primal_error_rel_median"] < loose["primal_error_rel_median"]


def test_the_frontiers_are_read_from_the_rows():
    rows = pd.DataFrame(
        {
            "problem": ["p"] * 6,
            "solver": ["a", "a", "a", "b", "b", "b"],
            "value": [1, 4, 16, 1, 4, 16],
            "period_ms": [1, 4, 16, 1, 4, 16],
            "status": ["solved", "solved", "diverged", "solved", "diverged", "diverged"],
            "tracking_error_max": [1e-6, 2e-3, 1.0, 1e-5, 1.0, 1.0],
            "limit_violation_steps": [0, 0, 0, 3, 0, 0],
            # the verdicts (qpbench.analysis.verdict) of these rows: a's 4 ms run does not track
            # within 1e-3 m, b's completed run broke a limit
            "success": [True, False, False, False, False, False],
            "budget_hit_rate": [1.0, 0.5, 0.0, 0.0, 0.0, 0.0],
            "deadline_miss_rate": [0.0, 0.005, 0.5, 0.2, 0.9, 1.0],
            "latency_p99": [0.5, 0.9, 3.0, 2.0, 5.0, 9.0],
        }
    )
    stable = largest_stable_period(rows).set_index("solver")
    assert stable.loc["a", "largest_completed_ms"] == 4 and stable.loc["a", "largest_tracking_ms"] == 1
    assert stable.loc["a", "diverged_from_ms"] == 16
    assert np.isnan(stable.loc["b", "largest_tracking_ms"])  # its one completed run broke a limit
    budget = smallest_budget(rows).set_index("solver")
    assert budget.loc["a", "smallest_tracking_budget"] == 1 and budget.loc["a", "budget_hit_rate_there"] == 1.0
    slowdown = largest_slowdown(rows).set_index("solver")
    # speeds 1, 4, 16 read as values: a meets 99 % of its deadlines at 1 and 4 (0.5 % missed)
    assert slowdown.loc["a", "largest_slowdown"] == pytest.approx(1.0)
    assert np.isnan(slowdown.loc["b", "largest_slowdown"])
    # the frontiers read the verdict, the one rule: a problem whose tracking bound is wider (its own
    # metrics.success_error, or the reference loop's error) tracks at 2e-3 m when its verdict says so
    wider = rows.assign(success=[True, True, False, False, False, False])
    assert largest_stable_period(wider).set_index("solver").loc["a", "largest_tracking_ms"] == 4
    assert (
        smallest_budget(rows.assign(success=[False, True, False, False, False, False]))
        .set_index("solver")
        .loc["a", "smallest_tracking_budget"]
        == 4
    )


@pytest.mark.parametrize(
    "text, message",
    [
        ("solvers = []\n[problems]\np = []", "solvers"),
        ('solvers = ["exact"]\n[problems]\npentagram = []\n[period]\nperiods_ms = []', "periods_ms"),
        ('solvers = ["exact"]\n[problems]\npentagram = []\n[budget]\niterations = [1]\nproblems = ["nope"]', "nope"),
        ("solvers = [", "TOML"),
        # found by the second hostile sweep: each a traceback in the middle of the study
        ('solvers = ["nosuch"]\n[problems]\npentagram = []', "solver 'nosuch': unknown solver"),
        ('solvers = ["exact"]\n[problems]\npentagram = ["time.duration=-1"]', "pentagram: .*time.duration"),
        ('solvers = ["exact"]\n[problems]\npentagram = []\n[period]\nperiods_ms = [-1]', "not a positive period"),
        ('solvers = ["exact"]\n[problems]\npentagram = []\n[period]\nperiods_ms = ["fast"]', "not a finite number"),
        (
            'solvers = ["exact"]\n[problems]\npentagram = []\n[budget]\niterations = [-2]',
            "iterations = -2 on pentagram",
        ),
        ('solvers = ["exact"]\n[problems]\npentagram = []\n[speed]\nspeeds = [0]', "speeds = 0 on pentagram"),
    ],
)
def test_a_bad_study_file_is_named(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(StudyFileError, match=message):
        load_study(path)
    assert main([str(path), "--out", str(tmp_path / "out")]) == 2


def test_the_study_refuses_a_thread_count_below_one(tmp_path, capsys):
    """``--threads 0`` ran the whole study (threadpool limits of 0 mean no limit)."""
    with pytest.raises(SystemExit) as raised:
        main([str(tmp_path / "s.toml"), "--out", str(tmp_path / "out"), "--threads", "0"])
    assert raised.value.code == 2
    assert "--threads: must be a positive integer, got 0" in capsys.readouterr().err


TIMING_STUDY = """
name = "timing"
solvers = ["exact-structured", "osqp"]
[problems]
pentagram = ["time.duration=0.08"]
[budget]
iterations = [1, 50]
[timing]
on_miss = ["hold", "zero"]
[compensation]
delays = [0, 3]
[precision]
problem = "pentagram"
steps = 20
[precision.settings]
osqp = [{ eps_abs = 1e-3, eps_rel = 1e-3 }]
exact-structured = [{}]
"""


@pytest.mark.slow
def test_the_real_time_table_leads_the_study_and_the_compensation_sweep_pairs_each_delay(tmp_path):
    path = tmp_path / "study.toml"
    path.write_text(TIMING_STUDY)
    out = tmp_path / "out"
    assert main([str(path), "--out", str(out)]) == 0
    timing = pd.read_csv(out / "timing.csv")
    assert set(timing["value"]) == {"hold", "zero"} and timing["cpu_time_max_us"].notna().all()
    compensation = pd.read_csv(out / "compensation.csv")
    assert set(compensation["value"]) == {
        "0:none:kinematic",
        "0:predict:kinematic",
        "3:none:kinematic",
        "3:predict:kinematic",
    }
    # a delay of 0 is the ideal loop whichever the compensation: the same tracking error
    zero = compensation[compensation["value"].str.startswith("0:")]
    assert zero.groupby("solver")["tracking_error_max"].nunique().eq(1).all()
    report = (out / "report.md").read_text()
    sections = [line for line in report.splitlines() if line.startswith("## ")]
    assert sections[0] == "## The real-time table" and "## Delay compensation" in sections
    table = report.split("## The real-time table")[1].split("## ")[0]
    for column in ("cpu_time_max_us", "cpu_time_p999_us", "iterations_at_cpu_max", "miss_rate_1khz",
                   "accuracy_class", "smallest_tracking_budget", "infeasible_hold", "infeasible_zero"):  # fmt: skip
        assert column in table
    assert "| pentagram | exact-structured |" in table and "<= 1e-9" in table


def test_the_real_time_table_is_read_from_the_sweeps_rows(tmp_path):
    """The table from hand-made rows: the hold run's worst cases, the tightest class the open loop
    reached with every step solved, the budget point, and per on_miss the status and whether the
    run stopped at an infeasible QP."""
    base = {"problem": "p", "period_ms": 1.0, "tracking_error_max": 1e-4, "limit_violation_steps": 0}
    timing = pd.DataFrame(
        [
            {**base, "value": "hold", "solver": "a", "status": "infeasible", "reason": "x", "failed_step": 7,
             "cpu_time_max_us": 50.0, "cpu_time_p999_us": 40.0, "cpu_time_max_step": 3, "iterations_at_cpu_max": 9},
            {**base, "value": "zero", "solver": "a", "status": "solved", "reason": "", "failed_step": -1,
             "cpu_time_max_us": 60.0, "cpu_time_p999_us": 45.0, "cpu_time_max_step": 4, "iterations_at_cpu_max": 8},
        ]
    )  # fmt: skip
    timing.to_csv(tmp_path / "timing.csv", index=False)
    pd.DataFrame(
        [
            {"solver": "a", "settings": "loose", "solved_share": 1.0, "solve_time_median_us": 1.0,
             "primal_error_rel_median": 1e-4},
            {"solver": "a", "settings": "tight", "solved_share": 1.0, "solve_time_median_us": 2.0,
             "primal_error_rel_median": 1e-10},
            {"solver": "a", "settings": "tighter", "solved_share": 0.5, "solve_time_median_us": 3.0,
             "primal_error_rel_median": 1e-12},
        ]
    ).to_csv(tmp_path / "precision.csv", index=False)  # fmt: skip
    budget = pd.DataFrame(
        [
            {**base, "solver": "a", "status": "solved", "success": True, "value": v, "budget_hit_rate": 0.5}
            for v in (3, 10)
        ]
    )
    budget.to_csv(tmp_path / "budget.csv", index=False)
    table = realtime_table(tmp_path).iloc[0]
    assert table["cpu_time_max_us"] == 50.0 and table["iterations_at_cpu_max"] == 9  # the hold run's
    assert table["accuracy_class"] == "<= 1e-9" and table["class_settings"] == "tight"
    assert table["smallest_tracking_budget"] == 3
    assert table["infeasible_hold"] == "yes (step 7)" and table["infeasible_zero"] == "no"
    assert table["status_hold"] == "infeasible" and table["status_zero"] == "solved"
    report = render_study(tmp_path).read_text()
    assert [line for line in report.splitlines() if line.startswith("## ")][0] == "## The real-time table"
