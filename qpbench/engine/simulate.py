"""The closed loop of docs/scheme.md ("The robot update"): build the QP, solve it, integrate, record.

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

from qpbench.analysis.collision import describe_margin, margin_violation
from qpbench.analysis.violations import LIMIT_TOLERANCE, limit_violation, worst_violation
from qpbench.backends import DIVERGED, FAILED, SOLVED, Backend, Dimensions, guarded_setup, guarded_solve
from qpbench.core._jit import writable
from qpbench.core.arguments import check_steps
from qpbench.core.budget import BudgetExceeded, Watchdog
from qpbench.core.kkt import guard_pass, kkt_residual
from qpbench.core.noise import NoiseSetting
from qpbench.core.qp import QPSnapshot
from qpbench.core.records import CLOCK_ARRAYS, NOT_APPLICABLE, Rollout
from qpbench.core.status import ITERATION_LIMIT
from qpbench.engine.admission import Admission, admit
from qpbench.engine.realtime import Scheduler, realtime_active
from qpbench.model.instance import Instance, instantiate
from qpbench.model.limits import task_residual
from qpbench.model.plants import make_plant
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
    admission: Admission | None = None,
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
            a ``noise`` is a run with that dynamics noise.

        admission: the backend's admission on ``problem`` (:func:`qpbench.engine.admission.admit`,
            which the harness decides once before any loop, :func:`~qpbench.engine.admission.admit_entries`):
            taken as it is (its noise is the rollout's; ``noise`` is then not read). None: admitted
            here, once, under ``noise``.

    A backend that lacks what the problem needs gives a rollout with status ``not-applicable``,
    its reason and no steps.

    Raises:
        TypeError, ValueError: an argument of the wrong type or value (a backend's name instead
            of a backend, a negative ``steps``), naming it.
    """
    _check_arguments(problem, backend, steps)
    if admission is None:
        admission = admit(problem, backend, noise)
    if not admission.admitted:
        return failed_rollout(problem, backend, admission.reason, status=NOT_APPLICABLE, noise=admission.noise)
    loop = ClosedLoop(problem, backend, admission.noise, instance or instantiate(problem), steps, on_qp)
    return loop.run(on_step)


class Recorder:
    """The preallocated per-step records of a rollout (:class:`qpbench.core.records.Rollout`'s arrays,
    ``n`` steps for ``s`` arms, ``m``-dimensional tasks and ``N`` joints; NaN until written), and the
    number of steps written."""

    def __init__(self, n: int, s: int, m: int, N: int, limited: bool) -> None:
        self.arrays = {
            "step": np.arange(n, dtype=np.int64),
            "t": np.full(n, np.nan),
            "translated": np.full((n, s, m), np.nan),
            "desired": np.full((n, m), np.nan),
            "ee_velocity": np.full((n, s, m), np.nan),
            "q": np.full((n, N), np.nan),
            "qd": np.full((n, N), np.nan),
            "qdd": np.full((n, N), np.nan),
            "eps": np.full((n, m * s), np.nan),
            "epsd": np.full((n, m * s), np.nan),
            "solve_time_ns": np.zeros(n, dtype=np.int64),
            "build_time_ns": np.zeros(n, dtype=np.int64),
            "iterations": np.full(n, -1, dtype=np.int64),
            "kkt_residual": np.full(n, np.nan),
            "kkt_residual_mean": np.full(n, np.nan),
            **{name: np.zeros(n, dtype=np.int64) for name in CLOCK_ARRAYS},  # CPU clocks (thread_time_ns)
        }
        if limited:  # joint limits: the task residual and the worst violation per step
            self.arrays["task_residual"] = np.full(n, np.nan)
            self.arrays["violation"], self.arrays["violation_abs"] = np.full(n, np.nan), np.full(n, np.nan)
            self.arrays["violation_kind"] = np.zeros(n, np.int64)
            self.arrays["violation_index"] = np.full(n, -1, np.int64)
        for name, array in self.arrays.items():  # bound as attributes for the hot loop
            setattr(self, name, array)
        self.recorded = 0

    def state(self, k: int, t: float, cs, q: np.ndarray, qd: np.ndarray) -> None:
        """Step ``k``'s time (s), consensus state ``cs`` (positions m, velocities m/s, errors) and
        joint state ``(q, qd)`` (rad, rad/s; copied)."""
        self.t[k] = t
        self.translated[k] = cs.translated
        self.desired[k] = cs.desired
        self.ee_velocity[k] = cs.velocities
        self.q[k] = q
        self.qd[k] = qd
        self.eps[k] = cs.eps
        self.epsd[k] = cs.epsd
        self.recorded = k + 1

    def record_violation(self, k: int, worst: tuple[float, float, int, int]) -> None:
        """Step ``k``'s worst violation (:func:`qpbench.analysis.violations.worst_violation`)."""
        self.violation[k], self.violation_abs[k], self.violation_kind[k], self.violation_index[k] = worst

    def finish(self, offsets: np.ndarray) -> dict[str, np.ndarray]:
        """The recorded steps, with the end-effector positions (``translated + h_i``, ``offsets``
        the ``(s, 3)`` offsets ``h_i``, m) and the tracking errors ``||A_i - r_d||`` (m)."""
        rec = self.arrays
        rec["position"] = rec["translated"] + offsets
        rec["tracking_error"] = np.linalg.norm(rec["translated"] - rec["desired"][:, None, :], axis=2)
        return {key: value[: self.recorded] for key, value in rec.items()}


