"""The exact RK4 log-likelihood gradient against finite differences and against Likelihood.evaluate."""

import numpy as np
import pytest
import scipy.stats

from tmd_bayes.inference.gradient import (loglike_and_grad, rk4_map_derivatives, rk4_map_derivatives_blocks,
                                state_matrix_and_derivatives)
from tmd_bayes.physics.integrators import rk4_map
from tmd_bayes.inference.likelihood import (STATUS_OK, STATUS_OUT_OF_SUPPORT, STATUS_UNSTABLE, Likelihood,
                                  theta_to_si)
from tmd_bayes.physics.structure import TMD, Building, assemble, state_space

SEED = 20231205
#: Table I priors (truncated normals at 0), drawn here with scipy, independently of tmd_bayes.inference.priors
PRIOR_MEAN = np.array([0.05, 3.7, 0.197])
PRIOR_SD = np.array([0.03, 1.5, 0.10])


def prior_draws(n, seed=SEED):
    rng = np.random.default_rng(seed)
    a = -PRIOR_MEAN / PRIOR_SD
    return np.column_stack([scipy.stats.truncnorm(a[j], np.inf, PRIOR_MEAN[j], PRIOR_SD[j]).rvs(n, random_state=rng)
                            for j in range(3)])


def richardson_fd(f, theta, rel=1e-4):
    """Central differences with one Richardson step (error O(h^4)), per component."""
    theta = np.asarray(theta, dtype=float)
    out = np.empty(3)
    for j in range(3):
        h = rel * theta[j]

        def cd(hh):
            e = np.zeros(3)
            e[j] = hh
            return (f(theta + e) - f(theta - e)) / (2 * hh)

        out[j] = (4 * cd(h / 2) - cd(h)) / 3
    return out


@pytest.fixture(scope="module")
def paper_like(paper_model):
    return Likelihood.from_model(paper_model)


def assert_grad_matches_fd(like, theta, rtol=1e-6):
    ll, g, st = loglike_and_grad(like, theta)
    assert st == STATUS_OK
    fd = richardson_fd(lambda t: like.evaluate(t)[0], theta)
    # per component, relative to the component, with a floor at 1e-9 of the gradient's size
    tol = rtol * np.abs(fd) + 1e-9 * np.max(np.abs(fd))
    assert np.all(np.abs(g - fd) <= tol), (theta, g, fd, np.abs(g - fd) / np.abs(fd))
    return ll, g


def test_gradient_matches_finite_differences_on_prior_draws(paper_like):
    thetas = prior_draws(8)
    ok = 0
    for th in thetas:
        if loglike_and_grad(paper_like, th)[2] != STATUS_OK:
            continue
        assert_grad_matches_fd(paper_like, th)
        ok += 1
    assert ok >= 6


def test_value_and_status_equal_likelihood_evaluate(paper_like):
    thetas = np.vstack([prior_draws(20, seed=SEED + 1), [[0.001, 3.0, 5.0]], [[0.0453, 2.7758, 0.2124]]])
    seen = set()
    for th in thetas:
        ll, g, st = loglike_and_grad(paper_like, th)
        ref, ref_st = paper_like.evaluate(th)
        assert st == ref_st
        seen.add(st)
        assert g.shape == (3,) and np.all(np.isfinite(g))
        if st == STATUS_OK:
            assert ll == pytest.approx(ref, rel=1e-10)
        else:
            assert ll == -np.inf and ref == -np.inf and np.all(g == 0)
    assert STATUS_UNSTABLE in seen and STATUS_OK in seen


@pytest.mark.parametrize("theta", [[0.0, 3.0, 0.2], [-0.01, 3.0, 0.2], [0.05, np.nan, 0.2], [0.05, 3.0, np.inf]])
def test_out_of_support_gives_minus_inf_and_zero_gradient(paper_like, theta):
    ll, g, st = loglike_and_grad(paper_like, theta)
    assert ll == -np.inf and st == STATUS_OUT_OF_SUPPORT
    assert np.array_equal(g, np.zeros(3))


def test_unstable_rk4_gives_minus_inf_and_zero_gradient(paper_like):
    # a 3.6 t damper with 5 MN s/m: h*c/m ~ 28 >> 2.78, RK4 diverges
    ll, g, st = loglike_and_grad(paper_like, [0.001, 3.0, 5.0])
    assert st == STATUS_UNSTABLE and ll == -np.inf and np.array_equal(g, np.zeros(3))


def test_gradient_non_top_floor_substeps_nonuniform_building(elcentro):
    b = Building(np.array([400.0, 350.0, 300.0]) * 1e3, np.array([500.0, 420.0, 300.0]) * 1e6,
                 np.array([5.0, 4.0, 3.0]) * 1e6)
    like = Likelihood(b, elcentro.segment(6.0), sigma=0.05, tmd_floor=2, substeps=2)
    assert_grad_matches_fd(like, [0.04, 2.0, 0.1])


def test_state_matrix_derivative_matches_finite_differences(paper_building):
    theta = np.array([0.04, 3.1, 0.18])

    def A_of(t):
        md, kd, cd = theta_to_si(t, paper_building.total_mass)
        return state_space(*assemble(paper_building, TMD(md, kd, cd, 7)))[0]

    A, B, dA = state_matrix_and_derivatives(paper_building, theta, tmd_floor=7)
    assert np.array_equal(A, A_of(theta))
    for j in range(3):
        e = np.zeros(3)
        e[j] = 1e-6 * theta[j]
        fd = (A_of(theta + e) - A_of(theta - e)) / (2 * e[j])
        np.testing.assert_allclose(dA[j], fd, rtol=1e-6, atol=1e-7 * np.abs(dA[j]).max())


@pytest.mark.parametrize("substeps", [1, 3])
def test_rk4_map_derivatives_match_block_identity_and_finite_differences(substeps):
    rng = np.random.default_rng(SEED)
    d = 6
    A = rng.normal(size=(d, d))
    B = rng.normal(size=d)
    E = rng.normal(size=(2, d, d))
    dt = 0.1
    fast = rk4_map_derivatives(A, B, E, dt, substeps)
    blocks = rk4_map_derivatives_blocks(A, B, E, dt, substeps)
    ref = rk4_map(A, B, dt, substeps)
    for x, r in zip(fast[:3], ref):
        np.testing.assert_allclose(x, r, rtol=1e-13, atol=1e-14)
    for x, b in zip(fast, blocks):
        np.testing.assert_allclose(x, b, rtol=1e-12, atol=1e-13)
    eps = 1e-5
    for j in range(2):
        plus = rk4_map(A + eps * E[j], B, dt, substeps)
        minus = rk4_map(A - eps * E[j], B, dt, substeps)
        for got, p, m in zip((fast[3][j], fast[4][j], fast[5][j]), plus, minus):
            np.testing.assert_allclose(got, (p - m) / (2 * eps), rtol=1e-7, atol=1e-9)
