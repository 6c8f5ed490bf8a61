"""The modal fast path of the response-quantity objectives (:mod:`tmd_bayes.physics.fast_outputs`) against the
reference: the plain RK4 loop (``integrators.rk4_reference``) and the plain quantity formulas
(``quantities.plain_quantity``), i.e. ``Likelihood(engine="reference")``, to 1e-10 relative in Σ y² and the
peak stroke, with identical status. Cases: the paper's building under El Centro (damper on top; story damping
proportional to stiffness, tridiagonal eigenproblem) and a non-uniform 5-story building with the damper on
floor 3 (non-proportional damping, LAPACK bare modes), drift as a drift ratio there. The fallback (the
compiled tridiagonal RK4 loop with output rows) is checked the same way, reached through the acceptance tests.
"""

import numpy as np
import pytest

from tmd_bayes.inference.likelihood import STATUS_OK, STATUS_STROKE, STATUS_UNSTABLE, Likelihood
from tmd_bayes.inference.objective import Objective, Term
from tmd_bayes.physics.quantities import QUANTITIES
from tmd_bayes.physics.structure import Building

HEIGHTS = (4.5, 3.8, 3.6, 3.6, 3.4)
SIGMA = {"top_displacement": 0.05, "displacement": 0.05, "drift": 0.004, "acceleration": 1.5,
         "base_shear": 5e6, "stroke": 0.1}


def nonuniform():
    return Building(np.array([420.0, 380.0, 350.0, 300.0, 260.0]) * 1e3,
                    np.array([800.0, 700.0, 560.0, 480.0, 300.0]) * 1e6,
                    np.array([7.0, 6.0, 5.0, 4.0, 3.0]) * 1e6)


@pytest.fixture(scope="module")
def cases(elcentro):
    # (building, record, damper floor, story heights, θ in paper units: m_d fraction, k_d MN/m, c_d MN s/m)
    bn = nonuniform()
    return {"paper": (Building.paper(), elcentro, None, None, (0.03, 3.7129, 0.197)),
            "nonuniform": (bn, elcentro.segment(12.0), 3, HEIGHTS, (40e3 / bn.total_mass, 1.9, 0.09))}


def pair(case, objective, **kw):
    b, rec, floor, _, _ = case
    return (Likelihood(b, rec, 0.2, floor, 1, "fast", objective=objective, **kw),
            Likelihood(b, rec, 0.2, floor, 1, "reference", objective=objective, **kw))


def term(q, heights):
    ratio = q == "drift" and heights is not None
    return Term(q, 0.004 if ratio else SIGMA[q], ratio)


@pytest.mark.parametrize("name", ["paper", "nonuniform"])
@pytest.mark.parametrize("q", QUANTITIES)
def test_each_quantity_modal_equals_reference(cases, name, q):
    case = cases[name]
    heights = case[3]
    obj = Objective((term(q, heights),), stroke_limit=10.0, story_heights=heights)
    fast, ref = pair(case, obj)
    th = np.asarray(case[4]) * fast._scale
    ss_f, pk_f, st_f = fast._general(th)
    ss_r, pk_r, st_r = ref._general(th)
    assert st_f == st_r == STATUS_OK
    assert ss_f == pytest.approx(ss_r, rel=1e-10, abs=0)
    assert pk_f == pytest.approx(pk_r, rel=1e-10, abs=0)
    assert fast.fast_outputs.stats.evaluations == 1 and fast.fast_outputs.stats.fallbacks == 0  # the modal path ran
    # the forced fallback (tridiagonal RK4 loop with output rows) agrees too
    st_t, ss_t, pk_t, _ = fast.fast_outputs.run(th, force_fallback=True)
    assert st_t == STATUS_OK
    assert ss_t == pytest.approx(ss_r, rel=1e-10, abs=0) and pk_t == pytest.approx(pk_r, rel=1e-10, abs=0)


def test_only_the_floors_the_rows_need(cases):
    b, rec, floor, heights, _ = cases["nonuniform"]  # damper on floor 3 (index 2)

    def floors(*qs, limit=None):
        obj = Objective(tuple(term(q, None) for q in qs), stroke_limit=limit)
        return Likelihood(b, rec, 0.2, floor, 1, "fast", objective=obj).fast_outputs.floors

    assert floors("stroke") == (2,)
    assert floors("base_shear") == (0,)
    assert floors("base_shear", limit=0.5) == (0, 2)
    assert floors("top_displacement", limit=0.5) == (2, 4)  # the paper's row + the damper floor for the stroke
    assert floors("drift", "acceleration") == tuple(range(5))


@pytest.mark.parametrize("name", ["paper", "nonuniform"])
def test_multi_quantity_with_stroke_limit_status_identical(cases, name):
    case = cases[name]
    heights = case[3]
    qs = ("drift", "acceleration", "base_shear", "stroke")
    m0, k0, c0 = case[4]
    ref_pk = pair(case, Objective((term("drift", heights),), stroke_limit=10.0, story_heights=heights))[1]
    peak0 = ref_pk._general(np.asarray(case[4]) * ref_pk._scale)[1]
    obj = Objective(tuple(term(q, heights) for q in qs), stroke_limit=0.9 * peak0, story_heights=heights)
    fast, ref = pair(case, obj)
    thetas = [(m0, k0, c0),                 # beyond the stroke limit (90 % of its own peak)
              (3 * m0, 3 * k0, 6 * c0),     # a heavier, stiffer, more damped damper: within it
              (0.5 * m0, 0.5 * k0, 0.3 * c0),
              (0.01, 5000.0, 0.1)]          # RK4 unstable (damper frequency far above 2.8 / h)
    statuses = []
    fallbacks = []
    for th in thetas:
        lf, sf = fast.evaluate(th)
        lr, sr = ref.evaluate(th)
        assert sf == sr
        statuses.append(sf)
        if sr == STATUS_OK:
            assert lf == pytest.approx(lr, rel=1e-10, abs=0)
        else:
            assert lf == lr == -np.inf
        ss_f, pk_f, _ = fast._general(np.asarray(th) * fast._scale)
        ss_r, pk_r, _ = ref._general(np.asarray(th) * ref._scale)
        if sr in (STATUS_OK, STATUS_STROKE):
            assert ss_f == pytest.approx(ss_r, rel=1e-10, abs=0) and pk_f == pytest.approx(pk_r, rel=1e-10, abs=0)
        fallbacks.append(fast.fast_outputs.stats.fallbacks)
    assert statuses[0] == STATUS_STROKE and statuses[-1] == STATUS_UNSTABLE and STATUS_OK in statuses
    # the three stable θ ran the modal path (the far-off stiff damper may defeat the eigen-iteration: then
    # the fallback's stability test gave the status, as on the top-displacement path)
    assert fallbacks[2] == 0
    # batch API (the samplers) gives the same
    ll, st = fast.loglike_batch(np.array(thetas))
    assert st.tolist() == statuses


