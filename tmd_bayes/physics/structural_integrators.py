"""Structural-dynamics time integrators for  M x'' + C x' + K x = -M r a_g(t), as plain per-step loops.

The structural engineer's methods, beside the paper's RK4 (:mod:`tmd_bayes.physics.integrators`), on the same
input convention: the ground acceleration is a sampled signal u[0..N-1] at step dt, linearly interpolated
between samples, and every method may take ``substeps`` steps of h = dt / substeps per sample interval.

* ``newmark``             Newmark-β average acceleration (γ = 1/2, β = 1/4): unconditionally stable, order 2,
                          no numerical damping (OpenSees' usual choice).
* ``newmark-linear``      Newmark-β linear acceleration (γ = 1/2, β = 1/6): order 2, stable for
                          h < 2√3 / ω_max.
* ``central-difference``  the explicit central difference (three-level form, velocity (x[k+1] - x[k-1]) / 2h):
                          order 2, stable for h < 2 / ω_max.
* ``generalized-alpha``   Chung & Hulbert (1993) with spectral radius at infinity ρ∞ in [0, 1]
                          (α_m = (2ρ∞ - 1)/(ρ∞ + 1), α_f = ρ∞/(ρ∞ + 1), γ = 1/2 - α_m + α_f,
                          β = (1 - α_m + α_f)² / 4): unconditionally stable, order 2, high-frequency dissipation.

ω_max is the largest undamped natural frequency (K φ = ω² M φ). The Newmark family (including generalized-α)
shares one step, :func:`_alpha_step`, in the acceleration form; central difference has its own
(:func:`_cd_step`). The stability of any method is decided from its amplification matrix (the one-step map of
the free system, built by applying the same step to unit states): spectral radius > 1 is unstable, and
:func:`integrate` then integrates nothing and says which limit was broken — never a NaN.

References: Newmark (1959); Hughes, *The Finite Element Method* (1987), ch. 9; Chung & Hulbert, J. Appl. Mech.
60 (1993) 371-375; Chopra, *Dynamics of Structures*, ch. 5.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg

__all__ = ["STRUCTURAL_METHODS", "DEFAULT_RHO_INF", "Scheme", "scheme", "generalized_alpha_parameters",
           "omega_max", "critical_step", "amplification_matrix", "spectral_radius", "StructuralResult",
           "integrate", "run_loop", "newmark_reference", "central_difference_reference", "sample_map"]

STRUCTURAL_METHODS = ("newmark", "newmark-linear", "central-difference", "generalized-alpha")

#: generalized-α's spectral radius at infinite frequency when none is given (mild high-frequency damping)
DEFAULT_RHO_INF = 0.9

#: spectral radii up to 1 + this are taken as stable (an undamped mode of an energy-conserving scheme is at 1)
_RHO_TOL = 1e-9


@dataclass(frozen=True)
class Scheme:
    """Constants of one method of the Newmark family (α_m = α_f = 0 for plain Newmark).

    ``omega_h_crit`` is the stability limit of ω_max h for the undamped system (inf: unconditionally stable).
    """

    name: str
    gamma: float
    beta: float
    alpha_m: float = 0.0
    alpha_f: float = 0.0
    omega_h_crit: float = math.inf
    limit_text: str = ""


def generalized_alpha_parameters(rho_inf: float) -> tuple[float, float, float, float]:
    """(α_m, α_f, γ, β) of Chung & Hulbert's generalized-α for ρ∞ in [0, 1]."""
    rho = float(rho_inf)
    if not 0.0 <= rho <= 1.0:
        raise ValueError(f"rho_inf must be in [0, 1], got {rho_inf!r}")
    am = (2 * rho - 1) / (rho + 1)
    af = rho / (rho + 1)
    gamma = 0.5 - am + af
    beta = 0.25 * (1 - am + af) ** 2
    return am, af, gamma, beta


def scheme(method: str, rho_inf: float = DEFAULT_RHO_INF) -> Scheme:
    """The constants of ``method`` (one of :data:`STRUCTURAL_METHODS`).

    Central difference is the Newmark member γ = 1/2, β = 0 (the same displacements as its three-level
    form); its Scheme is used for the stability limit, its loop is :func:`central_difference_reference`.
    """
    if method == "newmark":
        return Scheme(method, 0.5, 0.25)
    if method == "newmark-linear":
        return Scheme(method, 0.5, 1 / 6, omega_h_crit=2 * math.sqrt(3), limit_text="2*sqrt(3)/omega_max")
    if method == "central-difference":
        return Scheme(method, 0.5, 0.0, omega_h_crit=2.0, limit_text="2/omega_max")
    if method == "generalized-alpha":
        am, af, g, b = generalized_alpha_parameters(rho_inf)
        return Scheme(f"{method}", g, b, am, af)
    raise ValueError(f"method must be one of {', '.join(STRUCTURAL_METHODS)}, got {method!r}")


