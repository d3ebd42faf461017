"""Theory against measurement for the noise-tolerant solvers (linear activation).

For noise ``n(t)`` injected in error space (the ``dynamics`` channel), the residual
``e = Gamma zeta - Upsilon`` (``n = N + m s`` components) settles, once the transient is over, at:

========================  ====================================================  ======================
model                     ntznn (model (14), gains alpha, beta)                  znn (gain gamma)
========================  ====================================================  ======================
constant ``p``            0: the noise-free level (Theorem 2)                    ``p / gamma``
linear ``iota t``         ``iota / (alpha beta)`` (Theorem 3)                    ``iota (t - 1/gamma) / gamma`` (grows)
uniform / Gaussian        ``||e||_2 <= sigma sqrt(n) G(alpha, beta)``             ``||e||_2 <= sigma sqrt(n) / gamma``
                          (Theorem 4, :func:`theorem4_gain`)
========================  ====================================================  ======================

Theorem 4 (bounded random noise, ``sigma = max_{i, t} |n_i(t)|``). Per component the linearly
activated model (14) is ``de/dt = -(alpha + beta) e - alpha beta int e + n``: ``e = h * n`` with
the impulse response ``h`` of ``s / ((s + alpha)(s + beta))``, so ``|e_i| <= sigma ||h||_1`` and
``||e||_2 <= sigma sqrt(n) ||h||_1``. The paper bounds ``||h||_1`` by

- ``alpha != beta``: ``G = 2 / |alpha - beta|`` (``h`` is a difference of two exponentials
  ``psi e^{psi t} / (psi_1 - psi_2)`` of unit L1 norm each, ``psi_1 - psi_2 = |alpha - beta|``);
- ``alpha = beta``: ``G = kappa / varkappa + 1 / alpha`` for any ``kappa, varkappa > 0`` with
  ``alpha t e^{-alpha t} <= kappa e^{-varkappa t}`` for all ``t >= 0``. The paper leaves them
  open; the smallest ``kappa / varkappa`` that inequality admits is at ``varkappa = alpha / 2``,
  ``kappa = 2 / e`` (``kappa(varkappa) = alpha / (e (alpha - varkappa))``), which gives
  ``G = (1 + 4 / e) / alpha``, the bound used here.

Both are bounds, not predictions: the exact ``||h||_1`` (:func:`impulse_response_l1`) is smaller
(``2 / (e alpha)`` for ``alpha = beta``, a third of the bound), and random noise, unlike the worst
case, does not keep the sign of ``h``, so the measured residual sits well under the bound. The
ZNN ``de/dt = -gamma e + n`` has ``||h||_1 = 1 / gamma`` exactly.

``sigma``: uniform noise ``U(-b, b)`` has ``sigma = b``. Gaussian noise ``N(0, s^2)`` is
unbounded, so the bound is a high-probability one: ``sigma = s z`` with ``z`` the two-sided
quantile ``Phi^{-1}(1 - (1 - c) / (2 D))`` over the ``D`` draws of the run (every component at
every step up to the end of the window): by the union bound every draw lies within ``s z`` with
probability at least ``c`` (:data:`GAUSSIAN_CONFIDENCE` = 0.99), and then the bound holds
(:func:`noise_level`).

The measured value of a closed form is the noise-induced part of the residual: the mean over the
components and over the last second of the run of ``e`` with noise minus ``e`` without it (the
same solver, the same problem), so that the discretisation's own residual cancels. For the zero
prediction the ratio compares the whole residual with the noise-free one instead (1 = back at the
noise-free level). For a bound the measured value is the largest noise-induced rise of the
residual's 2-norm over the window, ``max_t (||e(t)||_2 - ||e_0(t)||_2)`` with ``e_0`` the
noise-free twin's residual (by the triangle inequality at most the 2-norm of the noise's own
response, which the theorem bounds), with its median beside it; ``holds`` says whether it stays
within the bound. The bound is the continuous-time one; the solvers run in discrete time at the
control period (Euler: ``alpha tau = 0.07`` at the paper's gains and 1 ms), whose worst-case gain
differs from ``||h||_1`` by ``O(alpha tau)``, far inside the bound's margin.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import ndtri  # (the normal quantile; scipy.stats, 0.4 s to import, is not needed)

from qpbench.core.records import Rollout

#: The confidence of the Gaussian bound: every draw of the run within ``sigma`` (the level of
#: :func:`noise_level`) with at least this probability.
GAUSSIAN_CONFIDENCE = 0.99
#: The noise models of Theorem 4 (bounded random noise).
RANDOM_MODELS = ("uniform", "gaussian")


def _gain(settings: dict, name: str) -> float:
    """A positive gain of ``settings`` (the defaults of the backends: 70)."""
    value = float(settings.get(name, 70.0))
    if not value > 0:
        raise ValueError(f"theory: the gain {name!r} must be positive, got {value!r}")
    return value


def theorem4_gain(alpha: float, beta: float) -> float:
    """Theorem 4's bound ``G`` (s) on ``||h||_1`` for model (14) with linear activation, per
    component: ``|e_i| <= G max_t |n_i(t)|`` once the transient is over.

    ``2 / |alpha - beta|`` for ``alpha != beta``; ``(1 + 4 / e) / alpha`` for ``alpha = beta``
    (the paper's ``kappa / varkappa + 1 / alpha`` at its smallest, ``kappa = 2 / e``,
    ``varkappa = alpha / 2``). Gains in 1/s; a non-positive gain is a ValueError naming it."""
    for name, value in (("alpha", alpha), ("beta", beta)):
        if not value > 0:
            raise ValueError(f"theorem4_gain: {name} must be positive, got {value!r}")
    if alpha == beta:
        return (1.0 + 4.0 / math.e) / alpha
    return 2.0 / abs(alpha - beta)


def impulse_response_l1(alpha: float, beta: float) -> float:
    """The exact ``||h||_1 = int_0^inf |h(t)| dt`` (s) of the per-component error dynamics of model
    (14), ``h`` the impulse response of ``s / ((s + a)(s + b))``, ``a = min(alpha, beta)``, ``b =
    max(alpha, beta)``: ``h = (b e^{-b t} - a e^{-a t}) / (b - a)`` starts at 1, changes sign once at
    ``t* = ln(b / a) / (b - a)`` and integrates to 0, so ``||h||_1 = 2 int_0^{t*} h = 2 (e^{-a t*}
    - e^{-b t*}) / (b - a)``; for ``a = b``, ``h = (1 - a t) e^{-a t}`` and ``||h||_1 = 2 / (e a)``.
    The worst-case gain from bounded noise to the residual: at most :func:`theorem4_gain`."""
    for name, value in (("alpha", alpha), ("beta", beta)):
        if not value > 0:
            raise ValueError(f"impulse_response_l1: {name} must be positive, got {value!r}")
    a, b = min(alpha, beta), max(alpha, beta)
    if b - a <= 1e-9 * b:
        return 2.0 / (math.e * a)
    t_star = math.log(b / a) / (b - a)
    return 2.0 * (math.exp(-a * t_star) - math.exp(-b * t_star)) / (b - a)


def noise_level(model: str, amplitude: float, draws: int, confidence: float = GAUSSIAN_CONFIDENCE) -> float:
    """Theorem 4's ``sigma``, the level every draw of the noise stays within (units of the noise).

    ``uniform`` (``U(-amplitude, amplitude)``): ``amplitude``, surely. ``gaussian``
    (``N(0, amplitude^2)``): ``amplitude z``, ``z = Phi^{-1}(1 - (1 - confidence) / (2 draws))``,
    so that all ``draws`` independent draws lie within it with probability at least
    ``confidence`` (union bound). A ValueError names a bad argument."""
    if model not in RANDOM_MODELS:
        raise ValueError(f"noise_level: model must be one of {list(RANDOM_MODELS)}, got {model!r}")
    if not amplitude >= 0:
        raise ValueError(f"noise_level: amplitude must be non-negative, got {amplitude!r}")
    if model == "uniform":
        return float(amplitude)
    if not (isinstance(draws, (int, np.integer)) and draws >= 1):
        raise ValueError(f"noise_level: draws must be a positive integer, got {draws!r}")
    if not 0 < confidence < 1:
        raise ValueError(f"noise_level: confidence must be in (0, 1), got {confidence!r}")
    return float(amplitude * -ndtri((1.0 - confidence) / (2.0 * draws)))  # (the normal's isf, scipy.stats.norm.isf)


def residual_bound(
    solver: str,
    settings: dict,
    model: str,
    amplitude: float,
    size: int,
    draws: int,
    confidence: float = GAUSSIAN_CONFIDENCE,
) -> float | None:
    """The bound on the residual's 2-norm ``||e||_2`` after the transient under bounded random
    noise (``model`` uniform or gaussian, see :func:`noise_level`), ``size`` = ``n`` components of
    ``e`` and ``draws`` noise draws in the run: ``sigma sqrt(n) theorem4_gain(alpha, beta)`` for
    ``ntznn``, ``sigma sqrt(n) / gamma`` for ``znn``; None for another solver or model."""
    if model not in RANDOM_MODELS or solver not in ("ntznn", "znn"):
        return None
    sigma = noise_level(model, amplitude, draws, confidence)
    if solver == "ntznn":
        gain = theorem4_gain(_gain(settings, "alpha"), _gain(settings, "beta"))
    else:
        gain = 1.0 / _gain(settings, "gamma")
    return sigma * math.sqrt(size) * gain


def predicted(solver: str, settings: dict, model: str, amplitude: float, t_window: np.ndarray) -> float | None:
    """The predicted noise-induced mean residual per component over the window for constant and
    linear noise (None: no closed form, e.g. random noise: see :func:`residual_bound`), or 0.0
    for "back to the noise-free level"."""
    if solver == "ntznn":
        alpha, beta = _gain(settings, "alpha"), _gain(settings, "beta")
        if model == "constant":
            return 0.0
        if model == "linear":
            return amplitude / (alpha * beta)
        return None
    if solver == "znn":
        gamma = _gain(settings, "gamma")
        if model == "constant":
            return amplitude / gamma
        if model == "linear":
            return float(np.mean(amplitude * (t_window - 1.0 / gamma) / gamma))
        return None
    return None


def _bound_note(solver: str, settings: dict, model: str, confidence: float) -> str:
    if solver == "ntznn":
        alpha, beta = _gain(settings, "alpha"), _gain(settings, "beta")
        law = (
            "(1 + 4/e) sigma sqrt(n) / alpha (Theorem 4, alpha = beta)"
            if alpha == beta
            else "2 sigma sqrt(n) / |alpha - beta| (Theorem 4)"
        )
    else:
        law = "sigma sqrt(n) / gamma"
    level = "sigma = bound" if model == "uniform" else f"sigma: all draws within it with probability {confidence:g}"
    return f"bound {law}, {level}; measured: max rise of ||e||_2 over the window"


def theory_row(
    solver: str,
    settings: dict,
    model: str,
    amplitude: float,
    noisy: Rollout,
    clean: Rollout,
    window: float = 1.0,
    confidence: float = GAUSSIAN_CONFIDENCE,
) -> dict:
    """One row of the theory-vs-measured table from a noisy rollout and its noise-free twin:
    ``predicted`` (a closed form or, for random noise, a bound), ``measured``, ``ratio`` =
    measured / predicted, ``holds`` (bounds: measured <= bound; NaN for closed forms),
    ``measured_median`` (bounds: the median rise) and ``note``. ``window`` (s): the last part of
    the run measured; ``confidence``: that of the Gaussian bound."""
    row = {"solver": solver, "model": model, "amplitude": amplitude}
    if not (noisy.completed and clean.completed):
        row.update(predicted=math.nan, measured=math.nan, ratio=math.nan, note="a run stopped early")
        return row
    n = min(len(noisy.t), len(clean.t))
    last = noisy.t[:n] >= noisy.t[n - 1] - window
    if model in RANDOM_MODELS:
        size = sum(noisy.joints_per_arm) + noisy.eps.shape[1]  # n = N + m s
        bound = residual_bound(solver, settings, model, amplitude, size, size * n, confidence)
        rise = noisy.kkt_residual[:n][last] - clean.kkt_residual[:n][last]
        if bound is None:
            row.update(predicted=math.nan, measured=float(np.nanmax(rise)), ratio=math.nan, note="no bound")
            return row
        measured = float(np.nanmax(rise))
        row.update(
            predicted=bound,
            measured=measured,
            ratio=measured / bound,
            holds=bool(measured <= bound),
            measured_median=float(np.nanmedian(rise)),
            note=_bound_note(solver, settings, model, confidence),
        )
        return row
    shift = noisy.kkt_residual_mean[:n][last] - clean.kkt_residual_mean[:n][last]
    prediction = predicted(solver, settings, model, amplitude, noisy.t[:n][last])
    measured = float(np.nanmean(shift))
    if prediction is None:
        row.update(predicted=math.nan, measured=measured, ratio=math.nan, note="no closed form")
    elif prediction == 0.0:
        ratio = float(np.nanmean(noisy.kkt_residual[:n][last]) / np.nanmean(clean.kkt_residual[:n][last]))
        row.update(predicted=0.0, measured=measured, ratio=ratio, note="ratio: residual / noise-free residual")
    else:
        row.update(predicted=prediction, measured=measured, ratio=measured / prediction, note="")
    return row
