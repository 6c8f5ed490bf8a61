"""Compiled (numba) eigen-solver of the fast path with K dampers: the rank-K secular equation on the bare
building's damped modes. See :mod:`tmd_bayes.physics.fast_multi` for where it is used, and
:mod:`tmd_bayes.physics._secular` for the one-damper solver this generalises (its far-field Taylor data,
:func:`_secular.far_field`, and its constants are reused).

Bare building: upper poles l_i (n), eigenvectors phi_i normalised by a_i = phi_i^T T_b'(l_i) phi_i, so that
T_b(mu)^-1 = sum over all 2n poles of phi_i phi_i^T / (a_i (mu - l_i)). With s_i = sqrt(a_i) write
U[a, i] = phi_i[f_a] / s_i (damper a's floor f_a), P[i] = phi_i[top] / s_i, Q[i] = phi_i^T M r / s_i.

Damper a (mass md_a, link k_a(mu) = cc_a mu + kk_a to floor f_a) seen from its floor is the dynamic stiffness
1 / s_a(mu), s_a = 1/k_a(mu) + 1/(md_a mu^2). Eliminating the K dampers, the damped eigenvalues of building +
dampers are the 2(n + K) roots of det E(mu), the K x K secular matrix

    E(mu) = diag(s_a(mu)) + G(mu),     G_ab(mu) = sum_i U[a, i] U[b, i] / (mu - l_i),

(det T(mu) = det T_b(mu) prod_a k_a(mu) md_a mu^2 det E(mu)). For a root mu and a null vector y of E, the
floors' displacement is x = -T_b(mu)^-1 F y (F = the damper floors' columns), damper a's is y_a / (md_a mu^2),
v^T T'(mu) v = -y^T E'(mu) y, and v^T M r = -sum_a y_a (q_a(mu) - 1/mu^2), q_a = sum_i Q_i U[a, i] / (mu - l_i):
the residue of the top floor's displacement is

    R = x_top (sum_a y_a (q_a - 1/mu^2)) / (-y^T E' y),    x_top = -sum_a h_a(mu) y_a,
    h_a = sum_i P_i U[a, i] / (mu - l_i).

(For K = 1 this is :mod:`_secular`'s R = h_r (h_p - 1/mu^2) / F'.)

A root anchored at pole l_j, mu = l_j + d, is a root of the bordered determinant

    p(d) = -det B(d),   B = [[E_r(mu), u], [u^T, -d]],   u = U[:, j],

E_r the secular matrix without pole j's term (G = u u^T / d + G_r): p is analytic at d = 0 and the null vector
(y, t) of B gives y and t = u^T y / d without a division by d (x_top = -(P_j t + sum_a h_r,a y_a), and the same
for q; y^T E' y = -t^2 + y^T E_r' y). The log-derivative p'/p = tr(B^-1 B') comes from one Gaussian
elimination of B carried in dual numbers (:func:`logdet_derivative`: the pivots' derivatives along, no solves).

Roots are found by the local Ehrlich-Aberth iteration of :mod:`_secular` (near poles divided out, nearby roots
deflated), the pole-anchored ones started from the first-order shift d = -u^T E_r(l_j)^-1 u (or, where the start
series converges, there and done: :func:`series_start`, for all poles at once :func:`series_starts`) and the
damper ones from the roots of a small model of the dampers nearest a pole coupled to that mode alone
(:func:`cluster_starts`; else each damper's fixed-base root). The trace and determinant identities

    sum(roots) - sum(poles) = -sum_a (cc_a/md_a + cc_a/m_f(a)),   prod(roots) / prod(poles) = prod_a kk_a/md_a

are checked. A root leaves the iteration at a relative correction of CONV_TOL (1e-7; the error left is about its
square or cube) and is verified where its residue is computed: the Newton correction of the Rayleigh quotient of
its null vector must be below VERIFY_TOL (1e-13) of |mu|, else it is applied and the residue computed again (the
roots that started converged from their series: that step for all of them at once, :func:`series_residues`).
The sums over the poles are :func:`_secular.rest_sums` (shared with the one-damper solver). A damper that is
overdamped on its own (a real root pair) is not handled here (the caller falls back to the dense RK4 map).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from tmd_bayes.physics import _kernels as kern
from tmd_bayes.physics import _secular as sec

_jit = sec._jit
_abs2 = sec._abs2
_inv = sec._inv

OK = 0
NOT_CONVERGED = 1
OVERDAMPED_DAMPER = 2
IDENTITY = 5
NONFINITE = 6

MAXIT = sec.MAXIT
#: relative Aberth correction below which a root leaves the iteration (the error left is about its square or
#: cube); each root is then verified where its residue is computed (VERIFY_TOL, see :func:`solve`)
CONV_TOL = 1e-7
VERIFY_TOL = 1e-13
VERIFY_TRIES = 2
#: smallest LU pivot of E_r, relative to its largest entry, for the Schur-complement null vector of a root
#: anchored at a pole (else inverse iteration on the bordered matrix, :func:`null_vector`)
SCHUR_PIVOT = 1e-6
STEP_MAX = 0.1  # largest Aberth step, relative to |mu|


#: the direct sums: their reductions over the poles may be reassociated (rounding-level differences only), so
#: that they vectorise
_jitr = njit(cache=True, nogil=True, error_model="numpy", fastmath={"reassoc", "contract"})
#: the Taylor-branch sums: contracted multiply-adds only
_jitf = njit(cache=True, nogil=True, error_model="numpy", fastmath={"contract"})


@_jitr
def direct_sums(j, delta, mu, lam, Vr, Vi, lo, hi, nrows, nder, val, der, tb):
    """:func:`_secular.rest_sums` with every far pole summed directly (its branch for |delta| beyond the Taylor
    radius, and every θ of a low building): all upper poles but j, all conjugate poles with the conjugate
    weights, each row one reduction over the poles (weights Vr + i Vi (nw, n); the poles' terms first into tb
    (8, >= n)), so that it vectorises. Returns the near poles' sum of 1 / (mu - l_i) (window lo[j]..hi[j])."""
    n = lam.size
    l0 = lo[j]
    l1 = hi[j]
    # the poles' reciprocals in real arithmetic, without branches (it vectorises); _inv's care with extreme
    # magnitudes only where some |z|^2 leaves [1e-290, 1e290] (never for a building's poles)
    ljr = lam[j].real + delta.real
    lji = lam[j].imag + delta.imag
    qmin = np.inf
    qmax = 0.0
    for i in range(n):
        ar = (lam[j].real - lam[i].real) + delta.real
        ai = (lam[j].imag - lam[i].imag) + delta.imag
        q = ar * ar + ai * ai
        q = q if i != j else 1.0
        r = 1.0 / q
        tr = ar * r
        ti = -ai * r
        tb[0, i] = tr
        tb[1, i] = ti
        tb[2, i] = ti * ti - tr * tr  # -t^2
        tb[3, i] = -2.0 * tr * ti
        br = ljr - lam[i].real
        bi = lji + lam[i].imag
        q2 = br * br + bi * bi
        r2 = 1.0 / q2
        ur = br * r2
        ui = -bi * r2
        tb[4, i] = ur
        tb[5, i] = ui
        tb[6, i] = ui * ui - ur * ur
        tb[7, i] = -2.0 * ur * ui
        qmin = min(qmin, min(q, q2))
        qmax = max(qmax, max(q, q2))
    tb[0, j] = 0.0
    tb[1, j] = 0.0
    tb[2, j] = 0.0
    tb[3, j] = 0.0
    if not (qmin > 1e-290 and qmax < 1e290):
        for i in range(n):
            if i != j:
                t = _inv((lam[j] - lam[i]) + delta)
                tb[0, i] = t.real
                tb[1, i] = t.imag
                tb[2, i] = t.imag * t.imag - t.real * t.real
                tb[3, i] = -2.0 * t.real * t.imag
            t = _inv(mu - lam[i].conjugate())
            tb[4, i] = t.real
            tb[5, i] = t.imag
            tb[6, i] = t.imag * t.imag - t.real * t.real
            tb[7, i] = -2.0 * t.real * t.imag
    sn = 0j
    for i in range(l0, l1 + 1):
        if i != j:
            sn += complex(tb[0, i], tb[1, i])
    for r in range(nrows):
        vr = 0.0
        vi = 0.0
        for i in range(n):
            a = Vr[r, i]
            b = Vi[r, i]
            vr += a * tb[0, i] - b * tb[1, i] + a * tb[4, i] + b * tb[5, i]
            vi += a * tb[1, i] + b * tb[0, i] + a * tb[5, i] - b * tb[4, i]
        val[r] = complex(vr, vi)
    for r in range(nder):
        dr = 0.0
        di = 0.0
        for i in range(n):
            a = Vr[r, i]
            b = Vi[r, i]
            dr += a * tb[2, i] - b * tb[3, i] + a * tb[6, i] + b * tb[7, i]
            di += a * tb[3, i] + b * tb[2, i] + a * tb[7, i] - b * tb[6, i]
        der[r] = complex(dr, di)
    return sn


