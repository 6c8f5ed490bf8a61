"""``tmd-bayes sample``: sample the TMD posterior (hand-written MH by default, or a PyMC sampler),
print the ArviZ summary, acceptance, fault counts, the mode-bin pick and the response reduction."""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from tmd_bayes.config import ConfigError, PARAM_NAMES, load_model
from tmd_bayes.errors import UsageError
from tmd_bayes.fileio import check_output_path

SAMPLERS = ("mh", "nuts", "demetropolisz", "metropolis", "smc")
SUMMARY_COLUMNS = ["mean", "sd", "hdi_3%", "hdi_97%", "mcse_mean", "mcse_sd", "ess_bulk", "ess_tail", "r_hat"]


def register(sub):
    p = sub.add_parser("sample", help="sample the TMD parameters' posterior (Metropolis-Hastings or PyMC)",
                       description="Bayesian TMD design: sample θ = (m_d, k_d, c_d) given the model's priors and "
                                   "the top-floor misfit likelihood; print the ArviZ summary, acceptance, fault "
                                   "counts, the 3-D mode-bin pick and its peak/RMS reduction.")
    p.add_argument("model", nargs="?", default=None, metavar="MODEL.toml",
                   help="model file (default: models/paper_10story.toml)")
    p.add_argument("--sampler", choices=SAMPLERS, default="mh",
                   help="mh = the hand-written Metropolis-Hastings (default); the others run PyMC")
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
    p.add_argument("--bins", type=int, help="bins per parameter for the mode-bin pick (default: [sampler] bins)")
    p.add_argument("--processes", type=int, help="worker processes (default: min(chains, CPUs))")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--draws", type=int, help="PyMC samplers: draws per chain after tuning")
    p.add_argument("--tune", type=int, help="PyMC samplers: tuning steps per chain")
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
    if args.seed is not None and args.seed < 0:
        raise UsageError(f"--seed {args.seed}: must be >= 0")
    if args.checkpoint_every < 0:
        raise UsageError(f"--checkpoint-every {args.checkpoint_every}: must be >= 0")
    if args.checkpoint_seconds is not None and not args.checkpoint_seconds >= 0:
        raise UsageError(f"--checkpoint-seconds {args.checkpoint_seconds:g}: must be >= 0")
    if args.sampler == "mh":
        for name in ("draws", "tune"):
            if getattr(args, name) is not None:
                raise UsageError(f"--{name} applies to the PyMC samplers; for mh use --iterations and --burn")
    else:
        for name in ("iterations", "burn", "thin"):
            if getattr(args, name) is not None:
                raise UsageError(f"--{name} applies to --sampler mh; for {args.sampler} use --draws and --tune")
        for flag in ("adapt", "prior_only_acceptance", "keep_accepted_only", "resume", "checkpoint_seconds"):
            if getattr(args, flag):
                raise UsageError(f"--{flag.replace('_', '-')} applies to --sampler mh only")
        if args.checkpoint_every:
            raise UsageError("--checkpoint-every applies to --sampler mh only")


def _check_resume(args, ck):
    """Options given beside --resume must agree with the run's own settings."""
    s = ck.settings
    given = {"iterations": (args.iterations, s.iterations), "burn": (args.burn, s.burn), "thin": (args.thin, s.thin),
             "chains": (args.chains, ck.chains), "seed": (args.seed, ck.seed)}
    for name, (v, w) in given.items():
        if v is not None and v != w:
            raise UsageError(f"--resume {ck.path}: --{name} {v:g} differs from the run's {w:g}; a resumed run keeps "
                             f"its settings")
    for flag in ("adapt", "prior_only_acceptance", "keep_accepted_only"):
        if getattr(args, flag) and not getattr(s, flag):
            raise UsageError(f"--resume {ck.path}: --{flag.replace('_', '-')} was not set in the run; a resumed run "
                             f"keeps its settings")


def _resume_model(args, ck):
    """The run's model: MODEL.toml if given, else the file the run was started with; its text must match."""
    from pathlib import Path

    if args.model is not None:
        path = Path(args.model)
    else:
        path = Path(ck.model_path_abs or ck.attrs.get("model_path", ""))
        if not path.is_file():
            raise UsageError(f"{ck.path}: the run's model file {path} is missing; give it as MODEL.toml")
    model = load_model(path)
    if model.text != ck.attrs.get("model_toml"):
        raise UsageError(f"{ck.path}: model file {path} differs from the one the run started with (model_toml in "
                         f"the run file); restore it or start a new run")
    return model


