"""``tmd-bayes uncertain``: the detuning curves and P(peak grows) against plain simulations, the page's verdicts
for converged and unconverged posteriors (synthetic InferenceData), the comparative sentences' signs."""

import arviz as az
import numpy as np
import pytest

from tmd_bayes.config import load_model
from tmd_bayes.inference.gate import check_run
from tmd_bayes.inference.priors import JointPrior
from tmd_bayes.physics.simulate import simulate
from tmd_bayes.physics.structure import TMD
from tmd_bayes.workflows.uncertain import (MULTIPLIERS, CaseResult, UncertainResult, UncertainSettings,
                                           compare_means, compare_p_worse, detuning, p_worse, scaled_building, write_page)
from small_model import START_AND_STEPS, small_model_text, write_small_model

STRUCTURE = '[structure.stiffness_scale]\nfamily = "lognormal"\nmu = 0.0\nsigma = 0.4\n'


@pytest.fixture
def model(tmp_path):
    return load_model(write_small_model(tmp_path, small_model_text("iterations = 100\n" + START_AND_STEPS,
                                                                    extra=STRUCTURE)))


def _plain(model, building, theta):
    """Top-floor peak, RMS and the peak inter-story drift of the plain per-step RK4 (physics.simulate)."""
    tmd = None if theta is None else TMD.from_paper_units(*theta, model.building, floor=model.tmd_floor)
    r = simulate(building, tmd, model.record(), method="rk4")
    x = r.disp[:, : building.n_floors]
    drift = np.max(np.abs(np.diff(np.column_stack([np.zeros(len(x)), x]), axis=1)))
    return r.peak(), r.rms(), drift


def test_detuning_curve_against_the_plain_simulation(model):
    th = (0.04, 3.0, 0.15)
    cu = detuning(model, {"d": th}, (0.8, 1.0))
    assert MULTIPLIERS[0] == 0.7 and MULTIPLIERS[-1] == 1.3 and 1.0 in MULTIPLIERS
    for j, c in enumerate((0.8, 1.0)):
        b = scaled_building(model.building, c)
        np.testing.assert_allclose(b.stiffnesses, c * model.building.stiffnesses)
        p0, r0, d0 = _plain(model, b, None)
        p, r, d = _plain(model, b, th)
        assert cu["none"]["peak_m"][j] == pytest.approx(p0, rel=1e-9)
        assert cu["none"]["peak_drift_m"][j] == pytest.approx(d0, rel=1e-9)
        assert cu["d"]["peak_m"][j] == pytest.approx(p, rel=1e-9)
        assert cu["d"]["rms_m"][j] == pytest.approx(r, rel=1e-9)
        assert cu["d"]["peak_drift_m"][j] == pytest.approx(d, rel=1e-9)
        assert cu["d"]["peak_reduction"][j] == pytest.approx(1 - p / p0, rel=1e-9)
        assert cu["d"]["rms_reduction"][j] == pytest.approx(1 - r / r0, rel=1e-9)
    assert cu["d"]["peak_m"][0] != cu["d"]["peak_m"][1]  # the multiplier changes the building


def test_p_worse_is_the_direct_count_over_the_buildings(model):
    structure = model.extra["structure"]
    x = structure.sample(np.random.default_rng(1), 12)
    designs = {"off": (0.1, 30.0, 0.05), "tuned": (0.05, 3.7, 0.2)}
    worse, red, red_rms = p_worse(model, structure, designs, x)
    for name, th in designs.items():
        grows, cuts, cuts_rms = [], [], []
        for xs in x:
            b = structure.building(xs)
            (p0, r0, _), (p, r, _) = _plain(model, b, None), _plain(model, b, th)
            grows.append(p > p0)
            cuts.append(1 - p / p0)
            cuts_rms.append(1 - r / r0)
        p_ref = np.mean(grows)
        assert worse[name][0] == pytest.approx(p_ref, abs=1e-12)
        assert worse[name][1] == pytest.approx(np.std(grows, ddof=1) / np.sqrt(len(x)), abs=1e-12)
        assert red[name][0] == pytest.approx(np.mean(cuts), rel=1e-8)
        assert red_rms[name][0] == pytest.approx(np.mean(cuts_rms), rel=1e-8)
    assert 0 < worse["off"][0] < 1 and worse["tuned"][0] == 0  # the check is not vacuous


