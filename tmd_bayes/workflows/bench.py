"""Benchmark of the likelihood: the plain RK4 loop against the fast path, a batch of prior draws, an MH chain.

``python -m tmd_bayes.workflows.bench`` or ``tmd-bayes bench``. It prints; it never fails on time. Measured on the model
file's building and record (default: the paper's 10-story building under El Centro):

* median wall time of one log-likelihood evaluation with the reference per-step numpy RK4 loop
  (:func:`integrators.rk4_reference`) and with the fast path, and their ratio;
* the time of one ``loglike_batch`` call on 1,000 parameter sets drawn from the model's priors;
* tapering buildings (:func:`taper_sweep`: damping proportional to stiffness and not) at 100, 300 and 1,000
  floors against the compiled tridiagonal RK4 loop, with their fallbacks;
* the wall time of one Metropolis-Hastings chain (:func:`tmd_bayes.inference.mh.run_chain`, ``--iterations``);
* peak memory: Python allocations (tracemalloc) of a batch and of a chain segment, the stored chain's size,
  and the process's maximum resident set size;
* the exact gradient's CPU time against the likelihood's (model's building, 50 and 100 floors, the suite) and
  NUTS's bulk ESS per second beside adapted MH's, quiet and under a competing load
  (:mod:`tmd_bayes.workflows.gradient_bench`).
"""

from __future__ import annotations

import argparse
import resource
import statistics
import sys
import time
import tracemalloc

import numpy as np
from numba import njit

from tmd_bayes.config import load_model
from tmd_bayes.inference.likelihood import STATUS_NAMES, STATUS_OK, Likelihood
from tmd_bayes.physics.structure import MEGA, TONNE, Building
from tmd_bayes.workflows.timing import format_time
from tmd_bayes.workflows.timing import interleaved_cpu as _interleaved_cpu

__all__ = ["run_bench", "format_time", "format_bytes", "main", "add_arguments", "taper_sweep", "tapering_building"]

TARGET_RATIO = 200.0
HEIGHTS = (5, 10, 20, 50, 100, 200, 500, 1000)
BATCH_SIZES = (1, 10, 100, 1000, 10000)
TAPER_HEIGHTS = (100, 300, 1000)
TARGET_BATCH_S = 0.030
TARGET_CHAIN_S = 15.0


def format_bytes(n: float) -> str:
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.3g} {unit}"
    return f"{int(n)} B"


def _median_per_call(fn, repeats: int, number: int, cpu: list | None = None) -> float:
    """Median over ``repeats`` blocks of the mean wall time per call of ``number`` calls (s).

    The median CPU time per call of this process (all threads) is appended to ``cpu`` if given."""
    times, cpus = [], []
    for _ in range(repeats):
        c0 = time.process_time()
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        times.append((time.perf_counter() - t0) / number)
        cpus.append((time.process_time() - c0) / number)
    if cpu is not None:
        cpu.append(statistics.median(cpus))
    return statistics.median(times)


def _load() -> str:
    try:
        import os

        one, five, _ = os.getloadavg()
        return f"load average {one:.2f} on {os.cpu_count()} CPUs"
    except (OSError, AttributeError):  # pragma: no cover
        return "load average unknown"


def _max_rss_bytes() -> int:
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(r) * (1 if sys.platform == "darwin" else 1024)


