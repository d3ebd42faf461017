"""The run directory's records: thinned per-arm records give the same tables as every step, the
team's per-step scalars are kept at every step, and the extremes of each joint are in the kept
steps."""

import json

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from qpbench.analysis.timing import TIMING_COLUMNS
from qpbench.apps.orchestrate import RunSpec, execute
from qpbench.core import records
from qpbench.core.records import auto_record_every, kept_steps
from qpbench.engine.solver_config import resolve_solvers
from qpbench.report.run import RUNTIME_COLUMNS, RolloutRecord, render, write_run
from qpbench.spec.problem import load_problem

#: A short horizon of a limited problem (the limits section reads the per-arm records) with a
#: warm-starting solver (the open loop's thinned metrics).
PROBLEM, DURATION = "pentagram-limited", "0.3"


@pytest.fixture(scope="module")
def result():
    problem = load_problem(PROBLEM, [f"time.duration={DURATION}"])
    spec = RunSpec(problem, tuple(resolve_solvers("exact-structured,osqp", problem)), cache=None, limit_costs=False)
    return execute(spec, say=lambda message: None)


def _write(result, out, every):
    spec = result.spec
    write_run(
        out, spec.problem, result.rollouts, result.solvers, 1, every, result.replays, None, result.timer_overhead_ns
    )
    return out


def _tables(report: str) -> list[str]:
    """The report's lines but the one that says how the records were thinned (and the one on
    what this process compiled so far, which a first write may add to)."""
    return [line for line in report.splitlines() if not line.startswith(("- records:", "- kernel compilation:"))]


@pytest.mark.slow  # (10 s: its contract also held by the records-as-each-rollout-finishes test)
def test_thinned_records_give_the_tables_of_every_step(result, tmp_path):
    full = _write(result, tmp_path / "full", 1)
    thin = _write(result, tmp_path / "thin", 7)
    assert json.loads((thin / "run.json").read_text())["record_every"] == 7
    # (the same rollouts written twice: every table of report.md, the limits section's included, to the
    # digit; summary.csv and open_loop.csv byte for byte)
    assert _tables((thin / "report.md").read_text()) == _tables((full / "report.md").read_text())
    for name in ("summary.csv", "open_loop.csv"):
        assert (thin / name).read_bytes() == (full / name).read_bytes()
    # the team's scalars at every step, identical; the per-arm records thinned
    team_full, team_thin = (pd.read_parquet(d / "steps.parquet") for d in (full, thin))
    pd.testing.assert_frame_equal(team_thin, team_full)
    assert len(team_full) == 2 * (result.spec.problem.steps + 1)
    arms_full, arms_thin = (pd.read_parquet(d / "arms.parquet") for d in (full, thin))
    assert len(arms_thin) < len(arms_full) / 3
    # a re-rendering from the stored files gives the same report
    before = (thin / "report.md").read_text()
    render(thin)
    assert (thin / "report.md").read_text() == before


def test_kept_steps_hold_every_joint_extreme(result):
    run = result.rollouts[0]
    keep = kept_steps(run, 50)
    assert keep[0] == 0 and keep[-1] == len(run.t) - 1 and np.all(np.diff(keep) > 0)
    for data, both in ((run.q, True), (run.qd, False), (run.qdd, False)):
        values = data if both else np.abs(data)
        for j in range(values.shape[1]):
            assert np.nanmax(values[keep, j]) == np.nanmax(values[:, j])
            if both:
                assert np.nanmin(values[keep, j]) == np.nanmin(values[:, j])
    assert np.array_equal(kept_steps(run, 1), np.arange(len(run.t)))


def test_auto_record_every_keeps_about_record_steps(monkeypatch):
    assert auto_record_every(300) == 1
    assert auto_record_every(20000) == 21  # the pentagram: 20 001 steps, 953 kept and the extremes
    monkeypatch.setattr(records, "RECORD_STEPS", 10)
    assert auto_record_every(99) == 10


def test_files_are_typed_and_written_per_rollout(result, tmp_path):
    out = _write(result, tmp_path / "run", 5)
    team = pq.ParquetFile(out / "steps.parquet")
    schema = team.schema_arrow
    assert str(schema.field("solver").type).startswith("dictionary")
    assert str(schema.field("step").type) == "int32" and str(schema.field("solve_time_ns").type) == "int64"
    assert team.metadata.num_row_groups == len(result.rollouts)  # one rollout at a time
    replays = pd.read_parquet(out / "open_loop.parquet")
    # the open loop's thinned metrics: null off the kept steps, the timings at every step
    assert replays["solve_time_us"].notna().all()
    kept = replays["primal_error"].notna() | (replays["status"] != "solved")
    assert kept.sum() < len(replays) / 3


