"""The fast RK4 likelihood (modal recurrence + dense fallback) against the plain per-step RK4 loop."""

import pickle
import warnings

import numpy as np
import pytest
from scipy.stats import truncnorm

from tmd_bayes.physics import _kernels as kern
from tmd_bayes.physics import _secular as sec
from tmd_bayes.physics.fast import FastModel, building_arrays
from tmd_bayes.physics.integrators import rk4_reference, rk4_spectral_radius
from tmd_bayes.inference.likelihood import (STATUS_OK, STATUS_OUT_OF_SUPPORT, STATUS_UNSTABLE, Likelihood)
from tmd_bayes.physics.records import named_record
from tmd_bayes.physics.structure import MEGA, TMD, Building, assemble, state_space

SEED = 20261213
PRIOR_MEAN = np.array([0.05, 3.7, 0.197])   # m_d fraction, k_d MN/m, c_d MN s/m (paper Table I)
PRIOR_SD = np.array([0.03, 1.5, 0.10])
REL_TOL = 1e-10


def prior_draws(n, seed=SEED):
    """Truncated normals at 0 (the paper's priors), plus stiff, nearly unstable and very light dampers."""
    rng = np.random.default_rng(seed)
    draws = truncnorm.rvs(-PRIOR_MEAN / PRIOR_SD, np.inf, loc=PRIOR_MEAN, scale=PRIOR_SD, size=(n, 3),
                          random_state=rng)
    extremes = np.array([
        [1e-4, 3.7, 0.197],     # very light damper, stiff for its mass: RK4 unstable at h = 0.02 s
        [1e-3, 3.7, 0.01],      # light: damper frequency 32 rad/s
        [2e-3, 9.0, 0.001],     # |h l| near the RK4 stability edge
        [1.5e-3, 10.0, 0.05],
        [0.2, 12.0, 0.5],       # heavy and stiff
        [0.05, 0.01, 0.001],    # very soft
        [1e-3, 0.5, 0.5],       # overdamped and unstable (l = -139 1/s)
        [2e-3, 0.5, 0.5],       # overdamped damper (real eigenvalues)
        [0.05, 3.7, 1e-6],      # nearly undamped damper
    ])
    return np.vstack([draws[: n - len(extremes)], extremes])


def rk4_loop_batched(As, B, u, dt):
    """rk4_reference written for B systems at once: the same per-step stages, batched over systems.

    As : (B, d, d); B : (d,); returns the states (B, N, d)."""
    h = dt
    nb, d, _ = As.shape
    z = np.zeros((nb, u.size, d))
    x = np.zeros((nb, d))
    with np.errstate(all="ignore"):
        for n in range(u.size - 1):
            ua, um, ub = u[n], 0.5 * (u[n] + u[n + 1]), u[n + 1]
            k1 = np.einsum("bij,bj->bi", As, x) + B * ua
            k2 = np.einsum("bij,bj->bi", As, x + h / 2 * k1) + B * um
            k3 = np.einsum("bij,bj->bi", As, x + h / 2 * k2) + B * um
            k4 = np.einsum("bij,bj->bi", As, x + h * k3) + B * ub
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            z[:, n + 1] = x
    return z


def systems(building, thetas, floor=None):
    As = []
    for th in thetas:
        M, C, K = assemble(building, TMD.from_paper_units(*th, building, floor=floor))
        A, B = state_space(M, C, K)
        As.append(A)
    As = np.array(As)
    return As, B


def rel_err(y, yref):
    return np.max(np.abs(y - yref)) / np.max(np.abs(yref))


@pytest.fixture(scope="module")
def elcentro():
    return named_record("elcentro")


@pytest.fixture(scope="module")
def paper_like(elcentro):
    return Likelihood(Building.paper(), elcentro, sigma=0.2)


@pytest.fixture(scope="module")
def draws():
    return prior_draws(1000)


