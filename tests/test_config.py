"""The model file: the paper's values, converted to SI once; strict validation with named fields."""

import pytest

from tmd_bayes.config import ConfigError, load_model
from tmd_bayes.physics.structure import MEGA, TONNE


def test_paper_model_values_in_si(paper_model):
    b = paper_model.building
    assert b.n_floors == 10
    assert set(b.masses) == {360 * TONNE}
    assert set(b.stiffnesses) == {650 * MEGA}
    assert set(b.dampings) == {6.2 * MEGA}
    assert paper_model.sigma == 0.2
    ref = paper_model.tmd("reference")
    assert (ref.mass, ref.stiffness, ref.damping) == pytest.approx((108e3, 3.7129e6, 0.197e6))
    assert paper_model.cases["reference"].md_frac == pytest.approx(0.03)
    pap = paper_model.tmd("paper")
    assert pap.mass == pytest.approx(0.0453 * 3600e3)
    assert (pap.stiffness, pap.damping) == pytest.approx((2.7758e6, 0.2124e6))
    assert paper_model.record().name == "elcentro"


BASE = """
[building]
floors = 3
floor_mass_t = 100.0
story_stiffness_MN_per_m = 50.0
story_damping_MNs_per_m = 0.5
"""


def _write(tmp_path, text):
    f = tmp_path / "m.toml"
    f.write_text(text)
    return f


def test_lists_per_floor(tmp_path):
    m = load_model(_write(tmp_path, BASE.replace("floor_mass_t = 100.0", "floor_mass_t = [100, 90, 80]")))
    assert list(m.building.masses) == [100e3, 90e3, 80e3]


@pytest.mark.parametrize("text, message", [
    ("[building\n", "TOML syntax error"),
    ("", "missing section [building]"),
    (BASE + "[bogus]\n", "[bogus]: unknown section"),
    (BASE.replace("floors = 3", "floors = 0"), "[building] floors = 0: must be a positive integer"),
    (BASE.replace("floor_mass_t = 100.0", "floor_mass_t = -1.0"), "[building] floor_mass_t = -1.0: must be > 0"),
    (BASE.replace("floor_mass_t = 100.0", "floor_mass_t = [1, 2]"), "list has 2 values, the building has 3 floors"),
    (BASE.replace("floor_mass_t = 100.0", "floor_mass = 100.0"), "[building] floor_mass_t: missing (required) (found unknown key 'floor_mass': a typo?)"),
    (BASE + "extra_key = 1\n", "[building] extra_key: unknown key"),
    (BASE.replace("floor_mass_t = 100.0\n", ""), "[building] floor_mass_t: missing (required)"),
    (BASE.replace("story_stiffness_MN_per_m = 50.0", "story_stiffness_MN_per_m = 'x'"), "expected a number"),
    (BASE + "[tmd.a]\nmass_t = 1\nstiffness_MN_per_m = 1\n", "[tmd.a] damping_MNs_per_m: missing"),
    (BASE + "[tmd.a]\nmass_t = 1\nmass_fraction = 0.1\nstiffness_MN_per_m = 1\ndamping_MNs_per_m = 0\n",
     "give exactly one of mass_t, mass_fraction"),
    (BASE + "[tmd]\nfloor = 7\n", "[tmd] floor = 7: must be a floor number 1..3"),
    (BASE + "[likelihood]\nsigma_m = 0\n", "[likelihood] sigma_m = 0.0: must be > 0"),
    (BASE + "[likelihood]\nsigma = 0.2\n", "[likelihood] sigma: unknown key"),
    (BASE + "[simulation]\nmethod = 'euler'\n", "[simulation] method = 'euler': must be one of rk4, exact, "
                                                  "newmark, newmark-linear, central-difference, generalized-alpha"),
    (BASE + "[simulation]\nmethod = 'generalized-alpha'\nrho_inf = 1.5\n",
     "[simulation] rho_inf = 1.5: must be in [0, 1]"),
    (BASE + "[record]\nname = 'elcentro'\npath = 'x.csv'\n", "give either name or path, not both"),
    (BASE + "[sampler]\nburn = 1.0\n", "[sampler] burn = 1.0: must be in [0, 1)"),
    (BASE + "[sampler]\niterations = 0\n", "[sampler] iterations = 0: must be >= 1"),
    (BASE + "[sampler]\nchains = -2\n", "[sampler] chains = -2: must be >= 1"),
    (BASE + "[sampler]\nstep = {m_d = 0.0}\n", "[sampler] step.m_d = 0.0: must be > 0"),
    (BASE + "[sampler]\nstep = {md = 0.1}\n", "[sampler] step.md: unknown parameter"),
    (BASE + "[pymc]\ndraw = 10\n", "[pymc] draw: unknown key"),
    (BASE + "[pymc]\ntune = -1\n", "[pymc] tune = -1: must be an integer >= 0"),
])
def test_bad_model_files_name_file_and_field(tmp_path, text, message):
    f = _write(tmp_path, text)
    with pytest.raises(ConfigError) as exc:
        load_model(f)
    assert message in str(exc.value)
    assert str(f) in str(exc.value) and "\n" not in str(exc.value)


def test_missing_model_file(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_model(tmp_path / "nope.toml")


def test_record_path_relative_to_model_file(tmp_path):
    (tmp_path / "r.txt").write_text("0 0\n0.01 0.5\n0.02 0\n")
    m = load_model(_write(tmp_path, BASE + "[record]\npath = 'r.txt'\nunits = 'm/s2'\n"))
    assert m.record().n == 3


def test_unknown_case(paper_model):
    with pytest.raises(ConfigError, match="no TMD case 'best'"):
        paper_model.tmd("best")
