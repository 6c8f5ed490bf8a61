"""The fast path at any height: the secular eigen-solver, the tridiagonal RK4 fallback, the height family."""

import numpy as np
import pytest

from tmd_bayes.config import load_model
from threadpoolctl import threadpool_limits

from tmd_bayes.design.baselines import classical_tmd, den_hartog, first_mode
from tmd_bayes.inference.likelihood import STATUS_OK, STATUS_UNSTABLE, Likelihood
from tmd_bayes.physics import _kernels as kern
from tmd_bayes.physics.fast import FastModel
from tmd_bayes.physics.integrators import rk4_reference, rk4_spectral_radius
from tmd_bayes.physics.records import named_record
from tmd_bayes.physics.structure import MEGA, TONNE, TMD, Building, assemble, state_space

SEED = 20241212
REL_TOL = 1e-10


def rel_err(y, yr):
    return float(np.max(np.abs(np.asarray(y) - yr)) / np.max(np.abs(yr)))


@pytest.fixture(scope="module")
def elcentro():
    return named_record("elcentro")


def _random_building(rng, n):
    """±30 % random masses, stiffnesses and dampings about the paper's floor."""
    return Building(360 * TONNE * rng.uniform(0.7, 1.3, n), 650 * MEGA * rng.uniform(0.7, 1.3, n),
                    6.2 * MEGA * rng.uniform(0.7, 1.3, n))


def _thetas(rng, b, floor, m, n_unstable=5):
    """m damper parameter sets (SI) within ±50 % of Den Hartog's for 1-6 % of the mass at ``floor``,
    the last ``n_unstable`` of them very light and heavily damped (RK4 unstable at 0.02 s)."""
    mode = first_mode(b, floor)
    md = b.total_mass * rng.uniform(0.01, 0.06, m)
    fr, zeta = den_hartog(md / mode.modal_mass)
    wd = fr * mode.omega
    th = np.column_stack([md, md * wd ** 2 * rng.uniform(0.5, 1.5, m), 2 * zeta * md * wd * rng.uniform(0.5, 1.5, m)])
    if n_unstable:
        th[m - n_unstable:, 0] = b.total_mass * 1e-5
        th[m - n_unstable:, 2] = th[m - n_unstable:, 0] * rng.uniform(200.0, 400.0, n_unstable)  # c_d/m_d > 140/s
    return th


# record samples compared with the plain loop per height (the loop costs ~(2n)^2 per step)
SEGMENT = {1: 300, 2: 300, 3: 300, 10: 200, 40: 120, 100: 60, 300: 25}


@pytest.mark.parametrize("n", sorted(SEGMENT))
def test_fast_path_equals_reference_loop_on_random_buildings(elcentro, n):
    """Random non-uniform buildings, the damper on a random floor, 100 parameter sets: the fast path is the
    plain RK4 loop's answer to 1e-10, and RK4 instability is reported where the reference reports it."""
    rng = np.random.default_rng(SEED + n)
    b = _random_building(rng, n)
    floor = int(rng.integers(1, n + 1))
    rec = elcentro.segment((SEGMENT[n] - 1) * elcentro.dt)
    fast = Likelihood(b, rec, tmd_floor=floor)
    th = _thetas(rng, b, floor, 100)
    paper = th / np.array([b.total_mass, MEGA, MEGA])
    Y, st = fast.top_response_batch(paper)
    worst = 0.0
    for i in range(th.shape[0]):
        M, C, K = assemble(b, TMD(*th[i], floor))
        A, B = state_space(M, C, K)
        y1, st1 = fast.top_response(paper[i])
        assert st1 == st[i]
        # the reference's stability test (LAPACK on (2n+2)^2) for all sets up to 40 floors, above for the
        # unstable five and three others; the response is compared with the plain loop for every stable set
        if n <= 40 or i < 3 or i >= th.shape[0] - 5:
            with threadpool_limits(1):
                unstable = rk4_spectral_radius(A, rec.dt) > 1.0
            assert st[i] == (STATUS_UNSTABLE if unstable else STATUS_OK), i
        if st[i] == STATUS_OK:
            yr = rk4_reference(A, B, rec.acc, rec.dt)[:, n - 1]
            worst = max(worst, rel_err(Y[i], yr), rel_err(y1, yr))
    assert worst < REL_TOL
    assert np.count_nonzero(st == STATUS_UNSTABLE) == 5
    assert fast.fast_stats.fallbacks == 0


@pytest.mark.parametrize("n", [100, 300])
def test_fast_path_equals_tridiagonal_loop_over_the_whole_record(elcentro, n):
    """The whole record (1,560 samples) on tall random buildings: fast path = the compiled tridiagonal RK4
    loop (itself the plain loop's answer, below) to 1e-10."""
    rng = np.random.default_rng(SEED + 7 * n)
    b = _random_building(rng, n)
    floor = int(rng.integers(1, n + 1))
    fm = FastModel(b, elcentro, tmd_floor=floor)
    th = _thetas(rng, b, floor, 20, n_unstable=0)
    Y, st, ss, fail = fm.run_batch(th, want_y=True)
    assert np.all(fail == kern.FAIL_NONE) and np.all(st == STATUS_OK)
    for i in range(th.shape[0]):
        yt, stt, sst, _ = fm.tridiagonal(th[i])
        assert stt == STATUS_OK and rel_err(Y[i], yt) < REL_TOL and ss[i] == pytest.approx(sst, rel=1e-10)


