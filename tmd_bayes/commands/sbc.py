"""``tmd-bayes sbc``: simulation-based calibration of the hand-written MH on a cheap problem."""

from __future__ import annotations

import argparse
import time

import numpy as np

from tmd_bayes.config import building_bytes
from tmd_bayes.errors import UsageError
from tmd_bayes.fileio import PNG, atomic_path, check_output_path, require_memory
from tmd_bayes.inference.runfile import check_seed
from tmd_bayes.inference.priors import paper_priors
from tmd_bayes.inference.sbc import SBCSettings, cheap_problem, rank_histogram_figure, run_sbc
from tmd_bayes.physics.records import named_record


def register(sub):
    d = SBCSettings()
    p = sub.add_parser("sbc", help="simulation-based calibration of the hand-written MH",
                       description="Simulation-based calibration (Talts et al. 2018): data simulated from prior "
                                   "draws plus noise on a small building, one MH run per replicate, rank "
                                   "histograms and a chi-squared uniformity test per parameter. Exit 1 when a "
                                   "parameter is rejected at --alpha.")
    p.add_argument("--replicates", type=int, default=d.replicates)
    p.add_argument("--draws", type=int, default=d.draws, help="L, thinned posterior draws per replicate")
    p.add_argument("--thin", type=int, default=d.thin)
    p.add_argument("--burn", type=int, default=d.burn)
    p.add_argument("--sigma", type=float, default=d.sigma, help="noise sd of the simulated data, m")
    p.add_argument("--sigma-fit", type=float, default=None, help="sd the sampler assumes (negative control)")
    p.add_argument("--floors", type=int, default=3)
    p.add_argument("--t-end", type=float, default=4.0)
    p.add_argument("--start", choices=("prior", "truth"), default=d.start)
    p.add_argument("--bins", type=int, default=d.bins)
    p.add_argument("--alpha", type=float, default=0.01)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--plot", metavar="FILE.png")
    p.set_defaults(func=run)


def run(a: argparse.Namespace) -> int:
    for name in ("replicates", "draws", "thin", "bins", "floors"):
        if getattr(a, name) < 1:
            raise UsageError(f"--{name} {getattr(a, name)}: must be >= 1")
    if a.burn < 0:
        raise UsageError(f"--burn {a.burn}: must be >= 0")
    for name in ("sigma", "t_end"):
        if not getattr(a, name) > 0:
            raise UsageError(f"--{name.replace('_', '-')} {getattr(a, name):g}: must be > 0")
    check_seed(a.seed)
    require_memory(building_bytes(a.floors), f"--floors {a.floors}")
    require_memory(8.0 * a.replicates * (a.draws * a.thin + a.burn), f"--replicates {a.replicates} x --draws {a.draws}")
    plot = check_output_path(a.plot, "--plot", kind=PNG) if a.plot else None
    s = SBCSettings(replicates=a.replicates, draws=a.draws, thin=a.thin, burn=a.burn, sigma=a.sigma,
                    start=a.start, bins=a.bins, sigma_fit=a.sigma_fit)
    model = cheap_problem(named_record("elcentro"), floors=a.floors, t_end=a.t_end)
    prior = paper_priors()
    t0 = time.perf_counter()
    r = run_sbc(model, prior, s, seed=a.seed)
    el = time.perf_counter() - t0
    print(f"SBC of the MH sampler: {model.building.n_floors}-story building, record {model.record.name}, "
          f"noise sigma = {s.sigma:g} m" + (f" (sampler assumes {s.sigma_fit:g} m)" if s.sigma_fit else "")
          + f"; {s.replicates} replicates x L = {s.draws} draws (thin {s.thin}, burn {s.burn}, adapt "
          f"{s.adapt}, start {s.start}); seed {a.seed}; {el:.1f} s")
    print(f"post-burn-in acceptance: median {np.median(r.acceptance):.3f} (range {r.acceptance.min():.3f} .. "
          f"{r.acceptance.max():.3f}); prior redraws {r.meta['prior_redraws']}, unstable proposals "
          f"{r.meta['unstable_proposals']}")
    stat, pv = r.chi2()
    for name, row, st, pvi in zip(r.names, r.histogram(), stat, pv):
        print(f"{name:<4} rank histogram {row.tolist()}  chi2 = {st:6.2f} (df {s.bins - 1}), p = {pvi:.4f}  "
              f"{'ok' if pvi >= a.alpha else 'REJECTED'} at alpha = {a.alpha:g}")
    if plot:
        fig = rank_histogram_figure(r)
        with atomic_path(plot) as tmp:
            fig.savefig(tmp, dpi=110, format="png")
        print(f"wrote {plot}")
    return 0 if r.passed(a.alpha) else 1

