"""Hostile-case catalogue of `tmd-bayes study` (issue 26): paths, resume, checks before running, labels, clusters,
signals, the study page.

Each case is one parametrized id ``<category>-<what>``. Refusals go through the CLI entry in this process
(``tmd_bayes.cli.main(argv)``) and must be: exit status 2, one line on stderr (``tmd-bayes study: error: ...``)
naming the culprit, no traceback, nothing written (every file under the test folder as it was, no lock left) and
no Dask cluster started (``dask_client`` is replaced by a tripwire). Finished case files are made in this process by
:func:`run_case` (a pure function), so resume cases need no cluster either. The cluster faults run a real
``dask scheduler`` (+ ``dask worker``) on 127.0.0.1 as subprocesses, bounded in time and killed in the finalizer
(``-m slow``).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from small_model import START_AND_STEPS, small_model_text, write_small_model

from tmd_bayes.cli import main
from tmd_bayes.workflows import cluster as cl
from tmd_bayes.workflows import study as st

MODEL = small_model_text("iterations = 300\nburn = 0.2\nchains = 2\nseed = 1\n" + START_AND_STEPS)
STUDY = '[study]\nmodel = "small.toml"\nseed = 11\n[study.axes]\n"building.floors" = [2, 3]\n'
TMD_SET = ('"tmd.{n}.stiffness_MN_per_m" = 3.0\n"tmd.{n}.damping_MNs_per_m" = 0.1\n')


def study_text(axes: str, sets: str = "", sampler: str = "mh", extra: str = "") -> str:
    return (f'[study]\nmodel = "small.toml"\nsampler = "{sampler}"\nseed = 11\n{extra}[study.set]\n{sets}\n'
            f'[study.axes]\n{axes}\n')


def snapshot(root: Path) -> dict:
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


def refused(argv, capsys, message, command="study"):
    rc = main(argv)
    cap = capsys.readouterr()
    err = cap.err
    assert rc == 2, (rc, err, cap.out)
    assert "Traceback" not in err and err.startswith(f"tmd-bayes {command}: error: "), err
    assert err.count("\n") == 1, err
    assert message in err, err
    return err


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """The small model, a 2-case study, and a finished study folder ``done`` (case files made by run_case here)."""
    d = tmp_path_factory.mktemp("hostile_study")
    write_small_model(d, MODEL)
    (d / "s.toml").write_text(STUDY)
    study = st.load_study(d / "s.toml")
    done = d / "done"
    (done / "cases").mkdir(parents=True)
    (done / st.STUDY_MARKER).write_text("study\n")
    summaries = {}
    for c in study.cases:
        res = st.run_case(c.id, study.model_text, study.model_path, c.overrides, study.sampler)
        st._write_case(done, c, res)
        summaries[c.id] = res.summary
    st.save_dataset(st.study_dataset(study, summaries), done / "study.nc")  # as run_study writes it
    (done / "index.html").write_text(STUB_PAGE)
    return d


#: a page of ours (the generator tag), standing in for the drawn one where the drawing is not what is tested
STUB_PAGE = '<html><head><meta name="generator" content="tmd-bayes"></head></html>\n'


@pytest.fixture
def no_page(monkeypatch):
    """The study page as a stub (drawing it is tested by the page cases)."""
    import tmd_bayes.report.study as rs

    def stub(ds, out, **kw):
        (Path(out) / "index.html").write_text(STUB_PAGE)
        return Path(out) / "index.html"

    monkeypatch.setattr(rs, "write_study_page", stub)


@pytest.fixture
def ws_real(world, tmp_path, monkeypatch):
    """A fresh copy of the world in tmp_path (cwd)."""
    for p in world.iterdir():
        (shutil.copytree if p.is_dir() else shutil.copy2)(p, tmp_path / p.name)
    monkeypatch.chdir(tmp_path)
    return tmp_path


@pytest.fixture
def ws(ws_real, monkeypatch):
    """:func:`ws_real` with a tripwire instead of any Dask cluster."""
    tmp_path = ws_real

    def tripwire(*a, **k):
        raise AssertionError("a Dask cluster was started")

    monkeypatch.setattr(cl, "dask_client", tripwire)
    return tmp_path


# =============================================================================================== refused up front
# (id, study file text or None for s.toml, extra argv, message); the study runs nothing and writes nothing

LONG = "a" * 300
PRECHECK_CASES = [
    # ------------------------------------------------------------------ checks as strong as `sample`'s, per case
    ("prechecks-record-missing-in-axis", study_text('"record.path" = ["short.csv", "nowhere.csv"]'), [],
     'nowhere.csv: no such file'),
    ("prechecks-record-dev-zero", study_text('"record.path" = ["/dev/zero"]'), [],
     "/dev/zero: is a character device, not a record file"),
    ("prechecks-record-fifo", study_text('"record.path" = ["fifo"]'), [], "fifo: is a FIFO (named pipe)"),
    ("prechecks-record-folder", study_text('"record.path" = ["sub"]'), [], "sub: is a folder, not a record file"),
    ("prechecks-record-not-text", study_text('"record.path" = ["binary.csv"]'), [], "binary.csv: not a text file"),
    ("prechecks-record-nan", study_text('"record.path" = ["nan.csv"]'), [], "nan.csv: line 3: value 'nan'"),
    ("prechecks-bins-100000", study_text('"building.floors" = [2]', '"sampler.bins" = 100000'), [],
     "[sampler] bins = 100000 needs"),
    ("prechecks-iterations-1e11", study_text('"building.floors" = [2]', '"sampler.iterations" = 1e11'), [],
     "[sampler] iterations = 100000000000 (2 chains x 80,000,000,000 kept draws) needs"),
    ("prechecks-iterations-zero", study_text('"building.floors" = [2]', '"sampler.iterations" = 0'), [],
     "iterations = 0: must be >= 1"),
    ("prechecks-chains-1e8", study_text('"building.floors" = [2]', '"sampler.chains" = 100000000'), [],
     "(100000000 chains x 240 kept draws) needs"),
    ("prechecks-initial-outside-prior",
     study_text('"building.floors" = [2]', '"sampler.initial" = { m_d = -0.03, k_d = 3.0, c_d = 0.12 }'), [],
     "initial = {m_d = -0.03, k_d = 3, c_d = 0.12}: outside the prior's support"),
    ("prechecks-initial-nan",
     study_text('"building.floors" = [2]', '"sampler.initial" = { m_d = nan, k_d = 3.0, c_d = 0.12 }'), [],
     "initial = {m_d = nan, k_d = 3, c_d = 0.12}: outside the prior's support"),
    ("prechecks-initial-in-axis-second-case",
     study_text('"sampler.initial" = [{ m_d = 0.03, k_d = 3.0, c_d = 0.12 }, { m_d = 0.03, k_d = -3.0, c_d = 0.12 }]'),
     [], "outside the prior's support"),
    ("prechecks-nuts-with-newmark", study_text('"building.floors" = [2]', '"simulation.method" = "newmark"', "nuts"),
     [], "[simulation] method = newmark: NUTS needs the exact gradient"),
    ("prechecks-every-theta-unstable", study_text('"building.story_stiffness_MN_per_m" = [650.0, 1e7]'), [],
     "RK4 unstable there"),
    ("prechecks-start-beyond-stroke-limit",
     study_text('"building.floors" = [2]', '"likelihood.stroke_limit_m" = 1e-9'), [],
     "exceeds [likelihood] stroke_limit_m = 1e-09"),
    ("prechecks-smc-one-chain", study_text('"building.floors" = [2]', '"sampler.chains" = 1', "smc"), [],
     "[sampler] chains = 1: SMC needs at least 2 chains"),
    ("prechecks-burn-one", study_text('"building.floors" = [2]', '"sampler.burn" = 1.0'), [],
     "burn = 1.0: must be in [0, 1)"),
    ("prechecks-unknown-sampler", study_text('"building.floors" = [2]', "", "hmc"), [],
     "sampler = 'hmc': unknown"),
    ("prechecks-size-1e6", study_text('"building.floors" = [' + ",".join(map(str, range(1, 1001))) + ']\n'
                                      '"building.floor_mass_t" = [' + ",".join(f"{x}.5" for x in range(1, 1001)) + "]"),
     [], "1,000,000 cases (1000 x 1000); a study holds at most 10,000"),
    ("prechecks-size-zipped-20001", study_text('"sampler.iterations" = [' + ",".join(map(str, range(300, 20301)))
                                               + "]", extra="zip = true\n"),
     [], "20,001 cases (20001 zipped); a study holds at most 10,000"),
    ("prechecks-workers-zero", None, ["--workers", "0"], "--workers 0: must be >= 1"),
    ("prechecks-workers-negative", None, ["--workers", "-4"], "--workers -4: must be >= 1"),
    ("prechecks-workers-with-scheduler", None, ["--workers", "2", "--scheduler", "tcp://127.0.0.1:8786"],
     "--workers applies to the local cluster"),
    ("prechecks-timeout-zero", None, ["--timeout", "0"], "--timeout 0: must be a number of seconds > 0"),
    ("prechecks-timeout-negative", None, ["--timeout", "-1"], "--timeout -1: must be a number of seconds > 0"),
    ("prechecks-timeout-nan", None, ["--timeout", "nan"], "--timeout nan: must be a number of seconds > 0"),
    ("prechecks-timeout-inf", None, ["--timeout", "inf"], "--timeout inf: must be a number of seconds > 0"),
    # ------------------------------------------------------------------ labels and ids
    ("labels-300-characters", study_text('"building.floors" = [2]\n[study.labels]\n"building.floors" = ["'
                                         + LONG + '"]'), [], "is 300 characters (at most 100)"),
    ("labels-101-characters", study_text('"building.floors" = [2]\n[study.labels]\n"building.floors" = ["'
                                         + "b" * 101 + '"]'), [], "is 101 characters (at most 100)"),
    ("labels-value-300-characters", study_text('"record.path" = ["' + "r" * 296 + '.csv"]'), [],
     "is 300 characters (at most 100); give shorter [study.labels]"),
    ("labels-id-over-200", study_text("\n".join(f'"sampler.{k}" = [{v}]' for k, v in
                                                (("iterations", 300), ("bins", 20), ("thin", 1)))
                                      + '\n[study.labels]\n' + "\n".join(f'"sampler.{k}" = ["{c * 80}"]' for k, c in
                                                                       (("iterations", "i"), ("bins", "b"),
                                                                        ("thin", "t")))), [],
     "characters (at most 200: it names the case file)"),
    ("labels-same-id-after-slug", study_text('"building.floors" = [2, 3]\n[study.labels]\n'
                                             '"building.floors" = ["a/b", "a-b"]'), [], "have the same id 'floors=a-b'"),
    ("labels-duplicate", study_text('"building.floors" = [2, 3]\n[study.labels]\n"building.floors" = ["x", "x"]'),
     [], "the value 'x' appears twice"),
    ("labels-not-strings", study_text('"building.floors" = [2, 3]\n[study.labels]\n"building.floors" = [1, 2]'),
     [], "expected a list of strings"),
    ("labels-count-mismatch", study_text('"building.floors" = [2, 3]\n[study.labels]\n"building.floors" = ["a"]'),
     [], "1 labels for 2 values"),
    ("labels-not-an-axis", study_text('"building.floors" = [2, 3]\n[study.labels]\n"priors" = ["a"]'),
     [], '[study.labels] "priors": not an axis'),
    # ------------------------------------------------------------------ --out
    ("paths-out-unmarked-nonempty-folder", None, ["--out", "mydocs"],
     "--out mydocs: is a folder that does not hold a tmd-bayes study (no .tmd-bayes-study in it)"),
    ("paths-out-is-a-file", None, ["--out", "notes.txt"], "--out notes.txt: is a file; give a folder"),
    ("paths-out-parent-missing", None, ["--out", "nowhere/deeper"], "folder nowhere does not exist"),
    ("paths-out-holds-the-study", None, ["--out", "."], "holds the input"),
    ("paths-out-is-a-fifo", None, ["--out", "fifo"], "fifo"),
    ("paths-out-symlink-to-unmarked-folder", None, ["--out", "docslink"], "does not hold a tmd-bayes study"),
    ("paths-out-report-folder", None, ["--out", "report"], "does not hold a tmd-bayes study"),
    ("paths-out-foreign-study-nc", None, ["--out", "fake"], "does not hold a tmd-bayes study"),
    ("paths-resume-without-study", None, ["--out", "empty", "--resume"], "holds no study"),
    # ------------------------------------------------------------------ --scheduler refused at once
    ("cluster-scheduler-not-a-url", None, ["--scheduler", "not a url"], "--scheduler not a url: not an address"),
    ("cluster-scheduler-tcp-nothing", None, ["--scheduler", "tcp://"], "--scheduler tcp://: not an address"),
    ("cluster-scheduler-inproc", None, ["--scheduler", "inproc://nothing"],
     "an inproc:// scheduler lives inside one process"),
    ("cluster-scheduler-port-99999", None, ["--scheduler", "tcp://127.0.0.1:99999"], "port 99999 is not in 1..65535"),
    ("cluster-scheduler-port-0", None, ["--scheduler", "tcp://127.0.0.1:0"], "port 0 is not in 1..65535"),
    ("cluster-scheduler-http-scheme", None, ["--scheduler", "http://127.0.0.1:8786"], "unknown scheme 'http://'"),
    ("cluster-scheduler-no-port", None, ["--scheduler", "tcp://127.0.0.1"], "not an address"),
    ("cluster-scheduler-path", None, ["--scheduler", "tcp://127.0.0.1:8786/../x"], "not an address"),
]


def _hostile_files(root: Path):
    (root / "mydocs").mkdir()
    (root / "mydocs" / "thesis.tex").write_text("\\documentclass{article}\n")
    (root / "docslink").symlink_to("mydocs")
    (root / "notes.txt").write_text("my notes\n")
    (root / "sub").mkdir()
    (root / "empty").mkdir()
    (root / "report").mkdir()
    (root / "report" / ".tmd-bayes-report").write_text("report\n")
    (root / "report" / "index.html").write_text("<title>tmd-bayes report</title>\n")
    (root / "fake").mkdir()
    (root / "fake" / "study.nc").write_text("not netCDF\n")
    (root / "binary.csv").write_bytes(b"\x00\xff\xfe\x81garbage\x00")
    (root / "nan.csv").write_text("time,acc\n0,0\n0.02,nan\n0.04,0.1\n")
    os.mkfifo(root / "fifo")


@pytest.mark.parametrize("case, text, extra, message", PRECHECK_CASES, ids=[c[0] for c in PRECHECK_CASES])
def test_refused_before_anything_runs(ws, capsys, case, text, extra, message):
    _hostile_files(ws)
    study = "s.toml"
    if text is not None:
        (ws / "bad.toml").write_text(text)
        study = "bad.toml"
    before = snapshot(ws)
    argv = ["study", study, "--out", "new_out", "--no-progress"]
    if "--out" in extra:  # the case's own --out replaces the default one
        i = extra.index("--out")
        argv[3], extra = extra[i + 1], extra[:i] + extra[i + 2:]
    refused(argv + extra, capsys, message)
    assert snapshot(ws) == before  # nothing written, no lock or temporary left


# =============================================================================================== file names
NASTY_AXES = [  # TMD case names (dotted keys split on dots, so a name holds none)
    ("paths-axis-name-absolute", "/elsewhere/x", 1),
    ("paths-axis-name-double-slash", "//net/share", 1),
    ("paths-axis-name-backslash", "a\\\\b", 1),
    ("paths-axis-name-trailing-slash", "dir/", 1),
    ("paths-axis-name-spaces", "my damper", 1),
    ("paths-axis-name-unicode", "dämpfer/β", 1),
    ("paths-axis-name-newline", "a\\nb", 1),
    ("paths-two-tmd-axes-with-slashes", "a/b", 2),
]


@pytest.mark.parametrize("case, tmd, n", NASTY_AXES, ids=[c[0] for c in NASTY_AXES])
def test_every_case_file_lies_inside_out_cases(ws, case, tmd, n):
    """Axis names and TMD case names become case ids slugged: no separator, no leading dot, never outside
    DIR/cases (the issue's axis "tmd./elsewhere/x.mass_t" wrote to /elsewhere/...)."""
    names = [tmd] + ([f"{tmd}2"] if n == 2 else [])
    axes = "\n".join(f'"tmd.{t}.mass_t" = [100, 120]' for t in names)
    sets = "".join(TMD_SET.format(n=t) for t in names)
    (ws / "nasty.toml").write_text(study_text(axes, sets))
    study = st.load_study(ws / "nasty.toml")
    assert len(study.cases) == 2 ** n
    out = ws / "o"
    for c in study.cases:
        assert "/" not in c.id and "\\" not in c.id and not c.id.startswith(".") and "\n" not in c.id, c.id
        assert st.case_path(out, c).resolve().parent == (out / "cases").resolve()
        assert all(a.name == st._slug(a.name) for a in study.axes)
    finished, todo = st.check_out_dir(study, out, resume=False)
    assert not finished and len(todo) == 2 ** n and not out.exists()


NASTY_LABELS = [
    ("paths-label-slash", "a/b"), ("paths-label-dotdot", ".."), ("paths-label-absolute", "/etc/passwd"),
    ("paths-label-backslash", "c:\\\\x"), ("paths-label-empty", ""), ("paths-label-unicode", "ζ≈0.05"),
    ("paths-label-leading-dot", ".bashrc"), ("paths-label-nul", "a\\u0000b"),
]


@pytest.mark.parametrize("case, label", NASTY_LABELS, ids=[c[0] for c in NASTY_LABELS])
def test_labels_become_safe_file_names(ws, case, label):
    (ws / "lab.toml").write_text(study_text('"building.floors" = [2, 3]\n[study.labels]\n'
                                            f'"building.floors" = ["{label}", "three"]'))
    study = st.load_study(ws / "lab.toml")
    cid = study.cases[0].id
    assert cid.startswith("floors=") and "/" not in cid and "\\" not in cid and "\x00" not in cid, cid
    assert st.case_path(ws / "o", study.cases[0]).resolve().parent == (ws / "o" / "cases").resolve()


@pytest.mark.parametrize("case", ["labels-100-characters-accepted"])
def test_labels_at_the_limit_are_accepted(ws, case):
    (ws / "lab.toml").write_text(study_text('"building.floors" = [2]\n[study.labels]\n"building.floors" = ["'
                                            + "c" * st.MAX_LABEL_CHARS + '"]'))
    assert len(st.load_study(ws / "lab.toml").cases[0].id) == len("floors=") + st.MAX_LABEL_CHARS


# =============================================================================================== resume
def _edit_case(path: Path, *, attrs=None, draws=None, drop=()):
    import h5py

    with h5py.File(path, "r+") as f:
        g = f["posterior"]
        for k, v in (attrs or {}).items():
            g.attrs[k] = v
        for k in drop:
            del g.attrs[k]
        for k, fn in (draws or {}).items():
            g[k][...] = fn(g[k][...])


def _first_case(root: Path) -> Path:
    return sorted((root / "done" / "cases").glob("*.nc"))[0]


def _summary_with(path, **changes):
    import h5py

    with h5py.File(path, "r") as f:
        s = json.loads(f["posterior"].attrs["study_summary"])
    s.update(changes)
    return json.dumps(s)


RESUME_CASES = [
    # (id, how to change the world, message)
    ("resume-record-doubled", lambda r: _double_record(r), "made from other inputs"),
    ("resume-record-doubled-one-case-deleted", lambda r: (_double_record(r), _first_case(r).unlink()),
     "made from other inputs"),
    ("resume-record-one-byte", lambda r: (r / "short.csv").write_text((r / "short.csv").read_text() + "\n"),
     "made from other inputs"),
    ("resume-model-changed", lambda r: (r / "small.toml").write_text(MODEL.replace("sd = 1.5", "sd = 1.6")),
     "made from other inputs"),
    ("resume-study-set-added", lambda r: (r / "s.toml").write_text(STUDY.replace(
        "[study.axes]", '[study.set]\n"sampler.bins" = 25\n[study.axes]')), "made from other inputs"),
    ("resume-study-seed-changed", lambda r: (r / "s.toml").write_text(STUDY.replace("seed = 11", "seed = 12")),
     "made from other inputs"),
    ("resume-package-version-changed", lambda r: None, "made from other inputs"),  # see the test body
    ("resume-edited-summary-mean", lambda r: _edit_case(_first_case(r), attrs={
        "study_summary": _summary_with(_first_case(r), mean=[0.5, 9.0, 0.9])}), "damaged case file"),
    ("resume-edited-summary-whitespace", lambda r: _edit_case(_first_case(r), attrs={
        "study_summary": _summary_with(_first_case(r)) + " "}), "damaged case file"),
    ("resume-edited-draws", lambda r: _edit_case(_first_case(r), draws={"m_d": lambda a: a * 2}),
     "damaged case file"),
    ("resume-one-draw-edited", lambda r: _edit_case(_first_case(r), draws={"k_d": lambda a: _bump_one(a)}),
     "damaged case file"),
    ("resume-digest-edited", lambda r: _edit_case(_first_case(r), attrs={"study_case_digest": "0" * 64}),
     "damaged case file"),
    ("resume-digest-removed", lambda r: _edit_case(_first_case(r), drop=("study_case_digest",)),
     "damaged case file"),
    ("resume-summary-not-json", lambda r: _edit_case(_first_case(r), attrs={"study_summary": "{not json"}),
     "damaged case file"),
    ("resume-key-removed", lambda r: _edit_case(_first_case(r), drop=("study_case_key",)),
     "not a finished case file of a study"),
    ("resume-case-file-garbage", lambda r: _first_case(r).write_bytes(b"\x89HDF\r\n\x1a\n" + b"\x00" * 40),
     "not a finished case file of a study"),
    ("resume-case-file-is-a-folder", lambda r: (_first_case(r).unlink(), _first_case_path(r).mkdir()),
     "not a finished case file of a study"),
]


def _first_case_path(root):
    study = st.load_study(root / "s.toml")
    return st.case_path(root / "done", study.cases[0])


def _double_record(root: Path):
    lines = (root / "short.csv").read_text().splitlines()
    out = [lines[0]] + [f"{t},{2 * float(a)!r}" for t, a in (ln.split(",") for ln in lines[1:])]
    (root / "short.csv").write_text("\n".join(out) + "\n")


def _bump_one(a):
    a = np.array(a)
    a.flat[7] = np.nextafter(a.flat[7], np.inf)
    return a


@pytest.mark.parametrize("case, change, message", RESUME_CASES, ids=[c[0] for c in RESUME_CASES])
def test_resume_never_mixes_inputs_or_trusts_an_edited_case(ws, capsys, monkeypatch, case, change, message):
    """Every case key hashes what the case reads (model text, overrides, seed, record data, package version); a
    case file whose summary no longer matches its draws is refused, not trusted. Refused up front: nothing written,
    no cluster started."""
    change(ws)
    if case == "resume-package-version-changed":
        import tmd_bayes._version

        monkeypatch.setattr(tmd_bayes._version, "__version__", tmd_bayes._version.__version__ + ".post1")
    before = snapshot(ws)
    refused(["study", "s.toml", "--out", "done", "--resume", "--no-progress"], capsys, message)
    assert snapshot(ws) == before


@pytest.mark.parametrize("case", ["resume-suite-member-changed"])
def test_resume_keys_hash_the_suite_members(ws, case):
    """A glob suite: changing one member's bytes changes every case key (inputs_sha256 over the members)."""
    recs = ws / "recs"
    recs.mkdir()
    for i in range(2):
        shutil.copy(ws / "short.csv", recs / f"r{i}.csv")
    (ws / "suite.toml").write_text(MODEL.replace('path = "short.csv"\nunits = "g"',
                                                 'suite = "recs/*.csv"\nunits = "g"'))
    from tmd_bayes.config import load_model

    m = load_model(ws / "suite.toml")
    a = st.inputs_sha256(m)
    (recs / "r1.csv").write_text((recs / "r1.csv").read_text().replace("0.02,", "0.02,1", 1))
    assert st.inputs_sha256(load_model(ws / "suite.toml")) != a
    assert len(m.input_files()) == 3


@pytest.mark.parametrize("case", ["resume-stale-temporaries-cleaned"])
def test_resume_with_every_case_finished_runs_no_cluster_and_cleans_stale_temporaries(ws, capsys, no_page, case):
    """The temporaries a killed run left in cases/ go on resume (the folder's lock is held); the finished cases
    are kept byte for byte; a file not of ours in cases/ stays."""
    cases = ws / "done" / "cases"
    stale = [cases / ".floors=2.nc.123456-abcdefgh.tmp", cases / ".floors=3.nc.AbCd_123.tmp"]
    for p in stale:
        p.write_bytes(b"half a case")
    (cases / "README.txt").write_text("mine\n")
    kept = {p.name: p.read_bytes() for p in cases.glob("*.nc")}
    assert main(["study", "s.toml", "--out", "done", "--resume", "--no-progress"]) == 0
    assert "ran 0, skipped 2" in capsys.readouterr().out
    assert not any(p.exists() for p in stale) and (cases / "README.txt").is_file()
    assert {p.name: p.read_bytes() for p in cases.glob("*.nc")} == kept
    assert not list(ws.glob(".done.lock")) and (ws / "done" / st.STUDY_MARKER).is_file()


@pytest.mark.parametrize("case", ["paths-out-own-folders-accepted"])
def test_check_out_dir_accepts_its_own_folders(ws, case):
    """An empty folder, a marked one, and one holding a study.nc of ours (written before folders were marked)."""
    study = st.load_study(ws / "s.toml")
    (ws / "empty").mkdir()
    assert len(st.check_out_dir(study, ws / "empty", resume=False)[1]) == 2
    legacy = ws / "legacy"
    legacy.mkdir()
    shutil.copy(ws / "done" / "study.nc", legacy / "study.nc")
    assert len(st.check_out_dir(study, legacy, resume=False)[1]) == 2
    assert len(st.check_out_dir(study, ws / "done", resume=True)[0]) == 2


# =============================================================================================== workers
@pytest.mark.parametrize("case", ["prechecks-workers-capped-and-memory"])
def test_workers_are_capped_at_the_cases_and_checked_against_memory(monkeypatch, case):
    from tmd_bayes import fileio
    from tmd_bayes.errors import UsageError

    assert st.local_workers(100000, 3) == 3 and st.local_workers(None, 1) == 1
    monkeypatch.setattr(fileio, "memory_limit", lambda: int(1e9))
    assert st.local_workers(2, 10) == 2  # 2 x 300 MB fit in 1 GB
    with pytest.raises(UsageError, match=r"--workers 8 \(8 worker processes and their nannies for 10 cases\) "
                                         r"needs 2.4 GB of memory; this machine has 1.0 GB"):
        st.local_workers(8, 10)


@pytest.mark.parametrize("case", ["prechecks-workers-memory-cli"])
def test_workers_memory_refusal_through_the_cli(ws, capsys, monkeypatch, case):
    from tmd_bayes import fileio

    monkeypatch.setattr(fileio, "memory_limit", lambda: int(1e8))
    (ws / "done" / "cases" / sorted(os.listdir(ws / "done" / "cases"))[0]).unlink()
    before = snapshot(ws)
    refused(["study", "s.toml", "--out", "done", "--workers", "4", "--no-progress"], capsys,
            "--workers 4 (1 worker processes and their nannies for 1 cases) needs 300.0 MB of memory")
    assert snapshot(ws) == before


# =============================================================================================== other commands
@pytest.mark.parametrize("case", ["paths-integrators-out-model-folder"])
def test_integrators_out_onto_the_models_folder_is_refused(ws, capsys, case):
    before = snapshot(ws)
    refused(["integrators", "small.toml", "--out", ".", "--no-opensees", "--substeps", "1"], capsys,
            "--out .: holds the input", command="integrators")
    assert snapshot(ws) == before


@pytest.mark.parametrize("address, message", [
    ("not a url", "not an address"), ("tcp://", "not an address"), ("inproc://nothing", "inproc://"),
    ("tcp://127.0.0.1:99999", "port 99999 is not in 1..65535"),
], ids=["cluster-sample-not-a-url", "cluster-sample-tcp-nothing", "cluster-sample-inproc", "cluster-sample-port-99999"])
def test_sample_scheduler_refused_at_once(ws, capsys, address, message):
    before = snapshot(ws)
    refused(["sample", "small.toml", "--scheduler", address, "--out", "run.nc", "--no-progress"], capsys, message,
            command="sample")
    assert snapshot(ws) == before


# =============================================================================================== servers that are not Dask
def _free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


@pytest.fixture
def silent_server():
    """Accepts connections and never answers."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(8)
    yield f"tcp://127.0.0.1:{s.getsockname()[1]}"
    s.close()


@pytest.fixture
def http_server():
    import http.server

    class Quiet(http.server.BaseHTTPRequestHandler):
        def log_message(self, *a):
            pass

    h = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Quiet)
    t = threading.Thread(target=h.serve_forever, daemon=True)
    t.start()
    yield f"tcp://127.0.0.1:{h.server_address[1]}"
    h.shutdown()
    h.server_close()


@pytest.mark.parametrize("server, message", [
    ("silent", "no Dask scheduler answered within 1 s"), ("http", "--scheduler tcp://127.0.0.1:"),
    ("refused", "cannot connect (connection refused)"),
], ids=["cluster-accept-and-never-answer", "cluster-http-server", "cluster-nothing-listening"])
def test_a_server_that_is_not_dask_is_one_line_in_bounded_time(ws, capsys, request, server, message):
    """The probe bounds the handshake Dask's connect timeout does not cover; nothing is left behind."""
    address = {"silent": lambda: request.getfixturevalue("silent_server"),
               "http": lambda: request.getfixturevalue("http_server"),
               "refused": lambda: f"tcp://127.0.0.1:{_free_port()}"}[server]()
    before = snapshot(ws)
    refused(["study", "s.toml", "--out", "new_out", "--scheduler", address, "--timeout", "1", "--no-progress"],
            capsys, message)
    assert snapshot(ws) == before


# =============================================================================================== the watch
class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def _watch(timeout=10.0):
    clock = Clock()
    return cl.ClusterWatch("tcp://h:1", timeout, settle=2.0, clock=clock), clock


def _advance(w, clock, seconds, workers, joins=-1, step=1.0):
    end = clock.t + seconds
    while clock.t < end:
        clock.t += step
        w.poll(workers, joins)


WATCH_CASES = [
    ("cluster-watch-no-workers", [(12, set(), 0)], "no workers: the scheduler tcp://h:1 has had no worker for 10 s"),
    ("cluster-watch-all-workers-lost", [(5, {"a", "b"}, 2), (12, set(), 2)],
     "workers lost: all 2 worker(s) of tcp://h:1 left"),
    ("cluster-watch-restarting-loop", [(12, "flap", None)], "workers keep restarting"),
    ("cluster-watch-restarting-seen-by-events", [(12, set(), "inc")], "workers keep restarting"),
    ("cluster-watch-stable-worker-long-case", [(300, {"a"}, 1)], None),
    ("cluster-watch-worker-comes-in-time", [(8, set(), 0), (10, {"a"}, 1)], None),
]


@pytest.mark.parametrize("case, phases, message", WATCH_CASES, ids=[c[0] for c in WATCH_CASES])
def test_cluster_watch_bounds_every_wait(case, phases, message):
    w, clock = _watch()

    def run():
        joins = 0
        for seconds, workers, j in phases:
            end = clock.t + seconds
            k = 0
            while clock.t < end:
                clock.t += 1.0
                k += 1
                if workers == "flap":  # a new worker every second, gone the next
                    w.poll({f"w{k}"}, -1)
                elif j == "inc":  # the scheduler's log: a worker joined (and left) between two polls
                    joins += 1
                    w.poll(set(), joins)
                else:
                    w.poll(workers, j)

    if message is None:
        run()
    else:
        with pytest.raises(cl.ClusterError, match=message.replace("(", r"\(").replace(")", r"\)")):
            run()


@pytest.mark.parametrize("case", ["cluster-watch-progress-resets"])
def test_cluster_watch_progress_resets_the_wait(case):
    w, clock = _watch()
    for _ in range(30):  # 30 s without a usable worker, but a case finishes every 5 s
        clock.t += 1.0
        if clock.t % 5 == 0:
            w.progress()
        w.poll({f"w{clock.t}"})


# =============================================================================================== signals (in process)
@pytest.mark.parametrize("sig", ["SIGTERM", "SIGHUP", "SIGINT"],
                         ids=["signals-sigterm-while-running", "signals-sighup-while-running",
                              "signals-sigint-while-running"])
def test_a_stop_signal_while_running_is_ctrl_c(ws, capsys, monkeypatch, sig):
    """SIGTERM and SIGHUP stop a study as Ctrl-C does: exit 128 + signal, the resume hint, finished cases kept,
    the folder's lock released, nothing else written."""
    signum = int(getattr(signal, sig))
    victim = sorted((ws / "done" / "cases").glob("*.nc"))[0]
    victim.unlink()

    def running(*a, **k):
        os.kill(os.getpid(), signum)
        time.sleep(5)
        raise AssertionError("the signal did not stop the study")

    monkeypatch.setattr(st, "_run_cases", running)
    index = (ws / "done" / "index.html").read_bytes()
    # what the process had before (SIG_IGN for SIGINT where pytest was started in the background by a shell)
    handler = signal.getsignal(signum)
    rc = main(["study", "s.toml", "--out", "done", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 128 + signum, err
    assert f"tmd-bayes study: {sig}: interrupted: 1 of 2 cases finished" in err and "--resume" in err
    assert "Traceback" not in err and err.count("\n") == 1
    assert not (ws / ".done.lock").exists() and (ws / "done" / "index.html").read_bytes() == index
    assert signal.getsignal(signum) is handler  # handlers restored


@pytest.mark.parametrize("case", ["signals-sigterm-during-checks"])
def test_a_stop_signal_during_the_checks(ws, capsys, monkeypatch, case):
    def checking(*a, **k):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)

    monkeypatch.setattr(st, "check_cases", checking)
    before = snapshot(ws)
    rc = main(["study", "s.toml", "--out", "new_out", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 143 and "SIGTERM: interrupted before any case ran" in err, err
    assert snapshot(ws) == before


@pytest.mark.parametrize("case", ["signals-second-signal-ignored"])
def test_a_second_signal_during_the_shutdown_is_ignored(ws, capsys, monkeypatch, case):
    (ws / "done" / "cases" / sorted(os.listdir(ws / "done" / "cases"))[0]).unlink()

    def running(study, out, todo, outcome, **k):
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)
        except KeyboardInterrupt:
            os.kill(os.getpid(), signal.SIGHUP)  # while cleaning up: ignored
            time.sleep(0.05)
            outcome.interrupted, outcome.signum = True, int(signal.SIGTERM)

    monkeypatch.setattr(st, "_run_cases", running)
    assert main(["study", "s.toml", "--out", "done", "--no-progress"]) == 143
    assert "SIGTERM: interrupted" in capsys.readouterr().err


# =============================================================================================== the page
def _summaries(root):
    study = st.load_study(root / "s.toml")
    return study, {c.id: st.read_case_attrs(st.case_path(root / "done", c))["summary"] for c in study.cases}


@pytest.mark.parametrize("case", ["page-mean-outside-its-hdi"])
def test_page_mean_outside_its_hdi_is_drawn(ws, case):
    """A stuck chain's summary (mean outside its own 94 % HDI) crashed the page with "'yerr' must not contain
    negative values" (in study_figures, where the HDI bars are drawn)."""
    import matplotlib.pyplot as plt

    from tmd_bayes.report.study import study_figures

    study, summaries = _summaries(ws)
    s = summaries[study.cases[0].id]
    s["hdi_low"] = [m + 0.5 * abs(m) + 1e-3 for m in s["mean"]]  # the whole HDI above the mean
    s["hdi_high"] = [lo * 2 for lo in s["hdi_low"]]
    summaries[study.cases[1].id]["hdi_high"] = [m * 0.5 for m in summaries[study.cases[1].id]["mean"]]
    figs = study_figures(st.study_dataset(study, summaries))
    names = [name for name, _, _ in figs]
    for _, _, fig in figs:
        plt.close(fig)
    assert "study_parameters.png" in names and "study_design.png" in names


@pytest.mark.parametrize("case", ["page-no-stale-index"])
def test_page_that_cannot_be_drawn_leaves_no_stale_index(ws, monkeypatch, case):
    """The page is never older than study.nc: a failing page leaves study.nc new and no index.html."""
    import tmd_bayes.report.study as rs

    def broken(ds):
        raise RuntimeError("cannot draw")

    monkeypatch.setattr(rs, "study_figures", broken)
    old_nc = (ws / "done" / "study.nc").stat().st_mtime_ns
    with pytest.raises(RuntimeError, match="cannot draw"):
        main(["study", "s.toml", "--out", "done", "--no-progress"])
    assert not (ws / "done" / "index.html").exists()
    assert (ws / "done" / "study.nc").stat().st_mtime_ns != old_nc


# =============================================================================================== real Dask (slow)
VENV_BIN = Path(sys.executable).parent
SLOW_STUDY = study_text('"building.floors" = [2, 3]', '"sampler.iterations" = 400000')


def _kill_group(p: subprocess.Popen, sig=signal.SIGKILL):
    try:
        os.killpg(p.pid, sig)
    except ProcessLookupError:
        pass


class Dask:
    """A `dask scheduler` and `dask worker` subprocesses on 127.0.0.1, each in its own process group."""

    def __init__(self, d: Path):
        self.d, self.procs = d, []
        f = d / "scheduler.json"
        self.scheduler = self._start([str(VENV_BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", "0",
                                      "--no-dashboard", "--scheduler-file", str(f)])
        t0 = time.monotonic()
        while not f.exists():
            assert time.monotonic() - t0 < 30, "dask scheduler did not start"
            time.sleep(0.05)
        self.address = json.loads(f.read_text())["address"]

    def _start(self, args):
        p = subprocess.Popen(args, cwd=self.d, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             start_new_session=True)
        self.procs.append(p)
        return p

    def worker(self, *extra):
        return self._start([str(VENV_BIN / "dask"), "worker", self.address, "--nthreads", "1", "--no-dashboard",
                            "--host", "127.0.0.1", *extra])

    def kill_workers(self):
        """Kill every worker started here (the scheduler stays) and wait until the scheduler has none."""
        from distributed import Client

        for p in self.procs[1:]:
            _kill_group(p)
            p.wait(timeout=10)
        del self.procs[1:]
        with Client(self.address, timeout=30) as c:
            t0 = time.monotonic()
            while c.scheduler_info(n_workers=-1)["workers"]:
                assert time.monotonic() - t0 < 30, "workers did not leave"
                time.sleep(0.1)

    def wait_workers(self, n):
        from distributed import Client

        with Client(self.address, timeout=30) as c:
            c.wait_for_workers(n, timeout=60)

    def close(self):
        for p in reversed(self.procs):
            _kill_group(p)
        for p in self.procs:
            p.wait(timeout=10)


@pytest.fixture(scope="module")
def shared_dask(tmp_path_factory):
    """One scheduler for the tests that leave it alive (each test's workers are killed after it)."""
    d = Dask(tmp_path_factory.mktemp("dask"))
    yield d
    d.close()


@pytest.fixture
def dask_world(ws_real, shared_dask):
    ws = ws_real
    (ws / "slow.toml").write_text(SLOW_STUDY)
    yield ws, shared_dask
    shared_dask.kill_workers()


@pytest.fixture
def own_dask(ws_real):
    """A scheduler of this test's own (it kills it)."""
    ws = ws_real
    (ws / "slow.toml").write_text(SLOW_STUDY)
    d = Dask(ws)
    yield ws, d
    d.close()


def _cluster_fault(ws, address, capfd, message, *, during=None):
    """Run the slow study on ``address`` in this process; ``during()`` runs in a thread once it started.
    Exit 2, one line naming the fault, no traceback, no Client.__del__ noise; the folder resumable."""
    t = None
    if during is not None:
        t = threading.Thread(target=during, daemon=True)
        t.start()
    rc = main(["study", "slow.toml", "--out", "o", "--scheduler", address, "--timeout", "4", "--no-progress"])
    if t is not None:
        t.join(timeout=60)
    import gc

    gc.collect()
    err = capfd.readouterr().err
    assert rc == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("tmd-bayes study: error: "), err
    assert any(m in lines[0] for m in message), err
    assert "Traceback" not in err and "__del__" not in err and "--resume" in err
    study = st.load_study(ws / "slow.toml")
    st.check_out_dir(study, ws / "o", resume=True)  # resumable: a study folder, every case file there intact
    from tmd_bayes.fileio import release_outputs

    release_outputs()


@pytest.mark.slow  # a real dask scheduler (+ workers): `pytest -m slow`
@pytest.mark.parametrize("case", ["cluster-real-no-workers"])
def test_cluster_real_scheduler_without_workers(dask_world, capfd, case):
    ws, d = dask_world
    _cluster_fault(ws, d.address, capfd, ["no workers: the scheduler"])


@pytest.mark.slow
@pytest.mark.parametrize("sig", ["SIGTERM", "SIGHUP"], ids=["signals-real-sigterm", "signals-real-sighup"])
def test_signals_real_process_waiting_on_a_cluster(dask_world, sig):
    """A real `tmd-bayes study` process waiting on a cluster with no workers: SIGTERM / SIGHUP is Ctrl-C (exit
    128 + signal, the resume hint, .DIR.lock released, no leaked-semaphore warnings)."""
    ws, d = dask_world
    p = subprocess.Popen([sys.executable, "-m", "tmd_bayes", "study", "slow.toml", "--out", "o", "--scheduler",
                          d.address, "--timeout", "60", "--no-progress"], cwd=ws, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        t0 = time.monotonic()
        while not (ws / "o" / "cases").is_dir():
            assert time.monotonic() - t0 < 60 and p.poll() is None, p.communicate()
            time.sleep(0.05)
        time.sleep(1)
        p.send_signal(getattr(signal, sig))
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 128 + int(getattr(signal, sig)), err
    assert f"{sig}: interrupted: 0 of 2 cases finished" in err and "--resume" in err
    assert "leaked" not in err and "Traceback" not in err, err
    assert not (ws / ".o.lock").exists()


@pytest.mark.slow
@pytest.mark.parametrize("case", ["cluster-real-all-workers-killed"])
def test_cluster_real_all_workers_killed(dask_world, capfd, case):
    ws, d = dask_world
    w = d.worker()
    d.wait_workers(1)
    _cluster_fault(ws, d.address, capfd, ["workers lost"],
                   during=lambda: (time.sleep(3), _kill_group(w)))


@pytest.mark.slow
@pytest.mark.parametrize("case", ["cluster-real-worker-restarting"])
def test_cluster_real_worker_restarting_in_a_loop(dask_world, capfd, case):
    ws, d = dask_world
    d.worker("--memory-limit", "60MB")
    _cluster_fault(ws, d.address, capfd, ["workers keep restarting", "workers lost", "no workers"])


@pytest.mark.slow
@pytest.mark.parametrize("case", ["cluster-real-scheduler-killed"])
def test_cluster_real_scheduler_killed(own_dask, capfd, case):
    """In a real subprocess: a killed scheduler is one line (not every case "failed: task cancelled" with
    distributed's tracebacks), exit 2, and nothing from Client.__del__ at exit."""
    ws, d = own_dask
    d.worker()
    d.wait_workers(1)
    p = subprocess.Popen([sys.executable, "-m", "tmd_bayes", "study", "slow.toml", "--out", "o", "--scheduler",
                          d.address, "--timeout", "4", "--no-progress"], cwd=ws, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        t0 = time.monotonic()
        while not (ws / "o" / "cases").is_dir():
            assert time.monotonic() - t0 < 60 and p.poll() is None, p.communicate()
            time.sleep(0.05)
        time.sleep(2)
        _kill_group(d.scheduler)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "error: scheduler lost" in lines[0] and "--resume" in lines[0], err
    st.check_out_dir(st.load_study(ws / "slow.toml"), ws / "o", resume=True)


@pytest.mark.slow
@pytest.mark.parametrize("case", ["sample-real-no-workers", "sample-real-worker-killed"])
def test_sample_on_a_real_scheduler_gives_up_in_bounded_time(dask_world, capfd, case):
    """`sample --scheduler` waits on the cluster as a study does: no worker for --timeout seconds, or its only
    worker killed mid-round, is one line and exit 2 (it used to wait for ever); the chains' rounds finished
    before the fault stay in --out as a checkpoint that `--resume` continues."""
    ws, d = dask_world
    if case == "sample-real-worker-killed":
        w = d.worker()
        d.wait_workers(1)

        def kill_after_a_round():
            t = time.monotonic()
            while not Path("run.nc").exists() and time.monotonic() - t < 60:
                time.sleep(0.05)
            _kill_group(w)

        threading.Thread(target=kill_after_a_round, daemon=True).start()
    t0 = time.monotonic()
    rc = main(["sample", "small.toml", "--iterations", "3000000", "--scheduler", d.address, "--timeout", "4",
               "--checkpoint-seconds", "1", "--out", "run.nc", "--no-progress"])
    import gc

    gc.collect()
    err = capfd.readouterr().err
    assert rc == 2, err
    assert time.monotonic() - t0 < 120
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("tmd-bayes sample: error: "), err
    assert ("no workers: the scheduler" if case == "sample-real-no-workers" else "workers lost") in lines[0], err
    assert "Traceback" not in err
    if case == "sample-real-worker-killed":  # a round had finished: resumable
        from tmd_bayes.inference.runfile import load_run

        assert load_run("run.nc").posterior.attrs.get("complete") in (0, False)
    from tmd_bayes.fileio import release_outputs

    release_outputs()
