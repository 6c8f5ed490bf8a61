"""Hostile-case catalogue, round three (issue 26): answers that are silently wrong, unbounded work, and the
Python API held to the CLI's rules.

Each case is one parametrized id ``<category>-<what>``:

integrators
    every integrator's accuracy check against the exact discretisation: the sample-to-sample map reproduces
    the per-step loop, the measured error is the actual error of a full simulation, the substeps it names
    meet the tolerance (and one fewer does not), and ``simulate`` prints the warning.
bounds
    values no building has (a floor of 1e-300 t, a story of 1e300 MN/m) refused with the floor named; work
    that cannot finish (``--substeps 1000000000``, 3,000 floors) refused before it starts, saying so.
checkpoints
    a hand-edited checkpoint is "damaged checkpoint", one line, exit 2, and the file is left as it was.
suites, robust
    a FIFO or device matched by a suite glob is refused by name; ``robust --single`` of another building is
    refused, the single model's objective is the one sampled; a glob suite runs through step 4.
api-types, api-outputs
    API calls in ONE subprocess (a script that reports every call as JSON): a wrong type is a TypeError naming
    the argument, a bad value a ValueError naming it; ``save_run`` keeps the output rules.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pytest

from tmd_bayes.cli import main
from tmd_bayes.config import ConfigError, load_model
from tmd_bayes.errors import WorkError
from tmd_bayes.physics.accuracy import ACCURACY_TOL, integrator_error, substeps_for_accuracy
from tmd_bayes.physics.records import GroundMotion, RecordError
from tmd_bayes.physics.simulate import simulate
from tmd_bayes.physics.structural_integrators import STRUCTURAL_METHODS, run_loop, sample_map
from tmd_bayes.physics.structure import Building, StructureError

from small_model import START_AND_STEPS, small_model_text, write_small_model

MODEL = small_model_text("iterations = 300\nburn = 0.1\nchains = 2\nseed = 5\n" + START_AND_STEPS)


def _one_line_error(rc, err, command, *needles):
    assert rc == 2, err
    assert "Traceback" not in err
    assert err.startswith(f"tmd-bayes {command}: error: "), err
    assert err.count("\n") == 1, err
    for n in needles:
        assert n in err, err


# =====================================================================================================================
# integrators: the accuracy check of every integrator
# =====================================================================================================================

def _small_system():
    rng = np.random.default_rng(3)
    M = np.diag(rng.uniform(1.0, 2.0, 3))
    K = 40.0 * np.array([[2.0, -1.0, 0.0], [-1.0, 2.0, -1.0], [0.0, -1.0, 1.0]])
    C = 0.01 * K + np.diag([0.05, 0.0, 0.02])  # not proportional
    return M, C, K, rng.normal(size=60)


MAP_CASES = [(m, s) for m in STRUCTURAL_METHODS for s in (1, 3, 8)]


@pytest.mark.parametrize("method, substeps", MAP_CASES, ids=[f"integrators-map-is-the-loop-{m}-x{s}"
                                                              for m, s in MAP_CASES])
def test_sample_map_reproduces_the_loop(method, substeps):
    """The composed sample-to-sample map (O(log S) products) gives the per-step loop's displacements."""
    M, C, K, u = _small_system()
    X, _, _ = run_loop(method, M, C, K, u, 0.05, substeps)
    Phi, G0, G1, z0 = sample_map(method, M, C, K, M @ np.ones(3), 0.05, substeps)
    z, xs = z0 * u[0], [z0[:3] * u[0]]
    for k in range(u.size - 1):
        z = Phi @ z + G0 * u[k] + G1 * u[k + 1]
        xs.append(z[:3])
    np.testing.assert_allclose(np.array(xs), X, rtol=0, atol=1e-12 * np.max(np.abs(X)))


def _direct_error(method, building, record, substeps):
    """The integrator's actual top-floor error: the full loop against the exact discretisation."""
    r = simulate(building, None, record, method=method, substeps=substeps)
    ex = simulate(building, None, record, method="exact")
    return float(np.max(np.abs(r.top_disp - ex.top_disp)) / np.max(np.abs(ex.top_disp)))


@pytest.fixture(scope="module")
def coarse_elcentro(elcentro):
    """El Centro at 0.2 s (every 10th sample): coarse enough for every integrator to need substeps."""
    return GroundMotion(elcentro.acc[::10][:120], elcentro.dt * 10, "coarse")


#: the paper's floors, three of them (the substep searches run the full loop: kept small)
THREE = Building.uniform(3, 360e3, 650e6, 6.2e6)
NONPROP = Building(np.full(4, 3.0e5), np.full(4, 5.0e8), np.array([1.0, 2.0, 4.0, 8.0]) * 1e6)

ERROR_CASES = [(m, b) for m in ("rk4",) + STRUCTURAL_METHODS for b in ("3-story", "nonproportional")]



@pytest.mark.parametrize("method, which", ERROR_CASES, ids=[f"integrators-error-is-measured-{m}-{b}"
                                                            for m, b in ERROR_CASES])
def test_integrator_error_is_the_actual_error(method, which, coarse_elcentro):
    """Modal (proportional damping) or whole-building: the reported error is the full simulation's."""
    b = THREE if which == "3-story" else NONPROP
    s = {"newmark": 2, "generalized-alpha": 2, "central-difference": 12}.get(method, 8)  # stable at 0.2 s
    assert integrator_error(method, b, coarse_elcentro, s) == pytest.approx(
        _direct_error(method, b, coarse_elcentro, s), rel=1e-7)


@pytest.mark.parametrize("method", STRUCTURAL_METHODS, ids=[f"integrators-substeps-named-meet-it-{m}"
                                                            for m in STRUCTURAL_METHODS])
def test_the_substeps_named_meet_the_tolerance(method, coarse_elcentro):
    """The substeps the warning names bring the full simulation under the tolerance; one fewer does not."""
    s, err = substeps_for_accuracy(THREE, coarse_elcentro, method=method)
    assert s is not None and s > 1 and err <= ACCURACY_TOL
    assert _direct_error(method, THREE, coarse_elcentro, s) <= ACCURACY_TOL
    assert integrator_error(method, THREE, coarse_elcentro, s - 1) > ACCURACY_TOL


