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

A cell's id ends in a digest of everything that determines its result (:func:`fingerprint`): the
resolved problem's hash (overrides, seed and noise applied), the resolved solver entries (label,
backend, every setting, the solver's version) and qpbench's version; never a file's path. An
edited problem or solver file gives new cells; the same sweep started from another directory
finds its finished cells. A worker recomputes the fingerprint before running a cell and fails the
cell if it differs (a file edited since the sweep was loaded, or a worker with other versions).

Results are kept per cell in ``DIR/cells/<cell>.csv``, each written atomically when its cell
finishes, so an interrupted sweep resumes where it stopped (cells already written are not run
again) and a completed cell is never corrupted. A cell file that is empty or unreadable (not
written by qpbench) is reported and its cell run again. A cell that raises, or whose worker
process dies (a native abort, a kill), is recorded in ``DIR/cells/<cell>.failed.json`` and in the
results (``status = cell-failed``, with the reason); it is retried on the next run. Failed or
diverged solver runs inside cells are counted with the failed cells: the command exits with 3
when there is any. ``results.csv`` (every cell's rows), ``sweep.json`` (the cells, the versions of
qpbench, of every solver and package, the machine) and ``report.md`` (counts, success rates,
shifted geometric means and performance profiles across cells) are written at the end, also when
the sweep is interrupted (Ctrl-C: the cells not finished are marked ``interrupted``).

Executors:

- ``inprocess``: cells run one after the other in the sweep's own process. A cell that aborts in
  native code (``abort()``, a segmentation fault) ends the whole sweep (the finished cells are
  kept); use ``processes`` for backends that may crash.
- ``processes`` (default; as many as there are cores): :class:`qpbench.engine.workers.WorkerPool`, where a
  crashing worker fails its cell only and is replaced, and workers die with the sweep.
- ``dask``: a Dask distributed cluster at ``--scheduler tcp://HOST:PORT`` (connected within
  ``connect_timeout`` seconds, else an error naming the address), or a
  ``distributed.LocalCluster`` when no scheduler is given (there a task whose worker dies is not
  retried: it fails its cell). Cell results travel back to the client, which writes them, so
  workers need no shared file system.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import sys
import tomllib
import traceback
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from importlib.metadata import PackageNotFoundError, entry_points
from importlib.metadata import version as distribution_version
from pathlib import Path
from typing import Any

import dask
import numpy as np
import pandas as pd
from distributed import Client, LocalCluster, as_completed
from threadpoolctl import threadpool_limits

from qpbench.analysis.aggregate import CELL_FAILED, CELL_STATUSES, INTERRUPTED, PENDING, count
from qpbench.apps.orchestrate import RunSpec, execute
from qpbench.apps.settings_groups import parse_groups
from qpbench.backends import backend_version
from qpbench.backends.plugins import refuse_code
from qpbench.core.atomic import write_text, write_with
from qpbench.core.catalogue import ENTRY_POINT_GROUP
from qpbench.core.environment import blas_threads, machine, package_versions
from qpbench.core.errors import QPBenchError
from qpbench.core.names import name_problem
from qpbench.core.textfile import NotUTF8Error, read_utf8
from qpbench.core.version import __version__
from qpbench.engine.rundir import refuse_reference_report
from qpbench.engine.solver_config import resolve_solvers
from qpbench.engine.workers import WorkerCrash, WorkerPool
from qpbench.report.sweep import render_sweep
from qpbench.spec.problem import SectionCache, load_problem, problem_from_dict, read_problem_table

EXECUTORS = ("inprocess", "processes", "dask")
TIMING = (
    "solve_time_median_us",
    "solve_time_p95_us",
    "solve_time_p99_us",
    "solve_time_max_us",
    "setup_time_us",
    "build_time_median_us",
)
#: Seconds to wait for a Dask scheduler given with ``--scheduler``.
CONNECT_TIMEOUT = 10.0


class SweepFileError(QPBenchError):
    """A sweep file or a sweep directory's file is malformed."""


class SweepError(QPBenchError):
    """A sweep cannot run (for example its Dask scheduler is unreachable)."""


class SweepInterrupted(KeyboardInterrupt):
    """Raised by :func:`run_sweep` after an interrupt, once the finished cells' results, the
    manifest and the report are written; ``results`` is the table written to ``results.csv``."""

    def __init__(self, results: pd.DataFrame) -> None:
        super().__init__("sweep interrupted")
        self.results = results


def _warn(message: str) -> None:
    print(f"qpbench: warning: {message}", file=sys.stderr)


@dataclass(frozen=True)
class Cell:
    """One cell of a sweep: its specification, and ``key``, the :func:`fingerprint` of what
    determines its result (computed by :func:`load_sweep`)."""

    problem: str
    solvers: str
    seed: int
    noise: dict[str, Any] | None = None
    overrides: tuple[str, ...] = ()
    key: str = ""
    #: the id of the cell whose result this one repeats (a seed that cannot change a
    #: deterministic cell, :func:`seed_draws`): it is not run, its rows are that cell's
    same_as: str = ""
    #: qpbenchmark's settings groups reported for the cell (:mod:`qpbench.apps.settings_groups`;
    #: empty: none, the cell runs its closed loop only)
    groups: tuple[str, ...] = ()
    #: its resolved problem's hash and noise seed at planning (None: no noise): what a cell that
    #: repeats another's result records of its own (the rest of its rows are that cell's)
    problem_hash: str = ""
    noise_seed: int | None = None

    @property
    def id(self) -> str:
        """A readable stem (problem, solvers, seed, noise) and the first 16 hex digits of ``key``."""
        if not self.key:
            raise ValueError("a cell's id needs its fingerprint: build cells with load_sweep")
        stem = Path(self.problem).stem
        solvers = Path(self.solvers).stem if self.solvers.endswith(".toml") else self.solvers.replace(",", "+")
        noise = "" if not self.noise else f"-{self.noise['kind']}{self.noise['amplitude']:g}-{self.noise['channel']}"
        return f"{stem}-{solvers.replace(':', '_')}-s{self.seed}{noise}-{self.key[:16]}"


