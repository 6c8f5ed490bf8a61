"""``tmd-bayes sample``: sample the TMD posterior (hand-written MH by default, or a PyMC sampler),
print the ArviZ summary, acceptance, fault counts, the mode-bin pick and the response reduction."""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys

import numpy as np

from tmd_bayes.errors import UsageError
from tmd_bayes.inference.runfile import check_seed
from tmd_bayes.inference.params import NUTS_INITS, PARAM_UNITS
from tmd_bayes.workflows.sampling import (SAMPLERS, SamplePlan, SampleRequest, convergence_warning,  # noqa: F401
                                          run_sample, summarise)
SUMMARY_COLUMNS = ["mean", "sd", "hdi_3%", "hdi_97%", "mcse_mean", "mcse_sd", "ess_bulk", "ess_tail", "r_hat"]


def register(sub):
    p = sub.add_parser("sample", help="sample the TMD parameters' posterior (Metropolis-Hastings or PyMC)",
                       description="Bayesian TMD design: sample θ = (m_d, k_d, c_d) given the model's priors and "
                                   "the top-floor misfit likelihood; print the ArviZ summary, acceptance, fault "
                                   "counts, the 3-D mode-bin pick and its peak/RMS reduction.")
    p.add_argument("model", nargs="?", default=None, metavar="MODEL.toml",
                   help="model file (default: models/paper_10story.toml)")
    p.add_argument("--sampler", choices=SAMPLERS, default="mh",
                   help="mh = the hand-written Metropolis-Hastings (default); the others run PyMC (nutpie: nutpie's compiled "
                        "NUTS on the PyMC model, an optional install)")
    p.add_argument("--chains", type=int, help="chains (default: [sampler] chains)")
    p.add_argument("--iterations", type=int, help="MH iterations per chain, burn-in included (default: [sampler])")
    p.add_argument("--burn", type=float, help="MH burn-in fraction in [0, 1) (default: [sampler] burn)")
    p.add_argument("--thin", type=int, help="MH: keep every N-th draw after burn-in (default: [sampler] thin)")
    p.add_argument("--seed", type=int, help="seed; chain k uses SeedSequence(seed).spawn(chains)[k]")
    p.add_argument("--out", metavar="RUN.nc", help="save the run (ArviZ InferenceData, netCDF); MH runs are "
                                                "checkpointed there periodically and on Ctrl-C/SIGTERM")
    p.add_argument("--adapt", action="store_true", default=None,
                   help="MH: adapt the proposal covariance during burn-in (frozen afterwards)")
    p.add_argument("--prior-only-acceptance", action="store_true",
                   help="MH: accept on the prior ratio alone, as the paper's listing does (its p_factor cancels)")
    p.add_argument("--keep-accepted-only", action="store_true",
                   help="MH: store accepted states only, as the paper's listing does (biased; for comparison)")
    p.add_argument("--init", choices=("paper", "prior", "dispersed", *NUTS_INITS), default=None,
                   help="MH: where the chains start: paper = all at [sampler] initial (Table I), prior = each at its "
                        "own seeded prior draw, dispersed = spread over the prior, one stratum of every parameter per "
                        "chain (default: dispersed with more than one chain, else paper). NUTS: PyMC's "
                        "initialisation (" + ", ".join(NUTS_INITS) + "; default: start at [sampler] initial; "
                        "config key [pymc] init)")
    p.add_argument("--target-accept", type=float, default=None, metavar="P",
                   help="NUTS: target acceptance of the step-size adaptation in (0, 1) (PyMC's default 0.8; raise it, "
                        "e.g. to 0.95, when there are divergences; config key [pymc] target_accept)")
    p.add_argument("--max-treedepth", type=int, default=None, metavar="N",
                   help="NUTS: largest tree depth (PyMC's default 10; config key [pymc] max_treedepth)")
    p.add_argument("--bins", type=int, help="bins per parameter for the mode-bin pick (default: [sampler] bins)")
    p.add_argument("--processes", type=int, help="worker processes (default: min(chains, CPUs))")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="MH: run the chains as tasks on a running Dask scheduler (tcp://HOST:PORT), in rounds of "
                        "--checkpoint-seconds; the result is the same as a local run")
    p.add_argument("--timeout", type=float, default=None, metavar="SECONDS",
                   help="with --scheduler: how long to wait for the scheduler to answer and for a usable worker "
                        "(none there, all lost, or restarting in a loop) before giving up with exit status 2, the "
                        "finished rounds kept in --out (default 60)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--draws", type=int, help="PyMC samplers: draws per chain after tuning")
    p.add_argument("--tune", type=int, help="PyMC samplers: tuning steps per chain")
    p.add_argument("--until-converged", action="store_true",
                   help="run again, longer, until the chains pass the convergence gate (R-hat <= 1.01, bulk ESS >= "
                        "400): each round is a new run of the same seed at the length the gate advises (--iterations "
                        "or --draws, and --adapt for MH), up to --budget")
    p.add_argument("--budget", type=int, default=None, metavar="N",
                   help="with --until-converged: the most iterations (MH) or draws (PyMC) per chain a round may use "
                        "(default: 20 x the first run's)")
    p.add_argument("--resume", metavar="RUN.nc",
                   help="MH: continue the interrupted run in RUN.nc (model and settings from the file; the result "
                        "is bit-identical to an uninterrupted run); writes RUN.nc unless --out is given")
    p.add_argument("--checkpoint-every", type=int, default=0, metavar="N",
                   help="MH with --out: also checkpoint every N iterations (default 0: by time only)")
    p.add_argument("--checkpoint-seconds", type=float, default=None, metavar="T",
                   help="MH with --out: checkpoint every T seconds (default 60; 0 = only on SIGINT/SIGTERM)")
    p.set_defaults(func=run)


