"""Run report (issue 5): files, PNGs, summary.csv == arviz.summary, warnings, numbers in the tables."""

from __future__ import annotations

import re
import struct
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

with warnings.catch_warnings():
    warnings.simplefilter("ignore", FutureWarning)
    import arviz as az

from tmd_bayes.cli import main
from tmd_bayes.config import PARAM_NAMES, PARAM_UNITS, load_model
from tmd_bayes.report import compute, write_report
from tmd_bayes.fileio import REPORT_MARKER, atomic_dir
from tmd_bayes.report.html import Page

SEED = 20230501
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
MU = np.array([0.045, 2.8, 0.21])  # a plausible posterior centre, θ in paper units
SD = np.array([0.01, 0.5, 0.04])


def make_run(x, *, seed=SEED, lp=None, accepted=None, status=None, sampler="mh", extra_attrs=None):
    """InferenceData in the shared run-file layout from draws x (chain, draw, 3)."""
    model = load_model()
    nc, nd, _ = x.shape
    rng = np.random.default_rng(seed)
    if lp is None:
        lp = -0.5 * (((x - MU) / SD) ** 2).sum(-1)
    ss = dict(accepted=rng.random((nc, nd)) < 0.3 if accepted is None else accepted,
              lp_data=lp, log_prior=np.zeros_like(lp), lp=lp,
              status=np.zeros((nc, nd), np.int8) if status is None else status)
    attrs = dict(model_toml=model.text, model_path=model.path, seed=seed, sampler=sampler,
                 tmd_bayes_version="test", record_name="elcentro", record_sha256="0" * 64, iterations=nd,
                 burn=0.0, thin=1, chains=nc, n_unstable=2, n_nonfinite=0, n_out_of_support=5,
                 created="2026-01-01T00:00:00")
    attrs.update(extra_attrs or {})
    idata = az.from_dict(posterior={p: x[..., i] for i, p in enumerate(PARAM_NAMES)}, sample_stats=ss, attrs=attrs)
    for p in PARAM_NAMES:
        idata.posterior[p].attrs["units"] = PARAM_UNITS[p]
    return idata


def converged_draws(chains=2, draws=2000, seed=SEED):
    """Independent Gaussian draws: every chain samples the same distribution."""
    rng = np.random.default_rng(seed)
    return MU + SD * rng.normal(size=(chains, draws, 3))


def unconverged_draws(chains=2, draws=150, seed=SEED):
    """Slow random walks started far apart (chain 0 near the prior's low end, chain 1 high): not mixed."""
    rng = np.random.default_rng(seed)
    starts = np.array([[0.01, 1.0, 0.05], [0.09, 6.0, 0.4]])[:chains]
    steps = 0.02 * SD * rng.normal(size=(chains, draws, 3))
    return starts[:, None, :] + np.cumsum(steps, axis=1)


@pytest.fixture(scope="module")
def converged_report(tmp_path_factory):
    """One run file + its report through the CLI (shared by the file checks below)."""
    d = tmp_path_factory.mktemp("conv")
    run = d / "run.nc"
    make_run(converged_draws()).to_netcdf(run, engine="h5netcdf")
    rc = main(["report", str(run), "--out", str(d / "rep"), "--dpi", "50"])
    assert rc == 0
    return run, d / "rep"


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE, f"{path.name} is not a PNG"
    assert data[12:16] == b"IHDR"
    w, h = struct.unpack(">II", data[16:24])
    return w, h


def images_of(index: Path) -> list[str]:
    return re.findall(r'<img src="([^"]+)"', index.read_text(encoding="utf-8"))


def test_report_writes_every_file_it_lists(converged_report):
    run, out = converged_report
    index = out / "index.html"
    assert index.is_file()
    for name in ("summary.csv", "designs.csv", "trace.png", "rank.png", "pair.png", "marginals.png",
                 "modebin.png", "response.png", "envelopes.png"):
        assert (out / name).is_file(), name
    imgs = images_of(index)
    assert len(imgs) == 7
    for src in imgs:
        p = out / src
        assert p.is_file(), src
        w, h = _png_size(p)
        assert w > 100 and h > 100 and p.stat().st_size > 2000
    # nothing but what the report lists, and no temporary folder left beside it
    assert sorted(x.name for x in out.iterdir()) == sorted(["index.html", "summary.csv", "designs.csv",
                                                            REPORT_MARKER] + imgs)
    assert [x.name for x in out.parent.iterdir() if x.name.startswith(".")] == []


