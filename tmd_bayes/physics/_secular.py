"""Compiled (numba) eigen-solver of the fast path for buildings of any height: the secular equation of the
damper on the bare building's damped modes. See :mod:`tmd_bayes.physics.fast` for where it is used.

The bare building (no damper) has the quadratic pencil T_b(l) = l^2 M + l C + K with 2n damped eigenvalues
l_i (conjugate pairs; the n upper ones are kept, sorted by frequency) and eigenvectors phi_i, normalised by
a_i = phi_i^T T_b'(l_i) phi_i, so that T_b(mu)^-1 = sum_i phi_i phi_i^T / (a_i (mu - l_i)) over all 2n.
None of that depends on the damper: it is computed once per building (:func:`fast.bare_modes`).

The damper (mass md, link k(mu) = cc mu + kk to floor f) is a rank-one change of the pencil. Eliminating
it, the damped eigenvalues of building + damper are the 2n + 2 roots of the secular function

    F(mu) = 1/k(mu) + 1/(md mu^2) + g(mu),     g(mu) = sum_i w_i / (mu - l_i),  w_i = phi_i[f]^2 / a_i,

and for a root mu the eigenvector is v = T_b(mu)^-1 e_f (floors), v_d = -1/(md mu^2) (damper), with
v^T T'(mu) v = -F'(mu). The modal input of the ground acceleration is beta = (h_p(mu) - 1/mu^2) / F'(mu),
h_p(mu) = sum_i q_i / (mu - l_i), q_i = (phi_i^T M r) phi_i[f] / a_i, and the output "floor r displacement"
has the per-mode coefficient v_r = h_r(mu) = sum_i o_ri / (mu - l_i), o_ri = phi_i[r] phi_i[f] / a_i: an
output is one row of weights, and the residue of mode mu in it is R = h_r(mu) beta.

Every such sum is O(n) when written out; here each root mu_k = l_j + delta_k is kept as an offset from its
anchor pole l_j and the sum is split into the poles near l_j (index window j-KWIN..j+KWIN, summed directly)
and the far poles (the rest, and all the conjugates), whose sum is a Taylor series in delta with
coefficients H[j, row, p] = sum_far c_i / (l_j - l_i)^(p+1) computed once per building. The series is used
only where |delta| <= RHO_MAX times the distance to the nearest far pole (error below RHO_MAX^NTAY of the
sum's scale); elsewhere the far sum is done directly. So one evaluation costs O(KWIN + NTAY), not O(n).

Roots are found by a local Ehrlich-Aberth iteration: Newton on F(mu) prod_near (mu - l_i) / prod_(near
roots) (mu - mu_l), the nearby poles divided out and the nearby roots deflated, started from the
first-order shift of each pole (the damper root from its fixed-base frequency). The damper pair, when it
leaves the upper half-plane (an overdamped damper), comes from the trace and determinant identities

    sum(roots) - sum(poles) = -cc/md - cc/m_f,      prod(roots) / prod(poles) = kk/md,

and a Newton polish. Both identities are then checked for every solution (a missed or doubled root breaks
them), besides the modal identities of the caller.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from tmd_bayes.physics import _pencil as pen
from tmd_bayes.physics._cplx import _abs2, _inv

_jit = njit(cache=True, nogil=True, error_model="numpy")

KWIN = 12          # poles each side of the anchor summed directly
KROOT = 12         # roots each side deflated in the local Aberth correction
NTAY = 24         # Taylor terms of the far-pole sums
RHO_MAX = 0.2     # |delta| / (distance to the nearest far pole) allowed for the Taylor far field
MAXIT = 60
CONV_TOL = 1e-11  # relative correction below which a root is final (applied: the error left is ~its square)
IDENT_TOL = 1e-8  # trace and determinant identities, relative to their scale
DUP_TOL = 1e-9    # two iterates closer than this (relative) sit on one root
MAX_REPAIRS = 4
LOG_RHO_MAX = np.log(RHO_MAX)

# failure codes (the same numbers as tmd_bayes.physics._kernels)
OK = 0
NOT_CONVERGED = 1
IDENTITY = 5
NONFINITE = 6


@_jit
def far_field(lam, W, lo, hi, H, D):
    """Taylor coefficients of the far-pole sums (once per building).

    lam (n,) upper poles; W (nw, n) weight rows; lo, hi (n,) the near window of each anchor; fills
    H (n, nw, NTAY): H[j, r, p] = sum_far W[r, i] / (l_j - l_i)^(p+1) (far: upper poles outside the window
    and every conjugate pole, with conjugate weights); D (n,): distance from l_j to its nearest far pole.
    """
    n = lam.size
    nw = W.shape[0]
    ntay = H.shape[2]
    for j in range(n):
        dmin = np.inf
        for r in range(nw):
            for p in range(ntay):
                H[j, r, p] = 0j
        for s in range(2):
            for i in range(n):
                if s == 0 and lo[j] <= i <= hi[j]:
                    continue
                li = lam[i] if s == 0 else lam[i].conjugate()
                d = lam[j] - li
                dmin = min(dmin, np.sqrt(_abs2(d)))
                t = _inv(d)
                for r in range(nw):
                    c = W[r, i] if s == 0 else W[r, i].conjugate()
                    pw = c * t
                    for p in range(ntay):
                        H[j, r, p] += pw
                        pw *= t
        ok = True
        for r in range(nw):
            for p in range(ntay):
                if not (np.isfinite(H[j, r, p].real) and np.isfinite(H[j, r, p].imag)):
                    ok = False
        D[j] = dmin if ok else 0.0


@_jit
def _taylor_terms(rho):
    """Taylor terms needed at |delta| = rho * D: the fewest P with rho^P <= RHO_MAX^NTAY (the tail of the
    far-pole series is below (sum |c_i / d_i|) rho^P / (1 - rho), the bound the full NTAY terms give at
    the radius limit RHO_MAX); at least 2, at most NTAY."""
    if rho <= 0.0:
        return 2
    p = int(np.ceil(NTAY * LOG_RHO_MAX / np.log(rho)))
    return min(max(p, 2), NTAY)


@_jit
def rest_sums(j, delta, mu, lam, W, lo, hi, H, D, nrows, nder, val, der):
    """Sums over all 2n poles except the anchor pole j, at mu = l_j + delta: rows 0..nrows-1 into val, the
    mu-derivative of rows 0..nder-1 into der; returns the sum of 1 / (mu - l_i) over the near poles (the
    Aberth correction's own near term). Near poles directly, the far ones by their Taylor series (H) where
    |delta| <= RHO_MAX D[j], else directly. Shared by the one-damper solver (:func:`_rest_sums`, nder = 1)
    and the rank-K one (:mod:`tmd_bayes.physics._multi_kernels`)."""
    n = lam.size
    for r in range(nrows):
        val[r] = 0j
    for r in range(nder):
        der[r] = 0j
    sn = 0j
    # near poles, directly (l_j - l_i + delta keeps delta's precision)
    for i in range(lo[j], hi[j] + 1):
        if i == j:
            continue
        t = _inv((lam[j] - lam[i]) + delta)
        sn += t
        for r in range(nrows):
            val[r] += W[r, i] * t
        for r in range(nder):
            der[r] -= W[r, i] * t * t
    ad = np.sqrt(_abs2(delta))
    if ad <= RHO_MAX * D[j]:
        x = -delta
        # one term more than the value needs, for the derivative (its tail starts at P rho^(P-1))
        P = min(_taylor_terms(ad / D[j] if ad > 0.0 else 0.0) + 1, NTAY)
        # value and derivative of a row in one loop (two independent Horner chains)
        for r in range(nder):
            acc = H[j, r, P - 1]
            dac = (P - 1) * H[j, r, P - 1]
            for p in range(P - 2, 0, -1):
                acc = acc * x + H[j, r, p]
                dac = dac * x + p * H[j, r, p]
            acc = acc * x + H[j, r, 0]
            val[r] += acc
            der[r] -= dac
        for r in range(nder, nrows):
            acc = H[j, r, P - 1]
            for p in range(P - 2, -1, -1):
                acc = acc * x + H[j, r, p]
            val[r] += acc
    else:
        for s in range(2):
            for i in range(n):
                if s == 0 and lo[j] <= i <= hi[j]:
                    continue
                if s == 0:
                    t = _inv((lam[j] - lam[i]) + delta)
                else:
                    t = _inv(mu - lam[i].conjugate())
                for r in range(nrows):
                    c = W[r, i] if s == 0 else W[r, i].conjugate()
                    val[r] += c * t
                for r in range(nder):
                    der[r] -= (W[r, i] if s == 0 else W[r, i].conjugate()) * t * t
    return sn


@_jit
def _rest_sums(j, delta, mu, lam, W, lo, hi, H, D, nrows, val, der):
    """:func:`rest_sums` for the one-damper solver: rows 0..nrows-1 into val, the mu-derivative of row 0
    into der[0], the near poles' sum of 1 / (mu - l_i) (the Aberth correction's own near term) into der[1]."""
    der[1] = rest_sums(j, delta, mu, lam, W, lo, hi, H, D, nrows, 1, val, der)


@_jit
def limit_shift(lam, j, d1):
    """A start's shift d1 of pole j limited to half the gap to its neighbours (and to Im l_j); 0 if not finite."""
    n = lam.size
    gap = lam[j].imag
    if j > 0:
        gap = min(gap, np.sqrt(_abs2(lam[j] - lam[j - 1])))
    if j < n - 1:
        gap = min(gap, np.sqrt(_abs2(lam[j + 1] - lam[j])))
    a1 = np.sqrt(_abs2(d1))
    if not np.isfinite(a1):
        return 0j
    if a1 > 0.5 * gap:
        return d1 * (0.5 * gap / a1)
    return d1


