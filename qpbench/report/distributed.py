"""The distributed study's report: ``theory.csv`` (per topology, the predicted factors next to
the measured errors), ``report.md`` and one headline figure (tracking and consensus error
against ``rho((D + V)^{-1} W)``)."""

from __future__ import annotations

import json
import math
import string
from pathlib import Path
from typing import Any

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import scipy.sparse as sp

from qpbench.analysis import graph_theory as theory
from qpbench.core.atomic import write_with
from qpbench.core.channel import ChannelSettings
from qpbench.model.arms import problem_topology
from qpbench.spec.problem import Problem, load_problem


def topology_overrides(top: dict[str, Any]) -> list[str]:
    """The ``--set`` overrides of a study's topology entry (graph, pinned arms, radius, edges)."""
    over = [f'topology.graph="{top["graph"]}"', f"topology.pinned={json.dumps(top['pinned'])}"]
    if "radius" in top:
        over.append(f"topology.radius={top['radius']}")
    if "edges" in top:
        over.append(f"topology.edges={json.dumps(top['edges'])}")
    return over


def theory_table(study: dict[str, Any], frame: pd.DataFrame) -> pd.DataFrame:
    """One row per (task, topology, distributed backend, rounds) without delay or loss: the
    Jacobi (and Gauss-Seidel) factor, the contraction it predicts per step, and the measured
    errors of the same cells (and of the centralised exact backend)."""

    rows = []
    base = frame[(frame.delay == 0) & (frame.loss == 0)]
    exact = base[base.backend == "exact"].set_index(["task", "topology"])
    tops = {t["name"]: t for t in study["topology"]}
    graphs: dict[tuple[str, str], Any] = {}
    for _, r in base[base.backend != "exact"].iterrows():
        key = (r.task, r.topology)
        if key not in graphs:
            task = study["tasks"][r.task]
            problem = load_problem(
                task.get("problem", r.task), [*task.get("overrides", []), *topology_overrides(tops[r.topology])]
            )
            topology = problem_topology(problem)
            graphs[key] = (
                theory.jacobi_factor(topology),
                theory.gauss_seidel_factor(topology),
                theory.graph_eigenvalues(topology),
                topology,
                problem,
            )
        rho, gs, lam, topology, problem = graphs[key]
        closed = math.nan
        if r.backend == "best-response" and r.order == "jacobi":
            g = problem.gains
            closed = theory.closed_loop_factor(topology, int(r.rounds), problem.period, g.damping, g.stiffness)
        rows.append(
            {
                "task": r.task,
                "topology": r.topology,
                "pinned": r.pinned,
                "backend": r.backend,
                "order": r.order,
                "rounds": r.rounds,
                "jacobi_factor": rho,
                "gauss_seidel_factor": gs,
                "lambda_min": lam[0],
                "lambda_max": lam[-1],
                "predicted_contraction": r.predicted_contraction,
                "predicted_closed_loop": closed,
                "status": r.status,
                "tracking_error_max": r.tracking_error_max,
                "consensus_error_max": r.consensus_error_max,
                "deviation_from_centralised_max": r.deviation_from_centralised_max,
                "exact_tracking_error_max": exact.tracking_error_max.get(key, math.nan),
                "messages_per_step": r.messages_per_step,
            }
        )
    return pd.DataFrame(rows)


def _fmt(value: Any, column: str = "") -> str:
    if isinstance(value, float):
        if math.isnan(value):
            return "-"
        return f"{value:.5g}" if column.startswith("predicted") else f"{value:.3g}"
    return str(value)


def _table(frame: pd.DataFrame, columns: list[str]) -> str:
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for _, r in frame.iterrows():
        lines.append("| " + " | ".join(_fmt(r[c], c) for c in columns) + " |")
    return "\n".join(lines)


