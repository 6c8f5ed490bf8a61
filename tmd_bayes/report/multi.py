"""``tmd-bayes report`` of a run with several dampers or with placed dampers (MH or PyMC).

The page: the convergence gate's verdict first (:func:`tmd_bayes.inference.multi.run_gate`), the run's settings,
the ArviZ summary (``summary.csv``), the traces, the marginal posteriors of the continuous parameters with the
placement posterior -- a bar chart over the candidate floors per placed damper -- beside them (``floors.csv``),
and the posterior-mean design's top-floor response against no damper (``designs.csv``).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

__all__ = ["is_multi_run", "multi_model_from_run", "write_multi_report", "change_words", "MultiReport"]


def is_multi_run(idata) -> bool:
    """True for a run of a model with several or placed dampers (attrs ``dampers`` or ``candidates``)."""
    from tmd_bayes.report.compute import run_attrs

    a = run_attrs(idata)
    return bool(a.get("dampers")) or bool(a.get("candidates"))


def multi_model_from_run(idata):
    """The K-damper model a run was made with: the file at ``model_path`` when its text is the stored
    ``model_toml``, else the stored text read as if it were at ``model_path``."""
    from tmd_bayes.config import load_model, load_model_text
    from tmd_bayes.errors import UsageError
    from tmd_bayes.report.compute import run_attrs

    a = run_attrs(idata)
    text, path = a.get("model_toml"), a.get("model_path") or "model.toml"
    if Path(path).is_file() and (text is None or Path(path).read_text(encoding="utf-8") == text):
        return load_model(path, dampers_ok=True)
    if not text:
        raise UsageError("the run file holds no model text (attribute model_toml); give the model file with "
                         "--model MODEL.toml")
    return load_model_text(str(text), path, dampers_ok=True)


def change_words(new: float, base: float) -> str:
    """``"12.3 % less"`` or ``"4.0 % more"``: the relative change of ``new`` against ``base``, sign in words."""
    r = 100.0 * (1.0 - new / base)
    return f"{abs(r):.1f} % {'less' if r >= 0 else 'more'}"


class MultiReport:
    """What :func:`write_multi_report` computed: ``gate``, ``summary`` (DataFrame), ``floor_tables``
    ({damper: {floor: probability}}), ``design`` ((K, 3) θ, floors), ``files`` written, ``warnings`` (the gate's
    problems)."""

    def __init__(self, gate, summary, floor_tables, design, files):
        self.gate, self.summary, self.floor_tables, self.design, self.files = gate, summary, floor_tables, design, files
        self.warnings = [] if gate.converged else gate.problems()


def _marginals_and_floors(idata, cont, tables):
    """One row of panels: each continuous parameter's marginal posterior (histogram, chains pooled), then the
    placement posterior of each placed damper (bars over its candidate floors)."""
    import matplotlib.pyplot as plt

    n = len(cont) + len(tables)
    ncol = min(n, 4)
    nrow = -(-n // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.2 * ncol, 2.6 * nrow), constrained_layout=True, squeeze=False)
    axes = axes.ravel()
    for ax, name in zip(axes, cont):
        x = np.asarray(idata.posterior[name].values, float).ravel()
        ax.hist(x[np.isfinite(x)], bins=40, color="tab:gray", density=True)
        ax.set_title(name)
        ax.set_yticks([])
    for ax, (name, tab) in zip(axes[len(cont):], tables.items()):
        fl = np.array(list(tab), dtype=int)
        ax.bar(fl, list(tab.values()), color="tab:blue", width=0.8)
        ax.set_xticks(fl)
        ax.set_ylim(0, 1)
        ax.set_xlabel("floor")
        ax.set_ylabel("posterior probability")
        ax.set_title(f"floor of damper {name}")
    for ax in axes[n:]:
        ax.set_visible(False)
    return fig


class _Medians:
    """The median peak and RMS over a suite's records, with the methods of a Response that the report reads."""

    def __init__(self, peak, rms):
        self._peak, self._rms = float(peak), float(rms)
        self.stable = bool(np.isfinite(self._peak))

    def peak(self):
        return self._peak

    def rms(self):
        return self._rms


