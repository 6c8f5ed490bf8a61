"""Interrupted runs lose nothing: SIGINT/SIGTERM checkpoints, ``--resume``, bit-identical final chains."""

import json
import os
import signal
import subprocess
import sys
import threading
import time

import arviz as az
import numpy as np
import pytest
import xarray as xr

from tmd_bayes.inference.checkpoint import (read_checkpoint, run_chains_resumable, settings_from_dict, settings_to_dict,
                                  state_from_dict, state_to_dict, write_checkpoint)
from tmd_bayes.cli import main
from tmd_bayes.errors import UsageError
from tmd_bayes.inference.mh import MHSettings, run_chains
from tmd_bayes.inference.priors import make_prior, JointPrior
from small_model import START_AND_STEPS, small_model_text, write_small_model

SEED = 20231205

def _model(tmp_path, iterations, adapt=False, burn=0.02):
    sampler = f"iterations = {iterations}\nburn = {burn}\nchains = 2\nseed = 7\nadapt = {str(adapt).lower()}\n"
    return write_small_model(tmp_path, small_model_text(sampler + START_AND_STEPS))


def _assert_same_chains(a, b):
    for g in ("posterior", "sample_stats"):
        assert set(a[g].data_vars) == set(b[g].data_vars)
        for v in a[g].data_vars:
            x, y = a[g][v].values, b[g][v].values
            assert x.dtype == y.dtype and x.shape == y.shape, (g, v)
            np.testing.assert_array_equal(x, y, err_msg=f"{g}.{v}")
    for k in ("n_unstable", "n_nonfinite", "n_out_of_support", "acceptance_rate", "acceptance_rate_kept", "seed",
              "iterations", "chains", "model_toml", "record_sha256"):
        np.testing.assert_array_equal(a.posterior.attrs[k], b.posterior.attrs[k], err_msg=k)


def _wait_for(path, proc, timeout=90.0):
    t0 = time.monotonic()
    while not path.exists():
        if proc is not None and proc.poll() is not None:
            pytest.fail(f"sampler exited (status {proc.returncode}) before writing its first checkpoint: "
                        f"{proc.stderr.read()}")
        if time.monotonic() - t0 > timeout:
            pytest.fail("no checkpoint written in time")
        time.sleep(0.01)


def sigterm_at_first_checkpoint(run, argv) -> int:
    """Run ``main(argv)`` in this process and send this process SIGTERM once the checkpoint ``run`` exists;
    returns main's exit code (143 when the run stopped there)."""
    def killer():
        _wait_for(run, None)
        os.kill(os.getpid(), signal.SIGTERM)

    t = threading.Thread(target=killer, daemon=True)
    t.start()
    rc = main(argv)
    t.join(5)
    return rc


