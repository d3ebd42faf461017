"""A solver named by its code on the command line (``file.py:Name``, ``package.module:Name``;
qpbench.backends.plugins): the one-function template of docs/plugins.md runs in ``qpbench run``
and passes conformance, a sign-flipped variant fails it, and code named in a data file is refused."""

import re
import textwrap
from pathlib import Path

import numpy as np
import pytest

from qpbench.apps.testing import conformance as suite
from qpbench.apps.testing.runner import FAILED, PASSED, run_conformance
from qpbench.backends import create_backend
from qpbench.backends.plugins import PluginError, is_code, load_plugin
from qpbench.cli import main
from qpbench.core.qp import QPSnapshot
from qpbench.engine.solver_config import load_solver_config, resolve_solvers

DOC = Path(__file__).resolve().parents[2] / "docs" / "plugins.md"


def template() -> str:
    """The code block of docs/plugins.md's "A solver in one function", as printed."""
    section = DOC.read_text().split("## A solver in one function", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


@pytest.fixture
def plugin(tmp_path):
    path = tmp_path / "quadprog_solve.py"
    path.write_text(template())
    return path


def test_the_template_is_about_fifteen_lines_of_code():
    code = [line for line in template().splitlines() if line.strip() and not line.lstrip().startswith(("#", '"""'))]
    assert len(code) <= 22, len(code)


def test_the_template_runs_in_qpbench_run(plugin, tmp_path, capsys):
    out = tmp_path / "run"
    code = main(
        ["run", "point-to-point-limited", "--solvers", f"{plugin}:solve,exact", "--mode", "open-loop", "--steps", "20"]
        + ["--set", "time.duration=0.1", "--out", str(out), "--quiet", "--no-cache"]
    )
    printed = capsys.readouterr().out
    assert code == 0, printed
    row = next(line for line in printed.splitlines() if line.strip().startswith("quadprog_solve.py:solve"))
    assert row.split()[1] == "1"  # success rate 1 on every step (an exact active-set solver)
    assert "(warm)" not in row  # solve.warm_start = False: run once
    assert "quadprog_solve.py:solve (file quadprog_solve.py sha256:" in (out / "run.json").read_text()


def _conformance(name: str):
    """The suite over one recorded sequence and one bounded window (the full suite is the slow
    CLI test below)."""
    return {
        o.check: o
        for o in run_conformance(
            lambda: create_backend(name), steps=30, problems=("pentagram",), bounded=("point-to-point-limited",)
        )
    }


def test_the_template_passes_conformance(plugin):
    outcomes = _conformance(load_plugin(f"{plugin}:solve"))
    assert all(o.status == PASSED for o in outcomes.values()), [o.line() for o in outcomes.values()]


def test_sign_flipped_duals_fail_conformance(tmp_path):
    """Duals of the opposite sign fail: the equality duals against the exact ones (named as a
    sign flip), the bound duals by complementarity on the bounded window."""
    flipped = tmp_path / "flipped.py"
    flipped.write_text(template().replace("y=-y, z=z, z_box=z_box", "y=y, z=-z, z_box=-z_box"))
    outcomes = _conformance(load_plugin(f"{flipped}:solve"))
    cold = outcomes["cold solves, pentagram"]
    assert cold.status == FAILED and "the equality duals have the opposite sign" in cold.detail
    bounds_only = tmp_path / "bounds_flipped.py"
    bounds_only.write_text(template().replace("z_box=z_box", "z_box=-z_box"))
    outcomes = _conformance(load_plugin(f"{bounds_only}:solve"))
    bounded = outcomes["bounds respected, point-to-point-limited"]
    assert bounded.status == FAILED and re.search(r"bound dual z_box\[\d+\] = .* is not at its", bounded.detail)
    assert outcomes["cold solves, pentagram"].status == PASSED  # (no bound there: nothing to flip)


def test_dual_sign_check_accepts_right_signs_and_names_a_negative_row_dual():
    qp = QPSnapshot(P=np.eye(2), q=np.array([-2.0, 0.0]), G=np.array([[1.0, 0.0]]), h=np.array([1.0]))
    right = suite.Solution(np.array([1.0, 0.0]), y_ineq=np.array([1.0]))  # P x + q + G'z = 0 with z = 1
    assert suite.dual_sign_miss(right, qp, suite.Tolerances()) is None
    wrong = suite.Solution(np.array([1.0, 0.0]), y_ineq=np.array([-1.0]))
    assert "inequality dual z[0] = -1 < 0" in suite.dual_sign_miss(wrong, qp, suite.Tolerances())


def test_a_backend_class_by_path_and_a_function_by_module(tmp_path, monkeypatch, capsys):
    (tmp_path / "by_class.py").write_text(
        "from qpbench.backends.exact import ExactLU\n\nclass Mine(ExactLU):\n    name = 'mine'\n"
    )
    package = tmp_path / "mysolvers"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "plain.py").write_text(textwrap.dedent(template()))
    monkeypatch.syspath_prepend(str(tmp_path))
    entries = resolve_solvers(f"{tmp_path / 'by_class.py'}:Mine,mysolvers.plain:solve", command_line=True)
    assert [e.label for e in entries] == ["by_class.py:Mine", "mysolvers.plain:solve"]
    assert type(entries[0].create()).__name__ == "Mine"


@pytest.mark.parametrize(
    "spec, message",
    [
        ("nowhere.py:solve", "no such Python file"),
        ("{dir}/bad.py:solve", "fails to load: ZeroDivisionError"),
        ("{dir}/bad_name.py:missing", "defines no 'missing'"),
        ("{dir}/bad_name.py:value", "neither a qpbench.backends.Backend subclass nor a function"),
        ("no_such_package.module:solve", "fails to import: ModuleNotFoundError"),
    ],
)
def test_a_plugin_that_cannot_load_is_a_clear_error(tmp_path, capsys, spec, message):
    (tmp_path / "bad.py").write_text("1 / 0\n")
    (tmp_path / "bad_name.py").write_text("value = 3\n")
    assert main(["conformance", spec.format(dir=tmp_path)]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_code_is_refused_from_solver_and_sweep_files_and_library_strings(plugin, tmp_path, capsys):
    solvers = tmp_path / "solvers.toml"
    solvers.write_text(f'[[solver]]\nbackend = "{plugin}:solve"\n')
    with pytest.raises(PluginError, match=r"solvers.toml: solver\[1\]: field 'backend': .* names code .* command line"):
        load_solver_config(str(solvers))
    with pytest.raises(PluginError, match="names code"):
        resolve_solvers(f"exact,{plugin}:solve")  # not from the command line
    with pytest.raises(PluginError, match="names code"):
        resolve_solvers("mysolvers.plain:solve")
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(f'name = "s"\nproblems = ["pentagram"]\nsolvers = ["{plugin}:solve"]\n')
    assert main(["sweep", str(sweep), "--out", str(tmp_path / "out")]) == 2
    assert "sweep.toml: field 'solvers': " in capsys.readouterr().err


def test_what_names_code():
    assert is_code("a.py:solve") and is_code("dir/a:solve") and is_code("pkg.mod:Name")
    assert not is_code("qpsolvers:osqp") and not is_code("osqp") and not is_code("a.py:")


@pytest.mark.slow  # the full suite on 60-step sequences, from the command line
def test_the_template_passes_the_full_conformance_command(plugin, capsys):
    assert main(["conformance", f"{plugin}:solve", "--steps", "60"]) == 0
    assert "quadprog_solve.py:solve: 12 of 12 checks pass" in capsys.readouterr().out
