"""Running a calibration: the start (MAP), the samplers (adapted MH, PyMC NUTS) and the run file.

:func:`calibrate` samples the posterior of the building's multipliers and each channel's noise σ given a
:class:`~tmd_bayes.inference.calibration.CalibrationLikelihood`, and returns InferenceData with

* ``posterior``: each declared multiplier (``stiffness_scale`` with a ``story`` dimension when per story),
  ``sigma`` (``channel``), and the derived ``period`` and ``damping_ratio`` of the first three modes of each
  draw's bare building (``mode``);
* ``log_likelihood``: ``acceleration`` (chain, draw, channel), each channel's normalised Gaussian
  log-likelihood, so ``az.loo`` / ``az.waic`` work (over channels);
* ``observed_data`` / ``constant_data``: the measured channels and the ground acceleration;
* ``sample_stats`` (``lp``, ``log_prior``, ``status``, ``accepted``, or PyMC's) and the run's attrs
  (``kind = "calibration"``, the sampler, seed, model text, data file, nominal periods, convergence).

Start: both samplers start from the maximum a posteriori point (a scan of one common stiffness multiplier,
then L-BFGS-B on the log-parameters with the exact gradient), each chain jittered by the Laplace covariance
there (drawn from the run's seed). MH runs in whitened coordinates (:class:`WhitenedTarget`: θ = θ(û + L z),
u = 1/θ for the stiffness multipliers and log θ for the rest, L L' the Laplace covariance of u), where the
stories' correlated stiffness ridges are nearly round, with an isotropic proposal adapted during burn-in.
NUTS uses the Laplace covariance of log θ as its dense mass matrix in PyMC's log-transformed space.
"""

from __future__ import annotations

import math
import time

import numpy as np

from tmd_bayes.errors import UsageError
from tmd_bayes.inference.calibration import CalibrationLikelihood
from tmd_bayes.inference.likelihood import STATUS_OK, STATUS_OUT_OF_SUPPORT
from tmd_bayes.inference.priors import JointPrior
from tmd_bayes.physics.structure import modal_analysis

__all__ = ["full_prior", "find_map", "laplace_cov", "calibrate", "WhitenedTarget", "flexibility_mask", "to_theta",
           "to_coords", "log_jacobian", "derived", "to_idata", "convergence",
           "SAMPLERS", "N_MODES", "RHAT_MAX", "ESS_MIN", "default_noise_prior"]

SAMPLERS = ("mh", "nuts")
#: modes whose period and damping ratio are stored per draw
N_MODES = 3
#: a finding is earned only with every R-hat at most this and every bulk ESS at least ESS_MIN
RHAT_MAX = 1.01
ESS_MIN = 400


def default_noise_prior():
    """The noise prior when the model has no [calibration.noise_sigma_m_per_s2]: halfnormal(σ = 1 m/s²)."""
    from tmd_bayes.inference.priors import HalfNormal

    return HalfNormal(1.0)


def full_prior(lik: CalibrationLikelihood, noise_prior) -> JointPrior:
    """The joint prior over θ = (multipliers, σ per channel) in :attr:`CalibrationLikelihood.names` order."""
    sp = lik.structure
    pri = {nm: g.prior for g in sp.groups for nm in sp._flat(g)}
    for nm in lik.names[lik.n_struct:]:
        pri[nm] = noise_prior
    return JointPrior(pri)


def flexibility_mask(lik) -> np.ndarray:
    """Which components of θ (``lik.names`` order) the whitened MH moves as flexibilities 1/x: the stiffness
    multipliers (the rest, damping and mass multipliers and σ, as log x)."""
    m = np.zeros(len(lik.names), dtype=bool)
    g = lik.structure.group("stiffness_scale")
    if g is not None:
        m[g.slice] = True
    return m


def to_theta(u, flex) -> np.ndarray:
    """θ of the sampling coordinates u: 1/u where ``flex``, exp(u) elsewhere (nan where 1/u is not > 0)."""
    u = np.asarray(u, dtype=float)
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
        return np.where(flex, np.where(u > 0, 1.0 / np.where(u > 0, u, 1.0), np.nan), np.exp(u))