def run_bench(model_path=None, *, repeats: int = 7, iterations: int = 100_000, batch: int = 1000,
              seed: int = 12345, out=print, suite: str | None = "fema-p695-farfield", heights=HEIGHTS,
              batch_sizes_=BATCH_SIZES, buildings=(10, 50), gradient_heights=(50, 100), nuts_draws: int = 1000,
              nuts_loaded: bool = True, nuts_metric: str = "full", taper_heights=TAPER_HEIGHTS) -> dict:
    """Run the benchmark and print it line by line through ``out``; returns the numbers (s, bytes).

    Parameters
    ----------
    model_path : str or None
        Model TOML (default: models/paper_10story.toml).
    repeats : int
        Timing repeats (medians are reported).
    iterations : int
        MH chain length (0 skips the chain).
    batch : int
        Parameter sets drawn from the prior for the batch timing.
    seed : int
        Seed of the prior draws and of the chain.
    suite : str or None
        Record suite timed against the model's record (:mod:`tmd_bayes.workflows.suite_bench`); None skips.
    heights : sequence of int
        Floors of the height sweep against the compiled tridiagonal RK4 loop (:func:`height_sweep`);
        empty skips it.
    batch_sizes_ : sequence of int
        Batch sizes of the per-set timing (:func:`batch_sizes`); empty skips it.
    buildings : sequence of int
        Floors of the uncertain-building line (:func:`tmd_bayes.workflows.uncertain_bench.building_bench`);
        empty skips it.
    gradient_heights : sequence of int
        Floors of the height family where the gradient's cost is timed besides the model's building
        (:func:`tmd_bayes.workflows.gradient_bench.gradient_cost`).
    nuts_draws : int
        NUTS tuning and kept draws per chain of the NUTS-against-MH lines (:func:`~tmd_bayes.workflows.
        gradient_bench.nuts_vs_mh`); 0 skips them.
    nuts_loaded : bool
        Also rerun NUTS with one competing CPU-bound process per core.
    nuts_metric : {"full", "diag"}
        NUTS's mass-matrix adaptation there (:data:`tmd_bayes.inference.pymc_run.NUTS_METRICS`).
    taper_heights : sequence of int
        Floors of the tapering buildings timed against the compiled tridiagonal RK4 loop
        (:func:`taper_sweep`); empty skips them.
    """
    from tmd_bayes.inference.priors import JointPrior

    model = load_model(model_path)
    record = model.record()
    fast = Likelihood.from_model(model)
    ref = Likelihood.from_model(model, engine="reference")
    prior = JointPrior.from_config(model.priors)
    theta = np.array(model.sampler.initial, dtype=float)
    if fast.evaluate(theta)[1] != STATUS_OK and "paper" in model.cases:
        theta = np.array(model.cases["paper"].theta)
    res: dict = {}
    nstate = 2 * (model.building.n_floors + 1)
    out(f"tmd-bayes bench: {model.path}; record {record.name} ({record.n} samples at {record.dt:g} s), "
        f"{model.building.n_floors} floors + TMD ({nstate} states), RK4 substeps {model.substeps}")
    out(f"  θ = (m_d {theta[0]:g}, k_d {theta[1]:g} MN/m, c_d {theta[2]:g} MN·s/m); repeats {repeats} "
        f"(medians); {_load()} (wall times stretch when other work shares the CPUs; CPU times shown too)")

    # ---- single evaluations ---------------------------------------------------------------------
    t0 = time.perf_counter()
    fast.evaluate(theta)  # compile / load the kernels
    fast.loglike_batch(np.tile(theta, (70, 1)))
    res["warmup_s"] = time.perf_counter() - t0
    y_ref, st_ref = ref.top_response(theta)
    y_fast, st_fast = fast.top_response(theta)
    res["agreement"] = (float(np.max(np.abs(y_fast - y_ref)) / np.max(np.abs(y_ref)))
                        if st_ref == st_fast == STATUS_OK else float("nan"))
    cpu: list = []
    t_ref = _median_per_call(lambda: ref.evaluate(theta), repeats, 1, cpu)
    n_fast = max(1, int(0.05 / max(_median_per_call(lambda: fast.evaluate(theta), 1, 20), 1e-7)))
    t_fast = _median_per_call(lambda: fast.evaluate(theta), repeats, n_fast, cpu)
    res.update(t_ref=t_ref, t_fast=t_fast, ratio=t_ref / t_fast, cpu_ref=cpu[0], cpu_fast=cpu[1])
    path = fast.path
    out(f"single evaluation: reference loop {format_time(t_ref)}, fast path "
        + (f"({path}) " if path not in ("", "modal") else "") + f"{format_time(t_fast)} "
        f"-> {t_ref / t_fast:,.0f}× faster (target ≥ {TARGET_RATIO:.0f}×); CPU {format_time(cpu[0])} vs "
        f"{format_time(cpu[1])} -> {cpu[0] / cpu[1]:,.0f}×; kernels loaded in {format_time(res['warmup_s'])}")
    out(f"  same answer: max |y_fast - y_ref| / max |y_ref| = {res['agreement']:.2e}")

    # ---- response-quantity objective: modal output rows vs the dense map, side by side ---------------
    res.update(_quantity_bench(model, record, theta, repeats, out))

    # ---- batch ------------------------------------------------------------------------------------
    rng = np.random.default_rng(seed)
    thetas = prior.sample(rng, batch)
    stats0 = (fast.fast_stats.evaluations, fast.fast_stats.fallbacks)
    ll, st = fast.loglike_batch(thetas)
    nfb = fast.fast_stats.fallbacks - stats0[1]
    cpu = []
    t_batch = _median_per_call(lambda: fast.loglike_batch(thetas), repeats, 1, cpu)
    res.update(t_batch=t_batch, batch=batch, batch_fallbacks=nfb, cpu_batch=cpu[0])
    counts = ", ".join(f"{STATUS_NAMES[k]} {int(np.sum(st == k))}" for k in sorted(STATUS_NAMES) if np.any(st == k))
    out(f"batch of {batch:,} prior draws: {format_time(t_batch)} ({format_time(t_batch / batch)} per set; "
        f"target ≤ {format_time(TARGET_BATCH_S)} for 1,000; CPU {format_time(cpu[0])} over "
        f"{fast.fast_model.threads} threads); {counts}; fallbacks {nfb} of {batch:,}")
    ll1 = np.array([fast.evaluate(t)[0] for t in thetas[:100]])
    okm = np.isfinite(ll1)
    res["batch_vs_single"] = float(np.max(np.abs(ll[:100][okm] - ll1[okm]) / np.abs(ll1[okm]))) if okm.any() else 0.0
    out(f"  batch vs one at a time (first 100): max relative difference {res['batch_vs_single']:.1e}")

    if batch_sizes_:
        res.update(batch_sizes(fast, prior, theta, batch_sizes_, seed=seed, out=out))
    if heights:
        res.update(height_sweep(record, heights, seed=seed, out=out))
    if buildings:
        from tmd_bayes.workflows.uncertain_bench import building_bench

        res.update(building_bench(record, buildings, timer=_interleaved_cpu, fmt=format_time, seed=seed, out=out))
    if taper_heights:
        res.update(taper_sweep(record, taper_heights, seed=seed, out=out))

    # ---- MH chain ---------------------------------------------------------------------------------
    try:
        from tmd_bayes.inference.mh import MHSettings, run_chain
    except ImportError:
        out("MH chain: not available yet")
        run_chain = None
    if run_chain is not None and iterations > 0:
        settings = MHSettings(iterations=int(iterations), burn=0.1, step=tuple(model.sampler.step))
        initial = np.array(model.sampler.initial, dtype=float)
        c0 = time.process_time()
        t0 = time.perf_counter()
        chain = run_chain(fast.evaluate, prior, initial, settings, np.random.default_rng(seed))
        t_chain = time.perf_counter() - t0
        c_chain = time.process_time() - c0
        stored = sum(np.asarray(getattr(chain, a)).nbytes
                     for a in ("draws", "accepted", "log_likelihood", "log_prior", "status"))
        res.update(t_chain=t_chain, cpu_chain=c_chain, chain_stored_bytes=stored, acceptance=chain.acceptance_rate,
                   chain_counts=chain.counts)
        out(f"MH chain, {iterations:,} iterations: {format_time(t_chain)} wall, CPU {format_time(c_chain)} "
            f"({format_time(t_chain / iterations)} per iteration; target ≤ {TARGET_CHAIN_S:g} s for 100,000); "
            f"acceptance {chain.acceptance_rate:.3f}; statuses {chain.counts}")
        out(f"  stored: {chain.n_kept:,} draws + per-draw stats = {format_bytes(stored)} "
            f"({stored / max(chain.n_kept, 1):.0f} B per draw; no trajectories)")
        # memory of a chain segment under tracemalloc (slower: not timed)
        seg = MHSettings(iterations=min(10_000, int(iterations)), burn=0.1, step=tuple(model.sampler.step))
        tracemalloc.start()
        run_chain(fast.evaluate, prior, initial, seg, np.random.default_rng(seed))
        _, peak_chain = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        res["peak_chain_bytes"] = peak_chain
    elif run_chain is not None:
        out("MH chain: skipped (--iterations 0)")

    # ---- memory -----------------------------------------------------------------------------------
    tracemalloc.start()
    fast.loglike_batch(thetas)
    _, peak_batch = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    res.update(peak_batch_bytes=peak_batch, max_rss_bytes=_max_rss_bytes())
    parts = [f"batch of {batch:,} {format_bytes(peak_batch)}"]
    if "peak_chain_bytes" in res:
        parts.append(f"{min(10_000, int(iterations)):,}-iteration chain {format_bytes(res['peak_chain_bytes'])}")
    out(f"peak memory: Python allocations (tracemalloc) {'; '.join(parts)}; process max RSS "
        f"{format_bytes(res['max_rss_bytes'])}")
    fs = fast.fast_stats
    out(f"fast path of the model's likelihood ({model.building.n_floors} floors; the sweeps above count their own): "
        + evaluation_counts(fs) + f", {fs.fallbacks} fallbacks to the tridiagonal loop"
        + (f" ({', '.join(f'{k}: {v}' for k, v in fs.reasons.items())})" if fs.reasons else ""))
    if suite:
        from tmd_bayes.workflows.suite_bench import suite_bench

        res.update(suite_bench(model, fast, theta, suite, repeats=repeats, out=out))

    # ---- the exact gradient: its cost, and NUTS with it ---------------------------------------------
    from tmd_bayes.workflows.gradient_bench import gradient_cost, nuts_vs_mh

    res.update(gradient_cost(model, theta, heights=gradient_heights, suite=suite, out=out))
    if nuts_draws > 0:
        res.update(nuts_vs_mh(model, draws=nuts_draws, tune=nuts_draws, seed=seed, loaded=nuts_loaded,
                              metric=nuts_metric, out=out))
    else:
        out("NUTS against MH: skipped (--nuts-draws 0)")
    return res



