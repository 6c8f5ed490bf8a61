"""``tmd-bayes sample`` on a model with several dampers (``[dampers]``): the hand-written Metropolis-Hastings on
the 3K damper parameters (:mod:`tmd_bayes.inference.multi`) or with placed dampers
(:mod:`tmd_bayes.inference.placement`), checkpointed, resumable and with ``--until-converged``
(:mod:`tmd_bayes.workflows.sampling_multi`), or a PyMC sampler (:mod:`tmd_bayes.inference.pymc_multi`), also
with ``--until-converged``; the convergence gate, summary, posterior-mean design; with placed dampers the floor
posterior."""

from __future__ import annotations

import sys
import time

import numpy as np

from tmd_bayes.errors import UsageError
from tmd_bayes.fileio import RUN, check_output_path

__all__ = ["run_multi", "UNSUPPORTED"]

#: options of ``sample`` that several dampers do not take yet (option -> what it is)
UNSUPPORTED = {"scheduler": "--scheduler", "prior_only_acceptance": "--prior-only-acceptance",
               "keep_accepted_only": "--keep-accepted-only", "bins": "--bins"}


def run_multi(args, model, print_summary, print_sampler_stats, print_gate=None) -> int:
    """Sample ``model`` (two or more dampers, or placed ones) with the options of ``tmd-bayes sample``;
    ``print_summary``, ``print_sampler_stats`` and ``print_gate`` ((gate, summary) -> None: the verdict and the command
    that fixes the run) are :mod:`tmd_bayes.commands.sample`'s (handed in so that the two modules do not import
    each other). ``model`` is None with ``--resume`` (the run file holds it)."""
    shows = (print_summary, print_sampler_stats,
             print_gate or (lambda g, df=None: print(g.headline() or "gate passed")))

    for key, opt in UNSUPPORTED.items():
        if getattr(args, key, None):
            raise UsageError(f"{opt}: not available with several dampers yet")
    if args.sampler == "mh" and args.init not in (None, "paper"):
        raise UsageError(f"--init {args.init}: several dampers start every chain at the dampers' initial values "
                         f"(--init paper) so far")
    if args.sampler != "mh":
        out = check_output_path(args.out, "--out", kind=RUN, inputs=model.input_files()) if args.out else None
        return _run_pymc(args, model, out, shows)
    return _run_mh(args, model, shows)


def _request(args, **over):
    """The parsed options as a :class:`tmd_bayes.workflows.sampling.SampleRequest` (``over`` replaces some)."""
    import dataclasses

    from tmd_bayes.workflows.sampling import SampleRequest

    v = {**vars(args), **over}
    return SampleRequest(**{f.name: v.get(f.name) for f in dataclasses.fields(SampleRequest) if f.name != "progress"},
                         progress=not v.get("no_progress"))


def _announce(plan) -> None:
    """The run's header (K dampers or placement), and where a resumed run continues."""
    ds, spec = plan.model.dampers, plan.spec
    for note in plan.notes:
        print(note)
    path_note = getattr(spec.likelihood, "path_note", "")
    if path_note:
        print(path_note)
    s = spec.settings
    if spec.placement:
        placed = {d.name: d.candidates for d in ds.dampers if d.candidates is not None}
        print("Metropolis-Hastings with the floor as a parameter: " + "; ".join(
            f"damper {n} on one of floors {', '.join(map(str, c))}" for n, c in placed.items())
            + " (uniform prior over them; floor moves and random-walk moves in the damper parameters)")
    else:
        print(f"Metropolis-Hastings with {ds.k} dampers on floors {', '.join(str(f) for f in ds.floors)} "
              f"({len(spec.names)} parameters: {', '.join(spec.names)})"
              + (f"; mass budget {ds.mass_budget:g} shared by Dirichlet({ds.share_concentration:g}) shares"
                 if ds.mass_budget is not None else ""))
    print(f"{plan.chains} chain(s) x {s.iterations} iterations, burn-in {s.burn:g} ({s.n_burn}), thin {s.thin}, "
          f"seed {plan.seed}" + (", adapt" if s.adapt else ""))
    ck = plan.checkpoint
    if ck is not None:
        print(f"resuming {ck.path} at iteration " + ", ".join(str(i) for i in ck.iterations_done)
              + f" of {s.iterations}")


