"""``tmd-bayes reproduce``: run the paper's whole pipeline and write one report beside its published results."""

from __future__ import annotations

import argparse
from pathlib import Path

from tmd_bayes.errors import UsageError
from tmd_bayes.fileio import RUN, check_output_path, require_memory, same_target
from tmd_bayes.inference.runfile import check_seed
from tmd_bayes.workflows.sampling import BYTES_PER_DRAW_MH

#: where ``tmd-bayes reproduce`` writes without --out (relative to the working folder)
DEFAULT_OUT = "reports/paper"
#: the run files ``--runs DIR`` holds
RUN_FILES = ("mh", "adapt", "listing", "pymc")


def register(sub):
    p = sub.add_parser("reproduce", help="run the paper's pipeline and write one HTML report",
                       description="Two-mass system (Fig. 6), the building with no TMD / literature TMD / the "
                                   "paper's optimum (Figs. 7-8), the grid posterior as ground truth, MH with "
                                   "Table I at the paper's scale, the same with an adapted proposal and with the "
                                   "listing's options, and a PyMC run; one HTML report that sets each result "
                                   "beside the paper's and explains the differences.")
    p.add_argument("model", nargs="?", default=None, metavar="MODEL.toml",
                   help="model file (default: models/paper_10story.toml)")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="output folder (default: reports/paper, its parent created if needed); replaced when the "
                        "pipeline succeeds")
    p.add_argument("--quick", action="store_true",
                   help="the same pipeline at a small scale (3,000 MH iterations, small PyMC run; < 1 min)")
    p.add_argument("--seed", type=int, default=None, help="seed of every run (default: the model's [sampler] seed)")
    p.add_argument("--iterations", type=int, default=None, help="MH iterations per chain (overrides the scale)")
    p.add_argument("--chains", type=int, default=None, help="MH chains (>= 2; default 2)")
    p.add_argument("--processes", type=int, default=None, help="1: every stage in this process, one after the other (default: the MH runs, PyMC and the "
                        "work-precision stage in three background processes, each MH run's chains in sequence)")
    p.add_argument("--runs", metavar="DIR", default=None,
                   help="also save the runs as DIR/mh.nc, adapt.nc, listing.nc, pymc.nc (for `tmd-bayes report`)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (stage lines still print)")
    p.add_argument("--dpi", type=int, default=90, help="resolution of the PNG figures (default 90)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from tmd_bayes.config import load_model
    from tmd_bayes.workflows.reproduce import ReproduceSettings, reproduce
    from tmd_bayes.commands.report import check_dpi, check_out_dir

    if args.seed is not None:
        check_seed(args.seed)
    if args.iterations is not None and args.iterations < 10:
        raise UsageError(f"--iterations {args.iterations}: must be >= 10")
    if args.chains is not None and args.chains < 2:
        raise UsageError(f"--chains {args.chains}: must be >= 2 (R-hat needs two chains)")
    if args.processes is not None and args.processes < 1:
        raise UsageError(f"--processes {args.processes}: must be >= 1")
    if args.iterations is not None:  # three MH runs are held at once
        require_memory(3 * (args.chains or 2) * args.iterations * BYTES_PER_DRAW_MH, f"--iterations {args.iterations}")
    check_dpi(args.dpi)
    model = load_model(args.model)
    inputs = model.input_files()
    if args.out is None:
        Path(DEFAULT_OUT).parent.mkdir(parents=True, exist_ok=True)
    out = check_out_dir(Path(args.out or DEFAULT_OUT), inputs=inputs)
    if args.runs is not None:
        runs = Path(args.runs)
        parent = runs.parent if str(runs.parent) else Path(".")
        if same_target(runs, out) or runs.resolve().is_relative_to(out.resolve()):
            raise UsageError(f"--runs {runs}: is inside --out {out}, which the report replaces; give another folder")
        if not parent.is_dir():
            raise UsageError(f"--runs {runs}: folder {parent} does not exist")
        if runs.exists() and not runs.is_dir():
            raise UsageError(f"--runs {runs}: exists and is not a folder")
        if runs.is_dir():  # each run file replaces only a finished run file of ours
            for name in RUN_FILES:
                check_output_path(runs / f"{name}.nc", "--runs", kind=RUN, inputs=inputs)
    if args.out is None and (out / "index.html").is_file():  # say so before a minute of work replaces it
        import sys

        n = sum(1 for f in out.iterdir() if f.is_file() and not f.name.startswith("."))
        print(f"note: writing {DEFAULT_OUT}/, which replaces the {n} files of the report there (in a fresh clone "
              f"the committed copy; `git checkout {DEFAULT_OUT}` restores it); give --out DIR to write elsewhere",
              file=sys.stderr, flush=True)
    s = (ReproduceSettings.quick_scale if args.quick else ReproduceSettings.paper)(model, seed=args.seed)
    over = {k: v for k, v in (("iterations", args.iterations), ("chains", args.chains),
                              ("processes", args.processes)) if v is not None}
    s = dataclasses.replace(s, **over)
    index = reproduce(model, s, out, progress=not args.no_progress, dpi=args.dpi, runs_dir=args.runs)
    print(f"open {index}")
    return 0
