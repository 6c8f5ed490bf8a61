"""The calibration report (``tmd-bayes calibrate-report RUN.nc``): the page and its four figures, the convergence
verdict first, the weaker-story sentence only when earned, the predictive bands' coverage, and the refusals.

Converged and unconverged runs are constructed from independent draws (so the convergence stored by
``to_idata`` is computed, not asserted); one short MH run goes through both commands."""

import re

import numpy as np
import pytest

from tmd_bayes.cli import main
from tmd_bayes.config import load_model_text
from tmd_bayes.inference.calibrate_run import to_idata
from tmd_bayes.inference.calibration import CalibrationLikelihood, simulate_measurement, write_calibration_csv
from tmd_bayes.inference.runfile import save_run
from tmd_bayes.physics.records import named_record
from tmd_bayes.report.calibration import (FIGURES, conclusion, predictive_draws, verdict, weakest_story,
                                         write_calibration_report)

MODEL = """
[building]
floors = 3
floor_mass_t = 360.0
story_stiffness_MN_per_m = 650.0
story_damping_MNs_per_m = 6.2

[simulation]
method = "rk4"

[structure.stiffness_scale]
family = "lognormal"
mu = 0.0
sigma = 0.2
per_story = true

[structure.damping_scale]
family = "lognormal"
mu = 0.0
sigma = 0.5

[calibration.noise_sigma_m_per_s2]
family = "halfnormal"
sigma = 1.0

[sampler]
iterations = 200
burn = 0.5
thin = 1
chains = 2
seed = 3
"""

TRUTH = np.array([1.0, 0.7, 1.0, 1.0])  # stories 1..3, damping
FLOORS = (1, 3)
NOISE = 0.05


@pytest.fixture(scope="module")
def setup():
    m = load_model_text(MODEL, "m.toml")
    sp = m.extra["structure"]
    data = simulate_measurement(sp, TRUTH, named_record("elcentro").segment(2.0), FLOORS, NOISE,
                                np.random.default_rng(5))
    lik = CalibrationLikelihood(sp, data, "rk4", 1)
    sig = NOISE * np.sqrt(np.mean(lik.predict(TRUTH)[0] ** 2, axis=0))  # the true σ per channel
    return m, data, lik, sig


def _run(setup, *, sd, shift=0.0, centre=TRUTH, chains=4, draws=500, seed=0):
    """A run of independent normal draws around (centre, true σ); chain c shifted by c·shift."""
    m, _, lik, sig = setup
    rng = np.random.default_rng(seed)
    mu = np.concatenate([centre, sig])
    scale = np.concatenate([np.full(centre.size, sd), 0.01 * sig])
    x = mu + scale * rng.standard_normal((chains, draws, mu.size))
    x[..., : centre.size] += shift * np.arange(chains)[:, None, None]
    stats = {"lp": np.zeros((chains, draws))}
    return to_idata(lik, x, stats, dict(sampler="mh", seed=1, chains=chains, model_toml=m.text, model_path="m.toml"))


def _body(html):
    return html.split("</h1>", 1)[1].lstrip()


@pytest.fixture(scope="module")
def converged(setup):
    idata = _run(setup, sd=0.02, draws=250)
    assert int(idata.posterior.attrs["converged"]) == 1  # computed by to_idata from the draws
    return idata


def test_converged_page_figures_and_weaker_story(converged, tmp_path):
    index, rep = write_calibration_report(converged, tmp_path / "rep", run_name="c.nc", n_draws=60)
    html = index.read_text(encoding="utf-8")
    for f in FIGURES:
        assert (tmp_path / "rep" / f).stat().st_size > 1000
        assert f'src="{f}"' in html
    assert _body(html).startswith('<p class="ok">Converged: max R-hat')
    assert rep.converged and rep.conclusion.startswith("Story 2 is weaker")
    assert "Story 2 is weaker" in html
    w = weakest_story(converged)
    assert w["story"] == 2 and w["separated"]
    assert w["hdi"][1, 1] < min(w["hdi"][0, 0], w["hdi"][2, 0])


def _stories(means, sd, draws=400, seed=0):
    import arviz as az

    rng = np.random.default_rng(seed)
    k = np.asarray(means)[None, None, :] + sd * rng.standard_normal((4, draws, len(means)))
    return az.from_dict(posterior={"stiffness_scale": k}, dims={"stiffness_scale": ["story"]},
                        coords={"story": np.arange(1, len(means) + 1)})


def test_weaker_story_only_when_its_hdi_is_below_every_other():
    sep = _stories([1.0, 1.0, 0.8, 1.0], 0.02)
    w = weakest_story(sep)
    assert w["story"] == 3 and w["separated"]
    assert conclusion(sep, True)[0].startswith("Story 3 is weaker")
    # lowest mean, but its HDI overlaps story 1's
    ovl = _stories([0.93, 1.0, 0.9, 1.0], 0.02)
    w = weakest_story(ovl)
    assert w["story"] == 3 and not w["separated"] and w["hdi"][2, 1] >= w["hdi"][0, 0]
    assert conclusion(ovl, True)[0].startswith("No story is shown to be weaker")
    # never a conclusion without convergence, however clear the draws
    text, cls = conclusion(sep, False)
    assert "weaker:" not in text and "no conclusion" in text and cls == "warn"
    assert weakest_story(az_global()) is None


