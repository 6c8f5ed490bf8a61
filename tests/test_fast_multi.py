"""The rank-K modal path (physics/fast_multi.py, _multi_kernels.py) against the reference RK4 loop."""

import numpy as np
import pytest

from tmd_bayes.physics import _kernels as kern
from tmd_bayes.physics.fast import FastModel
from tmd_bayes.physics.fast_multi import FastMultiModel
from tmd_bayes.physics.integrators import rk4_reference
from tmd_bayes.physics.structure import TMD, Building, state_space

from test_multi import independent_matrices


def _tuned(b, floors, rng, spread=0.15):
    """K dampers sharing 3 % of the mass, tuned around the first mode with a spread of frequencies."""
    K = len(floors)
    w1 = 2 * np.pi / (0.1 * b.n_floors)
    md = 0.03 * b.total_mass / K
    w = w1 * rng.uniform(1 - spread, 1 + spread, K) * 0.97
    return np.column_stack([np.full(K, md), md * w ** 2, 2 * 0.08 * md * w * rng.uniform(0.5, 1.5, K)])


@pytest.mark.parametrize("n,k", [(10, 2), (10, 3), (10, 5), (40, 2), (40, 3), (40, 5)])
@pytest.mark.parametrize("kind", ["tuned", "random"])
def test_rank_k_modal_path_equals_the_reference_loop(n, k, kind, elcentro):
    rng = np.random.default_rng(1000 * n + 10 * k + (kind == "random"))
    b = Building.with_period(n, 360e3, 0.1 * n, 6.2e6)
    floors = tuple(int(f) for f in rng.integers(1, n + 1, k))
    if kind == "tuned":
        th = _tuned(b, floors, rng)
    else:
        th = np.column_stack([rng.uniform(0.005, 0.02, k) * b.total_mass, rng.uniform(0.5, 3.0, k) * 1e6 * 10 / n,
                              rng.uniform(0.01, 0.05, k) * 1e6])
    rec = elcentro.segment(8.0)
    fm = FastMultiModel(b, rec, floors, substeps=2)
    y, st, ss, fail = fm.run(th)
    assert fail == 0 and st == kern.ST_OK
    A, B = state_space(*independent_matrices(b, fm.tmds(th)))
    z = rk4_reference(A, B, rec.acc, rec.dt, 2)[:, n - 1]
    assert np.max(np.abs(y - z)) < 1e-10 * np.max(np.abs(z))
    assert ss == pytest.approx(float(np.dot(z, z)), rel=1e-9)
    lam, _ = fm.eigenvalues(th)
    ev = np.linalg.eigvals(A)
    ev = ev[ev.imag > 0]
    assert lam.size == ev.size == n + k
    for x in ev:  # every eigenvalue of the state matrix is found, to rounding
        assert np.min(np.abs(lam - x)) < 1e-9 * abs(x)


def test_rank_k_solver_with_one_damper_equals_the_rank_one_path(elcentro, paper_building):
    for f in (10, 6):
        fm1 = FastModel(paper_building, elcentro, f, threads=1)
        fmk = FastMultiModel(paper_building, elcentro, (f,))
        th = np.array([108e3, 3.7129e6, 0.197e6])
        y1, _, ss1, fail1 = fm1.run(th)
        yk, _, ssk, failk = fmk.run(th[None, :])
        assert fail1 == failk == 0
        assert np.max(np.abs(yk - y1)) < 1e-12 * np.max(np.abs(y1))
        lam1, _ = fm1.eigenvalues(th)
        lamk, _ = fmk.eigenvalues(th[None, :])
        up = np.sort_complex(lam1[lam1.imag > 0])
        np.testing.assert_allclose(np.sort_complex(lamk), up, rtol=1e-12)


def test_two_equal_dampers_on_one_floor_equal_one_damper_of_the_sums(elcentro, paper_building):
    rec = elcentro.segment(10.0)
    half = np.array([54e3, 1.85e6, 0.1e6])
    fm2 = FastMultiModel(paper_building, rec, (9, 9))
    y2, _, _, _ = fm2.run(np.vstack([half, half]))  # a repeated eigenvalue: the dense fallback if need be
    y1, _, _, _ = FastModel(paper_building, rec, 9, threads=1).run(2 * half)
    assert np.max(np.abs(y2 - y1)) < 1e-10 * np.max(np.abs(y1))


