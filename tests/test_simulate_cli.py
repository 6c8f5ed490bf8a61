"""`tmd-bayes simulate`: default cases, custom TMDs, files written, bad input -> exit 2 + one line."""

import csv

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
