"""``tmd-bayes simulate``: the response for no TMD, the literature TMD and the paper's optimum: the top-floor
displacement by default, or any response quantity (``--quantity``: drift, floor acceleration, base shear,
the damper's stroke, every floor's displacement)."""

from __future__ import annotations

import argparse
import csv
import textwrap

from tmd_bayes.commands.simulate_multi import integrator_options
from tmd_bayes.config import TMDCase, load_model
from tmd_bayes.errors import UsageError
from tmd_bayes.fileio import PNG, atomic_path, check_output_path, csv_kind, same_target
from tmd_bayes.physics.quantities import QUANTITIES
from tmd_bayes.physics.records import NAMED_RECORDS, resolve_record
from tmd_bayes.physics.simulate import METHODS, simulate
from tmd_bayes.physics.structure import TONNE

DEFAULT_CASES = ("none", "reference", "paper")
#: the CSV ``--out`` writes (an existing file is replaced only when it is one of these)
SIMULATE_CSV = csv_kind("simulate", "time_s,")  # every simulate CSV: time, then one column per series


def register(sub):
    p = sub.add_parser("simulate", help="simulate the building under the record for several TMD designs",
                       description="Top-floor displacement of the model's building under its record, one case "
                                   "per --tmd; prints peak and RMS and the reduction against no TMD.")
    p.add_argument("model", nargs="?", default=None, metavar="MODEL.toml",
                   help="model file (default: models/paper_10story.toml)")
    p.add_argument("--tmd", action="append", metavar="CASE",
                   help="none | a case of the model file (reference, paper) | md=FRAC,kd=MN/m,cd=MN·s/m "
                        "(md_t=TONNES instead of md); repeatable; default: none, reference, paper")
    p.add_argument("--record", metavar="PATH", help="record file or shipped name instead of the model's")
    p.add_argument("--units", help="units of --record values (g, m/s2, cm/s2)")
    p.add_argument("--dt", type=float, help="time step of a one-column --record file, s")
    p.add_argument("--method", choices=METHODS, default=None,
                   help="rk4 (paper), exact first-order-hold discretization, newmark (average acceleration), "
                        "newmark-linear, central-difference or generalized-alpha (default: the model's)")
    p.add_argument("--substeps", type=int, default=None, help="integrator steps per record sample")
    p.add_argument("--rho-inf", type=float, default=None, metavar="RHO",
                   help="generalized-alpha's spectral radius at infinity, in [0, 1] (default: the model's "
                        "[simulation] rho_inf, else 0.9)")
    p.add_argument("--quantity", action="append", choices=QUANTITIES, metavar="Q",
                   help="response quantity: " + " | ".join(QUANTITIES) + "; repeatable; peak and RMS per case "
                        "with the story or floor of the peak, and their reduction against no TMD (default: "
                        "top_displacement, the paper's)")
    p.add_argument("--out", metavar="FILE.csv", help="write time and the top-floor displacement of each case "
                                                     "(with --quantity: every row of each quantity)")
    p.add_argument("--plot", metavar="FILE.png", help="draw the top-floor time histories (Figs. 7-8); with a "
                   "--quantity other than top_displacement: the peak-drift and peak-acceleration envelopes over "
                   "the height")
    p.set_defaults(func=run)


def parse_case(text: str, model) -> TMDCase | None:
    """``none``, a case name of the model, or ``md=..,kd=..,cd=..`` (paper units)."""
    if text == "none":
        return None
    if "=" not in text:
        if text not in model.cases:
            raise UsageError(f"--tmd {text}: unknown case; use none, {', '.join(model.cases)} or md=..,kd=..,cd=..")
        return model.cases[text]
    vals = {}
    for part in text.split(","):
        key, _, val = part.partition("=")
        key = key.strip()
        if key not in ("md", "md_t", "kd", "cd"):
            raise UsageError(f"--tmd {text}: unknown key {key!r}; use md (fraction) or md_t (t), kd (MN/m), cd (MN·s/m)")
        try:
            vals[key] = float(val)
        except ValueError:
            raise UsageError(f"--tmd {text}: {key} = {val!r} is not a number") from None
    if ("md" in vals) == ("md_t" in vals) or "kd" not in vals or "cd" not in vals:
        raise UsageError(f"--tmd {text}: give md (or md_t), kd and cd")
    md = vals["md"] if "md" in vals else vals["md_t"] * TONNE / model.building.total_mass
    for k, v in (("md", md), ("kd", vals["kd"])):
        if not v > 0:
            raise UsageError(f"--tmd {text}: {k} must be > 0")
    if not vals["cd"] >= 0:
        raise UsageError(f"--tmd {text}: cd must be >= 0")
    return TMDCase(text, md, vals["kd"], vals["cd"], "command line")