def test_summary_csv_equals_arviz_summary(converged_report):
    run, out = converged_report
    got = pd.read_csv(out / "summary.csv", index_col=0)
    ref = az.summary(az.from_netcdf(run, engine="h5netcdf"), round_to="none")
    assert list(got.index) == list(PARAM_NAMES) == list(ref.index)
    assert list(got.columns) == ["mean", "sd", "hdi_3%", "hdi_97%", "mcse_mean", "mcse_sd", "ess_bulk",
                                 "ess_tail", "r_hat"] == list(ref.columns)
    np.testing.assert_allclose(got.to_numpy(), ref.to_numpy(), rtol=1e-14, atol=0)


def test_html_holds_the_required_sections(converged_report):
    _, out = converged_report
    text = (out / "index.html").read_text(encoding="utf-8")
    for needle in ("hdi_3%", "ess_bulk", "r_hat", "acceptance rate per chain", "RK4 unstable evaluations",
                   "out of support evaluations", "No convergence warnings", "mode bin", "posterior mean",
                   "max-lp draw", "HDI low", "literature TMD", "no TMD", "peak red.", "misfit J", "record_sha256",
                   "[priors.k_d]", "tmd-bayes", "arviz"):
        assert needle in text, needle
    assert "Warning:" not in text
    assert "show()" not in text


def test_status_counts_come_from_attrs_and_sample_stats(tmp_path):
    x = converged_draws(draws=400)
    status = np.zeros(x.shape[:2], np.int8)
    status[0, :7] = 2  # 7 RK4-unstable proposals among the stored draws
    status[1, :3] = 1
    d = compute.sampler_diagnostics(make_run(x, status=status, accepted=np.ones(x.shape[:2], bool)))
    assert d.status_stored == {"RK4 unstable": 7, "non-finite response": 0, "out of support": 3}
    assert d.status_all == {"RK4 unstable": 2, "non-finite response": 0, "out of support": 5}
    assert d.acceptance == (1.0, 1.0)
    assert d.divergences is None and d.step_size is None


def test_nuts_stats_divergences_and_step_size():
    x = converged_draws(draws=300)
    idata = make_run(x, sampler="nuts")
    div = np.zeros(x.shape[:2], bool)
    div[1, [3, 50, 70]] = True
    idata.sample_stats["diverging"] = (("chain", "draw"), div)
    idata.sample_stats["step_size"] = (("chain", "draw"), np.tile([[0.3], [0.5]], (1, x.shape[1])))
    idata.sample_stats["tree_depth"] = (("chain", "draw"), np.full(x.shape[:2], 3))
    idata.sample_stats["acceptance_rate"] = (("chain", "draw"), np.full(x.shape[:2], 0.8))
    d = compute.sampler_diagnostics(idata)
    assert d.divergences == 3
    assert d.step_size == pytest.approx((0.3, 0.5))
    assert d.nuts == {"mean acceptance probability (NUTS)": pytest.approx(0.8), "mean tree depth": 3.0}
    w = compute.convergence_warnings(compute.summary_table(idata), d)
    assert any("3 divergent transitions" in s for s in w)


def test_warnings_for_unconverged_run_not_for_converged(tmp_path):
    bad = make_run(unconverged_draws())
    good = make_run(converged_draws())
    wb = compute.convergence_warnings(compute.summary_table(bad))
    wg = compute.convergence_warnings(compute.summary_table(good))
    assert wg == []
    assert {p for p in PARAM_NAMES if any(s.startswith(f"{p}: R-hat") for s in wb)} == set(PARAM_NAMES)
    assert any("effective sample size" in s for s in wb)
    # and on the page
    index, rep = write_report(bad, tmp_path / "bad", dpi=40)
    text = index.read_text(encoding="utf-8")
    assert text.count('class="warn"') == len(rep.warnings) + 1 and len(rep.warnings) >= 3  # + the gate's banner
    assert "have not converged" in text and "No convergence warnings" not in text
    assert text.index("NOT CONVERGED") < text.index("Convergence</h")  # the gate's verdict comes first