@_jitr
def taylor_sums(j, delta, lam, Wt, lo, hi, H, D, nrows, nder, val, der, xp):
    """:func:`_secular.rest_sums` where |delta| is within the Taylor radius (the caller checks): the near poles
    directly, the far ones by their series (the same window and terms), with the weights' rows last (Wt (n, nw),
    each pole's update of all rows one contiguous loop). The series of a row is summed as a dot product of its
    coefficients with the powers of x = -delta (H (2, n, nw, NTAY): their real and imaginary parts; the powers
    x^p and p x^(p-1) first into xp (4, >= NTAY)), one reduction per row that vectorises, not a Horner chain.
    Returns the near poles' sum of 1 / (mu - l_i)."""
    for r in range(nrows):
        val[r] = 0j
    for r in range(nder):
        der[r] = 0j
    sn = 0j
    for i in range(lo[j], hi[j] + 1):
        if i == j:
            continue
        t = _inv((lam[j] - lam[i]) + delta)
        sn += t
        t2 = t * t
        for r in range(nder):
            w = Wt[i, r]
            val[r] += w * t
            der[r] -= w * t2
        for r in range(nder, nrows):
            val[r] += Wt[i, r] * t
    ad = np.sqrt(_abs2(delta))
    x = -delta
    # one term more than the value needs, for the derivative (its tail starts at P rho^(P-1))
    P = min(sec._taylor_terms(ad / D[j] if ad > 0.0 else 0.0) + 1, sec.NTAY)
    pr = 1.0
    pim = 0.0
    for p in range(P):
        xp[0, p] = pr
        xp[1, p] = pim
        q = pr * x.real - pim * x.imag
        pim = pr * x.imag + pim * x.real
        pr = q
    xp[2, 0] = 0.0
    xp[3, 0] = 0.0
    for p in range(1, P):
        xp[2, p] = p * xp[0, p - 1]
        xp[3, p] = p * xp[1, p - 1]
    for r in range(nrows):
        sr = 0.0
        si = 0.0
        for p in range(P):
            a = H[0, j, r, p]
            b = H[1, j, r, p]
            sr += a * xp[0, p] - b * xp[1, p]
            si += a * xp[1, p] + b * xp[0, p]
        val[r] += complex(sr, si)
    for r in range(nder):
        sr = 0.0
        si = 0.0
        for p in range(1, P):
            a = H[0, j, r, p]
            b = H[1, j, r, p]
            sr += a * xp[2, p] - b * xp[3, p]
            si += a * xp[3, p] + b * xp[2, p]
        der[r] -= complex(sr, si)
    return sn


@_jit
def rest_sums(j, delta, mu, lam, Wt, Vr, Vi, lo, hi, H, D, nrows, nder, val, der, tb, direct):
    """:func:`_secular.rest_sums` (the sums over all 2n poles but the anchor pole j at mu = l_j + delta, near
    poles directly and far ones by their Taylor series where |delta| is within its radius): :func:`taylor_sums`,
    else (and always with ``direct``, a low building) every pole directly, :func:`direct_sums`."""
    if not direct and np.sqrt(_abs2(delta)) <= sec.RHO_MAX * D[j]:
        return taylor_sums(j, delta, lam, Wt, lo, hi, H, D, nrows, nder, val, der, tb)
    return direct_sums(j, delta, mu, lam, Vr, Vi, lo, hi, nrows, nder, val, der, tb)


@_jit
def pole_sums(jd, mu, lam, Wt, Vr, Vi, lo, hi, H, D, nrows, nder, val, der, tb, direct):
    """Sums over all 2n poles at mu (a damper root) written around its nearest pole jd: :func:`rest_sums` at
    delta = mu - l_jd plus pole jd's own term (so the far poles come from the Taylor series, not O(n))."""
    delta = mu - lam[jd]
    rest_sums(jd, delta, mu, lam, Wt, Vr, Vi, lo, hi, H, D, nrows, nder, val, der, tb, direct)
    t = _inv(delta)
    t2 = t * t
    for r in range(nrows):
        val[r] += Wt[jd, r] * t
    for r in range(nder):
        der[r] -= Wt[jd, r] * t2


@_jit
def lu(A, m, piv, dinv):
    """In-place LU with partial pivoting of A[:m, :m], the pivots' inverses into dinv; returns False when a pivot
    is exactly zero."""
    ok = True
    for k in range(m):
        p, best = _pivot(A, k, m)
        piv[k] = p
        if p != k:
            for c in range(m):
                tmp = A[k, c]
                A[k, c] = A[p, c]
                A[p, c] = tmp
        if best == 0.0:
            ok = False
            continue
        inv = _inv(A[k, k])
        dinv[k] = inv
        for i in range(k + 1, m):
            A[i, k] *= inv
            f = A[i, k]
            for c in range(k + 1, m):
                A[i, c] -= f * A[k, c]
    return ok


@_jit
def lu_solve(A, m, piv, dinv, b):
    """Solve with the factors of :func:`lu`, in place in b[:m]."""
    for k in range(m):
        p = piv[k]
        if p != k:
            tmp = b[k]
            b[k] = b[p]
            b[p] = tmp
    for i in range(m):
        acc = b[i]
        for c in range(i):
            acc -= A[i, c] * b[c]
        b[i] = acc
    for i in range(m - 1, -1, -1):
        acc = b[i]
        for c in range(i + 1, m):
            acc -= A[i, c] * b[c]
        b[i] = acc * dinv[i]


@_jit
def _pivot(A, k, m):
    """Partial pivoting: the row p >= k of the largest |A[p, k]| in A[k:m, k], and that |A[p, k]|^2."""
    p = k
    best = _abs2(A[k, k])
    for i in range(k + 1, m):
        v = _abs2(A[i, k])
        if v > best:
            best = v
            p = i
    return p, best


@_jit
def logdet_derivative(A, Ap, m, piv):
    """d/dmu log det A for A[:m, :m] with derivative Ap[:m, :m] (both overwritten): Gaussian elimination with
    partial pivoting carried in dual numbers (the derivative of every pivot along), the sum of pivot' / pivot.
    (value, ok): ok False when a pivot is exactly zero (A singular: the iterate is on a root)."""
    t = 0j
    for k in range(m):
        p, best = _pivot(A, k, m)
        piv[k] = p
        if best == 0.0:
            return 0j, False
        if p != k:
            for c in range(k, m):
                tmp = A[k, c]
                A[k, c] = A[p, c]
                A[p, c] = tmp
                tmp = Ap[k, c]
                Ap[k, c] = Ap[p, c]
                Ap[p, c] = tmp
        inv = _inv(A[k, k])
        dk = Ap[k, k]
        t += dk * inv
        for i in range(k + 1, m):
            l = A[i, k] * inv
            lp = (Ap[i, k] - l * dk) * inv
            for c in range(k + 1, m):
                akc = A[k, c]
                A[i, c] -= l * akc
                Ap[i, c] -= lp * akc + l * Ap[k, c]
    return t, True


@_jit
def null_vector(A, m, piv, z, dinv):
    """A null vector of the (numerically) singular A[:m, :m] (overwritten) by two steps of inverse iteration,
    into z[:m], scaled to max |z| = 1; returns False when it is not finite. ``dinv`` (>= m) is scratch."""
    scale = 0.0
    for i in range(m):
        for c in range(m):
            scale = max(scale, _abs2(A[i, c]))
    tiny = 1e-300 + 1e-30 * np.sqrt(scale)
    lu(A, m, piv, dinv)
    for k in range(m):
        if _abs2(A[k, k]) < tiny * tiny:
            A[k, k] = complex(tiny, 0.0)
        dinv[k] = _inv(A[k, k])
    for i in range(m):
        z[i] = complex(1.0 + 0.1 * i, 0.05 * i)
    for _ in range(2):
        lu_solve(A, m, piv, dinv, z)
        zm = 0.0
        for i in range(m):
            zm = max(zm, _abs2(z[i]))
        if not (zm > 0.0 and np.isfinite(zm)):
            return False
        s = 1.0 / np.sqrt(zm)
        for i in range(m):
            z[i] *= s
    return True


@_jit
def _matrices(K, gi, val, der, mu, md, kk, cc, A, Ap):
    """A[:K, :K] = E_r (or E) from the G rows in val and the dampers' s_a; Ap its mu-derivative. Returns
    sum_a (cc_a / k_a(mu) + 2 / mu), the log-derivative of prod_a k_a(mu) md_a mu^2 (see :func:`_evaluate`)."""
    imu = _inv(mu)
    fac = 0j
    for a in range(K):
        for b in range(K):
            r = gi[a, b]
            A[a, b] = val[r]
            Ap[a, b] = der[r]
        # s_a = 1/k_a + 1/(md_a mu^2) and its derivative, as _secular._damper_terms, with 1/k_a kept for fac
        ik = _inv(cc[a] * mu + kk[a])
        im2 = imu * imu / md[a]
        A[a, a] += ik + im2
        Ap[a, a] += -cc[a] * ik * ik - 2.0 * im2 * imu
        fac += cc[a] * ik + 2.0 * imu
    return fac


@_jit
def _evaluate(i, anc, cen, dl, lam, Wt, Vr, Vi, lo, hi, H, D, U, gi, md, kk, cc, dlo, dhi, jan, ng, val, der, tb,
              direct, A, Ap, piv):
    """Log-derivative of root i's local function f = det E prod_(window poles) (mu - l_q) prod_a k_a(mu) md_a mu^2
    (for an anchored root p(d) instead of det E (mu - l_j)): (value, ok). Its zeros near the window are the
    roots anchored at the window's poles and the K damper roots with their conjugates, which is what
    :func:`solve` deflates (a balanced local Aberth: f over those zeros tends to a constant at infinity)."""
    K = md.size
    d = dl[i]
    mu = cen[i] + d
    j = anc[i]
    # fac: the log-derivative of the factor prod_a k_a(mu) md_a mu^2 of det T / (det T_b det E) (its zeros
    # cancel det E's poles), from _matrices
    if j >= 0:
        sn = rest_sums(j, d, mu, lam, Wt, Vr, Vi, lo, hi, H, D, ng, ng, val, der, tb, direct)
        fac = _matrices(K, gi, val, der, mu, md, kk, cc, A, Ap)
        for a in range(K):
            A[a, K] = U[a, j]
            A[K, a] = U[a, j]
            Ap[a, K] = 0j
            Ap[K, a] = 0j
        A[K, K] = -d
        Ap[K, K] = -1.0 + 0j
        t, ok = logdet_derivative(A, Ap, K + 1, piv)
        return t + sn + fac, ok
    pole_sums(jan[i], mu, lam, Wt, Vr, Vi, lo, hi, H, D, ng, ng, val, der, tb, direct)
    fac = _matrices(K, gi, val, der, mu, md, kk, cc, A, Ap)
    t, ok = logdet_derivative(A, Ap, K, piv)
    for q in range(dlo[i], dhi[i] + 1):
        t += _inv(mu - lam[q])
    return t + fac, ok


