"""One sampling run, from validated settings to a saved run and its summary data.

``tmd-bayes sample`` parses its options into a :class:`SampleRequest` and calls :func:`run_sample` once;
everything between — loading the model (or rebuilding it from an interrupted run), the resume checks,
the starting-point check, the Metropolis-Hastings or PyMC run with its checkpoints, saving the run file
— happens here, and :func:`summarise` computes what the command prints (ArviZ summary, the mode-bin
pick beside mean / HDI / max-lp draw, the response each pick gives). The command only formats.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from tmd_bayes.config import ConfigError, ModelConfig, load_model, model_from_text
from tmd_bayes.errors import UsageError
from tmd_bayes.fileio import RUN, check_output_path, require_memory
from tmd_bayes.inference.params import PARAM_NAMES

__all__ = ["SAMPLERS", "SampleRequest", "SamplePlan", "SampleResult", "SampleSummary", "run_sample", "summarise",
           "convergence_warning", "converge_rounds", "stopped_text"]

SAMPLERS = ("mh", "nuts", "demetropolisz", "metropolis", "smc", "nutpie")


@dataclass(frozen=True)
class SampleRequest:
    """What a user asked for; None means "the model file's value"."""

    model: str | None = None
    sampler: str = "mh"
    chains: int | None = None
    iterations: int | None = None
    burn: float | None = None
    thin: int | None = None
    seed: int | None = None
    out: str | None = None
    adapt: bool | None = None
    prior_only_acceptance: bool = False
    keep_accepted_only: bool = False
    bins: int | None = None
    processes: int | None = None
    progress: bool = True
    draws: int | None = None
    tune: int | None = None
    resume: str | None = None
    checkpoint_every: int = 0
    checkpoint_seconds: float | None = None
    scheduler: str | None = None          # tcp://HOST:PORT: MH chains (in rounds) as Dask tasks there
    timeout: float | None = None          # with scheduler: the bounded waits (None: cluster.DEFAULT_TIMEOUT)
    init: str | None = None          # paper | prior | dispersed (MH); None: dispersed with > 1 chain, else paper;
    #                                  NUTS: PyMC's init method (params.NUTS_INITS)
    target_accept: float | None = None   # NUTS (None: [pymc] target_accept, else PyMC's 0.8)
    max_treedepth: int | None = None     # NUTS (None: [pymc] max_treedepth, else 10)


@dataclass
class SamplePlan:
    """The resolved run, known before sampling starts (what :func:`run_sample` announces)."""

    model: ModelConfig
    sampler: str
    chains: int
    seed: int
    out: Path | None
    settings: object = None          # MHSettings for mh
    likelihood: object = None
    prior: object = None
    initial: tuple = ()             # one start (d,) for every chain, or one per chain (chains, d)
    init: str = "paper"              # how the starts were chosen
    checkpoint: object = None        # the Checkpoint being resumed
    notes: list = field(default_factory=list)   # lines the command prints before sampling (e.g. model rebuilt)


@dataclass
class SampleResult:
    """A finished (or stopped) run."""

    plan: SamplePlan
    idata: object = None
    wall: float = 0.0
    finished: bool = True
    signum: int | None = None            # the signal that stopped an MH run
    iterations_done: tuple = ()
    pymc_short: tuple | None = None      # (got, wanted) draws per chain when PyMC stopped early


@dataclass
class SampleSummary:
    """What ``tmd-bayes sample`` prints after a finished run."""

    summary: object                      # arviz.summary DataFrame
    warning: str
    points: object                       # modebin.PointSummaries
    base: tuple                          # (record name, method, no-TMD peak, no-TMD RMS)
    reductions: list = field(default_factory=list)   # (label, θ, peak, rms) with peak None when unstable
    suite_evaluation: object = None      # design.robust.SuiteEvaluation of the picks, for a suite model
    gate: object = None                  # inference.gate.Gate of the run


# ------------------------------------------------------------------------------------------- checks
def _check_resume(req: SampleRequest, ck) -> None:
    """Options given beside --resume must agree with the run's own settings."""
    s = ck.settings
    given = {"iterations": (req.iterations, s.iterations), "burn": (req.burn, s.burn), "thin": (req.thin, s.thin),
             "chains": (req.chains, ck.chains), "seed": (req.seed, ck.seed)}
    for name, (v, w) in given.items():
        if v is not None and v != w:
            raise UsageError(f"--resume {ck.path}: --{name} {v:g} differs from the run's {w:g}; a resumed run keeps "
                             f"its settings")
    run_init = str(ck.attrs.get("init", "paper"))
    if req.init is not None and req.init != run_init:
        raise UsageError(f"--resume {ck.path}: --init {req.init} differs from the run's {run_init}; a resumed run "
                         f"keeps its settings")
    for flag in ("adapt", "prior_only_acceptance", "keep_accepted_only"):
        if getattr(req, flag) and not getattr(s, flag):
            raise UsageError(f"--resume {ck.path}: --{flag.replace('_', '-')} was not set in the run; a resumed run "
                             f"keeps its settings")


