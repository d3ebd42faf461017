"""Theory against measurement for the noise-tolerant solvers (linear activation).

For noise ``n(t)`` injected in error space (the ``dynamics`` channel), the residual
``e = Gamma zeta - Upsilon`` of each component settles, once the transient is over, at:

========================  ==================================================  ==================
model                     ntznn (model (14), gains alpha, beta)                znn (gain gamma)
========================  ==================================================  ==================
constant ``p``            0: the noise-free level (Theorem 2)                  ``p / gamma``
linear ``iota t``         ``iota / (alpha beta)`` (Theorem 3)                  ``iota (t - 1/gamma) / gamma`` (grows)
uniform / Gaussian        bounded: ``2 sigma sqrt(n) / |alpha - beta|`` for     ``max|n| / gamma``
                          ``alpha != beta`` (Theorem 4); no closed form for    per component
                          ``alpha = beta``
========================  ==================================================  ==================

The measured value is the noise-induced part of the residual: the mean over the components and
over the last second of the run of ``e`` with noise minus ``e`` without it (the same solver, the
same problem), so that the discretisation's own residual cancels. For the zero prediction the
ratio compares the whole residual with the noise-free one instead (1 = back at the noise-free
level).
"""

from __future__ import annotations

import math

import numpy as np

from qpbench.core.records import Rollout


def predicted(solver: str, settings: dict, model: str, amplitude: float, t_window: np.ndarray) -> float | None:
    """The predicted noise-induced mean residual per component over the window (None: no closed
    form), or 0.0 for "back to the noise-free level"."""
    if solver == "ntznn":
        alpha, beta = float(settings.get("alpha", 70.0)), float(settings.get("beta", 70.0))
        if model == "constant":
            return 0.0
        if model == "linear":
            return amplitude / (alpha * beta)
        return None
    if solver == "znn":
        gamma = float(settings.get("gamma", 70.0))
        if model == "constant":
            return amplitude / gamma
        if model == "linear":
            return float(np.mean(amplitude * (t_window - 1.0 / gamma) / gamma))
        return None
    return None


def theory_row(
    solver: str, settings: dict, model: str, amplitude: float, noisy: Rollout, clean: Rollout, window: float = 1.0
) -> dict:
    """One row of the theory-vs-measured table from a noisy rollout and its noise-free twin."""
    row = {"solver": solver, "model": model, "amplitude": amplitude}
    if not (noisy.completed and clean.completed):
        row.update(predicted=math.nan, measured=math.nan, ratio=math.nan, note="a run stopped early")
        return row
    n = min(len(noisy.t), len(clean.t))
    last = noisy.t[:n] >= noisy.t[n - 1] - window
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
