"""The hybrid fast path for buildings whose high damped modes are nearly defective (a tall building whose
story properties taper smoothly, with damping not proportional to stiffness): the low modes in modal
coordinates, the high ones as a short convolution. See docs/guide/tall-buildings.md.

Why. The modal path (:mod:`tmd_bayes.physics.fast`) needs every damped mode of the bare building. In such a
building the high modes are coupled by the damping far more strongly than they are apart, their eigenvalue
condition numbers reach 1e15, and no expansion in them is exact in double precision. But the low modes stay
well conditioned (condition numbers below COND_MAX for the lowest 157 of 300 at 300 floors), and the high
ones are heavily damped: RK4 at the record's step shrinks them by 1e-14 within one to three hundred steps.

Method, per θ (the damper):

1. The roots of building + damper near the low bare modes, and the damper's root, with their residues: the
   secular solver of :mod:`_secular` on the low modes only (:func:`_secular.eigen_hybrid`). Each of its sums
   over all 2n poles is split as on the modal path into near poles (the low ones in an index window, summed
   directly) and far ones; the far sum, which includes every high mode, is never formed from the high modes'
   weights: its Taylor coefficients at each low pole come once per building from contour integrals of the
   bare resolvent itself, T_b(z)^-1 e_f by a tridiagonal solve (:func:`far_field_exact`), and where the series
   does not hold the solver takes the resolvent directly (:func:`_secular.exact_rows`).
2. The low modes' part of the output, y_L, by the modal recurrence (:func:`_kernels.modal_run`).
3. The rest, y - y_L, is the response of the high modes: linear and time-invariant in the record and damped,
   so a convolution with a kernel d of J samples (a few hundred). d is the exact impulse response of building
   + damper, from the compiled tridiagonal RK4 loop run for J steps (:func:`_kernels.tridiag_rk4`, the same
   loop as the fallback), less the low modes' impulse response from the same recurrence. A sample at the
   start of the record enters the RK4 map differently from the others (the state starts at rest), so when
   the record's first sample is not 0 a second J-step impulse run gives its kernel.
4. The check: the last samples of d must have decayed to ``TAIL_TOL`` of the impulse response. That proves
   the high part over; it also checks the low part, since a low mode with a wrong eigenvalue or residue
   leaves an undamped difference in d. A θ that fails it runs the loop (``FastStats.reasons``).

The low modes' eigenvalues and weights are refined from LAPACK's with series-spring pivots
(:func:`_pencil.refine_modes_springs`), and the resolvent is solved the same way
(:func:`_pencil.resolvent_column_springs`): at low frequency in a tall building the plain pivots lose the
frequency to cancellation (relative errors of 1e-11 at 1,000 floors, against 1e-15 now).

Cost per θ: the low modes' eigen-solve and recurrence (about 50 % of the modes at 300 floors, 30 % at
1,000), J steps of the loop (once or twice), and an N x J convolution, against the loop's N steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from tmd_bayes.physics import _kernels as kern
from tmd_bayes.physics import _pencil as pen
from tmd_bayes.physics import _secular as sec
from tmd_bayes.physics._cplx import _abs2, _inv

_jit = njit(cache=True, nogil=True, error_model="numpy")

#: largest eigenvalue condition number of a bare mode on the modal side (the low modes are a prefix in
#: frequency up to the first mode above it)
COND_MAX = 1e7
#: contour points of the far field's Taylor coefficients (aliasing error (RADIUS / D)^NCONTOUR)
NCONTOUR = 128
#: what the high modes' kernel must have decayed to at its end, relative to the largest impulse response
TAIL_TOL = 1e-12
#: the kernel's length: the steps the slowest high mode takes to shrink by TAIL_DECAY, times TAIL_MARGIN
TAIL_DECAY = 1e-14
TAIL_MARGIN = 1.25
#: the hybrid is built only when its estimated cost is below this fraction of the loop's
MAX_COST = 0.8


@_jit
def far_field_exact(lam, W, lo, hi, high, hyb, outs, hf, H, D):
    """Far-field Taylor coefficients of the low poles ``lam`` from the bare resolvent (once per building).

    For low pole j the far sum of row r is F_r(z) = g_r(z) - sum_(i in window j) W[r, i] / (z - l_i), g_r the
    exact row of T_b(z)^-1 e_f (:func:`_secular.exact_rows`): analytic within D[j] of l_j, D[j] the distance to
    the nearest pole outside the window (the low ones, every conjugate and, halved because their eigenvalues
    are uncertain, the high ones ``high``). Its Taylor coefficients at l_j are contour integrals on a circle of
    radius rho in (0.45, 0.65) D[j] (the radius farthest from the window's poles), NCONTOUR points; stored as
    :func:`_secular.far_field` stores its sums: H[j, r, p] = (-1)^p a_p with F_r(l_j + delta) = sum_p a_p delta^p.
    """
    n = lam.size
    nw = W.shape[0]
    ntay = H.shape[2]
    nf = hyb.shape[1]
    scr = np.empty((3, nf), dtype=np.complex128)
    val = np.empty(max(nw, 2), dtype=np.complex128)
    der = np.empty(2, dtype=np.complex128)
    F = np.empty((NCONTOUR, nw), dtype=np.complex128)
    for j in range(n):
        dmin = np.inf
        for s in range(2):
            for i in range(n):
                if s == 0 and lo[j] <= i <= hi[j]:
                    continue
                li = lam[i] if s == 0 else lam[i].conjugate()
                dmin = min(dmin, np.sqrt(_abs2(lam[j] - li)))
        for i in range(high.size):
            dmin = min(dmin, 0.5 * np.sqrt(_abs2(lam[j] - high[i])), 0.5 * np.sqrt(_abs2(lam[j] - high[i].conjugate())))
        D[j] = dmin
        # the radius farthest (relative) from the window's poles
        best = 0.6
        bscore = -1.0
        for q in range(5):
            fr = 0.45 + 0.05 * q
            rho = fr * dmin
            score = np.inf
            for i in range(lo[j], hi[j] + 1):
                if i != j:
                    score = min(score, abs(np.sqrt(_abs2(lam[i] - lam[j])) - rho) / rho)
            if score > bscore:
                bscore = score
                best = fr
        rho = best * dmin
        for t in range(NCONTOUR):
            ang = 2.0 * np.pi * t / NCONTOUR
            e = complex(np.cos(ang), np.sin(ang))
            z = lam[j] + rho * e
            sec.exact_rows(z, hyb, outs, hf, nw, val, der, scr)
            for r in range(nw):
                acc = val[r]
                for i in range(lo[j], hi[j] + 1):
                    acc -= W[r, i] * _inv(z - lam[i])
                F[t, r] = acc
        ok = True
        for r in range(nw):
            for p in range(ntay):
                acc = 0j
                for t in range(NCONTOUR):
                    ang = -2.0 * np.pi * ((p * t) % NCONTOUR) / NCONTOUR
                    acc += F[t, r] * complex(np.cos(ang), np.sin(ang))
                a = acc / NCONTOUR / rho ** p
                H[j, r, p] = a if p % 2 == 0 else -a
                if not (np.isfinite(a.real) and np.isfinite(a.imag)):
                    ok = False
        if not ok:
            D[j] = 0.0


@_jit
def hybrid_run(coef, nm, m, k, c, f, md, kk, cc, dt, substeps, u, J, check, y):
    """Steps 2-4 of the module's method for one θ: y (N,) gets the top-floor displacement. ``coef``, ``nm``:
    the low modes' RK4 coefficients (:func:`_kernels.modal_coef`); J the kernel's length, ``check`` its last
    samples that must have decayed. Returns (sum y^2, tail): tail = the largest of those samples relative to
    the largest impulse response (the caller compares it with TAIL_TOL)."""
    N = u.size
    e = np.zeros(J + 1)
    e[1] = 1.0
    yd = np.empty(J + 1)
    ym = np.empty(J + 1)
    kern.tridiag_rk4(m, k, c, f, md, kk, cc, dt, substeps, e, yd, True)
    kern.modal_run(coef, nm, e, ym, True)
    d = np.empty(J)
    scale = 0.0
    for j in range(J):
        d[j] = yd[j + 1] - ym[j + 1]
        scale = max(scale, abs(yd[j + 1]))
    tail = 0.0
    for j in range(J - check, J):
        tail = max(tail, abs(d[j]))
    u0 = u[0]
    d0 = np.zeros(J)
    if u0 != 0.0:
        # the first sample's own kernel (the state starts at rest: no input before it)
        e0 = np.zeros(J)
        e0[0] = 1.0
        kern.tridiag_rk4(m, k, c, f, md, kk, cc, dt, substeps, e0, yd[:J], True)
        kern.modal_run(coef, nm, e0, ym[:J], True)
        for j in range(J):
            d0[j] = yd[j] - ym[j]
            scale = max(scale, abs(yd[j]))
        for j in range(J - check, J):
            tail = max(tail, abs(d0[j]))
    kern.modal_run(coef, nm, u, y, True)
    # y[t] += sum_(s >= 1, t - s < J) d[t - s] u[s] + d0[t] u[0]: one axpy per kernel sample (vectorised)
    for j in range(min(J, N - 1)):
        dj = d[j]
        for s in range(1, N - j):
            y[s + j] += dj * u[s]
    if u0 != 0.0:
        for t in range(min(J, N)):
            y[t] += d0[t] * u0
    ss = 0.0
    for t in range(N):
        ss += y[t] * y[t]
    return ss, (tail / scale if scale > 0.0 else np.inf)


@dataclass(frozen=True, eq=False)
class HybridModes:
    """The hybrid path's data for one building, damper floor, step and record length (:func:`hybrid_modes`):
    the low modes and their solver data (as :class:`~tmd_bayes.physics.fast.BareModes`), the high modes'
    eigenvalues, the kernel length J and its checked tail, and the estimated cost against the loop."""

    lam: np.ndarray
    W: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    H: np.ndarray
    D: np.ndarray
    high: np.ndarray
    hyb: np.ndarray
    outs: np.ndarray
    f: int
    J: int
    check: int
    decay: float
    cost: float

    @property
    def solver_args(self) -> tuple:
        return (self.lam, self.W, self.lo, self.hi, self.H, self.D, self.hyb, self.outs, self.f)


def _rk4_growth(lam, h, substeps):
    x = h * lam
    P = 1 + x * (1 + x * (1 / 2 + x * (1 / 6 + x / 24)))
    return np.abs(P) ** substeps


def hybrid_modes(building, f: int, h: float, substeps: int, n_samples: int, outputs=None, spectrum=None):
    """The hybrid path's data, or (None, why not) when it does not apply or would not pay.

    The bare building's damped eigenvalues come from the state matrix (LAPACK, once), their weights and
    condition numbers from the twisted factorizations of the pencil (:func:`_pencil.mode_weights`). The low
    modes are the longest prefix in frequency with condition numbers at most COND_MAX; the high modes must
    all be damped by RK4 at step ``h`` (their growth factor below 1), and the kernel's length J is the steps
    the slowest of them takes to shrink by TAIL_DECAY, times TAIL_MARGIN. Returns (HybridModes, "")."""
    from threadpoolctl import threadpool_limits

    from tmd_bayes.physics.structure import assemble, state_space

    outputs = (building.n_floors - 1,) if outputs is None else tuple(int(o) for o in outputs)
    m, k, c = (np.ascontiguousarray(a, dtype=float) for a in (building.masses, building.stiffnesses,
                                                               building.dampings))
    n = m.size
    M, C, K = assemble(building)
    if spectrum is None or np.asarray(spectrum).size != 2 * n:
        A, _ = state_space(M, C, K)
        with threadpool_limits(1):
            spectrum = np.linalg.eigvals(A)
    spectrum = np.asarray(spectrum)
    up = spectrum.imag > 0
    if int(up.sum()) != n:
        return None, "the bare building has real (overdamped) modes"
    lam = spectrum[up]
    lam = np.ascontiguousarray(lam[np.argsort(lam.imag, kind="stable")])
    norms = np.array([float(np.max(m)), float(np.max(np.abs(C).sum(axis=1))), float(np.max(np.abs(K).sum(axis=1)))])
    W = np.empty((2 + len(outputs), n), dtype=np.complex128)
    cond = np.empty(n)
    pen.mode_weights(lam, m, k, c, int(f), np.array(outputs, dtype=np.int64), norms, W, cond)
    # the condition numbers relative to T'(l) rather than to T's norms (Tisseur's, which at the lowest modes of
    # a tall building is ||K|| / |l| times too large): ||x||^2 ||T'(l)|| / |x^T T'(l) x|, 1 for a real mode
    al = np.abs(lam)
    cond = cond * al * (2.0 * al * norms[0] + norms[1]) / (al * al * norms[0] + al * norms[1] + norms[2])
    bad = np.flatnonzero(~(cond <= COND_MAX) | ~np.all(np.isfinite(W), axis=0))
    nl = int(bad[0]) if bad.size else n
    if nl < 2:
        return None, f"no well-conditioned low modes (condition number {cond[0]:.1e} at the first)"
    high = np.ascontiguousarray(lam[nl:])
    decay = float(np.max(_rk4_growth(high, h, substeps))) if high.size else 0.0
    if not decay < 1.0:
        return None, f"a high mode is not damped by RK4 at this step (growth {decay:.3f})"
    J = int(np.ceil(TAIL_MARGIN * np.log(TAIL_DECAY) / np.log(decay))) + 16 if decay > 0.0 else 16
    check = max(8, J // 5)
    # cost against the loop's N steps of n floors: the low modes' recurrence (a mode-step about a fifth of a
    # floor-step), the J-step impulse runs (one, or two when a record starts away from 0) and the convolution
    cost = (nl * n_samples / 5.0 + 1.5 * J * n + 0.25 * J * n_samples) / (n * n_samples)
    if J >= n_samples or cost > MAX_COST:
        return None, f"the high modes' kernel would be too long ({J} steps, estimated cost {cost:.2f} of the loop)"
    # the low modes' eigenvalues and weights again, from the series-spring pivots (accurate at low frequency)
    lam_l = np.ascontiguousarray(lam[:nl])
    W_l = np.ascontiguousarray(W[:, :nl])
    pen.refine_modes_springs(lam_l, m, k, c, int(f), np.array(outputs, dtype=np.int64), W_l, 2)
    idx = np.arange(nl)
    lo = np.maximum(idx - sec.KWIN, 0).astype(np.int64)
    hi = np.minimum(idx + sec.KWIN, nl - 1).astype(np.int64)
    H = np.zeros((nl, W.shape[0], sec.NTAY), dtype=np.complex128)
    D = np.zeros(nl)
    hyb = np.ascontiguousarray(np.vstack([m, k, c]))
    outs = np.array(outputs, dtype=np.int64)
    far_field_exact(lam_l, W_l, lo, hi, high, hyb, outs, np.int64(f), H, D)
    return HybridModes(lam_l, W_l, lo, hi, H, D, high, hyb, outs, int(f), J, check, decay, cost), ""


def hybrid_eval(hm: HybridModes, mf: float, md: float, kk: float, cc: float, dt: float, substeps: int, u, y):
    """One θ (SI) on the hybrid path, RK4 known to be stable: (sum y^2, fail, tail); y (N,) gets the
    top-floor displacement. fail 0 when the result stands; else the caller runs the loop (fail a
    ``_kernels`` code, or FAIL_HYBRID_TAIL when the kernel's tail check failed)."""
    nl = hm.lam.size
    roots = np.empty(nl + 2, dtype=np.complex128)
    resid = np.empty((hm.W.shape[0] - 2, nl + 2), dtype=np.complex128)
    count, fl, _ = sec.eigen_hybrid(*hm.solver_args, mf, md, kk, cc, roots, resid)
    if fl != sec.OK:
        return 0.0, kern.FAIL_NOT_CONVERGED if fl == sec.NOT_CONVERGED else kern.FAIL_EIGEN_IDENTITY, np.inf
    if not np.all(np.isfinite(resid[:, :count])):
        return 0.0, kern.FAIL_NONFINITE, np.inf
    h = dt / substeps
    coef = np.empty((6, count))
    kern.modal_coef(roots, resid, count, 0, h, substeps, coef)
    ss, tail = hybrid_run(coef, count, hm.hyb[0], hm.hyb[1], hm.hyb[2], hm.f, md, kk, cc, dt, substeps, u, hm.J,
                          hm.check, y)
    if not (tail <= TAIL_TOL and np.isfinite(ss)):
        return ss, kern.FAIL_HYBRID_TAIL, tail
    return ss, kern.FAIL_NONE, tail


def warm_up(hm: HybridModes, mf: float, total_mass: float, dt: float, substeps: int) -> None:
    """Run :func:`hybrid_eval` once on a short zero record (its kernels compile or load from numba's cache
    here, not at the first θ); a 1 % damper tuned to the first low mode."""
    md = 0.01 * total_mass
    w = abs(hm.lam[0])
    u = np.zeros(hm.J + 4)
    y = np.empty(u.size)
    hybrid_eval(hm, mf, md, md * w * w, 0.2 * md * w, dt, substeps, u, y)
