"""The conformance checks, collected when ``--qpbench-backend`` or ``--qpbench-config`` is given:
the one list of :func:`qpbench.apps.testing.conformance.standard_checks`, the same that
``qpbench conformance`` runs."""

import pytest

from qpbench.apps.testing.conformance import check_passes, run_or_skip, standard_checks

pytestmark = pytest.mark.qpbench_conformance


@pytest.mark.parametrize("check", standard_checks(), ids=lambda check: check.name)
def test_conformance(qpbench_entry, qpbench_tolerances, qpbench_steps, check):
    run_or_skip(check_passes, check, qpbench_entry.create, qpbench_steps, qpbench_tolerances)
