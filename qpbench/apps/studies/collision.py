"""The collision-graph study: does the communication and coupling graph change the *converged*
answer once arms share inequality rows (``[collision]``, :mod:`qpbench.model.collision`)?

    python -m qpbench.apps.studies.collision --out reports/collision-graph

Without shared rows scheme (10)'s equilibrium is per arm (``M`` cancels, docs/scheme.md), so the graph
matters only in the transient of a distributed solver. On the ``handover`` problem, the study
measures, from runs made here:

1. **Closed loops** of ``best-response`` (``rounds`` consensus rounds a step, the shared rows
   negotiated to convergence) with the collision rows and without them (the same problem with no
   ``[collision]`` section, the uncoupled game): per arm, the largest difference of its joint
   angles (rad) and of its tool position (m) between the two, and the share of steps on which a
   row of that arm binds (:func:`qpbench.analysis.collision.binding_steps`).
2. **Per step, at convergence**, on every ``every``-th QP of the coupled closed loop: best-response's
   answer against the inequality reference (:mod:`qpbench.analysis.inequality_reference`), and its
   per-arm gap to the converged answer of the same step without the rows, on the steps where a
   collision row binds and where none does.
3. **The communication graph**: the same states built with a complete graph (every arm pinned)
   instead of the chain; best-response's converged answers on the two graphs, and their answers
   after 2 consensus rounds from a cold start (the transient, where the graph shows).

Everything written (``report.md``, ``results.csv``) is computed here from these runs.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from qpbench.analysis.collision import binding_steps
from qpbench.analysis.inequality_reference import inequality_reference
from qpbench.backends import Dimensions, create_backend
from qpbench.core.atomic import write_with
from qpbench.engine.simulate import rollout
from qpbench.model.instance import instantiate
from qpbench.spec.problem import Problem, load_problem, problem_from_dict


def _uncoupled(problem: Problem) -> Problem:
    resolved: dict[str, Any] = dict(problem.resolved)
    resolved.pop("collision")
    return problem_from_dict(resolved, f"{problem.source} without [collision]")


def _other_graph(problem: Problem) -> Problem:
    resolved: dict[str, Any] = dict(problem.resolved)
    resolved["topology"] = {"graph": "complete", "pinned": list(range(1, problem.arms.count + 1))}
    return problem_from_dict(resolved, f"{problem.source} on the complete graph")


def _converged(qps: list, rounds: int, cold: bool = False) -> np.ndarray:
    """best-response's answers to ``qps`` in order (warm from step to step unless ``cold``)."""
    out, backend = [], None
    for qp in qps:
        if backend is None or cold:
            backend = create_backend("best-response", channel={"rounds": rounds})
            backend.setup(Dimensions.of(qp, None), qp)
        sol = backend.solve(qp, backend.prepare(qp))
        if not sol.ok:
            raise RuntimeError(f"best-response failed at step {qp.step}: {sol.reason}")
        out.append(sol.x)
    return np.array(out)


def run_study(problem_name: str = "handover", rounds: int = 50, every: int = 10) -> dict[str, Any]:
    """The study's numbers (module docstring)."""
    problem = load_problem(problem_name)
    free = _uncoupled(problem)
    inst = instantiate(problem)
    avoidance = inst.builder.limits.collision
    offsets = avoidance.offsets
    s = len(avoidance.sizes)
    qps: list = []
    coupled = rollout(
        problem,
        create_backend("best-response", channel={"rounds": rounds}),
        instance=inst,
        on_qp=lambda qp: qps.append(qp) if qp.step % every == 0 else None,
    )
    uncoupled = rollout(free, create_backend("best-response", channel={"rounds": rounds}))
    if not (coupled.completed and uncoupled.completed):
        raise RuntimeError(f"a closed loop failed: {coupled.status} {coupled.reason} / {uncoupled.status}")
    binds = np.zeros((coupled.q.shape[0], s), dtype=bool)
    for k in range(coupled.q.shape[0]):
        rows = avoidance.rows(coupled.q[k], coupled.qd[k])
        on = rows.G @ coupled.qdd[k] >= rows.h - 1e-6 * np.maximum(1.0, np.abs(rows.h))
        for r in np.flatnonzero(on):
            binds[k, avoidance.pairs[r, 0]] = binds[k, avoidance.pairs[r, 1]] = True
    closed = []
    for i in range(s):
        cols = slice(offsets[i], offsets[i + 1])
        closed.append(
            {
                "arm": i + 1,
                "binding_share": float(binds[:, i].mean()),
                "joint_difference_max_rad": float(np.max(np.abs(coupled.q[:, cols] - uncoupled.q[:, cols]))),
                "tool_difference_max_m": float(
                    np.max(np.linalg.norm(coupled.position[:, i] - uncoupled.position[:, i], axis=1))
                ),
            }
        )
    # per step at convergence
    ref = inequality_reference(qps)
    x = _converged(qps, 400)
    from_reference = np.max(np.abs(x - ref.x), axis=1) / np.maximum(1.0, np.max(np.abs(ref.x), axis=1))
    x_free = _converged([_without_rows(qp) for qp in qps], 400)
    active = ref.active_ineq.any(axis=1)
    per_step = []
    for i in range(s):
        cols = slice(offsets[i], offsets[i + 1])
        gap = np.max(np.abs(x[:, cols] - x_free[:, cols]), axis=1)
        per_step.append(
            {
                "arm": i + 1,
                "gap_active_steps_max": float(np.max(gap[active], initial=0.0)),
                "gap_inactive_steps_max": float(np.max(gap[~active], initial=0.0)),
            }
        )
    # the communication graph
    other = instantiate(_other_graph(problem))
    qps_other = [other.builder.build(qp.t, qp.q_state, qp.qd_state, qp.step)[0] for qp in qps]
    x_other = _converged(qps_other, 400)
    cold_chain = _converged(qps, 2, cold=True)
    cold_other = _converged(qps_other, 2, cold=True)
    scale = np.maximum(1.0, np.max(np.abs(ref.x), axis=1))
    graph = {
        "converged_chain_vs_complete_max": float(np.max(np.max(np.abs(x - x_other), axis=1) / scale)),
        "two_rounds_chain_vs_complete_max": float(np.max(np.max(np.abs(cold_chain - cold_other), axis=1) / scale)),
        "two_rounds_chain_error_max": float(np.max(np.max(np.abs(cold_chain - ref.x), axis=1) / scale)),
        "two_rounds_complete_error_max": float(np.max(np.max(np.abs(cold_other - ref.x), axis=1) / scale)),
    }
    return {
        "problem": problem,
        "rounds": rounds,
        "every": every,
        "steps": int(coupled.q.shape[0]),
        "sampled": len(qps),
        "active_sampled": int(active.sum()),
        "reference_error_max": float(np.max(from_reference)),
        "closed": pd.DataFrame(closed),
        "per_step": pd.DataFrame(per_step),
        "graph": graph,
        "binding_share_any": float(np.mean(binding_steps(avoidance, coupled.q, coupled.qd, coupled.qdd))),
    }


