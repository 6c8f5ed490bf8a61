"""Prior families for θ = (m_d, k_d, c_d), chosen by name from a registry.

Each family is a small frozen object that validates its parameters once and offers a
normalised log-density (``-inf`` outside its support), its support, sampling from a
:class:`numpy.random.Generator` and the equivalent frozen :mod:`scipy.stats` distribution
(for tests). The names and parameters are the ones written in the model TOML::

    [priors.k_d]
    family = "truncnormal"     # truncnormal | uniform | lognormal | halfnormal | gamma | eq4_literal
    mu = 3.7                   # MN/m
    sd = 1.5                   # MN/m (a standard deviation)

==============  ===============================  ==========================================
family          parameters                       density
==============  ===============================  ==========================================
truncnormal     mu, sd, lower=0.0, upper=inf     N(mu, sd²) restricted to [lower, upper]
uniform         lower, upper                     1/(upper-lower) on [lower, upper]
lognormal       mu, sigma                        log x ~ N(mu, sigma²), x > 0
halfnormal      sigma                            N(0, sigma²) folded onto x >= 0
gamma           alpha, beta                      shape alpha, *rate* beta, x > 0
eq4_literal     mu, sigma                        the paper's Eq. 4 (see :class:`Eq4Literal`)
==============  ===============================  ==========================================

The paper's choice ("gaussian distributions, bounded to be above 0", Table I) is
:func:`paper_priors`. Invalid parameters raise :class:`PriorError`, which names the parameter,
its value and the problem, e.g. ``sd = -1.0: must be > 0``; the model reader prefixes the file
and the section.
"""

from __future__ import annotations

import math
from dataclasses import MISSING, dataclass, fields
from typing import ClassVar, Mapping

import numpy as np
from scipy import special, stats

from tmd_bayes.errors import UserError

__all__ = ["PriorError", "PRIORS", "make_prior", "TruncNormal", "Uniform", "LogNormal", "HalfNormal", "Gamma",
           "Eq4Literal", "JointPrior", "paper_priors", "PAPER_TABLE_I"]

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


class PriorError(UserError):
    """An invalid prior: unknown family, unknown/missing parameter, or a bad value.

    Attributes ``key`` (the parameter, or ``"family"``), ``value`` and ``problem`` let the
    model reader build ``FILE: [priors.NAME] KEY = VALUE: PROBLEM``.
    """

    def __init__(self, key: str, problem: str, value=...):
        self.key, self.problem, self.value = key, problem, value
        head = key if value is ... else f"{key} = {value!r}"
        super().__init__(f"{head}: {problem}")


