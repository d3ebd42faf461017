"""The bench of the native backends against their solvers' own APIs (``qpbench bench``, section 9).

Each native backend (``osqp``, ``clarabel``, ``proxsuite``, ``daqp``, ``piqp``, ``qpalm``) is timed,
its ``prepare`` and ``solve`` together, against a loop written here directly on the solver's own
API as its authors recommend for a sequence of QPs: set up once on the first QP, then each step
the new data gathered from the snapshot's arrays through index arrays computed once (the union of
the sequence's nonzero patterns, which such a loop would know), the solver's update call, and the
solve, warm-started where the solver can. The raw loop converts every step's data into the arrays
the solver's call takes before its timer starts (:func:`_timed`), so its time is the solver's
update and solve alone: the stricter floor, against which the native backend's conversion counts.
For each kind of step the floor is the solver's fastest API: for DAQP on an equality-only step
both ``Model.update`` and the one-shot ``daqp.solve`` are timed (every row is active there, so
there is no working set to keep) and the faster is the floor (``raw_api`` names it). (QPALM's own
``Settings.warm_start`` does not carry the last solve's iterate to the next one in qpalm 1.3: the
same iterations as a cold start on the bounded window, so both loops call ``Solver.warm_start``.)
The third contender is the qpsolvers wrapper of the same solver (the backend ``qpsolvers:<solver>``:
conversion and ``solve_problem``'s call per step). Each raw loop ends with the primal solution in
hand (what a control loop applies); the backends return the duals as well. All three take the
``high-accuracy`` settings of the native backend, round-robin on the same snapshots
(:func:`qpbench.apps.bench.timing.round_robin`), on three sequences of the 8-arm pentagram:
equality-only (scheme (10)), with joint bounds (pentagram-limited from step 1700, where the
elbows reach their limit) and with torque rows ``G x <= h`` as well (pentagram-torque from step
2840). ``ratio = native / raw`` (target at most 1.1: the wrapper adds at most 10 %),
``qpsolvers_ratio = qpsolvers / raw``; ``native_overhead_us`` (native minus raw medians) and
``native_prepare_median_us`` (the native's ``prepare``: the step's data gathered into the
solver's arrays, which the raw loop does before its timer) give each row's cause: the rest of
the overhead is the wrapper's update call and its reading of the result into a
:class:`~qpbench.backends.base.Solution` (the primal and the duals as arrays of their own).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import clarabel
import daqp
import numpy as np
import osqp
import piqp
import proxsuite
import qpalm
import scipy.sparse as sp

from qpbench.apps.bench.bounded import window
from qpbench.apps.bench.timing import round_robin
from qpbench.backends import Backend, Dimensions, create_backend
from qpbench.core.qp import QPSnapshot
from qpbench.engine.solver_config import load_solver_config

#: name of the sequence -> (problem, first step)
SEQUENCES = {"equality": ("pentagram", 0), "bounded": ("pentagram-limited", 1700), "torque": ("pentagram-torque", 2840)}
#: native backend -> the qpsolvers name of its solver
SOLVERS = {
    "osqp": "osqp",
    "clarabel": "clarabel",
    "proxsuite": "proxqp",
    "daqp": "daqp",
    "piqp": "piqp",
    "qpalm": "qpalm",
}
TARGET = 1.1


class _Stack:
    """The dense stack ``[A; G; I]`` of a dense sequence in one row-major buffer, and the flat
    positions of the union of the sequence's nonzeros in it, in CSC order (computed once)."""

    def __init__(self, qps: list[QPSnapshot], bounds: bool = True) -> None:
        qp = qps[0]
        self.n, self.n_eq, self.n_ineq = qp.n, qp.n_eq, qp.n_ineq
        self.box = bounds and (qp.lb is not None or qp.ub is not None)
        self.buffer = np.zeros((self.n_eq + self.n_ineq + (self.n if self.box else 0), self.n))
        if self.box:
            self.buffer[self.n_eq + self.n_ineq :] = np.eye(self.n)
        mask = self.buffer != 0
        for q in qps:
            mask |= self.fill(q) != 0
        mask[: self.n_eq + self.n_ineq] |= _structural(qp)
        self.pattern = sp.csc_matrix(mask.astype(float))
        self.pattern.sort_indices()
        cols = np.repeat(np.arange(self.n), np.diff(self.pattern.indptr))
        self.flat = self.pattern.indices.astype(np.intp) * self.n + cols
        self.fill(qp)

    def fill(self, qp: QPSnapshot) -> np.ndarray:
        if self.n_eq:
            self.buffer[: self.n_eq] = qp.A
        if self.n_ineq:
            self.buffer[self.n_eq : self.n_eq + self.n_ineq] = qp.G
        return self.buffer

    def values(self, qp: QPSnapshot) -> np.ndarray:
        return self.fill(qp).reshape(-1).take(self.flat)

    def matrix(self, qp: QPSnapshot) -> sp.csc_matrix:
        return sp.csc_matrix((self.values(qp), self.pattern.indices, self.pattern.indptr), shape=self.pattern.shape)


