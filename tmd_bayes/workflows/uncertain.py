"""Damper designs for an uncertain building (``tmd-bayes uncertain``, ``reports/uncertain/``).

The model file (default ``models/paper_10story_uncertain.toml``) declares the building's uncertainty
(``[structure]``, e.g. a lognormal stiffness multiplier) and the robust design's building draws
(``[ensemble]``). For each load case (the model's record, El Centro; and a record suite, by default the 22 'a'
components of the FEMA P695 far-field set) four designs are compared:

* **nominal**: the posterior mean of the damper on the nominal building (adapted MH; today's pipeline);
* **robust**: the posterior mean on the mean log-likelihood over the ``[ensemble]`` building draws
  (:class:`~tmd_bayes.inference.building_ensemble.EnsembleLikelihood`, adapted MH);
* **Den Hartog** at the literature damper's mass (:func:`tmd_bayes.design.baselines.classical_tmd`);
* **literature TMD** (the model's ``[tmd.reference]``).

For each design: a **detuning curve** (top-floor peak and RMS reduction against no damper on the same building,
and the peak inter-story drift, at story-stiffness multipliers 0.7-1.3; over a suite the median over its
records), and the **probability that it increases the peak** top-floor displacement over the building's
uncertainty: ``N`` buildings drawn from the ``[structure]`` prior, independently of the robust design's draws
(another seed stream), each with and without the damper. For one record, P = (number of buildings where the
peak grows) / N; over a suite, the mean over the buildings of the fraction of records where it grows. Its
Monte Carlo standard error is the sd of the per-building values / sqrt(N).

Compute functions return data; :func:`write_page` writes the page. Every comparative sentence is computed
from the numbers (:func:`compare_p_worse`); a sentence that rests on a posterior that fails the convergence
gate (:mod:`tmd_bayes.inference.gate`) is preceded by the gate's verdict and marked as not a conclusion.
"""

from __future__ import annotations

import shutil
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from tmd_bayes.config import ConfigError, ModelConfig, load_model, load_model_dict, parse_model_text
from tmd_bayes.design.baselines import classical_tmd
from tmd_bayes.design.robust import evaluate_designs
from tmd_bayes.inference.params import PARAM_NAMES
from tmd_bayes.inference.suite import SuiteLikelihood
from tmd_bayes.physics.structure import MEGA, Building

__all__ = ["UncertainSettings", "CaseResult", "UncertainResult", "DESIGN_ORDER", "MULTIPLIERS", "scaled_building",
           "case_likelihood", "response_table", "detuning", "p_worse", "compare_p_worse", "compare_means",
           "case_models", "run_case", "uncertain", "write_page", "run_uncertain", "DEFAULT_MODEL",
           "DETUNING_COLUMNS", "DESIGN_COLUMNS"]

#: the designs compared, in table order
DESIGN_ORDER = ("nominal", "robust", "Den Hartog", "literature TMD")
#: story-stiffness multipliers of the detuning curves
MULTIPLIERS = tuple(float(x) for x in np.round(np.linspace(0.7, 1.3, 13), 3))
#: the model ``tmd-bayes uncertain`` reads by default (relative to the checkout's models/)
DEFAULT_MODEL = "paper_10story_uncertain.toml"
#: the suite case: FEMA P695 far-field, 'a' components (22 records)
SUITE_SPEC = {"suite": "fema-p695-farfield", "components": "a", "scaling": "normalized"}
DETUNING_COLUMNS = ("case", "design", "stiffness_multiplier", "peak_reduction", "rms_reduction", "peak_drift_m",
                    "peak_m", "rms_m")
DESIGN_COLUMNS = ("case", "design", "m_d_fraction", "k_d_MN_per_m", "c_d_MNs_per_m", "peak_reduction_nominal",
                  "rms_reduction_nominal", "peak_drift_m_nominal", "mean_peak_reduction_uncertain",
                  "mean_rms_reduction_uncertain", "p_worse_peak", "p_worse_se", "n_buildings", "posterior_gate")


