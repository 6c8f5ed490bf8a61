"""The fast path for output rows (response quantities): Σ_n Σ_rows y² and the peak damper stroke of the RK4
answer, in the damped modal coordinates of building + TMD, for any rows y = S z + P z' + d u
(:class:`~tmd_bayes.physics.quantities.OutputRows`).

Per θ: the secular eigen-solve of :mod:`tmd_bayes.physics._secular` (as :class:`fast.FastModel`) with residue
rows for the floors the rows touch only (:func:`fast.bare_modes` ``outputs``): no trajectory of any other floor
is formed. Each row gets one coefficient per mode, c_r = (S + l P) v (v = (X, l X) the modal vector), the
damper's displacement from its floor's residue; the compiled modal recurrence
(:func:`_output_kernels.modal_outputs_run`) accumulates Σ y² and max |x_d - x_f| on the fly. Where the modal
basis is not trusted (the same acceptance tests as the top-displacement path, applied to every residue row
used), the O(n)-per-step compiled tridiagonal RK4 loop :func:`_output_kernels.tridiag_misfit` answers
instead. RK4 instability is decided from the eigenvalues (or by :meth:`fast.FastModel.spectral_radius` when
the modal path fails), as on the top-displacement path.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tmd_bayes.physics import _kernels as kern
from tmd_bayes.physics import _output_kernels as okern
from tmd_bayes.physics.fast import FastModel, FastStats, bare_modes
from tmd_bayes.physics.quantities import OutputRows
from tmd_bayes.physics.records import GroundMotion
from tmd_bayes.physics.structure import TMD, Building

__all__ = ["FastOutputs"]


def _csr(M):
    rows, cols = np.nonzero(M)
    ptr = np.zeros(M.shape[0] + 1, dtype=np.int64)
    np.add.at(ptr, rows + 1, 1)
    return np.cumsum(ptr), cols.astype(np.int64), np.ascontiguousarray(M[rows, cols], dtype=float)


@dataclass(frozen=True, eq=False)
class FastOutputs:
    """θ-independent data of the modal output path for one building, record, damper floor and rows.

    Parameters
    ----------
    building, record, tmd_floor (1-based, None = top), substeps : as :class:`fast.FastModel`.
    rows : OutputRows
        The rows (σ already folded in), over the state with a damper (2 (n + 1) columns).
    stroke : bool
        Also return the peak damper stroke max_n |x_d - x_f|.
    fast_model : FastModel, optional
        For the fallback's stability test (:meth:`FastModel.spectral_radius`); built when not given.
    """

    building: Building
    record: GroundMotion
    rows: OutputRows
    tmd_floor: int | None = None
    substeps: int = 1
    stroke: bool = False
    tolerances: tuple = tuple(kern.DEFAULT_TOL)
    fast_model: FastModel | None = None
    stats: FastStats = field(default_factory=FastStats, compare=False)

    def __post_init__(self):
        b = self.building
        n = b.n_floors
        nd = n + 1
        f = TMD(1.0, 1.0, 0.0, self.tmd_floor).floor_index(b)
        S, P = np.asarray(self.rows.S, dtype=float), np.asarray(self.rows.P, dtype=float)
        if S.shape[1] != 2 * nd:
            raise ValueError(f"rows: need {2 * nd} state columns (building + damper), got {S.shape[1]}")
        E0 = S[:, :nd]
        E1 = P[:, :nd] + S[:, nd:]
        E2 = P[:, nd:]
        used = np.flatnonzero(np.any(E0 != 0, axis=0) | np.any(E1 != 0, axis=0) | np.any(E2 != 0, axis=0))
        floors = [int(j) for j in used if j < n]
        damper = bool(self.stroke) or bool(np.any(used == n))
        if damper and f not in floors:
            floors.append(f)
        floors.sort()
        if not floors:
            floors = [f]
        cols = floors + ([n] if damper else [])
        self._set("_floors", tuple(floors))
        self._set("_rf", floors.index(f) if damper else -1)
        for name, E in (("_E0", E0), ("_E1", E1), ("_E2", E2)):
            self._set(name, np.ascontiguousarray(E[:, cols]))
        # feed-through D = P B + d, B = (0, -1 for every mass)
        self._set("_D", np.ascontiguousarray(np.append(self.rows.d - P[:, nd:].sum(axis=1), 0.0)))
        self._set("_d", np.ascontiguousarray(self.rows.d, dtype=float))
        self._set("_f", f)
        self._set("_mf", float(b.masses[f]))
        self._set("_bare", bare_modes(b, f, outputs=floors))
        self.stats.bare_reason = self._bare.reason.split(" (")[0]
        self._set("_args", self._bare.kernel_args)
        self._set("_u", np.ascontiguousarray(self.record.acc, dtype=float))
        self._set("_dt", float(self.record.dt))
        self._set("_h", float(self.record.dt) / int(self.substeps))
        tol = np.array(self.tolerances, dtype=float)
        if tol.shape != (3,):
            raise ValueError(f"tolerances: need 3 values, got {self.tolerances!r}")
        self._set("_tol", tol)
        self._set("_mkc", (np.ascontiguousarray(b.masses), np.ascontiguousarray(b.stiffnesses),
                           np.ascontiguousarray(b.dampings)))
        self._set("_csr", _csr(S) + _csr(P))
        self._set("_sdf", (n, f) if self.stroke else (-1, -1))
        if self.fast_model is None:
            object.__setattr__(self, "fast_model", FastModel(b, self.record, self.tmd_floor, int(self.substeps)))

    def _set(self, name, value):
        object.__setattr__(self, name, value)

    @property
    def path(self) -> str:
        """Which path evaluates a θ: "modal" (the modal output rows; a θ whose modes fail the checks runs the
        loop) or "loop" (the bare building has no usable modes: every θ runs the compiled tridiagonal RK4 loop
        with the rows, :func:`_output_kernels.tridiag_misfit`). The hybrid path of :class:`fast.FastModel`
        serves the top-floor displacement only, never output rows."""
        return "modal" if self._bare.lam.size else "loop"

    @property
    def floors(self) -> tuple:
        """0-based floors whose modal residues the rows use (the others are never formed)."""
        return self._floors

    def tridiagonal(self, theta_si, rho: float = -1.0):
        """The fallback for one θ (SI): (status, Σ y², peak stroke) by the compiled tridiagonal RK4 loop."""
        md, kk, cc = (float(x) for x in theta_si)
        rho = self.fast_model.fallback_radius(theta_si, rho)
        if rho > 1.0:
            return kern.ST_UNSTABLE, 0.0, np.nan
        m, k, c = self._mkc
        sd, sf = self._sdf
        with np.errstate(all="ignore"):
            ss, peak = okern.tridiag_misfit(m, k, c, self._f, md, kk, cc, self._dt, int(self.substeps), self._u,
                                            *self._csr, self._d, sd, sf)
        return self._finish(ss, peak)

    def _finish(self, ss, peak):
        ss = float(ss)
        peak = float(peak) if self.stroke else np.nan
        if not (np.isfinite(ss) and (not self.stroke or np.isfinite(peak))):
            return kern.ST_NONFINITE, ss, peak
        return kern.ST_OK, ss, peak

    def run(self, theta_si, force_fallback: bool = False):
        """One θ in SI (m_d kg, k_d N/m, c_d N s/m), in the support.

        Returns
        -------
        status : int
            0 ok, 2 RK4 unstable, 3 non-finite.
        sumsq : float
            Σ_n Σ_rows y² (0 unless OK or non-finite).
        peak : float
            max_n |x_d - x_f| in m (nan without ``stroke`` or unless OK).
        fail : int
            Why the modal path fell back to the tridiagonal loop (0: it did not; -1: forced).
        """
        th = np.ascontiguousarray(theta_si, dtype=float)
        if force_fallback:
            return (*self.tridiagonal(th), -1)
        n2 = self._bare.lam.size + 2
        R = self._E0.shape[0]
        lam = np.empty(n2, dtype=np.complex128)
        coef = np.empty((6, n2))
        A = np.empty((R, n2))
        Bm = np.empty((R, n2))
        e = np.empty(R + 1)
        sA = np.zeros(n2)
        sB = np.zeros(n2)
        nm, fail, rho, _ = okern.modal_outputs_setup(self._args, self._mf, th[0], th[1], th[2], self._h,
                                                     int(self.substeps), self._E0, self._E1, self._E2, self._D,
                                                     self._rf, self._tol, lam, coef, A, Bm, e, sA, sB)
        self.stats.add_one(fail)
        if fail != kern.FAIL_NONE:
            return (*self.tridiagonal(th, rho), int(fail))
        if rho > 1.0:
            return kern.ST_UNSTABLE, 0.0, np.nan, 0
        with np.errstate(all="ignore"):
            ss, peak = okern.modal_outputs_run(coef, nm, A, Bm, e, sA, sB, bool(self.stroke), self._u)
        return (*self._finish(ss, peak), 0)
