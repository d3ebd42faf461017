"""Output directories as consistent units, and the finished work of a run kept across Ctrl-C.

A run (``qpbench run``, ``export``, ``robustness``) writes its whole output into a fresh staging
directory beside ``--out`` and moves it into place only when it is complete
(:meth:`OutputDirectory.commit`): ``--out`` is at every moment either the previous run's output
or the new one, never a mix. ``run.json`` (``manifest.json`` for an export) records a run id and
the SHA-256 of every data file (:func:`file_digests`), so :func:`check_files` can tell a file
that does not belong to the run.

``--out`` may already hold a previous output of the same command for the same problem (the same
name; another hash, from other settings or another version of qpbench, is replaced with a
note): it is replaced as a whole. Anything else that is not empty (another problem's output,
files qpbench did not write) is refused unless ``force``.

A directory that holds a committed reference report (:func:`reference_report`: the form
:mod:`qpbench.report.reference` prunes a report to, or a report whose files git tracks) is never
replaced by accident: writing into it needs ``force`` too, even for its own problem.

The finished rollouts and replays of a run are checkpointed one by one (:class:`Checkpoints`,
in ``.<out>.partial-<key>/`` beside ``--out``, the key hashing everything that determines the
results): after Ctrl-C, a crash or a kill, the same command resumes from them, and they are
removed once the run is committed. Checkpoints are data files (``.npz`` without pickles), checked
before use: a file planted there can at worst be discarded, never run.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.resources
import json
import os
import shutil
import subprocess
import uuid
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

try:
    import fcntl
except ImportError:  # (not on Windows: stale staging folders are then left in place)
    fcntl = None

from qpbench.core.atomic import write_with
from qpbench.core.datafile import DataFileError, NpzData, Schema, read_npz
from qpbench.core.errors import QPBenchError

T = TypeVar("T")

#: The file that identifies each kind of output directory.
MANIFESTS = {"run": "run.json", "robustness": "run.json", "export": "manifest.json"}
#: The files that make a directory a report (a run, robustness, sweep or export directory).
REPORT_FILES = ("report.md", "run.json", "sweep.json", "manifest.json")
#: The step records a run writes and a committed reference report leaves out.
STEP_RECORDS = ("steps.parquet", "arms.parquet", "open_loop.parquet")
#: The heading :func:`qpbench.report.reference.prune` adds to the ``report.md`` it prunes.
REFERENCE_NOTE_HEADING = "## Not kept in the repository"


class OutputDirectoryError(QPBenchError):
    """``--out`` cannot be written, or holds something this run must not replace."""


def _manifest(path: Path, kind: str) -> dict[str, Any] | None:
    """The manifest of an output directory of ``kind``, or None when it has none (or an
    unreadable one)."""
    try:
        return json.loads((path / MANIFESTS[kind]).read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError):  # (RecursionError: JSON nested too deep)
        return None


def reference_report(directory: str | os.PathLike) -> str | None:
    """Why ``directory`` holds a committed reference report, or None when it does not.

    The rule reads the directory's content, not its name. A directory holds a reference report
    when it has a report file (:data:`REPORT_FILES`) and one of:

    - its ``report.md`` has the note :func:`qpbench.report.reference.prune` writes
      (:data:`REFERENCE_NOTE_HEADING`);
    - its ``run.json`` records step records (:data:`STEP_RECORDS`) that are absent (pruned);
    - git tracks one of its report files (a committed report, wherever it is in the checkout;
      asked of ``git ls-files``; without git, or outside a repository, this test is false).
    """
    directory = Path(directory)
    present = [name for name in REPORT_FILES if (directory / name).is_file()]
    if not present:
        return None
    try:
        if REFERENCE_NOTE_HEADING in (directory / "report.md").read_text(errors="replace"):
            return f"its report.md says {REFERENCE_NOTE_HEADING[3:]!r} (qpbench.report.reference pruned it)"
    except OSError:
        pass
    recorded = (_manifest(directory, "run") or {}).get("files")
    if isinstance(recorded, dict):
        pruned = [name for name in STEP_RECORDS if name in recorded and not (directory / name).exists()]
        if pruned:
            return f"its run.json records {', '.join(pruned)}, which it no longer holds (a pruned reference report)"
    tracked = _git_tracked(directory, present)
    if tracked:
        return f"git tracks its {', '.join(tracked)} (a committed report)"
    return None


def _git_tracked(directory: Path, names: list[str]) -> list[str]:
    """The files of ``names`` in ``directory`` that git tracks (none without git or a repository)."""
    try:
        listed = subprocess.run(
            ["git", "-C", str(directory), "ls-files", "-z", "--", *names],
            capture_output=True,
            text=True,
            timeout=30,
        )
    except (OSError, subprocess.SubprocessError):
        return []
    if listed.returncode != 0:
        return []
    return sorted({Path(name).name for name in listed.stdout.split("\0") if name} & set(names))


#: The data packages qpbench reads its built-in problems, solver configurations and robots from.
DATA_PACKAGES = ("qpbench.problems", "qpbench.solvers", "qpbench.robots")


def own_folders() -> list[Path]:
    """qpbench's own folders (resolved): the package's and those of its data packages
    (:data:`DATA_PACKAGES`; in an editable install, ``problems/`` and ``solvers/`` of the
    checkout)."""
    folders = [Path(__file__).resolve().parents[1]]
    for package in DATA_PACKAGES:
        try:
            folders.append(Path(str(importlib.resources.files(package))).resolve())
        except (ModuleNotFoundError, TypeError):  # (not installed as a folder)
            continue
    return folders


def refuse_own_files(target: str | os.PathLike, what: str = "--out") -> None:
    """Raise :class:`OutputDirectoryError` when the output path ``target`` (symlinks resolved) is
    inside one of qpbench's own folders (:func:`own_folders`: a report there would mix with the
    installed code and data), is one of them or a folder that holds one (replacing it, as
    ``--force`` does, would delete qpbench itself), or is the user's home folder or the
    filesystem's root: refused whatever ``--force`` says."""
    resolved = Path(target).resolve()
    if resolved == Path(resolved.anchor) or resolved == Path.home().resolve():
        raise OutputDirectoryError(
            f"{target}: {what} is {'the filesystem root' if resolved == Path(resolved.anchor) else 'your home folder'}; "
            "an output replaces its folder: choose a folder of its own (the default is qpbench-results/<problem>)"
        )
    cwd = Path.cwd().resolve()
    if resolved == cwd or resolved in cwd.parents:
        raise OutputDirectoryError(
            f"{target}: {what} is the working directory{'' if resolved == cwd else ' or a folder holding it'}; an "
            "output replaces its folder: choose a folder of its own (the default is qpbench-results/<problem>)"
        )
    for folder in own_folders():
        if resolved == folder or folder in resolved.parents:
            raise OutputDirectoryError(
                f"{target}: {what} is inside qpbench's own files ({folder}); choose a folder outside the package "
                "(the default is qpbench-results/<problem>)"
            )
        if resolved in folder.parents:
            raise OutputDirectoryError(
                f"{target}: {what} holds qpbench's own files ({folder}); an output replaces its folder: choose "
                "a folder of its own (the default is qpbench-results/<problem>)"
            )


