"""The convergence gate (issue 25): every report states a number as a finding only when its chains pass (R-hat
<= 1.01 and bulk ESS >= 400) and no prior bound decides it; otherwise the page says so first, with what to run.

Each report (run report, paper page, robust page, study page) is fed an unconverged run and a run piled up at a
prior bound, and the test reads what the page says.
"""

from __future__ import annotations

import html
import re
from pathlib import Path
import warnings
from types import SimpleNamespace

import numpy as np
import pytest

with warnings.catch_warnings():
    warnings.simplefilter("ignore", FutureWarning)
    import arviz as az

from small_model import START_AND_STEPS, small_model_text, write_small_model
from test_report import MU, SD, converged_draws, make_run, unconverged_draws

from tmd_bayes.config import PARAM_NAMES, load_model
from tmd_bayes.inference.gate import (ESS_MIN, RHAT_MAX, bound_piles, check, check_run, gate_from_dict,
                                      iterations_needed)


def piled_draws(chains=2, draws=2000, seed=3):
    """Independent draws (so the chains agree) whose m_d piles up at the prior's lower bound 0."""
    x = converged_draws(chains, draws, seed)
    rng = np.random.default_rng(seed + 1)
    x[..., 0] = np.abs(rng.normal(0.0, 0.004, size=(chains, draws)))
    return x


def body_text(index) -> str:
    """The page's visible text (tags stripped, entities decoded), in order."""
    t = index.read_text(encoding="utf-8") if hasattr(index, "read_text") else index
    t = t.split("<body>", 1)[-1]
    return html.unescape(re.sub(r"<[^>]+>", " ", t))


def first_words(index, n=400) -> str:
    """What a reader sees first: the text after the page's title."""
    t = body_text(index)
    return " ".join(t.split())[:n]


# ------------------------------------------------------------------------------------------- the gate itself
def test_thresholds_and_verdicts():
    good = check(az.summary(make_run(converged_draws()), round_to="none"))
    assert good.converged and good.earned and good.status == "ok" and good.options() == []
    bad = check(az.summary(make_run(unconverged_draws()), round_to="none"), iterations=150, adapt=False)
    assert not bad.converged and bad.status == "not converged" and set(bad.failing) == set(PARAM_NAMES)
    assert max(bad.rhat.values()) > RHAT_MAX and min(bad.ess_bulk.values()) < ESS_MIN
    # a number gated only on the parameters it depends on
    one = {"k_d": {"r_hat": 1.005, "ess_bulk": 900.0}, "m_d": {"r_hat": 1.5, "ess_bulk": 3.0}}
    assert check(one, params=("k_d",)).converged and not check(one, params=("k_d", "m_d")).converged
    # exactly at the thresholds passes; just past fails
    edge = {"m_d": {"r_hat": RHAT_MAX, "ess_bulk": ESS_MIN}}
    assert check(edge, params=("m_d",)).converged
    assert not check({"m_d": {"r_hat": 1.0101, "ess_bulk": 4000}}, params=("m_d",)).converged
    assert not check({"m_d": {"r_hat": np.nan, "ess_bulk": 4000}}, params=("m_d",)).converged
    assert gate_from_dict(bad.to_dict()) == bad


def test_advised_iterations_come_from_the_ess_shortfall():
    # ESS 100 of 400 at 10,000 iterations: 4 x 1.25 = 5 times as many
    assert iterations_needed(10_000, 100.0, False) == 50_000
    # ESS fine but R-hat fails: at least twice
    assert iterations_needed(10_000, 5000.0, True) == 20_000
    # rounded up to two significant digits, never below the run's own
    assert iterations_needed(3_000, 37.0, True) == 41_000  # 3,000 x 1.25 x 400 / 37 = 40,541
    assert iterations_needed(3_000, 5000.0, False) == 3_000   # converged: nothing more
    g = check({"m_d": {"r_hat": 1.2, "ess_bulk": 80.0}}, params=("m_d",), iterations=8000, adapt=False)
    assert g.options() == ["--iterations 50000", "--adapt"]
    g = check({"m_d": {"r_hat": 1.2, "ess_bulk": 80.0}}, params=("m_d",), iterations=8000, adapt=True)
    assert g.options() == ["--iterations 50000"]  # --adapt only when it was not on
    g = check({"m_d": {"r_hat": 1.2, "ess_bulk": 80.0}}, params=("m_d",), iterations=1000, sampler="nuts",
              divergences=3, target_accept=0.8)
    assert g.options() == ["--draws 6300", "--target-accept 0.9"]
    assert "`tmd-bayes sample m.toml --iterations 50000`" in check(
        {"m_d": {"r_hat": 1.2, "ess_bulk": 80.0}}, params=("m_d",), iterations=8000, adapt=True).advice(
        "tmd-bayes sample m.toml")