# ---- the headline peer: the compiled tridiagonal RK4 loop, written plainly ------------------------------
# A shear building's M, C, K are tridiagonal (each damper a border on its floor), so one RK4 step costs
# O(n + K): this is the strongest simple compiled competitor of the fast path (the same RK4, no modal trick).
# One implementation for any number of dampers (:func:`rk4_peer`); :func:`tridiagonal_rk4_peer` is its
# one-damper call, and :func:`fused_rk4_peer` the same arithmetic with the stages fused (the several-dampers
# bench times both and measures against the faster).


@njit(cache=True)
def _peer_accel(x, v, m, k, c, f, md, kk, cc, ug, out):
    """Accelerations of floors 0..n-1 and dampers n..n+K-1 (damper a on floor f[a]) for displacements x,
    velocities v."""
    n = m.size
    below_force = 0.0  # force in the story below floor i (story i), positive in tension
    for i in range(n):
        xb = x[i - 1] if i > 0 else 0.0
        vb = v[i - 1] if i > 0 else 0.0
        story = k[i] * (x[i] - xb) + c[i] * (v[i] - vb)
        if i > 0:
            out[i - 1] = (story - below_force) / m[i - 1] - ug
        below_force = story
    out[n - 1] = -below_force / m[n - 1] - ug
    for a in range(md.size):
        fd = kk[a] * (x[n + a] - x[f[a]]) + cc[a] * (v[n + a] - v[f[a]])
        out[f[a]] += fd / m[f[a]]
        out[n + a] = -fd / md[a] - ug


@njit(cache=True)
def rk4_peer(m, k, c, f, md, kk, cc, dt, u):
    """The paper's RK4 (input linearly interpolated) on building + K dampers (f, md, kk, cc arrays (K,), SI,
    f 0-based floors), O(n + K) per step; returns sum_t x_top[t]^2 (m^2)."""
    d = m.size + md.size
    top = m.size - 1
    x = np.zeros(d)
    v = np.zeros(d)
    a1, a2, a3, a4 = np.empty(d), np.empty(d), np.empty(d), np.empty(d)
    xs, vs = np.empty(d), np.empty(d)
    v2, v3, v4 = np.empty(d), np.empty(d), np.empty(d)
    ss = 0.0
    for t in range(u.size - 1):
        ua, ub = u[t], u[t + 1]
        um = 0.5 * (ua + ub)
        _peer_accel(x, v, m, k, c, f, md, kk, cc, ua, a1)
        for i in range(d):
            xs[i] = x[i] + 0.5 * dt * v[i]
            vs[i] = v[i] + 0.5 * dt * a1[i]
            v2[i] = vs[i]
        _peer_accel(xs, vs, m, k, c, f, md, kk, cc, um, a2)
        for i in range(d):
            xs[i] = x[i] + 0.5 * dt * v2[i]
            vs[i] = v[i] + 0.5 * dt * a2[i]
            v3[i] = vs[i]
        _peer_accel(xs, vs, m, k, c, f, md, kk, cc, um, a3)
        for i in range(d):
            xs[i] = x[i] + dt * v3[i]
            vs[i] = v[i] + dt * a3[i]
            v4[i] = vs[i]
        _peer_accel(xs, vs, m, k, c, f, md, kk, cc, ub, a4)
        for i in range(d):
            x[i] += dt / 6.0 * (v[i] + 2.0 * v2[i] + 2.0 * v3[i] + v4[i])
            v[i] += dt / 6.0 * (a1[i] + 2.0 * a2[i] + 2.0 * a3[i] + a4[i])
        ss += x[top] * x[top]
    return ss


