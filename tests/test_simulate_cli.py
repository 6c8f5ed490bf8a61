"""`tmd-bayes simulate`: default cases, custom TMDs, files written, bad input -> exit 2 + one line."""

import csv
from pathlib import Path

import numpy as np
import pytest

from tmd_bayes.cli import main
from tmd_bayes.physics.simulate import simulate


def _rows(out):
    return {line.split()[0]: line.split() for line in out.splitlines() if line and line.split()[0] in
            ("none", "reference", "paper")}


def test_default_run_prints_three_cases_with_reductions(capsys, paper_model, elcentro):
    assert main(["simulate"]) == 0
    rows = _rows(capsys.readouterr().out)
    assert set(rows) == {"none", "reference", "paper"}
    r0 = simulate(paper_model.building, None, elcentro)
    r1 = simulate(paper_model.building, paper_model.tmd("reference"), elcentro)
    assert float(rows["none"][-2]) == pytest.approx(r0.peak(), abs=5e-5)
    assert float(rows["reference"][-4]) == pytest.approx(r1.peak(), abs=5e-5)
    assert float(rows["reference"][-2].rstrip("%")) == pytest.approx(100 * (1 - r1.peak() / r0.peak()), abs=0.05)


def test_custom_tmd_out_csv_and_plot(tmp_path, capsys):
    out, png = tmp_path / "x.csv", tmp_path / "x.png"
    assert main(["simulate", "--tmd", "md_t=108,kd=3.7129,cd=0.197", "--method", "exact",
                 "--out", str(out), "--plot", str(png)]) == 0
    with open(out) as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["time_s", "top_disp_m[none]", "top_disp_m[md_t=108,kd=3.7129,cd=0.197]"]
    assert len(rows) == 1 + 1560
    y = np.array([float(r[2]) for r in rows[1:]])
    assert 0.09 < np.max(np.abs(y)) < 0.11
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000


def test_unstable_case_is_reported(capsys):
    assert main(["simulate", "--tmd", "md=0.000001,kd=3,cd=0.2"]) == 0
    assert "unstable" in capsys.readouterr().out


def test_long_names_keep_the_columns_and_an_unstable_case_is_one_table_row(capsys):
    long_ok, bad = "md=0.0453,kd=2.7758,cd=0.2124", "md=0.000001,kd=3,cd=0.2"
    assert main(["simulate", "--tmd", long_ok, "--tmd", bad, "--tmd", "reference"]) == 0
    lines = capsys.readouterr().out.splitlines()
    h = next(i for i, ln in enumerate(lines) if ln.startswith("case "))  # after the building and RK4 lines
    head = lines[h]
    assert lines[h + 1] == "-" * len(head)
    peak_end = head.index("peak [m]") + len("peak [m]")
    rows = {ln.split()[0]: ln for ln in lines[h + 2:]
            if ln.split() and ln.split()[0] in ("none", long_ok, bad, "reference")}
    assert set(rows) == {"none", long_ok, bad, "reference"}
    for name in ("none", long_ok, "reference"):  # the peak value ends under the header's "peak [m]"
        assert rows[name][:peak_end].split()[-1].replace(".", "").isdigit(), rows[name]
        assert rows[name][peak_end:peak_end + 1] == " "
    assert len(rows[bad]) <= len(head) and "unstable" in rows[bad]
    assert "1e-06" in rows[bad]  # a tiny m_d is not printed as 0.0000
    note = [ln for ln in lines if ln.startswith(f"  {bad}:")]
    assert note and "spectral radius" in note[0] and all(len(ln) <= 100 for ln in lines[h + 2:] if ln not in rows.values())
    assert "--substeps" in "\n".join(lines)


def test_python_simulate_of_an_unstable_design_hands_out_no_array(paper_model, elcentro):
    from tmd_bayes.physics.simulate import UnstableIntegrationError

    r = simulate(paper_model.building, paper_model.tmd((1e-6, 3.0, 0.2)), elcentro)
    assert not r.stable
    for get in (lambda: r.disp, lambda: r.vel, lambda: r.top_disp, r.peak, r.rms, lambda: r.misfit(0.2)):
        with pytest.raises(UnstableIntegrationError, match="spectral radius"):
            get()
    assert r._disp is None and r._vel is None  # nothing stored, so no NaN array can leak out
    ok = simulate(paper_model.building, paper_model.tmd("reference"), elcentro)
    assert ok.disp.shape == (elcentro.n, 11) and np.all(np.isfinite(ok.vel))


