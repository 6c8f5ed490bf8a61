"""The study report: plots across a study's axes, from its ``study.nc`` Dataset.

:func:`study_figures` computes nothing new: it draws the Dataset's variables against one axis (the
floors axis when there is one, else the first axis) with one panel per value of a prior axis
(a key under ``priors``) and one line per combination of the other axes. :func:`write_study_page`
writes the PNGs and ``index.html`` (a table of every case, and a few sentences on how the design
changes along the x axis, generated from the numbers).
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["study_layout", "study_figures", "write_study_page", "study_sentences"]


def _axes_of(ds):
    """[(name, key, dim)] of the study's axes, in file order."""
    keys = json.loads(ds.attrs.get("axes", "[]"))
    out = []
    for name in ds.coords:
        if name in ("param", "design", "units_param", "damper") or name.endswith("_value"):
            continue
        key = ds.coords[name].attrs.get("key")
        if key in keys:
            out.append((name, key, ds.coords[name].dims[0]))
    return sorted(out, key=lambda t: keys.index(t[1]))


def study_layout(ds):
    """(x axis name or None, panel axis name or None, other dims) for the plots."""
    axes = _axes_of(ds)
    if not axes:
        return None, None, []
    x = next((a for a in axes if a[1].split(".")[-1] == "floors"), axes[0])
    panel = next((a for a in axes if a[1].split(".")[0] == "priors" and a[2] != x[2]), None)
    used = {x[2]} | ({panel[2]} if panel else set())
    others = [d for d in ds["status"].dims if d not in used]
    return x[0], panel[0] if panel else None, others


def _label(v):
    return f"{v:g}" if isinstance(v, (float, np.floating)) else str(v)


def _series(ds, x, panel, others):
    """[(panel label, [(line label, sub-dataset along x)])]."""
    xdim = ds[x].dims[0] if x else None
    panels = [(None, ds)] if panel is None else [
        (_label(ds[panel].values[i]), ds.isel({ds[panel].dims[0]: i})) for i in range(ds[panel].size)]
    out = []
    for plabel, pds in panels:
        lines = []
        for combo in itertools.product(*[range(pds.sizes[d]) for d in others]):
            sub = pds.isel(dict(zip(others, combo))) if others else pds
            lab = ", ".join(f"{d}={_label(sub[d].values.item())}" if d in sub.coords else f"{d}={i}"
                            for d, i in zip(others, combo))
            lines.append((lab, sub))
        out.append((plabel, lines))
    return xdim, out


def _xvals(sub, x):
    v = sub[x].values
    return (np.asarray(v, float), None) if v.dtype.kind in "iuf" else (np.arange(v.size, dtype=float), list(v))