@pytest.fixture(scope="module")
def reference_1000(elcentro, draws):
    """Plain-loop RK4 top-floor responses and spectral radii of the 1,000 draws."""
    b = Building.paper()
    As, B = systems(b, draws)
    rho = np.array([rk4_spectral_radius(A, elcentro.dt) for A in As])
    Y = rk4_loop_batched(As, B, elcentro.acc, elcentro.dt)[:, :, b.n_floors - 1]
    return Y, rho


def test_batched_loop_is_the_reference_loop(elcentro, draws):
    b = Building.paper()
    As, B = systems(b, draws[:3])
    zb = rk4_loop_batched(As, B, elcentro.acc[:400], elcentro.dt)
    for A, z in zip(As, zb):
        zr = rk4_reference(A, B, elcentro.acc[:400], elcentro.dt)
        assert np.max(np.abs(z - zr)) <= 1e-13 * np.max(np.abs(zr))


def test_fast_equals_reference_loop_over_1000_prior_draws(paper_like, draws, reference_1000):
    Yref, rho = reference_1000
    Y, status = paper_like.top_response_batch(draws)
    ref_unstable = rho > 1.0
    assert ref_unstable.sum() >= 1                       # the extremes include an unstable damper
    assert np.all((status == STATUS_UNSTABLE) == ref_unstable)
    ok = status == STATUS_OK
    assert ok.sum() >= 990
    errs = np.array([rel_err(Y[i], Yref[i]) for i in np.flatnonzero(ok)])
    assert errs.max() < REL_TOL, errs.max()
    # one at a time: the same numbers (top_response and evaluate)
    for i in np.flatnonzero(ok)[::25]:
        y, st = paper_like.top_response(draws[i])
        assert st == STATUS_OK
        assert rel_err(y, Yref[i]) < REL_TOL
    # the modal path did the work: no fallback needed on the paper's building for these draws
    fm = paper_like.fast_model
    _, _, _, fail = fm.run_batch(draws[ok] * np.array([Building.paper().total_mass, MEGA, MEGA]))
    assert np.count_nonzero(fail) <= 5


def test_batched_equals_one_at_a_time(paper_like, draws):
    th = draws[:200]
    ll, st = paper_like.loglike_batch(th)
    Y, st2 = paper_like.top_response_batch(th)
    assert np.array_equal(st, st2)
    for i in range(th.shape[0]):
        l1, s1 = paper_like.evaluate(th[i])
        assert s1 == st[i]
        if s1 == STATUS_OK:
            assert abs(l1 - ll[i]) <= 1e-12 * abs(l1)
            y, _ = paper_like.top_response(th[i])
            assert np.max(np.abs(y - Y[i])) <= 1e-12 * np.max(np.abs(y))
        else:
            assert ll[i] == -np.inf and np.all(np.isnan(Y[i]))


def test_batch_with_one_or_two_threads_identical(elcentro, draws):
    th = draws[:150] * np.array([Building.paper().total_mass, MEGA, MEGA])
    a = FastModel(Building.paper(), elcentro, threads=1).run_batch(th, want_y=True)
    b = FastModel(Building.paper(), elcentro, threads=2).run_batch(th, want_y=True)
    for x, y in zip(a, b):
        assert np.array_equal(x, y, equal_nan=True)


def test_eigenvalues_match_numpy_and_spectral_radius(elcentro, draws):
    b = Building.paper()
    fm = FastModel(b, elcentro)
    for th in draws[::50]:
        si = th * np.array([b.total_mass, MEGA, MEGA])
        lam, sweeps = fm.eigenvalues(si)
        assert 0 < sweeps < sec.MAXIT
        M, C, K = assemble(b, TMD(*si))
        A, _ = state_space(M, C, K)
        ref = np.linalg.eigvals(A)
        for l in lam:  # each Aberth root is an eigenvalue, and all are found (distinct here)
            assert np.min(np.abs(ref - l)) <= 1e-10 * abs(l)
        assert np.min(np.abs(lam[:, None] - lam[None, :]) + np.eye(lam.size)) > 1e-6