def test_bound_piles_flag_only_mass_at_a_finite_bound():
    rng = np.random.default_rng(0)
    interior = rng.normal(5.0, 1.0, size=(4000, 1))
    assert bound_piles(interior, {"k_d": (0.1, 12.0)}, names=("k_d",)) == ()
    piled = 12.0 - np.abs(rng.normal(0.0, 0.3, size=(4000, 1)))     # the issue's k_d at 11.7 of 12
    (b,) = bound_piles(piled, {"k_d": (0.1, 12.0)}, names=("k_d",))
    assert b.side == "upper" and b.bound == 12.0 and b.mode > 11.5 and b.fraction > 0.1
    # a posterior that falls to nothing before the bound is not decided by it, even when its draws reach it
    tail = 12.0 - np.abs(rng.normal(3.0, 1.0, size=(4000, 1)))
    assert bound_piles(np.minimum(tail, 12.0), {"k_d": (0.1, 12.0)}, names=("k_d",)) == ()
    assert "the prior's bound decides" in b.sentence()
    assert bound_piles(piled, {"k_d": (0.1, np.inf)}, names=("k_d",)) == ()  # no finite bound, nothing decides
    low = np.abs(rng.normal(0.0, 0.01, size=(4000, 1)))
    assert bound_piles(low, {"m_d": (0.0, np.inf)}, names=("m_d",))[0].side == "lower"


# ------------------------------------------------------------------------------------------- run report
def _run_page(idata):
    """The top of a run report (the gate's banner and the convergence section), without drawing figures."""
    from tmd_bayes.report.html import Page
    from tmd_bayes.report.sections import analyse_run, gate_banner

    rep = analyse_run(idata)
    page = Page("tmd-bayes run report: run")
    gate_banner(page, rep, top=True)
    page.heading("Convergence")
    for w in rep.warnings:
        page.warning(w)
    return page.render(), rep


def test_run_report_top_for_unconverged_bound_piled_and_converged_runs():
    text, rep = _run_page(make_run(unconverged_draws()))
    assert first_words(text).startswith("tmd-bayes run report: run NOT CONVERGED")
    n = rep.gate.iterations_advised
    assert n and n > 150 and f"`tmd-bayes sample models/paper_10story.toml --iterations {n} --adapt`" in body_text(text)
    text, rep = _run_page(make_run(unconverged_draws(), extra_attrs={"adapt": 1}))
    assert "--adapt`" not in body_text(text) and f"--iterations {rep.gate.iterations_advised}`" in body_text(text)
    text, rep = _run_page(make_run(piled_draws()))
    assert rep.gate.converged and not rep.earned and [b.param for b in rep.gate.bounds] == ["m_d"]
    assert first_words(text).startswith("tmd-bayes run report: run THE PRIOR'S BOUND DECIDES: m_d")
    text, rep = _run_page(make_run(converged_draws()))
    assert rep.earned and first_words(text).startswith("tmd-bayes run report: run Converged")


@pytest.mark.slow
def test_run_report_of_a_bound_piled_run_says_the_prior_decides(tmp_path):
    from tmd_bayes.report import write_report

    index, rep = write_report(make_run(piled_draws()), tmp_path / "piled", dpi=30)
    assert rep.gate.converged and not rep.earned
    assert [b.param for b in rep.gate.bounds] == ["m_d"]
    head = first_words(index, 600)
    assert "THE PRIOR'S BOUND DECIDES" in head and "m_d" in head and "NOT CONVERGED" not in head