@_jit
def repair_duplicates(nr, kroot, cen, dl, anc, done):
    """Two iterates on one root (a root missed): restart the one that moved further from its anchor from the
    far side of its pole (an unanchored one, anc = -1, 10 % away); the deflation of the other keeps it off that
    root. Iterates i and l are compared for |i - l| <= kroot. Returns True when one was restarted (marked not
    done)."""
    redo = False
    for i in range(nr):
        for l in range(i + 1, min(nr, i + kroot + 1)):
            dd2 = _abs2((cen[i] - cen[l]) + (dl[i] - dl[l]))
            if dd2 < DUP_TOL * DUP_TOL * _abs2(cen[i] + dl[i]):
                q = l if _abs2(dl[l]) >= _abs2(dl[i]) else i
                if anc[q] >= 0:
                    dl[q] = -0.5 * dl[q]
                else:
                    dl[q] = dl[q] + 0.1 * (cen[q] + dl[q])
                done[q] = False
                redo = True
    return redo


@_jit
def _all_sums(mu, lam, W, nrows, val, der):
    """Sums over all 2n poles at mu directly (roots without an anchor pole: the damper's)."""
    n = lam.size
    for r in range(nrows):
        val[r] = 0j
    d0 = 0j
    for s in range(2):
        for i in range(n):
            li = lam[i] if s == 0 else lam[i].conjugate()
            t = _inv(mu - li)
            for r in range(nrows):
                c = W[r, i] if s == 0 else W[r, i].conjugate()
                val[r] += c * t
            d0 -= (W[0, i] if s == 0 else W[0, i].conjugate()) * t * t
    der[0] = d0


