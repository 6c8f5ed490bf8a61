"""``tmd-bayes calibrate MODEL --data FILE --out RUN.nc``: Bayesian model updating of the building from its
measured floor accelerations under a known ground motion (time histories), or from identified modal data
(``--modal FILE``); prints the posterior summary with convergence first."""

from __future__ import annotations

import math
import sys

import numpy as np

from tmd_bayes.errors import UsageError
from tmd_bayes.inference.runfile import check_seed

SAMPLERS = ("mh", "nuts")


def register(sub):
    p = sub.add_parser("calibrate", help="infer the building's stiffness / damping / mass multipliers from measured "
                                         "floor accelerations (or modal data)",
                       description="Bayesian model updating: the posterior of the model's [structure] multipliers "
                                   "and of each channel's noise σ given measured absolute floor accelerations under "
                                   "a known ground acceleration (CSV: time_s, ground_m_s2, floor_<k>_m_s2), or given "
                                   "identified natural frequencies and mode-shape components (--modal).")
    p.add_argument("model", metavar="MODEL.toml", help="model file with a [structure] section")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", metavar="FILE.csv", help="measured time histories: time_s, ground_m_s2, "
                                                        "floor_<k>_m_s2 (absolute acceleration, m/s², uniform step)")
    src.add_argument("--modal", metavar="FILE.csv", help="identified modal data: mode, frequency_Hz, frequency_sd_Hz "
                                                         "and optional shape_floor_<k>, shape_floor_<k>_sd")
    p.add_argument("--out", required=True, metavar="RUN.nc", help="the run file (ArviZ InferenceData, netCDF)")
    p.add_argument("--sampler", choices=SAMPLERS, default="mh",
                   help="mh = the hand-written adapted Metropolis-Hastings (default); nuts = PyMC NUTS with the "
                        "exact gradient")
    p.add_argument("--chains", type=int, help="chains (default: [sampler] chains)")
    p.add_argument("--iterations", type=int, help="MH iterations per chain, burn-in included (default: [sampler])")
    p.add_argument("--burn", type=float, help="MH burn-in fraction in [0, 1) (default: [sampler] burn)")
    p.add_argument("--thin", type=int, help="MH: keep every N-th draw after burn-in (default: [sampler] thin)")
    p.add_argument("--draws", type=int, help="NUTS: draws per chain after tuning (default: [pymc] draws)")
    p.add_argument("--tune", type=int, help="NUTS: tuning steps per chain (default: [pymc] tune)")
    p.add_argument("--seed", type=int, help="seed (default: [sampler] seed)")
    p.add_argument("--processes", type=int, help="MH worker processes (default: min(chains, CPUs))")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def _check_args(args):
    for name in ("chains", "iterations", "thin", "draws", "processes"):
        v = getattr(args, name)
        if v is not None and v < 1:
            raise UsageError(f"--{name} {v}: must be >= 1")
    if args.tune is not None and args.tune < 0:
        raise UsageError(f"--tune {args.tune}: must be >= 0")
    if args.burn is not None and not 0.0 <= args.burn < 1.0:
        raise UsageError(f"--burn {args.burn:g}: must be a fraction in [0, 1)")
    check_seed(args.seed)
    if args.sampler == "mh":
        for name in ("draws", "tune"):
            if getattr(args, name) is not None:
                raise UsageError(f"--{name} applies to --sampler nuts; for mh use --iterations and --burn")
    else:
        for name in ("iterations", "burn", "thin", "processes"):
            if getattr(args, name) is not None:
                raise UsageError(f"--{name} applies to --sampler mh; for nuts use --draws and --tune")


