"""The report of a calibration run (``tmd-bayes calibrate-report RUN.nc``): the convergence verdict first, the
posterior summary, and four figures — a pair plot of the multipliers, the posterior of the periods against the
nominal model's, posterior predictive bands of each measured channel against the data, and the stiffness
multipliers story by story, with the sentence naming a weaker story only when it is earned (converged chains
and that story's HDI below every other story's).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tmd_bayes.report import plotting  # noqa: F401  (selects the Agg backend before pyplot is imported)
import matplotlib.pyplot as plt  # noqa: E402

from tmd_bayes.errors import UsageError  # noqa: E402
from tmd_bayes.report.html import Page, fmt, save_figure, shown_path, write_table_csv  # noqa: E402

__all__ = ["HDI_PROB", "FIGURES", "check_calibration_run", "verdict", "conclusion", "weakest_story", "multiplier_names",
           "pair_figure", "period_figure", "predictive_figure", "story_figure", "predictive_draws",
           "write_calibration_report", "CalibrationReport",
           "truth_table", "demo_statements", "write_demo_report", "DEMO_FILES"]

#: credible mass of every interval in the report
HDI_PROB = 0.94
#: the figure files, in page order
FIGURES = ("pair.png", "periods.png", "predictive.png", "stiffness.png")
#: posterior draws simulated for the predictive bands (evenly spaced over the flattened chains)
PREDICTIVE_DRAWS = 200


def _az():
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        import arviz as az
    return az


def check_calibration_run(idata, path="RUN.nc") -> None:
    """Refuse a run file that is not a calibration run, or holds fewer than 2 draws per chain.

    Raises
    ------
    UsageError
        Naming the file, what it is, and which command reads it instead.
    """
    a = idata.posterior.attrs
    kind = a.get("kind")
    if kind != "calibration":
        what = (" (a design run of tmd-bayes sample: read it with tmd-bayes report)"
                if all(v in idata.posterior for v in ("m_d", "k_d", "c_d")) else
                f" (kind = {kind!r})" if kind is not None else " (no kind attribute)")
        raise UsageError(f"{path}: not a calibration run written by tmd-bayes calibrate{what}")
    if "period" not in idata.posterior:
        raise UsageError(f"{path}: calibration run without the derived variable period")
    if idata.posterior.sizes.get("draw", 0) < 2:
        raise UsageError(f"{path}: the run holds fewer than 2 draws per chain; nothing to report")


def multiplier_names(idata) -> list[str]:
    """The sampled building multipliers of the run (posterior variables other than σ and the derived ones)."""
    return [v for v in idata.posterior.data_vars if v not in ("sigma", "period", "damping_ratio")]


def verdict(idata) -> dict:
    """The convergence result stored in the run (attributes ``converged``, ``rhat_max``, ``ess_bulk_min``)
    and its sentence.

    Returns
    -------
    dict
        ``converged`` (bool), ``rhat_max``, ``ess_bulk_min``, ``text``.
    """
    from tmd_bayes.inference.calibrate_run import ESS_MIN, RHAT_MAX

    a = idata.posterior.attrs
    conv = bool(int(a.get("converged", 0)))
    rh, es = float(a.get("rhat_max", np.nan)), float(a.get("ess_bulk_min", np.nan))
    if conv:
        text = (f"Converged: max R-hat {rh:.3f} (<= {RHAT_MAX}), min bulk ESS {es:.0f} (>= {ESS_MIN}) over the "
                f"multipliers and the noise σ.")
    else:
        text = (f"NOT CONVERGED: max R-hat {fmt(rh, 4)} (need <= {RHAT_MAX}), min bulk ESS "
                f"{f'{es:.0f}' if np.isfinite(es) else 'nan'} (need >= "
                f"{ESS_MIN}). The figures below show the chains as they are; they are not findings, and no "
                f"conclusion is drawn (run longer with --iterations / --draws, or more chains).")
    return dict(converged=conv, rhat_max=rh, ess_bulk_min=es, text=text)


def weakest_story(idata, hdi_prob: float = HDI_PROB) -> dict | None:
    """The story whose stiffness multiplier is lowest, and whether its HDI lies below every other story's.

    Returns
    -------
    dict or None
        None when the run has no per-story ``stiffness_scale``; else ``story`` (1-based, lowest posterior
        mean), ``separated`` (its HDI's upper end below every other story's HDI lower end), ``mean``
        (n,), ``hdi`` (n, 2), ``stories`` (n,).
    """
    post = idata.posterior
    if "stiffness_scale" not in post or "story" not in post["stiffness_scale"].dims:
        return None
    az = _az()
    k = post["stiffness_scale"]
    mean = k.mean(("chain", "draw")).values
    hdi = az.hdi(k, hdi_prob=hdi_prob)["stiffness_scale"].values  # (n, 2)
    stories = np.asarray(k["story"].values)
    i = int(np.argmin(mean))
    others = np.delete(np.arange(mean.size), i)
    separated = bool(others.size and hdi[i, 1] < np.min(hdi[others, 0]))
    return dict(story=int(stories[i]), separated=separated, mean=mean, hdi=hdi, stories=stories)


# ------------------------------------------------------------------------------------------------ figures


def _flat(idata, names, max_points=None):
    """(labels, (S, K) draws) of the named variables, a per-story variable as one column per story."""
    post = idata.posterior
    cols, labels = [], []
    for nm in names:
        v = post[nm].stack(sample=("chain", "draw")).transpose("sample", ...).values
        if v.ndim == 1:
            cols.append(v[:, None])
            labels.append(nm)
        else:
            dim = [d for d in post[nm].dims if d not in ("chain", "draw")][0]
            cols.append(v)
            labels += [f"{nm}[{c}]" for c in post[nm][dim].values]
    x = np.concatenate(cols, axis=1)
    if max_points and x.shape[0] > max_points:
        x = x[np.linspace(0, x.shape[0] - 1, max_points).astype(int)]
    return labels, x


def pair_figure(idata, *, max_points=3000, bins=30):
    """Pair plot of the building multipliers: histograms on the diagonal, scatter of the draws below it."""
    labels, x = _flat(idata, multiplier_names(idata), max_points)
    k = len(labels)
    size = min(1.6 * k + 1.5, 16)
    from matplotlib.ticker import MaxNLocator, NullLocator

    # a fixed layout: the constrained layout engine costs more than drawing the grid itself
    fig, axes = plt.subplots(k, k, figsize=(size, size), squeeze=False)
    fig.subplots_adjust(left=0.1, right=0.98, bottom=0.1, top=0.93, wspace=0.08, hspace=0.08)
    for i in range(k):
        for j in range(k):
            ax = axes[i, j]
            if j > i:
                ax.set_axis_off()
                continue
            ax.xaxis.set_major_locator(MaxNLocator(3))
            if i == j:
                ax.hist(x[:, i], bins=bins, color="0.35", density=True)
                ax.yaxis.set_major_locator(NullLocator())
            else:
                ax.scatter(x[:, j], x[:, i], s=2, alpha=0.3, color="tab:blue", linewidths=0)
                ax.yaxis.set_major_locator(MaxNLocator(3))
            ax.tick_params(labelsize=6)
            if i == k - 1:
                ax.set_xlabel(labels[j], fontsize=7)
            else:
                ax.tick_params(labelbottom=False)
            if j == 0 and i > 0:
                ax.set_ylabel(labels[i], fontsize=7)
            elif i != j or i > 0:
                ax.tick_params(labelleft=False)
    fig.suptitle("posterior of the building multipliers (nominal = 1)", fontsize=10)
    return fig


def period_figure(idata, *, bins=50):
    """The posterior of each stored mode's period, the nominal model's period marked."""
    post = idata.posterior["period"]
    nom = np.atleast_1d(idata.posterior.attrs.get("nominal_periods_s", []))
    modes = [int(m) for m in post["mode"].values]
    keep = [i for i in range(len(modes)) if np.all(np.isfinite(post.isel(mode=i).values))]
    fig, axes = plt.subplots(1, max(len(keep), 1), figsize=(3.6 * max(len(keep), 1), 3.0),
                             constrained_layout=True, squeeze=False)
    az = _az()
    for ax, i in zip(axes[0], keep):
        v = post.isel(mode=i).values.ravel()
        ax.hist(v, bins=bins, density=True, color="tab:blue", alpha=0.6, label="posterior")
        lo, hi = (float(q) for q in az.hdi(v, hdi_prob=HDI_PROB))
        top = ax.get_ylim()[1]
        ax.plot([lo, hi], [0.5 * top] * 2, color="tab:blue", lw=3, label=f"{HDI_PROB:.0%} HDI")
        ax.plot([float(np.mean(v))], [0.5 * top], "o", color="tab:blue", ms=5)
        ends = [float(np.min(v)), float(np.max(v))]
        if i < nom.size:
            ax.axvline(float(nom[i]), color="k", lw=1.4, ls="--", label="nominal model")
            ends.append(float(nom[i]))
        a, b = min(ends), max(ends)
        pad = 0.08 * (b - a) if b > a else 0.01 * abs(a) + 1e-9
        ax.set_xlim(a - pad, b + pad)  # the posterior's narrow peak is never on the frame's edge
        ax.set_xlabel(f"$T_{modes[i]}$ [s]")
        ax.set_yticks([])
        ax.set_title(f"mode {modes[i]}", fontsize=9)
    axes[0, 0].legend(fontsize=7)
    return fig


def _likelihood_of(idata):
    """The run's CalibrationLikelihood, rebuilt from its model text and its stored data."""
    from tmd_bayes.config import model_from_text
    from tmd_bayes.inference.calibration import CalibrationData, CalibrationLikelihood

    a = idata.posterior.attrs
    text = a.get("model_toml")
    if not text:
        raise UsageError("the calibration run holds no model text (attribute model_toml); cannot draw the "
                         "posterior predictive bands")
    model = model_from_text(str(text), a.get("model_path") or "model.toml")
    structure = model.extra["structure"]
    obs = idata.observed_data["acceleration"]
    data = CalibrationData(np.asarray(idata.constant_data["ground"].values, float), float(a["dt"]),
                           tuple(int(k) for k in np.atleast_1d(a["floors"])), np.asarray(obs.values, float),
                           str(a.get("data_file", "")))
    return CalibrationLikelihood(structure, data, str(a.get("method", "rk4")), int(a.get("substeps", 1)))


