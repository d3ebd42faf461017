"""The compute event triggering saves (qpbench.apps.studies.trigger_saving), from real runs."""

from __future__ import annotations

import math

from qpbench.apps.studies.trigger_saving import trigger_saving


def test_the_saving_is_reported_in_solves_and_in_cpu_time_with_the_records_apart():
    row = trigger_saving("pentagram", "exact-structured", 3e-4, turns=1, overrides=("time.duration=0.3",))
    assert row["solves_always"] == 301 and 0 < row["solves_triggered"] < 301
    assert math.isclose(row["solves_saved"], 1 - row["solves_triggered"] / 301)
    assert row["cpu_always_s"] > 0 and row["cpu_triggered_s"] > 0 and row["record_cpu_s"] > 0
    assert math.isclose(row["compute_saved"], 1 - row["cpu_triggered_s"] / row["cpu_always_s"])
    assert row["compute_saved_with_records"] < row["compute_saved"]
    assert math.isclose(row["saved_gap"], row["solves_saved"] - row["compute_saved"])