def test_single_chain_rhat_is_a_warning():
    w = compute.convergence_warnings(compute.summary_table(make_run(converged_draws(chains=1))))
    assert any("R-hat could not be computed" in s for s in w)


def test_point_estimates_match_independent_computation():
    x = converged_draws(draws=1500)
    lp = -np.abs(x[..., 1] - 3.0)  # the max-lp draw is the one with k_d closest to 3.0
    idata = make_run(x, lp=lp)
    pe = compute.point_estimates(idata, bins=10)
    flat = x.reshape(-1, 3)
    np.testing.assert_allclose(pe.mean, flat.mean(0), rtol=1e-12)
    np.testing.assert_array_equal(pe.max_lp, flat[np.argmin(np.abs(flat[:, 1] - 3.0))])
    hdi = az.hdi(idata, hdi_prob=0.94)
    for i, p in enumerate(PARAM_NAMES):
        assert pe.hdi_low[i] == pytest.approx(float(hdi[p][0]))
        assert pe.hdi_high[i] == pytest.approx(float(hdi[p][1]))
    counts, edges = np.histogramdd(flat, bins=10)
    assert pe.mode_count == counts.max()
    assert all(abs(pe.mode_bin[i] - MU[i]) < 2 * (edges[i][1] - edges[i][0]) for i in range(3))


def test_response_table_reductions_against_simulate():
    from tmd_bayes.physics.simulate import simulate

    model = load_model()
    rec = model.record().segment(8.0)
    rows = compute.response_table(model, {"literature TMD": "reference", "x": (0.04, 3.0, 0.2)}, record=rec)
    assert [r.name for r in rows] == ["no TMD", "literature TMD", "x"]
    base = simulate(model.building, None, rec)
    ref = simulate(model.building, model.tmd("reference"), rec)
    assert rows[0].peak == pytest.approx(base.peak(), rel=1e-12)
    assert rows[1].rms == pytest.approx(ref.rms(), rel=1e-12)
    assert rows[1].misfit == pytest.approx(np.sum(ref.top_disp ** 2) / (2 * 0.2 ** 2), rel=1e-12)
    assert rows[1].peak_reduction == pytest.approx(1 - ref.peak() / base.peak(), rel=1e-12)
    assert np.isnan(rows[0].peak_reduction)


def test_prior_curves_are_the_model_priors():
    from scipy import stats

    model = load_model()
    curves = compute.prior_curves(model, {"m_d": (0, 0.3), "k_d": (0, 12), "c_d": (0, 0.8)}, n=4001)
    for name, (mu, sd) in {"m_d": (0.05, 0.03), "k_d": (3.7, 1.5), "c_d": (0.197, 0.10)}.items():
        x, pdf = curves[name]
        ref = stats.truncnorm(-mu / sd, np.inf, loc=mu, scale=sd).pdf(x)
        np.testing.assert_allclose(pdf, ref, rtol=1e-9, atol=1e-12)
        assert np.trapezoid(pdf, x) == pytest.approx(1.0, abs=1e-4)


def test_model_from_run_uses_stored_text_when_file_changed(tmp_path):
    model = load_model()
    text = model.text.replace("sigma_m = 0.2", "sigma_m = 0.35")
    idata = make_run(converged_draws(draws=50), extra_attrs=dict(model_toml=text,
                                                                 model_path=str(tmp_path / "gone.toml")))
    m = compute.model_from_run(idata)
    assert m.sigma == 0.35 and m.record().n == model.record().n


def test_page_escapes_text():
    page = Page("a <b> & 'c'")
    page.para("<script>alert(1)</script>")
    page.table(["<h>"], [["<td>"]])
    page.pre("x < y && z")
    page.figure('we"ird.png', "<cap>")
    html = page.render()
    assert "<script>" not in html and "&lt;script&gt;" in html
    assert "&lt;h&gt;" in html and "&lt;td&gt;" in html and "x &lt; y &amp;&amp; z" in html
    assert 'src="we&quot;ird.png"' in html and page.images == ['we"ird.png']


