"""The ``[initial]`` section of a problem file: the initial configuration and the JDF's ``q_d``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from qpbench.spec.arms import ArmsSection
from qpbench.spec.checker import Checker
from qpbench.spec.section import Section, vectors

INITIAL_MODES = ("ik", "random", "given")


@dataclass(frozen=True)
class InitialSection(Section):
    """``[initial]``: ``q(0)`` given (``q``, one list per arm, rad), drawn around each robot's home
    (``mode = "random"``, uniform within ``spread`` rad) or solved by inverse kinematics
    (``"ik"``); ``q_desired``, the JDF's preset configuration ``q_d`` (default ``q(0)``)."""

    mode: str = "ik"
    q: tuple[tuple[float, ...], ...] | None = None
    spread: float | None = None
    q_desired: tuple[tuple[float, ...], ...] | None = None

    @classmethod
    def from_table(cls, ck: Checker, table: dict[str, Any], arms: ArmsSection) -> InitialSection:
        mode = ck.choice("initial", "mode", INITIAL_MODES, "ik")
        joints = list(arms.joints)
        q = spread = q_desired = None
        if mode == "given" or "q" in table:
            if "q" not in table:
                ck.fail("initial.q", "is required when initial.mode is 'given' (one list of joint angles per arm)")
            q = vectors(ck.vectors("initial.q", table["q"], arms.count, joints))
        if mode == "random":
            spread = ck.number("initial", "spread", 0.5, positive=True)
        if "q_desired" in table:
            q_desired = vectors(ck.vectors("initial.q_desired", table["q_desired"], arms.count, joints))
        return cls(mode, q, spread, q_desired)
