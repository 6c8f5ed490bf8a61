"""The hybrid fast path (tmd_bayes/physics/hybrid.py) for tall buildings whose high damped modes are nearly
defective: low modes modal, high ones a short convolution with a kernel from a short run of the loop.

* its pieces against independent computations: the series-spring resolvent against a dense solve; the
  refined low modes are eigenpairs of the pencil; the far field from contour integrals of the resolvent and
  the hybrid eigen-solve equal the modal path's sums and solve on a building whose modes are all usable;
* the whole against the compiled tridiagonal RK4 loop (and the dense RK4 map) over the whole record, to
  1e-11, for dampers on the top and a lower floor, substeps, a record whose first sample is not 0;
* its check: a corrupted low mode is caught by the kernel's tail and the θ runs the loop; dampers it does not
  take (overdamped alone) and unstable ones give the loop's answer and status.
"""

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from tmd_bayes.design.baselines import classical_tmd
from tmd_bayes.physics import _kernels as kern
from tmd_bayes.physics import _pencil as pen
from tmd_bayes.physics import _secular as sec
from tmd_bayes.physics import hybrid as hy
from tmd_bayes.physics.fast import ILL_CONDITIONED, FastModel, bare_modes
from tmd_bayes.physics.integrators import rk4_map
from tmd_bayes.physics.records import GroundMotion, named_record
from tmd_bayes.physics.structure import TMD, Building, assemble, state_space
from tmd_bayes.workflows.bench import tapering_building

SEED = 20261224
REL_TOL = 1e-11


def rel_err(y, yr):
    return float(np.max(np.abs(np.asarray(y) - yr)) / np.max(np.abs(yr)))


@pytest.fixture(scope="module")
def elcentro():
    return named_record("elcentro")


@pytest.fixture(scope="module")
def taper300(elcentro):
    b = tapering_building(300, proportional=False)
    return b, FastModel(b, elcentro, threads=1)


def _dh(b, frac=0.03):
    t = classical_tmd(b, frac * b.total_mass, "den_hartog")
    return np.array([t.mass, t.stiffness, t.damping])


def _mkc(b):
    return tuple(np.ascontiguousarray(a, dtype=float) for a in (b.masses, b.stiffnesses, b.dampings))


def _loop(b, th, rec, f=None, substeps=1):
    m, k, c = _mkc(b)
    y = np.empty(rec.n)
    u = np.ascontiguousarray(rec.acc, dtype=float)
    kern.tridiag_rk4(m, k, c, b.n_floors - 1 if f is None else f, *th, rec.dt, substeps, u, y, True)
    return y


def test_series_spring_resolvent_is_a_dense_solve():
    rng = np.random.default_rng(SEED)
    n = 60
    b = Building(3.6e5 * rng.uniform(0.5, 1.5, n), 6.5e8 * rng.uniform(0.5, 1.5, n), 6.2e6 * rng.uniform(0.5, 1.5, n))
    m, k, c = _mkc(b)
    M, C, K = assemble(b)
    p, q, v = (np.empty(n, dtype=complex) for _ in range(3))
    for mu in (0.05 + 0.4j, -3.0 + 40.0j, -0.2 + 0.01j, 2.0 - 7.0j):
        for f in (0, 17, n - 1):
            e = np.zeros(n)
            e[f] = 1.0
            vx = np.linalg.solve(mu * mu * M + mu * C + K, e)
            g = pen.resolvent_column_springs(mu, m, k, c, f, p, q, v)
            assert g == v[f]
            assert rel_err(v, vx) < 1e-12
            # the plain twisted solve (the fallback's stability test) gives the same vector
            v2 = np.empty(n, dtype=complex)
            pen.resolvent_column(mu, m, k, c, f, p, q, v2)
            assert rel_err(v2, vx) < 1e-11


def _top_resolvent_ld(b, z):
    """[T(z)^-1]_(top, top) of the bare pencil in extended precision (numpy's long double, a 64-bit mantissa
    on x86): the Thomas algorithm on the tridiagonal T(z) = z^2 M + z C + K, independent of the package."""
    ld = np.clongdouble
    z = ld(z)
    m, k, c = (np.asarray(a, dtype=np.longdouble) for a in _mkc(b))
    n = m.size
    zs = [z * c[j] + k[j] for j in range(n)] + [ld(0)]
    piv = ld(0)
    for j in range(n):
        t = z * z * m[j] + zs[j] + zs[j + 1]
        piv = t if j == 0 else t - zs[j] * zs[j] / piv
    return 1 / piv