@pytest.mark.slow  # a whole page with its figures
def test_cli_report_prints_the_verdict(tmp_path, capsys):
    from tmd_bayes.cli import main

    run = tmp_path / "run.nc"
    make_run(unconverged_draws()).to_netcdf(run, engine="h5netcdf")
    assert main(["report", str(run), "--out", str(tmp_path / "rep"), "--dpi", "30"]) == 0
    out = capsys.readouterr().out
    assert "NOT CONVERGED" in out and re.search(r"--iterations \d+ --adapt", out)
    index = tmp_path / "rep" / "index.html"  # the whole page: the verdict before the contents and every figure
    head = first_words(index, 1000)
    assert head.startswith("tmd-bayes run report: run.nc NOT CONVERGED") and "not conclusions" in head
    assert re.search(r"--iterations \d+ --adapt", head)


# ------------------------------------------------------------------------------------------- paper page
@pytest.fixture(scope="module")
def paper_parts():
    from tmd_bayes.workflows.reproduce import ReproduceSettings, building

    model = load_model()
    return model, ReproduceSettings.quick_scale(model), building(model)


def _paper_page(paper_parts, adapt_draws):
    from tmd_bayes.report.html import Page
    from tmd_bayes.report.sections import analyse_run
    from tmd_bayes.workflows import paper_page as pp

    model, s, bd = paper_parts
    runs = {k: (idata, analyse_run(idata, model=model)) for k, idata in
            (("mh", make_run(unconverged_draws())), ("adapt", make_run(adapt_draws, extra_attrs={"adapt": 1})))}
    page = Page("tmd-bayes reproduce")
    pp._explain_adapt(page, runs["adapt"][1], runs["mh"][1], None, command="tmd-bayes reproduce --quick")
    pp.overview(page, model, s, {"max_diff": 1e-7}, bd, runs, {"x": 1.0}, 1.0)
    return page.render(), runs


def test_paper_page_states_no_posterior_from_unconverged_chains(paper_parts):
    text, runs = _paper_page(paper_parts, unconverged_draws(seed=5))
    head = first_words(text, 300)
    assert "NOT CONVERGED (adapted MH run)" in head
    n = runs["adapt"][1].gate.iterations_advised
    assert f"`tmd-bayes reproduce --quick --iterations {n}`" in body_text(text)  # adapt was on: no --adapt
    assert "--adapt`" not in body_text(text)
    t = body_text(text)
    assert "This is the posterior that the paper's model" not in t
    assert "The posterior of the converged" not in t
    assert "so this page states no posterior design" in t
    assert "it is not yet the posterior the paper's model implies" in t


def test_paper_page_flags_a_bound_decided_posterior(paper_parts):
    text, runs = _paper_page(paper_parts, piled_draws())
    head = first_words(text, 500)
    assert "THE PRIOR'S BOUND DECIDES" in head and "NOT CONVERGED" not in head
    assert "The posterior of the converged" not in body_text(text)


def test_paper_page_states_the_converged_posterior(paper_parts):
    text, runs = _paper_page(paper_parts, converged_draws())
    assert "NOT CONVERGED (adapted" not in text and "The posterior of the converged adapted MH run" in body_text(text)
    assert first_words(text).split(" reproduce ")[1].startswith("Overview")


