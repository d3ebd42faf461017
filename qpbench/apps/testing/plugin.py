"""pytest plugin: ``pytest --qpbench-backend NAME`` runs the conformance checks on a backend.

Registered as the ``pytest11`` entry point ``qpbench``. With no ``--qpbench-*`` option it adds
nothing to a test run.

Options:

- ``--qpbench-backend NAME`` (repeatable): a registered backend, at its default settings;
- ``--qpbench-config FILE``: a solver configuration file (every entry is checked with its
  settings; see :mod:`qpbench.engine.solver_config`);
- ``--qpbench-tolerance TOL``: the relative agreement required of static backends (1e-6);
- ``--qpbench-steps K``: length of the recorded sequences (400 steps of each built-in problem; at
  most the shortest built-in problem's run, the limit of ``qpbench conformance --steps``).

A step count or tolerance out of range ends the session at its start with pytest's usage error
(exit status 4) naming the option and the limit, before a sequence is recorded.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from qpbench.apps.testing.conformance import Tolerances
from qpbench.apps.testing.runner import check_steps
from qpbench.core.errors import QPBenchError
from qpbench.engine.solver_config import SolverEntry, load_solver_config

SUITE = Path(__file__).with_name("test_qpbench_conformance.py")


def pytest_addoption(parser) -> None:
    group = parser.getgroup("qpbench", "qpbench conformance checks")
    group.addoption(
        "--qpbench-backend",
        action="append",
        default=[],
        metavar="NAME",
        help="check this registered backend (repeatable)",
    )
    group.addoption(
        "--qpbench-config",
        default=None,
        metavar="FILE",
        help="check every solver of this configuration file, with its settings",
    )
    group.addoption(
        "--qpbench-tolerance",
        type=float,
        default=1e-6,
        metavar="TOL",
        help="relative agreement with the exact solution required of static backends",
    )
    group.addoption(
        "--qpbench-steps", type=int, default=400, metavar="K", help="steps of each recorded built-in sequence"
    )


def _entries(config):

    entries = [SolverEntry(name, name, {}) for name in config.getoption("qpbench_backend")]
    path = config.getoption("qpbench_config")
    if path:
        entries += load_solver_config(path)
    return entries


def pytest_configure(config) -> None:
    config.addinivalue_line("markers", "qpbench_conformance: a qpbench conformance check")
    if config.getoption("qpbench_backend") or config.getoption("qpbench_config"):
        try:  # the limit of ``qpbench conformance --steps`` (one limit for both)
            check_steps(config.getoption("qpbench_steps"), option="--qpbench-steps")
        except QPBenchError as exc:
            raise pytest.UsageError(str(exc)) from None
        _tolerances(config)
        if str(SUITE) not in config.args:
            config.args.append(str(SUITE))


def pytest_generate_tests(metafunc) -> None:
    if "qpbench_entry" in metafunc.fixturenames:
        entries = _entries(metafunc.config)
        metafunc.parametrize("qpbench_entry", entries, ids=[e.label for e in entries])


def _tolerances(config) -> Tolerances:
    tolerance = config.getoption("qpbench_tolerance")
    try:
        return Tolerances(primal=tolerance)
    except ValueError:
        raise pytest.UsageError(
            f"--qpbench-tolerance must be a positive finite number (a relative error, such as 1e-6), got {tolerance}"
        ) from None


@pytest.fixture
def qpbench_tolerances(request) -> Tolerances:
    return _tolerances(request.config)


@pytest.fixture
def qpbench_steps(request) -> int:
    return request.config.getoption("qpbench_steps")