@njit(cache=True)
def tridiagonal_rk4_peer(m, k, c, f, md, kk, cc, dt, u):
    """:func:`rk4_peer` with one damper (floor f 0-based; md, kk, cc floats, SI)."""
    return rk4_peer(m, k, c, np.array([f], dtype=np.int64), np.array([md]), np.array([kk]), np.array([cc]), dt, u)


@njit(cache=True, fastmath={"contract"})
def _fused_stage(x, v, xs, vs, m_inv, k, c, f, md_inv, kk, cc, ug, hs, wgt, sx, sv, last, fdx, fext):
    """One RK4 stage at the stage state (xs, vs): its derivative (vs, acceleration) is added with weight
    ``wgt`` into (sx, sv), and unless ``last`` the next stage state x + hs vs, v + hs acc is formed in place
    (reciprocal masses; the dampers' forces on their floors gathered first into ``fext`` (n,), zero elsewhere;
    ``fdx`` (K,) scratch)."""
    n = m_inv.size
    K = md_inv.size
    s_prev = k[0] * xs[0] + c[0] * vs[0]
    # the dampers' link forces first (they need the stage state of their floors before it is overwritten)
    for a in range(K):
        fdx[a] = kk[a] * (xs[n + a] - xs[f[a]]) + cc[a] * (vs[n + a] - vs[f[a]])
        fext[f[a]] = 0.0
    for a in range(K):
        fext[f[a]] += fdx[a]
    for i in range(n - 1):
        s_next = k[i + 1] * (xs[i + 1] - xs[i]) + c[i + 1] * (vs[i + 1] - vs[i])
        acc = (s_next - s_prev + fext[i]) * m_inv[i] - ug
        vi = vs[i]
        sx[i] += wgt * vi
        sv[i] += wgt * acc
        if not last:
            xs[i] = x[i] + hs * vi
            vs[i] = v[i] + hs * acc
        s_prev = s_next
    acc_top = (fext[n - 1] - s_prev) * m_inv[n - 1] - ug
    vi = vs[n - 1]
    sx[n - 1] += wgt * vi
    sv[n - 1] += wgt * acc_top
    if not last:
        xs[n - 1] = x[n - 1] + hs * vi
        vs[n - 1] = v[n - 1] + hs * acc_top
    for a in range(K):
        q = n + a
        acc = -fdx[a] * md_inv[a] - ug
        vi = vs[q]
        sx[q] += wgt * vi
        sv[q] += wgt * acc
        if not last:
            xs[q] = x[q] + hs * vi
            vs[q] = v[q] + hs * acc


@njit(cache=True, fastmath={"contract"})
def fused_rk4_peer(m, k, c, f, md, kk, cc, dt, u):
    """:func:`rk4_peer` with its four stages fused into the story loop (no stage arrays beyond the stage
    state and the weighted sums, reciprocal masses, fused multiply-adds): the same RK4 to rounding, the
    strongest plain compiled loop here. Returns sum_t x_top[t]^2 (m^2)."""
    n = m.size
    d = n + md.size
    m_inv = 1.0 / m
    md_inv = 1.0 / md
    x = np.zeros(d)
    v = np.zeros(d)
    xs = np.empty(d)
    vs = np.empty(d)
    sx = np.empty(d)
    sv = np.empty(d)
    fdx = np.empty(md.size)
    fext = np.zeros(n)
    ss = 0.0
    h6 = dt / 6.0
    for t in range(u.size - 1):
        ua, ub = u[t], u[t + 1]
        um = 0.5 * (ua + ub)
        for i in range(d):
            xs[i] = x[i]
            vs[i] = v[i]
            sx[i] = 0.0
            sv[i] = 0.0
        _fused_stage(x, v, xs, vs, m_inv, k, c, f, md_inv, kk, cc, ua, 0.5 * dt, 1.0, sx, sv, False, fdx, fext)
        _fused_stage(x, v, xs, vs, m_inv, k, c, f, md_inv, kk, cc, um, 0.5 * dt, 2.0, sx, sv, False, fdx, fext)
        _fused_stage(x, v, xs, vs, m_inv, k, c, f, md_inv, kk, cc, um, dt, 2.0, sx, sv, False, fdx, fext)
        _fused_stage(x, v, xs, vs, m_inv, k, c, f, md_inv, kk, cc, ub, dt, 1.0, sx, sv, True, fdx, fext)
        for i in range(d):
            x[i] += h6 * sx[i]
            v[i] += h6 * sv[i]
        ss += x[n - 1] * x[n - 1]
    return ss


TARGET_PEER_LOW = 5.0      # fast path / peer at <= 50 floors
TARGET_PEER_ALL = 1.0      # at every height up to 1,000
TARGET_EXPONENT = 1.3      # cost ~ n^p from 10 to 1,000 floors
TARGET_10_FLOORS_S = 25e-6


def _cpu_per_call(fn, min_seconds: float = 0.2, repeats: int = 3) -> float:
    """Median CPU seconds per call of ``fn`` over ``repeats`` blocks of about ``min_seconds`` each."""
    c0 = time.process_time()
    fn()
    one = max(time.process_time() - c0, 1e-6)
    number = max(1, int(min_seconds / one))
    cpus = []
    for _ in range(repeats):
        c0 = time.process_time()
        for _ in range(number):
            fn()
        cpus.append((time.process_time() - c0) / number)
    return statistics.median(cpus)


