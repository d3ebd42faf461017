"""fb-znn and fb-ntznn (qpbench.backends.neural_fb): the perturbed Fischer-Burmeister function,
the residual bound of the smoothing, the open loop against the limits reference, the rejection
of constant noise, and closed loops on pentagram-limited that keep the limits.

Tolerances and where they come from (module docstring of qpbench.backends.neural_fb):
- a zero of F has ``lam_i (-g_i) = eps`` exactly and ``||x_e - x*||_2 <= sqrt(k eps / sigma_min(P))``;
- the discrete ZNN (Euler, first-order differences) obeys, linearised, ``e_{k+1} = (1 - gamma tau)
  e_k - D2 y*_k``, so its lag is at most ``max ||D2 x*|| / (gamma tau)`` (``D2``: the second
  difference along the sequence; the first difference at the first step, which has no feed-forward);
- a solver that meets an acceleration bound only to ``delta`` lets the joint pass its position
  limit by at most ``delta / kp`` (qpbench.model.joint_limits.PositionLimit with ``q_max + delta / kp``).
"""

from __future__ import annotations

import numpy as np
import pytest

from qpbench.analysis.inequality_reference import inequality_reference
from qpbench.backends import Dimensions, create_backend, guarded_setup, guarded_solve
from qpbench.backends.neural_fb import (
    Rows,
    StructuredRows,
    fischer_burmeister,
    fischer_burmeister_slopes,
    smoothed_zero,
)
from qpbench.core.qp import QPSnapshot
from qpbench.engine.simulate import rollout
from qpbench.engine.solver_config import load_solver_config
from qpbench.spec.problem import load_problem

TAU = 0.001
WINDOW = (1700, 1900)  # pentagram-limited: the elbows' upper bounds become active at step 1769


@pytest.fixture(scope="module")
def window():
    """Steps 1700-1899 of pentagram-limited (exact-structured closed loop) and their reference
    (Clarabel cross-checked by DAQP)."""
    problem = load_problem("pentagram-limited", [f"time.duration={WINDOW[1] * TAU}"])
    qps: list[QPSnapshot] = []
    rollout(problem, create_backend("exact-structured"), on_qp=qps.append)
    qps = qps[WINDOW[0] : WINDOW[1]]
    ref = inequality_reference(qps)
    assert ref.status.count("solved") == len(qps)
    assert ref.active_set_changes.sum() > 0 and ref.active_set_size.max() > 0
    return qps, ref


def drive(backend, qps):
    """Set up on the first QP and solve every QP in order; the primals and the residuals ||F||."""
    assert guarded_setup(backend, Dimensions.of(qps[0], TAU), qps[0]) is None
    sols = [guarded_solve(backend, qp) for qp in qps]
    assert all(s.ok for s in sols), {s.reason for s in sols}
    return np.array([s.x for s in sols]), np.array([s.extras["residual"] for s in sols]), sols


# ---------------------------------------------------------------- the function and its Jacobian


def test_zero_set_of_the_perturbed_fischer_burmeister_function():
    """phi_eps(a, b) = 0 exactly when a > 0, b > 0, a b = eps; its slopes lie in (0, 2)."""
    rng = np.random.default_rng(0)
    for eps in (1e-2, 1e-6, 1e-10):
        a = 10.0 ** rng.uniform(-6, 3, 200)
        on = fischer_burmeister(a, eps / a, eps)
        assert np.max(np.abs(on)) <= 1e-15 * np.maximum(1.0, a).max()
        # off the hyperbola (a b != eps, or a sign wrong) it is not zero
        for b in (2 * eps / a, 0.5 * eps / a, -eps / a, np.zeros_like(a)):
            assert np.all(np.abs(fischer_burmeister(a, b, eps)) > 0)
        assert np.all(fischer_burmeister(-a, -eps / a, eps) < 0)
        a, b = rng.normal(0, 10, 500), rng.normal(0, 10, 500)
        da, db = fischer_burmeister_slopes(a, b, eps)
        assert np.all((da > 0) & (da < 2) & (db > 0) & (db < 2))
        h = 1e-6
        assert np.allclose(da, (fischer_burmeister(a + h, b, eps) - fischer_burmeister(a - h, b, eps)) / (2 * h))
        assert np.allclose(db, (fischer_burmeister(a, b + h, eps) - fischer_burmeister(a, b - h, eps)) / (2 * h))


