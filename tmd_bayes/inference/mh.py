"""Hand-written random-walk Metropolis-Hastings (the paper's section III.3, done correctly).

One chain is :func:`run_chain`; several chains in parallel processes, exported as
``arviz.InferenceData``, are :func:`sample_mh`. The sampler imports no physics: it sees a
``loglike(theta) -> (float, status)`` callable (``Likelihood.evaluate``) and a prior with
``logpdf(theta) -> float`` (:class:`~tmd_bayes.inference.priors.JointPrior`).

Algorithm (per iteration)
-------------------------
1. Propose ``theta' , log_q = proposal.propose_noise(theta, z)`` (Gaussian random walk:
   per-parameter steps or a full covariance; ``log_q = 0``).
2. ``log_prior(theta')``; if it is -inf the proposal is *out of support*: rejected, and the
   likelihood is not called.
3. Otherwise ``loglike(theta')``; a non-OK status (RK4 unstable, non-finite response) rejects.
4. Accept when ``log u < [log L(theta') + log p(theta')] - [log L(theta) + log p(theta)] + log_q``.
5. Every iteration is a draw: a rejection repeats the current state. Burn-in (the first
   ``int(burn * iterations)`` iterations) is discarded, then every ``thin``-th draw is kept.

Per kept draw we store ``accepted`` (of the iteration that produced it), ``log_likelihood`` (exported as
sample_stats ``lp_data``, see :mod:`tmd_bayes.inference.runfile`) and
``log_prior`` of the chain's state, and ``status`` of the proposal evaluated at that iteration.

The published listing's behaviour (off by default, for comparison)
------------------------------------------------------------------
``prior_only_acceptance``
    The appendix computes ``p_accept = (p_factor·prior(new)) / (p_factor·prior(old))`` with one
    ``p_factor = exp(-err_new + err_old)`` on both sides, so it cancels and the chain accepts on
    the prior ratio alone: the likelihood never steers it and the "posterior" is the prior.
    A proposal whose likelihood is not finite (unstable RK4) is still rejected, as the listing's
    0/0 = NaN comparison does.
``keep_accepted_only``
    The listing stores a state only when a proposal is accepted (after burn-in). The stored
    chain then has a variable length and is not a Markov chain sample of the target: each
    state's holding time is lost, which biases the histogram towards regions where the chain
    moves quickly and corrupts acceptance rate, ESS and R-hat. Burn-in is still counted in
    iterations here (the listing's counter placement is ambiguous), and ``thin`` keeps every
    thin-th accepted state. Chains of different lengths are truncated to the shortest one when
    exported (:func:`tmd_bayes.inference.runfile.to_inference_data` records the original lengths).

Adaptation (``adapt=True``)
---------------------------
Haario-style: during burn-in only, the running mean/covariance of the chain's states (all
iterations so far, Welford updates) gives, every ``adapt_every`` iterations from
``adapt_start`` on, the proposal covariance ``2.38²/d · (Σ + eps·diag(step²))``; at the end of
burn-in it is frozen, so the kept part is a time-homogeneous Markov chain with the target as its
stationary distribution.

Segments, checkpoints, resumption (for issue 7)
-----------------------------------------------
The chain's complete state is :class:`ChainState` (iteration, θ, its log-likelihood and
log-prior, the bit-generator state, the adaptation state, counters). Noise is drawn from the
generator in blocks of :data:`BLOCK` iterations aligned to absolute iteration numbers, and the
state holds the generator state at the start of the current block, so a chain stopped at any
iteration and resumed with ``run_chain(..., start=partial_result)`` is bit-identical to an
uninterrupted one. ``checkpoint(partial_result)`` is called every ``checkpoint_every``
iterations (returning True stops the chain there); ``stop()`` is polled every
:data:`TICK` iterations; ``stop_after=N`` ends this call at iteration N.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from tmd_bayes.inference.likelihood import (STATUS_NONFINITE, STATUS_OK, STATUS_OUT_OF_SUPPORT, STATUS_STROKE,
                                            STATUS_UNSTABLE)
from tmd_bayes.inference.proposals import GaussianProposal, haario_scale
from tmd_bayes.physics.fast import THREADS_ENV, available_cores

__all__ = ["MHSettings", "ChainState", "ChainResult", "run_chain", "init_state", "sample_mh", "chain_seeds",
           "BLOCK", "TICK"]

#: noise (normals and uniforms) is drawn in blocks of this many iterations
BLOCK = 4096
#: bookkeeping (progress, stop polling, adaptation, checkpoints) happens at multiples of this
TICK = 256
_N_STATUS = 5


@dataclass(frozen=True, eq=False)
class MHSettings:
    """Settings of one Metropolis-Hastings chain.

    Parameters
    ----------
    iterations : int
        Iterations per chain, burn-in included.
    burn : float
        Fraction of the iterations discarded as burn-in, in [0, 1).
    thin : int
        Keep every ``thin``-th draw after burn-in.
    step : sequence of float, shape (d,)
        Proposal standard deviations per parameter (paper units), used when ``cov`` is None.
    cov : ndarray (d, d) or None
        Full proposal covariance instead of ``step``.
    adapt : bool
        Adapt the proposal covariance during burn-in (needs ``burn > 0``).
    prior_only_acceptance, keep_accepted_only : bool
        The published listing's behaviour (see the module docstring).
    adapt_start, adapt_every : int
        First iteration and interval of the covariance updates during burn-in.
    adapt_eps : float
        Regularisation, relative to diag(step²).
    """

    iterations: int = 100_000
    burn: float = 0.1
    thin: int = 1
    step: tuple = (0.005, 0.005, 0.005)
    cov: np.ndarray | None = None
    adapt: bool = False
    prior_only_acceptance: bool = False
    keep_accepted_only: bool = False
    adapt_start: int = 500
    adapt_every: int = 256
    adapt_eps: float = 1e-3

    def __post_init__(self):
        if isinstance(self.iterations, bool) or int(self.iterations) != self.iterations or self.iterations < 1:
            raise ValueError(f"iterations = {self.iterations!r}: must be an integer >= 1")
        if not 0.0 <= self.burn < 1.0:
            raise ValueError(f"burn = {self.burn!r}: must be in [0, 1)")
        if int(self.thin) != self.thin or self.thin < 1:
            raise ValueError(f"thin = {self.thin!r}: must be an integer >= 1")
        if self.adapt and self.n_burn == 0:
            raise ValueError("adapt needs a burn-in (burn > 0): the proposal adapts during burn-in only")
        if self.adapt_every < 1 or self.adapt_start < 1:
            raise ValueError("adapt_start and adapt_every must be >= 1")
        object.__setattr__(self, "iterations", int(self.iterations))
        object.__setattr__(self, "thin", int(self.thin))
        object.__setattr__(self, "step", tuple(float(s) for s in np.ravel(self.step)))
        self.proposal()  # validate steps / covariance

    @property
    def n_burn(self) -> int:
        """Number of burn-in iterations, ``int(burn * iterations)``."""
        return int(self.burn * self.iterations)

    @property
    def n_keep(self) -> int:
        """Kept draws per chain (default mode): ceil((iterations - n_burn) / thin)."""
        return -(-(self.iterations - self.n_burn) // self.thin)

    @property
    def ndim(self) -> int:
        return self.proposal().ndim

    def proposal(self) -> GaussianProposal:
        """The initial proposal."""
        if self.cov is not None:
            return GaussianProposal.from_cov(self.cov)
        return GaussianProposal.from_steps(self.step)

    def as_attrs(self) -> dict:
        """Flat, netCDF-friendly description."""
        d = dict(iterations=self.iterations, burn=self.burn, thin=self.thin, step=list(self.step),
                 adapt=int(self.adapt), prior_only_acceptance=int(self.prior_only_acceptance),
                 keep_accepted_only=int(self.keep_accepted_only))
        if self.cov is not None:
            d["proposal_cov"] = np.asarray(self.cov, dtype=float).ravel().tolist()
        if self.adapt:
            d.update(adapt_start=self.adapt_start, adapt_every=self.adapt_every, adapt_eps=self.adapt_eps)
        return d


@dataclass(frozen=True, eq=False)
class ChainState:
    """The complete state of a chain after ``iteration`` iterations (small; saveable).

    ``rng_state`` is the bit generator's state at the start of the noise block containing
    ``iteration`` (see the module docstring); ``bit_generator`` its class name.

    A chain of the placement sampler (:mod:`tmd_bayes.inference.placement`: the floors of some dampers are
    parameters) also has ``floors`` (its dampers' current 1-based floors) and ``moves`` (tried and accepted
    random-walk moves, tried and accepted floor moves); its ``rng_state`` is the generator's state at
    ``iteration`` itself (that sampler draws its noise per iteration). None for every other chain.
    """

    iteration: int
    theta: np.ndarray
    log_likelihood: float
    log_prior: float
    rng_state: dict
    bit_generator: str
    proposal_chol: np.ndarray
    proposal_diagonal: bool
    adapt_n: int
    adapt_mean: np.ndarray
    adapt_m2: np.ndarray
    n_accepted: int
    n_accepted_kept: int
    n_stored: int
    status_counts: tuple
    floors: tuple | None = None
    moves: tuple | None = None

    def rng(self) -> np.random.Generator:
        """A generator positioned at ``rng_state``."""
        bg = getattr(np.random, self.bit_generator)()
        bg.state = self.rng_state
        return np.random.Generator(bg)


@dataclass(frozen=True, eq=False)
class ChainResult:
    """The kept draws of one chain and its statistics.

    Attributes
    ----------
    draws : ndarray (n_kept, d)
        Kept states, paper units.
    accepted : ndarray (n_kept,) bool
    log_likelihood, log_prior : ndarray (n_kept,) float
        Of the stored state.
    status : ndarray (n_kept,) int8
        Likelihood status of the proposal evaluated at the iteration that produced the draw.
    state : ChainState
        Where the chain is (``state.iteration < settings.iterations`` for a partial result).
    settings : MHSettings
    floors : ndarray (n_kept, K) int64 or None
        The dampers' floors of each kept draw (placement chains only).
    """

    draws: np.ndarray
    accepted: np.ndarray
    log_likelihood: np.ndarray
    log_prior: np.ndarray
    status: np.ndarray
    state: ChainState
    settings: MHSettings
    meta: dict = field(default_factory=dict)
    floors: np.ndarray | None = None

    @property
    def n_kept(self) -> int:
        return self.draws.shape[0]

    @property
    def finished(self) -> bool:
        return self.state.iteration >= self.settings.iterations

    @property
    def counts(self) -> dict[str, int]:
        """Status counts over all iterations run (burn-in included)."""
        c = self.state.status_counts
        return {"ok": c[STATUS_OK], "out_of_support": c[STATUS_OUT_OF_SUPPORT], "unstable": c[STATUS_UNSTABLE],
                "nonfinite": c[STATUS_NONFINITE], "stroke_limit": c[STATUS_STROKE]}

    @property
    def n_out_of_support(self) -> int:
        return self.state.status_counts[STATUS_OUT_OF_SUPPORT]

    @property
    def n_unstable(self) -> int:
        return self.state.status_counts[STATUS_UNSTABLE]

    @property
    def n_nonfinite(self) -> int:
        return self.state.status_counts[STATUS_NONFINITE]

    @property
    def n_stroke_limit(self) -> int:
        """Proposals whose peak damper stroke exceeded the stroke limit (zero likelihood)."""
        return self.state.status_counts[STATUS_STROKE]

    @property
    def acceptance_rate(self) -> float:
        """Accepted proposals / iterations, over all iterations run."""
        return self.state.n_accepted / max(self.state.iteration, 1)

    @property
    def acceptance_rate_kept(self) -> float:
        """The same over the post-burn-in iterations only (nan if none yet)."""
        n = self.state.iteration - self.settings.n_burn
        return self.state.n_accepted_kept / n if n > 0 else math.nan


def init_state(loglike, prior, initial, settings: MHSettings, rng: np.random.Generator) -> ChainState:
    """Evaluate the initial point; the state before iteration 0.

    Raises
    ------
    ValueError
        The initial point has zero prior density or a non-finite likelihood.
    """
    theta = np.array(initial, dtype=float).ravel()
    prop = settings.proposal()
    if theta.shape != (prop.ndim,):
        raise ValueError(f"initial point has {theta.size} values, the proposal {prop.ndim}")
    lp = float(prior.logpdf(theta))
    if not lp > -math.inf:
        raise ValueError(f"initial point {theta.tolist()} is outside the prior's support")
    ll, st = loglike(theta)
    ll = float(ll)
    if st != STATUS_OK or not math.isfinite(ll):
        raise ValueError(f"initial point {theta.tolist()} has no finite likelihood (status {st})")
    d = theta.size
    return ChainState(0, theta, ll, lp, rng.bit_generator.state, type(rng.bit_generator).__name__,
                      np.array(prop.chol), prop.diagonal, 0, np.zeros(d), np.zeros((d, d)), 0, 0, 0,
                      (0,) * _N_STATUS)


class _Store:
    """Preallocated arrays for the kept draws."""

    def __init__(self, n_max, d, prev: ChainResult | None):
        self.draws = np.empty((n_max, d))
        self.accepted = np.empty(n_max, dtype=bool)
        self.ll = np.empty(n_max)
        self.lp = np.empty(n_max)
        self.status = np.empty(n_max, dtype=np.int8)
        self.n = 0
        if prev is not None:
            n = prev.n_kept
            self.draws[:n], self.accepted[:n], self.ll[:n] = prev.draws, prev.accepted, prev.log_likelihood
            self.lp[:n], self.status[:n] = prev.log_prior, prev.status
            self.n = n

    def result(self, state, settings, meta, copy=True) -> ChainResult:
        n = self.n
        f = (lambda a: a[:n].copy()) if copy else (lambda a: a[:n])
        return ChainResult(f(self.draws), f(self.accepted), f(self.ll), f(self.lp), f(self.status), state, settings,
                           dict(meta))


def _next_multiple(i, k):
    return (i // k + 1) * k


def run_chain(loglike: Callable, prior, initial, settings: MHSettings, rng: np.random.Generator | None,
              progress: Callable[[int], None] | None = None, *, start: ChainResult | None = None,
              checkpoint: Callable[[ChainResult], bool | None] | None = None, checkpoint_every: int = 0,
              stop: Callable[[], bool] | None = None, stop_after: int | None = None,
              meta: dict | None = None) -> ChainResult:
    """Run one random-walk Metropolis-Hastings chain (or continue one).

    Parameters
    ----------
    loglike : callable
        ``loglike(theta (d,)) -> (log-likelihood float, status int)``, e.g. ``Likelihood.evaluate``.
    prior : object with ``logpdf(theta (d,)) -> float``
        -inf outside the support.
    initial : array (d,)
        Starting point (paper units); ignored when ``start`` is given.
    settings : MHSettings
    rng : numpy.random.Generator
        The chain's generator (e.g. ``Generator(PCG64(seed))``); ignored when ``start`` is given
        (the generator is restored from ``start.state``).
    progress : callable(n) or None
        Called with the number of iterations done since the last call.
    start : ChainResult, optional
        A partial result (from a checkpoint) to continue.
    checkpoint : callable(ChainResult) -> bool or None
        Called every ``checkpoint_every`` iterations with a copy of the partial result; a true
        return value stops the chain there (the partial result is returned).
    stop : callable() -> bool
        Polled every :data:`TICK` iterations; True stops the chain (partial result returned).
    stop_after : int, optional
        Return (partial) once ``stop_after`` iterations are done.
    meta : dict, optional
        Carried into the result (e.g. chain index, seed).

    Returns
    -------
    ChainResult
        ``finished`` is False if the chain was stopped early.
    """
    s = settings
    if start is not None:
        state = start.state
        rng = state.rng()
        meta = {**start.meta, **(meta or {})}
    else:
        if rng is None:
            raise ValueError("run_chain needs an rng (or start=)")
        state = init_state(loglike, prior, initial, s, rng)
    meta = dict(meta or {})
    d = state.theta.size
    n_burn, thin, n_iter = s.n_burn, s.thin, s.iterations
    n_max = (n_iter - n_burn) if s.keep_accepted_only else s.n_keep
    store = _Store(n_max, d, start)
    # unpack the state into locals (the loop is plain Python)
    i = state.iteration
    theta, ll, lp = state.theta.copy(), state.log_likelihood, state.log_prior
    n_acc, n_acc_kept, n_stored = state.n_accepted, state.n_accepted_kept, state.n_stored
    counts = list(state.status_counts)
    a_n, a_mean, a_m2 = state.adapt_n, state.adapt_mean.copy(), state.adapt_m2.copy()
    proposal = GaussianProposal(state.proposal_chol, state.proposal_diagonal)
    step0_sq = np.asarray(s.step, dtype=float) ** 2 if s.cov is None else np.diag(np.asarray(s.cov, float))
    end = n_iter if stop_after is None else max(min(int(stop_after), n_iter), i)
    prior_logpdf = prior.logpdf
    prior_only, keep_acc = s.prior_only_acceptance, s.keep_accepted_only
    ninf = -math.inf
    S_OK, S_OUT, S_NF = STATUS_OK, STATUS_OUT_OF_SUPPORT, STATUS_NONFINITE
    st_draws, st_acc, st_ll, st_lp, st_status = store.draws, store.accepted, store.ll, store.lp, store.status

    block_start = -1
    block_state = state.rng_state
    z = logu = None

    def make_state():
        if block_start < 0:
            rs = state.rng_state  # no block drawn in this call
        elif i >= block_start + BLOCK:
            rs = rng.bit_generator.state  # = the start of the next block
        else:
            rs = block_state
        return ChainState(i, theta.copy(), ll, lp, rs, type(rng.bit_generator).__name__, np.array(proposal.chol),
                          proposal.diagonal, a_n, a_mean.copy(), a_m2.copy(), n_acc, n_acc_kept, n_stored,
                          tuple(counts))

    stopped = False
    while i < end and not stopped:
        # --- events at the start of iteration i (deterministic in i) ---
        if s.adapt and i <= n_burn and a_n >= 2 and (
                (i >= s.adapt_start and i % s.adapt_every == 0) or i == n_burn) and n_acc > 0:
            emp = a_m2 / (a_n - 1)
            cand = haario_scale(d) * (emp + s.adapt_eps * np.diag(step0_sq))
            try:
                proposal = GaussianProposal.from_cov(0.5 * (cand + cand.T))
            except ValueError:
                pass  # keep the previous proposal
        if block_start < 0 or i >= block_start + BLOCK:
            block_start = i - i % BLOCK  # (resuming mid-block: the generator is at this block's start)
            block_state = rng.bit_generator.state
            z = rng.standard_normal((BLOCK, d))
            logu = np.log1p(-rng.random(BLOCK))
        chunk_end = min(end, block_start + BLOCK, _next_multiple(i, TICK))
        if s.adapt and i < n_burn:
            chunk_end = min(chunk_end, n_burn, _next_multiple(i, s.adapt_every))
        if checkpoint is not None and checkpoint_every > 0:
            chunk_end = min(chunk_end, _next_multiple(i, checkpoint_every))
        i0 = i
        adapting = s.adapt and i < n_burn
        propose = proposal.propose_noise
        for i in range(i0, chunk_end):
            j = i - block_start
            prop, log_q = propose(theta, z[j])
            lp_new = prior_logpdf(prop)
            acc = False
            if lp_new == ninf:
                st = S_OUT
            else:
                ll_new, st = loglike(prop)
                if st == S_OK:
                    if not ll_new > ninf or ll_new != ll_new:
                        st = S_NF
                    else:
                        if prior_only:
                            log_alpha = lp_new - lp + log_q
                        else:
                            log_alpha = (ll_new + lp_new) - (ll + lp) + log_q
                        acc = logu[j] < log_alpha
            counts[st] += 1
            if acc:
                theta, ll, lp = prop, float(ll_new), lp_new
                n_acc += 1
            if adapting:
                a_n += 1
                delta = theta - a_mean
                a_mean += delta / a_n
                a_m2 += np.outer(delta, theta - a_mean)
            if i >= n_burn:
                if acc:
                    n_acc_kept += 1
                if keep_acc:
                    if acc:
                        if (n_acc_kept - 1) % thin == 0:
                            k = store.n
                            st_draws[k] = theta
                            st_acc[k], st_ll[k], st_lp[k], st_status[k] = True, ll, lp, st
                            store.n = k + 1
                elif (i - n_burn) % thin == 0:
                    k = store.n
                    st_draws[k] = theta
                    st_acc[k], st_ll[k], st_lp[k], st_status[k] = acc, ll, lp, st
                    store.n = k + 1
        i = chunk_end
        n_stored = store.n
        if progress is not None:
            progress(chunk_end - i0)
        if checkpoint is not None and checkpoint_every > 0 and i % checkpoint_every == 0 and i < n_iter:
            if checkpoint(store.result(make_state(), s, meta)):
                stopped = True
        if stop is not None and stop():
            stopped = True
    return store.result(make_state(), s, meta)


#: how the chains start (``--init``): all at the paper's Table I point, each at its own prior draw, or spread
#: over the prior in strata (one stratum of every marginal per chain)
INIT_METHODS = ("paper", "prior", "dispersed")
#: spawn key of the start points' own SeedSequence branch: the chains' noise streams are not touched
_INIT_KEY = 0x696E6974


def default_init(chains: int) -> str:
    """``dispersed`` with more than one chain (so R-hat can see chains that disagree), else ``paper``."""
    return "dispersed" if int(chains) > 1 else "paper"


def initial_points(init: str, prior, loglike, initial, seed: int, chains: int, *, max_tries: int = 200) -> np.ndarray:
    """Starting point of each chain, shape (chains, d).

    Parameters
    ----------
    init : {"paper", "prior", "dispersed"}
        ``paper``: every chain at ``initial`` (the model's ``[sampler] initial``, Table I).
        ``prior``: chain k at its own draw from the prior.
        ``dispersed``: an overdispersed start (Latin hypercube over the prior): each marginal is cut into
        ``chains`` equal-probability strata, chain k gets one stratum of every parameter (a seeded permutation
        per parameter) and a uniform point inside it, mapped through the prior's quantile function. Chains start
        in different parts of the prior, which is wider than the posterior, so R-hat can tell whether they meet.
    prior : JointPrior
        ``logpdf``, ``sample``, ``priors`` (per-parameter ``to_scipy().ppf``).
    loglike : callable
        ``loglike(theta) -> (float, status)``; a drawn point must have status 0 and a finite value, else it is
        drawn again (at most ``max_tries`` times per chain).
    initial : array (d,)
        The paper's start (``init="paper"``).
    seed, chains : int
        The run's seed and number of chains. The points come from ``SeedSequence(seed, spawn_key=(_INIT_KEY,))``,
        a branch of their own: the same seed gives the same starts, whatever the number of worker processes, and
        the chains' noise (``SeedSequence(seed).spawn(chains)``) is the same as with ``init="paper"``.

    Raises
    ------
    ValueError
        An unknown ``init``, or no point with a finite likelihood in ``max_tries`` draws.
    """
    base = np.asarray(initial, dtype=float).ravel()
    if init == "paper":
        return np.tile(base, (int(chains), 1))
    if init not in INIT_METHODS:
        raise ValueError(f"init = {init!r}: must be one of {', '.join(INIT_METHODS)}")
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence(int(seed), spawn_key=(_INIT_KEY,))))
    d = base.size
    margs = [prior.priors[n].to_scipy() for n in prior.names] if init == "dispersed" else None
    perms = np.array([rng.permutation(chains) for _ in range(d)]) if init == "dispersed" else None
    out = np.empty((int(chains), d))
    for k in range(int(chains)):
        for _ in range(max_tries):
            if init == "prior":
                th = np.asarray(prior.sample(rng, 1), dtype=float).reshape(d)
            else:
                u = (perms[:, k] + rng.random(d)) / chains
                th = np.array([float(m.ppf(uj)) for m, uj in zip(margs, u)])
            if not prior.logpdf(th) > -math.inf:
                continue
            ll, st = loglike(th)
            if st == STATUS_OK and math.isfinite(float(ll)):
                out[k] = th
                break
        else:
            raise ValueError(f"init = {init!r}: no starting point with a finite likelihood for chain {k} in "
                             f"{max_tries} draws from the prior")
    return out


def chain_initial(initial, k: int) -> np.ndarray:
    """Chain k's start: ``initial`` is one point (d,) for every chain or one per chain (chains, d)."""
    a = np.asarray(initial, dtype=float)
    return a[k] if a.ndim == 2 else a


def chain_seeds(seed: int, chains: int) -> list[np.random.SeedSequence]:
    """One SeedSequence per chain, ``SeedSequence(seed).spawn(chains)``."""
    return np.random.SeedSequence(int(seed)).spawn(int(chains))


def _chain_rng(ss: np.random.SeedSequence) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(ss))


