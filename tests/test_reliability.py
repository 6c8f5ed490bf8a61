"""Bad-input catalogue, end to end through the CLI (and a few real subprocesses and the Python API).

Every case: exit status 2, exactly one line on stderr (``tmd-bayes CMD: error: ...``) that names the
file or the option/field and the problem, no traceback, and no output written (the ``--out`` target
does not exist afterwards and no temporary file is left behind). Plus: numerical faults (RK4-unstable
proposals) are counted in the run's statistics and printed in the summary.
"""

import subprocess
import sys

import arviz as az
import numpy as np
import pytest

from tmd_bayes.cli import main
from tmd_bayes.config import ConfigError, load_model
from tmd_bayes.physics.records import RecordError, load_record

from small_model import START_AND_STEPS, small_model_text, write_small_model

MODEL = small_model_text("iterations = 300\nburn = 0.1\nchains = 2\nseed = 5\n" + START_AND_STEPS)

AT2_HEAD = "PEER NGA STRONG MOTION DATABASE RECORD\nevent\nACCELERATION TIME SERIES IN UNITS OF G\n"

# name -> file content (str, or bytes) of the record files the cases point to
RECORDS = {
    "empty.csv": "",
    "truncated.csv": "time,acc\n0,0\n0.02,0.1\n0.04\n",
    "nonnumeric.csv": "time,acc\n0,0\n0.02,0.1\n0.04,zero\n",
    "nan.csv": "time,acc\n0,0\n0.02,nan\n0.04,0.1\n",
    "inf.txt": "0 0\n0.02 0.1\n0.04 -inf\n",
    "irregular.csv": "time,acc\n0,0\n0.02,0.1\n0.05,0.2\n0.07,0.1\n",
    "npts.AT2": AT2_HEAD + "NPTS=   5, DT=   .0100 SEC\n 0.1 0.2 0.3\n 0.4\n",
    "binary.csv": b"\x00\xff\xfe\x81garbage\x00",
}


def _setup(tmp_path, text=MODEL):
    m = write_small_model(tmp_path, text, name="m.toml")
    for name, content in RECORDS.items():
        f = tmp_path / name
        f.write_bytes(content) if isinstance(content, bytes) else f.write_text(content)
    (tmp_path / "bad.nc").write_text("this is not netCDF\n")
    (tmp_path / "truncated.nc").write_bytes(b"\x89HDF\r\n\x1a\n" + b"\x00" * 40)  # HDF5 magic, then nothing
    return m


def _edit(old, new):
    assert old in MODEL, old
    return MODEL.replace(old, new, 1)


def _record(path_line):
    return _edit('path = "short.csv"\nunits = "g"', path_line)


# (id, model text or None for the good one, extra argv after "sample m.toml", expected message, names-the-file)
SAMPLE_CASES = [
    # records
    ("record-empty", _record('path = "empty.csv"'), [], "empty.csv: file is empty", True),
    ("record-truncated", _record('path = "truncated.csv"'), [], "truncated.csv: line 4: expected 2 columns, found 1", True),
    ("record-nonnumeric", _record('path = "nonnumeric.csv"'), [], "nonnumeric.csv: line 4: non-numeric value 'zero'", True),
    ("record-nan", _record('path = "nan.csv"'), [], "nan.csv: line 3: value 'nan' is NaN or inf", True),
    ("record-inf", _record('path = "inf.txt"'), [], "inf.txt: line 3: value '-inf' is NaN or inf", True),
    ("record-irregular", _record('path = "irregular.csv"'), [], "irregular.csv: irregular time step: 0.03 s", True),
    ("record-at2-npts", _record('path = "npts.AT2"'), [], "npts.AT2: AT2 header says NPTS=5 but the file holds 4", True),
    ("record-binary", _record('path = "binary.csv"'), [], "binary.csv: not a text file", True),
    ("record-missing", _record('path = "nowhere.csv"'), [], "nowhere.csv: no such file", True),
    ("record-units", _edit('units = "g"', 'units = "furlongs"'), [], "short.csv: unknown units 'furlongs'", True),
    # TOML
    ("toml-syntax", MODEL + "[sampler\n", [], "m.toml: TOML syntax error", True),
    ("toml-duplicate-key", _edit("floors = 3", "floors = 3\nfloors = 4"), [], "m.toml: TOML syntax error", True),
    ("toml-empty", "", [], "m.toml: missing section [building]", True),
    ("toml-unknown-section", MODEL + "[sampelr]\nchains = 2\n", [], "m.toml: [sampelr]: unknown section", True),
    ("toml-missing-key", _edit("floor_mass_t = 360.0\n", ""), [], "m.toml: [building] floor_mass_t: missing (required)", True),
    ("toml-missing-prior", MODEL.replace('[priors.c_d]\nfamily = "truncnormal"\nmu = 0.197\nsd = 0.10\n', ""), [],
     "m.toml: missing section [priors.c_d]", True),
    ("toml-typo-sigma-for-sd", _edit("mu = 0.05\nsd = 0.03", "mu = 0.05\nsigma = 0.03"), [],
     "m.toml: [priors.m_d] sigma: unknown parameter for truncnormal (known: mu, sd, lower, upper)", True),
    ("toml-typo-sampler-key", _edit("iterations = 300", "iteration = 300"), [], "m.toml: [sampler] iteration: unknown key", True),
    ("toml-floors-float", _edit("floors = 3", "floors = 2.5"), [], "m.toml: [building] floors: expected int, got 2.5", True),
    # physics
    ("mass-negative", _edit("floor_mass_t = 360.0", "floor_mass_t = -360.0"), [],
     "m.toml: [building] floor_mass_t = -360.0: must be > 0", True),
    ("mass-zero-in-list", _edit("floor_mass_t = 360.0", "floor_mass_t = [360.0, 0.0, 360.0]"), [],
     "m.toml: [building] floor_mass_t[1] = 0.0: must be > 0", True),
    ("stiffness-zero", _edit("story_stiffness_MN_per_m = 650.0", "story_stiffness_MN_per_m = 0"), [],
     "m.toml: [building] story_stiffness_MN_per_m = 0: must be > 0", True),
    ("damping-negative", _edit("story_damping_MNs_per_m = 6.2", "story_damping_MNs_per_m = -1"), [],
     "m.toml: [building] story_damping_MNs_per_m = -1: must be >= 0", True),
    # priors
    ("prior-unknown-family", _edit('family = "truncnormal"\nmu = 0.05', 'family = "gaussian"\nmu = 0.05'), [],
     "m.toml: [priors.m_d] family = 'gaussian': unknown prior family", True),
    ("prior-negative-sd", _edit("sd = 1.5", "sd = -1.5"), [], "m.toml: [priors.k_d] sd = -1.5: must be > 0", True),
    ("prior-uniform-bounds", _edit('family = "truncnormal"\nmu = 0.197\nsd = 0.10',
                                   'family = "uniform"\nlower = 0.3\nupper = 0.1'), [],
     "m.toml: [priors.c_d] lower = 0.3: must be < upper = 0.1", True),
    ("prior-non-numeric", _edit("mu = 3.7", 'mu = "3.7"'), [], "m.toml: [priors.k_d] mu: expected a number, got '3.7'", True),
    # sampler settings, in the file and on the command line
    ("burn-one-toml", _edit("burn = 0.1", "burn = 1.0"), [], "m.toml: [sampler] burn = 1.0: must be in [0, 1)", True),
    ("burn-cli", None, ["--burn", "1.5"], "--burn 1.5: must be a fraction in [0, 1)", False),
    ("iterations-zero-toml", _edit("iterations = 300", "iterations = 0"), [], "m.toml: [sampler] iterations = 0: must be >= 1", True),
    ("iterations-negative-cli", None, ["--iterations", "-3"], "--iterations -3: must be >= 1", False),
    ("chains-zero-toml", _edit("chains = 2", "chains = 0"), [], "m.toml: [sampler] chains = 0: must be >= 1", True),
    ("chains-negative-cli", None, ["--chains", "-1"], "--chains -1: must be >= 1", False),
    ("checkpoint-every-negative", None, ["--checkpoint-every", "-10"], "--checkpoint-every -10: must be >= 0", False),
    ("initial-outside-prior", _edit("initial = { m_d = 0.03", "initial = { m_d = -0.03"), [],
     "m.toml: [sampler] initial = {m_d = -0.03, k_d = 3, c_d = 0.12}: outside the prior's support", True),
    # run files
    ("resume-not-netcdf", None, ["--resume", "bad.nc"], "bad.nc: not a netCDF run file", True),
    ("resume-truncated-hdf5", None, ["--resume", "truncated.nc"], "truncated.nc: not a netCDF run file", True),
    ("resume-missing", None, ["--resume", "gone.nc"], "gone.nc: not a netCDF run file (no such file)", True),
    ("resume-pymc", None, ["--sampler", "nuts", "--resume", "bad.nc"], "--resume applies to --sampler mh only", False),
    # the PyMC path validates the same model file before it builds anything
    ("pymc-typo-sigma-for-sd", _edit("mu = 0.05\nsd = 0.03", "mu = 0.05\nsigma = 0.03"), ["--sampler", "nuts"],
     "m.toml: [priors.m_d] sigma: unknown parameter for truncnormal", True),
    ("pymc-record-nan", _record('path = "nan.csv"'), ["--sampler", "nuts"], "nan.csv: line 3: value 'nan' is NaN or inf",
     True),
    ("pymc-draws-zero", None, ["--sampler", "nuts", "--draws", "0"], "--draws 0: must be >= 1", False),
]


