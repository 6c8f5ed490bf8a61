"""The installed package's version (a leaf module, so any layer may import it)."""

from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("tmd-bayes")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.1.0"
