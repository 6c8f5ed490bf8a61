"""Sampling with several dampers (tmd_bayes.inference.multi, sample on [dampers])."""

import math

import numpy as np
import pytest

from tmd_bayes.cli import main
from tmd_bayes.config import load_model_text
from tmd_bayes.inference.likelihood import STATUS_OK, STATUS_OUT_OF_SUPPORT
from tmd_bayes.inference.multi import (MultiLikelihood, MultiPrior, initial_theta, masses_of, parameter_names,
                                       prior_from_model, share_fractions, shares)
from tmd_bayes.inference.priors import JointPrior
from tmd_bayes.physics.integrators import rk4_reference
from tmd_bayes.physics.structure import TMD, Building, state_space

from test_multi import BASE, TWO, independent_matrices

PRIORS = """
[priors.m_d]
family = "truncnormal"
mu = 0.015
sd = 0.01
[priors.k_d]
family = "truncnormal"
mu = 1.85
sd = 0.75
[priors.c_d]
family = "truncnormal"
mu = 0.1
sd = 0.05
[sampler]
iterations = 300
burn = 0.2
chains = 1
seed = 5
step = { m_d = 0.002, k_d = 0.05, c_d = 0.01 }
initial = { m_d = 0.015, k_d = 1.8, c_d = 0.1 }
"""


def _model(tmp_path, settings="mass_budget = 0.03"):
    text = TWO.format(settings=settings, fa=10) + PRIORS
    p = tmp_path / "m.toml"
    p.write_text(text)
    return p, load_model_text(text, p, dampers_ok=True)


@pytest.mark.parametrize("budget", [None, 0.03])
def test_likelihood_is_the_top_displacement_misfit_of_the_reference_loop(elcentro, budget):
    b = Building.paper()
    rec = elcentro.segment(6.0)
    lk = MultiLikelihood(b, rec, (10, 7), 0.2, 1, budget)
    m = np.array([0.012, 0.018])
    kd, cd = np.array([1.7, 2.1]), np.array([0.09, 0.12])
    theta = np.column_stack([m, kd, cd]).ravel() if budget is None else \
        np.concatenate([share_fractions(m / m.sum()), np.column_stack([kd, cd]).ravel()])
    if budget is not None:
        m = m / m.sum() * budget
    ll, st = lk.evaluate(theta)
    assert st == STATUS_OK
    tm = tuple(TMD(mi * b.total_mass, ki * 1e6, ci * 1e6, f) for mi, ki, ci, f in zip(m, kd, cd, (10, 7)))
    A, B = state_space(*independent_matrices(b, tm))
    y = rk4_reference(A, B, rec.acc, rec.dt)[:, 9]
    assert ll == pytest.approx(-np.dot(y, y) / (2 * 0.2 ** 2), rel=1e-10)
    np.testing.assert_allclose(masses_of(theta, 2, budget), m, rtol=1e-14)
    bad = theta.copy()
    bad[-1] = -0.1
    assert lk.evaluate(bad) == (-math.inf, STATUS_OUT_OF_SUPPORT)


def test_stick_breaking_shares_round_trip_and_beta_fractions_are_dirichlet():
    s = np.array([0.2, 0.5, 0.1, 0.2])
    np.testing.assert_allclose(shares(share_fractions(s)), s, rtol=1e-14)
    rng = np.random.default_rng(3)
    K, a, n = 4, 1.5, 40000
    v = np.column_stack([rng.beta(a, (K - 1 - i) * a, n) for i in range(K - 1)])
    S = np.array([shares(r) for r in v])
    # Dirichlet(a, ..., a): mean 1/K, variance (K - 1) / (K^2 (K a + 1)), covariance -1 / (K^2 (K a + 1))
    var = (K - 1) / (K ** 2 * (K * a + 1))
    np.testing.assert_allclose(S.mean(axis=0), 1 / K, atol=4 * math.sqrt(var / n))
    np.testing.assert_allclose(S.var(axis=0), var, rtol=0.05)
    np.testing.assert_allclose(np.cov(S.T)[0, 1], -1 / (K ** 2 * (K * a + 1)), rtol=0.1)


