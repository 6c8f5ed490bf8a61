"""Several dampers over a record suite: the K-damper suite likelihood (MH and PyMC), simulate over a suite,
and ``tmd-bayes robust`` with [dampers]."""

import csv

import numpy as np
import pytest

from tmd_bayes.cli import main
from tmd_bayes.config import load_model
from tmd_bayes.inference.likelihood import STATUS_OK, STATUS_OUT_OF_SUPPORT
from tmd_bayes.inference.multi import MultiLikelihood, MultiSuiteLikelihood, share_fractions
from tmd_bayes.inference.suite import SuiteLikelihood
from tmd_bayes.physics.integrators import rk4_reference
from tmd_bayes.physics.records import GroundMotion
from tmd_bayes.physics.structure import MEGA, TMD, Building, state_space
from tmd_bayes.physics.suites import RecordSuite

from test_multi import independent_matrices


def _records(seed=7, k=3):
    """Short synthetic records at different steps and lengths (filtered noise, m/s^2)."""
    rng = np.random.default_rng(seed)
    out = []
    for i, (dt, n) in enumerate(zip((0.01, 0.02, 0.005), (500, 300, 800))):
        a = np.convolve(rng.standard_normal(n), np.hanning(15), mode="same")
        out.append(GroundMotion(a / np.max(np.abs(a)) * 3.0, dt, f"rec{i}"))
    return RecordSuite("synthetic", tuple(out[:k]))


def _dense_ll(b, tmds, rec, sigma):
    """-Σ x_top² / (2σ²) of the reference RK4 loop on an independently assembled M, C, K."""
    A, B = state_space(*independent_matrices(b, tmds))
    z = rk4_reference(A, B, rec.acc, rec.dt, 1)[:, b.n_floors - 1]
    return -float(np.dot(z, z)) / (2 * sigma ** 2)


B6 = Building.with_period(6, 360e3, 0.6, 6.2e6)


@pytest.mark.parametrize("aggregate", ["sum", "normalized"])
@pytest.mark.parametrize("budget", [None, 0.03])
def test_k_damper_suite_likelihood_is_the_aggregate_of_independent_dense_records(aggregate, budget):
    suite = _records()
    floors = (6, 3)
    L = MultiSuiteLikelihood(B6, suite, 0.05, aggregate=aggregate, threads=2, floors=floors, mass_budget=budget)
    one = SuiteLikelihood(B6, suite, 0.05, aggregate=aggregate, threads=1)  # its J0 (the no-damper misfit)
    m = np.array([0.012, 0.018])
    kd, cd = np.array([1.7, 2.1]), np.array([0.09, 0.12])
    theta = np.column_stack([m, kd, cd]).ravel() if budget is None else \
        np.concatenate([share_fractions(m / m.sum()), np.column_stack([kd, cd]).ravel()])
    if budget is not None:
        m = m / m.sum() * budget
    tmds = [TMD(mi * B6.total_mass, k * MEGA, c * MEGA, f) for mi, k, c, f in zip(m, kd, cd, floors)]
    dense = np.array([_dense_ll(B6, tmds, r, 0.05) for r in suite])
    w = np.ones(3) if aggregate == "sum" else 1.0 / one.no_tmd_misfit
    pw, st = L.pointwise(theta)
    assert st == STATUS_OK
    np.testing.assert_allclose(pw, dense * w, rtol=1e-9)
    ll, st = L.evaluate(theta)
    assert st == STATUS_OK and ll == pytest.approx(float(np.sum(dense * w)), rel=1e-9)
    # each record's term is its own MultiLikelihood's, weighted: the aggregate is the suite's own
    for i, r in enumerate(suite):
        assert pw[i] == MultiLikelihood(B6, r, floors, 0.05, 1, budget).evaluate(theta)[0] * L.weights[i]
    tot, sts = L.loglike_batch(np.vstack([theta, theta * 0 - 1]))
    assert tot[0] == ll and sts[1] == STATUS_OUT_OF_SUPPORT and tot[1] == -np.inf
    assert L.evaluate(theta[:-1])[1] == STATUS_OUT_OF_SUPPORT


