"""Compiled (numba) output kernels of the response quantities on the dense RK4 map.

The likelihood of any objective needs, per θ, Σ_n |C z[n] + D u[n]|² (σ folded into C, D) and the peak
damper stroke max_n |z[n]_d - z[n]_f|: computed on the fly during the recurrence, no state history stored
and no BLAS call (on two shared cores a small OpenBLAS product costs more than the whole recurrence).
Serial, ``cache=True``, ``nogil=True``, as :mod:`tmd_bayes.physics._kernels`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["dense_misfit"]


@njit(cache=True, nogil=True, error_model="numpy")
def dense_misfit(PhiT, G0, G1, u, C, D, sd, sf):  # pragma: no cover - compiled
    """z[0] = 0, z[n+1] = Phi z[n] + G0 u[n] + G1 u[n+1]; returns (Σ_n Σ_r (C z[n] + D u[n])_r², peak stroke).

    PhiT (d, d) Phi transposed, C-contiguous; C (r, d), D (r,); the stroke is |z_sd - z_sf| (sd < 0: none,
    the peak is then 0). A non-finite state makes the sum non-finite (the caller checks).
    """
    d = PhiT.shape[0]
    N = u.shape[0]
    R = C.shape[0]
    x = np.zeros(d)
    xn = np.empty(d)
    ss = 0.0
    peak = 0.0
    for r in range(R):
        y = D[r] * u[0]
        ss += y * y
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
        for r in range(R):
            y = D[r] * un1
            for i in range(d):
                y += C[r, i] * x[i]
            ss += y * y
        if sd >= 0:
            s = abs(x[sd] - x[sf])
            if s > peak or not s == s:
                peak = s
    return ss, peak
