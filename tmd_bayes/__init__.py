"""tmd-bayes: a shear building with a tuned mass damper under a real earthquake record,
simulated with RK4, and the damper designed by Bayesian sampling."""

from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("tmd-bayes")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.1.0"

__all__ = ["__version__"]
