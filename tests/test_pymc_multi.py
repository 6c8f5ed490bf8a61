"""PyMC with several dampers and with the damper's floor as a categorical (tmd_bayes.inference.pymc_multi)."""

import math

import numpy as np
import pytensor
import pytensor.tensor as pt
import pytest

from tmd_bayes.cli import main
from tmd_bayes.config import load_model
from tmd_bayes.inference.likelihood import STATUS_OK
from tmd_bayes.inference.pymc_model import LogLikeGradOp
from tmd_bayes.inference.pymc_multi import PlacementOp, pymc_problem

PRIORS = """
[priors.m_d]
family = "truncnormal"
mu = 0.03
sd = 0.01
[priors.k_d]
family = "truncnormal"
mu = 3.7
sd = 1.5
[priors.c_d]
family = "truncnormal"
mu = 0.2
sd = 0.1
[sampler]
iterations = 20000
burn = 0.1
chains = 2
seed = 3
"""

BUILDING = """
[building]
floors = 3
floor_mass_t = 360.0
story_stiffness_MN_per_m = 650.0
story_damping_MNs_per_m = 6.2
[record]
path = "rec.txt"
dt = {dt}
units = "m/s2"
[likelihood]
sigma_m = 0.01
"""

TWO = """
[dampers]
{budget}
[dampers.a]
floor = 3
initial = {{ m_d = 0.02, k_d = 3.0, c_d = 0.15 }}
[dampers.b]
floor = 2
initial = {{ m_d = 0.01, k_d = 2.5, c_d = 0.1 }}
"""

PLACED = """
[dampers.tmd]
floors = "all"
floor = 3
initial = { m_d = 0.03, k_d = 3.7, c_d = 0.2 }
step = { m_d = 0.01, k_d = 1.0, c_d = 0.08 }
"""


def _write(tmp_path, elcentro, dampers):
    """A 3-story building under the first 2.5 s of El Centro (cheap), with the given [dampers] text."""
    rec = elcentro.segment(2.5)
    np.savetxt(tmp_path / "rec.txt", rec.acc)
    p = tmp_path / "m.toml"
    p.write_text(BUILDING.format(dt=rec.dt) + dampers + PRIORS)
    return p


def _model(tmp_path, elcentro, dampers):
    return load_model(_write(tmp_path, elcentro, dampers), dampers_ok=True)


def _logp_at(pm_model, values: dict) -> float:
    """``model.logp(jacobian=False)`` at a point given in the variables' own (untransformed) space."""
    for rv in pm_model.free_RVs:
        pm_model.set_initval(rv, np.asarray(values[rv.name], dtype=rv.dtype))
    return float(pm_model.compile_logp(jacobian=False)(pm_model.initial_point()))


def _central_differences(f, theta, h=1e-6):
    g = np.empty(theta.size)
    for j in range(theta.size):
        e = np.zeros(theta.size)
        e[j] = h * max(1.0, abs(theta[j]))
        g[j] = (f(theta + e) - f(theta - e)) / (2 * e[j])
    return g


@pytest.mark.parametrize("budget", ["", "mass_budget = 0.03"])
def test_op_gradient_over_every_damper_parameter_matches_finite_differences(tmp_path, elcentro, budget):
    m = _model(tmp_path, elcentro, TWO.format(budget=budget))
    pr = pymc_problem(m, "nuts")
    op = LogLikeGradOp(pr.likelihood)
    x = pt.dvector("x")
    ll = op(x)[0]
    f = pytensor.function([x], [ll, pytensor.grad(ll, x)])
    th = np.array(pr.initial, dtype=float)
    assert th.size == (5 if budget else 6)
    v, g = f(th)
    assert float(v) == pr.likelihood.evaluate(th)[0]  # the value is the fast path's
    fd = _central_differences(lambda t: pr.likelihood.evaluate(t)[0], th)
    np.testing.assert_allclose(g, fd, rtol=2e-5, atol=1e-6 * np.abs(fd).max())


