"""The fast RK4 path with K dampers: the bare building's damped modes and a rank-K secular solve per θ.

Each damper adds one degree of freedom coupled to one floor, so the eigenvalues of building + K dampers are the
roots of the K x K secular determinant on the bare building's modes (:mod:`tmd_bayes.physics._multi_kernels`),
found by the same local Ehrlich-Aberth iteration as the one-damper solver and checked by the trace and
determinant identities; then the RK4 modal coefficients, checks and recurrence of the one-damper path
(:mod:`tmd_bayes.physics._kernels`) give the top floor's displacement, O(n + K) per record sample. Where the
modal path gives up (no convergence, an identity or a modal check fails, a damper overdamped on its own, a
building without usable modes) the compiled tridiagonal RK4 loop with K dampers is run, O(n + K) per step, where an
O(n) bound certifies RK4 stable, else the dense RK4 map of the assembled system (:meth:`FastMultiModel.tridiagonal`,
:meth:`FastMultiModel.dense`); :class:`~tmd_bayes.physics.fast.FastStats` counts those fallbacks.

One damper is the single-damper path's job (:class:`~tmd_bayes.physics.fast.FastModel`): the likelihood sends
K = 1 there, bit for bit as before. :class:`FastMultiModel` also accepts K = 1 (a cross-check of the rank-K
solver against the rank-one one).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tmd_bayes.physics import _kernels as kern
from tmd_bayes.physics import _multi_kernels as mk
from tmd_bayes.physics import _secular as sec
from tmd_bayes.physics import _stability as stab
from tmd_bayes.physics.compile_notice import compiling
from tmd_bayes.physics.fast import FastModel, FastStats, bare_modes, building_arrays, dense_run
from tmd_bayes.physics.multi import assemble_dampers, damper_floors
from tmd_bayes.physics.records import GroundMotion
from tmd_bayes.physics.structure import TMD, Building, top_index

__all__ = ["FastMultiModel", "multi_bare", "KWIN", "MERGE_RTOL"]

#: near poles each side of a root's anchor, summed directly (the rest from the far-field Taylor series); fewer than
#: the one-damper solver's because each pole here costs K(K+1)/2 + 2K sums
KWIN = 4
#: up to this many floors the far poles are summed directly (2n - 9 terms per row against up to NTAY)
DIRECT_FLOORS = 24
_NO_Y = np.empty(0)  # the y argument when no y is wanted (never written)


def multi_bare(building: Building, floors0, *, with_reason: bool = False) -> tuple:
    """The rank-K solver's θ-independent data for dampers on the 0-based ``floors0``: (bare, extra) for
    :func:`_multi_kernels.fast_one` — bare = (lam, W.T, Wr, Wi, lo, hi, H, D) with W's rows U_p U_q for the
    distinct pairs of damper floors p <= q, then Q U_p and P U_p for each distinct damper floor (dampers on one
    floor share their rows: the sums are per floor, not per damper), Wr and Wi its real and imaginary parts,
    and their far-field Taylor data (:func:`_secular.far_field`; H (2, n, nw, NTAY) its real and imaginary parts);
    extra = (U, P, Q, gi, qi, pi, C, CPQ, CT, UT), U (K, n) per damper and gi[a, b], qi[a], pi[a] the rows of W
    of dampers a, b, C (4, n, K, K) the pole-anchored roots' start series (:func:`start_series`) per pair of
    dampers, CPQ (4, n, 2, K) the same series of each damper's Q row and P row, CT (2, 4, K*K + 2K, n) C's rows
    then CPQ's (Q rows, P rows) and UT (2, K, n) U, with the poles last and real and imaginary parts apart
    (:func:`_multi_kernels.series_starts`, :func:`_multi_kernels.series_residues`).

    The modes are :func:`tmd_bayes.physics.fast.bare_modes`' (top floor as its damper floor, the damper floors
    as outputs): phi_i[r] / sqrt(a_i) = W[2 + r] / sqrt(W[0]) (a common sign per mode, which every product
    here cancels; a shear building's modes never vanish at the top floor). ``with_reason``: (bare, extra,
    reason), reason the bare modes' :attr:`~tmd_bayes.physics.fast.BareModes.reason` ('' when they are used).
    """
    floors0 = tuple(int(f) for f in floors0)
    K = len(floors0)
    n = building.n_floors
    top = n - 1
    distinct = sorted(set(floors0))
    kd = len(distinct)
    fa = np.array([distinct.index(f) for f in floors0], dtype=np.int64)
    pair = np.zeros((kd, kd), dtype=np.int64)
    r = 0
    for p in range(kd):
        for q in range(p, kd):
            pair[p, q] = pair[q, p] = r
            r += 1
    ng = r
    gi = np.ascontiguousarray(pair[fa[:, None], fa[None, :]])
    qi = ng + fa
    pi = ng + kd + fa
    nw = ng + 2 * kd
    bm = bare_modes(building, top, outputs=distinct)
    lam = bm.lam
    if lam.size == 0:
        W = np.zeros((nw, 0), dtype=np.complex128)
        z = np.zeros(0, dtype=np.complex128)
        zi = np.zeros(0, dtype=np.int64)
        bare = (z, np.ascontiguousarray(W.T), W.real.copy(), W.imag.copy(), zi, zi,
                np.zeros((2, 0, nw, sec.NTAY)), np.zeros(0))
        extra = (np.zeros((K, 0), dtype=np.complex128), z, z, gi, qi, pi, np.zeros((4, 0, K, K), dtype=np.complex128),
                 np.zeros((4, 0, 2, K), dtype=np.complex128), np.zeros((2, 4, K * K + 2 * K, 0)), np.zeros((2, K, 0)))
        return (bare, extra, bm.reason) if with_reason else (bare, extra)
    s = np.sqrt(bm.W[0])
    Ud = bm.W[2:2 + kd] / s
    U = np.ascontiguousarray(Ud[fa])
    Pt = np.ascontiguousarray(s.copy())  # phi[top] / sqrt(a) = W[0] / s = s
    Qv = np.ascontiguousarray(bm.W[1] / s)
    W = np.empty((nw, n), dtype=np.complex128)
    for p in range(kd):
        for q in range(p, kd):
            W[pair[p, q]] = Ud[p] * Ud[q]
        W[ng + p] = Qv * Ud[p]
        W[ng + kd + p] = Pt * Ud[p]
    idx = np.arange(n)
    lo = np.maximum(idx - KWIN, 0).astype(np.int64)
    hi = np.minimum(idx + KWIN, n - 1).astype(np.int64)
    H = np.zeros((n, W.shape[0], sec.NTAY), dtype=np.complex128)
    D = np.zeros(n)
    sec.far_field(lam, W, lo, hi, H, D)
    if n <= DIRECT_FLOORS:
        D[:] = 0.0  # few far poles: summing them directly (vectorised) is cheaper than the series
    Hs = np.ascontiguousarray(np.stack([H.real, H.imag]))  # real and imaginary parts (_multi_kernels.taylor_sums)
    bare = (lam, np.ascontiguousarray(W.T), np.ascontiguousarray(W.real), np.ascontiguousarray(W.imag), lo, hi, Hs, D)
    # the series coefficients per damper pair (a, b), K x K per pole (no gathers in the kernel), and of each
    # damper's Q and P rows (the residues of the roots that start converged, _multi_kernels.solve)
    S = start_series(lam, W)
    C = np.ascontiguousarray(S[:, :, gi])
    CPQ = np.ascontiguousarray(np.stack([S[:, :, qi], S[:, :, pi]], axis=2))
    # the same series and U with the poles last, real and imaginary parts apart (every pole's start at once,
    # _multi_kernels.series_starts)
    Ct = np.concatenate([C.transpose(0, 2, 3, 1).reshape(4, K * K, n), CPQ.transpose(0, 2, 3, 1).reshape(4, 2 * K, n)],
                        axis=1)
    CT = np.ascontiguousarray(np.stack([Ct.real, Ct.imag]))
    UT = np.ascontiguousarray(np.stack([U.real, U.imag]))
    extra = (U, Pt, Qv, gi, qi, pi, C, CPQ, CT, UT)
    return (bare, extra, bm.reason) if with_reason else (bare, extra)


def start_series(lam, G) -> np.ndarray:
    """C (4, n, ng): the first 4 Taylor coefficients in d of the G rows ``G`` (ng, n) summed over all 2n poles but
    the anchor pole l_j, at l_j + d: C[k, j, r] = (-1)^k sum' G[r, i] / (l_j - l_i)^(k+1) (the conjugate poles with
    the conjugate weights). They do not depend on the dampers: the per-θ start of every pole-anchored root
    (:func:`_multi_kernels.series_start`) needs no sum over the poles."""
    n = lam.size
    dd = lam[:, None] - lam[None, :]
    np.fill_diagonal(dd, np.inf)  # the anchor pole's own term left out
    t = 1.0 / dd
    tc = 1.0 / (lam[:, None] - lam.conj()[None, :])
    C = np.empty((4, n, G.shape[0]), dtype=np.complex128)
    pk, pc = t.copy(), tc.copy()
    for k in range(4):
        C[k] = (-1) ** k * (pk @ G.T + pc @ G.conj().T)
        pk *= t
        pc *= tc
    return np.ascontiguousarray(C)


#: relative tolerance on k_d / m_d and c_d / m_d under which dampers on one floor are merged
#: (:meth:`FastMultiModel.merged`)
MERGE_RTOL = 1e-12


def damper_setup(obj, building: Building, floors, tolerances, what: str):
    """The θ-independent fields a rank-K model (:class:`FastMultiModel`, and the suite's
    :class:`~tmd_bayes.physics.fast_multi_suite.FastMultiSuite`) sets on the frozen ``obj``: ``floors`` resolved
    to 1-based, ``_bare``, ``_extra`` (:func:`multi_bare`), ``_mf`` (the damper floors' masses), ``_tol``.
    Returns the 0-based damper floors. ``what`` names the class in errors."""
    f0 = damper_floors(building, tuple(TMD(1.0, 1.0, 0.0, f) for f in floors))
    if f0.size == 0:
        raise ValueError(f"{what}: need at least one damper floor")
    object.__setattr__(obj, "floors", tuple(int(f) + 1 for f in f0))
    bare, extra, reason = multi_bare(building, f0, with_reason=True)
    obj.stats.bare_reason = reason.split(" (")[0]
    object.__setattr__(obj, "_bare", bare)
    object.__setattr__(obj, "_extra", extra)
    object.__setattr__(obj, "_mf", np.ascontiguousarray(building.masses[f0], dtype=float))
    tol = np.array(tolerances, dtype=float)
    if tol.shape != (3,):
        raise ValueError(f"tolerances: need 3 values, got {tolerances!r}")
    object.__setattr__(obj, "_tol", tol)
    return f0


_CALLED: list = []


def first_call() -> bool:
    """True once per process: the first K-damper evaluation (it compiles or loads the numba kernels; wrapped in
    :func:`tmd_bayes.physics.compile_notice.compiling` so that a first run does not sit silent)."""
    if _CALLED:
        return False
    _CALLED.append(True)
    return True


def _same_ratios(a, b) -> bool:
    """Two dampers (m, k, c) with the same k / m and c / m to MERGE_RTOL."""
    wa, wb = a[1] / a[0], b[1] / b[0]
    ga, gb = a[2] / a[0], b[2] / b[0]
    return abs(wa - wb) <= MERGE_RTOL * max(abs(wa), abs(wb)) and abs(ga - gb) <= MERGE_RTOL * max(abs(ga), abs(gb))


@dataclass(frozen=True, eq=False)
class FastMultiModel:
    """θ-independent data of the fast RK4 path for one building, record and set of damper floors.

    Parameters
    ----------
    building : Building
    record : GroundMotion
    floors : sequence of int or None
        1-based floor of each damper (None = top).
    substeps : int
        RK4 steps per record sample.
    tolerances : tuple of 3 floats
        The modal path's acceptance tests (as :class:`tmd_bayes.physics.fast.FastModel`).
    """

    building: Building
    record: GroundMotion
    floors: tuple
    substeps: int = 1
    tolerances: tuple = tuple(kern.DEFAULT_TOL)
    stats: FastStats = field(default_factory=FastStats, compare=False)

    def __post_init__(self):
        damper_setup(self, self.building, self.floors, self.tolerances, "FastMultiModel")
        object.__setattr__(self, "_u", np.ascontiguousarray(self.record.acc, dtype=float))
        object.__setattr__(self, "_h", float(self.record.dt) / int(self.substeps))
        object.__setattr__(self, "_substeps", int(self.substeps))
        # dampers sharing a floor: θ whose dampers there have one frequency and damping ratio are merged
        # (:meth:`merged`), on the models of the merged floors (made when first needed)
        object.__setattr__(self, "_shared", len(set(self.floors)) < len(self.floors))
        object.__setattr__(self, "_sub", {})

    @property
    def k(self) -> int:
        """Number of dampers."""
        return len(self.floors)

    @property
    def path(self) -> str:
        """Which path evaluates a θ: "modal" (the rank-K modal path; a θ it gives up on runs the loop) or "loop"
        (the bare building has no usable modes, :attr:`stats` ``bare_reason`` says why: every θ runs the
        K-damper tridiagonal RK4 loop; the hybrid path of :class:`~tmd_bayes.physics.fast.FastModel` serves one
        damper only)."""
        return "modal" if self._bare[0].size else "loop"

    @property
    def n_samples(self) -> int:
        return self._u.size

    def tmds(self, thetas_si) -> tuple:
        """The dampers (TMD, SI) of θ (K, 3) = rows (m_d kg, k_d N/m, c_d N s/m) on this model's floors."""
        th = np.asarray(thetas_si, dtype=float).reshape(self.k, 3)
        return tuple(TMD(float(t[0]), float(t[1]), float(t[2]), f) for t, f in zip(th, self.floors))

    def dense(self, thetas_si, want_y: bool = True):
        """The fallback for one θ (K, 3), SI: the dense RK4 map of the assembled system, one thread.
        Returns (y or None, status, sum y^2, spectral radius)."""
        return dense_run(assemble_dampers(self.building, self.tmds(thetas_si)), self.record, self.substeps, self._u,
                         top_index(self.building), want_y)

    def rk4_bound(self, thetas_si) -> float:
        """An upper bound of the RK4 spectral radius of building + K dampers for θ (K, 3), SI, O(n), no
        eigenvalues (:func:`tmd_bayes.physics._stability.rk4_bound_multi`); a value of 1 certifies RK4 stable."""
        th = np.asarray(thetas_si, dtype=float).reshape(self.k, 3)
        bld = self.__dict__.get("_bld")
        if bld is None:
            bld = building_arrays(self.building)
            object.__setattr__(self, "_bld", bld)
        md, kk, cc = (np.ascontiguousarray(th[:, i]) for i in range(3))
        return float(stab.rk4_bound_multi(bld, np.array(self.floors, dtype=np.int64) - 1, md, kk, cc, self._h,
                                          self._substeps))

    def tridiagonal(self, thetas_si, want_y: bool = True):
        """The fallback for one θ (K, 3), SI: the compiled tridiagonal RK4 loop of building + K dampers
        (:func:`tmd_bayes.physics._kernels.tridiag_rk4_multi`, O(n + K) per step, no dense map) where the O(n)
        bound certifies RK4 stable (:func:`tmd_bayes.physics._stability.rk4_bound_multi`, counted in
        ``stats.certified``); otherwise the dense map, whose spectral radius decides (:meth:`dense`).
        Returns (y or None, status, sum y^2, spectral radius or 1.0 when certified)."""
        th = np.ascontiguousarray(thetas_si, dtype=float).reshape(self.k, 3)
        md, kk, cc = (np.ascontiguousarray(th[:, i]) for i in range(3))
        f0 = np.array(self.floors, dtype=np.int64) - 1
        if self.rk4_bound(th) > 1.0:
            return self.dense(th, want_y)
        self.stats.certified += 1
        b = self.building
        m, k, c = (np.ascontiguousarray(a, dtype=float) for a in (b.masses, b.stiffnesses, b.dampings))
        y = np.empty(self.n_samples)
        none = np.zeros((0, b.n_floors + self.k))
        with np.errstate(all="ignore"):
            ss = kern.tridiag_rk4_multi(m, k, c, f0, md, kk, cc, float(self.record.dt), self._substeps, self._u, y,
                                        True, none, none)
        if not (np.isfinite(ss) and np.all(np.isfinite(y))):
            return None, kern.ST_NONFINITE, ss, 1.0
        return (y if want_y else None), kern.ST_OK, float(ss), 1.0

    def merged(self, thetas_si):
        """Dampers on one floor with the same k_d / m_d and c_d / m_d (to MERGE_RTOL relative) as one damper of
        their sums: (floors, θ (K', 3)) with K' < K, or None when no two dampers merge.

        Exact, not an approximation: given the floor's motion every such damper obeys the same equation
        x_d'' + (c_d/m_d)(x_d' - x_f') + (k_d/m_d)(x_d - x_f) = -a_g from rest, so they move alike (in every RK4
        stage too) and pull on the floor as one damper of the summed mass, stiffness and damping. Their
        difference motions are modes at the damper's fixed-base frequency that the building does not feel
        (repeated eigenvalues, which the modal path would refuse)."""
        if not self._shared:
            return None
        th = np.asarray(thetas_si, dtype=float).reshape(self.k, 3)
        groups: list[list[int]] = []
        for a in range(self.k):
            for g in groups:
                b = g[0]
                if self.floors[b] == self.floors[a] and _same_ratios(th[a], th[b]):
                    g.append(a)
                    break
            else:
                groups.append([a])
        if len(groups) == self.k:
            return None
        return tuple(self.floors[g[0]] for g in groups), np.array([th[g].sum(axis=0) for g in groups])

    def _merged_model(self, floors):
        """The fast model of the merged dampers' floors: the one-damper path for one floor, else this class."""
        sub = self._sub.get(floors)
        if sub is None:
            if len(floors) == 1:
                sub = FastModel(self.building, self.record, floors[0], self.substeps, threads=1,
                                tolerances=self.tolerances)
            else:
                sub = FastMultiModel(self.building, self.record, floors, self.substeps, self.tolerances)
            self._sub[floors] = sub
        return sub

    def run(self, thetas_si, want_y: bool = True, force_dense: bool = False):
        """One θ (K, 3) in SI (rows m_d kg, k_d N/m, c_d N s/m, in damper order), assumed in the support.

        Returns
        -------
        y : ndarray (N,) or None
            Top-floor displacement in m (None unless status is OK and ``want_y``).
        status : int
            0 ok, 2 RK4 unstable, 3 non-finite (likelihood status codes).
        sumsq : float
            sum_n y[n]^2 in m^2.
        fail : int
            Why the modal path fell back (to :meth:`tridiagonal`; 0 = it did not; -1 = ``force_dense``).

        Dampers on one floor with one frequency and damping ratio run as one damper of their sums
        (:meth:`merged`; one damper left: the single-damper path, :class:`~tmd_bayes.physics.fast.FastModel`,
        whose fallback is its tridiagonal RK4 loop).
        """
        if first_call():  # the first evaluation in a process may compile the kernels: say so
            with compiling("the several-dampers kernels", key="multi"):
                return self.run(thetas_si, want_y, force_dense)
        th = np.ascontiguousarray(thetas_si, dtype=float).reshape(self.k, 3)
        if force_dense:
            y, st, ss, _ = self.dense(th, want_y)
            return y, st, ss, -1
        if self._shared:
            mg = self.merged(th)
            if mg is not None:
                floors, thm = mg
                sub = self._merged_model(floors)
                y, st, ss, fail = sub.run(thm[0] if len(floors) == 1 else thm, want_y)
                self.stats.add_one(fail)
                return y, st, ss, fail
        y = np.empty(self.n_samples) if want_y else _NO_Y
        st, fail, ss, rho, _ = mk.fast_theta(th, self._bare, self._extra, self._mf, self._h, self._substeps,
                                             self._u, y, want_y, self._tol)
        self.stats.add_one(fail)
        if fail != kern.FAIL_NONE:
            y, st, ss, _ = self.tridiagonal(th, want_y)
            return y, st, ss, int(fail)
        if st != kern.ST_OK:
            return None, st, ss, 0
        return (y if want_y else None), st, ss, 0

    def eigenvalues(self, thetas_si):
        """The upper damped eigenvalues (n + K,) by the rank-K secular solver, by frequency, and the top
        floor's residues; (None, None) when the solver gives up."""
        th = np.asarray(thetas_si, dtype=float).reshape(self.k, 3)
        md, kk, cc = (np.ascontiguousarray(th[:, i]) for i in range(3))
        m = self.building.n_floors + self.k
        roots = np.empty(m, dtype=np.complex128)
        resid = np.empty((1, m), dtype=np.complex128)
        count, fail, _ = mk.modal_eigen(self._bare, self._extra, self._mf, md, kk, cc, roots, resid)
        if fail != kern.FAIL_NONE:
            return None, None
        return roots[:count], resid[0, :count]
