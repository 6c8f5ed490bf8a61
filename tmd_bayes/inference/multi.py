"""Likelihood, prior and Metropolis-Hastings run with K dampers (``[dampers]``, K >= 2).

Parameters (the paper's units, one block per damper, in the model file's order)::

    without a mass budget:  θ = (m_d,1, k_d,1, c_d,1, ..., m_d,K, k_d,K, c_d,K)        3K parameters
    with mass_budget = b:   θ = (v_1, ..., v_(K-1), k_d,1, c_d,1, ..., k_d,K, c_d,K)    3K - 1 parameters

m_d as a fraction of the building's mass, k_d in MN/m, c_d in MN·s/m. With a budget the masses are
m_d,i = b s_i with the stick-breaking shares s_1 = v_1, s_i = v_i prod_(j<i) (1 - v_j), s_K = prod_(j<K) (1 - v_j)
(:func:`shares`); the prior v_i ~ Beta(α, (K - i) α) makes the shares Dirichlet(α, ..., α) (α the model's
``share_concentration``), and the dampers' own m_d priors are not used. The run stores each m_d,i too
(derived, posterior variables ``m_d_<name>``).

The likelihood is the paper's top-displacement one, log L = -sum_t x_top[t]^2 / (2 σ^2), computed by the
rank-K fast path (:class:`~tmd_bayes.physics.fast_multi.FastMultiModel`) with its dense fallback; any other
``[likelihood]`` objective (floor acceleration, drift, base shear, the strokes, a stroke limit: log L =
-Σ_q Σ_n Σ_r y_q^2 / (2 σ_q^2), :mod:`tmd_bayes.inference.objective`) by the dense RK4 map of the assembled
system with the rows of :mod:`tmd_bayes.physics.multi_outputs`; a stroke limit applies to every damper.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from tmd_bayes.errors import UserError
from tmd_bayes.inference.likelihood import STATUS_NONFINITE, STATUS_OK, STATUS_OUT_OF_SUPPORT, STATUS_STROKE
from tmd_bayes.inference.priors import JointPrior
from tmd_bayes.inference.suite import SuiteLikelihood
from tmd_bayes.physics.fast_multi import FastMultiModel
from tmd_bayes.physics.fast_multi_suite import FastMultiSuite
from tmd_bayes.physics.multi_outputs import MultiOutputs
from tmd_bayes.physics.records import GroundMotion
from tmd_bayes.physics.structure import MEGA, TMD, Building

__all__ = ["shares", "share_fractions", "MultiLikelihood", "MultiSuiteLikelihood", "MultiPrior", "parameter_names",
           "initial_theta", "initial_step", "likelihood_from_model", "prior_from_model", "masses_of",
           "MultiDamperError", "SHARE_STEP", "run_names", "run_gate",
           "mean_design", "parameter_units"]

#: default MH proposal sd of a stick-breaking fraction v_i
SHARE_STEP = 0.05


class MultiDamperError(UserError):
    """A model with several dampers asks for something not available with them."""


def shares(v) -> np.ndarray:
    """Stick-breaking: K - 1 fractions v in (0, 1) -> K shares on the simplex (s_K the rest)."""
    v = np.asarray(v, dtype=float)
    out = np.empty(v.size + 1)
    rest = 1.0
    for i, x in enumerate(v):
        out[i] = x * rest
        rest *= 1.0 - x
    out[-1] = rest
    return out


def share_fractions(s) -> np.ndarray:
    """The inverse of :func:`shares`: K shares (positive, summing to 1) -> K - 1 fractions v."""
    s = np.asarray(s, dtype=float)
    s = s / s.sum()
    v = np.empty(s.size - 1)
    rest = 1.0
    for i in range(s.size - 1):
        v[i] = s[i] / rest
        rest -= s[i]
    return v


def parameter_names(ds) -> tuple:
    """The run's parameter names for the damper set ``ds`` (:class:`tmd_bayes.dampers_config.DamperSet`)."""
    if ds.mass_budget is None:
        return tuple(f"{p}_{d.name}" for d in ds.dampers for p in ("m_d", "k_d", "c_d"))
    return tuple(f"v_{i + 1}" for i in range(ds.k - 1)) + tuple(f"{p}_{d.name}" for d in ds.dampers
                                                                for p in ("k_d", "c_d"))


