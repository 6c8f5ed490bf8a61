"""``tmd-bayes compare-samplers``: ESS per second of NUTS, DEMetropolisZ and the hand-written MH."""

from __future__ import annotations

from tmd_bayes.workflows.compare_samplers import __doc__ as _doc, add_arguments, run as _run


def register(sub):
    p = sub.add_parser("compare-samplers", help="ESS per second of NUTS, DEMetropolisZ and the hand-written MH",
                       description=_doc.split("\n\n")[0])
    add_arguments(p)
    p.set_defaults(func=run)


def check_sizes(args) -> None:
    """Refuse, before any sampler starts, sizes whose draws or grid cannot fit in memory."""
    from tmd_bayes.errors import UsageError
    from tmd_bayes.fileio import require_memory
    from tmd_bayes.inference.grid import grid_bytes
    from tmd_bayes.inference.runfile import check_seed
    from tmd_bayes.workflows.sampling import BYTES_PER_DRAW_MH, BYTES_PER_DRAW_PYMC

    check_seed(args.seed)
    for name in ("chains", "cores", "draws", "demz_draws"):
        if getattr(args, name) < 1:
            raise UsageError(f"--{name.replace('_', '-')} {getattr(args, name)}: must be >= 1")
    for name in ("tune", "demz_tune"):
        if getattr(args, name) < 0:
            raise UsageError(f"--{name.replace('_', '-')} {getattr(args, name)}: must be >= 0")
    require_memory(args.chains * (args.draws + args.tune) * BYTES_PER_DRAW_PYMC, f"--draws {args.draws}")
    require_memory(args.chains * (args.demz_draws + args.demz_tune) * BYTES_PER_DRAW_PYMC,
                   f"--demz-draws {args.demz_draws}")
    if args.mh_iterations is not None:
        require_memory(args.chains * args.mh_iterations * BYTES_PER_DRAW_MH, f"--mh-iterations {args.mh_iterations}")
    if args.grid:
        require_memory(grid_bytes(args.grid), f"--grid {args.grid}")


def run(args) -> int:
    check_sizes(args)
    return _run(args)
