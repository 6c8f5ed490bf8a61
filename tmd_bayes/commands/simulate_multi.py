"""``tmd-bayes simulate`` on a model with several dampers (``[dampers]``): the response for no damper and for
each design of the set (a case name every damper has), with every damper's stroke among the quantities."""

from __future__ import annotations

import csv

import numpy as np

from tmd_bayes.errors import UsageError
from tmd_bayes.fileio import atomic_path
from tmd_bayes.physics.records import resolve_record
from tmd_bayes.physics.simulate import simulate
from tmd_bayes.physics.structure import TONNE

__all__ = ["run_multi", "design_lines", "integrator_options"]


def design_lines(model, names) -> list[str]:
    """One line per damper of each design: name, floor, m_d (fraction and t), k_d, c_d."""
    ds = model.dampers
    lines = [f"{'design':<12} {'damper':<12} {'floor':>5} {'m_d [-]':>8} {'m_d [t]':>8} {'k_d MN/m':>9} "
             f"{'c_d MN·s/m':>10}"]
    lines.append("-" * len(lines[0]))
    for name in names:
        th = ds.thetas(name)
        for d, t in zip(ds.dampers, th):
            lines.append(f"{name:<12} {d.name:<12} {d.floor:>5} {t[0]:8.4f} {t[0] * model.building.total_mass / TONNE:8.2f} "
                         f"{t[1]:9.4f} {t[2]:10.4f}")
        lines.append(f"{name:<12} {'(total)':<12} {'':>5} {th[:, 0].sum():8.4f} "
                     f"{th[:, 0].sum() * model.building.total_mass / TONNE:8.2f}")
    return lines


def integrator_options(args, model):
    """(method, substeps, ρ∞) of ``simulate`` from its options, else the model's; checked (exit 2 naming the
    option). Every ``simulate`` path (one or K dampers, one record or a suite) reads them here."""
    method = args.method or model.method
    substeps = args.substeps if args.substeps is not None else model.substeps
    if substeps < 1:
        raise UsageError(f"--substeps {substeps}: must be >= 1")
    rho_inf = args.rho_inf if args.rho_inf is not None else model.rho_inf
    if not 0 <= rho_inf <= 1:
        raise UsageError(f"--rho-inf {rho_inf:g}: must be in [0, 1]")
    return method, substeps, rho_inf


def _run_options(args, model):
    """(method, substeps, ρ∞, design names) of a K-damper ``simulate`` from its options and the model, checked."""
    ds = model.dampers
    method, substeps, rho_inf = integrator_options(args, model)
    names = args.tmd or ["none", *ds.case_names]
    for n in names:
        if n != "none" and n not in ds.case_names:
            raise UsageError(f"--tmd {n}: not a design of the model's {ds.k} dampers; use none or "
                             f"{', '.join(ds.case_names) or '(no design: add [dampers.NAME.cases.DESIGN])'}")
    return method, substeps, rho_inf, names


def run_multi(args, model, out, plot, helpers) -> int:
    """``simulate`` for a model with two or more dampers (one record; the arguments of ``simulate``).

    ``helpers``: the tables of :mod:`tmd_bayes.commands.simulate` this reuses, as a dict (``quantities``,
    ``reduction``, ``accuracy_note``, ``unstable_note``), handed in so that the two modules do not import
    each other."""
    _quantities, _reduction = helpers["quantities"], helpers["reduction"]
    accuracy_note, unstable_note = helpers["accuracy_note"], helpers["unstable_note"]

    ds = model.dampers
    if model.is_suite and not args.record:
        return run_suite_multi(args, model, out, plot, helpers)
    if plot:
        raise UsageError(f"--plot {plot}: not yet for several dampers (use --out FILE.csv)")
    record = resolve_record(args.record, units=args.units, dt=args.dt) if args.record else model.record()
    method, substeps, rho_inf, names = _run_options(args, model)
    if "none" not in names:
        names = ["none", *names]
    names = list(dict.fromkeys(names))
    print(f"building: {model.building.n_floors} floors, {model.building.total_mass / TONNE:g} t; {ds.k} dampers on "
          f"floors {', '.join(str(f) for f in ds.floors)}"
          + (f" (mass budget {ds.mass_budget:g})" if ds.mass_budget is not None else "")
          + f"; record: {record.name} ({record.n} samples at {record.dt:g} s, PGA {record.pga:.3f} m/s^2); "
          f"method: {method}" + (f" x{substeps}" if substeps > 1 else ""))
    accuracy_note(method, model.building, record, substeps, rho_inf)  # every integrator (bare building)
    designs = [n for n in names if n != "none"]
    if designs:
        for line in design_lines(model, designs):
            print(line)
        print()
    results = {}
    for name in names:
        tmds = None if name == "none" else model.damper_tmds(name)
        results[name] = (tmds, simulate(model.building, tmds, record, method=method, substeps=substeps,
                                        rho_inf=rho_inf))
    base = results["none"][1]
    quantities = list(dict.fromkeys(args.quantity or ["top_displacement"]))
    if "top_displacement" in quantities:
        hdr = f"{'case':<12} {'m_d total':>9} {'peak [m]':>9} {'RMS [m]':>9} {'peak red.':>9} {'RMS red.':>9}"
        print(hdr)
        print("-" * len(hdr))
        for name, (tmds, r) in results.items():
            mt = "-" if tmds is None else f"{ds.thetas(name)[:, 0].sum():.4f}"
            if not r.stable:
                print(f"{name:<12} {mt:>9} {'unstable (see below)':>19}")
                continue
            red = "" if tmds is None or not base.stable else \
                f" {_reduction(r.peak(), base.peak())} {_reduction(r.rms(), base.rms())}"
            print(f"{name:<12} {mt:>9} {r.peak():9.4f} {r.rms():9.4f}{red}")
    for name, (_, r) in results.items():
        if not r.stable:
            print(unstable_note(name, r))
    if "stroke" in quantities:
        print()
        print("damper stroke per damper [m]: peak and RMS over time")
        for name, (tmds, r) in results.items():
            if tmds is None or not r.stable:
                continue
            sm = r.summary("stroke")
            for d, lab, pk, rms in zip(ds.dampers, sm.labels, sm.peak_rows, sm.rms_rows):
                print(f"  {name:<12} {d.name:<12} {lab:>9} peak {pk:8.4f}  RMS {rms:8.4f}")
    if quantities != ["top_displacement"]:
        return _quantities(args, model, record, method, results, quantities, out, None)
    if out:
        series = {name: r.top_disp for name, (_, r) in results.items() if r.stable}
        with atomic_path(out) as tmp, open(tmp, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["time_s"] + [f"top_disp_m[{n}]" for n in series])
            for i, t in enumerate(base.time):
                w.writerow([f"{t:.6g}"] + [f"{series[n][i]:.9e}" for n in series])
        print(f"wrote {out}")
    return 0