def to_coords(theta, flex) -> np.ndarray:
    """The sampling coordinates u of θ (> 0): 1/θ where ``flex``, log θ elsewhere."""
    th = np.asarray(theta, dtype=float)
    return np.where(flex, 1.0 / th, np.log(th))


def log_jacobian(theta, flex) -> float:
    """log |dθ/du| at θ: 2 log θ per flexibility (θ = 1/u), log θ per log coordinate (θ = e^u)."""
    lt = np.log(np.asarray(theta, dtype=float))
    return float(np.sum(np.where(flex, 2.0 * lt, lt)))


def _neg_log_post(lik, prior, v, flex=None):
    """-(log L + log prior + log Jacobian) in the coordinates u = v (log θ; 1/θ where ``flex``), and its
    gradient (prior gradient by differences)."""
    flex = np.zeros(v.size, dtype=bool) if flex is None else flex
    th = to_theta(v, flex)
    if not np.all(np.isfinite(th)):
        return 1e300, np.zeros_like(v)
    ll, g, st = lik.loglike_and_grad(th)
    lp = prior.logpdf(th)
    if st != STATUS_OK or not math.isfinite(lp) or not math.isfinite(ll):
        return 1e300, np.zeros_like(v)
    glp = np.empty_like(v)
    for i, p in enumerate(prior._list):
        h = 1e-6 * th[i]
        glp[i] = (p.logpdf1(th[i] + h) - p.logpdf1(th[i] - h)) / (2 * h)
    if not np.all(np.isfinite(glp)):
        glp = np.nan_to_num(glp, nan=0.0, posinf=0.0, neginf=0.0)
    f = -(ll + lp + log_jacobian(th, flex))
    dth = np.where(flex, -th ** 2, th)          # dθ/du
    dlogj = np.where(flex, -2.0 * th, 1.0)      # d log|dθ/du| / du
    grad = -((g + glp) * dth + dlogj)
    return f, grad


def find_map(lik: CalibrationLikelihood, prior: JointPrior, *, grid: int = 41) -> np.ndarray:
    """The posterior mode of θ (in log-parameters, Jacobian included), started from the best common stiffness
    multiplier of a ``grid``-point scan over the prior's central 98 % (other multipliers at their prior
    medians; σ at the residual RMS), then L-BFGS-B with the exact gradient.

    Returns
    -------
    ndarray (P + C,)
    """
    import scipy.optimize

    sp = lik.structure
    x0 = np.array([float(g.prior.to_scipy().median()) for g in sp.groups for _ in range(g.size)])
    gk = sp.group("stiffness_scale")
    best = (-math.inf, x0)
    if gk is not None:
        lo, hi = (float(v) for v in gk.prior.to_scipy().ppf([0.01, 0.99]))
        for c in np.geomspace(max(lo, 1e-3), hi, grid):
            x = x0.copy()
            x[gk.slice] = c
            sse, st = lik.sse(x)
            if st != STATUS_OK:
                continue
            val = -0.5 * lik.data.n * float(np.sum(np.log(sse / lik.data.n)))  # σ profiled out
            if val > best[0]:
                best = (val, x)
    x = best[1]
    sse, st = lik.sse(x)
    if st != STATUS_OK:
        raise UsageError("calibration: no stable response at the prior's median building; check the model's "
                         "[structure] priors and [simulation] method / substeps")
    sig = np.sqrt(np.maximum(sse / lik.data.n, 1e-30))
    th0 = np.concatenate([x, sig])
    res = scipy.optimize.minimize(lambda v: _neg_log_post(lik, prior, v), np.log(th0), jac=True,
                                  method="L-BFGS-B", options=dict(maxiter=500))
    return np.exp(res.x)


