"""Metropolis-Hastings: known posteriors, priors under a flat likelihood, the listing's options,
bookkeeping, reproducibility, segments/resume, and the InferenceData of a real (small) model."""

import math
from dataclasses import replace

import arviz as az
import numpy as np
import pytest
from scipy import stats

from tmd_bayes.inference.likelihood import STATUS_OK, STATUS_UNSTABLE, Likelihood
from tmd_bayes.inference.mh import BLOCK, MHSettings, chain_seeds, run_chain, run_chains, sample_mh
from tmd_bayes.inference.priors import JointPrior, make_prior, paper_priors
from tmd_bayes.inference.proposals import GaussianProposal, LogGaussianProposal
from tmd_bayes.physics.structure import Building

SEED = 20240611


class Gauss:
    """Picklable Gaussian log-likelihood (mean mu, covariance cov), status OK."""

    def __init__(self, mu, cov):
        self.mu = np.asarray(mu, float)
        self.prec = np.linalg.inv(np.asarray(cov, float))
        self.calls = 0

    def __call__(self, t):
        self.calls += 1
        d = t - self.mu
        return -0.5 * float(d @ self.prec @ d), STATUS_OK


def flat(t):
    return 0.0, STATUS_OK


def wide_uniform(d, names="abcdefgh"):
    return JointPrior({names[k]: make_prior("uniform", lower=-100.0, upper=100.0) for k in range(d)})


def _ds(x):
    return az.convert_to_dataset(np.atleast_2d(np.asarray(x, dtype=float)))  # (chain, draw), variable "x"


def _mcse_mean(x):
    """MCSE of the mean of a (draw,) or (chain, draw) array, from ArviZ."""
    return float(az.mcse(_ds(x), method="mean")["x"])


# ---------------------------------------------------------------- known posterior

def test_correlated_2d_gaussian_mean_and_covariance_within_mcse():
    mu = np.array([1.0, -2.0])
    cov = np.array([[1.0, 0.8], [0.8, 2.0]])
    s = MHSettings(iterations=60_000, burn=0.1, step=(1.5, 2.0))
    r = run_chains(Gauss(mu, cov), wide_uniform(2), (0.0, 0.0), s, SEED, 2, processes=1, progress=False)
    x = np.stack([c.draws for c in r])  # (chain, draw, 2)
    for k in range(2):
        err = abs(x[..., k].mean() - mu[k])
        assert err < 4 * _mcse_mean(x[..., k]), (k, err)
    # second moments: each of E[(x_i - mu_i)(x_j - mu_j)] is a mean of a derived chain
    for i, j in [(0, 0), (0, 1), (1, 1)]:
        q = (x[..., i] - mu[i]) * (x[..., j] - mu[j])
        assert abs(q.mean() - cov[i, j]) < 4 * _mcse_mean(q), (i, j, q.mean())
    acc = [c.acceptance_rate for c in r]
    assert all(0.15 < a < 0.6 for a in acc)


def test_adaptation_recovers_gaussian_and_freezes_after_burn_in():
    mu = np.array([0.5, 3.0])
    cov = np.array([[0.04, -0.05], [-0.05, 0.25]])
    s = MHSettings(iterations=30_000, burn=0.2, step=(0.01, 0.01), adapt=True)
    part = run_chain(Gauss(mu, cov), wide_uniform(2), mu, s, np.random.default_rng(SEED), stop_after=s.n_burn)
    r = run_chain(Gauss(mu, cov), wide_uniform(2), None, s, None, start=part)
    # the proposal in use at the end of burn-in (set at iteration n_burn) is the one at the end
    after = run_chain(Gauss(mu, cov), wide_uniform(2), None, s, None, start=part, stop_after=s.n_burn + 1)
    np.testing.assert_array_equal(after.state.proposal_chol, r.state.proposal_chol)
    adapted = r.state.proposal_chol @ r.state.proposal_chol.T
    np.testing.assert_allclose(adapted / (2.38 ** 2 / 2), cov, rtol=0.35, atol=0.01)
    assert 0.2 < r.acceptance_rate_kept < 0.6  # vs ~0.99 with the tiny initial steps
    for k in range(2):
        assert abs(r.draws[:, k].mean() - mu[k]) < 4 * _mcse_mean(r.draws[:, k])


