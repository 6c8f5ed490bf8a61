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

Start: MH chains start from the maximum a posteriori point (a scan of one common stiffness multiplier, then
L-BFGS-B on the log-parameters with the exact gradient), each jittered by the Laplace covariance there
(drawn from the run's seed); the same covariance is the initial proposal. NUTS starts at the MAP.
"""

from __future__ import annotations

import math
import time

import numpy as np

from tmd_bayes.errors import UsageError
from tmd_bayes.inference.calibration import CalibrationLikelihood
from tmd_bayes.inference.likelihood import STATUS_OK
from tmd_bayes.inference.priors import JointPrior
from tmd_bayes.physics.structure import modal_analysis

__all__ = ["full_prior", "find_map", "laplace_cov", "calibrate", "derived", "to_idata", "convergence",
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


def _neg_log_post(lik, prior, v):
    """-(log L + log prior + log Jacobian) in v = log θ, and its gradient (prior gradient by differences)."""
    th = np.exp(v)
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
    f = -(ll + lp + float(np.sum(v)))
    grad = -((g + glp) * th + 1.0)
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


def laplace_cov(lik: CalibrationLikelihood, prior: JointPrior, theta, *, log_scale: bool = False) -> np.ndarray:
    """Covariance of θ from the Hessian of the log-posterior at ``theta`` (differences of the exact gradient,
    symmetrised; made positive definite by clipping its eigenvalues); of log θ when ``log_scale``."""
    th = np.asarray(theta, dtype=float)
    d = th.size
    H = np.empty((d, d))
    v = np.log(th)
    for i in range(d):
        h = 1e-5
        a = v.copy()
        a[i] += h
        b = v.copy()
        b[i] -= h
        H[i] = (_neg_log_post(lik, prior, a)[1] - _neg_log_post(lik, prior, b)[1]) / (2 * h)
    H = 0.5 * (H + H.T)
    w, V = np.linalg.eigh(H)
    w = np.clip(w, 1e-8 * max(float(w.max()), 1e-300), None)
    cov_v = (V / w) @ V.T
    if log_scale:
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


def _run_mh(lik, prior, *, chains, iterations, burn, thin, seed, progress, processes=None):
    from tmd_bayes.inference.mh import MHSettings, run_chains

    theta_map = find_map(lik, prior)
    cov = laplace_cov(lik, prior, theta_map)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 1]))
    starts = []
    L = np.linalg.cholesky(cov)
    for _ in range(chains):
        for _try in range(100):
            s = theta_map + L @ rng.standard_normal(theta_map.size)
            if math.isfinite(prior.logpdf(s)) and lik.evaluate(s)[1] == STATUS_OK:
                break
        else:
            s = theta_map
        starts.append(s)
    d = theta_map.size
    settings = MHSettings(iterations=iterations, burn=burn, thin=thin, cov=cov * 2.38 ** 2 / d, adapt=True,
                          step=tuple(np.sqrt(np.diag(cov))))
    res = run_chains(lik.evaluate, prior, np.array(starts), settings, seed, chains, processes=processes,
                     progress=progress)
    n = min(r.draws.shape[0] for r in res)
    draws = np.stack([r.draws[:n] for r in res])
    ll = np.stack([r.log_likelihood[:n] for r in res])
    lp = np.stack([r.log_prior[:n] for r in res])
    stats = {"lp": ll + lp, "log_prior": lp, "accepted": np.stack([r.accepted[:n] for r in res]),
             "status": np.stack([r.status[:n] for r in res]).astype(np.int8)}
    attrs = dict(sampler="mh", iterations=iterations, burn=burn, thin=thin,
                 acceptance_rate=float(np.mean([r.acceptance_rate_kept for r in res])),
                 map_theta=theta_map.tolist())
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
