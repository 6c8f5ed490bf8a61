"""Benchmark of the fast path with K dampers (``tmd-bayes bench --dampers 2,3,5``).

For each height (the height family: uniform floors of 360 t, T1 = 0.1 N s, 6.2 MN·s/m per story) and each K:
the CPU time of one evaluation (sum of the top floor's squared RK4 displacement) with K dampers sharing 3 % of
the mass on the top K floors, tuned around Den Hartog's damper with frequencies spread ±10 %
(:class:`~tmd_bayes.physics.fast_multi.FastMultiModel`), against the single-damper fast path with Den Hartog's
damper (:class:`~tmd_bayes.physics.fast.FastModel`; target: at most (1 + 0.3 K) times its cost at 10-100
floors) and against the compiled RK4 loops of the same K-damper system, O(n + K) per step: the plain one
(:func:`plain_rk4_peer`, the bench's one-damper peer with K dampers) and the same with its stages fused
(:func:`fused_rk4_peer`); target: at least 5 times faster than the faster of the two at 50 floors and below.
One thread; the timings are interleaved (:func:`tmd_bayes.workflows.bench._interleaved_cpu`): CPU times, with the
wall-clock ratio of the K-damper to the single-damper evaluation beside them and the load average at the start and
end. It prints; it never fails on time.
"""

from __future__ import annotations

import os

import numpy as np

from tmd_bayes.workflows.bench import fused_rk4_peer, rk4_peer

__all__ = ["multi_sweep", "run_multi_lines", "plain_rk4_peer", "fused_rk4_peer", "spread_design", "TARGET_PER_DAMPER",
           "TARGET_PEER", "DAMPER_HEIGHTS"]

#: the plain compiled RK4 loop of building + K dampers (:func:`tmd_bayes.workflows.bench.rk4_peer`)
plain_rk4_peer = rk4_peer

TARGET_PER_DAMPER = 0.3   # cost with K dampers <= (1 + 0.3 K) x the single-damper cost
TARGET_PEER = 5.0         # fast path >= 5 x the compiled plain RK4 at <= 50 floors
DAMPER_HEIGHTS = (10, 20, 50, 100)


def spread_design(building, k: int, total_fraction: float = 0.03, spread: float = 0.1) -> np.ndarray:
    """(K, 3) SI: K dampers sharing ``total_fraction`` of the mass, each tuned like Den Hartog's damper of the
    total mass (its frequency ratio and damping ratio) with frequencies spread evenly over ±``spread``."""
    from tmd_bayes.design.baselines import classical_tmd

    dh = classical_tmd(building, total_fraction * building.total_mass, "den_hartog")
    md = dh.mass / k
    w = np.sqrt(dh.stiffness / dh.mass) * (np.linspace(1 - spread, 1 + spread, k) if k > 1 else np.ones(1))
    zeta = dh.damping / (2 * np.sqrt(dh.stiffness * dh.mass))
    return np.column_stack([np.full(k, md), md * w ** 2, 2 * zeta * md * w])


