"""Simulation-based calibration of the MH sampler; the data likelihood it needs."""

import numpy as np
import pytest
from scipy import stats

from tmd_bayes.inference.likelihood import STATUS_OK, STATUS_OUT_OF_SUPPORT, Likelihood
from tmd_bayes.inference.priors import paper_priors
from tmd_bayes.inference.sbc import (DataLikelihood, SBCResult, SBCSettings, cheap_problem, rank_histogram_figure, run_sbc,
                           simulate_data)

SEED = 20231205
ALPHA = 0.01  # the stated level of the chi-square uniformity test, per parameter


@pytest.fixture(scope="module")
def problem(elcentro):
    return cheap_problem(elcentro)  # 3 stories, first 4 s of El Centro


def test_cheap_problem_is_a_three_story_building_on_four_seconds(problem):
    assert problem.building.n_floors == 3
    assert problem.record.n == 201 and problem.record.dt == 0.02


def test_data_likelihood_with_zero_data_is_the_paper_misfit(problem):
    L = Likelihood(problem.building, problem.record, sigma=0.05)
    lik = DataLikelihood(problem, np.zeros(problem.record.n), 0.05)
    for theta in [(0.05, 3.7, 0.197), (0.02, 6.0, 0.05)]:
        assert lik(theta) == pytest.approx(L(theta), rel=1e-12)
    assert lik.evaluate((-0.1, 3.7, 0.2)) == (-np.inf, STATUS_OUT_OF_SUPPORT)


def test_data_likelihood_peaks_at_noise_free_data_and_batches(problem):
    theta = np.array([0.04, 4.0, 0.15])
    y, st = problem.top_response(theta)
    assert st == STATUS_OK
    lik = DataLikelihood(problem, y, 0.002)
    assert lik(theta) == pytest.approx(0.0, abs=1e-20)
    others = theta + np.array([[0.005, 0, 0], [0, 0.3, 0], [0, 0, 0.02]])
    ll, status = lik.loglike_batch(np.vstack([theta, others, [[0.04, -1.0, 0.1]]]))
    assert status.tolist() == [0, 0, 0, 0, STATUS_OUT_OF_SUPPORT]
    assert np.all(ll[1:4] < ll[0]) and ll[4] == -np.inf
    np.testing.assert_allclose(ll[:4], [lik(t) for t in np.vstack([theta, others])], rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="samples"):
        DataLikelihood(problem, y[:-1], 0.002)
    with pytest.raises(ValueError, match="sigma"):
        DataLikelihood(problem, y, 0.0)


def test_simulated_data_is_the_response_plus_noise_of_sd_sigma(problem):
    theta = (0.04, 4.0, 0.15)
    y, _ = problem.top_response(theta)
    a, _ = simulate_data(problem, theta, 0.002, np.random.default_rng(SEED))
    b, _ = simulate_data(problem, theta, 0.002, np.random.default_rng(SEED))
    np.testing.assert_array_equal(a, b)
    r = (a - y) / 0.002
    assert stats.kstest(r, "norm").pvalue > 0.001
    assert simulate_data(problem, (0.0, 1.0, 1.0), 0.002, np.random.default_rng(0)) == (None, STATUS_OUT_OF_SUPPORT)


def test_settings_give_exactly_burn_and_draws():
    for burn, draws, thin in [(2000, 19, 50), (7, 9, 3), (0, 4, 1)]:
        s = SBCSettings(burn=burn, draws=draws, thin=thin, bins=5, adapt=burn > 0)
        m = s.mh_settings()
        assert m.n_burn == burn and m.n_keep == draws and m.iterations == burn + draws * thin
    with pytest.raises(ValueError, match="divisible"):
        SBCSettings(draws=20, bins=5)
    with pytest.raises(ValueError, match="start"):
        SBCSettings(start="middle")


def test_rank_histogram_and_chi2_on_known_ranks():
    ranks = np.column_stack([np.arange(100) % 20, np.zeros(100, int)])  # uniform on 0..19; all zero
    r = SBCResult(ranks, 19, np.zeros((100, 2)), np.zeros(100), ("a", "b"), SBCSettings())
    h = r.histogram()
    assert h.tolist() == [[20] * 5, [100, 0, 0, 0, 0]]
    stat, p = r.chi2()
    assert stat[0] == 0.0 and p[0] == pytest.approx(1.0)
    assert stat[1] == pytest.approx(400.0) and p[1] < 1e-80
    assert not r.passed(ALPHA)
    assert r.histogram(bins=2).tolist()[0] == [50, 50]
    fig = rank_histogram_figure(r)
    assert len(fig.axes) == 2


def test_same_seed_same_ranks(problem):
    s = SBCSettings(replicates=3, draws=4, thin=2, burn=600, bins=5)
    a = run_sbc(problem, paper_priors(), s, seed=3)
    b = run_sbc(problem, paper_priors(), s, seed=3)
    np.testing.assert_array_equal(a.ranks, b.ranks)
    np.testing.assert_array_equal(a.thetas, b.thetas)
    assert a.ranks.shape == (3, 3) and a.ranks.min() >= 0 and a.ranks.max() <= 4
    c = run_sbc(problem, paper_priors(), s, seed=4)
    assert not np.array_equal(a.thetas, c.thetas)


def test_sbc_ranks_of_the_mh_sampler_are_uniform(problem):
    # 100 replicates, L = 19 draws thinned by 50 after 2000 adaptive burn-in iterations, data noise 2 mm
    r = run_sbc(problem, paper_priors(), SBCSettings(replicates=100), seed=SEED)
    stat, p = r.chi2()
    assert r.passed(ALPHA), (r.histogram(), p)
    assert np.median(r.acceptance) > 0.15
    # the data are informative, so the test has teeth (sampling the prior would pass trivially): moving
    # m_d by a third of its prior sd costs more than one unit of log-likelihood
    theta = np.array([0.04, 4.0, 0.15])
    lik = DataLikelihood(problem, problem.top_response(theta)[0], r.settings.sigma)
    assert lik(theta + [0.01, 0.0, 0.0]) < -1.0


def test_sbc_rejects_an_overconfident_sampler(problem):
    # negative control: the sampler assumes half the data noise -> too narrow posteriors -> U-shaped ranks
    s = SBCSettings(replicates=60, thin=20, burn=1000, sigma_fit=0.001)
    r = run_sbc(problem, paper_priors(), s, seed=SEED)
    _, p = r.chi2()
    assert np.min(p) < ALPHA, p
    h = r.histogram()
    assert np.all(h[:, 0] + h[:, -1] > h[:, 2] * 2)
