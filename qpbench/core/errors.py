"""Exceptions raised by qpbench for bad input.

Every message names where the problem is (a file, a field, an arm, a step) and what to do about it.
"""

from __future__ import annotations


class QPBenchError(Exception):
    """Base class of every error qpbench raises on purpose."""


class ProblemFileError(QPBenchError):
    """A problem file (or an override of one) is malformed.

    The message has the form ``"<file>: field '<field>': <what is wrong>"``.
    """

    def __init__(self, source: str, field: str | None, message: str) -> None:
        self.source = source
        self.field = field
        where = f"{source}: field '{field}'" if field else f"{source}"
        super().__init__(f"{where}: {message}")


class TopologyError(QPBenchError):
    """The communication graph leaves some arms unable to hear the command centre."""


class UnreachableTargetError(QPBenchError):
    """Inverse kinematics could not put an arm's end effector on its target."""

    def __init__(self, arm: int, miss: float, target, message: str = "") -> None:
        self.arm = arm
        self.miss = miss
        self.target = target
        text = (
            f"arm {arm}: the initial target {list(map(float, target))} is unreachable; inverse "
            f"kinematics misses it by {miss:.4g} m"
        )
        super().__init__(text + (f" ({message})" if message else ""))


class UnknownBackendError(QPBenchError):
    """A solver name that no installed backend provides."""


class RobotDescriptionError(QPBenchError):
    """A robot description (DH table or URDF) is malformed or missing."""


class BackendSettingError(QPBenchError, TypeError):
    """A backend setting of the wrong type (``warm_start = "no"``): names the backend, the
    setting, the value and the type expected."""


class BackendSettingValueError(BackendSettingError, ValueError):
    """A backend setting of the right type but a value it cannot take (a NaN, an infinity where
    the default is finite, a tolerance that is not positive): names the backend, the setting, the
    value and why."""


class RecordFileError(QPBenchError, ValueError):
    """A file qpbench wrote earlier (a run directory's tables, an export's QP files) is missing,
    truncated or not what it should be: the message names the file and what to do."""


class BackendCreationError(QPBenchError, ValueError):
    """A backend's constructor failed (a bad setting, or a plugin's own error): named, not a
    traceback. A ``ValueError`` too, as the built-in backends' own checks of a setting are."""
