"""The per-step records of rollouts, and the tables a run directory stores them in.

A run directory (docs/outputs.md) holds them in two files, written one rollout at a time
(:func:`write_tables`): ``steps.parquet``, the team's per-step scalars at every step
(:func:`team_table`), and ``arms.parquet``, the per-arm and per-joint records at the kept steps
(:func:`arms_table`, :func:`kept_steps`); the open loop's per-step records are
``open_loop.parquet`` (:func:`replay_table`). The long format of :func:`steps_frame`
(:meth:`Rollout.to_frame`), one row per solver, step and arm with the team's columns repeated on
each arm's row, is the library's table of one rollout. Its columns and units (``arms.parquet``
has those of an arm, ``steps.parquet`` the team's, with times in ns):

========================  =====================================================================
``solver``, ``step``,     backend name, step index ``k``, time ``t = k tau`` (s), arm number
``t``, ``arm``            (1-based)
``x``, ``y``, ``z``       end-effector position ``f_i(q_i)`` in the world frame (m)
``ax``, ``ay``, ``az``    translated position ``A_i = f_i - h_i`` (m)
``rd_x/y/z``              desired path ``r_d(t)`` (m)
``tracking_error``        ``||A_i - r_d(t)||`` (m)
``ee_speed``              ``||J_i qd_i||`` (m/s)
``consensus_error``       ``||eps_i||``, the arm's block of the consensus error (m)
``qd_norm``, ``qdd_norm`` ``||qd_i||`` (rad/s), ``||qdd_i||`` (rad/s^2)
``solve_time_us``         the step's solve time (microseconds), same on every arm's row
``kkt_residual``          ``||Gamma zeta - Upsilon||_2`` of the step's solution (NaN without duals)
``q_j, qd_j, qdd_j``      joint ``j`` (0-based) of the arm: rad, rad/s, rad/s^2; NaN past the
                          arm's own joint count
``tau_j``, ``sat_j``      MuJoCo plant only: the applied torque of joint ``j`` (N m) and whether
                          its commanded torque passed the limit (1) or not (0)
========================  =====================================================================
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from qpbench.core.datafile import DataFileError, NpzData, Schema, json_field, text_array
from qpbench.core.status import NOT_APPLICABLE, SOLVED, STATUSES

__all__ = [
    "NOT_APPLICABLE",
    "RealtimeTrace",
    "Rollout",
    "arm_norms",
    "steps_frame",
    "open_loop_frame",
    "rollout_from_frame",
    "rollout_arrays",
    "rollout_from_arrays",
    "RECORD_STEPS",
    "auto_record_every",
    "kept_steps",
    "kept_rollout",
    "team_table",
    "arms_table",
    "replay_table",
    "write_tables",
    "rollout_schemas",
    "THINNED_METRICS",
]


_TRACE_DTYPES = {"solved": bool, "skip": np.int8, "latency": float, "delay": np.int64, "miss": bool}
_TRACE_DTYPES.update(budget_hit=bool, applied_from=np.int64, latency_wall=float, latency_cpu=float)
_TRACE_DTYPES.update(fallback=np.int8, active_changes=np.int64)


@dataclass
class RealtimeTrace:
    """The real-time records of a closed loop under ``[realtime]`` (arrays indexed by step ``k``).

    - ``solved``: a solve of step ``k``'s QP started at ``t_k`` (False where the event trigger
      skipped it, ``skip == 1``, or where the solver was still busy with an earlier step,
      ``skip == 2``; 0 where it solved);
    - ``latency``: that solve's latency in periods (measured: its conversion and solve time, plus
      the QP's build when ``count_build``, over ``speed``, divided by the period; fixed: the
      delay; NaN where no solve started);
    - ``delay``: the whole periods after which its answer arrives (``ceil(latency)``; -1 where no
      solve started);
    - ``miss``: its latency passed the deadline (``on_miss = "hold"`` dropped it);
    - ``budget_hit``: it stopped at its iteration budget (status ``iteration-limit``) and its
      iterate was applied;
    - ``applied_from``: the step whose answer drives the arms at step ``k`` (-1 before the first
      arrives: zero acceleration);
    - ``latency_wall``, ``latency_cpu``: the solve's latency in periods on each clock (wall:
      ``time.perf_counter_ns``; CPU: the loop thread's ``time.thread_time_ns``), whichever
      ``clock`` counted toward misses (``latency`` is the one that counted, plus a platform
      profile's extra delay);
    - ``fallback``: what drives the arms at step ``k`` when an answer due by ``t_k`` missed its
      deadline and no newer one has arrived: 0 none (the newest answer), 1 the last command held
      (``on_miss = "hold"``, or ``"late"`` while the late answer is on its way), 2 zero
      acceleration (``on_miss = "zero"``: the velocity held);
    - ``active_changes``: the inequality rows (bounds included) whose activity (a nonzero dual)
      changed since the previous solve (-1 where the solve returned no inequality duals).

    ``settings`` is the resolved ``[realtime]`` table the run used.
    """

    settings: dict
    solved: np.ndarray  # (K+1,) bool
    skip: np.ndarray  # (K+1,) int8: 0 solved, 1 trigger, 2 busy
    latency: np.ndarray  # (K+1,) float, periods
    delay: np.ndarray  # (K+1,) int64, periods
    miss: np.ndarray  # (K+1,) bool
    budget_hit: np.ndarray  # (K+1,) bool
    applied_from: np.ndarray  # (K+1,) int64
    latency_wall: np.ndarray | None = None  # (K+1,) float, periods
    latency_cpu: np.ndarray | None = None  # (K+1,) float, periods
    fallback: np.ndarray | None = None  # (K+1,) int8: 0 none, 1 held, 2 zeroed
    active_changes: np.ndarray | None = None  # (K+1,) int64

    #: The per-step arrays, in the order of :func:`steps_frame`'s ``rt_*`` columns.
    ARRAYS = (
        "solved",
        "skip",
        "latency",
        "delay",
        "miss",
        "budget_hit",
        "applied_from",
        "latency_wall",
        "latency_cpu",
        "fallback",
        "active_changes",
    )
    #: The arrays a trace written before they existed lacks, and what they read as then.
    LATER = {"latency_wall": np.nan, "latency_cpu": np.nan, "fallback": 0, "active_changes": -1}

    def __post_init__(self) -> None:
        for name, value in self.LATER.items():
            if getattr(self, name) is None:
                setattr(self, name, np.full(self.solved.shape, value, dtype=_TRACE_DTYPES[name]))

    def sliced(self, keep: np.ndarray | slice) -> RealtimeTrace:
        """The trace at the steps ``keep`` (an index array or a slice)."""
        return RealtimeTrace(self.settings, *(getattr(self, name)[keep] for name in self.ARRAYS))

    @classmethod
    def from_columns(cls, settings: dict, column) -> RealtimeTrace:
        """The trace from ``column(name)`` (the array of ``rt_<name>``, or None where a file lacks
        it: allowed for the :data:`LATER` arrays only, which then take their defaults)."""
        arrays = []
        for name in cls.ARRAYS:
            values = column(name)
            if values is None and name not in cls.LATER:
                raise ValueError(f"the real-time trace lacks its rt_{name} array")
            arrays.append(None if values is None else np.asarray(values).astype(_TRACE_DTYPES[name]))
        return cls(settings, *arrays)


#: The per-step worst-violation arrays of a :class:`Rollout` (problems with joint limits).
VIOLATION_ARRAYS = ("violation", "violation_abs", "violation_kind", "violation_index")


@dataclass
class Rollout:
    """The records of one closed-loop run (arrays indexed by step ``k = 0..K``).

    Units: ``t`` s; ``position``, ``translated`` (``A_i = f_i - h_i``), ``desired`` (``r_d``) m;
    ``ee_velocity`` m/s; ``tracking_error`` m; ``q`` rad, ``qd`` rad/s, ``qdd`` rad/s^2;
    ``eps`` m, ``epsd`` m/s; times ns. ``qdd`` of a step whose solve failed is NaN.
    """

    solver: str
    problem: str
    problem_hash: str
    status: str
    steps_planned: int
    step: np.ndarray  # (K+1,) step indices
    t: np.ndarray
    position: np.ndarray  # (K+1, s, 3)
    translated: np.ndarray  # (K+1, s, 3)
    desired: np.ndarray  # (K+1, 3)
    ee_velocity: np.ndarray  # (K+1, s, 3)
    tracking_error: np.ndarray  # (K+1, s)
    q: np.ndarray  # (K+1, N)
    qd: np.ndarray
    qdd: np.ndarray
    eps: np.ndarray  # (K+1, m s)
    epsd: np.ndarray
    solve_time_ns: np.ndarray  # (K+1,)
    build_time_ns: np.ndarray
    iterations: np.ndarray
    kkt_residual: np.ndarray  # (K+1,) ||Gamma zeta - Upsilon||_2 from the returned x and duals
    kkt_residual_mean: np.ndarray  # (K+1,) mean of the components of Gamma zeta - Upsilon
    joints_per_arm: list[int]
    q_desired: np.ndarray
    setup_time_ns: int = 0
    failed_step: int | None = None
    reason: str = ""
    noise: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)
    plant: dict = field(default_factory=lambda: {"plant": "kinematic"})  # the plant's settings
    torque: np.ndarray | None = None  # (K+1, N) applied joint torques (N m), MuJoCo plant only
    saturated: np.ndarray | None = None  # (K+1, N) joints whose commanded torque passed its limit
    #: (K+1,) ``||A_eq x - b_eq||_inf`` (m/s^2) of each step's task, hard or soft, for problems with
    #: joint limits (:func:`qpbench.model.limits.task_residual`; NaN where the solve failed), else None
    task_residual: np.ndarray | None = None
    #: (K+1,) each step's worst limit violation for problems with joint limits, else None
    #: (:func:`qpbench.analysis.violations.worst_violation` of the recorded state and the applied
    #: acceleration): ``violation`` relative to its limit (excess / max(1, |limit|); negative: a
    #: margin), ``violation_abs`` in the limit's unit, ``violation_kind`` its code (1 position rad,
    #: 2 velocity rad/s, 3 acceleration rad/s^2, 4 torque row N m), ``violation_index`` the joint
    #: (stacked over the arms) or the torque row
    violation: np.ndarray | None = None
    violation_abs: np.ndarray | None = None
    violation_kind: np.ndarray | None = None
    violation_index: np.ndarray | None = None
    #: the real-time records (:class:`RealtimeTrace`) of a run under ``[realtime]``; None for the
    #: ideal loop (every answer acting at once)
    realtime: RealtimeTrace | None = None
    #: (K+1,) the conversion's wall time and the build's, the conversion's and the solve's CPU time
    #: on the loop thread (``time.thread_time_ns``), ns; None in records written before them
    convert_time_ns: np.ndarray | None = None
    build_cpu_ns: np.ndarray | None = None
    convert_cpu_ns: np.ndarray | None = None
    solve_cpu_ns: np.ndarray | None = None
    #: (K+1,) the CPU time of the records' own kinematics and the trigger's decision where the loop
    #: computes them apart from the QP (event triggering: a step that does not solve builds no
    #: QP), else 0; ns
    record_cpu_ns: np.ndarray | None = None

    @property
    def completed(self) -> bool:
        return self.status == SOLVED

    @property
    def arms(self) -> int:
        return len(self.joints_per_arm)

    def arm_slice(self, i: int) -> slice:
        """Columns of arm ``i`` (0-based) in the stacked joint arrays (from the joints' offsets,
        computed once per ``joints_per_arm``: O(1) an arm)."""
        cached = self.__dict__.get("_arm_offsets")
        if cached is None or cached[0] is not self.joints_per_arm:
            cached = (self.joints_per_arm, [0, *itertools.accumulate(self.joints_per_arm)])
            self.__dict__["_arm_offsets"] = cached
        offsets = cached[1]
        if i < 0:  # counted from the last arm, as a sequence index
            i += len(self.joints_per_arm)
        return slice(offsets[i], offsets[i + 1])

    def to_frame(self, every: int = 1) -> pd.DataFrame:
        """The rollout as the long-format table of ``steps.parquet`` (:func:`steps_frame`): one
        row per step and arm, the columns and units of this module's table (``tracking_error``
        in m, ``solve_time_us`` in microseconds, ``q_j`` in rad, ...). ``every > 1`` keeps
        steps ``0, every, 2 every, ...`` and the last; a positive integer."""
        if isinstance(every, bool) or not isinstance(every, int | np.integer) or every < 1:
            raise ValueError(f"Rollout.to_frame: every must be a positive integer, got {every!r}")
        return steps_frame(self, int(every))


def arm_norms(rollout: Rollout, joints: np.ndarray) -> np.ndarray:
    """Per-arm Euclidean norms of a stacked joint array ``(steps, N)`` -> ``(steps, s)``."""
    return np.stack([np.linalg.norm(joints[:, rollout.arm_slice(i)], axis=1) for i in range(rollout.arms)], axis=1)


def steps_frame(rollout: Rollout, every: int = 1) -> pd.DataFrame:
    """The long-format per-step table of one rollout.

    ``every > 1`` keeps steps ``0, every, 2 every, ...`` and the last one (to keep reference
    reports small); the summary metrics are always computed from every step.
    """
    if every > 1:
        rollout = _every(rollout, every)
    K, s = rollout.tracking_error.shape
    if K == 0:
        # (a rollout stopped before its first step, e.g. interrupted: no rows, but the columns a
        # report reads, so that a run of such rollouts only is still a readable run directory)
        return pd.DataFrame(
            {
                "solver": pd.Series(dtype=str),
                "step": pd.Series(dtype=np.int32),
                "t": pd.Series(dtype=float),
                "arm": pd.Series(dtype=np.int16),
            }
        )
    nmax = max(rollout.joints_per_arm)
    steps = np.repeat(rollout.step, s)
    columns: dict[str, np.ndarray] = {
        "solver": np.full(K * s, rollout.solver),
        "step": steps.astype(np.int32),
        "t": np.repeat(rollout.t, s),
        "arm": np.tile(np.arange(1, s + 1), K).astype(np.int16),
    }
    for axis, label in enumerate("xyz"):
        columns[label] = rollout.position[:, :, axis].ravel()
    for axis, label in enumerate(("ax", "ay", "az")):
        columns[label] = rollout.translated[:, :, axis].ravel()
    for axis, label in enumerate(("rd_x", "rd_y", "rd_z")):
        columns[label] = np.repeat(rollout.desired[:, axis], s)
    columns["tracking_error"] = rollout.tracking_error.ravel()
    columns["ee_speed"] = np.linalg.norm(rollout.ee_velocity, axis=2).ravel()
    columns["consensus_error"] = np.linalg.norm(rollout.eps.reshape(K, s, -1), axis=2).ravel()
    columns["qd_norm"] = arm_norms(rollout, rollout.qd).ravel()
    columns["qdd_norm"] = arm_norms(rollout, rollout.qdd).ravel()
    columns["solve_time_us"] = np.repeat(rollout.solve_time_ns / 1e3, s)
    columns["build_time_us"] = np.repeat(rollout.build_time_ns / 1e3, s)
    for name in CLOCK_ARRAYS:  # convert_time_us, build_cpu_us, convert_cpu_us, solve_cpu_us
        if getattr(rollout, name) is not None:
            columns[name.replace("_ns", "_us")] = np.repeat(getattr(rollout, name) / 1e3, s)
    columns["kkt_residual"] = np.repeat(rollout.kkt_residual, s)
    if getattr(rollout, "violation", None) is not None:  # the step's worst limit violation, relative
        columns["limit_violation"] = np.repeat(rollout.violation, s)
    if rollout.realtime is not None:  # the real-time trace: rt_solved, rt_skip, rt_latency, ...
        for name in RealtimeTrace.ARRAYS:
            columns[f"rt_{name}"] = np.repeat(getattr(rollout.realtime, name), s)
    joint_data = [("q", rollout.q), ("qd", rollout.qd), ("qdd", rollout.qdd)]
    if rollout.torque is not None:
        joint_data += [("tau", rollout.torque), ("sat", rollout.saturated.astype(float))]
    for name, data in joint_data:
        padded = np.full((K, s, nmax), np.nan)
        for i in range(s):
            sl = rollout.arm_slice(i)
            padded[:, i, : sl.stop - sl.start] = data[:, sl]
        for j in range(nmax):
            columns[f"{name}_{j}"] = padded[:, :, j].ravel()
    return pd.DataFrame(columns)


def _every(rollout: Rollout, every: int) -> Rollout:
    """A view of ``rollout`` with only every ``every``-th step (and the last)."""
    n = len(rollout.t)
    keep = np.unique(np.r_[np.arange(0, n, every), n - 1]) if n else np.arange(0)
    return _sliced(rollout, keep)


#: The per-step arrays of a :class:`Rollout` (first axis: the step).
_PER_STEP = (
    "step",
    "t",
    "position",
    "translated",
    "desired",
    "ee_velocity",
    "tracking_error",
    "q",
    "qd",
    "qdd",
    "eps",
    "epsd",
    "solve_time_ns",
    "build_time_ns",
    "iterations",
    "kkt_residual",
    "kkt_residual_mean",
)


def _sliced(rollout: Rollout, keep: np.ndarray) -> Rollout:
    """``rollout`` at the steps ``keep`` (indices into its arrays), every per-step array sliced:
    those of :data:`_PER_STEP`, the optional ones and any other array whose first axis is the
    step (an array a newer loop records beside them)."""
    n = len(rollout.t)
    thinned = {}
    for spec in fields(rollout):
        value = getattr(rollout, spec.name)
        if spec.name in _PER_STEP or (
            isinstance(value, np.ndarray) and value.ndim >= 1 and value.shape[0] == n and spec.name != "q_desired"
        ):
            thinned[spec.name] = value[keep]
    if rollout.realtime is not None:
        thinned["realtime"] = rollout.realtime.sliced(keep)
    return replace(rollout, **thinned)


#: Recorded steps per rollout at most (about) that ``--record-every auto`` aims at for the per-arm
#: records: a figure draws no more points than this per line.
RECORD_STEPS = 1000


def auto_record_every(steps: int) -> int:
    """The default ``record_every`` of a run of ``steps`` steps: ``ceil((steps + 1) /``
    :data:`RECORD_STEPS` ``)``, so that the per-arm records keep about :data:`RECORD_STEPS` steps
    (every step of a run that short)."""
    return max(1, math.ceil((int(steps) + 1) / RECORD_STEPS))


def _extreme_steps(data: np.ndarray | None) -> list[np.ndarray]:
    """The steps (row indices) of each column's largest and smallest value (NaN ignored)."""
    if data is None or data.ndim != 2 or not data.size:
        return []
    values = np.asarray(data, dtype=float)
    nan = np.isnan(values)
    return [np.argmax(np.where(nan, -np.inf, values), axis=0), np.argmin(np.where(nan, np.inf, values), axis=0)]


