"""``tmd-bayes reproduce``: the paper's whole pipeline, one report beside the paper's published results.

Stages (each prints one line with its wall time):

1. the two-mass system of Eq. 1 / Fig. 6 with odeint and with RK4 (:mod:`tmd_bayes.physics.twomass`);
2. the building with no TMD, the literature TMD and the paper's optimum (:mod:`tmd_bayes.physics.simulate`), and the
   same with the record fed in g as if it were m/s² (the likely reason the paper's Figs. 7-8 are ten times
   smaller);
3. the ground-truth posterior on a grid (:func:`tmd_bayes.inference.grid.grid_posterior`), drawn over the samplers';
4. random-walk Metropolis-Hastings with Table I at the paper's scale (:func:`tmd_bayes.inference.mh.sample_mh`);
5. the same with the proposal adapted during burn-in (``tmd-bayes sample --adapt``);
6. the same with the appendix listing's options (prior-only acceptance, accepted states only);
7. a PyMC run (:func:`tmd_bayes.inference.pymc_run.sample_pymc`) when that module is installed.

The page reuses :func:`tmd_bayes.report.sections.run_sections` for every run. Everything is written into a
temporary folder that replaces the output folder only when the whole pipeline succeeded.
"""

from __future__ import annotations

import dataclasses
import importlib
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tmd_bayes.config import PARAM_NAMES, ModelConfig
from tmd_bayes.physics.records import G
from tmd_bayes.report import compute
from tmd_bayes.fileio import atomic_dir
from tmd_bayes.report.html import Page, fmt, save_figure
from tmd_bayes.report.sections import analyse_run, one_line, run_sections

__all__ = ["PAPER_PICK", "PAPER_FIG_PEAK", "ReproduceSettings", "reproduce"]

#: the paper's MCMC optimum (section IV.2): m_d fraction, k_d MN/m, c_d MN·s/m
PAPER_PICK = (0.0453, 2.7758, 0.2124)
#: top-floor displacement without a damper near t = 10 s read off the paper's Figs. 7-8, m
PAPER_FIG_PEAK = 0.008


@dataclass(frozen=True)
class ReproduceSettings:
    """Scale of the pipeline.

    Attributes
    ----------
    iterations : int
        MH iterations per chain, burn-in included (paper: 1e5).
    chains : int
        MH chains (>= 2 so that R-hat exists).
    burn : float
        Burn-in fraction (paper: 0.1).
    seed : int
        Seed of every run (MH chains get SeedSequence(seed).spawn(chains)).
    pymc_sampler, pymc_draws, pymc_tune, pymc_chains
        The PyMC run (draws / tune None: the model's ``[pymc]`` table, else 1000 each).
    grid_n : int
        Cells per axis of the ground-truth grid posterior (0: skip it).
    two_mass_t_end, two_mass_dt : float
        Time grid of the Fig. 6 system, s.
    quick : bool
        Marks the page as the --quick scale.
    processes : int or None
        MH worker processes (None: one per chain up to the CPU count).
    """

    iterations: int
    chains: int
    burn: float
    seed: int
    pymc_sampler: str = "nuts"
    pymc_draws: int | None = None
    pymc_tune: int | None = None
    pymc_chains: int = 2
    grid_n: int = 32
    two_mass_t_end: float = 60.0
    two_mass_dt: float = 0.01
    quick: bool = False
    processes: int | None = None

    @classmethod
    def paper(cls, model: ModelConfig, seed: int | None = None) -> "ReproduceSettings":
        """The paper's scale: the model's [sampler] (Table I: 1e5 iterations, 10 % burn-in), >= 2 chains."""
        s = model.sampler
        return cls(s.iterations, max(2, s.chains), s.burn, s.seed if seed is None else seed)

    @classmethod
    def quick_scale(cls, model: ModelConfig, seed: int | None = None) -> "ReproduceSettings":
        """A scale that finishes in well under a minute (CI, first-time users)."""
        s = model.sampler
        return cls(3000, 2, s.burn, s.seed if seed is None else seed, pymc_sampler="demetropolisz",
                   pymc_draws=300, pymc_tune=300, pymc_chains=2, grid_n=16, two_mass_t_end=30.0, quick=True)


class _Log:
    """One line per stage, with its wall time, to ``stream``."""

    def __init__(self, stream, n):
        self.stream, self.n, self.k, self.t0 = stream, n, 0, time.perf_counter()

    def start(self, what):
        self.k += 1
        self.t = time.perf_counter()
        print(f"[{self.k}/{self.n}] {what} ...", file=self.stream, flush=True)

    def done(self, msg=""):
        dt = time.perf_counter() - self.t
        print(f"[{self.k}/{self.n}] done in {dt:.1f} s" + (f": {msg}" if msg else ""), file=self.stream, flush=True)
        return dt


def _pct(x):
    return f"{100 * x:.1f} %"