def _suite_medians(model, th, floors=None):
    """(the suite, no damper's medians, the design's medians) over the records of a K-damper suite model, the
    dampers on ``floors`` (default theirs; a placed one on its most probable floor)
    (:func:`tmd_bayes.design.robust.evaluate_designs`, RK4)."""
    import dataclasses

    from tmd_bayes.design.robust import evaluate_designs
    from tmd_bayes.inference.multi import MultiSuiteLikelihood

    like = MultiSuiteLikelihood.from_model(model)
    if floors is not None:
        like = dataclasses.replace(like, floors=tuple(int(f) for f in floors))
    ev = evaluate_designs(like, {"posterior mean": th})
    like.close()
    base, row = ev.summary()
    return (model.suite(), _Medians(base["peak_median_m"], base["rms_median_m"]),
            _Medians(row["peak_median_m"], row["rms_median_m"]))


def write_multi_report(idata, out_dir, *, run_name: str = "run", model=None, dpi: int = 90):
    """Write ``index.html``, ``summary.csv``, ``designs.csv`` (and ``floors.csv`` for placed dampers) and the
    PNG figures of a K-damper or placement run into ``out_dir`` (written in a temporary place and moved there
    at the end). Returns (index path, :class:`MultiReport`)."""
    import warnings

    import arviz as az
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tmd_bayes.fileio import atomic_dir
    from tmd_bayes.inference.multi import mean_design, parameter_units, run_gate, run_names
    from tmd_bayes.physics.simulate import simulate
    from tmd_bayes.report.compute import run_attrs
    from tmd_bayes.report.html import Page, save_figure, shown_path
    from tmd_bayes.report.placement import floor_tables
    from tmd_bayes.report.sections import write_summary_csv

    model = model if model is not None else multi_model_from_run(idata)
    ds = model.dampers
    a = run_attrs(idata)
    cont, floors = run_names(ds)
    floors = [f for f in floors if f in idata.posterior]
    derived = [f"m_d_{d.name}" for d in ds.dampers if f"m_d_{d.name}" in idata.posterior]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        summ = az.summary(idata, var_names=list(cont) + derived + floors, kind="all", hdi_prob=0.94,
                          round_to="none")
    gate = run_gate(idata, model, summary=summ)
    placed = {d.name: d.candidates for d in ds.dampers if d.candidates is not None and f"floor_{d.name}" in
              idata.posterior}
    tables = floor_tables(idata, placed)
    th, fl = mean_design(idata, ds)
    sampler = str(a.get("sampler", "mh"))
    out_dir = Path(out_dir)
    page = Page(f"tmd-bayes run report: {run_name}")
    files = []
    with atomic_dir(out_dir) as tmp:
        if gate.earned:
            page.banner("Converged: every R-hat <= 1.01 and every bulk ESS >= 400 (the floors included), and no "
                        "parameter piles up at a prior bound; the numbers below may be read as results.", "ok")
        else:
            cmd = f"tmd-bayes sample {shown_path(a.get('model_path', '')) or 'MODEL.toml'}" + \
                ("" if sampler.startswith("mh") else f" --sampler {sampler}")
            adv = gate.advice(cmd)
            page.banner(gate.headline("the numbers below") + (" " + adv if adv else ""))
        units = parameter_units(cont)
        page.para(f"Sampler {sampler}, {idata.posterior.sizes['chain']} chain(s) x "
                  f"{idata.posterior.sizes['draw']:,} stored draws, seed {a.get('seed', '?')}, "
                  + (f"record suite {model.suite().name} ({len(model.suite())} records, aggregate "
                     f"'{model.aggregate}')" if model.is_suite else f"record {model.record().name}")
                  + f", σ_data {model.sigma:g} m. {ds.k} damper(s): "
                  + ", ".join(f"{d.name} on " + (f"one of floors {', '.join(map(str, d.candidates))}"
                                                 if d.candidates else f"floor {d.floor}") for d in ds.dampers)
                  + (f"; mass budget {ds.mass_budget:g} of the building's mass, shared by Dirichlet("
                     f"{ds.share_concentration:g}) shares" if ds.mass_budget is not None else "") + ". Parameters: "
                  + "; ".join(f"{n} in {units[n]}" for n in cont) + ".")
        page.heading("Convergence", 2)
        cols = ["mean", "sd", "hdi_3%", "hdi_97%", "mcse_mean", "mcse_sd", "ess_bulk", "ess_tail", "r_hat"]
        page.table(["parameter"] + cols, [[n] + [float(r[c]) for c in cols] for n, r in summ.iterrows()],
                   caption="ArviZ summary (94 % HDI); full precision in summary.csv")
        write_summary_csv(summ, tmp / "summary.csv")
        files.append("summary.csv")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            axes = az.plot_trace(idata, var_names=list(cont) + floors, compact=False)
        fig = np.ravel(axes)[0].figure
        files.append(save_figure(fig, tmp, "trace.png", dpi=dpi))
        page.figure("trace.png", "Traces and per-chain densities of every parameter (the floors included).")

        page.heading("Posterior" + (" and placement" if tables else ""), 2)
        fig = _marginals_and_floors(idata, cont, tables)
        files.append(save_figure(fig, tmp, "posterior.png", dpi=dpi))
        page.figure("posterior.png", "Marginal posteriors of the continuous parameters"
                    + (", and beside them the placement posterior: the probability of each candidate floor"
                       if tables else "") + ".")
        if tables:
            with open(tmp / "floors.csv", "w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow(["damper", "floor", "probability"])
                for name, tab in tables.items():
                    for f, p in tab.items():
                        w.writerow([name, f, repr(float(p))])
            files.append("floors.csv")
            for name, tab in tables.items():
                best = max(tab, key=tab.get)
                txt = (f"Damper {name}: the most probable floor is {best} ({100 * tab[best]:.1f} % of the draws); "
                       + ", ".join(f"floor {f} {100 * p:.1f} %" for f, p in tab.items()) + ".")
                page.para(txt if gate.earned else "Not a finding (the chains fail the gate): " + txt)

        page.heading("Posterior-mean design", 2)
        if model.is_suite:
            record, base, r = _suite_medians(model, th, fl)
        else:
            record = model.record()
            base = simulate(model.building, None, record, substeps=model.substeps)
            r = simulate(model.building, ds.tmds(model.building, th, fl), record, substeps=model.substeps)
        rows = [[d.name, str(f), float(t[0]), float(t[1]), float(t[2])] for d, f, t in zip(ds.dampers, fl, th)]
        page.table(["damper", "floor", "m_d", "k_d [MN/m]", "c_d [MN·s/m]"], rows,
                   caption="each damper's posterior-mean m_d, k_d, c_d"
                   + ("; a placed damper on its most probable floor" if tables else ""))
        with open(tmp / "designs.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["damper", "floor", "m_d", "k_d_MN_per_m", "c_d_MNs_per_m", "peak_m", "rms_m"])
            for d, f, t in zip(ds.dampers, fl, th):
                w.writerow([d.name, f, *(repr(float(x)) for x in t),
                            repr(float(r.peak())) if r.stable else "", repr(float(r.rms())) if r.stable else ""])
            w.writerow(["none", "", "", "", "", repr(float(base.peak())), repr(float(base.rms()))])
        files.append("designs.csv")
        if model.is_suite:
            txt = (f"Top floor over the {len(model.suite())} records of {record.name} (medians over the records; "
                   f"designs.csv holds them): peak {r.peak():.4f} m ({change_words(r.peak(), base.peak())} than no "
                   f"damper's {base.peak():.4f} m), RMS {r.rms():.4f} m ({change_words(r.rms(), base.rms())} than "
                   f"{base.rms():.4f} m).")
        elif r.stable:
            txt = (f"Top floor under {record.name}: peak {r.peak():.4f} m ({change_words(r.peak(), base.peak())} "
                   f"than no damper's {base.peak():.4f} m), RMS {r.rms():.4f} m ({change_words(r.rms(), base.rms())} "
                   f"than {base.rms():.4f} m).")
        else:
            txt = "RK4 is unstable for the posterior-mean design."
        page.para(txt if gate.earned else "Not a finding (the chains fail the gate): " + txt)
        page.pre(str(a.get("model_toml", "")), summary="model file of the run")
        (tmp / "index.html").write_text(page.render(), encoding="utf-8")
        plt.close("all")
    files.append("index.html")
    return out_dir / "index.html", MultiReport(gate, summ, tables, (th, fl), files)
