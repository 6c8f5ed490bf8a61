"""Several dampers (tmd_bayes.physics.multi, [dampers]): assembly, reference RK4, OpenSees, config errors."""

import numpy as np
import pytest

from tmd_bayes.cli import main
from tmd_bayes.config import ConfigError, load_model, load_model_text
from tmd_bayes.physics import opensees
from tmd_bayes.physics.integrators import rk4_reference
from tmd_bayes.physics.multi import assemble_dampers, stroke_histories
from tmd_bayes.physics.simulate import simulate
from tmd_bayes.physics.structure import TMD, Building, assemble, state_space

OPS_OK, OPS_INFO = opensees.available()


def independent_matrices(b, dampers):
    """M, C, K written another way: the bare building's tridiagonal matrices bordered by one element
    (e_f - e_d) k (e_f - e_d)^T per damper."""
    n, K = b.n_floors, len(dampers)
    d = n + K
    Mm = np.diag(np.concatenate([b.masses, [t.mass for t in dampers]]))
    mats = []
    for story, dv in ((b.dampings, "damping"), (b.stiffnesses, "stiffness")):
        A = np.zeros((d, d))
        up = np.append(story[1:], 0.0)
        A[:n, :n] = np.diag(story + up) - np.diag(story[1:], 1) - np.diag(story[1:], -1)
        for i, t in enumerate(dampers):
            e = np.zeros(d)
            e[(t.floor or n) - 1] = 1.0
            e[n + i] = -1.0
            A += getattr(t, dv) * np.outer(e, e)
        mats.append(A)
    return Mm, mats[0], mats[1]


def random_dampers(rng, b, k):
    mt = b.total_mass
    return tuple(TMD(rng.uniform(0.005, 0.02) * mt, rng.uniform(0.5, 3.0) * 1e6, rng.uniform(0.02, 0.2) * 1e6,
                     int(rng.integers(1, b.n_floors + 1))) for _ in range(k))


CASES = [(10, 2), (10, 3), (40, 2), (40, 3)]


@pytest.mark.parametrize("n,k", CASES)
def test_assembly_equals_an_independent_dense_assembly(n, k):
    rng = np.random.default_rng(100 * n + k)
    b = Building.with_period(n, 360e3, 0.1 * n, 6.2e6)
    ds = random_dampers(rng, b, k)
    M, C, K = assemble(b, ds)
    M2, C2, K2 = independent_matrices(b, ds)
    assert np.array_equal(M, M2)
    np.testing.assert_allclose(C, C2, rtol=0, atol=1e-9 * np.abs(C2).max())
    np.testing.assert_allclose(K, K2, rtol=0, atol=1e-9 * np.abs(K2).max())


def test_one_damper_set_assembles_bit_for_bit_as_the_single_damper(paper_building, reference_tmd):
    for f in (None, 4):
        t = TMD(reference_tmd.mass, reference_tmd.stiffness, reference_tmd.damping, f)
        for a, c in zip(assemble(paper_building, t), assemble_dampers(paper_building, (t,))):
            assert np.array_equal(a, c)


@pytest.mark.parametrize("n,k", [(10, 2), (10, 3), (40, 3)])
def test_simulate_rk4_equals_the_reference_loop_on_the_independent_matrices(n, k, elcentro):
    rng = np.random.default_rng(7 * n + k)
    b = Building.with_period(n, 360e3, 0.1 * n, 6.2e6)
    ds = random_dampers(rng, b, k)
    rec = elcentro.segment(3.0)
    r = simulate(b, ds, rec, substeps=2)
    A, B = state_space(*independent_matrices(b, ds))
    z = rk4_reference(A, B, rec.acc, rec.dt, 2)
    d = n + k
    scale = np.abs(z[:, :d]).max()
    assert np.max(np.abs(r.disp - z[:, :d])) < 1e-10 * scale
    strokes = r.quantity("stroke")
    assert strokes.shape == (rec.n, k)
    for i, t in enumerate(ds):
        np.testing.assert_allclose(strokes[:, i], z[:, n + i] - z[:, t.floor - 1], rtol=0, atol=1e-10 * scale)
    s = r.summary("stroke")
    assert len(s.labels) == k and s.labels[0] == f"d1@fl{ds[0].floor}"


@pytest.mark.skipif(not OPS_OK, reason=f"OpenSeesPy not available: {OPS_INFO}")
@pytest.mark.parametrize("n,k", [(10, 2), (10, 3), pytest.param(40, 2, marks=pytest.mark.slow),
                                 pytest.param(40, 3, marks=pytest.mark.slow)])
