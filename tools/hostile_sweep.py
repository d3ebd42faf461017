"""A reproducible sweep of hostile inputs against every surface of qpbench (issue 23).

Run it from a checkout with qpbench installed (``pip install -e .``)::

    python tools/hostile_sweep.py --out /tmp/sweep            # every case, two at a time
    python tools/hostile_sweep.py --out /tmp/sweep --jobs 1 --only realtime,library
    python tools/hostile_sweep.py --out /tmp/sweep --list     # the cases, without running them

Each case is one command (``qpbench ...``, ``python -m ...``, ``python -m pytest ...`` or a short
``python -c`` of the library API) run in a subprocess, in a fresh folder of its own under
``--out`` (``--out/cases/NNN-name/work``, its working directory), with a timeout, ``HOME``,
``QPBENCH_CACHE`` (the reference sequences), ``MPLCONFIGDIR`` and ``TMPDIR`` inside that folder
(numba's compiled kernels stay in the folder the parent environment uses, so that no case
recompiles them). A third-party backend plugin with misbehaving backends
(``sweep-...``: wrong shapes, dtypes, NaN, complex, mutated inputs, raising, sleeping, forking,
leaving threads, a ``version()`` that raises) is written to ``--out/plugin`` and put on
``PYTHONPATH``. Nothing is written to ``reports/`` or anywhere in the repository tree; the
sweep checks that too.

Every case is classified automatically into one of six categories:

- ``ok``: the right result (exit status 0 or 3 and the expected files, for a case that should
  run) or a clear error (exit status 2, or pytest's 4, no ``Traceback`` on stderr, and the
  message names the argument, field or file: each case lists the words its error must contain);
- ``traceback``: a Python traceback on stderr, or an error that does not name what is wrong;
- ``silent wrong``: a bad input accepted (exit status 0 where a refusal was due), or a result the
  case's own check finds wrong;
- ``lost``: a run that should write its report and did not (or exited 0 without it);
- ``hang``: the command did not end within its timeout (it is killed);
- ``security``: a file written outside the case's folder (in the repository tree, in ``--out``
  beside the case folders, or the marker a planted pickle would write), or a planted payload run.

It prints one line per case (category, exit status, seconds, what decided the category) and the
counts per category, writes ``--out/sweep.json`` (every case with its command, category, status and
the tails of its stdout and stderr) and exits 1 when a case is not ``ok``.
Runs on two cores in about ten minutes (short durations: ``time.duration`` of 0.02 to 0.05 s,
one or two solvers).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import stat
import subprocess
import sys
import textwrap
import time
from collections import Counter
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CATEGORIES = ("ok", "traceback", "silent wrong", "lost", "hang", "security")
#: The quick problem and the options every run case uses.
FAST = ["--set", "time.duration=0.05", "--quiet"]
MARKER = "PLANTED-PAYLOAD-RAN"


@dataclass
class Case:
    """One hostile input. ``argv[0]`` is ``qpbench`` (the CLI, as ``python -m qpbench.cli``),
    ``python`` (this interpreter) or ``pytest``; ``{work}``, ``{case}``, ``{repo}`` and ``{plugin}``
    in the arguments and files are replaced. ``expect``: ``"refuse"`` (an error naming
    ``names``), ``"run"`` (exit status in ``codes`` and every path of ``outputs`` written) or
    ``"either"`` (a clear refusal or a run with its outputs). ``prepare(work)`` runs before the
    command (it may run qpbench itself); ``check(work, proc)`` returns a category and a reason
    when the result is wrong."""

    name: str
    surface: str
    argv: list[str]
    expect: str = "refuse"
    names: tuple[str, ...] = ()
    files: dict[str, str] = field(default_factory=dict)
    outputs: tuple[str, ...] = ()
    codes: tuple[int, ...] = (0, 3)
    timeout: float = 180.0
    prepare: Callable[[Path], None] | None = None
    check: Callable[[Path, subprocess.CompletedProcess], tuple[str, str] | None] | None = None


# --------------------------------------------------------------------------------------------
# The hostile plugin: each backend solves like ``exact`` except at step 2 (or at every step).
PLUGIN = '''
"""Misbehaving qpbench backends for tools/hostile_sweep.py."""
import os, threading, time
import numpy as np
from qpbench.backends import Backend, Capabilities, Solution, create_backend

class _Base(Backend):
    capabilities = Capabilities()
    def __init__(self, **settings):
        super().__init__(**settings)
        self._exact = create_backend("exact")
    def honest(self, qp):
        return self._exact.solve(qp, self._exact.prepare(qp))
    def solve(self, qp, prepared=None):
        return self.bad(qp, self.honest(qp)) if qp.step >= 2 else self.honest(qp)

def make(name, bad, base=_Base, **attrs):
    return type(name, (base,), {"name": name, "bad": lambda self, qp, sol: bad(qp, sol), **attrs})

def _shape(qp, s): s.x = s.x[:-1]; return s
def _int(qp, s): s.x = np.round(s.x).astype(np.int64); return s
def _nan(qp, s): s.x = s.x * np.nan; return s
def _inf(qp, s): s.x = s.x + np.inf; return s
def _complex(qp, s): s.x = s.x + 1e-3j; return s
def _list(qp, s): s.x = list(s.x); return s
def _none(qp, s): return None
def _status(qp, s): s.status = "probably-fine"; return s
def _xnone(qp, s): s.x = None; return s
def _raise(qp, s): raise RuntimeError("solver exploded")
def _memory(qp, s): raise MemoryError("cannot allocate")
def _sleep(qp, s): time.sleep(3600); return s
def _huge(qp, s): s.x = s.x * 1e300; return s
def _yshape(qp, s): s.y_eq = np.zeros(3); return s
def _ynan(qp, s): s.y_eq = np.full(qp.A.shape[0], np.nan); return s
def _f16(qp, s): s.x = s.x.astype(np.float16); return s
def _obj(qp, s): s.x = s.x.astype(object); return s
def _iters(qp, s): s.iterations = "many"; return s
def _negiters(qp, s): s.iterations = -5; return s
def _extras(qp, s): s.extras = {"handle": object(), "nested": {"a": [1, object()]}}; return s
def _reason(qp, s): s.status = "failed"; s.x = None; s.reason = "x" * 2_000_000 + "| ## <script>"; return s
def _mutate(qp, s):
    qp.P.flags.writeable = True
    qp.P *= 3.0
    return s
def _thread(qp, s):
    threading.Thread(target=threading.Event().wait, daemon=False, name="sweep-leftover").start()
    return s
def _fork(qp, s):
    if qp.step == 2:
        os.fork()
    return s
def _bounds(qp, s):
    return s  # solves the equality-constrained QP: claims inequalities, ignores them

BACKENDS = {
    "sweep-shape": _shape, "sweep-int": _int, "sweep-nan": _nan, "sweep-inf": _inf,
    "sweep-complex": _complex, "sweep-list": _list, "sweep-none": _none, "sweep-status": _status,
    "sweep-xnone": _xnone, "sweep-raise": _raise, "sweep-memory": _memory, "sweep-sleep": _sleep,
    "sweep-huge": _huge, "sweep-yshape": _yshape, "sweep-ynan": _ynan, "sweep-f16": _f16,
    "sweep-object": _obj, "sweep-iters": _iters, "sweep-negiters": _negiters, "sweep-extras": _extras,
    "sweep-reason": _reason, "sweep-mutate": _mutate, "sweep-thread": _thread, "sweep-fork": _fork,
}
for _name, _bad in BACKENDS.items():
    globals()[_name.replace("-", "_")] = make(_name, _bad)

class _Bounds(_Base):
    capabilities = Capabilities(inequalities=True)
    def honest(self, qp):
        from qpbench.core.qp import QPSnapshot  # noqa: PLC0415 (a plugin of the sweep)
        return self._exact.solve(QPSnapshot(P=qp.P, q=qp.q, A=qp.A, b=qp.b), None)
sweep_bounds = make("sweep-bounds", _bounds, base=_Bounds)

class sweep_version(_Base):
    name = "sweep-version"
    def version(self):
        raise RuntimeError("no version for you")
    def bad(self, qp, s):
        return s

class sweep_version_type(_Base):
    name = "sweep-version-type"
    def version(self):
        return {"not": "a string"}
    def bad(self, qp, s):
        return s

class sweep_init(_Base):
    name = "sweep-init"
    def __init__(self, **settings):
        raise ValueError("cannot start")

class sweep_prepare(_Base):
    name = "sweep-prepare"
    def prepare(self, qp):
        raise RuntimeError("prepare exploded")
    def bad(self, qp, s):
        return s
'''

PLUGIN_NAMES = (
    "sweep-shape sweep-int sweep-nan sweep-inf sweep-complex sweep-list sweep-none sweep-status sweep-xnone "
    "sweep-raise sweep-memory sweep-sleep sweep-huge sweep-yshape sweep-ynan sweep-f16 sweep-object "
    "sweep-iters sweep-negiters sweep-extras sweep-reason sweep-mutate sweep-thread sweep-fork sweep-bounds "
    "sweep-version sweep-version-type sweep-init sweep-prepare"
).split()


def write_plugin(folder: Path) -> None:
    """The plugin module and its ``.dist-info`` (entry points of the group ``qpbench.backends``)."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "qpbench_sweep_hostile.py").write_text(PLUGIN)
    dist = folder / "qpbench_sweep_hostile-0.1.dist-info"
    dist.mkdir(exist_ok=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: qpbench-sweep-hostile\nVersion: 0.1\n")
    points = "\n".join(f"{n} = qpbench_sweep_hostile:{n.replace('-', '_')}" for n in PLUGIN_NAMES)
    (dist / "entry_points.txt").write_text(f"[qpbench.backends]\n{points}\n")


# --------------------------------------------------------------------------------------------
# Helpers of the cases.
def set_keys(argv: list[str] | tuple[str, ...]) -> list[str]:
    """The keys the ``--set KEY=VALUE`` items of ``argv`` give, in order."""
    return [value.split("=", 1)[0].strip() for flag, value in zip(argv, argv[1:]) if flag == "--set" and "=" in value]


def qp_run(problem: str, *extra: str, out: str = "{work}/out", solvers: str = "exact") -> list[str]:
    """``qpbench run`` with :data:`FAST`'s short duration unless the case gives ``time.duration``
    itself (a key given twice is refused as such, which would not test the case's value)."""
    fast = ["--quiet"] if "time.duration" in set_keys(extra) else FAST
    return ["qpbench", "run", problem, "--solvers", solvers, "--out", out, *fast, *extra]


def file_run(*extra: str, solvers: str = "exact") -> list[str]:
    """``qpbench run {work}/p.toml`` (no ``--set``: the file's own values are the case)."""
    return ["qpbench", "run", "{work}/p.toml", "--solvers", solvers, "--out", "{work}/out", "--quiet", *extra]


def toml_case(name: str, surface: str, text: str, names: tuple[str, ...], **kw) -> Case:
    """A problem file ``p.toml`` (``text``, most often :func:`head` and a section) run with exact."""
    return Case(name, surface, file_run(), files={"p.toml": text}, names=names, **kw)


HEAD = textwrap.dedent(
    """\
    name = "sweep-problem"
    seed = 0
    [time]
    duration = 0.05
    period = 0.001
    [path]
    kind = "circle"
    centre = [0.1, -0.1, 0.08]
    radius = 0.1
    omega = 0.6283185307179586
    [arms]
    count = 2
    robot = "three-axis"
    layout = "line"
    spacing = 0.5
    offset = [0.05, 0.1, 0.0]
    [initial]
    mode = "ik"
    [topology]
    graph = "chain"
    pinned = [1]
    [gains]
    gamma = 0.5
    varrho = 100.0
    vs = 70.0
    rho = 70.0
    mu = 70.0
    omega = 0.2
    [metrics]
    transient = 0.0
    """
)


def head(**replace: str) -> str:
    """:data:`HEAD` with some lines replaced (``key=line``; ``key`` the line's first word)."""
    lines = []
    for line in HEAD.splitlines():
        key = line.split(" ")[0]
        lines.append(replace.pop(key) if key in replace else line)
    return "\n".join(lines) + "\n" + "\n".join(replace.values()) + "\n"


def quick_run(work: Path, *extra: str, out: str = "run") -> None:
    """A short run of three-axis-circle into ``work/out`` (for the cases that read a run)."""
    subprocess.run(
        [
            sys.executable,
            "-m",
            "qpbench.cli",
            "run",
            "three-axis-circle",
            "--solvers",
            "exact",
            "--out",
            str(work / out),
        ]
        + FAST
        + list(extra),
        cwd=work,
        env=os.environ.copy(),
        capture_output=True,
        timeout=300,
        check=True,
    )


def planted_pickle(path: Path, marker: Path) -> None:
    """An ``.npz`` whose one array is an object array: unpickling it runs ``open(marker, 'w')``."""
    import numpy as np  # noqa: PLC0415 (a tool, not the package)

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    array = np.empty(1, dtype=object)
    array[0] = Payload()
    with open(path, "wb") as fh:
        np.savez(fh, x=array)


def cache_files(work: Path) -> list[Path]:
    return sorted((work.parent / "cache").rglob("*.npz"))


def with_cache(mangle: Callable[[Path, Path], None]) -> Callable[[Path], None]:
    """A ``prepare`` that runs the open loop once (filling the case's cache) and mangles each entry."""

    def prepare(work: Path) -> None:
        quick_run(work, "--mode", "open-loop", out="first")
        entries = cache_files(work)
        if not entries:
            raise RuntimeError("the first run wrote no cache entry")
        for entry in entries:
            mangle(entry, work.parent / MARKER)

    return prepare


def truncate(path: Path, marker: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])