def _structural(qp: QPSnapshot) -> np.ndarray:
    """The dense mask of the scheme's structural pattern of ``[A; G]`` (the equality pattern and
    the torque rows' per-arm blocks, :class:`qpbench.core.structure.SchemeStructure`): the pattern
    the native backends keep, so that both loops factorise the same matrices."""
    st = qp.structure
    parts = []
    if qp.A is not None:
        parts.append(st.pattern().toarray() != 0)
    if qp.G is not None:
        parts.append(st.row_pattern().toarray() != 0)
    return np.vstack(parts) if parts else np.zeros((0, qp.n), dtype=bool)


def _bounds(qp: QPSnapshot, infinity: float):
    """``(l, u)`` of ``[A; G; I]``: ``[b; -inf; lb]``, ``[b; h; ub]`` (infinities clipped)."""
    lower, upper = [], []
    if qp.A is not None:
        lower.append(qp.b)
        upper.append(qp.b)
    if qp.G is not None:
        lower.append(np.full(qp.n_ineq, -infinity))
        upper.append(qp.h)
    if qp.lb is not None or qp.ub is not None:
        lower.append(np.clip(qp.lb, -infinity, infinity))
        upper.append(np.clip(qp.ub, -infinity, infinity))
    return np.concatenate(lower), np.concatenate(upper)


def _timed(
    step: Callable[..., np.ndarray], qps: list[QPSnapshot], convert: Callable[[QPSnapshot], tuple]
) -> Callable[[int], int]:
    """``f(k)``: the time of ``step(*inputs[k])`` (ns), ``inputs[k] = convert(qps[k])`` made for
    every step beforehand (the conversion is outside the timer); the primal it returned is kept
    as ``f.solutions[k]``."""
    inputs = [convert(qp) for qp in qps]

    def timed(k: int) -> int:
        args = inputs[k]
        start = time.perf_counter_ns()
        x = step(*args)
        elapsed = time.perf_counter_ns() - start
        timed.solutions[k] = np.array(x)  # (a copy: some solvers return a view of their workspace)
        return elapsed

    timed.solutions = {}
    return timed


def raw_osqp(qps: list[QPSnapshot], settings: dict[str, Any]) -> Callable[[int], int]:
    """OSQP: ``setup`` once, then ``update(q, l, u, Ax)`` and ``solve`` (warm starting on)."""
    qp = qps[0]
    stack = _Stack(qps)
    solver = osqp.OSQP()
    options = {"verbose": False, **{k: v for k, v in settings.items() if k != "warm_start"}}
    lower, upper = _bounds(qp, np.inf)
    P = sp.triu(sp.csc_matrix(qp.P), format="csc")
    solver.setup(P=P, q=qp.q, A=stack.matrix(qp), l=lower, u=upper, **options)

    def convert(qp: QPSnapshot) -> tuple:
        return (qp.step, qp.q, *_bounds(qp, np.inf), stack.values(qp))

    def step(k: int, q: np.ndarray, lower: np.ndarray, upper: np.ndarray, Ax: np.ndarray) -> np.ndarray:
        solver.update(q=q, l=lower, u=upper, Ax=Ax)
        result = solver.solve(raise_error=False)
        if result.info.status_val != osqp.SolverStatus.OSQP_SOLVED:
            raise RuntimeError(f"raw OSQP failed at step {k}")
        return result.x

    return _timed(step, qps, convert)