def test_non_top_floor_and_nonuniform_building(elcentro):
    rec = elcentro.segment(12.0)
    rng = np.random.default_rng(SEED + 1)
    n = 6
    b = Building(rng.uniform(200e3, 500e3, n), rng.uniform(300e6, 900e6, n), rng.uniform(1e6, 9e6, n))
    thetas = np.array([[0.03, 2.0, 0.2], [0.08, 6.0, 0.5], [0.01, 1.0, 0.05], [0.05, 4.0, 1.5]])
    for floor in (2, 4, None):
        L = Likelihood(b, rec, tmd_floor=floor)
        As, B = systems(b, thetas, floor)
        Yref = rk4_loop_batched(As, B, rec.acc, rec.dt)[:, :, n - 1]
        Y, st = L.top_response_batch(thetas)
        assert np.all(st == STATUS_OK)
        for y, yr in zip(Y, Yref):
            assert rel_err(y, yr) < REL_TOL
        assert L.fast_stats.fallbacks == 0          # handled by the modal path, not the fallback


def test_wide_parameter_range_and_random_buildings_against_dense_map(elcentro):
    """Log-uniform θ far beyond the prior (m_d 1e-4..0.3, k_d 0.01..20 MN/m, c_d 1e-4..3 MN·s/m) on the
    paper's and random buildings (any damper floor, 1-2 substeps): the modal path equals the dense RK4 map
    (the one-step form of the plain loop, itself checked against it) or both report instability."""
    rec = elcentro.segment(12.0)
    rng = np.random.default_rng(SEED + 3)
    lo, hi = np.log([1e-4, 0.01, 1e-4]), np.log([0.3, 20.0, 3.0])
    cases = [(Building.paper(), None, 1, 300)]
    for _ in range(3):
        n = int(rng.integers(2, 15))
        b = Building(rng.uniform(100e3, 600e3, n), rng.uniform(100e6, 1000e6, n), rng.uniform(0, 10e6, n))
        cases.append((b, int(rng.integers(1, n + 1)), int(rng.integers(1, 3)), 120))
    for b, floor, sub, m in cases:
        fm = FastModel(b, rec, tmd_floor=floor, substeps=sub)
        si = np.exp(rng.uniform(lo, hi, size=(m, 3))) * np.array([b.total_mass, MEGA, MEGA])
        Y, st, _, fail = fm.run_batch(si, want_y=True)
        if fm.bare.lam.size:
            assert np.count_nonzero(fail) <= 0.01 * m
        else:  # a bare building with overdamped modes: every θ takes the tridiagonal fallback
            assert np.all(fail == kern.FAIL_NO_BARE_MODES)
        for i in range(m):
            yd, std, _, _ = fm.dense(si[i])
            assert std == st[i]
            if std == STATUS_OK:
                assert rel_err(Y[i], yd) < REL_TOL


def test_dense_map_equals_reference_loop(elcentro):
    rec = elcentro.segment(5.0)
    b = Building.paper()
    fm = FastModel(b, rec, substeps=2)
    for th in ([0.05, 3.7, 0.197], [0.2, 12.0, 0.5]):
        si = np.array(th) * np.array([b.total_mass, MEGA, MEGA])
        y, st, ss, _ = fm.dense(si)
        M, C, K = assemble(b, TMD(*si))
        A, B = state_space(M, C, K)
        yr = rk4_reference(A, B, rec.acc, rec.dt, 2)[:, 9]
        assert st == STATUS_OK and rel_err(y, yr) < 1e-12 and ss == pytest.approx(yr @ yr, rel=1e-12)


def test_substeps_and_rk4_stability_edge(elcentro):
    rec = elcentro.segment(8.0)
    b = Building.paper()
    th = np.array([1e-4, 3.7, 0.197])            # unstable at 1 substep, stable at 4
    for substeps, expect in ((1, STATUS_UNSTABLE), (4, STATUS_OK)):
        L = Likelihood(b, rec, substeps=substeps)
        M, C, K = assemble(b, TMD.from_paper_units(*th, b))
        A, B = state_space(M, C, K)
        assert (rk4_spectral_radius(A, rec.dt, substeps) > 1.0) == (expect == STATUS_UNSTABLE)
        y, st = L.top_response(th)
        assert st == expect
        ll, st2 = L.evaluate(th)
        assert st2 == expect
        if expect == STATUS_OK:
            yr = rk4_reference(A, B, rec.acc, rec.dt, substeps)[:, b.n_floors - 1]
            assert rel_err(y, yr) < REL_TOL
            assert ll == pytest.approx(-np.dot(yr, yr) / (2 * 0.2 ** 2), rel=1e-10)
        else:
            assert ll == -np.inf