def _resume_model(req: SampleRequest, ck, *, dampers_ok: bool = False) -> tuple[ModelConfig, list[str]]:
    """The run's model and what to tell the user about it.

    MODEL.toml if given, else the file the run was started with; its text must equal the text stored in
    the run (attrs ``model_toml``). When that file is gone, the model is rebuilt from the stored text (a
    relative record path still resolves beside the original path) and a note says so. ``dampers_ok``: a model
    with several or placed dampers is accepted (:mod:`tmd_bayes.workflows.sampling_multi`).
    """
    stored = ck.attrs.get("model_toml")
    if req.model is not None:
        path = Path(req.model)
    else:
        path = Path(ck.model_path_abs or ck.attrs.get("model_path", ""))
        if not path.is_file():
            if not stored:
                raise UsageError(f"{ck.path}: the run's model file {path} is missing and the run stores no model "
                                 f"text; give it as MODEL.toml")
            model = model_from_text(str(stored), path, dampers_ok=dampers_ok)
            return model, [f"note: the run's model file {path} is gone; the model was rebuilt from the text stored "
                           f"in {ck.path} (model_toml)"]
    model = load_model(path, dampers_ok=dampers_ok)
    if model.text != stored:
        raise UsageError(f"{ck.path}: model file {path} differs from the one the run started with (model_toml in "
                         f"the run file); restore it or start a new run")
    return model, []


#: bytes held per kept draw per chain at the peak (store, result copy, InferenceData, the file in memory)
BYTES_PER_DRAW_MH = 5 * 42
#: the same for PyMC (its trace holds more statistics per draw)
BYTES_PER_DRAW_PYMC = 600
#: resident memory of one worker process (numpy, numba kernels, the record)
BYTES_PER_PROCESS = 150e6


def check_sizes(plan: SamplePlan, req: SampleRequest) -> None:
    """Refuse, before any work, a run whose stored draws or worker processes cannot fit in memory."""
    where = (lambda opt, key, v: f"--{opt} {v}" if getattr(req, opt.replace("-", "_"), None) is not None
             else f"{plan.model.path}: [sampler] {key} = {v}")
    if plan.sampler == "mh":
        s = plan.settings
        per = s.n_keep if not s.keep_accepted_only else s.iterations - s.n_burn
        require_memory(plan.chains * per * BYTES_PER_DRAW_MH,
                       f"{where('iterations', 'iterations', s.iterations)} ({plan.chains} chains x {per:,} kept draws)")
    else:
        pm = plan.model.extra.get("pymc", {})
        draws = req.draws if req.draws is not None else pm.get("draws", 1000)
        tune = req.tune if req.tune is not None else pm.get("tune", 1000)
        require_memory(plan.chains * (draws + tune) * BYTES_PER_DRAW_PYMC,
                       f"--draws {draws} ({plan.chains} chains x {draws + tune:,} draws and tuning steps)")
    if req.processes is not None:
        n = min(req.processes, plan.chains)
        require_memory(n * BYTES_PER_PROCESS, f"--processes {req.processes} ({n} worker processes)")
    bins = req.bins if req.bins is not None else plan.model.sampler.bins
    from tmd_bayes.inference.modebin import histogram_bytes

    require_memory(histogram_bytes(bins), f"--bins {bins}" if req.bins is not None else
                   f"{plan.model.path}: [sampler] bins = {bins}")


def check_initial(model, likelihood, prior, initial) -> None:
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


