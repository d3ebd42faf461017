"""The guard against numba's cache keeping a stale copy of a kernel called from another file."""

from qpbench.core._jit import MARKER, drop_stale_cache, sources_fingerprint


def _cached(package, name):
    path = package / "__pycache__" / name
    path.parent.mkdir(exist_ok=True)
    path.write_bytes(b"compiled")
    return path


def test_the_cache_goes_when_any_source_changes_and_stays_otherwise(tmp_path):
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