def _reduction(value: float, base: float) -> str:
    """``  42.6%`` (1 - value/base), or ``-`` when the baseline does not move."""
    return f"{100 * (1 - value / base):8.1f}%" if base > 0 else f"{'-':>9}"


def _num(v: float, width: int, decimals: int) -> str:
    """``v`` fixed-point in ``width`` characters; a value that would print as 0 or overflow in 3 significant
    digits instead."""
    txt = f"{v:{width}.{decimals}f}"
    if (v != 0 and abs(v) < 0.5 * 10.0 ** -decimals) or len(txt) > width:
        txt = f"{v:{width}.3g}"
    return txt


def unstable_note(name: str, r) -> str:
    """One line saying why a case could not be integrated, with the options that help."""
    if r.reason:  # the method's own stability limit, naming the substeps that help
        text = f"{name}: {r.reason} (--substeps N; --method exact has no such limit)"
    else:
        text = (f"{name}: RK4 is unstable at h = {r.dt / r.substeps:g} s (spectral radius {r.spectral_radius:.3g} "
                f"> 1); try --substeps N or --method exact")
    return textwrap.fill(text, width=100, initial_indent="  ",
                         subsequent_indent="    ", break_on_hyphens=False)


def format_table(results: dict, total_mass: float, base) -> tuple[list[str], list[str]]:
    """The table's lines (the case column as wide as the longest name) and one note line per unstable case.

    ``results``: name -> (TMDCase or None, Response); ``base``: the no-TMD Response.
    """
    w = max(12, *(len(n) for n in results))
    hdr = f"{'case':<{w}} {'m_d [-]':>8} {'m_d [t]':>8} {'k_d MN/m':>9} {'c_d MN·s/m':>10} {'peak [m]':>9} " \
          f"{'RMS [m]':>9} {'peak red.':>9} {'RMS red.':>9}"
    lines, notes = [hdr, "-" * len(hdr)], []
    for name, (case, r) in results.items():
        if case is None:
            params = f"{'-':>8} {'-':>8} {'-':>9} {'-':>10}"
        else:
            mt = case.md_frac * total_mass / TONNE
            params = (f"{_num(case.md_frac, 8, 4)} {_num(mt, 8, 2)} {_num(case.kd_MN_m, 9, 4)} "
                      f"{_num(case.cd_MNs_m, 10, 4)}")
        if not r.stable:
            lines.append(f"{name:<{w}} {params} {'unstable (see below)':>19}")
            notes.append(unstable_note(name, r))
            continue
        pk, rms = r.peak(), r.rms()
        red = "" if case is None or not base.stable else f" {_reduction(pk, base.peak())} {_reduction(rms, base.rms())}"
        lines.append(f"{name:<{w}} {params} {pk:9.4f} {rms:9.4f}{red}")
    return lines, notes


def check_cases_work(building, record, method, substeps, cases) -> None:
    """Refuse before anything runs when the cases cannot finish in reasonable time
    (:func:`tmd_bayes.physics.simulate.estimate_seconds` summed over the cases, plus the accuracy check)."""
    from tmd_bayes.physics.simulate import check_work, estimate_seconds

    n = building.n_floors
    total = sum(estimate_seconds(method, n + (c is not None), record.n, substeps) for c in cases)
    total += estimate_seconds(method, n, record.n, substeps, accuracy=True)  # the accuracy check
    opt = f"--substeps {substeps}: " if substeps > 1 else f"[building] floors = {n}: "
    check_work(total, f"{opt}{len(cases)} case{'s' if len(cases) > 1 else ''} of {method}"
               + (f" x{substeps}" if substeps > 1 else "") + f" on {n} floors over {record.n:,} samples")


