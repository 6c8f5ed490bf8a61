"""Numbers and tables of a run report, computed from InferenceData in the shared run-file layout.

Nothing here draws. Every function takes an :class:`arviz.InferenceData` (or arrays / a model) and returns
plain values, small frozen dataclasses or a :class:`pandas.DataFrame`; :mod:`tmd_bayes.report.figures`
draws them and :mod:`tmd_bayes.report.html` writes them out.

θ = (m_d as a fraction of the total building mass, k_d in MN/m, c_d in MN·s/m) everywhere here (the
paper's units, as stored in the run file).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tmd_bayes.config import PARAM_NAMES, ModelConfig, load_model, model_from_text
from tmd_bayes.report.html import shown_path
from tmd_bayes.inference.likelihood import (STATUS_NAMES, STATUS_NONFINITE, STATUS_OUT_OF_SUPPORT, STATUS_STROKE,
                                            STATUS_UNSTABLE)

__all__ = ["RHAT_MAX", "ESS_MIN", "HDI_PROB", "PAPER_DESIGN", "run_attrs", "summary_table", "SamplerDiagnostics",
           "sampler_diagnostics", "convergence_warnings", "warning_topics", "draws", "PointEstimates", "point_estimates",
           "ResponseRow", "response_table", "prior_curves", "model_from_run", "run_settings"]

#: R-hat above this is reported as "not converged", bulk or tail ESS below ESS_MIN as too few effective draws
#: (Vehtari et al. 2021); the one definition is the convergence gate's
from tmd_bayes.inference.gate import ESS_MIN, RHAT_MAX  # noqa: E402
#: credible mass of the HDI columns (ArviZ's default: hdi_3% .. hdi_97%)
HDI_PROB = 0.94
#: the paper's MCMC optimum (section IV.2): m_d fraction, k_d MN/m, c_d MN·s/m, for runs whose model has no
#: [tmd.paper] case
PAPER_DESIGN = (0.0453, 2.7758, 0.2124)


def _az():
    import warnings

    with warnings.catch_warnings():  # ArviZ 0.23 announces its refactor on import
        warnings.simplefilter("ignore", FutureWarning)
        import arviz as az
    return az


def run_attrs(idata) -> dict:
    """The run's attrs: those of the file's root merged with the posterior group's (root wins)."""
    out = dict(getattr(idata, "posterior").attrs) if "posterior" in idata.groups() else {}
    out.update(getattr(idata, "attrs", {}) or {})
    return out


def summary_table(idata, *, round_to="none"):
    """ArviZ summary of m_d, k_d, c_d: mean, sd, hdi_3%, hdi_97%, mcse_mean, mcse_sd, ess_bulk, ess_tail, r_hat.

    Returns
    -------
    pandas.DataFrame
        Exactly ``arviz.summary(idata, var_names=[m_d, k_d, c_d], round_to=round_to)`` (full precision by
        default), one row per parameter.
    """
    az = _az()
    return az.summary(idata, var_names=list(PARAM_NAMES), round_to=round_to, hdi_prob=HDI_PROB)


def draws(idata) -> np.ndarray:
    """Posterior draws as an array of shape (chain, draw, 3) in θ order (m_d, k_d, c_d), paper units."""
    post = idata.posterior
    return np.stack([np.asarray(post[p].values, dtype=float) for p in PARAM_NAMES], axis=-1)


@dataclass(frozen=True)
class SamplerDiagnostics:
    """Sampler-specific health numbers of a run.

    Attributes
    ----------
    sampler : str
        ``mh``, ``nuts``, ``demetropolisz``, ... (attrs ``sampler``; "unknown" if absent).
    chains, draws : int
        Shape of the posterior.
    acceptance : tuple of float or None
        Fraction of stored iterations whose proposal was accepted, per chain (sample_stats ``accepted``).
    acceptance_all : tuple of float or None
        Over all iterations, burn-in included, as the sampler recorded it (attrs ``acceptance_rate``).
    divergences : int or None
        Number of divergent transitions (NUTS ``diverging``), over all chains.
    step_size : tuple of float or None
        Mean step size per chain (NUTS ``step_size``).
    nuts : dict
        NUTS extras when present: mean ``acceptance_rate`` (the tree's mean Metropolis probability), mean
        ``tree_depth``, number of draws that ``reached_max_treedepth``.
    accepted_meaning : str
        How the sampler defined ``accepted`` (attrs ``accepted_meaning``; "proposal accepted" for MH).
    status_stored : dict name -> int
        Likelihood status of the proposals over the stored draws (sample_stats ``status``).
    status_all : dict name -> int or None
        Counts over all iterations, burn-in included, as the sampler recorded them in attrs
        (``n_unstable``, ``n_nonfinite``, ``n_out_of_support``); None where an attr is missing.
    """

    sampler: str
    chains: int
    draws: int
    acceptance: tuple | None
    acceptance_all: tuple | None
    divergences: int | None
    step_size: tuple | None
    status_stored: dict
    status_all: dict
    nuts: dict = field(default_factory=dict)
    accepted_meaning: str = "proposal accepted"


