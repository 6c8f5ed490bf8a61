"""``tmd-bayes report RUN.nc [--out DIR]``: an HTML diagnostic report of one run (MH or PyMC)."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from tmd_bayes.errors import UsageError
from tmd_bayes.fileio import check_output_dir, require_memory


def register(sub):
    p = sub.add_parser("report", help="write an HTML diagnostic report of a run file",
                       description="ArviZ summary, convergence warnings, trace/rank/pair/marginal plots, the 3-D "
                                   "mode-bin pick and the top-floor response of a run written by `tmd-bayes "
                                   "sample --out RUN.nc`; index.html, summary.csv, designs.csv and PNG figures.")
    p.add_argument("run", metavar="RUN.nc", help="run file (InferenceData netCDF)")
    p.add_argument("--out", metavar="DIR", help="output folder (default: RUN's stem + _report/ beside RUN.nc); "
                                                "an existing folder is replaced")
    p.add_argument("--model", metavar="MODEL.toml",
                   help="model file for the response section (default: the model stored in the run)")
    p.add_argument("--bins", type=int, default=None, help="mode-bin bins per parameter (default: the model's)")
    p.add_argument("--dpi", type=int, default=90, help="resolution of the PNG figures (default 90)")
    p.add_argument("--grid", type=int, default=0, metavar="N",
                   help="also compute the posterior on an N^3 grid (tmd_bayes.inference.grid) and draw its marginals over "
                        "the run's (N = 24 takes a few seconds with the fast likelihood); default: off")
    p.set_defaults(func=run)


#: largest --dpi: matplotlib draws at most 2^16 pixels a side, and the widest figure is 11 in
MAX_DPI = 2000
#: peak bytes per dpi² of the largest figure (64 in², RGBA, the PNG encoder's and the palette's copies)
FIGURE_BYTES_PER_DPI2 = 64 * 4 * 3


def check_dpi(dpi: int, option: str = "--dpi") -> None:
    """Refuse a resolution the figures cannot be drawn at (before any work)."""
    if not 20 <= dpi <= MAX_DPI:
        raise UsageError(f"{option} {dpi}: must be in 20 .. {MAX_DPI}")
    require_memory(FIGURE_BYTES_PER_DPI2 * float(dpi) ** 2, f"{option} {dpi}")


def check_out_dir(path: Path, option: str = "--out", inputs=()) -> Path:
    """Fail before any work when ``path`` cannot become a report folder (see :func:`tmd_bayes.fileio.check_output_dir`:
    an existing folder is replaced only when it holds a tmd-bayes report, and never when it holds an input)."""
    return check_output_dir(path, option, inputs=inputs)


def load(path: Path):
    """The run file as InferenceData; refuses files that are not tmd-bayes runs or hold no draws."""
    from tmd_bayes.inference.runfile import load_run

    if not path.exists():
        raise UsageError(f"{path}: no such run file")
    idata = load_run(path)
    from tmd_bayes.report.multi import is_multi_run

    if is_multi_run(idata):  # several or placed dampers: their own parameters (tmd_bayes.report.multi)
        pass
    elif any(v not in idata.posterior for v in ("m_d", "k_d", "c_d")):
        if idata.posterior.attrs.get("kind") == "calibration":
            raise UsageError(f"{path}: a calibration run (tmd-bayes calibrate); its report is written by "
                             f"tmd-bayes calibrate-report {path}")
        raise UsageError(f"{path}: not a tmd-bayes run (needs posterior variables m_d, k_d, c_d)")
    if idata.posterior.sizes.get("draw", 0) < 2:
        from tmd_bayes.report.compute import run_attrs

        done = run_attrs(idata).get("iterations_done")
        done = "/".join(str(int(v)) for v in np.atleast_1d(done)) if done is not None else ""
        when = f" (interrupted after {done} iterations per chain, during burn-in)" if done else ""
        raise UsageError(f"{path}: the run holds fewer than 2 kept draws{when}; nothing to report yet — "
                         f"continue it with tmd-bayes sample --resume {path}")
    return idata


def run(args: argparse.Namespace) -> int:
    from tmd_bayes.config import load_model
    from tmd_bayes.report import default_out_dir, write_report

    from tmd_bayes.inference.grid import grid_bytes
    from tmd_bayes.inference.modebin import histogram_bytes

    run_path = Path(args.run)
    if args.bins is not None and args.bins < 1:
        raise UsageError(f"--bins {args.bins}: must be >= 1")
    if args.bins is not None:
        require_memory(histogram_bytes(args.bins), f"--bins {args.bins}")
    check_dpi(args.dpi)
    if args.grid and args.grid < 4:
        raise UsageError(f"--grid {args.grid}: need at least 4 cells per axis")
    if args.grid:
        require_memory(grid_bytes(args.grid), f"--grid {args.grid}")
    model = load_model(args.model, dampers_ok=True) if args.model else None
    inputs = [run_path, *(model.input_files() if model is not None else [])]
    out = check_out_dir(Path(args.out) if args.out else default_out_dir(run_path), inputs=inputs)
    idata = load(run_path)
    from tmd_bayes.report.multi import is_multi_run

    if is_multi_run(idata) or (model is not None and model.dampers is not None):
        return _run_multi(args, run_path, out, idata, model)
    from tmd_bayes.report.compute import run_attrs

    if model is None and not run_attrs(idata).get("model_toml"):
        raise UsageError(f"{run_path}: the run file holds no model text (attribute model_toml); give the model "
                         f"file with --model MODEL.toml")
    if args.bins is None:  # the model's [sampler] bins, checked before any figure is drawn
        from tmd_bayes.report.compute import model_from_run

        model = model if model is not None else model_from_run(idata)
        require_memory(histogram_bytes(model.sampler.bins), f"{model.path}: [sampler] bins = {model.sampler.bins}")
    grid = None
    if args.grid:
        from tmd_bayes.config import PARAM_NAMES
        from tmd_bayes.inference.grid import grid_posterior
        from tmd_bayes.report.compute import model_from_run

        g = grid_posterior(model if model is not None else model_from_run(idata), n=args.grid)
        grid = {n: (g.centers[i], g.marginal(i)) for i, n in enumerate(PARAM_NAMES)}
        print("grid posterior means: " + ", ".join(f"{n} = {v:.4g}" for n, v in zip(PARAM_NAMES, g.means)))
    index, rep = write_report(idata, out, run_name=run_path.name, model=model, bins=args.bins, dpi=args.dpi,
                              grid_marginals=grid)
    print(f"wrote {index} ({len(rep.files)} files in {out})")
    if rep.gate is not None and not rep.gate.earned:
        from tmd_bayes.report.sections import run_command

        print(rep.gate.headline("the report's numbers"))
        adv = rep.gate.advice(run_command(rep))
        if adv:
            print(adv)
    if rep.warnings:
        print(f"{len(rep.warnings)} convergence warning(s):")
        for w in rep.warnings:
            print(f"  {w}")
    else:
        print("no convergence warnings")
    return 0


def _run_multi(args, run_path, out, idata, model) -> int:
    """The report of a run with several or placed dampers (:mod:`tmd_bayes.report.multi`)."""
    from tmd_bayes.report.multi import is_multi_run, multi_model_from_run, write_multi_report

    if args.grid:
        raise UsageError(f"--grid {args.grid}: the grid posterior is over one damper's (m_d, k_d, c_d); "
                         f"{run_path} is a run with several or placed dampers")
    model = model if model is not None else multi_model_from_run(idata)
    if model.dampers is None or not is_multi_run(idata):
        raise UsageError(f"{run_path}: the run and the model {model.path} disagree: one has several or placed "
                         f"dampers ([dampers]), the other not")
    missing = [n for n in _run_variables(model) if n not in idata.posterior]
    if missing:
        raise UsageError(f"{run_path}: no posterior variable {missing[0]} of the model {model.path}'s dampers "
                         f"({', '.join(d.name for d in model.dampers.dampers)})")
    index, rep = write_multi_report(idata, out, run_name=run_path.name, model=model, dpi=args.dpi)
    print(f"wrote {index} ({len(rep.files)} files in {out})")
    if not rep.gate.earned:
        print(rep.gate.headline("the report's numbers"))
    for name, tab in rep.floor_tables.items():
        best = max(tab, key=tab.get)
        print(("(not converged: not a finding) " if not rep.gate.earned else "")
              + f"floor posterior of damper {name}: most probable floor {best} ({100 * tab[best]:.1f} %)")
    return 0


def _run_variables(model) -> tuple:
    from tmd_bayes.inference.multi import run_names

    cont, floors = run_names(model.dampers)
    return cont + floors
