"""The ``[collision]`` section of a problem file: collision avoidance between neighbouring arms,
as rows ``G x <= h`` that couple two arms (:mod:`qpbench.model.collision`, which gives the maths).
Validated in the style of :mod:`qpbench.spec.limits` (every error names the file and the field).

```toml
[collision]
margin = 0.05               # d_s (m): the least distance kept between two capsules' surfaces
radius = 0.05               # r (m): the radius of every link capsule
links = [3, 4, 5, 6]        # the bodies (1-based joint numbers) that carry a capsule; default all but the first
stiffness = 100.0           # kp (1/s^2) of the damper
damping = 30.0              # kd (1/s)
pairs = "neighbours"        # or a list of arm pairs, [[1, 2], [2, 3]] (1-based)
tolerance = 1.0e-4          # m: how far below the margin the recorded closed loop may go
```

Body ``j``'s capsule is the segment from joint ``j``'s origin to joint ``j + 1``'s (for the last
body, to the end-effector frame), inflated by ``radius``: both ends are fixed in body ``j``. With
``pairs = "neighbours"`` the rows are made for every pair of arms whose bases are closer than the
sum of their reaches (each reach bounded by the sum of the robot's link offsets, a bound on how far
any point of the arm gets from its base). The gains must satisfy the discrete-time conditions of
:class:`qpbench.model.joint_limits.PositionLimit` at the control period (the proof is the same,
:mod:`qpbench.model.collision`). The section needs a ``[limits]`` section: its rows join the limited
QP of a step.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from qpbench.spec.limits import position_gains_problem

KEYS = {"margin", "radius", "links", "stiffness", "damping", "pairs", "tolerance"}
DEFAULTS = {"margin": 0.05, "radius": 0.05, "stiffness": 100.0, "damping": 30.0, "tolerance": 1.0e-4}
NEIGHBOURS = "neighbours"


@dataclass(frozen=True)
class CollisionSection:
    """``[collision]`` resolved (module docstring): ``margin`` d_s (m), ``radius`` (m), ``links``
    (1-based bodies with a capsule, one list for every arm), ``stiffness`` kp (1/s^2), ``damping``
    kd (1/s), ``pairs`` (``"neighbours"`` or the 1-based arm pairs), ``tolerance`` (m)."""

    margin: float
    radius: float
    links: tuple[int, ...]
    stiffness: float
    damping: float
    pairs: str | tuple[tuple[int, int], ...]
    tolerance: float

    def to_table(self) -> dict[str, Any]:
        table = asdict(self)
        table["links"] = list(self.links)
        table["pairs"] = self.pairs if isinstance(self.pairs, str) else [list(p) for p in self.pairs]
        return table

    @classmethod
    def from_table(cls, ck, raw: dict[str, Any], joints: tuple[int, ...], period: float) -> CollisionSection:
        """Validate ``[collision]`` of ``raw`` for arms with ``joints`` joints each and the control
        period (s); ``ck`` is the problem loader's :class:`~qpbench.spec.checker.Checker`."""
        table = raw.get("collision")
        if not isinstance(table, dict):
            ck.fail("collision", f"must be a table ([collision]) with keys {sorted(KEYS)}")
        unknown = set(table) - KEYS
        if unknown:
            ck.fail(f"collision.{sorted(unknown)[0]}", f"unknown key; known keys of [collision]: {sorted(KEYS)}")
        if "limits" not in raw:
            ck.fail(
                "collision",
                "needs a [limits] section: the collision rows join the limited QP of each step "
                '(e.g. [limits] apply = ["acceleration"], task = "soft")',
            )
        count = len(joints)
        if count < 2:
            ck.fail("collision", f"needs at least two arms, the problem has {count}")
        margin = ck.number("collision", "margin", DEFAULTS["margin"], positive=True)
        radius = ck.number("collision", "radius", DEFAULTS["radius"], positive=True)
        stiffness = ck.number("collision", "stiffness", DEFAULTS["stiffness"], positive=True)
        damping = ck.number("collision", "damping", DEFAULTS["damping"], positive=True)
        tolerance = ck.number("collision", "tolerance", DEFAULTS["tolerance"], positive=True)
        why = position_gains_problem(stiffness, damping, period)
        if why is not None:
            why = why.replace("position_damping", "damping").replace("position_stiffness", "stiffness")
            ck.fail("collision.damping", f"{why} (time.period = {period} s; the conditions of the discrete proof)")
        fewest = min(joints)
        links = table.get("links", list(range(2, fewest + 1)))
        if (
            not isinstance(links, list)
            or not links
            or any(isinstance(j, bool) or not isinstance(j, int) or not 1 <= j <= fewest for j in links)
            or len(set(links)) != len(links)
        ):
            ck.fail(
                "collision.links",
                f"must be a non-empty list of distinct body numbers in 1..{fewest} (body j spans joint j to "
                f"joint j + 1, the last to the end effector), got {links!r}",
            )
        pairs = table.get("pairs", NEIGHBOURS)
        if isinstance(pairs, str):
            if pairs != NEIGHBOURS:
                ck.fail(
                    "collision.pairs", f'must be "{NEIGHBOURS}" or a list of arm pairs [[i, k], ...], got {pairs!r}'
                )
            resolved: str | tuple[tuple[int, int], ...] = NEIGHBOURS
        else:
            if not isinstance(pairs, list) or not pairs:
                ck.fail("collision.pairs", f'must be "{NEIGHBOURS}" or a non-empty list of arm pairs, got {pairs!r}')
            seen = set()
            for k, pair in enumerate(pairs, start=1):
                if (
                    not isinstance(pair, list)
                    or len(pair) != 2
                    or any(isinstance(a, bool) or not isinstance(a, int) or not 1 <= a <= count for a in pair)
                    or pair[0] == pair[1]
                ):
                    ck.fail(f"collision.pairs[{k}]", f"must be two different arm numbers in 1..{count}, got {pair!r}")
                key = tuple(sorted(pair))
                if key in seen:
                    ck.fail(f"collision.pairs[{k}]", f"the pair {list(key)} is given twice")
                seen.add(key)
            resolved = tuple(sorted(seen))
        return cls(margin, radius, tuple(sorted(links)), stiffness, damping, resolved, tolerance)