# ------------------------------------------------------------------------------------------- robust page
def _robust_result(gates, *, suite_rms, ec_rms):
    """A RobustResult over 3 fake records in which the suite design's median RMS reduction is ``suite_rms``
    and the El Centro design's ``ec_rms`` (peak reductions 5 points lower)."""
    from tmd_bayes.design.robust import SuiteEvaluation
    from tmd_bayes.workflows.robust import RobustResult, RobustSettings

    designs = {"El Centro posterior": (0.05, 3.0, 0.2), "suite posterior": (0.04, 2.9, 0.2),
               "literature TMD": (0.03, 3.7, 0.2)}
    names = ["none", *designs]
    red = {"none": 0.0, "El Centro posterior": ec_rms, "suite posterior": suite_rms, "literature TMD": 0.1}
    base = np.array([0.10, 0.20, 0.30])
    rms = np.array([base * (1 - red[n]) for n in names])
    peak = np.array([2 * base * (1 - red[n] + 0.05 * (n != "none")) for n in names])
    recs = [SimpleNamespace(name=f"r{i}", meta={"earthquake": "q", "station": "s", "component": c}, dt=0.01, n=100)
            for i, c in enumerate("aab")]
    env = np.ones((len(names), 3, 2))
    ev = SuiteEvaluation(names, [None, *designs.values()], recs, peak, rms, env, env, np.ones((len(names), 3)))
    rng = np.random.default_rng(1)
    draws = {"El Centro": MU + SD * rng.normal(size=(500, 3)), "suite (3 records)": MU + SD * rng.normal(size=(500, 3))}
    ec = {n: (1.0, 1.0, 0.4, 0.3) for n in designs}
    ec["none"] = (1.0, 1.0, 0.0, 0.0)
    summ = az.summary(make_run(converged_draws()), round_to="none", hdi_prob=0.94)
    return RobustResult(RobustSettings(quick=True), "fake", 3, 300, [0.01], "mean", designs, ev, ec,
                        {"El Centro": summ, "suite": summ}, draws, {}, None, {"total": 1.0}, gates,
                        command="tmd-bayes robust --quick")


def _gate_of(x, **kw):
    idata = make_run(x, extra_attrs=kw)
    return check_run(idata)


def test_robust_page_with_unconverged_suite_chains():
    from tmd_bayes.workflows.robust import gate_lines, plain_words

    bad = _gate_of(unconverged_draws(), iterations=1200, adapt=1)
    res = _robust_result({"El Centro": _gate_of(converged_draws()), "suite": bad}, suite_rms=0.295, ec_rms=0.317)
    (line,) = gate_lines(res)
    assert line.startswith("NOT CONVERGED (suite posterior)")
    assert line.endswith(f"Run `tmd-bayes robust --quick --iterations {bad.iterations_advised}`.")
    words = " ".join(plain_words(res))
    assert "not conclusions" in words and "advantage" not in words and "negative" not in words
    # the comparison has the sign of the numbers: the El Centro design did better on the suite here
    assert "the El Centro design gives 2.2 percentage points more median RMS reduction than the suite design " \
           "(31.7 % against 29.5 %)" in words
    assert "should not do worse" in words and "unconverged chains" in words


@pytest.mark.slow  # the whole page with its figures
def test_robust_page_puts_the_verdict_first(tmp_path):
    from tmd_bayes.workflows.robust import write_page

    bad = _gate_of(unconverged_draws(), iterations=1200, adapt=1)
    res = _robust_result({"El Centro": _gate_of(converged_draws()), "suite": bad}, suite_rms=0.295, ec_rms=0.317)
    index = write_page(res, tmp_path, dpi=30)
    assert first_words(index, 200).startswith("tmd-bayes robust: a damper designed for 3 records (--quick scale) "
                                              "NOT CONVERGED (suite posterior)")
    res = _robust_result({"El Centro": _gate_of(converged_draws()), "suite": _gate_of(piled_draws())},
                         suite_rms=0.35, ec_rms=0.30)
    index = write_page(res, tmp_path, dpi=30)
    assert "THE PRIOR'S BOUND DECIDES (suite posterior)" in first_words(index, 200)


def test_robust_page_comparison_sign_follows_the_numbers_and_flags_bounds():
    from tmd_bayes.workflows.robust import gate_lines, plain_words

    good = _gate_of(converged_draws())
    res = _robust_result({"El Centro": good, "suite": good}, suite_rms=0.35, ec_rms=0.30)
    words = " ".join(plain_words(res))
    assert "So over the suite the suite design gives 5.0 percentage points more median RMS reduction than the El " \
           "Centro design (35.0 % against 30.0 %)" in words
    assert "not conclusions" not in words
    assert "the suite design's advantage is not bought with a heavier damper" in words  # lighter and better
    res = _robust_result({"El Centro": good, "suite": _gate_of(piled_draws())}, suite_rms=0.35, ec_rms=0.30)
    assert gate_lines(res)[0].startswith("THE PRIOR'S BOUND DECIDES (suite posterior)")
    assert "not conclusions" in " ".join(plain_words(res))


