"""The PyMC side: the black-box Ops, the model builder, sample_pymc and agreement with the hand-written MH."""

import pickle

import arviz as az
import numpy as np
import pytensor
import pytensor.tensor as pt
import pytest

from tmd_bayes.errors import UsageError
from tmd_bayes.inference.gradient import loglike_and_grad
from tmd_bayes.inference.likelihood import STATUS_OK, STATUS_OUT_OF_SUPPORT, STATUS_UNSTABLE, Likelihood
from tmd_bayes.inference.priors import JointPrior, make_prior, paper_priors
from tmd_bayes.inference.pymc_model import LogLikeGradOp, LogLikeOp, StatusCounter, build_model, initial_values
from tmd_bayes.inference.pymc_run import sample_pymc
from tmd_bayes.inference.runfile import load_run, save_run
from tmd_bayes.physics.structure import Building

SEED = 20231205
UNSTABLE = [0.001, 3.0, 5.0]        # 3.6 t damper with 5 MN s/m: h c/m >> 2.78
POINTS = [[0.0453, 2.7758, 0.2124], [0.03, 3.0, 0.12], [0.08, 5.5, 0.02], [0.012, 1.1, 0.33]]


@pytest.fixture(scope="module")
def short_like(paper_model):
    """The paper building on the first 3 s of El Centro (cheap, same physics)."""
    return Likelihood(paper_model.building, paper_model.record().segment(3.0), paper_model.sigma)


@pytest.fixture(scope="module")
def tiny_like(paper_model):
    """A 3-story building, 2.5 s of El Centro and σ = 0.01 m: a cheap problem the data shape."""
    return Likelihood(Building.uniform(3, 360e3, 650e6, 6.2e6), paper_model.record().segment(2.5), 0.01)


def _f(op):
    x = pt.dvector("x")
    return pytensor.function([x], op(x))


def test_ops_equal_the_plain_loglike(short_like):
    f_val = _f(LogLikeOp(short_like))
    f_grad = _f(LogLikeGradOp(short_like))
    for th in POINTS + [UNSTABLE, [0.0, 3.0, 0.2]]:
        ref, st = short_like.evaluate(th)
        v = f_val(np.array(th, dtype=float))
        ll, g = f_grad(np.array(th, dtype=float))
        assert float(v) == ref and float(ll) == ref
        _, g_ref, _ = loglike_and_grad(short_like, th)
        np.testing.assert_allclose(g, g_ref, rtol=1e-12, atol=0)
        assert np.all(np.isfinite(g))
        if st != STATUS_OK:
            assert np.array_equal(g, np.zeros(3))


def test_verify_grad(short_like):
    op = LogLikeGradOp(short_like)
    rng = np.random.default_rng(SEED)
    # pytensor's one-sided differences with its default float64 tolerances (1e-4); the 1e-6
    # central-difference check is in test_gradient.py
    for th in POINTS[:3]:
        pytensor.gradient.verify_grad(lambda t: op(t)[0], [np.array(th)], rng=rng)


def test_pytensor_grad_is_zero_not_nan_where_rk4_unstable(short_like):
    op = LogLikeGradOp(short_like)
    x = pt.dvector("x")
    ll = op(x)[0]
    f = pytensor.function([x], [ll, pytensor.grad(ll, x)])
    v, g = f(np.array(UNSTABLE))
    assert v == -np.inf and np.array_equal(g, np.zeros(3))
    v, g = f(np.array(POINTS[0]))
    np.testing.assert_allclose(g, loglike_and_grad(short_like, POINTS[0])[1], rtol=1e-12)


def test_memo_counter_and_pickle(short_like, tmp_path):
    counter = StatusCounter(tmp_path)
    op = LogLikeGradOp(short_like, memo_size=2, counter=counter)
    a = op.evaluate(POINTS[0])
    b = op.evaluate(POINTS[0])
    assert op.memo_hits == 1 and counter.calls == 1 and a[0] == b[0]
    op.evaluate(UNSTABLE)
    op.evaluate([-1.0, 1.0, 1.0])
    op.evaluate(POINTS[0])        # evicted by the two above (memo_size 2): evaluated again
    assert counter.calls == 4
    assert counter.collect() == {STATUS_OUT_OF_SUPPORT: 1, STATUS_UNSTABLE: 1, 3: 0, 4: 0}
    clone = pickle.loads(pickle.dumps(op))
    assert clone.memo_hits == 0 and len(clone._memo) == 0 and clone.counter.calls == 0
    assert clone.counter.folder == str(tmp_path)
    c = clone.evaluate(POINTS[0])
    assert c[0] == a[0] and np.array_equal(c[1], a[1])