@dataclass(frozen=True)
class UncertainSettings:
    """Scale of the study.

    ``iterations``: MH iterations per chain of the one-record posteriors (nominal and robust);
    ``suite_iterations``: of the suite posteriors; ``suite_draws``: S of the suite's robust design (the record
    case uses the model's ``[ensemble] draws``); ``mc_draws`` / ``suite_mc_draws``: buildings of the P(worse)
    estimate; ``suite``: False skips the suite case.
    """

    iterations: int = 40_000
    suite_iterations: int = 8_000
    chains: int = 2
    burn: float = 0.25
    suite_draws: int = 8
    mc_draws: int = 400
    suite_mc_draws: int = 48
    multipliers: tuple = MULTIPLIERS
    seed: int = 20230501
    suite: bool = True
    quick: bool = False
    processes: int | None = None

    @classmethod
    def quick_scale(cls, **kw) -> "UncertainSettings":
        """A few minutes' worth: short chains (not converged), few buildings."""
        base = dict(iterations=4000, suite_iterations=600, suite_draws=4, mc_draws=100, suite_mc_draws=12,
                    quick=True)
        base.update(kw)
        return cls(**base)


@dataclass
class CaseResult:
    """One load case: designs, posterior gates, detuning curves, P(worse)."""

    label: str
    records: str                          # what the records are, for the page
    n_records: int
    draws_s: int                          # S of the robust design
    designs: dict                         # name -> θ (paper units)
    gates: dict                           # "nominal" / "robust" -> Gate
    summaries: dict                       # "nominal" / "robust" -> arviz summary DataFrame
    multipliers: np.ndarray
    curves: dict                          # design (and "none") -> {"peak_reduction", "rms_reduction", "peak_drift_m",
    #                                       "peak_m", "rms_m"}: arrays over the multipliers
    worse: dict                           # design -> (P, se)
    mean_reduction: dict                  # design -> (mean over buildings of the (median) peak reduction, se)
    n_buildings: int
    seconds: float = 0.0
    mean_rms_reduction: dict = field(default_factory=dict)   # the same for the RMS reduction

    def earned(self, design: str) -> bool:
        """True when the design does not rest on a posterior that fails the gate."""
        g = self.gates.get(design)
        return g is None or g.earned


@dataclass
class UncertainResult:
    """Everything the page shows."""

    settings: UncertainSettings
    model_path: str
    structure: str                        # the [structure] prior, in words
    cases: list = field(default_factory=list)
    command: str = ""
    seconds: float = 0.0


# ------------------------------------------------------------------------------------------- physics
def scaled_building(building: Building, multiplier: float) -> Building:
    """``building`` with every story stiffness times ``multiplier`` (masses and dampings as they are)."""
    return Building(building.masses, building.stiffnesses * float(multiplier), building.dampings)


def case_likelihood(model: ModelConfig, building: Building) -> SuiteLikelihood:
    """A :class:`SuiteLikelihood` of ``model``'s record(s) on ``building`` (one record: a suite of one), the
    evaluator of :func:`tmd_bayes.design.robust.evaluate_designs`."""
    from tmd_bayes.physics.suites import RecordSuite

    suite = model.suite() if model.is_suite else RecordSuite(model.record().name, (model.record(),))
    return SuiteLikelihood(building, suite, model.sigma, model.tmd_floor, model.substeps, method=model.method,
                           rho_inf=model.rho_inf)


def response_table(model: ModelConfig, building: Building, designs: dict):
    """Peak and RMS top-floor displacement and the peak inter-story drift (max over stories) of no damper
    (first row) and each design on every record: (names, peak (D, R), rms (D, R), drift (D, R))."""
    like = case_likelihood(model, building)
    ev = evaluate_designs(like, {"none": None, **designs}, method=model.method)
    like.close()
    return ev.designs, ev.peak, ev.rms, np.max(ev.drift_env, axis=2)


def detuning(model: ModelConfig, designs: dict, multipliers=MULTIPLIERS) -> dict:
    """Detuning curves: for each design (and ``"none"``) arrays over ``multipliers`` of the median over the
    records of the peak and RMS reduction against no damper on the same building, the peak drift (m) and the
    top-floor peak and RMS (m). θ is the same damper (kg, N/m, N·s/m) on every building."""
    out = {n: {k: np.empty(len(multipliers)) for k in DETUNING_COLUMNS[3:]} for n in ("none", *designs)}
    for j, c in enumerate(multipliers):
        names, peak, rms, drift = response_table(model, scaled_building(model.building, c), designs)
        for d, n in enumerate(names):
            o = out[n]
            o["peak_reduction"][j] = np.median(1 - peak[d] / peak[0])
            o["rms_reduction"][j] = np.median(1 - rms[d] / rms[0])
            o["peak_drift_m"][j] = np.median(drift[d])
            o["peak_m"][j] = np.median(peak[d])
            o["rms_m"][j] = np.median(rms[d])
    return out