def laplace_cov(lik: CalibrationLikelihood, prior: JointPrior, theta, *, log_scale: bool = False,
                flex=None) -> np.ndarray:
    """Covariance of θ from the Hessian of the log-posterior at ``theta`` (differences of the exact gradient,
    symmetrised; made positive definite by clipping its eigenvalues); of log θ when ``log_scale``; of the
    sampling coordinates u (1/θ where the boolean mask ``flex`` is set, log θ elsewhere; the log-Jacobian
    included) when ``flex`` is given."""
    th = np.asarray(theta, dtype=float)
    d = th.size
    H = np.empty((d, d))
    fl = np.zeros(d, dtype=bool) if flex is None else np.asarray(flex, dtype=bool)
    v = to_coords(th, fl)
    for i in range(d):
        h = 1e-5 * (abs(v[i]) if fl[i] else 1.0)
        a = v.copy()
        a[i] += h
        b = v.copy()
        b[i] -= h
        H[i] = (_neg_log_post(lik, prior, a, fl)[1] - _neg_log_post(lik, prior, b, fl)[1]) / (2 * h)
    H = 0.5 * (H + H.T)
    w, V = np.linalg.eigh(H)
    w = np.clip(w, 1e-8 * max(float(w.max()), 1e-300), None)
    cov_v = (V / w) @ V.T
    if log_scale or flex is not None:
        return cov_v
    return cov_v * np.outer(th, th)  # to θ's scale (delta method)


def derived(lik: CalibrationLikelihood, thetas) -> tuple[np.ndarray, np.ndarray]:
    """(period (B, N_MODES) s, damping ratio (B, N_MODES)) of each row's bare building."""
    thetas = np.atleast_2d(thetas)
    m = min(N_MODES, lik.structure.nominal.n_floors)
    T = np.full((thetas.shape[0], N_MODES), np.nan)
    Z = np.full((thetas.shape[0], N_MODES), np.nan)
    for i, th in enumerate(thetas):
        r = modal_analysis(lik.structure.building(th[: lik.n_struct]))
        T[i, :m] = r.periods[:m]
        Z[i, :m] = r.damping_ratios[:m]
    return T, Z


def channel_loglikes(lik: CalibrationLikelihood, thetas) -> np.ndarray:
    """Per-channel log-likelihood of each row (B, C)."""
    thetas = np.atleast_2d(thetas)
    return np.array([lik.channel_loglike(th)[0] for th in thetas])


def convergence(idata, names=None) -> dict:
    """R-hat (max) and bulk ESS (min) over the posterior's sampled variables, and whether both meet
    :data:`RHAT_MAX` / :data:`ESS_MIN`."""
    import arviz as az

    names = list(names or [v for v in idata.posterior.data_vars if v not in ("period", "damping_ratio")])
    post = idata.posterior[names]
    if post.sizes.get("chain", 1) < 2:
        return dict(rhat_max=float("nan"), ess_bulk_min=float("nan"), converged=False)
    rh = az.rhat(post)
    es = az.ess(post, method="bulk")
    rmax = max(float(np.nanmax(rh[v].values)) for v in names)
    emin = min(float(np.nanmin(es[v].values)) for v in names)
    return dict(rhat_max=rmax, ess_bulk_min=emin, converged=bool(rmax <= RHAT_MAX and emin >= ESS_MIN))