def test_placement_op_gradient_on_each_floor_matches_finite_differences(tmp_path, elcentro):
    m = _model(tmp_path, elcentro, PLACED)
    pr = pymc_problem(m, "nuts")
    op = PlacementOp(pr.likelihood)
    x, fl = pt.dvector("x"), pt.lvector("f")
    ll = op(x, fl)[0]
    f = pytensor.function([x, fl], [ll, pytensor.grad(ll, x)])
    th = np.array([0.03, 3.7, 0.2])
    for floor in (1, 2, 3):
        v, g = f(th, np.array([floor]))
        lk = pr.likelihood.model((floor,))
        assert float(v) == lk.evaluate(th)[0]
        fd = _central_differences(lambda t: lk.evaluate(t)[0], th)
        np.testing.assert_allclose(g, fd, rtol=2e-5, atol=1e-6 * np.abs(fd).max())
    # the floor changes the value (a different building response), not only the gradient
    assert len({float(f(th, np.array([k]))[0]) for k in (1, 2, 3)}) == 3


@pytest.mark.parametrize("dampers", [TWO.format(budget=""), TWO.format(budget="mass_budget = 0.03"), PLACED])
def test_model_logp_is_the_priors_plus_the_likelihood(tmp_path, elcentro, dampers):
    m = _model(tmp_path, elcentro, dampers)
    pr = pymc_problem(m, "nuts")
    pm_model = pr.build(True, None)
    th = np.array(pr.initial, dtype=float) * 1.07  # off the start
    values = dict(zip(pr.names, th))
    if m.dampers.placed:
        values["floor_index_tmd"] = 1  # floor 2
        want = pr.prior.logpdf(th) + pr.likelihood.evaluate(th, (2,))[0] - math.log(3)
    else:
        want = pr.prior.logpdf(th) + pr.likelihood.evaluate(th)[0]
    assert _logp_at(pm_model, values) == pytest.approx(want, rel=1e-9, abs=1e-7)