#: a pole-anchored root whose start series (:func:`series_start`) leaves an estimated error below this (relative to
#: |l_j|) starts converged: it skips the Aberth iteration and goes straight to the residues, whose verification
#: (VERIFY_TOL) checks it like every root
SERIES_TOL = 1e-15
#: the series' terms must fall at least this fast (|a2 d^2| <= SERIES_RATIO |d|) for its error estimate to be
#: trusted
SERIES_RATIO = 0.05


@_jit
def _symv(C, sd, k, j, gi, K, x, out):
    """out[:K] = C_k x for the start series' coefficient C_k[a, b] = C[k, j, a, b] + sd[k, a] (a = b)."""
    for a in range(K):
        acc = sd[k, a] * x[a]
        for b in range(K):
            acc += C[k, j, a, b] * x[b]
        out[a] = acc


@_jit
def series_start(j, lam, U, C, gi, md, kk, cc, A, piv, dinv, w0, v1, t1, t2, sd):
    """The start of the root anchored at pole j from the Taylor series of f(d) = d + u^T E_r(l_j + d)^-1 u
    (u = U[:, j]; its zeros are the roots anchored at l_j, module doc) to d^3:

        E_r(l_j + d) = C0 + d C1 + d^2 C2 + d^3 C3 + ...,   f(d) = a0 + (1 + a1) d + a2 d^2 + a3 d^3 + ...,

    with w0 = C0^-1 u, v1 = C0^-1 C1 w0: a0 = u^T w0, a1 = -w0^T C1 w0, a2 = w0^T C1 v1 - w0^T C2 w0,
    a3 = -w0^T C3 w0 + 2 v1^T C2 w0 - v1^T C1 v1 (the C_k are symmetric). The G part of the C_k is the
    building's (``C`` (4, n, ng),
    :func:`tmd_bayes.physics.fast_multi.start_series`), the dampers' s_a part their exact Taylor coefficients at
    l_j. One LU of C0 and two solves, no sums over the poles.

    Returns (d1, d, err): d1 = -a0 the first-order shift (the Aberth start), d the cubic's root by Newton from
    -a0 / (1 + a1), err the size of its last term taken geometric from the first two, |a2 d^2|^2 / |d| (an upper
    estimate of the quadratic's error, which the cubic term then removes; inf when the terms do not fall by
    SERIES_RATIO or C0 is singular). An estimate only: the root is verified, and given its last Newton
    correction, where its residue is computed (:func:`solve`). ``A`` (>= K, >= K), piv, dinv, w0, v1, t1, t2
    (>= K) and sd (4, >= K) are scratch."""
    K = md.size
    mu = lam[j]
    x = -_inv(mu)
    for a in range(K):
        # s_a(l_j + d) = 1/(k0 + cc d) + 1/(md (l_j + d)^2): coefficient k = (1/k0) (-cc/k0)^k + (k+1) x^k / (md l_j^2)
        ik = _inv(cc[a] * mu + kk[a])
        r = -cc[a] * ik
        m2 = x * x / md[a]
        sd[0, a] = ik + m2
        sd[1, a] = ik * r + 2.0 * m2 * x
        sd[2, a] = ik * r * r + 3.0 * m2 * x * x
        sd[3, a] = ik * r * r * r + 4.0 * m2 * x * x * x
    for a in range(K):
        for b in range(K):
            A[a, b] = C[0, j, a, b]
        A[a, a] += sd[0, a]
    if not lu(A, K, piv, dinv):
        return 0j, 0j, np.inf
    for a in range(K):
        w0[a] = U[a, j]
    lu_solve(A, K, piv, dinv, w0)
    _symv(C, sd, 1, j, gi, K, w0, t1)       # C1 w0
    a0 = 0j
    a1 = 0j
    for a in range(K):
        a0 += U[a, j] * w0[a]
        a1 -= w0[a] * t1[a]
        v1[a] = t1[a]
    lu_solve(A, K, piv, dinv, v1)            # v1 = C0^-1 C1 w0
    _symv(C, sd, 2, j, gi, K, w0, t2)       # C2 w0
    a2 = 0j
    a3 = 0j
    for a in range(K):
        a2 += t1[a] * v1[a] - w0[a] * t2[a]
        a3 += 2.0 * v1[a] * t2[a]
    _symv(C, sd, 1, j, gi, K, v1, t1)       # C1 v1
    _symv(C, sd, 3, j, gi, K, w0, t2)       # C3 w0
    for a in range(K):
        a3 -= v1[a] * t1[a] + w0[a] * t2[a]
    d1 = -a0
    b1 = 1.0 + a1
    d = -a0 * _inv(b1)
    for _ in range(2):  # from an error ~ a2 d^2: two Newton steps reach rounding
        d = d - (a0 + d * (b1 + d * (a2 + d * a3))) * _inv(b1 + d * (2.0 * a2 + 3.0 * d * a3))
    e1 = _abs2(d)
    e2 = _abs2(a2 * d * d)
    if not (e1 < np.inf and e2 < np.inf):  # also false for nan
        return d1, d, np.inf
    if e2 > SERIES_RATIO * SERIES_RATIO * e1:
        return d1, d, np.inf
    return d1, d, (e2 / np.sqrt(e1) if e1 > 0.0 else 0.0)


@_jit
def starts_rows(K):
    """Rows (of n) of the real work array of :func:`series_starts` for K dampers: the factored matrix (K^2), the
    dampers' series (4 K) and six vectors (6 K), each real and imaginary part, and 12 per-pole scalars."""
    return 2 * (K * K + 4 * K + 6 * K) + 12


