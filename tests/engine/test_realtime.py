"""The real-time closed loop (``[realtime]``, qpbench.engine.realtime): latency, deadlines, iteration
budgets and event triggering acting on the arms, each checked from actual runs."""

from __future__ import annotations

import time

import numpy as np
import pandas as pd
import pytest

from qpbench import create_backend, load_problem
from qpbench.backends import DIVERGED, SOLVED, Backend, Capabilities, Solution, available_backends, backend_class
from qpbench.core.errors import ProblemFileError
from qpbench.core.records import steps_frame
from qpbench.engine.harness import closed_loop
from qpbench.engine.realtime import budget_applies
from qpbench.engine.simulate import rollout
from qpbench.engine.solver_config import SolverEntry
from qpbench.model.instance import instantiate
from qpbench.report.run import render, summary_frame, write_run

SHORT = ["time.duration=0.4"]  # point-to-point: 401 steps, the transient of its task


def _run(name: str, overrides: list[str], backend: str = "exact", **settings):
    problem = load_problem(name, SHORT + overrides)
    return problem, rollout(problem, create_backend(backend, **settings))


def test_latency_none_and_a_zero_fixed_delay_are_the_ideal_loop_bit_for_bit():
    _, ideal = _run("point-to-point", [])
    for overrides in (
        ['realtime.latency="none"'],
        ['realtime.latency="fixed"', "realtime.delay_steps=0"],
        ['realtime.trigger="error"', "realtime.threshold=0"],  # threshold 0 solves every step
    ):
        _, run = _run("point-to-point", overrides)
        assert run.status == SOLVED
        for name in ("q", "qd", "qdd", "tracking_error"):
            np.testing.assert_array_equal(getattr(run, name), getattr(ideal, name), err_msg=f"{overrides}: {name}")
    _, triggered = _run("point-to-point", ['realtime.trigger="error"', "realtime.threshold=0"])
    assert triggered.realtime.solved.all() and not (triggered.realtime.skip != 0).any()


def _delayed_loop(problem, d: int) -> np.ndarray:
    """The delayed loop computed independently: each step's QP solved from its KKT system with
    numpy, the answer of step k applied during steps k + d, k + d + 1, ... until a newer one
    arrives (zero before the first), semi-implicit Euler ``qd <- qd + tau u, q <- q + tau qd``."""
    inst = instantiate(problem)
    q, qd, tau = inst.q0.copy(), inst.qd0.copy(), inst.period
    answers: dict[int, np.ndarray] = {}
    states = []
    for k in range(inst.steps + 1):
        states.append(q.copy())
        qp, _ = inst.builder.build(k * tau, q, qd, k, structured=False)
        P, A = np.asarray(qp.P.toarray() if hasattr(qp.P, "toarray") else qp.P), np.asarray(qp.A)
        n, m = P.shape[0], A.shape[0]
        kkt = np.block([[P, A.T], [A, np.zeros((m, m))]])
        answers[k] = np.linalg.solve(kkt, np.concatenate([-qp.q, qp.b]))[:n]
        u = answers[k - d] if k - d >= 0 else np.zeros_like(q)
        qd = qd + tau * u
        q = q + tau * qd
    return np.array(states)


@pytest.mark.parametrize("d", [1, 3])
def test_a_fixed_delay_matches_an_independent_delayed_loop(d):
    problem, run = _run(
        "point-to-point", ['realtime.latency="fixed"', f"realtime.delay_steps={d}", "realtime.deadline=1"]
    )
    assert run.status == SOLVED
    expected = _delayed_loop(problem, d)
    # two exact solves of the same KKT systems (a Cholesky of the reduced system against numpy's LU
    # of the full one) agree to ~1e-13 per step; over 400 Euler steps the states agree to 1e-9 rad
    np.testing.assert_allclose(run.q, expected, rtol=0, atol=1e-9)
    trace = run.realtime
    assert (trace.applied_from[:d] == -1).all() and (trace.applied_from[d:] == np.arange(len(run.t) - d)).all()
    assert not trace.miss.any()  # deadline 1 s
    _, ideal = _run("point-to-point", [])
    assert np.abs(run.q - ideal.q).max() > 1e-6  # the delay acts on the arms


def test_a_delay_past_the_deadline_is_a_miss_held_or_applied_late():
    fixed = ['realtime.latency="fixed"', "realtime.delay_steps=2", "realtime.deadline=0.001"]  # 2 ms against 1 ms
    _, held = _run("point-to-point", fixed)
    assert held.realtime.miss.all() and (held.realtime.applied_from == -1).all()
    np.testing.assert_array_equal(held.qdd, 0.0)  # every answer dropped: the arms never get a command
    _, late = _run("point-to-point", [*fixed, 'realtime.on_miss="late"'])
    assert late.realtime.miss.all() and late.realtime.applied_from[-1] == len(late.t) - 3
    problem, _ = _run("point-to-point", [*fixed, 'realtime.on_miss="late"'])
    np.testing.assert_allclose(late.q, _delayed_loop(problem, 2), rtol=0, atol=1e-9)


