"""``bench.md``: the speed targets of qpbench's own machinery and the sections of
``qpbench bench`` (:mod:`qpbench.apps.bench.suite` measures; this module renders its results)."""

from __future__ import annotations

import string
from collections.abc import Callable
from typing import Any

import numpy as np
import pandas as pd

from qpbench.report.bench_warm_start import warm_start_bench_section
from qpbench.report.markdown import growth_sentence, markdown_table

#: The dynamic solvers, timed with the high-accuracy settings and with their defaults.
DYNAMIC = ("ntznn", "znn", "gnn")
#: The compiled dynamic and distributed solvers held to 3x the structured exact step at 8 arms.
COMPILED_DYNAMIC = ("fb-znn", "fb-ntznn", "distributed-ntznn", "distributed-znn")


#: A speed target: what is measured, the target as written, the figure (None: not measured), its
#: unit ("x" for a ratio) and whether the figure meets the target.
Target = tuple[str, str, Any, str, Callable[[float], bool]]


def targets(results: dict[str, Any]) -> list[dict[str, Any]]:
    """The speed targets of qpbench's own machinery, each with the figure measured and whether it
    is met (from the results, so that a re-run updates them)."""
    solves = {r["solver"]: r for r in results["solver_ratios"]}
    rows = _machinery_targets(results, solves)
    rows += _loop_cost_targets(results)
    rows += [
        (f"{name} per step against exact", "<= 1.5x", row["vs_exact"], "x", lambda v: v <= 1.5)
        for name, row in solves.items()
        if name.split(" ")[0] in DYNAMIC
    ]
    rows += _compiled_dynamic_targets(results)
    rows += _instance_targets(results)
    rows += [
        (
            f"{name} against qpsolvers.solve_problem ({row['qpsolvers']})",
            "<= 1.0",
            row["ratio"],
            "x",
            lambda v: v <= 1.0,
        )
        for name, row in solves.items()
        if row.get("ratio") is not None and np.isfinite(row["ratio"])
    ]
    return [_target_row(*row) for row in rows]


def _target_row(what: str, target: str, value: Any, unit: str, check: Callable[[float], bool]) -> dict[str, Any]:
    """A target's row of ``bench.md``: the figure to 3 decimals for a ratio (near its bound they
    count), else to 3 significant digits; ``met`` yes, no, or – when not measured."""
    if value is None:
        measured = "not measured"
    else:  # ratios near their bound need the third decimal
        measured = f"{value:.3f} x" if unit == "x" else f"{value:.3g} {unit}".strip()
    return {
        "target": what,
        "wanted": target,
        "measured": measured,
        "met": "–" if value is None else ("yes" if check(value) else "no"),
    }


def _machinery_targets(results: dict[str, Any], solves: dict[str, dict]) -> list[Target]:
    """The structured exact step (us), its speed-up over numpy, the exact rollout's wall time (s)
    and overhead, the step at 1024 arms (ms) and the growth exponent."""
    numpy_rows = {r["solver"]: r for r in results["exact_vs_numpy"]}
    rollout_exact = next(r for r in results["rollout"] if r["solver"] == "exact")
    table = results["scaling"]["table"]
    at_1024 = next((r.get("exact-structured") for r in table if r["arms"] == 1024), None)
    exponent = results["scaling"]["exponents"].get("exact-structured")
    return [
        (
            "exact-structured per step, 8-arm pentagram",
            "<= 10 us",
            solves["exact-structured"]["ours_median_us"],
            "us",
            lambda v: v <= 10.0,
        ),
        (
            "exact-structured speed-up over numpy.linalg.solve on the KKT",
            ">= 4",
            numpy_rows["exact-structured"]["speedup"],
            "x",
            lambda v: v >= 4.0,
        ),
        (
            "full 20 s pentagram rollout, exact backend, recording included",
            "<= 0.5 s",
            rollout_exact["wall_s"],
            "s",
            lambda v: v <= 0.5,
        ),
        (
            "full 20 s pentagram rollout, exact backend: wall time over the time inside pinocchio and the solver",
            "<= 1.2",
            rollout_exact.get("overhead_ratio"),
            "x",
            lambda v: v <= 1.2,
        ),
        (
            "exact-structured per step at 1024 arms",
            "<= 1 ms",
            None if at_1024 is None else at_1024 / 1e3,
            "ms",
            lambda v: v <= 1.0,
        ),
        (
            f"exact-structured growth exponent from {results['scaling']['fit_from']} arms",
            "<= 1.1",
            exponent,
            "",
            lambda v: v <= 1.1,
        ),
    ]


