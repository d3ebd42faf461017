"""Where qpbench keeps what it caches: the user's cache folder, never the installation.

- :func:`cache_root`: ``$QPBENCH_CACHE`` when set, else the platform's cache folder plus
  ``qpbench`` (``$XDG_CACHE_HOME/qpbench`` or ``~/.cache/qpbench`` on Linux and other Unixes,
  ``~/Library/Caches/qpbench`` on macOS, ``%LOCALAPPDATA%\\qpbench`` on Windows);
- the open loop's reference sequences go to ``cache_root()/sequences``
  (:func:`qpbench.engine.replay.default_cache_dir`);
- numba's compiled kernels go to :func:`numba_cache_dir`, ``cache_root()/numba``:
  :func:`configure_numba_cache` sets ``NUMBA_CACHE_DIR`` to it before numba is first imported
  (``qpbench/__init__.py`` calls it first), so that numba never writes beside the sources, in
  ``site-packages`` or in a checkout. A ``NUMBA_CACHE_DIR`` the user set is kept.

This module imports nothing but the standard library: it runs on every ``import qpbench``.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

#: The environment variable of qpbench's cache folder.
CACHE_VARIABLE = "QPBENCH_CACHE"
#: numba's own variable for the folder of its cache (read once, when numba is imported).
NUMBA_VARIABLE = "NUMBA_CACHE_DIR"


def platform_cache_home() -> Path:
    """The platform's folder for per-user caches: ``%LOCALAPPDATA%`` on Windows,
    ``~/Library/Caches`` on macOS, else ``$XDG_CACHE_HOME`` when it is an absolute path (the
    XDG base-directory rule) or ``~/.cache``."""
    if sys.platform == "win32":
        local = os.environ.get("LOCALAPPDATA")
        return Path(local) if local else Path.home() / "AppData" / "Local"
    if sys.platform == "darwin":
        return Path.home() / "Library" / "Caches"
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    return Path(xdg) if xdg and os.path.isabs(xdg) else Path.home() / ".cache"


def cache_root() -> Path:
    """qpbench's cache folder: ``$QPBENCH_CACHE`` when set (and not empty), else
    :func:`platform_cache_home` ``/ "qpbench"``."""
    chosen = os.environ.get(CACHE_VARIABLE, "")
    return Path(chosen).expanduser() if chosen else platform_cache_home() / "qpbench"


def numba_cache_dir() -> Path:
    """The folder of numba's compiled kernels: :func:`cache_root` ``/ "numba"``."""
    return cache_root() / "numba"


def configure_numba_cache() -> str:
    """Point numba's cache at :func:`numba_cache_dir` unless the user chose a folder
    (``NUMBA_CACHE_DIR`` set and not empty), and return the folder numba will use.

    numba reads ``NUMBA_CACHE_DIR`` when it is imported, so this sets the variable (inherited by
    qpbench's worker processes too). When numba was already imported without it (by the
    program that imports qpbench), its configuration is set as well, so that qpbench's kernels,
    which are compiled after this, are cached there and not beside their sources."""
    chosen = os.environ.get(NUMBA_VARIABLE, "")
    if chosen:
        return chosen
    folder = str(numba_cache_dir())
    os.environ[NUMBA_VARIABLE] = folder
    numba = sys.modules.get("numba")
    config = getattr(getattr(numba, "core", None), "config", None)
    if config is not None and not getattr(config, "CACHE_DIR", ""):
        config.CACHE_DIR = folder
    return folder