def omega_max(M, K) -> float:
    """Largest undamped natural frequency in rad/s (K φ = ω² M φ)."""
    w2 = scipy.linalg.eigh(np.asarray(K, float), np.asarray(M, float), eigvals_only=True)
    return float(math.sqrt(max(float(w2[-1]), 0.0)))


def critical_step(method: str, M, K, rho_inf: float = DEFAULT_RHO_INF) -> float:
    """The largest stable step in s of ``method`` for the undamped system (inf if unconditionally stable)."""
    s = scheme(method, rho_inf)
    if math.isinf(s.omega_h_crit):
        return math.inf
    return s.omega_h_crit / omega_max(M, K)


def _alpha_step(x, v, a, p_af, h, s: Scheme, M, C, K, Keff_inv):
    """One step of the Newmark / generalized-α family in acceleration form.

    Equilibrium at t + (1 - α) h:  (1-α_m) M a1 + α_m M a + C [(1-α_f) v1 + α_f v] + K [(1-α_f) x1 + α_f x]
    = p(t + (1-α_f) h), with x1 = x + h v + h² [(1/2 - β) a + β a1] and v1 = v + h [(1 - γ) a + γ a1].
    Works on states of shape (n,) or (n, k) (k columns at once).
    """
    x_pred = x + h * v + (h * h * (0.5 - s.beta)) * a
    v_pred = v + (h * (1.0 - s.gamma)) * a
    af = s.alpha_f
    rhs = p_af - s.alpha_m * (M @ a) - C @ ((1 - af) * v_pred + af * v) - K @ ((1 - af) * x_pred + af * x)
    a1 = Keff_inv @ rhs
    return x_pred + (s.beta * h * h) * a1, v_pred + (s.gamma * h) * a1, a1


def _alpha_keff_inv(h, s: Scheme, M, C, K):
    af = s.alpha_f
    Keff = (1 - s.alpha_m) * M + ((1 - af) * s.gamma * h) * C + ((1 - af) * s.beta * h * h) * K
    return scipy.linalg.inv(Keff)


def _cd_matrices(h, M, C, K):
    """Central difference: (M/h² + C/2h) x[k+1] = p[k] - (K - 2M/h²) x[k] - (M/h² - C/2h) x[k-1]."""
    Khat_inv = scipy.linalg.inv(M / h ** 2 + C / (2 * h))
    return Khat_inv, K - 2 * M / h ** 2, M / h ** 2 - C / (2 * h)


def _cd_step(x, x_prev, p, Khat_inv, Kb, Ka):
    return Khat_inv @ (p - Kb @ x - Ka @ x_prev)


def amplification_matrix(method: str, M, C, K, h: float, rho_inf: float = DEFAULT_RHO_INF) -> np.ndarray:
    """The one-step map of the free system (no load): (x, v, a) -> (x1, v1, a1) for the Newmark family,
    (x[k], x[k-1]) -> (x[k+1], x[k]) for central difference. Built by applying the step to unit states."""
    M, C, K = (np.asarray(X, dtype=float) for X in (M, C, K))
    n = M.shape[0]
    if method == "central-difference":
        mats = _cd_matrices(h, M, C, K)
        I, Z = np.eye(n), np.zeros((n, n))
        top = np.hstack([_cd_step(I, Z, 0.0, *mats), _cd_step(Z, I, 0.0, *mats)])
        return np.vstack([top, np.hstack([I, Z])])
    s = scheme(method, rho_inf)
    Kinv = _alpha_keff_inv(h, s, M, C, K)
    E = np.eye(3 * n)
    x1, v1, a1 = _alpha_step(E[:n], E[n:2 * n], E[2 * n:], 0.0, h, s, M, C, K, Kinv)
    return np.vstack([x1, v1, a1])


def spectral_radius(method: str, M, C, K, h: float, rho_inf: float = DEFAULT_RHO_INF) -> float:
    """Spectral radius of :func:`amplification_matrix` (> 1: the discrete free response grows)."""
    return float(np.max(np.abs(np.linalg.eigvals(amplification_matrix(method, M, C, K, h, rho_inf)))))


