"""The paper's objective as a log-likelihood over θ = (m_d fraction, k_d MN/m, c_d MN·s/m).

Desired top-floor displacement 0 with σ_data (m); over the record samples n = 0..N-1::

    log L(θ) = - Σ_n x_top[n; θ]^2 / (2 σ^2)

(the Gaussian normalising constant -N log(σ sqrt(2π)) is dropped: it does not depend on θ).
θ is converted to SI once, here. A θ outside the support (any component <= 0, or a
non-finite value) or a θ for which RK4 is unstable gets -inf with a status code, never NaN.

This is the one likelihood of the project: the hand-written sampler, the PyMC Op, the grid
posterior and the baselines all call it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .integrators import rk4_map, rk4_spectral_radius, run_map
from .records import GroundMotion
from .structure import MEGA, TMD, Building, assemble, state_space, top_index

__all__ = ["Likelihood", "STATUS_OK", "STATUS_OUT_OF_SUPPORT", "STATUS_UNSTABLE", "STATUS_NONFINITE",
           "STATUS_NAMES", "theta_to_si"]

STATUS_OK = 0
STATUS_OUT_OF_SUPPORT = 1
STATUS_UNSTABLE = 2
STATUS_NONFINITE = 3
STATUS_NAMES = {STATUS_OK: "ok", STATUS_OUT_OF_SUPPORT: "out of support", STATUS_UNSTABLE: "RK4 unstable",
                STATUS_NONFINITE: "non-finite response"}


def theta_to_si(theta, total_mass: float) -> np.ndarray:
    """θ in paper units, shape (..., 3) -> (m_d kg, k_d N/m, c_d N s/m), same shape."""
    t = np.asarray(theta, dtype=float)
    return t * np.array([total_mass, MEGA, MEGA])


@dataclass(frozen=True, eq=False)
class Likelihood:
    """Misfit likelihood of the top-floor displacement for a building under a record.

    Parameters
    ----------
    building : Building
    record : GroundMotion
    sigma : float
        σ_data in m (paper: 0.2).
    tmd_floor : int or None
        Floor the damper hangs from (1-based; None = top).
    substeps : int
        RK4 steps per record sample.
    """

    building: Building
    record: GroundMotion
    sigma: float = 0.2
    tmd_floor: int | None = None
    substeps: int = 1

    @classmethod
    def from_model(cls, model) -> "Likelihood":
        """From a :class:`~tmd_bayes.config.ModelConfig`."""
        return cls(model.building, model.record(), model.sigma, model.tmd_floor, model.substeps)

    def tmd(self, theta) -> TMD:
        md, kd, cd = theta_to_si(theta, self.building.total_mass)
        return TMD(md, kd, cd, self.tmd_floor)

    def _in_support(self, theta) -> bool:
        t = np.asarray(theta, dtype=float)
        return t.shape == (3,) and bool(np.all(np.isfinite(t))) and bool(np.all(t > 0))

    def top_response(self, theta) -> tuple[np.ndarray | None, int]:
        """Top-floor displacement in m, shape (N,), and a status code (None unless status is OK)."""
        if not self._in_support(theta):
            return None, STATUS_OUT_OF_SUPPORT
        M, C, K = assemble(self.building, self.tmd(theta))
        A, B = state_space(M, C, K)
        if rk4_spectral_radius(A, self.record.dt, self.substeps) > 1.0:
            return None, STATUS_UNSTABLE
        z = run_map(*rk4_map(A, B, self.record.dt, self.substeps), self.record.acc)
        y = z[:, top_index(self.building)]
        if not np.all(np.isfinite(y)):
            return None, STATUS_NONFINITE
        return y, STATUS_OK

    def evaluate(self, theta) -> tuple[float, int]:
        """(log-likelihood, status); -inf unless status is STATUS_OK."""
        y, status = self.top_response(theta)
        if status != STATUS_OK:
            return -np.inf, status
        ll = -float(np.dot(y, y)) / (2.0 * self.sigma ** 2)
        if not np.isfinite(ll):
            return -np.inf, STATUS_NONFINITE
        return ll, STATUS_OK

    def __call__(self, theta) -> float:
        """log-likelihood at θ (paper units); -inf outside the support or where RK4 is unstable."""
        return self.evaluate(theta)[0]

    def loglike_batch(self, thetas) -> tuple[np.ndarray, np.ndarray]:
        """Log-likelihood of B parameter sets: thetas shape (B, 3) -> (loglike (B,), status (B,) int)."""
        thetas = np.atleast_2d(np.asarray(thetas, dtype=float))
        out = np.empty(thetas.shape[0])
        st = np.empty(thetas.shape[0], dtype=np.int8)
        for i, th in enumerate(thetas):
            out[i], st[i] = self.evaluate(th)
        return out, st
