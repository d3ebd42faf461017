"""The worst cases of a real-time run in ``report.md``: the machine's load while it ran, the CPU and
latency tails per solver (:mod:`qpbench.analysis.timing`), and a warning when the tail is the
machine's.

The warning's rule: under a measured latency on the wall clock, when the solver with the smallest
median latency (the fastest) has a p99 latency of at least one period while its median is under a
tenth of one, the tail is not that solver's compute (it would then be in its CPU time) but time the
machine gave to others (load, steal); the run should be read on ``clock = "cpu"`` or repeated
pinned (docs/realtime.md).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
import pandas as pd

from qpbench.core.atomic import write_with
from qpbench.report.figures import envelope
from qpbench.report.markdown import fmt, markdown_table

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

#: The worst-case columns of the report's table (those a summary has).
WORST_COLUMNS = [
    "solver",
    "cpu_time_p99_us",
    "cpu_time_p999_us",
    "cpu_time_max_us",
    "cpu_time_max_step",
    "iterations_at_cpu_max",
    "miss_rate_1khz",
    "latency_p99",
    "latency_p999",
    "latency_max",
    "latency_max_step",
    "iterations_at_max",
    "active_changes_at_max",
    "fallback_steps",
    "zeroed_steps",
]


def load_sentence(load: dict[str, Any] | None) -> str:
    """One sentence on the machine's load from ``run.json``'s ``load`` record."""
    if not load:
        return "The machine's load was not recorded (a run.json written before it)."
    parts = []
    if load.get("loadavg"):
        one, five, fifteen = load["loadavg"]
        parts.append(
            f"load average {fmt(one)} / {fmt(five)} / {fmt(fifteen)} (1, 5, 15 min) on {load.get('cpu_count')} cores"
        )
    if load.get("steal") is not None:
        window = "during the run" if load.get("window") == "run" else "since boot"
        parts.append(f"CPU steal {100 * load['steal']:.2f} % and busy {100 * load['busy']:.1f} % {window}")
    return ("Machine: " + "; ".join(parts) + ".") if parts else "The machine's load is unknown here (no /proc)."


def tail_warning(summary: pd.DataFrame, resolved: dict[str, Any]) -> str:
    """The warning of the module docstring, or ""."""
    rt = resolved.get("realtime") or {}
    if rt.get("latency") != "measured" or rt.get("clock", "wall") != "wall":
        return ""
    if "latency_p50" not in summary or summary["latency_p50"].notna().sum() == 0:
        return ""
    fastest = summary.loc[summary["latency_p50"].idxmin()]
    if fastest["latency_p50"] < 0.1 and fastest["latency_p99"] >= 1.0:
        return (
            f"**Warning: the latency tail appears for the fastest solver too**: {fastest['solver']} has a median "
            f"latency of {fmt(fastest['latency_p50'])} periods but a p99 of {fmt(fastest['latency_p99'])} "
            "(wall clock). That tail is the machine's (other processes, steal), not the solvers' compute: read the "
            'CPU-time columns, rerun with `realtime.clock = "cpu"`, or pin the run (docs/realtime.md).'
        )
    return ""


def timing_lines(meta: dict[str, Any], summary: pd.DataFrame) -> list[str]:
    """The worst-case subsection of the real-time section (problems with ``[realtime]``)."""
    resolved = meta.get("resolved_problem", {})
    if resolved.get("realtime") is None or summary is None or "cpu_time_max_us" not in summary:
        return []
    lines = [
        "### Worst cases",
        "",
        load_sentence(meta.get("load")),
        "",
        "CPU times (µs) are the loop thread's (`time.thread_time_ns`), conversion and solve, over the solves after "
        "step 0; `miss_rate_1khz`: the share whose build + conversion + solve CPU time passes 1 ms. Latencies in "
        "periods on the clock that counted; at the worst step, the iterations and the inequality rows whose "
        "activity changed since the previous solve (-1: none reported). `fallback_steps`: steps driven by a held "
        "or zero command standing in for a missed answer (`zeroed_steps`: zero).",
        "",
    ]
    warning = tail_warning(summary, resolved)
    if warning:
        lines += [warning, ""]
    shown = summary[[c for c in WORST_COLUMNS if c in summary]]
    if shown.drop(columns="solver").isna().all().all():
        return []
    return [*lines, markdown_table(shown, list(shown.columns)), ""]


def latency_timeline_figure(steps: pd.DataFrame, target: Path, meta: dict[str, Any]) -> bool:
    """Each solver's latency (periods, log axis) at each step whose solve started (up to
    :data:`~qpbench.report.figures.MAX_POINTS` steps; past it each run of steps' fastest and
    slowest, :func:`~qpbench.report.figures.envelope`), the deadline as a line, every miss marked
    and the steps driven by a fallback shaded below; one panel per solver. False (no figure) when
    the steps have no latency."""
    if "rt_latency" not in steps or not steps["rt_latency"].notna().any():
        return False
    rt = meta["resolved_problem"]["realtime"]
    deadline = rt["deadline"] / meta["resolved_problem"]["time"]["period"]
    solvers = list(dict.fromkeys(steps["solver"]))
    fig, axes = plt.subplots(len(solvers), 1, figsize=(8, 1.8 + 1.4 * len(solvers)), sharex=True, squeeze=False)
    for ax, solver in zip(axes[:, 0], solvers, strict=True):
        rows = steps[steps["solver"] == solver].drop_duplicates("step").sort_values("step")
        t, latency = rows["t"].to_numpy(), rows["rt_latency"].to_numpy(dtype=float)
        shown = np.isfinite(latency) & (latency > 0)
        drawn = np.flatnonzero(shown)[envelope(latency[shown])]  # (each run of steps' fastest and slowest)
        ax.plot(t[drawn], latency[drawn], ".", ms=2, color="tab:blue", label="latency")
        miss = rows["rt_miss"].to_numpy(dtype=bool) & shown  # (every miss marked)
        ax.plot(t[miss], latency[miss], "x", ms=4, color="tab:red", label=f"miss ({int(miss.sum())})")
        ax.axhline(deadline, color="black", ls="--", lw=1, label="deadline")
        if "rt_fallback" in rows:
            fallback = rows["rt_fallback"].to_numpy() > 0
            if fallback.any():
                ax.fill_between(t, 0, 1, where=fallback, transform=ax.get_xaxis_transform(), color="tab:orange",
                                alpha=0.25, step="post", label=f"fallback ({int(fallback.sum())} steps)")  # fmt: skip
        if shown.any():
            ax.set_yscale("log")
        ax.set_ylabel("periods")
        ax.set_title(solver, fontsize=9)
        ax.legend(fontsize=6, loc="upper right", ncol=4)
        ax.grid(True, alpha=0.3)
    axes[-1, 0].set_xlabel("t (s)")
    fig.suptitle(f"{meta['problem']}: latency and deadline misses over time", fontsize=10)
    fig.tight_layout()
    write_with(target, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)
    return True
