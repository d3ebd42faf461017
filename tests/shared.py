"""Expensive deterministic test data computed once per test session, not once per xdist worker.

A module fixture that rolls out a whole problem (pentagram-torque's 20 s run: about 11 s) is
otherwise computed by each of the two workers that run its module's tests. A function registered
here with :func:`computation` under the name of the fixture that uses it is computed by the first
process that asks, under an exclusive lock (``fcntl.flock``) on a file in the directory every
worker of the session shares (the parent of each worker's ``basetemp``, as pytest-xdist documents
for session data shared between workers), and pickled there; the other workers wait for the lock
and load the pickle. Without xdist the function is simply called. A pickle runs code when it is
loaded: one is loaded only from a directory and a file that are this user's and writable by no
one else (the session's own, :func:`_private`); otherwise the result is computed here.

The modules that use the registered results run on one worker (their ``xdist_group``, the
bounded family's in ``tests/conftest.py``), the one that compiles the bounded kernels their runs
call: a result is computed there when its first test asks for it (a worker that computed it
before that test, while the other worker compiled the same kernels for its own first tests, made
the other worker compile them a second time, 17 s from an empty cache). The lock still keeps a
result computed once when a selection spreads its tests over the workers.

Cache results (records, arrays, snapshots), not objects holding pinocchio data.
"""

from __future__ import annotations

import fcntl
import os
import pickle
from collections.abc import Callable
from pathlib import Path
from typing import Any

#: fixture name -> the function computing the result it is built from
COMPUTATIONS: dict[str, Callable[[], Any]] = {}


def computation(fixture: str) -> Callable[[Callable[[], Any]], Callable[[], Any]]:
    """Register ``function`` as the shared computation behind the fixture named ``fixture``."""

    def register(function: Callable[[], Any]) -> Callable[[], Any]:
        COMPUTATIONS[fixture] = function
        return function

    return register


class SharedResults:
    """The registered computations' results, in ``root`` (None: computed in this process, not
    shared)."""

    def __init__(self, root: Path | None) -> None:
        self.root = root

    def get(self, fixture: str) -> Any:
        """The result of the computation registered for ``fixture``: loaded when another process
        of the session computed it, else computed (and saved for the others)."""
        if self.root is None:
            return COMPUTATIONS[fixture]()
        return self._compute_or_load(fixture)

    def _compute_or_load(self, fixture: str) -> Any:
        if not _private(self.root):  # a pickle is code: load only what this user's session wrote
            return COMPUTATIONS[fixture]()
        path = self.root / f"{fixture}.pickle"
        with open(self.root / f"{fixture}.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes, or the process dies
            if path.exists():
                if not _private(path):
                    return COMPUTATIONS[fixture]()
                return pickle.loads(path.read_bytes())
            value = COMPUTATIONS[fixture]()
            temporary = path.with_suffix(f".{os.getpid()}.tmp")
            temporary.write_bytes(pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL))
            os.replace(temporary, path)
            return value


def _private(path: Path) -> bool:
    """Whether ``path`` is this user's and writable by no one else (pytest makes its temporary
    root ``/tmp/pytest-of-<user>`` so, mode 0700): only then is a pickle in it one this session
    wrote."""
    try:
        status = path.stat()
    except OSError:
        return False
    return status.st_uid == os.getuid() and not status.st_mode & 0o022


#: A swarm of six arms of two robots (tests/core/test_team_kinematics.py, tests/model/test_scheme.py).
MIXED = [
    "arms.count=6",
    'arms.robot=["ur5", "three-axis", "ur5", "three-axis", "three-axis", "ur5"]',
    'path.kind="circle"',
    "path.centre=[0.1, -0.1, 0.08]",
    "path.radius=0.05",
    "path.omega=0.6",
    "arms.base_rpy=[0, 0, 0]",
    "arms.offset=[0.05, 0.1, 0.0]",
]


#: The swarm with acceleration limits, a soft task and collision rows at a 5 cm margin, 10 steps
#: (tests/hardening/test_work_budget.py, tests/model/test_collision_batch.py; the arm count apart).
SWARM_COLLISION = [
    'limits.apply=["acceleration"]',
    'limits.task="soft"',
    "limits.weight=1000.0",
    "collision.margin=0.05",
    "time.duration=0.01",
]