def raw_clarabel(qps: list[QPSnapshot], settings: dict[str, Any]) -> Callable[[int], int]:
    """Clarabel: ``DefaultSolver`` once (presolve off, structural zeros kept: what ``update``
    needs), then ``update(q, A, b)`` and ``solve`` (no warm start: interior point)."""
    qp = qps[0]
    stack = _Stack(qps, bounds=False)
    n_eq, n_ineq = qp.n_eq, qp.n_ineq
    upper = np.flatnonzero(np.isfinite(qp.ub)) if qp.ub is not None else np.zeros(0, dtype=int)
    lower = np.flatnonzero(np.isfinite(qp.lb)) if qp.lb is not None else np.zeros(0, dtype=int)
    eye = np.eye(qp.n)
    box = np.vstack([eye[upper], -eye[lower]])
    rows = n_eq + n_ineq

    full = np.zeros((rows + box.shape[0], qp.n))
    full[rows:] = box
    mask = full != 0
    for q in qps:
        mask[:rows] |= stack.fill(q) != 0
    mask[:rows] |= _structural(qp)
    pattern = sp.csc_matrix(mask.astype(float))
    pattern.sort_indices()
    cols = np.repeat(np.arange(qp.n), np.diff(pattern.indptr))
    flat = pattern.indices.astype(np.intp) * qp.n + cols

    def values(qp: QPSnapshot) -> np.ndarray:
        full[:rows] = stack.fill(qp)
        return full.reshape(-1).take(flat)

    def rhs(qp: QPSnapshot) -> np.ndarray:
        parts = [v for v in (qp.b, qp.h) if v is not None]
        return np.concatenate([*parts, qp.ub[upper] if upper.size else [], -qp.lb[lower] if lower.size else []])

    cones = ([clarabel.ZeroConeT(n_eq)] if n_eq else []) + [clarabel.NonnegativeConeT(rows - n_eq + box.shape[0])]
    options = clarabel.DefaultSettings()
    forced = {"verbose": False, "max_threads": 1, "presolve_enable": False, "input_sparse_dropzeros": False}
    for key, value in {**settings, **forced}.items():
        setattr(options, key, value)
    A0 = sp.csc_matrix((values(qp), pattern.indices, pattern.indptr), shape=pattern.shape)
    solver = clarabel.DefaultSolver(sp.triu(sp.csc_matrix(qp.P), format="csc"), qp.q, A0, rhs(qp), cones, options)

    def convert(qp: QPSnapshot) -> tuple:
        return qp.step, qp.q, values(qp), rhs(qp)

    def step(k: int, q: np.ndarray, Ax: np.ndarray, b: np.ndarray) -> np.ndarray:
        solver.update(q=q, A=Ax, b=b)
        solution = solver.solve()
        if str(solution.status).split(".")[-1] != "Solved":
            raise RuntimeError(f"raw Clarabel failed at step {k}")
        return solution.x

    return _timed(step, qps, convert)


def raw_proxsuite(qps: list[QPSnapshot], settings: dict[str, Any]) -> Callable[[int], int]:
    """ProxQP dense: ``QP.init`` once, then ``QP.update(g, A, b, C, l, u)`` and ``QP.solve``, warm
    started from the previous result (``WARM_START_WITH_PREVIOUS_RESULT``)."""
    qp = qps[0]
    proxqp = proxsuite.proxqp
    box = qp.lb is not None or qp.ub is not None
    n_in = qp.n_ineq + (qp.n if box else 0)
    C = np.zeros((n_in, qp.n))
    if box:
        C[qp.n_ineq :] = np.eye(qp.n)

    def rows(qp: QPSnapshot):
        if not n_in:
            return None, None, None
        lower, upper = [], []
        if qp.n_ineq:
            C[: qp.n_ineq] = qp.G
            lower.append(np.full(qp.n_ineq, -1e20))
            upper.append(qp.h)
        if box:
            lower.append(np.maximum(qp.lb, -1e20))
            upper.append(np.minimum(qp.ub, 1e20))
        return C, np.concatenate(lower), np.concatenate(upper)

    solver = proxqp.dense.QP(qp.n, qp.n_eq, n_in)
    for key, value in settings.items():
        if key != "warm_start":
            setattr(solver.settings, key, value)
    solver.settings.initial_guess = proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
    solver.init(np.asarray(qp.P), qp.q, qp.A, qp.b, *rows(qp))

    def convert(qp: QPSnapshot) -> tuple:
        C, lower, upper = rows(qp)
        return qp.step, qp.q, np.asarray(qp.A), qp.b, None if C is None else C.copy(), lower, upper

    def step(k: int, g, A, b, C, lower, upper) -> np.ndarray:
        solver.update(g=g, A=A, b=b, C=C, l=lower, u=upper)
        solver.solve()
        if solver.results.info.status != proxqp.QPSolverOutput.PROXQP_SOLVED:
            raise RuntimeError(f"raw ProxQP failed at step {k}")
        return solver.results.x

    return _timed(step, qps, convert)