def test_forced_fallback_is_exact_and_counted(elcentro, draws, reference_1000):
    b = Building.paper()
    Yref, rho = reference_1000
    idx = np.flatnonzero(rho <= 1.0)[:40]
    th = draws[idx] * np.array([b.total_mass, MEGA, MEGA])
    # a separation test no pair of eigenvalues can pass: every θ goes to the tridiagonal fallback
    fm = FastModel(b, elcentro, tolerances=(10.0, 1e-9, 1e6))
    Y, st, ss, fail = fm.run_batch(th, want_y=True)
    assert np.all(fail == kern.FAIL_CLOSE_EIGENVALUES)
    assert fm.stats.fallbacks == len(idx) and fm.stats.evaluations == len(idx)
    assert fm.stats.reasons == {kern.FAIL_NAMES[kern.FAIL_CLOSE_EIGENVALUES]: len(idx)}
    assert np.all(st == STATUS_OK)
    for y, yr, s in zip(Y, Yref[idx], ss):
        assert rel_err(y, yr) < REL_TOL
        assert s == pytest.approx(np.dot(yr, yr), rel=1e-10)
    y1, st1, _, f1 = fm.run(th[0])
    assert f1 == kern.FAIL_CLOSE_EIGENVALUES and st1 == STATUS_OK and rel_err(y1, Yref[idx[0]]) < REL_TOL
    # the fallback also detects instability
    y, st, _, _ = fm.run(np.array([1e-4 * b.total_mass, 3.7e6, 0.197e6]))
    assert st == STATUS_UNSTABLE and y is None


def _exceptional_point(m, k, md):
    """(k_d, c_d) in SI at which the 1-story building (m, k, no damping) + damper md has a double
    eigenvalue (a defective, non-diagonalisable state matrix): det T and d/dl det T vanish together."""
    from scipy.optimize import fsolve

    def det_poly(kd, cd):
        p1, p2, p3 = np.array([m, cd, k + kd]), np.array([md, cd, kd]), np.array([cd, kd])
        return np.polysub(np.polymul(p1, p2), np.polymul(p3, p3))

    w = np.sqrt(k / m)

    def eqs(x):
        p = det_poly(x[0] * MEGA, x[1] * MEGA)
        lam = complex(x[2], x[3])
        v = np.polyval(p, lam) / (m * md * w ** 4)
        d = np.polyval(np.polyder(p), lam) / (m * md * w ** 3)
        return [v.real, v.imag, d.real, d.imag]

    kd0 = md * w ** 2 / 1.05 ** 2
    with warnings.catch_warnings():  # "no further improvement": converged to rounding
        warnings.simplefilter("ignore", RuntimeWarning)
        x = fsolve(eqs, [kd0 / MEGA, 0.5 * np.sqrt(md * kd0) / MEGA, -0.1 * w, w], xtol=1e-14)
    assert np.max(np.abs(eqs(x))) < 1e-12
    return x[0] * MEGA, x[1] * MEGA


