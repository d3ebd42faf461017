"""What every section of a problem file shares: :class:`Section` (its part of the resolved table)
and the helpers of the section validators."""

from __future__ import annotations

from dataclasses import asdict, fields, is_dataclass
from typing import Any


def _plain(value: Any) -> Any:
    """A section's value as the resolved table holds it: sections and settings as tables, tuples
    as lists (what TOML and JSON give back), the rest as it is."""
    if isinstance(value, Section):
        return value.to_table()
    if is_dataclass(value) and not isinstance(value, type):
        return value.to_table() if hasattr(value, "to_table") else asdict(value)
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


def vectors(values: list[list[float]]) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(v) for v in values)


#: A field of a section that is derived on validation (built once and kept), not part of the
#: resolved table.
DERIVED = {"table": False}


class Section:
    """What every section shares: :meth:`to_table`, its part of the resolved table (every default
    filled in; an optional key left out when it is None), from which :attr:`Problem.hash` is
    computed and which ``run.json`` and export manifests record."""

    def to_table(self) -> dict[str, Any]:
        out = {}
        for f in fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            if value is not None and f.metadata.get("table", True):
                out[f.name] = _plain(value)
        return out