def test_jacobian_is_the_derivative_of_the_kkt_map(window):
    qps, _ = window
    rows = Rows(qps[80])
    assert rows.k == 2 * rows.n and rows.m == 24  # every joint bounded above and below; 8 arms x 3
    rng = np.random.default_rng(1)
    y = rng.normal(0, 1, rows.size)
    y[rows.n + rows.m :] = np.abs(y[rows.n + rows.m :])
    J = rows.jacobian(y, 1e-4)
    h = 1e-6
    numeric = np.column_stack(
        [(rows.residual(y + h * e, 1e-4) - rows.residual(y - h * e, 1e-4)) / (2 * h) for e in np.eye(rows.size)]
    )
    assert np.max(np.abs(J - numeric)) <= 1e-6 * np.max(np.abs(J))


# ---------------------------------------------------------------- the residual bound of the smoothing


def held(backend, qp, steps):
    """The backend on one QP held fixed for ``steps`` control periods: its last solution and its
    state (x, mu, lam)."""
    _, residuals, sols = drive(backend, [qp] * steps)
    return sols[-1], residuals, backend._states[0][: Rows(qp).size]


@pytest.mark.parametrize("eps", [1e-2, 1e-4, 1e-6])
def test_the_zeroing_dynamics_converge_to_the_smoothed_kkt_point(window, eps):
    """On one QP held fixed (the last step of the window: elbows on their bounds), fb-znn from
    zero converges to the zero of F: every multiplier positive, every bound strictly met, the
    complementarity gap lam_i (-g_i) = eps, and x within sqrt(k eps) (P = I) of the exact
    solution."""
    qps, ref = window
    qp = qps[-1]
    assert ref.active_set_size[-1] > 0
    assert np.array_equal(qp.P, np.eye(qp.n))  # sigma_min(P) = 1
    sol, residuals, y = held(create_backend("fb-znn", epsilon=eps), qp, 150)
    rows = Rows(qp)
    assert residuals[-1] <= 1e-10 * residuals[0]
    lam, slack = y[rows.n + rows.m :], rows.slack(y[: rows.n])
    assert np.all(lam > 0) and np.all(slack > 0)
    assert np.max(np.abs(lam * slack - eps)) <= 1e-6 * eps
    distance = np.linalg.norm(sol.x - ref.x[-1])
    assert distance <= np.sqrt(rows.k * eps)
    # the same point as Newton's method on F gives directly
    assert np.allclose(y, smoothed_zero(qp, eps), rtol=0, atol=1e-9 * np.max(np.abs(y)))


def test_smoothing_error_shrinks_with_eps(window):
    """Measured: the distance of the smoothed zero to the exact solution goes to zero with eps
    (the bound sqrt(k eps) is a worst case; where complementarity is strict it is O(eps))."""
    qps, ref = window
    qp = qps[-1]
    distances = [np.linalg.norm(smoothed_zero(qp, eps)[: qp.n] - ref.x[-1]) for eps in (1e-2, 1e-4, 1e-6, 1e-8)]
    bounds = [np.sqrt(2 * qp.n * eps) for eps in (1e-2, 1e-4, 1e-6, 1e-8)]
    assert all(d <= b for d, b in zip(distances, bounds))
    assert all(later < earlier / 10 for earlier, later in zip(distances, distances[1:]))  # at least sqrt(eps)


# ---------------------------------------------------------------- open loop on the real sequence


def lag_bound(x_ref: np.ndarray, gamma: float) -> float:
    """``max(||D x*_0||, max_k ||D2 x*_k||) / (gamma tau)``: the linearised lag of the discrete ZNN."""
    first = np.abs(x_ref[1] - x_ref[0]).max()
    second = np.abs(x_ref[2:] - 2 * x_ref[1:-1] + x_ref[:-2]).max()
    return max(first, second) / (gamma * TAU)