def predictive_draws(idata, *, n_draws: int = PREDICTIVE_DRAWS, seed: int | None = None):
    """Posterior predictive replicates of the measured channels: the response of ``n_draws`` posterior draws
    (evenly spaced over the flattened chains) plus each draw's Gaussian noise σ per channel.

    Parameters
    ----------
    idata : InferenceData
        A time-history calibration run.
    n_draws : int
    seed : int, optional
        Of the noise (default: the run's seed); same seed, same replicates.

    Returns
    -------
    (time (N,), data (N, C), replicates (S, N, C), channels)
    """
    from tmd_bayes.inference.likelihood import STATUS_OK

    lik = _likelihood_of(idata)
    sp = lik.structure
    names = [g.name for g in sp.groups]
    _, x = _flat(idata, names)
    _, sig = _flat(idata, ["sigma"])
    idx = np.unique(np.linspace(0, x.shape[0] - 1, min(n_draws, x.shape[0])).astype(int))
    seed = int(idata.posterior.attrs.get("seed", 0)) if seed is None else int(seed)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 22]))
    reps = []
    for i in idx:
        Y, st = lik.predict(x[i])
        if st != STATUS_OK:
            continue
        reps.append(Y + sig[i][None, :] * rng.standard_normal(Y.shape))
    t = np.asarray(idata.observed_data["time"].values, float)
    return t, lik.data.acc, np.array(reps), lik.data.channels


