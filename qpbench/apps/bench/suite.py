"""``qpbench bench``: how fast qpbench's own machinery and its backends are, on this machine.

Every figure is a median (with p95) over repeated, warmed-up measurements, and every comparison
is a ratio against a baseline timed in the same process, on the same QP snapshots, the
contenders taking turns of 100 snapshots (a slow spell of the machine hits all of them alike):

1. per-step solve time of each backend on the pentagram sequence against the same solver called
   through ``qpsolvers.solve_problem`` (ratio at most 1.0 means the harness adds no overhead);
2. the exact backends against ``numpy.linalg.solve`` on the assembled KKT matrix;
3. the wall time of a full closed-loop pentagram rollout, split into kinematics (pinocchio),
   QP assembly, solving and the rest of the loop (integration and recording); the closed loop
   against a naive pinocchio + numpy loop and the bare loop (:mod:`qpbench.apps.bench.closed_loop`);
   and one step's kinematics by the team model against a loop over the arms;
4. per-step time against the number of arms on the grid ``swarm`` family, with the fitted growth
   exponent ``d log(time) / d log(arms)``;
5. the cost of process isolation (``--isolate``): a rollout in a forked worker against in-process;
6. the distributed step (:mod:`qpbench.apps.bench.distributed`);
7. the MuJoCo plant (:mod:`qpbench.model.plants`): the 20 s pentagram rollout with it against the
   kinematic plant, and its share of a closed-loop step at 8 arms (computed torque and MuJoCo's
   integration, timed apart on the rollout's own states);
8. the bounded problems (:mod:`qpbench.apps.bench.bounded`);
9. the native backends against their solvers' own APIs (:mod:`qpbench.apps.bench.raw_api`);
10. warm start against cold on the time-varying sequences (:mod:`qpbench.apps.bench.warm_start`).

BLAS and every solver run single-threaded (recorded in ``bench.json``).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
import qpsolvers
from threadpoolctl import threadpool_limits

from qpbench.apps.bench.bounded import bounded_row, bounded_scaling, bounded_solvers
from qpbench.apps.bench.closed_loop import BARE_LOOP, bare_loop, closed_loop_cost, split_row
from qpbench.apps.bench.distributed import distributed_step
from qpbench.apps.bench.raw_api import raw_api_ratios
from qpbench.apps.bench.timing import growth_exponents, random_snapshots, round_robin, stats
from qpbench.apps.bench.warm_start import warm_start_gains
from qpbench.backends import Backend, create_backend
from qpbench.backends.qpsolvers_ import solver_problem
from qpbench.core.atomic import write_text
from qpbench.core.environment import machine, package_versions
from qpbench.core.kinematics import team_terms
from qpbench.core.kkt import kkt_matrix, kkt_rhs
from qpbench.core.qp import QPSnapshot
from qpbench.engine.harness import timer_overhead_ns
from qpbench.engine.isolation import run_isolated
from qpbench.engine.replay import reference_sequence
from qpbench.engine.simulate import rollout
from qpbench.engine.solver_config import load_solver_config
from qpbench.model.instance import instantiate
from qpbench.model.plants import make_plant
from qpbench.report.bench import DYNAMIC, render_bench, targets  # noqa: F401 - qpbench.apps.bench.suite's names too
from qpbench.spec.problem import load_problem

#: Our backend label -> the qpsolvers solver it wraps.
QPSOLVERS_TWIN = {
    "osqp": "osqp",
    "osqp-cold": "osqp",
    "clarabel": "clarabel",
    "proxsuite": "proxqp",
    "proxsuite-cold": "proxqp",
    "proxsuite-sparse": "proxqp",
    "daqp": "daqp",
    "daqp-cold": "daqp",
    "piqp": "piqp",
    "qpalm": "qpalm",
    "qpalm-cold": "qpalm",
}


def _qpsolvers_baseline(solver: str, settings: dict, qps: list[QPSnapshot]):
    """``f(k)``: the time of ``qpsolvers.solve_problem(solver)`` on snapshot ``k`` (ns)."""
    problems = [solver_problem(qp, solver) for qp in qps]
    kwargs = {k: v for k, v in settings.items() if k not in ("warm_start", "verbose")}

    def timed(k: int) -> int:
        start = time.perf_counter_ns()
        qpsolvers.solve_problem(problems[k], solver, **kwargs)
        return time.perf_counter_ns() - start

    return timed


def solver_ratios(steps: int = 1000, warmup: int = 100) -> list[dict[str, Any]]:
    """Measurement 1: every backend of the high-accuracy configuration, the dynamic solvers at
    their defaults, and the qpsolvers twins, round-robin on the same snapshots."""
    sequence = reference_sequence(load_problem("pentagram"), steps)
    contenders: dict[str, Any] = {}
    twins: dict[str, str] = {}
    for entry in load_solver_config("high-accuracy", "pentagram"):
        backend = contenders[entry.label] = entry.create()
        twin = QPSOLVERS_TWIN.get(entry.label) or (
            entry.backend.split(":", 1)[1] if entry.backend.startswith("qpsolvers:") else None
        )
        if twin is not None:
            twins[entry.label] = twin
            contenders[f"qpsolvers.solve_problem:{entry.label}"] = _qpsolvers_baseline(
                twin, backend.settings, sequence.qps
            )
    for name in DYNAMIC:  # the paper's discretisation (Euler, first-order differences) as well
        contenders[f"{name} (defaults)"] = create_backend(name)
    timed = round_robin(contenders, sequence.qps, sequence.period, warmup)
    rows = []
    for label, contender in contenders.items():
        if not isinstance(contender, Backend):
            continue
        ours = timed[label]
        row = {"solver": label, **{f"ours_{k}": v for k, v in ours.items()}}
        if label in twins:
            base = timed[f"qpsolvers.solve_problem:{label}"]
            row.update(
                {
                    "qpsolvers": twins[label],
                    "qpsolvers_median_us": base["median_us"],
                    "qpsolvers_p95_us": base["p95_us"],
                    "ratio": ours["median_us"] / base["median_us"],
                }
            )
        rows.append(row)
    exact = timed["exact"]["median_us"]
    structured = timed["exact-structured"]["median_us"]
    for row in rows:
        row["vs_exact"] = row["ours_median_us"] / exact
        row["vs_exact_structured"] = row["ours_median_us"] / structured
    return rows


def exact_vs_numpy(steps: int = 1000, warmup: int = 100) -> list[dict[str, Any]]:
    """Measurement 2: each exact backend against ``numpy.linalg.solve`` on the assembled KKT
    matrix (assembled beforehand), round-robin on the same snapshots."""
    sequence = reference_sequence(load_problem("pentagram"), steps)
    qps = sequence.qps
    systems = [(kkt_matrix(qp.P, qp.A), kkt_rhs(qp)) for qp in qps]

    def numpy_solve(k: int) -> int:
        K, rhs = systems[k]
        start = time.perf_counter_ns()
        np.linalg.solve(K, rhs)
        return time.perf_counter_ns() - start

    names = ("exact", "exact-lu", "exact-sparse", "exact-structured")
    timed = round_robin(
        {"numpy": numpy_solve, **{name: create_backend(name) for name in names}}, qps, sequence.period, warmup
    )
    base = timed["numpy"]
    rows = [
        {"solver": "numpy.linalg.solve (KKT)", "median_us": base["median_us"], "p95_us": base["p95_us"], "speedup": 1.0}
    ]
    for name in names:
        rows.append(
            {
                "solver": name,
                "median_us": timed[name]["median_us"],
                "p95_us": timed[name]["p95_us"],
                "speedup": base["median_us"] / timed[name]["median_us"],
            }
        )
    return rows


def rollout_split(backends: tuple[str, ...] = ("exact", "exact-structured"), repeats: int = 3) -> list[dict[str, Any]]:
    """Measurement 3: a full 20 s pentagram rollout, wall time and where it goes (the run with the
    median wall time of ``repeats``, the backends and :func:`bare_loop` taking turns): kinematics
    (pinocchio and the team's compiled algebra), assembly of the QP, solving (the backend's timed
    solve), the rest of the loop and the records; ``inside_s`` is the time inside pinocchio and
    the solver (kinematics and solving) and ``overhead_ratio`` the wall time over it. The bare
    loop's row says whether it reached the final state of the rollout with ``exact``
    (``same_final_state``)."""
    problem = load_problem("pentagram")
    runs: dict[str, list[dict[str, Any]]] = {name: [] for name in (*backends, BARE_LOOP)}
    bare_loop(problem, steps=50)  # (every kernel compiled, or loaded, before the timed runs)
    for name in backends:
        rollout(problem, create_backend(name), steps=50)
    exact_final = None
    for _ in range(repeats):
        row, bare_final = bare_loop(problem)
        runs[BARE_LOOP].append(row)
        for name in backends:
            instance = instantiate(problem)
            builder = instance.builder
            start = time.perf_counter_ns()
            run = rollout(problem, create_backend(name), instance=instance)
            wall = time.perf_counter_ns() - start
            if name == "exact" and run.completed:
                exact_final = run.q[-1]
            solving = int(run.solve_time_ns.sum())
            split = split_row(name, len(run.t), wall, builder.kinematics_ns, builder.assembly_ns, solving)
            runs[name].append({**split, "repeats": repeats})
        if exact_final is None:
            exact_final = rollout(problem, create_backend("exact")).q[-1]
        row["same_final_state"] = bool(np.array_equal(exact_final, bare_final))
    return [sorted(rows, key=lambda r: r["wall_s"])[len(rows) // 2] for rows in runs.values()]


def isolation_overhead(duration: float = 2.0, repeats: int = 3) -> list[dict[str, Any]]:
    """Measurement 5: what process isolation (``--isolate``) costs: the same closed-loop pentagram
    rollout (``duration`` s, exact backend) in-process and in a forked worker (start, run, the
    result pickled back), alternating; medians of ``repeats``."""

    problem = load_problem("pentagram", [f"time.duration={duration}"])
    instance = instantiate(problem)
    rollout(problem, create_backend("exact"), instance=instance, steps=10)  # compiled kernels warm
    walls: dict[str, list[float]] = {"in-process": [], "isolated": []}
    for _ in range(repeats):
        start = time.perf_counter()
        rollout(problem, create_backend("exact"), instance=instance)
        walls["in-process"].append(time.perf_counter() - start)
        start = time.perf_counter()
        run_isolated(lambda tick: rollout(problem, create_backend("exact"), instance=instance, on_step=tick))
        walls["isolated"].append(time.perf_counter() - start)
    base = float(np.median(walls["in-process"]))
    return [
        {
            "mode": mode,
            "steps": problem.steps + 1,
            "wall_s": float(np.median(values)),
            "per_step_us": float(np.median(values)) / (problem.steps + 1) * 1e6,
            "ratio": float(np.median(values)) / base,
            "repeats": repeats,
        }
        for mode, values in walls.items()
    ]


def kinematics_comparison(sizes: tuple[int, ...] = (4, 8, 64, 256), repeats: int = 200) -> list[dict[str, Any]]:
    """Part of measurement 3: one step's kinematics for the whole team (the builder's
    :class:`~qpbench.core.kinematics.TeamKinematics`) against a Python loop over the arms' own
    pinocchio models, and against the same team read through pinocchio's accessors each step
    (:func:`team_by_reads`) instead of the views over its ``Data`` it keeps, alternating on the
    same states; the figures that decide which one builds, and whether the views are kept."""
    rows = []
    for s in sizes:
        problem = load_problem("swarm", [f"arms.count={s}"])
        inst = instantiate(problem)
        builder = inst.builder
        rng = np.random.default_rng(0)
        team_ns, loop_ns, reads_ns = [], [], []
        for _ in range(repeats):
            q = inst.q0 + rng.uniform(-0.1, 0.1, inst.q0.size)
            qd = rng.uniform(-0.5, 0.5, inst.q0.size)
            start = time.perf_counter_ns()
            builder.team.evaluate(q, qd)
            middle = time.perf_counter_ns()
            for arm, qi, qdi in zip(inst.arms, builder.split(q), builder.split(qd)):
                arm.evaluate(qi, qdi)
            end = time.perf_counter_ns()
            team_by_reads(builder.team, q, qd)
            team_ns.append(middle - start)
            loop_ns.append(end - middle)
            reads_ns.append(time.perf_counter_ns() - end)
        team, loop = stats(team_ns[repeats // 10 :]), stats(loop_ns[repeats // 10 :])
        reads = stats(reads_ns[repeats // 10 :])
        rows.append(
            {
                "arms": s,
                "team_median_us": team["median_us"],
                "team_p95_us": team["p95_us"],
                "per_arm_loop_median_us": loop["median_us"],
                "per_arm_loop_p95_us": loop["p95_us"],
                "speedup": loop["median_us"] / team["median_us"],
                "team_by_reads_median_us": reads["median_us"],
                "views_speedup": reads["median_us"] / team["median_us"],
            }
        )
    return rows


def team_by_reads(team, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:meth:`qpbench.core.kinematics.TeamKinematics.evaluate` without the views it keeps over
    pinocchio's ``Data`` (``J``, ``dJ`` and the frames' translations): each step reads them
    through pinocchio's accessors (``data.J``, ``data.dJ``, ``data.oMf[f].translation``, one
    Python assignment per arm), then the same compiled algebra. Returns the positions (m),
    velocities (m/s), drifts (m/s^2) and stacked Jacobians, equal to the team's (the tests check
    it): what the views save is the bench's ``views_speedup``."""

    terms = np.empty((3, team.s, 3))
    positions, velocities, drifts = terms[0], terms[1], terms[2]
    stacked = np.empty(3 * team.N)
    whole = len(team.chunks) == 1
    for chunk in team.chunks:
        model, data = chunk.model, chunk.data
        if whole:
            pin.computeJointJacobiansTimeVariation(model, data, q, qd)
        else:
            pin.computeJointJacobiansTimeVariation(model, data, q[chunk.joints], qd[chunk.joints])
        pin.updateFramePlacements(model, data)
        frames = data.oMf
        for i, frame in enumerate(chunk.frames, chunk.first):
            positions[i] = frames[frame].translation
        team_terms(data.J, data.dJ, qd, team.offsets, chunk.first, chunk.last, positions, stacked, velocities, drifts)
    return positions, velocities, drifts, stacked