def raw_daqp(qps: list[QPSnapshot], settings: dict[str, Any], one_shot: bool = False) -> Callable[[int], int]:
    """DAQP: ``daqp.Model.setup`` once (bounds first, equalities with sense 5), then each step's
    data in writable buffers of its own, ``Model.update`` without ``sense`` (the previous working
    set: the warm start) and ``Model.solve``; with ``one_shot`` (equality-only steps) the one-shot
    ``daqp.solve(H, f, A, b, b, sense)`` on the same data instead."""
    qp = qps[0]
    n, n_eq, n_ineq = qp.n, qp.n_eq, qp.n_ineq
    box = n if (qp.lb is not None or qp.ub is not None) else 0
    H, f, A = np.array(qp.P), np.array(qp.q), np.zeros((n_eq + n_ineq, n))
    upper, lower = np.empty(box + n_eq + n_ineq), np.full(box + n_eq + n_ineq, -1e30)
    sense = np.zeros(box + n_eq + n_ineq, dtype=np.int32)
    sense[box : box + n_eq] = 5

    def fill(qp: QPSnapshot) -> None:
        f[:] = qp.q
        A[:n_eq] = qp.A
        upper[box : box + n_eq] = lower[box : box + n_eq] = qp.b
        if n_ineq:
            A[n_eq:] = qp.G
            upper[box + n_eq :] = qp.h
        if box:
            upper[:box] = np.minimum(qp.ub, 1e30)
            lower[:box] = np.maximum(qp.lb, -1e30)

    def convert(qp: QPSnapshot) -> tuple:
        fill(qp)
        return qp.step, f.copy(), A.copy(), upper.copy(), lower.copy()

    options = {k: v for k, v in settings.items() if k != "warm_start"}
    if one_shot:
        if n_ineq or box:
            raise ValueError("raw_daqp: the one-shot loop is for equality-only steps")

        def solve(k: int, f: np.ndarray, A: np.ndarray, upper: np.ndarray, lower: np.ndarray) -> np.ndarray:
            x, _, flag, _ = daqp.solve(H, f, A, upper, lower, sense, **options)
            if flag <= 0:
                raise RuntimeError(f"raw DAQP failed at step {k}")
            return x

        return _timed(solve, qps, convert)
    fill(qp)
    model = daqp.Model()
    model.settings = options
    model.setup(H, f.copy(), A.copy(), upper.copy(), lower.copy(), sense)

    def step(k: int, f: np.ndarray, A: np.ndarray, upper: np.ndarray, lower: np.ndarray) -> np.ndarray:
        model.update(f=f, A=A, bupper=upper, blower=lower)
        x, _, flag, _ = model.solve()
        if flag <= 0:
            raise RuntimeError(f"raw DAQP failed at step {k}")
        return x

    return _timed(step, qps, convert)