def kept_steps(rollout: Rollout, every: int) -> np.ndarray:
    """The steps (indices into the rollout's arrays, sorted) the per-arm records keep at
    ``record_every = every``: ``0, every, 2 every, ...``, the last, and, when thinned, the step of
    each joint's largest and smallest ``q`` and largest ``|qd|``, ``|qdd|`` (and ``|torque|``),
    and of each arm's largest tracking and consensus error: so that every limit's extreme usage,
    which is at one of them, is in the records (at most ``5 N + 2 s`` steps more)."""
    n = len(rollout.t)
    if n == 0:
        return np.arange(0)
    keep = [np.arange(0, n, every), np.array([n - 1])]
    if every > 1:
        keep += _extreme_steps(rollout.q)  # (a position's usage |q - centre| peaks at q's max or min)
        for data in (rollout.qd, rollout.qdd, rollout.torque):  # (a rate's usage |qd| / limit at |qd|'s max)
            keep += _extreme_steps(None if data is None else np.abs(data))[:1]
        keep += _extreme_steps(rollout.tracking_error)[:1]
        if rollout.arms and rollout.eps.size:
            keep += _extreme_steps(np.linalg.norm(rollout.eps.reshape(n, rollout.arms, -1), axis=2))[:1]
    return np.unique(np.concatenate(keep).astype(np.int64))