def test_a_damper_overdamped_on_its_own_takes_the_tridiagonal_fallback(elcentro, paper_building):
    rec = elcentro.segment(5.0)
    th = np.array([[54e3, 1.85e6, 0.1e6], [20e3, 0.5e6, 0.5e6]])  # (c/m)^2 > 4 k/m: a real pair
    fm = FastMultiModel(paper_building, rec, (10, 7))
    y, st, ss, fail = fm.run(th)
    assert fail == kern.FAIL_NOT_CONVERGED and fm.stats.fallbacks == 1
    assert fm.stats.certified == 1  # the O(n) bound decided stability: the tridiagonal loop, no dense map
    yd, _, _, _ = fm.run(th, force_dense=True)
    assert np.max(np.abs(y - yd)) < 1e-12 * np.max(np.abs(yd))
    A, B = state_space(*independent_matrices(paper_building, fm.tmds(th)))
    z = rk4_reference(A, B, rec.acc, rec.dt)[:, 9]
    assert np.max(np.abs(y - z)) < 1e-10 * np.max(np.abs(z))


def test_unstable_rk4_is_reported_not_integrated(elcentro):
    b = Building.uniform(10, 360e3, 650e6, 6.2e6)
    rec = elcentro.segment(2.0)
    stiff = np.array([[54e3, 54e3 * 400.0 ** 2, 0.0], [54e3, 1.85e6, 0.1e6]])  # a 400 rad/s damper: h w > 2.8
    _, st, _, fail = FastMultiModel(b, rec, (10, 3)).run(stiff)
    assert st == kern.ST_UNSTABLE and fail == 0


def test_bad_floor_is_an_error(elcentro, paper_building):
    from tmd_bayes.physics.structure import StructureError

    with pytest.raises(StructureError, match="the building has 10 floors"):
        FastMultiModel(paper_building, elcentro, (3, 11))
    assert TMD(1.0, 1.0, 0.0, 3).floor_index(paper_building) == 2


@pytest.mark.slow
def test_bench_peer_is_the_rk4_of_the_same_system_and_the_lines_print(elcentro):
    from tmd_bayes.workflows.bench import tridiagonal_rk4_peer
    from tmd_bayes.workflows.bench_multi import fused_rk4_peer, multi_sweep, plain_rk4_peer, spread_design

    rec = elcentro.segment(4.0)
    b = Building.with_period(10, 360e3, 1.0, 6.2e6)
    th = spread_design(b, 3)
    assert th[:, 0].sum() == pytest.approx(0.03 * b.total_mass)
    f0 = np.array([9, 8, 4])
    ss = plain_rk4_peer(b.masses, b.stiffnesses, b.dampings, f0, *(np.ascontiguousarray(th[:, i]) for i in range(3)),
                        rec.dt, np.ascontiguousarray(rec.acc))
    tm = tuple(TMD(*t, floor=int(f) + 1) for t, f in zip(th, f0))
    A, B = state_space(*independent_matrices(b, tm))
    z = rk4_reference(A, B, rec.acc, rec.dt)[:, 9]
    assert ss == pytest.approx(float(np.dot(z[1:], z[1:])), rel=1e-12)
    args = (b.masses, b.stiffnesses, b.dampings, f0, *(np.ascontiguousarray(th[:, i]) for i in range(3)), rec.dt,
            np.ascontiguousarray(rec.acc))
    assert fused_rk4_peer(*args) == pytest.approx(ss, rel=1e-12)  # the stages fused: the same RK4 to rounding
    one = (b.masses, b.stiffnesses, b.dampings, 9, *th[0], rec.dt, np.ascontiguousarray(rec.acc))
    assert tridiagonal_rk4_peer(*one) == plain_rk4_peer(*one[:3], np.array([9]), *(th[:1, i] for i in range(3)),
                                                        *one[7:])
    lines = []
    res = multi_sweep(rec, (2,), (10,), out=lines.append)
    assert res[(10, 2)][3] == 0 and res[(10, 2)][4] < 1e-10
    assert any("cost with K dampers" in x for x in lines) and any("plain RK4 at ≤ 50 floors" in x or
                                                                   "compiled plain RK4" in x for x in lines)


def _reference_top(b, tmds, rec, substeps=1):
    A, B = state_space(*independent_matrices(b, tmds))
    return rk4_reference(A, B, rec.acc, rec.dt, substeps)[:, b.n_floors - 1]


