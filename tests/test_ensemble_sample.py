"""``[ensemble]``: sampling the damper over fixed draws of the uncertain building (MH, the NUTS gradient, the
run file, the model-file errors)."""

import arviz as az
import numpy as np
import pytest

from tmd_bayes.cli import main
from tmd_bayes.config import load_model
from tmd_bayes.inference.building_ensemble import (POINTWISE_VAR, EnsembleLikelihood, building_draws, ensemble_for,
                                                   likelihood_for_model)
from tmd_bayes.inference.likelihood import Likelihood
from small_model import START_AND_STEPS, small_model_text, write_small_model

STRUCTURE = """
[structure.stiffness_scale]
family = "lognormal"
mu = 0.0
sigma = 0.15

[structure.mass_scale]
family = "truncnormal"
mu = 1.0
sd = 0.05
lower = 0.0
"""

SAMPLER = "iterations = 300\nburn = 0.25\nchains = 2\nseed = 5\nadapt = true\n" + START_AND_STEPS


def _model(tmp_path, ensemble="[ensemble]\ndraws = 3\nseed = 11\n", structure=STRUCTURE, name="ens.toml"):
    return write_small_model(tmp_path, small_model_text(SAMPLER, extra=structure + ensemble), name=name)


def test_mh_run_file_records_the_ensemble_and_loo_works_over_the_buildings(tmp_path, capsys):
    model = _model(tmp_path)
    out = tmp_path / "run.nc"
    assert main(["sample", str(model), "--out", str(out), "--processes", "1", "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "uncertain building ([ensemble]): the mean log-likelihood over 3 fixed building draws from prior " \
           "(seed 11; stiffness_scale, mass_scale)" in text
    idata = az.from_netcdf(str(out))
    a = idata.posterior.attrs
    assert int(a["ensemble_draws"]) == 3 and int(a["ensemble_seed"]) == 11 and a["ensemble_source"] == "prior"
    m = load_model(model)
    ens = ensemble_for(m)
    np.testing.assert_array_equal(np.asarray(a["ensemble_values"]).reshape(3, 2), ens.draws)
    # the pointwise terms: each building's log-likelihood / S, summing to what the sampler saw
    ll = idata.log_likelihood[POINTWISE_VAR]
    assert ll.dims == ("chain", "draw", "building") and ll.sizes["building"] == 3
    np.testing.assert_allclose(ll.sum("building").values, idata.sample_stats.lp_data.values, rtol=1e-10)
    th = np.stack([idata.posterior[n].values[0, -1] for n in ("m_d", "k_d", "c_d")])
    per, _ = ens.pointwise(th)
    np.testing.assert_allclose(ll.values[0, -1], per / 3, rtol=1e-10)
    loo = az.loo(idata)
    assert loo.n_data_points == 3 and np.isfinite(loo.elpd_loo)


def test_ensemble_value_is_the_mean_of_the_draws_models_and_the_same_seed_gives_the_same_buildings(tmp_path):
    m = load_model(_model(tmp_path))
    ens = likelihood_for_model(m)
    assert isinstance(ens, EnsembleLikelihood) and ens.n_draws == 3
    np.testing.assert_array_equal(ens.draws, building_draws(m.extra["structure"], 3, 11))
    th = np.array([0.04, 3.0, 0.15])
    ref = []
    for x in ens.draws:
        b = m.extra["structure"].building(x)
        ref.append(Likelihood(b, m.record()).evaluate([th[0] * m.building.total_mass / b.total_mass, th[1], th[2]])[0])
    assert ens.evaluate(th)[0] == pytest.approx(np.mean(ref), rel=1e-12)
    v, st = ens.loglike_batch(np.array([th, th * 1.1]))
    assert v[0] == pytest.approx(ens.evaluate(th)[0], rel=1e-10) and list(st) == [0, 0]


def test_a_model_without_the_key_gets_the_plain_likelihood(tmp_path):
    from tmd_bayes.inference.suite import likelihood_for

    m = load_model(_model(tmp_path, ensemble=""))  # [structure] alone does not change sampling
    assert ensemble_for(m) is None and "ensemble" not in m.extra
    a, b = likelihood_for_model(m), likelihood_for(m)
    assert type(a) is type(b) is Likelihood
    th = [0.04, 3.0, 0.15]
    assert a.evaluate(th) == b.evaluate(th)


def test_nuts_gradient_is_the_mean_of_the_draws_gradients_against_finite_differences(tmp_path):
    """The mass-scale draw changes m_d's fraction on each building (the chain rule is part of the check)."""
    from tmd_bayes.inference.pymc_model import LogLikeGradOp

    m = load_model(_model(tmp_path))
    ens = ensemble_for(m)
    th = np.array([0.04, 3.0, 0.15])
    v, g, st = ens.value_and_grad(th)
    assert st == 0 and v == ens.evaluate(th)[0]
    fd = np.empty(3)
    for i in range(3):
        h = 1e-5 * th[i]
        e = np.zeros(3)
        e[i] = h
        fd[i] = (ens.evaluate(th + e)[0] - ens.evaluate(th - e)[0]) / (2 * h)
    assert np.max(np.abs(g - fd) / np.abs(fd)) < 1e-5
    op = LogLikeGradOp(ens)
    ov, og, ost = op.evaluate(th)
    assert ov == v and np.array_equal(og, g) and ost == 0


@pytest.mark.parametrize("ensemble,msg", [
    ("[ensemble]\ndraws = 0\n", "[ensemble] draws = 0: must be between 1 and 4096"),
    ("[ensemble]\ndraws = 2.5\n", "[ensemble] draws: expected int, got 2.5"),
    ("[ensemble]\nseed = -1\n", "[ensemble] seed = -1: must be >= 0"),
    ("[ensemble]\nsamples = 8\n", "[ensemble] samples: unknown key"),
    ("[ensemble]\nfrom = \"missing.nc\"\n", "[ensemble] from = 'missing.nc': no such file"),
])
def test_bad_ensemble_values_exit_2_naming_the_field(tmp_path, capsys, ensemble, msg):
    model = _model(tmp_path, ensemble=ensemble)
    assert main(["sample", str(model), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert msg in err and len(err.strip().splitlines()) == 1


def test_ensemble_needs_structure_and_a_calibration_run(tmp_path, capsys):
    model = _model(tmp_path, structure="")
    assert main(["sample", str(model), "--no-progress"]) == 2
    assert "[ensemble]: needs [structure]" in capsys.readouterr().err
    # from = a run file that is not a calibration run
    idata = az.from_dict(posterior={"stiffness_scale": np.ones((1, 5))})
    idata.posterior.attrs["kind"] = "mh"
    idata.to_netcdf(str(tmp_path / "calib.nc"))
    model = _model(tmp_path, ensemble="[ensemble]\nfrom = \"calib.nc\"\n", name="c.toml")
    assert main(["sample", str(model), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "[ensemble] from = 'calib.nc'" in err and "not a calibration run" in err


@pytest.mark.slow
def test_an_interrupted_ensemble_run_resumes_bit_identical(tmp_path, capsys):
    """SIGTERM during an adapting ensemble run: the checkpoint resumes to the same chains as an uninterrupted
    run (the building draws are rebuilt from the stored model text and seed)."""
    import os
    import signal
    import threading
    import time

    sampler = "iterations = 6000\nburn = 0.3\nchains = 2\nseed = 5\nadapt = true\n" + START_AND_STEPS
    model = write_small_model(tmp_path, small_model_text(sampler, extra=STRUCTURE + "[ensemble]\ndraws = 3\n"))
    run = tmp_path / "run.nc"

    def killer():
        t0 = time.monotonic()
        while not run.exists() and time.monotonic() - t0 < 90:
            time.sleep(0.01)
        os.kill(os.getpid(), signal.SIGTERM)

    t = threading.Thread(target=killer, daemon=True)
    t.start()
    rc = main(["sample", str(model), "--out", str(run), "--processes", "1", "--no-progress", "--checkpoint-every",
               "256", "--checkpoint-seconds", "0"])
    t.join(5)
    assert rc == 143, capsys.readouterr().err
    final, full = tmp_path / "final.nc", tmp_path / "full.nc"
    assert main(["sample", "--resume", str(run), "--out", str(final), "--processes", "1", "--no-progress"]) == 0
    assert main(["sample", str(model), "--out", str(full), "--processes", "1", "--no-progress"]) == 0
    a, b = az.from_netcdf(str(final)), az.from_netcdf(str(full))
    for g in ("posterior", "sample_stats", "log_likelihood"):
        for v in b[g].data_vars:
            np.testing.assert_array_equal(a[g][v].values, b[g][v].values, err_msg=f"{g}.{v}")
    assert a.posterior.attrs["ensemble_values"].tolist() == b.posterior.attrs["ensemble_values"].tolist()