def print_calibration(idata, file=None) -> None:
    """Convergence first, then mean, sd and 94 % HDI of every multiplier, σ and the derived periods."""
    import arviz as az

    file = file or sys.stdout
    a = idata.posterior.attrs
    conv = bool(a.get("converged", 0))
    rh, es = float(a.get("rhat_max", math.nan)), float(a.get("ess_bulk_min", math.nan))
    if not conv:
        print(f"NOT CONVERGED: max R-hat {rh:.3f} (need <= 1.01), min bulk ESS {es:.0f} (need >= 400); the "
              f"numbers below are not findings: run longer (--iterations / --draws) or more chains", file=file)
    else:
        print(f"converged: max R-hat {rh:.3f}, min bulk ESS {es:.0f}", file=file)
    names = [v for v in idata.posterior.data_vars]
    df = az.summary(idata, var_names=names, hdi_prob=0.94, round_to="none", kind="all" if idata.posterior.sizes["chain"] > 1
                    else "stats")
    cols = [c for c in ("mean", "sd", "hdi_3%", "hdi_97%", "ess_bulk", "r_hat") if c in df.columns]
    width = max(len(str(i)) for i in df.index) + 2
    print(f"{'':{width}}" + "".join(f"{c:>10}" for c in cols), file=file)
    for name, row in df.iterrows():
        cells = []
        for c in cols:
            v = float(row[c])
            cells.append(f"{v:>10.0f}" if c == "ess_bulk" and math.isfinite(v) else
                         f"{v:>10.3f}" if c == "r_hat" else f"{v:>10.4f}")
        print(f"{str(name):<{width}}" + "".join(cells), file=file)
    nom = a.get("nominal_periods_s")
    if nom is not None:
        nom = np.atleast_1d(nom)
        post = idata.posterior["period"].mean(("chain", "draw")).values
        print("periods (s), nominal -> posterior mean: " +
              ", ".join(f"T{i + 1} {nom[i]:.4f} -> {post[i]:.4f}" for i in range(min(len(nom), len(post)))),
              file=file)


def run(args) -> int:
    from tmd_bayes.config import ConfigError, load_model
    from tmd_bayes.fileio import check_output_path
    from tmd_bayes.inference.calibrate_run import calibrate
    from tmd_bayes.inference.runfile import save_run

    _check_args(args)
    model = load_model(args.model)
    structure = model.extra.get("structure")
    if structure is None:
        raise ConfigError(f"{args.model}: no [structure] section: declare the building parameters to calibrate "
                          f"([structure.stiffness_scale], ...)")
    data_path = args.data or args.modal
    out = check_output_path(args.out, "--out", inputs=model.input_files() + [data_path])
    noise = model.extra.get("calibration", {}).get("noise")
    s = model.sampler
    chains = args.chains if args.chains is not None else s.chains
    seed = args.seed if args.seed is not None else s.seed
    pym = model.extra.get("pymc", {})
    kw = dict(sampler=args.sampler, chains=chains, seed=seed, progress=not args.no_progress,
              iterations=args.iterations or s.iterations, burn=args.burn if args.burn is not None else s.burn,
              thin=args.thin or s.thin, draws=args.draws or pym.get("draws", 1000),
              tune=args.tune if args.tune is not None else pym.get("tune", 1000), processes=args.processes)
    attrs = dict(model_path=str(args.model), model_toml=model.text, data_file=str(data_path),
                 command="tmd-bayes calibrate " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["calibrate"] else "")
    if args.data:
        from tmd_bayes.inference.calibration import CalibrationLikelihood, read_calibration_csv

        data = read_calibration_csv(args.data, model.building)
        lik = CalibrationLikelihood(structure, data, model.method, model.substeps)
        print(f"calibrating {structure.ndim} multipliers ({', '.join(g.name + (' per story' if g.per_story else '') for g in structure.groups)}) "
              f"and σ of {lik.n_channels} channels from {data.n} samples at {data.dt:g} s ({args.sampler})")
        idata = calibrate(lik, noise, attrs=attrs, **kw)
    else:
        from tmd_bayes.inference.modal_calibration import ModalLikelihood, calibrate_modal, read_modal_csv

        mdata = read_modal_csv(args.modal, model.building)
        lik = ModalLikelihood(structure, mdata)
        print(f"calibrating {structure.ndim} multipliers from {mdata.n_modes} identified modes "
              f"({mdata.n_shape} mode-shape components) ({args.sampler})")
        idata = calibrate_modal(lik, attrs=attrs, **kw)
    save_run(idata, out)
    print_calibration(idata)
    print(f"wrote {out}")
    return 0