@pytest.mark.parametrize("name", ["fb-znn", "fb-ntznn"])
def test_open_loop_error_within_the_bound_from_eps_and_the_step(window, name):
    """From the exact first step, over the window where the elbows' bounds become active, the error
    against the limits reference stays below sqrt(k eps) + max ||D2 x*|| / (gamma tau)."""
    qps, ref = window
    backend = create_backend(name, initial="exact")
    eps, gamma = backend.settings["epsilon"], backend.settings["gamma"]
    X, _, _ = drive(backend, qps)
    error = np.abs(X - ref.x).max(axis=1)
    bound = np.sqrt(Rows(qps[0]).k * eps) + lag_bound(ref.x, gamma)
    assert error.max() <= bound, (error.max(), bound)
    assert np.median(error) <= 1e-3  # away from the switch, the lag of a smooth path (measured 3e-4 and 4e-5)


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_lag_follows_the_linearised_recursion_when_the_smoothing_resolves_the_switch(window):
    """With eps = 1e-2 the smoothed path bends over several steps at the switch, and the lag of
    fb-znn behind the smoothed zeros y_e follows e_{k+1} = (1 - gamma tau) e_k - D2 y_e,k."""
    qps, _ = window
    eps, gamma = 1e-2, 200.0
    path, y = [], None
    for qp in qps:
        y = smoothed_zero(qp, eps, y)
        path.append(y[: qp.n])
    path = np.array(path)
    X, _, _ = drive(create_backend("fb-znn", epsilon=eps, gamma=gamma, initial="exact"), qps)
    predicted = np.zeros_like(path)
    predicted[1] = np.abs(path[1] - path[0])
    for k in range(2, len(path)):
        predicted[k] = (1 - gamma * TAU) * predicted[k - 1] + np.abs(path[k] - 2 * path[k - 1] + path[k - 2])
    lag = np.abs(X - path).max(axis=1)
    assert np.max(lag - predicted.max(axis=1)) <= 0.1 * predicted.max()


# ---------------------------------------------------------------- constant noise


def test_constant_noise_on_a_held_qp_leaves_p_over_gamma_or_nothing(window):
    """Discrete Euler, constant noise p in error space: fb-znn's residual settles at F = p / gamma
    in every component (||F|| = p sqrt(size) / gamma); fb-ntznn's goes to zero (I -> p / lambda)."""
    qp = window[0][-1]
    size = Rows(qp).size
    for p, gamma in ((1.0, 500.0), (2.0, 500.0), (1.0, 250.0)):
        noise = {"kind": "constant", "amplitude": p}
        _, residuals, _ = held(create_backend("fb-znn", gamma=gamma, noise=noise), qp, 300)
        assert residuals[-1] == pytest.approx(p * np.sqrt(size) / gamma, rel=1e-6)
        _, residuals, _ = held(create_backend("fb-ntznn", gamma=gamma, noise=noise), qp, 300)
        assert residuals[-1] <= 1e-9 * p


def test_constant_noise_along_the_sequence(window):
    """On the moving sequence: fb-znn's steady error grows as p / gamma (measured 0.19 at p = 1,
    gamma = 500), fb-ntznn's stays at its noise-free level."""
    qps, ref = window
    late = slice(-100, None)

    def late_error(name, **settings):
        X, _, _ = drive(create_backend(name, initial="exact", **settings), qps)
        return np.abs(X - ref.x).max(axis=1)[late].mean()

    def noise(p):
        return {"kind": "constant", "amplitude": p}

    clean = late_error("fb-znn")
    induced = {(p, g): late_error("fb-znn", gamma=g, noise=noise(p)) - clean for p, g in ((1.0, 500.0), (2.0, 500.0))}
    induced[(1.0, 250.0)] = late_error("fb-znn", gamma=250.0, noise=noise(1.0)) - late_error("fb-znn", gamma=250.0)
    assert induced[(1.0, 500.0)] > 100 * clean
    assert induced[(2.0, 500.0)] / induced[(1.0, 500.0)] == pytest.approx(2.0, rel=0.05)
    assert induced[(1.0, 250.0)] / induced[(1.0, 500.0)] == pytest.approx(2.0, rel=0.05)
    tolerant_clean = late_error("fb-ntznn")
    tolerant_noisy = late_error("fb-ntznn", noise=noise(2.0))
    assert abs(tolerant_noisy - tolerant_clean) <= 1e-3 * tolerant_clean + 1e-12
    assert tolerant_noisy < 1e-3 * induced[(2.0, 500.0)]


# ---------------------------------------------------------------- closed loop


VIOLATION_MAX = 0.02  # rad/s^2: the largest bound violation allowed (measured 0.0069 on the open loop)


def closed_loop_checks(problem, run, qps):
    limits = problem.resolved["limits"]
    kp = limits["position_stiffness"]
    delta = max(max(np.max(x - qp.ub), np.max(qp.lb - x), 0.0) for x, qp in zip(run.qdd, qps))
    assert delta <= VIOLATION_MAX, delta
    elbow = run.q[:, 2::6]
    assert elbow.max() <= 2.0 + delta / kp + 1e-12  # PositionLimit with q_max + delta / kp
    assert np.abs(run.qd).max() <= np.pi + delta * TAU + 1e-12  # VelocityLimit, kv = 1 / tau
    assert np.abs(run.qdd).max() <= 15.0 + delta + 1e-12
    assert run.tracking_error[run.t >= 2.0].max() < 1e-4
    return delta, elbow.max()


