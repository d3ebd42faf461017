"""The outputs of ``qpbench run``: ``summary.csv``, ``steps.parquet``, ``run.json``, the figures
and ``report.md``. Every file is written atomically (a temporary file moved into place)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pandas as pd

from . import __version__
from .atomic import write_text, write_with
from .environment import machine, package_versions
from .figures import performance_figure, point_to_point_figure, tracking_figure
from .metrics import summarize
from .problem import Problem
from .records import steps_frame
from .simulate import Rollout

SUMMARY_COLUMNS = [
    "problem", "solver", "status", "failed_step", "steps_solved", "tracking_error_max",
    "tracking_error_rms", "tracking_error_final", "consensus_error_max", "joint_drift_max",
    "qd_norm_max", "qdd_norm_max", "solve_time_median_us", "solve_time_p95_us", "solve_time_p99_us",
    "solve_time_max_us", "iterations_mean", "setup_time_us", "build_time_median_us", "reason",
]


def summary_frame(problem: Problem, rollouts: list[Rollout]) -> pd.DataFrame:
    """One row per rollout, with the columns of :data:`SUMMARY_COLUMNS`."""
    transient = problem.resolved["metrics"]["transient"]
    rows = [summarize(r, transient) for r in rollouts]
    return pd.DataFrame(rows, columns=SUMMARY_COLUMNS)


def run_metadata(problem: Problem, solvers: dict[str, dict[str, Any]], threads: int,
                 record_every: int = 1) -> dict[str, Any]:
    """The content of ``run.json``: what ran, with which versions, where, from which seed."""
    return {
        "record_every": record_every,
        "qpbench": __version__,
        "problem": problem.name,
        "problem_source": problem.source,
        "problem_hash": problem.hash,
        "seed": problem.seed,
        "threads": threads,
        "solvers": solvers,
        "packages": package_versions(),
        "machine": machine(),
        "resolved_problem": problem.resolved,
    }


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        if math.isnan(value):
            return "–"
        return f"{value:.3g}"
    return str(value)


def markdown_table(frame: pd.DataFrame, columns: list[str]) -> str:
    """A GitHub-flavoured Markdown table of ``frame[columns]``."""
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for _, row in frame[columns].iterrows():
        lines.append("| " + " | ".join(_fmt(row[c]).replace("|", "/") for c in columns) + " |")
    return "\n".join(lines)


def write_figures(problem: Problem, rollouts: list[Rollout], figures_dir: Path) -> list[tuple[str, str]]:
    """Draw the paper's figures for each rollout; return ``(caption, relative path)`` pairs."""
    made = []
    point_task = problem.resolved["path"]["kind"] == "point"
    for r in rollouts:
        if len(r.t) < 2:
            continue
        if point_task:
            name = f"fig1_{r.solver}.png"
            point_to_point_figure(r, figures_dir / name)
            made.append((f"Fig. 1 ({r.solver}): paths, distance to the point, joint accelerations", name))
        else:
            name = f"fig3_{r.solver}.png"
            tracking_figure(r, figures_dir / name)
            made.append((f"Fig. 3 ({r.solver}): X-Y paths, tracking errors, end-effector speed, joints", name))
        name = f"fig4_{r.solver}.png"
        performance_figure(r, figures_dir / name)
        made.append((f"Fig. 4 ({r.solver}): ||qd_i||, ||qdd_i||, joint drift", name))
    return made


def render_markdown(meta: dict[str, Any], summary: pd.DataFrame, figures: list[tuple[str, str]]) -> str:
    """``report.md``: header, comparison tables, figures."""
    m = meta["machine"]
    versions = ", ".join(f"{k} {v}" for k, v in meta["packages"].items() if v)
    solvers = ", ".join(f"{name} ({info.get('version', '?')})" for name, info in meta["solvers"].items())
    resolved = meta["resolved_problem"]
    lines = [
        f"# qpbench report: {meta['problem']}",
        "",
        f"{resolved.get('description', '')}",
        "",
        f"- problem hash: `{meta['problem_hash']}`",
        f"- seed: {meta['seed']}; duration {resolved['time']['duration']} s at a period of "
        f"{resolved['time']['period']} s; {resolved['arms']['count']} arms ({', '.join(sorted(set(resolved['arms']['robot'])))})",
        f"- machine: {m['cpu']}, {m['cpu_count']} cores, {m['memory_gib']} GiB, {m['platform']}; "
        f"Python {m['python']}; BLAS threads: {meta['threads']}",
        f"- solvers: {solvers}",
        f"- records: `steps.parquet` holds "
        + ("every step" if meta.get("record_every", 1) == 1 else f"every {meta['record_every']}th step (and the last)")
        + "; the tables below use every step",
        f"- versions: {versions}",
        "",
        "## Task metrics",
        "",
        "Tracking error `||f_i(q_i) - h_i - r_d(t)||` in m, maximum and RMS over every arm for "
        f"`t >= {resolved['metrics']['transient']}` s; joint drift `max |q(T) - q_d|` in rad.",
        "",
        markdown_table(summary, ["solver", "status", "failed_step", "tracking_error_max", "tracking_error_rms",
                                 "tracking_error_final", "consensus_error_max", "joint_drift_max",
                                 "qd_norm_max", "qdd_norm_max"]),
        "",
        "## Runtime",
        "",
        "Per-step solve time in microseconds, timed around the solve alone (QP building apart); "
        "setup once per run.",
        "",
        markdown_table(summary, ["solver", "steps_solved", "solve_time_median_us", "solve_time_p95_us",
                                 "solve_time_p99_us", "solve_time_max_us", "iterations_mean", "setup_time_us",
                                 "build_time_median_us"]),
        "",
    ]
    failures = summary[summary["status"] != "solved"]
    if len(failures):
        lines += ["## Failures", ""]
        for _, row in failures.iterrows():
            lines.append(f"- {row['solver']}: {row['status']} at step {row['failed_step']}: {row['reason']}")
        lines.append("")
    lines += ["## Figures", ""]
    for caption, name in figures:
        lines += [f"### {caption}", "", f"![{caption}](figures/{name})", ""]
    return "\n".join(lines)


def write_run(out_dir: Path, problem: Problem, rollouts: list[Rollout], solvers: dict[str, dict[str, Any]],
              threads: int, record_every: int = 1) -> pd.DataFrame:
    """Write every output of a run into ``out_dir``; return the summary table.

    ``record_every`` thins ``steps.parquet`` to every n-th step; the summary uses every step.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = summary_frame(problem, rollouts)
    write_with(out_dir / "summary.csv", lambda tmp: summary.to_csv(tmp, index=False, float_format="%.6g"))
    steps = pd.concat([steps_frame(r, record_every) for r in rollouts], ignore_index=True)
    write_with(out_dir / "steps.parquet", lambda tmp: steps.to_parquet(tmp, index=False, compression="zstd"))
    meta = run_metadata(problem, solvers, threads, record_every)
    write_text(out_dir / "run.json", json.dumps(meta, indent=2, sort_keys=False) + "\n")
    figures = write_figures(problem, rollouts, out_dir / "figures")
    write_text(out_dir / "report.md", render_markdown(meta, summary, figures))
    return summary
