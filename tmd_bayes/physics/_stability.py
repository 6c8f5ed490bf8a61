"""Compiled (numba) O(n) certificate of RK4 stability for a shear building + damper, without eigenvalues.

For an eigenpair (l, x) of l^2 M + l C + K (M diagonal positive, C and K symmetric positive semidefinite,
x^H M x = 1), l is a root of the real quadratic l^2 + g l + s = 0 with g = x^H C x in [0, c1] and
s = x^H K x in (0, k1], c1 and k1 the largest eigenvalues of the mass-scaled M^-1/2 C M^-1/2 and
M^-1/2 K M^-1/2 or any upper bounds of them (here their Gershgorin row-sum bounds, O(n)). So every
eigenvalue lies in

    D = {z : -c1/2 <= Re z <= 0, |z|^2 <= k1}  (complex roots: Re l = -g/2, |l|^2 = s)
        union the real segment [-c1, 0]        (real roots of a quadratic with g^2 >= 4 s lie in [-g, 0]).

The RK4 stability polynomial R is analytic, so max |R(h z)| over D is taken on its boundary (maximum
modulus): the imaginary segment, the segment Re z = -c1/2, the arc |z| = sqrt(k1) between them, and the
real segment. :func:`rk4_bound` takes the maximum exactly on the real and the imaginary segment and on the
arc (there |R|^2 is a polynomial of degree 4 in cos t), and samples the segment Re z = -c1/2 with the
Lipschitz margin of R between samples, so the value returned is an upper bound of the RK4 spectral radius max |R(h l)|^substeps. When it is at
most 1 RK4 is stable for certain; when it is above 1 nothing is decided. Then :func:`damper_root_radius`
may prove the opposite: Newton's method on det T(l) from the damper's own root finds the root through which
a light, heavily damped or stiff damper makes RK4 unstable.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from tmd_bayes.physics import _pencil as pen

_jit = njit(cache=True, nogil=True, error_model="numpy")

SAMPLES = 512  # boundary samples per piece


@_jit
def _absR(x):
    P = 1.0 + x * (1.0 + x * (0.5 + x * (1.0 / 6.0 + x / 24.0)))
    return np.sqrt(P.real * P.real + P.imag * P.imag)


@_jit
def _piece(z0, z1, h, lip):
    """max |R(h z)| over the segment z0 -> z1 (sampled), plus the Lipschitz margin between samples."""
    best = 0.0
    for i in range(SAMPLES + 1):
        z = z0 + (z1 - z0) * (i / SAMPLES)
        best = max(best, _absR(h * z))
    return best + lip * h * np.sqrt((z1 - z0).real ** 2 + (z1 - z0).imag ** 2) / (2.0 * SAMPLES)


@_jit
def scaled_bounds(bld, f, md, kk, cc):
    """Gershgorin upper bounds (c1, k1) of the largest eigenvalues of the mass-scaled damping and stiffness
    of building + damper (``bld`` the building array of :func:`tmd_bayes.physics.fast.building_arrays`,
    damper md, kk, cc on floor f, SI)."""
    n = bld.shape[1]
    sf = bld[4, f]
    kd = kk / (sf * np.sqrt(md))
    cd = cc / (sf * np.sqrt(md))
    k1 = kk / md + kd
    c1 = cc / md + cd
    for j in range(n):
        kr = bld[5, j]
        cr = bld[6, j]
        if j == f:
            kr += kk / (sf * sf) + kd
            cr += cc / (sf * sf) + cd
        k1 = max(k1, kr)
        c1 = max(c1, cr)
    return c1, k1


#: the real critical point of R (the real root of R'(x) = 1 + x + x^2/2 + x^3/6)
X_CRIT = -1.5960716379833189


@_jit
def _imaginary_max(y):
    """max |R(i t)| over t in [0, y], exact: |R(i t)|^2 = 1 - t^6/72 + t^8/576 (in t^2 decreasing up to
    t^2 = 6, then increasing), so the maximum is at an end."""
    t = y * y
    return max(1.0, np.sqrt(max(1.0 - t * t * t / 72.0 + t * t * t * t / 576.0, 0.0)))


@_jit
def _real_max(a):
    """max |R(x)| over x in [-a, 0], exact: at an end or at the critical point of R."""
    best = max(1.0, _absR(complex(-a, 0.0)))
    if -a < X_CRIT:
        best = max(best, _absR(complex(X_CRIT, 0.0)))
    return best


@_jit
def scaled_bounds_multi(bld, f, md, kk, cc):
    """:func:`scaled_bounds` for K dampers (f, md, kk, cc (K,), SI; several may share a floor): each damper's
    own row, and each floor's row with the terms of every damper on it."""
    n = bld.shape[1]
    k1 = 0.0
    c1 = 0.0
    for a in range(md.size):
        sf = bld[4, f[a]]
        k1 = max(k1, kk[a] / md[a] + kk[a] / (sf * np.sqrt(md[a])))
        c1 = max(c1, cc[a] / md[a] + cc[a] / (sf * np.sqrt(md[a])))
    for j in range(n):
        kr = bld[5, j]
        cr = bld[6, j]
        for a in range(md.size):
            if f[a] == j:
                sf = bld[4, j]
                kr += kk[a] / (sf * sf) + kk[a] / (sf * np.sqrt(md[a]))
                cr += cc[a] / (sf * sf) + cc[a] / (sf * np.sqrt(md[a]))
        k1 = max(k1, kr)
        c1 = max(c1, cr)
    return c1, k1