def p_worse(model: ModelConfig, structure, designs: dict, draws: np.ndarray) -> tuple[dict, dict, dict]:
    """The probability over the buildings ``draws`` (flat multipliers of ``structure``) that each design
    increases the top-floor peak against no damper on the same building.

    Returns
    -------
    worse : dict
        design -> (P, Monte Carlo standard error): per building, the fraction of the records where the peak
        grows (one record: 0 or 1; an RK4-unstable response counts as growing); P is their mean, the error
        their sd (ddof 1) / sqrt(N).
    mean_reduction : dict
        design -> (mean over the buildings of the median peak reduction over the records, its standard error).
    mean_rms_reduction : dict
        The same for the RMS reduction (the robust design's objective is a mean-square misfit).
    """
    names = list(designs)
    frac = np.empty((len(names), len(draws)))
    red = np.empty((len(names), len(draws)))
    red_rms = np.empty((len(names), len(draws)))
    m_nom = model.building.total_mass
    for j, x in enumerate(np.atleast_2d(draws)):
        b = structure.building(x)
        r = m_nom / b.total_mass  # the same damper in kg on every building
        th = {n: (t[0] * r, t[1], t[2]) for n, t in designs.items()}
        _, peak, rms, _ = response_table(model, b, th)
        for d in range(len(names)):
            p = peak[d + 1]
            frac[d, j] = np.mean(~(p <= peak[0]))
            red[d, j] = np.median(1 - p / peak[0])
            red_rms[d, j] = np.median(1 - rms[d + 1] / rms[0])
    n = frac.shape[1]
    se = (lambda v: float(np.std(v, ddof=1) / np.sqrt(n)) if n > 1 else float("nan"))
    worse = {nm: (float(np.mean(frac[d])), se(frac[d])) for d, nm in enumerate(names)}
    mean_red = {nm: (float(np.mean(red[d])), se(red[d])) for d, nm in enumerate(names)}
    mean_rms = {nm: (float(np.mean(red_rms[d])), se(red_rms[d])) for d, nm in enumerate(names)}
    return worse, mean_red, mean_rms


def format_p(p: float, se: float, n: int | None = None) -> str:
    """P ± se; a P of 0 (no building made it worse) as 0 with the 95 % upper bound 3/n (the rule of three),
    not as "0.000 ± 0.000", which would claim certainty."""
    if p == 0 and n:
        return f"0 (none of {n} buildings; 95 % upper bound {3.0 / n:.3f})"
    return f"{p:.3f} ± {se:.3f}"


def compare_p_worse(a_name: str, a: tuple, b_name: str, b: tuple, n: int | None = None) -> str:
    """One sentence comparing two P(worse) estimates (P, se), the direction and the size from the numbers;
    a difference within 2 combined standard errors is said to be not resolved. ``n``: the buildings (for the
    upper bound of a P of 0)."""
    (pa, sa), (pb, sb) = a, b
    d = pa - pb
    comb = float(np.hypot(sa, sb)) if np.isfinite(sa) and np.isfinite(sb) else float("nan")
    head = f"{a_name}: P(peak grows) = {format_p(pa, sa, n)}; {b_name}: {format_p(pb, sb, n)}. "
    if d == 0:
        return head + ("Neither design made the peak grow on any building: the buildings do not tell them apart."
                       if pa == 0 else "The two are equal.")
    lower, higher = (a_name, b_name) if d < 0 else (b_name, a_name)
    if not np.isfinite(comb) or abs(d) <= 2 * comb:
        return head + (f"{lower} is lower by {abs(d):.3f}, within 2 Monte Carlo standard errors "
                       f"({2 * comb:.3f}): the difference is not resolved by these buildings.")
    return head + (f"{lower} is less likely to increase the peak than {higher}, by {abs(d):.3f} "
                   f"({abs(d) / comb:.1f} standard errors).")


