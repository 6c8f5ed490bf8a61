"""Exact gradient of the RK4 log-likelihood with respect to θ = (m_d fraction, k_d MN/m, c_d MN·s/m).

"Exact" means exact for the discrete recurrence the likelihood evaluates, not for the ODE. Two
implementations of the same number:

* :func:`loglike_and_grad` (what NUTS and ``SuiteLikelihood.loglike_and_grad`` call): through the fast
  modal path of the likelihood (:mod:`tmd_bayes.physics.fast`), compiled (:mod:`._grad_kernels`), no BLAS;
* :func:`tridiagonal_loglike_and_grad`: for the paper's objective wherever the modal path gives up (or the
  building has no usable modes), the adjoint of the likelihood's own fallback, the tridiagonal RK4 loop:
  O(n) per step, compiled, no BLAS (counted in :data:`GRADIENT_STATS` and :data:`FALLBACK_ROUTES`);
* :func:`dense_loglike_and_grad`: the dense adjoint of the d x d RK4 map (d = 2 (n + 1)), the reference
  implementation, and the fallback of the other objectives.

The modal gradient (why this route)
-----------------------------------
The likelihood already runs, per θ, an eigen-solve of building + damper (the damper as a rank-one secular
update of the bare building's modes, :mod:`tmd_bayes.physics._secular`) and then one scalar complex RK4
recurrence per mode, summed into the output on the fly::

    w_i[0] = -b_i u0,   w_i[t+1] = mu_i w_i[t] + c_i u[t],   y[t] = Re sum_i w_i[t] + (sum_i Re b_i) u[t]

with mu_i = R(h l_i)^substeps, b_i = wt R_i g1(h l_i), c_i = mu_i b_i + wt R_i g0(h l_i) (R_i the residue of
the output row, wt = 2 for a conjugate pair). Reverse mode through this is the cheap-gradient route: its
adjoint has the same shape as the forward sweep (one scalar recurrence per mode), and everything the
recurrence depends on is a handful of numbers per mode. So, per θ:

1. Forward: the likelihood's own kernels (same order; the value is bit-identical to ``evaluate``'s), the
   output y[t] kept, gb[t] = d log L / d y[t] = 2 factor y[t].
2. Adjoint, per mode and backwards in time (vectorised over modes, four steps per pass): p[t] = gb[t] +
   mu p[t+1] and its mu-derivative q[t] = p[t+1] + mu q[t+1]; the sums P0 = sum p[t+1] u[t],
   Q0 = sum q[t+1] u[t] and p[0], q[0] give d log L / d(mu_i, c_i, b_i) exactly (sum_t gb w = c P0 + beta p0,
   its mu-derivative c Q0 + beta q0). About three forward sweeps' work; no state history stored.
3. Chain rule to each mode's eigenvalue and residue: through the scalar RK4 map and its l-derivative
   (forward mode through the same polynomials and substeps, :func:`._grad_kernels.rk4_scalar_map_d`).
4. Chain rule to θ: implicit differentiation of the secular equation F(l; θ) = 0 (dl/dθ = -F_θ / F'(l)) and
   of the residues R = h_r(l) (h_p(l) - 1/l^2) / F'(l; θ) (needs h_r', h_p', F''), with the solver's own
   near/far split sums and their derivatives, and every anchor-pole term multiplied through by its offset
   as the solver writes the residues (:func:`tmd_bayes.physics._secular.root_derivatives`). O(n) per θ
   beside the O(n N) sweeps.

Any objective (several quantities with their σ, the stroke wall): the modal output rows of
:mod:`tmd_bayes.physics.fast_outputs` (one coefficient cr_ri per row and unit-input mode) differentiated the
same way: the forward sweep also keeps sum_t gb_r[t] w_i[t] (the rows' coefficients' adjoint), the adjoint
of mode i is driven by gamma_i[t] = wt sum_r gb_r[t] cr_ri, and cr_ri = sum_j X_ji (E0 + l E1 + l^2 E2)_rj
chains to the residues X_ji of the floors the rows touch and to l_i (the damper's column X_f k/(k + md l^2)
included). A record suite shares one eigen-solve and one set of eigen-derivatives: each record's sweeps add
its weighted adjoints to the same per-mode sums, and the chain to θ is done once.

The old route (below) costs O(d^2) per sample and d^3 matrix products per θ (BLAS): 36x the likelihood at
10 floors; the modal gradient costs 2-3x the likelihood at 10 to 100 floors and on the FEMA suite
(``tmd-bayes bench`` prints it). Checked (tests/test_gradient_modal.py) against central finite differences
of ``Likelihood.evaluate`` and against :func:`dense_loglike_and_grad` to rounding.

Statuses: out of support, RK4 unstable (decided from the eigenvalues, as the likelihood does), non-finite
and the stroke wall give -inf and a zero gradient, with the likelihood's status code; where the modal path
gives up (its acceptance tests, as the likelihood's), the tridiagonal adjoint answers (the paper's objective)
or the dense one (any other).

The dense adjoint (the reference)
---------------------------------
The state-space recurrence::

    z[n+1] = Phi z[n] + G0 u[n] + G1 u[n+1],   z[0] = 0,   y[n] = z[n][top]
    log L  = -Σ_{n=0}^{N-1} y[n]^2 / (2 σ^2)

with (Phi, G0, G1) = :func:`tmd_bayes.physics.integrators.rk4_map` (A), polynomials in hA applied to B.

Adjoint (reverse) method: λ[N-1] = g[N-1], λ[n] = g[n] + Phiᵀ λ[n+1] with g[n] = -y[n] e_top / σ²;
then for each parameter j::

    d log L / dθ_j = Σ_{n=0}^{N-2} λ[n+1]ᵀ (dPhi_j z[n] + dG0_j u[n] + dG1_j u[n+1])
                   = <dPhi_j, S> + dG0_j · s0 + dG1_j · s1,
    S = Σ λ[n+1] z[n]ᵀ,  s0 = Σ λ[n+1] u[n],  s1 = Σ λ[n+1] u[n+1].

The derivatives of the matrix polynomials (dPhi_j, dG0_j, dG1_j) follow from dA_j by the product
rule (:func:`rk4_map_derivatives`); they are checked against an independent route, the
block-triangular identity f([[A, E], [0, A]]) = [[f(A), Df(A)[E]], [0, f(A)]] applied to the
project's own ``rk4_map`` (:func:`rk4_map_derivatives_blocks`), and against finite differences.

Any objective (:mod:`tmd_bayes.inference.objective`): the misfit's rows are y[n] = C z[n] + D u[n] with
C = S + P A (σ folded in, :class:`~tmd_bayes.physics.quantities.OutputRows`), log L = -Σ |y[n]|² / 2, so
g[n] = -Cᵀ y[n] drives the same adjoint, and the rows' own dependence on θ (floor accelerations hold rows
of A) adds the explicit term -Σ_n y[n]ᵀ (P dA_j) z[n] = -<P dA_j, Σ_n y[n] z[n]ᵀ>.

The stroke limit is a hard wall: inside it the likelihood is the misfit's and so is the gradient (the
indicator is flat); a θ beyond it has log L = -inf and gradient 0. NUTS (PyMC) treats a -inf log
density met during a leapfrog trajectory as a divergence: the trajectory stops there and the draw comes
from the states already inside, so no draw ever lies beyond the limit, but a posterior that presses on
the wall shows divergences there (they flag the wall, not a bias) and a smaller step size.

dA/dθ follows from A = [[0, I], [-M⁻¹K, -M⁻¹C]] and the chain rule to the paper units
(m_d = fraction × total building mass, 1 MN = 1e6 N). Cost: one forward and one backward pass of
the d × d recurrence (numba) plus three (2d × 2d) ``rk4_map`` calls.
"""

