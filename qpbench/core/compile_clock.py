"""What a process has paid for compiling qpbench's kernels, for a run's record.

numba compiles a kernel the first time it is called with new argument types, unless its cache
(:mod:`qpbench.core._jit`) holds it; a first run with an empty cache pays for every kernel it
calls. :mod:`qpbench.core._jit` (imported by every module that defines a kernel) counts each of
numba's compilations here (its ``numba:compile`` events), :func:`compile_record` reports the
total so far and :func:`compile_since` what was compiled since an earlier record (a run's own
share, when one process runs several). This module imports nothing, so that what reads the record (the run's ``run.json``) does
not import numba.
"""

from __future__ import annotations

#: ``seconds``: wall seconds spent in numba's outermost compilations (a kernel compiled while
#: compiling its caller counts once, inside the caller's); ``cpu_seconds``: the compiling thread's
#: CPU seconds in them (what a loaded machine does not inflate); ``kernels``: every compilation,
#: nested ones included (one per kernel and argument types); ``depth``: the compilations under way
TOTALS: dict[str, float] = {"seconds": 0.0, "cpu_seconds": 0.0, "kernels": 0, "depth": 0}


def compile_record() -> dict[str, float | int]:
    """``{"compile_s": s, "compile_cpu_s": c, "kernels_compiled": k}``: the wall seconds and the
    CPU seconds this process has spent compiling kernels so far and how many it compiled (zeros
    when every kernel it called came from the cache, or numba's JIT is disabled)."""
    return {
        "compile_s": round(float(TOTALS["seconds"]), 3),
        "compile_cpu_s": round(float(TOTALS["cpu_seconds"]), 3),
        "kernels_compiled": int(TOTALS["kernels"]),
    }


def compile_since(before: dict[str, float | int]) -> dict[str, float | int]:
    """What this process compiled since ``before`` (an earlier :func:`compile_record`): each of
    :func:`compile_record`'s entries less its value then (zeros when nothing new was compiled,
    every kernel called since having been compiled before or read from numba's cache)."""
    now = compile_record()
    return {
        "compile_s": round(max(0.0, now["compile_s"] - before["compile_s"]), 3),
        "compile_cpu_s": round(max(0.0, now["compile_cpu_s"] - before["compile_cpu_s"]), 3),
        "kernels_compiled": int(now["kernels_compiled"] - before["kernels_compiled"]),
    }