def compare_means(what: str, robust: tuple, nominal: tuple, n: int) -> str:
    """The robust and nominal designs' mean ``what`` reduction over ``n`` buildings, (mean, se) each: which is
    larger and by how much, from the numbers (the buildings are common to both, so the se of the difference is
    not the two combined; the sentence gives each se)."""
    (a, sa), (b, sb) = robust, nominal
    d = a - b
    if d == 0:
        return f"Averaged over the {n} buildings both designs cut the {what} by {_pct(a)}."
    return (f"Averaged over the {n} buildings the robust design cuts the {what} by {_pct(a)} (± {100 * sa:.1f}), the "
            f"nominal design by {_pct(b)} (± {100 * sb:.1f}): the robust design gives {abs(100 * d):.1f} percentage "
            f"points {'more' if d > 0 else 'less'} {what} reduction.")


# ------------------------------------------------------------------------------------------- models
def case_models(model: ModelConfig, *, suite: bool, draws: int | None = None, iterations: int | None = None,
                chains: int | None = None) -> tuple[ModelConfig, ModelConfig]:
    """(nominal model, robust model) of one load case from the uncertain model: the nominal one without
    ``[structure]`` / ``[ensemble]``; ``suite``: the record replaced by :data:`SUITE_SPEC`; ``draws`` sets the
    robust model's ``[ensemble] draws``."""
    if "ensemble" not in model.extra:
        raise ConfigError(f"{model.path}: tmd-bayes uncertain needs [structure] and [ensemble] (the uncertain "
                          f"building and its draws)")
    doc = parse_model_text(model.text, model.path)
    if suite:
        doc["record"] = dict(SUITE_SPEC)
    samp = doc.setdefault("sampler", {})
    if iterations is not None:
        samp["iterations"] = int(iterations)
    if chains is not None:
        samp["chains"] = int(chains)
    robust_doc = {k: (dict(v) if isinstance(v, dict) else v) for k, v in doc.items()}
    if draws is not None:
        robust_doc["ensemble"] = {**doc["ensemble"], "draws": int(draws)}
    nominal_doc = {k: v for k, v in doc.items() if k not in ("structure", "ensemble")}
    return load_model_dict(nominal_doc, model.path), load_model_dict(robust_doc, model.path)


def _summary(idata):
    import arviz as az

    return az.summary(idata, var_names=list(PARAM_NAMES), kind="all", hdi_prob=0.94, round_to="none")


def _log(msg, stream):
    print(msg, file=stream or sys.stderr, flush=True)


def run_case(model: ModelConfig, s: UncertainSettings, *, suite: bool, progress: bool = False,
             stream=None) -> CaseResult:
    """One load case: the nominal and robust posteriors (adapted MH), the classical designs, the detuning
    curves and P(worse) (see the module docstring)."""
    from tmd_bayes.inference.building_ensemble import ensemble_for
    from tmd_bayes.inference.gate import check_run
    from tmd_bayes.inference.mh import sample_mh
    from tmd_bayes.inference.priors import JointPrior
    from tmd_bayes.inference.suite import likelihood_for

    t0 = time.perf_counter()
    iters = s.suite_iterations if suite else s.iterations
    nominal, robust = case_models(model, suite=suite, draws=s.suite_draws if suite else None, iterations=iters)
    label = "FEMA P695 far-field ('a' components)" if suite else f"{model.record().name}"
    if suite:
        nominal.suite(progress=progress)
        robust.suite(progress=progress)
    structure = robust.extra["structure"]
    ens = ensemble_for(robust)
    runs = {}
    for name, m, lk in (("nominal", nominal, likelihood_for(nominal)), ("robust", robust, ens)):
        _log(f"      {label}: {name} posterior, adapted MH {s.chains} x {iters:,} iterations"
             + (f" on {ens.n_draws} building draws" if name == "robust" else ""), stream)
        runs[name] = sample_mh(m, likelihood=lk, chains=s.chains, iterations=iters, burn=s.burn, seed=s.seed,
                               adapt=True, processes=s.processes, progress=progress, pointwise=False)
    summaries = {n: _summary(idata) for n, idata in runs.items()}
    prior = JointPrior.from_config(nominal.priors)
    gates = {n: check_run(idata, prior=prior, summary=summaries[n], bins=nominal.sampler.bins)
             for n, idata in runs.items()}
    designs = {n: tuple(float(summaries[n].loc[p, "mean"]) for p in PARAM_NAMES) for n in runs}
    ref = nominal.cases.get("reference")
    md_frac = ref.md_frac if ref is not None else 0.03
    dh = classical_tmd(nominal.building, md_frac * nominal.building.total_mass, "den_hartog", nominal.tmd_floor)
    designs["Den Hartog"] = (md_frac, dh.stiffness / MEGA, dh.damping / MEGA)
    if ref is not None:
        designs["literature TMD"] = tuple(ref.theta)
    _log(f"      {label}: detuning curves at {len(s.multipliers)} stiffness multipliers", stream)
    curves = detuning(nominal, designs, s.multipliers)
    n_mc = s.suite_mc_draws if suite else s.mc_draws
    _log(f"      {label}: P(worse) over {n_mc} buildings from the prior", stream)
    mc = structure.sample(np.random.default_rng(np.random.SeedSequence([int(s.seed), 4])), n_mc)
    worse, mean_red, mean_rms = p_worse(nominal, structure, designs, mc)
    n_rec = len(nominal.suite()) if suite else 1
    recs = (f"{n_rec} records of fema-p695-farfield (the 'a' components, FEMA-normalized)" if suite
            else f"the record {label}")
    return CaseResult(label, recs, n_rec, ens.n_draws, designs, gates, summaries, np.asarray(s.multipliers),
                      curves, worse, mean_red, n_mc, time.perf_counter() - t0, mean_rms)