@pytest.mark.parametrize("n", [10, 40])
def test_dampers_sharing_a_floor_with_their_own_tuning_take_the_modal_path(n, elcentro):
    # K = 3 on one floor and K = 4 on two floors (shared weight rows), every damper tuned differently: no merge,
    # no fallback, the reference loop to 1e-10
    rng = np.random.default_rng(7 + n)
    b = Building.with_period(n, 360e3, 0.1 * n, 6.2e6)
    rec = elcentro.segment(6.0)
    for floors in ((n, n, n), (n - 2, n, n - 2, n)):
        th = _tuned(b, floors, rng)
        fm = FastMultiModel(b, rec, floors)
        assert fm.merged(th) is None
        y, st, _, fail = fm.run(th)
        assert fail == 0 and st == kern.ST_OK and fm.stats.fallbacks == 0
        z = _reference_top(b, fm.tmds(th), rec)
        assert np.max(np.abs(y - z)) < 1e-10 * np.max(np.abs(z))


def test_three_like_dampers_on_one_floor_are_one_damper_of_the_sums(elcentro, paper_building):
    # one frequency and damping ratio, different masses: exactly the single-damper path of the sums
    rec = elcentro.segment(10.0)
    base = np.array([36e3, 1.2e6, 0.066e6])
    th = np.vstack([base, 0.5 * base, 1.5 * base])
    fm3 = FastMultiModel(paper_building, rec, (9, 9, 9))
    floors, thm = fm3.merged(th)
    assert floors == (9,) and np.allclose(thm[0], 3 * base, rtol=1e-15)
    y3, st, ss3, fail = fm3.run(th)
    assert fail == 0 and st == kern.ST_OK and fm3.stats.fallbacks == 0
    fm1 = FastModel(paper_building, rec, 9, threads=1)
    y1, _, ss1, _ = fm1.run(th.sum(axis=0))
    np.testing.assert_array_equal(y3, y1)
    assert ss3 == ss1
    z = _reference_top(paper_building, fm3.tmds(th), rec)  # the three dampers assembled as three
    assert np.max(np.abs(y3 - z)) < 1e-10 * np.max(np.abs(z))
    # the same without the merge: the dense map of the three, which agrees
    yd, _, _, _ = fm3.run(th, force_dense=True)
    assert np.max(np.abs(yd - y1)) < 1e-10 * np.max(np.abs(y1))


def test_a_merge_leaving_several_dampers_runs_the_rank_k_path(elcentro):
    n = 40
    b = Building.with_period(n, 360e3, 0.1 * n, 6.2e6)
    rec = elcentro.segment(8.0)
    half = np.array([0.005 * b.total_mass, 0.0, 0.0])
    w, zeta = 2 * np.pi / (0.1 * n) * 0.97, 0.08
    half[1], half[2] = half[0] * w ** 2, 2 * zeta * half[0] * w
    other = np.array([0.01 * b.total_mass, 0.01 * b.total_mass * (1.1 * w) ** 2, 2 * zeta * 0.01 * b.total_mass * w])
    th = np.vstack([half, other, 2 * half])          # dampers 1 and 3 alike on floor 40, damper 2 on floor 37
    fm = FastMultiModel(b, rec, (n, n - 3, n))
    floors, thm = fm.merged(th)
    assert floors == (n, n - 3) and np.allclose(thm, [3 * half, other], rtol=1e-15)
    y, st, _, fail = fm.run(th)
    assert fail == 0 and st == kern.ST_OK and fm.stats.fallbacks == 0
    z = _reference_top(b, fm.tmds(th), rec)
    assert np.max(np.abs(y - z)) < 1e-10 * np.max(np.abs(z))
    # dampers whose ratios differ are not merged
    th2 = th.copy()
    th2[2, 1] *= 1.001
    assert fm.merged(th2) is None