def accuracy_note(method, building, record, substeps, rho_inf) -> None:
    """Print the integrator's top-floor error on this record against the exact discretization (bare
    building; :func:`tmd_bayes.physics.accuracy.accuracy_lines`), and a warning naming the substeps that would
    meet the tolerance when it is above (every method but ``exact``)."""
    from tmd_bayes.physics.accuracy import accuracy_lines

    for line in accuracy_lines(method, building, record, substeps, rho_inf=rho_inf):
        print(line)


def run(args: argparse.Namespace) -> int:
    model = load_model(args.model, dampers_ok=True)
    inputs = model.input_files() + ([args.record] if args.record and args.record not in NAMED_RECORDS else [])
    if args.out and args.plot and same_target(args.out, args.plot):
        raise UsageError(f"--plot {args.plot}: is also --out {args.out}; give two different files")
    suite = model.is_suite and not args.record
    if suite:
        from tmd_bayes.design.robust import CSV_COLUMNS

        kind = csv_kind("suite", ",".join(CSV_COLUMNS))  # the long format: one row per record and design
    else:
        kind = SIMULATE_CSV
    out = check_output_path(args.out, "--out", kind=kind, inputs=inputs) if args.out else None
    plot = check_output_path(args.plot, "--plot", kind=PNG, inputs=inputs) if args.plot else None
    if model.dampers is not None:  # two or more dampers ([dampers])
        from tmd_bayes.commands.simulate_multi import run_multi

        return run_multi(args, model, out, plot, dict(quantities=_quantities, reduction=_reduction,
                                                      accuracy_note=accuracy_note, unstable_note=unstable_note,
                                                      write_long_csv=write_long_csv))
    if suite:
        return run_suite(args, model, out, plot)
    record = resolve_record(args.record, units=args.units, dt=args.dt) if args.record else model.record()
    method, substeps, rho_inf = integrator_options(args, model)
    names = args.tmd or list(DEFAULT_CASES)
    cases = [(n, parse_case(n, model)) for n in names]
    if not any(c is None for _, c in cases):
        cases.insert(0, ("none", None))  # the baseline for reductions
    check_cases_work(model.building, record, method, substeps, [c for _, c in cases])
    print(f"building: {model.building.n_floors} floors, {model.building.total_mass / TONNE:g} t; record: "
          f"{record.name} ({record.n} samples at {record.dt:g} s, PGA {record.pga:.3f} m/s^2); "
          f"method: {method}" + (f" x{substeps}" if substeps > 1 else "")
          + (f" (rho_inf {rho_inf:g})" if method == "generalized-alpha" else ""))
    accuracy_note(method, model.building, record, substeps, rho_inf)
    results = {}
    for name, case in cases:
        tmd = None if case is None else model.tmd(case)
        results[name] = (case, simulate(model.building, tmd, record, method=method, substeps=substeps,
                                             rho_inf=rho_inf))
    base = results["none"][1]
    lines, notes = format_table(results, model.building.total_mass, base)
    if args.quantity is None or "top_displacement" in args.quantity:
        for line in lines:
            print(line)
    for note in notes:
        print(note)
    quantities = list(dict.fromkeys(args.quantity or ["top_displacement"]))
    if quantities != ["top_displacement"]:
        return _quantities(args, model, record, method, results, quantities, out, plot)
    series = {name: r.top_disp for name, (_, r) in results.items() if r.stable}
    if out:
        with atomic_path(out) as tmp, open(tmp, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["time_s"] + [f"top_disp_m[{n}]" for n in series])
            for i, t in enumerate(base.time):
                w.writerow([f"{t:.6g}"] + [f"{series[n][i]:.9e}" for n in series])
        print(f"wrote {out}")
    if plot:
        from tmd_bayes.report.plotting import plot_time_histories

        fig = plot_time_histories(base.time, series, title=f"top floor under {record.name} ({method})")
        with atomic_path(plot) as tmp:
            fig.savefig(tmp, dpi=110, format="png")
        print(f"wrote {plot}")
    return 0


#: how each quantity is shown: (title, unit shown, factor from SI, decimals)
SHOW = {"top_displacement": ("top-floor displacement", "m", 1.0, 4),
        "displacement": ("floor displacement (every floor)", "m", 1.0, 4),
        "drift": ("inter-story drift (every story)", "mm", 1e3, 2),
        "drift_ratio": ("inter-story drift ratio (every story)", "%", 100.0, 3),
        "acceleration": ("absolute floor acceleration (every floor)", "m/s^2", 1.0, 3),
        "base_shear": ("base shear", "MN", 1e-6, 3),
        "stroke": ("damper stroke (damper minus its floor)", "m", 1.0, 4)}


def quantity_summaries(results: dict, quantities, story_heights) -> dict:
    """``{quantity: {case: QuantitySummary or None}}`` (None: unstable, or a stroke without a damper)."""
    out = {}
    for q in quantities:
        out[q] = {}
        for name, (case, r) in results.items():
            ok = r.stable and not (q == "stroke" and case is None)
            out[q][name] = r.summary(q, story_heights if q == "drift" else None) if ok else None
    return out


def quantity_table(q: str, summaries: dict, base_name="none") -> list[str]:
    """Peak and RMS of one quantity per case, the story or floor where each occurs, reductions vs no TMD."""
    key = "drift_ratio" if q == "drift" and any(s is not None and s.unit == "-" for s in summaries.values()) else q
    title, unit, f, dec = SHOW[key]
    w = max(12, *(len(n) for n in summaries))
    lines = [f"{title} [{unit}]: peak and RMS over time; 'at': the story or floor of the largest",
             f"{'case':<{w}} {'peak':>10} {'at':>9} {'RMS':>10} {'at':>9} {'peak red.':>9} {'RMS red.':>9}"]
    lines.append("-" * len(lines[-1]))
    base = summaries.get(base_name)
    for name, s in summaries.items():
        if s is None:
            lines.append(f"{name:<{w}} {'-':>10}")
            continue
        red = ""
        if base is not None and name != base_name:
            red = f" {100 * (1 - s.peak / base.peak):8.1f}% {100 * (1 - s.rms / base.rms):8.1f}%"
        lines.append(f"{name:<{w}} {_num(s.peak * f, 10, dec)} {s.peak_at:>9} {_num(s.rms * f, 10, dec)} "
                     f"{s.rms_at:>9}{red}")
    return lines


def _quantities(args, model, record, method, results, quantities, out, plot) -> int:
    heights = model.story_heights
    summaries = quantity_summaries(results, quantities, heights)
    for q in quantities:
        if q == "top_displacement":  # the table above
            continue
        print()
        for line in quantity_table(q, summaries[q]):
            print(line)
    stable = {n: (c, r) for n, (c, r) in results.items() if r.stable}
    if out:
        cols, data = [], []
        for q in quantities:
            for name, (case, r) in stable.items():
                if q == "stroke" and case is None:
                    continue
                y = r.quantity(q, heights if q == "drift" else None)
                unit = "-" if q == "drift" and heights is not None else {"acceleration": "m_per_s2",
                                                                         "base_shear": "N"}.get(q, "m")
                for j, lab in enumerate(r.summary(q, heights if q == "drift" else None).labels):
                    cols.append(f"{q}_{unit}[{lab}][{name}]")
                    data.append(y[:, j])
        base = next(iter(results.values()))[1]
        with atomic_path(out) as tmp, open(tmp, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["time_s"] + cols)
            for i, t in enumerate(base.time):
                w.writerow([f"{t:.6g}"] + [f"{c[i]:.9e}" for c in data])
        print(f"wrote {out}")
    if plot:
        from tmd_bayes.report.plotting import plot_envelopes

        env = {name: {"drift": r.summary("drift", heights).peak_rows,
                      "acceleration": r.summary("acceleration").peak_rows} for name, (_, r) in stable.items()}
        label, scale = ("peak inter-story drift ratio [%]", 100.0) if heights is not None else \
            ("peak inter-story drift [mm]", 1e3)
        fig = plot_envelopes(env, pga=record.pga, drift_label=label, drift_scale=scale,
                             title=f"envelopes over the height under {record.name} ({method})")
        with atomic_path(plot) as tmp:
            fig.savefig(tmp, dpi=110, format="png")
        print(f"wrote {plot}")
    return 0


