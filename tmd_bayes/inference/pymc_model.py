"""The paper's Bayesian problem as a PyMC model: the project's likelihood as a black-box pytensor Op.

Two thin Ops around the one log-likelihood (:class:`~tmd_bayes.inference.likelihood.Likelihood`), numpy
in ``perform``:

* :class:`LogLikeOp` -- θ (3,) -> log L (scalar). Value only, for the gradient-free samplers
  (DEMetropolisZ, Metropolis, SMC); no gradient.
* :class:`LogLikeGradOp` -- θ (3,) -> (log L, d log L/dθ (3,)). The value is
  ``Likelihood.evaluate``; the gradient is the exact adjoint of the RK4 recurrence
  (:func:`tmd_bayes.inference.gradient.loglike_and_grad`). Its ``grad()`` returns the second output, so
  pytensor's ``grad`` works and NUTS can run. One Op for both is cheaper than two.

Where the likelihood is -inf (RK4 unstable, out of support, non-finite response) the gradient is
zero: no NaN reaches the sampler. Each Op keeps a small memo of the last few θ (PyMC asks for
the same point more than once, e.g. Metropolis per coordinate), and
counts the status of every evaluation (:class:`StatusCounter`), also across worker processes
when given a folder.

Both Ops pickle (the memo and counts are per process and are dropped), so PyMC can run chains
in worker processes (fork, spawn or forkserver). :func:`build_model` maps each prior family of
the model TOML to its PyMC distribution, with the same names and units as the MH sampler.
"""

from __future__ import annotations

import math
import os
import threading
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pymc as pm
import pytensor.tensor as pt
from pytensor.gradient import DisconnectedType, grad_not_implemented
from pytensor.graph.basic import Apply
from pytensor.graph.op import Op

from tmd_bayes.inference.params import PARAM_NAMES, PARAM_UNITS
from tmd_bayes.inference.gradient import value_and_grad
from tmd_bayes.inference.suite import SuiteLikelihood
from tmd_bayes.inference.likelihood import STATUS_NAMES, STATUS_OK, Likelihood
from tmd_bayes.inference.suite import likelihood_for
from tmd_bayes.inference.priors import JointPrior
from tmd_bayes.inference.pytensor_config import configure_pytensor

configure_pytensor()  # importing PyTensor compiles nothing; this runs before anything is compiled

__all__ = ["LogLikeOp", "LogLikeGradOp", "StatusCounter", "build_model", "pymc_prior", "initial_values"]


class StatusCounter:
    """Counts of likelihood evaluations by status code, in this process.

    With ``folder`` set, every evaluation that is not OK also appends one byte to
    ``folder/status<code>.<pid>``; :meth:`collect` sums those files, so counts made in PyMC's
    worker processes reach the parent. (Failures are rare, so this costs nothing in practice;
    OK evaluations are counted in memory only.)
    """

    def __init__(self, folder: str | os.PathLike | None = None):
        self.folder = None if folder is None else str(folder)
        self.reset()

    def reset(self) -> None:
        self.counts = {code: 0 for code in STATUS_NAMES}
        self.calls = 0

    def add(self, status: int) -> None:
        self.calls += 1
        self.counts[int(status)] = self.counts.get(int(status), 0) + 1
        if status != STATUS_OK and self.folder is not None:
            with open(os.path.join(self.folder, f"status{int(status)}.{os.getpid()}"), "ab") as fh:
                fh.write(b"x")

    def collect(self) -> dict[int, int]:
        """Non-OK counts summed over every process that wrote to ``folder`` (this one's without it)."""
        if self.folder is None:
            return {c: n for c, n in self.counts.items() if c != STATUS_OK}
        out = {c: 0 for c in STATUS_NAMES if c != STATUS_OK}
        for p in Path(self.folder).glob("status*.*"):
            code = int(p.name[len("status"):].split(".")[0])
            out[code] = out.get(code, 0) + p.stat().st_size
        return out

    def __getstate__(self):
        return {"folder": self.folder}

    def __setstate__(self, state):
        self.folder = state["folder"]
        self.reset()


