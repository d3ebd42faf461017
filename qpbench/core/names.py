"""Names that become paths: the names of problems and sweeps are parts of default output
directories (``reports/<problem>/``, ``reports/sweep-<name>/``) and of cache entries
(``<cache>/sequences/<problem>-<hash>-<steps>.npz``), so a name must be one plain path component.

A safe name (:data:`SAFE_NAME`) is letters, digits, ``.``, ``_`` and ``-``, not ``.`` or ``..``:
it cannot hold a separator, climb out of a folder, be absolute, or hold characters some file
systems refuse. :func:`path_under` joins such parts to a folder and checks that the result,
resolved (symbolic links followed), is still inside it.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from qpbench.core.errors import QPBenchError

#: One plain path component: letters, digits, ``.``, ``_``, ``-`` (and not ``.`` or ``..``).
SAFE_NAME = re.compile(r"[A-Za-z0-9._-]+")


class UnsafePathError(QPBenchError):
    """A path built from a name would leave the folder it belongs in."""


def name_problem(name: object) -> str | None:
    """Why ``name`` is not a safe name (:data:`SAFE_NAME`), or None when it is."""
    if not isinstance(name, str) or not name:
        return "must be a non-empty string"
    if name in (".", "..") or SAFE_NAME.fullmatch(name) is None:
        return (
            f"{name!r} is not a safe name: it becomes a folder or file name, so it may hold only letters, "
            "digits, '.', '_' and '-' (no '/', no spaces), and may not be '.' or '..'"
        )
    return None


def path_under(root: str | os.PathLike, *parts: str) -> Path:
    """``root / parts...``, after checking that it resolves to a path inside ``root`` (resolved
    too); raises :class:`UnsafePathError` naming both otherwise."""
    base = Path(root).resolve()
    path = base.joinpath(*parts).resolve()
    if path == base or base not in path.parents:
        raise UnsafePathError(
            f"{Path(root).joinpath(*parts)}: resolves to {path}, outside {base}; a name used as a path must be "
            "one plain folder or file name"
        )
    return path
