"""Time integrators for linear time-invariant systems  z' = A z + B u(t).

The input u is a sampled signal u[0..N-1] at step dt, linearly interpolated between samples
(so the RK4 half-step value is (u[n] + u[n+1]) / 2).

* :func:`rk4_reference` -- the paper's classic RK4, written as a plain per-step numpy loop.
  This is the reference implementation every faster path is tested against.
* :func:`rk4_map` -- the same RK4 step written as its exact one-step map
  ``z[n+1] = Phi z[n] + G0 u[n] + G1 u[n+1]`` (Phi is the RK4 matrix polynomial of h A).
* :func:`foh_map` -- the exact discretization for a linearly interpolated input
  ("first-order hold"), from the matrix exponential of the augmented system.
* :func:`run_map` -- runs a one-step map over a signal.
* :func:`rk4_spectral_radius` -- the stability test of the RK4 one-step map.
* :func:`rk4` -- a generic RK4 for any right-hand side f(t, y), used for the two-mass system.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

__all__ = ["rk4", "rk4_reference", "rk4_map", "foh_map", "run_map", "rk4_polynomial",
           "rk4_spectral_radius", "input_at"]


def rk4(f, y0, t, args=()):
    """Classic RK4 for y' = f(t, y, ``*args``) on the grid t.

    Parameters
    ----------
    f : callable
        ``f(t, y, *args) -> dy/dt``, arrays of shape (d,).
    y0 : array_like, shape (d,)
    t : array_like, shape (N,)
        Increasing times; the step may vary.

    Returns
    -------
    ndarray, shape (N, d)
    """
    t = np.asarray(t, dtype=float)
    y = np.empty((t.size, np.size(y0)))
    y[0] = y0
    for i in range(t.size - 1):
        h = t[i + 1] - t[i]
        yi = y[i]
        k1 = f(t[i], yi, *args)
        k2 = f(t[i] + h / 2, yi + h / 2 * k1, *args)
        k3 = f(t[i] + h / 2, yi + h / 2 * k2, *args)
        k4 = f(t[i] + h, yi + h * k3, *args)
        y[i + 1] = yi + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return y


def input_at(u0, u1, frac):
    """Linear interpolation between consecutive samples at fraction ``frac`` in [0, 1]."""
    return u0 + frac * (u1 - u0)


def rk4_reference(A, B, u, dt, substeps=1, z0=None):
    """The paper's RK4 for z' = A z + B u(t), one numpy step at a time.

    Parameters
    ----------
    A : ndarray, shape (d, d)
    B : ndarray, shape (d,)
    u : ndarray, shape (N,)
        Input samples at t = 0, dt, ..., (N-1) dt (m/s^2 for ground acceleration).
    dt : float
        Sample step in s.
    substeps : int
        RK4 steps per sample interval (h = dt / substeps); input linearly interpolated.
    z0 : ndarray, shape (d,), optional
        Initial state (default zero).

    Returns
    -------
    ndarray, shape (N, d)
        The state at the sample times. Overflow in an unstable step gives inf/NaN here; check
        :func:`rk4_spectral_radius` first.
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    u = np.asarray(u, dtype=float)
    d = A.shape[0]
    h = dt / substeps
    z = np.zeros((u.size, d))
    if z0 is not None:
        z[0] = z0
    x = z[0].copy()
    for n in range(u.size - 1):
        for j in range(substeps):
            ua = input_at(u[n], u[n + 1], j / substeps)
            um = input_at(u[n], u[n + 1], (j + 0.5) / substeps)
            ub = input_at(u[n], u[n + 1], (j + 1) / substeps)
            k1 = A @ x + B * ua
            k2 = A @ (x + h / 2 * k1) + B * um
            k3 = A @ (x + h / 2 * k2) + B * um
            k4 = A @ (x + h * k3) + B * ub
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        z[n + 1] = x
    return z


def rk4_polynomial(x):
    """The RK4 stability polynomial R(x) = 1 + x + x^2/2 + x^3/6 + x^4/24 (x = h lambda)."""
    return 1 + x * (1 + x * (1 / 2 + x * (1 / 6 + x / 24)))


