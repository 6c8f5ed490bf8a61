"""The convergence gate: a number enters a conclusion only when the chains it comes from have converged and no
prior bound decides it.

Every report, study, robust design and command summary of the package asks this module, and only this module,
whether a run's numbers are earned:

* **converged**: for every parameter the number depends on, rank-normalised R-hat <= :data:`RHAT_MAX` (1.01) and
  bulk effective sample size >= :data:`ESS_MIN` (400), the thresholds of Vehtari, Gelman, Simpson, Carpenter
  and Bürkner (2021), "Rank-normalization, folding, and localization: an improved R-hat", Bayesian Analysis
  16(2) (R-hat below 1.01; at least 100 effective draws per chain for four chains);
* **not decided by a prior bound**: the draws reach a finite bound of a parameter's prior (the bound lies within
  one bin of the sampled range's end, ``bins`` bins over that range as the mode-bin pick's) and the bin at the
  bound holds at least :data:`PILE_RATIO` of the most-visited bin's draws: the posterior density is cut off by the
  bound instead of falling to zero before it, so the design is where the prior stops it, not what the record
  asks: "the prior's bound decides".

When a run fails, :class:`Gate` says so in one sentence meant for the top of a page (:meth:`Gate.headline`) and
says exactly what to run (:meth:`Gate.advice`): ``--iterations N`` (``--draws N`` for PyMC) with ``N`` computed from
the ESS shortfall, and ``--adapt`` only when the Metropolis-Hastings proposal was not adapted.

The module imports nothing of :mod:`tmd_bayes.report` or :mod:`tmd_bayes.workflows`: they import it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from tmd_bayes.inference.params import PARAM_NAMES

__all__ = ["RHAT_MAX", "ESS_MIN", "SAFETY", "BoundPile", "Gate", "check", "check_run", "bound_piles",
           "iterations_needed", "gate_from_dict", "NOT_CONVERGED", "BOUND_DECIDES", "PILE_RATIO"]

#: R-hat above this: the chains have not converged (Vehtari et al. 2021)
RHAT_MAX = 1.01
#: bulk ESS below this: too few effective draws (Vehtari et al. 2021: 100 per chain for 4 chains)
ESS_MIN = 400
#: the advised run length has this margin over the plain ESS ratio (ESS grows about linearly with draws, but
#: the estimate of a short run is itself noisy)
SAFETY = 1.25
#: the bin at a bound holding at least this share of the most-visited bin's draws is a pile-up at the bound
PILE_RATIO = 0.5
#: the word a study case's status carries when its chains fail the gate
NOT_CONVERGED = "not converged"
#: the words of a bound-decided parameter
BOUND_DECIDES = "the prior's bound decides"


def _nice_ceil(x: float) -> int:
    """``x`` rounded up to two significant digits (48,213 -> 49,000)."""
    if not math.isfinite(x) or x <= 0:
        return 0
    k = max(0, int(math.floor(math.log10(x))) - 1)
    q = 10 ** k
    return int(math.ceil(x / q) * q)


def iterations_needed(iterations: int, ess_min: float, rhat_failed: bool, *, target: float = ESS_MIN,
                      safety: float = SAFETY) -> int:
    """Iterations per chain for the smallest bulk ESS to reach ``target``.

    The kept draws are a fixed fraction of the iterations (burn-in is a fraction, thinning a factor), and the
    bulk ESS grows about linearly with the kept draws of a chain that mixes, so the run needs
    ``iterations * target / ess_min`` iterations, times ``safety``. Chains whose ESS is large enough but whose
    R-hat fails get at least twice as many. Rounded up to two significant digits.

    Parameters
    ----------
    iterations : int
        This run's iterations (or PyMC draws) per chain.
    ess_min : float
        Its smallest bulk ESS over the gated parameters (nan: unknown, treated as 0 -> ten times as many).
    rhat_failed : bool
        Some gated R-hat is above :data:`RHAT_MAX`.
    """
    factor = 10.0 if not math.isfinite(ess_min) or ess_min <= 0 else safety * target / ess_min
    if rhat_failed:
        factor = max(factor, 2.0)
    if factor <= 1.0:
        return int(iterations)
    return max(_nice_ceil(iterations * factor), int(iterations) + 1)


@dataclass(frozen=True)
class BoundPile:
    """A parameter whose posterior piles up against a finite bound of its prior.

    Attributes
    ----------
    param : str
    side : {"upper", "lower"}
    bound : float
        The prior's bound (paper units).
    mode : float
        Centre of the most-visited marginal bin.
    width : float
        The bin width.
    fraction : float
        Share of the draws within one bin width of the bound.
    """

    param: str
    side: str
    bound: float
    mode: float
    width: float
    fraction: float

    def sentence(self) -> str:
        return (f"{self.param}: {BOUND_DECIDES} - the posterior piles up at the prior's {self.side} bound "
                f"{self.bound:.4g} (most-visited marginal bin at {self.mode:.4g}, {100 * self.fraction:.0f} % of the draws "
                f"within one bin of it), so the design's {self.param} is where the prior stops it, not what the "
                f"record asks; widen the prior or treat the bound as the design limit it is")


def bound_piles(draws, supports, *, names=PARAM_NAMES, bins: int = 20) -> tuple[BoundPile, ...]:
    """The parameters whose marginal posterior piles up at a finite prior bound (see the module docstring).

    Parameters
    ----------
    draws : array (n, d)
        Pooled posterior draws in the order of ``names``.
    supports : mapping name -> (lo, hi) or array (d, 2)
        The priors' supports (``JointPrior.support``); infinite ends are never "piled at".
    bins : int
        Bins over each parameter's sampled range (the mode-bin pick's).
    """
    x = np.asarray(draws, dtype=float)
    if x.ndim != 2 or x.shape[0] == 0:
        return ()
    sup = supports if isinstance(supports, dict) else {n: tuple(s) for n, s in zip(names, np.asarray(supports))}
    out = []
    for j, name in enumerate(names):
        if name not in sup:
            continue
        col = x[:, j][np.isfinite(x[:, j])]
        if col.size < 2 or col.min() == col.max():
            continue
        counts, edges = np.histogram(col, bins=bins)
        w = edges[1] - edges[0]
        i = int(np.argmax(counts))
        lo, hi = (float(v) for v in sup[name])
        for side, b, dist, edge in (("upper", hi, hi - edges[-1], counts[-1]), ("lower", lo, edges[0] - lo, counts[0])):
            if math.isfinite(b) and dist <= w and edge >= PILE_RATIO * counts[i]:
                near = np.abs(col - b) <= w
                out.append(BoundPile(name, side, b, float(0.5 * (edges[i] + edges[i + 1])), float(w),
                                     float(near.mean())))
                break
    return tuple(out)


@dataclass(frozen=True)
class Gate:
    """Whether a run's numbers are earned, and what to run when they are not.

    Attributes
    ----------
    params : tuple of str
        The parameters the gated numbers depend on.
    rhat, ess_bulk : dict name -> float
    failing : tuple of str
        Parameters with R-hat > :data:`RHAT_MAX`, bulk ESS < :data:`ESS_MIN`, or either not computable.
    bounds : tuple of BoundPile
    sampler : str
        ``mh``, ``nuts``, ... (the option the advice names depends on it).
    iterations : int or None
        This run's iterations per chain (MH) or draws per chain (PyMC).
    adapt : bool or None
        Whether the MH proposal was adapted (None: not an MH run or unknown).
    divergences : int
        NUTS divergent transitions (the advice then names ``--target-accept``).
    target_accept : float or None
        The NUTS target acceptance of the run.
    """

    params: tuple
    rhat: dict
    ess_bulk: dict
    failing: tuple
    bounds: tuple = ()
    sampler: str = "mh"
    iterations: int | None = None
    adapt: bool | None = None
    divergences: int = 0
    target_accept: float | None = None
    extra: dict = field(default_factory=dict)

    # ---------------------------------------------------------------- verdicts
    @property
    def converged(self) -> bool:
        """Every gated parameter has R-hat <= 1.01 and bulk ESS >= 400."""
        return not self.failing

    @property
    def bound_decided(self) -> bool:
        return bool(self.bounds)

    @property
    def earned(self) -> bool:
        """Converged and not decided by a prior bound: the numbers may be stated as findings."""
        return self.converged and not self.bounds

    @property
    def status(self) -> str:
        """``ok`` or :data:`NOT_CONVERGED` (a study case's status)."""
        return "ok" if self.converged else NOT_CONVERGED

    @property
    def max_rhat(self) -> float:
        v = [r for r in self.rhat.values() if math.isfinite(r)]
        return max(v) if len(v) == len(self.rhat) and v else math.nan

    @property
    def min_ess(self) -> float:
        v = [e for e in self.ess_bulk.values() if math.isfinite(e)]
        return min(v) if len(v) == len(self.ess_bulk) and v else math.nan

    @property
    def iterations_advised(self) -> int | None:
        """Iterations (draws) per chain that should bring the smallest bulk ESS to 400 (None if converged)."""
        if self.converged or not self.iterations:
            return None
        rh = any(not math.isfinite(self.rhat[p]) or self.rhat[p] > RHAT_MAX for p in self.failing)
        return iterations_needed(int(self.iterations), self.min_ess, rh)

    # ---------------------------------------------------------------- words
    def problems(self) -> list[str]:
        """One phrase per failing parameter: ``k_d R-hat 2.66 > 1.01, bulk ESS 2 < 400``."""
        out = []
        for p in self.failing:
            r, e = self.rhat.get(p, math.nan), self.ess_bulk.get(p, math.nan)
            bits = []
            if not math.isfinite(r):
                bits.append("R-hat not computable (one chain)")
            elif r > RHAT_MAX:
                bits.append(f"R-hat {r:.3f} > {RHAT_MAX}")
            if not math.isfinite(e):
                bits.append("bulk ESS not computable")
            elif e < ESS_MIN:
                bits.append(f"bulk ESS {e:.0f} < {ESS_MIN}")
            out.append(f"{p} " + ", ".join(bits))
        return out

    def options(self) -> list[str]:
        """The command-line options that should fix the run, e.g. ``["--iterations 49000", "--adapt"]``."""
        out = []
        n = self.iterations_advised
        if n:
            out.append(f"{'--iterations' if self.sampler.startswith('mh') else '--draws'} {n}")
        if not self.converged and self.sampler == "mh" and self.adapt is False:
            out.append("--adapt")
        if self.divergences and self.sampler in ("nuts", "nutpie"):
            ta = self.target_accept or 0.8
            out.append(f"--target-accept {min(0.99, round(ta + (1 - ta) / 2, 3)):g}")
        return out

    def advice(self, command: str = "tmd-bayes sample MODEL.toml", *, options: list[str] | None = None) -> str:
        """What to run, in one sentence (empty when the run is converged and has no divergences).

        ``command``: the command the user ran, without the options the advice adds; ``options`` replaces
        :meth:`options` (e.g. a study's ``"sampler.iterations" = N`` key).
        """
        opts = self.options() if options is None else list(options)
        if not opts:
            return ""
        run = f"`{command} {' '.join(opts)}`".replace("  ", " ")
        if self.sampler == "mh" and self.converged is False and command.startswith("tmd-bayes sample"):
            run += " (or let it run until the gate passes: add --until-converged)"
        return f"Run {run}."

    def headline(self, what: str = "the numbers below") -> str:
        """The sentence for the top of a page: what is wrong and that nothing below is a conclusion."""
        parts = []
        if not self.converged:
            parts.append(f"NOT CONVERGED: the chains fail the convergence gate (R-hat <= {RHAT_MAX} and bulk ESS "
                         f">= {ESS_MIN} for every parameter; Vehtari et al. 2021): " + "; ".join(self.problems())
                         + f". {what[0].upper() + what[1:]} describe the draws, not the posterior, and are not "
                         "conclusions.")
        if self.bounds:
            parts.append("THE PRIOR'S BOUND DECIDES: " + "; ".join(b.sentence() for b in self.bounds) + ".")
        return " ".join(parts)

    def verdict(self) -> str:
        """A short verdict for a table cell: ``converged``, ``not converged``, ``... ; k_d at the prior's bound``."""
        v = "converged" if self.converged else NOT_CONVERGED
        if self.bounds:
            v += "; " + ", ".join(f"{b.param} at the prior's {b.side} bound" for b in self.bounds)
        return v

    def to_dict(self) -> dict:
        """Plain JSON-able values (a study case's summary holds them)."""
        return {"params": list(self.params), "rhat": dict(self.rhat), "ess_bulk": dict(self.ess_bulk),
                "failing": list(self.failing), "sampler": self.sampler, "iterations": self.iterations,
                "adapt": self.adapt, "divergences": int(self.divergences), "target_accept": self.target_accept,
                "bounds": [dict(param=b.param, side=b.side, bound=b.bound, mode=b.mode, width=b.width,
                                fraction=b.fraction) for b in self.bounds]}


def gate_from_dict(d: dict) -> Gate:
    """The inverse of :meth:`Gate.to_dict`."""
    return Gate(tuple(d["params"]), {k: float(v) for k, v in d["rhat"].items()},
                {k: float(v) for k, v in d["ess_bulk"].items()}, tuple(d["failing"]),
                tuple(BoundPile(**b) for b in d.get("bounds", [])), str(d.get("sampler", "mh")),
                d.get("iterations"), d.get("adapt"), int(d.get("divergences", 0)), d.get("target_accept"))


def _num(v) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return math.nan
    return x


def check(summary, *, params=PARAM_NAMES, draws=None, supports=None, bins: int = 20, sampler: str = "mh",
          iterations: int | None = None, adapt: bool | None = None, divergences: int = 0,
          target_accept: float | None = None, draw_names=PARAM_NAMES) -> Gate:
    """The gate of a run from its ArviZ summary (and its draws and prior supports for the bound check).

    Parameters
    ----------
    summary : pandas.DataFrame or mapping name -> {"r_hat": .., "ess_bulk": ..}
        ``arviz.summary`` of the run.
    params : sequence of str
        The parameters the gated numbers depend on (default all three).
    draws : array (n, 3), optional
        Pooled draws in :data:`PARAM_NAMES` order; with ``supports``, the bound check runs.
    supports : mapping or (3, 2) array, optional
        The priors' (lo, hi) per parameter.
    bins : int
        Marginal bins of the bound check.
    sampler, iterations, adapt, divergences, target_accept
        What the run was (for the advice).
    draw_names : sequence of str
        The parameters of the columns of ``draws`` (default :data:`PARAM_NAMES`; e.g. a K-damper run's).
    """
    rhat, ess, failing = {}, {}, []
    for p in params:
        row = summary.loc[p] if hasattr(summary, "loc") else summary[p]
        r, e = _num(row["r_hat"]), _num(row["ess_bulk"])
        rhat[p], ess[p] = r, e
        if not (math.isfinite(r) and r <= RHAT_MAX and math.isfinite(e) and e >= ESS_MIN):
            failing.append(p)
    bounds = ()
    if draws is not None and supports is not None:
        bounds = tuple(b for b in bound_piles(draws, supports, names=tuple(draw_names), bins=bins)
                       if b.param in params)
    return Gate(tuple(params), rhat, ess, tuple(failing), bounds, str(sampler),
                None if iterations is None else int(iterations), adapt, int(divergences or 0), target_accept)


def check_run(idata, *, params=PARAM_NAMES, prior=None, bins: int | None = None, summary=None,
              draw_names=None, supports=None) -> Gate:
    """The gate of a run in the run-file layout (MH or PyMC); the sampler settings come from its attrs.

    Parameters
    ----------
    idata : InferenceData
    params : sequence of str
    prior : JointPrior, optional
        For the bound check (default: from the run's stored model text, when it has one).
    bins : int, optional
        Default: the model's ``[sampler] bins`` (20).
    summary : DataFrame, optional
        The run's ``arviz.summary`` if the caller has it.
    draw_names, supports : optional
        A run whose parameters are not m_d, k_d, c_d (several dampers): the names of its continuous
        parameters (their draws go to the bound check) and their prior supports {name: (lo, hi)}; ``prior``
        is then not used.
    """
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import arviz as az

        if summary is None:
            summary = az.summary(idata, var_names=list(params), kind="all", round_to="none")
    attrs = dict(idata.posterior.attrs)
    attrs.update(getattr(idata, "attrs", {}) or {})
    sampler = str(attrs.get("sampler", "mh"))
    if draw_names is not None:
        prior = None
    elif prior is None and attrs.get("model_toml"):
        try:
            import tomllib

            from tmd_bayes.inference.priors import JointPrior

            raw = tomllib.loads(str(attrs["model_toml"])).get("priors")
            prior = JointPrior.from_config(raw)
            if bins is None:
                bins = int(tomllib.loads(str(attrs["model_toml"])).get("sampler", {}).get("bins", 20))
        except Exception:  # noqa: BLE001 - no bound check rather than a wrong one
            prior = None
    names = PARAM_NAMES if draw_names is None else tuple(draw_names)
    draws = np.column_stack([np.asarray(idata.posterior[n].values, float).reshape(-1) for n in names])
    if prior is not None:
        supports = prior.support
    div = 0
    if "sample_stats" in idata.groups() and "diverging" in idata.sample_stats:
        div = int(np.asarray(idata.sample_stats["diverging"].values, bool).sum())
    if sampler.startswith("mh"):  # mh, or mh-placement (floors sampled; no --adapt there)
        iters, adapt = attrs.get("iterations"), bool(int(attrs.get("adapt", 0))) if sampler == "mh" else None
    else:
        iters, adapt = attrs.get("draws", idata.posterior.sizes.get("draw")), None
    ta = attrs.get("target_accept")
    return check(summary, params=params, draws=draws, supports=supports,
                 bins=20 if bins is None else int(bins), sampler=sampler,
                 iterations=None if iters is None else int(iters), adapt=adapt, divergences=div,
                 target_accept=None if ta is None else float(ta), draw_names=names)