def _check_args(args):
    def positive(name, v):
        if v is not None and v < 1:
            raise UsageError(f"--{name} {v}: must be >= 1")

    for name in ("chains", "iterations", "thin", "bins", "processes", "draws"):
        positive(name, getattr(args, name))
    if args.tune is not None and args.tune < 0:
        raise UsageError(f"--tune {args.tune}: must be >= 0")
    if args.burn is not None and not 0.0 <= args.burn < 1.0:
        raise UsageError(f"--burn {args.burn:g}: must be a fraction in [0, 1)")
    check_seed(args.seed)
    if args.checkpoint_every < 0:
        raise UsageError(f"--checkpoint-every {args.checkpoint_every}: must be >= 0")
    if args.checkpoint_seconds is not None and not args.checkpoint_seconds >= 0:
        raise UsageError(f"--checkpoint-seconds {args.checkpoint_seconds:g}: must be >= 0")
    if args.scheduler:  # a malformed address is refused before anything is read or written
        from tmd_bayes.workflows.cluster import check_scheduler_address

        check_scheduler_address(args.scheduler)
    if args.scheduler and args.processes is not None:
        raise UsageError("--processes applies to local runs; with --scheduler the cluster's workers run the chains")
    if args.timeout is not None and not args.scheduler:
        raise UsageError("--timeout applies to --scheduler (the waits on a Dask cluster)")
    if args.timeout is not None and not args.timeout > 0:
        raise UsageError(f"--timeout {args.timeout:g}: must be > 0 seconds")
    from tmd_bayes.config import ConfigError, check_nuts_setting

    for name in ("target_accept", "max_treedepth"):
        v = getattr(args, name)
        if v is not None:
            if args.sampler not in ("nuts", "nutpie"):
                raise UsageError(f"--{name.replace('_', '-')} applies to --sampler nuts or nutpie only")
            try:
                check_nuts_setting(name, v, f"--{name.replace('_', '-')}")
            except ConfigError as e:
                raise UsageError(str(e).replace(" = ", " ", 1)) from None
    if args.init in NUTS_INITS and args.sampler != "nuts":
        raise UsageError(f"--init {args.init}: a NUTS initialisation; with --sampler {args.sampler} use --init "
                         f"paper, prior or dispersed" if args.sampler == "mh" else
                         f"--init {args.init}: applies to --sampler nuts only")
    if args.sampler == "nuts" and args.init is not None and args.init not in NUTS_INITS:
        raise UsageError(f"--init {args.init}: an MH start; NUTS takes --init {', '.join(NUTS_INITS)}")
    if args.sampler == "mh":
        for name in ("draws", "tune"):
            if getattr(args, name) is not None:
                raise UsageError(f"--{name} applies to the PyMC samplers; for mh use --iterations and --burn")
    else:
        for name in ("iterations", "burn", "thin"):
            if getattr(args, name) is not None:
                raise UsageError(f"--{name} applies to --sampler mh; for {args.sampler} use --draws and --tune")
        for flag in ("adapt", "prior_only_acceptance", "keep_accepted_only", "resume", "checkpoint_seconds",
                     *(("init",) if args.sampler != "nuts" else ()), "scheduler"):
            if getattr(args, flag):
                raise UsageError(f"--{flag.replace('_', '-')} applies to --sampler mh only")
        if args.checkpoint_every:
            raise UsageError("--checkpoint-every applies to --sampler mh only")


