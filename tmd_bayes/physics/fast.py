"""The fast path of the RK4 likelihood: the same RK4 answer as :func:`integrators.rk4_reference`,
decoupled in the damped modal coordinates of the building + TMD, for buildings of any height.

Method (per parameter set θ; O(n) for the eigen-solve, O(n) per record sample for the recurrence):

1. Eigenvalues. Once per building (:func:`bare_modes`): the bare building's damped modes (for story damping
   proportional to story stiffness from the symmetric tridiagonal eigenproblem, otherwise from the state
   matrix), and their weights at the damper's floor. Per θ, the damper is a rank-one change: the 2(n+1)
   damped eigenvalues are the roots of its secular equation on the bare modes, found by a local
   Ehrlich-Aberth iteration in which each root is an offset from its bare pole and each O(n) sum is split
   into near poles (direct) and far poles (a Taylor series precomputed per building); see
   :mod:`tmd_bayes.physics._secular`. The trace and determinant identities of the eigenvalues are checked.
2. Stability. RK4 is unstable iff max |R(h l)|^substeps > 1 (R the RK4 stability polynomial): decided from the
   eigenvalues, as :func:`integrators.rk4_spectral_radius` does.
3. Modes. The eigenvector of a root is T_b(l)^-1 e_f (floors) and -1/(m_d l^2) (damper), so an output (a
   floor's displacement) has a per-mode coefficient from one more sum of weights; the modal input is
   beta = (v^T M r) / F'(l). Output rows are rows of weights: :func:`bare_modes` takes the floors whose
   displacement is wanted (the likelihood uses the top floor's).
4. RK4. RK4 acts on each modal coordinate as the scalar RK4 of z' = l z + u: mu = R(h l) (composed over
   substeps) and the input weights g0, g1 of the scalar step with unit inputs, so
   z[n+1] = mu z[n] + R g0 u[n] + R g1 u[n+1]; written with w = z - R g1 u as w[n+1] = mu w[n] + c u[n]. One
   complex recurrence per conjugate pair (one real one per real eigenvalue), summed on the fly; the loop over
   modes is vectorised (modes padded to a multiple of 4) and four time steps are taken per pass. The batch
   API runs many parameter sets in one compiled call (and chunks of them on two threads).
5. Safe fallback. When the eigen-iteration does not converge, the identities fail, neighbouring eigenvalues
   coincide, or the modal identities sum_i R_i = 0 and sum_i l_i R_i = -1 (the displacement rows of B and
   A B) fail or cancel heavily (sum |l_i R_i| > 20: near a defective state matrix), the RK4 is run as the
   compiled tridiagonal loop :func:`_kernels.tridiag_rk4` (O(n) per step; no dense map, no LAPACK per call);
   :class:`FastStats` counts the fallbacks. So does every θ of a building without usable bare modes
   (:func:`bare_modes`: overdamped), except where the hybrid path serves it (:mod:`tmd_bayes.physics.hybrid`:
   a non-proportionally damped building whose high modes are nearly defective; its low modes modal, the high
   ones a short convolution with a kernel from a short run of the loop; counted in ``FastStats.hybrid``,
   not as fallbacks). A fallback's RK4
   stability is decided in O(n) (:mod:`tmd_bayes.physics._stability`) by a bound of the eigenvalues when
   that certifies it, or by the damper's root when that proves instability; else from the eigenvalues (the
   secular ones, or the compiled Aberth iteration on det T(l)); LAPACK only if that fails
   (:meth:`FastModel.fallback_radius`).

:class:`FastModel` holds what does not depend on θ.
"""

from __future__ import annotations

import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
from threadpoolctl import threadpool_limits

from tmd_bayes.physics import _kernels as kern
from tmd_bayes.physics import _pencil as pen
from tmd_bayes.physics import _secular as sec
from tmd_bayes.physics import _stability as stab
from tmd_bayes.physics import hybrid as _hybrid
from tmd_bayes.physics.integrators import rk4_map, rk4_spectral_radius
from tmd_bayes.physics.records import GroundMotion
from tmd_bayes.physics.structure import TMD, Building, assemble, state_space, top_index
from tmd_bayes.procs import per_process, single_threaded_linalg

__all__ = ["FastModel", "warm_up", "warm_up_fallbacks", "tiny_system", "FastStats", "FastSuite", "dense_run", "FAIL_NAMES", "building_arrays", "bare_modes", "BareModes",
           "balanced_groups", "classical_modes", "compute_threads", "available_cores", "THREADS_ENV"]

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


def dense_run(matrices, record: GroundMotion, substeps: int, u, top: int, want_y: bool = True):
    """The dense compiled RK4 map of an assembled system, one thread: (y or None, status, sum y^2, spectral
    radius) of degree of freedom ``top``'s displacement under ``u`` (the record's acceleration, contiguous).

    ``matrices`` = (M, C, K), SI (:func:`~tmd_bayes.physics.structure.assemble` for one damper,
    :func:`~tmd_bayes.physics.multi.assemble_dampers` for several); the fallback and cross-check of the fast
    paths (:meth:`FastModel.dense`, :meth:`~tmd_bayes.physics.fast_multi.FastMultiModel.dense`).
    """
    A, B = state_space(*matrices)
    single_threaded_linalg()  # once per process; a threadpool_limits block per θ cost more than the map (ms)
    rho = rk4_spectral_radius(A, record.dt, substeps)
    if rho > 1.0:
        return None, kern.ST_UNSTABLE, 0.0, rho
    Phi, G0, G1 = rk4_map(A, B, record.dt, substeps)
    Z = np.empty((u.size, Phi.shape[0]))
    with np.errstate(all="ignore"):
        kern.dense_states(np.ascontiguousarray(Phi.T), G0, G1, u, Z)
        y = Z[:, top].copy()
        ss = float(np.dot(y, y))
    if not (np.isfinite(ss) and np.all(np.isfinite(y))):
        return None, kern.ST_NONFINITE, ss, rho
    return (y if want_y else None), kern.ST_OK, ss, rho