def _run_mh(args, model, shows) -> int:
    """The hand-written MH on K dampers or with placed dampers (:mod:`tmd_bayes.workflows.sampling_multi`):
    checkpointed to ``--out`` (``--checkpoint-every``, ``--checkpoint-seconds``, on SIGINT/SIGTERM/SIGHUP),
    ``--resume``, ``--until-converged``; then the gate, summary, floor posterior and posterior-mean design."""
    from tmd_bayes.workflows.sampling import converge_rounds, stopped_text
    from tmd_bayes.workflows.sampling_multi import plan_multi, run_multi_sample

    req = _request(args)
    plan = plan_multi(req, model)
    if plan.spec.placement and args.adapt:
        raise UsageError("--adapt: not available when floors are sampled (placement) yet")
    _announce(plan)
    res = run_multi_sample(plan, req)
    if not res.finished:
        print(stopped_text(res.signum, res.iterations_done, plan.spec.settings.iterations, plan.out),
              file=sys.stderr)
        return 128 + int(res.signum)
    df, gate = _gate(res.idata, plan.model)
    if args.until_converged:
        now = {"res": res, "df": df}

        def rerun(over):
            r_plan = plan_multi(_request(args, **over), plan.model)
            _announce(r_plan)
            r = run_multi_sample(r_plan, req)
            now["res"] = r
            if not r.finished:
                return None
            now["df"], g = _gate(r.idata, r_plan.model)
            return g

        gate = converge_rounds(gate, args.budget, rerun)
        res, df = now["res"], now["df"]
        if gate is None:
            print(stopped_text(res.signum, res.iterations_done, res.plan.spec.settings.iterations, res.plan.out),
                  file=sys.stderr)
            return 128 + int(res.signum)
    plan, idata = res.plan, res.idata
    print(f"sampling wall time: {res.wall:.1f} s")
    _print_summary_and_gate(idata, df, gate, shows)
    if plan.spec.placement:
        a = idata.posterior.attrs
        print("acceptance per chain: damper-parameter moves " + ", ".join(
            f"{x:.3f}" for x in np.atleast_1d(a["acceptance_rate"])) + "; floor moves " + ", ".join(
            f"{x:.3f}" for x in np.atleast_1d(a["floor_acceptance_rate"])))
        print()
        _print_floors(plan.model, idata, gate.earned, plan.plot)
    _print_design(plan.model, idata, gate.earned)
    if plan.out is not None:
        print(f"wrote {plan.out}")
        if plan.plot is not None:
            print(f"wrote {plan.plot}")
    return 0


def _gate(idata, model):
    """(ArviZ summary, convergence gate) of a K-damper or placement run."""
    import arviz as az

    from tmd_bayes.inference.multi import run_gate, run_names

    ds = model.dampers
    cont, floors = run_names(ds)
    show = list(cont) + ([f"m_d_{d.name}" for d in ds.dampers] if ds.mass_budget is not None else []) + \
        [f for f in floors if f in idata.posterior]
    df = az.summary(idata, var_names=show, kind="all", hdi_prob=0.94, round_to="none")
    return df, run_gate(idata, model, summary=df)


def _print_summary_and_gate(idata, df, gate, shows) -> None:
    """The gate's verdict (first: what follows is not a finding when it fails), the summary, the statistics."""
    print_summary, print_sampler_stats, print_gate = shows
    print()
    print_gate(gate, df)
    print_summary(df)
    print()
    print_sampler_stats(idata)
    print()


