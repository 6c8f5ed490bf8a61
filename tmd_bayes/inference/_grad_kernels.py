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
        s = _kern.modal_run(coef, count, u, y, np.bool_(True))  # not a literal: the fast path's compiled signature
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


# ---- the modal gradient of any objective's output rows ---------------------------------------------------
from tmd_bayes.physics import _output_kernels as _okern  # noqa: E402


@_jit_sum
def outputs_forward(coef, nm, A, Bm, e, sA, sB, stroke, u, G, MW):  # pragma: no cover - compiled
    """The forward sweep of :func:`tmd_bayes.physics._output_kernels.modal_outputs_run` (same recurrences,
    rows y_r[t] = sum_k (A_rk Re w_k[t] + Bm_rk Im w_k[t]) + e_r u[t]), also keeping the log-likelihood's
    output sensitivities G (R, N) = -y (log L = -sum y^2 / 2) and MW (2, R, nm): sum_t G_r[t] w_k[t] (real,
    imaginary parts). Returns (sum of squares, peak stroke)."""
    R = A.shape[0]
    npad, mr, mi, cr, ci, zr, zi = _kern.padded_modes(coef, nm, u[0])
    K2 = 2 * npad
    RR = R + 1 if stroke else R
    M = np.zeros((RR, K2))
    for k in range(nm):
        for r in range(R):
            M[r, k] = A[r, k]
            M[r, npad + k] = Bm[r, k]
        if stroke:
            M[R, k] = sA[k]
            M[R, npad + k] = sB[k]
    N = u.size
    TB = _okern.OUT_BLOCK
    ZT = np.zeros((K2, TB))
    Y = np.empty(TB)
    acc = np.zeros((R, K2))
    ss = 0.0
    peak = 0.0
    t0 = 0
    while t0 < N:
        T = min(TB, N - t0)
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
            for k in range(K2):
                m0 = M[r, k]
                for j in range(T):
                    Y[j] += m0 * ZT[k, j]
            if r < R:
                s = 0.0
                for j in range(T):
                    s += Y[j] * Y[j]
                    G[r, t0 + j] = -Y[j]
                ss += s
                for k in range(K2):
                    a = 0.0
                    for j in range(T):
                        a -= Y[j] * ZT[k, j]
                    acc[r, k] += a
            else:
                for j in range(T):
                    s = abs(Y[j])
                    if s > peak or not s == s:
                        peak = s
        t0 += T
    for r in range(R):
        for k in range(nm):
            MW[0, r, k] = acc[r, k]
            MW[1, r, k] = acc[r, npad + k]
    return ss, peak


