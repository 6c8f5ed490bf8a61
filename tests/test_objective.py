"""The likelihood on any response quantity: per-quantity σ, the stroke limit, the exact gradient, the model
file's keys, and the samplers with a stroke limit."""

import numpy as np
import pytest

from tmd_bayes.cli import main
from tmd_bayes.config import ConfigError, load_model
from tmd_bayes.inference.gradient import loglike_and_grad
from tmd_bayes.inference.likelihood import STATUS_OK, STATUS_STROKE, Likelihood
from tmd_bayes.inference.objective import Objective, Term
from tmd_bayes.physics.quantities import QUANTITIES
from tmd_bayes.physics.structure import Building
from small_model import START_AND_STEPS, small_model_text, write_small_model

SIGMAS = {"top_displacement": 0.05, "displacement": 0.05, "drift": 0.01, "acceleration": 1.0, "base_shear": 1e7,
          "stroke": 0.1}
THETA = np.array([0.03, 1.9, 0.09])


@pytest.fixture(scope="module")
def nonuniform(elcentro):
    b = Building(np.array([420.0, 380.0, 350.0, 300.0, 260.0]) * 1e3,
                 np.array([800.0, 700.0, 560.0, 480.0, 300.0]) * 1e6,
                 np.array([7.0, 6.0, 5.0, 4.0, 3.0]) * 1e6)
    return b, elcentro.segment(6.0)


@pytest.mark.parametrize("q", QUANTITIES)
def test_gradient_of_each_quantity_matches_finite_differences(nonuniform, q):
    b, rec = nonuniform
    ratio = q == "drift"
    obj = Objective((Term(q, 0.004 if ratio else SIGMAS[q], ratio=ratio),),
                    story_heights=(4.5, 3.8, 3.6, 3.6, 3.4) if ratio else None)
    L = Likelihood(b, rec, 0.2, tmd_floor=3, engine="dense", objective=obj)
    ll, g, st = loglike_and_grad(L, THETA)
    assert st == STATUS_OK and ll == pytest.approx(L(THETA), rel=1e-12)
    fd = np.empty(3)
    for j in range(3):
        h = 1e-5 * THETA[j]
        e = np.zeros(3)
        e[j] = h
        fd[j] = (L(THETA + e) - L(THETA - e)) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=1e-6)


def test_multi_quantity_misfit_is_the_sum_of_its_terms_on_every_engine(nonuniform):
    b, rec = nonuniform
    terms = (Term("drift", 0.01), Term("acceleration", 1.5), Term("stroke", 0.2))
    parts = [Likelihood(b, rec, 0.2, 3, engine="reference", objective=Objective((t,))).evaluate(THETA)[0] for t in terms]
    for engine in ("reference", "dense", "fast"):
        L = Likelihood(b, rec, 0.2, 3, engine=engine, objective=Objective(terms))
        assert L.evaluate(THETA)[0] == pytest.approx(sum(parts), rel=1e-10)
    # by hand: -sum y^2 / (2 sigma^2) over every story and floor
    ref = Likelihood(b, rec, 0.2, 3, engine="reference")
    by_hand = sum(-np.sum(ref.quantity(THETA, t.quantity)[0] ** 2) / (2 * t.sigma ** 2) for t in terms)
    assert sum(parts) == pytest.approx(by_hand, rel=1e-12)
    # the paper's objective, written as a one-term list, is the paper's likelihood
    paper = Likelihood(b, rec, 0.2, 3)
    listed = Likelihood(b, rec, 0.2, 3, objective=Objective((Term("top_displacement", 0.2),), stroke_limit=10.0))
    assert not listed.is_paper and listed(THETA) == pytest.approx(paper(THETA), rel=1e-10)


