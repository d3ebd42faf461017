"""The library's public names at the top level of ``qpbench`` (imported on first use), and the
library example of docs/library.md, run as it is written."""

import contextlib
import importlib
import io
import re
import subprocess
import sys
from pathlib import Path

import pytest

import qpbench

LIBRARY_PAGE = Path(__file__).resolve().parents[2] / "docs" / "library.md"  # the library page


def test_public_names_are_the_defining_modules_objects():
    for name, module in qpbench._LAZY.items():
        assert name in qpbench.__all__ and name in dir(qpbench)
        assert getattr(qpbench, name) is getattr(importlib.import_module(module), name), name
    for name in qpbench.__all__:
        assert hasattr(qpbench, name), name
    assert callable(qpbench.run) and callable(qpbench.create_backend) and callable(qpbench.load_problem)
    for internal, module in qpbench._MOVED.items():  # under their layer's name, the old name warns
        assert internal not in qpbench.__all__ and internal not in dir(qpbench), internal
        with pytest.warns(DeprecationWarning, match=f"use {module}.{internal}"):
            assert getattr(qpbench, internal) is getattr(importlib.import_module(module), internal)


def test_import_stays_cheap():
    """``import qpbench`` loads none of the modules behind the lazy names (nor pinocchio)."""
    code = "import sys, qpbench; print(sorted(m for m in sys.modules if m.startswith(('qpbench', 'pinocchio'))))"
    loaded = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    for module in set(qpbench._LAZY.values()) | {"pinocchio"}:
        assert f"'{module}'" not in loaded, loaded


def test_readme_library_example_runs(tmp_path, monkeypatch):
    text = LIBRARY_PAGE.read_text()
    section = text[text.index("## Using it as a library") :]
    code = re.search(r"```python\n(.*?)```", section, re.S)[1]
    monkeypatch.chdir(tmp_path)
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        exec(compile(code, "docs/library.md (library example)", "exec"), {})
    lines = printed.getvalue().splitlines()
    # what the page's comments say each print shows
    expected = [m[1] for m in re.finditer(r"print\(.*\)  # (.*?)(?: \(m\))?$", code, re.M)]
    assert lines == expected
    assert (tmp_path / "pentagram-qps" / "manifest.json").is_file()