# ------------------------------------------------------------------------------------------- the run
def plan_run(req: SampleRequest, model: ModelConfig | None = None) -> SamplePlan:
    """Load and check everything the run needs; nothing is sampled or written.

    ``model``, if given, is used instead of loading ``req.model`` (a study checks each of its cases, a model text
    with overrides, with the same checks as ``tmd-bayes sample``)."""
    ck = None
    if req.resume:
        from tmd_bayes.inference.checkpoint import read_checkpoint

        ck = read_checkpoint(req.resume)
        _check_resume(req, ck)
        model, notes = _resume_model(req, ck, dampers_ok=True)  # another model's text is refused there
        if model.dampers is not None:
            raise UsageError(f"--resume {ck.path}: the checkpoint is of one damper ({', '.join(ck.names)}), the model "
                             f"{model.path} has several or placed dampers: a run of another model")
        out = check_output_path(req.out or req.resume, "--out", kind=RUN,
                                inputs=[*model.input_files(), req.resume], continues=req.resume)
    else:
        model, notes = (model if model is not None else load_model(req.model)), []
        # a run file replaces only a finished run file (an interrupted one is refused: continue it with --resume)
        out = check_output_path(req.out, "--out", kind=RUN, inputs=model.input_files()) if req.out else None
    chains = req.chains if req.chains is not None else model.sampler.chains
    seed = req.seed if req.seed is not None else model.sampler.seed
    plan = SamplePlan(model=model, sampler=req.sampler, chains=chains, seed=seed, out=out, checkpoint=ck,
                      notes=notes)
    if req.sampler in ("nuts", "nutpie") and model.method != "rk4":
        raise UsageError(f"{model.path}: [simulation] method = {model.method}: NUTS needs the exact gradient, which "
                         f"is of the RK4 recurrence only; use method = rk4 or a gradient-free sampler")
    if model.is_suite:  # load (and check) the suite now, before anything runs
        model.suite(progress=req.progress)
    from tmd_bayes.inference.building_ensemble import likelihood_for_model
    from tmd_bayes.inference.mh import MHSettings
    from tmd_bayes.inference.priors import JointPrior

    if req.sampler != "mh":
        if req.sampler == "smc" and chains < 2:
            where = f"--chains {chains}" if req.chains is not None else f"{model.path}: [sampler] chains = {chains}"
            raise UsageError(f"{where}: SMC needs at least 2 chains for its diagnostics")
        check_sizes(plan, req)
        plan.likelihood = likelihood_for_model(model)  # [ensemble]: the mean over building draws
        if req.sampler != "smc":  # SMC starts from prior draws, the others from [sampler] initial
            check_initial(model, plan.likelihood, JointPrior.from_config(model.priors), model.sampler.initial)
        return plan

    if ck is not None:
        plan.settings, plan.chains, plan.seed, plan.initial = ck.settings, ck.chains, ck.seed, ck.initial
    else:
        plan.initial = model.sampler.initial
        try:
            plan.settings = MHSettings(
                iterations=model.sampler.iterations if req.iterations is None else req.iterations,
                burn=model.sampler.burn if req.burn is None else req.burn,
                thin=model.sampler.thin if req.thin is None else req.thin, step=model.sampler.step,
                adapt=model.sampler.adapt if req.adapt is None else True,
                prior_only_acceptance=req.prior_only_acceptance, keep_accepted_only=req.keep_accepted_only)
        except ValueError as e:
            raise UsageError(f"sampler settings: {e}") from None
    check_sizes(plan, req)
    plan.likelihood = likelihood_for_model(model)  # [ensemble]: the mean over building draws
    if ck is not None and ck.attrs.get("record_sha256") and ck.attrs["record_sha256"] != plan.likelihood.record.sha256:
        raise UsageError(f"{ck.path}: the record {plan.likelihood.record.source} differs from the one the run started "
                         f"with (record_sha256); restore it or start a new run")
    plan.prior = JointPrior.from_config(model.priors)
    if ck is not None:
        from tmd_bayes.inference.checkpoint import verify_checkpoint

        verify_checkpoint(ck, plan.likelihood.evaluate, plan.prior)  # before anything is announced or run
        plan.init = str(ck.attrs.get("init", "paper"))
        if np.asarray(plan.initial).ndim == 1:
            check_initial(model, plan.likelihood, plan.prior, plan.initial)
        return plan
    from tmd_bayes.inference.mh import default_init, initial_points

    plan.init = req.init if req.init is not None else default_init(plan.chains)
    # the model's own start is checked whatever --init says: it is the model file's claim (and PyMC's initvals)
    check_initial(model, plan.likelihood, plan.prior, plan.initial)
    if plan.init != "paper":
        try:
            plan.initial = initial_points(plan.init, plan.prior, plan.likelihood.evaluate, model.sampler.initial,
                                          plan.seed, plan.chains)
        except ValueError as e:
            raise ConfigError(f"{model.path}: [priors]: --init {plan.init}: {e}") from None
    return plan


