"""The tridiagonal adjoint (the paper objective's gradient wherever the modal path gives up: a θ it rejects,
or a building without usable modes, such as a tall tapering one with non-proportional damping) against central
finite differences of Likelihood.evaluate, against the dense adjoint (the reference) to rounding, its value
against the likelihood's bit for bit, its statuses, and that it is the route taken."""

import numpy as np
import pytest

from tmd_bayes.inference import gradient as G
from tmd_bayes.inference.likelihood import STATUS_OK, STATUS_OUT_OF_SUPPORT, STATUS_UNSTABLE, Likelihood
from tmd_bayes.physics import _kernels as kern
from tmd_bayes.physics.fast import ILL_CONDITIONED, OVERDAMPED, FastModel
from tmd_bayes.physics.structure import MEGA, TONNE, Building
from tmd_bayes.workflows.bench import tapering_building

from test_gradient import richardson_fd

FD_RTOL = 1e-6      # the gradient issue's bound against finite differences
DENSE_RTOL = 1e-9   # against the dense adjoint: rounding


def _dh_theta(b, frac=0.03):
    from tmd_bayes.design.baselines import classical_tmd

    t = classical_tmd(b, frac * b.total_mass, "den_hartog")
    return np.array([frac, t.stiffness / MEGA, t.damping / MEGA])


def _forced_fallback(building, record, floor=None, substeps=1):
    """A likelihood whose modal path rejects every θ (neighbouring eigenvalues must be 100 % apart)."""
    like = Likelihood(building, record, 0.2, tmd_floor=floor, substeps=substeps)
    object.__setattr__(like, "_fast", FastModel(building, like.record, tmd_floor=floor, substeps=substeps,
                                                tolerances=(1.0, 1e-9, 20.0)))
    return like


def _check(like, th, *, dense=True, value_rtol=0.0):
    before = dict(G.FALLBACK_ROUTES)
    ll, g, st = G.loglike_and_grad(like, th)
    assert G.FALLBACK_ROUTES["tridiagonal"] == before["tridiagonal"] + 1
    assert G.FALLBACK_ROUTES["dense"] == before["dense"]
    assert st == STATUS_OK
    # the fallback's own value, bit for bit (value_rtol 0); or the hybrid path's value, which the likelihood
    # takes for a building with nearly defective modes, to rounding
    assert abs(ll - like.evaluate(th)[0]) <= value_rtol * abs(ll)
    fd = richardson_fd(lambda t: like.evaluate(t)[0], th)
    err = np.abs(g - fd) / np.maximum(np.abs(fd), 1e-9 * np.max(np.abs(fd)))
    assert np.max(err) <= FD_RTOL, (g, fd, err)
    if dense:
        lld, gd, std = G.dense_loglike_and_grad(like, th)
        assert std == STATUS_OK
        assert abs(lld - ll) <= 1e-12 * abs(ll)
        assert np.max(np.abs(g - gd) / np.abs(gd)) <= DENSE_RTOL
    return g


@pytest.mark.parametrize("n, floor, substeps, proportional", [(3, None, 1, False), (8, 5, 2, True),
                                                              (12, 7, 1, False)])
def test_tridiagonal_adjoint_on_rejected_thetas(elcentro, n, floor, substeps, proportional):
    b = tapering_building(n, proportional=proportional)
    like = _forced_fallback(b, elcentro.segment(6.0), floor, substeps)
    rng = np.random.default_rng(20261224 + n)
    for _ in range(2):
        _check(like, _dh_theta(b) * rng.uniform(0.6, 1.4, size=3))


def test_tridiagonal_adjoint_on_a_building_without_usable_modes(elcentro):
    """An overdamped bare building (real modes): the modal path has no data for any θ."""
    # story damping 0.045 s times the stiffness: the highest mode (about 52 rad/s) is overdamped, and its fast
    # real root (about -90 /s) is inside RK4's stability interval at 0.02 s
    b = Building(np.full(4, 300 * TONNE), np.full(4, 200 * MEGA), np.full(4, 9 * MEGA))
    like = Likelihood(b, elcentro.segment(6.0), 0.2)
    assert like.fast_model.bare.lam.size == 0 and like.fast_model.bare.reason == OVERDAMPED
    _check(like, _dh_theta(b))


def test_tall_non_proportional_tapering_building_takes_the_tridiagonal_adjoint(elcentro):
    """The gradient issue's 300-floor taper (bare modes ill-conditioned), its likelihood on the loop: O(n) per
    step, checked against finite differences (the dense adjoint, 602 x 602 per step, is left out here)."""
    b = tapering_building(300, proportional=False)
    # the whole record: the damper's effect needs the first mode's time; without the hybrid path (which has
    # its own adjoint, tests/test_hybrid.py) the likelihood is the loop's
    like = Likelihood(b, elcentro, 0.2)
    object.__setattr__(like, "_fast", FastModel(b, like.record, hybrid=False))
    assert like.fast_model.bare.reason.startswith(ILL_CONDITIONED) and like.fast_model.path == "loop"
    _check(like, _dh_theta(b), dense=False)


