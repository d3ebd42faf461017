"""``qpbench conformance BACKEND``: the conformance suite from the command line, no pytest flags.

A correct backend passes every check; a deliberately wrong plugin, installed as a package
(entry point), fails with the per-check summary "N of K steps fail, worst at step k (error e)",
the counts being the exact number of steps it gets wrong.
"""

import os
import re
import subprocess
import sys

import pytest

from qpbench.cli import main

STEPS = 60  # recorded steps per problem: steps 0..60, 61 QPs; cold solves at steps 0, 25 and 50

WRONG_PLUGIN = """
from qpbench.backends.exact import ExactLU


class Flaky(ExactLU):
    '''The exact LU solution, off by 1e-3 in every component at the steps 5, 15, 25, ...'''

    name = "flaky"

    def solve(self, qp, prepared=None):
        sol = super().solve(qp, prepared)
        if qp.step % 10 == 5:
            sol.x = sol.x + 1e-3
        return sol
"""


def test_a_correct_backend_passes_with_its_settings(capsys):
    code = main(
        [
            "conformance",
            "osqp",
            "--steps",
            str(STEPS),
            "--settings",
            "eps_abs=1e-9",
            "eps_rel=0.0",
            "check_dualgap=false",
            "max_iter=100000",
        ]
    )
    out = capsys.readouterr().out
    assert code == 0, out
    assert "conformance of osqp (eps_abs=1e-09, eps_rel=0.0, check_dualgap=False, max_iter=100000)" in out
    assert "along the sequence, pentagram: passed (61 steps)" in out
    assert "cold solves, three-axis-circle: passed (3 steps)" in out
    assert "bounds respected, pentagram-limited: passed" in out
    assert "osqp: 12 of 12 checks pass" in out  # the 3 bound checks as well (one list, issue 23)


def test_bad_settings_are_a_clear_error(capsys):
    assert main(["conformance", "osqp", "--settings", "eps_absolute=1e-9"]) == 2
    err = capsys.readouterr().err
    assert "unknown setting(s) ['eps_absolute']" in err and "Traceback" not in err
    assert main(["conformance", "no-such-solver"]) == 2
    assert "unknown solver 'no-such-solver'" in capsys.readouterr().err


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_a_wrong_plugin_fails_with_the_steps_it_gets_wrong(tmp_path):
    (tmp_path / "flaky_solver.py").write_text(WRONG_PLUGIN)
    dist = tmp_path / "flaky_solver-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: flaky-solver\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[qpbench.backends]\nflaky = flaky_solver:Flaky\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]))
    result = subprocess.run(
        [sys.executable, "-m", "qpbench.cli", "conformance", "flaky", "--steps", str(STEPS)],
        env=env,
        cwd=tmp_path,
        capture_output=True,
        text=True,
    )
    assert result.returncode == 1, result.stdout + result.stderr
    out = result.stdout
    for problem in ("pentagram", "point-to-point", "three-axis-circle"):
        # along the sequence: steps 5, 15, ..., 55 of 0..60 are wrong; cold: step 25 of 0, 25, 50
        along = re.search(
            rf"along the sequence, {problem}: FAILED: 6 of 61 steps fail, worst at step (\d+) "
            r"\(error ([0-9.e+-]+)\)",
            out,
        )
        assert along, out
        assert int(along[1]) % 10 == 5 and 1e-6 < float(along[2]) < 1e-2  # above the tolerance, finite
        assert f"cold solves, {problem}: FAILED: 1 of 3 steps fail, worst at step 25 (error " in out
    assert "input QP left unmodified: passed" in out
    assert "flaky: 3 of 9 checks pass, 6 fail" in out
