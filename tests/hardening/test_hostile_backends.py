"""Hostile backends: failures and wild answers are recorded, budgets interrupt, isolation contains
aborts, exits and forks, and no backend can change what another one sees (tampering)."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import mujoco
import numpy as np
import pandas as pd
import pytest
from hostile_support import BRIEF, EXACT, EXACT_RUN, HOSTILE, ROOT, SHORT, Answers, cli, nan_duals

import qpbench
from qpbench.analysis.violations import limit_violation
from qpbench.backends import (
    DIVERGED,
    FAILED,
    SOLVED,
    Backend,
    Capabilities,
    Solution,
    backend_version,
    base,
    create_backend,
    guarded_solve,
)
from qpbench.cli import main
from qpbench.core.budget import TimeBudget
from qpbench.core.qp import QPSnapshot
from qpbench.engine.harness import closed_loop, open_loop
from qpbench.engine.replay import reference_sequence, replay
from qpbench.engine.simulate import rollout
from qpbench.engine.solver_config import SolverEntry
from qpbench.model.instance import instantiate
from qpbench.report.run import open_loop_table, write_run
from qpbench.spec.problem import load_problem


class Raising(Backend):
    name = "raising"

    def solve(self, qp):
        if qp.step == 7:
            raise RuntimeError("factorisation blew up")
        return create_backend("exact").solve(qp)


class NaNAfter(Backend):
    name = "nan-after"

    def solve(self, qp):
        x = create_backend("exact").solve(qp).x
        if qp.step >= 12:
            x = x.copy()
            x[3] = np.nan
        return Solution(x)


class ReturnsNone(Backend):
    name = "returns-none"
    capabilities = Capabilities()

    def solve(self, qp):
        return None


class Wild(Backend):
    """Returns a finite but huge acceleration: the arms fly away and the rollout must stop."""

    name = "wild"

    def solve(self, qp):
        return Solution(np.full(qp.n, 1e4))


@pytest.fixture(scope="module")
def short_problem():
    return load_problem("three-axis-circle", ["time.duration=0.1", "metrics.transient=0"])


def test_raising_backend_is_recorded_as_failed(short_problem):
    run = rollout(short_problem, Raising())
    assert run.status == FAILED and run.failed_step == 7
    assert "RuntimeError: factorisation blew up" in run.reason
    assert len(run.t) == 8 and np.isnan(run.qdd[7]).all() and np.isfinite(run.qdd[:7]).all()


def test_nan_is_recorded_as_diverged(short_problem):
    run = rollout(short_problem, NaNAfter())
    assert run.status == DIVERGED and run.failed_step == 12
    assert "NaN or inf" in run.reason


def test_none_is_a_failure(short_problem):
    sol = guarded_solve(ReturnsNone(), instantiate(short_problem).builder.build(0.0, *[np.zeros(12)] * 2)[0])
    assert sol.status == FAILED and "returned None" in sol.reason


def test_runaway_state_is_recorded_as_diverged(short_problem):
    run = rollout(short_problem, Wild())
    assert run.status == DIVERGED and "divergence_velocity" in run.reason
    assert run.failed_step is not None and run.failed_step < short_problem.steps


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_report_keeps_every_solver_when_one_fails(short_problem, tmp_path):
    runs = [rollout(short_problem, Raising()), rollout(short_problem, create_backend("exact"))]
    summary = write_run(tmp_path, short_problem, runs, {"raising": {}, "exact": {}}, threads=1)
    assert summary["status"].tolist() == ["failed", "solved"]
    on_disk = pd.read_csv(tmp_path / "summary.csv")
    assert on_disk.loc[0, "failed_step"] == 7 and "factorisation blew up" in on_disk.loc[0, "reason"]
    assert np.isnan(on_disk.loc[0, "joint_drift_max"]) and on_disk.loc[1, "joint_drift_max"] >= 0
    report = (tmp_path / "report.md").read_text()
    assert "## Failures" in report and "raising: failed at step 7" in report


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
            *EXACT_RUN,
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


def test_the_graph_the_agents_see_is_read_only(qp):
    """The distributed backends read W and v from the snapshot (structure.local), shared by every
    step and every backend: they are read-only like the QP's own arrays."""
    local = qp.structure.local
    for array in (local.adjacency, local.pinning):
        assert not array.flags.writeable
        with pytest.raises(ValueError, match="read-only"):
            array[0] = 5.0


@pytest.fixture(scope="module")
def brief_qp(brief_problem):
    inst = instantiate(brief_problem)
    return inst.builder.build(0.0, inst.q0, inst.qd0)[0]


class DropsBounds(Backend):
    """Declares inequalities and reports solved, but solves without the bounds and rows."""

    name = "drops-bounds"
    capabilities = Capabilities(inequalities=True)

    def solve(self, qp, prepared=None):
        return create_backend("exact").solve(QPSnapshot(P=qp.P, q=qp.q, A=qp.A, b=qp.b))


