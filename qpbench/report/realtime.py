"""The real-time study's report (:mod:`qpbench.apps.studies.realtime`), rendered from its files alone.

The files of the study directory: ``period.csv`` (the control-rate frontier), ``budget.csv``
(tracking against the per-step iteration budget), ``speed.csv`` (measured latency against the
slowdown ``speed``), ``trigger.csv`` (event-triggered solving), ``precision.csv`` (the
work-precision diagram of the open loop) and ``study.json`` (the study file, versions and
machine of each sweep). ``report.md`` gives, per solver, the largest stable period, the smallest
iteration budget that tracks within 1e-3 m, the largest slowdown at which it still meets 99 % of
its deadlines, the work-precision table ranked within accuracy classes, and the solves saved by
event triggering at their tracking cost; each with its figure.
"""

from __future__ import annotations

import json
import math
import string
from pathlib import Path
from typing import Any

import matplotlib
import pandas as pd

from qpbench.core.atomic import write_text
from qpbench.core.errors import RecordFileError
from qpbench.report.figures import save_figure
from qpbench.report.markdown import markdown_table
from qpbench.report.reference import compact_png

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from qpbench.core.status import NOT_APPLICABLE

FILES = {
    "period": "period.csv",
    "budget": "budget.csv",
    "speed": "speed.csv",
    "trigger": "trigger.csv",
    "precision": "precision.csv",
    "timing": "timing.csv",
    "compensation": "compensation.csv",
}
#: The problems' ``metrics.success_error`` (m), drawn as the figures' reference line; whether a run
#: "tracks" is its verdict (:func:`_tracks`).
TRACKS = 1e-3
#: The share of deadlines a solver must meet at a slowdown to "meet 1 kHz".
MEETS = 0.99
#: Accuracy classes of the work-precision table: median relative primal error at most ...
CLASSES = ((1e-9, "<= 1e-9"), (1e-6, "<= 1e-6"), (1e-3, "<= 1e-3"), (math.inf, "> 1e-3"))


def _read(out: Path, sweep: str) -> pd.DataFrame | None:
    path = out / FILES[sweep]
    return pd.read_csv(path, keep_default_na=True) if path.is_file() else None


def _tracks(frame: pd.DataFrame) -> pd.Series:
    """The runs whose verdict is ``solved`` (the ``success`` column of :func:`qpbench.analysis.verdict.judge`:
    completed, every checked limit held, commands received, tracking within ``metrics.success_error``
    or the reference loop's error): the one rule of every loop mode, never a rule of the study's own."""
    return frame["success"].fillna(False).astype(bool)


def _per_solver(frame: pd.DataFrame, summarise) -> pd.DataFrame:
    """One row per (problem, solver) that ran (not labelled not applicable at every value):
    ``summarise(group)``'s columns after the problem and the solver."""
    rows = []
    for (problem, solver), group in frame.groupby(["problem", "solver"], sort=False):
        if not (group["status"] == NOT_APPLICABLE).all():
            rows.append({"problem": problem, "solver": solver, **summarise(group)})
    return pd.DataFrame(rows)


def _first(group: pd.DataFrame, column: str) -> float:
    return group[column].iloc[0] if len(group) else math.nan


def largest_stable_period(frame: pd.DataFrame) -> pd.DataFrame:
    """Per problem and solver, the largest period (ms) whose run completed, and the largest whose
    verdict is ``solved`` (:func:`_tracks`: tracked, no limit broken; "–": none)."""

    def summarise(group: pd.DataFrame) -> dict[str, float]:
        done = group[group["status"] == "solved"]
        good = group[_tracks(group)]  # (a broken limit is not solved: docs/verdicts.md)
        return {
            "largest_completed_ms": done["period_ms"].max() if len(done) else math.nan,
            "largest_tracking_ms": good["period_ms"].max() if len(good) else math.nan,
            "diverged_from_ms": group[group["status"] == "diverged"]["period_ms"].min(),
        }

    return _per_solver(frame, summarise)


