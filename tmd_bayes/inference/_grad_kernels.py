"""Numba kernels for the adjoint gradient (serial, cached; see :mod:`tmd_bayes.inference.gradient`).

Serial on purpose: numba ``parallel=True`` used in the parent process makes forked PyMC
workers abort. The matrix-vector products are written as column updates (axpy) so that the
inner loop vectorises without ``fastmath``.
"""

from __future__ import annotations

import numba
import numpy as np

from tmd_bayes.physics._kernels import dense_states as forward_states  # the one compiled dense RK4 recurrence

__all__ = ["forward_states", "adjoint_states", "adjoint_general", "warm_up"]


@numba.njit(cache=True, nogil=True)
def adjoint_states(Phi, y, top, scale, Lam):  # pragma: no cover - compiled
    """Fill Lam (N, d) with the adjoint of L = -scale * sum_n y[n]^2 / 2 for y[n] = z[n][top].

    lam[N-1] = g[N-1], lam[n] = g[n] + Phi^T lam[n+1] (n = N-2 .. 1), lam[0] = 0 (unused),
    g[n] = dL/dz[n] = -scale * y[n] * e_top. Phi (d, d) C-contiguous; y (N,).
    """
    d = Phi.shape[0]
    N = y.shape[0]
    lam = np.zeros(d)
    ln = np.empty(d)
    for i in range(d):
        Lam[0, i] = 0.0
    lam[top] = -scale * y[N - 1]
    for i in range(d):
        Lam[N - 1, i] = lam[i]
    for n in range(N - 2, 0, -1):
        for i in range(d):
            ln[i] = 0.0
        ln[top] = -scale * y[n]
        for j in range(d):
            lj = lam[j]
            for i in range(d):
                ln[i] += Phi[j, i] * lj
        for i in range(d):
            lam[i] = ln[i]
            Lam[n, i] = ln[i]


@numba.njit(cache=True, nogil=True)
def adjoint_general(Phi, G, Lam):  # pragma: no cover - compiled
    """Fill Lam (N, d) with the adjoint of a loss whose gradient in z[n] is G[n] (N, d):

    lam[N-1] = G[N-1], lam[n] = G[n] + Phi^T lam[n+1] (n = N-2 .. 1), lam[0] = 0 (unused). Phi (d, d)
    C-contiguous. (``adjoint_states`` is the special case G[n] = -scale y[n] e_top.)
    """
    d = Phi.shape[0]
    N = G.shape[0]
    lam = np.empty(d)
    ln = np.empty(d)
    for i in range(d):
        Lam[0, i] = 0.0
        lam[i] = G[N - 1, i]
        Lam[N - 1, i] = lam[i]
    for n in range(N - 2, 0, -1):
        for i in range(d):
            ln[i] = G[n, i]
        for j in range(d):
            lj = lam[j]
            for i in range(d):
                ln[i] += Phi[j, i] * lj
        for i in range(d):
            lam[i] = ln[i]
            Lam[n, i] = ln[i]


def warm_up() -> None:
    """Compile (or load from the cache) both kernels on a tiny problem."""
    Phi = np.eye(2) * 0.5
    G = np.ones(2)
    u = np.ones(3)
    Z = np.empty((3, 2))
    forward_states(Phi, G, G, u, Z)
    adjoint_states(Phi, Z[:, 0].copy(), 0, 1.0, np.empty((3, 2)))
    adjoint_general(Phi, Z.copy(), np.empty((3, 2)))


# ---- the modal gradient (the fast path's recurrences, differentiated) ------------------------------------
from tmd_bayes.physics import _kernels as _kern  # noqa: E402
from tmd_bayes.physics import _secular as _sec  # noqa: E402

_jit = numba.njit(cache=True, nogil=True, error_model="numpy")
_jit_sum = numba.njit(cache=True, nogil=True, error_model="numpy", fastmath={"reassoc", "contract"})