@dataclass
class Sweep:
    """A loaded sweep: its cells, the file it came from and its raw table; ``versions`` holds the
    version of every solver the cells use and the distributions that provide them."""

    name: str
    cells: list[Cell]
    source: str
    spec: dict[str, Any] = field(default_factory=dict)
    versions: dict[str, Any] = field(default_factory=dict)
    #: what loading found to say (seeds that cannot change a deterministic cell)
    warnings: list[str] = field(default_factory=list)


def seed_draws(problem, entries: Iterable = ()) -> list[str]:
    """What makes a cell's seeds different runs (empty: the seed cannot change its result): a
    random initial configuration, a random-geometric graph, noise of a random kind (``uniform``,
    ``gaussian``) whose seed is the problem's (its default), a lossy channel likewise, or a
    measured latency (``realtime.latency = "measured"``: this machine's timings, so no run is
    bit-reproducible and each seed is a run of its own). Read from the resolved problem
    (:attr:`qpbench.spec.problem.Problem.resolved`) and the solver ``entries``' ``channel``
    settings (:func:`channel_draws`); the dynamic backends' noise is the problem's noise on the
    dynamics channel, so it is covered."""
    resolved, draws = problem.resolved, []
    if resolved.get("initial", {}).get("mode") == "random":
        draws.append("initial.mode = random")
    if resolved.get("topology", {}).get("graph") == "random-geometric":
        draws.append("topology.graph = random-geometric")
    noise = resolved.get("noise")
    seed = problem.seed
    if noise and noise.get("kind") in ("uniform", "gaussian") and noise.get("amplitude") and noise.get("seed") == seed:
        draws.append(f"noise.kind = {noise['kind']}")
    channel = resolved.get("communication")
    if channel and channel.get("loss") and channel.get("seed", seed) == seed:
        draws.append("communication.loss > 0")
    if problem.realtime is not None and problem.realtime.latency == "measured":
        draws.append("realtime.latency = measured")
    return draws + [d for d in channel_draws(problem, entries) if d not in draws]


def channel_draws(problem, entries: Iterable) -> list[str]:
    """The solver entries whose channel loses messages with draws from the problem's seed: a
    distributed backend's channel is the problem's ``[communication]`` under its ``channel``
    setting (:class:`qpbench.core.channel.ChannelSettings` merged left to right, the solver's
    keys win), so a setting with ``loss > 0`` and no ``seed`` of its own draws its losses from
    ``communication.seed``, the problem's seed by default; without the section the seed is
    :data:`qpbench.core.channel.CHANNEL_DEFAULTS`' (0), which no problem seed changes."""
    section = problem.communication
    if section is None:
        return []
    draws = []
    for entry in entries:
        given = entry.settings.get("channel")
        if not isinstance(given, dict) or "seed" in given or not given.get("loss"):
            continue  # (a loss of the problem's own is the problem's draw, seed_draws)
        if section.seed == problem.seed:
            draws.append(f"{entry.label}: channel.loss > 0")
    return draws


def _resolve(cell: Cell):
    """The cell's problem and solver entries, with every backend created once."""

    problem = load_problem(cell.problem, _cell_overrides(cell))
    entries = resolve_solvers(cell.solvers, problem)
    return problem, entries, [entry.create() for entry in entries]


def solver_content(entries, backends) -> list[dict[str, Any]]:
    """What a cell's fingerprint records of its solvers: each entry's label, backend, full
    settings (defaults filled in) and version (:func:`qpbench.backends.backend_version`)."""
    return [
        {"label": e.label, "backend": e.backend, "settings": b.settings, "version": backend_version(b)}
        for e, b in zip(entries, backends)
    ]


def fingerprint_of(
    problem_hash: str, solvers: list[dict[str, Any]], noise: dict[str, Any] | None, groups: tuple[str, ...] = ()
) -> str:
    """SHA-256 of the canonical JSON of qpbench's version, the resolved problem's hash, the
    solvers' :func:`solver_content`, the noise setting and the settings groups (when any)."""
    content = {"qpbench": __version__, "problem_hash": problem_hash, "solvers": solvers, "noise": noise}
    if groups:
        content["settings_groups"] = list(groups)
    text = json.dumps(content, sort_keys=True, separators=(",", ":"), default=repr)
    return hashlib.sha256(text.encode()).hexdigest()


def fingerprint(problem, entries, backends, noise: dict[str, Any] | None, groups: tuple[str, ...] = ()) -> str:
    """SHA-256 of what determines a cell's result: the resolved problem's hash, each solver's
    label, backend, full settings (defaults filled in) and version, the noise setting, the
    settings groups and qpbench's version. File paths are not part of it."""
    return fingerprint_of(problem.hash, solver_content(entries, backends), noise, groups)