def _value_point(model, theta):
    """θ (paper units) -> the model's value-variable point (transformed space)."""
    point = {}
    for v, x in zip(model.value_vars, theta):
        rv = model.values_to_rvs[v]
        tr = model.rvs_to_transforms[rv]
        x = np.float64(x)  # a Python 5.5 would become a float32 pytensor constant
        point[v.name] = np.asarray(x if tr is None else tr.forward(x, *rv.owner.inputs).eval())
    return point


PRIOR_SETS = {
    "paper": paper_priors(),
    "others": JointPrior({"m_d": make_prior("uniform", lower=0.005, upper=0.15),
                          "k_d": make_prior("lognormal", mu=1.2, sigma=0.5),
                          "c_d": make_prior("gamma", alpha=2.0, beta=10.0)}),
    "eq4_halfnormal_bounded": JointPrior({"m_d": make_prior("eq4_literal", mu=0.05, sigma=0.03),
                                          "k_d": make_prior("truncnormal", mu=3.7, sd=1.5, lower=0.5, upper=9.0),
                                          "c_d": make_prior("halfnormal", sigma=0.2)}),
}


@pytest.mark.parametrize("name", list(PRIOR_SETS))
def test_compile_logp_equals_prior_plus_likelihood(paper_model, short_like, name):
    prior = PRIOR_SETS[name]
    model = build_model(paper_model, likelihood=short_like, prior=prior, gradient=False)
    logp = model.compile_logp(jacobian=False)
    for th in POINTS:
        expected = prior.logpdf(th) + short_like(th)
        # PyMC's truncated-normal normaliser differs from scipy's log_ndtr by a few 1e-9
        assert logp(_value_point(model, th)) == pytest.approx(expected, rel=0, abs=1e-7)


def test_initial_values_come_from_the_toml(paper_model):
    assert initial_values(paper_model) == dict(zip(("m_d", "k_d", "c_d"), paper_model.sampler.initial))


def test_unknown_sampler_is_a_usage_error(paper_model, short_like):
    with pytest.raises(UsageError, match="--sampler hmc: unknown"):
        sample_pymc(paper_model, sampler="hmc", likelihood=short_like)


def _check_layout(idata, sampler, chains, draws):
    post, ss = idata.posterior, idata.sample_stats
    for n in ("m_d", "k_d", "c_d"):
        assert post[n].shape == (chains, draws) and post[n].attrs["units"]
    for n in ("accepted", "lp_data", "log_prior", "lp", "status"):
        assert ss[n].shape == (chains, draws), n
    assert ss["accepted"].dtype == bool and ss["status"].dtype == np.int8
    np.testing.assert_allclose(ss["lp"], ss["lp_data"] + ss["log_prior"])
    assert np.all(np.isfinite(ss["lp_data"]))
    for key in ("model_toml", "seed", "sampler", "tmd_bayes_version", "record_sha256", "n_unstable",
                "n_nonfinite", "n_out_of_support", "created", "chains", "iterations", "burn"):
        assert key in post.attrs, key
    assert post.attrs["sampler"] == sampler


def test_two_chains_in_two_processes_and_run_file(paper_model, tiny_like, tmp_path):
    idata = sample_pymc(paper_model, sampler="demetropolisz", chains=2, draws=150, tune=150, seed=SEED, cores=2,
                        likelihood=tiny_like, progress=False)
    _check_layout(idata, "demetropolisz", 2, 150)
    # the per-draw log-likelihood is the plain likelihood at the draw
    th = np.stack([idata.posterior[n].values for n in ("m_d", "k_d", "c_d")], -1)
    np.testing.assert_allclose(idata.sample_stats.lp_data.values[1, -1], tiny_like(th[1, -1]), rtol=1e-12)
    path = save_run(idata, tmp_path / "run.nc")
    back = az.from_netcdf(str(path))
    np.testing.assert_array_equal(back.posterior.k_d.values, idata.posterior.k_d.values)
    assert load_run(path).posterior.attrs["sampler"] == "demetropolisz"
    # same seed, one process: the same chains
    again = sample_pymc(paper_model, sampler="demetropolisz", chains=2, draws=150, tune=150, seed=SEED, cores=1,
                        likelihood=tiny_like, progress=False)
    np.testing.assert_array_equal(again.posterior.k_d.values, idata.posterior.k_d.values)