# --------------------------------------------------------------------------------------------- stages
def _two_mass(page: Page, folder: Path, s: ReproduceSettings, dpi: int) -> dict:
    from tmd_bayes.physics.twomass import solve_odeint, solve_rk4

    t = np.arange(0.0, s.two_mass_t_end + 0.5 * s.two_mass_dt, s.two_mass_dt)
    y_ode, y_rk4 = solve_odeint(t), solve_rk4(t)
    diff = float(np.max(np.abs(y_ode - y_rk4)))
    diff_x = float(np.max(np.abs(y_ode[:, [0, 2]] - y_rk4[:, [0, 2]])))
    from tmd_bayes.report.figures import two_mass_figure

    page.heading("1. The two-mass system (Eq. 1, Fig. 6)", anchor="twomass")
    page.para("m1 = 10, m2 = 0.3, k1 = 8, k2 = 3, b1 = 0.2, b2 = 0.8 (the paper's Eq. 5), m1 pulled one unit "
              f"from rest, {t[-1]:g} s at a step of {s.two_mass_dt:g} s, solved with scipy's odeint (LSODA, "
              "tolerance 1e-12) and with the classic RK4.")
    page.figure(save_figure(two_mass_figure(t, {"odeint": y_ode, "RK4": y_rk4}), folder, "twomass.png", dpi=dpi),
                "Displacements of the 'building' m1 and the damper m2 (the paper's Fig. 6), both solvers.")
    page.table(["quantity", "value"], [
        ["max |odeint - RK4| over the whole state", diff],
        ["max |odeint - RK4| of the displacements", diff_x],
        ["peak |x1|", float(np.max(np.abs(y_ode[:, 0])))],
        ["|x1| envelope over the last 5 s", float(np.max(np.abs(y_ode[t >= t[-1] - 5, 0])))],
    ])
    page.para(f"Paper: the figure only, no numbers; it shows m1 largest just after t = 0 and both masses "
              f"decaying. Here: the same picture, and the two solvers agree to {diff:.1e} (RK4's global error "
              f"at this step), so the figure does not depend on the solver.")
    return {"max_diff": diff}


def _building(page: Page, folder: Path, model: ModelConfig, dpi: int) -> dict:
    from tmd_bayes.report.figures import time_history_figure

    record = model.record()
    designs = {"literature TMD": "reference"} if "reference" in model.cases else {}
    if "paper" in model.cases:
        designs["paper's optimum"] = "paper"
    else:
        designs["paper's optimum"] = PAPER_PICK
    rows = compute.response_table(model, designs, record=record)
    as_g = dataclasses.replace(record, acc=record.acc / G, name=record.name + " (g read as m/s^2)")
    rows_g = compute.response_table(model, designs, record=as_g)
    t = rows[0].time
    win = (t >= 9.0) & (t <= 11.0)
    near10 = float(np.max(np.abs(rows[0].top_disp[win])))
    near10_g = float(np.max(np.abs(rows_g[0].top_disp[win])))
    page.heading("2. The building: no TMD, literature TMD, the paper's optimum (Figs. 7-8)", anchor="building")
    page.para(f"{model.building.n_floors} floors of {model.building.masses[0] / 1e3:g} t, story stiffness "
              f"{model.building.stiffnesses[0] / 1e6:g} MN/m and damping {model.building.dampings[0] / 1e6:g} "
              f"MN·s/m, the damper on floor {model.tmd_floor or model.building.n_floors}, under {record.name} "
              f"({record.n} samples at {record.dt:g} s, PGA {record.pga:.3f} m/s^2), {model.method} with "
              f"{model.substeps} step(s) per sample.")
    series = {r.name: r.top_disp for r in rows if r.stable}
    page.figure(save_figure(time_history_figure(t, series, title=f"top floor under {record.name} (SI)"), folder,
                            "building.png", dpi=dpi),
                "Top-floor displacement in m with the record in m/s^2 (Figs. 7-8 of the paper).")
    hdr = ["design", "m_d [-]", "k_d [MN/m]", "c_d [MN·s/m]", "peak [m]", "RMS [m]", "misfit J", "peak red.",
           "RMS red.", "J red."]

    def table_rows(rs):
        return [[r.name, *(r.theta or ("-", "-", "-")), r.peak, r.rms, r.misfit,
                 "-" if r.theta is None else _pct(r.peak_reduction),
                 "-" if r.theta is None else _pct(r.rms_reduction),
                 "-" if r.theta is None else _pct(r.misfit_reduction)] for r in rs]

    page.table(hdr, table_rows(rows), caption="Record in m/s^2 (this model)")
    page.table(hdr, table_rows(rows_g), caption="Record values in g fed as if they were m/s^2 (divided by "
                                                f"{G})")
    base, ref = rows[0], next((r for r in rows if r.name == "literature TMD"), None)
    ratio = PAPER_FIG_PEAK / near10
    page.para(
        f"Paper: Figs. 7-8 show top-floor displacements of order 0.01 m, about {PAPER_FIG_PEAK} m near t = 10 s "
        f"without a damper. Here: a peak of {base.peak:.3f} m without a damper"
        + (f" and {ref.peak:.3f} m with the literature TMD" if ref else "")
        + f"; near t = 10 s (9-11 s) the undamped top floor reaches {near10:.3f} m, {1 / ratio:.1f} times the "
        f"paper's value. The record is tabulated in g; the system is linear, so feeding the g values as if they "
        f"were m/s^2 divides every displacement by exactly {G}: that gives a peak of {rows_g[0].peak:.4f} m "
        f"and {near10_g:.4f} m near t = 10 s, the paper's order of magnitude. We cannot see the paper's record "
        f"handling, so this is the likely explanation, not a proven one. The reductions in percent are the same "
        f"either way (a linear system), but the misfit J shrinks by {G ** 2:.1f}: with sigma = {model.sigma:g} m "
        f"the likelihood is about a hundred times weaker in the paper's units and would hardly move the priors.")
    return {"rows": rows, "rows_g": rows_g, "near10": near10, "near10_g": near10_g, "record": record}