def height_sweep(record, heights=HEIGHTS, *, sets: int = 20, seed: int = 12345, out=print) -> dict:
    """The fast path against the compiled tridiagonal RK4 loop (:func:`tridiagonal_rk4_peer`) on the height
    family (uniform floors of 360 t, T1 = 0.1 N s, 6.2 MN·s/m per story; Den Hartog damper of 3 % of the
    mass on the top floor), one thread: CPU per evaluation of each, their ratio, fallbacks over ``sets``
    parameter sets within ±50 % of Den Hartog's, and the fitted exponent of cost against floors."""
    from threadpoolctl import threadpool_limits

    from tmd_bayes.design.baselines import classical_tmd
    from tmd_bayes.physics.fast import FastModel
    from tmd_bayes.physics.structure import MEGA, TONNE, Building

    rng = np.random.default_rng(seed)
    u = np.ascontiguousarray(record.acc, dtype=float)
    rows = []
    out(f"height sweep (one thread; CPU per evaluation; {record.name}, {record.n} samples at {record.dt:g} s, "
        f"RK4 at the record step; height family T1 = 0.1 N s, Den Hartog damper 3 % on the top floor):")
    out(f"  {'floors':>6} {'fast path':>11} {'tridiag RK4':>12} {'ratio':>7} {'fallbacks':>10} {'setup':>8}")
    with threadpool_limits(1):
        for n in heights:
            b = Building.with_period(n, 360 * TONNE, 0.1 * n, 6.2 * MEGA)
            t0 = time.perf_counter()
            fm = FastModel(b, record, threads=1)
            setup = time.perf_counter() - t0
            dh = classical_tmd(b, 0.03 * b.total_mass, "den_hartog")
            th = np.array([dh.mass, dh.stiffness, dh.damping])
            m, k, c = (np.ascontiguousarray(a) for a in (b.masses, b.stiffnesses, b.dampings))
            f = n - 1
            _, st, ss_fast, fail = fm.run(th, want_y=False)
            ss_peer = tridiagonal_rk4_peer(m, k, c, f, th[0], th[1], th[2], record.dt, u)
            agree = abs(ss_fast - ss_peer) / ss_peer
            t_fast = _cpu_per_call(lambda: fm.run(th, want_y=False))
            t_peer = _cpu_per_call(lambda: tridiagonal_rk4_peer(m, k, c, f, th[0], th[1], th[2], record.dt, u))
            _, _, _, fails = fm.run_batch(th * rng.uniform(0.5, 1.5, size=(sets, 3)))
            nfb = int(np.count_nonzero(fails)) + int(fail != 0)
            rows.append((n, t_fast, t_peer, nfb, agree))
            out(f"  {n:>6} {format_time(t_fast):>11} {format_time(t_peer):>12} {t_peer / t_fast:>6.1f}× "
                f"{nfb:>4} of {sets + 1:<3} {format_time(setup):>8}   (sum y² agrees to {agree:.0e})")
    ns = np.array([r[0] for r in rows], dtype=float)
    tf = np.array([r[1] for r in rows])
    tp = np.array([r[2] for r in rows])
    sel = (ns >= 10) & (ns <= 1000)
    res = {"heights": rows}
    if np.count_nonzero(sel) >= 2:
        pf = float(np.polyfit(np.log(ns[sel]), np.log(tf[sel]), 1)[0])
        pp = float(np.polyfit(np.log(ns[sel]), np.log(tp[sel]), 1)[0])
        res.update(exponent_fast=pf, exponent_peer=pp)
        out(f"  cost ~ n^p from {int(ns[sel].min())} to {int(ns[sel].max())} floors: fast path p = {pf:.2f}, "
            f"tridiagonal RK4 p = {pp:.2f}")
    ratio = tp / tf
    low = ns <= 50
    out("targets:")
    if low.any():
        i = int(np.argmin(np.where(low, ratio, np.inf)))
        ok = bool(np.all(ratio[low] >= TARGET_PEER_LOW))
        out(f"  fast path ≥ {TARGET_PEER_LOW:g}× the tridiagonal RK4 at ≤ 50 floors: "
            f"{'met' if ok else 'NOT met'} (lowest {ratio[i]:.1f}× at {int(ns[i])} floors)")
    i = int(np.argmin(ratio))
    ok = bool(np.all(ratio >= TARGET_PEER_ALL))
    out(f"  fast path ≥ {TARGET_PEER_ALL:g}× the tridiagonal RK4 at every height: {'met' if ok else 'NOT met'} "
        f"(lowest {ratio[i]:.1f}× at {int(ns[i])} floors)")
    if "exponent_fast" in res:
        out(f"  cost grows no faster than n^{TARGET_EXPONENT:g} from 10 to 1,000 floors (fitted over "
            f"{int(ns[sel].min())}..{int(ns[sel].max())}): "
            f"{'met' if res['exponent_fast'] <= TARGET_EXPONENT else 'NOT met'} (p = {res['exponent_fast']:.2f})")
    if 10 in ns:
        t10 = float(tf[ns == 10][0])
        out(f"  10 floors ≤ {format_time(TARGET_10_FLOORS_S)} CPU per evaluation: "
            f"{'met' if t10 <= TARGET_10_FLOORS_S else 'NOT met'} ({format_time(t10)})")
    out(f"  fallbacks in the sweep: {sum(r[3] for r in rows)}")
    return res


def evaluation_counts(fs) -> str:
    """The evaluations of a :class:`~tmd_bayes.physics.fast.FastStats` by the path that served them: "N modal
    evaluations in this run", or with the hybrid path "N evaluations in this run (M modal, H hybrid)" (the
    fallbacks are counted apart)."""
    if not fs.hybrid:
        return f"{fs.evaluations:,} modal evaluations in this run"
    return (f"{fs.evaluations:,} evaluations in this run ({fs.evaluations - fs.fallbacks - fs.hybrid:,} modal, "
            f"{fs.hybrid:,} hybrid)")