def test_near_defective_damper_falls_back_and_stays_exact(elcentro):
    """At and near an exceptional point (two eigenvalues merge; modal basis ill-conditioned) the modal
    path must hand over to the tridiagonal loop; everywhere the answer is the plain loop's to 1e-10."""
    m, k, md = 3.6e5, 650e6, 0.05 * 3.6e5
    b = Building([m], [k], [0.0])
    kd, cd = _exceptional_point(m, k, md)
    fm = FastModel(b, elcentro)
    used = {}
    for eps in (0.0, 1e-8, 1e-5, 1e-3, 1e-2, 1e-1):
        th = np.array([md, kd, cd * (1 + eps)])
        y, st, _, fail = fm.run(th)
        M, C, K = assemble(b, TMD(*th))
        A, B = state_space(M, C, K)
        yr = rk4_reference(A, B, elcentro.acc, elcentro.dt)[:, 0]
        assert st == STATUS_OK and rel_err(y, yr) < REL_TOL, (eps, fail, rel_err(y, yr))
        used[eps] = fail
    assert used[0.0] != kern.FAIL_NONE and used[1e-8] != kern.FAIL_NONE   # fallback at the defective point
    assert used[1e-1] == kern.FAIL_NONE                                     # modal path away from it
    assert fm.stats.fallbacks == sum(f != kern.FAIL_NONE for f in used.values())


def test_overdamped_damper_uses_real_modes(elcentro):
    rec = elcentro.segment(10.0)
    b = Building.paper()
    th = np.array([2e-3, 0.5, 0.5])            # c_d^2 > 4 m_d k_d: the damper's pair is real
    fm = FastModel(b, rec)
    si = th * np.array([b.total_mass, MEGA, MEGA])
    lam, sweeps = fm.eigenvalues(si)
    assert sweeps > 0 and np.sum(np.abs(lam.imag) < 1e-9 * np.abs(lam)) == 2
    y, st, _, fail = fm.run(si)
    assert fail == kern.FAIL_NONE and st == STATUS_OK
    M, C, K = assemble(b, TMD(*si))
    A, B = state_space(M, C, K)
    assert rel_err(y, rk4_reference(A, B, rec.acc, rec.dt)[:, 9]) < REL_TOL


def test_engines_agree_and_support(paper_like, elcentro):
    th = (0.0453, 2.7758, 0.2124)
    out = {e: Likelihood(Building.paper(), elcentro, engine=e).evaluate(th) for e in ("fast", "dense", "reference")}
    ref = out["reference"][0]
    for ll, st in out.values():
        assert st == STATUS_OK and ll == pytest.approx(ref, rel=1e-11)
    for bad in ((0.0, 3.7, 0.2), (0.05, -1.0, 0.2), (0.05, 3.7, np.nan), (0.05, np.inf, 0.2), (1.0, 2.0)):
        assert paper_like.evaluate(bad) == (-np.inf, STATUS_OUT_OF_SUPPORT)
        assert paper_like.top_response(bad) == (None, STATUS_OUT_OF_SUPPORT)
    ll, st = paper_like.loglike_batch([(0.0, 3.7, 0.2), th, (0.05, 3.7, np.nan)])
    assert list(st) == [STATUS_OUT_OF_SUPPORT, STATUS_OK, STATUS_OUT_OF_SUPPORT]
    assert ll[0] == -np.inf and ll[1] == pytest.approx(ref, rel=1e-11)
    with pytest.raises(ValueError, match="engine"):
        Likelihood(Building.paper(), elcentro, engine="gpu")
    with pytest.raises(ValueError, match=r"\(B, 3\)"):
        paper_like.loglike_batch(np.ones((4, 2)))


def test_pickle_rebuilds_compiled_state(paper_like):
    th = (0.05, 3.7, 0.197)
    before = paper_like.evaluate(th)
    assert "_fast" in paper_like.__dict__
    clone = pickle.loads(pickle.dumps(paper_like))
    assert "_fast" not in clone.__dict__
    assert clone.evaluate(th) == before


def test_building_arrays_are_the_scaled_matrices():
    rng = np.random.default_rng(SEED + 2)
    b = Building(rng.uniform(1, 3, 5), rng.uniform(1, 3, 5), rng.uniform(0, 1, 5))
    M, C, K = assemble(b)
    s = 1 / np.sqrt(np.diag(M))
    Ks, Cs = s[:, None] * K * s, s[:, None] * C * s
    bld = building_arrays(b)
    assert np.allclose(bld[0], np.diag(Ks)) and np.allclose(bld[1], np.diag(Cs))
    assert np.allclose(bld[2, 1:], np.diag(Ks, -1)) and np.allclose(bld[3, 1:], np.diag(Cs, -1))
    assert np.allclose(bld[5], np.abs(Ks).sum(1)) and np.allclose(bld[6], np.abs(Cs).sum(1))