def masses_of(theta, k: int, budget) -> np.ndarray:
    """The K mass fractions of θ (module doc); θ may be (..., d) for many draws."""
    th = np.asarray(theta, dtype=float)
    if budget is None:
        return th[..., 0::3][..., :k]
    v = th[..., :k - 1]
    flat = v.reshape(-1, k - 1)
    out = np.array([shares(row) for row in flat]) * budget
    return out.reshape(v.shape[:-1] + (k,))


def _blocks(theta, k: int, budget):
    """(m fractions (K,), k_d MN/m (K,), c_d MN s/m (K,)) of one θ."""
    th = np.asarray(theta, dtype=float)
    if budget is None:
        b = th.reshape(k, 3)
        return b[:, 0], b[:, 1], b[:, 2]
    kc = th[k - 1:].reshape(k, 2)
    return masses_of(th, k, budget), kc[:, 0], kc[:, 1]


@dataclass(frozen=True, eq=False)
class MultiLikelihood:
    """log L(θ) = -sum x_top^2 / (2 σ^2) for K dampers on ``floors`` (1-based), θ as in the module doc.

    Parameters
    ----------
    building : Building
    record : GroundMotion
    floors : tuple of int
    sigma : float
        σ_data, m.
    substeps : int
    mass_budget : float or None
        Total mass fraction of the dampers (then θ holds K - 1 stick-breaking fractions instead of K masses).
    objective : Objective, optional
        :class:`tmd_bayes.inference.objective.Objective`; None or the paper's (top displacement, no stroke
        limit) runs the rank-K fast path with ``sigma``, any other the dense rows (module doc).
    """

    building: Building
    record: GroundMotion
    floors: tuple
    sigma: float
    substeps: int = 1
    mass_budget: float | None = None
    objective: object = None
    fast: FastMultiModel = field(init=False, repr=False)

    def __post_init__(self):
        object.__setattr__(self, "floors", tuple(int(f) for f in self.floors))
        if self.objective is not None and self.objective.is_paper:
            object.__setattr__(self, "sigma", float(self.objective.terms[0].sigma))
            object.__setattr__(self, "objective", None)
        object.__setattr__(self, "fast", FastMultiModel(self.building, self.record, self.floors, self.substeps))
        if self.objective is not None:
            object.__setattr__(self, "_outputs", MultiOutputs(self.building, self.record, self.floors,
                                                              self.objective, self.substeps))

    @property
    def k(self) -> int:
        return len(self.floors)

    @property
    def path_note(self) -> str:
        """'' unless the paper's objective runs the K-damper tridiagonal RK4 loop for every θ (a building
        without usable bare modes); then one line saying so and why (``tmd-bayes sample`` prints it)."""
        if self.objective is not None or self.fast.path != "loop":
            return ""
        return (f"likelihood: every evaluation runs the compiled {self.k}-damper tridiagonal RK4 loop "
                f"({self.building.n_floors} floors: {self.fast.stats.bare_reason or 'no usable bare modes'}; "
                f"the hybrid path serves one damper only)")

    def theta_si(self, theta) -> np.ndarray | None:
        """(K, 3) SI (kg, N/m, N s/m) of θ, or None outside the support (a mass or stiffness <= 0, a damping
        < 0, a fraction outside (0, 1))."""
        th = np.asarray(theta, dtype=float)
        if not np.all(np.isfinite(th)):
            return None
        if self.mass_budget is not None and not np.all((th[:self.k - 1] > 0) & (th[:self.k - 1] < 1)):
            return None
        m, kd, cd = _blocks(th, self.k, self.mass_budget)
        if not (np.all(m > 0) and np.all(kd > 0) and np.all(cd >= 0)):
            return None
        return np.column_stack([m * self.building.total_mass, kd * MEGA, cd * MEGA])

    def evaluate(self, theta) -> tuple[float, int]:
        """(log-likelihood, status) of θ; -inf with a status other than STATUS_OK when it does not exist."""
        si = self.theta_si(theta)
        if si is None:
            return -math.inf, STATUS_OUT_OF_SUPPORT
        if self.objective is not None:
            ss, peaks, st = self._outputs.run(si)
            if st != STATUS_OK:
                return -math.inf, int(st)
            if self.objective.stroke_limit is not None and float(np.max(peaks)) > self.objective.stroke_limit:
                return -math.inf, STATUS_STROKE
            ll = -0.5 * ss
            return (ll, STATUS_OK) if math.isfinite(ll) else (-math.inf, STATUS_NONFINITE)
        _, st, ss, _ = self.fast.run(si, want_y=False)
        if st != STATUS_OK:
            return -math.inf, int(st)
        return -ss / (2.0 * self.sigma * self.sigma), STATUS_OK

    def __call__(self, theta) -> float:
        return self.evaluate(theta)[0]

    def loglike_and_grad(self, theta, check_stability: bool = True):
        """(log L, d log L / dθ, status) by the exact dense adjoint
        (:func:`tmd_bayes.inference.multi_gradient.loglike_and_grad_multi`); what PyMC's gradient Op calls
        (through :func:`tmd_bayes.inference.gradient.value_and_grad`). ``check_stability`` is accepted for the
        single-damper interface (the adjoint always checks the RK4 map's spectral radius)."""
        from tmd_bayes.inference.multi_gradient import loglike_and_grad_multi

        return loglike_and_grad_multi(self, theta)

    def loglike_batch(self, thetas) -> tuple[np.ndarray, np.ndarray]:
        """(log-likelihoods (n,), statuses (n,)) of the rows of ``thetas`` (n, d)."""
        th = np.atleast_2d(np.asarray(thetas, dtype=float))
        out = [self.evaluate(row) for row in th]
        return np.array([o[0] for o in out], dtype=float), np.array([o[1] for o in out], dtype=np.int64)

    def peak_stroke(self, theta) -> float:
        """The largest peak stroke over the dampers at θ, m (nan where the response is not OK)."""
        si = self.theta_si(theta)
        if si is None:
            return float("nan")
        from tmd_bayes.physics.multi_outputs import multi_histories

        out, st = multi_histories(self.building, self.fast.tmds(si), self.record, ["stroke"],
                                  substeps=self.substeps)
        return float(np.max(np.abs(out["stroke"]))) if st == STATUS_OK else float("nan")

    def top_response(self, theta):
        """(top-floor displacement (N,) m or None, status) of θ."""
        si = self.theta_si(theta)
        if si is None:
            return None, STATUS_OUT_OF_SUPPORT
        y, st, _, _ = self.fast.run(si, want_y=True)
        return y, int(st)


