"""The cases of the second hostile sweep (issue 23, ``tools/hostile_sweep.py``) that were not
``ok`` on the landed code: each test fails before its fix and passes after.
"""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

import qpbench
from qpbench.apps import orchestrate
from qpbench.apps.export import load_manifest
from qpbench.apps.studies.realtime import main as study
from qpbench.apps.testing import conformance
from qpbench.apps.testing.runner import run_conformance
from qpbench.backends import FAILED, create_backend, guarded_solve
from qpbench.cli import main
from qpbench.core.budget import TimeBudget
from qpbench.core.errors import RecordFileError
from qpbench.engine import rundir
from qpbench.engine.harness import Guard

REPO = Path(__file__).resolve().parents[2]
#: A short pentagram-torque of two arms (one pinned), as the sweep runs it.
SHORT_TORQUE = [
    "pentagram-torque",
    "--set",
    "time.duration=0.01",
    "--set",
    "arms.count=2",
    "--set",
    "topology.pinned=[1]",
    "--mode",
    "closed-loop",
    "--quiet",
    "--no-cache",
]


def test_a_limited_run_whose_rollouts_all_stop_at_step_0_exits_3_with_its_report(tmp_path, capsys):
    """``limits.torque_scale = 1e-9``: best-response takes no torque rows and the exact reference
    finds the task infeasible at step 0, so no rollout records a solved step; the limits section
    has no joint to draw (it drew a figure of zero rows: "records do not fit together", exit 2,
    nothing written). Zero solved steps are valid records: exit 3 and the report."""
    out = tmp_path / "out"
    status = main(
        ["run", *SHORT_TORQUE, "--solvers", "best-response", "--set", "limits.torque_scale=1e-9", "--out", str(out)]
    )
    err = capsys.readouterr().err
    assert status == 3, err
    assert "do not fit together" not in err
    report = (out / "report.md").read_text()
    assert "## Joint limits" in report
    assert "limits_usage.png" not in report  # no joint was recorded: no figure, and no link to one
    summary = pd.read_csv(out / "summary.csv")
    assert list(summary["status"]) == ["failed"]


def _pytest(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=300,
        env=dict(os.environ),
    )


@pytest.mark.parametrize(
    "steps, says",
    [("100000000", "past the end of the recorded sequences"), ("-3", "must be a positive integer")],
)
def test_the_pytest_plugin_refuses_the_step_counts_qpbench_conformance_refuses(tmp_path, steps, says):
    """``--qpbench-steps`` has the limit of ``qpbench conformance --steps`` (the shortest built-in
    problem's run): beyond it, pytest's usage error (exit 4) names the option and the limit
    before a sequence is recorded (it used to start recording 100000000 steps)."""
    result = _pytest(["--qpbench-backend", "exact", "--qpbench-steps", steps], tmp_path)
    said = result.stdout + result.stderr
    assert result.returncode == pytest.ExitCode.USAGE_ERROR, said[-2000:]
    assert "--qpbench-steps" in said and says in said
    assert "Traceback" not in said


# --- output folders ---------------------------------------------------------------------------

FAST = ["three-axis-circle", "--solvers", "exact", "--set", "time.duration=0.02", "--quiet", "--no-cache"]