@pytest.mark.parametrize("n,floor,substeps", [(1, 1, 1), (3, 2, 2), (12, 5, 1), (40, 40, 3)])
def test_tridiagonal_fallback_equals_reference_loop(elcentro, n, floor, substeps):
    rng = np.random.default_rng(SEED + 100 * n)
    b = _random_building(rng, n)
    rec = elcentro.segment(4.0)
    fm = FastModel(b, rec, tmd_floor=floor, substeps=substeps)
    for th in _thetas(rng, b, floor, 4, n_unstable=0):
        y, st, ss, rho = fm.tridiagonal(th)
        M, C, K = assemble(b, TMD(*th, floor))
        A, B = state_space(M, C, K)
        yr = rk4_reference(A, B, rec.acc, rec.dt, substeps)[:, n - 1]
        assert st == STATUS_OK and rel_err(y, yr) < 1e-12 and ss == pytest.approx(yr @ yr, rel=1e-12)
        exact = rk4_spectral_radius(A, rec.dt, substeps)
        assert fm.spectral_radius(th) == pytest.approx(exact, rel=1e-9)
        # the fallback's own decision: the O(n) bound certifies stability (returned as 1.0) or the radius
        assert (rho == 1.0 and exact <= 1.0) or rho == pytest.approx(exact, rel=1e-9)
    # unstable: detected from the eigenvalues, no response
    md = 1e-5 * b.total_mass
    y, st, _, rho = fm.tridiagonal(np.array([md, 1e3, 3000.0 * md]))
    assert st == STATUS_UNSTABLE and y is None and rho > 1.0


@pytest.mark.parametrize("n", [20, 50, 100, 200, 500, 1000])
def test_no_fallback_for_uniform_buildings_near_den_hartog(elcentro, n):
    """Uniform buildings up to 1,000 floors (the height family, T1 = 0.1 N s), 3 % damper on the top floor:
    no parameter set within ±50 % of Den Hartog's damper (each parameter) falls back; eigenvalues checked."""
    rng = np.random.default_rng(SEED + n)
    b = Building.with_period(n, 360 * TONNE, 0.1 * n, 6.2 * MEGA)
    rec = elcentro.segment(2.0)  # the fallback is decided before the recurrence
    fm = FastModel(b, rec)
    dh = classical_tmd(b, 0.03 * b.total_mass, "den_hartog")
    base = np.array([dh.mass, dh.stiffness, dh.damping])
    m = 40
    th = base * rng.uniform(0.5, 1.5, size=(m, 3))
    _, st, _, fail = fm.run_batch(th)
    assert np.count_nonzero(fail) == 0 and fm.stats.fallbacks == 0 and fm.stats.evaluations == m
    assert np.all(st == STATUS_OK)
    if n <= 100:  # the eigenvalues against LAPACK
        lam, sweeps = fm.eigenvalues(th[0])
        M, C, K = assemble(b, TMD(*th[0]))
        ref = np.linalg.eigvals(state_space(M, C, K)[0])
        assert sweeps > 0 and lam.size == ref.size
        assert max(np.min(np.abs(ref - z)) / abs(z) for z in lam) < 1e-9


def test_height_family_period_and_model_files_store_den_hartog():
    for n in (1, 10, 37):
        b = Building.with_period(n, 360 * TONNE, 0.1 * n, 6.2 * MEGA)
        M, _, K = assemble(b)
        w1 = np.sqrt(np.linalg.eigvalsh(np.linalg.solve(np.sqrt(M), np.linalg.solve(np.sqrt(M), K).T))[0])
        assert 2 * np.pi / w1 == pytest.approx(0.1 * n, rel=1e-10)
    for n in (20, 50, 100):
        model = load_model(f"models/paper_{n}story.toml")
        b = model.building
        assert b.n_floors == n and np.all(b.stiffnesses == b.stiffnesses[0])
        ref = model.cases["reference"]
        assert ref.md_frac == 0.03
        dh = classical_tmd(b, 0.03 * b.total_mass, "den_hartog", model.tmd_floor)
        assert ref.kd_MN_m == pytest.approx(dh.stiffness / MEGA, rel=1e-6)
        assert ref.cd_MNs_m == pytest.approx(dh.damping / MEGA, rel=1e-6)


def test_stiffness_rule_and_explicit_stiffness_are_exclusive(tmp_path):
    from tmd_bayes.config import ConfigError

    text = open("models/paper_20story.toml").read().replace(
        "period_per_floor_s = 0.1", "period_per_floor_s = 0.1\nstory_stiffness_MN_per_m = 600.0")
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=r"\[building\] period_per_floor_s: give either"):
        load_model(p)
    p.write_text(open("models/paper_20story.toml").read().replace("period_per_floor_s = 0.1",
                                                                  "period_per_floor_s = -1.0"))
    with pytest.raises(ConfigError, match=r"\[building\] period_per_floor_s = -1.0: must be > 0"):
        load_model(p)


