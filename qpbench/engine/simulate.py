"""The closed loop of SCHEME.md ("The robot update"): build the QP, solve it, integrate, record.

Each control step ``k`` (time ``t = k tau``): build the QP of scheme (10) from ``(t, q, qd)``,
solve it for ``x = qdd`` with the backend (timed around the solve alone), then integrate with
semi-implicit Euler, ``qd <- qd + tau qdd; q <- q + tau qd`` (the default plant of
``simulation.plant``, :mod:`qpbench.model.plants`; the MuJoCo plant drives the arms' dynamics instead).
The run solves the ``K + 1`` QPs at ``t = 0, tau, ..., T``. A backend that fails or returns
NaN/inf, or a state whose tracking error passes ``simulation.divergence_error`` (m) or whose
joint speed passes ``simulation.divergence_velocity`` (rad/s), stops the rollout with a recorded
status and step. With joint limits, every step's state ``(q, qd)`` and answer ``qdd`` (and the
torque rows ``G qdd <= h``) are checked against the limits by the loop itself
(:func:`qpbench.analysis.violations.limit_violation`, tolerance
:data:`~qpbench.analysis.violations.LIMIT_TOLERANCE` of the limit): a backend that reports
``solved`` while ignoring a bound fails its rollout at that step, with the joint and the amount.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from qpbench.analysis.collision import state_violation
from qpbench.analysis.violations import LIMIT_TOLERANCE, limit_violation, worst_violation
from qpbench.backends import DIVERGED, FAILED, SOLVED, Backend, Dimensions, guarded_setup, guarded_solve
from qpbench.core.budget import BudgetExceeded, Watchdog
from qpbench.core.kkt import guard_pass, kkt_residual
from qpbench.core.noise import NoiseSetting
from qpbench.core.qp import QPSnapshot
from qpbench.core.records import NOT_APPLICABLE, Rollout
from qpbench.core.resources import dense_solver_reason
from qpbench.core.status import ITERATION_LIMIT
from qpbench.engine.realtime import Scheduler, budget_applies, check_budget, realtime_active
from qpbench.model.collision import coupled_rows_reason
from qpbench.model.instance import Instance, instantiate
from qpbench.model.limits import task_residual
from qpbench.model.plants import channel_applies, make_plant
from qpbench.spec.problem import Problem


def rollout(
    problem: Problem,
    backend: Backend,
    *,
    instance: Instance | None = None,
    steps: int | None = None,
    on_step: Callable[[int], None] | None = None,
    on_qp: Callable[[QPSnapshot], None] | None = None,
    noise: NoiseSetting | None | str = "problem",
) -> Rollout:
    """Run ``problem`` in closed loop with ``backend`` driving the arms.

    Args:
        problem: the validated problem.
        backend: a fresh backend (``setup`` is called here, once), created with every setting of
            the run (:func:`qpbench.backends.create_backend`): its label, its time budget
            (``budget``: a solve over its step budget, or a run over its run budget, stops the
            rollout as ``failed``) and, for dynamics noise, its ``noise``. Without
            ``capabilities.structure`` it is handed each QP without the scheme's structure.
        instance: a prebuilt instance (arms and builder) to reuse; built from ``problem`` if None.
        steps: run only the first ``steps + 1`` QPs (default: the whole duration).
        on_step: called with the step index after each step (progress bars).
        on_qp: called with each QP snapshot before it is solved (export).
        noise: a noise setting, None for none, or ``"problem"`` for the problem's own ``[noise]``.
            On the ``dynamics`` channel it is the (dynamic) backend's own: it must have been
            created with it (``create_backend(name, noise=setting.model.spec())``, which
            :meth:`qpbench.core.noise.NoiseSetting.backend_settings` gives), and a backend created with
            a ``noise`` is a run with that dynamics noise; a backend without that channel gives a
            rollout with status ``not-applicable`` and no steps.

    Raises:
        TypeError, ValueError: an argument of the wrong type or value (a backend's name instead
            of a backend, a negative ``steps``), naming it.
    """
    _check_arguments(problem, backend, steps)
    if noise == "problem":
        noise = problem.noise
    noise = _run_noise(backend, noise)
    if noise is not None and not noise.applies_to(backend.capabilities):
        return _not_applicable(problem, backend, noise)
    if noise is not None and not channel_applies(problem.simulation.plant, noise.channel):
        return _not_applicable(
            problem,
            backend,
            noise,
            f"the {noise.channel} noise channel exists only in the mujoco plant (simulation.plant)",
        )
    if problem.limits is not None and not backend.capabilities.inequalities:  # qpbench.model.limits
        return _not_applicable(
            problem,
            backend,
            noise,
            f"{backend.label} cannot take bounds or inequalities "
            "(capabilities.inequalities is false); the problem has joint limits",
        )
    if problem.collision is not None and not backend.capabilities.coupled_rows:  # qpbench.model.collision
        return _not_applicable(problem, backend, noise, coupled_rows_reason(backend))
    too_large = dense_solver_reason(problem, backend.label) if backend.densifies else None
    if too_large is not None:  # (qpbench.core.resources: the other solvers of the run go on)
        return _not_applicable(problem, backend, noise, too_large)
    why = budget_applies(type(backend), problem.realtime)
    if why is not None:
        return _not_applicable(problem, backend, noise, why)
    check_budget(backend, problem.realtime)
    structured = backend.capabilities.structure  # else each QP is handed without its structure
    build_structured = structured or on_qp is not None  # (on_qp sees the structured QP)
    inst = instance or instantiate(problem)
    builder = inst.builder
    K = inst.steps if steps is None else min(int(steps), inst.steps)
    tau = inst.period
    s, m, N = builder.s, builder.m, builder.N
    n_rec = K + 1
    rec = {
        "step": np.arange(n_rec, dtype=np.int64),
        "t": np.full(n_rec, np.nan),
        "translated": np.full((n_rec, s, m), np.nan),
        "desired": np.full((n_rec, m), np.nan),
        "ee_velocity": np.full((n_rec, s, m), np.nan),
        "q": np.full((n_rec, N), np.nan),
        "qd": np.full((n_rec, N), np.nan),
        "qdd": np.full((n_rec, N), np.nan),
        "eps": np.full((n_rec, m * s), np.nan),
        "epsd": np.full((n_rec, m * s), np.nan),
        "solve_time_ns": np.zeros(n_rec, dtype=np.int64),
        "build_time_ns": np.zeros(n_rec, dtype=np.int64),
        "iterations": np.full(n_rec, -1, dtype=np.int64),
        "kkt_residual": np.full(n_rec, np.nan),
        "kkt_residual_mean": np.full(n_rec, np.nan),
    }
    limited = getattr(builder, "limits", None) is not None  # joint limits: the task residual per step
    collision = getattr(builder.limits, "collision", None) if limited else None  # qpbench.model.collision
    if limited:
        rec["task_residual"] = np.full(n_rec, np.nan)
        rec["violation"], rec["violation_abs"] = np.full(n_rec, np.nan), np.full(n_rec, np.nan)
        rec["violation_kind"], rec["violation_index"] = np.zeros(n_rec, np.int64), np.full(n_rec, -1, np.int64)
    acceleration_noise = noise if noise is not None and noise.channel == "acceleration" else None
    measurement_noise = noise if noise is not None and noise.channel in ("measurement", "sensor") else None
    q, qd = inst.q0.copy(), inst.qd0.copy()  # advanced in place
    plant = make_plant(problem, inst, n_rec, noise)
    plant.reset(q, qd)
    speed = _largest_magnitude(qd)
    status, failed_step, reason = SOLVED, None, ""
    setup_time = 0
    threshold = problem.simulation.divergence_error
    speed_limit = problem.simulation.divergence_velocity
    # The hot loop writes each step's values into the preallocated records (bound to locals) and
    # derives positions and tracking errors once at the end; q and qd are advanced in place (the
    # records and the snapshots keep copies).
    r_t, r_translated, r_desired, r_velocity = rec["t"], rec["translated"], rec["desired"], rec["ee_velocity"]
    r_q, r_qd, r_qdd, r_eps, r_epsd = rec["q"], rec["qd"], rec["qdd"], rec["eps"], rec["epsd"]
    r_solve, r_build, r_iterations = rec["solve_time_ns"], rec["build_time_ns"], rec["iterations"]
    r_residual, r_residual_mean = rec["kkt_residual"], rec["kkt_residual_mean"]
    clock = time.perf_counter_ns
    recorded = 0
    # The real-time loop (qpbench.engine.realtime): which steps are solved, when each answer acts.
    # Without it (the ideal loop) every step is solved and its answer acts at once.
    realtime = problem.realtime
    scheduler = Scheduler(realtime, tau, N, n_rec) if realtime_active(realtime) else None
    budgeted = scheduler is not None and realtime.iterations > 0
    count_build = scheduler is not None and realtime.count_build
    private = kkt_error = None  # the guard's copy of a snapshot block and the KKT error (guard_pass)
    watchdog = Watchdog(backend.budget)
    with watchdog:  # (entered before the setup: the setup counts against the run budget)
        for k in range(n_rec):
            t = k * tau
            start = clock()
            if measurement_noise is None:
                qp, cs = builder.build(t, q, qd, k, structured=build_structured)
            else:
                n = measurement_noise.model.sample(t, k, 2 * N)
                qp, _ = builder.build(t, q + n[:N], qd + n[N:], k, structured=build_structured)
            r_build[k] = clock() - start
            if measurement_noise is not None:
                cs = builder.consensus_state(t, q, qd)  # the true state, for the records
            handed = qp if structured else qp.without_structure()
            setup_error = None
            if k == 0:
                start = clock()
                setup_error = guarded_setup(backend, Dimensions.of(handed, tau), handed, watchdog)
                setup_time = clock() - start
            r_t[k] = t
            r_translated[k] = cs.translated
            r_desired[k] = cs.desired
            r_velocity[k] = cs.velocities
            r_q[k] = q
            r_qd[k] = qd
            r_eps[k] = cs.eps
            r_epsd[k] = cs.epsd
            recorded = k + 1
            if not cs.worst_error <= threshold:  # also NaN
                status, failed_step = DIVERGED, k
                reason = (
                    f"tracking error {cs.worst_error:.3g} m passed simulation.divergence_error "
                    f"= {threshold} m at t = {t:.4g} s"
                )
                break
            if not speed <= speed_limit:  # also NaN
                status, failed_step = DIVERGED, k
                reason = (
                    f"joint speed {speed:.3g} rad/s passed simulation.divergence_velocity "
                    f"= {speed_limit} rad/s at t = {t:.4g} s"
                )
                break
            if setup_error is not None:
                status, failed_step, reason = FAILED, k, setup_error
                break
            if scheduler is None or scheduler.wants_solve(k, cs.worst_error, cs.translated):
                if on_qp is not None:
                    on_qp(qp)
                block = handed.block  # the step's own arrays in one block (the dense builder's), or None
                if block is None:
                    before = handed.content()  # the step's own arrays, compared after the solve (outside its timing)
                else:
                    view = block[0]
                    if private is None or private.size != view.size:
                        private = np.empty(view.size)  # the loop's own copy, which no backend sees
                    private[:] = view
                solution = guarded_solve(backend, handed, watchdog)
                residual = None
                if solution.has_iterate:
                    if block is None:
                        changed = handed.content() != before
                    else:  # the tamper check and the KKT residual in one compiled pass
                        y = solution.y_eq
                        with_residual = y is not None and qp.A is not None
                        if with_residual and (kkt_error is None or kkt_error.size != N + y.size):
                            kkt_error = np.empty(N + y.size)
                        changed, squares, total = guard_pass(
                            qp.P,
                            view,
                            private,
                            block[1],
                            solution.x,
                            y if with_residual else _NO_DUALS,
                            with_residual,
                            kkt_error if with_residual else _NO_DUALS,
                        )
                        if with_residual:
                            residual = math.sqrt(squares), total / (N + y.size)
                    if changed:
                        solution.status = FAILED
                        solution.reason = (
                            "the backend changed the QP it was given in place, around numpy's read-only "
                            "flags (q, A, b or the state): its answer is to another QP"
                        )
                r_solve[k] = solution.solve_time_ns
                if solution.iterations is not None:
                    r_iterations[k] = solution.iterations
                if not (solution.ok or budgeted and solution.has_iterate):
                    status, failed_step, reason = solution.status, k, solution.reason
                    break
                x = solution.x
                if limited:
                    rec["task_residual"][k] = task_residual(qp, x)
                if limited and scheduler is None:  # the answer acts at once: checked before it acts
                    why = _checked_answer(rec, k, builder, q, qd, x, qp)
                    if why is None and collision is not None:  # the state against the margin
                        why = state_violation(collision, q, problem.collision.tolerance, k)
                        why = why and f"the arms pass the collision margin (checked by the closed loop): {why}"
                    if why is not None:
                        status, failed_step, reason = FAILED, k, why
                        break
                if residual is not None:
                    r_residual[k], r_residual_mean[k] = residual
                elif solution.y_eq is not None and qp.A is not None:
                    r_residual[k], r_residual_mean[k] = kkt_residual(qp, x, solution.y_eq)
                if scheduler is not None:
                    latency = solution.convert_time_ns + solution.solve_time_ns + (r_build[k] if count_build else 0)
                    scheduler.submit(k, x, latency, solution.status == ITERATION_LIMIT)
            if scheduler is not None:
                x = scheduler.command(k)  # the newest answer that has arrived, else the last one
                if limited:  # the state and the applied command, recorded: the verdict judges them
                    _record_violation(rec, k, worst_violation(builder.limits, q, qd, x, qp))
            r_qdd[k] = x
            if acceleration_noise is not None:
                x = x + acceleration_noise.model.sample(t, k, N)
            plant_error = _guarded_plant_step(plant, watchdog, k, t, q, qd, x)
            if isinstance(plant_error, str):
                status, failed_step, reason = FAILED, k, plant_error
                break
            speed = plant_error
            if on_step is not None:
                on_step(k)
            if k + 1 < n_rec and watchdog.expired():
                status, failed_step, reason = FAILED, k + 1, watchdog.budget.run_message(k + 1)
                break
    h = np.array([arm.h for arm in inst.arms])
    rec["position"] = rec["translated"] + h
    rec["tracking_error"] = np.linalg.norm(rec["translated"] - rec["desired"][:, None, :], axis=2)
    trimmed = {key: value[:recorded] for key, value in rec.items()}
    plant_records = plant.records(recorded)
    return Rollout(
        solver=backend.label,
        problem=problem.name,
        problem_hash=problem.hash,
        status=status,
        steps_planned=K,
        joints_per_arm=list(builder.sizes),
        q_desired=builder.q_desired.copy(),
        setup_time_ns=setup_time,
        failed_step=failed_step,
        reason=reason,
        noise={} if noise is None else noise.spec(),
        plant=plant.spec(),
        torque=plant_records.get("torque"),
        saturated=plant_records.get("saturated"),
        realtime=None if scheduler is None else scheduler.trimmed(recorded),
        **trimmed,
    )


def _record_violation(rec: dict, k: int, worst: tuple[float, float, int, int]) -> None:
    """Write step ``k``'s worst violation (:func:`qpbench.analysis.violations.worst_violation`)."""
    rec["violation"][k], rec["violation_abs"][k], rec["violation_kind"][k], rec["violation_index"][k] = worst