@pytest.mark.parametrize("_case", [pytest.param(None, id="integrators-unstable-step-is-infinite-error")])
def test_unstable_step_reports_an_infinite_error(_case, paper_building, coarse_elcentro):
    """Central difference beyond h < 2/ω_max: no number, inf (the command then names the substeps)."""
    assert integrator_error("central-difference", paper_building, coarse_elcentro, 1) == float("inf")


@pytest.fixture(scope="module")
def coarse_files(tmp_path_factory, coarse_elcentro):
    d = tmp_path_factory.mktemp("coarse")
    np.savetxt(d / "c.txt", coarse_elcentro.acc / 9.80665)
    write_small_model(d, MODEL, name="m.toml")
    return d


SIM_METHODS = ("newmark", "newmark-linear", "central-difference", "generalized-alpha")


@pytest.mark.parametrize("method", SIM_METHODS, ids=[f"integrators-simulate-warns-{m}" for m in SIM_METHODS])
def test_simulate_prints_the_accuracy_and_the_substeps_that_meet_it(method, coarse_files, capsys):
    """``simulate --dt 0.2 --method M`` (the issue's coarse-step case): one accuracy line and a warning that
    names the substeps; those substeps then print no warning."""
    argv = ["simulate", str(coarse_files / "m.toml"), "--record", str(coarse_files / "c.txt"), "--units", "g",
            "--dt", "0.2", "--method", method, "--tmd", "none"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    label = method
    assert f"{label} accuracy: top-floor error" in out
    warn = [ln for ln in out.splitlines() if ln.startswith(f"warning: {label} at 1 substep(s)")]
    assert len(warn) == 1, out
    s = int(warn[0].split("substeps = ")[1].split()[0])
    assert main(argv + ["--substeps", str(s)]) == 0
    out = capsys.readouterr().out
    assert f"{label} accuracy" in out and "warning:" not in out


@pytest.mark.parametrize("_case", [pytest.param(None, id="integrators-exact-has-no-accuracy-line")])
def test_exact_prints_no_accuracy_line(_case, coarse_files, capsys):
    assert main(["simulate", str(coarse_files / "m.toml"), "--record", str(coarse_files / "c.txt"), "--units", "g",
                 "--dt", "0.2", "--method", "exact", "--tmd", "none"]) == 0
    assert "accuracy" not in capsys.readouterr().out


# =====================================================================================================================
# bounds: values no building has, work that cannot finish
# =====================================================================================================================

def _floors_model(tmp_path, n, key, values):
    """A model of ``n`` floors whose ``key`` is the list ``values``."""
    base = {"floor_mass_t": [360.0] * n, "story_stiffness_MN_per_m": [650.0] * n, "story_damping_MNs_per_m": [6.2] * n}
    base[key] = values
    text = MODEL.replace("floors = 3", f"floors = {n}")
    for k, v in base.items():
        line = next(ln for ln in text.splitlines() if ln.startswith(k))
        text = text.replace(line, f"{k} = [{', '.join(repr(float(x)) for x in v)}]")
    return write_small_model(tmp_path, text, name="big.toml")


BOUND_CASES = [
    ("bounds-mass-1e-300-of-1000-floors", 1000, "floor_mass_t", 499, 1e-300, "floor 500 mass"),
    ("bounds-stiffness-1e300-of-1000-floors", 1000, "story_stiffness_MN_per_m", 10, 1e300, "story 11 stiffness"),
    ("bounds-damping-1e300", 10, "story_damping_MNs_per_m", 3, 1e300, "story 4 damping"),
    ("bounds-mass-spread-1e7", 10, "floor_mass_t", 9, 360.0 * 1e7, "floor 10 mass"),
    ("bounds-stiffness-spread-1e-7", 10, "story_stiffness_MN_per_m", 0, 650.0 * 1e-7, "story 1 stiffness"),
]


@pytest.mark.parametrize("case, n, key, i, value, named", BOUND_CASES, ids=[c[0] for c in BOUND_CASES])
def test_unphysical_floor_values_are_refused_with_the_floor_named(tmp_path, case, n, key, i, value, named):
    vals = [{"floor_mass_t": 360.0, "story_stiffness_MN_per_m": 650.0, "story_damping_MNs_per_m": 6.2}[key]] * n
    vals[i] = value
    with pytest.raises(ConfigError) as e:
        load_model(_floors_model(tmp_path, n, key, vals))
    assert str(e.value).startswith(f"{tmp_path / 'big.toml'}: [building] ") and named in str(e.value)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("_case", [pytest.param(None, id="bounds-uniform-1e300-stiffness-api")])
def test_uniform_huge_stiffness_is_refused_through_the_api(_case):
    with pytest.raises(StructureError, match=r"stiffnesses\[0\] = 1e\+306 N/m \(story 1 stiffness\): outside"):
        Building.uniform(5, 360e3, 1e306, 6.2e6)


@pytest.mark.parametrize("_case", [pytest.param(None, id="bounds-toy-si-buildings-pass")])
def test_ordinary_and_small_si_buildings_still_pass(_case):
    Building(np.array([1.0, 3.0]), np.array([1.0, 2.0]), np.array([0.0, 0.5]))  # the unit tests' toy sizes
    Building.uniform(10, 360e3, 650e6, 6.2e6)


WORK_CASES = [
    ("bounds-simulate-substeps-1e9", ["simulate", "m.toml", "--tmd", "none", "--substeps", "1000000000", "--method",
                                      "newmark"],
     "simulate", "--substeps 1000000000: 1 case of newmark x1000000000 on 3 floors over 150 samples"),
    ("bounds-simulate-rk4-substeps-1e9", ["simulate", "m.toml", "--substeps", "1000000000", "--tmd",
                                          "md=0.03,kd=3.7,cd=0.2"], "simulate", "--substeps 1000000000: 2 cases of rk4"),
    ("bounds-integrators-substeps-1e9", ["integrators", "m.toml", "--substeps", "1000000000", "--no-opensees"],
     "integrators", "--substeps 1000000000: 5 methods x 1 substep counts"),
    ("bounds-integrators-substeps-list", ["integrators", "m.toml", "--substeps", "1,2,100000000", "--no-opensees"],
     "integrators", "--substeps 1,2,100000000"),
]


@pytest.mark.parametrize("case, argv, command, message", WORK_CASES, ids=[c[0] for c in WORK_CASES])
def test_unbounded_work_is_refused_before_it_starts(tmp_path, monkeypatch, capsys, case, argv, command, message):
    monkeypatch.chdir(tmp_path)
    write_small_model(tmp_path, MODEL, name="m.toml")
    rc = main(argv)
    out, err = capsys.readouterr()
    _one_line_error(rc, err, command, message, "(estimated before starting); the limit is 10 min")
    assert out == ""  # refused before anything ran or printed


@pytest.mark.parametrize("method", ["exact", "rk4"], ids=["bounds-3000-floors-exact", "bounds-3000-floors-rk4"])
def test_a_3000_floor_simulation_is_refused_with_its_estimate(method, elcentro):
    b = Building.uniform(3000, 360e3, 650e6, 6.2e6)
    with pytest.raises(WorkError, match=r"of 3000 DOF over 1,560 samples would take about [0-9.]+ (min|h) \(estimated"):
        simulate(b, None, elcentro, method=method)


@pytest.mark.parametrize("_case", [pytest.param(None, id="bounds-time-limit-environment")])
def test_the_time_limit_is_an_environment_setting(_case, monkeypatch, elcentro):
    b = Building.uniform(3, 360e3, 650e6, 6.2e6)
    monkeypatch.setenv("TMD_BAYES_TIME_LIMIT_S", "0.000001")
    with pytest.raises(WorkError, match=r"the limit is 1e-06 s \(set TMD_BAYES_TIME_LIMIT_S"):
        simulate(b, None, elcentro)
    monkeypatch.setenv("TMD_BAYES_TIME_LIMIT_S", "not a number")  # ignored: the default
    assert simulate(b, None, elcentro).stable


# =====================================================================================================================
# checkpoints: hand-edited files resume as "damaged checkpoint"
# =====================================================================================================================

@pytest.fixture(scope="module")
def checkpoint_bytes(tmp_path_factory):
    """A checkpoint as a killed run leaves it: 2 chains, 100 of 300 iterations each."""
    from tmd_bayes.inference.checkpoint import write_checkpoint
    from tmd_bayes.inference.likelihood import Likelihood
    from tmd_bayes.inference.mh import MHSettings, chain_seeds, run_attrs, run_chain
    from tmd_bayes.inference.priors import JointPrior

    d = tmp_path_factory.mktemp("ck")
    m = load_model(write_small_model(d, MODEL, name="m.toml"))
    lk, pr = Likelihood.from_model(m), JointPrior.from_config(m.priors)
    s = MHSettings(iterations=300, burn=0.1, step=m.sampler.step)
    parts = [run_chain(lk.evaluate, pr, m.sampler.initial, s, np.random.Generator(np.random.PCG64(ss)),
                       stop_after=100) for ss in chain_seeds(5, 2)]
    write_checkpoint(d / "part.nc", parts, run_attrs(m, lk, pr, s, 5, 2, m.sampler.initial, parts), settings=s,
                     seed=5, initial=m.sampler.initial, model_path_abs="")
    return (d / "part.nc").read_bytes()


def _set(path, *keys):
    def f(st, se, g):
        obj = st
        for k in keys[:-2]:
            obj = obj[k]
        obj[keys[-2]] = keys[-1]
    return f


def _attr(name, value):
    def f(st, se, g):
        g.attrs[name] = value
    return f


def _array(name, index, value):
    def f(st, se, g):
        a = g[name][()]
        a[index] = value
        g[name][...] = a
    return f


CHECKPOINT_CASES = [
    ("checkpoints-theta-outside-support", _set(None, 0, "theta", [-0.5, 3.0, 0.1]), "the stored θ [-0.5, 3.0, 0.1] is "
     "outside the prior's support"),
    ("checkpoints-loglik-1000", _set(None, 0, "log_likelihood", 1000.0), "the stored log-likelihood 1000.0 is not the "
     "model's"),
    ("checkpoints-logprior-edited", _set(None, 1, "log_prior", 3.0), "chain 1: the stored log-prior 3.0 is not the"),
    ("checkpoints-iteration-negative", _set(None, 0, "iteration", -5), "iteration = -5, outside [0, 300]"),
    ("checkpoints-iteration-1e9", _set(None, 0, "iteration", 1e9), "iteration = 1000000000, outside [0, 300]"),
    ("checkpoints-iteration-moved", _set(None, 0, "iteration", 150), "kept draws after 150 iterations"),
    ("checkpoints-cholesky-nan", lambda st, se, g: st[0]["proposal_chol"][0].__setitem__(0, float("nan")),
     "proposal Cholesky factor is not finite"),
    ("checkpoints-cholesky-upper", lambda st, se, g: st[0]["proposal_chol"][0].__setitem__(2, 0.1),
     "not lower triangular"),
    ("checkpoints-cholesky-scaled", lambda st, se, g: st[0]["proposal_chol"][0].__setitem__(0, 0.5),
     "the proposal differs from the settings'"),
    ("checkpoints-theta-nan", lambda st, se, g: st[0]["theta"].__setitem__(0, float("nan")), "theta is not finite"),
    ("checkpoints-theta-short", _set(None, 0, "theta", [0.03, 3.0]), "theta has shape (2,), expected (3,)"),
    ("checkpoints-rng-garbage", _set(None, 0, "rng_state", {"bit_generator": "PCG64", "state": "garbage"}),
     "the random generator's state is not the one seed 5 gives at iteration 100"),
    ("checkpoints-rng-other-state", lambda st, se, g: st[0]["rng_state"]["state"].__setitem__("state", 12345),
     "the random generator's state is not the one seed 5 gives"),
    ("checkpoints-rng-other-generator", _set(None, 0, "bit_generator", "MT19937"), "bit generator 'MT19937'"),
    ("checkpoints-settings-iterations-5", lambda st, se, g: se.__setitem__("iterations", 5),
     "settings say iterations = 5, the run's attributes 300"),
    ("checkpoints-settings-thin", lambda st, se, g: se.__setitem__("thin", 3), "settings say thin = 3"),
    ("checkpoints-settings-garbage", lambda st, se, g: se.__setitem__("burn", "lots"), "damaged checkpoint"),
    ("checkpoints-accepted-beyond-iterations", _set(None, 0, "n_accepted", 500), "500 accepted"),
    ("checkpoints-status-counts", _set(None, 0, "status_counts", [1, 0, 0, 0, 0]), "do not add up to iteration = 100"),
    ("checkpoints-adaptation-without-adapt", _set(None, 0, "adapt_n", 10), "adaptation count 10"),
    ("checkpoints-seed-attribute", _attr("seed", 6), "settings say seed = 6"),
    ("checkpoints-kept-draw-nan", _array("draws", (0, 3, 1), np.nan), "chain 0: kept draws is not finite"),
    ("checkpoints-kept-logprior", _array("log_prior", (1, 5), 9.0), "chain 1: kept draw 5 has log-prior 9.0"),
    ("checkpoints-kept-loglik", _array("log_likelihood", (0, 0), -1e6), "chain 0: kept draw 0 has log-likelihood"),
    ("checkpoints-kept-status", _array("status", (0, 2), 9), "a kept status outside 0..4"),
    ("checkpoints-states-not-json", _attr("states", "{not json"), "damaged checkpoint (JSONDecodeError"),
]


@pytest.fixture(scope="module")
def checkpoint_parts(tmp_path_factory, checkpoint_bytes):
    """The checkpoint's parts as :func:`read_checkpoint` reads them, with the model's likelihood and prior."""
    import xarray as xr

    from tmd_bayes.inference.likelihood import Likelihood
    from tmd_bayes.inference.priors import JointPrior
    from tmd_bayes.inference.runfile import load_run

    d = tmp_path_factory.mktemp("parts")
    m = load_model(write_small_model(d, MODEL, name="m.toml"))
    (d / "part.nc").write_bytes(checkpoint_bytes)
    attrs = dict(load_run(d / "part.nc").posterior.attrs)
    ck = xr.open_dataset(str(d / "part.nc"), group="checkpoint", engine="h5netcdf").load()
    arrays = {k: ck[k].values for k in ("draws", "accepted", "log_likelihood", "log_prior", "status", "n_kept")}
    return attrs, dict(ck.attrs), arrays, Likelihood.from_model(m), JointPrior.from_config(m.priors)


class _Group:
    """The checkpoint group's attributes and arrays, as the edits see an h5py group."""

    def __init__(self, ck_attrs, arrays):
        self.attrs, self._arrays = ck_attrs, arrays

    def __getitem__(self, name):
        return _Dataset(self._arrays, name)


class _Dataset:
    def __init__(self, arrays, name):
        self.arrays, self.name = arrays, name

    def __getitem__(self, key):
        return self.arrays[self.name].copy()

    def __setitem__(self, key, value):
        self.arrays[self.name] = np.asarray(value)


@pytest.mark.parametrize("case, edit, message", CHECKPOINT_CASES, ids=[c[0] for c in CHECKPOINT_CASES])
def test_a_hand_edited_checkpoint_is_damaged(checkpoint_parts, case, edit, message):
    """Every field of the checkpoint, edited: ``checkpoint_from_parts`` (what ``read_checkpoint`` does with the
    file's parts) and ``verify_checkpoint`` (the model's log densities at the stored θ) refuse it."""
    from tmd_bayes.errors import UsageError
    from tmd_bayes.inference.checkpoint import checkpoint_from_parts, verify_checkpoint

    attrs, ck_attrs, arrays, lk, prior = checkpoint_parts
    ck_attrs = dict(ck_attrs)
    arrays = {k: v.copy() for k, v in arrays.items()}
    states, sett = json.loads(ck_attrs["states"]), json.loads(ck_attrs["settings"])
    edit(states, sett, _Group(ck_attrs, arrays))
    if ck_attrs["states"] == checkpoint_parts[1]["states"]:
        ck_attrs["states"] = json.dumps(states)
    ck_attrs["settings"] = json.dumps(sett)
    with pytest.raises(UsageError) as e:
        ck = checkpoint_from_parts("part.nc", attrs, ck_attrs, arrays)
        verify_checkpoint(ck, lk.evaluate, prior)
    assert str(e.value).startswith("part.nc: damaged checkpoint (") and message in str(e.value), str(e.value)
    assert "\n" not in str(e.value)


def _edited_checkpoint(folder, data, edit):
    p = folder / "part.nc"
    p.write_bytes(data)
    with h5py.File(p, "r+") as f:
        g = f["checkpoint"]
        states, sett = json.loads(g.attrs["states"]), json.loads(g.attrs["settings"])
        edit(states, sett, g)
        if not str(g.attrs["states"]).startswith("{not"):
            g.attrs["states"] = json.dumps(states)
            g.attrs["settings"] = json.dumps(sett)
    return p


CLI_CHECKPOINT_CASES = [c for c in CHECKPOINT_CASES if c[0] in (
    "checkpoints-theta-outside-support", "checkpoints-loglik-1000", "checkpoints-iteration-1e9",
    "checkpoints-rng-garbage", "checkpoints-states-not-json")]


@pytest.mark.parametrize("case, edit, message", CLI_CHECKPOINT_CASES,
                         ids=[c[0].replace("checkpoints-", "checkpoints-cli-") for c in CLI_CHECKPOINT_CASES])
def test_a_hand_edited_checkpoint_file_resumes_as_one_line(tmp_path, monkeypatch, capsys, checkpoint_bytes, case,
                                                           edit, message):
    """Through the command, from the edited file: one line, exit 2, nothing written, the file left alone."""
    monkeypatch.chdir(tmp_path)
    write_small_model(tmp_path, MODEL, name="m.toml")
    p = _edited_checkpoint(tmp_path, checkpoint_bytes, edit)
    before = p.read_bytes()
    rc = main(["sample", "m.toml", "--resume", "part.nc", "--no-progress", "--processes", "1", "--out", "out.nc"])
    out, err = capsys.readouterr()
    _one_line_error(rc, err, "sample", "part.nc: damaged checkpoint (", message)
    assert out == "" and not (tmp_path / "out.nc").exists() and p.read_bytes() == before


@pytest.mark.parametrize("_case", [pytest.param(None, id="checkpoints-untouched-resumes")])
def test_an_untouched_checkpoint_still_resumes(_case, tmp_path, monkeypatch, capsys, checkpoint_bytes):
    monkeypatch.chdir(tmp_path)
    write_small_model(tmp_path, MODEL, name="m.toml")
    (tmp_path / "part.nc").write_bytes(checkpoint_bytes)
    assert main(["sample", "m.toml", "--resume", "part.nc", "--no-progress", "--processes", "1"]) == 0
    assert "resuming part.nc at iteration 100" in capsys.readouterr().out


# =====================================================================================================================
# suites and robust
# =====================================================================================================================

def _glob_folder(tmp_path):
    d = tmp_path / "recs"
    d.mkdir()
    for name in ("a.csv", "b.csv"):
        write_small_model(tmp_path, MODEL)
        shutil.copy(tmp_path / "short.csv", d / name)
    return d


def _special(kind, path):
    if kind == "fifo":
        os.mkfifo(path)
    elif kind == "device":
        path.symlink_to("/dev/zero")
    elif kind == "socket":
        s = socket.socket(socket.AF_UNIX)
        s.bind(str(path))
        return s
    return None


SUITE_CASES = [("suites-fifo-matched-by-glob", "fifo", "is a FIFO (named pipe)"),
               ("suites-device-matched-by-glob", "device", "is a character device"),
               ("suites-socket-matched-by-glob", "socket", "is a socket")]


@pytest.mark.parametrize("case, kind, message", SUITE_CASES, ids=[c[0] for c in SUITE_CASES])
def test_a_special_file_matched_by_a_suite_glob_is_refused_by_name(tmp_path, case, kind, message):
    from tmd_bayes.physics.suites import load_glob

    d = _glob_folder(tmp_path)
    sock = _special(kind, d / "z.csv")
    try:
        with pytest.raises(RecordError) as e:
            load_glob("recs/*.csv", base=tmp_path, units="g")
    finally:
        if sock is not None:
            sock.close()
    assert str(e.value).startswith(f"{d / 'z.csv'}: {message}") and "suite pattern recs/*.csv" in str(e.value)


@pytest.mark.parametrize("_case", [pytest.param(None, id="suites-folder-matched-by-glob-skipped")])
def test_a_folder_matched_by_a_suite_glob_is_no_record(_case, tmp_path):
    from tmd_bayes.physics.suites import load_glob

    d = _glob_folder(tmp_path)
    (d / "sub.csv").mkdir()
    assert load_glob("recs/*.csv", base=tmp_path, units="g").ids == ["a", "b"]


SUITE_TOML = small_model_text("iterations = 40\nburn = 0.25\nchains = 2\nseed = 5\nadapt = true\n" + START_AND_STEPS) \
    .replace('path = "short.csv"\nunits = "g"', 'suite = "recs/*.csv"\nunits = "g"')


def _robust_models(tmp_path, single_text):
    _glob_folder(tmp_path)
    suite = tmp_path / "suite.toml"
    suite.write_text(SUITE_TOML)
    single = write_small_model(tmp_path, single_text, name="single.toml")
    return suite, single


@pytest.mark.parametrize("_case", [pytest.param(None, id="robust-single-other-floors-cli")])
def test_robust_single_of_another_building_is_refused_up_front(_case, tmp_path, capsys):
    suite, single = _robust_models(tmp_path, MODEL.replace("floors = 3", "floors = 4"))
    rc = main(["robust", str(suite), "--single", str(single), "--out", str(tmp_path / "rep"), "--no-progress"])
    _one_line_error(rc, capsys.readouterr().err, "robust", f"{single}: the single-record model's building (4 floors, "
                    f"1440 t) is not the suite model's", "4 floors against 3", "(--single)")
    assert not (tmp_path / "rep").exists()


@pytest.mark.parametrize("edit, what", [("floor_mass_t = 360.0", "floor_mass_t = 400.0"),
                                        ("story_damping_MNs_per_m = 6.2", "story_damping_MNs_per_m = 6.3")],
                         ids=["robust-single-other-masses", "robust-single-other-damping"])
def test_robust_single_with_other_floors_is_refused(tmp_path, edit, what):
    from tmd_bayes.workflows.robust import check_same_building

    suite, single = _robust_models(tmp_path, MODEL.replace(edit, what))
    with pytest.raises(ConfigError, match="is not the suite model's"):
        check_same_building(load_model(suite), load_model(single))


@pytest.mark.parametrize("_case", [pytest.param(None, id="robust-single-objective-and-stroke-used")])
def test_robust_samples_the_single_models_own_objective(_case, tmp_path, monkeypatch):
    """The El Centro posterior of ``robust`` uses the single model's likelihood as written: its objective
    (here the drift, with a stroke limit), not the top displacement at the model's σ."""
    import tmd_bayes.workflows.robust as rb

    text = MODEL.replace("[priors.m_d]", "[likelihood]\nquantity = [\"top_displacement\", \"drift\"]\n"
                         "stroke_limit_m = 0.5\n[likelihood.top_displacement]\nsigma_m = 0.2\n"
                         "[likelihood.drift]\nsigma_m = 0.01\n\n[priors.m_d]", 1)
    suite, single = _robust_models(tmp_path, text)
    seen = {}

    class Stop(Exception):
        pass

    def capture(model, likelihood, s, **kw):
        seen["likelihood"] = likelihood
        raise Stop

    monkeypatch.setattr(rb, "_posterior", capture)
    m, sm = load_model(suite), load_model(single)
    with pytest.raises(Stop):
        rb.robust(m, sm, rb.RobustSettings.from_model(m, quick=True), progress=False, stream=open(os.devnull, "w"))
    obj = seen["likelihood"].objective
    assert obj == sm.objective and obj.stroke_limit == 0.5 and not obj.is_paper


@pytest.mark.parametrize("_case", [pytest.param(None, id="robust-glob-suite-step-4")])
@pytest.mark.slow
def test_robust_runs_a_glob_suite_through_every_step(_case, tmp_path):
    """A folder of files has no 'a'/'b' components: step 4 says so and the page is written (it failed there)."""
    import dataclasses
    import io

    from tmd_bayes.workflows.robust import RobustSettings, robust, write_page

    suite, single = _robust_models(tmp_path, MODEL)
    m = load_model(suite)
    s = dataclasses.replace(RobustSettings.from_model(m, quick=True), iterations=40, elcentro_iterations=100,
                            segment=1.0, processes=1)
    log = io.StringIO()
    res = robust(m, load_model(single), s, progress=False, stream=log)
    assert "[4/5] cross-validation: skipped (the suite's records have no 'a'/'b' components)" in log.getvalue()
    assert "[5/5]" in log.getvalue() and res.cv == {}
    (tmp_path / "o").mkdir()
    assert "no cross-validation" in write_page(res, tmp_path / "o", dpi=30).read_text()


# =====================================================================================================================
# the Python API: one subprocess runs every call and reports it as JSON
# =====================================================================================================================

#: (id, expression evaluated in the script, exception type name or "ok", text the message must hold)
API_CASES = [
    # simulate
    ("api-types-simulate-building-str", "tb.simulate('building', None, rec)", "TypeError",
     "building must be a tmd_bayes.Building"),
    ("api-types-simulate-tmd-tuple", "tb.simulate(m.building, (0.03, 3.7, 0.2), rec)", "TypeError",
     "tmd must be a tmd_bayes.TMD, a tuple of them (several dampers) or None"),
    ("api-types-simulate-record-str", "tb.simulate(m.building, None, 'elcentro')", "TypeError",
     "record must be a tmd_bayes.GroundMotion"),
    ("api-types-simulate-record-array", "tb.simulate(m.building, None, rec.acc)", "TypeError",
     "record must be a tmd_bayes.GroundMotion"),
    ("api-types-simulate-substeps-float", "tb.simulate(m.building, None, rec, substeps=1.5)", "TypeError",
     "substeps must be an integer, got float 1.5"),
    ("api-types-simulate-substeps-bool", "tb.simulate(m.building, None, rec, substeps=True)", "TypeError",
     "substeps must be an integer"),
    ("api-types-simulate-substeps-str", "tb.simulate(m.building, None, rec, substeps='4')", "TypeError",
     "substeps must be an integer"),
    ("api-types-simulate-substeps-zero", "tb.simulate(m.building, None, rec, substeps=0)", "ArgumentError",
     "substeps = 0: must be >= 1"),
    ("api-types-simulate-substeps-huge", "tb.simulate(m.building, None, rec, substeps=10**9)", "WorkError",
     "would take about"),
    ("api-types-simulate-method", "tb.simulate(m.building, None, rec, method='rk5')", "ArgumentError",
     "method must be one of rk4, exact"),
    ("api-types-simulate-rho-str", "tb.simulate(m.building, None, rec, rho_inf='x')", "TypeError",
     "rho_inf must be a number"),
    ("api-types-simulate-rho-range", "tb.simulate(m.building, None, rec, rho_inf=2.0)", "ArgumentError",
     "rho_inf = 2.0: must be <= 1"),
    ("api-types-simulate-float-substeps-ok", "tb.simulate(m.building, None, rec, substeps=2.0).stable", "ok", "True"),
    # sample_mh
    ("api-types-mh-model-path", "tb.sample_mh('m.toml')", "TypeError",
     "model must be a tmd_bayes.ModelConfig (load it first: tb.load_model(path)), got str 'm.toml'"),
    ("api-types-mh-model-none", "tb.sample_mh(None)", "TypeError", "model must be a tmd_bayes.ModelConfig"),
    ("api-types-mh-seed-float", "tb.sample_mh(m, seed=1.5)", "TypeError", "seed must be an integer, got float 1.5"),
    ("api-types-mh-seed-negative", "tb.sample_mh(m, seed=-1)", "ArgumentError", "seed = -1: must be >= 0"),
    ("api-types-mh-seed-huge", "tb.sample_mh(m, seed=2**64)", "ArgumentError", "must be <= 9223372036854775807"),
    ("api-types-mh-processes-zero", "tb.sample_mh(m, processes=0)", "ArgumentError", "processes = 0: must be >= 1"),
    ("api-types-mh-processes-float", "tb.sample_mh(m, processes=1.5)", "TypeError", "processes must be an integer"),
    ("api-types-mh-chains-zero", "tb.sample_mh(m, chains=0)", "ArgumentError", "chains = 0: must be >= 1"),
    ("api-types-mh-chains-str", "tb.sample_mh(m, chains='2')", "TypeError", "chains must be an integer"),
    ("api-types-mh-iterations-zero", "tb.sample_mh(m, iterations=0)", "ArgumentError", "iterations = 0: must be >= 1"),
    ("api-types-mh-iterations-float", "tb.sample_mh(m, iterations=1e3 + 0.5)", "TypeError",
     "iterations must be an integer"),
    ("api-types-mh-burn-one", "tb.sample_mh(m, burn=1.0)", "ArgumentError", "burn = 1.0: must be < 1"),
    ("api-types-mh-burn-str", "tb.sample_mh(m, burn='0.1')", "TypeError", "burn must be a number"),
    ("api-types-mh-thin-zero", "tb.sample_mh(m, thin=0)", "ArgumentError", "thin = 0: must be >= 1"),
    ("api-types-mh-init", "tb.sample_mh(m, init='everywhere')", "ArgumentError", "init = 'everywhere': must be one of"),
    ("api-types-mh-initial-short", "tb.sample_mh(m, initial=(0.03, 3.0))", "ArgumentError",
     "must be 3 finite numbers (m_d, k_d, c_d)"),
    ("api-types-mh-initial-nan", "tb.sample_mh(m, initial=(float('nan'), 3.0, 0.1))", "ArgumentError",
     "must be 3 finite numbers"),
    ("api-types-mh-initial-outside", "tb.sample_mh(m, initial=(-0.03, 3.0, 0.1))", "ArgumentError",
     "outside the prior's support"),
    ("api-types-mh-prior-missing", "tb.sample_mh(m, prior=toy_prior)", "ArgumentError",
     "prior: the JointPrior has no prior for m_d, k_d, c_d"),
    ("api-types-mh-prior-dict", "tb.sample_mh(m, prior={'m_d': 1})", "TypeError", "prior must be a tmd_bayes.JointPrior"),
    ("api-types-mh-likelihood-str", "tb.sample_mh(m, likelihood='m.toml')", "TypeError",
     "likelihood must be a tmd_bayes.Likelihood"),
    # JointPrior / make_prior
    ("api-types-jointprior-missing-cd", "tb.JointPrior({'m_d': u01, 'k_d': u05})", "PriorError",
     "priors: no prior for c_d"),
    ("api-types-jointprior-extra", "tb.JointPrior({'m_d': u01, 'k_d': u05, 'c_d': u01, 'x': u01})", "PriorError",
     "x beside the damper's m_d, k_d, c_d"),
    ("api-types-jointprior-list", "tb.JointPrior([u01])", "TypeError", "priors must be a mapping name -> prior"),
    ("api-types-jointprior-value", "tb.JointPrior({'m_d': 0.05, 'k_d': u05, 'c_d': u01})", "TypeError",
     "priors['m_d'] must be a prior (tb.make_prior(family, ...))"),
    ("api-types-jointprior-empty", "tb.JointPrior({})", "PriorError", "no parameters"),
    ("api-types-jointprior-toy-ok", "tb.JointPrior({'a': u01, 'b': u05}).ndim", "ok", "2"),
    # grid_posterior
    ("api-types-grid-n-5", "tb.grid_posterior(m, n=5)", "ArgumentError", "n = 5: must be an even number >= 4"),
    ("api-types-grid-n-2", "tb.grid_posterior(m, n=2)", "ArgumentError", "n = 2: must be an even number >= 4"),
    ("api-types-grid-n-float", "tb.grid_posterior(m, n=5.5)", "TypeError", "n must be an integer"),
    ("api-types-grid-n-str", "tb.grid_posterior(m, n='64')", "TypeError", "n must be an integer"),
    ("api-types-grid-n-two-axes", "tb.grid_posterior(m, n=(4, 4))", "ArgumentError", "give one number of cells per axis"),
    ("api-types-grid-n-huge", "tb.grid_posterior(m, n=10**6)", "ArgumentError", "of memory; this machine has"),
    ("api-types-grid-bounds-shape", "tb.grid_posterior(m, n=4, bounds=[[0, 1]])", "ArgumentError",
     "must be 3 finite (lower, upper) pairs"),
    ("api-types-grid-bounds-reversed", "tb.grid_posterior(m, n=4, bounds=[[1, 0], [1, 2], [0, 1]])", "ArgumentError",
     "upper > lower"),
    ("api-types-grid-model-path", "tb.grid_posterior('m.toml')", "TypeError", "model must be a tmd_bayes.ModelConfig"),
    ("api-types-grid-prior-missing", "tb.grid_posterior(m, n=4, prior=toy_prior)", "ArgumentError",
     "has no prior for m_d, k_d, c_d"),
    # the other entry points
    ("api-types-likelihood-from-path", "tb.Likelihood.from_model('m.toml')", "TypeError",
     "model must be a tmd_bayes.ModelConfig"),
    ("api-types-likelihood-building-str", "tb.Likelihood('building', rec)", "TypeError",
     "building must be a tmd_bayes.Building"),
    ("api-types-likelihood-record-str", "tb.Likelihood(m.building, 'elcentro')", "TypeError",
     "record must be a tmd_bayes.GroundMotion"),
    ("api-types-likelihood-sigma", "tb.Likelihood(m.building, rec, sigma=-1.0)", "ArgumentError",
     "sigma = -1.0: must be > 0"),
    ("api-types-likelihood-substeps", "tb.Likelihood(m.building, rec, substeps=0.5)", "TypeError",
     "substeps must be an integer"),
    ("api-types-load-model-int", "tb.load_model(5)", "TypeError", "path must be a path (str or os.PathLike), got int 5"),
    ("api-types-load-model-empty", "tb.load_model('')", "ArgumentError", "path must not be empty"),
    ("api-types-load-model-overrides", "tb.load_model('m.toml', overrides=[('building.floors', 2)])", "TypeError",
     "overrides must be a dict"),
    ("api-types-load-run-dict", "tb.load_run({})", "TypeError", "path must be a path"),
    ("api-types-baselines-model-path", "tb.baseline_designs('m.toml')", "TypeError", "model must be a tmd_bayes.ModelConfig"),
    ("api-types-baselines-md-frac", "tb.baseline_designs(m, md_frac=2.0)", "ArgumentError", "md_frac = 2.0: must be <= 1"),
    ("api-types-baselines-prior", "tb.baseline_designs(m, prior=toy_prior)", "ArgumentError", "has no prior for m_d"),
]

#: the same, in this process: the calls that need arviz (save_run) or PyMC, which the test session has loaded
LOCAL_API_CASES = [
    ("api-types-pymc-model-path", "tb.sample_pymc('m.toml')", "TypeError", "model must be a tmd_bayes.ModelConfig"),
    ("api-types-pymc-seed-float", "tb.sample_pymc(m, seed=1.5)", "TypeError", "seed must be an integer"),
    ("api-types-pymc-chains-zero", "tb.sample_pymc(m, chains=0)", "ArgumentError", "chains = 0: must be >= 1"),
    ("api-types-pymc-draws-float", "tb.sample_pymc(m, draws=10.5)", "TypeError", "draws must be an integer"),
    # save_run: the output rules of the commands
    ("api-outputs-save-run-dict", "tb.save_run({}, 'new.nc')", "TypeError",
     "idata must be an arviz.InferenceData with a posterior group"),
    ("api-outputs-save-run-path-int", "tb.save_run(idata, 5)", "TypeError", "path must be a path"),
    ("api-outputs-save-run-over-toml", "tb.save_run(idata, 'other.toml')", "UsageError",
     "path other.toml: exists and is not a tmd-bayes run file; not replacing it"),
    ("api-outputs-save-run-over-model", "tb.save_run(idata, 'm.toml')", "UsageError",
     "path m.toml: is the input m.toml; an output never replaces an input"),
    ("api-outputs-save-run-over-hard-link", "tb.save_run(idata, 'hard.nc')", "UsageError",
     "is the input m.toml; an output never replaces an input"),
    ("api-outputs-save-run-over-record", "tb.save_run(idata, 'short.csv')", "UsageError",
     "exists and is not a tmd-bayes run file"),
    ("api-outputs-save-run-over-foreign-nc", "tb.save_run(idata, 'foreign.nc')", "UsageError",
     "exists and is not a tmd-bayes run file"),
    ("api-outputs-save-run-over-checkpoint", "tb.save_run(idata, 'part.nc')", "UsageError",
     "holds an interrupted run; continue it with --resume part.nc"),
    ("api-outputs-save-run-onto-folder", "tb.save_run(idata, 'sub')", "UsageError", "is a folder; give a file name"),
    ("api-outputs-save-run-missing-folder", "tb.save_run(idata, 'nowhere/r.nc')", "UsageError",
     "folder nowhere does not exist"),
    ("api-outputs-save-run-onto-fifo", "tb.save_run(idata, 'fifo')", "UsageError", "is a FIFO (named pipe)"),
    ("api-outputs-save-run-new", "str(tb.save_run(idata, 'new.nc'))", "ok", "new.nc"),
    ("api-outputs-save-run-replaces-own-run", "str(tb.save_run(idata, 'done.nc'))", "ok", "done.nc"),
    ("api-outputs-save-run-resumes-checkpoint", "str(tb.save_run(idata, 'part2.nc', resumes='part2.nc'))", "ok",
     "part2.nc"),
]

#: the files the save_run cases must leave byte for byte as they were
PROTECTED = ("other.toml", "m.toml", "short.csv", "foreign.nc", "part.nc")

API_SCRIPT = textwrap.dedent('''
    import json, os, sys, warnings
    warnings.simplefilter("ignore")
    import tmd_bayes as tb
    cases = json.load(open(sys.argv[1]))
    m = tb.load_model("m.toml")
    rec = m.record()
    u01 = tb.make_prior("uniform", lower=0.0, upper=1.0)
    u05 = tb.make_prior("uniform", lower=0.0, upper=5.0)
    toy_prior = tb.JointPrior({"a": u01, "b": u05})
    out = {}
    for cid, expr in cases:
        try:
            value = eval(expr)
            out[cid] = {"type": "ok", "message": str(value)}
        except BaseException as e:  # noqa: BLE001 - every outcome is reported
            out[cid] = {"type": type(e).__name__, "message": str(e), "valueerror": isinstance(e, ValueError)}
    print(json.dumps(out))
''')


@pytest.fixture(scope="module")
def api_results(tmp_path_factory):
    """Every call of :data:`API_CASES` in one fresh interpreter (one start for all of them)."""
    d = tmp_path_factory.mktemp("api")
    write_small_model(d, MODEL, name="m.toml")
    (d / "cases.json").write_text(json.dumps([(c[0], c[1]) for c in API_CASES]))
    (d / "run.py").write_text(API_SCRIPT)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    p = subprocess.run([sys.executable, "run.py", "cases.json"], cwd=d, capture_output=True, text=True, timeout=600,
                       env=env)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


def _check_result(r, expr, kind, message):
    assert r["type"] == kind, (expr, r)
    assert message in r["message"], (expr, r)
    assert "\n" not in r["message"]
    if kind not in ("ok", "TypeError"):
        assert r["valueerror"], r  # every refusal of a value is a ValueError (and a UserError: one CLI line)


@pytest.mark.parametrize("case, expr, kind, message", API_CASES, ids=[c[0] for c in API_CASES])
def test_python_api_in_a_subprocess(api_results, case, expr, kind, message):
    _check_result(api_results[case], expr, kind, message)


@pytest.fixture(scope="module")
def local_api(tmp_path_factory, checkpoint_bytes):
    """The namespace and folder of :data:`LOCAL_API_CASES`: a model, its record, a finished run of ours, an
    interrupted one, someone else's netCDF, a hard link to the model, a folder, a FIFO."""
    import xarray as xr

    import tmd_bayes as tb

    d = tmp_path_factory.mktemp("local")
    write_small_model(d, MODEL, name="m.toml")
    shutil.copy(d / "m.toml", d / "other.toml")
    os.link(d / "m.toml", d / "hard.nc")
    (d / "part.nc").write_bytes(checkpoint_bytes)
    (d / "part2.nc").write_bytes(checkpoint_bytes)
    xr.Dataset({"v": ("x", np.zeros(3))}).to_netcdf(d / "foreign.nc", engine="h5netcdf")
    (d / "sub").mkdir()
    os.mkfifo(d / "fifo")
    cwd = os.getcwd()
    os.chdir(d)
    try:
        m = tb.load_model("m.toml")
        idata = tb.sample_mh(m, iterations=30, chains=1, progress=False)
        tb.save_run(idata, "done.nc")
    finally:
        os.chdir(cwd)
    before = {n: (d / n).read_bytes() for n in PROTECTED}
    return d, {"tb": tb, "m": m, "idata": idata}, before


@pytest.mark.parametrize("case, expr, kind, message", LOCAL_API_CASES, ids=[c[0] for c in LOCAL_API_CASES])
def test_python_api_in_this_process(local_api, monkeypatch, case, expr, kind, message):
    d, ns, before = local_api
    monkeypatch.chdir(d)
    try:
        value = eval(expr, dict(ns))
        r = {"type": "ok", "message": str(value)}
    except Exception as e:  # noqa: BLE001 - every outcome is checked
        r = {"type": type(e).__name__, "message": str(e), "valueerror": isinstance(e, ValueError)}
    _check_result(r, expr, kind, message)
    assert {n: (d / n).read_bytes() == b for n, b in before.items()} == {n: True for n in before}
