"""Run PyMC's samplers on the model TOML and return InferenceData in the project's run-file layout.

Samplers, by name (:data:`SAMPLERS`): ``nuts`` (gradient from the exact RK4 adjoint),
``demetropolisz``, ``metropolis`` and ``smc``; and ``nutpie``, the compiled NUTS of the nutpie package (an
optional dependency: ``pip install nutpie``) on the same PyMC model and the same Op, its chains in threads of
this process instead of PyMC's chain processes. The result has the same posterior variables
(m_d, k_d, c_d in paper units, with ``units`` attrs), the same sample_stats where they overlap
with the hand-written MH run (``accepted``, ``lp_data``, ``log_prior``, ``lp``,
``status``) beside PyMC's own (diverging, step_size, energy, ... for NUTS), and the same attrs,
so the report treats both alike.

Per-draw statistics:

* ``lp_data`` -- the log-likelihood of the record at the draw (``Likelihood.loglike_batch`` over all draws
  after sampling: cheaper than a deterministic through the Op at every draw);
  ``log_prior`` -- ``JointPrior.logpdf`` at the draw (normalised, in paper units, no Jacobian);
  ``lp`` -- their sum. These are the MH run's definitions.
* ``accepted`` -- PyMC's own flag for Metropolis / DEMetropolisZ (a compound Metropolis step
  counts as accepted when any coordinate moved); for NUTS and SMC, whether the draw differs from
  the previous draw of its chain (first draw: True). The rule is in attrs ``accepted_meaning``.
* ``status`` -- the likelihood status at the draw itself (0 in practice: a stored draw has a finite
  likelihood); PyMC does not expose its proposed points. The counts of unstable / non-finite / out-of-support evaluations in attrs come from
  the Op, summed over the worker processes.
"""

from __future__ import annotations

import datetime as _dt
import tempfile
import time
import warnings

import arviz as az
import numpy as np
import pymc as pm
import xarray as xr

from tmd_bayes._version import __version__
from tmd_bayes.inference.params import PARAM_NAMES, PARAM_UNITS, PYMC_KEYS
from tmd_bayes.errors import UsageError
from tmd_bayes.inference.likelihood import (STATUS_NONFINITE, STATUS_OUT_OF_SUPPORT, STATUS_STROKE, STATUS_UNSTABLE,
                                            Likelihood)
from tmd_bayes.inference.suite import likelihood_for
from tmd_bayes.inference.priors import JointPrior
from tmd_bayes.inference.pymc_model import StatusCounter, build_model, initial_values
from tmd_bayes.inference.runfile import clean_attrs

__all__ = ["SAMPLERS", "NUTS_FAMILY", "sample_pymc", "pymc_defaults", "PYMC_KEYS", "NUTS_METRICS", "nutpie_version"]

#: sampler name -> (needs the gradient, how ``accepted`` is defined)
SAMPLERS = {
    "nuts": (True, "draw differs from the previous draw of the chain"),
    "demetropolisz": (False, "PyMC DEMetropolisZ 'accepted'"),
    "metropolis": (False, "PyMC Metropolis 'accepted' (any coordinate moved)"),
    "smc": (False, "draw differs from the previous draw of the chain"),
    "nutpie": (True, "draw differs from the previous draw of the chain"),
}

#: the NUTS-family samplers (they take target_accept and max_treedepth)
NUTS_FAMILY = ("nuts", "nutpie")


def _moved(x: np.ndarray) -> np.ndarray:
    """(chain, draw, ...) -> (chain, draw) bool: the draw differs from the previous one."""
    out = np.ones(x.shape[:2], dtype=bool)
    diff = x[:, 1:] != x[:, :-1]
    out[:, 1:] = diff.reshape(diff.shape[0], diff.shape[1], -1).any(axis=-1)
    return out


def _netcdf_safe(ds: xr.Dataset) -> xr.Dataset:
    """Cast object / mixed-type variables (SMC's ``beta``, ``log_marginal_likelihood``) to float."""
    out = {}
    for name, var in ds.data_vars.items():
        if var.dtype == object:
            try:
                out[name] = var.astype(float)
            except (TypeError, ValueError):
                out[name] = var.astype(str)
        elif var.dtype.kind == "b" or var.dtype.kind in "iuf":
            out[name] = var
        else:
            out[name] = var.astype(str)
    return ds.assign(out)


