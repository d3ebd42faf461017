"""The neural-dynamics solvers: the paper's Theorems 2 and 3 and the classical ZNN result checked
numerically, the discretisation orders, and the activation functions."""

import numpy as np
import pytest

from qpbench.apps.testing.conformance import recorded_sequence
from qpbench.backends import create_backend
from qpbench.core.activations import make_activation
from qpbench.core.kkt import kkt_matrix, kkt_rhs
from qpbench.core.qp import QPSnapshot
from qpbench.engine.replay import replay


@pytest.fixture(scope="module")
def pentagram_sequence():
    """2 s of the pentagram's QPs (exact closed loop), replayed open loop."""
    return recorded_sequence("pentagram", 2000)


def residuals(result, qps):
    """``e_k = Gamma_k zeta_k - Upsilon_k`` of every step (rows), from the returned x and duals."""
    return np.array(
        [kkt_matrix(qp.P, qp.A) @ np.concatenate([s.x, s.y_eq]) - kkt_rhs(qp) for s, qp in zip(result.solutions, qps)]
    )


def spy_on_whole_step(backend):
    """The list, filled step by step, of whether ``backend`` took its compiled whole step."""
    taken = []
    compiled = backend._whole_step

    def spy(*args):
        result = compiled(*args)
        taken.append(result is not None)
        return result

    backend._whole_step = spy
    return taken


def noise_response(sequence, name, noise, **settings):
    """The residual with noise minus the residual without, over the last 0.2 s (per component)."""
    clean = residuals(replay(create_backend(name, **settings), sequence), sequence.qps)
    noisy = residuals(replay(create_backend(name, noise=noise, **settings), sequence), sequence.qps)
    return noisy[-200:] - clean[-200:], clean[-200:], noisy[-200:]


def test_ntznn_rejects_constant_noise(pentagram_sequence):
    """Theorem 2: with constant noise p in error space, e -> 0: the residual returns to its
    noise-free level (here: equal to it to 1e-9 of the noise, p = 1)."""
    shift, clean, noisy = noise_response(pentagram_sequence, "ntznn", {"kind": "constant", "amplitude": 1.0})
    assert np.abs(shift).max() < 1e-9
    assert np.linalg.norm(noisy[-1]) < 1e-4


def test_znn_settles_at_p_over_gamma(pentagram_sequence):
    """The plain ZNN de/dt = -gamma e + p settles at e = p / gamma in each component."""
    gamma, p = 70.0, 1.0
    shift, _, _ = noise_response(pentagram_sequence, "znn", {"kind": "constant", "amplitude": p}, gamma=gamma)
    np.testing.assert_allclose(shift, p / gamma, rtol=1e-2)


def test_ntznn_settles_at_iota_over_alpha_beta(pentagram_sequence):
    """Theorem 3: with linear noise iota t, the linearly activated model settles at
    iota / (alpha beta) in each component (2.04e-4 for the paper's alpha = beta = 70)."""
    alpha = beta = 70.0
    iota = 1.0
    shift, _, _ = noise_response(
        pentagram_sequence, "ntznn", {"kind": "linear", "amplitude": iota}, alpha=alpha, beta=beta
    )
    np.testing.assert_allclose(shift, iota / (alpha * beta), rtol=2e-2)


def test_znn_is_not_noise_tolerant_to_linear_noise(pentagram_sequence):
    """The plain ZNN under iota t drifts with t / gamma: 2 s in, ~0.028 per component."""
    shift, _, _ = noise_response(pentagram_sequence, "znn", {"kind": "linear", "amplitude": 1.0}, gamma=70.0)
    t_end = pentagram_sequence.qps[-1].t
    np.testing.assert_allclose(shift[-1], t_end / 70.0, rtol=3e-2)