def _checked_answer(rec: dict, k: int, builder, q, qd, x, qp) -> str | None:
    """The ideal loop's check of step ``k``'s state ``(q, qd)`` and answer ``x`` against the joint
    limits (recorded), and why it fails the rollout (the worst limit passed by more than
    :data:`~qpbench.analysis.violations.LIMIT_TOLERANCE` of it), or None."""
    worst = worst_violation(builder.limits, q, qd, x, qp)
    _record_violation(rec, k, worst)
    if not worst[0] > LIMIT_TOLERANCE:
        return None
    message = limit_violation(builder.limits, q, qd, x, qp, joints_per_arm=builder.sizes)
    return f"the answer breaks the joint limits (checked by the closed loop): {message or worst}"


#: the empty duals and KKT error of a guard pass without the residual
_NO_DUALS = np.zeros(0)


def _guarded_plant_step(plant, watchdog: Watchdog, k: int, t: float, q, qd, x) -> float | str:
    """``plant.step(k, t, q, qd, x)`` (the largest joint speed after it, rad/s) under the step's
    budgets: interrupted as a solve is when it passes the per-step or the run budget (where the
    watchdog reaches it: between native calls, as MuJoCo's ``mj_step`` returns), or failed when it
    returns over the per-step budget; the reason (a str) then."""
    start = time.perf_counter()
    watchdog.begin("the plant step")
    try:
        speed = plant.step(k, t, q, qd, x)
    except BudgetExceeded as exc:
        return exc.message
    finally:
        watchdog.end()
    seconds = time.perf_counter() - start
    if watchdog.budget.step is not None and seconds > watchdog.budget.step:
        return watchdog.budget.step_message(seconds, "the plant step")
    return speed