def study_figures(ds):
    """[(file name, caption, Figure)] of the study's plots (none when the study has no axis)."""
    x, panel, others = study_layout(ds)
    if x is None:
        return []
    _, panels = _series(ds, x, panel, others)
    ncol = len(panels)
    figs = []

    def grid(rows, title):
        fig, axs = plt.subplots(len(rows), ncol, figsize=(3.6 * ncol + 1.2, 2.5 * len(rows) + 0.6),
                                squeeze=False, constrained_layout=True, sharex="col")
        fig.suptitle(title, fontsize=11)
        for j, (plabel, lines) in enumerate(panels):
            for i, (ylabel, draw) in enumerate(rows):
                ax = axs[i, j]
                ticks = None
                for k, (llabel, sub) in enumerate(lines):
                    xv, ticks = _xvals(sub, x)
                    ok = np.asarray(sub["status"].values).astype(str) == "ok"
                    if ok.any():  # only converged cases are drawn as a trend
                        draw(ax, xv[ok], sub.isel({sub[x].dims[0]: np.flatnonzero(ok)}), f"C{k % 10}", llabel)
                    for xi in xv[~ok]:
                        ax.axvline(xi, color="0.75", ls=":", lw=1.2)
                if i == 0 and any((np.asarray(sub["status"].values).astype(str) != "ok").any() for _, sub in lines):
                    ax.plot([], [], color="0.75", ls=":", label="not converged: not drawn")
                if ticks is not None:
                    ax.set_xticks(np.arange(len(ticks)), ticks, rotation=30, ha="right", fontsize=8)
                elif x.split("-")[-1] == "floors" or (ds[x].attrs.get("key", "").endswith("floors")):
                    ax.set_xscale("log")
                    xv = np.asarray(ds[x].values, float)
                    ax.set_xticks(xv, [f"{v:g}" for v in xv])
                    ax.minorticks_off()
                ax.grid(alpha=0.3)
                if j == 0:
                    ax.set_ylabel(ylabel, fontsize=9)
                if i == 0 and plabel is not None:
                    ax.set_title(f"{panel} = {plabel}", fontsize=9)
                if i == len(rows) - 1:
                    ax.set_xlabel(x)
        handles, labels = axs[0, 0].get_legend_handles_labels()
        if handles:
            axs[0, 0].legend(fontsize=7, loc="best")
        return fig

    categorical = ds[x].values.dtype.kind not in "iuf"
    solid, dashed = ("o", "s") if categorical else ("o-", "s--")

    def design_line(var, with_mode=True, scale=1.0):
        def draw(ax, xv, sub, color, llabel):
            y = scale * sub[var].sel(design="mean").values
            ax.plot(xv, y, solid, color=color, label=("posterior mean" + (f" ({llabel})" if llabel else "")))
            if with_mode:
                ax.plot(xv + (0.08 if categorical else 0), scale * sub[var].sel(design="mode_bin").values, dashed,
                        color=color, mfc="none", alpha=0.8, label="mode bin" + (f" ({llabel})" if llabel else ""))
        return draw

    def param_line(p, with_mode=True):
        def draw(ax, xv, sub, color, llabel):
            m = sub["mean"].sel(param=p).values
            lo, hi = sub["hdi_low"].sel(param=p).values, sub["hdi_high"].sel(param=p).values
            # a mean outside its own HDI (a stuck chain) draws no bar on that side rather than failing the page
            ax.errorbar(xv, m, yerr=[np.fmax(m - lo, 0), np.fmax(hi - m, 0)], fmt=solid, color=color, capsize=3,
                        label="mean, 94 % HDI" + (f" ({llabel})" if llabel else ""))
            if with_mode:
                ax.plot(xv + (0.08 if categorical else 0), sub["mode_bin"].sel(param=p).values, dashed, color=color,
                        mfc="none", alpha=0.8, label="mode bin")
        return draw

    if "damper" in ds.dims:  # several dampers: the posterior-mean design only (no mode-bin pick), per damper
        def damper_line(var, name):
            def draw(ax, xv, sub, color, llabel):
                ax.plot(xv, sub[var].sel(damper=name).values, solid, color=color,
                        label="posterior mean" + (f" ({llabel})" if llabel else ""))
            return draw

        names = [str(n) for n in ds["damper"].values]
        figs.append(("study_dampers.png", "Each damper of the posterior-mean design against the study's axis: tuning "
                     "ratio sqrt(k_d/m_d)/ω₁ (ω₁ the bare building's first mode) and damping ratio "
                     "c_d/(2 sqrt(k_d m_d)), one row per damper.",
                     grid([(f"f ({n})", damper_line("damper_tuning_ratio", n)) for n in names]
                          + [(f"ζ_d ({n})", damper_line("damper_damping_ratio", n)) for n in names], "dampers")))
        figs.append(("study_reduction.png", "Top-floor peak and RMS displacement reduction against no TMD, for the "
                     "posterior-mean design of the dampers.",
                     grid([("peak reduction [%]", design_line("peak_reduction_pct", False)),
                           ("RMS reduction [%]", design_line("rms_reduction_pct", False))], "reduction")))
        figs.append(("study_engineering.png", "The largest inter-story drift, the largest absolute floor acceleration "
                     "and the largest damper stroke (over the dampers) under the record, for the posterior-mean "
                     "design.",
                     grid([("peak drift [mm]", design_line("peak_drift_m", False, scale=1e3)),
                           ("peak floor accel. [m/s²]", design_line("peak_accel_m_s2", False)),
                           ("peak stroke [m]", design_line("peak_stroke_m", False))], "drift, acceleration, stroke")))
        params = [str(p) for p in ds["param"].values]
        figs.append(("study_parameters.png", "Posterior mean and 94 % HDI of every parameter (units in study.nc's "
                     "units_param).", grid([(p, param_line(p, False)) for p in params], "parameters")))
        return figs

    figs.append(("study_design.png", "The chosen damper against the study's axis: tuning ratio "
                 "sqrt(k_d/m_d)/ω₁ (ω₁ the bare building's first mode), mass (fraction of the building's mass, "
                 "posterior mean with its 94 % HDI) and damping ratio c_d/(2 sqrt(k_d m_d)); solid: the "
                 "posterior-mean design, dashed: the mode-bin pick.",
                 grid([("tuning ratio f", design_line("tuning_ratio")), ("m_d [fraction]", param_line("m_d")),
                       ("damping ratio ζ_d", design_line("damping_ratio"))], "design")))
    figs.append(("study_reduction.png", "Top-floor peak and RMS displacement reduction against no TMD, "
                 "for the posterior-mean design (solid) and the mode-bin pick (dashed).",
                 grid([("peak reduction [%]", design_line("peak_reduction_pct")),
                       ("RMS reduction [%]", design_line("rms_reduction_pct"))], "reduction")))
    if "peak_drift_m" in ds:
        figs.append(("study_engineering.png", "What engineers design for, against the study's axis: the largest "
                     "inter-story drift, the largest absolute floor acceleration and the damper's peak stroke "
                     "(travel relative to its floor) under the record, for the posterior-mean design (solid) and "
                     "the mode-bin pick (dashed); the no-TMD values are in study.nc.",
                     grid([("peak drift [mm]", design_line("peak_drift_m", scale=1e3)),
                           ("peak floor accel. [m/s²]", design_line("peak_accel_m_s2")),
                           ("peak stroke [m]", design_line("peak_stroke_m"))], "drift, acceleration, stroke")))
    figs.append(("study_parameters.png", "Posterior mean and 94 % HDI of k_d [MN/m] and c_d [MN·s/m]; open "
                 "squares: the mode-bin pick.",
                 grid([("k_d [MN/m]", param_line("k_d")), ("c_d [MN·s/m]", param_line("c_d"))], "parameters")))
    return figs


