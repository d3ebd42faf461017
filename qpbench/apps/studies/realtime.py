"""The real-time study: time, latency and compute budgets acting on the arms, solver by solver.

Run it as ``python -m qpbench.apps.studies.realtime sweeps/realtime.toml --out reports/realtime``.
The study file names the solvers, the problems (with their overrides) and one table per sweep;
each sweep varies one field of the problem (``time.period``, or one of ``[realtime]``, see
:mod:`qpbench.spec.realtime`) and runs every solver in closed loop at each value:

- ``[period]``: the **control-rate frontier**, the ideal loop at each control period (the horizon
  rounded down to whole periods);
- ``[budget]``: the **budget frontier**, ``realtime.iterations`` per step;
- ``[speed]``: measured latency at each ``realtime.speed`` (where each solver stops meeting its
  deadline, one period);
- ``[trigger]``: event-triggered solving at each ``realtime.threshold`` (solves saved against
  tracking error);
- ``[timing]``: measured latency at 1 kHz (``speed = 1``) under each ``realtime.on_miss``
  (``hold``, ``zero``): the worst-case CPU times, iterations at the worst step and misses of the
  real-time table (:func:`qpbench.report.realtime.realtime_table`), and whether a fallback made a
  QP infeasible;
- ``[compensation]``: a fixed transport delay of each of ``delays`` steps (no deadline miss: the
  deadline is 1 s), with ``compensate = "none"`` and ``"predict"``, on each of ``plants``
  (``kinematic``, ``mujoco`` with the overrides ``mujoco``): the tracking error against the
  delay, the delay boundary with and without prediction;
- ``[precision]``: the **work-precision diagram**, the open loop replayed by each solver at each of
  its tolerance settings (median solve time against median relative primal error).

Rows are written to one CSV per sweep as each cell finishes, with the sweep's record
(``<sweep>.json``); an interrupted sweep resumes where it stopped. Sweeps write separate files, so
two can run at once (``--only``). :mod:`qpbench.report.realtime` renders ``report.md`` and the
figures from those files alone (``--render``). A measured-latency
sweep depends on this machine's timings and its load: it is not bit-reproducible (the report says
so and records the machine); the other sweeps are deterministic.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tomllib
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import clarabel
import numpy as np
import osqp
import pandas as pd
import proxsuite
import scipy.sparse as sp
from threadpoolctl import threadpool_limits

from qpbench.analysis.metrics import REALTIME_COLUMNS
from qpbench.analysis.timing import TIMING_COLUMNS
from qpbench.backends import create_backend
from qpbench.core.atomic import write_text, write_with
from qpbench.core.environment import machine, package_versions
from qpbench.core.errors import QPBenchError
from qpbench.core.version import __version__
from qpbench.engine.harness import closed_loop
from qpbench.engine.replay import reference_sequence, replay
from qpbench.engine.rundir import refuse_own_files
from qpbench.engine.solver_config import SolverEntry
from qpbench.report.realtime import FILES, render_study
from qpbench.report.run import summary_frame
from qpbench.spec.problem import load_problem

#: The columns of a closed-loop sweep's rows (beyond the sweep's own ``value``).
CLOSED_COLUMNS = [
    "problem",
    "solver",
    "status",
    "reason",
    "failed_step",
    "success",
    "steps_solved",
    "tracking_error_max",
    "tracking_error_final",
    "limit_violation_steps",
    *REALTIME_COLUMNS[1:],
    "solve_time_median_us",
    "iterations_mean",
    *TIMING_COLUMNS,
]
SWEEPS = ("period", "budget", "speed", "trigger", "timing", "compensation")
#: Each sweep's list of values in the study file.
VALUES = {
    "period": "periods_ms",
    "budget": "iterations",
    "speed": "speeds",
    "trigger": "thresholds",
    "timing": "on_miss",
    "compensation": "delays",
}
#: The compensation sweep's two loops at each delay.
COMPENSATIONS = ("none", "predict")


class StudyFileError(QPBenchError):
    """A study file that cannot be read or does not say what the study needs."""


def load_study(path: str | Path) -> dict[str, Any]:
    """The study file at ``path``, checked: ``solvers`` (backend names), ``problems`` (name ->
    overrides) and the sweep tables, each with its values."""
    path = Path(path)
    try:
        study = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise StudyFileError(f"{path}: cannot be read as TOML: {exc}") from None
    for key, kind in (("solvers", list), ("problems", dict)):
        if not isinstance(study.get(key), kind) or not study[key]:
            raise StudyFileError(f"{path}: '{key}' must be a non-empty {kind.__name__}")
    values = VALUES
    for sweep, key in values.items():
        table = study.get(sweep)
        if table is None:
            continue
        if not isinstance(table.get(key), list) or not table[key]:
            raise StudyFileError(f"{path}: [{sweep}] needs a non-empty list '{key}'")
        for name in table.get("problems", []):
            if name not in study["problems"]:
                raise StudyFileError(f"{path}: [{sweep}] names the problem {name!r}, not in [problems]")
        for value in table[key]:
            if sweep == "timing":
                if value not in ("hold", "late", "zero"):
                    raise StudyFileError(f"{path}: [timing] on_miss: {value!r} is not hold, late or zero")
                continue
            if sweep == "compensation" and (isinstance(value, bool) or not isinstance(value, int) or value < 0):
                raise StudyFileError(f"{path}: [compensation] delays: {value!r} is not a whole number of steps")
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise StudyFileError(f"{path}: [{sweep}] {key}: {value!r} is not a finite number")
            if sweep == "period" and value <= 0:
                raise StudyFileError(f"{path}: [period] periods_ms: {value!r} is not a positive period (ms)")
    _check_cells(path, study, values)
    return study


def _check_cells(path: Path, study: dict[str, Any], values: dict[str, str]) -> None:
    """Every solver the study names can be created, and every problem loads with its overrides
    and with each value of each sweep (so that a bad name or value is an error naming the file,
    before hours of runs, not a traceback in the middle of them)."""
    solvers = {*study["solvers"]}
    for sweep in values:
        if isinstance(study.get(sweep), dict):
            solvers |= set(study[sweep].get("solvers", []))
    for solver in sorted(solvers, key=str):
        try:
            create_backend(solver)
        except (QPBenchError, TypeError) as exc:
            raise StudyFileError(f"{path}: solver {solver!r}: {exc}") from None
    for name, overrides in study["problems"].items():
        if not isinstance(overrides, list) or not all(isinstance(o, str) for o in overrides):
            raise StudyFileError(f"{path}: [problems] {name}: the overrides must be a list of 'key=value' strings")
        try:
            load_problem(name, overrides)
        except (QPBenchError, TypeError) as exc:
            raise StudyFileError(f"{path}: [problems] {name}: {exc}") from None
        for sweep in values:
            if not isinstance(study.get(sweep), dict) or name not in study[sweep].get(
                "problems", list(study["problems"])
            ):
                continue
            for value in [v for n, v in _cells(study, sweep) if n == name]:
                try:
                    load_problem(name, cell_overrides(study, sweep, name, value))
                except (QPBenchError, TypeError) as exc:
                    raise StudyFileError(f"{path}: [{sweep}] {values[sweep]} = {value!r} on {name}: {exc}") from None


def _override(sweep: str, value: float) -> list[str]:
    """The problem overrides of one value of a sweep."""
    if sweep == "period":
        return [f"time.period={value / 1000.0!r}"]
    if sweep == "budget":
        return [f"realtime.iterations={int(value)}"]
    if sweep == "speed":
        return ['realtime.latency="measured"', f"realtime.speed={float(value)!r}"]
    if sweep == "timing":
        return ['realtime.latency="measured"', f'realtime.on_miss="{value}"']
    if sweep == "compensation":  # value: "<delay>:<compensate>:<plant>"
        delay, mode, plant = str(value).split(":")
        return [
            f'simulation.plant="{plant}"',
            'realtime.latency="fixed"',
            f"realtime.delay_steps={int(delay)}",
            "realtime.deadline=1.0",
        ] + ([f'realtime.compensate="{mode}"'] if int(delay) > 0 else [])
    return ['realtime.trigger="error"', f"realtime.threshold={float(value)!r}"]


def _cells(study: dict[str, Any], sweep: str) -> list[tuple[str, Any]]:
    """The (problem, value) cells of a closed-loop sweep, in order."""
    table = study[sweep]
    values = table[VALUES[sweep]]
    if sweep == "compensation":
        plants = table.get("plants", ["kinematic"])
        values = [f"{int(d)}:{mode}:{plant}" for plant in plants for d in values for mode in COMPENSATIONS]
    return [(name, value) for name in table.get("problems", list(study["problems"])) for value in values]


def cell_overrides(study: dict[str, Any], sweep: str, name: str, value: Any) -> list[str]:
    """The overrides of problem ``name`` in the cell of ``sweep`` at ``value``: the problem's,
    the sweep's, the value's (:func:`_override`); for the period sweep, the horizon rounded down
    to whole periods of the value (ms)."""
    overrides = [*study["problems"][name], *study[sweep].get("overrides", [])]
    if sweep == "period":
        duration = load_problem(name, overrides).duration
        steps = max(1, math.floor(duration / (value / 1000.0) + 1e-9))
        overrides.append(f"time.duration={steps * value / 1000.0!r}")
    if sweep == "compensation" and str(value).endswith(":mujoco"):  # the MuJoCo plant's own settings
        overrides += study[sweep].get("mujoco", [])
    return [*overrides, *_override(sweep, value)]


def closed_loop_cell(study: dict[str, Any], sweep: str, name: str, value: Any) -> pd.DataFrame:
    """Every solver of ``sweep`` in closed loop on problem ``name`` at ``value``: one row per
    solver with ``value``, ``period_ms`` and :data:`CLOSED_COLUMNS`."""
    table = study[sweep]
    problem = load_problem(name, cell_overrides(study, sweep, name, value))
    runs = closed_loop(problem, [SolverEntry(s, s) for s in table.get("solvers", study["solvers"])])
    frame = summary_frame(problem, runs)
    frame["value"] = value
    frame["period_ms"] = problem.period * 1000.0
    return frame[["value", "period_ms", *CLOSED_COLUMNS]]


def work_precision(study: dict[str, Any], say: Callable[[str], None] | None = None) -> pd.DataFrame:
    """The open loop of ``[precision]``'s problem (its first ``steps`` steps) replayed by each
    solver at each of its settings: one row per (solver, settings) with the median solve time
    (us), its 95th percentile, the median and largest relative primal error
    ``||x - x*|| / max(1, ||x*||)`` (rad/s^2 over rad/s^2) and the share of steps solved."""
    table = study["precision"]
    problem = load_problem(table["problem"], study["problems"].get(table["problem"], []))
    sequence = reference_sequence(problem, int(table["steps"]))
    rows = []
    for solver, grid in table["settings"].items():
        for settings in grid:
            if say:
                say(f"precision {solver} {settings}")
            backend = create_backend(solver, **settings)
            result = replay(backend, sequence, problem.period, keep_solutions=False)
            ok = np.array([s == "solved" for s in result.status])
            error = result.metrics["primal_error_rel"][ok]
            times = result.solve_time_ns[ok] / 1e3
            rows.append(
                {
                    "solver": solver,
                    "settings": ", ".join(f"{k}={v}" for k, v in settings.items()) or "defaults",
                    "solved_share": float(ok.mean()),
                    "solve_time_median_us": float(np.median(times)) if times.size else np.nan,
                    "solve_time_p95_us": float(np.percentile(times, 95)) if times.size else np.nan,
                    "primal_error_rel_median": float(np.median(error)) if error.size else np.nan,
                    "primal_error_rel_max": float(np.max(error)) if error.size else np.nan,
                }
            )
    return pd.DataFrame(rows)


def default_tolerances() -> dict[str, dict[str, float]]:
    """The tolerances each iterative solver uses at its own defaults, read from the installed
    libraries (what the runs and reference reports that give no tolerance ran with)."""
    solver = osqp.OSQP()
    one = sp.csc_matrix(np.eye(1))
    solver.setup(P=one, q=np.zeros(1), A=one, l=np.zeros(1), u=np.ones(1), verbose=False)
    prox = proxsuite.proxqp.dense.QP(1, 0, 0).settings
    cl = clarabel.DefaultSettings()
    return {
        "osqp": {"eps_abs": solver.settings.eps_abs, "eps_rel": solver.settings.eps_rel},
        "proxsuite": {"eps_abs": prox.eps_abs, "eps_rel": prox.eps_rel},
        "clarabel": {"tol_gap_abs": cl.tol_gap_abs, "tol_gap_rel": cl.tol_gap_rel, "tol_feas": cl.tol_feas},
    }


def _config(study: dict[str, Any], sweep: str) -> dict[str, Any]:
    """What a sweep's rows depend on: its table, solvers and problems (a resumed sweep must match)."""
    table = study[sweep]
    return {"table": table, "solvers": table.get("solvers", study["solvers"]), "problems": study["problems"]}