@_jit
def rk4_scalar_map_d(x, h, substeps):  # pragma: no cover - compiled
    """d/dl of :func:`tmd_bayes.physics._kernels.rk4_scalar_map` (x = h l): (dmu, dg0, dg1) per unit of l,
    forward-mode through the same polynomials and the same substep composition."""
    P = 1.0 + x * (1.0 + x * (0.5 + x * (1.0 / 6.0 + x / 24.0)))
    dP = 1.0 + x * (1.0 + x * (0.5 + x / 6.0))
    k2a = x / 2.0
    k3a = x / 2.0 * k2a
    k4a = x * k3a
    ca = h / 6.0 * (1.0 + 2.0 * k2a + 2.0 * k3a + k4a)
    dca = h / 6.0 * (1.0 + x + 0.75 * x * x)
    k3m = x / 2.0 + 1.0
    k4m = x * k3m
    cm = h / 6.0 * (2.0 + 2.0 * k3m + k4m)
    dcm = h / 6.0 * (2.0 + x)
    cb = h / 6.0 + 0j
    mu = 1.0 + 0j
    g0 = 0j
    g1 = 0j
    dmu = 0j
    dg0 = 0j
    dg1 = 0j
    for j in range(substeps):
        fa = j / substeps
        fm = (j + 0.5) / substeps
        fb = (j + 1.0) / substeps
        dmu = dP * mu + P * dmu
        mu = P * mu
        dg0 = dP * g0 + P * dg0 + dca * (1.0 - fa) + dcm * (1.0 - fm)
        dg1 = dP * g1 + P * dg1 + dca * fa + dcm * fm
        g0 = P * g0 + ca * (1.0 - fa) + cm * (1.0 - fm) + cb * (1.0 - fb)
        g1 = P * g1 + ca * fa + cm * fm + cb * fb
    return dmu * h, dg0 * h, dg1 * h