def _check_input(M, C, K, r, u, dt, substeps):
    M, C, K = (np.asarray(X, dtype=float) for X in (M, C, K))
    u = np.asarray(u, dtype=float)
    r = np.ones(M.shape[0]) if r is None else np.asarray(r, dtype=float)
    if int(substeps) != substeps or substeps < 1:
        raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
    if not dt > 0:
        raise ValueError(f"dt must be > 0, got {dt!r}")
    return M, C, K, r, u, int(substeps)


def _initial(n, x0, v0):
    x = np.zeros(n) if x0 is None else np.array(x0, dtype=float)
    v = np.zeros(n) if v0 is None else np.array(v0, dtype=float)
    return x, v


def newmark_reference(M, C, K, u, dt, substeps=1, *, gamma=0.5, beta=0.25, alpha_m=0.0, alpha_f=0.0, r=None,
                      x0=None, v0=None):
    """The Newmark / generalized-α family, one numpy step at a time.

    Parameters
    ----------
    M, C, K : ndarray, shape (n, n)
        Mass (kg), damping (N s/m), stiffness (N/m).
    u : ndarray, shape (N,)
        Ground acceleration samples in m/s^2 at t = 0, dt, ...; the load is -M r u(t), u linear between samples.
    dt : float
        Sample step in s.
    substeps : int
        Steps per sample interval (h = dt / substeps).
    gamma, beta, alpha_m, alpha_f : float
        The scheme's constants (defaults: average acceleration).
    r : ndarray, shape (n,), optional
        Influence vector (default ones: every DOF moves with the ground).
    x0, v0 : ndarray, shape (n,), optional
        Initial displacement and velocity (default zero); the initial acceleration is solved from equilibrium.

    Returns
    -------
    x, v, a : ndarray, shape (N, n)
        Displacement, velocity and acceleration (relative to the ground) at the sample times. An unstable
        scheme overflows to inf/NaN here; check :func:`spectral_radius` first (or use :func:`integrate`).
    """
    M, C, K, r, u, S = _check_input(M, C, K, r, u, dt, substeps)
    s = Scheme("custom", float(gamma), float(beta), float(alpha_m), float(alpha_f))
    n, h = M.shape[0], dt / S
    Mr = M @ r
    Kinv = _alpha_keff_inv(h, s, M, C, K)
    X, V, A = (np.zeros((u.size, n)) for _ in range(3))
    x, v = _initial(n, x0, v0)
    a = np.linalg.solve(M, -Mr * u[0] - C @ v - K @ x)
    X[0], V[0], A[0] = x, v, a
    for k in range(u.size - 1):
        for j in range(S):
            # load at t + (1 - α_f) h, the record linearly interpolated
            frac = (j + 1 - s.alpha_f) / S
            p = -Mr * (u[k] + frac * (u[k + 1] - u[k]))
            x, v, a = _alpha_step(x, v, a, p, h, s, M, C, K, Kinv)
        X[k + 1], V[k + 1], A[k + 1] = x, v, a
    return X, V, A


def central_difference_reference(M, C, K, u, dt, substeps=1, *, r=None, x0=None, v0=None):
    """The explicit central difference, three-level form, one numpy step at a time.

    (M/h² + C/2h) x[k+1] = p[k] - (K - 2M/h²) x[k] - (M/h² - C/2h) x[k-1], started with
    x[-1] = x0 - h v0 + h²/2 a0; velocity (x[k+1] - x[k-1]) / 2h, and at the last sample from equilibrium
    with v = (x[k] - x[k-1]) / h + h/2 a[k]. Same parameters and returns as :func:`newmark_reference`
    (x, v, a). Stable only for h < 2 / ω_max: check :func:`critical_step` first (or use :func:`integrate`).
    """
    M, C, K, r, u, S = _check_input(M, C, K, r, u, dt, substeps)
    n, h = M.shape[0], dt / S
    Mr = M @ r
    mats = _cd_matrices(h, M, C, K)
    X, V, A = (np.zeros((u.size, n)) for _ in range(3))
    x, v = _initial(n, x0, v0)
    a = np.linalg.solve(M, -Mr * u[0] - C @ v - K @ x)
    X[0] = x
    x_prev = x - h * v + 0.5 * h * h * a
    for k in range(u.size - 1):
        for j in range(S):
            p = -Mr * (u[k] + (j / S) * (u[k + 1] - u[k]))
            x_next = _cd_step(x, x_prev, p, *mats)
            if j == 0:  # x is at a sample time: its central velocity and acceleration are known now
                V[k] = (x_next - x_prev) / (2 * h)
                A[k] = (x_next - 2 * x + x_prev) / (h * h)
            x_prev, x = x, x_next
        X[k + 1] = x
    d = (x - x_prev) / h
    a = np.linalg.solve(M + 0.5 * h * C, -Mr * u[-1] - K @ x - C @ d)
    V[-1], A[-1] = d + 0.5 * h * a, a
    return X, V, A


