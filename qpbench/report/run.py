"""The outputs of a run and their rendering into ``report.md``.

A run directory holds the raw records and the tables (written atomically, each file whole or
absent):

- ``summary.csv`` (closed loop, one row per solver) and ``steps.parquet`` (per step and arm);
- ``open_loop.csv`` (one row per solver and warm/cold mode) and ``open_loop.parquet`` (per step);
- ``theory.csv`` (noisy problems: predicted against measured residuals);
- ``run.json`` (problem, hash, seed, versions, machine, threads, timer overhead, warm-up).

:func:`render` draws the figures and writes ``report.md`` from those files alone, so
``qpbench report DIR`` re-renders a report without re-running anything.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from qpbench.analysis.binding import active_shares, rollout_activity
from qpbench.analysis.infeasibility import closed_loop_stop
from qpbench.analysis.metrics import RANK_TOLERANCE, REALTIME_COLUMNS, open_loop_summary, summarize
from qpbench.analysis.theory import GAUSSIAN_CONFIDENCE
from qpbench.analysis.violations import trajectory_violations
from qpbench.core.atomic import write_text, write_with
from qpbench.core.environment import machine, package_versions
from qpbench.core.errors import RecordFileError
from qpbench.core.records import Rollout, open_loop_frame, rollout_from_frame, steps_frame
from qpbench.core.robot import team_joint_limits
from qpbench.core.version import __version__
from qpbench.engine.rundir import check_files, file_digests
from qpbench.model.arms import build_arms
from qpbench.model.limits import stacked_limits
from qpbench.report.collision import collision_section
from qpbench.report.distributed import run_section  # the distributed solvers' theory table, when any ran
from qpbench.report.figures import (
    accuracy_runtime_figure,
    performance_figure,
    point_to_point_figure,
    runtime_ecdf_figure,
    tracking_figure,
)
from qpbench.report.limits import limits_section
from qpbench.report.markdown import markdown_table
from qpbench.spec.problem import Problem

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
    "solve_time_median_us",
    "solve_time_p95_us",
    "solve_time_p99_us",
    "solve_time_max_us",
    "iterations_mean",
    "setup_time_us",
    "build_time_median_us",
    "reason",
    "warnings",
    "plant",
    "saturation_fraction",
    "saturated_steps",
    "torque_max",  # qpbench.analysis.metrics.plant_summary
    "torque_rms",
    "infeasibility",  # hard limited tasks: qpbench.analysis.infeasibility.closed_loop_stop
    *REALTIME_COLUMNS,  # qpbench.analysis.metrics.realtime_summary
    "limit_violation_steps",  # problems with limits: qpbench.analysis.violations.trajectory_violations
    # limited problems: the share of steps each limit type binds (qpbench.analysis.binding)
    "position_active",
    "velocity_active",
    "acceleration_active",
    "torque_active",
]
TIMING_COLUMNS = ("solve_time_us", "convert_time_us", "build_time_us")


def summary_frame(problem: Problem, rollouts: list[Rollout]) -> pd.DataFrame:
    """One row per rollout, with the columns of :data:`SUMMARY_COLUMNS`."""
    m = problem.metrics
    rows = [summarize(r, m.transient, m.warmup_steps, m.success_error, problem.duration) for r in rollouts]
    if problem.limits is not None and problem.limits.task == "hard":  # qpbench.analysis.infeasibility
        for row, r in zip(rows, rollouts):
            row["infeasibility"] = closed_loop_stop(problem, r)
    if problem.limits is not None:  # the recorded trajectory against the joint limits, whatever drove it
        team = stacked_limits(problem.limits, team_joint_limits([problem.robots[name] for name in problem.arms.robot]))
        for row, r in zip(rows, rollouts):
            over = trajectory_violations(r.q, r.qd, r.qdd, team) if r.q.size else {"any": np.zeros(0, bool)}
            row["limit_violation_steps"] = int(over["any"].sum())
    if problem.limits is not None and rollouts:  # qpbench.analysis.binding
        arms = build_arms(problem)
        for row, r in zip(rows, rollouts):
            if r.qdd.size:
                row.update(active_shares(rollout_activity(problem, r, arms=arms)))
    return pd.DataFrame(rows, columns=SUMMARY_COLUMNS)


def open_loop_table(problem: Problem, runs) -> pd.DataFrame:
    """One row per open-loop run, ranked by accuracy and by runtime.

    A ranking counts the failures first: solvers are ordered by success rate (more solved steps
    first), and only among equal success rates by the median relative primal error
    (``rank_accuracy``) or the median solve time (``rank_runtime``); the medians cover the solved
    steps only, so a solver that fails most steps cannot rank first on the few it solved.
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
) -> dict[str, Any]:
    """The content of ``run.json``: what ran, with which versions, where, from which seed."""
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
        "resolved_problem": problem.resolved,
    }