@_jit
def exact_rows(mu, hyb, outs, hf, nrows, val, der, scr):
    """The weight rows' sums over all 2n bare poles at mu, from the bare resolvent itself (no modes): one
    tridiagonal solve v = T_b(mu)^-1 e_f (:func:`_pencil.resolvent_column_springs`, O(n)); val[0] = v_f, val[1] =
    sum_j m_j v_j, val[2 + i] = v[outs[i]] (rows 0..nrows-1), der[0] = d v_f / dmu = -v^T T_b'(mu) v.
    ``hyb`` (3, n) holds the building's m, k, c (SI), ``hf`` the damper floor, scr (3, n) complex scratch.
    The hybrid solver's far sums (:func:`solve` with ``hyb``): exact whatever the high modes' conditioning."""
    m = hyb[0]
    k = hyb[1]
    c = hyb[2]
    g = pen.resolvent_column_springs(mu, m, k, c, hf, scr[0], scr[1], scr[2])
    v = scr[2]
    val[0] = g
    if nrows > 1:
        sm = 0j
        for j in range(m.size):
            sm += m[j] * v[j]
        val[1] = sm
    for r in range(2, nrows):
        val[r] = v[outs[r - 2]]
    a2, a1, _ = pen.quadratic_forms(v, m, k, c)
    der[0] = -(2.0 * mu * a2 + a1)


@_jit
def _rest_sums_h(j, delta, mu, lam, W, lo, hi, H, D, nrows, val, der, hyb, outs, hf, scr):
    """:func:`_rest_sums`; for the hybrid solver (``hyb`` not empty) where the far poles' Taylor series does
    not hold (|delta| > RHO_MAX D[j]), the sums from :func:`exact_rows` less the anchor's own term (the
    direct sum over poles would miss the high modes, which the hybrid does not have)."""
    if hyb is None:  # the modal path (None-typed: numba prunes the rest when it compiles that signature)
        _rest_sums(j, delta, mu, lam, W, lo, hi, H, D, nrows, val, der)
        return
    if np.sqrt(_abs2(delta)) <= RHO_MAX * D[j]:
        _rest_sums(j, delta, mu, lam, W, lo, hi, H, D, nrows, val, der)
        return
    exact_rows(mu, hyb, outs, hf, nrows, val, der, scr)
    t = _inv(delta)
    for r in range(nrows):
        val[r] -= W[r, j] * t
    der[0] += W[0, j] * t * t
    sn = 0j
    for i in range(lo[j], hi[j] + 1):
        if i != j:
            sn += _inv((lam[j] - lam[i]) + delta)
    der[1] = sn


@_jit
def _all_sums_h(mu, lam, W, nrows, val, der, hyb, outs, hf, scr):
    """:func:`_all_sums`, or for the hybrid solver :func:`exact_rows`."""
    if hyb is None:
        _all_sums(mu, lam, W, nrows, val, der)
        return
    exact_rows(mu, hyb, outs, hf, nrows, val, der, scr)


@_jit
def _damper_terms(mu, md, kk, cc):
    """1/k(mu) + 1/(md mu^2) and its derivative."""
    k = cc * mu + kk
    ik = _inv(k)
    im2 = _inv(md * mu * mu)
    return ik + im2, -cc * ik * ik - 2.0 * im2 * _inv(mu)


@_jit
def _nearest_pole(lam, z):
    """Index of the pole nearest in frequency to Im z (poles sorted by imaginary part)."""
    n = lam.size
    best = 0
    bd = np.inf
    for i in range(n):
        d = abs(lam[i].imag - z.imag)
        if d < bd:
            bd = d
            best = i
    return best