def _print_design(model, idata, earned: bool) -> None:
    """The posterior-mean design (each damper's mean m_d, k_d, c_d; a placed damper on its most probable floor)
    and its top-floor peak / RMS against no damper."""
    from tmd_bayes.inference.multi import mean_design
    from tmd_bayes.physics.simulate import simulate

    ds = model.dampers
    th, floors = mean_design(idata, ds)
    if model.is_suite:
        return _print_suite_design(model, th, floors, earned)
    record = model.record()
    base = simulate(model.building, None, record, substeps=model.substeps)
    r = simulate(model.building, ds.tmds(model.building, th, floors), record, substeps=model.substeps)
    print(("(not converged: the design below is not a finding) " if not earned else "")
          + "posterior-mean design" + (" (a placed damper on its most probable floor)" if ds.placed else "")
          + f", top floor under {record.name}: no damper peak {base.peak():.4f} m, RMS "
          f"{base.rms():.4f} m")
    for d, f, row in zip(ds.dampers, floors, th):
        print(f"  {d.name:<12} floor {f:>3}  m_d {row[0]:.4f}  k_d {row[1]:.4f} MN/m  c_d {row[2]:.4f} MN·s/m")
    if r.stable:
        from tmd_bayes.report.multi import change_words

        print(f"  peak {r.peak():.4f} m ({change_words(r.peak(), base.peak())}), RMS {r.rms():.4f} m "
              f"({change_words(r.rms(), base.rms())})")
    else:
        print("  RK4 unstable for the posterior-mean design")


def _print_suite_design(model, th, floors, earned: bool) -> None:
    """The posterior-mean design of a K-damper (or placement) suite run, each damper on ``floors`` (a placed one on
    its most probable floor), and its top-floor peak / RMS over the records (median and 84th percentile,
    :func:`tmd_bayes.design.robust.evaluate_designs`) against no damper."""
    import dataclasses

    from tmd_bayes.design.robust import evaluate_designs
    from tmd_bayes.inference.multi import MultiSuiteLikelihood

    ds = model.dampers
    like = dataclasses.replace(MultiSuiteLikelihood.from_model(model), floors=tuple(floors))
    ev = evaluate_designs(like, {"posterior mean": th})
    like.close()
    base, row = ev.summary()
    print(("(not converged: the design below is not a finding) " if not earned else "")
          + "posterior-mean design" + (" (a placed damper on its most probable floor)" if ds.placed else "")
          + f" over the {len(ev.records)} records of {like.suite.name}: no damper peak "
          f"median {base['peak_median_m']:.4f} m (84th pct. {base['peak_p84_m']:.4f} m), RMS median "
          f"{base['rms_median_m']:.4f} m")
    for d, f, t in zip(ds.dampers, floors, th):
        print(f"  {d.name:<12} floor {f:>3}  m_d {t[0]:.4f}  k_d {t[1]:.4f} MN/m  c_d {t[2]:.4f} MN·s/m")
    from tmd_bayes.report.multi import change_words

    print(f"  peak median {row['peak_median_m']:.4f} m ({change_words(row['peak_median_m'], base['peak_median_m'])}), "
          f"84th pct. {row['peak_p84_m']:.4f} m ({change_words(row['peak_p84_m'], base['peak_p84_m'])}); RMS median "
          f"{row['rms_median_m']:.4f} m ({change_words(row['rms_median_m'], base['rms_median_m'])})"
          + (f"; {row['unstable']} records RK4-unstable, left out" if row["unstable"] else ""))


def _floor_chart_path(model, out):
    """RUN.floors.png beside ``--out RUN.nc`` for a placement run (checked before sampling), else None."""
    from tmd_bayes.workflows.sampling_multi import floor_chart_path

    return floor_chart_path(model, out)


def _print_floors(model, idata, earned: bool, plot) -> None:
    """The floor posterior of each placed damper (table; the bar chart into ``plot`` when given)."""
    from tmd_bayes.fileio import atomic_path
    from tmd_bayes.report.placement import floor_tables, plot_floor_posterior

    placed = {d.name: d.candidates for d in model.dampers.dampers if d.candidates is not None}
    tables = floor_tables(idata, placed)
    for name, tab in tables.items():
        best = max(tab, key=tab.get)
        print(("(not converged: not a finding) " if not earned else "")
              + f"floor posterior of damper {name}: most probable floor {best} ({100 * tab[best]:.1f} %)")
        for f, p in tab.items():
            print(f"  floor {f:>3}  {100 * p:6.2f} %  " + "#" * int(round(40 * p)))
    if plot is not None:
        where = model.suite().name if model.is_suite else model.record().name
        fig = plot_floor_posterior(tables, title=f"placement posterior ({where})")
        with atomic_path(plot) as tmp:
            fig.savefig(tmp, dpi=110, format="png")


