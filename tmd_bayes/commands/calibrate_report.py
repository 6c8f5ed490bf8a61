"""``tmd-bayes calibrate-report RUN.nc [--out DIR]``: the HTML report of a calibration run (``tmd-bayes calibrate``):
convergence verdict first, pair plot, periods against the nominal model's, posterior predictive bands of each
measured channel, and the stiffness multipliers story by story."""

from __future__ import annotations

import argparse
from pathlib import Path

from tmd_bayes.commands.report import check_dpi, check_out_dir
from tmd_bayes.errors import UsageError


def register(sub):
    p = sub.add_parser("calibrate-report", help="write the HTML report of a calibration run file",
                       description="Convergence verdict, posterior summary, pair plot of the multipliers, periods "
                                   "against the nominal model's, posterior predictive bands of each measured "
                                   "channel against the data and the stiffness multipliers story by story, of a run "
                                   "written by `tmd-bayes calibrate --out RUN.nc`; index.html and PNG figures.")
    p.add_argument("run", metavar="RUN.nc", help="calibration run file (InferenceData netCDF)")
    p.add_argument("--out", metavar="DIR", help="output folder (default: RUN's stem + _report/ beside RUN.nc); "
                                                "an existing report folder is replaced")
    p.add_argument("--dpi", type=int, default=90, help="resolution of the PNG figures (default 90)")
    p.add_argument("--draws", type=int, default=200, metavar="N",
                   help="posterior draws simulated for the predictive bands (default 200)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tmd_bayes.inference.runfile import load_run
    from tmd_bayes.report import default_out_dir
    from tmd_bayes.report.calibration import check_calibration_run, write_calibration_report

    run_path = Path(args.run)
    check_dpi(args.dpi)
    if args.draws < 1:
        raise UsageError(f"--draws {args.draws}: must be >= 1")
    out = check_out_dir(Path(args.out) if args.out else default_out_dir(run_path), inputs=[run_path])
    idata = load_run(run_path)
    check_calibration_run(idata, run_path)
    index, rep = write_calibration_report(idata, out, run_name=run_path.name, dpi=args.dpi, n_draws=args.draws)
    print(rep.verdict)
    if rep.conclusion:
        print(rep.conclusion)
    print(f"wrote {index} ({len(rep.files)} files in {out})")
    return 0