def tapering_building(n: int, proportional: bool = False, *, mass_top: float = 0.6, stiffness_top: float = 0.5,
                      damping_top: float = 0.7) -> Building:
    """The tapering building the bench times (its ``--taper-heights`` lines): the height family's floors at the
    base (360 t, 6.2 MN·s/m, story stiffness for T1 = 0.1 n s), masses, stiffnesses and dampings linear in height
    down to ``mass_top``, ``stiffness_top`` and ``damping_top`` times the base values at the top floor.
    ``proportional``: the dampings are the base c/k times the stiffnesses instead (damping proportional to
    stiffness)."""
    base = Building.with_period(n, 360 * TONNE, 0.1 * n, 6.2 * MEGA)
    s = np.linspace(0.0, 1.0, n) if n > 1 else np.zeros(1)
    m = base.masses * (1.0 - (1.0 - mass_top) * s)
    k = base.stiffnesses * (1.0 - (1.0 - stiffness_top) * s)
    if proportional:
        c = (base.dampings[0] / base.stiffnesses[0]) * k
    else:
        c = base.dampings * (1.0 - (1.0 - damping_top) * s)
    return Building(m, k, c)


def _cpu_and_wall(fn, min_seconds: float = 0.2, repeats: int = 3) -> tuple[float, float]:
    """Median (CPU, wall) seconds per call of ``fn`` over ``repeats`` blocks of about ``min_seconds``."""
    c0 = time.process_time()
    fn()
    number = max(1, int(min_seconds / max(time.process_time() - c0, 1e-6)))
    cpu: list = []
    wall = _median_per_call(fn, repeats, number, cpu)
    return cpu[0], wall


def taper_sweep(record, heights=TAPER_HEIGHTS, *, sets: int = 10, seed: int = 12345, out=print) -> dict:
    """Tapering buildings (:func:`tapering_building`) against the compiled tridiagonal RK4 loop
    (:func:`tmd_bayes.physics._kernels.tridiag_rk4`, the fast path's own fallback), one thread: damping
    proportional to stiffness and the issue's non-proportional taper, at each height: CPU and wall time per
    evaluation of each, their ratio, the fallbacks over ``sets`` dampers within ±50 % of Den Hartog's (3 %
    of the mass, top floor) plus the timed one, the fallbacks' dense eigen-solves, and the setup time. The path
    is "modal", "hybrid" (:mod:`tmd_bayes.physics.hybrid`: buildings whose high modes are nearly defective;
    not a fallback), "modal/hybrid" or "fallback" (the loop)."""
    from threadpoolctl import threadpool_limits

    from tmd_bayes.design.baselines import classical_tmd
    from tmd_bayes.inference import gradient as G
    from tmd_bayes.inference.likelihood import Likelihood
    from tmd_bayes.physics import _kernels as kern
    from tmd_bayes.physics.fast import FastModel

    rng = np.random.default_rng(seed)
    u = np.ascontiguousarray(record.acc, dtype=float)
    y = np.empty(u.size)
    out(f"tapering buildings (one thread; per evaluation; {record.name}, {record.n} samples; mass to 0.6×, "
        f"stiffness to 0.5× at the top, damping to 0.7× or proportional to stiffness; Den Hartog damper 3 % on "
        f"the top floor) against the compiled tridiagonal RK4 (_kernels.tridiag_rk4):")
    out(f"  {'damping':<16} {'floors':>6} {'path':<9} {'fast CPU':>9} {'wall':>9} {'tridiag CPU':>11} {'wall':>9} "
        f"{'ratio':>7} {'fallbacks':>10} {'dense eig':>9} {'setup':>8} {'gradient':>9} {'/ eval':>6} {'adjoint':<8}")
    rows = []
    with threadpool_limits(1):
        for prop in (True, False):
            for n in heights:
                b = tapering_building(n, proportional=prop)
                t0 = time.perf_counter()
                fm = FastModel(b, record, threads=1)
                setup = time.perf_counter() - t0
                dh = classical_tmd(b, 0.03 * b.total_mass, "den_hartog")
                th = np.array([dh.mass, dh.stiffness, dh.damping])
                m, k, c = (np.ascontiguousarray(a) for a in (b.masses, b.stiffnesses, b.dampings))
                f = n - 1
                _, _, ss_fast, _ = fm.run(th, want_y=False)
                ss_peer = kern.tridiag_rk4(m, k, c, f, th[0], th[1], th[2], record.dt, 1, u, y, False)
                agree = abs(ss_fast - ss_peer) / ss_peer
                cf, wf = _cpu_and_wall(lambda: fm.run(th, want_y=False))
                cp, wp = _cpu_and_wall(lambda: kern.tridiag_rk4(m, k, c, f, th[0], th[1], th[2], record.dt, 1, u, y,
                                                                False))
                ev0, fb0, hy0 = fm.stats.evaluations, fm.stats.fallbacks, fm.stats.hybrid
                fm.run(th, want_y=False)
                fm.run_batch(th * rng.uniform(0.5, 1.5, size=(sets, 3)))
                nfb = fm.stats.fallbacks - fb0
                nev = fm.stats.evaluations - ev0
                nhy = fm.stats.hybrid - hy0
                path = fm.path if fm.path != "loop" else "fallback"
                name = "∝ stiffness" if prop else "to 0.7× (non-p.)"
                # the exact gradient (NUTS) on this building: the modal adjoint, or where the building has no
                # usable modes the tridiagonal one (O(n) per step); CPU per call against the evaluation's
                like = Likelihood(b, record, 0.2)
                object.__setattr__(like, "_fast", fm)
                thp = th / like._scale
                routes0 = dict(G.FALLBACK_ROUTES)
                cg = _cpu_per_call(lambda: G.loglike_and_grad(like, thp), repeats=3)
                route = "tridiag." if G.FALLBACK_ROUTES["tridiagonal"] > routes0["tridiagonal"] else (
                    "hybrid" if G.FALLBACK_ROUTES["hybrid"] > routes0["hybrid"] else "modal")
                rows.append(dict(proportional=prop, n=n, cpu_fast=cf, wall_fast=wf, cpu_peer=cp, wall_peer=wp,
                                 fallbacks=nfb, evaluations=nev, dense=fm.stats.dense_eigensolves, agree=agree,
                                 setup=setup, reason=fm.bare.reason, cpu_grad=cg, grad_route=route, path=path,
                                 hybrid=nhy, hybrid_modes=(fm.hybrid_modes.lam.size, fm.hybrid_modes.J)
                                 if fm.hybrid_modes is not None else None))
                out(f"  {name:<16} {n:>6} {path:<9} {format_time(cf):>9} {format_time(wf):>9} {format_time(cp):>11} "
                    f"{format_time(wp):>9} {cp / cf:>6.2f}× {nfb:>4} of {nev:<3} {fm.stats.dense_eigensolves:>9} "
                    f"{format_time(setup):>8} {format_time(cg):>9} {cg / cf:>5.1f}× {route:<8}"
                    f"   (sum y² agrees to {agree:.0e})")
    for r in rows:
        if r["reason"]:
            out(f"  {r['n']} floors, damping {'∝ stiffness' if r['proportional'] else 'to 0.7×'}: {r['reason']}")
        if r["hybrid_modes"] is not None and r["hybrid"]:
            nl, J = r["hybrid_modes"]
            out(f"  {r['n']} floors: hybrid path (tmd_bayes.physics.hybrid): the {nl} low modes of {r['n']} modal, the "
                f"high ones a {J}-sample kernel from a {J}-step run of the loop; it served {r['hybrid']} of the "
                f"{r['evaluations']} evaluations")
    ratio = np.array([r["cpu_peer"] / r["cpu_fast"] for r in rows])
    ok = bool(np.all(ratio >= 1.0)) and all(r["fallbacks"] == 0 for r in rows)
    i = int(np.argmin(ratio))
    out(f"  target: tapering buildings ≥ 1× the tridiagonal RK4 at every height, no fallback: "
        f"{'met' if ok else 'NOT met'} (lowest {ratio[i]:.2f}× at {rows[i]['n']} floors, "
        f"{'proportional' if rows[i]['proportional'] else 'non-proportional'}; fallbacks "
        f"{sum(r['fallbacks'] for r in rows)}, dense eigen-solves {sum(r['dense'] for r in rows)})")
    return {"taper": rows}


