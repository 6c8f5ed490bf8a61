"""Prior families: normalisation, agreement with scipy.stats, sampling, validation, model-file errors."""

import math

import numpy as np
import pytest
from scipy import integrate, stats

from tmd_bayes.config import ConfigError, load_model, default_model_path
from tmd_bayes.inference.priors import (PRIORS, Eq4Literal, JointPrior, PriorError, TruncNormal, make_prior, paper_priors)

SEED = 20240611

CASES = [
    ("truncnormal", dict(mu=3.7, sd=1.5)),
    ("truncnormal", dict(mu=0.05, sd=0.03, lower=0.01, upper=0.2)),
    ("truncnormal", dict(mu=-2.0, sd=0.5)),           # mean far below the bound: the tail formula
    ("truncnormal", dict(mu=40.0, sd=1.0, lower=0.0, upper=1.0)),  # 39 sd away: log_ndtr tails
    ("uniform", dict(lower=0.5, upper=4.0)),
    ("lognormal", dict(mu=math.log(3.0), sigma=0.4)),
    ("halfnormal", dict(sigma=0.2)),
    ("gamma", dict(alpha=2.5, beta=4.0)),
    ("gamma", dict(alpha=0.7, beta=1.0)),
    ("eq4_literal", dict(mu=0.197, sigma=0.10)),
]
IDS = [f"{f}-{i}" for i, (f, _) in enumerate(CASES)]


def test_registry_names():
    assert set(PRIORS) == {"truncnormal", "uniform", "lognormal", "halfnormal", "gamma", "eq4_literal"}


@pytest.mark.parametrize("family,params", CASES, ids=IDS)
def test_density_integrates_to_one(family, params):
    p = make_prior(family, **params)
    lo, hi = p.support
    dist = p.to_scipy()
    # split at the bulk so quad sees the peak
    a, b = max(lo, dist.ppf(1e-12)), min(hi, dist.ppf(1 - 1e-12))
    total = 0.0
    edges = [lo, a, *np.linspace(a, b, 9)[1:-1], b, hi]
    for x0, x1 in zip(edges[:-1], edges[1:]):
        if x1 - x0 > 1e-9 * (b - a):  # (skip slivers holding ~1e-12 of the mass)
            total += integrate.quad(lambda x: math.exp(p.logpdf1(x)), x0, x1, limit=200, epsabs=1e-13)[0]
    assert total == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("family,params", CASES, ids=IDS)