def raw_piqp(qps: list[QPSnapshot], settings: dict[str, Any]) -> Callable[[int], int]:
    """PIQP dense: ``DenseSolver.setup`` once, then ``update(c, A, b, G, h_u, x_l, x_u)`` with
    column-major copies of ``A`` and ``G``, and ``solve`` (no warm start: interior point)."""
    qp = qps[0]
    solver = piqp.DenseSolver()
    solver.settings.verbose, solver.settings.num_threads = False, 1
    for key, value in settings.items():
        if key != "format":
            setattr(solver.settings, key, value)
    fortran = np.asfortranarray
    G0 = None if qp.G is None else fortran(qp.G)
    h_l = None if qp.G is None else np.full(qp.n_ineq, -np.inf)
    solver.setup(fortran(qp.P), qp.q, fortran(qp.A), qp.b, G0, h_l, qp.h, qp.lb, qp.ub)

    def convert(qp: QPSnapshot) -> tuple:
        G = None if qp.G is None else fortran(qp.G)
        return qp.step, qp.q, fortran(qp.A), qp.b, G, qp.h, qp.lb, qp.ub

    def step(k: int, c, A, b, G, h, lb, ub) -> np.ndarray:
        solver.update(c=c, A=A, b=b, G=G, h_u=h, x_l=lb, x_u=ub)
        if solver.solve() != piqp.PIQP_SOLVED:
            raise RuntimeError(f"raw PIQP failed at step {k}")
        return solver.result.x

    return _timed(step, qps, convert)


def raw_qpalm(qps: list[QPSnapshot], settings: dict[str, Any]) -> Callable[[int], int]:
    """QPALM: ``qpalm.Solver`` once (``Q = triu(P)``, ``A = [A; G; I]``), then ``update_q``,
    ``update_bounds``, ``update_Q_A`` with the new values, ``warm_start`` from the previous
    primal and dual (with the native backend's ``warm_start``), and ``solve``."""
    qp = qps[0]
    stack = _Stack(qps)
    Q = sp.triu(sp.csc_matrix(qp.P), format="csc")
    Qx = Q.data.copy()
    data = qpalm.Data(qp.n, stack.buffer.shape[0])
    data.Q, data.q, data.A = Q, qp.q, stack.matrix(qp)
    data.bmin, data.bmax = _bounds(qp, 1e20)
    options = qpalm.Settings()
    options.verbose = 0
    for key, value in settings.items():
        if key != "warm_start":
            setattr(options, key, value)
    solver = qpalm.Solver(data, options)
    warm = bool(settings.get("warm_start", True))
    previous: list = []

    def convert(qp: QPSnapshot) -> tuple:
        return qp.step, qp.q, *_bounds(qp, 1e20), stack.values(qp)

    def step(k: int, q: np.ndarray, lower: np.ndarray, upper: np.ndarray, Ax: np.ndarray) -> np.ndarray:
        solver.update_q(q)
        solver.update_bounds(lower, upper)
        solver.update_Q_A(Qx, Ax)
        if previous:
            solver.warm_start(*previous)
        solver.solve(asynchronous=False)
        if solver.info.status_val != qpalm.Info.SOLVED:
            raise RuntimeError(f"raw QPALM failed at step {k}")
        x = np.array(solver.solution.x)
        if warm:
            previous[:] = [x, np.array(solver.solution.y)]
        return x

    return _timed(step, qps, convert)


RAW = {
    "osqp": raw_osqp,
    "clarabel": raw_clarabel,
    "proxsuite": raw_proxsuite,
    "daqp": raw_daqp,
    "piqp": raw_piqp,
    "qpalm": raw_qpalm,
}


def raw_variants(name: str, qps: list[QPSnapshot], settings: dict[str, Any]) -> dict[str, Callable[[int], int]]:
    """The raw loops of solver ``name`` on ``qps``, one per API of the solver that suits the
    sequence's kind of step (the section's floor is the fastest): DAQP's model and, on
    equality-only steps, its one-shot ``daqp.solve``; one loop for the others."""
    qp = qps[0]
    loops = {"raw": RAW[name](qps, settings)}
    if name == "daqp" and qp.G is None and qp.lb is None and qp.ub is None:
        loops["raw-one-shot"] = raw_daqp(qps, settings, one_shot=True)
    return loops


