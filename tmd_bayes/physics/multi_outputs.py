"""Response quantities with K dampers: output rows over the state of building + K dampers, and the paper's RK4
(the dense one-step map of the assembled system) with those rows evaluated on the fly.

The state is z = (x_1..x_n, x_d,1..x_d,K, then the velocities), relative to the ground, the dampers in the set's
order (:mod:`tmd_bayes.physics.multi`). Every quantity of :mod:`tmd_bayes.physics.quantities` has its rows
y = S z + P z' + d u here too; ``stroke`` has one row per damper, x_d,i - x_f(i). The top-displacement objective
with K dampers runs on the rank-K modal path (:mod:`tmd_bayes.physics.fast_multi`); every other objective
(floor acceleration, drift, base shear, the strokes, a stroke limit) runs here, on the dense RK4 map
z[n+1] = Phi z[n] + G0 u[n] + G1 u[n+1] of :func:`tmd_bayes.physics.integrators.rk4_map` -- the same RK4 as
the modal path's fallback, O((n + K)^2) per record sample, with no state history stored
(:func:`dense_rows_misfit`). :func:`multi_histories` returns the rows' histories (for peaks and RMS).

All values SI.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tmd_bayes.physics import _kernels as kern
from tmd_bayes.physics._output_kernels import dense_rows_misfit
from tmd_bayes.physics.integrators import rk4_map, rk4_spectral_radius
from tmd_bayes.physics.multi import as_dampers, assemble_dampers, damper_floors, damper_labels
from tmd_bayes.physics.quantities import UNITS, OutputRows, QuantityError, _check, _heights, row_labels
from tmd_bayes.physics.records import GroundMotion
from tmd_bayes.physics.structure import TMD, Building, state_space

__all__ = ["multi_output_rows", "weighted_multi_rows", "dense_rows_misfit", "multi_histories",
           "MultiOutputs"]


def multi_output_rows(name: str, building: Building, floors, *, story_heights=None,
                      damper_names=None) -> OutputRows:
    """Output rows of quantity ``name`` over the state of the building with dampers on ``floors``
    (1-based, None = top; one entry per damper, K >= 0).

    Parameters
    ----------
    name : str
        A quantity of :data:`tmd_bayes.physics.quantities.QUANTITIES`.
    building : Building
    floors : sequence of int or None
    story_heights : float or sequence, optional
        Turns drift into the drift ratio (as :func:`tmd_bayes.physics.quantities.output_rows`).
    damper_names : sequence of str, optional
        Labels of the stroke rows (default :func:`tmd_bayes.physics.multi.damper_labels`).

    Returns
    -------
    OutputRows
        S, P of shape (r, 2 (n + K)); for one damper the rows equal
        :func:`tmd_bayes.physics.quantities.output_rows`' (the stroke: one row).

    Raises
    ------
    QuantityError
        An unknown quantity, or a stroke without a damper.
    """
    floors = list(floors)
    K = len(floors)
    _check(name, K > 0)
    probe = tuple(TMD(1.0, 1.0, 0.0, f) for f in floors)
    f0 = damper_floors(building, probe)
    n = building.n_floors
    ndof = n + K
    dim = 2 * ndof
    unit = UNITS[name]
    labels = row_labels(name, n)
    if name == "top_displacement":
        S = np.zeros((1, dim))
        S[0, n - 1] = 1.0
    elif name in ("displacement", "drift"):
        S = np.zeros((n, dim))
        S[np.arange(n), np.arange(n)] = 1.0
        if name == "drift":
            S[np.arange(1, n), np.arange(n - 1)] = -1.0
            h = _heights(story_heights, n)
            if h is not None:
                S /= h[:, None]
                unit = "-"
    elif name == "base_shear":
        S = np.zeros((1, dim))
        S[0, 0] = building.stiffnesses[0]
        S[0, ndof] = building.dampings[0]
    elif name == "stroke":
        S = np.zeros((K, dim))
        S[np.arange(K), n + np.arange(K)] = 1.0
        S[np.arange(K), f0] = -1.0
        labels = list(damper_names) if damper_names is not None else damper_labels(building, probe)
    else:  # acceleration: x_j'' + a_g = (A z + B u)_(ndof + j) + u
        S = np.zeros((n, dim))
    P = np.zeros_like(S)
    d = np.zeros(S.shape[0])
    if name == "acceleration":
        P[np.arange(n), ndof + np.arange(n)] = 1.0
        d[:] = 1.0
    for a in (S, P, d):
        a.setflags(write=False)
    return OutputRows(name, S, P, d, labels, unit)


def weighted_multi_rows(objective, building: Building, floors) -> OutputRows:
    """All terms of ``objective`` (:class:`tmd_bayes.inference.objective.Objective`) stacked over the state
    with dampers on ``floors``, each row divided by its term's σ: log L = -Σ_n |C z[n] + D u[n]|² / 2."""
    rows = [multi_output_rows(t.quantity, building, floors,
                              story_heights=objective.story_heights if t.ratio else None) for t in objective.terms]
    w = np.concatenate([np.full(r.n_rows, 1.0 / t.sigma) for r, t in zip(rows, objective.terms)])
    S = np.concatenate([r.S for r in rows]) * w[:, None]
    P = np.concatenate([r.P for r in rows]) * w[:, None]
    dd = np.concatenate([r.d for r in rows]) * w
    labels = [f"{t.quantity} {lab}" for r, t in zip(rows, objective.terms) for lab in r.labels]
    return OutputRows("objective", S, P, dd, labels, "-")


