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
(on that floor), several :class:`~tmd_bayes.inference.multi.MultiLikelihood`; over a record suite
(:class:`SuitePlacementLikelihood`) the suite likelihood of the dampers on those floors
(:class:`~tmd_bayes.inference.suite.SuiteLikelihood` on that floor, or
:class:`~tmd_bayes.inference.multi.MultiSuiteLikelihood`), the model's aggregate over the records; each floor
set's θ-independent data is built once and cached. Randomness: one ``numpy.random.Generator`` per chain from
``SeedSequence(seed).spawn(chains)`` (:func:`tmd_bayes.inference.mh.chain_seeds`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from tmd_bayes.inference.likelihood import STATUS_OK, STATUS_OUT_OF_SUPPORT, Likelihood
from tmd_bayes.inference.mh import _N_STATUS
from tmd_bayes.inference.multi import MultiLikelihood, MultiSuiteLikelihood
from tmd_bayes.inference.suite import SuiteLikelihood, pointwise_for_draws

__all__ = ["PlacementLikelihood", "SuitePlacementLikelihood", "PlacementChain", "placement_likelihood",
           "run_placement_chain", "floor_posterior", "FLOOR_MOVE", "PlacementRunner", "placement_pointwise"]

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


@dataclass(frozen=True, eq=False)
class SuitePlacementLikelihood(PlacementLikelihood):
    """log L(θ, floors) over a record suite (``record`` is the :class:`~tmd_bayes.physics.suites.RecordSuite`):
    for each floor set the suite likelihood of the dampers on those floors, the records' top-displacement misfits
    combined by ``aggregate`` ("normalized": each record's log-likelihood over its no-damper misfit J0_r; "sum")
    -- one damper :class:`~tmd_bayes.inference.suite.SuiteLikelihood` on that floor, several
    :class:`~tmd_bayes.inference.multi.MultiSuiteLikelihood` -- so the likelihood of (θ, floors) is the product
    over the records of each record's likelihood on those floors (raised to the weight 1 / J0_r when normalized).
    The J0_r do not depend on the floors: computed once, by the first floor set's likelihood, and shared by the
    others. ``threads``: each floor set's thread pool over the records."""

    aggregate: str = "normalized"
    threads: int = 2
    _shared: dict = field(default_factory=dict, repr=False)

    @property
    def suite(self):
        return self.record

    @property
    def ids(self) -> list:
        return self.record.ids

    def model(self, floors):
        """The suite likelihood of one floor set (cached)."""
        key = tuple(int(f) for f in floors)
        lk = self._cache.get(key)
        if lk is None:
            if self.k == 1:
                lk = SuiteLikelihood(self.building, self.record, self.sigma, key[0], self.substeps, "fast",
                                     self.aggregate, self.threads)
            else:
                lk = MultiSuiteLikelihood(self.building, self.record, self.sigma, None, self.substeps, "fast",
                                          self.aggregate, self.threads, "rk4", floors=key,
                                          mass_budget=self.mass_budget)
            if self.aggregate == "normalized":
                j0 = self._shared.get("j0")
                if j0 is None:
                    self._shared["j0"] = lk.no_tmd_misfit
                else:
                    object.__setattr__(lk, "_j0", j0)
            self._cache[key] = lk
        return lk

    def close(self) -> None:
        """Close every floor set's thread pool."""
        for lk in self._cache.values():
            lk.close()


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
    n_burn = int(burn * iterations)
    c = _PlacementCore(lk.evaluate, prior, np.asarray(step, dtype=float), int(iterations), n_burn, int(thin),
                       float(floor_move), bool(move_theta), candidates, adapt=adapt, adapt_every=adapt_every)
    c.begin(theta0, floors0, rng)
    c.run(int(iterations))
    rate = [c.took[i] / c.tried[i] if c.tried[i] else float("nan") for i in range(2)]
    n = c.n
    return PlacementChain(c.draws[:n], c.fl[:n], c.acc[:n], c.lls[:n], c.lps[:n], rate[0], rate[1])


class _PlacementCore:
    """The loop of :func:`run_placement_chain`, resumable: the whole chain state is in the attributes (θ, floors,
    their log-likelihood and log-prior, the generator, the move and status counters, the kept draws), and
    :meth:`run` continues it to any iteration. The noise is drawn per iteration, in the same order as ever,
    so a chain cut anywhere and continued from its state draws exactly what an uncut one draws."""

    def __init__(self, loglike, prior, step, n_iter, n_burn, thin, floor_move, move_theta, candidates, *,
                 adapt=False, adapt_every=256):
        self.loglike, self.prior, self.step = loglike, prior, step
        self.n_iter, self.n_burn, self.thin = n_iter, n_burn, thin
        self.adapt, self.adapt_every = bool(adapt), int(adapt_every)
        if self.adapt and n_burn < 2:
            raise ValueError("adapt needs a burn-in (burn > 0): the θ move adapts during the burn-in only")
        self.floor_move, self.move_theta = floor_move, move_theta
        self.candidates = [None if c is None else tuple(int(f) for f in c) for c in candidates]
        self.placed = [i for i, c in enumerate(self.candidates) if c is not None and len(c) > 1]
        self.n_keep = max(0, -(-(n_iter - n_burn) // thin))

    def _alloc(self, d, K):
        n = self.n_keep
        self.draws, self.fl = np.empty((n, d)), np.empty((n, K), dtype=np.int64)
        self.acc, self.lls, self.lps = np.zeros(n, dtype=bool), np.empty(n), np.empty(n)
        self.status = np.zeros(n, dtype=np.int8)

    def begin(self, theta0, floors0, rng):
        """The state before iteration 0 (ValueError: a start without a finite posterior density)."""
        self.theta = np.array(theta0, dtype=float)
        self.floors = [int(f) for f in floors0]
        self.lp = self.prior.logpdf(self.theta)
        self.ll, st = self.loglike(self.theta, self.floors)
        if not (np.isfinite(self.lp) and st == STATUS_OK and np.isfinite(self.ll)):
            raise ValueError(f"the start θ = {self.theta.tolist()} on floors {self.floors} has no finite posterior "
                             f"density")
        self.rng = rng
        self.i, self.n, self.n_acc_kept = 0, 0, 0
        self.tried, self.took = [0, 0], [0, 0]
        self.counts = [0] * _N_STATUS
        d = self.theta.size
        self.chol, self.a_n, self.a_mean, self.a_m2 = None, 0, np.zeros(d), np.zeros((d, d))
        self._alloc(d, len(self.floors))

    def resume(self, part):
        """Continue the partial chain ``part`` (a :class:`~tmd_bayes.inference.mh.ChainResult` of this sampler)."""
        st = part.state
        self.theta, self.floors = np.array(st.theta, dtype=float), [int(f) for f in st.floors]
        self.ll, self.lp, self.rng = float(st.log_likelihood), float(st.log_prior), st.rng()
        self.i, self.n, self.n_acc_kept = int(st.iteration), int(st.n_stored), int(st.n_accepted_kept)
        m = [int(x) for x in st.moves]
        self.tried, self.took = [m[0], m[2]], [m[1], m[3]]
        self.counts = list(st.status_counts)
        # the adapted θ move (a state without one stores the diagonal step proposal)
        self.chol = None if st.proposal_diagonal else np.array(st.proposal_chol, dtype=float)
        self.a_n, self.a_mean = int(st.adapt_n), np.array(st.adapt_mean, dtype=float)
        self.a_m2 = np.array(st.adapt_m2, dtype=float)
        self._alloc(self.theta.size, len(self.floors))
        n = self.n
        self.draws[:n], self.fl[:n], self.acc[:n] = part.draws, part.floors, part.accepted
        self.lls[:n], self.lps[:n], self.status[:n] = part.log_likelihood, part.log_prior, part.status

    def run(self, end, stop=None, progress=None) -> None:
        """Iterations up to ``end`` (or until ``stop()``, polled every TICK iterations)."""
        from tmd_bayes.inference.mh import TICK

        lk, prior, rng, step = self.loglike, self.prior, self.rng, self.step
        placed, candidates, floor_move, move_theta = self.placed, self.candidates, self.floor_move, self.move_theta
        n_burn, thin = self.n_burn, self.thin
        theta, floors, ll, lp = self.theta, self.floors, self.ll, self.lp
        tried, took, counts = self.tried, self.took, self.counts
        d = theta.size
        it = self.i
        last = it
        adapt, every, a_from = self.adapt, self.adapt_every, n_burn // 2
        if adapt:
            from tmd_bayes.inference.proposals import GaussianProposal, haario_scale
        while it < end:
            if adapt and self.a_n > d and (it == n_burn or (it < n_burn and it % every == 0)):
                cand = haario_scale(d) * (self.a_m2 / (self.a_n - 1) + 1e-3 * np.diag(step ** 2))
                try:
                    self.chol = GaussianProposal.from_cov(0.5 * (cand + cand.T)).chol
                except ValueError:
                    pass  # keep the previous proposal
            floor_step = bool(placed) and (not move_theta or rng.random() < floor_move)
            ok = False
            st = STATUS_OK
            if floor_step:
                a = placed[int(rng.integers(len(placed)))]
                others = [f for f in candidates[a] if f != floors[a]]
                new = list(floors)
                new[a] = others[int(rng.integers(len(others)))]
                ll2, st = lk(theta, new)
                tried[1] += 1
                if st == STATUS_OK and math.log(rng.random()) < ll2 - ll:
                    floors, ll, ok = new, ll2, True
                    took[1] += 1
            elif move_theta:
                z = rng.standard_normal(d)
                th2 = theta + (step * z if self.chol is None else self.chol @ z)
                lp2 = prior.logpdf(th2)
                logu = math.log(rng.random())
                tried[0] += 1
                if np.isfinite(lp2):
                    ll2, st = lk(th2, floors)
                    if st == STATUS_OK and logu < (ll2 + lp2) - (ll + lp):
                        theta, ll, lp, ok = th2, ll2, lp2, True
                        took[0] += 1
                else:
                    st = STATUS_OUT_OF_SUPPORT
            counts[int(st)] += 1
            if adapt and a_from <= it < n_burn:  # Welford's running mean and scatter of the second half
                self.a_n += 1
                delta = theta - self.a_mean
                self.a_mean += delta / self.a_n
                self.a_m2 += np.outer(delta, theta - self.a_mean)
            if it >= n_burn:
                self.n_acc_kept += int(ok)
                if (it - n_burn) % thin == 0:
                    j = self.n
                    self.draws[j], self.fl[j], self.acc[j], self.lls[j], self.lps[j] = theta, floors, ok, ll, lp
                    self.status[j] = st
                    self.n = j + 1
            it += 1
            if it % TICK == 0:
                if progress is not None:
                    progress(it - last)
                    last = it
                if stop is not None and stop():
                    break
        if progress is not None and it > last:
            progress(it - last)
        self.theta, self.floors, self.ll, self.lp, self.i = theta, floors, float(ll), float(lp), it

    def result(self, settings, meta):
        """The chain so far as a :class:`~tmd_bayes.inference.mh.ChainResult` (the state a checkpoint stores)."""
        from tmd_bayes.inference.mh import ChainResult, ChainState

        prop = settings.proposal()
        chol, diagonal = (np.array(prop.chol), prop.diagonal) if self.chol is None else (self.chol.copy(), False)
        state = ChainState(self.i, self.theta.copy(), self.ll, self.lp, self.rng.bit_generator.state,
                           type(self.rng.bit_generator).__name__, chol, diagonal, self.a_n,
                           self.a_mean.copy(), self.a_m2.copy(), self.took[0] + self.took[1], self.n_acc_kept, self.n,
                           tuple(self.counts), floors=tuple(self.floors),
                           moves=(self.tried[0], self.took[0], self.tried[1], self.took[1]))
        n = self.n
        return ChainResult(self.draws[:n].copy(), self.acc[:n].copy(), self.lls[:n].copy(), self.lps[:n].copy(),
                           self.status[:n].copy(), state, settings, dict(meta), floors=self.fl[:n].copy())


@dataclass(frozen=True)
class PlacementRunner:
    """One chain of the placement sampler with the signature of :func:`tmd_bayes.inference.mh.run_chain`, for the
    checkpointed rounds of :func:`tmd_bayes.inference.checkpoint.run_chains_resumable`: ``loglike(theta, floors)``
    is :meth:`PlacementLikelihood.evaluate`, ``settings`` the run's :class:`~tmd_bayes.inference.mh.MHSettings`
    (iterations, burn, thin, step), and the result a ``ChainResult`` with the kept floors and a state with the
    current floors and move counters."""

    candidates: tuple
    floors0: tuple
    floor_move: float = FLOOR_MOVE
    adapt: bool = False  # the θ move adapted in the burn-in's second half (run_placement_chain)

    def __call__(self, loglike, prior, initial, settings, rng, progress=None, *, start=None, stop=None,
                 stop_after=None, meta=None):
        core = _PlacementCore(loglike, prior, np.asarray(settings.step, dtype=float), settings.iterations,
                              settings.n_burn, settings.thin, float(self.floor_move), True, self.candidates,
                              adapt=self.adapt)
        if start is not None:
            core.resume(start)
            meta = {**start.meta, **(meta or {})}
        else:
            core.begin(initial, self.floors0, rng)
        end = settings.iterations if stop_after is None else max(min(int(stop_after), settings.iterations), core.i)
        core.run(end, stop=stop, progress=progress)
        return core.result(settings, meta or {})


def floor_posterior(floors, candidates) -> dict:
    """{floor: posterior probability} from the kept floors (one damper's, all chains pooled)."""
    f = np.asarray(floors).ravel()
    return {int(c): float(np.mean(f == c)) for c in candidates}


def placement_likelihood(model, *, threads: int = 2) -> "PlacementLikelihood":
    """The :class:`PlacementLikelihood` of a model with placed dampers: its building, record, σ, substeps, mass
    budget and ``[likelihood]`` objective (what the hand-written MH and PyMC's placement Op both evaluate); over
    a ``[record] suite`` the :class:`SuitePlacementLikelihood` of the model's aggregate (``threads`` over the
    records)."""
    ds = model.dampers
    if model.is_suite:
        return SuitePlacementLikelihood(model.building, model.suite(), model.sigma, ds.k, model.substeps,
                                        ds.mass_budget, aggregate=model.aggregate, threads=threads)
    return PlacementLikelihood(model.building, model.record(), model.sigma, ds.k, model.substeps, ds.mass_budget,
                               objective=model.objective)


def placement_pointwise(idata, likelihood: SuitePlacementLikelihood, ds, names, *, progress: bool = False):
    """Add the per-record log-likelihood of every draw of a placement run over a suite as the ``log_likelihood``
    group (the layout of :func:`tmd_bayes.inference.suite.attach_pointwise`): each draw's θ on its own floors
    (``floor_<name>`` of a placed damper, a fixed damper's floor), so that the terms sum to ``lp_data``. ``ds``:
    the model's damper set; ``names``: θ's posterior variables. Returns ``idata`` (changed in place)."""
    from tmd_bayes.inference.suite import attach_pointwise

    post = idata.posterior
    theta = np.stack([post[n].values for n in names], axis=-1)
    floors = np.stack([post[f"floor_{d.name}"].values if f"floor_{d.name}" in post
                       else np.full(theta.shape[:2], d.floor) for d in ds.dampers], axis=-1).astype(np.int64)
    flat_t, flat_f = theta.reshape(-1, theta.shape[-1]), floors.reshape(-1, floors.shape[-1])
    ll = np.empty((flat_t.shape[0], len(likelihood.record)))
    for fl in np.unique(flat_f, axis=0):
        rows = np.all(flat_f == fl, axis=1)
        ll[rows] = pointwise_for_draws(likelihood.model(tuple(fl)), flat_t[rows][None], progress=progress)[0][0]
    return attach_pointwise(idata, likelihood, names=names, terms=ll.reshape(theta.shape[:2] + (ll.shape[-1],)))
