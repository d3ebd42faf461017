"""``qpbench sweep SWEEP.toml``: the cross product of problems, solver configurations, noise
settings and seeds, each cell an independent closed-loop comparison.

A sweep file::

    name = "small"
    problems = ["pentagram", "three-axis-circle"]     # built-in names or problem files
    solvers = ["paper", "exact,osqp"]                  # configurations or backend lists
    seeds = [0, 1]
    overrides = ["time.duration=2.0"]                  # --set applied to every problem
    [[noise]]                                          # optional; each entry is one noise setting
    channel = "dynamics"
    kind = "linear"
    amplitude = 1.0

Results are kept per cell in ``DIR/cells/<cell>.csv``, each written atomically when its cell
finishes, so an interrupted sweep resumes where it stopped (cells already written are not run
again) and a completed cell is never corrupted. A cell that raises is recorded in
``DIR/cells/<cell>.failed.json`` and in the results (``status = cell-failed``); it is retried on
the next run. ``results.csv`` (every cell's rows), ``sweep.json`` and ``report.md`` (success
rates, shifted geometric means and performance profiles across cells) are rewritten at the end.

Executors: ``inprocess``; ``processes`` (local processes, default as many as there are cores);
``dask``: a Dask distributed cluster at ``--scheduler tcp://HOST:PORT``, or a
``distributed.LocalCluster`` when no scheduler is given. Cell results travel back to the client,
which writes them, so workers need no shared file system.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import tomllib
import traceback
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from .aggregate import performance_profiles, shifted_geometric_means, success_rates
from .atomic import write_text, write_with
from .environment import machine, package_versions
from .errors import QPBenchError

EXECUTORS = ("inprocess", "processes", "dask")
TIMING = ("solve_time_median_us", "solve_time_p95_us", "solve_time_p99_us", "solve_time_max_us", "setup_time_us",
          "build_time_median_us")


class SweepFileError(QPBenchError):
    """A sweep file is malformed."""


@dataclass(frozen=True)
class Cell:
    """One cell of a sweep."""

    problem: str
    solvers: str
    seed: int
    noise: dict[str, Any] | None = None
    overrides: tuple[str, ...] = ()

    @property
    def id(self) -> str:
        text = json.dumps(asdict(self), sort_keys=True)
        digest = hashlib.sha256(text.encode()).hexdigest()[:10]
        stem = Path(self.problem).stem
        solvers = Path(self.solvers).stem if self.solvers.endswith(".toml") else self.solvers.replace(",", "+")
        noise = "" if not self.noise else f"-{self.noise['kind']}{self.noise['amplitude']:g}-{self.noise['channel']}"
        return f"{stem}-{solvers.replace(':', '_')}-s{self.seed}{noise}-{digest}"


@dataclass
class Sweep:
    name: str
    cells: list[Cell]
    source: str
    spec: dict[str, Any] = field(default_factory=dict)


def load_sweep(path: str | Path) -> Sweep:
    """Read and validate a sweep file."""
    path = Path(path)
    if not path.is_file():
        raise SweepFileError(f"{path}: no such sweep file")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise SweepFileError(f"{path}: is not valid TOML: {exc}") from None
    known = {"name", "problems", "solvers", "seeds", "overrides", "noise", "description"}
    unknown = set(raw) - known
    if unknown:
        raise SweepFileError(f"{path}: unknown key(s) {sorted(unknown)}; known: {sorted(known)}")

    def strings(key: str, required: bool = True) -> list[str]:
        value = raw.get(key, [] if not required else None)
        if not isinstance(value, list) or (required and not value) or not all(isinstance(v, str) for v in value):
            raise SweepFileError(f"{path}: field '{key}' must be a non-empty list of strings")
        return value

    problems, solvers = strings("problems"), strings("solvers")
    overrides = tuple(strings("overrides", required=False))
    seeds = raw.get("seeds", [0])
    if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) and s >= 0 for s in seeds):
        raise SweepFileError(f"{path}: field 'seeds' must be a non-empty list of non-negative integers")
    noises = raw.get("noise", [None])
    if not isinstance(noises, list):
        raise SweepFileError(f"{path}: field 'noise' must be a list of [[noise]] tables")
    base = path.parent
    problems = [str(base / p) if p.endswith(".toml") and not Path(p).is_absolute() else p for p in problems]
    solvers = [str(base / s) if s.endswith(".toml") and not Path(s).is_absolute() else s for s in solvers]
    cells = [Cell(p, s, seed, n, overrides) for p, s, n, seed in itertools.product(problems, solvers, noises, seeds)]
    # Check every problem and configuration now, before any work.
    from .problem import load_problem
    from .solver_config import resolve_solvers

    for cell in cells:
        problem = load_problem(cell.problem, _cell_overrides(cell))
        resolve_solvers(cell.solvers, problem.name)
    return Sweep(str(raw.get("name", path.stem)), cells, str(path), raw)


def _cell_overrides(cell: Cell) -> list[str]:
    overrides = list(cell.overrides) + [f"seed={cell.seed}"]
    if cell.noise:
        for key, value in cell.noise.items():
            overrides.append(f"noise.{key}={json.dumps(value)}")
    return overrides


def run_cell(cell: Cell) -> list[dict[str, Any]]:
    """Run one cell (every solver of its configuration in closed loop); return its summary rows.
    Never raises: a failure becomes one ``cell-failed`` row with the traceback's last line."""
    base = {"cell": cell.id, "problem_spec": cell.problem, "solvers_spec": cell.solvers, "seed": cell.seed,
            "noise": json.dumps(cell.noise) if cell.noise else ""}
    try:
        from threadpoolctl import threadpool_limits

        from .harness import closed_loop
        from .problem import load_problem
        from .report import summary_frame
        from .solver_config import resolve_solvers

        with threadpool_limits(limits=1):
            problem = load_problem(cell.problem, _cell_overrides(cell))
            entries = resolve_solvers(cell.solvers, problem.name)
            runs = closed_loop(problem, entries)
            table = summary_frame(problem, runs)
        table.insert(0, "problem_hash", problem.hash)
        return [{**base, **row} for row in table.to_dict("records")]
    except Exception as exc:  # a failing cell is recorded, not fatal
        return [{**base, "status": "cell-failed", "reason": f"{type(exc).__name__}: {exc}",
                 "traceback": traceback.format_exc(limit=5)}]


