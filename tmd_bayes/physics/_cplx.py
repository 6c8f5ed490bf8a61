"""Two complex helpers of the compiled solvers (:mod:`_secular`, :mod:`_pencil`, the rank-K kernels): |z|^2
and a 1/z that never raises."""

from __future__ import annotations

import numpy as np
from numba import njit

_jit = njit(cache=True, nogil=True, error_model="numpy")


@_jit
def _abs2(z):
    return z.real * z.real + z.imag * z.imag


@_jit
def _inv(z):
    """1/z for complex z; 1/0 = inf (numba raises on a complex division by zero)."""
    d = z.real * z.real + z.imag * z.imag
    if d > 1e-290 and d < 1e290:
        r = 1.0 / d  # one division, two products (the division is the slow part of every sum here)
        return complex(z.real * r, -z.imag * r)
    a = max(abs(z.real), abs(z.imag))
    if a == 0.0:
        return complex(np.inf, 0.0)
    if a == np.inf:
        return 0j
    zr = z.real / a
    zi = z.imag / a
    dd = zr * zr + zi * zi
    return complex(zr / dd / a, -zi / dd / a)