def kept_rollout(rollout: Rollout, every: int) -> Rollout:
    """``rollout`` at its :func:`kept_steps` (every per-step array sliced: what ``arms.parquet``
    holds of it): what a run keeps in memory of a rollout once its records are written and its
    summary computed from every step, so that the report is drawn without six full rollouts
    held (44 MB each on the pentagram). ``every = 1`` gives ``rollout`` itself."""
    if every <= 1 or len(rollout.t) == 0:
        return rollout
    return _sliced(rollout, kept_steps(rollout, every))


def _labels(label: str, n: int) -> pa.DictionaryArray:
    """A column of ``n`` copies of ``label``, dictionary-encoded (one string, ``n`` indices)."""
    return pa.DictionaryArray.from_arrays(pa.array(np.zeros(n, dtype=np.int32)), pa.array([str(label)]))


def _arm_max(values: np.ndarray, n: int) -> np.ndarray:
    """The largest of each step's per-arm values ``(n, s)`` (NaN where a value is NaN or s = 0)."""
    return np.max(values, axis=1) if values.ndim == 2 and values.shape[1] else np.full(n, np.nan)


#: The columns of the team table written under these names (the other 1-D per-step arrays of a
#: :class:`Rollout` are written under their own names).
_TEAM_OWN = ("step", "t", "solve_time_ns", "build_time_ns", "iterations", "kkt_residual", "kkt_residual_mean")