def test_tridiagonal_adjoint_statuses(elcentro):
    b = tapering_building(6)
    like = _forced_fallback(b, elcentro.segment(4.0))
    assert G.tridiagonal_loglike_and_grad(like, [-0.01, 1.0, 0.1])[2] == STATUS_OUT_OF_SUPPORT
    # a light, very stiff damper: RK4 is unstable at the record step
    th = [1e-5, 5e3, 1e-4]
    assert like.evaluate(th)[1] == STATUS_UNSTABLE
    ll, g, st = G.loglike_and_grad(like, th)
    assert st == STATUS_UNSTABLE and ll == -np.inf and np.array_equal(g, np.zeros(3))


def test_tridiagonal_kernel_value_is_the_fallback_loop(elcentro):
    """tridiag_grad's forward pass is the fallback loop's arithmetic: the same sum of squares, bit for bit."""
    from tmd_bayes.inference._grad_kernels import tridiag_grad

    b = tapering_building(9, proportional=False)
    m, k, c = (np.ascontiguousarray(a) for a in (b.masses, b.stiffnesses, b.dampings))
    u = np.ascontiguousarray(elcentro.segment(5.0).acc)
    for f, sub in ((8, 1), (3, 3)):
        th = _dh_theta(b) * np.array([b.total_mass, MEGA, MEGA])
        g = np.zeros(3)
        ss = tridiag_grad(m, k, c, f, *th, elcentro.dt, sub, u, -1.0, g)
        assert ss == kern.tridiag_rk4(m, k, c, f, *th, elcentro.dt, sub, u, np.empty(u.size), False)


# ---- K dampers ---------------------------------------------------------------------------------------------

def _multi_case(n, floors, budget, record):
    from tmd_bayes.inference.multi import MultiLikelihood

    b = tapering_building(n, proportional=False)
    return MultiLikelihood(b, record, floors, 0.2, 1, budget)


@pytest.mark.parametrize("n, floors, budget", [(20, (20, 14), 0.03), (24, (24, 24, 9), None),
                                               (30, (30, 21, 12), 0.03)])
def test_k_damper_tridiagonal_adjoint_against_the_dense_one_and_finite_differences(elcentro, n, floors, budget):
    """From TRIDIAGONAL_FROM_FLOORS floors the K-damper gradient is the tridiagonal adjoint: equal to the dense
    adjoint to rounding and to finite differences of the likelihood (with and without the mass budget's
    stick-breaking fractions; two dampers on one floor with their own tuning)."""
    from tmd_bayes.inference import multi_gradient as MG

    assert n >= MG.TRIDIAGONAL_FROM_FLOORS
    like = _multi_case(n, floors, budget, elcentro.segment(12.0))
    K = len(floors)
    rng = np.random.default_rng(n)
    kc = np.column_stack([rng.uniform(0.04, 0.1, K), rng.uniform(0.004, 0.012, K)]) * (0.03 * 3.6 * n)
    if budget is None:
        th = np.column_stack([np.full(K, 0.03 / K), kc]).ravel()
    else:
        th = np.concatenate([rng.uniform(0.3, 0.6, K - 1), kc.ravel()])
    si = like.theta_si(th)
    t = MG._tridiagonal(like, si)
    d = MG._dense(like, si)
    assert t is not None and t[2] == d[2] == STATUS_OK
    assert abs(t[0] - d[0]) <= 1e-12 * abs(d[0])
    assert np.max(np.abs(t[1] - d[1]) / np.max(np.abs(d[1]))) <= DENSE_RTOL
    ll, g, st = like.loglike_and_grad(th)
    assert st == STATUS_OK and abs(ll - like.evaluate(th)[0]) <= 1e-10 * abs(ll)
    h = 1e-5 * np.maximum(np.abs(th), 1e-3)
    fd = np.empty(th.size)
    for j in range(th.size):  # central differences with one Richardson step
        def cd(hh):
            e = np.zeros(th.size)
            e[j] = hh
            return (like.evaluate(th + e)[0] - like.evaluate(th - e)[0]) / (2 * hh)
        fd[j] = (4 * cd(h[j] / 2) - cd(h[j])) / 3
    err = np.abs(g - fd) / np.maximum(np.abs(fd), 1e-6 * np.max(np.abs(fd)))
    assert np.max(err) <= FD_RTOL, (g, fd, err)


def test_k_damper_gradient_on_a_building_without_usable_modes(elcentro):
    """The 300-floor taper with two dampers: the likelihood's fallback is the K-damper tridiagonal loop (the O(n)
    bound decides stability, no dense map) and the gradient its adjoint, checked against finite differences."""
    like = _multi_case(300, (300, 240), 0.03, elcentro)
    th = np.array([0.5, 0.4 * 0.03 * 1080 * 0.044, 0.06 * 0.03 * 1080 * 0.21 * 0.5,
                   0.4 * 0.03 * 1080 * 0.044, 0.06 * 0.03 * 1080 * 0.21 * 0.5])
    ll, st = like.evaluate(th)
    assert st == STATUS_OK
    assert like.fast.stats.fallbacks == 1 and like.fast.stats.certified == 1
    ll2, g, st2 = like.loglike_and_grad(th)
    assert st2 == STATUS_OK and abs(ll2 - ll) <= 1e-12 * abs(ll)
    h = 1e-5 * np.abs(th)
    fd = np.array([(like.evaluate(th + e)[0] - like.evaluate(th - e)[0]) / (2 * hj)
                   for e, hj in ((np.eye(5)[j] * h[j], h[j]) for j in range(5))])
    assert np.max(np.abs(g - fd) / np.max(np.abs(fd))) <= 1e-5