@_jit
def solve(lam, W, lo, hi, H, D, mf, md, kk, cc, mode, c0, anc, cen, dl, roots, resid, work, hyb, outs, hf):
    """All 2n + 2 damped eigenvalues of building + damper and the residues of output rows.

    Parameters
    ----------
    lam, W, lo, hi, H, D : the bare building's data (see :func:`far_field`); W rows 0 (w), 1 (q), 2.. outputs.
    mf : mass of the damper floor (kg); md, kk, cc : the damper (SI).
    mode : 1 the damper pair is complex (its upper root iterated from c0), 2 it is real (from the identities).
    anc (n+2,) int, cen (n+2,) complex, dl (n+2,) complex : work arrays (anchor pole or -1, centre, offset).
    roots (n+2,) complex, output: the representative roots: n + 1 upper ones and, when the damper pair is
        real, two real roots (count returned).
    resid (nw-2, n+2) complex, output: the residue of each output row for each representative root
        (conjugate roots have the conjugate residue).
    work (2, max(nw, 2)) complex scratch.
    hyb (3, n_floors) float, outs (nw-2,) int, hf int: hyb = outs = None for the modal path (numba then
        compiles solve without the hybrid's branches: ``if hyb is None`` on a None-typed argument). Otherwise the
        hybrid solver (:func:`eigen_hybrid`): ``lam`` are the bare building's low modes only, H their far
        field including every other mode (from the resolvent, :func:`tmd_bayes.physics.hybrid.far_field_exact`),
        and sums that the series does not cover come from the resolvent (:func:`exact_rows`: m, k, c = hyb,
        output floors ``outs``, damper floor ``hf``). Only the roots near the low poles and the damper's
        are found (mode 1 only); the trace and determinant identities are not checked (they hold over all).

    Returns
    -------
    (count, fail, sweeps, estimate): fail NOT_CONVERGED with mode 2 means the pair is complex after all,
    and ``estimate`` is its upper root from the identities (a start for mode 1).
    """
    n = lam.size
    nw = W.shape[0]
    val = work[0]
    der = work[1]
    if hyb is None:
        scr = np.empty((3, 0), dtype=np.complex128)
    else:
        scr = np.empty((3, hyb.shape[1]), dtype=np.complex128)
        if mode != 1:
            return 0, IDENTITY, 0, 0j  # the hybrid solver: a real damper pair comes from the identities, not at hand
    # ---- starts --------------------------------------------------------------------------------------
    dcomplex = mode == 1
    nr = n + 1 if dcomplex else n
    # order: pole-anchored roots by pole index, the damper root inserted at its frequency
    ins = n
    if dcomplex:
        ins = 0
        while ins < n and lam[ins].imag < c0.imag:
            ins += 1
    # ints typed int64 from the start (np.int64, not a bare literal): numba compiles a callee once per argument
    # type, and a literal such as 0 or 1 is a type of its own (Literal[int]), so one compile for every signature
    k = np.int64(0)
    one = np.int64(1)
    for i in range(nr):
        if dcomplex and i == ins:
            anc[i] = -1
            cen[i] = c0
            dl[i] = 0j
            continue
        j = k
        k += 1
        anc[i] = j
        cen[i] = lam[j]
        # first-order shift: F = w_j / delta + F_rest(l_j) = 0, limited to half the gap to a neighbour
        _rest_sums_h(j, 0j, lam[j], lam, W, lo, hi, H, D, one, val, der, hyb, outs, hf, scr)
        f0, _ = _damper_terms(lam[j], md, kk, cc)
        dl[i] = limit_shift(lam, j, -W[0, j] * _inv(val[0] + f0))
    # near windows of the damper root (poles by frequency)
    jd = _nearest_pole(lam, c0) if dcomplex else np.int64(0)
    dlo = max(0, jd - KWIN)
    dhi = min(n - 1, jd + KWIN)
    if dcomplex:
        # the pole nearest the damper and the damper root split like a 2x2 problem (a tuned damper):
        # F ~ w/x + D'(c0) (x + l - c0) + G = 0 with x = mu - l, D = 1/k + 1/(md mu^2) vanishing at c0
        _rest_sums_h(jd, 0j, lam[jd], lam, W, lo, hi, H, D, one, val, der, hyb, outs, hf, scr)
        _, dp = _damper_terms(c0, md, kk, cc)
        qa = dp
        qb = dp * (lam[jd] - c0) + val[0]
        qc = W[0, jd]
        sq = np.sqrt(qb * qb - 4.0 * qa * qc)
        x1 = (-qb - sq) / (2.0 * qa)
        if _abs2(-qb + sq) > _abs2(qb + sq):
            x1 = (-qb + sq) / (2.0 * qa)
        x2 = qc / (qa * x1)
        if _abs2(x2) < _abs2(x1):
            x1, x2 = x2, x1
        if np.isfinite(x1.real) and np.isfinite(x1.imag) and np.isfinite(x2.real) and np.isfinite(x2.imag) \
                and (lam[jd] + x2).imag > 0.0:
            for i in range(nr):
                if anc[i] == jd:
                    dl[i] = x1
                elif anc[i] < 0:
                    dl[i] = lam[jd] + x2 - c0
    # ---- local Aberth ----------------------------------------------------------------------------------
    sweeps = -1
    repairs = 0
    done = np.zeros(nr, dtype=np.bool_)
    for it in range(MAXIT):
        left = 0
        for i in range(nr):
            if done[i]:
                continue
            d = dl[i]
            mu = cen[i] + d
            fd, fdp = _damper_terms(mu, md, kk, cc)
            j = anc[i]
            if j >= 0:
                _rest_sums_h(j, d, mu, lam, W, lo, hi, H, D, one, val, der, hyb, outs, hf, scr)
                Fr = val[0] + fd
                Frp = der[0] + fdp
                # correction 1 / (F'/F + 1/delta + S) written as den / (num + den S): no cancellation in
                # F'/F + 1/delta = (Fr' delta + Fr) / (w + Fr delta), and den = 0 at an exact root
                num = Frp * d + Fr
                den = W[0, j] + Fr * d
                S = der[1]  # sum over the near poles q != j of 1 / (mu - l_q), from _rest_sums
            else:
                _all_sums_h(mu, lam, W, one, val, der, hyb, outs, hf, scr)
                num = der[0] + fdp
                den = val[0] + fd
                S = 0j
                for q in range(dlo, dhi + 1):
                    S += _inv(mu - lam[q])
            for l in range(max(0, i - KROOT), min(nr, i + KROOT + 1)):
                if l != i:
                    S -= _inv((cen[i] - cen[l]) + (d - dl[l]))
            corr = den * _inv(num + den * S)
            if not (np.isfinite(corr.real) and np.isfinite(corr.imag)):
                return 0, NONFINITE, it, 0j
            dn = d - corr
            dl[i] = dn
            mu = cen[i] + dn
            if anc[i] < 0 and mu.imag <= 1e-6 * np.sqrt(_abs2(mu)):
                return 0, NOT_CONVERGED, it, 0j  # the damper root heads for the real axis: caller retries
            if _abs2(corr) <= CONV_TOL * CONV_TOL * _abs2(mu):
                done[i] = True
            else:
                left += 1
        if left == 0:
            # two iterates on one root (a root missed): restart one of them (repair_duplicates)
            redo = repairs < MAX_REPAIRS and repair_duplicates(nr, KROOT, cen, dl, anc, done)
            if redo:
                repairs += 1
                continue
            sweeps = it + 1
            break
    if sweeps < 0:
        return 0, NOT_CONVERGED, MAXIT, 0j
    # ---- the damper pair from the identities when it is not an upper root --------------------------------
    ssum = 0.0     # sum over the pole-anchored roots of 2 Re delta
    slog = 0.0     # sum of log |mu / l_j|^2
    sscale = cc / md + cc / mf
    for i in range(nr):
        if anc[i] >= 0:
            z = dl[i] / lam[anc[i]]
            ssum += 2.0 * dl[i].real
            slog += np.log1p(2.0 * z.real + _abs2(z))
            sscale += 2.0 * np.sqrt(_abs2(dl[i]))
    psum = -cc / md - cc / mf - ssum
    pprod = (kk / md) * np.exp(-slog)
    count = nr
    if dcomplex:
        for i in range(nr):
            roots[i] = cen[i] + dl[i]
    else:
        for i in range(nr):
            roots[i] = cen[i] + dl[i]
        dd = 0.25 * psum * psum - pprod
        if dd < 0.0:
            # a complex pair after all: the caller retries with this complex start
            return 0, NOT_CONVERGED, sweeps, complex(0.5 * psum, np.sqrt(-dd))
        sq = np.sqrt(dd)
        r1 = 0.5 * psum - sq if psum < 0 else 0.5 * psum + sq
        r2 = pprod / r1
        rr = (r1, r2)
        for t in range(2):
            x = rr[t]
            xo = rr[1 - t]
            for it2 in range(MAXIT):
                mu = complex(x, 0.0)
                fd, fdp = _damper_terms(mu, md, kk, cc)
                _all_sums_h(mu, lam, W, one, val, der, hyb, outs, hf, scr)
                L = (der[0] + fdp) * _inv(val[0] + fd) - _inv(mu - xo)
                corr = _inv(L).real
                if not np.isfinite(corr):
                    return 0, NONFINITE, sweeps, 0j
                x -= corr
                if abs(corr) <= CONV_TOL * abs(x):
                    break
            roots[nr + t] = complex(x, 0.0)
            anc[nr + t] = -1
            cen[nr + t] = complex(x, 0.0)
            dl[nr + t] = 0j
        count = nr + 2
    # ---- identities: a missed or doubled root breaks them -------------------------------------------------
    tr = ssum + cc / md + cc / mf
    lp = slog
    for i in range(count):
        if anc[i] < 0:
            z = roots[i]
            wgt = 2.0 if dcomplex else 1.0
            tr += wgt * z.real
            sscale += wgt * np.sqrt(_abs2(z))
            lp += wgt * 0.5 * np.log(_abs2(z))
    # (not for the hybrid solver: its roots are those of the low modes only, and the identities hold over all)
    bad = abs(tr) > IDENT_TOL * sscale or abs(lp - np.log(kk / md)) > IDENT_TOL * (1.0 + abs(np.log(kk / md)))
    if hyb is None:
        if bad:
            return 0, IDENTITY, sweeps, 0j
    # ---- residues: R = h_r(mu) beta, beta = (h_p(mu) - 1/mu^2) / F'(mu) ---------------------------------
    for i in range(count):
        d = dl[i]
        mu = cen[i] + d
        fd, fdp = _damper_terms(mu, md, kk, cc)
        j = anc[i]
        if j >= 0:
            _rest_sums_h(j, d, mu, lam, W, lo, hi, H, D, nw, val, der, hyb, outs, hf, scr)
            # with the anchor pole's terms written over delta^2: no 0/0 when the damper barely moves it
            den = -W[0, j] + d * d * (der[0] + fdp)
            num_p = W[1, j] + d * (val[1] - _inv(mu * mu))
            for r in range(2, nw):
                num = (W[r, j] + d * val[r]) * num_p
                if den == 0.0 and num == 0.0:
                    # the root is its pole to the last bit (d = 0) because the pole's weight underflowed: a
                    # mode of a tall tapering building that lives in its lower part, with |phi_f|^2 < 1e-308
                    # |a| at the damper floor; it is decoupled from the damper and its residue in a row with
                    # zero weight is below 1e-154 (the row of the damper floor itself: |phi_f (m phi) / a|)
                    resid[r - 2, i] = 0j
                else:
                    resid[r - 2, i] = num * _inv(den)
        else:
            _all_sums_h(mu, lam, W, nw, val, der, hyb, outs, hf, scr)
            beta = (val[1] - _inv(mu * mu)) * _inv(der[0] + fdp)
            for r in range(2, nw):
                resid[r - 2, i] = val[r] * beta
    return count, OK, sweeps, 0j


