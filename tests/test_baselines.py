"""Classical tunings, the first-mode reduction, the H2 norm and optimum, the deterministic optima."""

import numpy as np
import pytest
import scipy.integrate

from tmd_bayes.design.baselines import (DESIGN_NAMES, classical_tmd, den_hartog, first_mode, h2_norm2, h2_optimum,
                                 map_estimate, misfit_optimum, warburton)
from tmd_bayes.cli import main
from tmd_bayes.inference.likelihood import Likelihood
from tmd_bayes.physics.structure import MEGA, TMD, Building, assemble, state_space


def test_den_hartog_textbook_values():
    f, zeta = den_hartog(0.05)
    assert f == pytest.approx(0.9524, abs=5e-5)
    assert zeta == pytest.approx(0.1273, abs=5e-5)
    f, zeta = den_hartog(np.array([0.01, 0.1]))
    np.testing.assert_allclose(f, [1 / 1.01, 1 / 1.1])
    np.testing.assert_allclose(zeta, np.sqrt(3 * np.array([0.01, 0.1]) / (8 * np.array([1.01, 1.1]) ** 3)))


def test_warburton_values_and_limits():
    f, zeta = warburton(0.05)
    assert f == pytest.approx(np.sqrt(0.975) / 1.05, rel=1e-14)
    assert zeta == pytest.approx(np.sqrt(0.05 * 0.9875 / (4 * 1.05 * 0.975)), rel=1e-14)
    f, zeta = warburton(1e-8)  # light damper: tuned to the structure, barely damped
    assert f == pytest.approx(1.0, abs=1e-7) and zeta == pytest.approx(np.sqrt(1e-8) / 2, rel=1e-6)
    with pytest.raises(ValueError, match="mu"):
        warburton(-0.1)
    with pytest.raises(ValueError, match="mu"):
        den_hartog(0.0)


def test_first_mode_of_an_sdof_is_the_mass_and_sqrt_k_over_m():
    b = Building.uniform(1, 2.0e5, 8.0e7, 1.0e5)
    mode = first_mode(b)
    assert mode.modal_mass == pytest.approx(2.0e5, rel=1e-12)
    assert mode.omega == pytest.approx(np.sqrt(8.0e7 / 2.0e5), rel=1e-12)


def test_first_mode_of_the_uniform_shear_building_matches_the_closed_form():
    # fixed base, free top, n equal floors: omega_1 = 2 sqrt(k/m) sin(pi / (2 (2n + 1))),
    # phi_j = sin((2 j - 1) ... ) -> phi_j = sin(j pi / (2n + 1)) for the first mode
    n, m, k = 10, 360e3, 650e6
    b = Building.paper()
    mode = first_mode(b)
    assert mode.omega == pytest.approx(2 * np.sqrt(k / m) * np.sin(np.pi / (2 * (2 * n + 1))), rel=1e-10)
    phi = np.sin(np.arange(1, n + 1) * np.pi / (2 * n + 1))
    phi = phi / phi[-1]
    np.testing.assert_allclose(mode.shape, phi, rtol=1e-9)
    assert mode.modal_mass == pytest.approx(m * np.sum(phi ** 2), rel=1e-10)
    # scaled at floor 5 instead of the top: M1 grows by (phi_top / phi_5)^2
    mode5 = first_mode(b, floor=5)
    assert mode5.modal_mass == pytest.approx(mode.modal_mass / phi[4] ** 2, rel=1e-10)


def test_classical_tmd_converts_ratios_to_stiffness_and_damping():
    b = Building.paper()
    mode = first_mode(b)
    for rule, fn in (("den_hartog", den_hartog), ("warburton", warburton)):
        t = classical_tmd(b, 108e3, rule)
        f, zeta = fn(108e3 / mode.modal_mass)
        wd = np.sqrt(t.stiffness / t.mass)
        assert wd / mode.omega == pytest.approx(f, rel=1e-12)
        assert t.damping / (2 * t.mass * wd) == pytest.approx(zeta, rel=1e-12)
    with pytest.raises(ValueError, match="unknown rule"):
        classical_tmd(b, 108e3, "nope")


def test_h2_norm_matches_the_frequency_domain_integral():
    b = Building.paper()
    tmd = TMD(108e3, 3.7129e6, 0.197e6)
    A, B = state_space(*assemble(b, tmd))
    top = b.n_floors - 1
    lam, V = np.linalg.eig(A)
    c = np.linalg.solve(V, B)  # modal residues: H(iw) = sum_j V[top, j] c_j / (i w - lam_j)

    def h2(w):
        return np.abs(np.sum(V[top] * c / (1j * w - lam))) ** 2

    peaks = np.sort(np.abs(lam.imag))
    pts = [p for p in peaks if p < 200]
    val = 2 * scipy.integrate.quad(h2, 0, 200, points=pts, limit=400, epsabs=0, epsrel=1e-10)[0]
    val += 2 * scipy.integrate.quad(h2, 200, np.inf, epsabs=0, epsrel=1e-10)[0]
    assert h2_norm2(b, tmd) == pytest.approx(val / (2 * np.pi), rel=1e-7)


def test_h2_optimum_of_an_undamped_sdof_is_warburtons_optimum():
    # Warburton's closed form IS the H2 optimum of an undamped main mass under base acceleration
    w1 = 10.0
    b = Building.uniform(1, 1000.0, 1000.0 * w1 ** 2, 0.0)
    for mu in (0.01, 0.05, 0.2):
        r = h2_optimum(b, mu * 1000.0)
        md, k, c = r.theta[0] * b.total_mass, r.theta[1] * MEGA, r.theta[2] * MEGA
        wd = np.sqrt(k / md)
        f, zeta = warburton(mu)
        assert wd / w1 == pytest.approx(f, rel=1e-6)
        assert c / (2 * md * wd) == pytest.approx(zeta, rel=1e-5)


