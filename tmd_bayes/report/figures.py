"""Figures of a run report. Each function takes InferenceData or arrays and returns a matplotlib Figure.

Nothing here computes a statistic that the report prints (that is :mod:`tmd_bayes.report.compute`), and
nothing calls ``show()``; the Agg backend is selected by :mod:`tmd_bayes.report.plotting`.
"""

from __future__ import annotations

import numpy as np

from tmd_bayes.report import plotting  # noqa: F401  (selects the Agg backend before pyplot is imported)
import matplotlib.pyplot as plt  # noqa: E402

from tmd_bayes.config import PARAM_NAMES  # noqa: E402

__all__ = ["LABELS", "MODEBIN_MIN_DPI", "ordinal", "cover_curves", "plot_limits", "trace_figure", "rank_figure",
           "pair_figure", "marginals_figure", "modebin_figure", "time_history_figure", "envelope_figure",
           "envelope_figure_from", "two_mass_figure", "work_precision_figure"]

#: axis labels of θ in the paper's units
LABELS = {"m_d": "$m_d$ [fraction of building mass]", "k_d": "$k_d$ [MN/m]", "c_d": "$c_d$ [MN·s/m]"}
_SHORT = {"m_d": "$m_d$ [-]", "k_d": "$k_d$ [MN/m]", "c_d": "$c_d$ [MN·s/m]"}
#: marker style per point design (shared by the pair plot, the marginals and the mode-bin picture)
MARKERS = {"mode bin": dict(marker="*", color="red", s=160), "posterior mean": dict(marker="o", color="k", s=40),
           "max-lp draw": dict(marker="D", color="tab:green", s=36), "paper": dict(marker="X", color="m", s=70)}


def _az():
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        import arviz as az
    return az


#: the 3-D mode-bin picture is saved at least at this resolution (its labels are unreadable at 90 dpi)
MODEBIN_MIN_DPI = 130


def ordinal(n: int) -> str:
    """1st, 2nd, 3rd, 4th, ..., 11th, 12th, 13th, 21st, ..."""
    n = int(n)
    suffix = "th" if 10 <= n % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(n % 10, "th")
    return f"{n}{suffix}"


def cover_curves(limits: dict, curves: dict | None, *, rel=1e-3, pad=0.03) -> dict:
    """``limits`` widened so that each curve (name -> (x, pdf)) is drawn wherever it is above ``rel`` of its
    peak: a ground-truth marginal is not clipped by x-limits taken from the draws alone."""
    if not curves:
        return dict(limits)
    out = dict(limits)
    for name, (x, pdf) in curves.items():
        if name not in out:
            continue
        x, pdf = np.asarray(x, float), np.asarray(pdf, float)
        ok = np.isfinite(pdf) & (pdf >= rel * np.nanmax(pdf)) if np.any(np.isfinite(pdf)) else np.zeros(x.shape, bool)
        if not ok.any():
            continue
        lo, hi = out[name]
        clo, chi = float(x[ok].min()), float(x[ok].max())
        w = max(hi, chi) - min(lo, clo)
        out[name] = (min(lo, clo - pad * w), max(hi, chi + pad * w))
    return out


def trace_figure(idata, *, max_points=10_000):
    """Trace (draw vs value, one line per chain) and per-chain density of m_d, k_d, c_d (arviz.plot_trace),
    with the parameters' units on the axes and a legend of the chains.

    ``max_points`` per chain: longer chains are thinned for drawing only (the titles say so).
    """
    az = _az()
    nd = idata.posterior.sizes["draw"]
    nc = idata.posterior.sizes["chain"]
    step = max(1, int(np.ceil(nd / max_points)))
    post = idata.posterior[list(PARAM_NAMES)].isel(draw=slice(None, None, step))
    fig, axes = plt.subplots(3, 2, figsize=(10, 6.8), constrained_layout=True, squeeze=False)
    az.plot_trace(post, var_names=list(PARAM_NAMES), compact=False, axes=axes,
                  trace_kwargs=dict(linewidth=0.5, alpha=0.8), show=False)
    for ax, p in zip(axes[:, 0], PARAM_NAMES):
        ax.set_title(f"{p}: density per chain", fontsize=9)
        ax.set_xlabel(_SHORT[p], fontsize=8)
    for ax, p in zip(axes[:, 1], PARAM_NAMES):
        ax.set_title(f"{p}: trace" + (f" (every {ordinal(step)} draw)" if step > 1 else ""), fontsize=9)
        ax.set_ylabel(_SHORT[p], fontsize=8)
    axes[-1, 1].set_xlabel("draw (after burn-in)", fontsize=8)
    lines = [ln for ln in axes[0, 1].get_lines() if len(ln.get_xdata()) > 1][:nc]
    if lines:
        from matplotlib.lines import Line2D

        handles = [Line2D([], [], color=ln.get_color(), lw=1.5) for ln in lines]
        chains = [str(c) for c in np.asarray(idata.posterior["chain"].values)][:len(handles)]
        axes[0, 1].legend(handles, [f"chain {c}" for c in chains], fontsize=7, loc="upper right",
                          ncol=min(len(handles), 4), framealpha=0.8)
    return fig


