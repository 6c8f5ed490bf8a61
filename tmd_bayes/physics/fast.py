"""The fast path of the RK4 likelihood: the same RK4 answer as :func:`integrators.rk4_reference`,
decoupled in the damped modal coordinates of the building + TMD.

Method (per parameter set θ; O(n) per eigenvalue except the Aberth sweep's O(n^2) root sum):

1. Eigenvalues. The damped eigenvalues are the 2(n+1) roots of det T(l), T(l) = l^2 M + l C + K (mass-scaled:
   l^2 I + l C~ + K~). With the damper eliminated first (a leaf of the tree; the Schur complement on its
   floor's diagonal entry, so any damper floor works), T is symmetric tridiagonal, and det T and
   d/dl log det T follow in O(n) from the LDL^T pivot recurrence r_1 = T_11, r_j = T_jj - T_(j,j-1)^2 / r_(j-1).
   All roots come at once from the Ehrlich-Aberth simultaneous iteration (cubic convergence), on the upper
   half-plane only (conjugates implicit), started from the bare building's eigenvalues (computed once) and
   the damper-on-fixed-base pair; a full iteration from a start nudged off conjugate symmetry handles real
   (overdamped) eigenvalues.
2. Stability. RK4 is unstable iff max |R(h l)|^substeps > 1 (R the RK4 stability polynomial): decided from the
   eigenvalues, as :func:`integrators.rk4_spectral_radius` does.
3. Modes. Eigenvector from a twisted factorisation (pivots from the bottom and from the top, joined where
   |gamma_k| is smallest; stable for modes localised anywhere). T is complex symmetric, so the left eigenvector
   of the state matrix is (v^T (l M + C), v^T M) and the modal input is beta = -(v^T M r)/(v^T (2 l M + C) v).
   Top-floor displacement y = sum_i R_i z_i with R_i = v_i[top] beta_i.
4. RK4. RK4 acts on each modal coordinate as the scalar RK4 of z' = l z + u: mu = R(h l) (composed over
   substeps) and the input weights g0, g1 of the scalar step with unit inputs, so
   z[n+1] = mu z[n] + R g0 u[n] + R g1 u[n+1]; written with w = z - R g1 u as w[n+1] = mu w[n] + c u[n]. One
   complex recurrence per conjugate pair (one real one per real eigenvalue), summed on the fly. The batch
   API runs these recurrences for 32 parameter sets at once, vectorised over the sets.
5. Safe fallback. When Aberth does not converge, eigenvalues are nearly repeated (relative separation
   < 1e-3), an eigenvector residual ||T(l) v|| is not small (> 1e-11 relative), the roots are not in
   conjugate pairs, or the modal identities sum_i R_i = 0 and sum_i l_i R_i = -1 (the displacement rows of B
   and A B) fail or cancel heavily (sum |l_i R_i| > 20), the dense one-step map Phi, G0, G1 of
   :func:`integrators.rk4_map` is run instead (compiled). The thresholds come from a sweep towards an
   exceptional point (a defective state matrix), where the modal path degrades; :class:`FastStats` counts
   the fallbacks.

:class:`FastModel` holds what does not depend on θ.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from tmd_bayes.physics import _kernels as kern
from tmd_bayes.physics.integrators import rk4_map, rk4_spectral_radius
from tmd_bayes.physics.records import GroundMotion
from tmd_bayes.physics.structure import TMD, Building, assemble, state_space, top_index

__all__ = ["FastModel", "FastStats", "FAIL_NAMES", "building_arrays"]

FAIL_NAMES = kern.FAIL_NAMES


def building_arrays(building: Building) -> np.ndarray:
    """The (7, n) array of the mass-scaled bare building used by the kernels (layout in :mod:`_kernels`)."""
    m = building.masses
    k = building.stiffnesses
    c = building.dampings
    n = m.size
    sq = np.sqrt(m)
    kup = np.append(k[1:], 0.0)  # story above each floor
    cup = np.append(c[1:], 0.0)
    bld = np.zeros((7, n))
    bld[0] = (k + kup) / m
    bld[1] = (c + cup) / m
    bld[2, 1:] = -k[1:] / (sq[1:] * sq[:-1])
    bld[3, 1:] = -c[1:] / (sq[1:] * sq[:-1])
    bld[4] = sq
    ko = np.abs(bld[2])
    co = np.abs(bld[3])
    bld[5] = np.abs(bld[0]) + ko + np.append(ko[1:], 0.0)
    bld[6] = np.abs(bld[1]) + co + np.append(co[1:], 0.0)
    return bld


@dataclass
class FastStats:
    """Counters of one :class:`FastModel` (per process): modal evaluations, dense fallbacks by reason."""

    evaluations: int = 0
    fallbacks: int = 0
    reasons: dict = field(default_factory=dict)

    def add(self, fails: np.ndarray) -> None:
        fails = np.asarray(fails)
        self.evaluations += fails.size
        bad = fails[fails != kern.FAIL_NONE]
        self.fallbacks += bad.size
        for code in bad.tolist():
            name = FAIL_NAMES[code]
            self.reasons[name] = self.reasons.get(name, 0) + 1

    def add_one(self, fail: int) -> None:
        self.evaluations += 1
        if fail != kern.FAIL_NONE:
            self.fallbacks += 1
            name = FAIL_NAMES[fail]
            self.reasons[name] = self.reasons.get(name, 0) + 1

    @property
    def fallback_rate(self) -> float:
        return self.fallbacks / self.evaluations if self.evaluations else 0.0


_WARM = False


def _warm_up() -> None:
    """Run every kernel of the fast path once on a tiny system, inside :func:`~tmd_bayes.physics.compile_notice.
    compiling`, so the first (possibly compiling) use says so; once per process."""
    global _WARM
    if _WARM:
        return
    _WARM = True
    from tmd_bayes.physics.compile_notice import compiling

    b = Building(np.full(2, 3.6e5), np.full(2, 6.5e8), np.full(2, 6.2e6))
    rec = GroundMotion(np.sin(0.14 * np.arange(8.0)), 0.02, "warm-up")
    with compiling("the numba kernels", key="fast"):
        fm = FastModel(b, rec)
        th = np.array([1.0e4, 4.0e6, 2.0e5])
        fm.run(th)
        fm.run(th, force_dense=True)
        fm.run_batch(np.tile(th, (2, 1)))


@dataclass(frozen=True, eq=False)
class FastModel:
    """θ-independent data of the fast RK4 path for one building, record, damper floor and substeps.

    Parameters
    ----------
    building : Building
    record : GroundMotion
    tmd_floor : int or None
        1-based floor of the damper (None = top).
    substeps : int
        RK4 steps per record sample.
    threads : int
        Threads for the batch API (each runs a serial compiled chunk without the GIL).
    tolerances : tuple of 5 floats
        Acceptance tests of the modal path (``_kernels.DEFAULT_TOL``: eigenvalue separation, eigenvector
        residual, real-eigenvalue test, modal identities, cancellation growth); tighter values send more
        θ to the dense fallback.
    """

    building: Building
    record: GroundMotion
    tmd_floor: int | None = None
    substeps: int = 1
    threads: int = 2
    tolerances: tuple = tuple(kern.DEFAULT_TOL)
    stats: FastStats = field(default_factory=FastStats, compare=False)

    def __post_init__(self):
        b = self.building
        object.__setattr__(self, "_bld", building_arrays(b))
        object.__setattr__(self, "_f", TMD(1.0, 1.0, 0.0, self.tmd_floor).floor_index(b))
        M, C, K = assemble(b)
        A, _ = state_space(M, C, K)
        object.__setattr__(self, "_lam_b", np.ascontiguousarray(np.linalg.eigvals(A), dtype=np.complex128))
        object.__setattr__(self, "_u", np.ascontiguousarray(self.record.acc, dtype=float))
        object.__setattr__(self, "_h", float(self.record.dt) / int(self.substeps))
        tol = np.array(self.tolerances, dtype=float)
        if tol.shape != (5,):
            raise ValueError(f"tolerances: need 5 values, got {self.tolerances!r}")
        object.__setattr__(self, "_tol", tol)
        _warm_up()

    @property
    def n_samples(self) -> int:
        return self._u.size

    # ---- dense fallback -------------------------------------------------------------------------
    def dense(self, theta_si, want_y: bool = True):
        """The dense compiled RK4 map for one θ (SI): (y or None, status, sum y^2, spectral radius)."""
        md, kk, cc = (float(x) for x in theta_si)
        M, C, K = assemble(self.building, TMD(md, kk, cc, self.tmd_floor))
        A, B = state_space(M, C, K)
        rho = rk4_spectral_radius(A, self.record.dt, self.substeps)
        if rho > 1.0:
            return None, kern.ST_UNSTABLE, 0.0, rho
        Phi, G0, G1 = rk4_map(A, B, self.record.dt, self.substeps)
        Z = np.empty((self.n_samples, Phi.shape[0]))
        with np.errstate(all="ignore"):
            kern.dense_states(np.ascontiguousarray(Phi.T), G0, G1, self._u, Z)
            y = Z[:, top_index(self.building)].copy()
            ss = float(np.dot(y, y))
        if not (np.isfinite(ss) and np.all(np.isfinite(y))):
            return None, kern.ST_NONFINITE, ss, rho
        return (y if want_y else None), kern.ST_OK, ss, rho

    def eigenvalues(self, theta_si):
        """Damped eigenvalues (1/s) of building + damper by the Aberth iteration: (lam (2n+2,), sweeps);
        sweeps = -1 if it did not converge."""
        md, kk, cc = (float(x) for x in theta_si)
        lam = np.empty(self._lam_b.size + 2, dtype=np.complex128)
        sweeps = kern.eigenvalues(self._lam_b, md, kk, cc, self._bld, self._f, lam)
        return lam, int(sweeps)

    # ---- one θ ----------------------------------------------------------------------------------
    def run(self, theta_si, want_y: bool = True, force_dense: bool = False):
        """One θ in SI (m_d kg, k_d N/m, c_d N s/m), assumed in the support.

        Returns
        -------
        y : ndarray (N,) or None
            Top-floor displacement in m (None unless status is OK and ``want_y``).
        status : int
            0 ok, 2 RK4 unstable, 3 non-finite (likelihood status codes).
        sumsq : float
            sum_n y[n]^2 in m^2.
        fail : int
            Why the modal path fell back to the dense map (0 = it did not).
        """
        th = np.ascontiguousarray(theta_si, dtype=float)
        if force_dense:
            y, st, ss, _ = self.dense(th, want_y)
            return y, st, ss, -1
        y = np.empty(self.n_samples) if want_y else np.empty(0)
        st, fail, ss, _, _ = kern.fast_one(th, self._bld, self._f, self._lam_b, self._h, int(self.substeps),
                                           self._u, y, want_y, self._tol)
        self.stats.add_one(fail)
        if fail != kern.FAIL_NONE:
            y, st, ss, _ = self.dense(th, want_y)
            return y, st, ss, fail
        if st != kern.ST_OK:
            return None, st, ss, fail
        return (y if want_y else None), st, ss, fail

    # ---- many θ ---------------------------------------------------------------------------------
    def run_batch(self, thetas_si, want_y: bool = False):
        """Rows of ``thetas_si`` (B, 3), SI, all in the support.

        Returns
        -------
        Y : ndarray (B, N) or None
            Top-floor displacements (rows of non-OK status are NaN); None unless ``want_y``.
        status : ndarray (B,) int8
        sumsq : ndarray (B,)
        fail : ndarray (B,) int8
        """
        th = np.ascontiguousarray(np.asarray(thetas_si, dtype=float).reshape(-1, 3))
        B = th.shape[0]
        N = self.n_samples
        Y = np.empty((B, N)) if want_y else np.empty((0, 0))
        status = np.zeros(B, dtype=np.int64)
        fail = np.zeros(B, dtype=np.int64)
        ss = np.zeros(B)
        rho = np.zeros(B)
        sweeps = np.zeros(B, dtype=np.int64)
        args = (self._bld, self._f, self._lam_b, self._h, int(self.substeps), self._u)

        def chunk(lo, hi):
            kern.fast_batch(th[lo:hi], *args, Y[lo:hi] if want_y else Y, want_y, status[lo:hi], fail[lo:hi],
                            ss[lo:hi], rho[lo:hi], sweeps[lo:hi], self._tol)

        nthreads = max(1, min(int(self.threads), B // (2 * kern.BATCH_CHUNK)))
        if nthreads == 1:
            chunk(0, B)
        else:
            # chunk edges on multiples of BATCH_CHUNK so that threads see the same chunks as one thread
            nch = -(-B // kern.BATCH_CHUNK)
            edges = np.minimum(np.linspace(0, nch, nthreads + 1).astype(int) * kern.BATCH_CHUNK, B)
            with ThreadPoolExecutor(nthreads) as ex:
                list(ex.map(chunk, edges[:-1], edges[1:]))
        self.stats.add(fail)
        for i in np.flatnonzero(fail != kern.FAIL_NONE):
            y, st, s, _ = self.dense(th[i], want_y)
            status[i] = st
            ss[i] = s
            if want_y:
                Y[i] = y if y is not None else np.nan
        if want_y:
            Y[status != kern.ST_OK] = np.nan
        return (Y if want_y else None), status.astype(np.int8), ss, fail.astype(np.int8)