def headline_figure(frame: pd.DataFrame, table: pd.DataFrame, path: Path, task: str = "pentagram") -> None:
    """Left: tracking error (log) against the Jacobi factor, per rounds per step, diverged runs as
    crosses at the top, the centralised exact backend as a band. Right: the same runs against
    the predicted closed-loop factor (:func:`~.theory.closed_loop_factor`; 1 is the line)."""

    matplotlib.use("Agg")

    base = frame[(frame.task == task) & (frame.delay == 0) & (frame.loss == 0)]
    exact = base[base.backend == "exact"]
    runs = table[(table.task == task) & (table.backend == "best-response") & (table.order == "jacobi")]
    colours = {1: "tab:red", 2: "tab:orange", 5: "tab:blue"}
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), constrained_layout=True)
    values = runs.tracking_error_max[np.isfinite(runs.tracking_error_max)]
    top = float(values.max()) * 5 if len(values) else 1.0
    for ax, x, xlabel in (
        (axes[0], "jacobi_factor", r"Jacobi factor $\rho((D+V)^{-1}W)$ of the graph"),
        (axes[1], "predicted_closed_loop", "predicted closed-loop factor per step"),
    ):
        for R, group in runs.groupby("rounds"):
            ok = group[group.status == "solved"]
            bad = group[group.status != "solved"]
            ax.scatter(
                ok[x], ok.tracking_error_max, color=colours.get(R, "k"), label=f"best-response, {R} round(s)/step"
            )
            ax.scatter(bad[x], np.full(len(bad), top), marker="x", s=70, color=colours.get(R, "k"))
        if len(exact):
            ax.axhspan(
                exact.tracking_error_max.min() * 0.9,
                exact.tracking_error_max.max() * 1.1,
                color="0.6",
                alpha=0.5,
                label="centralised exact (same for every graph)",
            )
        ax.axhline(top, color="0.8", lw=0.8)
        ax.set_yscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("max tracking error after the transient (m)")
        ax.grid(True, which="both", alpha=0.3)
    axes[1].axvline(1.0, color="k", lw=1, ls="--")
    axes[0].set_title(f"{task}, 8 UR5 arms, 2 s (crosses at the top: diverged)", fontsize=10)
    judged = runs[np.isfinite(runs.predicted_closed_loop)]
    agree = int(((judged.predicted_closed_loop < 1) == (judged.status == "solved")).sum())
    axes[1].set_title(f"{agree} of {len(judged)} runs on the side of 1 their status says (dashed: 1)", fontsize=10)
    axes[0].legend(fontsize=8, loc="upper left")
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _delay_table(frame: pd.DataFrame, table: pd.DataFrame) -> str:
    delayed = frame[(frame.delay > 0) & (frame.loss == 0)]
    if not len(delayed):
        return "(no delay in this study)"
    delays = sorted(set(delayed.delay))
    columns = [
        "task",
        "topology",
        "rounds",
        "jacobi_factor",
        "predicted_closed_loop",
        "delay 0",
        *[f"delay {d}" for d in delays],
    ]
    rows = []
    for (task, topology, rounds), _ in delayed.groupby(["task", "topology", "rounds"]):
        same = frame[
            (frame.task == task)
            & (frame.topology == topology)
            & (frame.rounds == rounds)
            & (frame.loss == 0)
            & (frame.backend == "best-response")
            & (frame.order == "jacobi")
        ]
        theory_row = table[
            (table.task == task)
            & (table.topology == topology)
            & (table.rounds == rounds)
            & (table.backend == "best-response")
            & (table.order == "jacobi")
        ]
        row = {
            "task": task,
            "topology": topology,
            "rounds": rounds,
            "jacobi_factor": float(same.jacobi_factor.iloc[0]),
            "predicted_closed_loop": float(theory_row.predicted_closed_loop.iloc[0]) if len(theory_row) else math.nan,
        }
        for d in [0, *delays]:
            cell = same[same.delay == d]
            if not len(cell):
                row[f"delay {d}"] = "-"
            elif cell.status.iloc[0] != "solved":
                row[f"delay {d}"] = f"diverged (step {int(cell.failed_step.iloc[0])})"
            else:
                row[f"delay {d}"] = f"{float(cell.tracking_error_max.iloc[0]):.3g}"
        rows.append(row)
    return _table(pd.DataFrame(rows), columns)


