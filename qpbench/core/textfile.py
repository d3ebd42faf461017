"""Text files read as UTF-8, with an error that names the file and the first byte that is not.

Every input qpbench reads as text (problem, solver, sweep and study files, URDFs, manifests) is
UTF-8 (TOML requires it): a file in another encoding is refused with the file, the offset of the
first undecodable byte and what to do, never a ``UnicodeDecodeError`` traceback.
"""

from __future__ import annotations

import os
from pathlib import Path


class NotUTF8Error(ValueError):
    """A text input that is not UTF-8: ``str()`` is ``"<source>: <reason>"``."""

    def __init__(self, source: str, exc: UnicodeDecodeError) -> None:
        self.source = source
        byte = exc.object[exc.start : exc.start + 1].hex()
        self.reason = f"is not UTF-8 text (byte 0x{byte} at offset {exc.start}); save it as UTF-8"
        super().__init__(f"{source}: {self.reason}")


def read_utf8(path: str | os.PathLike) -> str:
    """The text of the file ``path`` decoded as UTF-8; :class:`NotUTF8Error` naming the path when
    it is not UTF-8."""
    data = Path(path).read_bytes()
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise NotUTF8Error(str(path), exc) from None