def _run_cli(argv, capsys):
    rc = main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _assert_one_line_error(rc, err, command, message):
    assert rc == 2, err
    assert "Traceback" not in err
    assert err.startswith(f"tmd-bayes {command}: error: "), err
    assert err.count("\n") == 1 and err.endswith("\n"), err
    assert message in err, err


def _assert_nothing_written(tmp_path, before, out):
    assert not out.exists()
    after = {p.name for p in tmp_path.iterdir()}
    assert after == before, after - before  # no partial file, no leftover temporary


@pytest.mark.parametrize("case, text, extra, message, names_file", SAMPLE_CASES, ids=[c[0] for c in SAMPLE_CASES])
def test_sample_bad_input_catalogue(tmp_path, capsys, monkeypatch, case, text, extra, message, names_file):
    monkeypatch.chdir(tmp_path)
    model = _setup(tmp_path, MODEL if text is None else text)
    before = {p.name for p in tmp_path.iterdir()}
    out = tmp_path / "run.nc"
    rc, _, err = _run_cli(["sample", "m.toml", "--no-progress", "--processes", "1", "--out", str(out), *extra],
                          capsys)
    _assert_one_line_error(rc, err, "sample", message)
    _assert_nothing_written(tmp_path, before, out)
    assert model.is_file()


OTHER_CASES = [
    ("out-missing-folder", ["sample", "m.toml", "--out", "nodir/run.nc"], "sample",
     "--out nodir/run.nc: folder nodir does not exist", "nodir/run.nc"),
    ("model-missing", ["sample", "nope.toml", "--out", "run.nc"], "sample", "nope.toml: no such file", "run.nc"),
    ("report-not-netcdf", ["report", "bad.nc", "--out", "rep"], "report", "bad.nc: not a netCDF run file", "rep"),
    ("report-truncated-hdf5", ["report", "truncated.nc", "--out", "rep"], "report",
     "truncated.nc: not a netCDF run file", "rep"),
    ("report-missing", ["report", "gone.nc", "--out", "rep"], "report", "gone.nc: no such run file", "rep"),
    ("report-out-missing-folder", ["report", "bad.nc", "--out", "nodir/rep"], "report",
     "--out nodir/rep: folder nodir does not exist", "nodir/rep"),
    ("simulate-record-truncated", ["simulate", "m.toml", "--record", "truncated.csv", "--out", "x.csv"], "simulate",
     "truncated.csv: line 4: expected 2 columns, found 1", "x.csv"),
    ("simulate-record-units", ["simulate", "m.toml", "--record", "short.csv", "--units", "furlongs", "--out", "x.csv"],
     "simulate", "short.csv: unknown units 'furlongs'", "x.csv"),
    ("simulate-bad-tmd", ["simulate", "m.toml", "--tmd", "md=-0.01,kd=3,cd=0.1", "--out", "x.csv"], "simulate",
     "--tmd md=-0.01,kd=3,cd=0.1: md must be > 0", "x.csv"),
    ("simulate-out-missing-folder", ["simulate", "m.toml", "--out", "nodir/x.csv"], "simulate",
     "--out nodir/x.csv: folder nodir does not exist", "nodir/x.csv"),
]


@pytest.mark.parametrize("case, argv, command, message, out", OTHER_CASES, ids=[c[0] for c in OTHER_CASES])
def test_other_commands_bad_input_catalogue(tmp_path, capsys, monkeypatch, case, argv, command, message, out):
    monkeypatch.chdir(tmp_path)
    _setup(tmp_path)
    before = {p.name for p in tmp_path.iterdir()}
    rc, _, err = _run_cli(argv, capsys)
    _assert_one_line_error(rc, err, command, message)
    _assert_nothing_written(tmp_path, before, tmp_path / out)


