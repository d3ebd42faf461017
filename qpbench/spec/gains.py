"""The gains of scheme (10), as the ``[gains]`` section of a problem file gives them (:class:`GainsSection`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from qpbench.spec.checker import Checker
from qpbench.spec.section import Section


@dataclass(frozen=True)
class Gains:
    """Parameters of scheme (10) (the paper's notation, Sec. III and V).

    gamma: MVN weight (dimensionless); varrho: the paper's varrho in ``qdd = -varrho qd`` (1/s);
    vs: the paper's varsigma, closed-loop gain of eq. (9) (1/s); rho, mu: deviation-feedback gains
    of eq. (7) (1/s); omega: JDF weight; jdf_rho, jdf_mu: the JDF gains of ``hjd`` (default: rho,
    mu; docs/scheme.md's third choice).
    """

    gamma: float
    varrho: float
    vs: float
    rho: float
    mu: float
    omega: float
    jdf_rho: float | None = None
    jdf_mu: float | None = None

    @property
    def damping(self) -> float:
        """``1 + vs + rho + mu``, the coefficient of ``epsd`` in the closed loop (1/s)."""
        return 1.0 + self.vs + self.rho + self.mu

    @property
    def stiffness(self) -> float:
        """``vs + rho mu``, the coefficient of ``eps`` in the closed loop (1/s^2)."""
        return self.vs + self.rho * self.mu

    @property
    def jdf_gains(self) -> tuple[float, float]:
        rho = self.rho if self.jdf_rho is None else self.jdf_rho
        mu = self.mu if self.jdf_mu is None else self.jdf_mu
        return rho, mu


@dataclass(frozen=True)
class GainsSection(Gains, Section):
    """``[gains]``: the gains of scheme (10) (:class:`qpbench.model.scheme.Gains`, whose docstring gives
    their meaning and units); ``jdf_rho`` and ``jdf_mu`` only when the file sets them."""

    @classmethod
    def from_table(cls, ck: Checker, table: dict[str, Any]) -> GainsSection:
        values = {key: ck.number("gains", key) for key in ("gamma", "varrho", "vs", "rho", "mu", "omega")}
        for key in ("jdf_rho", "jdf_mu"):
            if key in table:
                values[key] = ck.number("gains", key)
        return cls(**values)
