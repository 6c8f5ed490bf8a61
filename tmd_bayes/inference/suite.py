"""The likelihood over a record suite: one :class:`~tmd_bayes.inference.likelihood.Likelihood` per record,
each at its own step, combined.

Aggregates (``[likelihood] aggregate``)
---------------------------------------
``"sum"``         log L(θ) = Σ_r log L_r(θ) = -Σ_r Σ_n x_top,r[n]² / (2σ²): the paper's misfit summed over the
                  records. A record counts by its number of samples and by the square of its amplitude, so
                  a long, strong or finely sampled record dominates.
``"normalized"``  log L(θ) = Σ_r log L_r(θ) / J0_r, J0_r = Σ_n x0_r[n]² / (2σ²) the record's misfit with no
                  TMD: every record's term is -J_r(θ)/J0_r(θ), minus the ratio of its mean-square top
                  displacement with the damper to that without, so each record has the same say whatever its
                  strength, length or step (σ cancels). The default.

The per-record terms (:meth:`SuiteLikelihood.pointwise`) are what the run file stores in its
``log_likelihood`` group, with the record as the observation dimension, so ``arviz.loo`` tells which records
drive the design. Their sum is the total the samplers see.

Speed: with the fast engine (RK4), one θ costs one eigen-solve of building + damper, shared by every record
(:class:`~tmd_bayes.physics.fast.FastSuite`), then each record's RK4 coefficients at its own step and its
modal recurrence. The records are split once into ``threads`` groups of about equal sample count (largest
first), one compiled call per group without the GIL. Other engines, and any θ where the modal path gives up,
evaluate each record on its own ``Likelihood`` on a persistent thread pool over the same groups. The answer
does not depend on the number of threads (each record's term is computed alone and the terms are summed in
record order).

Several dampers: :class:`tmd_bayes.inference.multi.MultiSuiteLikelihood` is this class over one K-damper
likelihood per record (the hooks ``_member``, ``in_support``, ``_member_grad``, ``n_params``); the aggregation,
the per-record terms, the thread pool and the gradient's sum over the records are this class's.
"""

from __future__ import annotations

import math
import os
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from tmd_bayes.inference.gradient import loglike_and_grad as _record_grad
from tmd_bayes.inference.gradient import in_support
from tmd_bayes.inference.gradient import modal_suite_grad as _suite_grad
from tmd_bayes.inference.gradient import value_and_grad as _value_and_grad
from tmd_bayes.inference.likelihood import (ENGINES, STATUS_NONFINITE, STATUS_OK, STATUS_OUT_OF_SUPPORT, Likelihood,
                                            theta_to_si)
from tmd_bayes.physics.fast import FastSuite, balanced_groups, compute_threads
from tmd_bayes.physics.simulate import simulate
from tmd_bayes.physics.structural_integrators import DEFAULT_RHO_INF
from tmd_bayes.physics.structure import TMD, Building
from tmd_bayes.physics.suites import RecordSuite
from tmd_bayes.procs import per_process, single_threaded_linalg

__all__ = ["SuiteLikelihood", "AGGREGATES", "likelihood_for", "pointwise_for_draws", "partition", "attach_pointwise",
           "POINTWISE_VAR"]

AGGREGATES = ("sum", "normalized")
#: the variable of the run file's ``log_likelihood`` group (dims chain, draw, record)
POINTWISE_VAR = "top_displacement"


#: indices 0..len(sizes)-1 in ``groups`` lists of about equal total size (the physics layer's helper)
partition = balanced_groups