def test_several_dampers_equal_opensees(n, k, elcentro):
    rng = np.random.default_rng(31 * n + k)
    b = Building.with_period(n, 360e3, 0.1 * n, 6.2e6)
    ds = random_dampers(rng, b, k)
    rec = elcentro.segment(2.0)
    ours = simulate(b, ds, rec, method="newmark").disp
    theirs = opensees.simulate_opensees(b, ds, rec)
    assert theirs.shape == ours.shape == (rec.n, n + k)
    assert np.max(np.abs(theirs - ours)) < 1e-10 * np.max(np.abs(ours))


def test_two_equal_dampers_on_one_floor_are_one_damper_of_the_sums(paper_building, elcentro):
    rec = elcentro.segment(6.0)
    one = TMD(2 * 54e3, 2 * 1.85e6, 2 * 0.1e6, 9)
    half = TMD(54e3, 1.85e6, 0.1e6, 9)
    for method in ("rk4", "newmark"):
        r1 = simulate(paper_building, one, rec, method=method)
        r2 = simulate(paper_building, (half, half), rec, method=method)
        scale = np.abs(r1.disp).max()
        assert np.max(np.abs(r2.disp[:, :10] - r1.disp[:, :10])) <= 1e-13 * scale
        s1 = r1.quantity("stroke")[:, 0]
        s2 = r2.quantity("stroke")
        assert np.max(np.abs(s2 - s1[:, None])) <= 1e-13 * scale
        assert np.max(np.abs(r2.quantity("acceleration") - r1.quantity("acceleration"))) <= \
            1e-12 * np.abs(r1.quantity("acceleration")).max()


def test_stroke_histories_pick_each_damper_and_its_floor():
    b = Building.uniform(3, 1.0, 1.0, 0.0)
    disp = np.arange(10.0).reshape(2, 5)
    s = stroke_histories(b, (TMD(1, 1, 0, 1), TMD(1, 1, 0, 3)), disp)
    np.testing.assert_array_equal(s, [[3 - 0, 4 - 2], [8 - 5, 9 - 7]])


# ---- the model file -----------------------------------------------------------------------------------
BASE = """
[building]
floors = 10
floor_mass_t = 360.0
story_stiffness_MN_per_m = 650.0
story_damping_MNs_per_m = 6.2
[record]
name = "elcentro"
[likelihood]
sigma_m = 0.2
"""

TWO = BASE + """
[dampers]
{settings}
[dampers.a]
floor = {fa}
[dampers.a.cases.d]
mass_fraction = 0.015
stiffness_MN_per_m = 1.8
damping_MNs_per_m = 0.09
[dampers.b]
floor = 8
[dampers.b.cases.d]
mass_fraction = 0.015
stiffness_MN_per_m = 1.9
damping_MNs_per_m = 0.1
"""


def test_two_dampers_read_from_the_model_file(tmp_path):
    m = load_model_text(TWO.format(settings="mass_budget = 0.03", fa=10), tmp_path / "m.toml", dampers_ok=True)
    assert m.dampers.k == 2 and m.dampers.floors == (10, 8) and m.dampers.case_names == ("d",)
    ts = m.damper_tmds("d")
    assert [t.floor for t in ts] == [10, 8]
    assert ts[0].mass == pytest.approx(0.015 * 3.6e6) and ts[1].stiffness == pytest.approx(1.9e6)


def test_one_damper_in_dampers_is_todays_single_damper_model(tmp_path, elcentro):
    one = BASE + """
[dampers.top]
floor = 9
[dampers.top.cases.ref]
mass_t = 108.0
stiffness_MN_per_m = 3.7129
damping_MNs_per_m = 0.197
"""
    old = BASE + """
[tmd]
floor = 9
[tmd.ref]
mass_t = 108.0
stiffness_MN_per_m = 3.7129
damping_MNs_per_m = 0.197
"""
    a = load_model_text(one, tmp_path / "a.toml")
    b = load_model_text(old, tmp_path / "b.toml")
    assert a.dampers is None and a.tmd_floor == b.tmd_floor == 9 and a.cases == b.cases
    ra = simulate(a.building, a.tmd("ref"), elcentro.segment(3.0))
    rb = simulate(b.building, b.tmd("ref"), elcentro.segment(3.0))
    assert np.array_equal(ra.disp, rb.disp)