def _fmt_range(vals, names, unit="", fmt=".3g"):
    vals = np.asarray(vals, float)
    ok = np.isfinite(vals)
    if not ok.any():
        return "n/a"
    return " → ".join(f"{v:{fmt}}{unit}" for v in vals[ok]) if len(vals) <= 6 else \
        f"{np.nanmin(vals):{fmt}}{unit} to {np.nanmax(vals):{fmt}}{unit}"


def study_sentences(ds) -> list[str]:
    """Plain sentences on how the design moves along the x axis, per panel and line (from the numbers).

    Only cases whose status is ``ok`` (their chains pass the convergence gate) enter a trend; a line with fewer
    than two of them gets a sentence saying that it shows no trend, and which cases are left out.
    """
    x, panel, others = study_layout(ds)
    if x is None:
        return []
    _, panels = _series(ds, x, panel, others)
    out = []
    for plabel, lines in panels:
        for llabel, sub in lines:
            where = ", ".join(s for s in ((f"{panel} = {plabel}" if plabel else ""), llabel) if s)
            ok = np.asarray(sub["status"].values).astype(str) == "ok"
            left = [_label(v) for v, k in zip(sub[x].values, ok) if not k]
            note = (f" ({', '.join(left)} left out: {'its' if len(left) == 1 else 'their'} chains have not "
                    f"converged or the case did not finish)") if left else ""
            if ok.sum() < 2:
                out.append(f"Along {x}" + (f" ({where})" if where else "") + ": no trend can be read, fewer than two "
                           f"cases pass the convergence gate{note}.")
                continue
            sub = sub.isel({sub[x].dims[0]: np.flatnonzero(ok)})
            xs = [_label(v) for v in sub[x].values]
            head = f"Along {x} = {', '.join(xs)}" + (f" ({where})" if where else "")
            mean = sub["mean"]
            if "damper" in sub.dims:  # several dampers: each damper's tuning and the reductions
                per = "; ".join(
                    f"damper {n}: tuning ratio {_fmt_range(sub['damper_tuning_ratio'].sel(damper=n), xs)}, m_d "
                    f"{_fmt_range(sub['damper_m_d'].sel(damper=n), xs)}" for n in (str(v) for v in sub["damper"].values))
                out.append(f"{head}: posterior-mean design {per}; peak reduction "
                           f"{_fmt_range(sub['peak_reduction_pct'].sel(design='mean'), xs, ' %')}, RMS reduction "
                           f"{_fmt_range(sub['rms_reduction_pct'].sel(design='mean'), xs, ' %')}; max R-hat "
                           f"{_fmt_range(sub['r_hat'].max('param'), xs, fmt='.3f')}{note}.")
                continue
            out.append(
                f"{head}: tuning ratio of the mean design {_fmt_range(sub['tuning_ratio'].sel(design='mean'), xs)}; "
                f"m_d {_fmt_range(mean.sel(param='m_d'), xs)}; k_d {_fmt_range(mean.sel(param='k_d'), xs)} MN/m; "
                f"damping ratio {_fmt_range(sub['damping_ratio'].sel(design='mean'), xs)}; peak reduction "
                f"{_fmt_range(sub['peak_reduction_pct'].sel(design='mean'), xs, ' %')}, RMS reduction "
                f"{_fmt_range(sub['rms_reduction_pct'].sel(design='mean'), xs, ' %')}; max R-hat "
                f"{_fmt_range(sub['r_hat'].max('param'), xs, fmt='.3f')}{note}.")
    return out


