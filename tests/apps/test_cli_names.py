"""A CLI that forgives typos, fast: names of problems, solvers, configurations and ``--set`` keys
are checked against the catalogue (qpbench.core.catalogue) before anything heavy is imported,
with the closest valid choice."""

import json
import subprocess
import sys

import pytest

from qpbench.core import catalogue

HEAVY = ("numpy", "scipy", "pinocchio", "numba", "matplotlib", "pyarrow", "mujoco", "qpsolvers", "pandas")

PROBE = """
import json, sys
from qpbench.cli import main
code = main(sys.argv[1:])
print(json.dumps({"code": code, "heavy": [m for m in HEAVY if m in sys.modules]}))
""".replace("HEAVY", repr(HEAVY))


@pytest.mark.parametrize(
    "argv, message",
    [
        (["run", "pentagramm"], "unknown problem 'pentagramm'; did you mean 'pentagram'?"),
        (["run", "pentagram", "--solvers", "osqp,clarabell"], "unknown solver 'clarabell'; did you mean 'clarabel'?"),
        (["run", "pentagram", "--solvers", "higher-accuracy"], "did you mean 'high-accuracy'?"),
        (
            ["run", "pentagram", "--set", "time.durration=1"],
            "'durration' is not a key of [time]; did you mean 'time.duration'?",
        ),
        (["export", "pentagram", "--out", "x", "--set", "tme.duration=1"], "did you mean 'time.duration'?"),
        (["run", "pentagram", "--solvers", "qpsolvers:clarabell"], "did you mean 'qpsolvers:clarabel'?"),
        (["robustness", "pentagram", "--solvers", "znnn"], "did you mean 'znn'?"),
        (["conformance", "osqq"], "did you mean 'osqp'?"),
    ],
)
def test_a_typo_gets_a_close_match_without_importing_anything_heavy(argv, message, tmp_path):
    result = subprocess.run([sys.executable, "-c", PROBE, *argv], capture_output=True, text=True, cwd=tmp_path)
    outcome = json.loads(result.stdout.strip().splitlines()[-1])
    assert outcome == {"code": 2, "heavy": []}, result.stderr
    assert message in result.stderr and "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1  # one line


def test_the_unknown_solver_message_names_the_qpsolvers_form_and_its_installed_members(tmp_path):
    qpsolvers = pytest.importorskip("qpsolvers")
    result = subprocess.run(
        [sys.executable, "-c", PROBE, "run", "pentagram", "--solvers", "nosuchsolver"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    installed = ", ".join(sorted(qpsolvers.available_solvers))
    assert f"as qpsolvers:<member> (installed: {installed})" in result.stderr


def test_qpsolvers_members_from_metadata_are_the_ones_qpsolvers_finds():
    qpsolvers = pytest.importorskip("qpsolvers")
    assert catalogue.qpsolvers_members() == sorted(qpsolvers.available_solvers)


def test_the_catalogue_knows_the_keys_the_problem_spec_takes():
    from qpbench.spec import problem, simulation

    assert {k: set(v) for k, v in catalogue.PROBLEM_SECTIONS.items()} == {
        k: set(v) for k, v in problem.SECTIONS.items()
    }
    assert set(catalogue.PROBLEM_TOP_LEVEL) == problem.TOP_LEVEL
    assert set(catalogue.MUJOCO_KEYS) == simulation.KEYS


@pytest.mark.parametrize(
    "item", ["time.duration=1", "robots.mine.rows=[1]", "simulation.mujoco.substeps=2", "seed=3", "limits.apply='x'"]
)
def test_known_keys_pass_the_check(item):
    assert catalogue.override_key_error(item) is None


def test_names_that_are_right_pass_the_check():
    assert catalogue.problem_name_error("pentagram") is None
    assert catalogue.problem_name_error("my-problem.toml") is None  # a file: the loader says what is wrong
    for spec in ("quick", "exact,osqp", "qpsolvers:osqp", "plugin.py:solve", "pkg.mod:solve"):
        assert catalogue.solver_name_error(spec) is None, spec
