"""Studies on Dask: real LocalClusters, a real `dask scheduler` + 2 `dask worker` subprocesses on 127.0.0.1.

Every case is the 3-story model on the first 3 s of El Centro. The study.nc of different runs of the same
study must agree bit for bit in every variable, coordinate and attribute except ``run_time_s`` (a wall
clock). Every Dask process a test starts is killed in the fixture's finalizer (its own process group).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from small_model import START_AND_STEPS, small_model_text, write_small_model

from tmd_bayes.cli import main
from tmd_bayes.config import ConfigError, apply_overrides, dump_toml, load_model_text
from tmd_bayes.workflows.cluster import executing
from tmd_bayes.workflows.study import case_seed, load_study

VENV_BIN = Path(sys.executable).parent
TMD = [sys.executable, "-m", "tmd_bayes"]

SAMPLER = "iterations = 2000\nburn = 0.2\nchains = 2\nseed = 1\nadapt = true\n" + START_AND_STEPS


def study_text(iterations: int) -> str:
    return f'''
[study]
model = "small.toml"
seed = 11
[study.set]
"sampler.iterations" = {iterations}
[study.axes]
"building.floors" = [2, 3]
"priors.k_d" = [{{ family = "truncnormal", mu = 3.7, sd = 1.5 }}, {{ family = "uniform", lower = 0.1, upper = 12 }}]
'''


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    d = tmp_path_factory.mktemp("study")
    write_small_model(d, small_model_text(SAMPLER))
    (d / "fast.toml").write_text(study_text(2000))     # ~0.2 s a case
    (d / "slow.toml").write_text(study_text(20000))    # ~1 s a case: room to kill or interrupt mid-case
    return d


def load(path):
    with xr.open_dataset(path, engine="h5netcdf") as ds:
        return ds.load()


def assert_same_study(a: Path, b: Path):
    """Bit-identical study.nc but for the wall-clock run times; identical posterior draws per case."""
    x, y = load(a / "study.nc"), load(b / "study.nc")
    finished = ("ok", "not converged")  # every case ran (whether its chains pass the gate is another matter)
    assert np.isin(x["status"].values, finished).all() and np.isin(y["status"].values, finished).all()
    assert x.drop_vars("run_time_s").identical(y.drop_vars("run_time_s"))
    for v in x.data_vars:
        if v != "run_time_s" and x[v].dtype.kind == "f":
            assert np.array_equal(x[v].values.view(np.int64), y[v].values.view(np.int64)), v
    for f in sorted((a / "cases").glob("*.nc")):
        with xr.open_dataset(f, group="posterior", engine="h5netcdf") as p, \
                xr.open_dataset(b / "cases" / f.name, group="posterior", engine="h5netcdf") as q:
            for n in ("m_d", "k_d", "c_d"):
                assert np.array_equal(p[n].values, q[n].values)


# --------------------------------------------------------------------------- model overrides, ids, seeds


def test_overrides_set_dotted_keys_and_name_the_bad_one(paper_model):
    m = load_model_text(paper_model.text, paper_model.path,
                        overrides={"building.floors": 4, "tmd.floor": 4, "priors.k_d": {"family": "uniform",
                                                                                        "lower": 0.1, "upper": 12}})
    assert m.building.n_floors == 4 and m.tmd_floor == 4 and m.priors["k_d"]["family"] == "uniform"
    assert load_model_text(m.text, m.path).building.n_floors == 4  # the stored text is the overridden model
    with pytest.raises(ConfigError, match=r"\[building\] flors: unknown key"):
        load_model_text(paper_model.text, paper_model.path, overrides={"building.flors": 4})
    with pytest.raises(ConfigError, match="building.floors is a value"):
        apply_overrides({"building": {"floors": 3}}, {"building.floors.x": 1})
    import tomllib

    doc = tomllib.loads(paper_model.text)
    assert tomllib.loads(dump_toml(doc)) == doc


def test_case_ids_and_seeds(folder):
    s = load_study(folder / "fast.toml")
    ids = [c.id for c in s.cases]
    assert ids == ["floors=2__k_d=truncnormal-mu-3.7-sd-1.5", "floors=2__k_d=uniform-lower-0.1-upper-12",
                   "floors=3__k_d=truncnormal-mu-3.7-sd-1.5", "floors=3__k_d=uniform-lower-0.1-upper-12"]
    assert [c.seed for c in s.cases] == [case_seed(11, i) for i in ids]
    assert len({c.seed for c in s.cases}) == 4 and case_seed(12, ids[0]) != case_seed(11, ids[0])
    (folder / "zip.toml").write_text(study_text(2000).replace('seed = 11', 'seed = 11\nzip = true'))
    z = load_study(folder / "zip.toml")
    assert [c.id for c in z.cases] == ["floors=2", "floors=3"] and z.dims == ("floors",)
    assert z.cases[1].overrides["priors.k_d"]["family"] == "uniform"


@pytest.mark.parametrize("axes, expect", [
    ('"building.flors" = [2, 3]', r'\[study.axes\] "building.flors" = 2 \(case flors=2\): model small.toml: '
                                  r'\[building\] flors: unknown key'),
    ('"building.floors" = [2, 0]', r'\[study.axes\] "building.floors" = 0 \(case floors=0\): .*floors = 0'),
    ('"priors.k_d" = [{ family = "uniform", lower = 0.1 }]',
     r'\[study.axes\] "priors.k_d" = uniform\(lower=0.1\) \(case k_d=uniform-lower-0.1\): .*upper: missing'),
    ('"sampler.iterations" = "many"', r'expected a non-empty list'),
])
def test_bad_study_is_one_line_exit_2_nothing_written(folder, capsys, axes, expect):
    import re

    bad = folder / "bad.toml"
    bad.write_text(f'[study]\nmodel = "small.toml"\n[study.axes]\n{axes}\n')
    out = folder / "bad_out"
    assert main(["study", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and re.search(expect, err), err
    assert not out.exists()


# --------------------------------------------------------------------------- LocalCluster


@pytest.mark.slow  # real Dask clusters (~75 s together): `pytest -m slow`, run by .ci/run
def test_local_cluster_2_workers_equals_1_worker(folder, capsys):
    for n in (2, 1):
        assert main(["study", str(folder / "fast.toml"), "--out", str(folder / f"local{n}"), "--workers", str(n),
                     "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "ran 4, skipped 0" in out
    import psutil

    left = [p.cmdline() for p in psutil.Process().children(recursive=True)]
    left = [c for c in left if "resource_tracker" not in " ".join(c)]  # multiprocessing's, lives with pytest
    assert not left, f"LocalCluster processes left behind: {left}"
    assert_same_study(folder / "local2", folder / "local1")
    ds = load(folder / "local1" / "study.nc")
    assert ds["mean"].dims == ("floors", "k_d", "param") and list(ds["floors"].values) == [2, 3]
    assert list(ds["k_d"].values) == ["truncnormal(mu=3.7, sd=1.5)", "uniform(lower=0.1, upper=12)"]
    assert (ds["r_hat"].values > 0.99).all() and (ds["run_time_s"].values > 0).all()
    # design, reduction, drift/acceleration/stroke, parameters, envelopes over the height, marginals
    assert (folder / "local1" / "index.html").read_text().count("<img") == 6
    # a plain re-run into the same DIR runs nothing and rewrites the same study.nc
    before = {p.name: p.stat().st_mtime_ns for p in (folder / "local1" / "cases").iterdir()}
    assert main(["study", str(folder / "fast.toml"), "--out", str(folder / "local1"), "--no-progress"]) == 0
    assert "ran 0, skipped 4" in capsys.readouterr().out
    assert before == {p.name: p.stat().st_mtime_ns for p in (folder / "local1" / "cases").iterdir()}


# --------------------------------------------------------------------------- a real dask scheduler + workers


def _kill_group(p: subprocess.Popen, sig=signal.SIGTERM):
    try:
        os.killpg(p.pid, sig)
    except ProcessLookupError:
        pass


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """`dask scheduler` and two `dask worker` subprocesses (nanny + 1 thread each), each in its own group."""
    d = tmp_path_factory.mktemp("dask")
    sched_file = d / "scheduler.json"
    env = dict(os.environ)
    procs = []

    def start(args):
        p = subprocess.Popen(args, cwd=d, env=env, stdout=subprocess.DEVNULL, stderr=(d / f"log{len(procs)}").open("w"),
                             start_new_session=True)
        procs.append(p)
        return p

    try:
        start([str(VENV_BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
               "--scheduler-file", str(sched_file)])
        t0 = time.monotonic()
        while not sched_file.exists():
            assert time.monotonic() - t0 < 30, "dask scheduler did not start"
            time.sleep(0.1)
        address = json.loads(sched_file.read_text())["address"]
        for _ in range(2):
            start([str(VENV_BIN / "dask"), "worker", address, "--nthreads", "1", "--nworkers", "1",
                   "--no-dashboard", "--host", "127.0.0.1"])
        from distributed import Client

        with Client(address, timeout=30) as c:
            c.wait_for_workers(2, timeout=30)
        yield address
    finally:
        for p in reversed(procs):
            _kill_group(p)
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                _kill_group(p, signal.SIGKILL)
                p.wait(timeout=5)


@pytest.fixture(scope="module")
def ext(folder, cluster):
    """The slow study run by the CLI (in this process) on the external cluster, undisturbed: the reference."""
    rc = main(["study", str(folder / "slow.toml"), "--out", str(folder / "ext"), "--scheduler", cluster,
               "--no-progress"])
    return folder / "ext", rc


@pytest.mark.slow  # real Dask clusters (~75 s together): `pytest -m slow`, run by .ci/run
def test_external_cluster_finishes(ext, capsys):
    path, rc = ext
    assert rc == 0
    assert len(list((path / "cases").glob("*.nc"))) == 4 and (path / "study.nc").is_file()
    assert np.isin(load(path / "study.nc")["status"].values, ("ok", "not converged")).all()


@pytest.mark.slow  # real Dask clusters (~75 s together): `pytest -m slow`, run by .ci/run
def test_worker_killed_mid_study_still_finishes_the_same(folder, cluster, ext, capsys):
    import threading

    from distributed import Client

    result = {}
    t = threading.Thread(target=lambda: result.setdefault("rc", main(
        ["study", str(folder / "slow.toml"), "--out", str(folder / "ext_kill"), "--scheduler", cluster,
         "--no-progress"])))
    with Client(cluster, timeout=30) as c:
        pids = c.run(os.getpid)  # worker address -> worker process id (a child of its nanny)
        t.start()
        victim, t0 = None, time.monotonic()
        while victim is None:
            assert time.monotonic() - t0 < 60 and t.is_alive(), "no case started"
            busy = [(w, k) for w, ks in c.run_on_scheduler(executing).items() for k in ks
                    if k.startswith("tmd-case-")]
            if busy:
                victim, key = busy[0]
            time.sleep(0.02)
        os.kill(pids[victim], signal.SIGKILL)
        t.join(timeout=120)
        assert not t.is_alive() and result["rc"] == 0
        assert "ran 4, skipped 0" in capsys.readouterr().out
        c.wait_for_workers(2, timeout=30)  # the nanny replaced the killed worker
        assert pids[victim] not in c.run(os.getpid).values()
        # the killed worker's case was sent to a worker again (the scheduler's story of its task)
        story = c.run_on_scheduler(lambda dask_scheduler: [str(t) for t in dask_scheduler.story(key)])
        assert sum("'processing'" in t.split(",")[2] for t in story if t.count(",") > 3) >= 2, story
    assert_same_study(folder / "ext_kill", ext[0])


@pytest.mark.slow  # real Dask clusters (~75 s together): `pytest -m slow`, run by .ci/run
def test_interrupted_study_resumes_only_unfinished_cases(folder, cluster, ext, capsys):
    out = folder / "ext_int"
    p = subprocess.Popen(TMD + ["study", str(folder / "slow.toml"), "--out", str(out), "--scheduler", cluster,
                                "--no-progress"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        t0 = time.monotonic()
        while not list(out.glob("cases/*.nc")):
            assert time.monotonic() - t0 < 60 and p.poll() is None, "no case finished"
            time.sleep(0.05)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 130, err
    assert "--resume" in err and not (out / "study.nc").exists()
    done = {f.name: (f.stat().st_ino, f.stat().st_mtime_ns) for f in (out / "cases").glob("*.nc")}
    assert 1 <= len(done) < 4, done
    assert main(["study", str(folder / "slow.toml"), "--out", str(out), "--scheduler", cluster, "--resume",
                 "--no-progress"]) == 0
    assert f"ran {4 - len(done)}, skipped {len(done)}" in capsys.readouterr().out
    assert all(((out / "cases" / n).stat().st_ino, (out / "cases" / n).stat().st_mtime_ns) == v
               for n, v in done.items())
    assert_same_study(out, ext[0])


def test_resume_needs_a_study_folder(folder, capsys):
    assert main(["study", str(folder / "fast.toml"), "--out", str(folder / "nothing"), "--resume"]) == 2
    assert "holds no study" in capsys.readouterr().err
    assert not (folder / "nothing").exists()


@pytest.mark.slow  # real Dask clusters (~75 s together): `pytest -m slow`, run by .ci/run
def test_sample_chains_as_dask_tasks_equal_a_local_run(folder, cluster, capsys):
    """`sample --scheduler`: the chains run as Dask tasks, in rounds of --checkpoint-seconds (the chain state
    goes to the client and back between rounds); the draws equal a local run's bit for bit."""
    model = str(folder / "small.toml")
    common = ["sample", model, "--iterations", "20000", "--no-progress"]
    assert main(common + ["--out", str(folder / "local.nc")]) == 0
    assert main(common + ["--out", str(folder / "dask.nc"), "--scheduler", cluster,
                          "--checkpoint-seconds", "0.2"]) == 0
    capsys.readouterr()
    for g in ("posterior", "sample_stats"):
        with xr.open_dataset(folder / "local.nc", group=g, engine="h5netcdf") as a, \
                xr.open_dataset(folder / "dask.nc", group=g, engine="h5netcdf") as b:
            for v in a.data_vars:
                assert np.array_equal(a[v].values, b[v].values), (g, v)
    assert main(["sample", model, "--scheduler", cluster, "--processes", "2"]) == 2
    assert "--processes applies to local runs" in capsys.readouterr().err


