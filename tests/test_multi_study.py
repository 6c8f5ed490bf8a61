"""Studies whose base model has several dampers: each case a K-damper MH run, axes over damper fields."""

import math

import numpy as np
import pytest
import xarray as xr

from tmd_bayes.cli import main
from tmd_bayes.config import load_model_text
from tmd_bayes.workflows.study import (StudyError, case_marginals, check_cases, load_study, read_case_attrs, run_case,
                                       study_dataset)

from test_multi import BASE
from test_multi_inference import PRIORS

MODEL = BASE + """
[dampers]
mass_budget = 0.03
[dampers.a]
floor = 10
[dampers.b]
floor = 8
""" + PRIORS.replace("iterations = 300", "iterations = 600").replace("chains = 1", "chains = 2")

STUDY = """
[study]
model = "two.toml"
seed = 3
[study.axes]
{axes}
"""


def _study(tmp_path, axes='"dampers.b.floor" = [6, 8]\n"dampers.mass_budget" = [0.02, 0.03]', model=MODEL,
           extra=""):
    (tmp_path / "two.toml").write_text(model)
    p = tmp_path / "study.toml"
    p.write_text(STUDY.format(axes=axes).replace("seed = 3\n", "seed = 3\n" + extra))
    return p


def test_a_study_of_two_dampers_has_their_parameters_and_the_damper_axes(tmp_path):
    st = load_study(_study(tmp_path))
    assert st.params == ("v_1", "k_d_a", "c_d_a", "k_d_b", "c_d_b", "m_d_a", "m_d_b")
    assert st.damper_names == ("a", "b")
    assert [c.id for c in st.cases] == ["floor=6__mass_budget=0.02", "floor=6__mass_budget=0.03",
                                        "floor=8__mass_budget=0.02", "floor=8__mass_budget=0.03"]
    m = load_model_text(st.model_text, st.model_path, overrides=st.cases[2].overrides, dampers_ok=True)
    assert m.dampers.floors == (10, 8) and m.dampers.mass_budget == 0.02
    check_cases(st)  # sample's own checks of each case
    every = load_study(_study(tmp_path, axes='"dampers.b.floor" = "all"'))
    assert [c.values["floor"] for c in every.cases] == [str(f) for f in range(1, 11)]