def multi_sweep(record, ks=(2, 3, 5), heights=DAMPER_HEIGHTS, *, out=print) -> dict:
    """Print the K-damper lines (module doc); returns {(n, K): (cpu K, cpu single, cpu peer, fallback, agree)}, the
    peer's CPU the faster of the plain and the fused RK4 loop (both printed)."""
    from threadpoolctl import threadpool_limits

    from tmd_bayes.physics.fast import FastModel
    from tmd_bayes.physics.fast_multi import FastMultiModel
    from tmd_bayes.physics.structure import MEGA, TONNE, Building
    from tmd_bayes.workflows.bench import _interleaved_cpu, format_time

    u = np.ascontiguousarray(record.acc, dtype=float)
    res = {}
    out(f"several dampers (one thread; CPU per evaluation; {record.name}, {record.n} samples at {record.dt:g} s; "
        f"K dampers sharing 3 % of the mass on the top K floors, Den Hartog tuning spread ±10 %; "
        f"1-min load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs):")
    out(f"  {'floors':>6} {'K':>2} {'K dampers':>10} {'1 damper':>10} {'ratio':>6} {'target':>7} "
        f"{'plain RK4':>10} {'fused RK4':>10} {'speed-up':>8} {'fallback':>8} {'wall ratio':>10}")
    with threadpool_limits(1):
        for n in heights:
            b = Building.with_period(n, 360 * TONNE, 0.1 * n, 6.2 * MEGA)
            fm1 = FastModel(b, record, threads=1)
            th1 = spread_design(b, 1)[0]
            m, k, c = (np.ascontiguousarray(a) for a in (b.masses, b.stiffnesses, b.dampings))
            for K in ks:
                floors = tuple(max(1, n - i) for i in range(K))
                fmk = FastMultiModel(b, record, floors)
                th = spread_design(b, K)
                f0 = np.array([f - 1 for f in floors], dtype=np.int64)
                md, kk, cc = (np.ascontiguousarray(th[:, i]) for i in range(3))
                _, _, ss, fail = fmk.run(th, want_y=False)
                ss_peer = plain_rk4_peer(m, k, c, f0, md, kk, cc, record.dt, u)
                ss_fused = fused_rk4_peer(m, k, c, f0, md, kk, cc, record.dt, u)
                agree = max(abs(ss - ss_peer), abs(ss_fused - ss_peer)) / ss_peer
                wall: list = []
                tk, t1, tpl, tfu = _interleaved_cpu([
                    lambda: fmk.run(th, want_y=False), lambda: fm1.run(th1, want_y=False),
                    lambda: plain_rk4_peer(m, k, c, f0, md, kk, cc, record.dt, u),
                    lambda: fused_rk4_peer(m, k, c, f0, md, kk, cc, record.dt, u)], wall=wall)
                tp = min(tpl, tfu)
                res[(n, K)] = (tk, t1, tp, int(fail), agree)
                target = 1 + TARGET_PER_DAMPER * K
                out(f"  {n:>6} {K:>2} {format_time(tk):>10} {format_time(t1):>10} {tk / t1:>5.2f}× {target:>6.1f}× "
                    f"{format_time(tpl):>10} {format_time(tfu):>10} {tp / tk:>7.1f}× {'yes' if fail else 'no':>8} "
                    f"{wall[0] / wall[1]:>9.2f}×   "
                    f"(sum y² of the fast path and the fused loop agree with the plain RK4 to {agree:.0e})")
    out(f"targets (several dampers; 1-min load average {os.getloadavg()[0]:.2f} at the end; the ratios are of CPU "
        f"times, the wall ratio of the K-damper to the single-damper evaluation beside them):")
    rows = [(n, K, *v) for (n, K), v in res.items()]
    bad = [(n, K, tk / t1) for n, K, tk, t1, *_ in rows if 10 <= n <= 100 and tk / t1 > 1 + TARGET_PER_DAMPER * K]
    out(f"  cost with K dampers ≤ (1 + {TARGET_PER_DAMPER:g} K)× the single damper's at 10-100 floors: "
        + ("met" if not bad else "NOT met (" + ", ".join(f"{n} floors K = {K}: {r:.2f}×" for n, K, r in bad) + ")"))
    low = [(n, K, tp / tk) for n, K, tk, t1, tp, *_ in rows if n <= 50]
    if low:
        worst = min(low, key=lambda r: r[2])
        ok = all(r[2] >= TARGET_PEER for r in low)
        out(f"  ≥ {TARGET_PEER:g}× the compiled plain RK4 of the same system (the faster of the plain and the "
            f"fused loop) at ≤ 50 floors: "
            f"{'met' if ok else 'NOT met'} (lowest {worst[2]:.1f}× at {worst[0]} floors, K = {worst[1]})")
    out(f"  exact: largest relative difference in sum y² from the plain RK4 (fast path, fused loop): "
        f"{max(r[-1] for r in rows):.0e}; fallbacks: {sum(r[-2] for r in rows)} of {len(rows)}")
    return res


def run_multi_lines(args, out=print) -> None:
    """The several-dampers lines (:func:`multi_sweep`) when ``--dampers`` names some K, on the model's record."""
    if not args.dampers_list:
        return
    from tmd_bayes.config import load_model

    multi_sweep(load_model(args.model).record(), args.dampers_list, args.dampers_heights_list, out=out)
