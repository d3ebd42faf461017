"""Trust at the surfaces others can reach (issue 23): files planted beside ``--out`` or in the
cache, names used as paths, results from a Dask scheduler, and answers a backend reports solved
while they are wrong (bounds ignored, NaN or complex duals, half precision), with the
conformance suite that is to catch such backends.

Each test fails on the code before the fix and passes after.
"""

from __future__ import annotations

import math
import os
import pickle
import subprocess
import sys
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest
from shared import _private

from qpbench.apps.sweep import Cell, SweepFileError, checked_rows, load_sweep, run_cell
from qpbench.apps.testing.conformance import Tolerances, standard_checks
from qpbench.apps.testing.runner import run_conformance
from qpbench.backends import FAILED, SOLVED, Backend, Capabilities, Solution, create_backend, guarded_solve
from qpbench.cli import main
from qpbench.core.errors import ProblemFileError, QPBenchError
from qpbench.core.names import UnsafePathError, path_under
from qpbench.core.qp import QPSnapshot
from qpbench.core.records import open_loop_frame, rollout_arrays
from qpbench.engine.harness import closed_loop, load_rollout, open_loop, save_rollout
from qpbench.engine.replay import reference_sequence
from qpbench.engine.rundir import Checkpoints
from qpbench.engine.simulate import rollout
from qpbench.engine.solver_config import SolverEntry
from qpbench.model.instance import instantiate
from qpbench.spec.problem import load_problem

SHORT = ["time.duration=0.02", "metrics.transient=0"]
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def problem():
    return load_problem("three-axis-circle", SHORT)


@pytest.fixture(scope="module")
def qp(problem):
    inst = instantiate(problem)
    return inst.builder.build(0.0, inst.q0, inst.qd0)[0]


EXACT = SolverEntry("exact", "exact", {})


# --- 1. checkpoints are data, never pickles -------------------------------------------------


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


def test_a_pickle_planted_beside_out_is_never_loaded(tmp_path, problem):
    """A file planted at the checkpoint's predictable path (``.<out>.partial-<key>/<sha>``) ran
    its code on the next run; now it is discarded with a warning and the rollout recomputed."""
    checkpoints = Checkpoints(tmp_path / "out", {"problem": problem.hash})
    marker = tmp_path / "code-ran"
    _plant(checkpoints, "closed-loop/exact", pickle.dumps(("closed-loop/exact", _Planted(marker))))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        (run,) = closed_loop(problem, [EXACT], checkpoints=checkpoints)
    assert not marker.exists(), "the planted pickle was loaded: its code ran"
    assert run.status == SOLVED and len(run.t) == problem.steps + 1
    assert any("discarding the checkpoint of closed-loop/exact" in str(w.message) for w in caught)


def test_an_object_array_in_a_checkpoint_is_refused_before_it_is_read(tmp_path, problem):
    """An ``.npz`` whose member is an object array (a pickle inside): refused by its header."""
    checkpoints = Checkpoints(tmp_path / "out", {"problem": problem.hash})
    marker = tmp_path / "code-ran"
    path = checkpoints._path("closed-loop/exact")
    with open(path, "wb") as handle:
        np.savez(handle, checkpoint=np.array("closed-loop/exact"), q=np.array([_Planted(marker)], dtype=object))
    with pytest.warns(UserWarning, match="discarding the checkpoint of closed-loop/exact"):
        (run,) = closed_loop(problem, [EXACT], checkpoints=checkpoints)
    assert not marker.exists() and run.status == SOLVED


@pytest.fixture(scope="module")
def finished(problem):
    """A finished rollout of exact, to checkpoint and damage."""
    return rollout(problem, create_backend("exact"))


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
def test_a_checkpoint_that_does_not_fit_is_discarded_and_recomputed(tmp_path, problem, finished, damage):
    checkpoints = Checkpoints(tmp_path / "out", {"problem": problem.hash})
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
        (run,) = closed_loop(problem, [EXACT], checkpoints=checkpoints)
    assert run.status == SOLVED and np.array_equal(run.q, finished.q)
    assert len(run.t) == problem.steps + 1


def test_a_checkpoint_round_trips_as_data(tmp_path, problem, finished):
    """What a run resumes from is the rollout it saved, array for array and field for field."""
    checkpoints = Checkpoints(tmp_path / "out", {"problem": problem.hash})
    save_rollout(checkpoints, finished)
    assert [p.suffix for p in checkpoints.directory.iterdir()] == [".npz"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        loaded = load_rollout(checkpoints, "exact", problem)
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


def test_open_loop_checkpoints_round_trip_and_a_bad_one_is_recomputed(tmp_path, problem):
    checkpoints = Checkpoints(tmp_path / "out", {"problem": problem.hash})
    entries = [EXACT, SolverEntry("osqp", "osqp", {})]
    first = open_loop(problem, entries, checkpoints=checkpoints)
    assert checkpoints.count() == 3  # exact, osqp (warm), osqp (cold)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        again = open_loop(problem, entries, checkpoints=checkpoints)  # every replay from its checkpoint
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
        third = open_loop(problem, entries, checkpoints=checkpoints)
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