class Planner:
    """What planning a sweep reads once, however many cells share it: each problem file's table
    (:func:`qpbench.spec.problem.read_problem_table`), and each solver configuration's entries
    per problem name and limits, with every backend created and versioned once
    (:func:`solver_content`). A cell then costs the validation of its problem under its overrides;
    planning is linear in the cells with no backend created per cell."""

    def __init__(self) -> None:
        self.tables: dict[str, tuple[dict[str, Any], str, Path | None]] = {}
        #: each problem file's validated sections, shared by its cells (a section validated once
        #: for each distinct input: :class:`qpbench.spec.problem.SectionCache`)
        self.sections: dict[str, SectionCache] = {}
        self.solvers: dict[tuple[str, str, bool], tuple[list, list[dict[str, Any]]]] = {}
        #: backends created (one per solver entry and problem its settings differ for)
        self.created = 0

    def problem(self, cell: Cell):
        """The cell's problem, validated under its overrides, seed and noise."""
        if cell.problem not in self.tables:
            self.tables[cell.problem] = read_problem_table(cell.problem)
            self.sections[cell.problem] = SectionCache()
        raw, source, base_dir = self.tables[cell.problem]
        return problem_from_dict(raw, source, _cell_overrides(cell), base_dir, self.sections[cell.problem])

    def entries(self, spec: str, problem) -> tuple[list, list[dict[str, Any]]]:
        """The solver entries of ``spec`` for ``problem`` and their :func:`solver_content`."""
        key = (spec, problem.name, problem.limits is not None)
        if key not in self.solvers:
            entries = resolve_solvers(spec, problem)
            backends = [entry.create() for entry in entries]
            self.created += len(backends)
            self.solvers[key] = (entries, solver_content(entries, backends))
        return self.solvers[key]


def _distribution(backend: str) -> tuple[str, str | None] | None:
    """The distribution (name, version) that registers ``backend``'s entry point."""

    family = backend.partition(":")[0]
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        if ep.name == family and ep.dist is not None:
            return ep.dist.name, ep.dist.version
    return None


def _read_sweep_file(path: Path) -> dict[str, Any]:
    """The TOML table of the sweep file ``path`` (UTF-8), with only the keys a sweep has; a
    :class:`SweepFileError` naming the file otherwise."""
    if not path.is_file():
        raise SweepFileError(f"{path}: no such sweep file")
    try:
        raw = tomllib.loads(read_utf8(path))
    except NotUTF8Error as exc:
        raise SweepFileError(str(exc)) from None
    except tomllib.TOMLDecodeError as exc:
        raise SweepFileError(f"{path}: is not valid TOML: {exc}") from None
    known = {"name", "problems", "solvers", "seeds", "overrides", "noise", "description", "settings_groups"}
    unknown = set(raw) - known
    if unknown:
        raise SweepFileError(f"{path}: unknown key(s) {sorted(unknown)}; known: {sorted(known)}")
    return raw


def _plan(path: Path, problems, solvers, noises, seeds, overrides, groups) -> tuple[list[Cell], dict, dict, list[str]]:
    """The cells of the cross product (each with its fingerprint; a seed that cannot change its
    cell repeats the first seed's, :attr:`Cell.same_as`), the solvers' versions, the
    distributions that provide them and the warnings (:class:`Planner`: linear in the cells)."""
    cells, versions, distributions, warnings, warned, planner = [], {}, {}, [], {}, Planner()
    for p, s, n, seed in itertools.product(problems, solvers, noises, seeds):
        cell = Cell(p, s, seed, n, overrides)
        problem = planner.problem(cell)
        entries, content = planner.entries(s, problem)
        key, same_as, found = (
            (p, s, json.dumps(n, sort_keys=True)),
            "",
            fingerprint_of(problem.hash, content, n, groups),
        )
        if len(seeds) > 1 and not seed_draws(problem, entries):
            if key not in warned:
                warned[key] = Cell(p, s, seed, n, overrides, found, groups=groups).id
                warnings.append(_repeat_warning(path, seeds, problem.name, s, n))
            else:
                same_as = warned[key]
        noise_seed = None if problem.spec.noise is None else problem.spec.noise.seed
        cells.append(Cell(p, s, seed, n, overrides, found, same_as, groups, problem.hash, noise_seed))
        for entry, solver in zip(entries, content):
            if entry.backend not in versions:
                dist = _distribution(entry.backend)
                if dist:
                    distributions[dist[0]] = dist[1]
            versions[entry.backend] = solver["version"]
    return cells, versions, distributions, warnings