_ATTR_COUNTS = {STATUS_UNSTABLE: "n_unstable", STATUS_NONFINITE: "n_nonfinite",
                STATUS_OUT_OF_SUPPORT: "n_out_of_support", STATUS_STROKE: "n_stroke_limit"}


def sampler_diagnostics(idata) -> SamplerDiagnostics:
    """Acceptance rate (MH), divergences and step size (NUTS) and likelihood status counts of a run."""
    attrs = run_attrs(idata)
    post = idata.posterior
    nc, nd = int(post.sizes["chain"]), int(post.sizes["draw"])
    ss = idata.sample_stats if "sample_stats" in idata.groups() else None
    acc = div = step = None
    nuts = {}
    stored = {STATUS_NAMES[s]: 0 for s in _ATTR_COUNTS}
    if ss is not None:
        if "accepted" in ss:
            a = np.asarray(ss["accepted"].values, dtype=float).reshape(nc, -1)
            acc = tuple(float(np.nanmean(row)) for row in a)
        if "diverging" in ss:
            div = int(np.asarray(ss["diverging"].values, dtype=bool).sum())
        if "step_size" in ss:
            s = np.asarray(ss["step_size"].values, dtype=float).reshape(nc, -1)
            step = tuple(float(np.nanmean(row)) for row in s)
        if "acceptance_rate" in ss:
            nuts["mean acceptance probability (NUTS)"] = float(np.nanmean(ss["acceptance_rate"].values))
        if "tree_depth" in ss:
            nuts["mean tree depth"] = float(np.nanmean(ss["tree_depth"].values))
        if "reached_max_treedepth" in ss:
            nuts["draws that hit the maximum tree depth"] = int(np.sum(ss["reached_max_treedepth"].values))
        if "status" in ss:
            st = np.asarray(ss["status"].values)
            for code in _ATTR_COUNTS:
                stored[STATUS_NAMES[code]] = int(np.sum(st == code))
    acc_all = attrs.get("acceptance_rate")
    if acc_all is not None:
        acc_all = tuple(float(v) for v in np.atleast_1d(acc_all))
    all_counts = {}
    for code, key in _ATTR_COUNTS.items():
        v = attrs.get(key)
        all_counts[STATUS_NAMES[code]] = None if v is None else int(v)
    stroke = STATUS_NAMES[STATUS_STROKE]  # only runs with a stroke limit report it
    if all_counts[stroke] is None and not stored[stroke]:
        del all_counts[stroke], stored[stroke]
    return SamplerDiagnostics(str(attrs.get("sampler", "unknown")), nc, nd, acc, acc_all, div, step, stored,
                              all_counts, nuts, str(attrs.get("accepted_meaning", "proposal accepted")))


def _rhat_advice(sampler: str) -> str:
    """What to try when the chains disagree, for this kind of sampler."""
    if sampler == "mh":
        return "tune the proposal steps (--adapt if the run did not adapt, or other [sampler] step values)"
    if sampler in ("nuts", "nutpie"):
        return "tune longer (--tune) and check the divergences below"
    if sampler == "smc":
        return "use more particles (--draws)"
    return "tune longer (--tune)"


