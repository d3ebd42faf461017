"""Desired paths ``r_d(t)`` of the command centre, with analytic first and second derivatives.

Every path returns positions in metres, velocities in m/s and accelerations in m/s^2, as
``(3,)`` arrays. Derivatives are analytic (docs/scheme.md, notation: "not finite-differenced").
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from qpbench.core._jit import kernel


class Path:
    """A desired path ``r_d(t)`` in R^3."""

    kind: str = ""

    def evaluate(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return ``(r_d(t), rd_d(t), rdd_d(t))`` in m, m/s, m/s^2."""
        raise NotImplementedError

    def position(self, t: float) -> np.ndarray:
        return self.evaluate(t)[0]

    def spec(self) -> dict[str, Any]:
        """The problem-file table that rebuilds this path."""
        raise NotImplementedError


@dataclass(frozen=True)
class FixedPoint(Path):
    """A point that does not move: ``r_d(t) = p``, ``rd_d = rdd_d = 0`` (the point-to-point task)."""

    point: tuple[float, float, float]
    kind = "point"

    def __post_init__(self) -> None:
        values = np.zeros((3, 3))
        values[0] = self.point
        values.flags.writeable = False  # shared by every call
        object.__setattr__(self, "_values", values)

    def evaluate(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        r, rd, rdd = self._values
        return r, rd, rdd

    def spec(self) -> dict[str, Any]:
        return {"kind": self.kind, "point": list(self.point)}


@dataclass(frozen=True)
class SineTerm:
    """One term ``amplitude * sin(omega t + phase)`` (amplitude in m per axis, omega in rad/s)."""

    amplitude: tuple[float, float, float]
    omega: float
    phase: float = 0.0


@dataclass(frozen=True)
class SumOfSines(Path):
    """``r_d(t) = centre + sum_k a_k sin(w_k t + phi_k)``, a generic smooth periodic path.

    ``rd_d = sum_k a_k w_k cos(w_k t + phi_k)`` and ``rdd_d = -sum_k a_k w_k^2 sin(w_k t + phi_k)``.
    """

    centre: tuple[float, float, float]
    terms: tuple[SineTerm, ...]
    kind = "sum-of-sines"

    def __post_init__(self) -> None:
        # Every term k contributes sin(w_k t + phi_k) and cos(w_k t + phi_k) = sin(w_k t + phi_k
        # + pi/2): 2K sines and a product with a (2K, 9) matrix of coefficients give r_d - centre,
        # rd_d and rdd_d side by side (one compiled loop, _sum_of_sines).
        w = np.array([term.omega for term in self.terms], dtype=float)
        phase = np.array([term.phase for term in self.terms], dtype=float)
        amplitudes = np.array([term.amplitude for term in self.terms], dtype=float).reshape(-1, 3)
        zero = np.zeros_like(w)
        weights = np.array(
            [
                np.concatenate([np.ones_like(w), zero]),  # r:   a sin
                np.concatenate([zero, w]),  # rd:  a w cos
                np.concatenate([-w * w, zero]),
            ]
        )  # rdd: -a w^2 sin
        stacked = np.concatenate([amplitudes, amplitudes])  # (2K, 3)
        # coefficients[j, 3 row + axis] = weights[row, j] * stacked[j, axis]
        coefficients = (weights.T[:, :, None] * stacked[:, None, :]).reshape(len(stacked), 9)
        offset = np.zeros(9)
        offset[:3] = self.centre
        object.__setattr__(self, "_omega", np.concatenate([w, w]))
        object.__setattr__(self, "_phase", np.concatenate([phase, phase + math.pi / 2]))
        object.__setattr__(self, "_coefficients", coefficients)
        object.__setattr__(self, "_offset", offset)

    def evaluate(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        values = _sum_of_sines(self._omega, self._phase, self._coefficients, self._offset, t)
        values.flags.writeable = False  # read-only like a fixed point's: the kernels that read them compile once
        return values[:3], values[3:6], values[6:]

    def spec(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "centre": list(self.centre),
            "terms": [
                {"amplitude": list(term.amplitude), "omega": term.omega, "phase": term.phase} for term in self.terms
            ],
        }


def circle(centre: tuple[float, float, float], radius: float, omega: float, phase: float = 0.0) -> SumOfSines:
    """A circle in the X-Y plane: ``[cx + r sin(w t + phi); cy + r cos(w t + phi); cz]``.

    The paper's three-axis task (Sec. V-C) is ``circle((0.1, -0.1, 0.08), 0.1, pi/5)``.
    """
    return SumOfSines(
        centre=tuple(centre),
        terms=(
            SineTerm((radius, 0.0, 0.0), omega, phase),
            SineTerm((0.0, radius, 0.0), omega, phase + math.pi / 2),
        ),
    )


def pentagram(
    centre: tuple[float, float, float] = (0.5, -0.2, 0.5), scale: float = 1.0, speed: float = 1.0
) -> SumOfSines:
    """The pentagram curve of the paper (Sec. V-B), docs/scheme.md "The paper's tasks":

    ``r_d = [3cos(pi t/5)/20 + 3cos(3pi t/10)/50 + 1/2;
             3sin(3pi t/10)/50 - 3sin(pi t/5)/20 - 1/5;  1/2]``  (m), period 20 s.

    ``scale`` multiplies the amplitudes (1 reproduces the paper); ``speed`` (dimensionless) runs
    the same curve ``speed`` times as fast, ``r_d(speed t)``: period ``20 / speed`` s, path
    velocities times ``speed`` and accelerations times ``speed^2``.
    """
    if not (speed > 0 and math.isfinite(speed)):
        raise ValueError(f"the pentagram's speed must be a positive number, got {speed!r}")
    w1, w2 = speed * math.pi / 5, speed * 3 * math.pi / 10
    half_pi = math.pi / 2
    return SumOfSines(
        centre=tuple(centre),
        terms=(
            SineTerm((scale * 3 / 20, 0.0, 0.0), w1, half_pi),
            SineTerm((scale * 3 / 50, 0.0, 0.0), w2, half_pi),
            SineTerm((0.0, scale * 3 / 50, 0.0), w2, 0.0),
            SineTerm((0.0, -scale * 3 / 20, 0.0), w1, 0.0),
        ),
    )


def path_from_spec(spec: dict[str, Any]) -> Path:
    """Build a path from a validated ``[path]`` table (see :mod:`qpbench.spec.problem`)."""
    kind = spec["kind"]
    if kind == "point":
        return FixedPoint(tuple(float(v) for v in spec["point"]))
    if kind == "pentagram":
        return pentagram(
            tuple(spec.get("centre", (0.5, -0.2, 0.5))), float(spec.get("scale", 1.0)), float(spec.get("speed", 1.0))
        )
    if kind == "circle":
        return circle(
            tuple(spec["centre"]),
            float(spec["radius"]),
            float(spec["omega"]),
            float(spec.get("phase", 0.0)),
        )
    if kind == "sum-of-sines":
        return SumOfSines(
            centre=tuple(float(v) for v in spec["centre"]),
            terms=tuple(
                SineTerm(
                    tuple(float(v) for v in term["amplitude"]),
                    float(term["omega"]),
                    float(term.get("phase", 0.0)),
                )
                for term in spec["terms"]
            ),
        )
    raise ValueError(f"unknown path kind {kind!r}")


PATH_KINDS = ("point", "pentagram", "circle", "sum-of-sines")


@kernel
def _sum_of_sines(omega, phase, coefficients, offset, t):  # pragma: no cover
    """``offset + sum_j sin(omega_j t + phase_j) coefficients[j]``: ``r_d``, ``rd_d`` and
    ``rdd_d`` side by side (see :class:`SumOfSines`)."""
    values = offset.copy()
    for j in range(omega.size):
        sine = np.sin(omega[j] * t + phase[j])
        for c in range(values.size):
            values[c] += sine * coefficients[j, c]
    return values
