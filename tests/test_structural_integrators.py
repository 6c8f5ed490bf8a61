"""Newmark, central difference and generalized-α against the exact discretization and closed forms: order of
convergence, stability limits, and the equivalences between the methods."""

import math

import numpy as np
import pytest
import scipy.linalg

from tmd_bayes.physics import structural_integrators as si
from tmd_bayes.physics import twomass
from tmd_bayes.physics.integrators import foh_map, run_map
from tmd_bayes.physics.simulate import UnstableIntegrationError, simulate
from tmd_bayes.physics.structure import Building, assemble, state_space

METHODS = [("newmark", None), ("newmark-linear", None), ("central-difference", None),
           ("generalized-alpha", 0.0), ("generalized-alpha", 0.5), ("generalized-alpha", 0.9),
           ("generalized-alpha", 1.0)]


def _run(method, rho, M, C, K, u, dt, s, **kw):
    r = si.integrate(method, M, C, K, u, dt, s, rho_inf=si.DEFAULT_RHO_INF if rho is None else rho, **kw)
    assert r.stable, r.reason
    return r


def test_two_mass_matrices_give_its_state_matrix():
    p = twomass.TwoMassParams()
    A, _ = state_space(*twomass.matrices(p))  # state (x1, x2, v1, v2); twomass orders it (x1, v1, x2, v2)
    perm = [0, 2, 1, 3]
    np.testing.assert_allclose(A[np.ix_(perm, perm)], twomass.state_matrix(p), rtol=0, atol=1e-15)


@pytest.mark.parametrize("method,rho", METHODS)
def test_second_order_on_the_two_mass_system(method, rho):
    # Fig. 6 free vibration (m1 pulled 1 unit) against the matrix exponential, h = 0.1 ... 0.0125 s
    p = twomass.TwoMassParams()
    M, C, K = twomass.matrices(p)
    A = twomass.state_matrix(p)
    dt, N = 0.1, 101
    y0 = np.array(twomass.DEFAULT_Y0)
    exact = np.array([scipy.linalg.expm(A * k * dt) @ y0 for k in range(N)])[:, [0, 2]]
    errs = []
    for s in (1, 2, 4, 8):
        r = _run(method, rho, M, C, K, np.zeros(N), dt, s, x0=y0[[0, 2]], v0=y0[[1, 3]])
        errs.append(np.max(np.abs(r.x - exact)))
    ratios = np.array(errs[:-1]) / np.array(errs[1:])
    assert np.all((ratios > 3.6) & (ratios < 4.4)), ratios


@pytest.mark.parametrize("method,rho", METHODS)
def test_second_order_on_the_building_against_exact_discretization(method, rho, elcentro, paper_building,
                                                                    reference_tmd):
    rec = elcentro.segment(4.0)
    M, C, K = assemble(paper_building, reference_tmd)
    A, B = state_space(M, C, K)
    exact = run_map(*foh_map(A, B, rec.dt), rec.acc)
    n = M.shape[0]
    ex, ev = [], []
    for s in (1, 2, 4):
        r = _run(method, rho, M, C, K, rec.acc, rec.dt, s)
        ex.append(np.max(np.abs(r.x - exact[:, :n])))
        ev.append(np.max(np.abs(r.v - exact[:, n:])))
    for errs in (ex, ev):
        ratios = np.array(errs[:-1]) / np.array(errs[1:])
        assert np.all((ratios > 3.6) & (ratios < 4.4)), ratios


def test_average_acceleration_period_elongation_closed_form():
    # undamped SDOF from x0 = 1: the trapezoidal rule gives exactly x_n = cos(n θ), tan(θ/2) = ω h / 2
    w, h, N = 3.0, 0.3, 60
    r = _run("newmark", None, np.eye(1), np.zeros((1, 1)), np.array([[w * w]]), np.zeros(N), h, 1, x0=[1.0])
    theta = 2 * math.atan(w * h / 2)
    np.testing.assert_allclose(r.x[:, 0], np.cos(theta * np.arange(N)), atol=1e-12)
    assert r.spectral_radius == pytest.approx(1.0, abs=1e-12)


def test_central_difference_closed_form_below_its_limit():
    # undamped SDOF: x_n = cos(n θ) with sin(θ/2) = ω h / 2 (real θ only for ω h < 2)
    w, h, N = 3.0, 0.6, 60
    r = _run("central-difference", None, np.eye(1), np.zeros((1, 1)), np.array([[w * w]]), np.zeros(N), h, 1,
             x0=[1.0])
    theta = 2 * math.asin(w * h / 2)
    np.testing.assert_allclose(r.x[:, 0], np.cos(theta * np.arange(N)), atol=1e-12)


