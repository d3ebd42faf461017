"""The plant study: every solver in closed loop on the kinematic plant, the perfect-model MuJoCo
plant and MuJoCo plants with model mismatch and weak motors; an analogue of the paper's Fig. 5.

The paper's Fig. 5 is an experiment in CoppeliaSim with UR5 arms; this study is an analogue of
it, not a reproduction: the same task and gains, with the arms driven through their dynamics in
MuJoCo by computed torque (another simulator, another controller between the QP and the motors).

Run it as ``python -m qpbench.apps.studies.plants PROBLEM [--solvers paper] [--out DIR]``. Each
setting changes only the plant (``simulation.plant`` and ``[simulation.mujoco]``, see
:mod:`qpbench.spec.simulation`) of the problem; the controller (the QP and its computed torque)
is the same in all. The report (``report.md``) gives per setting and solver the status, the
tracking error after the transient (m), the final tracking error (m), beside them the RMS of the
commanded joint accelerations ``qdd_rms`` (rad/s^2) and of the applied torques ``torque_rms``
(N m) (:func:`qpbench.analysis.metrics.joint_rms`: what the tracking costs), the joint drift
``max |q(T) - q_d|`` (rad; not measured for a run that stopped early), the share of (step, joint)
pairs in torque saturation and the largest applied torque (N m), in ``study.csv``; and the
figures: X-Y paths of the arms against ``r_d`` per setting, tracking error against time, joint
drift (nothing drawn where it is not measured), and a 3-D drawing of the team from its link
frames at the start, the middle and the end of the task (equal axes).
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import string
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pinocchio as pin
from threadpoolctl import threadpool_limits

from qpbench.analysis.metrics import joint_drift
from qpbench.core.atomic import write_text, write_with
from qpbench.core.records import Rollout
from qpbench.engine.simulate import rollout
from qpbench.engine.solver_config import SolverEntry, resolve_solvers
from qpbench.model.arms import build_arms
from qpbench.model.instance import instantiate
from qpbench.report.figures import equal_axes_3d
from qpbench.report.markdown import markdown_table
from qpbench.report.run import run_metadata, summary_frame
from qpbench.spec.problem import Problem, load_problem, problem_from_dict

#: (label, plant settings): ``None`` for the kinematic plant, else the ``[simulation.mujoco]``
#: keys that differ from the problem's own.
SETTINGS: list[tuple[str, dict[str, Any] | None]] = [
    ("kinematic", None),
    ("mujoco (perfect model)", {}),
    ("payload 2 kg", {"payload": 2.0}),
    ("link masses +30%", {"mass_scale": 1.3}),
    ("friction 1 N m, damping 1 N m s/rad", {"friction": 1.0, "damping": 1.0}),
    ("payload 2 kg, torque limits x0.3", {"payload": 2.0, "torque_scale": 0.3}),
    ("torque limits x0.2", {"torque_scale": 0.2}),
]
COLUMNS = [
    "setting",
    "solver",
    "status",
    "tracking_error_max",
    "tracking_error_final",
    "qdd_rms",
    "torque_rms",
    "joint_drift_max",
    "saturation_fraction",
    "torque_max",
    "solve_time_median_us",
]


def variant(problem: Problem, plant: dict[str, Any] | None) -> Problem:
    """``problem`` with its plant replaced: kinematic (``None``) or MuJoCo with ``plant`` over
    the problem's own ``[simulation.mujoco]`` (the MuJoCo defaults when it has none)."""
    raw = copy.deepcopy(problem.resolved)
    simulation = raw["simulation"]
    own = simulation.pop("mujoco", {})
    if plant is None:
        simulation["plant"] = "kinematic"
    else:
        simulation["plant"] = "mujoco"
        simulation["mujoco"] = {**own, **plant}
    return problem_from_dict(raw, problem.source)


@dataclass
class Trace:
    """What the figures need of one rollout, decimated (``every`` steps)."""

    setting: str
    solver: str
    t: np.ndarray
    translated: np.ndarray  # (k, s, 3) m
    desired: np.ndarray  # (k, 3) m
    tracking_error: np.ndarray  # (k,) worst arm, m
    drift: np.ndarray  # (s,) max_j |q_ij(T) - q_d,ij| per arm, rad; NaN when the run stopped early
    snapshots: dict[float, np.ndarray] = field(default_factory=dict)  # t -> q (rad)


