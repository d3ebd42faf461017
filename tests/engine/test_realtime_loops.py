"""Miss handling, transport delays, replayed latencies and delay compensation in the real-time loop
(qpbench.engine.realtime): each checked against the rule it states, on deterministic latencies."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from qpbench import create_backend, load_problem
from qpbench.backends import Dimensions, guarded_setup, guarded_solve
from qpbench.core.errors import ProblemFileError
from qpbench.engine.simulate import rollout
from qpbench.model.instance import instantiate
from qpbench.model.plants.kinematic import semi_implicit_euler
from qpbench.report.run import render, write_run

STEPS = 31  # point-to-point over 0.03 s


def _trace_file(tmp_path, latencies, name="trace.csv"):
    path = tmp_path / name
    pd.DataFrame({"step": np.arange(len(latencies)), "rt_latency": latencies}).to_csv(path, index=False)
    return path


def _replay(tmp_path, latencies, *extra, problem="point-to-point", duration="0.03", backend="exact"):
    path = _trace_file(tmp_path, latencies)
    overrides = [f"time.duration={duration}", 'realtime.latency="trace"', f'realtime.trace="{path}"', *extra]
    return rollout(load_problem(problem, overrides), create_backend(backend))


def _one_miss():
    latencies = np.full(STEPS, 0.5)  # answers one period later (ceil 0.5), on time (deadline 1 period)
    latencies[5] = 2.5  # step 5 misses; the solver is busy at steps 6 and 7
    return latencies


def test_a_missed_answer_is_held_zeroed_or_applied_late_and_the_fallback_recorded(tmp_path):
    runs = {m: _replay(tmp_path, _one_miss(), f'realtime.on_miss="{m}"') for m in ("hold", "zero", "late")}
    for run in runs.values():
        trace = run.realtime
        assert trace.miss[5] and trace.miss.sum() == 1 and (trace.skip[6:8] == 2).all() and trace.solved[8]
    hold, zero, late = (runs[m].realtime for m in ("hold", "zero", "late"))
    # hold: the answer of step 4 drives steps 5..8 (due at 6, step 5's answer was dropped), held from 6
    assert (hold.applied_from[5:9] == 4).all() and hold.applied_from[9] == 8
    np.testing.assert_array_equal(hold.fallback[:10], [0, 0, 0, 0, 0, 0, 1, 1, 1, 0])
    # zero: zero acceleration from the step the answer was due until the next one arrives (step 9)
    np.testing.assert_array_equal(zero.fallback[:10], [0, 0, 0, 0, 0, 0, 2, 2, 2, 0])
    np.testing.assert_array_equal(runs["zero"].qdd[6:9], 0.0)
    assert np.abs(runs["zero"].qdd[5]).max() > 0 and zero.applied_from[9] == 8
    # late: step 5's answer acts when it arrives (step 8), held meanwhile
    assert late.applied_from[8] == 5
    np.testing.assert_array_equal(late.fallback[:10], [0, 0, 0, 0, 0, 0, 1, 1, 0, 0])
    # zero holds the velocity: qd constant over the zeroed steps
    np.testing.assert_array_equal(runs["zero"].qd[7], runs["zero"].qd[8])


def test_a_transport_delay_composes_with_the_compute_and_the_deadline_applies_to_the_compute(tmp_path):
    plain = _replay(tmp_path, _one_miss())
    run = _replay(tmp_path, _one_miss(), "realtime.delay_steps=2")
    assert (run.realtime.miss == plain.realtime.miss).all()  # the transport does not make an answer late
    # step k's answer (delay 1) acts at k + 1 + 2
    assert run.realtime.applied_from[12] == 9 and plain.realtime.applied_from[12] == 12 - 1
    np.testing.assert_array_equal(run.realtime.delay, plain.realtime.delay)


def test_a_measured_run_replayed_from_its_steps_parquet_reproduces_its_trajectory_bit_for_bit(tmp_path):
    base = ["time.duration=0.15", 'realtime.latency="measured"', "realtime.speed=0.02"]  # busy steps, misses
    problem = load_problem("pentagram", base)
    measured = rollout(problem, create_backend("exact-structured"))
    assert measured.realtime.miss.any() and (measured.realtime.skip == 2).any()
    write_run(tmp_path / "run", problem, [measured], {"exact-structured": {}}, threads=1)
    trace = tmp_path / "run" / "steps.parquet"
    base[1:] = ['realtime.latency="trace"', f'realtime.trace="{trace}"']
    replay = rollout(load_problem("pentagram", base), create_backend("exact-structured"))
    for name in ("q", "qd", "qdd"):
        np.testing.assert_array_equal(getattr(replay, name), getattr(measured, name), err_msg=name)
    for name in ("solved", "skip", "latency", "delay", "miss", "applied_from"):
        np.testing.assert_array_equal(getattr(replay.realtime, name), getattr(measured.realtime, name), err_msg=name)
    assert np.isnan(replay.realtime.latency_wall).all()  # nothing measured: the latencies are the file's
    write_run(tmp_path / "replay", load_problem("pentagram", base), [replay], {"exact-structured": {}}, threads=1)
    assert "replayed step by step" in render(tmp_path / "replay").read_text()


def test_a_platform_profile_adds_its_delay_to_each_measured_solve(tmp_path):
    path = _trace_file(tmp_path, [3.0, 3.0], "profile.csv")  # cycled: 3 periods added to every solve
    problem = load_problem(
        "point-to-point", ["time.duration=0.03", 'realtime.latency="measured"', f'realtime.profile="{path}"']
    )
    trace = rollout(problem, create_backend("exact")).realtime
    later = np.flatnonzero(trace.solved)[1:]
    assert later.size and (trace.latency[later] >= 3).all() and trace.miss[later].all()
    np.testing.assert_allclose(trace.latency[later], trace.latency_wall[later] + 3.0, rtol=1e-12)


@pytest.mark.parametrize(
    "content, message",
    [
        ("step,latency\n0,0.5\n", "no column 'rt_latency'"),
        ("step,rt_latency\n0,0.5\n2,0.5\n", "0, 1, ..., n - 1"),
        ("step,rt_latency\n0,-1\n", "rt_latency at step 0"),
        ("step,rt_latency\n0,abc\n", "'rt_latency' numbers"),
    ],
)
def test_a_bad_latency_file_is_named_at_load(tmp_path, content, message):
    path = tmp_path / "bad.csv"
    path.write_text(content)
    with pytest.raises(ProblemFileError, match=r"realtime\.trace") as caught:
        load_problem("point-to-point", ['realtime.latency="trace"', f'realtime.trace="{path}"'])
    assert message in str(caught.value)


def test_latency_files_are_refused_where_they_do_not_apply(tmp_path):
    pickled = tmp_path / "trace.pkl"
    pickled.write_bytes(b"\x80\x04K\x01.")
    for override, field in (
        ('realtime.latency="trace"', "realtime.trace"),  # required
        (f'realtime.trace="{pickled}"', "realtime.trace"),  # without latency = "trace"
        (f'realtime.profile="{pickled}"', "realtime.profile"),
        ('realtime.clock="cpu"', "realtime.clock"),  # without latency = "measured"
        ('realtime.compensate="predict"', "realtime.compensate"),  # nothing to compensate
    ):
        with pytest.raises(ProblemFileError, match=field.replace(".", r"\.")):
            load_problem("point-to-point", [override])
    with pytest.raises(ProblemFileError, match=r"\.parquet or \.csv"):
        load_problem("point-to-point", ['realtime.latency="trace"', f'realtime.trace="{pickled}"'])


def test_a_trace_of_another_run_is_refused_naming_the_step(tmp_path):
    with pytest.raises(ValueError, match="holds 5 steps"):
        _replay(tmp_path, np.full(5, 0.5))
    latencies = np.full(STEPS, 0.5)
    latencies[3] = np.nan  # no solve started at step 3 in the trace, but this run solves it
    with pytest.raises(ValueError, match="step 3 solves in this run"):
        _replay(tmp_path, latencies)


def _ideal_from(problem, start: int, q: np.ndarray, qd: np.ndarray, steps: int) -> np.ndarray:
    """The ideal loop (each answer acting at once) started at step ``start`` from ``(q, qd)``,
    with the run's own backend and integrator: the states of steps ``start .. start + steps - 1``."""
    inst = instantiate(problem)
    backend = create_backend("exact")
    q, qd, tau = q.copy(), qd.copy(), inst.period
    states = []
    for k in range(start, start + steps):
        states.append(q.copy())
        qp, _ = inst.builder.build(k * tau, q, qd, k)
        if k == start:
            assert guarded_setup(backend, Dimensions.of(qp, tau), qp) is None
        solution = guarded_solve(backend, qp)
        assert solution.ok
        semi_implicit_euler(q, qd, solution.x, tau)
    return np.array(states)


