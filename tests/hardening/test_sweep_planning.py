"""A sweep's planning validates each problem section once for each distinct input
(qpbench.spec.problem.SectionCache; qpbench.apps.sweep.Planner): 10^4 cells planned for more than
100 s, 2.7 ms a cell of validation the cells share. Every check still runs: each cell's problem
is the one a fresh load gives, a graph drawn from the seed is drawn for each seed, and a bad
override is refused in whichever cell gives it."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from qpbench.apps.sweep import Cell, Planner
from qpbench.core.errors import ProblemFileError
from qpbench.spec.problem import SectionCache, load_problem, problem_from_dict, read_problem_table


def planned(cells: list[Cell]) -> tuple[Planner, list]:
    planner = Planner()
    return planner, [planner.problem(cell) for cell in cells]


def test_each_section_is_validated_once_however_many_seeds():
    """16 and 160 cells of one file, each of its own seed: the same sections validated (once
    each), the rest reused; every cell's problem resolves and hashes as a fresh load does."""
    counts = {}
    for n in (16, 160):
        planner, problems = planned([Cell("pentagram", "exact", seed) for seed in range(n)])
        cache = planner.sections["pentagram"]
        counts[n] = cache.validated
        assert cache.reused == (n - 1) * cache.validated
        for seed in (0, n // 2, n - 1):
            fresh = load_problem("pentagram", [f"seed={seed}"])
            assert problems[seed].resolved == fresh.resolved and problems[seed].hash == fresh.hash
    assert counts[16] == counts[160] > 5


def test_a_graph_drawn_from_the_seed_is_drawn_for_each_seed():
    """A random geometric graph depends on the seed: validated again for each, and each cell's
    graph is a fresh load's (the seeds' graphs differ)."""
    sets = ("arms.count=30", 'topology.graph="random-geometric"', "topology.radius=0.6", 'arms.layout="grid"')
    planner, problems = planned([Cell("swarm", "exact", seed, overrides=sets) for seed in range(4)])
    graphs = [p.spec.topology.graph_built.adjacency.toarray() for p in problems]
    for seed, graph in enumerate(graphs):
        fresh = load_problem("swarm", [*sets, f"seed={seed}"])
        np.testing.assert_array_equal(graph, fresh.spec.topology.graph_built.adjacency.toarray())
    assert any(not np.array_equal(graphs[0], g) for g in graphs[1:])
    assert planner.sections["swarm"].reused > 0


def test_a_bad_override_is_refused_in_every_cell_that_gives_it():
    """A valid cell first, then two cells with an override out of range: each refused naming the
    field (a failed validation is never kept), and the valid one still plans."""
    planner = Planner()
    planner.problem(Cell("pentagram", "exact", 0))
    for seed in (1, 2):
        with pytest.raises(ProblemFileError, match=r"gains\.gamma"):
            planner.problem(Cell("pentagram", "exact", seed, overrides=("gains.gamma=-1",)))
    assert planner.problem(Cell("pentagram", "exact", 3)).seed == 3


def test_overrides_leave_the_files_table_as_it_was():
    """The cells share one parsed table: an override copies the tables it enters, never changes
    the shared one, so the next cell sees the file."""
    raw, source, base_dir = read_problem_table("pentagram")
    before = copy.deepcopy(raw)
    cache = SectionCache()
    changed = problem_from_dict(
        raw,
        source,
        ["time.duration=0.5", "gains.omega=0.3", 'limits.task="soft"', "limits.weight=10.0"],
        base_dir,
        cache,
    )
    assert raw == before
    assert changed.duration == 0.5 and changed.gains.omega == 0.3 and changed.limits.task == "soft"
    assert "limits" not in raw
    again = problem_from_dict(raw, source, [], base_dir, cache)
    assert again.resolved == load_problem("pentagram").resolved


def test_cells_with_noise_limits_and_collision_rows_hash_as_a_fresh_load():
    """The handover (limits, collision rows, its robots) under two noises and three seeds: each
    cell's resolved table and hash are a fresh load's (the hash made of the sections' JSON)."""
    noises = [
        {"kind": "gaussian", "amplitude": 0.001, "channel": "measurement"},
        {"kind": "gaussian", "amplitude": 0.01, "channel": "measurement"},
    ]
    cells = [Cell("handover", "exact", seed, noise) for noise in noises for seed in range(3)]
    _, problems = planned(cells)
    for cell, problem in zip(cells, problems):
        sets = [f"seed={cell.seed}", *(f"noise.{k}={json.dumps(v)}" for k, v in cell.noise.items())]
        fresh = load_problem("handover", sets)
        assert problem.resolved == fresh.resolved and problem.hash == fresh.hash, cell
    assert len({p.hash for p in problems}) == len(cells)
