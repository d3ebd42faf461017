"""Sweeps, schedulers and executors: what comes back from a cell is checked."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hostile_support import ROOT

from qpbench.apps.sweep import Cell, SweepFileError, checked_rows, load_sweep, run_cell
from qpbench.cli import main


@pytest.mark.parametrize(
    "line, where",
    [('name = "/../../../x"', "field 'name'"), ('name = "../up"', "field 'name'"), ("", "its file name")],
)
def test_a_sweep_name_that_climbs_out_is_refused(tmp_path, line, where):
    path = tmp_path / ".." / tmp_path.name / "...toml" if not line else tmp_path / "s.toml"
    path.write_text(f'{line}\nproblems = ["three-axis-circle"]\nsolvers = ["exact"]\n')
    with pytest.raises(SweepFileError, match=rf"toml: {where}.* is not a safe name"):
        load_sweep(path)


def _short_cell(folder: Path) -> Cell:
    path = folder / "short.toml"
    path.write_text('problems = ["three-axis-circle"]\nsolvers = ["exact"]\noverrides = ["time.duration=0.02"]\n')
    (cell,) = load_sweep(path).cells
    return cell


@pytest.fixture(scope="module")
def cell_rows(tmp_path_factory):
    cell = _short_cell(tmp_path_factory.mktemp("sweep"))
    return cell, run_cell(cell)


class _Object:
    pass


@pytest.mark.parametrize(
    "damage, reason",
    [
        (lambda rows: None, "a NoneType"),
        (lambda rows: [], "empty"),
        (lambda rows: {"rows": rows}, "a dict, not a list of rows"),
        (lambda rows: ["solved"], "row 0 is a str"),
        (lambda rows: [{**rows[0], "solve_time_median_us": _Object()}], "not a plain value"),
        (lambda rows: [{**rows[0], "solve_time_median_us": np.zeros(3)}], "not a plain value"),
        (lambda rows: [{**rows[0], 3: 1.0}], "the key 3"),
        (lambda rows: [{**rows[0], "cell": "another"}], "of cell 'another'"),
        (lambda rows: [{k: v for k, v in rows[0].items() if k != "solver"}], "no solver"),
        (lambda rows: [{k: v for k, v in rows[0].items() if k != "status"}], "no status"),
        (lambda rows: [{**rows[0], "status": "cell-failed", "reason": 3}], "one row with its reason"),
    ],
)
def test_a_malformed_result_is_a_failed_cell_with_its_reason(cell_rows, damage, reason):
    cell, rows = cell_rows
    assert checked_rows(cell, rows) is rows  # a real result passes
    (row,) = checked_rows(cell, damage(rows))
    assert row["status"] == "cell-failed" and row["cell"] == cell.id
    assert "malformed" in row["reason"] and reason in row["reason"]


def test_every_executor_checks_what_comes_back(tmp_path, monkeypatch):
    """The rows each executor yields go through the check (a sweep then records the failure)."""
    from qpbench.apps import sweep as sweep_module  # noqa: PLC0415 (the module, to replace its run_cell)

    cell = _short_cell(tmp_path)
    monkeypatch.setattr(sweep_module, "run_cell", lambda c: [{"cell": c.id, "status": "solved", "solver": object()}])
    ((got, rows),) = list(sweep_module._execute([cell], "inprocess", None, None))
    assert got == cell and rows[0]["status"] == "cell-failed" and "not a plain value" in rows[0]["reason"]


def test_the_scheduler_must_be_trusted_says_the_help_and_the_cluster_page(capsys):
    with pytest.raises(SystemExit):
        main(["sweep", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert "it must be trusted" in help_text and "pickles" in help_text
    readme = " ".join((ROOT / "docs" / "clusters.md").read_text().split())
    assert "**The scheduler must be trusted.**" in readme and "unpickling runs code" in readme