def _grid(page: Page, model, s: ReproduceSettings) -> dict | None:
    """The grid posterior (``tmd_bayes.inference.grid``) as ground truth for the samplers, or None if unavailable."""
    page.heading("3. Ground truth: the posterior on a grid", anchor="grid")
    try:
        from tmd_bayes.inference.grid import grid_posterior
    except ModuleNotFoundError as e:
        if e.name != "tmd_bayes.inference.grid":
            raise
        page.note("Grid posterior: not available in this build.")
        return None
    if s.grid_n < 2:
        page.note("Grid posterior: skipped (grid_n < 2).")
        return None
    from tmd_bayes.inference.likelihood import Likelihood

    g = grid_posterior(model, n=s.grid_n)
    marg = {n: (np.asarray(g.centers[i]), np.asarray(g.marginal(i))) for i, n in enumerate(PARAM_NAMES)}
    rec = model.record()
    rec_g = dataclasses.replace(rec, acc=rec.acc / G, name=rec.name + " (g read as m/s^2)")
    lk_g = Likelihood(model.building, rec_g, model.sigma, model.tmd_floor, model.substeps)
    gg = grid_posterior(model, n=s.grid_n, likelihood=lk_g)
    pri = _prior_stats(model)
    page.para(f"Prior x likelihood evaluated on {s.grid_n}^3 = {s.grid_n ** 3:,} cells over a box fitted so that "
              f"each outer cell layer holds less than 1e-6 of the mass (largest edge mass here "
              f"{float(np.max(g.edge_mass)):.1e}); no sampling, so no Monte Carlo error - only the cell size. "
              f"Its marginals are drawn dashed over the sampler marginals below.")
    page.table(["", "m_d [-]", "k_d [MN/m]", "c_d [MN·s/m]"],
               [["prior mean", *(pri[n][0] for n in PARAM_NAMES)], ["prior sd", *(pri[n][1] for n in PARAM_NAMES)],
                ["grid mean", *g.means], ["grid sd", *g.sds], ["grid mode (cell centre)", *g.mode],
                ["cell size", *g.spacing],
                ["grid mean, record in g read as m/s^2", *gg.means], ["grid sd, record in g read as m/s^2", *gg.sds]],
               caption="Grid posterior (record in m/s^2, this model) and the same with the paper's likely units")
    moved = [abs(g.means[i] - pri[n][0]) / pri[n][1] for i, n in enumerate(PARAM_NAMES)]
    moved_g = [abs(gg.means[i] - pri[n][0]) / pri[n][1] for i, n in enumerate(PARAM_NAMES)]
    page.note("How far the record moves the prior, in prior sd: " + ", ".join(
        f"{n} {a:.2f}" for n, a in zip(PARAM_NAMES, moved)) + " with the record in m/s^2; " + ", ".join(
        f"{n} {a:.2f}" for n, a in zip(PARAM_NAMES, moved_g)) + " with the g values read as m/s^2 (misfit "
        f"{G ** 2:.0f} times weaker). In the paper's likely units the likelihood would hardly move the "
        "priors, so even a correct sampler would have returned nearly the prior.")
    return {"grid": g, "marginals": marg, "means": np.asarray(g.means), "sds": np.asarray(g.sds),
            "means_g": np.asarray(gg.means), "moved": moved, "moved_g": moved_g}


def _vs_grid(page: Page, rep, grid):
    """Sampler means against the grid means, in units of the sampler's MCSE."""
    if grid is None:
        return
    rows, far = [], []
    for i, n in enumerate(PARAM_NAMES):
        m, se = float(rep.summary.loc[n, "mean"]), float(rep.summary.loc[n, "mcse_mean"])
        z = (m - grid["means"][i]) / se if se > 0 else np.nan
        rows.append([n, grid["means"][i], m, se, z])
        if not (np.isfinite(z) and abs(z) <= 4):
            far.append(n)
    page.table(["parameter", "grid mean", "sampler mean", "MCSE", "(sampler - grid) / MCSE"], rows,
               caption="Sampler against the grid posterior")
    if far:
        page.note("The sampler's mean is more than 4 MCSE from the grid mean for " + ", ".join(far) + ": the run "
                  "has not explored the posterior well enough (or its MCSE is too optimistic); see the warnings.")
    elif rep.warnings:
        page.note("Every sampler mean is within 4 MCSE of the grid mean, but only because this run's MCSE is "
                  "large and itself unreliable (see the convergence warnings): this agreement proves little.")
    else:
        page.note("Every sampler mean is within 4 Monte Carlo standard errors of the grid mean and the run has no "
                  "convergence warnings: the sampler finds the same posterior as brute force.")


def _sample_mh(model, s: ReproduceSettings, progress: bool, **options):
    from tmd_bayes.inference.mh import sample_mh

    kw = dict(chains=s.chains, iterations=s.iterations, burn=s.burn, seed=s.seed, progress=progress, **options)
    if s.processes is not None:
        kw["processes"] = s.processes
    return sample_mh(model, **kw)


