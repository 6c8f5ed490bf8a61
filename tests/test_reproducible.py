"""Same seed and inputs -> bit-identical output values, whatever the number of worker processes or checkpoints."""

import arviz as az
import numpy as np
import pytest

from tmd_bayes.inference.checkpoint import run_chains_resumable
from tmd_bayes.cli import main
from tmd_bayes.inference.mh import MHSettings, run_chains
from tmd_bayes.inference.priors import JointPrior, make_prior
from small_model import START_AND_STEPS, small_model_text, write_small_model

SEED = 20231205

PRIORS = """
[priors.m_d]
family = "truncnormal"
mu = 0.05
sd = 0.03

[priors.k_d]
family = "lognormal"
mu = 1.3
sigma = 0.4

[priors.c_d]
family = "gamma"
alpha = 4.0
beta = 20.0
"""

# attrs that legitimately differ between two runs
VOLATILE = {"created", "created_at", "wall_time_s"}


def _model(tmp_path, seed=11):
    sampler = f"iterations = 3000\nburn = 0.3\nthin = 2\nchains = 3\nseed = {seed}\nadapt = true\n" + START_AND_STEPS
    return write_small_model(tmp_path, small_model_text(sampler, priors=PRIORS), name=f"m{seed}.toml")


def _values(idata):
    return {(g, v): idata[g][v].values for g in ("posterior", "sample_stats") for v in idata[g].data_vars}


def _run(tmp_path, model, name, *extra):
    out = tmp_path / name
    assert main(["sample", str(model), "--out", str(out), "--no-progress", *extra]) == 0
    return az.from_netcdf(str(out))


def test_one_vs_two_worker_processes_and_checkpoint_rounds_give_identical_files(tmp_path, capsys):
    model = _model(tmp_path)
    a = _run(tmp_path, model, "p1.nc", "--processes", "1")
    b = _run(tmp_path, model, "p2.nc", "--processes", "2", "--checkpoint-every", "350")
    c = _run(tmp_path, model, "p2b.nc", "--processes", "2")
    va, vb, vc = _values(a), _values(b), _values(c)
    assert set(va) == set(vb) == set(vc) and ("posterior", "k_d") in va
    for key in va:
        assert va[key].dtype == vb[key].dtype
        np.testing.assert_array_equal(va[key], vb[key], err_msg=str(key))
        np.testing.assert_array_equal(va[key], vc[key], err_msg=str(key))
    assert a.posterior["m_d"].shape == (3, 1050)  # (3000 - 900) / 2
    attrs_a = {k: v for k, v in a.posterior.attrs.items() if k not in VOLATILE}
    attrs_b = {k: v for k, v in b.posterior.attrs.items() if k not in VOLATILE}
    assert attrs_a.keys() == attrs_b.keys()
    for k in attrs_a:
        np.testing.assert_array_equal(attrs_a[k], attrs_b[k], err_msg=k)
    # the chains are not trivially equal to each other, and another seed gives other chains
    assert not np.array_equal(va[("posterior", "k_d")][0], va[("posterior", "k_d")][1])
    d = _run(tmp_path, _model(tmp_path, seed=12), "s12.nc", "--processes", "2")
    assert not np.array_equal(_values(d)[("posterior", "k_d")], va[("posterior", "k_d")])


class Gauss2:
    def __call__(self, theta):
        x, y = theta
        return -0.5 * (x * x + (y - 0.5 * x) ** 2 / 0.25), 0


def _prior():
    return JointPrior({"x": make_prior("truncnormal", mu=0.0, sd=3.0, lower=-5, upper=5),
                       "y": make_prior("uniform", lower=-5, upper=5)})


@pytest.mark.parametrize("keep_accepted_only", [False, True])
def test_api_chains_identical_for_any_processes_and_round_length(keep_accepted_only):
    s = MHSettings(iterations=9000, burn=0.2, thin=3, step=(1.0, 0.7), adapt=True,
                   keep_accepted_only=keep_accepted_only)
    ref = run_chains(Gauss2(), _prior(), (0.0, 0.0), s, SEED, 3, processes=1, progress=False)
    variants = [run_chains(Gauss2(), _prior(), (0.0, 0.0), s, SEED, 3, processes=2, progress=False)]
    for processes, every in ((1, 1000), (2, 4097), (3, 255)):
        parts, finished = run_chains_resumable(Gauss2(), _prior(), (0.0, 0.0), s, SEED, 3, processes=processes,
                                               checkpoint_every=every, checkpoint=lambda p: None)
        assert finished
        variants.append(parts)
    rounds = []  # rounds cut by time (every 10 ms), wherever the chains happen to be then
    parts, finished = run_chains_resumable(Gauss2(), _prior(), (0.0, 0.0), s, SEED, 3, processes=2,
                                           checkpoint_seconds=0.01, checkpoint=rounds.append)
    assert finished and len(rounds) >= 2
    assert len({tuple(r.state.iteration for r in p) for p in rounds}) == len(rounds)
    variants.append(parts)
    for parts in variants:
        for r, q in zip(parts, ref):
            for f in ("draws", "accepted", "log_likelihood", "log_prior", "status"):
                np.testing.assert_array_equal(getattr(r, f), getattr(q, f), err_msg=f)
            assert r.state.rng_state == q.state.rng_state
            assert r.state.n_accepted == q.state.n_accepted
