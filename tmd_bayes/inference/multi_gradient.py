"""Exact gradient of the RK4 log-likelihood with K dampers, for every damper parameter.

The dense adjoint of :mod:`tmd_bayes.inference.gradient`, generalised: the state matrix A of building + K dampers
(:func:`tmd_bayes.physics.multi.assemble_dampers`) has the derivatives (per damper i on floor f_i, DOF n + i)

    dA/dm_d,i : row n + i of -M^-1 K and -M^-1 C times -1/m_d,i (d(-1/m)/dm = 1/m^2 on K, C's row)
    dA/dk_d,i : -M^-1 (e_f - e_(n+i)) (e_f - e_(n+i))^T in the displacement block
    dA/dc_d,i : the same pattern in the velocity block

(times the building's mass for a fraction, 1e6 for MN); from :data:`TRIDIAGONAL_FROM_FLOORS` floors up, where an
O(n) bound certifies RK4 stable, the adjoint of the K-damper tridiagonal RK4 loop instead (O(n + K) per step, no
dense map, no BLAS: :func:`tmd_bayes.inference._grad_kernels.tridiag_grad_multi`). In the dense adjoint, the RK4
map's derivatives along all 3K directions come
from :func:`tmd_bayes.inference.gradient.rk4_map_derivatives`, and one forward and one adjoint pass of the
recurrence (:mod:`tmd_bayes.inference._grad_kernels`) give d log L / dθ. With a mass budget the masses are
m_d,i = b s_i(v) (stick-breaking, :func:`tmd_bayes.inference.multi.shares`) and the chain rule through
ds/dv (:func:`share_jacobian`) gives the gradient in v. Exact for the discrete recurrence (checked against
finite differences of the fast path's likelihood in the tests).
"""

from __future__ import annotations

import numpy as np

from tmd_bayes.inference import _grad_kernels
from tmd_bayes.inference.gradient import rk4_map_derivatives
from tmd_bayes.inference.likelihood import STATUS_NONFINITE, STATUS_OK, STATUS_OUT_OF_SUPPORT, STATUS_UNSTABLE
from tmd_bayes.physics.integrators import rk4_spectral_radius
from tmd_bayes.physics.multi import assemble_dampers, damper_floors
from tmd_bayes.physics.structure import MEGA, state_space, top_index

__all__ = ["state_matrix_and_derivatives_multi", "share_jacobian", "loglike_and_grad_multi"]


def state_matrix_and_derivatives_multi(building, tmds):
    """A, B and dA (3K, d, d): the derivatives per damper i in the order (m_d,i fraction, k_d,i MN/m,
    c_d,i MN·s/m), i = 1..K (the paper's units)."""
    M, C, K = assemble_dampers(building, tmds)
    A, B = state_space(M, C, K)
    ndof = M.shape[0]
    n = building.n_floors
    floors = damper_floors(building, tmds)
    minv = 1.0 / np.diag(M)
    dA = np.zeros((3 * len(tmds),) + A.shape)
    for i, (t, f) in enumerate(zip(tmds, floors)):
        r = n + i
        dA[3 * i, ndof + r, :ndof] = K[r] / t.mass ** 2 * building.total_mass
        dA[3 * i, ndof + r, ndof:] = C[r] / t.mass ** 2 * building.total_mass
        pattern = np.zeros((ndof, ndof))
        pattern[f, f] = pattern[r, r] = 1.0
        pattern[f, r] = pattern[r, f] = -1.0
        dA[3 * i + 1, ndof:, :ndof] = -minv[:, None] * pattern * MEGA
        dA[3 * i + 2, ndof:, ndof:] = -minv[:, None] * pattern * MEGA
    return A, B, dA


def share_jacobian(v, s) -> np.ndarray:
    """ds/dv (K, K - 1) of the stick-breaking shares s(v) (:func:`tmd_bayes.inference.multi.shares`), given
    ``v`` and its shares ``s`` (handed in: :mod:`tmd_bayes.inference.multi` imports this module, not the other
    way round)."""
    v = np.asarray(v, dtype=float)
    s = np.asarray(s, dtype=float)
    K = s.size
    J = np.zeros((K, K - 1))
    for i in range(K):
        for l in range(K - 1):
            if l < i:
                J[i, l] = -s[i] / (1.0 - v[l])
            elif l == i:
                J[i, l] = s[i] / v[i]
    return J