def test_a_backend_that_ignores_bounds_fails_its_rollout():
    """point-to-point-limited starts on its acceleration limits: the bound-ignoring answer passes
    them at once (it was reported solved, success, with every step)."""
    problem = load_problem("point-to-point-limited", BRIEF)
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

    problem = load_problem("pentagram-torque", BRIEF)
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
def test_every_field_of_an_answer_is_checked(brief_qp, field, value, expected):
    def change(sol):
        size = brief_qp.n_eq if field == "y_eq" else brief_qp.n
        setattr(sol, field, value(size))
        return sol

    sol = guarded_solve(Answers(change), brief_qp)
    assert sol.status == FAILED and expected in sol.reason, sol.reason


def test_open_loop_does_not_rank_nan_or_complex_duals_first(brief_problem):
    """NaN or complex y_eq were solved steps (complex ranked first); object dtype killed the run."""

    def complex_duals(sol):
        sol.y_eq = sol.y_eq.astype(complex)
        return sol

    def object_duals(sol):
        sol.y_eq = sol.y_eq.astype(object)
        return sol

    entries = [EXACT]
    runs = open_loop(brief_problem, entries)
    for change in (nan_duals, complex_duals, object_duals):
        from qpbench.engine.replay import replay  # noqa: PLC0415

        result = replay(Answers(change), reference_sequence(brief_problem))
        assert set(result.status) == {FAILED}, result.reasons[0]
    assert runs[0].result.status[0] == SOLVED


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


class SlowSetup(Backend):
    """Solves exactly, after a setup that sleeps for an hour."""

    name = "slow-setup"

    def __init__(self, **settings):
        super().__init__(**settings)
        self.exact = create_backend("exact")

    def setup(self, dims, qp=None):
        time.sleep(3600)

    def solve(self, qp, prepared=None):
        return self.exact.solve(qp, self.exact.prepare(qp))


def test_a_setup_past_the_run_budget_is_interrupted(short):
    run = rollout(short, SlowSetup(budget=TimeBudget(None, 1.0)))
    assert run.status == FAILED and run.failed_step == 0
    assert "setup failed: the setup was interrupted: the run passed its time budget of 1 s" in run.reason
    result = replay(SlowSetup(budget=TimeBudget(None, 1.0)), reference_sequence(short, 2))
    assert result.status == [FAILED] * 3 and "the setup was interrupted" in result.reasons[0]