def _loop_cost_targets(results: dict[str, Any]) -> list[Target]:
    """Each timed backend's closed loop against a naive pinocchio + numpy loop and the bare loop
    (nothing for results written before the naive loop was timed)."""
    cost = results.get("closed_loop_cost")
    if not cost:
        return []
    loops = {r["loop"]: r for r in cost["rows"]}
    baselines = (("a naive pinocchio + numpy loop", "vs_naive", 0.15), ("the bare loop", "vs_bare", 2.0))
    return [
        (
            f"closed-loop 20 s pentagram, {name}, against {against}",
            f"<= {limit:g}x",
            loops[name][key],
            "x",
            lambda v, limit=limit: v <= limit,
        )
        for name in cost["backends"]
        for against, key, limit in baselines
    ]


def _compiled_dynamic_targets(results: dict[str, Any]) -> list[Target]:
    """The compiled dynamic and distributed solvers against the structured exact step at 8 arms
    (nothing for results written before the compiled paths were timed)."""
    distributed = results.get("distributed", {})
    if "contenders" not in distributed:
        return []
    at8 = {r["solver"]: r["vs_exact_structured"] for r in distributed["pentagram"]}
    return [
        (f"{name} per step against exact-structured, 8-arm pentagram", "<= 3x", at8[name], "x", lambda v: v <= 3.0)
        for name in COMPILED_DYNAMIC
        if name in at8
    ]


def _instance_targets(results: dict[str, Any]) -> list[Target]:
    """The instance's build time (s) and peak memory per arm (MiB) at the largest size, and the
    bounded solve over the unconstrained one (nothing before section 4 measured the instance)."""
    table = results["scaling"]["table"]
    largest = max(table, key=lambda r: r["arms"], default={})
    if "build_s" not in largest:
        return []
    s = largest["arms"]
    ratios = [r["bounded_ratio"] for r in table if np.isfinite(r.get("bounded_ratio", np.nan))]
    return [
        (f"instance build at {s} arms", "<= 30 s", largest["build_s"], "s", lambda v: v <= 30.0),
        (
            f"instance peak memory per arm at {s} arms",
            "<= 0.25 MiB",
            largest["build_mib_per_arm"],
            "MiB",
            lambda v: v <= 0.25,
        ),
        (
            "bounded solve over the unconstrained one, largest over the sizes",
            "<= 2",
            max(ratios) if ratios else None,
            "x",
            lambda v: v <= 2.0,
        ),
    ]


