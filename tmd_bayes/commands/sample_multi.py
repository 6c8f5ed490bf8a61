"""``tmd-bayes sample`` on a model with several dampers (``[dampers]``): the hand-written Metropolis-Hastings on
the 3K damper parameters (:mod:`tmd_bayes.inference.multi`), or a PyMC sampler
(:mod:`tmd_bayes.inference.pymc_multi`); the convergence gate, summary, posterior-mean design; with placed
dampers the floor posterior."""

from __future__ import annotations

import sys
import time

import numpy as np

from tmd_bayes.errors import UsageError
from tmd_bayes.fileio import RUN, check_output_path

__all__ = ["run_multi", "UNSUPPORTED"]

#: options of ``sample`` that several dampers do not take yet (option -> what it is)
UNSUPPORTED = {"resume": "--resume", "scheduler": "--scheduler", "prior_only_acceptance": "--prior-only-acceptance",
               "keep_accepted_only": "--keep-accepted-only", "checkpoint_seconds": "--checkpoint-seconds",
               "bins": "--bins", "until_converged": "--until-converged"}


def run_multi(args, model, print_summary, print_sampler_stats, print_gate=None) -> int:
    """Sample ``model`` (two or more dampers, or placed ones) with the options of ``tmd-bayes sample``;
    ``print_summary``, ``print_sampler_stats`` and ``print_gate`` (gate -> None: the verdict and the command
    that fixes the run) are :mod:`tmd_bayes.commands.sample`'s (handed in so that the two modules do not import
    each other)."""
    from tmd_bayes.inference.multi import parameter_names, sample_mh_multi
    from tmd_bayes.inference.runfile import save_run

    shows = (print_summary, print_sampler_stats, print_gate or (lambda g: print(g.headline() or "gate passed")))

    ds = model.dampers
    for key, opt in UNSUPPORTED.items():
        if getattr(args, key, None):
            raise UsageError(f"{opt}: not available with several dampers yet")
    if args.checkpoint_every:
        raise UsageError("--checkpoint-every: not available with several dampers yet")
    if args.sampler == "mh" and args.init not in (None, "paper"):
        raise UsageError(f"--init {args.init}: several dampers start every chain at the dampers' initial values "
                         f"(--init paper) so far")
    out = check_output_path(args.out, "--out", kind=RUN, inputs=model.input_files()) if args.out else None
    if args.sampler != "mh":
        return _run_pymc(args, model, out, shows)
    if ds.placed:
        return _run_placement(args, model, out, shows)
    names = parameter_names(ds)
    print(f"Metropolis-Hastings with {ds.k} dampers on floors {', '.join(str(f) for f in ds.floors)} "
          f"({len(names)} parameters: {', '.join(names)})"
          + (f"; mass budget {ds.mass_budget:g} shared by Dirichlet({ds.share_concentration:g}) shares"
             if ds.mass_budget is not None else ""))
    t0 = time.perf_counter()
    idata = sample_mh_multi(model, chains=args.chains, iterations=args.iterations, burn=args.burn, thin=args.thin,
                            seed=args.seed, adapt=args.adapt, processes=args.processes,
                            progress=not args.no_progress)
    print(f"sampling wall time: {time.perf_counter() - t0:.1f} s")
    earned = _summary_and_gate(idata, model, shows)
    _print_design(model, idata, earned)
    if out is not None:
        save_run(idata, out)
        print(f"wrote {out}")
    return 0


def _summary_and_gate(idata, model, shows) -> bool:
    """Print the convergence gate's verdict (first: what follows is not a finding when it fails), the ArviZ
    summary and the sampler's statistics of a K-damper or placement run; True when the gate passes."""
    import arviz as az

    from tmd_bayes.inference.multi import run_gate, run_names

    print_summary, print_sampler_stats, print_gate = shows
    ds = model.dampers
    cont, floors = run_names(ds)
    show = list(cont) + ([f"m_d_{d.name}" for d in ds.dampers] if ds.mass_budget is not None else []) + \
        [f for f in floors if f in idata.posterior]
    df = az.summary(idata, var_names=show, kind="all", hdi_prob=0.94, round_to="none")
    gate = run_gate(idata, model, summary=df)
    print()
    print_gate(gate)
    print_summary(df)
    print()
    print_sampler_stats(idata)
    print()
    return gate.earned


def _print_design(model, idata, earned: bool) -> None:
    """The posterior-mean design (each damper's mean m_d, k_d, c_d; a placed damper on its most probable floor)
    and its top-floor peak / RMS against no damper."""
    from tmd_bayes.inference.multi import mean_design
    from tmd_bayes.physics.simulate import simulate

    ds = model.dampers
    th, floors = mean_design(idata, ds)
    if model.is_suite:
        return _print_suite_design(model, th, earned)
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