#: The study's opening paragraph; ``$source`` (the study file) and ``$runs`` (how many) filled in.
INTRODUCTION = string.Template(
    "`python -m qpbench.apps.studies.distributed $source`: $runs closed-loop runs of 8 UR5 arms "
    "(short durations; the tasks' overrides are in the study file). Every random draw (point-to-point's "
    "initial configurations, message losses) comes from the recorded seeds."
)
#: What the distributed solvers show, after the findings.
LOCAL_TEXT = (
    "Each arm computes only from its own state and its neighbours' messages "
    "(`qpbench.backends.distributed`): with enough rounds the team reproduces the centralised solution "
    "(tested to 1e-9), and with the real-time budget of a few rounds per step the graph's Jacobi "
    "factor, the pinned set and the channel decide whether and how well the team tracks."
)
THEORY_TEXT = (
    "Per topology, the Jacobi factor `rho((D + V)^-1 W)` (Gauss-Seidel's in its colour order), the "
    "contraction per control step it predicts for the rounds used (`rho^R` for best responses on a "
    "frozen QP; for `distributed-ntznn`, the spectral radius of the per-mode map of "
    "`qpbench.analysis.graph_theory.neural_factor`, below 1 is its convergence condition), next to "
    "the measured errors (delay 0, no loss). `theory.csv` holds every column."
)
DELAY_TEXT = (
    "Per topology of the delay series, at the same rounds per step: the Jacobi factor, the predicted "
    "closed-loop factor without delay (the model has no delay), and the measured max tracking error "
    "(m) with no delay and with each delay (`diverged`: the run passed the divergence bound)."
)
THEORY_COLUMNS = [
    "task",
    "topology",
    "backend",
    "order",
    "rounds",
    "jacobi_factor",
    "predicted_contraction",
    "predicted_closed_loop",
    "status",
    "tracking_error_max",
    "consensus_error_max",
    "deviation_from_centralised_max",
    "exact_tracking_error_max",
    "messages_per_step",
]
LOSS_COLUMNS = [
    "task",
    "topology",
    "jacobi_factor",
    "rounds",
    "delay",
    "loss",
    "status",
    "tracking_error_max",
    "consensus_error_max",
    "deviation_from_centralised_max",
    "lost_fraction",
]


def write_report(study: dict[str, Any], frame: pd.DataFrame, out: Path, source: str = "") -> None:
    """Write ``theory.csv``, the headline figure and ``report.md`` of a distributed study into
    ``out``, from its runs ``frame`` (``results.csv``) and the ``study`` file (read from ``source``)."""
    table = theory_table(study, frame)
    table.to_csv(out / "theory.csv", index=False, float_format="%.6g")
    figures = out / "figures"
    figures.mkdir(exist_ok=True)
    headline_figure(frame, table, figures / "error-vs-jacobi-factor.png")
    lines = [
        f"# Distributed study: {study.get('name', '')}",
        "",
        INTRODUCTION.substitute(source=source, runs=len(frame)),
        "",
        "![error against the Jacobi factor](figures/error-vs-jacobi-factor.png)",
        "",
        "## What the centralised solvers cannot show",
        "",
        *_centralised_lines(frame),
        *_best_response_lines(frame),
        *_prediction_lines(table),
        "",
        LOCAL_TEXT,
        "",
        "## Theory against measurement",
        "",
        THEORY_TEXT,
        "",
        _table(table, THEORY_COLUMNS),
        "",
        "## Delays and losses",
        "",
        _table(frame[(frame.delay > 0) | (frame.loss > 0)], LOSS_COLUMNS),
        "",
        "## Closing note: topology and delay against the predicted factors",
        "",
        DELAY_TEXT,
        "",
        _delay_table(frame, table),
        "",
        "## Every run",
        "",
        "`results.csv`; the status of a run that stopped says why (`failed_step`).",
        "",
    ]
    (out / "report.md").write_text("\n".join(lines))