class _MemoOp(Op):
    """Common part: the likelihood, a memo of the last ``memo_size`` θ, a status counter."""

    def __init__(self, likelihood: Likelihood, *, memo_size: int = 8, counter: StatusCounter | None = None):
        self.likelihood = likelihood
        self.memo_size = int(memo_size)
        self.counter = counter if counter is not None else StatusCounter()
        self._memo: OrderedDict = OrderedDict()
        self.memo_hits = 0
        # nutpie runs its chains as threads of one process, and the compiled kernels release the GIL: one
        # evaluation at a time (the likelihood's scratch buffers and counters are not shared-safe)
        self._lock = threading.Lock()

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_memo"] = OrderedDict()
        state["memo_hits"] = 0
        state.pop("_lock", None)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._lock = threading.Lock()

    def _cached(self, theta: np.ndarray, compute):
        key = theta.tobytes()
        with self._lock:
            hit = self._memo.get(key)
            if hit is not None:
                self._memo.move_to_end(key)
                self.memo_hits += 1
                return hit
            value = compute(theta)
            self.counter.add(value[-1])
            self._memo[key] = value
            if len(self._memo) > self.memo_size:
                self._memo.popitem(last=False)
            return value

    def make_node(self, theta):
        theta = pt.as_tensor_variable(theta)
        if theta.ndim != 1:
            raise TypeError(f"{type(self).__name__}: θ must be a vector, got ndim={theta.ndim}")
        return Apply(self, [pt.cast(theta, "float64")], self._output_types())


class LogLikeOp(_MemoOp):
    """θ = (m_d fraction, k_d MN/m, c_d MN·s/m), shape (3,) -> log-likelihood (float64 scalar).

    ``perform`` calls ``Likelihood.evaluate``; -inf outside the support or where RK4 is unstable.
    No gradient (use :class:`LogLikeGradOp` for NUTS).
    """

    def _output_types(self):
        return [pt.dscalar()]

    def evaluate(self, theta) -> tuple[float, int]:
        """(log-likelihood, status), memoised."""
        theta = np.ascontiguousarray(theta, dtype=np.float64)
        return self._cached(theta, self.likelihood.evaluate)

    def perform(self, node, inputs, outputs):
        outputs[0][0] = np.asarray(self.evaluate(inputs[0])[0], dtype=np.float64)

    def grad(self, inputs, output_grads):
        return [grad_not_implemented(self, 0, inputs[0], "LogLikeOp has no gradient; use LogLikeGradOp")]


class LogLikeGradOp(_MemoOp):
    """θ (3,) -> (log-likelihood scalar, gradient (3,)), both float64.

    The value is ``Likelihood.evaluate`` (the project's one likelihood); the gradient is the exact
    adjoint gradient of the same RK4 recurrence, zero where the value is -inf. ``grad()`` of the
    first output is ``g * gradient``; a gradient through the second output (a Hessian) is not
    implemented.
    """

    def _output_types(self):
        return [pt.dscalar(), pt.dvector()]

    def _compute(self, theta):
        # the value and status are Likelihood.evaluate's exactly; on the modal path one pass gives both
        if type(self.likelihood) is SuiteLikelihood or getattr(self.likelihood, "is_ensemble", False):
            return self.likelihood.value_and_grad(theta)  # a suite's one pass; a building ensemble's mean
        return value_and_grad(self.likelihood, theta)

    def evaluate(self, theta) -> tuple[float, np.ndarray, int]:
        """(log-likelihood, gradient (3,), status), memoised."""
        theta = np.ascontiguousarray(theta, dtype=np.float64)
        return self._cached(theta, self._compute)

    def perform(self, node, inputs, outputs):
        ll, g, _ = self.evaluate(inputs[0])
        outputs[0][0] = np.asarray(ll, dtype=np.float64)
        outputs[1][0] = np.array(g, dtype=np.float64)

    def connection_pattern(self, node):
        return [[True, True]]

    def grad(self, inputs, output_grads):
        g_ll, g_grad = output_grads
        (theta,) = inputs
        if not isinstance(g_grad.type, DisconnectedType):
            return [grad_not_implemented(self, 0, theta, "second derivatives of the RK4 likelihood")]
        _, grad = self(theta)
        if isinstance(g_ll.type, DisconnectedType):
            return [pt.zeros_like(theta)]
        return [g_ll * grad]