from __future__ import annotations

import math

import numpy as np

from tmd_bayes.inference import _grad_kernels
from tmd_bayes.physics.fast import FastStats
from tmd_bayes.physics.integrators import rk4_map, rk4_spectral_radius
from tmd_bayes.physics.quantities import output_rows
from tmd_bayes.inference.likelihood import (STATUS_NONFINITE, STATUS_OK, STATUS_OUT_OF_SUPPORT, STATUS_STROKE,
                                            STATUS_UNSTABLE, Likelihood, theta_to_si)
from tmd_bayes.physics.structure import MEGA, TMD, assemble, state_space, top_index
from tmd_bayes.procs import single_threaded_linalg

__all__ = ["state_matrix_and_derivatives", "rk4_map_derivatives", "rk4_map_derivatives_blocks", "block_map_derivatives", "loglike_and_grad",
           "modal_loglike_and_grad", "modal_suite_grad", "tridiagonal_loglike_and_grad", "FALLBACK_ROUTES", "value_and_grad", "dense_loglike_and_grad", "in_support", "GRADIENT_STATS"]


def in_support(theta) -> bool:
    """The likelihood's support: shape (3,), finite, every component > 0 (as ``Likelihood``)."""
    t = np.asarray(theta, dtype=float)
    if t.shape != (3,):
        return False
    a, b, c = float(t[0]), float(t[1]), float(t[2])
    return a > 0.0 and b > 0.0 and c > 0.0 and math.isfinite(a + b + c)


