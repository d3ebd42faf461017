"""``qpbench export``: the QP sequence of a closed-loop run with the exact solution, on disk.

Layout of the export directory:

- ``step_000000.npz``, ...: one QP per step, in one of two formats (``qp_file_format`` in the
  manifest; :func:`load_step` reads both):

  - ``dense``: written by :meth:`qpsolvers.Problem.save`, which stores dense matrices, so
    :meth:`qpsolvers.Problem.load` reads each back unchanged (the default for teams below the
    builder's sparse threshold);
  - ``sparse``: the same vectors, and each matrix ``M`` of ``P, A, G`` as its CSC arrays
    ``M_data``, ``M_indices``, ``M_indptr``, ``M_shape`` (numpy ``.npz``, no pickles), so that no
    dense ``N x N`` matrix is ever formed for a large team; a key ``qpbench_format`` names the
    format. (qpsolvers' own ``save`` densifies, hence this format.)
  Both formats also hold the step's reference solution (``ref_x``, the duals ``ref_y_eq``,
  ``ref_y_box``, ``ref_y_ineq``, the active set ``ref_active_box``/``ref_active_ineq``, the
  cross-check ``ref_disagreement``, the certificate ``ref_kkt_error`` and ``ref_kkt_bound``, ``ref_status``
  and ``ref_solver``; :func:`load_reference`;
  :mod:`qpbench.analysis.inequality_reference`), for equality-only steps (the exact KKT solution) and for steps
  with bounds alike.
- ``states.npz``: arrays ``step``, ``t`` (s), ``q`` (rad) and ``qd`` (rad/s), one row per step, the
  state each QP was built from;
- ``manifest.json``: the resolved problem (every parameter, the robot descriptions inline, the
  topology and the seed) and its hash, from which :func:`rebuild_step` rebuilds any step.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import qpsolvers
import scipy.sparse as sp

from qpbench.analysis.inequality_reference import StepReference, step_arrays
from qpbench.backends import create_backend
from qpbench.core.arguments import check_steps
from qpbench.core.atomic import write_text, write_with
from qpbench.core.errors import RecordFileError
from qpbench.core.qp import QPSnapshot
from qpbench.core.version import __version__
from qpbench.engine.replay import reference_backend
from qpbench.engine.simulate import rollout
from qpbench.model.arms import problem_topology
from qpbench.model.instance import instantiate
from qpbench.spec.problem import Problem

MANIFEST = "manifest.json"
STATES = "states.npz"


def step_file(k: int) -> str:
    """File name of step ``k``'s QP."""
    return f"step_{k:06d}.npz"


#: Value of the ``qpbench_format`` key of a sparse QP file.
SPARSE_FORMAT = "qpbench-csc-qp/1"
QP_FILE_FORMATS = ("auto", "dense", "sparse")


def save_qp_sparse(qp: QPSnapshot, handle, extra: dict[str, np.ndarray] | None = None) -> None:
    """Write ``qp`` in the sparse format (CSC arrays per matrix) to an open binary file, with the
    ``extra`` arrays (the step's reference solution)."""
    arrays: dict[str, np.ndarray] = {"qpbench_format": np.array(SPARSE_FORMAT), **(extra or {})}
    for name in ("P", "A", "G"):
        M = getattr(qp, name)
        if M is None:
            continue
        csc = sp.csc_matrix(M)
        arrays.update(
            {
                f"{name}_data": csc.data,
                f"{name}_indices": csc.indices,
                f"{name}_indptr": csc.indptr,
                f"{name}_shape": np.array(csc.shape, dtype=np.int64),
            }
        )
    for name in ("q", "b", "h", "lb", "ub"):
        value = getattr(qp, name)
        if value is not None:
            arrays[name] = np.asarray(value)
    np.savez(handle, **arrays)