@pytest.mark.parametrize("settings,fa,msg", [
    ("", 11, "no such floor: the building has floors 1..10"),
    ("", 0, "no such floor"),
    ("mass_budget = 0.0", 10, "must be in (0, 1)"),
    ("mass_budget = 1.0", 10, "must be in (0, 1)"),
    ("mass_budget = 1.5", 10, "must be in (0, 1)"),
    ("mass_budget = 0.05", 10, "add up to 0.03 of the building's, not mass_budget = 0.05"),
    ("share_concentration = 2.0", 10, "only with mass_budget"),
])
def test_bad_dampers_are_one_line_errors(tmp_path, settings, fa, msg):
    with pytest.raises(ConfigError, match=msg.replace("(", r"\(").replace(")", r"\)")):
        load_model_text(TWO.format(settings=settings, fa=fa), tmp_path / "m.toml", dampers_ok=True)


def test_duplicate_damper_names_are_errors(tmp_path):
    dup = TWO.format(settings="", fa=10) + "\n[dampers.a]\nfloor = 3\n"
    with pytest.raises(ConfigError, match="TOML syntax error"):
        load_model_text(dup, tmp_path / "m.toml", dampers_ok=True)
    case = TWO.format(settings="", fa=10) + "\n[dampers.A]\nfloor = 3\n"
    with pytest.raises(ConfigError, match=r"\[dampers.A\]: duplicate damper name \(also \[dampers.a\]\)"):
        load_model_text(case, tmp_path / "m.toml", dampers_ok=True)


def test_no_damper_budget_with_one_damper_and_tmd_with_dampers_are_errors(tmp_path):
    with pytest.raises(ConfigError, match="has no damper"):
        load_model_text(BASE + "[dampers]\n", tmp_path / "m.toml", dampers_ok=True)
    with pytest.raises(ConfigError, match="needs two or more dampers"):
        load_model_text(BASE + "[dampers]\nmass_budget = 0.03\n[dampers.a]\nfloor = 2\n", tmp_path / "m.toml")
    with pytest.raises(ConfigError, match=r"\[tmd\] and \[dampers\]"):
        load_model_text(BASE + "[tmd]\nfloor = 2\n[dampers.a]\nfloor = 2\n", tmp_path / "m.toml")


def test_commands_of_one_damper_refuse_several(tmp_path):
    p = tmp_path / "m.toml"
    p.write_text(TWO.format(settings="", fa=10))
    with pytest.raises(ConfigError, match="has 2 dampers; this command models one damper"):
        load_model(p)


def test_simulate_command_with_two_dampers(tmp_path, capsys):
    p = tmp_path / "m.toml"
    p.write_text(TWO.format(settings="mass_budget = 0.03", fa=10))
    out = tmp_path / "o.csv"
    assert main(["simulate", str(p), "--quantity", "top_displacement", "--quantity", "stroke", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "2 dampers on floors 10, 8 (mass budget 0.03)" in text
    assert "d1@fl10" in text and "d2@fl8" in text
    header = out.read_text().splitlines()[0]
    assert "stroke_m[d1@fl10][d]" in header and "stroke_m[d2@fl8][d]" in header
    m = load_model(p, dampers_ok=True)
    r = simulate(m.building, m.damper_tmds("d"), m.record())
    rows = np.loadtxt(out, delimiter=",", skiprows=1)
    cols = header.split(",")
    np.testing.assert_allclose(rows[:, cols.index("stroke_m[d2@fl8][d]")], r.quantity("stroke")[:, 1], rtol=1e-8,
                               atol=1e-12)


@pytest.mark.parametrize("extra,msg", [(["--tmd", "nope"], "not a design of the model's 2 dampers")])
def test_simulate_command_bad_design_exit_2(tmp_path, capsys, extra, msg):
    p = tmp_path / "m.toml"
    p.write_text(TWO.format(settings="", fa=10))
    assert main(["simulate", str(p), *extra]) == 2
    assert msg in capsys.readouterr().err


def test_simulate_command_floor_that_does_not_exist_exit_2(tmp_path, capsys):
    p = tmp_path / "m.toml"
    p.write_text(TWO.format(settings="", fa=12))
    assert main(["simulate", str(p)]) == 2
    err = capsys.readouterr().err
    assert "[dampers.a] floor = 12: no such floor" in err and len(err.strip().splitlines()) == 1
