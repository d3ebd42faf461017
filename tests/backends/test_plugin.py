"""A third-party backend, installed as a package, is found by name everywhere with no change to
qpbench: `qpbench list`, `qpbench run --solvers`, and `pytest --qpbench-backend` (the
conformance plugin)."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

PLUGIN = Path(__file__).resolve().parents[1] / "fixtures" / "example_plugin"


@pytest.fixture(scope="module")
def plugin_env(tmp_path_factory):
    """The example plugin installed with pip into a private target directory (no index)."""
    work = tmp_path_factory.mktemp("plugin")
    source = work / "src"
    shutil.copytree(PLUGIN, source)
    target = work / "site"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "--quiet",
            "--no-deps",
            "--no-index",
            "--no-build-isolation",
            "--target",
            str(target),
            str(source),
        ],
        check=True,
    )
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(target), env.get("PYTHONPATH", "")])
    return work, env


def run(args, env, cwd):
    return subprocess.run([sys.executable, *args], env=env, cwd=cwd, capture_output=True, text=True)


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_listed_and_usable_by_name(plugin_env):
    work, env = plugin_env
    listed = run(["-m", "qpbench.cli", "list"], env, work)
    assert listed.returncode == 0, listed.stderr
    assert "example-nullspace" in listed.stdout and "qpbench_example_plugin:NullSpaceBackend" in listed.stdout
    out = work / "report"
    ran = run(
        [
            "-m",
            "qpbench.cli",
            "run",
            "three-axis-circle",
            "--solvers",
            "exact,example-nullspace",
            "--set",
            "time.duration=0.3",
            "--out",
            str(out),
            "--quiet",
        ],
        env,
        work,
    )
    assert ran.returncode == 0, ran.stderr
    summary = (out / "summary.csv").read_text()
    assert "example-nullspace,solved" in summary


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_conformance_plugin_checks_it(plugin_env):
    work, env = plugin_env
    result = run(
        [
            "-m",
            "pytest",
            "-q",
            "-p",
            "no:cacheprovider",
            "--qpbench-backend",
            "example-nullspace",
            "--qpbench-steps",
            "120",
        ],
        env,
        work,
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-2000:]
    assert "passed" in result.stdout and "failed" not in result.stdout.splitlines()[-1]
    # every standard check ran on it: 3 problems x 2 agreement checks + 3 input checks
    assert "9 passed" in result.stdout.splitlines()[-1]


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_conformance_plugin_fails_a_wrong_backend(plugin_env, tmp_path):
    """The plugin's checks can fail: a backend that solves a slightly different QP is caught."""
    work, env = plugin_env
    bad = tmp_path / "bad"
    (bad / "badsolver").mkdir(parents=True)
    (bad / "badsolver" / "__init__.py").write_text(
        "import numpy as np\n"
        "from qpbench.backends.exact import ExactCholesky\n"
        "class Biased(ExactCholesky):\n"
        "    name = 'biased'\n"
        "    def solve(self, qp, prepared=None):\n"
        "        sol = super().solve(qp, prepared)\n"
        "        sol.x = sol.x + 1e-3\n"
        "        return sol\n"
    )
    dist = bad / "badsolver-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: badsolver\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[qpbench.backends]\nbiased = badsolver:Biased\n")
    env = dict(env)
    env["PYTHONPATH"] = os.pathsep.join([str(bad), env["PYTHONPATH"]])
    result = run(
        ["-m", "pytest", "-q", "-p", "no:cacheprovider", "--qpbench-backend", "biased", "--qpbench-steps", "60"],
        env,
        work,
    )
    assert result.returncode == 1
    assert "primal error" in result.stdout and "6 failed" in result.stdout.splitlines()[-1]
