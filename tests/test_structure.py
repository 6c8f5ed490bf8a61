import numpy as np
import pytest

from tmd_bayes.physics.structure import TMD, Building, StructureError, assemble, modal_analysis, state_space


def test_three_story_matrices_equal_fig4_by_hand():
    m = [1.0, 2.0, 3.0]
    k = [10.0, 20.0, 30.0]
    c = [0.1, 0.2, 0.3]
    b = Building(m, k, c)
    tmd = TMD(0.5, 4.0, 0.04)
    M, C, K = assemble(b, tmd)
    K_hand = np.array([
        [10 + 20, -20, 0, 0],
        [-20, 20 + 30, -30, 0],
        [0, -30, 30 + 4, -4],
        [0, 0, -4, 4],
    ])
    C_hand = np.array([
        [0.1 + 0.2, -0.2, 0, 0],
        [-0.2, 0.2 + 0.3, -0.3, 0],
        [0, -0.3, 0.3 + 0.04, -0.04],
        [0, 0, -0.04, 0.04],
    ])
    np.testing.assert_array_equal(M, np.diag([1.0, 2.0, 3.0, 0.5]))
    np.testing.assert_allclose(K, K_hand, rtol=0, atol=1e-15)
    np.testing.assert_allclose(C, C_hand, rtol=0, atol=1e-15)


def test_tmd_on_a_lower_floor_couples_to_that_floor():
    b = Building.uniform(3, 1.0, 10.0, 0.0)
    M, C, K = assemble(b, TMD(0.2, 2.0, 0.0, floor=2))
    assert K[1, 3] == K[3, 1] == -2.0
    assert K[1, 1] == 10 + 10 + 2
    assert K[2, 3] == 0 and K[3, 3] == 2.0


def test_state_space_form():
    b = Building.uniform(2, 2.0, 8.0, 0.5)
    M, C, K = assemble(b)
    A, B = state_space(M, C, K)
    np.testing.assert_array_equal(A[:2, 2:], np.eye(2))
    np.testing.assert_allclose(A[2:, :2], -np.linalg.solve(M, K))
    np.testing.assert_allclose(A[2:, 2:], -np.linalg.solve(M, C))
    np.testing.assert_array_equal(B, [0, 0, -1, -1])


@pytest.mark.parametrize("n", [1, 3, 10])
def test_uniform_building_periods_closed_form(n):
    m, k = 360e3, 650e6
    res = modal_analysis(Building.uniform(n, m, k, 0.0))
    j = np.arange(1, n + 1)
    omega = 2 * np.sqrt(k / m) * np.sin((2 * j - 1) * np.pi / (2 * (2 * n + 1)))
    np.testing.assert_allclose(res.omega, omega, rtol=1e-10)
    np.testing.assert_allclose(res.periods, 2 * np.pi / omega, rtol=1e-10)
    # mass-normalised shapes
    np.testing.assert_allclose(res.shapes.T @ np.diag(np.full(n, m)) @ res.shapes, np.eye(n), atol=1e-12)


def test_paper_building_fundamental_period():
    res = modal_analysis(Building.paper())
    assert res.periods[0] == pytest.approx(0.98935, rel=1e-4)


@pytest.mark.parametrize("kwargs, msg", [
    (dict(masses=[1, -1], stiffnesses=[1, 1], dampings=[0, 0]), "masses[1] = -1: must be > 0"),
    (dict(masses=[1, 1], stiffnesses=[1, 0], dampings=[0, 0]), "stiffnesses[1] = 0: must be > 0"),
    (dict(masses=[1, 1], stiffnesses=[1, 1], dampings=[0, -2]), "dampings[1] = -2: must be >= 0"),
    (dict(masses=[1, 1], stiffnesses=[1], dampings=[0, 0]), "same length"),
])
def test_building_rejects_bad_values(kwargs, msg):
    with pytest.raises(StructureError, match=msg.replace("[", r"\[").replace("]", r"\]")):
        Building(**kwargs)


def test_tmd_rejects_bad_values():
    with pytest.raises(StructureError, match="TMD mass = 0"):
        TMD(0.0, 1.0, 1.0)
    with pytest.raises(StructureError, match="the building has 2 floors"):
        assemble(Building.uniform(2, 1, 1, 0), TMD(1, 1, 1, floor=3))