def rk4_map(A, B, dt, substeps=1):
    """The exact one-step map of :func:`rk4_reference` over one sample interval.

    Returns
    -------
    Phi : ndarray, shape (d, d)
    G0, G1 : ndarray, shape (d,)
        ``z[n+1] = Phi z[n] + G0 u[n] + G1 u[n+1]`` reproduces the per-step loop to rounding.
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    d = A.shape[0]
    h = dt / substeps
    hA = h * A
    I = np.eye(d)
    # one RK4 step as matrices: x+ = P x + q(ua, um, ub)
    P = I + hA @ (I + hA @ (I / 2 + hA @ (I / 6 + hA / 24)))
    # input terms of one step: coefficients of ua, um, ub
    b = B
    k1a = b
    k2a = hA / 2 @ k1a
    k3a = hA / 2 @ k2a
    k4a = hA @ k3a
    ca = h / 6 * (k1a + 2 * k2a + 2 * k3a + k4a)
    k2m = b
    k3m = hA / 2 @ k2m + b
    k4m = hA @ k3m
    cm = h / 6 * (2 * k2m + 2 * k3m + k4m)
    cb = h / 6 * b
    Phi = I.copy()
    G0 = np.zeros(d)
    G1 = np.zeros(d)
    for j in range(substeps):
        fa, fm, fb = j / substeps, (j + 0.5) / substeps, (j + 1) / substeps
        Phi = P @ Phi
        G0 = P @ G0 + ca * (1 - fa) + cm * (1 - fm) + cb * (1 - fb)
        G1 = P @ G1 + ca * fa + cm * fm + cb * fb
    return Phi, G0, G1


def foh_map(A, B, dt):
    """Exact discretization of z' = A z + B u for u linear between samples (first-order hold).

    expm of the augmented matrix [[A dt, B dt, 0], [0, 0, 1], [0, 0, 0]] gives
    [[Phi, Ga, Gb], ...]; then z[n+1] = Phi z[n] + (Ga - Gb) u[n] + Gb u[n+1].

    Returns
    -------
    Phi : ndarray, shape (d, d); G0, G1 : ndarray, shape (d,)
    """
    A = np.asarray(A, dtype=float)
    d = A.shape[0]
    Maug = np.zeros((d + 2, d + 2))
    Maug[:d, :d] = A * dt
    Maug[:d, d] = np.asarray(B, dtype=float) * dt
    Maug[d, d + 1] = 1.0
    E = scipy.linalg.expm(Maug)
    Phi, Ga, Gb = E[:d, :d], E[:d, d], E[:d, d + 1]
    return Phi, Ga - Gb, Gb


def run_map(Phi, G0, G1, u, z0=None):
    """Run z[n+1] = Phi z[n] + G0 u[n] + G1 u[n+1] over the samples u.

    Returns
    -------
    ndarray, shape (N, d)
    """
    u = np.asarray(u, dtype=float)
    d = Phi.shape[0]
    z = np.zeros((u.size, d))
    if z0 is not None:
        z[0] = z0
    PhiT = np.ascontiguousarray(Phi.T)
    # input contribution of every step at once, then the homogeneous recurrence
    forcing = np.outer(u[:-1], G0) + np.outer(u[1:], G1)
    x = z[0].copy()
    with np.errstate(over="ignore", invalid="ignore"):
        for n in range(u.size - 1):
            x = x @ PhiT + forcing[n]
            z[n + 1] = x
    return z


def rk4_spectral_radius(A, dt, substeps=1):
    """Spectral radius of the RK4 one-step map over one sample interval.

    RK4 is stable for this linear system exactly when the value is <= 1 (> 1: the discrete
    response grows without bound even though the physical system is damped).
    """
    lam = np.linalg.eigvals(np.asarray(A, dtype=float))
    return float(np.max(np.abs(rk4_polynomial(lam * dt / substeps))) ** substeps)
