"""What a run records about where it ran: versions of Python, numpy and every solver, the machine."""

from __future__ import annotations

import os
import platform
import sys
from importlib.metadata import PackageNotFoundError, version
from typing import Any

from threadpoolctl import threadpool_info

#: Distributions whose versions every ``run.json`` records (when installed).
RECORDED_PACKAGES = (
    "qpbench",
    "numpy",
    "scipy",
    "numba",
    "llvmlite",
    "pin",
    "qpsolvers",
    "osqp",
    "clarabel",
    "proxsuite",
    "pandas",
    "pyarrow",
    "matplotlib",
    "threadpoolctl",
)


def package_versions(extra: tuple[str, ...] = ()) -> dict[str, str | None]:
    """Installed version of each recorded distribution (None when it is not installed)."""
    found: dict[str, str | None] = {}
    for name in (*RECORDED_PACKAGES, *extra):
        try:
            found[name] = version(name)
        except PackageNotFoundError:
            found[name] = None
    return found


def machine() -> dict[str, Any]:
    """The machine: OS, processor, core count and memory (GiB)."""
    memory = None
    try:
        memory = round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 2)
    except (ValueError, OSError, AttributeError):
        pass
    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as handle:
            for line in handle:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "memory_gib": memory,
        "python": sys.version.split()[0],
        "python_implementation": platform.python_implementation(),
    }


def blas_threads() -> list[dict[str, Any]]:
    """The BLAS/OpenMP thread pools in use (threadpoolctl), with their thread counts."""

    return [
        {k: info.get(k) for k in ("internal_api", "num_threads", "version", "filepath")} for info in threadpool_info()
    ]