@dataclass(frozen=True, eq=False)
class SuiteLikelihood:
    """Misfit likelihood of the top-floor displacement over every record of a suite.

    Parameters
    ----------
    building : Building
    suite : RecordSuite
    sigma : float
        σ_data in m.
    tmd_floor : int or None
    substeps : int
    engine : {"fast", "dense", "reference"}
        Passed to each record's :class:`Likelihood`.
    aggregate : {"normalized", "sum"}
        See the module docstring.
    threads : int
        Threads over the records (1 = in the calling thread).
    method, rho_inf
        Integrator of every record (as :class:`Likelihood`; the fast path is RK4's).

    Notes
    -----
    Duck-compatible with :class:`Likelihood` where the samplers use it (``evaluate``, ``__call__``,
    ``loglike_batch``, ``building``, ``record``, ``sigma``, ``substeps``, ``tmd_floor``, ``tmd``); ``record`` is
    the suite (``name``, ``sha256``, ``n`` = total samples, ``dt`` = smallest step). Picklable: the thread pool
    is made per process, on first use.
    """

    building: Building
    suite: RecordSuite
    sigma: float = 0.2
    tmd_floor: int | None = None
    substeps: int = 1
    engine: str = "fast"
    aggregate: str = "normalized"
    threads: int = 2
    method: str = "rk4"
    rho_inf: float = DEFAULT_RHO_INF

    def __post_init__(self):
        if self.aggregate not in AGGREGATES:
            raise ValueError(f"aggregate must be one of {', '.join(AGGREGATES)}, got {self.aggregate!r}")
        if self.engine not in ENGINES:
            raise ValueError(f"engine must be one of {', '.join(ENGINES)}, got {self.engine!r}")
        if int(self.threads) < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads!r}")
        object.__setattr__(self, "members", tuple(self._member(r) for r in self.suite))
        object.__setattr__(self, "_weights", None)

    # ---- what a suite over other members changes (tmd_bayes.inference.multi.MultiSuiteLikelihood: K dampers)
    #: length of θ
    n_params = 3
    #: True when :meth:`_fast_terms` shares one eigen-solve between the records without :attr:`fast_suite`
    #: (then :meth:`pointwise_batch` goes row by row through :meth:`pointwise`, as with the fast suite)
    _shared_solve = False

    def _member(self, record):
        """The likelihood of one record."""
        return Likelihood(self.building, record, self.sigma, self.tmd_floor, self.substeps, self.engine,
                          self.method, self.rho_inf)

    def in_support(self, t) -> bool:
        """θ (an array) is in the likelihood's support (shape (3,), finite, every component > 0)."""
        return t.shape == (3,) and bool(np.all(np.isfinite(t))) and bool(np.all(t > 0))

    def _member_grad(self, i, theta, check_stability):
        """(log L_i, ∇ log L_i, status) of record i alone (unweighted)."""
        return _record_grad(self.members[i], theta, check_stability=check_stability)

    # ---- plumbing -------------------------------------------------------------------------------
    def __getstate__(self):
        state = dict(self.__dict__)
        for k in ("_pool", "_fast", "_groups_cache"):
            state.pop(k, None)
        return state

    @property
    def _groups(self) -> list[list[int]]:
        """Record groups of the thread pool: :func:`~tmd_bayes.physics.fast.compute_threads` of ``threads``
        (at most the available cores and ``$TMD_BAYES_THREADS``), decided once per process."""
        return per_process(self, "_groups_cache",
                           lambda: partition([r.n for r in self.suite], compute_threads(int(self.threads))))

    def __setstate__(self, state):
        self.__dict__.update(state)

    @classmethod
    def from_model(cls, model, engine: str = "fast", *, suite: RecordSuite | None = None,
                   aggregate: str | None = None, threads: int = 2) -> "SuiteLikelihood":
        """From a :class:`~tmd_bayes.config.ModelConfig` that names a suite (or any model plus ``suite``)."""
        suite = suite if suite is not None else model.suite()
        agg = aggregate or getattr(model, "aggregate", "normalized")
        return cls(model.building, suite, model.sigma, model.tmd_floor, model.substeps, engine, agg, threads,
                   model.method, getattr(model, "rho_inf", DEFAULT_RHO_INF))

    def with_suite(self, suite: RecordSuite, **changes) -> "SuiteLikelihood":
        """The same likelihood over other records (e.g. one component, or short segments)."""
        import dataclasses

        return dataclasses.replace(self, suite=suite, **changes)  # every field kept (a subclass's too)

    @property
    def record(self) -> RecordSuite:
        return self.suite

    @property
    def ids(self) -> list[str]:
        return self.suite.ids

    def map_records(self, fn):
        """Run fn(i) for every record index, on the pool's groups; results in record order."""
        out = [None] * len(self.members)

        def work(group):
            for i in group:
                out[i] = fn(i)

        if len(self._groups) == 1:
            work(self._groups[0])
            return out
        pool = per_process(self, "_pool", lambda: ThreadPoolExecutor(len(self._groups), thread_name_prefix="suite"))
        for f in [pool.submit(work, g) for g in self._groups]:
            f.result()
        return out

    @property
    def fast_suite(self) -> FastSuite | None:
        """The shared-eigen-solve fast path over all records (:class:`~tmd_bayes.physics.fast.FastSuite`),
        built on first use; None unless the engine is "fast" and the method RK4."""
        if self.engine != "fast" or self.method != "rk4":
            return None
        fs = self.__dict__.get("_fast")
        if fs is None:
            fs = FastSuite(self.building, tuple(self.suite), self.tmd_floor, self.substeps, int(self.threads))
            object.__setattr__(self, "_fast", fs)
        return fs

    @property
    def path_note(self) -> str:
        """'' when the shared modal solve of :attr:`fast_suite` serves (and for another engine or method);
        otherwise one line: why it gives up for every θ, and the path each record's own likelihood takes
        (:attr:`Likelihood.path`, of the records evaluated so far: ``tmd-bayes sample`` prints it after the
        start was checked)."""
        fs = self.fast_suite
        if fs is None or fs._bare.lam.size:
            return ""
        built = [(i, m.fast_model) for i, m in zip(self.ids, self.members) if "_fast" in m.__dict__]
        text = (f"likelihood: the shared modal solve over the {len(self.members)} records gives up for every θ "
                f"({self.building.n_floors} floors: {fs._bare.reason.split(' (')[0]}); each record takes its own "
                f"path")
        if not built:
            return text
        counts: dict = {}
        for _, fm in built:
            counts[fm.path] = counts.get(fm.path, 0) + 1
        names = {"loop": "the tridiagonal RK4 loop"}
        text += ": " + ", ".join(f"{names.get(p, p)} on {c}" for p, c in counts.items())
        loops = [(i, fm) for i, fm in built if fm.path == "loop"]
        if loops and counts.get("loop") != len(built):
            text += (f" ({', '.join(i for i, _ in loops[:3])}{', ...' if len(loops) > 3 else ''}: "
                     f"{loops[0][1].hybrid_reason or 'no hybrid path'})")
        return text

    def _fast_terms(self, t):
        """Each record's unweighted log-likelihood by the fast suite path: (ll (R,), status (R,)), or None
        when the modal path gave up for this θ (each record then runs its own fast path and fallback)."""
        fs = self.fast_suite
        if fs is None:
            return None
        status, ss, fail = fs.sumsq(t * self.members[0]._scale)
        if fail:
            return None
        ll = ss * self.members[0]._ll_factor
        status = status.copy()
        status[(status == STATUS_OK) & ~np.isfinite(ll)] = STATUS_NONFINITE
        return ll, status

    @property
    def no_tmd_misfit(self) -> np.ndarray:
        """J0_r = Σ_n x0_r[n]² / (2σ²) of each record with no damper (the likelihood's integrator at the
        record's step), shape (R,)."""
        w = self.__dict__.get("_j0")
        if w is None:
            # one-thread BLAS before the first simulation, wherever this is first asked for: J0 is part of every
            # normalized likelihood, so a multi-threaded sum's other rounding would change its last bit
            single_threaded_linalg()

            def one(i):
                r = simulate(self.building, None, self.suite[i], method=self.method, substeps=self.substeps,
                             rho_inf=self.rho_inf)
                return r.misfit(self.sigma)

            w = np.array(self.map_records(one), dtype=float)
            object.__setattr__(self, "_j0", w)
        return w

    @property
    def weights(self) -> np.ndarray:
        """Factor on each record's log-likelihood: 1 (sum) or 1 / J0_r (normalized), shape (R,)."""
        w = self.__dict__.get("_weights")
        if w is None:
            w = np.ones(len(self.members)) if self.aggregate == "sum" else 1.0 / self.no_tmd_misfit
            object.__setattr__(self, "_weights", w)
        return w

    def tmd(self, theta) -> TMD:
        md, kd, cd = theta_to_si(theta, self.building.total_mass)
        return TMD(md, kd, cd, self.tmd_floor)

    # ---- evaluation -----------------------------------------------------------------------------
    def pointwise(self, theta) -> tuple[np.ndarray, int]:
        """Each record's weighted log-likelihood term, shape (R,), and one status (the first non-OK one in
        record order); all -inf unless status is OK."""
        single_threaded_linalg()
        w = self.weights
        t = np.asarray(theta, dtype=float)
        R = len(self.members)
        if not self.in_support(t):
            return np.full(R, -np.inf), STATUS_OUT_OF_SUPPORT
        fast = self._fast_terms(t)
        if fast is not None:
            ll, sts = fast
            bad = np.flatnonzero(sts != STATUS_OK)
            if bad.size:
                return np.full(R, -np.inf), int(sts[bad[0]])
            return ll * w, STATUS_OK
        res = self.map_records(lambda i: self.members[i].evaluate(t))
        ll = np.array([r[0] for r in res], dtype=float) * w
        for _, st in res:
            if st != STATUS_OK:
                return np.full(R, -np.inf), int(st)
        return ll, STATUS_OK

    def evaluate(self, theta) -> tuple[float, int]:
        """(log-likelihood, status): the sum of :meth:`pointwise` in record order; -inf unless OK."""
        ll, st = self.pointwise(theta)
        if st != STATUS_OK:
            return -np.inf, st
        total = float(np.sum(ll))
        return (total, STATUS_OK) if math.isfinite(total) else (-np.inf, STATUS_NONFINITE)

    def __call__(self, theta) -> float:
        return self.evaluate(theta)[0]

    def pointwise_batch(self, thetas) -> tuple[np.ndarray, np.ndarray]:
        """Rows of ``thetas`` (B, d) -> (terms (B, R), status (B,) int8); rows not OK are -inf."""
        t = np.asarray(thetas, dtype=float).reshape(-1, self.n_params)
        if self.fast_suite is not None or self._shared_solve:
            # row by row on the shared eigen-solve (one per θ instead of one per θ and record)
            R = len(self.members)
            ll = np.empty((t.shape[0], R))
            status = np.empty(t.shape[0], dtype=np.int8)
            for b in range(t.shape[0]):
                ll[b], status[b] = self.pointwise(t[b])
            return ll, status
        res = self.map_records(lambda i: self.members[i].loglike_batch(t))
        ll = np.stack([r[0] for r in res], axis=1) * self.weights[None, :]
        sts = np.stack([r[1] for r in res], axis=1)
        status = np.zeros(t.shape[0], dtype=np.int8)
        for b in np.flatnonzero(np.any(sts != STATUS_OK, axis=1)):
            status[b] = sts[b][np.flatnonzero(sts[b] != STATUS_OK)[0]]
            ll[b] = -np.inf
        return ll, status

    def loglike_batch(self, thetas) -> tuple[np.ndarray, np.ndarray]:
        """Log-likelihood of B parameter sets: (B, 3) -> (loglike (B,), status (B,) int8)."""
        ll, status = self.pointwise_batch(thetas)
        with np.errstate(invalid="ignore"):
            tot = np.sum(ll, axis=1)
        tot[status != STATUS_OK] = -np.inf
        return tot, status

    def loglike_and_grad(self, theta, *, check_stability=True):
        """(log-likelihood, gradient (3,), status): Σ_r w_r (log L_r, ∇ log L_r), exact for the RK4 recurrences.

        With the fast engine, one eigen-solve and one set of eigen-derivatives per θ shared by every record
        (:func:`tmd_bayes.inference.gradient.modal_suite_grad`); otherwise, and where the modal path gives up,
        each record's own :func:`tmd_bayes.inference.gradient.loglike_and_grad`."""
        if self.fast_suite is not None:
            out = _suite_grad(self, theta)
            if out is not None:
                return out
        return self.record_loglike_and_grad(theta, check_stability=check_stability)

    def value_and_grad(self, theta):
        """(log-likelihood, gradient (3,), status) with the value and status exactly :meth:`evaluate`'s (what
        PyMC's Op returns); with the fast engine both from one modal pass
        (:func:`tmd_bayes.inference.gradient.value_and_grad`)."""
        modal = None
        if type(self) is SuiteLikelihood and self.fast_suite is not None:
            modal = lambda t: _suite_grad(self, t) if in_support(t) else None  # noqa: E731
        return _value_and_grad(self, theta, modal=modal)

    def record_loglike_and_grad(self, theta, *, check_stability=True):
        """:meth:`loglike_and_grad` record by record (each record's own gradient; the suite-level fallback)."""
        w = self.weights
        res = self.map_records(lambda i: self._member_grad(i, theta, check_stability))
        for _, _, st in res:
            if st != STATUS_OK:
                return -np.inf, np.zeros(np.size(theta)), int(st)
        ll = float(sum(wi * r[0] for wi, r in zip(w, res)))
        g = np.sum([wi * r[1] for wi, r in zip(w, res)], axis=0)
        return ll, g, STATUS_OK

    def top_responses(self, theta) -> list[np.ndarray | None]:
        """Top-floor displacement of every record (m), None where not OK."""
        t = np.asarray(theta, dtype=float)
        return self.map_records(lambda i: self.members[i].top_response(t)[0])

    def close(self) -> None:
        """Stop the thread pools (they are also stopped at exit)."""
        pool = self.__dict__.pop("_pool", None)
        if pool is not None and pool[0] == os.getpid():
            pool[1].shutdown(wait=True)
        fs = self.__dict__.get("_fast")
        if fs is not None:
            fs.close()


def likelihood_for(model, engine: str = "fast", **kw):
    """The model's likelihood: a :class:`SuiteLikelihood` when ``[record] suite`` is set, else
    ``Likelihood.from_model``."""
    from tmd_bayes.argcheck import need_model

    need_model("model", model)
    if getattr(model, "is_suite", False):
        return SuiteLikelihood.from_model(model, engine, **kw)
    return Likelihood.from_model(model, engine=engine)


def pointwise_for_draws(likelihood: SuiteLikelihood, draws: np.ndarray, *, progress: bool = False,
                        chunk: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """Per-record log-likelihood terms of posterior draws (chain, draw, d) -> (chain, draw, R), status.

    Repeated rows (a rejected MH proposal repeats the state) are evaluated once."""
    d = np.asarray(draws, dtype=float)
    flat = d.reshape(-1, d.shape[-1])
    uniq, inv = np.unique(flat, axis=0, return_inverse=True)
    inv = np.ravel(inv)
    R = len(likelihood.members)
    out = np.empty((uniq.shape[0], R))
    st = np.empty(uniq.shape[0], dtype=np.int8)
    starts = range(0, uniq.shape[0], chunk)
    if progress and sys.stderr.isatty():
        from tqdm.auto import tqdm

        starts = tqdm(starts, desc="pointwise log-likelihood", unit="chunk", leave=False)
    for lo in starts:
        ll, s = likelihood.pointwise_batch(uniq[lo:lo + chunk])
        out[lo:lo + chunk] = ll
        st[lo:lo + chunk] = s
    return out[inv].reshape(d.shape[:-1] + (R,)), st[inv].reshape(d.shape[:-1])


def attach_pointwise(idata, likelihood: SuiteLikelihood, *, progress: bool = False, names=None, terms=None):
    """Add the per-record log-likelihood of every posterior draw as the ``log_likelihood`` group.

    Variable :data:`POINTWISE_VAR` with dims (chain, draw, record), coordinate ``record`` = the suite's ids;
    summed over ``record`` it equals ``sample_stats.lp_data`` (the per-draw total the sampler saw), so
    ``arviz.loo(idata)`` works with the records as observations. ``names``: the posterior variables of θ, in
    θ's order (default m_d, k_d, c_d; K dampers: :func:`tmd_bayes.inference.multi.parameter_names`). ``terms``:
    the terms (chain, draw, record) when computed elsewhere (a placement run's, each draw on its own floors:
    :func:`tmd_bayes.inference.placement.placement_pointwise`). Returns ``idata`` (changed in place).
    """
    import warnings

    import xarray as xr

    from tmd_bayes.inference.params import PARAM_NAMES

    post = idata.posterior
    if terms is None:
        theta = np.stack([post[n].values for n in (PARAM_NAMES if names is None else names)], axis=-1)
        ll, _ = pointwise_for_draws(likelihood, theta, progress=progress)
    else:
        ll = np.asarray(terms, dtype=float)
    ds = xr.Dataset({POINTWISE_VAR: (("chain", "draw", "record"), ll)},
                    coords={"chain": post.chain.values, "draw": post.draw.values, "record": likelihood.ids})
    ds.attrs.update(aggregate=likelihood.aggregate, suite=likelihood.suite.name,
                    note="per-record log-likelihood terms; their sum over record is sample_stats.lp_data")
    if "log_likelihood" in idata.groups():
        del idata.log_likelihood
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        idata.add_groups(log_likelihood=ds)
    return idata