#: The data files of a run directory, checked against ``run.json`` before a report is rendered.
DATA_FILES = ["summary.csv", "steps.parquet", "open_loop.csv", "open_loop.parquet", "theory.csv", "limit_costs.csv"]


def write_run(
    out_dir: Path,
    problem: Problem,
    rollouts: list[Rollout],
    solvers: dict[str, dict[str, Any]],
    threads: int,
    record_every: int = 1,
    open_runs=None,
    theory: pd.DataFrame | None = None,
    timer_overhead_ns: float | None = None,
    run_id: str | None = None,
    extra: dict[str, Any] | None = None,
    limit_costs: pd.DataFrame | None = None,
) -> pd.DataFrame:
    """Write the records and tables of a run into ``out_dir``, then :func:`render` the report.

    ``record_every`` thins ``steps.parquet`` to every n-th step; the summaries use every step.
    ``run.json`` records ``run_id``, the SHA-256 of each data file (so that :func:`render`
    refuses files of another run) and the entries of ``extra`` (the guard, notes);
    ``limit_costs`` (:func:`qpbench.engine.limit_cost.limit_costs`) is written as
    ``limit_costs.csv`` for the joint-limits section. Returns the
    closed-loop summary table. ``out_dir`` is meant to be a fresh staging directory
    (:class:`qpbench.engine.rundir.OutputDirectory`).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    modes = []
    summary = summary_frame(problem, rollouts)
    if rollouts:
        modes.append("closed-loop")
        write_with(out_dir / "summary.csv", lambda tmp: summary.to_csv(tmp, index=False, float_format="%.6g"))
        steps = pd.concat([steps_frame(r, record_every) for r in rollouts], ignore_index=True)
        write_with(out_dir / "steps.parquet", lambda tmp: steps.to_parquet(tmp, index=False, compression="zstd"))
    if open_runs:
        modes.append("open-loop")
        table = open_loop_table(problem, open_runs)
        write_with(out_dir / "open_loop.csv", lambda tmp: table.to_csv(tmp, index=False, float_format="%.6g"))
        frame = open_loop_frame(open_runs)
        if record_every > 1:
            frame = frame[(frame["step"] % record_every == 0) | (frame["step"] == frame["step"].max())]
        write_with(out_dir / "open_loop.parquet", lambda tmp: frame.to_parquet(tmp, index=False, compression="zstd"))
    if theory is not None and len(theory):
        write_with(out_dir / "theory.csv", lambda tmp: theory.to_csv(tmp, index=False, float_format="%.6g"))
    if limit_costs is not None and len(limit_costs):
        write_with(out_dir / "limit_costs.csv", lambda tmp: limit_costs.to_csv(tmp, index=False, float_format="%.6g"))
    meta = run_metadata(problem, solvers, threads, record_every, timer_overhead_ns, tuple(modes))
    ran = [r for r in rollouts if r.q_desired.size]
    meta["q_desired"] = ran[0].q_desired.tolist() if ran else None
    meta["joints_per_arm"] = ran[0].joints_per_arm if ran else None
    meta["kind"] = "run"
    meta["run_id"] = run_id
    meta.update(extra or {})
    meta["files"] = file_digests(out_dir, DATA_FILES)
    write_text(out_dir / "run.json", json.dumps(meta, indent=2, default=str) + "\n")
    render(out_dir)
    return summary


#: The columns (and ``run.json`` keys) :func:`render` reads from each file of a run directory.
REQUIRED_COLUMNS = {
    "summary.csv": ("solver", "status", "failed_step", "reason"),
    "steps.parquet": ("solver", "step", "arm", "t"),
    "open_loop.csv": ("solver", "solve_time_median_us", "primal_error_rel_median", "rank_accuracy", "rank_runtime"),
    "open_loop.parquet": ("solver", "step", "status", "solve_time_us"),
    "theory.csv": ("solver",),
    "limit_costs.csv": ("limit", "steps_active", "drift_cost", "residual_cost"),
    "robustness.csv": ("solver", "model", "channel", "amplitude", "status", "tracking_error_max"),
    "run.json": ("problem", "problem_hash", "seed", "threads", "machine", "packages", "solvers", "resolved_problem"),
}
_REDO = "run the command that wrote this directory again (or delete the file to leave its part out)"


def _read(out_dir: Path, name: str):
    """A table of the run directory (None when absent); :class:`RecordFileError` naming the file
    when it cannot be read or lacks a column the report needs."""
    path = out_dir / name
    if not path.exists():
        return None
    try:
        if name.endswith(".parquet"):
            frame = pd.read_parquet(path)
        elif name == "theory.csv":
            frame = pd.read_csv(path, converters={"note": str})
        else:
            frame = pd.read_csv(path, keep_default_na=True)
    except Exception as exc:  # truncated or foreign files: pyarrow, pandas, OS and decoding errors
        raise RecordFileError(f"{path}: unreadable ({type(exc).__name__}: {str(exc)[:200]}); {_REDO}") from None
    missing = [c for c in REQUIRED_COLUMNS.get(name, ()) if c not in frame.columns]
    if missing:
        raise RecordFileError(f"{path}: lacks the column(s) {missing}; is it a file of a qpbench run? {_REDO}")
    return frame


def _read_meta(out_dir: Path) -> dict[str, Any]:
    meta_path = out_dir / "run.json"
    if not meta_path.is_file():
        raise FileNotFoundError(f"{out_dir}: no run.json here; is this the output directory of a qpbench run?")
    try:
        meta = json.loads(meta_path.read_text())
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
    meta = _read_meta(out_dir)
    check_files(out_dir, meta, DATA_FILES)
    summary, steps = _read(out_dir, "summary.csv"), _read(out_dir, "steps.parquet")
    table, replays = _read(out_dir, "open_loop.csv"), _read(out_dir, "open_loop.parquet")
    pairs = (("summary.csv", "steps.parquet", steps), ("open_loop.csv", "open_loop.parquet", replays))
    for table_name, records, got in pairs:
        if got is None and (out_dir / table_name).is_file():  # a pruned reference report (qpbench.report.reference)
            raise FileNotFoundError(
                f"{out_dir}: {records} is not here ({table_name} is), and the figures are "
                f"drawn from it; regenerate the run (the command is in {out_dir / 'report.md'})"
            )
    theory = _read(out_dir, "theory.csv")
    costs = _read(out_dir, "limit_costs.csv")
    figures_dir = out_dir / f".figures-{os.getpid()}"
    shutil.rmtree(figures_dir, ignore_errors=True)
    figures_dir.mkdir()
    figures: list[tuple[str, str]] = []
    stage = "summary.csv with steps.parquet and run.json"
    try:
        if summary is not None and steps is not None:
            figures += _closed_loop_figures(meta, summary, steps, figures_dir)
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
        old = out_dir / f".figures-old-{os.getpid()}"
        if (out_dir / "figures").exists():
            os.replace(out_dir / "figures", old)
        os.replace(figures_dir, out_dir / "figures")
        shutil.rmtree(old, ignore_errors=True)
    except (KeyError, ValueError, TypeError, IndexError, AttributeError) as exc:
        raise RecordFileError(
            f"{out_dir}: the records do not fit together ({stage}: {type(exc).__name__}: {str(exc)[:200]}); {_REDO}"
        ) from None
    finally:
        shutil.rmtree(figures_dir, ignore_errors=True)
    write_text(out_dir / "report.md", text)
    return out_dir / "report.md"


def _closed_loop_figures(meta, summary, steps, figures_dir: Path) -> list[tuple[str, str]]:
    made = []
    point_task = meta["resolved_problem"]["path"]["kind"] == "point"
    q_desired = np.array(meta.get("q_desired") or [])
    times = {}
    for _, row in summary.iterrows():
        label = row["solver"]
        rows = steps[steps["solver"] == label]
        if rows.empty or rows["step"].nunique() < 2:
            continue
        r = rollout_from_frame(rows, row.to_dict(), q_desired, meta["problem"], meta.get("joints_per_arm"))
        safe = label.replace(":", "-").replace(" ", "_").replace("(", "").replace(")", "")
        if point_task:
            point_to_point_figure(r, figures_dir / f"fig1_{safe}.png")
            made.append((f"Fig. 1 ({label}): paths, distance to the point, joint accelerations", f"fig1_{safe}.png"))
        else:
            tracking_figure(r, figures_dir / f"fig3_{safe}.png")
            made.append(
                (f"Fig. 3 ({label}): X-Y paths, tracking errors, end-effector speed, joints", f"fig3_{safe}.png")
            )
        performance_figure(r, figures_dir / f"fig4_{safe}.png")
        made.append((f"Fig. 4 ({label}): ||qd_i||, ||qdd_i||, joint drift", f"fig4_{safe}.png"))
        per_step = rows.drop_duplicates("step")
        times[label] = per_step["solve_time_us"].to_numpy()[meta.get("warmup_steps", 0) :]
    if times:
        runtime_ecdf_figure(
            times, figures_dir / "runtime_closed_loop.png", f"{meta['problem']}, closed loop: per-step solve time"
        )
        made.append(("Closed-loop runtime distribution (ECDF)", "runtime_closed_loop.png"))
    return made


def _open_loop_figures(meta, table, replays, figures_dir: Path) -> list[tuple[str, str]]:
    times = {}
    for label, rows in replays.groupby("solver"):
        solved = rows[rows["status"] == "solved"].sort_values("step")
        times[label] = solved["solve_time_us"].to_numpy()[meta.get("warmup_steps", 0) :]
    runtime_ecdf_figure(
        times,
        figures_dir / "runtime_open_loop.png",
        f"{meta['problem']}, open loop (same QPs for every solver): per-step solve time",
    )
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


def render_markdown(
    meta: dict[str, Any],
    summary: pd.DataFrame | None,
    table: pd.DataFrame | None,
    theory: pd.DataFrame | None,
    figures: list[tuple[str, str]],
) -> str:
    """``report.md``: header, comparison tables, figures."""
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
        "- records: `steps.parquet` holds "
        + ("every step" if every == 1 else f"every {every}th step (and the last)")
        + "; the tables use every step",
    ]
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
    guard = meta.get("guard")
    if guard:
        lines.append(
            f"- guard: per-step time budget {guard.get('step_s')} s, per-run {guard.get('run_s')} s; "
            + ("each backend in its own worker process" if guard.get("isolate") else "in-process")
        )
    for note in meta.get("notes", []):
        lines.append(f"- **note:** {note}")
    lines.append("")
    if summary is not None:
        lines += [
            "## Closed loop: task metrics",
            "",
            "Each solver drives the arms itself. Tracking error `||f_i(q_i) - h_i - r_d(t)||` in m, maximum and "
            f"RMS over every arm for `t >= {resolved['metrics']['transient']}` s; `success`: completed with "
            f"`tracking_error_max <= {resolved['metrics']['success_error']}` m; joint drift `max |q(T) - q_d|` in rad."
            + (
                " Task residual `||A_eq x - b_eq||` of scheme (10) in m/s^2, median and maximum over the solved "
                "steps (joint limits: what the task gives up for them)."
                if _task_residual_columns(summary)
                else ""
            ),
            "",
            markdown_table(
                summary,
                [
                    "solver",
                    "status",
                    "success",
                    "tracking_error_max",
                    "tracking_error_rms",
                    "tracking_error_final",
                    *_task_residual_columns(summary),
                    "consensus_error_max",
                    "joint_drift_max",
                    "qd_norm_max",
                    "qdd_norm_max",
                    "qdd_norm_rms",
                ],
            ),
            "",
            "## Closed loop: runtime",
            "",
            "Per-step solve time in microseconds; setup once per run.",
            "",
            markdown_table(
                summary,
                [
                    "solver",
                    "steps_solved",
                    "solve_time_median_us",
                    "solve_time_p95_us",
                    "solve_time_p99_us",
                    "solve_time_max_us",
                    "iterations_mean",
                    "setup_time_us",
                    "build_time_median_us",
                ],
            ),
            "",
        ]
        lines += _realtime_lines(resolved, summary)
        lines += _warnings(summary)
        failures = summary[summary["status"] != "solved"]
        if len(failures):
            lines += ["### Failures and labels", ""]
            for _, row in failures.iterrows():
                where = f" at step {row['failed_step']}" if row["failed_step"] >= 0 else ""
                lines.append(f"- {row['solver']}: {row['status']}{where}: {row['reason']}")
            lines.append("")
    if table is not None:
        lines += [
            "## Open loop: every solver on the same QPs",
            "",
            "The QP sequence of the exact backend's closed-loop run, fed to every solver in order; solvers that "
            "warm start run warm and cold. Accuracy against the exact KKT solution (see `qpbench.analysis.accuracy`): "
            "relative primal error `||x - x*|| / max(1, ||x*||)`, primal and dual residuals and duality gap as "
            "qpbenchmark defines them, medians over the steps.",
            "",
            "### Ranked by accuracy",
            "",
            markdown_table(
                table.sort_values(["rank_accuracy", "solver"]),
                [
                    "rank_accuracy",
                    "solver",
                    "success_rate",
                    "primal_error_rel_median",
                    "primal_error_rel_max",
                    "primal_residual_median",
                    "dual_residual_median",
                    "duality_gap_median",
                    "objective_gap_rel_median",
                    "kkt_residual_median",
                ],
            ),
            "",
            *_warnings(table),
            "### Ranked by runtime",
            "",
            markdown_table(
                table.sort_values(["rank_runtime", "solver"]),
                [
                    "rank_runtime",
                    "solver",
                    "warm_start",
                    "solve_time_median_us",
                    "solve_time_p95_us",
                    "solve_time_p99_us",
                    "solve_time_max_us",
                    "iterations_mean",
                    "setup_time_us",
                    "convert_time_median_us",
                ],
            ),
            "",
        ]
        if "failure_reason" in table.columns:
            reasons = table["failure_reason"]
            failing = table[reasons.notna() & (reasons.astype(str) != "")]
            if len(failing):
                lines += ["### Open-loop failures", ""]
                for _, row in failing.iterrows():
                    lines.append(f"- {row['solver']}: {row['failure_reason']}")
                lines.append("")
    if theory is not None:
        lines += ["## Noise: theory against measurement", "", *theory_section(theory)]
    lines += ["## Figures", ""]
    for caption, name in figures:
        lines += [f"### {caption}", "", f"![{caption}](figures/{name})", ""]
    return "\n".join(lines)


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
            f" divided by speed = {rt['speed']:g}, rounded up to whole periods; one solver, busy until it answers"
        ),
    }[rt["latency"]]
    lines = [
        "## Closed loop in real time",
        "",
        f"Latency model: {model}. Deadline {rt['deadline']:g} s ({rt['deadline'] / period:g} periods); a late answer is "
        + ("dropped (the arms keep the last command)" if rt["on_miss"] == "hold" else "applied when it arrives")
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
    if rt["latency"] == "measured":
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
