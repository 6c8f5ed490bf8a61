"""PyMC with several dampers (``[dampers]``), and with the floor of a damper as a parameter (placement).

The single-damper PyMC machinery (:mod:`tmd_bayes.inference.pymc_model`, :mod:`tmd_bayes.inference.pymc_run`)
runs unchanged; this module gives it the K-damper problem (:func:`pymc_problem`):

* **parameters** -- θ of :mod:`tmd_bayes.inference.multi` (3K, or 3K - 1 with a mass budget: the stick-breaking
  fractions ``v_i ~ Beta(α, (K - i) α)``, i.e. Dirichlet(α) shares, and each damper's k_d, c_d), each with its
  damper's prior (:func:`~tmd_bayes.inference.pymc_model.pymc_prior`), named as the MH run names them
  (:func:`~tmd_bayes.inference.multi.parameter_names`);
* **likelihood** -- :class:`~tmd_bayes.inference.multi.MultiLikelihood` in the single-damper Ops
  (:class:`~tmd_bayes.inference.pymc_model.LogLikeGradOp` / ``LogLikeOp``): the value is the rank-K fast path's,
  the gradient the exact dense adjoint over all parameters
  (:func:`~tmd_bayes.inference.multi_gradient.loglike_and_grad_multi`, through
  :meth:`MultiLikelihood.loglike_and_grad <tmd_bayes.inference.multi.MultiLikelihood.loglike_and_grad>`);
* **placement** -- each placed damper's floor is ``pm.Categorical("floor_index_<name>")`` over its candidate
  floors (uniform prior), and the likelihood is :class:`PlacementOp` of (θ, floors): PyMC's ``pm.sample`` then
  builds a compound step, CategoricalGibbsMetropolis on each floor index (the exact conditional over the
  candidates given θ) and NUTS (or Metropolis) on θ. The run stores ``floor_<name>`` (the floor, 1-based),
  as the hand-written MH placement run (:mod:`tmd_bayes.inference.placement`) does.

The run file has the MH K-damper run's posterior variables (plus ``m_d_<name>`` derived with a budget) and the
PyMC run layout's sample_stats and attrs (``lp_data``, ``log_prior``, ``lp``, ``status``, ``accepted``; the
attrs ``dampers`` and ``mass_budget`` of the MH run).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import pymc as pm
import pytensor.tensor as pt
from pytensor.gradient import DisconnectedType, grad_not_implemented
from pytensor.graph.basic import Apply

from tmd_bayes.errors import UsageError
from tmd_bayes.inference.gradient import value_and_grad
from tmd_bayes.inference.multi import (initial_theta, likelihood_from_model, masses_of, parameter_names,
                                       parameter_units, prior_from_model)
from tmd_bayes.inference.params import PARAM_NAMES
from tmd_bayes.inference.placement import PlacementLikelihood, placement_likelihood
from tmd_bayes.inference.priors import JointPrior
from tmd_bayes.inference.pymc_model import LogLikeGradOp, LogLikeOp, StatusCounter, _MemoOp, pymc_prior

__all__ = ["PymcProblem", "pymc_problem", "PlacementOp", "build_multi_model", "PLACEMENT_SAMPLERS",
           "parameter_units"]

#: PyMC samplers that take a discrete floor (a compound step with CategoricalGibbsMetropolis on the floors)
PLACEMENT_SAMPLERS = ("nuts", "metropolis")


class PlacementOp(_MemoOp):
    """(θ (d,), floors (K,) int, 1-based) -> log L, or (log L, d log L/dθ) with ``gradient``.

    The likelihood is a :class:`~tmd_bayes.inference.placement.PlacementLikelihood` (one damper: the
    single-damper :class:`~tmd_bayes.inference.likelihood.Likelihood` on that floor; several:
    :class:`~tmd_bayes.inference.multi.MultiLikelihood`; each floor set's model cached). The value and the
    gradient for a floor set are :func:`tmd_bayes.inference.gradient.value_and_grad`'s for that floor set's
    likelihood (zero gradient where the value is -inf). The floors are discrete: no gradient flows to them.
    """

    def __init__(self, likelihood: PlacementLikelihood, *, gradient: bool = True, memo_size: int = 8,
                 counter: StatusCounter | None = None):
        super().__init__(likelihood, memo_size=memo_size, counter=counter)
        self.gradient = bool(gradient)

    def make_node(self, theta, floors):
        theta = pt.as_tensor_variable(theta)
        floors = pt.as_tensor_variable(floors)
        if theta.ndim != 1 or floors.ndim != 1:
            raise TypeError("PlacementOp: θ and the floors must be vectors")
        outs = [pt.dscalar(), pt.dvector()] if self.gradient else [pt.dscalar()]
        return Apply(self, [pt.cast(theta, "float64"), pt.cast(floors, "int64")], outs)

    def _compute(self, key):
        d = key.size - self.likelihood.k
        theta, floors = key[:d], tuple(int(f) for f in key[d:])
        lk = self.likelihood.model(floors)
        if self.gradient:
            return value_and_grad(lk, theta)
        return lk.evaluate(theta)

    def evaluate(self, theta, floors):
        """(log L, gradient, status) with ``gradient``, else (log L, status); memoised."""
        key = np.concatenate([np.asarray(theta, dtype=np.float64).ravel(),
                              np.asarray(floors, dtype=np.float64).ravel()])
        return self._cached(np.ascontiguousarray(key), self._compute)

    def perform(self, node, inputs, outputs):
        out = self.evaluate(inputs[0], inputs[1])
        outputs[0][0] = np.asarray(out[0], dtype=np.float64)
        if self.gradient:
            outputs[1][0] = np.array(out[1], dtype=np.float64)

    def connection_pattern(self, node):
        return [[True] * len(node.outputs), [False] * len(node.outputs)]

    def grad(self, inputs, output_grads):
        theta, floors = inputs
        if not self.gradient:
            return [grad_not_implemented(self, 0, theta, "PlacementOp(gradient=False) has no gradient"),
                    DisconnectedType()()]
        g_ll, g_grad = output_grads
        if not isinstance(g_grad.type, DisconnectedType):
            return [grad_not_implemented(self, 0, theta, "second derivatives of the RK4 likelihood"),
                    DisconnectedType()()]
        if isinstance(g_ll.type, DisconnectedType):
            return [pt.zeros_like(theta), DisconnectedType()()]
        _, grad = self(theta, floors)
        return [g_ll * grad, DisconnectedType()()]


def _prior_rvs(ds, prior, names):
    """The PyMC random variables of θ, in θ's order (inside a model context)."""
    if ds.k == 1:
        return [pymc_prior(n, prior.priors[n]) for n in PARAM_NAMES]
    rvs = []
    if ds.mass_budget is None:
        for p, d in zip(prior.priors, ds.dampers):
            rvs += [pymc_prior(f"{q}_{d.name}", p.priors[q]) for q in PARAM_NAMES]
        return rvs
    a = np.float64(ds.share_concentration)
    for i in range(ds.k - 1):
        rvs.append(pm.Beta(f"v_{i + 1}", alpha=a, beta=np.float64((ds.k - 1 - i)) * a))
    for p, d in zip(prior.priors, ds.dampers):
        rvs += [pymc_prior(f"{q}_{d.name}", p.priors[q]) for q in ("k_d", "c_d")]
    return rvs


def build_multi_model(model_config, *, likelihood, prior, gradient: bool = True,
                      counter: StatusCounter | None = None, memo_size: int = 8):
    """The PyMC model of a model file with several (or placed) dampers.

    Parameters
    ----------
    model_config : ModelConfig
        With ``dampers`` set.
    likelihood : MultiLikelihood or PlacementLikelihood
        (placed dampers: a :class:`~tmd_bayes.inference.placement.PlacementLikelihood`)
    prior : MultiPrior or JointPrior
        (one placed damper: its :class:`~tmd_bayes.inference.priors.JointPrior`)
    gradient : bool
        True: the Op has the exact gradient (NUTS); False: the value only.
    counter : StatusCounter, optional
    memo_size : int

    Returns
    -------
    pymc.Model
        Free variables named as :func:`tmd_bayes.inference.multi.parameter_names` (one placed damper: m_d,
        k_d, c_d), ``floor_index_<name>`` per placed damper (an index into its candidate floors), the potential
        ``loglike``; ``model.logp(jacobian=False)`` at a point is the prior's log-density plus the
        log-likelihood (plus the floors' uniform log-prior ``-log(n candidates)`` per placed damper). The Op is
        ``model.tmd_op``.
    """
    ds = model_config.dampers
    names = _names(ds)
    with pm.Model() as pm_model:
        theta = pt.stack(_prior_rvs(ds, prior, names))
        if ds.placed:
            op = PlacementOp(likelihood, gradient=gradient, memo_size=memo_size, counter=counter)
            floors = []
            for d in ds.dampers:
                if d.candidates is None:
                    floors.append(pt.as_tensor_variable(np.int64(d.floor)))
                    continue
                n = len(d.candidates)
                idx = pm.Categorical(f"floor_index_{d.name}", p=np.full(n, 1.0 / n))
                floors.append(pt.as_tensor_variable(np.asarray(d.candidates, dtype=np.int64))[idx])
            out = op(theta, pt.stack(floors))
        else:
            op = (LogLikeGradOp if gradient else LogLikeOp)(likelihood, memo_size=memo_size, counter=counter)
            out = op(theta)
        pm.Potential("loglike", out[0] if gradient else out)
    pm_model.tmd_op = op
    pm_model.tmd_units = parameter_units(names)
    return pm_model


def _names(ds) -> tuple:
    return PARAM_NAMES if ds.k == 1 else parameter_names(ds)


@dataclass
class PymcProblem:
    """What :func:`tmd_bayes.inference.pymc_run.sample_pymc` needs of a model beyond the single damper's.

    Attributes
    ----------
    names : tuple of str
        The continuous parameters, in θ's order.
    units : dict
    initial : ndarray
        θ at the start ([dampers.NAME] initial, the masses normalised into the budget).
    likelihood, prior
        As :func:`build_multi_model` takes them.
    build : callable (gradient, counter) -> pymc.Model
    initvals : dict
        ``pm.sample(initvals=...)``.
    pointwise : callable (posterior Dataset) -> (θ (chain, draw, d), log L, status, log prior, extra, discrete)
        ``extra``: posterior variables to add (derived masses, ``floor_<name>``); ``discrete``: the floors
        (chain, draw, K) or None, for the "draw moved" flag.
    attrs : dict
        Run attributes (``dampers``, ``mass_budget``, ``candidates``).

    The run keeps the posterior variables ``names`` and ``extra``; PyMC's floor indices are replaced by the
    floors.
    """

    names: tuple
    units: dict
    initial: np.ndarray
    likelihood: object
    prior: object
    build: Callable
    initvals: dict
    pointwise: Callable
    attrs: dict = field(default_factory=dict)


def pymc_problem(model, sampler: str) -> PymcProblem:
    """The PyMC problem of a model with several or placed dampers (module doc).

    Raises
    ------
    UsageError
        A sampler that cannot take a discrete floor (placement: :data:`PLACEMENT_SAMPLERS`).
    MultiDamperError
        What :func:`tmd_bayes.inference.multi.likelihood_from_model` refuses (a record suite, another objective,
        another integrator).
    """
    ds = model.dampers
    names = _names(ds)
    if ds.placed and sampler not in PLACEMENT_SAMPLERS:
        raise UsageError(f"--sampler {sampler}: a damper's floor is sampled (placement, [dampers.NAME] floors); "
                         f"PyMC takes it with --sampler {' or '.join(PLACEMENT_SAMPLERS)} (a compound step with "
                         f"CategoricalGibbsMetropolis on the floor)")
    other = getattr(likelihood_from_model(model), "objective", None) is not None  # its refusals: suite, method
    if other and (sampler in ("nuts", "nutpie") or ds.placed):
        raise UsageError(f"--sampler {sampler}: a [dampers] model (several or placed dampers) with another [likelihood] objective than the top-floor "
                         f"displacement: the exact gradient{' and the placement Op' if ds.placed else ''} cover "
                         f"the top displacement only; use --sampler mh"
                         + ("" if ds.placed else " (or metropolis, demetropolisz, smc: no gradient)"))
    if ds.placed:
        lk = placement_likelihood(model)
        prior = JointPrior.from_config(ds.dampers[0].priors) if ds.k == 1 else prior_from_model(model)
    else:
        lk = likelihood_from_model(model)
        prior = prior_from_model(model)
    theta0 = np.asarray(ds.dampers[0].initial, dtype=float) if ds.k == 1 else initial_theta(ds)
    initvals = {n: float(v) for n, v in zip(names, theta0)}
    placed = [(i, d) for i, d in enumerate(ds.dampers) if d.candidates is not None]
    for _, d in placed:
        initvals[f"floor_index_{d.name}"] = int(d.candidates.index(d.floor))

    def pointwise(post):
        theta = np.stack([post[n].values for n in names], axis=-1)
        shape = theta.shape[:2]
        flat = theta.reshape(-1, len(names))
        extra, discrete = {}, None
        if ds.mass_budget is not None:
            m = masses_of(theta, ds.k, ds.mass_budget)
            for i, d in enumerate(ds.dampers):
                extra[f"m_d_{d.name}"] = m[..., i]
        if ds.placed:
            fl = np.empty(shape + (ds.k,), dtype=np.int64)
            for i, d in enumerate(ds.dampers):
                if d.candidates is None:
                    fl[..., i] = d.floor
                else:
                    idx = np.asarray(post[f"floor_index_{d.name}"].values, dtype=np.int64)
                    fl[..., i] = np.asarray(d.candidates, dtype=np.int64)[idx]
                    extra[f"floor_{d.name}"] = fl[..., i]
            out = [lk.evaluate(t, f) for t, f in zip(flat, fl.reshape(-1, ds.k))]
            ll = np.array([o[0] for o in out], dtype=float)
            st = np.array([o[1] for o in out], dtype=np.int64)
            discrete = fl
        else:
            ll, st = lk.loglike_batch(flat)
        lprior = prior.logpdf_batch(flat)
        return theta, ll.reshape(shape), st.reshape(shape), lprior.reshape(shape), extra, discrete

    attrs = dict(dampers=", ".join(f"{d.name}@{d.floor}" for d in ds.dampers),
                 mass_budget=float(ds.mass_budget) if ds.mass_budget is not None else -1.0)
    if ds.placed:
        attrs["candidates"] = "; ".join(f"{d.name}: {list(d.candidates) if d.candidates else d.floor}"
                                        for d in ds.dampers)
    return PymcProblem(
        names=names, units=parameter_units(names), initial=theta0, likelihood=lk, prior=prior,
        build=lambda gradient, counter: build_multi_model(model, likelihood=lk, prior=prior, gradient=gradient,
                                                          counter=counter),
        initvals=initvals, pointwise=pointwise, attrs=attrs)
