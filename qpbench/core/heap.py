"""Handing freed memory back to the operating system between the phases of a run.

A run frees large arrays as it goes (a rollout's arrays of every step once its records are made,
a figure once it is saved, a table's Arrow buffers once it is read into pandas), but the
allocators keep what they freed for later: glibc's ``malloc`` keeps freed chunks in its heap
once its mmap threshold has risen past an array's size (it rises to the largest array freed,
up to 32 MiB), and pyarrow's memory pool keeps its freed pages. The resident memory then counts
what the process no longer uses. :func:`release` hands it back: glibc's ``malloc_trim(0)``
(which returns every whole free page of its heaps, not only the top) and the pool's
``release_unused``. Where the C library is not glibc, only the pool's part applies.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
from collections.abc import Iterator
from contextlib import contextmanager

import pyarrow as pa


def _malloc_trim():
    """glibc's ``malloc_trim``, or None where the C library has none (musl, macOS, Windows)."""
    name = ctypes.util.find_library("c")
    try:
        return getattr(ctypes.CDLL(name), "malloc_trim", None) if name else None
    except OSError:
        return None


_TRIM = _malloc_trim()


def release(collect: bool = False) -> None:
    """Return the freed memory of glibc's heaps and of pyarrow's default pool to the operating
    system (about a millisecond); ``collect``: collect the unreachable reference cycles first (a
    closed matplotlib figure's, which reference counting does not free; a full collection scans
    every object the process holds, 0.1 s and more, unless inside :func:`frozen`)."""
    if collect:
        gc.collect()
    pa.default_memory_pool().release_unused()
    if _TRIM is not None:
        _TRIM(0)


def arrow_pool() -> str:
    """The name of pyarrow's default memory pool in this process (``system``, ``mimalloc`` or
    ``jemalloc``: what its Parquet reads and writes allocate from, recorded in ``run.json``)."""
    return pa.default_memory_pool().backend_name


@contextmanager
def frozen() -> Iterator[None]:
    """Inside, the objects alive on entry are left out of the garbage collector's scans
    (``gc.freeze``), so that :func:`release` with ``collect`` and the collector's own full
    collections scan only what was made since (a rollout's, a figure's objects, not the modules',
    pandas' and numba's): on the default run the collections fell from 1.5-1.7 s to 0.7-0.8 s of
    CPU. On exit they are scanned again (``gc.unfreeze``), unless objects were frozen already on
    entry (an enclosing :func:`frozen`, or the caller's own ``gc.freeze``): those stay as they were."""
    enclosed = gc.get_freeze_count() > 0
    gc.freeze()
    try:
        yield
    finally:
        if not enclosed:
            gc.unfreeze()