def to_idata(lik: CalibrationLikelihood, draws, stats: dict, attrs: dict):
    """InferenceData of flat draws (chain, draw, P + C) in :attr:`CalibrationLikelihood.names` order."""
    import arviz as az

    draws = np.asarray(draws, dtype=float)
    nc, nd, _ = draws.shape
    sp = lik.structure
    post, dims = {}, {}
    for g in sp.groups:
        v = draws[:, :, g.slice]
        if g.per_story:
            post[g.name] = v
            dims[g.name] = ["story"]
        else:
            post[g.name] = v[:, :, 0]
    post["sigma"] = draws[:, :, lik.n_struct:]
    dims["sigma"] = ["channel"]
    flat = draws.reshape(nc * nd, -1)
    # a random-walk chain repeats its state on every rejection: each distinct draw is evaluated once
    uniq, inv = np.unique(flat, axis=0, return_inverse=True)
    inv = np.asarray(inv).ravel()
    T, Z = derived(lik, uniq)
    post["period"] = T[inv].reshape(nc, nd, -1)
    post["damping_ratio"] = Z[inv].reshape(nc, nd, -1)
    dims["period"] = dims["damping_ratio"] = ["mode"]
    ll = channel_loglikes(lik, uniq)[inv].reshape(nc, nd, -1)
    dims["acceleration"] = ["channel"]
    coords = {"story": np.arange(1, sp.nominal.n_floors + 1), "channel": lik.data.channels,
              "mode": np.arange(1, N_MODES + 1)}
    nominal = modal_analysis(sp.nominal)
    idata = az.from_dict(posterior=post, sample_stats=stats, log_likelihood={"acceleration": ll}, coords=coords,
                         dims=dims)
    import xarray as xr

    t = np.arange(lik.data.n) * lik.data.dt
    idata.add_groups(
        observed_data=xr.Dataset({"acceleration": (("time", "channel"), lik.data.acc)},
                                 coords={"time": t, "channel": lik.data.channels}),
        constant_data=xr.Dataset({"ground": (("time",), lik.data.ground)}, coords={"time": t}))
    a = dict(attrs)
    a.update(kind="calibration", parameters=list(lik.names), floors=list(lik.data.floors), dt=float(lik.data.dt),
             samples=int(lik.data.n), method=lik.method, substeps=int(lik.substeps),
             nominal_periods_s=[float(t) for t in nominal.periods[:N_MODES]],
             nominal_damping_ratios=[float(z) for z in nominal.damping_ratios[:N_MODES]])
    from tmd_bayes.inference.runfile import clean_attrs

    idata.posterior.attrs.update(clean_attrs(a))
    conv = convergence(idata, [g.name for g in sp.groups] + ["sigma"])
    a.update({k: (int(v) if isinstance(v, bool) else v) for k, v in conv.items()})
    a = clean_attrs(a)
    for g in ("posterior", "sample_stats"):
        idata[g].attrs.update(a)
    units = {"sigma": "m/s^2", "period": "s", "damping_ratio": "-"}
    for v in idata.posterior.data_vars:
        idata.posterior[v].attrs["units"] = units.get(v, "- (multiplier of the nominal value)")
    return idata


class WhitenedTarget:
    """The calibration posterior in whitened coordinates: θ = θ(û + L z), u = 1/θ for the stiffness
    multipliers (flexibilities) and u = log θ for the rest.

    ``L`` is the Cholesky factor of the Laplace covariance of u at the MAP û, so that where the posterior is
    close to Gaussian in u, z is close to N(0, I) and a random walk in z with an isotropic step mixes at the
    rate of a d-dimensional standard normal instead of that of the narrowest ridge. Flexibilities because a
    sensor between floors a and b measures, to first order, the drift of that span: its flexibility
    sum_j 1/k_j. Its level sets are planes in 1/k and curved ridges in log k (the adjacent unobserved stories'
    stiffnesses trade along a hyperbola), and an affine metric can round only the planes.

    :meth:`evaluate` is the likelihood ``(log L(θ(z)), status)`` and :meth:`logpdf` the prior density of z,
    log p(θ(z)) + log|dθ/du| (the constant log|det L| is dropped): together the sampler's ``loglike`` /
    ``prior`` interface of :func:`tmd_bayes.inference.mh.run_chain`, whose stationary distribution in z maps
    to the posterior of θ exactly (any L and any coordinates: they change the mixing, not the target).

    Parameters
    ----------
    loglike : callable
        θ -> (log-likelihood, status), e.g. :meth:`CalibrationLikelihood.evaluate`.
    prior : JointPrior
        Of θ; every component's support must lie in (0, inf).
    center : ndarray (d,)
        θ̂ (> 0).
    chol : ndarray (d, d)
        Lower Cholesky factor L of the covariance of u.
    flex : ndarray (d,) of bool, optional
        The components moved as 1/θ (default none: all as log θ).
    """

    def __init__(self, loglike, prior, center, chol, flex=None):
        self.loglike = loglike
        self.prior = prior
        self.chol = np.asarray(chol, dtype=float)
        d = self.chol.shape[0]
        self.flex = np.zeros(d, dtype=bool) if flex is None else np.asarray(flex, dtype=bool)
        self.center = to_coords(center, self.flex)

    def theta(self, z) -> np.ndarray:
        """θ (..., d) of z (..., d) (nan where a flexibility is not > 0)."""
        return to_theta(self.center + np.asarray(z, dtype=float) @ self.chol.T, self.flex)

    def z_of(self, theta) -> np.ndarray:
        """z (d,) of θ (d,) (inverse of :meth:`theta`)."""
        import scipy.linalg

        return scipy.linalg.solve_triangular(self.chol, to_coords(theta, self.flex) - self.center, lower=True)

    def logpdf(self, z) -> float:
        """log p(θ(z)) + log|dθ/du|: the prior density of z up to a constant (-inf outside the support)."""
        u = self.center + self.chol @ np.asarray(z, dtype=float)
        if not np.all(np.isfinite(u)) or np.any(u[~self.flex] > 700):
            return -math.inf
        th = to_theta(u, self.flex)
        if not np.all(np.isfinite(th)):
            return -math.inf
        lp = float(self.prior.logpdf(th))
        return lp + log_jacobian(th, self.flex) if math.isfinite(lp) else -math.inf

    def evaluate(self, z) -> tuple[float, int]:
        """(log-likelihood of θ(z), status)."""
        th = self.theta(z)
        if not np.all(np.isfinite(th)):
            return -math.inf, STATUS_OUT_OF_SUPPORT
        return self.loglike(th)


