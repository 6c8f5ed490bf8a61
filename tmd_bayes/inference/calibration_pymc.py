"""The calibration posterior as a PyMC model, sampled by NUTS with the exact gradient.

:class:`SSEOp` maps the flat multipliers x (P,) to each channel's sum of squared residuals (C,)
(:meth:`CalibrationLikelihood.sse`); its ``grad`` is :class:`SSEVJPOp`, the vector-Jacobian product
sum_c g_c dSSE_c/dx from one adjoint pass (:meth:`CalibrationLikelihood.sse_vjp`), exact for the discrete
recurrence. The σ part (-N log σ_c - SSE_c / 2σ_c²) is written in PyTensor, so its gradient is symbolic.
Where the response is unstable the SSE is +inf (log-likelihood -inf) and the gradient zero.
"""

from __future__ import annotations

import numpy as np
import pymc as pm
import pytensor.tensor as pt
from pytensor.graph.basic import Apply
from pytensor.graph.op import Op

from tmd_bayes.inference.calibration import CalibrationLikelihood
from tmd_bayes.inference.pymc_model import pymc_prior
from tmd_bayes.inference.pytensor_config import configure_pytensor

configure_pytensor()

__all__ = ["SSEOp", "SSEVJPOp", "build_calibration_model", "sample_nuts"]


class _Memo:
    def __init__(self, lik):
        self.lik = lik
        self.key = None
        self.val = None

    def __getstate__(self):
        return {"lik": self.lik, "key": None, "val": None}


class SSEVJPOp(Op):
    """(x (P,), g (C,)) -> sum_c g_c dSSE_c/dx (P,), float64."""

    def __init__(self, lik: CalibrationLikelihood):
        self.lik = lik

    def make_node(self, x, g):
        x = pt.as_tensor_variable(x)
        g = pt.as_tensor_variable(g)
        return Apply(self, [x, g], [pt.dvector()])

    def perform(self, node, inputs, outputs):
        x, g = inputs
        _, grad, _ = self.lik.sse_vjp(np.asarray(x, dtype=float), np.asarray(g, dtype=float))
        outputs[0][0] = np.asarray(grad, dtype=np.float64)


class SSEOp(Op):
    """x (P,) -> SSE per channel (C,), float64 (+inf where the response is unstable or not finite)."""

    def __init__(self, lik: CalibrationLikelihood):
        self.lik = lik
        self.vjp = SSEVJPOp(lik)

    def make_node(self, x):
        x = pt.as_tensor_variable(x)
        return Apply(self, [x], [pt.dvector()])

    def perform(self, node, inputs, outputs):
        sse, _ = self.lik.sse(np.asarray(inputs[0], dtype=float))
        outputs[0][0] = np.asarray(sse, dtype=np.float64)

    def grad(self, inputs, output_grads):
        (x,) = inputs
        (g,) = output_grads
        return [self.vjp(x, g)]


def build_calibration_model(lik: CalibrationLikelihood, prior) -> pm.Model:
    """The PyMC model: each declared multiplier (``shape=(n,)`` when per story) and ``sigma`` (C,) with their
    priors (:func:`pymc_prior`), and the potential ``loglike`` = sum of the channels' Gaussian log-likelihoods
    (normalised, as :meth:`CalibrationLikelihood.evaluate`)."""
    sp = lik.structure
    noise = prior.priors[lik.names[lik.n_struct]]
    N = lik.data.n
    op = SSEOp(lik)
    with pm.Model() as model:
        parts = []
        for g in sp.groups:
            if g.per_story:
                parts.append(pymc_prior(g.name, g.prior, shape=(g.size,)))
            else:
                parts.append(pymc_prior(g.name, g.prior)[None])
        x = pt.concatenate(parts)
        sigma = pymc_prior("sigma", noise, shape=(lik.n_channels,))
        sse = op(x)
        ll = -0.5 * N * np.log(2 * np.pi) - N * pt.log(sigma) - sse / (2.0 * sigma ** 2)
        pm.Potential("loglike", pt.sum(ll))
    model.calibration_op = op
    return model


def _point(lik, theta) -> dict:
    sp = lik.structure
    out = {}
    for g in sp.groups:
        v = np.asarray(theta[g.slice], dtype=float)
        out[g.name] = v if g.per_story else float(v[0])
    out["sigma"] = np.asarray(theta[lik.n_struct:], dtype=float)
    return out


def _log_transformed(prior) -> bool:
    """True when PyMC samples this prior's variable as log x (its default transform)."""
    if prior.family in ("lognormal", "halfnormal", "gamma", "eq4_literal"):
        return True
    return prior.family == "truncnormal" and prior.lower == 0.0 and np.isinf(prior.upper)


def sample_nuts(lik: CalibrationLikelihood, prior, *, chains: int, draws: int, tune: int, seed: int,
                progress: bool = False, theta0=None, cov_log=None):
    """NUTS draws of θ (chain, draw, P + C) in ``lik.names`` order, sample stats and attrs.

    Chains start at ``theta0`` (the MAP) jittered by the Laplace covariance ``cov_log`` of log θ there (from
    ``seed``); the mass matrix is ``cov_log`` (dense, fixed; the step size adapts during ``tune``), or PyMC's
    adapted diagonal one without ``theta0``. One process (the gradient runs single-threaded in it).
    """
    import warnings

    model = build_calibration_model(lik, prior)
    init = None
    step_kw = {}
    if cov_log is not None and all(_log_transformed(p) for p in prior.priors.values()):
        from pymc.step_methods.hmc.quadpotential import QuadPotentialFull

        # every free variable is log-transformed (positive priors): the Laplace covariance of log θ is the
        # mass matrix in PyMC's sampling space (value variables in the order of lik.names)
        step_kw["potential"] = QuadPotentialFull(cov_log)
    if theta0 is not None and cov_log is not None:
        cov = np.asarray(cov_log) * np.outer(theta0, theta0)
        L = np.linalg.cholesky(cov)
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 2]))
        init = []
        for _ in range(chains):
            for _try in range(100):
                s = theta0 + 0.5 * L @ rng.standard_normal(theta0.size)
                if np.isfinite(prior.logpdf(s)) and lik.evaluate(s)[1] == 0:
                    break
            else:
                s = np.asarray(theta0, dtype=float)
            init.append(_point(lik, s))
    with model, warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=FutureWarning)
        step = pm.NUTS(**step_kw)
        idata = pm.sample(draws=draws, tune=tune, chains=chains, cores=1, random_seed=int(seed), step=step,
                          initvals=init, progressbar=progress, compute_convergence_checks=False,
                          return_inferencedata=True)
    post = idata.posterior
    cols = []
    for g in lik.structure.groups:
        v = post[g.name].values
        cols.append(v if g.per_story else v[:, :, None])
    cols.append(post["sigma"].values)
    flat = np.concatenate(cols, axis=2)
    ss = idata.sample_stats
    stats = {k: ss[k].values for k in ("lp", "diverging", "tree_depth", "step_size", "acceptance_rate")
             if k in ss}
    attrs = dict(sampler="nuts", draws=int(draws), tune=int(tune), mass_matrix="laplace" if step_kw else "adapt_diag",
                 divergences=int(np.sum(ss["diverging"].values)) if "diverging" in ss else 0,
                 map_theta=np.asarray(theta0).tolist() if theta0 is not None else [])
    return flat, stats, attrs