def smallest_budget(frame: pd.DataFrame) -> pd.DataFrame:
    """Per problem and solver, the smallest iteration budget whose verdict is ``solved``
    (:func:`_tracks`: tracked with no limit broken), and the budget-hit rate there."""

    def summarise(group: pd.DataFrame) -> dict[str, float]:
        good = group[_tracks(group)].sort_values("value")
        return {
            "smallest_tracking_budget": _first(good, "value"),
            "budget_hit_rate_there": _first(good, "budget_hit_rate"),
            "tracking_error_at_1": _first(group[group["value"] == group["value"].min()], "tracking_error_max"),
        }

    return _per_solver(frame, summarise)


def largest_slowdown(frame: pd.DataFrame) -> pd.DataFrame:
    """Per problem and solver, the largest slowdown ``1 / speed`` at which it met at least
    :data:`MEETS` of its deadlines (and the tracking error there)."""

    def summarise(group: pd.DataFrame) -> dict[str, float]:
        met = group[(group["deadline_miss_rate"] <= 1 - MEETS) & (group["status"] == "solved")].sort_values("value")
        return {
            "largest_slowdown": 1.0 / _first(met, "value"),
            "miss_rate_there": _first(met, "deadline_miss_rate"),
            "latency_p99_there": _first(met, "latency_p99"),
            "tracking_error_there": _first(met, "tracking_error_max"),
            "miss_rate_at_speed_1": _first(group[group["value"] == group["value"].max()], "deadline_miss_rate"),
        }

    return _per_solver(frame, summarise)


def accuracy_classes(frame: pd.DataFrame) -> pd.DataFrame:
    """The work-precision rows with their accuracy class (median relative primal error) and the
    runtime rank within it (1 = fastest median solve)."""
    frame = frame.copy()
    error = frame["primal_error_rel_median"].fillna(math.inf)
    frame["accuracy_class"] = [next(label for bound, label in CLASSES if e <= bound) for e in error]
    order = {label: i for i, (_, label) in enumerate(CLASSES)}
    frame["class_order"] = frame["accuracy_class"].map(order)
    frame["rank_in_class"] = frame.groupby("accuracy_class")["solve_time_median_us"].rank(method="min")
    return frame.sort_values(["class_order", "rank_in_class", "solver"]).drop(columns="class_order")


def best_class(precision: pd.DataFrame) -> pd.DataFrame:
    """Per solver, the tightest accuracy class any of its tolerance settings reached in the open
    loop (:func:`accuracy_classes`) with every step solved, and that setting."""
    ranked = accuracy_classes(precision)
    order = {label: i for i, (_, label) in enumerate(CLASSES)}
    ranked = ranked[ranked["solved_share"] >= 1.0].assign(order=lambda f: f["accuracy_class"].map(order))
    best = ranked.sort_values(["order", "solve_time_median_us"]).drop_duplicates("solver")
    return best[["solver", "accuracy_class", "settings"]].rename(columns={"settings": "class_settings"})


#: The columns of the real-time table (:func:`realtime_table`).
TABLE_COLUMNS = [
    "problem",
    "solver",
    "status",
    "cpu_time_max_us",
    "cpu_time_p999_us",
    "cpu_time_max_step",
    "iterations_at_cpu_max",
    "miss_rate_1khz",
    "deadline_miss_rate",
    "accuracy_class",
    "smallest_tracking_budget",
    "status_hold",
    "infeasible_hold",
    "status_zero",
    "infeasible_zero",
]


def _infeasible(row) -> str:
    """``yes (step k)`` when a run stopped at a QP its solver found infeasible (the status, or the
    reason, says infeasible), else ``no``."""
    text = f"{row.status} {row.reason}"
    if "infeasible" not in text.lower():
        return "no"
    step = getattr(row, "failed_step", None)
    return f"yes (step {int(step)})" if step is not None and step == step and step >= 0 else "yes"