def _trace(setting: str, label: str, run: Rollout, every: int) -> Trace:
    keep = np.unique(np.r_[np.arange(0, len(run.t), every), len(run.t) - 1]) if len(run.t) else np.arange(0)
    # the drift the table reports (qpbench.analysis.metrics.joint_drift): NaN for a run that
    # stopped before T, whose last q is not q(T)
    per_joint = joint_drift(run)
    drift = np.array([per_joint[run.arm_slice(i)].max() for i in range(run.arms)]) if len(run.t) else np.zeros(0)
    snapshots = {}
    if len(run.t):
        for k in (0, len(run.t) // 2, len(run.t) - 1):
            snapshots[float(run.t[k])] = run.q[k].copy()
    return Trace(
        setting,
        label,
        run.t[keep],
        run.translated[keep],
        run.desired[keep],
        run.tracking_error[keep].max(axis=1),
        drift,
        snapshots,
    )


def run_study(
    problem: Problem, entries: list[SolverEntry], settings=SETTINGS, every: int = 20, progress=None
) -> tuple[pd.DataFrame, list[Trace]]:
    """Every (setting, solver) rollout; the summary table and the decimated traces."""
    rows, traces = [], []
    for label, plant in settings:
        sub = variant(problem, plant)
        instance = instantiate(sub)
        for entry in entries:
            run = rollout(sub, entry.create(), instance=instance)
            run.solver = entry.label
            table = summary_frame(sub, [run])
            table.insert(0, "setting", label)
            rows.append(table)
            traces.append(_trace(label, entry.label, run, every))
            del run
            if progress:
                progress(label, entry.label)
    return pd.concat(rows, ignore_index=True), traces


def link_points(problem: Problem, q: np.ndarray) -> list[np.ndarray]:
    """Each arm's base, joint origins and end effector (m, world frame) at ``q``, from its
    pinocchio model's link frames: one ``(n + 2, 3)`` polyline per arm."""
    lines, start = [], 0
    for arm in build_arms(problem):
        model, data = arm.model, arm.model.createData()
        qi = q[start : start + model.nq]
        start += model.nq
        pin.forwardKinematics(model, data, qi)
        pin.updateFramePlacements(model, data)
        points = [arm.base.translation] + [data.oMi[j].translation for j in range(1, model.njoints)]
        points.append(data.oMf[arm.ee_frame].translation)
        lines.append(np.array(points))
    return lines


def _figures(out: Path, problem: Problem, traces: list[Trace], focus: str) -> None:
    """The study's figures under ``out / "figures"``: the focus solver's X-Y paths, the tracking
    error against time, the joint drift at T and 3-D snapshots of the team."""
    matplotlib.use("Agg")

    figs = out / "figures"
    figs.mkdir(parents=True, exist_ok=True)
    settings = list(dict.fromkeys(t.setting for t in traces))
    solvers = list(dict.fromkeys(t.solver for t in traces))
    by = {(t.setting, t.solver): t for t in traces}
    _xy_paths(figs, problem, settings, by, focus)
    _tracking_errors(figs, problem, settings, solvers, by)
    _joint_drifts(figs, problem, settings, solvers, by)
    _snapshots(figs, problem, settings, by, focus)


def _grid(settings: list[str]) -> tuple[int, int]:
    """Rows and columns of one panel per setting (at most 3 columns)."""
    cols = min(3, len(settings))
    return -(-len(settings) // cols), cols


def _xy_paths(figs: Path, problem: Problem, settings: list[str], by: dict, focus: str) -> None:
    """``xy_paths.png``: the X-Y paths ``A_i = f_i - h_i`` (m) of every arm under the focus
    solver against ``r_d``, one panel per setting."""
    rows, cols = _grid(settings)
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3.6 * rows), squeeze=False)
    for ax, setting in zip(axes.ravel(), settings):
        tr = by.get((setting, focus))
        if tr is None:
            continue
        for i in range(tr.translated.shape[1]):
            ax.plot(tr.translated[:, i, 0], tr.translated[:, i, 1], lw=0.8)
        ax.plot(tr.desired[:, 0], tr.desired[:, 1], "k--", lw=0.8, label="r_d")
        ax.set_title(setting, fontsize=9)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_aspect("equal", adjustable="datalim")
    for ax in axes.ravel()[len(settings) :]:
        ax.axis("off")
    fig.suptitle(f"{problem.name}: X-Y paths A_i = f_i - h_i of every arm ({focus}) against r_d (dashed)")
    fig.tight_layout()
    fig.savefig(figs / "xy_paths.png", dpi=80)
    plt.close(fig)


