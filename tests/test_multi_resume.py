"""Several and placed dampers: checkpoints, --resume (bit-identical), refusals, --until-converged."""

import os
import signal
import subprocess
import sys
import threading

import arviz as az
import h5netcdf
import numpy as np
import pytest

from tmd_bayes.cli import main
from tmd_bayes.config import load_model_text
from tmd_bayes.inference.checkpoint import read_checkpoint
from tmd_bayes.inference.gate import Gate
from tmd_bayes.inference.mh import chain_seeds
from tmd_bayes.inference.multi_run import multi_run_spec, sample_mh_multi, sample_placement
from tmd_bayes.inference.placement import run_placement_chain
from tmd_bayes.workflows.sampling import converge_rounds

from test_multi import TWO
from test_multi_inference import PRIORS
from test_resume import _wait_for, sigterm_at_first_checkpoint

SAMPLER = PRIORS.split("[sampler]")[0] + """
[sampler]
iterations = {iterations}
burn = 0.02
chains = 2
seed = 5
step = {{ m_d = 0.002, k_d = 0.05, c_d = 0.01 }}
initial = {{ m_d = 0.015, k_d = 1.8, c_d = 0.1 }}
"""

THREE = TWO.replace("[dampers.b]", """[dampers.c]
floor = 5
[dampers.c.cases.d]
mass_fraction = 0.01
stiffness_MN_per_m = 1.0
damping_MNs_per_m = 0.05
[dampers.b]""").replace("mass_fraction = 0.015\nstiffness_MN_per_m = 1.9", "mass_fraction = 0.005\nstiffness_MN_per_m = 1.9")


def _text(kind, iterations):
    """A model of two dampers sharing 3 % ("budget"), two free ones ("free"), two with damper a placed on one of
    floors 6, 8, 10 ("placed"), or three sharing 3 % ("three")."""
    if kind == "three":
        return THREE.format(settings="mass_budget = 0.03", fa=10) + SAMPLER.format(iterations=iterations)
    fa = "10\nfloors = [6, 8, 10]" if kind == "placed" else 10
    settings = "" if kind == "free" else "mass_budget = 0.03"
    return TWO.format(settings=settings, fa=fa) + SAMPLER.format(iterations=iterations)


def _write(tmp_path, kind, iterations, name=None):
    p = tmp_path / (name or f"{kind}.toml")
    p.write_text(_text(kind, iterations))
    return p


def _same(a, b):
    for g in ("posterior", "sample_stats"):
        assert set(a[g].data_vars) == set(b[g].data_vars), g
        for v in a[g].data_vars:
            x, y = a[g][v].values, b[g][v].values
            assert x.dtype == y.dtype and x.shape == y.shape, (g, v)
            np.testing.assert_array_equal(x, y, err_msg=f"{g}.{v}")
    for k in ("acceptance_rate", "n_out_of_support", "n_unstable", "seed", "iterations", "chains", "model_toml",
              "record_sha256", "dampers"):
        np.testing.assert_array_equal(a.posterior.attrs[k], b.posterior.attrs[k], err_msg=k)


# ----------------------------------------------------------------------------- the placement chain, cut anywhere


def test_placement_chain_cut_anywhere_continues_to_the_uncut_chain_and_to_run_placement_chain(tmp_path):
    """The resumable placement loop (PlacementRunner), stopped at iterations 137 and 700 and continued from its
    state, draws exactly what one uncut call draws; and both what run_placement_chain (the loop sample_placement
    ran before checkpoints existed) draws from the same seed."""
    p = _write(tmp_path, "placed", 1500)
    spec = multi_run_spec(load_model_text(p.read_text(), p, dampers_ok=True))
    s = spec.settings
    ss = chain_seeds(5, 2)[1]

    def rng():
        return np.random.Generator(np.random.PCG64(ss))

    whole = spec.runner(spec.loglike, spec.prior, spec.initial, s, rng())
    part = spec.runner(spec.loglike, spec.prior, spec.initial, s, rng(), stop_after=137)
    assert part.state.iteration == 137 and not part.finished
    part = spec.runner(spec.loglike, spec.prior, None, s, None, start=part, stop_after=700)
    rest = spec.runner(spec.loglike, spec.prior, None, s, None, start=part)
    assert rest.finished and whole.finished
    for f in ("draws", "floors", "accepted", "log_likelihood", "log_prior", "status"):
        np.testing.assert_array_equal(getattr(rest, f), getattr(whole, f), err_msg=f)
    assert rest.state.moves == whole.state.moves and rest.state.status_counts == whole.state.status_counts
    assert rest.state.rng_state == whole.state.rng_state and sum(whole.state.status_counts) == 1500
    ds = spec.model.dampers
    old = run_placement_chain(spec.likelihood, spec.prior, spec.initial, ds.floors, [d.candidates for d in ds.dampers],
                              s.step, s.iterations, s.burn, s.thin, rng(), floor_move=spec.floor_move)
    np.testing.assert_array_equal(old.draws, whole.draws)
    np.testing.assert_array_equal(old.floors, whole.floors)
    np.testing.assert_array_equal(old.accepted, whole.accepted)
    assert set(np.unique(whole.floors[:, 0])) == {6, 8, 10}  # the floor moves: every candidate visited
    m = whole.state.moves
    assert old.rate_theta == m[1] / m[0] and old.rate_floor == m[3] / m[2]


