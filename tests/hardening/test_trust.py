"""Results you can trust: hostile backends cannot change what another backend sees, crash or hang
the run; output directories are consistent units; finished work survives Ctrl-C; exit codes and
rankings tell the truth.

The hostile backends are plugins (``tests/fixtures/hostile_plugin``, on ``PYTHONPATH`` for the command-line
tests) or small classes here for the in-process ones.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from qpbench.backends import FAILED, SOLVED, Backend, Solution, create_backend, guarded_solve
from qpbench.cli import main
from qpbench.core.budget import TimeBudget
from qpbench.engine.harness import closed_loop, open_loop
from qpbench.engine.replay import reference_sequence, replay
from qpbench.engine.simulate import rollout
from qpbench.engine.solver_config import SolverEntry
from qpbench.model.instance import instantiate
from qpbench.report.run import open_loop_table
from qpbench.spec.problem import load_problem

HOSTILE = Path(__file__).resolve().parents[1] / "fixtures" / "hostile_plugin"
SHORT = ["--set", "time.duration=0.05", "--set", "metrics.transient=0"]


@pytest.fixture(scope="module")
def problem():
    return load_problem("three-axis-circle", ["time.duration=0.05", "metrics.transient=0"])


@pytest.fixture(scope="module")
def qp(problem):
    inst = instantiate(problem)
    return inst.builder.build(0.0, inst.q0, inst.qd0)[0]


def cli(args, cwd, timeout=240):
    """``qpbench ARGS`` in a subprocess that finds the hostile plugins."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(HOSTILE), env.get("PYTHONPATH", "")])
    return subprocess.run(
        [sys.executable, "-m", "qpbench.cli", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout
    )


# --- the guard around a solve: every return shape, every exception ---------------------------


class Returns(Backend):
    name = "returns"
    DEFAULTS = {}

    def __init__(self, value):
        super().__init__()
        self.value = value

    def solve(self, qp, prepared=None):
        value = self.value(qp) if callable(self.value) else self.value
        return value


class Raises(Backend):
    name = "raises"

    def __init__(self, exc):
        super().__init__()
        self.exc = exc

    def solve(self, qp, prepared=None):
        raise self.exc


@pytest.mark.parametrize(
    "value, expected",
    [
        (None, "returned None"),
        ((1, 2), "returned a tuple, not a qpbench Solution"),
        ("x", "returned a str"),
        (lambda qp: Solution(list(range(qp.n + 1))), "the primal has shape"),
        (lambda qp: Solution("abc"), "the primal is a str, not an array of numbers"),
        (lambda qp: Solution(object()), "not an array of numbers"),
        (lambda qp: Solution(np.zeros(qp.n, dtype=complex)), "not a real number type"),
        (lambda qp: Solution(np.zeros(qp.n), status="great"), "unknown status 'great'"),
        (lambda qp: Solution(np.zeros(qp.n), iterations=2.5), "iteration count 2.5"),
        (lambda qp: Solution(np.zeros(qp.n), y_eq=np.zeros(qp.n_eq + 1)), "y_eq has shape"),
    ],
)
def test_every_return_shape_is_a_recorded_failure(qp, value, expected):
    sol = guarded_solve(Returns(value), qp)
    assert sol.status == FAILED and expected in sol.reason, sol.reason


def test_a_list_primal_is_taken_as_a_vector(qp):
    exact = create_backend("exact").solve(qp)
    sol = guarded_solve(Returns(lambda q: Solution(exact.x.tolist())), qp)
    assert sol.status == SOLVED and isinstance(sol.x, np.ndarray) and sol.x.dtype == np.float64


@pytest.mark.parametrize("exc", [SystemExit(3), GeneratorExit(), MemoryError("out"), ValueError("bad")])
def test_any_exception_is_a_failed_step(qp, exc):
    sol = guarded_solve(Raises(exc), qp)
    assert sol.status == FAILED and type(exc).__name__ in sol.reason


def test_ctrl_c_is_not_swallowed(qp):
    with pytest.raises(KeyboardInterrupt):
        guarded_solve(Raises(KeyboardInterrupt()), qp)


def test_systemexit_fails_the_rollout_not_the_run(problem):
    run = rollout(problem, Raises(SystemExit(4)))
    assert run.status == FAILED and run.failed_step == 0 and "SystemExit" in run.reason


# --- no backend can change what another sees -------------------------------------------------


class ScalesP(Backend):
    """Scales P in place as numpy allows it: the snapshot is read-only, so numpy refuses."""

    name = "scales-p"

    def solve(self, qp, prepared=None):
        qp.P *= 2.0
        return create_backend("exact").solve(qp)


class UnfreezesQ(Backend):
    """Makes q and b writable again and changes them (the case that used to rank first)."""

    name = "unfreezes-q"

    def solve(self, qp, prepared=None):
        for array in (qp.q, qp.b):
            array.flags.writeable = True
            array *= 1.5
        return create_backend("exact").solve(qp)


class NativeWrite(Backend):
    """Writes into P's memory with ctypes, around the read-only flag (as native code can)."""

    name = "native-write"

    def solve(self, qp, prepared=None):
        import ctypes

        doubled = np.ascontiguousarray(qp.P) * 2.0
        ctypes.memmove(qp.P.ctypes.data, doubled.ctypes.data, doubled.nbytes)
        return create_backend("exact").solve(qp)


def test_snapshots_are_read_only(qp):
    for array in qp.arrays():
        assert not array.flags.writeable
    sol = guarded_solve(ScalesP(), qp)
    assert sol.status == FAILED and "read-only" in sol.reason
    assert qp.tampered() is None


def test_unfreezing_a_snapshot_fails_the_step(problem):
    inst = instantiate(problem)
    snapshot = inst.builder.build(0.0, inst.q0, inst.qd0)[0]
    sol = guarded_solve(UnfreezesQ(), snapshot)
    assert sol.status == FAILED and "writable again" in sol.reason


@pytest.mark.parametrize("hostile", [UnfreezesQ, NativeWrite, ScalesP])
def test_open_loop_backends_see_the_same_qps(problem, hostile):
    """A hostile backend first: exact after it is as exact as alone, the hostile one's steps fail
    with the reason, and it does not rank first."""
    sequence = reference_sequence(problem)
    alone = replay(create_backend("exact"), sequence, keep_solutions=False)

    class Hostile(hostile):
        pass

    entries = [SolverEntry("hostile", "exact"), SolverEntry("exact", "exact")]
    import qpbench.engine.harness as harness

    real_create = SolverEntry.create

    def create(entry, **run):
        return Hostile(label=entry.label, **run) if entry.label == "hostile" else real_create(entry, **run)

    try:
        SolverEntry.create = create
        runs = harness.open_loop(problem, entries, sequence=sequence)
    finally:
        SolverEntry.create = real_create
    bad, good = runs[0].result, runs[1].result
    assert all(s == FAILED for s in bad.status)
    assert all(s == SOLVED for s in good.status)
    np.testing.assert_array_equal(good.primal_error, alone.primal_error)
    assert np.nanmax(good.primal_error_rel) < 1e-9
    table = open_loop_table(problem, runs)
    assert table.set_index("solver").loc["exact", "rank_accuracy"] == 1


def test_closed_loop_backends_start_from_the_same_data(problem):
    """A backend that writes into the shared P natively fails its rollout; the next one is as
    it is alone."""
    alone = rollout(problem, create_backend("exact"))
    entries = [SolverEntry("native-write", "exact"), SolverEntry("exact", "exact")]
    real_create = SolverEntry.create

    def create(entry, **run):
        return NativeWrite(**run) if entry.label == "native-write" else real_create(entry, **run)

    try:
        SolverEntry.create = create
        runs = closed_loop(problem, entries)
    finally:
        SolverEntry.create = real_create
    assert runs[0].status == FAILED and "shared by every step" in runs[0].reason
    assert runs[1].completed
    np.testing.assert_array_equal(runs[1].q, alone.q)


# --- rankings count failures -----------------------------------------------------------------


def test_a_mostly_failing_solver_does_not_rank_first(problem):
    class MostlyFails(Backend):
        name = "mostly-fails"

        def solve(self, qp, prepared=None):
            if qp.step % 17:
                return Solution(None, FAILED, reason="gave up")
            return create_backend("exact-lu").solve(qp)

    real_create = SolverEntry.create
    entries = [SolverEntry("mostly-fails", "exact"), SolverEntry("exact", "exact")]
    try:
        SolverEntry.create = lambda e, **run: (
            MostlyFails(label=e.label, **run) if e.label == "mostly-fails" else real_create(e, **run)
        )
        runs = open_loop(problem, entries)
    finally:
        SolverEntry.create = real_create
    table = open_loop_table(problem, runs).set_index("solver")
    assert table.loc["mostly-fails", "success_rate"] < 0.1
    assert table.loc["exact", "rank_accuracy"] == 1 and table.loc["mostly-fails", "rank_accuracy"] == 2
    assert table.loc["exact", "rank_runtime"] == 1
    assert "gave up" in table.loc["mostly-fails", "failure_reason"]


# --- time budgets ----------------------------------------------------------------------------


class Sleeper(Backend):
    name = "sleeper"

    def solve(self, qp, prepared=None):
        if qp.step == 2:
            time.sleep(3600)
        return create_backend("exact").solve(qp)


def test_a_sleeping_solver_is_interrupted_at_its_step_budget(problem):
    start = time.perf_counter()
    run = rollout(problem, Sleeper(budget=TimeBudget(step=0.5, run=None)))
    assert time.perf_counter() - start < 60
    assert run.status == FAILED and run.failed_step == 2
    assert "per-step time budget of 0.5 s" in run.reason and "interrupted" in run.reason


def test_the_run_budget_stops_a_replay_and_records_the_rest(problem):
    class Slow(Backend):
        name = "slow"

        def solve(self, qp, prepared=None):
            time.sleep(0.05)
            return create_backend("exact").solve(qp)

    sequence = reference_sequence(problem)
    result = replay(Slow(budget=TimeBudget(step=None, run=0.5)), sequence, keep_solutions=False)
    assert result.status[0] == SOLVED and result.status[-1] == FAILED
    assert "run passed its time budget of 0.5 s" in result.reasons[-1]


def test_budgets_are_validated():
    with pytest.raises(ValueError, match="positive"):
        TimeBudget(step=0)
    assert main(["run", "three-axis-circle", "--step-budget", "-1", "--out", "/tmp/never", "--quiet"]) == 2


# --- process isolation (command line, plugins) -----------------------------------------------


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_isolation_turns_a_native_abort_into_a_failed_rollout(tmp_path):
    out = tmp_path / "out"
    result = cli(
        [
            "run",
            "three-axis-circle",
            *SHORT,
            "--solvers",
            "hostile-abort,exact",
            "--isolate",
            "--mode",
            "both",
            "--out",
            str(out),
            "--quiet",
            "--no-cache",
        ],
        tmp_path,
    )
    assert result.returncode == 3, result.stderr
    summary = pd.read_csv(out / "summary.csv").set_index("solver")
    assert summary.loc["hostile-abort", "status"] == "failed"
    assert "SIGABRT" in summary.loc["hostile-abort", "reason"]
    assert summary.loc["exact", "status"] == "solved"
    table = pd.read_csv(out / "open_loop.csv").set_index("solver")
    assert table.loc["hostile-abort", "success_rate"] == 0 and table.loc["exact", "success_rate"] == 1
    meta = json.loads((out / "run.json").read_text())
    assert meta["guard"]["isolate"] is True


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_isolation_kills_a_native_hang_at_the_step_budget(tmp_path):
    out = tmp_path / "out"
    start = time.perf_counter()
    result = cli(
        [
            "run",
            "three-axis-circle",
            *SHORT,
            "--solvers",
            "hostile-native-hang,exact",
            "--isolate",
            "--step-budget",
            "2",
            "--mode",
            "closed-loop",
            "--out",
            str(out),
            "--quiet",
        ],
        tmp_path,
    )
    assert time.perf_counter() - start < 200
    assert result.returncode == 3, result.stderr
    summary = pd.read_csv(out / "summary.csv").set_index("solver")
    assert "no progress for 2 s" in summary.loc["hostile-native-hang", "reason"]
    assert summary.loc["exact", "status"] == "solved"


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_in_process_sys_exit_and_python_hang_are_failed_rollouts(tmp_path):
    out = tmp_path / "out"
    result = cli(
        [
            "run",
            "three-axis-circle",
            *SHORT,
            "--solvers",
            "hostile-exit,hostile-sleep,exact",
            "--step-budget",
            "1",
            "--mode",
            "closed-loop",
            "--out",
            str(out),
            "--quiet",
        ],
        tmp_path,
    )
    assert result.returncode == 3, result.stderr
    summary = pd.read_csv(out / "summary.csv").set_index("solver")
    assert "SystemExit" in summary.loc["hostile-exit", "reason"]
    assert "per-step time budget of 1 s" in summary.loc["hostile-sleep", "reason"]
    assert summary.loc["exact", "status"] == "solved"


# --- output directories ----------------------------------------------------------------------


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_out_of_another_problem_is_refused_and_force_leaves_no_stale_file(tmp_path):
    out = tmp_path / "out"
    assert (
        main(["run", "three-axis-circle", "--solvers", "exact", *SHORT, "--out", str(out), "--quiet", "--no-cache"])
        == 0
    )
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
                "run",
                "three-axis-circle",
                "--solvers",
                "exact",
                *SHORT,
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
    assert main(["run", "three-axis-circle", "--solvers", "exact", *SHORT, "--out", str(out), "--quiet"]) == 2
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
            "run",
            "three-axis-circle",
            "--solvers",
            "exact",
            *SHORT,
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
def test_a_failed_write_keeps_the_previous_output(tmp_path, monkeypatch):
    out = tmp_path / "out"
    assert (
        main(
            [
                "run",
                "three-axis-circle",
                "--solvers",
                "exact",
                *SHORT,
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
    with pytest.raises(OSError):
        main(
            [
                "run",
                "three-axis-circle",
                "--solvers",
                "exact",
                *SHORT,
                "--mode",
                "closed-loop",
                "--out",
                str(out),
                "--quiet",
            ]
        )
    assert (out / "run.json").read_text() == before
    assert not [p for p in tmp_path.iterdir() if ".staging-" in p.name]


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_report_refuses_a_file_of_another_run(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    assert (
        main(
            [
                "run",
                "three-axis-circle",
                "--solvers",
                "exact",
                *SHORT,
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


# --- exit codes and the open loop's reference ------------------------------------------------


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_open_loop_failures_give_exit_3(tmp_path):
    result = cli(
        [
            "run",
            "three-axis-circle",
            *SHORT,
            "--solvers",
            "exact,hostile-mostly-fails",
            "--mode",
            "open-loop",
            "--out",
            str(tmp_path / "out"),
            "--quiet",
            "--no-cache",
        ],
        tmp_path,
    )
    assert result.returncode == 3, result.stderr
    report = (tmp_path / "out" / "report.md").read_text()
    assert "### Open-loop failures" in report and "gave up" in report


def test_a_diverging_reference_keeps_the_closed_loop(tmp_path):
    out = tmp_path / "out"
    code = main(
        [
            "run",
            "three-axis-circle",
            "--solvers",
            "exact",
            *SHORT,
            "--set",
            "simulation.divergence_error=1e-12",
            "--out",
            str(out),
            "--quiet",
            "--no-cache",
        ]
    )
    assert code == 3
    summary = pd.read_csv(out / "summary.csv")
    assert summary.loc[0, "status"] == "diverged"
    assert not (out / "open_loop.csv").exists()
    assert "no open loop" in (out / "report.md").read_text()


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_robustness_failures_give_exit_3(tmp_path):
    result = cli(
        [
            "robustness",
            "three-axis-circle",
            *SHORT,
            "--solvers",
            "exact,hostile-exit",
            "--models",
            "constant",
            "--channels",
            "acceleration",
            "--amplitudes",
            "0.1",
            "--out",
            str(tmp_path / "r"),
            "--quiet",
        ],
        tmp_path,
    )
    assert result.returncode == 3, result.stderr
    assert "hostile-exit" in result.stderr and "SystemExit" in result.stderr


# --- Ctrl-C keeps finished work, and the run resumes ----------------------------------------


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


class NativeWriteQ(Backend):
    """Scales q and b through ctypes, around the read-only flags, then solves the changed QP
    (its tracking looked better than exact's when the closed loop did not check per step)."""

    name = "native-write-q"

    def solve(self, qp, prepared=None):
        import ctypes

        for array in (qp.q, qp.b):
            scaled = np.ascontiguousarray(array) * 1.5
            ctypes.memmove(array.ctypes.data, scaled.ctypes.data, scaled.nbytes)
        return create_backend("exact").solve(qp)


def test_closed_loop_finds_a_native_write_into_the_step_qp(problem):
    run = rollout(problem, NativeWriteQ())
    assert run.status == FAILED and run.failed_step == 0
    assert "changed the QP it was given in place" in run.reason


def test_a_plugin_constructor_that_raises_is_a_clear_error(tmp_path, capsys):
    import qpbench.backends as backends

    class Refuses(Backend):
        name = "refuses"

        def __init__(self, **settings):
            raise RuntimeError("constructor refuses")

        def solve(self, qp, prepared=None):
            return None

    real = backends.backend_class
    try:
        backends.backend_class = lambda name: Refuses if name == "refuses" else real(name)
        code = main(
            [
                "run",
                "three-axis-circle",
                *SHORT,
                "--solvers",
                "exact,refuses",
                "--mode",
                "closed-loop",
                "--out",
                str(tmp_path / "out"),
                "--quiet",
            ]
        )
    finally:
        backends.backend_class = real
    assert code == 2
    err = capsys.readouterr().err
    assert "backend 'refuses'" in err and "constructor raised RuntimeError: constructor refuses" in err


def test_list_names_a_backend_that_does_not_load(tmp_path):
    broken = tmp_path / "broken"
    dist = broken / "qpbench_broken-0.1.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: qpbench-broken\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[qpbench.backends]\nbroken-one = qpbench_no_such_module:Nothing\n")
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(broken), env.get("PYTHONPATH", "")])
    result = subprocess.run(
        [sys.executable, "-m", "qpbench.cli", "list"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    line = next(line for line in result.stdout.splitlines() if "broken-one" in line)
    assert "does not load" in line and "qpbench-broken" in line
    assert "1 backend(s) do not load" in result.stderr
    assert "exact " in result.stdout  # the others are still listed


def test_the_graph_the_agents_see_is_read_only(qp):
    """The distributed backends read W and v from the snapshot (structure.local), shared by every
    step and every backend: they are read-only like the QP's own arrays."""
    local = qp.structure.local
    for array in (local.adjacency, local.pinning):
        assert not array.flags.writeable
        with pytest.raises(ValueError, match="read-only"):
            array[0] = 5.0