@dataclass(frozen=True, eq=False)
class BareModes:
    """The bare building's upper damped eigenvalues ``lam`` (n,), sorted by frequency, and the secular
    solver's data for a damper on floor ``f`` (0-based): weight rows W (2 + outputs, n), near windows lo, hi,
    far-field Taylor coefficients H and radii D (:func:`_secular.far_field`); ``proportional`` tells whether
    the tridiagonal eigenproblem was used. ``kernel_args`` is the tuple the kernels take."""

    lam: np.ndarray
    W: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    H: np.ndarray
    D: np.ndarray
    f: int
    outputs: tuple
    proportional: bool
    #: all 2n damped eigenvalues of the bare building when they were computed (also when the modes are not
    #: usable), else empty; the fallback's stability test starts from them (no eigen-solve of its own)
    spectrum: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.complex128))
    #: why there are no modes ("" when there are)
    reason: str = ""
    #: largest eigenvalue condition number of the bare damped modes (non-proportional damping), else nan
    condition: float = float("nan")

    @property
    def kernel_args(self) -> tuple:
        return (self.lam, self.W, self.lo, self.hi, self.H, self.D)


def _empty_bare(f, outputs, reason="", spectrum=None, condition=float("nan")) -> BareModes:
    z = np.zeros(0, dtype=np.complex128)
    spectrum = z if spectrum is None else np.ascontiguousarray(spectrum, dtype=np.complex128)
    return BareModes(z, np.zeros((2 + len(outputs), 0), dtype=np.complex128), np.zeros(0, dtype=np.int64),
                     np.zeros(0, dtype=np.int64), np.zeros((0, 2 + len(outputs), sec.NTAY), dtype=np.complex128),
                     np.zeros(0), f, tuple(outputs), False, spectrum, reason, condition)


#: message of a bare building whose damped modes do not pass the partial-fraction identities
ILL_CONDITIONED = "bare damped modes ill-conditioned"
OVERDAMPED = "bare building has real (overdamped) modes"
#: a non-proportionally damped building whose bare modes pass but reach this eigenvalue condition number also
#: gets the hybrid path, for the θ whose coupled modes then fail the modal identities (about 115-130 floors of
#: the tapering building)
HYBRID_CONDITION = 1e8


def classical_modes(building: Building):
    """The undamped modes of a building whose story damping is proportional to its story stiffness
    (c_j / k_j the same for every story, as in the paper): then C = a K and the modes decouple.

    Returns
    -------
    (a, w2, phi) or None
        a = c_j / k_j in s; w2 (n,) the squared undamped frequencies in rad²/s², ascending; phi (n, n) the
        mass-normalised mode shapes (phi^T M phi = I), one per column. None when the damping is not
        proportional (the modes are then complex). O(n^2): scipy ``eigh_tridiagonal`` on M^-1/2 K M^-1/2.
    """
    m, k, c = building.masses, building.stiffnesses, building.dampings
    ratio = c / k
    if not bool(np.all(np.abs(ratio - ratio[0]) <= 1e-12 * max(ratio[0], 1e-300))):
        return None
    sq = np.sqrt(m)
    d = (k + np.append(k[1:], 0.0)) / m
    with threadpool_limits(1):
        if m.size == 1:
            w2, psi = d.copy(), np.ones((1, 1))
        else:
            w2, psi = scipy.linalg.eigh_tridiagonal(d, -k[1:] / (sq[1:] * sq[:-1]))
    return float(ratio[0]), w2, psi / sq[:, None]


def bare_modes(building: Building, f: int, outputs=None) -> BareModes:
    """The bare building's damped modes and the secular solver's data for a damper on floor ``f`` (0-based).

    Story damping proportional to story stiffness (c_j / k_j the same for every story, as in the paper and
    the height family of the model files) has the undamped mode shapes: the symmetric tridiagonal
    eigenproblem of M^-1/2 K M^-1/2 (scipy ``eigh_tridiagonal``, O(n^2)) gives them, at any height and for
    any masses and stiffnesses (a tapering building included). Otherwise the eigenvalues come from the 2n x 2n
    state matrix (LAPACK ``eigvals``, once per building) and the vectors and weights from twisted
    factorizations of the tridiagonal pencil at each eigenvalue (:mod:`tmd_bayes.physics._pencil`, O(n) per
    mode). Linear algebra here runs on one thread.

    The modes are used only if their weights pass the partial-fraction identities of T_b^-1 at the damper
    floor (sum of w = 0, sum of l w = 1/m_f over all 2n poles, to 1e-8 of sum |l w|). A bare building with
    real (overdamped) eigenvalues, or whose damped modes fail the identities, has no data (n = 0): every θ
    then takes the fallback, and ``reason`` says why. The identities fail when the damping is
    non-proportional and the modes are nearly defective: in a tall building whose story properties change
    smoothly with height (tapering) the closely spaced high modes are coupled by the damping much more
    strongly than they are apart, and their eigenvalue condition numbers (``condition``,
    :func:`_pencil.mode_weights`) reach 1e15 at 300 floors; no modal expansion in double precision is exact
    there, whatever the eigen-solver (docs/guide/tall-buildings.md).

    Parameters
    ----------
    building : Building
    f : int
        0-based floor of the damper.
    outputs : sequence of int, optional
        0-based floors whose displacement is an output row (default: the top floor only).
    """
    outputs = (building.n_floors - 1,) if outputs is None else tuple(int(o) for o in outputs)
    m, k, c = building.masses, building.stiffnesses, building.dampings
    n = m.size
    M, C, K = assemble(building)
    classical = classical_modes(building)
    prop = classical is not None
    W = np.empty((2 + len(outputs), n), dtype=np.complex128)
    kappa = float("nan")
    spectrum = None
    if prop:
        with threadpool_limits(1):  # (the product m @ phi too: the same rounding as on one thread always)
            a, w2, phi = classical
            phi = phi.astype(np.complex128)
            disc = w2 - 0.25 * a * a * w2 * w2
            if np.any(disc <= 0.0):
                return _empty_bare(f, outputs, OVERDAMPED)
            lam = -0.5 * a * w2 + 1j * np.sqrt(disc)
            anorm = 2.0 * lam + a * w2  # phi^T (2 l M + C) phi with phi^T M phi = 1, phi^T C phi = a w^2
            o = np.argsort(lam.imag, kind="stable")
            lam, phi, anorm = np.ascontiguousarray(lam[o]), phi[:, o], anorm[o]
            pf = phi[f] / anorm
            W[0] = phi[f] * pf
            W[1] = (m @ phi) * pf
            for i, r in enumerate(outputs):
                W[2 + i] = phi[r] * pf
    else:
        # the eigenvalues from the state matrix (LAPACK, once per building, no eigenvectors), the vectors and
        # weights from twisted factorizations of the tridiagonal pencil, O(n) per mode (_pencil)
        A, _ = state_space(M, C, K)
        with threadpool_limits(1):
            spectrum = np.linalg.eigvals(A)
        up = spectrum.imag > 0
        if int(up.sum()) != n:
            return _empty_bare(f, outputs, OVERDAMPED, spectrum)
        lam = spectrum[up]
        lam = np.ascontiguousarray(lam[np.argsort(lam.imag, kind="stable")])
        norms = np.array([float(np.max(m)), float(np.max(np.abs(C).sum(axis=1))), float(np.max(np.abs(K).sum(axis=1)))])
        cond = np.empty(n)
        pen.mode_weights(lam, np.ascontiguousarray(m), np.ascontiguousarray(k), np.ascontiguousarray(c), int(f),
                         np.array(outputs, dtype=np.int64), norms, W, cond)
        kappa = float(np.max(cond))
    # partial fractions of T_b^-1 at the damper floor: sum over all 2n poles of w is 0, of l w is 1/m_f
    s0 = 2.0 * W[0].real.sum()
    s1 = 2.0 * (lam * W[0]).real.sum()
    scale = 2.0 * np.abs(lam * W[0]).sum()
    if not (np.all(np.isfinite(W)) and abs(s0) <= 1e-8 * scale and abs(s1 * m[f] - 1.0) <= 1e-8 * scale * m[f]):
        off = max(abs(s0), abs(s1 - 1.0 / m[f])) / scale
        return _empty_bare(f, outputs, f"{ILL_CONDITIONED} (partial-fraction identities off by {off:.1e}, 1e-8 "
                           f"allowed; largest eigenvalue condition number {kappa:.1e})",
                           spectrum, kappa)
    idx = np.arange(n)
    lo = np.maximum(idx - sec.KWIN, 0).astype(np.int64)
    hi = np.minimum(idx + sec.KWIN, n - 1).astype(np.int64)
    H = np.zeros((n, W.shape[0], sec.NTAY), dtype=np.complex128)
    D = np.zeros(n)
    sec.far_field(lam, W, lo, hi, H, D)
    if n <= 2 * sec.KWIN + 1:
        D[:] = 0.0  # the far sum is the conjugates only: direct is cheaper than the series
    sp = np.concatenate([lam, lam.conj()]) if prop else spectrum
    return BareModes(lam, W, lo, hi, H, D, int(f), outputs, prop, sp, "", kappa)


