"""Data files read without trusting them: ``.npz`` archives checked against a schema before any
array is read, and never unpickled.

:func:`read_npz` opens each member's ``.npy`` header first (:func:`numpy.lib.format.read_magic`
and ``read_array_header_1_0/2_0``) and compares its dtype and shape with the schema, so that a
header claiming 4.8e12 elements, an object array or a missing field is refused before a byte of
data is allocated; only then is the array read, with ``allow_pickle=False``. A file that does not
parse (truncated, not a zip archive) or does not fit raises :class:`DataFileError` naming the file
and the field: the caller decides whether to recompute or to refuse.

A schema maps each field to ``(kinds, shape)``: ``kinds`` the accepted numpy dtype kinds
(``"f"`` real floating, ``"i"`` signed integer, ``"b"`` boolean, ``"U"`` text), ``shape`` a tuple
of ints or of symbol names; every occurrence of a symbol must have the same length, and the
lengths found are returned with the arrays (:class:`NpzData`).
"""

from __future__ import annotations

import json
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

#: Default limit on the bytes one array of a data file may claim (1 GiB).
MAX_ARRAY_BYTES = 1 << 30

Shape = tuple[int | str, ...]
Schema = dict[str, tuple[str, Shape]]


class DataFileError(ValueError):
    """A data file that cannot be read or does not fit its schema."""


@dataclass
class NpzData:
    """The arrays of a checked ``.npz`` file and the symbol lengths of its schema."""

    arrays: dict[str, np.ndarray]
    sizes: dict[str, int]

    def __getitem__(self, name: str) -> np.ndarray:
        return self.arrays[name]

    def __contains__(self, name: str) -> bool:
        return name in self.arrays


def _header(handle) -> tuple[tuple[int, ...], np.dtype]:
    version = np.lib.format.read_magic(handle)
    if version == (1, 0):
        shape, _, dtype = np.lib.format.read_array_header_1_0(handle)
    elif version == (2, 0):
        shape, _, dtype = np.lib.format.read_array_header_2_0(handle)
    else:
        raise ValueError(f"unsupported .npy format version {version}")
    return tuple(int(n) for n in shape), np.dtype(dtype)


def _fit(name: str, shape: tuple[int, ...], dtype: np.dtype, kinds: str, spec: Shape, sizes: dict[str, int]) -> str:
    """What is wrong with a member of ``shape`` and ``dtype`` against ``(kinds, spec)`` (binding
    the symbols of ``spec`` in ``sizes``), or ``""``."""
    if dtype.hasobject or dtype.kind not in kinds:
        return f"field {name!r} has dtype {dtype}, expected kind {'/'.join(kinds)}"
    if len(shape) != len(spec):
        return f"field {name!r} has shape {shape}, expected {len(spec)} dimension(s)"
    for length, want in zip(shape, spec):
        if isinstance(want, int):
            if length != want:
                return f"field {name!r} has shape {shape}, expected {spec}"
        elif sizes.setdefault(want, length) != length:
            return f"field {name!r} has shape {shape}: its {want} is {length}, elsewhere {sizes[want]}"
    return ""


def read_npz(
    path: str | Path,
    schema: Schema,
    optional: Schema | None = None,
    sizes: dict[str, int] | None = None,
    max_bytes: int = MAX_ARRAY_BYTES,
) -> NpzData:
    """The arrays of the ``.npz`` file ``path``: every field of ``schema`` (required) and those of
    ``optional`` that are present, each checked against its dtype kinds and shape before it is
    read (``sizes`` fixes symbol lengths known in advance). A member not in either schema, or one
    claiming more than ``max_bytes``, is refused. Raises :class:`DataFileError`."""
    optional = optional or {}
    bound = dict(sizes or {})
    arrays: dict[str, np.ndarray] = {}
    try:
        with zipfile.ZipFile(path) as archive:
            members = {m[: -len(".npy")]: m for m in archive.namelist() if m.endswith(".npy")}
            unknown = sorted(set(archive.namelist()) - {f"{name}.npy" for name in (*schema, *optional)})
            if unknown:
                raise DataFileError(f"{path}: unexpected member {unknown[0]!r}")
            missing = sorted(set(schema) - set(members))
            if missing:
                raise DataFileError(f"{path}: field {missing[0]!r} is missing")
            for name, (kinds, spec) in {**schema, **optional}.items():
                if name not in members:
                    continue
                with archive.open(members[name]) as handle:
                    shape, dtype = _header(handle)
                    claimed = int(np.prod(shape, dtype=object)) * dtype.itemsize
                    if claimed > max_bytes:
                        raise DataFileError(
                            f"{path}: field {name!r} claims shape {shape} ({claimed:.3g} bytes), more than "
                            f"the {max_bytes:.3g} a field may hold"
                        )
                    wrong = _fit(name, shape, dtype, kinds, spec, bound)
                    if wrong:
                        raise DataFileError(f"{path}: {wrong}")
                with archive.open(members[name]) as handle:
                    array = np.lib.format.read_array(handle, allow_pickle=False)
                if array.shape != shape:
                    raise DataFileError(f"{path}: field {name!r} is truncated")
                arrays[name] = array
    except DataFileError:
        raise
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error, RuntimeError) as exc:
        raise DataFileError(f"{path}: not a readable .npz file ({type(exc).__name__}: {exc})") from None
    return NpzData(arrays, bound)


def json_field(data: NpzData, name: str = "fields") -> Any:
    """The JSON document stored as the 0-d text array ``name`` of ``data``."""
    try:
        return json.loads(str(data[name][()]))
    except (ValueError, KeyError, RecursionError) as exc:
        raise DataFileError(f"field {name!r} is not JSON ({exc})") from None


def text_array(document: Any) -> np.ndarray:
    """A JSON-serialisable ``document`` as a 0-d text array (the inverse of :func:`json_field`)."""
    return np.array(json.dumps(document, sort_keys=True, default=_plain))


def _plain(value: Any) -> Any:
    """numpy scalars and arrays as Python numbers and lists; anything else as its text."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)
