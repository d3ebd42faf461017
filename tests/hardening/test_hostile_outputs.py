"""Hostile surfaces around the output: output folders, staging, checkpoints, caches, reports and
exports; nothing planted is loaded and nothing written is lost."""

from __future__ import annotations

import errno
import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hostile_support import EXACT, EXACT_RUN, HOSTILE, ROOT, SHORT, cli
from shared import _private

from qpbench.apps import orchestrate
from qpbench.apps.export import export_sequence, load_manifest, rebuild_step
from qpbench.apps.studies.realtime import main as study
from qpbench.backends import SOLVED, create_backend
from qpbench.cli import main
from qpbench.core.errors import RecordFileError
from qpbench.core.records import open_loop_frame, rollout_arrays
from qpbench.engine import rundir
from qpbench.engine.harness import closed_loop, load_rollout, open_loop, save_rollout
from qpbench.engine.replay import reference_sequence
from qpbench.engine.rundir import Checkpoints
from qpbench.engine.simulate import rollout
from qpbench.engine.solver_config import SolverEntry
from qpbench.spec.problem import load_problem


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_out_of_another_problem_is_refused_and_force_leaves_no_stale_file(tmp_path):
    out = tmp_path / "out"
    assert main([*EXACT_RUN, "--out", str(out), "--quiet", "--no-cache"]) == 0
    assert (out / "open_loop.csv").is_file()
    args = [
        "run",
        "point-to-point",
        "--solvers",
        "exact",
        *SHORT,
        "--mode",
        "closed-loop",
        "--out",
        str(out),
        "--quiet",
    ]
    assert main(args) == 2  # another problem's output: refused
    assert json.loads((out / "run.json").read_text())["problem"] == "three-axis-circle"
    assert main(args + ["--force"]) == 0
    assert not (out / "open_loop.csv").exists() and not (out / "open_loop.parquet").exists()
    meta = json.loads((out / "run.json").read_text())
    assert meta["problem"] == "point-to-point" and len(meta["run_id"]) == 32
    assert not any(name.startswith("runtime_open_loop") for name in os.listdir(out / "figures"))


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_an_earlier_output_of_the_same_problem_is_replaced_with_a_note(tmp_path, capsys):
    """Other settings of the same problem (another hash) replace its output whole, with a note:
    the default --out qpbench-results/<problem> stays usable (the README's first command)."""
    out = tmp_path / "out"
    assert (
        main(
            [
                *EXACT_RUN,
                "--mode",
                "closed-loop",
                "--out",
                str(out),
                "--quiet",
            ]
        )
        == 0
    )
    first = json.loads((out / "run.json").read_text())["problem_hash"]
    capsys.readouterr()
    assert (
        main(
            [
                "run",
                "three-axis-circle",
                "--solvers",
                "exact",
                "--set",
                "time.duration=0.03",
                "--set",
                "metrics.transient=0",
                "--mode",
                "closed-loop",
                "--out",
                str(out),
                "--quiet",
            ]
        )
        == 0
    )
    assert f"replacing the earlier output of three-axis-circle (problem hash {first[:12]}" in capsys.readouterr().err
    assert json.loads((out / "run.json").read_text())["problem_hash"] != first