def load_qp_file(path: str | Path) -> qpsolvers.Problem:
    """A QP file of either format as a :class:`qpsolvers.Problem` (CSC matrices for the sparse
    format). Raises ``ValueError`` naming the file when it is neither."""
    path = Path(path)
    with np.load(path, allow_pickle=False) as data:
        if "qpbench_format" not in data.files:
            if "P" not in data.files:
                raise ValueError(f"{path}: not a QP file (no 'P' and no 'qpbench_format' key)")
            return qpsolvers.Problem.load(str(path))
        found = str(data["qpbench_format"])
        if found != SPARSE_FORMAT:
            raise ValueError(f"{path}: unknown QP file format {found!r}; this qpbench reads {SPARSE_FORMAT!r}")

        def matrix(name):
            if f"{name}_data" not in data.files:
                return None
            shape = tuple(int(v) for v in data[f"{name}_shape"])
            return sp.csc_matrix((data[f"{name}_data"], data[f"{name}_indices"], data[f"{name}_indptr"]), shape=shape)

        def vector(name):
            return data[name].copy() if name in data.files else None

        return qpsolvers.Problem(
            matrix("P"), vector("q"), matrix("G"), vector("h"), matrix("A"), vector("b"), vector("lb"), vector("ub")
        )


def export_sequence(
    problem: Problem,
    out_dir: str | Path,
    steps: int | None = None,
    on_step=None,
    qp_format: str = "auto",
    run_id: str | None = None,
) -> dict[str, Any]:
    """Run ``problem`` in closed loop with the exact solution and write every QP it solves (the
    ``exact`` backend, or ``exact-structured`` for sparse snapshots, which ``exact`` would
    densify).

    Args:
        steps: export the QPs of steps ``0..steps`` only (default: the whole run).
        run_id: recorded in the manifest (``qpbench export`` writes into a staging directory,
            :class:`qpbench.engine.rundir.OutputDirectory`, and gives its id).
        qp_format: ``dense`` (qpsolvers' ``Problem.save``), ``sparse`` (CSC arrays), or ``auto``:
            sparse when the problem's snapshots are sparse (above the builder's threshold).
    Returns:
        the manifest written.
    """
    _check_arguments(problem, out_dir, steps, qp_format)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    writer = SequenceWriter(out_dir, qp_format)
    instance = instantiate(problem)
    result = rollout(
        problem,
        create_backend(reference_backend(instance.builder)),
        instance=instance,
        steps=steps,
        on_qp=writer.save,
        on_step=on_step,
    )
    writer.write_states()
    manifest = _manifest(problem, result, writer, run_id)
    write_text(out_dir / MANIFEST, json.dumps(manifest, indent=2) + "\n")
    return manifest


def _check_arguments(problem: Problem, out_dir: str | Path, steps: int | None, qp_format: str) -> None:
    """:func:`export_sequence`'s arguments, each refused with an error naming it."""
    if qp_format not in QP_FILE_FORMATS:
        raise ValueError(f"qp_format must be one of {list(QP_FILE_FORMATS)}, got {qp_format!r}")
    if not isinstance(problem, Problem):
        raise TypeError(
            f"export_sequence(): argument 'problem' must be a Problem (qpbench.load_problem), got {problem!r:.60}"
        )
    if not isinstance(out_dir, (str, os.PathLike)):
        raise TypeError(
            f"export_sequence(): argument 'out_dir' must be a folder path, got {type(out_dir).__name__} {out_dir!r:.60}"
        )
    check_steps("export_sequence", steps)


class SequenceWriter:
    """Writes each QP of an export with its reference (:class:`StepReference`: primal, duals,
    active set) into ``out_dir``, one file a step (:func:`step_file`) in the format ``qp_format``
    (``auto``: the first snapshot's, sparse or dense), and keeps each step's state ``(t, q, qd)``
    for :data:`STATES`."""

    def __init__(self, out_dir: Path, qp_format: str) -> None:
        self.out_dir = out_dir
        self.qp_format = qp_format
        self.chosen: str | None = None  # the format of the files, decided on the first QP
        self.states: dict[str, list] = {"step": [], "t": [], "q": [], "qd": []}
        self.reference = StepReference()

    def save(self, qp: QPSnapshot) -> None:
        """Write ``qp`` and its reference solution, and keep its state (the rollout's ``on_qp``)."""
        if self.chosen is None:
            self.chosen = ("sparse" if qp.is_sparse else "dense") if self.qp_format == "auto" else self.qp_format
        solution = step_arrays(self.reference.solve(qp))  # the step's reference: primal, duals, active set
        write_with(self.out_dir / step_file(qp.step), _qp_writer(qp, self.chosen, solution))
        self.states["step"].append(qp.step)
        self.states["t"].append(qp.t)
        self.states["q"].append(qp.q_state.copy())
        self.states["qd"].append(qp.qd_state.copy())

    def write_states(self) -> None:
        """The states of every step written, as :data:`STATES` (``step``, ``t`` s, ``q`` rad, ``qd`` rad/s)."""
        states = self.states

        def write(tmp: Path) -> None:
            with open(tmp, "wb") as handle:
                np.savez(
                    handle,
                    step=np.array(states["step"], dtype=np.int64),
                    t=np.array(states["t"]),
                    q=np.array(states["q"]),
                    qd=np.array(states["qd"]),
                )

        write_with(self.out_dir / STATES, write)


