"""Grid posterior: normalisation, convergence, bounds, the paper problem, files and the CLI."""

import arviz as az
import numpy as np
import pytest
from scipy import stats

from tmd_bayes.cli import main
from tmd_bayes.inference.grid import (convergence_check, extend_bounds, fit_bounds, grid_from_log_density, grid_posterior,
                            load_grid, posterior_bounds, save_grid)
from tmd_bayes.inference.likelihood import Likelihood
from tmd_bayes.inference.mh import MHSettings, run_chain
from tmd_bayes.inference.priors import paper_priors

SEED = 20231205

MU = np.array([1.0, 2.0, 3.0])
SD = np.array([0.5, 1.0, 0.2])
CORR = np.array([[1.0, 0.6, -0.3], [0.6, 1.0, 0.2], [-0.3, 0.2, 1.0]])
COV = CORR * np.outer(SD, SD)


def gauss_batch(thetas):
    d = thetas - MU
    return -0.5 * np.einsum("bi,ij,bj->b", d, np.linalg.inv(COV), d), np.zeros(len(thetas), np.int8)


def halfgauss_batch(thetas):
    """Independent truncated normals on x >= 0 (a kink-free density cut at the support)."""
    t = np.asarray(thetas)
    ld = np.sum(-0.5 * ((t - 0.3) / 1.0) ** 2, axis=1)
    return np.where(np.all(t >= 0, axis=1), ld, -np.inf), np.zeros(len(t), np.int8)


def test_marginals_are_normalised_and_match_a_correlated_gaussian():
    box = np.column_stack([MU - 8 * SD, MU + 8 * SD])
    g = grid_from_log_density(gauss_batch, box, (40, 44, 36))
    assert g.shape == (40, 44, 36)
    assert g.mass.sum() == pytest.approx(1.0, abs=1e-12)
    for i in range(3):
        dens = g.marginal(i)
        assert np.sum(dens) * g.spacing[i] == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(dens, stats.norm(MU[i], SD[i]).pdf(g.centers[i]), atol=1e-6 / SD[i])
    np.testing.assert_allclose(g.means, MU, atol=1e-8)
    np.testing.assert_allclose(g.sds, SD, rtol=1e-6)
    p2 = g.marginal2(0, 1)
    assert p2.shape == (40, 44) and g.marginal2(1, 0).shape == (44, 40)
    assert p2.sum() * g.spacing[0] * g.spacing[1] == pytest.approx(1.0, abs=1e-12)
    xx, yy = np.meshgrid(g.centers[0], g.centers[1], indexing="ij")
    cov = np.sum(p2 * (xx - MU[0]) * (yy - MU[1])) * g.spacing[0] * g.spacing[1]
    assert cov == pytest.approx(COV[0, 1], rel=1e-6)
    assert np.all(np.abs(g.mode - MU) <= g.spacing / 2 + 1e-12)
    assert np.all(g.edge_mass < 1e-12)


def test_grid_moments_converge_at_second_order_on_a_truncated_density():
    ref = stats.truncnorm(-0.3, np.inf, loc=0.3, scale=1.0)
    box = np.array([[0.0, 8.0]] * 3)
    errs = []
    for n in (8, 16, 32):
        g = grid_from_log_density(halfgauss_batch, box, n, lower_is_support=[True] * 3)
        errs.append(np.max(np.abs(g.means - ref.mean())))
        assert g.edge_mass[:, 0].tolist() == [0.0, 0.0, 0.0]  # the support boundary cuts nothing
    r1, r2 = errs[0] / errs[1], errs[1] / errs[2]
    assert 3.0 < r1 < 5.0 and 3.0 < r2 < 5.0, errs  # midpoint rule: error ~ h^2
    chk = convergence_check(lambda n: grid_from_log_density(halfgauss_batch, box, n, lower_is_support=[True] * 3),
                            32, tol=0.01)
    assert chk.passed and np.all(chk.dmean < 0.01)
    assert not convergence_check(lambda n: grid_from_log_density(halfgauss_batch, box, n), 4, tol=1e-3).passed


def test_extend_bounds_widens_a_box_that_cuts_the_mass():
    box = np.column_stack([MU - 1 * SD, MU + 2 * SD])
    g = grid_from_log_density(gauss_batch, box, 16)
    assert np.all(g.edge_mass > 1e-3)
    b, history = extend_bounds(gauss_batch, box, [False] * 3, edge_tol=1e-6)
    assert len(history) > 1
    assert np.all(b[:, 0] < MU - 4 * SD) and np.all(b[:, 1] > MU + 4 * SD)
    assert np.all(grid_from_log_density(gauss_batch, b, 32).edge_mass < 1e-6)


