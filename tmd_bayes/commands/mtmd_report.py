"""``tmd-bayes mtmd-report``: 1, 2, 3 and 5 dampers sharing the same total mass, under the FEMA far-field suite and
an uncertain building, and a placement study with the floor-acceleration objective (``reports/mtmd/``)."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from tmd_bayes.errors import UsageError

#: where ``tmd-bayes mtmd-report`` writes without --out
DEFAULT_OUT = "reports/mtmd"


def register(sub):
    p = sub.add_parser("mtmd-report", help="several dampers compared (1, 2, 3, 5 sharing 3 %%): one HTML report",
                       description="Designs of 1, 2, 3 and 5 top-floor dampers sharing 3 %% of the building's mass "
                                   "(the tuned damper, the MH design of the dampers' stiffnesses and dampings where "
                                   "its chains pass the convergence gate, the classical MTMD rule), each on the FEMA "
                                   "P695 far-field suite (median and 84th-percentile reductions), on buildings of "
                                   "uncertain stiffness (probability of making the response worse, detuning curve); "
                                   "and the placement posteriors of one damper and of two dampers on the 20-story "
                                   "model with the floor-acceleration objective. Writes DIR/index.html with figures "
                                   "and CSVs.")
    p.add_argument("model", nargs="?", default=None, metavar="MODEL.toml",
                   help="the building and record (default: models/paper_10story.toml)")
    p.add_argument("--placement-model", metavar="MODEL.toml", default=None,
                   help="the placement study's model (default: models/paper_20story_placement.toml)")
    p.add_argument("--pair-placement-model", metavar="MODEL.toml", default=None,
                   help="the two-damper placement study's model (default: models/paper_20story_two_placement.toml)")
    p.add_argument("--no-placement", action="store_true", help="skip the placement studies")
    p.add_argument("--out", metavar="DIR", default=None,
                   help=f"output folder (default: {DEFAULT_OUT}); replaced when the report succeeds")
    p.add_argument("--quick", action="store_true", help="a small scale (1,500 MH iterations per chain)")
    p.add_argument("--iterations", type=int, default=None,
                   help="MH iterations per chain for K <= 2 (times K/2 beyond; default 12,000)")
    p.add_argument("--seed", type=int, default=None, help="seed (default 20230501)")
    p.add_argument("--dpi", type=int, default=90, help="resolution of the PNG figures (default 90)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tmd_bayes.commands.report import check_dpi, check_out_dir
    from tmd_bayes.config import load_model
    from tmd_bayes.inference.runfile import check_seed
    from tmd_bayes.report.html import shown_path
    from tmd_bayes.workflows.mtmd import (TABLE_HEADER, finding_lines, main_table, placement_lines, run_mtmd,
                                          set_placement_lines)

    if args.iterations is not None and args.iterations < 100:
        raise UsageError(f"--iterations {args.iterations}: must be >= 100")
    check_seed(args.seed)
    check_dpi(args.dpi)
    model = load_model(args.model)
    if model.is_suite:
        raise UsageError(f"{model.path}: names a record suite; mtmd-report needs one building and one record "
                         f"(the FEMA suite is its own stage)")
    inputs = model.input_files()
    if args.placement_model and not args.no_placement:
        inputs += load_model(args.placement_model, dampers_ok=True).input_files()
    if args.pair_placement_model and not args.no_placement:
        pm2 = load_model(args.pair_placement_model, dampers_ok=True)
        if pm2.dampers is None or pm2.dampers.k < 2 or not all(d.candidates for d in pm2.dampers.dampers):
            raise UsageError(f"--pair-placement-model {args.pair_placement_model}: needs two or more dampers, each "
                             f"with candidate floors ([dampers.NAME] floors)")
        inputs += pm2.input_files()
    if args.out is None:
        Path(DEFAULT_OUT).parent.mkdir(parents=True, exist_ok=True)
    out = check_out_dir(Path(args.out or DEFAULT_OUT), inputs=inputs)
    cmd = ("tmd-bayes mtmd-report " + " ".join(shlex.quote(shown_path(a) if Path(a).is_absolute() else a)
                                               for a in sys.argv[2:])) if len(sys.argv) > 1 else ""
    index, res = run_mtmd(args.model, out, quick=args.quick, seed=args.seed, iterations=args.iterations,
                          placement_path=args.placement_model, pair_placement_path=args.pair_placement_model,
                          placement=not args.no_placement, dpi=args.dpi,
                          command=cmd.strip())
    from tmd_bayes.report.html import fmt

    rows = main_table(res)
    cols = [0, 1, 3, 4, 5, 6, 7, 8, 11, 12, 14]
    head = [TABLE_HEADER[i] for i in cols]
    cells = [[c if isinstance(c, str) else fmt(c) for c in (r[i] for i in cols)] for r in rows]
    w = [max(len(h), *(len(c[j]) for c in cells)) for j, h in enumerate(head)]
    print("  ".join(h.ljust(w[j]) for j, h in enumerate(head)))
    for c in cells:
        print("  ".join(x.ljust(w[j]) for j, x in enumerate(c)))
    print()
    for line in finding_lines(res.designs, res.suite_stats, res.worse, res.excluded, res.n_records,
                              res.settings.draws):
        print(line)
    if res.placement is not None:
        for line in placement_lines(res.placement):
            print(line)
    if res.pair_placement is not None:
        for line in set_placement_lines(res.pair_placement):
            print(line)
    print(f"{res.timings['total']:.0f} s; open {index}")
    return 0