def test_a_foreign_non_empty_out_is_refused(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert main([*EXACT_RUN, "--out", str(out), "--quiet"]) == 2
    assert (out / "notes.txt").read_text() == "mine"


def test_an_unwritable_out_fails_before_any_work(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    start = time.perf_counter()
    assert main(["run", "pentagram", "--out", str(blocker / "out"), "--quiet"]) == 2
    assert time.perf_counter() - start < 10  # (the 20 s pentagram was not run)
    assert "cannot write the output" in capsys.readouterr().err


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_an_unwritable_cache_is_a_warning(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    code = main(
        [
            *EXACT_RUN,
            "--out",
            str(tmp_path / "out"),
            "--quiet",
            "--cache",
            str(blocker / "cache"),
        ]
    )
    assert code == 0
    assert "warning: the cache" in capsys.readouterr().err


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_a_failed_write_keeps_the_previous_output(tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"
    assert (
        main(
            [
                *EXACT_RUN,
                "--mode",
                "closed-loop",
                "--out",
                str(out),
                "--quiet",
            ]
        )
        == 0
    )
    before = (out / "run.json").read_text()
    import qpbench.apps.orchestrate as orchestrate_module

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(orchestrate_module, "write_run", broken)
    capsys.readouterr()
    # the failed write is an error naming the output and its cause (exit 2), not a traceback
    assert main([*EXACT_RUN, "--mode", "closed-loop", "--out", str(out), "--quiet"]) == 2
    assert f"{out}: cannot write the run's output (disk full)" in capsys.readouterr().err
    assert (out / "run.json").read_text() == before
    assert not [p for p in tmp_path.iterdir() if ".staging-" in p.name]


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_report_refuses_a_file_of_another_run(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    assert (
        main(
            [
                *EXACT_RUN,
                "--mode",
                "closed-loop",
                "--out",
                str(a),
                "--quiet",
            ]
        )
        == 0
    )
    assert (
        main(
            [
                "run",
                "three-axis-circle",
                "--solvers",
                "exact",
                "--set",
                "time.duration=0.08",
                "--set",
                "metrics.transient=0",
                "--mode",
                "closed-loop",
                "--out",
                str(b),
                "--quiet",
            ]
        )
        == 0
    )
    assert main(["report", str(a)]) == 0
    shutil.copy(b / "summary.csv", a / "summary.csv")
    assert main(["report", str(a)]) == 2


def test_export_refuses_another_problems_directory(tmp_path):
    out = tmp_path / "export"
    assert main(["export", "three-axis-circle", *SHORT, "--out", str(out), "--quiet"]) == 0
    steps = sorted(p.name for p in out.glob("step_*.npz"))
    assert main(["export", "point-to-point", *SHORT, "--out", str(out), "--quiet"]) == 2
    assert (
        main(
            [
                "export",
                "three-axis-circle",
                "--set",
                "time.duration=0.02",
                "--set",
                "metrics.transient=0",
                "--out",
                str(out),
                "--quiet",
                "--force",
            ]
        )
        == 0
    )
    assert len(list(out.glob("step_*.npz"))) == 21 < len(steps)


def _sleeper_run(out, solvers: str, *extra: str) -> list[str]:
    """The arguments of a short closed-loop run of ``solvers`` (with the hostile plugin's
    ``hostile-sleep``, which sleeps in its first solve) into ``out``."""
    return [
        "run",
        "three-axis-circle",
        "--set",
        "time.duration=0.05",
        *extra,
        "--solvers",
        solvers,
        "--mode",
        "closed-loop",
        "--out",
        str(out),
        "--quiet",
    ]


def _start_cli(args: list[str], cwd) -> subprocess.Popen:
    """``qpbench`` with ``args`` in a child process that sees the hostile plugin (to interrupt)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(HOSTILE), env.get("PYTHONPATH", "")])
    return subprocess.Popen(
        [sys.executable, "-m", "qpbench.cli", *args],
        cwd=cwd,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_ctrl_c_keeps_finished_rollouts_and_the_run_resumes(tmp_path):
    out = tmp_path / "out"
    args = _sleeper_run(out, "exact,hostile-sleep", "--set", "metrics.transient=0")
    process = _start_cli(args, tmp_path)
    partial = list(tmp_path.glob(".out.partial-*"))
    deadline = time.time() + 120
    while time.time() < deadline and not any(list(d.glob("*.npz")) for d in partial):
        time.sleep(0.2)  # until exact has finished and hostile-sleep sleeps
        partial = list(tmp_path.glob(".out.partial-*"))
    time.sleep(1.0)
    process.send_signal(signal.SIGINT)
    stdout, stderr = process.communicate(timeout=60)
    assert process.returncode == 130, stderr
    summary = pd.read_csv(out / "summary.csv").set_index("solver")
    assert summary.loc["exact", "status"] == "solved"
    assert summary.loc["hostile-sleep", "status"] == "interrupted"
    assert partial and any(partial[0].glob("*.npz"))
    # the same command resumes: exact is not run again (its checkpoint is reused), and the
    # sleeper, now with a step budget (budgets do not change finished results, so they are not
    # part of the resume key), fails at its step; the checkpoints go once the run is committed
    again = cli([*args, "--step-budget", "1"], tmp_path)
    assert again.returncode == 3, again.stderr
    assert "resuming: 1 finished" in again.stderr
    summary = pd.read_csv(out / "summary.csv").set_index("solver")
    assert summary.loc["exact", "status"] == "solved" and summary.loc["hostile-sleep", "status"] == "failed"
    assert not list(tmp_path.glob(".out.partial-*"))


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_ctrl_c_before_any_rollout_finished_keeps_a_readable_run(tmp_path):
    """Ctrl-C while the first rollout still runs: exit 130 and a report whose every row is marked
    interrupted (the steps table of rollouts without a step had lacked the columns the report
    reads, and the run ended with exit 2 and no output)."""
    out = tmp_path / "out"
    args = _sleeper_run(out, "hostile-sleep,exact")
    process = _start_cli(args, tmp_path)
    deadline = time.time() + 120
    while time.time() < deadline and not list(tmp_path.glob(".out.partial-*")):
        time.sleep(0.05)  # the run has started: hostile-sleep, first, sleeps in its first solve
    time.sleep(1.0)
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == 130, stderr
    summary = pd.read_csv(out / "summary.csv").set_index("solver")
    assert set(summary["status"]) == {"interrupted"}
    assert "interrupted" in (out / "report.md").read_text()


class _Planted:
    """Unpickling this makes the directory ``marker``: the proof that a planted file ran code."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.mkdir, (str(self.marker),))


def _plant(checkpoints: Checkpoints, name: str, payload: bytes) -> list[Path]:
    """``payload`` at every name a checkpoint ``name`` has had (``.pickle``, ``.npz``)."""
    stem = checkpoints._path(name).with_suffix("")
    paths = [stem.with_suffix(".pickle"), stem.with_suffix(".npz")]
    for path in paths:
        path.write_bytes(payload)
    return paths


def test_a_pickle_planted_beside_out_is_never_loaded(tmp_path, brief_problem):
    """A file planted at the checkpoint's predictable path (``.<out>.partial-<key>/<sha>``) ran
    its code on the next run; now it is discarded with a warning and the rollout recomputed."""
    checkpoints = Checkpoints(tmp_path / "out", {"problem": brief_problem.hash})
    marker = tmp_path / "code-ran"
    _plant(checkpoints, "closed-loop/exact", pickle.dumps(("closed-loop/exact", _Planted(marker))))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        (run,) = closed_loop(brief_problem, [EXACT], checkpoints=checkpoints)
    assert not marker.exists(), "the planted pickle was loaded: its code ran"
    assert run.status == SOLVED and len(run.t) == brief_problem.steps + 1
    assert any("discarding the checkpoint of closed-loop/exact" in str(w.message) for w in caught)


def test_an_object_array_in_a_checkpoint_is_refused_before_it_is_read(tmp_path, brief_problem):
    """An ``.npz`` whose member is an object array (a pickle inside): refused by its header."""
    checkpoints = Checkpoints(tmp_path / "out", {"problem": brief_problem.hash})
    marker = tmp_path / "code-ran"
    path = checkpoints._path("closed-loop/exact")
    with open(path, "wb") as handle:
        np.savez(handle, checkpoint=np.array("closed-loop/exact"), q=np.array([_Planted(marker)], dtype=object))
    with pytest.warns(UserWarning, match="discarding the checkpoint of closed-loop/exact"):
        (run,) = closed_loop(brief_problem, [EXACT], checkpoints=checkpoints)
    assert not marker.exists() and run.status == SOLVED


@pytest.fixture(scope="module")
def finished(brief_problem):
    """A finished rollout of exact, to checkpoint and damage."""
    return rollout(brief_problem, create_backend("exact"))


def _damaged(arrays: dict[str, np.ndarray], damage: str) -> dict[str, np.ndarray]:
    arrays = dict(arrays)
    if damage == "missing field":
        del arrays["qdd"]
    elif damage == "wrong shape":
        arrays["q"] = np.hstack([arrays["q"], arrays["q"][:, :1]])
    elif damage == "wrong dtype":
        arrays["step"] = arrays["step"].astype(float)
    elif damage == "text for numbers":
        arrays["t"] = np.array(["0.0"] * len(arrays["t"]))
    elif damage == "too many steps":
        arrays = {k: (np.concatenate([v, v]) if k not in ("fields", "q_desired") else v) for k, v in arrays.items()}
        arrays["step"] = np.arange(len(arrays["step"]))
    elif damage == "another solver's":
        arrays["fields"] = np.array(str(arrays["fields"][()]).replace('"solver": "exact"', '"solver": "osqp"'))
    elif damage == "not JSON":
        arrays["fields"] = np.array("{solver: exact")
    return arrays


@pytest.mark.parametrize(
    "damage",
    [
        "missing field",
        "wrong shape",
        "wrong dtype",
        "text for numbers",
        "too many steps",
        "another solver's",
        "not JSON",
        "truncated",
        "not a zip",
    ],
)
def test_a_checkpoint_that_does_not_fit_is_discarded_and_recomputed(tmp_path, brief_problem, finished, damage):
    checkpoints = Checkpoints(tmp_path / "out", {"problem": brief_problem.hash})
    save_rollout(checkpoints, finished)
    path = checkpoints._path("closed-loop/exact")
    assert path.suffix == ".npz" and zipfile.is_zipfile(path)
    if damage == "truncated":
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    elif damage == "not a zip":
        path.write_bytes(b"\x00" * 100)
    else:
        with open(path, "wb") as handle:
            np.savez(handle, checkpoint=np.array("closed-loop/exact"), **_damaged(rollout_arrays(finished), damage))
    with pytest.warns(UserWarning, match="discarding the checkpoint of closed-loop/exact"):
        (run,) = closed_loop(brief_problem, [EXACT], checkpoints=checkpoints)
    assert run.status == SOLVED and np.array_equal(run.q, finished.q)
    assert len(run.t) == brief_problem.steps + 1


def test_a_checkpoint_round_trips_as_data(tmp_path, brief_problem, finished):
    """What a run resumes from is the rollout it saved, array for array and field for field."""
    checkpoints = Checkpoints(tmp_path / "out", {"problem": brief_problem.hash})
    save_rollout(checkpoints, finished)
    assert [p.suffix for p in checkpoints.directory.iterdir()] == [".npz"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        loaded = load_rollout(checkpoints, "exact", brief_problem)
    for name, value in vars(finished).items():
        other = getattr(loaded, name)
        if isinstance(value, np.ndarray):
            assert other.dtype == value.dtype and np.array_equal(other, value, equal_nan=True), name
        else:
            assert other == value, name
    # another problem's checkpoint under the same name is not this one's
    longer = load_problem("three-axis-circle", ["time.duration=0.03", "metrics.transient=0"])
    with pytest.warns(UserWarning, match="discarding the checkpoint"):
        assert load_rollout(checkpoints, "exact", longer) is None


def test_open_loop_checkpoints_round_trip_and_a_bad_one_is_recomputed(tmp_path, brief_problem):
    checkpoints = Checkpoints(tmp_path / "out", {"problem": brief_problem.hash})
    entries = [EXACT, SolverEntry("osqp", "osqp", {})]
    first = open_loop(brief_problem, entries, checkpoints=checkpoints)
    assert checkpoints.count() == 3  # exact, osqp (warm), osqp (cold)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        again = open_loop(brief_problem, entries, checkpoints=checkpoints)  # every replay from its checkpoint
    assert [r.label for r in again] == [r.label for r in first]
    assert open_loop_frame(again).equals(open_loop_frame(first))
    for a, b in zip(first, again):
        assert a.settings == b.settings and a.mode == b.mode and a.result.status == b.result.status
    # a replay of another step count (a truncated status list) is discarded
    path = checkpoints._path("open-loop/exact")
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    arrays = {k: (v[:-1] if v.ndim == 1 else v) for k, v in arrays.items()}
    with open(path, "wb") as handle:
        np.savez(handle, **arrays)
    with pytest.warns(UserWarning, match="discarding the checkpoint of open-loop/exact"):
        third = open_loop(brief_problem, entries, checkpoints=checkpoints)
    timing = ["solve_time_us", "convert_time_us"]
    assert open_loop_frame(third).drop(columns=timing).equals(open_loop_frame(first).drop(columns=timing))


def test_no_pickle_is_loaded_from_a_path_others_can_write():
    """The package reads no pickle at all (checkpoints and caches are ``.npz`` with
    ``allow_pickle=False``); the test suite's shared results only from this user's private
    directory."""
    found = subprocess.run(
        ["grep", "-rn", "-E", r"pickle\.loads?\(|allow_pickle=True", str(ROOT / "qpbench")],
        capture_output=True,
        text=True,
    ).stdout
    assert found == "", found
    assert not _private(Path("/tmp")) and not _private(Path("/no/such/dir"))


def _write_member(path: Path, member: str, header: dict | None = None, array: np.ndarray | None = None) -> None:
    """Rewrite one ``.npy`` member of the zip ``path``: a bare header (no data) or an array."""
    with zipfile.ZipFile(path) as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    import io  # noqa: PLC0415

    buffer = io.BytesIO()
    if header is not None:
        np.lib.format.write_array_header_1_0(buffer, header)
    else:
        np.lib.format.write_array(buffer, array)
    members[member] = buffer.getvalue()
    with zipfile.ZipFile(path, "w") as archive:
        for name, data in members.items():
            archive.writestr(name, data)


def _entry_damage(path: Path, damage: str) -> None:
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    K = len(arrays["step"])
    if damage == "truncated":
        path.write_bytes(path.read_bytes()[: path.stat().st_size * 2 // 3])
    elif damage == "huge header":
        _write_member(path, "x.npy", header={"descr": "<f8", "fortran_order": False, "shape": (4_800_000_000_000,)})
    elif damage == "two million steps":
        _write_member(path, "step.npy", header={"descr": "<i8", "fortran_order": False, "shape": (2_000_000,)})
    elif damage == "too few rows":
        np.savez(path, **{k: (v[: K - 5] if v.ndim and len(v) == K else v) for k, v in arrays.items()})
    elif damage == "wrong reference":
        np.savez(path, **{**arrays, "x": arrays["x"] * 1.001})
    elif damage == "wrong duals":
        np.savez(path, **{**arrays, "y": arrays["y"] + 1e-3})
    elif damage == "another start":
        q = arrays["q"].copy()
        q[0] += 1e-9
        np.savez(path, **{**arrays, "q": q})
    elif damage == "object array":
        _write_member(path, "y.npy", array=np.array([_Planted(path.parent / "code-ran")], dtype=object))


@pytest.mark.parametrize(
    "damage",
    [
        "truncated",
        "huge header",
        "two million steps",
        "too few rows",
        "wrong reference",
        "wrong duals",
        "another start",
        "object array",
    ],
)
def test_a_damaged_cache_entry_is_rebuilt_with_a_warning(tmp_path, brief_problem, damage):
    truth = reference_sequence(brief_problem, None, tmp_path)
    (path,) = (tmp_path / "sequences").glob("*.npz")
    _entry_damage(path, damage)
    with pytest.warns(UserWarning, match="damaged reference-sequence cache entry, rebuilt"):
        rebuilt = reference_sequence(brief_problem, None, tmp_path)
    assert np.array_equal(rebuilt.x, truth.x) and np.array_equal(rebuilt.y, truth.y) and len(rebuilt) == len(truth)
    assert not (tmp_path / "code-ran").exists()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the entry was rewritten: read back without a warning
        again = reference_sequence(brief_problem, None, tmp_path)
    assert np.array_equal(again.x, truth.x)


def test_a_cache_entry_whose_start_differs_by_round_off_is_read_not_rebuilt(tmp_path, brief_problem):
    """A start computed in another process differs in its last bits (1e-17 rad was measured between
    a CLI run and a library process): the entry is the problem's and is read, not rebuilt."""
    truth = reference_sequence(brief_problem, None, tmp_path)
    (path,) = (tmp_path / "sequences").glob("*.npz")
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    arrays["q"][0] = np.nextafter(arrays["q"][0], np.inf)  # one unit in the last place
    np.savez(path, **arrays)
    written = path.stat().st_mtime_ns
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        again = reference_sequence(brief_problem, None, tmp_path)
    assert path.stat().st_mtime_ns == written  # not rewritten
    assert np.array_equal(again.x, truth.x) and len(again) == len(truth)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("export")
    export_sequence(load_problem("three-axis-circle", ["time.duration=0.01"]), out, steps=2)
    return out


def spoiled(exported, tmp_path, change) -> Path:
    """A copy of the export whose states.npz is changed by ``change(states)``."""
    copy = tmp_path / "export"
    shutil.copytree(exported, copy)
    with np.load(copy / "states.npz") as data:
        states = {key: data[key] for key in data.files}
    change(states)
    np.savez(copy / "states.npz", **states)
    return copy


def test_rebuild_step_of_a_good_export(exported):
    assert rebuild_step(exported, 1).step == 1


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda s: s.update(q=np.zeros((3, 5))), r"array 'q' has shape \(3, 5\).*expected \(3, 12\)"),
        (lambda s: s.update(qd=s["qd"][:1]), r"array 'qd' has shape \(1, 12\)"),
        (lambda s: s.update(t=np.zeros((3, 2))), r"array 't' has shape \(3, 2\)"),
        (lambda s: s.update(step=np.array(["a", "b", "c"])), r"'step' must be a vector of integers"),
        (lambda s: s["q"].__setitem__((1, 0), np.nan), r"array 'q' holds NaN"),
        (lambda s: s.pop("qd"), r"lacks the array\(s\) \['qd'\]"),
    ],
    ids=["wide-q", "short-qd", "t-2d", "step-strings", "nan", "missing-key"],
)
def test_rebuild_step_names_a_bad_states_file(exported, tmp_path, change, message):
    copy = spoiled(exported, tmp_path, change)
    with pytest.raises(RecordFileError, match=message) as raised:
        rebuild_step(copy, 1)
    assert str(copy / "states.npz") in str(raised.value)


@pytest.mark.parametrize("k", [3, -1, 10**9])
def test_rebuild_step_out_of_range_names_the_file(exported, k):
    with pytest.raises(RecordFileError, match=rf"states.npz: step {k} is not in this export, which holds steps 0\.\.2"):
        rebuild_step(exported, k)


@pytest.mark.parametrize("k", ["1", 1.0, True, None])
def test_rebuild_step_of_a_step_that_is_no_integer(exported, k):
    with pytest.raises(TypeError, match="argument 'k' must be an integer"):
        rebuild_step(exported, k)


# -- exports: load_step and rebuild_step ----------------------------------------------------------


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("export")
    assert (
        main(
            ["export", "three-axis-circle", "--out", str(out), "--steps", "3", "--quiet", "--set", "time.duration=0.05"]
        )
        == 0
    )
    return out


def test_corrupt_step_file_is_named(export_dir, tmp_path):
    from qpbench.apps.export import load_step, step_file

    copy = tmp_path / "export"
    shutil.copytree(export_dir, copy)
    assert load_step(copy, 1).P.shape[0] > 0
    (copy / step_file(1)).write_bytes((copy / step_file(1)).read_bytes()[:100])  # truncated
    (copy / step_file(2)).write_text("not a QP")
    for k in (1, 2):
        with pytest.raises(RecordFileError, match=rf"{copy / step_file(k)}: unreadable QP file"):
            load_step(copy, k)
    with pytest.raises(RecordFileError, match=rf"{step_file(9)}: no such step file; .* holds steps 0\.\.3"):
        load_step(copy, 9)


@pytest.mark.parametrize("k", [-1, 4, 100])
def test_rebuild_step_outside_the_range_names_the_range(export_dir, k):
    from qpbench.apps.export import rebuild_step

    with pytest.raises(RecordFileError, match=rf"step {k} is not in this export, which holds steps 0\.\.3"):
        rebuild_step(export_dir, k)


def test_rebuild_step_in_range_still_works(export_dir):
    from qpbench.apps.export import load_step, rebuild_step

    np.testing.assert_array_equal(rebuild_step(export_dir, 3).q, load_step(export_dir, 3).q)


@pytest.mark.parametrize(
    "name,content,message",
    [
        ("steps.parquet", b"PAR1 garbage", r"steps.parquet: unreadable"),
        ("summary.csv", b"\x00\xff\xfe\x00", r"summary.csv: (unreadable|lacks the column)"),
        ("summary.csv", b"a,b\n1,2\n", r"summary.csv: lacks the column\(s\) \['solver'"),
        ("run.json", b'{"problem": "three-axis-ci', r"run.json: cannot be read as JSON"),
        ("run.json", b'{"problem": "x"}', r"run.json: lacks the key\(s\) \['problem_hash'"),
        ("open_loop.parquet", b"", r"open_loop.parquet: unreadable"),
        ("open_loop.csv", b"solver\nexact\n", r"open_loop.csv: lacks the column\(s\)"),
    ],
)
def test_report_names_the_corrupt_file(run_dir, tmp_path, capsys, name, content, message):
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    (copy / name).write_bytes(content)
    if name != "run.json":
        # run.json records each data file's digest: the changed file is named as not the run's
        assert main(["report", str(copy)]) == 2
        err = capsys.readouterr().err
        assert f"{copy / name}: this file differs from the one run" in err, err
    # without the digests (a run.json written before they existed), the reader names the damage
    _forget_digests(copy)
    assert main(["report", str(copy)]) == 2
    err = capsys.readouterr().err
    assert str(copy) in err
    import re

    assert re.search(message, err), err


def _forget_digests(directory):
    try:
        meta = json.loads((directory / "run.json").read_text())
    except ValueError:
        return  # (the damaged file is run.json itself)
    meta.pop("files", None)
    (directory / "run.json").write_text(json.dumps(meta))


def test_report_names_records_that_do_not_fit(run_dir, tmp_path, capsys):
    """A run.json whose problem table is of another shape (here: no path kind) is named, not a
    KeyError traceback."""
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    meta = json.loads((copy / "run.json").read_text())
    del meta["resolved_problem"]["path"]
    (copy / "run.json").write_text(json.dumps(meta))
    assert main(["report", str(copy)]) == 2
    assert "the records do not fit together" in capsys.readouterr().err


def test_report_of_an_intact_directory_still_renders(run_dir, capsys):
    assert main(["report", str(run_dir)]) == 0


@pytest.mark.parametrize(
    "content,message",
    [
        (b"solver,model\nntznn,constant\n", r"robustness.csv: lacks the column\(s\) \['channel'"),
        (b"\xff\xfe\x00\x00garbage", r"robustness.csv: (unreadable|lacks the column)"),
    ],
)
def test_report_names_a_corrupt_robustness_table(run_dir, tmp_path, capsys, content, message):
    import re

    copy = tmp_path / "robustness"
    shutil.copytree(run_dir, copy)
    (copy / "robustness.csv").write_bytes(content)
    assert main(["report", str(copy)]) == 2
    err = capsys.readouterr().err
    assert "robustness.csv: this file is not part of run" in err or "differs from the one run" in err, err
    _forget_digests(copy)
    assert main(["report", str(copy)]) == 2
    err = capsys.readouterr().err
    assert re.search(message, err), err


REPO = Path(__file__).resolve().parents[2]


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


# Nothing lost (issue 33): files qpbench did not write are never replaced, with or without --force


def _committed(out: Path, name: str = "three-axis-circle", problem_hash: str = "h1") -> None:
    """A committed run output of ``name`` in ``out``, as ``qpbench run`` leaves one."""
    output = rundir.OutputDirectory(out, "run", problem_hash, problem_name=name)
    (output.staging / "run.json").write_text(json.dumps({"problem_name": name, "problem_hash": problem_hash}))
    (output.staging / "report.md").write_text("# report\n")
    (output.staging / "figures").mkdir()
    (output.staging / "figures" / "fig3_exact.png").write_bytes(b"png")
    output.commit()


@pytest.mark.parametrize("force", [False, True], ids=["plain", "force"])
def test_a_rerun_into_an_output_with_a_file_added_refuses_and_names_it(tmp_path, force):
    out = tmp_path / "real"
    _committed(out)
    (out / "precious.txt").write_text("mine")
    with pytest.raises(rundir.OutputDirectoryError, match=r"precious\.txt"):
        rundir.OutputDirectory(out, "run", "h1", force=force, problem_name="three-axis-circle")
    assert (out / "precious.txt").read_text() == "mine"
    assert not list(tmp_path.glob(".real.staging-*"))


def test_a_rerun_into_its_own_output_still_replaces_it(tmp_path):
    out = tmp_path / "real"
    _committed(out)
    _committed(out, problem_hash="h2")
    assert json.loads((out / "run.json").read_text())["problem_hash"] == "h2"
    assert (out / rundir.INVENTORY).read_text().splitlines() == ["figures/fig3_exact.png", "report.md", "run.json"]


def test_force_over_a_folder_of_the_users_files_refuses(tmp_path):
    out = tmp_path / "mine"
    (out / "deep").mkdir(parents=True)
    (out / "deep" / "keep.txt").write_text("mine")
    with pytest.raises(rundir.OutputDirectoryError, match=r"deep/keep\.txt"):
        rundir.OutputDirectory(out, "run", "h1", force=True, problem_name="three-axis-circle")
    assert (out / "deep" / "keep.txt").read_text() == "mine"


def test_a_file_added_while_the_run_ran_stops_the_commit(tmp_path):
    out = tmp_path / "real"
    _committed(out)
    output = rundir.OutputDirectory(out, "run", "h1", problem_name="three-axis-circle")
    (out / "late.txt").write_text("mine")
    with pytest.raises(rundir.OutputDirectoryError, match=r"late\.txt"):
        output.commit()
    assert (out / "late.txt").read_text() == "mine" and (out / "run.json").is_file()


@pytest.mark.parametrize("where", [".", "..", "../.."], ids=["cwd", "parent", "grandparent"])
def test_an_output_that_is_or_holds_the_working_directory_is_refused(tmp_path, monkeypatch, where):
    work = tmp_path / "a" / "b" / "work"
    work.mkdir(parents=True)
    (work / "keep.txt").write_text("mine")
    monkeypatch.chdir(work)
    with pytest.raises(rundir.OutputDirectoryError, match="working directory"):
        rundir.OutputDirectory(where, "run", "h1", force=True, problem_name="three-axis-circle")
    assert (work / "keep.txt").read_text() == "mine"


def test_out_dot_force_from_the_command_line_is_refused_and_keeps_the_folder(tmp_path, monkeypatch, capsys):
    (tmp_path / "keep.txt").write_text("mine")
    monkeypatch.chdir(tmp_path)
    assert main([*EXACT_RUN, "--out", ".", "--force", "--quiet"]) == 2
    assert "working directory" in capsys.readouterr().err
    assert (tmp_path / "keep.txt").read_text() == "mine"


def test_the_staging_folder_of_a_killed_run_is_removed_by_the_next_run(tmp_path):
    out = tmp_path / "out"
    stale = tmp_path / ".out.staging-0123456789ab"
    stale.mkdir()
    (stale / "steps.parquet").write_bytes(b"half")
    old = tmp_path / ".out.old-0123456789ab"
    old.mkdir()
    output = rundir.OutputDirectory(out, "run", "h1", problem_name="three-axis-circle")
    assert sorted(p.name for p in output.removed) == [old.name, stale.name]
    assert not stale.exists() and not old.exists()
    assert [p.name for p in tmp_path.glob(".out.staging-*")] == [output.staging.name]
    output.discard()


def test_the_staging_folder_of_a_running_run_is_left_alone(tmp_path):
    out = tmp_path / "out"
    running = rundir.OutputDirectory(out, "run", "h1", problem_name="three-axis-circle")
    second = rundir.OutputDirectory(out, "run", "h1", problem_name="three-axis-circle")  # (its flock is held)
    assert second.removed == [] and running.staging.is_dir()
    second.discard()
    running.discard()


def test_the_command_says_it_removed_a_killed_runs_staging_folder(tmp_path, capsys):
    stale = tmp_path / ".out.staging-0123456789ab"
    stale.mkdir()
    assert main(["export", "three-axis-circle", "--steps", "1", "--out", str(tmp_path / "out")]) == 0
    assert f"removed {stale.name}, left beside --out by a run that was killed" in capsys.readouterr().err
    assert not stale.exists()


def test_resuming_counts_only_the_checkpoints_that_pass_their_checks(tmp_path, brief_problem, finished, capsys):
    """A planted checkpoint that does not fit is discarded: "resuming" is said of none."""
    checkpoints = Checkpoints(tmp_path / "out", {"problem": brief_problem.hash})
    save_rollout(checkpoints, finished)
    path = checkpoints._path("closed-loop/exact")
    path.write_bytes(b"\x00" * 100)
    with pytest.warns(UserWarning, match="discarding the checkpoint"):
        closed_loop(brief_problem, [EXACT], checkpoints=checkpoints)
    assert checkpoints.count() == 1 and checkpoints.loaded == 0
    closed_loop(brief_problem, [EXACT], checkpoints=checkpoints)
    assert checkpoints.loaded == 1
