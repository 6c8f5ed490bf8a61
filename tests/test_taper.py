"""Tall buildings that are not uniform: tapering masses, stiffnesses and dampings (issue 24).

* Damping proportional to stiffness: the modal path at any height (its bare modes are the undamped ones);
  the fast path is the compiled tridiagonal RK4 loop's answer to 1e-10 over the whole record, no fallback.
* Non-proportional damping: the modal path while the bare damped modes pass the partial-fraction identities
  (to about 100 floors for the issue's taper); above, the bare modes are nearly defective (shown here
  independently of the package's check: a 1e-12 perturbation of the stiffnesses moves LAPACK's eigenvalues
  by far more), every θ takes the tridiagonal loop, and its RK4 stability is decided without a dense
  eigen-solve.
* The O(n) stability bound is never below the spectral radius, and the fallback's decisions agree with
  rk4_spectral_radius on cases on both sides of the RK4 limit.
"""

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from tmd_bayes.design.baselines import classical_tmd
from tmd_bayes.physics import _kernels as kern
from tmd_bayes.physics.fast import ILL_CONDITIONED, FastModel, building_arrays
from tmd_bayes.physics.integrators import rk4_reference, rk4_spectral_radius
from tmd_bayes.physics.records import named_record
from tmd_bayes.physics.structure import MEGA, TMD, TONNE, Building, assemble, state_space
from tmd_bayes.workflows.bench import tapering_building

SEED = 20261217
REL_TOL = 1e-10


def rel_err(y, yr):
    return float(np.max(np.abs(np.asarray(y) - yr)) / np.max(np.abs(yr)))


@pytest.fixture(scope="module")
def elcentro():
    return named_record("elcentro")


def _dampers(b, rng, m):
    """m dampers within ±50 % of Den Hartog's for 3 % of the mass on the top floor (SI)."""
    dh = classical_tmd(b, 0.03 * b.total_mass, "den_hartog")
    return np.array([dh.mass, dh.stiffness, dh.damping]) * rng.uniform(0.5, 1.5, size=(m, 3))


def test_tapering_building_is_the_issues():
    b = tapering_building(300, proportional=False)
    ref = Building.with_period(300, 360 * TONNE, 30.0, 6.2 * MEGA)
    assert b.masses[0] == ref.masses[0] and b.stiffnesses[0] == ref.stiffnesses[0]
    assert b.masses[-1] / b.masses[0] == pytest.approx(0.6) and b.dampings[-1] / b.dampings[0] == pytest.approx(0.7)
    assert b.stiffnesses[-1] / b.stiffnesses[0] == pytest.approx(0.5)
    p = tapering_building(300, proportional=True)
    assert np.allclose(p.dampings / p.stiffnesses, p.dampings[0] / p.stiffnesses[0], rtol=1e-14)


@pytest.mark.parametrize("n", [100, 300, pytest.param(1000, marks=pytest.mark.slow)])
def test_proportionally_damped_tapering_building_is_exact_without_fallback(elcentro, n):
    """Damping proportional to the tapering stiffness: no fallback at any height (before, every θ fell
    back from 250 floors: the top-floor weight of modes living in the lower floors underflows to 0, and
    their residue was 0/0), and the whole record equals the tridiagonal RK4 loop to 1e-10."""
    rng = np.random.default_rng(SEED + n)
    b = tapering_building(n, proportional=True)
    fm = FastModel(b, elcentro)
    bm = fm.bare
    assert bm.proportional and bm.lam.size == n
    if n >= 300:
        assert np.any(bm.W[0] == 0.0)  # the underflowed weights are there
    th = _dampers(b, rng, 4)
    Y, st, ss, fail = fm.run_batch(th, want_y=True)
    assert np.all(fail == kern.FAIL_NONE) and np.all(st == kern.ST_OK)
    assert fm.stats.fallbacks == 0 and fm.stats.dense_eigensolves == 0
    for i in range(th.shape[0]):
        yt, stt, sst, _ = fm.tridiagonal(th[i])
        assert stt == kern.ST_OK and rel_err(Y[i], yt) < REL_TOL and ss[i] == pytest.approx(sst, rel=1e-10)


