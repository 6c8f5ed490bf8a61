"""Priors on the building ([structure] in the model file): parsing, errors, the building of a draw."""

import numpy as np
import pytest

from tmd_bayes.config import ConfigError, load_model, load_model_text
from tmd_bayes.inference.structure_prior import SCALE_NAMES

BASE = """
[building]
floors = 3
floor_mass_t = 360.0
story_stiffness_MN_per_m = 650.0
story_damping_MNs_per_m = 6.2
"""


def test_shipped_calibration_model():
    m = load_model("models/paper_10story_calibration.toml")
    sp = m.extra["structure"]
    assert sp.names[:2] == ("stiffness_scale[1]", "stiffness_scale[2]")
    assert sp.names[-1] == "damping_scale" and sp.ndim == 11
    assert m.extra["calibration"]["noise"].family == "halfnormal"
    x = np.ones(11)
    x[2], x[-1] = 0.7, 2.0
    b = sp.building(x)
    np.testing.assert_allclose(b.stiffnesses / 650e6, [1, 1, 0.7, 1, 1, 1, 1, 1, 1, 1])
    np.testing.assert_allclose(b.dampings, 12.4e6)
    np.testing.assert_allclose(b.masses, 360e3)


def test_global_multipliers_and_derivative_factors():
    text = BASE + """
[structure.stiffness_scale]
family = "lognormal"
mu = 0.0
sigma = 0.15
[structure.mass_scale]
family = "truncnormal"
mu = 1.0
sd = 0.05
"""
    sp = load_model_text(text, "m.toml").extra["structure"]
    assert sp.names == ("stiffness_scale", "mass_scale")  # SCALE_NAMES order, whatever the file's order
    b = sp.building([0.9, 1.1])
    np.testing.assert_allclose(b.stiffnesses, 0.9 * 650e6)
    np.testing.assert_allclose(b.masses, 1.1 * 360e3)
    F = sp.derivative_factors([0.9, 1.1])
    # relative derivatives: d k / d s_k = k / s_k
    np.testing.assert_allclose(F["stiffnesses"][0], 1 / 0.9)
    np.testing.assert_allclose(F["masses"][1], 1 / 1.1)
    assert not F["dampings"].any()
    draws = sp.sample(np.random.default_rng(3), 2000)
    assert draws.shape == (2000, 2)
    assert abs(np.std(np.log(draws[:, 0])) - 0.15) < 0.01
    assert set(SCALE_NAMES) == {"stiffness_scale", "damping_scale", "mass_scale"}


@pytest.mark.parametrize("extra, msg", [
    ('[structure.stiffnes_scale]\nfamily = "lognormal"\nmu = 0.0\nsigma = 0.1\n', "unknown building parameter"),
    ('[structure.stiffness_scale]\nfamily = "lognormal"\nmu = 0.0\nsigma = -1.0\n', "sigma = -1.0: must be > 0"),
    ('[structure.stiffness_scale]\nfamily = "lognormal"\nmu = 0.0\nsigma = 0.1\nper_story = 1\n', "per_story"),
    ('[structure.stiffness_scale]\nmu = 0.0\nsigma = 0.1\n', "family: missing"),
    ('[structure.damping_scale]\nfamily = "truncnormal"\nmu = 1.0\nsd = 0.1\nlower = -1.0\n', "must be > 0"),
    ('[calibration.noise_sigma_m_per_s2]\nfamily = "halfnormal"\nsd = 0.1\n', "noise_sigma_m_per_s2"),
    ('[calibration]\nnoise = 1\n', "[calibration] noise: unknown key"),
])
def test_bad_structure_sections(extra, msg):
    with pytest.raises(ConfigError, match="m.toml") as e:
        load_model_text(BASE + extra, "m.toml")
    assert msg in str(e.value)
