"""Every ``qpbench.x.y`` name the documentation, the shipped problem, solver and sweep files and the
committed reports cite exists: a module, or an attribute of one. A module moved without its
citations being updated fails here with the file and the name. (The changelog keeps the names
of its time.)"""

from __future__ import annotations

import importlib
import re
import warnings
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: the files whose citations must resolve (globs from the repository's root)
CITING = ("README.md", "ARCHITECTURE.md", "docs/**/*.md", "problems/*.toml", "sweeps/*.toml", "qpbench/solvers/*.toml")
NAME = re.compile(r"\bqpbench(?:\.[A-Za-z_][A-Za-z0-9_]*)+")
#: file suffixes a match may end on (``qpbench.toml`` is a file, not a module)
FILE_SUFFIXES = (".toml", ".md", ".py", ".csv", ".json", ".png", ".parquet", ".txt", ".yaml", ".cff")


def resolves(name: str) -> bool:
    """Whether ``name`` is a module of qpbench or an attribute reached from the longest importable
    prefix of it."""
    parts = name.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        with warnings.catch_warnings():  # (a deprecated name still resolves)
            warnings.simplefilter("ignore", DeprecationWarning)
            for part in parts[i:]:
                if not hasattr(obj, part):
                    return False
                obj = getattr(obj, part)
        return True
    return False


def cited(paths) -> list[tuple[str, str]]:
    """The (file, name) pairs of every qpbench name cited in ``paths`` that does not resolve."""
    missing = []
    for path in paths:
        for name in sorted(set(NAME.findall(path.read_text(errors="replace")))):
            if not name.endswith(FILE_SUFFIXES) and not resolves(name):
                missing.append((str(path.relative_to(ROOT)), name))
    return missing


def test_the_documentation_cites_names_that_exist():
    paths = sorted({p for pattern in CITING for p in ROOT.glob(pattern)})
    assert len(paths) > 20
    assert cited(paths) == []


def test_a_moved_name_is_found():
    assert resolves("qpbench.analysis.metrics.SOLUTION_TOLERANCE") and resolves("qpbench.engine")
    assert not resolves("qpbench.accuracy") and not resolves("qpbench.analysis.metrics.no_such_name")


@pytest.mark.parametrize("report", sorted((ROOT / "reports").glob("**/*.md")), ids=lambda p: str(p.relative_to(ROOT)))
def test_committed_reports_cite_names_that_exist(report):
    assert cited([report]) == [], f"{report.parent}: regenerate it with the command its report names"
