"""The memory a run needs, estimated from the problem's sizes before anything is allocated, and
the refusal of a run that would not fit in the machine.

With ``n = K + 1`` steps (``K = time.duration / time.period``), ``s`` arms, ``N`` joints in all,
``n_max`` the most joints of one arm, ``m = 3`` and 8-byte numbers, the estimate adds (bytes):

- **records** of each rollout (the arrays :func:`qpbench.engine.simulate.rollout` preallocates, and the
  positions and tracking errors it derives at the end): ``8 n (6 + m + 6 s m + 3 N + s)``;
- **graph matrices**: the validation's sparse graph (``16`` bytes per stored entry, ``2 E`` for
  ``E`` edges) and the dense ``s x s`` matrices the builder forms (``W``, the degree diagonal,
  ``L`` and ``L + V`` at once: ``4 x 8 s^2``);
- **QP matrices** of the builder: the identity ``P`` (``8 N^2`` when dense) and one ``A_eq``
  (dense ``8 m s N``, or CSC: 12 bytes per entry, ``m N (1 + 2 E / s)`` entries);
- with ``--record-every`` ``e`` for ``qpbench run``: the **steps tables** of one rollout at a
  time, twice at their peak (the columns and the Arrow table written): ``steps.parquet``'s team
  table, ``n`` rows of :data:`TEAM_COLUMNS` numbers, and ``arms.parquet``'s per-arm table,
  ``k s`` rows of ``15 + 3 n_max`` numbers at the ``k = ceil(n / e) + 5 N + 2 s`` kept steps
  (:func:`qpbench.core.records.kept_steps`: every ``e``-th step and the extremes);
- for the open loop: the **reference sequence** as what rebuilds each step
  (:class:`qpbench.engine.replay.RebuiltQPs`: ``t``, the step, ``q``, ``qd`` and the exact
  ``x*``, ``y*``, ``8 (2 + 3 N + m s)`` bytes a step, 1.4 kB on the pentagram; the dense
  snapshots it replaced took 22 kB), one QP built at a time, and each replay's per-step
  metrics and times (:data:`REPLAY_COLUMNS` numbers a step, one replay per solver);
- the **report**: the tables read back for the figures (the team and per-arm tables of every
  solver, the open loop's per-step table; twice: Arrow and pandas) and a fixed
  :data:`REPORT_BYTES` for matplotlib's figures and the readers' machinery (measured on the
  pentagram's report, ``qpbench report DIR``: 260 MiB over the imports for the default run's
  six solvers, of which the tables 150 MiB).

The **output** (:func:`output_estimate`) is the same tables' values at the bytes a value that
Parquet's encoding gave on the default run's files (:data:`FILE_BYTES_PER_VALUE`) and the
figures (:data:`FIGURE_BYTES` a solver, :data:`FIGURE_BYTES_FIXED` a run): 14.6-15.0 MB measured
against 16.2 MB estimated for ``qpbench run pentagram`` (``tests/core/test_resources.py`` checks
a short run within a factor of 2).

It is an estimate (Python objects, pinocchio's data, the loaded kernels and the solvers' own
libraries and workspaces are left out), accurate to the leading terms and above the measure: on
``qpbench run pentagram``, whose rollouts are recorded as each finishes, 354 MiB estimated against
a peak of 531-552 MiB over the about 300 MiB resident at the check (the records of six whole
rollouts, 576 MiB estimated, before they were recorded as each finished: a peak of 816-838 MiB);
:func:`check_memory` refuses a run whose estimate exceeds the memory available
(``MemAvailable`` of ``/proc/meminfo``; ``$QPBENCH_MEMORY_GIB`` sets a lower budget), with the
estimate by part and the way out.
"""

from __future__ import annotations

import math
import os
import resource
from dataclasses import dataclass, field
from typing import Any

from qpbench.core.errors import ProblemFileError
from qpbench.core.topology import DENSE_TOPOLOGY_ARMS

