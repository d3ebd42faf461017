"""The report says what a run paid for compiling kernels (a first run, numba's cache empty), read
from ``run.json``'s ``kernel_compilation``, and says nothing of it when no kernel was compiled."""

import json

from qpbench.cli import main
from qpbench.report.run import render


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