# ---------------------------------------------------------------- priors under a flat likelihood

FAMILIES = [
    ("truncnormal", dict(mu=0.197, sd=0.10), 0.2),
    ("uniform", dict(lower=1.0, upper=4.0), 2.0),
    ("lognormal", dict(mu=1.0, sigma=0.3), 2.0),
    ("halfnormal", dict(sigma=0.05), 0.1),
    ("gamma", dict(alpha=3.0, beta=2.0), 2.0),
    ("eq4_literal", dict(mu=3.7, sigma=1.5), 4.0),
]


@pytest.mark.parametrize("family,params,step", FAMILIES, ids=[f[0] for f in FAMILIES])
def test_flat_likelihood_samples_each_prior(family, params, step):
    p = make_prior(family, **params)
    jp = JointPrior({"x": p})
    s = MHSettings(iterations=40_000, burn=0.05, step=(step,))
    r = run_chain(flat, jp, (p.mean,), s, np.random.default_rng(SEED))
    x = r.draws[:, 0]
    dist = p.to_scipy()
    assert abs(x.mean() - dist.mean()) < 4 * _mcse_mean(x)
    v = (x - dist.mean()) ** 2
    assert abs(v.mean() - dist.var()) < 4 * _mcse_mean(v)
    ess = float(az.ess(_ds(x))["x"])
    sub = x[:: max(1, int(2 * x.size / ess))]  # roughly independent draws
    assert sub.size > 300
    assert stats.kstest(sub, dist.cdf).pvalue > 1e-3


# ---------------------------------------------------------------- the listing's defect

def _sharp():
    """A likelihood far narrower than the paper's priors, centred away from their means."""
    target = np.array([0.02, 2.0, 0.35])
    return target, Gauss(target, np.diag([0.002, 0.02, 0.005]) ** 2)


def test_sharp_likelihood_default_moves_away_from_prior_listing_does_not():
    target, ll = _sharp()
    prior = paper_priors()
    s = MHSettings(iterations=20_000, burn=0.2, step=(0.002, 0.02, 0.005))
    good = run_chain(ll, prior, (0.03, 3.0, 0.12), s, np.random.default_rng(SEED))
    bad = run_chain(ll, prior, (0.03, 3.0, 0.12), replace(s, prior_only_acceptance=True),
                    np.random.default_rng(SEED))
    sd = np.array([0.002, 0.02, 0.005])
    # default: posterior at the likelihood (prior nearly flat there)
    assert np.all(np.abs(good.draws.mean(0) - target) < 3 * sd)
    # listing: a random walk on the prior; nowhere near the likelihood's peak, drifting toward the prior
    far = np.abs(bad.draws.mean(0) - target) / sd
    assert np.all(far > 10), far
    assert np.mean(np.all(np.abs(bad.draws - target) < 3 * sd, axis=1)) < 0.01
    # with a long chain, prior-only acceptance reproduces the prior (here: m_d's prior mean)
    long = run_chain(ll, prior, (0.05, 3.7, 0.2), replace(s, iterations=60_000, prior_only_acceptance=True,
                                                          step=(0.03, 1.5, 0.1)),
                     np.random.default_rng(SEED))
    m = prior.priors["m_d"].mean
    assert abs(long.draws[:, 0].mean() - m) < 4 * _mcse_mean(long.draws[:, 0])