def refuse_reference_report(target: str | os.PathLike, force: bool) -> None:
    """Raise :class:`OutputDirectoryError` when ``target`` is qpbench's own folder, inside it or
    one that holds it (:func:`refuse_own_files`, whatever ``force`` says), or when it holds a
    committed reference report (:func:`reference_report`) and ``force`` is false: the message
    names the directory and ``--force``."""
    refuse_own_files(target)
    if force:
        return
    why = reference_report(target)
    if why is not None:
        raise OutputDirectoryError(
            f"{target}: --out holds a committed reference report ({why}); writing there would replace it: "
            "choose another --out (the default is qpbench-results/<problem>), or pass --force to replace it"
        )


#: The longest last part of an output path (bytes): the staging and old folders beside it,
#: ``.<name>.staging-<12 hex>``, must fit the 255 bytes of a file name.
MAX_NAME_BYTES = 255 - len(".") - len(".staging-") - 12
#: The file in every committed output that lists the files qpbench wrote there (one relative
#: path a line): any other file in ``--out`` is the user's, and is never replaced.
INVENTORY = ".qpbench-files"
#: The kinds of file an output written before :data:`INVENTORY` existed holds at its top level
#: (tables, records, manifests, reports, exported steps): taken as qpbench's.
LEGACY_SUFFIXES = (".csv", ".parquet", ".json", ".md", ".npz")
#: Where a foreign file is named, at most this many are listed.
NAMED = 5