@pytest.mark.parametrize("d", [1, 4, 12])
def test_compensation_makes_a_fixed_delay_the_ideal_loop_shifted_by_d_steps(d):
    """With ``compensate = "predict"`` on the kinematic plant, the QP of step ``k`` is built for
    ``t_{k+d}`` from the state the commands in the pipeline lead to, which the plant reaches
    exactly: from step ``d`` on, the loop is the ideal loop started at step ``d`` from the state
    the first ``d`` zero-command steps reach. Tolerance 1e-10 rad: the prediction repeats the
    plant's own arithmetic, so the states agree to rounding."""
    overrides = ["time.duration=0.3", 'realtime.latency="fixed"', f"realtime.delay_steps={d}", "realtime.deadline=1"]
    problem = load_problem("point-to-point", [*overrides, 'realtime.compensate="predict"'])
    run = rollout(problem, create_backend("exact"))
    assert run.status == "solved" and not run.realtime.miss.any()
    q, qd = instantiate(problem).q0.copy(), instantiate(problem).qd0.copy()
    for _ in range(d):  # the first d steps: no answer has arrived, zero acceleration
        semi_implicit_euler(q, qd, np.zeros_like(q), problem.period)
    expected = _ideal_from(problem, d, q, qd, len(run.t) - d)
    np.testing.assert_allclose(run.q[d:], expected, rtol=0, atol=1e-10)
    uncompensated = rollout(load_problem("point-to-point", overrides), create_backend("exact"))
    assert np.abs(uncompensated.q[d:] - expected).max() > 1e-6  # without it the loop is another one


