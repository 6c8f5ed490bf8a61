"""``tmd-bayes robust``: a damper designed for a record suite, against El Centro's design and the classical ones."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from tmd_bayes.errors import UsageError

#: where ``tmd-bayes robust`` writes without --out
DEFAULT_OUT = "reports/fema"


def register(sub):
    p = sub.add_parser("robust", help="robust design over a record suite (FEMA P695 far-field): one HTML report",
                       description="The suite posterior; El Centro's posterior design, the suite's, the literature "
                                   "TMD, H2 and Den Hartog on every record (box plots, record-by-record table); a "
                                   "cross-validation (design on the 'a' components, evaluate on 'b'); arviz.loo over "
                                   "the records. A [dampers] suite model (dampers on fixed floors): the K-damper "
                                   "posteriors, the model's designs of the set, the classical MTMD rule and one "
                                   "damper of the same total mass (H2, Den Hartog). Writes "
                                   "DIR/index.html with figures and CSVs.")
    p.add_argument("model", nargs="?", default=None, metavar="MODEL.toml",
                   help="suite model file (default: models/fema_farfield.toml)")
    p.add_argument("--single", metavar="MODEL.toml", default=None,
                   help="the one-record model whose design is compared (default: models/paper_10story.toml)")
    p.add_argument("--out", metavar="DIR", default=None,
                   help=f"output folder (default: {DEFAULT_OUT}); replaced when the study succeeds")
    p.add_argument("--quick", action="store_true", help="a small scale (1,200 suite iterations per chain)")
    p.add_argument("--iterations", type=int, default=None, help="MH iterations per chain of the suite posteriors")
    p.add_argument("--elcentro-iterations", type=int, default=None,
                   help="MH iterations per chain of El Centro's posterior (default 40,000; --quick 6,000)")
    p.add_argument("--segment", type=float, default=None, metavar="SECONDS",
                   help="cut every record at this time (for trying things out; default whole records)")
    p.add_argument("--seed", type=int, default=None, help="seed (default: the model's [sampler] seed)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (stage lines still print)")
    p.add_argument("--dpi", type=int, default=90, help="resolution of the PNG figures (default 90)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tmd_bayes.commands.report import check_dpi, check_out_dir
    from tmd_bayes.config import default_model_path, load_model
    from tmd_bayes.workflows.robust import design_table, run_robust

    if args.iterations is not None and args.iterations < 20:
        raise UsageError(f"--iterations {args.iterations}: must be >= 20")
    if args.elcentro_iterations is not None and args.elcentro_iterations < 20:
        raise UsageError(f"--elcentro-iterations {args.elcentro_iterations}: must be >= 20")
    if args.segment is not None and not args.segment > 0:
        raise UsageError(f"--segment {args.segment}: must be > 0")
    from tmd_bayes.fileio import require_memory
    from tmd_bayes.inference.runfile import check_seed
    from tmd_bayes.workflows.sampling import BYTES_PER_DRAW_MH

    check_seed(args.seed)
    check_dpi(args.dpi)
    if args.iterations is not None:  # a few suite posteriors are held at once
        require_memory(4 * 2 * args.iterations * BYTES_PER_DRAW_MH, f"--iterations {args.iterations}")
    inputs = load_model(args.model or Path(default_model_path()).parent / "fema_farfield.toml",
                        dampers_ok=True).input_files()
    inputs += load_model(args.single, dampers_ok=True).input_files()
    if args.out is None:
        Path(DEFAULT_OUT).parent.mkdir(parents=True, exist_ok=True)
    out = check_out_dir(Path(args.out or DEFAULT_OUT), inputs=inputs)
    from tmd_bayes.report.html import shown_path

    # the command as typed, with any absolute path shown relative (a report never holds this machine's paths)
    cmd = ("tmd-bayes robust " + " ".join(shlex.quote(shown_path(a) if Path(a).is_absolute() else a)
                                          for a in sys.argv[2:])) if len(sys.argv) > 1 else ""
    index, res = run_robust(args.model, out, single_path=args.single, quick=args.quick, seed=args.seed,
                            iterations=args.iterations, segment=args.segment, progress=not args.no_progress,
                            dpi=args.dpi, command=cmd.strip(), elcentro_iterations=args.elcentro_iterations)
    from tmd_bayes.workflows.robust import DESIGN_HEADER, cv_table, CV_HEADER, plain_words

    from tmd_bayes.report.html import fmt

    def table(header, rows):
        w = [max(len(str(h)), *(len(fmt(r[i]) if not isinstance(r[i], str) else r[i]) for r in rows))
             for i, h in enumerate(header)]
        lines = ["  ".join(str(h).rjust(w[i]) if i else str(h).ljust(w[i]) for i, h in enumerate(header))]
        for r in rows:
            cells = [c if isinstance(c, str) else fmt(c) for c in r]
            lines.append("  ".join(c.rjust(w[i]) if i else c.ljust(w[i]) for i, c in enumerate(cells)))
        return lines

    from tmd_bayes.workflows.robust import gate_lines

    for line in gate_lines(res):  # the verdict first: nothing below is a conclusion when it fails
        print(line)
    print(f"robust design over {res.n_records} records of {res.suite_name} (aggregate {res.aggregate}); "
          f"{res.timings['total']:.0f} s")
    for line in table(DESIGN_HEADER, design_table(res)):
        print(line)
    if res.cv:
        print()
        print(f"cross-validation: designed on {res.cv['n_a']} 'a' components, evaluated on {res.cv['n_b']} 'b':")
        for line in table(CV_HEADER, cv_table(res)):
            print(line)
    print()
    for line in plain_words(res):
        print(line)
    print(f"open {index}")
    return 0