def _pick_vs_paper(page: Page, rep, label: str):
    p = rep.points
    rows = [["paper (section IV.2)", *PAPER_PICK]]
    rows.append([f"{label}: mode bin", *p.mode_bin])
    rows.append([f"{label}: posterior mean", *p.mean])
    rows.append([f"{label}: 94 % HDI", *(f"{lo:.4g} .. {hi:.4g}" for lo, hi in zip(p.hdi_low, p.hdi_high))])
    page.table(["", "m_d [-]", "k_d [MN/m]", "c_d [MN·s/m]"], rows, caption="This run beside the paper's pick")
    inside = [lo <= v <= hi for v, lo, hi in zip(PAPER_PICK, p.hdi_low, p.hdi_high)]
    return inside


def _prior_stats(model) -> dict[str, tuple[float, float, float]]:
    """(mean, sd, mode) of each marginal prior, paper units."""
    from tmd_bayes.inference.priors import JointPrior

    joint = JointPrior.from_config(model.priors)
    out = {}
    for name in PARAM_NAMES:
        pr = joint.priors[name]
        sp = pr.to_scipy()
        x = np.linspace(*sp.ppf([1e-6, 1 - 1e-6]), 20001)
        mode = float(x[int(np.argmax(pr.logpdf(x)))])
        out[name] = (float(sp.mean()), float(sp.std()), mode)
    return out


def _crossing(sd, step) -> float:
    """Random-walk iterations to move one ``sd`` with Gaussian steps of ``step``: (sd / step)^2."""
    return (sd / step) ** 2


def _explain_mh(page: Page, rep, model, listing: bool, grid=None, iterations=None, idata=None):
    summ = rep.summary
    pri = _prior_stats(model)
    step = dict(zip(PARAM_NAMES, model.sampler.step))
    init = dict(zip(PARAM_NAMES, model.sampler.initial))
    iterations = iterations or int(rep.attrs.get("iterations", model.sampler.iterations))
    inside = _pick_vs_paper(page, rep, "this run")
    words = []
    if listing:
        cross = {n: _crossing(pri[n][1], step[n]) for n in PARAM_NAMES}
        slow = [n for n in PARAM_NAMES if cross[n] > iterations / 20]
        fast = [n for n in PARAM_NAMES if n not in slow]
        words.append(
            "With prior-only acceptance the listing's p_factor = exp(-J_new + J_old) multiplies both the new and "
            "the old prior and cancels in their ratio, so the chain accepts on the prior alone: the record never "
            "enters and the chain samples the prior. Keeping only accepted states (the listing's push_back inside "
            "the if) adds no information; it only drops the repeats of rejected steps (so the stored acceptance "
            "rate is 1 by construction).")
        words.append(
            "It samples the prior only as far as its random walk gets. Steps of " +
            ", ".join(f"{step[n]:g}" for n in PARAM_NAMES) + " need about (sd / step)^2 iterations to cross one "
            "prior sd: " + ", ".join(f"{n} {cross[n]:,.0f}" for n in PARAM_NAMES) + f", against {iterations:,} "
            "iterations per chain. "
            + (("So " + " and ".join(fast) + " reach the prior (their marginals follow the orange curves: "
                + "; ".join(f"{n} mean {float(summ.loc[n, 'mean']):.4g} vs prior {pri[n][0]:.4g}, sd "
                            f"{float(summ.loc[n, 'sd']):.3g} vs {pri[n][1]:.3g}" for n in fast) + ")") if fast else "")
            + ((", while " if fast else "") + " and ".join(slow) + " only wander" + ("s" if len(slow) == 1 else "")
               + " about step x sqrt(iterations) from the initial guess ("
               + ", ".join(f"{n}: {step[n] * np.sqrt(iterations):.3g} from {init[n]:g}" for n in slow)
               + "), a random walk whose end point (and most-visited bin) is set by chance, not by the prior's "
                 "shape" if slow else "")
            + ".")
        kd = np.asarray(idata.posterior["k_d"].values, dtype=float) if idata is not None else None
        span = ("; this run's chains ranged over k_d " + ", ".join(f"{row.min():.2f}..{row.max():.2f}" for row in kd)
                + " MN/m") if kd is not None else ""
        words.append(
            f"This is why the paper's answer ({', '.join(str(v) for v in PAPER_PICK)}) sits where it does: its m_d "
            f"and c_d are near the prior modes ({pri['m_d'][2]:.3g} and {pri['c_d'][2]:.3g}; "
            f"{abs(PAPER_PICK[0] - pri['m_d'][2]) / pri['m_d'][1]:.2f} and "
            f"{abs(PAPER_PICK[2] - pri['c_d'][2]) / pri['c_d'][1]:.2f} prior sd away), and its k_d = "
            f"{PAPER_PICK[1]} lies within one random-walk length (step x sqrt(iterations) = "
            f"{step['k_d'] * np.sqrt(iterations):.2f} MN/m) of the initial guess {init['k_d']:g} MN/m. Where such a "
            f"chain's k_d ends up is chance{span}; that matches the paper's remark that k is 'not well defined'. "
            f"The most-visited bin of such a chain is a noisy estimate of the prior's mode, not an optimum of the "
            f"damper.")
    else:
        sds = grid["sds"] if grid else np.array([float(summ.loc[n, "sd"]) for n in PARAM_NAMES])
        src = "grid posterior" if grid else "this run"
        cross = {n: _crossing(sd, step[n]) for n, sd in zip(PARAM_NAMES, sds)}
        slow = [n for n in PARAM_NAMES if cross[n] > iterations / 20]
        words.append(
            "Here the likelihood enters the acceptance ratio (the standard Metropolis-Hastings rule). The "
            f"posterior sd ({src}) relative to the prior sd is "
            + ", ".join(f"{n}: {sd / pri[n][1]:.2f}" for n, sd in zip(PARAM_NAMES, sds))
            + " (1 = the record taught nothing, small = the record pinned the parameter down)"
            + (", and the grid posterior's means (" + ", ".join(f"{n} {v:.4g}" for n, v in
                                                                 zip(PARAM_NAMES, grid["means"]))
               + ") are where the record moved the prior means (" + ", ".join(f"{pri[n][0]:.4g}" for n in
                                                                              PARAM_NAMES) + ")." if grid else "."))
        words.append(
            "Table I's steps need about (sd / step)^2 iterations to cross one posterior sd: "
            + ", ".join(f"{n} {cross[n]:,.0f}" for n in PARAM_NAMES) + f", against {iterations:,} iterations per "
            "chain" + (": " + " and ".join(slow) + " cannot mix in this run, which is what the R-hat and ESS "
                       "warnings say; a proposal scaled to the posterior (tmd-bayes sample --adapt) or a "
                       "gradient-based sampler fixes it (sections 5 and 7)." if slow else "; all three can mix."))
        words.append(
            "The paper's pick is "
            + ", ".join(f"{n} {'inside' if ok else 'outside'}" for n, ok in zip(PARAM_NAMES, inside))
            + " this run's 94 % HDI. Differences have three causes: (a) in this SI model the displacements are "
              "about ten times the paper's (section 2), so the misfit with sigma = 0.2 m is about a hundred times "
              "stronger and the likelihood moves the priors far more than in the paper's units (section 3 "
              "measures both); (b) the paper's "
              "listing accepted on the prior alone (section 6), so its chain never saw the record; (c) the "
              "mode-bin pick depends on the bin grid and, for a chain that has not mixed, on where the chain "
              "happened to wander - compare it with the posterior mean and the max-lp draw.")
    for w in words:
        page.note(w)


