"""Simulate a building (+ TMD) under a ground-motion record; a response object with helpers."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tmd_bayes.argcheck import describe, need_int, need_number
from tmd_bayes.errors import ArgumentError
from tmd_bayes.physics.integrators import foh_map, rk4_map, rk4_spectral_radius, run_map
from tmd_bayes.physics.quantities import UNITS, QuantitySummary, plain_quantity, row_labels, summarize
from tmd_bayes.physics.records import GroundMotion
from tmd_bayes.physics.structural_integrators import DEFAULT_RHO_INF, STRUCTURAL_METHODS, integrate
from tmd_bayes.physics.structure import TMD, Building, assemble, state_space, top_index

__all__ = ["Response", "simulate", "UnstableIntegrationError", "METHODS", "estimate_seconds", "check_work",
           "check_simulate_args"]

#: every time integrator :func:`simulate` knows; "rk4" (the paper's) is the default everywhere
METHODS = ("rk4", "exact") + STRUCTURAL_METHODS


class UnstableIntegrationError(ArithmeticError):
    """The integrator's one-step map has spectral radius > 1 for this system and step (RK4, central
    difference beyond h < 2/ω_max, Newmark linear acceleration beyond h < 2√3/ω_max)."""


#: the work model of :func:`estimate_seconds`: dense d x d products (eigenvalues, expm, the RK4 map's powers)
#: at this many d³ per second, a matrix-vector product per step at this many d² per second, and the
#: Python loop's own cost per step. Measured on a loaded 2-core machine and rounded towards fast, so a
#: refusal is a run that would clearly not finish, not a borderline one.
CUBES_PER_S = 1.0e9
SQUARES_PER_S = 5.0e8
LOOP_STEP_S = 1.0e-5
#: one substep of the RK4 map's composition loop (three small products in Python)
MAP_STEP_S = 3.0e-6
#: one substep of one mode in the compiled scalar RK4 map (the RK4 accuracy check)
SCALAR_STEP_S = 5.0e-9


def estimate_seconds(method: str, ndof: int, n_samples: int, substeps: int = 1, *, loop: bool = False,
                     accuracy: bool = False) -> float:
    """Estimated CPU seconds of one :func:`simulate` call (``loop``: RK4 as the plain per-step loop
    ``rk4_reference``, as ``tmd-bayes integrators`` runs it).

    ``ndof`` is the number of DOF (floors, plus one with a damper), ``n_samples`` the record's length. The model
    (see :data:`CUBES_PER_S`): ``exact`` ~ 25 d³ (eigenvalues, the augmented matrix exponential) + N d²;
    ``rk4`` ~ 9 d³ + 2 S d³ (the one-step map composed over the substeps) + N d²; the structural integrators
    ~ 10 (3n)³ (the amplification matrix's eigenvalues) + N S (12 n² + loop overhead); d = 2 ndof. With
    ``accuracy``, the integrator's accuracy check of the bare building (:mod:`tmd_bayes.physics.accuracy`) is
    added: RK4's compiled scalar map per mode and substep, the structural integrators' modal run.
    """
    n, N, S = float(ndof), float(n_samples), float(substeps)
    d = 2.0 * n
    if accuracy:
        if method == "exact":
            return 0.0
        if method == "rk4":  # rk4_modal_error at S, and substeps_for_accuracy's 1..32
            return n * (S + 32 * 33 / 2) * SCALAR_STEP_S + 33 * N * n * 4e-8
        return 40 * N * (n * 1e-7 + LOOP_STEP_S) + 10 * n * n / CUBES_PER_S  # per mode: a 3 x 3 map
    if method == "exact":
        return 25 * d ** 3 / CUBES_PER_S + N * 2 * d * d / SQUARES_PER_S
    if method == "rk4" and not loop:  # the map is composed substep by substep (integrators.rk4_map)
        return (9 + 2 * S) * d ** 3 / CUBES_PER_S + S * MAP_STEP_S + N * 2 * d * d / SQUARES_PER_S + N * LOOP_STEP_S
    if method == "rk4":
        return 9 * d ** 3 / CUBES_PER_S + N * S * (8 * d * d / SQUARES_PER_S + 4 * LOOP_STEP_S)
    return 10 * (3 * n) ** 3 / CUBES_PER_S + N * S * (12 * n * n / SQUARES_PER_S + LOOP_STEP_S)


def check_work(seconds: float, what: str) -> None:
    """Refuse (:class:`~tmd_bayes.errors.WorkError`, one line naming ``what``) work estimated beyond
    :func:`tmd_bayes.fileio.time_limit`."""
    from tmd_bayes.fileio import require_time

    require_time(seconds, what)


def check_simulate_args(building, tmd, record, method, substeps, rho_inf) -> tuple[int, float]:
    """The argument checks of :func:`simulate` (TypeError / ValueError naming the argument); returns
    (substeps, rho_inf) as int and float."""
    if not isinstance(building, Building):
        raise TypeError(f"building must be a tmd_bayes.Building (e.g. tb.load_model(path).building), got "
                        f"{describe(building)}")
    several = isinstance(tmd, (tuple, list)) and len(tmd) > 0 and all(isinstance(t, TMD) for t in tmd)
    if tmd is not None and not isinstance(tmd, TMD) and not several:
        raise TypeError(f"tmd must be a tmd_bayes.TMD, a tuple of them (several dampers) or None (e.g. "
                        f"model.tmd('reference') or TMD.from_paper_units(md, kd, cd, building)), got {describe(tmd)}")
    if not isinstance(record, GroundMotion):
        raise TypeError(f"record must be a tmd_bayes.GroundMotion (e.g. tb.load_record(path) or model.record()), "
                        f"got {describe(record)}")
    if not isinstance(method, str) or method not in METHODS:
        raise ArgumentError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    return need_int("substeps", substeps, minimum=1), need_number("rho_inf", rho_inf, 0.0, 1.0)


@dataclass(frozen=True, eq=False)
class Response:
    """Displacements and velocities of every DOF at the record's sample times.

    Attributes
    ----------
    time : ndarray, shape (N,)  s
    disp : ndarray, shape (N, ndof)  m, relative to the ground; floors 1..n then the damper
    vel : ndarray, shape (N, ndof)  m/s
        Both raise :class:`UnstableIntegrationError` when the integration is unstable (no array of
        NaNs is ever handed out).
    top : int
        0-based index of the top floor in the DOF axis.
    method : str
        One of :data:`METHODS`.
    spectral_radius : float
        Of the one-step map (> 1 means the recurrence is unstable).
    stable : bool
        False when the map is unstable; then nothing is stored, and ``disp``, ``vel`` and every helper raise.
    reason : str
        Why it is unstable, naming the method's stability limit ('' when stable or for RK4's own message).
    """

    time: np.ndarray
    _disp: np.ndarray | None
    _vel: np.ndarray | None
    top: int
    method: str
    spectral_radius: float
    stable: bool
    dt: float
    substeps: int = 1
    reason: str = ""
    building: Building | None = None
    tmd: TMD | None = None
    acc_g: np.ndarray | None = None

    def quantity(self, name: str, story_heights=None) -> np.ndarray:
        """A response quantity (:mod:`~tmd_bayes.physics.quantities`) computed the plain way from these
        histories: shape (N, rows), SI (drift a ratio where ``story_heights`` in m are given)."""
        self._check()
        if self.building is None or self.acc_g is None:
            raise ValueError("this Response was not made by simulate(): it has no building and record")
        return plain_quantity(name, self.building, self.tmd, self.disp, self.vel, self.acc_g,
                              story_heights=story_heights)

    def summary(self, name: str, story_heights=None) -> QuantitySummary:
        """Peak and RMS per row of a quantity, with the floor or story of the peak."""
        y = self.quantity(name, story_heights)
        unit = "-" if name == "drift" and story_heights is not None else UNITS[name]
        dl = None
        if name == "stroke" and isinstance(self.tmd, (tuple, list)):  # several dampers
            from tmd_bayes.physics.multi import damper_labels

            dl = damper_labels(self.building, self.tmd)
        return summarize(name, y, row_labels(name, self.building.n_floors, dl), unit)

    def __post_init__(self):
        if not self.stable:  # an unstable integration keeps no (NaN) arrays
            object.__setattr__(self, "_disp", None)
            object.__setattr__(self, "_vel", None)

    @property
    def disp(self) -> np.ndarray:
        """Displacements in m, shape (N, ndof); raises :class:`UnstableIntegrationError` when unstable."""
        self._check()
        return self._disp

    @property
    def vel(self) -> np.ndarray:
        """Velocities in m/s, shape (N, ndof); raises :class:`UnstableIntegrationError` when unstable."""
        self._check()
        return self._vel

    def _check(self):
        if not self.stable and self.reason:
            raise UnstableIntegrationError(self.reason)
        if not self.stable:
            raise UnstableIntegrationError(
                f"RK4 is unstable for this system at h = {self.dt / self.substeps:g} s (spectral radius "
                f"of the one-step map {self.spectral_radius:.6g} > 1); use more substeps or method='exact'")

    @property
    def top_disp(self) -> np.ndarray:
        """Top-floor displacement in m, shape (N,)."""
        self._check()
        return self.disp[:, self.top]

    def peak(self, dof: int | None = None) -> float:
        """max |x| in m of a DOF (default: the top floor)."""
        self._check()
        return float(np.max(np.abs(self.disp[:, self.top if dof is None else dof])))

    def rms(self, dof: int | None = None) -> float:
        """Root mean square of x in m over the record (default: the top floor)."""
        self._check()
        x = self.disp[:, self.top if dof is None else dof]
        return float(np.sqrt(np.mean(x * x)))

    def misfit(self, sigma: float) -> float:
        """The paper's sum-of-squares misfit J = sum_n x_top[n]^2 / (2 sigma^2) (dimensionless)."""
        x = self.top_disp
        return float(np.dot(x, x) / (2.0 * sigma * sigma))