def convergence_warnings(summary, diagnostics: SamplerDiagnostics | None = None, *, rhat_max=RHAT_MAX,
                         ess_min=ESS_MIN) -> list[str]:
    """Plain-words warnings from an ArviZ summary table (and the sampler diagnostics).

    At most one sentence per parameter, naming every problem it has: R-hat > ``rhat_max`` (the chains
    disagree), R-hat not computable (a single chain), bulk or tail ESS < ``ess_min`` (too few effective draws
    for a precise mean / HDI); plus one for divergent transitions (NUTS). An empty list means nothing to warn
    about.
    """
    out = []
    for name, row in summary.iterrows():
        parts, advice = [], []
        r = float(row["r_hat"])
        if not np.isfinite(r):
            parts.append("R-hat could not be computed (it needs at least two chains)")
            advice.append("run more chains")
        elif r > rhat_max:
            parts.append(f"R-hat = {r:.3f} > {rhat_max}: the chains have not converged to the same distribution")
            advice.append(_rhat_advice(diagnostics.sampler if diagnostics is not None else "mh"))
        low = []
        for col, what, of in (("ess_bulk", "bulk", "mean"), ("ess_tail", "tail", "HDI")):
            e = float(row[col])
            if not np.isfinite(e) or e < ess_min:
                low.append((what, "undefined" if not np.isfinite(e) else f"{e:.0f}", of))
        if low:
            parts.append(" and ".join(f"{w} effective sample size = {v}" for w, v, _ in low) + f" < {ess_min}: "
                         f"too few independent draws for a precise " + " and ".join(o for _, _, o in low))
            advice.insert(0, "run longer")
        if parts:
            s = f"{name}: " + "; ".join(parts) + ". " + ", ".join(advice).capitalize() + "."
            out.append(s.replace(", tune", "; tune"))
    if diagnostics is not None and diagnostics.divergences:
        out.append(f"{diagnostics.divergences} divergent transitions: NUTS could not follow the posterior "
                   f"everywhere; the draws may be biased (raise --target-accept, e.g. 0.95).")
    return out


def warning_topics(summary, diagnostics: SamplerDiagnostics | None = None, *, rhat_max=RHAT_MAX,
                   ess_min=ESS_MIN) -> list[str]:
    """What :func:`convergence_warnings` warns about, in a few words each (for a table cell or a verdict):
    ``["tail ESS of c_d"]``, ``["R-hat of k_d", "bulk ESS of k_d, c_d", "3 divergences"]``; empty when it warns
    about nothing. Same thresholds and tests as :func:`convergence_warnings`."""
    kinds: dict[str, list[str]] = {"R-hat": [], "bulk ESS": [], "tail ESS": []}
    for name, row in summary.iterrows():
        r = float(row["r_hat"])
        if not np.isfinite(r) or r > rhat_max:
            kinds["R-hat"].append(str(name))
        for col, what in (("ess_bulk", "bulk ESS"), ("ess_tail", "tail ESS")):
            e = float(row[col])
            if not np.isfinite(e) or e < ess_min:
                kinds[what].append(str(name))
    out = [f"{k} of {', '.join(v)}" for k, v in kinds.items() if v]
    if diagnostics is not None and diagnostics.divergences:
        n = int(diagnostics.divergences)
        out.append(f"{n} divergence{'s' if n != 1 else ''}")
    return out


@dataclass(frozen=True)
class PointEstimates:
    """Candidate damper designs from one run, each θ = (m_d fraction, k_d MN/m, c_d MN·s/m).

    Attributes
    ----------
    mean : ndarray (3,)
    hdi_low, hdi_high : ndarray (3,)
        Ends of the ``hdi_prob`` highest-density interval of each marginal.
    max_lp : ndarray (3,)
        Stored draw with the highest log posterior (sample_stats ``lp``; the mean if ``lp`` is absent).
    mode_bin : ndarray (3,)
        Centre of the most visited bin of the 3-D histogram (the paper's pick, Fig. 10).
    mode_count : int
        Draws in that bin.
    bins : object
        The :class:`tmd_bayes.inference.modebin.ModeBin` itself (edges, counts) for the Fig. 10 picture.
    """

    mean: np.ndarray
    hdi_low: np.ndarray
    hdi_high: np.ndarray
    max_lp: np.ndarray
    mode_bin: np.ndarray
    mode_count: int
    bins: object = field(repr=False, default=None)
    hdi_prob: float = HDI_PROB

    def designs(self) -> dict[str, np.ndarray]:
        """The three point designs by name: mode bin, posterior mean, highest-posterior draw."""
        return {"mode bin": self.mode_bin, "posterior mean": self.mean, "max-lp draw": self.max_lp}