@_jit
def eigen(lam, W, lo, hi, H, D, mf, md, kk, cc, roots, resid):
    """:func:`solve` with the damper pair's kind (complex or real) taken from its fixed-base roots, and
    retried the other way when the coupled pair turns out otherwise. Returns (count, fail, sweeps)."""
    n = lam.size
    anc = np.empty(n + 2, dtype=np.int64)
    cen = np.empty(n + 2, dtype=np.complex128)
    dl = np.empty(n + 2, dtype=np.complex128)
    return eigen_anchored(lam, W, lo, hi, H, D, mf, md, kk, cc, roots, resid, anc, cen, dl)


@_jit
def eigen_anchored(lam, W, lo, hi, H, D, mf, md, kk, cc, roots, resid, anc, cen, dl):
    """:func:`eigen` with the caller's work arrays: on success root i is cen[i] + dl[i], anchored on pole
    anc[i] (cen[i] = lam[anc[i]], dl[i] its offset, kept to full precision) or unanchored (anc[i] = -1: the
    root is roots[i]): what :func:`root_derivatives` needs."""
    work = np.empty((2, max(W.shape[0], 2)), dtype=np.complex128)
    b = cc / md
    disc = b * b - 4.0 * kk / md
    if disc < 0.0:
        mode = 1
        c0 = complex(-0.5 * b, 0.5 * np.sqrt(-disc))
    else:
        mode = 2
        c0 = 0j
    hyb = None  # the modal path: solve's hybrid branches are pruned when numba compiles it
    outs = None
    hf = np.int64(0)
    count, fail, sweeps, est = solve(lam, W, lo, hi, H, D, mf, md, kk, cc, mode, c0, anc, cen, dl, roots, resid,
                                     work, hyb, outs, hf)
    if fail == NOT_CONVERGED:
        if mode == 1:
            mode = 2
        else:
            mode = 1
            c0 = est if est.imag > 0.0 else complex(-0.5 * b, 0.5 * np.sqrt(kk / md))
        count, fail, s2, est = solve(lam, W, lo, hi, H, D, mf, md, kk, cc, mode, c0, anc, cen, dl, roots, resid,
                                     work, hyb, outs, hf)
        sweeps += s2
    return count, fail, sweeps