def az_global():
    import arviz as az

    return az.from_dict(posterior={"stiffness_scale": np.ones((2, 5))})


def test_unconverged_verdict(setup):
    idata = _run(setup, sd=0.02, shift=0.05, chains=2, draws=60)  # chains apart: R-hat far above 1.01
    assert int(idata.posterior.attrs["converged"]) == 0 and float(idata.posterior.attrs["rhat_max"]) > 1.01
    v = verdict(idata)
    assert not v["converged"] and v["text"].startswith("NOT CONVERGED") and "no conclusion" in v["text"]


def test_predictive_band_covers_the_data(setup, converged):
    """Near the true building and σ, the 94 % predictive band holds about 94 % of the measured samples, and far
    fewer of a wrong building's response."""
    t, data, reps, channels = predictive_draws(converged, n_draws=200)
    assert channels == ["floor_1", "floor_3"] and reps.shape == (200,) + data.shape and t.size == data.shape[0]
    lo, hi = np.quantile(reps, [0.03, 0.97], axis=0)
    cover = float(np.mean((data >= lo) & (data <= hi)))
    assert 0.86 <= cover <= 0.995, cover
    _, _, lik, _ = setup
    y_wrong = lik.predict(np.array([0.7, 0.7, 0.7, 1.0]))[0]
    assert float(np.mean((y_wrong >= lo) & (y_wrong <= hi))) < 0.6


def test_cli_short_mh_run_unconverged_page_and_refusals(setup, tmp_path, capsys):
    """2 chains of 200 MH iterations through `calibrate` and `calibrate-report`: too short to converge (200 kept
    draws cannot reach a bulk ESS of 400), so the page says so first and concludes nothing."""
    import arviz as az

    from tmd_bayes.inference.runfile import load_run

    m, data, _, _ = setup
    (tmp_path / "m.toml").write_text(MODEL, encoding="utf-8")
    write_calibration_csv(tmp_path / "d.csv", data)
    run = tmp_path / "r.nc"
    assert main(["calibrate", str(tmp_path / "m.toml"), "--data", str(tmp_path / "d.csv"), "--out", str(run),
                 "--no-progress", "--processes", "1"]) == 0
    assert int(load_run(run).posterior.attrs["converged"]) == 0
    capsys.readouterr()
    assert main(["calibrate-report", str(run), "--draws", "20"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("NOT CONVERGED")
    rep = tmp_path / "r_report"
    for f in FIGURES + ("index.html",):
        assert (rep / f).stat().st_size > 0
    html = (rep / "index.html").read_text(encoding="utf-8")
    assert _body(html).startswith('<p class="warn">NOT CONVERGED')
    assert "is weaker:" not in html and "no conclusion is drawn" in html
    assert html.count("<img ") == 4
    # the run file is never the output
    assert main(["calibrate-report", str(run), "--out", str(run)]) == 2
    capsys.readouterr()
    # a design run (tmd-bayes sample) is not a calibration run, and `report` points calibration runs here
    design = tmp_path / "design.nc"
    rng = np.random.default_rng(0)
    save_run(az.from_dict(posterior={k: rng.random((2, 5)) for k in ("m_d", "k_d", "c_d")}), design)
    assert main(["calibrate-report", str(design)]) == 2
    err = capsys.readouterr().err
    assert "not a calibration run" in err and "tmd-bayes report" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "design_report").exists()
    assert main(["report", str(run), "--out", str(tmp_path / "x")]) == 2
    assert re.search(r"calibrate-report", capsys.readouterr().err)


def test_modal_run_predictive_figure_shows_identified_against_posterior_frequencies():
    """For a run from modal data the predictive figure draws each identified frequency ± 2 sd and the central
    94 % interval of the posterior's 1 / period of that mode."""
    import matplotlib.pyplot as plt

    from tmd_bayes.inference.modal_calibration import ModalLikelihood, calibrate_modal, modal_data_of
    from tmd_bayes.report.calibration import predictive_figure

    m = load_model_text(MODEL, "m.toml")
    sp = m.extra["structure"]
    md = modal_data_of(sp, TRUTH, (1, 2), (1, 3), 0.005, 0.01, np.random.default_rng(0))
    idata = calibrate_modal(ModalLikelihood(sp, md), chains=2, iterations=200, burn=0.5, thin=1, seed=1,
                            processes=1, attrs=dict(model_toml=m.text))
    fig = predictive_figure(idata)
    ax = fig.axes[0]
    bands = [ln for ln in ax.get_lines() if ln.get_linewidth() == 4]
    assert len(bands) == 2
    for j, mode in enumerate((1, 2)):
        f = 1.0 / idata.posterior["period"].sel(mode=mode).values.ravel()
        np.testing.assert_allclose(bands[j].get_xdata(), np.quantile(f, [0.03, 0.97]), rtol=1e-12)
    marks = [ln for ln in ax.get_lines() if ln.get_marker() == "s"]
    np.testing.assert_allclose([float(ln.get_xdata()[0]) for ln in marks], md.freq, rtol=1e-12)
    plt.close(fig)