#: The opening paragraph; the machine's figures are filled in (``$cpu``, ``$cores``, ...).
INTRODUCTION = string.Template(
    "Machine: $cpu, $cores cores, $memory GiB; Python $python; one thread for "
    "BLAS and every solver; timer overhead $overhead ns per reading. Medians and "
    "95th percentiles in microseconds over warmed-up repeats; ratios against baselines timed in the same process, "
    "the contenders of a table taking turns of 100 snapshots."
)
SOLVERS_TEXT = (
    "`ratio` = our median solve / the median of `qpsolvers.solve_problem` with the same solver and settings on "
    "the same snapshots (at most 1.0: the harness adds no overhead; native setup reuse and warm starts make it "
    "smaller). `with_conversion` adds our QP conversion, timed apart. `vs_exact`, `vs_exact_structured`: "
    "ratio to those backends' medians. Every backend runs with the high-accuracy configuration (for the "
    "dynamic solvers: the four-instant formula with second-order differences); the `(defaults)` rows are "
    "the dynamic solvers with their defaults (Euler, first-order differences: the paper's model)."
)
SOLVERS_COLUMNS = [
    "solver",
    "ours_median_us",
    "ours_p95_us",
    "ours_with_conversion_median_us",
    "qpsolvers",
    "qpsolvers_median_us",
    "ratio",
    "vs_exact",
    "vs_exact_structured",
]
#: Section 3's text; ``$repeats`` (the runs the median is of) and ``$bare`` (the bare loop's note).
ROLLOUT_TEXT = string.Template(
    "The run with the median wall time of $repeats, the backends taking turns. "
    "`inside_s` is the time inside pinocchio and the solver (kinematics and solving), `overhead_ratio` the wall "
    "time over it. The row `exact, bare loop` is the floor: the same steps with nothing but the kinematics, the "
    "assembly kernel, exact's compiled solve and the Euler step (no snapshot, guard, tamper check or record)"
    "$bare."
)
ROLLOUT_COLUMNS = [
    "solver",
    "steps",
    "wall_s",
    "kinematics_s",
    "assembly_s",
    "solving_s",
    "loop_and_recording_s",
    "inside_s",
    "overhead_ratio",
    "per_step_us",
]
KINEMATICS_TEXT = (
    "Kinematics of one step (positions, Jacobians, drifts of every arm): the team evaluation the builder "
    "uses (`appendModel`, a few arms per pinocchio model, one compiled loop for the algebra) against a loop over each arm's "
    "own model, alternating on the same states (swarm family, grid); `team_by_reads` is the same team reading "
    "pinocchio's `Data` through its accessors each step instead of the views over its memory the team keeps "
    "(`views_speedup`: what the views save)."
)
KINEMATICS_COLUMNS = [
    "arms",
    "team_median_us",
    "team_p95_us",
    "per_arm_loop_median_us",
    "per_arm_loop_p95_us",
    "speedup",
]
SCALING_TEXT = (
    "Per-step solve times (us) of the swarm's QPs (sparse matrices) at each size; `build_s` and "
    "`build_peak_mib`: the instance (validation, arms, inverse kinematics, graph, builder) built in a "
    "fresh process, its wall time and what it added to the peak resident memory (`build_mib_per_arm` "
    "per arm); `bounded_us` and `bounded_ratio`: exact-structured on the bounded snapshots (soft task, "
    "velocity and acceleration limits) and its ratio to the same snapshots' unconstrained QPs "
    "(target <= 2)."
)
ISOLATION_TEXT = (
    "The same closed-loop pentagram rollout (exact backend) in-process and in a forked worker process "
    "(start, run, result pickled back through a pipe), alternating; `ratio` against in-process."
)
#: Section 7's text; the plant's settings are filled in.
PLANT_TEXT = string.Template(
    "The $arms-arm pentagram ($steps steps) closed loop with `$backend`, the two plants "
    "taking turns, the median of $repeats runs each; then the MuJoCo plant ($integrator, "
    "$substeps substeps per control period) stepped alone on its rollout's own states, per step: the "
    "computed torque (pinocchio RNEA, one call per arm) and MuJoCo's `mj_step`."
)
PLANT_WALL_COLUMNS = [
    "kinematic_wall_s",
    "mujoco_wall_s",
    "mujoco_over_kinematic",
    "kinematic_step_mean_us",
    "mujoco_step_mean_us",
]
PLANT_STEP_COLUMNS = [
    "plant_step_median_us",
    "plant_step_mean_us",
    "computed_torque_median_us",
    "mj_step_median_us",
    "mj_step_mean_us",
    "mj_step_per_substep_us",
    "plant_share_of_step",
]
PLANT_SHARE_TEXT = (
    "`plant_share_of_step`: the plant's mean step over the mean closed-loop step with it (wall time / steps). "
    "What bounds it: MuJoCo's integration, linear in the substeps (RK4 evaluates the dynamics four times per "
    "substep); the computed torque is one RNEA per arm. Means above medians are the machine's slow spells."
)