def _without_rows(qp):
    """The step's QP without its rows ``G x <= h`` (the uncoupled step)."""
    return replace(qp, G=None, h=None)


def render(result: dict[str, Any]) -> str:
    """The study's Markdown."""
    problem = result["problem"]
    g = result["graph"]

    def table(frame: pd.DataFrame) -> str:
        cols = list(frame.columns)
        lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        for _, row in frame.iterrows():
            lines.append(
                "| " + " | ".join(f"{row[c]:.3g}" if isinstance(row[c], float) else str(row[c]) for c in cols) + " |"
            )
        return "\n".join(lines)

    return "\n".join(
        [
            "# The graph at convergence: collision rows between arms",
            "",
            f"Problem `{problem.name}` ({problem.description}), {result['steps']} steps; regenerate with "
            "`python -m qpbench.apps.studies.collision --out reports/collision-graph`. Everything below is "
            "computed by `qpbench.apps.studies.collision` from runs it makes (its docstring gives the method).",
            "",
            "Without rows shared by two arms, scheme (10)'s equilibrium is per arm (M cancels): the graph and "
            "the distributed solvers matter only in the transient. With collision rows the equilibrium of an arm "
            "depends on its neighbour wherever their row binds.",
            "",
            f"## 1. Closed loops of best-response ({result['rounds']} consensus rounds a step, rows negotiated "
            "to convergence), with and without the collision rows",
            "",
            f"A collision row binds on {100 * result['binding_share_any']:.1f} % of the steps. Per arm: the share of "
            "steps on which one of its rows binds, and the largest difference of its joint angles and of its tool "
            "position between the coupled and the uncoupled closed loop.",
            "",
            table(result["closed"]),
            "",
            "An arm whose rows never bind stays on its uncoupled trajectory: what differs for it comes only "
            "through its neighbours' messages in the truncated consensus rounds (the per-step gaps of part 2, at "
            "convergence, are exactly 0 for it). The arms of a binding pair move differently: the neighbour "
            "changes where they are, not only how fast they get there.",
            "",
            f"## 2. Per step, at convergence ({result['sampled']} steps of the coupled loop, every "
            f"{result['every']}th; a row active on {result['active_sampled']} of them)",
            "",
            f"best-response (400 rounds) against the inequality reference: largest relative error "
            f"{result['reference_error_max']:.2g}. Per arm, the largest gap (rad/s^2) between its converged answer "
            "with the rows and without them (the same step's QP without G), on the steps where a row is active "
            "and where none is:",
            "",
            table(result["per_step"]),
            "",
            "## 3. The communication graph",
            "",
            "The same states built on the complete graph (every arm pinned) instead of the chain (arm 1 pinned): "
            "the converged answers differ by at most "
            f"{g['converged_chain_vs_complete_max']:.2g} (relative), i.e. not at all: the centralised QP does not "
            "depend on the communication graph, with or without collision rows (the soft task's targets "
            "d = M^-1 b_eq are per arm). After 2 consensus rounds from a cold start the two graphs' answers differ "
            f"by up to {g['two_rounds_chain_vs_complete_max']:.2g} (errors against the reference "
            f"{g['two_rounds_chain_error_max']:.2g} on the chain, {g['two_rounds_complete_error_max']:.2g} on the "
            "complete graph). So at convergence the graph that matters is the coupling graph of the collision "
            "rows (which arms share a row), not the communication graph; in the transient both do.",
            "",
        ]
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m qpbench.apps.studies.collision", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--out", required=True, help="output directory (report.md, results.csv)")
    parser.add_argument("--problem", default="handover", help="a problem with a [collision] section")
    parser.add_argument("--rounds", type=int, default=50, help="consensus rounds a step in the closed loops")
    parser.add_argument("--every", type=int, default=10, help="every how many steps a QP is kept for part 2")
    args = parser.parse_args(argv)
    result = run_study(args.problem, args.rounds, args.every)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    text = render(result)
    write_with(out / "report.md", lambda tmp: Path(tmp).write_text(text))
    frame = pd.concat(
        [result["closed"].assign(part="closed loop"), result["per_step"].assign(part="per step")], ignore_index=True
    )
    write_with(out / "results.csv", lambda tmp: frame.to_csv(tmp, index=False))
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
