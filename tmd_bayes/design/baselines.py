"""Classical and deterministic TMD designs to hold the samplers against.

* First-mode reduction of the building: with the mass-normalised first mode shape scaled to 1 at
  the damper's floor (phi_f = 1), the effective modal mass is ``M1 = phi^T M phi`` and the
  frequency ``omega1``; the mass ratio is ``mu = m_d / M1``.
* Den Hartog's optimum (harmonic force on an undamped main mass)::

      f = 1 / (1 + mu),      zeta = sqrt(3 mu / (8 (1 + mu)^3))

* Warburton's optimum for white-noise base acceleration (main-mass displacement)::

      f = sqrt(1 - mu/2) / (1 + mu),   zeta = sqrt(mu (1 - mu/4) / (4 (1 + mu) (1 - mu/2)))

  Both give ``k_d = m_d (f omega1)^2`` and ``c_d = 2 zeta m_d f omega1``.
* The H2-optimal damper: minimise the H2 norm squared of the continuous transfer function from
  ground acceleration to top-floor displacement, ``trace(Co P Co^T)`` with
  ``A P + P A^T + B B^T = 0`` (the stationary variance under unit white noise), over
  (k_d, c_d) at a fixed damper mass.
* Deterministic optima of the paper's objective: the minimiser of the misfit
  ``J = -log L = sum_n x_top[n]^2 / (2 sigma^2)`` over (k_d, c_d) at fixed m_d, and the
  posterior maximum (MAP: prior x likelihood) over all three parameters.

The optimisers work on log-parameters (the search space; the objective is unchanged, so the
MAP is the maximum of the density in θ itself, not in log θ). All SI inside; paper units
(θ = m_d fraction, k_d MN/m, c_d MN·s/m) only in :class:`Design` rows and the ``theta`` fields.

References
----------
J. P. Den Hartog, *Mechanical Vibrations*, 4th ed., McGraw-Hill, 1956.
G. B. Warburton, "Optimum absorber parameters for various combinations of response and excitation
parameters", *Earthq. Eng. Struct. Dyn.* 10 (1982) 381-401.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.optimize

from tmd_bayes.inference.likelihood import STATUS_OK, Likelihood
from tmd_bayes.physics.simulate import simulate
from tmd_bayes.physics.structure import MEGA, TMD, Building, assemble, state_space, top_index

__all__ = ["FirstMode", "first_mode", "den_hartog", "warburton", "CLASSICAL_RULES", "classical_tmd",
           "h2_norm2", "OptimumResult", "h2_optimum", "misfit_optimum", "scan_start", "map_estimate", "Design",
           "evaluate_design", "baseline_designs", "DESIGN_NAMES"]


@dataclass(frozen=True)
class FirstMode:
    """The bare building's first mode, scaled to 1 at the damper's floor.

    Attributes
    ----------
    omega : float
        rad/s.
    modal_mass : float
        ``phi^T M phi`` in kg with ``phi[floor] = 1``.
    shape : ndarray, shape (n,)
        The mode shape, 1 at the damper's floor.
    floor_index : int
        0-based floor the shape is scaled at.
    """

    omega: float
    modal_mass: float
    shape: np.ndarray
    floor_index: int


def first_mode(building: Building, floor: int | None = None) -> FirstMode:
    """First undamped mode of the bare building, normalised to 1 at ``floor`` (1-based; None = top)."""
    M, _, K = assemble(building)
    w2, phi = scipy.linalg.eigh(K, M)
    f = building.n_floors - 1 if floor is None else TMD(1.0, 1.0, 0.0, floor).floor_index(building)
    v = phi[:, 0]  # mass-normalised: v^T M v = 1
    if v[f] == 0.0:
        raise ValueError(f"the first mode has a node at floor {f + 1}; a damper there does nothing")
    shape = v / v[f]
    return FirstMode(float(np.sqrt(w2[0])), float(1.0 / v[f] ** 2), shape, f)


def _check_mu(mu):
    mu = np.asarray(mu, dtype=float)
    if np.any(~(mu > 0)):
        raise ValueError(f"mass ratio mu must be > 0, got {mu}")
    return mu


def den_hartog(mu):
    """Den Hartog's frequency ratio and damping ratio for mass ratio ``mu`` (array-like).

    Returns
    -------
    f, zeta : float or ndarray
        ``f = omega_d / omega_1 = 1/(1+mu)``, ``zeta = sqrt(3 mu / (8 (1+mu)^3))``.
    """
    mu = _check_mu(mu)
    return 1.0 / (1.0 + mu), np.sqrt(3.0 * mu / (8.0 * (1.0 + mu) ** 3))


def warburton(mu):
    """Warburton's optimum for white-noise base acceleration, main-mass displacement.

    Returns
    -------
    f, zeta : float or ndarray
        ``f = sqrt(1 - mu/2)/(1+mu)``, ``zeta = sqrt(mu (1 - mu/4) / (4 (1+mu) (1 - mu/2)))``.
    """
    mu = _check_mu(mu)
    if np.any(mu >= 2):
        raise ValueError(f"Warburton's formulas need mu < 2, got {mu}")
    f = np.sqrt(1.0 - mu / 2.0) / (1.0 + mu)
    zeta = np.sqrt(mu * (1.0 - mu / 4.0) / (4.0 * (1.0 + mu) * (1.0 - mu / 2.0)))
    return f, zeta


#: classical tuning rules by name: mu -> (frequency ratio, damping ratio)
CLASSICAL_RULES = {"den_hartog": den_hartog, "warburton": warburton}


def classical_tmd(building: Building, md_kg: float, rule: str, floor: int | None = None) -> TMD:
    """A damper of mass ``md_kg`` (kg) tuned to the first mode by a rule of :data:`CLASSICAL_RULES`."""
    if rule not in CLASSICAL_RULES:
        raise ValueError(f"unknown rule {rule!r}; known: {', '.join(CLASSICAL_RULES)}")
    mode = first_mode(building, floor)
    f, zeta = CLASSICAL_RULES[rule](md_kg / mode.modal_mass)
    wd = float(f) * mode.omega
    return TMD(md_kg, md_kg * wd ** 2, 2.0 * float(zeta) * md_kg * wd, floor)


def h2_norm2(building: Building, tmd: TMD | None) -> float:
    """H2 norm squared of ground acceleration -> top-floor displacement, in m^2 s^3.

    ``trace(Co P Co^T)`` with ``A P + P A^T + B B^T = 0``: the stationary variance of the top-floor
    displacement (m^2) per unit two-sided white-noise intensity of ground acceleration
    ((m/s^2)^2 / (rad/s)) times 2 pi. ``inf`` if A is not asymptotically stable.
    """
    M, C, K = assemble(building, tmd)
    A, B = state_space(M, C, K)
    if np.max(np.linalg.eigvals(A).real) >= 0:
        return np.inf
    P = scipy.linalg.solve_continuous_lyapunov(A, -np.outer(B, B))
    i = top_index(building)
    return float(P[i, i])


@dataclass(frozen=True)
class OptimumResult:
    """An optimum in paper units.

    Attributes
    ----------
    theta : ndarray, shape (3,)
        (m_d fraction of total building mass, k_d MN/m, c_d MN·s/m).
    value : float
        The objective at ``theta`` (H2 norm² in m² s³; J; or the log posterior for the MAP).
    nfev : int
        Objective evaluations, all starts included.
    success : bool
        The optimiser's own convergence flag at the best start.
    message : str
    """

    theta: np.ndarray
    value: float
    nfev: int
    success: bool
    message: str = ""


def _minimize_log(fun, starts, *, xatol=1e-6, fatol=1e-10, gtol=1e-8, maxiter=2000):
    """Minimise ``fun(log x)`` from several starts: Nelder-Mead, then a BFGS polish.

    Nelder-Mead is robust to the ``inf`` of unstable or unsupported points; BFGS (finite-difference
    gradient) then drives the gradient to ~0. Returns the best scipy result and the total nfev.
    """
    best, nfev = None, 0
    for x0 in starts:
        r = scipy.optimize.minimize(fun, np.log(np.asarray(x0, dtype=float)), method="Nelder-Mead",
                                    options=dict(xatol=xatol, fatol=fatol, maxiter=maxiter, maxfev=2 * maxiter))
        nfev += r.nfev
        if np.isfinite(r.fun):
            r2 = scipy.optimize.minimize(fun, r.x, method="BFGS", options=dict(gtol=gtol))
            nfev += r2.nfev
            if np.isfinite(r2.fun) and r2.fun <= r.fun:
                r = r2
        if best is None or r.fun < best.fun:
            best = r
    return best, nfev


def h2_optimum(building: Building, md_kg: float, floor: int | None = None, starts=None) -> OptimumResult:
    """(k_d, c_d) minimising :func:`h2_norm2` at damper mass ``md_kg`` (kg).

    Parameters
    ----------
    starts : sequence of (k_d N/m, c_d N s/m), optional
        Start points; default: the Den Hartog and Warburton tunings.

    Returns
    -------
    OptimumResult
        ``theta`` in paper units, ``value`` the H2 norm squared (m² s³).
    """
    if starts is None:
        starts = [(t.stiffness, t.damping) for t in
                  (classical_tmd(building, md_kg, r, floor) for r in ("warburton", "den_hartog"))]
    scale = h2_norm2(building, TMD(md_kg, *starts[0], floor))

    def fun(x):
        k, c = np.exp(x)
        return h2_norm2(building, TMD(md_kg, k, c, floor)) / scale

    r, nfev = _minimize_log(fun, starts)
    k, c = np.exp(r.x)
    theta = np.array([md_kg / building.total_mass, k / MEGA, c / MEGA])
    return OptimumResult(theta, float(r.fun * scale), nfev, bool(r.success), str(r.message))


def misfit_optimum(likelihood: Likelihood, md_frac: float, starts) -> OptimumResult:
    """(k_d, c_d) minimising the misfit J = -log L at fixed ``md_frac`` (fraction of building mass).

    Parameters
    ----------
    likelihood : Likelihood
    md_frac : float
    starts : sequence of (k_d MN/m, c_d MN·s/m)

    Returns
    -------
    OptimumResult
        ``value`` is J (dimensionless).
    """
    def fun(x):
        k, c = np.exp(x)
        ll, status = likelihood.evaluate((md_frac, k, c))
        return -ll if status == STATUS_OK else np.inf

    r, nfev = _minimize_log(fun, starts)
    k, c = np.exp(r.x)
    return OptimumResult(np.array([md_frac, k, c]), float(r.fun), nfev, bool(r.success), str(r.message))


def scan_start(likelihood: Likelihood, md_frac: float, kd: float, cd: float, *, n: int = 9,
               spread: tuple[float, float] = (3.0, 5.0)) -> tuple[float, float]:
    """Best (k_d, c_d) (MN/m, MN·s/m) of an n x n log-spaced scan of J around (kd, cd).

    The scan covers ``kd / spread[0] .. kd * spread[0]`` and ``cd / spread[1] .. cd * spread[1]``;
    it gives :func:`misfit_optimum` a start in the right basin when the record's misfit has
    several local minima.
    """
    ks = kd * np.geomspace(1 / spread[0], spread[0], n)
    cs = cd * np.geomspace(1 / spread[1], spread[1], n)
    kk, cc = np.meshgrid(ks, cs, indexing="ij")
    thetas = np.column_stack([np.full(kk.size, md_frac), kk.ravel(), cc.ravel()])
    ll, status = likelihood.loglike_batch(thetas)
    ll = np.where(status == STATUS_OK, ll, -np.inf)
    i = int(np.argmax(ll))
    return float(thetas[i, 1]), float(thetas[i, 2])


def map_estimate(likelihood: Likelihood, prior, starts) -> OptimumResult:
    """θ maximising log L(θ) + log p(θ) (the posterior density in θ, paper units).

    Parameters
    ----------
    likelihood : Likelihood
    prior : object with ``logpdf(theta (3,)) -> float`` (e.g. :class:`tmd_bayes.inference.priors.JointPrior`)
    starts : sequence of θ (3,)

    Returns
    -------
    OptimumResult
        ``value`` is the log posterior (up to its normalising constant).
    """
    def fun(x):
        theta = np.exp(x)
        lp = prior.logpdf(theta)
        if not np.isfinite(lp):
            return np.inf
        ll, status = likelihood.evaluate(theta)
        return -(ll + lp) if status == STATUS_OK else np.inf

    r, nfev = _minimize_log(fun, starts)
    return OptimumResult(np.exp(r.x), float(-r.fun), nfev, bool(r.success), str(r.message))


@dataclass(frozen=True)
class Design:
    """One row of the baselines table.

    Attributes
    ----------
    name : str
    theta : ndarray (3,) or None
        Paper units; None for the building without a damper.
    peak, rms : float
        Top-floor displacement peak |x| and RMS under the record, m (nan if RK4 is unstable).
    J : float
        The misfit ``sum x_top^2 / (2 sigma^2)`` = -log L.
    note : str
    """

    name: str
    theta: np.ndarray | None
    peak: float
    rms: float
    J: float
    note: str = ""


def evaluate_design(name: str, theta, likelihood: Likelihood, *, method: str = "rk4", note: str = "") -> Design:
    """Peak, RMS (from :func:`~tmd_bayes.physics.simulate.simulate` with ``method``) and J (from the likelihood's
    RK4) of a design θ (paper units; None = no damper) under the likelihood's record."""
    L = likelihood
    tmd = None if theta is None else L.tmd(theta)
    r = simulate(L.building, tmd, L.record, method=method, substeps=L.substeps)
    if not r.stable:
        return Design(name, None if theta is None else np.asarray(theta, float), np.nan, np.nan, np.inf, note)
    ll, status = L.evaluate(theta) if theta is not None else (-r.misfit(L.sigma), STATUS_OK)
    J = -ll if status == STATUS_OK else np.inf
    return Design(name, None if theta is None else np.asarray(theta, float), r.peak(), r.rms(), J, note)


