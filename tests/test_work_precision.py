"""`tmd-bayes integrators` (work-precision) and the optional OpenSeesPy model against the Newmark loop."""

import csv

import numpy as np
import pytest

from tmd_bayes.cli import main
from tmd_bayes.physics import opensees
from tmd_bayes.physics import structural_integrators as si
from tmd_bayes.physics.structure import Building, TMD, assemble
from tmd_bayes.workflows.work_precision import OPENSEES, format_table, work_precision

OPS_OK, OPS_INFO = opensees.available()


def test_work_precision_rows_are_the_methods_errors(elcentro, paper_building, reference_tmd):
    rec = elcentro.segment(3.0)
    wp = work_precision(paper_building, reference_tmd, rec, substeps=(1, 2, 4), with_opensees=False, min_cpu=0)
    assert {(r.method, r.substeps) for r in wp.rows} == {(m, s) for m in ("rk4",) + si.STRUCTURAL_METHODS
                                                         for s in (1, 2, 4)}
    assert all(r.stable and r.cpu_s >= 0 for r in wp.rows)
    # the errors are the methods' own: order 4 for RK4, 2 for the others, in the history error
    for m, order in [("rk4", 4)] + [(m, 2) for m in si.STRUCTURAL_METHODS]:
        e = [wp.row(m, s).max_rel_err for s in (1, 2, 4)]
        assert 0.85 * 2 ** order < e[1] / e[2] < 1.15 * 2 ** order, (m, e)
    # a row's peak is that method's own simulation
    M, C, K = assemble(paper_building, reference_tmd)
    x = si.integrate("newmark", M, C, K, rec.acc, rec.dt, 2).x[:, 9]
    assert wp.row("newmark", 2).peak_m == pytest.approx(np.max(np.abs(x)), rel=1e-14)
    assert wp.paper_row.note == "the paper's RK4 at the record step"
    assert "the paper's RK4 at the record step" in format_table(wp)


def test_work_precision_reports_an_unstable_central_difference(elcentro, reference_tmd):
    stiff = Building.uniform(10, 360e3, 4 * 650e6, 6.2e6)
    wp = work_precision(stiff, reference_tmd, elcentro.segment(1.0), methods=("central-difference",),
                        substeps=(1, 2), with_opensees=False, min_cpu=0)
    bad, ok = wp.row("central-difference", 1), wp.row("central-difference", 2)
    assert not bad.stable and "2/omega_max" in bad.note and ok.stable
    assert "unstable" in format_table(wp)


def test_integrators_command_writes_table_csv_and_figure(tmp_path, capsys):
    from small_model import small_model_text, write_small_model

    path = write_small_model(tmp_path, small_model_text("iterations = 100\n", extra="""
[tmd.reference]
mass_t = 32.4
stiffness_MN_per_m = 1.1
damping_MNs_per_m = 0.06
"""))
    out = tmp_path / "wp"
    out.mkdir()
    png = tmp_path / "wp.png"
    assert main(["integrators", str(path), "--substeps", "1,2", "--out", str(out), "--plot", str(png),
                 "--no-opensees"]) == 0
    text = capsys.readouterr().out
    assert "TMD: reference" in text and "the paper's RK4 at the record step (0.02 s): peak" in text
    with open(out / "work_precision.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 10 and {r["method"] for r in rows} == {"rk4", *si.STRUCTURAL_METHODS}
    assert list(rows[0])[:3] == ["method", "substeps", "h_s"] and "peak_rel_err" in rows[0]
    for p in (out / "work_precision.png", png):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for argv, msg in ((["--substeps", "0"], "--substeps 0"), (["--methods", "euler"], "unknown method 'euler'"),
                      (["--out", str(tmp_path / "nope")], "no such folder"), (["--rho-inf", "-1"], "--rho-inf")):
        assert main(["integrators", str(path), "--no-opensees"] + argv) == 2
        assert msg in capsys.readouterr().err


@pytest.mark.skipif(not OPS_OK, reason=f"OpenSeesPy not available: {OPS_INFO}")
@pytest.mark.parametrize("with_tmd", [False, True])
def test_opensees_newmark_equals_our_newmark_loop(elcentro, paper_building, reference_tmd, with_tmd):
    tmd = TMD(reference_tmd.mass, reference_tmd.stiffness, reference_tmd.damping, floor=7) if with_tmd else None
    rec = elcentro.segment(4.0)
    M, C, K = assemble(paper_building, tmd)
    for s in (1, 3):
        ours = si.newmark_reference(M, C, K, rec.acc, rec.dt, s)[0]
        theirs = opensees.simulate_opensees(paper_building, tmd, rec, substeps=s)
        assert np.max(np.abs(theirs - ours)) < 1e-10 * np.max(np.abs(ours))


@pytest.mark.skipif(not OPS_OK, reason=f"OpenSeesPy not available: {OPS_INFO}")
def test_work_precision_has_the_opensees_rows_when_installed(elcentro, paper_building, reference_tmd):
    wp = work_precision(paper_building, reference_tmd, elcentro.segment(2.0), methods=("newmark",),
                        substeps=(1, 2), min_cpu=0)
    for s in (1, 2):
        assert wp.row(OPENSEES, s).peak_m == pytest.approx(wp.row("newmark", s).peak_m, rel=1e-10)


def test_opensees_available_says_why_not():
    ok, info = opensees.available()
    assert isinstance(info, str) and info
    if not ok:
        with pytest.raises(ImportError):
            opensees.simulate_opensees(Building.uniform(2, 1.0, 1.0, 0.1), None, None)