def _maps(building, tmds, dt, substeps):
    M, Cm, Km = assemble_dampers(building, tmds)
    A, B = state_space(M, Cm, Km)
    rho = rk4_spectral_radius(A, dt, substeps)  # small matrices: the caller's single-threaded BLAS (no
    Phi, G0, G1 = rk4_map(A, B, dt, substeps)   # threadpool_limits per θ: it costs more than the work)
    return A, B, Phi, G0, G1, rho


def multi_histories(building: Building, tmds, record: GroundMotion, names, *, substeps: int = 1,
                    story_heights=None) -> tuple[dict, int]:
    """The histories of quantities ``names`` with the dampers ``tmds`` (None, a TMD or a sequence of them;
    none at all is the bare building) under ``record``: the paper's RK4 at the record's step.

    Returns
    -------
    out : dict
        {name: ndarray (N, r)} in SI, rows as :func:`multi_output_rows` (empty when not stable).
    status : int
        0 ok, 2 RK4 unstable (spectral radius > 1), 3 non-finite.
    """
    ds = as_dampers(tmds)
    floors = [d.floor for d in ds]
    A, B, Phi, G0, G1, rho = _maps(building, ds, record.dt, substeps)
    if rho > 1.0:
        return {}, kern.ST_UNSTABLE
    u = np.ascontiguousarray(record.acc, dtype=float)
    Z = np.empty((u.size, Phi.shape[0]))
    with np.errstate(all="ignore"):
        kern.dense_states(np.ascontiguousarray(Phi.T), G0, G1, u, Z)
    if not np.all(np.isfinite(Z)):
        return {}, kern.ST_NONFINITE
    out = {}
    for nm in names:
        rows = multi_output_rows(nm, building, floors, story_heights=story_heights)
        C, D = rows.matrices(A, B)
        out[nm] = np.einsum("nk,rk->nr", Z, C) + u[:, None] * D[None, :]
    return out, kern.ST_OK


@dataclass(frozen=True, eq=False)
class MultiOutputs:
    """θ-independent data of a K-damper objective on the dense RK4 map: building, record, floors (1-based),
    the weighted rows (:func:`weighted_multi_rows`) and the substeps.

    Parameters
    ----------
    building : Building
    record : GroundMotion
    floors : tuple of int or None
    objective : Objective
        :class:`tmd_bayes.inference.objective.Objective` (its σ are folded into the rows).
    substeps : int
    """

    building: Building
    record: GroundMotion
    floors: tuple
    objective: object
    substeps: int = 1
    rows: OutputRows = field(init=False, repr=False)

    def __post_init__(self):
        probe = tuple(TMD(1.0, 1.0, 0.0, f) for f in self.floors)
        f0 = damper_floors(self.building, probe)
        if f0.size == 0:
            raise QuantityError("MultiOutputs: need at least one damper")
        object.__setattr__(self, "floors", tuple(int(f) + 1 for f in f0))
        object.__setattr__(self, "rows", weighted_multi_rows(self.objective, self.building, self.floors))
        n = self.building.n_floors
        object.__setattr__(self, "_sd", np.arange(n, n + f0.size, dtype=np.int64))
        object.__setattr__(self, "_sf", f0.astype(np.int64))
        object.__setattr__(self, "_u", np.ascontiguousarray(self.record.acc, dtype=float))

    @property
    def k(self) -> int:
        """Number of dampers."""
        return len(self.floors)

    def tmds(self, thetas_si) -> tuple:
        """The dampers of θ (K, 3) SI (rows m_d kg, k_d N/m, c_d N s/m) on this model's floors."""
        th = np.asarray(thetas_si, dtype=float).reshape(self.k, 3)
        return tuple(TMD(float(t[0]), float(t[1]), float(t[2]), f) for t, f in zip(th, self.floors))

    def run(self, thetas_si) -> tuple[float, np.ndarray, int]:
        """(Σ_n Σ_r y_r² of the weighted rows, each damper's peak stroke (K,) m, status) of θ (K, 3) SI;
        status 0 ok, 2 RK4 unstable, 3 non-finite."""
        A, B, Phi, G0, G1, rho = _maps(self.building, self.tmds(thetas_si), self.record.dt, int(self.substeps))
        peaks = np.zeros(self.k)
        if rho > 1.0:
            return float("nan"), peaks, kern.ST_UNSTABLE
        C, D = self.rows.matrices(A, B)
        with np.errstate(all="ignore"):
            ss = dense_rows_misfit(np.ascontiguousarray(Phi.T), G0, G1, self._u, np.ascontiguousarray(C),
                                   np.ascontiguousarray(D), self._sd, self._sf, peaks)
        if not (np.isfinite(ss) and np.all(np.isfinite(peaks))):
            return float(ss), peaks, kern.ST_NONFINITE
        return float(ss), peaks, kern.ST_OK