def test_placement_refuses_samplers_without_a_discrete_step(tmp_path, elcentro, capsys):
    p = _write(tmp_path, elcentro, PLACED)
    for s in ("smc", "demetropolisz"):
        assert main(["sample", str(p), "--sampler", s, "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert f"--sampler {s}: a damper's floor is sampled" in err and len(err.strip().splitlines()) == 1


BAD = [("[dampers]\nmass_budget = 0.03\n", "[dampers] has no damper"),
       (TWO.format(budget="mass_budget = 1.0"), "mass_budget"),
       (TWO.format(budget="mass_budget = 0"), "mass_budget"),
       (TWO.format(budget="").replace("floor = 2", "floor = 4"), "no such floor"),
       (TWO.format(budget="").replace("[dampers.b]", "[dampers.A]"), "duplicate damper name"),
       (PLACED.replace('"all"', "[2, 5]"), "floor 5: no such floor")]


@pytest.mark.parametrize("sampler", ["nuts", "metropolis"])
@pytest.mark.parametrize("dampers,msg", BAD)
def test_bad_damper_input_with_a_pymc_sampler_exits_2(tmp_path, elcentro, capsys, sampler, dampers, msg):
    p = _write(tmp_path, elcentro, dampers)
    assert main(["sample", str(p), "--sampler", sampler, "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert msg in err and len(err.strip().splitlines()) == 1 and "m.toml" in err


@pytest.mark.slow
def test_nuts_with_two_dampers_gives_the_mh_run_layout(tmp_path, elcentro):
    import arviz as az

    from tmd_bayes.inference.multi_run import sample_mh_multi
    from tmd_bayes.inference.pymc_run import sample_pymc
    from tmd_bayes.inference.runfile import load_run, save_run

    m = _model(tmp_path, elcentro, TWO.format(budget="mass_budget = 0.03"))
    nuts = sample_pymc(m, sampler="nuts", chains=2, draws=30, tune=30, seed=9, cores=1, progress=False)
    mh = sample_mh_multi(m, chains=2, iterations=200, seed=9, progress=False, processes=1)
    assert set(mh.posterior.data_vars) == set(nuts.posterior.data_vars)
    for n in ("accepted", "lp_data", "log_prior", "lp", "status"):
        assert n in nuts.sample_stats and n in mh.sample_stats, n
    post, ss = nuts.posterior, nuts.sample_stats
    np.testing.assert_allclose(post["m_d_a"].values + post["m_d_b"].values, 0.03, rtol=1e-12)
    pr = pymc_problem(m, "nuts")
    th = np.array([post[n].values[1, -1] for n in pr.names])
    assert ss["lp_data"].values[1, -1] == pr.likelihood.evaluate(th)[0]
    assert ss["log_prior"].values[1, -1] == pytest.approx(pr.prior.logpdf(th), rel=1e-12)
    assert np.all(ss["status"].values == STATUS_OK)
    assert nuts.attrs["dampers"] == "a@3, b@2" and nuts.attrs["mass_budget"] == 0.03
    back = load_run(save_run(nuts, tmp_path / "run.nc"))
    np.testing.assert_array_equal(back.posterior["v_1"].values, post["v_1"].values)
    # same seed: the same draws
    again = sample_pymc(m, sampler="nuts", chains=2, draws=30, tune=30, seed=9, cores=1, progress=False)
    np.testing.assert_array_equal(again.posterior["k_d_b"].values, post["k_d_b"].values)
    assert az.summary(nuts, var_names=list(pr.names)).shape[0] == 5


@pytest.mark.slow
def test_pymc_placement_posterior_agrees_with_the_hand_written_mh(tmp_path, elcentro):
    """NUTS on (m_d, k_d, c_d) with CategoricalGibbsMetropolis on the floor against the mixed MH on the same
    posterior: each floor's probability within four Monte Carlo standard errors (of the two runs combined)."""
    import arviz as az

    from tmd_bayes.inference.multi_run import sample_placement
    from tmd_bayes.inference.pymc_run import sample_pymc

    m = _model(tmp_path, elcentro, PLACED)
    nuts = sample_pymc(m, sampler="nuts", chains=2, draws=1000, tune=500, seed=5, cores=1, progress=False)
    mh = sample_placement(m)
    assert "floor_index_tmd" not in nuts.posterior  # the index is replaced by the floor, floor_tmd
    for run in (nuts, mh):
        s = az.summary(run, var_names=["m_d", "k_d", "c_d", "floor_tmd"], round_to="none")
        assert (s["r_hat"] < 1.01).all(), s
    probs = []
    for f in (1, 2, 3):
        pe = []
        for run in (nuts, mh):
            ind = (run.posterior["floor_tmd"].values == f).astype(float)
            se = float(np.std(ind) / math.sqrt(az.ess(ind)))
            pe.append((float(ind.mean()), se))
        (p1, s1), (p2, s2) = pe
        assert abs(p1 - p2) < 4 * math.hypot(s1, s2), (f, pe)
        probs.append(p2)
    # a spread posterior (the test means something), the top floor the most probable
    assert min(probs) > 0.03 and int(np.argmax(probs)) == 2, probs


@pytest.mark.slow
def test_sample_command_nuts_with_placement(tmp_path, elcentro, capsys):
    import arviz as az

    p = _write(tmp_path, elcentro, PLACED)
    out = tmp_path / "run.nc"
    assert main(["sample", str(p), "--sampler", "nuts", "--draws", "60", "--tune", "60", "--chains", "2",
                 "--processes", "1", "--no-progress", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert text.index("NOT CONVERGED") < text.index("floor posterior of damper tmd") < text.index("posterior-mean")
    assert "(not converged: not a finding) floor posterior" in text
    idata = az.from_netcdf(out)
    assert set(np.unique(idata.posterior["floor_tmd"].values)) <= {1, 2, 3}
    assert "floor_index_tmd" not in idata.posterior
    assert (tmp_path / "run.floors.png").read_bytes()[:4] == b"\x89PNG"


def _first_round_advice(tmp_path, p, sampler, length, capsys):
    """The length the gate advises after one run of ``sampler`` at ``length`` (its run file's own gate)."""
    import arviz as az

    from tmd_bayes.inference.multi import run_gate

    first = tmp_path / "first.nc"
    assert main(["sample", str(p), "--sampler", sampler, *length, "--processes", "1", "--no-progress",
                 "--out", str(first)]) == 0
    capsys.readouterr()
    gate = run_gate(az.from_netcdf(first), load_model(p, dampers_ok=True))
    assert not gate.converged and gate.iterations == int(length[1])
    return gate.iterations_advised


def _until_converged(tmp_path, p, sampler, length, budget, capsys):
    import arviz as az

    out = tmp_path / "run.nc"
    assert main(["sample", str(p), "--sampler", sampler, *length, "--processes", "1", "--no-progress",
                 "--until-converged", "--budget", str(budget), "--out", str(out)]) == 0
    return capsys.readouterr().out, az.from_netcdf(out)


def test_until_converged_with_two_dampers_and_pymc_stops_at_the_budget(tmp_path, elcentro, capsys):
    """PyMC Metropolis, two dampers sharing a budget: round one (30 draws) fails the gate, the rounds ask for
    the gate's advised length (that of the same run's own file), which is over --budget 50: one last round at
    50 draws, then "used up"; the run file is that round's."""
    p = _write(tmp_path, elcentro, TWO.format(budget="mass_budget = 0.03"))
    length = ["--draws", "30", "--tune", "30"]
    n = _first_round_advice(tmp_path, p, "metropolis", length, capsys)
    assert n > 50
    text, idata = _until_converged(tmp_path, p, "metropolis", length, 50, capsys)
    assert f"--until-converged: the gate asks for {n:,} per chain, more than the budget of 50: a last round at " \
           f"the budget" in text
    assert "running again with draws = 50\n" in text and text.count("sampling wall time") == 2
    assert "; 50 draws, 30 tune per chain" in text
    assert "draws per chain; the budget of 50 is used up; stopping here (raise --budget to go on)" in text
    assert text.index("budget of 50 is used up") < text.index("NOT CONVERGED") < text.index("posterior-mean design")
    assert idata.posterior.sizes["draw"] == 50 and int(idata.posterior.attrs["draws"]) == 50


@pytest.mark.slow  # ~25 s: a NUTS round at the advised length (about 1,600 draws)
def test_until_converged_with_two_dampers_and_nuts_reruns_at_the_advised_draws(tmp_path, elcentro, capsys):
    """NUTS, two dampers sharing a budget: round one (150 draws) fails the gate; with the budget at the advised
    length the second round runs at exactly that many draws, and no third (the budget is used up or the gate
    passes)."""
    p = _write(tmp_path, elcentro, TWO.format(budget="mass_budget = 0.03"))
    length = ["--draws", "150", "--tune", "150"]
    n = _first_round_advice(tmp_path, p, "nuts", length, capsys)
    assert n > 150
    text, idata = _until_converged(tmp_path, p, "nuts", length, n, capsys)
    assert "more than the budget" not in text
    assert f"running again with draws = {n}\n" in text and text.count("sampling wall time") == 2
    assert idata.posterior.sizes["draw"] == n and int(idata.posterior.attrs["draws"]) == n
    assert ("the budget of {:,} is used up".format(n) in text) != ("the gate passes after 1 more round(s), at "
                                                                    f"{n:,} draws per chain" in text)


@pytest.mark.parametrize("dampers", [pytest.param(TWO.format(budget="mass_budget = 0.03"), marks=pytest.mark.slow),
                                     PLACED])
def test_report_of_an_mh_run_with_two_or_placed_dampers(tmp_path, elcentro, capsys, dampers):
    import csv

    p = _write(tmp_path, elcentro, dampers.replace("floor = 3\ninitial", "floor = 2\ninitial"))
    run = tmp_path / "run.nc"
    assert main(["sample", str(p), "--no-progress", "--iterations", "400", "--out", str(run)]) == 0
    capsys.readouterr()
    assert main(["report", str(run), "--out", str(tmp_path / "rep"), "--dpi", "30"]) == 0
    text = capsys.readouterr().out
    assert "NOT CONVERGED" in text  # 400 iterations
    page = (tmp_path / "rep" / "index.html").read_text()
    assert page.index("NOT CONVERGED") < page.index("Convergence</h2>")
    assert "Not a finding (the chains fail the gate)" in page
    rows = list(csv.DictReader(open(tmp_path / "rep" / "designs.csv")))
    assert rows[-1]["design" if "design" in rows[-1] else "damper"] == "none"
    if "floors" in dampers:
        assert "floor posterior of damper tmd" in text
        fl = list(csv.DictReader(open(tmp_path / "rep" / "floors.csv")))
        assert [int(r["floor"]) for r in fl] == [1, 2, 3]
        assert sum(float(r["probability"]) for r in fl) == pytest.approx(1.0)
        assert "floor of damper" not in page or (tmp_path / "rep" / "posterior.png").is_file()
    else:
        assert {r["damper"] for r in rows} == {"a", "b", "none"}
    # a --grid is one damper's: refused with one line
    assert main(["report", str(run), "--out", str(tmp_path / "rep2"), "--grid", "8"]) == 2
    assert "--grid 8" in capsys.readouterr().err


ONE = """
[tmd]
floor = 3
[priors.m_d]
family = "truncnormal"
mu = 0.03
sd = 0.01
[priors.k_d]
family = "truncnormal"
mu = 3.7
sd = 1.5
[priors.c_d]
family = "truncnormal"
mu = 0.2
sd = 0.1
[sampler]
iterations = 300
burn = 0.2
chains = 1
seed = 3
initial = { m_d = 0.03, k_d = 3.7, c_d = 0.2 }
step = { m_d = 0.005, k_d = 0.5, c_d = 0.05 }
"""


def _study(tmp_path, elcentro, model_text, axes):
    rec = elcentro.segment(2.5)
    np.savetxt(tmp_path / "rec.txt", rec.acc)
    (tmp_path / "m.toml").write_text(BUILDING.format(dt=rec.dt) + model_text)
    p = tmp_path / "study.toml"
    p.write_text('[study]\nmodel = "m.toml"\nseed = 4\n[study.axes]\n' + axes)
    return p


def test_study_floor_axis_all_is_every_floor_and_a_case_runs_on_its_floor(tmp_path, elcentro):
    from tmd_bayes.workflows.study import load_study, run_case

    st = load_study(_study(tmp_path, elcentro, ONE, '"tmd.floor" = "all"\n'))
    assert [c.overrides["tmd.floor"] for c in st.cases] == [1, 2, 3]
    c = st.cases[0]
    res = run_case(c.id, st.model_text, st.model_path, c.overrides, st.sampler)
    import json

    from tmd_bayes.config import load_model_text
    from tmd_bayes.inference.likelihood import Likelihood

    m = load_model_text(st.model_text, st.model_path, overrides=c.overrides)
    assert m.tmd_floor == 1
    # the case's likelihood is the damper on floor 1: its start's log-likelihood differs from the top floor's
    th = (0.03, 3.7, 0.2)
    top = load_model_text(st.model_text, st.model_path, overrides=st.cases[2].overrides)
    assert Likelihood.from_model(m)(th) != Likelihood.from_model(top)(th)
    assert json.loads(json.dumps(res.summary))["mean"]


def test_study_floor_axis_all_with_a_floors_axis_is_refused(tmp_path, elcentro):
    """(A study of several dampers, with "dampers.NAME.floor" axes, runs: tests/test_multi_study.py.)"""
    from tmd_bayes.workflows.study import StudyError, load_study

    with pytest.raises(StudyError, match='"tmd.floor" = "all" and the axis "building.floors"'):
        load_study(_study(tmp_path, elcentro, ONE, '"tmd.floor" = "all"\n"building.floors" = [3, 4]\n'))


ACCEL = '[likelihood.acceleration]\nsigma_m_per_s2 = 6.0\n'


@pytest.mark.parametrize("dampers,sampler", [(TWO.format(budget=""), "nuts"), (PLACED, "nuts"), (PLACED, "metropolis")])
def test_another_objective_is_refused_where_the_gradient_or_the_placement_op_would_ignore_it(tmp_path, elcentro,
                                                                                           capsys, dampers, sampler):
    """The exact K-damper gradient and the placement Op are the top displacement's: with the acceleration
    objective NUTS (any [dampers] model) and a PyMC placement run are refused (exit 2, one line), not run on
    another objective than the file's; MH takes it."""
    text = _write(tmp_path, elcentro, dampers).read_text()
    text = text.replace("[likelihood]\nsigma_m = 0.01\n", '[likelihood]\nquantity = "acceleration"\n', 1) + ACCEL
    p = tmp_path / "m.toml"
    p.write_text(text)
    assert main(["sample", str(p), "--sampler", sampler, "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "another [likelihood] objective" in err and "--sampler mh" in err
    assert len(err.strip().splitlines()) == 1