def _fmt(v, width=10):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return f"{'nan':>{width}}"
    a = abs(v)
    if a != 0 and (a < 1e-3 or a >= 1e5):
        return f"{v:>{width}.3e}"
    return f"{v:>{width}.4f}"


def print_summary(df):
    """The ArviZ summary table (mean, sd, 94 % HDI, MCSE, ESS, R-hat) of m_d, k_d, c_d."""
    cols = [c for c in SUMMARY_COLUMNS if c in df.columns]
    w = max([5] + [len(str(n)) for n in df.index])  # 5: m_d, k_d, c_d; longer names of several dampers
    print(f"{'':{w}}" + "".join(f"{c:>10}" for c in cols))
    for name, row in df.iterrows():
        cells = []
        for c in cols:
            v = float(row[c])
            cells.append(f"{v:>10.0f}" if c.startswith("ess") and math.isfinite(v) else
                         f"{v:>10.3f}" if c == "r_hat" else _fmt(v))
        print(f"{name:<{w}}" + "".join(cells))


def print_sampler_stats(idata):
    """Acceptance per chain and fault counts."""
    ss = idata.sample_stats if "sample_stats" in idata.groups() else None
    a = idata.posterior.attrs
    meaning = a.get("accepted_meaning", "")
    if ss is not None and "accepted" in ss and a.get("sampler", "mh") in ("mh", "metropolis", "demetropolisz"):
        acc = np.asarray(ss["accepted"].values, dtype=float).mean(axis=1)
        print("acceptance rate per chain (kept draws): " + ", ".join(f"{x:.3f}" for x in acc))
        if "acceptance_rate" in a:
            print("acceptance rate per chain (all iterations): " +
                  ", ".join(f"{x:.3f}" for x in np.atleast_1d(a["acceptance_rate"])))
    elif ss is not None and "acceptance_rate" in ss:
        acc = np.asarray(ss["acceptance_rate"].values, dtype=float).mean(axis=1)
        print("mean acceptance probability per chain: " + ", ".join(f"{x:.3f}" for x in acc))
    elif ss is not None and "accepted" in ss and meaning and a.get("sampler") != "smc":  # SMC: particles, no chain order
        acc = np.asarray(ss["accepted"].values, dtype=float).mean(axis=1)
        print(f"fraction of draws that differ from the previous one ({meaning}): "
              + ", ".join(f"{x:.3f}" for x in acc))
    if ss is not None and "diverging" in ss:
        print(f"divergences: {int(np.asarray(ss['diverging'].values).sum())}")
    counts = {k: a.get(k) for k in ("n_unstable", "n_nonfinite", "n_out_of_support")}
    if any(v is not None for v in counts.values()):
        stroke = f", {int(a['n_stroke_limit'])} over the stroke limit" if a.get("n_stroke_limit") else ""
        print("likelihood evaluations: {} RK4-unstable, {} non-finite, {} out of support{} (all iterations, "
              "burn-in included)".format(*(int(v) if v is not None else "?" for v in counts.values()), stroke))
    if int(a.get("keep_accepted_only", 0)):
        lens = np.atleast_1d(a.get("draws_per_chain", []))
        print(f"keep-accepted-only: accepted states kept per chain {', '.join(str(int(x)) for x in lens)}; "
              f"chains truncated to {int(a.get('draws_common', 0))} draws")