def _one_error(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert err.startswith("qpbench: error: "), err
    return err


def test_an_output_inside_the_package_is_refused(capsys):
    """``--out`` inside the package (a report mixed with the installed code, as the sweep's
    ``out-in-package`` wrote it): refused before any computation, naming ``--out`` and the folder."""
    target = REPO / "qpbench" / "sweep-out"
    assert main(["run", *FAST, "--out", str(target)]) == 2
    err = _one_error(capsys)
    assert "inside qpbench's own files" in err and "--out" in err
    assert not target.exists()


@pytest.mark.parametrize(
    "where, says",
    [
        ("own/problems/mine", "inside qpbench's own files"),
        ("own/problems", "inside qpbench's own files"),
        ("own", "holds qpbench's own files"),
        ("home", "your home folder"),
    ],
)
def test_an_output_over_qpbench_own_files_is_refused_even_with_force(tmp_path, capsys, monkeypatch, where, says):
    """With ``--force`` the commit replaced ``--out`` whole: one of qpbench's own folders (the
    built-in problems), a folder that holds them (the checkout) or the home folder was replaced
    by the report. Refused whatever ``--force`` says. (qpbench's folders and the home folder
    are stand-ins here, so that a regression deletes nothing of the checkout.)"""
    own = tmp_path / "own"
    for folder in (own / "problems", own / "qpbench", tmp_path / "home"):
        folder.mkdir(parents=True)
        (folder / "keep.txt").write_text("not qpbench's")
    monkeypatch.setattr(rundir, "own_folders", lambda: [own / "qpbench", own / "problems"])
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    before = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*"))
    assert main(["run", *FAST, "--out", str(tmp_path / where), "--force"]) == 2
    err = _one_error(capsys)
    assert says in err and "--out" in err
    assert sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*")) == before


def test_an_output_symlink_writes_where_it_points_and_stays_a_link(tmp_path, capsys):
    """``--out link`` (a symlink to a folder): the commit replaced the link by the output and left
    the link as a ``.link.old-...`` entry; the output goes where the link points."""
    (tmp_path / "target").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "target")
    assert main(["run", *FAST, "--out", str(tmp_path / "link")]) == 0, capsys.readouterr().err
    assert (tmp_path / "link").is_symlink()
    assert (tmp_path / "target" / "report.md").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link", "target"]


def test_an_output_name_too_long_for_its_staging_folder_is_refused(tmp_path, capsys):
    """A last part of ``--out`` of 250 bytes fits a file name but not the staging folder beside it
    (``.<name>.staging-<hex>``): an ``OSError`` traceback (ENAMETOOLONG); refused naming the limit."""
    out = tmp_path / ("n" * 250)
    assert main(["run", *FAST, "--out", str(out)]) == 2
    assert "bytes long; at most" in _one_error(capsys)
    longer = tmp_path / ("n" * 300) / "out"  # a too long folder on the way: the OS's error, named
    assert main(["run", *FAST, "--out", str(longer)]) == 2
    assert "File name too long" in _one_error(capsys)


def test_the_bench_checks_its_output_before_timing(tmp_path, capsys):
    """``qpbench bench --out STEM``: a ``STEM.md`` that is a directory, or a stem inside the
    package, failed only when writing, after the whole bench; refused at the start."""
    (tmp_path / "b.md").mkdir()
    assert main(["bench", "--quick", "--out", str(tmp_path / "b")]) == 2
    err = _one_error(capsys)
    assert "b.md: --out" in err and "would write this file, which is a directory" in err
    assert main(["bench", "--quick", "--out", str(REPO / "qpbench" / "bench")]) == 2
    assert "inside qpbench's own files" in _one_error(capsys)


def test_the_realtime_study_refuses_an_output_in_the_package(capsys):
    assert study([str(REPO / "sweeps" / "realtime.toml"), "--out", str(REPO / "qpbench" / "study")]) == 2
    assert "inside qpbench's own files" in capsys.readouterr().err
    assert not (REPO / "qpbench" / "study").exists()


# --- a full disk ------------------------------------------------------------------------------


def _disk_full(*args, **kwargs):
    raise OSError(errno.ENOSPC, "No space left on device")


def test_a_checkpoint_that_cannot_be_saved_is_a_warning_and_the_run_goes_on(tmp_path, capsys, monkeypatch):
    """A full disk while saving a checkpoint (``np.savez`` raising ENOSPC) was a traceback that
    left the staging folder behind; a checkpoint only serves a resume: a warning, and the run
    writes its report."""
    monkeypatch.setattr(rundir.np, "savez", _disk_full)
    with pytest.warns(UserWarning, match="cannot save the checkpoint of closed-loop/exact .*No space left"):
        status = main(["run", *FAST, "--mode", "closed-loop", "--out", str(tmp_path / "out")])
    assert status == 0, capsys.readouterr().err
    assert (tmp_path / "out" / "report.md").is_file()
    assert not [p for p in tmp_path.iterdir() if ".staging-" in p.name]


