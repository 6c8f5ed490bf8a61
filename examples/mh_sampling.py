"""Sample the damper's posterior with the hand-written Metropolis-Hastings sampler, and check it converged.

Run from the repository root::

    .venv/bin/python examples/mh_sampling.py

Two chains from dispersed starts, the proposal covariance adapted during burn-in (``adapt=True``, then frozen),
saved as an ArviZ run file and read back. The script prints ArviZ's summary and says whether the chains pass the
convergence thresholds (R-hat <= 1.01 and bulk ESS >= 400 for every parameter, Vehtari et al. 2021, tested on
the unrounded values) before it reports a design. ``ITERATIONS`` is small so that the script runs in seconds; the paper's scale is 100,000.
"""

from pathlib import Path

import arviz as az

import tmd_bayes as tb

ITERATIONS = 20_000   # per chain, burn-in included (the model file's [sampler] burn: 10 %)

model = tb.load_model("models/paper_10story.toml")
idata = tb.sample_mh(model, chains=2, iterations=ITERATIONS, adapt=True, seed=20230501, progress=False)

Path("runs").mkdir(exist_ok=True)
tb.save_run(idata, "runs/mh_sampling.nc")              # netCDF; `tmd-bayes report runs/mh_sampling.nc` reads it
idata = tb.load_run("runs/mh_sampling.nc")
# round_to="none": the thresholds are tested on the exact values (by default ArviZ rounds R-hat to two decimals,
# so 1.0149 would show as 1.01 and pass)
summary = az.summary(idata, var_names=["m_d", "k_d", "c_d"], round_to="none")
print(summary.to_string(float_format="{:.4g}".format, formatters={"r_hat": "{:.4f}".format}))

converged = bool((summary["r_hat"] <= 1.01).all() and (summary["ess_bulk"] >= 400).all())
if converged:
    mean = summary["mean"]
    print(f"converged: posterior-mean design m_d {mean['m_d']:.4f}, k_d {mean['k_d']:.2f} MN/m, "
          f"c_d {mean['c_d']:.3f} MN·s/m")
else:
    print(f"not converged (max R-hat {summary['r_hat'].max():.3f}, min bulk ESS {summary['ess_bulk'].min():.0f}): "
          f"no design from these chains; raise ITERATIONS")
print(f"acceptance rate {float(idata.sample_stats['accepted'].mean()):.2f}")