def _log_gradient(fun, x, h=1e-4):
    return np.array([(fun(x + h * e) - fun(x - h * e)) / (2 * h) for e in np.eye(x.size)])


def test_h2_optimum_is_a_true_minimum():
    b = Building.paper()
    r = h2_optimum(b, 108e3)

    def fun(logkc):
        k, c = np.exp(logkc)
        return h2_norm2(b, TMD(108e3, k, c))

    x = np.log(r.theta[1:] * MEGA)
    assert fun(x) == pytest.approx(r.value, rel=1e-12)
    g = _log_gradient(fun, x)
    assert np.all(np.abs(g) < 1e-5 * r.value), g
    for dk in (-0.01, 0, 0.01):
        for dc in (-0.01, 0, 0.01):
            if dk or dc:
                assert fun(x + [dk, dc]) > r.value
    # and it beats both classical tunings and the literature damper
    for t in (classical_tmd(b, 108e3, "den_hartog"), classical_tmd(b, 108e3, "warburton"),
              TMD(108e3, 3.7129e6, 0.197e6)):
        assert h2_norm2(b, t) > r.value


@pytest.fixture(scope="module")
def short_likelihood(elcentro):
    return Likelihood(Building.paper(), elcentro.segment(10.0), sigma=0.2)


def test_misfit_optimum_is_a_local_minimum_of_J(short_likelihood):
    L = short_likelihood
    r = misfit_optimum(L, 0.03, [(3.7129, 0.197)])

    def J(logkc):
        return -L((0.03, *np.exp(logkc)))

    x = np.log(r.theta[1:])
    assert J(x) == pytest.approx(r.value, rel=1e-12)
    assert np.all(np.abs(_log_gradient(J, x)) < 1e-4 * r.value)
    for dk in (-0.01, 0.01):
        for dc in (-0.01, 0.01):
            assert J(x + [dk, dc]) > r.value
    assert r.value < -L((0.03, 3.7129, 0.197))


class _Gauss:
    """Independent normal 'prior' with a known closed form."""

    def __init__(self, mu, sd):
        self.mu, self.sd = np.asarray(mu, float), np.asarray(sd, float)

    def logpdf(self, theta):
        return float(-0.5 * np.sum(((np.asarray(theta) - self.mu) / self.sd) ** 2))


def test_map_estimate_is_the_prior_mode_when_the_likelihood_is_flat(short_likelihood):
    class Flat:  # log L = 0 everywhere in the support
        def evaluate(self, theta):
            return 0.0, 0

    prior = _Gauss((0.04, 3.0, 0.2), (0.01, 0.5, 0.05))
    r = map_estimate(Flat(), prior, [(0.03, 3.7, 0.15)])
    np.testing.assert_allclose(r.theta, prior.mu, rtol=1e-5)


def test_map_estimate_is_a_local_maximum(short_likelihood):
    L = short_likelihood
    prior = _Gauss((0.05, 3.7, 0.197), (0.03, 1.5, 0.10))
    r = map_estimate(L, prior, [(0.04, 4.0, 0.2)])

    def lp(logt):
        t = np.exp(logt)
        return L(t) + prior.logpdf(t)

    x = np.log(r.theta)
    assert lp(x) == pytest.approx(r.value, rel=1e-12)
    for e in np.eye(3):
        assert lp(x + 0.01 * e) < r.value and lp(x - 0.01 * e) < r.value


def _small_model(tmp_path, elcentro, t_end=6.0):
    rec = elcentro.segment(t_end)
    csv = tmp_path / "rec.csv"
    g = 9.80665
    csv.write_text("time,acc\n" + "".join(f"{i * rec.dt:.4f},{a / g:.10g}\n" for i, a in enumerate(rec.acc)))
    model = tmp_path / "small.toml"
    model.write_text(f"""
[building]
floors = 3
floor_mass_t = 360.0
story_stiffness_MN_per_m = 650.0
story_damping_MNs_per_m = 6.2
[record]
path = "{csv}"
units = "g"
[tmd.reference]
mass_t = 32.4
stiffness_MN_per_m = 12.0
damping_MNs_per_m = 0.3
[tmd.paper]
mass_fraction = 0.04
stiffness_MN_per_m = 14.0
damping_MNs_per_m = 0.4
""")
    return model


def test_baselines_cli_prints_every_design(tmp_path, elcentro, capsys):
    model = _small_model(tmp_path, elcentro)
    out = tmp_path / "table.csv"
    assert main(["baselines", str(model), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    lines = text.splitlines()
    names = [n for n in DESIGN_NAMES]
    starts = [next(i for i, ln in enumerate(lines) if ln.startswith(n + " ")) for n in names]
    assert starts == sorted(starts)  # one row per design, in the documented order
    rows = {n: lines[i][len(n):] for n, i in zip(names, starts)}  # the columns after the name
    J = {n: float(rows[n].split()[-1]) for n in names}
    for n in ("Den Hartog", "Warburton", "H2", "literature (Hadi & Arfiadi)"):  # same m_d as the J-optimum
        assert J["J-optimum (m_d fixed)"] <= J[n] + 1e-4
        assert float(rows[n].split()[0]) == pytest.approx(0.03, abs=1e-5)
    assert J["H2"] < J["none"]
    assert rows["none"].split()[0] == "-"
    assert out.read_text().count("\n") == len(names) + 1


def test_baselines_cli_rejects_a_bad_mass_fraction(tmp_path, elcentro, capsys):
    model = _small_model(tmp_path, elcentro)
    assert main(["baselines", str(model), "--md-fraction", "1.5"]) == 2
    assert "--md-fraction 1.5" in capsys.readouterr().err