def test_prior_is_each_dampers_prior(tmp_path):
    _, m = _model(tmp_path, settings="")
    pr = prior_from_model(m)
    jp = JointPrior.from_config(m.dampers.dampers[0].priors)
    th = np.array([0.01, 1.5, 0.08, 0.02, 2.0, 0.1])
    assert pr.logpdf(th) == pytest.approx(jp.logpdf(th[:3]) + jp.logpdf(th[3:]), rel=1e-14)
    assert parameter_names(m.dampers) == ("m_d_a", "k_d_a", "c_d_a", "m_d_b", "k_d_b", "c_d_b")
    _, mb = _model(tmp_path)
    prb = prior_from_model(mb)
    assert parameter_names(mb.dampers) == ("v_1", "k_d_a", "c_d_a", "k_d_b", "c_d_b")
    thb = np.array([0.3, 1.5, 0.08, 2.0, 0.1])
    from scipy.stats import beta

    want = beta.logpdf(0.3, 1, 1) + sum(jp.priors[p].logpdf1(x) for p, x in
                                        (("k_d", 1.5), ("c_d", 0.08), ("k_d", 2.0), ("c_d", 0.1)))
    assert prb.logpdf(thb) == pytest.approx(want, rel=1e-14)
    assert prb.logpdf(np.array([1.2, 1.5, 0.08, 2.0, 0.1])) == -math.inf
    assert isinstance(prb, MultiPrior) and initial_theta(mb.dampers)[0] == pytest.approx(0.5)


@pytest.mark.slow
def test_sample_command_with_two_dampers(tmp_path, capsys):
    import arviz as az

    p, _ = _model(tmp_path)
    out = tmp_path / "run.nc"
    assert main(["sample", str(p), "--no-progress", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "2 dampers on floors 10, 8 (5 parameters: v_1, k_d_a, c_d_a, k_d_b, c_d_b)" in text
    assert "NOT CONVERGED" in text.split("posterior-mean design")[0]  # 300 iterations: said first
    idata = az.from_netcdf(out)
    assert set(idata.posterior.data_vars) >= {"v_1", "k_d_a", "c_d_b", "m_d_a", "m_d_b"}
    tot = idata.posterior["m_d_a"].values + idata.posterior["m_d_b"].values
    np.testing.assert_allclose(tot, 0.03, rtol=1e-12)


@pytest.mark.parametrize("extra,msg", [(["--sampler", "nuts", "--until-converged", "--budget", "0"],
                                        "--budget 0: must be >= 1"),
                                       (["--scheduler", "tcp://127.0.0.1:1"], "--scheduler: not available"),
                                       (["--init", "prior"], "--init prior")])
def test_sample_bad_options_with_several_dampers_exit_2(tmp_path, capsys, extra, msg):
    p, _ = _model(tmp_path)
    assert main(["sample", str(p), "--no-progress", *extra]) == 2
    assert msg in capsys.readouterr().err


def test_sample_with_no_damper_is_an_error(tmp_path, capsys):
    p = tmp_path / "m.toml"
    p.write_text(BASE + "[dampers]\nmass_budget = 0.03\n" + PRIORS)
    assert main(["sample", str(p), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "[dampers] has no damper" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("budget,floors", [(None, (10, 7)), pytest.param(0.03, (10, 7), marks=pytest.mark.slow),
                                           pytest.param(None, (9, 9, 4), marks=pytest.mark.slow), (0.03, (3, 10, 6))])
def test_exact_gradient_for_every_damper_parameter_against_finite_differences(elcentro, budget, floors):
    from tmd_bayes.inference.multi_gradient import loglike_and_grad_multi

    b = Building.paper()
    rec = elcentro.segment(5.0)
    K = len(floors)
    lk = MultiLikelihood(b, rec, floors, 0.05, 1, budget)
    rng = np.random.default_rng(K + (budget is not None))
    m = rng.uniform(0.008, 0.02, K)
    kd, cd = rng.uniform(1.2, 2.5, K), rng.uniform(0.05, 0.15, K)
    theta = np.column_stack([m, kd, cd]).ravel() if budget is None else \
        np.concatenate([share_fractions(m), np.column_stack([kd, cd]).ravel()])
    ll, g, st = loglike_and_grad_multi(lk, theta)
    assert st == STATUS_OK and g.shape == theta.shape
    assert ll == pytest.approx(lk.evaluate(theta)[0], rel=1e-10)  # the dense adjoint's forward = the fast path
    for j in range(theta.size):
        h = 1e-5 * abs(theta[j])
        e = np.zeros_like(theta)
        e[j] = h
        fd = (lk.evaluate(theta + e)[0] - lk.evaluate(theta - e)[0]) / (2 * h)
        assert g[j] == pytest.approx(fd, rel=2e-5, abs=1e-6 * np.abs(g).max()), j
