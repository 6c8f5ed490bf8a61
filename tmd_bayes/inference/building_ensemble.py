"""The damper's objective averaged over an uncertain building (records × buildings).

S building draws (from the model's ``[structure]`` prior, or from a calibration run's posterior) are made once,
from a seed, and held fixed for every θ (common random numbers: two designs are compared on the same
buildings, so the Monte Carlo noise of the average does not decide between them). Each draw gets the model's
own likelihood on its building (:func:`~tmd_bayes.inference.suite.likelihood_for`: one record, or a record suite
sharing one eigen-solve per θ across its records), so each draw's bare modes are computed once, when its fast
path is built, and reused for every θ. The objective is the mean over draws::

    log L(θ) = (1/S) sum_s log L_s(θ)

θ is the same physical damper on every draw: m_d is a fraction of the *nominal* building's mass (with
``mass_scale`` uncertain, each draw's fraction is rescaled to the same kilograms).

Default S = :data:`DEFAULT_DRAWS` (32): the average's Monte Carlo standard error is 1/√32 ≈ 18 % of the
between-building sd of log L_s(θ), and with common random numbers the error in the *difference* between two
nearby θ is much smaller still, while the cost is 32 single-building evaluations per θ.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from tmd_bayes.errors import UserError
from tmd_bayes.inference.likelihood import STATUS_OK
from tmd_bayes.inference.structure_prior import StructurePrior

__all__ = ["EnsembleLikelihood", "DEFAULT_DRAWS", "MAX_DRAWS", "POINTWISE_VAR", "building_draws", "draws_from_run",
           "ensemble_for", "likelihood_for_model", "attach_pointwise", "ensemble_attrs"]

DEFAULT_DRAWS = 32
#: the most building draws ``[ensemble] draws`` accepts (each holds a fast path of the building)
MAX_DRAWS = 4096
#: the run file's ``log_likelihood`` variable of an ensemble run: dims (chain, draw, building)
POINTWISE_VAR = "ensemble"


def building_draws(structure: StructurePrior, draws: int, seed: int) -> np.ndarray:
    """``draws`` prior draws (S, P) of the multipliers from ``SeedSequence([seed, 22])``.

    Parameters
    ----------
    structure : StructurePrior
    draws : int
    seed : int

    Returns
    -------
    ndarray (draws, structure.ndim)
    """
    return structure.sample(np.random.default_rng(np.random.SeedSequence([int(seed), 22])), int(draws))


def draws_from_run(structure: StructurePrior, path, draws: int, seed: int) -> np.ndarray:
    """``draws`` posterior draws (S, P) of a calibration run file, picked without replacement from ``seed``.

    Parameters
    ----------
    structure : StructurePrior
        The model's ``[structure]``: the run must have the same multipliers.
    path : str or Path
        A run file of ``tmd-bayes calibrate``.
    draws : int
        S (fewer when the run has fewer posterior draws).
    seed : int

    Returns
    -------
    ndarray (S, structure.ndim)

    Raises
    ------
    UserError
        Not a calibration run, or its multipliers differ from the model's ``[structure]``.
    """
    from tmd_bayes.inference.runfile import load_run

    idata = load_run(path)
    post = idata.posterior
    if post.attrs.get("kind") != "calibration":
        raise UserError(f"{path}: not a calibration run (kind = {post.attrs.get('kind')!r})")
    cols = []
    for g in structure.groups:
        if g.name not in post:
            raise UserError(f"{path}: has no {g.name}; the model's [structure] declares it")
        v = post[g.name].values.reshape(post.sizes["chain"] * post.sizes["draw"], -1)
        if v.shape[1] != g.size:
            raise UserError(f"{path}: {g.name} has {v.shape[1]} values per draw, the model's [structure] {g.size}")
        cols.append(v)
    flat = np.concatenate(cols, axis=1)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 23]))
    idx = rng.choice(flat.shape[0], size=min(int(draws), flat.shape[0]), replace=False)
    return flat[np.sort(idx)]


@dataclasses.dataclass(frozen=True, eq=False)
class EnsembleLikelihood:
    """The mean of the model's likelihood over fixed building draws.

    Parameters
    ----------
    model : ModelConfig
        Record(s), damper floor, objective; its building is the nominal one.
    structure : StructurePrior
    draws : ndarray (S, P)
        The building draws (flat multipliers), fixed for every θ.
    """

    model: object
    structure: StructurePrior
    draws: np.ndarray

    def __post_init__(self):
        from tmd_bayes.inference.suite import likelihood_for

        d = np.atleast_2d(np.asarray(self.draws, dtype=float))
        if d.shape[1] != self.structure.ndim:
            raise UserError(f"building draws have {d.shape[1]} values, the model's [structure] {self.structure.ndim}")
        object.__setattr__(self, "draws", d)
        m_nom = self.structure.nominal.total_mass
        members, ratio = [], []
        for x in d:
            b = self.structure.building(x)
            members.append(likelihood_for(dataclasses.replace(self.model, building=b)))
            ratio.append(m_nom / b.total_mass)
        object.__setattr__(self, "members", tuple(members))
        object.__setattr__(self, "_mass_ratio", np.array(ratio))

    @property
    def n_draws(self) -> int:
        return len(self.members)

    def pointwise(self, theta) -> tuple[np.ndarray, int]:
        """Each draw's log-likelihood (S,) at θ (paper units) and the first non-OK status (0 if all OK)."""
        th = np.asarray(theta, dtype=float)
        out = np.empty(self.n_draws)
        for s, (lik, r) in enumerate(zip(self.members, self._mass_ratio)):
            ts = th if r == 1.0 else np.array([th[0] * r, th[1], th[2]])
            v, st = lik.evaluate(ts)
            if st != STATUS_OK:
                out[:] = -np.inf
                return out, st
            out[s] = v
        return out, STATUS_OK

    def evaluate(self, theta) -> tuple[float, int]:
        """(mean log-likelihood over the draws, status): -inf if any draw is not OK (unstable, out of support)."""
        v, st = self.pointwise(theta)
        if st != STATUS_OK:
            return -math.inf, st
        return float(np.mean(v)), STATUS_OK

    def __call__(self, theta) -> float:
        return self.evaluate(theta)[0]

    # --- what the samplers and run files ask of a likelihood (the nominal model's record, σ, objective)
    #: marks the ensemble for the PyMC Op (:mod:`tmd_bayes.inference.pymc_model`)
    is_ensemble = True

    @property
    def record(self):
        """The record (or suite) every draw shares."""
        return self.members[0].record

    def __getattr__(self, name):
        # sigma, objective, is_paper, substeps, method, engine, aggregate, suite, ids, ...: every draw's are the
        # model's own; the building (and tmd()) is the nominal one
        if name in ("sigma", "objective", "is_paper", "substeps", "method", "engine", "aggregate", "suite", "ids",
                    "rho_inf"):
            members = self.__dict__.get("members")
            if members:
                return getattr(members[0], name)
        raise AttributeError(name)

    @property
    def building(self):
        """The nominal building (the model's ``[building]``)."""
        return self.structure.nominal

    def tmd(self, theta):
        """The damper θ (paper units) on the nominal building (SI)."""
        return self.model.tmd(tuple(float(x) for x in theta))

    def _theta_s(self, th, r):
        return th if r == 1.0 else np.array([th[0] * r, th[1], th[2]])

    def peak_stroke(self, theta) -> float:
        """The largest peak damper stroke over the draws, m."""
        th = np.asarray(theta, dtype=float)
        return max(float(lik.peak_stroke(self._theta_s(th, r))) for lik, r in zip(self.members, self._mass_ratio))

    def pointwise_batch(self, thetas) -> tuple[np.ndarray, np.ndarray]:
        """Each draw's log-likelihood at each θ: (N, S), and the first non-OK status of each θ (N,)."""
        th = np.atleast_2d(np.asarray(thetas, dtype=float))
        out = np.empty((th.shape[0], self.n_draws))
        status = np.zeros(th.shape[0], dtype=np.int8)
        for s, (lik, r) in enumerate(zip(self.members, self._mass_ratio)):
            ts = th if r == 1.0 else th * np.array([r, 1.0, 1.0])
            v, st = lik.loglike_batch(ts)
            out[:, s] = v
            st = np.asarray(st, dtype=np.int8)
            status = np.where(status == STATUS_OK, st, status)
        out[status != STATUS_OK] = -np.inf
        return out, status

    def loglike_batch(self, thetas) -> tuple[np.ndarray, np.ndarray]:
        """The mean over the draws at each θ (N,) and its status (N,)."""
        ll, st = self.pointwise_batch(thetas)
        return np.mean(ll, axis=1), st

    def value_and_grad(self, theta) -> tuple[float, np.ndarray, int]:
        """(mean log-likelihood, its gradient (3,), status): the gradient is the mean of the draws' exact RK4
        gradients (:func:`tmd_bayes.inference.gradient.value_and_grad`; with the chain rule for m_d when the
        draw's mass differs); the value is :meth:`evaluate`'s. -inf and a zero gradient if any draw is not OK."""
        from tmd_bayes.inference.gradient import value_and_grad
        from tmd_bayes.inference.suite import SuiteLikelihood

        th = np.asarray(theta, dtype=float)
        vals = np.empty(self.n_draws)
        grad = np.zeros(3)
        for s, (lik, r) in enumerate(zip(self.members, self._mass_ratio)):
            ts = self._theta_s(th, r)
            v, g, st = lik.value_and_grad(ts) if type(lik) is SuiteLikelihood else value_and_grad(lik, ts)
            if st != STATUS_OK:
                return -math.inf, np.zeros(3), st
            vals[s] = v
            grad += np.asarray(g, dtype=float) * np.array([r, 1.0, 1.0])
        return float(np.mean(vals)), grad / self.n_draws, STATUS_OK

    def loglike_and_grad(self, theta, *, check_stability=True):
        """As :meth:`value_and_grad` (the signature of :func:`tmd_bayes.inference.gradient.loglike_and_grad`)."""
        return self.value_and_grad(theta)