#: the rows of ``tmd-bayes baselines``, in order
DESIGN_NAMES = ("Den Hartog", "Warburton", "H2", "J-optimum (m_d fixed)", "MAP", "literature (Hadi & Arfiadi)",
                "paper MCMC", "none")


def baseline_designs(model, *, likelihood: Likelihood | None = None, md_frac: float | None = None,
                     prior=None) -> list[Design]:
    """Every row of the baselines table for a model (see :data:`DESIGN_NAMES`).

    Parameters
    ----------
    model : ModelConfig
    likelihood : Likelihood, optional
        Default ``Likelihood.from_model(model)``.
    md_frac : float, optional
        Damper mass of the fixed-mass designs as a fraction of the building mass; default the
        model's ``reference`` case mass (108 t in the paper's model), else 0.03.
    prior : JointPrior, optional
        For the MAP; default ``JointPrior.from_config(model.priors)`` or the paper's Table I priors
        when the model file has none.
    """
    from tmd_bayes.argcheck import need_model, need_number, need_prior
    from tmd_bayes.inference.params import PARAM_NAMES

    need_model("model", model)
    if md_frac is not None:
        need_number("md_frac", md_frac, 0.0, 1.0, lo_open=True)
    if prior is not None:
        need_prior("prior", prior, PARAM_NAMES)
    L = likelihood if likelihood is not None else Likelihood.from_model(model)
    b, floor = L.building, L.tmd_floor
    ref = model.cases.get("reference")
    if md_frac is None:
        md_frac = ref.md_frac if ref is not None else 0.03
    md_kg = md_frac * b.total_mass
    method = model.method
    rows = []
    mode = first_mode(b, floor)
    mu = md_kg / mode.modal_mass
    for name, rule in (("Den Hartog", "den_hartog"), ("Warburton", "warburton")):
        t = classical_tmd(b, md_kg, rule, floor)
        rows.append(evaluate_design(name, (md_frac, t.stiffness / MEGA, t.damping / MEGA), L, method=method,
                                    note=f"mu = m_d/M1 = {mu:.4f}, M1 = {mode.modal_mass / 1e3:.1f} t, "
                                         f"omega1 = {mode.omega:.4f} rad/s"))
    h2 = h2_optimum(b, md_kg, floor)
    rows.append(evaluate_design("H2", h2.theta, L, method=method, note=f"H2 norm^2 = {h2.value:.6g} m^2 s^3"))
    starts = [(h2.theta[1], h2.theta[2]), (rows[0].theta[1], rows[0].theta[2])]
    if ref is not None:
        starts.append((ref.kd_MN_m, ref.cd_MNs_m))
    starts.append(scan_start(L, md_frac, h2.theta[1], h2.theta[2]))
    jopt = misfit_optimum(L, md_frac, starts)
    rows.append(evaluate_design("J-optimum (m_d fixed)", jopt.theta, L, method=method))
    if prior is None:
        from tmd_bayes.inference.priors import JointPrior, paper_priors

        prior = JointPrior.from_config(model.priors) if model.priors else paper_priors()
    map_starts = [jopt.theta] + [c.theta for c in model.cases.values()]
    mp = map_estimate(L, prior, map_starts)
    rows.append(evaluate_design("MAP", mp.theta, L, method=method,
                                note=f"log posterior = {mp.value:.4f} (log L + log prior)"))
    if ref is not None:
        rows.append(evaluate_design("literature (Hadi & Arfiadi)", ref.theta, L, method=method, note=ref.source))
    if "paper" in model.cases:
        c = model.cases["paper"]
        rows.append(evaluate_design("paper MCMC", c.theta, L, method=method, note=c.source))
    rows.append(evaluate_design("none", None, L, method=method))
    return rows