def stopped_text(signum: int, iterations_done, iterations: int, out) -> str:
    """The one line an MH run stopped by a signal prints on stderr: where it stopped and how to continue."""
    import signal

    name = signal.Signals(signum).name
    where = ", ".join(str(i) for i in iterations_done)
    msg = (f"checkpoint written to {out}; continue with: tmd-bayes sample --resume {out}" if out is not None
           else "nothing saved (no --out RUN.nc)")
    return f"tmd-bayes sample: {name}: stopped at iteration {where} of {iterations}; {msg}"


def run_sample(req: SampleRequest, *, announce: Callable[[SamplePlan], None] | None = None) -> SampleResult:
    """Plan, run and save one sampling run.

    ``announce(plan)`` is called once everything is checked, just before sampling starts (the command
    prints the run's header there). A finished run is saved to ``plan.out`` (if any) before anything is
    summarised, so an interrupt while summarising loses nothing; a stopped MH run has its checkpoint there.
    """
    plan = plan_run(req)
    if announce is not None:
        announce(plan)
    t0 = time.perf_counter()
    if plan.sampler == "mh":
        from tmd_bayes.inference.checkpoint import DEFAULT_CHECKPOINT_SECONDS, sample_mh_resumable

        seconds = DEFAULT_CHECKPOINT_SECONDS if req.checkpoint_seconds is None else req.checkpoint_seconds
        kw = dict(seed=plan.seed, chains=plan.chains, initial=plan.initial, out=plan.out, start=plan.checkpoint,
                  processes=req.processes, progress=req.progress, checkpoint_every=req.checkpoint_every,
                  checkpoint_seconds=seconds, init=plan.init)
        if req.scheduler:
            from tmd_bayes.workflows.cluster import DEFAULT_TIMEOUT, dask_client, dask_mapper

            wait = DEFAULT_TIMEOUT if req.timeout is None else float(req.timeout)
            with dask_client(req.scheduler, timeout=wait) as (client, link):
                if link and announce is not None:
                    print(f"Dask dashboard: {link}")
                outcome = sample_mh_resumable(plan.model, plan.likelihood, plan.prior, plan.settings,
                                              mapper=dask_mapper(client, timeout=wait, where=req.scheduler), **kw)
        else:
            outcome = sample_mh_resumable(plan.model, plan.likelihood, plan.prior, plan.settings, **kw)
        if not outcome.finished:
            return SampleResult(plan, finished=False, signum=int(outcome.signum),
                                iterations_done=tuple(outcome.iterations_done), wall=time.perf_counter() - t0)
        idata = outcome.idata
    else:
        try:
            from tmd_bayes.inference.pymc_run import sample_pymc
        except ImportError:
            raise UsageError(f"--sampler {plan.sampler}: the PyMC samplers are not installed in this build") from None
        nuts = {k: v for k, v in (("target_accept", req.target_accept), ("max_treedepth", req.max_treedepth),
                                  ("init", req.init)) if v is not None} if plan.sampler in ("nuts", "nutpie") else {}
        ens = {"likelihood": plan.likelihood} if getattr(plan.likelihood, "is_ensemble", False) else {}
        idata = sample_pymc(plan.model, sampler=plan.sampler, chains=plan.chains, draws=req.draws, tune=req.tune,
                            seed=plan.seed, cores=req.processes, progress=req.progress, **nuts, **ens)
    wall = time.perf_counter() - t0
    if getattr(plan.likelihood, "is_ensemble", False):  # per-building terms for arviz.loo, the ensemble's attrs
        from tmd_bayes.inference.building_ensemble import attach_pointwise as attach_ensemble

        attach_ensemble(idata, plan.likelihood)
    elif plan.model.is_suite:  # per-record terms for arviz.loo: the run file's log_likelihood group
        from tmd_bayes.inference.suite import attach_pointwise, likelihood_for

        attach_pointwise(idata, plan.likelihood or likelihood_for(plan.model), progress=req.progress)
    result = SampleResult(plan, idata=idata, wall=wall, pymc_short=_pymc_short(idata, plan.sampler))
    if plan.out is not None:
        from tmd_bayes.inference.runfile import save_run

        idata.posterior.attrs["wall_time_s"] = float(wall)
        # an MH run's own checkpoints are in plan.out (plan_run refused any other interrupted run there)
        own = req.resume or (plan.out if plan.sampler == "mh" else None)
        save_run(idata, plan.out, resumes=own)
    return result


