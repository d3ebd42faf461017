"""Compiled kernels: how qpbench uses numba.

The closed loop solves tens of thousands of small QPs; at the paper's sizes (8 arms, 48 joints)
every numpy call costs about as much as the arithmetic it does. The per-step loops over arms and
joints (the team's Jacobian algebra, the QP assembly, the structured solve, the KKT products of
the dynamic solvers) are therefore compiled with numba, each written as the plain loops of the
formula its docstring gives. Compiled code is cached on disk (``cache=True``) in the user's cache
folder, ``$QPBENCH_CACHE/numba`` or the platform's (``~/.cache/qpbench/numba``;
:mod:`qpbench.core.cachedirs`, which sets ``NUMBA_CACHE_DIR`` before numba is imported unless the
user set it), never beside the sources in ``site-packages`` or a checkout, so only the first run
on a machine pays for the compilation; ``NUMBA_DISABLE_JIT=1`` runs the same functions as Python,
for debugging.

numba invalidates a cached kernel when the file that defines it changes, but not when a kernel
it calls from another file does (a documented limitation of its cache), which would leave a
stale copy of the callee in the caller's cache. So at import, when any of qpbench's sources has
changed since the cache was written, every cached kernel of the package is dropped
(:func:`drop_stale_cache`) and compiled afresh on first use.

A kernel that runs every step takes the constants and buffers of its run as one argument, a
*workspace* (a ``numba`` structref, :class:`WorkspaceType`: a record of named fields, typed once
when the workspace is made), and the arrays of the step as the others: numba's dispatch costs
about 0.07 us per argument on each call, and a record of named fields reads as the formula.

Kernels compile lazily, on their first call (no signatures are given), so a run compiles only
the kernels it calls; each compilation is counted (:class:`CompileClock`, reported by
:func:`qpbench.core.compile_clock.compile_record` into a run's ``run.json``).

numba compiles a kernel once per type of its arguments, and an array's type includes its layout
and whether it is read-only: a kernel handed a frozen snapshot's (read-only) array by one caller
and a writable one by another compiles twice, seconds for the larger ones. So every caller hands
a kernel's input arrays in one form: what a frozen snapshot gives read-only stays read-only
(:func:`read_only`, a view, no copy, where a caller holds a writable array), what the closed loop
keeps writable (its state) stays writable (:func:`writable`), and row-major throughout.

Division follows numpy (``error_model="numpy"``: ``x / 0`` is ``inf`` or ``nan``, not an
exception), so the kernels report a singular block through their return value, as the numpy
code they replace did.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import numba
from numba.core import event, types
from numba.core.caching import UserProvidedCacheLocator
from numba.experimental import structref

from qpbench.core.compile_clock import TOTALS

F = TypeVar("F", bound=Callable)

#: the marker, in the package's own ``__pycache__``, of the sources the cached kernels came from
MARKER = "numba-sources.sha256"


def kernel(function: F) -> F:
    """``function`` compiled in nopython mode, cached on disk, releasing the GIL."""
    return numba.njit(cache=True, nogil=True, error_model="numpy")(function)


def inline_kernel(function: F) -> F:
    """:func:`kernel` inlined into its compiled callers (numba's ``inline="always"``): for a
    helper called in a caller's inner loop with its arguments grouped in tuples, whose packing and
    unpacking (and the references it takes) the inlining removes."""
    return numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")(function)


def reduction_kernel(function: F) -> F:
    """:func:`kernel` allowed to reassociate floating-point sums (LLVM's ``reassoc`` flag alone,
    so that a reduction loop is vectorised): for sums whose value does not depend on the order,
    such as a sum of zeros and NaNs. NaN and inf keep their IEEE meaning (no ``nnan``/``ninf``)."""
    return numba.njit(cache=True, nogil=True, error_model="numpy", fastmath={"reassoc"})(function)


def read_only(array):
    """``array`` itself when it is read-only, else a read-only view of it (no copy). numba types an
    array's writability as part of its type and compiles a kernel once per type, so a kernel
    whose input is read-only from one caller (a frozen :class:`~qpbench.core.qp.QPSnapshot`'s
    array) and writable from another (a snapshot made by hand, a fallback array) compiles twice,
    seconds for the larger kernels: such inputs are passed through this, so that they reach the
    kernel as the frozen snapshot's do."""
    if not array.flags.writeable:
        return array
    view = array.view()
    view.flags.writeable = False
    return view


def writable(array):
    """``array`` itself when it is writable, else a copy: :func:`read_only`'s counterpart, for a
    kernel's input that is writable in the closed loop (the state it advances) and read-only
    only where a caller hands it a frozen record."""
    return array if array.flags.writeable else array.copy()


class WorkspaceType(types.StructRef):
    """The numba type of a workspace: a record whose fields are typed by the values it is made
    with (literal values as their plain type). Each workspace subclasses it (registered with
    ``numba.experimental.structref.register``) for its proxy class (:class:`Workspace`,
    :func:`define_workspace`)."""

    def preprocess_fields(self, fields):
        return tuple((name, types.unliteral(kind)) for name, kind in fields)


class Workspace(structref.StructRefProxy):
    """A workspace as Python sees it: made from its field values in the order of
    :attr:`FIELDS` (``Workspace(*values)``), read-only, its fields readable from Python too (the
    values it was made with), so that a kernel run as Python (``NUMBA_DISABLE_JIT=1``, or its
    ``py_func``) reads the same record; with the JIT disabled it is that plain record only.

    It is made by a compiled, cached constructor (:func:`define_workspace`): numba's own
    constructor of a structref is compiled afresh in every process (seconds). It pickles as its
    field values (a backend or a builder that holds one can be sent to another process)."""

    #: the names of the fields, in the order the constructor takes them
    FIELDS: tuple[str, ...] = ()
    _construct: Callable

    def __new__(cls, *values):
        if len(values) != len(cls.FIELDS):
            raise TypeError(f"{cls.__name__} takes {len(cls.FIELDS)} values ({', '.join(cls.FIELDS)})")
        self = object.__new__(cls) if numba.config.DISABLE_JIT else cls._construct(*values)
        self.__dict__.update(zip(cls.FIELDS, values))
        return self

    def __reduce__(self):
        """Pickled (and copied) as its field values: made again from them."""
        return type(self), tuple(self.__dict__[name] for name in self.FIELDS)


def define_workspace(proxy: type[Workspace], type_class: type[WorkspaceType], construct: Callable) -> None:
    """Bind a workspace's proxy class to its numba type (registered with
    ``structref.register``) over the fields :attr:`Workspace.FIELDS`; ``construct`` is a
    :func:`kernel` that takes the fields' values and returns ``proxy(*values)`` (compiled there,
    so cached on disk like every kernel)."""
    structref.define_proxy(proxy, type_class, list(proxy.FIELDS))
    proxy._construct = staticmethod(construct)


class CompileClock(event.Listener):
    """Counts numba's compilations (its ``numba:compile`` events) into
    :data:`qpbench.core.compile_clock.TOTALS`: the wall and CPU time of the outermost ones (a callee
    compiled inside its caller's compilation is part of it) and the number of all. numba
    compiles under its global compiler lock, so the events of one process never interleave."""

    def __init__(self) -> None:
        self._start = self._cpu = 0.0

    def on_start(self, event) -> None:
        if TOTALS["depth"] == 0:
            self._start, self._cpu = time.perf_counter(), time.thread_time()
        TOTALS["depth"] += 1

    def on_end(self, event) -> None:
        TOTALS["depth"] -= 1
        TOTALS["kernels"] += 1
        if TOTALS["depth"] == 0:
            TOTALS["seconds"] += time.perf_counter() - self._start
            TOTALS["cpu_seconds"] += time.thread_time() - self._cpu


event.register("numba:compile", CompileClock())


def compiler_version() -> str:
    """``numba X.Y.Z``: for the version records of the backends whose solve is compiled."""
    return f"numba {numba.__version__}"


def sources_fingerprint(package: Path) -> str:
    """A digest of the name, size and modification time of every ``.py`` file under
    ``package``: it changes whenever one of them does."""
    digest = hashlib.sha256()
    for path in sorted(package.rglob("*.py")):
        stat = path.stat()
        digest.update(f"{path.relative_to(package).as_posix()}:{stat.st_size}:{stat.st_mtime_ns}\n".encode())
    return digest.hexdigest()


def cache_folders(package: Path) -> tuple[Path, list[Path]]:
    """Where numba caches the kernels of ``package``: the folder of the marker
    (:data:`MARKER`) and the folders of the cache files of each of its directories. With a
    cache folder (``numba.config.CACHE_DIR``, set by :mod:`qpbench.core.cachedirs`), numba keeps a
    directory's kernels in ``CACHE_DIR/<name>_<sha1 of its path>`` (its
    ``UserProvidedCacheLocator``); without one, in each directory's ``__pycache__``."""
    directories = sorted({path.parent for path in package.rglob("*.py")} | {package})
    root = numba.config.CACHE_DIR
    if not root:
        return package / "__pycache__", [d / "__pycache__" for d in directories]
    folder = Path(root)
    subpath = UserProvidedCacheLocator.get_suitable_cache_subpath
    return folder / subpath(str(package / "__init__.py")), [
        folder / subpath(str(d / "__init__.py")) for d in directories
    ]


def drop_stale_cache(package: Path) -> bool:
    """Delete numba's cache files (``*.nbi``, ``*.nbc``) of ``package`` (in the folders of
    :func:`cache_folders`) unless they were written for its current sources, and record the
    sources they will be written for. Returns whether anything was dropped. A cache folder
    that cannot be written (numba then does not cache there either) is left alone."""
    marker_folder, folders = cache_folders(package)
    marker = marker_folder / MARKER
    fingerprint = sources_fingerprint(package)
    try:
        if marker.read_text() == fingerprint:
            return False
    except OSError:
        pass
    try:
        stale = [path for folder in folders for pattern in ("*.nbi", "*.nbc") for path in folder.glob(pattern)]
        for path in stale:
            path.unlink(missing_ok=True)
        marker.parent.mkdir(parents=True, exist_ok=True)
        handle, temporary = tempfile.mkstemp(dir=marker.parent, prefix=MARKER, suffix=".tmp")
        with os.fdopen(handle, "w") as out:
            out.write(fingerprint)
        os.replace(temporary, marker)
    except OSError:
        return False
    return bool(stale)


drop_stale_cache(Path(__file__).resolve().parent.parent)