def loglike_and_grad_multi(likelihood, theta):
    """(log L, d log L / dθ, status) for a :class:`~tmd_bayes.inference.multi.MultiLikelihood` at θ (its
    parameterisation: 3K, or 3K - 1 with a mass budget); the gradient is zero wherever log L is -inf.
    The paper's top-displacement objective only (a likelihood with another objective raises ValueError)."""
    if getattr(likelihood, "objective", None) is not None:
        raise ValueError("loglike_and_grad_multi: the exact gradient with several dampers is the top-displacement "
                         "objective's only (this likelihood has another [likelihood] objective)")
    th = np.asarray(theta, dtype=float)
    zero = np.zeros(th.size)
    si = likelihood.theta_si(th)
    if si is None:
        return -np.inf, zero, STATUS_OUT_OF_SUPPORT
    building = likelihood.building
    out = _tridiagonal(likelihood, si) if building.n_floors >= TRIDIAGONAL_FROM_FLOORS else None
    if out is None:
        out = _dense(likelihood, si)
    ll, g, status = out
    if status != STATUS_OK:
        return -np.inf, zero, status
    k = likelihood.k
    if likelihood.mass_budget is None:
        grad = g
    else:
        gm = g[0::3]
        J = share_jacobian(th[:k - 1], si[:, 0] / (building.total_mass * likelihood.mass_budget)) * \
            likelihood.mass_budget
        grad = np.concatenate([gm @ J, np.column_stack([g[1::3], g[2::3]]).ravel()])
    if not np.all(np.isfinite(grad)):
        return -np.inf, zero, STATUS_NONFINITE
    return ll, grad, STATUS_OK


#: from this many floors the K-damper gradient is the tridiagonal adjoint (O(n + K) per step) where the O(n)
#: bound certifies RK4 stable; below, the dense adjoint (O(d^2) per step) is faster. Measured (CPU per call, one
#: thread, two dampers, El Centro, height family): dense 0.61 / 1.0 / 1.6 / 11.0 ms at 10 / 16 / 20 / 50 floors,
#: tridiagonal 1.0 / 1.1 / 1.2 / 1.4 ms
TRIDIAGONAL_FROM_FLOORS = 20


def _tridiagonal(likelihood, si):
    """(log L, g (3K,) per damper in paper units, status) by the adjoint of the K-damper tridiagonal RK4 loop
    (:func:`tmd_bayes.inference._grad_kernels.tridiag_grad_multi`), or None where the O(n) stability bound does
    not certify RK4 stable (the dense adjoint then decides from the eigenvalues)."""
    fm = likelihood.fast
    b = likelihood.building
    md, kk, cc = (np.ascontiguousarray(si[:, i]) for i in range(3))
    f0 = np.array(fm.floors, dtype=np.int64) - 1
    if fm.rk4_bound(si) > 1.0:
        return None
    m, k, c = (np.ascontiguousarray(a, dtype=float) for a in (b.masses, b.stiffnesses, b.dampings))
    factor = -1.0 / (2.0 * likelihood.sigma ** 2)
    grad = np.zeros((md.size, 3))
    with np.errstate(all="ignore"):
        ss = _grad_kernels.tridiag_grad_multi(m, k, c, f0, md, kk, cc, float(likelihood.record.dt), fm._substeps,
                                              fm._u, factor, grad)
    ll = factor * float(ss)
    if not (np.isfinite(ll) and np.all(np.isfinite(grad))):
        return -np.inf, None, STATUS_NONFINITE
    return ll, (grad * np.array([b.total_mass, MEGA, MEGA])).ravel(), STATUS_OK


def _dense(likelihood, si):
    """(log L, g (3K,) per damper in paper units, status) by the dense adjoint (module docstring)."""
    building, record = likelihood.building, likelihood.record
    tmds = likelihood.fast.tmds(si)
    A, B, dA = state_matrix_and_derivatives_multi(building, tmds)
    dt, substeps = record.dt, likelihood.substeps
    if rk4_spectral_radius(A, dt, substeps) > 1.0:
        return -np.inf, None, STATUS_UNSTABLE
    Phi, G0, G1, dPhi, dG0, dG1 = rk4_map_derivatives(A, B, dA, dt, substeps)
    u = np.ascontiguousarray(record.acc, dtype=float)
    N, d = u.size, A.shape[0]
    Z = np.empty((N, d))
    with np.errstate(over="ignore", invalid="ignore"):
        _grad_kernels.forward_states(np.ascontiguousarray(Phi.T), G0, G1, u, Z)
        top = top_index(building)
        y = np.ascontiguousarray(Z[:, top])
        scale = 1.0 / likelihood.sigma ** 2
        ll = -0.5 * scale * float(np.dot(y, y))
        if not (np.all(np.isfinite(y)) and np.isfinite(ll)):
            return -np.inf, None, STATUS_NONFINITE
        Lam = np.empty((N, d))
        _grad_kernels.adjoint_states(np.ascontiguousarray(Phi), y, top, scale, Lam)
        L1 = Lam[1:]
        S = L1.T @ Z[:-1]
        g = np.einsum("jab,ab->j", dPhi, S) + dG0 @ (L1.T @ u[:-1]) + dG1 @ (L1.T @ u[1:])  # (3K,) per damper
    return ll, g, STATUS_OK