def rank_figure(idata):
    """Rank histograms per chain (arviz.plot_rank): flat bars mean the chains mix."""
    az = _az()
    fig, axes = plt.subplots(1, 3, figsize=(10, 2.9), constrained_layout=True)
    az.plot_rank(idata, var_names=list(PARAM_NAMES), ax=axes, show=False)
    for ax, p in zip(axes, PARAM_NAMES):
        ax.set_title(p, fontsize=10)
    return fig


def _limits(x, lo_q=0.001, hi_q=0.999, pad=0.05):
    lo, hi = np.quantile(x, [lo_q, hi_q])
    if not hi > lo:
        lo, hi = lo - 0.5 * abs(lo) - 1e-9, hi + 0.5 * abs(hi) + 1e-9
    w = hi - lo
    return lo - pad * w, hi + pad * w


def plot_limits(samples) -> dict[str, tuple[float, float]]:
    """Plotting range of each parameter: the 0.1 %..99.9 % quantiles of the draws, padded 5 %.

    ``samples`` : ndarray (n, 3) in θ order.
    """
    return {p: _limits(samples[:, i]) for i, p in enumerate(PARAM_NAMES)}


def pair_figure(samples, *, points=None, bins=60, limits=None, title=None):
    """Corner plot of θ (the paper's Fig. 9 triptych): 2-D histograms below, 1-D histograms on the diagonal.

    Parameters
    ----------
    samples : ndarray, shape (n, 3)
        Draws in θ order (m_d fraction, k_d MN/m, c_d MN·s/m).
    points : dict name -> θ (3,), optional
        Designs to mark (styles from ``MARKERS``).
    bins : int
        Histogram bins per axis. Lighter colour = visited more often, as in the paper.
    """
    samples = np.asarray(samples, float)
    limits = limits or plot_limits(samples)
    fig, axes = plt.subplots(3, 3, figsize=(8, 7.4), constrained_layout=True)
    for i, pi in enumerate(PARAM_NAMES):
        for j, pj in enumerate(PARAM_NAMES):
            ax = axes[i, j]
            if j > i:
                ax.set_axis_off()
                continue
            if i == j:
                ax.hist(samples[:, i], bins=bins, range=limits[pi], color="0.35", density=True)
                ax.set_yticks([])
                for name, th in (points or {}).items():
                    st = MARKERS.get(name, {})
                    ax.axvline(th[i], color=st.get("color", "C1"), lw=1.2, label=name)
            else:
                ax.hist2d(samples[:, j], samples[:, i], bins=bins, range=[limits[pj], limits[pi]],
                          cmap="viridis", cmin=1)
                ax.set_facecolor("#10002a")
                for name, th in (points or {}).items():
                    st = dict(MARKERS.get(name, dict(marker="+", color="C1", s=50)))
                    ax.scatter([th[j]], [th[i]], edgecolors="white", linewidths=0.6, zorder=3, label=name, **st)
                ax.set_ylim(limits[pi])
            ax.set_xlim(limits[pj])
            if i == 2:
                ax.set_xlabel(_SHORT[pj])
            if j == 0 and i > 0:
                ax.set_ylabel(_SHORT[pi])
    if points:
        h, lab = axes[1, 0].get_legend_handles_labels()
        axes[0, 2].legend(h, lab, loc="center", fontsize=9, frameon=False, title="designs")
    if title:
        fig.suptitle(title, fontsize=11)
    return fig