def _run_mh(lik, prior, *, chains, iterations, burn, thin, seed, progress, processes=None):
    """Adapted random-walk MH in whitened coordinates (:class:`WhitenedTarget`): started at the MAP jittered by
    the Laplace covariance, proposal 2.38²/d · I in z, adapted (Haario) during burn-in."""
    from tmd_bayes.inference.mh import MHSettings, run_chains

    theta_map = find_map(lik, prior)
    flex = flexibility_mask(lik)
    cov_u = laplace_cov(lik, prior, theta_map, flex=flex)
    target = WhitenedTarget(lik.evaluate, prior, theta_map, np.linalg.cholesky(cov_u), flex)
    d = theta_map.size
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 1]))
    starts = []
    for _ in range(chains):
        for _try in range(100):
            z = rng.standard_normal(d)
            if math.isfinite(target.logpdf(z)) and target.evaluate(z)[1] == STATUS_OK:
                break
        else:
            z = np.zeros(d)
        starts.append(z)
    settings = MHSettings(iterations=iterations, burn=burn, thin=thin, cov=np.eye(d) * 2.38 ** 2 / d,
                          adapt=burn > 0, step=(1.0,) * d)
    res = run_chains(target.evaluate, target, np.array(starts), settings, seed, chains, processes=processes,
                     progress=progress)
    n = min(r.draws.shape[0] for r in res)
    zs = np.stack([r.draws[:n] for r in res])
    draws = target.theta(zs)
    ll = np.stack([r.log_likelihood[:n] for r in res])
    # the sampler's log prior is that of z (Jacobian included): the run file stores the prior of θ
    lp = np.stack([r.log_prior[:n] for r in res]) - np.array(
        [[log_jacobian(t, flex) for t in ch] for ch in draws])
    stats = {"lp": ll + lp, "log_prior": lp, "accepted": np.stack([r.accepted[:n] for r in res]),
             "status": np.stack([r.status[:n] for r in res]).astype(np.int8)}
    attrs = dict(sampler="mh", iterations=iterations, burn=burn, thin=thin,
                 acceptance_rate=float(np.mean([r.acceptance_rate_kept for r in res])),
                 map_theta=theta_map.tolist(),
                 mh_coordinates="whitened (Laplace covariance at the MAP) in 1/stiffness_scale and log of the rest")
    return draws, stats, attrs


