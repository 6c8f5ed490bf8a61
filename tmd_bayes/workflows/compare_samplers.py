"""Effective samples per second of NUTS, DEMetropolisZ and the hand-written MH on one model.

Run as ``tmd-bayes compare-samplers [MODEL.toml]`` (default: the paper problem). Every
sampler uses the same likelihood (:class:`~tmd_bayes.inference.likelihood.Likelihood`), the same priors,
the same start values and the same number of chains and worker processes; the wall time of each
run includes its tuning / burn-in (but not the one-off compilation, which the warm-up run absorbs).

Samplers (``--samplers``, comma separated):

* ``nuts``           PyMC NUTS with the exact adjoint gradient of the RK4 recurrence;
* ``demetropolisz``  PyMC DEMetropolisZ (gradient-free);
* ``metropolis``     PyMC Metropolis (one coordinate at a time);
* ``nutpie``         nutpie's compiled NUTS on the same PyMC model and Op (optional: ``pip install nutpie``);
  its model is compiled at every run, and that compile is left out of its wall time like the others';
* ``mh``             the hand-written MH with the paper's step 0.005 per parameter;
* ``mh-adapt``       the same with covariance adaptation during burn-in.

Printed: per sampler the wall time, the bulk ESS of each parameter, min ESS / s, R-hat and the
number of divergences (NUTS); then the posterior mean, sd and 94 % HDI of every sampler side by
side, beside the exact posterior mean and sd from a grid (:mod:`tmd_bayes.inference.grid`, ``--grid N``)
and each sampler's distance from it in MCSE. ESS and R-hat are ArviZ's (rank-normalised).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass

import numpy as np

from tmd_bayes.config import PARAM_NAMES, load_model
from tmd_bayes.inference.likelihood import Likelihood

__all__ = ["SamplerRun", "run_sampler", "ess_table", "summary_table", "main"]

DEFAULT_SAMPLERS = ("nuts", "demetropolisz", "mh", "mh-adapt")


def default_samplers() -> tuple[str, ...]:
    """:data:`DEFAULT_SAMPLERS`, with ``nutpie`` after ``nuts`` where nutpie is installed."""
    import importlib.util

    if importlib.util.find_spec("nutpie") is None:
        return DEFAULT_SAMPLERS
    return DEFAULT_SAMPLERS[:1] + ("nutpie",) + DEFAULT_SAMPLERS[1:]


@dataclass(frozen=True)
class SamplerRun:
    """One sampler's run: its InferenceData, wall time (s) and the settings that produced it."""

    name: str
    idata: object
    wall_s: float
    settings: str


def run_sampler(name, model, likelihood, *, chains, cores, seed, draws, tune, demz_draws, demz_tune,
                mh_iterations, mh_burn, metric="diag") -> SamplerRun:
    """Run one sampler by name; see the module docstring."""
    t0 = time.perf_counter()
    if name in ("mh", "mh-adapt"):
        from tmd_bayes.inference.mh import sample_mh

        idata = sample_mh(model, likelihood=likelihood, chains=chains, iterations=mh_iterations, burn=mh_burn,
                          seed=seed, adapt=name == "mh-adapt", processes=cores, progress=False,
                          step=(0.005, 0.005, 0.005), init="paper")  # where PyMC's chains start too
        settings = f"{mh_iterations} iterations, burn {mh_burn:g}, step 0.005" + (", adapted" if name != "mh" else "")
    else:
        from tmd_bayes.inference.pymc_run import sample_pymc

        d, t = (demz_draws, demz_tune) if name == "demetropolisz" else (draws, tune)
        # nutpie's chains are threads sharing one Op that takes one θ at a time: one thread is its fastest
        idata = sample_pymc(model, sampler=name, chains=chains, draws=d, tune=t, seed=seed,
                            cores=1 if name == "nutpie" else cores,
                            likelihood=likelihood, progress=False, metric=metric if name == "nuts" else "diag")
        settings = f"{t} tune + {d} draws" + (f", {metric} mass matrix" if name == "nuts" else "") + \
            (", 1 thread" if name == "nutpie" else "")
        compile_s = float(idata.posterior.attrs.get("nutpie_compile_s", 0.0))
        if compile_s:  # nutpie compiles its model at every run; the others' compile is in the warm-up
            settings += f" (its {compile_s:.1f} s model compile left out)"
            t0 += compile_s
    return SamplerRun(name, idata, time.perf_counter() - t0, settings)


