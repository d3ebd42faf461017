"""Activation functions ``F`` of the neural-dynamics solvers, applied element by element.

Each is monotonically increasing and odd, as Theorem 1 of the paper requires of ``F_Omega``.
Each formula is written once, in :func:`activate` (compiled, one element), which both an
activation's ``__call__`` and the dynamic solvers' compiled step use; an activation names its
formula by :attr:`Activation.code` and its two parameters by :attr:`Activation.parameters`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from qpbench.core._jit import kernel

LINEAR, PROJECTION, BIPOLAR_SIGMOID, POWER_SIGMOID, SIGN_BI_POWER = range(5)


class Activation:
    """An element-wise activation ``F: R^n -> R^n``."""

    kind: str = ""
    code: int = -1  # which formula of :func:`activate`

    @property
    def parameters(self) -> tuple[float, float]:
        """The two parameters :func:`activate` takes for this formula."""
        return (0.0, 0.0)

    def __call__(self, e: np.ndarray) -> np.ndarray:
        e = np.asarray(e, dtype=float)
        out = np.empty_like(e)
        _activate_all(self.code, *self.parameters, e.reshape(-1), out.reshape(-1))
        return out

    def spec(self) -> dict[str, Any]:
        return {"kind": self.kind, **{k: v for k, v in self.__dict__.items()}}


@dataclass(frozen=True)
class Linear(Activation):
    """``F(e) = e``: the linear activation of Theorems 3 and 4."""

    kind = "linear"
    code = LINEAR

    def __call__(self, e: np.ndarray) -> np.ndarray:
        return e


@dataclass(frozen=True)
class Projection(Activation):
    """``F_Omega(e) = argmin_{w in Omega} ||w - e||`` for the box ``Omega = [-bound, bound]^n``
    (the paper's Remark 2): ``F(e)_i = min(max(e_i, -bound), bound)``."""

    bound: float = 10.0
    kind = "projection"
    code = PROJECTION

    @property
    def parameters(self) -> tuple[float, float]:
        return (float(self.bound), 0.0)


@dataclass(frozen=True)
class BipolarSigmoid(Activation):
    """``F(e) = (1 - exp(-xi e)) / (1 + exp(-xi e)) = tanh(xi e / 2)``, slope ``xi/2`` at 0."""

    xi: float = 4.0
    kind = "bipolar-sigmoid"
    code = BIPOLAR_SIGMOID

    @property
    def parameters(self) -> tuple[float, float]:
        return (float(self.xi), 0.0)


@dataclass(frozen=True)
class PowerSigmoid(Activation):
    """``F(e) = e^p`` for ``|e| >= 1`` (``p`` odd, ``>= 3``), else the bipolar sigmoid scaled to
    meet it at ``|e| = 1``: ``((1 + exp(-xi)) / (1 - exp(-xi))) (1 - exp(-xi e)) / (1 + exp(-xi e))``."""

    p: int = 3
    xi: float = 4.0
    kind = "power-sigmoid"
    code = POWER_SIGMOID

    @property
    def parameters(self) -> tuple[float, float]:
        return (float(self.p), float(self.xi))


@dataclass(frozen=True)
class SignBiPower(Activation):
    """``F(e) = (|e|^r + |e|^(1/r)) sign(e) / 2`` with ``0 < r < 1`` (finite-time convergence)."""

    r: float = 0.5
    kind = "sign-bi-power"
    code = SIGN_BI_POWER

    @property
    def parameters(self) -> tuple[float, float]:
        return (float(self.r), 0.0)


@kernel
def activate(code, a, b, v):  # pragma: no cover
    """``F(v)`` for one element ``v``, by the formula ``code`` with parameters ``a``, ``b`` (the
    classes' docstrings): ``v``; ``min(max(v, -a), a)``; ``tanh(a v / 2)``; ``v^a`` for
    ``|v| >= 1`` else ``tanh(b v / 2) (1 + exp(-b)) / (1 - exp(-b))``;
    ``(|v|^a + |v|^(1/a)) sign(v) / 2``."""
    if code == PROJECTION:
        return min(max(v, -a), a) if v == v else v
    if code == BIPOLAR_SIGMOID:
        return np.tanh(0.5 * a * v)
    if code == POWER_SIGMOID:
        if abs(v) >= 1.0:
            return v**a
        return (1.0 + np.exp(-b)) / (1.0 - np.exp(-b)) * np.tanh(0.5 * b * v)
    if code == SIGN_BI_POWER:
        magnitude = abs(v)
        return 0.5 * (magnitude**a + magnitude ** (1.0 / a)) * np.sign(v)
    return v


@kernel
def _activate_all(code, a, b, e, out):  # pragma: no cover
    for i in range(e.size):
        out[i] = activate(code, a, b, e[i])


ACTIVATIONS: dict[str, type[Activation]] = {
    cls.kind: cls for cls in (Linear, Projection, BipolarSigmoid, PowerSigmoid, SignBiPower)
}


def make_activation(spec: str | dict[str, Any]) -> Activation:
    """An activation from its name or a table ``{kind = NAME, <parameter> = value}``."""
    if isinstance(spec, str):
        spec = {"kind": spec}
    spec = dict(spec)
    kind = spec.pop("kind", None)
    if kind not in ACTIVATIONS:
        raise ValueError(f"unknown activation {kind!r}; known: {sorted(ACTIVATIONS)}")
    try:
        activation = ACTIVATIONS[kind](**spec)
    except TypeError:
        fields = sorted(ACTIVATIONS[kind].__dataclass_fields__)
        raise ValueError(f"activation {kind!r} takes {fields or 'no parameters'}, got {sorted(spec)}") from None
    if isinstance(activation, PowerSigmoid) and (activation.p < 3 or activation.p % 2 == 0):
        raise ValueError(f"power-sigmoid needs an odd p >= 3, got {activation.p}")
    if isinstance(activation, SignBiPower) and not 0 < activation.r < 1:
        raise ValueError(f"sign-bi-power needs 0 < r < 1, got {activation.r}")
    return activation