def _cells_dir(out: Path) -> Path:
    return out / "cells"


def pending_cells(sweep: Sweep, out: Path) -> list[Cell]:
    """The cells with no result file yet (failed cells count as pending)."""
    done = {p.stem for p in _cells_dir(out).glob("*.csv")}
    return [c for c in sweep.cells if c.id not in done]


def _store(out: Path, cell: Cell, rows: list[dict[str, Any]]) -> None:
    frame = pd.DataFrame(rows)
    failed = _cells_dir(out) / f"{cell.id}.failed.json"
    if len(rows) == 1 and rows[0].get("status") == "cell-failed":
        write_text(failed, json.dumps(rows[0], indent=2) + "\n")
        return
    write_with(_cells_dir(out) / f"{cell.id}.csv", lambda tmp: frame.to_csv(tmp, index=False, float_format="%.17g"))
    failed.unlink(missing_ok=True)


def _execute(cells: list[Cell], executor: str, workers: int | None, scheduler: str | None) -> Iterable[tuple[Cell, list]]:
    if executor == "inprocess":
        for cell in cells:
            yield cell, run_cell(cell)
        return
    if executor == "processes":
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(max_workers=workers or os.cpu_count()) as pool:
            futures = {pool.submit(run_cell, cell): cell for cell in cells}
            for future in as_completed(futures):
                yield futures[future], future.result()
        return
    from distributed import Client, LocalCluster, as_completed

    cluster = None
    if scheduler:
        client = Client(scheduler)
    else:
        cluster = LocalCluster(n_workers=workers or os.cpu_count(), threads_per_worker=1, processes=True,
                               dashboard_address=None)
        client = Client(cluster)
    try:
        futures = {client.submit(run_cell, cell, pure=False): cell for cell in cells}
        for future in as_completed(futures):
            yield futures[future], future.result()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def run_sweep(sweep: Sweep, out: str | Path, executor: str = "processes", workers: int | None = None,
              scheduler: str | None = None, on_cell: Callable[[Cell], None] | None = None,
              limit: int | None = None) -> pd.DataFrame:
    """Run the pending cells of ``sweep`` (at most ``limit``), storing each as it finishes;
    then write the results, the manifest and the report. Returns ``results.csv``'s table."""
    if executor not in EXECUTORS:
        raise SweepFileError(f"unknown executor {executor!r}; known: {list(EXECUTORS)}")
    out = Path(out)
    _cells_dir(out).mkdir(parents=True, exist_ok=True)
    todo = pending_cells(sweep, out)
    if limit is not None:
        todo = todo[:limit]
    for cell, rows in _execute(todo, executor, workers, scheduler):
        _store(out, cell, rows)
        if on_cell:
            on_cell(cell)
    return finish(sweep, out, executor)