@dataclass
class FastStats:
    """Counters of one :class:`FastModel` (per process): modal evaluations, fallbacks by reason."""

    evaluations: int = 0
    fallbacks: int = 0
    reasons: dict = field(default_factory=dict)
    #: fallbacks whose RK4 stability was decided in O(n) without the eigenvalues: stable by the bound
    #: (:func:`_stability.rk4_bound`), or unstable by the damper's root (:func:`_stability.damper_root_radius`)
    certified: int = 0
    #: dense (LAPACK) eigen-solves of a fallback's stability test (the compiled Aberth iteration did not
    #: converge); 0 in normal use
    dense_eigensolves: int = 0
    #: evaluations of a building without usable bare modes served by the hybrid path
    #: (:mod:`tmd_bayes.physics.hybrid`: low modes modal, high ones a short convolution), not counted as fallbacks
    hybrid: int = 0
    #: the name counted for FAIL_NO_BARE_MODES: why the bare building has no modes (:attr:`BareModes.reason`,
    #: set by the model; "" keeps the generic name)
    bare_reason: str = ""

    def _name(self, code: int) -> str:
        if code == kern.FAIL_NO_BARE_MODES and self.bare_reason:
            return self.bare_reason
        return FAIL_NAMES[code]

    def add(self, fails: np.ndarray) -> None:
        fails = np.asarray(fails)
        self.evaluations += fails.size
        bad = fails[fails != kern.FAIL_NONE]
        self.fallbacks += bad.size
        for code in bad.tolist():
            name = self._name(code)
            self.reasons[name] = self.reasons.get(name, 0) + 1

    def add_one(self, fail: int) -> None:
        self.evaluations += 1
        if fail != kern.FAIL_NONE:
            self.fallbacks += 1
            name = self._name(fail)
            self.reasons[name] = self.reasons.get(name, 0) + 1

    def _uncount(self, fail: int) -> None:
        name = self._name(fail)
        self.reasons[name] -= 1
        if not self.reasons[name]:
            del self.reasons[name]

    def served_by_hybrid(self, fail: int) -> None:
        """One evaluation counted as a fallback for ``fail`` was served by the hybrid path."""
        self._uncount(fail)
        self.fallbacks -= 1
        self.hybrid += 1

    def hybrid_gave_up(self, fail: int, hfail: int) -> None:
        """One evaluation counted as a fallback for ``fail`` went to the hybrid path, which gave up (``hfail``):
        the loop ran because of the hybrid's reason, so the fallback is counted under that one instead (the
        reasons still sum to the fallbacks), named "hybrid path: ..."."""
        self._uncount(fail)
        name = FAIL_NAMES[hfail]
        name = name if name.startswith("hybrid path") else f"hybrid path: {name}"
        self.reasons[name] = self.reasons.get(name, 0) + 1

    @property
    def fallback_rate(self) -> float:
        return self.fallbacks / self.evaluations if self.evaluations else 0.0


_WARM = False


def warm_up() -> None:
    """Run every kernel of the fast path once on a tiny system (once per process).

    It runs inside :func:`~tmd_bayes.physics.compile_notice.compiling`, so the first (possibly compiling) use
    says so. A parent that will fork workers calls it first, so that the workers inherit the compiled kernels
    instead of each compiling them."""
    global _WARM
    if _WARM:
        return
    _WARM = True
    from tmd_bayes.physics.compile_notice import compiling

    b, rec, th = tiny_system()
    with compiling("the numba kernels", key="fast"):
        fm = FastModel(b, rec)
        fm.run(th)
        fm.run(th, force_dense=True)
        fm.run_batch(np.tile(th, (2, 1)))