def predictive_figure(idata, *, n_draws: int = PREDICTIVE_DRAWS, hdi_prob: float = HDI_PROB):
    """Posterior predictive bands (central ``hdi_prob`` and 50 %) of each measured channel against the data; for a
    modal-data run, the posterior of each identified mode's frequency against the identified value ± 2 sd."""
    if idata.posterior.attrs.get("data_kind") == "modal":
        return _modal_predictive_figure(idata)
    t, data, reps, channels = predictive_draws(idata, n_draws=n_draws)
    c = data.shape[1]
    lo_q, hi_q = (1 - hdi_prob) / 2, 1 - (1 - hdi_prob) / 2
    fig, axes = plt.subplots(c, 1, figsize=(10, 1.9 * c + 0.6), sharex=True, constrained_layout=True,
                             squeeze=False)
    q = np.quantile(reps, [lo_q, 0.25, 0.75, hi_q], axis=0) if reps.size else None
    for k, ax in enumerate(axes[:, 0]):
        if q is not None:
            ax.fill_between(t, q[0, :, k], q[3, :, k], color="tab:blue", alpha=0.25, lw=0,
                            label=f"{hdi_prob:.0%} predictive band")
            ax.fill_between(t, q[1, :, k], q[2, :, k], color="tab:blue", alpha=0.45, lw=0, label="50 % band")
        ax.plot(t, data[:, k], color="k", lw=0.5, label="measured")
        ax.set_ylabel(f"{channels[k]}\n[m/s$^2$]", fontsize=8)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7, loc="upper right", ncol=3)
    axes[-1, 0].set_xlabel("time [s]")
    axes[-1, 0].set_xlim(t[0], t[-1])
    return fig