def render_bench(results: dict[str, Any]) -> str:
    """``bench.md`` of the bench's ``results`` (``bench.json``): the machine, the targets and each
    section the results hold."""
    m = results["machine"]
    intro = INTRODUCTION.substitute(
        cpu=m["cpu"],
        cores=m["cpu_count"],
        memory=m["memory_gib"],
        python=m["python"],
        overhead=f"{results['timer_overhead_ns']:.0f}",
    )
    lines = [
        "# qpbench bench",
        "",
        intro,
        "",
        "## Targets",
        "",
        markdown_table(pd.DataFrame(targets(results)), ["target", "wanted", "measured", "met"]),
        "",
        "## 1. Per-step solve time on the pentagram sequence, against qpsolvers",
        "",
        SOLVERS_TEXT,
        "",
        markdown_table(pd.DataFrame(results["solver_ratios"]), SOLVERS_COLUMNS),
        "",
        "## 2. Exact backends against numpy.linalg.solve on the assembled KKT matrix",
        "",
        markdown_table(pd.DataFrame(results["exact_vs_numpy"]), ["solver", "median_us", "p95_us", "speedup"]),
        "",
        *_rollout_section(results),
        *_scaling_section(results["scaling"]),
        *_isolation_section(results.get("isolation")),
    ]
    lines += distributed_section(results.get("distributed", {}))
    lines += _plant_section(results.get("plant"))
    lines += bounded_section(results)
    lines += raw_api_section(results) + warm_start_bench_section(results)  # (qpbench.report.bench_warm_start)
    return "\n".join(lines)


def _rollout_section(results: dict[str, Any]) -> list[str]:
    """Section 3: the full closed-loop rollout against its bare loop, the closed loop's cost
    against the naive and bare loops, and the team kinematics against a loop over the arms."""
    rollout = results["rollout"]
    text = ROLLOUT_TEXT.substitute(repeats=rollout[0].get("repeats", 1), bare=_bare_loop_note(rollout))
    kinematics = results["kinematics"]
    reads = ["team_by_reads_median_us", "views_speedup"] if "views_speedup" in kinematics[0] else []
    return [
        "## 3. A full closed-loop pentagram rollout (20 s at 1 ms, 8 arms)",
        "",
        text,
        "",
        markdown_table(pd.DataFrame(rollout), ROLLOUT_COLUMNS),
        "",
        *closed_loop_cost_lines(results),
        KINEMATICS_TEXT,
        "",
        markdown_table(pd.DataFrame(kinematics), [*KINEMATICS_COLUMNS, *reads]),
        "",
    ]


def _scaling_section(sc: dict[str, Any]) -> list[str]:
    """Section 4: the per-step time against the number of arms, its growth exponent, and the sizes
    that stopped or failed."""
    lines = [
        "## 4. Per-step time against the number of arms (grid graph)",
        "",
        *([SCALING_TEXT, ""] if "build_s" in sc["table"][0] else []),
        markdown_table(pd.DataFrame(sc["table"]), list(sc["table"][0].keys())),
        "",
        growth_sentence(sc["fit_from"], sc["exponents"]),
        "",
    ]
    if sc.get("stopped"):
        lines += ["Stopped (– in the table):", ""] + [f"- {f}" for f in sc["stopped"]] + [""]
    if sc.get("failures"):
        lines += ["Failures (– in the table):", ""] + [f"- {f}" for f in sc["failures"]] + [""]
    return lines


def _isolation_section(rows: list[dict] | None) -> list[str]:
    """Section 5: in-process against a worker process (nothing when not measured)."""
    if not rows:
        return []
    return [
        "## 5. Process isolation (`--isolate`)",
        "",
        ISOLATION_TEXT,
        "",
        markdown_table(pd.DataFrame(rows), ["mode", "steps", "wall_s", "per_step_us", "ratio"]),
        "",
    ]


def _plant_section(pl: dict[str, Any] | None) -> list[str]:
    """Section 7: the MuJoCo plant against the kinematic plant (nothing when not measured)."""
    if pl is None:
        return []
    text = PLANT_TEXT.substitute(
        arms=pl["arms"],
        steps=pl["steps"],
        backend=pl["backend"],
        repeats=pl["repeats"],
        integrator=pl["integrator"],
        substeps=pl["substeps"],
    )
    return [
        "## 7. The MuJoCo plant against the kinematic plant",
        "",
        text,
        "",
        markdown_table(pd.DataFrame([pl]), PLANT_WALL_COLUMNS),
        "",
        markdown_table(pd.DataFrame([pl]), PLANT_STEP_COLUMNS),
        "",
        PLANT_SHARE_TEXT,
        "",
    ]