def collect(sweep: Sweep, out: Path) -> pd.DataFrame:
    """Every stored cell's rows, failed cells included, in the sweep's cell order."""
    frames = []
    for cell in sweep.cells:
        path = _cells_dir(out) / f"{cell.id}.csv"
        failed = _cells_dir(out) / f"{cell.id}.failed.json"
        if path.is_file():
            frames.append(pd.read_csv(path))
        elif failed.is_file():
            frames.append(pd.DataFrame([json.loads(failed.read_text())]))
    return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()


def finish(sweep: Sweep, out: Path, executor: str) -> pd.DataFrame:
    results = collect(sweep, out)
    write_with(out / "results.csv", lambda tmp: results.to_csv(tmp, index=False, float_format="%.17g"))
    stored = {p.stem for p in _cells_dir(out).glob("*.csv")}
    manifest = {"name": sweep.name, "source": sweep.source, "spec": sweep.spec, "executor": executor,
                "cells": [asdict(c) | {"id": c.id, "done": c.id in stored} for c in sweep.cells],
                "packages": package_versions(), "machine": machine()}
    write_text(out / "sweep.json", json.dumps(manifest, indent=2) + "\n")
    write_text(out / "report.md", render_sweep(sweep, results, out))
    return results


def render_sweep(sweep: Sweep, results: pd.DataFrame, out: Path) -> str:
    """The sweep's report: cells, success rates, shifted geometric means, performance profiles."""
    from .figures import performance_profile_figure
    from .report import markdown_table

    done = results[results.get("status", pd.Series(dtype=str)) != "cell-failed"] if len(results) else results
    lines = [f"# qpbench sweep: {sweep.name}", "", f"{len(sweep.cells)} cells; {results['cell'].nunique() if len(results) else 0} with results.", ""]
    failed = results[results["status"] == "cell-failed"] if len(results) else results
    if len(failed):
        lines += ["## Failed cells", ""] + [f"- {r.cell}: {r.reason}" for r in failed.itertuples()] + [""]
    if len(done):
        done = done.copy()
        done["instance"] = done["problem"].astype(str) + " / seed " + done["seed"].astype(str) + done["noise"].astype("string").fillna("").map(
            lambda n: f" / {n}" if n else "")
        success = done.pivot_table(index="instance", columns="solver", values="success", aggfunc="first")
        cost = done.assign(cost=done["solve_time_median_us"].where(done["success"].astype(bool))).pivot_table(
            index="instance", columns="solver", values="cost", aggfunc="first", dropna=False)
        table = pd.DataFrame({"success_rate": success_rates(success.fillna(False)),
                              "shifted_geomean_time": shifted_geometric_means(cost)}).reset_index(names="solver")
        lines += ["## Across cells", "",
                  "`success_rate`: fraction of instances (problem, seed, noise) solved; `shifted_geomean_time`: "
                  "shifted geometric mean of the median solve time (shift 10 µs, failures at 10 times the worst), "
                  "relative to the best solver (see `qpbench.aggregate`).", "",
                  markdown_table(table, ["solver", "success_rate", "shifted_geomean_time"]), ""]
        performance_profile_figure(performance_profiles(cost), out / "figures" / "performance_profile.png",
                                   f"{sweep.name}: performance profiles (median solve time)")
        lines += ["![performance profiles](figures/performance_profile.png)", "", "## Every cell", "",
                  markdown_table(done, ["problem", "seed", "noise", "solver", "status", "success", "tracking_error_max",
                                        "joint_drift_max", "solve_time_median_us"]), ""]
    return "\n".join(lines)
