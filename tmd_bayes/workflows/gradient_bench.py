"""The gradient's lines of ``tmd-bayes bench``: its cost against the likelihood's, and what it buys NUTS.

* :func:`gradient_cost`: CPU time of one log-likelihood + exact gradient (:func:`tmd_bayes.inference.gradient.
  loglike_and_grad`) against one log-likelihood (``evaluate``), timed in interleaved blocks in this process, on
  the model's building, on the height family at 50 and 100 floors and on a record suite; the target is a
  gradient at most :data:`TARGET_GRAD_RATIO` times the likelihood (the cheap-gradient principle).
* :func:`nuts_vs_mh`: PyMC NUTS (with that gradient) and the adapted hand-written MH on the model, in one run:
  the lowest bulk ESS over the parameters per second of wall time of each (target for NUTS
  :data:`TARGET_NUTS_ESS_PER_S`); then the same NUTS run again with one CPU-bound competing process per core
  (real subprocesses, started and stopped here, each bounded in time), then quiet again: the loaded wall time
  against the mean of the quiet runs before and after it (target at most :data:`TARGET_LOADED_RATIO` ×; with as
  many chains as cores and one competitor per core, a fully parallel run is exactly 2×), with the CPU time of
  the runs' processes and the load average beside it. PyMC's parallel sampler hands every draw from a chain
  process to the main process and waits for its reply before the chain goes on, so under a competing load each
  draw also waits for two processes to be scheduled, which can take the ratio above 2×.
"""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np

from tmd_bayes.inference.likelihood import STATUS_OK, Likelihood
from tmd_bayes.physics.structure import MEGA, TONNE, Building
from tmd_bayes.procs import cpu_seconds

__all__ = ["gradient_cost", "nuts_vs_mh", "competing_load", "TARGET_GRAD_RATIO", "TARGET_NUTS_ESS_PER_S",
           "TARGET_LOADED_RATIO", "GRADIENT_HEIGHTS"]

TARGET_GRAD_RATIO = 5.0
TARGET_NUTS_ESS_PER_S = 100.0
TARGET_LOADED_RATIO = 2.0
GRADIENT_HEIGHTS = (50, 100)
#: a competing process ends by itself after this many seconds even if the bench is killed
LOAD_MAX_S = 900.0


def _height_case(n, record):
    """The height family (uniform floors of 360 t, T1 = 0.1 n s, 6.2 MN·s/m per story) with Den Hartog's
    damper of 3 % of the mass on the top floor: (likelihood, θ in paper units)."""
    from tmd_bayes.design.baselines import classical_tmd

    b = Building.with_period(n, 360 * TONNE, 0.1 * n, 6.2 * MEGA)
    t = classical_tmd(b, 0.03 * b.total_mass, "den_hartog")
    return Likelihood(b, record, 0.2), np.array([0.03, t.stiffness / MEGA, t.damping / MEGA])


def gradient_cost(model, theta, *, heights=GRADIENT_HEIGHTS, suite=None, out=print) -> dict:
    """Print one line per case: gradient CPU, likelihood CPU and their ratio (and the gradient's agreement
    with the dense adjoint on the model's building). Returns {case: (cpu_grad, cpu_like)}."""
    from threadpoolctl import threadpool_limits

    from tmd_bayes.inference import gradient as G
    from tmd_bayes.workflows.timing import format_time, interleaved_cpu

    record = model.record()
    fast = Likelihood.from_model(model)
    cases = [(f"{model.building.n_floors} floors (the model's building)", fast, np.asarray(theta, dtype=float))]
    for n in heights:
        L, th = _height_case(int(n), record)
        cases.append((f"{n} floors (height family, Den Hartog 3 %)", L, th))
    if suite:
        from tmd_bayes.inference.suite import SuiteLikelihood
        from tmd_bayes.physics.suites import RecordSuite, load_suite

        s = suite if isinstance(suite, RecordSuite) else load_suite(suite, progress=True)
        # one thread: a second thread's spin-wait between evaluations would count as the likelihood's CPU
        S = SuiteLikelihood(model.building, s, model.sigma, model.tmd_floor, model.substeps, threads=1)
        S.evaluate(theta)  # the no-TMD weights, outside the timing
        cases.append((f"suite {s.name} ({len(s)} records, one thread)", S, np.asarray(theta, dtype=float)))
    out(f"gradient (log-likelihood + exact gradient) against the log-likelihood alone, CPU per call, interleaved "
        f"(target ≤ {TARGET_GRAD_RATIO:g}×); record {record.name}:")
    res = {}
    fb0 = G.GRADIENT_STATS.fallbacks
    routes0 = dict(G.FALLBACK_ROUTES)
    worst = 0.0
    for label, L, th in cases:
        if hasattr(L, "loglike_and_grad"):  # a suite: its own (one eigen-solve for all records)
            g_call = lambda L=L, th=th: L.loglike_and_grad(th)  # noqa: E731
        else:
            g_call = lambda L=L, th=th: G.loglike_and_grad(L, th)  # noqa: E731
        ll, g, st = g_call()
        if st != STATUS_OK or L.evaluate(th)[1] != STATUS_OK:
            out(f"  {label}: status {st} at θ: skipped")
            continue
        t_like, t_grad = interleaved_cpu([lambda L=L, th=th: L.evaluate(th), g_call])
        ratio = t_grad / t_like
        worst = max(worst, ratio)
        res[label] = (t_grad, t_like)
        extra = ""
        if L is fast:
            with threadpool_limits(1):
                gd = G.dense_loglike_and_grad(L, th)[1]
            extra = f"; equals the dense adjoint to {np.max(np.abs(g - gd)) / np.max(np.abs(gd)):.0e}"
        out(f"  {label:<54} gradient {format_time(t_grad):>9}  likelihood {format_time(t_like):>9}  "
            f"ratio {ratio:4.1f}×{extra}")
    fb = G.GRADIENT_STATS.fallbacks - fb0
    routes = {k: v - routes0[k] for k, v in G.FALLBACK_ROUTES.items()}
    out(f"  target gradient ≤ {TARGET_GRAD_RATIO:g}× the likelihood's CPU in every case: "
        f"{'met' if res and worst <= TARGET_GRAD_RATIO else 'NOT met'} (highest {worst:.1f}×); fallbacks of the "
        f"modal gradient {fb} (to the tridiagonal adjoint {routes['tridiagonal']}, to the dense one "
        f"{routes['dense']})")
    return {"gradient_cost": res}


class competing_load:
    """Context manager: ``n`` CPU-bound Python processes (a busy loop each), started on entry and killed on
    exit; each also ends by itself after ``max_s`` seconds (so none outlives a killed bench)."""

    def __init__(self, n: int, max_s: float = LOAD_MAX_S):
        self.n = int(n)
        self.max_s = float(max_s)
        self.procs: list = []

    def __enter__(self):
        code = f"import time\nt = time.monotonic() + {self.max_s!r}\nwhile time.monotonic() < t:\n    pass\n"
        self.procs = [subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.DEVNULL)
                      for _ in range(self.n)]
        time.sleep(0.2)  # let them start spinning
        return self

    def __exit__(self, *exc):
        for p in self.procs:
            p.kill()
        for p in self.procs:
            p.wait(timeout=10)
        self.procs = []
        return False


def _min_ess(idata) -> float:
    import arviz as az

    from tmd_bayes.inference.params import PARAM_NAMES

    ess = az.ess(idata, var_names=list(PARAM_NAMES), method="bulk")
    return float(min(float(ess[n]) for n in PARAM_NAMES))


def _max_rhat(idata) -> float:
    import arviz as az

    from tmd_bayes.inference.params import PARAM_NAMES

    r = az.rhat(idata, var_names=list(PARAM_NAMES))
    return float(max(float(r[n]) for n in PARAM_NAMES))


def _load1() -> float:
    """The 1-minute load average (nan where the platform has none)."""
    import os

    try:
        return float(os.getloadavg()[0])
    except (OSError, AttributeError):  # pragma: no cover
        return float("nan")


def _timed(fn):
    """(fn(), CPU seconds it took in this process and the worker processes it started and joined)."""
    c0 = cpu_seconds()
    r = fn()
    return r, cpu_seconds() - c0


