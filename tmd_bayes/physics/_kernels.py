"""Compiled (numba) kernels of the fast RK4 likelihood; see :mod:`tmd_bayes.physics.fast` for the method.

Everything here is serial (no ``parallel=True``: forked PyMC workers abort with it), ``cache=True`` and
``nogil=True`` (the batch API may run two chunks on two threads).

The modal path's eigen-solver is :mod:`tmd_bayes.physics._secular` (the damper's secular equation on the
bare building's modes); here are the RK4 modal coefficients and recurrences, the O(n)-per-step tridiagonal
RK4 loop that is the fallback, the dense RK4 map (``engine="dense"`` and the adjoint's forward pass), and the
compact Aberth iteration on det T(l) (:func:`eigenvalues`), kept for the fallback's stability test.

Layout of the building array ``bld`` of :func:`eigenvalues` (shape (7, n), SI, mass-scaled coordinates
x~ = M^(1/2) x):

* row 0  ``kd``: diagonal of K~ = M^-1/2 K M^-1/2, 1/s^2
* row 1  ``cd``: diagonal of C~, 1/s
* row 2  ``ko``: K~[j, j-1] (entry 0 unused), 1/s^2
* row 3  ``co``: C~[j, j-1] (entry 0 unused), 1/s
* row 4  ``sq``: sqrt(m_j), sqrt(kg)
* row 5  ``kr``: row sums of |K~| (for the residual scale), 1/s^2
* row 6  ``cr``: row sums of |C~|, 1/s

The damper (mass md, stiffness kk, damping cc, SI) hangs from floor ``f`` (0-based). In scaled coordinates
its diagonal entry is T_dd(l) = l^2 + (cc/md) l + kk/md, its coupling T_fd(l) = -(cc l + kk)/sqrt(m_f md),
and it adds (cc l + kk)/m_f to T_ff(l). Eliminating the damper first (a leaf of the tree) and then
floors 1..n gives the LDL^T pivots r_d, r_1..r_n of T(l) = l^2 I + l C~ + K~, det T = r_d prod r_j.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from tmd_bayes.physics import _secular as sec
from tmd_bayes.physics import _spin as spin

# error_model="numpy": a division by zero gives inf/nan (caught by the finiteness checks), never raises
_jit = njit(cache=True, nogil=True, error_model="numpy")
# the recurrences: reassociation lets the sum over modes vectorise (rounding-level differences only; no
# 'nnan'/'ninf' flags, so non-finite results stay detectable)
_jit_sum = njit(cache=True, nogil=True, error_model="numpy", fastmath={"reassoc", "contract"})

# failure codes of the modal path (0 = fine); the caller falls back to the tridiagonal RK4 loop
FAIL_NONE = 0
FAIL_NOT_CONVERGED = 1
FAIL_CLOSE_EIGENVALUES = 2
FAIL_NO_BARE_MODES = 3
FAIL_CONJUGATE_PAIRS = 4
FAIL_MODAL_IDENTITY = 5
FAIL_NONFINITE = 6
FAIL_EIGEN_IDENTITY = 7
FAIL_HYBRID_TAIL = 8  # the hybrid path's high-mode kernel had not decayed (tmd_bayes.physics.hybrid)
FAIL_NAMES = {FAIL_NONE: "none", FAIL_NOT_CONVERGED: "eigen-iteration did not converge",
              FAIL_CLOSE_EIGENVALUES: "nearly repeated eigenvalues",
              FAIL_NO_BARE_MODES: "no usable bare modes (overdamped or ill-conditioned)",
              FAIL_CONJUGATE_PAIRS: "eigenvalues not in conjugate pairs",
              FAIL_MODAL_IDENTITY: "modal basis ill-conditioned",
              FAIL_NONFINITE: "non-finite eigen-solution",
              FAIL_EIGEN_IDENTITY: "trace/determinant identity of the eigenvalues fails",
              FAIL_HYBRID_TAIL: "hybrid path: the high modes' kernel had not decayed"}

# status codes, the same numbers as tmd_bayes.inference.likelihood
ST_OK = 0
ST_OUT_OF_SUPPORT = 1
ST_UNSTABLE = 2
ST_NONFINITE = 3

MAXIT = 60
CONV_TOL = 1e-13       # relative Aberth correction below which a root is final (compact solver)

#: the modal recurrences run on mode arrays padded with zero modes to a multiple of this (the vector width
#: of the loop over modes: no scalar remainder)
MODE_PAD = 4

#: the modal path's acceptance tests, passed to the kernels as ``tol`` (index: meaning)
#: 0 SEP: nearly repeated eigenvalues, |l_i - l_k| < SEP |l_i| for neighbours in frequency order
#: 1 ID: modal identities sum R_i = 0, sum l_i R_i = -1, relative to sum |l_i^k R_i|
#: 2 GROWTH: sum |l_i R_i| allowed (the identity's value is 1): cancellation in the modal sum
DEFAULT_TOL = np.array([1e-10, 1e-9, 20.0])


# complex helpers shared with the secular solver (one definition: _secular's)
_abs2 = sec._abs2
_inv = sec._inv


@_jit
def logdet_derivative(lam, bld, f, md, kk, cc):
    """d/dl log det T(l) at the complex point ``lam`` (the Newton correction is its reciprocal)."""
    n = bld.shape[1]
    sf = bld[4, f]
    cs = cc / (sf * np.sqrt(md))
    ks = kk / (sf * np.sqrt(md))
    rd = lam * lam + (cc / md) * lam + kk / md
    rdp = 2.0 * lam + cc / md
    ird = _inv(rd)
    acc = rdp * ird
    tfd = -(cs * lam + ks)
    tfdp = -cs
    ipr = 1.0 + 0j
    prp = 0j
    for j in range(n):
        t = lam * lam + bld[1, j] * lam + bld[0, j]
        tp = 2.0 * lam + bld[1, j]
        if j == f:
            t += (cc * lam + kk) / (sf * sf) - tfd * tfd * ird
            tp += cc / (sf * sf) - (2.0 * tfd * tfdp - tfd * tfd * rdp * ird) * ird
        if j > 0:
            o = bld[3, j] * lam + bld[2, j]
            op = bld[3, j]
            t -= o * o * ipr
            tp -= (2.0 * o * op - o * o * prp * ipr) * ipr
        it = _inv(t)
        acc += tp * it
        ipr = it
        prp = tp
    return acc


@_jit
def _newton(li, bld, f, md, kk, cc):
    """1 / (d/dl log det T) at li; 0 when li is a root to the last bit (log-derivative not finite)."""
    ld = logdet_derivative(li, bld, f, md, kk, cc)
    if np.isfinite(ld.real) and np.isfinite(ld.imag):
        return _inv(ld)
    return 0j


@_jit
def aberth(lam, bld, f, md, kk, cc, maxit):
    """All 2(n+1) roots of det T(l) by the Ehrlich-Aberth iteration, in place on the start ``lam``.

    A root is final once its correction is below CONV_TOL relative (cubic convergence: it is then at the
    rounding floor). Returns the number of sweeps, or -1 when it did not converge or went non-finite.
    """
    m = lam.size
    done = np.zeros(m, dtype=np.bool_)
    for it in range(maxit):
        left = 0
        for i in range(m):
            if done[i]:
                continue
            li = lam[i]
            nw = _newton(li, bld, f, md, kk, cc)
            s = 0j
            for k in range(m):
                if k != i:
                    s += _inv(li - lam[k])
            corr = nw * _inv(1.0 - nw * s)
            new = li - corr
            rel2 = _abs2(corr) / _abs2(new)
            if not np.isfinite(rel2):
                return -1
            lam[i] = new
            if rel2 < CONV_TOL * CONV_TOL:
                done[i] = True
            else:
                left += 1
        if left == 0:
            return it + 1
    return -1


@_jit
def aberth_conjugate(up, bld, f, md, kk, cc, maxit):
    """Aberth iteration for a real polynomial whose roots are all non-real: iterates on the upper roots
    ``up`` (n+1,) only, each conjugate taking part implicitly. Returns sweeps or -1 (then the caller runs
    :func:`aberth` on all roots, e.g. when a conjugate pair must split into two real roots)."""
    m = up.size
    done = np.zeros(m, dtype=np.bool_)
    for it in range(maxit):
        left = 0
        for i in range(m):
            if done[i]:
                continue
            li = up[i]
            nw = _newton(li, bld, f, md, kk, cc)
            s = 0j
            for k in range(m):
                lk = up[k]
                s += _inv(li - lk.conjugate())
                if k != i:
                    s += _inv(li - lk)
            corr = nw * _inv(1.0 - nw * s)
            new = li - corr
            rel2 = _abs2(corr) / _abs2(new)
            if not np.isfinite(rel2) or new.imag <= 0.0:
                return -1
            up[i] = new
            if rel2 < CONV_TOL * CONV_TOL:
                done[i] = True
            else:
                left += 1
        if left == 0:
            return it + 1
    return -1


@_jit
def eigenvalues(lam_b, md, kk, cc, bld, f, lam):
    """The 2(n+1) damped eigenvalues into ``lam``: conjugate-pair iteration from the bare-building
    eigenvalues and the damper-on-fixed-base pair; full Aberth from a start nudged off conjugate
    symmetry when that fails or the damper alone is overdamped. Returns sweeps (-1: no convergence)."""
    nb = lam_b.size
    m = nb + 2
    b = cc / md
    disc = b * b - 4.0 * kk / md
    sweeps = 0
    if disc < 0.0:
        up = np.empty(m // 2, dtype=np.complex128)
        j = 0
        for i in range(nb):
            if lam_b[i].imag > 0.0 and j < m // 2 - 1:
                up[j] = lam_b[i]
                j += 1
        if j == m // 2 - 1:
            # off the damper's fixed-base root itself, where its pivot r_d vanishes
            up[j] = complex(-0.5 * b, 0.5 * np.sqrt(-disc)) * (1.0 + 1e-3j)
            sweeps = aberth_conjugate(up, bld, f, md, kk, cc, MAXIT)
            if sweeps > 0:
                for i in range(m // 2):
                    lam[i] = up[i]
                    lam[m // 2 + i] = up[i].conjugate()
                return sweeps
        sweeps = MAXIT if sweeps < 0 else 0
    start_values(lam_b, md, kk, cc, lam)
    s2 = aberth(lam, bld, f, md, kk, cc, MAXIT)
    return -1 if s2 < 0 else sweeps + s2


@_jit
def rk4_scalar_map(x, h, substeps):
    """RK4 over one sample interval for z' = l z + u, x = h l: returns (mu, g0, g1) with
    z[n+1] = mu z[n] + g0 u[n] + g1 u[n+1] (the scalar form of integrators.rk4_map)."""
    P = 1.0 + x * (1.0 + x * (0.5 + x * (1.0 / 6.0 + x / 24.0)))
    k2a = x / 2.0
    k3a = x / 2.0 * k2a
    k4a = x * k3a
    ca = h / 6.0 * (1.0 + 2.0 * k2a + 2.0 * k3a + k4a)
    k3m = x / 2.0 + 1.0
    k4m = x * k3m
    cm = h / 6.0 * (2.0 + 2.0 * k3m + k4m)
    cb = h / 6.0 + 0j
    mu = 1.0 + 0j
    g0 = 0j
    g1 = 0j
    for j in range(substeps):
        fa = j / substeps
        fm = (j + 0.5) / substeps
        fb = (j + 1.0) / substeps
        mu = P * mu
        g0 = P * g0 + ca * (1.0 - fa) + cm * (1.0 - fm) + cb * (1.0 - fb)
        g1 = P * g1 + ca * fa + cm * fm + cb * fb
    return mu, g0, g1


@_jit
def rk4_radius(lam, count, h, substeps):
    """RK4 spectral radius max |R(h l)|^substeps over the representative eigenvalues lam[:count] (as
    integrators.rk4_spectral_radius; no modes needed)."""
    rho = 0.0
    for i in range(count):
        x = h * lam[i]
        P = 1.0 + x * (1.0 + x * (0.5 + x * (1.0 / 6.0 + x / 24.0)))
        rho = max(rho, np.sqrt(_abs2(P)) ** substeps)
    return rho


@_jit
def _mode_residue(lam, resid, orow, i):
    """Representative mode i: (eigenvalue, residue in row ``orow``, weight): weight 2 for a conjugate pair
    (its conjugate folded in), 1 and the residue's real part for a real eigenvalue."""
    li = lam[i]
    R = resid[orow, i]
    if li.imag == 0.0:
        return li, complex(R.real, 0.0), 1.0
    return li, R, 2.0