def team_table(rollout: Rollout) -> pa.Table:
    """The per-step team table of one rollout (``steps.parquet``'s rows of it), every step: ``solver``
    (dictionary-encoded), ``step``, ``t`` (s), ``rd_x/y/z`` (m), ``tracking_error_max`` and
    ``consensus_error_max`` (m, the largest over the arms), ``solve_time_ns``, ``build_time_ns``,
    ``iterations``, ``kkt_residual``, ``kkt_residual_mean``, the real-time trace (``rt_*``) and
    every other 1-D per-step array of the rollout under its own name (``task_residual``, ...)."""
    n = len(rollout.t)
    columns: dict[str, pa.Array | np.ndarray] = {
        "solver": _labels(rollout.solver, n),
        "step": np.asarray(rollout.step, dtype=np.int32),
        "t": np.asarray(rollout.t, dtype=float),
    }
    desired = np.asarray(rollout.desired, dtype=float)
    for axis, label in enumerate(("rd_x", "rd_y", "rd_z")):
        columns[label] = desired[:, axis] if desired.ndim == 2 and desired.shape[1] > axis else np.full(n, np.nan)
    columns["tracking_error_max"] = _arm_max(rollout.tracking_error, n)
    eps = rollout.eps.reshape(n, rollout.arms, -1) if rollout.arms and rollout.eps.size else np.zeros((n, 0, 0))
    columns["consensus_error_max"] = _arm_max(np.linalg.norm(eps, axis=2), n)
    for name in ("solve_time_ns", "build_time_ns", "iterations"):
        columns[name] = np.asarray(getattr(rollout, name), dtype=np.int64)
    columns["kkt_residual"] = np.asarray(rollout.kkt_residual, dtype=float)
    columns["kkt_residual_mean"] = np.asarray(rollout.kkt_residual_mean, dtype=float)
    if rollout.realtime is not None:
        for name in RealtimeTrace.ARRAYS:
            columns[f"rt_{name}"] = np.asarray(getattr(rollout.realtime, name))
    for spec in fields(rollout):  # any other per-step scalar array (the task residual, a violation, ...)
        value = getattr(rollout, spec.name)
        if spec.name in (*_TEAM_OWN, "q_desired"):  # (q_desired: a joint vector, not per step)
            continue
        if isinstance(value, np.ndarray) and value.ndim == 1 and value.shape == (n,):
            columns.setdefault(spec.name, value)
    return pa.table(columns)