# ------------------------------------------------------------------------------------------- study page
STUDY_SAMPLER = "iterations = 300\nburn = 0.2\nchains = 2\nseed = 1\nadapt = true\n" + START_AND_STEPS


def _study(tmp_path, axes: str, iterations: int):
    from tmd_bayes.workflows.study import load_study, run_case, study_dataset

    write_small_model(tmp_path, small_model_text(STUDY_SAMPLER))
    (tmp_path / "s.toml").write_text(f'[study]\nmodel = "small.toml"\nseed = 3\nzip = true\n[study.set]\n'
                                     f'"sampler.iterations" = {iterations}\n[study.axes]\n{axes}\n')
    study = load_study(tmp_path / "s.toml")
    summaries = {c.id: run_case(c.id, study.model_text, study.model_path, c.overrides, study.sampler).summary
                 for c in study.cases}
    return study, study_dataset(study, summaries)


def test_study_cases_that_do_not_converge_are_marked_and_draw_no_trend(tmp_path):
    from tmd_bayes.report.study import gate_warnings, study_sentences

    study, ds = _study(tmp_path, '"building.floors" = [2, 3]', 300)
    assert list(ds["status"].values) == ["not converged"] * 2
    assert ds.attrs["n_converged"] == 0 and ds.attrs["model_path"] == "small.toml"
    assert not str(ds.attrs["study_path"]).startswith("/")
    (s,) = study_sentences(ds)
    assert "no trend can be read" in s and "tuning ratio" not in s
    (w,) = gate_warnings(ds)
    assert w.startswith("NOT CONVERGED: 2 case(s) fail the convergence gate")
    need = int(re.search(r'"sampler.iterations" = (\d+)', w).group(1))
    assert need > 300


@pytest.mark.slow  # the page's figures
def test_study_page_puts_the_verdict_first(tmp_path):
    from tmd_bayes.report.study import write_study_page

    study, ds = _study(tmp_path, '"building.floors" = [2, 3]', 300)
    (tmp_path / "page").mkdir()
    index = write_study_page(ds, tmp_path / "page")
    assert "NOT CONVERGED: 2 case(s) fail the convergence gate" in first_words(index, 300)


@pytest.mark.slow
def test_study_case_at_a_mass_budget_says_the_bound_decides(tmp_path):
    from tmd_bayes.report.study import design_limits, write_study_page

    # a mass budget: m_d uniform up to 2 % of the building; the misfit prefers more mass, so it piles at 0.02
    study, ds = _study(tmp_path, '"building.floors" = [3]\n"priors.m_d" = [{ family = "uniform", lower = 0.001, '
                                 'upper = 0.02 }]\n"sampler.initial" = [{ m_d = 0.015, k_d = 3.0, c_d = 0.12 }]',
                       3000)
    assert list(ds["prior_bound"].sel(param="m_d").values.ravel()) == ["upper"]
    (lim,) = design_limits(ds)
    assert "upper bound (the mass budget) limits the design" in lim
    (tmp_path / "page").mkdir()
    index = write_study_page(ds, tmp_path / "page")
    assert "THE PRIOR'S BOUND DECIDES" in first_words(index, 800)
    assert "What limits the design" in body_text(index)


# ------------------------------------------------------------------------------------------- tmd-bayes sample
def _small(tmp_path, iterations=400):
    sampler = f"iterations = {iterations}\nburn = 0.25\nchains = 2\nseed = 11\n" + START_AND_STEPS
    return write_small_model(tmp_path, small_model_text(sampler))


def test_sample_prints_the_verdict_before_the_numbers_and_what_to_run(tmp_path, capsys):
    from tmd_bayes.cli import main

    model = _small(tmp_path)
    assert main(["sample", str(model), "--processes", "1", "--no-progress", "--chains", "2"]) == 0
    out = capsys.readouterr().out
    assert out.index("NOT CONVERGED") < out.index("ess_bulk")
    # the line says what it speaks of, and all of that is below it (above it: only the sampling wall time)
    above, line = out[:out.index("NOT CONVERGED")], out[out.index("NOT CONVERGED"):].split("\n", 1)[0]
    assert "above" not in line and "The summary, the sampler statistics and the design below describe the draws" \
        in line
    assert [x for x in above.splitlines() if x.strip()][-1].startswith("sampling wall time")
    m = re.search(r"Run `tmd-bayes sample (\S+) --processes 1 --no-progress --chains 2 --iterations (\d+) --adapt`",
                  out)
    assert m and not m.group(1).startswith("/") and int(m.group(2)) > 400
    assert "--until-converged" in out