@_jitf
def series_starts(lam, CT, UT, md, kk, cc, Wk, d1, ds, err, bad):
    """:func:`series_start` for every pole j at once, the poles in the innermost loops (real and imaginary parts
    apart, so that they vectorise): the same series, with E_r(l_j) = C0 factored as L D L^T (complex symmetric)
    without pivoting. A pole whose pivot falls below SCHUR_PIVOT of the largest entry of its C0 (or is not
    finite) is marked in ``bad`` and left to :func:`series_start` (partial pivoting). d1, ds, err (n,) as
    :func:`series_start`'s (d1 the first-order shift, ds the cubic's root, err its error estimate).

    CT (2, 4, >= K*K, n) real : the series' coefficients C[k, j, a, b] (:func:`multi_bare`) at [., k, a*K + b, j],
    real and imaginary parts; UT (2, K, n) : U's. Wk (starts_rows(K), >= n) real : scratch."""
    n = lam.size
    K = md.size
    KK = K * K
    # the rows of Wk: A (KK) real then imaginary, sd (4K), the vectors w0, t1, v1, t2, the pivots' inverses
    # and one more (6K), then the scalars
    o_ar = 0
    o_ai = KK
    o_sr = 2 * KK
    o_si = o_sr + 4 * K
    o_vr = o_si + 4 * K
    o_vi = o_vr + 6 * K
    o_s = o_vi + 6 * K
    W0, T1, V1, T2, DV, XX = 0, K, 2 * K, 3 * K, 4 * K, 5 * K
    SC, A0R, A0I, A1R, A1I, A2R, A2I, A3R, A3I, XR, XI = range(11)
    for jj in range(n):
        bad[jj] = False
        Wk[o_s + SC, jj] = 0.0
        # x = -1 / l_j
        lr = lam[jj].real
        li = lam[jj].imag
        q = 1.0 / (lr * lr + li * li)
        Wk[o_s + XR, jj] = -lr * q
        Wk[o_s + XI, jj] = li * q
    # the dampers' s_a series at l_j (series_start)
    for a in range(K):
        c = cc[a]
        k0 = kk[a]
        im = 1.0 / md[a]
        for jj in range(n):
            xr = Wk[o_s + XR, jj]
            xi = Wk[o_s + XI, jj]
            zr = c * lam[jj].real + k0
            zi = c * lam[jj].imag
            q = 1.0 / (zr * zr + zi * zi)
            ikr = zr * q
            iki = -zi * q
            rr = -c * ikr
            ri = -c * iki
            m2r = (xr * xr - xi * xi) * im
            m2i = 2.0 * xr * xi * im
            # powers: ik r^p, m2 x^p
            pr, pi_ = ikr, iki
            mr, mi = m2r, m2i
            for p in range(4):
                Wk[o_sr + p * K + a, jj] = pr + (p + 1) * mr
                Wk[o_si + p * K + a, jj] = pi_ + (p + 1) * mi
                t = pr * rr - pi_ * ri
                pi_ = pr * ri + pi_ * rr
                pr = t
                t = mr * xr - mi * xi
                mi = mr * xi + mi * xr
                mr = t
    # C0 (lower triangle) and its scale
    for a in range(K):
        for b in range(a + 1):
            r = a * K + b
            for jj in range(n):
                vr = CT[0, 0, r, jj]
                vi = CT[1, 0, r, jj]
                if a == b:
                    vr += Wk[o_sr + a, jj]
                    vi += Wk[o_si + a, jj]
                Wk[o_ar + r, jj] = vr
                Wk[o_ai + r, jj] = vi
                Wk[o_s + SC, jj] = max(Wk[o_s + SC, jj], vr * vr + vi * vi)
    # L D L^T without pivoting; L below the diagonal of A, the pivots' inverses into DV
    tol2 = SCHUR_PIVOT * SCHUR_PIVOT
    _ldl_factor(Wk, K, o_ar, o_ai, o_vr + DV, o_vi + DV, o_vr + XX, o_vi + XX, o_s + SC, tol2, bad, n)
    # w0 = C0^-1 u
    for a in range(K):
        for jj in range(n):
            Wk[o_vr + W0 + a, jj] = UT[0, a, jj]
            Wk[o_vi + W0 + a, jj] = UT[1, a, jj]
    _ldl_solve(Wk, K, o_ar, o_ai, o_vr + W0, o_vi + W0, o_vr + DV, o_vi + DV, n)
    # t1, t2, t3 = C1 w0, C2 w0, C3 w0 (C_k with the dampers' diagonal; t3 in the factorisation's scratch XX)
    _series_symv3(CT, Wk, K, o_sr, o_si, o_vr + W0, o_vi + W0, o_vr, o_vi, T1, T2, XX, n)
    for jj in range(n):
        Wk[o_s + A0R, jj] = 0.0
        Wk[o_s + A0I, jj] = 0.0
        Wk[o_s + A1R, jj] = 0.0
        Wk[o_s + A1I, jj] = 0.0
        Wk[o_s + A2R, jj] = 0.0
        Wk[o_s + A2I, jj] = 0.0
        Wk[o_s + A3R, jj] = 0.0
        Wk[o_s + A3I, jj] = 0.0
    for a in range(K):
        for jj in range(n):
            ur = UT[0, a, jj]
            ui = UT[1, a, jj]
            wr = Wk[o_vr + W0 + a, jj]
            wi = Wk[o_vi + W0 + a, jj]
            tr = Wk[o_vr + T1 + a, jj]
            ti = Wk[o_vi + T1 + a, jj]
            Wk[o_s + A0R, jj] += ur * wr - ui * wi
            Wk[o_s + A0I, jj] += ur * wi + ui * wr
            Wk[o_s + A1R, jj] -= wr * tr - wi * ti
            Wk[o_s + A1I, jj] -= wr * ti + wi * tr
            Wk[o_vr + V1 + a, jj] = tr
            Wk[o_vi + V1 + a, jj] = ti
    _ldl_solve(Wk, K, o_ar, o_ai, o_vr + V1, o_vi + V1, o_vr + DV, o_vi + DV, n)   # v1 = C0^-1 C1 w0
    for a in range(K):
        for jj in range(n):
            tr = Wk[o_vr + T1 + a, jj]
            ti = Wk[o_vi + T1 + a, jj]
            vr = Wk[o_vr + V1 + a, jj]
            vi = Wk[o_vi + V1 + a, jj]
            wr = Wk[o_vr + W0 + a, jj]
            wi = Wk[o_vi + W0 + a, jj]
            sr = Wk[o_vr + T2 + a, jj]
            si = Wk[o_vi + T2 + a, jj]
            Wk[o_s + A2R, jj] += (tr * vr - ti * vi) - (wr * sr - wi * si)
            Wk[o_s + A2I, jj] += (tr * vi + ti * vr) - (wr * si + wi * sr)
            Wk[o_s + A3R, jj] += 2.0 * (vr * sr - vi * si)
            Wk[o_s + A3I, jj] += 2.0 * (vr * si + vi * sr)
    _series_symv(CT, Wk, K, 1, o_sr, o_si, o_vr + V1, o_vi + V1, o_vr + T1, o_vi + T1, n)  # C1 v1
    for a in range(K):
        for jj in range(n):
            tr = Wk[o_vr + T1 + a, jj]
            ti = Wk[o_vi + T1 + a, jj]
            vr = Wk[o_vr + V1 + a, jj]
            vi = Wk[o_vi + V1 + a, jj]
            wr = Wk[o_vr + W0 + a, jj]
            wi = Wk[o_vi + W0 + a, jj]
            sr = Wk[o_vr + XX + a, jj]
            si = Wk[o_vi + XX + a, jj]
            Wk[o_s + A3R, jj] -= (vr * tr - vi * ti) + (wr * sr - wi * si)
            Wk[o_s + A3I, jj] -= (vr * ti + vi * tr) + (wr * si + wi * sr)
    r2 = SERIES_RATIO * SERIES_RATIO
    for jj in range(n):
        a0 = complex(Wk[o_s + A0R, jj], Wk[o_s + A0I, jj])
        b1 = 1.0 + complex(Wk[o_s + A1R, jj], Wk[o_s + A1I, jj])
        a2 = complex(Wk[o_s + A2R, jj], Wk[o_s + A2I, jj])
        a3 = complex(Wk[o_s + A3R, jj], Wk[o_s + A3I, jj])
        d1[jj] = -a0
        d = -a0 / b1
        for _ in range(2):  # as series_start
            d = d - (a0 + d * (b1 + d * (a2 + d * a3))) / (b1 + d * (2.0 * a2 + 3.0 * d * a3))
        ds[jj] = d
        e1 = d.real * d.real + d.imag * d.imag
        t = a2 * d * d
        e2 = t.real * t.real + t.imag * t.imag
        ok = e1 < np.inf and e2 < np.inf and e2 <= r2 * e1
        err[jj] = (e2 / np.sqrt(e1) if e1 > 0.0 else 0.0) if ok else np.inf


@_jitf
def _ldl_factor(Wk, K, o_ar, o_ai, o_dr, o_di, o_xr, o_xi, o_sc, tol2, bad, n):
    """L D L^T without pivoting of the K x K complex symmetric matrices of every pole at once (rows o_ar, o_ai
    of Wk: entry (i, c) in row i * K + c, the poles along the columns): L overwrites the lower triangle, the
    pivots' inverses go to rows o_dr, o_di (+ k), rows o_xr, o_xi are scratch; a pole whose pivot is below
    sqrt(tol2) of its scale (row o_sc) or not finite is flagged in bad (:func:`series_starts`,
    :func:`series_residues`)."""
    for k in range(K):
        rk = k * K + k
        for jj in range(n):
            dr = Wk[o_ar + rk, jj]
            di = Wk[o_ai + rk, jj]
            q = dr * dr + di * di
            bad[jj] = bad[jj] or not (q >= tol2 * Wk[o_sc, jj] and q < np.inf)
            q = 1.0 / q if q > 0.0 else 0.0
            Wk[o_dr + k, jj] = dr * q
            Wk[o_di + k, jj] = -di * q
        for i in range(K - 1, k, -1):
            rik = i * K + k
            for jj in range(n):
                ar = Wk[o_ar + rik, jj]
                ai = Wk[o_ai + rik, jj]
                pr = Wk[o_dr + k, jj]
                pi_ = Wk[o_di + k, jj]
                Wk[o_xr, jj] = ar * pr - ai * pi_  # l = A[i, k] / d_k
                Wk[o_xi, jj] = ar * pi_ + ai * pr
            for c in range(k + 1, i + 1):
                ric = i * K + c
                rck = c * K + k
                for jj in range(n):
                    lr = Wk[o_xr, jj]
                    li = Wk[o_xi, jj]
                    br = Wk[o_ar + rck, jj]
                    bi = Wk[o_ai + rck, jj]
                    Wk[o_ar + ric, jj] -= lr * br - li * bi
                    Wk[o_ai + ric, jj] -= lr * bi + li * br
            for jj in range(n):
                Wk[o_ar + rik, jj] = Wk[o_xr, jj]
                Wk[o_ai + rik, jj] = Wk[o_xi, jj]


@_jitf
def _ldl_solve(Wk, K, o_ar, o_ai, o_br, o_bi, o_dr, o_di, n):
    """Solve with :func:`series_starts`' L D L^T factors (rows o_ar, o_ai of Wk), in place in rows o_br, o_bi."""
    for i in range(K):  # L y = b
        for c in range(i):
            r = i * K + c
            for jj in range(n):
                lr = Wk[o_ar + r, jj]
                li = Wk[o_ai + r, jj]
                yr = Wk[o_br + c, jj]
                yi = Wk[o_bi + c, jj]
                Wk[o_br + i, jj] -= lr * yr - li * yi
                Wk[o_bi + i, jj] -= lr * yi + li * yr
    for i in range(K):  # D^-1
        for jj in range(n):
            yr = Wk[o_br + i, jj]
            yi = Wk[o_bi + i, jj]
            pr = Wk[o_dr + i, jj]
            pi_ = Wk[o_di + i, jj]
            Wk[o_br + i, jj] = yr * pr - yi * pi_
            Wk[o_bi + i, jj] = yr * pi_ + yi * pr
    for i in range(K - 1, -1, -1):  # L^T w = y
        for c in range(i + 1, K):
            r = c * K + i
            for jj in range(n):
                lr = Wk[o_ar + r, jj]
                li = Wk[o_ai + r, jj]
                yr = Wk[o_br + c, jj]
                yi = Wk[o_bi + c, jj]
                Wk[o_br + i, jj] -= lr * yr - li * yi
                Wk[o_bi + i, jj] -= lr * yi + li * yr


@_jitf
def _series_symv3(CT, Wk, K, o_sr, o_si, o_xr, o_xi, o_vr, o_vi, y1, y2, y3, n):
    """:func:`_series_symv` for C1, C2 and C3 at once (one pass over x): into the vectors y1, y2, y3 (rows
    o_vr + y, o_vi + y)."""
    for a in range(K):
        for jj in range(n):
            xr = Wk[o_xr + a, jj]
            xi = Wk[o_xi + a, jj]
            sr = Wk[o_sr + K + a, jj]
            si = Wk[o_si + K + a, jj]
            Wk[o_vr + y1 + a, jj] = sr * xr - si * xi
            Wk[o_vi + y1 + a, jj] = sr * xi + si * xr
            sr = Wk[o_sr + 2 * K + a, jj]
            si = Wk[o_si + 2 * K + a, jj]
            Wk[o_vr + y2 + a, jj] = sr * xr - si * xi
            Wk[o_vi + y2 + a, jj] = sr * xi + si * xr
            sr = Wk[o_sr + 3 * K + a, jj]
            si = Wk[o_si + 3 * K + a, jj]
            Wk[o_vr + y3 + a, jj] = sr * xr - si * xi
            Wk[o_vi + y3 + a, jj] = sr * xi + si * xr
        for b in range(K):
            r = a * K + b
            for jj in range(n):
                xr = Wk[o_xr + b, jj]
                xi = Wk[o_xi + b, jj]
                cr = CT[0, 1, r, jj]
                ci = CT[1, 1, r, jj]
                Wk[o_vr + y1 + a, jj] += cr * xr - ci * xi
                Wk[o_vi + y1 + a, jj] += cr * xi + ci * xr
                cr = CT[0, 2, r, jj]
                ci = CT[1, 2, r, jj]
                Wk[o_vr + y2 + a, jj] += cr * xr - ci * xi
                Wk[o_vi + y2 + a, jj] += cr * xi + ci * xr
                cr = CT[0, 3, r, jj]
                ci = CT[1, 3, r, jj]
                Wk[o_vr + y3 + a, jj] += cr * xr - ci * xi
                Wk[o_vi + y3 + a, jj] += cr * xi + ci * xr


