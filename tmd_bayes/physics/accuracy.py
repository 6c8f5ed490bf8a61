"""How far an integrator is from the exact solution on a given record, and the substeps that fix it.

Every time integrator of :mod:`tmd_bayes.physics.simulate` except ``exact`` has a discretisation error that
depends on the record's step: at a coarse step Newmark's or generalized-α's top-floor RMS can be tens of per
cent off, with nothing failing. :func:`integrator_error` measures it on the run's own record: the bare
building's top-floor displacement by the integrator against the exact discretisation (first-order hold, the
input linear between samples, the same convention every integrator uses), ``max |y - y_exact| / max
|y_exact|``. It is the integrator's actual error on this record, not an estimate.

* ``rk4``: :func:`tmd_bayes.physics.fast.rk4_modal_error` (the damped modes, O(n) per sample).
* the structural integrators: each integrator's loop is a linear recurrence, and its sample-to-sample map
  (:func:`~tmd_bayes.physics.structural_integrators.sample_map`, composed over the substeps in O(log S)
  products) is run on the record. With story damping proportional to story stiffness (the paper's, and the
  height family's) the Newmark family and central difference act on each undamped mode separately
  (C = a K diagonalises with M and K), so each mode is a 1-DOF system: O(n) per sample; otherwise the whole
  bare building is run (up to :data:`FULL_MAX_FLOORS` floors).

:func:`substeps_for_accuracy` finds the substeps that bring the error under a tolerance.
"""

from __future__ import annotations

import math

import numpy as np

from tmd_bayes.physics.fast import ILL_CONDITIONED, classical_modes, rk4_modal_error
from tmd_bayes.physics.fast import substeps_for_accuracy as rk4_substeps
from tmd_bayes.physics.integrators import foh_map
from tmd_bayes.physics.records import GroundMotion
from tmd_bayes.physics.structural_integrators import DEFAULT_RHO_INF, STRUCTURAL_METHODS, sample_map
from tmd_bayes.physics.structure import Building, assemble, state_space

__all__ = ["ACCURACY_TOL", "FULL_MAX_FLOORS", "integrator_error", "substeps_for_accuracy", "accuracy_lines"]

#: the relative top-floor error above which a command warns
ACCURACY_TOL = 1e-3
#: a building without proportional damping is checked as a whole up to this many floors (O(n²) per sample)
FULL_MAX_FLOORS = 200
#: the largest substep count :func:`substeps_for_accuracy` tries
MAX_SUBSTEPS = {"rk4": 32}
DEFAULT_MAX_SUBSTEPS = 4096


def _run(Phi, G0, G1, z0, u, c):
    """y[k] = sum over the batch of c . z[k][:n], z[k+1] = Phi z[k] + G0 u[k] + G1 u[k+1] (batched)."""
    n = c.shape[-1]
    z = z0 * u[0]
    y = np.empty(u.size)
    y[0] = float(np.sum(c * z[..., :n]))
    PhiT = np.swapaxes(Phi, -1, -2)
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(u.size - 1):
            z = np.einsum("...j,...ji->...i", z, PhiT) + G0 * u[k] + G1 * u[k + 1]
            y[k + 1] = np.sum(c * z[..., :n])
    return y


class _Systems:
    """The bare building as the integrators see it: per mode (proportional damping) or whole."""

    def __init__(self, building: Building):
        top = building.n_floors - 1
        cm = classical_modes(building)
        if cm is not None:
            a, w2, phi = cm
            n = w2.size
            self.M = np.ones((n, 1, 1))
            self.K = w2.reshape(n, 1, 1)
            self.C = a * self.K
            self.L = (building.masses @ phi).reshape(n, 1)  # phi_i^T M r
            self.c = phi[top].reshape(n, 1)
        elif building.n_floors <= FULL_MAX_FLOORS:
            M, C, K = assemble(building)
            self.M, self.C, self.K = M[None], C[None], K[None]
            self.L = (M @ np.ones(M.shape[0]))[None]
            self.c = np.zeros((1, M.shape[0]))
            self.c[0, top] = 1.0
        else:
            raise ValueError(f"{building.n_floors} floors without proportional damping: too large for the "
                             f"accuracy check (at most {FULL_MAX_FLOORS})")
        self._exact = {}

    def exact(self, u, dt):
        key = (float(dt), u.tobytes())
        y = self._exact.get(key)
        if y is None:
            maps = [foh_map(*state_space(M, C, K), dt) for M, C, K in zip(self.M, self.C, self.K)]
            # state_space's input is -r u with r = ones; scale by L / M r per system (modal participation)
            n = self.M.shape[-1]
            Phi = np.stack([m[0] for m in maps])
            scale = np.concatenate([self.L / np.einsum("bij->bi", self.M)] * 2, -1)
            G0 = np.stack([m[1] for m in maps]) * scale
            G1 = np.stack([m[2] for m in maps]) * scale
            y = _run(Phi, G0, G1, np.zeros((Phi.shape[0], 2 * n)), u, self.c)
            self._exact[key] = y
        return y


def _check(method):
    if method not in ("rk4",) + STRUCTURAL_METHODS:
        raise ValueError(f"method must be rk4 or one of {', '.join(STRUCTURAL_METHODS)}, got {method!r}")