def describe_structure(structure) -> str:
    """The ``[structure]`` prior in words: ``stiffness_scale ~ lognormal(mu=0, sigma=0.15)``."""
    return "; ".join(f"{n} ~ {d}" for n, d in structure.joint().describe().items())


def uncertain(model: ModelConfig, s: UncertainSettings, *, progress: bool = False, stream=None) -> UncertainResult:
    """The study: the model's record, then (``s.suite``) the FEMA far-field 'a' components."""
    t0 = time.perf_counter()
    res = UncertainResult(s, str(model.path), describe_structure(model.extra["structure"]))
    cases = [False, True] if s.suite else [False]
    for k, suite in enumerate(cases):
        _log(f"[{k + 1}/{len(cases)}] {'suite' if suite else 'record'} case", stream)
        res.cases.append(run_case(model, s, suite=suite, progress=progress, stream=stream))
    res.seconds = time.perf_counter() - t0
    return res


# ------------------------------------------------------------------------------------------- page
def gate_lines(res: UncertainResult) -> list[str]:
    """The gate's verdict for each posterior that fails it (the page's first lines)."""
    out = []
    for c in res.cases:
        for name, g in c.gates.items():
            if not g.earned:
                out.append(g.headline(f"the {name} design ({c.label}) and every number computed from it").replace(
                    "NOT CONVERGED:", f"NOT CONVERGED ({name} posterior, {c.label}):").replace(
                    "THE PRIOR'S BOUND DECIDES:", f"THE PRIOR'S BOUND DECIDES ({name} posterior, {c.label}):"))
    return out


def _pct(x) -> str:
    return f"{100 * x:.1f} %" if np.isfinite(x) else "n/a"


def design_rows(c: CaseResult) -> list[list]:
    """The table of one case: θ, the reductions on the nominal building, the mean over the uncertainty,
    P(worse) ± se, the gate."""
    j = int(np.argmin(np.abs(c.multipliers - 1.0)))
    rows = []
    for n in [d for d in DESIGN_ORDER if d in c.designs]:
        th, cu = c.designs[n], c.curves[n]
        g = c.gates.get(n)
        rows.append([n, th[0], th[1], th[2], _pct(cu["peak_reduction"][j]), _pct(cu["rms_reduction"][j]),
                     cu["peak_drift_m"][j], _pct(c.mean_reduction[n][0]),
                     _pct(c.mean_rms_reduction[n][0]) if n in c.mean_rms_reduction else "n/a",
                     format_p(c.worse[n][0], c.worse[n][1], c.n_buildings), g.verdict() if g is not None else "fixed design"])
    return rows


DESIGN_HEADER = ["design", "m_d [fraction]", "k_d [MN/m]", "c_d [MN·s/m]", "peak red. (nominal)",
                 "RMS red. (nominal)", "peak drift (nominal) [m]", "mean peak red. (uncertain)",
                 "mean RMS red. (uncertain)", "P(peak grows) ± se", "posterior"]