def state_matrix_and_derivatives(building, theta, tmd_floor=None):
    """State matrix A(θ), input column B and dA/dθ in the paper's units.

    Parameters
    ----------
    building : Building
    theta : array_like, shape (3,)
        (m_d as a fraction of total building mass, k_d MN/m, c_d MN·s/m), all > 0.
    tmd_floor : int or None
        Floor the damper hangs from (1-based; None = top).

    Returns
    -------
    A : ndarray, shape (d, d)
        1/s and 1/s^2 entries (d = 2 (n + 1)).
    B : ndarray, shape (d,)
    dA : ndarray, shape (3, d, d)
        dA/dθ_j per unit of θ_j in paper units (per unit fraction, per MN/m, per MN·s/m).
    """
    md, kd, cd = theta_to_si(theta, building.total_mass)
    tmd = TMD(md, kd, cd, tmd_floor)
    M, C, K = assemble(building, tmd)
    A, B = state_space(M, C, K)
    ndof = M.shape[0]
    n = ndof - 1                      # damper DOF
    f = tmd.floor_index(building)     # its floor
    minv = 1.0 / np.diag(M)
    dA = np.zeros((3,) + A.shape)
    # m_d: only row n of -M^-1 K and -M^-1 C changes, d(-1/m)/dm = 1/m^2
    dA[0, ndof + n, :ndof] = K[n] / md ** 2 * building.total_mass
    dA[0, ndof + n, ndof:] = C[n] / md ** 2 * building.total_mass
    # k_d, c_d: the damper "story" pattern between DOF f and DOF n
    pattern = np.zeros((ndof, ndof))
    pattern[f, f] = pattern[n, n] = 1.0
    pattern[f, n] = pattern[n, f] = -1.0
    dA[1, ndof:, :ndof] = -minv[:, None] * pattern * MEGA
    dA[2, ndof:, ndof:] = -minv[:, None] * pattern * MEGA
    return A, B, dA


def rk4_map_derivatives(A, B, dA, dt, substeps=1):
    """The RK4 one-step map and its derivatives along each direction dA[j].

    The matrix polynomials of :func:`~tmd_bayes.physics.integrators.rk4_map` differentiated by the
    product rule, all p directions at once (batched matmuls)::

        P  = I + hA (I + hA (I/2 + hA (I/6 + hA/24)))            (Horner; dP likewise)
        ca = h/6 (B + v1 + v2/2 + v3/4),  cm = h/6 (4B + 2 v1 + v2/2),  cb = h/6 B,  v_k = (hA)^k B

    then over the substeps Phi <- P Phi, G <- P G + (weights) (ca, cm, cb), with their derivatives.
    :func:`rk4_map_derivatives_blocks` computes the same from ``rk4_map`` itself (the test reference).

    Parameters
    ----------
    A : ndarray, shape (d, d)
    B : ndarray, shape (d,)
    dA : ndarray, shape (p, d, d)
    dt : float
        Sample step in s.
    substeps : int

    Returns
    -------
    Phi : ndarray, shape (d, d); G0, G1 : ndarray, shape (d,)
        As ``rk4_map`` (equal to rounding).
    dPhi : ndarray, shape (p, d, d); dG0, dG1 : ndarray, shape (p, d)
        Their exact directional derivatives.
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    d = A.shape[0]
    h = dt / substeps
    hA = h * A
    hE = h * np.asarray(dA, dtype=float)
    I = np.eye(d)
    Q = I / 6 + hA / 24
    dQ = hE / 24
    for c in (0.5, 1.0):
        dQ = hE @ Q + hA @ dQ
        Q = c * I + hA @ Q
    dP = hE @ Q + hA @ dQ
    P = I + hA @ Q
    v1 = hA @ B
    v2 = hA @ v1
    v3 = hA @ v2
    dv1 = hE @ B
    dv2 = hE @ v1 + dv1 @ hA.T
    dv3 = hE @ v2 + dv2 @ hA.T
    w = h / 6
    ca = w * (B + v1 + v2 / 2 + v3 / 4)
    cm = w * (4 * B + 2 * v1 + v2 / 2)
    cb = w * B
    dca = w * (dv1 + dv2 / 2 + dv3 / 4)
    dcm = w * (2 * dv1 + dv2 / 2)
    Phi, dPhi = I.copy(), np.zeros_like(hE)
    G0, G1 = np.zeros(d), np.zeros(d)
    dG0, dG1 = np.zeros(hE.shape[:2]), np.zeros(hE.shape[:2])
    for j in range(substeps):
        fa, fm, fb = j / substeps, (j + 0.5) / substeps, (j + 1) / substeps
        dPhi = dP @ Phi + P @ dPhi
        Phi = P @ Phi
        dG0 = dP @ G0 + dG0 @ P.T + dca * (1 - fa) + dcm * (1 - fm)
        dG1 = dP @ G1 + dG1 @ P.T + dca * fa + dcm * fm
        G0 = P @ G0 + ca * (1 - fa) + cm * (1 - fm) + cb * (1 - fb)
        G1 = P @ G1 + ca * fa + cm * fm + cb * fb
    return Phi, G0, G1, dPhi, dG0, dG1


def block_map_derivatives(step_map, A, B, dA):
    """(Phi, G0, G1, dPhi, dG0, dG1) of a one-step map ``step_map(A, B) -> (Phi, G0, G1)`` that is a polynomial
    or an analytic function of A (RK4, the first-order hold), with its derivatives along each dA[p].

    For such an f, f([[A, E], [0, A]]) = [[f(A), Df(A)[E]], [0, f(A)]]; so ``step_map`` of
    ([[A, dA_j], [0, A]], [0; B]) holds (dPhi_j, dG0_j, dG1_j) in its upper blocks (exact; p + 1 maps of twice
    the size).
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    d = A.shape[0]
    p = dA.shape[0]
    Phi, G0, G1 = step_map(A, B)
    dPhi = np.empty((p, d, d))
    dG0 = np.empty((p, d))
    dG1 = np.empty((p, d))
    Aaug = np.zeros((2 * d, 2 * d))
    Aaug[:d, :d] = A
    Aaug[d:, d:] = A
    Baug = np.concatenate([np.zeros(d), B])
    for j in range(p):
        Aaug[:d, d:] = dA[j]
        P, g0, g1 = step_map(Aaug, Baug)
        dPhi[j] = P[:d, d:]
        dG0[j] = g0[:d]
        dG1[j] = g1[:d]
    return Phi, G0, G1, dPhi, dG0, dG1