@_jit
def distinct_neighbours(lam, count, sep):
    """True unless two neighbouring eigenvalues (lam[:count], ordered by frequency) are within ``sep``
    relative of each other."""
    for i in range(count - 1):
        if _abs2(lam[i + 1] - lam[i]) < sep * sep * _abs2(lam[i]):
            return False
    return True


@_jit
def modal_checks(lam, resid, count, orow, tol):
    """The modal path's acceptance tests that do not depend on the step (FAIL_NONE or why not): distinct
    neighbouring eigenvalues, finite residues, and the modal identities sum R_i = 0, sum l_i R_i = -1 with
    little cancellation (``tol`` as DEFAULT_TOL)."""
    ID_TOL = tol[1]
    GROWTH_TOL = tol[2]
    if not distinct_neighbours(lam, count, tol[0]):
        return FAIL_CLOSE_EIGENVALUES
    s0 = 0.0
    s1 = 0.0
    g0s = 0.0
    g1s = 0.0
    for i in range(count):
        li, R, w = _mode_residue(lam, resid, orow, i)
        if not (np.isfinite(R.real) and np.isfinite(R.imag)):
            return FAIL_NONFINITE
        s0 += w * R.real
        s1 += w * (li * R).real
        g0s += w * abs(R)
        g1s += w * abs(li * R)
    if g1s > GROWTH_TOL or abs(s0) > ID_TOL * g0s or abs(s1 + 1.0) > ID_TOL * g1s:
        return FAIL_MODAL_IDENTITY
    return FAIL_NONE


