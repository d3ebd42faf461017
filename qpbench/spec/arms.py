"""The ``[arms]`` section of a problem file (and the ``[robots.NAME]`` tables it uses): the team."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path as FilePath
from typing import Any

from qpbench.core.errors import RobotDescriptionError
from qpbench.core.resources import RunSize, check_problem_memory
from qpbench.core.robot import RobotDescription, builtin_robot_names, description_from_table, load_builtin_robot
from qpbench.spec.checker import Checker
from qpbench.spec.section import DERIVED, Section, vectors

LAYOUTS = ("line", "ring", "grid")


@dataclass(frozen=True)
class ArmsSection(Section):
    """``[arms]`` (and the ``[robots.NAME]`` tables it uses): the team. ``robot[i]`` is arm
    ``i + 1``'s robot, ``bases[i]`` its base position (m) with orientation ``base_rpy`` (rad,
    every arm), ``h[i]`` its offset ``h_i`` (m; docs/scheme.md, "The objective"). Kept from validation:
    ``joints[i]``, the arm's joint count, and ``descriptions``, each robot used (once)."""

    count: int
    robot: tuple[str, ...]
    layout: str
    spacing: float
    base_rpy: tuple[float, float, float]
    offset: tuple[float, float, float]
    bases: tuple[tuple[float, float, float], ...]
    h: tuple[tuple[float, float, float], ...]
    joints: tuple[int, ...] = field(default=(), metadata=DERIVED)
    descriptions: dict[str, RobotDescription] = field(default_factory=dict, compare=False, repr=False, metadata=DERIVED)

    @classmethod
    def from_table(
        cls,
        ck: Checker,
        table: dict[str, Any],
        robots_table: Any,
        base_dir: FilePath | None,
        steps: int,
    ) -> ArmsSection:
        """Validate ``[arms]`` with the file's own ``[robots]``; ``steps`` (the run's, from
        ``[time]``) bounds the memory a run needs before any per-arm list is built."""
        local_robots = _local_robots(ck, robots_table, base_dir)
        count = ck.integer("arms", "count", minimum=1)
        # A lower bound (one joint per arm, no edge) before any per-arm list is built; the whole
        # estimate follows once the robots are known (TopologySection.from_table).
        if ck.check_memory:
            check_problem_memory(RunSize(steps + 1, count, count, 1, 0, True), ck.source, lower_bound=True)
        robot_names, robots = _team_robots(ck, table, count, local_robots)
        model_joints = {r: robots[r].build_model().nq for r in robots}  # one model per robot, not per arm
        layout = ck.choice("arms", "layout", LAYOUTS, "line")
        spacing = ck.number("arms", "spacing", 1.0, positive=True)
        base_rpy = ck.vector("arms.base_rpy", table.get("base_rpy", [0.0, 0.0, 0.0]), 3)
        offset = ck.vector("arms.offset", table.get("offset", [0.0, 0.0, 0.0]), 3)
        bases = (
            ck.vectors("arms.bases", table["bases"], count, 3) if "bases" in table else _layout(layout, count, spacing)
        )
        h = (
            ck.vectors("arms.h", table["h"], count, 3)
            if "h" in table
            else [[b + o for b, o in zip(base, offset)] for base in bases]
        )
        return cls(
            count,
            tuple(robot_names),
            layout,
            spacing,
            tuple(base_rpy),
            tuple(offset),
            vectors(bases),
            vectors(h),
            tuple(model_joints[r] for r in robot_names),
            robots,
        )

    def robot_tables(self) -> dict[str, dict[str, Any]]:
        """The resolved table's ``robots``: each robot used, as a table, by name."""
        return {rname: self.descriptions[rname].to_table() for rname in sorted(set(self.robot))}


def _layout(layout: str, count: int, spacing: float) -> list[list[float]]:
    """Base positions (m): a line along y, a ring of circumference ``count * spacing``, or a
    square grid in the x-y plane."""
    if layout == "line":
        return [[0.0, spacing * i, 0.0] for i in range(count)]
    if layout == "ring":
        radius = count * spacing / (2 * math.pi) if count > 1 else 0.0
        return [
            [radius * math.cos(2 * math.pi * i / count), radius * math.sin(2 * math.pi * i / count), 0.0]
            for i in range(count)
        ]
    side = math.ceil(math.sqrt(count))
    return [[spacing * (i // side), spacing * (i % side), 0.0] for i in range(count)]


def _local_robots(ck: Checker, robots_table: Any, base_dir: FilePath | None) -> dict[str, RobotDescription]:
    """The file's own ``[robots]``, validated: each a DH table or a URDF, none under a built-in
    robot's name unless it is that robot's description (as ``run.json`` writes it)."""
    if not isinstance(robots_table, dict):
        ck.fail("robots", "must be a table of robot descriptions ([robots.NAME])")
    local_robots: dict[str, RobotDescription] = {}
    for rname, robot in robots_table.items():
        if not isinstance(robot, dict):
            ck.fail(f"robots.{rname}", "must be a table (a DH table or a URDF)")
        try:
            local_robots[rname] = description_from_table(robot, rname, ck.source, base_dir)
        except RobotDescriptionError as exc:
            ck.fail(f"robots.{rname}", str(exc).split(": ", 2)[-1])
        # A file's robot may not take a built-in robot's name: a reader of the file (or of a
        # report naming the robot) could not tell which one ran. The one exception is the
        # built-in description itself, as a resolved table (run.json) writes every robot used.
        if rname in builtin_robot_names() and local_robots[rname].to_table() != load_builtin_robot(rname).to_table():
            ck.fail(
                f"robots.{rname}",
                f"{rname!r} is the name of a built-in robot; give this description another name "
                f'([robots.my-{rname}] and arms.robot = "my-{rname}"), or drop the table to use the built-in one',
            )
    return local_robots


def _team_robots(
    ck: Checker, table: dict[str, Any], count: int, local_robots: dict[str, RobotDescription]
) -> tuple[list[str], dict[str, RobotDescription]]:
    """Each arm's robot name (``arms.robot``: one name, or one per arm) and each robot used,
    once: the file's own, else a built-in one."""
    robot_field = table.get("robot")
    if isinstance(robot_field, str):
        robot_names = [robot_field] * count
    elif isinstance(robot_field, list) and all(isinstance(r, str) for r in robot_field):
        if len(robot_field) != count:
            ck.fail("arms.robot", f"lists {len(robot_field)} robots but arms.count is {count}")
        robot_names = list(robot_field)
    else:
        ck.fail("arms.robot", "is required: a robot name or a list of names, one per arm")
    robots: dict[str, RobotDescription] = {}
    for rname in dict.fromkeys(robot_names):  # each robot once, not once per arm
        if rname in local_robots:
            robots[rname] = local_robots[rname]
        elif rname in builtin_robot_names():
            robots[rname] = load_builtin_robot(rname)
        else:
            ck.fail(
                "arms.robot",
                f"unknown robot {rname!r}; built-in robots are {builtin_robot_names()}, "
                f"or define [robots.{rname}] in this file",
            )
    return robot_names, robots
