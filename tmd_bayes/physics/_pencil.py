"""Compiled (numba) weights of the bare shear building's damped modes from their eigenvalues, O(n) per mode.

The bare building's quadratic pencil T(mu) = mu^2 M + mu C + K is complex symmetric and tridiagonal (floor j,
0-based, is tied to floor j - 1 by story j, and floor 0 to the ground):

    T[j, j]     = t_j(mu) = mu^2 m_j + mu (c_j + c_(j+1)) + (k_j + k_(j+1))     (c_n = k_n = 0)
    T[j, j - 1] = o_j(mu) = -(mu c_j + k_j)                                     (j >= 1)

Given an eigenvalue lam (LAPACK's, of the state matrix, once per building), its eigenvector comes from the
twisted factorization of T(lam): the pivots from below p_j = t_j - o_j^2 / p_(j-1) and from above
q_j = t_j - o_(j+1)^2 / q_(j+1), the twisted pivots gamma_r = p_r + q_r - t_r, and x with x_r = 1 at the twist
r of smallest |gamma_r| (where the mode is largest; Dhillon & Parlett's choice for the symmetric tridiagonal
problem): x_j = -o_(j+1) x_(j+1) / p_j below r and x_j = -o_j x_(j-1) / q_j above it. Solving outwards from
the floor where the mode lives keeps a mode that is exponentially small on part of the building accurate
where it is small (the high modes of a tall tapering building live in its stiff lower floors), which an
eigenvector of the dense state matrix is not: its tiny entries carry an absolute error of the largest one.
It is O(n) per mode (O(n^2) for the building), against O(n^3) for LAPACK's eigenvectors.

The quadratic forms are those of a shear building: x^T K x = sum_j k_j (x_j - x_(j-1))^2 (the same for C),
x^T M x = sum_j m_j x_j^2 (no conjugation: the pencil is complex symmetric).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from tmd_bayes.physics._cplx import _abs2, _inv

_jit = njit(cache=True, nogil=True, error_model="numpy")

TINY = 1e-300


@_jit
def _pivot(p):
    """A pivot that is exactly zero is replaced by a tiny one (the next pivot then takes its o^2 / p as the
    limit; the standard remedy of the tridiagonal recurrences)."""
    if p.real == 0.0 and p.imag == 0.0:
        return complex(TINY, 0.0)
    return p


@_jit
def twisted_vector(mu, m, k, c, p, q, x):
    """The null vector of T(mu) by the twisted factorization (module docstring) into x (n,), x_r = 1 at the
    twist r of smallest |gamma_r|; p, q (n,) complex scratch. Returns (r, eta): eta the backward error of
    (mu, x), |gamma_r| / sum_j s_j |x_j| (T(mu) x = gamma_r e_r exactly; s_j the absolute row sum of
    row j of T(mu)): rounding level (about 1e-16) at an eigenvalue, whatever its condition."""
    n = m.size
    # pivots from below
    for j in range(n):
        cu = c[j + 1] if j + 1 < n else 0.0
        ku = k[j + 1] if j + 1 < n else 0.0
        t = mu * mu * m[j] + mu * (c[j] + cu) + (k[j] + ku)
        if j > 0:
            o = -(mu * c[j] + k[j])
            t = t - o * o * _inv(p[j - 1])
        p[j] = _pivot(t)
    # pivots from above and the twisted pivots
    best = n - 1
    bg = np.inf
    for j in range(n - 1, -1, -1):
        cu = c[j + 1] if j + 1 < n else 0.0
        ku = k[j + 1] if j + 1 < n else 0.0
        t = mu * mu * m[j] + mu * (c[j] + cu) + (k[j] + ku)
        tq = t
        if j + 1 < n:
            o = -(mu * c[j + 1] + k[j + 1])
            tq = t - o * o * _inv(q[j + 1])
        q[j] = _pivot(tq)
        g = _abs2(p[j] + q[j] - t)
        if g < bg:
            bg = g
            best = j
    r = best
    x[r] = 1.0 + 0j
    for j in range(r - 1, -1, -1):
        x[j] = (mu * c[j + 1] + k[j + 1]) * x[j + 1] * _inv(p[j])
    for j in range(r + 1, n):
        x[j] = (mu * c[j] + k[j]) * x[j - 1] * _inv(q[j])
    am = np.sqrt(_abs2(mu))
    scale = 0.0
    for j in range(n):
        cu = c[j + 1] if j + 1 < n else 0.0
        ku = k[j + 1] if j + 1 < n else 0.0
        s = am * am * m[j] + am * (c[j] + cu) + (k[j] + ku)
        if j > 0:
            s += np.sqrt(_abs2(mu * c[j] + k[j]))
        if j + 1 < n:
            s += np.sqrt(_abs2(mu * cu + ku))
        scale += s * np.sqrt(_abs2(x[j]))
    return r, np.sqrt(bg) / scale


@_jit
def quadratic_forms(x, m, k, c):
    """(x^T M x, x^T C x, x^T K x) of the shear building (no conjugation: the pencil is complex symmetric)."""
    a2 = 0j
    a1 = 0j
    a0 = 0j
    prev = 0j
    for j in range(x.size):
        d = x[j] - prev
        dd = d * d
        a2 += m[j] * x[j] * x[j]
        a1 += c[j] * dd
        a0 += k[j] * dd
        prev = x[j]
    return a2, a1, a0


@_jit
def weight_rows(x, a, m, f, outputs, W, i):
    """Column i of the secular solver's weight rows from a mode's vector x and norm a = x^T T'(l) x:
    W[0] = x_f^2 / a, W[1] = (sum_j m_j x_j) x_f / a, W[2 + r] = x_(outputs[r]) x_f / a."""
    pf = x[f] * _inv(a)
    mx = 0j
    for j in range(m.size):
        mx += m[j] * x[j]
    W[0, i] = x[f] * pf
    W[1, i] = mx * pf
    for r in range(outputs.size):
        W[2 + r, i] = x[outputs[r]] * pf


@_jit
def mode_weights(lam, m, k, c, f, outputs, norms, W, cond):
    """The secular solver's weight rows of the damped modes ``lam`` (n,) for a damper on floor f: the
    vector x of each (:func:`twisted_vector`), its norm a = x^T T'(lam) x = 2 lam x^T M x + x^T C x, and
    W[0] = x_f^2 / a, W[1] = (sum_j m_j x_j) x_f / a, W[2 + i] = x_(outputs[i]) x_f / a.

    cond (n,) gets each eigenvalue's condition number (Tisseur 2000),
    (|l|^2 ||M|| + |l| ||C|| + ||K||) ||x||^2 / (|l| |a|), with ``norms`` = (||M||, ||C||, ||K||): values of
    1e8 and more mark a nearly defective mode, whose eigenvalue moves by that times a relative perturbation
    of the building's data. Returns the largest backward error of the pairs (:func:`twisted_vector`)."""
    n = m.size
    p = np.empty(n, dtype=np.complex128)
    q = np.empty(n, dtype=np.complex128)
    x = np.empty(n, dtype=np.complex128)
    worst = 0.0
    for i in range(lam.size):
        mu = lam[i]
        _, eta = twisted_vector(mu, m, k, c, p, q, x)
        worst = max(worst, eta)
        a2, a1, _ = quadratic_forms(x, m, k, c)
        a = 2.0 * mu * a2 + a1
        weight_rows(x, a, m, f, outputs, W, i)
        xx = 0.0
        for j in range(n):
            xx += _abs2(x[j])
        al = np.sqrt(_abs2(mu))
        cond[i] = (al * al * norms[0] + al * norms[1] + norms[2]) * xx / max(al * np.sqrt(_abs2(a)), 1e-300)
    return worst


