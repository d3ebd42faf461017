"""The documentation holds: the README is a front page whose paper map runs as written and whose
numbers are the committed reports'; every shell block of docs/ is run here with a short horizon
or marked illustrative (docs/development.md, "The documentation's blocks"); every committed report
is a page of the results gallery; no page cites a file outside the repository. (The Python blocks
run through sybil, docs/conftest.py.)"""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from qpbench.cli import main

ROOT = Path(__file__).resolve().parents[2]
DOCS = ROOT / "docs"
README = ROOT / "README.md"
#: what the tests append to a command that runs a problem: a short horizon, an output of their own
SHORT = ("--set", "time.duration=0.2")


def _paper_map() -> list[tuple[str, str, str, str]]:
    text = README.read_text()
    section = text[text.index("## Paper map") :]
    section = section[: section.index("\n## ", 3)]
    rows = [
        line for line in section.splitlines() if line.startswith("| ") and not line.startswith(("| paper", "| ---"))
    ]
    out = []
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split(" | ")]
        command = re.fullmatch(r"`([^`]+)`", cells[1])[1]
        out.append((cells[0], command, cells[2], cells[3]))
    return out


def _shell_blocks() -> list[tuple[str, int, str | None, list[str]]]:
    """``(page, index, mark, lines)`` of every bash block of docs/: ``mark`` is the text of the
    ``% illustrative:`` comment right above it, or None."""
    blocks = []
    for page in sorted(DOCS.glob("**/*.md")):
        lines = page.read_text().splitlines()
        k = 0
        for i, line in enumerate(lines):
            if line.startswith(("```bash", "```sh", "```console", "```shell")):
                end = lines.index("```", i + 1)
                above = lines[i - 1] if i else ""
                mark = above.split(":", 1)[1].strip() if above.startswith("% illustrative:") else None
                blocks.append((page.relative_to(DOCS).as_posix(), k, mark, lines[i + 1 : end]))
                k += 1
    return blocks


def _run(command: str, out: Path) -> int:
    """Run one documented command with a short horizon and its own output folder: ``qpbench``
    commands in this process, ``python -m`` ones in a subprocess from the checkout."""
    argv = shlex.split(command, comments=True)
    extra = [*SHORT, "--out", str(out)]
    if argv[0] == "qpbench":
        return main([*argv[1:], *extra, "--quiet"] if argv[1] in ("run", "robustness") else argv[1:])
    assert argv[:2] == ["python", "-m"], command
    return subprocess.run([sys.executable, *argv[1:], *extra], cwd=ROOT).returncode


def test_the_readme_is_a_front_page():
    text = README.read_text()
    assert len(text.splitlines()) <= 200
    for heading in ("## Quick starts", "## Backends", "## Paper map", "## Headline results", "## How to cite"):
        assert heading in text, heading
    assert len(_paper_map()) >= 8


@pytest.mark.parametrize("row", _paper_map(), ids=lambda row: row[0])
def test_the_paper_maps_numbers_are_the_committed_reports(row):
    _, _, expected, report = row
    if report == "–":
        return
    numbers = re.findall(r"`([-+0-9.e]+)`", expected)
    body = (ROOT / report.strip("`") / "report.md").read_text()
    assert numbers and all(n in body for n in numbers), (report, numbers)


@pytest.mark.slow  # whole runs with reports and figures (about a minute each at 0.2 s on a shared machine)
@pytest.mark.parametrize("command", list(dict.fromkeys(row[1] for row in _paper_map())))
def test_the_paper_maps_commands_run_as_written(command, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert _run(command, tmp_path / "out") == 0, command


def test_every_shell_block_is_run_or_marked():
    blocks = _shell_blocks()
    assert blocks
    for page, k, mark, lines in blocks:
        assert mark is None or mark, (page, k)  # a mark says why
        if mark is None:
            assert all(line.startswith(("qpbench ", "python -m ")) for line in lines if line.strip()), (page, k)


@pytest.mark.slow  # each block runs whole problems (at 0.2 s)
@pytest.mark.parametrize("block", [b for b in _shell_blocks() if b[2] is None], ids=lambda b: f"{b[0]}-{b[1]}")
def test_the_unmarked_shell_blocks_run(block, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for i, line in enumerate(line for line in block[3] if line.strip()):
        assert _run(line, tmp_path / f"out{i}") == 0, line


def test_every_committed_report_is_in_the_gallery():
    for report in sorted(ROOT.glob("reports/*/report.md")):
        page = DOCS / "gallery" / f"{report.parent.name}.md"
        assert page.is_file() and f"../../reports/{report.parent.name}/report.md" in page.read_text(), report


def test_no_page_cites_a_file_outside_the_repository():
    """No page, docstring, problem file or test cites the formulation page kept outside the
    repository (its derivation is docs/scheme.md); the CHANGELOG's history keeps its wording."""
    outside = "SCHEME" + ".md"  # (spelled so that this file does not cite it either)
    folders = ("qpbench", "docs", "problems", "solvers", "sweeps", "tests", "tools", "reports")
    paths = [README, ROOT / "ARCHITECTURE.md"]
    for folder in folders:
        paths += [p for p in (ROOT / folder).rglob("*") if p.suffix in {".py", ".md", ".toml", ".txt"}]
    citing = [str(p.relative_to(ROOT)) for p in paths if outside in p.read_text(errors="replace")]
    assert not citing, citing


def test_one_version_everywhere():
    """pyproject.toml, the installed metadata (qpbench.__version__), CITATION.cff and the README's
    citation name the same release."""
    import tomllib

    import yaml

    import qpbench

    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    citation = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    assert qpbench.__version__ == version == str(citation["version"])
    assert citation["cff-version"] and citation["authors"] and citation["title"].startswith("qpbench")
    assert f"Version {version}." in README.read_text()