def test_fit_bounds_shrinks_a_box_far_too_wide_and_stops_at_the_support():
    wide = np.column_stack([MU - 100 * SD, MU + 100 * SD])
    support = np.array([[0.0, np.inf], [-np.inf, np.inf], [-np.inf, np.inf]])
    wide[0, 0] = 0.0
    b = fit_bounds(gauss_batch, wide, support, edge_tol=1e-6)
    assert b[0, 0] == 0.0  # 2 sd below the mean: the support boundary, kept
    assert np.all(b[:, 1] > MU + 5 * SD) and np.all(b[:, 1] < MU + 10 * SD)
    assert np.all(b[1:, 0] < MU[1:] - 5 * SD[1:]) and np.all(b[1:, 0] > MU[1:] - 10 * SD[1:])
    g = grid_from_log_density(gauss_batch, b, 48, lower_is_support=[True, False, False])
    assert np.all(g.edge_mass < 1e-6)
    big = np.column_stack([MU - 12 * SD, MU + 12 * SD])
    big[0, 0] = 0.0
    ref = grid_from_log_density(gauss_batch, big, 80)  # the same density cut at x = 0, on a huge box
    assert np.all(np.abs(g.means - ref.means) < 0.01 * SD), (g.means, ref.means)
    np.testing.assert_allclose(g.sds, ref.sds, rtol=0.01)


def test_bad_grid_arguments():
    with pytest.raises(ValueError, match="upper > lower"):
        grid_from_log_density(gauss_batch, [[1, 0], [0, 1], [0, 1]], 4)
    with pytest.raises(ValueError, match="at least 2 cells"):
        grid_from_log_density(gauss_batch, [[0, 1]] * 3, (4, 1, 4))
    with pytest.raises(ValueError, match="even"):
        convergence_check(lambda n: None, 5)


@pytest.fixture(scope="module")
def short_problem(paper_model, elcentro):
    return Likelihood(paper_model.building, elcentro.segment(3.0), paper_model.sigma), paper_priors()


def test_paper_grid_holds_prior_times_likelihood(paper_model, short_problem):
    L, prior = short_problem
    box = np.array([[0.0, 0.12], [0.0, 10.0], [0.0, 0.6]])
    g = grid_posterior(paper_model, (6, 8, 6), box, likelihood=L, prior=prior)
    assert g.lower_is_support.tolist() == [True, True, True]
    assert g.status_counts() == {"ok": 6 * 8 * 6}
    idx = (2, 5, 1)
    theta = [c[k] for c, k in zip(g.centers, idx)]
    assert g.log_likelihood[idx] == pytest.approx(L(theta), rel=1e-12)
    assert g.log_prior[idx] == pytest.approx(prior.logpdf(theta), rel=1e-12)
    assert g.log_density[idx] == pytest.approx(L(theta) + prior.logpdf(theta), rel=1e-12)
    for i in range(3):
        assert np.sum(g.marginal(i)) * g.spacing[i] == pytest.approx(1.0, abs=1e-12)
    assert g.attrs["record_samples"] == L.record.n


@pytest.fixture(scope="module")
def segment_grid(paper_model, elcentro):
    """The paper problem on the first 5 s of El Centro: likelihood, prior, fitted box, a converged grid."""
    L = Likelihood(paper_model.building, elcentro.segment(5.0), paper_model.sigma)
    prior = paper_priors()
    box = posterior_bounds(paper_model, likelihood=L, prior=prior, n_pilot=12)
    chk = convergence_check(lambda n: grid_posterior(paper_model, n, box, likelihood=L, prior=prior), 32, tol=0.01)
    return L, prior, box, chk


def test_paper_grid_converges_and_holds_its_mass(segment_grid):
    _, _, box, chk = segment_grid
    assert chk.passed, (chk.dmean, chk.dsd)  # 16 -> 32 cells per axis: means and sds move < 0.01 sd
    g = chk.fine
    assert np.all(g.edge_mass < 1e-6)
    assert g.status_counts() == {"ok": 32 ** 3}
    assert np.all(box[:, 0] == 0.0)  # the posterior reaches down to the support boundary on every axis
    for i in range(3):
        assert np.sum(g.marginal(i)) * g.spacing[i] == pytest.approx(1.0, abs=1e-12)
    # the likelihood moves the posterior off the prior: k_d up, m_d tighter
    assert g.means[1] > 3.7 + 1.0 and g.sds[0] < 0.6 * 0.03


