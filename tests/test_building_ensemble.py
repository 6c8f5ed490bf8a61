"""The damper objective averaged over building draws (common random numbers)."""

import dataclasses

import numpy as np
import pytest

from tmd_bayes.config import load_model_text
from tmd_bayes.errors import UserError
from tmd_bayes.inference.building_ensemble import (DEFAULT_DRAWS, EnsembleLikelihood, building_draws,
                                                   draws_from_run)
from tmd_bayes.inference.likelihood import Likelihood
from tmd_bayes.physics.records import named_record

TEXT = """
[building]
floors = 4
floor_mass_t = 360.0
story_stiffness_MN_per_m = 650.0
story_damping_MNs_per_m = 6.2
[structure.stiffness_scale]
family = "lognormal"
mu = 0.0
sigma = 0.15
per_story = true
[structure.mass_scale]
family = "truncnormal"
mu = 1.0
sd = 0.05
"""


def _model():
    m = load_model_text(TEXT, "m.toml")
    return dataclasses.replace(m, record_spec={"name": "elcentro"}), m.extra["structure"]


def test_mean_over_fixed_draws_is_the_mean_of_independent_likelihoods():
    m, sp = _model()
    draws = building_draws(sp, 5, seed=3)
    np.testing.assert_array_equal(draws, building_draws(sp, 5, seed=3))  # same seed, same buildings
    assert not np.array_equal(draws, building_draws(sp, 5, seed=4))
    ens = EnsembleLikelihood(m, sp, draws)
    rec = named_record("elcentro")
    theta = np.array([0.03, 1.2, 0.06])
    ref = []
    for x in draws:
        b = sp.building(x)
        frac = theta[0] * m.building.total_mass / b.total_mass  # the same damper in kg on every draw
        ref.append(Likelihood(b, rec).evaluate([frac, theta[1], theta[2]])[0])
        assert ens.members[len(ref) - 1].tmd([frac, theta[1], theta[2]]).mass == pytest.approx(
            theta[0] * m.building.total_mass)
    v, st = ens.evaluate(theta)
    assert st == 0 and v == pytest.approx(np.mean(ref), rel=1e-12)
    # common random numbers: the draws do not move with θ
    ens.evaluate(theta * 1.1)
    np.testing.assert_array_equal(ens.draws, draws)
    assert DEFAULT_DRAWS == 32


def test_draws_from_a_calibration_run(tmp_path):
    import arviz as az

    from tmd_bayes.inference.runfile import save_run

    m, sp = _model()
    rng = np.random.default_rng(0)
    post = {"stiffness_scale": 1 + 0.01 * rng.standard_normal((2, 50, 4)), "mass_scale": np.ones((2, 50))}
    idata = az.from_dict(posterior=post, dims={"stiffness_scale": ["story"]})
    idata.posterior.attrs["kind"] = "calibration"
    save_run(idata, tmp_path / "c.nc")
    d = draws_from_run(sp, tmp_path / "c.nc", 10, seed=1)
    assert d.shape == (10, 5)
    flat = post["stiffness_scale"].reshape(100, 4)
    assert all(any(np.array_equal(row[:4], f) for f in flat) for row in d)
    idata.posterior.attrs["kind"] = "mh"
    save_run(idata, tmp_path / "s.nc")
    with pytest.raises(UserError, match="not a calibration run"):
        draws_from_run(sp, tmp_path / "s.nc", 10, seed=1)