def load_sweep(
    path: str | Path, overrides: list[str] | tuple[str, ...] = (), settings_groups: str | None = None
) -> Sweep:
    """Read and validate a sweep file; resolve every cell's problem and solvers (so a bad one
    fails here, before any work) and compute its fingerprint. ``overrides`` (``qpbench sweep
    --set``) apply to every cell after the file's own ``overrides``; ``settings_groups``
    (``qpbench sweep --settings-groups``, comma-separated) replaces the file's ``settings_groups``
    (a list of names): each cell then runs its open loop too and reports qpbenchmark's metrics
    per group (:func:`cell_groups`).

    Where the seeds of the file cannot change a cell (its problem draws nothing from the seed,
    :func:`seed_draws`), the cell of the first seed runs and the others repeat its result
    (:attr:`Cell.same_as`), and :attr:`Sweep.warnings` says so."""
    path = Path(path)
    raw = _read_sweep_file(path)

    def strings(key: str, required: bool = True) -> list[str]:
        value = raw.get(key, [] if not required else None)
        if not isinstance(value, list) or (required and not value) or not all(isinstance(v, str) for v in value):
            raise SweepFileError(f"{path}: field '{key}' must be a non-empty list of strings")
        return value

    problems, solvers = strings("problems"), strings("solvers")
    for spec in solvers:  # no code from a data file (qpbench.backends.plugins)
        for name in spec.split(","):
            refuse_code(name.strip(), f"{path}: field 'solvers'")
    overrides = tuple(strings("overrides", required=False)) + tuple(overrides)
    groups = _groups(path, raw, settings_groups)
    seeds = raw.get("seeds", [0])
    if (
        not isinstance(seeds, list)
        or not seeds
        or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds)
    ):
        raise SweepFileError(f"{path}: field 'seeds' must be a non-empty list of non-negative integers")
    noises = raw.get("noise", [None])
    if not isinstance(noises, list) or not all(n is None or isinstance(n, dict) for n in noises):
        raise SweepFileError(f"{path}: field 'noise' must be a list of [[noise]] tables")
    base = path.parent.resolve()
    problems = [str(base / p) if p.endswith(".toml") and not Path(p).is_absolute() else p for p in problems]
    solvers = [str(base / s) if s.endswith(".toml") and not Path(s).is_absolute() else s for s in solvers]
    cells, versions, distributions, warnings = _plan(path, problems, solvers, noises, seeds, overrides, groups)
    duplicates = len(cells) - len({c.id for c in cells})
    if duplicates:
        raise SweepFileError(
            f"{path}: {duplicates} cell(s) repeat another cell exactly (same problem, "
            "solvers, seed and noise); list each problem, configuration, seed and noise once"
        )
    name = raw.get("name", path.stem)
    unsafe = name_problem(name)  # the name is a folder of reports/ (reports/sweep-<name>)
    if unsafe is not None:
        where = "field 'name'" if "name" in raw else "its file name (the default of field 'name')"
        raise SweepFileError(f"{path}: {where}: {unsafe}")
    return Sweep(
        name,
        cells,
        str(path.resolve()),
        raw,
        {"solvers": versions, "distributions": distributions},
        warnings=warnings,
    )


def _groups(path: Path, raw: dict[str, Any], given: str | None) -> tuple[str, ...]:
    """The settings groups of a sweep: ``given`` (``--settings-groups``) or the file's
    ``settings_groups``, with ``default`` first (:func:`qpbench.apps.settings_groups.parse_groups`);
    empty when neither names any."""
    listed = raw.get("settings_groups", [])
    if not isinstance(listed, list) or not all(isinstance(g, str) for g in listed):
        raise SweepFileError(f"{path}: field 'settings_groups' must be a list of group names, got {listed!r}")
    text = given if given is not None else ",".join(listed)
    if not text.strip():
        return ()
    try:
        return parse_groups(text)
    except QPBenchError as exc:
        where = "--settings-groups" if given is not None else f"{path}: field 'settings_groups'"
        raise SweepFileError(f"{where}: {str(exc).split(': ', 1)[-1]}") from None


def cell_groups(table: pd.DataFrame, rows: list[dict[str, Any]]) -> pd.DataFrame:
    """The closed-loop ``table`` with, per settings group ``g`` of ``rows``
    (:func:`qpbench.apps.settings_groups.rows_of`), the columns ``g_success_rate`` (%),
    ``g_shgeom_time_s`` and ``g_steps`` of each solver's open-loop replay: its warm replay where
    it warm starts (each solver at its best), else its only one."""
    table = table.copy()
    for group in dict.fromkeys(r["group"] for r in rows):
        found = {}
        for row in rows:
            if row["group"] == group and not row["solver"].endswith(" (cold)"):
                found[row["solver"].removesuffix(" (warm)")] = row
        for figure in ("success_rate", "shgeom_time_s", "steps"):
            table[f"{group}_{figure}"] = [found.get(label, {}).get(figure, np.nan) for label in table["solver"]]
    return table


def _repeat_warning(path: Path, seeds: list[int], problem: str, solvers: str, noise) -> str:
    return (
        f"{path}: seeds {seeds} cannot change the cells of {problem} x {solvers}"
        + (f" with noise {noise}" if noise else "")
        + " (the problem draws nothing from its seed: no random initial configuration, graph, noise or "
        f"loss, nor a measured latency); the cell of seed {seeds[0]} runs once and the other seeds' cells record its result "
        "(results.csv's same_as names the cell run)"
    )


def _cell_overrides(cell: Cell) -> list[str]:
    overrides = list(cell.overrides) + [f"seed={cell.seed}"]
    if cell.noise:
        for key, value in cell.noise.items():
            overrides.append(f"noise.{key}={json.dumps(value)}")
    return overrides


def _base_row(cell: Cell) -> dict[str, Any]:
    return {
        "cell": cell.id,
        "problem_spec": cell.problem,
        "solvers_spec": cell.solvers,
        "seed": cell.seed,
        "noise": json.dumps(cell.noise) if cell.noise else "",
    }


def _cell_row(cell: Cell, status: str, reason: str, **extra: Any) -> dict[str, Any]:
    return {**_base_row(cell), "status": status, "reason": reason, **extra}