@pytest.mark.parametrize("n,floors,substeps", [(6, (6, 2), 1), (12, (12, 7, 12), 2), (40, (40, 31), 1)])
def test_tridiagonal_fallback_with_k_dampers_equals_the_reference_loop(n, floors, substeps, elcentro):
    """The K-damper fallback loop (no modes: any building) against the reference RK4 on independently assembled
    matrices, dampers on random floors (two on one floor with their own tuning); with one damper the
    arithmetic of the single damper's fallback, bit for bit."""
    from tmd_bayes.workflows.bench import tapering_building

    rec = elcentro.segment(6.0)
    b = tapering_building(n, proportional=False)
    rng = np.random.default_rng(n)
    th = _tuned(b, floors, rng, spread=0.3)
    fm = FastMultiModel(b, rec, floors, substeps)
    y, st, ss, rho = fm.tridiagonal(th)
    assert st == kern.ST_OK and rho == 1.0 and fm.stats.certified == 1
    A, B = state_space(*independent_matrices(b, fm.tmds(th)))
    z = rk4_reference(A, B, rec.acc, rec.dt, substeps)[:, n - 1]
    assert np.max(np.abs(y - z)) < 1e-10 * np.max(np.abs(z))
    assert ss == pytest.approx(float(np.dot(y, y)), rel=1e-14)
    one = FastModel(b, rec, floors[0], substeps)
    m, k, c = one._mkc
    y1 = np.empty(rec.n)
    ss1 = kern.tridiag_rk4(m, k, c, floors[0] - 1, *th[0], rec.dt, substeps, one._u, y1, True)
    ym = np.empty(rec.n)
    none = np.zeros((0, n + 1))
    ssm = kern.tridiag_rk4_multi(m, k, c, np.array([floors[0] - 1]), th[:1, 0].copy(), th[:1, 1].copy(),
                                 th[:1, 2].copy(), rec.dt, substeps, one._u, ym, True, none, none)
    assert ssm == ss1 and np.array_equal(ym, y1)


def test_k_damper_stability_bound_is_an_upper_bound(elcentro):
    """rk4_bound_multi never below the RK4 spectral radius (dense eigenvalues), random dampers (some sharing a
    floor, light and stiff ones included), and equal to the one-damper bound for K = 1."""
    from tmd_bayes.physics import _stability as stab
    from tmd_bayes.physics.fast import building_arrays
    from tmd_bayes.physics.integrators import rk4_spectral_radius
    from tmd_bayes.workflows.bench import tapering_building

    b = tapering_building(12, proportional=False)
    bld = building_arrays(b)
    rng = np.random.default_rng(7)
    certified = 0
    for _ in range(150):
        K = int(rng.integers(1, 4))
        f = rng.integers(0, 12, size=K)
        md, kk, cc = 10 ** rng.uniform(2, 5, K), 10 ** rng.uniform(5, 9, K), 10 ** rng.uniform(3, 7, K)
        bound = stab.rk4_bound_multi(bld, f, md, kk, cc, 0.02, 1)
        A, _ = state_space(*independent_matrices(b, tuple(TMD(md[a], kk[a], cc[a], int(f[a]) + 1)
                                                          for a in range(K))))
        assert rk4_spectral_radius(A, 0.02, 1) <= bound * (1 + 1e-12)
        certified += bound <= 1.0
        if K == 1:
            assert bound == stab.rk4_bound(bld, int(f[0]), md[0], kk[0], cc[0], 0.02, 1)
    assert 20 <= certified <= 130  # both outcomes occur


@pytest.mark.parametrize("n", [10, 40])
def test_start_series_roots_are_the_state_matrix_eigenvalues(n):
    # the pole-anchored starts that skip the Aberth iteration (series error estimate below SERIES_TOL |l_j|):
    # each is an eigenvalue of the independently assembled state matrix, and most poles are started that way
    from tmd_bayes.physics import _multi_kernels as mk

    rng = np.random.default_rng(50 + n)
    b = Building.with_period(n, 360e3, 0.1 * n, 6.2e6)
    floors = tuple(int(f) for f in rng.choice(np.arange(1, n + 1), 5, replace=False))
    th = _tuned(b, floors, rng)
    from tmd_bayes.physics.fast_multi import multi_bare

    bare, extra = multi_bare(b, tuple(f - 1 for f in floors))
    lam = bare[0]
    U, _, _, gi, _, _, C, _, _, _ = extra
    md, kk, cc = (np.ascontiguousarray(th[:, i]) for i in range(3))
    A, _ = state_space(*independent_matrices(b, tuple(TMD(*t, floor=f) for t, f in zip(th, floors))))
    ev = np.linalg.eigvals(A)
    ev = ev[ev.imag > 0]
    K = 5
    scratch = [np.empty((K + 1, K + 1), complex), np.empty(K + 1, np.int64)] + \
        [np.empty(K + 1, complex) for _ in range(5)] + [np.empty((4, K), complex)]
    started = 0
    for j in range(n):
        d1, d, err = mk.series_start(j, lam, U, C, gi, md, kk, cc, *scratch)
        if err <= mk.SERIES_TOL * abs(lam[j]):
            started += 1
            assert np.min(np.abs(ev - (lam[j] + d))) < 1e-12 * abs(lam[j])
    assert started >= n // 2