def closed_loop_cost_lines(results: dict[str, Any]) -> list[str]:
    """Section 3's table of the closed loop against the naive and the bare loop
    (:func:`qpbench.apps.bench.closed_loop.closed_loop_cost`; no lines when it was not measured)."""
    cost = results.get("closed_loop_cost")
    if not cost:
        return []
    loops = {r["loop"]: r for r in cost["rows"]}
    worst = max(loops[name]["vs_naive"] for name in cost["backends"])
    floor = min(r["vs_naive"] for name, r in loops.items() if name not in cost["backends"] and r["vs_naive"] < 1)
    note = (
        f" The bare loop itself takes {floor:.3f}x the naive loop: no loop around the same kernels can reach "
        "0.15x this naive loop."
        if floor > 0.15 and worst > 0.15
        else ""
    )
    return [
        "What the guarded closed loop costs: the closed loop (snapshots, the guard's checks of shapes, finiteness, "
        "tampering and budgets, the recorded KKT residual, the divergence checks, the records) against a naive loop "
        "a user writes by hand from docs/scheme.md (each arm's kinematics with pinocchio, the KKT system assembled with "
        "numpy, `numpy.linalg.solve`, the Euler step) and the bare loop, the three taking turns, "
        f"{cost['repeats']} rounds, the medians of the thread's CPU time (s), which a busy machine distorts less "
        "than the wall time; `vs_naive` (target <= 0.15) and `vs_bare` (target <= 2) the ratios of the medians, "
        "`final_agreement` the largest difference of the last joint angles from the naive loop's (rad)." + note,
        "",
        markdown_table(
            pd.DataFrame(cost["rows"]),
            ["loop", "steps", "cpu_s", "wall_s", "per_step_us", "vs_naive", "vs_bare", "final_agreement"],
        ),
        "",
    ]


def _bare_loop_note(rows: list[dict]) -> str:
    """``; it reached the rollout's final state`` (or says it did not) when the bare loop was run."""
    bare = [row for row in rows if "same_final_state" in row]
    if not bare:
        return ""
    if bare[0]["same_final_state"]:
        return "; it drove the arms to the exact rollout's final state, bit for bit"
    return "; **it did not reach the exact rollout's final state** (the floor is not the same computation)"


def distributed_section(results: dict[str, Any]) -> list[str]:
    """The section's lines of ``bench.md`` (results of
    :func:`qpbench.apps.bench.distributed.distributed_step`; those written before it timed the
    compiled paths, without ``contenders``, render as they did)."""
    if not results:
        return []
    if "contenders" not in results:
        return _object_runtime_section(results)
    names = results["contenders"]
    return [
        "## 6. The distributed step (one round, all agents) and the Fischer-Burmeister dynamics",
        "",
        "Per-step solve time (median, us; swarm family, grid graph), every contender taking turns with the "
        "centralised `exact-structured` on the same snapshots. With the perfect channel (no delay, loss or "
        "quantisation) `best-response`, `distributed-ntznn` and `distributed-znn` run each step (one round here) as "
        "one compiled call doing every arm's update from its own and its neighbours' rows, bit for bit the agents' "
        "arithmetic (any other channel runs the agents as Python objects); `fb-znn` and `fb-ntznn` (default settings) "
        "take their step through the scheme's structure, compiled.",
        "",
        markdown_table(pd.DataFrame(results["table"]), ["arms", *names]),
        "",
        "The same, as the ratio to `exact-structured`:",
        "",
        markdown_table(pd.DataFrame(results["ratios"]), ["arms", *names[1:]]),
        "",
    ] + _distributed_tail(results)


def _distributed_tail(results: dict[str, Any]) -> list[str]:
    """The end of section 6 in both its forms: the growth sentence and the 8-arm pentagram rows."""
    return [
        growth_sentence(results["fit_from"], results["exponents"]),
        "",
        "At 8 arms, on the pentagram snapshots, against the centralised structured exact step:",
        "",
        markdown_table(pd.DataFrame(results["pentagram"]), ["solver", "median_us", "p95_us", "vs_exact_structured"]),
        "",
    ]


def _object_runtime_section(results: dict[str, Any]) -> list[str]:
    """Section 6 as it was rendered when only ``best-response`` had a compiled round."""
    return [
        "## 6. The distributed step (one round, all agents)",
        "",
        "Per-step time (median, us) of the distributed backends with one round per step (swarm family, grid "
        "graph): `best-response` runs the round of a perfect channel as one compiled call doing each arm's update "
        "from its own and its neighbours' rows (bit for bit the agents' arithmetic); `distributed-ntznn` runs its "
        "agents as Python objects (each arm's view, its messages through the channel, its update and action).",
        "",
        markdown_table(pd.DataFrame(results["table"]), list(results["table"][0].keys())),
        "",
    ] + _distributed_tail(results)