@_jit
def resolvent_column(mu, m, k, c, f, p, q, v):
    """v = T(mu)^-1 e_f of the bare pencil by the factorization twisted at f (pivots from below up to f,
    from above down to f; p, q (n,) scratch): O(n), stable away from the eigenvalues. Returns v_f, the
    bare building's g(mu) = [T(mu)^-1]_ff of the secular equation."""
    n = m.size
    for j in range(f + 1):
        cu = c[j + 1] if j + 1 < n else 0.0
        ku = k[j + 1] if j + 1 < n else 0.0
        t = mu * mu * m[j] + mu * (c[j] + cu) + (k[j] + ku)
        if j > 0:
            o = -(mu * c[j] + k[j])
            t = t - o * o * _inv(p[j - 1])
        p[j] = _pivot(t)
    tf = 0j
    for j in range(n - 1, f - 1, -1):
        cu = c[j + 1] if j + 1 < n else 0.0
        ku = k[j + 1] if j + 1 < n else 0.0
        t = mu * mu * m[j] + mu * (c[j] + cu) + (k[j] + ku)
        if j == f:
            tf = t
        if j + 1 < n:
            o = -(mu * c[j + 1] + k[j + 1])
            t = t - o * o * _inv(q[j + 1])
        q[j] = _pivot(t)
    v[f] = _inv(_pivot(p[f] + q[f] - tf))
    for j in range(f - 1, -1, -1):
        v[j] = (mu * c[j + 1] + k[j + 1]) * v[j + 1] * _inv(p[j])
    for j in range(f + 1, n):
        v[j] = (mu * c[j] + k[j]) * v[j - 1] * _inv(q[j])
    return v[f]