@pytest.mark.parametrize("argv, message", [
    (["simulate", "--tmd", "best"], "--tmd best: unknown case"),
    (["simulate", "--tmd", "md=0.03,kd=3"], "give md (or md_t), kd and cd"),
    (["simulate", "--tmd", "md=x,kd=3,cd=1"], "md = 'x' is not a number"),
    (["simulate", "--tmd", "md=-1,kd=3,cd=1"], "md must be > 0"),
    (["simulate", "--out", "/nonexistent/dir/x.csv"], "folder /nonexistent/dir does not exist"),
    (["simulate", "--record", "/nonexistent.csv"], "no such file"),
    (["simulate", "/nonexistent.toml"], "/nonexistent.toml: no such file"),
])
def test_bad_input_exit_2_one_line(capsys, argv, message):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "Traceback" not in err


def test_quantities_peak_rms_where_reduction_csv_and_envelope_plot(tmp_path, capsys, paper_model, elcentro):
    out, png = tmp_path / "q.csv", tmp_path / "env.png"
    assert main(["simulate", "--quantity", "drift", "--quantity", "acceleration", "--quantity", "stroke",
                 "--quantity", "base_shear", "--out", str(out), "--plot", str(png)]) == 0
    text = capsys.readouterr().out
    assert "inter-story drift (every story) [mm]" in text and "damper stroke" in text and "base shear [MN]" in text
    assert "peak [m]" not in text  # the top-displacement table only when asked for
    ref = simulate(paper_model.building, paper_model.tmd("reference"), elcentro)
    none = simulate(paper_model.building, None, elcentro)
    blocks = text.split("\n\n")
    drift = next(b for b in blocks if "inter-story drift" in b).splitlines()
    row = next(line.split() for line in drift if line.startswith("reference"))
    s, s0 = ref.summary("drift"), none.summary("drift")
    assert float(row[1]) == pytest.approx(1e3 * s.peak, abs=0.006) and " ".join(row[2:4]) == s.peak_at
    assert float(row[-2].rstrip("%")) == pytest.approx(100 * (1 - s.peak / s0.peak), abs=0.05)
    stroke = next(b for b in blocks if "damper stroke" in b).splitlines()
    assert next(line for line in stroke if line.startswith("none")).split()[1] == "-"
    row = next(line.split() for line in stroke if line.startswith("reference"))
    assert float(row[1]) == pytest.approx(ref.summary("stroke").peak, abs=6e-5)
    with open(out) as fh:
        rows = list(csv.reader(fh))
    assert "acceleration_m_per_s2[floor 3][reference]" in rows[0] and "stroke_m[damper][paper]" in rows[0]
    assert "stroke_m[damper][none]" not in rows[0]
    j = rows[0].index("drift_m[story 4][reference]")
    np.testing.assert_allclose([float(r[j]) for r in rows[1:]], ref.quantity("drift")[:, 3], rtol=1e-8, atol=1e-12)
    assert png.stat().st_size > 10_000


def test_drift_ratio_with_story_heights(tmp_path, capsys):
    text = (Path(__file__).parents[1] / "models" / "paper_10story.toml").read_text()
    text = text.replace("floors = 10\n", "floors = 10\nstory_height_m = 3.5\n")
    m = tmp_path / "h.toml"
    m.write_text(text)
    assert main(["simulate", str(m), "--quantity", "drift", "--tmd", "reference"]) == 0
    out = capsys.readouterr().out
    assert "inter-story drift ratio (every story) [%]" in out
    row = next(line.split() for line in out.splitlines() if line.startswith("none"))
    from tmd_bayes.config import load_model

    r = simulate(load_model(m).building, None, load_model(m).record())
    assert float(row[1]) == pytest.approx(100 * r.summary("drift", 3.5).peak, abs=6e-4)