@_jit_sum
def outputs_adjoint(coef, nm, A, Bm, G, u, out):  # pragma: no cover - compiled
    """:func:`modal_adjoint` for output rows: the input of mode k's adjoint is the complex
    gamma_k[t] = sum_r G_r[t] (A_rk - i Bm_rk) (so that sum_r G_r dy_r = Re sum_k gamma_k dw_k + ...), formed a
    block of samples at a time. Fills out (8, nm) as :func:`modal_adjoint`."""
    R = A.shape[0]
    npad = ((nm + _kern.MODE_PAD - 1) // _kern.MODE_PAD) * _kern.MODE_PAD
    mr = np.zeros(npad)
    mi = np.zeros(npad)
    for k in range(nm):
        mr[k] = coef[0, k]
        mi[k] = coef[1, k]
    Ac = np.zeros((R, npad))
    Bc = np.zeros((R, npad))
    for r in range(R):
        for k in range(nm):
            Ac[r, k] = A[r, k]
            Bc[r, k] = -Bm[r, k]
    pr = np.zeros(npad)
    pi = np.zeros(npad)
    qr = np.zeros(npad)
    qi = np.zeros(npad)
    Sr = np.zeros(npad)
    Si = np.zeros(npad)
    Tr = np.zeros(npad)
    Ti = np.zeros(npad)
    N = u.size
    TB = _okern.OUT_BLOCK
    GR = np.zeros((TB, npad))
    GI = np.zeros((TB, npad))
    t1 = N
    while t1 > 0:
        t0 = max(0, t1 - TB)
        T = t1 - t0
        for j in range(T):
            for k in range(npad):
                GR[j, k] = 0.0
                GI[j, k] = 0.0
        for r in range(R):
            for j in range(T):
                g = G[r, t0 + j]
                for k in range(npad):
                    GR[j, k] += g * Ac[r, k]
                    GI[j, k] += g * Bc[r, k]
        for j in range(T - 1, -1, -1):
            ut = u[t0 + j]
            for k in range(npad):
                m_r = mr[k]
                m_i = mi[k]
                p_r = pr[k]
                p_i = pi[k]
                q_r = qr[k]
                q_i = qi[k]
                Sr[k] += p_r * ut
                Si[k] += p_i * ut
                Tr[k] += q_r * ut
                Ti[k] += q_i * ut
                qr[k] = m_r * q_r - m_i * q_i + p_r
                qi[k] = m_r * q_i + m_i * q_r + p_i
                pr[k] = m_r * p_r - m_i * p_i + GR[j, k]
                pi[k] = m_r * p_i + m_i * p_r + GI[j, k]
        t1 = t0
    for k in range(nm):
        out[0, k] = Sr[k]
        out[1, k] = Si[k]
        out[2, k] = Tr[k]
        out[3, k] = Ti[k]
        out[4, k] = pr[k]
        out[5, k] = pi[k]
        out[6, k] = qr[k]
        out[7, k] = qi[k]


@_jit
def outputs_grad(bare, mf, md, kk, cc, h, substeps, E0, E1, E2, D, rf, tol, stroke, u, grad, res):  # pragma: no cover
    """log L = -sum_t sum_r y_r[t]^2 / 2 for output rows (:class:`tmd_bayes.physics.fast_outputs.FastOutputs`'
    E0, E1, E2, D, rf) and its exact gradient d log L / d(md, kk, cc) (SI) into grad, through the modal path.

    Returns fail (FAIL_*; nonzero: the modal path gave up). res gets (sum of squares, peak stroke, RK4 radius);
    the sums are 0 where RK4 is unstable (radius > 1).

    Chain rule: with unit-input modes (c = mu g1 + g0, w[0] = -g1 u0) and per-row coefficients
    cr_rk = sum_j X_jk kappa_rj(l_k), kappa = E0 + l E1 + l^2 E2 (X_jk the residue of floor column j, the
    damper's X_f k/(k + md l^2)), y_r = Re sum_k wt cr_rk (w_k + g1_k u) + D_r u; the adjoint of w_k is driven by
    gamma_k = wt sum_r G_r cr_rk (:func:`outputs_adjoint`), the cr by MW + g1 sum_t G u (:func:`outputs_forward`).
    """
    lam_b = bare[0]
    W = bare[1]
    n = lam_b.size
    for t in range(3):
        grad[t] = 0.0
    res[0] = 0.0
    res[1] = 0.0
    res[2] = -1.0
    if n == 0:
        return _kern.FAIL_NO_BARE_MODES
    m = n + 2
    nf = W.shape[0] - 2
    lam = np.empty(m, dtype=np.complex128)
    resid = np.empty((nf, m), dtype=np.complex128)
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
    rho = _kern.rk4_radius(lam, count, h, substeps)
    if not np.isfinite(rho):
        return _kern.FAIL_NONFINITE
    res[2] = rho
    if rho > 1.0:
        return _kern.FAIL_NONE
    if not _kern.distinct_neighbours(lam, count, tol[0]):
        return _kern.FAIL_CLOSE_EIGENVALUES
    R = E0.shape[0]
    ncol = E0.shape[1]
    has_d = ncol > nf
    coef = np.empty((6, m))
    A = np.empty((R, m))
    Bm = np.empty((R, m))
    e = np.empty(R + 1)
    sA = np.zeros(m)
    sB = np.zeros(m)
    fl = _okern.modal_outputs_coef(lam, resid, count, md, kk, cc, h, substeps, E0, E1, E2, D, rf, tol, coef, A, Bm,
                                   e, sA, sB)
    if fl != _kern.FAIL_NONE:
        return fl
    N = u.size
    G = np.empty((R, N))
    MW = np.empty((2, R, count))
    ss, peak = outputs_forward(coef, count, A, Bm, e, sA, sB, stroke, u, G, MW)
    res[0] = ss
    res[1] = peak
    if not np.isfinite(ss):
        return _kern.FAIL_NONE
    Gu = np.zeros(R)
    for r in range(R):
        s = 0.0
        for t in range(N):
            s += G[r, t] * u[t]
        Gu[r] = s
    adj = np.empty((8, m))
    outputs_adjoint(coef, count, A, Bm, G, u, adj)
    dlam = np.empty((count, 3), dtype=np.complex128)
    dres = np.empty((nf, count, 3), dtype=np.complex128)
    _sec.root_derivatives(lam_b, W, bare[2], bare[3], bare[4], bare[5], md, kk, cc, lam, anc, dl, count, dlam, dres)
    X = np.empty(ncol, dtype=np.complex128)
    aX = np.empty(ncol, dtype=np.complex128)
    u0 = u[0]
    for i in range(count):
        li = lam[i]
        real = li.imag == 0.0
        wt = 1.0 if real else 2.0
        for j in range(nf):
            X[j] = resid[j, i]
            if real:
                X[j] = complex(X[j].real, 0.0)
        kl = cc * li + kk
        den = kl + md * li * li
        rq = kl / den
        if has_d:
            X[nf] = X[rf] * rq
        mu, g0, g1 = _kern.rk4_scalar_map(h * li, h, substeps)
        dmu, dg0, dg1 = rk4_scalar_map_d(h * li, h, substeps)
        c = complex(coef[2, i], coef[3, i])
        P0 = complex(adj[0, i], adj[1, i])
        Q0 = complex(adj[2, i], adj[3, i])
        p0 = complex(adj[4, i], adj[5, i])
        q0 = complex(adj[6, i], adj[7, i])
        beta = -g1 * u0
        a_mu = c * Q0 + beta * q0 + P0 * g1
        a_g1 = P0 * mu - u0 * p0
        a_l = 0j
        for j in range(ncol):
            aX[j] = 0j
        l2 = li * li
        for r in range(R):
            cr = 0j
            crl = 0j
            for j in range(ncol):
                cr += X[j] * (E0[r, j] + li * E1[r, j] + l2 * E2[r, j])
                crl += X[j] * (E1[r, j] + 2.0 * li * E2[r, j])
            a_g1 += wt * cr * Gu[r]
            acr = wt * (complex(MW[0, r, i], MW[1, r, i]) + g1 * Gu[r])
            a_l += acr * crl
            for j in range(ncol):
                aX[j] += acr * (E0[r, j] + li * E1[r, j] + l2 * E2[r, j])
        a_l += a_mu * dmu + a_g1 * dg1 + P0 * dg0
        if has_d:
            # X_d = X_f rq(l, θ), rq = k / (k + md l^2), k = cc l + kk
            aX[rf] += aX[nf] * rq
            i2 = 1.0 / (den * den)
            a_l += aX[nf] * X[rf] * md * li * (cc * li - 2.0 * kl) * i2
            xf = aX[nf] * X[rf]
            grad[0] += (xf * (-kl * l2 * i2)).real
            grad[1] += (xf * (md * l2 * i2)).real
            grad[2] += (xf * (md * l2 * li * i2)).real
        for t in range(3):
            gt = a_l * dlam[i, t]
            for j in range(nf):
                gt += aX[j] * dres[j, i, t]
            grad[t] += gt.real
    return _kern.FAIL_NONE


# ---- the tridiagonal adjoint (where the modal path gives up): O(n) per step, no dense map, no BLAS ----------
# The forward pass is the fallback's own loop (:func:`tmd_bayes.physics._kernels.tridiag_rk4`, the same
# arithmetic), keeping the state at the start of every RK4 step; the reverse pass recomputes a step's four
# stage states from it and runs the transposed stages backwards. The damper's parameters enter only its link
# force fd = kk (x_d - x_f) + cc (v_d - v_f) and the damper's acceleration -fd / md, so their adjoints are
# sums over the stages of every step of a few products at floor f and at the damper.


@_jit
def _accel_adjoint(minv, k, c, f, mdinv, kk, cc, XS, VS, s, FD, ab, sb, xb, vb, pb):
    """Adjoint of :func:`tmd_bayes.physics._kernels.accel_multi` (K dampers, damper a on floor f[a], DOF n + a)
    at the stage state XS[s], VS[s] (FD[s] its link forces; whole arrays and an index, not row views, which
    cost more than the work at 10 floors): for the acceleration's adjoint ab (n+K,), adds its pull-back to xb,
    vb (n+K,) and to pb (K, 3) = per damper (md, kk, cc); minv, mdinv the reciprocal masses; sb (n+1,)
    scratch."""
    n = minv.size
    sb[0] = -ab[0] * minv[0]
    for i in range(1, n):
        sb[i] = ab[i - 1] * minv[i - 1] - ab[i] * minv[i]
    # st[i] = k_i (xs_i - xs_{i-1}) + c_i (vs_i - vs_{i-1}), xs_{-1} = 0 (st[n] = 0 has no adjoint)
    for i in range(n - 1):
        xb[i] += k[i] * sb[i] - k[i + 1] * sb[i + 1]
        vb[i] += c[i] * sb[i] - c[i + 1] * sb[i + 1]
    xb[n - 1] += k[n - 1] * sb[n - 1]
    vb[n - 1] += c[n - 1] * sb[n - 1]
    for a in range(mdinv.size):
        fa = f[a]
        q = n + a
        fdb = ab[fa] * minv[fa] - ab[q] * mdinv[a]
        pb[a, 0] += ab[q] * FD[s, a] * (mdinv[a] * mdinv[a])
        pb[a, 1] += fdb * (XS[s, q] - XS[s, fa])
        pb[a, 2] += fdb * (VS[s, q] - VS[s, fa])
        xb[q] += kk[a] * fdb
        xb[fa] -= kk[a] * fdb
        vb[q] += cc[a] * fdb
        vb[fa] -= cc[a] * fdb


@_jit
def _accel_row(m, k, c, f, md, kk, cc, XS, VS, s, ug, st, KV, FD):
    """:func:`tmd_bayes.physics._kernels.accel_multi` (the same arithmetic) on row s of the stage arrays."""
    n = m.size
    st[0] = k[0] * XS[s, 0] + c[0] * VS[s, 0]
    for i in range(1, n):
        st[i] = k[i] * (XS[s, i] - XS[s, i - 1]) + c[i] * (VS[s, i] - VS[s, i - 1])
    st[n] = 0.0
    for a in range(md.size):
        FD[s, a] = kk[a] * (XS[s, n + a] - XS[s, f[a]]) + cc[a] * (VS[s, n + a] - VS[s, f[a]])
    for i in range(n):
        KV[s, i] = (st[i + 1] - st[i]) / m[i] - ug
    for a in range(md.size):
        KV[s, f[a]] += FD[s, a] / m[f[a]]
        KV[s, n + a] = -FD[s, a] / md[a] - ug


@_jit
def tridiag_grad(m, k, c, f, md, kk, cc, dt, substeps, u, factor, grad):
    """:func:`tridiag_grad_multi` with one damper (f int, md, kk, cc floats, grad (3,)): sum_t y[t]^2 of the
    fallback's RK4 (:func:`tmd_bayes.physics._kernels.tridiag_rk4`, the same arithmetic) and the gradient of
    factor * sum_t y[t]^2 in SI added into grad."""
    g = np.zeros((1, 3))
    ss = tridiag_grad_multi(m, k, c, np.array([f]), np.array([md]), np.array([kk]), np.array([cc]), dt, substeps,
                            u, factor, g)
    for j in range(3):
        grad[j] += g[0, j]
    return ss


@_jit
def tridiag_grad_multi(m, k, c, f, md, kk, cc, dt, substeps, u, factor, grad):
    """sum_t y[t]^2 of the K-damper fallback loop (:func:`tmd_bayes.physics._kernels.tridiag_rk4_multi`;
    f, md, kk, cc (K,), SI, f 0-based) and the exact gradient of factor * sum_t y[t]^2 with respect to each
    damper's (md, kk, cc), added into grad (K, 3). y[t] is the top floor's displacement at sample t. O(n + K)
    per step forward and back; the state at the start of every step is kept ((N - 1) substeps + 1 rows of
    2 (n + K) numbers)."""
    n = m.size
    K = md.size
    d = n + K
    h = dt / substeps
    N = u.size
    X = np.zeros(((N - 1) * substeps + 1, d))
    V = np.zeros(((N - 1) * substeps + 1, d))
    y = np.empty(N)
    ss = _kern.tridiag_rk4_multi(m, k, c, f, md, kk, cc, dt, substeps, u, y, True, X, V)
    if not np.isfinite(ss):
        return ss
    seed = np.empty(N)
    for t in range(N):
        seed[t] = 2.0 * factor * y[t]
    _tridiag_adjoint(m, k, c, f, md, kk, cc, dt, substeps, u, X, V, seed, grad)
    return ss


@_jit
def tridiag_linear_grad(m, k, c, f, md, kk, cc, dt, substeps, u, seed, grad):
    """The gradient of the linear functional sum_t seed[t] y[t] of the K-damper loop's top-floor displacement
    under input u (:func:`tridiag_grad_multi`'s adjoint with the seed given), added into grad (K, 3); returns
    y (the hybrid gradient's kernel runs, :mod:`tmd_bayes.physics.hybrid`)."""
    n = m.size
    d = n + md.size
    N = u.size
    X = np.zeros(((N - 1) * substeps + 1, d))
    V = np.zeros(((N - 1) * substeps + 1, d))
    y = np.empty(N)
    _kern.tridiag_rk4_multi(m, k, c, f, md, kk, cc, dt, substeps, u, y, True, X, V)
    _tridiag_adjoint(m, k, c, f, md, kk, cc, dt, substeps, u, X, V, seed, grad)
    return y


@_jit
def _tridiag_adjoint(m, k, c, f, md, kk, cc, dt, substeps, u, X, V, seed, grad):
    """The backward pass of :func:`tridiag_grad_multi` from the kept states X, V and the output adjoint
    seed[t] = d(functional)/d y[t] (t >= 1)."""
    n = m.size
    K = md.size
    d = n + K
    h = dt / substeps
    N = u.size
    xs = np.empty((4, d))
    vs = np.empty((4, d))
    kv = np.empty((4, d))
    fds = np.empty((4, K))
    st = np.empty(n + 1)
    wts = np.array([1.0, 2.0, 2.0, 1.0])
    a = np.array([0.5 * h, 0.5 * h, h])   # stage s + 1's state is x + a[s] * (stage s's derivative)
    xb = np.zeros(d)   # adjoint of the state at the end of the current step
    vb = np.zeros(d)
    Kb = np.empty(d)   # adjoint of the stage acceleration kv_s
    Vb = np.empty(d)   # adjoint of the stage velocity vs_s
    Xb = np.empty(d)   # adjoint of the stage displacement xs_s
    Xn = np.zeros(d)   # the same of the stage after
    Vn = np.zeros(d)
    SX = np.empty(d)
    SV = np.empty(d)
    sb = np.empty(n + 1)
    pb = np.zeros((K, 3))
    minv = 1.0 / m
    mdinv = 1.0 / md
    for t in range(N - 2, -1, -1):
        xb[n - 1] += seed[t + 1]
        u0 = u[t]
        du = u[t + 1] - u[t]
        for j in range(substeps - 1, -1, -1):
            r = t * substeps + j
            # recompute the step's four stage states (the forward loop's arithmetic)
            for q in range(d):
                xs[0, q] = X[r, q]
                vs[0, q] = V[r, q]
            for stage in range(4):
                if stage == 0:
                    fr = j / substeps
                elif stage == 3:
                    fr = (j + 1.0) / substeps
                else:
                    fr = (j + 0.5) / substeps
                _accel_row(m, k, c, f, md, kk, cc, xs, vs, stage, u0 + fr * du, st, kv, fds)
                if stage < 3:
                    a2 = a[stage]
                    for q in range(d):
                        xs[stage + 1, q] = X[r, q] + a2 * vs[stage, q]
                        vs[stage + 1, q] = V[r, q] + a2 * kv[stage, q]
            # the transposed stages, last first. The step's start state enters every stage state
            # (xs_s = x + a vs_(s-1), vs_s = v + a kv_(s-1)) and the update (x' = x + sum w_s vs_s, v' likewise)
            for q in range(d):
                SX[q] = 0.0
                SV[q] = 0.0
            for stage in range(3, -1, -1):
                ws = h / 6.0 * wts[stage]
                for q in range(d):
                    Kb[q] = ws * vb[q]
                    Vb[q] = ws * xb[q]
                    Xb[q] = 0.0
                if stage < 3:
                    a2 = a[stage]
                    for q in range(d):
                        Kb[q] += a2 * Vn[q]
                        Vb[q] += a2 * Xn[q]
                _accel_adjoint(minv, k, c, f, mdinv, kk, cc, xs, vs, stage, fds, Kb, sb, Xb, Vb, pb)
                for q in range(d):
                    Xn[q] = Xb[q]
                    Vn[q] = Vb[q]
                    SX[q] += Xb[q]
                    SV[q] += Vb[q]
            for q in range(d):
                xb[q] += SX[q]
                vb[q] += SV[q]
    for a_ in range(K):
        for j in range(3):
            grad[a_, j] += pb[a_, j]


@_jit_sum
def cross_correlation(r, u, J, w):  # pragma: no cover - compiled
    """w[j] = sum_(s >= 1) r[s + j] u[s] for j < J (the hybrid kernel's adjoint: the convolution's transpose)."""
    N = u.size
    for j in range(J):
        acc = 0.0
        for s in range(1, N - j):
            acc += r[s + j] * u[s]
        w[j] = acc