def run_cell(cell: Cell) -> list[dict[str, Any]]:
    """Run one cell (every solver of its configuration in closed loop); return its summary rows.

    Never raises but on ``KeyboardInterrupt``: any other exception (``SystemExit`` from a backend
    included) becomes one ``cell-failed`` row with the exception and a short traceback. Each row
    records the seeds of every random draw: ``seed`` (initial configurations, random graphs) and
    ``noise_seed`` (the noise samples; empty without noise)."""
    base = _base_row(cell)
    try:
        with threadpool_limits(limits=1):
            problem, entries, backends = _resolve(cell)
            found = fingerprint(problem, entries, backends, cell.noise, cell.groups)
            if cell.key and found != cell.key:
                return [
                    _cell_row(
                        cell,
                        CELL_FAILED,
                        f"the cell's inputs changed since the sweep was loaded (fingerprint {found[:16]}, "
                        f"expected {cell.key[:16]}): a problem or solver file was edited, or this worker "
                        "runs other versions of qpbench or a solver; load the sweep again",
                    )
                ]
            mode, groups = ("both", cell.groups) if cell.groups else ("closed-loop", ("default",))
            spec = RunSpec(
                problem, tuple(entries), mode, threads=1, theory=False, limit_costs=False, settings_groups=groups
            )
            result = execute(spec, say=lambda message: None)
            table = cell_groups(result.summary, result.settings_groups) if cell.groups else result.summary
        table.insert(0, "problem_hash", problem.hash)
        table.insert(1, "noise_seed", None if problem.spec.noise is None else problem.spec.noise.seed)
        return [{**base, **row} for row in table.to_dict("records")]
    except KeyboardInterrupt:
        raise
    except BaseException as exc:  # noqa: BLE001 - a failing cell is recorded, not fatal
        return [_cell_row(cell, CELL_FAILED, f"{type(exc).__name__}: {exc}", traceback=traceback.format_exc(limit=5))]


def _cells_dir(out: Path) -> Path:
    return out / "cells"


def _read_cell(path: Path, cell: Cell) -> pd.DataFrame:
    """A stored cell's rows; raises :class:`SweepFileError` naming the file if it is empty,
    unreadable or not this cell's."""
    try:
        frame = pd.read_csv(path)
    except (pd.errors.EmptyDataError, pd.errors.ParserError, UnicodeDecodeError, OSError) as exc:
        raise SweepFileError(f"{path}: is not a readable cell file ({type(exc).__name__}: {exc})") from None
    missing = {"cell", "solver", "status"} - set(frame.columns)
    if missing:
        raise SweepFileError(f"{path}: is not a cell file: no column(s) {sorted(missing)}")
    if not len(frame) or not (frame["cell"].astype(str) == cell.id).all():
        raise SweepFileError(f"{path}: does not hold the rows of cell {cell.id}")
    return frame


def _read_failed(path: Path, cell: Cell) -> dict[str, Any]:
    try:
        row = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError, OSError, RecursionError) as exc:
        raise SweepFileError(f"{path}: is not a readable failed-cell record ({type(exc).__name__}: {exc})") from None
    if not isinstance(row, dict) or row.get("status") != CELL_FAILED or row.get("cell") != cell.id:
        raise SweepFileError(f"{path}: is not the failed-cell record of cell {cell.id}")
    return row


def _stored(out: Path, cell: Cell, strict: bool) -> pd.DataFrame | None:
    """The cell's stored rows, or None when it has none. A corrupt file raises when ``strict``,
    else is reported (the cell counts as not run)."""
    for path, read in (
        (_cells_dir(out) / f"{cell.id}.csv", _read_cell),
        (_cells_dir(out) / f"{cell.id}.failed.json", _read_failed),
    ):
        if not path.exists():
            continue
        try:
            found = read(path, cell)
        except SweepFileError as exc:
            if strict:
                raise SweepFileError(f"{exc}; run `qpbench sweep` on this sweep again to recompute the cell") from None
            _warn(f"{exc}; the cell is run again")
            continue
        return found if isinstance(found, pd.DataFrame) else pd.DataFrame([found])
    return None


def _done(out: Path, cell: Cell, warn: bool = True) -> bool:
    path = _cells_dir(out) / f"{cell.id}.csv"
    if not path.exists():
        return False
    try:
        _read_cell(path, cell)
    except SweepFileError as exc:
        if warn:
            _warn(f"{exc}; the cell is run again")
        return False
    return True


def pending_cells(sweep: Sweep, out: Path) -> list[Cell]:
    """The cells with no valid result file yet (failed cells and corrupt files count as
    pending; each corrupt file is reported on stderr), but those that repeat another cell's
    result (:attr:`Cell.same_as`: they are never run)."""
    return [c for c in sweep.cells if not c.same_as and not _done(Path(out), c)]


def _store(out: Path, cell: Cell, rows: list[dict[str, Any]]) -> None:
    frame = pd.DataFrame(rows)
    failed = _cells_dir(out) / f"{cell.id}.failed.json"
    if len(rows) == 1 and rows[0].get("status") == CELL_FAILED:
        write_text(failed, json.dumps(rows[0], indent=2, default=str) + "\n")
        return
    write_with(_cells_dir(out) / f"{cell.id}.csv", lambda tmp: frame.to_csv(tmp, index=False, float_format="%.17g"))
    failed.unlink(missing_ok=True)


