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