def print_points(ps):
    """Mode-bin pick beside mean, 94 % HDI and the highest-posterior draw."""
    rows = ps.rows()
    print(f"{'':5}" + "".join(f"{lbl:>13}" for lbl, _ in rows) + "  units")
    for k, n in enumerate(ps.names):
        print(f"{n:<5}" + "".join(f"{_fmt(float(v[k]), 13)}" for _, v in rows) + f"  {PARAM_UNITS.get(n, '')}")
    mb = ps.mode
    print(f"mode bin: {mb.count} of {int(mb.counts.sum())} draws ({100 * mb.fraction:.2f} %) in bin "
          f"{tuple(mb.index)} of {'x'.join(str(s) for s in mb.counts.shape)}; bin widths "
          + ", ".join(f"{w:.4g}" for w in mb.widths))


def print_reduction(base, rows):
    """Peak / RMS top-floor displacement and reduction vs no TMD for each pick."""
    record, method, peak0, rms0 = base
    print(f"top floor under {record} ({method}): no TMD peak {peak0:.4f} m, RMS {rms0:.4f} m")
    print(f"{'design':<12} {'m_d':>8} {'k_d':>8} {'c_d':>8} {'peak [m]':>9} {'RMS [m]':>9} {'peak red.':>9} "
          f"{'RMS red.':>9}")
    for label, th, peak, rms in rows:
        head = f"{label:<12} {th[0]:8.4f} {th[1]:8.4f} {th[2]:8.4f}"
        if peak is None:
            print(f"{head} RK4 unstable")
            continue
        print(f"{head} {peak:9.4f} {rms:9.4f} {100 * (1 - peak / peak0):8.1f}% {100 * (1 - rms / rms0):8.1f}%")


def print_suite_reduction(model, ev):
    """Over a suite: the per-design table of ``tmd-bayes simulate`` for the picks."""
    from tmd_bayes.commands.simulate import suite_summary_lines

    suite = model.suite()
    print(f"top floor over {len(suite)} records of {suite.name} ({model.method}): median and 84th percentile "
          f"over the records, reductions vs no TMD")
    for line in suite_summary_lines(ev, model.building.total_mass):
        print(line)


