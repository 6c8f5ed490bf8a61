"""The two-mass coupled spring system of the paper's Eq. 1 (a "building" m1 and a damper m2).

    m1 x1'' + b1 x1' + k1 (x1 - L1) - k2 (x2 - x1 - L2) = 0
    m2 x2'' + b2 x2' + k2 (x2 - x1 - L2)               = 0

State y = (x1, x1', x2, x2'). The Fig. 6 values are the defaults of :class:`TwoMassParams`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.integrate import odeint

from tmd_bayes.physics.integrators import rk4

__all__ = ["TwoMassParams", "rhs", "state_matrix", "matrices", "equilibrium", "solve_odeint", "solve_rk4", "DEFAULT_Y0"]

#: initial state for the Fig. 6 run: m1 pulled 1 unit from rest, everything else at rest
DEFAULT_Y0 = (1.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class TwoMassParams:
    """Masses, springs, dampers and rest lengths (consistent units; Fig. 6 values by default)."""

    m1: float = 10.0
    m2: float = 0.3
    k1: float = 8.0
    k2: float = 3.0
    b1: float = 0.2
    b2: float = 0.8
    L1: float = 0.0
    L2: float = 0.0


def rhs(y, t, p: TwoMassParams):
    """dy/dt of Eq. 1 (odeint's argument order: y, t)."""
    x1, v1, x2, v2 = y
    f2 = p.k2 * (x2 - x1 - p.L2)
    a1 = (-p.b1 * v1 - p.k1 * (x1 - p.L1) + f2) / p.m1
    a2 = (-p.b2 * v2 - f2) / p.m2
    return np.array([v1, a1, v2, a2])


def state_matrix(p: TwoMassParams) -> np.ndarray:
    """A with  d(y - y_eq)/dt = A (y - y_eq)  (the system is linear about its equilibrium)."""
    return np.array([
        [0, 1, 0, 0],
        [-(p.k1 + p.k2) / p.m1, -p.b1 / p.m1, p.k2 / p.m1, 0],
        [0, 0, 0, 1],
        [p.k2 / p.m2, 0, -p.k2 / p.m2, -p.b2 / p.m2],
    ], dtype=float)


def matrices(p: TwoMassParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """M, C, K of Eq. 1 about the equilibrium (b1, b2 act on the absolute velocities; k2 couples the masses),
    the second-order form the structural integrators take."""
    M = np.diag([p.m1, p.m2]).astype(float)
    C = np.diag([p.b1, p.b2]).astype(float)
    K = np.array([[p.k1 + p.k2, -p.k2], [-p.k2, p.k2]], dtype=float)
    return M, C, K


def equilibrium(p: TwoMassParams) -> np.ndarray:
    """Rest state: x1 = L1, x2 = L1 + L2, at rest."""
    return np.array([p.L1, 0.0, p.L1 + p.L2, 0.0])


def solve_odeint(t, p: TwoMassParams = TwoMassParams(), y0=DEFAULT_Y0, rtol=1e-12, atol=1e-12):
    """scipy's odeint (LSODA) on the grid t; returns shape (N, 4)."""
    return odeint(rhs, np.asarray(y0, float), np.asarray(t, float), args=(p,), rtol=rtol, atol=atol)


def solve_rk4(t, p: TwoMassParams = TwoMassParams(), y0=DEFAULT_Y0):
    """Classic RK4 on the grid t; returns shape (N, 4)."""
    return rk4(lambda tt, y, pp: rhs(y, tt, pp), np.asarray(y0, float), t, args=(p,))
