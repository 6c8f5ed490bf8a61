"""Calibration of the building from measured floor accelerations (``tmd-bayes calibrate``): the response model
against an independent integrator, the exact gradient against finite differences, the data checks, the run
file, and (slow) truth recovery, SBC and the modal-data alternative."""

import math

import numpy as np
import pytest

from tmd_bayes.cli import main
from tmd_bayes.config import load_model_text
from tmd_bayes.inference.calibration import (CalibrationData, CalibrationLikelihood, read_calibration_csv,
                                             simulate_measurement, write_calibration_csv)
from tmd_bayes.physics.integrators import foh_map, rk4_reference, run_map
from tmd_bayes.physics.quantities import plain_quantity
from tmd_bayes.physics.records import named_record
from tmd_bayes.physics.structure import assemble, state_space

MODEL = """
[building]
floors = {floors}
floor_mass_t = 360.0
story_stiffness_MN_per_m = 650.0
story_damping_MNs_per_m = 6.2

[simulation]
method = "{method}"

{structure}

[calibration.noise_sigma_m_per_s2]
family = "halfnormal"
sigma = 1.0

[sampler]
iterations = 3000
burn = 0.5
thin = 1
chains = 2
seed = 3
"""

GLOBAL = """
[structure.stiffness_scale]
family = "lognormal"
mu = 0.0
sigma = 0.2

[structure.damping_scale]
family = "lognormal"
mu = 0.0
sigma = 0.5
"""

EVERYTHING = """
[structure.stiffness_scale]
family = "lognormal"
mu = 0.0
sigma = 0.2
per_story = true

[structure.damping_scale]
family = "gamma"
alpha = 4.0
beta = 4.0

[structure.mass_scale]
family = "truncnormal"
mu = 1.0
sd = 0.1
"""


def model(floors=3, structure=GLOBAL, method="rk4"):
    return load_model_text(MODEL.format(floors=floors, structure=structure, method=method), "m.toml")


def record(t_end=3.0):
    return named_record("elcentro").segment(t_end)


@pytest.mark.parametrize("method", ["rk4", "exact"])
def test_response_matches_independent_integration(method):
    """The calibration's floor accelerations = the equation of motion on the plain per-step RK4 (or the
    first-order-hold map) states of the same building."""
    m = model(4, EVERYTHING, method)
    sp = m.extra["structure"]
    x = np.array([0.9, 1.1, 0.7, 1.0, 1.3, 0.95])
    rec = record(2.0)
    data = CalibrationData(rec.acc, rec.dt, (1, 3, 4), np.zeros((rec.n, 3)))
    Y, st = CalibrationLikelihood(sp, data, method).predict(x)
    assert st == 0
    b = sp.building(x)
    A, B = state_space(*assemble(b))
    z = rk4_reference(A, B, rec.acc, rec.dt) if method == "rk4" else run_map(*foh_map(A, B, rec.dt), rec.acc)
    ref = plain_quantity("acceleration", b, None, z[:, :4], z[:, 4:], rec.acc)[:, [0, 2, 3]]
    np.testing.assert_allclose(Y, ref, rtol=0, atol=1e-10 * np.abs(ref).max())


@pytest.mark.parametrize("method", ["rk4", "exact"])
def test_gradient_matches_finite_differences(method):
    """Every building parameter (per-story stiffness, damping, mass) and every σ: worst relative error ≤ 1e-5."""
    m = model(4, EVERYTHING, method)
    sp = m.extra["structure"]
    rng = np.random.default_rng(7)
    truth = np.array([0.95, 1.05, 0.75, 1.0, 1.2, 1.0])
    data = simulate_measurement(sp, truth, record(2.0), (2, 4), 0.05, rng)
    lik = CalibrationLikelihood(sp, data, method)
    th = np.concatenate([truth * np.array([1.02, 0.97, 1.04, 1.01, 0.9, 1.03]), [0.08, 0.15]])
    ll, g, st = lik.loglike_and_grad(th)
    assert st == 0 and math.isclose(ll, lik(th), rel_tol=1e-12)
    fd = np.empty_like(g)
    for i in range(th.size):
        h = 1e-5 * th[i]
        up, dn = th.copy(), th.copy()
        up[i] += h
        dn[i] -= h
        up2, dn2 = th.copy(), th.copy()
        up2[i] += 2 * h
        dn2[i] -= 2 * h
        fd[i] = (8 * (lik(up) - lik(dn)) - (lik(up2) - lik(dn2))) / (12 * h)  # fourth order
    rel = np.abs(fd - g) / np.abs(g)
    assert np.all(np.abs(g) > 1e-3 * np.abs(g).max())  # no component near zero: the relative error means something
    assert rel.max() <= 1e-5, rel


