"""``tmd-bayes integrators``: work-precision table and figure of RK4, Newmark, central difference and
generalized-α (and OpenSeesPy's Newmark when installed) on the model's building under its record."""

from __future__ import annotations

import argparse
from pathlib import Path

from tmd_bayes.config import load_model
from tmd_bayes.errors import UsageError
from tmd_bayes.fileio import PNG, atomic_path, check_output_path, csv_kind, same_target
from tmd_bayes.physics.records import NAMED_RECORDS, resolve_record
from tmd_bayes.workflows.work_precision import DEFAULT_SUBSTEPS, WP_METHODS, format_table, work_precision, write_csv


def register(sub):
    p = sub.add_parser("integrators", help="work-precision of RK4, Newmark, central difference, generalized-alpha",
                       description="Relative error of the top-floor peak and RMS against the exact solution vs CPU "
                                   "time, for each integrator at substeps 1, 2, 4, 8, 16, on the model's building "
                                   "and record (with the model's literature TMD unless --tmd says otherwise); "
                                   "OpenSeesPy's Newmark as an extra row when it is installed.")
    p.add_argument("model", nargs="?", default=None, metavar="MODEL.toml",
                   help="model file (default: models/paper_10story.toml)")
    p.add_argument("--record", metavar="PATH", help="record file or shipped name instead of the model's")
    p.add_argument("--units", help="units of --record values (g, m/s2, cm/s2)")
    p.add_argument("--dt", type=float, help="time step of a one-column --record file, s")
    p.add_argument("--tmd", metavar="CASE", default=None,
                   help="none | a case of the model file | md=FRAC,kd=MN/m,cd=MN·s/m (default: reference if the "
                        "model has it, else none)")
    p.add_argument("--substeps", metavar="LIST", default=",".join(map(str, DEFAULT_SUBSTEPS)),
                   help="comma-separated substep counts (default 1,2,4,8,16)")
    p.add_argument("--methods", metavar="LIST", default=",".join(WP_METHODS),
                   help=f"comma-separated subset of {', '.join(WP_METHODS)}")
    p.add_argument("--rho-inf", type=float, default=None, metavar="RHO",
                   help="generalized-alpha's spectral radius at infinity (default: the model's, else 0.9)")
    p.add_argument("--no-opensees", action="store_true", help="leave out the OpenSeesPy rows even if installed")
    p.add_argument("--plot", metavar="FILE.png", help="write the work-precision figure")
    p.add_argument("--out", metavar="DIR", help="write work_precision.csv and work_precision.png into DIR")
    p.set_defaults(func=run)


def _int_list(text, opt):
    try:
        vals = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise UsageError(f"{opt} {text}: give comma-separated positive integers") from None
    if not vals or any(v < 1 for v in vals):
        raise UsageError(f"{opt} {text}: give comma-separated positive integers")
    return tuple(vals)


def run(args: argparse.Namespace) -> int:
    from tmd_bayes.commands.simulate import parse_case

    model = load_model(args.model)
    substeps = _int_list(args.substeps, "--substeps")
    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    bad = [m for m in methods if m not in WP_METHODS]
    if bad or not methods:
        raise UsageError(f"--methods {args.methods}: unknown method {bad[0] if bad else ''!r}; "
                         f"use {', '.join(WP_METHODS)}")
    rho_inf = args.rho_inf if args.rho_inf is not None else model.rho_inf
    if not 0 <= rho_inf <= 1:
        raise UsageError(f"--rho-inf {rho_inf:g}: must be in [0, 1]")
    from dataclasses import fields

    from tmd_bayes.workflows.work_precision import WPRow

    inputs = model.input_files() + ([args.record] if args.record and args.record not in NAMED_RECORDS else [])
    plot = check_output_path(args.plot, "--plot", kind=PNG, inputs=inputs) if args.plot else None
    out = None
    if args.out:
        out = Path(args.out)
        if not out.is_dir():
            raise UsageError(f"--out {out}: no such folder")
        held = next((i for i in inputs if same_target(Path(i).parent, out)), None)
        if held is not None:  # as a report folder: an output folder never holds an input
            raise UsageError(f"--out {out}: holds the input {held}; an output never replaces an input (give "
                             f"another folder)")
        wp_csv = csv_kind("work-precision", ",".join(f.name for f in fields(WPRow)))
        check_output_path(out / "work_precision.csv", "--out", kind=wp_csv, inputs=inputs)
        if plot is None or not same_target(plot, out / "work_precision.png"):
            check_output_path(out / "work_precision.png", "--out", kind=PNG, inputs=inputs)
    record = resolve_record(args.record, units=args.units, dt=args.dt) if args.record else model.record()
    name = args.tmd or ("reference" if "reference" in model.cases else "none")
    case = parse_case(name, model)
    tmd = None if case is None else model.tmd(case)
    from tmd_bayes.physics.simulate import check_work, estimate_seconds

    ndof = model.building.n_floors + (tmd is not None)
    work = estimate_seconds("exact", ndof, record.n) + sum(
        estimate_seconds(m, ndof, record.n, s, loop=True) for m in methods for s in substeps)
    check_work(work, f"--substeps {args.substeps}: {len(methods)} methods x {len(substeps)} substep counts on "
                     f"{ndof} DOF over {record.n:,} samples")
    wp = work_precision(model.building, tmd, record, methods=methods, substeps=substeps, rho_inf=rho_inf,
                        with_opensees=not args.no_opensees, tmd_name=name)
    print(f"building: {wp.building}; TMD: {wp.tmd}; record: {wp.record}")
    print(f"exact (first-order hold): top-floor peak {wp.exact_peak_m:.6f} m, RMS {wp.exact_rms_m:.6f} m, "
          f"CPU {wp.exact_cpu_s:.3f} s; OpenSeesPy: {wp.opensees}")
    print(format_table(wp))
    p = wp.paper_row
    if p is not None and p.stable:
        print(f"the paper's RK4 at the record step ({p.h_s:g} s): peak {p.peak_rel_err:.1e}, RMS "
              f"{p.rms_rel_err:.1e} relative to the exact solution")
    if plot or out:
        from tmd_bayes.report.figures import work_precision_figure

        fig = work_precision_figure(wp.rows, title=f"{wp.building}, TMD {wp.tmd}, {wp.record}")
        targets = ([plot] if plot else []) + ([out / "work_precision.png"] if out else [])
        for t in targets:
            with atomic_path(t) as tmp:
                fig.savefig(tmp, dpi=110, format="png")
            print(f"wrote {t}")
    if out:
        with atomic_path(out / "work_precision.csv") as tmp:
            write_csv(wp, tmp)
        print(f"wrote {out / 'work_precision.csv'}")
    return 0
