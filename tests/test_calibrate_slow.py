"""Slow checks of ``tmd-bayes calibrate`` (``-m slow``): truth recovery over seeds (global and per-story
multipliers), NUTS with the exact gradient on the same problem, simulation-based calibration, and the modal
data alternative against the time-history calibration."""

import numpy as np
import pytest

from test_calibrate import GLOBAL, model, record
from tmd_bayes.inference.calibration import CalibrationLikelihood, simulate_measurement
from tmd_bayes.inference.calibrate_run import calibrate, sbc_calibration
from tmd_bayes.inference.modal_calibration import ModalLikelihood, calibrate_modal, modal_data_of
from tmd_bayes.inference.priors import HalfNormal

pytestmark = pytest.mark.slow

PER_STORY = GLOBAL.replace("sigma = 0.2\n", "sigma = 0.2\nper_story = true\n", 1)
CASES = {"global": (GLOBAL, [0.85, 1.3], 3000), "per_story": (PER_STORY, [0.9, 0.7, 0.9, 1.3], 4000)}


def _summary(idata, names):
    import arviz as az

    return az.summary(idata, var_names=names, hdi_prob=0.94, round_to="none")


def _recover(case, seed, sampler="mh"):
    text, truth, its = CASES[case]
    m = model(3, text)
    sp = m.extra["structure"]
    data = simulate_measurement(sp, truth, record(3.0), (1, 3), 0.05, np.random.default_rng(seed))
    lik = CalibrationLikelihood(sp, data)
    idata = calibrate(lik, m.extra["calibration"]["noise"], sampler=sampler, chains=2, iterations=its, burn=0.5,
                      draws=300, tune=300, seed=seed, processes=1)
    return _summary(idata, [g.name for g in sp.groups]), np.asarray(truth), idata


@pytest.mark.parametrize("case", ["global", "per_story"])
def test_truth_recovery_over_seeds(case):
    """3 floors, floors 1 and 3 measured, 5 % noise, El Centro's first 3 s: in each of 5 seeds the 94 % HDI
    of every multiplier covers the truth and the posterior mean is within 2 posterior sd of it."""
    rows = []
    for seed in range(5):
        s, truth, idata = _recover(case, seed)
        lo, hi = s["hdi_3%"].values, s["hdi_97%"].values
        z = (s["mean"].values - truth) / s["sd"].values
        rows.append((seed, s["mean"].values.round(4).tolist(), s["sd"].values.round(4).tolist(), z.round(2).tolist(),
                     idata.posterior.attrs["rhat_max"]))
        assert np.all((lo <= truth) & (truth <= hi)), rows[-1]
        assert np.all(np.abs(z) <= 2.0), rows[-1]
        assert idata.posterior.attrs["rhat_max"] < 1.05, rows[-1]
    print(case, truth.tolist(), *rows, sep="\n")


def test_truth_recovery_nuts():
    """NUTS (exact gradient, Laplace mass matrix) recovers the global multipliers and converges."""
    s, truth, idata = _recover("global", 0, sampler="nuts")
    assert np.all((s["hdi_3%"].values <= truth) & (truth <= s["hdi_97%"].values))
    assert np.all(np.abs((s["mean"].values - truth) / s["sd"].values) <= 2.0)
    assert idata.posterior.attrs["rhat_max"] <= 1.01 and idata.posterior.attrs["ess_bulk_min"] >= 400
    assert idata.posterior.attrs["divergences"] == 0


def test_sbc_of_calibrate():
    """SBC on 3 floors / 2 channels, 100 replicates: stiffness and damping multipliers and both σ drawn from the
    prior, ranks uniform by the χ² test of ``tmd-bayes sbc`` (α = 0.01)."""
    m = model(3, GLOBAL)
    sp = m.extra["structure"]
    rec = record(2.0)

    def lik_of(x, rng):
        x, sig = x if isinstance(x, tuple) else (x, 0.0)
        return CalibrationLikelihood(sp, simulate_measurement(sp, x, rec, (1, 3), sig, rng, relative=False))

    res = sbc_calibration(lik_of, sp, HalfNormal(0.2), replicates=100, seed=1, burn=0, thin=10)
    print(res.names, res.histogram().tolist(), res.chi2())
    assert res.ranks.shape == (100, 4)
    assert res.passed(alpha=0.01)


@pytest.mark.parametrize("case", ["global", "per_story"])
def test_modal_data_agrees_with_time_histories(case):
    """The same synthetic building: identified frequencies of modes 1-3 (sd 0.5 %) and shapes at floors 1 and 3
    (sd 0.01), exact values, against the time-history calibration of test_truth_recovery's seed 0: the
    stiffness multipliers' posterior means agree within the larger posterior sd."""
    text, truth, its = CASES[case]
    m = model(3, text)
    sp = m.extra["structure"]
    md = modal_data_of(sp, truth, (1, 2, 3), (1, 3), 0.005, 0.01, np.random.default_rng(0))
    # the exact identified values (noise-free modal data); the likelihood's sds stay 0.5 % and 0.01
    from tmd_bayes.inference.modal_calibration import _modes

    f, phi = _modes(sp.building(truth))
    sh = phi[[0, 2]][:, :3].T
    md = type(md)(md.modes, f[:3], md.freq_sd, md.floors, sh / np.abs(sh).max(axis=1, keepdims=True), md.shape_sd,
                  "exact")
    im = calibrate_modal(ModalLikelihood(sp, md), chains=2, iterations=8000, burn=0.5, seed=1, processes=1)
    a = _summary(im, ["stiffness_scale"])
    b, _, _ = _recover(case, 0)
    b = b.loc[a.index]
    gap = np.abs(a["mean"].values - b["mean"].values)
    print(case, a[["mean", "sd"]].round(4).values.tolist(), b[["mean", "sd"]].round(4).values.tolist())
    assert np.all(gap <= np.maximum(a["sd"].values, b["sd"].values))
    assert im.posterior.attrs["rhat_max"] < 1.05
