"""``tmd-bayes bench``: the reference RK4 loop against the fast path, a batch of prior draws, an MH chain."""

from __future__ import annotations

import argparse

from tmd_bayes.fileio import require_memory
from tmd_bayes.inference.runfile import check_seed
from tmd_bayes.workflows.sampling import BYTES_PER_DRAW_MH
from tmd_bayes.workflows.bench import add_arguments, check_arguments, run_bench
from tmd_bayes.workflows.bench_multi import run_multi_lines


def register(sub):
    p = sub.add_parser("bench", help="time the likelihood: reference loop vs fast path, batch, MH chain",
                       description="On the model's building and record: median time of one likelihood "
                                   "evaluation with the plain RK4 loop and with the fast path (ratio), a "
                                   "batch of prior draws, a Metropolis-Hastings chain, peak memory. Prints; "
                                   "never fails on time.")
    add_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    check_arguments(args)
    check_seed(args.seed)
    require_memory(args.iterations * BYTES_PER_DRAW_MH, f"--iterations {args.iterations}")
    require_memory(args.batch * 64e3, f"--batch {args.batch}")  # per θ: its trajectory and work arrays
    run_bench(args.model, repeats=args.repeats, iterations=args.iterations, batch=args.batch, seed=args.seed,
              suite=None if args.suite == "none" else args.suite, heights=args.heights_list,
              batch_sizes_=args.batch_sizes_list, buildings=args.buildings_list,
              gradient_heights=args.gradient_heights_list, taper_heights=args.taper_heights_list,
              nuts_draws=args.nuts_draws, nuts_loaded=not args.no_load, nuts_metric=args.nuts_metric)
    run_multi_lines(args)
    return 0