def _smc_stats(idata, chains: int) -> xr.Dataset:
    """SMC's per-stage stats as float arrays (chain, smc_stage), NaN-padded, named ``smc_*``.

    PyMC returns them as Python objects: a (chain, stage) array of scalars when every chain took
    the same number of stages, else a (1, chain) array of per-chain lists. Neither writes to
    netCDF ("mixed native types").
    """
    keep = {}
    for name, var in idata.sample_stats.data_vars.items():
        vals = np.asarray(var.values, dtype=object)
        cells = list(vals.ravel())
        if all(np.ndim(c) == 0 for c in cells):  # (chain, stage) scalars
            per_chain = [list(row) for row in vals.reshape(chains, -1)]
        else:  # one sequence per chain
            per_chain = [list(np.ravel(np.asarray(c, dtype=object))) for c in cells]
        width = max(len(c) for c in per_chain)
        arr = np.full((len(per_chain), width), np.nan)
        for i, row in enumerate(per_chain):
            for j, v in enumerate(row):
                try:
                    arr[i, j] = float(v)
                except (TypeError, ValueError):
                    pass
        keep[f"smc_{name}"] = (("chain", "smc_stage"), arr)
    return xr.Dataset(keep)


def pymc_defaults(model) -> dict:
    """``draws`` and ``tune`` from the model's optional ``[pymc]`` table (validated by
    :func:`tmd_bayes.config.load_model`; defaults 1000 and 1000), and the NUTS settings it gives
    (``target_accept``, ``max_treedepth``, ``init``; absent when not set)."""
    return dict(getattr(model, "extra", {}).get("pymc") or {k: d for k, (d, _) in PYMC_KEYS.items()})


#: NUTS mass-matrix adaptation (``metric``): PyMC's diagonal (the default) or a dense one (with start jitter)
NUTS_METRICS = {"diag": None, "full": "jitter+adapt_full"}