def _tracking_errors(figs: Path, problem: Problem, settings: list[str], solvers: list[str], by: dict) -> None:
    """``tracking_error.png``: the worst arm's tracking error (m) against time (s), one panel per
    setting, one line per solver."""
    rows, cols = _grid(settings)
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3.2 * rows), squeeze=False, sharey=True)
    for ax, setting in zip(axes.ravel(), settings):
        for solver in solvers:
            tr = by.get((setting, solver))
            if tr is not None and len(tr.t):
                ax.semilogy(tr.t, np.maximum(tr.tracking_error, 1e-12), lw=0.8, label=solver)
        ax.set_title(setting, fontsize=9)
        ax.set_xlabel("t (s)")
        ax.set_ylabel("max_i tracking error (m)")
    for ax in axes.ravel()[len(settings) :]:
        ax.axis("off")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(f"{problem.name}: tracking error ||A_i - r_d||, worst arm")
    fig.tight_layout()
    fig.savefig(figs / "tracking_error.png", dpi=80)
    plt.close(fig)


def _joint_drifts(figs: Path, problem: Problem, settings: list[str], solvers: list[str], by: dict) -> None:
    """``joint_drift.png``: the worst arm's joint drift at T (rad) per setting and solver, grouped
    bars; a run that stopped early has no drift (the table says "not measured"): no bar, a marker
    saying so."""
    fig, ax = plt.subplots(figsize=(max(6, 1.4 * len(settings)), 3.6))
    width = 0.8 / max(1, len(solvers))
    missing = []
    for k, solver in enumerate(solvers):
        values = np.array([_drift_value(by.get((s, solver))) for s in settings])
        where = np.arange(len(settings)) + k * width
        measured = np.isfinite(values)
        ax.bar(where[measured], np.maximum(values[measured], 1e-12), width, label=solver, color=f"C{k}")
        missing += [(x, f"C{k}") for x in where[~measured]]
    ax.set_yscale("log")
    for x, colour in missing:
        ax.annotate("n/m", (x, 0.02), xycoords=("data", "axes fraction"), ha="center", fontsize=6, color=colour)
    ax.set_xticks(np.arange(len(settings)) + 0.4 - width / 2, settings, rotation=20, ha="right", fontsize=8)
    ax.set_ylabel("max |q(T) - q_d| (rad)")
    ax.legend(fontsize=7)
    title = f"{problem.name}: joint drift at T"
    ax.set_title(title + ("; n/m: not measured (the run stopped early)" if missing else ""), fontsize=9)
    fig.tight_layout()
    fig.savefig(figs / "joint_drift.png", dpi=80)
    plt.close(fig)


def _snapshots(figs: Path, problem: Problem, settings: list[str], by: dict, focus: str) -> None:
    """``snapshots_3d.png``: 3-D snapshots of the team from its link frames (m), under the focus
    solver on the perfect-model MuJoCo plant when it ran (else the first setting)."""
    setting = next((s for s in settings if s.startswith("mujoco")), settings[0])
    tr = by.get((setting, focus))
    if tr is not None and tr.snapshots:
        fig = plt.figure(figsize=(12, 4))
        for n, (t, q) in enumerate(sorted(tr.snapshots.items()), start=1):
            ax = fig.add_subplot(1, len(tr.snapshots), n, projection="3d")
            for line in link_points(problem, q):
                ax.plot(line[:, 0], line[:, 1], line[:, 2], "-o", ms=2, lw=1.5)
            ax.set_title(f"t = {t:g} s", fontsize=9)
            ax.set_xlabel("x (m)")
            ax.set_ylabel("y (m)")
            ax.set_zlabel("z (m)")
            ax.view_init(elev=25, azim=-60)
            equal_axes_3d(ax)
        fig.suptitle(f"{problem.name}: the team ({focus}, {setting}) from its link frames")
        fig.tight_layout()
        fig.savefig(figs / "snapshots_3d.png", dpi=80)
        plt.close(fig)