GIB = 1024**3
#: The report's fixed share (figures, table readers), measured on the pentagram's report.
REPORT_BYTES = 128 * 1024**2
#: Numbers a step of a rollout's team table (``steps.parquet``: solver, step, time, the desired
#: point, the worst tracking and consensus errors, the times and CPU times, iterations, the KKT
#: residuals; the real-time ``rt_*`` columns and a limit's worst violation come on top).
TEAM_COLUMNS = 18
#: Numbers a step of a replay (``open_loop.parquet``: labels, status and reason, times,
#: iterations and the accuracy metrics, :data:`qpbench.analysis.accuracy.METRICS`).
REPLAY_COLUMNS = 24
#: Bytes a value in each file, as Parquet encodes the default run's records (measured on
#: ``qpbench run pentagram``: 5.71 MB for 120 006 x 18 values, 5.18 MB for 48 136 x 33 and 2.03 MB
#: for 120 006 x 24; smooth states compress less than statuses and repeated metrics).
FILE_BYTES_PER_VALUE = {"steps.parquet": 2.7, "arms.parquet": 3.3, "open_loop.parquet": 0.75}
#: The PNG figures of each closed-loop solver (Fig. 3 or Fig. 1, and Fig. 4) and those of a run
#: (the runtime distributions, accuracy against runtime), measured on the pentagram.
FIGURE_BYTES = 285 * 1000
FIGURE_BYTES_FIXED = 180 * 1000
#: Joints per pinocchio model of the team's kinematics at most, and the bytes their ``nv^3``
#: tensors may take in all (:func:`chunk_joints`; :class:`qpbench.core.kinematics.TeamKinematics`).
CHUNK_JOINTS = 96
CHUNK_TENSOR_BYTES = 128 * 1024**2
#: Bytes an arm takes besides its share of the pinocchio models (the Arm and its placement, the
#: problem's per-arm rows, the builder's and the backends' per-arm Python objects), measured.
ARM_BYTES = 16 * 1024
#: Environment variable: a memory budget in GiB below what the machine has (shared machines, tests).
BUDGET_VARIABLE = "QPBENCH_MEMORY_GIB"


class MemoryBudgetError(ProblemFileError):
    """A run would need more memory than the machine has; the message gives the estimate by
    part and the way out."""


class WorkBudgetError(ProblemFileError):
    """A run would not finish in its time budgets (:func:`work_refusal`); the message gives the
    estimate of its work and the way out."""


@dataclass(frozen=True)
class RunSize:
    """The sizes that decide a run's memory: steps ``n = K + 1``, arms ``s``, joints ``N`` (and
    ``n_max`` of one arm), graph edges ``E``, and whether the QP matrices are sparse."""

    steps: int
    arms: int
    joints: int
    max_arm_joints: int
    edges: int
    sparse: bool
    m: int = 3

    @property
    def a_eq_bytes(self) -> int:
        """One ``A_eq`` (``m s x N``): dense, or CSC with its block pattern ``(L + V) kron I_m``."""
        if not self.sparse:
            return 8 * self.m * self.arms * self.joints
        entries = self.m * self.joints * (1 + 2 * self.edges / max(self.arms, 1))
        return int(12 * entries + 8 * (self.joints + 1))


@dataclass
class MemoryEstimate:
    """Bytes by part (see the module docstring), and the fields or options that set each part."""

    parts: dict[str, int] = field(default_factory=dict)
    causes: dict[str, str] = field(default_factory=dict)
    sparse: bool = False  # the QP matrices are sparse (CSC)
    lower_bound: bool = False  # from sizes known so far (one joint per arm, no edge)

    @property
    def total(self) -> int:
        return sum(self.parts.values())

    def add(self, part: str, nbytes: float, cause: str) -> None:
        self.parts[part] = self.parts.get(part, 0) + int(nbytes)
        self.causes[part] = cause

    def describe(self) -> str:
        """``about X GiB: part Y GiB (cause), ...``, largest part first (``at least`` for a
        lower bound)."""
        order = sorted(self.parts, key=self.parts.get, reverse=True)
        return f"{'at least' if self.lower_bound else 'about'} {gib(self.total)}: " + "; ".join(
            f"{part} {gib(self.parts[part])} ({self.causes[part]})" for part in order if self.parts[part]
        )


def gib(nbytes: float) -> str:
    """A byte count in GiB (three significant digits), or MiB below 0.1 GiB."""
    if nbytes < 0.1 * GIB:
        return f"{nbytes / 1024**2:.3g} MiB"
    return f"{nbytes / GIB:.3g} GiB"