@pytest.mark.parametrize("aggregate", ["sum", "normalized"])
def test_two_identical_halves_reproduce_the_single_damper_suite_likelihood(aggregate):
    suite = _records()
    half = np.array([0.015, 1.85645, 0.0985])
    L2 = MultiSuiteLikelihood(B6, suite, 0.2, aggregate=aggregate, floors=(5, 5))
    L1 = SuiteLikelihood(B6, suite, 0.2, tmd_floor=5, aggregate=aggregate)
    for scale in (1.0, 0.8, 1.3):
        th = half * [1.0, scale, scale]
        ll2, st2 = L2.evaluate(np.concatenate([th, th]))
        ll1, st1 = L1.evaluate(2 * th)
        assert st1 == st2 == STATUS_OK
        assert ll2 == pytest.approx(ll1, rel=1e-9)
        np.testing.assert_allclose(L2.pointwise(np.concatenate([th, th]))[0], L1.pointwise(2 * th)[0], rtol=1e-9)


def test_k_damper_suite_gradient_is_the_weighted_sum_and_matches_finite_differences():
    suite = _records(k=2)
    L = MultiSuiteLikelihood(B6, suite, 0.05, aggregate="normalized", floors=(6, 2), mass_budget=0.03)
    theta = np.array([0.4, 1.6, 0.08, 2.2, 0.12])
    ll, g, st = L.loglike_and_grad(theta)
    assert st == STATUS_OK and g.shape == (5,)
    assert ll == pytest.approx(L.evaluate(theta)[0], rel=1e-10)
    parts = [m.loglike_and_grad(theta) for m in L.members]
    np.testing.assert_allclose(g, sum(w * p[1] for w, p in zip(L.weights, parts)), rtol=1e-12)
    for j in range(theta.size):
        h = 1e-5 * abs(theta[j])
        e = np.zeros_like(theta)
        e[j] = h
        fd = (L.evaluate(theta + e)[0] - L.evaluate(theta - e)[0]) / (2 * h)
        assert g[j] == pytest.approx(fd, rel=2e-5, abs=1e-6 * np.abs(g).max()), j
    v, g2, st2 = L.value_and_grad(theta)
    assert st2 == STATUS_OK and v == L.evaluate(theta)[0]
    np.testing.assert_allclose(g2, g, rtol=1e-12)
    assert L.loglike_and_grad(-theta)[2] == STATUS_OUT_OF_SUPPORT


def test_the_shared_eigen_solve_is_bit_identical_to_each_records_own_path_fallbacks_included():
    from tmd_bayes.physics.fast_multi_suite import FastMultiSuite

    suite = _records()
    floors = (6, 3)
    L = MultiSuiteLikelihood(B6, suite, 0.05, aggregate="sum", threads=2, floors=floors)
    singles = [MultiLikelihood(B6, r, floors, 0.05) for r in suite]
    mt = B6.total_mass
    thetas = [np.array([0.012, 1.7, 0.09, 0.018, 2.1, 0.12]),
              np.array([0.02, 0.5 * mt / 1e6 / 180, 0.5, 0.01, 1.9, 0.1]),   # overdamped on its own: the fallback
              np.array([0.0005, 40.0, 0.01, 0.01, 1.9, 0.1])]               # a stiff, light damper: RK4-unstable
    seen = set()
    for th in thetas:
        fs = FastMultiSuite(B6, tuple(suite), floors)
        shared = fs.sumsq(L.members[0].theta_si(th))
        own = [m.evaluate(th) for m in singles]
        pw, st = L.pointwise(th)
        first_bad = next((s for _, s in own if s != STATUS_OK), STATUS_OK)
        assert st == first_bad
        if st == STATUS_OK:
            np.testing.assert_array_equal(pw, [v for v, _ in own])  # bit for bit
        seen.add("fallback" if shared is None else int(np.max(shared[0])))
        assert L.evaluate(th)[0] == (sum(v for v, _ in own) if st == STATUS_OK else -np.inf)
    assert seen == {0, "fallback", 2}  # the shared path, the fallback and an RK4-unstable record were all met
    tot, sts = L.loglike_batch(np.vstack(thetas))
    assert tot[0] == L.evaluate(thetas[0])[0] and sts[2] == 2


