"""``qpbench export``: the QP sequence of a closed-loop run with the exact backend, on disk.

Layout of the export directory:

- ``step_000000.npz``, ...: one QP per step, written by :meth:`qpsolvers.Problem.save` (dense
  matrices, as that format stores them), so :meth:`qpsolvers.Problem.load` reads each back
  unchanged;
- ``states.npz``: arrays ``step``, ``t`` (s), ``q`` (rad) and ``qd`` (rad/s), one row per step, the
  state each QP was built from;
- ``manifest.json``: the resolved problem (every parameter, the robot descriptions inline, the
  topology and the seed) and its hash, from which :func:`rebuild_step` rebuilds any step.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import qpsolvers

from . import __version__
from .atomic import write_text, write_with
from .backends import create_backend
from .problem import Problem, problem_from_dict
from .qp import QPSnapshot
from .simulate import rollout

MANIFEST = "manifest.json"
STATES = "states.npz"


def step_file(k: int) -> str:
    """File name of step ``k``'s QP."""
    return f"step_{k:06d}.npz"


def export_sequence(problem: Problem, out_dir: str | Path, steps: int | None = None,
                    on_step=None) -> dict[str, Any]:
    """Run ``problem`` in closed loop with the ``exact`` backend and write every QP it solves.

    Args:
        steps: export the QPs of steps ``0..steps`` only (default: the whole run).
    Returns:
        the manifest written.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    states: dict[str, list] = {"step": [], "t": [], "q": [], "qd": []}

    def save(qp: QPSnapshot) -> None:
        exported = qp.dense().to_qpsolvers()

        def writer(tmp: Path) -> None:
            with open(tmp, "wb") as handle:
                exported.save(handle)

        write_with(out_dir / step_file(qp.step), writer)
        states["step"].append(qp.step)
        states["t"].append(qp.t)
        states["q"].append(qp.q_state.copy())
        states["qd"].append(qp.qd_state.copy())

    result = rollout(problem, create_backend("exact"), steps=steps, on_qp=save, on_step=on_step)

    def write_states(tmp: Path) -> None:
        with open(tmp, "wb") as handle:
            np.savez(handle, step=np.array(states["step"], dtype=np.int64), t=np.array(states["t"]),
                     q=np.array(states["q"]), qd=np.array(states["qd"]))

    write_with(out_dir / STATES, write_states)
    manifest = {
        "format": "qpbench-qp-sequence/1",
        "qpbench": __version__,
        "qp_file_format": "qpsolvers.Problem.save (numpy .npz)",
        "problem": problem.resolved,
        "problem_hash": problem.hash,
        "seed": problem.seed,
        "topology": {
            "adjacency": problem.topology().adjacency.tolist(),
            "pinning": problem.topology().pinning.tolist(),
        },
        "steps": len(states["step"]),
        "period": problem.period,
        "status": result.status,
        "failed_step": result.failed_step,
        "reason": result.reason,
        "variables": int(sum(result.joints_per_arm)),
        "equalities": 3 * len(result.joints_per_arm),
    }
    write_text(out_dir / MANIFEST, json.dumps(manifest, indent=2) + "\n")
    return manifest


def load_manifest(export_dir: str | Path) -> dict[str, Any]:
    return json.loads((Path(export_dir) / MANIFEST).read_text())


def load_step(export_dir: str | Path, k: int) -> qpsolvers.Problem:
    """Step ``k``'s QP as :meth:`qpsolvers.Problem.load` reads it."""
    return qpsolvers.Problem.load(str(Path(export_dir) / step_file(k)))


def load_states(export_dir: str | Path) -> dict[str, np.ndarray]:
    with np.load(Path(export_dir) / STATES) as data:
        return {key: data[key] for key in data.files}


def rebuild_step(export_dir: str | Path, k: int) -> QPSnapshot:
    """Rebuild step ``k``'s QP from the manifest and the recorded state, without the QP file."""
    manifest = load_manifest(export_dir)
    problem = problem_from_dict(manifest["problem"], f"{export_dir}/{MANIFEST}")
    states = load_states(export_dir)
    row = int(np.flatnonzero(states["step"] == k)[0])
    builder = problem.instantiate().builder
    qp, _ = builder.build(float(states["t"][row]), states["q"][row], states["qd"][row], k)
    return qp