#: Section 4's slow solvers run up to this many arms (above, a row says so): at 2048 arms
#: exact-sparse, OSQP and ProxQP's sparse solver take 0.1-1 s a step, and grow faster than linearly.
SLOW_SOLVER_ARMS = {"exact-sparse": 2048, "osqp": 2048, "proxsuite-sparse": 2048}

_FOOTPRINT = """
import json, resource, sys, time
import qpbench
from qpbench.core.resources import current_rss
from qpbench.model.instance import instantiate
arms = int(sys.argv[1])
before = current_rss()
start = time.perf_counter()
instance = instantiate(qpbench.load_problem("swarm", [f"arms.count={arms}", 'simulation.matrix_format="sparse"']))
build = time.perf_counter() - start
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
print(json.dumps({"build_s": build, "before": before, "peak": peak}))
"""


def instance_footprint(arms: int, timeout: float = 1800.0) -> dict[str, float]:
    """The ``arms``-arm swarm's instance built in a fresh process (:func:`load_problem` and
    :func:`instantiate`: validation, arms, inverse kinematics, graph, builder): its wall time (s)
    and what it added to the process's peak resident memory (MiB, ``getrusage``, C++ allocations
    included), also per arm."""
    done = subprocess.run(
        [sys.executable, "-c", _FOOTPRINT, str(arms)], capture_output=True, text=True, timeout=timeout, check=False
    )
    if done.returncode != 0:
        raise RuntimeError(f"building the {arms}-arm swarm failed: {done.stderr.strip()[-500:]}")
    measured = json.loads(done.stdout.strip().splitlines()[-1])
    grown = (measured["peak"] - measured["before"]) / 2**20
    return {"build_s": measured["build_s"], "build_peak_mib": grown, "build_mib_per_arm": grown / arms}