def test_sigint_subprocess_checkpoints_then_resume_is_bit_identical(tmp_path, capsys):
    """A real ``tmd-bayes sample`` with 2 worker processes, SIGINT after its first checkpoint, resumed with 1."""
    model = _model(tmp_path, iterations=16_000)
    run = tmp_path / "run.nc"
    proc = subprocess.Popen([sys.executable, "-m", "tmd_bayes", "sample", str(model), "--out", str(run), "--processes",
                             "2", "--no-progress", "--checkpoint-every", "500", "--checkpoint-seconds", "0"],
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(run, proc)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    assert "tmd-bayes sample: SIGINT: stopped at iteration" in err and f"--resume {run}" in err, err
    assert "sampling wall time" not in out  # no summary of a partial run

    # the uninterrupted run, same seed (in-process)
    full = tmp_path / "full.nc"
    assert main(["sample", str(model), "--out", str(full), "--processes", "2", "--no-progress"]) == 0
    ref = az.from_netcdf(str(full))
    assert set(ref.groups()) == {"posterior", "sample_stats"} and int(ref.posterior.attrs["complete"]) == 1

    # the checkpoint: an ordinary run file of the draws every chain has, plus the full state
    ck = az.from_netcdf(str(run))
    assert set(ck.groups()) == {"posterior", "sample_stats", "checkpoint"}
    a = ck.posterior.attrs
    assert int(a["complete"]) == 0 and a["resume_with"] == f"tmd-bayes sample --resume {run}"
    done = np.atleast_1d(a["iterations_done"])
    assert np.all(done >= 500) and np.all(done < 16_000)
    n_burn = int(0.02 * 16_000)
    kept = ck.checkpoint["n_kept"].values
    np.testing.assert_array_equal(kept, done - n_burn)  # thin 1: every post-burn-in iteration is a draw
    n_common = int(kept.min())
    assert ck.posterior["k_d"].shape == (2, n_common) and n_common > 0
    for v in ("m_d", "k_d", "c_d"):
        np.testing.assert_array_equal(ck.posterior[v].values, ref.posterior[v].values[:, :n_common])
    for s in ("accepted", "lp_data", "log_prior", "lp", "status"):
        np.testing.assert_array_equal(ck.sample_stats[s].values, ref.sample_stats[s].values[:, :n_common])
    for c in range(2):
        n = int(kept[c])
        draws = np.stack([ref.posterior[v].values[c, :n] for v in ("m_d", "k_d", "c_d")], axis=1)
        np.testing.assert_array_equal(ck.checkpoint["draws"].values[c, :n], draws)
    states = json.loads(ck.checkpoint.attrs["states"])
    assert [s["iteration"] for s in states] == list(done)

    # resume with another process count: the final chains equal the uninterrupted ones bit for bit
    capsys.readouterr()
    assert main(["sample", "--resume", str(run), "--processes", "1", "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert f"resuming {run} at iteration {done[0]}, {done[1]} of 16000" in text and f"wrote {run}" in text
    res = az.from_netcdf(str(run))
    assert set(res.groups()) == {"posterior", "sample_stats"}
    assert int(res.posterior.attrs["complete"]) == 1 and int(res.posterior.attrs["resumed"]) == 1
    _assert_same_chains(res, ref)
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_sigterm_in_process_checkpoints_and_resume_with_adaptation_is_bit_identical(tmp_path, capsys):
    """SIGTERM to this process during a serial run (adapting proposal): exit 143, checkpoint, resume to --out."""
    model = _model(tmp_path, iterations=10_000, adapt=True, burn=0.3)  # stopped while the proposal adapts
    run = tmp_path / "run.nc"

    rc = sigterm_at_first_checkpoint(run, ["sample", str(model), "--out", str(run), "--processes", "1",
                                           "--no-progress", "--checkpoint-every", "256", "--checkpoint-seconds", "0"])
    err = capsys.readouterr().err
    assert rc == 143, err
    assert "tmd-bayes sample: SIGTERM: stopped at iteration" in err
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL  # handlers restored
    ck = read_checkpoint(run)
    assert ck.settings.adapt and ck.chains == 2 and ck.seed == 7
    done = ck.iterations_done
    assert max(done) < 3000  # stopped in the burn-in, while the proposal adapts
    assert [r.state.adapt_n for r in ck.partials] == done
    final = tmp_path / "final.nc"
    assert main(["sample", "--resume", str(run), "--out", str(final), "--processes", "2", "--no-progress"]) == 0
    assert read_checkpoint(run).iterations_done == done  # --out elsewhere leaves the checkpoint as it was
    full = tmp_path / "full.nc"
    assert main(["sample", str(model), "--out", str(full), "--processes", "2", "--no-progress"]) == 0
    _assert_same_chains(az.from_netcdf(str(final)), az.from_netcdf(str(full)))


class Banana:
    """A cheap 2-D target with status codes: loglike(theta) -> (float, status)."""

    def __call__(self, theta):
        x, y = theta
        return -0.5 * (x * x + 4.0 * (y - 0.3 * x * x) ** 2), 0


def _prior2():
    return JointPrior({"a": make_prior("uniform", lower=-6, upper=6), "b": make_prior("uniform", lower=-6, upper=6)})


@pytest.mark.parametrize("processes", [1, 2])
def test_stop_event_checkpoint_file_round_trip_and_resume_equal_uninterrupted(tmp_path, processes):
    """Stopped after the first round (chain 1 not yet started in the serial case), written, read back, resumed in
    several more rounds: identical to :func:`tmd_bayes.inference.mh.run_chains` in one go."""
    import multiprocessing as mp

    s = MHSettings(iterations=5000, burn=0.2, thin=3, step=(0.8, 0.8), adapt=True)
    ref = run_chains(Banana(), _prior2(), (0.0, 0.0), s, SEED, 2, processes=1, progress=False)
    ev = mp.get_context("fork").Event()
    seen = []

    def on_checkpoint(parts):
        seen.append([None if r is None else r.state.iteration for r in parts])
        ev.set()

    if processes == 1:  # serial: the event is set while chain 0 runs, so chain 1 never starts
        ev_local = ev

        def loglike(theta, _n=[0]):
            _n[0] += 1
            if _n[0] == 700:
                ev_local.set()
            return Banana()(theta)
    else:
        loglike = Banana()
    parts, finished = run_chains_resumable(loglike, _prior2(), (0.0, 0.0), s, SEED, 2, processes=processes,
                                           checkpoint=on_checkpoint, checkpoint_every=1300, stop_event=ev)
    assert not finished and seen
    if processes == 1:
        assert parts[1] is None and 0 < parts[0].state.iteration < 1300
    else:
        assert [r.state.iteration for r in parts] == [1300, 1300]
    path = tmp_path / "part.nc"
    write_checkpoint(path, parts, {"model_toml": "", "seed": SEED}, settings=s, seed=SEED, initial=(0.0, 0.0),
                     names=("a", "b"))
    ck = read_checkpoint(path)
    assert ck.iterations_done == [0 if r is None else r.state.iteration for r in parts]
    assert settings_to_dict(ck.settings) == settings_to_dict(s)
    rounds = []
    rest, finished = run_chains_resumable(Banana(), _prior2(), ck.initial, ck.settings, ck.seed, ck.chains,
                                          start=ck.partials, processes=processes, checkpoint_every=777,
                                          checkpoint=lambda p: rounds.append(1))
    assert finished and len(rounds) >= 5
    for r, q in zip(rest, ref):
        np.testing.assert_array_equal(r.draws, q.draws)
        np.testing.assert_array_equal(r.accepted, q.accepted)
        np.testing.assert_array_equal(r.log_likelihood, q.log_likelihood)
        np.testing.assert_array_equal(r.log_prior, q.log_prior)
        np.testing.assert_array_equal(r.status, q.status)
        assert r.state.status_counts == q.state.status_counts and r.state.n_accepted == q.state.n_accepted
        np.testing.assert_array_equal(r.state.proposal_chol, q.state.proposal_chol)


def test_chain_state_json_is_exact():
    s = MHSettings(iterations=600, burn=0.5, step=(0.3, 0.2), adapt=True, adapt_start=50, adapt_every=50)
    (r,) = run_chains(Banana(), _prior2(), (0.1, -0.2), s, SEED, 1, processes=1, progress=False)
    st = r.state
    back = state_from_dict(json.loads(json.dumps(state_to_dict(st))))
    assert back.rng_state == st.rng_state and back.bit_generator == "PCG64"
    for f in ("theta", "proposal_chol", "adapt_mean", "adapt_m2"):
        np.testing.assert_array_equal(getattr(back, f), getattr(st, f))
    assert (back.log_likelihood, back.log_prior, back.iteration, back.status_counts) == \
        (st.log_likelihood, st.log_prior, st.iteration, st.status_counts)
    assert back.rng().random() == st.rng().random()
    cov = MHSettings(iterations=10, cov=np.array([[1.0, 0.3], [0.3, 2.0]]))
    np.testing.assert_array_equal(settings_from_dict(json.loads(json.dumps(settings_to_dict(cov)))).cov, cov.cov)


def test_damaged_checkpoint_is_a_one_line_error(tmp_path):
    s = MHSettings(iterations=400, burn=0.0, step=(0.5, 0.5))
    parts, _ = run_chains_resumable(Banana(), _prior2(), (0.0, 0.0), s, SEED, 2, processes=1, checkpoint_every=100,
                                    checkpoint=lambda p: None)
    path = tmp_path / "x.nc"
    write_checkpoint(path, [p if i == 0 else None for i, p in enumerate(parts)], {}, settings=s, seed=SEED,
                     initial=(0.0, 0.0), names=("a", "b"))
    ck = read_checkpoint(path)
    assert ck.partials[1] is None and ck.iterations_done == [400, 0]
    bad = tmp_path / "bad.nc"
    with xr.open_dataset(str(path), group="checkpoint", engine="h5netcdf") as ds:
        d = ds.load()
    az.from_netcdf(str(path)).to_netcdf(str(bad), engine="h5netcdf")
    d.attrs["states"] = "[{\"iteration\": 3}]"
    d.to_netcdf(str(bad), group="checkpoint", mode="a", engine="h5netcdf")
    with pytest.raises(UsageError, match=r"bad.nc: damaged checkpoint \(ValueError: 1 chain states for 2 chains\)"):
        read_checkpoint(bad)


def test_pymc_run_cut_short_is_saved_as_incomplete_not_as_a_finished_run(tmp_path, capsys, monkeypatch):
    """PyMC swallows Ctrl-C and returns the draws it has; the CLI must not present that as a finished run."""
    import types

    def fake_sample_pymc(model, *, sampler, chains, draws, tune, seed, cores, progress):
        rng = np.random.default_rng(seed)
        post = {n: rng.random((chains, 40)) + 0.01 for n in ("m_d", "k_d", "c_d")}
        idata = az.from_dict(posterior=post, sample_stats={"lp": rng.random((chains, 40))})
        for g in ("posterior", "sample_stats"):
            idata[g].attrs.update(draws=draws, sampler=sampler, seed=seed)
        return idata

    monkeypatch.setitem(sys.modules, "tmd_bayes.inference.pymc_run", types.SimpleNamespace(sample_pymc=fake_sample_pymc))
    model = _model(tmp_path, iterations=100)
    out = tmp_path / "nuts.nc"
    rc = main(["sample", str(model), "--sampler", "nuts", "--draws", "100", "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 130
    assert f"interrupted: PyMC returned 40 of 100 draws per chain; saved as an incomplete run (complete = 0) to {out}" \
        in err
    saved = az.from_netcdf(str(out))
    assert int(saved.posterior.attrs["complete"]) == 0 and saved.posterior["k_d"].shape == (2, 40)


def test_resume_when_the_model_file_is_gone_rebuilds_it_from_the_run_and_says_so(tmp_path, capsys):
    """--resume without the model file at its path: the model comes from the text stored in the run (model_toml),
    a relative record path still resolves beside the old path, the user is told, and the result is the same."""
    from tmd_bayes.inference.mh import chain_initial, chain_seeds, run_attrs, run_chain
    from tmd_bayes.workflows.sampling import SampleRequest, plan_run

    model = _model(tmp_path, iterations=1_200)
    full = tmp_path / "full.nc"
    assert main(["sample", str(model), "--out", str(full), "--no-progress", "--processes", "1"]) == 0
    plan = plan_run(SampleRequest(model=str(model)))
    assert plan.init == "dispersed" and np.asarray(plan.initial).shape == (2, 3)  # the default with 2 chains
    parts = [run_chain(plan.likelihood.evaluate, plan.prior, chain_initial(plan.initial, k), plan.settings,
                       np.random.Generator(np.random.PCG64(ss)), stop_after=400,
                       meta={"chain": k, "seed_entropy": str(ss.entropy), "spawn_key": list(ss.spawn_key)})
             for k, ss in enumerate(chain_seeds(plan.seed, plan.chains))]
    run = tmp_path / "run.nc"
    attrs = run_attrs(plan.model, plan.likelihood, plan.prior, plan.settings, plan.seed, plan.chains, plan.initial,
                      parts, init=plan.init)
    write_checkpoint(run, parts, attrs, settings=plan.settings, seed=plan.seed, initial=plan.initial,
                     model_path_abs=str(model.resolve()))
    model.unlink()  # the model file is gone; its record (short.csv beside it) is still there
    capsys.readouterr()
    assert main(["sample", "--resume", str(run), "--no-progress", "--init", "paper"]) == 2  # a resume keeps its starts
    assert "--init paper differs from the run's dispersed" in capsys.readouterr().err
    assert main(["sample", "--resume", str(run), "--no-progress", "--processes", "1"]) == 0
    out = capsys.readouterr().out
    assert f"note: the run's model file {model.resolve()} is gone; the model was rebuilt from the text stored in " \
           f"{run} (model_toml)" in out
    _assert_same_chains(az.from_netcdf(str(run)), az.from_netcdf(str(full)))