@_jit
def rk4_bound(bld, f, md, kk, cc, h, substeps):
    """An upper bound of the RK4 spectral radius max |R(h l)|^substeps of building + damper (module
    docstring); O(n) for the bounds and O(SAMPLES) for the boundary of the eigenvalue region. It is never
    below 1 (the region reaches z = 0, where R = 1), so a value of exactly 1 certifies stability."""
    c1, k1 = scaled_bounds(bld, f, md, kk, cc)
    return region_bound(c1, k1, h, substeps)


@_jit
def rk4_bound_multi(bld, f, md, kk, cc, h, substeps):
    """:func:`rk4_bound` for K dampers (:func:`scaled_bounds_multi`)."""
    c1, k1 = scaled_bounds_multi(bld, f, md, kk, cc)
    return region_bound(c1, k1, h, substeps)


@_jit
def region_bound(c1, k1, h, substeps):
    """max |R(h z)|^substeps over the eigenvalue region of bounds (c1, k1) (module docstring), bounded above."""
    r = np.sqrt(k1)
    # |R'(x)| <= 1 + |x| + |x|^2/2 + |x|^3/6 on |x| <= h max(r, c1)
    a = h * max(r, c1)
    lip = 1.0 + a + a * a / 2.0 + a * a * a / 6.0
    half = 0.5 * c1
    best = max(_real_max(h * c1), _imaginary_max(h * r))  # the real and the imaginary segment, exactly
    if half < r:
        top = np.sqrt(k1 - half * half)
        best = max(best, _piece(complex(-half, 0.0), complex(-half, top), h, lip))  # Re z = -c1/2
        t1 = np.arctan2(top, -half)
    else:
        # the strip holds the whole left half-disc |z| <= r: its boundary is the imaginary segment and the arc
        t1 = np.pi
    best = max(best, _arc_max(h * r, np.cos(t1)))  # the arc |z| = r from angle pi/2 to t1, exactly
    return best ** substeps


@_jit
def _cubic(a3, a2, a1, a0, x):
    return ((a3 * x + a2) * x + a1) * x + a0


@_jit
def _cubic_roots_in(a3, a2, a1, a0, lo, hi, out):
    """The real roots of a3 x^3 + a2 x^2 + a1 x + a0 in [lo, hi] into out (at most 3; returns their count): the
    interval is cut at the cubic's turning points (the roots of its derivative, a quadratic) into pieces on
    which it is monotone, and each piece with a sign change is bisected to the last bit. A root where the cubic
    touches 0 without a sign change (a double root) is taken at its turning point, which is also returned when
    |cubic| there is at rounding level. No LAPACK (numba's np.roots compiles its eigen-solver)."""
    cuts = np.empty(4)
    nc = 0
    cuts[nc] = lo
    nc += 1
    qa = 3.0 * a3
    qb = 2.0 * a2
    qc = a1
    if qa != 0.0:
        disc = qb * qb - 4.0 * qa * qc
        if disc >= 0.0:
            sq = np.sqrt(disc)
            r1 = (-qb - sq) / (2.0 * qa)
            r2 = (-qb + sq) / (2.0 * qa)
            if r1 > r2:
                r1, r2 = r2, r1
            for r in (r1, r2):
                if lo < r < hi:
                    cuts[nc] = r
                    nc += 1
    elif qb != 0.0:
        r = -qc / qb
        if lo < r < hi:
            cuts[nc] = r
            nc += 1
    cuts[nc] = hi
    nc += 1
    scale = abs(a3) + abs(a2) + abs(a1) + abs(a0)
    n = 0
    for i in range(nc - 1):
        a = cuts[i]
        b = cuts[i + 1]
        fa = _cubic(a3, a2, a1, a0, a)
        fb = _cubic(a3, a2, a1, a0, b)
        if fa == 0.0 or fb == 0.0 or (fa < 0.0) != (fb < 0.0):
            for _ in range(200):
                mid = 0.5 * (a + b)
                if mid <= a or mid >= b:
                    break
                fm = _cubic(a3, a2, a1, a0, mid)
                if (fm < 0.0) == (fa < 0.0) and fm != 0.0:
                    a = mid
                    fa = fm
                else:
                    b = mid
            out[n] = 0.5 * (a + b)
            n += 1
        elif i > 0 and abs(fa) <= 1e-14 * scale:
            out[n] = a  # a turning point on the axis: a double root
            n += 1
    return n


