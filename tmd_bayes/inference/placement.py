"""Placement as part of the inference: the floor of a damper as a discrete parameter of the hand-written MH.

A damper whose model-file table has ``floors = [...]`` (or ``"all"``) has its floor f_i among those candidates,
with a uniform prior over them, besides its continuous parameters. The chain's state is (θ, f); each iteration
is one of two Metropolis moves, both with symmetric proposals:

* with probability ``floor_move`` (default :data:`FLOOR_MOVE`): pick one placed damper uniformly and propose
  one of its other candidate floors uniformly; θ is kept, accept with min(1, L(θ, f') / L(θ, f)) (the floor
  prior is uniform);
* otherwise the Gaussian random walk in θ of :mod:`tmd_bayes.inference.mh` (per-parameter steps), accept with
  the ratio of likelihood x prior.

Every iteration is a draw; burn-in is discarded, then every ``thin``-th draw is kept. The likelihood for a set of
floors is the model's: one damper runs the single-damper :class:`~tmd_bayes.inference.likelihood.Likelihood`
(on that floor), several :class:`~tmd_bayes.inference.multi.MultiLikelihood`; each floor set's θ-independent data
is built once and cached. Randomness: one ``numpy.random.Generator`` per chain from
``SeedSequence(seed).spawn(chains)`` (:func:`tmd_bayes.inference.mh.chain_seeds`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from tmd_bayes.inference.likelihood import STATUS_OK, Likelihood
from tmd_bayes.inference.multi import (MultiLikelihood, MultiPrior, initial_step, initial_theta, masses_of,
                                       parameter_names)
from tmd_bayes.inference.priors import JointPrior

__all__ = ["PlacementLikelihood", "PlacementChain", "placement_likelihood", "run_placement_chain", "sample_placement",
           "floor_posterior", "FLOOR_MOVE"]

#: probability that an iteration is a floor move (when some damper is placed)
FLOOR_MOVE = 0.2


@dataclass(frozen=True, eq=False)
class PlacementLikelihood:
    """log L(θ, floors): the misfit for the dampers on ``floors`` (1-based, one per damper): the paper's top
    displacement, or ``objective`` (:class:`tmd_bayes.inference.objective.Objective`, e.g. the floor
    acceleration) where given. θ as :mod:`tmd_bayes.inference.multi` for K >= 2 dampers, (m_d, k_d, c_d) for
    one."""

    building: object
    record: object
    sigma: float
    k: int
    substeps: int = 1
    mass_budget: float | None = None
    _cache: dict = field(default_factory=dict, repr=False)
    objective: object = None

    def model(self, floors):
        """The likelihood of one floor set (cached)."""
        key = tuple(int(f) for f in floors)
        lk = self._cache.get(key)
        if lk is None:
            if self.k == 1:
                lk = Likelihood(self.building, self.record, self.sigma, key[0], self.substeps,
                                objective=self.objective)
            else:
                lk = MultiLikelihood(self.building, self.record, key, self.sigma, self.substeps, self.mass_budget,
                                     self.objective)
            self._cache[key] = lk
        return lk

    def evaluate(self, theta, floors) -> tuple[float, int]:
        return self.model(floors).evaluate(np.asarray(theta, dtype=float))


@dataclass
class PlacementChain:
    """One chain: kept draws of θ (n, d) and floors (n, K), ``accepted`` (n,) of the iteration that made each
    draw, log-likelihood and log-prior (n,), and the acceptance rate of each move kind over all iterations."""

    draws: np.ndarray
    floors: np.ndarray
    accepted: np.ndarray
    log_likelihood: np.ndarray
    log_prior: np.ndarray
    rate_theta: float
    rate_floor: float


def run_placement_chain(lk: PlacementLikelihood, prior, theta0, floors0, candidates, step, iterations: int,
                        burn: float, thin: int, rng: np.random.Generator, *, floor_move: float = FLOOR_MOVE,
                        move_theta: bool = True, adapt: bool = False, adapt_every: int = 256) -> PlacementChain:
    """Run one mixed discrete/continuous MH chain (module doc).

    Parameters
    ----------
    lk : PlacementLikelihood
    prior : object with ``logpdf(theta) -> float``
    theta0, floors0 : the start (θ in the paper's units; 1-based floors)
    candidates : sequence (K) of tuples of floors, or None for a damper whose floor is fixed
    step : array (d,) proposal sds of θ
    iterations, burn, thin : as :class:`tmd_bayes.inference.mh.MHSettings`
    rng : numpy.random.Generator
    floor_move : float
        Probability of a floor move in an iteration.
    move_theta : bool
        False keeps θ fixed (only floor moves): the floor posterior at that θ (a check of the sampler).
    adapt : bool
        Adapt the θ move in the second half of the burn-in only: the chain's states from iteration burn-in / 2 on
        (the first half, where the chain finds its way from the start, is left out) give, every ``adapt_every``
        iterations and once at the end of the burn-in, the proposal covariance 2.38²/d (Σ + 1e-3 diag(step²))
        (Haario et al. 2001, as :mod:`tmd_bayes.inference.mh`); frozen after the burn-in, so the kept part is a
        time-homogeneous Markov chain. False (the default) keeps ``step`` throughout.
    """
    theta = np.array(theta0, dtype=float)
    floors = [int(f) for f in floors0]
    placed = [i for i, c in enumerate(candidates) if c is not None and len(c) > 1]
    step = np.asarray(step, dtype=float)
    lp = prior.logpdf(theta)
    ll, st = lk.evaluate(theta, floors)
    if not (np.isfinite(lp) and st == STATUS_OK and np.isfinite(ll)):
        raise ValueError(f"the start θ = {theta.tolist()} on floors {floors} has no finite posterior density")
    n_burn = int(burn * iterations)
    n_keep = -(-(iterations - n_burn) // thin)
    d, K = theta.size, len(floors)
    draws = np.empty((n_keep, d))
    fl = np.empty((n_keep, K), dtype=np.int64)
    acc = np.zeros(n_keep, dtype=bool)
    lls = np.empty(n_keep)
    lps = np.empty(n_keep)
    tried = [0, 0]
    took = [0, 0]
    j = 0
    chol = None
    if adapt:
        from tmd_bayes.inference.proposals import GaussianProposal, haario_scale

        if n_burn < 2:
            raise ValueError("adapt needs a burn-in (burn > 0): the θ move adapts during the burn-in only")
        a_from, a_n, a_mean, a_m2 = n_burn // 2, 0, np.zeros(d), np.zeros((d, d))
    for it in range(iterations):
        if adapt and a_n > d and (it == n_burn or (it < n_burn and it % adapt_every == 0)):
            cand = haario_scale(d) * (a_m2 / (a_n - 1) + 1e-3 * np.diag(step ** 2))
            try:
                chol = GaussianProposal.from_cov(0.5 * (cand + cand.T)).chol
            except ValueError:
                pass  # keep the previous proposal
        floor_step = bool(placed) and (not move_theta or rng.random() < floor_move)
        ok = False
        if floor_step:
            a = placed[int(rng.integers(len(placed)))]
            others = [f for f in candidates[a] if f != floors[a]]
            new = list(floors)
            new[a] = others[int(rng.integers(len(others)))]
            ll2, st2 = lk.evaluate(theta, new)
            tried[1] += 1
            if st2 == STATUS_OK and math.log(rng.random()) < ll2 - ll:
                floors, ll, ok = new, ll2, True
                took[1] += 1
        elif move_theta:
            z = rng.standard_normal(d)
            th2 = theta + (step * z if chol is None else chol @ z)
            lp2 = prior.logpdf(th2)
            logu = math.log(rng.random())
            tried[0] += 1
            if np.isfinite(lp2):
                ll2, st2 = lk.evaluate(th2, floors)
                if st2 == STATUS_OK and logu < (ll2 + lp2) - (ll + lp):
                    theta, ll, lp, ok = th2, ll2, lp2, True
                    took[0] += 1
        if adapt and a_from <= it < n_burn:
            a_n += 1
            delta = theta - a_mean
            a_mean += delta / a_n
            a_m2 += np.outer(delta, theta - a_mean)
        if it >= n_burn and (it - n_burn) % thin == 0:
            draws[j], fl[j], acc[j], lls[j], lps[j] = theta, floors, ok, ll, lp
            j += 1
    rate = [took[i] / tried[i] if tried[i] else float("nan") for i in range(2)]
    return PlacementChain(draws, fl, acc, lls, lps, rate[0], rate[1])


def floor_posterior(floors, candidates) -> dict:
    """{floor: posterior probability} from the kept floors (one damper's, all chains pooled)."""
    f = np.asarray(floors).ravel()
    return {int(c): float(np.mean(f == c)) for c in candidates}


def placement_likelihood(model) -> "PlacementLikelihood":
    """The :class:`PlacementLikelihood` of a model with placed dampers: its building, record, σ, substeps, mass
    budget and ``[likelihood]`` objective (what the hand-written MH and PyMC's placement Op both evaluate)."""
    ds = model.dampers
    return PlacementLikelihood(model.building, model.record(), model.sigma, ds.k, model.substeps, ds.mass_budget,
                               objective=model.objective)


def sample_placement(model, *, chains=None, iterations=None, burn=None, thin=None, seed=None,
                     floor_move: float = FLOOR_MOVE, adapt: bool = False):
    """Sample a model whose dampers' floors are parameters (``[dampers.NAME] floors``); returns
    ``arviz.InferenceData``: the continuous parameters (names of :func:`tmd_bayes.inference.multi.parameter_names`,
    or m_d, k_d, c_d for one damper), the derived masses with a budget, and ``floor_<name>`` per placed damper."""
    import arviz as az

    from tmd_bayes.inference.mh import chain_seeds
    from tmd_bayes.inference.runfile import clean_attrs

    ds = model.dampers
    K = ds.k
    lk = placement_likelihood(model)
    if K == 1:
        prior = JointPrior.from_config(ds.dampers[0].priors)
        names = ("m_d", "k_d", "c_d")
        theta0, step = np.array(ds.dampers[0].initial), np.array(ds.dampers[0].step)
    else:
        prior = MultiPrior(tuple(JointPrior.from_config(d.priors) for d in ds.dampers), ds.mass_budget,
                           ds.share_concentration)
        names = parameter_names(ds)
        theta0, step = initial_theta(ds), initial_step(ds)
    sm = model.sampler
    iterations = sm.iterations if iterations is None else int(iterations)
    burn = sm.burn if burn is None else float(burn)
    thin = sm.thin if thin is None else int(thin)
    chains = sm.chains if chains is None else int(chains)
    seed = sm.seed if seed is None else int(seed)
    cands = [d.candidates for d in ds.dampers]
    runs = [run_placement_chain(lk, prior, theta0, ds.floors, cands, step, iterations, burn, thin,
                                np.random.default_rng(ss), floor_move=floor_move, adapt=adapt)
            for ss in chain_seeds(seed, chains)]
    n = min(r.draws.shape[0] for r in runs)
    draws = np.stack([r.draws[:n] for r in runs])
    post = {nm: draws[:, :, i] for i, nm in enumerate(names)}
    if ds.mass_budget is not None:
        m = masses_of(draws, K, ds.mass_budget)
        for i, d in enumerate(ds.dampers):
            post[f"m_d_{d.name}"] = m[..., i]
    for i, d in enumerate(ds.dampers):
        if d.candidates is not None:
            post[f"floor_{d.name}"] = np.stack([r.floors[:n, i] for r in runs])
    stats = {"accepted": np.stack([r.accepted[:n] for r in runs]), "lp": np.stack([r.log_likelihood[:n] +
                                                                                    r.log_prior[:n] for r in runs])}
    attrs = clean_attrs(dict(sampler="mh-placement", model_toml=model.text, model_path=str(model.path), seed=seed,
                             chains=chains, iterations=iterations, burn=burn, thin=thin, floor_move=floor_move,
                             adapt=int(adapt),
                             acceptance_rate=[r.rate_theta for r in runs],
                             floor_acceptance_rate=[r.rate_floor for r in runs],
                             candidates="; ".join(f"{d.name}: {list(d.candidates) if d.candidates else d.floor}"
                                                  for d in ds.dampers)))
    return az.from_dict(posterior=post, sample_stats=stats, attrs=attrs)
