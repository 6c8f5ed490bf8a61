"""Simulation-based calibration (Talts et al. 2018) of the hand-written Metropolis-Hastings sampler.

On a cheap version of the problem (a small building, a short record segment), for each of R
replicates:

1. draw θ* from the prior (redrawn while RK4 is unstable at θ*: the model's effective prior is
   the prior restricted to the stable set, exactly what the sampler targets);
2. simulate data: the top-floor displacement of θ* plus Gaussian noise,
   ``y_obs = x_top(θ*) + σ ε``;
3. sample the posterior ``p(θ | y_obs) ∝ p(θ) exp(-Σ (y_obs - x_top(θ))² / (2σ²))`` with
   :func:`tmd_bayes.inference.mh.run_chain`, thinned to L near-independent draws;
4. rank θ* among the L draws per parameter: ``r = #{draws < θ*}`` in 0..L.

If the sampler is correct, each parameter's ranks are uniform on 0..L. The ranks are binned
into B bins and tested with a χ² goodness-of-fit test (:meth:`SBCResult.chi2`). Each replicate
has its own seed from ``SeedSequence(seed).spawn(R)``, so a run is reproducible and does not
depend on the order in which replicates are run.

The data likelihood (:class:`DataLikelihood`) generalises the paper's misfit (whose "data" is
y_obs = 0) and is built on :meth:`Likelihood.top_response`, so it uses the same RK4 as
everything else.

References
----------
S. Talts, M. Betancourt, D. Simpson, A. Vehtari, A. Gelman, "Validating Bayesian inference
algorithms with simulation-based calibration", arXiv:1804.06788 (2018).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import stats

from tmd_bayes.inference.likelihood import STATUS_OK, Likelihood
from tmd_bayes.inference.mh import MHSettings, run_chain

__all__ = ["DataLikelihood", "simulate_data", "SBCSettings", "SBCResult", "run_sbc", "cheap_problem",
           "rank_histogram_figure"]


@dataclass(frozen=True, eq=False)
class DataLikelihood:
    """Gaussian likelihood of observed top-floor displacements.

    ``log L(θ) = -Σ_n (y_obs[n] - x_top[n; θ])² / (2 σ²)`` (constant dropped); with y_obs = 0 it is
    the paper's misfit likelihood.

    Parameters
    ----------
    model : Likelihood
        Supplies the response ``x_top(θ)`` (building, record, damper floor, RK4 substeps) and
        the status codes.
    y_obs : ndarray, shape (N,)
        Observed top-floor displacement, m, at the record's N samples.
    sigma : float
        Noise standard deviation, m.
    """

    model: Likelihood
    y_obs: np.ndarray
    sigma: float

    def __post_init__(self):
        y = np.ascontiguousarray(self.y_obs, dtype=float)
        if y.shape != (self.model.record.n,):
            raise ValueError(f"y_obs has shape {y.shape}, the record has {self.model.record.n} samples")
        if not (np.isfinite(self.sigma) and self.sigma > 0):
            raise ValueError(f"sigma = {self.sigma!r}: must be > 0")
        object.__setattr__(self, "y_obs", y)

    def evaluate(self, theta) -> tuple[float, int]:
        """(log-likelihood, status) at θ (paper units); -inf unless status is OK."""
        y, status = self.model.top_response(theta)
        if status != STATUS_OK:
            return -np.inf, status
        r = self.y_obs - y
        return -float(np.dot(r, r)) / (2.0 * self.sigma ** 2), STATUS_OK

    def __call__(self, theta) -> float:
        return self.evaluate(theta)[0]

    def loglike_batch(self, thetas) -> tuple[np.ndarray, np.ndarray]:
        """(log-likelihood (B,), status (B,) int8) of thetas (B, 3); uses ``top_response_batch`` if the
        likelihood has it."""
        thetas = np.atleast_2d(np.asarray(thetas, dtype=float))
        batch = getattr(self.model, "top_response_batch", None)
        if batch is not None:
            Y, st = batch(thetas)
            st = np.asarray(st, dtype=np.int8)
            r = np.asarray(Y) - self.y_obs
            with np.errstate(invalid="ignore", over="ignore"):
                ll = -np.einsum("bn,bn->b", r, r) / (2.0 * self.sigma ** 2)
            return np.where(st == STATUS_OK, ll, -np.inf), st
        out = np.empty(thetas.shape[0])
        st = np.empty(thetas.shape[0], dtype=np.int8)
        for i, th in enumerate(thetas):
            out[i], st[i] = self.evaluate(th)
        return out, st


def simulate_data(model: Likelihood, theta, sigma: float, rng: np.random.Generator):
    """``x_top(θ) + σ ε`` with ε ~ N(0, I); returns (y_obs (N,) or None, status)."""
    y, status = model.top_response(theta)
    if status != STATUS_OK:
        return None, status
    return y + sigma * rng.standard_normal(y.shape), status


@dataclass(frozen=True)
class SBCSettings:
    """Settings of an SBC run.

    Attributes
    ----------
    replicates : int
        R, the number of (θ*, y_obs) pairs.
    draws : int
        L, posterior draws per replicate (ranks take L + 1 values); L + 1 must be divisible by
        ``bins``.
    thin : int
        Keep every ``thin``-th iteration, so that the L draws are near-independent.
    burn : int
        Burn-in iterations per chain (the proposal adapts during them when ``adapt``).
    sigma : float
        Noise sd of the simulated data, m.
    step : sequence of 3 floats
        Initial random-walk proposal sds (paper units).
    adapt : bool
        Haario adaptation of the proposal covariance during burn-in (frozen afterwards).
    start : {"prior", "truth"}
        Where chains start: an independent prior draw (tests burn-in as well), or θ* itself
        (an exact posterior draw given y_obs, so the chain is stationary from the start).
    bins : int
        B, bins of the rank histogram for the χ² test.
    sigma_fit : float or None
        The σ the sampler's likelihood assumes (default: ``sigma``). Another value makes a
        deliberately miscalibrated posterior: a negative control that the test must reject.
    """

    replicates: int = 100
    draws: int = 19
    thin: int = 50
    burn: int = 2000
    sigma: float = 0.002
    step: tuple = (0.005, 0.3, 0.02)
    adapt: bool = True
    start: str = "prior"
    bins: int = 5
    sigma_fit: float | None = None

    def __post_init__(self):
        if self.replicates < 2 or self.draws < 1 or self.thin < 1 or self.burn < 0:
            raise ValueError("need replicates >= 2, draws >= 1, thin >= 1, burn >= 0")
        if (self.draws + 1) % self.bins:
            raise ValueError(f"draws + 1 = {self.draws + 1} must be divisible by bins = {self.bins}")
        if self.start not in ("prior", "truth"):
            raise ValueError(f"start = {self.start!r}: must be 'prior' or 'truth'")
        if self.adapt and self.burn == 0:
            raise ValueError("adapt needs burn > 0")

    def mh_settings(self) -> MHSettings:
        """The chain settings: ``burn + draws * thin`` iterations, the first ``burn`` discarded."""
        iters = self.burn + self.draws * self.thin
        # burn as a fraction that int(burn * iterations) maps back to exactly self.burn
        frac = (self.burn + 0.5) / iters if self.burn else 0.0
        return MHSettings(iterations=iters, burn=frac, thin=self.thin, step=self.step, adapt=self.adapt)


@dataclass(frozen=True, eq=False)
class SBCResult:
    """Ranks of the true parameters among the posterior draws.

    Attributes
    ----------
    ranks : ndarray of int, shape (R, d)
        Values in 0..L.
    draws : int
        L.
    thetas : ndarray, shape (R, d)
        The true θ* of each replicate (paper units).
    acceptance : ndarray, shape (R,)
        Post-burn-in acceptance rate of each chain.
    names : tuple of str
    settings : SBCSettings
    meta : dict
        seed, counts of prior redraws and of unstable proposals.
    """

    ranks: np.ndarray
    draws: int
    thetas: np.ndarray
    acceptance: np.ndarray
    names: tuple
    settings: SBCSettings
    meta: dict = field(default_factory=dict)

    def histogram(self, bins: int | None = None) -> np.ndarray:
        """Counts of ranks per bin, shape (d, B); bin b holds ranks b (L+1)/B .. (b+1) (L+1)/B - 1."""
        B = self.settings.bins if bins is None else int(bins)
        if (self.draws + 1) % B:
            raise ValueError(f"L + 1 = {self.draws + 1} is not divisible by {B} bins")
        width = (self.draws + 1) // B
        return np.stack([np.bincount(self.ranks[:, j] // width, minlength=B) for j in range(self.ranks.shape[1])])

    def chi2(self, bins: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """χ² goodness of fit of each parameter's rank histogram to the uniform distribution.

        Returns
        -------
        statistic, pvalue : ndarray, shape (d,)
            B - 1 degrees of freedom.
        """
        h = self.histogram(bins)
        res = [stats.chisquare(row) for row in h]
        return np.array([r.statistic for r in res]), np.array([r.pvalue for r in res])

    def passed(self, alpha: float = 0.01, bins: int | None = None) -> bool:
        """Every parameter's p-value >= alpha."""
        return bool(np.all(self.chi2(bins)[1] >= alpha))