def _drift_value(trace: Trace | None) -> float:
    """The worst arm's joint drift (rad) of a trace, NaN when it is not measured (no trace, no
    step, or a run that stopped early)."""
    if trace is None or not trace.drift.size or not np.isfinite(trace.drift).all():
        return math.nan
    return float(trace.drift.max())


def _effort(table: pd.DataFrame) -> list[str]:
    """What the tracking costs: per MuJoCo setting, the range over the solvers whose run
    completed of the commanded ``qdd_rms`` (rad/s^2) and the applied ``torque_rms`` (N m),
    against the perfect model's (Markdown lines; none when the table has no such columns or no
    completed perfect-model run). A run that stopped early is left out: its numbers are those
    of a blow-up."""
    if not {"qdd_rms", "torque_rms"} <= set(table.columns):
        return []
    done = table[table["status"] == "solved"]
    perfect = done[done["setting"] == "mujoco (perfect model)"]
    if not len(perfect):
        return []

    def span(values: pd.Series) -> str:
        low, high = float(values.min()), float(values.max())
        return f"{low:.3g}" if f"{low:.3g}" == f"{high:.3g}" else f"{low:.3g}-{high:.3g}"

    lines = [
        "What the tracking costs: the commanded joint accelerations (`qdd_rms`, rad/s^2) and the applied torques "
        f"(`torque_rms`, N m), over the solvers whose run completed, against {span(perfect['qdd_rms'])} rad/s^2 "
        f"and {span(perfect['torque_rms'])} N m with the perfect model:",
        "",
    ]
    for setting, group in table.groupby("setting", sort=False):
        if setting == "mujoco (perfect model)" or group["torque_rms"].isna().all():
            continue  # the perfect model is the reference; the kinematic plant has no torques
        completed = group[group["status"] == "solved"]
        if not len(completed):
            lines.append(f"- **{setting}**: no run completed")
            continue
        lines.append(
            f"- **{setting}**: qdd RMS {span(completed['qdd_rms'])} rad/s^2, "
            f"torque RMS {span(completed['torque_rms'])} N m"
        )
    return [*lines, ""]


def _verdict(table: pd.DataFrame, success_error: float) -> list[str]:
    """Per mismatch setting, the solvers whose run was ``solved`` by the verdict (the ``success``
    column, :mod:`qpbench.analysis.verdict`: completed, every checked limit held, ``tracking_error_max``
    at most ``success_error`` m) and those whose run was not."""
    lines = []
    for setting, group in table.groupby("setting", sort=False):
        ok = group[group["success"].fillna(False).astype(bool)]
        bad = group[~group.index.isin(ok.index)]
        best = group.loc[group["tracking_error_max"].idxmin()] if group["tracking_error_max"].notna().any() else None
        text = f"- **{setting}**: keep tracking within {success_error:g} m: {', '.join(ok['solver']) or 'none'}"
        if len(bad):
            text += f"; lose it: {', '.join(f'{r.solver} ({r.tracking_error_max:.3g} m, {r.status})' for r in bad.itertuples())}"
        if best is not None:
            text += f"; smallest error {best['tracking_error_max']:.3g} m ({best['solver']})"
        lines.append(text)
    return lines


