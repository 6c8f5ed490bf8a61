"""The rank-K fast path over a record suite: one eigen-solve of building + K dampers per θ, shared by every record.

The K-damper analogue of :class:`tmd_bayes.physics.fast.FastSuite`: the rank-K secular solve
(:func:`tmd_bayes.physics._multi_kernels.modal_eigen`) and the modal checks run once per θ (they depend on the
building, the floors and θ only), then each record's RK4 radius, coefficients and recurrence at its own step
(:func:`tmd_bayes.physics._kernels.suite_sumsq`). These are the kernels of a single record's
:meth:`FastMultiModel.run <tmd_bayes.physics.fast_multi.FastMultiModel.run>` in the same order, so each
record's sum of squares is bit-identical to its own rank-K path. Where the modal path gives up for θ (no
convergence, a failed check, a non-finite radius) nothing is returned and the caller runs each record on its own
model (whose fallback is the dense RK4 map).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tmd_bayes.physics import _kernels as kern
from tmd_bayes.physics import _multi_kernels as mk
from tmd_bayes.physics.fast import FastStats
from tmd_bayes.physics.compile_notice import compiling
from tmd_bayes.physics.fast_multi import damper_setup, first_call
from tmd_bayes.physics.structure import Building

__all__ = ["FastMultiSuite"]


@dataclass(frozen=True, eq=False)
class FastMultiSuite:
    """θ-independent data of the shared rank-K path for one building, a tuple of records and the damper floors.

    Parameters
    ----------
    building : Building
    records : tuple of GroundMotion
    floors : sequence of int or None
        1-based floor of each damper (None = top).
    substeps : int
    tolerances : tuple of 3 floats
        The modal checks' tolerances (as :class:`~tmd_bayes.physics.fast_multi.FastMultiModel`).
    """

    building: Building
    records: tuple
    floors: tuple
    substeps: int = 1
    tolerances: tuple = tuple(kern.DEFAULT_TOL)
    stats: FastStats = field(default_factory=FastStats, compare=False)

    def __post_init__(self):
        damper_setup(self, self.building, self.floors, self.tolerances, "FastMultiSuite")
        us = [np.ascontiguousarray(r.acc, dtype=float) for r in self.records]
        object.__setattr__(self, "_U", np.ascontiguousarray(np.concatenate(us)))
        object.__setattr__(self, "_off", np.concatenate([[0], np.cumsum([u.size for u in us])]).astype(np.int64))
        object.__setattr__(self, "_h", np.array([float(r.dt) / int(self.substeps) for r in self.records]))
        object.__setattr__(self, "_one", tuple(np.array([i], dtype=np.int64) for i in range(len(self.records))))

    @property
    def k(self) -> int:
        return len(self.floors)

    def eigen(self, thetas_si):
        """The shared part for θ (K, 3) SI (rows m_d kg, k_d N/m, c_d N s/m): (roots, residues, count), or
        None when the modal path gives up (counted in :attr:`stats`)."""
        th = np.ascontiguousarray(thetas_si, dtype=float).reshape(self.k, 3)
        m = self.building.n_floors + self.k
        roots = np.empty(m, dtype=np.complex128)
        resid = np.empty((1, m), dtype=np.complex128)
        # the columns as views, as FastMultiModel's compiled call takes them
        count, fail, _ = mk.modal_eigen(self._bare, self._extra, self._mf, th[:, 0], th[:, 1], th[:, 2], roots,
                                        resid)
        if fail == kern.FAIL_NONE:
            fail = kern.modal_checks(roots, resid, count, 0, self._tol)
        self.stats.add_one(fail)
        if fail != kern.FAIL_NONE:
            return None
        return roots, resid, count

    def run_record(self, eig, i: int, ss: np.ndarray, rho: np.ndarray) -> None:
        """Record i's RK4 radius into rho[i] and, where RK4 is stable there, its sum y^2 into ss[i] (0 where
        unstable), from :meth:`eigen`'s ``eig``. Records may run on several threads (the kernel drops the GIL)."""
        roots, resid, count = eig
        kern.suite_sumsq(roots, resid, count, 0, self._one[i], self._U, self._off, self._h, int(self.substeps), ss,
                         rho)

    def sumsq(self, thetas_si, map_records=None):
        """θ (K, 3) SI, in the support: (status (R,) int64, sum y^2 (R,)), or None when the modal path gives up.
        status as :meth:`FastMultiModel.run <tmd_bayes.physics.fast_multi.FastMultiModel.run>`'s: ST_OK,
        ST_UNSTABLE (at that record's step), ST_NONFINITE. ``map_records(fn)`` runs fn(i) for every record
        (default: in order, in this thread)."""
        if first_call():  # the first evaluation in a process may compile the kernels: say so
            with compiling("the several-dampers kernels", key="multi"):
                return self.sumsq(thetas_si, map_records)
        eig = self.eigen(thetas_si)
        if eig is None:
            return None
        R = len(self.records)
        ss = np.empty(R)
        rho = np.empty(R)
        if map_records is None:
            for i in range(R):
                self.run_record(eig, i, ss, rho)
        else:
            map_records(lambda i: self.run_record(eig, i, ss, rho))
        if not np.all(np.isfinite(rho)):
            return None  # as FastMultiModel.run: a non-finite radius is the fallback's
        status = np.full(R, kern.ST_OK, dtype=np.int64)
        status[~np.isfinite(ss)] = kern.ST_NONFINITE
        status[~(rho <= 1.0)] = kern.ST_UNSTABLE
        return status, ss

    def close(self) -> None:
        """Nothing to stop (no worker thread); for :meth:`SuiteLikelihood.close`."""