def _run_pymc(args, model, out, shows) -> int:
    """A PyMC sampler on the K-damper (or placement) posterior (:mod:`tmd_bayes.inference.pymc_multi`), with
    ``--until-converged`` rounds at the gate's advised draws up to ``--budget``
    (:func:`tmd_bayes.workflows.sampling.converge_rounds`, as one damper's); then the gate, summary, sampler
    statistics, floor posterior (placed dampers) and the posterior-mean design of the last round."""
    from tmd_bayes.inference.multi import run_names
    from tmd_bayes.inference.runfile import save_run

    ds = model.dampers
    plot = _floor_chart_path(model, out)
    cont, _ = run_names(ds)
    now = {"idata": _pymc_round(args, model)}
    if now["idata"] is not None:
        now["df"], gate = _gate(now["idata"], model)
        if args.until_converged:
            from argparse import Namespace

            from tmd_bayes.workflows.sampling import converge_rounds

            def rerun(over):
                now["idata"] = _pymc_round(Namespace(**{**vars(args), **over}), model)
                if now["idata"] is None:
                    return None
                now["df"], g = _gate(now["idata"], model)
                return g

            gate = converge_rounds(gate, args.budget, rerun)
    idata = now["idata"]
    if idata is None:
        return 130
    if model.is_suite:  # per-record terms for arviz.loo, as the MH suite run's
        from tmd_bayes.inference.multi import likelihood_from_model
        from tmd_bayes.inference.suite import attach_pointwise

        attach_pointwise(idata, likelihood_from_model(model), progress=not args.no_progress, names=cont)
    _print_summary_and_gate(idata, now["df"], gate, shows)
    if ds.placed:
        _print_floors(model, idata, gate.earned, plot)
    _print_design(model, idata, gate.earned)
    if out is not None:
        save_run(idata, out)
        print(f"wrote {out}")
        if plot is not None:
            print(f"wrote {plot}")
    return 0


def _pymc_round(args, model):
    """One PyMC run of ``args``' sampler, draws and tune (announced): its InferenceData, or None (said on
    stderr) when PyMC returned fewer draws than asked (interrupted)."""
    from tmd_bayes.inference.multi import run_names

    try:
        from tmd_bayes.inference.pymc_run import sample_pymc
    except ImportError:
        raise UsageError(f"--sampler {args.sampler}: the PyMC samplers are not installed in this build") from None
    ds = model.dampers
    cont, _ = run_names(ds)
    length = ", ".join(f"{v} {k}" for k, v in (("draws", args.draws), ("tune", args.tune)) if v is not None)
    print(f"PyMC {args.sampler} with {ds.k} damper(s) ({len(cont)} continuous parameters: {', '.join(cont)})"
          + (f"; mass budget {ds.mass_budget:g} shared by Dirichlet({ds.share_concentration:g}) shares"
             if ds.mass_budget is not None else "")
          + ("; " + "; ".join(f"damper {d.name} on one of floors {', '.join(map(str, d.candidates))} (a categorical, "
                              f"uniform prior; compound step: CategoricalGibbsMetropolis on the floor)"
                              for d in ds.dampers if d.candidates is not None) if ds.placed else "")
          + (f"; {length} per chain" if length else ""))
    nuts = {k: v for k, v in (("target_accept", args.target_accept), ("max_treedepth", args.max_treedepth),
                              ("init", args.init)) if v is not None} if args.sampler in ("nuts", "nutpie") else {}
    t0 = time.perf_counter()
    idata = sample_pymc(model, sampler=args.sampler, chains=args.chains, draws=args.draws, tune=args.tune,
                        seed=args.seed, cores=args.processes, progress=not args.no_progress, **nuts)
    print(f"sampling wall time: {time.perf_counter() - t0:.1f} s")
    got, want = idata.posterior.sizes.get("draw", 0), int(idata.attrs.get("draws", 0))
    if got < want:
        print(f"tmd-bayes sample: interrupted: PyMC returned {got} of {want} draws per chain; nothing saved",
              file=sys.stderr)
        return None
    return idata