def _run(pm_model, sampler, *, chains, draws, tune, seed, cores, progress, initvals, nuts=None, metric="diag"):
    from tmd_bayes.physics.fast import THREADS_ENV, available_cores
    from tmd_bayes.procs import parent_bound_context

    # PyMC's workers end with the run (kill -9 included); a record suite in each uses its share of the cores
    env = {THREADS_ENV: max(1, available_cores() // max(1, min(int(cores), int(chains))))}
    kw = dict(draws=draws, chains=chains, cores=cores, random_seed=seed, progressbar=progress,
              compute_convergence_checks=False, return_inferencedata=True,
              mp_ctx=parent_bound_context(env=env))
    if sampler == "nutpie":
        return _run_nutpie(pm_model, chains=chains, draws=draws, tune=tune, seed=seed, cores=cores,
                           progress=progress, initvals=initvals, nuts=nuts or {})
    with pm_model:
        if sampler == "smc":
            return pm.sample_smc(**kw)
        nuts = {k: v for k, v in (nuts or {}).items() if v is not None}
        if sampler == "nuts" and nuts.get("init") is None and NUTS_METRICS[metric] is not None:
            nuts["init"] = NUTS_METRICS[metric]  # PyMC assigns NUTS itself and adapts a dense mass matrix
        if sampler == "nuts" and nuts.get("init") is not None:  # PyMC's own initialisation, then NUTS
            init = nuts.pop("init")
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message="QuadPotentialFullAdapt is an experimental feature")
                return pm.sample(tune=tune, init=init, initvals=initvals, nuts=nuts, **kw)
        nuts.pop("init", None)
        # a discrete variable (a damper's floor) is left to PyMC's own step (CategoricalGibbsMetropolis)
        on = {"vars": pm_model.continuous_value_vars} if pm_model.discrete_value_vars else {}
        step = {"nuts": pm.NUTS, "demetropolisz": pm.DEMetropolisZ, "metropolis": pm.Metropolis}[sampler](
            **(nuts if sampler == "nuts" else {}), **on)
        return pm.sample(tune=tune, step=step, initvals=initvals, **kw)


def nutpie_version() -> str | None:
    """The installed nutpie's version, or None when it is not installed."""
    try:
        from importlib.metadata import PackageNotFoundError, version
    except ImportError:  # pragma: no cover
        return None
    try:
        return version("nutpie")
    except PackageNotFoundError:
        return None


def _run_nutpie(pm_model, *, chains, draws, tune, seed, cores, progress, initvals, nuts):
    """nutpie's NUTS on ``pm_model``: pytensor's numba backend compiles the model's log density and gradient
    (the likelihood Op runs its own compiled kernels, called from numba's object mode), and nutpie's chains
    run in ``cores`` threads of this process. Same seed, same draws, whatever ``cores`` (nutpie seeds each
    chain from the seed and its index)."""
    if nutpie_version() is None:
        raise UsageError("--sampler nutpie: the nutpie package is not installed; install it with "
                         "`.venv/bin/pip install nutpie` (or the extra: pip install -e '.[nutpie]')")
    import nutpie

    from tmd_bayes.procs import single_threaded_linalg

    single_threaded_linalg()  # the chains are threads of this process: one BLAS thread for all of them
    settings = {}
    if nuts.get("target_accept") is not None:
        settings["target_accept"] = float(nuts["target_accept"])
    if nuts.get("max_treedepth") is not None:
        settings["maxdepth"] = int(nuts["max_treedepth"])
    with warnings.catch_warnings():
        # the Op has no numba implementation of its own: numba calls its perform in object mode, by design
        warnings.filterwarnings("ignore", message="Numba will use object mode")
        t0 = time.perf_counter()
        compiled = nutpie.compile_pymc_model(pm_model, backend="numba", initial_points=initvals)
        compile_s = time.perf_counter() - t0
        idata = nutpie.sample(compiled, draws=draws, tune=tune, chains=chains, cores=cores, seed=seed,
                              progress_bar=progress, save_warmup=False, **settings)
    idata.posterior.attrs["nutpie_compile_s"] = compile_s  # once per run (the run's wall time includes it)
    return idata


def sample_pymc(model, *, sampler: str = "nuts", chains: int | None = None, draws: int | None = None,
                tune: int | None = None, seed: int | None = None, cores: int | None = None,
                likelihood: Likelihood | None = None, progress: bool = True, metric: str = "diag",
                target_accept: float | None = None, max_treedepth: int | None = None, init: str | None = None):
    """Sample the model TOML's posterior with a PyMC sampler.

    Parameters
    ----------
    model : ModelConfig
        Priors, likelihood settings, [sampler] initial values and default chains / seed.
    sampler : {"nuts", "demetropolisz", "metropolis", "smc"}
    chains : int, optional
        Default ``model.sampler.chains``.
    draws : int, optional
        Kept draws per chain (SMC: particles per chain). Default: the model's ``[pymc] draws``, else 1000.
    tune : int, optional
        Tuning (discarded) iterations per chain; ignored by SMC. Default: ``[pymc] tune``, else 1000.
    seed : int, optional
        Default ``model.sampler.seed``. Same seed -> same draws.
    cores : int, optional
        Worker processes; default min(chains, 2). Chains run in separate processes when > 1. For ``nutpie``
        the number of its sampler threads, default 1 (its chains share the likelihood Op, one θ at a time).
    likelihood : Likelihood, optional
        Default ``Likelihood.from_model(model)`` (pass one on a record segment for quick runs).
    progress : bool
        PyMC's progress bar.
    metric : {"diag", "full"}
        NUTS's mass-matrix adaptation during tuning: diagonal (PyMC's default) or dense ("full", PyMC's
        ``jitter+adapt_full``: fewer leapfrog steps and more effective draws on a correlated posterior).
    target_accept, max_treedepth : optional
        NUTS only: the step-size adaptation's target acceptance (PyMC's default 0.8; raise it, e.g. to 0.95, when
        there are divergences) and the largest tree depth (default 10). Default: the model's ``[pymc]`` keys.
    init : str, optional
        NUTS only: PyMC's initialisation (``jitter+adapt_diag``, ``adapt_full``, ...; see
        :data:`~tmd_bayes.inference.params.NUTS_INITS`). Default (also when ``[pymc] init`` is absent): start at
        ``[sampler] initial`` with PyMC's default diagonal mass-matrix adaptation.

    Returns
    -------
    arviz.InferenceData
        posterior m_d, k_d, c_d (chain, draw) with ``units`` attrs; sample_stats
        ``accepted``, ``lp_data``, ``log_prior``, ``lp``, ``status`` plus PyMC's own;
        attrs as the MH run (``sampler``, ``seed``, ``model_toml``, ``record_sha256``,
        ``n_unstable``, ...) plus ``tune``, ``draws``, ``cores``, ``wall_time_s``.
    """
    from tmd_bayes.argcheck import need_int, need_model, need_seed

    need_model("model", model)
    if sampler not in SAMPLERS:
        raise UsageError(f"--sampler {sampler}: unknown (known: mh, {', '.join(SAMPLERS)})")
    for name, v, lo in (("chains", chains, 1), ("draws", draws, 1), ("tune", tune, 0), ("cores", cores, 1)):
        if v is not None:
            need_int(name, v, minimum=lo)
    if seed is not None:
        need_seed("seed", seed)
    if metric not in NUTS_METRICS:
        raise UsageError(f"metric {metric!r}: unknown (known: {', '.join(NUTS_METRICS)})")
    defaults = pymc_defaults(model)
    nuts = {"target_accept": target_accept if target_accept is not None else defaults.get("target_accept"),
            "max_treedepth": max_treedepth if max_treedepth is not None else defaults.get("max_treedepth"),
            "init": init if init is not None else defaults.get("init")}
    if sampler not in NUTS_FAMILY and any(v is not None for v in (target_accept, max_treedepth, init)):
        raise UsageError(f"--sampler {sampler}: target_accept, max_treedepth and init are NUTS settings")
    if sampler == "nutpie" and (init is not None or metric != "diag"):
        raise UsageError("--sampler nutpie: nutpie adapts its own mass matrix from its own start; init and "
                         "metric are PyMC NUTS settings")
    chains = int(chains if chains is not None else model.sampler.chains)
    draws = int(draws if draws is not None else defaults["draws"])
    tune = int(tune if tune is not None else defaults["tune"])
    seed = int(seed if seed is not None else model.sampler.seed)
    for opt, v, lo in (("--chains", chains, 1), ("--draws", draws, 1), ("--tune", tune, 0)):
        if v < lo:
            raise UsageError(f"{opt} {v}: must be >= {lo}")
    if sampler == "smc" and chains < 2:
        raise UsageError("--chains 1: SMC needs at least 2 chains for its diagnostics")
    # nutpie: one thread by default; its chains share the Op, which takes one θ at a time, and two threads
    # contending for it took 8 s against 5.5 s for one (2 chains x 8,000 iterations of the paper problem)
    cores = int(cores if cores is not None else (1 if sampler == "nutpie" else min(chains, 2)))
    problem = None
    if getattr(model, "dampers", None) is not None:  # several or placed dampers (tmd_bayes.inference.pymc_multi)
        from tmd_bayes.inference.pymc_multi import pymc_problem

        if likelihood is not None:
            raise UsageError("sample_pymc: a model with several or placed dampers builds its own likelihood")
        problem = pymc_problem(model, sampler)
        likelihood, prior = problem.likelihood, problem.prior
    else:
        likelihood = likelihood if likelihood is not None else likelihood_for(model)
        prior = JointPrior.from_config(model.priors)
    needs_grad, accepted_meaning = SAMPLERS[sampler]
    with tempfile.TemporaryDirectory(prefix="tmd-bayes-status-") as folder:
        counter = StatusCounter(folder)
        if problem is None:
            pm_model = build_model(model, likelihood=likelihood, prior=prior, gradient=needs_grad, counter=counter)
        else:
            pm_model = problem.build(needs_grad, counter)
        op = getattr(pm_model, "tmd_op", None)
        if needs_grad and op is not None and cores > 1 and chains > 1 and sampler != "nutpie":
            # the gradient's kernels compiled (a first run) or loaded here once, before the chain processes
            # start: they inherit them (fork) or load them from the cache, instead of each compiling them
            op._compute(np.asarray(model.sampler.initial, dtype=float))  # not counted, not memoised
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", category=FutureWarning)
            idata = _run(pm_model, sampler, chains=chains, draws=draws, tune=tune, seed=seed, cores=cores,
                         progress=progress, initvals=initial_values(model) if problem is None else problem.initvals,
                         metric=metric,
                         nuts=nuts if sampler in NUTS_FAMILY else None)
        wall = time.perf_counter() - t0
        counts = counter.collect()
    out = _to_layout(idata, model, likelihood, prior, sampler=sampler, accepted_meaning=accepted_meaning,
                     counts=counts, chains=chains, draws=draws, tune=0 if sampler == "smc" else tune,
                     seed=seed, cores=cores, wall=wall, problem=problem)
    if sampler in NUTS_FAMILY:  # the settings the run used (the gate's advice raises target_accept from here)
        used = {"target_accept": 0.8, "max_treedepth": 10, "init": "none ([sampler] initial)"}
        if sampler == "nutpie":
            used["init"] = "nutpie's own (jittered [sampler] initial)"
            used["nutpie_version"] = nutpie_version()
        used.update({k: v for k, v in nuts.items() if v is not None})
        for g in ("posterior", "sample_stats"):
            out[g].attrs.update(used)
        out.attrs.update(used)
    return out


def _objective_text(likelihood) -> str:
    """What the likelihood asks of the response (a suite's: the top displacement's)."""
    obj = getattr(likelihood, "objective", None)
    return obj.describe() if obj is not None else f"top_displacement (σ {likelihood.sigma:g} m)"


def _to_layout(idata, model, likelihood, prior, *, sampler, accepted_meaning, counts, chains, draws, tune,
               seed, cores, wall, problem=None):
    post = idata.posterior
    dims = ("chain", "draw")
    moved = None
    if problem is None:
        theta = np.stack([post[n].values for n in PARAM_NAMES], axis=-1)  # (chain, draw, 3)
        ll_flat, st_flat = likelihood.loglike_batch(theta.reshape(-1, 3))
        ll = ll_flat.reshape(theta.shape[:2])
        lprior = prior.logpdf_batch(theta.reshape(-1, 3)).reshape(theta.shape[:2])
        posterior = xr.Dataset({n: post[n].assign_attrs(units=PARAM_UNITS[n]) for n in PARAM_NAMES},
                               attrs=dict(post.attrs))
    else:  # several or placed dampers: the MH K-damper run's posterior variables
        theta, ll, st_flat, lprior, extra, discrete = problem.pointwise(post)
        posterior = xr.Dataset({n: post[n].assign_attrs(units=problem.units[n]) for n in problem.names},
                               attrs=dict(post.attrs))
        posterior = posterior.assign({n: (dims, v) for n, v in extra.items()})
        if discrete is not None:
            moved = _moved(np.concatenate([theta, discrete.astype(float)], axis=-1))
    coords = {"chain": post.chain.values, "draw": post.draw.values}
    if sampler == "smc":
        pm_stats = _smc_stats(idata, chains)
        stats = xr.Dataset(coords=coords)
    else:
        stats = _netcdf_safe(idata.sample_stats)
        if "lp" in stats:  # PyMC's model logp (transformed space, with Jacobian): keep it renamed
            stats = stats.rename_vars({"lp": "pymc_lp"})
        pm_stats = None
    if sampler in ("metropolis", "demetropolisz") and "accepted" in stats:
        acc = stats["accepted"].values
        acc = acc.reshape(acc.shape[0], acc.shape[1], -1).astype(float).max(axis=-1) > 0
        stats = stats.drop_vars("accepted")
        if "accepted_dim_0" in stats.dims:
            stats = stats.drop_dims("accepted_dim_0", errors="ignore")
    else:
        acc = _moved(theta) if moved is None else moved
    stats = stats.assign(
        accepted=(dims, acc),
        lp_data=(dims, ll),
        log_prior=(dims, lprior),
        lp=(dims, ll + lprior),
        status=(dims, np.asarray(st_flat, dtype=np.int8).reshape(theta.shape[:2])),
    )
    if pm_stats is not None:
        stats = stats.assign(pm_stats.data_vars)
    record = likelihood.record
    attrs = {
        "model_toml": model.text,
        "model_path": str(model.path),
        "seed": seed,
        "sampler": sampler,
        "tmd_bayes_version": __version__,
        "pymc_version": pm.__version__,
        "record_name": record.name,
        "record_sha256": record.sha256 or "",
        "record_n": int(record.n),
        "record_dt": float(record.dt),
        "priors": "; ".join(f"{n}: {d}" for n, d in prior.describe().items()),
        "iterations": tune + draws,
        "burn": tune / (tune + draws),
        "thin": 1,
        "chains": chains,
        "draws": draws,
        "tune": tune,
        "cores": cores,
        "n_unstable": int(counts.get(STATUS_UNSTABLE, 0)),
        "n_nonfinite": int(counts.get(STATUS_NONFINITE, 0)),
        "n_out_of_support": int(counts.get(STATUS_OUT_OF_SUPPORT, 0)),
        "n_stroke_limit": int(counts.get(STATUS_STROKE, 0)),
        "objective": _objective_text(likelihood),
        "accepted_meaning": accepted_meaning,
        "initial": np.asarray(model.sampler.initial if problem is None else problem.initial, dtype=float),
        "sigma_m": float(likelihood.sigma),
        "substeps": int(likelihood.substeps),
        "wall_time_s": float(wall),
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }
    if problem is not None:
        attrs.update(problem.attrs)
    attrs = clean_attrs(attrs)
    posterior.attrs.update(attrs)
    stats.attrs.update(attrs)
    return az.InferenceData(attrs=attrs, posterior=posterior, sample_stats=stats)