def test_rk4_modal_error_is_the_dense_error_and_picks_substeps():
    """The modal RK4 error estimate equals RK4 against the exact (first-order-hold) map on the dense state
    matrix; substeps_for_accuracy returns the fewest substeps under the tolerance."""
    from tmd_bayes.physics.fast import rk4_modal_error, substeps_for_accuracy
    from tmd_bayes.physics.integrators import foh_map, run_map

    rec = named_record("elcentro").segment(12.0)
    b = Building.paper()
    M, C, K = assemble(b)
    A, B = state_space(M, C, K)
    ye = run_map(*foh_map(A, B, rec.dt), rec.acc)[:, 9]
    errs = {}
    for s in (1, 2, 3):
        yr = rk4_reference(A, B, rec.acc, rec.dt, s)[:, 9]
        errs[s] = rk4_modal_error(b, rec, s)
        assert errs[s] == pytest.approx(rel_err(yr, ye), rel=1e-6)
    tol = 0.5 * (errs[1] + errs[2])
    assert substeps_for_accuracy(b, rec, tol) == (2, errs[2])
    assert substeps_for_accuracy(b, rec, 1.0) == (1, errs[1])


def test_simulate_prints_rk4_accuracy_and_warns(capsys):
    from tmd_bayes.cli import main

    assert main(["simulate", "models/paper_20story.toml", "--tmd", "reference"]) == 0
    out = capsys.readouterr().out
    assert "RK4 accuracy: top-floor error" in out and "warning: RK4" not in out

    # a stiff building: RK4 at the record step is unstable on its high modes; the warning names the substeps
    text = open("models/paper_10story.toml").read().replace("story_stiffness_MN_per_m = 650.0",
                                                             "story_stiffness_MN_per_m = 2700.0")
    import pathlib, tempfile

    with tempfile.TemporaryDirectory() as d:
        p = pathlib.Path(d) / "stiff.toml"
        p.write_text(text)
        assert main(["simulate", str(p), "--tmd", "none"]) == 0
    out = capsys.readouterr().out
    assert "RK4 accuracy: top-floor error inf" in out
    assert "warning: RK4 at 1 substep(s) is inf off the exact solution on the top floor; substeps = 2" in out


@pytest.mark.parametrize("n", [40, 300])
def test_truncated_far_field_series_matches_the_direct_pole_sums(n):
    """The secular sums with as many Taylor terms as the offset needs (_secular._taylor_terms) against the
    direct sums over all 2n poles but the anchor, at offsets from 1e-12 to just inside the series' radius:
    values, the derivative of row 0 and the near-pole Aberth sum."""
    from tmd_bayes.physics import _secular as sec
    from tmd_bayes.physics.fast import bare_modes

    rng = np.random.default_rng(31)
    b = Building.with_period(n, 360 * TONNE, 0.1 * n, 6.2 * MEGA)
    bm = bare_modes(b, n - 1, outputs=(n - 1, n // 2))
    lam, W, lo, hi, H, D = bm.kernel_args
    assert np.all(D > 0)  # the series is in use at these heights
    nw = W.shape[0]
    val = np.empty(nw, dtype=complex)
    der = np.empty(max(nw, 2), dtype=complex)
    worst = 0.0
    dworst = 0.0
    terms = []
    for j in rng.choice(n, size=12, replace=False):
        for rho in (1e-12, 1e-6, 1e-3, 0.05, 0.19):
            delta = rho * D[j] * np.exp(1j * rng.uniform(0, 2 * np.pi))
            mu = lam[j] + delta
            sec._rest_sums(j, delta, mu, lam, W, lo, hi, H, D, nw, val, der)
            others = np.arange(n) != j
            t_up = 1.0 / (mu - lam[others])
            t_lo = 1.0 / (mu - lam.conj())
            ref = W[:, others] @ t_up + W.conj() @ t_lo
            dref = -(W[0, others] @ t_up ** 2 + W[0].conj() @ t_lo ** 2)
            near = np.arange(lo[j], hi[j] + 1)
            near = near[near != j]
            sref = np.sum(1.0 / (mu - lam[near]))
            scale = np.abs(W[:, others]) @ np.abs(t_up) + np.abs(W) @ np.abs(t_lo)
            dscale = np.abs(W[0, others]) @ np.abs(t_up) ** 2 + np.abs(W[0]) @ np.abs(t_lo) ** 2
            worst = max(worst, float(np.max(np.abs(val - ref) / scale)))
            dworst = max(dworst, abs(der[0] - dref) / dscale)
            assert abs(der[1] - sref) <= 1e-13 * np.sum(np.abs(1.0 / (mu - lam[near])))
            terms.append(sec._taylor_terms(rho))
    # rounding of the precomputed coefficients (the series' tail left off is below 1e-17 of these scales)
    assert worst < 1e-13 and dworst < 1e-12
    assert min(terms) < 5 and max(terms) == sec.NTAY  # small offsets take few terms, the radius all of them