@_jit_sum
def modal_adjoint(coef, nm, u, gb, out):  # pragma: no cover - compiled
    """The adjoint sweep of the modal recurrences w[t+1] = mu w[t] + c u[t] (coef as ``modal_coef``) for
    the output sensitivity gb[t] = d log L / d y[t], y[t] = Re sum w[t] + ...: per mode, backwards,
    p[t] = gb[t] + mu p[t+1] and its mu-derivative q[t] = p[t+1] + mu q[t+1], accumulating
    P0 = sum_t p[t+1] u[t] (= sum_t gb[t] dw[t]/dc) and Q0 = sum_t q[t+1] u[t] (= c-free part of d/dmu).
    Fills out (8, nm): P0, Q0, p[0], q[0] (real, imaginary parts). Vectorised over modes (padded)."""
    npad = ((nm + _kern.MODE_PAD - 1) // _kern.MODE_PAD) * _kern.MODE_PAD
    mr = np.zeros(npad)
    mi = np.zeros(npad)
    pr = np.zeros(npad)
    pi = np.zeros(npad)
    qr = np.zeros(npad)
    qi = np.zeros(npad)
    Ar = np.zeros(npad)
    Ai = np.zeros(npad)
    Br = np.zeros(npad)
    Bi = np.zeros(npad)
    for k in range(nm):
        mr[k] = coef[0, k]
        mi[k] = coef[1, k]
    N = u.size
    gl = gb[N - 1]
    for k in range(npad):
        pr[k] = gl
    t = N - 2
    # four steps per pass over the modes (each mode's state stays in registers between them)
    while t >= 3:
        ua = u[t]
        ub = u[t - 1]
        uc = u[t - 2]
        ud = u[t - 3]
        ga = gb[t]
        gbb = gb[t - 1]
        gc = gb[t - 2]
        gd = gb[t - 3]
        for k in range(npad):
            m_r = mr[k]
            m_i = mi[k]
            p_r = pr[k]
            p_i = pi[k]
            q_r = qr[k]
            q_i = qi[k]
            a_r = Ar[k] + p_r * ua
            a_i = Ai[k] + p_i * ua
            b_r = Br[k] + q_r * ua
            b_i = Bi[k] + q_i * ua
            x_r = m_r * q_r - m_i * q_i + p_r
            q_i = m_r * q_i + m_i * q_r + p_i
            q_r = x_r
            x_r = m_r * p_r - m_i * p_i + ga
            p_i = m_r * p_i + m_i * p_r
            p_r = x_r
            a_r += p_r * ub
            a_i += p_i * ub
            b_r += q_r * ub
            b_i += q_i * ub
            x_r = m_r * q_r - m_i * q_i + p_r
            q_i = m_r * q_i + m_i * q_r + p_i
            q_r = x_r
            x_r = m_r * p_r - m_i * p_i + gbb
            p_i = m_r * p_i + m_i * p_r
            p_r = x_r
            a_r += p_r * uc
            a_i += p_i * uc
            b_r += q_r * uc
            b_i += q_i * uc
            x_r = m_r * q_r - m_i * q_i + p_r
            q_i = m_r * q_i + m_i * q_r + p_i
            q_r = x_r
            x_r = m_r * p_r - m_i * p_i + gc
            p_i = m_r * p_i + m_i * p_r
            p_r = x_r
            a_r += p_r * ud
            a_i += p_i * ud
            b_r += q_r * ud
            b_i += q_i * ud
            x_r = m_r * q_r - m_i * q_i + p_r
            q_i = m_r * q_i + m_i * q_r + p_i
            q_r = x_r
            x_r = m_r * p_r - m_i * p_i + gd
            p_i = m_r * p_i + m_i * p_r
            p_r = x_r
            Ar[k] = a_r
            Ai[k] = a_i
            Br[k] = b_r
            Bi[k] = b_i
            pr[k] = p_r
            pi[k] = p_i
            qr[k] = q_r
            qi[k] = q_i
        t -= 4
    while t >= 0:
        ut = u[t]
        g = gb[t]
        for k in range(npad):
            m_r = mr[k]
            m_i = mi[k]
            p_r = pr[k]
            p_i = pi[k]
            q_r = qr[k]
            q_i = qi[k]
            Ar[k] += p_r * ut
            Ai[k] += p_i * ut
            Br[k] += q_r * ut
            Bi[k] += q_i * ut
            qr[k] = m_r * q_r - m_i * q_i + p_r
            qi[k] = m_r * q_i + m_i * q_r + p_i
            pr[k] = m_r * p_r - m_i * p_i + g
            pi[k] = m_r * p_i + m_i * p_r
        t -= 1
    for k in range(nm):
        out[0, k] = Ar[k]
        out[1, k] = Ai[k]
        out[2, k] = Br[k]
        out[3, k] = Bi[k]
        out[4, k] = pr[k]
        out[5, k] = pi[k]
        out[6, k] = qr[k]
        out[7, k] = qi[k]


@_jit
def modal_chain(coef, nm, adj, Gu, u0, lam, resid, orow, h, substeps, weight, abar_l, abar_R):  # pragma: no cover
    """Chain rule from the recurrences' coefficients to each mode's eigenvalue and residue.

    With w[0] = beta = -b u0, w[t+1] = mu w[t] + c u[t], y[t] = Re sum_i w_i[t] + (sum_i Re b_i) u[t], and the
    adjoint sums of :func:`modal_adjoint`: d logL = Re sum_i (A_mu dmu + A_c dc + A_b db), A_mu = c Q0 + beta q0,
    A_c = P0, A_b = Gu - u0 p0 (Gu = sum_t gb[t] u[t]). The coefficients are b = wt R g1, c = mu b + wt R g0
    with (mu, g0, g1) the scalar RK4 map at h l (:func:`rk4_scalar_map_d`): adds weight * dlogL/dl_i to
    abar_l[i] and weight * dlogL/dR_i to abar_R[i] (holomorphic: d logL = Re sum (abar_l dl + abar_R dR))."""
    for i in range(nm):
        li, R, wt = _kern._mode_residue(lam, resid, orow, i)
        mu, g0, g1 = _kern.rk4_scalar_map(h * li, h, substeps)
        dmu, dg0, dg1 = rk4_scalar_map_d(h * li, h, substeps)
        c = complex(coef[2, i], coef[3, i])
        b = complex(coef[4, i], coef[5, i])
        P0 = complex(adj[0, i], adj[1, i])
        Q0 = complex(adj[2, i], adj[3, i])
        p0 = complex(adj[4, i], adj[5, i])
        q0 = complex(adj[6, i], adj[7, i])
        beta = -b * u0
        a_mu = c * Q0 + beta * q0 + P0 * b
        a_b = P0 * mu + Gu - u0 * p0
        abar_R[i] += weight * wt * (a_b * g1 + P0 * g0)
        abar_l[i] += weight * (a_mu * dmu + wt * R * (a_b * dg1 + P0 * dg0))


@_jit
def modal_grad(bare, mf, md, kk, cc, hs, U, off, substeps, factors, tol, grad, ss, rho):  # pragma: no cover
    """Log-likelihood terms and the exact gradient of their weighted sum through the modal path, for one
    damper (SI) and the records U[off[r]:off[r+1]] at steps hs[r] (one record: the likelihood; several: a
    suite sharing the eigen-solve). log L = sum_r factors[r] sum_t y_r[t]^2.

    Returns fail (a FAIL_* code: nonzero = the modal path gave up, nothing else valid). Otherwise ss[r] gets
    sum_t y_r[t]^2 (0 where RK4 is unstable at record r's step), rho[r] the RK4 spectral radius at that step
    and, when every record is stable, grad (3,) d log L / d(md, kk, cc) in SI.
    """
    lam_b = bare[0]
    W = bare[1]
    n = lam_b.size
    nrec = hs.size
    for t in range(3):
        grad[t] = 0.0
    if n == 0:
        return _kern.FAIL_NO_BARE_MODES
    m = n + 2
    lam = np.empty(m, dtype=np.complex128)
    resid = np.empty((W.shape[0] - 2, m), dtype=np.complex128)
    anc = np.empty(m, dtype=np.int64)
    cen = np.empty(m, dtype=np.complex128)
    dl = np.empty(m, dtype=np.complex128)
    count, fl, _ = _sec.eigen_anchored(lam_b, W, bare[2], bare[3], bare[4], bare[5], mf, md, kk, cc, lam, resid,
                                       anc, cen, dl)
    if fl == _sec.NOT_CONVERGED:
        return _kern.FAIL_NOT_CONVERGED
    if fl == _sec.IDENTITY:
        return _kern.FAIL_EIGEN_IDENTITY
    if fl != _sec.OK:
        return _kern.FAIL_NONFINITE
    unstable = False
    for r in range(nrec):
        rr = _kern.rk4_radius(lam, count, hs[r], substeps)
        if not np.isfinite(rr):
            return _kern.FAIL_NONFINITE
        rho[r] = rr
        ss[r] = 0.0
        if rr > 1.0:
            unstable = True
    if unstable:
        return _kern.FAIL_NONE
    fl = _kern.modal_checks(lam, resid, count, 0, tol)
    if fl != _kern.FAIL_NONE:
        return fl
    coef = np.empty((6, m))
    adj = np.empty((8, m))
    abar_l = np.zeros(count, dtype=np.complex128)
    abar_R = np.zeros(count, dtype=np.complex128)
    for r in range(nrec):
        u = U[off[r]:off[r + 1]]
        N = u.size
        y = np.empty(N)
        _kern.modal_coef(lam, resid, count, 0, hs[r], substeps, coef)
        s = _kern.modal_run(coef, count, u, y, True)
        ss[r] = s
        if not np.isfinite(s):
            return _kern.FAIL_NONE
        f2 = 2.0 * factors[r]
        Gu = 0.0
        for t in range(N):
            y[t] *= f2
            Gu += y[t] * u[t]
        modal_adjoint(coef, count, u, y, adj)
        modal_chain(coef, count, adj, Gu, u[0], lam, resid, 0, hs[r], substeps, 1.0, abar_l, abar_R)
    dlam = np.empty((count, 3), dtype=np.complex128)
    dres = np.empty((W.shape[0] - 2, count, 3), dtype=np.complex128)
    _sec.root_derivatives(lam_b, W, bare[2], bare[3], bare[4], bare[5], md, kk, cc, lam, anc, dl, count, dlam, dres)
    for i in range(count):
        for t in range(3):
            grad[t] += (abar_l[i] * dlam[i, t] + abar_R[i] * dres[0, i, t]).real
    return _kern.FAIL_NONE