def test_keep_accepted_only_stores_accepted_states_only():
    target, ll = _sharp()
    s = MHSettings(iterations=6_000, burn=0.25, step=(0.002, 0.02, 0.005), keep_accepted_only=True)
    r = run_chain(ll, paper_priors(), (0.021, 2.01, 0.34), s, np.random.default_rng(SEED))
    full = run_chain(ll, paper_priors(), (0.021, 2.01, 0.34), replace(s, keep_accepted_only=False),
                     np.random.default_rng(SEED))
    assert r.n_kept == r.state.n_accepted_kept == int(full.accepted.sum()) < s.iterations - s.n_burn
    assert r.accepted.all()
    # the same chain, without the repeats
    moved = full.draws[full.accepted]
    np.testing.assert_array_equal(r.draws, moved)


# ---------------------------------------------------------------- bookkeeping

@pytest.mark.parametrize("iterations,burn,thin", [(5_000, 0.1, 1), (4_999, 0.25, 3), (1_000, 0.0, 1)])
def test_stored_draws_equal_iterations_minus_burn(iterations, burn, thin):
    s = MHSettings(iterations=iterations, burn=burn, thin=thin, step=(1.0, 1.0))
    r = run_chain(Gauss([0, 0], np.eye(2)), wide_uniform(2), (0, 0), s, np.random.default_rng(1))
    n_burn = int(burn * iterations)
    assert r.n_kept == math.ceil((iterations - n_burn) / thin)
    assert r.draws.shape == (r.n_kept, 2) and r.status.dtype == np.int8
    assert 0.0 < r.acceptance_rate < 1.0
    assert r.state.iteration == iterations and r.finished
    assert sum(r.counts.values()) == iterations
    # rejections repeat the state
    rep = ~r.accepted[1:] if thin == 1 else None
    if rep is not None:
        np.testing.assert_array_equal(r.draws[1:][rep], r.draws[:-1][rep])


def test_out_of_support_skips_the_likelihood_and_unstable_is_rejected():
    ll = Gauss([0.5, 0.5], np.eye(2))
    prior = JointPrior({"a": make_prior("uniform", lower=0, upper=1), "b": make_prior("uniform", lower=0, upper=1)})
    s = MHSettings(iterations=4_000, burn=0.0, step=(0.8, 0.8))
    r = run_chain(ll, prior, (0.5, 0.5), s, np.random.default_rng(3))
    assert r.counts["out_of_support"] > 1000
    assert ll.calls == 1 + s.iterations - r.counts["out_of_support"]  # +1: the initial point
    assert np.all((r.draws >= 0) & (r.draws <= 1))

    def unstable_right(t):  # "RK4 unstable" for a > 0.7
        return (-math.inf, STATUS_UNSTABLE) if t[0] > 0.7 else (0.0, STATUS_OK)

    r2 = run_chain(unstable_right, prior, (0.5, 0.5), s, np.random.default_rng(3))
    assert r2.n_unstable > 100
    assert np.all(r2.draws[:, 0] <= 0.7)
    assert np.all(np.isfinite(r2.log_likelihood))
    assert np.all(r2.status[~r2.accepted] >= 0)
    assert set(np.unique(r2.status[r2.accepted])) == {STATUS_OK}


def test_initial_point_must_have_finite_posterior():
    s = MHSettings(iterations=10, step=(0.1, 0.1, 0.1))
    with pytest.raises(ValueError, match="outside the prior's support"):
        run_chain(flat, paper_priors(), (-0.01, 3.0, 0.1), s, np.random.default_rng(0))
    with pytest.raises(ValueError, match="no finite likelihood"):
        run_chain(lambda t: (-math.inf, STATUS_UNSTABLE), paper_priors(), (0.03, 3.0, 0.1), s,
                  np.random.default_rng(0))


@pytest.mark.parametrize("kw,msg", [
    (dict(iterations=0), "iterations = 0"), (dict(burn=1.0), "burn = 1.0"), (dict(thin=0), "thin = 0"),
    (dict(step=(0.1, -1.0)), "steps must be finite and > 0"), (dict(adapt=True, burn=0.0), "adapt needs a burn-in"),
    (dict(cov=np.array([[1.0, 2.0], [2.0, 1.0]])), "positive definite"),
])
def test_settings_validation(kw, msg):
    with pytest.raises(ValueError, match=msg):
        MHSettings(**kw)


