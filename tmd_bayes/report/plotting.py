"""Figures of responses (the paper's Figs. 6-8). Functions return matplotlib figures; none shows."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["plot_time_histories", "plot_two_mass"]


def plot_time_histories(time: np.ndarray, series: dict[str, np.ndarray], *, ylabel="top-floor displacement [m]",
                        title=None):
    """One line per case over time (Figs. 7-8).

    Parameters
    ----------
    time : ndarray, shape (N,)  s
    series : dict name -> ndarray, shape (N,)
    """
    fig, ax = plt.subplots(figsize=(9, 3.6), constrained_layout=True)
    for name, y in series.items():
        ax.plot(time, y, lw=0.9, label=name)
    ax.axhline(0, color="0.6", lw=0.5)
    ax.set_xlabel("time [s]")
    ax.set_ylabel(ylabel)
    ax.set_xlim(time[0], time[-1])
    if title:
        ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    return fig


def plot_two_mass(t: np.ndarray, y: dict[str, np.ndarray]):
    """Displacements of the two masses of Eq. 1 (Fig. 6); ``y`` maps a label to an (N, 4) state."""
    fig, ax = plt.subplots(figsize=(8, 3.4), constrained_layout=True)
    for (name, z), ls in zip(y.items(), ("-", "--", ":")):
        ax.plot(t, z[:, 0], ls, lw=1, label=f"$x_1$ ({name})")
        ax.plot(t, z[:, 2], ls, lw=1, label=f"$x_2$ ({name})")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("displacement from rest")
    ax.legend(fontsize=8, ncol=2)
    ax.grid(alpha=0.3)
    return fig