def arms_table(rollout: Rollout, keep: np.ndarray | None = None) -> pa.Table:
    """The per-arm table of one rollout (``arms.parquet``'s rows of it) at the steps ``keep``
    (:func:`kept_steps`; None: every step): one row per kept step and arm, the columns of this
    module's table but for the team's (``rd_*``, ``solve_time_us``, ``kkt_residual``, ``rt_*``,
    in ``steps.parquet``); ``solver`` dictionary-encoded, ``step`` int32, ``arm`` int16."""
    r = rollout if keep is None else _sliced(rollout, keep)
    K = len(r.t)
    s = r.tracking_error.shape[1] if r.tracking_error.ndim == 2 else 0
    columns: dict[str, pa.Array | np.ndarray] = {
        "solver": _labels(r.solver, K * s),
        "step": np.repeat(np.asarray(r.step, dtype=np.int32), s),
        "t": np.repeat(np.asarray(r.t, dtype=float), s),
        "arm": np.tile(np.arange(1, s + 1, dtype=np.int16), K),
    }
    if not (K and s and r.joints_per_arm):
        return pa.table(columns)
    for axis, label in enumerate("xyz"):
        columns[label] = r.position[:, :, axis].ravel()
    for axis, label in enumerate(("ax", "ay", "az")):
        columns[label] = r.translated[:, :, axis].ravel()
    columns["tracking_error"] = r.tracking_error.ravel()
    columns["ee_speed"] = np.linalg.norm(r.ee_velocity, axis=2).ravel()
    columns["consensus_error"] = np.linalg.norm(r.eps.reshape(K, s, -1), axis=2).ravel()
    columns["qd_norm"] = arm_norms(r, r.qd).ravel()
    columns["qdd_norm"] = arm_norms(r, r.qdd).ravel()
    nmax = max(r.joints_per_arm)
    joint_data = [("q", r.q), ("qd", r.qd), ("qdd", r.qdd)]
    if r.torque is not None:
        joint_data += [("tau", r.torque), ("sat", r.saturated.astype(float))]
    for name, data in joint_data:
        padded = np.full((K, s, nmax), np.nan)
        for i in range(s):
            sl = r.arm_slice(i)
            padded[:, i, : sl.stop - sl.start] = data[:, sl]
        for j in range(nmax):
            columns[f"{name}_{j}"] = padded[:, :, j].ravel()
    return pa.table(columns)


#: The open loop's per-step accuracy metrics that ``record_every`` thins (kept at the kept steps,
#: null at the others); the counts and violations (``active_*``, ``*_violation`` of bounds and
#: rows) are kept at every step.
THINNED_METRICS = (
    "primal_error",
    "primal_error_rel",
    "primal_residual",
    "dual_residual",
    "duality_gap",
    "objective_gap",
    "objective_gap_rel",
    "kkt_residual",
    "equality_violation",
    "task_residual",
)