def scaling(
    sizes: tuple[int, ...] = (8, 64, 256, 1024, 2048, 4096, 10000),
    repeats: int = 5,
    backends: tuple[str, ...] = ("exact-structured", "exact-sparse", "osqp", "proxsuite-sparse"),
    fit_from: int = 64,
    slow_limits: dict[str, int] | None = None,
) -> dict[str, Any]:
    """Measurement 4: per-step time against the number of arms (grid graph), with the instance's
    build time and peak memory (:func:`instance_footprint`, a fresh process per size) and the
    bounded solve against the unconstrained one (:func:`qpbench.apps.bench.bounded.bounded_row`);
    fitted exponents of each.

    The backends take the settings of the shipped ``large-teams`` configuration (OSQP and ProxQP
    with the infeasibility tolerances these sizes need); each backend of ``slow_limits``
    (:data:`SLOW_SOLVER_ARMS` by default) stops above its size, said in ``stopped``."""
    limits = SLOW_SOLVER_ARMS if slow_limits is None else slow_limits
    large_team_settings = {entry.backend: entry.settings for entry in load_solver_config("large-teams")}
    table, failures, stopped = [], [], {}
    for s in sizes:
        footprint = instance_footprint(s)
        problem = load_problem("swarm", [f"arms.count={s}", 'simulation.matrix_format="sparse"'])
        inst = instantiate(problem)
        qps = random_snapshots(inst, repeats + 1, 0.1)
        row = {"arms": s, "joints": inst.builder.N, "equalities": 3 * s}
        for name in backends:
            if name in limits and s > limits[name]:
                row[name] = float("nan")
                stopped[name] = f"{name}: not run above {limits[name]} arms (slow: see the last size it ran)"
                continue
            settings = large_team_settings.get(name, {})
            try:
                timed = round_robin({name: create_backend(name, **settings)}, qps, problem.period, 1)
                row[name] = timed[name]["median_us"]
            except RuntimeError as exc:  # a solver that fails at a size is recorded, not fatal
                row[name] = float("nan")
                failures.append(f"{name} at {s} arms: {exc}")
        del inst, qps
        bounded = bounded_row(s, repeats)
        row.update(footprint)
        row["bounded_us"], row["bounded_ratio"] = bounded["bounded_us"], bounded["ratio"]
        table.append(row)
    exponents = growth_exponents(table, [*backends, "build_s", "build_peak_mib", "bounded_us"], fit_from)
    return {
        "table": table,
        "exponents": exponents,
        "fit_from": fit_from,
        "failures": failures,
        "stopped": sorted(stopped.values()),
    }