def _draw_truth(model: Likelihood, prior, rng, max_tries: int = 1000):
    for tries in range(1, max_tries + 1):
        theta = prior.sample(rng, 1)[0]
        y, status = model.top_response(theta)
        if status == STATUS_OK:
            return theta, y, tries - 1
    raise RuntimeError(f"no prior draw with a stable RK4 response in {max_tries} tries")


def _replicate(model: Likelihood, prior, settings: SBCSettings, ss: np.random.SeedSequence):
    rng = np.random.Generator(np.random.PCG64(ss))
    theta, y, redraws = _draw_truth(model, prior, rng)
    y_obs = y + settings.sigma * rng.standard_normal(y.shape)
    lik = DataLikelihood(model, y_obs, settings.sigma if settings.sigma_fit is None else settings.sigma_fit)
    if settings.start == "truth":
        init = theta
    else:
        init, _, more = _draw_truth(model, prior, rng)
        redraws += more
    res = run_chain(lik.evaluate, prior, init, settings.mh_settings(), rng)
    draws = res.draws[-settings.draws:]
    ranks = np.sum(draws < theta[None, :], axis=0)
    return ranks, theta, res.acceptance_rate_kept, redraws, res.n_unstable


def run_sbc(model: Likelihood, prior, settings: SBCSettings = SBCSettings(), *, seed: int = 0,
            progress=None) -> SBCResult:
    """Run SBC for :func:`tmd_bayes.inference.mh.run_chain` on ``model``'s response with ``prior``.

    Parameters
    ----------
    model : Likelihood
        The forward model (building, record segment, damper floor); its own sigma is not used.
    prior : JointPrior
        Draws θ* and is the sampler's prior.
    settings : SBCSettings
    seed : int
        Replicate r uses ``SeedSequence(seed).spawn(R)[r]`` for θ*, the noise, the chain's start
        and the chain.
    progress : callable(r) or None
        Called after each replicate.

    Returns
    -------
    SBCResult
    """
    R, d = settings.replicates, len(prior.names)
    ranks = np.empty((R, d), dtype=np.int64)
    thetas = np.empty((R, d))
    acc = np.empty(R)
    redraws = unstable = 0
    for r, ss in enumerate(np.random.SeedSequence(seed).spawn(R)):
        ranks[r], thetas[r], acc[r], nr, nu = _replicate(model, prior, settings, ss)
        redraws += nr
        unstable += nu
        if progress is not None:
            progress(r)
    return SBCResult(ranks, settings.draws, thetas, acc, tuple(prior.names), settings,
                     dict(seed=int(seed), prior_redraws=int(redraws), unstable_proposals=int(unstable)))


