"""Objectives with K dampers (tmd_bayes.physics.multi_outputs, MultiLikelihood with [likelihood] quantities):
against the independent dense assembly and the reference RK4 loop, and two equal dampers = one of the sums."""

import numpy as np
import pytest

from tmd_bayes.inference.likelihood import STATUS_OK, Likelihood
from tmd_bayes.inference.multi import MultiLikelihood
from tmd_bayes.inference.objective import Objective, Term
from tmd_bayes.physics.integrators import rk4_reference
from tmd_bayes.physics.multi_outputs import MultiOutputs, multi_histories, multi_output_rows
from tmd_bayes.physics.quantities import output_rows
from tmd_bayes.physics.structure import MEGA, TMD, Building, state_space

from test_multi import independent_matrices, random_dampers


def _reference(b, ds, rec, substeps=1):
    """Every DOF's displacement and velocity by the reference RK4 loop on the independent matrices, and the
    absolute floor accelerations from the equation of motion written out (M x'' = -C x' - K x - M 1 a_g)."""
    M, C, K = independent_matrices(b, ds)
    A, B = state_space(M, C, K)
    z = rk4_reference(A, B, rec.acc, rec.dt, substeps)
    d = b.n_floors + len(ds)
    x, v = z[:, :d], z[:, d:]
    acc_abs = np.linalg.solve(M, -(C @ v.T + K @ x.T)).T  # relative x'' + a_g
    return x, v, acc_abs


@pytest.mark.parametrize("n,k", [(10, 2), (10, 3), (40, 3)])
def test_quantities_of_k_dampers_equal_the_reference_loop(n, k, elcentro):
    rng = np.random.default_rng(11 * n + k)
    b = Building.with_period(n, 360e3, 0.1 * n, 6.2e6)
    ds = random_dampers(rng, b, k)
    rec = elcentro.segment(3.0)
    x, v, acc = _reference(b, ds, rec)
    out, st = multi_histories(b, ds, rec, ["acceleration", "stroke", "top_displacement", "drift", "base_shear"])
    assert st == 0
    a_scale = np.abs(acc[:, :n]).max()
    assert np.max(np.abs(out["acceleration"] - acc[:, :n])) < 1e-10 * a_scale
    strokes = np.column_stack([x[:, n + i] - x[:, t.floor - 1] for i, t in enumerate(ds)])
    assert out["stroke"].shape == (rec.n, k)
    assert np.max(np.abs(out["stroke"] - strokes)) < 1e-10 * np.abs(strokes).max()
    assert np.max(np.abs(out["top_displacement"][:, 0] - x[:, n - 1])) < 1e-10 * np.abs(x).max()
    drift = np.diff(x[:, :n], axis=1, prepend=0.0)
    assert np.max(np.abs(out["drift"] - drift)) < 1e-10 * np.abs(drift).max()
    vb = b.stiffnesses[0] * x[:, 0] + b.dampings[0] * v[:, 0]
    assert np.max(np.abs(out["base_shear"][:, 0] - vb)) < 1e-10 * np.abs(vb).max()

    # the misfit kernel: Σ of the weighted rows and each damper's peak stroke, on the fly
    obj = Objective((Term("acceleration", 2.0), Term("stroke", 0.5)))
    mo = MultiOutputs(b, rec, tuple(t.floor for t in ds), obj)
    th = np.array([[t.mass, t.stiffness, t.damping] for t in ds])
    ss, peaks, st = mo.run(th)
    assert st == 0
    want = np.sum(acc[:, :n] ** 2) / 4.0 + np.sum(strokes ** 2) / 0.25
    assert abs(ss - want) < 1e-10 * want
    np.testing.assert_allclose(peaks, np.abs(strokes).max(axis=0), rtol=1e-10, atol=0)


def test_rows_of_one_damper_equal_the_single_damper_rows(paper_building):
    for name in ("top_displacement", "displacement", "drift", "acceleration", "base_shear", "stroke"):
        a = multi_output_rows(name, paper_building, [7])
        c = output_rows(name, paper_building, 7)
        assert np.array_equal(a.S, c.S) and np.array_equal(a.P, c.P) and np.array_equal(a.d, c.d)


def test_acceleration_likelihood_of_two_equal_dampers_is_one_damper_of_the_sums(paper_building, elcentro):
    """Two dampers with the same floor and parameters, against one damper of the sums (the single-damper
    likelihood on its own modal output path): the same floor-acceleration misfit, and the same peak stroke."""
    rec = elcentro.segment(8.0)
    sig = 3.0
    obj = Objective((Term("acceleration", sig),), stroke_limit=10.0)
    tot = paper_building.total_mass
    half = np.array([0.015, 1.85, 0.1])
    two = MultiLikelihood(paper_building, rec, (9, 9), sig, objective=obj)
    one = Likelihood(paper_building, rec, sig, 9, objective=obj)
    l2, s2 = two.evaluate(np.concatenate([half, half]))
    l1, s1 = one.evaluate(2 * half)
    assert s1 == s2 == STATUS_OK
    assert abs(l2 - l1) <= 1e-10 * abs(l1)
    assert abs(two.peak_stroke(np.concatenate([half, half])) - one.peak_stroke(2 * half)) <= \
        1e-10 * one.peak_stroke(2 * half)
    # and against the reference loop on the independent matrices
    ds = tuple(TMD(half[0] * tot, half[1] * MEGA, half[2] * MEGA, 9) for _ in range(2))
    _, _, acc = _reference(paper_building, ds, rec)
    assert abs(-l2 - np.sum(acc[:, :10] ** 2) / (2 * sig * sig)) <= 1e-10 * abs(l2)


def test_stroke_limit_with_k_dampers_is_zero_likelihood_above_it(paper_building, elcentro):
    rec = elcentro.segment(6.0)
    th = np.array([0.015, 1.85, 0.1, 0.015, 2.0, 0.1])
    free = MultiLikelihood(paper_building, rec, (10, 8), 3.0, objective=Objective((Term("acceleration", 3.0),)))
    peak = free.peak_stroke(th)
    assert peak > 0
    above = MultiLikelihood(paper_building, rec, (10, 8), 3.0,
                            objective=Objective((Term("acceleration", 3.0),), stroke_limit=0.5 * peak))
    below = MultiLikelihood(paper_building, rec, (10, 8), 3.0,
                            objective=Objective((Term("acceleration", 3.0),), stroke_limit=2.0 * peak))
    assert above.evaluate(th)[0] == -np.inf and above.evaluate(th)[1] != STATUS_OK
    assert below.evaluate(th) == free.evaluate(th)