def ensemble_for(model, *, progress: bool = False) -> EnsembleLikelihood | None:
    """The :class:`EnsembleLikelihood` of a model with ``[ensemble]`` (its ``[structure]`` prior, or the
    calibration run ``from`` names), None for a model without it.

    Parameters
    ----------
    model : ModelConfig
    progress : bool
        Load a record suite with a progress bar.

    Raises
    ------
    UserError
        The ``from`` run file does not fit the model's ``[structure]``.
    """
    spec = model.extra.get("ensemble")
    if not spec:
        return None
    structure = model.extra["structure"]
    if model.is_suite:
        model.suite(progress=progress)
    if spec["from"] is None:
        d = building_draws(structure, spec["draws"], spec["seed"])
    else:
        try:
            d = draws_from_run(structure, spec["from"], spec["draws"], spec["seed"])
        except UserError as e:
            raise UserError(f"{model.path}: [ensemble] from = {spec['from_text']!r}: {e}") from None
    return EnsembleLikelihood(model, structure, d)


def likelihood_for_model(model, **kw):
    """The likelihood a sampler runs on: :func:`ensemble_for` for a model with ``[ensemble]``, else
    :func:`tmd_bayes.inference.suite.likelihood_for` (exactly as without this module).

    Parameters
    ----------
    model : ModelConfig
    **kw
        Passed to ``likelihood_for``.
    """
    ens = ensemble_for(model)
    if ens is not None:
        return ens
    from tmd_bayes.inference.suite import likelihood_for

    return likelihood_for(model, **kw)


