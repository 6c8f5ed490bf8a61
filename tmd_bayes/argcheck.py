"""Argument checks of the Python API: a wrong type is a ``TypeError`` naming the argument, a bad value a
``ValueError`` naming it, never ``AttributeError: 'str' object has no attribute ...`` from deep inside.

Bad values raise :class:`~tmd_bayes.errors.ArgumentError` (a ``ValueError`` and a ``UserError``, so the CLI
shows it as one line with exit status 2 should a command ever pass one on). A leaf module (beside
:mod:`tmd_bayes.errors`): every layer may use it, and the CLI passes through the same
checks because it calls the same functions.
"""

from __future__ import annotations

import math
import os
from numbers import Integral, Real

from tmd_bayes.errors import ArgumentError

__all__ = ["need_int", "need_number", "need_model", "need_path", "need_seed", "need_processes", "need_prior", "describe"]


def describe(value, width: int = 60) -> str:
    """``str 'models/x.toml'``: the type's name and a short repr, for messages."""
    r = repr(value)
    if len(r) > width:
        r = r[: width - 3] + "..."
    return f"{type(value).__name__} {r}"


def need_int(name: str, value, minimum: int | None = None, maximum: int | None = None) -> int:
    """``value`` as an int: TypeError unless it is an integer (an integral float such as ``3.0`` is taken; a bool
    or ``1.5`` is not); ValueError outside [minimum, maximum]."""
    if isinstance(value, bool) or not isinstance(value, (Integral, Real)):
        raise TypeError(f"{name} must be an integer, got {describe(value)}")
    if not isinstance(value, Integral):
        v = float(value)
        if not (math.isfinite(v) and v.is_integer()):
            raise TypeError(f"{name} must be an integer, got {describe(value)}")
        value = int(v)
    value = int(value)
    if minimum is not None and value < minimum:
        raise ArgumentError(f"{name} = {value}: must be >= {minimum}")
    if maximum is not None and value > maximum:
        raise ArgumentError(f"{name} = {value}: must be <= {maximum}")
    return value


def need_number(name: str, value, lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
                hi_open: bool = False) -> float:
    """``value`` as a finite float (TypeError for a non-number, ValueError for NaN/inf or outside the range)."""
    if isinstance(value, bool) or not isinstance(value, Real):
        raise TypeError(f"{name} must be a number, got {describe(value)}")
    v = float(value)
    if not math.isfinite(v):
        raise ArgumentError(f"{name} = {value!r}: must be finite")
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise ArgumentError(f"{name} = {value!r}: must be {'>' if lo_open else '>='} {lo:g}")
    if hi is not None and (v > hi or (hi_open and v == hi)):
        raise ArgumentError(f"{name} = {value!r}: must be {'<' if hi_open else '<='} {hi:g}")
    return v


def need_seed(name: str, value) -> int:
    """A seed: an integer in 0 .. 2^63-1 (numpy's SeedSequence refuses negatives, the run file stores a signed
    64-bit integer; 1.5 is not a seed)."""
    return need_int(name, value, minimum=0, maximum=2 ** 63 - 1)


def need_processes(name: str, value) -> int | None:
    """None (the default) or a number of worker processes >= 1."""
    if value is None:
        return None
    return need_int(name, value, minimum=1)


def need_path(name: str, value) -> str | os.PathLike:
    """A path: ``str`` or ``os.PathLike`` (TypeError otherwise, e.g. for an InferenceData passed as the path)."""
    if isinstance(value, (str, os.PathLike)) and str(os.fspath(value)).strip():
        return value
    if isinstance(value, (str, os.PathLike)):
        raise ArgumentError(f"{name} must not be empty")
    raise TypeError(f"{name} must be a path (str or os.PathLike), got {describe(value)}")


def need_model(name: str, value):
    """A :class:`tmd_bayes.config.ModelConfig` (checked by its attributes, so lower layers need not import it);
    a path gets the hint to load it first."""
    if all(hasattr(value, a) for a in ("building", "sampler", "priors", "record")):
        return value
    hint = " (load it first: tb.load_model(path))" if isinstance(value, (str, os.PathLike)) else ""
    raise TypeError(f"{name} must be a tmd_bayes.ModelConfig{hint}, got {describe(value)}")


def need_prior(name: str, prior, names) -> object:
    """A :class:`~tmd_bayes.inference.priors.JointPrior` over exactly ``names`` (the likelihood's parameters):
    TypeError for something else, ArgumentError naming the missing or extra parameter."""
    if not (hasattr(prior, "logpdf") and hasattr(prior, "names")):
        raise TypeError(f"{name} must be a tmd_bayes.JointPrior, got {describe(prior)}")
    have, want = tuple(prior.names), tuple(names)
    if have != want:
        missing = [n for n in want if n not in have]
        extra = [n for n in have if n not in want]
        what = (f"has no prior for {', '.join(missing)}" if missing else f"has a prior for {', '.join(extra)}, which "
                f"is not a parameter" if extra else f"orders its parameters {have}")
        raise ArgumentError(f"{name}: the JointPrior {what}; the likelihood's parameters are {', '.join(want)}")
    return prior
