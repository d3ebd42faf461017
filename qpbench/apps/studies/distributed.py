"""The distributed study: topologies x pinned sets x rounds x delays x losses x backends on the
paper's tasks, with the graph's predicted factors next to the measured errors.

    python -m qpbench.apps.studies.distributed sweeps/distributed.toml --out reports/distributed

A study file::

    name = "distributed"
    [tasks.pentagram]                  # a built-in problem or file, with overrides
    overrides = ["time.duration=2.0", "metrics.transient=0.5"]
    [[topology]]                       # a named graph and pinned set
    name = "chain-paper"
    graph = "chain"                    # any topology.graph of a problem file
    pinned = [1, 6]
    [[series]]                         # a cross product of the lists below
    tasks = ["pentagram"]
    backends = ["best-response"]       # any backend; "exact" is the centralised reference
    topologies = ["chain-paper"]       # names, or "all"
    rounds = [1, 2, 5]
    delays = [0]
    losses = [0.0]
    order = "jacobi"

Each cell is one closed-loop rollout (``qpbench.engine.simulate.rollout``) summarised by
``qpbench.analysis.metrics.summarize``; the columns added here: the graph's ``jacobi_factor``
``rho((D + V)^{-1} W)``, ``predicted_contraction`` (``rho^R`` per step for Jacobi best responses,
the Gauss-Seidel factor to the ``R`` for that order, and the per-step spectral radius of
:func:`~.theory.neural_factor` for the neural backends), ``messages_per_step`` (per directed
edge and round, over the team), ``lost_fraction``, and ``deviation_from_centralised_max``: the
largest distance (m) of an arm's translated position from where the centralised ``exact`` run
of the task puts it at the same time (the graph's effect even where the task itself has not
converged yet). Loss draws come from the recorded seed.
"""

from __future__ import annotations

import argparse
import itertools
import math
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from qpbench.analysis import graph_theory as theory
from qpbench.analysis.metrics import summarize
from qpbench.backends import create_backend
from qpbench.core.textfile import read_utf8
from qpbench.engine.simulate import rollout
from qpbench.model.arms import problem_topology
from qpbench.report.distributed import topology_overrides, write_report
from qpbench.spec.problem import load_problem

COLUMNS = [
    "task",
    "topology",
    "graph",
    "pinned",
    "backend",
    "order",
    "rounds",
    "delay",
    "loss",
    "status",
    "failed_step",
    "tracking_error_max",
    "tracking_error_rms",
    "tracking_error_final",
    "consensus_error_max",
    "deviation_from_centralised_max",
    "jacobi_factor",
    "predicted_contraction",
    "messages_per_step",
    "lost_fraction",
    "wall_s",
]
GAINS = {"best-response": None, "distributed-ntznn": ("alpha", "beta"), "distributed-znn": ("gamma",)}