def _modal_predictive_figure(idata):
    obs = idata.observed_data
    modes = [int(m) for m in obs["mode_data"].values]
    period = idata.posterior["period"]
    stored = [int(m) for m in period["mode"].values]
    fig, ax = plt.subplots(figsize=(6, 3.2), constrained_layout=True)
    for j, m in enumerate(modes):
        f_obs, sd = float(obs["frequency_Hz"].values[j]), float(obs["frequency_sd_Hz"].values[j])
        ax.errorbar([f_obs], [m + 0.15], xerr=[2 * sd], fmt="ks", ms=4, capsize=3,
                    label="identified ± 2 sd" if j == 0 else None)
        if m in stored:
            f = 1.0 / period.sel(mode=m).values.ravel()
            lo, hi = np.quantile(f, [(1 - HDI_PROB) / 2, 1 - (1 - HDI_PROB) / 2])
            ax.plot([lo, hi], [m - 0.15, m - 0.15], color="tab:blue", lw=4, alpha=0.6,
                    label=f"posterior {HDI_PROB:.0%}" if j == 0 else None)
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("mode")
    ax.set_yticks(modes)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    return fig


def story_figure(idata, *, hdi_prob: float = HDI_PROB):
    """Stiffness multiplier of each story (posterior mean and HDI), floors on the vertical axis; a global
    ``stiffness_scale`` is drawn as one bar over the whole height."""
    post = idata.posterior
    az = _az()
    fig, ax = plt.subplots(figsize=(5.5, 4.6), constrained_layout=True)
    ax.axvline(1.0, color="k", lw=1, ls="--", label="nominal")
    if "stiffness_scale" not in post:
        ax.text(0.5, 0.5, "no stiffness multiplier in this run", ha="center", va="center", transform=ax.transAxes)
        return fig
    w = weakest_story(idata, hdi_prob)
    if w is None:
        k = post["stiffness_scale"]
        lo, hi = az.hdi(k, hdi_prob=hdi_prob)["stiffness_scale"].values
        ax.fill_betweenx([0, 1], lo, hi, color="tab:blue", alpha=0.3, label=f"{hdi_prob:.0%} HDI (all stories)")
        ax.axvline(float(k.mean()), color="tab:blue", lw=1.5, label="posterior mean")
        ax.set_ylabel("building (one common multiplier)")
        ax.set_yticks([])
    else:
        s = w["stories"]
        ax.hlines(s, w["hdi"][:, 0], w["hdi"][:, 1], color="tab:blue", lw=4, alpha=0.6,
                  label=f"{hdi_prob:.0%} HDI")
        ax.plot(w["mean"], s, "o", color="tab:blue", ms=5, label="posterior mean")
        ax.set_yticks(s)
        ax.set_ylabel("story")
    ax.set_xlabel("stiffness multiplier [-]")
    ax.legend(fontsize=7, loc="best")
    ax.grid(alpha=0.3)
    return fig


# ------------------------------------------------------------------------------------------------ the page


@dataclass
class CalibrationReport:
    """What :func:`write_calibration_report` wrote and concluded.

    Attributes
    ----------
    converged : bool
    verdict : str
    conclusion : str
        The sentence about the stiffness multipliers ('' when none is drawn).
    files : list of str
        File names written into the folder.
    """

    converged: bool
    verdict: str
    conclusion: str = ""
    files: list = field(default_factory=list)


def conclusion(idata, converged: bool) -> tuple[str, str]:
    """The sentence about which story is weaker, and its css class (``ok`` / ``note`` / ``warn``).

    Parameters
    ----------
    idata : InferenceData
    converged : bool
        The run's convergence verdict: without it, no conclusion is drawn.

    Returns
    -------
    (str, str)
    """
    conv = converged
    w = weakest_story(idata)
    if not conv:
        return ("Not converged: no conclusion is drawn about the stiffness of any story.", "warn")
    if w is None:
        return ("The run has one stiffness multiplier for the whole building (no per-story multipliers): it "
                "cannot localise a weaker story.", "note")
    i = list(w["stories"]).index(w["story"])
    lo, hi = w["hdi"][i]
    if w["separated"]:
        return (f"Story {w['story']} is weaker: its stiffness multiplier's {HDI_PROB:.0%} HDI "
                f"[{lo:.3f}, {hi:.3f}] (mean {w['mean'][i]:.3f}) lies below every other story's.", "ok")
    return (f"No story is shown to be weaker: the lowest multiplier (story {w['story']}, {HDI_PROB:.0%} HDI "
            f"[{lo:.3f}, {hi:.3f}]) overlaps another story's {HDI_PROB:.0%} HDI.", "note")


def write_calibration_report(idata, out_dir: str | Path, *, run_name: str = "run", dpi: int = 90,
                             n_draws: int = PREDICTIVE_DRAWS, extra=None, title: str | None = None,
                             notes=()) -> tuple[Path, CalibrationReport]:
    """Write ``index.html`` and the four PNG figures (:data:`FIGURES`) of a calibration run into ``out_dir``.

    ``extra``, if given, is called as ``extra(page, folder)`` after the calibration's sections, with the
    :class:`~tmd_bayes.report.html.Page` and the folder being written; it adds its own sections and files and
    returns the names of the files it wrote (the calibration demonstration's design comparison uses it).
    ``title`` replaces the page title; ``notes`` are (text, css class) paragraphs placed right after the verdict.

    The folder is written in a temporary place and moved onto ``out_dir`` at the end
    (:func:`tmd_bayes.fileio.atomic_dir`). The convergence verdict is the page's first block; the sentence
    naming a weaker story appears only when the run converged and that story's HDI lies below every other's.

    Returns
    -------
    (Path, CalibrationReport)
    """
    from tmd_bayes.fileio import atomic_dir

    check_calibration_run(idata, run_name)
    az = _az()
    out_dir = Path(out_dir)
    v = verdict(idata)
    sentence, cls = conclusion(idata, v["converged"])
    a = idata.posterior.attrs
    page = Page(title or f"tmd-bayes calibration report: {run_name}")
    (page.ok if v["converged"] else page.warning)(v["text"])
    rep = CalibrationReport(v["converged"], v["text"], sentence if v["converged"] else "")
    page.para(sentence, cls)
    for text, ncls in notes:
        page.para(text, ncls)
    names = multiplier_names(idata)
    page.heading("Run", anchor="run")
    rows = [("data", "modal data" if a.get("data_kind") == "modal" else "time histories"),
            ("data file", shown_path(a.get("data_file", ""))), ("model", shown_path(a.get("model_path", ""))),
            ("sampler", str(a.get("sampler", ""))), ("chains", str(idata.posterior.sizes["chain"])),
            ("draws per chain", str(idata.posterior.sizes["draw"])), ("seed", str(a.get("seed", "")))]
    if a.get("command"):
        rows.append(("command", str(a["command"])))
    page.table(["", ""], rows, cls="kv")
    page.heading("Posterior summary", anchor="summary")
    vars_ = names + [x for x in ("sigma", "period") if x in idata.posterior]
    df = az.summary(idata, var_names=vars_, hdi_prob=HDI_PROB, round_to="none",
                    kind="all" if idata.posterior.sizes["chain"] > 1 else "stats")
    cols = [c for c in ("mean", "sd", "hdi_3%", "hdi_97%", "ess_bulk", "r_hat") if c in df.columns]
    page.table(["variable"] + cols, [[str(i)] + [float(r[c]) for c in cols] for i, r in df.iterrows()])
    with atomic_dir(out_dir) as tmp:
        page.heading("Pair plot of the multipliers", anchor="pair")
        page.figure(save_figure(pair_figure(idata), tmp, FIGURES[0], dpi=dpi),
                    "Posterior draws of the building multipliers (diagonal: marginal histograms).")
        page.heading("Periods: posterior against the nominal model", anchor="periods")
        page.figure(save_figure(period_figure(idata), tmp, FIGURES[1], dpi=dpi),
                    "Posterior of the first periods of the bare building; dashed: the nominal model's period.")
        page.heading("Posterior predictive check of each measured channel", anchor="predictive")
        modal = a.get("data_kind") == "modal"
        page.figure(save_figure(predictive_figure(idata, n_draws=n_draws), tmp, FIGURES[2], dpi=dpi),
                    "Posterior frequency of each identified mode against the identified value ± 2 sd." if modal else
                    f"Absolute floor acceleration: {HDI_PROB:.0%} and 50 % posterior predictive bands (response of "
                    f"{n_draws} posterior draws plus their noise σ) against the measured record.")
        page.heading("Stiffness multipliers story by story", anchor="stiffness")
        page.figure(save_figure(story_figure(idata), tmp, FIGURES[3], dpi=dpi),
                    f"Posterior mean and {HDI_PROB:.0%} HDI of each story's stiffness multiplier; dashed: nominal.")
        page.para(sentence, cls)
        extra_files = list(extra(page, tmp) or []) if extra is not None else []
        page.toc.clear()  # no table of contents above the verdict: the verdict is the page's first block
        (tmp / "index.html").write_text(page.render(), encoding="utf-8")
    rep.files = list(FIGURES) + extra_files + ["index.html"]
    return out_dir / "index.html", rep


# ------------------------------------------------------------------------------------------------ the demonstration

#: the files the demonstration adds to the calibration page's folder
DEMO_FILES = ("truth_vs_posterior.csv", "designs_true_building.csv", "detuning.csv", "detuning.png")


def truth_table(idata, structure, truth, hdi_prob: float = HDI_PROB) -> list[dict]:
    """One row per multiplier: its truth, posterior mean, sd, ``hdi_prob`` HDI and whether the HDI covers the
    truth (``covered``) and the mean is within 2 sd of it (``within_2sd``)."""
    az = _az()
    rows = []
    post = idata.posterior
    for g in structure.groups:
        v = post[g.name].stack(sample=("chain", "draw")).transpose("sample", ...).values
        v = v[:, None] if v.ndim == 1 else v
        for j in range(g.size):
            x = v[:, j]
            lo, hi = (float(q) for q in az.hdi(x, hdi_prob=hdi_prob))
            t = float(truth[g.start + j])
            mean, sd = float(np.mean(x)), float(np.std(x, ddof=1))
            rows.append(dict(parameter=structure.names[g.start + j], truth=t, mean=mean, sd=sd, hdi_low=lo,
                             hdi_high=hi, covered=bool(lo <= t <= hi), within_2sd=bool(abs(mean - t) <= 2 * sd)))
    return rows


def demo_statements(result) -> dict:
    """The demonstration's sentences, each computed from the numbers and written as a finding only when its
    gates pass: ``calibration`` (truth recovery and the weaker story), ``designs`` (the comparison on the true
    building), ``notes`` ((text, css class) for the top of the page: the design runs' gate failures).

    Parameters
    ----------
    result : tmd_bayes.inference.calibration_demo.DemoResult
    """
    cal = result.calibration
    conv = verdict(cal)["converged"]
    rows = truth_table(cal, result.structure, result.truth)
    w = weakest_story(cal)
    notes = []
    for d in result.designs:
        if not d.gate.earned:
            notes.append((f"The {d.name} design's run fails the gate: {d.gate.headline('its numbers')} "
                          f"The design comparison below is not a finding.", "warn"))
    if conv:
        n_cov = sum(r["covered"] for r in rows)
        flagged = w is not None and w["separated"]
        cal_text = (f"The calibration recovers the true building: the {HDI_PROB:.0%} HDI covers the truth for "
                    f"{n_cov} of {len(rows)} multipliers, and the posterior mean is within 2 sd of it for "
                    f"{sum(r['within_2sd'] for r in rows)} of {len(rows)}. "
                    + (f"Story {w['story']} is flagged as weaker by the weaker-story rule (its HDI lies below "
                       f"every other story's)." if flagged else
                       "No story is flagged as weaker by the weaker-story rule (the lowest story's HDI overlaps "
                       "another's)."))
    else:
        cal_text = "The calibration did not converge: no statement is made about the recovered building."
    nom, calib = result.design("nominal"), result.design("calibrated")
    if conv and nom.gate.earned and calib.gate.earned:
        dp = 100 * (calib.peak_reduction - nom.peak_reduction)
        dr = 100 * (calib.rms_reduction - nom.rms_reduction)

        def word(x):
            return "more" if x > 0 else "less" if x < 0 else "as much"

        des_text = (f"On the true building, the design on the calibrated posterior reduces the top floor's peak "
                    f"displacement by {100 * calib.peak_reduction:.1f} % and its RMS by "
                    f"{100 * calib.rms_reduction:.1f} %; the design on the nominal model by "
                    f"{100 * nom.peak_reduction:.1f} % and {100 * nom.rms_reduction:.1f} %: the calibrated design "
                    f"reduces the peak {abs(dp):.1f} percentage points {word(dp)} and the RMS {abs(dr):.1f} points "
                    f"{word(dr)} than the nominal one.")
    else:
        des_text = ("Not every run behind the comparison passed the gate (see above): the numbers below are "
                    "shown as they are and no design is said to be better.")
    return dict(calibration=(cal_text, "ok" if conv else "warn"), designs=des_text, notes=notes, rows=rows)


def _detuning_figure(result):
    f = np.asarray(result.settings.detuning, dtype=float)
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), constrained_layout=True)
    for ax, key, label in ((axes[0], "detuning_peak_reduction", "top peak reduction [%]"),
                           (axes[1], "detuning_rms_reduction", "top RMS reduction [%]")):
        for d, style in zip(result.designs, ("--", "-")):
            ax.plot(f, 100 * getattr(d, key), style, marker="o", ms=3, label=f"{d.name} design")
        ax.axvline(1.0, color="0.5", lw=0.8)
        ax.set_xlabel("stiffness factor on the true building [-]")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    return fig