class SlowExact(Backend):
    """The exact solve (numpy's KKT), made slow: each solve waits ``wait_s`` (busy) first."""

    name = "slow-exact"
    capabilities = Capabilities()
    DEFAULTS = {"wait_s": 0.003}

    def solve(self, qp):
        end = time.perf_counter() + self.settings["wait_s"]
        while time.perf_counter() < end:
            pass
        P = qp.P.toarray() if hasattr(qp.P, "toarray") else np.asarray(qp.P)
        n, m = qp.n, qp.n_eq
        kkt = np.block([[P, np.asarray(qp.A).T], [np.asarray(qp.A), np.zeros((m, m))]])
        return Solution(np.linalg.solve(kkt, np.concatenate([-qp.q, qp.b]))[:n])


def test_a_solve_slower_than_the_deadline_misses_every_step_under_measured_latency():
    problem = load_problem("point-to-point", ["time.duration=0.1", 'realtime.latency="measured"'])
    run = rollout(problem, SlowExact())
    trace = run.realtime
    started = np.flatnonzero(trace.solved)
    assert started[0] == 0 and not trace.miss[0]  # the start-up acts at once
    later = started[1:]
    assert later.size >= 1  # step 1 starts a solve whatever the load (the solver is free from step 1)
    assert trace.miss[later].all() and (trace.latency[later] >= 3).all()
    # one solver, busy until its answer arrives: the steps in between are not solved
    assert ((trace.skip == 2) == ~trace.solved).all()
    np.testing.assert_array_equal(trace.delay[later], np.ceil(trace.latency[later] - 1e-12))
    assert (trace.applied_from == 0).all()  # every later answer was dropped (on_miss = "hold")
    row = summary_frame(problem, [run]).iloc[0]
    assert row["deadline_miss_rate"] == 1.0  # over the solves after the start-up
    assert row["latency_p50"] >= 3 and row["busy_steps"] == int((~trace.solved).sum())


@pytest.mark.parametrize("speed", ["1e-300", "5e-324"])
def test_a_slowdown_past_the_run_holds_every_answer_back(speed):
    """A ``speed`` so small that the latency in periods overflows an integer (1e-300) or the
    floats (5e-324: an infinite latency) was an ``OverflowError`` traceback; such an answer would
    arrive after the run: its delay is the run's length, every step after the start-up misses,
    and no later answer acts."""
    problem = load_problem(
        "point-to-point", ["time.duration=0.02", 'realtime.latency="measured"', f"realtime.speed={speed}"]
    )
    run = rollout(problem, create_backend("exact"))
    trace = run.realtime
    later = np.flatnonzero(trace.solved)[1:]
    assert later.size >= 1
    assert (trace.delay[later] == len(trace.delay)).all() and trace.miss[later].all()
    assert (trace.applied_from == 0).all()


def test_a_slowdown_makes_a_fast_solver_late():
    """``speed`` scales the measured latency: at 1e-6 every solve (more than 1 ns here) is later
    than the 1 ms deadline, whatever the machine's load."""
    problem = load_problem(
        "point-to-point", ["time.duration=0.1", 'realtime.latency="measured"', "realtime.speed=1e-6"]
    )
    run = rollout(problem, create_backend("exact"))
    later = np.flatnonzero(run.realtime.solved)[1:]
    assert later.size >= 1 and run.realtime.miss[later].all()


@pytest.mark.parametrize("budget", [1, 3])
def test_an_iteration_cap_is_honoured_by_every_backend_that_takes_one(budget):
    problem = load_problem("pentagram", ["time.duration=0.2", f"realtime.iterations={budget}"])
    capped = sorted(name for name in available_backends() if backend_class(name).iteration_setting is not None)
    assert {"osqp", "proxsuite", "clarabel", "daqp", "piqp", "qpalm"} <= set(capped)
    entries = [SolverEntry(name, name) for name in (*capped, "best-response")]
    entries.append(SolverEntry("osqp (a config's max_iter)", "osqp", {"max_iter": 4000}))
    for run in closed_loop(problem, entries):
        # an iterate after 1 to 3 iterations may not hold the pentagram (best-response with one
        # Jacobi round, QPALM with three diverge: findings of the budget frontier), but every step
        # a backend ran kept the cap; OSQP's and ProxQP's iterates track
        assert run.status in (SOLVED, DIVERGED), (run.solver, run.reason)
        if run.solver.startswith("osqp") or run.solver == "proxsuite":
            assert run.status == SOLVED, (run.solver, run.reason)
        recorded = run.iterations[run.iterations >= 0]
        solved = len(run.t) - (run.status != SOLVED)
        assert recorded.size >= solved and recorded.max() <= budget, run.solver
        hit = run.realtime.budget_hit
        if run.solver.startswith("osqp") or run.solver == "proxsuite":
            assert hit.any()  # they need more than 1-3 iterations: stopped, their iterate applied
        assert (run.iterations[hit] == budget).all()


