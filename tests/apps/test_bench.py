"""``qpbench bench``: it runs end to end and writes its tables, and its targets table follows the
figures it measured (nothing here asserts a time)."""

import json
from pathlib import Path

import numpy as np
import pytest

from qpbench import create_backend, load_problem
from qpbench.apps.bench.distributed import CONTENDERS, distributed_step
from qpbench.apps.bench.suite import (
    BARE_LOOP,
    bare_loop,
    kinematics_comparison,
    render_bench,
    run_bench,
    targets,
    team_by_reads,
)
from qpbench.engine.simulate import rollout
from qpbench.model.instance import instantiate
from qpbench.report.bench import COMPILED_DYNAMIC, distributed_section


def _results(structured_us=9.0, rollout_s=0.4, at_1024_us=900.0, exponent=1.05, ntznn=1.2, ratio=0.98, overhead=1.15):
    return {
        "solver_ratios": [
            {"solver": "exact", "ours_median_us": 20.0, "vs_exact": 1.0},
            {"solver": "exact-structured", "ours_median_us": structured_us, "vs_exact": structured_us / 20},
            {"solver": "ntznn", "ours_median_us": 20 * ntznn, "vs_exact": ntznn},
            {"solver": "qpsolvers:daqp", "ours_median_us": 25.0, "vs_exact": 1.25, "qpsolvers": "daqp", "ratio": ratio},
        ],
        "exact_vs_numpy": [{"solver": "exact-structured", "speedup": 40.0 / structured_us}],
        "rollout": [{"solver": "exact", "wall_s": rollout_s, "overhead_ratio": overhead}],
        "scaling": {
            "table": [{"arms": 64, "exact-structured": 60.0}]
            + ([{"arms": 1024, "exact-structured": at_1024_us}] if at_1024_us else []),
            "exponents": {"exact-structured": exponent},
            "fit_from": 64,
        },
    }


def test_targets_are_judged_from_the_measurements():
    met = {row["target"]: row["met"] for row in targets(_results())}
    assert set(met.values()) == {"yes"}
    missed = {
        row["target"]: row
        for row in targets(
            _results(
                structured_us=14.0, rollout_s=2.4, at_1024_us=None, exponent=1.3, ntznn=1.9, ratio=1.03, overhead=2.8
            )
        )
    }
    assert missed["exact-structured per step, 8-arm pentagram"]["measured"] == "14 us"
    assert missed["qpsolvers:daqp against qpsolvers.solve_problem (daqp)"]["measured"] == "1.030 x"
    assert missed["exact-structured per step at 1024 arms"]["met"] == "–"
    overhead = "full 20 s pentagram rollout, exact backend: wall time over the time inside pinocchio and the solver"
    assert missed[overhead]["measured"] == "2.800 x"
    assert [row["met"] for name, row in missed.items() if "1024" not in name] == ["no"] * (len(missed) - 1)


def test_kinematics_comparison_measures_both_ways():
    (row,) = kinematics_comparison((4,), repeats=10)
    assert row["arms"] == 4 and row["team_median_us"] > 0 and row["per_arm_loop_median_us"] > 0
    assert row["team_by_reads_median_us"] > 0 and row["views_speedup"] > 0


@pytest.mark.parametrize("arms", [8, 40])  # one pinocchio model; several (TeamKinematics.CHUNK_JOINTS)
def test_the_team_read_through_accessors_is_the_team(arms):
    """The bench's comparison of the views over pinocchio's Data: the team read through the
    accessors each step gives the team's kinematics, bit for bit, on successive states."""
    problem = load_problem("swarm", [f"arms.count={arms}"])
    inst = instantiate(problem)
    team = inst.builder.team
    assert (len(team.chunks) > 1) == (arms == 40)
    rng = np.random.default_rng(3)
    for _ in range(3):
        q = inst.q0 + rng.uniform(-0.2, 0.2, inst.q0.size)
        qd = rng.uniform(-0.5, 0.5, inst.q0.size)
        positions, velocities, drifts, stacked = team_by_reads(team, q, qd)
        kin = team.evaluate(q, qd)
        for ours, theirs in ((positions, kin.positions), (velocities, kin.velocities), (drifts, kin.drifts)):
            np.testing.assert_array_equal(ours, theirs)
        np.testing.assert_array_equal(stacked, kin.stacked)


@pytest.mark.slow  # a quick bench still rolls the 20 s pentagram out twice and times every backend
def test_quick_bench_writes_its_tables(tmp_path):
    results = run_bench(tmp_path / "bench", quick=True)
    text = (tmp_path / "bench.md").read_text()
    for heading in ("## Targets", "## 1.", "## 2.", "## 3.", "## 4.", "## 5."):
        assert heading in text
    saved = json.loads((tmp_path / "bench.json").read_text())
    assert saved["threads"] == 1 and "numpy" in saved["packages"] and saved["machine"]["cpu_count"] >= 1
    assert render_bench(saved) == text
    assert {row["solver"] for row in results["rollout"]} == {"exact", "exact-structured", BARE_LOOP}
    assert all(row["steps"] == 20001 for row in results["rollout"])
    (bare,) = [row for row in results["rollout"] if row["solver"] == BARE_LOOP]
    assert bare["same_final_state"] is True