@_jit
def _arc_max(rho, x_lo):
    """max |R(w)| over the arc w = rho e^{i t}, cos t in [x_lo, 0] (t from pi/2 to arccos x_lo), exactly, plus
    a rounding margin. |R(rho e^{i t})|^2 = sum_{j,k=0..4} rho^(j+k) cos((j-k) t) / (j! k!) is a polynomial of
    degree 4 in x = cos t (cos(m t) = T_m(x), Chebyshev), so its maximum over [x_lo, 0] is at an end or where
    its derivative (a cubic in x) vanishes: |R| is evaluated directly at those points of the arc. (Sampling
    the arc with a Lipschitz margin between samples cannot certify small steps: near the imaginary axis
    |R| = 1 - (h r)^6/144 + ..., closer to 1 than any practical margin.)"""
    fac = np.array([1.0, 1.0, 2.0, 6.0, 24.0])
    a = np.zeros(5)
    for j in range(5):
        for k in range(5):
            m = abs(j - k)
            a[m] += rho ** (j + k) / (fac[j] * fac[k])
    # Chebyshev -> powers: T2 = 2x^2 - 1, T3 = 4x^3 - 3x, T4 = 8x^4 - 8x^2 + 1
    c1 = a[1] - 3.0 * a[3]
    c2 = 2.0 * a[2] - 8.0 * a[4]
    c3 = 4.0 * a[3]
    c4 = 8.0 * a[4]
    best = max(_absR(complex(0.0, rho)), _absR(rho * complex(x_lo, np.sqrt(max(1.0 - x_lo * x_lo, 0.0)))))
    xs = np.empty(3)
    nx = _cubic_roots_in(4.0 * c4, 3.0 * c3, 2.0 * c2, c1, x_lo, 0.0, xs)
    for i in range(nx):
        x = xs[i]
        best = max(best, _absR(rho * complex(x, np.sqrt(max(1.0 - x * x, 0.0)))))
    # rounding of |R| (terms up to rho^4/24 summed in double precision)
    return best + 8.0 * 2.220446049250313e-16 * (1.0 + rho + rho * rho / 2.0 + rho ** 3 / 6.0 + rho ** 4 / 24.0)


NEWTON_MAXIT = 60
NEWTON_TOL = 1e-13


@_jit
def damper_root_radius(m, k, c, f, md, kk, cc, h, substeps):
    """RK4 growth factor |R(h l)|^substeps at the damper's root l of building + damper: Newton's method on
    the damper's secular function F(l) = 1/(cc l + kk) + 1/(md l^2) + g(l), g(l) = [T_b(l)^-1]_ff of the
    bare building by a tridiagonal solve (:func:`_pencil.resolvent_column`, O(n) per step;
    g'(l) = -v^T T_b'(l) v), from the damper's fixed-base root (the fast real one when the damper alone is
    overdamped, else the upper complex one). A light, heavily damped or stiff damper makes RK4 unstable
    through this root: a value above 1 proves that RK4 is unstable (the root is a root of det T, whatever
    the building's other roots). Returns -1 when Newton does not converge."""
    n = m.size
    p = np.empty(n, dtype=np.complex128)
    q = np.empty(n, dtype=np.complex128)
    v = np.empty(n, dtype=np.complex128)
    b = cc / md
    disc = b * b - 4.0 * kk / md
    if disc >= 0.0:
        z = complex(-0.5 * (b + np.sqrt(disc)), 0.0)
    else:
        z = complex(-0.5 * b, 0.5 * np.sqrt(-disc))
    for _ in range(NEWTON_MAXIT):
        g = pen.resolvent_column(z, m, k, c, f, p, q, v)
        a2, a1, _ = pen.quadratic_forms(v, m, k, c)
        ik = pen._inv(cc * z + kk)
        im = pen._inv(md * z * z)
        F = ik + im + g
        Fp = -cc * ik * ik - 2.0 * im * pen._inv(z) - (2.0 * z * a2 + a1)
        corr = F * pen._inv(Fp)
        z = z - corr
        if not (np.isfinite(z.real) and np.isfinite(z.imag)):
            return -1.0
        if pen._abs2(corr) <= NEWTON_TOL * NEWTON_TOL * pen._abs2(z):
            return _absR(h * z) ** substeps
    return -1.0
