"""The placement posterior as a bar chart over floors (runs of :mod:`tmd_bayes.inference.placement`)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["plot_floor_posterior", "floor_tables"]


def floor_tables(idata, candidates: dict) -> dict:
    """{damper name: {floor: posterior probability}} from the run's ``floor_<name>`` variables (chains pooled);
    ``candidates`` maps each placed damper's name to its candidate floors."""
    from tmd_bayes.inference.placement import floor_posterior

    return {nm: floor_posterior(idata.posterior[f"floor_{nm}"].values, cand) for nm, cand in candidates.items()}


def plot_floor_posterior(tables: dict, *, title: str | None = None):
    """One panel per placed damper: the posterior probability of each candidate floor (bars, floors on the
    horizontal axis). Returns the matplotlib figure."""
    k = len(tables)
    fig, axes = plt.subplots(1, k, figsize=(max(4.5, 3.8 * k), 3.2), constrained_layout=True, squeeze=False)
    for ax, (name, tab) in zip(axes[0], tables.items()):
        fl = np.array(list(tab), dtype=int)
        p = np.array(list(tab.values()))
        ax.bar(fl, p, color="tab:blue", width=0.8)
        ax.set_xticks(fl)
        ax.set_xlabel("floor")
        ax.set_ylabel("posterior probability")
        ax.set_ylim(0, 1)
        ax.set_title(f"damper {name}")
        ax.grid(alpha=0.3, axis="y")
    if title:
        fig.suptitle(title)
    return fig