def realtime_table(out: Path) -> pd.DataFrame | None:
    """The real-time table, per problem and solver: from the timing sweep's ``hold`` runs (measured
    latency at 1 kHz, wall clock), the worst-case and p99.9 CPU time of conversion + solve (µs),
    its step and the iterations there, ``miss_rate_1khz`` (build + conversion + solve CPU time
    past 1 ms) and the wall-clock ``deadline_miss_rate``; the tightest accuracy class of the open
    loop (``precision``); the budget-frontier point (``smallest_tracking_budget``, ``budget``);
    and, per ``on_miss`` of the sweep, the run's status and whether it stopped at a QP found
    infeasible (``infeasible_<on_miss>``: ``yes`` with its step, or ``no``). None without a timing
    sweep."""
    timing = _read(out, "timing")
    if timing is None:
        return None
    table = timing[timing["value"] == "hold"].drop(columns="value")
    for mode, group in timing.groupby("value"):
        infeasible = group.assign(
            flag=[_infeasible(r) for r in group.itertuples()], outcome=group["status"].astype(str)
        )[["problem", "solver", "flag", "outcome"]]
        infeasible = infeasible.rename(columns={"flag": f"infeasible_{mode}", "outcome": f"status_{mode}"})
        table = table.merge(infeasible, on=["problem", "solver"], how="left")
    precision = _read(out, "precision")
    if precision is not None:
        table = table.merge(best_class(precision), on="solver", how="left")
    budget = _read(out, "budget")
    if budget is not None:
        table = table.merge(
            smallest_budget(budget)[["problem", "solver", "smallest_tracking_budget"]],
            on=["problem", "solver"],
            how="left",
        )
    return table


def _whole(frame: pd.DataFrame, columns: list[str]) -> pd.DataFrame:
    """``frame`` with ``columns`` shown as whole numbers ("–" where missing)."""
    shown = frame.copy()
    for column in columns:
        if column in shown:
            shown[column] = [str(int(v)) if v == v else "–" for v in shown[column]]
    return shown


def _table_lines(out: Path) -> list[str]:
    """The real-time table's section (:func:`realtime_table`), or nothing without a timing sweep."""
    table = realtime_table(out)
    if table is None:
        return []
    return [
        "## The real-time table",
        "",
        "Per problem and solver, from the timing sweep (measured latency at 1 kHz, the wall clock counting, "
        '`on_miss = "hold"`): the worst case and p99.9 of conversion + solve on the loop thread\'s CPU clock '
        "(µs; solves after step 0), its step and the iterations there, `miss_rate_1khz` (the share whose "
        "build + conversion + solve CPU time passes 1 ms: what this core would miss unloaded), the wall-clock "
        "`deadline_miss_rate` of the same run (the machine's load included), the tightest accuracy class of the "
        "open loop (work-precision diagram below), the budget frontier's `smallest_tracking_budget` (iterations "
        "per step whose run was `solved`; – without a budget sweep), and per `on_miss` whether a QP became "
        "infeasible (`yes`, with the step where recorded) or `no`, beside the run's status.",
        "",
        markdown_table(_whole(table, ["cpu_time_max_step", "iterations_at_cpu_max"]), TABLE_COLUMNS),
        "",
    ]