# ----------------------------------------------------------------------------- interrupted and resumed, in-process


@pytest.mark.parametrize("kind,extra", [("placed", []), ("free", []), ("budget", ["--adapt"])])
def test_sigterm_in_process_checkpoints_and_resume_is_bit_identical(tmp_path, capsys, kind, extra):
    """SIGTERM to this process while a serial K-damper (free masses; a budget with an adapted proposal) or placement
    run checkpoints every 256 iterations: exit 143 and a checkpoint (names, floors); resumed to another --out it
    equals the uninterrupted run of the same seed bit for bit."""
    model = _write(tmp_path, kind, 2000)
    run = tmp_path / "run.nc"

    rc = sigterm_at_first_checkpoint(run, ["sample", str(model), "--out", str(run), "--processes", "1",
                                           "--no-progress", "--checkpoint-every", "256", "--checkpoint-seconds", "0",
                                           *extra])
    err = capsys.readouterr().err
    assert rc == 143, err
    assert "tmd-bayes sample: SIGTERM: stopped at iteration" in err and f"--resume {run}" in err
    ck = read_checkpoint(run)
    done = ck.iterations_done
    assert 0 < max(done) < 2000
    spec = multi_run_spec(load_model_text(model.read_text(), model, dampers_ok=True))
    assert ck.names == spec.names
    if kind == "placed":
        assert ck.floor_names == ("floor_a", "floor_b") and ck.placement
        assert all(r is None or (len(r.state.floors) == 2 and r.floors.shape == (r.n_kept, 2)) for r in ck.partials)
        assert all(r is None or r.state.floors[1] == 8 for r in ck.partials)  # damper b is fixed on floor 8
    elif kind == "free":
        assert ck.names == ("m_d_a", "k_d_a", "c_d_a", "m_d_b", "k_d_b", "c_d_b") and not ck.placement
    else:  # adapted at the end of the burn-in (iteration 40): the stored proposal is no longer the diagonal one
        assert ck.settings.adapt and all(not r.state.proposal_diagonal for r in ck.partials if r is not None)
    final = tmp_path / "final.nc"
    assert main(["sample", "--resume", str(run), "--out", str(final), "--processes", "2", "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert f"resuming {run} at iteration " + ", ".join(map(str, done)) in text and f"wrote {final}" in text
    full = tmp_path / "full.nc"
    assert main(["sample", str(model), "--out", str(full), "--no-progress", *extra]) == 0
    a, b = az.from_netcdf(str(final)), az.from_netcdf(str(full))
    _same(a, b)
    assert int(a.posterior.attrs["resumed"]) == 1 and int(a.posterior.attrs["complete"]) == 1
    # the library's run (no checkpoints, no signals) is the same run
    lib = sample_placement(spec.model) if kind == "placed" else \
        sample_mh_multi(spec.model, progress=False, adapt=bool(extra))
    for v in b.posterior.data_vars:
        np.testing.assert_array_equal(lib.posterior[v].values, b.posterior[v].values, err_msg=v)


# ----------------------------------------------------------------------------- refusals


def _checkpoint(tmp_path, kind, name="run.nc"):
    """An interrupted run of ``kind`` (SIGTERM in-process after its first checkpoint)."""
    model = _write(tmp_path, kind, 2000)
    run = tmp_path / name
    t = threading.Thread(target=lambda: (_wait_for(run, None), os.kill(os.getpid(), signal.SIGTERM)), daemon=True)
    t.start()
    assert main(["sample", str(model), "--out", str(run), "--processes", "1", "--no-progress",
                 "--checkpoint-every", "256", "--checkpoint-seconds", "0"]) == 143
    t.join(5)
    return model, run


def _set_model_text(run, text):
    """Edit the model text stored in a run file (what a resume compares the model file with)."""
    with h5netcdf.File(str(run), "a") as f:
        for g in ("posterior", "sample_stats"):
            f.groups[g].attrs["model_toml"] = text


def _refused(capsys, argv, *parts):
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for p in parts:
        assert p in err, err
    return err


def test_a_checkpoint_of_another_model_or_another_number_of_dampers_is_refused(tmp_path, capsys):
    model, run = _checkpoint(tmp_path, "budget")
    before = run.read_bytes()
    three = _write(tmp_path, "three", 2000)
    # another model file than the run's: its text differs from the stored one
    _refused(capsys, ["sample", "--resume", str(run), str(three), "--no-progress"],
             f"model file {three} differs from the one the run started with")
    # the stored text says three dampers (edited), the checkpoint holds two dampers' parameters
    _set_model_text(run, three.read_text())
    _refused(capsys, ["sample", "--resume", str(run), str(three), "--no-progress"],
             f"--resume {run}: the checkpoint is of 5 parameters (v_1, k_d_a, c_d_a, k_d_b, c_d_b), the model has 8",
             "a run of another model or another number of dampers")
    # the same two dampers without the mass budget: six parameters, not five
    free = _write(tmp_path, "free", 2000)
    _set_model_text(run, free.read_text())
    _refused(capsys, ["sample", "--resume", str(run), str(free), "--no-progress"],
             "the checkpoint is of 5 parameters", "the model has 6 (m_d_a, k_d_a, c_d_a, m_d_b, k_d_b, c_d_b)")
    # a model with one damper on a fixed floor
    one = tmp_path / "one.toml"
    one.write_text(model.read_text().replace("[dampers.b]\nfloor = 8", "[xb]\nfloor = 8").split("[xb]")[0]
                   .replace("mass_budget = 0.03", ""))
    _set_model_text(run, one.read_text())
    _refused(capsys, ["sample", "--resume", str(run), str(one), "--no-progress"],
             "the run's model has one damper on a fixed floor", "a run of another model")
    # a changed setting beside --resume
    _set_model_text(run, model.read_text())
    _refused(capsys, ["sample", "--resume", str(run), "--iterations", "999", "--no-progress"],
             "--iterations 999 differs from the run's 2000")
    assert main(["sample", "--resume", str(run), "--no-progress", "--processes", "1"]) == 0  # the right model
    assert before != run.read_bytes()


def test_a_single_damper_checkpoint_is_refused_for_a_model_of_several_dampers(tmp_path, capsys):
    from small_model import START_AND_STEPS, small_model_text, write_small_model

    small = write_small_model(tmp_path, small_model_text("iterations = 3000\nburn = 0.02\nchains = 2\nseed = 7\n"
                                                         + START_AND_STEPS))
    run = tmp_path / "one.nc"
    t = threading.Thread(target=lambda: (_wait_for(run, None), os.kill(os.getpid(), signal.SIGTERM)), daemon=True)
    t.start()
    assert main(["sample", str(small), "--out", str(run), "--processes", "1", "--no-progress",
                 "--checkpoint-every", "256", "--checkpoint-seconds", "0"]) == 143
    t.join(5)
    assert read_checkpoint(run).names == ("m_d", "k_d", "c_d")
    two = _write(tmp_path, "budget", 3000)
    _refused(capsys, ["sample", "--resume", str(run), str(two), "--no-progress"],
             f"model file {two} differs from the one the run started with")
    _set_model_text(run, two.read_text())
    _refused(capsys, ["sample", "--resume", str(run), str(two), "--no-progress"],
             f"--resume {run}: the checkpoint is of one damper (m_d, k_d, c_d), the model {two} has several or placed "
             f"dampers: a run of another model")


def test_a_placement_checkpoint_is_refused_for_other_floors_or_without_them(tmp_path, capsys):
    model, run = _checkpoint(tmp_path, "placed")
    wider = model.read_text().replace("floors = [6, 8, 10]", "floors = [6, 8, 9, 10]")
    (tmp_path / "wider.toml").write_text(wider)
    _set_model_text(run, wider)
    _refused(capsys, ["sample", "--resume", str(run), str(tmp_path / "wider.toml"), "--no-progress"],
             "the checkpoint's dampers take the floors a: [6, 8, 10]; b: 8, the model's a: [6, 8, 9, 10]; b: 8")
    fixed = model.read_text().replace("floors = [6, 8, 10]\n", "")
    (tmp_path / "fixed.toml").write_text(fixed)
    _set_model_text(run, fixed)
    _refused(capsys, ["sample", "--resume", str(run), str(tmp_path / "fixed.toml"), "--no-progress"],
             "the checkpoint samples the floors floor_a, floor_b, the model of no damper")


@pytest.mark.parametrize("kind", ["budget", "placed"])
def test_a_run_too_big_for_memory_is_refused_before_any_work(tmp_path, capsys, kind):
    p = _write(tmp_path, kind, 300)
    _refused(capsys, ["sample", str(p), "--iterations", "100000000000", "--no-progress", "--out",
                      str(tmp_path / "r.nc")], "--iterations 100000000000 (2 chains x ", "of memory; this machine has")
    assert not (tmp_path / "r.nc").exists()


def test_placement_still_refuses_adapt(tmp_path, capsys):
    p = _write(tmp_path, "placed", 300)
    _refused(capsys, ["sample", str(p), "--adapt", "--no-progress"], "--adapt: not available when floors are sampled")


# ----------------------------------------------------------------------------- --until-converged


def _gate(n_iter, ess, sampler="mh", adapt=False):
    ok = ess >= 400
    return Gate(("k_d",), {"k_d": 1.0 if ok else 1.05}, {"k_d": float(ess)}, () if ok else ("k_d",), (),
                sampler, n_iter, adapt)


def test_converge_rounds_runs_at_the_advised_length_and_says_why_it_stops():
    said, asked = [], []
    gates = iter([_gate(4000, 150, adapt=True), _gate(9000, 500, adapt=True)])

    def rerun(over):
        asked.append(over)
        return next(gates)

    g = converge_rounds(_gate(1000, 40), None, rerun, said.append)
    assert g.converged and [a.get("adapt") for a in asked] == [True, None]
    first = _gate(1000, 40).iterations_advised
    assert asked[0]["iterations"] == first and asked[1]["iterations"] == _gate(4000, 150, adapt=True).iterations_advised
    assert said[-1] == "--until-converged: the gate passes after 2 more round(s), at 9,000 iterations per chain"
    # the budget: one last round at it, then stop and say so
    said.clear()
    asked.clear()
    g = converge_rounds(_gate(1000, 40, "mh-placement"), 1500, lambda over: (asked.append(over),
                                                                           _gate(1500, 60, "mh-placement"))[1],
                        said.append)
    assert asked == [{"iterations": 1500}] and not g.converged  # placement: no --adapt
    assert "more than the budget of 1,500: a last round at the budget" in said[0]
    assert said[-1].endswith("the budget of 1,500 is used up; stopping here (raise --budget to go on)")
    # a stopped round ends the rounds
    assert converge_rounds(_gate(1000, 40), None, lambda over: None, said.append) is None


@pytest.mark.parametrize("kind", ["budget", "placed"])
def test_until_converged_extends_the_run_up_to_the_budget_and_says_so(tmp_path, capsys, kind):
    p = _write(tmp_path, kind, 300)
    out = tmp_path / "run.nc"
    assert main(["sample", str(p), "--until-converged", "--budget", "700", "--out", str(out), "--no-progress",
                 "--processes", "1"]) == 0
    text = capsys.readouterr().out
    assert "--until-converged: not converged (" in text
    assert "running again with iterations = 700" + (", adapt = True" if kind == "budget" else "") in text
    assert "--until-converged: the gate asks for" in text and "the budget of 700 is used up" in text
    assert text.index("budget of 700 is used up") < text.index("NOT CONVERGED")  # the verdict of the last round
    a = az.from_netcdf(str(out)).posterior.attrs
    assert int(a["iterations"]) == 700 and int(a["complete"]) == 1
    assert int(a["adapt"]) == (1 if kind == "budget" else 0)


# ----------------------------------------------------------------------------- real processes, killed


def _kill_and_resume(tmp_path, capsys, kind, sig, processes):
    model = _write(tmp_path, kind, 20_000)
    run = tmp_path / "run.nc"
    proc = subprocess.Popen([sys.executable, "-m", "tmd_bayes", "sample", str(model), "--out", str(run), "--processes",
                             str(processes), "--no-progress", "--checkpoint-every", "500", "--checkpoint-seconds", "0"],
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(run, proc)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + sig, err
    assert "Traceback" not in err and f"tmd-bayes sample: {signal.Signals(sig).name}: stopped at iteration" in err
    assert "sampling wall time" not in out
    ck = az.from_netcdf(str(run))
    assert set(ck.groups()) == {"posterior", "sample_stats", "checkpoint"}
    assert int(ck.posterior.attrs["complete"]) == 0
    done = read_checkpoint(run).iterations_done
    assert 0 < max(done) < 20_000
    full = tmp_path / "full.nc"
    assert main(["sample", str(model), "--out", str(full), "--no-progress", "--processes", "2"]) == 0
    ref = az.from_netcdf(str(full))
    n = ck.posterior.sizes["draw"]
    for v in ck.posterior.data_vars:  # the checkpoint's common draws are the uninterrupted run's first ones
        np.testing.assert_array_equal(ck.posterior[v].values, ref.posterior[v].values[:, :n], err_msg=v)
    capsys.readouterr()
    assert main(["sample", "--resume", str(run), "--processes", str(3 - processes), "--no-progress"]) == 0
    assert f"resuming {run} at iteration" in capsys.readouterr().out
    res = az.from_netcdf(str(run))
    assert set(res.groups()) == {"posterior", "sample_stats"}
    _same(res, ref)
    return ck, res


@pytest.mark.slow
def test_sigint_subprocess_with_two_dampers_sharing_a_budget_resumes_bit_identical(tmp_path, capsys):
    """A real ``tmd-bayes sample`` of two dampers sharing 3 % in 2 worker processes, SIGINT after its first
    checkpoint, resumed in 1 process: the uninterrupted run bit for bit (the derived masses included)."""
    ck, res = _kill_and_resume(tmp_path, capsys, "budget", signal.SIGINT, 2)
    assert {"m_d_a", "m_d_b", "v_1"} <= set(ck.posterior.data_vars)
    np.testing.assert_allclose(res.posterior["m_d_a"].values + res.posterior["m_d_b"].values, 0.03, rtol=1e-12)


@pytest.mark.slow
def test_sigterm_subprocess_of_a_placement_run_resumes_bit_identical(tmp_path, capsys):
    """The placement sampler in one process, SIGTERM after its first checkpoint, resumed in 2 processes."""
    ck, res = _kill_and_resume(tmp_path, capsys, "placed", signal.SIGTERM, 1)
    assert "floor_a" in ck.posterior and "floor_b" not in ck.posterior  # only the placed damper's floor
    assert set(np.unique(res.posterior["floor_a"].values)) <= {6, 8, 10}
    assert ck.checkpoint["floors"].dims == ("chain", "kept", "damper")


@pytest.mark.slow  # ~17 s: three rounds up to 110,000 iterations per chain
def test_until_converged_runs_a_placement_model_until_the_gate_passes(tmp_path, capsys):
    """One damper placed on floor 8 or 10: the rounds lengthen the run until the gate passes, say so, and the run
    file is the last round's, whose own gate (computed again from the file) passes."""
    from test_placement import PLACED

    from tmd_bayes.inference.multi import run_gate

    p = tmp_path / "pl.toml"
    p.write_text(PLACED.format(floors="[8, 10]", floor="floor = 10"))
    out = tmp_path / "run.nc"
    assert main(["sample", str(p), "--until-converged", "--budget", "200000", "--out", str(out), "--no-progress",
                 "--processes", "2"]) == 0
    text = capsys.readouterr().out
    assert text.count("--until-converged: not converged") == 2
    said = [ln for ln in text.splitlines() if ln.startswith("--until-converged: the gate passes after 2 more round(s)")]
    assert len(said) == 1
    n = int(said[0].split(" at ")[1].split(" ")[0].replace(",", ""))
    idata = az.from_netcdf(str(out))
    assert int(idata.posterior.attrs["iterations"]) == n
    g = run_gate(idata, load_model_text(p.read_text(), p, dampers_ok=True))
    assert g.converged and "floor_top" in g.params
    assert "convergence gate: passed" in text