def test_an_output_that_cannot_be_written_is_a_clear_error_and_no_staging_folder_is_left(tmp_path, capsys, monkeypatch):
    """A full disk while writing the records: an ``OSError`` traceback; a clear error naming
    ``--out`` and the cause, the staging folder removed, the checkpoints kept for the re-run."""
    monkeypatch.setattr(orchestrate, "write_run", _disk_full)
    out = tmp_path / "out"
    assert main(["run", *FAST, "--mode", "closed-loop", "--out", str(out)]) == 2
    err = _one_error(capsys)
    assert str(out) in err and "No space left on device" in err and "run the same command again" in err
    assert not out.exists()
    left = sorted(p.name.split("-")[0] for p in tmp_path.iterdir())
    assert left == [".out.partial"]  # the checkpoints, for the re-run; no staging folder
    monkeypatch.undo()
    assert main(["run", *FAST, "--mode", "closed-loop", "--out", str(out)]) == 0
    assert "resuming: 1 finished" in capsys.readouterr().err


def test_an_error_during_the_run_removes_the_staging_folder(tmp_path, monkeypatch):
    """Any exception between the output folder's creation and the write (here the closed loop's
    own) left ``.out.staging-*`` beside ``--out``."""

    def broken(*args, **kwargs):
        raise RuntimeError("an engine error")

    monkeypatch.setattr(orchestrate, "closed_loop", broken)
    with pytest.raises(RuntimeError, match="an engine error"):
        main(["run", *FAST, "--mode", "closed-loop", "--out", str(tmp_path / "out")])
    assert not [p for p in tmp_path.iterdir() if ".staging-" in p.name]


# --- backends that fork, or whose version() raises --------------------------------------------

HOSTILE = Path(__file__).resolve().parents[1] / "fixtures" / "hostile_plugin"