@pytest.mark.parametrize("n", [10, 40])
def test_every_poles_start_series_at_once_equals_the_start_series_of_each_pole(n):
    # series_starts (all poles at once, L D L^T without pivoting) against series_start (one pole, partial pivoting)
    from tmd_bayes.physics import _multi_kernels as mk
    from tmd_bayes.physics.fast_multi import multi_bare

    rng = np.random.default_rng(70 + n)
    b = Building.with_period(n, 360e3, 0.1 * n, 6.2e6)
    K = 5
    floors = tuple(int(f) for f in rng.choice(np.arange(1, n + 1), K, replace=False))
    th = _tuned(b, floors, rng)
    bare, extra = multi_bare(b, tuple(f - 1 for f in floors))
    lam = bare[0]
    U, _, _, gi, _, _, C, _, CT, UT = extra
    md, kk, cc = (np.ascontiguousarray(th[:, i]) for i in range(3))
    scratch = [np.empty((K + 1, K + 1), complex), np.empty(K + 1, np.int64)] + \
        [np.empty(K + 1, complex) for _ in range(5)] + [np.empty((4, K), complex)]
    Wk = np.empty((mk.starts_rows(K), n))
    d1s, ds, errs, bad = np.empty(n, complex), np.empty(n, complex), np.empty(n), np.empty(n, bool)
    mk.series_starts(lam, CT, UT, md, kk, cc, Wk, d1s, ds, errs, bad)
    assert not bad.any()
    for j in range(n):
        d1, d, err = mk.series_start(j, lam, U, C, gi, md, kk, cc, *scratch)
        assert abs(d1s[j] - d1) <= 1e-13 * abs(d1) and abs(ds[j] - d) <= 1e-12 * abs(d)
        assert (err == errs[j] == np.inf) or errs[j] == pytest.approx(err, rel=1e-9, abs=1e-300)
    # a pole whose C0 has a vanishing first pivot is marked bad (left to series_start, which pivots)
    j = n // 2
    x = -1.0 / lam[j]
    sd0 = 1.0 / (cc[0] * lam[j] + kk[0]) + x * x / md[0]
    CT2 = CT.copy()
    CT2[0, 0, 0, j] = -sd0.real
    CT2[1, 0, 0, j] = -sd0.imag
    mk.series_starts(lam, CT2, UT, md, kk, cc, Wk, d1s, ds, errs, bad)
    assert bad[j] and bad.sum() == 1


