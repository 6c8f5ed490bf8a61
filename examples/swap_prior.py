"""Swap a prior family: the paper problem under Table I's truncated normal for k_d, and under a log-normal.

Run from the repository root::

    .venv/bin/python examples/swap_prior.py

Priors are small objects (``tb.make_prior(family, **params)``) combined per parameter by ``tb.JointPrior``; every
sampler takes ``prior=``. The script prints both posteriors' k_d mean and HDI, each only when its chains pass
R-hat <= 1.01 and bulk ESS >= 400.
"""

import arviz as az

import tmd_bayes as tb

ITERATIONS = 20_000

model = tb.load_model("models/paper_10story.toml")
table1 = tb.JointPrior.from_config(model.priors)                      # Table I: truncnormal(3.7, 1.5) for k_d
lognormal = tb.JointPrior({**table1.priors, "k_d": tb.make_prior("lognormal", mu=1.5, sigma=0.4)})

for label, prior in (("Table I truncnormal", table1), ("lognormal(1.5, 0.4)", lognormal)):
    idata = tb.sample_mh(model, prior=prior, chains=2, iterations=ITERATIONS, adapt=True, seed=1, progress=False)
    s = az.summary(idata, var_names=["k_d"], round_to="none")  # unrounded: 1.0149 must not pass as 1.01
    r_hat, ess = float(s["r_hat"].iloc[0]), float(s["ess_bulk"].iloc[0])
    if r_hat <= 1.01 and ess >= 400:
        print(f"k_d prior {label}: posterior mean {s['mean'].iloc[0]:.2f} MN/m, "
              f"94 % HDI [{s['hdi_3%'].iloc[0]:.2f}, {s['hdi_97%'].iloc[0]:.2f}] (R-hat {r_hat:.4f}, ESS {ess:.0f})")
    else:
        print(f"k_d prior {label}: not converged (R-hat {r_hat:.4f}, ESS {ess:.0f}); raise ITERATIONS")