def point_estimates(idata, *, bins=None) -> PointEstimates:
    """Mode-bin pick beside the posterior mean, HDI and max-lp draw (``tmd_bayes.inference.modebin.point_summaries``).

    Parameters
    ----------
    idata : InferenceData
    bins : int or sequence, optional
        Bins per parameter of the mode-bin histogram (``point_summaries``' default when None).
    """
    from tmd_bayes.inference.modebin import point_summaries

    kw = {} if bins is None else {"bins": bins}
    ps = point_summaries(idata, hdi_prob=HDI_PROB, **kw)
    best = ps.max_lp if np.all(np.isfinite(ps.max_lp)) else ps.mean
    return PointEstimates(np.asarray(ps.mean, float), np.asarray(ps.hdi[:, 0], float),
                          np.asarray(ps.hdi[:, 1], float), np.asarray(best, float),
                          np.asarray(ps.mode.center, float), int(ps.mode.count), ps.mode)


@dataclass(frozen=True)
class ResponseRow:
    """Top-floor response of one design under the model's record (m; J dimensionless)."""

    name: str
    theta: tuple | None
    peak: float
    rms: float
    misfit: float
    peak_reduction: float  # fraction vs no TMD (0.3 = 30 % lower); nan for no TMD itself
    rms_reduction: float
    misfit_reduction: float
    stable: bool = True
    time: np.ndarray | None = field(default=None, repr=False)
    top_disp: np.ndarray | None = field(default=None, repr=False)
    #: what engineers design for, beside the top displacement (nan / None where unstable or no damper)
    drift_peak: float = np.nan          # m, or a drift ratio where the model gives story heights
    drift_at: str = ""                  # "story j" of the peak
    acc_peak: float = np.nan            # m/s^2, absolute floor acceleration
    acc_at: str = ""                    # "floor j"
    stroke_peak: float = np.nan         # m, damper minus its floor (nan for no TMD)
    base_shear_peak: float = np.nan     # N
    drift_env: np.ndarray | None = field(default=None, repr=False)   # (n,) peak drift per story
    acc_env: np.ndarray | None = field(default=None, repr=False)     # (n,) peak acceleration per floor
    drift_is_ratio: bool = False


def response_table(model: ModelConfig, designs: dict, *, record=None) -> list[ResponseRow]:
    """Peak, RMS and misfit J of the top floor for each design, with reductions against no TMD.

    Parameters
    ----------
    model : ModelConfig
        Building, record, method, substeps, σ.
    designs : dict name -> θ (3,) in paper units, a model case name, or None (no TMD)
        "no TMD" is added first if no design is None.
    record : GroundMotion, optional
        Instead of ``model.record()``.

    Returns
    -------
    list of ResponseRow, no TMD first. An RK4-unstable design gets NaNs and ``stable=False``.
    """
    from tmd_bayes.physics.simulate import simulate

    record = record if record is not None else model.record()
    items = list(designs.items())
    if not any(v is None for _, v in items):
        items.insert(0, ("no TMD", None))
    items.sort(key=lambda kv: kv[1] is not None)  # no TMD first, order of the rest kept
    base = None
    rows = []
    for name, d in items:
        if d is None:
            tmd, theta = None, None
        else:
            theta = model.cases[d].theta if isinstance(d, str) else tuple(float(v) for v in d)
            tmd = model.tmd(theta)
        r = simulate(model.building, tmd, record, method=model.method, substeps=model.substeps)
        if not r.stable:
            rows.append(ResponseRow(name, theta, np.nan, np.nan, np.nan, np.nan, np.nan, np.nan, False))
            continue
        pk, rms, J = r.peak(), r.rms(), r.misfit(model.sigma)
        if base is None and d is None:
            base = (pk, rms, J)
        red = [np.nan] * 3 if d is None or base is None else [1 - v / b for v, b in zip((pk, rms, J), base)]
        rows.append(ResponseRow(name, theta, pk, rms, J, *red, True, r.time, r.top_disp,
                                **design_quantities(r, getattr(model, "story_heights", None))))
    return rows