def _explain_adapt(page: Page, rep, rep_mh, grid):
    inside = _pick_vs_paper(page, rep, "adapted MH")
    rh = max(float(v) for v in rep.summary["r_hat"])
    ess = min(float(v) for v in rep.summary["ess_bulk"])
    rh0 = max(float(v) for v in rep_mh.summary["r_hat"])
    ess0 = min(float(v) for v in rep_mh.summary["ess_bulk"])
    page.note(f"Scaling the proposal to the posterior is what Table I's fixed steps lack: the largest R-hat goes "
              f"from {rh0:.3f} to {rh:.3f} and the smallest bulk ESS from {ess0:,.0f} to {ess:,.0f} at the same "
              f"number of iterations" + (" and" if rep.warnings else ", with no convergence warnings, and")
              + " the means are compared with the grid below. This is the posterior that the paper's model, "
              "priors and sigma imply when the record is in m/s^2. The paper's pick is "
              + ", ".join(f"{n} {'inside' if ok else 'outside'}" for n, ok in zip(PARAM_NAMES, inside))
              + " its 94 % HDI; the posterior is broad (k_d especially), so a single most-visited 20-bin cell "
                "is a rough summary - the table of designs below gives the response of each candidate.")


def _explain_pymc(page: Page, rep, mh_rep):
    _pick_vs_paper(page, rep, "PyMC")
    a, b = rep.summary, mh_rep.summary
    rows = []
    for n in PARAM_NAMES:
        d = float(a.loc[n, "mean"]) - float(b.loc[n, "mean"])
        se = float(np.hypot(a.loc[n, "mcse_mean"], b.loc[n, "mcse_mean"]))
        rows.append([n, float(b.loc[n, "mean"]), float(a.loc[n, "mean"]), d, se, d / se if se > 0 else np.nan])
    page.table(["parameter", "adapted MH mean", "PyMC mean", "difference", "combined MCSE",
                "difference / MCSE"], rows, caption="Posterior means of PyMC and the adapted MH (section 5)")
    far = [r[0] for r in rows if np.isfinite(r[5]) and abs(r[5]) > 4]
    if not far and (rep.warnings or mh_rep.warnings):
        page.note("The means agree within 4 combined MCSE, but at least one run has convergence warnings, so its "
                  "MCSE is unreliable and the agreement proves little.")
    elif far:
        page.note("The means differ by more than 4 combined Monte Carlo standard errors for " + ", ".join(far)
                  + ": at least one of the two runs has not converged (see the warnings); trust neither "
                    "mean until both runs are longer.")
    else:
        page.note("The two samplers agree on every posterior mean within 4 combined Monte Carlo standard "
                  "errors: they sample the same posterior; the paper's pick is compared above.")


