"""``--sampler nutpie``: nutpie's compiled NUTS on the project's PyMC model (the same Op as PyMC's NUTS).

Its posterior against the grid is in ``tests/test_grid.py``; here: the run-file layout, same seed -> same
draws whatever the number of threads, the NUTS settings it takes and refuses, and the message when nutpie is
not installed. The thread discipline inside its sampler threads is in ``tests/test_threads.py``.
"""

import numpy as np
import pytest

from tmd_bayes.errors import UsageError
from tmd_bayes.inference.likelihood import Likelihood
from tmd_bayes.inference.pymc_run import nutpie_version, sample_pymc
from tmd_bayes.physics.structure import Building

SEED = 20231207

needs_nutpie = pytest.mark.skipif(nutpie_version() is None,
                                  reason="nutpie is not installed (.ci/run installs it with the test extra)")


@pytest.fixture(scope="module")
def tiny_like(paper_model):
    """A 3-story building on 2.5 s of El Centro, σ 0.01 m: cheap, and the data shape the posterior."""
    return Likelihood(Building.uniform(3, 360e3, 650e6, 6.2e6), paper_model.record().segment(2.5), 0.01)


@pytest.mark.slow
@needs_nutpie
def test_nutpie_run_has_the_run_layout_and_is_seeded(paper_model, tiny_like, tmp_path):
    from tmd_bayes.inference.runfile import load_run, save_run

    kw = dict(sampler="nutpie", chains=2, draws=150, tune=150, seed=SEED, likelihood=tiny_like, progress=False)
    a = sample_pymc(paper_model, cores=2, **kw)
    b = sample_pymc(paper_model, cores=1, **kw)
    post, ss = a.posterior, a.sample_stats
    for n in ("m_d", "k_d", "c_d"):
        assert post[n].shape == (2, 150) and post[n].attrs["units"]
        np.testing.assert_array_equal(post[n].values, b.posterior[n].values)  # 2 threads or 1: same draws
    assert "m_d_interval__" not in post  # the transformed coordinates stay out of the run file
    for n in ("accepted", "lp_data", "log_prior", "lp", "status", "diverging"):
        assert ss[n].shape == (2, 150), n
    np.testing.assert_allclose(ss["lp"], ss["lp_data"] + ss["log_prior"])
    # the stored log-likelihood is the plain likelihood at the draw
    th = np.stack([post[n].values for n in ("m_d", "k_d", "c_d")], -1)
    assert ss["lp_data"].values[1, -1] == pytest.approx(tiny_like(th[1, -1]), rel=1e-12)
    assert post.attrs["sampler"] == "nutpie" and post.attrs["nutpie_version"] == nutpie_version()
    assert post.attrs["target_accept"] == 0.8
    assert not np.array_equal(post.k_d.values[0], post.k_d.values[1])  # each chain its own stream
    back = load_run(save_run(a, tmp_path / "nutpie.nc"))
    np.testing.assert_array_equal(back.posterior.k_d.values, post.k_d.values)


@needs_nutpie
def test_nutpie_takes_target_accept_and_refuses_pymc_only_settings(paper_model, tiny_like):
    run = sample_pymc(paper_model, sampler="nutpie", chains=1, draws=40, tune=60, seed=SEED, cores=1,
                      likelihood=tiny_like, progress=False, target_accept=0.95, max_treedepth=6)
    assert run.posterior.attrs["target_accept"] == 0.95 and run.posterior.attrs["max_treedepth"] == 6
    assert int(run.sample_stats.depth.max()) <= 6
    for kw, msg in ((dict(init="adapt_diag"), "nutpie adapts its own mass matrix"),
                    (dict(metric="full"), "nutpie adapts its own mass matrix")):
        with pytest.raises(UsageError, match=msg):
            sample_pymc(paper_model, sampler="nutpie", chains=1, draws=5, tune=5, likelihood=tiny_like,
                        progress=False, **kw)


def test_nutpie_not_installed_is_a_clear_usage_error(paper_model, tiny_like, monkeypatch):
    import tmd_bayes.inference.pymc_run as pr

    monkeypatch.setattr(pr, "nutpie_version", lambda: None)
    with pytest.raises(UsageError, match=r"--sampler nutpie: the nutpie package is not installed; install it"):
        pr.sample_pymc(paper_model, sampler="nutpie", chains=1, draws=5, tune=5, likelihood=tiny_like,
                       progress=False)


def test_sample_command_routes_nutpie_options(capsys):
    from tmd_bayes.cli import main

    assert main(["sample", "--sampler", "nutpie", "--iterations", "100"]) == 2
    assert "--iterations applies to --sampler mh" in capsys.readouterr().err
    assert main(["sample", "--sampler", "demetropolisz", "--target-accept", "0.9"]) == 2
    assert "--target-accept applies to --sampler nuts or nutpie only" in capsys.readouterr().err
