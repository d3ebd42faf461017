"""Trust at the surfaces others can reach (issue 23): files planted beside ``--out`` or in the
cache, names used as paths, results from a Dask scheduler, and answers a backend reports solved
while they are wrong (bounds ignored, NaN or complex duals, half precision), with the
conformance suite that is to catch such backends.

Each test fails on the code before the fix and passes after.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import os
import pickle
import subprocess
import sys
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from shared import _private

from qpbench.apps.sweep import Cell, SweepFileError, checked_rows, load_sweep, run_cell
from qpbench.apps.testing.conformance import Tolerances, standard_checks
from qpbench.apps.testing.runner import run_conformance
from qpbench.backends import FAILED, SOLVED, Backend, Capabilities, create_backend, guarded_solve
from qpbench.cli import main
from qpbench.core.errors import ProblemFileError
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
ROOT = Path(__file__).resolve().parents[2]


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


# --- 2. names used as paths -------------------------------------------------------------------


def _problem_file(tmp_path: Path, name: str) -> Path:
    text = (importlib.resources.files("qpbench.problems") / "three-axis-circle.toml").read_text()
    assert 'name = "three-axis-circle"' in text
    path = tmp_path / "climbs.toml"
    path.write_text(text.replace('name = "three-axis-circle"', f"name = {name!r}".replace("'", '"')))
    return path


@pytest.mark.parametrize("name", ["../../escaped-run", "/../../../x", "..", ".", "a/b", "two words", "x\\y"])
def test_a_problem_name_that_is_not_one_folder_name_is_refused(tmp_path, name):
    path = _problem_file(tmp_path, name)
    with pytest.raises(ProblemFileError, match=r"climbs\.toml: field 'name': .* is not a safe name"):
        load_problem(str(path))


def test_run_refuses_a_climbing_name_before_writing_anything(tmp_path, monkeypatch, capsys):
    """``name = "../../escaped-run"`` put the default output two folders above ``reports/``."""
    work = tmp_path / "a" / "b"
    work.mkdir(parents=True)
    monkeypatch.chdir(work)
    path = _problem_file(tmp_path, "../../escaped-run")
    code = main(["run", str(path), "--set", "time.duration=0.02", "--solvers", "exact", "--quiet"])
    assert code == 2
    assert "field 'name'" in capsys.readouterr().err
    assert not (tmp_path / "escaped-run").exists() and not list(tmp_path.rglob("escaped-run"))


@pytest.mark.parametrize(
    "line, where",
    [('name = "/../../../x"', "field 'name'"), ('name = "../up"', "field 'name'"), ("", "its file name")],
)
def test_a_sweep_name_that_climbs_out_is_refused(tmp_path, line, where):
    path = tmp_path / ".." / tmp_path.name / "...toml" if not line else tmp_path / "s.toml"
    path.write_text(f'{line}\nproblems = ["three-axis-circle"]\nsolvers = ["exact"]\n')
    with pytest.raises(SweepFileError, match=rf"toml: {where}.* is not a safe name"):
        load_sweep(path)


def test_paths_from_names_stay_inside_their_folder(tmp_path):
    assert path_under(tmp_path, "run-1") == (tmp_path / "run-1").resolve()
    for parts in (("..", "x"), ("/etc",), ("a", "..", "..", "x"), ("",)):
        with pytest.raises(UnsafePathError, match="outside"):
            path_under(tmp_path, *parts)
    (tmp_path / "link").symlink_to(tmp_path.parent)
    with pytest.raises(UnsafePathError):
        path_under(tmp_path, "link", "escaped")


# --- 3. rows from a Dask scheduler are checked ------------------------------------------------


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


def test_the_scheduler_must_be_trusted_says_the_help_and_the_readme(capsys):
    with pytest.raises(SystemExit):
        main(["sweep", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert "it must be trusted" in help_text and "pickles" in help_text
    readme = " ".join((ROOT / "README.md").read_text().split())
    assert "**The scheduler must be trusted.**" in readme and "unpickling runs code" in readme


# --- 4. the closed loop checks the limits itself ----------------------------------------------


class DropsBounds(Backend):
    """Declares inequalities and reports solved, but solves without the bounds and rows."""

    name = "drops-bounds"
    capabilities = Capabilities(inequalities=True)

    def solve(self, qp, prepared=None):
        return create_backend("exact").solve(QPSnapshot(P=qp.P, q=qp.q, A=qp.A, b=qp.b))


def test_a_backend_that_ignores_bounds_fails_its_rollout():
    """point-to-point-limited starts on its acceleration limits: the bound-ignoring answer passes
    them at once (it was reported solved, success, with every step)."""
    problem = load_problem("point-to-point-limited", SHORT)
    run = rollout(problem, DropsBounds())
    assert run.status == FAILED and run.failed_step is not None and run.failed_step < problem.steps
    assert "breaks the joint limits (checked by the closed loop)" in run.reason
    assert f"step {run.failed_step}:" in run.reason and "(arm " in run.reason and ", joint " in run.reason
    assert " by " in run.reason and "tolerance 0.001" in run.reason
    honest = rollout(problem, create_backend("exact-structured"))
    assert honest.status == SOLVED, honest.reason


def _hostile_cli(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    """``qpbench ARGS`` in a subprocess that finds the hostile plugins (tests/fixtures/hostile_plugin)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        [str(ROOT / "tests" / "fixtures" / "hostile_plugin"), env.get("PYTHONPATH", "")]
    )
    return subprocess.run(
        [sys.executable, "-m", "qpbench.cli", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=600
    )


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_the_hostile_bound_ignoring_plugin_fails_its_run(tmp_path):
    """From the command line: exit 3, the rollout failed (not solved, not success) with the reason."""
    result = _hostile_cli(
        [
            "run",
            "point-to-point-limited",
            "--set",
            "time.duration=0.02",
            "--solvers",
            "hostile-drops-bounds,exact-structured",
            "--mode",
            "closed-loop",
            "--out",
            "out",
            "--quiet",
        ],
        tmp_path,
    )
    assert result.returncode == 3, result.stderr
    summary = pd.read_csv(tmp_path / "out" / "summary.csv").set_index("solver")
    row = summary.loc["hostile-drops-bounds"]
    assert row["status"] == "failed" and not row["success"] and "breaks the joint limits" in row["reason"]
    assert summary.loc["exact-structured", "status"] == "solved"


def test_torque_rows_are_checked_independently_of_the_backend():
    from qpbench.analysis.violations import LIMIT_TOLERANCE, limit_violation  # noqa: PLC0415

    problem = load_problem("pentagram-torque", SHORT)
    inst = instantiate(problem)
    qp = inst.builder.build(0.0, inst.q0, inst.qd0)[0]
    assert qp.G is not None
    x = create_backend("exact-structured").solve(qp).x
    assert limit_violation(inst.builder.limits, inst.q0, inst.qd0, x, qp) is None
    row = qp.n_ineq // 2
    h = np.array(qp.h)
    h[row] = float(np.asarray(qp.G[row] @ x).ravel()[0]) - 1.0  # the answer passes this row by 1 N m
    tight = dataclasses.replace(qp, h=h)
    pushed = x
    message = limit_violation(inst.builder.limits, inst.q0, inst.qd0, pushed, tight, tolerance=LIMIT_TOLERANCE)
    assert message is not None and message.startswith("step 0: torque row ") and "by 1 N m" in message, message


@pytest.mark.slow
def test_the_elbow_past_its_limit_on_pentagram_limited_fails_the_rollout():
    """The issue's case: the bound-ignoring elbow reaches 2.0065 rad against its 2.0 limit."""
    problem = load_problem("pentagram-limited")
    run = rollout(problem, DropsBounds())
    assert run.status == FAILED and "the position q[" in run.reason and "upper position limit 2 rad" in run.reason


# --- 5 and 6. conformance: one list of checks, tolerances refused, duals checked -------------


def test_the_command_and_the_pytest_plugin_run_the_same_twelve_checks(tmp_path):
    names = [check.name for check in standard_checks()]
    assert len(names) == len(set(names)) == 12
    assert sum(name.startswith("bounds respected, ") for name in names) == 3
    collected = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "--collect-only",
            "-q",
            "-p",
            "no:cacheprovider",
            "--qpbench-backend",
            "exact",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
    )
    ids = [line.split("[exact-", 1)[1].rstrip("]") for line in collected.stdout.splitlines() if "[exact-" in line]
    assert ids == names, collected.stdout + collected.stderr