def test_vjp_is_the_jacobian_transpose_product():
    """sse_vjp with weights w = w · (Jacobian of the per-channel SSE), checked on two weight vectors."""
    m = model(3, GLOBAL)
    sp = m.extra["structure"]
    data = simulate_measurement(sp, [0.9, 1.2], record(2.0), (1, 2, 3), 0.05, np.random.default_rng(1))
    lik = CalibrationLikelihood(sp, data)
    x = np.array([0.93, 1.1])
    J = np.empty((3, 2))
    for i in range(2):
        h = 1e-6 * x[i]
        up, dn = x.copy(), x.copy()
        up[i] += h
        dn[i] -= h
        J[:, i] = (lik.sse(up)[0] - lik.sse(dn)[0]) / (2 * h)
    for w in ([1.0, 0.0, 0.0], [0.3, -2.0, 5.0]):
        _, g, st = lik.sse_vjp(x, w)
        np.testing.assert_allclose(g, np.asarray(w) @ J, rtol=1e-5)


def _write(tmp_path, text, name="d.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def _good_rows(n=12, floors=(1, 3)):
    t = np.arange(n) * 0.02
    lines = ["time_s,ground_m_s2," + ",".join(f"floor_{k}_m_s2" for k in floors)]
    for i in range(n):
        lines.append(",".join(repr(float(v)) for v in (t[i], math.sin(i), *(0.1 * math.cos(i + k) for k in floors))))
    return lines


@pytest.mark.parametrize("mutate, msg", [
    (lambda L: [L[0].replace("ground_m_s2", "ground")] + L[1:], "missing column 'ground_m_s2'"),
    (lambda L: [L[0].replace("time_s", "t")] + L[1:], "missing column 'time_s'"),
    (lambda L: [L[0].replace("floor_3_m_s2", "floor_3_g")] + L[1:], "unit 'g'"),
    (lambda L: [L[0].replace("floor_3_m_s2", "floor_7_m_s2")] + L[1:], "floor 7 is outside the building"),
    (lambda L: [L[0].replace("floor_3_m_s2", "floor_0_m_s2")] + L[1:], "floor 0 is outside the building"),
    (lambda L: L[:1] + [L[1]] + [L[2].replace(L[2].split(",")[0], "0.03", 1)] + L[3:], "irregular time step"),
    (lambda L: L[:4] + [L[4].rsplit(",", 1)[0] + ",nan"] + L[5:], "NaN or infinite"),
    (lambda L: L[:9], "8 samples; a calibration record needs at least 10"),
    (lambda L: L[:3] + [L[3].rsplit(",", 1)[0] + ",250.0"] + L[4:], "not an acceleration in m/s²"),
    (lambda L: [L[0] + ",floor_2_m_s2"] + L[1:], "data row 1: 4 values, the header has 5"),
    (lambda L: [L[0].replace("floor_1_m_s2", "floor_3_m_s2")] + L[1:], "floor 3 appears twice"),
    (lambda L: [L[0].replace("floor_1_m_s2", "roof")] + L[1:], "column 'roof': unknown"),
])
def test_bad_data_is_one_line_and_exit_2(tmp_path, capsys, mutate, msg):
    mpath = _write(tmp_path, MODEL.format(floors=3, structure=GLOBAL, method="rk4"), "m.toml")
    dpath = _write(tmp_path, "\n".join(mutate(_good_rows())) + "\n")
    rc = main(["calibrate", str(mpath), "--data", str(dpath), "--out", str(tmp_path / "r.nc"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2
    assert msg in err and str(dpath) in err and err.count("\n") == 1, err
    assert not (tmp_path / "r.nc").exists()


def test_model_without_structure_is_refused(tmp_path, capsys):
    mpath = _write(tmp_path, MODEL.format(floors=3, structure="", method="rk4"), "m.toml")
    dpath = _write(tmp_path, "\n".join(_good_rows()) + "\n")
    assert main(["calibrate", str(mpath), "--data", str(dpath), "--out", str(tmp_path / "r.nc")]) == 2
    assert "no [structure] section" in capsys.readouterr().err


def test_csv_round_trip(tmp_path):
    m = model(3, GLOBAL)
    sp = m.extra["structure"]
    d = simulate_measurement(sp, [0.9, 1.2], record(1.0), (1, 3), 0.05, np.random.default_rng(2))
    write_calibration_csv(tmp_path / "d.csv", d)
    back = read_calibration_csv(tmp_path / "d.csv", m.building)
    assert back.floors == (1, 3) and back.dt == pytest.approx(0.02)
    np.testing.assert_array_equal(back.acc, d.acc)
    np.testing.assert_array_equal(back.ground, d.ground)


def test_calibrate_cli_run_file(tmp_path, capsys):
    """A short MH run through the CLI: the run file's layout (multipliers, σ per channel, periods per mode,
    log-likelihood per channel for az.loo), and the convergence verdict printed first."""
    import arviz as az

    from tmd_bayes.inference.runfile import load_run

    mpath = _write(tmp_path, MODEL.format(floors=3, structure=GLOBAL, method="rk4"), "m.toml")
    m = model(3, GLOBAL)
    d = simulate_measurement(m.extra["structure"], [0.9, 1.2], record(2.0), (1, 3), 0.05,
                             np.random.default_rng(4))
    write_calibration_csv(tmp_path / "d.csv", d)
    out = tmp_path / "r.nc"
    rc = main(["calibrate", str(mpath), "--data", str(tmp_path / "d.csv"), "--out", str(out), "--no-progress",
               "--iterations", "600", "--processes", "1"])
    text = capsys.readouterr().out
    assert rc == 0
    first = text.splitlines()[1]
    assert first.startswith("NOT CONVERGED") or first.startswith("converged")
    idata = load_run(out)
    post = idata.posterior
    assert post["sigma"].dims == ("chain", "draw", "channel")
    assert list(post["sigma"].channel.values) == ["floor_1", "floor_3"]
    assert post["period"].dims == ("chain", "draw", "mode") and post.sizes["mode"] == 3
    assert idata.log_likelihood["acceleration"].dims == ("chain", "draw", "channel")
    assert post.attrs["kind"] == "calibration" and post.attrs["sampler"] == "mh"
    # derived periods are those of each draw's building
    from tmd_bayes.physics.structure import modal_analysis

    sp = m.extra["structure"]
    x = [float(post["stiffness_scale"][0, 5]), float(post["damping_scale"][0, 5])]
    np.testing.assert_allclose(post["period"][0, 5].values, modal_analysis(sp.building(x)).periods[:3], rtol=1e-12)
    loo = az.loo(idata, var_name="acceleration")
    assert np.isfinite(loo.elpd_loo)
    # the output is a run file now; a second run replaces it, and the data file is never an output
    assert main(["calibrate", str(mpath), "--data", str(tmp_path / "d.csv"), "--out", str(tmp_path / "d.csv")]) == 2


def test_modal_data_file_and_likelihood(tmp_path):
    """Modal data: round trip through the CSV, the exact frequencies maximise the frequency term, bad files
    are one-line DataErrors naming the file."""
    from tmd_bayes.inference.calibration import DataError
    from tmd_bayes.inference.modal_calibration import (ModalLikelihood, _modes, modal_data_of, read_modal_csv,
                                                       write_modal_csv)

    m = model(3, GLOBAL)
    sp = m.extra["structure"]
    md = modal_data_of(sp, [0.9, 1.3], (1, 2), (1, 3), 0.005, 0.01, np.random.default_rng(0))
    write_modal_csv(tmp_path / "m.csv", md)
    back = read_modal_csv(tmp_path / "m.csv", m.building)
    np.testing.assert_array_equal(back.freq, md.freq)
    np.testing.assert_array_equal(back.shape, md.shape)
    f, phi = _modes(sp.building([0.9, 1.3]))
    exact = type(md)(md.modes, f[:2], md.freq_sd, md.floors, -3.0 * phi[[0, 2]][:, :2].T, md.shape_sd)
    lik = ModalLikelihood(sp, exact)
    best = lik.evaluate([0.9, 1.3])[0]
    assert best > lik.evaluate([0.905, 1.3])[0] and best > lik.evaluate([0.895, 1.3])[0]
    assert lik.evaluate([0.9, 2.0])[0] == pytest.approx(best, abs=1e-9)  # damping does not enter
    text = (tmp_path / "m.csv").read_text()
    for bad, msg in ((text.replace("frequency_sd_Hz", "sd"), "missing column 'frequency_sd_Hz'"),
                     (text.replace("shape_floor_3,", "shape_floor_7,").replace("shape_floor_3_sd", "shape_floor_7_sd"),
                      "floor 7 is outside the building"),
                     (text.replace("\n2,", "\n1,"), "a mode number appears twice")):
        (tmp_path / "b.csv").write_text(bad)
        with pytest.raises(DataError, match="b.csv") as e:
            read_modal_csv(tmp_path / "b.csv", m.building)
        assert msg in str(e.value)