def _number(key, v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
        raise PriorError(key, f"expected a number, got {v!r}")
    v = float(v)
    if math.isnan(v):
        raise PriorError(key, "must be a number, not NaN", v)
    return v


def _positive(key, v):
    if not v > 0:
        raise PriorError(key, "must be > 0", v)
    if not math.isfinite(v):
        raise PriorError(key, "must be finite", v)


def _finite(key, v):
    if not math.isfinite(v):
        raise PriorError(key, "must be finite", v)


class _Prior:
    """Common interface. Subclasses are frozen dataclasses whose fields are the TOML parameters,
    and implement ``_logpdf_in(x)`` (array, inside the support) and ``to_scipy()``."""

    family: ClassVar[str] = ""

    @property
    def params(self) -> dict:
        """The family's parameters, as written in the TOML (``{"mu": .., "sd": ..}``)."""
        return {f.name: getattr(self, f.name) for f in fields(self) if not f.name.startswith("_")}

    @property
    def support(self) -> tuple[float, float]:
        """(lo, hi): the density is > 0 only for lo <= x <= hi (open ends where it is 0)."""
        raise NotImplementedError

    def logpdf(self, x):
        """Normalised log-density, vectorised over any shape; ``-inf`` outside the support."""
        x = np.asarray(x, dtype=float)
        lo, hi = self.support
        inside = (x >= lo) & (x <= hi) & self._open_ok(x)
        out = np.full(x.shape, -np.inf)
        if np.any(inside):
            out[inside] = self._logpdf_in(x[inside])
        return out if out.ndim else float(out)

    def logpdf1(self, x: float) -> float:
        """The same for one float, without numpy overhead (the sampler's hot path)."""
        lo, hi = self.support
        if not (lo <= x <= hi) or not self._open_ok1(x):
            return -math.inf
        return self._logpdf1_in(x)

    def _open_ok(self, x):
        return np.ones(np.shape(x), dtype=bool)

    def _open_ok1(self, x):
        return True

    def _logpdf1_in(self, x: float) -> float:
        return float(self._logpdf_in(np.array([x]))[0])

    def _logpdf_in(self, x: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def to_scipy(self):
        """The equivalent frozen scipy.stats distribution."""
        raise NotImplementedError

    def sample(self, rng: np.random.Generator, size=None):
        """Independent draws, from ``rng`` only (shape ``size``; a float when size is None)."""
        return self.to_scipy().rvs(size=size, random_state=rng)

    @property
    def mean(self) -> float:
        return float(self.to_scipy().mean())

    def describe(self) -> str:
        """``truncnormal(mu=3.7, sd=1.5, lower=0, upper=inf)``."""
        return f"{self.family}(" + ", ".join(f"{k}={v:g}" for k, v in self.params.items()) + ")"


def _log_mass(a: float, b: float) -> float:
    """log(Φ(b) - Φ(a)) for standardised bounds a < b, accurate in either tail."""
    if a > 0:  # both in the upper tail: use the symmetric form
        a, b = -b, -a
    lb, la = special.log_ndtr(b), special.log_ndtr(a)
    if la == -np.inf:
        return float(lb)
    return float(lb + np.log1p(-np.exp(la - lb)))


@dataclass(frozen=True)
class TruncNormal(_Prior):
    """Normal(mu, sd²) restricted to [lower, upper] and renormalised; ``sd`` is the standard deviation.

    With the default ``lower = 0`` this is the paper's "gaussian bounded to be above 0".
    """

    family: ClassVar[str] = "truncnormal"
    mu: float
    sd: float
    lower: float = 0.0
    upper: float = math.inf

    def __post_init__(self):
        _finite("mu", self.mu)
        _positive("sd", self.sd)
        if self.lower >= self.upper:
            raise PriorError("lower", f"must be < upper = {self.upper!r}", self.lower)
        if self.lower == math.inf or self.upper == -math.inf:
            raise PriorError("lower", "the interval [lower, upper] is empty", self.lower)
        a, b = (self.lower - self.mu) / self.sd, (self.upper - self.mu) / self.sd
        lz = _log_mass(a, b)
        if not math.isfinite(lz):
            raise PriorError("mu", f"no probability mass in [{self.lower:g}, {self.upper:g}] "
                                   f"(more than ~38 sd away)", self.mu)
        object.__setattr__(self, "_logc", -math.log(self.sd) - _LOG_SQRT_2PI - lz)

    @property
    def support(self):
        return (self.lower, self.upper)

    def _logpdf_in(self, x):
        z = (x - self.mu) / self.sd
        return -0.5 * z * z + self._logc

    def _logpdf1_in(self, x):
        z = (x - self.mu) / self.sd
        return -0.5 * z * z + self._logc

    def to_scipy(self):
        return stats.truncnorm((self.lower - self.mu) / self.sd, (self.upper - self.mu) / self.sd,
                               loc=self.mu, scale=self.sd)


@dataclass(frozen=True)
class Uniform(_Prior):
    """Uniform on [lower, upper] (both finite)."""

    family: ClassVar[str] = "uniform"
    lower: float
    upper: float

    def __post_init__(self):
        _finite("lower", self.lower)
        _finite("upper", self.upper)
        if not self.lower < self.upper:
            raise PriorError("lower", f"must be < upper = {self.upper!r}", self.lower)
        object.__setattr__(self, "_logc", -math.log(self.upper - self.lower))

    @property
    def support(self):
        return (self.lower, self.upper)

    def _logpdf_in(self, x):
        return np.full(x.shape, self._logc)

    def _logpdf1_in(self, x):
        return self._logc

    def to_scipy(self):
        return stats.uniform(loc=self.lower, scale=self.upper - self.lower)


@dataclass(frozen=True)
class LogNormal(_Prior):
    """log x ~ Normal(mu, sigma²), x > 0 (``mu`` and ``sigma`` are of log x)."""

    family: ClassVar[str] = "lognormal"
    mu: float
    sigma: float

    def __post_init__(self):
        _finite("mu", self.mu)
        _positive("sigma", self.sigma)
        object.__setattr__(self, "_logc", -math.log(self.sigma) - _LOG_SQRT_2PI)

    @property
    def support(self):
        return (0.0, math.inf)

    def _open_ok(self, x):
        return x > 0

    def _open_ok1(self, x):
        return x > 0

    def _logpdf_in(self, x):
        lx = np.log(x)
        z = (lx - self.mu) / self.sigma
        return -0.5 * z * z - lx + self._logc

    def _logpdf1_in(self, x):
        lx = math.log(x)
        z = (lx - self.mu) / self.sigma
        return -0.5 * z * z - lx + self._logc

    def to_scipy(self):
        return stats.lognorm(s=self.sigma, scale=math.exp(self.mu))


@dataclass(frozen=True)
class HalfNormal(_Prior):
    """Normal(0, sigma²) folded onto x >= 0 (density 2 φ(x/sigma)/sigma)."""

    family: ClassVar[str] = "halfnormal"
    sigma: float

    def __post_init__(self):
        _positive("sigma", self.sigma)
        object.__setattr__(self, "_logc", math.log(2.0) - math.log(self.sigma) - _LOG_SQRT_2PI)

    @property
    def support(self):
        return (0.0, math.inf)

    def _logpdf_in(self, x):
        z = x / self.sigma
        return -0.5 * z * z + self._logc

    def _logpdf1_in(self, x):
        z = x / self.sigma
        return -0.5 * z * z + self._logc

    def to_scipy(self):
        return stats.halfnorm(scale=self.sigma)


@dataclass(frozen=True)
class Gamma(_Prior):
    """Gamma with shape ``alpha`` and **rate** ``beta`` (mean alpha/beta), x > 0.

    x = 0 is treated as outside the support (-inf) for every alpha: it has probability 0 and
    for alpha < 1 the density is infinite there.
    """

    family: ClassVar[str] = "gamma"
    alpha: float
    beta: float

    def __post_init__(self):
        _positive("alpha", self.alpha)
        _positive("beta", self.beta)
        object.__setattr__(self, "_logc", self.alpha * math.log(self.beta) - math.lgamma(self.alpha))

    @property
    def support(self):
        return (0.0, math.inf)

    def _open_ok(self, x):
        return x > 0

    def _open_ok1(self, x):
        return x > 0

    def _logpdf_in(self, x):
        return (self.alpha - 1.0) * np.log(x) - self.beta * x + self._logc

    def _logpdf1_in(self, x):
        return (self.alpha - 1.0) * math.log(x) - self.beta * x + self._logc

    def to_scipy(self):
        return stats.gamma(a=self.alpha, scale=1.0 / self.beta)


@dataclass(frozen=True)
class Eq4Literal(_Prior):
    """The paper's Eq. 4 taken literally: ``(2π σ)^-1/2 exp(-(x - mu)² / (2σ)²)`` for x >= 0.

    The exponent divides by (2σ)² = 4σ², not 2σ², so as a density in x this is a normal with
    standard deviation ``sqrt(2)·σ`` truncated to x >= 0, i.e. ``truncnormal(mu, sqrt(2)·sigma,
    lower=0)``; :meth:`logpdf` is that, properly normalised. The paper's own prefactor
    ``(2πσ)^-1/2`` does not normalise it (it treats σ as a variance in one place and a standard
    deviation in the other); :attr:`paper_log_offset` is the constant by which the paper's
    log-density differs, ``log prior_paper(x) = logpdf(x) + paper_log_offset`` for x >= 0. A
    constant cancels in the Metropolis-Hastings ratio, so sampling is unaffected.
    """

    family: ClassVar[str] = "eq4_literal"
    mu: float
    sigma: float

    def __post_init__(self):
        _finite("mu", self.mu)
        _positive("sigma", self.sigma)
        try:
            tn = TruncNormal(self.mu, math.sqrt(2.0) * self.sigma, 0.0, math.inf)
        except PriorError as e:
            raise PriorError(e.key if e.key != "sd" else "sigma", e.problem, e.value) from None
        object.__setattr__(self, "_tn", tn)

    @property
    def support(self):
        return (0.0, math.inf)

    @property
    def equivalent(self) -> TruncNormal:
        """The same density as a :class:`TruncNormal` (sd = sqrt(2)·sigma, lower = 0)."""
        return self._tn

    @property
    def paper_log_offset(self) -> float:
        """log of the paper's normaliser minus log of the true one (a constant)."""
        return -0.5 * math.log(2.0 * math.pi * self.sigma) - self._tn._logc

    def logpdf_paper(self, x):
        """The paper's Eq. 4 as printed (not normalised), log scale; -inf for x < 0."""
        return self.logpdf(x) + self.paper_log_offset

    def _logpdf_in(self, x):
        return self._tn._logpdf_in(x)

    def _logpdf1_in(self, x):
        return self._tn._logpdf1_in(x)

    def to_scipy(self):
        return self._tn.to_scipy()


#: family name -> class; the TOML ``family`` key picks one
PRIORS: dict[str, type[_Prior]] = {c.family: c for c in (TruncNormal, Uniform, LogNormal, HalfNormal, Gamma,
                                                          Eq4Literal)}


def make_prior(family: str, **params) -> _Prior:
    """Build a prior from its family name and TOML parameters.

    Raises
    ------
    PriorError
        Unknown family, unknown or missing parameter, non-numeric or invalid value.

    Examples
    --------
    >>> make_prior("truncnormal", mu=3.7, sd=1.5).support
    (0.0, inf)
    """
    if not isinstance(family, str) or family not in PRIORS:
        raise PriorError("family", f"unknown prior family (known: {', '.join(PRIORS)})", family)
    cls = PRIORS[family]
    names = [f.name for f in fields(cls) if not f.name.startswith("_")]
    required = [f.name for f in fields(cls) if not f.name.startswith("_") and f.default is MISSING]
    for key in params:
        if key not in names:
            raise PriorError(key, f"unknown parameter for {family} (known: {', '.join(names)})")
    for key in required:
        if key not in params:
            raise PriorError(key, f"missing (required for {family})")
    return cls(**{k: _number(k, v) for k, v in params.items()})


class JointPrior:
    """Independent priors over named parameters (default order :data:`~tmd_bayes.config.PARAM_NAMES`).

    Parameters
    ----------
    priors : mapping name -> prior
        One prior per parameter. If the names are exactly m_d, k_d, c_d they are ordered as
        PARAM_NAMES; otherwise in the mapping's order (e.g. two parameters for a toy model).
    """

    def __init__(self, priors: Mapping[str, _Prior]):
        from tmd_bayes.inference.params import PARAM_NAMES

        if not hasattr(priors, "items") or not hasattr(priors, "keys"):
            raise TypeError(f"priors must be a mapping name -> prior (e.g. {{'m_d': make_prior('uniform', "
                            f"lower=0, upper=0.1), ...}}), got {type(priors).__name__}")
        if not priors:
            raise PriorError("priors", "no parameters")
        for name, p in priors.items():
            if not isinstance(name, str):
                raise TypeError(f"priors: parameter names must be str, got {type(name).__name__} {name!r}")
            if not (callable(getattr(p, "logpdf1", None)) and callable(getattr(p, "logpdf", None))):
                raise TypeError(f"priors[{name!r}] must be a prior (tb.make_prior(family, ...)), got "
                                f"{type(p).__name__} {p!r:.60}")
        tmd = [n for n in priors if n in PARAM_NAMES]
        if tmd and set(priors) != set(PARAM_NAMES):  # the damper's parameters come as a set
            missing = [n for n in PARAM_NAMES if n not in priors]
            extra = [n for n in priors if n not in PARAM_NAMES]
            raise PriorError("priors", f"no prior for {', '.join(missing)}" if missing else
                             f"{', '.join(extra)} beside the damper's {', '.join(PARAM_NAMES)}")
        names = PARAM_NAMES if set(priors) == set(PARAM_NAMES) else tuple(priors)
        self.names: tuple[str, ...] = tuple(names)
        self.priors: dict[str, _Prior] = {n: priors[n] for n in self.names}
        self._list = tuple(self.priors[n] for n in self.names)

    @classmethod
    def from_config(cls, raw: Mapping[str, Mapping] | None) -> "JointPrior":
        """From ``ModelConfig.priors`` (name -> {"family": .., params}); empty/None -> :func:`paper_priors`."""
        if not raw:
            return paper_priors()
        out = {}
        for name, table in raw.items():
            table = dict(table)
            family = table.pop("family", None)
            if family is None:
                raise PriorError("family", "missing (required)")
            out[name] = make_prior(family, **table)
        return cls(out)

    @property
    def ndim(self) -> int:
        return len(self._list)

    @property
    def support(self) -> np.ndarray:
        """(d, 2) array of (lo, hi) per parameter."""
        return np.array([p.support for p in self._list], dtype=float)

    @property
    def mean(self) -> np.ndarray:
        return np.array([p.mean for p in self._list])

    def logpdf(self, theta) -> float:
        """Joint log-density at one point, theta shape (d,); -inf outside the support."""
        total = 0.0
        for p, x in zip(self._list, theta):
            v = p.logpdf1(float(x))
            if v == -math.inf:
                return -math.inf
            total += v
        return total

    def logpdf_batch(self, thetas) -> np.ndarray:
        """Joint log-density of B points, shape (B, d) -> (B,)."""
        t = np.atleast_2d(np.asarray(thetas, dtype=float))
        return sum(p.logpdf(t[:, i]) for i, p in enumerate(self._list))

    def sample(self, rng: np.random.Generator, size: int) -> np.ndarray:
        """``size`` independent draws, shape (size, d); parameter by parameter from ``rng``."""
        return np.column_stack([np.asarray(p.sample(rng, size), dtype=float) for p in self._list])

    def describe(self) -> dict[str, str]:
        return {n: p.describe() for n, p in self.priors.items()}

    def __repr__(self):
        return "JointPrior(" + ", ".join(f"{n}={d}" for n, d in self.describe().items()) + ")"


#: Table I of the paper: (p_prior, p_var) per parameter; p_var is used as the standard deviation
PAPER_TABLE_I = {"m_d": (0.05, 0.03), "k_d": (3.7, 1.5), "c_d": (0.197, 0.10)}


def paper_priors() -> JointPrior:
    """Table I: truncnormal(0.05, 0.03), truncnormal(3.7, 1.5), truncnormal(0.197, 0.10), all on x >= 0."""
    return JointPrior({n: TruncNormal(mu, sd) for n, (mu, sd) in PAPER_TABLE_I.items()})