def batch_sizes(fast, prior, theta, sizes=BATCH_SIZES, *, seed: int = 12345, out=print) -> dict:
    """Per-set CPU time of ``loglike_batch`` at each batch size B against ``evaluate`` called once per set on
    the same B parameter sets (drawn from the prior), the two timed in interleaved blocks; CPU of all
    threads."""
    rng = np.random.default_rng(seed)
    thetas = prior.sample(rng, max(sizes))
    out("batch sizes (CPU per parameter set, all threads; against evaluate() once per set on the same sets, "
        "interleaved):")
    rows = []
    _interleaved_cpu([lambda: fast.loglike_batch(thetas[:1]), lambda: fast.evaluate(thetas[0])], repeats=2)  # warm-up
    for B in sizes:
        th = thetas[:B]
        t_batch, t_loop = _interleaved_cpu([lambda: fast.loglike_batch(th),
                                            lambda: [fast.evaluate(x) for x in th]])
        t_batch /= B
        t_loop /= B
        rows.append((B, t_batch, t_loop))
        out(f"  B = {B:>6,}: {format_time(t_batch):>9} per set vs {format_time(t_loop):>9} one call each "
            f"({t_batch / t_loop:.2f}× the single call)")
    worst = max(rows, key=lambda r: r[1] / r[2])
    ok = all(r[1] <= r[2] for r in rows)
    out(f"  target: batch per-set time never above the single call: {'met' if ok else 'NOT met'} "
        f"(highest {worst[1] / worst[2]:.2f}× at B = {worst[0]:,})")
    return {"batch_sizes": rows}