def ensemble_attrs(likelihood: EnsembleLikelihood) -> dict:
    """The run-file attributes that record the ensemble: S, seed, source, the multiplier names and draws.

    Parameters
    ----------
    likelihood : EnsembleLikelihood
    """
    spec = likelihood.model.extra.get("ensemble") or {}
    src = spec.get("from_text") if spec.get("from") is not None else "prior"
    return {"ensemble_draws": int(likelihood.n_draws), "ensemble_seed": int(spec.get("seed", 0)),
            "ensemble_source": str(src), "ensemble_names": list(likelihood.structure.names),
            "ensemble_values": [float(x) for x in likelihood.draws.ravel()],
            "ensemble_pointwise": f"log_likelihood.{POINTWISE_VAR}: each building draw's log-likelihood / S "
                                  f"(their sum is sample_stats.lp_data); az.loo leaves one building out"}


def attach_pointwise(idata, likelihood: EnsembleLikelihood):
    """Add each building draw's share of the log-likelihood as the ``log_likelihood`` group and the ensemble's
    attributes (:func:`ensemble_attrs`) to the posterior.

    Variable :data:`POINTWISE_VAR` with dims (chain, draw, building): log L_s(θ) / S, so that its sum over
    ``building`` is the objective the sampler saw (``sample_stats.lp_data``) and ``arviz.loo(idata)`` treats
    the building draws as the observations (leave one building out). Returns ``idata`` (changed in place).

    Parameters
    ----------
    idata : arviz.InferenceData
        A run of the ensemble's model (posterior m_d, k_d, c_d).
    likelihood : EnsembleLikelihood
    """
    import warnings

    import xarray as xr

    from tmd_bayes.inference.params import PARAM_NAMES

    post = idata.posterior
    theta = np.stack([post[n].values for n in PARAM_NAMES], axis=-1)
    flat = theta.reshape(-1, 3)
    uniq, inv = np.unique(flat, axis=0, return_inverse=True)
    ll_u, _ = likelihood.pointwise_batch(uniq)
    ll = (ll_u[np.ravel(inv)] / likelihood.n_draws).reshape(*theta.shape[:2], likelihood.n_draws)
    ds = xr.Dataset({POINTWISE_VAR: (("chain", "draw", "building"), ll)},
                    coords={"chain": post.chain.values, "draw": post.draw.values,
                            "building": np.arange(likelihood.n_draws)})
    attrs = ensemble_attrs(likelihood)
    ds.attrs.update(note=attrs["ensemble_pointwise"])
    if "log_likelihood" in idata.groups():
        del idata.log_likelihood
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        idata.add_groups(log_likelihood=ds)
    for g in ("posterior", "sample_stats"):
        if g in idata.groups():
            idata[g].attrs.update(attrs)
    return idata
