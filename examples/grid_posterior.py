"""The posterior on a grid: the ground truth the samplers are checked against.

Run from the repository root::

    .venv/bin/python examples/grid_posterior.py

Prior x likelihood on an n^3 cell grid over a box fitted to the posterior (``tb.grid_posterior``), its means and
standard deviations, and the convergence check of ``tmd-bayes grid``: the same box at twice the spacing must give
means and sds within its default tolerance (``--tol``, 0.01 posterior sd); the script prints the verdict. ``N`` is
small so that the script runs in seconds (`tmd-bayes grid` uses 64 cells per axis); 32 is enough here.
"""

import tmd_bayes as tb
from tmd_bayes.inference.grid import CONVERGENCE_TOL, convergence_check, posterior_bounds

N = 32

model = tb.load_model("models/paper_10story.toml")
box = posterior_bounds(model)                      # one box for both grids, as `tmd-bayes grid` does
check = convergence_check(lambda n: tb.grid_posterior(model, n, box, halved=n != N), N, tol=CONVERGENCE_TOL)
coarse, fine = check.coarse, check.fine
for name, mc, mf, sf in zip(("m_d", "k_d", "c_d"), coarse.means, fine.means, fine.sds):
    print(f"{name}: mean {mf:.4g} (sd {sf:.3g}); {N // 2} cells per axis gave {mc:.4g}, "
          f"{abs(mf - mc) / sf:.1e} sd away")
print(f"largest change from halving the spacing: {check.dmean.max():.1e} sd in a mean, {check.dsd.max():.1e} sd "
      f"in an sd; tolerance {CONVERGENCE_TOL:g} sd: {'converged' if check.passed else 'NOT converged (raise N)'}")