def marginals_figure(samples, priors: dict, *, points=None, grid=None, bins=60, limits=None, title=None):
    """Marginal posterior histograms with the prior density drawn over them.

    Parameters
    ----------
    samples : ndarray, shape (n, 3)
    priors : dict name -> (x, pdf)
        From :func:`tmd_bayes.report.compute.prior_curves` (same limits); missing names are skipped.
    points : dict name -> θ (3,), optional
    grid : dict name -> (x, pdf), optional
        A ground-truth marginal (the grid posterior) to draw as a dashed line.
    """
    samples = np.asarray(samples, float)
    limits = limits or plot_limits(samples)
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.2), constrained_layout=True)
    for i, (p, ax) in enumerate(zip(PARAM_NAMES, axes)):
        ax.hist(samples[:, i], bins=bins, range=limits[p], density=True, color="tab:blue", alpha=0.55,
                label="posterior draws")
        if p in priors:
            x, pdf = priors[p]
            ax.plot(x, pdf, color="tab:orange", lw=1.8, label="prior")
        if grid and p in grid:
            x, pdf = grid[p]
            ax.plot(x, pdf, "k--", lw=1.2, label="grid posterior")
        for name, th in (points or {}).items():
            st = MARKERS.get(name, {})
            ax.axvline(th[i], color=st.get("color", "C3"), lw=1, ls=":", label=name)
        ax.set_xlim(limits[p])
        ax.set_xlabel(LABELS[p])
        ax.set_yticks([])
    axes[0].set_ylabel("density")
    h, lab = axes[0].get_legend_handles_labels()
    fig.legend(h, lab, loc="outside lower center", ncol=min(len(lab), 7), fontsize=8, frameon=False)
    if title:
        fig.suptitle(title, fontsize=11)
    return fig


def modebin_figure(edges, counts, chosen_index, *, points=None, max_bins=1500, title=None):
    """The paper's Fig. 10: occupied bins of the 3-D histogram of θ, coloured and sized by visit count.

    Parameters
    ----------
    edges : sequence of 3 ndarrays
        Bin edges per parameter (θ order), lengths b_i + 1.
    counts : ndarray, shape (b_0, b_1, b_2)
        Draws per bin.
    chosen_index : tuple of 3 int
        The most visited bin (drawn as a red cube outline with a star).
    points : dict name -> θ (3,), optional
        Other designs to mark.
    max_bins : int
        Only the ``max_bins`` most visited bins are drawn (the picture stays legible).
    """
    from mpl_toolkits.mplot3d import Axes3D  # noqa: F401  (registers the 3d projection)

    counts = np.asarray(counts)
    centres = [0.5 * (np.asarray(e[1:]) + np.asarray(e[:-1])) for e in edges]
    idx = np.argwhere(counts > 0)
    c = counts[counts > 0]
    if len(c) > max_bins:
        keep = np.argsort(c)[-max_bins:]
        idx, c = idx[keep], c[keep]
    order = np.argsort(c)  # most visited drawn last (on top)
    idx, c = idx[order], c[order]
    xyz = np.column_stack([centres[k][idx[:, k]] for k in range(3)]) if len(idx) else np.zeros((0, 3))
    fig = plt.figure(figsize=(8.5, 7.0), constrained_layout=True)
    ax = fig.add_subplot(projection="3d")
    from matplotlib.ticker import MaxNLocator

    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):  # few, well spaced ticks: readable at the report's resolution
        axis.set_major_locator(MaxNLocator(4))
    ax.tick_params(labelsize=8, pad=1)
    ax.computed_zorder = False  # draw in call order: the marks stay on top of the cloud
    cmax = max(int(c.max()) if len(c) else 1, 1)
    sc = ax.scatter(xyz[:, 0], xyz[:, 1], xyz[:, 2], c=c, cmap="viridis", s=3 + 60 * (c / cmax),
                    alpha=0.5, depthshade=False, vmin=0, vmax=cmax, zorder=1)
    ch = [centres[k][chosen_index[k]] for k in range(3)]
    ax.scatter(*[[v] for v in ch], marker="*", s=360, color="red", edgecolors="k", label="most visited bin",
               depthshade=False, zorder=5)
    # outline of the chosen bin
    lo = [edges[k][chosen_index[k]] for k in range(3)]
    hi = [edges[k][chosen_index[k] + 1] for k in range(3)]
    for a in range(3):
        for b0 in (lo[(a + 1) % 3], hi[(a + 1) % 3]):
            for b1 in (lo[(a + 2) % 3], hi[(a + 2) % 3]):
                seg = np.zeros((2, 3))
                seg[:, a] = (lo[a], hi[a])
                seg[:, (a + 1) % 3] = b0
                seg[:, (a + 2) % 3] = b1
                ax.plot(seg[:, 0], seg[:, 1], seg[:, 2], color="red", lw=1.2, zorder=4)
    for name, th in (points or {}).items():
        if name == "mode bin":
            continue
        st = dict(MARKERS.get(name, dict(marker="+", color="C1", s=60)))
        ax.scatter([th[0]], [th[1]], [th[2]], label=name, depthshade=False, edgecolors="w", zorder=6, **st)
    ax.set_xlabel(_SHORT["m_d"], labelpad=8)
    ax.set_ylabel(_SHORT["k_d"], labelpad=8)
    ax.set_zlabel(_SHORT["c_d"], labelpad=8)
    fig.colorbar(sc, ax=ax, shrink=0.6, pad=0.1, label="draws in bin")
    ax.legend(fontsize=8, loc="upper left")
    if title:
        ax.set_title(title, fontsize=10)
    return fig


