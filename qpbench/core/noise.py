"""Additive noise models ``n(t)``, deterministic given their seed.

- ``constant``: ``n(t) = p`` (Theorem 2);
- ``linear``: ``n(t) = iota t`` (Theorem 3; docs/scheme.md's fourth choice reads the paper's noisy
  pentagram as ``iota = 1`` in every component);
- ``uniform``: independent draws from ``U(-bound, bound)`` at every step (bounded noise);
- ``gaussian``: independent ``N(0, sigma^2)`` draws at every step.

The random models draw step ``k``'s sample from ``numpy.random.default_rng([seed, k])``, so the
noise of a step does not depend on how many steps were drawn before it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

NOISE_KINDS = ("constant", "linear", "uniform", "gaussian")

#: Where noise enters a closed-loop run:
#: ``dynamics``: inside the dynamics of the dynamic solvers, in error space (Theorems 2-4);
#: ``acceleration``: added to the joint accelerations applied to the arms (rad/s^2);
#: ``measurement``: added to the joint angles (rad) and velocities (rad/s) the QP is built from;
#: ``actuator`` (MuJoCo plant only): added to the joint torques the motors are commanded (N m);
#: ``sensor`` (MuJoCo plant only): added to the joint angles (rad) and velocities (rad/s) the
#: controller measures, so both the QP and the computed torque see it (:mod:`qpbench.model.plants`).
NOISE_CHANNELS = ("dynamics", "acceleration", "measurement", "actuator", "sensor")


@dataclass(frozen=True)
class Noise:
    """One noise model; ``amplitude`` is ``p``, ``iota``, ``bound`` or ``sigma`` by kind (a scalar
    for every component, in the units of the channel it is added to)."""

    kind: str
    amplitude: float
    seed: int = 0

    def __post_init__(self) -> None:
        if self.kind not in NOISE_KINDS:
            raise ValueError(f"unknown noise kind {self.kind!r}; known: {list(NOISE_KINDS)}")

    def sample(self, t: float, step: int, size: int) -> np.ndarray:
        """The noise vector of length ``size`` at time ``t`` (s), step ``step``."""
        if self.kind == "constant":
            return np.full(size, self.amplitude)
        if self.kind == "linear":
            return np.full(size, self.amplitude * t)
        rng = np.random.default_rng([self.seed, step])
        if self.kind == "uniform":
            return rng.uniform(-self.amplitude, self.amplitude, size)
        return rng.normal(0.0, self.amplitude, size)

    def spec(self) -> dict[str, Any]:
        return {"kind": self.kind, "amplitude": self.amplitude, "seed": self.seed}


def make_noise(spec: dict[str, Any] | None) -> Noise | None:
    """A noise model from a table ``{kind, amplitude, seed}`` (None for no noise)."""
    if not spec:
        return None
    unknown = set(spec) - {"kind", "amplitude", "seed"}
    if unknown:
        raise ValueError(f"unknown noise field(s) {sorted(unknown)}; a noise table has kind, amplitude, seed")
    if "kind" not in spec or "amplitude" not in spec:
        raise ValueError("a noise table needs kind and amplitude")
    return Noise(str(spec["kind"]), float(spec["amplitude"]), int(spec.get("seed", 0)))


@dataclass(frozen=True)
class NoiseSetting:
    """A noise model on a channel (see :data:`NOISE_CHANNELS`)."""

    channel: str
    model: Noise

    def __post_init__(self) -> None:
        if self.channel not in NOISE_CHANNELS:
            raise ValueError(f"unknown noise channel {self.channel!r}; known: {list(NOISE_CHANNELS)}")

    def applies_to(self, capabilities) -> bool:
        """The dynamics channel exists only in dynamic solvers; the others apply to every backend."""
        return self.channel != "dynamics" or capabilities.dynamic

    def backend_settings(self, capabilities) -> dict[str, Any]:
        """The settings a backend with these capabilities is created with for this noise: on the
        dynamics channel of a dynamic backend, its ``noise`` setting (the noise enters its
        dynamics, where Theorems 2-4 put it); none otherwise (the closed loop adds the noise of
        the other channels to what it applies or measures)."""
        if self.channel == "dynamics" and capabilities.dynamic:
            return {"noise": self.model.spec()}
        return {}

    @classmethod
    def from_table(cls, table: dict[str, Any]) -> NoiseSetting:
        return cls(
            str(table["channel"]), Noise(str(table["kind"]), float(table["amplitude"]), int(table.get("seed", 0)))
        )

    def spec(self) -> dict[str, Any]:
        return {"channel": self.channel, **self.model.spec()}

    @property
    def label(self) -> str:
        return f"{self.model.kind} {self.model.amplitude:g} ({self.channel})"