def test_the_bare_loop_is_the_rollout_with_exact():
    """The floor of the rollout split computes what the rollout computes: after 300 steps its
    joint angles are the exact rollout's, bit for bit, and its split adds up to its wall time."""
    problem = load_problem("pentagram")
    row, final = bare_loop(problem, steps=300)
    run = rollout(problem, create_backend("exact"), steps=300)
    assert row["steps"] == len(run.t) == 301
    np.testing.assert_array_equal(final, run.q[-1])
    parts = row["kinematics_s"] + row["assembly_s"] + row["solving_s"] + row["loop_and_recording_s"]
    assert parts == pytest.approx(row["wall_s"], rel=1e-9)
    assert row["inside_s"] == pytest.approx(row["kinematics_s"] + row["solving_s"])


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_distributed_section_times_the_compiled_paths_beside_exact_structured():
    """A small real run of section 6: every contender at each size with its ratio to
    exact-structured, the 8-arm pentagram rows, their rendering, and the 3x targets judged from
    those ratios."""
    results = distributed_step(sizes=(8,), repeats=3, steps=40)
    assert results["contenders"] == list(CONTENDERS)
    (row,), (ratio,) = results["table"], results["ratios"]
    for name in CONTENDERS[1:]:
        assert ratio[name] == pytest.approx(row[name] / row["exact-structured"])
    at8 = {r["solver"]: r["vs_exact_structured"] for r in results["pentagram"]}
    assert set(at8) == set(CONTENDERS) and at8["exact-structured"] == 1.0
    text = "\n".join(distributed_section(results))
    assert (
        "| arms | exact-structured | best-response | distributed-ntznn | distributed-znn | fb-znn | fb-ntznn |" in text
    )
    rows = {r["target"]: r for r in targets({**_results(), "distributed": results})}
    for name in COMPILED_DYNAMIC:
        judged = rows[f"{name} per step against exact-structured, 8-arm pentagram"]
        assert judged["measured"] == f"{at8[name]:.3f} x"
        assert judged["met"] == ("yes" if at8[name] <= 3.0 else "no")
    assert not any("8-arm pentagram" in t and "against exact-structured" in t for t in map(str, targets(_results())))


def test_committed_bench_results_render_as_committed():
    """The committed bench.json renders as the committed bench.md, byte for byte, with every
    section the bench now measures (the closed-loop cost, the compiled distributed and
    Fischer-Burmeister steps, the scaling table to 10000 arms, the raw APIs)."""
    reports = Path(__file__).resolve().parents[2] / "reports"
    saved = json.loads((reports / "bench.json").read_text())
    assert {"closed_loop_cost", "raw_api"} <= set(saved) and "contenders" in saved["distributed"]
    assert max(row["arms"] for row in saved["scaling"]["table"]) == 10000
    assert render_bench(saved) == (reports / "bench.md").read_text()


def test_the_raw_api_loops_solve_the_same_qps_and_the_section_renders():
    """Section 9 on short windows: every raw API loop returns the native backend's primal (to the
    solvers' high-accuracy tolerances), the ratios are the medians' quotients, and bench.md
    renders the rows and names every ratio above 1.1 (no wall-clock bound is asserted)."""
    from qpbench.apps.bench.raw_api import SOLVERS, raw_api_ratios
    from qpbench.report.bench import raw_api_section

    rows = raw_api_ratios(steps=12, warmup=2, sequences=("equality", "bounded"))
    assert [(r["sequence"], r["solver"]) for r in rows] == [(s, n) for s in ("equality", "bounded") for n in SOLVERS]
    for row in rows:
        assert row["raw_agreement"] <= 1e-6, row
        assert row["ratio"] == pytest.approx(row["native_median_us"] / row["raw_median_us"])
        assert row["qpsolvers_ratio"] == pytest.approx(row["qpsolvers_median_us"] / row["raw_median_us"])
        # the cause columns: the prepare is part of each timed step, so its median is at most the step's
        assert 0 < row["native_prepare_median_us"] <= row["native_median_us"], row
        assert row["native_overhead_us"] == pytest.approx(row["native_median_us"] - row["raw_median_us"])
        # the floor is the fastest raw API for the kind of step: DAQP's one-shot call only on equality steps
        allowed = ("raw", "raw-one-shot") if (row["solver"], row["sequence"]) == ("daqp", "equality") else ("raw",)
        assert row["raw_api"] in allowed, row
    lines = "\n".join(raw_api_section({"raw_api": rows}))
    assert "## 9. The native backends against their solvers' own APIs" in lines
    assert lines.count("\n| equality |") + lines.count("\n| bounded |") == len(rows)
    missed = [r for r in rows if r["ratio"] > 1.1]
    assert ("Every native backend is within 1.1x" in lines) == (not missed)
    for r in missed:
        assert f"{r['solver']} on {r['sequence']}" in lines
    with pytest.raises(ValueError, match=r"unknown solver\(s\) or sequence\(s\) \['gurobi'\]"):
        raw_api_ratios(steps=2, warmup=0, solvers=("gurobi",))