class StepGuard:
    """Each solve under the loop's guard: the backend's answer to the QP it was handed, checked for
    in-place changes of that QP (against the loop's own copy, which no backend sees), with the KKT
    residual of the answer computed in the same compiled pass where the QP is one block."""

    def __init__(self) -> None:
        self.private: np.ndarray | None = None  # the guard's copy of a snapshot block
        self.kkt_error: np.ndarray | None = None  # (guard_pass's work array)

    def solve(self, backend: Backend, handed: QPSnapshot, qp: QPSnapshot, watchdog: Watchdog):
        """The solution of ``handed`` (``qp``: the same step's QP with its structure) and its KKT
        residual ``(||r||_2, mean r)``, or None where the guard pass did not compute it; the
        solution's status is ``failed`` when the backend changed what it was handed."""
        block = handed.block  # the step's own arrays in one block (the dense builder's), or None
        if block is None:
            before = handed.content()  # compared after the solve (outside its timing)
        else:
            view = block[0]
            if self.private is None or self.private.size != view.size:
                self.private = np.empty(view.size)
            self.private[:] = view
        solution = guarded_solve(backend, handed, watchdog)
        residual = None
        if solution.has_iterate:
            if block is None:
                changed = handed.content() != before
            else:  # the tamper check and the KKT residual in one compiled pass
                changed, residual = self._pass(qp, view, block[1], solution)
            if changed:
                solution.status = FAILED
                solution.reason = (
                    "the backend changed the QP it was given in place, around numpy's read-only "
                    "flags (q, A, b or the state): its answer is to another QP"
                )
        return solution, residual

    def _pass(self, qp: QPSnapshot, view: np.ndarray, layout, solution):
        """:func:`qpbench.core.kkt.guard_pass` over the block ``view``: (changed, residual or None)."""
        y = solution.y_eq
        with_residual = y is not None and qp.A is not None
        n = qp.P.shape[0]
        if with_residual and (self.kkt_error is None or self.kkt_error.size != n + y.size):
            self.kkt_error = np.empty(n + y.size)
        changed, squares, total = guard_pass(
            qp.P,
            view,
            self.private,
            layout,
            writable(solution.x),  # (a solver's read-only answer copied: guard_pass compiles once)
            writable(y) if with_residual else _NO_DUALS,
            with_residual,
            self.kkt_error if with_residual else _NO_DUALS,
        )
        residual = (math.sqrt(squares), total / (n + y.size)) if with_residual else None
        return changed, residual


def divergence(cs, speed: float, threshold: float, speed_limit: float, t: float) -> str | None:
    """Why the state has diverged (the worst tracking error of ``cs`` past ``threshold``, m, or the
    largest joint ``speed`` past ``speed_limit``, rad/s; NaN counts as past), or None."""
    if not cs.worst_error <= threshold:
        return (
            f"tracking error {cs.worst_error:.3g} m passed simulation.divergence_error = {threshold} m at t = {t:.4g} s"
        )
    if not speed <= speed_limit:
        return f"joint speed {speed:.3g} rad/s passed simulation.divergence_velocity = {speed_limit} rad/s at t = {t:.4g} s"
    return None