def _cases(ds):
    st = ds["status"]
    for idx in np.ndindex(*st.shape):
        yield ds.isel(dict(zip(st.dims, idx)))


def gate_warnings(ds) -> list[str]:
    """The study page's first words: the cases whose chains fail the convergence gate (with the
    ``[study.set]`` line that should fix them) and those a prior bound decides."""
    out = []
    bad, need = [], 0
    for c in _cases(ds):
        if str(c["status"].values) != "not converged":
            continue
        r = c["r_hat"].values.astype(float)
        e = c["ess_bulk"].values.astype(float)
        bad.append(f"{c['case_id'].values} (max R-hat {np.nanmax(r):.3f}, min bulk ESS {np.nanmin(e):.0f})")
        need = max(need, _iterations_for(ds, e, r))
    if bad:
        adv = (f' Set "sampler.iterations" = {need} in [study.set] and run the study again.' if need else "")
        out.append(f"NOT CONVERGED: {len(bad)} case(s) fail the convergence gate (R-hat <= 1.01 and bulk ESS >= 400 "
                   f"for every parameter; Vehtari et al. 2021): {'; '.join(bad)}. Their numbers are shown in the "
                   f"table but draw no trend and are not conclusions.{adv}")
    if "prior_bound" in ds:
        hits = []
        for c in _cases(ds):
            sides = [(str(p), str(v)) for p, v in zip(c["param"].values, c["prior_bound"].values) if str(v)]
            if sides:
                hits.append(f"{c['case_id'].values}: " + ", ".join(f"{p} at the prior's {v} bound" for p, v in sides))
        if hits:
            out.append("THE PRIOR'S BOUND DECIDES: the posterior piles up at a bound of the prior in "
                       + "; ".join(hits) + ". There the design is where the prior stops it (a budget, if the bound "
                       "is one), not what the record asks.")
    return out