def test_full_covariance_proposal_and_log_scale_proposal():
    cov = np.array([[0.04, 0.03], [0.03, 0.09]])
    g = GaussianProposal.from_cov(cov)
    np.testing.assert_allclose(g.cov, cov)
    rng = np.random.default_rng(0)
    steps = np.array([g.propose(np.zeros(2), rng)[0] for _ in range(20_000)])
    np.testing.assert_allclose(np.cov(steps.T), cov, rtol=0.05)
    lg = LogGaussianProposal.from_steps([0.1, 0.2])
    x = np.array([2.0, 3.0])
    y, lq = lg.propose_noise(x, np.array([1.0, -1.0]))
    np.testing.assert_allclose(y, x * np.exp([0.1, -0.2]))
    assert lq == pytest.approx(0.1 - 0.2)
    s = MHSettings(iterations=20_000, burn=0.1, cov=cov * 30)
    r = run_chain(Gauss([1.0, 2.0], cov), wide_uniform(2), (1.0, 2.0), s, np.random.default_rng(SEED))
    assert abs(r.draws[:, 1].mean() - 2.0) < 4 * _mcse_mean(r.draws[:, 1])


# ---------------------------------------------------------------- reproducibility and segments

def test_same_seed_identical_different_seeds_differ_and_processes_do_not_matter():
    s = MHSettings(iterations=3_000, burn=0.1, step=(1.0, 1.0))
    ll = Gauss([0, 0], np.eye(2))
    a = run_chains(ll, wide_uniform(2), (0, 0), s, 7, 2, processes=1, progress=False)
    b = run_chains(ll, wide_uniform(2), (0, 0), s, 7, 2, processes=2, progress=False)
    for ca, cb in zip(a, b):
        np.testing.assert_array_equal(ca.draws, cb.draws)
        np.testing.assert_array_equal(ca.log_likelihood, cb.log_likelihood)
    assert not np.array_equal(a[0].draws, a[1].draws)  # the chains' own seeds differ
    c = run_chains(ll, wide_uniform(2), (0, 0), s, 8, 2, processes=1, progress=False)
    assert not np.array_equal(a[0].draws, c[0].draws)
    assert [ss.spawn_key for ss in chain_seeds(7, 3)] == [(0,), (1,), (2,)]


@pytest.mark.parametrize("adapt", [False, True])
def test_segments_and_checkpoints_resume_bit_identical(adapt):
    s = MHSettings(iterations=2 * BLOCK + 777, burn=0.3, thin=2, step=(0.3, 0.3), adapt=adapt)
    ll = Gauss([1, 1], [[1, 0.5], [0.5, 1]])
    pr = wide_uniform(2)
    full = run_chain(ll, pr, (0, 0), s, np.random.default_rng(11))
    seen = []
    part = run_chain(ll, pr, (0, 0), s, np.random.default_rng(11), checkpoint=lambda r: seen.append(r) or
                     r.state.iteration >= 3000, checkpoint_every=1000)
    assert [c.state.iteration for c in seen] == [1000, 2000, 3000] and part.state.iteration == 3000
    assert not part.finished
    cuts = [3001, BLOCK, BLOCK + 1, 6500, s.n_burn, s.n_burn + 3]
    for cut in sorted(set(cuts)):
        part = run_chain(ll, pr, None, s, None, start=part, stop_after=cut)
    polls = iter([False, True])
    part = run_chain(ll, pr, None, s, None, start=part, stop=lambda: next(polls))
    rest = run_chain(ll, pr, None, s, None, start=part)
    assert rest.finished
    for f in ("draws", "accepted", "log_likelihood", "log_prior", "status"):
        np.testing.assert_array_equal(getattr(full, f), getattr(rest, f))
    assert full.state.status_counts == rest.state.status_counts
    np.testing.assert_array_equal(full.state.proposal_chol, rest.state.proposal_chol)