def _check_initial(model, likelihood, prior, initial):
    """Fail before sampling when the starting point cannot start a chain."""
    where = f"{model.path}: [sampler] initial = {{m_d = {initial[0]:g}, k_d = {initial[1]:g}, c_d = {initial[2]:g}}}"
    if not prior.logpdf(np.asarray(initial, float)) > -math.inf:
        raise ConfigError(f"{where}: outside the prior's support")
    from tmd_bayes.inference.likelihood import STATUS_NAMES, STATUS_OK, STATUS_STROKE

    _, st = likelihood.evaluate(np.asarray(initial, float))
    if st == STATUS_STROKE:
        limit = likelihood.objective.stroke_limit
        raise ConfigError(f"{where}: peak damper stroke {likelihood.peak_stroke(np.asarray(initial, float)):.4g} m "
                          f"there exceeds [likelihood] stroke_limit_m = {limit:g}; pick a starting point within it")
    if st != STATUS_OK:
        raise ConfigError(f"{where}: {STATUS_NAMES.get(int(st), st)} there; pick another starting point")


def _pymc_short(idata, sampler):
    """(got, wanted) draws per chain when PyMC stopped early (it returns what it has on Ctrl-C), else None;
    sets attrs ``complete`` (0/1) on the posterior and sample_stats groups."""
    if sampler in ("mh", "smc") or "draws" not in idata.posterior.attrs:
        return None
    got, want = int(idata.posterior.sizes.get("draw", 0)), int(idata.posterior.attrs["draws"])
    for g in ("posterior", "sample_stats"):
        if g in idata.groups():
            idata[g].attrs["complete"] = int(got >= want)
    return (got, want) if got < want else None


def _fmt(v, width=10):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return f"{'nan':>{width}}"
    a = abs(v)
    if a != 0 and (a < 1e-3 or a >= 1e5):
        return f"{v:>{width}.3e}"
    return f"{v:>{width}.4f}"


def print_summary(idata):
    """The ArviZ summary (mean, sd, 94 % HDI, MCSE, ESS, R-hat) of m_d, k_d, c_d."""
    import arviz as az

    df = az.summary(idata, var_names=list(PARAM_NAMES), kind="all", hdi_prob=0.94, round_to="none")
    cols = [c for c in SUMMARY_COLUMNS if c in df.columns]
    print(f"{'':5}" + "".join(f"{c:>10}" for c in cols))
    for name, row in df.iterrows():
        cells = []
        for c in cols:
            v = float(row[c])
            cells.append(f"{v:>10.0f}" if c.startswith("ess") and math.isfinite(v) else
                         f"{v:>10.3f}" if c == "r_hat" else _fmt(v))
        print(f"{name:<5}" + "".join(cells))
    return df


def convergence_warning(df, sampler="mh") -> str:
    """One plain-words line when R-hat > 1.01 or bulk ESS < 400 for any parameter, else ""."""
    rhat = float(df["r_hat"].max()) if "r_hat" in df else float("nan")
    ess = float(df["ess_bulk"].min()) if "ess_bulk" in df else float("nan")
    if (math.isfinite(rhat) and rhat > 1.01) or (math.isfinite(ess) and ess < 400):
        hint = ("the random-walk steps are too small or too large for this posterior: try --adapt, other "
                "[sampler] step values, or more --iterations") if sampler == "mh" else "run longer"
        return (f"warning: not converged (R-hat up to {rhat:.3f}, bulk ESS down to {ess:.0f}); the numbers "
                f"above are not reliable; {hint}")
    return ""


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
    from tmd_bayes.config import PARAM_UNITS

    rows = ps.rows()
    print(f"{'':5}" + "".join(f"{lbl:>13}" for lbl, _ in rows) + "  units")
    for k, n in enumerate(ps.names):
        print(f"{n:<5}" + "".join(f"{_fmt(float(v[k]), 13)}" for _, v in rows) + f"  {PARAM_UNITS.get(n, '')}")
    mb = ps.mode
    print(f"mode bin: {mb.count} of {int(mb.counts.sum())} draws ({100 * mb.fraction:.2f} %) in bin "
          f"{tuple(mb.index)} of {'x'.join(str(s) for s in mb.counts.shape)}; bin widths "
          + ", ".join(f"{w:.4g}" for w in mb.widths))