@_jit
def eigen_hybrid(lam, W, lo, hi, H, D, hyb, outs, hf, mf, md, kk, cc, roots, resid):
    """The roots of building + damper near the bare building's low modes ``lam`` and the damper's root
    (complex damper pair only), with their residues: :func:`solve` in its hybrid form. Returns (count,
    fail, sweeps); fail IDENTITY when the damper alone is overdamped (not handled here)."""
    n = lam.size
    anc = np.empty(n + 2, dtype=np.int64)
    cen = np.empty(n + 2, dtype=np.complex128)
    dl = np.empty(n + 2, dtype=np.complex128)
    return eigen_hybrid_anchored(lam, W, lo, hi, H, D, hyb, outs, hf, mf, md, kk, cc, roots, resid, anc, cen, dl)


@_jit
def eigen_hybrid_anchored(lam, W, lo, hi, H, D, hyb, outs, hf, mf, md, kk, cc, roots, resid, anc, cen, dl):
    """:func:`eigen_hybrid` with the caller's work arrays (as :func:`eigen_anchored`: what
    :func:`root_derivatives_h` needs)."""
    b = cc / md
    disc = b * b - 4.0 * kk / md
    if disc >= 0.0:
        return 0, IDENTITY, 0
    work = np.empty((2, max(W.shape[0], 2)), dtype=np.complex128)
    c0 = complex(-0.5 * b, 0.5 * np.sqrt(-disc))
    count, fail, sweeps, _ = solve(lam, W, lo, hi, H, D, mf, md, kk, cc, np.int64(1), c0, anc, cen, dl, roots,
                                   resid, work, hyb, outs, np.int64(hf))
    return count, fail, sweeps


# ---- derivatives of the eigen-solution with respect to the damper (the exact gradient) -------------------