def cheap_problem(record, *, floors: int = 3, t_end: float = 4.0) -> Likelihood:
    """The SBC problem: the paper's floors (360 t, 650 MN/m, 6.2 MN·s/m), ``floors`` of them, a
    damper on the top floor, the record up to ``t_end`` s."""
    from tmd_bayes.physics.structure import MEGA, TONNE, Building

    b = Building.uniform(floors, 360 * TONNE, 650 * MEGA, 6.2 * MEGA)
    return Likelihood(b, record.segment(t_end))


def rank_histogram_figure(result: SBCResult, bins: int | None = None):
    """One rank histogram per parameter with the uniform expectation and its 99 % band; a Figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = result.histogram(bins)
    _, p = result.chi2(bins)
    R, B = h.sum(axis=1)[0], h.shape[1]
    lo, hi = stats.binom(R, 1 / B).ppf([0.005, 0.995])
    fig, axes = plt.subplots(1, h.shape[0], figsize=(3.2 * h.shape[0], 2.8), constrained_layout=True, sharey=True)
    for ax, row, name, pv in zip(np.atleast_1d(axes), h, result.names, p):
        ax.axhspan(lo, hi, color="0.85", label="99 % band")
        ax.bar(np.arange(B), row, width=0.9, color="C0")
        ax.axhline(R / B, color="0.3", lw=0.8)
        ax.set_title(f"{name}: χ² p = {pv:.3f}", fontsize=9)
        ax.set_xlabel(f"rank bin ({(result.draws + 1) // B} ranks each)")
    np.atleast_1d(axes)[0].set_ylabel("replicates")
    fig.suptitle(f"SBC: {R} replicates, L = {result.draws} draws", fontsize=10)
    return fig
