"""Response quantities (drift, floor acceleration, base shear, stroke, every floor's displacement).

Each quantity is checked against an independent computation on the dense state-space model with the exact
discretization (``integrators.foh_map``): the test writes Newton's second law floor by floor itself
(story forces and the damper's force, no assembled matrix), and checks the absolute acceleration against
the time derivative of the exact velocity on a fine grid (a wrong feed-through term would show there).
The compiled output rows (C z + D u of the dense RK4 map) and the plain reference loop agree to 1e-10.
Cases: the paper's building under El Centro (damper on top), and a non-uniform building with the damper
on floor 3.
"""

import numpy as np
import pytest

from tmd_bayes.inference.likelihood import Likelihood
from tmd_bayes.physics.integrators import foh_map, run_map
from tmd_bayes.physics.quantities import QUANTITIES, QuantityError, output_rows, plain_quantity
from tmd_bayes.physics.records import GroundMotion
from tmd_bayes.physics.simulate import simulate
from tmd_bayes.physics.structure import TMD, Building, assemble, state_space

HEIGHTS = np.array([4.5, 3.8, 3.6, 3.6, 3.4])


def nonuniform():
    """5 floors, masses and stiffnesses that vary up the height; damper (40 t) on floor 3."""
    b = Building(np.array([420.0, 380.0, 350.0, 300.0, 260.0]) * 1e3,
                 np.array([800.0, 700.0, 560.0, 480.0, 300.0]) * 1e6,
                 np.array([7.0, 6.0, 5.0, 4.0, 3.0]) * 1e6)
    return b, TMD(40e3, 1.9e6, 0.09e6, floor=3)


CASES = ["paper", "nonuniform"]


@pytest.fixture(scope="module")
def cases(elcentro):
    b, t = nonuniform()
    return {"paper": (Building.paper(), TMD(108e3, 3.7129e6, 0.197e6), elcentro, None),
            "nonuniform": (b, t, elcentro.segment(12.0), HEIGHTS)}


def newton_by_hand(building, tmd, x, v, ag):
    """Absolute accelerations of every mass from the story and damper forces, written out floor by floor."""
    n = building.n_floors
    m, k, c = building.masses, building.stiffnesses, building.dampings
    f = tmd.floor_index(building)
    N = x.shape[0]
    force = np.zeros((N, n + 1))
    for j in range(n):  # story j joins floor j to floor j-1 (or the ground)
        below_x = x[:, j - 1] if j > 0 else 0.0
        below_v = v[:, j - 1] if j > 0 else 0.0
        fs = k[j] * (x[:, j] - below_x) + c[j] * (v[:, j] - below_v)
        force[:, j] -= fs
        if j > 0:
            force[:, j - 1] += fs
    fd = tmd.stiffness * (x[:, n] - x[:, f]) + tmd.damping * (v[:, n] - v[:, f])
    force[:, n] -= fd
    force[:, f] += fd
    masses = np.append(m, tmd.mass)
    return force / masses  # absolute: m (x'' + a_g) = forces


def independent(building, tmd, record, heights):
    """Every quantity from the exact discretization and hand-written formulas (floors, then the damper)."""
    M, C, K = assemble(building, tmd)
    A, B = state_space(M, C, K)
    z = run_map(*foh_map(A, B, record.dt), record.acc)
    nd = M.shape[0]
    x, v = z[:, :nd], z[:, nd:]
    n = building.n_floors
    acc = newton_by_hand(building, tmd, x, v, record.acc)
    drift = np.column_stack([x[:, 0]] + [x[:, j] - x[:, j - 1] for j in range(1, n)])
    out = {"top_displacement": x[:, [n - 1]], "displacement": x[:, :n],
           "drift": drift / heights if heights is not None else drift,
           "acceleration": acc[:, :n],
           # the ground carries every mass: base shear = -sum_i m_i a_i (absolute), damper included
           "base_shear": -(acc @ np.append(building.masses, tmd.mass))[:, None],
           "stroke": (x[:, n] - x[:, tmd.floor_index(building)])[:, None]}
    return out, (x, v)


