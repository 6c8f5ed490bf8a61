"""The paper page's words follow the warnings it shows: a run that passes the convergence gate (R-hat, bulk ESS,
prior bounds) but has a tail ESS below 400 is not called free of convergence warnings anywhere on the page."""

from __future__ import annotations


from test_gate import body_text, paper_parts  # noqa: F401  (the fixture)
from test_report import converged_draws, make_run

from tmd_bayes.report import compute
from tmd_bayes.report.html import Page
from tmd_bayes.report.sections import analyse_run, gate_banner


def _tail_short(model):
    """A converged run whose summary's c_d tail ESS is set to 288 (< 400), its warnings recomputed from it: the
    gate (R-hat and bulk ESS only) still passes."""
    rep = analyse_run(make_run(converged_draws()), model=model)
    assert rep.earned and not rep.warnings
    rep.summary.loc["c_d", "ess_tail"] = 288.0
    rep.warnings = compute.convergence_warnings(rep.summary, rep.diagnostics)
    assert len(rep.warnings) == 1 and "tail effective sample size = 288 < 400" in rep.warnings[0]
    assert rep.earned  # the gate itself is unchanged
    return rep


def test_warning_topics_name_each_kind_and_parameter():
    rep = analyse_run(make_run(converged_draws()))
    s = rep.summary.copy()
    assert compute.warning_topics(s) == []
    s.loc["c_d", "ess_tail"] = 288.0
    s.loc["k_d", "ess_tail"] = 100.0
    s.loc["k_d", "r_hat"] = 1.02
    assert compute.warning_topics(s) == ["R-hat of k_d", "tail ESS of k_d, c_d"]


def test_page_text_follows_a_tail_ess_warning(paper_parts):  # noqa: F811
    from tmd_bayes.workflows import paper_page as pp

    model, s, bd = paper_parts
    rep = _tail_short(model)
    assert rep.warning_note() == "1 warning: tail ESS of c_d"
    assert rep.verdict() == "converged (gate passed; 1 warning: tail ESS of c_d)"
    idata = make_run(converged_draws())
    page = Page("tmd-bayes reproduce")
    grid = {"means": [float(rep.summary.loc[n, "mean"]) for n in ("m_d", "k_d", "c_d")]}
    pp._vs_grid(page, rep, grid)
    gate_banner(page, rep)
    for w in rep.warnings:
        page.warning("Warning: " + w)
    pp.overview(page, model, s, {"max_diff": 1e-7}, bd, {"pymc": (idata, rep)}, {"x": 1.0}, 1.0)
    t = " ".join(body_text(page.render()).split())
    assert "no convergence warnings" not in t.lower()
    assert "may be read as results." not in t  # the unqualified sentence of a run without warnings
    assert "with 1 warning: tail ESS of c_d" in t
    assert "converged (gate passed; 1 warning: tail ESS of c_d); see section 7" in t


def test_page_text_without_warnings_is_unchanged(paper_parts):  # noqa: F811
    from tmd_bayes.workflows import paper_page as pp

    model, s, bd = paper_parts
    rep = analyse_run(make_run(converged_draws()), model=model)
    page = Page("tmd-bayes reproduce")
    pp._vs_grid(page, rep, {"means": [float(rep.summary.loc[n, "mean"]) for n in ("m_d", "k_d", "c_d")]})
    gate_banner(page, rep)
    pp.overview(page, model, s, {"max_diff": 1e-7}, bd, {"pymc": (make_run(converged_draws()), rep)}, {"x": 1.0},
                1.0)
    t = " ".join(body_text(page.render()).split())
    assert "the run has no convergence warnings" in t and "the numbers below may be read as results." in t
    assert "converged; see section 7" in t