def test_refined_low_modes_are_eigenpairs(taper300):
    """The hybrid's low modes of the 300-floor taper: each refined eigenvalue makes the pencil singular
    (smallest singular value of T(l) at rounding of its norm: an independent dense SVD), and its weight is
    the residue of the resolvent's top-floor entry there (a central difference at l +- 1e-5 times the distance to the nearest other pole, of (z - l)
    [T(z)^-1]_ff, in extended precision)."""
    b, fm = taper300
    hm = fm.hybrid_modes
    assert fm.path == "hybrid" and hm.lam.size > 100
    M, C, K = assemble(b)
    # the lower half of the low modes (the upper ones approach COND_MAX = 1e7, and the central difference's own
    # error grows with their neighbours' residues)
    for i in (0, 1, 7, hm.lam.size // 4, hm.lam.size // 2):
        lam = hm.lam[i]
        T = lam * lam * M + lam * C + K
        s = np.linalg.svd(T, compute_uv=False)
        assert s[-1] <= 1e-13 * s[0]
        others = np.concatenate([np.delete(hm.lam, i), hm.high, hm.lam.conj()])
        delta = 1e-5 * np.min(np.abs(others - lam))
        res = 0.0
        for z in (lam + delta, lam - delta):
            res = res + 0.5 * (z - lam) * _top_resolvent_ld(b, z)
        assert abs(complex(res) - hm.W[0, i]) <= 1e-9 * abs(hm.W[0, i])  # the difference's error: ~(1e-5)^2


@pytest.mark.parametrize("n", [12, 40])
def test_far_field_from_the_resolvent_is_the_sum_over_modes(elcentro, n):
    """A non-uniform building whose damped modes are all usable: the far field from contour integrals of the
    resolvent equals the modal path's sums over the other poles, and the hybrid eigen-solve with every mode
    on the low side gives the modal path's roots and residues."""
    rng = np.random.default_rng(SEED + n)
    b = Building(3.6e5 * rng.uniform(0.7, 1.3, n), 6.5e8 * rng.uniform(0.7, 1.3, n), 6.2e6 * rng.uniform(0.3, 1.5, n))
    bm = bare_modes(b, n - 1)
    assert bm.lam.size == n and not bm.proportional
    lam, W, lo, hi, H, D = bm.kernel_args
    H2 = np.zeros_like(H)
    D2 = np.zeros_like(D)
    hyb = np.ascontiguousarray(np.vstack(_mkc(b)))
    outs = np.array([n - 1])
    hy.far_field_exact(lam, W, lo, hi, np.zeros(0, dtype=complex), hyb, outs, np.int64(n - 1), H2, D2)
    if n > 2 * sec.KWIN + 1:
        for p in range(6):
            scale = np.max(np.abs(H[:, :, p]))
            assert np.max(np.abs(H2[:, :, p] - H[:, :, p])) <= 1e-10 * scale
    th = _dh(b)
    r1, r2 = np.empty(n + 2, dtype=complex), np.empty(n + 2, dtype=complex)
    s1, s2 = np.empty((1, n + 2), dtype=complex), np.empty((1, n + 2), dtype=complex)
    c1, f1, _ = sec.eigen(lam, W, lo, hi, H, D, float(b.masses[-1]), *th, r1, s1)
    c2, f2, _ = sec.eigen_hybrid(lam, W, lo, hi, H2, D2, hyb, outs, np.int64(n - 1), float(b.masses[-1]), *th, r2, s2)
    assert f1 == f2 == sec.OK and c1 == c2 == n + 1
    assert np.max(np.abs(r2[:c1] - r1[:c1]) / np.abs(r1[:c1])) < 1e-12
    assert np.max(np.abs(s2[0, :c1] - s1[0, :c1])) < 1e-11 * np.max(np.abs(s1[0, :c1]))


def test_hybrid_equals_the_loop_and_the_dense_map_on_the_300_floor_taper(taper300, elcentro):
    b, fm = taper300
    assert fm.bare.lam.size == 0 and fm.bare.reason.startswith(ILL_CONDITIONED)
    hm = fm.hybrid_modes
    assert hm.J < 300 and hm.high.size + hm.lam.size == 300
    rng = np.random.default_rng(SEED)
    th = _dh(b) * rng.uniform(0.5, 1.5, size=(6, 3))
    ev0 = fm.stats.evaluations
    h0 = fm.stats.hybrid
    Y, st, ss, _ = fm.run_batch(th, want_y=True)
    assert np.all(st == kern.ST_OK)
    assert fm.stats.hybrid - h0 == 6 and fm.stats.fallbacks == 0 and fm.stats.evaluations - ev0 == 6
    for i in range(th.shape[0]):
        yr = _loop(b, th[i], elcentro)
        assert rel_err(Y[i], yr) < REL_TOL
        assert abs(ss[i] - yr @ yr) <= 1e-11 * (yr @ yr)
    # and one against the dense RK4 map of the assembled 301-degree-of-freedom system (the first 15 s)
    seg = elcentro.segment(15.0)
    fs = FastModel(b, seg, threads=1)
    y, _, _, _ = fs.run(th[0])
    A, B = state_space(*assemble(b, TMD(*th[0])))
    with threadpool_limits(1):
        Phi, G0, G1 = rk4_map(A, B, seg.dt, 1)
    Z = np.empty((seg.n, Phi.shape[0]))
    kern.dense_states(np.ascontiguousarray(Phi.T), G0, G1, np.ascontiguousarray(seg.acc), Z)
    assert rel_err(y, Z[:, b.n_floors - 1]) < REL_TOL
    assert fs.stats.hybrid == 1


@pytest.mark.parametrize("floor, substeps, shift", [(200, 1, 0.0), (None, 2, 0.0), (None, 1, 0.02)])
def test_hybrid_lower_floor_substeps_and_a_record_starting_off_zero(elcentro, floor, substeps, shift):
    """A damper on floor 200 of 300; two RK4 steps per sample; a record whose first sample is not 0 (its own
    kernel: the state starts at rest)."""
    n = 300
    b = tapering_building(n, proportional=False)
    rec = elcentro.segment(12.0)
    if shift:
        rec = GroundMotion(np.asarray(rec.acc) + shift, rec.dt, "shifted")
        assert rec.acc[0] != 0.0
    fm = FastModel(b, rec, tmd_floor=floor, substeps=substeps, threads=1)
    assert fm.path == "hybrid"
    th = _dh(b, 0.02)
    y, st, _, _ = fm.run(th)
    assert st == kern.ST_OK and fm.stats.hybrid == 1
    yr = _loop(b, th, rec, None if floor is None else floor - 1, substeps)
    assert rel_err(y, yr) < REL_TOL


def test_tail_check_catches_a_wrong_low_mode(taper300, elcentro):
    """A relative error of 1e-8 in one low mode's weight (its residue then off by about as much) leaves an
    undamped difference in the kernel: the θ fails the check and runs the loop, which the counters name."""
    b, fm = taper300
    hm = fm.hybrid_modes
    th = _dh(b)
    y = np.empty(elcentro.n)
    u = np.ascontiguousarray(elcentro.acc, dtype=float)
    ss, fail, tail = hy.hybrid_eval(hm, float(b.masses[-1]), *th, elcentro.dt, 1, u, y)
    assert fail == kern.FAIL_NONE and tail < hy.TAIL_TOL
    W = hm.W.copy()
    W[:, 2] *= 1.0 + 1e-8
    bad = hy.HybridModes(**{**hm.__dict__, "W": W})
    _, fail, tail = hy.hybrid_eval(bad, float(b.masses[-1]), *th, elcentro.dt, 1, u, y)
    assert fail == kern.FAIL_HYBRID_TAIL and tail > 10 * hy.TAIL_TOL
    fb = FastModel(b, elcentro, threads=1)
    object.__setattr__(fb, "_hyb", bad)
    yb, st, _, _ = fb.run(th)
    assert st == kern.ST_OK and fb.stats.fallbacks == 1 and fb.stats.hybrid == 0
    # the loop ran because the hybrid gave up: that is the one reason counted (the reasons sum to the fallbacks)
    assert fb.stats.reasons == {kern.FAIL_NAMES[kern.FAIL_HYBRID_TAIL]: 1}
    assert np.array_equal(yb, _loop(b, th, elcentro))


def test_dampers_the_hybrid_does_not_take(taper300, elcentro):
    """A damper overdamped on its own (its pair comes from identities the hybrid does not have) runs the loop;
    an unstable one (RK4 at this step) has the loop path's status."""
    b, fm = taper300
    md = 0.01 * b.total_mass
    over = np.array([md, 1e5, 5.0 * md])
    fails0 = fm.stats.fallbacks
    y, st, _, _ = fm.run(over)
    assert st == kern.ST_OK and fm.stats.fallbacks == fails0 + 1
    assert np.array_equal(y, _loop(b, over, elcentro))
    unstable = np.array([1e-5 * b.total_mass, 1e3, 1e-5 * b.total_mass * 200.0])
    loop = FastModel(b, elcentro, threads=1, hybrid=False)
    assert fm.run(unstable)[1] == loop.run(unstable)[1] == kern.ST_UNSTABLE


def test_between_the_paths_at_120_floors(elcentro):
    """At 120 floors the taper's bare modes pass but are nearly defective (condition above 1e8), and the
    coupled modes fail the modal identities for every θ: the hybrid serves those θ."""
    b = tapering_building(120, proportional=False)
    rec = elcentro.segment(15.0)
    fm = FastModel(b, rec, threads=1)
    assert fm.bare.lam.size == 120 and fm.path == "modal/hybrid"
    th = _dh(b) * np.random.default_rng(SEED + 1).uniform(0.6, 1.4, size=(4, 3))
    Y, st, _, fail = fm.run_batch(th, want_y=True)
    assert np.all(st == kern.ST_OK) and fm.stats.fallbacks == 0
    assert fm.stats.hybrid == int(np.sum(fail == kern.FAIL_MODAL_IDENTITY)) > 0
    for i in range(4):
        assert rel_err(Y[i], _loop(b, th[i], rec)) < REL_TOL


# ---- the hybrid's exact gradient (NUTS) ------------------------------------------------------------------


def _theta(b, frac=0.03):
    from tmd_bayes.physics.structure import MEGA

    t = classical_tmd(b, frac * b.total_mass, "den_hartog")
    return np.array([frac, t.stiffness / MEGA, t.damping / MEGA])


@pytest.mark.parametrize("n, floor, substeps, shift", [(300, None, 1, 0.0), (300, 200, 1, 0.0), (300, None, 2, 0.0),
                                                       (300, None, 1, 0.02), (120, None, 1, 0.0)])
def test_hybrid_gradient(elcentro, n, floor, substeps, shift):
    """The hybrid's adjoint against central finite differences of the likelihood (1e-6, the gradient issue's
    bound) and against the tridiagonal adjoint of the loop (an independent exact gradient of the same RK4,
    whose value the hybrid's equals to rounding: 1e-10); its value is evaluate's bit for bit; it is the route
    taken (FALLBACK_ROUTES) and value_and_grad (PyMC's Op) takes it too."""
    from test_gradient import richardson_fd

    from tmd_bayes.inference import gradient as G
    from tmd_bayes.inference.likelihood import STATUS_OK, Likelihood

    b = tapering_building(n, proportional=False)
    rec = elcentro.segment(15.0)
    if shift:
        rec = GroundMotion(np.asarray(rec.acc) + shift, rec.dt, "shifted")
    like = Likelihood(b, rec, 0.2, tmd_floor=floor, substeps=substeps)
    assert like.fast_model.path in ("hybrid", "modal/hybrid")
    th = _theta(b) * np.array([1.1, 0.9, 1.2])
    before = dict(G.FALLBACK_ROUTES)
    ll, g, st = G.loglike_and_grad(like, th)
    assert st == STATUS_OK and G.FALLBACK_ROUTES["hybrid"] == before["hybrid"] + 1
    assert G.FALLBACK_ROUTES["tridiagonal"] == before["tridiagonal"]
    assert ll == like.evaluate(th)[0]
    fd = richardson_fd(lambda t: like.evaluate(t)[0], th)
    assert np.max(np.abs(g - fd) / np.abs(fd)) <= 1e-6, (g, fd)
    llt, gt, _ = G.tridiagonal_loglike_and_grad(like, th)
    assert abs(llt - ll) <= 1e-12 * abs(ll)
    assert np.max(np.abs(g - gt) / np.abs(gt)) <= 1e-10
    v, gv, sv = G.value_and_grad(like, th)
    assert sv == STATUS_OK and v == ll and np.array_equal(gv, g)


def test_hybrid_gradient_statuses(taper300):
    from tmd_bayes.inference import gradient as G
    from tmd_bayes.inference.likelihood import STATUS_UNSTABLE, Likelihood

    b, fm = taper300
    like = Likelihood(b, fm.record, 0.2)
    object.__setattr__(like, "_fast", fm)
    th = [1e-5, 5e3, 1e-4]  # a light, very stiff damper: RK4 unstable at the record step
    ll, g, st = G.loglike_and_grad(like, th)
    assert st == STATUS_UNSTABLE and ll == -np.inf and np.array_equal(g, np.zeros(3))


def test_other_objectives_take_their_own_path_and_say_so(taper300, elcentro):
    """The hybrid serves the top-floor displacement only. A drift + acceleration objective on the same building
    runs the compiled tridiagonal loop with the output rows for every θ: its path is "loop", its counters name
    the building's reason (not "overdamped"), its value is the dense RK4 map's; the paper's objective says
    "hybrid" and counts the evaluation as the hybrid's."""
    from tmd_bayes.inference.likelihood import Likelihood
    from tmd_bayes.inference.objective import Objective, Term

    b, _ = taper300
    th = _dh(b) / np.array([b.total_mass, 1e6, 1e6])
    paper = Likelihood(b, elcentro, 0.2)
    assert paper.path == "hybrid" and paper.evaluate(th)[1] == 0
    assert paper.fast_stats.hybrid == 1 and paper.fast_stats.fallbacks == 0
    note = paper.path_note
    assert note.startswith("likelihood: the hybrid fast path (300 floors, bare damped modes ill-conditioned: the ")
    assert f"{paper.fast_model.hybrid_modes.J}-sample kernel" in note
    obj = Objective((Term("drift", 0.005, True), Term("acceleration", 3.0)), story_heights=(3.5,) * b.n_floors)
    other = Likelihood(b, elcentro, 0.2, objective=obj)
    ll, st = other.evaluate(th)
    ll_dense, st_dense = Likelihood(b, elcentro, 0.2, engine="dense", objective=obj).evaluate(th)
    assert st == st_dense == 0 and abs(ll - ll_dense) <= 1e-10 * abs(ll_dense)
    assert other.path == "loop" and other.fast_outputs.path == "loop"
    assert other.fast_outputs.stats.reasons == {ILL_CONDITIONED: 1}
    assert other.path_note.startswith("likelihood (drift ratio (σ 0.005) + acceleration (σ 3 m/s^2)): every "
                                      "evaluation runs the compiled tridiagonal RK4 loop with the output rows")
    assert other.fast_model.hybrid_modes is None  # not built: it would serve nothing here
    y, st = other.top_response(th)
    assert st == 0 and rel_err(y, _loop(b, _dh(b), elcentro)) < REL_TOL


def test_sample_says_which_path_the_likelihood_takes(tmp_path, capsys):
    """`tmd-bayes sample` on a model file of the tall tapering building prints the hybrid path's line before
    sampling; on the paper's building (modal path) it prints none."""
    from pathlib import Path

    from tmd_bayes.cli import main

    b = tapering_building(300, proportional=False)
    dh = _dh(b)

    def flist(a):
        return "[" + ", ".join(repr(float(x)) for x in a) + "]"

    text = (Path(__file__).resolve().parents[1] / "models" / "paper_10story.toml").read_text()
    for old, new in (("floors = 10\n", "floors = 300\n"), ("floor_mass_t = 360.0", f"floor_mass_t = {flist(b.masses / 1e3)}"),
                     ("story_stiffness_MN_per_m = 650.0", f"story_stiffness_MN_per_m = {flist(b.stiffnesses / 1e6)}"),
                     ("story_damping_MNs_per_m = 6.2", f"story_damping_MNs_per_m = {flist(b.dampings / 1e6)}"),
                     ("floor = 10 ", "floor = 300 ")):
        assert old in text
        text = text.replace(old, new, 1)
    start = f"initial = {{ m_d = 0.03, k_d = {dh[1] / 1e6:.6g}, c_d = {dh[2] / 1e6:.6g} }}"
    text = "\n".join(start if ln.startswith("initial = ") else ln for ln in text.splitlines()) + "\n"
    path = tmp_path / "taper300.toml"
    path.write_text(text)
    assert main(["sample", str(path), "--iterations", "60", "--chains", "1", "--no-progress", "--init", "paper"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("likelihood: the hybrid fast path (300 floors, bare damped modes ill-conditioned:")
    assert out[1].startswith("Metropolis-Hastings: 1 chain(s) x 60 iterations")
    assert main(["sample", "--iterations", "60", "--chains", "1", "--no-progress", "--init", "paper"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("Metropolis-Hastings: 1 chain(s) x 60 iterations")
    assert not any(ln.startswith("likelihood:") for ln in out)


def test_rk4_accuracy_line_says_not_checked_on_a_nearly_defective_building(taper300, elcentro):
    """`tmd-bayes simulate`'s RK4 accuracy line needs the bare building's modes: where they are not usable it
    says the check was not made and why (it used to print nothing, and the error named overdamped modes)."""
    from tmd_bayes.physics.accuracy import accuracy_lines
    from tmd_bayes.physics.fast import rk4_modal_error

    b, _ = taper300
    with pytest.raises(ValueError, match="^bare damped modes ill-conditioned .*: no modal error estimate$"):
        rk4_modal_error(b, elcentro, 1)
    lines = accuracy_lines("rk4", b, elcentro, 1)
    assert len(lines) == 1 and lines[0].startswith("RK4 accuracy: not checked (bare damped modes ill-conditioned")


def test_suite_likelihood_says_which_path_its_records_take(taper300, elcentro):
    """Over a suite the shared modal solve gives up on such a building for every θ; each record then takes its
    own path, which the suite's note counts and, for records on the loop, explains (a short record: the
    hybrid's kernel would cost about as much as the loop). The paper's 10-story building: no note."""
    from tmd_bayes.inference.suite import SuiteLikelihood
    from tmd_bayes.physics.suites import RecordSuite

    b, _ = taper300
    short = GroundMotion(np.ascontiguousarray(elcentro.acc[:100]), elcentro.dt, name="short")
    like = SuiteLikelihood(b, RecordSuite("two", (elcentro, short)), 0.2, aggregate="sum", threads=1)
    assert like.path_note.endswith("gives up for every θ (300 floors: bare damped modes ill-conditioned); each "
                                   "record takes its own path")
    th = _dh(b) / np.array([b.total_mass, 1e6, 1e6])
    assert like.evaluate(th)[1] == 0
    assert [m.path for m in like.members] == ["hybrid", "loop"]
    why = like.members[1].fast_model.hybrid_reason
    assert why.startswith("the high modes' kernel would be too long (")
    assert like.path_note.endswith(f"each record takes its own path: hybrid on 1, the tridiagonal RK4 loop on 1 "
                                   f"(short: {why})")
    like.close()
    ten = SuiteLikelihood(Building.with_period(10, 3.6e5, 1.0, 6.2e6), RecordSuite("one", (elcentro,)), threads=1)
    assert ten.path_note == ""
    ten.close()


def test_several_dampers_on_such_a_building_run_the_loop_and_say_so(taper300, elcentro):
    """Two dampers on the 300-floor taper: no rank-K modal path (no usable bare modes) and no hybrid (it serves
    one damper): every θ runs the K-damper tridiagonal loop, whose value is the dense RK4 map's; the counters
    name the building's reason (they said "overdamped") and the likelihood's note says so."""
    from tmd_bayes.inference.multi import MultiLikelihood

    b, _ = taper300
    dh = _dh(b)
    like = MultiLikelihood(b, elcentro, (300, 290), 0.2)
    th = np.array([0.015, dh[1] / 2e6, dh[2] / 2e6] * 2)
    ll, st = like.evaluate(th)
    _, st_d, ss_d, _ = like.fast.dense(like.theta_si(th), want_y=False)
    assert st == st_d == 0 and abs(ll + ss_d / (2 * 0.2 ** 2)) <= 1e-10 * abs(ll)
    assert like.fast.path == "loop" and like.fast.stats.reasons == {ILL_CONDITIONED: 1}
    assert like.path_note == ("likelihood: every evaluation runs the compiled 2-damper tridiagonal RK4 loop (300 "
                              "floors: bare damped modes ill-conditioned; the hybrid path serves one damper only)")
