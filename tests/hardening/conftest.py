"""Fixtures the hardening tests share."""

from __future__ import annotations

import pytest
from hostile_support import BRIEF, TINY

from qpbench.cli import main
from qpbench.model.instance import instantiate
from qpbench.spec.problem import load_problem


@pytest.fixture(scope="module")
def problem():
    return load_problem("three-axis-circle", ["time.duration=0.05", "metrics.transient=0"])


@pytest.fixture(scope="module")
def qp(problem):
    inst = instantiate(problem)
    return inst.builder.build(0.0, inst.q0, inst.qd0)[0]


@pytest.fixture(scope="module")
def brief_problem():
    return load_problem("three-axis-circle", BRIEF)


@pytest.fixture(scope="module")
def short():
    return load_problem("three-axis-circle", ["time.duration=0.01"])


# -- qpbench report on corrupt run directories --------------------------------------------------


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    assert main(["run", "three-axis-circle", "--solvers", "exact", "--out", str(out), "--steps", "10", *TINY]) == 0
    return out