@_jit
def exact_rows_d2(mu, hyb, outs, hf, rows, v0, v1, v2, scr):
    """The weight rows ``rows``' sums over all 2n bare poles at mu and their first two mu-derivatives, from
    the bare resolvent (the hybrid gradient; as :func:`exact_rows`): with v = T^-1 e_f, a = T^-1 T' v and
    e = T^-1 (T' a - M v) (three tridiagonal solves, :func:`_pencil.solve_springs`), row r with vector b_r
    (e_f, the masses, e_out) is b_r.v, its derivative -b_r.a and its second derivative 2 b_r.e. scr (5, n)."""
    m = hyb[0]
    k = hyb[1]
    c = hyb[2]
    n = m.size
    sp = scr[0]
    v = scr[1]
    a = scr[2]
    e = scr[3]
    w = scr[4]
    for i in range(n):
        w[i] = 0j
    w[hf] = 1.0 + 0j
    pen.solve_springs(mu, m, k, c, w, sp, v)
    pen.damping_times(v, c, w)
    for i in range(n):
        w[i] += 2.0 * mu * m[i] * v[i]
    pen.solve_springs(mu, m, k, c, w, sp, a)
    pen.damping_times(a, c, w)
    for i in range(n):
        w[i] += 2.0 * mu * m[i] * a[i] - m[i] * v[i]
    pen.solve_springs(mu, m, k, c, w, sp, e)
    for q in range(rows.size):
        r = rows[q]
        if r == 1:
            s0 = 0j
            s1 = 0j
            s2 = 0j
            for i in range(n):
                s0 += m[i] * v[i]
                s1 += m[i] * a[i]
                s2 += m[i] * e[i]
        else:
            i = hf if r == 0 else outs[r - 2]
            s0 = v[i]
            s1 = a[i]
            s2 = e[i]
        v0[q] = s0
        v1[q] = -s1
        v2[q] = 2.0 * s2


@_jit
def _sums_d2_h(j, delta, mu, lam, W, lo, hi, H, D, rows, v0, v1, v2, hyb, outs, hf, scr):
    """:func:`_sums_d2`; for the hybrid (``hyb`` not empty) where the far series does not hold or for an
    unanchored root (j < 0), the sums from the resolvent (:func:`exact_rows_d2`) less the anchor's terms."""
    if hyb is None:
        _sums_d2(j, delta, mu, lam, W, lo, hi, H, D, rows, v0, v1, v2)
        return
    if j >= 0 and np.sqrt(_abs2(delta)) <= RHO_MAX * D[j]:
        _sums_d2(j, delta, mu, lam, W, lo, hi, H, D, rows, v0, v1, v2)
        return
    exact_rows_d2(mu, hyb, outs, hf, rows, v0, v1, v2, scr)
    if j >= 0:
        t = _inv(delta)
        t2 = t * t
        for q in range(rows.size):
            c = W[rows[q], j]
            v0[q] -= c * t
            v1[q] += c * t2
            v2[q] -= 2.0 * c * t2 * t


@_jit
def _sums_d2(j, delta, mu, lam, W, lo, hi, H, D, rows, v0, v1, v2):
    """For the weight rows ``rows``: the sums over all 2n poles except the anchor pole j (j < 0: over all of
    them) of W_r,i / (mu - l_i) into v0[k], their first mu-derivative into v1[k] and second into v2[k]
    (k indexing ``rows``); as :func:`_rest_sums`, near poles directly and the far ones by their Taylor series
    where |delta| <= RHO_MAX D[j] (two terms more than the value needs: the derivatives' tails are longer)."""
    n = lam.size
    nr = rows.size
    for k in range(nr):
        v0[k] = 0j
        v1[k] = 0j
        v2[k] = 0j
    if j < 0:
        for s in range(2):
            for i in range(n):
                li = lam[i] if s == 0 else lam[i].conjugate()
                t = _inv(mu - li)
                t2 = t * t
                for k in range(nr):
                    c = W[rows[k], i] if s == 0 else W[rows[k], i].conjugate()
                    v0[k] += c * t
                    v1[k] -= c * t2
                    v2[k] += 2.0 * c * t2 * t
        return
    for i in range(lo[j], hi[j] + 1):
        if i == j:
            continue
        t = _inv((lam[j] - lam[i]) + delta)
        t2 = t * t
        for k in range(nr):
            c = W[rows[k], i]
            v0[k] += c * t
            v1[k] -= c * t2
            v2[k] += 2.0 * c * t2 * t
    ad = np.sqrt(_abs2(delta))
    if ad <= RHO_MAX * D[j]:
        x = -delta
        P = min(_taylor_terms(ad / D[j] if ad > 0.0 else 0.0) + 2, NTAY)
        for k in range(nr):
            r = rows[k]
            # S(x) = sum_p H_p x^p, x = -delta: dS/dmu = -S'(x), d2S/dmu2 = S''(x)
            acc = H[j, r, P - 1]
            d1 = (P - 1) * H[j, r, P - 1]
            d2 = (P - 1) * (P - 2) * H[j, r, P - 1]
            for p in range(P - 2, -1, -1):
                acc = acc * x + H[j, r, p]
                if p >= 1:
                    d1 = d1 * x + p * H[j, r, p]
                if p >= 2:
                    d2 = d2 * x + p * (p - 1) * H[j, r, p]
            v0[k] += acc
            v1[k] -= d1
            v2[k] += d2
    else:
        for s in range(2):
            for i in range(n):
                if s == 0 and lo[j] <= i <= hi[j]:
                    continue
                if s == 0:
                    t = _inv((lam[j] - lam[i]) + delta)
                else:
                    t = _inv(mu - lam[i].conjugate())
                t2 = t * t
                for k in range(nr):
                    c = W[rows[k], i] if s == 0 else W[rows[k], i].conjugate()
                    v0[k] += c * t
                    v1[k] -= c * t2
                    v2[k] += 2.0 * c * t2 * t