def test_study_dataset_holds_drift_acceleration_and_stroke_of_each_design(folder):
    """Issue 15 in studies: each case's designs carry peak drift, floor acceleration and stroke, and the
    envelopes over the height, equal to the plain simulation of that design (no Dask: run_case is pure)."""
    from tmd_bayes.physics.simulate import simulate
    from tmd_bayes.workflows.study import run_case, study_dataset

    study = load_study(folder / "fast.toml")
    summaries = {}
    nfl = {c.id: load_model_text(study.model_text, study.model_path, overrides=c.overrides).building.n_floors
           for c in study.cases}
    picked = [next(c for c in study.cases if nfl[c.id] == n) for n in (2, 3)]
    for case in picked:  # 2 and 3 floors: the envelopes are NaN-padded above the 2-story case
        res = run_case(case.id, study.model_text, study.model_path, case.overrides, study.sampler)
        summaries[case.id] = res.summary
        model = load_model_text(study.model_text, study.model_path, overrides=case.overrides)
        th = tuple(res.summary["mean"])
        r = simulate(model.building, model.tmd(th), model.record(), method=model.method, substeps=model.substeps)
        eng = res.summary["designs"]["mean"]["engineering"]
        assert eng["peak_drift_m"] == pytest.approx(np.max(np.abs(r.quantity("drift"))), rel=1e-12)
        assert eng["peak_accel_m_s2"] == pytest.approx(np.max(np.abs(r.quantity("acceleration"))), rel=1e-12)
        x = r.disp
        assert eng["peak_stroke_m"] == pytest.approx(np.max(np.abs(x[:, -1] - x[:, model.building.n_floors - 1])),
                                                     rel=1e-12)
        assert len(eng["drift_envelope_m"]) == model.building.n_floors
    ds = study_dataset(study, summaries)
    assert ds["drift_envelope_m"].sizes["story"] == 3
    for c in picked:
        env = ds["drift_envelope_m"].values[c.index + (0,)]
        assert np.isfinite(env[:nfl[c.id]]).all() and np.isnan(env[nfl[c.id]:]).all()
        assert ds["peak_drift_m"].values[c.index + (0,)] == pytest.approx(
            summaries[c.id]["designs"]["mean"]["engineering"]["peak_drift_m"], rel=1e-15)