def calibrate(lik: CalibrationLikelihood, noise_prior=None, *, sampler: str = "mh", chains: int = 4,
              iterations: int = 20000, burn: float = 0.5, thin: int = 5, draws: int = 1000, tune: int = 1000,
              seed: int = 0, progress: bool = False, processes: int | None = None, attrs: dict | None = None):
    """Sample the calibration posterior; see the module docstring for the run file's layout.

    Parameters
    ----------
    lik : CalibrationLikelihood
    noise_prior : prior, optional
        Of each channel's σ (m/s²); default :func:`default_noise_prior`.
    sampler : {"mh", "nuts"}
    chains : int
    iterations, burn, thin : MH settings (iterations per chain, burn-in fraction, thinning).
    draws, tune : NUTS settings.
    seed : int
        Same seed, same draws.
    progress : bool
    processes : int, optional
        MH worker processes (default min(chains, CPUs)); results do not depend on it.
    attrs : dict, optional
        Extra run attributes (model text, data file, command).

    Returns
    -------
    arviz.InferenceData
    """
    if sampler not in SAMPLERS:
        raise UsageError(f"--sampler {sampler}: unknown (known: {', '.join(SAMPLERS)})")
    noise_prior = noise_prior if noise_prior is not None else default_noise_prior()
    prior = full_prior(lik, noise_prior)
    t0 = time.perf_counter()
    c0 = time.process_time()
    if sampler == "mh":
        flat, stats, a = _run_mh(lik, prior, chains=chains, iterations=iterations, burn=burn, thin=thin, seed=seed,
                                 progress=progress, processes=processes)
    else:
        from tmd_bayes.inference.calibration_pymc import sample_nuts

        theta0 = find_map(lik, prior)
        flat, stats, a = sample_nuts(lik, prior, chains=chains, draws=draws, tune=tune, seed=seed,
                                     progress=progress, theta0=theta0,
                                     cov_log=laplace_cov(lik, prior, theta0, log_scale=True))
    a.update(seed=int(seed), chains=int(chains), noise_prior=noise_prior.describe(),
             wall_time_s=time.perf_counter() - t0, cpu_time_s=time.process_time() - c0, **(attrs or {}))
    return to_idata(lik, flat, stats, a)


def sbc_calibration(lik_of, structure, noise_prior, *, replicates: int = 100, draws: int = 19, thin: int = 10,
                    burn: int = 200, seed: int = 0, bins: int = 5, progress=None):
    """Simulation-based calibration of the calibration posterior (ranks as ``tmd-bayes sbc``).

    Replicate r (``SeedSequence(seed).spawn(R)[r]``): θ* = (multipliers, σ) from the prior (multipliers redrawn
    while ``lik_of`` raises a UserError: an unstable response, where the likelihood is -inf), data from
    ``lik_of(θ*, rng)`` (a :class:`CalibrationLikelihood` of simulated data), one MH chain started at θ* (an
    exact posterior draw given the data, so the chain is stationary) with the Laplace covariance at the MAP as
    its proposal (a function of the data only), ``burn`` iterations, then ``draws`` kept every ``thin``-th;
    the rank of each θ* component among the kept draws.

    Returns
    -------
    SBCResult
        ``passed()`` is the χ² test of rank uniformity of :mod:`tmd_bayes.inference.sbc`.
    """
    from tmd_bayes.inference.mh import MHSettings, run_chain
    from tmd_bayes.inference.sbc import SBCResult, SBCSettings

    R = int(replicates)
    from tmd_bayes.errors import UserError

    ranks, thetas, acc = [], [], []
    names = None
    redraws = 0
    for r, ss in enumerate(np.random.SeedSequence(int(seed)).spawn(R)):
        rng = np.random.Generator(np.random.PCG64(ss))
        for _try in range(1000):  # the prior restricted to stable responses (the likelihood is -inf elsewhere)
            x = structure.sample(rng, 1)[0]
            try:
                lik = lik_of(x, rng)
            except UserError:
                redraws += 1
                continue
            break
        else:
            raise RuntimeError("no prior draw with a stable response in 1000 tries")
        prior = full_prior(lik, noise_prior)
        names = lik.names
        sig = np.asarray(noise_prior.sample(rng, lik.n_channels), dtype=float)
        lik = lik_of((x, sig), rng)
        truth = np.concatenate([x, sig])
        th_map = find_map(lik, prior)
        cov = laplace_cov(lik, prior, th_map)
        d = truth.size
        iters = burn + draws * thin
        s = MHSettings(iterations=iters, burn=(burn + 0.5) / iters, thin=thin, cov=cov * 2.38 ** 2 / d)
        res = run_chain(lik.evaluate, prior, truth, s, rng)
        kept = res.draws[-draws:]
        ranks.append(np.sum(kept < truth[None, :], axis=0))
        thetas.append(truth)
        acc.append(res.acceptance_rate_kept)
        if progress is not None:
            progress(r)
    settings = SBCSettings(replicates=R, draws=draws, thin=thin, burn=burn, adapt=False, start="truth", bins=bins)
    return SBCResult(np.array(ranks), draws, np.array(thetas), np.array(acc), tuple(names), settings,
                     dict(seed=int(seed), prior_redraws=int(redraws)))