def test_a_written_run_keeps_its_rollouts_at_the_recorded_steps(tmp_path):
    """Once the output is written, a run holds each rollout at the steps ``arms.parquet`` keeps
    (the report is drawn from the files, without every step of every rollout in memory); its
    summary was computed from every step, as ``summary.csv`` has it."""
    problem = load_problem("three-axis-circle", ["time.duration=2"])
    entries = tuple(resolve_solvers("exact", problem))
    spec = RunSpec(problem, entries, mode="closed-loop", record_every=50, cache=None, out=tmp_path / "run")
    result = execute(spec, say=lambda message: None)
    (run,) = result.rollouts
    arms = pd.read_parquet(tmp_path / "run" / "arms.parquet")
    assert np.array_equal(run.step, np.sort(arms["step"].unique())) and len(run.step) < problem.steps / 20
    assert len(pd.read_parquet(tmp_path / "run" / "steps.parquet")) == problem.steps + 1
    written = pd.read_csv(tmp_path / "run" / "summary.csv")
    assert result.summary["tracking_error_max"].tolist() == pytest.approx(
        written["tracking_error_max"].tolist(), rel=1e-5
    )
    assert result.summary["tracking_error_max"].iloc[0] >= np.nanmax(
        run.tracking_error[run.t >= problem.spec.metrics.transient]
    )


def test_records_made_as_each_rollout_finishes_give_the_tables_of_every_step(result, tmp_path):
    """A run with an output directory keeps each rollout as its :class:`RolloutRecord`, made when
    it finishes (its summary row and verdict evidence from every step, its team table, its kept
    steps), and lets go of its arrays of every step: the files and tables written from those
    records are those of the rollouts of every step at ``record_every = 1``, to the digit."""
    spec = result.spec
    full = _write(result, tmp_path / "full", 1)
    kept = [RolloutRecord.of(spec.problem, run, 7) for run in result.rollouts]
    assert all(len(record.rollout.t) < len(run.t) / 3 for record, run in zip(kept, result.rollouts))
    thin = tmp_path / "thin"
    write_run(thin, spec.problem, kept, result.solvers, 1, 7, result.replays, None, result.timer_overhead_ns)
    assert _tables((thin / "report.md").read_text()) == _tables((full / "report.md").read_text())
    for name in ("summary.csv", "open_loop.csv"):
        assert (thin / name).read_bytes() == (full / name).read_bytes()
    pd.testing.assert_frame_equal(*(pd.read_parquet(d / "steps.parquet") for d in (thin, full)))
    # the kept steps' rows of every arm, as the rows of every step have them
    arms_full, arms_thin = (pd.read_parquet(d / "arms.parquet") for d in (full, thin))
    rows = arms_full.merge(arms_thin[["solver", "step", "arm"]], on=["solver", "step", "arm"])
    pd.testing.assert_frame_equal(arms_thin.reset_index(drop=True), rows[arms_thin.columns].reset_index(drop=True))


def test_a_run_with_an_output_directory_gives_the_tables_of_record_every_one(tmp_path, monkeypatch):
    """The same run through :func:`execute` with its output directory at the default
    ``record_every`` and at 1: every closed-loop figure of the summary that does not measure time
    (errors, drifts, norms, verdicts, limit usage) is the same to the printed digit; the records
    of the default run are kept rollout by rollout as they finished."""
    monkeypatch.setattr(records, "RECORD_STEPS", 40)  # (the default thins a short horizon: every 8th step)
    problem = load_problem(PROBLEM, [f"time.duration={DURATION}"])
    entries = tuple(resolve_solvers("exact-structured,osqp", problem))
    tables = {}
    for every in (None, 1):
        spec = RunSpec(problem, entries, mode="closed-loop", record_every=every, cache=None, out=tmp_path / f"{every}")
        run = execute(spec, say=lambda message: None)
        assert [record.rollout for record in run.records] == run.rollouts and all(r.team is None for r in run.records)
        tables[every] = pd.read_csv(tmp_path / f"{every}" / "summary.csv")
    assert auto_record_every(problem.steps) > 1
    timed = [*RUNTIME_COLUMNS, *TIMING_COLUMNS]  # (measured: no two runs time alike)
    pd.testing.assert_frame_equal(tables[None].drop(columns=timed), tables[1].drop(columns=timed))