@pytest.mark.slow  # several sampling rounds
def test_until_converged_runs_longer_until_the_gate_passes_or_the_budget_ends(tmp_path, capsys):
    from tmd_bayes.cli import main

    model = _small(tmp_path, 400)
    run = tmp_path / "run.nc"
    assert main(["sample", str(model), "--processes", "1", "--no-progress", "--until-converged", "--budget", "30000",
                 "--out", str(run)]) == 0
    out = capsys.readouterr().out
    rounds = re.findall(r"running again with (.*)", out)
    assert rounds and "adapt = True" in rounds[0]
    idata = az.from_netcdf(str(run))
    g = check_run(idata)
    if g.converged:
        assert "convergence gate: passed" in out
    else:  # the budget ran out first, and it says so
        assert "the budget of 30,000 is used up" in out
    assert int(idata.posterior.attrs["iterations"]) <= 30000 and int(idata.posterior.attrs["adapt"]) == 1
    assert main(["sample", str(model), "--budget", "10"]) == 2
    assert "--budget applies to --until-converged" in capsys.readouterr().err


def test_nuts_settings_are_options_and_config_keys(tmp_path, capsys):
    from tmd_bayes.cli import main
    from tmd_bayes.config import ConfigError

    model = _small(tmp_path)
    for argv, msg in ((["--target-accept", "0.9"], "--target-accept applies to --sampler nuts or nutpie only"),
                      (["--sampler", "nuts", "--target-accept", "1.5"], "--target-accept 1.5: must be a number"),
                      (["--sampler", "nuts", "--max-treedepth", "0"], "--max-treedepth 0: must be an integer"),
                      (["--init", "adapt_full"], "--init adapt_full: a NUTS initialisation"),
                      (["--sampler", "nuts", "--init", "dispersed"], "--init dispersed: an MH start")):
        assert main(["sample", str(model), *argv]) == 2, argv
        assert msg in capsys.readouterr().err, argv
    bad = write_small_model(tmp_path, small_model_text("iterations = 10\n" + START_AND_STEPS)
                            + "\n[pymc]\ntarget_accept = 2\n", "bad.toml")
    with pytest.raises(ConfigError, match=r"\[pymc\] target_accept = 2: must be a number between 0 and 1"):
        load_model(bad)
    good = write_small_model(tmp_path, small_model_text("iterations = 10\n" + START_AND_STEPS)
                             + "\n[pymc]\ntarget_accept = 0.95\nmax_treedepth = 6\ninit = \"adapt_diag\"\n", "g.toml")
    assert load_model(good).extra["pymc"] == {"draws": 1000, "tune": 1000, "target_accept": 0.95,
                                              "max_treedepth": 6, "init": "adapt_diag"}


@pytest.mark.slow  # a real (tiny) NUTS run
def test_nuts_run_uses_and_records_its_settings(tmp_path):
    from tmd_bayes.inference.pymc_run import sample_pymc
    from tmd_bayes.inference.suite import likelihood_for

    model = load_model(_small(tmp_path))
    idata = sample_pymc(model, sampler="nuts", chains=1, draws=20, tune=20, seed=1, cores=1, progress=False,
                        likelihood=likelihood_for(model), target_accept=0.95, max_treedepth=4)
    a = idata.posterior.attrs
    assert a["target_accept"] == 0.95 and a["max_treedepth"] == 4
    assert int(np.max(idata.sample_stats["tree_depth"].values)) <= 4


