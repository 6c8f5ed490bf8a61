"""Exact gradient of the RK4 log-likelihood with respect to θ = (m_d fraction, k_d MN/m, c_d MN·s/m).

"Exact" means exact for the discrete recurrence the likelihood evaluates, not for the ODE::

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

import numpy as np

from tmd_bayes.inference import _grad_kernels
from tmd_bayes.physics.integrators import rk4_map, rk4_spectral_radius
from tmd_bayes.physics.quantities import output_rows
from tmd_bayes.inference.likelihood import (STATUS_NONFINITE, STATUS_OK, STATUS_OUT_OF_SUPPORT, STATUS_STROKE,
                                            STATUS_UNSTABLE, theta_to_si)
from tmd_bayes.physics.structure import MEGA, TMD, assemble, state_space, top_index
from tmd_bayes.procs import single_threaded_linalg

__all__ = ["state_matrix_and_derivatives", "rk4_map_derivatives", "rk4_map_derivatives_blocks", "loglike_and_grad",
           "in_support"]


def in_support(theta) -> bool:
    """The likelihood's support: shape (3,), finite, every component > 0 (as ``Likelihood``)."""
    t = np.asarray(theta, dtype=float)
    return t.shape == (3,) and bool(np.all(np.isfinite(t))) and bool(np.all(t > 0))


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


def rk4_map_derivatives_blocks(A, B, dA, dt, substeps=1):
    """:func:`rk4_map_derivatives` from ``rk4_map`` on block-triangular pairs (slower; a check).

    For any polynomial f, f([[A, E], [0, A]]) = [[f(A), Df(A)[E]], [0, f(A)]]; so ``rk4_map`` of
    ([[A, dA_j], [0, A]], [0; B]) holds (dPhi_j, dG0_j, dG1_j) in its upper blocks.
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    d = A.shape[0]
    p = dA.shape[0]
    Phi, G0, G1 = rk4_map(A, B, dt, substeps)
    dPhi = np.empty((p, d, d))
    dG0 = np.empty((p, d))
    dG1 = np.empty((p, d))
    Aaug = np.zeros((2 * d, 2 * d))
    Aaug[:d, :d] = A
    Aaug[d:, d:] = A
    Baug = np.concatenate([np.zeros(d), B])
    for j in range(p):
        Aaug[:d, d:] = dA[j]
        P, g0, g1 = rk4_map(Aaug, Baug, dt, substeps)
        dPhi[j] = P[:d, d:]
        dG0[j] = g0[:d]
        dG1[j] = g1[:d]
    return Phi, G0, G1, dPhi, dG0, dG1


_GRAD_WARM = False


def loglike_and_grad(likelihood, theta, *, check_stability=True):
    """Log-likelihood and its exact gradient (see :func:`_loglike_and_grad`); the first call in a process says
    so on stderr if the gradient kernels compile (:func:`tmd_bayes.physics.compile_notice.compiling`)."""
    global _GRAD_WARM
    single_threaded_linalg()
    if _GRAD_WARM:
        return _loglike_and_grad(likelihood, theta, check_stability=check_stability)
    from tmd_bayes.physics.compile_notice import compiling

    with compiling("the gradient kernels", key="gradient"):
        out = _loglike_and_grad(likelihood, theta, check_stability=check_stability)
    _GRAD_WARM = True
    return out


def _loglike_and_grad(likelihood, theta, *, check_stability=True):
    """Log-likelihood and its exact gradient for the RK4 recurrence.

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