def _check_arguments(problem: Problem, backend: Backend, steps: int | None) -> None:
    """Refuse, naming the argument, a ``problem`` that is not a :class:`Problem`, a ``backend``
    that is not a :class:`Backend` (its name, say) and a ``steps`` that is not a non-negative
    integer."""
    if not isinstance(problem, Problem):
        raise TypeError(
            f"rollout(): argument 'problem' must be a qpbench Problem (qpbench.load_problem(name)), "
            f"got {type(problem).__name__} {problem!r:.60}"
        )
    if not isinstance(backend, Backend):
        hint = f" (create it: qpbench.create_backend({backend!r}))" if isinstance(backend, str) else ""
        raise TypeError(
            f"rollout(): argument 'backend' must be a qpbench Backend{hint}, got {type(backend).__name__} {backend!r:.60}"
        )
    if steps is not None and (isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 0):
        raise ValueError(
            f"rollout(): argument 'steps' must be a non-negative integer (the run solves steps 0..steps) "
            f"or None for the whole duration, got {steps!r}"
        )


def _run_noise(backend: Backend, noise: NoiseSetting | None) -> NoiseSetting | None:
    """The noise of a rollout of ``backend`` asked to run under ``noise``: on the dynamics channel
    of a dynamic backend, the noise it was created with (its ``noise`` setting), which must be
    ``noise`` when one is asked for; a clear error when they differ (the harness gives a backend
    no setting after it is created)."""
    own = backend.noise if backend.capabilities.dynamic else None
    if own is None:
        if noise is not None and noise.channel == "dynamics" and backend.capabilities.dynamic:
            raise ValueError(
                f"{backend.label}: the run's noise is on the dynamics channel ({noise.label}), which is the "
                f"backend's own: create it with that noise, create_backend({backend.name!r}, "
                f"noise={noise.model.spec()!r}) (NoiseSetting.backend_settings), or run with noise=None"
            )
        return noise
    if noise is None:
        return NoiseSetting("dynamics", own)
    if noise.channel != "dynamics" or noise.model != own:
        raise ValueError(
            f"{backend.label}: it was created with the dynamics noise {own.spec()} but the run asks for "
            f"{noise.label}; a rollout has one noise: create the backend with the run's noise or without one"
        )
    return noise