def test_central_difference_is_newmark_gamma_half_beta_zero(elcentro, paper_building, reference_tmd):
    # the three-level loop and the Newmark acceleration form share no code but give the same displacements
    rec = elcentro.segment(3.0)
    M, C, K = assemble(paper_building, reference_tmd)
    x3, v3, a3 = si.central_difference_reference(M, C, K, rec.acc, rec.dt, 2)
    xn, vn, an = si.newmark_reference(M, C, K, rec.acc, rec.dt, 2, gamma=0.5, beta=0.0)
    scale = np.max(np.abs(xn))
    assert np.max(np.abs(x3 - xn)) < 1e-10 * scale
    assert np.max(np.abs(v3[:-1] - vn[:-1])) < 1e-9 * np.max(np.abs(vn))
    assert np.max(np.abs(a3[:-1] - an[:-1])) < 1e-8 * np.max(np.abs(an))


def test_generalized_alpha_dissipation_at_infinity_is_rho_inf():
    M, C, K = np.eye(1), np.zeros((1, 1)), np.array([[1.0]])
    for rho in (0.0, 0.3, 0.8, 1.0):
        assert si.spectral_radius("generalized-alpha", M, C, K, 1e5, rho_inf=rho) == pytest.approx(rho, abs=1e-3)
    with pytest.raises(ValueError, match="rho_inf"):
        si.generalized_alpha_parameters(1.5)


@pytest.mark.parametrize("method,factor", [("central-difference", 2.0), ("newmark-linear", 2 * math.sqrt(3))])
def test_conditional_stability_limit_is_where_the_spectral_radius_crosses_one(paper_building, reference_tmd,
                                                                             method, factor):
    for tmd in (None, reference_tmd):
        M, C, K = assemble(paper_building, tmd)
        hc = si.critical_step(method, M, K)
        assert hc == pytest.approx(factor / si.omega_max(M, K))
        assert si.spectral_radius(method, M, C, K, 0.99 * hc) <= 1.0
        assert si.spectral_radius(method, M, C, K, 1.01 * hc) > 1.0


@pytest.mark.parametrize("method", ["newmark", "generalized-alpha"])
def test_implicit_methods_are_unconditionally_stable(paper_building, reference_tmd, method):
    M, C, K = assemble(paper_building, reference_tmd)
    hc = si.critical_step("central-difference", M, K)
    assert math.isinf(si.critical_step(method, M, K))
    for f in (1.0, 10.0, 1000.0):
        assert si.spectral_radius(method, M, C, K, f * hc) <= 1.0


def test_central_difference_beyond_its_limit_is_reported_not_nan(elcentro, reference_tmd):
    # four times the paper's story stiffness: omega_max doubles, 2/omega_max = 0.0119 s < the record's 0.02 s
    stiff = Building.uniform(10, 360e3, 4 * 650e6, 6.2e6)
    r = simulate(stiff, reference_tmd, elcentro.segment(2.0), method="central-difference")
    assert not r.stable and r.spectral_radius > 1
    with pytest.raises(UnstableIntegrationError, match=r"h < 2/omega_max = 0\.011[89].*use substeps >= 2"):
        r.peak()
    ok = simulate(stiff, reference_tmd, elcentro.segment(2.0), method="central-difference", substeps=2)
    assert ok.stable and np.isfinite(ok.peak())
    # the unconditionally stable methods need no substeps
    assert simulate(stiff, reference_tmd, elcentro.segment(2.0), method="newmark").stable


def test_simulate_structural_methods_near_exact_at_the_record_step(elcentro, paper_building, reference_tmd):
    rec = elcentro.segment(10.0)
    e = simulate(paper_building, reference_tmd, rec, method="exact")
    for method in si.STRUCTURAL_METHODS:
        r = simulate(paper_building, reference_tmd, rec, method=method)
        assert r.stable and r.method == method
        err = np.max(np.abs(r.top_disp - e.top_disp)) / e.peak()
        assert 1e-4 < err < 0.03, (method, err)
        fine = simulate(paper_building, reference_tmd, rec, method=method, substeps=4)
        assert np.max(np.abs(fine.top_disp - e.top_disp)) / e.peak() < err / 12