@_jit
def resolvent_column_springs(mu, m, k, c, f, p, q, v):
    """v = T(mu)^-1 e_f as :func:`resolvent_column`, with the pivots written as impedances of springs in
    series, so that no pivot is a difference of story stiffnesses: at low frequency in a tall building the
    diagonal k_j + k_(j+1) + mu^2 m_j carries mu in its last digits, and the plain pivots t_j - o_j^2 / p_(j-1)
    lose them (about 1e-10 relative at 1,000 floors). With z_j = mu c_j + k_j (story j, z_n = 0):
    from below s_j = mu^2 m_j + z_j s_(j-1) / (s_(j-1) + z_j), s_0 = mu^2 m_0 + z_0 (the impedance of floors
    0..j on the ground; the plain pivot is s_j + z_(j+1)); from above r_j = mu^2 m_j + z_(j+1) r_(j+1) /
    (r_(j+1) + z_(j+1)), r_(n-1) = mu^2 m_(n-1) (floors j..n-1, free at the top); v_f = 1 / (s_f + r_f -
    mu^2 m_f), v_j = z_(j+1) v_(j+1) / (s_j + z_(j+1)) below f and v_j = z_j v_(j-1) / (r_j + z_j) above.
    p, q (n,) scratch (they get s and r). Returns v_f. The hybrid path's exact sums (:func:`_secular.exact_rows`)."""
    n = m.size
    mu2 = mu * mu
    s = mu2 * m[0] + (mu * c[0] + k[0])
    p[0] = s
    for j in range(1, f + 1):
        z = mu * c[j] + k[j]
        s = mu2 * m[j] + z * s * _inv(s + z)
        p[j] = s
    r = mu2 * m[n - 1]
    q[n - 1] = r
    for j in range(n - 2, f - 1, -1):
        z = mu * c[j + 1] + k[j + 1]
        r = mu2 * m[j] + z * r * _inv(r + z)
        q[j] = r
    v[f] = _inv(_pivot(p[f] + q[f] - mu2 * m[f]))
    for j in range(f - 1, -1, -1):
        z = mu * c[j + 1] + k[j + 1]
        v[j] = z * v[j + 1] * _inv(p[j] + z)
    for j in range(f + 1, n):
        z = mu * c[j] + k[j]
        v[j] = z * v[j - 1] * _inv(q[j] + z)
    return v[f]