@dataclass(frozen=True, eq=False)
class StructuralResult:
    """Output of :func:`integrate`.

    x, v, a : (N, n) arrays (NaN when unstable); spectral_radius of the one-step map; stable; h the step in s;
    h_crit the method's stability limit for the undamped system (inf if unconditionally stable); omega_max in
    rad/s; reason: why the result is unstable ('' when stable).
    """

    method: str
    x: np.ndarray
    v: np.ndarray
    a: np.ndarray
    spectral_radius: float
    stable: bool
    h: float
    h_crit: float
    omega_max: float
    reason: str = ""


def run_loop(method: str, M, C, K, u, dt, substeps=1, *, rho_inf: float = DEFAULT_RHO_INF, r=None, x0=None,
             v0=None):
    """The plain loop of ``method`` with no stability check: (x, v, a), each (N, n). See :func:`integrate`."""
    if method == "central-difference":
        return central_difference_reference(M, C, K, u, dt, substeps, r=r, x0=x0, v0=v0)
    s = scheme(method, rho_inf)
    return newmark_reference(M, C, K, u, dt, substeps, gamma=s.gamma, beta=s.beta, alpha_m=s.alpha_m,
                             alpha_f=s.alpha_f, r=r, x0=x0, v0=v0)


def integrate(method: str, M, C, K, u, dt, substeps=1, *, rho_inf: float = DEFAULT_RHO_INF, r=None, x0=None,
              v0=None) -> StructuralResult:
    """Run ``method`` (one of :data:`STRUCTURAL_METHODS`) after checking its stability at h = dt / substeps.

    Unstable (spectral radius of the one-step map > 1, e.g. central difference with h >= 2/ω_max): nothing is
    integrated, the arrays are NaN, ``stable`` is False and ``reason`` names the limit and the substeps that
    would satisfy it.
    """
    M, C, K, r, u, S = _check_input(M, C, K, r, u, dt, substeps)
    s = scheme(method, rho_inf)
    h = dt / S
    wmax = omega_max(M, K)
    h_crit = s.omega_h_crit / wmax if math.isfinite(s.omega_h_crit) and wmax > 0 else math.inf
    rho = spectral_radius(method, M, C, K, h, rho_inf)
    stable = rho <= 1.0 + _RHO_TOL
    reason = ""
    if stable:
        X, V, A = run_loop(method, M, C, K, u, dt, S, rho_inf=rho_inf, r=r, x0=x0, v0=v0)
        if not (np.all(np.isfinite(X)) and np.all(np.isfinite(V))):
            stable, reason = False, f"{method}: non-finite response at h = {h:g} s"
    else:
        if math.isfinite(h_crit):
            need = math.floor(dt / h_crit) + 1
            reason = (f"{method} is unstable at h = {h:g} s: its stability limit is h < {s.limit_text} = "
                      f"{h_crit:.6g} s (omega_max = {wmax:.6g} rad/s; spectral radius of the one-step map "
                      f"{rho:.6g} > 1); use substeps >= {need}")
        else:
            reason = f"{method} is unstable at h = {h:g} s (spectral radius of the one-step map {rho:.6g} > 1)"
    if not stable:
        X = V = A = np.full((u.size, M.shape[0]), np.nan)
    return StructuralResult(method, X, V, A, rho, stable, h, h_crit, wmax, reason)


def _compose(A, g, S: int):
    """Over S steps of z -> A z + g w_j (batched: A (..., D, D), g (..., D)): (A^S, s, t) with
    s = sum_j A^(S-1-j) g and t = sum_j j A^(S-1-j) g, by binary splitting (O(log S) products)."""
    D = A.shape[-1]
    eye = np.broadcast_to(np.eye(D), A.shape).copy()
    # result so far (P, s, t, m steps) and the current power-of-two block (Pb, sb, tb, mb)
    P, s, t, m = eye, np.zeros_like(g), np.zeros_like(g), 0
    Pb, sb, tb, mb = A.copy(), g.copy(), np.zeros_like(g), 1

    def mv(X, y):
        return np.einsum("...ij,...j->...i", X, y)

    while S:
        if S & 1:  # append the block after the steps so far: its step indices are offset by m
            P, s, t = Pb @ P, mv(Pb, s) + sb, mv(Pb, t) + tb + m * sb
            m += mb
        S >>= 1
        if S:
            Pb, sb, tb = Pb @ Pb, mv(Pb, sb) + sb, mv(Pb, tb) + tb + mb * sb
            mb *= 2
    return P, s, t