def _qp_writer(qp: QPSnapshot, chosen: str, solution: dict[str, np.ndarray]):
    """A writer of ``qp`` and ``solution`` to a temporary path (for :func:`write_with`): CSC arrays
    (:func:`save_qp_sparse`) for ``sparse``, else the keys of ``qpsolvers.Problem.save``."""
    if chosen == "sparse":

        def writer(tmp: Path) -> None:
            with open(tmp, "wb") as handle:
                save_qp_sparse(qp, handle, solution)

        return writer
    exported = qp.dense().to_qpsolvers()

    def writer(tmp: Path) -> None:
        with open(tmp, "wb") as handle:  # the keys of qpsolvers.Problem.save, and the reference
            np.savez(
                handle,
                P=exported.P,
                q=exported.q,
                G=np.array(exported.G),
                h=np.array(exported.h),
                A=np.array(exported.A),
                b=np.array(exported.b),
                lb=np.array(exported.lb),
                ub=np.array(exported.ub),
                **solution,
            )

    return writer


def _manifest(problem: Problem, result, writer: SequenceWriter, run_id: str | None) -> dict[str, Any]:
    """The export's ``manifest.json``: the format, the problem (resolved, hash, seed, graph), the
    steps written and how the rollout ended."""
    return {
        "format": "qpbench-qp-sequence/1",
        "kind": "export",
        "run_id": run_id,
        "problem_name": problem.name,
        "qpbench": __version__,
        "qp_file_format": (
            f"sparse: {SPARSE_FORMAT} (CSC arrays, numpy .npz)"
            if writer.chosen == "sparse"
            else "dense: qpsolvers.Problem.save (numpy .npz)"
        ),
        "problem": problem.resolved,
        "problem_hash": problem.hash,
        "seed": problem.seed,
        "topology": {
            "adjacency": problem_topology(problem).adjacency.tolist(),
            "pinning": problem_topology(problem).pinning.tolist(),
        },
        "steps": len(writer.states["step"]),
        "period": problem.period,
        "status": result.status,
        "failed_step": result.failed_step,
        "reason": result.reason,
        "variables": int(sum(result.joints_per_arm)),
        "equalities": 3 * len(result.joints_per_arm),
    }


def load_manifest(export_dir: str | Path) -> dict[str, Any]:
    """The export's ``manifest.json``; :class:`RecordFileError` naming it when it is missing or
    not a manifest."""
    path = Path(export_dir) / MANIFEST
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RecordFileError(
            f"{path}: no manifest here; is {export_dir} a directory written by qpbench export?"
        ) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RecordFileError(f"{path}: cannot be read as JSON ({exc}); export the sequence again") from None
    except RecursionError:
        raise RecordFileError(f"{path}: cannot be read as JSON (nested too deep); export the sequence again") from None
    if not isinstance(manifest, dict) or not {"problem", "steps"} <= set(manifest):
        raise RecordFileError(
            f"{path}: is not a qpbench export manifest (no 'problem' and 'steps'); export the sequence again"
        )
    return manifest


def _exported_range(export_dir: Path) -> str:
    """``"steps 0..K"`` of an export, from its manifest, for messages (``"?"`` when unreadable)."""
    try:
        count = int(load_manifest(export_dir)["steps"])
    except (RecordFileError, TypeError, ValueError):
        return "steps 0..? (the manifest is unreadable)"
    return f"steps 0..{count - 1}" if count > 0 else "no steps"


def load_step(export_dir: str | Path, k: int) -> qpsolvers.Problem:
    """Step ``k``'s QP (either file format) as a :class:`qpsolvers.Problem`.

    Raises :class:`RecordFileError` naming the file when it is absent (with the range the export
    holds) or unreadable (truncated, not a QP file)."""
    export_dir = Path(export_dir)
    path = export_dir / step_file(k)
    if not path.is_file():
        raise RecordFileError(f"{path}: no such step file; the export {export_dir} holds {_exported_range(export_dir)}")
    try:
        return load_qp_file(path)
    except RecordFileError:
        raise
    except Exception as exc:  # a truncated or foreign file: zipfile, numpy and qpsolvers errors
        raise RecordFileError(
            f"{path}: unreadable QP file ({type(exc).__name__}: {exc}); export the sequence "
            "again, or rebuild this step from the manifest (qpbench.apps.export.rebuild_step)"
        ) from None