def _files_under(directory: Path) -> list[str]:
    """Every file and symlink under ``directory`` (relative POSIX paths, sorted); empty folders too."""
    found = []
    for root, dirs, files in os.walk(directory):
        here = Path(root)
        for name in files:
            found.append((here / name).relative_to(directory).as_posix())
        for name in dirs:
            path = here / name
            if path.is_symlink() or not any(path.iterdir()):
                found.append(path.relative_to(directory).as_posix() + "/")
    return sorted(found)


def _written_by_qpbench(directory: Path, kind: str) -> set[str]:
    """The files of ``directory`` qpbench wrote: those its :data:`INVENTORY` lists, or (an output
    committed before the inventory existed) its manifest, the data files the manifest records,
    the top-level files of the kinds qpbench writes (:data:`LEGACY_SUFFIXES`) and the PNG and SVG
    figures under ``figures/``."""
    try:
        return set((directory / INVENTORY).read_text(encoding="utf-8").splitlines()) | {INVENTORY}
    except (OSError, UnicodeDecodeError):
        pass
    manifest = _manifest(directory, kind) or {}
    recorded = manifest.get("files")
    written = {MANIFESTS[kind], "report.md"} | (set(recorded) if isinstance(recorded, dict) else set())
    written |= {
        path.name
        for path in directory.iterdir()
        if path.is_file() and not path.is_symlink() and path.suffix in LEGACY_SUFFIXES
    }
    figures = directory / "figures"
    if figures.is_dir() and not figures.is_symlink():
        written |= {
            f"figures/{path.name}" for path in figures.iterdir() if path.is_file() and path.suffix in (".png", ".svg")
        }
    return written


def foreign_files(directory: Path, kind: str) -> list[str]:
    """The files under ``directory`` that qpbench did not write there (:func:`_written_by_qpbench`)."""
    written = _written_by_qpbench(directory, kind)
    return [name for name in _files_under(directory) if name not in written]