def replay_table(run, every: int = 1) -> pa.Table:
    """One open-loop replay's rows of ``open_loop.parquet`` (the columns of :func:`open_loop_frame`,
    texts dictionary-encoded): every step, but for the accuracy metrics of :data:`THINNED_METRICS`,
    which ``every > 1`` keeps at steps ``0, every, 2 every, ...``, the last and each metric's
    largest (null at the others; the tables are computed from every step before)."""
    r = run.result
    K = len(r.status)
    columns: dict[str, pa.Array | np.ndarray] = {
        "solver": _labels(run.label, K),
        "backend": _labels(run.backend, K),
        "warm_start": _labels(run.mode, K),
        "step": np.asarray(r.step, dtype=np.int32),
        "t": np.asarray(r.t, dtype=float),
        "status": pa.array([str(v) for v in r.status], pa.string()).dictionary_encode(),
        "reason": pa.array([str(v) for v in r.reasons], pa.string()).dictionary_encode(),
        "solve_time_us": np.asarray(r.solve_time_ns) / 1e3,
        "convert_time_us": np.asarray(r.convert_time_ns) / 1e3,
        "iterations": np.asarray(r.iterations, dtype=np.int64),
    }
    keep = None
    if every > 1 and K:
        keep = np.zeros(K, dtype=bool)
        keep[::every] = True
        keep[-1] = True
        for name in THINNED_METRICS:
            values = np.asarray(r.metrics.get(name, np.zeros(0)), dtype=float)
            if values.shape == (K,) and not np.isnan(values).all():
                keep[np.nanargmax(values)] = True
    for name, values in r.metrics.items():
        values = np.asarray(values, dtype=float)
        columns[name] = pa.array(values, mask=~keep) if keep is not None and name in THINNED_METRICS else values
    if getattr(r, "reference_status", None) is not None:  # bounded steps (qpbench.analysis.infeasibility)
        columns["reference_status"] = pa.array([str(v) for v in r.reference_status], pa.string()).dictionary_encode()
    return pa.table(columns)


def write_tables(path: str | Path, tables: Iterable[pa.Table], schemas: Iterable[pa.Schema]) -> int:
    """Write ``tables`` one after the other into one Parquet file at ``path`` (a row group or more
    each, zstd over byte-stream-split numbers, labels dictionary-encoded): never more than one of
    them in memory. ``schemas`` are theirs, known beforehand
    (from their zero-row forms): the file's schema is their union, and a table without a column
    of it gets nulls there. Returns the number of rows written."""
    schema = pa.unify_schemas(list(schemas))
    rows = 0
    labels = [f.name for f in schema if pa.types.is_dictionary(f.type)]
    numbers = [f.name for f in schema if pa.types.is_floating(f.type) or pa.types.is_integer(f.type)]
    # (the bytes of each number split into streams before zstd: about half the size of plain floats)
    options = {"compression": "zstd", "use_dictionary": labels, "use_byte_stream_split": numbers}
    with pq.ParquetWriter(str(path), schema, **options) as writer:
        for table in tables:
            rows += table.num_rows
            if not table.num_rows:
                continue
            table = pa.table(
                {
                    name: table[name]
                    if name in table.column_names
                    else pa.nulls(table.num_rows, schema.field(name).type)
                    for name in schema.names
                }
            )
            writer.write_table(table.cast(schema))
    return rows


def rollout_schemas(rollouts: list[Rollout]) -> Iterator[tuple[pa.Schema, pa.Schema]]:
    """The schemas of :func:`team_table` and :func:`arms_table` of each rollout, from its first
    step alone (cheap: nothing of its other steps is converted)."""
    for rollout in rollouts:
        first = _sliced(rollout, np.arange(min(1, len(rollout.t))))
        yield team_table(first).schema, arms_table(first).schema


def open_loop_frame(runs) -> pd.DataFrame:
    """Long-format per-step table of open-loop replays (``open_loop.parquet``): ``solver``,
    ``backend``, ``warm_start``, ``step``, ``t`` (s), ``status``, ``reason`` (why a step failed),
    ``solve_time_us``,
    ``convert_time_us``, ``iterations``, the accuracy metrics of :mod:`qpbench.analysis.accuracy` and, for
    sequences with bounds, ``reference_status`` (the reference's status of the step)."""
    frames = []
    for run in runs:
        r = run.result
        K = len(r.status)
        columns = {
            "solver": np.full(K, run.label),
            "backend": np.full(K, run.backend),
            "warm_start": np.full(K, run.mode),
            "step": r.step.astype(np.int32),
            "t": r.t,
            "status": np.array(r.status),
            "reason": np.array(r.reasons),
            "solve_time_us": r.solve_time_ns / 1e3,
            "convert_time_us": r.convert_time_ns / 1e3,
            "iterations": r.iterations,
        }
        columns.update(r.metrics)
        if getattr(r, "reference_status", None) is not None:  # bounded steps (qpbench.analysis.infeasibility)
            columns["reference_status"] = np.array(r.reference_status)
        frames.append(pd.DataFrame(columns))
    return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()


