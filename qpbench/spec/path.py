"""The ``[path]`` section of a problem file: the command centre's desired path."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from qpbench.core.paths import PATH_KINDS, Path, path_from_spec
from qpbench.spec.checker import Checker
from qpbench.spec.section import Section

PATH_FIELDS = {
    "point": ({"point"}, set()),
    "pentagram": (set(), {"centre", "scale", "speed"}),
    "circle": ({"centre", "radius", "omega"}, {"phase"}),
    "sum-of-sines": ({"centre", "terms"}, set()),
}


@dataclass(frozen=True)
class PathTerm(Section):
    """One term ``amplitude sin(omega t + phase)`` of a sum-of-sines path (m, rad/s, rad)."""

    amplitude: tuple[float, float, float]
    omega: float
    phase: float = 0.0

    @classmethod
    def from_table(cls, ck: Checker, k: int, term: Any) -> PathTerm:
        """``path.terms[k]`` (1-based)."""
        if (
            not isinstance(term, dict)
            or set(term) - {"amplitude", "omega", "phase"}
            or "amplitude" not in term
            or "omega" not in term
        ):
            ck.fail(f"path.terms[{k}]", "must be a table with amplitude (3 numbers), omega and optional phase")
        sub = Checker(ck.source, {"t": term})
        return cls(
            tuple(ck.vector(f"path.terms[{k}].amplitude", term["amplitude"], 3)),
            sub.number("t", "omega", minimum=None),
            sub.number("t", "phase", 0.0, minimum=None),
        )


@dataclass(frozen=True)
class PathSection(Section):
    """``[path]``: the command centre's desired path ``r_d(t)`` (:mod:`qpbench.core.paths`); the fields
    a kind does not take are None (:data:`PATH_FIELDS`). Positions in m, ``omega`` in rad/s."""

    kind: str
    point: tuple[float, float, float] | None = None
    centre: tuple[float, float, float] | None = None
    scale: float | None = None
    speed: float | None = None  # pentagram: the curve run `speed` times as fast (period 20 / speed s)
    radius: float | None = None
    omega: float | None = None
    phase: float | None = None
    terms: tuple[PathTerm, ...] | None = None

    def build(self) -> Path:
        """The path object (:func:`qpbench.core.paths.path_from_spec`)."""
        return path_from_spec(self.to_table())

    @classmethod
    def from_table(cls, ck: Checker, table: dict[str, Any]) -> PathSection:
        kind = ck.choice("path", "kind", PATH_KINDS)
        required, optional = PATH_FIELDS[kind]
        extra = set(table) - required - optional - {"kind"}
        if extra:
            ck.fail(
                f"path.{sorted(extra)[0]}", f"is not a field of a {kind!r} path; it takes {sorted(required | optional)}"
            )
        for key in sorted(required - set(table)):
            ck.fail(f"path.{key}", f"is required for a {kind!r} path")
        values: dict[str, Any] = {}
        for key in ("point", "centre"):
            if key in table:
                values[key] = tuple(ck.vector(f"path.{key}", table[key], 3))
        for key in ("scale", "speed", "radius"):
            if key in table:
                values[key] = ck.number("path", key, positive=True)
        for key in ("omega", "phase"):
            if key in table:
                values[key] = ck.number("path", key, minimum=None)
        if "terms" in table:
            terms = table["terms"]
            if not isinstance(terms, list) or not terms:
                ck.fail("path.terms", "must be a non-empty list of tables {amplitude, omega, phase}")
            values["terms"] = tuple(PathTerm.from_table(ck, k, term) for k, term in enumerate(terms, start=1))
        return cls(kind, **values)