def _compensation_lines(out: Path, figures: Path) -> list[str]:
    """The compensation sweep's section: the tracking error and the status against the fixed
    delay, with and without prediction."""
    frame = _read(out, "compensation")
    if frame is None:
        return []
    parts = frame["value"].astype(str).str.split(":", expand=True)
    frame = frame.assign(delay_steps=parts[0].astype(int), compensate=parts[1], plant=parts[2])
    keys = ["problem", "plant", "solver", "delay_steps"]
    wide = frame.pivot_table(index=keys, columns="compensate", values="tracking_error_max", aggfunc="first")
    status = frame.pivot_table(index=keys, columns="compensate", values="status", aggfunc="first")
    table = pd.concat([wide.add_prefix("tracking_error_max_"), status.add_prefix("status_")], axis=1).reset_index()
    fig, ax = plt.subplots(figsize=(7, 4))
    for (solver, plant, mode), group in frame.groupby(["solver", "plant", "compensate"], sort=False):
        group = group.sort_values("delay_steps")
        error = group["tracking_error_max"].where(group["status"] != "diverged", 1.0).clip(upper=1.0)
        ax.plot(group["delay_steps"], error, "o-" if mode == "predict" else "s--",
                ms=3, label=f"{solver}, {plant}, {mode}")  # fmt: skip
    ax.set_yscale("log")
    ax.set_xlabel("fixed delay (steps of the period)")
    ax.set_ylabel("tracking error max (m; 1: diverged)")
    ax.axhline(TRACKS, color="black", ls=":", lw=1)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    save_figure(fig, figures / "compensation.png")
    return _section(
        "Delay compensation",
        "A fixed transport delay of d steps (the answer of step k acts at t_{k+d}; deadline 1 s, so no miss), "
        'without compensation and with `compensate = "predict"`: the QP of step k built for t_{k+d} and the state '
        "predicted there from the commands already in the pipeline (the controller's kinematic model: exact for "
        "the kinematic plant, which a test checks to 1e-10 rad; for MuJoCo the commanded accelerations taken as "
        "realised, whatever the plant's payload). The tracking error (m, after the transient) and the status at "
        "each delay, per plant and compensation.",
        table,
        [
            "problem",
            "plant",
            "solver",
            "delay_steps",
            "tracking_error_max_none",
            "tracking_error_max_predict",
            "status_none",
            "status_predict",
        ],
        "compensation",
        frame.assign(value=frame["delay_steps"]),
    )


def _frontier_figure(frame: pd.DataFrame, x: str, xlabel: str, y: str, ylabel: str, target: Path, title: str) -> None:
    problems = list(dict.fromkeys(frame["problem"]))
    solvers = list(dict.fromkeys(frame["solver"]))
    colours = {s: plt.get_cmap("tab10")(i % 10) for i, s in enumerate(solvers)}
    fig, axes = plt.subplots(1, len(problems), figsize=(4.2 * len(problems), 3.8), squeeze=False)
    drawn: dict[str, Any] = {}
    for ax, problem in zip(axes[0], problems):
        sub = frame[(frame["problem"] == problem) & (frame["status"] != NOT_APPLICABLE)]
        for solver, group in sub.groupby("solver", sort=False):
            group = group.sort_values(x)
            values = group[y].where(group["status"] == "solved")  # nothing drawn for a run that stopped
            (drawn[solver],) = ax.plot(group[x], values, marker="o", ms=3, color=colours[solver], label=solver)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ticks = sorted(frame[x].unique())
        ax.set_xticks(ticks)
        ax.set_xticklabels([f"{v:g}" for v in ticks], fontsize=7)
        ax.minorticks_off()
        ax.axhline(TRACKS, color="grey", lw=0.8, ls="--")
        ax.set_xlabel(xlabel)
        ax.set_title(problem, fontsize=9)
        ax.grid(True, which="major", alpha=0.3)
    axes[0][0].set_ylabel(ylabel)
    fig.legend([drawn[s] for s in solvers if s in drawn], [s for s in solvers if s in drawn], fontsize=7,
               loc="lower center", ncol=min(len(drawn), 8), frameon=False)  # fmt: skip
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    save_figure(fig, target)


def _precision_figure(frame: pd.DataFrame, target: Path) -> None:
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for solver, group in frame.groupby("solver", sort=False):
        group = group.sort_values("primal_error_rel_median")
        ax.plot(
            group["primal_error_rel_median"].clip(lower=1e-17), group["solve_time_median_us"], marker="o", label=solver
        )
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("median relative primal error ||x - x*|| / max(1, ||x*||)")
    ax.set_ylabel("median solve time (us)")
    ax.set_title("Work-precision diagram (open loop, pentagram)", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, target)