def case_sentences(c: CaseResult) -> list[str]:
    """Plain-words findings of one case; each that rests on a posterior failing the gate is marked."""
    out = []

    def mark(names, text):
        bad = [n for n in names if not c.earned(n)]
        if bad:
            return (f"Not a conclusion ({', '.join(bad)} posterior not converged or decided by a prior bound, see "
                    f"the top of the page): " + text)
        return text

    if "robust" in c.worse and "nominal" in c.worse:
        out.append(mark(["robust", "nominal"], compare_p_worse("robust", c.worse["robust"], "nominal",
                                                               c.worse["nominal"], c.n_buildings)))
        for what, means in (("peak", c.mean_reduction), ("RMS", c.mean_rms_reduction)):
            if "robust" in means and "nominal" in means:
                out.append(mark(["robust", "nominal"], compare_means(what, means["robust"], means["nominal"],
                                                                     c.n_buildings)))
    j = int(np.argmin(np.abs(c.multipliers - 1.0)))
    lo, hi = 0, len(c.multipliers) - 1
    for n in [d for d in DESIGN_ORDER if d in c.curves]:
        cu = c.curves[n]["peak_reduction"]
        out.append(mark([n], f"{n}: peak reduction {_pct(cu[j])} on the nominal building, {_pct(cu[lo])} at "
                             f"stiffness x{c.multipliers[lo]:g} and {_pct(cu[hi])} at x{c.multipliers[hi]:g}."))
    return out