def test_the_damper_clusters_model_starts_are_its_roots_and_near_the_eigenvalues():
    # cluster_starts: the starts it gives are roots of the model determinant (checked by Newton on numpy's det of
    # the K x K model matrix) and much nearer the eigenvalues of the assembled system than the fixed-base roots
    from tmd_bayes.physics import _multi_kernels as mk
    from tmd_bayes.physics.fast_multi import multi_bare
    from tmd_bayes.workflows.bench_multi import spread_design

    n, K = 20, 5
    b = Building.with_period(n, 360e3, 0.1 * n, 6.2e6)
    floors = tuple(n - i for i in range(K))
    th = spread_design(b, K)
    md, kk, cc = (np.ascontiguousarray(th[:, i]) for i in range(3))
    bare, extra = multi_bare(b, tuple(f - 1 for f in floors))
    lam, U = bare[0], extra[0]
    c0 = -cc / (2 * md) + 1j * np.sqrt(kk / md - (cc / (2 * md)) ** 2)
    nr = n + K
    anc = np.concatenate([np.arange(n), -np.ones(K, int)])
    cen = np.concatenate([lam, c0])
    dl = np.zeros(nr, complex)
    pre = np.zeros(nr, bool)
    jan = np.concatenate([np.arange(n), np.zeros(K, int)])  # every damper nearest mode 1
    dam = np.concatenate([np.zeros(n, int), np.arange(K)])
    mk.cluster_starts(0, nr, anc, cen, dl, pre, jan, dam, lam, U, md, kk, cc, np.empty(K + 1, complex),
                      np.empty(K + 1, bool), np.empty(K + 1, np.int64))
    z = np.concatenate([cen[n:] + dl[n:], [cen[0] + dl[0]]])
    assert np.all(cen[1:n] == lam[1:n]) and np.all(dl[1:n] == 0)  # the other poles' starts untouched
    u = U[:, 0]

    def det(mu):
        s = 1 / (cc * mu + kk) + 1 / (md * mu * mu)
        return np.linalg.det(np.diag(s) + np.outer(u, u) / (mu - lam[0]) + np.outer(u.conj(), u.conj()) /
                             (mu - lam[0].conj()))

    for x in z:
        y = x
        for _ in range(30):
            h = 1e-7 * abs(y)
            step = det(y) / ((det(y + h) - det(y - h)) / (2 * h))
            y = y - step
            if abs(step) < 1e-14 * abs(y):
                break
        assert abs(y - x) < 1e-5 * abs(x)
    A, _ = state_space(*independent_matrices(b, tuple(TMD(*t, floor=f) for t, f in zip(th, floors))))
    ev = np.linalg.eigvals(A)
    ev = ev[ev.imag > 0]
    err_new = max(np.min(np.abs(ev - x)) / abs(x) for x in z)
    err_old = max(np.min(np.abs(ev - x)) / abs(x) for x in c0)
    assert err_new < 0.2 * err_old and err_new < 5e-3
    # and the solve from them takes fewer sweeps than the 5 it took from the fixed-base roots
    roots = np.empty(nr, complex)
    resid = np.empty((1, nr), complex)
    count, fail, sweeps = mk.modal_eigen(bare, extra, b.masses[[f - 1 for f in floors]], md, kk, cc, roots, resid)
    assert fail == kern.FAIL_NONE and count == nr and sweeps <= 3
    for x in ev:
        assert np.min(np.abs(roots - x)) < 1e-10 * abs(x)


@pytest.mark.parametrize("n", [10, 40])
def test_every_converged_start_s_residue_step_at_once_equals_the_one_pole_step(n):
    # series_residues (all poles at once, L D L^T without pivoting) against the one-root step of solve: E_r, E_r'
    # and the Q and P rows from _series_rows, w = E_r^-1 u by numpy, z = (-w, 1)
    from tmd_bayes.physics import _multi_kernels as mk
    from tmd_bayes.physics.fast_multi import multi_bare

    rng = np.random.default_rng(90 + n)
    b = Building.with_period(n, 360e3, 0.1 * n, 6.2e6)
    K = 5
    floors = tuple(int(f) for f in rng.choice(np.arange(1, n + 1), K, replace=False))
    th = _tuned(b, floors, rng)
    bare, extra = multi_bare(b, tuple(f - 1 for f in floors))
    lam = bare[0]
    U, Pt, Qv, gi, qi, pi, C, CPQ, CT, UT = extra
    md, kk, cc = (np.ascontiguousarray(th[:, i]) for i in range(3))
    dd = 1e-3 * lam * (rng.uniform(-1, 1, n) + 1j * rng.uniform(-1, 1, n))
    use = rng.random(n) < 0.8
    out = [np.empty(n, complex) for _ in range(4)]
    bad = np.empty(n, bool)
    mk.series_residues(lam, CT, UT, Pt, Qv, md, kk, cc, dd, use, np.empty((mk.residue_rows(K), n)), *out, bad)
    corr, xt, qs, ee = out
    assert not bad.any()
    nw = bare[1].shape[1]
    for j in np.flatnonzero(use):
        d = dd[j]
        mu = lam[j] + d
        A = np.empty((K + 1, K + 1), complex)
        Ap = np.empty((K + 1, K + 1), complex)
        val = np.zeros(nw, complex)
        mk._series_rows(j, d, mu, C, CPQ, md, kk, cc, A, Ap, val, qi, pi)
        w = np.linalg.solve(A[:K, :K], U[:, j])
        e = -1 + w @ Ap[:K, :K] @ w
        assert corr[j] == pytest.approx(-(U[:, j] @ w + d) / e, rel=1e-10)
        assert xt[j] == pytest.approx(Pt[j] - val[pi] @ w, rel=1e-10)
        assert qs[j] == pytest.approx(Qv[j] - (val[qi] - 1 / mu ** 2) @ w, rel=1e-10)
        assert ee[j] == pytest.approx(e, rel=1e-10)
