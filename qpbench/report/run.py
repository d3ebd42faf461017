"""The outputs of a run and their rendering into ``report.md``.

A run directory holds the raw records and the tables (written atomically, each file whole or
absent):

- ``summary.csv`` (closed loop, one row per solver, from every step), ``steps.parquet`` (the
  team's per-step scalars, every step) and ``arms.parquet`` (per step and arm, at the kept steps:
  :func:`qpbench.core.records.kept_steps`);
- ``open_loop.csv`` (one row per solver and warm/cold mode) and ``open_loop.parquet`` (per step);
  docs/outputs.md says what each holds and how big it is;
- ``theory.csv`` (noisy problems: predicted against measured residuals);
- ``run.json`` (problem, hash, seed, versions, machine, threads, timer overhead, warm-up).

:func:`render` draws the figures and writes ``report.md`` from those files alone, so
``qpbench report DIR`` re-renders a report without re-running anything.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import string
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from qpbench.analysis.binding import active_shares, rollout_activity
from qpbench.analysis.infeasibility import closed_loop_stop
from qpbench.analysis.metrics import (
    RANK_TOLERANCE,
    REALTIME_COLUMNS,
    SOLUTION_TOLERANCE,
    open_loop_summary,
    summarize,
    verdict_columns,
)
from qpbench.analysis.theory import GAUSSIAN_CONFIDENCE
from qpbench.analysis.timing import TIMING_COLUMNS
from qpbench.analysis.verdict import REFERENCE_SOLVERS, Evidence
from qpbench.analysis.violations import trajectory_violations
from qpbench.core.atomic import write_text, write_with
from qpbench.core.environment import machine, machine_load, package_versions
from qpbench.core.errors import RecordFileError
from qpbench.core.heap import frozen, release
from qpbench.core.records import (
    Rollout,
    arms_table,
    kept_rollout,
    replay_table,
    rollout_from_frame,
    rollout_schemas,
    team_table,
    write_tables,
)
from qpbench.core.robot import team_joint_limits
from qpbench.core.version import __version__
from qpbench.engine.rundir import check_files, file_digests
from qpbench.model.arms import build_arms
from qpbench.model.limits import stacked_limits
from qpbench.report.collision import collision_section
from qpbench.report.distributed import run_section  # the distributed solvers' theory table, when any ran
from qpbench.report.explanations import explanation_lines
from qpbench.report.figures import (
    accuracy_runtime_figure,
    performance_figure,
    point_to_point_figure,
    runtime_ecdf_figure,
    tracking_figure,
)
from qpbench.report.limits import limits_section
from qpbench.report.markdown import markdown_table
from qpbench.report.open_loop import settings_groups_section
from qpbench.report.timing import latency_timeline_figure, timing_lines
from qpbench.report.warm_start import warm_start_section
from qpbench.spec.problem import Problem

#: The limit types of the summary's ``<type>_violation_max`` (in the limit's unit) and ``_rel`` columns.
VIOLATION_TYPES = ("position", "velocity", "acceleration", "torque")

#: A rollout's runtime columns (microseconds; iterations per step): the closed loop's runtime
#: table and :data:`SUMMARY_COLUMNS` share them.
RUNTIME_COLUMNS = [
    "solve_time_median_us",
    "solve_time_p95_us",
    "solve_time_p99_us",
    "solve_time_max_us",
    "iterations_mean",
    "setup_time_us",
    "build_time_median_us",
]

SUMMARY_COLUMNS = [
    "problem",
    "solver",
    "status",
    "failed_step",
    "success",
    "steps_solved",
    "tracking_error_max",
    "tracking_error_rms",
    "tracking_error_final",
    "task_residual_median",
    "task_residual_max",
    "consensus_error_max",
    "joint_drift_max",
    "qd_norm_max",
    "qd_norm_rms",
    "qdd_norm_max",
    "qdd_norm_rms",
    "qdd_rms",
    *RUNTIME_COLUMNS,
    "reason",
    "warnings",
    "plant",
    "saturation_fraction",
    "saturated_steps",
    "torque_max",  # qpbench.analysis.metrics.plant_summary
    "torque_rms",
    "infeasibility",  # hard limited tasks: qpbench.analysis.infeasibility.closed_loop_stop
    *REALTIME_COLUMNS,  # qpbench.analysis.metrics.realtime_summary
    *TIMING_COLUMNS,  # qpbench.analysis.timing.timing_summary
    "limit_violation_steps",  # problems with limits: qpbench.analysis.violations.trajectory_violations
    # the verdict (qpbench.analysis.verdict) and the worst violation per limit type (absolute, relative)
    "verdict",
    "verdict_reason",
    "worst_violation",
    *(f"{kind}_violation_{measure}" for kind in VIOLATION_TYPES for measure in ("max", "rel")),
    # limited problems: the share of steps each limit type binds (qpbench.analysis.binding)
    "position_active",
    "velocity_active",
    "acceleration_active",
    "torque_active",
]
TIMING_COLUMNS = ("solve_time_us", "convert_time_us", "build_time_us")


@dataclass
class RolloutRecord:
    """A finished closed-loop rollout as a run with an output directory keeps it (docs/outputs.md),
    made from every step when it finishes (:meth:`of`), so that the run lets go of its arrays of
    every step (44 MB a rollout on the pentagram) before the next rollout starts.

    Attributes:
        rollout: the rollout at its kept steps (:func:`qpbench.core.records.kept_rollout`: what
            ``arms.parquet`` holds of it; every step at ``record_every = 1``).
        team: its team table at every step (:func:`qpbench.core.records.team_table`: its rows of
            ``steps.parquet``), until it is written (None after: the run lets go of it).
        row: its summary row from every step (:func:`summary_row`: the verdict judged without the
            reference loop).
        evidence: what its verdict reads of every step (:class:`qpbench.analysis.verdict.Evidence`),
            judged again by :func:`summary_frame` once the run's reference loop is known.
    """

    rollout: Rollout
    team: pa.Table | None
    row: dict[str, Any]
    evidence: Evidence

    @classmethod
    def of(cls, problem: Problem, rollout: Rollout, record_every: int, arms=None) -> RolloutRecord:
        """The record of ``rollout`` (every step) on ``problem`` at ``record_every`` (``arms``: the
        problem's :func:`qpbench.model.arms.build_arms`, built here when None and needed)."""
        row = summary_row(problem, rollout, arms)
        return cls(kept_rollout(rollout, record_every), team_table(rollout), row, Evidence.of(rollout))


def as_records(problem: Problem, rollouts: list, record_every: int) -> list[RolloutRecord]:
    """``rollouts`` (rollouts of every step, or :class:`RolloutRecord`) as records, in order."""
    arms = build_arms(problem) if problem.limits is not None else None
    return [r if isinstance(r, RolloutRecord) else RolloutRecord.of(problem, r, record_every, arms) for r in rollouts]


def summary_row(problem: Problem, r: Rollout, arms=None) -> dict[str, Any]:
    """The summary row of one rollout of every step (:data:`SUMMARY_COLUMNS`), judged without the
    reference loop (:func:`summary_frame` judges it against the run's): the metrics of
    :func:`qpbench.analysis.metrics.summarize` and, with joint limits, the infeasibility of a hard
    task's stop, the violations of the recorded trajectory whatever drove it and the share of steps
    each limit type binds (``arms``: the problem's, built when None)."""
    m = problem.metrics
    row = summarize(r, m.transient, m.warmup_steps, m.success_error, problem.duration)
    if problem.limits is None:
        return row
    if problem.limits.task == "hard":  # qpbench.analysis.infeasibility
        row["infeasibility"] = closed_loop_stop(problem, r)
    team = stacked_limits(problem.limits, team_joint_limits([problem.robots[name] for name in problem.arms.robot]))
    over = trajectory_violations(r.q, r.qd, r.qdd, team) if r.q.size else {"any": np.zeros(0, bool)}
    row["limit_violation_steps"] = int(over["any"].sum())
    row.update(violation_columns(r, team))
    if r.qdd.size:  # qpbench.analysis.binding
        row.update(active_shares(rollout_activity(problem, r, arms=arms if arms is not None else build_arms(problem))))
    return row


def summary_frame(problem: Problem, rollouts: list) -> pd.DataFrame:
    """One row per rollout (of every step, or its :class:`RolloutRecord`), with the columns of
    :data:`SUMMARY_COLUMNS`: each rollout's :func:`summary_row`, judged against the run's
    reference loop when it has one (:func:`reference_error`)."""
    arms = build_arms(problem) if problem.limits is not None and any(isinstance(r, Rollout) for r in rollouts) else None
    rows, evidence, kept = [], [], []
    for r in rollouts:
        record = r if isinstance(r, RolloutRecord) else None
        rows.append(dict(record.row) if record else summary_row(problem, r, arms))
        evidence.append(record.evidence if record else Evidence.of(r))
        kept.append(record.rollout if record else r)
    reference = reference_error(kept, rows)
    if reference is not None:  # the reference loop does not track: tracking judged against it
        success_error = problem.metrics.success_error
        for row, seen in zip(rows, evidence):
            row.update(verdict_columns(seen, row["tracking_error_max"], success_error, reference))
    return pd.DataFrame(rows, columns=SUMMARY_COLUMNS)


def violation_columns(rollout: Rollout, team: dict[str, np.ndarray]) -> dict[str, float]:
    """The worst excess over each limit type of ``team`` (:func:`qpbench.model.limits.stacked_limits`)
    in the recorded trajectory (``q`` rad, ``qd`` rad/s, the applied ``qdd`` rad/s^2) and, for the
    torque rows, in the loop's per-step records (N m): ``<type>_violation_max`` (0 when the limit
    held, NaN when the type is not limited) and ``<type>_violation_rel`` (over ``max(1, |limit|)``)."""
    out: dict[str, float] = {f"{kind}_violation_{m}": math.nan for kind in VIOLATION_TYPES for m in ("max", "rel")}
    if not rollout.q.size:  # nothing recorded (not applicable, a crash)
        return out
    with np.errstate(invalid="ignore"):
        excess = {
            "position": (
                np.concatenate([rollout.q - team["position_upper"], team["position_lower"] - rollout.q], axis=1),
                np.concatenate([team["position_upper"], team["position_lower"]]),
            ),
            "velocity": (np.abs(rollout.qd) - team["velocity"], team["velocity"]),
            "acceleration": (np.abs(rollout.qdd) - team["acceleration"], team["acceleration"]),
        }
    for kind, (over, limit) in excess.items():
        finite = np.isfinite(limit)
        if not finite.any() or not over.size:
            out[f"{kind}_violation_max"] = out[f"{kind}_violation_rel"] = math.nan
            continue
        over = np.nan_to_num(over[:, finite], nan=-np.inf)
        relative = over / np.maximum(1.0, np.abs(limit[finite]))
        out[f"{kind}_violation_max"] = max(float(over.max()), 0.0)
        out[f"{kind}_violation_rel"] = max(float(relative.max()), 0.0)
    kinds = getattr(rollout, "violation_kind", None)
    torque = kinds == 4 if kinds is not None else np.zeros(0, bool)
    out["torque_violation_max"] = float(rollout.violation_abs[torque].max()) if torque.any() else math.nan
    out["torque_violation_rel"] = float(rollout.violation[torque].max()) if torque.any() else math.nan
    return out


def reference_error(rollouts: list[Rollout], rows: list[dict]) -> float | None:
    """The reference closed loop's ``tracking_error_max`` (m): the smallest of the completed ideal-loop
    rollouts of the exact solves (:data:`qpbench.analysis.verdict.REFERENCE_SOLVERS`), or None."""
    errors = [
        row["tracking_error_max"]
        for row, r in zip(rows, rollouts)
        if r.completed and r.realtime is None and r.solver in REFERENCE_SOLVERS
    ]
    errors = [e for e in errors if np.isfinite(e)]
    return min(errors) if errors else None


def open_loop_table(problem: Problem, runs) -> pd.DataFrame:
    """One row per open-loop run, ranked by accuracy and by runtime.

    A ranking counts the failures first: solvers are ordered by success rate (more steps
    succeeding by the rule of :func:`qpbench.analysis.metrics.step_success` first: answers within
    :data:`~qpbench.analysis.metrics.SOLUTION_TOLERANCE` of the exact solution), and only among equal success rates by
    the median relative primal error (``rank_accuracy``) or the median solve time
    (``rank_runtime``); the medians cover the answered steps only, so a solver that fails most
    steps cannot rank first on the few it solved.
    """
    frame = pd.DataFrame([open_loop_summary(run, problem.metrics.warmup_steps) for run in runs])
    if len(frame):
        frame["rank_accuracy"] = _rank(frame, "primal_error_rel_median", tolerance=RANK_TOLERANCE)
        frame["rank_runtime"] = _rank(frame, "solve_time_median_us")
    return frame


def _rank(frame: pd.DataFrame, column: str, tolerance: float = 0.0) -> pd.Series:
    """``min`` ranks by ``(-success_rate, column)``, missing values last; values at or below
    ``tolerance`` count as equal to it (solvers within the comparison tolerance tie instead of
    being ordered by round-off, :data:`qpbench.analysis.metrics.RANK_TOLERANCE`)."""
    keys = pd.DataFrame(
        {"failures": -frame["success_rate"].fillna(0.0), "value": frame[column].clip(lower=tolerance).fillna(np.inf)}
    )
    order = keys.apply(tuple, axis=1)
    return order.rank(method="min").astype(int)


def run_metadata(
    problem: Problem,
    solvers: dict[str, dict[str, Any]],
    threads: int,
    record_every: int = 1,
    timer_overhead_ns: float | None = None,
    modes: tuple[str, ...] = ("closed-loop",),
    load_start: dict[str, int] | None = None,
) -> dict[str, Any]:
    """The content of ``run.json``: what ran, with which versions, where, from which seed, and
    the machine's load (``load_start``: :func:`qpbench.core.environment.cpu_counters` when the
    run started, for the steal share over the run; else since boot)."""
    return {
        "qpbench": __version__,
        "problem": problem.name,
        "problem_source": problem.source,
        "problem_hash": problem.hash,
        "seed": problem.seed,
        "modes": list(modes),
        "threads": threads,
        "record_every": record_every,
        "warmup_steps": problem.metrics.warmup_steps,
        "timer_overhead_ns": timer_overhead_ns,
        "solvers": solvers,
        "packages": package_versions(),
        "machine": machine(),
        "load": machine_load(load_start),  # load average and CPU steal (qpbench.core.environment)
        "resolved_problem": problem.resolved,
    }


#: The data files of a run directory, checked against ``run.json`` before a report is rendered.
DATA_FILES = [
    "summary.csv",
    "steps.parquet",
    "arms.parquet",
    "open_loop.csv",
    "open_loop.parquet",
    "theory.csv",
    "limit_costs.csv",
]


def write_run(
    out_dir: Path,
    problem: Problem,
    rollouts: list,
    solvers: dict[str, dict[str, Any]],
    threads: int,
    record_every: int = 1,
    open_runs=None,
    theory: pd.DataFrame | None = None,
    timer_overhead_ns: float | None = None,
    run_id: str | None = None,
    extra: dict[str, Any] | None = None,
    limit_costs: pd.DataFrame | None = None,
    draw: bool = True,
) -> pd.DataFrame:
    """Write the records and tables of a run into ``out_dir``, then :func:`render` the report
    (``draw = False``: the caller renders it, once it has let go of what the report does not read).

    ``rollouts`` are the closed loop's rollouts of every step, or their :class:`RolloutRecord`
    (made at this ``record_every``, as each finished). ``record_every`` thins the per-arm records
    (``arms.parquet``, :func:`qpbench.core.records.kept_steps`) and the open loop's accuracy
    metrics; ``steps.parquet`` keeps the team's scalars of every step, and the summaries use every
    step. Each file is written one rollout (or replay) at a time.
    ``run.json`` records ``run_id``, the SHA-256 of each data file (so that :func:`render`
    refuses files of another run) and the entries of ``extra`` (the guard, notes, the run's
    ``kernel_compilation``);
    ``limit_costs`` (:func:`qpbench.engine.limit_cost.limit_costs`) is written as
    ``limit_costs.csv`` for the joint-limits section. Returns the
    closed-loop summary table. ``out_dir`` is meant to be a fresh staging directory
    (:class:`qpbench.engine.rundir.OutputDirectory`).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    modes = []
    records = as_records(problem, rollouts, record_every)
    summary = summary_frame(problem, records)
    if records:
        modes.append("closed-loop")
        write_with(out_dir / "summary.csv", lambda tmp: summary.to_csv(tmp, index=False, float_format="%.6g"))
        _write_rollouts(out_dir, records)
    if open_runs:
        modes.append("open-loop")
        table = open_loop_table(problem, open_runs)
        write_with(out_dir / "open_loop.csv", lambda tmp: table.to_csv(tmp, index=False, float_format="%.6g"))
        schemas = [replay_table(run).schema for run in open_runs]
        write_with(
            out_dir / "open_loop.parquet",
            lambda tmp: write_tables(tmp, (replay_table(run, record_every) for run in open_runs), schemas),
        )
    if theory is not None and len(theory):
        write_with(out_dir / "theory.csv", lambda tmp: theory.to_csv(tmp, index=False, float_format="%.6g"))
    if limit_costs is not None and len(limit_costs):
        write_with(out_dir / "limit_costs.csv", lambda tmp: limit_costs.to_csv(tmp, index=False, float_format="%.6g"))
    meta = run_metadata(problem, solvers, threads, record_every, timer_overhead_ns, tuple(modes))
    ran = [record.rollout for record in records if record.rollout.q_desired.size]
    meta["q_desired"] = ran[0].q_desired.tolist() if ran else None
    meta["joints_per_arm"] = ran[0].joints_per_arm if ran else None
    meta["kind"] = "run"
    meta["run_id"] = run_id
    meta.update(extra or {})
    meta["files"] = file_digests(out_dir, DATA_FILES)
    write_text(out_dir / "run.json", json.dumps(meta, indent=2, default=str) + "\n")
    if draw:
        render(out_dir)
    return summary


def _write_rollouts(out_dir: Path, records: list[RolloutRecord]) -> None:
    """``steps.parquet`` (each record's team table, every step) and ``arms.parquet``
    (:func:`qpbench.core.records.arms_table` of each record's rollout, at its kept steps), one
    rollout at a time."""
    schemas = list(rollout_schemas([record.rollout for record in records]))
    write_with(
        out_dir / "steps.parquet",
        lambda tmp: write_tables(tmp, (record.team for record in records), [team for team, _ in schemas]),
    )
    write_with(
        out_dir / "arms.parquet",
        lambda tmp: write_tables(
            tmp, (arms_table(record.rollout) for record in records), [arms for _, arms in schemas]
        ),
    )


#: The columns (and ``run.json`` keys) :func:`render` reads from each file of a run directory.
REQUIRED_COLUMNS = {
    "summary.csv": ("solver", "status", "failed_step", "reason"),
    "steps.parquet": ("solver", "step", "t"),
    "arms.parquet": ("solver", "step", "arm", "t"),
    "open_loop.csv": ("solver", "solve_time_median_us", "primal_error_rel_median", "rank_accuracy", "rank_runtime"),
    "open_loop.parquet": ("solver", "step", "status", "solve_time_us"),
    "theory.csv": ("solver",),
    "limit_costs.csv": ("limit", "steps_active", "drift_cost", "residual_cost"),
    "robustness.csv": ("solver", "model", "channel", "amplitude", "status", "tracking_error_max"),
    "run.json": ("problem", "problem_hash", "seed", "threads", "machine", "packages", "solvers", "resolved_problem"),
}
_REDO = "run the command that wrote this directory again (or delete the file to leave its part out)"


def read_table(out_dir: Path, name: str, keep=None):
    """A table of the run directory (None when absent); :class:`RecordFileError` naming the file
    when it cannot be read or lacks a column the report needs. ``keep(column)``: a Parquet file's
    columns read (None: all)."""
    path = out_dir / name
    if not path.exists():
        return None
    try:
        if name.endswith(".parquet"):
            columns = None if keep is None else [c for c in pq.read_schema(path).names if keep(c)]
            frame = pd.read_parquet(path, columns=columns)
        elif name == "theory.csv":
            frame = pd.read_csv(path, converters={"note": str})
        else:
            frame = pd.read_csv(path, keep_default_na=True)
    except Exception as exc:  # truncated or foreign files: pyarrow, pandas, OS and decoding errors
        raise RecordFileError(f"{path}: unreadable ({type(exc).__name__}: {str(exc)[:200]}); {_REDO}") from None
    missing = [c for c in REQUIRED_COLUMNS.get(name, ()) if c not in frame.columns]
    if missing:
        raise RecordFileError(f"{path}: lacks the column(s) {missing}; is it a file of a qpbench run? {_REDO}")
    for column in frame.columns:  # (dictionary-encoded labels and statuses: plain strings for the readers)
        if isinstance(frame[column].dtype, pd.CategoricalDtype):
            frame[column] = frame[column].astype(str)
    return frame


#: The columns of the team table (``steps.parquet``) the report reads: the closed loop's figures'
#: (the desired path, the solve times, the real-time trace), and ``arm`` (a long-format file's).
TEAM_READ = ("solver", "step", "t", "arm", "rd_x", "rd_y", "rd_z", "solve_time_ns", "solve_time_us")


def _team_column(name: str) -> bool:
    """Whether the report reads the column ``name`` of ``steps.parquet`` (:data:`TEAM_READ`, ``rt_*``)."""
    return name in TEAM_READ or name.startswith("rt_")


#: The columns of ``open_loop.parquet`` the report reads of a problem without limits (the runtime
#: distributions and the warm start's section; the limits' section reads every column).
REPLAY_READ = ("solver", "backend", "warm_start", "step", "t", "status", "reason", "solve_time_us", "iterations")


def _replay_column(meta: dict[str, Any]):
    """Which columns of ``open_loop.parquet`` the report reads (None: all, with joint limits)."""
    return None if "limits" in meta["resolved_problem"] else REPLAY_READ.__contains__


def _records(out_dir: Path) -> tuple[pd.DataFrame | None, pd.DataFrame | None]:
    """The closed loop's team table (``steps.parquet``, every step, the columns the report reads)
    and per-arm table (``arms.parquet``, the kept steps); a directory written before the two were
    split has one long ``steps.parquet`` (every recorded step and arm), read whole as both."""
    team, arms = read_table(out_dir, "steps.parquet", keep=_team_column), read_table(out_dir, "arms.parquet")
    if arms is None and team is not None and "arm" in team.columns:
        arms = read_table(out_dir, "steps.parquet")
        team = arms.drop_duplicates(["solver", "step"])
    return team, arms


def read_meta(out_dir: Path) -> dict[str, Any]:
    """The ``run.json`` of ``out_dir``: :class:`FileNotFoundError` when absent, :class:`RecordFileError`
    naming it when it is not JSON or lacks a key the report needs."""
    meta_path = out_dir / "run.json"
    if not meta_path.is_file():
        raise FileNotFoundError(f"{out_dir}: no run.json here; is this the output directory of a qpbench run?")
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RecordFileError(f"{meta_path}: cannot be read as JSON ({exc}); {_REDO}") from None
    except RecursionError:
        raise RecordFileError(f"{meta_path}: cannot be read as JSON (nested too deep); {_REDO}") from None
    missing = [k for k in REQUIRED_COLUMNS["run.json"] if not isinstance(meta, dict) or k not in meta]
    if missing:
        raise RecordFileError(f"{meta_path}: lacks the key(s) {missing}; is it the run.json of a qpbench run? {_REDO}")
    return meta


def render(out_dir: str | Path) -> Path:
    """Draw the figures and write ``report.md`` from the files of a run directory.

    Every data file must be the one the run recorded in ``run.json`` (:func:`check_files`). A
    file that is unreadable, or whose content does not fit the others (a value of the wrong
    kind, a solver of the summary without records), is a :class:`RecordFileError` naming the
    directory and the file. The figures are drawn into a fresh folder that replaces the old one
    whole: no figure of an earlier rendering (another solver set, another problem) survives."""
    out_dir = Path(out_dir)
    meta = read_meta(out_dir)
    check_files(out_dir, meta, DATA_FILES)
    summary, table = read_table(out_dir, "summary.csv"), read_table(out_dir, "open_loop.csv")
    for table_name, records in (("summary.csv", "steps.parquet"), ("open_loop.csv", "open_loop.parquet")):
        if (out_dir / table_name).is_file() and not (out_dir / records).is_file():  # a pruned reference report
            raise FileNotFoundError(  # (qpbench.report.reference)
                f"{out_dir}: {records} is not here ({table_name} is), and the figures are "
                f"drawn from it; regenerate the run (the command is in {out_dir / 'report.md'})"
            )
    theory = read_table(out_dir, "theory.csv")
    costs = read_table(out_dir, "limit_costs.csv")
    figures_dir = out_dir / f".figures-{os.getpid()}"
    shutil.rmtree(figures_dir, ignore_errors=True)
    figures_dir.mkdir()
    figures: list[tuple[str, str]] = []
    stage = "summary.csv with steps.parquet, arms.parquet and run.json"
    with frozen():  # (what is alive now left out of the collections of what the figures leave)
        try:  # (each Parquet file read when its part is drawn, let go when no later part reads it)
            team, steps = _records(out_dir)
            release()  # (the Arrow buffers the tables were read through)
            if summary is not None and steps is not None and team is not None:
                figures += _closed_loop_figures(meta, summary, steps, team, figures_dir)
            if "limits" not in meta["resolved_problem"] and "collision" not in meta["resolved_problem"]:
                team = steps = None  # (only the limits' and the collision's sections read them again)
                release(collect=True)
            replays = read_table(out_dir, "open_loop.parquet")
            release()
            stage = "open_loop.csv with open_loop.parquet and run.json"
            if table is not None and replays is not None:
                figures += _open_loop_figures(meta, table, replays, figures_dir)
            stage = "run.json with the tables"
            text = render_markdown(meta, summary, table, theory, figures)
            if "limits" in meta["resolved_problem"]:  # joint limits: their section (qpbench.report.limits)
                text = (
                    text.rstrip("\n")
                    + "\n\n"
                    + limits_section(meta, summary, steps, table, replays, figures_dir, costs)
                    + "\n"
                )
            if "collision" in meta["resolved_problem"]:  # collision rows: their section (qpbench.report.collision)
                text = text.rstrip("\n") + "\n\n" + collision_section(meta, summary, steps) + "\n"

            text += run_section(out_dir, meta, summary)
            text += warm_start_section(meta, replays, figures_dir)  # qpbench.report.warm_start
            old = out_dir / f".figures-old-{os.getpid()}"
            if (out_dir / "figures").exists():
                os.replace(out_dir / "figures", old)
            os.replace(figures_dir, out_dir / "figures")
            shutil.rmtree(old, ignore_errors=True)
        except RecordFileError:  # (a file that cannot be read names itself)
            raise
        except (KeyError, ValueError, TypeError, IndexError, AttributeError) as exc:
            raise RecordFileError(
                f"{out_dir}: the records do not fit together ({stage}: {type(exc).__name__}: {str(exc)[:200]}); {_REDO}"
            ) from None
        finally:
            shutil.rmtree(figures_dir, ignore_errors=True)
    write_text(out_dir / "report.md", text)
    return out_dir / "report.md"


def _solve_times_us(team: pd.DataFrame) -> np.ndarray:
    """The per-step solve times (microseconds) of a solver's team rows, in step order."""
    team = team.sort_values("step")
    if "solve_time_ns" in team.columns:
        return team["solve_time_ns"].to_numpy(dtype=float) / 1e3
    return team["solve_time_us"].to_numpy(dtype=float)  # (a directory of the long format)


def _solver_figures(label: str, r: Rollout, point_task: bool, figures_dir: Path) -> list[tuple[str, str]]:
    """One solver's figures from its rollout ``r`` (the kept steps): Fig. 1 (a point task) or Fig. 3,
    and Fig. 4; their captions and file names."""
    safe = label.replace(":", "-").replace(" ", "_").replace("(", "").replace(")", "")
    if point_task:
        point_to_point_figure(r, figures_dir / f"fig1_{safe}.png")
        made = [(f"Fig. 1 ({label}): paths, distance to the point, joint accelerations", f"fig1_{safe}.png")]
    else:
        tracking_figure(r, figures_dir / f"fig3_{safe}.png")
        made = [(f"Fig. 3 ({label}): X-Y paths, tracking errors, end-effector speed, joints", f"fig3_{safe}.png")]
    performance_figure(r, figures_dir / f"fig4_{safe}.png")
    return [*made, (f"Fig. 4 ({label}): ||qd_i||, ||qdd_i||, joint drift", f"fig4_{safe}.png")]


def _closed_loop_figures(meta, summary, steps, team, figures_dir: Path) -> list[tuple[str, str]]:
    """The closed-loop figures: per solver from its per-arm rows (the kept steps), the runtime
    ECDF from the team table's solve times (every step)."""
    made = []
    point_task = meta["resolved_problem"]["path"]["kind"] == "point"
    q_desired = np.array(meta.get("q_desired") or [])
    times = {}
    by_solver, team_by_solver = steps.groupby("solver", sort=False), team.groupby("solver", sort=False)
    drawn, timed = set(by_solver.groups), set(team_by_solver.groups)  # (each solver's rows taken in turn)
    for _, row in summary.iterrows():
        label = row["solver"]
        rows = by_solver.get_group(label) if label in drawn else None
        if rows is None or rows.empty or rows["step"].nunique() < 2:
            continue
        own = team_by_solver.get_group(label) if label in timed else None
        if own is not None and "rd_x" not in rows.columns and "rd_x" in own.columns:  # (the desired path)
            rows = rows.merge(own[["step", "rd_x", "rd_y", "rd_z"]], on="step", how="left")
        r = rollout_from_frame(rows, row.to_dict(), q_desired, meta["problem"], meta.get("joints_per_arm"))
        made += _solver_figures(label, r, point_task, figures_dir)
        del r, rows
        release(collect=True)  # (the closed figures' memory, before the next solver's)
        if own is not None:
            times[label] = _solve_times_us(own)[meta.get("warmup_steps", 0) :]
    realtime = meta["resolved_problem"].get("realtime")
    if times:
        runtime_ecdf_figure(
            times,
            figures_dir / "runtime_closed_loop.png",
            f"{meta['problem']}, closed loop: per-step solve time",
            deadline_us=None if realtime is None else realtime["deadline"] * 1e6,
        )
        made.append(("Closed-loop runtime distribution (ECDF)", "runtime_closed_loop.png"))
    if realtime is not None and latency_timeline_figure(team, figures_dir / "latency_over_time.png", meta):
        made.append(("Latency and deadline misses over time, per solver", "latency_over_time.png"))
    return made


def _open_loop_figures(meta, table, replays, figures_dir: Path) -> list[tuple[str, str]]:
    times = {}
    for label, rows in replays[["solver", "step", "status", "solve_time_us"]].groupby("solver"):
        solved = rows[rows["status"] == "solved"].sort_values("step")
        times[label] = solved["solve_time_us"].to_numpy()[meta.get("warmup_steps", 0) :]
    release()
    runtime_ecdf_figure(
        times,
        figures_dir / "runtime_open_loop.png",
        f"{meta['problem']}, open loop (same QPs for every solver): per-step solve time",
    )
    release(collect=True)
    points = [
        (row["solver"], row["solve_time_median_us"], row["primal_error_rel_median"]) for _, row in table.iterrows()
    ]
    accuracy_runtime_figure(
        points, figures_dir / "accuracy_runtime.png", f"{meta['problem']}, open loop: accuracy against runtime"
    )
    return [
        ("Open-loop runtime distribution (ECDF)", "runtime_open_loop.png"),
        ("Open-loop accuracy against runtime", "accuracy_runtime.png"),
    ]


def _task_residual_columns(summary: pd.DataFrame) -> list[str]:
    """The task-residual columns of the closed-loop table, when a row has them (joint limits)."""
    columns = ["task_residual_median", "task_residual_max"]
    return columns if all(c in summary.columns for c in columns) and summary[columns[1]].notna().any() else []


def _warnings(frame: pd.DataFrame) -> list[str]:
    """A "Warnings" list of a table's distinct ``warnings`` (what its numbers are read with)."""
    said = [w for w in dict.fromkeys(frame["warnings"]) if isinstance(w, str) and w] if "warnings" in frame else []
    return ["### Warnings", "", *(f"- {w}" for w in said), ""] if said else []


#: The columns of the theory-vs-measured table a report shows (those its ``theory.csv`` has: a
#: directory written before Theorem 4's rows has no ``holds``, ``measured_median``).
THEORY_COLUMNS = ["solver", "model", "amplitude", "predicted", "measured", "ratio", "holds", "measured_median", "note"]


def theory_section(theory: pd.DataFrame) -> list[str]:
    """The theory-vs-measured table (:mod:`qpbench.analysis.theory`) as Markdown lines, with the
    sentence that says what its numbers are: closed forms (constant and linear noise) against the
    mean noise-induced residual per component, bounds (uniform and Gaussian noise, Theorem 4)
    against the largest rise of ``||e||_2``."""
    models = set(theory["model"]) if "model" in theory.columns else set()
    text = []
    if models & {"constant", "linear"}:
        text.append(
            "Constant and linear noise: the noise-induced residual per component of `e = Gamma zeta - Upsilon` "
            "(mean over the last second), predicted by Theorems 2-3 and the classical ZNN result, against the "
            "measured one."
        )
    if models & {"uniform", "gaussian"}:
        text.append(
            "Uniform and Gaussian noise: the bound of Theorem 4 on `||e||_2` (n = N + m s components; ZNN: "
            "sigma sqrt(n) / gamma), against the largest rise of `||e||_2` over the noise-free twin's in the last "
            "second (`measured`; `measured_median` its median); `holds`: measured <= bound. Uniform noise: sigma is "
            "its bound; Gaussian noise is unbounded: sigma is the level every draw of the run stays within with "
            f"probability {GAUSSIAN_CONFIDENCE:g} (union bound)."
        )
    text.append("See `qpbench.analysis.theory`.")
    return [" ".join(text), "", markdown_table(theory, [c for c in THEORY_COLUMNS if c in theory.columns]), ""]


#: The closed loop's task-metric columns; the task residual's go after ``tracking_error_final``.
CLOSED_TASK_COLUMNS = [
    "solver",
    "status",
    "verdict",
    "success",
    "tracking_error_max",
    "tracking_error_rms",
    "tracking_error_final",
]
CLOSED_MOTION_COLUMNS = ["consensus_error_max", "joint_drift_max", "qd_norm_max", "qdd_norm_max", "qdd_norm_rms"]
#: The closed loop's runtime columns.
CLOSED_RUNTIME_COLUMNS = ["solver", "steps_solved", *RUNTIME_COLUMNS]
#: The open loop's table ranked by accuracy.
OPEN_ACCURACY_COLUMNS = [
    "rank_accuracy",
    "solver",
    "success_rate",
    "reported_solved_rate",
    "primal_error_rel_median",
    "primal_error_rel_max",
    "primal_residual_median",
    "dual_residual_median",
    "duality_gap_median",
    "objective_gap_rel_median",
    "kkt_residual_median",
]
#: The open loop's table ranked by runtime.
OPEN_RUNTIME_COLUMNS = [
    "rank_runtime",
    "solver",
    "warm_start",
    *RUNTIME_COLUMNS[: RUNTIME_COLUMNS.index("build_time_median_us")],  # (an open loop builds no QP)
    "convert_time_median_us",
]
#: What the closed loop's task table shows; ``$transient`` (s), ``$success_error`` (m).
CLOSED_TASK_TEXT = string.Template(
    "Each solver drives the arms itself. Tracking error `||f_i(q_i) - h_i - r_d(t)||` in m, maximum and "
    "RMS over every arm for `t >= $transient` s; `verdict` (docs/verdicts.md): "
    "`solved` when completed with every checked limit held and "
    "`tracking_error_max <= $success_error` m (or the reference loop's error when "
    "it does not track), `degraded`, `failed`, `diverged`, `not-applicable`; `success`: `solved`; joint "
    "drift `max |q(T) - q_d|` in rad."
)
#: Added to :data:`CLOSED_TASK_TEXT` when the summary has the task residual's columns.
TASK_RESIDUAL_TEXT = (
    " Task residual `||A_eq x - b_eq||` of scheme (10) in m/s^2, median and maximum over the solved "
    "steps (joint limits: what the task gives up for them)."
)
#: What the open loop is, how its accuracy is measured and when a step succeeds; ``$tolerance``
#: is :data:`qpbench.analysis.metrics.SOLUTION_TOLERANCE`.
OPEN_LOOP_TEXT = string.Template(
    "The QP sequence of the exact backend's closed-loop run, fed to every solver in order; solvers that "
    "warm start run warm, and cold too where the solver configuration asks (its `cold` key). Accuracy "
    "against the exact KKT solution (see `qpbench.analysis.accuracy`): "
    "relative primal error `||x - x*|| / max(1, ||x*||)`, primal and dual residuals and duality gap as "
    "qpbenchmark defines them, medians over the answered steps. `success_rate`: the share of steps whose "
    "answer qpbench checked within `$tolerance` of the exact solution in relative primal error "
    "(`qpbench.analysis.metrics.SOLUTION_TOLERANCE`; on a step the reference certifies infeasible, reporting it "
    "infeasible); `reported_solved_rate`: the share the backend itself called solved, unchecked."
)


def render_markdown(
    meta: dict[str, Any],
    summary: pd.DataFrame | None,
    table: pd.DataFrame | None,
    theory: pd.DataFrame | None,
    figures: list[tuple[str, str]],
) -> str:
    """``report.md``: header, comparison tables, figures."""
    lines = _header_lines(meta)
    if summary is not None:
        lines += _closed_loop_lines(meta, summary)
    if table is not None:
        lines += _open_loop_lines(meta, table)
    if theory is not None:
        lines += ["## Noise: theory against measurement", "", *theory_section(theory)]
    lines += ["## Figures", ""]
    for caption, name in figures:
        lines += [f"### {caption}", "", f"![{caption}](figures/{name})", ""]
    return "\n".join(lines)


def _header_lines(meta: dict[str, Any]) -> list[str]:
    """The report's title and its list of what ran where: the problem, the machine, the solvers
    and versions, how times and records were taken, the memory, the guard and the run's notes."""
    m = meta["machine"]
    versions = ", ".join(f"{k} {v}" for k, v in meta["packages"].items() if v)
    solvers = ", ".join(f"{name} ({info.get('version', '?')})" for name, info in meta["solvers"].items())
    resolved = meta["resolved_problem"]
    every = meta.get("record_every", 1)
    overhead = meta.get("timer_overhead_ns")
    lines = [
        f"# qpbench report: {meta['problem']}",
        "",
        f"{resolved.get('description', '')}",
        "",
        f"- problem hash: `{meta['problem_hash']}`",
        f"- seed: {meta['seed']}; duration {resolved['time']['duration']} s at a period of "
        f"{resolved['time']['period']} s; {resolved['arms']['count']} arms "
        f"({', '.join(sorted(set(resolved['arms']['robot'])))})",
        f"- noise: {resolved['noise']}" if "noise" in resolved else "- noise: none",
        f"- machine: {m['cpu']}, {m['cpu_count']} cores, {m['memory_gib']} GiB, {m['platform']}; "
        f"Python {m['python']}; solver and BLAS threads: {meta['threads']}",
        f"- solvers: {solvers}",
        f"- versions: {versions}",
        f"- runtime: per-step solve times, timed with `time.perf_counter_ns` around the solve alone; the "
        f"first {meta.get('warmup_steps', 0)} steps of each run are warm-up and left out"
        + (f"; one timer reading costs {overhead:.0f} ns (included in every time)" if overhead else ""),
        "- records: `steps.parquet` holds the team's per-step scalars at every step; `arms.parquet` the per-arm "
        + "and per-joint records at "
        + ("every step" if every == 1 else f"every {every}th step (the last, and each joint's extremes)")
        + "; the tables use every step",
    ]
    lines += _memory_and_guard_lines(meta)
    lines += [f"- **note:** {note}" for note in meta.get("notes", [])]
    lines.append("")
    return lines


def _memory_and_guard_lines(meta: dict[str, Any]) -> list[str]:
    """The header's memory line (peak resident memory, MiB, and the estimate) and guard line
    (the time budgets, s, and whether each backend ran in its own process), when recorded."""
    lines = []
    memory = meta.get("memory")
    if memory:
        lines.append(
            f"- memory: peak resident memory {memory['peak_rss_mib']:.0f} MiB before the report was written"
            + (
                f" (child processes: {memory['peak_rss_children_mib']:.0f} MiB at most)"
                if memory.get("peak_rss_children_mib")
                else ""
            )
            + (f"; estimated {memory['estimate_mib']:.0f} MiB" if memory.get("estimate_mib") is not None else "")
        )
    if (meta.get("kernel_compilation") or {}).get("kernels_compiled"):  # a first run: numba's cache was empty
        lines.append(compilation_line(meta["kernel_compilation"]))
    guard = meta.get("guard")
    if guard:
        lines.append(
            f"- guard: per-step time budget {guard.get('step_s')} s, per-run {guard.get('run_s')} s; "
            + ("each backend in its own worker process" if guard.get("isolate") else "in-process")
        )
    return lines


def _closed_loop_lines(meta: dict[str, Any], summary: pd.DataFrame) -> list[str]:
    """The closed loop's sections: task metrics, runtime, real time, the CPU clocks, warnings,
    failures and the explanations of what the rows show."""
    resolved = meta["resolved_problem"]
    residual = _task_residual_columns(summary)
    text = CLOSED_TASK_TEXT.substitute(
        transient=resolved["metrics"]["transient"], success_error=resolved["metrics"]["success_error"]
    )
    lines = [
        "## Closed loop: task metrics",
        "",
        text + (TASK_RESIDUAL_TEXT if residual else ""),
        "",
        markdown_table(summary, [*CLOSED_TASK_COLUMNS, *residual, *CLOSED_MOTION_COLUMNS]),
        "",
        "## Closed loop: runtime",
        "",
        "Per-step solve time in microseconds; setup once per run.",
        "",
        markdown_table(summary, CLOSED_RUNTIME_COLUMNS),
        "",
    ]
    lines += _realtime_lines(resolved, summary)
    lines += timing_lines(meta, summary)  # qpbench.report.timing: load, worst cases
    lines += _warnings(summary)
    lines += _failure_lines(summary)
    lines += explanation_lines(meta, summary)  # qpbench.report.explanations
    return lines


#: Said instead of the success rule of :data:`OPEN_LOOP_TEXT` for a table recorded without it.
UNCHECKED_TEXT = (
    " This table was recorded before qpbench checked the open loop's answers: its `success_rate` is the "
    "share of steps the backend itself reported solved, unchecked against the exact solution; run it again "
    "for the checked rate."
)


#: How the open loop's two rankings order the solvers (:func:`open_loop_table`), said under its success rule.
RANK_TEXT = string.Template(
    " `rank_accuracy` and `rank_runtime`: by `success_rate` first, then by the median relative primal error "
    "(errors at or below `$rank` tie) or the median solve time, so that a solver whose answers are off on more "
    "steps ranks after every solver off on fewer, however fast."
)


def open_loop_text(table: pd.DataFrame) -> str:
    """The open loop's text: its success rule, or, for a table recorded before the rule (without
    ``reported_solved_rate``: ``qpbench report`` on an older directory), what its column counts;
    then the rankings' rule (:data:`RANK_TEXT`)."""
    text = OPEN_LOOP_TEXT.substitute(tolerance=f"{SOLUTION_TOLERANCE:g}")
    if "reported_solved_rate" not in table.columns:
        text = text.split(" `success_rate`:")[0] + UNCHECKED_TEXT
    return text + RANK_TEXT.substitute(rank=f"{RANK_TOLERANCE:g}")


def _open_loop_lines(meta: dict[str, Any], table: pd.DataFrame) -> list[str]:
    """The open loop's sections: ranked by accuracy and by runtime, the settings groups, and the
    failures with their reasons."""
    lines = [
        "## Open loop: every solver on the same QPs",
        "",
        open_loop_text(table),
        "",
        "### Ranked by accuracy",
        "",
        markdown_table(table.sort_values(["rank_accuracy", "solver"]), OPEN_ACCURACY_COLUMNS),
        "",
        *_warnings(table),
        "### Ranked by runtime",
        "",
        markdown_table(table.sort_values(["rank_runtime", "solver"]), OPEN_RUNTIME_COLUMNS),
        "",
    ]
    lines += settings_groups_section(meta)  # qpbench.report.open_loop
    if "failure_reason" in table.columns:
        reasons = table["failure_reason"]
        failing = table[reasons.notna() & (reasons.astype(str) != "")]
        if len(failing):
            lines += ["### Open-loop failures", ""]
            lines += [f"- {row['solver']}: {row['failure_reason']}" for _, row in failing.iterrows()]
            lines.append("")
    return lines


def compilation_line(record: dict[str, Any]) -> str:
    """The report's line on what the run paid for compiling kernels (``run.json``'s
    ``kernel_compilation``, what :func:`qpbench.apps.orchestrate.execute` records:
    :func:`qpbench.core.compile_clock.compile_since` the totals when the run started): the CPU and
    wall seconds and the number of kernels numba compiled because its cache did not hold them."""
    return (
        f"- kernel compilation: {record['kernels_compiled']} kernels compiled in {record['compile_cpu_s']:.1f} s of "
        f"CPU ({record['compile_s']:.1f} s wall), included in this run's time: numba's cache did not hold them "
        "(a first run, or a changed qpbench); a run from a warm cache compiles none"
    )


def _realtime_lines(resolved: dict[str, Any], summary: pd.DataFrame) -> list[str]:
    """The real-time section of ``report.md`` (problems with a ``[realtime]`` section): the model
    the loop ran under and, per solver, misses, latencies, budget hits and skipped solves beside
    the task metrics and the limit violations (:mod:`qpbench.engine.realtime`)."""
    rt = resolved.get("realtime")
    if rt is None:
        return []
    period = resolved["time"]["period"]
    model = {
        "none": "no latency (every answer acts at the step it was computed for)",
        "fixed": f"a fixed transport delay of {rt['delay_steps']} periods ({rt['delay_steps'] * period:g} s)",
        "measured": (
            f"the measured latency of each solve (conversion and solve{', and the QP build' if rt['count_build'] else ''})"
            f" divided by speed = {rt['speed']:g}, on the {rt.get('clock', 'wall')} clock, rounded up to whole "
            "periods; one solver, busy until it answers"
            + (f"; plus the platform profile {rt['profile']}" if rt.get("profile") else "")
        ),
        "trace": f"the latencies of the recorded run {rt.get('trace')} replayed step by step (every step re-solved)",
    }[rt["latency"]]
    if rt["latency"] in ("measured", "trace") and rt["delay_steps"]:
        model += f", then a transport delay of {rt['delay_steps']} periods"
    if rt.get("compensate") == "predict":
        model += "; each QP built for the state predicted at the time its answer acts (compensate = predict)"
    on_miss = {
        "hold": "dropped (the arms keep the last command)",
        "late": "applied when it arrives",
        "zero": "dropped, and zero acceleration commanded (the velocity held) until a newer answer arrives",
    }[rt["on_miss"]]
    lines = [
        "## Closed loop in real time",
        "",
        f"Latency model: {model}. Deadline {rt['deadline']:g} s ({rt['deadline'] / period:g} periods); a late answer is "
        + on_miss
        + (f"; per-step iteration budget {rt['iterations']}" if rt["iterations"] else "; no iteration budget")
        + (
            f"; event-triggered solves (threshold {rt['threshold']:g} m on the tracking error and the end-effector "
            "displacement since the last solve)"
            if rt["trigger"] == "error"
            else "; every step solved"
        )
        + ". `latency_p50`/`latency_p99` in periods over the solves that started; `deadline_miss_rate` and "
        "`budget_hit_rate` are shares of them; `solves_skipped`: steps the trigger skipped; `busy_steps`: steps the "
        "solver was still busy; `limit_violation_steps`: steps whose recorded trajectory passed a joint limit.",
        "",
    ]
    if rt["latency"] == "measured":  # (a trace replay is reproducible: the latencies are a file's)
        lines += [
            "**A measured run is not bit-reproducible**: its latencies are this machine's timings during the run "
            "(recorded per step in `steps.parquet`, columns `rt_*`), so the same command gives another trajectory "
            "on another machine or another load.",
            "",
        ]
    columns = ["solver", "status", "tracking_error_max", "tracking_error_final", *REALTIME_COLUMNS[1:]]
    if "limit_violation_steps" in summary and summary["limit_violation_steps"].notna().any():
        columns.append("limit_violation_steps")
    return lines + [markdown_table(summary, columns), ""]


def _failure_lines(summary: pd.DataFrame) -> list[str]:
    """The "Failures and labels" subsection: each row that the loop did not complete as solved or
    whose verdict is not ``solved``, with the loop's reason and the verdict's (its cause)."""
    lines: list[str] = []
    verdicts = summary["verdict"].fillna("solved") if "verdict" in summary else summary["status"]
    failures = summary[(summary["status"] != "solved") | (verdicts != "solved")]
    if len(failures):
        lines += ["### Failures and labels", ""]
        for _, row in failures.iterrows():
            where = f" at step {row['failed_step']}" if row["failed_step"] >= 0 else ""
            reason = row["reason"] if isinstance(row["reason"], str) and row["reason"] else ""
            line = f"- {row['solver']}: {row['status']}{where}" + (f": {reason}" if reason else "")
            why = row.get("verdict_reason")
            if isinstance(why, str) and why:  # the verdict's rule and the cause it names
                line += f"; verdict {row['verdict']}: {why}"
            lines.append(line)
        lines.append("")
    return lines