def _quantity_bench(model, record, theta, repeats, out) -> dict:
    """One line: CPU per evaluation of a drift + acceleration objective (the comfort model's: drift ratio
    σ 0.005 with 3.5 m stories, floor acceleration σ 3 m/s², stroke ≤ 0.25 m) on the modal output path
    (``engine="fast"``) and on the compiled dense RK4 map (``engine="dense"``), measured in the same run."""
    from tmd_bayes.inference.objective import Objective, Term

    obj = Objective((Term("drift", 0.005, True), Term("acceleration", 3.0)), stroke_limit=0.25,
                    story_heights=(3.5,) * model.building.n_floors)
    kw = dict(objective=obj)
    args = (model.building, record, model.sigma, model.tmd_floor, model.substeps)
    modal = Likelihood(*args, "fast", **kw)
    dense = Likelihood(*args, "dense", **kw)
    th_si = np.asarray(theta, dtype=float) * modal._scale
    ss_m, _, st_m = modal._general(th_si)
    ss_d, _, st_d = dense._general(th_si)
    agree = abs(ss_m - ss_d) / abs(ss_d) if st_m == st_d and ss_d else float("nan")
    cpu: list = []
    number = max(1, int(0.05 / max(_median_per_call(lambda: dense.evaluate(theta), 1, 5), 1e-7)))
    t_d = _median_per_call(lambda: dense.evaluate(theta), repeats, number, cpu)
    t_m = _median_per_call(lambda: modal.evaluate(theta), repeats, number, cpu)
    rows = modal._rows.n_rows
    fo = modal.fast_outputs.stats
    what = ("modal output rows" if modal.fast_outputs.path == "modal" else
            "tridiagonal RK4 loop with the rows (no usable bare modes)")
    out(f"response quantities (drift ratio + floor acceleration, {rows} rows, stroke ≤ 0.25 m): {what} "
        f"{format_time(cpu[1])} CPU vs dense RK4 map {format_time(cpu[0])} CPU per evaluation -> "
        f"{cpu[0] / cpu[1]:.1f}× (wall {format_time(t_m)} vs {format_time(t_d)}); status {st_m} = {st_d}, "
        f"sum y² agrees to {agree:.0e}; fallbacks {fo.fallbacks} of {fo.evaluations:,}")
    return dict(cpu_quantity_modal=cpu[1], cpu_quantity_dense=cpu[0], quantity_agreement=agree)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", nargs="?", default=None, metavar="MODEL.toml",
                   help="model file (default: models/paper_10story.toml)")
    p.add_argument("--repeats", type=int, default=7, help="timing repeats; medians are printed (default 7)")
    p.add_argument("--iterations", type=int, default=100_000,
                   help="MH chain iterations (default 100000; 0 skips the chain)")
    p.add_argument("--batch", type=int, default=1000, help="prior draws in the batch timing (default 1000)")
    p.add_argument("--seed", type=int, default=12345, help="seed of the prior draws and the chain")
    p.add_argument("--heights", default=",".join(map(str, HEIGHTS)),
                   help="floors of the height sweep against the compiled tridiagonal RK4 loop, comma-separated "
                        "(default 5,10,20,50,100,200,500,1000; 'none' skips)")
    p.add_argument("--taper-heights", default=",".join(map(str, TAPER_HEIGHTS)),
                   help="floors of the tapering buildings (proportional and non-proportional damping) timed "
                        "against the compiled tridiagonal RK4 loop, comma-separated (default 100,300,1000; "
                        "'none' skips)")
    p.add_argument("--batch-sizes", default=",".join(map(str, BATCH_SIZES)),
                   help="batch sizes of the per-set timing, comma-separated (default 1,10,100,1000,10000; "
                        "'none' skips)")
    p.add_argument("--buildings", default="10,50",
                   help="floors of the uncertain-building line: per (θ, building draw) cost against one "
                        "single-building evaluation, comma-separated (default 10,50; 'none' skips)")
    p.add_argument("--gradient-heights", default="50,100",
                   help="floors of the height family where the gradient's cost is timed besides the model's "
                        "building, comma-separated (default 50,100; 'none': the model's building only)")
    p.add_argument("--nuts-draws", type=int, default=1000,
                   help="NUTS tuning and kept draws per chain of the NUTS-against-adapted-MH lines (default 1000; "
                        "0 skips them)")
    p.add_argument("--nuts-metric", choices=("diag", "full"), default="full",
                   help="NUTS mass-matrix adaptation in those lines: diagonal (PyMC's default) or dense "
                        "(default full)")
    p.add_argument("--no-load", action="store_true",
                   help="skip rerunning NUTS with a competing CPU-bound process on each core")
    p.add_argument("--dampers", default="none",
                   help="numbers of dampers K of the several-dampers lines (tmd_bayes.workflows.bench_multi), "
                        "comma-separated, e.g. 2,3,5 (default none: skipped)")
    p.add_argument("--dampers-heights", default="10,20,50,100",
                   help="floors of the several-dampers lines, comma-separated (default 10,20,50,100)")
    p.add_argument("--suite", default="fema-p695-farfield",
                   help="record suite timed against the model's record, 1 and 2 threads (default "
                        "fema-p695-farfield; 'none' skips)")


def check_arguments(args) -> None:
    from tmd_bayes.errors import UsageError

    if args.repeats < 1:
        raise UsageError(f"--repeats {args.repeats}: must be >= 1")
    if args.iterations < 0:
        raise UsageError(f"--iterations {args.iterations}: must be >= 0")
    if args.batch < 1:
        raise UsageError(f"--batch {args.batch}: must be >= 1")
    if args.nuts_draws < 0:
        raise UsageError(f"--nuts-draws {args.nuts_draws}: must be >= 0")
    for opt in ("heights", "batch_sizes", "buildings", "gradient_heights", "taper_heights", "dampers",
                "dampers_heights"):
        setattr(args, opt + "_list", parse_int_list(getattr(args, opt), "--" + opt.replace("_", "-"),
                                                    hi=16 if opt == "dampers" else 100_000))


def parse_int_list(text: str, option: str, *, hi: int) -> tuple:
    """'5,10,20' -> (5, 10, 20); 'none' -> (); anything else is a one-line UsageError naming the option."""
    from tmd_bayes.errors import UsageError

    if text.strip().lower() == "none":
        return ()
    try:
        vals = tuple(int(x) for x in text.split(","))
    except ValueError:
        raise UsageError(f"{option} {text!r}: need comma-separated integers or 'none'") from None
    bad = [v for v in vals if not 1 <= v <= hi]
    if bad:
        raise UsageError(f"{option} {text!r}: {bad[0]} is not in 1..{hi:,}")
    return vals


def main(argv=None) -> int:
    from tmd_bayes.errors import USER_ERRORS

    p = argparse.ArgumentParser(prog="python -m tmd_bayes.workflows.bench", description=__doc__.splitlines()[0])
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        check_arguments(args)
        run_bench(args.model, repeats=args.repeats, iterations=args.iterations, batch=args.batch, seed=args.seed,
                  suite=None if args.suite == "none" else args.suite, heights=args.heights_list,
                  batch_sizes_=args.batch_sizes_list, buildings=args.buildings_list,
                  gradient_heights=args.gradient_heights_list, taper_heights=args.taper_heights_list,
                  nuts_draws=args.nuts_draws, nuts_loaded=not args.no_load, nuts_metric=args.nuts_metric)
        if args.dampers_list:
            print("(--dampers: the several-dampers lines are printed by tmd-bayes bench)")
    except USER_ERRORS as e:
        print(f"{p.prog}: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