@_jitf
def _series_symv(CT, Wk, K, k, o_sr, o_si, o_xr, o_xi, o_yr, o_yi, n):
    """y = C_k x for every pole (:func:`series_starts`; C_k with the dampers' diagonal sd[k])."""
    for a in range(K):
        for jj in range(n):
            xr = Wk[o_xr + a, jj]
            xi = Wk[o_xi + a, jj]
            sr = Wk[o_sr + k * K + a, jj]
            si = Wk[o_si + k * K + a, jj]
            Wk[o_yr + a, jj] = sr * xr - si * xi
            Wk[o_yi + a, jj] = sr * xi + si * xr
        for b in range(K):
            r = a * K + b
            for jj in range(n):
                cr = CT[0, k, r, jj]
                ci = CT[1, k, r, jj]
                xr = Wk[o_xr + b, jj]
                xi = Wk[o_xi + b, jj]
                Wk[o_yr + a, jj] += cr * xr - ci * xi
                Wk[o_yi + a, jj] += cr * xi + ci * xr


#: the cluster model's Aberth iteration (:func:`cluster_starts`): relative correction at which its roots are taken
#: (the model itself is about 1e-3 off the system's roots, and a last correction of 1e-3 leaves its roots much
#: nearer the model's than that), its most sweeps (else the starts stay the fixed-base roots and first-order
#: shifts), and the relative nudge of a fixed-base start off the model's pole
MODEL_TOL = 1e-3
MODEL_MAXIT = 12
MODEL_NUDGE = 1e-2


@_jit
def cluster_starts(j, nr, anc, cen, dl, pre, jan, dam, lam, U, md, kk, cc, z, fixed, idx):
    """Better starts for the roots near pole j that has dampers nearest to it (their fixed-base roots): the roots
    of the small model of those m dampers coupled to mode j alone (its pole and the conjugate),

        E_m(mu) = diag(s_a(mu)) + u u^T / (mu - l_j) + conj(u) conj(u)^T / (mu - conj(l_j)),   u = U[a, j],

    whose determinant (by the matrix determinant lemma on the two rank-one terms, (d + A)(e + B) - X^2 with
    d = mu - l_j, e = mu - conj(l_j), A = sum_a u_a^2 / s_a, B = conj, X = sum_a |u_a|^2 / s_a) times
    prod_a (md_a mu^2 + cc_a mu + kk_a) is a polynomial of degree 2m + 2 with real coefficients: its m + 1 upper
    roots (the dampers' and mode j's) and their conjugates are all its roots, so a plain Aberth iteration
    with full deflation finds them, each evaluation O(m) with no sums over the poles. The model leaves out the
    other modes (about 1e-3 relative error at a damper cluster on mode 1), so its roots are starts only: the
    iteration on the full secular determinant takes them from there (fewer sweeps than from the fixed-base roots).
    The root anchored at l_j takes part unless it started converged from its series (then it is held fixed).
    Nothing changes when the model iteration does not converge within MODEL_MAXIT sweeps, a root leaves
    the upper half-plane or two iterates end on one root. z, idx (>= K + 1) and fixed (>= K + 1) are scratch."""
    m = 0
    ia = -1
    for i in range(nr):
        if anc[i] == j:
            ia = i
        elif anc[i] < 0 and jan[i] == j:
            idx[m] = i
            # off the fixed-base root, a pole of the model's A, B, X (cancelled in the polynomial, not in h'/h)
            z[m] = (cen[i] + dl[i]) * (1.0 + MODEL_NUDGE * 1j)
            fixed[m] = False
            m += 1
    if m == 0 or ia < 0:
        return
    idx[m] = ia
    z[m] = cen[ia] + dl[ia]
    fixed[m] = pre[ia]
    nz = m + 1
    lj = lam[j]
    ljc = lj.conjugate()
    ok = False
    for it in range(MODEL_MAXIT):
        worst = 0.0
        for p in range(nz):
            if fixed[p]:
                continue
            mu = z[p]
            A = 0j
            Ad = 0j
            B = 0j
            Bd = 0j
            X = 0j
            Xd = 0j
            ps = 0j
            for q in range(m):
                a = dam[idx[q]]
                ka = cc[a] * mu + kk[a]
                mm = md[a] * mu * mu
                qa = mm + ka
                qd = 2.0 * md[a] * mu + cc[a]
                iq = _inv(qa)
                num = ka * mm
                numd = cc[a] * mm + 2.0 * ka * md[a] * mu
                g = num * iq
                gd = (numd - g * qd) * iq
                u = U[a, j]
                u2 = u * u
                uc2 = u2.conjugate()
                ua = _abs2(u)
                A += u2 * g
                Ad += u2 * gd
                B += uc2 * g
                Bd += uc2 * gd
                X += ua * g
                Xd += ua * gd
                ps += qd * iq
            d = mu - lj
            e = mu - ljc
            h = (d + A) * (e + B) - X * X
            hd = (1.0 + Ad) * (e + B) + (d + A) * (1.0 + Bd) - 2.0 * X * Xd
            S = hd * _inv(h) + ps
            for l in range(nz):
                w = z[l]
                if l == p:
                    S -= _inv(mu - w.conjugate())
                else:
                    S -= (2.0 * mu - 2.0 * w.real) * _inv((mu - w) * (mu - w.conjugate()))
            corr = _inv(S)
            if not (np.isfinite(corr.real) and np.isfinite(corr.imag)):
                return
            ac = np.sqrt(_abs2(corr))
            am = np.sqrt(_abs2(mu))
            lim = STEP_MAX * am
            if ac > lim:
                corr = corr * (lim / ac)
                ac = lim
            zn = mu - corr
            z[p] = zn
            if not zn.imag > 0.0:
                return
            worst = max(worst, ac / am)
        if worst <= MODEL_TOL:
            ok = True
            break
    if not ok:
        return
    for p in range(nz):  # two iterates on one model root: no use as starts (Aberth's deflation needs them apart)
        for l in range(p):
            if _abs2(z[p] - z[l]) <= sec.DUP_TOL * sec.DUP_TOL * _abs2(z[p]):
                return
    for p in range(nz):
        if fixed[p]:
            continue
        i = idx[p]
        if anc[i] >= 0:
            dl[i] = z[p] - cen[i]
        else:
            cen[i] = z[p]
            dl[i] = 0j


@_jit
def _series_rows(j, d, mu, C, CPQ, md, kk, cc, A, Ap, val, qi, pi):
    """For a root mu = l_j + d that started converged from its series (:func:`series_start`): A[:K, :K] = E_r(mu)
    and Ap its mu-derivative from the series' G coefficients C[:, j] plus the dampers' exact s_a (as
    :func:`_matrices`), and val[qi[a]], val[pi[a]] the Q and P rows' rest sums from CPQ[:, j] (to d^3; the terms
    left out are of the order of the series' own, below rounding where the start converged)."""
    K = md.size
    imu = _inv(mu)
    d2 = d * d
    d3 = d2 * d
    for a in range(K):
        for b in range(K):
            A[a, b] = C[0, j, a, b] + d * C[1, j, a, b] + d2 * C[2, j, a, b] + d3 * C[3, j, a, b]
            Ap[a, b] = C[1, j, a, b] + 2.0 * d * C[2, j, a, b] + 3.0 * d2 * C[3, j, a, b]
        ik = _inv(cc[a] * mu + kk[a])
        im2 = imu * imu / md[a]
        A[a, a] += ik + im2
        Ap[a, a] += -cc[a] * ik * ik - 2.0 * im2 * imu
        val[qi[a]] = CPQ[0, j, 0, a] + d * CPQ[1, j, 0, a] + d2 * CPQ[2, j, 0, a] + d3 * CPQ[3, j, 0, a]
        val[pi[a]] = CPQ[0, j, 1, a] + d * CPQ[1, j, 1, a] + d2 * CPQ[2, j, 1, a] + d3 * CPQ[3, j, 1, a]


@_jit
def residue_rows(K):
    """Rows (of n) of the real work array of :func:`series_residues` for K dampers: E_r and E_r' (K^2 each), the
    dampers' s_a and s_a' (2 K) and four vectors (4 K), each real and imaginary part, and 16 per-pole scalars."""
    return 2 * (2 * K * K + 6 * K) + 16