def ess_table(runs) -> str:
    """Wall time, bulk ESS per parameter, min ESS/s, max R-hat, divergences: one line per sampler."""
    import arviz as az  # imported here: `tmd-bayes --help` and every other command start without it

    head = (f"{'sampler':<14} {'draws/chain':>11} {'wall s':>8} " + " ".join(f"{'ESS ' + n:>9}" for n in PARAM_NAMES)
            + f" {'min ESS/s':>10} {'max R-hat':>9} {'diverg.':>7}  settings")
    lines = [head, "-" * len(head)]
    for r in runs:
        ess = az.ess(r.idata, var_names=list(PARAM_NAMES), method="bulk")
        rhat = az.rhat(r.idata, var_names=list(PARAM_NAMES))
        e = [float(ess[n]) for n in PARAM_NAMES]
        div = int(r.idata.sample_stats["diverging"].sum()) if "diverging" in r.idata.sample_stats else 0
        ndraw = r.idata.posterior.sizes["draw"]
        lines.append(f"{r.name:<14} {ndraw:>11d} {r.wall_s:>8.1f} " + " ".join(f"{x:>9.0f}" for x in e)
                     + f" {min(e) / r.wall_s:>10.1f} {max(float(rhat[n]) for n in PARAM_NAMES):>9.3f}"
                     + f" {div:>7d}  {r.settings}")
    return "\n".join(lines)


