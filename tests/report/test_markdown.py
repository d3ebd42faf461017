"""Table cells (qpbench.report.markdown.fmt): three significant digits, but a share below 1 never
prints as 1 (a success rate of 0.9996 beside a largest error past the tolerance read as a contradiction)."""

from qpbench.report.markdown import fmt


def test_a_share_below_one_is_told_from_one():
    assert fmt(0.9996) == "0.9996" and fmt(1 - 1e-12) == "0.999999999999" and fmt(0.994) == "0.994"
    assert fmt(1.0) == "1" and fmt(2.51e-06) == "2.51e-06" and fmt(float("nan")) == "–" and fmt(True) == "yes"