def run_suite_multi(args, model, out, plot, helpers) -> int:
    """``simulate`` of a model with several dampers over its record suite: per design of the set (a case name
    every damper has), the median and 84th percentile over the records of the top-floor peak and RMS, their
    reductions against no damper and every damper's peak stroke (median over the records); ``--out`` the long
    format of the single-damper suite (one row per record and design, ``design.robust.CSV_COLUMNS``) with each
    damper's parameters and peak stroke in columns ``...[d<i>@fl<f>]``; every integrator (``--method``)."""
    from tmd_bayes.design.robust import evaluate_designs
    from tmd_bayes.inference.multi import MultiSuiteLikelihood

    ds = model.dampers
    if ds.placed:
        raise UsageError(f"{model.path}: a placed damper ([dampers.NAME] floors) over a record suite is not "
                         f"supported yet (fix its floor)")
    if plot:
        raise UsageError(f"--plot {plot}: time histories are for one record; on a suite use --out FILE.csv")
    if args.units or args.dt:
        raise UsageError("--units/--dt: only with --record")
    method, substeps, rho_inf, names = _run_options(args, model)
    suite = model.suite(progress=True)
    like = MultiSuiteLikelihood(model.building, suite, model.sigma, None, substeps, rho_inf=rho_inf,
                                floors=ds.floors, mass_budget=ds.mass_budget)
    designs = {n: (None if n == "none" else ds.thetas(n)) for n in dict.fromkeys(names)}
    ev = evaluate_designs(like, designs, method=method, progress=True)
    like.close()
    steps = ", ".join(f"{s:g}" for s in suite.steps)
    print(f"building: {model.building.n_floors} floors, {model.building.total_mass / TONNE:g} t; {ds.k} dampers on "
          f"floors {', '.join(str(f) for f in ds.floors)}"
          + (f" (mass budget {ds.mass_budget:g})" if ds.mass_budget is not None else "")
          + f"; suite: {suite.name} ({len(suite)} records, {suite.n:,} samples at steps {steps} s"
          + (f", {suite.components} components, {suite.scaling}" if suite.scaling else "") + f"); method: {method}"
          + (f" x{substeps}" if substeps > 1 else ""))
    shown = [n for n in ev.designs if n != "none"]
    if shown:
        for line in design_lines(model, shown):
            print(line)
        print()
    for line in suite_lines(ev):
        print(line)
    if out:
        helpers["write_long_csv"](out, ev)
        print(f"wrote {out} ({len(ev.designs) * len(suite)} rows: one per record and design)")
    return 0


def suite_lines(ev) -> list[str]:
    """The per-design table of a K-damper suite evaluation: total damper mass, median and 84th percentile over
    the records of the top-floor peak and RMS with their reductions against no damper, then each damper's
    peak stroke (median over the records)."""
    from tmd_bayes.design.robust import suite_row_text

    hdr = (f"{'case':<12} {'m_d total':>9} {'records':>8} {'peak med':>9} {'peak p84':>9} {'RMS med':>9} "
           f"{'RMS p84':>9} {'red. pk med':>11} {'pk p84':>7} {'RMS med':>7} {'RMS p84':>7}")
    lines = [f"top-floor displacement over {len(ev.records)} records [m]: median and 84th percentile over the "
             f"records; reductions of those against no damper", hdr, "-" * len(hdr)]
    for row in ev.summary():
        th = row["theta"]
        mt = "-" if th is None else f"{sum(t[0] for t in th):.4f}"
        lines.append(f"{row['design']:<12} {mt:>9} " + suite_row_text(row))
    lines.append("")
    lines.append("peak stroke per damper [m], median over the records (largest record in brackets)")
    for d, name in enumerate(ev.designs):
        if ev.thetas[d] is None:
            continue
        with np.errstate(all="ignore"):
            med = np.nanmedian(ev.strokes[d], axis=0)
            big = np.nanmax(ev.strokes[d], axis=0)
        lines.append(f"  {name:<12} " + "  ".join(f"{lab} {m:.4f} ({b:.4f})"
                                                  for lab, m, b in zip(ev.damper_labels, med, big)))
    return lines
