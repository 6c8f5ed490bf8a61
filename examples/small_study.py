"""A small study on Dask: the paper problem under two k_d prior families, one task per case.

Run from the repository root::

    .venv/bin/python examples/small_study.py

It runs ``examples/small_study.toml`` (the same as ``.venv/bin/tmd-bayes study examples/small_study.toml --out
runs/small_study`` once the folder ``runs`` exists) on a local Dask cluster of one worker, writes ``runs/small_study/study.nc`` and
``runs/small_study/index.html``, and prints each case's posterior mean of k_d with its R-hat and bulk ESS.
A second run into the same folder finds every case done and samples nothing.
"""

from pathlib import Path

import xarray as xr

from tmd_bayes.workflows.study import load_study, run_study


def main():
    """Run the study (Dask starts its workers with spawn: the script body must sit under the main guard)."""
    study = load_study("examples/small_study.toml")
    Path("runs").mkdir(exist_ok=True)
    run_study(study, "runs/small_study", workers=1, progress=False, log=lambda *a, **k: None)

    with xr.open_dataset("runs/small_study/study.nc", engine="h5netcdf") as ds:
        for label in ds["k_d"].values:
            case = ds.sel(k_d=label)
            mean = float(case["mean"].sel(param="k_d"))
            r_hat = float(case["r_hat"].sel(param="k_d"))
            ess = float(case["ess_bulk"].sel(param="k_d"))
            status = str(case["status"].values)
            print(f"k_d prior {label}: posterior mean {mean:.2f} MN/m (R-hat {r_hat:.3f}, bulk ESS {ess:.0f}; {status})")


if __name__ == "__main__":
    main()
