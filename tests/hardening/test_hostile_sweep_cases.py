"""tools/hostile_sweep.py's cases test what they name: since a ``--set`` key given twice is
refused as such (issue 33), a case that passed ``time.duration`` besides the sweep's own short
duration was refused for the duplicate, never for its value. No case gives a key twice but the
one about duplicates, and the cases that set the duration or ran on a short duration are
refused for the field they name."""

from __future__ import annotations

import importlib.util
import sys

import pytest
from hostile_support import ROOT

from qpbench.cli import main

spec = importlib.util.spec_from_file_location("hostile_sweep", ROOT / "tools" / "hostile_sweep.py")
hostile_sweep = importlib.util.module_from_spec(spec)
sys.modules["hostile_sweep"] = hostile_sweep  # (its dataclasses look their module up)
spec.loader.exec_module(hostile_sweep)
CASES = {case.name: case for case in hostile_sweep.cases() + hostile_sweep.issue33_cases()}


def test_no_case_gives_a_set_key_twice_but_the_duplicate_case():
    twice = {
        name: sorted({k for k in keys if keys.count(k) > 1})
        for name, case in CASES.items()
        if len(keys := hostile_sweep.set_keys(case.argv)) != len(set(keys))
    }
    assert twice == {"h33-overrides-set-twice": ["gains.omega"]}
    assert "given 2 times" in CASES["h33-overrides-set-twice"].names


@pytest.mark.parametrize(
    "name",
    [
        "set-duration-nan",
        "set-duration-zero",
        "set-duration-string",
        "limits-apply-unknown",
        "limits-torque-scale-nan",
        "mujoco-payload-nan",
    ],
)
def test_the_case_is_refused_for_its_value(name, tmp_path, capsys):
    case = CASES[name]
    assert case.expect == "refuse" and case.argv[0] == "qpbench"
    argv = [a.replace("{work}", str(tmp_path)) for a in case.argv[1:]]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "given 2 times" not in err, err
    assert all(word in err for word in case.names), (case.names, err)