def _crash_rows(cell: Cell, reason: str) -> list[dict[str, Any]]:
    return [_cell_row(cell, CELL_FAILED, reason)]


#: The types a value of a result row may have (what a summary table and its CSV hold).
ROW_VALUES = (str, int, float, bool, type(None), np.integer, np.floating, np.bool_)


def checked_rows(cell: Cell, rows: Any) -> list[dict[str, Any]]:
    """``rows`` if they are a well-formed result of ``cell``, else its ``cell-failed`` row saying
    what is wrong. Well-formed: a non-empty list of dicts with text keys and plain values
    (:data:`ROW_VALUES`), each of this cell (``cell`` is its id), either its one ``cell-failed``
    row with a text ``reason`` or rows each with a text ``solver`` and ``status``. Rows from a
    Dask cluster are unpickled from the network: this is what is believed of them."""

    def wrong(reason: str) -> list[dict[str, Any]]:
        return _crash_rows(cell, f"the cell's result is malformed ({reason}); it is not recorded")

    if not isinstance(rows, list) or not rows:
        return wrong(f"a {type(rows).__name__}{' (empty)' if isinstance(rows, list) else ''}, not a list of rows")
    for i, row in enumerate(rows):
        if not isinstance(row, dict):
            return wrong(f"row {i} is a {type(row).__name__}, not a dict")
        for key, value in row.items():
            if not isinstance(key, str):
                return wrong(f"row {i} has the key {key!r}, not a column name")
            if not isinstance(value, ROW_VALUES):
                return wrong(f"row {i} column {key!r} is a {type(value).__name__}, not a plain value")
        if row.get("cell") != cell.id:
            return wrong(f"row {i} is of cell {row.get('cell')!r}, not {cell.id!r}")
        if not isinstance(row.get("status"), str):
            return wrong(f"row {i} has no status")
    if rows[0]["status"] == CELL_FAILED:
        if len(rows) != 1 or not isinstance(rows[0].get("reason"), str):
            return wrong("a cell-failed result is one row with its reason")
        return rows
    for i, row in enumerate(rows):
        if row["status"] in CELL_STATUSES or not isinstance(row.get("solver"), str):
            return wrong(f"row {i} has the status {row['status']!r} or no solver")
    return rows


def _dask_client(workers: int | None, scheduler: str | None, connect_timeout: float):

    if scheduler:
        try:
            return Client(scheduler, timeout=connect_timeout), None
        except Exception as exc:  # noqa: BLE001 - OSError, TimeoutError, ValueError for a bad address
            raise SweepError(
                f"cannot reach the Dask scheduler at {scheduler} within {connect_timeout:g} s "
                f"({type(exc).__name__}: {exc}); check the address and port, start a scheduler there "
                f"(`dask scheduler`, then `dask worker {scheduler}` on each machine), or leave out "
                "--scheduler to run on a local cluster"
            ) from None
    # A task whose worker dies is not retried on another (the default retries it 3 times,
    # killing a worker each time): it fails its cell.
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        cluster = LocalCluster(
            n_workers=workers or os.cpu_count(), threads_per_worker=1, processes=True, dashboard_address=None
        )
    return Client(cluster), cluster


def installed_versions(distributions: list[str]) -> dict[str, str | None]:
    """qpbench's version and each of ``distributions``' as installed where this runs (a Dask
    worker's, through ``Client.run``); None for one that is not installed."""
    found: dict[str, str | None] = {"qpbench": __version__}
    for dist in distributions:
        try:
            found[dist] = distribution_version(dist)
        except PackageNotFoundError:
            found[dist] = None
    return found


def check_worker_versions(client, distributions: list[str]) -> None:
    """Refuse a Dask cluster whose workers run another qpbench, or another version of a
    distribution that provides the sweep's backends (the plugins), than this client: each cell's
    fingerprint names the client's versions. A :class:`SweepError` names the worker, the
    distribution and both versions."""
    mine = installed_versions(distributions)
    try:
        theirs = client.run(installed_versions, distributions)
    except Exception as exc:  # noqa: BLE001 - a worker without qpbench cannot unpickle the call
        raise SweepError(
            f"the Dask workers cannot report their versions ({type(exc).__name__}: {exc}); install qpbench "
            f"{__version__} and the plugins of the sweep on every worker (docs/clusters.md)"
        ) from None
    for address, found in sorted(theirs.items()):
        differ = [
            f"{dist} {found.get(dist) or 'not installed'} on the worker, {want or 'not installed'} here"
            for dist, want in mine.items()
            if found.get(dist) != want
        ]
        if differ:
            raise SweepError(
                f"the Dask worker {address} runs other versions than this client: {'; '.join(differ)}; install the "
                "same qpbench and plugins on every worker (docs/clusters.md)"
            )


