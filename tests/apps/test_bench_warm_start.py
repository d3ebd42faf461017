"""bench.md's section 10 (qpbench.apps.bench.warm_start): per solver that warm starts, the paired
warm/cold ratios of iterations and solve time with percentiles, and their medians against the
active-set changes per step, on a short window of a limited sequence."""

from __future__ import annotations

import json
import math
from pathlib import Path

from qpbench.apps.bench.warm_start import warm_start_gains
from qpbench.report.bench import render_bench
from qpbench.report.bench_warm_start import warm_start_bench_section


def test_the_warm_start_section_pairs_warm_and_cold_and_bins_every_paired_step():
    gains = warm_start_gains(("pentagram-limited",), steps=40, solvers=("osqp",))
    (row,) = gains["summary"]
    assert row["problem"] == "pentagram-limited" and row["solver"] == "osqp"
    assert 0 < row["steps"] <= 41
    for ratio in ("iteration_ratio", "time_ratio"):
        p10, p50, p90 = (row[f"{ratio}_p{p}"] for p in (10, 50, 90))
        assert all(math.isfinite(v) and v > 0 for v in (p10, p50, p90)) and p10 <= p50 <= p90
    # every paired step falls in one bin of active-set changes per step
    assert sum(b["steps"] for b in gains["by_changes"]) == row["steps"]
    lines = "\n".join(warm_start_bench_section({"warm_start": gains}))
    assert "## 10. Warm start against cold" in lines and "| pentagram-limited | osqp |" in lines
    assert "steps 0 to 40" in lines
    assert warm_start_bench_section({}) == []  # a bench.json without the section renders without it


def test_the_section_is_part_of_bench_md(monkeypatch):
    import json
    from pathlib import Path

    saved = json.loads((Path(__file__).resolve().parents[2] / "reports" / "bench.json").read_text())
    row = {
        "problem": "p",
        "solver": "osqp",
        "steps": 3,
        **{f"{r}_p{p}": 0.5 for r in ("iteration_ratio", "time_ratio") for p in (10, 50, 90)},
    }
    text = render_bench(saved | {"warm_start": {"problems": ["p"], "steps": None, "summary": [row], "by_changes": []}})
    assert text.endswith(
        "\n".join(warm_start_bench_section({"warm_start": {"problems": ["p"], "steps": None, "summary": [row]}}))
    )
    assert "replays every step of the reference sequence of p" in text


def test_the_committed_section_says_when_it_was_measured():
    """reports/bench.json's section 10 was measured apart from the other sections: bench.md says
    when, from the ``measured`` field, and a section without it says nothing of the kind."""
    results = json.loads((Path(__file__).resolve().parents[2] / "reports" / "bench.json").read_text())
    gains = results["warm_start"]
    lines = warm_start_bench_section({"warm_start": gains})
    assert lines[2] == f"Measured {gains['measured']}."
    unstamped = {k: v for k, v in gains.items() if k != "measured"}
    assert not any(line.startswith("Measured ") for line in warm_start_bench_section({"warm_start": unstamped}))