@dataclass(frozen=True, eq=False)
class MultiPrior:
    """The prior of θ (module doc): each damper's (m_d, k_d, c_d) prior, or with a mass budget its k_d and
    c_d priors and Beta(α, (K - i) α) for the stick-breaking fraction v_i (Dirichlet(α) shares)."""

    priors: tuple  # one JointPrior per damper
    mass_budget: float | None = None
    concentration: float = 1.0

    @property
    def k(self) -> int:
        return len(self.priors)

    def logpdf(self, theta) -> float:
        th = np.asarray(theta, dtype=float)
        k = self.k
        if self.mass_budget is None:
            return float(sum(p.logpdf(th[3 * i:3 * i + 3]) for i, p in enumerate(self.priors)))
        from scipy.stats import beta

        v = th[:k - 1]
        if not np.all((v > 0) & (v < 1)):
            return -math.inf
        a = self.concentration
        lp = float(sum(beta.logpdf(x, a, (k - 1 - i) * a) for i, x in enumerate(v)))
        kc = th[k - 1:].reshape(k, 2)
        for p, (kd, cd) in zip(self.priors, kc):
            lp += p.priors["k_d"].logpdf1(float(kd)) + p.priors["c_d"].logpdf1(float(cd))
        return lp

    def logpdf_batch(self, thetas) -> np.ndarray:
        """:meth:`logpdf` of each row of ``thetas`` (n, d)."""
        return np.array([self.logpdf(row) for row in np.atleast_2d(np.asarray(thetas, dtype=float))])

    def supports(self, names) -> dict:
        """{parameter name: (lo, hi)} of each damper's k_d, c_d (and m_d without a budget) prior, for the
        convergence gate's prior-bound check; ``names`` are :func:`parameter_names` (a stick-breaking
        fraction v_i has no prior bound of the user's choosing and is left out)."""
        out = {}
        per = 3 if self.mass_budget is None else 2
        params = ("m_d", "k_d", "c_d") if self.mass_budget is None else ("k_d", "c_d")
        dampers = list(names[len(names) - per * self.k:])
        for i, p in enumerate(self.priors):
            for j, q in enumerate(params):
                out[dampers[per * i + j]] = tuple(float(x) for x in p.priors[q].support)
        return out

    def describe(self) -> dict:
        out = {}
        for i, p in enumerate(self.priors):
            for n, d in p.describe().items():
                if self.mass_budget is not None and n == "m_d":
                    continue
                out[f"{n}[{i + 1}]"] = d
        if self.mass_budget is not None:
            out["shares"] = f"Dirichlet({self.concentration:g}) by stick-breaking, budget {self.mass_budget:g}"
        return out