@_jit
def root_derivatives(lam, W, lo, hi, H, D, md, kk, cc, roots, anc, dl, count, dlam, dres):
    """:func:`root_derivatives_h` of the modal path (no hybrid data)."""
    root_derivatives_h(lam, W, lo, hi, H, D, md, kk, cc, roots, anc, dl, count, dlam, dres, None, None, np.int64(0))


@_jit
def root_derivatives_h(lam, W, lo, hi, H, D, md, kk, cc, roots, anc, dl, count, dlam, dres, hyb, outs, hf):
    """Derivatives of the representative roots and their residues with respect to (md, kk, cc) (SI).

    Implicit differentiation of the secular equation F(l; θ) = 0: dl/dθ = -F_θ / F'(l). The residue of
    output row r is R = h_r(l) (h_p(l) - 1/l^2) / F'(l; θ) (as :func:`solve`); its total derivative is
    dR/dθ = R_l dl/dθ + R_θ, which needs h_r', h_p' and F'' (the same near/far sums as the solver, with
    their first and second derivatives: :func:`_sums_d2`). For a root anchored on pole j with offset
    delta, every factor is written with the anchor's term multiplied through by delta (A_r = delta h_r,
    delta^2 F'), as the solver writes the residues: no 1/delta terms that cancel when the damper barely
    moves the pole.

    Parameters
    ----------
    lam, W, lo, hi, H, D : the bare building's data; W rows 0 (w), 1 (q), 2.. outputs.
    md, kk, cc : the damper (SI).
    roots, anc, dl, count : :func:`eigen_anchored`'s solution.
    dlam (count, 3) complex, output: dl_i / d(md, kk, cc).
    dres (nw - 2, count, 3) complex, output: dR_r,i / d(md, kk, cc) for every output row r.
    hyb, outs, hf : None, None on the modal path; the hybrid's data (:func:`eigen_hybrid`) otherwise,
        whose far sums beyond the series come from the resolvent (:func:`_sums_d2_h`).
    """
    nw = W.shape[0]
    rows = np.arange(nw)
    v0 = np.empty(nw, dtype=np.complex128)
    v1 = np.empty(nw, dtype=np.complex128)
    v2 = np.empty(nw, dtype=np.complex128)
    Ft = np.empty(3, dtype=np.complex128)
    Fpt = np.empty(3, dtype=np.complex128)
    if hyb is None:
        scr = np.empty((5, 0), dtype=np.complex128)
    else:
        scr = np.empty((5, hyb.shape[1]), dtype=np.complex128)
    for i in range(count):
        j = anc[i]
        mu = roots[i]
        delta = dl[i] if j >= 0 else 0j
        if j >= 0:
            mu = lam[j] + delta
        _sums_d2_h(j, delta, mu, lam, W, lo, hi, H, D, rows, v0, v1, v2, hyb, outs, hf, scr)
        k = cc * mu + kk
        ik = _inv(k)
        il = _inv(mu)
        imd = 1.0 / md
        # damper terms D(l) = 1/k + 1/(md l^2) and their l-derivatives
        Dp = -cc * ik * ik - 2.0 * imd * il * il * il
        Dpp = 2.0 * cc * cc * ik * ik * ik + 6.0 * imd * il * il * il * il
        # F_θ and F'_θ, θ = (md, kk, cc)
        Ft[0] = -imd * imd * il * il
        Ft[1] = -ik * ik
        Ft[2] = -mu * ik * ik
        Fpt[0] = 2.0 * imd * imd * il * il * il
        Fpt[1] = 2.0 * cc * ik * ik * ik
        Fpt[2] = -ik * ik + 2.0 * cc * mu * ik * ik * ik
        if j >= 0:
            s2 = delta * delta
            Bf = -W[0, j] + s2 * (v1[0] + Dp)
            Bfl = 2.0 * delta * (v1[0] + Dp) + s2 * (v2[0] + Dpp)
            Ap = W[1, j] + delta * (v0[1] - il * il)
            Apl = v0[1] + delta * v1[1] - il * il + 2.0 * delta * il * il * il
        else:
            s2 = 1.0 + 0j
            Bf = v1[0] + Dp
            Bfl = v2[0] + Dpp
            Ap = v0[1] - il * il
            Apl = v1[1] + 2.0 * il * il * il
        iB = _inv(Bf)
        for t in range(3):
            dlam[i, t] = -s2 * Ft[t] * iB
        for r in range(2, nw):
            if j >= 0:
                Ar = W[r, j] + delta * v0[r]
                Arl = v0[r] + delta * v1[r]
            else:
                Ar = v0[r]
                Arl = v1[r]
            R = Ar * Ap * iB
            Rl = (Arl * Ap + Ar * Apl) * iB - R * Bfl * iB
            for t in range(3):
                dres[r - 2, i, t] = Rl * dlam[i, t] - R * s2 * Fpt[t] * iB