@pytest.mark.parametrize("name", ["fb-znn", "fb-ntznn"])
def test_closed_loop_on_pentagram_limited_keeps_the_limits(name):
    """2.5 s closed loop from zero (the elbows reach their bounds at 1.77 s): every acceleration
    within its bounds to VIOLATION_MAX, so every joint within its limits to VIOLATION_MAX / kp."""
    problem = load_problem("pentagram-limited", ["time.duration=2.5"])
    qps: list[QPSnapshot] = []
    run = rollout(problem, create_backend(name), on_qp=qps.append)
    assert run.completed, (run.status, run.reason)
    closed_loop_checks(problem, run, qps)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["fb-znn", "fb-ntznn"])
def test_whole_closed_loop_on_pentagram_limited_keeps_the_limits(name):
    problem = load_problem("pentagram-limited")
    qps: list[QPSnapshot] = []
    run = rollout(problem, create_backend(name), on_qp=qps.append)
    assert run.completed, (run.status, run.reason)
    _, elbow = closed_loop_checks(problem, run, qps)
    assert elbow > 2.0 - 1e-3  # it reaches the limit


# ---------------------------------------------------------------- the compiled step

#: How far the compiled step (the structured elimination of J) may be from the dense LU of J,
#: relative to the largest value of the quantity along the sequence. Both solve the same linear
#: system J y_dot = rhs by backward-stable eliminations (LU with partial pivoting against the
#: Schur complement through (L + V)^-1 and the m x m blocks J_i H_i^-1 J_i'); J's conditioning
#: (D_a ~ 1e-8 on an inactive bound, so H ~ 1e8 there) turns their different rounding into
#: differences up to 1.3e-12 measured (pentagram-limited, four-instant), 1.7e-14 on pentagram,
#: and the dynamics contract them (1 - gamma tau = 0.5 per step): the bound leaves ~100x.
COMPILED_TOLERANCE = 1e-10
#: The complementarity gap max |lam_i (-g_i) - eps| is a difference of products whose rounding is
#: absolute (that of lam_i (-g_i) with lam_i carrying the 1e-12 relative difference above, against
#: slacks up to ~30 rad/s^2), not relative to the gap: measured up to 1.7e-12 = 1.7e-8 eps; bound
#: 1e-6 eps (at the default eps).
GAP_TOLERANCE = 1e-6
EPS = 1e-4  # the default epsilon of fb-znn and fb-ntznn


@pytest.fixture(scope="module")
def pentagram_sequence():
    """Steps 0-299 of the pentagram (exact-structured closed loop): no bounds."""
    problem = load_problem("pentagram", ["time.duration=0.3"])
    qps: list[QPSnapshot] = []
    rollout(problem, create_backend("exact-structured"), on_qp=qps.append)
    return qps[:300]


def both_paths(name: str, qps: list[QPSnapshot], **settings):
    """The solutions of the compiled step (the default) and of the dense step (compiled=false)
    along ``qps``, each backend checked to have taken its path at every step."""
    out = {}
    for compiled in (True, False):
        backend = create_backend(name, compiled=compiled, **settings)
        _, _, sols = drive(backend, qps)
        assert {type(r) for r in backend._previous} == {StructuredRows if compiled else Rows}
        out[compiled] = sols
    return out[True], out[False], backend


def assert_close_along(fast, dense, field):
    """``field`` of the solutions agrees to COMPILED_TOLERANCE relative to its largest value."""
    got = [getattr(s, field) if field != "extras" else None for s in fast]
    if field in ("x", "y_eq", "y_box"):
        want = [getattr(s, field) for s in dense]
        assert all((a is None) == (b is None) for a, b in zip(got, want))
        pairs = [(a, b) for a, b in zip(got, want) if b is not None]
        if pairs:
            scale = max(np.abs(b).max() for _, b in pairs)
            worst = max(np.abs(a - b).max() for a, b in pairs)
            assert worst <= COMPILED_TOLERANCE * scale, (field, worst, scale)
        return
    a = np.array([s.extras["residual"] for s in fast])
    b = np.array([s.extras["residual"] for s in dense])
    assert np.abs(a - b).max() <= COMPILED_TOLERANCE * np.abs(b).max()
    a = np.array([s.extras["complementarity_gap_max"] for s in fast])
    b = np.array([s.extras["complementarity_gap_max"] for s in dense])
    assert np.abs(a - b).max() <= GAP_TOLERANCE * EPS