def test_reproduce_says_first_that_it_replaces_the_committed_report(tmp_path, monkeypatch, capsys):
    """The quick start's `tmd-bayes reproduce` writes reports/paper/ (as the README says); where a report is there
    already (the committed one, in a clone) it says so before any work, and how to keep it."""
    from tmd_bayes.cli import main
    from tmd_bayes.fileio import REPORT_MARKER
    from tmd_bayes.workflows import reproduce as rp

    monkeypatch.chdir(tmp_path)
    folder = tmp_path / "reports" / "paper"
    folder.mkdir(parents=True)
    for name in ("index.html", "results.csv", REPORT_MARKER):
        (folder / name).write_text("x")
    monkeypatch.setattr(rp, "reproduce", lambda *a, **k: folder / "index.html")
    assert main(["reproduce", "--quick", "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert "note: writing reports/paper/, which replaces the 2 files of the report there" in err
    assert "give --out DIR to write elsewhere" in err
    assert main(["reproduce", "--quick", "--no-progress", "--out", str(tmp_path / "mine")]) == 0
    assert "note: writing" not in capsys.readouterr().err


# ------------------------------------------------------------------------------------------- committed reports
def test_no_committed_report_file_holds_an_absolute_path():
    """Every file under reports/ that git tracks (HTML, CSV, netCDF attributes alike) is free of this machine's
    paths and of any absolute POSIX home / work / temp path, so a clone elsewhere shows nothing stale."""
    import subprocess

    from tmd_bayes.report.html import REPO_ROOT

    try:
        files = subprocess.run(["git", "ls-files", "reports"], cwd=REPO_ROOT, capture_output=True, text=True,
                               check=True).stdout.split()
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    assert files, "no committed reports"
    pattern = re.compile(rb"(?<![A-Za-z0-9_.])/(?:work|home|tmp|Users|root|var/folders|mnt)/[A-Za-z0-9_.-]+")
    bad = {}
    for f in files:
        if f.endswith(".png"):
            continue
        data = (REPO_ROOT / f).read_bytes()
        hits = set(pattern.findall(data))
        if str(REPO_ROOT).encode() in data:
            hits.add(str(REPO_ROOT).encode())
        if hits:
            bad[f] = sorted(h.decode(errors="replace") for h in hits)[:3]
    assert not bad, bad


def test_study_sentences_show_r_hat_to_the_gates_precision():
    """R-hat is read against 1.01: the trend sentence gives three decimals (not "1 → 1"), equal to the data."""
    import xarray as xr

    from tmd_bayes.report.study import study_sentences

    ds = xr.load_dataset(Path(__file__).resolve().parents[1] / "reports" / "heights" / "study.nc")
    (s,) = study_sentences(ds)
    shown = re.search(r"max R-hat ([0-9. →]+)", s).group(1).rstrip(". ").split(" → ")
    want = [f"{v:.3f}" for v in ds["r_hat"].max("param").values.ravel() if np.isfinite(v)]
    assert shown == want and all(len(v) == 5 for v in shown)


def test_a_passed_gate_names_the_tail_ess_warnings_it_leaves(capsys):
    """`sample`'s verdict line: a run that passes the gate (R-hat, bulk ESS) but has a tail ESS below 400 says so
    (the warning is not silently dropped), and a clean run says nothing more."""
    import types

    import pandas as pd

    from tmd_bayes.commands.sample import gate_left, print_gate

    df = pd.DataFrame({"r_hat": [1.002, 1.001, 1.003], "ess_bulk": [900.0, 1000.0, 800.0],
                       "ess_tail": [700.0, 900.0, 288.0]}, index=["m_d", "k_d", "c_d"])
    passed = types.SimpleNamespace(earned=True)
    assert gate_left(passed, df) == ("tail ESS of c_d",)
    print_gate(passed, "tmd-bayes sample", gate_left(passed, df))
    line = capsys.readouterr().out
    assert line.startswith("convergence gate: passed") and "warnings left: tail ESS of c_d" in line
    clean = df.assign(ess_tail=[700.0, 900.0, 500.0])
    assert gate_left(passed, clean) == ()
    print_gate(passed, "tmd-bayes sample", gate_left(passed, clean))
    assert "warnings left" not in capsys.readouterr().out
    assert gate_left(types.SimpleNamespace(earned=False), df) == ()  # a failed gate's own verdict speaks