def _iterations_for(ds, ess, rhat) -> int:
    """Iterations per chain the gate advises for a case, from the study's ``sampler.iterations``."""
    from tmd_bayes.inference.gate import RHAT_MAX, iterations_needed

    try:
        import tomllib

        it = int(tomllib.loads(str(ds.attrs.get("study_toml", ""))).get("study", {}).get("set", {})
                 .get("sampler.iterations", 0))
    except Exception:  # noqa: BLE001 - no number rather than a wrong one
        it = 0
    if not it:
        return 0
    rh_bad = bool(np.any(~np.isfinite(rhat)) or np.any(rhat > RHAT_MAX))
    return iterations_needed(it, float(np.nanmin(ess)) if np.isfinite(ess).any() else float("nan"), rh_bad)


def design_limits(ds) -> list[str]:
    """Per finished case, what limits the design's damper mass: a prior bound (a budget), or - with no bound -
    the prior's tail against a misfit that always prefers more mass (in prior sds above the prior mean)."""
    if "prior_mean" not in ds or "damper" in ds.dims:  # several dampers: the prior-bound banner says it
        return []
    out = []
    for c in _cases(ds):
        if str(c["status"].values) not in ("ok", "not converged"):
            continue
        side = str(c["prior_bound"].sel(param="m_d").values) if "prior_bound" in c else ""
        m = float(c["mean"].sel(param="m_d"))
        mu, sd = float(c["prior_mean"].sel(param="m_d")), float(c["prior_sd"].sel(param="m_d"))
        cid = str(c["case_id"].values)
        if str(c["status"].values) != "ok":
            cid += " (not converged: no conclusion)"
        if side == "upper":
            out.append(f"{cid}: the posterior of m_d is cut off by its prior's upper bound (a mass budget): the "
                       f"upper bound (the mass budget) limits the design (posterior mean m_d = {m:.4g}).")
        elif side == "lower":
            out.append(f"{cid}: the posterior of m_d piles up at its prior's lower bound: the bound, not the record, "
                       f"sets the damper's mass (posterior mean m_d = {m:.4g}).")
        elif np.isfinite(sd) and sd > 0 and (m - mu) / sd > 1:
            out.append(f"{cid}: m_d = {m:.4g}, {(m - mu) / sd:.1f} prior sd above the prior mean {mu:.4g}: the misfit "
                       f"prefers more mass and only the prior's tail holds it back, so the prior, not the record, sets "
                       f"the damper's mass; give a mass budget (an upper bound on the m_d prior) to design for one.")
        else:
            out.append(f"{cid}: m_d = {m:.4g} lies inside its prior, away from its bounds and within one prior sd "
                       f"of the prior mean {mu:.4g}: no budget or prior tail limits the mass here.")
    return out


def envelope_figure(ds):
    """Peak-drift and peak-acceleration envelopes over the height (floors on the vertical axis), one line per
    case for the posterior-mean design, no TMD dashed; None when the study has no envelopes."""
    if "drift_envelope_m" not in ds or not np.isfinite(ds["drift_envelope_m"].values).any():
        return None
    st = ds["status"]
    fig, axs = plt.subplots(1, 2, figsize=(9.5, 4.6), constrained_layout=True)
    for k, idx in enumerate(np.ndindex(*st.shape)):
        c = ds.isel(dict(zip(st.dims, idx)))
        label = str(c["case_id"].values)
        for ax, var in zip(axs, ("drift_envelope_m", "accel_envelope_m_s2")):
            f = 1e3 if var == "drift_envelope_m" else 1.0  # drift in mm, as in every report
            y = f * c[var].sel(design_or_none="mean").values
            y0 = f * c[var].sel(design_or_none="none").values
            ok = np.isfinite(y)
            if not ok.any():
                continue
            floors = np.arange(1, int(ok.sum()) + 1)
            ax.plot(y[ok], floors, "-", color=f"C{k % 10}", label=label)
            ax.plot(y0[ok], floors, "--", color=f"C{k % 10}", alpha=0.6)
    axs[0].set_xlabel("peak inter-story drift [mm]")
    axs[1].set_xlabel("peak absolute floor acceleration [m/s²]")
    for ax in axs:
        ax.set_ylabel("story / floor")
        ax.grid(alpha=0.3)
    axs[0].legend(fontsize=7, loc="best", title="posterior mean (solid), no TMD (dashed)", title_fontsize=7)
    fig.suptitle("envelopes over the height", fontsize=11)
    return fig