@dataclass(frozen=True, eq=False)
class MultiSuiteLikelihood(SuiteLikelihood):
    """The top-displacement likelihood of K dampers over every record of a suite: one
    :class:`MultiLikelihood` per record (each on the rank-K fast path at the record's own step, with its dense
    fallback), aggregated over the records by :class:`~tmd_bayes.inference.suite.SuiteLikelihood`'s own code
    (``aggregate`` "sum" or "normalized", the per-record terms of :meth:`pointwise`, the thread pool over the
    records, the gradient summed over the records).

    θ is :class:`MultiLikelihood`'s (3K, or 3K - 1 with ``mass_budget``); ``floors`` the dampers' 1-based floors.
    ``tmd_floor`` and ``engine`` play no part (every record runs the rank-K path); the method is RK4. One
    θ costs one rank-K eigen-solve shared by every record (:attr:`fast_multi`), then each record's recurrence
    at its own step, bit-identical to the record's own :class:`MultiLikelihood`; where the modal path gives up
    each record runs its own :class:`MultiLikelihood` (its dense fallback).
    """

    floors: tuple = ()
    mass_budget: float | None = None

    def __post_init__(self):
        object.__setattr__(self, "floors", tuple(int(f) for f in self.floors))
        if not self.floors:
            raise ValueError("MultiSuiteLikelihood: need at least one damper floor")
        if self.method != "rk4":
            raise ValueError(f"MultiSuiteLikelihood: RK4 only, got method {self.method!r}")
        super().__post_init__()

    @classmethod
    def from_model(cls, model, engine: str = "fast", *, suite=None, aggregate=None,
                   threads: int = 2) -> "MultiSuiteLikelihood":
        """From a model with several dampers that names a suite (or any such model plus ``suite``)."""
        ds = model.dampers
        suite = suite if suite is not None else model.suite()
        return cls(model.building, suite, model.sigma, None, model.substeps, engine,
                   aggregate or model.aggregate, threads, "rk4", floors=ds.floors, mass_budget=ds.mass_budget)

    @property
    def k(self) -> int:
        return len(self.floors)

    @property
    def n_params(self) -> int:
        return 3 * self.k - (self.mass_budget is not None)

    def _member(self, record):
        return MultiLikelihood(self.building, record, self.floors, self.sigma, self.substeps, self.mass_budget)

    def in_support(self, t) -> bool:
        return t.shape == (self.n_params,) and self.members[0].theta_si(t) is not None

    def _member_grad(self, i, theta, check_stability):
        return self.members[i].loglike_and_grad(theta)

    _shared_solve = True

    @property
    def fast_suite(self):
        """None: the single damper's shared path does not apply (see :meth:`_fast_terms`)."""
        return None

    @property
    def fast_multi(self) -> FastMultiSuite:
        """The rank-K path over all records with one eigen-solve per θ
        (:class:`~tmd_bayes.physics.fast_multi_suite.FastMultiSuite`), built on first use."""
        fs = self.__dict__.get("_fast")
        if fs is None:
            fs = FastMultiSuite(self.building, tuple(self.suite), self.floors, self.substeps)
            object.__setattr__(self, "_fast", fs)
        return fs

    def _fast_terms(self, t):
        """Each record's unweighted log-likelihood with one rank-K eigen-solve for all records (bit-identical to
        each record's own :class:`MultiLikelihood`): (ll (R,), status (R,)), or None when the modal path gives
        up for θ (each record then runs its own fast path and dense fallback)."""
        out = self.fast_multi.sumsq(self.members[0].theta_si(t), self.map_records)
        if out is None:
            return None
        status, ss = out
        ll = -ss / (2.0 * self.sigma * self.sigma)
        return ll, status

    def tmd(self, theta):
        raise TypeError("MultiSuiteLikelihood: several dampers; use tmds()")

    def tmds(self, thetas) -> tuple:
        """The dampers (SI) of a design (K, 3) in the paper's units (m_d fraction, k_d MN/m, c_d MN s/m), on
        this likelihood's floors."""
        th = np.asarray(thetas, dtype=float).reshape(self.k, 3)
        b = self.building
        return tuple(TMD(float(t[0]) * b.total_mass, float(t[1]) * MEGA, float(t[2]) * MEGA, f)
                     for t, f in zip(th, self.floors))

    def top_responses(self, theta) -> list:
        t = np.asarray(theta, dtype=float)
        return self.map_records(lambda i: self.members[i].top_response(t)[0])