# ---------------------------------------------------------------- the real model, small

@pytest.fixture(scope="module")
def small_likelihood(paper_model):
    """3-story building, 2 s of El Centro: the physics path, fast."""
    b = Building.uniform(3, 360e3, 650e6, 6.2e6)
    return Likelihood(b, paper_model.record().segment(2.0), sigma=0.2)


def test_sample_mh_run_file_layout(paper_model, small_likelihood):
    idata = sample_mh(paper_model, likelihood=small_likelihood, chains=2, iterations=400, burn=0.25, seed=5,
                      processes=1, progress=False)
    post, ss = idata.posterior, idata.sample_stats
    assert list(post.data_vars) == ["m_d", "k_d", "c_d"]
    assert post["m_d"].dims == ("chain", "draw") and post["m_d"].shape == (2, 300)
    assert post["k_d"].attrs["units"] == "MN/m" and post["c_d"].attrs["units"] == "MN·s/m"
    assert post["m_d"].attrs["units"] == "fraction of total building mass"
    for v in ("accepted", "lp_data", "log_prior", "lp", "status"):
        assert ss[v].dims == ("chain", "draw")
    assert ss["accepted"].dtype == bool and ss["status"].dtype == np.int8
    np.testing.assert_allclose(ss["lp"], ss["lp_data"] + ss["log_prior"])
    a = post.attrs
    for k in ("model_toml", "model_path", "seed", "sampler", "tmd_bayes_version", "record_name", "record_sha256",
              "iterations", "burn", "thin", "chains", "n_unstable", "n_nonfinite", "n_out_of_support", "created",
              "step", "adapt", "prior_only_acceptance", "keep_accepted_only"):
        assert k in a, k
    assert a["sampler"] == "mh" and a["seed"] == 5 and a["iterations"] == 400 and a["chains"] == 2
    assert a["model_toml"] == paper_model.text and len(a["record_sha256"]) == 64
    # the stored log-likelihood is the likelihood of the stored state
    th = np.array([post[n].values[1, -1] for n in ("m_d", "k_d", "c_d")])
    assert ss["lp_data"].values[1, -1] == pytest.approx(small_likelihood(th), rel=1e-12)
    assert ss["log_prior"].values[1, -1] == pytest.approx(paper_priors().logpdf(th), rel=1e-12)
    rate = float(ss["accepted"].mean())
    assert 0.0 < rate < 1.0


def test_mh_posterior_of_real_model_matches_importance_sampling(paper_model):
    """End to end on the physics: MH (adapted) vs self-normalised importance sampling from the prior,
    an independent estimator of the same posterior mean; tolerance from both standard errors.
    3 stories, 3 s of El Centro, σ = 0.01 m: a posterior clearly moved away from the prior."""
    lk = Likelihood(Building.uniform(3, 360e3, 650e6, 6.2e6), paper_model.record().segment(3.0), sigma=0.01)
    prior = paper_priors()
    th = prior.sample(np.random.default_rng(SEED), 12_000)
    ll, st = lk.loglike_batch(th)
    w = np.exp(ll - ll.max())
    w /= w.sum()
    is_mean = w @ th
    is_se = np.sqrt(w ** 2 @ (th - is_mean) ** 2)  # delta-method SE of the self-normalised estimator
    assert abs(is_mean[1] - prior.mean[1]) > 10 * is_se[1]  # the data matter here
    s = MHSettings(iterations=16_000, burn=0.2, step=(0.005, 0.05, 0.01), adapt=True)
    r = run_chain(lk.evaluate, prior, (0.05, 3.7, 0.2), s, np.random.default_rng(SEED))
    mh_mean = r.draws.mean(0)
    mh_se = np.array([_mcse_mean(r.draws[:, k]) for k in range(3)])
    np.testing.assert_array_less(np.abs(mh_mean - is_mean), 4 * np.sqrt(mh_se ** 2 + is_se ** 2))