def test_logpdf_matches_scipy_and_is_minus_inf_outside(family, params):
    p = make_prior(family, **params)
    dist = p.to_scipy()
    x = dist.ppf(np.linspace(0.01, 0.99, 25))
    np.testing.assert_allclose(p.logpdf(x), dist.logpdf(x), rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose([p.logpdf1(float(v)) for v in x], dist.logpdf(x), rtol=1e-10, atol=1e-10)
    lo, hi = p.support
    outside = [lo - 1.0] + ([hi + 1.0] if math.isfinite(hi) else [])
    assert np.all(p.logpdf(np.array(outside)) == -np.inf)
    assert all(p.logpdf1(v) == -math.inf for v in outside)
    assert p.logpdf(np.zeros((2, 3))).shape == (2, 3)


@pytest.mark.parametrize("family,params", CASES, ids=IDS)
def test_sample_matches_scipy_ks_and_mean(family, params):
    p = make_prior(family, **params)
    x = p.sample(np.random.default_rng(SEED), 4000)
    assert x.shape == (4000,)
    lo, hi = p.support
    assert np.all((x >= lo) & (x <= hi))
    assert stats.kstest(x, p.to_scipy().cdf).pvalue > 1e-3
    sd = p.to_scipy().std()
    assert abs(x.mean() - p.mean) < 5 * sd / math.sqrt(x.size)
    # same rng seed -> same draws
    np.testing.assert_array_equal(x, p.sample(np.random.default_rng(SEED), 4000))


def test_eq4_literal_is_truncnormal_with_sqrt2_sigma_and_paper_offset():
    e = Eq4Literal(mu=3.7, sigma=1.5)
    t = TruncNormal(3.7, math.sqrt(2) * 1.5, 0.0)
    x = np.linspace(0.0, 12.0, 50)
    np.testing.assert_allclose(e.logpdf(x), t.logpdf(x), rtol=1e-12)
    # the printed formula: (2 pi sigma)^-1/2 exp(-(x-mu)^2/(2 sigma)^2)
    printed = -0.5 * np.log(2 * np.pi * 1.5) - (x - 3.7) ** 2 / (2 * 1.5) ** 2
    np.testing.assert_allclose(e.logpdf_paper(x), printed, rtol=1e-12)
    assert np.all(e.logpdf(np.array([-0.1])) == -np.inf)


def test_paper_priors_table_I():
    jp = paper_priors()
    assert jp.names == ("m_d", "k_d", "c_d")
    want = {"m_d": (0.05, 0.03), "k_d": (3.7, 1.5), "c_d": (0.197, 0.10)}
    for n, (mu, sd) in want.items():
        p = jp.priors[n]
        assert p.family == "truncnormal" and p.params == {"mu": mu, "sd": sd, "lower": 0.0, "upper": math.inf}


def test_joint_prior_logpdf_batch_sample():
    jp = paper_priors()
    th = np.array([[0.03, 3.0, 0.12], [0.05, 3.7, 0.2], [-0.01, 3.0, 0.1], [0.05, 3.0, 0.0]])
    ref = sum(stats.truncnorm((0 - m) / s, np.inf, loc=m, scale=s).logpdf(th[:, i])
              for i, (m, s) in enumerate([(0.05, 0.03), (3.7, 1.5), (0.197, 0.10)]))
    np.testing.assert_allclose(jp.logpdf_batch(th), ref)
    assert [jp.logpdf(t) for t in th[:2]] == pytest.approx(list(ref[:2]), rel=1e-12)
    assert jp.logpdf(th[2]) == -math.inf
    s = jp.sample(np.random.default_rng(1), 7)
    assert s.shape == (7, 3) and np.all(s >= 0)
    np.testing.assert_array_equal(jp.support, [[0, np.inf]] * 3)


def test_joint_prior_from_config_and_default():
    jp = JointPrior.from_config({"k_d": {"family": "uniform", "lower": 1, "upper": 5},
                                 "m_d": {"family": "halfnormal", "sigma": 0.05},
                                 "c_d": {"family": "gamma", "alpha": 2, "beta": 10}})
    assert jp.names == ("m_d", "k_d", "c_d")
    assert [p.family for p in jp.priors.values()] == ["halfnormal", "uniform", "gamma"]
    assert JointPrior.from_config({}).describe() == paper_priors().describe()


@pytest.mark.parametrize("family,params,msg", [
    ("truncnormal", dict(mu=1.0, sd=-1.0), "sd = -1.0: must be > 0"),
    ("truncnormal", dict(mu=1.0, sd=0.0), "sd = 0.0: must be > 0"),
    ("truncnormal", dict(mu=1.0, sd=1.0, lower=2.0, upper=1.0), "lower = 2.0: must be < upper"),
    ("truncnormal", dict(mu=1.0, sigma=1.0), "sigma: unknown parameter for truncnormal (known: mu, sd, lower, upper)"),
    ("truncnormal", dict(mu=1.0), "sd: missing (required for truncnormal)"),
    ("uniform", dict(lower=3.0, upper=3.0), "lower = 3.0: must be < upper"),
    ("uniform", dict(lower=0.0, upper=math.inf), "upper = inf: must be finite"),
    ("lognormal", dict(mu=0.0, sigma=-0.1), "sigma = -0.1: must be > 0"),
    ("halfnormal", dict(sigma="big"), "sigma: expected a number, got 'big'"),
    ("gamma", dict(alpha=0.0, beta=1.0), "alpha = 0.0: must be > 0"),
    ("gamma", dict(alpha=1.0, beta=True), "beta: expected a number, got True"),
    ("eq4_literal", dict(mu=1.0, sigma=float("nan")), "sigma = nan: must be a number, not NaN"),
    ("normal", dict(mu=1.0, sd=1.0), "family = 'normal': unknown prior family (known: truncnormal, uniform"),
])
def test_invalid_priors_are_clear_errors(family, params, msg):
    with pytest.raises(PriorError) as ei:
        make_prior(family, **params)
    assert msg in str(ei.value)


def _model_with(tmp_path, prior_text):
    text = default_model_path().read_text()
    start = text.index("[priors.k_d]")
    end = text.index("[priors.c_d]")
    p = tmp_path / "m.toml"
    p.write_text(text[:start] + prior_text + "\n" + text[end:])
    return p


@pytest.mark.parametrize("prior_text,msg", [
    ('[priors.k_d]\nfamily = "truncnormal"\nmu = 3.7\nsd = -1\n', "[priors.k_d] sd = -1.0: must be > 0"),
    ('[priors.k_d]\nfamily = "truncnormal"\nmu = 3.7\nsigma = 1.5\n', "[priors.k_d] sigma: unknown parameter"),
    ('[priors.k_d]\nfamily = "cauchy"\nmu = 3.7\n', "[priors.k_d] family = 'cauchy': unknown prior family"),
    ('[priors.k_d]\nmu = 3.7\n', "[priors.k_d] family: missing (required)"),
    ('[priors.k_d]\nfamily = "uniform"\nlower = 5.0\nupper = 1.0\n', "[priors.k_d] lower = 5.0: must be < upper"),
])
def test_model_file_prior_errors_name_file_and_section(tmp_path, prior_text, msg):
    p = _model_with(tmp_path, prior_text)
    with pytest.raises(ConfigError) as ei:
        load_model(p)
    assert str(ei.value).startswith(f"{p}: ")
    assert msg in str(ei.value)


def test_model_file_other_family_accepted(tmp_path):
    p = _model_with(tmp_path, '[priors.k_d]\nfamily = "lognormal"\nmu = 1.0\nsigma = 0.5\n')
    m = load_model(p)
    assert m.priors["k_d"] == {"family": "lognormal", "mu": 1.0, "sigma": 0.5}
    assert JointPrior.from_config(m.priors).priors["k_d"].family == "lognormal"


def test_default_model_has_table_I_priors():
    m = load_model()
    assert JointPrior.from_config(m.priors).describe() == paper_priors().describe()
    s = m.sampler
    assert (s.iterations, s.burn, s.thin, s.initial, s.step) == (100_000, 0.1, 1, (0.03, 3.0, 0.12), (0.005,) * 3)
    assert m.sigma == 0.2