def sample_map(method: str, M, C, K, L, dt: float, substeps: int = 1, rho_inf: float = DEFAULT_RHO_INF):
    """The exact sample-to-sample map of ``method`` with ``substeps`` steps per sample, for the load -L u(t).

    ``M``, ``C``, ``K`` may be batched, shape (..., n, n) (e.g. one 1 x 1 system per mode), ``L`` (..., n) the
    load's pattern (M r for the building). The integrator's loop (:func:`run_loop`) is a linear recurrence;
    over one sample interval it is ``z[k+1] = Phi z[k] + G0 u[k] + G1 u[k+1]`` with the state z = (x, v, a)
    for the Newmark family and (x[k], x[k-1]) for central difference, composed over the substeps by binary
    splitting (O(log substeps) matrix products, so any substep count costs the same).

    Returns
    -------
    Phi : ndarray (..., D, D); G0, G1 : ndarray (..., D); z0 : ndarray (..., D)
        ``z0`` is the initial state per unit u[0] (at rest: the acceleration from equilibrium, and for central
        difference the fictitious x[-1] = h²/2 a0). The displacement is ``z[..., :n]``.
    """
    M, C, K, L = (np.asarray(X, dtype=float) for X in (M, C, K, L))
    S = int(substeps)
    if S < 1:
        raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
    n = M.shape[-1]
    h = dt / S
    inv = np.linalg.inv
    a0 = -np.linalg.solve(M, L[..., None])[..., 0]  # M a0 = -L u0 at rest, per unit u0
    if method == "central-difference":
        Kh = inv(M / h ** 2 + C / (2 * h))
        Kb, Ka = K - 2 * M / h ** 2, M / h ** 2 - C / (2 * h)
        Z = np.zeros_like(M)
        eye = np.broadcast_to(np.eye(n), M.shape)
        A = np.concatenate([np.concatenate([-Kh @ Kb, -Kh @ Ka], -1), np.concatenate([eye, Z], -1)], -2)
        g = np.concatenate([-np.einsum("...ij,...j->...i", Kh, L), np.zeros_like(L)], -1)
        Phi, s, t = _compose(A, g, S)
        G1 = t / S  # the load at substep j is at fraction j / S of the interval
        z0 = np.concatenate([np.zeros_like(L), 0.5 * h * h * a0], -1)
        return Phi, s - G1, G1, z0
    sc = scheme(method, rho_inf)
    af, am = sc.alpha_f, sc.alpha_m
    Ki = inv((1 - am) * M + ((1 - af) * sc.gamma * h) * C + ((1 - af) * sc.beta * h * h) * K)
    # one step (x, v, a) -> (x1, v1, a1) as matrices, the same algebra as _alpha_step
    eye = np.broadcast_to(np.eye(n), M.shape)
    Z = np.zeros_like(M)
    Xp = np.concatenate([eye, h * eye, (h * h * (0.5 - sc.beta)) * eye], -1)   # x_pred from (x, v, a)
    Vp = np.concatenate([Z, eye, (h * (1.0 - sc.gamma)) * eye], -1)             # v_pred
    Xs = np.concatenate([eye, Z, Z], -1)
    Vs = np.concatenate([Z, eye, Z], -1)
    As = np.concatenate([Z, Z, eye], -1)
    R = -am * (M @ As) - C @ ((1 - af) * Vp + af * Vs) - K @ ((1 - af) * Xp + af * Xs)
    A1 = Ki @ R
    A = np.concatenate([Xp + (sc.beta * h * h) * A1, Vp + (sc.gamma * h) * A1, A1], -2)
    ga = -np.einsum("...ij,...j->...i", Ki, L)  # a1 per unit load value
    g = np.concatenate([(sc.beta * h * h) * ga, (sc.gamma * h) * ga, ga], -1)
    Phi, s, t = _compose(A, g, S)
    G1 = (t + (1.0 - af) * s) / S  # the load at substep j is at fraction (j + 1 - alpha_f) / S
    z0 = np.concatenate([np.zeros_like(L), np.zeros_like(L), a0], -1)
    return Phi, s - G1, G1, z0