def simulate(building: Building, tmd: TMD | None, record: GroundMotion, *, method: str = "rk4",
             substeps: int = 1, rho_inf: float = DEFAULT_RHO_INF) -> Response:
    """Response of the building (with an optional TMD) to the record.

    Parameters
    ----------
    building : Building
    tmd : TMD, tuple of TMD, or None
        A tuple (or list) is several dampers (:mod:`tmd_bayes.physics.multi`; DOFs floors then dampers).
    record : GroundMotion
        Ground acceleration in m/s^2.
    method : {"rk4", "exact", "newmark", "newmark-linear", "central-difference", "generalized-alpha"}
        ``rk4``: the paper's RK4 at the record's step (``substeps`` steps per sample, input linearly
        interpolated). ``exact``: exact discretization for the linearly interpolated input. The others: the
        structural integrators of :mod:`tmd_bayes.physics.structural_integrators` (plain per-step loops).
    substeps : int
        Integrator steps per sample interval (ignored by ``exact``).
    rho_inf : float
        Generalized-α's spectral radius at infinite frequency, in [0, 1] (other methods ignore it).

    Returns
    -------
    Response
        Zero initial conditions. If the integrator is unstable, ``stable`` is False, nothing is integrated
        and ``disp``, ``vel``, ``peak()``, ... raise :class:`UnstableIntegrationError` (no NaN arrays).

    Raises
    ------
    TypeError
        An argument of the wrong type (a path instead of a Building, a tuple instead of a TMD), naming it.
    ValueError
        A bad method, substeps or rho_inf; :class:`~tmd_bayes.errors.WorkError` (a ValueError) when the
        estimated work (:func:`estimate_seconds`) exceeds :func:`tmd_bayes.fileio.time_limit`.
    """
    substeps, rho_inf = check_simulate_args(building, tmd, record, method, substeps, rho_inf)
    ndof = building.n_floors + (tmd is not None)
    check_work(estimate_seconds(method, ndof, record.n, substeps),
               f"simulate(method={method!r}, substeps={substeps}) of {ndof} DOF over {record.n:,} samples")
    M, C, K = assemble(building, tmd)
    A, B = state_space(M, C, K)
    ndof = M.shape[0]
    if method in STRUCTURAL_METHODS:
        res = integrate(method, M, C, K, record.acc, record.dt, int(substeps), rho_inf=rho_inf)
        return Response(record.time, res.x, res.v, top_index(building), method, res.spectral_radius, res.stable,
                        record.dt, int(substeps), res.reason, building, tmd, np.asarray(record.acc, dtype=float))
    if method == "rk4":
        rho = rk4_spectral_radius(A, record.dt, substeps)
        stable = rho <= 1.0
        maps = rk4_map(A, B, record.dt, substeps) if stable else None
    else:
        Phi, G0, G1 = maps = foh_map(A, B, record.dt)
        rho = float(np.max(np.abs(np.linalg.eigvals(Phi))))
        stable = True
    if stable:
        z = run_map(*maps, record.acc)
        if not np.all(np.isfinite(z)):  # cannot happen for rho <= 1, but never return silent NaNs
            stable = False
    if not stable:
        return Response(record.time, None, None, top_index(building), method, rho, False, record.dt, int(substeps))
    return Response(record.time, z[:, :ndof], z[:, ndof:], top_index(building), method, rho, stable,
                    record.dt, int(substeps), "", building, tmd, np.asarray(record.acc, dtype=float))
