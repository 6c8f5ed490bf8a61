"""RK4 against closed forms, the exact discretization and scipy; convergence order; stability detection."""

import numpy as np
import pytest
import scipy.linalg
from scipy.integrate import solve_ivp

from tmd_bayes.physics import twomass
from tmd_bayes.physics.integrators import (foh_map, rk4, rk4_map, rk4_polynomial, rk4_reference, rk4_spectral_radius,
                                   run_map)
from tmd_bayes.physics.simulate import UnstableIntegrationError, simulate
from tmd_bayes.physics.structure import TMD, assemble, state_space


def _building_ss(building, tmd):
    return state_space(*assemble(building, tmd))


def test_rk4_map_equals_the_per_step_loop(elcentro, paper_building, reference_tmd):
    A, B = _building_ss(paper_building, reference_tmd)
    u = elcentro.acc[:400]
    for s in (1, 3):
        ref = rk4_reference(A, B, u, elcentro.dt, substeps=s)
        fast = run_map(*rk4_map(A, B, elcentro.dt, substeps=s), u)
        assert np.max(np.abs(fast - ref)) <= 1e-12 * np.max(np.abs(ref))


def test_foh_is_exact_for_a_ramp_on_a_scalar_system():
    # z' = a z + u, u(t) = t  =>  z(t) = (e^{a t} - 1 - a t) / a^2
    a, dt = -0.7, 0.1
    t = np.arange(0, 3.0001, dt)
    z = run_map(*foh_map(np.array([[a]]), np.array([1.0]), dt), t)[:, 0]
    np.testing.assert_allclose(z, (np.exp(a * t) - 1 - a * t) / a ** 2, rtol=1e-12, atol=1e-15)


def test_rk4_generic_matches_matrix_exponential_on_two_mass_system():
    p = twomass.TwoMassParams()
    A = twomass.state_matrix(p)
    t = np.linspace(0, 10, 1001)
    y = twomass.solve_rk4(t, p)
    exact = np.array([scipy.linalg.expm(A * ti) @ np.array(twomass.DEFAULT_Y0) for ti in t[::100]])
    np.testing.assert_allclose(y[::100], exact, atol=1e-8)


def _order_ratios(errors):
    e = np.asarray(errors)
    return e[:-1] / e[1:]


def test_rk4_fourth_order_on_two_mass_system():
    p = twomass.TwoMassParams()
    A = twomass.state_matrix(p)
    T = 10.0
    exact = scipy.linalg.expm(A * T) @ np.array(twomass.DEFAULT_Y0)
    errs = []
    for h in (0.2, 0.1, 0.05, 0.025):
        t = np.linspace(0, T, int(round(T / h)) + 1)
        errs.append(np.max(np.abs(twomass.solve_rk4(t, p)[-1] - exact)))
    ratios = _order_ratios(errs)
    assert np.all((ratios > 14) & (ratios < 18)), ratios


def test_rk4_fourth_order_on_building_against_exact_discretization(elcentro, paper_building, reference_tmd):
    A, B = _building_ss(paper_building, reference_tmd)
    rec = elcentro.segment(6.0)
    exact = run_map(*foh_map(A, B, rec.dt), rec.acc)
    errs = []
    for s in (2, 4, 8):
        z = run_map(*rk4_map(A, B, rec.dt, substeps=s), rec.acc)
        errs.append(np.max(np.abs(z[:, 9] - exact[:, 9])))
    ratios = _order_ratios(errs)
    assert np.all((ratios > 14) & (ratios < 18)), ratios


@pytest.mark.parametrize("with_tmd", [False, True])
def test_rk4_at_record_step_agrees_with_exact_to_1e4(elcentro, paper_building, reference_tmd, with_tmd):
    tmd = reference_tmd if with_tmd else None
    r = simulate(paper_building, tmd, elcentro, method="rk4")
    e = simulate(paper_building, tmd, elcentro, method="exact")
    assert r.stable and e.stable
    assert abs(r.peak() - e.peak()) / e.peak() < 1e-4
    assert abs(r.rms() - e.rms()) / e.rms() < 1e-4


def test_exact_discretization_agrees_with_dop853(elcentro, paper_building, reference_tmd):
    rec = elcentro.segment(8.0)
    A, B = _building_ss(paper_building, reference_tmd)
    exact = run_map(*foh_map(A, B, rec.dt), rec.acc)
    t = rec.time
    f = lambda tt, z: A @ z + B * np.interp(tt, t, rec.acc)  # noqa: E731
    z, out = np.zeros(A.shape[0]), [np.zeros(A.shape[0])]
    for n in range(rec.n - 1):  # restart at every kink of the interpolated input
        z = solve_ivp(f, (t[n], t[n + 1]), z, method="DOP853", rtol=1e-10, atol=1e-14).y[:, -1]
        out.append(z)
    out = np.array(out)
    assert np.max(np.abs(out - exact)) / np.max(np.abs(exact)) < 1e-7


def test_two_mass_odeint_and_rk4_agree():
    t = np.arange(0, 50.0 + 1e-9, 0.01)
    a = twomass.solve_odeint(t)
    b = twomass.solve_rk4(t)
    assert np.max(np.abs(a - b)) < 1e-6


def test_two_mass_rest_lengths_shift_the_equilibrium():
    p = twomass.TwoMassParams(L1=2.0, L2=1.0)
    y_eq = twomass.equilibrium(p)
    np.testing.assert_allclose(twomass.rhs(y_eq, 0.0, p), 0.0, atol=1e-15)


def test_rk4_polynomial_and_spectral_radius():
    assert rk4_polynomial(0.0) == 1.0
    # real-axis stability limit of RK4 is about -2.785
    assert abs(rk4_polynomial(-2.78)) < 1 < abs(rk4_polynomial(-2.80))
    A = np.array([[-100.0]])
    assert rk4_spectral_radius(A, 0.02) == pytest.approx(abs(rk4_polynomial(-2.0)))
    assert rk4_spectral_radius(A, 0.04) > 1


def test_unstable_rk4_is_reported_not_nan(elcentro, paper_building):
    # a 3.6 kg damper with 0.2 MN s/m: c/m ~ 5.6e4 1/s, far outside RK4's stability region at 0.02 s
    tmd = TMD(3.6, 3.0e6, 0.2e6)
    r = simulate(paper_building, tmd, elcentro)
    assert not r.stable and r.spectral_radius > 1
    with pytest.raises(UnstableIntegrationError, match="spectral radius"):
        r.peak()
    # the exact discretization has no such limit
    assert np.isfinite(simulate(paper_building, tmd, elcentro, method="exact").peak())
    # enough substeps bring RK4 back into its stability region
    assert simulate(paper_building, TMD(360.0, 3.0e6, 0.2e6), elcentro, substeps=8).stable


def test_generic_rk4_handles_variable_steps():
    t = np.array([0.0, 0.1, 0.3, 0.35, 1.0])
    y = rk4(lambda tt, yy: -yy, np.array([1.0]), t)
    # each step multiplies by the stability polynomial R(-h) of its own h
    expected = np.cumprod(np.r_[1.0, rk4_polynomial(-np.diff(t))])
    np.testing.assert_allclose(y[:, 0], expected, rtol=1e-14)