@pytest.mark.parametrize("case", CASES)
def test_each_quantity_against_an_independent_exact_solution(cases, case):
    building, tmd, record, heights = cases[case]
    ref, _ = independent(building, tmd, record, heights)
    exact = simulate(building, tmd, record, method="exact")
    rk4 = simulate(building, tmd, record, method="rk4")
    rk4_2 = simulate(building, tmd, record, method="rk4", substeps=2)
    M, C, K = assemble(building, tmd)
    A, B = state_space(M, C, K)
    z = np.hstack([exact.disp, exact.vel])
    for q in QUANTITIES:
        y_ref = ref[q]
        scale = np.max(np.abs(y_ref))
        assert scale > 0
        # the plain formulas on the exact states
        np.testing.assert_allclose(exact.quantity(q, heights), y_ref, rtol=0, atol=1e-10 * scale)
        # the output rows C z + D u on the exact states
        Cq, Dq = output_rows(q, building, tmd.floor, story_heights=heights).matrices(A, B)
        np.testing.assert_allclose(z @ Cq.T + record.acc[:, None] * Dq, y_ref, rtol=0, atol=1e-10 * scale)
        # the paper's RK4 converges to it at 4th order: halving the step divides the error by ~16
        # (acceleration weighs the high modes by omega^2: 0.9 % at the record's step, 1e-5 on displacement)
        err = np.max(np.abs(rk4.quantity(q, heights) - y_ref)) / scale
        err2 = np.max(np.abs(rk4_2.quantity(q, heights) - y_ref)) / scale
        assert err < 1.5e-2 and 12 < err / err2 < 20, (q, err, err / err2)


def test_absolute_acceleration_is_the_time_derivative_of_absolute_velocity(cases):
    """On a 10x finer grid (the same piecewise-linear record): central differences of x' + v_g, v_g the
    integral of the ground acceleration, match the acceleration rows to O(h^2). A missing or doubled
    feed-through (the ground term) would be off by the PGA."""
    building, tmd, record, _ = cases["nonuniform"]
    rec = record.segment(4.0)
    r = 10
    t = np.arange((rec.n - 1) * r + 1) * rec.dt / r
    fine = GroundMotion(np.interp(t, rec.time, rec.acc), rec.dt / r, "fine")
    res = simulate(building, tmd, fine, method="exact")
    a = res.quantity("acceleration")
    vg = np.concatenate([[0.0], np.cumsum(0.5 * (fine.acc[1:] + fine.acc[:-1]) * fine.dt)])
    vabs = res.vel[:, :building.n_floors] + vg[:, None]
    d = (vabs[2:] - vabs[:-2]) / (2 * fine.dt)
    err = np.max(np.abs(d - a[1:-1])) / np.max(np.abs(a))
    assert err < 5e-3, err
    wrong = a + fine.acc[:, None]  # relative + 2 x ground: what a doubled feed-through gives
    assert np.max(np.abs(d - wrong[1:-1])) / np.max(np.abs(a)) > 0.1


@pytest.mark.parametrize("case", CASES)
def test_compiled_output_rows_agree_with_the_reference_loop(cases, case):
    building, tmd, record, heights = cases[case]
    floor = tmd.floor
    theta = np.array([tmd.mass / building.total_mass, tmd.stiffness / 1e6, tmd.damping / 1e6])
    rec = record.segment(6.0)
    ref = Likelihood(building, rec, 0.2, tmd_floor=floor, engine="reference")
    den = Likelihood(building, rec, 0.2, tmd_floor=floor, engine="dense")
    fast = Likelihood(building, rec, 0.2, tmd_floor=floor, engine="fast")
    for q in QUANTITIES:
        yr, st = ref.quantity(theta, q, story_heights=heights)
        assert st == 0
        scale = np.max(np.abs(yr))
        for other in (den, fast):
            yo, _ = other.quantity(theta, q, story_heights=heights)
            assert np.max(np.abs(yo - yr)) <= 1e-10 * scale, q


def test_summary_names_the_floor_or_story_of_the_peak(cases):
    building, tmd, record, heights = cases["nonuniform"]
    r = simulate(building, tmd, record)
    s = r.summary("drift", heights)
    y = r.quantity("drift", heights)
    j = int(np.argmax(np.max(np.abs(y), axis=0)))
    assert s.peak_at == f"story {j + 1}" and s.peak == pytest.approx(np.max(np.abs(y)))
    assert s.unit == "-" and r.summary("drift").unit == "m"
    a = r.summary("acceleration")
    assert a.peak_at.startswith("floor ") and a.rms_rows.shape == (5,)


def test_stroke_needs_a_damper_and_unknown_names_fail(paper_building, elcentro):
    r = simulate(paper_building, None, elcentro.segment(1.0))
    with pytest.raises(QuantityError, match="stroke"):
        r.quantity("stroke")
    with pytest.raises(QuantityError, match="unknown response quantity 'drfit'"):
        output_rows("drfit", paper_building)
    with pytest.raises(QuantityError, match="story heights"):
        plain_quantity("drift", paper_building, None, r.disp, r.vel, elcentro.segment(1.0).acc, story_heights=-1.0)
