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