def _centralised_lines(frame: pd.DataFrame) -> list[str]:
    """Per task, the spread (m) of the centralised ``exact`` backend's max tracking error over the
    graphs: none to speak of, since ``M = (L + V) kron I_m`` cancels."""
    lines = []
    for task, group in frame[frame.backend == "exact"].groupby("task"):
        spread = group.tracking_error_max.max() - group.tracking_error_max.min()
        lines.append(
            f"- {task}: the centralised `exact` backend gives a max tracking error of "
            f"{group.tracking_error_max.min():.4g} m to {group.tracking_error_max.max():.4g} m over the "
            f"{len(group)} graphs (spread {spread:.2g} m): `M = (L + V) kron I_m` cancels, so the graph, "
            "the pinned set and the communication budget have no effect on it."
        )
    return lines


def _best_response_lines(frame: pd.DataFrame) -> list[str]:
    """Per task and rounds per step, the best responses' (Jacobi, no delay or loss) max tracking
    error and distance from the centralised run (m) over the graphs that completed, and the
    graphs on which they diverged."""
    lines = []
    br = frame[(frame.backend == "best-response") & (frame.delay == 0) & (frame.loss == 0) & (frame.order == "jacobi")]
    for task, group in br.groupby("task"):
        for R, g in group.groupby("rounds"):
            solved = g[g.status == "solved"]
            diverged = g[g.status != "solved"]
            text = (
                f"- {task}, best responses with {R} round(s) per step: max tracking error "
                f"{solved.tracking_error_max.min():.3g} m to {solved.tracking_error_max.max():.3g} m "
                f"over {len(solved)} graphs"
                if len(solved)
                else f"- {task}, {R} round(s): no graph completed"
            )
            if len(solved):
                text += (
                    f", largest distance from the centralised run {solved.deviation_from_centralised_max.min():.3g}"
                    f" m to {solved.deviation_from_centralised_max.max():.3g} m"
                )
            if len(diverged):
                text += f"; diverged on {', '.join(diverged.topology)}"
            lines.append(text + ".")
    return lines


def _prediction_lines(table: pd.DataFrame) -> list[str]:
    """How the predicted closed-loop factor (stable below 1) matched the runs' completion, and the
    graphs on which 2 rounds per step are predicted stable and 5 unstable (``lambda^R < 0`` for odd
    R), with whether the runs followed."""
    lines = []
    judged = table[np.isfinite(table.predicted_closed_loop)]
    if len(judged):
        stable = judged.predicted_closed_loop < 1
        completed = judged.status == "solved"
        lines.append(
            f"- Best responses (Jacobi, no delay or loss): {int((stable & completed).sum())} runs predicted "
            f"stable (closed-loop factor < 1) completed, {int((~stable & ~completed).sum())} predicted "
            f"unstable diverged; {int((stable & ~completed).sum())} predicted stable diverged and "
            f"{int((~stable & completed).sum())} predicted unstable completed "
            "(within the run's 2 s, before passing the 1 m divergence bound)."
        )
    jac = table[(table.backend == "best-response") & (table.order == "jacobi")]
    flips = []
    for (task, topology), g in jac.groupby(["task", "topology"]):
        by_r = dict(zip(g.rounds, g.predicted_closed_loop))
        status = dict(zip(g.rounds, g.status))
        if by_r.get(2, 2) < 1 < by_r.get(5, 0):
            flips.append((f"{task}/{topology}", status.get(2) == "solved" and status.get(5) != "solved"))
    if flips:
        followed = all(ok for _, ok in flips)
        lines.append(
            f"- More rounds are not always better: on {', '.join(n for n, _ in flips)} the predicted "
            "closed-loop factor is below 1 with 2 rounds per step and above 1 with 5 (an odd number of "
            "Jacobi rounds keeps the sign of the graph's negative eigenvalues, `lambda^R < 0`); "
            + (
                "each of these runs completed with 2 rounds and diverged with 5."
                if followed
                else "the runs do not all follow it: " + ", ".join(n for n, ok in flips if not ok) + "."
            )
        )
    return lines


#: the distributed backends, and the model and gains of the neural ones
_NEURAL = {"distributed-ntznn": ("ntznn", ("alpha", "beta")), "distributed-znn": ("znn", ("gamma",))}
DISTRIBUTED_BACKENDS = ("best-response", *_NEURAL)