def _suite_threads_here():
    import os

    from tmd_bayes.physics.fast import THREADS_ENV, compute_threads

    return os.environ.get(THREADS_ENV), compute_threads(2)


@pytest.mark.slow  # a real LocalCluster: `pytest -m slow`, run by .ci/run
def test_local_cluster_workers_share_the_cores():
    from tmd_bayes.physics.fast import available_cores
    from tmd_bayes.workflows.cluster import dask_client

    with dask_client(None, workers=2) as (client, _):
        got = client.run(_suite_threads_here)
    share = max(1, available_cores() // 2)
    assert len(got) == 2
    assert all(v == (str(share), min(2, share)) for v in got.values())


def test_a_case_whose_result_is_lost_after_it_finished_is_waited_for_not_failed(monkeypatch, tmp_path):
    """distributed marks a finished task's key "lost" (pending again, rerun) when the worker holding its result
    dies before the client fetched it. The study loop saw such a future done, then read its status: it must wait
    for the rerun, not count the case as failed ("task finished"; a flake of the worker-kill test). Scripted
    futures, no cluster."""
    import contextlib
    import types

    import tmd_bayes.workflows.cluster as cl
    import tmd_bayes.workflows.study as st

    class LostThenFinished:
        def __init__(self, key):
            self.key = key
            self.reads = 0

        def done(self):  # done, then (lost, rerunning) not done once, then done again
            self.reads += 1
            return self.reads != 2

        @property
        def status(self):
            return "lost" if self.reads == 1 else "finished"

        def result(self):
            return "result"

        def exception(self):
            return None

        def release(self):
            pass

    class Client:
        status = "running"

        def submit(self, fn, *args, key, **kw):
            return LostThenFinished(key)

        def run_on_scheduler(self, fn):
            return {}, {}

    @contextlib.contextmanager
    def fake_client(*a, **k):
        yield Client(), None

    monkeypatch.setattr(cl, "dask_client", fake_client)
    monkeypatch.setattr(cl.ClusterWatch, "poll", lambda self, *a: None)
    written = []
    monkeypatch.setattr(st, "_write_case", lambda out, c, res: written.append((c.id, res)))
    case = types.SimpleNamespace(id="a=1", key="0123456789abcdef0123", overrides={})
    study = types.SimpleNamespace(cases=[case], model_text="", model_path=tmp_path / "m.toml", sampler="mh")
    outcome = st.StudyOutcome(n_cases=1)
    st._run_cases(study, tmp_path, [case], outcome, scheduler="tcp://127.0.0.1:1", workers=None, progress=False,
                  log=lambda *a: None, timeout=5.0)
    assert outcome.failed == {} and outcome.ran == ["a=1"] and written == [("a=1", "result")]