class StateChecks:
    """The limit checks of each step from the recorded state ``(q, qd)`` and the command that acts:
    the joint limits, the torque rows and the collision margin, the same in every loop mode. In the
    ideal loop the step's answer acts at once and a broken limit stops the rollout; under
    ``[realtime]`` every step's worst violation is recorded for the verdict
    (qpbench.analysis.verdict), the collision margin's among them
    (:func:`qpbench.analysis.collision.margin_violation`)."""

    def __init__(self, problem: Problem, builder, recorder: Recorder) -> None:
        self.builder = builder
        self.recorder = recorder
        self.limited = getattr(builder, "limits", None) is not None
        self.collision = getattr(builder.limits, "collision", None) if self.limited else None
        self.collision_tolerance = problem.collision.tolerance if self.collision is not None else 0.0

    def _violations(self, q, qd, x, qp) -> tuple[tuple[float, float, int, int], tuple[float, float, int, int] | None]:
        """The step's worst violation of the joint limits and torque rows, and of the collision
        margin (None without collision rows)."""
        joints = worst_violation(self.builder.limits, q, qd, x, qp)
        margin = None if self.collision is None else margin_violation(self.collision, q, self.collision_tolerance)
        return joints, margin

    def _record(self, k: int, joints, margin) -> None:
        """Record the worse of the two (their ``relative`` measures compare: each is past its
        tolerance above :data:`~qpbench.analysis.violations.LIMIT_TOLERANCE`)."""
        self.recorder.record_violation(k, joints if margin is None or joints[0] >= margin[0] else margin)

    def answer(self, k: int, q, qd, x, qp) -> str | None:
        """The ideal loop's check of step ``k``'s state and answer ``x`` (recorded), and why it fails
        the rollout (a limit passed by more than
        :data:`~qpbench.analysis.violations.LIMIT_TOLERANCE` of it, or the collision margin), or None."""
        builder = self.builder
        joints, margin = self._violations(q, qd, x, qp)
        self._record(k, joints, margin)
        if joints[0] > LIMIT_TOLERANCE:
            message = limit_violation(builder.limits, q, qd, x, qp, joints_per_arm=builder.sizes)
            return f"the answer breaks the joint limits (checked by the closed loop): {message or joints}"
        why = None if margin is None else describe_margin(self.collision, margin, self.collision_tolerance, k)
        if why is not None:
            return f"the arms pass the collision margin (checked by the closed loop): {why}"
        return None

    def applied(self, k: int, q, qd, x, qp) -> None:
        """Record step ``k``'s worst violation by the state and the applied command ``x``."""
        self._record(k, *self._violations(q, qd, x, qp))


