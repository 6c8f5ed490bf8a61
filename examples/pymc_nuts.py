"""The same posterior with PyMC's NUTS: the likelihood as a black-box PyTensor Op with an exact adjoint gradient.

Run from the repository root::

    .venv/bin/python examples/pymc_nuts.py

``tb.sample_pymc`` builds the PyMC model (priors mapped to PyMC distributions, the project's likelihood and its
gradient in one Op) and returns an ArviZ InferenceData with the same layout as the hand-written sampler's, plus
NUTS's own statistics (divergences, step size, tree depth). 1,000 draws after 1,000 tuning steps per chain (PyMC's
default) are what this problem needs for a bulk ESS above 400; it takes a few minutes on two cores (the tests run
the script with fewer).
"""

import arviz as az

import tmd_bayes as tb

DRAWS, TUNE = 1_000, 1_000

model = tb.load_model("models/paper_10story.toml")
idata = tb.sample_pymc(model, sampler="nuts", chains=2, draws=DRAWS, tune=TUNE, seed=20230501, progress=False)
summary = az.summary(idata, var_names=["m_d", "k_d", "c_d"], round_to="none")  # unrounded: tested below
print(summary.to_string(float_format="{:.4g}".format, formatters={"r_hat": "{:.4f}".format}))
print(f"divergences: {int(idata.sample_stats['diverging'].sum())}, "
      f"mean step size {float(idata.sample_stats['step_size'].mean()):.3f}")
ok = bool((summary["r_hat"] <= 1.01).all() and (summary["ess_bulk"] >= 400).all())
worst = f"max R-hat {summary['r_hat'].max():.4f}, min bulk ESS {summary['ess_bulk'].min():.0f}"
print(f"converged (R-hat <= 1.01, bulk ESS >= 400; {worst})" if ok else
      f"not converged by R-hat <= 1.01 and bulk ESS >= 400 ({worst}): raise DRAWS and TUNE before reading a "
      "design off it")