def test_stroke_limit_is_a_status_and_the_gradient_is_zero_there(nonuniform):
    b, rec = nonuniform
    free = Likelihood(b, rec, 0.2, 3)
    s = free.peak_stroke(THETA)
    assert s > 0
    tight = Likelihood(b, rec, 0.2, 3, objective=Objective((Term("top_displacement", 0.2),), stroke_limit=0.9 * s))
    loose = Likelihood(b, rec, 0.2, 3, objective=Objective((Term("top_displacement", 0.2),), stroke_limit=1.1 * s))
    assert tight.evaluate(THETA) == (-np.inf, STATUS_STROKE)
    assert loose.evaluate(THETA)[1] == STATUS_OK
    ll, st = tight.loglike_batch(np.array([THETA, THETA * [1, 1, 3]]))
    assert st[0] == STATUS_STROKE and ll[0] == -np.inf
    llg, g, stg = loglike_and_grad(tight, THETA)
    assert stg == STATUS_STROKE and llg == -np.inf and np.all(g == 0)


LIKELIHOOD_OK = """
[likelihood]
quantity = ["drift", "acceleration", "base_shear"]
stroke_limit_m = 0.5

[likelihood.drift]
sigma_ratio = 0.002

[likelihood.acceleration]
sigma_m_per_s2 = 1.5

[likelihood.base_shear]
sigma_MN = 20.0
"""


def test_model_file_keys(tmp_path):
    text = small_model_text("", extra=LIKELIHOOD_OK).replace("floors = 3\n", "floors = 3\nstory_height_m = [4.0, 3.5, 3.5]\n")
    m = load_model(write_small_model(tmp_path, text))
    o = m.objective
    assert o.quantities == ("drift", "acceleration", "base_shear") and o.stroke_limit == 0.5
    assert o.terms[0].ratio and o.terms[0].sigma == 0.002 and o.terms[2].sigma == 20e6
    assert m.story_heights == (4.0, 3.5, 3.5)
    assert Likelihood.from_model(m).objective == o


@pytest.mark.parametrize("likelihood, message", [
    ('quantity = ["drift"]\n', "missing section [likelihood.drift] (its σ: sigma_m or sigma_ratio)"),
    ('quantity = "drfit"\n', "[likelihood] quantity: unknown quantity 'drfit'"),
    ('quantity = ["drift"]\nsigma_m = 0.1\n[likelihood.drift]\nsigma_m = 0.01\n', "[likelihood] sigma_m: with quantity"),
    ('quantity = ["drift"]\n[likelihood.drift]\nsigma_ratio = 0.01\n', "needs [building] story_height_m"),
    ('quantity = ["acceleration"]\n[likelihood.acceleration]\nsigma_m = 1.0\n',
     "[likelihood.acceleration] sigma_m_per_s2: missing (required) (found unknown key 'sigma_m')"),
    ('quantity = ["drift"]\n[likelihood.drift]\nsigma_m = 0.01\n[likelihood.stroke]\nsigma_m = 0.1\n',
     "[likelihood.stroke]: 'stroke' is not in [likelihood] quantity"),
    ('stroke_limit_m = -1\n', "[likelihood] stroke_limit_m = -1.0: must be > 0"),
])
def test_model_file_errors_name_the_key(tmp_path, likelihood, message):
    path = write_small_model(tmp_path, small_model_text("", extra="\n[likelihood]\n" + likelihood))
    with pytest.raises(ConfigError) as e:
        load_model(path)
    assert message in str(e.value) and "\n" not in str(e.value)


def _stroke_model(tmp_path, limit, start_kd=3.0):
    sampler = ("iterations = 1500\nburn = 0.2\nchains = 2\nseed = 5\n"
               + START_AND_STEPS.replace("k_d = 3.0", f"k_d = {start_kd}"))
    lk = f"\n[likelihood]\nsigma_m = 0.2\nstroke_limit_m = {limit}\n"
    return write_small_model(tmp_path, small_model_text(sampler, extra=lk))