@_jitf
def series_residues(lam, CT, UT, Pt, Qv, md, kk, cc, dd, use, Wk, corr, xt, qs, ee, bad):
    """The residue step of :func:`solve` for every root that started converged from its series (``use``; the
    root anchored at pole j at l_j + dd[j]), all poles at once as :func:`series_starts`: E_r(mu) and E_r'(mu)
    from the series (as :func:`_series_rows`), w = E_r^-1 u by L D L^T without pivoting, the null vector
    z = (-w, 1) of the bordered matrix (the Schur complement of :func:`solve`), and into corr the Newton
    correction z^T B z / z^T B' z = -(u^T w + d) / (-1 + w^T E_r' w), into xt, qs, ee the residue's factors
    (R = -xt qs / -ee). A pole with a pivot below SCHUR_PIVOT of the largest entry of its E_r (or not finite) is
    marked in ``bad``: its root takes :func:`solve`'s own path, as does every root whose correction is not
    below VERIFY_TOL. CT (2, 4, K*K + 2K, n) : the series of the G rows then the Q and P rows; Wk
    (residue_rows(K), >= n) : scratch."""
    n = lam.size
    K = md.size
    KK = K * K
    o_er = 0
    o_ei = KK
    o_pr = 2 * KK
    o_pi = 3 * KK
    o_sr = 4 * KK
    o_si = o_sr + 2 * K
    o_vr = o_si + 2 * K
    o_vi = o_vr + 4 * K
    o_s = o_vi + 4 * K
    W, DV, XX, T = 0, K, 2 * K, 3 * K
    MR, MI, DR, DI, D2R, D2I, D3R, D3I, IMR, IMI, SC = range(11)
    for jj in range(n):
        dr = dd[jj].real if use[jj] else 0.0
        di = dd[jj].imag if use[jj] else 0.0
        Wk[o_s + DR, jj] = dr
        Wk[o_s + DI, jj] = di
        Wk[o_s + MR, jj] = lam[jj].real + dr
        Wk[o_s + MI, jj] = lam[jj].imag + di
        Wk[o_s + D2R, jj] = dr * dr - di * di
        Wk[o_s + D2I, jj] = 2.0 * dr * di
        Wk[o_s + D3R, jj] = Wk[o_s + D2R, jj] * dr - Wk[o_s + D2I, jj] * di
        Wk[o_s + D3I, jj] = Wk[o_s + D2R, jj] * di + Wk[o_s + D2I, jj] * dr
        mr = Wk[o_s + MR, jj]
        mi = Wk[o_s + MI, jj]
        q = 1.0 / (mr * mr + mi * mi)
        ir = mr * q  # 1 / mu
        ii = -mi * q
        Wk[o_s + IMR, jj] = ir * ir - ii * ii  # 1 / mu^2
        Wk[o_s + IMI, jj] = 2.0 * ir * ii
        Wk[o_s + SC, jj] = 0.0
        bad[jj] = False
    # s_a and s_a' at mu (as _matrices)
    for a in range(K):
        c = cc[a]
        k0 = kk[a]
        im = 1.0 / md[a]
        for jj in range(n):
            mr = Wk[o_s + MR, jj]
            mi = Wk[o_s + MI, jj]
            zr = c * mr + k0
            zi = c * mi
            q = 1.0 / (zr * zr + zi * zi)
            ikr = zr * q
            iki = -zi * q
            i2r = Wk[o_s + IMR, jj] * im
            i2i = Wk[o_s + IMI, jj] * im
            Wk[o_sr + a, jj] = ikr + i2r
            Wk[o_si + a, jj] = iki + i2i
            # -cc ik^2 - 2 im2 / mu
            q = 1.0 / (mr * mr + mi * mi)
            ur = mr * q
            ui = -mi * q
            Wk[o_sr + K + a, jj] = -c * (ikr * ikr - iki * iki) - 2.0 * (i2r * ur - i2i * ui)
            Wk[o_si + K + a, jj] = -c * (2.0 * ikr * iki) - 2.0 * (i2r * ui + i2i * ur)
    # E_r (lower triangle) and E_r' (full) from the series
    for a in range(K):
        for b in range(K):
            r = a * K + b
            for jj in range(n):
                dr = Wk[o_s + DR, jj]
                di = Wk[o_s + DI, jj]
                d2r = Wk[o_s + D2R, jj]
                d2i = Wk[o_s + D2I, jj]
                d3r = Wk[o_s + D3R, jj]
                d3i = Wk[o_s + D3I, jj]
                c0r = CT[0, 0, r, jj]
                c0i = CT[1, 0, r, jj]
                c1r = CT[0, 1, r, jj]
                c1i = CT[1, 1, r, jj]
                c2r = CT[0, 2, r, jj]
                c2i = CT[1, 2, r, jj]
                c3r = CT[0, 3, r, jj]
                c3i = CT[1, 3, r, jj]
                er = c0r + (dr * c1r - di * c1i) + (d2r * c2r - d2i * c2i) + (d3r * c3r - d3i * c3i)
                ei = c0i + (dr * c1i + di * c1r) + (d2r * c2i + d2i * c2r) + (d3r * c3i + d3i * c3r)
                pr = c1r + 2.0 * (dr * c2r - di * c2i) + 3.0 * (d2r * c3r - d2i * c3i)
                pi_ = c1i + 2.0 * (dr * c2i + di * c2r) + 3.0 * (d2r * c3i + d2i * c3r)
                if a == b:
                    er += Wk[o_sr + a, jj]
                    ei += Wk[o_si + a, jj]
                    pr += Wk[o_sr + K + a, jj]
                    pi_ += Wk[o_si + K + a, jj]
                Wk[o_er + r, jj] = er
                Wk[o_ei + r, jj] = ei
                Wk[o_pr + r, jj] = pr
                Wk[o_pi + r, jj] = pi_
                Wk[o_s + SC, jj] = max(Wk[o_s + SC, jj], er * er + ei * ei)
    # L D L^T of E_r without pivoting (as series_starts)
    tol2 = SCHUR_PIVOT * SCHUR_PIVOT
    _ldl_factor(Wk, K, o_er, o_ei, o_vr + DV, o_vi + DV, o_vr + XX, o_vi + XX, o_s + SC, tol2, bad, n)
    # w = E_r^-1 u
    for a in range(K):
        for jj in range(n):
            Wk[o_vr + W + a, jj] = UT[0, a, jj]
            Wk[o_vi + W + a, jj] = UT[1, a, jj]
    _ldl_solve(Wk, K, o_er, o_ei, o_vr + W, o_vi + W, o_vr + DV, o_vi + DV, n)
    # T = E_r' w
    for a in range(K):
        for jj in range(n):
            Wk[o_vr + T + a, jj] = 0.0
            Wk[o_vi + T + a, jj] = 0.0
        for b in range(K):
            r = a * K + b
            for jj in range(n):
                pr = Wk[o_pr + r, jj]
                pi_ = Wk[o_pi + r, jj]
                wr = Wk[o_vr + W + b, jj]
                wi = Wk[o_vi + W + b, jj]
                Wk[o_vr + T + a, jj] += pr * wr - pi_ * wi
                Wk[o_vi + T + a, jj] += pr * wi + pi_ * wr
    rq = KK
    rp = KK + K
    for jj in range(n):
        uwr = 0.0
        uwi = 0.0
        xr = Pt[jj].real
        xi = Pt[jj].imag
        sr = Qv[jj].real
        si = Qv[jj].imag
        er = -1.0
        ei = 0.0
        dr = Wk[o_s + DR, jj]
        di = Wk[o_s + DI, jj]
        d2r = Wk[o_s + D2R, jj]
        d2i = Wk[o_s + D2I, jj]
        d3r = Wk[o_s + D3R, jj]
        d3i = Wk[o_s + D3I, jj]
        for a in range(K):
            wr = Wk[o_vr + W + a, jj]
            wi = Wk[o_vi + W + a, jj]
            ur = UT[0, a, jj]
            ui = UT[1, a, jj]
            uwr += ur * wr - ui * wi
            uwi += ur * wi + ui * wr
            tr = Wk[o_vr + T + a, jj]
            ti = Wk[o_vi + T + a, jj]
            er += wr * tr - wi * ti
            ei += wr * ti + wi * tr
            # the P and Q rows' rest sums from their series (as _series_rows); z_a = -w_a
            pr = CT[0, 0, rp + a, jj] + (dr * CT[0, 1, rp + a, jj] - di * CT[1, 1, rp + a, jj]) \
                + (d2r * CT[0, 2, rp + a, jj] - d2i * CT[1, 2, rp + a, jj]) \
                + (d3r * CT[0, 3, rp + a, jj] - d3i * CT[1, 3, rp + a, jj])
            pi_ = CT[1, 0, rp + a, jj] + (dr * CT[1, 1, rp + a, jj] + di * CT[0, 1, rp + a, jj]) \
                + (d2r * CT[1, 2, rp + a, jj] + d2i * CT[0, 2, rp + a, jj]) \
                + (d3r * CT[1, 3, rp + a, jj] + d3i * CT[0, 3, rp + a, jj])
            xr -= pr * wr - pi_ * wi
            xi -= pr * wi + pi_ * wr
            qr = CT[0, 0, rq + a, jj] + (dr * CT[0, 1, rq + a, jj] - di * CT[1, 1, rq + a, jj]) \
                + (d2r * CT[0, 2, rq + a, jj] - d2i * CT[1, 2, rq + a, jj]) \
                + (d3r * CT[0, 3, rq + a, jj] - d3i * CT[1, 3, rq + a, jj]) - Wk[o_s + IMR, jj]
            qi_ = CT[1, 0, rq + a, jj] + (dr * CT[1, 1, rq + a, jj] + di * CT[0, 1, rq + a, jj]) \
                + (d2r * CT[1, 2, rq + a, jj] + d2i * CT[0, 2, rq + a, jj]) \
                + (d3r * CT[1, 3, rq + a, jj] + d3i * CT[0, 3, rq + a, jj]) - Wk[o_s + IMI, jj]
            sr -= qr * wr - qi_ * wi
            si -= qr * wi + qi_ * wr
        xt[jj] = complex(xr, xi)
        qs[jj] = complex(sr, si)
        ee[jj] = complex(er, ei)
        # z^T B z = -(u^T w + d) (E_r w = u), its Newton correction over z^T B' z
        corr[jj] = -complex(uwr + dr, uwi + di) * _inv(complex(er, ei))


