"""The built wheel installs anywhere: it holds the problems, robots and solver configurations,
and `qpbench run pentagram` works from it in a fresh virtual environment, outside the checkout
(no network: the wheel is installed with --no-deps over the running environment's packages)."""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
import tomllib
import venv
import zipfile
from pathlib import Path

import pytest

from qpbench.core.version import __version__

ROOT = Path(__file__).resolve().parents[2]


def _wheel(tmp_path: Path) -> Path:
    """The wheel of this version that `python -m build` left in dist/ (.ci/run), else one built
    here from the checkout (no build isolation: setuptools comes with the test extra)."""
    built = ROOT / "dist" / f"qpbench-{__version__}-py3-none-any.whl"
    if built.is_file():
        return built
    out = tmp_path / "dist"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out), str(ROOT)],
        check=True,
    )
    (wheel,) = out.glob("qpbench-*.whl")
    return wheel


@pytest.mark.slow  # builds the wheel, makes a venv and runs the pentagram for 0.2 s
def test_the_wheel_runs_the_pentagram_outside_the_checkout(tmp_path):
    wheel = _wheel(tmp_path)
    names = zipfile.ZipFile(wheel).namelist()
    for shipped in ("qpbench/problems/pentagram.toml", "qpbench/robots/ur5.toml", "qpbench/solvers/quick.toml"):
        assert shipped in names, shipped
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(system_site_packages=True, with_pip=True).create(env_dir)
    python = env_dir / "bin" / "python"
    purelib = subprocess.run(
        [python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    # the dependencies of the running environment (a venv of its own in CI), not its qpbench
    paths = dict.fromkeys(sysconfig.get_paths()[key] for key in ("purelib", "platlib"))
    Path(purelib, "running-environment.pth").write_text("\n".join(paths) + "\n")
    subprocess.run([python, "-m", "pip", "install", "--no-deps", "--no-index", "-q", str(wheel)], check=True)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    where = subprocess.run(
        [python, "-c", "import qpbench; print(qpbench.__file__)"], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert Path(where.stdout.strip()).is_relative_to(env_dir), where
    run = subprocess.run(
        [env_dir / "bin" / "qpbench", "run", "pentagram", "--set", "time.duration=0.2", "--out", "out", "--quiet"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    assert (tmp_path / "out" / "report.md").is_file()


def test_every_package_of_the_checkout_is_shipped():
    """``[tool.setuptools] packages`` lists every folder of ``qpbench/`` with an ``__init__.py``
    (the list is explicit: a package left out would be missing from the wheel, and the installed
    ``qpbench`` command with it)."""
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {
        ".".join(path.parent.relative_to(ROOT).parts)
        for path in (ROOT / "qpbench").rglob("__init__.py")
        if "__pycache__" not in path.parts
    }
    assert found - listed == set(), f"packages not shipped in the wheel: {sorted(found - listed)}"
