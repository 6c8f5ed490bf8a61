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