def rollout_from_frame(
    frame: pd.DataFrame,
    summary_row: dict,
    q_desired: np.ndarray,
    problem: str = "",
    joints_per_arm: list[int] | None = None,
    realtime_settings: dict | None = None,
) -> Rollout:
    """Rebuild the arrays of a rollout from its per-arm rows (``arms.parquet``, or the long
    ``steps.parquet`` of :func:`steps_frame`) for re-rendering, at the steps they hold; the desired
    path from ``rd_*`` columns and the solve times from ``solve_time_us`` when the rows have them
    (NaN and 0 otherwise); the real-time trace from its ``rt_*`` columns when it has them, with
    ``realtime_settings`` (the run's resolved ``[realtime]`` table)."""
    frame = frame.sort_values(["step", "arm"])
    steps = np.sort(frame["step"].unique())
    s = int(frame["arm"].max())
    K = len(steps)

    def grid(column):
        return frame[column].to_numpy(dtype=float).reshape(K, s)

    def joints(prefix):
        names = sorted(
            (c for c in frame.columns if c.startswith(prefix + "_") and c[len(prefix) + 1 :].isdigit()),
            key=lambda c: int(c.rsplit("_", 1)[1]),
        )
        cube = np.stack([grid(c) for c in names], axis=2)  # (K, s, nmax)
        return np.concatenate([cube[:, i, : joints_per_arm[i]] for i in range(s)], axis=1)

    if joints_per_arm is None:
        q_cols = [c for c in frame.columns if c.startswith("q_") and c[2:].isdigit()]
        first = frame[frame["step"] == steps[0]].sort_values("arm")
        joints_per_arm = [int(np.isfinite(first[q_cols].to_numpy(dtype=float)[i]).sum()) for i in range(s)]
    position = np.stack([grid(c) for c in ("x", "y", "z")], axis=2)
    translated = np.stack([grid(c) for c in ("ax", "ay", "az")], axis=2)
    rd = ("rd_x", "rd_y", "rd_z")
    desired = np.stack([grid(c)[:, 0] if c in frame.columns else np.full(K, np.nan) for c in rd], axis=1)
    speed = grid("ee_speed")
    nan_steps = np.full(K, np.nan)
    return Rollout(
        solver=str(frame["solver"].iloc[0]),
        problem=problem,
        problem_hash="",
        status=str(summary_row["status"]),
        steps_planned=int(steps[-1]),
        step=steps,
        t=grid("t")[:, 0],
        position=position,
        translated=translated,
        desired=desired,
        ee_velocity=np.stack([speed, np.zeros_like(speed), np.zeros_like(speed)], axis=2),
        tracking_error=grid("tracking_error"),
        q=joints("q"),
        qd=joints("qd"),
        qdd=joints("qdd"),
        eps=np.repeat(grid("consensus_error"), 3, axis=1) / np.sqrt(3),
        epsd=np.zeros((K, 3 * s)),
        solve_time_ns=(grid("solve_time_us")[:, 0] * 1e3).astype(np.int64)
        if "solve_time_us" in frame.columns
        else np.zeros(K, dtype=np.int64),
        build_time_ns=np.zeros(K, dtype=np.int64),
        iterations=np.full(K, -1, dtype=np.int64),
        kkt_residual=nan_steps,
        kkt_residual_mean=nan_steps,
        joints_per_arm=list(joints_per_arm),
        q_desired=np.asarray(q_desired, dtype=float),
        failed_step=None if int(summary_row.get("failed_step", -1)) < 0 else int(summary_row["failed_step"]),
        reason=str(summary_row.get("reason", "")),
        **_timing_from_frame(frame, lambda column: grid(column)[:, 0], realtime_settings),
    )


def _timing_from_frame(frame: pd.DataFrame, per_step, realtime_settings: dict | None) -> dict:
    """The real-time trace (``realtime``, from the ``rt_*`` columns, with the run's resolved
    ``[realtime]`` table) and the clock arrays (ns, from their ``*_us`` columns) a frame holds;
    ``per_step(column)`` is the column's value at each of the frame's steps."""
    columns = frame.columns
    trace = None
    if "rt_solved" in columns:
        trace = RealtimeTrace.from_columns(
            dict(realtime_settings or {}), lambda name: per_step(f"rt_{name}") if f"rt_{name}" in columns else None
        )
    clocks = {
        name: (per_step(name.replace("_ns", "_us")) * 1e3).astype(np.int64)
        for name in CLOCK_ARRAYS
        if name.replace("_ns", "_us") in columns
    }
    return {"realtime": trace, **clocks}


#: The per-step clock arrays of a :class:`Rollout` beside ``solve_time_ns`` and ``build_time_ns``.
CLOCK_ARRAYS = ("convert_time_ns", "build_cpu_ns", "convert_cpu_ns", "solve_cpu_ns", "record_cpu_ns")

#: The arrays of a :class:`Rollout` as a data file stores them (:mod:`qpbench.core.datafile`):
#: ``K`` recorded steps, ``s`` arms, ``m`` task-space dimensions, ``N`` joints, ``E = m s``.
ROLLOUT_SCHEMA: Schema = {
    "step": ("i", ("K",)),
    "t": ("f", ("K",)),
    "position": ("f", ("K", "s", "m")),
    "translated": ("f", ("K", "s", "m")),
    "desired": ("f", ("K", "m")),
    "ee_velocity": ("f", ("K", "s", "m")),
    "tracking_error": ("f", ("K", "s")),
    "q": ("f", ("K", "N")),
    "qd": ("f", ("K", "N")),
    "qdd": ("f", ("K", "N")),
    "eps": ("f", ("K", "E")),
    "epsd": ("f", ("K", "E")),
    "solve_time_ns": ("i", ("K",)),
    "build_time_ns": ("i", ("K",)),
    "iterations": ("i", ("K",)),
    "kkt_residual": ("f", ("K",)),
    "kkt_residual_mean": ("f", ("K",)),
    "q_desired": ("f", ("N",)),
    "fields": ("U", ()),
}
#: The optional arrays (MuJoCo plant: torques and saturation; joint limits: the task residual).
ROLLOUT_OPTIONAL: Schema = {
    "torque": ("f", ("K", "N")),
    "saturated": ("b", ("K", "N")),
    "task_residual": ("f", ("K",)),
    "violation": ("f", ("K",)),
    "violation_abs": ("f", ("K",)),
    "violation_kind": ("i", ("K",)),
    "violation_index": ("i", ("K",)),
    # the real-time trace (RealtimeTrace.ARRAYS), prefixed rt_
    "rt_solved": ("b", ("K",)),
    "rt_skip": ("i", ("K",)),
    "rt_latency": ("f", ("K",)),
    "rt_delay": ("i", ("K",)),
    "rt_miss": ("b", ("K",)),
    "rt_budget_hit": ("b", ("K",)),
    "rt_applied_from": ("i", ("K",)),
    "rt_latency_wall": ("f", ("K",)),
    "rt_latency_cpu": ("f", ("K",)),
    "rt_fallback": ("i", ("K",)),
    "rt_active_changes": ("i", ("K",)),
    # the CPU clocks beside the wall clocks (time.thread_time_ns), and the conversion's wall time
    "convert_time_ns": ("i", ("K",)),
    "build_cpu_ns": ("i", ("K",)),
    "convert_cpu_ns": ("i", ("K",)),
    "solve_cpu_ns": ("i", ("K",)),
    "record_cpu_ns": ("i", ("K",)),
}
#: The plain fields of a :class:`Rollout` and the JSON types each must have.
_ROLLOUT_FIELDS = {
    "solver": str,
    "problem": str,
    "problem_hash": str,
    "status": str,
    "steps_planned": int,
    "joints_per_arm": list,
    "setup_time_ns": int,
    "failed_step": (int, type(None)),
    "reason": str,
    "noise": dict,
    "info": dict,
    "plant": dict,
    "realtime": (dict, type(None)),  # the real-time trace's settings, None for the ideal loop
}


