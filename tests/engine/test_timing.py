"""The real-time loop's clocks and worst cases (qpbench.engine.realtime, qpbench.analysis.timing):
CPU time beside wall time, the clock that counts toward misses, the machine's load, the tails."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest

from qpbench import create_backend, load_problem
from qpbench.backends import Backend, Capabilities, Solution, guarded_solve
from qpbench.core.datafile import read_npz
from qpbench.core.environment import cpu_counters, machine_load
from qpbench.core.records import (
    ROLLOUT_OPTIONAL,
    ROLLOUT_SCHEMA,
    RealtimeTrace,
    rollout_arrays,
    rollout_from_arrays,
    rollout_from_frame,
    steps_frame,
)
from qpbench.engine.simulate import rollout
from qpbench.report.run import render, summary_frame, write_run


class SleepyExact(Backend):
    """The exact solve (numpy's KKT) after sleeping ``sleep_s``: wall time passes, CPU time does
    not (a sleeping thread is not scheduled), as when the machine runs something else."""

    name = "sleepy-exact"
    capabilities = Capabilities()
    DEFAULTS = {"sleep_s": 0.004}

    def solve(self, qp):
        time.sleep(self.settings["sleep_s"])
        P = qp.P.toarray() if hasattr(qp.P, "toarray") else np.asarray(qp.P)
        n, m = qp.n, qp.n_eq
        kkt = np.block([[P, np.asarray(qp.A).T], [np.asarray(qp.A), np.zeros((m, m))]])
        return Solution(np.linalg.solve(kkt, np.concatenate([-qp.q, qp.b]))[:n])


def _snapshot():
    problem = load_problem("point-to-point", ["time.duration=0.01"])
    captured = []
    rollout(problem, create_backend("exact"), steps=0, on_qp=captured.append)
    return captured[0]


def test_guarded_solve_records_the_threads_cpu_time_beside_the_wall_time():
    qp = _snapshot()
    backend = SleepyExact(sleep_s=0.02)
    backend.setup(None, qp)
    solution = guarded_solve(backend, qp)
    assert solution.ok and solution.solve_time_ns >= 20_000_000  # time.sleep sleeps at least 20 ms
    # a sleeping thread runs no instructions: its CPU time over the sleep is far below the sleep
    assert 0 <= solution.solve_cpu_ns < 10_000_000 and solution.convert_cpu_ns >= 0


def test_the_cpu_clock_does_not_count_time_the_thread_did_not_run():
    """Under measured latency a 30 ms sleep per solve passes a 10 ms deadline on the wall clock at
    every step after the start-up; on the CPU clock the same solves (numpy's KKT of 6 joints, tens
    of µs of CPU: 10 ms leaves a margin of two orders of magnitude for a loaded core) are on time."""
    base = ["time.duration=0.03", 'realtime.latency="measured"', "realtime.count_build=false", "realtime.deadline=0.01"]
    wall = rollout(load_problem("point-to-point", base), SleepyExact(sleep_s=0.03))
    cpu = rollout(load_problem("point-to-point", [*base, 'realtime.clock="cpu"']), SleepyExact(sleep_s=0.03))
    for run in (wall, cpu):
        trace = run.realtime
        later = np.flatnonzero(trace.solved)[1:]
        assert later.size >= 1 and (trace.latency_wall[later] >= 30).all()
    assert wall.realtime.miss[np.flatnonzero(wall.realtime.solved)[1:]].all()
    trace = cpu.realtime
    assert not trace.miss.any() and (trace.latency_cpu[trace.solved] < 10).all()
    np.testing.assert_array_equal(trace.latency[trace.solved][1:], trace.latency_cpu[trace.solved][1:])
    # solves of a few periods at most: the solver is busy for as long, never past the deadline
    assert (trace.delay[trace.solved] <= 10).all()


def test_cpu_clocks_and_the_new_trace_arrays_round_trip_through_steps_parquet():
    problem = load_problem("point-to-point", ["time.duration=0.05", 'realtime.latency="measured"'])
    run = rollout(problem, create_backend("exact"))
    assert (run.solve_cpu_ns >= 0).all() and (run.build_cpu_ns > 0).all()
    frame = steps_frame(run)
    assert {"solve_cpu_us", "build_cpu_us", "convert_cpu_us", "rt_latency_cpu", "rt_fallback"} <= set(frame.columns)
    back = rollout_from_frame(frame, {"status": run.status}, run.q_desired, realtime_settings={})
    np.testing.assert_allclose(back.solve_cpu_ns, run.solve_cpu_ns, atol=1)
    np.testing.assert_array_equal(back.realtime.latency_cpu, run.realtime.latency_cpu)
    # a file written before the CPU clocks reads with their defaults
    old = frame.drop(columns=[c for c in frame.columns if c.endswith("_cpu_us") or c.startswith("rt_latency_")])
    old = old.drop(columns=["rt_fallback", "rt_active_changes"])
    back = rollout_from_frame(old, {"status": run.status}, run.q_desired, realtime_settings={})
    assert back.solve_cpu_ns is None and np.isnan(back.realtime.latency_cpu).all()
    assert (back.realtime.fallback == 0).all() and set(RealtimeTrace.LATER) <= set(RealtimeTrace.ARRAYS)


def test_the_worst_case_columns_name_the_step_and_its_iterations(tmp_path):
    problem = load_problem("pentagram-limited", ["time.duration=0.1", 'realtime.latency="measured"'])
    run = rollout(problem, create_backend("osqp"))
    row = summary_frame(problem, [run]).iloc[0]
    # the solves after the start-up that answered (a loop that fails stops at a solve without one)
    later = np.flatnonzero(run.realtime.solved & np.isfinite(run.realtime.latency))[1:]
    latencies = run.realtime.latency[later]
    assert row["latency_max"] == latencies.max() and row["latency_max_step"] == later[np.argmax(latencies)]
    assert row["iterations_at_max"] == run.iterations[int(row["latency_max_step"])] >= 1
    assert row["latency_p99"] <= row["latency_p999"] <= row["latency_max"]
    later = later[np.isfinite(run.qdd[later]).all(axis=1)]
    cpu = (run.solve_cpu_ns + run.convert_cpu_ns)[later] / 1e3
    assert row["cpu_time_max_us"] == cpu.max() and row["cpu_time_max_step"] == later[np.argmax(cpu)]
    assert row["active_changes_at_max"] >= 0  # OSQP returns the bound duals
    write_run(tmp_path, problem, [run], {"osqp": {}}, threads=1)
    meta = pd.read_json(tmp_path / "run.json", typ="series")
    assert set(meta["load"]) >= {"loadavg", "steal", "busy", "window", "cpu_count"}
    report = render(tmp_path).read_text()
    assert "### Worst cases" in report and "Machine: load average" in report


def test_the_steal_share_is_read_from_proc_stat(tmp_path):
    stat = tmp_path / "stat"
    stat.write_text("cpu  100 0 50 800 10 0 0 40 0 0\ncpu0 1 2 3\n")
    assert cpu_counters(str(stat)) == {
        "user": 100, "nice": 0, "system": 50, "idle": 800, "iowait": 10, "irq": 0, "softirq": 0, "steal": 40
    }  # fmt: skip
    assert cpu_counters(str(tmp_path / "missing")) is None
    load = machine_load()
    if cpu_counters() is not None:  # Linux
        assert 0 <= load["steal"] <= 1 and 0 <= load["busy"] <= 1 and load["window"] == "boot"


@pytest.mark.slow
def test_the_cpu_clock_sees_no_miss_where_a_busy_sibling_on_the_same_core_makes_the_wall_clock_miss():
    """The loop and a busy sibling process pinned to one core: the scheduler shares the core
    between them in slices of milliseconds, so the wall clock shows 1 ms misses; the loop
    thread's CPU time of an exact-structured step of the pentagram (build + solve, tens of µs)
    stays far under 1 ms, so the CPU clock shows none."""
    if not hasattr(os, "sched_setaffinity"):
        pytest.skip("no CPU affinity on this platform")
    before = os.sched_getaffinity(0)
    core = min(before)
    sibling = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        os.sched_setaffinity(sibling.pid, {core})
        os.sched_setaffinity(0, {core})
        base = ["time.duration=1", 'realtime.latency="measured"']
        wall = rollout(load_problem("pentagram", base), create_backend("exact-structured"))
        cpu = rollout(load_problem("pentagram", [*base, 'realtime.clock="cpu"']), create_backend("exact-structured"))
    finally:
        os.sched_setaffinity(0, before)
        sibling.kill()
        sibling.wait()
    wall_misses = int(wall.realtime.miss.sum())
    assert wall_misses > 0, "the sibling on the same core made no wall-clock miss"
    assert wall.status == cpu.status == "solved"
    assert not cpu.realtime.miss.any(), f"CPU-clock misses {int(cpu.realtime.miss.sum())} (wall: {wall_misses})"


def test_cpu_clocks_and_the_fallback_round_trip_through_a_checked_npz(tmp_path):
    problem = load_problem(
        "point-to-point", ["time.duration=0.02", 'realtime.latency="measured"', 'realtime.on_miss="zero"']
    )
    run = rollout(problem, create_backend("exact"))
    path = tmp_path / "rollout.npz"
    np.savez(path, **rollout_arrays(run))
    back = rollout_from_arrays(read_npz(path, ROLLOUT_SCHEMA, ROLLOUT_OPTIONAL))
    for name in ("solve_cpu_ns", "build_cpu_ns", "convert_cpu_ns", "record_cpu_ns", "convert_time_ns"):
        np.testing.assert_array_equal(getattr(back, name), getattr(run, name), err_msg=name)
    for name in RealtimeTrace.ARRAYS:
        np.testing.assert_array_equal(getattr(back.realtime, name), getattr(run.realtime, name), err_msg=name)
