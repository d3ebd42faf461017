"""Theorem 4 (bounded random noise): the bound's formula against independent numeric computations
of the scalar error dynamics, and against the residuals of real ntznn and znn runs.

The scalar error dynamics of the linearly activated model (14) under noise ``w`` are
``de/dt = -(alpha + beta) e - alpha beta I + w``, ``dI/dt = e``; here they are integrated with a
matrix exponential (the impulse response), with fine explicit steps (the worst-case noise), and
in the solvers' own discrete time (Euler at the control period, the random noise), none of
which the module under test uses.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
import scipy.linalg as la
from scipy.special import erfc

from qpbench.analysis.theory import (
    GAUSSIAN_CONFIDENCE,
    impulse_response_l1,
    noise_level,
    residual_bound,
    theorem4_gain,
    theory_row,
)
from qpbench.backends import create_backend
from qpbench.core.noise import Noise, NoiseSetting
from qpbench.engine.simulate import rollout
from qpbench.model.instance import instantiate
from qpbench.spec.problem import load_problem

GAINS = [(70.0, 70.0), (25.0, 25.0), (70.0, 20.0), (10.0, 100.0), (40.0, 41.0)]


def impulse_response(alpha: float, beta: float, t: np.ndarray) -> np.ndarray:
    """``h(t) = C expm(A t) B`` of the scalar error dynamics (state ``(e, I)``, input ``w``)."""
    A = np.array([[-(alpha + beta), -alpha * beta], [1.0, 0.0]])
    step = la.expm(A * (t[1] - t[0]))
    x, out = np.array([1.0, 0.0]), np.empty(t.size)
    for k in range(t.size):
        out[k] = x[0]
        x = step @ x
    return out


@pytest.mark.parametrize("alpha, beta", GAINS)
def test_theorem4_gain_is_the_papers_bound(alpha, beta):
    """alpha != beta: 2 / (psi_1 - psi_2) from the roots of s^2 + (alpha + beta) s + alpha beta;
    alpha = beta: kappa / varkappa + 1 / alpha at the smallest kappa / varkappa for which
    alpha t e^{-alpha t} <= kappa e^{-varkappa t} holds on t >= 0, both found on grids."""
    if alpha != beta:
        psi = np.sort(np.roots([1.0, alpha + beta, alpha * beta]).real)
        assert theorem4_gain(alpha, beta) == pytest.approx(2.0 / (psi[1] - psi[0]), rel=1e-10)
        return
    t = np.linspace(0.0, 60.0 / alpha, 60001)
    ratios = []
    for varkappa in np.linspace(0.01, 0.99, 981) * alpha:
        kappa = np.max(alpha * t * np.exp(-(alpha - varkappa) * t))  # the smallest kappa for this varkappa
        ratios.append(kappa / varkappa)
    assert theorem4_gain(alpha, beta) == pytest.approx(min(ratios) + 1.0 / alpha, rel=1e-4)


@pytest.mark.parametrize("alpha, beta", GAINS)
def test_exact_worst_case_gain_is_under_the_bound(alpha, beta):
    """||h||_1 from the matrix exponential (trapezoid, 4e4 steps over 40 slowest time constants)
    equals impulse_response_l1 and stays under Theorem 4's bound; a simulation driven by the
    worst-case noise w(nu) = sigma sign(h(T - nu)) reaches sigma ||h||_1 at T; so does, to 5%,
    the discrete-time gain of the Euler step the solvers take."""
    horizon = 40.0 / min(alpha, beta)
    t = np.linspace(0.0, horizon, 40001)
    h = impulse_response(alpha, beta, t)
    l1 = float(np.sum((np.abs(h[1:]) + np.abs(h[:-1])) / 2) * (t[1] - t[0]))
    assert impulse_response_l1(alpha, beta) == pytest.approx(l1, rel=1e-4)
    assert l1 < theorem4_gain(alpha, beta)
    sigma, dt = 3.0, t[1] - t[0]
    e = integral = 0.0
    for k in range(t.size - 1):  # explicit midpoint steps of the scalar dynamics
        w = sigma * math.copysign(1.0, h[t.size - 1 - k])
        de = -(alpha + beta) * e - alpha * beta * integral + w
        e_mid, i_mid = e + dt / 2 * de, integral + dt / 2 * e
        e, integral = e + dt * (-(alpha + beta) * e_mid - alpha * beta * i_mid + w), integral + dt * e_mid
    assert e == pytest.approx(sigma * l1, rel=2e-3)
    assert e <= sigma * theorem4_gain(alpha, beta)
    # the solvers' own discrete time (Euler at tau = 1 ms): its worst-case gain tau sum_k |h_k|
    # is within 5% of the continuous one (alpha tau, beta tau <= 0.1), still under the bound
    tau, e, integral, discrete = 1e-3, 1.0, 0.0, 0.0  # the response to one step's draw 1 / tau
    for _ in range(int(horizon / tau)):
        discrete += tau * abs(e)
        e, integral = e + tau * (-(alpha + beta) * e - alpha * beta * integral), integral + tau * e
    assert discrete == pytest.approx(l1, rel=0.05) and discrete < theorem4_gain(alpha, beta)


def test_gaussian_level_is_a_high_probability_bound():
    """P(all D draws of N(0, s^2) within noise_level) = (1 - erfc(z / sqrt 2))^D is at least the
    confidence and at most 1e-4 above it (the union bound is tight at small 1 - c); over 3000
    steps of the qpbench noise model (72 draws each, seed 11) at most 2% of the steps pass the
    one-step level (expected 1%)."""
    for draws in (1, 72, 72 * 1000, 72 * 20000):
        z = noise_level("gaussian", 1.0, draws) / 1.0
        inside = (1.0 - erfc(z / math.sqrt(2.0))) ** draws
        assert GAUSSIAN_CONFIDENCE <= inside <= GAUSSIAN_CONFIDENCE + 1e-4, (draws, inside)
    level = noise_level("gaussian", 2.5, 72)
    noise = Noise("gaussian", 2.5, seed=11)
    passed = sum(np.abs(noise.sample(0.0, k, 72)).max() > level for k in range(3000))
    assert passed <= 60, passed
    assert noise_level("uniform", 2.5, 72) == 2.5


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="alpha must be positive"):
        theorem4_gain(0.0, 1.0)
    with pytest.raises(ValueError, match="beta must be positive"):
        impulse_response_l1(1.0, -1.0)
    with pytest.raises(ValueError, match="model must be one of"):
        noise_level("constant", 1.0, 10)
    with pytest.raises(ValueError, match="draws must be a positive integer"):
        noise_level("gaussian", 1.0, 0)
    with pytest.raises(ValueError, match="confidence must be in"):
        noise_level("gaussian", 1.0, 10, confidence=1.0)
    with pytest.raises(ValueError, match="'gamma' must be positive"):
        residual_bound("znn", {"gamma": 0.0}, "uniform", 1.0, 10, 10)


def simulated_median(settings: dict, model: str, amplitude: float, n: int, steps: int, tau: float) -> float:
    """The median over the last second of ||e||_2 of n independent scalar error dynamics in
    discrete time (Euler at tau, e(0) = I(0) = 0), driven by the qpbench noise model (seed 5), as
    the solver would see it were Gamma's derivatives exact: ntznn ``e += tau (-alpha e - beta (e
    + alpha I) + w)``, ``I += tau e``; znn ``e += tau (-gamma e + w)``."""
    noise = Noise(model, amplitude, seed=5)
    e, integral, norms = np.zeros(n), np.zeros(n), []
    for k in range(steps):
        norms.append(np.linalg.norm(e))
        w = noise.sample(k * tau, k, n)
        if "gamma" in settings:
            e = e + tau * (-settings["gamma"] * e + w)
        else:
            alpha, beta = settings["alpha"], settings["beta"]
            e, integral = e + tau * (-alpha * e - beta * (e + alpha * integral) + w), integral + tau * e
    last = np.arange(steps) * tau >= (steps - 1) * tau - 1.0
    return float(np.median(np.array(norms)[last]))


@pytest.fixture(scope="module")
def pentagram_second():
    problem = load_problem("pentagram", ["time.duration=1.0"])
    return problem, instantiate(problem)


@pytest.mark.parametrize(
    "name, settings, model",
    [
        ("ntznn", {"alpha": 70.0, "beta": 70.0}, "uniform"),
        pytest.param("ntznn", {"alpha": 70.0, "beta": 70.0}, "gaussian", marks=pytest.mark.slow),
        ("ntznn", {"alpha": 70.0, "beta": 20.0}, "gaussian"),
        pytest.param("ntznn", {"alpha": 70.0, "beta": 20.0}, "uniform", marks=pytest.mark.slow),
        pytest.param("znn", {"gamma": 70.0}, "uniform", marks=pytest.mark.slow),
        ("znn", {"gamma": 70.0}, "gaussian"),
    ],
)
def test_theorem4_bound_holds_on_real_runs(pentagram_second, name, settings, model):
    """ntznn and znn on the 8-arm pentagram over 1 s (n = 48 + 24 = 72 components) with noise of
    amplitude 10 in their dynamics: the largest rise of ||e||_2 over the noise-free twin's stays
    under the bound (the paper's gains: bound 3.0 for uniform noise, the median residual about
    0.1), and its median is the noise's own response: within 25% of the scalar error dynamics
    simulated with the same noise draws. Three cases by default (alpha = beta, alpha != beta, the
    ZNN; both noise models), all six under ``-m slow``."""
    problem, instance = pentagram_second
    noise = NoiseSetting("dynamics", Noise(model, 10.0, 5))
    backend = create_backend(name, **settings, noise=noise.model.spec())
    noisy = rollout(problem, backend, instance=instance, noise=noise)
    clean = rollout(problem, create_backend(name, **settings), instance=instance, noise=None)
    row = theory_row(name, backend.settings, model, 10.0, noisy, clean)
    n = 6 * 8 + 3 * 8
    assert row["predicted"] == pytest.approx(residual_bound(name, backend.settings, model, 10.0, n, n * len(noisy.t)))
    if (name, model) == ("ntznn", "uniform") and settings["alpha"] == settings["beta"]:
        assert row["predicted"] == pytest.approx((1 + 4 / math.e) * 10.0 * math.sqrt(72) / 70.0)  # 3.0
    assert row["holds"] and 0 < row["measured"] <= row["predicted"], row
    expected = simulated_median(settings, model, 10.0, n, len(noisy.t), problem.period)
    assert row["measured_median"] == pytest.approx(expected, rel=0.25), (row, expected)
    assert row["ratio"] == pytest.approx(row["measured"] / row["predicted"])


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_run_and_robustness_reports_carry_theorem4(tmp_path):
    """``qpbench run`` with uniform noise on the dynamics channel and ``qpbench robustness`` with
    Gaussian noise write Theorem 4's rows (``holds`` true) into theory.csv and report.md, and
    ``qpbench report`` re-renders them."""
    from qpbench.cli import main

    common = ["--set", "time.duration=0.3", "--set", "metrics.transient=0.1", "--set", "arms.count=2"]
    common += ["--set", "topology.pinned=[1]"]
    run = tmp_path / "run"
    noise = ['noise.channel="dynamics"', 'noise.kind="uniform"', "noise.amplitude=10.0", "noise.seed=3"]
    args = ["run", "pentagram", "--solvers", "ntznn,znn", "--mode", "closed-loop", "--quiet", "--out", str(run)]
    assert main(args + common + [x for item in noise for x in ("--set", item)]) == 0
    rob = tmp_path / "rob"
    args = ["robustness", "pentagram", "--solvers", "ntznn,znn", "--quiet", "--models", "gaussian"]
    args += ["--channels", "dynamics", "--amplitudes", "10", "--out", str(rob)]
    assert main(args + common) == 0
    for out, model in ((run, "uniform"), (rob, "gaussian")):
        theory = pd.read_csv(out / "theory.csv")
        assert list(theory["solver"]) == ["ntznn", "znn"] and (theory["model"] == model).all()
        assert theory["holds"].all() and (theory["measured"] > 0).all()
        report = (out / "report.md").read_text()
        assert "bound of Theorem 4" in report and "(1 + 4/e) sigma sqrt(n) / alpha" in report
        assert main(["report", str(out)]) == 0
        assert (out / "report.md").read_text() == report