def test_smc_run_writes_netcdf(paper_model, tiny_like, tmp_path):
    idata = sample_pymc(paper_model, sampler="smc", chains=2, draws=200, seed=SEED, cores=1, likelihood=tiny_like,
                        progress=False)
    _check_layout(idata, "smc", 2, 200)
    assert "smc_beta" in idata.sample_stats and idata.sample_stats.smc_beta.dtype == float
    save_run(idata, tmp_path / "smc.nc")
    beta = az.from_netcdf(str(tmp_path / "smc.nc")).sample_stats.smc_beta.values
    assert np.all(np.nanmax(beta, axis=1) == 1.0)  # every chain tempered up to the posterior


def test_nuts_and_hand_written_mh_agree(paper_model, tiny_like):
    from tmd_bayes.inference.mh import sample_mh

    nuts = sample_pymc(paper_model, sampler="nuts", chains=2, draws=1200, tune=500, seed=SEED, cores=1,
                       likelihood=tiny_like, progress=False)
    mh = sample_mh(paper_model, likelihood=tiny_like, chains=2, iterations=12000, burn=0.2, seed=SEED,
                   adapt=True, progress=False, processes=1)
    names = ["m_d", "k_d", "c_d"]
    a = az.summary(nuts, var_names=names, round_to="none")
    b = az.summary(mh, var_names=names, round_to="none")
    assert (a["r_hat"] < 1.01).all() and (b["r_hat"] < 1.01).all(), (a, b)
    z = (a["mean"] - b["mean"]).abs() / np.sqrt(a["mcse_mean"] ** 2 + b["mcse_mean"] ** 2)
    assert (z < 4).all(), (a, b, z)
    # the data moved the posterior away from the prior in at least one parameter
    prior_mean = paper_priors().mean
    assert np.max(np.abs(b["mean"].values - prior_mean) / b["sd"].values) > 0.5
    assert int(nuts.sample_stats.diverging.sum()) < 20


def test_compare_samplers_tables_and_bad_sampler_name(capsys):
    from tmd_bayes.workflows.compare_samplers import SamplerRun, ess_table, main, summary_table

    rng = np.random.default_rng(SEED)
    post = {"m_d": 0.04 + 0.01 * rng.standard_normal((2, 2000)), "k_d": 5.0 + rng.standard_normal((2, 2000)),
            "c_d": 0.27 + 0.08 * rng.standard_normal((2, 2000))}
    idata = az.from_dict(posterior=post, sample_stats={"diverging": np.zeros((2, 2000), dtype=bool)})
    run = SamplerRun("nuts", idata, 10.0, "test")
    table = ess_table([run]).splitlines()
    fields = table[2].split()
    ess = [float(x) for x in fields[3:6]]
    assert fields[0] == "nuts" and int(fields[1]) == 2000
    assert all(3000 < e < 5500 for e in ess)             # iid draws: ESS ≈ 4000
    assert float(fields[6]) == pytest.approx(min(ess) / 10.0, abs=0.1)
    assert float(fields[7]) < 1.01 and int(fields[8]) == 0
    summ = summary_table([run])
    assert "m_d:" in summ and f"{post['k_d'].mean():9.4f}" in summ
    ref = summary_table([run], ("grid", np.array([0.04, 5.0, 0.27]), np.array([0.01, 1.0, 0.08])))
    z = [float(line.split("z vs grid")[1]) for line in ref.splitlines() if "z vs grid" in line]
    assert len(z) == 3 and all(abs(v) < 4 for v in z)   # iid draws around the reference means
    assert main(["--samplers", "nuts,hmc"]) == 2
    assert "--samplers hmc: unknown" in capsys.readouterr().err


def test_pymc_table_of_the_model_file(tmp_path, paper_model):
    from tmd_bayes.config import ConfigError, load_model
    from tmd_bayes.inference.pymc_run import pymc_defaults

    assert pymc_defaults(paper_model) == {"draws": 1000, "tune": 1000}
    good = tmp_path / "good.toml"
    good.write_text(paper_model.text + "\n[pymc]\ndraws = 400\ntune = 0\n")
    assert pymc_defaults(load_model(good)) == {"draws": 400, "tune": 0}
    for body, msg in (("drawz = 4", r"\[pymc\] drawz: unknown key"), ("draws = 0", r"\[pymc\] draws = 0: must be"),
                      ("tune = 1.5", r"\[pymc\] tune = 1.5: must be")):
        bad = tmp_path / "bad.toml"
        bad.write_text(paper_model.text + f"\n[pymc]\n{body}\n")
        with pytest.raises(ConfigError, match=msg):
            pymc_defaults(load_model(bad))