class IgnoresBounds(Backend):
    """Exact on the equality-only QP, bounds dropped: passed the 9 checks of the command."""

    name = "ignores-bounds"
    capabilities = Capabilities(inequalities=True)

    def solve(self, qp, prepared=None):
        return create_backend("exact-lu").solve(QPSnapshot(P=qp.P, q=qp.q, A=qp.A, b=qp.b))


def test_conformance_fails_a_backend_that_ignores_bounds():
    outcomes = run_conformance(IgnoresBounds, steps=30, problems=(), bounded=("point-to-point-limited",))
    status = {o.check: o for o in outcomes}
    bounds = status["bounds respected, point-to-point-limited"]
    assert bounds.status == "FAILED" and "bound" in bounds.detail, bounds.line()


@pytest.mark.parametrize("tolerance", ["nan", "-1", "0", "inf", "-inf"])
def test_a_tolerance_that_passes_anything_is_refused(tolerance, capsys):
    assert main(["conformance", "exact", f"--tolerance={tolerance}"]) == 2
    err = capsys.readouterr().err
    assert "--tolerance must be a positive finite number" in err and "Traceback" not in err
    with pytest.raises(ValueError, match="positive finite"):
        Tolerances(primal=float(tolerance))


class Answers(Backend):
    """The exact answer, changed by ``change(solution)``."""

    name = "answers"

    def __init__(self, change=None, **settings):
        super().__init__(**settings)
        self.change = change

    def solve(self, qp, prepared=None):
        sol = create_backend("exact-lu").solve(qp)
        return self.change(sol) if self.change else sol