def rk4_map_derivatives_blocks(A, B, dA, dt, substeps=1):
    """:func:`rk4_map_derivatives` from ``rk4_map`` on block-triangular pairs (:func:`block_map_derivatives`;
    slower; a check)."""
    return block_map_derivatives(lambda a, b: rk4_map(a, b, dt, substeps), A, B, dA)


_GRAD_WARM = False

#: counts of the modal gradient's evaluations and of its fallbacks to :func:`dense_loglike_and_grad` (this
#: process), by the fast path's reasons
GRADIENT_STATS = FastStats()


def loglike_and_grad(likelihood, theta, *, check_stability=True):
    """Log-likelihood and its exact gradient for the RK4 recurrence.

    The modal gradient (:func:`modal_loglike_and_grad`) where the likelihood runs the fast modal path
    (engine "fast", RK4); where it falls back (counted in :data:`GRADIENT_STATS`), the tridiagonal adjoint
    (:func:`tridiagonal_loglike_and_grad`) for the paper's objective; the dense adjoint
    (:func:`dense_loglike_and_grad`) otherwise. The first call in a process says so on stderr if the
    gradient kernels compile (:func:`tmd_bayes.physics.compile_notice.compiling`).

    Parameters
    ----------
    likelihood : Likelihood
    theta : array_like, shape (3,)
        (m_d fraction, k_d MN/m, c_d MN·s/m).
    check_stability : bool
        Passed to the dense adjoint (the modal path decides stability from its eigenvalues anyway).

    Returns
    -------
    loglike : float
        Equal (to rounding) to ``likelihood.evaluate(theta)[0]``; -inf unless status is OK.
    grad : ndarray, shape (3,)
        d log L / dθ in paper units; zeros wherever loglike is -inf.
    status : int
        The likelihood's status code.
    """
    global _GRAD_WARM
    single_threaded_linalg()
    if _GRAD_WARM:
        return _dispatch(likelihood, theta, check_stability)
    from tmd_bayes.physics.compile_notice import compiling

    with compiling("the gradient kernels", key="gradient"):
        out = _dispatch(likelihood, theta, check_stability)
    _GRAD_WARM = True
    return out


#: where the modal gradient gave up (this process): answered by the hybrid's adjoint (a building whose high
#: modes are nearly defective), the tridiagonal adjoint or the dense one
FALLBACK_ROUTES = {"tridiagonal": 0, "dense": 0, "hybrid": 0}


def _dispatch(likelihood, theta, check_stability):
    if getattr(likelihood, "engine", "fast") == "fast" and getattr(likelihood, "method", "rk4") == "rk4" \
            and in_support(theta):
        out = modal_loglike_and_grad(likelihood, theta)
        if out is not None:
            return out
        if likelihood.objective.is_paper and likelihood.fast_model.hybrid_modes is not None:
            out = hybrid_loglike_and_grad(likelihood, theta, check_stability=check_stability)
            if out is not None:
                FALLBACK_ROUTES["hybrid"] += 1
                return out
        if likelihood.objective.is_paper:
            FALLBACK_ROUTES["tridiagonal"] += 1
            return tridiagonal_loglike_and_grad(likelihood, theta, check_stability=check_stability)
    FALLBACK_ROUTES["dense"] += 1
    return dense_loglike_and_grad(likelihood, theta, check_stability=check_stability)