def _rows_multi(ds):
    """One table row per case of a study of several dampers: every parameter's mean, each damper's tuning ratio,
    the reductions of the posterior-mean design, the gate's numbers."""
    st = ds["status"]
    rows = []
    for idx in np.ndindex(*st.shape):
        c = ds.isel(dict(zip(st.dims, idx)))
        r, e = c["r_hat"].values.astype(float), c["ess_bulk"].values.astype(float)
        rows.append([str(c["case_id"].values), str(c["status"].values)] + [float(v) for v in c["mean"].values]
                    + [float(v) for v in c["damper_tuning_ratio"].values]
                    + [float(c["peak_reduction_pct"].sel(design="mean")), float(c["rms_reduction_pct"].sel(design="mean")),
                       float(np.nanmax(r)) if np.isfinite(r).any() else np.nan,
                       float(np.nanmin(e)) if np.isfinite(e).any() else np.nan, float(c["run_time_s"])])
    return rows


def _rows(ds):
    """One table row per case, in the study's order."""
    st = ds["status"]
    rows = []
    for idx in np.ndindex(*st.shape):
        sel = dict(zip(st.dims, idx))
        c = ds.isel(sel)
        m = c["mean"].values
        rows.append([str(c["case_id"].values), str(c["status"].values)] + [float(v) for v in m]
                    + [float(v) for v in c["mode_bin"].values]
                    + [float(c["tuning_ratio"].sel(design="mean")), float(c["damping_ratio"].sel(design="mean")),
                       float(c["peak_reduction_pct"].sel(design="mean")),
                       float(c["rms_reduction_pct"].sel(design="mean")),
                       float(c["peak_reduction_pct"].sel(design="mode_bin")),
                       float(np.nanmax(c["r_hat"].values)) if np.isfinite(c["r_hat"].values).any() else np.nan,
                       float(np.nanmin(c["ess_bulk"].values)) if np.isfinite(c["ess_bulk"].values).any() else np.nan,
                       float(c["run_time_s"])])
    return rows


def plot_marginals(marginals):
    """One row of panels (m_d, k_d, c_d; with several dampers every parameter) per case: the posterior histogram
    with the prior's density over it.

    ``marginals``: [(case id, {param: (edges, density, x, prior density)})]."""
    units = {"m_d": "m_d [fraction]", "k_d": "k_d [MN/m]", "c_d": "c_d [MN·s/m]"}
    n = len(marginals)
    ncol = max(len(panel) for _, panel in marginals)
    fig, axs = plt.subplots(n, ncol, figsize=(10 if ncol == 3 else 2.4 * ncol + 1, 1.9 * n + 0.6), squeeze=False,
                            constrained_layout=True)
    for i, (cid, panel) in enumerate(marginals):
        for j, (p, (edges, dens, x, pp)) in enumerate(panel.items()):
            ax = axs[i, j]
            ax.stairs(dens, edges, fill=True, alpha=0.45, color="C0", label="posterior")
            ax.plot(x, pp, color="C3", lw=1.2, label="prior")
            ax.set_yticks([])
            if j == 0:
                ax.set_ylabel(cid, fontsize=8, rotation=0, ha="right", va="center")
            if i == n - 1:
                ax.set_xlabel(units.get(p, p))
            if i == 0 and j == 0:
                ax.legend(fontsize=7)
    return fig