def _pymc(page: Page, folder: Path, model, s: ReproduceSettings, progress: bool, dpi: int, mh_rep, grid):
    try:
        pymc_run = importlib.import_module("tmd_bayes.inference.pymc_run")
    except ModuleNotFoundError as e:
        if e.name not in ("tmd_bayes.inference.pymc_run", "pymc", "pytensor"):
            raise
        page.heading("7. PyMC run", anchor="pymc")
        page.note("PyMC run: not available (tmd_bayes.inference.pymc_run is not installed in this build).")
        return None
    idata = pymc_run.sample_pymc(model, sampler=s.pymc_sampler, chains=s.pymc_chains, draws=s.pymc_draws,
                                 tune=s.pymc_tune, seed=s.seed, cores=min(2, s.pymc_chains), progress=progress)
    rep = analyse_run(idata, model=model, compare={"paper": PAPER_PICK})
    at = compute.run_attrs(idata)
    page.heading(f"7. PyMC run ({s.pymc_sampler}, {s.pymc_chains} x {at.get('draws', '?')} draws after "
                 f"{at.get('tune', '?')} "
                 f"tuning)", anchor="pymc")
    page.para("The same posterior (Table I priors x the RK4 misfit likelihood, the same Likelihood object as the "
              "hand-written sampler) sampled by PyMC" + (" with NUTS, whose gradient is the exact derivative of the "
                                                          "RK4 recurrence (tmd_bayes.inference.gradient)." if s.pymc_sampler == "nuts" else "."))
    page.heading("Compared with the paper and the adapted hand-written MH", 3)
    _explain_pymc(page, rep, mh_rep)
    _vs_grid(page, rep, grid)
    run_sections(page, idata, folder, prefix="pymc_", analysis=rep, dpi=dpi, level=3, collapse_model=True,
                 grid_marginals=grid["marginals"] if grid else None)
    return idata, rep


# --------------------------------------------------------------------------------------------- pipeline
def reproduce(model: ModelConfig, settings: ReproduceSettings, out_dir: str | Path, *, progress=True,
              dpi: int = 90, stream=None, runs_dir: str | Path | None = None) -> Path:
    """Run the paper's pipeline and write ``out_dir/index.html`` with its figures and CSVs.

    Parameters
    ----------
    model : ModelConfig
    settings : ReproduceSettings
        :meth:`ReproduceSettings.paper` or :meth:`ReproduceSettings.quick_scale`.
    out_dir : path
        Replaced as a whole at the end; left untouched if anything fails.
    progress : bool
        tqdm bars from the samplers (stage lines are always printed).
    stream : file, optional
        Where the stage lines go (default: stderr).
    runs_dir : path, optional
        Also save each run as ``runs_dir/{mh,adapt,listing,pymc}.nc`` (``tmd-bayes report`` reads them).

    Returns
    -------
    Path of ``index.html``.
    """
    stream = stream or sys.stderr
    log = _Log(stream, 7)
    s = settings
    out_dir = Path(out_dir)
    t_start = time.perf_counter()
    page = Page("tmd-bayes reproduce: the paper's pipeline" + (" (--quick scale)" if s.quick else ""))
    timings = {}
    runs = {}
    with atomic_dir(out_dir) as tmp:
        log.start("two-mass system (Eq. 1, Fig. 6): odeint vs RK4")
        tm = _two_mass(page, tmp, s, dpi)
        timings["two-mass system"] = log.done(f"max |odeint - RK4| = {tm['max_diff']:.2e}")

        log.start("building: no TMD / literature TMD / paper's optimum")
        bd = _building(page, tmp, model, dpi)
        timings["building"] = log.done(f"peak without TMD {bd['rows'][0].peak:.4f} m")

        log.start(f"ground-truth grid posterior ({s.grid_n}^3 cells)")
        gr = _grid(page, model, s)
        timings["grid posterior"] = log.done("means " + ", ".join(f"{n} = {fmt(v)}" for n, v in
                                                                   zip(PARAM_NAMES, gr["means"]))
                                             if gr else "not available")
        gm = gr["marginals"] if gr else None

        iters = f"{s.chains} chains x {s.iterations:,} iterations, {100 * s.burn:g} % burn-in, seed {s.seed}"
        log.start(f"MH, Table I ({iters})")
        mh = _sample_mh(model, s, progress)
        rep_mh = analyse_run(mh, model=model, compare={"paper": PAPER_PICK})
        page.heading(f"4. Metropolis-Hastings with Table I ({iters})", anchor="mh")
        page.para("Random-walk Metropolis-Hastings on the posterior prior x likelihood, the paper's Table I "
                  "(priors, initial guess, steps of 0.005), every iteration stored (rejections repeat the state).")
        page.heading("Compared with the paper", 3)
        _explain_mh(page, rep_mh, model, listing=False, grid=gr, iterations=s.iterations)
        _vs_grid(page, rep_mh, gr)
        run_sections(page, mh, tmp, prefix="mh_", analysis=rep_mh, dpi=dpi, level=3, collapse_model=True,
                     grid_marginals=gm)
        runs["mh"] = (mh, rep_mh)
        timings["MH (Table I)"] = log.done(f"mode bin {one_line(rep_mh.points)}")

        log.start(f"MH with an adapted proposal ({iters}, covariance adapted during burn-in)")
        ad = _sample_mh(model, s, progress, adapt=True)
        rep_a = analyse_run(ad, model=model, compare={"paper": PAPER_PICK})
        page.heading("5. The same with an adapted proposal (tmd-bayes sample --adapt)", anchor="adapt")
        page.para("Identical to section 4 except that during burn-in the proposal covariance is adapted to the "
                  "chain (scaled empirical covariance, 2.38^2 / d) and then frozen, so the stored draws come from a "
                  "fixed Metropolis-Hastings kernel.")
        page.heading("Compared with the paper", 3)
        _explain_adapt(page, rep_a, rep_mh, gr)
        _vs_grid(page, rep_a, gr)
        run_sections(page, ad, tmp, prefix="adapt_", analysis=rep_a, dpi=dpi, level=3, collapse_model=True,
                     grid_marginals=gm)
        runs["adapt"] = (ad, rep_a)
        timings["MH (adapted)"] = log.done(f"mode bin {one_line(rep_a.points)}")

        log.start(f"MH with the listing's options ({iters}, prior-only acceptance, accepted states only)")
        lst = _sample_mh(model, s, progress, prior_only_acceptance=True, keep_accepted_only=True)
        rep_l = analyse_run(lst, model=model, compare={"paper": PAPER_PICK})
        page.heading("6. The same with the appendix listing's options", anchor="listing")
        page.para("prior_only_acceptance = True (the acceptance probability is the prior ratio: the listing's "
                  "p_factor cancels) and keep_accepted_only = True (only accepted states are stored, as the "
                  "listing's push_back inside the if does).")
        page.heading("Compared with the paper", 3)
        _explain_mh(page, rep_l, model, listing=True, iterations=s.iterations, idata=lst)
        run_sections(page, lst, tmp, prefix="listing_", analysis=rep_l, dpi=dpi, level=3, collapse_model=True,
                     grid_marginals=gm)
        runs["listing"] = (lst, rep_l)
        timings["MH (listing's options)"] = log.done(f"mode bin {one_line(rep_l.points)}")

        log.start(f"PyMC ({s.pymc_sampler}, {s.pymc_chains} chains"
                  + (f" x {s.pymc_draws} draws)" if s.pymc_draws else ", draws from the model)"))
        py = _pymc(page, tmp, model, s, progress, dpi, rep_a, gr)
        if py is not None:
            runs["pymc"] = py
            timings[f"PyMC ({s.pymc_sampler})"] = log.done(f"mode bin {one_line(py[1].points)}")
        else:
            timings["PyMC"] = log.done("not available")

        total = time.perf_counter() - t_start
        _overview(page, model, s, tm, bd, runs, timings, total, gr)
        (tmp / "index.html").write_text(page.render(), encoding="utf-8")
        _write_overview_csv(tmp / "results.csv", bd, runs, gr)
        if runs_dir is not None:
            from tmd_bayes.inference.runfile import save_run

            rd = Path(runs_dir)
            rd.mkdir(parents=True, exist_ok=True)
            for name, (idata, _) in runs.items():
                save_run(idata, rd / f"{name}.nc")
    print(f"wrote {out_dir / 'index.html'} in {time.perf_counter() - t_start:.1f} s", file=stream, flush=True)
    return out_dir / "index.html"