def tridiagonal_loglike_and_grad(likelihood, theta, *, check_stability=True):
    """The paper's objective (the top floor's displacement) where the modal path gives up for θ or the building
    has no usable modes (e.g. a tall tapering building with non-proportional damping): the adjoint of the
    fast path's own fallback, the tridiagonal RK4 loop (:func:`._grad_kernels.tridiag_grad`). O(n) per step
    forward and back, no dense map and no BLAS; the value is the fallback's, bit for bit (so
    ``likelihood.evaluate``'s). Stability is decided as the fallback decides it
    (:meth:`~tmd_bayes.physics.fast.FastModel.fallback_radius`: an O(n) bound, never a dense eigen-solve
    in normal use). Returns (loglike, grad (3,), status) as :func:`loglike_and_grad`."""
    zero = np.zeros(3)
    if not in_support(theta):
        return -np.inf, zero, STATUS_OUT_OF_SUPPORT
    fm = likelihood.fast_model
    th = np.asarray(theta, dtype=float) * likelihood._scale
    if check_stability and fm.fallback_radius(th) > 1.0:
        return -np.inf, zero, STATUS_UNSTABLE
    m, k, c = fm._mkc
    grad = np.zeros(3)
    with np.errstate(all="ignore"):
        ss = _grad_kernels.tridiag_grad(m, k, c, fm._f, th[0], th[1], th[2], fm._dt, int(fm.substeps), fm._u,
                                        likelihood._ll_factor, grad)
    ll = float(ss) * likelihood._ll_factor
    g = grad * likelihood._scale
    if not (math.isfinite(ll) and np.all(np.isfinite(g))):
        return -np.inf, zero, STATUS_NONFINITE
    return ll, g, STATUS_OK


def hybrid_loglike_and_grad(likelihood, theta, *, check_stability=True):
    """The paper's objective on the hybrid path (:mod:`tmd_bayes.physics.hybrid`: a building whose high damped
    modes are nearly defective): the exact gradient of the hybrid's own value, or None when the hybrid gives
    up for θ (the caller then takes the tridiagonal adjoint). With y = y_L + (kernel d) * u, log L =
    f sum y^2 and r = 2 f y:

    * the low modes' part: the modal adjoint of the recurrence under the record with seed r, under the
      kernel's unit impulse with seed -w (w[j] = sum_s r[s + j] u[s], the convolution's transpose) and, when
      the record's first sample is not 0, under the first sample's impulse with seed -r u[0]; their chain
      rule to the roots and residues and those to θ (:func:`_secular.root_derivatives_h`, the far sums beyond
      the series from the resolvent: three tridiagonal solves per evaluation);
    * the kernel's loop part: the adjoint of the J-step tridiagonal loop with seed w (and r u[0])
      (:func:`_grad_kernels.tridiag_linear_grad`).

    O(n) per sample for the low modes and O(n) per kernel step, no dense map, no BLAS. Returns (loglike,
    grad (3,), status) as :func:`loglike_and_grad`; the value is ``likelihood.evaluate``'s bit for bit."""
    from tmd_bayes.physics import _kernels as kern
    from tmd_bayes.physics import _secular as sec
    from tmd_bayes.physics import hybrid as hy

    fm = likelihood.fast_model
    hm = fm.hybrid_modes
    th = np.asarray(theta, dtype=float) * likelihood._scale
    md, kk, cc = (float(x) for x in th)
    zero = np.zeros(3)
    rho = fm.fallback_radius(th) if check_stability else 1.0
    if rho > 1.0:
        return -np.inf, zero, STATUS_UNSTABLE
    nl = hm.lam.size
    roots = np.empty(nl + 2, dtype=np.complex128)
    resid = np.empty((hm.W.shape[0] - 2, nl + 2), dtype=np.complex128)
    anc = np.empty(nl + 2, dtype=np.int64)
    cen = np.empty(nl + 2, dtype=np.complex128)
    dl = np.empty(nl + 2, dtype=np.complex128)
    count, fl, _ = sec.eigen_hybrid_anchored(*hm.solver_args, fm._mf, md, kk, cc, roots, resid, anc, cen, dl)
    if fl != sec.OK or not np.all(np.isfinite(resid[:, :count])):
        return None
    h, S, dt, u = fm._h, fm._substeps, fm._dt, fm._u
    N, J = u.size, hm.J
    coef = np.empty((6, count))
    kern.modal_coef(roots, resid, count, 0, h, S, coef)
    y = np.empty(N)
    m, k, c = (hm.hyb[0], hm.hyb[1], hm.hyb[2])
    with np.errstate(all="ignore"):
        ss, tail = hy.hybrid_run(coef, count, m, k, c, hm.f, md, kk, cc, dt, S, u, J, hm.check, y)
    if not (tail <= hy.TAIL_TOL and math.isfinite(ss)):
        return None
    factor = likelihood._ll_factor
    r = (2.0 * factor) * y
    w = np.empty(J)
    _grad_kernels.cross_correlation(r, u, J, w)
    abar_l = np.zeros(count, dtype=np.complex128)
    abar_R = np.zeros(count, dtype=np.complex128)
    adj = np.empty((8, count))
    _grad_kernels.modal_adjoint(coef, count, u, r, adj)
    _grad_kernels.modal_chain(coef, count, adj, float(r @ u), float(u[0]), roots, resid, 0, h, S, 1.0, abar_l,
                              abar_R)
    e1 = np.zeros(J + 1)
    e1[1] = 1.0
    s1 = np.zeros(J + 1)
    s1[1:] = w
    _grad_kernels.modal_adjoint(coef, count, e1, -s1, adj)
    _grad_kernels.modal_chain(coef, count, adj, -float(w[0]), 0.0, roots, resid, 0, h, S, 1.0, abar_l, abar_R)
    fv, mdv, kkv, ccv = (np.array([hm.f]), np.array([md]), np.array([kk]), np.array([cc]))
    gl = np.zeros((1, 3))
    _grad_kernels.tridiag_linear_grad(m, k, c, fv, mdv, kkv, ccv, dt, S, e1, s1, gl)
    u0 = float(u[0])
    if u0 != 0.0:
        e0 = np.zeros(J)
        e0[0] = 1.0
        s0 = r[:J] * u0
        _grad_kernels.modal_adjoint(coef, count, e0, -s0, adj)
        _grad_kernels.modal_chain(coef, count, adj, -float(s0[0]), 1.0, roots, resid, 0, h, S, 1.0, abar_l,
                                  abar_R)
        _grad_kernels.tridiag_linear_grad(m, k, c, fv, mdv, kkv, ccv, dt, S, e0, s0, gl)
    dlam = np.empty((count, 3), dtype=np.complex128)
    dres = np.empty((hm.W.shape[0] - 2, count, 3), dtype=np.complex128)
    sec.root_derivatives_h(hm.lam, hm.W, hm.lo, hm.hi, hm.H, hm.D, md, kk, cc, roots, anc, dl, count, dlam, dres,
                           hm.hyb, hm.outs, np.int64(hm.f))
    g = (abar_l @ dlam + abar_R @ dres[0]).real + gl[0]
    ll = float(ss) * factor
    g = g * likelihood._scale
    if not (math.isfinite(ll) and np.all(np.isfinite(g))):
        return -np.inf, zero, STATUS_NONFINITE
    return ll, g, STATUS_OK