def nuts_vs_mh(model, *, chains: int = 2, cores: int = 2, draws: int = 1000, tune: int = 1000,
               mh_iterations: int | None = None, seed: int | None = None, loaded: bool = True, metric: str = "full",
               out=print) -> dict:
    """NUTS and the adapted MH on the model in one run (bulk ESS per wall second, and per CPU second of the
    processes that ran it), then NUTS again under a competing CPU-bound process per core. ``metric`` is NUTS's
    mass-matrix adaptation (:data:`tmd_bayes.inference.pymc_run.NUTS_METRICS`). Prints three lines; returns
    the numbers."""
    from tmd_bayes.inference.pymc_run import sample_pymc
    from tmd_bayes.physics.fast import available_cores
    from tmd_bayes.workflows.compare_samplers import run_sampler

    likelihood = Likelihood.from_model(model)
    seed = model.sampler.seed if seed is None else int(seed)
    mh_iterations = int(mh_iterations or model.sampler.iterations)
    kw = dict(chains=chains, cores=cores, seed=seed, draws=draws, tune=tune, demz_draws=0, demz_tune=0,
              mh_iterations=mh_iterations, mh_burn=model.sampler.burn)
    nkw = dict(kw, metric=metric)
    # warm-up: the PyMC graph and the kernels, not charged to the timing
    sample_pymc(model, sampler="nuts", chains=1, draws=5, tune=5, seed=seed, cores=1, likelihood=likelihood,
                progress=False)
    from tmd_bayes.inference.pymc_run import nutpie_version

    nuts_names = ("nuts", "nutpie") if nutpie_version() is not None else ("nuts",)
    runs = {name: _timed(lambda name=name: run_sampler(name, model, likelihood, **nkw)) for name in nuts_names}
    runs["mh-adapt"] = _timed(lambda: run_sampler("mh-adapt", model, likelihood, **kw))
    res = {}
    line = []
    for name, (r, cpu) in runs.items():
        e = _min_ess(r.idata)
        res[name] = dict(wall_s=r.wall_s, cpu_s=cpu, min_ess=e, ess_per_s=e / r.wall_s, max_rhat=_max_rhat(r.idata))
        line.append(f"{name} {e:,.0f} ESS in {r.wall_s:.1f} s wall = {e / r.wall_s:,.1f} ESS/s "
                    f"[{e / cpu:,.1f} per CPU second of all its processes] (R-hat {res[name]['max_rhat']:.3f}; "
                    f"{r.settings})")
    nuts = res["nuts"]
    out(f"NUTS against adapted MH, {chains} chains on {cores} processes, min bulk ESS over m_d, k_d, c_d per "
        f"second of wall time: " + "; ".join(line))
    out(f"  target NUTS ≥ {TARGET_NUTS_ESS_PER_S:g} ESS/s: "
        f"{'met' if nuts['ess_per_s'] >= TARGET_NUTS_ESS_PER_S else 'NOT met'} ({nuts['ess_per_s']:,.1f}); "
        f"NUTS / MH {nuts['ess_per_s'] / res['mh-adapt']['ess_per_s']:.1f}×"
        + (f"; nutpie {res['nutpie']['ess_per_s']:,.1f} ESS/s" if "nutpie" in res else ""))
    if loaded:
        k = available_cores()
        for name in nuts_names:
            load0 = _load1()
            with competing_load(k):
                load1 = _load1()
                r, cpu_l = _timed(lambda name=name: run_sampler(name, model, likelihood, **nkw))
            # quiet again after the loaded run: the reference is the mean of the quiet runs before and after, so
            # a change in the machine's other work during the bench does not pass for the competing load's effect
            r2, cpu_q2 = _timed(lambda name=name: run_sampler(name, model, likelihood, **nkw))
            load2 = _load1()
            q1 = res[name]
            quiet = 0.5 * (q1["wall_s"] + r2.wall_s)
            ratio = r.wall_s / quiet
            res[f"{name}_loaded"] = dict(wall_s=r.wall_s, cpu_s=cpu_l, min_ess=_min_ess(r.idata), ratio=ratio,
                                         quiet_wall_s=(q1["wall_s"], r2.wall_s), load_average=(load0, load1, load2))
            label = "NUTS" if name == "nuts" else "nutpie"
            how = (f"{k} chains + {k} competitors on {k} cores is 2× when fully parallel" if name == "nuts" else
                   "its chains in one thread of one process")
            out(f"{label} under load ({k} competing CPU-bound processes, one per core): wall {quiet:.1f} s without "
                f"(mean of {q1['wall_s']:.1f} s before and {r2.wall_s:.1f} s after), {r.wall_s:.1f} s with the "
                f"added load -> {ratio:.2f}× (target ≤ {TARGET_LOADED_RATIO:g}×: "
                f"{'met' if ratio <= TARGET_LOADED_RATIO else 'NOT met'}; {how}); CPU of its processes "
                f"{q1['cpu_s']:.1f} / {cpu_q2:.1f} s quiet, {cpu_l:.1f} s loaded; 1-min load average {load0:.2f} "
                f"before, {load1:.2f} at the start of the loaded run, {load2:.2f} after; min ESS "
                f"{res[f'{name}_loaded']['min_ess']:,.0f}")
    return {"nuts_vs_mh": res}