def _trigger_figure(frame: pd.DataFrame, target: Path) -> None:
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for solver, group in frame[frame["status"] == "solved"].groupby("solver", sort=False):
        group = group.sort_values("value")
        saved = group["solves_skipped"] / (group["solves"] + group["solves_skipped"])
        ax.plot(saved, group["tracking_error_max"], marker="o", label=solver)
    ax.set_yscale("log")
    ax.set_xlabel("share of solves saved by the event trigger")
    ax.set_ylabel("tracking error max (m)")
    ax.set_title("Event-triggered solving: solves saved against tracking", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, target)


def _section(
    title: str, text: str, table: pd.DataFrame, columns: list[str], figure: str, rows: pd.DataFrame | None = None
) -> list[str]:
    """A report section: its heading, its text, its table, the runs of ``rows`` that failed (a
    solver's own failure, not a divergence, with its reason) and its figure (``figures/<figure>.png``)."""
    lines = [f"## {title}", "", text, "", markdown_table(table, columns), ""]
    failed = rows[rows["status"] == "failed"] if rows is not None else ()
    if len(failed):
        lines += ["Runs that failed (the solver's own failure, not a divergence):", ""]
        lines += [f"- {r.problem}, {r.solver} at {r.value:g}: {r.reason}" for r in failed.itertuples()] + [""]
    return lines + [f"![{title}](figures/{figure}.png)", ""]


def _meta(out: Path) -> dict[str, Any]:
    """The records of the sweeps in ``out`` (``<sweep>.json``), by sweep."""
    sweeps = {}
    for sweep in FILES:
        path = out / f"{sweep}.json"
        if path.is_file():
            try:
                sweeps[sweep] = json.loads(path.read_text(encoding="utf-8"))
            except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
                raise RecordFileError(
                    f"{path}: cannot be read as JSON ({type(exc).__name__}); run the study's {sweep} sweep again"
                ) from None
            if not isinstance(sweeps[sweep], dict):
                raise RecordFileError(f"{path}: is not the record of a real-time sweep; run the {sweep} sweep again")
    return sweeps


#: The study's opening paragraph.
INTRODUCTION = (
    "Time, latency and compute budgets acting on the arms (`[realtime]`, `qpbench.engine.realtime`). "
    "Each sweep changes one field of the problem and runs every solver in closed loop; the work-precision "
    "diagram replays the open loop. Regenerate with "
    "`python -m qpbench.apps.studies.realtime sweeps/realtime.toml --out reports/realtime`."
)
#: What each section's table says; ``$tracks`` (m), ``$meets`` (a share), ``$defaults`` (the
#: solvers' own tolerances) are filled in.
PERIOD_TEXT = string.Template(
    "The ideal loop (every answer acting at once) at each control period; `largest_completed_ms`: the "
    "largest period whose run completed (no divergence), `largest_tracking_ms`: the largest whose run also "
    "was `solved` (docs/verdicts.md: it tracked within its problem's `metrics.success_error`, $tracks m for "
    "the pentagram's, and no checked limit broke), `diverged_from_ms`: the smallest period "
    "at which it diverged. A point-to-point task starts away from its point, so its tracking error after "
    "the transient includes the approach: read its `largest_completed_ms` (and its final error in the "
    "sweep's CSV)."
)
BUDGET_TEXT = string.Template(
    "Each step's solve capped at `realtime.iterations` through the solver's own setting (OSQP, ProxQP, "
    "Clarabel `max_iter`; best-response's rounds), its iterate applied when the cap stops it; the dynamic "
    "solvers make one update per step and the direct solves have no iterations (their rows are the "
    "reference). `smallest_tracking_budget`: the smallest budget whose run was `solved` (docs/verdicts.md: "
    "tracked within its problem's `metrics.success_error`, $tracks m for the pentagram's, no checked limit "
    "broken: a budget whose iterates break a joint limit does not count)."
)
SPEED_TEXT = string.Template(
    "Each solve's measured time (conversion, solve and the QP's build) divided by `speed` is its latency, "
    "rounded up to whole periods; one solver, busy until it answers; a late answer is dropped. "
    "`largest_slowdown`: the largest `1 / speed` at which it still met $meets of its 1 ms deadlines. "
    "**Not bit-reproducible**: the latencies are this machine's timings under its load at the time (above)."
)
PRECISION_TEXT = string.Template(
    "The exact backend's closed-loop QPs of the pentagram, replayed by each solver at each of its tolerance "
    "settings: median solve time against median relative primal error. Speed compares within an accuracy "
    "class only (`rank_in_class`, 1 = fastest). The runs and reference reports that give a solver no "
    "tolerance (`solvers/default.toml`, the default of `qpbench run`) use its own defaults: "
    "$defaults, so their runtime tables mix these classes; each report's `run.json` records every setting."
)
TRIGGER_TEXT = (
    'With `realtime.trigger = "error"` a step is solved only when the worst tracking error or the worst '
    "end-effector displacement since the last solve reaches `threshold` (m); otherwise the last command is "
    "kept. Threshold 0 solves every step (the ideal loop, bit for bit)."
)
#: Each section's table columns.
PERIOD_COLUMNS = ["problem", "solver", "largest_completed_ms", "largest_tracking_ms", "diverged_from_ms"]
BUDGET_COLUMNS = ["problem", "solver", "smallest_tracking_budget", "budget_hit_rate_there", "tracking_error_at_1"]
SPEED_COLUMNS = [
    "problem",
    "solver",
    "largest_slowdown",
    "miss_rate_there",
    "latency_p99_there",
    "tracking_error_there",
    "miss_rate_at_speed_1",
]
PRECISION_COLUMNS = [
    "accuracy_class",
    "rank_in_class",
    "solver",
    "settings",
    "solve_time_median_us",
    "solve_time_p95_us",
    "primal_error_rel_median",
    "primal_error_rel_max",
    "solved_share",
]
TRIGGER_COLUMNS = [
    "problem",
    "solver",
    "threshold_m",
    "status",
    "solves",
    "solves_saved",
    "tracking_error_max",
    "tracking_error_final",
]