def run_rows(meta: dict[str, Any], summary: pd.DataFrame | None) -> pd.DataFrame:
    """For a ``qpbench run``: one row per distributed solver, with the effective channel (its
    recorded ``channel`` setting: the problem's ``[communication]`` under the solver's own, resolved
    when it was created), the graph's factors and what
    they predict for its rounds, next to the measured errors of its closed loop."""

    resolved = meta.get("resolved_problem") or {}
    rows = []
    for label, entry in (meta.get("solvers") or {}).items():
        backend = entry.get("backend")
        if backend not in DISTRIBUTED_BACKENDS or "topology" not in resolved:
            continue
        settings = entry.get("settings", {})
        channel = ChannelSettings.from_tables(settings.get("channel") or {})  # resolved at its creation
        problem = Problem.from_resolved(resolved)
        topology, gains, tau = problem_topology(problem), problem.gains, problem.period
        R = channel.rounds
        rho = theory.jacobi_factor(topology)
        # a sparse graph is a team above qpbench.core.topology.DENSE_TOPOLOGY_ARMS: only the Jacobi
        # factor is computed (two eigenvalues); the others need the whole dense spectrum, O(s^3)
        large = sp.issparse(topology.adjacency)
        row = {
            "solver": label,
            "rounds": R,
            "delay": channel.delay,
            "loss": channel.loss,
            "quantisation": channel.quantisation,
            "jacobi_factor": rho,
            "gauss_seidel_factor": math.nan if large else theory.gauss_seidel_factor(topology),
        }
        if large:
            jacobi = backend == "best-response" and settings.get("order") != "gauss-seidel"
            row["predicted_contraction"] = rho**R if jacobi else math.nan
            row["predicted_closed_loop"] = math.nan
        elif backend == "best-response":
            gs = settings.get("order") == "gauss-seidel"
            row["predicted_contraction"] = (row["gauss_seidel_factor"] if gs else rho) ** R
            row["predicted_closed_loop"] = (
                math.nan if gs else theory.closed_loop_factor(topology, R, tau, gains.damping, gains.stiffness)
            )
        else:
            model, names = _NEURAL[backend]
            defaults = {"alpha": 70.0, "beta": 70.0, "gamma": 70.0}
            values = tuple(float(settings.get(n, defaults[n])) for n in names)
            row["predicted_contraction"] = theory.neural_factor(topology, R, tau, model, values)
            row["predicted_closed_loop"] = math.nan
        measured = summary[summary.solver == label] if summary is not None and "solver" in summary else None
        for column in ("status", "tracking_error_max", "consensus_error_max"):
            row[column] = measured[column].iloc[0] if measured is not None and len(measured) else math.nan
        rows.append(row)
    return pd.DataFrame(rows)


def run_section(out_dir: Path, meta: dict[str, Any], summary: pd.DataFrame | None) -> str:
    """The report section of a run's distributed solvers (and ``distributed.csv``); empty when
    none ran."""

    table = run_rows(meta, summary)
    if not len(table):
        return ""
    write_with(Path(out_dir) / "distributed.csv", lambda tmp: table.to_csv(tmp, index=False, float_format="%.6g"))
    return "\n".join(
        [
            "",
            "## Distributed solvers: the graph's prediction against the run",
            "",
            "Per distributed solver, its channel and the graph's factors (`qpbench.analysis.graph_theory`): "
            "`predicted_contraction` is `rho((D + V)^-1 W)^R` per step for Jacobi best responses (the "
            "Gauss-Seidel factor for that order) and the neural dynamics' per-step spectral radius for "
            "the neural ones (below 1: they converge on a frozen QP); `predicted_closed_loop` is the "
            "closed loop's factor for Jacobi best responses (above 1: predicted to diverge); next to "
            "the run's closed-loop errors (m). `distributed.csv` holds the table. Above 1024 arms (a "
            "sparse graph) only the Jacobi factor is computed, from the two extreme eigenvalues; the "
            "other columns need the whole spectrum (dense, O(s^3)) and are left empty.",
            "",
            _table(table, list(table.columns)),
            "",
        ]
    )