def likelihood_from_model(model):
    """The likelihood of a model with several dampers: :class:`MultiLikelihood` on one record (the model's
    ``[likelihood]`` objective), :class:`MultiSuiteLikelihood` over a ``[record] suite`` (the top displacement,
    the model's ``aggregate``)."""
    ds = model.dampers
    if ds is None:
        raise MultiDamperError(f"{model.path}: one damper: use tmd_bayes.inference.likelihood.Likelihood")
    if model.method != "rk4":
        raise MultiDamperError(f"{model.path}: [simulation] method = {model.method}: several dampers sample with "
                               f"RK4 only")
    if model.is_suite:
        if ds.placed:
            raise MultiDamperError(f"{model.path}: [record] suite with a placed damper ([dampers.NAME] floors): "
                                   f"the hand-written MH takes it (tmd_bayes.inference.placement."
                                   f"placement_likelihood, --sampler mh), PyMC not yet")
        return MultiSuiteLikelihood.from_model(model)
    obj = model.objective
    return MultiLikelihood(model.building, model.record(), ds.floors, model.sigma, model.substeps, ds.mass_budget,
                           obj)


def prior_from_model(model) -> MultiPrior:
    """The prior of a model with several dampers (each damper's priors; the model's [priors] by default)."""
    ds = model.dampers
    return MultiPrior(tuple(JointPrior.from_config(d.priors) for d in ds.dampers), ds.mass_budget,
                      ds.share_concentration)