def render_study(out: str | Path) -> Path:
    """``report.md`` and the figures of a real-time study directory, from its files."""
    out = Path(out)
    if not any((out / name).is_file() for name in (*FILES.values(), *(f"{sweep}.json" for sweep in FILES))):
        raise RecordFileError(
            f"{out}: holds no file of a real-time study ({', '.join(FILES.values())}); run the study with "
            f"--out {out} first"
        )
    meta = _meta(out)
    figures = out / "figures"
    figures.mkdir(exist_ok=True)
    lines = _intro_lines(meta)
    lines += _table_lines(out)
    lines += _compensation_lines(out, figures)
    lines += _period_lines(out, figures)
    lines += _budget_lines(out, figures)
    lines += _speed_lines(out, figures)
    lines += _precision_lines(out, figures, meta)
    lines += _trigger_lines(out, figures)
    for figure in figures.glob("*.png"):  # committed as palette PNGs where that is smaller
        compact_png(figure)
    path = out / "report.md"
    write_text(path, "\n".join(lines))
    return path


def _intro_lines(meta: dict[str, Any]) -> list[str]:
    """The title, the introduction, the problems and their overrides, and each sweep's machine,
    load and version."""
    lines = ["# qpbench real-time study", "", INTRODUCTION, ""]
    problems = next((info.get("config", {}).get("problems") for info in meta.values()), None)
    if problems:
        lines.append(
            "Problems and their overrides: "
            + "; ".join(f"{name} ({', '.join(over) or 'as shipped'})" for name, over in problems.items())
            + "."
        )
        lines.append("")
    for sweep, info in meta.items():
        m, loads = info.get("machine", {}), info.get("loads") or [math.nan]
        lines.append(
            f"- {sweep}: finished {info.get('finished', 'not yet (interrupted: rerun to resume)')} on "
            f"{m.get('cpu', '?')}, {m.get('cpu_count', '?')} cores, load average {min(loads):.1f} to "
            f"{max(loads):.1f} over its cells; qpbench {info.get('qpbench', '?')}, one thread"
        )
    lines.append("")
    return lines


