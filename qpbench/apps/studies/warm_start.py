"""Warm-start gains on real time-varying sequences: per solver that warm starts, the per-step
ratio warm/cold of iterations and solve time, and how it moves with the active-set changes of
the step, over the limited, torque, fast and handover problems (docs/warm-start.md).

Each problem's open loop (the reference sequence of its closed loop with the exact backend) is
replayed through each solver warm and cold, in the same process, one after the other on the same
QPs (:func:`qpbench.engine.harness.open_loop`); the ratios and the changes are
:mod:`qpbench.analysis.warm_start`'s. The committed form is ``reports/warm-start/``:
``README.md``, ``gains.csv`` and ``gain_by_changes.png``::

    python -m qpbench.apps.studies.warm_start --out reports/warm-start
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import matplotlib.pyplot as plt
import pandas as pd

from qpbench.analysis.warm_start import CHANGE_BINS, active_set_changes, gain_by_changes, gain_summary, paired_steps
from qpbench.core.atomic import write_with
from qpbench.core.records import open_loop_frame
from qpbench.engine.harness import open_loop
from qpbench.engine.replay import default_cache_dir, reference_sequence
from qpbench.engine.solver_config import SolverEntry, load_solver_config
from qpbench.report.markdown import markdown_table
from qpbench.spec.problem import load_problem

PROBLEMS = ("pentagram-limited", "pentagram-torque", "pentagram-fast", "handover")
#: The warm-starting backends of the high-accuracy configuration the study replays.
SOLVERS = ("osqp", "proxsuite", "qpalm")


def study_entries(problem, labels: tuple[str, ...] = SOLVERS) -> list[SolverEntry]:
    """The high-accuracy entries of ``labels`` (their warm and cold runs come from the open loop)."""
    entries = [e for e in load_solver_config("high-accuracy", problem) if e.label in labels]
    return [e for e in entries if e.capabilities.warm_start]


def run_problem(name: str, labels: tuple[str, ...] = SOLVERS, steps: int | None = None) -> tuple[list, list]:
    """The summary rows and the rows by changes per step of one problem."""
    problem = load_problem(name)
    sequence = reference_sequence(problem, steps, default_cache_dir())
    runs = open_loop(problem, study_entries(problem, labels), sequence=sequence)
    frame = open_loop_frame(runs)
    changes = None
    if sequence.limits is not None:
        changes = {"step": [int(qp.step) for qp in sequence.qps]}
        changes.update({k: v.tolist() for k, v in active_set_changes(sequence.limits).items()})
    summary, by_changes = [], []
    for base in labels:
        if f"{base} (warm)" not in set(frame["solver"]):
            continue
        pairs = paired_steps(frame, base, changes)
        summary.append({"problem": name, **gain_summary(pairs, base)})
        if changes is not None:
            by_changes += [{"problem": name, **row} for row in gain_by_changes(pairs, base)]
    return summary, by_changes


def figure(by_changes: pd.DataFrame, target: Path) -> None:
    """The median time ratio warm/cold per bin of changes, one panel per problem, one line per solver."""
    problems = list(dict.fromkeys(by_changes["problem"]))
    order = [label for _, _, label in CHANGE_BINS]
    fig, axes = plt.subplots(1, len(problems), figsize=(3.2 * len(problems), 3.2), sharey=True, squeeze=False)
    for ax, problem in zip(axes[0], problems):
        part = by_changes[by_changes["problem"] == problem]
        for solver, rows in part.groupby("solver", sort=False):
            rows = rows.set_index("changes_per_step").reindex([b for b in order if b in set(rows["changes_per_step"])])
            ax.plot(rows.index, rows["time_ratio_median"], "-o", ms=3, label=solver)
        ax.axhline(1.0, color="grey", lw=0.8, ls="--")
        ax.set_yscale("log")
        ax.set_title(problem, fontsize=9)
        ax.set_xlabel("active-set changes at the step")
    axes[0][0].set_ylabel("median solve time warm / cold")
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    write_with(target, lambda tmp: fig.savefig(tmp, dpi=90, format="png"))
    plt.close(fig)


def render(summary: pd.DataFrame, by_changes: pd.DataFrame, command: str) -> str:
    return "\n".join(
        [
            "# Warm start against cold on time-varying QP sequences",
            "",
            f"Regenerate: `{command}` (docs/warm-start.md says what is measured).",
            "",
            "Each solver (high-accuracy settings) replays each problem's reference sequence warm and cold; at every "
            "step both solved, the ratio warm/cold of its iterations (steps where the cold solve counted at least "
            "one) and of its solve time. Below 1 the warm start gains. Timings on a shared machine, the two runs "
            "of a solver one after the other in one process: the time ratios carry that noise, the iteration "
            "ratios do not.",
            "",
            "## Percentiles of the ratios over the steps",
            "",
            markdown_table(summary, list(summary.columns)),
            "",
            "## Medians by the active-set changes of the step",
            "",
            "Bounds and rows of `G x <= h` entering or leaving the reference's active set between the step and "
            "the one before (`qpbench.analysis.warm_start`).",
            "",
            markdown_table(by_changes, list(by_changes.columns)),
            "",
            "![median time ratio by active-set changes](gain_by_changes.png)",
            "",
        ]
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m qpbench.apps.studies.warm_start", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--out", required=True, help="output directory (README.md, gains.csv, gain_by_changes.png)")
    parser.add_argument("--problems", default=",".join(PROBLEMS), help="comma-separated problems")
    parser.add_argument("--solvers", default=",".join(SOLVERS), help="labels of high-accuracy.toml that warm start")
    parser.add_argument("--steps", type=int, default=None, help="replay steps 0..K only (default: all)")
    args = parser.parse_args(argv)
    out = Path(args.out)
    labels = tuple(s.strip() for s in args.solvers.split(",") if s.strip())
    summary, by_changes = [], []
    for name in (p.strip() for p in args.problems.split(",") if p.strip()):
        rows, binned = run_problem(name, labels, args.steps)
        summary += rows
        by_changes += binned
        print(f"{name}: done", flush=True)
    summary_frame, binned_frame = pd.DataFrame(summary), pd.DataFrame(by_changes)
    out.mkdir(parents=True, exist_ok=True)
    command = " ".join(["python -m qpbench.apps.studies.warm_start", *(argv if argv is not None else sys.argv[1:])])
    both = pd.concat(
        [summary_frame.assign(table="percentiles"), binned_frame.assign(table="by changes")], ignore_index=True
    )
    write_with(out / "gains.csv", lambda tmp: both.to_csv(tmp, index=False, float_format="%.4g"))
    if len(binned_frame):
        figure(binned_frame, out / "gain_by_changes.png")
    text = render(summary_frame, binned_frame, command)
    write_with(out / "README.md", lambda tmp: Path(tmp).write_text(text))
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
