"""``tmd-bayes baselines``: classical, H2 and deterministic optima beside the literature and paper designs."""

from __future__ import annotations

import argparse
import csv

import numpy as np

from tmd_bayes.design.baselines import baseline_designs, first_mode
from tmd_bayes.config import load_model
from tmd_bayes.errors import UsageError
from tmd_bayes.fileio import atomic_path, check_output_path, csv_kind
from tmd_bayes.inference.likelihood import Likelihood
from tmd_bayes.physics.structure import TONNE


def register(sub):
    p = sub.add_parser("baselines", help="Den Hartog, Warburton, H2, J-optimum and MAP designs in one table",
                       description="One row per damper design (Den Hartog, Warburton, H2-optimal, misfit "
                                   "optimum at fixed m_d, MAP, the literature TMD, the paper's MCMC pick, no "
                                   "TMD) with its peak and RMS top-floor displacement and misfit J under the "
                                   "model's record.")
    p.add_argument("model", nargs="?", default=None, metavar="MODEL.toml",
                   help="model file (default: models/paper_10story.toml)")
    p.add_argument("--md-fraction", type=float, default=None, metavar="F",
                   help="damper mass of the fixed-mass designs as a fraction of the building mass "
                        "(default: the model's reference case, 108 t = 0.03 in the paper's model)")
    p.add_argument("--out", metavar="FILE.csv", help="also write the table as CSV")
    p.set_defaults(func=run)


#: the CSV ``--out`` writes (an existing file is replaced only when it is one of these)
BASELINES_CSV = csv_kind("baselines", "design,m_d_fraction,")

HEADER = ("design", "m_d [-]", "m_d [t]", "k_d [MN/m]", "c_d [MN·s/m]", "peak [m]", "RMS [m]", "J")


def format_table(rows, total_mass: float) -> list[str]:
    """Fixed-width lines of the table (the design's name first)."""
    w = max(len(HEADER[0]), *(len(r.name) for r in rows))
    head = f"{HEADER[0]:<{w}} " + " ".join(f"{h:>12}" for h in HEADER[1:])
    lines = [head, "-" * len(head)]
    for r in rows:
        if r.theta is None:
            par = " ".join(f"{'-':>12}" for _ in range(4))
        else:
            md, kd, cd = r.theta
            par = f"{md:12.5f} {md * total_mass / TONNE:12.2f} {kd:12.4f} {cd:12.4f}"
        lines.append(f"{r.name:<{w}} {par} {r.peak:12.5f} {r.rms:12.5f} {r.J:12.4f}")
    return lines


def run(args: argparse.Namespace) -> int:
    model = load_model(args.model)
    out = check_output_path(args.out, "--out", kind=BASELINES_CSV, inputs=model.input_files()) if args.out else None
    if args.md_fraction is not None and not 0 < args.md_fraction < 1:
        raise UsageError(f"--md-fraction {args.md_fraction}: must be in (0, 1)")
    L = Likelihood.from_model(model)
    record = L.record
    mode = first_mode(L.building, L.tmd_floor)
    print(f"building: {L.building.n_floors} floors, {L.building.total_mass / TONNE:g} t; first mode "
          f"omega1 = {mode.omega:.4f} rad/s (T1 = {2 * np.pi / mode.omega:.4f} s), modal mass at the damper's "
          f"floor M1 = {mode.modal_mass / TONNE:.1f} t")
    print(f"record: {record.name} ({record.n} samples at {record.dt:g} s); sigma = {L.sigma:g} m; "
          f"peak/RMS: {model.method}, J = sum x_top^2/(2 sigma^2) with RK4")
    rows = baseline_designs(model, likelihood=L, md_frac=args.md_fraction)
    for line in format_table(rows, L.building.total_mass):
        print(line)
    for r in rows:
        if r.note:
            print(f"  {r.name}: {r.note}")
    if out:
        with atomic_path(out) as tmp, open(tmp, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["design", "m_d_fraction", "m_d_t", "k_d_MN_per_m", "c_d_MNs_per_m", "peak_m", "rms_m", "J"])
            for r in rows:
                par = [""] * 4 if r.theta is None else [f"{r.theta[0]:.8g}",
                                                        f"{r.theta[0] * L.building.total_mass / TONNE:.6g}",
                                                        f"{r.theta[1]:.8g}", f"{r.theta[2]:.8g}"]
                w.writerow([r.name, *par, f"{r.peak:.8g}", f"{r.rms:.8g}", f"{r.J:.8g}"])
        print(f"wrote {out}")
    return 0
