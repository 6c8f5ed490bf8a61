"""``tmd-bayes study STUDY.toml --out DIR``: every case of a study as a Dask task; ``DIR/study.nc``, ``DIR/index.html``."""

from __future__ import annotations

import argparse
import math
import signal
import sys

from tmd_bayes.errors import UsageError


def register(sub):
    p = sub.add_parser("study", help="run a study (cases = a model file across axes) on Dask; study.nc + index.html",
                       description="Run every case of a study file (a model file, overrides, and axes of dotted "
                                   "keys) as one Dask task each, on a local cluster or an existing one; write "
                                   "DIR/cases/<case-id>.nc, DIR/study.nc and DIR/index.html. Finished cases are "
                                   "not run again.")
    p.add_argument("study", metavar="STUDY.toml", help="study file (see models/study_heights.toml)")
    p.add_argument("--out", required=True, metavar="DIR", help="study folder (created; cases/ inside)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="a running Dask scheduler, tcp://HOST:PORT (default: a LocalCluster on this machine)")
    p.add_argument("--workers", type=int, metavar="N",
                   help="LocalCluster worker processes (default: min(cases to run, CPUs))")
    p.add_argument("--resume", action="store_true",
                   help="continue the study in DIR (a plain run into DIR also skips finished cases)")
    p.add_argument("--timeout", type=float, metavar="SECONDS",
                   help="how long to wait for the scheduler to answer and for a usable worker (none there, all lost, "
                        "or restarting in a loop) before giving up, exit status 2 and the finished cases kept "
                        "(default 60)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tmd_bayes.workflows.study import StopSignal, load_study, run_study, stop_on_signals

    if args.workers is not None and args.workers < 1:
        raise UsageError(f"--workers {args.workers}: must be >= 1")
    if args.workers is not None and args.scheduler:
        raise UsageError("--workers applies to the local cluster; an existing cluster has its own workers")
    if args.timeout is not None and not (args.timeout > 0 and math.isfinite(args.timeout)):
        raise UsageError(f"--timeout {args.timeout:g}: must be a number of seconds > 0")
    if args.scheduler:  # a malformed address is refused before anything is read or written
        from tmd_bayes.workflows.cluster import check_scheduler_address

        check_scheduler_address(args.scheduler)
    with stop_on_signals():  # SIGTERM and SIGHUP as Ctrl-C, from the first check on
        try:
            study = load_study(args.study)
            outcome = run_study(study, args.out, scheduler=args.scheduler, workers=args.workers, resume=args.resume,
                                progress=not args.no_progress, timeout=args.timeout)
        except StopSignal as e:
            print(f"tmd-bayes study: {signal.Signals(e.signum).name}: interrupted before any case ran", file=sys.stderr)
            return 128 + e.signum
    if outcome.interrupted:
        signum = int(outcome.signum or signal.SIGINT)
        print(f"tmd-bayes study: {signal.Signals(signum).name}: interrupted: "
              f"{len(outcome.skipped) + len(outcome.ran)} of {outcome.n_cases} cases "
              f"finished (in {args.out}/cases); continue with: tmd-bayes study {args.study} --out {args.out} "
              f"--resume", file=sys.stderr)
        return 128 + signum
    print(f"cases: {outcome.n_cases}; ran {len(outcome.ran)}, skipped {len(outcome.skipped)} (finished before), "
          f"failed {len(outcome.failed)}")
    for cid, msg in outcome.failed.items():
        print(f"  failed: {cid}: {msg}")
    return 1 if outcome.failed else 0