def load_study(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    raw = tomllib.loads(read_utf8(path))
    for key in ("tasks", "topology", "series"):
        if key not in raw:
            raise ValueError(f"{path}: field '{key}' is required")
    names = [t["name"] for t in raw["topology"]]
    for k, series in enumerate(raw["series"]):
        tops = series.get("topologies", "all")
        for name in [] if tops == "all" else tops:
            if name not in names:
                raise ValueError(f"{path}: series[{k + 1}].topologies: unknown topology {name!r}; known: {names}")
        for task in series["tasks"]:
            if task not in raw["tasks"]:
                raise ValueError(f"{path}: series[{k + 1}].tasks: unknown task {task!r}; known: {sorted(raw['tasks'])}")
    return raw


def cells(study: dict[str, Any]) -> list[dict[str, Any]]:
    """Every cell of the study, in order."""
    tops = {t["name"]: t for t in study["topology"]}
    out = []
    for series in study["series"]:
        names = list(tops) if series.get("topologies", "all") == "all" else series["topologies"]
        for task, backend, name, rounds, delay, loss in itertools.product(
            series["tasks"],
            series["backends"],
            names,
            series.get("rounds", [1]),
            series.get("delays", [0]),
            series.get("losses", [0.0]),
        ):
            centralised = backend not in GAINS
            cell = {
                "task": task,
                "backend": backend,
                "topology": name,
                "rounds": 0 if centralised else rounds,
                "delay": 0 if centralised else delay,
                "loss": 0.0 if centralised else loss,
                "order": "-" if centralised else series.get("order", "jacobi"),
                "seed": study.get("seed", 0),
            }
            if cell not in out:
                out.append(cell)
    return out


_REFERENCES: dict[str, Any] = {}


def centralised_reference(study: dict[str, Any], task_name: str):
    """The task's closed loop with the centralised ``exact`` backend (the same for every graph:
    ``M`` cancels), run once per task and process."""
    if task_name not in _REFERENCES:
        task = study["tasks"][task_name]
        problem = load_problem(task.get("problem", task_name), task.get("overrides", []))
        _REFERENCES[task_name] = rollout(problem, create_backend("exact"), noise=None)
    return _REFERENCES[task_name]


def deviation(run, reference) -> float:
    """``max_{k, i} ||A_i(t_k) - A_i^exact(t_k)||`` (m) over the steps both recorded."""
    k = min(len(run.t), len(reference.t))
    if k == 0:
        return math.nan
    difference = np.linalg.norm(run.translated[:k] - reference.translated[:k], axis=2)
    return float(np.nanmax(difference)) if np.isfinite(difference).any() else math.nan


def run_cell(study: dict[str, Any], cell: dict[str, Any]) -> dict[str, Any]:
    """One rollout and its row."""
    top = next(t for t in study["topology"] if t["name"] == cell["topology"])
    task = study["tasks"][cell["task"]]
    problem = load_problem(task.get("problem", cell["task"]), [*task.get("overrides", []), *topology_overrides(top)])
    topology = problem_topology(problem)
    rho = theory.jacobi_factor(topology)
    settings: dict[str, Any] = {}
    backend_name = cell["backend"]
    distributed = backend_name in GAINS
    if distributed:
        settings["channel"] = {
            "rounds": cell["rounds"],
            "delay": cell["delay"],
            "loss": cell["loss"],
            "seed": cell["seed"],
        }
        settings["order"] = cell["order"]
    for key, value in task.get("settings", {}).get(backend_name, {}).items():
        settings[key] = value
    backend = create_backend(backend_name, **settings, communication=problem.communication)
    start = time.perf_counter()
    run = rollout(problem, backend, noise=None)
    wall = time.perf_counter() - start
    m = problem.metrics
    summary = summarize(run, m.transient, m.warmup_steps, m.success_error)
    R = cell["rounds"]
    if not distributed:
        predicted = 0.0
    elif backend_name == "best-response":
        factor = theory.gauss_seidel_factor(topology) if cell["order"] == "gauss-seidel" else rho
        predicted = factor**R
    else:
        names = GAINS[backend_name]
        gains = tuple(float(backend.settings[g]) for g in names)
        predicted = theory.neural_factor(topology, R, problem.period, backend_name.split("-", 1)[1], gains)
    row = {
        **cell,
        "graph": top["graph"],
        "pinned": " ".join(str(p) for p in top["pinned"]),
        "status": run.status,
        "failed_step": -1 if run.failed_step is None else run.failed_step,
        "tracking_error_max": summary["tracking_error_max"],
        "tracking_error_rms": summary["tracking_error_rms"],
        "tracking_error_final": summary["tracking_error_final"],
        "consensus_error_max": summary["consensus_error_max"],
        "deviation_from_centralised_max": deviation(run, centralised_reference(study, cell["task"])),
        "jacobi_factor": rho,
        "predicted_contraction": predicted,
        "wall_s": wall,
    }
    if distributed and backend.network is not None:
        steps = max(1, len(run.t))
        channel = backend.network.channel
        row["messages_per_step"] = channel.posted / steps
        row["lost_fraction"] = channel.lost / channel.posted if channel.posted else 0.0
    else:
        row["messages_per_step"], row["lost_fraction"] = 0.0, 0.0
    return row


def run_study(path: str | Path, out: str | Path, progress: bool = True) -> pd.DataFrame:
    """Run every cell, write ``results.csv``, ``theory.csv``, ``report.md`` and the figure."""
    study = load_study(path)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    todo = cells(study)
    for k, cell in enumerate(todo):
        rows.append(run_cell(study, cell))
        if progress:
            r = rows[-1]
            print(
                f"[{k + 1}/{len(todo)}] {r['task']} {r['topology']} {r['backend']} R={r['rounds']} "
                f"delay={r['delay']} loss={r['loss']}: {r['status']} e_max={r['tracking_error_max']:.3g} "
                f"({r['wall_s']:.1f} s)",
                flush=True,
            )
    frame = pd.DataFrame(rows)[COLUMNS]
    frame.to_csv(out / "results.csv", index=False, float_format="%.6g")

    write_report(study, frame, out, source=str(path))
    return frame


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m qpbench.apps.studies.distributed", description=__doc__.split("\n")[0]
    )
    parser.add_argument("study")
    parser.add_argument(
        "--out", default="qpbench-results/distributed", help="output directory (the reference: reports/distributed)"
    )
    parser.add_argument("--report-only", action="store_true", help="re-render the report from OUT/results.csv")
    args = parser.parse_args(argv)
    if args.report_only:
        write_report(
            load_study(args.study),
            pd.read_csv(Path(args.out) / "results.csv", keep_default_na=True),
            Path(args.out),
            source=args.study,
        )
        return 0
    run_study(args.study, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
