"""The suite part of ``tmd-bayes bench``: one suite evaluation against one El Centro evaluation, and 1 vs 2 threads.

Measured side by side in one run, interleaved block by block (so both see the same machine load):

* CPU time per record-sample: CPU seconds of one suite log-likelihood (all threads of the process) divided by
  the suite's sample count, against the same for one evaluation on the model's own record (El Centro);
* wall time of one suite evaluation on 1 thread and on 2 threads, and the gain.
"""

from __future__ import annotations

import os
import statistics
import time

import numpy as np

from tmd_bayes.inference.suite import SuiteLikelihood
from tmd_bayes.physics.suites import RecordSuite, load_suite

__all__ = ["suite_bench", "TARGET_COST_RATIO", "TARGET_THREAD_GAIN"]

TARGET_COST_RATIO = 1.2
TARGET_THREAD_GAIN = 1.6


def _block(fn, number):
    c0, t0 = time.process_time(), time.perf_counter()
    for _ in range(number):
        fn()
    return (time.perf_counter() - t0) / number, (time.process_time() - c0) / number


def _fmt_ns(s):
    return f"{s * 1e9:.1f} ns"


def suite_bench(model, single, theta, suite_name: str = "fema-p695-farfield", *, repeats: int = 7,
                out=print) -> dict:
    """Time the suite evaluation against ``single`` (the model's one-record :class:`Likelihood`) at θ.

    ``suite_name`` is a suite name or glob (or a loaded :class:`RecordSuite`). The aggregate is ``sum``: the
    normalized one costs the same per evaluation (one weight per record) but needs the no-TMD runs first.
    Returns the numbers (seconds) and prints four lines through ``out``.
    """
    suite = suite_name if isinstance(suite_name, RecordSuite) else load_suite(suite_name, progress=True)
    kw = dict(building=model.building, suite=suite, sigma=model.sigma, tmd_floor=model.tmd_floor,
              substeps=model.substeps, aggregate="sum")
    one = SuiteLikelihood(threads=1, **kw)
    two = SuiteLikelihood(threads=2, **kw)
    theta = np.asarray(theta, dtype=float)
    for L in (one, two):
        L.evaluate(theta)  # weights (no-TMD misfits) and per-record data, outside the timing
    same = one.evaluate(theta) == two.evaluate(theta)
    n_single = max(1, int(0.05 / max(_block(lambda: single.evaluate(theta), 20)[0], 1e-7)))
    n_suite = max(1, int(0.1 / max(_block(lambda: one.evaluate(theta), 2)[0], 1e-6)))
    rows = {"single": [], "one": [], "two": []}
    for _ in range(repeats):  # interleaved: the three see the same load
        rows["single"].append(_block(lambda: single.evaluate(theta), n_single))
        rows["one"].append(_block(lambda: one.evaluate(theta), n_suite))
        rows["two"].append(_block(lambda: two.evaluate(theta), n_suite))
    med = {k: (statistics.median(w for w, _ in v), statistics.median(c for _, c in v)) for k, v in rows.items()}
    n_rec = single.record.n
    cpu_single = med["single"][1] / n_rec
    cpu_one = med["one"][1] / suite.n
    cpu_two = med["two"][1] / suite.n
    gain = med["one"][0] / med["two"][0]
    res = dict(suite_records=len(suite), suite_samples=suite.n, cpu_per_sample_single=cpu_single,
               cpu_per_sample_suite=cpu_one, cpu_per_sample_suite_2threads=cpu_two,
               suite_cost_ratio=cpu_one / cpu_single, t_suite_1thread=med["one"][0], t_suite_2threads=med["two"][0],
               thread_gain=gain, suite_threads_same_answer=bool(same))
    try:
        load = f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs"
    except OSError:  # pragma: no cover
        load = "load unknown"
    steps = ", ".join(f"{s:g}" for s in suite.steps)
    out(f"suite {suite.name}: {len(suite)} records, {suite.n:,} samples at steps {steps} s; same θ, "
        f"{repeats} interleaved repeats (medians); {load}")
    out(f"  CPU per record-sample: suite {_fmt_ns(cpu_one)} (1 thread; {_fmt_ns(cpu_two)} with 2 threads) vs "
        f"{single.record.name} {_fmt_ns(cpu_single)} -> {cpu_one / cpu_single:.2f}× (target ≤ {TARGET_COST_RATIO:g}×)")
    out(f"  suite evaluation wall: 1 thread {med['one'][0] * 1e3:.2f} ms, 2 threads {med['two'][0] * 1e3:.2f} ms -> "
        f"{gain:.2f}× from 2 threads (target ≥ {TARGET_THREAD_GAIN:g}× on a quiet machine); CPU "
        f"{med['one'][1] * 1e3:.2f} ms vs {med['two'][1] * 1e3:.2f} ms")
    out(f"  same answer on 1 and 2 threads: {'yes (bit-identical)' if same else 'NO'}")
    one.close()
    two.close()
    return res