def initial_theta(ds) -> np.ndarray:
    """The MH start of every chain from each damper's ``initial`` (its masses normalised into the budget)."""
    ini = np.array([d.initial for d in ds.dampers], dtype=float)
    if ds.mass_budget is None:
        return ini.ravel()
    return np.concatenate([share_fractions(ini[:, 0]), ini[:, 1:].ravel()])


def initial_step(ds) -> np.ndarray:
    """Proposal sd per parameter: each damper's ``step``; :data:`SHARE_STEP` for a stick-breaking fraction."""
    st = np.array([d.step for d in ds.dampers], dtype=float)
    if ds.mass_budget is None:
        return st.ravel()
    return np.concatenate([np.full(ds.k - 1, SHARE_STEP), st[:, 1:].ravel()])


def run_names(ds) -> tuple:
    """(continuous parameter names, ``floor_<name>`` of each placed damper) of a run of the damper set ``ds``
    (one placed damper: m_d, k_d, c_d)."""
    from tmd_bayes.inference.params import PARAM_NAMES

    cont = PARAM_NAMES if ds.k == 1 else parameter_names(ds)
    return tuple(cont), tuple(f"floor_{d.name}" for d in ds.dampers if d.candidates is not None)


def run_gate(idata, model, *, summary=None):
    """The convergence gate (:func:`tmd_bayes.inference.gate.check_run`) of a run with several or placed
    dampers (MH or PyMC): every continuous parameter and every placed damper's floor (a floor every chain kept
    at one value throughout has no R-hat and is left out), the prior-bound check on each damper's k_d, c_d
    (and m_d without a budget)."""
    from tmd_bayes.inference.gate import check_run

    ds = model.dampers
    cont, floors = run_names(ds)
    floors = tuple(f for f in floors if f in idata.posterior and np.ptp(idata.posterior[f].values) > 0)
    if ds.k == 1:
        jp = JointPrior.from_config(ds.dampers[0].priors)
        supports = {n: tuple(s) for n, s in zip(cont, jp.support)}
    else:
        supports = prior_from_model(model).supports(cont)
    return check_run(idata, params=cont + floors, summary=summary, draw_names=cont, supports=supports,
                     bins=model.sampler.bins)


def mean_design(idata, ds) -> tuple[np.ndarray, tuple]:
    """The posterior-mean design of a K-damper or placement run: ((K, 3) θ in the paper's units -- each
    damper's mean m_d (with a budget: the mean of the derived masses, which sum to it), k_d, c_d --, the floors:
    a fixed damper's own, a placed damper's most probable floor)."""
    names = run_names(ds)[0]
    draws = np.stack([np.asarray(idata.posterior[n].values, float) for n in names], axis=-1).reshape(-1, len(names))
    mean = draws.mean(axis=0)
    if ds.k == 1 or ds.mass_budget is None:
        m, kd, cd = mean[0::3], mean[1::3], mean[2::3]
    else:
        m, kd, cd = masses_of(draws, ds.k, ds.mass_budget).mean(axis=0), mean[ds.k - 1::2], mean[ds.k::2]
    floors = list(ds.floors)
    for i, d in enumerate(ds.dampers):
        if f"floor_{d.name}" in idata.posterior:
            v, c = np.unique(idata.posterior[f"floor_{d.name}"].values, return_counts=True)
            floors[i] = int(v[np.argmax(c)])
    return np.column_stack([m, kd, cd]), tuple(floors)


def parameter_units(names) -> dict:
    """{name: units} of the run's parameters (``m_d_top`` -> the unit of m_d; ``v_i``: a share fraction)."""
    from tmd_bayes.inference.params import PARAM_NAMES, PARAM_UNITS

    out = {}
    for n in names:
        base = next((p for p in PARAM_NAMES if n == p or n.startswith(p + "_")), None)
        out[n] = PARAM_UNITS[base] if base else "stick-breaking fraction of the mass budget"
    return out