def test_atomic_dir_leaves_target_untouched_on_failure(tmp_path):
    target = tmp_path / "rep"
    target.mkdir()
    (target / "old.txt").write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_dir(target) as tmp:
            (tmp / "index.html").write_text("half")
            raise RuntimeError("boom")
    assert [p.name for p in tmp_path.iterdir()] == ["rep"]
    assert [p.name for p in target.iterdir()] == ["old.txt"]
    with atomic_dir(target) as tmp:
        (tmp / "index.html").write_text("new")
    assert sorted(p.name for p in target.iterdir()) == [REPORT_MARKER, "index.html"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rep"]


def test_cli_errors_are_one_line(tmp_path, capsys):
    assert main(["report", str(tmp_path / "missing.nc")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tmd-bayes report: error: ") and "missing.nc" in err and err.count("\n") == 1
    bogus = tmp_path / "bogus.nc"
    bogus.write_text("not netcdf")
    assert main(["report", str(bogus)]) == 2
    assert "bogus.nc" in capsys.readouterr().err
    run = tmp_path / "run.nc"
    make_run(converged_draws(draws=50)).to_netcdf(run, engine="h5netcdf")
    (tmp_path / "afile").write_text("x")
    assert main(["report", str(run), "--out", str(tmp_path / "afile")]) == 2
    assert "--out" in capsys.readouterr().err
    assert main(["report", str(run), "--out", str(tmp_path / "no" / "such")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_grid_option_is_checked(tmp_path, capsys):
    assert main(["report", str(tmp_path / "x.nc"), "--grid", "2"]) == 2
    assert "--grid 2" in capsys.readouterr().err


def test_default_out_dir_is_beside_the_run(tmp_path):
    from tmd_bayes.report import default_out_dir

    assert default_out_dir(tmp_path / "r1.nc") == tmp_path / "r1_report"


# --------------------------------------------------------------------------- real runs of the MH sampler
@pytest.fixture(scope="module")
def segment():
    """The paper's model with the likelihood on the first 4 s of the record (cheap)."""
    from tmd_bayes.inference.likelihood import Likelihood

    model = load_model()
    lk = Likelihood(model.building, model.record().segment(4.0), model.sigma, model.tmd_floor, model.substeps)
    return model, lk


def test_report_of_a_small_mh_run(tmp_path, segment, capsys):
    from tmd_bayes.inference.mh import sample_mh
    from tmd_bayes.inference.runfile import save_run

    model, lk = segment
    idata = sample_mh(model, likelihood=lk, chains=2, iterations=600, burn=0.2, seed=SEED, adapt=True,
                      processes=1, progress=False)
    run = tmp_path / "small.nc"
    save_run(idata, run)
    assert main(["report", str(run), "--dpi", "40", "--grid", "8"]) == 0
    assert "grid posterior means: m_d = " in capsys.readouterr().out
    out = tmp_path / "small_report"
    index = out / "index.html"
    for src in images_of(index):
        _png_size(out / src)
    got = pd.read_csv(out / "summary.csv", index_col=0)
    ref = az.summary(az.from_netcdf(run), var_names=list(PARAM_NAMES), round_to="none")
    np.testing.assert_allclose(got.to_numpy(), ref.to_numpy(), rtol=1e-14)
    text = index.read_text(encoding="utf-8")
    acc = idata.sample_stats["accepted"].values.mean(axis=1)
    assert f"{acc[0]:.3f}, {acc[1]:.3f}" in text  # acceptance rate per chain, from the stored draws
    assert "Dashed: the grid posterior" in text


def test_real_mh_chains_started_far_apart_get_warnings(segment):
    from tmd_bayes.inference.mh import MHSettings, run_attrs, run_chain
    from tmd_bayes.inference.priors import JointPrior
    from tmd_bayes.inference.runfile import to_inference_data

    model, lk = segment
    prior = JointPrior.from_config(model.priors)
    settings = MHSettings(iterations=300, burn=0.0, step=(0.005,) * 3)
    starts = [(0.01, 1.0, 0.05), (0.12, 8.0, 0.5)]
    chains = [run_chain(lk.evaluate, prior, x0, settings, np.random.default_rng(SEED + i))
              for i, x0 in enumerate(starts)]
    attrs = run_attrs(model, lk, prior, settings, SEED, 2, starts[0], chains)
    idata = to_inference_data(chains, attrs)
    w = compute.convergence_warnings(compute.summary_table(idata))
    assert {s.split(":")[0] for s in w} == set(PARAM_NAMES)
    assert all("have not converged" in s for s in w)


def test_interrupted_run_with_draws_is_reported_with_a_warning(tmp_path):
    run = tmp_path / "part.nc"
    make_run(converged_draws(draws=300), extra_attrs=dict(complete=0, iterations_done=[1300, 1300])).to_netcdf(
        run, engine="h5netcdf")
    assert main(["report", str(run), "--out", str(tmp_path / "rep"), "--dpi", "40"]) == 0
    html = (tmp_path / "rep" / "index.html").read_text()
    assert "This run was interrupted after 1300/1300 iterations (per chain)" in html


def test_interrupted_run_without_draws_is_a_one_line_error(tmp_path, capsys):
    run = tmp_path / "burn.nc"
    make_run(converged_draws(draws=1), extra_attrs=dict(complete=0, iterations_done=[40, 0])).to_netcdf(
        run, engine="h5netcdf")
    out = tmp_path / "rep"
    assert main(["report", str(run), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "fewer than 2 kept draws (interrupted after 40/0 iterations per chain, during burn-in)" in err
    assert err.count("\n") == 1 and not out.exists()


def test_report_shows_drift_acceleration_and_stroke_per_design(converged_report):
    """designs.csv and the page hold each design's peak drift, floor acceleration, base shear and stroke,
    equal to the simulated response's."""
    import csv

    from tmd_bayes.physics.simulate import simulate
    from tmd_bayes.report.compute import model_from_run
    from tmd_bayes.inference.runfile import load_run

    run, out = converged_report
    model = model_from_run(load_run(run))
    with open(out / "designs.csv") as fh:
        rows = {r["design"]: r for r in csv.DictReader(fh)}
    checked = 0
    for name, r in rows.items():
        if not r["k_d_MN_per_m"] or name.startswith("hdi"):
            continue
        theta = tuple(float(r[k]) for k in ("m_d", "k_d_MN_per_m", "c_d_MNs_per_m"))
        res = simulate(model.building, model.tmd(theta), model.record(), method=model.method)
        assert float(r["peak_stroke_m"]) == pytest.approx(res.summary("stroke").peak, rel=1e-8)
        assert float(r["peak_drift_m"]) == pytest.approx(res.summary("drift").peak, rel=1e-8)
        assert r["peak_drift_story"] == res.summary("drift").peak_at
        assert float(r["peak_acceleration_m_per_s2"]) == pytest.approx(res.summary("acceleration").peak, rel=1e-8)
        assert float(r["peak_base_shear_N"]) == pytest.approx(res.summary("base_shear").peak, rel=1e-8)
        checked += 1
    assert checked >= 2
    html = (out / "index.html").read_text()
    assert "peak stroke [m]" in html and "peak floor acc." in html and "envelopes.png" in html


def test_reports_hold_no_absolute_paths_of_the_machine(tmp_path, capsys):
    """A run whose model lives in a temporary folder: its report names the model file by its name alone and
    holds neither that folder nor the repository's absolute path."""
    from small_model import START_AND_STEPS, small_model_text, write_small_model

    from tmd_bayes.report.html import REPO_ROOT

    model = write_small_model(tmp_path, small_model_text("iterations = 600\nburn = 0.2\nchains = 2\nseed = 3\n"
                                                         + START_AND_STEPS))
    run = tmp_path / "run.nc"
    assert main(["sample", str(model), "--out", str(run), "--no-progress", "--processes", "1"]) == 0
    assert main(["report", str(run), "--dpi", "30"]) == 0
    capsys.readouterr()
    text = (tmp_path / "run_report" / "index.html").read_text(encoding="utf-8")
    assert "small.toml" in text
    for absolute in (str(tmp_path), str(tmp_path.resolve()), str(REPO_ROOT), "/tmp/"):
        assert absolute not in text, absolute


# ------------------------------------------------------------------ what a reader of a report trips on (issue 17)
def test_ordinals_in_titles():
    from tmd_bayes.report.figures import ordinal

    assert [ordinal(n) for n in (1, 2, 3, 4, 11, 12, 13, 21, 22, 23, 101, 111, 112)] == [
        "1st", "2nd", "3rd", "4th", "11th", "12th", "13th", "21st", "22nd", "23rd", "101st", "111th", "112th"]


def test_trace_panels_have_units_a_chain_legend_and_ordinal_titles():
    import matplotlib.pyplot as plt

    from tmd_bayes.report.figures import trace_figure

    fig = trace_figure(make_run(converged_draws(chains=3, draws=300)), max_points=150)  # every 2nd draw drawn
    axes = np.array(fig.axes[:6]).reshape(3, 2)
    for (dens, trace), p in zip(axes, PARAM_NAMES):
        unit = {"m_d": "[-]", "k_d": "[MN/m]", "c_d": "[MN·s/m]"}[p]
        assert unit in dens.get_xlabel() and unit in trace.get_ylabel()
        assert trace.get_title() == f"{p}: trace (every 2nd draw)"
    leg = axes[0, 1].get_legend()
    assert leg is not None and [t.get_text() for t in leg.get_texts()] == ["chain 0", "chain 1", "chain 2"]
    plt.close(fig)


def test_marginals_show_the_whole_grid_curve():
    from tmd_bayes.report.figures import cover_curves, plot_limits

    x = converged_draws().reshape(-1, 3)
    lim = plot_limits(x)
    gx = np.linspace(0.0, 10.0, 401)  # a grid marginal for k_d much wider than the draws
    gpdf = np.exp(-0.5 * ((gx - 5.0) / 1.5) ** 2)
    out = cover_curves(lim, {"k_d": (gx, gpdf)})
    visible = gx[gpdf >= 1e-3 * gpdf.max()]
    assert out["k_d"][0] <= visible.min() and out["k_d"][1] >= visible.max()
    assert out["m_d"] == lim["m_d"] and out["c_d"] == lim["c_d"]


def test_advice_in_warnings_fits_the_sampler():
    x = unconverged_draws()
    for sampler, want, never in (("mh", "tune the proposal steps", "--tune"),
                                 ("nuts", "tune longer (--tune)", "proposal steps"),
                                 ("demetropolisz", "tune longer (--tune)", "proposal steps")):
        idata = make_run(x, sampler=sampler)
        w = " ".join(compute.convergence_warnings(compute.summary_table(idata), compute.sampler_diagnostics(idata)))
        assert want in w and never not in w, (sampler, w)


def test_modebin_picture_is_drawn_readably_whatever_dpi(tmp_path):
    from tmd_bayes.report.figures import MODEBIN_MIN_DPI

    index, rep = write_report(make_run(converged_draws(draws=400)), tmp_path / "rep", dpi=40)
    data = (tmp_path / "rep" / "modebin.png").read_bytes()
    w, h = struct.unpack(">II", data[16:24])
    assert w >= 8 * MODEBIN_MIN_DPI and h >= 6 * MODEBIN_MIN_DPI
    trace = (tmp_path / "rep" / "trace.png").read_bytes()
    assert struct.unpack(">II", trace[16:24])[0] < w  # the others keep the asked resolution


def test_response_section_keeps_the_papers_design_for_any_priors(tmp_path):
    """A model with non-default priors and no [tmd.paper] case: the response section still has the paper's
    design beside no TMD and the run's pick."""
    from small_model import small_model_text, write_small_model

    from tmd_bayes.report.sections import analyse_run

    priors = ('[priors.m_d]\nfamily = "uniform"\nlower = 0.01\nupper = 0.1\n[priors.k_d]\nfamily = "lognormal"\n'
              'mu = 1.3\nsigma = 0.5\n[priors.c_d]\nfamily = "gamma"\nalpha = 4.0\nbeta = 20.0\n')
    model = load_model(write_small_model(tmp_path, small_model_text("iterations = 100\n", priors=priors)))
    assert "paper" not in model.cases
    rep = analyse_run(make_run(converged_draws(draws=300)), model=model)
    rows = {r.name: r for r in rep.responses}
    assert rows["paper"].theta == compute.PAPER_DESIGN and rows["paper"].stable
    assert {"no TMD", "mode bin", "paper"} <= set(rows)