def test_resume_refuses_a_complete_run_and_a_changed_model_or_setting(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    model = _setup(tmp_path)
    rc, _, err = _run_cli(["sample", "m.toml", "--no-progress", "--processes", "1", "--out", "done.nc"], capsys)
    assert rc == 0, err
    rc, _, err = _run_cli(["sample", "--resume", "done.nc", "--no-progress"], capsys)
    _assert_one_line_error(rc, err, "sample", "done.nc: the run is complete (no checkpoint in it); nothing to resume")

    # an interrupted run: a checkpoint written by hand after 100 iterations
    from tmd_bayes.inference.checkpoint import write_checkpoint
    from tmd_bayes.inference.likelihood import Likelihood
    from tmd_bayes.inference.mh import MHSettings, chain_seeds, run_attrs, run_chain
    from tmd_bayes.inference.priors import JointPrior

    m = load_model(model)
    lk, pr = Likelihood.from_model(m), JointPrior.from_config(m.priors)
    s = MHSettings(iterations=300, burn=0.1, step=m.sampler.step)
    parts = [run_chain(lk.evaluate, pr, m.sampler.initial, s, np.random.Generator(np.random.PCG64(ss)),
                       stop_after=100) for ss in chain_seeds(5, 2)]
    write_checkpoint("part.nc", parts, run_attrs(m, lk, pr, s, 5, 2, m.sampler.initial, parts), settings=s, seed=5,
                     initial=m.sampler.initial, model_path_abs=str(model.resolve()))
    part_bytes = (tmp_path / "part.nc").read_bytes()
    rc, _, err = _run_cli(["sample", "m.toml", "--no-progress", "--out", "part.nc"], capsys)  # a new run over it
    _assert_one_line_error(rc, err, "sample", "--out part.nc: holds an interrupted run; continue it with --resume "
                                             "part.nc, or remove the file to start over")
    for extra, message in [
        (["--iterations", "500"], "--resume part.nc: --iterations 500 differs from the run's 300"),
        (["--seed", "6"], "--resume part.nc: --seed 6 differs from the run's 5"),
        (["--chains", "3"], "--resume part.nc: --chains 3 differs from the run's 2"),
        (["--adapt"], "--resume part.nc: --adapt was not set in the run"),
    ]:
        rc, _, err = _run_cli(["sample", "--resume", "part.nc", "--no-progress", *extra], capsys)
        _assert_one_line_error(rc, err, "sample", message)
    model.write_text(MODEL.replace("sd = 1.5", "sd = 1.6"))
    rc, _, err = _run_cli(["sample", "--resume", "part.nc", "--no-progress"], capsys)
    _assert_one_line_error(rc, err, "sample", "part.nc: model file")
    assert "differs from the one the run started with" in err
    assert (tmp_path / "part.nc").read_bytes() == part_bytes  # refused resumes leave the checkpoint alone
    model.unlink()  # a model file that is gone is rebuilt from the run's model_toml (and the command says so)
    rc, out, err = _run_cli(["sample", "--resume", "part.nc", "--no-progress", "--out", "resumed.nc"], capsys)
    assert rc == 0, err
    assert f"the run's model file {model.resolve()} is gone; the model was rebuilt from the text stored" in out


def test_real_subprocess_exits_2_with_one_line_and_no_traceback(tmp_path):
    _setup(tmp_path, MODEL + "[sampler\n")
    p = subprocess.run([sys.executable, "-m", "tmd_bayes", "sample", "m.toml", "--out", "run.nc"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=120)
    _assert_one_line_error(p.returncode, p.stderr, "sample", "m.toml: TOML syntax error")
    assert p.stdout == "" and not (tmp_path / "run.nc").exists()


def test_python_api_raises_the_same_one_line_errors(tmp_path):
    _setup(tmp_path)
    with pytest.raises(RecordError) as e:
        load_record(tmp_path / "npts.AT2")
    assert str(e.value) == f"{tmp_path / 'npts.AT2'}: AT2 header says NPTS=5 but the file holds 4 values"
    (tmp_path / "typo.toml").write_text(_edit("mu = 0.05\nsd = 0.03", "mu = 0.05\nsigma = 0.03"))
    with pytest.raises(ConfigError, match=r"typo.toml: \[priors.m_d\] sigma: unknown parameter for truncnormal"):
        load_model(tmp_path / "typo.toml")
    from tmd_bayes.inference.checkpoint import read_checkpoint
    from tmd_bayes.errors import UsageError
    from tmd_bayes.inference.mh import MHSettings

    with pytest.raises(UsageError, match="bad.nc: not a netCDF run file"):
        read_checkpoint(tmp_path / "bad.nc")
    with pytest.raises(ValueError, match=r"burn = 1.0: must be in \[0, 1\)"):
        MHSettings(iterations=10, burn=1.0)
    with pytest.raises(ValueError, match="iterations = 0: must be an integer >= 1"):
        MHSettings(iterations=0)


# ---------------------------------------------------------------- numerical faults are counted, never dropped

LIGHT = _edit('family = "truncnormal"\nmu = 0.05\nsd = 0.03', 'family = "uniform"\nlower = 0.00001\nupper = 0.001') \
    .replace('family = "truncnormal"\nmu = 0.197\nsd = 0.10', 'family = "uniform"\nlower = 0.001\nupper = 0.1') \
    .replace("burn = 0.1", "burn = 0.0").replace("initial = { m_d = 0.03, k_d = 3.0, c_d = 0.12 }",
                                                 "initial = { m_d = 0.0006, k_d = 3.0, c_d = 0.02 }") \
    .replace("step = { m_d = 0.005, k_d = 0.05, c_d = 0.01 }", "step = { m_d = 0.0002, k_d = 0.05, c_d = 0.005 }")


def test_unstable_rk4_proposals_are_counted_and_printed(tmp_path, capsys, monkeypatch):
    """A very light damper (m_d ≤ 0.1 % of 1,080 t, k_d ≈ 3 MN/m, c_d ≤ 0.1 MN·s/m): its eigenvalues times
    dt = 0.02 s leave RK4's stability region for the lightest masses (m_d ≲ 0.015 %) or the heaviest damping
    per unit mass; those proposals are rejected with status 2 and counted."""
    monkeypatch.chdir(tmp_path)
    _setup(tmp_path, LIGHT)
    rc, out, err = _run_cli(["sample", "m.toml", "--no-progress", "--processes", "1", "--out", "run.nc"], capsys)
    assert rc == 0, err
    idata = az.from_netcdf(str(tmp_path / "run.nc"))
    status = idata.sample_stats["status"].values
    n_unstable = int(idata.posterior.attrs["n_unstable"])
    assert n_unstable > 0
    # burn = 0, thin = 1: every iteration is a stored draw, so the attrs count is the status count
    assert n_unstable == int((status == 2).sum())
    assert int(idata.posterior.attrs["n_out_of_support"]) == int((status == 1).sum())
    assert int(idata.posterior.attrs["n_nonfinite"]) == int((status == 3).sum())
    assert not idata.sample_stats["accepted"].values[status == 2].any()  # unstable proposals are never accepted
    # the chain never sits where RK4 blows up: every stored state evaluates with status OK
    from tmd_bayes.inference.likelihood import Likelihood

    lk = Likelihood.from_model(load_model(tmp_path / "m.toml"))
    states = np.unique(np.stack([idata.posterior[v].values.ravel() for v in ("m_d", "k_d", "c_d")], 1), axis=0)
    _, st = lk.loglike_batch(states)
    assert np.all(st == 0)
    line = [ln for ln in out.splitlines() if ln.startswith("likelihood evaluations:")][0]
    assert f"{n_unstable} RK4-unstable" in line
    assert f"{int(idata.posterior.attrs['n_out_of_support'])} out of support" in line


# =====================================================================================================================
# Round two (issue 16): never destroy an input, survive a full disk, a killed parent and a second writer.
# =====================================================================================================================

import contextlib  # noqa: E402
import errno  # noqa: E402
import io  # noqa: E402
import os  # noqa: E402
import shutil  # noqa: E402
import signal  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from tmd_bayes import fileio  # noqa: E402
from tmd_bayes.errors import OutputError, UsageError  # noqa: E402
from tmd_bayes.fileio import REPORT_MARKER  # noqa: E402

TOOL = [sys.executable, "-m", "tmd_bayes"]
LONG = small_model_text("iterations = 2000000\nburn = 0.1\nchains = 2\nseed = 5\n" + START_AND_STEPS)


def _snapshot(root: Path) -> dict:
    """Every file under ``root`` (relative name -> bytes; folders -> None)."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        if p.is_symlink():
            out[rel] = ("link", os.readlink(p))
        elif p.is_dir():
            out[rel] = None
        elif p.is_file():
            out[rel] = p.read_bytes()
        else:
            out[rel] = "special"
    return out


def _checkpoint(tmp_path, model_path, name="part.nc"):
    """An interrupted run (100 of 300 iterations per chain) written by hand, as a killed run leaves it."""
    from tmd_bayes.inference.checkpoint import write_checkpoint
    from tmd_bayes.inference.likelihood import Likelihood
    from tmd_bayes.inference.mh import MHSettings, chain_seeds, run_attrs, run_chain
    from tmd_bayes.inference.priors import JointPrior

    m = load_model(model_path)
    lk, pr = Likelihood.from_model(m), JointPrior.from_config(m.priors)
    s = MHSettings(iterations=300, burn=0.1, step=m.sampler.step)
    parts = [run_chain(lk.evaluate, pr, m.sampler.initial, s, np.random.Generator(np.random.PCG64(ss)),
                       stop_after=100) for ss in chain_seeds(5, 2)]
    write_checkpoint(tmp_path / name, parts, run_attrs(m, lk, pr, s, 5, 2, m.sampler.initial, parts), settings=s,
                     seed=5, initial=m.sampler.initial, model_path_abs=str(Path(model_path).resolve()))
    return tmp_path / name


@pytest.fixture(scope="module")
def stock(tmp_path_factory):
    """Files made once: a finished run, an interrupted one, a grid file (bytes)."""
    import xarray as xr

    d = tmp_path_factory.mktemp("stock")
    write_small_model(d, MODEL, name="m.toml")
    rc = main(["sample", str(d / "m.toml"), "--no-progress", "--processes", "1", "--iterations", "200",
               "--out", str(d / "good.nc")])
    assert rc == 0
    _checkpoint(d, d / "m.toml")
    xr.Dataset({"log_density": ("x", np.zeros(3))}, attrs={"tmd_bayes_kind": "grid"}).to_netcdf(
        d / "grid.nc", engine="h5netcdf")
    xr.Dataset({"v": ("x", np.zeros(3))}).to_netcdf(d / "foreign.nc", engine="h5netcdf")
    return {n: (d / n).read_bytes() for n in ("good.nc", "part.nc", "grid.nc", "foreign.nc")}


def _workspace(tmp_path, stock):
    """The model, its record, runs of ours, and files of someone else's to be protected."""
    write_small_model(tmp_path, MODEL, name="m.toml")
    for name, data in stock.items():
        (tmp_path / name).write_bytes(data)
    (tmp_path / "other.nc").write_bytes(stock["part.nc"])  # another interrupted run
    shutil.copy(tmp_path / "short.csv", tmp_path / "r.csv")
    (tmp_path / "foreign.csv").write_text("a,b\n1,2\n")
    (tmp_path / "foreign.npz").write_bytes(b"PK\x05\x06" + b"\x00" * 18)  # an empty zip
    (tmp_path / "sim.csv").write_text("time_s,top_disp_m[none]\n0,0\n")
    (tmp_path / "photo.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 64)
    (tmp_path / "notes.txt").write_text("my notes\n")
    (tmp_path / "mydocs").mkdir()
    (tmp_path / "mydocs" / "thesis.tex").write_text("\\documentclass{article}\n")
    (tmp_path / "runs").mkdir()
    (tmp_path / "runs" / "good.nc").write_bytes(stock["good.nc"])
    (tmp_path / "runs" / "other.txt").write_text("keep me\n")
    (tmp_path / "withmodel").mkdir()
    (tmp_path / "withmodel" / REPORT_MARKER).write_text("report\n")
    shutil.copy(tmp_path / "m.toml", tmp_path / "withmodel" / "m2.toml")
    shutil.copy(tmp_path / "short.csv", tmp_path / "withmodel" / "short.csv")
    (tmp_path / "sub").mkdir()
    (tmp_path / "link.nc").symlink_to("m.toml")
    os.link(tmp_path / "m.toml", tmp_path / "hard.toml")
    os.mkfifo(tmp_path / "fifo")


# (id, argv, command, message): refused before any work; every file stays byte for byte as it was
OUTPUT_CASES = [
    ("sample-out-is-model", ["sample", "m.toml", "--out", "m.toml"], "sample",
     "--out m.toml: is the input m.toml; an output never replaces an input"),
    ("simulate-out-is-model", ["simulate", "m.toml", "--tmd", "none", "--out", "m.toml"], "simulate",
     "--out m.toml: is the input m.toml"),
    ("simulate-out-is-record", ["simulate", "m.toml", "--tmd", "none", "--record", "r.csv", "--out", "r.csv"],
     "simulate", "--out r.csv: is the input r.csv"),
    ("sample-out-is-models-record", ["sample", "m.toml", "--out", "short.csv"], "sample",
     "--out short.csv: is the input "),
    ("sample-out-foreign-csv", ["sample", "m.toml", "--out", "r.csv"], "sample",
     "--out r.csv: exists and is not a tmd-bayes run file; not replacing it"),
    ("sample-out-notes", ["sample", "m.toml", "--out", "notes.txt"], "sample",
     "--out notes.txt: exists and is not a tmd-bayes run file"),
    ("resume-out-other-interrupted", ["sample", "--resume", "part.nc", "--out", "other.nc"], "sample",
     "--out other.nc: holds an interrupted run; continue it with --resume other.nc"),
    ("resume-out-is-model", ["sample", "m.toml", "--resume", "part.nc", "--out", "m.toml"], "sample",
     "--out m.toml: is the input m.toml"),
    ("sample-out-interrupted", ["sample", "m.toml", "--out", "part.nc"], "sample",
     "--out part.nc: holds an interrupted run; continue it with --resume part.nc"),
    ("sample-out-grid-file", ["sample", "m.toml", "--out", "grid.nc"], "sample",
     "--out grid.nc: exists and is not a tmd-bayes run file"),
    ("sample-out-foreign-netcdf", ["sample", "m.toml", "--out", "foreign.nc"], "sample",
     "--out foreign.nc: exists and is not a tmd-bayes run file"),
    ("sample-out-fifo", ["sample", "m.toml", "--out", "fifo"], "sample", "--out fifo: is a FIFO (named pipe)"),
    ("sample-out-dev-null", ["sample", "m.toml", "--out", "/dev/null"], "sample",
     "--out /dev/null: is a character device"),
    ("sample-out-symlink-to-model", ["sample", "m.toml", "--out", "link.nc"], "sample",
     "--out link.nc: is the input m.toml"),
    ("sample-out-hardlink-to-model", ["sample", "m.toml", "--out", "hard.toml"], "sample",
     "--out hard.toml: is the input m.toml"),
    ("report-out-holds-run", ["report", "runs/good.nc", "--out", "runs"], "report",
     "--out runs: holds the input runs/good.nc; an output never replaces an input"),
    ("report-out-foreign-folder", ["report", "good.nc", "--out", "mydocs"], "report",
     f"--out mydocs: is a folder that does not hold a tmd-bayes report (no {REPORT_MARKER} in it)"),
    ("report-out-is-run", ["report", "good.nc", "--out", "good.nc"], "report", "--out good.nc: is the input good.nc"),
    ("report-out-is-file", ["report", "good.nc", "--out", "notes.txt"], "report",
     "--out notes.txt: exists and is not a folder"),
    ("report-out-holds-model", ["report", "good.nc", "--model", "withmodel/m2.toml", "--out", "withmodel"], "report",
     "--out withmodel: holds the input withmodel/m2.toml"),
    ("simulate-out-equals-plot", ["simulate", "m.toml", "--tmd", "none", "--out", "x.csv", "--plot", "x.csv"],
     "simulate", "--plot x.csv: is also --out x.csv"),
    ("simulate-plot-foreign-png", ["simulate", "m.toml", "--tmd", "none", "--plot", "photo.png"], "simulate",
     "--plot photo.png: exists and is not a figure drawn by tmd-bayes"),
    ("simulate-out-foreign-csv", ["simulate", "m.toml", "--tmd", "none", "--out", "foreign.csv"], "simulate",
     "--out foreign.csv: exists and is not a tmd-bayes simulate CSV"),
    ("simulate-out-folder", ["simulate", "m.toml", "--tmd", "none", "--out", "sub"], "simulate",
     "--out sub: is a folder; give a file name"),
    ("baselines-out-foreign-csv", ["baselines", "m.toml", "--out", "foreign.csv"], "baselines",
     "--out foreign.csv: exists and is not a tmd-bayes baselines CSV"),
    ("baselines-out-simulate-csv", ["baselines", "m.toml", "--out", "sim.csv"], "baselines",
     "--out sim.csv: exists and is not a tmd-bayes baselines CSV"),
    ("baselines-out-is-model", ["baselines", "m.toml", "--out", "m.toml"], "baselines", "--out m.toml: is the input"),
    ("grid-out-run-file", ["grid", "m.toml", "--out", "good.nc"], "grid",
     "--out good.nc: exists and is not a tmd-bayes grid file"),
    ("grid-out-foreign-npz", ["grid", "m.toml", "--out", "foreign.npz"], "grid",
     "--out foreign.npz: exists and is not a tmd-bayes grid file"),
    ("reproduce-out-foreign-folder", ["reproduce", "m.toml", "--out", "mydocs"], "reproduce",
     "--out mydocs: is a folder that does not hold a tmd-bayes report"),
    ("reproduce-out-holds-model", ["reproduce", "withmodel/m2.toml", "--out", "withmodel"], "reproduce",
     "--out withmodel: holds the input withmodel/m2.toml"),
    ("reproduce-runs-inside-out", ["reproduce", "m.toml", "--out", "rep", "--runs", "rep/runs"], "reproduce",
     "--runs rep/runs: is inside --out rep"),
    ("reproduce-runs-foreign-run-name", ["reproduce", "m.toml", "--out", "rep", "--runs", "mydocs2"], "reproduce",
     "--runs mydocs2/mh.nc: exists and is not a tmd-bayes run file"),
    ("robust-out-foreign-folder", ["robust", "m.toml", "--out", "mydocs"], "robust",
     "--out mydocs: is a folder that does not hold a tmd-bayes report"),
    ("robust-out-holds-model", ["robust", "withmodel/m2.toml", "--out", "withmodel"], "robust",
     "--out withmodel: holds the input withmodel/m2.toml"),
    ("study-out-foreign-index", ["study", "s.toml", "--out", "sdir"], "study",
     "--out sdir/index.html: exists and is not a page written by tmd-bayes"),
    ("study-out-foreign-study-nc", ["study", "s.toml", "--out", "sdir2"], "study",
     "--out sdir2/study.nc: exists and is not a tmd-bayes study file"),
    ("integrators-plot-foreign-png", ["integrators", "m.toml", "--plot", "photo.png"], "integrators",
     "--plot photo.png: exists and is not a figure drawn by tmd-bayes"),
    ("sbc-plot-foreign-png", ["sbc", "--plot", "photo.png"], "sbc",
     "--plot photo.png: exists and is not a figure drawn by tmd-bayes"),
]


@pytest.mark.parametrize("case, argv, command, message", OUTPUT_CASES, ids=[c[0] for c in OUTPUT_CASES])
def test_output_never_replaces_an_input_or_a_file_not_ours(tmp_path, capsys, monkeypatch, stock, case, argv,
                                                            command, message):
    monkeypatch.chdir(tmp_path)
    _workspace(tmp_path, stock)
    if case.startswith("study-"):
        (tmp_path / "s.toml").write_text('[study]\nmodel = "m.toml"\nseed = 11\n[study.set]\n'
                                         '"sampler.iterations" = 200\n[study.axes]\n"building.floors" = [2, 3]\n')
        for d in ("sdir", "sdir2"):  # study folders (marked), each holding one file that is not ours
            (tmp_path / d).mkdir()
            (tmp_path / d / ".tmd-bayes-study").write_text("study\n")
        (tmp_path / "sdir" / "index.html").write_text("<html><title>my page</title></html>\n")
        (tmp_path / "sdir2" / "study.nc").write_bytes(stock["foreign.nc"])
    if case == "reproduce-runs-foreign-run-name":
        (tmp_path / "mydocs2").mkdir()
        (tmp_path / "mydocs2" / "mh.nc").write_text("not a run\n")
    before = _snapshot(tmp_path)
    rc, _, err = _run_cli(argv, capsys)
    _assert_one_line_error(rc, err, command, message)
    assert _snapshot(tmp_path) == before  # nothing written, nothing replaced, no lock or temporary left


def test_replaces_only_its_own_outputs_of_the_same_kind(tmp_path, capsys, monkeypatch, stock):
    """A finished run file, a simulate CSV and a marked report folder are replaced; an empty folder may be used."""
    monkeypatch.chdir(tmp_path)
    _workspace(tmp_path, stock)
    rc, _, err = _run_cli(["sample", "m.toml", "--no-progress", "--processes", "1", "--iterations", "150",
                           "--out", "good.nc"], capsys)
    assert rc == 0, err
    assert int(az.from_netcdf("good.nc").posterior.attrs["complete"]) == 1
    assert az.from_netcdf("good.nc").posterior.sizes["draw"] == 135
    rc, _, err = _run_cli(["simulate", "m.toml", "--tmd", "none", "--out", "sim.csv"], capsys)
    assert rc == 0, err
    assert (tmp_path / "sim.csv").read_text().startswith("time_s,top_disp_m[none]\n0,")
    assert len((tmp_path / "sim.csv").read_text().splitlines()) == 151
    (tmp_path / "empty").mkdir()
    assert fileio.check_output_dir("empty") == Path("empty")
    assert fileio.check_output_path("part.nc", kind=fileio.RUN, inputs=["part.nc"], continues="part.nc")
    assert not list(tmp_path.glob(".*.lock")) and not list(tmp_path.glob(".*.tmp"))


def test_report_replaces_a_marked_folder_and_removes_stale_temporaries(tmp_path, capsys, monkeypatch, stock):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "good.nc").write_bytes(stock["good.nc"])
    write_small_model(tmp_path, MODEL, name="m.toml")
    rep = tmp_path / "rep"
    rep.mkdir()
    (rep / REPORT_MARKER).write_text("report\n")
    (rep / "old.png").write_text("old")
    stale = tmp_path / ".rep.4242-abcdefgh.tmp"
    stale.mkdir()
    (stale / "index.html").write_text("half")
    rc, _, err = _run_cli(["report", "good.nc", "--out", "rep", "--dpi", "20"], capsys)
    assert rc == 0, err
    assert (rep / REPORT_MARKER).is_file() and (rep / "index.html").is_file() and not (rep / "old.png").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["good.nc", "m.toml", "rep", "short.csv"]


def test_stale_temporaries_of_ours_are_removed_by_the_next_run_others_kept(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write_small_model(tmp_path, MODEL, name="m.toml")
    ours = [".run.nc.99999-abcdefgh.tmp", ".run.nc.fmt75jl3.tmp", ".run.nc.lock"]  # this version's, older ones'
    theirs = [".run.nc.notes.tmp", ".other.nc.99999-abcdefgh.tmp", "run.nc.tmp", ".run.99999-abcdefgh.tmp"]
    for n in ours + theirs:
        (tmp_path / n).write_bytes(b"\x89HDF leftover")
    (tmp_path / ".run.nc.old.123").mkdir()
    rc, _, err = _run_cli(["sample", "m.toml", "--no-progress", "--processes", "1", "--iterations", "100",
                           "--out", "run.nc"], capsys)
    assert rc == 0, err
    names = {p.name for p in tmp_path.iterdir()}
    assert names == {"m.toml", "short.csv", "run.nc", *theirs}


def test_a_second_writer_is_refused_while_the_lock_is_held(tmp_path, capsys, monkeypatch):
    """A real process holds the output's lock (as a running tmd-bayes does): the second writer is refused at
    once, naming its pid; once the holder is gone (even by kill -9) the stale lock file is no obstacle."""
    monkeypatch.chdir(tmp_path)
    write_small_model(tmp_path, MODEL, name="m.toml")
    holder = subprocess.Popen(
        [sys.executable, "-c", "import fcntl, os, sys, time\n"
         "fd = os.open('.same.nc.lock', os.O_RDWR | os.O_CREAT, 0o666)\n"
         "fcntl.flock(fd, fcntl.LOCK_EX)\nos.write(fd, f'{os.getpid()}\\n'.encode())\n"
         "print('locked', flush=True)\ntime.sleep(60)\n"], cwd=tmp_path, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        rc, _, err = _run_cli(["sample", "m.toml", "--no-progress", "--out", "same.nc"], capsys)
        _assert_one_line_error(rc, err, "sample", f"--out same.nc: another tmd-bayes process (pid {holder.pid}) is "
                                                  f"writing it")
    finally:
        holder.kill()
        holder.wait()
    rc, _, err = _run_cli(["sample", "m.toml", "--no-progress", "--processes", "1", "--iterations", "100",
                           "--out", "same.nc"], capsys)
    assert rc == 0, err
    assert {p.name for p in tmp_path.iterdir()} == {"m.toml", "short.csv", "same.nc"}


def test_lock_is_per_output_and_reentrant_within_one_command(tmp_path):
    with fileio.output_session():
        fileio.check_output_path(tmp_path / "a.nc")
        fileio.check_output_path(tmp_path / "a.nc")  # the same command may check its output twice
        fileio.check_output_path(tmp_path / "b.nc")
        assert sorted(p.name for p in tmp_path.iterdir()) == [".a.nc.lock", ".b.nc.lock"]
    assert list(tmp_path.iterdir()) == []


# (id, argv, command, message): every input and size checked before the work starts
VALIDATION_CASES = [
    ("seed-2-70", ["sample", "m.toml", "--seed", str(2 ** 70)], "sample",
     f"--seed {2 ** 70}: must be in 0 .. 2^63-1"),
    ("seed-2-70-toml", ["sample", "seedbig.toml"], "sample", "seedbig.toml: [sampler] seed = 1180591620717411303424: "
                                                             "must be in 0 .. 2^63-1"),
    ("reproduce-seed-2-70", ["reproduce", "m.toml", "--seed", str(2 ** 70), "--out", "rep"], "reproduce",
     "--seed 1180591620717411303424: must be in 0 .. 2^63-1"),
    ("sbc-seed-2-70", ["sbc", "--seed", str(2 ** 70)], "sbc", "--seed 1180591620717411303424: must be in"),
    ("robust-seed-2-70", ["robust", "--seed", str(2 ** 70), "--out", "rep"], "robust",
     "--seed 1180591620717411303424: must be in 0 .. 2^63-1"),
    ("robust-dpi-100000", ["robust", "--dpi", "100000", "--out", "rep"], "robust", "--dpi 100000: must be in 20 .. 2000"),
    ("bench-seed-2-70", ["bench", "m.toml", "--seed", str(2 ** 70)], "bench", "--seed 1180591620717411303424: must"),
    ("compare-seed-2-70", ["compare-samplers", "m.toml", "--seed", str(2 ** 70)], "compare-samplers",
     "--seed 1180591620717411303424: must be in"),
    ("record-all-zero", ["sample", "zero.toml"], "sample", "zeros.csv: the record has no motion (every acceleration "
                                                           "value is 0)"),
    ("simulate-record-all-zero", ["simulate", "m.toml", "--tmd", "none", "--record", "zeros.csv"], "simulate",
     "zeros.csv: the record has no motion"),
    ("bins-100000", ["sample", "m.toml", "--bins", "100000"], "sample", "--bins 100000 needs 24.0 PB of memory; "
                                                                       "this machine has"),
    ("bins-100000-toml", ["sample", "binsbig.toml"], "sample", "binsbig.toml: [sampler] bins = 100000 needs 24.0 PB"),
    ("iterations-1e12", ["sample", "m.toml", "--iterations", str(10 ** 12)], "sample",
     "--iterations 1000000000000 (2 chains x 900,000,000,000 kept draws) needs 378.0 TB of memory"),
    ("iterations-1e12-toml", ["sample", "iterbig.toml"], "sample", "iterbig.toml: [sampler] iterations = 1000000000000"),
    ("chains-1e7", ["sample", "m.toml", "--chains", str(10 ** 7)], "sample", "(10000000 chains x 270 kept draws) needs"),
    ("processes-1e5", ["sample", "m.toml", "--chains", "100000", "--iterations", "10", "--processes", "100000"],
     "sample", "--processes 100000 (100000 worker processes) needs 15.0 TB of memory"),
    ("pymc-draws-1e12", ["sample", "m.toml", "--sampler", "nuts", "--draws", str(10 ** 12)], "sample",
     "--draws 1000000000000 (2 chains x 1,000,000,001,000 draws and tuning steps) needs"),
    ("floors-1e9", ["simulate", "floors.toml"], "simulate", "floors.toml: [building] floors = 1000000000 needs "
                                                            "640.0 EB of memory"),
    ("floors-1e9-sample", ["sample", "floors.toml"], "sample", "floors.toml: [building] floors = 1000000000 needs"),
    ("grid-n-100000", ["grid", "m.toml", "--n", "100000"], "grid", "--n 100000 needs 72.0 PB of memory"),
    ("grid-pilot-huge", ["grid", "m.toml", "--pilot", "1000000"], "grid", "--pilot 1000000 needs"),
    ("report-dpi-100000", ["report", "good.nc", "--dpi", "100000"], "report", "--dpi 100000: must be in 20 .. 2000"),
    ("report-bins-100000", ["report", "good.nc", "--bins", "100000"], "report", "--bins 100000 needs 24.0 PB"),
    ("report-grid-100000", ["report", "good.nc", "--grid", "100000"], "report", "--grid 100000 needs 72.0 PB"),
    ("reproduce-dpi-100000", ["reproduce", "m.toml", "--dpi", "100000", "--out", "rep"], "reproduce",
     "--dpi 100000: must be in 20 .. 2000"),
    ("reproduce-iterations-1e12", ["reproduce", "m.toml", "--iterations", str(10 ** 12), "--out", "rep"],
     "reproduce", "--iterations 1000000000000 needs"),
    ("bench-iterations-1e12", ["bench", "m.toml", "--iterations", str(10 ** 12)], "bench",
     "--iterations 1000000000000 needs 210.0 TB"),
    ("compare-grid-100000", ["compare-samplers", "m.toml", "--grid", "100000"], "compare-samplers",
     "--grid 100000 needs"),
    ("sbc-floors-1e6", ["sbc", "--floors", str(10 ** 6)], "sbc", "--floors 1000000 needs 640.0 TB"),
    ("simulate-record-dev-zero", ["simulate", "m.toml", "--tmd", "none", "--record", "/dev/zero"], "simulate",
     "/dev/zero: is a character device, not a record file"),
    ("model-dev-zero", ["simulate", "/dev/zero"], "simulate", "/dev/zero: is a character device, not a model file"),
    ("model-record-fifo", ["sample", "fiforec.toml"], "sample", "fifo.csv: is a FIFO (named pipe), not a record file"),
    ("simulate-record-fifo", ["simulate", "m.toml", "--tmd", "none", "--record", "fifo.csv"], "simulate",
     "fifo.csv: is a FIFO (named pipe), not a record file"),
    ("resume-fifo", ["sample", "--resume", "fifo.nc"], "sample", "fifo.nc: is a FIFO (named pipe), not a netCDF run file"),
    ("report-run-fifo", ["report", "fifo.nc", "--out", "rep"], "report", "fifo.nc: is a FIFO (named pipe)"),
    ("sigma-1e-300", ["sample", "sigmatiny.toml"], "sample",
     "sigmatiny.toml: [likelihood] sigma_m = 1e-300: must be in [1e-09, 1000] m"),
    ("sigma-1e300", ["simulate", "sigmahuge.toml"], "simulate", "sigmahuge.toml: [likelihood] sigma_m = 1e+300: must be"),
    ("at2-dt-dot", ["simulate", "m.toml", "--tmd", "none", "--record", "dtdot.AT2"], "simulate",
     "dtdot.AT2: line 4: DT '.' is not a number"),
    ("at2-dt-inf", ["simulate", "m.toml", "--tmd", "none", "--record", "dtinf.AT2"], "simulate",
     "dtinf.AT2: line 4: DT must be positive, got inf"),
    ("times-tiny-steps", ["simulate", "m.toml", "--tmd", "none", "--record", "tiny.csv"], "simulate",
     "tiny.csv: irregular time step: "),
    ("times-start-off-zero", ["simulate", "m.toml", "--tmd", "none", "--record", "late.csv"], "simulate",
     "late.csv: time column must start at 0, starts at 0.001 s"),
    ("times-one-percent-jitter", ["simulate", "m.toml", "--tmd", "none", "--record", "jitter.csv"], "simulate",
     "jitter.csv: irregular time step: "),
    ("report-run-model-bins-100000", ["report", "bigbins.nc", "--out", "rep"], "report",
     "[sampler] bins = 100000 needs 24.0 PB of memory"),
    ("report-run-without-model-text", ["report", "nomodel.nc", "--out", "rep"], "report",
     "nomodel.nc: the run file holds no model text (attribute model_toml); give the model file with --model"),
]

EXTRA_FILES = {
    "seedbig.toml": _edit("seed = 5", f"seed = {2 ** 70}"),
    "binsbig.toml": _edit("seed = 5", "seed = 5\nbins = 100000"),
    "iterbig.toml": _edit("iterations = 300", f"iterations = {10 ** 12}"),
    "floors.toml": _edit("floors = 3", "floors = 1e9"),
    "zero.toml": _record('path = "zeros.csv"'),
    "fiforec.toml": _record('path = "fifo.csv"'),
    "sigmatiny.toml": MODEL + "\n[likelihood]\nsigma_m = 1e-300\n",
    "sigmahuge.toml": MODEL + "\n[likelihood]\nsigma_m = 1e300\n",
    "zeros.csv": "time,acc\n" + "".join(f"{0.02 * i:.2f},0\n" for i in range(50)),
    "dtdot.AT2": AT2_HEAD + "NPTS=   4, DT=   . SEC\n 0.1 0.2 0.3 0.4\n",
    "dtinf.AT2": AT2_HEAD + "NPTS=   4, DT=   1e999 SEC\n 0.1 0.2 0.3 0.4\n",
    "tiny.csv": "time,acc\n0,0\n1e-10,0.1\n5e-10,0.2\n7.5e-10,0.1\n",
    "late.csv": "time,acc\n0.001,0\n0.021,0.1\n0.041,0.2\n",
    "jitter.csv": "time,acc\n0,0\n0.02,0.1\n0.0402,0.2\n0.06,0.1\n0.08,0.0\n",
}


@pytest.mark.parametrize("case, argv, command, message", VALIDATION_CASES, ids=[c[0] for c in VALIDATION_CASES])
def test_every_input_and_size_is_checked_before_the_work(tmp_path, capsys, monkeypatch, stock, case, argv,
                                                         command, message):
    monkeypatch.chdir(tmp_path)
    write_small_model(tmp_path, MODEL, name="m.toml")
    for name, text in EXTRA_FILES.items():
        (tmp_path / name).write_text(text)
    (tmp_path / "good.nc").write_bytes(stock["good.nc"])
    os.mkfifo(tmp_path / "fifo.csv")
    os.mkfifo(tmp_path / "fifo.nc")
    if case == "report-run-without-model-text":
        idata = az.from_netcdf(tmp_path / "good.nc")
        for attrs in [idata[g].attrs for g in idata.groups()] + [getattr(idata, "attrs", None) or {}]:
            attrs.pop("model_toml", None)
            attrs.pop("model_path", None)
        idata.to_netcdf(str(tmp_path / "nomodel.nc"), engine="h5netcdf")
    if case == "report-run-model-bins-100000":
        idata = az.from_netcdf(tmp_path / "good.nc")
        for attrs in [idata[g].attrs for g in idata.groups()] + [getattr(idata, "attrs", None) or {}]:
            if "model_toml" in attrs:
                attrs["model_toml"] = attrs["model_toml"].replace("seed = 5", "seed = 5\nbins = 100000")
        idata.to_netcdf(str(tmp_path / "bigbins.nc"), engine="h5netcdf")
    before = _snapshot(tmp_path)
    rc, _, err = _run_cli(argv, capsys)
    _assert_one_line_error(rc, err, command, message)
    assert _snapshot(tmp_path) == before


# text records read as written: byte-order marks, UTF-16, Latin-1 headers
BOM_CASES = [
    ("utf8-bom-one-column", b"\xef\xbb\xbf0.25\n0.5\n-0.25\n", 0.02, [0.25, 0.5, -0.25]),
    ("utf8-bom-two-columns", b"\xef\xbb\xbftime,acc\n0,0.25\n0.02,0.5\n0.04,-0.25\n", None, [0.25, 0.5, -0.25]),
    ("utf8-bom-two-columns-no-header", b"\xef\xbb\xbf0,0.25\n0.02,0.5\n0.04,-0.25\n", None, [0.25, 0.5, -0.25]),
    ("utf16-le-bom", "time,acc\n0,0.25\n0.02,0.5\n0.04,-0.25\n".encode("utf-16"), None, [0.25, 0.5, -0.25]),
    ("latin1-header", "temps (s),accélération (g)\n0,0.25\n0.02,0.5\n0.04,-0.25\n".encode("latin-1"), None,
     [0.25, 0.5, -0.25]),
    ("crlf-and-bom", b"\xef\xbb\xbftime,acc\r\n0,0.25\r\n0.02,0.5\r\n0.04,-0.25\r\n", None, [0.25, 0.5, -0.25]),
    ("times-rounded-to-6-decimals", "".join(f"{i / 3:.6f} {0.25 * (-1) ** i}\n" for i in range(30)).encode(), None,
     [0.25 * (-1) ** i for i in range(30)]),
]


@pytest.mark.parametrize("case, raw, dt, values", BOM_CASES, ids=[c[0] for c in BOM_CASES])
def test_records_keep_every_sample_whatever_the_encoding(tmp_path, case, raw, dt, values):
    from tmd_bayes.physics.records import G

    f = tmp_path / "rec.txt"
    f.write_bytes(raw)
    rec = load_record(f, dt=dt)
    np.testing.assert_allclose(rec.acc, np.array(values) * G)


def test_model_file_with_a_bom_is_read(tmp_path):
    write_small_model(tmp_path, MODEL, name="m.toml")
    (tmp_path / "bom.toml").write_bytes(b"\xef\xbb\xbf" + MODEL.encode())
    assert load_model(tmp_path / "bom.toml").building.n_floors == 3


# ---------------------------------------------------------------- OSError / MemoryError / encodings: one line

def _raiser(exc):
    def f(*a, **k):
        raise exc
    return f


MAPPING_CASES = [
    ("permission-denied", PermissionError(errno.EACCES, "Permission denied", "/srv/data/x.csv"), 2,
     "tmd-bayes simulate: error: permission denied: /srv/data/x.csv"),
    ("no-space-raw", OSError(errno.ENOSPC, "No space left on device", "/tmp/x"), 2,
     "tmd-bayes simulate: error: no space left: /tmp/x"),
    ("memory-error", MemoryError(), 2, "tmd-bayes simulate: error: out of memory; use smaller sizes"),
    ("unicode-decode", UnicodeDecodeError("utf-8", b"\xff", 0, 1, "invalid start byte"), 2,
     "tmd-bayes simulate: error: text encoding: 'utf-8' codec can't decode byte 0xff"),
    ("multi-line-user-error", UsageError("first line\nsecond line"), 2, "tmd-bayes simulate: error: first line second"),
    ("keyboard-interrupt", KeyboardInterrupt(), 130, "tmd-bayes simulate: interrupted"),
]


@pytest.mark.parametrize("case, exc, rc_want, line", MAPPING_CASES, ids=[c[0] for c in MAPPING_CASES])
def test_any_error_on_any_path_is_one_line(tmp_path, capsys, monkeypatch, case, exc, rc_want, line):
    monkeypatch.chdir(tmp_path)
    write_small_model(tmp_path, MODEL, name="m.toml")
    import tmd_bayes.commands.simulate as sim

    monkeypatch.setattr(sim, "simulate", _raiser(exc))
    rc, _, err = _run_cli(["simulate", "m.toml", "--tmd", "none"], capsys)
    assert rc == rc_want
    assert err.startswith(line) and err.count("\n") == 1 and "Traceback" not in err, err


WRITE_FAULTS = [("enospc", errno.ENOSPC, "no space left writing"), ("eio", errno.EIO, "input/output error writing"),
                ("edquot", errno.EDQUOT, "disk quota exceeded writing")]


@pytest.mark.parametrize("case, code, words", WRITE_FAULTS, ids=[c[0] for c in WRITE_FAULTS])
def test_a_failed_write_keeps_the_previous_file_and_leaves_no_temporary(tmp_path, capsys, monkeypatch, case, code,
                                                                        words):
    """The fault strikes at the fsync (where a full disk or a dying disk shows up with delayed allocation)."""
    monkeypatch.chdir(tmp_path)
    write_small_model(tmp_path, MODEL, name="m.toml")
    rc, _, err = _run_cli(["simulate", "m.toml", "--tmd", "none", "--out", "x.csv"], capsys)
    assert rc == 0, err
    old = (tmp_path / "x.csv").read_bytes()
    monkeypatch.setattr(fileio.os, "fsync", _raiser(OSError(code, os.strerror(code))))
    rc, _, err = _run_cli(["simulate", "m.toml", "--tmd", "none", "--out", "x.csv"], capsys)
    _assert_one_line_error(rc, err, "simulate", f"{words} x.csv")
    assert (tmp_path / "x.csv").read_bytes() == old
    assert {p.name for p in tmp_path.iterdir()} == {"m.toml", "short.csv", "x.csv"}


def test_a_failed_report_folder_write_keeps_the_previous_folder(tmp_path, monkeypatch):
    target = tmp_path / "rep"
    with fileio.atomic_dir(target) as d:
        (d / "index.html").write_text("first")
    monkeypatch.setattr(fileio.os, "replace", _raiser(OSError(errno.EIO, "Input/output error")))
    with pytest.raises(OutputError, match="input/output error writing .*rep"):
        with fileio.atomic_dir(target) as d:
            (d / "index.html").write_text("second")
    monkeypatch.undo()
    assert (target / "index.html").read_text() == "first"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rep"]


def test_cp1252_terminal_gets_sigma_spelt_out(tmp_path, capsys, monkeypatch):
    """PYTHONIOENCODING=cp1252 has no σ or θ: they are spelt out instead of a UnicodeEncodeError."""
    buf = io.BytesIO()
    stream = io.TextIOWrapper(buf, encoding="cp1252", errors="strict")
    monkeypatch.setattr(sys, "stdout", stream)
    with pytest.raises(SystemExit) as e:
        main(["sample", "--help"])
    assert e.value.code == 0
    stream.flush()
    text = buf.getvalue().decode("cp1252")
    assert "theta" in text and "Bayesian TMD design" in text


def test_a_closed_stdout_pipe_does_not_stop_the_command(tmp_path, capsys, monkeypatch):
    """``tmd-bayes simulate ... | head -1``: printing stops quietly, the command finishes and writes its file."""
    monkeypatch.chdir(tmp_path)
    write_small_model(tmp_path, MODEL, name="m.toml")

    class Closed(io.StringIO):
        def write(self, s):
            raise BrokenPipeError(errno.EPIPE, "Broken pipe")

        def fileno(self):
            raise io.UnsupportedOperation

    monkeypatch.setattr(sys, "stdout", Closed())
    assert main(["simulate", "m.toml", "--tmd", "none", "--out", "x.csv"]) == 0
    assert (tmp_path / "x.csv").read_text().startswith("time_s,")


def test_die_with_parent_and_deferred_signals():
    from tmd_bayes.procs import die_with_parent, signals_deferred

    got = []
    old = signal.signal(signal.SIGHUP, lambda s, f: got.append(time.monotonic()))
    try:
        with signals_deferred():
            os.kill(os.getpid(), signal.SIGHUP)
            t_inside = time.monotonic()
            assert got == []  # held back while the file is written
        assert len(got) == 1 and got[0] >= t_inside
    finally:
        signal.signal(signal.SIGHUP, old)
    child = os.fork()
    if child == 0:  # pragma: no cover - in the child
        os._exit(0 if die_with_parent(os.getppid()) in ("prctl", "watchdog") else 1)
    assert os.waitpid(child, 0)[1] == 0


# ---------------------------------------------------------------- real processes: kill -9, signals, pipes, full disk

def _children(pid):
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True).stdout
    return [int(x) for x in out.split()]


def _alive(pid):
    try:
        with open(f"/proc/{pid}/status") as fh:
            return "zombie" not in fh.read()
    except FileNotFoundError:
        return False


def _start_long(d, out, *extra):
    p = subprocess.Popen([*TOOL, "sample", "long.toml", "--no-progress", "--out", out, "--checkpoint-seconds", "0",
                          *extra], cwd=d, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    for line in p.stdout:  # sampling starts after the header
        if line.startswith("model "):
            break
    return p


def _scenario_kill9(d):
    p = _start_long(d, "k9.nc", "--processes", "2")
    t0 = time.monotonic()
    kids = []
    while time.monotonic() - t0 < 30 and len(kids) < 2:
        kids = _children(p.pid)
        time.sleep(0.1)
    time.sleep(0.3)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    t0 = time.monotonic()
    while time.monotonic() - t0 < 5 and any(_alive(k) for k in kids):
        time.sleep(0.1)
    return {"kids": kids, "alive": [k for k in kids if _alive(k)], "left": sorted(os.listdir(d))}


def _scenario_sighup_and_second_writer(d):
    """Two real `sample` processes started together with the same --out: one takes the lock and runs, the
    other is refused at once; then the runner gets SIGHUP (a closed terminal) and checkpoints."""
    cmd = [*TOOL, "sample", "long.toml", "--no-progress", "--processes", "1", "--out", "same.nc",
           "--checkpoint-seconds", "0"]
    both = [subprocess.Popen(cmd, cwd=d, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             start_new_session=True) for _ in range(2)]
    t0, loser = time.monotonic(), None
    while loser is None and time.monotonic() - t0 < 150:
        loser = next((p for p in both if p.poll() is not None), None)
        time.sleep(0.05)
    if loser is None:  # both are running: the lock did not work
        for p in both:
            p.kill()
            p.wait()
        return {"second": None}
    first = both[1] if loser is both[0] else both[0]
    second = subprocess.CompletedProcess(cmd, loser.returncode, loser.stdout.read(), loser.stderr.read())
    for line in first.stdout:
        if line.startswith("model "):
            break
    time.sleep(0.3)
    os.killpg(first.pid, signal.SIGHUP)
    out, err = first.communicate(timeout=60)
    return {"second": second, "first_rc": first.returncode, "first_err": err}


def _scenario_double_ctrl_c(d):
    p = _start_long(d, "cc.nc", "--processes", "2")
    time.sleep(0.5)
    os.killpg(p.pid, signal.SIGINT)
    time.sleep(0.3)
    os.killpg(p.pid, signal.SIGINT)
    out, err = p.communicate(timeout=60)
    return {"rc": p.returncode, "err": err}


def _scenario_head(d):
    p = subprocess.Popen([*TOOL, "simulate", "m.toml", "--tmd", "none", "--out", "head.csv"], cwd=d,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    first = p.stdout.readline()
    p.stdout.close()  # what `| head -1` does
    err = p.stderr.read().decode()
    p.wait(timeout=120)
    return {"first": first.decode(), "rc": p.returncode, "err": err}


def _scenario_cp1252(d):
    env = dict(os.environ, PYTHONIOENCODING="cp1252")
    return subprocess.run([*TOOL, "sample", "m.toml", "--no-progress", "--processes", "1", "--iterations", "50"],
                          cwd=d, capture_output=True, env=env, timeout=120)


def _scenario_fifo(d):
    os.mkfifo(os.path.join(d, "pipe.toml"))
    return subprocess.run([*TOOL, "simulate", "pipe.toml"], cwd=d, capture_output=True, text=True, timeout=120)


def _mount_tmpfs(path: Path, size="200k") -> str | None:
    path.mkdir()
    if os.geteuid() != 0:
        return "needs root to mount a tmpfs"
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True, text=True)
    return None if r.returncode == 0 else f"cannot mount a tmpfs: {r.stderr.strip()}"


def _scenario_full_disk(d):
    full = Path(d) / "full"
    why = _mount_tmpfs(full)
    if why:
        return {"skip": why}
    try:
        p = subprocess.run([*TOOL, "sample", "m.toml", "--no-progress", "--iterations", "6000", "--out",
                            "full/run.nc"], cwd=d, capture_output=True, text=True, timeout=180)
        return {"p": p, "left": sorted(os.listdir(full))}
    finally:
        subprocess.run(["umount", str(full)], capture_output=True)


SCENARIOS = {"kill9": _scenario_kill9, "sighup": _scenario_sighup_and_second_writer, "ctrlc": _scenario_double_ctrl_c,
             "head": _scenario_head, "cp1252": _scenario_cp1252, "fifo": _scenario_fifo, "full": _scenario_full_disk}


@pytest.fixture(scope="module")
def processes(tmp_path_factory):
    """Every real-process scenario, run side by side (each in its own folder), results by name."""
    from concurrent.futures import ThreadPoolExecutor

    dirs = {}
    for name in SCENARIOS:
        d = tmp_path_factory.mktemp(name)
        write_small_model(d, MODEL, name="m.toml")
        (d / "long.toml").write_text(LONG)
        dirs[name] = d
    # the kernels these processes run, compiled once first (a fresh clone's cold numba cache would otherwise be
    # compiled by seven processes at once, each past the scenarios' waits): a short run of the same model
    warm = tmp_path_factory.mktemp("warm")
    write_small_model(warm, LONG.replace("iterations = 2000000", "iterations = 200"), name="long.toml")
    subprocess.run([*TOOL, "sample", "long.toml", "--no-progress", "--processes", "1", "--out", "w.nc"], cwd=warm,
                   capture_output=True, timeout=600)
    subprocess.run([*TOOL, "simulate", "long.toml", "--tmd", "none"], cwd=warm, capture_output=True, timeout=600)
    with ThreadPoolExecutor(len(SCENARIOS)) as ex:
        futs = {n: ex.submit(f, str(dirs[n])) for n, f in SCENARIOS.items()}
        return {n: (f.result(), dirs[n]) for n, f in futs.items()}


def test_kill_9_of_the_parent_ends_its_workers(processes):
    r, d = processes["kill9"]
    assert len(r["kids"]) == 2, r
    assert r["alive"] == [], f"workers still alive after the parent's kill -9: {r['alive']}"


def test_after_kill_9_the_next_run_cleans_up_and_writes(processes, capsys, monkeypatch):
    r, d = processes["kill9"]
    monkeypatch.chdir(d)
    assert ".k9.nc.lock" in r["left"]  # what the killed run left: its (unheld) lock file
    rc, _, err = _run_cli(["sample", "m.toml", "--no-progress", "--processes", "1", "--iterations", "100",
                           "--out", "k9.nc"], capsys)
    assert rc == 0, err
    assert not [n for n in os.listdir(d) if n.startswith(".k9.nc")]


def test_a_second_writer_is_refused_while_the_first_runs(processes):
    r, _ = processes["sighup"]
    assert r["second"] is not None, "two writers of the same --out ran side by side"
    _assert_one_line_error(r["second"].returncode, r["second"].stderr, "sample",
                           "--out same.nc: another tmd-bayes process (pid ")
    assert r["second"].stdout == ""


def test_sighup_checkpoints_like_sigterm(processes):
    from tmd_bayes.inference.checkpoint import holds_checkpoint

    r, d = processes["sighup"]
    assert r["first_rc"] == 128 + signal.SIGHUP, r["first_err"]
    assert "SIGHUP: stopped at iteration" in r["first_err"] and "checkpoint written to same.nc" in r["first_err"]
    assert holds_checkpoint(d / "same.nc")
    assert sorted(n for n in os.listdir(d) if "same" in n) == ["same.nc"]


def test_a_second_ctrl_c_ends_cleanly(processes):
    from tmd_bayes.inference.checkpoint import holds_checkpoint

    r, d = processes["ctrlc"]
    assert r["rc"] == 128 + signal.SIGINT, r["err"]
    assert "Exception ignored" not in r["err"] and "Traceback" not in r["err"], r["err"]
    assert r["err"].count("\n") == 1 and "checkpoint written to cc.nc" in r["err"]
    assert holds_checkpoint(d / "cc.nc")


def test_head_1_is_no_broken_pipe(processes):
    r, d = processes["head"]
    assert r["first"].startswith("building: 3 floors")
    assert r["rc"] == 0 and r["err"] == "", r["err"]
    assert (d / "head.csv").read_text().startswith("time_s,")


def test_cp1252_terminal_in_a_real_process(processes):
    p, _ = processes["cp1252"]
    assert p.returncode == 0, p.stderr.decode("cp1252")
    out = p.stdout.decode("cp1252")
    assert "sigma_data 0.2 m" in out and "UnicodeEncodeError" not in p.stderr.decode("cp1252")


def test_a_fifo_model_is_refused_not_waited_for(processes):
    p, _ = processes["fifo"]
    _assert_one_line_error(p.returncode, p.stderr, "simulate", "pipe.toml: is a FIFO (named pipe), not a model file")


def test_full_disk_is_one_line_no_segfault_no_temporary(processes):
    r, _ = processes["full"]
    if "skip" in r:
        pytest.skip(r["skip"])
    p = r["p"]
    assert p.returncode == 2, (p.returncode, p.stderr[-2000:])  # not 139 (segfault)
    _assert_one_line_error(p.returncode, p.stderr, "sample", "no space left writing full/run.nc")
    assert r["left"] == []


@pytest.fixture
def full_disk(tmp_path):
    d = tmp_path / "full"
    why = _mount_tmpfs(d)
    if why:
        pytest.skip(why)
    yield d
    subprocess.run(["umount", str(d)], capture_output=True)


def _fill(d: Path, leave: int = 8 * 1024):
    st = os.statvfs(d)
    free = st.f_bavail * st.f_frsize
    with open(d / "pad", "wb") as fh:
        with contextlib.suppress(OSError):
            fh.write(b"\0" * max(0, free - leave))


def test_full_disk_keeps_the_previous_run_file(tmp_path, capsys, monkeypatch, stock, full_disk):
    monkeypatch.chdir(tmp_path)
    write_small_model(tmp_path, MODEL, name="m.toml")
    (full_disk / "run.nc").write_bytes(stock["good.nc"])
    _fill(full_disk)
    rc, _, err = _run_cli(["sample", "m.toml", "--no-progress", "--processes", "1", "--iterations", "3000",
                           "--out", "full/run.nc"], capsys)
    _assert_one_line_error(rc, err, "sample", "no space left writing full/run.nc")
    assert (full_disk / "run.nc").read_bytes() == stock["good.nc"]
    assert sorted(os.listdir(full_disk)) == ["pad", "run.nc"]


def test_full_disk_at_a_checkpoint(tmp_path, capsys, monkeypatch, full_disk):
    monkeypatch.chdir(tmp_path)
    write_small_model(tmp_path, MODEL, name="m.toml")
    _fill(full_disk)
    rc, _, err = _run_cli(["sample", "m.toml", "--no-progress", "--processes", "1", "--iterations", "3000",
                           "--checkpoint-every", "500", "--out", "full/ck.nc"], capsys)
    _assert_one_line_error(rc, err, "sample", "no space left writing full/ck.nc")
    assert sorted(os.listdir(full_disk)) == ["pad"]


def test_full_disk_simulate_csv_and_report_folder(tmp_path, capsys, monkeypatch, stock, full_disk):
    monkeypatch.chdir(tmp_path)
    write_small_model(tmp_path, MODEL, name="m.toml")
    (tmp_path / "good.nc").write_bytes(stock["good.nc"])
    _fill(full_disk, leave=1024)
    rc, _, err = _run_cli(["simulate", "--tmd", "none", "--out", "full/x.csv"], capsys)
    _assert_one_line_error(rc, err, "simulate", "no space left writing full/x.csv")
    rc, _, err = _run_cli(["report", "good.nc", "--out", "full/rep", "--dpi", "20"], capsys)
    _assert_one_line_error(rc, err, "report", "no space left writing full/rep")
    assert sorted(os.listdir(full_disk)) == ["pad"]


def test_write_bytes_atomic_on_a_full_disk(full_disk):
    (full_disk / "f.bin").write_bytes(b"previous")
    _fill(full_disk)
    with pytest.raises(OutputError, match="no space left writing .*f.bin"):
        fileio.write_bytes_atomic(full_disk / "f.bin", b"x" * 100_000)
    assert (full_disk / "f.bin").read_bytes() == b"previous"
    assert sorted(os.listdir(full_disk)) == ["f.bin", "pad"]


def test_workers_of_a_library_pool_end_with_their_parent(tmp_path):
    """PyMC starts its own workers: through procs.parent_bound_context they die with the run (kill -9 of the
    parent), like the hand-written sampler's pool workers."""
    script = ("import sys, time\nfrom tmd_bayes.procs import parent_bound_context\n"
              "p = parent_bound_context().Process(target=time.sleep, args=(120,), daemon=True)\np.start()\n"
              "print(p.pid, flush=True)\ntime.sleep(120)\n")
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, cwd=tmp_path)
    child = int(parent.stdout.readline())
    assert _alive(child)
    parent.kill()
    parent.wait()
    t0 = time.monotonic()
    while _alive(child) and time.monotonic() - t0 < 5:
        time.sleep(0.05)
    assert not _alive(child)


def test_html_kind_replaces_only_our_pages(tmp_path):
    from tmd_bayes.report.html import Page

    ours, theirs = tmp_path / "ours.html", tmp_path / "theirs.html"
    ours.write_text(Page("tmd-bayes study").render())
    theirs.write_text("<!DOCTYPE html><html><head><title>My homepage</title></head></html>\n")
    assert fileio.check_output_path(ours, kind=fileio.HTML) == ours
    with pytest.raises(UsageError, match="theirs.html: exists and is not a page written by tmd-bayes"):
        fileio.check_output_path(theirs, kind=fileio.HTML)
