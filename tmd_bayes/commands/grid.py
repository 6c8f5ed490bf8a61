"""``tmd-bayes grid``: the posterior on a 3-D grid, its means/sds/mode and the convergence check."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from tmd_bayes.config import PARAM_NAMES, PARAM_UNITS, load_model
from tmd_bayes.errors import UsageError
from tmd_bayes.fileio import check_output_path, netcdf_kind, npz_kind, require_memory
from tmd_bayes.inference.grid import (CONVERGENCE_TOL, convergence_check, grid_bytes, grid_posterior,
                                     posterior_bounds, save_grid)
from tmd_bayes.inference.likelihood import Likelihood
from tmd_bayes.inference.priors import JointPrior

DEFAULT_N = 64
DEFAULT_TOL = CONVERGENCE_TOL
#: what ``--out`` writes (an existing file is replaced only when it is a grid file of ours)
GRID_KINDS = {".nc": netcdf_kind("grid", "tmd_bayes_kind", "grid"), ".npz": npz_kind("grid", ("log_density", "attrs_keys"))}


def register(sub):
    p = sub.add_parser("grid", help="the posterior on a 3-D grid (ground truth for the samplers)",
                       description="Tabulate prior x likelihood on an N^3 cell grid over a box fitted to the "
                                   "posterior (from the prior's mean ± 4 sd, cut at 0), print the posterior "
                                   "means, sds and grid mode, the mass in the outer cell layers, and the "
                                   "convergence check: the same grid with twice the spacing (N/2 cells per "
                                   "axis) must give means and sds within --tol posterior sds.")
    p.add_argument("model", nargs="?", default=None, metavar="MODEL.toml",
                   help="model file (default: models/paper_10story.toml)")
    p.add_argument("--n", type=int, default=DEFAULT_N, metavar="N",
                   help=f"cells per axis, even (default {DEFAULT_N}: {DEFAULT_N ** 3:,} likelihood evaluations)")
    p.add_argument("--tol", type=float, default=DEFAULT_TOL,
                   help=f"convergence tolerance in posterior sds (default {DEFAULT_TOL})")
    p.add_argument("--edge-tol", type=float, default=1e-6,
                   help="largest mass allowed in an outer cell layer of the box (default 1e-6)")
    p.add_argument("--pilot", type=int, default=16, metavar="N",
                   help="cells per axis of the pilot grids that fit the box (default 16)")
    p.add_argument("--t-end", type=float, default=None, metavar="SECONDS",
                   help="use the record only up to this time (a cheaper problem)")
    p.add_argument("--out", metavar="FILE.nc|FILE.npz", help="save the fine grid (log density, marginals, ...)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    model = load_model(args.model)
    if args.out and Path(args.out).suffix not in GRID_KINDS:
        raise UsageError(f"--out {args.out}: give a .nc or .npz file name")
    if args.n < 4 or args.n % 2:
        raise UsageError(f"--n {args.n}: must be an even number >= 4")
    require_memory(grid_bytes(args.n), f"--n {args.n}")
    if args.pilot < 4:
        raise UsageError(f"--pilot {args.pilot}: must be >= 4")
    require_memory(grid_bytes(args.pilot), f"--pilot {args.pilot}")
    out = (check_output_path(args.out, "--out", kind=GRID_KINDS[Path(args.out).suffix], inputs=model.input_files())
           if args.out else None)
    if not args.tol > 0:
        raise UsageError(f"--tol {args.tol}: must be > 0")
    if not 0 < args.edge_tol < 1:
        raise UsageError(f"--edge-tol {args.edge_tol}: must be in (0, 1)")
    if model.is_suite:  # every cell is one evaluation over all the records: use a small --n
        from tmd_bayes.inference.suite import SuiteLikelihood

        record = model.suite(progress=True)
        if args.t_end is not None:
            if not 2 * max(r.dt for r in record) <= args.t_end:
                raise UsageError(f"--t-end {args.t_end}: must be at least two samples of every record")
            record = record.segment(args.t_end)
        L = SuiteLikelihood.from_model(model, suite=record)
    else:
        record = model.record()
        if args.t_end is not None:
            if not 2 * record.dt <= args.t_end:
                raise UsageError(f"--t-end {args.t_end}: must be at least two samples ({2 * record.dt:g} s)")
            record = record.segment(args.t_end)
        L = Likelihood(model.building, record, model.sigma, model.tmd_floor, model.substeps,
                       objective=model.objective)
    prior = JointPrior.from_config(model.priors)
    what = (f"suite {record.name} ({len(record)} records, {record.n:,} samples, aggregate {L.aggregate})"
            if model.is_suite else f"record {record.name} ({record.n} samples)")
    print(f"posterior on a grid: {model.building.n_floors} floors, {what}, "
          f"sigma = {L.sigma:g} m; prior {prior!r}")
    t0 = time.perf_counter()
    try:
        bounds = posterior_bounds(model, likelihood=L, prior=prior, edge_tol=args.edge_tol, n_pilot=args.pilot)
    except RuntimeError as e:  # the posterior does not fit in any reasonable box (improper, or very heavy tails)
        raise UsageError(f"{model.path}: cannot fit a grid box: {e}; try a larger --edge-tol") from None
    t1 = time.perf_counter()
    print("box: " + ", ".join(f"{n} [{lo:.5g}, {hi:.5g}]" for n, (lo, hi) in zip(PARAM_NAMES, bounds))
          + f"  (fitted with {args.pilot}^3 pilot grids in {t1 - t0:.1f} s)")
    chk = convergence_check(
        lambda k: grid_posterior(model, k, bounds, likelihood=L, prior=prior, halved=k != args.n), args.n,
        tol=args.tol)
    t2 = time.perf_counter()
    g = chk.fine
    evals = args.n ** 3 + (args.n // 2) ** 3
    print(f"grids {args.n}^3 and {args.n // 2}^3: {evals:,} likelihood evaluations in {t2 - t1:.1f} s "
          f"({1e6 * (t2 - t1) / evals:.1f} µs each); cells by status: {g.status_counts()}")
    hdr = f"{'param':<5} {'units':<32} {'mean':>10} {'sd':>10} {'grid mode':>10} {'spacing':>10} " \
          f"{'|dmean|/sd':>10} {'|dsd|/sd':>10}"
    print(hdr)
    print("-" * len(hdr))
    for i, n in enumerate(PARAM_NAMES):
        print(f"{n:<5} {PARAM_UNITS[n]:<32} {g.means[i]:10.5g} {g.sds[i]:10.4g} {g.mode[i]:10.5g} "
              f"{g.spacing[i]:10.4g} {chk.dmean[i]:10.2e} {chk.dsd[i]:10.2e}")
    em = g.edge_mass
    print("mass in the outer cell layers (lower, upper; 0 = support boundary): "
          + ", ".join(f"{n} ({em[i, 0]:.1e}, {em[i, 1]:.1e})" for i, n in enumerate(PARAM_NAMES)))
    edge_ok = bool(np.all(em < args.edge_tol))
    print(f"edges: {'ok' if edge_ok else 'MASS CUT'} (every outer layer < {args.edge_tol:g})")
    print(f"convergence (spacing halved, {args.n // 2} -> {args.n} cells per axis): max |dmean|/sd = "
          f"{chk.dmean.max():.2e}, max |dsd|/sd = {chk.dsd.max():.2e}; tolerance {args.tol:g}: "
          f"{'converged' if chk.passed else 'NOT converged (use a larger --n)'}")
    if out:
        save_grid(g, out, attrs=dict(model_toml=model.text, n=args.n, convergence_tol=args.tol,
                                     convergence_max_dmean=float(chk.dmean.max()),
                                     convergence_max_dsd=float(chk.dsd.max()), converged=int(chk.passed)))
        print(f"wrote {out}")
    return 0
