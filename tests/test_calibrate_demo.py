"""The whitened calibration sampler and the calibration demonstration (issue 22, item 4): the whitened MH
recovers a known (correlated, log-normal) posterior in both coordinate kinds, the gradient in the sampling
coordinates against finite differences, the demonstration's pipeline on a 3-floor building (short runs: the page
says they are not findings), and the comparison sentence computed from the numbers, sign included."""

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from tmd_bayes.config import load_model_text
from tmd_bayes.inference.calibrate_run import (WhitenedTarget, _neg_log_post, flexibility_mask, laplace_cov,
                                               log_jacobian, to_coords, to_theta)
from tmd_bayes.inference.calibration import CalibrationLikelihood, simulate_measurement
from tmd_bayes.inference.gate import check
from tmd_bayes.inference.mh import MHSettings, run_chain
from tmd_bayes.inference.priors import JointPrior, make_prior
from tmd_bayes.physics.records import named_record

sys.path.insert(0, str(Path(__file__).parent))
from small_model import BUILDING, TABLE_I_PRIORS  # noqa: E402
from test_calibrate_report import MODEL, _run  # noqa: E402


class _GaussianInLog:
    """log L(θ) = -(log θ - m)' S⁻¹ (log θ - m) / 2: with lognormal(0, s0) priors the posterior of v = log θ is
    Gaussian with precision S⁻¹ + I/s0² (the lognormal density of θ times the Jacobian θ is N(v | 0, s0²))."""

    def __init__(self, m, S):
        self.m = np.asarray(m, float)
        self.P = np.linalg.inv(S)

    def __call__(self, th):
        r = np.log(th) - self.m
        return -0.5 * float(r @ self.P @ r), 0


@pytest.mark.slow
def test_whitened_mh_recovers_a_known_posterior():
    """Stationary distribution = the target in θ, whatever the metric and the coordinates (1/θ and log θ):
    posterior mean and covariance of log θ against the closed form, within Monte Carlo error."""
    s0 = 0.5
    m = np.array([0.1, -0.2, 0.05])
    A = np.array([[0.05, 0.04, 0.0], [0.04, 0.05, -0.01], [0.0, -0.01, 0.02]])
    lik = _GaussianInLog(m, A)
    prior = JointPrior({f"x{i}": make_prior("lognormal", mu=0.0, sigma=s0) for i in range(3)})
    # prior density of θ: lognormal = N(log θ | 0, s0²)/θ; likelihood of log θ; posterior of log θ:
    Pp = np.linalg.inv(A) + np.eye(3) / s0 ** 2
    cov = np.linalg.inv(Pp)
    mean = cov @ np.linalg.inv(A) @ m
    flex = np.array([True, False, True])
    # a deliberately imperfect metric: the sampler must still target the exact posterior
    target = WhitenedTarget(lik, prior, np.exp(mean) * 1.05, np.linalg.cholesky(np.diag([0.1, 0.2, 0.1]) ** 2
                                                                                   + 0.5 * cov), flex)
    d = 3
    s = MHSettings(iterations=40000, burn=0.2, thin=1, cov=np.eye(d) * 2.38 ** 2 / d, adapt=True, step=(1.0,) * d)
    res = run_chain(target.evaluate, target, np.zeros(d), s, np.random.default_rng(4))
    v = np.log(target.theta(res.draws))
    ess = len(v) / 20.0  # conservative: random-walk MH in 3-D keeps at least 1 in 20 draws' worth
    se = np.sqrt(np.diag(cov) / ess)
    assert np.all(np.abs(v.mean(axis=0) - mean) < 4 * se), (v.mean(axis=0), mean, se)
    np.testing.assert_allclose(np.cov(v.T), cov, rtol=0.15, atol=0.05 * np.max(np.diag(cov)))