@pytest.mark.parametrize("n", [20, 60, 100])
def test_non_proportional_tapering_building_on_the_modal_path(elcentro, n):
    """The issue's taper (damping to 0.7×, not proportional) where its bare modes are well conditioned: the
    modal path, no fallback, the plain RK4 loop's answer (20 floors) or the tridiagonal loop's (60, 100)."""
    rng = np.random.default_rng(SEED + 3 * n)
    b = tapering_building(n, proportional=False)
    rec = elcentro.segment(6.0) if n <= 20 else elcentro
    fm = FastModel(b, rec)
    assert not fm.bare.proportional and fm.bare.lam.size == n and fm.bare.reason == ""
    th = _dampers(b, rng, 3)
    Y, st, _, fail = fm.run_batch(th, want_y=True)
    assert np.all(fail == kern.FAIL_NONE) and fm.stats.fallbacks == 0
    for i in range(th.shape[0]):
        if n <= 20:
            M, C, K = assemble(b, TMD(*th[i]))
            A, B = state_space(M, C, K)
            yr = rk4_reference(A, B, rec.acc, rec.dt)[:, n - 1]
        else:
            yr, _, _, _ = fm.tridiagonal(th[i])
        assert rel_err(Y[i], yr) < REL_TOL


def test_non_proportional_tall_tapering_building_is_nearly_defective(elcentro):
    """300 floors, the issue's taper: the bare damped modes are rejected, and rightly: perturbing the story
    stiffnesses by 1e-12 (relative) moves LAPACK's eigenvalues of the state matrix by more than 1e-4
    (relative), so they are not determined by the building's data in double precision, and the condition
    number the package reports is above 1e10. Without the hybrid path (tests/test_hybrid.py) every θ then
    takes the tridiagonal loop, whose stability the O(n) bound decides here (no dense eigen-solve, no Aberth
    iteration)."""
    n = 300
    b = tapering_building(n, proportional=False)
    fm = FastModel(b, elcentro.segment(8.0), hybrid=False)
    bm = fm.bare
    assert bm.lam.size == 0 and bm.reason.startswith(ILL_CONDITIONED) and bm.condition > 1e10
    assert bm.spectrum.size == 2 * n  # kept for the fallback's stability test

    def upper(k):
        M, C, K = assemble(Building(b.masses, k, b.dampings))
        with threadpool_limits(1):
            ev = np.linalg.eigvals(state_space(M, C, K)[0])
        return ev[ev.imag > 0]

    rng = np.random.default_rng(SEED)
    e0 = upper(b.stiffnesses)
    e1 = upper(b.stiffnesses * (1.0 + 1e-12 * rng.standard_normal(n)))
    # each perturbed eigenvalue's distance to the nearest unperturbed one
    moved = max(np.min(np.abs(e0 - z)) / abs(z) for z in e1)
    assert moved > 1e-4

    th = _dampers(b, np.random.default_rng(SEED + 1), 3)
    _, st, ss, fail = fm.run_batch(th)
    assert np.all(fail == kern.FAIL_NO_BARE_MODES) and np.all(st == kern.ST_OK)
    assert fm.stats.reasons == {ILL_CONDITIONED: 3}
    assert fm.stats.certified == 3 and fm.stats.dense_eigensolves == 0
    m, k, c = fm._mkc
    for i in range(th.shape[0]):
        y = np.empty(fm.n_samples)
        ref = kern.tridiag_rk4(m, k, c, n - 1, *th[i], fm._dt, 1, fm._u, y, False)
        assert ss[i] == ref


def _near_limit_dampers(b, substeps, m_frac=1e-5):
    """Light dampers whose damping per mass sweeps across the RK4 real-axis limit at 0.02 s / substeps
    (|h l| about 2.785 for the damper's fast real root, l ~ -c_d/m_d), plus stiff lightly damped ones across
    the imaginary-axis limit (|h l| = 2.83)."""
    md = m_frac * b.total_mass
    rows = [[md, 1e3, md * r * substeps] for r in (120.0, 135.0, 138.0, 139.0, 139.5, 140.0, 141.0, 145.0, 160.0)]
    rows += [[md, md * (w * substeps) ** 2, 1e-3 * md] for w in (130.0, 140.0, 141.0, 142.0, 150.0)]
    return np.array(rows)