def write_study_page(ds, out: str | Path, *, title="tmd-bayes study", description="", dpi=90,
                     marginals=None) -> Path:
    """Write the figures and ``index.html`` of a study into ``out``; returns the page's path.

    ``marginals`` (from :func:`tmd_bayes.workflows.study.case_marginals`), if given, adds one panel row per case
    with its posterior marginals and priors."""
    from tmd_bayes.fileio import atomic_path
    from tmd_bayes.report.html import Page, save_figure

    out = Path(out)
    page = Page(title)
    n_ok, n = int(ds.attrs.get("n_ok", 0)), int(ds.attrs.get("n_cases", 0))
    for w in gate_warnings(ds):  # what a reader must know before any number
        page.banner(w)
    page.para(f"{n} cases, {n_ok} finished; sampler {ds.attrs.get('sampler')}, study seed {ds.attrs.get('seed')} "
              f"(each case's seed is derived from it and the case id). Data: study.nc; run files: cases/.")
    if description:
        page.note(description)
    if n_ok < n:
        bad = [str(c) for c, s in zip(np.ravel(ds["case_id"].values), np.ravel(ds["status"].values))
               if s in ("failed", "missing")]
        page.warning(f"{n - n_ok} case(s) not finished: {', '.join(bad)}")
    page.heading("How the design changes")
    page.bullets(study_sentences(ds))
    limits = design_limits(ds)
    if limits:
        page.heading("What limits the design")
        page.bullets(limits)
    page.heading("Plots")
    for name, caption, fig in study_figures(ds):
        page.figure(save_figure(fig, out, name, dpi=dpi), caption)
    env = envelope_figure(ds)
    if env is not None:
        page.figure(save_figure(env, out, "study_envelopes.png", dpi=dpi),
                    "Peak inter-story drift and peak absolute floor acceleration over the height, per case: the "
                    "posterior-mean design (solid) against no TMD (dashed). Engineers read these first: damage "
                    "follows drift, comfort follows floor acceleration.")
    if marginals:
        page.figure(save_figure(plot_marginals(marginals), out, "study_marginals.png", dpi=dpi),
                    "Posterior marginals of each case (histogram of the pooled kept draws) with the case's prior "
                    "density (red): one panel row per case.")
    page.heading("Every case")
    if "damper" in ds.dims:
        names = [str(n) for n in ds["damper"].values]
        page.table(["case", "status"] + [f"{p} mean" for p in ds["param"].values] + [f"f ({n})" for n in names]
                   + ["peak red. %", "RMS red. %", "max R-hat", "min ESS", "run time s"], _rows_multi(ds),
                   caption="posterior mean of every parameter (units: study.nc's units_param); each damper's tuning "
                           "ratio and the reductions of the posterior-mean design")
    else:
        page.table(["case", "status", "m_d mean", "k_d mean", "c_d mean", "m_d mode", "k_d mode", "c_d mode",
                    "tuning ratio", "ζ_d", "peak red. %", "RMS red. %", "peak red. % (mode)", "max R-hat",
                    "min ESS", "run time s"], _rows(ds),
                   caption="posterior mean and mode-bin pick (m_d fraction, k_d MN/m, c_d MN·s/m); tuning ratio, "
                           "damping ratio and reductions of the posterior-mean design")
    page.heading("Study file")
    page.pre(str(ds.attrs.get("study_toml", "")), summary=f"{ds.attrs.get('study_path', '')}")
    page.pre(str(ds.attrs.get("model_toml", "")), summary=f"base model {ds.attrs.get('model_path', '')}")
    with atomic_path(out / "index.html") as tmp:
        tmp.write_text(page.render(), encoding="utf-8")
    return out / "index.html"