def test_with_suite_keeps_the_dampers():
    suite = _records()
    L = MultiSuiteLikelihood(B6, suite, 0.2, floors=(6, 3), mass_budget=0.03)
    sub = L.with_suite(RecordSuite("two", tuple(suite)[:2]))
    assert type(sub) is MultiSuiteLikelihood and sub.floors == (6, 3) and sub.mass_budget == 0.03
    th = np.array([0.5, 1.8, 0.1, 1.9, 0.1])
    assert sub.pointwise(th)[0].shape == (2,)


# ---- the commands on a model file with two dampers and a small suite ----------------------------------------
SUITE_TWO = """
[building]
floors = 4
floor_mass_t = 360.0
story_stiffness_MN_per_m = 650.0
story_damping_MNs_per_m = 6.2

[record]
suite = "recs/*.AT2"

[dampers]
mass_budget = 0.03

[dampers.top]
floor = 4
initial = {{ m_d = 0.015, k_d = 3.0, c_d = 0.1 }}
[dampers.top.cases.split]
mass_fraction = 0.015
stiffness_MN_per_m = 3.1
damping_MNs_per_m = 0.1

[dampers.low]
floor = {low}
initial = {{ m_d = 0.015, k_d = 3.0, c_d = 0.1 }}
[dampers.low.cases.split]
mass_fraction = 0.015
stiffness_MN_per_m = 3.3
damping_MNs_per_m = 0.12

[likelihood]
sigma_m = 0.2
{likelihood}

[priors.m_d]
family = "truncnormal"
mu = 0.015
sd = 0.01
[priors.k_d]
family = "truncnormal"
mu = 3.0
sd = 1.0
[priors.c_d]
family = "truncnormal"
mu = 0.1
sd = 0.05

[sampler]
iterations = 200
burn = 0.25
chains = 2
seed = 11
step = {{ m_d = 0.002, k_d = 0.05, c_d = 0.01 }}
"""


def _suite_two(tmp_path, low=2, likelihood=""):
    from test_suites import _short_at2

    _short_at2(tmp_path / "recs")
    p = tmp_path / "two.toml"
    p.write_text(SUITE_TWO.format(low=low, likelihood=likelihood))
    return p