def rollout_arrays(rollout: Rollout) -> dict[str, np.ndarray]:
    """``rollout`` as arrays for a data file (no pickles): its per-step arrays, and its plain
    fields as a JSON text array ``fields`` (:func:`rollout_from_arrays` is the inverse)."""
    arrays = {name: np.asarray(getattr(rollout, name)) for name in ROLLOUT_SCHEMA if name != "fields"}
    for name in ROLLOUT_OPTIONAL:
        if not name.startswith("rt_") and getattr(rollout, name, None) is not None:
            arrays[name] = np.asarray(getattr(rollout, name))
    trace = rollout.realtime
    if trace is not None:
        arrays.update({f"rt_{name}": np.asarray(getattr(trace, name)) for name in RealtimeTrace.ARRAYS})
    fields = {name: getattr(rollout, name) for name in _ROLLOUT_FIELDS if name != "realtime"}
    fields["realtime"] = None if trace is None else dict(trace.settings)
    fields["joints_per_arm"] = [int(n) for n in rollout.joints_per_arm]
    arrays["fields"] = text_array(fields)
    return arrays


def rollout_from_arrays(data: NpzData) -> Rollout:
    """The :class:`Rollout` of a data file written from :func:`rollout_arrays` and read against
    :data:`ROLLOUT_SCHEMA` (:func:`qpbench.core.datafile.read_npz`); raises
    :class:`~qpbench.core.datafile.DataFileError` when its fields do not fit together (types, a
    status, joint counts, or more recorded steps than planned)."""
    fields = json_field(data)
    if not isinstance(fields, dict) or set(fields) != set(_ROLLOUT_FIELDS):
        raise DataFileError(f"the rollout's fields are not {sorted(_ROLLOUT_FIELDS)}")
    for name, kind in _ROLLOUT_FIELDS.items():
        value = fields[name]
        if not isinstance(value, kind) or isinstance(value, bool):
            raise DataFileError(f"the rollout's field {name!r} is {value!r}")
    joints = fields["joints_per_arm"]
    if not all(isinstance(n, int) and not isinstance(n, bool) and n > 0 for n in joints):
        raise DataFileError(f"the rollout's joints_per_arm {joints!r} are not positive integers")
    sizes = data.sizes
    if fields["status"] not in (*STATUSES, NOT_APPLICABLE):
        raise DataFileError(f"the rollout's status {fields['status']!r} is not a known status")
    if sum(joints) != sizes["N"] or (joints and len(joints) != sizes["s"]):
        raise DataFileError(f"the rollout's joints_per_arm {joints} do not fit its {sizes['N']} joint columns")
    if sizes["E"] != sizes["m"] * sizes["s"]:
        raise DataFileError(
            f"the rollout's consensus error has {sizes['E']} columns, not m s = {sizes['m'] * sizes['s']}"
        )
    if sizes["K"] > fields["steps_planned"] + 1 or fields["steps_planned"] < 0:
        raise DataFileError(f"the rollout records {sizes['K']} steps of {fields['steps_planned']} + 1 planned")
    if sizes["K"] and not np.array_equal(data["step"], np.arange(sizes["K"])):
        raise DataFileError("the rollout's step indices are not 0, 1, ..., K")
    arrays = {
        name: data[name]
        for name in (*ROLLOUT_SCHEMA, *ROLLOUT_OPTIONAL)
        if name in data and name != "fields" and not name.startswith("rt_")
    }
    settings = fields.pop("realtime")
    present = [f"rt_{name}" in data for name in RealtimeTrace.ARRAYS if name not in RealtimeTrace.LATER]
    if any(present) and not (all(present) and settings is not None):
        raise DataFileError("the rollout's real-time trace is incomplete (rt_* arrays and settings go together)")
    trace = None
    if settings is not None:
        if not all(present):
            raise DataFileError("the rollout's real-time settings come without its rt_* arrays")
        trace = RealtimeTrace.from_columns(settings, lambda name: data[f"rt_{name}"] if f"rt_{name}" in data else None)
    return Rollout(**fields, **arrays, realtime=trace)