def test_the_mujoco_plant_step_is_held_to_the_step_budget(monkeypatch):
    problem = load_problem("three-axis-circle", ["time.duration=0.01", 'simulation.plant="mujoco"'])
    calls = []
    step = mujoco.mj_step

    def hangs_on_the_third_call(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            time.sleep(3600)
        return step(*args, **kwargs)

    monkeypatch.setattr(mujoco, "mj_step", hangs_on_the_third_call)
    run = rollout(problem, create_backend("exact", budget=TimeBudget(1.0, None)))
    assert run.status == FAILED and run.failed_step == 2
    assert "the plant step took" in run.reason and "per-step time budget of 1 s" in run.reason


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_a_thread_left_by_a_backend_does_not_keep_qpbench_alive(tmp_path):
    out = tmp_path / "out"
    args = ["run", "three-axis-circle", *SHORT, "--solvers", "hostile-thread,exact", "--mode", "closed-loop"]
    result = cli([*args, "--out", str(out), "--quiet", "--no-cache"], tmp_path, timeout=400)
    assert result.returncode == 0, result.stderr
    assert "non-daemon thread(s) left running" in result.stderr and "'hostile-pool'" in result.stderr
    summary = pd.read_csv(out / "summary.csv").set_index("solver")
    assert summary.loc["hostile-thread", "status"] == "solved"
    assert (out / "report.md").is_file()


@pytest.mark.slow
def test_os_exit_in_a_solve_is_a_failed_rollout_under_isolation(tmp_path):
    out = tmp_path / "out"
    args = ["run", "three-axis-circle", *SHORT, "--solvers", "hostile-os-exit,exact", "--mode", "closed-loop"]
    result = cli([*args, "--isolate", "--out", str(out), "--quiet", "--no-cache"], tmp_path)
    assert result.returncode == 3, result.stderr
    summary = pd.read_csv(out / "summary.csv").set_index("solver")
    assert summary.loc["hostile-os-exit", "status"] == "failed"
    assert "exited with status 0 without a result after step 2" in summary.loc["hostile-os-exit", "reason"]
    assert summary.loc["exact", "status"] == "solved"


@pytest.mark.slow
def test_os_exit_without_isolation_leaves_no_half_written_output(tmp_path):
    """What the README documents: in-process, nothing can record an ``os._exit``; the run ends
    with the backend's status and ``--out`` is left as it was (here: absent)."""
    out = tmp_path / "out"
    args = ["run", "three-axis-circle", *SHORT, "--solvers", "hostile-os-exit", "--mode", "closed-loop"]
    result = cli([*args, "--out", str(out), "--quiet", "--no-cache"], tmp_path)
    assert result.returncode == 0
    assert not out.exists()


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


#: The subprocess runs' closed loop: 0.02 s of it, no transient, no checkpoint cache.
CLOSED_SHORT = [
    "--set",
    "time.duration=0.02",
    "--set",
    "metrics.transient=0",
    "--mode",
    "closed-loop",
    "--quiet",
    "--no-cache",
]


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
        ["run", "three-axis-circle", "--solvers", "exact,hostile-fork", "--out", str(out), *isolate] + CLOSED_SHORT,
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
        ["run", "three-axis-circle", "--solvers", "exact,hostile-version", "--out", str(out)] + CLOSED_SHORT,
        tmp_path,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    run = json.loads((out / "run.json").read_text())
    assert run["solvers"]["hostile-version"]["version"] == "unknown (version() raised RuntimeError: no metadata)"


def test_a_snapshot_made_of_lists_is_a_malformed_qp_not_a_traceback():
    """``QPSnapshot(P=[[1.0]], q=[0.0, 1.0])`` solved through the guard: ``AttributeError: 'list'
    object has no attribute 'ndim'`` from the snapshot's own check; a failed step naming the
    field."""
    sol = guarded_solve(create_backend("exact"), qpbench.QPSnapshot(P=[[1.0]], q=[0.0, 1.0]))
    assert sol.status == FAILED
    assert sol.reason == "malformed QP at step 0: P is a list, not a numpy array or a scipy sparse matrix"


# Every call into a backend under the guard (issue 33): version(), setup()


class SetupWritesQ(Backend):
    """Shifts the first QP's q by 5 through ctypes in its setup, around the read-only flags (as native
    code can), then solves exactly: step 0 would be solved on the tampered QP."""

    name = "setup-writes-q"

    def setup(self, dims, qp=None):
        import ctypes

        if qp is not None:
            scaled = np.ascontiguousarray(qp.q) + 5.0
            ctypes.memmove(qp.q.ctypes.data, scaled.ctypes.data, scaled.nbytes)

    def solve(self, qp, prepared=None):
        return create_backend("exact").solve(qp)


def test_a_setup_that_writes_into_the_first_qp_natively_fails_the_rollout(problem):
    run = rollout(problem, SetupWritesQ())
    assert run.status == FAILED and run.failed_step == 0
    assert "changed the QP it was shown" in run.reason
    honest = rollout(problem, create_backend("exact"))  # the builder's QPs are intact for the next backend
    assert honest.status == SOLVED


def test_a_setup_that_writes_natively_fails_its_replay(problem):
    result = replay(SetupWritesQ(), reference_sequence(problem))
    assert result.solutions[0].status == FAILED and "changed the QP it was shown" in result.solutions[0].reason


class HangingVersion(Backend):
    name = "hanging-version"

    def solve(self, qp, prepared=None):
        return create_backend("exact").solve(qp)

    def version(self):
        time.sleep(3600)
        return "never"


class ExitingVersion(HangingVersion):
    def version(self):
        raise SystemExit(3)


def test_a_version_that_never_returns_is_recorded_as_unknown_after_its_limit():
    start = time.perf_counter()
    assert backend_version(HangingVersion(), seconds=0.2) == "unknown (version() did not return within 0.2 s)"
    assert time.perf_counter() - start < 60  # (not the hour the backend asks for)
    assert backend_version(ExitingVersion(), seconds=5).startswith("unknown (version() raised SystemExit")


def test_a_run_whose_backend_version_hangs_writes_its_output(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(base, "VERSION_SECONDS", 0.5)
    monkeypatch.setattr(type(create_backend("exact")), "version", HangingVersion.version)
    out = tmp_path / "out"
    args = [*EXACT_RUN, "--mode", "closed-loop", "--quiet"]
    assert main([*args, "--no-cache", "--out", str(out)]) == 0
    recorded = json.loads((out / "run.json").read_text())
    assert "did not return within 0.5 s" in json.dumps(recorded)


# Row labels come from the builder (issue 33)


def test_a_broken_collision_row_is_named_a_collision_row_without_the_structure():
    """handover has collision rows and no torque limits: for a backend without the ``structure``
    capability (handed the QP without it) a broken collision row was reported as "torque row 35
    ... N m". The answer here is zero acceleration moved along the last row's normal until that
    row is passed by 5 m/s^2; labelled from the builder, both QPs name the same (worst) row."""
    problem = load_problem("handover", ["time.duration=0.01"])
    inst = instantiate(problem)
    qp, _ = inst.builder.build(0.0, inst.q0, inst.qd0, 0, structured=True)
    G = qp.G.toarray() if hasattr(qp.G, "toarray") else np.asarray(qp.G)
    r = qp.n_ineq - 1
    x = (qp.h[r] + 5.0) / float(G[r] @ G[r]) * G[r]  # G[r] x = h[r] + 5
    plain, structured = (
        limit_violation(inst.builder.limits, inst.q0, inst.qd0, x, handed, joints_per_arm=inst.builder.sizes)
        for handed in (qp.without_structure(), qp)
    )
    assert plain == structured
    assert "collision row " in plain and " (arm " in plain and "m/s^2" in plain, plain
    assert "torque" not in plain and "N m" not in plain, plain