def pymc_prior(name: str, prior, **kwargs):
    """A PyMC random variable for one :mod:`tmd_bayes.inference.priors` prior (inside a model context).

    truncnormal -> TruncatedNormal(mu, sigma=sd, lower, upper); uniform -> Uniform;
    lognormal -> LogNormal(mu, sigma); halfnormal -> HalfNormal(sigma); gamma -> Gamma(alpha,
    beta) (beta a rate); eq4_literal -> its equivalent TruncatedNormal(mu, sqrt(2) sigma, lower=0).
    """
    family, p = prior.family, prior.params
    if family == "eq4_literal":
        family, p = "truncnormal", prior.equivalent.params
    # numpy float64, not Python floats: pytensor would store 1.5 or 0.0 as float32 constants
    p = {k: np.float64(v) for k, v in p.items()}
    if family == "truncnormal":
        upper = None if math.isinf(p["upper"]) else p["upper"]
        lower = None if math.isinf(p["lower"]) else p["lower"]
        return pm.TruncatedNormal(name, mu=p["mu"], sigma=p["sd"], lower=lower, upper=upper, **kwargs)
    if family == "uniform":
        return pm.Uniform(name, lower=p["lower"], upper=p["upper"], **kwargs)
    if family == "lognormal":
        return pm.LogNormal(name, mu=p["mu"], sigma=p["sigma"], **kwargs)
    if family == "halfnormal":
        return pm.HalfNormal(name, sigma=p["sigma"], **kwargs)
    if family == "gamma":
        return pm.Gamma(name, alpha=p["alpha"], beta=p["beta"], **kwargs)
    raise ValueError(f"prior {name}: family {family!r} has no PyMC mapping")


def initial_values(model_config) -> dict[str, float]:
    """The model's [sampler].initial as ``pm.sample(initvals=...)`` (paper units)."""
    return {n: float(v) for n, v in zip(PARAM_NAMES, model_config.sampler.initial)}


def build_model(model_config, *, likelihood: Likelihood | None = None, prior: JointPrior | None = None,
                gradient: bool = True, counter: StatusCounter | None = None, memo_size: int = 8):
    """The PyMC model of a model TOML: priors m_d, k_d, c_d (paper units) and the RK4 likelihood.

    Parameters
    ----------
    model_config : ModelConfig
    likelihood : Likelihood, optional
        Default ``Likelihood.from_model(model_config)`` (e.g. pass one on a record segment).
    prior : JointPrior, optional
        Default ``JointPrior.from_config(model_config.priors)``.
    gradient : bool
        True: :class:`LogLikeGradOp` (NUTS can run); False: :class:`LogLikeOp` (cheaper).
    counter : StatusCounter, optional
        Where the Op counts evaluations by status.
    memo_size : int

    Returns
    -------
    pymc.Model
        Free variables ``m_d``, ``k_d``, ``c_d`` and the potential ``loglike`` (no deterministic:
        the per-draw log-likelihood is computed after sampling, in one batch, by
        :mod:`tmd_bayes.inference.pymc_run`, which is cheaper than the Op once per draw). ``model.logp(jacobian=False)`` at a point
        equals ``prior.logpdf(θ) + likelihood(θ)``: both are normalised the same way (the
        likelihood's Gaussian constant is dropped in both), with no constant offset; they agree
        to ~1e-8 (PyMC's truncated-normal normaliser differs from scipy's by a few 1e-9). With
        the Jacobian (the default, what the samplers use) PyMC adds log |dx/dv| of each
        variable's transform. The Op is ``model.tmd_op``.
    """
    likelihood = likelihood if likelihood is not None else likelihood_for(model_config)
    prior = prior if prior is not None else JointPrior.from_config(model_config.priors)
    if tuple(prior.names) != PARAM_NAMES:
        raise ValueError(f"the prior must be over {PARAM_NAMES}, got {prior.names}")
    op_cls = LogLikeGradOp if gradient else LogLikeOp
    op = op_cls(likelihood, memo_size=memo_size, counter=counter)
    with pm.Model() as model:
        rvs = [pymc_prior(n, prior.priors[n]) for n in PARAM_NAMES]
        theta = pt.stack(rvs)
        ll = op(theta)[0] if gradient else op(theta)
        pm.Potential("loglike", ll)
    model.tmd_op = op
    model.tmd_units = dict(PARAM_UNITS)
    return model
