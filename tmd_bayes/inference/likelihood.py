"""The paper's objective as a log-likelihood over θ = (m_d fraction, k_d MN/m, c_d MN·s/m).

Desired top-floor displacement 0 with σ_data (m); over the record samples n = 0..N-1::

    log L(θ) = - Σ_n x_top[n; θ]^2 / (2 σ^2)

(the Gaussian normalising constant -N log(σ sqrt(2π)) is dropped: it does not depend on θ).
θ is converted to SI once, here. A θ outside the support (any component <= 0, or a
non-finite value) or a θ for which RK4 is unstable gets -inf with a status code, never NaN.

This is the one likelihood of the project: the hand-written sampler, the PyMC Op, the grid
posterior and the baselines all call it.

Engines (all give the same RK4 answer, to rounding):

* ``"fast"`` (default): the modal RK4 recurrence of :mod:`tmd_bayes.physics.fast` (compiled), with its dense
  fallback where the modal basis is not trustworthy;
* ``"dense"``: the dense one-step RK4 map Phi, G0, G1 of :func:`integrators.rk4_map`, compiled;
* ``"reference"``: the plain per-step numpy RK4 loop :func:`integrators.rk4_reference` (slow; tests and
  the benchmark).

RK4 is the default and the paper's method. ``method`` (the model file's ``[simulation] method``) may name another
integrator of :data:`tmd_bayes.physics.simulate.METHODS` (``exact``, ``newmark``, ``newmark-linear``,
``central-difference``, ``generalized-alpha``): the fast path and the exact gradient are RK4-only, so such a
likelihood runs that method's plain per-step loop whatever the engine (tens of ms per evaluation; :attr:`note`
says so), and an unstable step (central difference beyond h < 2/ω_max) is STATUS_UNSTABLE.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tmd_bayes.physics.fast import FastModel, FastStats
from tmd_bayes.physics.integrators import foh_map, rk4_reference, rk4_spectral_radius, run_map
from tmd_bayes.physics.records import GroundMotion
from tmd_bayes.physics.simulate import METHODS
from tmd_bayes.physics.structural_integrators import DEFAULT_RHO_INF, STRUCTURAL_METHODS, integrate
from tmd_bayes.physics.structure import MEGA, TMD, Building, assemble, state_space, top_index

__all__ = ["Likelihood", "STATUS_OK", "STATUS_OUT_OF_SUPPORT", "STATUS_UNSTABLE", "STATUS_NONFINITE",
           "STATUS_NAMES", "theta_to_si", "ENGINES"]

STATUS_OK = 0
STATUS_OUT_OF_SUPPORT = 1
STATUS_UNSTABLE = 2
STATUS_NONFINITE = 3
ENGINES = ("fast", "dense", "reference")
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
    engine : {"fast", "dense", "reference"}
        How the RK4 recurrence is run (see the module docstring); same answer to rounding.
    method : str
        The time integrator (default ``"rk4"``, the paper's). Any other runs its plain per-step loop.
    rho_inf : float
        Generalized-α's ρ∞ (used only by ``method="generalized-alpha"``).

    Notes
    -----
    Picklable: the compiled-path data (:class:`~tmd_bayes.physics.fast.FastModel`) is built lazily on first use
    and is not pickled, so a worker process rebuilds its own.
    """

    building: Building
    record: GroundMotion
    sigma: float = 0.2
    tmd_floor: int | None = None
    substeps: int = 1
    engine: str = "fast"
    method: str = "rk4"
    rho_inf: float = DEFAULT_RHO_INF

    def __post_init__(self):
        if self.engine not in ENGINES:
            raise ValueError(f"engine must be one of {', '.join(ENGINES)}, got {self.engine!r}")
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}, got {self.method!r}")
        if int(self.substeps) != self.substeps or self.substeps < 1:
            raise ValueError(f"substeps must be a positive integer, got {self.substeps!r}")
        TMD(1.0, 1.0, 0.0, self.tmd_floor).floor_index(self.building)  # a bad floor fails here, once
        object.__setattr__(self, "_scale", np.array([self.building.total_mass, MEGA, MEGA]))
        object.__setattr__(self, "_ll_factor", -1.0 / (2.0 * float(self.sigma) ** 2))

    def __getstate__(self):
        state = dict(self.__dict__)
        state.pop("_fast", None)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)

    @classmethod
    def from_model(cls, model, engine: str = "fast") -> "Likelihood":
        """From a :class:`~tmd_bayes.config.ModelConfig`."""
        return cls(model.building, model.record(), model.sigma, model.tmd_floor, model.substeps, engine,
                   model.method, getattr(model, "rho_inf", DEFAULT_RHO_INF))

    @property
    def note(self) -> str:
        """'' for RK4; otherwise one line saying which slower path this likelihood takes."""
        if self.method == "rk4":
            return ""
        what = "exact discretization (matrix exponential per θ)" if self.method == "exact" else \
            f"{self.method} plain per-step loop"
        return (f"likelihood: {what}, because [simulation] method = {self.method}; the fast path and the exact "
                f"gradient are RK4-only, so each evaluation takes tens of ms instead of ~40 µs")

    @property
    def fast_model(self) -> FastModel:
        """The θ-independent data of the compiled paths (built on first use, per process)."""
        fm = self.__dict__.get("_fast")
        if fm is None:
            fm = FastModel(self.building, self.record, self.tmd_floor, int(self.substeps))
            object.__setattr__(self, "_fast", fm)
        return fm

    @property
    def fast_stats(self) -> FastStats:
        """Counts of modal evaluations and dense fallbacks of the fast engine (this process)."""
        return self.fast_model.stats

    def tmd(self, theta) -> TMD:
        md, kd, cd = theta_to_si(theta, self.building.total_mass)
        return TMD(md, kd, cd, self.tmd_floor)

    def _in_support(self, theta) -> bool:
        t = np.asarray(theta, dtype=float)
        return t.shape == (3,) and bool(np.all(np.isfinite(t))) and bool(np.all(t > 0))

    def _si(self, theta):
        """θ -> SI array (3,), or None outside the support."""
        t = np.asarray(theta, dtype=float)
        if t.shape != (3,):
            return None
        a, b, c = float(t[0]), float(t[1]), float(t[2])
        if not (a > 0.0 and b > 0.0 and c > 0.0 and math.isfinite(a + b + c)):
            return None
        return t * self._scale

    def _other_method(self, th_si):
        """A method other than RK4, by its plain loop (or the exact map): (y or None, status)."""
        M, C, K = assemble(self.building, TMD(*(float(x) for x in th_si), self.tmd_floor))
        top = top_index(self.building)
        with np.errstate(all="ignore"):
            if self.method in STRUCTURAL_METHODS:
                r = integrate(self.method, M, C, K, self.record.acc, self.record.dt, int(self.substeps),
                              rho_inf=self.rho_inf)
                if not r.stable:
                    return None, STATUS_UNSTABLE if r.spectral_radius > 1 else STATUS_NONFINITE
                y = r.x[:, top]
            else:  # exact
                A, B = state_space(M, C, K)
                y = run_map(*foh_map(A, B, self.record.dt), self.record.acc)[:, top]
        if not np.all(np.isfinite(y)):
            return None, STATUS_NONFINITE
        return y, STATUS_OK

    def _reference(self, th_si):
        """The plain per-step loop: (y or None, status)."""
        if self.method != "rk4":
            return self._other_method(th_si)
        M, C, K = assemble(self.building, TMD(*(float(x) for x in th_si), self.tmd_floor))
        A, B = state_space(M, C, K)
        if rk4_spectral_radius(A, self.record.dt, self.substeps) > 1.0:
            return None, STATUS_UNSTABLE
        with np.errstate(all="ignore"):
            y = rk4_reference(A, B, self.record.acc, self.record.dt, self.substeps)[:, top_index(self.building)]
        if not np.all(np.isfinite(y)):
            return None, STATUS_NONFINITE
        return y, STATUS_OK

    def top_response(self, theta) -> tuple[np.ndarray | None, int]:
        """Top-floor displacement in m, shape (N,), and a status code (None unless status is OK)."""
        th = self._si(theta)
        if th is None:
            return None, STATUS_OUT_OF_SUPPORT
        if self.engine == "reference" or self.method != "rk4":
            return self._reference(th)
        y, st, _, _ = self.fast_model.run(th, want_y=True, force_dense=self.engine == "dense")
        return (y, STATUS_OK) if st == STATUS_OK else (None, int(st))

    def evaluate(self, theta) -> tuple[float, int]:
        """(log-likelihood, status); -inf unless status is STATUS_OK."""
        th = self._si(theta)
        if th is None:
            return -np.inf, STATUS_OUT_OF_SUPPORT
        if self.engine == "reference" or self.method != "rk4":
            y, st = self._reference(th)
            ss = float(np.dot(y, y)) if st == STATUS_OK else 0.0
        else:
            _, st, ss, _ = self.fast_model.run(th, want_y=False, force_dense=self.engine == "dense")
        if st != STATUS_OK:
            return -np.inf, int(st)
        ll = ss * self._ll_factor
        if not math.isfinite(ll):
            return -np.inf, STATUS_NONFINITE
        return ll, STATUS_OK

    def __call__(self, theta) -> float:
        """log-likelihood at θ (paper units); -inf outside the support or where RK4 is unstable."""
        return self.evaluate(theta)[0]

    def _batch(self, thetas, want_y):
        t = np.asarray(thetas, dtype=float)
        if t.ndim == 1:
            t = t[None, :]
        if t.ndim != 2 or t.shape[1] != 3:
            raise ValueError(f"thetas must have shape (B, 3), got {np.shape(thetas)}")
        B = t.shape[0]
        ok = np.all(np.isfinite(t), axis=1) & np.all(t > 0, axis=1)
        status = np.full(B, STATUS_OUT_OF_SUPPORT, dtype=np.int8)
        ss = np.zeros(B)
        Y = np.full((B, self.record.n), np.nan) if want_y else None
        idx = np.flatnonzero(ok)
        if self.engine == "fast" and self.method == "rk4":
            y, st, s, _ = self.fast_model.run_batch(t[idx] * self._scale, want_y=want_y)
            status[idx] = st
            ss[idx] = s
            if want_y:
                Y[idx] = y
        else:
            for i in idx:
                if self.engine == "reference" or self.method != "rk4":
                    y, st = self._reference(t[i] * self._scale)
                    s = float(np.dot(y, y)) if st == STATUS_OK else 0.0
                else:
                    y, st, s, _ = self.fast_model.run(t[i] * self._scale, want_y=want_y, force_dense=True)
                status[i] = st
                ss[i] = s
                if want_y and st == STATUS_OK:
                    Y[i] = y
        return Y, status, ss

    def loglike_batch(self, thetas) -> tuple[np.ndarray, np.ndarray]:
        """Log-likelihood of B parameter sets: thetas shape (B, 3) -> (loglike (B,), status (B,) int8).

        The same numbers as :meth:`evaluate` row by row (to rounding, < 1e-12 relative)."""
        _, status, ss = self._batch(thetas, False)
        with np.errstate(all="ignore"):
            ll = ss * self._ll_factor
        status[(status == STATUS_OK) & ~np.isfinite(ll)] = STATUS_NONFINITE
        ll[status != STATUS_OK] = -np.inf
        return ll, status

    def top_response_batch(self, thetas) -> tuple[np.ndarray, np.ndarray]:
        """Top-floor displacements of B parameter sets: thetas (B, 3) -> (Y (B, N) m, status (B,) int8).

        Rows whose status is not STATUS_OK are NaN."""
        Y, status, _ = self._batch(thetas, True)
        return Y, status