@pytest.mark.parametrize("axes,model,extra,msg", [
    ('"dampers" = [{ a = { floor = 10 }, b = { floor = 8 } }, { a = { floor = 10 }, b = { floor = 8 }, '
     'c = { floor = 5 } }]', MODEL, "", "has the parameters (m_d_a, k_d_a, c_d_a, m_d_b, k_d_b, c_d_b, m_d_c"),
    ('"dampers.b.floor" = [6]', MODEL.replace("floor = 8\n", "floor = 8\nfloors = [6, 8]\n"), "",
     '[dampers.b] floors: a study compares fixed floors case by case; give the floor as an axis'),
    ('"dampers.b.floor" = [6]', MODEL, 'sampler = "nuts"\n', 'runs the hand-written MH (sampler = "mh") so far'),
    ('"dampers.mass_budget" = [0.02, 1.5]', MODEL, "", '[study.axes] "dampers.mass_budget" = 1.5'),
])
def test_bad_studies_of_several_dampers_are_one_line_exit_2(tmp_path, capsys, axes, model, extra, msg):
    p = _study(tmp_path, axes=axes, model=model, extra=extra)
    with pytest.raises(StudyError) as e:
        load_study(p)
    assert msg in str(e.value) and "\n" not in str(e.value)
    assert main(["study", str(p), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    assert msg in capsys.readouterr().err and not (tmp_path / "out").exists()


def test_cases_are_k_damper_runs_and_study_nc_holds_each_dampers_design(tmp_path):
    """Two cases run as a worker runs them (run_case, no Dask): the case file is the K-damper MH run of the case's
    model; its summary's design is the posterior mean of its own draws (masses from the stick-breaking fractions,
    tuning ratio sqrt(k/m)/ω₁), simulated; the prior moments are the closed forms; study.nc holds them."""
    from tmd_bayes.inference.multi import masses_of
    from tmd_bayes.inference.multi_run import sample_mh_multi
    from tmd_bayes.physics.simulate import simulate
    from tmd_bayes.physics.structure import MEGA, TMD, modal_analysis
    from tmd_bayes.report.study import write_study_page

    st = load_study(_study(tmp_path, model=MODEL.replace("iterations = 600", "iterations = 300")))
    picked = [st.cases[1], st.cases[2]]
    (tmp_path / "out" / "cases").mkdir(parents=True)
    summaries = {}
    for c in picked:
        res = run_case(c.id, st.model_text, st.model_path, c.overrides, st.sampler)
        f = tmp_path / "out" / "cases" / f"{c.id}.nc"
        f.write_bytes(res.netcdf)
        assert read_case_attrs(f)["intact"]
        s = summaries[c.id] = res.summary
        model = load_model_text(st.model_text, st.model_path, overrides=c.overrides, dampers_ok=True)
        ref = sample_mh_multi(model, processes=1, progress=False)
        with xr.open_dataset(f, group="posterior", engine="h5netcdf") as post:
            for p in st.params:
                np.testing.assert_array_equal(post[p].values, ref.posterior[p].values, err_msg=p)
        ds_ = model.dampers
        b = ds_.mass_budget
        draws = np.stack([ref.posterior[p].values for p in ("v_1", "k_d_a", "c_d_a", "k_d_b", "c_d_b")], -1)
        draws = draws.reshape(-1, 5)
        m = masses_of(draws, 2, b).mean(axis=0)
        kd, cd = draws[:, [1, 3]].mean(axis=0), draws[:, [2, 4]].mean(axis=0)
        bld = model.building
        tm = [TMD(m[i] * bld.total_mass, kd[i] * MEGA, cd[i] * MEGA, f) for i, f in enumerate(ds_.floors)]
        w1 = modal_analysis(bld).omega[0]
        np.testing.assert_allclose(s["dampers"]["m_d"], m, rtol=1e-12)
        assert sum(s["dampers"]["m_d"]) == pytest.approx(b, rel=1e-12)
        np.testing.assert_allclose(s["dampers"]["tuning_ratio"], [math.sqrt(t.stiffness / t.mass) / w1 for t in tm],
                                   rtol=1e-12)
        np.testing.assert_allclose(s["dampers"]["damping_ratio"],
                                   [t.damping / (2 * math.sqrt(t.stiffness * t.mass)) for t in tm], rtol=1e-12)
        r0, r = simulate(bld, None, model.record()), simulate(bld, tuple(tm), model.record())
        d = s["designs"]["mean"]
        assert d["peak_m"] == pytest.approx(r.peak(), rel=1e-10)
        assert d["peak_reduction_pct"] == pytest.approx(100 * (1 - r.peak() / r0.peak()), rel=1e-9)
        assert all(math.isnan(v) for v in s["designs"]["mode_bin"].values() if isinstance(v, float))
        # prior moments: v_1 ~ Beta(1, 1); m_d,i = b s_i with s_1 ~ U(0, 1) (Dirichlet(1, 1))
        pm = dict(zip(s["params"], zip(s["prior_mean"], s["prior_sd"])))
        assert pm["v_1"] == pytest.approx((0.5, math.sqrt(1 / 12)), rel=1e-12)
        assert pm["m_d_a"] == pytest.approx((b / 2, b * math.sqrt(1 / 12)), rel=1e-12)
    ds = study_dataset(st, summaries)
    assert list(ds["param"].values) == list(st.params) and list(ds["damper"].values) == ["a", "b"]
    for c in picked:
        np.testing.assert_array_equal(ds["damper_tuning_ratio"].values[c.index], summaries[c.id]["dampers"]
                                      ["tuning_ratio"])
        np.testing.assert_array_equal(ds["mean"].values[c.index], summaries[c.id]["mean"])
    assert set(ds["status"].values.ravel()) <= {"ok", "not converged", "missing"}
    out = tmp_path / "out"
    marg = case_marginals(st, out, summaries)
    assert [len(panel) for _, panel in marg] == [7, 7]
    page = write_study_page(ds, out, marginals=marg).read_text()
    assert "f (a)" in page and "k_d_b mean" in page and (out / "study_dampers.png").is_file()


@pytest.mark.slow  # a real LocalCluster (~30 s)
def test_study_command_of_two_dampers_on_a_local_cluster(tmp_path, capsys):
    p = _study(tmp_path, axes='"dampers.b.floor" = [6, 8]')
    assert main(["study", str(p), "--out", str(tmp_path / "out"), "--workers", "1", "--no-progress"]) == 0
    with xr.open_dataset(tmp_path / "out" / "study.nc", engine="h5netcdf") as ds:
        assert ds["damper_floor"].values.tolist() == [[10, 6], [10, 8]]
        assert np.isfinite(ds["peak_reduction_pct"].sel(design="mean").values).all()
    assert (tmp_path / "out" / "index.html").is_file()
