"""Compiled (numba) output kernels of the response quantities: on the dense RK4 map, in the damped modal
coordinates of the fast path (:func:`modal_outputs_setup`, :func:`modal_outputs_run`) and on the O(n)-per-step
tridiagonal RK4 loop that is the modal path's fallback (:func:`tridiag_misfit`).

The likelihood of any objective needs, per θ, Σ_n |C z[n] + D u[n]|² (σ folded into C, D) and the peak
damper stroke max_n |z[n]_d - z[n]_f|: computed on the fly during the recurrence, no state history stored
and no BLAS call (on two shared cores a small OpenBLAS product costs more than the whole recurrence).
Serial, ``cache=True``, ``nogil=True``, as :mod:`tmd_bayes.physics._kernels`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from tmd_bayes.physics._kernels import (FAIL_CLOSE_EIGENVALUES, FAIL_MODAL_IDENTITY, FAIL_NONE, FAIL_NONFINITE,
                                         distinct_neighbours, modal_eigen, padded_modes, rk4_radius,
                                         rk4_scalar_map, store_mode)

__all__ = ["dense_misfit", "dense_rows_misfit", "modal_outputs_setup", "modal_outputs_run", "tridiag_misfit"]


@njit(cache=True, nogil=True, error_model="numpy")
def dense_rows_misfit(PhiT, G0, G1, u, C, D, sd, sf, peaks):  # pragma: no cover - compiled
    """z[0] = 0, z[n+1] = Phi z[n] + G0 u[n] + G1 u[n+1]; returns Σ_n Σ_r (C z[n] + D u[n])_r² and writes
    peaks[i] = max_n |z[n]_sd[i] - z[n]_sf[i]| (each damper's peak stroke; sd, sf int arrays of length K,
    K = 0: no stroke). One damper or several (:mod:`tmd_bayes.physics.multi_outputs`).

    PhiT (d, d) Phi transposed, C-contiguous; C (r, d), D (r,). A non-finite state makes the sum non-finite.
    """
    d = PhiT.shape[0]
    N = u.shape[0]
    R = C.shape[0]
    K = sd.shape[0]
    x = np.zeros(d)
    xn = np.empty(d)
    ss = 0.0
    for i in range(K):
        peaks[i] = 0.0
    for r in range(R):
        y = D[r] * u[0]
        ss += y * y
    for n in range(N - 1):
        un = u[n]
        un1 = u[n + 1]
        for i in range(d):
            xn[i] = G0[i] * un + G1[i] * un1
        for j in range(d):
            xj = x[j]
            for i in range(d):
                xn[i] += PhiT[j, i] * xj
        for i in range(d):
            x[i] = xn[i]
        for r in range(R):
            y = D[r] * un1
            for i in range(d):
                y += C[r, i] * x[i]
            ss += y * y
        for i in range(K):
            s = abs(x[sd[i]] - x[sf[i]])
            if s > peaks[i] or not s == s:
                peaks[i] = s
    return ss


def dense_misfit(PhiT, G0, G1, u, C, D, sd, sf):
    """(Σ_n Σ_r (C z[n] + D u[n])_r², peak stroke) of one damper: :func:`dense_rows_misfit` with the stroke
    |z_sd - z_sf| (sd < 0: none, the peak is then 0). A non-finite state makes the sum non-finite (the caller
    checks)."""
    k = 1 if sd >= 0 else 0
    sds = np.full(k, sd, dtype=np.int64)
    sfs = np.full(k, sf, dtype=np.int64)
    peaks = np.zeros(max(k, 1))
    ss = dense_rows_misfit(PhiT, G0, G1, u, C, D, sds, sfs, peaks)
    return ss, peaks[0]


# ---- the modal fast path for output rows ---------------------------------------------------------------
# failure and status codes, and the scalar RK4 step, are the top-displacement path's own


@njit(cache=True, nogil=True, error_model="numpy")
def modal_outputs_setup(bare, mf, md, kk, cc, h, substeps, E0, E1, E2, D, rf, tol,
                        lam, coef, A, Bm, e, sA, sB):  # pragma: no cover - compiled
    """Eigen-solve and the per-mode output coefficients of output rows for one damper.

    The residue rows of ``bare`` (``fast.bare_modes(..., outputs=floors)``) give X_j,i, the displacement of
    output floor j in mode i per unit modal input; the damper's is X_d = X_f k/(k + md l^2) (k = cc l + kk;
    the eigenvector's damper entry -1/(md l^2) over its floor entry (T_b^-1)_ff = -(1/k + 1/(md l^2))), with
    X_f the residue of row ``rf``. The state's modal vector is (X, l X), so a row y = S z + P z' + d u has the
    per-mode coefficient c_r,i = sum_j X_j,i (E0 + l E1 + l^2 E2)[r, j] (E0 = S_x, E1 = P_x + S_v, E2 = P_v over
    the columns: the output floors, then the damper as the last column) and the feed-through D = P B + d.

    Modes (one per conjugate pair, one per real eigenvalue) are unit-input scalar RK4 recurrences
    w[t+1] = mu w[t] + (mu g1 + g0) u[t], q = w + g1 u; the row is y_r[t] = sum_i (A_ri Re w_i + Bm_ri Im w_i)
    + e_r u[t] (conjugates folded into A, Bm; e holds D and the g1 terms). sA, sB: the same for the stroke
    x_d - x_f (the peak), when ``rf`` >= 0 and the damper column is present.

    Outputs lam (n+2,) complex, coef (6, n+2) rows mu.re, mu.im, c.re, c.im, g1.re, g1.im; A, Bm (R, n+2); e (R + 1,) (the
    last entry for the stroke); sA, sB (n+2,).
    Returns (n_modes, fail, rho, sweeps) as :func:`tmd_bayes.physics._kernels.modal_setup`; the same
    acceptance tests, applied to every output floor's residues and the damper's: sum_i X_i = 0 and
    sum_i l_i X_i = -1 (rows of B and A B) within tol[1] of sum |l^k X|, sum |l X| <= tol[2], neighbours
    apart by tol[0].
    """
    n = bare[0].size
    nf = bare[1].shape[0] - 2
    resid = np.empty((nf, n + 2), dtype=np.complex128)
    count, fl, sweeps = modal_eigen(bare, mf, md, kk, cc, lam, resid)
    if fl != FAIL_NONE:
        return 0, fl, -1.0, sweeps
    rho = rk4_radius(lam, count, h, substeps)
    if not np.isfinite(rho):
        return 0, FAIL_NONFINITE, -1.0, sweeps
    if rho > 1.0:
        return 0, FAIL_NONE, rho, sweeps
    if not distinct_neighbours(lam, count, tol[0]):
        return 0, FAIL_CLOSE_EIGENVALUES, rho, sweeps
    fl = modal_outputs_coef(lam, resid, count, md, kk, cc, h, substeps, E0, E1, E2, D, rf, tol, coef, A, Bm, e,
                            sA, sB)
    return (count if fl == FAIL_NONE else 0), fl, rho, sweeps


@njit(cache=True, nogil=True, error_model="numpy")
def modal_outputs_coef(lam, resid, count, md, kk, cc, h, substeps, E0, E1, E2, D, rf, tol,
                       coef, A, Bm, e, sA, sB):  # pragma: no cover - compiled
    """The per-mode output coefficients of :func:`modal_outputs_setup` from an eigen-solution (lam, resid,
    count; neighbours already checked); returns FAIL_NONE, FAIL_NONFINITE or FAIL_MODAL_IDENTITY."""
    nf = resid.shape[0]
    R = E0.shape[0]
    ncol = E0.shape[1]  # nf output floors (+ 1: the damper)
    has_d = ncol > nf
    X = np.empty(ncol, dtype=np.complex128)
    s0 = np.zeros(ncol)
    s1 = np.zeros(ncol)
    g0s = np.zeros(ncol)
    g1s = np.zeros(ncol)
    for r in range(R + 1):
        e[r] = D[r] if r < R else 0.0
    for i in range(count):
        li = lam[i]
        real = li.imag == 0.0
        w = 1.0 if real else 2.0
        for j in range(nf):
            X[j] = resid[j, i]
        if has_d:
            kl = cc * li + kk
            X[nf] = X[rf] * kl / (kl + md * li * li)
        for j in range(ncol):
            if real:
                X[j] = complex(X[j].real, 0.0)
            if not (np.isfinite(X[j].real) and np.isfinite(X[j].imag)):
                return FAIL_NONFINITE
            s0[j] += w * X[j].real
            s1[j] += w * (li * X[j]).real
            g0s[j] += w * abs(X[j])
            g1s[j] += w * abs(li * X[j])
        mu, g0, g1 = rk4_scalar_map(h * li, h, substeps)
        store_mode(coef, i, mu, mu * g1 + g0, g1, real)
        if real:
            g1 = complex(g1.real, 0.0)
        l2 = li * li
        for r in range(R):
            cr = 0j
            for j in range(ncol):
                cr += X[j] * (E0[r, j] + li * E1[r, j] + l2 * E2[r, j])
            A[r, i] = w * cr.real
            Bm[r, i] = -w * cr.imag
            e[r] += w * (cr * g1).real
        if has_d and rf >= 0:
            cs = X[nf] - X[rf]
            sA[i] = w * cs.real
            sB[i] = -w * cs.imag
            e[R] += w * (cs * g1).real
    for j in range(ncol):
        if g1s[j] > tol[2] or abs(s0[j]) > tol[1] * g0s[j] or abs(s1[j] + 1.0) > tol[1] * g1s[j]:
            return FAIL_MODAL_IDENTITY
    return FAIL_NONE


#: samples per block of :func:`modal_outputs_run` (the modal states of a block are kept, then projected)
OUT_BLOCK = 64


@njit(cache=True, nogil=True, error_model="numpy", fastmath={"reassoc", "contract"})
def modal_outputs_run(coef, nm, A, Bm, e, sA, sB, stroke, u):  # pragma: no cover - compiled
    """Run the unit-input modal recurrences of :func:`modal_outputs_setup` and accumulate, per sample,
    sum_r y_r^2 and (``stroke``) the peak |x_d - x_f|; no history. Returns (sum of squares, peak).

    Time-blocked: the modal states of OUT_BLOCK samples are stored mode by mode (modes padded to a multiple of
    4), then each output row is formed for the whole block as a sum over modes of a coefficient times a
    contiguous run of states (vectorised over the samples, no per-sample reduction over the modes; four modes
    per pass over the block's outputs)."""
    R = A.shape[0]
    # q[0] = 0: w[0] = -g1 u[0] (every row is then its feed-through D u[0])
    npad, mr, mi, cr, ci, zr, zi = padded_modes(coef, nm, u[0])
    K2 = 2 * npad  # npad is a multiple of 4 (_kernels.MODE_PAD)
    RR = R + 1 if stroke else R
    M = np.zeros((RR, K2))  # row r on (Re w, Im w); the last row the stroke
    for k in range(nm):
        for r in range(R):
            M[r, k] = A[r, k]
            M[r, npad + k] = Bm[r, k]
        if stroke:
            M[R, k] = sA[k]
            M[R, npad + k] = sB[k]
    N = u.size
    ZT = np.zeros((K2, OUT_BLOCK))
    Y = np.empty(OUT_BLOCK)
    ss = 0.0
    peak = 0.0
    t0 = 0
    while t0 < N:
        T = min(OUT_BLOCK, N - t0)
        for j in range(T):
            t = t0 + j
            if t > 0:
                up = u[t - 1]
                for k in range(npad):
                    xr = mr[k] * zr[k] - mi[k] * zi[k] + cr[k] * up
                    zi[k] = mr[k] * zi[k] + mi[k] * zr[k] + ci[k] * up
                    zr[k] = xr
            for k in range(npad):
                ZT[k, j] = zr[k]
                ZT[npad + k, j] = zi[k]
        for r in range(RR):
            er = e[r]
            for j in range(T):
                Y[j] = er * u[t0 + j]
            for k in range(0, K2, 4):  # K2 is a multiple of 8: four modes' terms per pass over Y
                m0 = M[r, k]
                m1 = M[r, k + 1]
                m2 = M[r, k + 2]
                m3 = M[r, k + 3]
                for j in range(T):
                    Y[j] += m0 * ZT[k, j] + m1 * ZT[k + 1, j] + m2 * ZT[k + 2, j] + m3 * ZT[k + 3, j]
            if r < R:
                acc = 0.0
                for j in range(T):
                    acc += Y[j] * Y[j]
                ss += acc
            else:
                for j in range(T):
                    s = abs(Y[j])
                    if s > peak or not s == s:
                        peak = s
        t0 += T
    return ss, peak


@njit(cache=True, nogil=True, error_model="numpy")
def _accel(m, k, c, f, md, kk, cc, xs, vs, ug, st, kv):  # pragma: no cover - compiled
    """Relative accelerations kv (n+1,) of floors and damper at (xs, vs) and ground acceleration ug."""
    n = m.size
    st[0] = k[0] * xs[0] + c[0] * vs[0]
    for i in range(1, n):
        st[i] = k[i] * (xs[i] - xs[i - 1]) + c[i] * (vs[i] - vs[i - 1])
    st[n] = 0.0
    fd = kk * (xs[n] - xs[f]) + cc * (vs[n] - vs[f])
    for i in range(n):
        kv[i] = (st[i + 1] - st[i]) / m[i] - ug
    kv[f] += fd / m[f]
    kv[n] = -fd / md - ug


@njit(cache=True, nogil=True, error_model="numpy")
def tridiag_misfit(m, k, c, f, md, kk, cc, dt, substeps, u, Sp, Sc, Sv, Pp, Pc, Pv, d, sd, sf):  # pragma: no cover
    """The fallback of the modal output path: the paper's RK4 on building + damper, O(n) per step (the
    arithmetic of :func:`tmd_bayes.physics._kernels.tridiag_rk4`), and per sample the output rows
    y = S z + P z' + d u (z' = A z + B u at the sample) from S and P in CSR form (row pointers Sp, columns Sc,
    values Sv over z = (x floors, x_d, x' floors, x_d')); O(n + nonzeros) per sample.
    Returns (sum_t sum_r y_r^2, peak |z_sd - z_sf|) (sd < 0: no stroke, peak 0)."""
    n = m.size
    nd = n + 1
    h = dt / substeps
    R = d.size
    needP = Pp[R] > 0
    z = np.zeros(2 * nd)   # x then v
    zd = np.empty(2 * nd)  # v then a at the sample
    xs = np.empty(nd)
    vs = np.empty(nd)
    ax = np.empty(nd)
    av = np.empty(nd)
    kv = np.empty(nd)
    st = np.empty(n + 1)
    N = u.size
    ss = 0.0
    peak = 0.0
    for t in range(N):
        if t > 0:
            u0 = u[t - 1]
            du = u[t] - u[t - 1]
            for j in range(substeps):
                for q in range(nd):
                    ax[q] = 0.0
                    av[q] = 0.0
                    xs[q] = z[q]
                    vs[q] = z[nd + q]
                for stage in range(4):
                    if stage == 0:
                        fr = j / substeps
                        wgt = 1.0
                    elif stage == 3:
                        fr = (j + 1.0) / substeps
                        wgt = 1.0
                    else:
                        fr = (j + 0.5) / substeps
                        wgt = 2.0
                    _accel(m, k, c, f, md, kk, cc, xs, vs, u0 + fr * du, st, kv)
                    if stage < 3:
                        a2 = 0.5 * h if stage < 2 else h
                        for q in range(nd):
                            ax[q] += wgt * vs[q]
                            av[q] += wgt * kv[q]
                            xn = z[q] + a2 * vs[q]
                            vs[q] = z[nd + q] + a2 * kv[q]
                            xs[q] = xn
                    else:
                        for q in range(nd):
                            ax[q] += vs[q]
                            av[q] += kv[q]
                for q in range(nd):
                    z[q] += h / 6.0 * ax[q]
                    z[nd + q] += h / 6.0 * av[q]
        ut = u[t]
        if needP:
            for q in range(nd):
                xs[q] = z[q]
                vs[q] = z[nd + q]
            _accel(m, k, c, f, md, kk, cc, xs, vs, ut, st, kv)
            for q in range(nd):
                zd[q] = z[nd + q]
                zd[nd + q] = kv[q]
        for r in range(R):
            y = d[r] * ut
            for p in range(Sp[r], Sp[r + 1]):
                y += Sv[p] * z[Sc[p]]
            for p in range(Pp[r], Pp[r + 1]):
                y += Pv[p] * zd[Pc[p]]
            ss += y * y
        if sd >= 0:
            s = abs(z[sd] - z[sf])
            if s > peak or not s == s:
                peak = s
    return ss, peak