def _print_suite_design(model, th, earned: bool) -> None:
    """The posterior-mean design of a K-damper suite run and its top-floor peak / RMS over the records (median
    and 84th percentile, :func:`tmd_bayes.design.robust.evaluate_designs`) against no damper."""
    from tmd_bayes.design.robust import evaluate_designs
    from tmd_bayes.inference.multi import MultiSuiteLikelihood

    ds = model.dampers
    like = MultiSuiteLikelihood.from_model(model)
    ev = evaluate_designs(like, {"posterior mean": th})
    like.close()
    base, row = ev.summary()
    print(("(not converged: the design below is not a finding) " if not earned else "")
          + f"posterior-mean design over the {len(ev.records)} records of {like.suite.name}: no damper peak "
          f"median {base['peak_median_m']:.4f} m (84th pct. {base['peak_p84_m']:.4f} m), RMS median "
          f"{base['rms_median_m']:.4f} m")
    for d, t in zip(ds.dampers, th):
        print(f"  {d.name:<12} floor {d.floor:>3}  m_d {t[0]:.4f}  k_d {t[1]:.4f} MN/m  c_d {t[2]:.4f} MN·s/m")
    from tmd_bayes.report.multi import change_words

    print(f"  peak median {row['peak_median_m']:.4f} m ({change_words(row['peak_median_m'], base['peak_median_m'])}), "
          f"84th pct. {row['peak_p84_m']:.4f} m ({change_words(row['peak_p84_m'], base['peak_p84_m'])}); RMS median "
          f"{row['rms_median_m']:.4f} m ({change_words(row['rms_median_m'], base['rms_median_m'])})"
          + (f"; {row['unstable']} records RK4-unstable, left out" if row["unstable"] else ""))


def _floor_chart_path(model, out):
    """RUN.floors.png beside ``--out RUN.nc`` for a placement run (checked before sampling), else None."""
    from pathlib import Path

    from tmd_bayes.fileio import PNG

    if out is None or not model.dampers.placed:
        return None
    return check_output_path(str(Path(out).with_suffix(".floors.png")), "--out (its floor bar chart)", kind=PNG,
                             inputs=model.input_files())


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
        fig = plot_floor_posterior(tables, title=f"placement posterior ({model.record().name})")
        with atomic_path(plot) as tmp:
            fig.savefig(tmp, dpi=110, format="png")


def _run_placement(args, model, out, shows) -> int:
    """The floors of the placed dampers as discrete parameters (:mod:`tmd_bayes.inference.placement`): summary,
    the floor posterior per placed damper (table; with ``--out RUN.nc`` also a bar chart RUN.floors.png)."""
    from tmd_bayes.inference.placement import sample_placement
    from tmd_bayes.inference.runfile import save_run

    ds = model.dampers
    if args.adapt or args.processes is not None:
        raise UsageError("--adapt/--processes: not available when floors are sampled (placement) yet")
    plot = _floor_chart_path(model, out)
    placed = {d.name: d.candidates for d in ds.dampers if d.candidates is not None}
    print("Metropolis-Hastings with the floor as a parameter: " + "; ".join(
        f"damper {n} on one of floors {', '.join(map(str, c))}" for n, c in placed.items())
        + " (uniform prior over them; floor moves and random-walk moves in the damper parameters)")
    t0 = time.perf_counter()
    idata = sample_placement(model, chains=args.chains, iterations=args.iterations, burn=args.burn, thin=args.thin,
                             seed=args.seed)
    print(f"sampling wall time: {time.perf_counter() - t0:.1f} s")
    earned = _summary_and_gate(idata, model, shows)
    a = idata.attrs
    print("acceptance per chain: damper-parameter moves " + ", ".join(f"{x:.3f}" for x in
                                                                     np.atleast_1d(a["acceptance_rate"]))
          + "; floor moves " + ", ".join(f"{x:.3f}" for x in np.atleast_1d(a["floor_acceptance_rate"])))
    print()
    _print_floors(model, idata, earned, plot)
    _print_design(model, idata, earned)
    if out is not None:
        save_run(idata, out)
        print(f"wrote {out}")
        print(f"wrote {plot}")
    return 0


def _run_pymc(args, model, out, shows) -> int:
    """A PyMC sampler on the K-damper (or placement) posterior (:mod:`tmd_bayes.inference.pymc_multi`): the
    gate, summary, sampler statistics, floor posterior (placed dampers) and the posterior-mean design."""
    from tmd_bayes.inference.multi import run_names
    from tmd_bayes.inference.runfile import save_run

    try:
        from tmd_bayes.inference.pymc_run import sample_pymc
    except ImportError:
        raise UsageError(f"--sampler {args.sampler}: the PyMC samplers are not installed in this build") from None
    ds = model.dampers
    plot = _floor_chart_path(model, out)
    cont, floors = run_names(ds)
    print(f"PyMC {args.sampler} with {ds.k} damper(s) ({len(cont)} continuous parameters: {', '.join(cont)})"
          + (f"; mass budget {ds.mass_budget:g} shared by Dirichlet({ds.share_concentration:g}) shares"
             if ds.mass_budget is not None else "")
          + ("; " + "; ".join(f"damper {d.name} on one of floors {', '.join(map(str, d.candidates))} (a categorical, "
                              f"uniform prior; compound step: CategoricalGibbsMetropolis on the floor)"
                              for d in ds.dampers if d.candidates is not None) if ds.placed else ""))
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
        return 130
    if model.is_suite:  # per-record terms for arviz.loo, as the MH suite run's
        from tmd_bayes.inference.multi import likelihood_from_model
        from tmd_bayes.inference.suite import attach_pointwise

        attach_pointwise(idata, likelihood_from_model(model), progress=not args.no_progress, names=cont)
    earned = _summary_and_gate(idata, model, shows)
    if ds.placed:
        _print_floors(model, idata, earned, plot)
    _print_design(model, idata, earned)
    if out is not None:
        save_run(idata, out)
        print(f"wrote {out}")
        if plot is not None:
            print(f"wrote {plot}")
    return 0