@_jit
def solve(lam, Wt, Vr, Vi, lo, hi, H, D, U, Pt, Qv, gi, qi, pi, C, CPQ, CT, UT, mf, md, kk, cc, roots, resid):
    """All damped eigenvalues of building + K dampers and the top floor's residues.

    Parameters
    ----------
    lam, Wt, Vr, Vi, lo, hi, H, D : the bare building's poles and far-field data (:func:`rest_sums`); the weight
        rows: the ng products U_a U_b of the distinct pairs of damper floors (row gi[a, b]), then Q U_a (row
        qi[a]) and P U_a (row pi[a]) of the distinct damper floors (dampers on one floor share their rows);
        Wt (n, rows) complex, Vr, Vi (rows, n) its real and imaginary parts transposed; H (2, n, rows, NTAY) real
        the far field's Taylor coefficients, real and imaginary parts (:func:`taylor_sums`).
    U (K, n), Pt (n,), Qv (n,) : the scaled mode components (module doc).
    gi (K, K), qi (K,), pi (K,) int : the weight rows of damper (pair) a (, b).
    mf (K,) : mass of each damper's floor; md, kk, cc (K,) : the dampers, SI.
    roots (n+K,) complex, output : the upper roots, by frequency.
    resid (1, n+K) complex, output : the top floor's residue of each root.

    Returns
    -------
    (count, fail, sweeps)
    """
    n = lam.size
    K = md.size
    ng = 0
    for a in range(K):
        for b in range(K):
            ng = max(ng, gi[a, b] + 1)
    nw = Wt.shape[1]
    tb = np.empty((8, max(n, sec.NTAY)))  # direct_sums' poles' terms, or taylor_sums' powers
    direct = True  # every far pole summed directly (D = 0: a low building, multi_bare)
    for j in range(n):
        direct = direct and D[j] == 0.0
    nr = n + K
    val = np.empty(nw, dtype=np.complex128)
    der = np.empty(nw, dtype=np.complex128)
    A = np.empty((K + 1, K + 1), dtype=np.complex128)
    Ap = np.empty((K + 1, K + 1), dtype=np.complex128)
    piv = np.empty(K + 1, dtype=np.int64)
    col = np.empty(2 * (K + 1), dtype=np.complex128)  # a column and the pivots' inverses
    anc = np.empty(nr, dtype=np.int64)
    cen = np.empty(nr, dtype=np.complex128)
    dl = np.empty(nr, dtype=np.complex128)
    dlo = np.zeros(nr, dtype=np.int64)
    dhi = np.zeros(nr, dtype=np.int64)
    dinv0 = np.empty(K + 1, dtype=np.complex128)
    jan = np.zeros(nr, dtype=np.int64)  # a damper root's nearest pole (its sums are written around it)
    dam = np.zeros(nr, dtype=np.int64)  # a damper root's damper
    pre = np.zeros(nr, dtype=np.bool_)  # converged from the start series (series_start)
    z0 = np.empty(K, dtype=np.complex128)
    t1 = np.empty(K, dtype=np.complex128)
    t2 = np.empty(K, dtype=np.complex128)
    sd = np.empty((4, K), dtype=np.complex128)
    # ---- the dampers' fixed-base roots, by frequency ----------------------------------------------------------
    c0 = np.empty(K, dtype=np.complex128)
    for a in range(K):
        b = cc[a] / md[a]
        disc = b * b - 4.0 * kk[a] / md[a]
        if not disc < 0.0:
            return 0, OVERDAMPED_DAMPER, 0
        c0[a] = complex(-0.5 * b, 0.5 * np.sqrt(-disc))
    order = np.argsort(c0.imag)
    # nudge equal starts apart (identical dampers): Aberth's deflation needs distinct iterates
    for q in range(1, K):
        a = order[q]
        p = order[q - 1]
        if _abs2(c0[a] - c0[p]) < 1e-12 * _abs2(c0[a]):
            c0[a] = c0[a] * (1.0 + 1e-4 * q * 1j)
    # ---- starts ------------------------------------------------------------------------------------------
    # every pole's start series at once (series_starts), a pole it marks bad by series_start (partial pivoting)
    Wk = np.empty((starts_rows(K), n))
    sd1 = np.empty(n, dtype=np.complex128)
    sds = np.empty(n, dtype=np.complex128)
    serr = np.empty(n)
    sbad = np.empty(n, dtype=np.bool_)
    series_starts(lam, CT, UT, md, kk, cc, Wk, sd1, sds, serr, sbad)
    k = 0
    q = 0
    for i in range(nr):
        take_damper = q < K and (k >= n or c0[order[q]].imag < lam[k].imag)
        if take_damper:
            a = order[q]
            q += 1
            anc[i] = -1
            dam[i] = a
            cen[i] = c0[a]
            dl[i] = 0j
            jd = sec._nearest_pole(lam, c0[a])
            jan[i] = jd
            dlo[i] = lo[jd]
            dhi[i] = hi[jd]
            continue
        j = k
        k += 1
        anc[i] = j
        cen[i] = lam[j]
        # first-order shift d = -u^T E_r(l_j)^-1 u, at most half the gap to a neighbour; a root whose start series
        # converges to SERIES_TOL starts there, converged (series_start)
        if sbad[j]:
            d1, ds, err = series_start(j, lam, U, C, gi, md, kk, cc, A, piv, dinv0, col, z0, t1, t2, sd)
        else:
            d1, ds, err = sd1[j], sds[j], serr[j]
        if err <= SERIES_TOL * np.sqrt(_abs2(lam[j])):
            dl[i] = ds
            pre[i] = True
        else:
            dl[i] = sec.limit_shift(lam, j, d1)
    # ---- the damper clusters' starts from their small model (cluster_starts), a pole at a time ----------------
    zc = np.empty(K + 1, dtype=np.complex128)
    fixc = np.empty(K + 1, dtype=np.bool_)
    idc = np.empty(K + 1, dtype=np.int64)
    for i in range(nr):
        if anc[i] < 0:
            first = True  # the first damper iterate of its pole
            for l in range(i):
                first = first and not (anc[l] < 0 and jan[l] == jan[i])
            if first:
                cluster_starts(jan[i], nr, anc, cen, dl, pre, jan, dam, lam, U, md, kk, cc, zc, fixc, idc)
    # ---- local Aberth ------------------------------------------------------------------------------------
    pos = np.empty(n, dtype=np.int64)    # root index of the root anchored at pole j
    didx = np.empty(K, dtype=np.int64)   # root indices of the damper roots
    q = 0
    for i in range(nr):
        if anc[i] >= 0:
            pos[anc[i]] = i
        else:
            didx[q] = i
            q += 1
    sweeps = -1
    repairs = 0
    kroot = sec.KROOT + K
    done = pre.copy()
    for it in range(MAXIT):
        left = 0
        for i in range(nr):
            if done[i]:
                continue
            lg, ok = _evaluate(i, anc, cen, dl, lam, Wt, Vr, Vi, lo, hi, H, D, U, gi, md, kk, cc, dlo, dhi, jan, ng,
                               val, der, tb, direct, A, Ap, piv)
            if not ok:  # exactly on a root
                done[i] = True
                continue
            d = dl[i]
            mu = cen[i] + d
            # deflation balanced with the local function: the roots anchored at the window's poles, every
            # damper root and every damper root's conjugate (the local function's zeros, see _evaluate)
            j = anc[i]
            l0 = pos[lo[j]] if j >= 0 else pos[dlo[i]]
            l1 = pos[hi[j]] if j >= 0 else pos[dhi[i]]
            S = lg
            for l in range(l0, l1 + 1):
                if l != i:
                    S -= _inv((cen[i] - cen[l]) + (d - dl[l]))
            for q in range(K):
                l = didx[q]
                z = cen[l] + dl[l]
                if l != i and (l < l0 or l > l1):
                    S -= _inv(mu - z)
                S -= _inv(mu - z.conjugate())
            corr = _inv(S)
            if not (np.isfinite(corr.real) and np.isfinite(corr.imag)):
                return 0, NONFINITE, it
            # a step of at most STEP_MAX |mu| (in a cluster of roots the local function is no polynomial, and an
            # undamped Aberth step can throw an iterate out of the window it is deflated in)
            ac = np.sqrt(_abs2(corr))
            lim = STEP_MAX * np.sqrt(_abs2(cen[i] + d))
            if ac > lim:
                corr = corr * (lim / ac)
            dn = d - corr
            dl[i] = dn
            mu = cen[i] + dn
            if anc[i] < 0 and mu.imag <= 1e-6 * np.sqrt(_abs2(mu)):
                return 0, NOT_CONVERGED, it  # a damper root heads for the real axis
            if _abs2(corr) <= CONV_TOL * CONV_TOL * _abs2(mu):
                done[i] = True
            else:
                left += 1
        if left == 0:
            redo = repairs < sec.MAX_REPAIRS and sec.repair_duplicates(nr, kroot, cen, dl, anc, done)
            if redo:
                repairs += 1
                continue
            sweeps = it + 1
            break
    if sweeps < 0:
        return 0, NOT_CONVERGED, MAXIT
    # ---- identities ----------------------------------------------------------------------------------------
    tr = 0.0
    sscale = 0.0
    lp = 0.0
    lref = 0.0
    for a in range(K):
        tr += cc[a] / md[a] + cc[a] / mf[a]
        sscale += cc[a] / md[a] + cc[a] / mf[a]
        lref += np.log(kk[a] / md[a])
    for i in range(nr):
        if anc[i] >= 0:
            z = dl[i] / lam[anc[i]]
            tr += 2.0 * dl[i].real
            lp += np.log1p(2.0 * z.real + _abs2(z))
            sscale += 2.0 * np.sqrt(_abs2(dl[i]))
        else:
            z = cen[i] + dl[i]
            tr += 2.0 * z.real
            sscale += 2.0 * np.sqrt(_abs2(z))
            lp += np.log(_abs2(z))
    if abs(tr) > sec.IDENT_TOL * sscale or abs(lp - lref) > sec.IDENT_TOL * (1.0 + abs(lref)):
        return 0, IDENTITY, sweeps
    # ---- residues of the top floor ----------------------------------------------------------------------------
    # each root is checked where its residue is computed: the Newton correction of the Rayleigh quotient of
    # its null vector z, delta = z^T B z / z^T B' z (B complex symmetric), must be below VERIFY_TOL |mu|, else
    # it is applied and the residue computed again (the iteration stops at CONV_TOL, which leaves an error of
    # about CONV_TOL^2 to CONV_TOL^3: below VERIFY_TOL but for a root in a tight cluster)
    z = np.empty(K + 1, dtype=np.complex128)
    B0 = np.empty((K + 1, K + 1), dtype=np.complex128)
    # the roots that started converged from their series: their residue step for all poles at once
    # (series_residues); a root it leaves (a small pivot, or a correction not below VERIFY_TOL) takes the path below
    ddp = np.zeros(n, dtype=np.complex128)
    usep = np.zeros(n, dtype=np.bool_)
    npre = 0
    for i in range(nr):
        if anc[i] >= 0 and pre[i]:
            ddp[anc[i]] = dl[i]
            usep[anc[i]] = True
            npre += 1
    rcor = np.empty(n, dtype=np.complex128)
    rxt = np.empty(n, dtype=np.complex128)
    rqs = np.empty(n, dtype=np.complex128)
    ree = np.empty(n, dtype=np.complex128)
    rbad = np.ones(n, dtype=np.bool_)
    if npre > 0:
        Wr = np.empty((residue_rows(K), n))
        series_residues(lam, CT, UT, Pt, Qv, md, kk, cc, ddp, usep, Wr, rcor, rxt, rqs, ree, rbad)
    for i in range(nr):
        j = anc[i]
        m = K + 1 if j >= 0 else K
        if j >= 0 and pre[i] and not rbad[j]:
            mu = cen[i] + dl[i]
            corr = rcor[j]
            if _abs2(corr) <= VERIFY_TOL * VERIFY_TOL * _abs2(mu):  # (else as any root, below)
                dl[i] = dl[i] - corr
                roots[i] = cen[i] + dl[i]
                resid[0, i] = (-rxt[j]) * rqs[j] * _inv(-ree[j])
                continue
        for attempt in range(VERIFY_TRIES + 1):
            d = dl[i]
            mu = cen[i] + d
            im2 = _inv(mu * mu)
            schur = False
            series = j >= 0 and pre[i] and attempt == 0
            if series:
                # a root that started converged from its series (|d| tiny): E_r, E_r' and the Q and P rows at
                # mu from the same series (the building's coefficients at l_j), not from sums over the poles
                _series_rows(j, d, mu, C, CPQ, md, kk, cc, A, Ap, val, qi, pi)
            elif j >= 0:
                rest_sums(j, d, mu, lam, Wt, Vr, Vi, lo, hi, H, D, nw, ng, val, der, tb, direct)
                _matrices(K, gi, val, der, mu, md, kk, cc, A, Ap)
            if j >= 0:
                # the null vector (-w, 1), w = E_r^-1 u, from the Schur complement of B's border, where E_r is
                # well conditioned (its pivots within SCHUR_PIVOT of its largest entry); z^T B z is then
                # -(u^T w + d) (E_r w = u)
                scale = 0.0
                for a in range(K):
                    for b in range(K):
                        scale = max(scale, _abs2(A[a, b]))
                if lu(A, K, piv, dinv0):
                    pmin = np.inf
                    for a in range(K):
                        pmin = min(pmin, _abs2(A[a, a]))
                    if pmin >= SCHUR_PIVOT * SCHUR_PIVOT * scale:
                        for a in range(K):
                            z[a] = U[a, j]
                        lu_solve(A, K, piv, dinv0, z)
                        uw = 0j
                        for a in range(K):
                            uw += U[a, j] * z[a]
                            z[a] = -z[a]
                        z[K] = 1.0 + 0j
                        zbz = -(uw + d)
                        schur = True
                if not schur:
                    if series:  # the bordered matrix from the sums, as for any other root
                        rest_sums(j, d, mu, lam, Wt, Vr, Vi, lo, hi, H, D, nw, ng, val, der, tb, direct)
                    _matrices(K, gi, val, der, mu, md, kk, cc, A, Ap)
                    for a in range(K):
                        A[a, K] = U[a, j]
                        A[K, a] = U[a, j]
                    A[K, K] = -d
            else:
                pole_sums(jan[i], mu, lam, Wt, Vr, Vi, lo, hi, H, D, nw, ng, val, der, tb, direct)
                _matrices(K, gi, val, der, mu, md, kk, cc, A, Ap)
            if not schur:
                for a in range(m):
                    for b in range(m):
                        B0[a, b] = A[a, b]
                # Ap (E_r') is kept: null_vector overwrites A only
                if not null_vector(A, m, piv, z, dinv0):
                    return 0, NONFINITE, sweeps
                zbz = 0j
                for a in range(m):
                    acc = 0j
                    for b in range(m):
                        acc += B0[a, b] * z[b]
                    zbz += z[a] * acc
            if j >= 0:
                t = z[K]
                xt = Pt[j] * t
                qs = Qv[j] * t
                ee = -t * t
            else:
                xt = 0j
                qs = 0j
                ee = 0j
            for a in range(K):
                xt += val[pi[a]] * z[a]
                qs += (val[qi[a]] - im2) * z[a]
                acc = 0j
                for b in range(K):
                    acc += Ap[a, b] * z[b]
                ee += z[a] * acc
            corr = zbz * _inv(ee)
            if not (np.isfinite(corr.real) and np.isfinite(corr.imag)):
                return 0, NONFINITE, sweeps
            if _abs2(corr) <= VERIFY_TOL * VERIFY_TOL * _abs2(mu):
                break
            if attempt == VERIFY_TRIES:
                return 0, NOT_CONVERGED, sweeps
            dl[i] = d - corr
        # the root with its last Newton correction (below VERIFY_TOL |mu|: the residue at mu stands, the root
        # gains the correction's accuracy; a start from the series is within about 1e-13 of it, series_start)
        dl[i] = d - corr
        roots[i] = cen[i] + dl[i]
        resid[0, i] = (-xt) * qs * _inv(-ee)
    # ---- by frequency (the neighbour test of the modal checks) ----------------------------------------------
    for i in range(1, nr):
        r = roots[i]
        s = resid[0, i]
        l = i - 1
        while l >= 0 and roots[l].imag > r.imag:
            roots[l + 1] = roots[l]
            resid[0, l + 1] = resid[0, l]
            l -= 1
        roots[l + 1] = r
        resid[0, l + 1] = s
    return nr, OK, sweeps