class ClosedLoop:
    """One closed-loop rollout (module docstring), composed of its parts: the :class:`Recorder`, the
    :class:`StepGuard`, the :class:`StateChecks`, the plant and, under ``[realtime]``, the
    :class:`~qpbench.engine.realtime.Scheduler`. Built for an admitted backend
    (:func:`qpbench.engine.admission.admit`): it checks nothing the admission decided."""

    def __init__(self, problem: Problem, backend: Backend, noise, inst: Instance, steps, on_qp) -> None:
        self.problem, self.backend, self.noise, self.inst, self.on_qp = problem, backend, noise, inst, on_qp
        builder = self.builder = inst.builder
        self.K = inst.steps if steps is None else min(int(steps), inst.steps)
        self.n_rec = self.K + 1
        self.structured = backend.capabilities.structure  # else each QP is handed without its structure
        self.build_structured = self.structured or on_qp is not None  # (on_qp sees the structured QP)
        self.recorder = Recorder(self.n_rec, builder.s, builder.m, builder.N, builder.limits is not None)
        self.guard = StepGuard()
        self.checks = StateChecks(problem, builder, self.recorder)
        self.acceleration_noise = noise if noise is not None and noise.channel == "acceleration" else None
        measured = noise is not None and noise.channel in ("measurement", "sensor")
        self.measurement_noise = noise if measured else None
        realtime = problem.realtime
        active = realtime_active(realtime)
        self.scheduler = Scheduler(realtime, inst.period, builder.N, self.n_rec, backend.label) if active else None
        self.lazy = self.scheduler is not None and self.scheduler.lazy_build  # (Scheduler.lazy_build)
        self.budgeted = self.scheduler is not None and realtime.iterations > 0
        self.count_build = self.scheduler is not None and realtime.count_build
        self.plant = make_plant(problem, inst, self.n_rec, noise)
        self.setup_time = 0
        simulation = problem.simulation
        self.thresholds = simulation.divergence_error, simulation.divergence_velocity
        self.period = inst.period

    def run(self, on_step: Callable[[int], None] | None) -> Rollout:
        """Every step until the end or the first stop; the rollout of what was recorded."""
        q, qd = self.inst.q0.copy(), self.inst.qd0.copy()  # advanced in place
        self.plant.reset(q, qd)
        speed = _largest_magnitude(qd)
        status, failed_step, reason = SOLVED, None, ""
        watchdog = Watchdog(self.backend.budget)
        with watchdog:  # (entered before the setup: the setup counts against the run budget)
            for k in range(self.n_rec):
                stop = self.step(k, q, qd, speed, watchdog)
                if isinstance(stop, tuple):
                    status, failed_step, reason = stop
                    break
                speed = stop
                if on_step is not None:
                    on_step(k)
                if k + 1 < self.n_rec and watchdog.expired():
                    status, failed_step, reason = FAILED, k + 1, watchdog.budget.run_message(k + 1)
                    break
        return self.rollout(status, failed_step, reason)

    def step(self, k: int, q, qd, speed: float, watchdog: Watchdog):
        """Step ``k``: build, (maybe) solve, act, integrate ``(q, qd)`` in place. Returns the largest
        joint speed after it (rad/s), or ``(status, step, reason)`` when the rollout stops."""
        rec, scheduler = self.recorder, self.scheduler
        t = k * self.period
        qp, cs = self.build(k, t, q, qd)
        handed = qp if self.structured or qp is None else qp.without_structure()
        setup_error = self.setup(handed, watchdog) if k == 0 else None
        rec.state(k, t, cs, q, qd)
        diverged = divergence(cs, speed, *self.thresholds, t)
        if diverged is not None:
            return DIVERGED, k, diverged
        if setup_error is not None:
            return FAILED, k, setup_error
        if scheduler is None or scheduler.wants_solve(k, cs.worst_error, cs.translated):
            answer = self.solve(k, qp, handed, q, qd, watchdog)
            if isinstance(answer, tuple):
                return answer
            x = answer
        if scheduler is not None:
            x = scheduler.command(k)  # the newest answer that has arrived, else the last one
            if self.checks.limited:  # the state and the applied command, recorded for the verdict
                self.checks.applied(k, q, qd, x, qp)
        rec.qdd[k] = x
        if self.acceleration_noise is not None:
            x = x + self.acceleration_noise.model.sample(t, k, len(x))
        speed = _guarded_plant_step(self.plant, watchdog, k, t, q, qd, x)
        return (FAILED, k, speed) if isinstance(speed, str) else speed  # (a str: why the plant step failed)

    def build(self, k: int, t: float, q, qd):
        """Step ``k``'s QP (None where event triggering skips the step: no QP is built) from the
        (measured) state, at the build point the scheduler gives (``compensate = "predict"``: the
        time and predicted state its answer acts at), and the true consensus state for the
        records; the build's wall and CPU times recorded (the trigger's own kinematics apart, in
        ``record_cpu_ns``)."""
        builder, noise, scheduler, rec = self.builder, self.measurement_noise, self.scheduler, self.recorder
        clock, cpu_clock = time.perf_counter_ns, time.thread_time_ns
        cpu_start = cpu_clock()  # (read before the wall span opens: qpbench.backends.base.guarded_solve)
        start = clock()
        tb, qb, qdb, kb = (t, q, qd, k) if scheduler is None else scheduler.build_point(k, q, qd)
        qp = cs = None
        solves = True
        if self.lazy:  # (event triggering: the records' kinematics and the trigger first, counted apart)
            cs = builder.consensus_state(t, q, qd)
            solves = scheduler.would_solve(k, cs.worst_error, cs.translated)
            now = cpu_clock()
            rec.record_cpu_ns[k], cpu_start = now - cpu_start, now
            start = clock()
        if not solves:
            pass  # (no QP: the step keeps the last command)
        elif noise is None:
            qp, built = builder.build(tb, qb, qdb, kb, structured=self.build_structured)
            cs = built if cs is None else cs
        else:
            N = builder.N
            n = noise.model.sample(t, k, 2 * N)
            qp, _ = builder.build(tb, qb + n[:N], qdb + n[N:], kb, structured=self.build_structured)
        rec.build_time_ns[k], rec.build_cpu_ns[k] = clock() - start, cpu_clock() - cpu_start
        if (noise is not None or kb != k) and not self.lazy:
            cs = builder.consensus_state(t, q, qd)  # the true state, for the records
        return qp, cs

    def setup(self, handed: QPSnapshot, watchdog: Watchdog) -> str | None:
        """The backend's setup on the first QP (timed), and why it failed, or None."""
        start = time.perf_counter_ns()
        error = guarded_setup(self.backend, Dimensions.of(handed, self.inst.period), handed, watchdog)
        self.setup_time = time.perf_counter_ns() - start
        return error

    def solve(self, k: int, qp, handed, q, qd, watchdog: Watchdog):
        """Solve step ``k`` under the guard, record it, check it (ideal loop) and hand it to the
        scheduler. Returns the answer ``x`` (rad/s^2), or ``(status, step, reason)`` to stop."""
        rec, scheduler = self.recorder, self.scheduler
        if self.on_qp is not None:
            self.on_qp(qp)
        solution, residual = self.guard.solve(self.backend, handed, qp, watchdog)
        rec.solve_time_ns[k] = solution.solve_time_ns
        rec.convert_time_ns[k] = solution.convert_time_ns
        rec.convert_cpu_ns[k], rec.solve_cpu_ns[k] = solution.convert_cpu_ns, solution.solve_cpu_ns
        if solution.iterations is not None:
            rec.iterations[k] = solution.iterations
        if not (solution.ok or self.budgeted and solution.has_iterate):
            return solution.status, k, solution.reason
        x = solution.x
        if self.checks.limited:
            rec.task_residual[k] = task_residual(qp, x)
            if scheduler is None:  # the answer acts at once: checked before it acts
                why = self.checks.answer(k, q, qd, x, qp)
                if why is not None:
                    return FAILED, k, why
        if residual is not None:
            rec.kkt_residual[k], rec.kkt_residual_mean[k] = residual
        elif solution.y_eq is not None and qp.A is not None:
            rec.kkt_residual[k], rec.kkt_residual_mean[k] = kkt_residual(qp, x, solution.y_eq)
        if scheduler is not None:
            build, build_cpu = (rec.build_time_ns[k], rec.build_cpu_ns[k]) if self.count_build else (0, 0)
            latency = solution.convert_time_ns + solution.solve_time_ns + build
            cpu = solution.convert_cpu_ns + solution.solve_cpu_ns + build_cpu
            duals = (solution.y_ineq, solution.y_box)
            scheduler.submit(k, x, latency, solution.status == ITERATION_LIMIT, cpu_ns=cpu, duals=duals)
        return x

    def rollout(self, status: str, failed_step: int | None, reason: str) -> Rollout:
        """The :class:`Rollout` of the recorded steps."""
        problem, backend, builder, noise, plant = self.problem, self.backend, self.builder, self.noise, self.plant
        recorded = self.recorder.recorded
        trimmed = self.recorder.finish(np.array([arm.h for arm in self.inst.arms]))
        plant_records = plant.records(recorded)
        return Rollout(
            solver=backend.label,
            problem=problem.name,
            problem_hash=problem.hash,
            status=status,
            steps_planned=self.K,
            joints_per_arm=list(builder.sizes),
            q_desired=builder.q_desired.copy(),
            setup_time_ns=self.setup_time,
            failed_step=failed_step,
            reason=reason,
            noise={} if noise is None else noise.spec(),
            plant=plant.spec(),
            torque=plant_records.get("torque"),
            saturated=plant_records.get("saturated"),
            realtime=None if self.scheduler is None else self.scheduler.trimmed(recorded),
            **trimmed,
        )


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
    check_steps("rollout", steps)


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