def _pivot(table: pd.DataFrame) -> list[str]:
    """Solvers down, settings across, ``tracking / drift`` in each cell (Markdown)."""
    settings = list(dict.fromkeys(table["setting"]))
    lines = ["| solver | " + " | ".join(settings) + " |", "|" + "---|" * (len(settings) + 1)]
    for solver, group in table.groupby("solver", sort=False):
        cells = {
            r.setting: f"{r.tracking_error_max:.3g} / {r.joint_drift_max:.3g}"
            + ("" if r.status == "solved" else f" ({r.status})")
            for r in group.itertuples()
        }
        lines.append(f"| {solver} | " + " | ".join(cells.get(s, "–") for s in settings) + " |")
    return lines


FIGURES = [
    ("X-Y paths", "figures/xy_paths.png"),
    ("Tracking error", "figures/tracking_error.png"),
    ("Joint drift", "figures/joint_drift.png"),
    ("The team at the start, middle and end (an analogue of Fig. 5(a); equal axes)", "figures/snapshots_3d.png"),
]


def write_study(
    out: Path,
    problem: Problem,
    table: pd.DataFrame,
    traces: list[Trace],
    solvers: dict,
    threads: int,
    command: str,
    settings=SETTINGS,
) -> Path:
    """``study.csv``, ``run.json``, the figures and ``report.md``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_with(out / "study.csv", lambda tmp: table.to_csv(tmp, index=False, float_format="%.6g"))
    meta = run_metadata(problem, solvers, threads, modes=("plant-study",))
    meta["settings"] = [
        {"setting": label, "mujoco": plant} for label, plant in settings if label in set(table["setting"])
    ]
    meta["command"] = command
    write_text(out / "run.json", json.dumps(meta, indent=2, default=str) + "\n")
    focus = next((s for s in ("ntznn", "exact") if s in set(table["solver"])), table["solver"].iloc[0])
    _figures(out, problem, traces, focus)
    return render_study(out)


#: The study's opening paragraph (what it is an analogue of).
INTRODUCTION = (
    "An analogue of the paper's Fig. 5, not a reproduction: the paper runs UR5 arms on the pentagram (Sec. V-B "
    "parameters) in CoppeliaSim (Sec. V-C); here the same task and gains drive the arms through their dynamics "
    "in MuJoCo by computed torque, against the kinematic plant, and the same task under model mismatch and weak "
    "motors."
)
#: What the table's columns mean; ``$transient`` (s) and ``$effort`` (the effort columns, or why absent).
COLUMNS_TEXT = string.Template(
    "`tracking_error_max` (m) after $transient s, `tracking_error_final` (m, worst arm at T), $effort"
    "`joint_drift_max` = max |q(T) - q_d| (rad; – where not measured), `saturation_fraction`: the share of "
    "(step, joint) pairs whose commanded torque passed its limit, `torque_max` (N m): the largest applied joint "
    "torque."
)
EFFORT_TEXT = (
    "`qdd_rms` (rad/s^2): the RMS of the commanded joint accelerations over every step and joint, "
    "`torque_rms` (N m): the RMS of the applied joint torques over every step and joint, "
)
NO_EFFORT_TEXT = "(this study predates the `qdd_rms` and `torque_rms` columns) "


def render_study(out: Path) -> Path:
    """Write ``report.md`` of a study directory from its ``study.csv``, ``run.json`` and figures."""
    out = Path(out)
    meta = json.loads((out / "run.json").read_text())
    table = pd.read_csv(out / "study.csv", converters={"reason": str})
    metrics = meta["resolved_problem"]["metrics"]
    effort = EFFORT_TEXT if {"qdd_rms", "torque_rms"} <= set(table.columns) else NO_EFFORT_TEXT
    lines = [
        *_header(meta),
        "## Settings",
        "",
        "Each setting changes only the plant; the controller (the QP and its computed torque) is the same.",
        "",
        *(f"- **{s['setting']}**: {_setting_text(s['mujoco'])}" for s in meta["settings"]),
        "",
        "## Tracking and drift per setting and solver",
        "",
        COLUMNS_TEXT.substitute(transient=f"{metrics['transient']:g}", effort=effort),
        "",
        markdown_table(table, COLUMNS),
        "",
        *_effort(table),
        *_stopped(table),
        "## Which solvers keep tracking",
        "",
        *_verdict(table, metrics["success_error"]),
        "",
        "## Closing note: tracking and drift per solver and plant",
        "",
        "`tracking_error_max` (m) / `joint_drift_max` (rad), from the table above.",
        "",
        *_pivot(table),
        "",
        "## Figures",
        "",
    ]
    for title, path in FIGURES:
        if (out / path).is_file():
            lines += [f"### {title}", "", f"![{title}]({path})", ""]
    write_text(out / "report.md", "\n".join(lines))
    return out / "report.md"


def _header(meta: dict) -> list[str]:
    """The title, the introduction, the command and the run's problem, plant and machine."""
    resolved = meta["resolved_problem"]
    mujoco = resolved["simulation"].get("mujoco", {})
    return [
        f"# qpbench plant study: {meta['problem']}",
        "",
        INTRODUCTION,
        "",
        f"`{meta.get('command', 'python -m qpbench.apps.studies.plants')}`",
        "",
        f"- problem hash: `{meta['problem_hash']}`; seed {meta['seed']}; {resolved['arms']['count']} arms, "
        f"{resolved['time']['duration']:g} s at tau = {resolved['time']['period']:g} s",
        f"- MuJoCo plant: integrator {mujoco.get('integrator', 'RK4')}, {mujoco.get('substeps', 4)} substeps per "
        "control period, computed torque `tau = M(q) qdd + n(q, qd)` from the controller's pinocchio model, "
        "torque limits from the robot files",
        f"- machine: {meta['machine']['cpu']}, {meta['machine']['cpu_count']} cores; threads {meta['threads']}",
        "",
    ]


