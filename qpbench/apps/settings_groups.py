"""qpbenchmark's settings groups in a run's open loop (``qpbench run --settings-groups``).

The ``default`` group judges the run's own replays (its solvers with their configured settings)
against qpbenchmark's default tolerances. Each other group replays the same reference sequence
through the run's solvers again, each at that group's settings: the settings of the entry of the
shipped configuration named after the group (``solvers/high-accuracy.toml``,
``solvers/low-accuracy.toml``) with the same label, else with the same backend, else (a solver the
configuration does not list: a plugin, the exact backend) its own settings, said in the table's
``settings`` column. Each group's figures are :mod:`qpbench.analysis.settings_groups`'. A
replay that is ``not-applicable`` on every step (a backend without inequalities on a limited
problem) is left out of every group, as qpbenchmark runs a solver only on problems it takes.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from qpbench.analysis.settings_groups import GROUPS, group_row, relative_to_best
from qpbench.core.errors import QPBenchError
from qpbench.core.status import NOT_APPLICABLE
from qpbench.engine.harness import Guard, OpenLoopRun, open_loop
from qpbench.engine.replay import ReferenceSequence
from qpbench.engine.solver_config import SolverEntry, load_solver_config
from qpbench.spec.problem import Problem


def parse_groups(text: str) -> tuple[str, ...]:
    """``--settings-groups`` (comma-separated group names) as a tuple, ``default`` first and always
    included; an unknown name is an error listing the groups."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in GROUPS]
    if unknown:
        raise QPBenchError(f"--settings-groups: unknown group {unknown[0]!r}; the groups are {', '.join(GROUPS)}")
    return tuple(dict.fromkeys(["default", *names]))


def group_entries(entries: Sequence[SolverEntry], group: str, problem: Problem) -> list[tuple[SolverEntry, str]]:
    """Each entry with the settings of ``group`` (see the module docstring) and where they came from."""
    configured = load_solver_config(group, problem)
    by_label = {e.label: e for e in configured}
    by_backend: dict[str, SolverEntry] = {}
    for e in configured:
        by_backend.setdefault(e.backend, e)
    out = []
    for entry in entries:
        match = by_label.get(entry.label)
        if match is None or match.backend != entry.backend:
            match = by_backend.get(entry.backend)
        if match is None:
            out.append((entry, "own"))
        else:
            out.append((SolverEntry(entry.label, entry.backend, dict(match.settings)), f"{group}.toml"))
    return out


def group_runs(
    problem: Problem,
    entries: Sequence[SolverEntry],
    groups: Sequence[str],
    replays: Sequence[OpenLoopRun],
    sequence: ReferenceSequence,
    guard: Guard | None = None,
) -> dict[str, tuple[list[OpenLoopRun], dict[str, str]]]:
    """Per group, its replays and where each solver's settings came from: the default group's
    are ``replays``; each other group replays the sequence again (``open_loop``) with the
    entries of :func:`group_entries`."""
    out = {}
    for group in groups:
        if group == "default":
            out[group] = (list(replays), {e.label: "run" for e in entries})
            continue
        variants = group_entries(entries, group, problem)
        runs = open_loop(problem, [e for e, _ in variants], sequence=sequence, guard=guard)
        out[group] = (runs, {e.label: source for e, source in variants})
    return out


def rows_of(
    runs_by_group: dict[str, tuple[list[OpenLoopRun], dict[str, str]]], warmup: int = 0
) -> list[dict[str, Any]]:
    """One row per (group, replay): ``group``, ``solver``, ``settings``, ``success_rate`` (%),
    ``shgeom_time_s`` (after the first ``warmup`` steps: :func:`qpbench.analysis.settings_groups.group_row`)
    and ``shgeom_time_ratio`` (to the group's best) and ``steps``."""
    rows: list[dict[str, Any]] = []
    for group, (runs, origin) in runs_by_group.items():
        group_rows = []
        for run in runs:
            if run.result.status and all(s == NOT_APPLICABLE for s in run.result.status):
                continue  # a solver that cannot take the QPs (no inequalities): not a failure, not in the group
            base = run.label.removesuffix(" (warm)").removesuffix(" (cold)")
            group_rows.append(
                {
                    "group": group,
                    "solver": run.label,
                    "settings": origin.get(base, "run"),
                    **group_row(run.result, group, warmup),
                }
            )
        for row, ratio in zip(group_rows, relative_to_best([r["shgeom_time_s"] for r in group_rows])):
            row["shgeom_time_ratio"] = ratio
        rows += group_rows
    return rows


def settings_group_rows(
    problem: Problem,
    entries: Sequence[SolverEntry],
    groups: Sequence[str],
    replays: Sequence[OpenLoopRun],
    sequence: ReferenceSequence,
    guard: Guard | None = None,
) -> list[dict[str, Any]]:
    """The rows (:func:`rows_of`) of the groups' replays (:func:`group_runs`) on ``sequence``, their
    runtimes after the problem's ``metrics.warmup_steps``."""
    return rows_of(group_runs(problem, entries, groups, replays, sequence, guard), problem.metrics.warmup_steps)