@_jit
def modal_coef(lam, resid, count, orow, h, substeps, coef):
    """RK4 modal coefficients of output row ``orow`` at step ``h`` (``substeps`` per sample) into
    coef[:, :count] (rows as in :func:`modal_setup`)."""
    for i in range(count):
        li, R, w = _mode_residue(lam, resid, orow, i)
        mu, g0, g1 = rk4_scalar_map(h * li, h, substeps)
        bb = w * R * g1
        store_mode(coef, i, mu, mu * bb + w * R * g0, bb, w == 1.0)


@_jit
def store_mode(coef, i, mu, c, b, real):
    """Column i of the modal coefficients: rows mu.re, mu.im, c.re, c.im, b.re, b.im (a real eigenvalue's
    mode keeps the real parts only)."""
    if real:
        mu = complex(mu.real, 0.0)
        c = complex(c.real, 0.0)
        b = complex(b.real, 0.0)
    coef[0, i] = mu.real
    coef[1, i] = mu.imag
    coef[2, i] = c.real
    coef[3, i] = c.imag
    coef[4, i] = b.real
    coef[5, i] = b.imag


@_jit
def padded_modes(coef, nm, u0):
    """The recurrences' arrays from coef[:, :nm], padded with zero modes to a multiple of MODE_PAD:
    (npad, mu.re, mu.im, c.re, c.im, w.re, w.im) with the state at the first sample w = -b u0."""
    npad = ((nm + MODE_PAD - 1) // MODE_PAD) * MODE_PAD
    mr = np.zeros(npad)
    mi = np.zeros(npad)
    cr = np.zeros(npad)
    ci = np.zeros(npad)
    zr = np.zeros(npad)
    zi = np.zeros(npad)
    for k in range(nm):
        mr[k] = coef[0, k]
        mi[k] = coef[1, k]
        cr[k] = coef[2, k]
        ci[k] = coef[3, k]
        zr[k] = -coef[4, k] * u0
        zi[k] = -coef[5, k] * u0
    return npad, mr, mi, cr, ci, zr, zi


@_jit
def modal_eigen(bare, mf, md, kk, cc, lam_out, resid):
    """The eigen-solve of :func:`modal_setup` (:func:`_secular.eigen` on the bare modes): (count, fail,
    sweeps), fail a FAIL_* code of the solver alone."""
    lam, W, lo, hi, H, D = bare
    if lam.size == 0:
        return 0, FAIL_NO_BARE_MODES, 0
    count, fl, sweeps = sec.eigen(lam, W, lo, hi, H, D, mf, md, kk, cc, lam_out, resid)
    if fl == sec.NOT_CONVERGED:
        return 0, FAIL_NOT_CONVERGED, sweeps
    if fl == sec.IDENTITY:
        return 0, FAIL_EIGEN_IDENTITY, sweeps
    if fl != sec.OK:
        return 0, FAIL_NONFINITE, sweeps
    return count, FAIL_NONE, sweeps


@_jit
def modal_setup(bare, mf, md, kk, cc, h, substeps, coef, tol, orow, lam_out):
    """Eigen-solve (:func:`_secular.eigen`) and RK4 modal coefficients of output row ``orow`` for one damper.

    Parameters
    ----------
    bare : tuple (lam, W, lo, hi, H, D)
        The bare building's modes and far-field data (:func:`tmd_bayes.physics.fast.bare_modes`); W has
        rows w, q and then one row per output (row ``2 + orow`` is used here).
    mf : mass of the damper's floor, kg; md, kk, cc : damper in SI.
    h : float
        RK4 step, s; substeps : RK4 steps per sample.
    coef : float array (6, n+2), output
        Rows mu.re, mu.im, c.re, c.im, b.re, b.im of the representative modes (one per conjugate pair,
        one per real eigenvalue). With w_k[0] = -b_k u[0] and w_k[t+1] = mu_k w_k[t] + c_k u[t] the
        output is y[t] = sum_k Re w_k[t] + (sum_k Re b_k) u[t] (the RK4 modal recurrence
        z[t+1] = mu z[t] + a u[t] + b u[t+1] with w = z - b u, c = mu b + a).
    tol : float array (3,)
        Acceptance tests of the modal path (see DEFAULT_TOL).
    lam_out : complex array (n+2,), output
        The representative eigenvalues (upper ones and real ones).

    Returns
    -------
    (n_modes, fail, rho, sweeps) : the used columns of ``coef``; fail code (FAIL_*); rho the RK4 spectral
    radius max |R(h l)|^substeps (-1 when the eigenvalues are not known; when rho > 1 the modes are not
    used: RK4 is unstable); the eigen-iteration's sweeps.

    The steps are :func:`modal_eigen`, :func:`rk4_radius`, :func:`modal_checks` and :func:`modal_coef`; a
    record suite runs the first and third once per θ and the others once per record step.
    """
    n = bare[0].size
    resid = np.empty((bare[1].shape[0] - 2, n + 2), dtype=np.complex128)
    count, fail, sweeps = modal_eigen(bare, mf, md, kk, cc, lam_out, resid)
    if fail != FAIL_NONE:
        return 0, fail, -1.0, sweeps
    rho = rk4_radius(lam_out, count, h, substeps)
    if not np.isfinite(rho):
        return 0, FAIL_NONFINITE, -1.0, sweeps
    if rho > 1.0:
        return 0, FAIL_NONE, rho, sweeps
    fail = modal_checks(lam_out, resid, count, orow, tol)
    if fail != FAIL_NONE:
        return 0, fail, rho, sweeps
    modal_coef(lam_out, resid, count, orow, h, substeps, coef)
    return count, FAIL_NONE, rho, sweeps


@_jit_sum
def modal_run(coef, nm, u, y, want_y):
    """Run the modal recurrences of :func:`modal_setup`; y (N,) gets the top-floor displacement (m)
    when ``want_y``. Returns sum_t y[t]^2 (m^2).

    The loop over modes is the inner one, vectorised over modes padded to MODE_PAD with zero modes; four
    time steps are taken per pass over the modes, so each mode's coefficients and state are loaded once
    per four steps (the state stays in registers between them)."""
    # the arrays of padded_modes, made here: with them made in a call, LLVM vectorises the recurrence's sums
    # differently, which moves a few results by one ulp and, through NUTS's sensitivity, the committed reports
    npad = ((nm + MODE_PAD - 1) // MODE_PAD) * MODE_PAD
    mr = np.zeros(npad)
    mi = np.zeros(npad)
    cr = np.zeros(npad)
    ci = np.zeros(npad)
    zr = np.zeros(npad)
    zi = np.zeros(npad)
    sb = 0.0
    u0 = u[0]
    for k in range(nm):
        mr[k] = coef[0, k]
        mi[k] = coef[1, k]
        cr[k] = coef[2, k]
        ci[k] = coef[3, k]
        sb += coef[4, k]
        zr[k] = -coef[4, k] * u0
        zi[k] = -coef[5, k] * u0
    N = u.size
    y0 = sb * u0
    for k in range(nm):
        y0 += zr[k]
    if want_y:
        y[0] = y0
    ss = y0 * y0
    t = 0
    while t + 4 < N:
        ua = u[t]
        ub = u[t + 1]
        uc = u[t + 2]
        ud = u[t + 3]
        a1 = sb * ub
        a2 = sb * uc
        a3 = sb * ud
        a4 = sb * u[t + 4]
        for k in range(npad):
            m_r = mr[k]
            m_i = mi[k]
            c_r = cr[k]
            c_i = ci[k]
            r0 = zr[k]
            i0 = zi[k]
            r1 = m_r * r0 - m_i * i0 + c_r * ua
            i1 = m_r * i0 + m_i * r0 + c_i * ua
            r2 = m_r * r1 - m_i * i1 + c_r * ub
            i2 = m_r * i1 + m_i * r1 + c_i * ub
            r3 = m_r * r2 - m_i * i2 + c_r * uc
            i3 = m_r * i2 + m_i * r2 + c_i * uc
            r4 = m_r * r3 - m_i * i3 + c_r * ud
            i4 = m_r * i3 + m_i * r3 + c_i * ud
            zr[k] = r4
            zi[k] = i4
            a1 += r1
            a2 += r2
            a3 += r3
            a4 += r4
        if want_y:
            y[t + 1] = a1
            y[t + 2] = a2
            y[t + 3] = a3
            y[t + 4] = a4
        ss += a1 * a1 + a2 * a2 + a3 * a3 + a4 * a4
        t += 4
    while t + 1 < N:
        ua = u[t]
        acc = sb * u[t + 1]
        for k in range(npad):
            xr = mr[k] * zr[k] - mi[k] * zi[k] + cr[k] * ua
            zi[k] = mr[k] * zi[k] + mi[k] * zr[k] + ci[k] * ua
            zr[k] = xr
            acc += xr
        if want_y:
            y[t + 1] = acc
        ss += acc * acc
        t += 1
    return ss


#: rows of a batch per thread chunk (:meth:`tmd_bayes.physics.fast.FastModel.run_batch` splits on multiples)
BATCH_CHUNK = 32


@_jit
def start_values(lam_b, md, kk, cc, out):
    """Aberth start: bare-building eigenvalues + damper-on-fixed-base pair, nudged off conjugate
    symmetry (a symmetric start cannot split a conjugate pair into two real roots)."""
    nb = lam_b.size
    for i in range(nb):
        out[i] = lam_b[i]
    b = cc / md
    disc = b * b - 4.0 * kk / md
    if disc >= 0.0:
        sq = np.sqrt(disc)
        out[nb] = complex(-0.5 * (b + sq), 0.0)
        out[nb + 1] = complex((kk / md) / out[nb].real, 0.0)
    else:
        sq = np.sqrt(-disc)
        out[nb] = complex(-0.5 * b, 0.5 * sq)
        out[nb + 1] = complex(-0.5 * b, -0.5 * sq)
    m = out.size
    for i in range(m):
        ang = 2.0 * np.pi * (i + 0.5) / m + 0.3
        out[i] = out[i] * (1.0 + 1e-3 * complex(np.cos(ang), np.sin(ang)))


@_jit
def fast_one(theta_si, bare, mf, h, substeps, u, y, want_y, tol):
    """One damper: (status, fail, sum y^2, rho, sweeps). status ST_OK/ST_UNSTABLE/ST_NONFINITE;
    when ``fail`` != 0 the modal path gave up and the caller must use the fallback (rho is then the RK4
    spectral radius if the eigenvalues were found, else -1)."""
    m = bare[0].size + 2
    coef = np.empty((6, m))
    lam = np.empty(m, dtype=np.complex128)
    nm, fail, rho, sweeps = modal_setup(bare, mf, theta_si[0], theta_si[1], theta_si[2], h, substeps, coef, tol, 0,
                                        lam)
    if fail != FAIL_NONE:
        return ST_OK, fail, 0.0, rho, sweeps
    if rho > 1.0:
        return ST_UNSTABLE, FAIL_NONE, 0.0, rho, sweeps
    ss = modal_run(coef, nm, u, y, want_y)
    if not np.isfinite(ss):
        return ST_NONFINITE, FAIL_NONE, ss, rho, sweeps
    return ST_OK, FAIL_NONE, ss, rho, sweeps


@_jit
def suite_sumsq(lam, resid, count, orow, recs, U, off, hs, substeps, ss, rho):
    """The recurrences of one θ over several records that share the eigen-solve (a record suite on one
    building): for each record r in ``recs``, its RK4 radius at its step hs[r] into rho[r] and, where RK4 is
    stable there, sum_t y[t]^2 of its input U[off[r]:off[r+1]] into ss[r] (0 where unstable).

    lam, resid, count : :func:`modal_eigen`'s output, already past :func:`modal_checks` (``orow``). Each
    record gets exactly the numbers a single-record :func:`fast_one` gives (the same kernels in order).
    """
    coef = np.empty((6, max(count, 1)))
    noy = np.empty(0)
    for q in range(recs.size):
        r = recs[q]
        rr = rk4_radius(lam, count, hs[r], substeps)
        rho[r] = rr
        ss[r] = 0.0
        if not (rr <= 1.0):
            continue
        modal_coef(lam, resid, count, orow, hs[r], substeps, coef)
        ss[r] = modal_run(coef, count, U[off[r]:off[r + 1]], noy, False)


@_jit
def suite_serve(ctrl, last, limit, lam, resid, orow, recs, U, off, hs, substeps, ss, rho):
    """A worker thread's serving loop for :func:`suite_sumsq` on its records ``recs``: spin for a job
    posted after ``last`` in the control block ``ctrl`` (:mod:`tmd_bayes.physics._spin`; the job's mode
    count in ctrl[C_ARG], its eigen-solution in lam, resid), run it, mark it done, and again; returns
    (code, last) after ``limit`` spins without a job (code SERVE_TIMEOUT) or on C_STOP (SERVE_STOP)."""
    while True:
        j = spin.wait_posted(ctrl, last, limit)
        if j == 0:
            return spin.SERVE_TIMEOUT, last
        if j < 0:
            return spin.SERVE_STOP, last
        count = ctrl[spin.C_ARG]
        suite_sumsq(lam, resid, count, orow, recs, U, off, hs, substeps, ss, rho)
        last = j
        spin.store_release(ctrl, spin.C_DONE, j)


@_jit
def fast_batch(thetas_si, bare, mf, h, substeps, u, Y, want_y, status, fail, ss, rho, sweeps, tol):
    """:func:`fast_one` over the rows of ``thetas_si`` (B, 3) in one compiled call: fills status, fail, ss,
    rho, sweeps (B,) and Y (B, N) when ``want_y``; rows with fail != 0 are left for the fallback. θ rows
    must be in the support. Each row is :func:`fast_one` itself (a row's recurrence is already vectorised
    over its modes, so batching saves the per-call overhead only)."""
    noy = np.empty(0)
    for b in range(thetas_si.shape[0]):
        st, fl, s2, r, sw = fast_one(thetas_si[b], bare, mf, h, substeps, u, Y[b] if want_y else noy, want_y, tol)
        status[b] = st
        fail[b] = fl
        ss[b] = s2
        rho[b] = r
        sweeps[b] = sw


@_jit
def fast_few(thetas, scale, factor, bare, mf, h, substeps, u, tol, v, status, fail, rho):
    """A few parameter sets in one call, support check and scaling included (the small-batch path of the
    likelihood, without per-row numpy overhead): row b of ``thetas`` (B, 3) in the caller's units, times
    ``scale`` (3,) -> SI; v[b] = factor * sum y^2 where status[b] is ST_OK, else -inf. Rows outside the
    support (a component <= 0 or not finite) get ST_OUT_OF_SUPPORT. Rows with fail[b] != 0 are left for
    the fallback (status -1; rho[b] as :func:`fast_one`). Returns (rows in the support, rows to fall back)."""
    B = thetas.shape[0]
    th = np.empty(3)
    noy = np.empty(0)
    n_in = 0
    n_fail = 0
    for b in range(B):
        a0 = thetas[b, 0]
        a1 = thetas[b, 1]
        a2 = thetas[b, 2]
        fail[b] = FAIL_NONE
        rho[b] = -1.0
        v[b] = -np.inf
        if not (a0 > 0.0 and a1 > 0.0 and a2 > 0.0 and np.isfinite(a0 + a1 + a2)):
            status[b] = ST_OUT_OF_SUPPORT
            continue
        n_in += 1
        th[0] = a0 * scale[0]
        th[1] = a1 * scale[1]
        th[2] = a2 * scale[2]
        st, fl, ss, r, _ = fast_one(th, bare, mf, h, substeps, u, noy, False, tol)
        fail[b] = fl
        rho[b] = r
        if fl != FAIL_NONE:
            status[b] = -1
            n_fail += 1
            continue
        if st == ST_OK:
            x = ss * factor
            if np.isfinite(x):
                v[b] = x
            else:
                st = ST_NONFINITE
        status[b] = st
    return n_in, n_fail


@_jit
def tridiag_rk4(m, k, c, f, md, kk, cc, dt, substeps, u, y, want_y):
    """The fallback: the paper's RK4 on building + damper, O(n) per step (the stiffness and damping are
    tridiagonal, the damper a border on floor ``f``). Same arithmetic as :func:`integrators.rk4_reference`
    (input linearly interpolated, ``substeps`` RK4 steps per sample). Fills y (N,) with the top floor's
    displacement when ``want_y``; returns sum_t y[t]^2.

    m, k, c (n,) floor masses and story stiffnesses/dampings (SI); f the damper's floor (0-based).
    """
    n = m.size
    d = n + 1
    h = dt / substeps
    x = np.zeros(d)
    v = np.zeros(d)
    xs = np.empty(d)
    vs = np.empty(d)
    ax = np.empty(d)   # accumulated increments
    av = np.empty(d)
    kv = np.empty(d)   # stage acceleration
    st = np.empty(n + 1)
    N = u.size
    ss = 0.0
    if want_y:
        y[0] = 0.0
    for t in range(N - 1):
        u0 = u[t]
        du = u[t + 1] - u[t]
        for j in range(substeps):
            for q in range(d):
                ax[q] = 0.0
                av[q] = 0.0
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
                ug = u0 + fr * du
                # stage state (x + a * previous stage's derivative) is in xs, vs
                if stage == 0:
                    for q in range(d):
                        xs[q] = x[q]
                        vs[q] = v[q]
                # story forces (story i between floor i-1 and floor i; floor -1 is the ground)
                st[0] = k[0] * xs[0] + c[0] * vs[0]
                for i in range(1, n):
                    st[i] = k[i] * (xs[i] - xs[i - 1]) + c[i] * (vs[i] - vs[i - 1])
                st[n] = 0.0
                fd = kk * (xs[n] - xs[f]) + cc * (vs[n] - vs[f])
                for i in range(n):
                    kv[i] = (st[i + 1] - st[i]) / m[i] - ug
                kv[f] += fd / m[f]
                kv[n] = -fd / md - ug
                # derivative of the stage: (vs, kv); accumulate and form the next stage state
                if stage < 3:
                    a2 = 0.5 * h if stage < 2 else h
                    for q in range(d):
                        ax[q] += wgt * vs[q]
                        av[q] += wgt * kv[q]
                        xn = x[q] + a2 * vs[q]
                        vs[q] = v[q] + a2 * kv[q]
                        xs[q] = xn
                else:
                    for q in range(d):
                        ax[q] += vs[q]
                        av[q] += kv[q]
            for q in range(d):
                x[q] += h / 6.0 * ax[q]
                v[q] += h / 6.0 * av[q]
        yt = x[n - 1]
        if want_y:
            y[t + 1] = yt
        ss += yt * yt
    return ss


@_jit
def accel_multi(m, k, c, f, md, kk, cc, xs, vs, ug, st, kv, fd):
    """The stage acceleration of building + K dampers (damper a on floor f[a], DOF n + a): kv (n+K,) at the stage
    state (xs, vs) and ground acceleration ug, the link forces into fd (K,); with K = 1 the arithmetic of
    :func:`tridiag_rk4`'s stages."""
    n = m.size
    st[0] = k[0] * xs[0] + c[0] * vs[0]
    for i in range(1, n):
        st[i] = k[i] * (xs[i] - xs[i - 1]) + c[i] * (vs[i] - vs[i - 1])
    st[n] = 0.0
    for a in range(md.size):
        fd[a] = kk[a] * (xs[n + a] - xs[f[a]]) + cc[a] * (vs[n + a] - vs[f[a]])
    for i in range(n):
        kv[i] = (st[i + 1] - st[i]) / m[i] - ug
    for a in range(md.size):
        kv[f[a]] += fd[a] / m[f[a]]
        kv[n + a] = -fd[a] / md[a] - ug


@_jit
def tridiag_rk4_multi(m, k, c, f, md, kk, cc, dt, substeps, u, y, want_y, X, V):
    """:func:`tridiag_rk4` with K dampers (f, md, kk, cc (K,), SI, f 0-based floors): the paper's RK4 (input
    linearly interpolated, ``substeps`` steps per sample), O(n + K) per step; with K = 1 the same arithmetic
    as :func:`tridiag_rk4` (which stays a loop of its own: measured interleaved, it is 7 % faster at 100-300
    floors and a third faster at 10). Fills y (N,) with the top floor's displacement when ``want_y``; when X, V have
    (N - 1) substeps + 1 rows, the state at the start of every step goes into them (the adjoint's forward
    pass; zero rows: not kept). Returns sum_t y[t]^2."""
    n = m.size
    K = md.size
    d = n + K
    h = dt / substeps
    keep = X.shape[0] > 0
    x = np.zeros(d)
    v = np.zeros(d)
    xs = np.empty(d)
    vs = np.empty(d)
    ax = np.empty(d)
    av = np.empty(d)
    kv = np.empty(d)
    st = np.empty(n + 1)
    fd = np.empty(K)
    N = u.size
    ss = 0.0
    if want_y:
        y[0] = 0.0
    for t in range(N - 1):
        u0 = u[t]
        du = u[t + 1] - u[t]
        for j in range(substeps):
            if keep:
                r = t * substeps + j
                for q in range(d):
                    X[r, q] = x[q]
                    V[r, q] = v[q]
            for q in range(d):
                ax[q] = 0.0
                av[q] = 0.0
                xs[q] = x[q]
                vs[q] = v[q]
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
                accel_multi(m, k, c, f, md, kk, cc, xs, vs, u0 + fr * du, st, kv, fd)
                if stage < 3:
                    a2 = 0.5 * h if stage < 2 else h
                    for q in range(d):
                        ax[q] += wgt * vs[q]
                        av[q] += wgt * kv[q]
                        xn = x[q] + a2 * vs[q]
                        vs[q] = v[q] + a2 * kv[q]
                        xs[q] = xn
                else:
                    for q in range(d):
                        ax[q] += vs[q]
                        av[q] += kv[q]
            for q in range(d):
                x[q] += h / 6.0 * ax[q]
                v[q] += h / 6.0 * av[q]
        yt = x[n - 1]
        if want_y:
            y[t + 1] = yt
        ss += yt * yt
    return ss


@_jit
def dense_states(PhiT, G0, G1, u, Z):
    """The dense RK4 map: fill Z (N, d) with z[0] = 0, z[n+1] = Phi z[n] + G0 u[n] + G1 u[n+1].

    PhiT (d, d) is Phi transposed, C-contiguous (the product is written as column updates so the inner
    loop vectorises); G0, G1 (d,); u (N,). The dense fallback of the fast path and the forward pass of the
    adjoint gradient (:mod:`tmd_bayes.inference.gradient`) both run this one kernel.
    """
    d = PhiT.shape[0]
    N = u.shape[0]
    x = np.zeros(d)
    xn = np.empty(d)
    for i in range(d):
        Z[0, i] = 0.0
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
            Z[n + 1, i] = xn[i]