def plant_comparison(
    backend: str = "exact-structured", repeats: int = 3, duration: float | None = None
) -> dict[str, Any]:
    """Measurement 5: the 8-arm pentagram rollout on the kinematic and the MuJoCo plant (the
    problem's defaults for MuJoCo: RK4, 4 substeps), taking turns, the run with the median wall
    time of each; then the MuJoCo plant alone, stepped on the states and accelerations of its own
    rollout, per step: the computed torque (pinocchio RNEA, 8 arms) and MuJoCo's ``mj_step``."""

    over = [] if duration is None else [f"time.duration={duration}"]
    problems = {
        "kinematic": load_problem("pentagram", over),
        "mujoco": load_problem("pentagram", over + ['simulation.plant="mujoco"']),
    }
    walls: dict[str, list[float]] = {name: [] for name in problems}
    for problem in problems.values():  # warm-up: compiled kernels, MuJoCo's first model
        rollout(problem, create_backend(backend), steps=20)
    last = None
    for _ in range(repeats):
        for name, problem in problems.items():
            instance = instantiate(problem)
            start = time.perf_counter_ns()
            run = rollout(problem, create_backend(backend), instance=instance)
            walls[name].append((time.perf_counter_ns() - start) / 1e9)
            if name == "mujoco":
                last = (run, instance)
    run, instance = last
    steps = len(run.t) - 1
    plant = make_plant(problems["mujoco"], instance, steps + 1)
    plant.reset(run.q[0].copy(), run.qd[0].copy())
    control, physics = np.zeros(steps, dtype=np.int64), np.zeros(steps, dtype=np.int64)
    for k in range(steps):
        q, qd = run.q[k].copy(), run.qd[k].copy()
        plant.data.qpos[:], plant.data.qvel[:] = q, qd
        before_c, before_p = plant.control_time_ns, plant.physics_time_ns
        plant.step(k, run.t[k], q, qd, run.qdd[k])
        control[k], physics[k] = plant.control_time_ns - before_c, plant.physics_time_ns - before_p
    kin_s, mj_s = float(np.median(walls["kinematic"])), float(np.median(walls["mujoco"]))
    step_us = mj_s / len(run.t) * 1e6  # mean closed-loop step with the MuJoCo plant
    total = (control + physics) / 1e3
    return {
        "backend": backend,
        "arms": len(instance.arms),
        "steps": len(run.t),
        "repeats": repeats,
        "substeps": plant.settings.substeps,
        "integrator": plant.settings.integrator,
        "kinematic_wall_s": kin_s,
        "mujoco_wall_s": mj_s,
        "mujoco_over_kinematic": mj_s / kin_s,
        "kinematic_step_mean_us": kin_s / len(run.t) * 1e6,
        "mujoco_step_mean_us": step_us,
        "plant_step_median_us": float(np.median(total)),
        "plant_step_mean_us": float(total.mean()),
        "computed_torque_median_us": float(np.median(control) / 1e3),
        "mj_step_median_us": float(np.median(physics) / 1e3),
        "mj_step_mean_us": float(physics.mean() / 1e3),
        "mj_step_per_substep_us": float(np.median(physics) / 1e3 / plant.settings.substeps),
        "plant_share_of_step": float(total.mean()) / step_us,
    }