def run_sweep(study: dict[str, Any], sweep: str, out: Path, say: Callable[[str], None] | None = None) -> None:
    """One sweep into ``out``: its CSV (:data:`qpbench.report.realtime.FILES`) rewritten whole
    after each cell, and its record ``<sweep>.json`` (its configuration, the cells done, the load
    average at each, the machine, the versions, the solvers' default tolerances). A sweep whose
    record has the same configuration resumes: the cells already in its CSV are kept, not rerun."""
    out.mkdir(parents=True, exist_ok=True)
    csv, record_path = out / FILES[sweep], out / f"{sweep}.json"
    config = _config(study, sweep)
    record = json.loads(record_path.read_text(encoding="utf-8")) if record_path.is_file() else {}
    resumed = record.get("config") == json.loads(json.dumps(config)) and csv.is_file()
    frame = pd.read_csv(csv) if resumed else pd.DataFrame()
    record = {
        "config": config,
        "loads": record.get("loads", []) if resumed else [],
        "machine": machine(),
        "qpbench": __version__,
        "packages": package_versions(),
        "threads": study.get("threads", 1),
        "default_tolerances": default_tolerances(),
    }
    if sweep == "precision":
        if say:
            say("precision")
        frame = work_precision(study, say)
        write_with(csv, lambda p, f=frame: f.to_csv(p, index=False))
        record["loads"] = [round(os.getloadavg()[0], 2)]
    else:
        done = set(zip(frame["problem"], frame["value"].astype(str))) if len(frame) else set()
        for name, value in _cells(study, sweep):
            if (name, str(value)) in done:
                continue
            if say:
                say(f"{sweep} {value} on {name}")
            frame = pd.concat([frame, closed_loop_cell(study, sweep, name, value)], ignore_index=True)
            write_with(csv, lambda p, f=frame: f.to_csv(p, index=False))
            record["loads"].append(round(os.getloadavg()[0], 2))
            write_text(record_path, json.dumps(record, indent=1, default=str))
    record["finished"] = datetime.now(UTC).isoformat(timespec="seconds")
    write_text(record_path, json.dumps(record, indent=1, default=str))