def envelope_figure(rows, *, pga=None, title=None):
    """Peak-drift and peak-acceleration envelopes over the height of each design (:func:`compute.envelopes`)."""
    from tmd_bayes.report.compute import envelopes

    ratio = any(r.drift_is_ratio for r in rows if r.stable)
    label, scale = ("peak inter-story drift ratio [%]", 100.0) if ratio else ("peak inter-story drift [mm]", 1e3)
    return plotting.plot_envelopes(envelopes(rows), pga=pga, drift_label=label, drift_scale=scale, title=title)


def envelope_figure_from(envelopes: dict, *, drift_is_ratio=False, pga=None, title=None):
    """:func:`envelope_figure` from ``{design: {"drift": (n,), "acceleration": (n,)}}`` directly."""
    label, scale = ("peak inter-story drift ratio [%]", 100.0) if drift_is_ratio else \
        ("peak inter-story drift [mm]", 1e3)
    return plotting.plot_envelopes(envelopes, pga=pga, drift_label=label, drift_scale=scale, title=title)


def time_history_figure(time, series: dict, *, title=None):
    """Top-floor displacement over time, one line per design (the paper's Figs. 7-8)."""
    return plotting.plot_time_histories(time, series, title=title)


def two_mass_figure(t, solutions: dict):
    """The two-mass system of Eq. 1 (Fig. 6): x1 and x2 over time for each solver."""
    return plotting.plot_two_mass(t, solutions)


#: line style per integrator in the work-precision diagram
_WP_STYLE = {"rk4": dict(color="k", marker="o"), "newmark": dict(color="tab:blue", marker="s"),
             "newmark-linear": dict(color="tab:cyan", marker="^"),
             "central-difference": dict(color="tab:orange", marker="v"),
             "generalized-alpha": dict(color="tab:green", marker="D"),
             "opensees-newmark": dict(color="tab:red", marker="x", linestyle="--")}


def work_precision_figure(rows, *, title=None, floor=1e-16):
    """Relative error of the top-floor peak, RMS and whole history (against the exact solution) vs CPU time,
    one line per method over its substeps, the paper's RK4 at the record step starred.

    ``rows``: objects with method, substeps, cpu_s, stable, peak_rel_err, rms_rel_err, max_rel_err
    (:class:`tmd_bayes.workflows.work_precision.WPRow`). Errors below ``floor`` are drawn at ``floor``.
    """
    from matplotlib.ticker import LogLocator, NullFormatter

    fig, axes = plt.subplots(1, 3, figsize=(13, 4.2), sharey=True)
    methods = list(dict.fromkeys(r.method for r in rows))
    for ax, key, what in ((axes[0], "peak_rel_err", "peak"), (axes[1], "rms_rel_err", "RMS"),
                          (axes[2], "max_rel_err", "history: max |x - x_exact| / exact peak")):
        for m in methods:
            rs = [r for r in rows if r.method == m and r.stable and r.cpu_s > 0]
            if not rs:
                continue
            x = np.array([r.cpu_s for r in rs])
            y = np.maximum(np.array([getattr(r, key) for r in rs]), floor)
            ax.loglog(x, y, label=m, ms=5, lw=1.2, **_WP_STYLE.get(m, {}))
            for r, xi, yi in zip(rs, x, y):
                if r.substeps in (1, 16):
                    ax.annotate(f"×{r.substeps}", (xi, yi), textcoords="offset points", xytext=(4, 3), fontsize=7)
        paper = [r for r in rows if r.method == "rk4" and r.substeps == 1 and r.stable]
        if paper:
            p = paper[0]
            ax.scatter([p.cpu_s], [max(getattr(p, key), floor)], marker="*", s=220, color="gold", edgecolor="k",
                       zorder=5, label="paper: RK4 at the record step")
        ax.set_xlabel("CPU time [s] (numpy loops; OpenSees compiled)" if "opensees-newmark" in methods
                      else "CPU time of the plain per-step loop [s]")
        ax.xaxis.set_major_locator(LogLocator(base=10))
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_title(what if what.startswith("history") else f"top-floor {what}", fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("relative error vs the exact solution")
    axes[2].legend(fontsize=7, loc="lower left")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig
