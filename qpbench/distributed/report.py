"""The distributed study's report: ``theory.csv`` (per topology, the predicted factors next to
the measured errors), ``report.md`` and one headline figure (tracking and consensus error
against ``rho((D + V)^{-1} W)``)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..problem import load_problem
from . import theory


def theory_table(study: dict[str, Any], frame: pd.DataFrame) -> pd.DataFrame:
    """One row per (task, topology, distributed backend, rounds) without delay or loss: the
    Jacobi (and Gauss-Seidel) factor, the contraction it predicts per step, and the measured
    errors of the same cells (and of the centralised exact backend)."""
    from .study import topology_overrides

    rows = []
    base = frame[(frame.delay == 0) & (frame.loss == 0)]
    exact = base[base.backend == "exact"].set_index(["task", "topology"])
    tops = {t["name"]: t for t in study["topology"]}
    graphs: dict[tuple[str, str], Any] = {}
    for _, r in base[base.backend != "exact"].iterrows():
        key = (r.task, r.topology)
        if key not in graphs:
            task = study["tasks"][r.task]
            problem = load_problem(task.get("problem", r.task),
                                   [*task.get("overrides", []), *topology_overrides(tops[r.topology])])
            topology = problem.topology()
            graphs[key] = (theory.jacobi_factor(topology), theory.gauss_seidel_factor(topology),
                           theory.graph_eigenvalues(topology))
        rho, gs, lam = graphs[key]
        rows.append({"task": r.task, "topology": r.topology, "pinned": r.pinned, "backend": r.backend,
                     "order": r.order, "rounds": r.rounds, "jacobi_factor": rho, "gauss_seidel_factor": gs,
                     "lambda_min": lam[0], "lambda_max": lam[-1],
                     "predicted_contraction": r.predicted_contraction,
                     "stable_predicted": bool(r.predicted_contraction < 1), "status": r.status,
                     "tracking_error_max": r.tracking_error_max,
                     "consensus_error_max": r.consensus_error_max,
                     "exact_tracking_error_max": exact.tracking_error_max.get(key, math.nan),
                     "messages_per_step": r.messages_per_step})
    return pd.DataFrame(rows)


def _fmt(value: Any, column: str = "") -> str:
    if isinstance(value, float):
        if math.isnan(value):
            return "-"
        return f"{value:.5g}" if column == "predicted_contraction" else f"{value:.3g}"
    return str(value)


def _table(frame: pd.DataFrame, columns: list[str]) -> str:
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for _, r in frame.iterrows():
        lines.append("| " + " | ".join(_fmt(r[c], c) for c in columns) + " |")
    return "\n".join(lines)


def headline_figure(frame: pd.DataFrame, path: Path, task: str = "pentagram") -> None:
    """Tracking and consensus error (log) against the Jacobi factor, per rounds per step; runs
    that diverged are drawn as crosses at the top; the centralised exact backend as a band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    base = frame[(frame.task == task) & (frame.delay == 0) & (frame.loss == 0)]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    exact = base[base.backend == "exact"]
    series = base[(base.backend == "best-response") & (base.order == "jacobi")]
    colours = {1: "tab:red", 2: "tab:orange", 5: "tab:blue"}
    for ax, column, label in ((axes[0], "tracking_error_max", "max tracking error after the transient (m)"),
                              (axes[1], "consensus_error_max", "max consensus error ||eps|| (m)")):
        values = base[column].replace([np.inf], np.nan)
        top = np.nanmax(values) * 3 if np.isfinite(values).any() else 1.0
        for R, group in series.groupby("rounds"):
            ok = group[group.status == "solved"]
            bad = group[group.status != "solved"]
            ax.scatter(ok.jacobi_factor, ok[column], color=colours.get(R, "k"), label=f"best-response, {R} round(s)/step")
            if len(bad):
                ax.scatter(bad.jacobi_factor, np.full(len(bad), top), marker="x", color=colours.get(R, "k"), s=60)
        if len(exact):
            ax.axhspan(exact[column].min(), exact[column].max() * 1.05, color="0.6", alpha=0.4,
                       label="centralised exact (every graph)")
        ax.set_yscale("log")
        ax.set_xlabel(r"Jacobi factor $\rho((D+V)^{-1}W)$ of the graph")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_title(f"{task}, 8 arms: crosses = diverged")
    axes[0].legend(fontsize=8, loc="center left")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(study: dict[str, Any], frame: pd.DataFrame, out: Path, source: str = "") -> None:
    table = theory_table(study, frame)
    table.to_csv(out / "theory.csv", index=False, float_format="%.6g")
    figures = out / "figures"
    figures.mkdir(exist_ok=True)
    headline_figure(frame, figures / "error-vs-jacobi-factor.png")
    exact = frame[frame.backend == "exact"]
    lines = [f"# Distributed study: {study.get('name', '')}", "",
             f"`python -m qpbench.distributed.study {source}`: {len(frame)} closed-loop runs of 8 UR5 arms "
             "(short durations; the tasks' overrides are in the study file). Every random draw (point-to-point's "
             "initial configurations, message losses) comes from the recorded seeds.", "",
             "![error against the Jacobi factor](figures/error-vs-jacobi-factor.png)", "",
             "## What the centralised solvers cannot show", ""]
    for task, group in exact.groupby("task"):
        spread = group.tracking_error_max.max() - group.tracking_error_max.min()
        lines.append(f"- {task}: the centralised `exact` backend gives a max tracking error of "
                     f"{group.tracking_error_max.min():.4g} m to {group.tracking_error_max.max():.4g} m over the "
                     f"{len(group)} graphs (spread {spread:.2g} m): `M = (L + V) kron I_m` cancels, so the graph, "
                     "the pinned set and the communication budget have no effect on it.")
    br = frame[(frame.backend == "best-response") & (frame.delay == 0) & (frame.loss == 0) &
               (frame.order == "jacobi")]
    for task, group in br.groupby("task"):
        for R, g in group.groupby("rounds"):
            solved = g[g.status == "solved"]
            diverged = g[g.status != "solved"]
            text = (f"- {task}, best responses with {R} round(s) per step: max tracking error "
                    f"{solved.tracking_error_max.min():.3g} m to {solved.tracking_error_max.max():.3g} m "
                    f"over {len(solved)} graphs" if len(solved) else f"- {task}, {R} round(s): no graph completed")
            if len(diverged):
                text += f"; diverged on {', '.join(diverged.topology)}"
            lines.append(text + ".")
    lines += ["", "Each arm computes only from its own state and its neighbours' messages "
              "(`qpbench.distributed`): with enough rounds the team reproduces the centralised solution "
              "(tested to 1e-9), and with the real-time budget of a few rounds per step the graph's Jacobi "
              "factor, the pinned set and the channel decide whether and how well the team tracks.", "",
              "## Theory against measurement", "",
              "Per topology, the Jacobi factor `rho((D + V)^-1 W)` (Gauss-Seidel's in its colour order), the "
              "contraction per control step it predicts for the rounds used (`rho^R` for best responses on a "
              "frozen QP; for `distributed-ntznn`, the spectral radius of the per-mode map of "
              "`qpbench.distributed.theory.neural_factor`, below 1 is its convergence condition), next to "
              "the measured errors (delay 0, no loss). `theory.csv` holds every column.", "",
              _table(table, ["task", "topology", "backend", "order", "rounds", "jacobi_factor",
                             "predicted_contraction", "status", "tracking_error_max", "consensus_error_max",
                             "exact_tracking_error_max", "messages_per_step"]), "",
              "## Delays and losses", "",
              _table(frame[(frame.delay > 0) | (frame.loss > 0)],
                     ["task", "topology", "rounds", "delay", "loss", "status", "tracking_error_max",
                      "consensus_error_max", "lost_fraction"]), "",
              "## Every run", "", "`results.csv`; the status of a run that stopped says why (`failed_step`).", ""]
    (out / "report.md").write_text("\n".join(lines))