def load_reference(export_dir: str | Path, k: int) -> dict[str, np.ndarray]:
    """Step ``k``'s reference solution from its step file: ``x``, ``y_eq``, ``y_box``,
    ``y_ineq``, ``active_box``, ``active_ineq``, ``disagreement``, ``kkt_error``, ``kkt_bound``, ``status``, ``solver``
    (:func:`qpbench.analysis.inequality_reference.step_arrays`)."""
    with np.load(Path(export_dir) / step_file(k), allow_pickle=False) as data:
        return {key[4:]: data[key].copy() for key in data.files if key.startswith("ref_")}


def load_states(export_dir: str | Path) -> dict[str, np.ndarray]:
    path = Path(export_dir) / STATES
    try:
        with np.load(path, allow_pickle=False) as data:
            states = {key: data[key] for key in data.files}
    except FileNotFoundError:
        raise RecordFileError(f"{path}: no states file; export the sequence again") from None
    except Exception as exc:  # truncated or foreign file
        raise RecordFileError(f"{path}: unreadable ({type(exc).__name__}: {exc}); export the sequence again") from None
    missing = {"step", "t", "q", "qd"} - set(states)
    if missing:
        raise RecordFileError(f"{path}: lacks the array(s) {sorted(missing)}; export the sequence again")
    return states


def rebuild_step(export_dir: str | Path, k: int) -> QPSnapshot:
    """Rebuild step ``k``'s QP from the manifest and the recorded state, without the QP file.

    Raises ``TypeError`` for a ``k`` that is not an integer, and :class:`RecordFileError` naming
    ``states.npz`` when it lacks step ``k`` (with the range it holds) or its arrays are not one
    row per step (``step`` integers, ``t`` finite, ``q`` and ``qd`` of the problem's joint count)."""
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)):
        raise TypeError(f"rebuild_step(): argument 'k' must be an integer step number, got {type(k).__name__} {k!r}")
    manifest = load_manifest(export_dir)
    # one step needs no room for a whole run: the manifest's problem is not refused for it
    problem = Problem.from_resolved(manifest["problem"], f"{export_dir}/{MANIFEST}")
    states = load_states(export_dir)
    builder = instantiate(problem).builder
    _check_states(Path(export_dir) / STATES, states, builder.N)
    rows = np.flatnonzero(states["step"] == k)
    if not rows.size:
        held = f"steps {int(states['step'].min())}..{int(states['step'].max())}" if states["step"].size else "no steps"
        raise RecordFileError(f"{Path(export_dir) / STATES}: step {k} is not in this export, which holds {held}")
    row = int(rows[0])
    qp, _ = builder.build(float(states["t"][row]), states["q"][row].copy(), states["qd"][row].copy(), int(k))
    return qp


def _check_states(path: Path, states: dict[str, np.ndarray], joints: int) -> None:
    """Refuse, naming ``path``, states that are not one row per step: ``step`` a vector of
    integers, ``t`` (s) a finite vector as long, ``q`` (rad) and ``qd`` (rad/s) finite arrays of
    that many rows and ``joints`` columns (the problem's total joint count)."""
    step = states["step"]
    if step.ndim != 1 or step.dtype.kind not in "iu":
        raise RecordFileError(
            f"{path}: array 'step' must be a vector of integers, got dtype {step.dtype} and shape {step.shape}; "
            "export the sequence again"
        )
    expected = {"t": (len(step),), "q": (len(step), joints), "qd": (len(step), joints)}
    for key, shape in expected.items():
        value = states[key]
        if value.shape != shape or value.dtype.kind not in "fiu":
            raise RecordFileError(
                f"{path}: array {key!r} has shape {value.shape} (dtype {value.dtype}), expected {shape} numbers "
                f"(one row per step, {joints} joints in the manifest's problem); export the sequence again"
            )
        if not np.all(np.isfinite(value)):
            raise RecordFileError(f"{path}: array {key!r} holds NaN or inf; export the sequence again")
