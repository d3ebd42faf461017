"""The guard against numba's cache keeping a stale copy of a kernel called from another file;
the array helpers that keep a kernel to one compilation for its callers."""

import numba
import numpy as np
from numba.core.caching import UserProvidedCacheLocator

from qpbench.core._jit import MARKER, cache_folders, drop_stale_cache, read_only, sources_fingerprint, writable


def _cached(package, name):
    path = package / "__pycache__" / name
    path.parent.mkdir(exist_ok=True)
    path.write_bytes(b"compiled")
    return path


def test_the_cache_goes_when_any_source_changes_and_stays_otherwise(tmp_path, monkeypatch):
    monkeypatch.setattr(numba.config, "CACHE_DIR", "")  # numba's in-tree cache: each __pycache__
    package = tmp_path / "pkg"
    (package / "sub").mkdir(parents=True)
    caller, callee = package / "caller.py", package / "sub" / "callee.py"
    caller.write_text("x = 1\n")
    callee.write_text("y = 2\n")
    first = _cached(package, "caller.step-10.py311.nbi")
    assert drop_stale_cache(package)  # no record of the sources: dropped
    assert not first.exists()
    assert (package / "__pycache__" / MARKER).read_text() == sources_fingerprint(package)
    kept = _cached(package, "caller.step-10.py311.nbi"), _cached(package / "sub", "callee.f-3.py311.1.nbc")
    assert not drop_stale_cache(package)  # same sources: the new cache stays
    assert all(path.exists() for path in kept)
    callee.write_text("y = 3  # another callee\n")  # only the other file changes
    assert drop_stale_cache(package)
    assert not any(path.exists() for path in kept)
    unrelated = package / "__pycache__" / "caller.cpython-311.pyc"
    unrelated.write_bytes(b"bytecode")
    callee.write_text("y = 4\n")
    drop_stale_cache(package)
    assert unrelated.exists()  # only numba's files go


def test_with_a_cache_folder_the_stale_kernels_go_from_there(tmp_path, monkeypatch):
    """With NUMBA_CACHE_DIR (qpbench.core.cachedirs sets it), numba keeps a directory's kernels in
    CACHE_DIR/<name>_<sha1 of its path>: those are the files dropped, and the marker is there."""
    cache = tmp_path / "cache"
    monkeypatch.setattr(numba.config, "CACHE_DIR", str(cache))
    package = tmp_path / "pkg"
    (package / "sub").mkdir(parents=True)
    (package / "a.py").write_text("x = 1\n")
    (package / "sub" / "b.py").write_text("y = 1\n")
    marker_folder, folders = cache_folders(package)
    where = {f.name for f in folders}
    subpath = UserProvidedCacheLocator.get_suitable_cache_subpath
    assert where == {subpath(str(package / "a.py")), subpath(str(package / "sub" / "b.py"))}
    assert marker_folder == cache / subpath(str(package / "a.py"))
    kernels = [cache / subpath(str(package / "sub" / "b.py")) / "b.f-1.py311.nbi", marker_folder / "a.g-1.py311.1.nbc"]
    for path in kernels:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"compiled")
    assert drop_stale_cache(package) and not any(path.exists() for path in kernels)
    assert (marker_folder / MARKER).read_text() == sources_fingerprint(package)
    assert not (package / "__pycache__").exists()  # nothing written beside the sources
    kernels[0].write_bytes(b"compiled again")
    assert not drop_stale_cache(package) and kernels[0].exists()


def test_read_only_and_writable_hand_kernels_one_type():
    """read_only gives a frozen array itself and a writable one as a read-only view of the same
    memory (the caller's array stays writable); writable gives a writable array itself and a
    frozen one as a copy. A kernel called through read_only with both compiles once."""
    frozen, free = np.arange(3.0), np.arange(3.0)
    frozen.flags.writeable = False
    assert read_only(frozen) is frozen
    view = read_only(free)
    assert not view.flags.writeable and np.shares_memory(view, free) and free.flags.writeable
    assert writable(free) is free
    copy = writable(frozen)
    assert copy.flags.writeable and not np.shares_memory(copy, frozen) and np.array_equal(copy, frozen)

    @numba.njit
    def total(x):
        return x.sum()

    assert total(read_only(free)) == total(read_only(frozen)) == 3.0
    assert len(total.signatures) == 1
    total(free)  # without it: a second compilation for the writable type
    assert len(total.signatures) == 2