def graph_edges(kind: str, arms: int, topology: dict[str, Any]) -> int:
    """The number of edges ``E`` of a graph of the problem file's ``topology`` table, counted
    without building it (the expected count for a random geometric graph: ``pi r^2`` of the
    pairs, the unit square's edges neglected)."""
    pairs = arms * (arms - 1) // 2
    if kind in ("chain", "star"):
        return max(arms - 1, 0)
    if kind == "ring":
        return arms if arms >= 3 else max(arms - 1, 0)
    if kind == "grid":
        return 2 * arms
    if kind == "complete":
        return pairs
    if kind == "edges":
        edges = topology.get("edges")
        return len(edges) if isinstance(edges, list) else 0
    if kind == "adjacency":
        matrix = topology.get("adjacency")
        if isinstance(matrix, list):
            return sum(1 for row in matrix if isinstance(row, list) for v in row if v) // 2
        return 0
    if kind == "random-geometric":
        radius = topology.get("radius")
        if isinstance(radius, (int, float)) and not isinstance(radius, bool) and radius > 0:
            return int(pairs * min(1.0, math.pi * float(radius) ** 2))
        return 0
    return 0


def chunk_joints(joints: int, most: int = CHUNK_JOINTS, budget: float = CHUNK_TENSOR_BYTES) -> int:
    """Joints per pinocchio model of a team of ``joints`` joints
    (:class:`qpbench.core.kinematics.TeamKinematics`): the largest ``c <= most`` with
    ``32 joints c^2 <= budget`` (bytes: the models' ``nv^3`` tensors in all), at least 1 (a model
    then holds one arm)."""
    if joints <= 0:
        return most
    return int(max(1, min(most, math.isqrt(int(budget // (32 * joints))))))


def pinocchio_data_bytes(nv: int) -> int:
    """The memory (bytes) of one pinocchio model of ``nv`` joints and its ``Data``, fitted to
    peak resident memory measured on UR5 chunks of 1, 2, 4 and 16 arms (0.10, 0.16, 0.68 and
    33 MiB): a fixed 90 KiB, 2 KiB a joint, the ``nv x nv`` matrices (200 bytes each entry in
    all) and the four ``nv^3`` tensors of second derivatives (32 bytes each entry in all)."""
    return int(90 * 1024 + 2048 * nv + 200 * nv**2 + 32 * nv**3)


def kinematics_bytes(size: RunSize) -> int:
    """The team's pinocchio models (:class:`qpbench.core.kinematics.TeamKinematics`: models of
    :func:`chunk_joints` joints, ``n_max`` a chunk at least) and the per-arm objects
    (:data:`ARM_BYTES` an arm: the arm, its placement, its offset, its rows of the problem's
    tables)."""
    s, N, nmax = size.arms, size.joints, max(size.max_arm_joints, 1)
    if s <= 0:
        return 0
    per_chunk = max(1, chunk_joints(N) // nmax)  # arms of a model
    chunks = math.ceil(s / per_chunk)
    return chunks * pinocchio_data_bytes(min(per_chunk, s) * nmax) + ARM_BYTES * s


def graph_bytes(size: RunSize) -> int:
    """The graph's matrices: the validation's sparse graph (16 bytes per stored entry, ``2 E``
    for ``E`` edges), then dense ``s x s`` arrays (``W``, the degree diagonal, ``L``, ``L + V``
    at once: ``4 x 8 s^2``) up to :data:`qpbench.core.topology.DENSE_TOPOLOGY_ARMS` arms, or
    sparse above (``W``, ``L``, ``L + V`` and the builder's and backends' copies: six CSR
    matrices of ``2 E + s`` entries, 12 bytes each, and the per-arm neighbour lists of the
    distributed solvers, 300 bytes an edge end)."""
    s, E = size.arms, size.edges
    validation = 16 * 2 * E
    if s <= DENSE_TOPOLOGY_ARMS:
        return validation + 4 * 8 * s * s
    return validation + 6 * 12 * (2 * E + s) + 300 * 2 * E


def problem_estimate(size: RunSize) -> MemoryEstimate:
    """What every command that runs the problem allocates: one rollout's records, the graph
    matrices, the team's pinocchio models and the builder's QP matrices."""
    n, s, N, m = size.steps, size.arms, size.joints, size.m
    estimate = MemoryEstimate()
    estimate.add(
        "records",
        8 * n * (6 + m + 6 * s * m + 3 * N + s),
        f"{n} steps (time.duration / time.period) x {s} arms, {N} joints",
    )
    dense_graph = s <= DENSE_TOPOLOGY_ARMS
    estimate.add(
        "graph matrices",
        graph_bytes(size),
        f"{'dense' if dense_graph else 'sparse'} s x s matrices of the consensus operator, s = arms.count = {s}; "
        f"{size.edges} edges",
    )
    estimate.add(
        "kinematics",
        kinematics_bytes(size),
        f"pinocchio models of {chunk_joints(N)} joints at most for {s} arms (arms.count), {N} joints",
    )
    dense_p = 0 if size.sparse else 8 * N * N
    # one A_eq for the step built and one for the step before (still held), and the builder's
    # pattern (16 bytes an entry: coefficient and source, _Assembly)
    entries = size.a_eq_bytes / 12 if size.sparse else m * s * N
    estimate.add(
        "QP matrices",
        dense_p + 2 * size.a_eq_bytes + 16 * entries,
        f"dense P and A_eq of {N} variables (simulation.matrix_format)"
        if not size.sparse
        else f"sparse A_eq of {N} variables on a graph of {size.edges} edges (topology.graph)",
    )
    estimate.sparse = size.sparse
    return estimate


def dense_workspace(size: RunSize) -> int:
    """Bytes a solver that densifies the QP allocates: dense ``P`` (``N x N``) and ``A``
    (``m s x N``) of float64, twice (the dense copy handed over and the solver's own),
    ``2 x 8 (N^2 + m s N)``."""
    N, s, m = size.joints, size.arms, size.m
    return 2 * 8 * (N * N + m * s * N)


def dense_solver_reason(problem, label: str, available: int | None = None) -> str | None:
    """Why the solver ``label``, which densifies the QP, cannot run ``problem`` here: its dense
    matrices (:func:`dense_workspace`) with one rollout of the problem (:func:`problem_estimate`)
    need more than the memory available (:func:`available_memory` unless given); None when
    they fit or the memory is not known. The run records such a solver ``not-applicable`` with
    this reason instead of refusing every solver."""
    available = available_memory() if available is None else available
    if available is None:
        return None
    size = size_of(problem)
    needed = dense_workspace(size) + problem_estimate(size).total
    if needed <= available:
        return None
    return (
        f"{label} densifies the QP: its dense P and A of {size.joints} variables with one rollout need "
        f"{gib(needed)}, more than the {gib(available)} available (a solver that keeps the QP sparse or "
        "structured runs it: exact-structured, osqp, clarabel, proxsuite-sparse, best-response)"
    )


def kept_rows(size: RunSize, record_every: int) -> int:
    """Rows of a rollout's per-arm table (``arms.parquet``) at ``record_every``: ``s`` arms at the
    ``ceil(n / e) + 5 N + 2 s`` kept steps at most (every step when that is more than ``n``)."""
    n, s, N = size.steps, size.arms, size.joints
    return s * min(n, math.ceil(n / max(record_every, 1)) + 5 * N + 2 * s)


def table_values(size: RunSize, record_every: int) -> dict[str, int]:
    """Numbers one rollout writes per file: ``steps.parquet`` (the team's scalars, every step),
    ``arms.parquet`` (:func:`kept_rows` of ``15 + 3 n_max``), and one replay ``open_loop.parquet``."""
    return {
        "steps.parquet": size.steps * TEAM_COLUMNS,
        "arms.parquet": kept_rows(size, record_every) * (15 + 3 * size.max_arm_joints),
        "open_loop.parquet": size.steps * REPLAY_COLUMNS,
    }


def run_estimate(
    size: RunSize,
    solvers: int = 1,
    record_every: int = 1,
    closed_loop: bool = True,
    open_loop: bool = False,
    dense_solvers: int = 0,
    recorded: bool = False,
) -> MemoryEstimate:
    """What ``qpbench run`` allocates: :func:`problem_estimate` with the records of every
    solver's rollout (closed loop; ``recorded``, a run with an output directory, whose rollouts are
    recorded as each finishes: the rollout in progress whole and each finished one at its kept
    steps, ``1 / record_every`` of its arrays), the steps tables written at ``record_every`` and read back by
    the report, the open loop's reference sequence and replays, and the dense matrices of the
    ``dense_solvers`` solvers that densify the QP (``P`` and ``A``, twice: the dense copy handed
    over and the solver's own, ``2 x 8 (N^2 + m s N)`` each; one solver at a time)."""
    estimate = problem_estimate(size)
    n, s, N, m = size.steps, size.arms, size.joints, size.m
    count = max(solvers, 1)
    values = table_values(size, record_every)
    if dense_solvers > 0:
        estimate.add(
            "solver workspaces",
            dense_workspace(size),
            f"{dense_solvers} solver(s) that densify the QP (--solvers): dense P and A of {N} variables",
        )
    if closed_loop:
        per_rollout = estimate.parts["records"]
        held = per_rollout * (count - 1) // (record_every if recorded else 1)
        kept = f", the finished ones at every {record_every}-th step" if recorded else ""
        estimate.add("records", held, f"{n} steps x {s} arms, {N} joints, for each of {solvers} solver(s){kept}")
        tables = 8 * (values["steps.parquet"] + values["arms.parquet"])
        estimate.add(
            "steps tables",
            2 * tables,
            f"steps.parquet and arms.parquet, one rollout at a time: {kept_rows(size, record_every)} per-arm "
            f"rows at --record-every {record_every}",
        )
        estimate.add(
            "report", 2 * count * tables, f"the tables read back for the figures, at --record-every {record_every}"
        )
    if closed_loop or open_loop:
        estimate.add("report", REPORT_BYTES, estimate.causes.get("report", "figures and table readers"))
    if open_loop:
        estimate.add(
            "reference sequence",
            8 * n * (2 + 3 * N + m * s) + count * 8 * values["open_loop.parquet"],
            f"the states and exact solutions of the {n} QPs of the open loop, and {solvers} replay(s) of them",
        )
        estimate.add("report", 2 * count * 8 * values["open_loop.parquet"], estimate.causes["report"])
    return estimate


def output_estimate(
    size: RunSize,
    solvers: int = 1,
    record_every: int = 1,
    closed_loop: bool = True,
    open_loop: bool = False,
    replays: int | None = None,
) -> dict[str, int]:
    """The bytes ``qpbench run`` writes, by file: each Parquet file's values (:func:`table_values`
    of ``solvers`` rollouts and ``replays`` replays, one per solver unless given: a warm-starting
    solver replayed cold too is two) at :data:`FILE_BYTES_PER_VALUE`, and the figures
    (:data:`FIGURE_BYTES` per closed-loop solver, :data:`FIGURE_BYTES_FIXED` a run); the CSV
    tables, ``run.json`` and ``report.md`` (tens of kB) are left out."""
    count = max(solvers, 1)
    runs = {"steps.parquet": count, "arms.parquet": count, "open_loop.parquet": count if replays is None else replays}
    values = table_values(size, record_every)
    files = ["steps.parquet", "arms.parquet"] if closed_loop else []
    files += ["open_loop.parquet"] if open_loop else []
    out = {name: int(runs[name] * values[name] * FILE_BYTES_PER_VALUE[name]) for name in files}
    if closed_loop or open_loop:
        out["figures"] = (count * FIGURE_BYTES if closed_loop else 0) + FIGURE_BYTES_FIXED
    return out


def peak_rss() -> dict[str, int]:
    """The peak resident memory (bytes) so far of this process (``self``) and of its waited-for
    child processes (``children``, the largest of them: worker processes of ``--isolate``), from
    ``getrusage`` (``ru_maxrss``, KiB on Linux); C++ allocations (pinocchio, the solvers) count."""
    self_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    children_kib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return {"self": int(self_kib) * 1024, "children": int(children_kib) * 1024}


def current_rss() -> int | None:
    """The resident memory (bytes) of this process now (``VmRSS`` of ``/proc/self/status``), or
    None where that file is not."""
    try:
        with open("/proc/self/status") as handle:
            for line in handle:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def available_memory() -> int | None:
    """The memory a run may take (bytes): ``MemAvailable`` of ``/proc/meminfo`` (or the free
    physical pages), capped by ``$QPBENCH_MEMORY_GIB``; None when neither is known."""
    found = None
    try:
        with open("/proc/meminfo") as handle:
            for line in handle:
                if line.startswith("MemAvailable:"):
                    found = int(line.split()[1]) * 1024
                    break
    except OSError:
        pass
    if found is None:
        try:
            found = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            found = None
    budget = os.environ.get(BUDGET_VARIABLE)
    if budget:
        try:
            limit = int(float(budget) * GIB)
        except ValueError:
            raise ProblemFileError(f"${BUDGET_VARIABLE}", None, f"must be a number of GiB, got {budget!r}") from None
        found = limit if found is None else min(found, limit)
    return found


#: What to do about each part of an estimate that does not fit.
WAYS_OUT = {
    "records": "fewer steps (a shorter time.duration or a longer time.period, --set time.duration=...), "
    "fewer arms, or fewer solvers per run",
    "graph matrices": "fewer arms, or a sparser graph (topology.graph)",
    "kinematics": "fewer arms (arms.count)",
    "limit costs": "fewer arms (arms.count)",
    "QP matrices": "sparse QP matrices (--set simulation.matrix_format='\"sparse\"')",
    "steps tables": "--record-every N (keep every N-th step in steps.parquet; the summary uses every step)",
    "reference sequence": "--mode closed-loop, or --steps K to replay steps 0..K only, or sparse QP matrices",
    "report": "--record-every N (the figures are drawn from the thinned records)",
    "collision rows": "fewer arms in reach of each other (fewer arms, a smaller collision.margin), or no "
    "[collision] table",
    "solver workspaces": "--solvers without the solvers that densify the QP (exact, exact-lu, proxsuite, daqp, "
    "the dense qpsolvers members; --solvers large-teams keeps large teams sparse end to end)",
}


#: Rows whose contacts and gradient entries :mod:`qpbench.model.collision` computes at once
#: (its ``CHUNK_ROWS``), and the bytes of their temporaries a row (gathered Jacobians, points,
#: normals, moments: about 2 kB with six joints an arm).
COLLISION_CHUNK_ROWS = 1 << 15
COLLISION_ROW_TEMPORARY = 2048


def collision_estimate(rows: int, entries: int, joints: int, dense: bool = False) -> MemoryEstimate:
    """The **collision rows** of :mod:`qpbench.model.collision`, from the candidate pairs its broad
    phase found, before any is built: ``R = rows`` rows of ``G x <= h`` with ``entries`` stored
    entries in all (the joints of both arms of each row), over ``N = joints`` joints. Per step the
    rows' gradient is formed as its stored entries and their CSR and CSC forms (8 + 12 + 12 bytes
    an entry), and the builder holds the rows of the step built and of the step before (12 bytes
    an entry, 8 a row pointer), ``h``, the distances, the nearest points and normals (8 + 8 + 48 +
    24 bytes a row), the pair table (32 bytes a row) and the batched temporaries of the rows
    computed at once (:data:`COLLISION_CHUNK_ROWS` at most, :data:`COLLISION_ROW_TEMPORARY` bytes
    a row); in a ``dense`` QP, ``G`` is a dense ``R x N`` array as well (``8 R N``)."""
    estimate = MemoryEstimate()
    chunk = COLLISION_ROW_TEMPORARY * min(rows, COLLISION_CHUNK_ROWS)
    estimate.add(
        "collision rows",
        (8 * rows * joints if dense else 0)
        + 32 * entries
        + 2 * (12 * entries + 8 * (rows + 1))
        + (88 + 32) * rows
        + chunk,
        f"{rows} collision rows ({entries} entries{f'; a dense {rows} x {joints} G' if dense else ''}) between "
        "the arms in reach of each other (collision.margin, arms.count)",
    )
    return estimate


def check_collision_memory(
    rows: int, entries: int, joints: int, source: str = "[collision]", dense: bool = False
) -> MemoryEstimate:
    """Refuse (:func:`check_memory`, field ``collision.margin``) collision rows that do not fit in
    the memory available now; returns their estimate (:func:`collision_estimate`)."""
    estimate = collision_estimate(rows, entries, joints, dense)
    check_memory(estimate, source, "collision.margin")
    return estimate


SPARSE_QP_WAY_OUT = "fewer arms or a sparser graph (topology.graph; A_eq has a dense block per edge)"


def check_memory(estimate: MemoryEstimate, source: str, field: str | None = None, available: int | None = None) -> None:
    """Raise :class:`MemoryBudgetError` (naming ``source`` and ``field``) when ``estimate``
    exceeds the memory available (:func:`available_memory` unless given)."""
    available = available_memory() if available is None else available
    if available is None or estimate.total <= available:
        return
    order = sorted(estimate.parts, key=estimate.parts.get, reverse=True)
    ways = [
        (SPARSE_QP_WAY_OUT if p == "QP matrices" and estimate.sparse else WAYS_OUT[p])
        for p in order
        if estimate.parts[p] >= 0.1 * estimate.total and p in WAYS_OUT
    ]
    raise MemoryBudgetError(
        source,
        field,
        f"the run needs {estimate.describe()}, more than the {gib(available)} available; nothing was run. "
        f"To fit: {'; or '.join(ways)}"
        + (f" (${BUDGET_VARIABLE} caps the budget below the machine's)" if os.environ.get(BUDGET_VARIABLE) else ""),
    )


def _field_of(estimate: MemoryEstimate) -> str:
    """The problem field that sets the estimate's largest part."""
    largest = max(estimate.parts, key=estimate.parts.get)
    per_arm = estimate.parts.get("kinematics", 0) + estimate.parts.get("graph matrices", 0)
    if largest == "records" and per_arm >= 0.1 * estimate.total:
        return "arms.count"  # records that many arms make, with their models and graph
    if largest == "QP matrices":
        return "topology.graph" if estimate.sparse else "simulation.matrix_format"
    by_part = {
        "records": "time.period",
        "graph matrices": "arms.count",
        "kinematics": "arms.count",
        "solver workspaces": "arms.count",
        "limit costs": "arms.count",
    }
    return by_part.get(largest, "time.period")


def check_problem_memory(size: RunSize, source: str, lower_bound: bool = False) -> None:
    """The hook of problem validation: refuse a problem whose :func:`problem_estimate` does not
    fit, naming the field behind its largest part; ``lower_bound``: ``size`` is a lower bound
    (the check before the per-arm tables are built)."""
    estimate = problem_estimate(size)
    estimate.lower_bound = lower_bound
    check_memory(estimate, source, _field_of(estimate))


def size_of(problem) -> RunSize:
    """The :class:`RunSize` of a validated :class:`qpbench.spec.problem.Problem` (one pinocchio model
    per robot kind, not per arm)."""
    joints = problem.arms.joints  # counted on validation (ArmsSection)
    topology = problem.spec.topology
    fmt = problem.simulation.matrix_format
    return RunSize(
        steps=problem.steps + 1,
        arms=len(joints),
        joints=sum(joints),
        max_arm_joints=max(joints),
        edges=graph_edges(topology.graph, len(joints), topology.to_table()),
        sparse=fmt == "sparse" or (fmt == "auto" and sum(joints) > 200),
    )


def check_run_memory(
    problem,
    solvers: int,
    record_every: int = 1,
    closed_loop: bool = True,
    open_loop: bool = False,
    steps: int | None = None,
    dense_solvers: int = 0,
    limit_costs: bool = False,
    recorded: bool = False,
) -> MemoryEstimate:
    """The hook of ``qpbench run``: refuse a run whose :func:`run_estimate` does not fit (the
    open loop's sequence counted over steps ``0..steps`` when given; ``dense_solvers`` of the
    solvers densify the QP; ``limit_costs``: the closed loops without each limit type run too,
    :func:`qpbench.engine.limit_cost.limit_costs`, each with an instance of its own beside the
    run's: one more instance's graph, models, QP matrices and records; ``recorded``: the rollouts
    recorded as each finishes, :func:`run_estimate`); returns the estimate."""
    size = size_of(problem)
    estimate = run_estimate(size, solvers, record_every, closed_loop, False, dense_solvers, recorded)
    if limit_costs:
        instance = problem_estimate(size)
        estimate.add(
            "limit costs",
            sum(instance.parts.values()),
            "the closed loops without each limit type (one instance of the problem beside the run's)",
        )
    if open_loop:
        replayed = size.steps if steps is None else min(size.steps, steps + 1)
        short = RunSize(replayed, size.arms, size.joints, size.max_arm_joints, size.edges, size.sparse, size.m)
        sequence = run_estimate(short, solvers, record_every, False, True)
        for part in ("reference sequence", "report"):
            estimate.add(
                part,
                sequence.parts[part] - (REPORT_BYTES if part == "report" and closed_loop else 0),
                sequence.causes[part],
            )
    check_memory(estimate, problem.source, _field_of(estimate))
    return estimate


# --- the work of a run with collision rows, before it is done -----------------------------------


@dataclass(frozen=True)
class SolveCost:
    """A backend's cost on the QPs of a step with collision rows, as a power law in the QP's
    stored nonzeros ``z`` (``P``'s upper triangle, ``A``, ``G`` and the finite bounds):
    ``setup_s (z / 1e6)^setup_exponent`` for its set-up on the first QP and ``solve_s (z /
    1e6)^solve_exponent`` for its first solve (``prepare`` and ``solve``), seconds, both fitted
    by least squares in logarithms to the measurements ``measured`` describes."""

    setup_s: float
    setup_exponent: float
    solve_s: float
    solve_exponent: float
    measured: str

    def setup(self, nonzeros: int) -> float:
        return self.setup_s * (nonzeros / 1e6) ** self.setup_exponent

    def solve(self, nonzeros: int) -> float:
        return self.solve_s * (nonzeros / 1e6) ** self.solve_exponent


#: The measured solve costs (:class:`SolveCost`) of the backends calibrated so far, by backend
#: name, at their default settings. Clarabel: step 0 of ``qpbench run swarm`` with
#: ``limits.apply=["acceleration"]``, ``limits.task="soft"``, ``collision.margin=0.05`` at 50, 100,
#: 200, 400, 1000, 2000 and 4000 arms (47 000 to 4.9 million nonzeros; 14 iterations each; set-up
#: 0.026 to 4.4 s, first solve 0.07 to 42 s), one process on a 2-core machine shared with three
#: other jobs: the measured times lie within 0.68-1.41 of the fit (:data:`COST_SCATTER`). At 10 000
#: arms (12.2 million nonzeros) it gives 156 s for the first solve, against 118 s measured.
SOLVE_COSTS: dict[str, SolveCost] = {
    "clarabel": SolveCost(
        setup_s=0.713,
        setup_exponent=1.127,
        solve_s=4.14,
        solve_exponent=1.450,
        measured="swarm with collision rows, 50-4000 arms, 2-core shared machine",
    ),
}
#: How far a measured time lay from its fit at most (a factor): a run is refused only when its
#: estimate divided by it still passes the budget, so that a run the fit overestimates is not
#: refused.
COST_SCATTER = 1.5


@dataclass(frozen=True)
class WorkEstimate:
    """The work of a run with collision rows, before any rollout: the candidate arm pairs of the
    broad phase, the collision rows and their stored entries, the QP of the first step
    (variables, inequality and equality rows, stored nonzeros ``z`` as :class:`SolveCost` counts
    them), the steps, and the first step's QP build as measured (s); ``solves`` the estimated
    set-up and first solve (s) of each solver with a :data:`SOLVE_COSTS` entry, by label."""

    pairs: int
    rows: int
    entries: int
    variables: int
    constraints: int
    nonzeros: int
    steps: int
    build_s: float
    solves: dict[str, tuple[float, float]] = field(default_factory=dict)

    def describe(self) -> str:
        """One line: the sizes, the measured build and each solver's estimate."""
        solves = "".join(
            f"; {label}'s set-up about {setup:.3g} s and first solve about {solve:.3g} s"
            for label, (setup, solve) in self.solves.items()
        )
        return (
            f"{self.pairs} candidate arm pairs, {self.rows} collision rows ({self.entries} entries), a QP of "
            f"{self.variables} variables, {self.constraints} rows and {self.nonzeros} nonzeros; the first step's QP "
            f"built in {self.build_s:.3g} s (measured), {self.steps} steps{solves}"
        )


def solve_estimates(nonzeros: int, backends: dict[str, str]) -> dict[str, tuple[float, float]]:
    """The estimated set-up and first solve (s) of each backend (label to backend name) with a
    :data:`SOLVE_COSTS` entry, on a QP of ``nonzeros`` stored nonzeros."""
    out = {}
    for label, name in backends.items():
        cost = SOLVE_COSTS.get(name)
        if cost is not None:
            out[label] = (cost.setup(nonzeros), cost.solve(nonzeros))
    return out


def work_refusal(work: WorkEstimate, step_budget: float | None, run_budget: float | None) -> str | None:
    """Why the run cannot finish in its budgets (s; None: unbounded), or None. Refused, each
    estimate divided by :data:`COST_SCATTER` first: a solver whose first solve passes the per-step
    budget (a solve in native code that the watchdog cannot interrupt); a solver whose set-up, or
    whose steps (the measured build and the first solve, every step), pass the run budget; the
    steps' builds alone passing the run budget."""
    why = []
    rows = work.steps * work.build_s
    for label, (setup, solve) in work.solves.items():
        if step_budget is not None and solve / COST_SCATTER > step_budget:
            why.append(f"{label}'s first solve (about {solve:.3g} s) passes the per-step budget of {step_budget:g} s")
        elif run_budget is not None and (setup + work.steps * (solve + work.build_s)) / COST_SCATTER > run_budget:
            total = setup + work.steps * (solve + work.build_s)
            why.append(f"{label}'s run (about {total:.3g} s) passes the run budget of {run_budget:g} s")
    if not why and run_budget is not None and rows / COST_SCATTER > run_budget:
        why.append(
            f"building the {work.steps} steps' QPs (about {rows:.3g} s) passes the run budget of {run_budget:g} s"
        )
    if not why:
        return None
    return (
        f"the run would not finish in its time budget: {'; '.join(why)} ({work.describe()}); nothing was run. "
        f"To fit: fewer arms (arms.count) or fewer collision links (collision.links), fewer steps (time.duration), "
        "--solvers without the solvers named, or a larger --step-budget / --run-budget"
    )