def _run_one(args):
    """Worker: run chain k (top-level for pickling)."""
    loglike, prior, initial, settings, ss, k, show = args
    from tmd_bayes.progress import make_bar

    bar = make_bar(show, settings.iterations, f"chain {k}", position=k)
    try:
        return run_chain(loglike, prior, initial, settings, _chain_rng(ss), progress=bar.update if bar else None,
                         meta={"chain": k, "seed_entropy": str(ss.entropy), "spawn_key": list(ss.spawn_key)})
    finally:
        if bar is not None:
            bar.close()


def run_chains(loglike, prior, initial, settings: MHSettings, seed: int, chains: int, *,
               processes: int | None = None, progress: bool = True) -> list[ChainResult]:
    """Run ``chains`` chains, each seeded from ``SeedSequence(seed).spawn(chains)``, in up to
    ``processes`` worker processes (default min(chains, CPUs)). Results do not depend on
    ``processes``."""
    from tmd_bayes.progress import progress_mode

    seeds = chain_seeds(seed, chains)
    show = progress_mode(progress)  # a tqdm bar on a terminal, a line with an ETA every few seconds elsewhere
    jobs = [(loglike, prior, chain_initial(initial, k), settings, ss, k, show) for k, ss in enumerate(seeds)]
    if processes is None:
        processes = min(chains, os.cpu_count() or 1)
    if processes <= 1 or chains == 1:
        return [_run_one(j) for j in jobs]
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()
    workers = min(processes, chains)
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init,
                             initargs=(os.getpid(), max(1, available_cores() // workers))) as ex:
        return list(ex.map(_run_one, jobs))


def _worker_init(parent_pid: int, threads: int) -> None:
    """A chain's worker process: it dies with its parent, and a record suite's evaluation in it uses at most
    ``threads`` threads (the chains' processes share the cores: processes x threads <= cores)."""
    from tmd_bayes.procs import die_with_parent, single_threaded_linalg

    die_with_parent(parent_pid)
    single_threaded_linalg()
    os.environ[THREADS_ENV] = str(int(threads))


def sample_mh(model, *, likelihood=None, prior=None, chains=None, iterations=None, burn=None, thin=None, seed=None,
              adapt=None, prior_only_acceptance=False, keep_accepted_only=False, processes=None, progress=True,
              initial=None, step=None, init=None, pointwise=None):
    """Sample the model's posterior with :func:`run_chain`; returns ``arviz.InferenceData``.

    Parameters
    ----------
    model : ModelConfig
        Defaults for everything come from its ``[sampler]``, ``[priors]`` and ``[likelihood]``.
    likelihood : Likelihood, optional
        Default ``Likelihood.from_model(model)``.
    prior : JointPrior, optional
        Default ``JointPrior.from_config(model.priors)``.
    chains, iterations, burn, thin, seed, adapt, initial, step
        Override the model's ``[sampler]`` values.
    prior_only_acceptance, keep_accepted_only : bool
        The published listing's behaviour (see the module docstring).
    init : {"paper", "prior", "dispersed"}, optional
        Where the chains start (:func:`initial_points`); default :func:`default_init` (``dispersed`` with more
        than one chain, else ``paper``). ``paper`` starts every chain at ``initial``.
    processes : int, optional
        Worker processes (default min(chains, CPUs)); results do not depend on it.
    progress : bool
        tqdm bars on stderr when it is a terminal, else a progress line with an ETA every few seconds
        (:mod:`tmd_bayes.progress`).
    pointwise : bool, optional
        Add the per-record log-likelihood of every draw as the ``log_likelihood`` group
        (:func:`tmd_bayes.inference.suite.attach_pointwise`), so that ``arviz.loo`` works over the records, as in the
        run file of ``tmd-bayes sample``. Default: for a record suite (a single record has no pointwise terms).

    Returns
    -------
    arviz.InferenceData
        The run-file layout of :mod:`tmd_bayes.inference.runfile`.

    Raises
    ------
    TypeError
        ``model`` is not a ModelConfig (a path: load it with :func:`tmd_bayes.load_model`), or another argument
        has the wrong type (``seed=1.5``), naming it.
    ValueError
        (:class:`~tmd_bayes.errors.ArgumentError`) a bad value: ``processes=0``, ``chains=0``, a prior that
        misses a parameter, a start outside the prior, naming it.
    """
    from datetime import datetime, timezone

    from tmd_bayes._version import __version__
    from tmd_bayes.argcheck import need_int, need_model, need_number, need_prior, need_processes, need_seed
    from tmd_bayes.errors import ArgumentError
    from tmd_bayes.inference.params import PARAM_NAMES
    from tmd_bayes.inference.priors import JointPrior
    from tmd_bayes.inference.runfile import to_inference_data
    from tmd_bayes.inference.suite import likelihood_for

    need_model("model", model)
    if likelihood is not None and not callable(getattr(likelihood, "evaluate", None)):
        raise TypeError(f"likelihood must be a tmd_bayes.Likelihood (Likelihood.from_model(model)), got "
                        f"{type(likelihood).__name__}")
    if prior is not None:
        need_prior("prior", prior, PARAM_NAMES)
    chains = None if chains is None else need_int("chains", chains, minimum=1)
    iterations = None if iterations is None else need_int("iterations", iterations, minimum=1)
    thin = None if thin is None else need_int("thin", thin, minimum=1)
    burn = None if burn is None else need_number("burn", burn, 0.0, 1.0, hi_open=True)
    seed = None if seed is None else need_seed("seed", seed)
    processes = need_processes("processes", processes)
    if init is not None and init not in INIT_METHODS:
        raise ArgumentError(f"init = {init!r}: must be one of {', '.join(INIT_METHODS)}")
    if initial is not None:
        ini = np.asarray(initial, dtype=float)
        if ini.shape != (len(PARAM_NAMES),) or not np.all(np.isfinite(ini)):
            raise ArgumentError(f"initial = {initial!r}: must be {len(PARAM_NAMES)} finite numbers "
                                f"({', '.join(PARAM_NAMES)})")
    sm = model.sampler
    lk = likelihood if likelihood is not None else likelihood_for(model)
    pr = prior if prior is not None else JointPrior.from_config(model.priors)
    settings = MHSettings(iterations=sm.iterations if iterations is None else iterations,
                          burn=sm.burn if burn is None else burn, thin=sm.thin if thin is None else thin,
                          step=sm.step if step is None else step,
                          adapt=getattr(sm, "adapt", False) if adapt is None else adapt,
                          prior_only_acceptance=prior_only_acceptance, keep_accepted_only=keep_accepted_only)
    chains = sm.chains if chains is None else chains
    seed = sm.seed if seed is None else seed
    start = sm.initial if initial is None else tuple(float(x) for x in initial)
    init = default_init(chains) if init is None else init
    if not pr.logpdf(np.asarray(start, dtype=float)) > -math.inf:
        raise ArgumentError(f"initial = {tuple(start)}: outside the prior's support")
    starts = tuple(start) if init == "paper" else initial_points(init, pr, lk.evaluate, start, seed, chains)
    results = run_chains(lk.evaluate, pr, starts, settings, seed, chains, processes=processes, progress=progress)
    attrs = run_attrs(model, lk, pr, settings, seed, chains, starts, results, init=init)
    attrs["created"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
    attrs["tmd_bayes_version"] = __version__
    idata = to_inference_data(results, attrs)
    if pointwise is None:
        pointwise = bool(getattr(model, "is_suite", False)) and hasattr(lk, "pointwise")
    if pointwise:  # the CLI's run file has it too: the API and the CLI write the same InferenceData
        from tmd_bayes.inference.suite import attach_pointwise

        attach_pointwise(idata, lk, progress=progress)
    return idata


def _objective_text(likelihood) -> str:
    """What the likelihood asks of the response (a suite's: the top displacement's)."""
    obj = getattr(likelihood, "objective", None)
    return obj.describe() if obj is not None else f"top_displacement (σ {likelihood.sigma:g} m)"


def run_attrs(model, likelihood, prior, settings: MHSettings, seed, chains, initial, results, *,
              init: str = "paper") -> dict:
    """The run-file attributes of an MH run (without ``created`` / version).

    ``initial`` is the start of every chain (d,) or of each (chains, d); attrs ``initial`` holds it flattened
    (chain-major) and ``init`` how it was chosen.
    """
    attrs = dict(model_toml=model.text, model_path=str(model.path), seed=int(seed), sampler="mh",
                 record_name=likelihood.record.name, record_sha256=likelihood.record.sha256 or "",
                 record_n=int(likelihood.record.n), record_dt=float(likelihood.record.dt),
                 sigma_m=float(likelihood.sigma), chains=int(chains), init=str(init),
                 initial=[float(x) for x in np.ravel(np.asarray(initial, dtype=float))],
                 priors="; ".join(f"{n}: {d}" for n, d in prior.describe().items()),
                 n_unstable=int(sum(r.n_unstable for r in results)),
                 n_nonfinite=int(sum(r.n_nonfinite for r in results)),
                 n_out_of_support=int(sum(r.n_out_of_support for r in results)),
                 n_stroke_limit=int(sum(r.n_stroke_limit for r in results)),
                 objective=_objective_text(likelihood),
                 acceptance_rate=[float(r.acceptance_rate) for r in results],
                 acceptance_rate_kept=[float(r.acceptance_rate_kept) for r in results])
    attrs.update(settings.as_attrs())
    return attrs


__all__ += ["run_chains", "run_attrs", "INIT_METHODS", "default_init", "initial_points", "chain_initial"]