def _setting_text(mujoco: dict | None) -> str:
    """A setting's plant: the kinematic one (``mujoco`` None), or MuJoCo with its changes."""
    if mujoco is None:
        return "the accelerations integrated exactly (semi-implicit Euler)"
    return "MuJoCo, " + (", ".join(f"`{k} = {v}`" for k, v in mujoco.items()) or "the controller's own model")


def _stopped(table: pd.DataFrame) -> list[str]:
    """The runs that stopped early, each with its step and reason (nothing when none did)."""
    stopped = table[table["status"] != "solved"]
    if not len(stopped):
        return []
    return [
        "Runs that stopped early (the metrics of a stopped run cover the steps it ran; its drift is not measured):",
        "",
        *(f"- {r.setting} / {r.solver}: {r.status} at step {r.failed_step}: {r.reason}" for r in stopped.itertuples()),
        "",
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m qpbench.apps.studies.plants", description=__doc__.split("\n\n")[0])
    parser.add_argument("problem", help="a built-in problem name or a problem file")
    parser.add_argument("--solvers", default="paper", help="a solver configuration or comma-separated backends")
    parser.add_argument("--settings", default="all", help="comma-separated setting numbers (0-based) or 'all'")
    parser.add_argument("--set", action="append", default=[], dest="overrides", help="key=value problem overrides")
    parser.add_argument("--out", help="output directory (default: qpbench-results/<problem>-plants/)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--render", action="store_true", help="only rewrite report.md of --out from its files")
    args = parser.parse_args(argv)
    if args.render:
        print(
            f"wrote {render_study(Path(args.out) if args.out else Path('qpbench-results') / f'{args.problem}-plants')}"
        )
        return 0

    problem = load_problem(args.problem, args.overrides)
    entries = resolve_solvers(args.solvers, problem)
    chosen = SETTINGS if args.settings == "all" else [SETTINGS[int(i)] for i in args.settings.split(",")]
    with threadpool_limits(limits=args.threads):
        table, traces = run_study(
            problem, entries, chosen, progress=lambda s, e: print(f"  {s} / {e}", file=sys.stderr, flush=True)
        )
    out = Path(args.out) if args.out else Path("qpbench-results") / f"{problem.name}-plants"
    solvers = {
        e.label: {"backend": e.backend, "settings": e.create().settings, "threads": args.threads} for e in entries
    }
    command = "python -m qpbench.apps.studies.plants " + " ".join(argv if argv is not None else sys.argv[1:])
    path = write_study(out, problem, table, traces, solvers, args.threads, command, chosen)
    print(table[COLUMNS].to_string(index=False, float_format=lambda v: f"{v:.3g}"))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