@pytest.mark.parametrize("n,proportional,substeps", [(5, False, 1), (30, True, 1), (30, False, 2), (100, False, 1)])
def test_stability_bound_is_an_upper_bound_and_decisions_agree(elcentro, n, proportional, substeps):
    """The O(n) bound is never below rk4_spectral_radius; where it is 1 RK4 is stable; and the fallback's
    decision (bound, else the compiled Aberth iteration) agrees with rk4_spectral_radius on dampers on
    both sides of the RK4 limit, without a dense eigen-solve."""
    b = tapering_building(n, proportional=proportional)
    rng = np.random.default_rng(SEED + n)
    fm = FastModel(b, elcentro.segment(1.0), substeps=substeps)
    bld = building_arrays(b)
    th = np.vstack([_dampers(b, rng, 6), _near_limit_dampers(b, substeps)])
    decided = {True: 0, False: 0}
    for t in th:
        M, C, K = assemble(b, TMD(*t))
        A, _ = state_space(M, C, K)
        with threadpool_limits(1):
            exact = rk4_spectral_radius(A, elcentro.dt, substeps)
        bound = fm.rk4_bound(t)
        assert bound >= exact * (1.0 - 1e-12)
        assert bound >= 1.0  # the region reaches z = 0
        rho = fm.fallback_radius(t)
        assert (rho > 1.0) == (exact > 1.0), (t, rho, exact)
        decided[exact > 1.0] += 1
    assert decided[True] >= 3 and decided[False] >= 8  # both sides of the limit were tried
    assert fm.stats.dense_eigensolves == 0
    assert building_arrays(b).tobytes() == bld.tobytes()


def test_arc_maximum_is_exact():
    """The bound's arc piece (|R(w)| on w = rho e^{it}, t from pi/2 to t1) against 20,001 samples of the arc:
    never below them, and above them by no more than the rounding margin (it is the maximum, not a bound with
    a sampling margin), for arcs up to the RK4 limit and short steps (rho small)."""
    from tmd_bayes.physics import _stability as stab

    rng = np.random.default_rng(SEED)
    for i in range(400):
        rho = rng.uniform(0.0, 3.2) if i % 2 else rng.uniform(0.0, 0.3)
        t1 = rng.uniform(0.5 * np.pi, np.pi)
        w = rho * np.exp(1j * np.linspace(0.5 * np.pi, t1, 20001))
        sampled = np.abs(1 + w + w ** 2 / 2 + w ** 3 / 6 + w ** 4 / 24).max()
        exact = stab._arc_max(rho, np.cos(t1))
        assert sampled <= exact <= sampled + 1e-9 * max(1.0, rho ** 4), (rho, t1)


@pytest.mark.parametrize("substeps", [1, 2, 4, 8])
def test_bound_certifies_short_steps_on_a_tall_tapering_building(substeps):
    """300 floors, the non-proportional taper (no bare modes: every θ's stability is the fallback's decision),
    ordinary dampers (within ±50 % of Den Hartog's) at RK4 steps of 0.02 s down to 0.0025 s (the FEMA
    records' steps): the O(n) bound certifies them. When the arc was sampled with a Lipschitz margin the
    bound was above 1 from 0.005 s (1.0003), and each such θ took a dense eigen-solve (about 0.25 s at 300
    floors) instead; RK4 is indeed stable there (the dense spectral radius, once)."""
    from tmd_bayes.physics import _stability as stab

    b = tapering_building(300, proportional=False)
    bld = building_arrays(b)
    h = 0.02 / substeps
    th = _dampers(b, np.random.default_rng(SEED + substeps), 6)
    for t in th:
        assert stab.rk4_bound(bld, b.n_floors - 1, *t, h, substeps) == 1.0, t
    if substeps == 8:
        M, C, K = assemble(b, TMD(*th[0]))
        with threadpool_limits(1):
            assert rk4_spectral_radius(state_space(M, C, K)[0], 0.02, substeps) < 1.0