def modal_loglike_and_grad(likelihood, theta):
    """The exact gradient through the fast modal path (see the module docstring), or None when the modal
    path gives up for this θ (the caller then runs :func:`dense_loglike_and_grad`; counted in
    :data:`GRADIENT_STATS`). θ must be in the support.

    Returns (loglike, grad (3,), status) as :func:`loglike_and_grad`."""
    objective = likelihood.objective
    if not objective.is_paper:
        return modal_general(likelihood, theta)
    fm = likelihood.fast_model
    consts = fm.__dict__.get("_grad_consts")
    if consts is None:  # per FastModel (not pickled with the likelihood): the kernel's constant arguments
        consts = (np.array([fm._h]), np.array([0, fm._u.size], dtype=np.int64), np.array([likelihood._ll_factor]))
        object.__setattr__(fm, "_grad_consts", consts)
    th = np.asarray(theta, dtype=float) * likelihood._scale
    grad = np.zeros(3)
    out = np.zeros(2)  # sum y^2, RK4 radius
    fail = _grad_kernels.modal_grad(fm._args, fm._mf, th[0], th[1], th[2], consts[0], fm._u, consts[1],
                                    fm._substeps, consts[2], fm._tol, grad, out[:1], out[1:])
    GRADIENT_STATS.add_one(int(fail))
    if fail:
        return None
    if out[1] > 1.0:
        return -np.inf, np.zeros(3), STATUS_UNSTABLE
    ll = float(out[0]) * likelihood._ll_factor
    g = grad * likelihood._scale
    if not (math.isfinite(ll) and math.isfinite(g[0] + g[1] + g[2])):
        return -np.inf, np.zeros(3), STATUS_NONFINITE
    return ll, g, STATUS_OK


def value_and_grad(likelihood, theta, *, modal=None):
    """(log-likelihood, gradient (3,), status) with the value and status exactly ``likelihood.evaluate(theta)``'s
    (what PyMC's Op returns): on the fast path of the paper's objective the modal gradient's own value, which
    runs the likelihood's kernels in the same order (bit-identical; one eigen-solve and one recurrence for
    both); otherwise ``evaluate`` and then the gradient.

    Parameters
    ----------
    likelihood : Likelihood or SuiteLikelihood (or any object with ``evaluate``)
        The one-pass shortcut is taken for the package's own :class:`Likelihood` only (a wrapper's
        ``evaluate`` may do more than the kernels); a suite passes its own as ``modal``
        (:meth:`SuiteLikelihood.value_and_grad <tmd_bayes.inference.suite.SuiteLikelihood.value_and_grad>`).
    theta : array_like, shape (3,)
    modal : callable, optional
        θ -> (loglike, grad, status) or None, with the value bit-identical to ``evaluate``'s where the status
        is OK.
    """
    single_threaded_linalg()
    out = None
    if modal is not None:
        out = modal(theta)
    elif type(likelihood) is Likelihood and likelihood.engine == "fast" and likelihood.method == "rk4" and \
            likelihood.objective.is_paper and in_support(theta):
        out = modal_loglike_and_grad(likelihood, theta)
        if out is None and likelihood.fast_model.hybrid_modes is not None:
            out = hybrid_loglike_and_grad(likelihood, theta)  # its value is evaluate's, bit for bit
    if out is not None and out[2] == STATUS_OK:
        return out
    ll, status = likelihood.evaluate(theta)
    if status != STATUS_OK:
        return ll, np.zeros(np.size(theta)), status
    g_fn = getattr(likelihood, "loglike_and_grad", None)
    _, g, st2 = g_fn(theta, check_stability=False) if g_fn is not None else \
        loglike_and_grad(likelihood, theta, check_stability=False)
    return ll, g, status