@pytest.mark.parametrize("name", ["fb-znn", "fb-ntznn"])
@pytest.mark.parametrize(
    "settings",
    [
        {},
        {"discretisation": "four-instant", "difference_order": 2},
        {"initial": "exact", "noise": {"kind": "uniform", "amplitude": 5.0, "seed": 4}},
    ],
)
def test_compiled_step_equals_the_dense_step(window, pentagram_sequence, name, settings):
    """On the real pentagram (no bounds) and pentagram-limited sequences (the window where the
    elbows' bounds become active), the compiled step through the structure gives the dense LU
    step's primals, duals, residuals and complementarity gaps to COMPILED_TOLERANCE."""
    for qps in (pentagram_sequence, window[0]):
        fast, dense, _ = both_paths(name, qps, **settings)
        for field in ("x", "y_eq", "y_box", "extras"):
            assert_close_along(fast, dense, field)
    assert fast[-1].y_box is not None and np.abs(fast[-1].y_box).max() > 0  # the bounds took part


def test_compiled_step_of_a_large_team_uses_the_sparse_factor():
    """Above 64 arms L + V is factorised as a sparse (banded) matrix, and the compiled step runs
    its kernels around that factor's solves: the same steps as the dense LU of J, on 70 arms of
    the swarm family (a closed loop of exact-structured, 8 steps)."""
    problem = load_problem("swarm", ["arms.count=70", "time.duration=0.008"])
    qps: list[QPSnapshot] = []
    rollout(problem, create_backend("exact-structured"), on_qp=qps.append)
    fast, dense, _ = both_paths("fb-ntznn", qps[:8])
    backend = create_backend("fb-ntznn")
    drive(backend, qps[:2])
    assert backend._consensus[1].kind != "dense"
    for field in ("x", "y_eq", "extras"):
        assert_close_along(fast, dense, field)


# ---------------------------------------------------------------- settings and registry


def test_settings_are_checked_and_the_backends_are_configured():
    for bad in ({"epsilon": 0.0}, {"gamma": -1.0}, {"discretisation": "rk4"}, {"initial": "warm"}):
        with pytest.raises(ValueError):
            create_backend("fb-znn", **bad)
    qp = QPSnapshot(P=np.eye(2), q=np.ones(2), lb=-np.ones(2), ub=np.ones(2))
    sol = create_backend("fb-znn").solve(qp)
    assert sol.status == "failed" and "period" in sol.reason
    labels = {e.label for e in load_solver_config("default", "pentagram-limited")}
    assert {"fb-znn", "fb-ntznn"} <= labels
    assert create_backend("fb-ntznn", gamma=100.0)._gains() == (100.0, 2500.0)


def test_general_inequalities_and_infinite_bounds():
    """G x <= h rows and one-sided bounds: a small fixed QP, held, against DAQP."""
    P = np.diag([2.0, 1.0, 3.0])
    q = np.array([-4.0, 1.0, -1.0])
    A, b = np.array([[1.0, 1.0, 1.0]]), np.array([1.0])
    G, h = np.array([[1.0, -1.0, 0.0]]), np.array([0.5])
    lb, ub = np.array([-np.inf, -1.0, 0.0]), np.array([1.0, np.inf, np.inf])
    qp = QPSnapshot(P=P, q=q, A=A, b=b, G=G, h=h, lb=lb, ub=ub)
    exact = create_backend("qpsolvers:daqp").solve(qp)
    backend = create_backend("fb-znn", epsilon=1e-10, period=TAU)
    backend.setup(Dimensions.of(qp, None), qp)
    for _ in range(200):
        sol = backend.solve(qp)
    assert np.allclose(sol.x, exact.x, atol=1e-4)
    assert np.allclose(sol.y_eq, exact.y_eq, atol=1e-4) and np.allclose(sol.y_ineq, exact.y_ineq, atol=1e-4)
    assert np.allclose(sol.y_box, exact.y_box, atol=1e-4)
    assert np.allclose(P @ sol.x + q + A.T @ sol.y_eq + G.T @ sol.y_ineq + sol.y_box, 0.0, atol=1e-9)