def print_reduction(model, picks):
    """Peak / RMS top-floor displacement and reduction vs no TMD for each (label, θ)."""
    from tmd_bayes.physics.simulate import simulate

    record = model.record()
    base = simulate(model.building, None, record, method=model.method, substeps=model.substeps)
    print(f"top floor under {record.name} ({model.method}): no TMD peak {base.peak():.4f} m, RMS {base.rms():.4f} m")
    print(f"{'design':<12} {'m_d':>8} {'k_d':>8} {'c_d':>8} {'peak [m]':>9} {'RMS [m]':>9} {'peak red.':>9} "
          f"{'RMS red.':>9}")
    for label, th in picks:
        r = simulate(model.building, model.tmd(tuple(float(x) for x in th)), record, method=model.method,
                     substeps=model.substeps)
        head = f"{label:<12} {th[0]:8.4f} {th[1]:8.4f} {th[2]:8.4f}"
        if not r.stable:
            print(f"{head} RK4 unstable")
            continue
        print(f"{head} {r.peak():9.4f} {r.rms():9.4f} {100 * (1 - r.peak() / base.peak()):8.1f}% "
              f"{100 * (1 - r.rms() / base.rms()):8.1f}%")


def run(args: argparse.Namespace) -> int:
    _check_args(args)
    ck = None
    if args.resume:
        from tmd_bayes.inference.checkpoint import read_checkpoint

        ck = read_checkpoint(args.resume)
        _check_resume(args, ck)
        model = _resume_model(args, ck)
        out = check_output_path(args.out or args.resume, "--out")
    else:
        model = load_model(args.model)
        out = check_output_path(args.out, "--out") if args.out else None
        if out is not None:
            from tmd_bayes.inference.checkpoint import holds_checkpoint

            if holds_checkpoint(out):
                raise UsageError(f"--out {out}: holds an interrupted run; continue it with --resume {out}, or remove "
                                 f"the file to start over")
    bins = args.bins if args.bins is not None else getattr(model.sampler, "bins", 20)
    chains = args.chains if args.chains is not None else model.sampler.chains
    seed = args.seed if args.seed is not None else model.sampler.seed
    t0 = time.perf_counter()
    if args.sampler == "mh":
        from tmd_bayes.inference.checkpoint import DEFAULT_CHECKPOINT_SECONDS, sample_mh_resumable
        from tmd_bayes.inference.likelihood import Likelihood
        from tmd_bayes.inference.mh import MHSettings
        from tmd_bayes.inference.priors import JointPrior

        if ck is not None:
            settings, chains, seed, initial = ck.settings, ck.chains, ck.seed, ck.initial
        else:
            initial = model.sampler.initial
            try:
                settings = MHSettings(
                    iterations=model.sampler.iterations if args.iterations is None else args.iterations,
                    burn=model.sampler.burn if args.burn is None else args.burn,
                    thin=model.sampler.thin if args.thin is None else args.thin, step=model.sampler.step,
                    adapt=model.sampler.adapt if args.adapt is None else True,
                    prior_only_acceptance=args.prior_only_acceptance, keep_accepted_only=args.keep_accepted_only)
            except ValueError as e:
                raise UsageError(f"sampler settings: {e}") from None
        adapt, burn, iterations, thin = settings.adapt, settings.burn, settings.iterations, settings.thin
        likelihood = Likelihood.from_model(model)
        if ck is not None and ck.attrs.get("record_sha256") and ck.attrs["record_sha256"] != likelihood.record.sha256:
            raise UsageError(f"{ck.path}: the record {likelihood.record.source} differs from the one the run started "
                             f"with (record_sha256); restore it or start a new run")
        prior = JointPrior.from_config(model.priors)
        _check_initial(model, likelihood, prior, initial)
        opts = [o for o, on in (("adapt", adapt), ("prior-only-acceptance", settings.prior_only_acceptance),
                                ("keep-accepted-only", settings.keep_accepted_only)) if on]
        print(f"Metropolis-Hastings: {chains} chain(s) x {iterations} iterations, burn-in {burn:g} "
              f"({int(burn * iterations)}), thin {thin}, seed {seed}" + (f", {', '.join(opts)}" if opts else ""))
        print(f"model {model.path}; record {likelihood.record.name} ({likelihood.record.n} samples at "
              f"{likelihood.record.dt:g} s); "
              + (f"σ_data {likelihood.sigma:g} m" if likelihood.is_paper else
                 f"objective {likelihood.objective.describe()}") + "; priors: "
              + "; ".join(f"{n} {d}" for n, d in prior.describe().items()))
        if ck is not None:
            print(f"resuming {ck.path} at iteration " + ", ".join(str(i) for i in ck.iterations_done)
                  + f" of {iterations}")
        if settings.prior_only_acceptance:
            print("note: --prior-only-acceptance reproduces the paper's listing: the likelihood does not steer the "
                  "chain, so this samples the prior, not the posterior")
        if settings.keep_accepted_only:
            print("note: --keep-accepted-only reproduces the paper's listing: rejected iterations are not stored, "
                  "which biases the histogram, the acceptance rate, ESS and R-hat")
        seconds = DEFAULT_CHECKPOINT_SECONDS if args.checkpoint_seconds is None else args.checkpoint_seconds
        outcome = sample_mh_resumable(model, likelihood, prior, settings, seed=seed, chains=chains, initial=initial,
                                      out=out, start=ck, processes=args.processes, progress=not args.no_progress,
                                      checkpoint_every=args.checkpoint_every, checkpoint_seconds=seconds)
        if not outcome.finished:
            import signal
            import sys

            name = signal.Signals(outcome.signum).name
            where = ", ".join(str(i) for i in outcome.iterations_done)
            if out is not None:
                msg = (f"checkpoint written to {out}; continue with: tmd-bayes sample --resume {out}")
            else:
                msg = "nothing saved (no --out RUN.nc)"
            print(f"tmd-bayes sample: {name}: stopped at iteration {where} of {iterations}; {msg}", file=sys.stderr)
            return 128 + int(outcome.signum)
        idata = outcome.idata
    else:
        try:
            from tmd_bayes.inference.pymc_run import sample_pymc
        except ImportError:
            raise UsageError(f"--sampler {args.sampler}: the PyMC samplers are not installed in this build") from None
        from tmd_bayes.inference.likelihood import Likelihood
        from tmd_bayes.inference.priors import JointPrior

        if args.sampler != "smc":  # SMC starts from prior draws, the others from [sampler] initial
            _check_initial(model, Likelihood.from_model(model), JointPrior.from_config(model.priors),
                           model.sampler.initial)
        print(f"PyMC {args.sampler}: {chains} chain(s), seed {seed}")
        idata = sample_pymc(model, sampler=args.sampler, chains=chains, draws=args.draws, tune=args.tune, seed=seed,
                            cores=args.processes, progress=not args.no_progress)
    wall = time.perf_counter() - t0
    short = _pymc_short(idata, args.sampler)
    if out is not None:  # saved first: an interrupt while summarising must not lose the finished run
        from tmd_bayes.inference.runfile import save_run

        idata.posterior.attrs["wall_time_s"] = float(wall)
        save_run(idata, out)
    if short:
        import sys

        where = f"saved as an incomplete run (complete = 0) to {out}" if out is not None else "nothing saved"
        print(f"tmd-bayes sample: interrupted: PyMC returned {short[0]} of {short[1]} draws per chain; {where}; "
              f"PyMC runs cannot be resumed", file=sys.stderr)
        return 130
    print(f"sampling wall time: {wall:.1f} s")
    print()
    df = print_summary(idata)
    warn = convergence_warning(df, args.sampler)
    if warn:
        print(warn)
    print()
    print_sampler_stats(idata)
    print()
    from tmd_bayes.inference.modebin import point_summaries

    ps = point_summaries(idata, bins=bins)
    print_points(ps)
    print()
    picks = [("mode bin", ps.mode.center), ("mean", ps.mean), ("max lp draw", ps.max_lp)]
    if "paper" in model.cases:
        picks.append(("paper", np.array(model.cases["paper"].theta)))
    picks = [(lbl, th) for lbl, th in picks if np.all(np.isfinite(th)) and np.all(np.asarray(th) > 0)]
    print_reduction(model, picks)
    print()
    if out is not None:
        print(f"wrote {out}")
    else:
        print("(no file written; --out RUN.nc saves the run)")
    return 0