def converge_rounds(gate, budget: int | None, rerun: Callable[[dict], object], say: Callable[[str], None] = print):
    """The rounds of ``--until-converged``: while ``gate`` (:class:`tmd_bayes.inference.gate.Gate`) fails and the
    budget lasts, ``rerun(over)`` runs again with the options ``over`` (``{"iterations": N}`` for MH, with
    ``"adapt": True`` when an MH run did not adapt; ``{"draws": N}`` for PyMC) and returns the new run's gate, or
    None when that round was stopped. ``budget``: the most iterations (draws) per chain of a round (default 20 x
    the first run's). ``say`` gets one line per decision: why a round runs, that the budget is used up, that
    the gate passes. Returns the last gate (None: a round was stopped)."""
    first, rounds = None, 0
    while gate is not None and not gate.converged:
        mh = gate.sampler.startswith("mh")
        unit = "iterations" if mh else "draws"
        n = gate.iterations_advised
        first = first or gate.iterations
        limit = budget if budget is not None else 20 * int(first or 0)
        if not n or min(n, limit) <= int(gate.iterations or 0):
            ask = f"asks for {n:,} {unit} per chain" if n else "gives no length to run"
            say(f"--until-converged: the gate {ask}; the budget of {limit:,} is used up; stopping here (raise "
                f"--budget to go on)")
            return gate
        if n > limit:
            say(f"--until-converged: the gate asks for {n:,} per chain, more than the budget of {limit:,}: a last "
                f"round at the budget")
            n = limit
        over = {"iterations": n} if mh else {"draws": n}
        if gate.sampler == "mh" and gate.adapt is False:
            over["adapt"] = True
        say(f"--until-converged: not converged ({'; '.join(gate.problems())}); running again with "
            + ", ".join(f"{k} = {v}" for k, v in over.items()))
        gate = rerun(over)
        rounds += 1
    if gate is not None and rounds:
        say(f"--until-converged: the gate passes after {rounds} more round(s), at {int(gate.iterations or 0):,} "
            f"{'iterations' if gate.sampler.startswith('mh') else 'draws'} per chain")
    return gate


# ------------------------------------------------------------------------------------------- summary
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


def reductions(model: ModelConfig, picks) -> tuple[tuple, list]:
    """Top-floor peak / RMS for no TMD and for each (label, θ): ((record, method, peak, rms), rows)."""
    from tmd_bayes.physics.simulate import simulate

    record = model.record()
    base = simulate(model.building, None, record, method=model.method, substeps=model.substeps)
    rows = []
    for label, th in picks:
        r = simulate(model.building, model.tmd(tuple(float(x) for x in th)), record, method=model.method,
                     substeps=model.substeps)
        rows.append((label, np.asarray(th, float), r.peak() if r.stable else None, r.rms() if r.stable else None))
    return (record.name, model.method, base.peak(), base.rms()), rows


def summarise(result: SampleResult, bins: int | None = None) -> SampleSummary:
    """ArviZ summary, convergence warning, point summaries and the response of each pick."""
    import arviz as az

    from tmd_bayes.inference.modebin import point_summaries

    from tmd_bayes.inference.gate import check_run
    from tmd_bayes.inference.priors import JointPrior

    model = result.plan.model
    df = az.summary(result.idata, var_names=list(PARAM_NAMES), kind="all", hdi_prob=0.94, round_to="none")
    bins = bins if bins is not None else getattr(model.sampler, "bins", 20)
    gate = check_run(result.idata, prior=result.plan.prior or JointPrior.from_config(model.priors), summary=df,
                     bins=bins)
    ps = point_summaries(result.idata, bins=bins)
    picks = [("mode bin", ps.mode.center), ("mean", ps.mean), ("max lp draw", ps.max_lp)]
    if "paper" in model.cases:
        picks.append(("paper", np.array(model.cases["paper"].theta)))
    picks = [(lbl, th) for lbl, th in picks if np.all(np.isfinite(th)) and np.all(np.asarray(th) > 0)]
    if model.is_suite:
        from tmd_bayes.design.robust import evaluate_designs
        from tmd_bayes.inference.suite import SuiteLikelihood

        like = SuiteLikelihood.from_model(model)
        ev = evaluate_designs(like, {lbl: tuple(float(x) for x in th) for lbl, th in picks}, method=model.method)
        like.close()
        return SampleSummary(df, convergence_warning(df, result.plan.sampler), ps, (), [], ev, gate)
    base, rows = reductions(model, picks)
    return SampleSummary(df, convergence_warning(df, result.plan.sampler), ps, base, rows, gate=gate)