def test_mh_with_a_stroke_limit_keeps_every_draw_within_it(tmp_path, capsys):
    import arviz as az

    model = load_model(_stroke_model(tmp_path, 0.08))
    free = Likelihood(model.building, model.record(), 0.2)
    s0 = free.peak_stroke(model.sampler.initial)
    assert s0 < 0.08  # the start is inside
    out = tmp_path / "run.nc"
    assert main(["sample", model.path, "--out", str(out), "--processes", "1", "--no-progress"]) == 0
    text = capsys.readouterr().out
    idata = az.from_netcdf(str(out))
    draws = np.stack([idata.posterior[n].values.ravel() for n in ("m_d", "k_d", "c_d")], axis=1)
    strokes = np.array([free.peak_stroke(t) for t in np.unique(draws, axis=0)])  # every distinct kept draw
    assert np.all(strokes <= 0.08)
    n_hit = int(idata.posterior.attrs["n_stroke_limit"])
    assert n_hit > 0 and f"{n_hit} over the stroke limit" in text
    assert "peak stroke <= 0.08 m" in text  # the objective is announced


def test_a_start_beyond_the_stroke_limit_is_one_clear_line(tmp_path, capsys):
    path = _stroke_model(tmp_path, 0.01)
    model = load_model(path)
    s0 = Likelihood(model.building, model.record(), 0.2).peak_stroke(model.sampler.initial)
    for sampler in ("mh", "nuts"):
        assert main(["sample", str(path), "--sampler", sampler, "--no-progress"]) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err
        assert f"peak damper stroke {s0:.4g} m" in err and "stroke_limit_m = 0.01" in err


def test_comfort_model_loads_and_its_start_is_within_the_stroke_limit():
    from pathlib import Path

    m = load_model(Path(__file__).parents[1] / "models" / "paper_10story_comfort.toml")
    o = m.objective
    assert o.quantities == ("drift", "acceleration") and o.terms[0].ratio and o.stroke_limit == 0.25
    L = Likelihood.from_model(m)
    assert L.evaluate(m.sampler.initial)[1] == STATUS_OK and L.peak_stroke(m.sampler.initial) < 0.25
    # the literature TMD breaks the limit under El Centro (0.285 m): the limit binds
    assert L.evaluate(m.cases["reference"].theta)[1] == STATUS_STROKE


@pytest.mark.parametrize("method", ["exact", "newmark"])
def test_other_integrators_give_the_same_objective_on_every_engine(nonuniform, method):
    b, rec = nonuniform
    obj = Objective((Term("drift", 0.01), Term("acceleration", 1.5)), stroke_limit=1.0)
    vals = [Likelihood(b, rec.segment(3.0), 0.2, 3, engine=e, method=method, objective=obj).evaluate(THETA)
            for e in ("reference", "dense")]
    assert vals[0][1] == vals[1][1] == STATUS_OK and vals[0][0] == pytest.approx(vals[1][0], rel=1e-10)


def test_nuts_with_a_stroke_limit_never_draws_beyond_it(tmp_path):
    """NUTS meets the wall (log L = -inf) inside a trajectory as a divergence: no draw lies beyond it."""
    from tmd_bayes.inference.pymc_run import sample_pymc

    p = write_small_model(tmp_path, small_model_text(
        "seed = 3\n" + START_AND_STEPS, extra="\n[likelihood]\nsigma_m = 0.05\nstroke_limit_m = 0.08\n"))
    m = load_model(p)
    free = Likelihood(m.building, m.record(), 0.05)
    idata = sample_pymc(m, sampler="nuts", chains=1, draws=150, tune=150, seed=3, cores=1, progress=False)
    post = np.stack([idata.posterior[k].values.ravel() for k in ("m_d", "k_d", "c_d")], 1)
    strokes = np.array([free.peak_stroke(x) for x in np.unique(post, axis=0)])
    assert strokes.max() <= 0.08
    assert int(idata.posterior.attrs["n_stroke_limit"]) > 0  # it did hit the wall