@pytest.mark.slow
def test_stability_decisions_near_the_limit_on_a_nearly_defective_building(elcentro):
    """300 floors, the issue's non-proportional taper (no bare modes): the fallback's decisions agree with
    rk4_spectral_radius on dampers on both sides of the RK4 limit. The unstable ones are proven so in O(n)
    by the damper's root, the stable ones certified by the bound, except in a narrow band just inside the
    limit: there the compiled Aberth iteration does not converge on this building's nearly defective modes
    and the decision is LAPACK's (counted; about half a second each at 300 floors)."""
    n = 300
    b = tapering_building(n, proportional=False)
    fm = FastModel(b, elcentro.segment(1.0))
    assert fm.bare.lam.size == 0
    for t in _near_limit_dampers(b, 1)[[0, 5, 6, 8, 11, 13]]:
        M, C, K = assemble(b, TMD(*t))
        with threadpool_limits(1):
            exact = rk4_spectral_radius(state_space(M, C, K)[0], elcentro.dt)
        assert (fm.fallback_radius(t) > 1.0) == (exact > 1.0), (t, exact)
    assert fm.stats.certified == 5 and fm.stats.dense_eigensolves <= 1


def test_twisted_factorization_weights_and_resolvent_against_dense_linear_algebra():
    """The pencil's O(n) kernels against dense numpy on a random non-proportionally damped building: the
    weight rows from twisted factorizations equal those from LAPACK's eigenvectors of the state matrix, and
    the resolvent column T(mu)^-1 e_f equals a dense solve."""
    from tmd_bayes.physics import _pencil as pen

    rng = np.random.default_rng(SEED + 5)
    n, f = 12, 7
    b = Building(360 * TONNE * rng.uniform(0.7, 1.3, n), 650 * MEGA * rng.uniform(0.7, 1.3, n),
                 6.2 * MEGA * rng.uniform(0.5, 1.5, n))
    m, k, c = b.masses, b.stiffnesses, b.dampings
    M, C, K = assemble(b)
    ev, V = np.linalg.eig(state_space(M, C, K)[0])
    up = ev.imag > 0
    lam, phi = ev[up], V[:n, up]
    a = np.einsum("ij,ij->j", phi, 2.0 * lam[None, :] * m[:, None] * phi + C @ phi)
    ref = np.vstack([phi[f] ** 2 / a, (m @ phi) * phi[f] / a, phi[n - 1] * phi[f] / a, phi[2] * phi[f] / a])
    W = np.empty((4, n), dtype=complex)
    cond = np.empty(n)
    norms = np.array([m.max(), np.abs(C).sum(axis=1).max(), np.abs(K).sum(axis=1).max()])
    eta = pen.mode_weights(np.ascontiguousarray(lam), m, k, c, f, np.array([n - 1, 2]), norms, W, cond)
    assert np.max(np.abs(W - ref)) < 1e-10 * np.max(np.abs(ref)) and eta < 1e-14
    assert np.all((cond >= 1.0) & (cond < 1e3))  # a well-conditioned building
    p, q, v = (np.empty(n, dtype=complex) for _ in range(3))
    for mu in (0.3 + 2.0j, -5.0 + 40.0j, 10.0j):
        g = pen.resolvent_column(mu, m, k, c, f, p, q, v)
        e = np.zeros(n)
        e[f] = 1.0
        x = np.linalg.solve(mu * mu * M + mu * C + K, e)
        assert np.max(np.abs(v - x)) < 1e-12 * np.max(np.abs(x)) and g == v[f]


def test_cubic_roots_in_an_interval():
    """The arc maximum's cubic root finder (no LAPACK) against numpy's roots: every simple real root in the
    interval is found, to 1e-9, on random cubics and on cubics with three roots inside."""
    from tmd_bayes.physics._stability import _cubic_roots_in

    rng = np.random.default_rng(SEED)
    out = np.empty(3)
    for i in range(2000):
        if i % 2:
            r = np.sort(rng.uniform(-1.0, 0.0, 3))
            if np.min(np.diff(r)) < 1e-3:
                continue
            c = np.poly(r) * rng.uniform(0.1, 10.0)
        else:
            c = rng.standard_normal(4)
        ref = np.roots(c)
        ref = ref[(np.abs(ref.imag) < 1e-9) & (ref.real > -1.0) & (ref.real < 0.0)].real
        n = _cubic_roots_in(*c, -1.0, 0.0, out)
        for x in ref:
            assert n > 0 and np.min(np.abs(out[:n] - x)) < 1e-9, (c, ref, out[:n])
