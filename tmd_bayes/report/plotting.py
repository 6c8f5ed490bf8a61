"""Figures of responses (the paper's Figs. 6-8). Functions return matplotlib figures; none shows."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["plot_time_histories", "plot_two_mass", "plot_envelopes"]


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
    """Displacements of the two masses of Eq. 1 (Fig. 6); ``y`` maps a label to an (N, 4) state.

    Top: the displacements, the first solver (odeint) as wide light lines and the others dashed over them, so both
    are visible where they coincide. Bottom: each further solver's difference from the first, on a log scale.
    The system of Eq. 5 has no units: displacements are in the unit of the initial pull x1(0) = 1, time in s.
    """
    names = list(y)
    fig, (ax, ad) = plt.subplots(2, 1, figsize=(8, 5.0), sharex=True, constrained_layout=True,
                                 gridspec_kw={"height_ratios": [2.2, 1]})
    for k, name in enumerate(names):
        z = y[name]
        for j, (col, lab) in enumerate(((0, "$x_1$"), (2, "$x_2$"))):
            if k == 0:
                ax.plot(t, z[:, col], "-", lw=3.2, alpha=0.35, color=f"C{j}", label=f"{lab} ({name})")
            else:
                ax.plot(t, z[:, col], "--", lw=1.0, color=f"C{j}", label=f"{lab} ({name})")
    ax.set_ylabel("displacement [unit of $x_1(0)$]")
    ax.legend(fontsize=8, ncol=2)
    ax.grid(alpha=0.3)
    ref = y[names[0]]
    for k, name in enumerate(names[1:], start=1):
        for j, (col, lab) in enumerate(((0, "$x_1$"), (2, "$x_2$"))):
            d = np.abs(y[name][:, col] - ref[:, col])
            ad.semilogy(t, np.maximum(d, 1e-18), lw=0.8, color=f"C{j}", label=f"|{lab} {name} - {names[0]}|")
    ad.set_xlabel("time [s]")
    ad.set_ylabel("difference [unit of $x_1(0)$]")
    if len(names) > 1:
        ad.legend(fontsize=7, ncol=2)
    ad.grid(alpha=0.3, which="both")
    return fig


def plot_envelopes(envelopes: dict[str, dict], *, pga: float | None = None, drift_label="peak inter-story drift [m]",
                   drift_scale=1.0, title=None):
    """Peak-drift and peak-acceleration envelopes over the height, floors on the vertical axis.

    Parameters
    ----------
    envelopes : dict case -> {"drift": (n,), "acceleration": (n,)}
        Peak |drift| of stories 1..n (drawn as a step over each story's height, between floor j-1 and j)
        and peak absolute acceleration of floors 1..n in m/s^2 (drawn at the floor levels).
    pga : float, optional
        Peak ground acceleration, m/s^2: drawn at floor 0 (the ground's absolute acceleration).
    drift_label, drift_scale
        Axis label and factor applied to the drifts (e.g. 100 for a drift ratio in %).
    """
    fig, (ax_d, ax_a) = plt.subplots(1, 2, figsize=(8.5, 4.6), sharey=True, constrained_layout=True)
    n = None
    for name, env in envelopes.items():
        d = np.asarray(env["drift"], dtype=float) * drift_scale
        a = np.asarray(env["acceleration"], dtype=float)
        n = d.size
        levels = np.arange(n + 1)
        # constant over each story: (d_j, j-1) -> (d_j, j), joined at the floors
        line, = ax_d.plot(np.repeat(d, 2), np.column_stack([levels[:-1], levels[1:]]).ravel(), lw=1.4, label=name)
        acc_x = np.concatenate([[pga], a]) if pga is not None else a
        acc_y = levels if pga is not None else levels[1:]
        ax_a.plot(acc_x, acc_y, "o-", ms=3.5, lw=1.2, color=line.get_color(), label=name)
    ax_d.set_xlabel(drift_label)
    ax_a.set_xlabel("peak absolute floor acceleration [m/s$^2$]")
    ax_d.set_ylabel("floor")
    if n is not None:
        ax_d.set_yticks(np.arange(n + 1))
        ax_d.set_ylim(0, n + 0.2)
    for ax in (ax_d, ax_a):
        ax.set_xlim(left=0)
        ax.grid(alpha=0.3)
    ax_a.legend(loc="lower right", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig
