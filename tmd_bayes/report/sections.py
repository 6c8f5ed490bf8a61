"""The sections of a run report, written into a :class:`~tmd_bayes.report.html.Page`.

:func:`run_sections` is shared by ``tmd-bayes report`` (one run per page) and ``tmd-bayes reproduce``
(several runs on one page, file names kept apart by a prefix): it computes with
:mod:`~tmd_bayes.report.compute`, draws with :mod:`~tmd_bayes.report.figures` and writes PNG and CSV
files into the page's folder.
"""

from __future__ import annotations

import csv
import platform
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tmd_bayes.config import PARAM_NAMES, PARAM_UNITS
from tmd_bayes.report import compute; from tmd_bayes.report import figures
from tmd_bayes.report.html import Page, fmt, save_figure, shown_path

__all__ = ["RunReport", "analyse_run", "run_sections", "write_summary_csv", "write_designs_csv", "versions",
           "quantities_table"]


@dataclass
class RunReport:
    """What :func:`analyse_run` computed (and :func:`run_sections` wrote: ``files``, relative names)."""

    summary: object
    diagnostics: compute.SamplerDiagnostics
    warnings: list
    points: compute.PointEstimates
    responses: list
    model: object = None
    marks: dict = field(default_factory=dict)
    attrs: dict = field(default_factory=dict)
    files: list = field(default_factory=list)
    gate: object = None              # tmd_bayes.inference.gate.Gate of the run

    @property
    def earned(self) -> bool:
        """The run's numbers may be stated as findings (converged, no prior bound deciding)."""
        return self.gate is not None and self.gate.earned

    def warning_note(self) -> str:
        """The convergence warnings this run's page shows, in a few words (empty when there are none):
        ``1 warning: tail ESS of c_d``. The gate (R-hat, bulk ESS, prior bounds) may pass with warnings left,
        e.g. a tail ESS below 400; every sentence about the gate names them so as not to contradict them."""
        if not self.warnings:
            return ""
        topics = compute.warning_topics(self.summary, self.diagnostics)
        if int(self.attrs.get("complete", 1)) == 0:
            topics.insert(0, "interrupted run")
        n = len(self.warnings)
        return f"{n} warning{'s' if n != 1 else ''}" + (": " + "; ".join(topics) if topics else "")

    def verdict(self) -> str:
        """The gate's verdict for a table cell, with the warnings left when it passes:
        ``converged (gate passed; 1 warning: tail ESS of c_d)``."""
        if self.gate is None:
            return "not checked"
        v = self.gate.verdict()
        note = self.warning_note()
        if self.gate.converged and note:
            v = v.replace("converged", f"converged (gate passed; {note})", 1)
        return v


def analyse_run(idata, *, model=None, compare: dict | None = None, bins=None) -> RunReport:
    """Every number of a run report, nothing drawn or written.

    Parameters
    ----------
    idata : InferenceData
        A run in the shared layout (MH or PyMC).
    model : ModelConfig, optional
        Default: rebuilt from the run's attrs (:func:`compute.model_from_run`).
    compare : dict name -> θ or model case name, optional
        Further designs for the point table and the time histories (e.g. ``{"paper": "paper"}``).
    bins : int, optional
        Mode-bin histogram bins per parameter (default: the model's ``[sampler] bins``).
    """
    model = model if model is not None else compute.model_from_run(idata)
    summ = compute.summary_table(idata)
    diag = compute.sampler_diagnostics(idata)
    warns = compute.convergence_warnings(summ, diag)
    attrs = compute.run_attrs(idata)
    if int(attrs.get("complete", 1)) == 0:
        done = "/".join(str(int(v)) for v in np.atleast_1d(attrs.get("iterations_done", [])))
        warns.insert(0, f"This run was interrupted after {done or '?'} iterations (per chain): the "
                        f"report covers the draws kept so far. Continue it with `tmd-bayes sample --resume RUN.nc`.")
    pts = compute.point_estimates(idata, bins=bins if bins is not None else model.sampler.bins)
    marks = dict(pts.designs())
    cases = {"no TMD": None}
    if "reference" in model.cases:
        cases["literature TMD"] = "reference"
    compare = dict(compare or {})
    if "paper" not in compare:  # the paper's design is always beside this run's, whatever the run's priors
        compare["paper"] = "paper" if "paper" in model.cases else compute.PAPER_DESIGN
    for k, v in compare.items():
        marks[k] = model.cases[v].theta if isinstance(v, str) else tuple(float(t) for t in v)
        cases[k] = v
    cases["mode bin"] = tuple(pts.mode_bin)
    resp = compute.response_table(model, cases)
    from tmd_bayes.inference.gate import check_run
    from tmd_bayes.inference.priors import JointPrior

    gate = check_run(idata, prior=JointPrior.from_config(model.priors), summary=summ,
                     bins=bins if bins is not None else model.sampler.bins)
    return RunReport(summ, diag, warns, pts, resp, model, marks, attrs, gate=gate)


def versions() -> dict[str, str]:
    """Versions of the software that made the report."""
    import importlib.metadata as md

    out = {"python": platform.python_version()}
    for pkg in ("tmd-bayes", "numpy", "scipy", "arviz", "matplotlib", "pymc", "pytensor"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            pass
    return out


def write_summary_csv(summary, path: Path):
    """``summary`` (the ArviZ DataFrame) as CSV with full precision (``repr`` of each float)."""
    summary.to_csv(path, float_format="%.17g", index_label="parameter")


def write_designs_csv(points: compute.PointEstimates, responses: list, path: Path):
    """Point designs (θ in paper units) and their top-floor response (m) as CSV."""
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        ratio = any(r.drift_is_ratio for r in responses)
        w.writerow(["design", "m_d", "k_d_MN_per_m", "c_d_MNs_per_m", "peak_m", "rms_m", "misfit_J",
                    "peak_reduction", "rms_reduction", "misfit_reduction", "draws_in_bin",
                    "peak_drift_ratio" if ratio else "peak_drift_m", "peak_drift_story", "peak_acceleration_m_per_s2",
                    "peak_acceleration_floor", "peak_base_shear_N", "peak_stroke_m"])
        for r in responses:
            th = ["", "", ""] if r.theta is None else [f"{v:.10g}" for v in r.theta]
            cnt = points.mode_count if r.name == "mode bin" else ""
            w.writerow([r.name, *th, *(f"{v:.10g}" for v in (r.peak, r.rms, r.misfit, r.peak_reduction,
                                                                 r.rms_reduction, r.misfit_reduction)), cnt,
                        f"{r.drift_peak:.10g}", r.drift_at, f"{r.acc_peak:.10g}", r.acc_at,
                        f"{r.base_shear_peak:.10g}", f"{r.stroke_peak:.10g}"])
        for name, th in (("hdi_low", points.hdi_low), ("hdi_high", points.hdi_high)):
            w.writerow([name, *(f"{v:.10g}" for v in th)] + [""] * 13)


def _pct(x) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{100 * x:.1f} %"


def quantities_table(page: Page, rows, *, caption_extra: str = "") -> None:
    """Per design: peak top displacement, peak drift (and the story), peak absolute floor acceleration (and the
    floor), peak base shear and the damper's peak stroke, with the stroke's ratio to the top displacement."""
    ratio = any(r.drift_is_ratio for r in rows if r.stable)
    dh = "peak drift ratio [%]" if ratio else "peak drift [mm]"
    f = 100.0 if ratio else 1e3

    def pair(v, at):
        return f"{fmt(v)} ({at})" if np.isfinite(v) else "-"

    body = []
    for r in rows:
        if not r.stable:
            body.append([r.name, "RK4 unstable", "", "", "", "", ""])
            continue
        body.append([r.name, r.peak, pair(r.drift_peak * f, r.drift_at), pair(r.acc_peak, r.acc_at),
                     r.base_shear_peak / 1e6, r.stroke_peak if np.isfinite(r.stroke_peak) else "-",
                     f"{r.stroke_peak / r.peak:.2f}" if np.isfinite(r.stroke_peak) else "-"])
    page.table(["design", "top peak [m]", dh, "peak floor acc. [m/s²]", "base shear [MN]", "peak stroke [m]",
                "stroke / top"], body,
               caption="What engineers design for, beside the top displacement: the largest drift over the stories "
                       "and the largest absolute floor acceleration over the floors (where they occur), the base "
                       "shear, and the damper's travel relative to its floor (its stroke)." + caption_extra)


def run_sections(page: Page, idata, folder: Path, *, prefix: str = "", model=None, title: str | None = None,
                 level: int = 2, compare: dict | None = None, bins=None, dpi: int = 90,
                 grid_marginals: dict | None = None, analysis: RunReport | None = None,
                 collapse_model: bool = False) -> RunReport:
    """Append the full report of one run to ``page`` and write its figures and CSVs into ``folder``.

    Parameters
    ----------
    page : Page
    idata : InferenceData
        A run in the shared layout (MH or PyMC).
    folder : Path
        Where the page will live; files are named ``{prefix}trace.png`` etc.
    model, compare, bins
        As :func:`analyse_run` (ignored when ``analysis`` is given).
    analysis : RunReport, optional
        The result of :func:`analyse_run` for this run, if the caller already has it.
    grid_marginals : dict name -> (x, pdf), optional
        Ground-truth marginals drawn over the sampler's.
    collapse_model : bool
        Put the settings, versions and model file text in a collapsed block.

    Returns
    -------
    RunReport
        With ``files`` = the CSV and PNG names written.
    """
    folder = Path(folder)
    rep = analysis if analysis is not None else analyse_run(idata, model=model, compare=compare, bins=bins)
    model, attrs, summ, diag, warns, pts = rep.model, rep.attrs, rep.summary, rep.diagnostics, rep.warnings, \
        rep.points
    x = compute.draws(idata).reshape(-1, 3)
    x = x[np.all(np.isfinite(x), axis=1)]
    files: list[str] = []
    n_images = len(page.images)
    sub = level + 1

    if title:
        page.heading(title, level)
    # a run's own report (level 2): its verdict heads the page; a run inside a larger page (the paper page's
    # sections, level 3): the verdict heads that run's section
    gate_banner(page, rep, top=not title and level <= 2)
    page.para(f"Sampler {diag.sampler}, {diag.chains} chain(s) x {diag.draws:,} stored draws, seed "
              f"{attrs.get('seed', '?')}, record {attrs.get('record_name', '?')}. Parameters: "
              + "; ".join(f"{p} in {PARAM_UNITS[p]}" for p in PARAM_NAMES) + ".")

    # -- convergence
    page.heading("Convergence", sub)
    if warns:
        for w in warns:
            page.warning("Warning: " + w)
    else:
        page.ok(f"No convergence warnings: every R-hat <= {compute.RHAT_MAX} and every bulk and tail ESS >= "
                f"{compute.ESS_MIN}.")
    cols = ["mean", "sd", "hdi_3%", "hdi_97%", "mcse_mean", "mcse_sd", "ess_bulk", "ess_tail", "r_hat"]
    page.table(["parameter"] + cols, [[name] + [float(row[c]) for c in cols] for name, row in summ.iterrows()],
               caption="ArviZ summary (94 % HDI); the full-precision table is in "
                       f"{prefix}summary.csv")
    name = f"{prefix}summary.csv"
    write_summary_csv(summ, folder / name)
    files.append(name)

    rows = [["chains x stored draws", f"{diag.chains} x {diag.draws:,}"]]
    if diag.acceptance is not None:
        what = "" if diag.accepted_meaning == "proposal accepted" else f" ({diag.accepted_meaning})"
        rows.append([f"acceptance rate per chain{what}", ", ".join(f"{a:.3f}" for a in diag.acceptance)])
    if diag.acceptance_all is not None:
        rows.append(["acceptance rate per chain, all iterations (attrs)",
                     ", ".join(f"{a:.3f}" for a in diag.acceptance_all)])
    if diag.divergences is not None:
        rows.append(["divergent transitions", str(diag.divergences)])
    if diag.step_size is not None:
        rows.append(["mean step size per chain", ", ".join(f"{s:.4g}" for s in diag.step_size)])
    for k, v in diag.nuts.items():
        rows.append([k, v])
    for k, v in diag.status_all.items():
        rows.append([f"{k} evaluations, all iterations (attrs)", "-" if v is None else f"{v:,}"])
    for k, v in diag.status_stored.items():
        rows.append([f"{k} proposals among stored draws", f"{v:,}"])
    page.table(["sampler statistic", "value"], rows)

    page.figure(save_figure(figures.trace_figure(idata), folder, f"{prefix}trace.png", dpi=dpi),
                "Trace plots: left the density of each chain, right the draws in order (one colour per chain, "
                "as in the legend). Chains that agree and look like stationary noise are what a converged run "
                "looks like.")
    page.figure(save_figure(figures.rank_figure(idata), folder, f"{prefix}rank.png", dpi=dpi),
                "Rank plots: the histogram of each chain's ranks among all draws. Flat bars mean the chains "
                "sample the same distribution; slopes or steps mean they do not.")

    # -- posterior
    page.heading("Posterior", sub)
    limits = figures.plot_limits(x)
    mlimits = figures.cover_curves(limits, grid_marginals)  # the marginals show the whole grid curve
    designs = pts.designs()
    marks = rep.marks
    page.figure(save_figure(figures.pair_figure(x, points=marks, limits=limits), folder, f"{prefix}pair.png",
                            dpi=dpi),
                "Pair plot of the draws (the paper's Fig. 9 triptych): 2-D histograms, lighter = visited more "
                "often; the diagonal holds each parameter's histogram.")
    priors = compute.prior_curves(model, mlimits)
    page.figure(save_figure(figures.marginals_figure(x, priors, points=marks, limits=mlimits,
                                                     grid=grid_marginals),
                            folder, f"{prefix}marginals.png", dpi=dpi),
                "Marginal posteriors (blue) with the prior (orange) drawn over them: where they differ, the "
                "record moved the prior." + (" Dashed: the grid posterior." if grid_marginals else ""))
    mb = pts.bins
    page.figure(save_figure(figures.modebin_figure(mb.edges, mb.counts, tuple(int(i) for i in mb.index),
                                                   points=marks),
                            folder, f"{prefix}modebin.png", dpi=max(dpi, figures.MODEBIN_MIN_DPI)),
                f"The 3-D histogram of the draws (the paper's Fig. 10): occupied bins coloured and sized by "
                f"visit count; the star and red box mark the most visited bin ({pts.mode_count:,} draws), "
                f"the paper's pick rule.")
    rows = [[k, *v] for k, v in designs.items()]
    rows.insert(2, ["HDI low (94 %)", *pts.hdi_low])
    rows.insert(3, ["HDI high (94 %)", *pts.hdi_high])
    for k, v in marks.items():
        if k not in designs:
            rows.append([k, *v])
    page.table(["design", "m_d [-]", "k_d [MN/m]", "c_d [MN·s/m]"], rows,
               caption="The mode-bin pick beside the posterior mean, the 94 % HDI and the highest-posterior draw")

    # -- response
    page.heading("Top-floor response", sub)
    resp = rep.responses
    series = {r.name: r.top_disp for r in resp if r.stable}
    t = next(r.time for r in resp if r.stable)
    page.figure(save_figure(figures.time_history_figure(t, series, title="top floor under the record"),
                            folder, f"{prefix}response.png", dpi=dpi),
                "Top-floor displacement for no TMD, the literature TMD and this run's pick (the paper's "
                "Figs. 7-8).")
    page.table(["design", "m_d [-]", "k_d [MN/m]", "c_d [MN·s/m]", "peak [m]", "RMS [m]", "misfit J",
                "peak red.", "RMS red.", "J red."],
               [[r.name, *(r.theta or ("-", "-", "-")), r.peak, r.rms, r.misfit, _pct(r.peak_reduction),
                 _pct(r.rms_reduction), _pct(r.misfit_reduction)] if r.stable else
                [r.name, *r.theta, "RK4 unstable", "", "", "", "", ""] for r in resp],
               caption=f"Misfit J = sum of x_top^2 / (2 sigma^2), sigma = {model.sigma:g} m; reductions vs "
                       f"no TMD")
    page.figure(save_figure(figures.envelope_figure(resp, title="envelopes over the height"), folder,
                            f"{prefix}envelopes.png", dpi=dpi),
                "Peak inter-story drift of every story and peak absolute acceleration of every floor (floors "
                "on the vertical axis), for each design.")
    quantities_table(page, resp)
    name = f"{prefix}designs.csv"
    write_designs_csv(pts, resp, folder / name)
    files.append(name)

    # -- settings
    page.heading("Run settings", sub)
    if collapse_model:
        page.open_details("Settings, software versions and model file of this run (click to open)")
    page.table(["setting", "value"], compute.run_settings(idata), cls="kv")
    page.table(["software (this report)", "version"], list(versions().items()), cls="kv")
    text = attrs.get("model_toml")
    if text:
        page.para(f"Model file {shown_path(attrs.get('model_path', ''))} as stored in the run:")
        page.pre(str(text))
    if collapse_model:
        page.close_details()
    files.extend(page.images[n_images:])
    rep.files = files
    return rep


def gate_banner(page: Page, rep: RunReport, *, command: str | None = None, what: str = "the numbers below",
                top: bool = False):
    """The gate's verdict as the first words of a run's section (``top``: of the page, above its contents): a
    warning with what to run, or one line saying the chains pass."""
    g = rep.gate
    if g is None:
        return
    if g.earned:
        text = (f"Converged: every R-hat <= {compute.RHAT_MAX} and every bulk ESS >= {compute.ESS_MIN}, and no "
                f"parameter piles up at a prior bound; the numbers below may be read as results.")
        note = rep.warning_note()
        if note:  # the gate passes, but the convergence section warns: say so here, not only there
            text = (f"Converged (the gate passes: every R-hat <= {compute.RHAT_MAX} and every bulk ESS >= "
                    f"{compute.ESS_MIN}, and no parameter piles up at a prior bound), with {note} in the "
                    f"convergence section below: read the numbers below as results subject to "
                    f"{'that warning' if len(rep.warnings) == 1 else 'those warnings'}.")
        if top:
            page.banner(text, "ok")
        else:
            page.ok(text)
        return
    cmd = command or run_command(rep)
    (page.banner if top else page.warning)(g.headline(what) + (" " + g.advice(cmd) if g.advice(cmd) else ""))


def run_command(rep: RunReport) -> str:
    """The ``tmd-bayes sample`` command that made a run, as far as the attrs tell (for the advice)."""
    a = rep.attrs
    model = shown_path(a.get("model_path", "")) or "MODEL.toml"
    s = str(a.get("sampler", "mh"))
    return f"tmd-bayes sample {model}" + ("" if s == "mh" else f" --sampler {s}")


def one_line(pts: compute.PointEstimates) -> str:
    """``m_d = .., k_d = .., c_d = ..`` of the mode-bin pick."""
    return ", ".join(f"{p} = {fmt(v)}" for p, v in zip(PARAM_NAMES, pts.mode_bin))
