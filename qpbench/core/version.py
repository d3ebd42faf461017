"""The installed version of qpbench, read from its package metadata."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("qpbench")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0+unknown"