# --- the method as a user names it: model file, simulate command, likelihood -------------------------------

def _lk(method, **kw):
    from tmd_bayes.inference.likelihood import Likelihood

    rec = __import__("tmd_bayes.physics.records", fromlist=["named_record"]).named_record("elcentro").segment(3.0)
    return Likelihood(Building.uniform(3, 360e3, 650e6, 6.2e6), rec, sigma=0.05, method=method, **kw)


@pytest.mark.parametrize("method", ["newmark", "generalized-alpha", "exact"])
def test_likelihood_with_another_method_runs_that_method(method):
    from tmd_bayes.inference.likelihood import STATUS_OK

    theta = np.array([0.03, 0.3, 0.02])
    lk = _lk(method)
    ll, st = lk.evaluate(theta)
    assert st == STATUS_OK and "RK4-only" in lk.note
    r = simulate(lk.building, lk.tmd(theta), lk.record, method=method)
    assert ll == pytest.approx(-np.sum(r.top_disp ** 2) / (2 * 0.05 ** 2), rel=1e-12)
    assert ll != pytest.approx(_lk("rk4").evaluate(theta)[0], rel=1e-9)  # not silently RK4
    lb, sb = lk.loglike_batch(np.array([theta, 2 * theta]))
    assert lb[0] == pytest.approx(ll, rel=1e-12) and np.all(sb == STATUS_OK)
    assert _lk("rk4").note == ""


def test_likelihood_central_difference_beyond_its_limit_is_unstable_not_nan():
    from tmd_bayes.inference.gradient import loglike_and_grad
    from tmd_bayes.inference.likelihood import STATUS_OK, STATUS_UNSTABLE

    lk = _lk("central-difference")
    assert lk.evaluate([0.03, 0.3, 0.02])[1] == STATUS_OK
    # a 0.1 kg damper on a 3 MN/m spring: omega ~ 5500 rad/s, 2/omega_max << 0.02 s
    ll, st = lk.evaluate([0.1 / lk.building.total_mass, 3.0, 0.02])
    assert ll == -np.inf and st == STATUS_UNSTABLE
    with pytest.raises(ValueError, match="RK4 recurrence"):
        loglike_and_grad(lk, [0.03, 0.3, 0.02])


def test_model_file_method_reaches_simulate_and_the_likelihood(tmp_path, capsys):
    from small_model import small_model_text, write_small_model

    from tmd_bayes.cli import main
    from tmd_bayes.config import load_model
    from tmd_bayes.inference.likelihood import Likelihood

    text = small_model_text("iterations = 100\n", extra='[simulation]\nmethod = "generalized-alpha"\nrho_inf = 0.5\n')
    path = write_small_model(tmp_path, text)
    m = load_model(path)
    assert (m.method, m.rho_inf) == ("generalized-alpha", 0.5)
    lk = Likelihood.from_model(m)
    assert (lk.method, lk.rho_inf) == ("generalized-alpha", 0.5)
    assert main(["simulate", str(path), "--tmd", "md=0.03,kd=0.3,cd=0.02"]) == 0
    out = capsys.readouterr().out
    assert "method: generalized-alpha (rho_inf 0.5)" in out
    assert main(["simulate", str(path), "--method", "newmark", "--substeps", "2", "--tmd", "none"]) == 0
    assert "method: newmark x2" in capsys.readouterr().out
    assert main(["simulate", str(path), "--rho-inf", "2"]) == 2
    assert "--rho-inf 2: must be in [0, 1]" in capsys.readouterr().err
    assert main(["sample", str(path), "--sampler", "nuts"]) == 2
    assert "NUTS needs the exact gradient" in capsys.readouterr().err


def test_simulate_command_reports_central_difference_limit(tmp_path, capsys):
    from small_model import small_model_text, write_small_model

    from tmd_bayes.cli import main

    path = write_small_model(tmp_path, small_model_text("iterations = 100\n").replace("story_stiffness_MN_per_m = 650.0",
                                                                   "story_stiffness_MN_per_m = 6500.0"))
    assert main(["simulate", str(path), "--method", "central-difference", "--tmd", "none"]) == 0
    out = capsys.readouterr().out
    words = " ".join(out.split())  # the note under the table is wrapped at 100 columns
    assert "unstable (see below)" in out
    assert "none: central-difference is unstable at h = 0.02 s: its stability limit is h < 2/omega_max" in words
    assert "nan" not in out.lower()