def announce(plan: SamplePlan) -> None:
    """The run's header, printed once everything is checked and before sampling starts."""
    for note in plan.notes:
        print(note)
    if plan.model.method != "rk4":
        print(f"note: [simulation] method = {plan.model.method}: the likelihood runs that method's plain per-step "
              f"loop (the fast path is RK4-only), tens of ms per evaluation")
    path_note = getattr(plan.likelihood, "path_note", "")
    if path_note:
        print(path_note)
    if getattr(plan.likelihood, "is_ensemble", False):
        from tmd_bayes.inference.building_ensemble import ensemble_attrs

        ea = ensemble_attrs(plan.likelihood)
        print(f"uncertain building ([ensemble]): the mean log-likelihood over {ea['ensemble_draws']} fixed building "
              f"draws from {ea['ensemble_source']} (seed {ea['ensemble_seed']}; "
              f"{', '.join(plan.likelihood.structure.names)})")
    if plan.sampler != "mh":
        print(f"PyMC {plan.sampler}: {plan.chains} chain(s), seed {plan.seed}")
        return
    s, ck, lk = plan.settings, plan.checkpoint, plan.likelihood
    opts = [o for o, on in (("adapt", s.adapt), ("prior-only-acceptance", s.prior_only_acceptance),
                            ("keep-accepted-only", s.keep_accepted_only)) if on]
    print(f"Metropolis-Hastings: {plan.chains} chain(s) x {s.iterations} iterations, burn-in {s.burn:g} "
          f"({int(s.burn * s.iterations)}), thin {s.thin}, seed {plan.seed}" + (f", {', '.join(opts)}" if opts else ""))
    rec = lk.record
    what = (f"suite {rec.name} ({len(rec)} records, {rec.n:,} samples at steps {', '.join(f'{x:g}' for x in rec.steps)}"
            f" s; aggregate {lk.aggregate})" if plan.model.is_suite else
            f"record {rec.name} ({rec.n} samples at {rec.dt:g} s)")
    print(f"model {plan.model.path}; {what}; "
          + (f"objective {lk.objective.describe()}" if not getattr(lk, "is_paper", True) else f"σ_data {lk.sigma:g} m")
          + "; priors: " + "; ".join(f"{n} {d}" for n, d in plan.prior.describe().items()))
    starts = np.atleast_2d(np.asarray(plan.initial, dtype=float))
    how = {"paper": "every chain at [sampler] initial", "prior": "each chain at its own prior draw",
           "dispersed": "spread over the prior (one stratum of each parameter per chain)"}.get(plan.init, plan.init)
    print(f"start (--init {plan.init}): {how}: " + "; ".join(
        "(" + ", ".join(f"{v:.4g}" for v in row) + ")" for row in starts))
    if ck is not None:
        print(f"resuming {ck.path} at iteration " + ", ".join(str(i) for i in ck.iterations_done)
              + f" of {s.iterations}")
    if s.prior_only_acceptance:
        print("note: --prior-only-acceptance reproduces the paper's listing: the likelihood does not steer the "
              "chain, so this samples the prior, not the posterior")
    if s.keep_accepted_only:
        print("note: --keep-accepted-only reproduces the paper's listing: rejected iterations are not stored, "
              "which biases the histogram, the acceptance rate, ESS and R-hat")


def request_from_args(args: argparse.Namespace) -> SampleRequest:
    """The parsed options as the workflow's request (after :func:`_check_args`)."""
    return SampleRequest(**{f.name: getattr(args, f.name) for f in dataclasses.fields(SampleRequest)
                            if f.name != "progress"}, progress=not args.no_progress)


def advice_command(argv=None) -> str:
    """The command the user ran, without the options the gate's advice sets (``--iterations``, ``--draws``,
    ``--adapt``, ``--target-accept``, ``--until-converged``, ``--budget``), absolute paths shown relative."""
    import shlex
    from pathlib import Path

    from tmd_bayes.report.html import shown_path

    argv = list(sys.argv[2:] if argv is None else argv)
    if argv[:1] == ["sample"]:
        argv = argv[1:]
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
            continue
        name = a.split("=", 1)[0]
        if name in ("--iterations", "--draws", "--target-accept", "--budget"):
            skip = "=" not in a
            continue
        if name in ("--adapt", "--until-converged"):
            continue
        out.append(shown_path(a) if not a.startswith("-") and Path(a).is_absolute() else a)
    return " ".join(["tmd-bayes", "sample", *(shlex.quote(a) for a in out)])


def gate_left(gate, df) -> tuple:
    """The convergence warnings a passed ``gate`` leaves in the ArviZ summary ``df`` (a tail ESS below 400):
    what :func:`tmd_bayes.report.compute.warning_topics` names, less what the gate decides on (R-hat, bulk ESS)."""
    if gate is None or not gate.earned or df is None or "ess_tail" not in df:
        return ()
    from tmd_bayes.report.compute import warning_topics

    return tuple(t for t in warning_topics(df) if t.startswith("tail ESS"))


#: what the NOT CONVERGED line of ``tmd-bayes sample`` speaks of (all of it printed below that line)
GATE_WHAT = "the summary, the sampler statistics and the design below"


def print_gate(gate, command: str, left: tuple = ()) -> None:
    """The convergence gate's verdict: what is wrong and what to run (nothing when the run is earned; then
    ``left`` names the convergence warnings the gate does not decide on, e.g. ``("tail ESS of c_d",)``)."""
    if gate is None or gate.earned:
        if gate is not None:
            print("convergence gate: passed (every R-hat <= 1.01, every bulk ESS >= 400, no prior bound deciding)"
                  + (f"; warnings left: {'; '.join(left)} (the HDI bounds are less precise; run longer to "
                     f"clear them)" if left else ""))
        return
    # only the sampling wall time is above this line: the summary, the sampler statistics, the design and its
    # response follow it
    print(gate.headline(GATE_WHAT))
    adv = gate.advice(command)
    if adv:
        print(adv)


