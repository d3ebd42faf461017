"""The checker every section of a problem file validates itself through.

Each typed accessor reads one field of the raw table (as parsed from TOML) and raises
:class:`~qpbench.core.errors.ProblemFileError` naming the file and the field (``section.key``)
with what is wrong and what it must be.
"""

from __future__ import annotations

import math
from typing import Any

from qpbench.core.errors import ProblemFileError


class Checker:
    """Typed access to a raw problem table, raising :class:`ProblemFileError` with file and field;
    ``check_memory``: whether the sections check that a run fits in memory
    (:func:`qpbench.core.resources.check_problem_memory`; not for a problem that already ran)."""

    def __init__(
        self, source: str, data: dict[str, Any], check_memory: bool = True, sections: dict[str, set[str]] | None = None
    ) -> None:
        self.source = source
        self.data = data
        self.check_memory = check_memory
        self.sections = {} if sections is None else sections  # each section's known keys

    def fail(self, field: str | None, message: str) -> None:
        raise ProblemFileError(self.source, field, message)

    def table(self, name: str) -> dict[str, Any]:
        value = self.data.get(name, {})
        if not isinstance(value, dict):
            self.fail(name, f"must be a table ([{name}]), got {type(value).__name__}")
        unknown = set(value) - self.sections.get(name, set(value))
        if unknown:
            self.fail(
                f"{name}.{sorted(unknown)[0]}", f"unknown key; known keys of [{name}]: {sorted(self.sections[name])}"
            )
        return value

    def number(
        self,
        section: str,
        key: str,
        default: float | None = None,
        *,
        minimum: float | None = 0.0,
        positive: bool = False,
    ) -> float:
        field = f"{section}.{key}"
        value = self.data.get(section, {}).get(key, default)
        if value is None:
            self.fail(field, "is required")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            self.fail(field, f"must be a finite number, got {value!r}")
        if positive and value <= 0:
            self.fail(field, f"must be positive, got {value!r}")
        if minimum is not None and value < minimum:
            self.fail(
                field,
                f"must be non-negative, got {value!r}" if minimum == 0 else f"must be >= {minimum}, got {value!r}",
            )
        return float(value)

    def integer(
        self,
        section: str | None,
        key: str,
        default: int | None = None,
        *,
        minimum: int = 0,
        maximum: int | None = None,
        why: str = "",
    ) -> int:
        """An integer field in ``[minimum, maximum]``; ``why`` says in the error where the
        maximum comes from."""
        where = self.data if section is None else self.data.get(section, {})
        field = key if section is None else f"{section}.{key}"
        value = where.get(key, default)
        if value is None:
            self.fail(field, "is required")
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(field, f"must be an integer, got {value!r}")
        if value < minimum:
            self.fail(field, f"must be >= {minimum}, got {value!r}")
        if maximum is not None and value > maximum:
            self.fail(field, f"must be at most {maximum}{f' ({why})' if why else ''}, got {value!r}")
        return int(value)

    def choice(self, section: str, key: str, options: tuple[str, ...], default: str | None = None) -> str:
        value = self.data.get(section, {}).get(key, default)
        if value not in options:
            self.fail(f"{section}.{key}", f"must be one of {list(options)}, got {value!r}")
        return str(value)

    def vector(self, field: str, value: Any, length: int) -> list[float]:
        if (
            not isinstance(value, list)
            or len(value) != length
            or any(isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) for v in value)
        ):
            shape = f"a list of {len(value)} items" if isinstance(value, list) else repr(value)
            self.fail(field, f"must be a list of {length} finite numbers, got {shape}")
        return [float(v) for v in value]

    def vectors(self, field: str, value: Any, count: int, lengths: list[int] | int) -> list[list[float]]:
        if not isinstance(value, list) or len(value) != count:
            got = f"{len(value)} entries" if isinstance(value, list) else repr(value)
            self.fail(field, f"must be a list of {count} entries (one per arm), got {got}")
        sizes = lengths if isinstance(lengths, list) else [lengths] * count
        return [self.vector(f"{field}[{k + 1}]", v, sizes[k]) for k, v in enumerate(value)]