def run_bench(out: str | Path, quick: bool = False) -> dict[str, Any]:
    """Run every measurement, write ``bench.json`` and ``bench.md``; return the results."""
    steps, warm = (300, 50) if quick else (2000, 200)
    with threadpool_limits(limits=1):
        results = {
            "timer_overhead_ns": timer_overhead_ns(),
            "solver_ratios": solver_ratios(steps, warm),
            "exact_vs_numpy": exact_vs_numpy(steps, warm),
            "rollout": rollout_split(repeats=1 if quick else 3),
            "closed_loop_cost": closed_loop_cost(repeats=1 if quick else 3),  # qpbench.apps.bench.closed_loop
            "kinematics": kinematics_comparison(repeats=50 if quick else 200),
            "isolation": isolation_overhead(duration=0.5 if quick else 2.0, repeats=1 if quick else 3),
            "scaling": scaling(
                sizes=(8, 64, 256) if quick else (8, 64, 256, 1024, 2048, 4096, 10000), repeats=3 if quick else 5
            ),
            "distributed": distributed_step(sizes=(8, 64) if quick else (8, 64, 256, 1024), steps=steps),
            "plant": plant_comparison(repeats=1, duration=0.5) if quick else plant_comparison(),
            "bounded": _bounded(quick),  # qpbench.apps.bench.bounded
            "raw_api": raw_api_ratios(*((200, 20) if quick else (1000, 100))),  # qpbench.apps.bench.raw_api
            # qpbench.apps.bench.warm_start
            "warm_start": warm_start_gains(("pentagram-limited",), 100) if quick else warm_start_gains(),
            "threads": 1,
            "packages": package_versions(),
            "machine": machine(),
        }
    out = Path(out)
    write_text(out.with_suffix(".json"), json.dumps(results, indent=2) + "\n")
    write_text(out.with_suffix(".md"), render_bench(results))
    return results


def _bounded(quick: bool) -> dict[str, Any]:

    return {
        "solvers": bounded_solvers(*((100, 10) if quick else (1000, 100))),
        "scaling": bounded_scaling(sizes=(8, 64) if quick else (8, 64, 256, 1024), repeats=3 if quick else 5),
    }