def modal_suite_grad(suite_likelihood, theta):
    """:meth:`SuiteLikelihood.loglike_and_grad <tmd_bayes.inference.suite.SuiteLikelihood.loglike_and_grad>`
    through the fast modal path: one eigen-solve and one set of eigen-derivatives for every record, each
    record's recurrence and adjoint at its own step, the records' terms weighted as the suite's aggregate.
    None when the modal path gives up for this θ (counted in :data:`GRADIENT_STATS`)."""
    zero = np.zeros(3)
    single_threaded_linalg()
    if not in_support(theta):
        return -np.inf, zero, STATUS_OUT_OF_SUPPORT
    fs = suite_likelihood.fast_suite
    first = suite_likelihood.members[0]
    th = np.asarray(theta, dtype=float) * first._scale
    w = np.asarray(suite_likelihood.weights, dtype=float)
    R = w.size
    grad = np.zeros(3)
    ss = np.zeros(R)
    rho = np.zeros(R)
    with np.errstate(all="ignore"):
        fail = _grad_kernels.modal_grad(fs._args, fs._mf, th[0], th[1], th[2], fs._h, fs._U, fs._off,
                                        int(fs.substeps), first._ll_factor * w, fs._tol, grad, ss, rho)
    GRADIENT_STATS.add_one(int(fail))
    if fail:
        return None
    if np.any(rho > 1.0):
        # the status of the first record not OK, as the likelihood reports it
        return -np.inf, zero, int(suite_likelihood.evaluate(theta)[1])
    with np.errstate(all="ignore"):
        terms = ss * first._ll_factor * w
        ll = float(np.sum(terms))
    g = grad * first._scale
    if not (np.all(np.isfinite(terms)) and np.isfinite(ll) and np.all(np.isfinite(g))):
        return -np.inf, zero, STATUS_NONFINITE
    return ll, g, STATUS_OK


def modal_general(likelihood, theta):
    """:func:`modal_loglike_and_grad` for any other objective (several quantities, the stroke limit): the
    modal output rows of :class:`~tmd_bayes.physics.fast_outputs.FastOutputs`, differentiated
    (:func:`_grad_kernels.outputs_grad`). None when the modal path gives up (counted)."""
    fo = likelihood.fast_outputs
    th = np.asarray(theta, dtype=float) * likelihood._scale
    grad = np.zeros(3)
    res = np.zeros(3)
    with np.errstate(all="ignore"):
        fail = _grad_kernels.outputs_grad(fo._args, fo._mf, th[0], th[1], th[2], fo._h, int(fo.substeps), fo._E0,
                                          fo._E1, fo._E2, fo._D, fo._rf, fo._tol, bool(fo.stroke), fo._u, grad, res)
    GRADIENT_STATS.add_one(int(fail))
    if fail:
        return None
    zero = np.zeros(3)
    ss, peak, rho = (float(x) for x in res)
    if rho > 1.0:
        return -np.inf, zero, STATUS_UNSTABLE
    limit = likelihood.objective.stroke_limit
    if not (np.isfinite(ss) and (limit is None or np.isfinite(peak))):
        return -np.inf, zero, STATUS_NONFINITE
    if limit is not None and peak > limit:
        return -np.inf, zero, STATUS_STROKE
    ll = -0.5 * ss
    g = grad * likelihood._scale
    if not (np.isfinite(ll) and np.all(np.isfinite(g))):
        return -np.inf, zero, STATUS_NONFINITE
    return ll, g, STATUS_OK