def design_quantities(response, story_heights=None) -> dict:
    """Peak drift (ratio where story heights are given), peak absolute floor acceleration, the damper's peak
    stroke and the peak base shear of one response, with the envelopes over the height (ResponseRow fields)."""
    dr = response.summary("drift", story_heights)
    ac = response.summary("acceleration")
    stroke = response.summary("stroke").peak if response.tmd is not None else np.nan
    return dict(drift_peak=dr.peak, drift_at=dr.peak_at, acc_peak=ac.peak, acc_at=ac.peak_at, stroke_peak=stroke,
                base_shear_peak=response.summary("base_shear").peak, drift_env=dr.peak_rows, acc_env=ac.peak_rows,
                drift_is_ratio=story_heights is not None)


def envelopes(rows) -> dict[str, dict]:
    """``{design: {"drift": (n,), "acceleration": (n,)}}`` of the stable rows (for the envelope figure)."""
    return {r.name: {"drift": r.drift_env, "acceleration": r.acc_env} for r in rows
            if r.stable and r.drift_env is not None}


def prior_curves(model: ModelConfig, limits: dict, *, n=400) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Marginal prior densities of m_d, k_d, c_d over given plotting ranges.

    Parameters
    ----------
    model : ModelConfig
        Its ``[priors]`` section (``tmd_bayes.inference.priors.JointPrior.from_config``; the paper's Table I priors
        when the section is absent).
    limits : dict name -> (lo, hi)
    n : int
        Points per curve.

    Returns
    -------
    dict name -> (x (n,), pdf (n,))
    """
    from tmd_bayes.inference.priors import JointPrior

    joint = JointPrior.from_config(model.priors)
    out = {}
    for name in PARAM_NAMES:
        prior = joint.priors[name]
        lo, hi = limits[name]
        x = np.linspace(lo, hi, n)
        with np.errstate(divide="ignore", invalid="ignore"):
            out[name] = (x, np.exp(np.asarray(prior.logpdf(x), dtype=float)))
    return out


def model_from_run(idata) -> ModelConfig:
    """The model a run was made with, from its attrs (``model_toml``; ``model_path`` for relative paths).

    The file at ``model_path`` is used when its text equals the stored ``model_toml``; otherwise the stored
    text is read as if it were at ``model_path`` (:func:`tmd_bayes.config.model_from_text`: a relative record
    path is resolved beside it).
    """
    attrs = run_attrs(idata)
    text, path = attrs.get("model_toml"), attrs.get("model_path")
    if path and Path(path).is_file() and (text is None or Path(path).read_text(encoding="utf-8") == text):
        return load_model(path)
    if text is None:  # never silently the paper's model: the response section would be someone else's
        from tmd_bayes.errors import UsageError

        raise UsageError("the run file holds no model text (attribute model_toml); give the model file with "
                         "--model MODEL.toml")
    model = model_from_text(str(text), path or "model.toml")
    if not model.is_suite:
        model.record()  # fail here, naming the record, if it cannot be found
    return model


_SETTING_KEYS = ("sampler", "seed", "chains", "iterations", "burn", "thin", "tune", "draws", "step", "adapt",
                 "prior_only_acceptance", "keep_accepted_only", "tmd_bayes_version", "record_name",
                 "record_sha256", "model_path", "created")


def run_settings(idata) -> list[tuple[str, str]]:
    """(key, value) rows of the run's settings and provenance (attrs); the model text is left out."""
    attrs = run_attrs(idata)
    rows = []
    keys = [k for k in _SETTING_KEYS if k in attrs] + sorted(
        k for k in attrs if k not in _SETTING_KEYS and k != "model_toml")
    for k in keys:
        v = attrs[k]
        if isinstance(v, np.ndarray):
            v = v.tolist()
        if isinstance(v, (list, tuple)):
            v = "[" + ", ".join(f"{e:.6g}" if isinstance(e, float) else str(e) for e in v) + "]"
        elif isinstance(v, (float, np.floating)):
            v = f"{float(v):.10g}"
        if k in ("model_path", "model_path_abs"):
            v = shown_path(v)
        elif k == "resume_with" and isinstance(v, str):
            head, _, tail = v.rpartition(" ")
            v = f"{head} {shown_path(tail)}"
        rows.append((k, str(v)))
    return rows