def smooth_sequence(tau: float, duration: float = 4.0) -> list[QPSnapshot]:
    """A smooth time-varying equality QP (4 variables, 2 equalities) sampled every tau s."""
    qps = []
    for k in range(int(round(duration / tau)) + 1):
        t = k * tau
        A = np.array(
            [
                [1.0 + 0.3 * np.sin(t), 0.5 * np.cos(t), 0.2, 0.1 * np.sin(2 * t)],
                [0.1 * np.cos(1.3 * t), 1.0, 0.4 * np.sin(0.7 * t), 0.3],
            ]
        )
        b = np.array([np.sin(t), np.cos(0.5 * t)])
        q = np.array([0.2 * np.cos(t), np.sin(0.8 * t), 0.1, -0.3 * np.cos(1.1 * t)])
        qps.append(QPSnapshot(P=np.eye(4), q=q, A=A, b=b, t=t, step=k))
    return qps


def steady_residuals(name, h, taus, **settings):
    """Steady-state max ||e|| (second half of the run) for each tau, with gain = h / tau."""
    out = []
    for tau in taus:
        qps = smooth_sequence(tau)
        gains = {"gamma": h / tau} if name == "znn" else {"alpha": h / tau, "beta": h / tau}
        result = replay(create_backend(name, initial="exact", **gains, **settings), qps, period=tau)
        e = np.linalg.norm(residuals(result, qps), axis=1)
        out.append(e[len(e) // 2 :].max())
    return np.array(out)


TAUS = (0.004, 0.002, 0.001)


@pytest.mark.parametrize(
    "discretisation,order,ratio",
    [("euler", 1, 4.0), ("four-instant", 2, 8.0), ("four-instant", 1, 4.0)],
    ids=["euler: O(tau^2)", "four-instant: O(tau^3)", "four-instant, first-order differences: capped at O(tau^2)"],
)
def test_discretisation_orders(discretisation, order, ratio):
    """With h = tau gamma held at 0.1, halving tau divides the steady residual of ZNN by 4 for
    Euler and by 8 for the four-instant formula with second-order differences; a first-order
    difference of Gamma and Upsilon caps the four-instant formula at 4."""
    res = steady_residuals("znn", 0.1, TAUS, discretisation=discretisation, difference_order=order)
    np.testing.assert_allclose(res[:-1] / res[1:], ratio, rtol=0.1)


def test_ntznn_gains_an_order_from_its_integral_term():
    """The integral feedback of model (14) cancels the leading truncation term: one order more
    than ZNN with the same discretisation (measured ratios ~8 for Euler)."""
    res = steady_residuals("ntznn", 0.1, TAUS, discretisation="euler", difference_order=1)
    np.testing.assert_allclose(res[:-1] / res[1:], 8.0, rtol=0.1)


def test_gnn_converges_on_a_frozen_qp_and_lags_a_moving_one():
    """GNN is a gradient flow on ||e||^2/2: it converges on a fixed QP (rate gamma lambda_min^2)
    but, with no time-derivative information, it lags a time-varying one."""
    frozen = [smooth_sequence(0.001, 0.0)[0]] * 3000
    for k, qp in enumerate(frozen):
        frozen[k] = QPSnapshot(P=qp.P, q=qp.q, A=qp.A, b=qp.b, t=k * 0.001, step=k)
    result = replay(create_backend("gnn", gamma=50.0), frozen, period=0.001)
    assert result.primal_error[-1] < 1e-8
    moving = smooth_sequence(0.001)
    lag = replay(create_backend("gnn", gamma=50.0), moving, period=0.001).primal_error[-1000:].max()
    tracked = replay(create_backend("znn", gamma=50.0), moving, period=0.001).primal_error[-1000:].max()
    assert lag > 100 * tracked


@pytest.mark.parametrize(
    "spec,values",
    [
        ("linear", [-2.0, -0.5, 0.0, 0.5, 2.0]),
        ({"kind": "projection", "bound": 1.0}, [-1.0, -0.5, 0.0, 0.5, 1.0]),
        ({"kind": "bipolar-sigmoid", "xi": 4.0}, np.tanh(2.0 * np.array([-2.0, -0.5, 0.0, 0.5, 2.0]))),
        (
            {"kind": "sign-bi-power", "r": 0.5},
            [-0.5 * (2**0.5 + 4), -0.5 * (0.5**0.5 + 0.25), 0.0, 0.5 * (0.5**0.5 + 0.25), 0.5 * (2**0.5 + 4)],
        ),
    ],
)
def test_activation_formulas(spec, values):
    e = np.array([-2.0, -0.5, 0.0, 0.5, 2.0])
    np.testing.assert_allclose(make_activation(spec)(e), values, rtol=1e-12)


@pytest.mark.parametrize("kind", ["linear", "projection", "bipolar-sigmoid", "power-sigmoid", "sign-bi-power"])
def test_activations_keep_shape_and_nan(kind):
    """Applied to any array, an activation keeps its shape, is odd, and passes NaN through (so a
    diverging solver shows as NaN, not as a clipped value)."""
    F = make_activation(kind)
    e = np.array([[-2.0, -0.3, np.nan], [0.0, 0.7, 3.0]])
    out = F(e)
    assert out.shape == e.shape and np.isnan(out[0, 2]) and np.all(np.isfinite(np.delete(out.ravel(), 2)))
    finite = np.array([-2.0, -0.3, 0.0, 0.7, 3.0])
    np.testing.assert_allclose(F(-finite), -F(finite), rtol=1e-15, atol=0)


def test_power_sigmoid_is_continuous_and_odd():
    F = make_activation({"kind": "power-sigmoid", "p": 3, "xi": 4.0})
    np.testing.assert_allclose(F(np.array([1.0 - 1e-12, 1.0])), [1.0, 1.0], atol=1e-9)
    e = np.linspace(-3, 3, 61)
    np.testing.assert_allclose(F(-e), -F(e))
    assert np.all(np.diff(F(e)) > 0)


@pytest.mark.parametrize("activation", ["projection", "bipolar-sigmoid", "power-sigmoid", "sign-bi-power"])
def test_every_activation_converges_on_a_moving_qp(activation):
    """Theorem 1 for each activation: ntznn drives e to (near) zero on the smooth sequence."""
    qps = smooth_sequence(0.001, 2.0)
    result = replay(create_backend("ntznn", activation=activation), qps, period=0.001)
    assert result.primal_error[-500:].max() < 1e-3


def test_bad_settings_are_clear_errors():
    from qpbench.core.errors import UnknownBackendError

    with pytest.raises(ValueError, match="unknown activation 'relu'"):
        create_backend("ntznn", activation="relu")
    with pytest.raises(ValueError, match="discretisation must be one of"):
        create_backend("znn", discretisation="rk4")
    with pytest.raises(UnknownBackendError, match=r"unknown setting\(s\) \['alpha'\].*known settings"):
        create_backend("znn", alpha=3.0)


@pytest.mark.parametrize("name", ["ntznn", "znn", "gnn"])
@pytest.mark.parametrize(
    "discretisation, order", [("euler", 1), ("euler", 2), ("four-instant", 1), ("four-instant", 2)]
)
@pytest.mark.parametrize("activation", ["linear", "power-sigmoid"])
@pytest.mark.filterwarnings("ignore:overflow:RuntimeWarning")  # gnn's four-instant iterates blow up: alike
def test_the_compiled_step_is_the_piecewise_step(pentagram_sequence, name, discretisation, order, activation):
    """The whole step as one compiled call (error, differences, bracket, structured solve,
    update) gives bit for bit the iterates of the same step taken piece by piece (the path of
    sparse QPs and large teams): both run the same kernels in the same order."""
    qps = pentagram_sequence.qps[:120]
    settings = {"discretisation": discretisation, "difference_order": order, "activation": activation}
    whole = create_backend(name, **settings)
    taken = spy_on_whole_step(whole)
    piecewise = create_backend(name, **settings)
    piecewise._whole_step = lambda *args: None
    a = replay(whole, qps, period=pentagram_sequence.period)
    b = replay(piecewise, qps, period=pentagram_sequence.period)
    assert len(taken) == len(qps) and all(taken)  # the compiled path was the one taken
    for one, other in zip(a.solutions, b.solutions):
        np.testing.assert_array_equal(one.x, other.x)
        np.testing.assert_array_equal(one.y_eq, other.y_eq)


@pytest.mark.parametrize("name", ["ntznn", "znn", "gnn"])
@pytest.mark.parametrize("discretisation, order", [("euler", 1), ("four-instant", 2)])
@pytest.mark.parametrize("activation", ["linear", "projection", "bipolar-sigmoid"])
@pytest.mark.filterwarnings("ignore:overflow:RuntimeWarning")  # gnn's four-instant iterates blow up: alike
def test_the_kernels_run_as_python_give_the_same_iterates(
    pentagram_sequence, monkeypatch, name, discretisation, order, activation
):
    """Each formula has one implementation: the compiled kernels of a step, run as the plain
    Python they are written in (their ``py_func``, what ``NUMBA_DISABLE_JIT=1`` runs), give the
    iterates of the compiled run: bit for bit with the linear and projection activations (the
    same IEEE operations in the same order); with ``tanh`` in the activation to 1e-11 relative,
    as numpy's and the C library's ``tanh`` may differ in the last bit (measured: 1.6e-14 after
    40 steps, the structured solve amplifying the ulps)."""
    from qpbench.backends import neural, structured
    from qpbench.core import kkt

    qps = pentagram_sequence.qps[:40]
    settings = {"discretisation": discretisation, "difference_order": order, "activation": activation}
    compiled = replay(create_backend(name, **settings), qps, period=pentagram_sequence.period)
    kernels = [
        (neural, "_bracket"),
        (neural, "_dense_error_and_bracket"),
        (neural, "_compiled_step"),
        (neural, "_compiled_gradient_step"),
        (neural, "advance"),
        (neural, "activate"),
        (neural, "dense_kkt_error"),
        (neural, "solve_structured_dense"),
        (kkt, "dense_kkt_error"),
        (structured, "_arm_solves"),
    ]
    for module, kernel in kernels:
        monkeypatch.setattr(module, kernel, getattr(module, kernel).py_func)
    python = replay(create_backend(name, **settings), qps, period=pentagram_sequence.period)
    assert [s.status for s in python.solutions] == [s.status for s in compiled.solutions]
    assert sum(s.ok for s in python.solutions) >= 20  # (a diverging run fails alike)
    for one, other in zip(compiled.solutions, python.solutions):
        if one.ok:
            rtol = 1e-11 if activation == "bipolar-sigmoid" else 0.0
            np.testing.assert_allclose(other.x, one.x, rtol=rtol, atol=rtol * np.abs(one.x).max())
            np.testing.assert_allclose(other.y_eq, one.y_eq, rtol=rtol, atol=rtol * np.abs(one.y_eq).max())


@pytest.mark.parametrize("name", ["ntznn", "znn"])
def test_the_compiled_step_adds_the_injected_noise_as_the_piecewise_step(pentagram_sequence, name):
    """With noise injected in error space the whole step is still one compiled call, and gives
    bit for bit the iterates of the step taken piece by piece (bracket, then ``+ n(t)``)."""
    qps = pentagram_sequence.qps[:120]
    noise = {"kind": "linear", "amplitude": 1.0, "seed": 3}
    whole = create_backend(name, noise=noise)
    taken = spy_on_whole_step(whole)
    piecewise = create_backend(name, noise=noise)
    piecewise._whole_step = lambda *args: None
    a = replay(whole, qps, period=pentagram_sequence.period)
    b = replay(piecewise, qps, period=pentagram_sequence.period)
    clean = replay(create_backend(name), qps, period=pentagram_sequence.period)
    assert len(taken) == len(qps) and all(taken)
    assert not np.array_equal(a.solutions[-1].x, clean.solutions[-1].x)  # the noise is there
    for one, other in zip(a.solutions, b.solutions):
        np.testing.assert_array_equal(one.x, other.x)
        np.testing.assert_array_equal(one.y_eq, other.y_eq)


def test_a_dynamic_solver_with_its_workspace_pickles(pentagram_sequence):
    """A dynamic solver midway through a sequence (its workspace made) pickles, and the copy
    carries on with the iterates of the original."""
    import pickle

    from qpbench.backends import Dimensions

    qps = pentagram_sequence.qps[:10]
    backend = create_backend("ntznn")
    backend.setup(Dimensions.of(qps[0], pentagram_sequence.period), qps[0])
    for qp in qps[:5]:
        backend.solve(qp)
    copy = pickle.loads(pickle.dumps(backend))
    assert copy._workspace.tau == pentagram_sequence.period
    for qp in qps[5:]:
        np.testing.assert_array_equal(copy.solve(qp).x, backend.solve(qp).x)