def test_coordinates_round_trip_and_jacobian():
    """to_theta ∘ to_coords = id; log_jacobian = log |dθ/du| by differences; z_of inverts theta."""
    th = np.array([0.8, 1.3, 0.05])
    flex = np.array([True, False, False])
    u = to_coords(th, flex)
    np.testing.assert_allclose(to_theta(u, flex), th, rtol=1e-14)
    h = 1e-6
    dth = (to_theta(u + h, flex) - to_theta(u - h, flex)) / (2 * h)
    assert math.isclose(log_jacobian(th, flex), float(np.sum(np.log(np.abs(dth)))), rel_tol=1e-8)
    assert np.isnan(to_theta(np.array([-0.5, 0.0, 0.0]), flex)[0])  # a negative flexibility is no building
    t = WhitenedTarget(lambda x: (0.0, 0), None, th, np.array([[0.1, 0, 0], [0.02, 0.2, 0], [0, 0.01, 0.3]]), flex)
    z = np.array([0.3, -1.0, 0.5])
    np.testing.assert_allclose(t.z_of(t.theta(z)), z, atol=1e-12)


def _small_lik():
    m = load_model_text(MODEL, "m.toml")
    sp = m.extra["structure"]
    truth = np.array([1.0, 0.7, 1.0, 1.0])
    data = simulate_measurement(sp, truth, named_record("elcentro").segment(2.0), (1, 3), 0.05,
                                np.random.default_rng(5))
    lik = CalibrationLikelihood(sp, data)
    from tmd_bayes.inference.calibrate_run import full_prior

    return lik, full_prior(lik, m.extra["calibration"]["noise"]), truth


def test_sampling_coordinates_gradient_matches_finite_differences():
    """The log-posterior's gradient in u (1/θ for the stiffness multipliers, log θ else; Jacobian included):
    worst relative error <= 1e-5 against fourth-order central differences."""
    lik, prior, truth = _small_lik()
    flex = flexibility_mask(lik)
    assert flex.tolist() == [True, True, True, False, False, False]
    th = np.concatenate([truth * np.array([1.03, 0.97, 1.02, 0.95]), [0.05, 0.09]])
    u = to_coords(th, flex)
    f, g = _neg_log_post(lik, prior, u, flex)
    fd = np.empty_like(g)
    for i in range(u.size):
        h = 1e-4 * abs(u[i])
        e = np.zeros_like(u)
        e[i] = h
        F = [_neg_log_post(lik, prior, u + k * e, flex)[0] for k in (-2, -1, 1, 2)]
        fd[i] = (F[0] - 8 * F[1] + 8 * F[2] - F[3]) / (12 * h)
    # the prior's part of g is itself a central difference (relative step 1e-6): compare with that allowance
    rel = np.abs(fd - g) / np.maximum(np.abs(g), 1e-3 * np.abs(g).max())
    assert rel.max() <= 1e-5, rel
    cov = laplace_cov(lik, prior, th, flex=flex)
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def _design_model_text():
    return (BUILDING.replace('path = "short.csv"\nunits = "g"', 'name = "elcentro"') + "\n[tmd]\nfloor = 3\n"
            + TABLE_I_PRIORS + "\n[sampler]\niterations = 1000\nburn = 0.1\nthin = 1\nchains = 2\nseed = 1\n"
            "initial = { m_d = 0.03, k_d = 3.0, c_d = 0.12 }\nstep = { m_d = 0.005, k_d = 0.05, c_d = 0.01 }\n")