def _overview(page: Page, model, s, tm, bd, runs, timings, total, gr=None):
    """Insert the overview (results beside the paper's) at the top of the page."""
    top = Page(page.title)
    top.heading("Overview: this reproduction beside the paper", anchor="overview")
    top.para(f"Model file {model.path}; scale: {'--quick' if s.quick else 'the paper'} ({s.chains} MH chains x "
             f"{s.iterations:,} iterations, seed {s.seed}); total wall time {total:.0f} s.")
    rows = [["two-mass system (Fig. 6)", "figure only", f"odeint and RK4 agree to {tm['max_diff']:.1e}",
             "same picture"]]
    r0 = bd["rows"][0]
    rows.append(["top-floor peak, no TMD (Figs. 7-8)", f"~0.01 m (about {PAPER_FIG_PEAK} m near 10 s)",
                 f"{r0.peak:.3f} m ({bd['near10']:.3f} m near 10 s)",
                 f"record in g read as m/s^2 gives {bd['rows_g'][0].peak:.4f} m ({bd['near10_g']:.4f} m): "
                 f"likely the paper's unit slip"])
    ref = next((r for r in bd["rows"] if r.name == "literature TMD"), None)
    if ref is not None:
        rows.append(["literature TMD (Table II)", "clear reduction after 5 s",
                     f"peak {ref.peak:.3f} m; peak -{_pct(ref.peak_reduction)}, RMS -{_pct(ref.rms_reduction)}",
                     "agrees"])
    pp = next((r for r in bd["rows"] if r.name == "paper's optimum"), None)
    if pp is not None:
        rows.append(["paper's optimum as a design", "close to the literature TMD",
                     f"peak -{_pct(pp.peak_reduction)}, RMS -{_pct(pp.rms_reduction)}",
                     "weaker than the literature TMD here" if ref is not None and pp.rms > ref.rms else "agrees"])
    labels = {"mh": "MH, Table I (likelihood in the acceptance)", "adapt": "MH, adapted proposal",
              "listing": "MH, listing's options",
              "pymc": "PyMC"}
    for key, (idata, rep) in runs.items():
        p = rep.points
        warn = f"{len(rep.warnings)} convergence warning(s)" if rep.warnings else "no convergence warnings"
        rows.append([f"{labels[key]}: mode-bin pick", ", ".join(str(v) for v in PAPER_PICK),
                     ", ".join(fmt(v) for v in p.mode_bin), f"{warn}; see section "
                     + {"mh": "4", "adapt": "5", "listing": "6", "pymc": "7"}[key]])
    top.table(["result", "paper", "this run", "comment"], rows, cls="kv")
    top.heading("Findings in plain words", 3)
    top.bullets(_findings(bd, runs, gr))
    top.table(["stage", "wall time [s]"], [[k, f"{v:.1f}"] for k, v in timings.items()])
    top.para("Units: m_d is a fraction of the total building mass (3,600 t), k_d in MN/m, c_d in MN·s/m; "
             "displacements in m.")
    page.blocks[:0] = top.blocks
    page.toc[:0] = top.toc