def test_a_triggered_step_that_does_not_solve_builds_no_qp_and_its_records_are_counted_apart():
    problem = load_problem("pentagram", ["time.duration=0.5", 'realtime.trigger="error"', "realtime.threshold=3e-4"])
    inst = instantiate(problem)
    builds = []
    build = inst.builder.build

    def counted(t, q, qd, step=0, **kwargs):
        builds.append(step)
        return build(t, q, qd, step, **kwargs)

    inst.builder.build = counted
    run = rollout(problem, create_backend("exact-structured"), instance=inst)
    trace = run.realtime
    assert run.status == "solved" and (trace.skip == 1).sum() > 100
    assert builds == np.flatnonzero(trace.solved).tolist()  # one build per solve, none elsewhere
    assert (run.record_cpu_ns >= 0).all() and run.record_cpu_ns.sum() > 0
    # the same decisions as a loop that builds every step: the trigger reads the same consensus state
    moved = [0.0]
    for k in range(1, len(run.t)):
        last = trace.applied_from[k - 1]
        moved.append(float(np.linalg.norm(run.translated[k] - run.translated[last], axis=1).max()))
    measure = np.maximum(run.tracking_error.max(axis=1), moved)
    np.testing.assert_array_equal(trace.solved[1:], measure[1:] >= 3e-4)