def _until_converged(args, result, summary):
    """Rounds of ``--until-converged``: rerun at the gate's advised length while it fails and the budget lasts
    (:func:`tmd_bayes.workflows.sampling.converge_rounds`)."""
    from tmd_bayes.workflows.sampling import converge_rounds

    now = {"args": args, "result": result, "summary": summary}

    def rerun(over):
        a = argparse.Namespace(**{**vars(now["args"]), **over})
        r = run_sample(request_from_args(a), announce=announce)
        now.update(args=a, result=r, summary=None)
        if not r.finished or r.pymc_short:
            return None
        now["summary"] = summarise(r, bins=a.bins)
        return now["summary"].gate

    converge_rounds(summary.gate, args.budget, rerun)
    return now["args"], now["result"], now["summary"]


def run(args: argparse.Namespace) -> int:
    _check_args(args)
    if args.budget is not None and not args.until_converged:
        raise UsageError("--budget applies to --until-converged")
    if args.budget is not None and args.budget < 1:
        raise UsageError(f"--budget {args.budget}: must be >= 1")
    if args.until_converged and args.resume:
        raise UsageError("--until-converged starts new runs; it cannot be combined with --resume")
    peek = None
    if not args.resume:
        from tmd_bayes.config import load_model

        peek = load_model(args.model, dampers_ok=True)
    else:  # a checkpoint of several or placed dampers resumes there
        from tmd_bayes.inference.checkpoint import read_checkpoint
        from tmd_bayes.workflows.sampling_multi import is_multi_checkpoint

        multi = is_multi_checkpoint(read_checkpoint(args.resume))
    if (peek is not None and peek.dampers is not None) or (peek is None and multi):  # [dampers]
        from tmd_bayes.commands.sample_multi import run_multi

        return run_multi(args, peek, print_summary, print_sampler_stats,
                         lambda g, df=None: print_gate(g, advice_command(getattr(args, "argv", None)),
                                                       gate_left(g, df)))
    result = run_sample(request_from_args(args), announce=announce)
    summary = None
    if args.until_converged and result.finished and not result.pymc_short:
        summary = summarise(result, bins=args.bins)
        args, result, summary = _until_converged(args, result, summary)
    plan, out = result.plan, result.plan.out
    if not result.finished:
        from tmd_bayes.workflows.sampling import stopped_text

        print(stopped_text(result.signum, result.iterations_done, plan.settings.iterations, out), file=sys.stderr)
        return 128 + int(result.signum)
    if result.pymc_short:
        got, want = result.pymc_short
        where = f"saved as an incomplete run (complete = 0) to {out}" if out is not None else "nothing saved"
        print(f"tmd-bayes sample: interrupted: PyMC returned {got} of {want} draws per chain; {where}; "
              f"PyMC runs cannot be resumed", file=sys.stderr)
        return 130
    print(f"sampling wall time: {result.wall:.1f} s")
    print()
    summary = summary if summary is not None else summarise(result, bins=args.bins)
    print_gate(summary.gate, advice_command(getattr(args, "argv", None)),  # before any number
               gate_left(summary.gate, summary.summary))
    print_summary(summary.summary)
    if summary.warning and summary.gate is None:  # the gate's verdict above already said it, with the advice
        print(summary.warning)
    print()
    print_sampler_stats(result.idata)
    print()
    print_points(summary.points)
    print()
    if summary.suite_evaluation is not None:
        print_suite_reduction(plan.model, summary.suite_evaluation)
    else:
        print_reduction(summary.base, summary.reductions)
    print()
    if out is not None:
        print(f"wrote {out}")
    else:
        print("(no file written; --out RUN.nc saves the run)")
    return 0