def tiny_system():
    """The warm-ups' system: (Building of 2 floors, GroundMotion of 8 samples, θ in SI (m_d kg, k_d N/m, c_d
    N s/m)). The kernels' argument types are those of any building and record (the compiled signatures match)."""
    b = Building(np.full(2, 3.6e5), np.full(2, 6.5e8), np.full(2, 6.2e6))
    rec = GroundMotion(np.sin(0.14 * np.arange(8.0)), 0.02, "warm-up")
    return b, rec, np.array([1.0e4, 4.0e6, 2.0e5])


def warm_up_fallbacks(with_fast_path: bool = True) -> None:
    """Run the kernels of the fast path's fallbacks once on :func:`tiny_system`: compiled (first run) or loaded
    from numba's cache. They run only for the θ the modal path gives up on (:meth:`FastModel.tridiagonal`:
    the O(n) stability bound, the growth factor at the damper's root, the compact eigenvalue iteration, the
    tridiagonal RK4 loop; :meth:`FastModel.eigenvalues`), so a process that did not run them before would
    compile them in the middle of sampling on a first run. A parent that will fork workers calls it first.

    ``with_fast_path=False``: for a helper process that only fills numba's cache while its parent compiles
    the fast path (:func:`tmd_bayes.workflows.reproduce.warm_up_kernels`): the fast path's kernels (and the
    secular eigenvalues, one of them) are neither compiled nor loaded here, so the two processes compile
    disjoint sets of kernels."""
    global _WARM
    b, rec, (md, kk, cc) = tiny_system()
    was = _WARM
    if not with_fast_path:
        _WARM = True  # FastModel() would warm the fast path up
    try:
        fm = FastModel(b, rec)
    finally:
        _WARM = was
    th = np.array([md, kk, cc])
    fm.rk4_bound(th)
    m, k, c = fm._mkc
    stab.damper_root_radius(m, k, c, fm._f, float(md), float(kk), float(cc), fm._h, fm._substeps)
    fm.spectral_radius(th)
    fm.tridiagonal(th, rho=0.5)
    if with_fast_path:
        fm.eigenvalues(th)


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
        Threads for the batch API (each runs a serial compiled chunk without the GIL; at most
        :func:`compute_threads`).
    tolerances : tuple of 3 floats
        Acceptance tests of the modal path (``_kernels.DEFAULT_TOL``: neighbouring-eigenvalue separation,
        modal identities, cancellation growth); tighter values send more θ to the fallback.
    hybrid : bool
        For a building whose bare modes are not usable because the high ones are nearly defective: run the
        hybrid path (:mod:`tmd_bayes.physics.hybrid`) where it applies (default), else the loop.
    """

    building: Building
    record: GroundMotion
    tmd_floor: int | None = None
    substeps: int = 1
    threads: int = 2
    tolerances: tuple = tuple(kern.DEFAULT_TOL)
    stats: FastStats = field(default_factory=FastStats, compare=False)
    hybrid: bool = True

    def __post_init__(self):
        b = self.building
        object.__setattr__(self, "_f", TMD(1.0, 1.0, 0.0, self.tmd_floor).floor_index(b))
        object.__setattr__(self, "_bare", bare_modes(b, self._f))
        object.__setattr__(self, "_args", self._bare.kernel_args)
        self.stats.bare_reason = self._bare.reason.split(" (")[0]
        object.__setattr__(self, "_mf", float(b.masses[self._f]))
        object.__setattr__(self, "_u", np.ascontiguousarray(self.record.acc, dtype=float))
        object.__setattr__(self, "_dt", float(self.record.dt))
        object.__setattr__(self, "_h", float(self.record.dt) / int(self.substeps))
        object.__setattr__(self, "_substeps", int(self.substeps))
        tol = np.array(self.tolerances, dtype=float)
        if tol.shape != (3,):
            raise ValueError(f"tolerances: need 3 values, got {self.tolerances!r}")
        object.__setattr__(self, "_tol", tol)
        object.__setattr__(self, "_noy", np.empty((1, 0)))
        object.__setattr__(self, "_mkc", (np.ascontiguousarray(b.masses), np.ascontiguousarray(b.stiffnesses),
                                          np.ascontiguousarray(b.dampings)))
        hyb, why = None, ""
        bm = self._bare
        if self.hybrid and not bm.proportional and (bm.reason.startswith(ILL_CONDITIONED) or (
                bm.lam.size and bm.condition > HYBRID_CONDITION)):
            from tmd_bayes.physics.compile_notice import compiling

            with compiling("the hybrid path's kernels", key="hybrid"):
                hyb, why = _hybrid.hybrid_modes(b, self._f, self._h, self._substeps, self._u.size,
                                                spectrum=bm.spectrum)
                if hyb is not None:
                    _hybrid.warm_up(hyb, self._mf, b.total_mass, self._dt, self._substeps)
        object.__setattr__(self, "_hyb", hyb)
        object.__setattr__(self, "_hyb_reason", why)
        warm_up()

    @property
    def hybrid_modes(self):
        """The hybrid path's data (:class:`~tmd_bayes.physics.hybrid.HybridModes`) when the bare building's
        modes are not usable and the hybrid applies, else None (then :attr:`hybrid_reason` says why)."""
        return self._hyb

    @property
    def hybrid_reason(self) -> str:
        return self._hyb_reason

    @property
    def path(self) -> str:
        """Which path evaluates a θ of this model: "modal", "hybrid", "modal/hybrid" (modal, the hybrid for the
        θ whose coupled modes fail the modal identities) or "loop" (the tridiagonal RK4 loop)."""
        if self._bare.lam.size:
            return "modal/hybrid" if self._hyb is not None else "modal"
        return "hybrid" if self._hyb is not None else "loop"

    @property
    def n_samples(self) -> int:
        return self._u.size

    def __getstate__(self):
        state = dict(self.__dict__)
        state.pop("_pool", None)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)

    def _executor(self) -> ThreadPoolExecutor:
        """The batch API's thread pool, made once per process (the first chunk runs in the calling thread)."""
        return per_process(self, "_pool", lambda: ThreadPoolExecutor(max(1, int(self.threads) - 1),
                                                                     thread_name_prefix="fast-batch"))

    @property
    def bare(self) -> BareModes:
        """The bare building's modes and the secular solver's data (:func:`bare_modes`)."""
        return self._bare

    # ---- fallbacks ------------------------------------------------------------------------------
    def dense(self, theta_si, want_y: bool = True):
        """The dense compiled RK4 map for one θ (SI): (y or None, status, sum y^2, spectral radius).
        ``engine="dense"`` (a cross-check); the fast path's fallback is :meth:`tridiagonal`."""
        md, kk, cc = (float(x) for x in theta_si)
        return dense_run(assemble(self.building, TMD(md, kk, cc, self.tmd_floor)), self.record, self.substeps,
                         self._u, top_index(self.building), want_y)

    def _building_array(self) -> np.ndarray:
        if "_bld" not in self.__dict__:
            object.__setattr__(self, "_bld", building_arrays(self.building))
        return self._bld

    def rk4_bound(self, theta_si) -> float:
        """An upper bound of the RK4 spectral radius for one θ (SI), O(n), no eigenvalues
        (:func:`_stability.rk4_bound`); a value of 1 certifies that RK4 is stable."""
        md, kk, cc = (float(x) for x in theta_si)
        return float(stab.rk4_bound(self._building_array(), self._f, md, kk, cc, self._h, self._substeps))

    def fallback_radius(self, theta_si, rho: float = -1.0) -> float:
        """The RK4 stability decision of a fallback: ``rho`` when known (>= 0), else the O(n) bound
        (:meth:`rk4_bound`) when it certifies stability (then 1.0 is returned: RK4 is stable), else the
        growth factor at the damper's root (:func:`_stability.damper_root_radius`, O(n) per Newton step)
        when that proves instability (> 1: the radius is at least this), else the spectral radius from the
        secular eigenvalues (:meth:`eigenvalues`, when the bare modes exist and the iteration converges),
        else :meth:`spectral_radius`. Never a dense eigen-solve unless the compiled iteration of
        :meth:`spectral_radius` fails (counted in ``stats.dense_eigensolves``)."""
        if rho >= 0.0:
            return rho
        b = self.rk4_bound(theta_si)
        if b <= 1.0:
            self.stats.certified += 1
            return b
        md, kk, cc = (float(x) for x in theta_si)
        m, k, c = self._mkc
        r = float(stab.damper_root_radius(m, k, c, self._f, md, kk, cc, self._h, self._substeps))
        if r > 1.0:
            self.stats.certified += 1
            return r  # a root with |R(h l)|^s > 1: unstable for certain (the radius is at least this)
        if self._bare.lam.size:
            lam, sweeps = self.eigenvalues(theta_si)
            if sweeps > 0 and np.all(np.isfinite(lam)):
                return float(kern.rk4_radius(lam, lam.size, self._h, self._substeps))
        return self.spectral_radius(theta_si)

    def spectral_radius(self, theta_si) -> float:
        """RK4 spectral radius for one θ without the modal path: the compact compiled Aberth iteration on
        det T(l) (O(n^2) per sweep) from the bare building's eigenvalues (:attr:`BareModes.spectrum`; LAPACK
        once per building only when :func:`bare_modes` did not compute them), and LAPACK on one thread only if
        the iteration does not converge (counted in ``stats.dense_eigensolves``)."""
        md, kk, cc = (float(x) for x in theta_si)
        if "_lam_b" not in self.__dict__:
            lam_b = self._bare.spectrum
            if lam_b.size != 2 * self.building.n_floors:
                M, C, K = assemble(self.building)
                A, _ = state_space(M, C, K)
                with threadpool_limits(1):
                    lam_b = np.linalg.eigvals(A)
            object.__setattr__(self, "_lam_b", np.ascontiguousarray(lam_b, dtype=np.complex128))
        lam = np.empty(self._lam_b.size + 2, dtype=np.complex128)
        sweeps = kern.eigenvalues(self._lam_b, md, kk, cc, self._building_array(), self._f, lam)
        if sweeps < 0:
            self.stats.dense_eigensolves += 1
            M, C, K = assemble(self.building, TMD(md, kk, cc, self.tmd_floor))
            A, _ = state_space(M, C, K)
            single_threaded_linalg()
            return rk4_spectral_radius(A, self.record.dt, self.substeps)
        x = self._h * lam
        P = 1 + x * (1 + x * (1 / 2 + x * (1 / 6 + x / 24)))
        return float(np.max(np.abs(P)) ** self.substeps)

    def tridiagonal(self, theta_si, want_y: bool = True, rho: float = -1.0):
        """The fallback for one θ (SI): the compiled tridiagonal RK4 loop, O(n) per step.
        ``rho`` is the RK4 spectral radius if known (< 0: decided by :meth:`fallback_radius`, which returns
        1.0 when the O(n) bound certifies stability). Returns (y or None, status, sum y^2, rho)."""
        md, kk, cc = (float(x) for x in theta_si)
        rho = self.fallback_radius(theta_si, rho)
        if rho > 1.0:
            return None, kern.ST_UNSTABLE, 0.0, rho
        m, k, c = self._mkc
        y = np.empty(self.n_samples)
        with np.errstate(all="ignore"):
            ss = kern.tridiag_rk4(m, k, c, self._f, md, kk, cc, self._dt, int(self.substeps), self._u, y, True)
        if not (np.isfinite(ss) and np.all(np.isfinite(y))):
            return None, kern.ST_NONFINITE, ss, rho
        return (y if want_y else None), kern.ST_OK, float(ss), rho

    def _fallback(self, theta_si, want_y: bool, rho: float, fail: int):
        """A θ the modal path gave up on (``fail``, already counted in :attr:`stats`): the hybrid path when the
        building has no usable bare modes, or its nearly defective modes failed the modal identities, and the
        hybrid applies (:meth:`hybrid_run`; counted in
        ``stats.hybrid`` instead), else :meth:`tridiagonal`. Returns (y or None, status, sum y^2, rho)."""
        if fail in (kern.FAIL_NO_BARE_MODES, kern.FAIL_MODAL_IDENTITY) and self._hyb is not None:
            y, st, ss, rho, hfail = self.hybrid_run(theta_si, want_y, rho)
            if hfail == kern.FAIL_NONE:
                self.stats.served_by_hybrid(fail)
                return y, st, ss, rho
            self.stats.hybrid_gave_up(fail, hfail)
        return self.tridiagonal(theta_si, want_y, rho)

    def hybrid_run(self, theta_si, want_y: bool = True, rho: float = -1.0):
        """One θ (SI) on the hybrid path (:mod:`tmd_bayes.physics.hybrid`), RK4 stability decided as the
        fallback's (:meth:`fallback_radius`). Returns (y or None, status, sum y^2, rho, fail): fail != 0 when
        the hybrid gave up for this θ (its eigen-solve, or the check that the high modes' kernel decayed);
        then nothing is returned and the caller runs the loop."""
        if self._hyb is None:
            raise ValueError(f"no hybrid path for this building: {self._hyb_reason or self._bare.reason or 'it has modes'}")
        md, kk, cc = (float(x) for x in theta_si)
        rho = self.fallback_radius(theta_si, rho)
        if rho > 1.0:
            return None, kern.ST_UNSTABLE, 0.0, rho, kern.FAIL_NONE
        y = np.empty(self.n_samples)
        with np.errstate(all="ignore"):
            ss, fail, _ = _hybrid.hybrid_eval(self._hyb, self._mf, md, kk, cc, self._dt, self._substeps, self._u, y)
        if fail != kern.FAIL_NONE:
            return None, kern.ST_OK, 0.0, rho, fail
        if not (np.isfinite(ss) and np.all(np.isfinite(y))):
            return None, kern.ST_OK, 0.0, rho, kern.FAIL_NONFINITE
        return (y if want_y else None), kern.ST_OK, float(ss), rho, kern.FAIL_NONE

    def eigenvalues(self, theta_si):
        """Damped eigenvalues (1/s) of building + damper by the secular solver: (lam (2n+2,), sweeps);
        sweeps = -1 if it did not converge (or the identities failed)."""
        md, kk, cc = (float(x) for x in theta_si)
        n = self.building.n_floors
        roots = np.empty(n + 2, dtype=np.complex128)
        if self._bare.lam.size == 0:
            return np.full(2 * n + 2, np.nan + 0j), -1
        resid = np.empty((self._bare.W.shape[0] - 2, n + 2), dtype=np.complex128)
        count, fail, sweeps = sec.eigen(*self._args, self._mf, md, kk, cc, roots, resid)
        if fail != sec.OK:
            return np.full(2 * n + 2, np.nan + 0j), -1
        r = roots[:count]
        lam = np.concatenate([r, r[r.imag != 0.0].conj()])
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
            Why the modal path fell back to the tridiagonal loop (0 = it did not).
        """
        th = np.ascontiguousarray(theta_si, dtype=float)
        if force_dense:
            y, st, ss, _ = self.dense(th, want_y)
            return y, st, ss, -1
        y = np.empty(self.n_samples) if want_y else np.empty(0)
        st, fail, ss, rho, _ = kern.fast_one(th, self._args, self._mf, self._h, int(self.substeps), self._u, y,
                                             want_y, self._tol)
        self.stats.add_one(fail)
        if fail != kern.FAIL_NONE:
            y, st, ss, _ = self._fallback(th, want_y, rho, fail)
            return y, st, ss, fail
        if st != kern.ST_OK:
            return None, st, ss, fail
        return (y if want_y else None), st, ss, fail

    def scaled_few(self, thetas, scale, factor: float):
        """A few θ rows in the caller's units (B, 3), times ``scale`` (3,) -> SI, in one compiled call:
        (factor * sum y^2 (B,), status (B,) int8). Rows not ST_OK get -inf; rows outside the support
        ST_OUT_OF_SUPPORT; the fallbacks are handled as in :meth:`run_batch`. The small-batch path of the
        likelihood: no per-row numpy work, so its cost per row is below one :meth:`run` call's."""
        t = np.ascontiguousarray(thetas, dtype=float)
        B = t.shape[0]
        v = np.empty(B)
        status = np.empty(B, dtype=np.int8)
        fail = np.empty(B, dtype=np.int64)
        rho = np.empty(B)
        n_in, n_fail = kern.fast_few(t, scale, factor, self._args, self._mf, self._h, self._substeps, self._u,
                                     self._tol, v, status, fail, rho)
        if n_fail == 0:
            self.stats.evaluations += n_in
            return v, status
        self.stats.add(fail[status != kern.ST_OUT_OF_SUPPORT])
        for i in np.flatnonzero(fail):
            _, st, ss, _ = self._fallback(t[i] * scale, False, float(rho[i]), int(fail[i]))
            x = ss * factor
            if st == kern.ST_OK and not np.isfinite(x):
                st = kern.ST_NONFINITE
            status[i] = st
            v[i] = x if st == kern.ST_OK else -np.inf
        return v, status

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
        Y = np.empty((B, N)) if want_y else np.empty((1, 0))
        status = np.zeros(B, dtype=np.int64)
        fail = np.zeros(B, dtype=np.int64)
        ss = np.zeros(B)
        rho = np.zeros(B)
        sweeps = np.zeros(B, dtype=np.int64)
        args = (self._args, self._mf, self._h, int(self.substeps), self._u)

        def chunk(lo, hi):
            kern.fast_batch(th[lo:hi], *args, Y[lo:hi] if want_y else Y, want_y, status[lo:hi], fail[lo:hi],
                            ss[lo:hi], rho[lo:hi], sweeps[lo:hi], self._tol)

        nthreads = max(1, min(compute_threads(int(self.threads)), B // (2 * kern.BATCH_CHUNK)))
        if nthreads == 1:
            chunk(0, B)
        else:
            # chunk edges on multiples of BATCH_CHUNK so that threads see the same chunks as one thread
            nch = -(-B // kern.BATCH_CHUNK)
            edges = np.minimum(np.linspace(0, nch, nthreads + 1).astype(int) * kern.BATCH_CHUNK, B)
            futs = [self._executor().submit(chunk, lo, hi) for lo, hi in zip(edges[1:-1], edges[2:])]
            chunk(edges[0], edges[1])
            for fu in futs:
                fu.result()
        self.stats.add(fail)
        for i in np.flatnonzero(fail != kern.FAIL_NONE):
            y, st, s, _ = self._fallback(th[i], want_y, float(rho[i]), int(fail[i]))
            status[i] = st
            ss[i] = s
            if want_y:
                Y[i] = y if y is not None else np.nan
        if want_y:
            Y[status != kern.ST_OK] = np.nan
        return (Y if want_y else None), status.astype(np.int8), ss, fail.astype(np.int8)


class _SpinWorker:
    """The worker thread of a :class:`FastSuite` with more than one group: it runs groups 1.. of every
    evaluation (:func:`_kernels.suite_serve`) and hands off through a spin-then-sleep control block
    (:mod:`tmd_bayes.physics._spin`), so back-to-back evaluations do not pay a thread wake-up each."""

    _spins: float | None = None

    def __init__(self, fs: "FastSuite"):
        from tmd_bayes.physics import _spin as spin

        self.spin = spin
        if _SpinWorker._spins is None:
            _SpinWorker._spins = spin.spins_per_second()
        self.limit = max(1000, int(spin.SPIN_SECONDS * _SpinWorker._spins))
        self.buffers = fs._buffers()
        self.ctrl = np.zeros(spin.C_SIZE, dtype=np.int64)
        self.seq = 0
        self.error: BaseException | None = None
        self.event = threading.Event()
        recs = np.ascontiguousarray(np.concatenate(fs._groups[1:]))
        lam, resid, ss, rho = self.buffers
        self.args = (lam, resid, 0, recs, fs._U, fs._off, fs._h, int(fs.substeps), ss, rho)
        self.thread = threading.Thread(target=self._serve, name="fast-suite", daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        spin, ctrl = self.spin, self.ctrl
        last = 0
        try:
            while True:
                code, last = kern.suite_serve(ctrl, last, self.limit, *self.args)
                if code == spin.SERVE_STOP:
                    return
                # no job for a while: sleep (the GIL is held from here to the wait, and by the poster)
                ctrl[spin.C_SLEEPING] = 1
                if ctrl[spin.C_POSTED] != last or ctrl[spin.C_STOP]:
                    ctrl[spin.C_SLEEPING] = 0
                    continue
                self.event.wait()
                self.event.clear()
                ctrl[spin.C_SLEEPING] = 0
        except BaseException as e:  # pragma: no cover - reported by run()
            self.error = e

    def run(self, count: int, own) -> None:
        """Post one evaluation (``count`` modes in the shared buffers), run ``own`` (group 0) here, and
        wait for the worker's groups."""
        spin, ctrl = self.spin, self.ctrl
        self.seq += 1
        ctrl[spin.C_ARG] = int(count)
        if spin.post(ctrl, self.seq):
            self.event.set()
        own()
        if spin.wait_done(ctrl, self.seq, self.limit):
            return
        while not spin.wait_done(ctrl, self.seq, 1):
            if not self.thread.is_alive():
                raise RuntimeError(f"the fast-suite worker thread stopped: {self.error!r}")
            time.sleep(20e-6)

    def stop(self) -> None:
        self.ctrl[self.spin.C_STOP] = 1
        self.event.set()
        self.thread.join(timeout=5.0)


#: environment variable capping the threads of one evaluation (a record suite's) or one batch in this process
#: (and the processes it starts); the launchers of parallel chains and Dask workers set it so that
#: processes × threads <= cores
THREADS_ENV = "TMD_BAYES_THREADS"


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity where the OS tells, else the CPU count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - macOS, Windows
        return max(1, os.cpu_count() or 1)


def compute_threads(requested: int) -> int:
    """Threads a record-suite evaluation or a batch uses: ``requested``, at most the available cores and at
    most ``$TMD_BAYES_THREADS`` when that is a positive integer (anything else there is ignored)."""
    k = min(max(1, int(requested)), available_cores())
    cap = os.environ.get(THREADS_ENV, "").strip()
    if cap.isdigit() and int(cap) >= 1:
        k = min(k, int(cap))
    return k


def balanced_groups(sizes, groups: int) -> list[list[int]]:
    """Indices 0..len(sizes)-1 in ``groups`` lists of about equal total size (largest first, greedy)."""
    groups = max(1, min(int(groups), len(sizes)))
    bins: list[list[int]] = [[] for _ in range(groups)]
    load = [0] * groups
    for i in sorted(range(len(sizes)), key=lambda i: (-sizes[i], i)):
        k = int(np.argmin(load))
        bins[k].append(i)
        load[k] += sizes[i]
    return [sorted(b) for b in bins if b]


@dataclass(frozen=True, eq=False)
class FastSuite:
    """The fast path over several records on one building: per θ, one eigen-solve and one set of modal
    checks shared by every record, then each record's RK4 coefficients (at its own step) and recurrence.

    The records are split into ``threads`` groups of about equal sample count (at most the available cores
    and ``$TMD_BAYES_THREADS``: :func:`compute_threads`); one compiled call per group (without the GIL),
    the first group in the calling thread. Each record's sum of squares is bit-identical to
    :meth:`FastModel.run` on that record, whatever the number of threads.

    Parameters
    ----------
    building : Building
    records : sequence of GroundMotion
    tmd_floor : int or None
        1-based floor of the damper (None = top).
    substeps : int
    threads : int
    tolerances : tuple of 3 floats
        As :class:`FastModel`.
    """

    building: Building
    records: tuple
    tmd_floor: int | None = None
    substeps: int = 1
    threads: int = 2
    tolerances: tuple = tuple(kern.DEFAULT_TOL)
    stats: FastStats = field(default_factory=FastStats, compare=False)

    def __post_init__(self):
        b = self.building
        recs = tuple(self.records)
        object.__setattr__(self, "records", recs)
        f = TMD(1.0, 1.0, 0.0, self.tmd_floor).floor_index(b)
        object.__setattr__(self, "_f", f)
        object.__setattr__(self, "_bare", bare_modes(b, f))
        object.__setattr__(self, "_args", self._bare.kernel_args)
        self.stats.bare_reason = self._bare.reason.split(" (")[0]
        object.__setattr__(self, "_mf", float(b.masses[f]))
        sizes = [int(r.n) for r in recs]
        off = np.zeros(len(recs) + 1, dtype=np.int64)
        off[1:] = np.cumsum(sizes)
        object.__setattr__(self, "_off", off)
        object.__setattr__(self, "_U", np.ascontiguousarray(np.concatenate([np.asarray(r.acc, dtype=float)
                                                                              for r in recs])))
        object.__setattr__(self, "_h", np.array([float(r.dt) / int(self.substeps) for r in recs]))
        object.__setattr__(self, "_sizes", sizes)
        tol = np.array(self.tolerances, dtype=float)
        if tol.shape != (3,):
            raise ValueError(f"tolerances: need 3 values, got {self.tolerances!r}")
        object.__setattr__(self, "_tol", tol)
        warm_up()

    def __getstate__(self):
        state = dict(self.__dict__)
        for k in ("_spin_worker", "_groups_cache", "_lock_cache"):
            state.pop(k, None)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)

    def _buffers(self):
        """Work arrays of one evaluation: (eigenvalues, residues, sum y^2 (R,), RK4 radius (R,))."""
        n = self.building.n_floors
        R = len(self.records)
        return (np.empty(n + 2, dtype=np.complex128),
                np.empty((self._bare.W.shape[0] - 2, n + 2), dtype=np.complex128), np.zeros(R), np.zeros(R))

    @property
    def groups(self) -> list[list[int]]:
        """The record indices of each thread's group."""
        return [g.tolist() for g in self._groups]

    @property
    def _groups(self) -> list:
        """Record groups, one per thread (:func:`compute_threads` of ``threads``, decided once per process)."""
        return per_process(self, "_groups_cache", lambda: [np.array(g, dtype=np.int64) for g in
                                                     balanced_groups(self._sizes, compute_threads(int(self.threads)))])

    def _worker(self) -> "_SpinWorker":
        return per_process(self, "_spin_worker", lambda: _SpinWorker(self))

    def close(self) -> None:
        """Stop the worker thread (a daemon thread: it also ends with the process)."""
        w = self.__dict__.pop("_spin_worker", None)
        if w is not None and w[0] == os.getpid():
            w[1].stop()

    def sumsq(self, theta_si):
        """One θ in SI, in the support: (status (R,) int64, sum y^2 (R,), fail). ``fail`` != 0 when the
        modal path gave up for this θ (then nothing was run: the caller evaluates each record on its own
        :class:`FastModel`, whose fallback is the tridiagonal loop); status is ST_OK, ST_UNSTABLE (RK4
        unstable at that record's step) or ST_NONFINITE. Safe to call from several threads (they take
        turns)."""
        if len(self._groups) > 1:
            with self._lock():  # the worker's buffers and control block serve one evaluation at a time
                return self._sumsq(theta_si, self._worker())
        return self._sumsq(theta_si, None)

    def _lock(self):
        return per_process(self, "_lock_cache", threading.Lock)  # a forked child never inherits a held lock

    def _sumsq(self, theta_si, w):
        md, kk, cc = (float(x) for x in theta_si)
        R = len(self.records)
        lam, resid, ss, rho = w.buffers if w is not None else self._buffers()
        count, fail, _ = kern.modal_eigen(self._args, self._mf, md, kk, cc, lam, resid)
        if fail == kern.FAIL_NONE:
            fail = kern.modal_checks(lam, resid, count, 0, self._tol)
        self.stats.add_one(fail)
        if fail != kern.FAIL_NONE:
            return None, None, int(fail)
        tail = (self._U, self._off, self._h, int(self.substeps), ss, rho)
        if w is None:
            kern.suite_sumsq(lam, resid, count, 0, self._groups[0], *tail)
        else:
            w.run(count, lambda: kern.suite_sumsq(lam, resid, count, 0, self._groups[0], *tail))
        ss = ss.copy()
        rho = rho.copy()
        if not np.all(np.isfinite(rho)):
            return None, None, kern.FAIL_NONFINITE  # as FastModel.run: a non-finite radius is the fallback's
        status = np.full(R, kern.ST_OK, dtype=np.int64)
        status[~np.isfinite(ss)] = kern.ST_NONFINITE
        status[~(rho <= 1.0)] = kern.ST_UNSTABLE
        return status, ss, 0


def rk4_modal_error(building: Building, record: GroundMotion, substeps: int) -> float:
    """Error of RK4 (``substeps`` steps per sample) in the bare building's top-floor displacement under
    ``record``, against the exact discretization of the same modes (first-order hold, the input linear
    between samples): max |y_rk4 - y_exact| / max |y_exact|. Both run in the bare building's damped modes,
    so this is the integrator's error on this record, not an estimate; O(n) per sample."""
    top = building.n_floors - 1
    bm = bare_modes(building, top)
    if bm.lam.size == 0:
        raise ValueError(f"{bm.reason}: no modal error estimate")
    lam = bm.lam
    R = -bm.W[1]  # top-floor residue of each bare mode (damper floor = top: o = w)
    dt = float(record.dt)
    h = dt / int(substeps)
    mu_r = np.empty(lam.size, dtype=complex)
    a_r = np.empty(lam.size, dtype=complex)
    b_r = np.empty(lam.size, dtype=complex)
    for i, li in enumerate(lam):
        mu_r[i], a_r[i], b_r[i] = kern.rk4_scalar_map(complex(h * li), h, int(substeps))
    x = lam * dt
    mu_e = np.exp(x)
    ga = (mu_e - 1.0) / lam
    gb = (mu_e - 1.0 - x) / (lam * x)
    a_e, b_e = ga - gb, gb
    u = np.asarray(record.acc, dtype=float)
    zr = np.zeros(lam.size, dtype=complex)
    ze = np.zeros(lam.size, dtype=complex)
    yr = np.zeros(u.size)
    ye = np.zeros(u.size)
    if np.max(np.abs(mu_r)) > 1.0:
        return float("inf")  # RK4 unstable on the bare building at this step
    for t in range(u.size - 1):
        zr = mu_r * zr + a_r * u[t] + b_r * u[t + 1]
        ze = mu_e * ze + a_e * u[t] + b_e * u[t + 1]
        yr[t + 1] = 2.0 * np.dot(R, zr).real
        ye[t + 1] = 2.0 * np.dot(R, ze).real
    err = float(np.max(np.abs(yr - ye)) / np.max(np.abs(ye)))
    return err if np.isfinite(err) else float("inf")


def substeps_for_accuracy(building: Building, record: GroundMotion, tol: float = 1e-3, max_substeps: int = 32):
    """The fewest RK4 substeps (1, 2, 3, ...) whose top-floor error (:func:`rk4_modal_error`, bare building)
    is at most ``tol``; returns (substeps, error), or (None, error at max_substeps) if none up to it does."""
    err = np.nan
    for s in range(1, int(max_substeps) + 1):
        err = rk4_modal_error(building, record, s)
        if err <= tol:
            return s, err
    return None, err