@pytest.mark.parametrize("name", ["paper", "nonuniform"])
def test_fallback_by_the_acceptance_tests_equals_reference(cases, name):
    """An impossible identity tolerance sends every θ to the tridiagonal loop (the modal-identity rule)."""
    case = cases[name]
    heights = case[3]
    b, rec, floor, _, th0 = case
    obj = Objective((term("drift", heights), term("acceleration", heights)), stroke_limit=10.0,
                    story_heights=heights)
    fast, ref = pair(case, obj)
    from tmd_bayes.physics.fast_outputs import FastOutputs
    fo = FastOutputs(b, rec, fast._rows, floor, 1, stroke=True, tolerances=(1e-10, 0.0, 20.0))
    th = np.asarray(th0) * fast._scale
    st, ss, pk, fail = fo.run(th)
    assert fail == 5  # modal basis ill-conditioned: the identities' test
    ss_r, pk_r, st_r = ref._general(th)
    assert st == st_r == STATUS_OK
    assert ss == pytest.approx(ss_r, rel=1e-10, abs=0) and pk == pytest.approx(pk_r, rel=1e-10, abs=0)
    # unstable θ through the fallback: the status from the fallback's own stability test
    st_u, _, _, _ = fo.run(np.array([0.01, 5000.0, 0.1]) * fast._scale, force_fallback=True)
    assert st_u == STATUS_UNSTABLE


@pytest.mark.parametrize("floor", [1, 4])
@pytest.mark.parametrize("theta", [(0.03, 3.0, 5.0), (0.001, 0.1, 0.001), (0.2, 20.0, 2.0)],
                         ids=["overdamped-damper", "tiny-damper", "heavy-damper"])
def test_lower_floor_and_real_damper_roots(elcentro, floor, theta):
    """Paper building, damper on floor 1 or 4: an overdamped damper (c_d far above 2 sqrt(k_d m_d): the damper
    pair of eigenvalues is real), a tiny one and a heavy one; every quantity at once, stroke included."""
    qs = ("drift", "acceleration", "base_shear", "stroke")
    obj = Objective(tuple(term(q, None) for q in qs), stroke_limit=10.0)
    fast, ref = pair((Building.paper(), elcentro, floor, None, theta), obj)
    th = np.asarray(theta) * fast._scale
    ss_f, pk_f, st_f = fast._general(th)
    ss_r, pk_r, st_r = ref._general(th)
    assert st_f == st_r == STATUS_OK
    assert ss_f == pytest.approx(ss_r, rel=1e-10, abs=0) and pk_f == pytest.approx(pk_r, rel=1e-10, abs=0)
    assert fast.fast_outputs.stats.fallbacks == 0
    if theta[2] == 5.0:
        assert fast.fast_model.eigenvalues(th)[0].imag.tolist().count(0.0) == 2  # the real damper pair


@pytest.mark.parametrize("N", [2, 3, 63, 64, 65, 130, 257])
def test_block_edges_modal_equals_the_tridiagonal_loop(elcentro, N):
    """The modal output kernel works on blocks of 64 samples: records shorter than, equal to and just past a
    block (and the stroke's peak in the last, partial block) against the O(n) tridiagonal loop."""
    from tmd_bayes.physics import _output_kernels as okern
    from tmd_bayes.physics.fast_outputs import FastOutputs
    from tmd_bayes.physics.records import GroundMotion

    assert okern.OUT_BLOCK == 64
    b = nonuniform()
    acc = np.asarray(elcentro.acc[:N], dtype=float).copy()
    acc[-1] = 40.0 * np.sign(acc[-1] or 1.0)  # a kick at the last sample: the peak stroke lies in the last block
    rec = GroundMotion(acc, elcentro.dt, f"elcentro[:{N}]")
    obj = Objective((term("drift", HEIGHTS), term("acceleration", HEIGHTS)), stroke_limit=10.0,
                    story_heights=HEIGHTS)
    fast = Likelihood(b, rec, 0.2, 3, 1, "fast", objective=obj)
    fo = FastOutputs(b, rec, fast._rows, 3, 1, stroke=True)
    th = np.array([40e3 / b.total_mass, 1.9, 0.09]) * fast._scale
    st, ss, pk, fail = fo.run(th)
    st_t, ss_t, pk_t, _ = fo.run(th, force_fallback=True)
    assert fail == 0 and st == st_t == STATUS_OK
    assert ss == pytest.approx(ss_t, rel=1e-11, abs=1e-300)
    assert pk == pytest.approx(pk_t, rel=1e-11, abs=1e-12)  # m: at 2 samples the stroke is 0 to rounding
