"""``tmd-bayes sample`` on a model with several dampers (``[dampers]``): the hand-written Metropolis-Hastings on
the 3K damper parameters (:mod:`tmd_bayes.inference.multi`); summary, convergence, posterior-mean design."""

from __future__ import annotations

import time

import numpy as np

from tmd_bayes.errors import UsageError
from tmd_bayes.fileio import RUN, check_output_path

__all__ = ["run_multi", "UNSUPPORTED"]

#: options of ``sample`` that several dampers do not take yet (option -> what it is)
UNSUPPORTED = {"resume": "--resume", "scheduler": "--scheduler", "prior_only_acceptance": "--prior-only-acceptance",
               "keep_accepted_only": "--keep-accepted-only", "checkpoint_seconds": "--checkpoint-seconds",
               "draws": "--draws", "tune": "--tune", "bins": "--bins"}


def run_multi(args, model, print_summary, print_sampler_stats) -> int:
    """Sample ``model`` (two or more dampers, or placed ones) with the options of ``tmd-bayes sample``;
    ``print_summary`` and ``print_sampler_stats`` are :mod:`tmd_bayes.commands.sample`'s (handed in so that the
    two modules do not import each other)."""
    import arviz as az

    from tmd_bayes.inference.multi import masses_of, parameter_names, sample_mh_multi
    from tmd_bayes.inference.runfile import save_run
    from tmd_bayes.physics.simulate import simulate
    from tmd_bayes.workflows.sampling import convergence_warning

    ds = model.dampers
    if args.sampler != "mh":
        raise UsageError(f"--sampler {args.sampler}: several dampers ({ds.k} in {model.path}) sample with the "
                         f"hand-written MH only so far (--sampler mh)")
    for key, opt in UNSUPPORTED.items():
        if getattr(args, key, None):
            raise UsageError(f"{opt}: not available with several dampers yet")
    if args.checkpoint_every:
        raise UsageError("--checkpoint-every: not available with several dampers yet")
    if args.init not in (None, "paper"):
        raise UsageError(f"--init {args.init}: several dampers start every chain at the dampers' initial values "
                         f"(--init paper) so far")
    out = check_output_path(args.out, "--out", kind=RUN, inputs=model.input_files()) if args.out else None
    if ds.placed:
        return _run_placement(args, model, out, print_summary)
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
    show = list(names) + ([f"m_d_{d.name}" for d in ds.dampers] if ds.mass_budget is not None else [])
    df = az.summary(idata, var_names=show, kind="all", hdi_prob=0.94, round_to="none")
    warn = convergence_warning(df, "mh")
    print()
    if warn:  # said first: what follows is not a finding
        print(warn.replace("the numbers above", "the numbers below"))
    print_summary(df)
    print()
    print_sampler_stats(idata)
    print()
    draws = np.stack([idata.posterior[n].values for n in names], axis=-1).reshape(-1, len(names))
    mean = draws.mean(axis=0)
    if ds.mass_budget is None:
        m, kd, cd = mean[0::3], mean[1::3], mean[2::3]
    else:  # the mean of the derived masses (they sum to the budget), and of each k_d, c_d
        m, kd, cd = masses_of(draws, ds.k, ds.mass_budget).mean(axis=0), mean[ds.k - 1::2], mean[ds.k::2]
    th = np.column_stack([m, kd, cd])
    record = model.record()
    base = simulate(model.building, None, record, substeps=model.substeps)
    r = simulate(model.building, model.damper_tmds(th), record, substeps=model.substeps)
    print(("(not converged: the design below is not a finding) " if warn else "")
          + f"posterior-mean design, top floor under {record.name}: no damper peak {base.peak():.4f} m, RMS "
          f"{base.rms():.4f} m")
    for d, row in zip(ds.dampers, th):
        print(f"  {d.name:<12} floor {d.floor:>3}  m_d {row[0]:.4f}  k_d {row[1]:.4f} MN/m  c_d {row[2]:.4f} MN·s/m")
    if r.stable:
        print(f"  peak {r.peak():.4f} m ({100 * (1 - r.peak() / base.peak()):.1f} % less), RMS {r.rms():.4f} m "
              f"({100 * (1 - r.rms() / base.rms()):.1f} % less)")
    else:
        print("  RK4 unstable for the posterior-mean design")
    if out is not None:
        save_run(idata, out)
        print(f"wrote {out}")
    return 0


def _run_placement(args, model, out, print_summary) -> int:
    """The floors of the placed dampers as discrete parameters (:mod:`tmd_bayes.inference.placement`): summary,
    the floor posterior per placed damper (table; with ``--out RUN.nc`` also a bar chart RUN.floors.png)."""
    from pathlib import Path

    import arviz as az

    from tmd_bayes.fileio import PNG, atomic_path
    from tmd_bayes.inference.placement import sample_placement
    from tmd_bayes.inference.runfile import save_run
    from tmd_bayes.report.placement import floor_tables, plot_floor_posterior
    from tmd_bayes.workflows.sampling import convergence_warning

    ds = model.dampers
    if args.adapt or args.processes is not None:
        raise UsageError("--adapt/--processes: not available when floors are sampled (placement) yet")
    plot = None
    if out is not None:
        plot = check_output_path(str(Path(out).with_suffix(".floors.png")), "--out (its floor bar chart)", kind=PNG,
                                 inputs=model.input_files())
    placed = {d.name: d.candidates for d in ds.dampers if d.candidates is not None}
    print("Metropolis-Hastings with the floor as a parameter: " + "; ".join(
        f"damper {n} on one of floors {', '.join(map(str, c))}" for n, c in placed.items())
        + " (uniform prior over them; floor moves and random-walk moves in the damper parameters)")
    t0 = time.perf_counter()
    idata = sample_placement(model, chains=args.chains, iterations=args.iterations, burn=args.burn, thin=args.thin,
                             seed=args.seed)
    print(f"sampling wall time: {time.perf_counter() - t0:.1f} s")
    df = az.summary(idata, kind="all", hdi_prob=0.94, round_to="none")
    warn = convergence_warning(df, "mh")
    print()
    if warn:
        print(warn.replace("the numbers above", "the numbers below"))
    print_summary(df)
    a = idata.attrs
    print("acceptance per chain: damper-parameter moves " + ", ".join(f"{x:.3f}" for x in
                                                                     np.atleast_1d(a["acceptance_rate"]))
          + "; floor moves " + ", ".join(f"{x:.3f}" for x in np.atleast_1d(a["floor_acceptance_rate"])))
    print()
    tables = floor_tables(idata, placed)
    for name, tab in tables.items():
        best = max(tab, key=tab.get)
        print(("(not converged: not a finding) " if warn else "")
              + f"floor posterior of damper {name}: most probable floor {best} ({100 * tab[best]:.1f} %)")
        for f, p in tab.items():
            print(f"  floor {f:>3}  {100 * p:6.2f} %  " + "#" * int(round(40 * p)))
    if out is not None:
        save_run(idata, out)
        print(f"wrote {out}")
        fig = plot_floor_posterior(tables, title=f"placement posterior ({model.record().name})")
        with atomic_path(plot) as tmp:
            fig.savefig(tmp, dpi=110, format="png")
        print(f"wrote {plot}")
    return 0
