"""The files of a robustness directory (``qpbench robustness``) and its ``report.md``: the
robustness table (task metrics per model, channel, amplitude and solver), the theory-vs-measured
table of the noise-tolerant solvers, and the robustness figure."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd

from qpbench.core.atomic import write_text, write_with
from qpbench.core.status import NOT_APPLICABLE
from qpbench.engine.rundir import check_files, file_digests
from qpbench.report.figures import robustness_figure
from qpbench.report.run import (  # named errors for a corrupt file (qpbench.report.run)
    markdown_table,
    read_meta,
    read_table,
    run_metadata,
    theory_section,
)
from qpbench.spec.problem import Problem

#: The data files of a robustness directory, checked against ``run.json`` before rendering.
DATA_FILES = ["robustness.csv", "theory.csv"]


def write_robustness(
    out_dir: Path,
    problem: Problem,
    table: pd.DataFrame,
    theory: pd.DataFrame,
    solvers: dict,
    threads: int,
    run_id: str | None = None,
    extra: dict | None = None,
) -> None:
    """``robustness.csv``, ``theory.csv``, ``run.json`` (with ``run_id``, the digests of the
    tables and ``extra``), the figure and ``report.md``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_with(out_dir / "robustness.csv", lambda tmp: table.to_csv(tmp, index=False, float_format="%.6g"))
    if len(theory):
        write_with(out_dir / "theory.csv", lambda tmp: theory.to_csv(tmp, index=False, float_format="%.6g"))
    meta = run_metadata(problem, solvers, threads, modes=("robustness",))
    meta.update({"kind": "robustness", "run_id": run_id, **(extra or {})})
    meta["files"] = file_digests(out_dir, DATA_FILES)
    write_text(out_dir / "run.json", json.dumps(meta, indent=2, default=str) + "\n")
    render_robustness(out_dir)


def render_robustness(out_dir: Path) -> Path:
    """Draw the figure and write ``report.md`` of a robustness directory from its files."""
    out_dir = Path(out_dir)

    meta = read_meta(out_dir)
    check_files(out_dir, meta, DATA_FILES)
    table = read_table(out_dir, "robustness.csv")
    theory = read_table(out_dir, "theory.csv")
    theory = pd.DataFrame() if theory is None else theory
    name, resolved, threads = meta["problem"], meta["resolved_problem"], meta["threads"]
    applicable = table[table["status"] != NOT_APPLICABLE]
    robustness_figure(
        applicable,
        "tracking_error_max",
        "max tracking error after the transient (m)",
        out_dir / "figures" / "robustness_tracking.png",
        f"{name}: robustness to noise",
    )
    labelled = table[table["status"] == NOT_APPLICABLE][["solver", "model", "channel"]].drop_duplicates()
    lines = [
        f"# qpbench robustness: {name}",
        "",
        f"- problem hash: `{meta['problem_hash']}`; seed {meta['seed']}",
        f"- machine: {meta['machine']['cpu']}, {meta['machine']['cpu_count']} cores; threads {threads}",
        "",
        "## Tracking error against noise amplitude",
        "",
        "Closed loop, each solver driving the arms with the noise on its channel. `tracking_error_max` in m "
        f"after {resolved['metrics']['transient']} s.",
        "",
        markdown_table(
            applicable,
            [
                "solver",
                "model",
                "channel",
                "amplitude",
                "status",
                "tracking_error_max",
                "tracking_error_final",
                "joint_drift_max",
                "qdd_norm_max",
            ],
        ),
        "",
    ]
    if len(labelled):
        lines += ["Not applicable (the channel does not exist in the backend):", ""]
        lines += [f"- {r.solver}: {r.model} noise on the {r.channel} channel" for r in labelled.itertuples()]
        lines.append("")
    if len(theory):
        lines += ["## Theory against measurement", "", *theory_section(theory)]
    lines += ["## Figure", "", "![robustness curves](figures/robustness_tracking.png)", ""]
    write_text(out_dir / "report.md", "\n".join(lines))
    return out_dir / "report.md"
