"""Every Python block of the documentation runs as a test (sybil), in a temporary folder, in the
order of its page (the blocks of a page share their names). A block preceded by the MyST comment
``% skip: next`` is run by a named test instead (docs/development.md, "The documentation's
blocks")."""

import pytest
from sybil import Sybil
from sybil.parsers.myst import PythonCodeBlockParser, SkipParser


@pytest.fixture
def _in_tmp_path(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)


pytest_collect_file = Sybil(
    parsers=[PythonCodeBlockParser(), SkipParser()],
    patterns=["*.md"],
    fixtures=["_in_tmp_path"],
).pytest()


def pytest_collection_modifyitems(items):
    """The blocks of a page run in its order and share its names: one xdist group per page, so
    that ``--dist loadgroup`` (pyproject.toml) keeps a page on one worker."""
    for item in items:
        if item.nodeid.startswith("docs/") and "::line:" in item.nodeid:  # (sybil's examples)
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::", 1)[0]))