def test_compare_p_worse_takes_direction_and_resolution_from_the_numbers():
    s = compare_p_worse("robust", (0.10, 0.01), "nominal", (0.30, 0.02))
    assert "robust is less likely to increase the peak than nominal, by 0.200" in s
    s = compare_p_worse("robust", (0.30, 0.02), "nominal", (0.10, 0.01))
    assert "nominal is less likely to increase the peak than robust, by 0.200" in s
    s = compare_p_worse("robust", (0.10, 0.05), "nominal", (0.12, 0.05))
    assert "not resolved" in s and "robust is lower by 0.020" in s
    s = compare_means("RMS", (0.36, 0.01), (0.30, 0.01), 400)
    assert "the robust design gives 6.0 percentage points more RMS reduction" in s
    s = compare_means("peak", (0.41, 0.01), (0.44, 0.01), 400)
    assert "the robust design gives 3.0 percentage points less peak reduction" in s


def _idata(converged: bool, seed=0):
    rng = np.random.default_rng(seed)
    centre = np.array([0.05, 3.7, 0.2])
    sd = np.array([0.005, 0.1, 0.01])
    x = centre + sd * rng.standard_normal((2, 1000, 3))
    if not converged:  # the chains sit apart
        x[1] += 3 * sd
    return az.from_dict(posterior={n: x[..., i] for i, n in enumerate(("m_d", "k_d", "c_d"))})


def _case(model, converged: bool, p_robust, p_nominal):
    prior = JointPrior.from_config(model.priors)
    gates = {n: check_run(_idata(converged if n == "robust" else True, seed=k), prior=prior, bins=20)
             for k, n in enumerate(("nominal", "robust"))}
    mult = np.array([0.7, 1.0, 1.3])
    names = ("nominal", "robust", "Den Hartog", "literature TMD")
    curves = {n: {"peak_reduction": np.array([0.2, 0.4 + 0.01 * k, 0.3]), "rms_reduction": np.array([0.1, 0.3, 0.2]),
                  "peak_drift_m": np.array([0.01, 0.012, 0.011]), "peak_m": np.ones(3), "rms_m": np.ones(3)}
              for k, n in enumerate(("none", *names))}
    worse = {"nominal": (p_nominal, 0.01), "robust": (p_robust, 0.01), "Den Hartog": (0.2, 0.01),
             "literature TMD": (0.25, 0.01)}
    red = {n: (0.35 + 0.01 * k, 0.01) for k, n in enumerate(names)}
    designs = {n: (0.05, 3.7, 0.2) for n in names}
    summ = {n: az.summary(_idata(True), kind="all", round_to="none") for n in ("nominal", "robust")}
    return CaseResult("elcentro", "the record elcentro", 1, 32, designs, gates, summ, mult, curves, worse, red, 100,
                      mean_rms_reduction=red)


@pytest.mark.parametrize("converged", [True, False])
def test_page_states_the_gate_first_and_marks_unconverged_comparisons(model, tmp_path, converged):
    res = UncertainResult(UncertainSettings(), "models/x.toml", "stiffness_scale ~ lognormal(mu=0, sigma=0.15)",
                          [_case(model, converged, p_robust=0.05, p_nominal=0.30)])
    (tmp_path / "out").mkdir()
    text = write_page(res, tmp_path / "out", dpi=20).read_text()
    body = text.split("<body>", 1)[1]
    first = body.split('<p class="', 1)[1]
    sentence = "robust is less likely to increase the peak than nominal, by 0.250"
    assert sentence in text
    assert "the robust design gives 1.0 percentage points more peak reduction" in text  # 0.36 against 0.35
    if converged:
        assert "NOT CONVERGED" not in text and "Every posterior passes the convergence gate" in text
        assert "Not a conclusion" not in text
    else:
        assert first.startswith('warn">NOT CONVERGED (robust posterior, elcentro)')
        i = text.index(sentence)
        assert text.rfind("Not a conclusion (robust posterior", 0, i) > text.rfind("<p>", 0, i)
        assert "Every posterior passes" not in text
    assert (tmp_path / "out" / "detuning.csv").is_file() and (tmp_path / "out" / "designs.csv").is_file()
    assert 'href="calibration/index.html"' not in text  # no calibration page yet: no link
    (tmp_path / "out" / "calibration").mkdir()
    (tmp_path / "out" / "calibration" / "index.html").write_text("x")
    assert 'href="calibration/index.html"' in write_page(res, tmp_path / "out", dpi=20).read_text()


def test_a_p_worse_of_zero_is_an_upper_bound_not_a_certainty():
    from tmd_bayes.workflows.uncertain import format_p

    assert format_p(0.0, 0.0, 400) == "0 (none of 400 buildings; 95 % upper bound 0.007)"
    assert format_p(0.12, 0.016, 400) == "0.120 ± 0.016"
    s = compare_p_worse("robust", (0.0, 0.0), "nominal", (0.0, 0.0), 400)
    assert "± 0.000" not in s and "upper bound 0.007" in s and "do not tell them apart" in s
