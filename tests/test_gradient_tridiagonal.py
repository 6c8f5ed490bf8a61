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


def _check(like, th, *, dense=True):
    before = dict(G.FALLBACK_ROUTES)
    ll, g, st = G.loglike_and_grad(like, th)
    assert G.FALLBACK_ROUTES["tridiagonal"] == before["tridiagonal"] + 1
    assert G.FALLBACK_ROUTES["dense"] == before["dense"]
    assert st == STATUS_OK
    assert ll == like.evaluate(th)[0]  # the fallback's own value, bit for bit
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
    """The gradient issue's 300-floor taper (bare modes ill-conditioned): O(n) per step, checked against
    finite differences (the dense adjoint, 602 x 602 per step, is left out here)."""
    b = tapering_building(300, proportional=False)
    like = Likelihood(b, elcentro, 0.2)  # the whole record: the damper's effect needs the first mode's time
    assert like.fast_model.bare.reason.startswith(ILL_CONDITIONED)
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