def summary_table(runs, reference=None) -> str:
    """Posterior mean ± MCSE, sd and 94 % HDI of each parameter, the samplers side by side.

    Parameters
    ----------
    runs : list of SamplerRun
    reference : (label, means (3,), sds (3,)), optional
        An exact reference (the grid posterior); each sampler's line then ends with
        z = (mean - reference mean) / MCSE.
    """
    import arviz as az

    lines = []
    for i, n in enumerate(PARAM_NAMES):
        lines.append(f"{n}:")
        if reference is not None:
            label, means, sds = reference
            lines.append(f"  {label:<14} mean {means[i]:9.4f}                  sd {sds[i]:8.4f}")
        for r in runs:
            x = r.idata.posterior[n].values.ravel()
            lo, hi = az.hdi(x, hdi_prob=0.94)
            mcse = float(az.mcse(r.idata, var_names=[n])[n])
            line = (f"  {r.name:<14} mean {x.mean():9.4f} ± {mcse:.4f} (MCSE)   sd {x.std(ddof=1):8.4f}"
                    f"   94% HDI [{lo:8.4f}, {hi:8.4f}]")
            if reference is not None:
                line += f"   z vs grid {(x.mean() - reference[1][i]) / mcse:+7.2f}"
            lines.append(line)
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``tmd-bayes compare-samplers`` (also ``python -m tmd_bayes.workflows.compare_samplers``)."""
    p.add_argument("model", nargs="?", default=None, help="model TOML (default models/paper_10story.toml)")
    p.add_argument("--samplers", default=",".join(default_samplers()),
                   help="comma-separated: nuts, nutpie, demetropolisz, metropolis, mh, mh-adapt (default: "
                        "nuts, nutpie where installed, demetropolisz, mh, mh-adapt)")
    p.add_argument("--chains", type=int, default=2)
    p.add_argument("--cores", type=int, default=2, help="worker processes for every sampler")
    p.add_argument("--seed", type=int, default=None, help="default: the model's [sampler] seed")
    p.add_argument("--draws", type=int, default=1000, help="NUTS / Metropolis draws per chain")
    p.add_argument("--tune", type=int, default=1000, help="NUTS / Metropolis tuning iterations per chain")
    p.add_argument("--demz-draws", type=int, default=10000)
    p.add_argument("--demz-tune", type=int, default=5000)
    p.add_argument("--mh-iterations", type=int, default=None, help="default: the model's [sampler] iterations")
    p.add_argument("--mh-burn", type=float, default=None, help="default: the model's [sampler] burn")
    p.add_argument("--segment", type=float, default=None, help="use only the first SEGMENT s of the record")
    p.add_argument("--grid", type=int, default=48, metavar="N",
                   help="also tabulate the exact posterior on an N^3 grid as the reference (0: skip; default 48)")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="tmd-bayes compare-samplers", description=__doc__.split("\n\n")[0])
    add_arguments(p)
    return run(p.parse_args(argv))


def run(args: argparse.Namespace) -> int:
    """Time every sampler in ``args.samplers`` on the model and print the ESS and summary tables."""
    model = load_model(args.model)
    likelihood = Likelihood.from_model(model)
    if args.segment is not None:
        likelihood = likelihood.with_record(likelihood.record.segment(args.segment))
    names = [s.strip() for s in args.samplers.split(",") if s.strip()]
    known = ("nuts", "demetropolisz", "metropolis", "nutpie", "mh", "mh-adapt")
    bad = [s for s in names if s not in known]
    if bad:
        print(f"compare_samplers: error: --samplers {bad[0]}: unknown (known: {', '.join(known)})", file=sys.stderr)
        return 2
    seed = model.sampler.seed if args.seed is None else args.seed
    kw = dict(chains=args.chains, cores=args.cores, seed=seed, draws=args.draws, tune=args.tune,
              demz_draws=args.demz_draws, demz_tune=args.demz_tune,
              mh_iterations=args.mh_iterations or model.sampler.iterations,
              mh_burn=model.sampler.burn if args.mh_burn is None else args.mh_burn)
    th = np.asarray(model.sampler.initial, dtype=float)
    t0 = time.perf_counter()
    likelihood.evaluate(th)
    t_eval = time.perf_counter() - t0
    from tmd_bayes.inference.gradient import loglike_and_grad

    loglike_and_grad(likelihood, th)  # compile / load the kernels before timing
    reps = 50
    t0 = time.perf_counter()
    for _ in range(reps):
        likelihood.evaluate(th * 1.0001)
    t_eval = (time.perf_counter() - t0) / reps
    t0 = time.perf_counter()
    for _ in range(reps):
        loglike_and_grad(likelihood, th * 1.0001, check_stability=False)
    t_grad = (time.perf_counter() - t0) / reps
    print(f"model {model.path}; record {likelihood.record.name} ({likelihood.record.n} samples); "
          f"{args.chains} chains on {args.cores} processes; seed {seed}")
    print(f"one log-likelihood: {t_eval * 1e6:.0f} µs; log-likelihood + exact gradient: {t_grad * 1e6:.0f} µs")
    # warm-up: compile the PyMC graphs / numba caches once so they are not charged to a sampler
    pymc_names = [n for n in names if n in ("nuts", "demetropolisz", "metropolis")]
    if pymc_names:
        from tmd_bayes.inference.pymc_run import sample_pymc

        for n in sorted(set(pymc_names) & {"nuts"}) or pymc_names[:1]:
            sample_pymc(model, sampler=n, chains=1, draws=5, tune=5, seed=seed, cores=1, likelihood=likelihood,
                        progress=False)
    runs = []
    for n in names:
        print(f"running {n} ...", file=sys.stderr, flush=True)
        runs.append(run_sampler(n, model, likelihood, **kw))
    print()
    print(ess_table(runs))
    reference = None
    if args.grid:
        from tmd_bayes.inference.grid import grid_posterior

        t0 = time.perf_counter()
        g = grid_posterior(model, args.grid, likelihood=likelihood)
        reference = (f"grid {args.grid}^3", np.asarray(g.means), np.asarray(g.sds))
        print(f"grid reference: {args.grid}^3 cells in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    print()
    print("posterior summaries (pooled chains" + ("; z = (mean - grid mean) / MCSE" if reference else "") + "):")
    print(summary_table(runs, reference))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