def bounded_section(results: dict[str, Any]) -> list[str]:
    """The bench report's section on the bounded problems (Markdown lines)."""
    bounded = results.get("bounded")
    if not bounded:
        return []
    sc = bounded["scaling"]
    return [
        "## 8. The bounded problems (joint and torque limits)",
        "",
        "Every backend of the high-accuracy configuration that takes bounds, round-robin on the bounded "
        "sequences (pentagram-limited from step 1700, where the elbows reach their limit; point-to-point-limited "
        "from its start, soft task; pentagram-torque from step 2840, where the elbows' torque rows G x <= h enter "
        "the active set); `vs_exact_structured` is the ratio to the structured exact solve.",
        "",
        markdown_table(
            pd.DataFrame(bounded["solvers"]), ["problem", "solver", "median_us", "p95_us", "vs_exact_structured"]
        ),
        "",
        "`exact-structured` with the UR5's velocity and acceleration limits (soft task, w = 1000) against the "
        "unconstrained QP of the same states, swarm family (grid graph), random joint speeds so that bounds bind "
        "(`active_share`: share of joints on a bound).",
        "",
        markdown_table(
            pd.DataFrame(sc["table"]), ["arms", "joints", "bounded_us", "unconstrained_us", "ratio", "active_share"]
        ),
        "",
        growth_sentence(sc["fit_from"], {"": sc["exponent"]}, " of the bounded solve"),
        "",
    ]


def raw_api_section(results: dict[str, Any]) -> list[str]:
    """The bench report's section on the native backends against their solvers' own APIs
    (:mod:`qpbench.apps.bench.raw_api`; Markdown lines, none when it was not measured)."""
    rows = results.get("raw_api")
    if not rows:
        return []
    frame = pd.DataFrame(rows)
    frame["met"] = np.where(frame["ratio"] <= 1.1, "yes", "no")
    missed = frame[frame["ratio"] > 1.1]
    summary = (
        "Every native backend is within 1.1x of its solver's own API."
        if missed.empty
        else "Above 1.1x: "
        + ", ".join(f"{r.solver} on {r.sequence} ({r.ratio:.2f}x)" for r in missed.itertuples())
        + "."
    )
    measured = results.get("raw_api_measured")
    return [
        "## 9. The native backends against their solvers' own APIs",
        "",
        *([f"Measured {measured}.", ""] if measured else []),
        "Each native backend's `prepare` and `solve` against a loop on the solver's own API as its authors "
        "recommend for a sequence (set up once; each step the new values gathered from the snapshot through index "
        "arrays computed once, the solver's update call and the solve, warm-started where the solver can), and the "
        "qpsolvers wrapper of the same solver (`qpsolvers:<solver>`, conversion and call per step); high-accuracy "
        "settings, the three taking turns on the same snapshots of the 8-arm pentagram: `equality` (scheme (10)), "
        "`bounded` (pentagram-limited from step 1700) and `torque` (pentagram-torque from step 2840, rows G x <= h). "
        "`ratio` = native / raw (target <= 1.1), `qpsolvers_ratio` = qpsolvers / raw; `raw_agreement`: the "
        "largest difference between the raw loop's primal and the backend's, relative to max(1, |x|). The measured "
        "cause of a ratio above 1: `native_prepare_median_us`, the backend's conversion of the snapshot (its "
        "`prepare`: gathering the new values, a copy DAQP needs of read-only arrays, PIQP's column-major copies), "
        "which the raw loop does before its timer, and `native_overhead_us`, the whole difference of the medians.",
        "",
        markdown_table(
            frame,
            [
                "sequence",
                "solver",
                "native_median_us",
                "raw_median_us",
                "qpsolvers_median_us",
                "ratio",
                "qpsolvers_ratio",
                "met",
                "native_prepare_median_us",
                "native_overhead_us",
                "raw_agreement",
            ],
        ),
        "",
        summary,
        "",
    ]
