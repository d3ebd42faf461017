"""The report says what a run paid for compiling kernels (a first run, numba's cache empty), read
from ``run.json``'s ``kernel_compilation``, and says nothing of it when no kernel was compiled; a
run counts what it compiled itself, not what its process compiled before it."""

import json

import numba
import numpy as np

from qpbench.apps.orchestrate import RunSpec, execute
from qpbench.cli import main
from qpbench.core.compile_clock import compile_record, compile_since
from qpbench.engine.solver_config import resolve_solvers
from qpbench.report.run import render
from qpbench.spec.problem import load_problem


def test_the_report_shows_the_kernels_a_run_compiled(tmp_path):
    out = tmp_path / "run"
    args = ["run", "three-axis-circle", "--solvers", "exact", "--mode", "closed-loop", "--quiet", "--no-cache"]
    assert main([*args, "--set", "time.duration=0.02", "--out", str(out)]) == 0
    meta = json.loads((out / "run.json").read_text())
    assert set(meta["kernel_compilation"]) == {"compile_s", "compile_cpu_s", "kernels_compiled"}
    for compiled, shown in ((0, False), (40, True)):
        meta["kernel_compilation"] = {"compile_s": 53.4, "compile_cpu_s": 13.8, "kernels_compiled": compiled}
        (out / "run.json").write_text(json.dumps(meta))
        render(out)
        lines = [line for line in (out / "report.md").read_text().splitlines() if "kernel compilation" in line]
        if shown:
            assert len(lines) == 1 and lines[0].startswith("- kernel compilation: 40 kernels compiled in 13.8 s of CPU")
            assert "(53.4 s wall)" in lines[0]
        else:
            assert lines == []


def test_a_second_run_in_one_process_reports_only_what_it_compiled(tmp_path):
    """``run.json``'s ``kernel_compilation`` (and :attr:`RunResult.kernel_compilation`) is what
    the run compiled, not what the process compiled so far: after a kernel compiled outside any
    run, and a first run that compiled or loaded every kernel it calls, the same run again
    compiles nothing new, and says so (zeros, no line in the report)."""

    @numba.njit(cache=False)
    def doubled(x):
        return 2.0 * x

    before = compile_record()
    assert doubled(np.ones(3)).sum() == 6.0  # compiled in this process, by no run
    assert compile_record()["kernels_compiled"] > before["kernels_compiled"]
    problem = load_problem("three-axis-circle", ["time.duration=0.02"])
    entries = tuple(resolve_solvers("exact", problem.name))
    totals = compile_record()
    first = execute(RunSpec(problem, entries, mode="closed-loop", cache=None, out=tmp_path / "first"))
    assert first.kernel_compilation == compile_since(totals)  # (nothing compiled after the loops)
    second = execute(RunSpec(problem, entries, mode="closed-loop", cache=None, out=tmp_path / "second"))
    assert second.ok and second.kernel_compilation == {"compile_s": 0.0, "compile_cpu_s": 0.0, "kernels_compiled": 0}
    for result in (first, second):
        meta = json.loads((result.out / "run.json").read_text())
        assert meta["kernel_compilation"] == result.kernel_compilation
    report = (tmp_path / "second" / "report.md").read_text()
    assert "kernel compilation" not in report
