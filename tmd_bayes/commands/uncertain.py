"""``tmd-bayes uncertain``: damper designs for an uncertain building (``reports/uncertain/``)."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from tmd_bayes.errors import UsageError

#: where ``tmd-bayes uncertain`` writes without --out
DEFAULT_OUT = "reports/uncertain"


def register(sub):
    p = sub.add_parser("uncertain", help="damper designs for an uncertain building: detuning curves, P(worse)",
                       description="The nominal design (posterior mean on the nominal building), the robust design "
                                   "(posterior mean over the [ensemble] building draws), Den Hartog and the "
                                   "literature TMD, under the model's record and the FEMA P695 far-field 'a' "
                                   "components: detuning curves against a story-stiffness multiplier 0.7-1.3 and "
                                   "the probability over the building's uncertainty that each design increases the "
                                   "peak. Writes DIR/index.html with figures and CSVs.")
    p.add_argument("model", nargs="?", default=None, metavar="MODEL.toml",
                   help="model with [structure] and [ensemble] (default: models/paper_10story_uncertain.toml)")
    p.add_argument("--out", metavar="DIR", default=None,
                   help=f"output folder (default: {DEFAULT_OUT}); replaced when the study succeeds (a calibration/ "
                        f"folder in it is kept)")
    p.add_argument("--quick", action="store_true", help="a small scale (short chains, few buildings; not converged)")
    p.add_argument("--iterations", type=int, default=None,
                   help="MH iterations per chain of the one-record posteriors (default 40,000)")
    p.add_argument("--suite-iterations", type=int, default=None,
                   help="MH iterations per chain of the suite posteriors (default 8,000)")
    p.add_argument("--suite-draws", type=int, default=None,
                   help="building draws S of the suite's robust design (default 8)")
    p.add_argument("--mc-draws", type=int, default=None,
                   help="buildings of P(peak grows) for the one-record case (default 400)")
    p.add_argument("--suite-mc-draws", type=int, default=None,
                   help="buildings of P(peak grows) for the suite case (default 48)")
    p.add_argument("--no-suite", action="store_true", help="the model's record only (no FEMA suite case)")
    p.add_argument("--seed", type=int, default=None, help="seed (default: the model's [sampler] seed)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (stage lines still print)")
    p.add_argument("--dpi", type=int, default=90, help="resolution of the PNG figures (default 90)")
    p.set_defaults(func=run)


def _check_out(out: Path, inputs) -> Path:
    """The output-folder rules; a folder that holds only the calibration demonstration (calibration/) is
    accepted (the page is written around it)."""
    from tmd_bayes.commands.report import check_out_dir

    if out.is_dir() and {p.name for p in out.iterdir()} <= {"calibration"}:
        return out
    return check_out_dir(out, inputs=inputs)


def run(args: argparse.Namespace) -> int:
    from tmd_bayes.commands.report import check_dpi
    from tmd_bayes.config import ConfigError, default_model_path, load_model
    from tmd_bayes.inference.runfile import check_seed
    from tmd_bayes.report.html import shown_path
    from tmd_bayes.workflows.uncertain import (DEFAULT_MODEL, DESIGN_HEADER, UncertainSettings, design_rows,
                                               run_uncertain, settings_replace)

    for opt, lo in (("iterations", 20), ("suite_iterations", 20), ("suite_draws", 1), ("mc_draws", 2),
                    ("suite_mc_draws", 2)):
        v = getattr(args, opt)
        if v is not None and v < lo:
            raise UsageError(f"--{opt.replace('_', '-')} {v}: must be >= {lo}")
    check_seed(args.seed)
    check_dpi(args.dpi)
    path = args.model or Path(default_model_path()).parent / DEFAULT_MODEL
    model = load_model(path)
    if "ensemble" not in model.extra:
        raise ConfigError(f"{model.path}: tmd-bayes uncertain needs [structure] and [ensemble] (the uncertain "
                          f"building and its draws)")
    if model.is_suite:
        raise ConfigError(f"{model.path}: [record] must name one record (the suite case is added by the command)")
    if args.out is None:
        Path(DEFAULT_OUT).parent.mkdir(parents=True, exist_ok=True)
    out = _check_out(Path(args.out or DEFAULT_OUT), model.input_files())
    seed = args.seed if args.seed is not None else model.sampler.seed
    base = UncertainSettings.quick_scale(seed=seed) if args.quick else UncertainSettings(seed=seed)
    s = settings_replace(base, iterations=args.iterations, suite_iterations=args.suite_iterations,
                         suite_draws=args.suite_draws, mc_draws=args.mc_draws, suite_mc_draws=args.suite_mc_draws,
                         suite=False if args.no_suite else None)
    cmd = ("tmd-bayes uncertain " + " ".join(shlex.quote(shown_path(a) if Path(a).is_absolute() else a)
                                            for a in sys.argv[2:])).strip() if len(sys.argv) > 1 else ""
    index, res = run_uncertain(path, out, settings=s, progress=not args.no_progress, dpi=args.dpi, command=cmd)
    from tmd_bayes.workflows.uncertain import gate_lines

    for line in gate_lines(res):
        print(line)
    for c in res.cases:
        print(f"{c.label}:")
        rows = design_rows(c)
        w = [max(len(str(h)), *(len(f"{r[i]:.4g}" if isinstance(r[i], float) else str(r[i])) for r in rows))
             for i, h in enumerate(DESIGN_HEADER)]
        print("  ".join(str(h).ljust(w[i]) for i, h in enumerate(DESIGN_HEADER)))
        for r in rows:
            print("  ".join((f"{v:.4g}" if isinstance(v, float) else str(v)).ljust(w[i]) for i, v in enumerate(r)))
    print(f"wrote {index} ({res.seconds:.0f} s)")
    return 0