def integrator_error(method: str, building: Building, record: GroundMotion, substeps: int = 1, *,
                     rho_inf: float = DEFAULT_RHO_INF, _systems: _Systems | None = None) -> float:
    """The relative top-floor error of ``method`` on ``record`` against the exact discretisation.

    Parameters
    ----------
    method : {"rk4", "newmark", "newmark-linear", "central-difference", "generalized-alpha"}
    building : Building
        The bare building (no damper: the error is the integrator's on the structure's own modes).
    record : GroundMotion
    substeps : int
        Steps per record sample.
    rho_inf : float
        Generalized-α's spectral radius at infinity.

    Returns
    -------
    float
        ``max |y - y_exact| / max |y_exact|`` of the top-floor displacement; ``inf`` when the integrator is
        unstable at this step.

    Raises
    ------
    ValueError
        An unknown method, or a building too large for the check (no proportional damping and more than
        :data:`FULL_MAX_FLOORS` floors), or overdamped bare modes (RK4's check).
    """
    _check(method)
    if method == "rk4":
        return rk4_modal_error(building, record, substeps)
    sy = _systems or _Systems(building)
    u = np.asarray(record.acc, dtype=float)
    Phi, G0, G1, z0 = sample_map(method, sy.M, sy.C, sy.K, sy.L, float(record.dt), int(substeps), rho_inf)
    with np.errstate(all="ignore"):
        rho = np.max(np.abs(np.linalg.eigvals(Phi)))
    if not rho <= 1.0 + 1e-9:
        return math.inf
    y = _run(Phi, G0, G1, z0, u, sy.c)
    ye = sy.exact(u, record.dt)
    peak = np.max(np.abs(ye))
    if not peak > 0:
        return 0.0
    err = float(np.max(np.abs(y - ye)) / peak)
    return err if math.isfinite(err) else math.inf


def substeps_for_accuracy(building: Building, record: GroundMotion, tol: float = ACCURACY_TOL,
                          max_substeps: int | None = None, *, method: str = "rk4",
                          rho_inf: float = DEFAULT_RHO_INF):
    """The fewest substeps whose top-floor error (:func:`integrator_error`) is at most ``tol``.

    RK4: 1, 2, 3, ... up to ``max_substeps`` (default 32). The structural integrators (order 2; any substep
    count costs the same, see :func:`~tmd_bayes.physics.structural_integrators.sample_map`): doubling until the
    error is met, then bisection, up to ``max_substeps`` (default 4096); the error is taken as decreasing in
    the substeps there (true in the asymptotic range these methods reach within a few doublings).

    Returns
    -------
    (substeps, error) or (None, error at max_substeps)
    """
    _check(method)
    cap = int(max_substeps or MAX_SUBSTEPS.get(method, DEFAULT_MAX_SUBSTEPS))
    if method == "rk4":
        return rk4_substeps(building, record, tol, cap)
    sy = _Systems(building)
    errs = {}

    def e(s):
        if s not in errs:
            errs[s] = integrator_error(method, building, record, s, rho_inf=rho_inf, _systems=sy)
        return errs[s]

    lo, hi = 0, 1
    while e(hi) > tol:
        if hi >= cap:
            return None, e(cap)
        lo, hi = hi, min(2 * hi, cap)
    while hi - lo > 1:  # e(lo) > tol (or lo = 0), e(hi) <= tol
        mid = (lo + hi) // 2
        if e(mid) <= tol:
            hi = mid
        else:
            lo = mid
    return hi, e(hi)


def accuracy_lines(method: str, building: Building, record: GroundMotion, substeps: int, *,
                   rho_inf: float = DEFAULT_RHO_INF, tol: float = ACCURACY_TOL) -> list[str]:
    """What a command prints: the integrator's top-floor error on this record and, above ``tol``, a warning
    naming the substeps that would meet it ([] for ``exact``; a "not checked" line when the check cannot be
    made)."""
    if method == "exact":
        return []
    label = "RK4" if method == "rk4" else method
    try:
        err = integrator_error(method, building, record, substeps, rho_inf=rho_inf)
    except ValueError as e:  # RK4's overdamped bare modes (as before: nothing), its nearly defective ones (tall
        # non-proportionally damped buildings: said), a large non-proportional building
        if method == "rk4" and not str(e).startswith(ILL_CONDITIONED):
            return []
        return [f"{label} accuracy: not checked ({e})"]
    s_txt = f"{substeps} substep{'s' if substeps > 1 else ''}"
    lines = [f"{label} accuracy: top-floor error {err:.1e} against the exact discretization on this record (bare "
             f"building, {s_txt})"]
    if err > tol:
        s, e2 = substeps_for_accuracy(building, record, tol, method=method, rho_inf=rho_inf)
        cap = MAX_SUBSTEPS.get(method, DEFAULT_MAX_SUBSTEPS)
        fix = (f"substeps = {s} ([simulation] or --substeps) would bring it to {e2:.1e}" if s is not None
               else f"even {cap} substeps leave {e2:.1e}; use --method exact")
        lines.append(f"warning: {label} at {substeps} substep(s) is {err:.1e} off the exact solution on the top "
                     f"floor; {fix}")
    return lines
