"""docs/qpbenchmark.md as printed: the 20-line consumer of an export runs against the stored
reference, and the documented qpbenchmark command writes qpbenchmark's results and report."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from qpbench.cli import main

DOC = Path(__file__).resolve().parents[2] / "docs" / "qpbenchmark.md"


def block(heading: str, language: str) -> str:
    """The first ``language`` code block after ``heading`` in docs/qpbenchmark.md."""
    section = DOC.read_text().split(heading, 1)[1]
    return re.search(rf"```{language}\n(.*?)```", section, re.S).group(1)


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    out = tmp_path_factory.mktemp("export") / "seq"
    assert main(["export", "pentagram-limited", "--out", str(out), "--steps", "3", "--quiet"]) == 0
    return out


def test_the_consumer_runs_as_printed(export, tmp_path):
    code = block("## Use these QPs elsewhere", "python")
    assert len([line for line in code.splitlines() if line.strip()]) <= 20
    (tmp_path / "consume.py").write_text(code)
    result = subprocess.run(
        [sys.executable, "consume.py", str(export), "quadprog"], cwd=tmp_path, capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr
    match = re.fullmatch(r"pentagram-limited: 4 steps, worst relative error (\S+) \(quadprog\)\n", result.stdout)
    assert match, result.stdout
    # quadprog is an exact active-set method; the reference is certified to 1e-9 (its KKT check), and
    # the conformance suite holds quadprog to 1e-6 on these sequences
    assert float(match.group(1)) <= 1e-6


@pytest.mark.slow  # qpbenchmark runs every solver it knows in three settings groups (about 45 s here)
def test_the_documented_qpbenchmark_command_runs(tmp_path):
    pytest.importorskip("qpbenchmark")
    commands = block("## The export as a qpbenchmark test set", "bash")
    commands = commands.replace("--steps 200", "--steps 3").replace("--author NAME", "--author qpbench")
    shim = tmp_path / "bin"
    shim.mkdir()  # the console script pip installs with qpbenchmark, for this interpreter
    (shim / "qpbenchmark").write_text(f"#!{sys.executable}\nfrom qpbenchmark.benchmark import main\nmain()\n")
    (shim / "qpbenchmark").chmod(0o755)
    env = dict(os.environ, PATH=f"{shim}{os.pathsep}{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}")
    result = subprocess.run(["bash", "-e", "-c", commands], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-2000:]
    assert (tmp_path / "seq" / "results.csv").is_file()
    report = (tmp_path / "seq" / "qpbench_sequence.md").read_text()
    assert "pentagram-limited" in report and "Success rate" in report
