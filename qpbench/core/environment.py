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


#: The fields of the aggregate ``cpu`` line of ``/proc/stat`` (clock ticks since boot).
PROC_STAT_FIELDS = ("user", "nice", "system", "idle", "iowait", "irq", "softirq", "steal")


def cpu_counters(path: str = "/proc/stat") -> dict[str, int] | None:
    """The machine's CPU time counters since boot (clock ticks, :data:`PROC_STAT_FIELDS`), from
    ``/proc/stat``'s aggregate ``cpu`` line; None where there is none (not Linux)."""
    try:
        with open(path) as handle:
            for line in handle:
                parts = line.split()
                if parts and parts[0] == "cpu":
                    values = [int(v) for v in parts[1 : 1 + len(PROC_STAT_FIELDS)]]
                    values += [0] * (len(PROC_STAT_FIELDS) - len(values))
                    return dict(zip(PROC_STAT_FIELDS, values, strict=True))
    except (OSError, ValueError):
        return None
    return None


def machine_load(since: dict[str, int] | None = None) -> dict[str, Any]:
    """The machine's load while a run ran: ``loadavg`` (``os.getloadavg``: the mean number of
    runnable processes over the last 1, 5 and 15 minutes; None where unknown), ``cpu_count``,
    and, from ``/proc/stat``, the shares of CPU time ``steal`` (taken by the hypervisor for other
    guests), ``busy`` (not idle nor iowait) over the window ``[since, now]``: ``since`` a
    :func:`cpu_counters` sample taken when the run started, else since boot (``window`` says
    which). A load average near or above ``cpu_count`` or a steal share above a few percent means
    the wall clock measured the machine, not only the solvers."""
    try:
        loadavg: list[float] | None = [round(v, 3) for v in os.getloadavg()]
    except (OSError, AttributeError):
        loadavg = None
    record: dict[str, Any] = {"loadavg": loadavg, "cpu_count": os.cpu_count(), "steal": None, "busy": None}
    now = cpu_counters()
    if now is None:
        return {**record, "window": None}
    start = since if since is not None else dict.fromkeys(PROC_STAT_FIELDS, 0)
    delta = {name: now[name] - start.get(name, 0) for name in PROC_STAT_FIELDS}
    total = sum(delta.values())
    if total > 0:
        record["steal"] = round(delta["steal"] / total, 5)
        record["busy"] = round(1 - (delta["idle"] + delta["iowait"]) / total, 5)
    return {**record, "window": "run" if since is not None else "boot"}
