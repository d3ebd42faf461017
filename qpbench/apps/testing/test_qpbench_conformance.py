"""The conformance checks, collected when ``--qpbench-backend`` or ``--qpbench-config`` is given."""

import pytest

from qpbench.apps.testing.conformance import (
    BOUNDED_SEQUENCES,
    BUILTIN_SEQUENCES,
    bounded_sequence,
    check_along_sequence,
    check_cold_solves,
    check_does_not_modify_input,
    check_reports_infeasible,
    check_reports_malformed,
    check_respects_bounds,
    recorded_sequence,
    run_or_skip,
)

pytestmark = pytest.mark.qpbench_conformance


@pytest.mark.parametrize("problem", BUILTIN_SEQUENCES)
def test_cold_solves_agree_with_exact(qpbench_entry, qpbench_tolerances, qpbench_steps, problem):
    run_or_skip(check_cold_solves, qpbench_entry.create, recorded_sequence(problem, qpbench_steps), qpbench_tolerances)


@pytest.mark.parametrize("problem", BUILTIN_SEQUENCES)
def test_agrees_along_the_sequence(qpbench_entry, qpbench_tolerances, qpbench_steps, problem):
    run_or_skip(
        check_along_sequence, qpbench_entry.create, recorded_sequence(problem, qpbench_steps), qpbench_tolerances
    )


def test_reports_infeasible(qpbench_entry):
    run_or_skip(check_reports_infeasible, qpbench_entry.create)


def test_reports_malformed(qpbench_entry, qpbench_steps):
    run_or_skip(check_reports_malformed, qpbench_entry.create, recorded_sequence("pentagram", qpbench_steps))


def test_does_not_modify_input(qpbench_entry, qpbench_steps):
    run_or_skip(check_does_not_modify_input, qpbench_entry.create, recorded_sequence("pentagram", qpbench_steps))


@pytest.mark.parametrize("problem", sorted(BOUNDED_SEQUENCES))
def test_respects_bounds(qpbench_entry, qpbench_tolerances, problem):
    run_or_skip(check_respects_bounds, qpbench_entry.create, bounded_sequence(problem), qpbench_tolerances)