def _nan_duals(sol):
    sol.y_eq = np.full_like(sol.y_eq, np.nan)
    return sol


def _half(sol):
    sol.x = sol.x.astype(np.float16)
    return sol


@pytest.mark.parametrize("change, why", [(_nan_duals, "y_eq has"), (_half, "dtype float16")])
def test_conformance_fails_nan_duals_and_half_precision(change, why):
    outcomes = run_conformance(lambda: Answers(change), steps=30, problems=("three-axis-circle",), bounded=())
    along = {o.check: o for o in outcomes}["along the sequence, three-axis-circle"]
    assert along.status == "FAILED" and why in along.detail, along.line()
    assert {o.check: o for o in run_conformance(Answers, steps=30, problems=("three-axis-circle",), bounded=())}[
        "along the sequence, three-axis-circle"
    ].status == "passed"


# --- 7. every field of a Solution is checked ---------------------------------------------------


@pytest.mark.parametrize(
    "field, value, expected",
    [
        ("y_eq", lambda n: np.full(n, np.nan), "y_eq has"),
        ("y_eq", lambda n: np.zeros(n, dtype=complex), "y_eq has dtype complex128"),
        ("y_eq", lambda n: np.array([object()] * n, dtype=object), "y_eq has dtype object"),
        ("y_eq", lambda n: np.array(["1.0"] * n), "y_eq has dtype <U3"),
        ("y_eq", lambda n: np.zeros(n, dtype=np.float16), "y_eq has dtype float16"),
        ("y_eq", lambda n: np.zeros((n, 1)), "y_eq has shape"),
        ("x", lambda n: np.zeros(n, dtype=np.float16), "the primal has dtype float16"),
        ("x", lambda n: np.zeros(n, dtype=np.int64), "the primal has dtype int64"),
        ("x", lambda n: np.zeros(n, dtype=bool), "the primal has dtype bool"),
    ],
)
def test_every_field_of_an_answer_is_checked(qp, field, value, expected):
    def change(sol):
        size = qp.n_eq if field == "y_eq" else qp.n
        setattr(sol, field, value(size))
        return sol

    sol = guarded_solve(Answers(change), qp)
    assert sol.status == FAILED and expected in sol.reason, sol.reason


def test_open_loop_does_not_rank_nan_or_complex_duals_first(problem):
    """NaN or complex y_eq were solved steps (complex ranked first); object dtype killed the run."""

    def complex_duals(sol):
        sol.y_eq = sol.y_eq.astype(complex)
        return sol

    def object_duals(sol):
        sol.y_eq = sol.y_eq.astype(object)
        return sol

    entries = [EXACT]
    runs = open_loop(problem, entries)
    for change in (_nan_duals, complex_duals, object_duals):
        from qpbench.engine.replay import replay  # noqa: PLC0415

        result = replay(Answers(change), reference_sequence(problem))
        assert set(result.status) == {FAILED}, result.reasons[0]
    assert runs[0].result.status[0] == SOLVED


# --- 8. cache entries are checked before they are believed ------------------------------------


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
def test_a_damaged_cache_entry_is_rebuilt_with_a_warning(tmp_path, problem, damage):
    truth = reference_sequence(problem, None, tmp_path)
    (path,) = (tmp_path / "sequences").glob("*.npz")
    _entry_damage(path, damage)
    with pytest.warns(UserWarning, match="damaged reference-sequence cache entry, rebuilt"):
        rebuilt = reference_sequence(problem, None, tmp_path)
    assert np.array_equal(rebuilt.x, truth.x) and np.array_equal(rebuilt.y, truth.y) and len(rebuilt) == len(truth)
    assert not (tmp_path / "code-ran").exists()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the entry was rewritten: read back without a warning
        again = reference_sequence(problem, None, tmp_path)
    assert np.array_equal(again.x, truth.x)


# --- and: a backend's os.chdir does not move the output ----------------------------------------


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_a_backend_that_changes_directory_does_not_move_the_output(tmp_path):
    """``hostile-chdir`` (tests/fixtures/hostile_plugin) calls ``os.chdir`` in its solve at step 3; the
    relative ``--out`` and ``--cache`` were resolved afterwards, in the other folder."""
    args = ["run", "three-axis-circle", "--set", "time.duration=0.02", "--solvers", "hostile-chdir,exact"]
    result = _hostile_cli([*args, "--out", "out", "--cache", "cache", "--quiet"], tmp_path)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "out" / "report.md").is_file() and (tmp_path / "out" / "summary.csv").is_file()
    assert list((tmp_path / "cache" / "sequences").glob("*.npz"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cache", "out"]  # no staging or checkpoint left