@_jit
def _springs_twisted(mu, m, k, c, s, r, x):
    """The twisted null vector of T(mu) with the series-spring pivots of :func:`resolvent_column_springs`
    (s from below, r from above, all floors; x_t = 1 at the twist t of smallest |gamma_t|, gamma_t =
    s_t + r_t - mu^2 m_t = [T(mu) x]_t). Returns gamma_t."""
    n = m.size
    mu2 = mu * mu
    sj = mu2 * m[0] + (mu * c[0] + k[0])
    s[0] = sj
    for j in range(1, n):
        z = mu * c[j] + k[j]
        sj = mu2 * m[j] + z * sj * _inv(sj + z)
        s[j] = sj
    rj = mu2 * m[n - 1]
    r[n - 1] = rj
    for j in range(n - 2, -1, -1):
        z = mu * c[j + 1] + k[j + 1]
        rj = mu2 * m[j] + z * rj * _inv(rj + z)
        r[j] = rj
    t = n - 1
    bg = np.inf
    for j in range(n):
        g = _abs2(s[j] + r[j] - mu2 * m[j])
        if g < bg:
            bg = g
            t = j
    x[t] = 1.0 + 0j
    for j in range(t - 1, -1, -1):
        z = mu * c[j + 1] + k[j + 1]
        x[j] = z * x[j + 1] * _inv(s[j] + z)
    for j in range(t + 1, n):
        z = mu * c[j] + k[j]
        x[j] = z * x[j - 1] * _inv(r[j] + z)
    return s[t] + r[t] - mu2 * m[t]


@_jit
def refine_modes_springs(lam, m, k, c, f, outputs, W, iters):
    """Eigenvalues ``lam`` refined in place and their weight rows (as :func:`mode_weights`) from the
    series-spring twisted vectors (:func:`_springs_twisted`), accurate for the low modes of a tall building
    where the plain pivots lose the frequency in cancellation. Each of ``iters`` steps is the Newton step of
    the symmetric pencil, mu <- mu - x^T T(mu) x / x^T T'(mu) x = mu - gamma / a (x_t = 1). Returns the
    largest last relative correction."""
    n = m.size
    s = np.empty(n, dtype=np.complex128)
    r = np.empty(n, dtype=np.complex128)
    x = np.empty(n, dtype=np.complex128)
    worst = 0.0
    for i in range(lam.size):
        mu = lam[i]
        last = 0.0
        for it in range(iters + 1):
            g = _springs_twisted(mu, m, k, c, s, r, x)
            a2, a1, _ = quadratic_forms(x, m, k, c)
            a = 2.0 * mu * a2 + a1
            if it == iters:
                break
            d = g * _inv(a)
            mu = mu - d
            last = np.sqrt(_abs2(d) / _abs2(mu))
        worst = max(worst, last)
        lam[i] = mu
        weight_rows(x, a, m, f, outputs, W, i)
    return worst


@_jit
def solve_springs(mu, m, k, c, rhs, s, x):
    """x = T(mu)^-1 rhs (any right-hand side) by Gaussian elimination from the ground up, with the pivots in
    series-spring form (:func:`resolvent_column_springs`: p_j = s_j + z_(j+1), no difference of story
    stiffnesses); s (n,) complex scratch. O(n). The hybrid gradient's solves (:func:`_secular.exact_rows_d2`)."""
    n = m.size
    mu2 = mu * mu
    sj = mu2 * m[0] + (mu * c[0] + k[0])
    # forward: pivots p_j = s_j + z_(j+1) (s stored), the right-hand side eliminated into x
    s[0] = sj
    x[0] = rhs[0]
    for j in range(1, n):
        z = mu * c[j] + k[j]
        pprev = s[j - 1] + z
        x[j] = rhs[j] + z * x[j - 1] * _inv(pprev)
        sj = mu2 * m[j] + z * s[j - 1] * _inv(pprev)
        s[j] = sj
    x[n - 1] = x[n - 1] * _inv(s[n - 1])
    for j in range(n - 2, -1, -1):
        z = mu * c[j + 1] + k[j + 1]
        x[j] = (x[j] + z * x[j + 1]) * _inv(s[j] + z)
    return x[n - 1]


@_jit
def damping_times(x, c, out):
    """out = C x of the shear building (story by story, from the drifts)."""
    n = x.size
    prev = 0j
    for j in range(n):
        d = x[j] - prev
        out[j] = c[j] * d
        if j > 0:
            out[j - 1] -= c[j] * d
        prev = x[j]