def test_bench_prints_units_and_ratios(capsys):
    from tmd_bayes.cli import main

    assert main(["bench", "--repeats", "1", "--iterations", "300", "--batch", "40", "--heights", "5,10",
                 "--batch-sizes", "1,10", "--suite", "none", "--buildings", "10", "--gradient-heights", "none",
                 "--nuts-draws", "0", "--taper-heights", "20"]) == 0
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if ln.startswith("uncertain building, 10 floors"))
    assert "per (θ, building draw) CPU" in line and "(target ≤ 1.2×" in line
    # the height sweep against the compiled tridiagonal RK4 loop, and the batch sizes, with their targets
    rows = [ln.split() for ln in out.splitlines() if "(sum y² agrees to" in ln and ln.split()[0].isdigit()]
    assert [r[0] for r in rows] == ["5", "10"]
    # the tapering buildings: both dampings at 20 floors, on the modal path, no fallback, the target line
    taper = [ln for ln in out.splitlines() if "(sum y² agrees to" in ln and not ln.split()[0].isdigit()]
    assert len(taper) == 2 and all(" 20 modal " in ln and " 0 of 11 " in ln for ln in taper)
    assert "target: tapering buildings ≥ 1× the tridiagonal RK4 at every height, no fallback:" in out
    for ln in out.splitlines():
        if "(sum y² agrees to" in ln:
            assert float(ln.rsplit("to", 1)[1].strip(" )")) < 1e-10
    assert "fallbacks in the sweep: 0" in out
    assert "fast path ≥ 5× the tridiagonal RK4 at ≤ 50 floors:" in out and "fitted over 10..10" not in out
    assert "B =      1:" in out and "B =     10:" in out and "batch per-set time never above" in out
    assert "single evaluation: reference loop" in out and "× faster" in out
    assert "batch of 40 prior draws" in out and "MH chain, 300 iterations" in out
    assert "peak memory" in out and "max RSS" in out
    assert any(u in out for u in (" ms", " µs")) and "fallbacks 0 of 40" in out
    line = next(ln for ln in out.splitlines() if "same answer" in ln)
    assert float(line.rsplit("=", 1)[1]) < 1e-10
    line = next(ln for ln in out.splitlines() if ln.startswith("response quantities"))
    assert "modal output rows" in line and "dense RK4 map" in line and "CPU per evaluation" in line
    assert float(line.split("agrees to ")[1].split(";")[0]) < 1e-10
    # the gradient's cost against the likelihood's, and its agreement with the dense adjoint
    line = next(ln for ln in out.splitlines() if "(the model's building)" in ln)
    assert "gradient" in line and "likelihood" in line and "ratio" in line
    assert float(line.split("dense adjoint to ")[1]) < 1e-9
    assert "target gradient ≤ 5× the likelihood's CPU in every case:" in out and "fallbacks of the modal gradient 0 (to the tridiagonal adjoint 0, to the dense one 0)" in out
    assert "NUTS against MH: skipped (--nuts-draws 0)" in out


def test_bench_bad_option_is_a_usage_error(capsys):
    from tmd_bayes.cli import main

    assert main(["bench", "--repeats", "0"]) == 2
    assert "--repeats 0: must be >= 1" in capsys.readouterr().err
    assert main(["bench", "--heights", "5,x"]) == 2
    assert "--heights '5,x': need comma-separated integers or 'none'" in capsys.readouterr().err
    assert main(["bench", "--batch-sizes", "0"]) == 2
    assert "--batch-sizes '0': 0 is not in 1..100,000" in capsys.readouterr().err
    assert main(["bench", "--nuts-draws", "-1"]) == 2
    assert "--nuts-draws -1: must be >= 0" in capsys.readouterr().err