def test_backends_that_cannot_honour_a_budget_are_labelled_not_applicable():
    problem = load_problem("pentagram", ["time.duration=0.05", "realtime.iterations=5"])
    runs = closed_loop(problem, [SolverEntry(n, n) for n in ("qpsolvers:daqp", "ntznn", "exact-structured")])
    status = {r.solver: (r.status, r.reason) for r in runs}
    assert status["qpsolvers:daqp"][0] == "not-applicable" and "iteration" in status["qpsolvers:daqp"][1]
    assert status["ntznn"][0] == SOLVED and status["exact-structured"][0] == SOLVED
    assert budget_applies("cvxpy", problem.realtime) is not None
    with pytest.raises(ValueError, match="max_iter"):
        rollout(problem, create_backend("osqp"))  # created without the budget


def test_event_triggering_saves_solves_at_a_tracking_cost():
    pentagram = ["time.duration=1"]
    always = rollout(load_problem("pentagram", pentagram), create_backend("exact-structured"))
    problem = load_problem("pentagram", [*pentagram, 'realtime.trigger="error"', "realtime.threshold=3e-4"])
    triggered = rollout(problem, create_backend("exact-structured"))
    trace = triggered.realtime
    assert triggered.status == SOLVED and (trace.skip == 1).sum() > 100
    # solved exactly where the event measure reached the threshold (or at the first step)
    moved = [0.0]
    for k in range(1, len(triggered.t)):
        last = trace.applied_from[k - 1]
        moved.append(float(np.linalg.norm(triggered.translated[k] - triggered.translated[last], axis=1).max()))
    measure = np.maximum(triggered.tracking_error.max(axis=1), moved)
    np.testing.assert_array_equal(trace.solved[1:], measure[1:] >= 3e-4)
    # a skipped step applies the last command
    skipped = np.flatnonzero(trace.skip == 1)
    np.testing.assert_array_equal(triggered.qdd[skipped], triggered.qdd[trace.applied_from[skipped]])
    assert (trace.applied_from[skipped] < skipped).all()
    assert np.abs(triggered.q - always.q).max() > 0


def test_the_trace_round_trips_through_the_records_and_the_report(tmp_path):
    problem = load_problem(
        "point-to-point", [*SHORT, 'realtime.latency="fixed"', "realtime.delay_steps=2", "realtime.deadline=0.001"]
    )
    runs = [rollout(problem, create_backend("exact"))]
    frame = steps_frame(runs[0])
    assert {"rt_solved", "rt_latency", "rt_miss", "rt_applied_from"} <= set(frame.columns)
    write_run(tmp_path, problem, runs, {"exact": {}}, threads=1)
    report = render(tmp_path).read_text()
    assert "## Closed loop in real time" in report and "fixed transport delay of 2 periods" in report
    summary = pd.read_csv(tmp_path / "summary.csv")
    assert summary.loc[0, "deadline_miss_rate"] == 1.0 and summary.loc[0, "latency_p50"] == 2.0


@pytest.mark.parametrize(
    "override, field",
    [
        ("realtime.latency='soon'", "realtime.latency"),
        ("realtime.delay_steps=-1", "realtime.delay_steps"),
        ("realtime.delay_steps=3", "realtime.delay_steps"),  # without latency = "fixed"
        ("realtime.speed=0.5", "realtime.speed"),  # without latency = "measured"
        ("realtime.deadline=0", "realtime.deadline"),
        ("realtime.iterations=10000000", "realtime.iterations"),
        ("realtime.threshold=0.1", "realtime.threshold"),  # without trigger = "error"
        ("realtime.on_miss='drop'", "realtime.on_miss"),
        ("realtime.count_build=1", "realtime.count_build"),
        ("realtime.jitter=1", "realtime.jitter"),
    ],
)
def test_bad_realtime_settings_are_named(override, field):
    with pytest.raises(ProblemFileError, match=field.replace(".", r"\.")):
        load_problem("point-to-point", [override])


def test_the_section_is_recorded_and_hashed_only_when_given():
    plain = load_problem("point-to-point")
    assert "realtime" not in plain.resolved and plain.realtime is None
    ideal = load_problem("point-to-point", ['realtime.latency="none"'])
    assert ideal.resolved["realtime"]["deadline"] == ideal.period and ideal.hash != plain.hash