def run_study(study: dict[str, Any], out: Path, say: Callable[[str], None] | None = None) -> None:
    """Run (or resume) every sweep the study file has (:func:`run_sweep`), then the report."""
    for sweep in (*SWEEPS, "precision"):
        if sweep in study:
            run_sweep(study, sweep, out, say)
    render_study(out)


def _positive(text: str) -> int:
    """An argument that is a positive integer (``--threads``)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {value}")
    return value


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m qpbench.apps.studies.realtime", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("study", help="the study file (sweeps/realtime.toml)")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument(
        "--only",
        default="",
        help="comma-separated sweeps to run (period, budget, speed, trigger, timing, compensation, precision)",
    )
    parser.add_argument(
        "--render", action="store_true", help="only rewrite report.md and the figures from --out's files"
    )
    parser.add_argument("--threads", type=_positive, default=1, help="BLAS and solver threads (recorded)")
    args = parser.parse_args(argv)
    out = Path(args.out).absolute()
    try:
        refuse_own_files(out)
    except QPBenchError as exc:
        print(f"qpbench: error: {exc}", file=sys.stderr)
        return 2
    if args.render:
        try:
            print(f"wrote {render_study(out)}")
        except QPBenchError as exc:
            print(f"qpbench: error: {exc}", file=sys.stderr)
            return 2
        return 0
    try:
        study = load_study(args.study)
    except StudyFileError as exc:
        print(f"qpbench: error: {exc}", file=sys.stderr)
        return 2
    if args.only:
        keep = set(args.only.split(","))
        unknown = keep - {*SWEEPS, "precision"}
        if unknown:
            print(f"qpbench: error: --only: unknown sweep(s) {sorted(unknown)}", file=sys.stderr)
            return 2
        study = {k: v for k, v in study.items() if k not in {*SWEEPS, "precision"} or k in keep}
    study["threads"] = args.threads
    with threadpool_limits(limits=args.threads):
        run_study(study, out, say=lambda text: print(f"  {text}", file=sys.stderr, flush=True))
    print(f"wrote {out / 'report.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
