"""The conformance checks, collected when ``--qpbench-backend`` or ``--qpbench-config`` is given."""

import pytest

from qpbench.testing.conformance import (
    BUILTIN_SEQUENCES,
    NotApplicable,
    check_along_sequence,
    check_cold_solves,
    check_does_not_modify_input,
    check_reports_infeasible,
    check_reports_malformed,
    recorded_sequence,
)

pytestmark = pytest.mark.qpbench_conformance


def _run(check, *args):
    try:
        check(*args)
    except NotApplicable as exc:
        pytest.skip(f"does not apply: {exc}")


@pytest.mark.parametrize("problem", BUILTIN_SEQUENCES)
def test_cold_solves_agree_with_exact(qpbench_entry, qpbench_tolerances, qpbench_steps, problem):
    _run(check_cold_solves, qpbench_entry.create, recorded_sequence(problem, qpbench_steps), qpbench_tolerances)


@pytest.mark.parametrize("problem", BUILTIN_SEQUENCES)
def test_agrees_along_the_sequence(qpbench_entry, qpbench_tolerances, qpbench_steps, problem):
    _run(check_along_sequence, qpbench_entry.create, recorded_sequence(problem, qpbench_steps), qpbench_tolerances)


def test_reports_infeasible(qpbench_entry):
    _run(check_reports_infeasible, qpbench_entry.create)


def test_reports_malformed(qpbench_entry, qpbench_steps):
    _run(check_reports_malformed, qpbench_entry.create, recorded_sequence("pentagram", qpbench_steps))


def test_does_not_modify_input(qpbench_entry, qpbench_steps):
    _run(check_does_not_modify_input, qpbench_entry.create, recorded_sequence("pentagram", qpbench_steps))