def _period_lines(out: Path, figures: Path) -> list[str]:
    """The control-rate frontier (the period sweep), with its figure; nothing without the sweep."""
    period = _read(out, "period")
    if period is None:
        return []
    _frontier_figure(
        period, "period_ms", "control period (ms)", "tracking_error_max", "tracking error max (m)",
        figures / "period_frontier.png", "Control-rate frontier (ideal loop, no latency)",
    )  # fmt: skip
    text = PERIOD_TEXT.substitute(tracks=f"{TRACKS:g}")
    frontier = largest_stable_period(period)
    return _section("The control-rate frontier", text, frontier, PERIOD_COLUMNS, "period_frontier", period)


def _budget_lines(out: Path, figures: Path) -> list[str]:
    """The budget frontier (the iteration-budget sweep), with its figure; nothing without the sweep."""
    budget = _read(out, "budget")
    if budget is None:
        return []
    _frontier_figure(
        budget, "value", "iterations per step (realtime.iterations)", "tracking_error_max",
        "tracking error max (m)", figures / "budget_frontier.png", "Budget frontier (1 kHz, no latency)",
    )  # fmt: skip
    text = BUDGET_TEXT.substitute(tracks=f"{TRACKS:g}")
    return _section("The budget frontier", text, smallest_budget(budget), BUDGET_COLUMNS, "budget_frontier", budget)


def _speed_lines(out: Path, figures: Path) -> list[str]:
    """Where each solver stops meeting 1 kHz (the speed sweep, slowdown = 1 / speed), with its
    figure; nothing without the sweep."""
    speed = _read(out, "speed")
    if speed is None:
        return []
    speed = speed.assign(slowdown=1.0 / speed["value"])
    _frontier_figure(
        speed.assign(deadline_miss_rate=speed["deadline_miss_rate"].clip(lower=1e-4)), "slowdown",
        "slowdown 1 / speed", "deadline_miss_rate", "deadline miss rate (clipped at 1e-4)",
        figures / "speed_frontier.png", "Measured latency at 1 kHz against the controller's slowdown",
    )  # fmt: skip
    return _section(
        "Measured latency: where each solver stops meeting 1 kHz",
        SPEED_TEXT.substitute(meets=f"{MEETS:.0%}"),
        largest_slowdown(speed),
        SPEED_COLUMNS,
        "speed_frontier",
        speed,
    )


def _precision_lines(out: Path, figures: Path, meta: dict[str, Any]) -> list[str]:
    """The work-precision diagram (the open-loop precision sweep) ranked within accuracy classes,
    with the solvers' own default tolerances; nothing without the sweep."""
    precision = _read(out, "precision")
    if precision is None:
        return []
    _precision_figure(precision, figures / "work_precision.png")
    defaults = meta.get("precision", {}).get("default_tolerances", {})
    listed = "; ".join(
        f"{name} " + ", ".join(f"{k} = {v:g}" for k, v in values.items()) for name, values in defaults.items()
    )
    return _section(
        "Work-precision diagram (open loop)",
        PRECISION_TEXT.substitute(defaults=listed or "(not recorded)"),
        accuracy_classes(precision),
        PRECISION_COLUMNS,
        "work_precision",
    )


def _trigger_lines(out: Path, figures: Path) -> list[str]:
    """Event-triggered solving (the trigger sweep: solves saved against tracking), with its figure;
    nothing without the sweep."""
    trigger = _read(out, "trigger")
    if trigger is None:
        return []
    _trigger_figure(trigger, figures / "trigger_trade.png")
    table = trigger.assign(
        solves_saved=trigger["solves_skipped"] / (trigger["solves"] + trigger["solves_skipped"]),
        threshold_m=trigger["value"],
    )
    return _section("Event-triggered solving", TRIGGER_TEXT, table, TRIGGER_COLUMNS, "trigger_trade", trigger)