@_jit
def modal_eigen(bare, extra, mf, md, kk, cc, roots, resid):
    """:func:`solve` with its failures as the FAIL_* codes of :mod:`_kernels`: (count, fail, sweeps)."""
    lam, Wt, Vr, Vi, lo, hi, H, D = bare
    U, Pt, Qv, gi, qi, pi, C, CPQ, CT, UT = extra
    if lam.size == 0:
        return 0, kern.FAIL_NO_BARE_MODES, 0
    count, fl, sweeps = solve(lam, Wt, Vr, Vi, lo, hi, H, D, U, Pt, Qv, gi, qi, pi, C, CPQ, CT, UT, mf, md, kk, cc,
                              roots, resid)
    if fl == NOT_CONVERGED or fl == OVERDAMPED_DAMPER:
        return 0, kern.FAIL_NOT_CONVERGED, sweeps
    if fl == IDENTITY:
        return 0, kern.FAIL_EIGEN_IDENTITY, sweeps
    if fl != OK:
        return 0, kern.FAIL_NONFINITE, sweeps
    return count, kern.FAIL_NONE, sweeps


@_jit
def fast_one(md, kk, cc, bare, extra, mf, h, substeps, u, y, want_y, tol):
    """K dampers (md, kk, cc (K,), SI): (status, fail, sum y^2, rho, sweeps) of the top floor's RK4 response,
    as :func:`_kernels.fast_one` for one damper (the same modal checks, coefficients and recurrence)."""
    m = bare[0].size + md.size
    roots = np.empty(m, dtype=np.complex128)
    resid = np.empty((1, m), dtype=np.complex128)
    count, fail, sweeps = modal_eigen(bare, extra, mf, md, kk, cc, roots, resid)
    if fail != kern.FAIL_NONE:
        return kern.ST_OK, fail, 0.0, -1.0, sweeps
    rho = kern.rk4_radius(roots, count, h, substeps)
    if not np.isfinite(rho):
        return kern.ST_OK, kern.FAIL_NONFINITE, 0.0, -1.0, sweeps
    if rho > 1.0:
        return kern.ST_UNSTABLE, kern.FAIL_NONE, 0.0, rho, sweeps
    fail = kern.modal_checks(roots, resid, count, 0, tol)
    if fail != kern.FAIL_NONE:
        return kern.ST_OK, fail, 0.0, rho, sweeps
    coef = np.empty((6, m))
    kern.modal_coef(roots, resid, count, 0, h, substeps, coef)
    ss = kern.modal_run(coef, count, u, y, want_y)
    if not np.isfinite(ss):
        return kern.ST_NONFINITE, kern.FAIL_NONE, ss, rho, sweeps
    return kern.ST_OK, kern.FAIL_NONE, ss, rho, sweeps


@_jit
def fast_theta(th, bare, extra, mf, h, substeps, u, y, want_y, tol):
    """:func:`fast_one` for θ (K, 3) = rows (md, kk, cc), SI (one compiled call per evaluation: no per-call
    column copies)."""
    return fast_one(th[:, 0], th[:, 1], th[:, 2], bare, extra, mf, h, substeps, u, y, want_y, tol)