def _cli(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    """``qpbench ARGS`` in a subprocess that finds the hostile plugins (tests/fixtures/hostile_plugin)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(HOSTILE), env.get("PYTHONPATH", "")])
    return subprocess.run(
        [sys.executable, "-m", "qpbench.cli", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=600
    )


@pytest.mark.parametrize("isolate", [[], ["--isolate"]], ids=["in-process", "isolated"])
def test_a_solve_that_forks_leaves_one_process_to_write_the_run(tmp_path, isolate):
    """``os.fork()`` in a solve: both processes went on with the run, wrote the same staging
    folder (errors of the children, figures missing) and, isolated, the same worker pipe (an
    ``UnpicklingError`` traceback). The child ends where it returns into qpbench, with a line on
    stderr; the parent writes the run alone."""
    out = tmp_path / "out"
    result = _cli(
        ["run", "three-axis-circle", "--solvers", "exact,hostile-fork", "--out", str(out), *isolate]
        + [
            "--set",
            "time.duration=0.02",
            "--set",
            "metrics.transient=0",
            "--mode",
            "closed-loop",
            "--quiet",
            "--no-cache",
        ],
        tmp_path,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "Traceback" not in result.stderr and "qpbench: error" not in result.stderr
    assert "a process forked by backend 'hostile-fork'" in result.stderr
    summary = pd.read_csv(out / "summary.csv")
    assert list(summary["status"]) == ["solved", "solved"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no staging or checkpoint left


def test_a_version_that_raises_is_recorded_as_unknown(tmp_path):
    """A plugin's ``version()`` that raises took the whole run down at write time (a traceback,
    the results lost); it is recorded as unknown, with what it raised."""
    out = tmp_path / "out"
    result = _cli(
        ["run", "three-axis-circle", "--solvers", "exact,hostile-version", "--out", str(out)]
        + [
            "--set",
            "time.duration=0.02",
            "--set",
            "metrics.transient=0",
            "--mode",
            "closed-loop",
            "--quiet",
            "--no-cache",
        ],
        tmp_path,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    run = json.loads((out / "run.json").read_text())
    assert run["solvers"]["hostile-version"]["version"] == "unknown (version() raised RuntimeError: no metadata)"


# --- JSON nested too deep ---------------------------------------------------------------------

DEEP_JSON = '{"a":' * 100000 + "1" + "}" * 100000


def test_a_run_json_nested_too_deep_is_a_clear_error(tmp_path, capsys):
    """``qpbench report DIR`` on a ``run.json`` nested 100000 deep: a ``RecursionError``
    traceback from the JSON decoder; a clear error naming the file."""
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "run.json").write_text(DEEP_JSON)
    assert main(["report", str(tmp_path / "run")]) == 2
    err = _one_error(capsys)
    assert "run.json" in err and "nested too deep" in err


def test_an_export_manifest_nested_too_deep_is_a_clear_error(tmp_path):
    (tmp_path / "manifest.json").write_text(DEEP_JSON)
    with pytest.raises(RecordFileError, match="manifest.json: cannot be read as JSON .nested too deep"):
        load_manifest(tmp_path)


# --- the real-time study's --render -----------------------------------------------------------


def test_the_realtime_study_render_of_a_folder_without_its_files_is_a_clear_error(tmp_path, capsys):
    """``--render`` on a folder that does not exist (a typo) or holds no study file: a
    ``FileNotFoundError`` traceback from making ``figures/``; a clear error, nothing created."""
    for out in (tmp_path / "nowhere", tmp_path):
        assert study([str(REPO / "sweeps" / "realtime.toml"), "--out", str(out), "--render"]) == 2
        err = capsys.readouterr().err
        assert "Traceback" not in err and "holds no file of a real-time study" in err and str(out) in err
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "period.json").write_text(DEEP_JSON)
    assert study([str(REPO / "sweeps" / "realtime.toml"), "--out", str(tmp_path), "--render"]) == 2
    assert "period.json: cannot be read as JSON" in capsys.readouterr().err


# --- the library API --------------------------------------------------------------------------


def test_run_names_overrides_given_as_one_string():
    """``qpbench.run(p, "exact", overrides="time.duration=0.05")``: the string was split into
    characters ("override 't' must have the form key=value"); a TypeError naming the argument."""
    with pytest.raises(TypeError, match="argument 'overrides' must be a list of 'key=value' strings"):
        qpbench.run("three-axis-circle", "exact", overrides="time.duration=0.05")


def test_export_sequence_names_a_wrong_argument(tmp_path):
    """``export_sequence(problem, 5)``: "expected str, bytes or os.PathLike object, not int"."""
    problem = qpbench.load_problem("three-axis-circle", ["time.duration=0.01"])
    with pytest.raises(TypeError, match="argument 'out_dir' must be a folder path, got int 5"):
        qpbench.export_sequence(problem, 5)
    with pytest.raises(TypeError, match="argument 'problem' must be a Problem"):
        qpbench.export_sequence("three-axis-circle", tmp_path / "exp")
    assert not (tmp_path / "exp").exists()


def test_a_snapshot_made_of_lists_is_a_malformed_qp_not_a_traceback():
    """``QPSnapshot(P=[[1.0]], q=[0.0, 1.0])`` solved through the guard: ``AttributeError: 'list'
    object has no attribute 'ndim'`` from the snapshot's own check; a failed step naming the
    field."""
    sol = guarded_solve(create_backend("exact"), qpbench.QPSnapshot(P=[[1.0]], q=[0.0, 1.0]))
    assert sol.status == FAILED
    assert sol.reason == "malformed QP at step 0: P is a list, not a numpy array or a scipy sparse matrix"


# --- conformance: qpbench's own work is not held to the backend's budget ----------------------


def test_conformance_records_its_sequences_outside_the_step_budget(monkeypatch):
    """The sweep's ``qpbench conformance sweep-nan --step-budget 5`` on a loaded machine: the
    exact backend's recording of the sequences (problem, kinematics, the first solve) ran under
    the checked backend's watchdog, passed the 5 s and ended the suite with "the open loop has
    no reference sequence" (exit 2). The sequences are recorded before the budgets apply."""
    real = conformance.reference_sequence

    def slow_recording(*args, **kwargs):
        time.sleep(1.5)  # (a loaded machine: longer than the step budget below)
        return real(*args, **kwargs)

    monkeypatch.setattr(conformance, "reference_sequence", slow_recording)
    budget = TimeBudget(1.0, None)
    outcomes = run_conformance(
        lambda: create_backend("exact", budget=budget),
        steps=7,  # (a step count no other test records: the cached sequences are not reused)
        problems=("three-axis-circle",),
        guard=Guard(budget),
        bounded=(),
    )
    assert [o.status for o in outcomes if o.check.endswith("three-axis-circle")] == ["passed", "passed"]