@pytest.mark.slow
def test_demo_pipeline_short_runs_say_not_converged(tmp_path):
    """The whole pipeline on 3 floors with short runs: the page leads with NOT CONVERGED, states no recovery and
    no design comparison, and writes its CSVs and figures; the designs are evaluated on the true building."""
    from tmd_bayes.inference.calibration_demo import DemoSettings, run_demo
    from tmd_bayes.report.calibration import DEMO_FILES, FIGURES, write_demo_report

    cm = load_model_text(MODEL, "c.toml")
    dm = load_model_text(_design_model_text(), "d.toml")
    s = DemoSettings(truth=(1.0, 0.7, 1.0, 1.0), floors=(1, 3), record_seconds=2.0, calib_chains=2,
                     calib_iterations=300, design_draws=2, design_chains=2, design_iterations=300, processes=1,
                     detuning=(0.9, 1.0, 1.1))
    r = run_demo(cm, dm, s, workdir=tmp_path / "work")
    assert [d.name for d in r.designs] == ["nominal", "calibrated"]
    assert not int(r.calibration.posterior.attrs["converged"])
    for d in r.designs:
        assert not d.gate.earned
        assert 0 < d.peak and math.isfinite(d.rms)
        assert math.isclose(d.peak_reduction, 1 - d.peak / r.none_peak)
        i = s.detuning.index(1.0)
        assert math.isclose(d.detuning_peak_reduction[i], d.peak_reduction, rel_tol=1e-12)
    index, rep = write_demo_report(r, tmp_path / "page")
    html = index.read_text()
    body = html.split("</h1>", 1)[1]
    assert body.lstrip().startswith('<p class="warn">NOT CONVERGED') or "NOT CONVERGED" in body[:400]
    assert "did not converge: no statement" in html
    assert "no design is said to be better" in html
    assert "is flagged as weaker" not in html and "reduces the peak" not in html
    for f in FIGURES + DEMO_FILES:
        assert (tmp_path / "page" / f).exists(), f
    rows = (tmp_path / "page" / "designs_true_building.csv").read_text().splitlines()
    assert rows[0].startswith("design,") and [x.split(",")[0] for x in rows[1:]] == ["none", "nominal",
                                                                                     "calibrated"]


def _passed_gate():
    return check({p: {"r_hat": 1.001, "ess_bulk": 2000.0} for p in ("m_d", "k_d", "c_d")})


@pytest.mark.parametrize("better", [True, False])
def test_demo_statements_from_the_numbers(better):
    """With every gate passed, the sentences are computed from the numbers: coverage counts, the flagged story,
    and which design reduces the peak more, sign included."""
    from tmd_bayes.inference.calibration_demo import DemoResult, DemoSettings, DesignOutcome
    from tmd_bayes.report.calibration import demo_statements

    m = load_model_text(MODEL, "m.toml")
    sp = m.extra["structure"]
    truth = np.array([1.0, 0.7, 1.0, 1.0])
    cal = _run((m, None, CalibrationLikelihood(sp, simulate_measurement(
        sp, truth, named_record("elcentro").segment(2.0), (1, 3), 0.05, np.random.default_rng(5))),
        np.array([0.05, 0.05])), sd=0.02, draws=250)
    assert int(cal.posterior.attrs["converged"])
    z = np.zeros(3)
    a, b = (0.30, 0.25) if better else (0.25, 0.30)
    designs = [DesignOutcome("nominal", None, _passed_gate(), z, 1 - b, 1.0, b, 0.1, z, z),
               DesignOutcome("calibrated", None, _passed_gate(), z, 1 - a, 1.0, a, 0.1, z, z)]
    res = DemoResult(DemoSettings(truth=tuple(truth)), cal, sp, truth, 1.0, 1.0, z, z, designs)
    st = demo_statements(res)
    assert st["notes"] == []
    assert "Story 2 is flagged as weaker" in st["calibration"][0]
    assert "covers the truth for 4 of 4 multipliers" in st["calibration"][0]
    word = "more" if better else "less"
    assert f"reduces the peak 5.0 percentage points {word} than" in st["designs"] or \
        f"reduces the peak 5.0 percentage points {word}" in st["designs"]
    assert f"by {100 * a:.1f} %" in st["designs"]
    # one failed design gate: a note for the top of the page, and no comparison
    designs[1].gate = check({p: {"r_hat": 1.2, "ess_bulk": 30.0} for p in ("m_d", "k_d", "c_d")})
    st = demo_statements(res)
    assert len(st["notes"]) == 1 and "calibrated design's run fails the gate" in st["notes"][0][0]
    assert "no design is said to be better" in st["designs"]
