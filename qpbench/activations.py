"""Activation functions ``F`` of the neural-dynamics solvers, applied element by element.

Each is monotonically increasing and odd, as Theorem 1 of the paper requires of ``F_Omega``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


class Activation:
    """An element-wise activation ``F: R^n -> R^n``."""

    kind: str = ""

    def __call__(self, e: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def spec(self) -> dict[str, Any]:
        return {"kind": self.kind, **{k: v for k, v in self.__dict__.items()}}


@dataclass(frozen=True)
class Linear(Activation):
    """``F(e) = e``: the linear activation of Theorems 3 and 4."""

    kind = "linear"

    def __call__(self, e: np.ndarray) -> np.ndarray:
        return e


@dataclass(frozen=True)
class Projection(Activation):
    """``F_Omega(e) = argmin_{w in Omega} ||w - e||`` for the box ``Omega = [-bound, bound]^n``
    (the paper's Remark 2): ``F(e)_i = min(max(e_i, -bound), bound)``."""

    bound: float = 10.0
    kind = "projection"

    def __call__(self, e: np.ndarray) -> np.ndarray:
        return np.clip(e, -self.bound, self.bound)


@dataclass(frozen=True)
class BipolarSigmoid(Activation):
    """``F(e) = (1 - exp(-xi e)) / (1 + exp(-xi e)) = tanh(xi e / 2)``, slope ``xi/2`` at 0."""

    xi: float = 4.0
    kind = "bipolar-sigmoid"

    def __call__(self, e: np.ndarray) -> np.ndarray:
        return np.tanh(0.5 * self.xi * e)


@dataclass(frozen=True)
class PowerSigmoid(Activation):
    """``F(e) = e^p`` for ``|e| >= 1`` (``p`` odd, ``>= 3``), else the bipolar sigmoid scaled to
    meet it at ``|e| = 1``: ``((1 + exp(-xi)) / (1 - exp(-xi))) (1 - exp(-xi e)) / (1 + exp(-xi e))``."""

    p: int = 3
    xi: float = 4.0
    kind = "power-sigmoid"

    def __call__(self, e: np.ndarray) -> np.ndarray:
        scale = (1 + np.exp(-self.xi)) / (1 - np.exp(-self.xi))
        inner = scale * np.tanh(0.5 * self.xi * e)
        return np.where(np.abs(e) >= 1.0, e**self.p, inner)


@dataclass(frozen=True)
class SignBiPower(Activation):
    """``F(e) = (|e|^r + |e|^(1/r)) sign(e) / 2`` with ``0 < r < 1`` (finite-time convergence)."""

    r: float = 0.5
    kind = "sign-bi-power"

    def __call__(self, e: np.ndarray) -> np.ndarray:
        a = np.abs(e)
        return 0.5 * (a**self.r + a ** (1.0 / self.r)) * np.sign(e)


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