def _largest_magnitude(v: np.ndarray) -> float:
    """``max_j |v_j|``, NaN when one is NaN, 0 for an empty ``v``."""
    return float(np.max(np.abs(v), initial=0.0)) if not np.isnan(v).any() else math.nan


def failed_rollout(
    problem: Problem,
    backend: Backend,
    reason: str,
    failed_step: int | None = None,
    status: str = FAILED,
    noise: NoiseSetting | None = None,
) -> Rollout:
    """A rollout with no records: a backend that was not run (``status`` ``not-applicable``) or
    whose run left nothing (an isolated worker that crashed, a run interrupted), with the reason."""
    empty = np.zeros(0)
    sizes = problem.arms.count
    return Rollout(
        solver=backend.label,
        problem=problem.name,
        problem_hash=problem.hash,
        status=status,
        steps_planned=problem.steps,
        step=np.zeros(0, dtype=np.int64),
        t=empty,
        position=np.zeros((0, sizes, 3)),
        translated=np.zeros((0, sizes, 3)),
        desired=np.zeros((0, 3)),
        ee_velocity=np.zeros((0, sizes, 3)),
        tracking_error=np.zeros((0, sizes)),
        q=np.zeros((0, 0)),
        qd=np.zeros((0, 0)),
        qdd=np.zeros((0, 0)),
        eps=np.zeros((0, 3 * sizes)),
        epsd=np.zeros((0, 3 * sizes)),
        solve_time_ns=np.zeros(0, dtype=np.int64),
        build_time_ns=np.zeros(0, dtype=np.int64),
        iterations=np.zeros(0, dtype=np.int64),
        kkt_residual=empty,
        kkt_residual_mean=empty,
        joints_per_arm=[],
        q_desired=empty,
        failed_step=failed_step,
        reason=reason,
        noise={} if noise is None else noise.spec(),
    )


def _not_applicable(problem: Problem, backend: Backend, noise: NoiseSetting | None, reason: str = "") -> Rollout:
    """The labelled empty rollout of a backend that lacks what the problem needs (a noise channel,
    or, with ``reason``, another capability such as inequalities)."""
    reason = reason or f"the {noise.channel} noise channel exists only in dynamic solvers; {backend.label} has none"
    return failed_rollout(problem, backend, reason, status=NOT_APPLICABLE, noise=noise)