def suite_summary_lines(ev, total_mass) -> list[str]:
    """The per-design table of a suite evaluation (median and 84th percentile over the records)."""
    from tmd_bayes.design.robust import suite_row_text

    hdr = (f"{'case':<12} {'m_d [-]':>8} {'k_d MN/m':>9} {'c_d MN·s/m':>10} {'records':>8} "
           f"{'peak med':>9} {'peak p84':>9} {'RMS med':>9} {'RMS p84':>9} "
           f"{'red. pk med':>11} {'pk p84':>7} {'RMS med':>7} {'RMS p84':>7}")
    lines = [hdr, "-" * len(hdr)]
    for row in ev.summary():
        th = row["theta"]
        params = f"{'-':>8} {'-':>9} {'-':>10}" if th is None else f"{th[0]:8.4f} {th[1]:9.4f} {th[2]:10.4f}"
        lines.append(f"{row['design']:<12} {params} " + suite_row_text(row))
    return lines


def write_long_csv(path, ev) -> None:
    """One row per record and design (``design.robust.CSV_COLUMNS``; several dampers: and their per-damper
    columns, ``SuiteEvaluation.columns``), written atomically."""
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(ev.columns))
        w.writeheader()
        for row in ev.long_rows():
            w.writerow({k: (f"{v:.9g}" if isinstance(v, float) else v) for k, v in row.items()})


def run_suite(args, model, out, plot) -> int:
    """``simulate`` on a record suite: per design, statistics over the records; ``--out`` long format."""
    from tmd_bayes.design.robust import evaluate_designs
    from tmd_bayes.inference.suite import SuiteLikelihood

    if plot:
        raise UsageError(f"--plot {plot}: time histories are for one record; on a suite use --out FILE.csv "
                         f"(or tmd-bayes robust for box plots)")
    if args.units or args.dt:
        raise UsageError("--units/--dt: only with --record")
    method, substeps, rho_inf = integrator_options(args, model)
    names = args.tmd or ["none", *model.cases]  # default: every case of the model file
    cases = [(n, parse_case(n, model)) for n in names]
    suite = model.suite(progress=True)
    like = SuiteLikelihood(model.building, suite, model.sigma, model.tmd_floor, substeps,
                           method="rk4" if method == "exact" else method, rho_inf=rho_inf)
    designs = {n: (None if c is None else c.theta) for n, c in cases}
    ev = evaluate_designs(like, designs, method=method, progress=True)
    like.close()
    steps = ", ".join(f"{s:g}" for s in suite.steps)
    print(f"building: {model.building.n_floors} floors, {model.building.total_mass / TONNE:g} t; suite: "
          f"{suite.name} ({len(suite)} records, {suite.n:,} samples at steps {steps} s"
          + (f", {suite.components} components, {suite.scaling}" if suite.scaling else "") + f"); method: {method}"
          + (f" x{substeps}" if substeps > 1 else ""))
    print(f"top-floor displacement over {len(suite)} records [m]: median and 84th percentile over the records; "
          f"reductions of those against no TMD")
    for line in suite_summary_lines(ev, model.building.total_mass):
        print(line)
    if out:
        write_long_csv(out, ev)
        print(f"wrote {out} ({len(ev.designs) * len(suite)} rows: one per record and design)")
    return 0