def _try_lock(path: Path) -> int | None:
    """An open descriptor of the folder ``path`` holding an exclusive ``flock`` (released when the
    process ends, however it ends), or None when another process holds it (or it cannot be opened)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        return None
    return fd


def remove_stale_staging(target: Path) -> list[Path]:
    """Remove the staging and old folders beside ``target`` (``.<name>.staging-<id>``,
    ``.<name>.old-<id>``) that no running qpbench holds: a running run holds a ``flock`` on its
    staging folder until it ends, so a folder nobody holds was left by a killed run. Returns the
    folders removed (none without ``fcntl``)."""
    if fcntl is None or not target.parent.is_dir():
        return []
    removed = []
    for pattern in (f".{target.name}.staging-*", f".{target.name}.old-*"):
        for path in sorted(target.parent.glob(pattern)):
            if path.is_symlink() or not path.is_dir():
                continue
            fd = _try_lock(path)
            if fd is None:
                continue
            try:
                shutil.rmtree(path, ignore_errors=True)
            finally:
                os.close(fd)
            removed.append(path)
    return removed


class OutputDirectory:
    """The output directory ``target`` of one run of ``kind`` for the problem ``problem_hash``.

    Checks at creation, before any computation, that ``target`` may be replaced and that its
    parent is writable (by creating the staging directory :attr:`staging`).
    """

    def __init__(
        self,
        target: str | os.PathLike,
        kind: str,
        problem_hash: str,
        force: bool = False,
        problem_name: str | None = None,
    ) -> None:
        # absolute from the start: a backend that changes the working directory (os.chdir) in a
        # solve must not move the output
        self.target = Path(target).absolute()
        if len(os.fsencode(self.target.name)) > MAX_NAME_BYTES:
            raise OutputDirectoryError(
                f"{target}: the last part of --out is {len(os.fsencode(self.target.name))} bytes long; at most "
                f"{MAX_NAME_BYTES} (the staging folder beside it adds {255 - MAX_NAME_BYTES} to the 255 a name may have)"
            )
        self.kind = kind
        self.run_id = uuid.uuid4().hex
        self.replaces: str | None = None  # a note when an earlier output of the problem is replaced
        self.removed: list[Path] = []  # staging folders of killed runs removed (said by the caller)
        self._lock: int | None = None
        try:
            if self.target.is_symlink():  # write where the link points (committing would replace the link)
                self.target = self.target.resolve()
            refuse_own_files(self.target)
            self._check(problem_hash, problem_name, force)
        except OSError as exc:
            raise OutputDirectoryError(
                f"{self.target}: --out cannot be read ({exc.strerror or exc}); choose another --out"
            ) from None
        parent = self.target.parent
        try:
            parent.mkdir(parents=True, exist_ok=True)
            self.removed = remove_stale_staging(self.target)
            self.staging = parent / f".{self.target.name}.staging-{self.run_id[:12]}"
            self.staging.mkdir()
            if fcntl is not None:
                self._lock = _try_lock(self.staging)  # held until the run ends: not stale
        except OSError as exc:
            raise OutputDirectoryError(
                f"{self.target}: cannot write the output here ({exc.strerror or exc}); choose a writable --out"
            ) from None

    def _check(self, problem_hash: str, problem_name: str | None, force: bool) -> None:
        target = self.target
        if not target.exists():
            return
        if not target.is_dir():
            raise OutputDirectoryError(f"{target}: --out is a file, not a directory; choose another --out")
        if not os.access(target, os.W_OK) or not os.access(target.parent, os.W_OK):
            raise OutputDirectoryError(f"{target}: --out is not writable; choose a writable --out")
        refuse_reference_report(target, force)
        if not any(target.iterdir()):
            return
        foreign = foreign_files(target, self.kind)
        if foreign:
            shown = ", ".join(foreign[:NAMED]) + (f" and {len(foreign) - NAMED} more" if len(foreign) > NAMED else "")
            raise OutputDirectoryError(
                f"{target}: --out holds {len(foreign)} file(s) qpbench did not write there ({shown}); an output "
                "replaces its folder, so they would be deleted: move them, or choose another --out "
                "(--force does not replace files qpbench did not write)"
            )
        if force:
            return
        manifest = _manifest(target, self.kind)
        if manifest is None:
            raise OutputDirectoryError(
                f"{target}: --out is not empty and is not the output of a qpbench {self.kind}; choose another "
                "--out, empty it, or pass --force to replace it"
            )
        name = manifest.get("problem_name", manifest.get("problem", "?"))
        if isinstance(name, dict):
            name = name.get("name", "?")
        if manifest.get("kind", self.kind) != self.kind or name != problem_name:
            raise OutputDirectoryError(
                f"{target}: --out holds the {manifest.get('kind', self.kind)} output of another problem "
                f"({name}, hash {str(manifest.get('problem_hash', '?'))[:12]}); its files would be replaced: "
                "choose another --out, or pass --force to replace it"
            )
        if manifest.get("problem_hash") != problem_hash:
            self.replaces = (
                f"{target}: replacing the earlier output of {name} (problem hash "
                f"{str(manifest.get('problem_hash', '?'))[:12]}, now {problem_hash[:12]})"
            )

    def commit(self) -> Path:
        """Move the complete staging directory into place (the old output, if any, goes), with its
        :data:`INVENTORY`; the old output is checked again for files qpbench did not write (one
        added while the run ran stops the commit, the new output left in the staging folder)."""
        inventory = [name for name in _files_under(self.staging) if name != INVENTORY]
        (self.staging / INVENTORY).write_text("".join(f"{name}\n" for name in inventory), encoding="utf-8")
        if self.target.is_dir() and not self.target.is_symlink():
            foreign = foreign_files(self.target, self.kind)
            if foreign:
                raise OutputDirectoryError(
                    f"{self.target}: --out now holds file(s) qpbench did not write there ({', '.join(foreign[:NAMED])}), "
                    "added while the run ran; the output is not replaced: move them and run again"
                )
        old = None
        if self.target.exists():
            old = self.target.parent / f".{self.target.name}.old-{self.run_id[:12]}"
            os.replace(self.target, old)
        os.replace(self.staging, self.target)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        self._unlock()
        return self.target

    def discard(self) -> None:
        """Remove the staging directory (the run wrote nothing to keep)."""
        shutil.rmtree(self.staging, ignore_errors=True)
        self._unlock()

    def _unlock(self) -> None:
        if self._lock is not None:
            with contextlib.suppress(OSError):
                os.close(self._lock)
            self._lock = None


def file_digests(directory: Path, names: list[str]) -> dict[str, str]:
    """SHA-256 of each file of ``names`` present in ``directory``."""
    digests = {}
    for name in names:
        path = directory / name
        if path.is_file():
            digests[name] = _sha256(path)
    return digests


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def check_files(directory: Path, manifest: dict[str, Any], names: list[str]) -> None:
    """Raise :class:`OutputDirectoryError` when a data file of ``names`` in ``directory`` is not
    the one the run recorded in ``manifest["files"]`` (written by another run, or changed
    since). A recorded file that is absent is fine (reference reports keep only their tables)."""
    recorded = manifest.get("files")
    if recorded is None:
        return  # written before run ids existed: nothing to check against
    run = manifest.get("run_id", "?")
    for name in names:
        path = directory / name
        if not path.is_file():
            continue
        if name not in recorded:
            raise OutputDirectoryError(
                f"{path}: this file is not part of run {run} recorded in run.json (left by another run?); remove it "
                "or re-run into an empty --out"
            )
        if _sha256(path) != recorded[name]:
            raise OutputDirectoryError(
                f"{path}: this file differs from the one run {run} wrote (written by another run, or changed "
                "since); re-run to regenerate it"
            )


class Checkpoints:
    """The finished pieces of a run, each saved atomically under a name as a data file (``.npz``,
    read with ``allow_pickle=False``: numbers and text, never code), in a work directory keyed by
    everything that determines the results (``key``): a later run with the same key resumes from
    them.

    The directory sits beside ``--out``, where others may write: nothing in it is trusted. A
    checkpoint is checked against the schema of its piece before any array is read
    (:func:`qpbench.core.datafile.read_npz`) and then by the caller's ``decode`` (that it is the
    piece asked for, of this problem, with the expected step count); one that does not parse or
    does not fit is discarded with a warning and recomputed.
    """

    SUFFIX = ".npz"

    def __init__(self, target: Path, key: dict[str, Any]) -> None:
        digest = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:16]
        self.loaded = 0  # the checkpoints that passed their checks and were used
        target = Path(target).absolute()  # (not moved by a backend's os.chdir)
        self.directory = target.parent / f".{target.name}.partial-{digest}"
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputDirectoryError(
                f"{self.directory}: cannot write the run's checkpoints ({exc.strerror or exc}); choose a writable --out"
            ) from None

    def _path(self, name: str) -> Path:
        return self.directory / (hashlib.sha256(name.encode()).hexdigest()[:20] + self.SUFFIX)

    def load(
        self,
        name: str,
        schema: Schema,
        decode: Callable[[NpzData], T],
        optional: Schema | None = None,
        sizes: dict[str, int] | None = None,
    ) -> T | None:
        """The piece saved under ``name``: its file read against ``schema`` (and ``optional``,
        ``sizes``), then turned into the piece by ``decode``, which raises
        :class:`~qpbench.core.datafile.DataFileError` when it does not fit. None when there is no
        such file, or (with a warning, the file removed) when it does not parse or fit."""
        path = self._path(name)
        if not path.is_file():
            return None
        try:
            data = read_npz(path, {**schema, "checkpoint": ("U", ())}, optional, sizes)
            saved = str(data["checkpoint"][()])
            if saved != name:
                raise DataFileError(f"{path}: holds the checkpoint of {saved!r}, not of {name!r}")
            piece = decode(data)
            self.loaded += 1
            return piece
        except (DataFileError, TypeError, KeyError, IndexError) as exc:  # (decode's checks miss none, to be sure)
            warnings.warn(f"discarding the checkpoint of {name} ({exc}); it is computed again", stacklevel=2)
            path.unlink(missing_ok=True)
            return None

    def save(self, name: str, arrays: dict[str, np.ndarray]) -> None:
        """Save the piece ``name`` given as ``arrays`` (numbers, booleans or text; no objects).
        A checkpoint only lets an interrupted run resume: one that cannot be written (a full disk,
        a folder made read-only) is a warning, and the run goes on with the piece in memory."""

        def writer(tmp: Path) -> None:
            with open(tmp, "wb") as handle:
                np.savez(handle, checkpoint=np.array(name), **arrays)

        try:
            write_with(self._path(name), writer)
        except OSError as exc:
            warnings.warn(
                f"cannot save the checkpoint of {name} in {self.directory} ({exc.strerror or exc}); the run goes "
                "on, but an interrupted run would compute it again",
                stacklevel=2,
            )

    def count(self) -> int:
        return len(list(self.directory.glob("*" + self.SUFFIX)))

    def clear(self) -> None:
        shutil.rmtree(self.directory, ignore_errors=True)