def test_simulate_two_dampers_over_a_suite(tmp_path, capsys):
    from tmd_bayes.physics.multi_outputs import multi_histories

    p = _suite_two(tmp_path)
    out = tmp_path / "long.csv"
    assert main(["simulate", str(p), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "2 records" in text and "median" in text and "d1@fl4" in text and "d2@fl2" in text
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 2 * 2  # none, split on each record
    from tmd_bayes.design.robust import CSV_COLUMNS

    head = out.read_text().splitlines()[0].split(",")
    assert head[:len(CSV_COLUMNS)] == list(CSV_COLUMNS)  # the single-damper suite's columns first
    assert "peak_stroke_m[d1@fl4]" in head and "k_d_MN_per_m[d2@fl2]" in head
    model = load_model(p, dampers_ok=True)
    for i, rec in enumerate(model.suite()):
        tmds = model.damper_tmds("split")
        A, B = state_space(*independent_matrices(model.building, tmds))
        z = rk4_reference(A, B, rec.acc, rec.dt, 1)
        top = z[:, model.building.n_floors - 1]
        row = next(r for r in rows if r["record"] == rec.name and r["design"] == "split")
        assert float(row["peak_m"]) == pytest.approx(np.max(np.abs(top)), rel=1e-8)
        assert float(row["rms_m"]) == pytest.approx(np.sqrt(np.mean(top ** 2)), rel=1e-8)
        for j, (lab, t) in enumerate(zip(("d1@fl4", "d2@fl2"), tmds)):  # stroke x_d,j - x_f(j)
            st = np.max(np.abs(z[:, 4 + j] - z[:, t.floor - 1]))
            assert float(row[f"peak_stroke_m[{lab}]"]) == pytest.approx(st, rel=1e-8)
        assert float(row["m_d_fraction"]) == pytest.approx(0.03) and row["k_d_MN_per_m"] == ""
        assert float(row["peak_stroke_m"]) == pytest.approx(max(float(row["peak_stroke_m[d1@fl4]"]),
                                                                float(row["peak_stroke_m[d2@fl2]"])), rel=1e-12)
        none = next(r for r in rows if r["record"] == rec.name and r["design"] == "none")
        out0, _ = multi_histories(model.building, None, rec, ["top_displacement"])
        assert float(none["peak_m"]) == pytest.approx(np.max(np.abs(out0["top_displacement"])), rel=1e-8)
    peaks = [float(r["peak_m"]) for r in rows if r["design"] == "split"]
    line = next(ln for ln in text.splitlines() if ln.startswith("split ") and "%" in ln)
    assert f"{np.median(peaks):9.4f}" in line
    # the same CSV may be written again (it is ours), a plot is refused
    assert main(["simulate", str(p), "--out", str(out)]) == 0
    capsys.readouterr()
    assert main(["simulate", str(p), "--plot", str(tmp_path / "x.png")]) == 2
    assert "--plot" in capsys.readouterr().err


def test_sample_two_dampers_over_a_suite_mh(tmp_path, capsys):
    import arviz as az

    from tmd_bayes.inference.multi import likelihood_from_model, parameter_names

    p = _suite_two(tmp_path)
    out = tmp_path / "run.nc"
    assert main(["sample", str(p), "--iterations", "120", "--chains", "2", "--processes", "1", "--out", str(out),
                 "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "posterior-mean design over the 2 records" in text and "peak median" in text
    idata = az.from_netcdf(out)
    model = load_model(p, dampers_ok=True)
    names = parameter_names(model.dampers)
    ll = idata.log_likelihood["top_displacement"].values
    assert ll.shape[-1] == 2 and list(idata.log_likelihood.record.values) == model.suite().ids
    np.testing.assert_allclose(ll.sum(axis=-1), idata.sample_stats["lp_data"].values, rtol=1e-12)
    lk = likelihood_from_model(model)
    assert isinstance(lk, MultiSuiteLikelihood)
    th = np.array([float(idata.posterior[n].values[0, -1]) for n in names])
    assert lk.evaluate(th)[0] == pytest.approx(float(idata.sample_stats["lp_data"].values[0, -1]), rel=1e-12)
    # the report of the run: the posterior-mean design's medians over the records
    from tmd_bayes.inference.multi import mean_design

    assert main(["report", str(out), "--out", str(tmp_path / "rep")]) == 0
    capsys.readouterr()
    rows = list(csv.DictReader((tmp_path / "rep" / "designs.csv").open()))
    design, _ = mean_design(idata, model.dampers)
    tmds = model.dampers.tmds(model.building, design)
    peaks = []
    for rec in model.suite():
        A, B = state_space(*independent_matrices(model.building, tmds))
        peaks.append(np.max(np.abs(rk4_reference(A, B, rec.acc, rec.dt, 1)[:, 3])))
    assert float(rows[0]["peak_m"]) == pytest.approx(np.median(peaks), rel=1e-9)
    assert "record suite" in (tmp_path / "rep" / "index.html").read_text()


def test_pymc_op_on_a_k_damper_suite_has_the_summed_exact_gradient(tmp_path):
    import pytensor
    import pytensor.tensor as pt

    from tmd_bayes.inference.pymc_model import LogLikeGradOp
    from tmd_bayes.inference.pymc_multi import pymc_problem

    model = load_model(_suite_two(tmp_path), dampers_ok=True)
    pr = pymc_problem(model, "nuts")
    assert isinstance(pr.likelihood, MultiSuiteLikelihood)
    x = pt.dvector("x")
    ll = LogLikeGradOp(pr.likelihood)(x)[0]
    f = pytensor.function([x], [ll, pytensor.grad(ll, x)])
    th = np.array(pr.initial, dtype=float)
    v, g = f(th)
    assert float(v) == pr.likelihood.evaluate(th)[0]  # the value is the suite's (rank-K fast path per record)
    fd = np.empty_like(th)
    for j in range(th.size):
        e = np.zeros_like(th)
        e[j] = 1e-5 * abs(th[j])
        fd[j] = (pr.likelihood.evaluate(th + e)[0] - pr.likelihood.evaluate(th - e)[0]) / (2 * e[j])
    np.testing.assert_allclose(g, fd, rtol=2e-5, atol=1e-6 * np.abs(fd).max())


@pytest.mark.parametrize("sampler", ["metropolis", pytest.param("nuts", marks=pytest.mark.slow)])
def test_sample_pymc_on_a_k_damper_suite(tmp_path, capsys, sampler):
    import arviz as az

    p = _suite_two(tmp_path)
    out = tmp_path / "run.nc"
    assert main(["sample", str(p), "--sampler", sampler, "--draws", "20", "--tune", "20", "--chains", "2",
                 "--processes", "1", "--out", str(out), "--no-progress"]) == 0
    assert "posterior-mean design over the 2 records" in capsys.readouterr().out
    idata = az.from_netcdf(out)
    ll = idata.log_likelihood["top_displacement"].values
    np.testing.assert_allclose(ll.sum(axis=-1), idata.sample_stats["lp_data"].values, rtol=1e-12)
    np.testing.assert_allclose(idata.posterior["m_d_top"].values + idata.posterior["m_d_low"].values, 0.03,
                               rtol=1e-12)


# ---- tmd-bayes robust with [dampers] --------------------------------------------------------------------------
def _single_of(tmp_path, text):
    """The same model on one record of its suite (recs/r0.AT2)."""
    p = tmp_path / "single.toml"
    p.write_text(text.replace('suite = "recs/*.AT2"', 'path = "recs/r0.AT2"'))
    return p


def _with_components(model):
    """The model's suite with the records labelled as components 'a' and 'b' (the cross-validation's split)."""
    from tmd_bayes.physics.records import GroundMotion as GM

    recs = tuple(GM(r.acc, r.dt, r.name, r.source, r.units_in, r.sha256, {"component": c})
                 for r, c in zip(model.suite(), "ab"))
    object.__setattr__(model, "_suite", RecordSuite("labelled", recs))
    return model


def test_robust_with_two_dampers(tmp_path):
    from tmd_bayes.inference.multi import mean_design
    from tmd_bayes.inference.multi_run import sample_mh_multi
    from tmd_bayes.workflows.mtmd import classical_mtmd
    from tmd_bayes.workflows.robust import (DEN_HARTOG_ONE, H2_ONE, MTMD_RULE, RobustSettings, design_table,
                                            plain_words, robust, write_page)

    p = _suite_two(tmp_path)
    model = _with_components(load_model(p, dampers_ok=True))
    single = load_model(_single_of(tmp_path, p.read_text()), dampers_ok=True)
    s = RobustSettings(iterations=80, chains=2, elcentro_iterations=80, seed=3, processes=1, threads=1)
    res = robust(model, single, s, progress=False)
    assert res.k == 2 and res.names == ("v_1", "k_d_top", "c_d_top", "k_d_low", "c_d_low")
    assert list(res.designs) == ["El Centro posterior", "suite posterior", "split", MTMD_RULE, H2_ONE,
                                 DEN_HARTOG_ONE]
    # the suite design is the posterior mean of the K-damper suite MH with the study's seed
    like = MultiSuiteLikelihood.from_model(model, threads=1)
    again = sample_mh_multi(model, likelihood=like, chains=2, iterations=80, burn=s.burn, seed=s.seed + 1, adapt=True,
                            processes=1, progress=False, pointwise=False)
    np.testing.assert_array_equal(np.array(res.designs["suite posterior"]), mean_design(again, model.dampers)[0])
    assert sum(t[0] for t in res.designs["suite posterior"]) == pytest.approx(0.03, rel=1e-12)
    rule = classical_mtmd(model.building, 0.03, 2, 4)
    np.testing.assert_allclose(np.array(res.designs[MTMD_RULE])[:, 1], [t.stiffness / MEGA for t in rule], rtol=1e-12)
    ev = res.evaluation
    for d, name in enumerate(ev.designs[1:], start=1):  # every design on every record: the dense reference
        th = np.array(res.designs[name])
        tmds = [t for t, row in zip(model.dampers.tmds(model.building, np.where(th == 0, 1.0, th)), th) if row.any()]
        for i, rec in enumerate(model.suite()):
            A, B = state_space(*independent_matrices(model.building, tmds))
            top = rk4_reference(A, B, rec.acc, rec.dt, 1)[:, 3]
            assert ev.peak[d, i] == pytest.approx(np.max(np.abs(top)), rel=1e-8)
    assert set(res.cv["designs"]) == {"'a' posterior", "El Centro posterior", "'b' posterior (in-sample)", "split",
                                      MTMD_RULE, H2_ONE, DEN_HARTOG_ONE}
    assert set(res.gates) == {"El Centro", "suite", "'a' components", "'b' components"}
    rows = design_table(res)
    assert rows[2][0] == "suite posterior" and " / " in rows[2][2]
    assert any("share the same total mass" in line for line in plain_words(res))
    folder = tmp_path / "page"
    folder.mkdir()
    write_page(res, folder)
    head = (folder / "records.csv").read_text().splitlines()[0]
    assert "peak_stroke_m[d2@fl2]" in head and (folder / "dampers.csv").is_file()
    assert "computed for the highest of the dampers" in (folder / "index.html").read_text()


ONE_TMD = """
[tmd]
floor = 4
[tmd.reference]
mass_fraction = 0.03
stiffness_MN_per_m = 6.0
damping_MNs_per_m = 0.2
"""

ONE_DAMPERS = """
[dampers.top]
floor = 4
[dampers.top.cases.reference]
mass_fraction = 0.03
stiffness_MN_per_m = 6.0
damping_MNs_per_m = 0.2
"""


def test_robust_with_one_damper_in_dampers_is_the_single_damper_study_bit_for_bit(tmp_path):
    from test_suites import _short_at2

    from tmd_bayes.workflows.robust import RobustSettings, design_table, robust

    _short_at2(tmp_path / "recs")
    head, rest = SUITE_TWO.split("[dampers]", 1)
    tail = "[likelihood]" + rest.split("[likelihood]", 1)[1].format(likelihood="")
    tail = tail.replace("[sampler]", "[sampler]\ninitial = { m_d = 0.03, k_d = 6.0, c_d = 0.2 }")
    out = {}
    for label, section in (("tmd", ONE_TMD), ("dampers", ONE_DAMPERS)):
        text = head + section + tail
        p = tmp_path / f"{label}.toml"
        p.write_text(text)
        model = _with_components(load_model(p, dampers_ok=True))
        assert model.dampers is None  # one damper on a fixed floor: today's single-damper model
        single = load_model(_single_of(tmp_path, text), dampers_ok=True)
        s = RobustSettings(iterations=60, chains=2, elcentro_iterations=60, seed=5, processes=1, threads=1)
        out[label] = robust(model, single, s, progress=False)
    a, b = out["tmd"], out["dampers"]
    assert a.designs == b.designs and list(a.designs) == ["El Centro posterior", "suite posterior", "literature TMD",
                                                          "H2", "Den Hartog"]
    for f in ("peak", "rms", "drift_env", "acc_env", "stroke"):
        np.testing.assert_array_equal(getattr(a.evaluation, f), getattr(b.evaluation, f))
    np.testing.assert_array_equal(a.draws["El Centro"], b.draws["El Centro"])
    assert design_table(a) == design_table(b) and a.elcentro == b.elcentro
    assert a.cv["designs"] == b.cv["designs"]



def test_robust_with_two_dampers_has_the_one_damper_classical_rows_of_the_single_damper_study(tmp_path):
    """The K-damper robust table's "H2 (one damper)" and "Den Hartog (one damper)" rows: one damper of the
    dampers' whole mass budget (3 %) on their highest floor (4), equal to the rows "H2" and "Den Hartog" of the
    single-damper study of a [tmd] model with that damper (mass 3 %, floor 4): the same θ, and responses (the
    dense K-damper RK4 map with one damper against the single damper's compiled RK4) equal to rounding, record by
    record, over all records, on the 'b' components and on El Centro's record."""
    from test_suites import _short_at2

    from tmd_bayes.workflows.robust import (CV_HEADER, DEN_HARTOG_ONE, DESIGN_HEADER, H2_ONE, RobustSettings,
                                            cv_table, damper_rows, design_table, robust, write_page)

    p = _suite_two(tmp_path)
    model = _with_components(load_model(p, dampers_ok=True))
    single = load_model(_single_of(tmp_path, p.read_text()), dampers_ok=True)
    s = RobustSettings(iterations=40, chains=2, elcentro_iterations=40, seed=3, processes=1, threads=1)
    k_res = robust(model, single, s, progress=False)
    head, rest = SUITE_TWO.split("[dampers]", 1)
    text = head + ONE_TMD + "[likelihood]" + rest.split("[likelihood]", 1)[1].format(likelihood="").replace(
        "[sampler]", "[sampler]\ninitial = { m_d = 0.03, k_d = 6.0, c_d = 0.2 }")
    (tmp_path / "one").mkdir()
    p1 = tmp_path / "one" / "tmd.toml"
    _short_at2(tmp_path / "one" / "recs")
    p1.write_text(text)
    one = robust(_with_components(load_model(p1)), load_model(_single_of(tmp_path / "one", text)),
                 RobustSettings(iterations=20, chains=2, elcentro_iterations=20, seed=3, processes=1, threads=1),
                 progress=False)
    k_rows = {r[0]: r for r in design_table(k_res)}
    one_rows = {r[0]: r for r in design_table(one)}
    k_cv = {r[0]: r for r in cv_table(k_res)}
    one_cv = {r[0]: r for r in cv_table(one)}
    for multi, plain in ((H2_ONE, "H2"), (DEN_HARTOG_ONE, "Den Hartog")):
        assert k_res.designs[multi] == (one.designs[plain], (0.0, 0.0, 0.0))  # the damper on floor 4, none on 2
        assert one.designs[plain][0] == 0.03
        a, b = k_res.evaluation, one.evaluation
        i, j = a.index(multi), b.index(plain)
        for f in ("peak", "rms", "stroke"):
            np.testing.assert_allclose(getattr(a, f)[i], getattr(b, f)[j], rtol=1e-9, err_msg=f)
        np.testing.assert_allclose(a.strokes[i, :, 0], b.stroke[j], rtol=1e-9)
        assert np.isnan(a.strokes[i, :, 1]).all()  # no damper on floor 2
        # the table row: the same mass, the top damper's k_d and c_d, "-" for the other, the same numbers after
        kr, orow = k_rows[multi], one_rows[plain]
        assert kr[1] == orow[1] and kr[2] == f"{orow[2]:.4g} / -" and kr[3] == f"{orow[3]:.4g} / -"
        assert DESIGN_HEADER[4:6] == ["peak median [m]", "RMS median [m]"]
        np.testing.assert_allclose(kr[4:6], orow[4:6], rtol=1e-9)
        assert kr[6:] == orow[6:]  # median and 84th-percentile reductions, El Centro: as printed
        assert k_res.elcentro[multi] == pytest.approx(one.elcentro[plain], rel=1e-9)
        assert CV_HEADER[4] == "peak red. on 'b' (median)" and k_cv[multi][4:] == one_cv[plain][4:]
    assert [r[:3] for r in damper_rows(k_res) if r[0] == H2_ONE] == [[H2_ONE, "d1@fl4", 4]]
    folder = tmp_path / "page"
    folder.mkdir()
    write_page(k_res, folder)
    rows = [r for r in csv.DictReader((folder / "records.csv").open()) if r["design"] == DEN_HARTOG_ONE]
    assert len(rows) == len(model.suite()) and all(r["k_d_MN_per_m[d2@fl2]"] == "" == r["peak_stroke_m[d2@fl2]"]
                                                    and float(r["m_d_fraction[d1@fl4]"]) == 0.03 for r in rows)
    assert "ONE damper of the same total mass" in (folder / "index.html").read_text()


@pytest.mark.parametrize("command, msg", [
    (["sample", "--sampler", "metropolis", "--draws", "5", "--tune", "5"], "suite with a placed damper"),
    (["simulate"], "placed damper"),
    (["robust", "--iterations", "50"], "fixed floors only"),
])
def test_a_placed_damper_over_a_suite_is_refused_with_exit_2(tmp_path, capsys, command, msg):
    p = _suite_two(tmp_path)
    p.write_text(p.read_text().replace("[dampers.low]\nfloor = 2\n", "[dampers.low]\nfloor = 2\nfloors = [1, 2, 3]\n"))
    args = [command[0], str(p), *command[1:]]
    if command[0] == "robust":
        args += ["--single", str(_single_of(tmp_path, p.read_text())), "--out", str(tmp_path / "rb")]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert msg in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "rb").exists()


def test_robust_cli_with_two_dampers_writes_the_page(tmp_path, capsys):
    p = _suite_two(tmp_path)
    single = _single_of(tmp_path, p.read_text())
    out = tmp_path / "rb"
    assert main(["robust", str(p), "--single", str(single), "--iterations", "40", "--elcentro-iterations", "40",
                 "--out", str(out), "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "MTMD rule" in text and "suite posterior" in text and "NOT CONVERGED" in text
    rows = list(csv.DictReader((out / "designs.csv").open()))
    assert [r["design"] for r in rows] == ["none", "El Centro posterior", "suite posterior", "split", "MTMD rule",
                                           "H2 (one damper)", "Den Hartog (one damper)"]
    assert float(rows[3]["m_d [-]"]) == pytest.approx(0.03) and rows[3]["k_d [MN/m]"] == "3.1 / 3.3"


@pytest.mark.parametrize("method", ["exact", "newmark"])
def test_simulate_two_dampers_over_a_suite_with_another_integrator(tmp_path, capsys, method):
    from tmd_bayes.physics.simulate import simulate

    p = _suite_two(tmp_path)
    out = tmp_path / "long.csv"
    assert main(["simulate", str(p), "--method", method, "--out", str(out)]) == 0
    assert f"method: {method}" in capsys.readouterr().out
    rows = list(csv.DictReader(out.open()))
    model = load_model(p, dampers_ok=True)
    rec = model.suite()[1]
    r = simulate(model.building, model.damper_tmds("split"), rec, method=method)
    row = next(x for x in rows if x["record"] == rec.name and x["design"] == "split")
    assert float(row["peak_m"]) == pytest.approx(r.peak(), rel=1e-8)
    assert float(row["peak_stroke_m[d2@fl2]"]) == pytest.approx(np.max(np.abs(r.quantity("stroke")[:, 1])), rel=1e-8)


def test_one_damper_in_dampers_over_a_suite_simulates_and_samples_as_tmd_bit_for_bit(tmp_path, capsys):
    import arviz as az
    from test_suites import _short_at2

    _short_at2(tmp_path / "recs")
    head, rest = SUITE_TWO.split("[dampers]", 1)
    tail = "[likelihood]" + rest.split("[likelihood]", 1)[1].format(likelihood="")
    tail = tail.replace("[sampler]", "[sampler]\ninitial = { m_d = 0.03, k_d = 6.0, c_d = 0.2 }")
    texts, runs = {}, {}
    for label, section in (("tmd", ONE_TMD), ("dampers", ONE_DAMPERS)):
        p = tmp_path / f"{label}.toml"
        p.write_text(head + section + tail)
        assert main(["simulate", str(p), "--out", str(tmp_path / f"{label}.csv")]) == 0
        texts[label] = capsys.readouterr().out
        assert main(["sample", str(p), "--iterations", "60", "--processes", "1", "--no-progress",
                     "--out", str(tmp_path / f"{label}.nc")]) == 0
        capsys.readouterr()
        runs[label] = az.from_netcdf(tmp_path / f"{label}.nc")
    assert (tmp_path / "tmd.csv").read_text() == (tmp_path / "dampers.csv").read_text()
    assert texts["tmd"].splitlines()[1:-1] == texts["dampers"].splitlines()[1:-1]
    a, b = runs["tmd"], runs["dampers"]
    for n in ("m_d", "k_d", "c_d"):
        np.testing.assert_array_equal(a.posterior[n].values, b.posterior[n].values)
    np.testing.assert_array_equal(a.sample_stats["lp_data"].values, b.sample_stats["lp_data"].values)
    np.testing.assert_array_equal(a.log_likelihood["top_displacement"].values,
                                  b.log_likelihood["top_displacement"].values)
