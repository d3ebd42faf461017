"""The ``[communication]`` section of a problem file: the distributed backends' channel."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from qpbench.core.channel import MAX_ROUNDS, ChannelSettings
from qpbench.spec.checker import Checker
from qpbench.spec.section import Section


@dataclass(frozen=True)
class CommunicationSection(ChannelSettings, Section):
    """``[communication]``: the distributed backends' channel, a
    :class:`qpbench.core.channel.ChannelSettings` (``delay`` in control steps, ``loss`` the
    probability that a message is lost, below 1, ``quantisation`` its step, 0 for none,
    ``rounds`` per control step, losses drawn from ``seed``, by default the problem's)."""

    @classmethod
    def from_table(cls, ck: Checker, table: dict[str, Any], seed: int, steps: int) -> CommunicationSection:
        """Validate ``[communication]``; ``steps`` (the run's) bounds the delay."""
        section = cls(
            ck.integer(
                "communication",
                "delay",
                0,
                maximum=steps,
                why="the run's steps, time.duration / time.period: a longer delay never delivers a message",
            ),
            ck.number("communication", "loss", 0.0),
            ck.number("communication", "quantisation", 0.0),
            ck.integer(
                "communication",
                "rounds",
                1,
                minimum=1,
                maximum=MAX_ROUNDS,
                why="rounds of messages per control step; more would stall every control step",
            ),
            ck.integer("communication", "seed", seed),
        )
        if section.loss >= 1.0:
            ck.fail("communication.loss", f"must be a probability below 1, got {section.loss!r}")
        return section
