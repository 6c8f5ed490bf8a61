"""The posterior on a grid: the ground truth the samplers are checked against.

Run from the repository root::

    .venv/bin/python examples/grid_posterior.py

Prior x likelihood on an n^3 cell grid over a box fitted to the posterior (``tb.grid_posterior``), its means and
standard deviations, and the same at half the spacing to show the grid has converged. ``N`` is small so that the
script runs in seconds (`tmd-bayes grid` uses 64 cells per axis).
"""

import numpy as np

import tmd_bayes as tb

N = 24

model = tb.load_model("models/paper_10story.toml")
coarse = tb.grid_posterior(model, n=N // 2)
fine = tb.grid_posterior(model, n=N)
for name, mc, mf, sf in zip(("m_d", "k_d", "c_d"), coarse.means, fine.means, fine.sds):
    print(f"{name}: mean {mf:.4g} (sd {sf:.3g}); {N // 2} cells per axis gave {mc:.4g}, "
          f"{abs(mf - mc) / sf:.1e} sd away")
print(f"largest change from halving the spacing: {np.max(np.abs(fine.means - coarse.means) / fine.sds):.1e} sd")