def _findings(bd, runs, gr=None) -> list[str]:
    """The overview's conclusions, each from numbers computed in this run."""
    out = []
    r0, rg = bd["rows"][0], bd["rows_g"][0]
    out.append(f"Displacements: this SI model's undamped top floor peaks at {r0.peak:.3f} m, about ten times the "
               f"paper's figures; the record is tabulated in g, and reading g as m/s^2 gives {rg.peak:.4f} m, the "
               f"paper's scale. That is the likely (not proven) reason; reductions in percent are unaffected.")
    if "listing" in runs:
        rep = runs["listing"][1]
        out.append("The paper's pick (" + ", ".join(str(v) for v in PAPER_PICK) + ") is consistent with what its "
                   "listing's sampler produces: the likelihood cancels in the acceptance ratio, so the chain samples the prior; m_d "
                   "and c_d come out near the prior modes and k_d wherever a slow random walk from 3.0 MN/m drifted "
                   f"(this run's listing-style mode bin: {one_line(rep.points)}; section 6).")
    if gr is not None:
        out.append("In this model's units the record moves the prior means by " + ", ".join(
            f"{n} {a:.2f}" for n, a in zip(PARAM_NAMES, gr["moved"])) + " prior sd (grid posterior); with the g "
            "values read as m/s^2 only by " + ", ".join(f"{n} {a:.2f}" for n, a in zip(PARAM_NAMES, gr["moved_g"]))
            + " prior sd: in the paper's likely units even a correct sampler would have returned nearly the prior "
              "(section 3).")
    conv = [k for k in ("adapt", "pymc") if k in runs and not runs[k][1].warnings]
    if "mh" in runs:
        rep = runs["mh"][1]
        rh = max(float(v) for v in rep.summary["r_hat"])
        out.append(f"With the likelihood in the acceptance ratio and Table I's fixed steps of 0.005, the chains do "
                   f"not mix in k_d within the paper's iterations (largest R-hat {rh:.2f}; section 4)"
                   + (": the adapted MH" if "adapt" in conv else "")
                   + (" and" if len(conv) == 2 else "") + (" NUTS" if "pymc" in conv else "")
                   + (" converge" + ("" if len(conv) == 2 else "s") + " and agree with the grid posterior"
                      if conv else "") + ".")
    if conv:
        rep = runs[conv[0]][1]
        post = next(r for r in rep.responses if r.name == "mode bin")
        ref = next((r for r in rep.responses if r.name == "literature TMD"), None)
        pap = next((r for r in rep.responses if r.name == "paper"), None)
        txt = (f"The posterior of the converged {'adapted MH' if conv[0] == 'adapt' else 'PyMC'} run has mean "
               + ", ".join(f"{n} = {fmt(v)}" for n, v in zip(PARAM_NAMES, rep.points.mean))
               + f"; its most-visited bin ({one_line(rep.points)}) reduces the top-floor peak by "
               f"{_pct(post.peak_reduction)}, the RMS by {_pct(post.rms_reduction)} and the misfit J by "
               f"{_pct(post.misfit_reduction)} against no TMD")
        if ref is not None:
            txt += (f", against {_pct(ref.peak_reduction)} / {_pct(ref.rms_reduction)} / "
                    f"{_pct(ref.misfit_reduction)} for the literature TMD")
        if pap is not None:
            txt += f" and {_pct(pap.peak_reduction)} / {_pct(pap.rms_reduction)} / {_pct(pap.misfit_reduction)} " \
                   f"for the paper's pick"
        out.append(txt + ". The posterior is broad, so the mode-bin pick is a rough choice; the damper's response "
                         "should be checked per design (tables in each section).")
    return out


def _write_overview_csv(path: Path, bd, runs, gr=None):
    import csv

    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["source", "design", "m_d", "k_d_MN_per_m", "c_d_MNs_per_m", "peak_m", "rms_m", "misfit_J"])
        w.writerow(["paper", "MCMC pick", *PAPER_PICK, "", "", ""])
        for tag, rows in (("building", bd["rows"]), ("building, record in g as m/s^2", bd["rows_g"])):
            for r in rows:
                th = ("", "", "") if r.theta is None else r.theta
                w.writerow([tag, r.name, *th, f"{r.peak:.8g}", f"{r.rms:.8g}", f"{r.misfit:.8g}"])
        if gr is not None:
            w.writerow(["grid", "posterior mean", *(f"{v:.8g}" for v in gr["means"]), "", "", ""])
            w.writerow(["grid, record in g as m/s^2", "posterior mean", *(f"{v:.8g}" for v in gr["means_g"]),
                        "", "", ""])
        for key, (_, rep) in runs.items():
            p = rep.points
            for name, th in p.designs().items():
                w.writerow([key, name, *(f"{v:.8g}" for v in th), "", "", ""])
