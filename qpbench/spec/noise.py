"""The ``[noise]`` section of a problem file: the problem's own noise (:mod:`qpbench.core.noise`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from qpbench.core.noise import NOISE_CHANNELS, NOISE_KINDS, NoiseSetting
from qpbench.spec.checker import Checker
from qpbench.spec.section import Section
from qpbench.spec.simulation import PLANT_CHANNELS


@dataclass(frozen=True)
class NoiseSection(Section):
    """``[noise]``: the problem's own noise (:mod:`qpbench.core.noise`): a model ``kind`` of
    ``amplitude`` on a ``channel``, drawn from ``seed`` (default: the problem's)."""

    channel: str
    kind: str
    amplitude: float
    seed: int

    def setting(self):
        """The :class:`qpbench.core.noise.NoiseSetting` of the section."""

        return NoiseSetting.from_table(self.to_table())

    @classmethod
    def from_table(cls, ck: Checker, table: dict[str, Any], seed: int, plant: str) -> NoiseSection:
        """Validate ``[noise]``; ``plant`` (``simulation.plant``) decides whether the plant's
        channels exist."""

        section = cls(
            ck.choice("noise", "channel", NOISE_CHANNELS),
            ck.choice("noise", "kind", NOISE_KINDS),
            ck.number("noise", "amplitude"),
            ck.integer("noise", "seed", seed),
        )
        if section.channel in PLANT_CHANNELS and plant != "mujoco":
            ck.fail(
                "noise.channel",
                f"{section.channel!r} noise exists only in the MuJoCo plant; set "
                "simulation.plant = \"mujoco\" (or use the 'measurement' or 'acceleration' channel)",
            )
        return section