def write_demo_report(result, out_dir, *, dpi: int = 90, command: str = "") -> tuple[Path, CalibrationReport]:
    """The calibration demonstration's page: the calibration report of ``result.calibration`` (verdict first)
    with the design gates' failures after the verdict, then the truth-against-posterior table, the two
    designs on the true building and the detuning view, plus their CSV files (:data:`DEMO_FILES`).

    Parameters
    ----------
    result : tmd_bayes.inference.calibration_demo.DemoResult
    out_dir : path
    dpi : int
    command : str
        The command that regenerates the page (shown on it).

    Returns
    -------
    (Path, CalibrationReport)
    """
    st = demo_statements(result)
    s = result.settings
    Path(out_dir).parent.mkdir(parents=True, exist_ok=True)

    def extra(page, tmp):
        page.heading("Demonstration: truth against posterior", anchor="truth")
        page.para(f"Synthetic measurement: the true building's stiffness multipliers {list(s.truth)} (the "
                  f"model's [structure] order), floors {', '.join(map(str, s.floors))} instrumented, noise "
                  f"{100 * s.noise:g} % of each channel's RMS, the first {s.record_seconds:g} s of the design "
                  f"record." + (f" Regenerated by: {command}" if command else ""))
        page.para(*st["calibration"])
        rows = st["rows"]
        page.table(["parameter", "truth", "mean", "sd", f"hdi {HDI_PROB:.0%} low", "high", "HDI covers truth"],
                   [[r["parameter"], r["truth"], r["mean"], r["sd"], r["hdi_low"], r["hdi_high"],
                     "yes" if r["covered"] else "no"] for r in rows])
        write_table_csv(tmp / DEMO_FILES[0], list(rows[0].keys()),
                   [[r[k] if not isinstance(r[k], bool) else int(r[k]) for k in rows[0]] for r in rows], number=".6g")
        page.heading("Designs on the true building", anchor="designs")
        page.para(f"Both designs: adapted MH, {s.design_chains} chains x {s.design_iterations} iterations "
                  f"(burn-in {s.design_burn:g}), seed {s.design_seed}; design point = posterior mean. Nominal: "
                  f"the design model's objective on the building as its file says. Calibrated: the same "
                  f"objective averaged over {s.design_draws} posterior building draws of the calibration "
                  f"(fixed for every θ). Evaluated by simulation of the true building under the design record.")
        for d in result.designs:
            (page.ok if d.gate.earned else page.warning)(f"{d.name} design run: {d.gate.verdict()}")
        page.para(st["designs"], None)
        header = ["design", "m_d_fraction", "k_d_MN_per_m", "c_d_MNs_per_m", "top_peak_m", "top_rms_m",
                  "peak_reduction", "rms_reduction", "gate_passed"]
        table = [["none", "", "", "", result.none_peak, result.none_rms, 0.0, 0.0, ""]]
        table += [[d.name, *map(float, d.theta), d.peak, d.rms, d.peak_reduction, d.rms_reduction,
                   int(d.gate.earned)] for d in result.designs]
        page.table(header, [[r[0]] + [v if v == "" else float(v) for v in r[1:8]]
                            + ["-" if r[8] == "" else "yes" if r[8] else "no"] for r in table])
        write_table_csv(tmp / DEMO_FILES[1], header, table, number=".6g")
        page.heading("Detuning view", anchor="detuning")
        f = list(map(float, s.detuning))
        det = [[x, result.none_detuning_peak[i], result.none_detuning_rms[i]]
               + [float(getattr(d, k)[i]) for d in result.designs
                  for k in ("detuning_peak_reduction", "detuning_rms_reduction")] for i, x in enumerate(f)]
        write_table_csv(tmp / DEMO_FILES[2], ["stiffness_factor", "none_top_peak_m", "none_top_rms_m"]
                   + [f"{d.name}_{k}" for d in result.designs for k in ("peak_reduction", "rms_reduction")], det, number=".6g")
        page.figure(save_figure(_detuning_figure(result), tmp, DEMO_FILES[3], dpi=dpi),
                    "Top peak and RMS reduction of each design on the true building with every story's stiffness "
                    "further multiplied by the factor on the horizontal axis (1 = the true building).")
        if result.timings:
            page.heading("Run time", anchor="time")
            page.table(["stage", "wall s", "CPU s"], [[k, float(w), float(c)] for k, (w, c) in
                                                      result.timings.items()])
        return list(DEMO_FILES)

    return write_calibration_report(result.calibration, out_dir, run_name="calibration demonstration", dpi=dpi,
                                    extra=extra, notes=st["notes"],
                                    title="Calibration demonstration: the 10-story building with a weak story")
