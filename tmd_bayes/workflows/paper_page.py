"""The page of ``tmd-bayes reproduce``: each stage's results beside the paper's, in plain words.

Every function here takes results computed by :mod:`tmd_bayes.workflows.reproduce` and only writes
them onto the page (and figures into the report folder); nothing is simulated or sampled here.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tmd_bayes.inference.params import PARAM_NAMES
from tmd_bayes.physics.records import G
from tmd_bayes.report import compute
from tmd_bayes.report.figures import envelope_figure, time_history_figure, two_mass_figure, work_precision_figure
from tmd_bayes.report.html import Page, fmt, save_figure, shown_path
from tmd_bayes.report.sections import one_line, quantities_table, run_sections

__all__ = ["PAPER_PICK", "PAPER_FIG_PEAK", "two_mass_section", "building_section", "grid_section", "mh_section",
           "pymc_section", "integrators_section", "overview", "findings", "write_overview_csv"]

#: the paper's MCMC optimum (section IV.2): m_d fraction, k_d MN/m, c_d MN·s/m
PAPER_PICK = (0.0453, 2.7758, 0.2124)
#: top-floor displacement without a damper near t = 10 s read off the paper's Figs. 7-8, m
PAPER_FIG_PEAK = 0.008


def _pct(x):
    return f"{100 * x:.1f} %"


def _crossing(sd, step) -> float:
    """Random-walk iterations to move one ``sd`` with Gaussian steps of ``step``: (sd / step)^2."""
    return (sd / step) ** 2


def two_mass_section(page: Page, folder: Path, tm: dict, s, dpi: int) -> None:
    """Section 1 from :func:`tmd_bayes.workflows.reproduce.two_mass`."""
    t, y_ode, y_rk4, diff, diff_x = tm["t"], tm["y_ode"], tm["y_rk4"], tm["max_diff"], tm["max_diff_x"]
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


def building_section(page: Page, folder: Path, model, bd: dict, dpi: int) -> None:
    """Section 2 from :func:`tmd_bayes.workflows.reproduce.building`."""
    rows, rows_g, record, t = bd["rows"], bd["rows_g"], bd["record"], bd["time"]
    near10, near10_g = bd["near10"], bd["near10_g"]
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
    page.figure(save_figure(envelope_figure(rows, pga=record.pga, title=f"envelopes over the height under "
                                                                        f"{record.name}"), folder,
                            "building_envelopes.png", dpi=dpi),
                "Peak inter-story drift of every story and peak absolute acceleration of every floor (the ground's "
                "is the PGA at floor 0), for each design: the plot engineers read first.")
    quantities_table(page, rows)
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


def grid_section(page: Page, s, gr: dict | None, note: str, pri: dict) -> None:
    """Section 3 from :func:`tmd_bayes.workflows.reproduce.grid_stage` (``note`` when there is no grid)."""
    page.heading("3. Ground truth: the posterior on a grid", anchor="grid")
    if gr is None:
        page.note(note)
        return
    g, gg, moved, moved_g = gr["grid"], gr["grid_g"], gr["moved"], gr["moved_g"]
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
    page.note("How far the record moves the prior, in prior sd: " + ", ".join(
        f"{n} {a:.2f}" for n, a in zip(PARAM_NAMES, moved)) + " with the record in m/s^2; " + ", ".join(
        f"{n} {a:.2f}" for n, a in zip(PARAM_NAMES, moved_g)) + " with the g values read as m/s^2 (misfit "
        f"{G ** 2:.0f} times weaker). In the paper's likely units the likelihood would hardly move the "
        "priors, so even a correct sampler would have returned nearly the prior.")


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
    elif not rep.earned:
        page.warning("Every sampler mean is within 4 MCSE of the grid mean, but this run fails the convergence "
                     "gate, so its MCSE is itself unreliable: this agreement proves little.")
    elif rep.warnings:
        page.note("Every sampler mean is within 4 Monte Carlo standard errors of the grid mean and the run passes "
                  f"the convergence gate, with {rep.warning_note()} (see the convergence section below): the "
                  "sampler finds the same posterior means as brute force.")
    else:
        page.note("Every sampler mean is within 4 Monte Carlo standard errors of the grid mean and the run has no "
                  "convergence warnings: the sampler finds the same posterior as brute force.")


def _pick_vs_paper(page: Page, rep, label: str):
    p = rep.points
    rows = [["paper (section IV.2)", *PAPER_PICK]]
    rows.append([f"{label}: mode bin", *p.mode_bin])
    rows.append([f"{label}: posterior mean", *p.mean])
    rows.append([f"{label}: 94 % HDI", *(f"{lo:.4g} .. {hi:.4g}" for lo, hi in zip(p.hdi_low, p.hdi_high))])
    page.table(["", "m_d [-]", "k_d [MN/m]", "c_d [MN·s/m]"], rows, caption="This run beside the paper's pick")
    inside = [lo <= v <= hi for v, lo, hi in zip(PAPER_PICK, p.hdi_low, p.hdi_high)]
    return inside


def _explain_mh(page: Page, rep, model, pri, listing: bool, grid=None, iterations=None, idata=None):
    summ = rep.summary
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


def _explain_adapt(page: Page, rep, rep_mh, grid, command: str = "tmd-bayes reproduce"):
    inside = _pick_vs_paper(page, rep, "adapted MH")
    rh = max(float(v) for v in rep.summary["r_hat"])
    ess = min(float(v) for v in rep.summary["ess_bulk"])
    rh0 = max(float(v) for v in rep_mh.summary["r_hat"])
    ess0 = min(float(v) for v in rep_mh.summary["ess_bulk"])
    better = rh < rh0 and ess > ess0
    change = (f"the largest R-hat goes from {rh0:.3f} to {rh:.3f} and the smallest bulk ESS from {ess0:,.0f} to "
              f"{ess:,.0f} at the same number of iterations")
    if rep.earned:
        page.note(f"Scaling the proposal to the posterior is what Table I's fixed steps lack: {change}, the chains "
                  f"pass the convergence gate, and the means are compared with the grid below. This is the "
                  f"posterior that the paper's model, priors and sigma imply when the record is in m/s^2. The "
                  f"paper's pick is " + ", ".join(f"{n} {'inside' if ok else 'outside'}"
                                                   for n, ok in zip(PARAM_NAMES, inside))
                  + " its 94 % HDI; the posterior is broad (k_d especially), so a single most-visited 20-bin cell "
                    "is a rough summary - the table of designs below gives the response of each candidate.")
        return
    g = rep.gate
    page.warning(f"Adapting the proposal {'helps' if better else 'does not help here'} ({change}), but this run "
                 + ("does not pass the convergence gate: " + "; ".join(g.problems()) if not g.converged else
                    "is decided by a prior bound: " + "; ".join(b.sentence() for b in g.bounds))
                 + ". So it is not yet the posterior the paper's model implies, and its HDI and mode bin are "
                   "no conclusion (the paper's pick lies " + ", ".join(f"{n} {'inside' if ok else 'outside'}"
                                                                       for n, ok in zip(PARAM_NAMES, inside))
                 + " this run's 94 % HDI, which says little). " + (g.advice(command) if not g.converged else ""))


def _reproduce_command(s) -> str:
    """The reproduce command at this page's scale, for the gate's advice (which adds --iterations N)."""
    return "tmd-bayes reproduce" + (" --quick" if getattr(s, "quick", False) else "")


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
    if not far and not (rep.earned and mh_rep.earned):
        page.warning("The means agree within 4 combined MCSE, but at least one of the two runs fails the "
                     "convergence gate (or is decided by a prior bound), so its MCSE is unreliable and the agreement "
                     "proves little.")
    elif far:
        page.note("The means differ by more than 4 combined Monte Carlo standard errors for " + ", ".join(far)
                  + ": at least one of the two runs has not converged (see the warnings); trust neither "
                    "mean until both runs are longer.")
    else:
        page.note("The two samplers agree on every posterior mean within 4 combined Monte Carlo standard "
                  "errors: they sample the same posterior; the paper's pick is compared above.")


def mh_section(page: Page, folder: Path, kind: str, model, s, iters: str, idata, rep, grid, pri, dpi: int,
               rep_mh=None) -> None:
    """Sections 4-6: ``kind`` is "mh" (Table I), "adapt" (adapted proposal) or "listing" (the listing's options)."""
    gm = grid["marginals"] if grid else None
    if kind == "mh":
        page.heading(f"4. Metropolis-Hastings with Table I ({iters})", anchor="mh")
        page.para("Random-walk Metropolis-Hastings on the posterior prior x likelihood, the paper's Table I "
                  "(priors, initial guess, steps of 0.005), every iteration stored (rejections repeat the state).")
        page.heading("Compared with the paper", 3)
        _explain_mh(page, rep, model, pri, listing=False, grid=grid, iterations=s.iterations)
        _vs_grid(page, rep, grid)
    elif kind == "adapt":
        page.heading("5. The same with an adapted proposal (tmd-bayes sample --adapt)", anchor="adapt")
        page.para("Identical to section 4 except that during burn-in the proposal covariance is adapted to the "
                  "chain (scaled empirical covariance, 2.38^2 / d) and then frozen, so the stored draws come from a "
                  "fixed Metropolis-Hastings kernel.")
        page.heading("Compared with the paper", 3)
        _explain_adapt(page, rep, rep_mh, grid, command=_reproduce_command(s))
        _vs_grid(page, rep, grid)
    else:
        page.heading("6. The same with the appendix listing's options", anchor="listing")
        page.para("prior_only_acceptance = True (the acceptance probability is the prior ratio: the listing's "
                  "p_factor cancels) and keep_accepted_only = True (only accepted states are stored, as the "
                  "listing's push_back inside the if does).")
        page.heading("Compared with the paper", 3)
        _explain_mh(page, rep, model, pri, listing=True, iterations=s.iterations, idata=idata)
    run_sections(page, idata, folder, prefix=f"{kind}_", analysis=rep, dpi=dpi, level=3, collapse_model=True,
                 grid_marginals=gm)


def pymc_section(page: Page, folder: Path, s, py, mh_rep, grid, dpi: int) -> None:
    """Section 7 from :func:`tmd_bayes.workflows.reproduce.pymc_stage` (None: PyMC not installed)."""
    if py is None:
        page.heading("7. PyMC run", anchor="pymc")
        page.note("PyMC run: not available (tmd_bayes.inference.pymc_run is not installed in this build).")
        return
    idata, rep = py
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


def integrators_section(page: Page, folder: Path, wp, dpi: int) -> None:
    """Section 8 from :func:`tmd_bayes.workflows.reproduce.integrators_stage` (a WorkPrecision)."""
    from tmd_bayes.workflows.work_precision import OPENSEES, write_csv

    page.heading("8. Integrators compared: Newmark and friends beside RK4 (the paper's future work)",
                 anchor="integrators")
    rk, nm = wp.paper_row, wp.row("newmark", 1)
    cd = wp.row("central-difference", 1)
    subs = sorted({r.substeps for r in wp.rows})
    reach = next((r.substeps for r in wp.rows if r.method == "newmark" and r.stable
                  and r.peak_rel_err <= rk.peak_rel_err), None)
    os_rows = [r for r in wp.rows if r.method == OPENSEES]
    hc = next((r.note for r in wp.rows if r.method == "central-difference" and not r.stable), "")
    words = (
        f"The paper's last line of future work asks how other integration methods compare with RK4. Here every "
        f"method integrates the same building ({wp.building}, {wp.tmd}) under the same record ({wp.record}), the "
        f"record read as linear between samples, and is compared with the exact solution of that problem (the "
        f"matrix-exponential discretization: peak {wp.exact_peak_m:.4f} m, RMS {wp.exact_rms_m:.4f} m). At the "
        f"record's step of {rk.h_s:g} s the paper's RK4 has a relative error of {rk.peak_rel_err:.1e} in the "
        f"top-floor peak and {rk.rms_rel_err:.1e} in the RMS: far below anything that matters for the design (the designs in "
        f"section 2 differ by tens of percent). Newmark's average-acceleration method, the structural engineer's "
        f"default, is off by {100 * nm.peak_rel_err:.2f} % in peak and {100 * nm.rms_rel_err:.2f} % in RMS at "
        f"the same step, mostly because it lengthens the periods a little (the whole history is off by up to "
        f"{100 * nm.max_rel_err:.1f} % of the peak); "
        + (f"it needs {reach} substeps to be as accurate in peak as RK4 is at the record step. " if reach else
           f"even {subs[-1]} substeps do not make it as accurate in peak as RK4 at the record step. ")
        + "Each halving of the step divides the Newmark, central-difference and generalized-alpha errors by "
        "about 4 (second order) and RK4's by about 16 (fourth order), and a step of each plain loop costs "
        "the same order of CPU time, so at equal CPU time RK4 is the most accurate method on this smooth, lightly damped, "
        "linear problem; the structural methods earn their place elsewhere (nonlinear springs, stiff systems, "
        "unconditional stability). Central difference is explicit and only conditionally stable: "
        + (f"{hc}. " if hc else f"at {cd.h_s:g} s it is inside its limit h < 2/omega_max = {wp.cd_h_crit:.4f} s "
           f"(omega_max = {wp.omega_max:.1f} rad/s, the building's highest mode), with a margin of only "
           f"{100 * (wp.cd_h_crit / cd.h_s - 1):.0f} %; a much stiffer building or a very light damper breaks it, and "
           f"then the method is reported unstable with that limit instead of running into NaN. ")
        + (f"OpenSees ({wp.opensees}, the same building as zeroLength springs and dashpots, Newmark average "
           f"acceleration at the same steps) gives the same numbers as the Newmark loop here (largest difference "
           f"in peak {max(abs(r.peak_m - wp.row('newmark', r.substeps).peak_m) for r in os_rows):.1e} m), so a "
           f"user who checks tmd-bayes against OpenSees should expect differences of about "
           f"{100 * nm.peak_rel_err:.1f} % in peak at {rk.h_s:g} s from the integrator alone."
           if os_rows and wp.row("newmark", os_rows[0].substeps) else
           f"OpenSees is not part of this run ({wp.opensees}).")
    )
    page.para(words)
    page.figure(save_figure(work_precision_figure(wp.rows, title=f"{wp.building}, {wp.tmd}, {wp.record}"),
                            folder, "work_precision.png", dpi=dpi),
                "Relative error of the top-floor peak, RMS and history against the exact solution vs the CPU time "
                "of each method's plain per-step numpy loop (OpenSees: its compiled analysis driven step by step "
                "from Python), at " + ", ".join(f"x{k}" for k in subs) + " substeps; "
                "the star is the paper's RK4 at the record step. CPU times are from two shared cores: compare "
                "the slopes and the order of magnitude, not the last digit.")
    page.table(["method", "substeps", "h [s]", "CPU [s]", "peak [m]", "peak error", "RMS error",
                "history error"],
               [[r.method, r.substeps, f"{r.h_s:.5f}", f"{r.cpu_s:.3f}",
                 f"{r.peak_m:.6f}" if r.stable else "unstable", *(f"{v:.2e}" if r.stable else "-" for v in
                                                                 (r.peak_rel_err, r.rms_rel_err, r.max_rel_err))]
                for r in wp.rows], caption="work_precision.csv (errors relative to the exact peak / RMS)")
    write_csv(wp, folder / "work_precision.csv")


def overview(page: Page, model, s, tm, bd, runs, timings, total, gr=None, background=None):
    """Insert the overview (results beside the paper's) at the top of the page.

    ``timings``: stage -> wall s in the main process; ``background``: stage -> (wall s, CPU s) of the stages
    computed in background processes (:func:`tmd_bayes.workflows.reproduce.reproduce`)."""
    top = Page(page.title)
    for line in gate_lines(runs, s):  # the gate's verdict is the first thing on the page
        page.banner(line)
    top.heading("Overview: this reproduction beside the paper", anchor="overview")
    top.para(f"Model file {shown_path(model.path)}; scale: {'--quick' if s.quick else 'the paper'} ({s.chains} MH chains x "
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
        warn = rep.verdict()
        rows.append([f"{labels[key]}: mode-bin pick", ", ".join(str(v) for v in PAPER_PICK),
                     ", ".join(fmt(v) for v in p.mode_bin), f"{warn}; see section "
                     + {"mh": "4", "adapt": "5", "listing": "6", "pymc": "7"}[key]])
    top.table(["result", "paper", "this run", "comment"], rows, cls="kv")
    top.heading("Findings in plain words", 3)
    top.bullets(findings(bd, runs, gr))
    if background:
        top.table(["stage", "wall time [s]", "computed in the background: wall [s]", "CPU [s]"],
                  [[k, f"{v:.1f}", *((f"{background[k][0]:.1f}", f"{background[k][1]:.1f}") if k in background
                                     else ("-", "-"))] for k, v in timings.items()])
        top.para(f"Stages {', '.join(k for k in timings if k in background)} were computed in background "
                 f"processes from the start, while this process ran the first stages and then drew each result as "
                 f"it arrived: their wall time here is the drawing (and waiting for what the stage needs), the "
                 f"background columns are each computation's own wall and CPU time (CPU of its processes, chain "
                 f"processes included); the stages overlap, so the rows add up to more than the total.")
    else:
        top.table(["stage", "wall time [s]"], [[k, f"{v:.1f}"] for k, v in timings.items()])
    top.para("Units: m_d is a fraction of the total building mass (3,600 t), k_d in MN/m, c_d in MN·s/m; "
             "displacements in m.")
    page.blocks[:0] = top.blocks
    page.toc[:0] = top.toc


_RUN_LABELS = {"mh": "MH with Table I", "adapt": "adapted MH", "listing": "listing-style MH", "pymc": "PyMC"}


def gate_lines(runs, s=None) -> list[str]:
    """Warnings for the top of the page: each run meant to find the posterior (adapted MH, PyMC) that fails the
    convergence gate or is decided by a prior bound, with what to run (section 4's and 6's runs are shown not
    to converge on purpose)."""
    out = []
    for k in ("adapt", "pymc"):
        if k not in runs or runs[k][1].earned:
            continue
        g = runs[k][1].gate
        cmd = (_reproduce_command(s) if k == "adapt" else
               f"tmd-bayes sample {shown_path(runs[k][1].attrs.get('model_path', '')) or 'MODEL.toml'} --sampler "
               f"{g.sampler}")
        adv = g.advice(cmd) if not g.converged else ""
        out.append(g.headline(f"the {_RUN_LABELS[k]} run's numbers on this page").replace(
            "NOT CONVERGED:", f"NOT CONVERGED ({_RUN_LABELS[k]} run):") + " No finding on this page rests on them."
            + (" " + adv if adv else ""))
    return out


def findings(bd, runs, gr=None) -> list[str]:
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
    conv = [k for k in ("adapt", "pymc") if k in runs and runs[k][1].earned]
    if "mh" in runs:
        rep = runs["mh"][1]
        rh = max(float(v) for v in rep.summary["r_hat"])
        out.append(f"With the likelihood in the acceptance ratio and Table I's fixed steps of 0.005, the chains do "
                   f"not mix in k_d within the paper's iterations (largest R-hat {rh:.2f}; section 4)"
                   + (": the adapted MH" if "adapt" in conv else "")
                   + (" and" if len(conv) == 2 else "") + (" NUTS" if "pymc" in conv else "")
                   + (" converge" + ("" if len(conv) == 2 else "s") + " and agree with the grid posterior"
                      if conv else "; neither the adapted MH nor the PyMC run passes the convergence gate here, "
                                   "so this page states no posterior design") + ".")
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


def write_overview_csv(path: Path, bd, runs, gr=None):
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