def _execute(
    cells: list[Cell],
    executor: str,
    workers: int | None,
    scheduler: str | None,
    connect_timeout: float = CONNECT_TIMEOUT,
    distributions: list[str] | None = None,
    say: Callable[[str], None] = lambda message: None,
) -> Iterable[tuple[Cell, list]]:
    if executor == "inprocess":
        for cell in cells:
            yield cell, checked_rows(cell, run_cell(cell))
        return
    if executor == "processes":
        for cell, rows in WorkerPool(run_cell, workers).imap_unordered(cells):
            if isinstance(rows, WorkerCrash):
                rows = _crash_rows(cell, f"{rows.reason} while running the cell (a crash in native code?)")
            yield cell, checked_rows(cell, rows)
        return

    client, cluster = _dask_client(workers, scheduler, connect_timeout)
    queue, running = deque(cells), {}
    finished = as_completed()
    try:
        check_worker_versions(client, sorted(distributions or []))
        if scheduler:
            say(
                f"qpbench: connected to {scheduler}: {len(client.nthreads())} worker(s); dashboard {client.dashboard_link}"
            )
        while queue or running:
            # No more cells in flight than the cluster has threads: a worker that dies then takes
            # no queued cell with it.
            capacity = max(1, sum(client.nthreads().values()))
            while queue and len(running) < capacity:
                cell = queue.popleft()
                future = client.submit(run_cell, cell, pure=False)
                running[future] = cell
                finished.add(future)
            future = next(finished)
            cell = running.pop(future)
            try:
                rows = future.result()
            except Exception as exc:  # noqa: BLE001 - KilledWorker, a lost worker, a deserialisation error
                rows = _crash_rows(cell, f"{type(exc).__name__}: {exc}")
            yield cell, checked_rows(cell, rows)
    finally:
        try:
            client.cancel(list(running))
        except Exception:  # noqa: BLE001 - closing must go on
            pass
        client.close()
        if cluster is not None:
            cluster.close()


def run_sweep(
    sweep: Sweep,
    out: str | Path,
    executor: str = "processes",
    workers: int | None = None,
    scheduler: str | None = None,
    on_cell: Callable[[Cell], None] | None = None,
    limit: int | None = None,
    cells: list[Cell] | None = None,
    connect_timeout: float = CONNECT_TIMEOUT,
    force: bool = False,
    say: Callable[[str], None] = lambda message: None,
) -> pd.DataFrame:
    """Run the pending cells of ``sweep`` (``cells`` when given, at most ``limit``), storing each
    as it finishes; then write the results, the manifest and the report. Returns ``results.csv``'s
    table. On ``KeyboardInterrupt`` the cells not finished are not started or are stopped, the
    files are written with them marked ``interrupted``, and :class:`SweepInterrupted` is raised.
    An ``out`` that holds a committed reference report
    (:func:`qpbench.engine.rundir.reference_report`) is refused unless ``force``."""
    if executor not in EXECUTORS:
        raise SweepFileError(f"unknown executor {executor!r}; known: {list(EXECUTORS)}")
    out = Path(out)
    refuse_reference_report(out, force)
    try:
        _cells_dir(out).mkdir(parents=True, exist_ok=True)
        probe = _cells_dir(out) / ".qpbench-write-check"
        write_text(probe, "")
        probe.unlink()
    except OSError as exc:
        raise SweepError(f"{out}: cannot write the sweep's results there ({exc}); choose another --out") from None
    todo = pending_cells(sweep, out) if cells is None else [c for c in cells if not c.same_as]
    if limit is not None:
        todo = todo[:limit]
    dists = sorted(d for d in sweep.versions.get("distributions", {}) if d != "qpbench")
    running = _execute(todo, executor, workers, scheduler, connect_timeout, dists, say)
    # what the cells ran on (sweep.json): one process, the worker count, or the scheduler
    where = 1 if executor == "inprocess" else (scheduler if scheduler is not None else (workers or os.cpu_count()))
    try:
        for cell, rows in running:
            _store(out, cell, rows)
            if on_cell:
                on_cell(cell)
    except KeyboardInterrupt:
        running.close()  # stops the workers and cancels the cells not finished
        raise SweepInterrupted(finish(sweep, out, executor, interrupted=True, workers=where)) from None
    return finish(sweep, out, executor, workers=where)


def collect(sweep: Sweep, out: Path, strict: bool = False, missing: str = PENDING) -> pd.DataFrame:
    """Every cell's rows in the sweep's cell order: its results, its failure, or one row with
    status ``missing`` (``pending`` or ``interrupted``) when it has neither. A corrupt cell file
    raises :class:`SweepFileError` when ``strict``, else is reported and counts as missing."""
    frames, by_id = [], {c.id: c for c in sweep.cells}
    for cell in sweep.cells:
        stored = _stored(Path(out), cell, strict) if not cell.same_as else _repeated(out, cell, by_id, strict)
        frames.append(
            stored
            if stored is not None
            else pd.DataFrame(
                [
                    _cell_row(
                        cell,
                        missing,
                        "the sweep was interrupted before this cell finished"
                        if missing == INTERRUPTED
                        else "not run yet",
                    )
                ]
            )
        )
    return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()


def _repeated(out: Path, cell: Cell, by_id: dict[str, Cell], strict: bool) -> pd.DataFrame | None:
    """The rows of the cell ``cell`` repeats (:attr:`Cell.same_as`), as read back (the same
    values and types: its problem, solvers and noise are that cell's), with this cell's own
    ``cell``, ``seed``, ``problem_hash`` and ``noise_seed`` (:attr:`Cell.problem_hash`, where the
    rows have them; a manifest from before keeps the source's) and ``same_as`` naming the cell
    that ran; None while that cell has none."""
    source = by_id.get(cell.same_as)
    stored = None if source is None else _stored(Path(out), source, strict)
    if stored is None:
        return None
    stored = stored.copy()
    stored["cell"], stored["seed"] = cell.id, cell.seed
    if cell.problem_hash and "problem_hash" in stored.columns:
        stored["problem_hash"] = cell.problem_hash
    if cell.noise_seed is not None and "noise_seed" in stored.columns:
        stored["noise_seed"] = cell.noise_seed
    stored["same_as"] = cell.same_as
    return stored