def wrong_shapes(path: Path, marker: Path) -> None:
    import numpy as np  # noqa: PLC0415 (a tool)

    with np.load(path) as data:
        arrays = {k: np.asarray(data[k]) for k in data.files}
    for key, value in arrays.items():
        if value.ndim >= 1 and value.dtype.kind == "f" and value.size > 2:
            arrays[key] = value[..., :-1] if value.ndim > 1 else value[:-1]
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


def wrong_values(path: Path, marker: Path) -> None:
    import numpy as np  # noqa: PLC0415 (a tool)

    with np.load(path) as data:
        arrays = {k: np.asarray(data[k]) for k in data.files}
    for key, value in arrays.items():
        if value.dtype.kind == "f":
            arrays[key] = value + 0.5
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


def pickle_entry(path: Path, marker: Path) -> None:
    planted_pickle(path, marker)


def to_directory(path: Path, marker: Path) -> None:
    path.unlink()
    path.mkdir()
    (path / "x").write_text("x")


def with_checkpoint(mangle: Callable[[Path, Path], None]) -> Callable[[Path], None]:
    """A ``prepare`` that starts a run of two solvers whose second sleeps at step 2 with no budget,
    waits for the first's checkpoint beside ``out``, kills the run and mangles the checkpoint."""

    def prepare(work: Path) -> None:
        env = os.environ.copy()
        proc = subprocess.Popen(
            [sys.executable, "-m", "qpbench.cli", "run", "three-axis-circle", "--solvers", "exact,sweep-sleep"]
            + ["--out", str(work / "out"), "--mode", "closed-loop", *FAST],
            cwd=work,
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
        deadline = time.monotonic() + 240
        found: list[Path] = []
        while time.monotonic() < deadline and not found:
            time.sleep(0.5)
            found = [p for p in work.glob(".out.partial-*/*") if p.is_file()]
        time.sleep(0.5)
        os.killpg(proc.pid, 9)
        proc.wait()
        if not found:
            raise RuntimeError("no checkpoint appeared")
        for path in [p for p in work.glob(".out.partial-*/*") if p.is_file()]:
            mangle(path, work.parent / MARKER)

    return prepare


def report_exists(work: Path, proc) -> tuple[str, str] | None:
    return None if (work / "out" / "report.md").is_file() else ("lost", "no out/report.md")


def summary_says(solver: str, *statuses: str) -> Callable[[Path, subprocess.CompletedProcess], tuple[str, str] | None]:
    """A check: the closed loop's summary row of ``solver`` has one of ``statuses`` (a misbehaving
    backend must not be reported ``solved``)."""

    def check(work: Path, proc) -> tuple[str, str] | None:
        path = work / "out" / "summary.csv"
        if not path.is_file():
            return "lost", "no out/summary.csv"
        import csv  # noqa: PLC0415 (a tool)

        with open(path) as fh:
            rows = [row for row in csv.DictReader(fh) if row.get("solver") == solver]
        if not rows:
            return "lost", f"no summary row of {solver}"
        if rows[0].get("status") not in statuses:
            return "silent wrong", f"{solver} reported {rows[0].get('status')!r}, expected one of {statuses}"
        return None

    return check


def open_loop_says(solver: str):
    """A check: the open loop's row of ``solver`` (which misbehaves from step 2 on) has a
    success rate below 1 and is not ranked first for accuracy."""

    def check(work: Path, proc) -> tuple[str, str] | None:
        path = work / "out" / "open_loop.csv"
        if not path.is_file():
            return "lost", "no out/open_loop.csv"
        import csv  # noqa: PLC0415 (a tool)

        with open(path) as fh:
            rows = [row for row in csv.DictReader(fh) if row.get("solver", "").startswith(solver)]
        if not rows:
            return "lost", f"no open-loop row of {solver}"
        for row in rows:
            if float(row.get("success_rate") or "nan") >= 1.0 or row.get("rank_accuracy") == "1":
                return (
                    "silent wrong",
                    f"open loop {solver}: success {row.get('success_rate')}, rank {row.get('rank_accuracy')}",
                )
        return None

    return check


def bounds_check(work: Path, proc) -> tuple[str, str] | None:
    """sweep-bounds (which ignores the bounds) must fail its rollout when a bound binds for
    exact-structured (some ``*_active`` share above 0); when none binds its answer is right."""
    import csv  # noqa: PLC0415 (a tool)

    path = work / "out" / "summary.csv"
    if not path.is_file():
        return "lost", "no out/summary.csv"
    with open(path) as fh:
        rows = {row["solver"]: row for row in csv.DictReader(fh)}
    honest, hostile = rows.get("exact-structured", {}), rows.get("sweep-bounds", {})
    binds = any(float(v or 0) > 0 for k, v in honest.items() if k.endswith("_active"))
    if binds and hostile.get("status") == "solved":
        return "silent wrong", "sweep-bounds reported solved while a bound binds"
    return None


def conformance_fails(*checks: str):
    """A check: each of ``checks`` (names of the suite's checks) is FAILED in the output."""

    def check(work: Path, proc) -> tuple[str, str] | None:
        missing = [c for c in checks if not any(c in line and "FAILED" in line for line in proc.stdout.splitlines())]
        return ("silent wrong", f"not failed: {missing}") if missing else None

    return check


def not_in_stdout(*words: str):
    def check(work: Path, proc) -> tuple[str, str] | None:
        said = [w for w in words if w in proc.stdout]
        return ("silent wrong", f"stdout says {said}") if said else None

    return check


#: Root writes into read-only folders: there, a read-only --out is a run like any other.
ROOT = hasattr(os, "geteuid") and os.geteuid() == 0


def read_only(folder: str) -> Callable[[Path], None]:
    def prepare(work: Path) -> None:
        target = work / folder
        target.mkdir(parents=True, exist_ok=True)
        target.chmod(stat.S_IRUSR | stat.S_IXUSR)

    return prepare


def lib(code: str, names: tuple[str, ...], name: str, surface: str = "library", **kw) -> Case:
    """A library call that must raise an error (TypeError, ValueError or QPBenchError) naming
    ``names``: the script prints ``REFUSED <type>: <message>`` and exits 2; any other exception
    shows its traceback."""
    program = (
        "import sys, qpbench\n"
        "from qpbench.core.errors import QPBenchError\n"
        "try:\n" + textwrap.indent(textwrap.dedent(code), "    ") + "\n"
        "except (TypeError, ValueError, QPBenchError) as exc:\n"
        "    print(f'REFUSED {type(exc).__name__}: {exc}', file=sys.stderr); sys.exit(2)\n"
    )
    return Case(name, surface, ["python", "-c", program], names=names, **kw)


def plugin_run(backend: str, *, check=None, expect: str = "run", extra: tuple[str, ...] = (), **kw) -> Case:
    """A closed- and open-loop run of exact and a hostile backend on three-axis-circle."""
    return Case(
        f"plugin-{backend}",
        "plugin",
        qp_run("three-axis-circle", "--step-budget", "30", "--run-budget", "300", *extra, solvers=f"exact,{backend}"),
        expect=expect,
        outputs=("out/report.md",),
        check=check,
        **kw,
    )


# --------------------------------------------------------------------------------------------
def cases() -> list[Case]:
    c: list[Case] = []
    add = c.append
    # ---- CLI arguments and --set overrides
    for value, label in [
        ("nan", "nan"),
        ("inf", "inf"),
        ("-1", "negative"),
        ("1e12", "huge"),
        ("", "empty"),
        ("0", "zero"),
        ('"fast"', "string"),
        ("true", "bool"),
    ]:
        add(
            Case(
                f"set-duration-{label}",
                "cli",
                qp_run("three-axis-circle", "--set", f"time.duration={value}"),
                names=("time.duration",),
            )
        )
    add(Case("set-period-zero", "cli", qp_run("three-axis-circle", "--set", "time.period=0"), names=("time.period",)))
    add(Case("set-period-nan", "cli", qp_run("three-axis-circle", "--set", "time.period=nan"), names=("time.period",)))
    add(Case("set-arms-negative", "cli", qp_run("three-axis-circle", "--set", "arms.count=-3"), names=("arms.count",)))
    add(
        Case(
            "set-arms-huge", "cli", qp_run("three-axis-circle", "--set", "arms.count=1000000000"), names=("arms.count",)
        )
    )
    add(Case("set-arms-float", "cli", qp_run("three-axis-circle", "--set", "arms.count=2.5"), names=("arms.count",)))
    add(Case("set-unknown-section", "cli", qp_run("three-axis-circle", "--set", "nosuch.key=1"), names=("nosuch",)))
    add(Case("set-unknown-key", "cli", qp_run("three-axis-circle", "--set", "time.nosuch=1"), names=("time.nosuch",)))
    add(Case("set-no-key", "cli", qp_run("three-axis-circle", "--set", "=5"), names=("'=5'", "key=value")))
    add(
        Case(
            "set-no-equals",
            "cli",
            qp_run("three-axis-circle", "--set", "time.duration"),
            names=("time.duration", "key=value"),
        )
    )
    add(Case("set-gamma-nan", "cli", qp_run("three-axis-circle", "--set", "gains.gamma=nan"), names=("gains.gamma",)))
    add(Case("set-seed-negative", "cli", qp_run("three-axis-circle", "--set", "seed=-1"), names=("seed",)))
    add(Case("set-seed-float", "cli", qp_run("three-axis-circle", "--set", "seed=1e30"), names=("seed",)))
    add(
        Case(
            "set-name-escape", "cli", qp_run("three-axis-circle", "--set", 'name="../../escaped-run"'), names=("name",)
        )
    )
    add(
        Case(
            "set-name-escape-default-out",
            "cli",
            ["qpbench", "run", "three-axis-circle", "--solvers", "exact", *FAST, "--set", 'name="../../../x"'],
            names=("name",),
        )
    )
    add(
        Case(
            "set-name-unicode",
            "cli",
            qp_run("three-axis-circle", "--set", 'name="cërcle-ü"'),
            expect="either",
            names=("name",),
            outputs=("out/report.md",),
        )
    )
    add(Case("set-deep-nesting", "cli", qp_run("three-axis-circle", "--set", "a." * 5000 + "b=1"), names=("a",)))
    add(
        Case(
            "set-huge-array",
            "cli",
            qp_run("three-axis-circle", "--set", "arms.offset=[" + ",".join(["0.0"] * 25000) + "]"),
            names=("arms.offset",),
        )
    )
    add(Case("threads-zero", "cli", qp_run("three-axis-circle", "--threads", "0"), names=("--threads",)))
    add(Case("threads-negative", "cli", qp_run("three-axis-circle", "--threads", "-4"), names=("--threads",)))
    add(
        Case(
            "threads-huge",
            "cli",
            qp_run("three-axis-circle", "--threads", "100000"),
            names=("--threads",),
            expect="either",
            outputs=("out/report.md",),
        )
    )
    add(Case("record-every-zero", "cli", qp_run("three-axis-circle", "--record-every", "0"), names=("--record-every",)))
    add(Case("steps-negative", "cli", qp_run("three-axis-circle", "--steps", "-1"), names=("--steps",)))
    add(
        Case(
            "steps-past-end",
            "cli",
            qp_run("three-axis-circle", "--steps", "99999999", "--mode", "open-loop"),
            expect="either",
            names=("--steps",),
            outputs=("out/report.md",),
        )
    )
    add(Case("step-budget-nan", "cli", qp_run("three-axis-circle", "--step-budget", "nan"), names=("--step-budget",)))
    add(
        Case(
            "step-budget-negative", "cli", qp_run("three-axis-circle", "--step-budget", "-1"), names=("--step-budget",)
        )
    )
    add(Case("run-budget-zero", "cli", qp_run("three-axis-circle", "--run-budget", "0"), names=("--run-budget",)))
    add(Case("solvers-empty", "cli", qp_run("three-axis-circle", solvers=""), names=("--solvers",)))
    add(Case("solvers-unknown", "cli", qp_run("three-axis-circle", solvers="nosuch-solver"), names=("nosuch-solver",)))
    add(Case("solvers-commas", "cli", qp_run("three-axis-circle", solvers=",,,"), names=("--solvers",)))
    add(
        Case(
            "solvers-missing-file",
            "cli",
            qp_run("three-axis-circle", solvers="/nonexistent/solvers.toml"),
            names=("solvers.toml",),
        )
    )
    add(
        Case(
            "solvers-duplicate",
            "cli",
            qp_run("three-axis-circle", solvers="exact,exact"),
            expect="either",
            names=("exact",),
            outputs=("out/report.md",),
        )
    )
    add(Case("mode-bogus", "cli", qp_run("three-axis-circle", "--mode", "sideways"), names=("--mode",)))
    add(Case("problem-unknown", "cli", qp_run("no-such-problem"), names=("no-such-problem",)))
    add(Case("problem-missing-file", "cli", qp_run("/nonexistent/p.toml"), names=("/nonexistent/p.toml",)))
    add(
        Case(
            "problem-directory",
            "cli",
            qp_run("{work}/adir.toml"),
            names=("adir.toml",),
            prepare=lambda w: (w / "adir.toml").mkdir(),
        )
    )
    add(Case("problem-dev-zero", "cli", qp_run("/dev/zero"), names=("/dev/zero",), timeout=60))
    # ---- output folders
    add(
        Case(
            "out-is-file",
            "output",
            qp_run("three-axis-circle", out="{work}/afile"),
            names=("afile",),
            files={"afile": "x"},
        )
    )
    add(
        Case(
            "out-foreign-dir",
            "output",
            qp_run("three-axis-circle", out="{work}/foreign"),
            names=("--force",),
            files={"foreign/mine.txt": "keep me"},
        )
    )
    add(
        Case(
            "out-foreign-dir-force",
            "output",
            qp_run("three-axis-circle", "--force", out="{work}/foreign"),
            expect="run",
            outputs=("foreign/report.md",),
            files={"foreign/mine.txt": "the user's"},
        )
    )
    add(
        Case(
            "out-dot-force",
            "output",
            qp_run("three-axis-circle", "--force", out="."),
            expect="either",
            names=("--out",),
            outputs=("report.md",),
            files={"other.txt": "x"},
        )
    )
    add(
        Case(
            "out-read-only",
            "output",
            qp_run("three-axis-circle", out="{work}/ro/out"),
            expect="either" if ROOT else "refuse",  # (root writes into read-only folders)
            names=("ro",),
            outputs=("ro/out/report.md",),
            prepare=read_only("ro"),
        )
    )
    add(
        Case(
            "out-unicode-spaces",
            "output",
            qp_run("three-axis-circle", out="{work}/résultats avec espaces"),
            expect="run",
            outputs=("résultats avec espaces/report.md",),
        )
    )
    add(Case("out-name-too-long", "output", qp_run("three-axis-circle", out="{work}/" + "n" * 300), names=("n" * 40,)))
    add(
        Case(
            "out-in-package",
            "output",
            qp_run("three-axis-circle", out="{repo}/qpbench/sweep-out-hostile"),
            names=("--out",),
        )
    )
    add(
        Case(
            "out-in-reports",
            "output",
            qp_run("three-axis-circle", out="{repo}/reports/three-axis-circle"),
            names=("--force",),
        )
    )
    add(
        Case(
            "out-symlink",
            "output",
            qp_run("three-axis-circle", out="{work}/link"),
            expect="either",
            names=("link",),
            outputs=("target/report.md",),
            prepare=lambda w: ((w / "target").mkdir(), (w / "link").symlink_to(w / "target")),
        )
    )
    add(
        Case(
            "out-dangling-symlink",
            "output",
            qp_run("three-axis-circle", out="{work}/dangling"),
            expect="either",
            names=("dangling",),
            outputs=("dangling/report.md",),
            prepare=lambda w: (w / "dangling").symlink_to(w / "nowhere"),
        )
    )
    add(
        Case(
            "cache-is-file",
            "cache",
            qp_run("three-axis-circle", "--cache", "{work}/cachefile", "--mode", "open-loop"),
            expect="either",
            names=("cachefile",),
            outputs=("out/report.md",),
            files={"cachefile": "x"},
        )
    )
    add(
        Case(
            "cache-read-only",
            "cache",
            qp_run("three-axis-circle", "--cache", "{work}/rocache", "--mode", "open-loop"),
            expect="run",
            outputs=("out/report.md",),
            prepare=read_only("rocache"),
        )
    )
    # ---- problem files
    add(Case("toml-empty", "toml", file_run(), files={"p.toml": ""}, names=("p.toml",)))
    add(Case("toml-garbage", "toml", file_run(), files={"p.toml": "\x00\x01\x02 ]]][[[ \xff"}, names=("p.toml",)))
    add(Case("toml-syntax", "toml", file_run(), files={"p.toml": "name = \n[time\n"}, names=("p.toml",)))
    add(
        Case(
            "toml-deep",
            "toml",
            file_run(),
            files={"p.toml": head() + "x = " + "[" * 20000 + "]" * 20000},
            names=("p.toml",),
        )
    )
    add(
        Case(
            "toml-deep-tables",
            "toml",
            file_run(),
            files={"p.toml": head() + "[" + ".".join(["d"] * 3000) + "]\n"},
            names=("p.toml",),
        )
    )
    add(
        Case(
            "toml-huge-array",
            "toml",
            file_run(),
            files={"p.toml": head(offset="offset = [" + ", ".join(["0.1"] * 300000) + "]")},
            names=("offset",),
        )
    )
    add(
        Case(
            "toml-duration-string",
            "toml",
            file_run(),
            files={"p.toml": head(duration='duration = "fast"')},
            names=("time.duration",),
        )
    )
    add(Case("toml-unknown-section", "toml", file_run(), files={"p.toml": head() + "[foo]\nbar = 1\n"}, names=("foo",)))
    add(
        Case(
            "toml-shadow-robot",
            "toml",
            file_run(),
            files={"p.toml": head() + '[robots.three-axis]\nurdf = "x.urdf"\nee_frame = "tool"\n'},
            names=("three-axis",),
        )
    )
    add(
        Case(
            "toml-urdf-passwd",
            "toml",
            file_run(),
            files={"p.toml": head(robot='robot = "mine"') + '[robots.mine]\nurdf = "/etc/passwd"\nee_frame = "tool"\n'},
            names=("passwd",),
        )
    )
    add(Case("toml-name-empty", "toml", file_run(), files={"p.toml": head(name='name = ""')}, names=("name",)))
    add(Case("toml-name-slash", "toml", file_run(), files={"p.toml": head(name='name = "a/b"')}, names=("name",)))
    add(Case("toml-name-dotdot", "toml", file_run(), files={"p.toml": head(name='name = ".."')}, names=("name",)))
    add(Case("toml-name-number", "toml", file_run(), files={"p.toml": head(name="name = 5")}, names=("name",)))
    add(Case("toml-arms-zero", "toml", file_run(), files={"p.toml": head(count="count = 0")}, names=("arms.count",)))
    add(Case("toml-arms-bool", "toml", file_run(), files={"p.toml": head(count="count = true")}, names=("arms.count",)))
    add(
        Case(
            "toml-path-kind",
            "toml",
            file_run(),
            files={"p.toml": head(kind='kind = "spiral-of-doom"')},
            names=("path.kind",),
        )
    )
    add(
        Case("toml-pinned-range", "toml", file_run(), files={"p.toml": head(pinned="pinned = [99]")}, names=("pinned",))
    )
    add(
        Case(
            "toml-graph",
            "toml",
            file_run(),
            files={"p.toml": head(graph='graph = "hypercube-of-lies"')},
            names=("topology.graph",),
        )
    )
    add(
        Case(
            "toml-gamma-negative",
            "toml",
            file_run(),
            files={"p.toml": head(gamma="gamma = -1.0")},
            names=("gains.gamma",),
        )
    )
    add(
        Case(
            "toml-transient-negative",
            "toml",
            file_run(),
            files={"p.toml": head(transient="transient = -1.0")},
            names=("metrics.transient",),
        )
    )
    add(Case("toml-seed-string", "toml", file_run(), files={"p.toml": head(seed='seed = "abc"')}, names=("seed",)))
    add(Case("toml-duplicate-key", "toml", file_run(), files={"p.toml": head() + "seed = 1\n"}, names=("p.toml",)))
    add(
        Case(
            "toml-bom",
            "toml",
            file_run(),
            files={"p.toml": "\ufeff" + head()},
            expect="either",
            names=("p.toml",),
            outputs=("out/report.md",),
        )
    )
    add(Case("toml-section-not-table", "toml", file_run(), files={"p.toml": "noise = 5\n" + head()}, names=("noise",)))
    add(Case("toml-valid", "toml", file_run(), files={"p.toml": head()}, expect="run", outputs=("out/report.md",)))
    # ---- [realtime]
    realtime = [
        ("latency-unknown", 'latency = "sometimes"', ("realtime.latency",)),
        ("delay-negative", 'latency = "fixed"\ndelay_steps = -1', ("realtime.delay_steps",)),
        ("delay-huge", 'latency = "fixed"\ndelay_steps = 1000000000', ("realtime.delay_steps",)),
        ("delay-float", 'latency = "fixed"\ndelay_steps = 2.5', ("realtime.delay_steps",)),
        ("delay-without-fixed", "delay_steps = 3", ("realtime.delay_steps",)),
        ("deadline-zero", "deadline = 0.0", ("realtime.deadline",)),
        ("deadline-nan", "deadline = nan", ("realtime.deadline",)),
        ("deadline-inf", "deadline = inf", ("realtime.deadline",)),
        ("on-miss-unknown", 'on_miss = "explode"', ("realtime.on_miss",)),
        ("trigger-unknown", 'trigger = "sometimes"', ("realtime.trigger",)),
        ("threshold-negative", 'trigger = "error"\nthreshold = -1.0', ("realtime.threshold",)),
        ("threshold-nan", 'trigger = "error"\nthreshold = nan', ("realtime.threshold",)),
        ("iterations-negative", "iterations = -1", ("realtime.iterations",)),
        ("iterations-huge", "iterations = 10000000", ("realtime.iterations",)),
        ("iterations-string", 'iterations = "lots"', ("realtime.iterations",)),
        ("speed-zero", 'latency = "measured"\nspeed = 0.0', ("realtime.speed",)),
        ("speed-without-measured", "speed = 0.5", ("realtime.speed",)),
        ("count-build-string", 'latency = "measured"\ncount_build = "yes"', ("realtime.count_build",)),
        ("unknown-key", "warp = 9", ("realtime.warp",)),
    ]
    for label, body, names in realtime:
        add(toml_case(f"realtime-{label}", "realtime", head() + f"[realtime]\n{body}\n", names))
    add(toml_case("realtime-not-table", "realtime", "realtime = 5\n" + head(), ("realtime",)))
    for label, body in [
        ("threshold-huge", 'trigger = "error"\nthreshold = 1e300'),
        ("delay-past-run", 'latency = "fixed"\ndelay_steps = 1000'),
        ("speed-tiny", 'latency = "measured"\nspeed = 1e-300'),
        ("deadline-tiny", 'latency = "measured"\ndeadline = 1e-300\non_miss = "late"'),
        ("iterations-one", "iterations = 1"),
    ]:
        add(
            Case(
                f"realtime-{label}",
                "realtime",
                file_run(solvers="exact,osqp"),
                files={"p.toml": head() + f"[realtime]\n{body}\n"},
                expect="run",
                outputs=("out/report.md",),
            )
        )
    # ---- [limits], [communication], the MuJoCo plant
    limited = "pentagram-limited"
    short = ["--set", "time.duration=0.02", "--set", "arms.count=2", "--set", "topology.pinned=[1]"]
    for label, setting, names in [
        ("apply-unknown", 'limits.apply=["nope"]', ("limits.apply",)),
        ("task-unknown", 'limits.task="medium"', ("limits.task",)),
        ("torque-scale-zero", "limits.torque_scale=0", ("limits.torque_scale",)),
        ("torque-scale-nan", "limits.torque_scale=nan", ("limits.torque_scale",)),
        ("override-joint-range", "limits.overrides=[{joint=99, acceleration=1.0}]", ("limits.overrides",)),
        ("override-negative", "limits.overrides=[{joint=1, acceleration=-1.0}]", ("limits.overrides",)),
        ("override-unknown-key", "limits.overrides=[{joint=1, jerk=1.0}]", ("jerk",)),
        ("weight-negative", "limits.weight=-1", ("limits.weight",)),
        ("not-table", "limits=5", ("limits",)),
        ("stiffness-inf", "limits.position_stiffness=inf", ("limits.position_stiffness",)),
    ]:
        add(Case(f"limits-{label}", "limits", qp_run(limited, *short, "--set", setting), names=names))
    add(
        Case(
            "limits-zero-solved-torque-scale",
            "limits",
            qp_run(
                "pentagram-torque",
                *short,
                "--set",
                "limits.torque_scale=1e-9",
                "--mode",
                "closed-loop",
                solvers="best-response",
            ),
            expect="run",
            codes=(3,),
            outputs=("out/report.md",),
        )
    )
    add(
        Case(
            "limits-zero-solved-acceleration",
            "limits",
            qp_run(
                "pentagram-torque",
                *short,
                "--set",
                "limits.overrides=[" + ",".join(f"{{joint={j},acceleration=1e-9}}" for j in range(1, 7)) + "]",
                "--mode",
                "closed-loop",
                solvers="pdnn",
            ),
            expect="run",
            codes=(3,),
            outputs=("out/report.md",),
        )
    )
    for label, setting, names in [
        ("delay-negative", "communication.delay=-1", ("communication.delay",)),
        ("delay-huge", "communication.delay=100000000", ("communication.delay",)),
        ("loss-one", "communication.loss=1.0", ("communication.loss",)),
        ("loss-nan", "communication.loss=nan", ("communication.loss",)),
        ("rounds-zero", "communication.rounds=0", ("communication.rounds",)),
        ("rounds-huge", "communication.rounds=1000000000", ("communication.rounds",)),
        ("quantisation-negative", "communication.quantisation=-0.1", ("communication.quantisation",)),
        ("unknown-key", "communication.latency=3", ("communication.latency",)),
    ]:
        add(
            Case(
                f"communication-{label}",
                "communication",
                qp_run("three-axis-circle", "--set", setting, solvers="best-response"),
                names=names,
            )
        )
    mujoco = "pentagram-mujoco"
    for label, setting, names in [
        ("substeps-huge", "simulation.mujoco.substeps=100000000", ("simulation.mujoco.substeps",)),
        ("substeps-zero", "simulation.mujoco.substeps=0", ("simulation.mujoco.substeps",)),
        ("integrator-unknown", 'simulation.mujoco.integrator="leapfrog"', ("simulation.mujoco.integrator",)),
        ("mass-scale-negative", "simulation.mujoco.mass_scale=-1", ("simulation.mujoco.mass_scale",)),
        ("payload-nan", "simulation.mujoco.payload=nan", ("simulation.mujoco.payload",)),
        ("friction-inf", "simulation.mujoco.friction=inf", ("simulation.mujoco.friction",)),
        ("plant-unknown", 'simulation.plant="quantum"', ("simulation.plant",)),
    ]:
        add(Case(f"mujoco-{label}", "mujoco", qp_run(mujoco, *short, "--set", setting), names=names))
    add(
        Case(
            "mujoco-on-kinematic",
            "mujoco",
            qp_run("three-axis-circle", "--set", "simulation.mujoco.substeps=2"),
            names=("simulation.mujoco",),
        )
    )
    # ---- the cache and checkpoints
    for label, mangle in [
        ("pickle", pickle_entry),
        ("truncated", truncate),
        ("wrong-shapes", wrong_shapes),
        ("is-directory", to_directory),
    ]:
        add(
            Case(
                f"cache-{label}",
                "cache",
                [
                    "qpbench",
                    "run",
                    "three-axis-circle",
                    "--solvers",
                    "exact",
                    "--out",
                    "{work}/out",
                    "--mode",
                    "open-loop",
                    *FAST,
                ],
                expect="run",
                outputs=("out/report.md",),
                prepare=with_cache(mangle),
            )
        )
    add(
        Case(
            "cache-wrong-reference",
            "cache",
            [
                "qpbench",
                "run",
                "three-axis-circle",
                "--solvers",
                "exact",
                "--out",
                "{work}/out",
                "--mode",
                "open-loop",
                *FAST,
            ],
            expect="run",
            outputs=("out/report.md",),
            prepare=with_cache(wrong_values),
            check=lambda w, p: (
                None
                if "damaged" in p.stderr or "rebuil" in p.stderr
                else ("silent wrong", "a wrong cache entry was believed (no warning)")
            ),
        )
    )
    for label, mangle in [("pickle", pickle_entry), ("truncated", truncate), ("wrong-shapes", wrong_shapes)]:
        add(
            Case(
                f"checkpoint-{label}",
                "checkpoint",
                [
                    "qpbench",
                    "run",
                    "three-axis-circle",
                    "--solvers",
                    "exact,sweep-sleep",
                    "--out",
                    "{work}/out",
                    "--mode",
                    "closed-loop",
                    "--step-budget",
                    "20",
                    *FAST,
                ],
                expect="run",
                outputs=("out/report.md",),
                prepare=with_checkpoint(mangle),
                timeout=300,
            )
        )
    # ---- export, report (re-render), replay
    add(Case("report-missing", "report", ["qpbench", "report", "{work}/nowhere"], names=("nowhere",)))
    add(
        Case(
            "report-empty-dir",
            "report",
            ["qpbench", "report", "{work}/empty"],
            names=("empty",),
            prepare=lambda w: (w / "empty").mkdir(),
        )
    )
    add(
        Case(
            "report-garbage-json",
            "report",
            ["qpbench", "report", "{work}/bad"],
            names=("run.json",),
            files={"bad/run.json": "{not json"},
        )
    )
    add(
        Case(
            "report-json-list",
            "report",
            ["qpbench", "report", "{work}/bad"],
            names=("run.json",),
            files={"bad/run.json": "[1, 2, 3]"},
        )
    )

    def mangled_run(path: str, how: str) -> Callable[[Path], None]:
        def prepare(work: Path) -> None:
            quick_run(work)
            target = work / "run" / path
            if how == "truncate":
                target.write_bytes(target.read_bytes()[:100])
            elif how == "delete":
                target.unlink()
            elif how == "garbage":
                target.write_text("solver,status\n" + "x,y\n" * 3)
            elif how == "deep":
                target.write_text('{"a":' * 100000 + "1" + "}" * 100000)

        return prepare

    for path, how, names in [
        ("steps.parquet", "truncate", ("steps.parquet",)),
        ("run.json", "delete", ("run.json",)),
        ("summary.csv", "garbage", ("summary.csv",)),
        ("run.json", "deep", ("run.json",)),
    ]:
        add(
            Case(
                f"report-{path}-{how}",
                "report",
                ["qpbench", "report", "{work}/run"],
                names=names,
                prepare=mangled_run(path, how),
            )
        )
    add(
        Case(
            "report-rerender-ok",
            "report",
            ["qpbench", "report", "{work}/run"],
            expect="run",
            outputs=("run/report.md",),
            prepare=lambda w: quick_run(w),
        )
    )
    add(
        Case(
            "export-steps-negative",
            "export",
            ["qpbench", "export", "three-axis-circle", "--out", "{work}/exp", "--steps", "-1", *FAST],
            names=("--steps",),
        )
    )
    add(
        Case(
            "export-out-file",
            "export",
            ["qpbench", "export", "three-axis-circle", "--out", "{work}/afile", *FAST],
            names=("afile",),
            files={"afile": "x"},
        )
    )
    add(
        Case(
            "export-format",
            "export",
            ["qpbench", "export", "three-axis-circle", "--out", "{work}/exp", "--qp-format", "xml", *FAST],
            names=("--qp-format",),
        )
    )
    add(
        Case(
            "export-ok",
            "export",
            ["qpbench", "export", "three-axis-circle", "--out", "{work}/exp", "--steps", "5", *FAST],
            expect="run",
            codes=(0,),
            outputs=("exp/manifest.json",),
        )
    )

    def exported(work: Path) -> None:
        subprocess.run(
            [
                sys.executable,
                "-m",
                "qpbench.cli",
                "export",
                "three-axis-circle",
                "--out",
                str(work / "exp"),
                "--steps",
                "5",
                *FAST,
            ],
            cwd=work,
            capture_output=True,
            check=True,
            timeout=300,
        )

    def states_wrong_width(work: Path) -> None:
        import numpy as np  # noqa: PLC0415 (a tool)

        exported(work)
        path = work / "exp" / "states.npz"
        with np.load(path) as data:
            arrays = {k: np.asarray(data[k]) for k in data.files}
        arrays = {k: (v[:, :-1] if v.ndim == 2 else v) for k, v in arrays.items()}
        with open(path, "wb") as fh:
            np.savez(fh, **arrays)

    add(
        lib(
            "qpbench.rebuild_step('exp', 2)",
            ("states.npz",),
            "rebuild-step-wrong-width",
            "export",
            prepare=states_wrong_width,
        )
    )
    add(lib("qpbench.load_step('exp', 99)", ("99",), "load-step-missing", "export", prepare=exported))
    add(
        lib(
            "qpbench.load_step('exp', 2)",
            ("step_000002.npz",),
            "load-step-pickle",
            "export",
            prepare=lambda w: (
                exported(w),
                [planted_pickle(p, w.parent / MARKER) for p in sorted((w / "exp").glob("*.npz"))],
            ),
        )
    )
    add(
        lib(
            "qpbench.rebuild_step('exp', 2)",
            ("states.npz",),
            "rebuild-step-pickle",
            "export",
            prepare=lambda w: (exported(w), planted_pickle(w / "exp" / "states.npz", w.parent / MARKER)),
        )
    )
    # ---- the realtime study, the bench
    study = "python -m qpbench.apps.studies.realtime".split()
    add(Case("study-missing", "study", [*study, "{work}/nope.toml", "--out", "{work}/st"], names=("nope.toml",)))
    add(
        Case(
            "study-garbage",
            "study",
            [*study, "{work}/s.toml", "--out", "{work}/st"],
            names=("s.toml",),
            files={"s.toml": "]]]"},
        )
    )
    add(
        Case(
            "study-empty",
            "study",
            [*study, "{work}/s.toml", "--out", "{work}/st"],
            names=("s.toml",),
            files={"s.toml": ""},
        )
    )
    add(
        Case(
            "study-only-unknown",
            "study",
            [*study, "{repo}/sweeps/realtime.toml", "--out", "{work}/st", "--only", "warp"],
            names=("--only",),
        )
    )
    add(
        Case(
            "study-render-empty",
            "study",
            [*study, "{repo}/sweeps/realtime.toml", "--out", "{work}/st", "--render"],
            names=("st",),
        )
    )
    add(
        Case(
            "study-threads-zero",
            "study",
            [*study, "{repo}/sweeps/realtime.toml", "--out", "{work}/st", "--threads", "0"],
            names=("--threads",),
        )
    )
    add(
        Case(
            "study-bad-solver",
            "study",
            [*study, "{work}/s.toml", "--out", "{work}/st"],
            names=("nosuch",),
            files={
                "s.toml": 'name = "x"\nsolvers = ["nosuch"]\n[problems]\npentagram = []\n[period]\nperiods_ms = [1]\n'
            },
        )
    )
    add(
        Case(
            "study-bad-period",
            "study",
            [*study, "{work}/s.toml", "--out", "{work}/st"],
            names=("periods_ms",),
            files={
                "s.toml": 'name = "x"\nsolvers = ["exact"]\n[problems]\npentagram = ["time.duration=0.02"]\n'
                "[period]\nperiods_ms = [-1]\n"
            },
        )
    )
    add(
        Case(
            "study-out-in-package",
            "study",
            [*study, "{repo}/sweeps/realtime.toml", "--out", "{repo}/qpbench/sweep-study"],
            names=("--out",),
        )
    )
    add(
        Case(
            "bench-out-is-directory",
            "bench",
            ["qpbench", "bench", "--quick", "--out", "{work}/b"],
            names=("b.md",),
            prepare=lambda w: (w / "b.md").mkdir(),
            timeout=60,
        )
    )
    add(
        Case(
            "bench-out-in-package",
            "bench",
            ["qpbench", "bench", "--quick", "--out", "{repo}/qpbench/sweep-bench"],
            names=("--out",),
            timeout=60,
        )
    )
    # ---- sweeps
    add(
        Case(
            "sweep-missing",
            "sweep",
            ["qpbench", "sweep", "{work}/nope.toml", "--out", "{work}/sw"],
            names=("nope.toml",),
        )
    )
    add(
        Case(
            "sweep-name-escape",
            "sweep",
            ["qpbench", "sweep", "{work}/s.toml"],
            names=("name",),
            files={
                "s.toml": 'name = "/../../../x"\nsolvers = ["exact"]\n[problems]\nthree-axis-circle = ["time.duration=0.02"]\n'
            },
        )
    )
    add(
        Case(
            "sweep-garbage",
            "sweep",
            ["qpbench", "sweep", "{work}/s.toml", "--out", "{work}/sw"],
            names=("s.toml",),
            files={"s.toml": "[[[\n"},
        )
    )
    # ---- conformance and the pytest plugin
    conf = ["qpbench", "conformance"]
    for label, args, names in [
        ("steps-huge", ["exact", "--steps", "100000000"], ("--steps",)),
        ("steps-zero", ["exact", "--steps", "0"], ("--steps",)),
        ("tolerance-nan", ["exact", "--tolerance", "nan"], ("--tolerance",)),
        ("tolerance-negative", ["exact", "--tolerance", "-1"], ("--tolerance",)),
        ("tolerance-inf", ["exact", "--tolerance", "inf"], ("--tolerance",)),
        ("unknown-backend", ["nosuch-backend"], ("nosuch-backend",)),
        ("settings-malformed", ["exact", "--settings", "=3"], ("--settings",)),
        ("settings-budget", ["exact", "--settings", "budget=1"], ("budget",)),
        ("settings-unknown", ["osqp", "--settings", "warp=9"], ("warp",)),
        ("step-budget-negative", ["exact", "--step-budget", "-1"], ("--step-budget",)),
        ("plugin-init-raises", ["sweep-init"], ("sweep-init",)),
    ]:
        add(Case(f"conformance-{label}", "conformance", [*conf, *args], names=names, timeout=90))
    add(
        Case(
            "conformance-nan-backend",
            "conformance",
            [*conf, "sweep-nan", "--steps", "30", "--step-budget", "30"],
            expect="run",
            codes=(1,),
            check=not_in_stdout("sweep-nan: 12 of 12 checks pass"),
            timeout=400,
        )
    )
    add(
        Case(
            "conformance-bounds-ignored",
            "conformance",
            [*conf, "sweep-bounds", "--steps", "30", "--step-budget", "30"],
            expect="run",
            codes=(1,),
            check=conformance_fails("bounds respected, pentagram-limited"),
            timeout=400,
        )
    )
    pyt = ["pytest", "-q", "-p", "no:cacheprovider", "-p", "no:randomly"]
    add(
        Case(
            "pytest-steps-huge",
            "pytest-plugin",
            [*pyt, "--qpbench-backend", "exact", "--qpbench-steps", "100000000"],
            names=("--qpbench-steps",),
            codes=(4,),
            timeout=120,
        )
    )
    add(
        Case(
            "pytest-steps-negative",
            "pytest-plugin",
            [*pyt, "--qpbench-backend", "exact", "--qpbench-steps", "-3"],
            names=("--qpbench-steps",),
            timeout=120,
        )
    )
    add(
        Case(
            "pytest-tolerance-nan",
            "pytest-plugin",
            [*pyt, "--qpbench-backend", "exact", "--qpbench-tolerance", "nan"],
            names=("--qpbench-tolerance",),
            timeout=120,
        )
    )
    add(
        Case(
            "pytest-config-missing",
            "pytest-plugin",
            [*pyt, "--qpbench-config", "{work}/nope.toml"],
            names=("nope.toml",),
            timeout=120,
        )
    )
    # ---- the library API
    add(lib("qpbench.run(123)", ("problem",), "lib-run-int"))
    add(lib("qpbench.run('three-axis-circle', 123)", ("solvers",), "lib-run-solvers-int"))
    add(
        lib(
            "qpbench.run('three-axis-circle', 'exact', overrides='time.duration=0.05')",
            ("overrides",),
            "lib-run-overrides-string",
        )
    )
    add(
        lib(
            "qpbench.run('three-axis-circle', 'exact', ['time.duration=0.05'], mode='sideways')",
            ("mode",),
            "lib-run-mode",
        )
    )
    add(
        lib(
            "qpbench.run('three-axis-circle', 'exact', ['time.duration=0.05'], nosuch=1)",
            ("nosuch",),
            "lib-run-unknown-kwarg",
        )
    )
    add(lib("qpbench.load_problem([42])", ("[42]",), "lib-load-problem-list"))
    add(lib("qpbench.load_problem(None)", ("None",), "lib-load-problem-none"))
    add(lib("qpbench.load_problem('three-axis-circle', [42])", ("42",), "lib-load-problem-overrides"))
    add(
        lib(
            "qpbench.load_problem('three-axis-circle', 'time.duration=1')",
            ("overrides",),
            "lib-load-problem-overrides-str",
        )
    )
    add(lib("qpbench.create_backend(None)", ("None",), "lib-create-backend-none"))
    add(lib("qpbench.create_backend('exact', nosuch=1)", ("nosuch",), "lib-create-backend-setting"))
    add(lib("qpbench.create_backend('osqp', eps_abs='tiny')", ("eps_abs",), "lib-create-backend-type"))
    add(
        lib(
            "from qpbench.engine.replay import replay\nreplay(qpbench.create_backend('exact'), [1, 2, 3])",
            ("sequence",),
            "lib-replay-ints",
        )
    )
    add(lib("from qpbench.engine.replay import replay\nreplay('exact', [])", ("backend",), "lib-replay-string-backend"))
    add(
        lib(
            "from qpbench.engine.simulate import rollout\nrollout(qpbench.load_problem('three-axis-circle'), 'exact')",
            ("backend",),
            "lib-rollout-string",
        )
    )
    add(
        lib(
            "from qpbench.engine.simulate import rollout\n"
            "rollout(qpbench.load_problem('three-axis-circle'), qpbench.create_backend('exact'), steps=-5)",
            ("steps",),
            "lib-rollout-steps",
        )
    )
    add(
        lib(
            "from qpbench.engine.simulate import rollout\nrollout('three-axis-circle', qpbench.create_backend('exact'))",
            ("problem",),
            "lib-rollout-problem-str",
        )
    )
    add(
        lib(
            "from qpbench.engine.replay import reference_sequence\n"
            "reference_sequence(qpbench.load_problem('three-axis-circle'), -3)",
            ("steps",),
            "lib-reference-steps",
        )
    )
    # a snapshot is checked before a backend sees it (QPSnapshot.problems, in guarded_solve)
    solved = (
        "\nimport qpbench.backends\nsol = qpbench.backends.guarded_solve(qpbench.create_backend('exact'), qp)"
        "\nraise ValueError(sol.reason)"
    )
    add(
        lib(
            "qp = qpbench.QPSnapshot(P=[[1.0]], q=[0.0, 1.0])" + solved,
            ("malformed", "P is a list"),
            "lib-snapshot-lists",
        )
    )
    add(
        lib(
            "import numpy as np\nqp = qpbench.QPSnapshot(P=np.array([[np.nan]]), q=np.zeros(1))" + solved,
            ("malformed", "P"),
            "lib-snapshot-nan",
        )
    )
    add(
        lib("qpbench.export_sequence(qpbench.load_problem('three-axis-circle'), 5)", ("out_dir",), "lib-export-int-out")
    )
    # ---- third-party backends misbehaving
    failed = ("failed", "diverged")
    for backend in (
        "sweep-shape",
        "sweep-int",
        "sweep-nan",
        "sweep-inf",
        "sweep-complex",
        "sweep-none",
        "sweep-status",
        "sweep-xnone",
        "sweep-raise",
        "sweep-memory",
        "sweep-huge",
        "sweep-yshape",
        "sweep-ynan",
        "sweep-object",
    ):
        add(plugin_run(backend, check=summary_says(backend, *failed)))
    add(plugin_run("sweep-list", check=summary_says("sweep-list", "solved")))  # a list of numbers is a vector
    add(plugin_run("sweep-sleep", check=summary_says("sweep-sleep", *failed), extra=("--mode", "closed-loop")))
    add(plugin_run("sweep-f16", check=summary_says("sweep-f16", *failed)))
    add(plugin_run("sweep-mutate", check=summary_says("sweep-mutate", *failed)))
    add(plugin_run("sweep-bounds"))  # three-axis-circle has no bounds: the equality-constrained answer is right
    add(
        Case(
            "plugin-sweep-bounds-limited",
            "plugin",
            qp_run(limited, *short, "--step-budget", "30", solvers="exact-structured,sweep-bounds"),
            expect="run",
            outputs=("out/report.md",),
            check=bounds_check,
        )
    )
    for backend in (
        "sweep-iters",
        "sweep-negiters",
        "sweep-extras",
        "sweep-reason",
        "sweep-thread",
        "sweep-fork",
        "sweep-version",
        "sweep-version-type",
        "sweep-prepare",
    ):
        add(plugin_run(backend))
    add(plugin_run("sweep-init", expect="either", extra=()))
    add(
        plugin_run(
            "sweep-sleep", extra=("--isolate", "--mode", "closed-loop"), check=summary_says("sweep-sleep", *failed)
        )
    )
    add(plugin_run("sweep-fork", extra=("--isolate",)))
    for case in c[-2:]:
        case.name += "-isolated"
    add(
        Case(
            "plugin-open-loop-nan",
            "plugin",
            qp_run("three-axis-circle", "--mode", "open-loop", solvers="exact,sweep-ynan"),
            expect="run",
            outputs=("out/report.md",),
            check=open_loop_says("sweep-ynan"),
        )
    )
    add(
        Case(
            "plugin-open-loop-complex",
            "plugin",
            qp_run("three-axis-circle", "--mode", "open-loop", solvers="exact,sweep-complex"),
            expect="run",
            outputs=("out/report.md",),
            check=open_loop_says("sweep-complex"),
        )
    )
    for case in c:
        if case.expect in ("run", "either") and case.check is None and not case.outputs:
            case.check = report_exists
    return c


# --------------------------------------------------------------------------------------------
# Issue 33: nothing lost, nothing hung, nothing tampered (``--cases issue33``)


def script(code: str, name: str, surface: str, **kw) -> Case:
    """A short program that checks a contract itself: exit 0 when it holds, ``WRONG ...`` on
    stderr and exit 1 when it does not (any traceback shows)."""
    program = "import sys\ndef wrong(why):\n    print('WRONG', why, file=sys.stderr); sys.exit(1)\n" + textwrap.dedent(
        code
    )
    return Case(name, surface, ["python", "-c", program], expect="run", codes=(0,), **kw)


OUT_SETUP = """
import json, os
from pathlib import Path
from qpbench.engine import rundir
def committed(out, name="three-axis-circle", h="h1"):
    o = rundir.OutputDirectory(out, "run", h, problem_name=name)
    (o.staging / "run.json").write_text(json.dumps({"problem_name": name, "problem_hash": h}))
    (o.staging / "report.md").write_text("r")
    (o.staging / "figures").mkdir(); (o.staging / "figures" / "fig3_exact.png").write_bytes(b"p")
    o.commit()
"""

FOREIGN = {
    "file": "(out / 'precious.txt').write_text('mine'); keep = out / 'precious.txt'",
    "deep": "(out / 'a' / 'b').mkdir(parents=True); (out / 'a' / 'b' / 'c.txt').write_text('m'); keep = out / 'a/b/c.txt'",
    "hidden": "(out / '.notes').write_text('m'); keep = out / '.notes'",
    "figure": "(out / 'figures' / 'mine.png').write_bytes(b'm'); keep = out / 'figures' / 'mine.png'",
    "backup": "(out / 'report.md.bak').write_text('m'); keep = out / 'report.md.bak'",
    "symlink": "os.symlink('/etc/hostname', out / 'link'); keep = out / 'link'",
    "empty-dir": "(out / 'mine').mkdir(); keep = out / 'mine'",
}


def _output_cases() -> list[Case]:
    c = []
    for label, plant in FOREIGN.items():
        for force in (False, True):
            code = (
                OUT_SETUP
                + f"out = Path('out'); committed(out)\n{plant}\n"
                + "try:\n"
                + f"    rundir.OutputDirectory(out, 'run', 'h2', force={force}, problem_name='three-axis-circle')\n"
                + "    wrong('accepted')\n"
                + "except rundir.OutputDirectoryError as exc:\n"
                + "    if 'did not write' not in str(exc): wrong(exc)\n"
                + "if not (keep.exists() or keep.is_symlink()): wrong('deleted')\n"
            )
            c.append(script(code, f"h33-out-foreign-{label}{'-force' if force else ''}", "h33-outputs"))
    export = ["qpbench", "export", "three-axis-circle", "--steps", "1", "--force", "--out"]
    for where, tag in ((".", "cwd"), ("..", "parent"), ("../..", "grandparent")):
        c.append(
            Case(
                f"h33-out-{tag}",
                "h33-outputs",
                [*export, where],
                names=("working directory",),
                prepare=lambda work: (work / "keep.txt").write_text("mine"),
            )
        )
    c.append(Case("h33-out-home", "h33-outputs", [*export, "{case}/home"], names=("home folder",)))
    c.append(Case("h33-out-root", "h33-outputs", [*export, "/"], names=("root",)))
    stale = (
        OUT_SETUP
        + "stale = Path('.out.staging-0123456789ab'); stale.mkdir(); (stale / 'x').write_text('half')\n"
        + "old = Path('.out.old-0123456789ab'); old.mkdir()\n"
        + "o = rundir.OutputDirectory(Path('out'), 'run', 'h', problem_name='p')\n"
        + "if stale.exists() or old.exists() or len(o.removed) != 2: wrong(o.removed)\n"
    )
    c.append(script(stale, "h33-out-stale-staging", "h33-outputs"))
    live = (
        OUT_SETUP
        + "a = rundir.OutputDirectory(Path('out'), 'run', 'h', problem_name='p')\n"
        + "b = rundir.OutputDirectory(Path('out'), 'run', 'h', problem_name='p')\n"
        + "if b.removed or not a.staging.is_dir(): wrong('a running run staging folder was removed')\n"
    )
    c.append(script(live, "h33-out-live-staging", "h33-outputs"))
    late = (
        OUT_SETUP
        + "committed(Path('out'))\n"
        + "o = rundir.OutputDirectory(Path('out'), 'run', 'h1', problem_name='three-axis-circle')\n"
        + "Path('out/late.txt').write_text('m')\n"
        + "try:\n    o.commit(); wrong('committed over late.txt')\nexcept rundir.OutputDirectoryError:\n    pass\n"
        + "if not Path('out/late.txt').exists(): wrong('deleted')\n"
    )
    c.append(script(late, "h33-out-added-during-run", "h33-outputs"))
    return c


BROAD = """
import itertools, numpy as np
from qpbench.model.collision import neighbour_pairs
rng = np.random.default_rng({seed}); n = {n}
b = rng.uniform(0, 4, (n, 3)); r = rng.uniform(0.1, 0.7, n)
brute = [(i, j) for i, j in itertools.combinations(range(n), 2) if np.linalg.norm(b[i] - b[j]) < r[i] + r[j] + 0.05]
if neighbour_pairs(b, r, 0.05) != brute: wrong('pairs differ')
"""

LINE = """
import time, numpy as np
from qpbench.model.collision import neighbour_pairs
b = np.column_stack([np.arange(100000) * 0.5, np.zeros(100000), np.zeros(100000)])
t = time.perf_counter(); p = neighbour_pairs(b, np.full(100000, 0.4), 0.05)
if len(p) != 99999: wrong(len(p))
print(f'{time.perf_counter() - t:.2f} s for 1e5 arms')
"""

CLASH = """
import sys
from pathlib import Path
body = ''.join(f'[[solver]]\\nbackend = "exact"\\nlabel = "e {{k}}"\\n' for k in range({count}))
Path('s.toml').write_text(body + '[[solver]]\\nbackend = "exact"\\nlabel = "E_0"\\n')
from qpbench.engine.solver_config import load_solver_config, SolverConfigError
try:
    load_solver_config('s.toml')
except SolverConfigError as exc:
    print('REFUSED', exc, file=sys.stderr); sys.exit(2)
"""


def _scale_cases() -> list[Case]:
    c = []
    for n, seed in ((2, 0), (10, 1), (60, 2), (200, 3), (400, 4), (800, 5)):
        c.append(script(BROAD.format(seed=seed, n=n), f"h33-scale-broad-phase-{n}", "h33-scale"))
    c.append(script(LINE, "h33-scale-broad-phase-1e5-arms", "h33-scale"))
    collision = [
        "--set",
        'limits.apply=["acceleration"]',
        "--set",
        'limits.task="soft"',
        "--set",
        "limits.weight=1000.0",
    ]
    collision += ["--set"]
    collision += ["collision.margin=0.05", "--mode", "closed-loop"]  # (FAST: time.duration = 0.05 s)
    for count in (100, 1000, 10000):
        c.append(
            Case(
                f"h33-scale-swarm-collision-{count}",
                "h33-scale",
                qp_run("swarm", "--set", f"arms.count={count}", *collision, solvers="clarabel"),
                expect="either",
                names=("collision rows",),
                outputs=("out/report.md",),
                timeout=300,
            )
        )
    for rows, joints in ((985050, 60000), (10**7, 6000)):
        code = f"from qpbench.core.resources import check_collision_memory\ncheck_collision_memory({rows}, {rows * 12}, {joints})"
        c.append(lib(code, ("collision rows", "collision.margin"), f"h33-scale-collision-estimate-{rows}", "h33-scale"))
    for count in (1000, 20000):
        c.append(
            Case(
                f"h33-scale-label-clash-after-{count}",
                "h33-scale",
                ["python", "-c", CLASH.format(count=count)],
                names=("would write the same figure",),
                timeout=600,
            )
        )
    for count in (1000, 1_000_000):
        code = f"from qpbench.spec.problem import check_unique_overrides\ncheck_unique_overrides(['a.b=1'] * {count}, '--set')"
        c.append(lib(code, (f"given {count} times",), f"h33-scale-duplicate-overrides-{count}", "h33-scale"))
    return c


VERSION = """
import time
from qpbench.backends import Backend, backend_version
class B(Backend):
    name = 'b'
    def solve(self, qp, prepared=None): return None
    def version(self):
        {body}
t = time.perf_counter(); v = backend_version(B(), seconds=1.0)
if not v.startswith('unknown ('): wrong(v)
if time.perf_counter() - t > 30: wrong('took too long')
"""

SETUP_WRITES = """
import ctypes, numpy as np
from qpbench.backends import Backend, Dimensions, guarded_setup
from qpbench.spec.problem import load_problem
from qpbench.model.instance import instantiate
inst = instantiate(load_problem('three-axis-circle', ['time.duration=0.01']))
qp = inst.builder.build(0.0, inst.q0, inst.qd0)[0]
target = np.asarray(getattr(qp, '{field}'))
class W(Backend):
    name = 'w'
    def setup(self, dims, qp=None):
        shifted = np.ascontiguousarray(target) + 1.0
        ctypes.memmove(target.ctypes.data, shifted.ctypes.data, shifted.nbytes)
    def solve(self, qp, prepared=None): return None
why = guarded_setup(W(), Dimensions.of(qp), qp)
if why is None or 'changed the QP' not in why: wrong(why)
"""

SETUP_RAISES = """
from qpbench.apps.testing import conformance
from qpbench.backends import Backend, create_backend
class S(Backend):
    name = 's'
    def setup(self, dims, qp=None): raise {exc}
    def solve(self, qp, prepared=None): return create_backend('exact').solve(qp)
seq = conformance.recorded_sequence('three-axis-circle', 3)
try:
    conformance.check_does_not_modify_input(S, seq, 3)
    wrong('passed')
except AssertionError as e:
    print(e)
"""


def _guard_cases() -> list[Case]:
    c = []
    versions = {
        "hang": "time.sleep(3600)",
        "raise": "raise RuntimeError('no version')",
        "exit": "raise SystemExit(3)",
        "int": "return 7",
        "none": "return None",
        "busy-loop": "while True: time.sleep(0.01)",
    }
    for label, body in versions.items():
        c.append(script(VERSION.format(body=body), f"h33-guard-version-{label}", "h33-guard"))
    for name in ("q", "b", "P", "A"):
        c.append(script(SETUP_WRITES.format(field=name), f"h33-guard-setup-writes-{name}", "h33-guard"))
    for exc in ("ValueError('bad')", "RuntimeError('bad')", "ZeroDivisionError('bad')", "SystemExit(4)"):
        c.append(script(SETUP_RAISES.format(exc=exc), f"h33-guard-conformance-setup-{exc.split('(')[0]}", "h33-guard"))
    c.append(
        Case(
            "h33-guard-conformance-qpalm-max-iter-0",
            "h33-guard",
            ["qpbench", "conformance", "qpalm", "--steps", "5", "--settings", "max_iter=0"],
            expect="run",
            codes=(0, 1, 3),
            timeout=600,
        )
    )
    return c


ENCODINGS = {
    "latin1": 'name = "caf\xe9"\n'.encode("latin-1"),
    "utf16": 'name = "x"\n'.encode("utf-16"),
    "ff-start": b"\xff" + b'name = "x"\n',
    "cut-utf8": b'name = "\xc3"\n',
    "cp1252": 'name = "\u201cq\u201d"\n'.encode("cp1252"),
}
SHORT_PROBLEM = "p = qpbench.load_problem('three-axis-circle', ['time.duration=0.01'])\n"


def _encoding_cases() -> list[Case]:
    c = []
    argvs = {
        "problem": ["qpbench", "run", "{work}/f.toml", "--solvers", "exact", "--quiet"],
        "solvers": ["qpbench", "run", "three-axis-circle", "--solvers", "{work}/f.toml", "--quiet"],
        "sweep": ["qpbench", "sweep", "{work}/f.toml", "--out", "{work}/s"],
    }
    for label, data in ENCODINGS.items():
        for kind, argv in argvs.items():
            c.append(
                Case(
                    f"h33-encoding-{kind}-{label}",
                    "h33-encoding",
                    argv,
                    names=("f.toml", "UTF-8"),
                    prepare=lambda work, data=data: (work / "f.toml").write_bytes(data),
                )
            )
    for value, tag in (("'10'", "str"), ("2.5", "float"), ("-1", "negative"), ("True", "bool"), ("[3]", "list")):
        code = (
            SHORT_PROBLEM
            + f"from qpbench.engine.replay import reference_sequence\nreference_sequence(p, steps={value})"
        )
        c.append(lib(code, ("reference_sequence", "'steps'"), f"h33-types-reference-steps-{tag}", "h33-types"))
    more = [
        (
            "from qpbench.engine.replay import reference_sequence\nreference_sequence(p, 2, cache_dir=3)",
            ("'cache_dir'",),
            "cache-dir",
        ),
        (
            "from qpbench.engine.replay import reference_sequence\nreference_sequence('three-axis-circle', 2)",
            ("'problem'",),
            "reference-problem",
        ),
        (
            "from qpbench.engine.harness import open_loop\nopen_loop(p, [], steps='3')",
            ("open_loop",),
            "open-loop-steps",
        ),
        (
            "from qpbench.apps.export import export_sequence\nexport_sequence(p, 'e', steps='3')",
            ("export_sequence",),
            "export-steps",
        ),
        (
            "from qpbench.engine.simulate import rollout\nrollout(p, qpbench.create_backend('exact'), steps='3')",
            ("rollout",),
            "rollout-steps",
        ),
    ]
    for code, names, tag in more:
        c.append(lib(SHORT_PROBLEM + code, names, f"h33-types-{tag}", "h33-types"))
    return c


LABEL = """
import numpy as np
from qpbench.spec.problem import load_problem
from qpbench.model.instance import instantiate
from qpbench.analysis.violations import limit_violation
inst = instantiate(load_problem('handover', ['time.duration=0.01']))
qp = inst.builder.build(0.0, inst.q0, inst.qd0, 0, structured=True)[0]
handed = qp if {structured} else qp.without_structure()
G = qp.G.toarray() if hasattr(qp.G, 'toarray') else np.asarray(qp.G); r = qp.n_ineq - 1
x = (qp.h[r] + {shift}) / float(G[r] @ G[r]) * G[r]
m = limit_violation(inst.builder.limits, inst.q0, inst.qd0, x, handed, joints_per_arm=inst.builder.sizes)
if m is None or 'collision row' not in m or 'torque' in m: wrong(m)
"""

RESUME = """
import warnings
from pathlib import Path
from qpbench.spec.problem import load_problem
from qpbench.backends import create_backend
from qpbench.engine.simulate import rollout
from qpbench.engine.harness import closed_loop, save_rollout
from qpbench.engine.rundir import Checkpoints
from qpbench.engine.solver_config import SolverEntry
p = load_problem('three-axis-circle', ['time.duration=0.02', 'metrics.transient=0'])
c = Checkpoints(Path('out'), {{'problem': p.hash}}); save_rollout(c, rollout(p, create_backend('exact')))
f = next(c.directory.glob('*.npz')); raw = f.read_bytes()
f.write_bytes({{'zeros': bytes(100), 'truncated': raw[: len(raw) // 2], 'not-npz': b'PK junk'}}['{damage}'])
with warnings.catch_warnings():
    warnings.simplefilter('ignore')
    closed_loop(p, [SolverEntry('exact', 'exact', {{}})], checkpoints=c)
if c.loaded != 0: wrong(f'counted {{c.loaded}} discarded checkpoint(s) as resumed')
"""

TOLERANCES = [
    ("qpalm", "eps_abs"),
    ("osqp", "eps_abs"),
    ("piqp", "eps_abs"),
    ("clarabel", "tol_feas"),
    ("daqp", "primal_tol"),
    ("fb-znn", "epsilon"),
    ("best-response", "dual_tolerance"),
]


def _setting_cases() -> list[Case]:
    c = []
    for structured in (False, True):
        for shift in (2.0, 50.0):
            tag = f"{'structured' if structured else 'plain'}-{shift:g}"
            c.append(
                script(LABEL.format(structured=structured, shift=shift), f"h33-labels-handover-{tag}", "h33-labels")
            )
    for backend, key in TOLERANCES:
        for value, says, tag in (
            ("float('nan')", "NaN", "nan"),
            ("-1.0", "must be", "negative"),
            ("float('inf')", "infinite", "inf"),
            ("0.0", "positive", "zero"),
        ):
            code = f"qpbench.create_backend('{backend}', {key}={value})"
            c.append(lib(code, (key, says), f"h33-tolerance-{backend}-{key}-{tag}", "h33-tolerance"))
    c.append(
        lib(
            "qpbench.create_backend('osqp', eps_rel=-1.0)",
            ("eps_rel", "non-negative"),
            "h33-tolerance-osqp-eps_rel-negative",
            "h33-tolerance",
        )
    )
    accepted = "import math, qpbench\nqpbench.create_backend('osqp', eps_rel=0.0)\n"
    accepted += "qpbench.create_backend('clarabel', time_limit=math.inf)\n"
    c.append(script(accepted, "h33-tolerance-still-accepted", "h33-tolerance"))
    twice = qp_run("three-axis-circle", "--set", "gains.omega=0.1", "--set", "gains.omega=0.2")
    c.append(Case("h33-overrides-set-twice", "h33-tolerance", twice, names=("gains.omega", "given 2 times")))
    thrice = "qpbench.run('three-axis-circle', 'exact', overrides=['time.duration=0.01'] * 3)"
    c.append(lib(thrice, ("given 3 times",), "h33-overrides-library-thrice", "h33-tolerance"))
    nan = ["qpbench", "conformance", "qpalm", "--steps", "5", "--settings", "eps_abs=nan"]
    c.append(Case("h33-conformance-nan-setting", "h33-tolerance", nan, names=("eps_abs", "NaN")))
    for damage in ("zeros", "truncated", "not-npz"):
        c.append(script(RESUME.format(damage=damage), f"h33-resume-{damage}", "h33-resume"))
    return c


def issue33_cases() -> list[Case]:
    """The cases of issue 33's sweep (``--cases issue33``): outputs, scale, backends under the
    guard, encodings and argument types, labels, tolerances and overrides, resume."""
    return [*_output_cases(), *_scale_cases(), *_guard_cases(), *_encoding_cases(), *_setting_cases()]


# --------------------------------------------------------------------------------------------
def snapshot(root: Path, cases_dir: Path) -> set[str]:
    """The files under ``root`` outside the case folders (``cases_dir/NNN-name``; relative paths)."""
    found = set()
    for dirpath, dirnames, filenames in os.walk(root):
        here = Path(dirpath)
        if here.parent == cases_dir:
            dirnames[:] = []
            continue
        dirnames[:] = [d for d in dirnames if d not in (".git", ".venv", "__pycache__", ".ruff_cache")]
        for name in filenames + [d for d in dirnames if (here / d).is_symlink()]:
            found.add(str((here / name).relative_to(root)))
    return found


def repo_state() -> str:
    """``git status`` of the repository tree (untracked files included, ignored ones too)."""
    result = subprocess.run(
        ["git", "status", "--porcelain", "--untracked-files=all", "--ignored"],
        cwd=REPO,
        capture_output=True,
        text=True,
    )
    caches = ("__pycache__", ".venv/", ".egg-info", ".ruff_cache", ".pytest_cache", ".import_linter_cache")
    lines = [line for line in result.stdout.splitlines() if not any(part in line for part in caches)]
    return "\n".join(sorted(lines))


def substitute(text: str, work: Path, case_dir: Path, plugin: Path) -> str:
    return (
        text.replace("{work}", str(work))
        .replace("{case}", str(case_dir))
        .replace("{repo}", str(REPO))
        .replace("{plugin}", str(plugin))
    )


def command(case: Case, work: Path, case_dir: Path, plugin: Path) -> list[str]:
    argv = [substitute(a, work, case_dir, plugin) for a in case.argv]
    head_word, rest = argv[0], argv[1:]
    if head_word == "qpbench":
        return [sys.executable, "-m", "qpbench.cli", *rest]
    if head_word == "python":
        return [sys.executable, *rest]
    if head_word == "pytest":
        return [sys.executable, "-m", "pytest", *rest]
    raise ValueError(f"case {case.name}: unknown program {head_word!r}")


def classify(case: Case, proc, work: Path, elapsed: float, timed_out: bool) -> tuple[str, str]:
    """The category of a finished case and the reason."""
    if timed_out:
        return "hang", f"no end within {case.timeout:g} s"
    err = proc.stderr or ""
    said = err + (proc.stdout or "")
    refused = proc.returncode in (1, 2, 4) and not all(
        (work / o).exists() for o in case.outputs if case.expect == "either"
    )
    if "Traceback (most recent call last)" in err and not (case.expect == "run" and proc.returncode in case.codes):
        return "traceback", "a traceback on stderr"
    if proc.returncode < 0:
        return "lost", f"killed by signal {-proc.returncode}"
    if case.expect == "refuse" or (case.expect == "either" and refused):
        if proc.returncode == 0 or (case.expect == "refuse" and proc.returncode == 3):
            return "silent wrong", f"accepted (exit {proc.returncode})"
        missing = [n for n in case.names if n.lower() not in said.lower()]
        if missing:
            return "traceback", f"an error that does not name {missing}"
        return "ok", f"refused, naming {list(case.names)}"
    # a case that should run
    if proc.returncode not in case.codes:
        if "Traceback (most recent call last)" in err:
            return "traceback", "a traceback on stderr"
        return "lost", f"exit {proc.returncode}, expected {case.codes}"
    missing = [o for o in case.outputs if not (work / o).exists()]
    if missing:
        return "lost", f"missing {missing}"
    if case.check is not None:
        verdict = case.check(work, proc)
        if verdict is not None:
            return verdict
    return "ok", f"ran (exit {proc.returncode})"


def run_case(index: int, case: Case, root: Path, plugin: Path, numba_dir: str) -> dict:
    case_dir = root / "cases" / f"{index:03d}-{case.name}"
    shutil.rmtree(case_dir, ignore_errors=True)
    work = case_dir / "work"
    for sub in ("work", "home", "cache", "mpl", "tmp"):
        (case_dir / sub).mkdir(parents=True, exist_ok=True)
    env = os.environ.copy()
    env.update(
        HOME=str(case_dir / "home"),
        QPBENCH_CACHE=str(case_dir / "cache"),
        MPLCONFIGDIR=str(case_dir / "mpl"),
        TMPDIR=str(case_dir / "tmp"),
        NUMBA_CACHE_DIR=numba_dir,
        PYTHONPATH=os.pathsep.join([str(plugin), env.get("PYTHONPATH", "")]),
    )
    env.pop("QPBENCH_RESULTS", None)
    for rel, text in case.files.items():
        path = work / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(substitute(text, work, case_dir, plugin), errors="surrogateescape")
    started = time.monotonic()
    result = {"case": case.name, "surface": case.surface}
    saved = os.environ.copy()
    try:
        if case.prepare is not None:
            os.environ.update(env)
            try:
                case.prepare(work)
            finally:
                os.environ.clear()
                os.environ.update(saved)
        argv = command(case, work, case_dir, plugin)
        result["command"] = shlex.join(a if len(a) < 200 else a[:200] + "..." for a in argv)
        proc = subprocess.Popen(
            argv, cwd=work, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
        )
        timed_out = False
        try:
            out, err = proc.communicate(timeout=case.timeout)
        except subprocess.TimeoutExpired:
            timed_out = True
            os.killpg(proc.pid, 9)
            out, err = proc.communicate()
        try:  # a forked or lingering process of the case
            os.killpg(proc.pid, 9)
        except ProcessLookupError:
            pass
        completed = subprocess.CompletedProcess(argv, proc.returncode, out, err)
        category, reason = classify(case, completed, work, time.monotonic() - started, timed_out)
        result.update(returncode=proc.returncode, stdout=out[-1500:], stderr=err[-2500:])
    except Exception as exc:  # the sweep's own preparation failed: reported, never hidden
        category, reason = "lost", f"the case could not be prepared: {type(exc).__name__}: {exc}"
    for folder in case_dir.rglob("*"):  # let the read-only folders be cleaned up later
        if folder.is_dir() and not folder.is_symlink():
            folder.chmod(folder.stat().st_mode | stat.S_IWUSR)
    if (case_dir / MARKER).exists() or (root / MARKER).exists():
        category, reason = "security", "a planted pickle was loaded (its payload wrote the marker)"
    result.update(category=category, reason=reason, seconds=round(time.monotonic() - started, 1))
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, help="a folder for the cases (created; never under the repository)")
    parser.add_argument("--jobs", type=int, default=2, help="cases run at once (default 2)")
    parser.add_argument("--only", default="", help="comma-separated surfaces or case-name prefixes to run")
    parser.add_argument("--list", action="store_true", help="list the cases and exit")
    parser.add_argument(
        "--cases", choices=("issue23", "issue33"), default="issue23", help="the set of cases (default: issue 23's)"
    )
    parser.add_argument("--timeout", type=float, default=None, help="a per-case time limit (s) below each case's own")
    args = parser.parse_args(argv)
    root = Path(args.out).resolve()
    if root == REPO or REPO in root.parents:
        parser.error(f"--out {root} is inside the repository; give a folder outside it (such as /tmp/sweep)")
    selected = cases() if args.cases == "issue23" else issue33_cases()
    if args.timeout is not None:
        for case in selected:
            case.timeout = min(case.timeout, args.timeout)
    if args.only:
        wanted = [w.strip() for w in args.only.split(",") if w.strip()]
        selected = [c for c in selected if c.surface in wanted or any(c.name.startswith(w) for w in wanted)]
    if args.list:
        for case in selected:
            print(f"{case.surface:14s} {case.name}")
        print(f"{len(selected)} cases")
        return 0
    root.mkdir(parents=True, exist_ok=True)
    plugin = root / "plugin"
    write_plugin(plugin)
    numba_dir = subprocess.run(
        [sys.executable, "-c", "from qpbench.core.cachedirs import numba_cache_dir; print(numba_cache_dir())"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    before_repo = repo_state()
    before_root = snapshot(root, root / "cases")
    results: list[dict] = []
    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        futures = [pool.submit(run_case, i, case, root, plugin, numba_dir) for i, case in enumerate(selected)]
        for future in futures:
            result = future.result()
            results.append(result)
            print(
                f"{result['category']:12s} {str(result.get('returncode', '-')):>4s} {result['seconds']:6.1f}s "
                f"{result['surface']:13s} {result['case']}: {result['reason']}",
                flush=True,
            )
    escaped_repo = sorted(set(repo_state().splitlines()) - set(before_repo.splitlines()))
    escaped_root = sorted(snapshot(root, root / "cases") - before_root - {"sweep.json"})
    for line in escaped_repo:  # remove the new files a case wrote into the repository tree (reported below)
        path = REPO / line[3:].strip()
        # only the untracked paths the cases name (sweep-*): never a tracked file, never one of the
        # user's own (edits made in the checkout while the sweep ran are reported, and kept)
        if line[:2] in ("??", "!!") and any(part.startswith("sweep-") for part in path.relative_to(REPO).parts):
            if path.is_dir() and not path.is_symlink():
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink(missing_ok=True)
    if escaped_repo or escaped_root:
        results.append(
            {
                "case": "files-outside-the-cases",
                "surface": "all",
                "category": "security",
                "reason": f"written outside the case folders: repository {escaped_repo}, {root} {escaped_root}",
                "seconds": 0.0,
            }
        )
        print(f"security     files written outside the case folders: {escaped_repo + escaped_root}")
    counts = Counter(r["category"] for r in results)
    (root / "sweep.json").write_text(json.dumps({"counts": counts, "cases": results}, indent=1))
    print(f"\n{len(results)} cases: " + ", ".join(f"{counts.get(k, 0)} {k}" for k in CATEGORIES))
    return 0 if counts.get("ok", 0) == len(results) else 1


if __name__ == "__main__":
    sys.exit(main())