def dense_loglike_and_grad(likelihood, theta, *, check_stability=True):
    """Log-likelihood and its exact gradient for the RK4 recurrence by the dense adjoint (the reference
    implementation, and the fallback of :func:`loglike_and_grad`).

    Parameters
    ----------
    likelihood : Likelihood
        Only its ``building``, ``record``, ``sigma``, ``tmd_floor`` and ``substeps`` are used.
    theta : array_like, shape (3,)
        (m_d fraction, k_d MN/m, c_d MN·s/m).
    check_stability : bool
        Test the RK4 spectral radius first (False: the caller already knows θ is stable, e.g.
        ``likelihood.evaluate`` returned OK; an unstable θ then shows as STATUS_NONFINITE or a
        huge value).

    Returns
    -------
    loglike : float
        Equal (to rounding) to ``likelihood.evaluate(theta)[0]``; -inf unless status is OK.
    grad : ndarray, shape (3,)
        d log L / dθ in paper units (per unit fraction, per MN/m, per MN·s/m); zeros (finite)
        wherever loglike is -inf.
    status : int
        The likelihood status code (STATUS_OK, STATUS_OUT_OF_SUPPORT, STATUS_UNSTABLE, STATUS_NONFINITE).
    """
    if getattr(likelihood, "method", "rk4") != "rk4":
        raise ValueError(f"the exact gradient is of the RK4 recurrence; this likelihood uses method = "
                         f"{likelihood.method} (use method = rk4, or a gradient-free sampler)")
    zero = np.zeros(3)
    if not in_support(theta):
        return -np.inf, zero, STATUS_OUT_OF_SUPPORT
    theta = np.asarray(theta, dtype=float)
    building, record = likelihood.building, likelihood.record
    dt, substeps = record.dt, likelihood.substeps
    A, B, dA = state_matrix_and_derivatives(building, theta, likelihood.tmd_floor)
    if check_stability and rk4_spectral_radius(A, dt, substeps) > 1.0:
        return -np.inf, zero, STATUS_UNSTABLE
    Phi, G0, G1, dPhi, dG0, dG1 = rk4_map_derivatives(A, B, dA, dt, substeps)
    u = np.ascontiguousarray(record.acc, dtype=float)
    N, d = u.size, A.shape[0]
    Z = np.empty((N, d))
    objective = getattr(likelihood, "objective", None)
    if objective is not None and not objective.is_paper:
        return _general(likelihood, objective, A, B, dA, Phi, G0, G1, dPhi, dG0, dG1, u, Z)
    with np.errstate(over="ignore", invalid="ignore"):
        _grad_kernels.forward_states(np.ascontiguousarray(Phi.T), G0, G1, u, Z)
        top = top_index(building)
        y = np.ascontiguousarray(Z[:, top])
        scale = 1.0 / likelihood.sigma ** 2
        ll = -0.5 * scale * float(np.dot(y, y))
        if not (np.all(np.isfinite(y)) and np.isfinite(ll)):
            return -np.inf, zero, STATUS_NONFINITE
        Lam = np.empty((N, d))
        _grad_kernels.adjoint_states(np.ascontiguousarray(Phi), y, top, scale, Lam)
        L1 = Lam[1:]
        S = L1.T @ Z[:-1]
        s0 = L1.T @ u[:-1]
        s1 = L1.T @ u[1:]
        grad = np.einsum("jab,ab->j", dPhi, S) + dG0 @ s0 + dG1 @ s1
    if not np.all(np.isfinite(grad)):
        return -np.inf, zero, STATUS_NONFINITE
    return ll, grad, STATUS_OK


def _general(likelihood, objective, A, B, dA, Phi, G0, G1, dPhi, dG0, dG1, u, Z):
    """:func:`loglike_and_grad` for any objective (several quantities, the stroke limit)."""
    zero = np.zeros(3)
    rows = objective.weighted_rows(likelihood.building, likelihood.tmd_floor)
    C, D = rows.matrices(A, B)
    with np.errstate(over="ignore", invalid="ignore"):
        _grad_kernels.forward_states(np.ascontiguousarray(Phi.T), G0, G1, u, Z)
        if not np.all(np.isfinite(Z)):
            return -np.inf, zero, STATUS_NONFINITE
        if objective.stroke_limit is not None:
            st = output_rows("stroke", likelihood.building, likelihood.tmd_floor).S[0]
            if float(np.max(np.abs(Z @ st))) > objective.stroke_limit:
                return -np.inf, zero, STATUS_STROKE
        Y = Z @ C.T + u[:, None] * D
        ll = -0.5 * float(np.sum(Y * Y))
        if not np.isfinite(ll):
            return -np.inf, zero, STATUS_NONFINITE
        G = np.ascontiguousarray(-(Y @ C))
        Lam = np.empty_like(Z)
        _grad_kernels.adjoint_general(np.ascontiguousarray(Phi), G, Lam)
        L1 = Lam[1:]
        S = L1.T @ Z[:-1]
        s0 = L1.T @ u[:-1]
        s1 = L1.T @ u[1:]
        grad = np.einsum("jab,ab->j", dPhi, S) + dG0 @ s0 + dG1 @ s1
        dC = rows.derivative(dA)          # (3, r, d); nonzero only for acceleration rows
        grad -= np.einsum("jra,ra->j", dC, Y.T @ Z)
    if not np.all(np.isfinite(grad)):
        return -np.inf, zero, STATUS_NONFINITE
    return ll, grad, STATUS_OK