def backend_step(backend: Backend, qps: list[QPSnapshot], period: float) -> Callable[[int], int]:
    """``f(k)``: the time of ``backend.prepare`` and ``backend.solve`` on snapshot ``k`` (ns),
    the backend set up on the first snapshot beforehand (as the harness does); the time of the
    ``prepare`` alone (the conversion, which the raw loop does before its timer) is kept as
    ``f.prepare_ns[k]``."""
    backend.setup(Dimensions.of(qps[0], period), qps[0])
    uses_structure = backend.capabilities.structure
    plain = qps if uses_structure else [qp.without_structure() for qp in qps]

    def timed(k: int) -> int:
        qp = plain[k]
        start = time.perf_counter_ns()
        prepared = backend.prepare(qp)
        converted = time.perf_counter_ns()
        sol = backend.solve(qp) if prepared is None else backend.solve(qp, prepared)
        elapsed = time.perf_counter_ns() - start
        if not sol.ok:
            raise RuntimeError(f"{backend.name} failed at step {qp.step}: {sol.reason}")
        timed.solutions[k] = sol.x
        timed.prepare_ns[k] = converted - start
        return elapsed

    timed.solutions, timed.prepare_ns = {}, {}
    return timed


def raw_api_ratios(
    steps: int = 1000,
    warmup: int = 100,
    solvers: tuple[str, ...] = tuple(SOLVERS),
    sequences: tuple[str, ...] = tuple(SEQUENCES),
) -> list[dict[str, Any]]:
    """The section's rows: per sequence and solver, the medians (us) of the native backend, the
    raw API loop and the qpsolvers wrapper, and their ratios to the raw loop; ``raw_agreement``
    is the largest difference between the raw loop's primal and the native backend's over the
    sequence, relative to ``max(1, |x|)`` (the two solve the same QPs to the same tolerances)."""
    unknown = sorted(set(solvers) - set(SOLVERS)) + sorted(set(sequences) - set(SEQUENCES))
    if unknown:
        raise ValueError(
            f"raw_api_ratios: unknown solver(s) or sequence(s) {unknown}; known: {list(SOLVERS)}, {list(SEQUENCES)}"
        )
    high = {entry.label: entry.settings for entry in load_solver_config("high-accuracy")}
    rows = []
    for sequence in sequences:
        problem, start = SEQUENCES[sequence]
        qps, period = window(problem, start, steps)
        for name in solvers:
            settings = dict(high.get(name, {}))
            raws = raw_variants(name, qps, settings)
            contenders = {
                "native": backend_step(create_backend(name, **settings), qps, period),
                **raws,
                "qpsolvers": backend_step(
                    create_backend(
                        f"qpsolvers:{SOLVERS[name]}", **{k: v for k, v in settings.items() if k not in ("warm_start",)}
                    ),
                    qps,
                    period,
                ),
            }
            timed = round_robin(contenders, qps, period, warmup)
            fastest = min(raws, key=lambda key: timed[key]["median_us"])
            raw = timed[fastest]["median_us"]
            native_x, raw_x = contenders["native"].solutions, contenders[fastest].solutions
            agreement = max(
                float(np.max(np.abs(raw_x[k] - native_x[k])) / max(1.0, np.max(np.abs(native_x[k])))) for k in native_x
            )
            rows.append(
                {
                    "sequence": sequence,
                    "problem": problem,
                    "solver": name,
                    "native_median_us": timed["native"]["median_us"],
                    "native_p95_us": timed["native"]["p95_us"],
                    "raw_median_us": raw,
                    "raw_p95_us": timed[fastest]["p95_us"],
                    "raw_api": fastest,
                    "qpsolvers_median_us": timed["qpsolvers"]["median_us"],
                    "ratio": timed["native"]["median_us"] / raw,
                    # the measured cause of a ratio above 1: the native's conversion (its prepare,
                    # which the raw loop does before its timer) and the rest of its overhead
                    "native_prepare_median_us": float(
                        np.median([ns for k, ns in contenders["native"].prepare_ns.items() if k >= warmup]) / 1e3
                    ),
                    "native_overhead_us": timed["native"]["median_us"] - raw,
                    "qpsolvers_ratio": timed["qpsolvers"]["median_us"] / raw,
                    "met": timed["native"]["median_us"] / raw <= TARGET,
                    "raw_agreement": agreement,
                }
            )
    return rows