def detuning_figure(c: CaseResult):
    """Three panels against the stiffness multiplier: peak and RMS reduction, peak drift."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    names = [d for d in DESIGN_ORDER if d in c.curves]
    colors = {n: f"C{i}" for i, n in enumerate(DESIGN_ORDER)}
    for ax, key, ylab in zip(axes, ("peak_reduction", "rms_reduction", "peak_drift_m"),
                             ("top-floor peak reduction [%]", "top-floor RMS reduction [%]",
                              "peak inter-story drift [m]")):
        for n in names + (["none"] if key == "peak_drift_m" else []):
            y = c.curves[n][key] * (100 if key != "peak_drift_m" else 1)
            ax.plot(c.multipliers, y, marker="o", ms=3, label="no damper" if n == "none" else n,
                    ls="--" if n == "none" else "-", color=colors.get(n, "0.4"))
        ax.axvline(1.0, color="0.6", lw=0.8)
        if key != "peak_drift_m":
            ax.axhline(0.0, color="k", lw=0.8)
        ax.set_xlabel("story-stiffness multiplier")
        ax.set_ylabel(ylab)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[2].legend(fontsize=8)
    fig.suptitle(f"detuning: {c.label}" + (" (median over the records)" if c.n_records > 1 else ""), fontsize=10)
    fig.tight_layout()
    return fig


def write_page(res: UncertainResult, folder: Path, *, dpi: int = 90) -> Path:
    """index.html with its figures and CSVs (designs.csv, detuning.csv) in ``folder``; a link to
    ``calibration/index.html`` when that page exists there."""
    from tmd_bayes.report.html import Page, save_figure, shown_path, write_table_csv

    folder = Path(folder)
    s = res.settings
    page = Page("tmd-bayes uncertain: damper designs for an uncertain building"
                + (" (--quick scale)" if s.quick else ""))
    for line in gate_lines(res):
        page.banner(line)
    page.para(f"Model {shown_path(res.model_path)}; the building's uncertainty: {res.structure}. Designs: the "
              f"posterior mean on the nominal building ('nominal') and on the mean log-likelihood over S fixed "
              f"building draws ('robust', common random numbers), both adapted Metropolis-Hastings ({s.chains} "
              f"chains, burn-in {s.burn:g}, seed {s.seed}); Den Hartog at the literature damper's mass; the "
              f"literature TMD. Whole run {res.seconds:.0f} s.")
    if res.command:
        page.pre(res.command, summary="command")
    if all(g.earned for c in res.cases for g in c.gates.values()):
        page.ok("Every posterior passes the convergence gate (R-hat <= 1.01, bulk ESS >= 400) and no prior bound "
                "decides a design.")
    page.para("P(peak grows): the probability, over buildings drawn from the prior (independently of the robust "
              "design's own draws), that the damper makes the top-floor peak displacement larger than with no "
              "damper on the same building; over a suite, the mean over the buildings of the fraction of records "
              "where it does. ± one Monte Carlo standard error. Reductions over a suite are medians over its "
              "records.", "note")
    det_rows, des_rows = [], []
    for k, c in enumerate(res.cases):
        page.heading(c.label)
        extra = (f" The suite case uses the 22 'a' components only and S = {c.draws_s} building draws for the "
                 f"robust design, to keep the run within minutes." if c.n_records > 1 else "")
        page.para(f"{c.records}; robust design over S = {c.draws_s} building draws; P(peak grows) over "
                  f"{c.n_buildings} buildings; {s.suite_iterations if c.n_records > 1 else s.iterations:,} "
                  f"iterations per chain; {c.seconds:.0f} s." + extra)
        rows = design_rows(c)
        page.table(DESIGN_HEADER, rows, caption="reductions against no damper on the same building")
        for line in case_sentences(c):
            page.para(line)
        name = f"detuning_{k + 1}.png"
        page.figure(save_figure(detuning_figure(c), folder, name, dpi=dpi),
                    f"detuning curves, {c.label}: reductions and peak drift against the story-stiffness multiplier")
        for r in rows:
            th = c.designs[r[0]]
            des_rows.append([c.label, r[0], *th, c.curves[r[0]]["peak_reduction"][int(np.argmin(
                np.abs(c.multipliers - 1.0)))], c.curves[r[0]]["rms_reduction"][int(np.argmin(
                    np.abs(c.multipliers - 1.0)))], c.curves[r[0]]["peak_drift_m"][int(np.argmin(
                        np.abs(c.multipliers - 1.0)))], c.mean_reduction[r[0]][0],
                c.mean_rms_reduction.get(r[0], (float("nan"),))[0], c.worse[r[0]][0],
                c.worse[r[0]][1], c.n_buildings, r[-1]])
        for n, cu in c.curves.items():
            for j, m in enumerate(c.multipliers):
                det_rows.append([c.label, n, float(m), *(float(cu[key][j]) for key in DETUNING_COLUMNS[3:])])
        page.open_details(f"posterior summaries ({c.label})")
        for n, df in c.summaries.items():
            page.table(["param", "mean", "sd", "hdi 3 %", "hdi 97 %", "ess bulk", "r_hat"],
                       [[p, df.loc[p, "mean"], df.loc[p, "sd"], df.loc[p, "hdi_3%"], df.loc[p, "hdi_97%"],
                         df.loc[p, "ess_bulk"], df.loc[p, "r_hat"]] for p in PARAM_NAMES], caption=n)
        page.close_details()
    page.heading("Calibration demonstration")
    if (folder / "calibration" / "index.html").is_file():
        page.blocks.append('<p>The building learnt from a measured response, and the damper designed on the '
                           'calibrated posterior: <a href="calibration/index.html">calibration/index.html</a>.</p>')
    else:
        page.para("Not written yet: the calibration demonstration goes in calibration/index.html beside this page.")
    write_table_csv(folder / "designs.csv", DESIGN_COLUMNS, des_rows)
    write_table_csv(folder / "detuning.csv", DETUNING_COLUMNS, det_rows)
    page.para("Files: designs.csv (the tables above), detuning.csv (every curve: one row per case, design and "
              "multiplier; 'none' is no damper).", "note")
    index = folder / "index.html"
    index.write_text(page.render(), encoding="utf-8")
    return index


def run_uncertain(model_path=None, out_dir="reports/uncertain", *, settings: UncertainSettings | None = None,
                  progress: bool = False, dpi: int = 90, command: str = "", stream=None):
    """Load the model, run :func:`uncertain`, write the page into ``out_dir``: replaced on success, keeping a
    ``calibration/`` folder it holds (another command writes it). Returns (index path, result)."""
    from tmd_bayes.config import default_model_path
    from tmd_bayes.fileio import atomic_dir

    model = load_model(model_path or Path(default_model_path()).parent / DEFAULT_MODEL)
    s = settings or UncertainSettings(seed=model.sampler.seed)
    out_dir = Path(out_dir)
    with atomic_dir(out_dir) as tmp:
        if (out_dir / "calibration").is_dir():
            shutil.copytree(out_dir / "calibration", tmp / "calibration")
        res = uncertain(model, s, progress=progress, stream=stream)
        res.command = command
        index = write_page(res, tmp, dpi=dpi)
    return out_dir / index.name, res


def settings_replace(s: UncertainSettings, **kw) -> UncertainSettings:
    """``s`` with the given fields replaced, None values ignored."""
    return replace(s, **{k: v for k, v in kw.items() if v is not None})
