"""Part of measurement 3: what the guarded closed loop costs, against a user's own loop and the floor.

Three loops drive the 8-arm pentagram for its whole duration (20 s at 1 ms), taking turns
(``repeats`` rounds, the order reversed every other round), each timed by the thread's CPU time
and its wall time:

- the closed loop (:func:`qpbench.engine.simulate.rollout`) with ``exact`` and
  ``exact-structured``: snapshots, the guard (finiteness and shapes, the tamper check, budgets),
  the recorded KKT residual, the divergence checks, the records;
- :func:`naive_loop`, what a user writes by hand with pinocchio and numpy from docs/scheme.md: each
  arm's kinematics with pinocchio, the KKT system of scheme (10) assembled with numpy,
  ``numpy.linalg.solve``, the semi-implicit Euler step;
- :func:`bare_loop`, the floor: the project's kernels with nothing around them.

``vs_naive`` is the closed loop's median CPU time over the naive loop's (target <= 0.15) and
``vs_bare`` over the bare loop's (target <= 2).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pinocchio as pin

from qpbench.backends import create_backend
from qpbench.backends.exact import SCHUR_SOLVED, diagonal_schur_solve
from qpbench.core.robot import EE_FRAME
from qpbench.engine.simulate import rollout
from qpbench.model.instance import Instance, instantiate
from qpbench.model.plants.kinematic import semi_implicit_euler
from qpbench.model.scheme import psi
from qpbench.spec.problem import Problem, load_problem

#: the label of :func:`naive_loop`'s row
NAIVE_LOOP = "naive loop (pinocchio + numpy)"

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


def naive_loop(
    problem: Problem, steps: int | None = None, instance: Instance | None = None
) -> tuple[float, np.ndarray]:
    """Scheme (10) in closed loop as a user writes it with pinocchio and numpy (docs/scheme.md), the
    baseline of :func:`closed_loop_cost`. The constants are set up once: ``M = (L + V) kron I_3``,
    the offsets ``h_i``, the gains. Each step ``k`` (``t = k tau``, s):

    - per arm, with pinocchio: ``f_i(q_i)`` (m), ``J_i`` (m/rad, the linear rows of the frame
      Jacobian in ``LOCAL_WORLD_ALIGNED``) and the drift ``Jd_i qd_i`` (m/s^2, the frame's
      classical acceleration at ``qdd_i = 0``);
    - with numpy: ``Jb = blockdiag(J_i)``, ``eps = M (A - 1 kron r_d)``, ``epsd = M (Jb qd -
      1 kron rd_d)``, ``A_eq = M Jb``, ``b_eq = M (1 kron rdd_d - Jd qd) - (1 + vs + rho + mu)
      epsd - (vs + rho mu) eps``, ``c = gamma varrho qd + omega psi(t) ((rho_j + mu_j) qd + rho_j
      mu_j (q - q_d))``, and ``[[I, A_eq'], [A_eq, 0]] [x; theta] = [-c; b_eq]`` by
      ``numpy.linalg.solve``;
    - ``qd <- qd + tau x; q <- q + tau qd``.

    ``steps``: the first ``steps + 1`` QPs only (default: the whole duration); ``instance``: a
    prebuilt instance of ``problem`` (default: built here). Returns the wall
    time of the loop (s; the setup above it not included, as for :func:`bare_loop`) and the joint
    angles of the last step (rad), as the closed loop records them (before its update)."""
    if problem.limits is not None:
        raise ValueError(
            f"naive_loop(): problem {problem.name!r} has joint limits; the naive loop is scheme (10) alone"
        )
    instance = instance or instantiate(problem)
    builder = instance.builder
    arms, path, gains = instance.arms, builder.path, builder.gains  # (the problem's data, nothing else)
    s, N, tau, duration = len(arms), builder.N, instance.period, builder.duration
    offsets = builder.offsets
    M = np.kron(np.asarray(builder.consensus, dtype=float), np.eye(3))
    h = np.concatenate([arm.h for arm in arms])
    damping, stiffness = gains.damping, gains.stiffness
    jdf_rho, jdf_mu = gains.jdf_gains
    q_desired = builder.q_desired
    q, qd = instance.q0.copy(), instance.qd0.copy()
    models = []  # each arm's own pinocchio model, placed at its base, with its data and end-effector frame
    for arm in arms:
        model = pin.appendModel(pin.Model(), arm.robot.build_model(), 0, arm.base)
        models.append((model, model.createData(), model.getFrameId(EE_FRAME), np.zeros(model.nq)))
    n_steps = (instance.steps if steps is None else min(int(steps), instance.steps)) + 1
    final = q.copy()
    start = time.perf_counter_ns()
    for k in range(n_steps):
        t = k * tau
        positions = np.empty(3 * s)
        drifts = np.empty(3 * s)
        Jb = np.zeros((3 * s, N))
        for i, (model, data, frame, zero) in enumerate(models):
            qi, qdi = q[offsets[i] : offsets[i + 1]], qd[offsets[i] : offsets[i + 1]]
            pin.forwardKinematics(model, data, qi, qdi, zero)
            pin.computeJointJacobians(model, data)
            positions[3 * i : 3 * i + 3] = pin.updateFramePlacement(model, data, frame).translation
            Jb[3 * i : 3 * i + 3, offsets[i] : offsets[i + 1]] = pin.getFrameJacobian(model, data, frame, _LWA)[:3]
            drifts[3 * i : 3 * i + 3] = pin.getFrameClassicalAcceleration(model, data, frame, _LWA).linear
        r, rd, rdd = path.evaluate(t)
        eps = M @ (positions - h - np.tile(r, s))
        epsd = M @ (Jb @ qd - np.tile(rd, s))
        A = M @ Jb
        b = M @ (np.tile(rdd, s) - drifts) - damping * epsd - stiffness * eps
        weight = gains.omega * psi(t, duration)
        c = gains.gamma * gains.varrho * qd + weight * ((jdf_rho + jdf_mu) * qd + jdf_rho * jdf_mu * (q - q_desired))
        kkt = np.block([[np.eye(N), A.T], [A, np.zeros((3 * s, 3 * s))]])
        x = np.linalg.solve(kkt, np.concatenate([-c, b]))[:N]
        if k == n_steps - 1:
            final = q.copy()
        qd += tau * x
        q += tau * qd
    return (time.perf_counter_ns() - start) / 1e9, final


def closed_loop_cost(
    backends: tuple[str, ...] = ("exact", "exact-structured"), repeats: int = 3, problem: Problem | None = None
) -> dict[str, Any]:
    """The closed loop's cost against :func:`naive_loop` and :func:`bare_loop`, on the 20 s
    pentagram by default: every contender once per round on an instance built before its timing,
    ``repeats`` rounds, the order reversed every other round. Each run is timed by the thread's
    CPU time (``cpu_s``, s: what the ratios use, since a machine shared with other work stretches
    the wall time of whichever contender it hits) and the wall time (``wall_s``). Returns the
    rows (medians; ``vs_naive`` and ``vs_bare`` the ratios of the CPU-time medians;
    ``final_agreement`` the largest difference (rad) between a loop's last joint angles and the
    naive loop's: the same scheme, computed in another order), the backends and ``repeats``."""
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
        raise ValueError(f"closed_loop_cost(): argument 'repeats' must be a positive integer, got {repeats!r}")
    problem = problem or load_problem("pentagram")
    contenders: dict[str, Callable[[Instance], np.ndarray]] = {
        NAIVE_LOOP: lambda instance: naive_loop(problem, instance=instance)[1],
        BARE_LOOP: lambda instance: bare_loop(problem, instance=instance)[1],
    }
    for name in backends:
        contenders[name] = _closed_loop(problem, name)
    naive_loop(problem, steps=20)  # warm-up: every kernel compiled or loaded, pinocchio's first calls
    bare_loop(problem, steps=20)
    for name in backends:
        rollout(problem, create_backend(name), steps=20)
    cpu: dict[str, list[float]] = {name: [] for name in contenders}
    wall: dict[str, list[float]] = {name: [] for name in contenders}
    finals: dict[str, np.ndarray] = {}
    names = list(contenders)
    for turn in range(repeats):
        for name in names if turn % 2 == 0 else names[::-1]:
            instance = instantiate(problem)
            start_cpu, start_wall = time.thread_time_ns(), time.perf_counter_ns()
            finals[name] = contenders[name](instance)
            wall[name].append((time.perf_counter_ns() - start_wall) / 1e9)
            cpu[name].append((time.thread_time_ns() - start_cpu) / 1e9)
    median = {name: float(np.median(values)) for name, values in cpu.items()}
    naive, bare = median[NAIVE_LOOP], median[BARE_LOOP]
    steps = problem.steps + 1
    rows = [
        {
            "loop": name,
            "steps": steps,
            "cpu_s": median[name],
            "wall_s": float(np.median(wall[name])),
            "per_step_us": median[name] / steps * 1e6,
            "vs_naive": median[name] / naive,
            "vs_bare": median[name] / bare,
            "final_agreement": float(np.max(np.abs(finals[name] - finals[NAIVE_LOOP]))),
            "repeats": repeats,
        }
        for name in names
    ]
    return {"rows": rows, "backends": list(backends), "repeats": repeats}


def _closed_loop(problem: Problem, name: str) -> Callable[[Instance], np.ndarray]:
    """The closed loop of ``name`` on ``instance`` with a new backend: its last joint angles; a
    rollout that does not complete raises (its reason)."""

    def run(instance: Instance) -> np.ndarray:
        result = rollout(problem, create_backend(name), instance=instance)
        if not result.completed:
            raise RuntimeError(f"the closed loop of {name} did not complete: {result.status} ({result.reason})")
        return result.q[-1]

    return run


#: the label of :func:`bare_loop`'s row in the rollout split
BARE_LOOP = "exact, bare loop"


def bare_loop(
    problem: Problem, steps: int | None = None, instance: Instance | None = None
) -> tuple[dict[str, Any], np.ndarray]:
    """The floor of measurement 3: the same closed loop with nothing but what a step needs,
    written out here: the team's kinematics (pinocchio and its compiled algebra), the assembly
    kernel of the QP, ``exact``'s compiled KKT solve (``diagonal_schur_solve`` of
    :mod:`qpbench.backends.exact`, timed alone) and the semi-implicit Euler step; no snapshot, no
    guard or tamper check, no records. ``steps``: the first ``steps + 1`` only (default: all).
    Returns the row of the split and the joint angles of the last step (rad), which are those of
    the rollout with ``exact`` bit for bit (the same kernels on the same inputs). Its
    ``overhead_ratio`` is the least any loop around these calls can reach from Python.
    ``instance``: a prebuilt instance of ``problem`` (default: built here)."""

    instance = instance or instantiate(problem)
    builder = instance.builder
    team, P, tau, N = builder.team, builder.P, instance.period, builder.N
    q, qd = instance.q0.copy(), instance.qd0.copy()
    clock = time.perf_counter_ns
    kin_ns = asm_ns = solve_ns = 0
    steps = (instance.steps if steps is None else min(int(steps), instance.steps)) + 1
    start = clock()
    for k in range(steps):
        t = k * tau
        a = clock()
        kin = team.evaluate(q, qd)
        b = clock()
        A, rhs, c, _ = builder.terms(t, q, qd, kin)
        x, y = np.empty(N), np.empty(A.shape[0])
        s0 = clock()
        outcome = diagonal_schur_solve(P, A, c, rhs, x, y)
        s1 = clock()
        if outcome != SCHUR_SOLVED:
            raise RuntimeError(f"the bare loop's solve failed at step {k} (outcome {outcome})")
        if k == steps - 1:
            final = q.copy()  # the state of the last step, as the rollout records it
        semi_implicit_euler(q, qd, x, tau)
        kin_ns += b - a
        asm_ns += s0 - b
        solve_ns += s1 - s0
    wall = clock() - start
    return split_row(BARE_LOOP, steps, wall, kin_ns, asm_ns, solve_ns), final


def split_row(solver: str, steps: int, wall: int, kinematics: int, assembly: int, solving: int) -> dict[str, Any]:
    """A row of the rollout split from its times (ns): seconds, the rest of the loop, the time
    inside pinocchio and the solver, and the wall time over it."""
    return {
        "solver": solver,
        "steps": steps,
        "wall_s": wall / 1e9,
        "kinematics_s": kinematics / 1e9,
        "assembly_s": assembly / 1e9,
        "solving_s": solving / 1e9,
        "loop_and_recording_s": (wall - kinematics - assembly - solving) / 1e9,
        "inside_s": (kinematics + solving) / 1e9,
        "overhead_ratio": wall / (kinematics + solving),
        "per_step_us": wall / steps / 1e3,
    }