def test_mh_posterior_means_lie_within_4_mcse_of_the_grid_means(segment_grid):
    L, prior, _, chk = segment_grid
    g = chk.fine
    settings = MHSettings(iterations=20_000, burn=0.1, step=(0.01, 0.5, 0.05), adapt=True)
    seeds = np.random.SeedSequence(SEED).spawn(2)
    chains = [run_chain(L.evaluate, prior, (0.03, 3.0, 0.12), settings, np.random.Generator(np.random.PCG64(ss)))
              for ss in seeds]
    draws = np.stack([c.draws for c in chains])  # (chain, draw, 3)
    ds = az.convert_to_dataset({n: draws[..., i] for i, n in enumerate(g.names)})
    mcse = np.array([float(az.mcse(ds, method="mean")[n]) for n in g.names])
    ess = np.array([float(az.ess(ds)[n]) for n in g.names])
    assert np.all(ess > 400), ess
    mean = draws.reshape(-1, 3).mean(axis=0)
    # grid error (< 0.01 sd, checked above) is far below the MCSE; 4 MCSE bounds the Monte Carlo error
    assert np.all(np.abs(mean - g.means) < 4 * mcse + 0.01 * g.sds), (mean, g.means, mcse)
    sd = draws.reshape(-1, 3).std(axis=0)
    np.testing.assert_allclose(sd, g.sds, rtol=0.15)


@pytest.mark.parametrize("sampler", ["nuts", "nutpie"])
def test_nuts_posterior_means_lie_within_4_mcse_of_the_grid_means(paper_model, segment_grid, sampler):
    """PyMC's NUTS and nutpie's (the same PyMC model and Op) against the grid's exact means."""
    from tmd_bayes.inference.pymc_run import nutpie_version, sample_pymc

    if sampler == "nutpie" and nutpie_version() is None:
        pytest.skip("nutpie is not installed (pip install nutpie; .ci/run installs it with the test extra)")
    L, _, _, chk = segment_grid
    g = chk.fine
    idata = sample_pymc(paper_model, sampler=sampler, chains=2, draws=300, tune=300, seed=SEED, cores=1,
                        likelihood=L, progress=False)
    summ = az.summary(idata, var_names=list(g.names), stat_focus="mean")
    assert np.all(summ["ess_bulk"].to_numpy() > 100), summ
    mcse = summ["mcse_mean"].to_numpy()
    mean = np.array([float(idata.posterior[n].mean()) for n in g.names])
    assert np.all(np.abs(mean - g.means) < 4 * mcse + 0.01 * g.sds), (mean, g.means, mcse)


def test_grid_files_round_trip(tmp_path, paper_model, short_problem):
    L, prior = short_problem
    g = grid_posterior(paper_model, 4, [[0.01, 0.1], [1.0, 8.0], [0.05, 0.5]], likelihood=L, prior=prior)
    for name in ("g.nc", "g.npz"):
        save_grid(g, tmp_path / name, attrs={"note": "x"})
        h = load_grid(tmp_path / name)
        np.testing.assert_array_equal(h.log_density, g.log_density)
        np.testing.assert_array_equal(h.status, g.status)
        for a, b in zip(h.edges, g.edges):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_allclose(h.means, g.means, rtol=1e-14)
        assert h.attrs["note"] == "x" and h.names == g.names
        assert h.lower_is_support.tolist() == [False, False, False]


def test_grid_cli_prints_means_mode_and_the_convergence_check(tmp_path, capsys):
    out = tmp_path / "grid.npz"
    assert main(["grid", "--n", "8", "--pilot", "6", "--t-end", "1.0", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    for word in ("m_d", "k_d", "c_d", "grid mode", "convergence", "tolerance", "edges: ok"):
        assert word in text
    assert out.exists() and load_grid(out).shape == (8, 8, 8)


@pytest.mark.parametrize("argv, msg", [(["--n", "7"], "--n 7"), (["--tol", "0"], "--tol 0"),
                                       (["--out", "x.txt"], "--out x.txt"), (["--t-end", "0.001"], "--t-end"),
                                       (["--pilot", "2"], "--pilot 2")])
def test_grid_cli_rejects_bad_options(argv, msg, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["grid", *argv]) == 2
    assert msg in capsys.readouterr().err