def manifest_path(out: str | Path) -> Path:
    return Path(out) / "sweep.json"


#: the fields of ``sweep.json`` that describe where the sweep ran (kept as they are by a re-render)
ENVIRONMENT_FIELDS = ("qpbench", "packages", "threads", "blas", "machine")


def finish(
    sweep: Sweep,
    out: Path,
    executor: str,
    interrupted: bool = False,
    strict: bool = False,
    environment: dict[str, Any] | None = None,
    workers: int | str | None = None,
) -> pd.DataFrame:
    """Write ``results.csv``, ``sweep.json`` and ``report.md`` from the stored cells
    (``workers``: the processes or Dask workers the cells ran on, or the scheduler's address;
    recorded in ``sweep.json``).

    ``environment``: the :data:`ENVIRONMENT_FIELDS` of the run the cells came from, which a
    re-render (:func:`rerender`) keeps; by default those of this process (a sweep being run)."""

    if environment is None:
        environment = {
            "qpbench": __version__,
            "packages": package_versions(tuple(sweep.versions.get("distributions", {}))),
            "threads": 1,
            "blas": blas_threads(),
            "machine": machine(),
        }

    out = Path(out)
    results = collect(sweep, out, strict=strict, missing=INTERRUPTED if interrupted else PENDING)
    write_with(out / "results.csv", lambda tmp: results.to_csv(tmp, index=False, float_format="%.17g"))
    state = results.groupby("cell", sort=False)["status"].first() if len(results) else pd.Series(dtype=str)
    counts = count(results)
    manifest = {
        "name": sweep.name,
        "source": sweep.source,
        "spec": sweep.spec,
        "executor": executor,
        "workers": workers,
        "state": "interrupted" if interrupted else ("complete" if counts.pending == 0 else "partial"),
        "counts": asdict(counts),
        "qpbench": environment["qpbench"],
        "cells": [
            asdict(c)
            | {
                "id": c.id,
                "done": state.get(c.id) not in CELL_STATUSES,
                "state": state.get(c.id) if state.get(c.id) in CELL_STATUSES else "done",
            }
            for c in sweep.cells
        ],
        "seeds": "each cell's `seed` drives its random draws (initial configurations, random graphs); "
        "`noise_seed` in results.csv its noise samples",
        "solvers": sweep.versions.get("solvers", {}),
        "distributions": sweep.versions.get("distributions", {}),
        **{name: environment[name] for name in ENVIRONMENT_FIELDS if name != "qpbench"},
    }
    write_text(manifest_path(out), json.dumps(manifest, indent=2, default=str) + "\n")
    write_text(out / "report.md", render_sweep(sweep.name, results, out))
    return results


def load_sweep_dir(path: str | Path) -> tuple[Sweep, dict[str, Any]]:
    """The sweep of an output directory, from its ``sweep.json``, and the manifest itself;
    raises :class:`SweepFileError` naming the file when it is missing or malformed."""
    target = manifest_path(path)
    try:
        manifest = json.loads(target.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SweepFileError(f"{target}: no such file; is {path} the output directory of a qpbench sweep?") from None
    except (json.JSONDecodeError, UnicodeDecodeError, OSError, RecursionError) as exc:
        raise SweepFileError(
            f"{target}: is not a readable sweep manifest ({type(exc).__name__}: {exc}); "
            "run `qpbench sweep` on the sweep file again to rewrite it"
        ) from None
    try:
        cells = [
            Cell(
                c["problem"],
                c["solvers"],
                int(c["seed"]),
                c["noise"],
                tuple(c["overrides"]),
                c["key"],
                c.get("same_as", ""),
                tuple(c.get("groups", ())),
                str(c.get("problem_hash", "")),
                None if c.get("noise_seed") is None else int(c["noise_seed"]),
            )
            for c in manifest["cells"]
        ]
        versions = {"solvers": manifest.get("solvers", {}), "distributions": manifest.get("distributions", {})}
        sweep = Sweep(manifest["name"], cells, manifest["source"], manifest["spec"], versions)
        for cell in cells:
            if not cell.key:
                raise KeyError("key")
    except (KeyError, TypeError, ValueError) as exc:
        raise SweepFileError(
            f"{target}: is not a sweep manifest of this qpbench (field {exc} missing or "
            "malformed); run `qpbench sweep` on the sweep file again to rewrite it"
        ) from None
    return sweep, manifest


def rerender(path: str | Path) -> Path:
    """``qpbench report DIR`` on a sweep directory: rewrite its results, manifest and report from
    the stored cells, keeping the environment the sweep recorded (versions, BLAS, machine: those
    of the run, not of the re-render). A corrupt cell file is an error naming the file."""
    sweep, manifest = load_sweep_dir(path)
    recorded = all(name in manifest for name in ENVIRONMENT_FIELDS)
    finish(
        sweep,
        Path(path),
        manifest.get("executor", "?"),
        interrupted=manifest.get("state") == "interrupted",
        strict=True,
        environment={name: manifest[name] for name in ENVIRONMENT_FIELDS} if recorded else None,
        workers=manifest.get("workers"),
    )
    return Path(path) / "report.md"
