"""``tmd-bayes sample`` end to end on a small model (3 stories, 3 s of El Centro), and its user errors."""

import sys

import arviz as az
import numpy as np
import pytest

from tmd_bayes.cli import main
from small_model import START_AND_STEPS, small_model_text, write_small_model

PAPER_CASE = """
[tmd.paper]
mass_fraction = 0.0453
stiffness_MN_per_m = 2.7758
damping_MNs_per_m = 0.2124
"""


def _model(tmp_path, m0=0.03):
    sampler = ("iterations = 400\nburn = 0.25\nchains = 2\nseed = 11\n"
               + START_AND_STEPS.replace("m_d = 0.03", f"m_d = {m0}"))
    return write_small_model(tmp_path, small_model_text(sampler, extra=PAPER_CASE))


def test_sample_prints_summary_pick_and_reduction_and_saves_run(tmp_path, capsys):
    model = _model(tmp_path)
    out = tmp_path / "run.nc"
    assert main(["sample", str(model), "--out", str(out), "--processes", "1", "--no-progress", "--bins", "8"]) == 0
    text = capsys.readouterr().out
    for s in ("mean", "hdi_3%", "hdi_97%", "mcse_mean", "ess_bulk", "ess_tail", "r_hat", "acceptance rate per chain",
              "RK4-unstable", "non-finite", "out of support", "mode bin", "max lp draw", "peak red.", "RMS red.",
              f"wrote {out}", "of 8x8x8", "NOT CONVERGED: the chains fail the convergence gate"):
        assert s in text, s
    assert text.count("not converged") + text.count("NOT CONVERGED") == 1  # said once, first, with the advice
    assert text.index("NOT CONVERGED") < text.index("r_hat")
    idata = az.from_netcdf(str(out))
    assert idata.posterior["m_d"].shape == (2, 300)
    assert idata.posterior.attrs["seed"] == 11 and idata.posterior.attrs["sampler"] == "mh"
    # the printed mode-bin centre is the one of the saved draws
    from tmd_bayes.inference.modebin import mode_bin

    mb = mode_bin(idata, bins=8)
    line = [ln for ln in text.splitlines() if ln.startswith("mode bin  ")][0]
    assert f"{mb.center[0]:.4f}" in line and f"{mb.center[1]:.4f}" in line
    # same seed, other process count -> identical file values
    out2 = tmp_path / "run2.nc"
    assert main(["sample", str(model), "--out", str(out2), "--processes", "2", "--no-progress"]) == 0
    np.testing.assert_array_equal(az.from_netcdf(str(out2)).posterior["k_d"].values, idata.posterior["k_d"].values)


def test_listing_options_and_no_out_writes_nothing(tmp_path, capsys):
    model = _model(tmp_path)
    before = set(tmp_path.iterdir())
    assert main(["sample", str(model), "--iterations", "200", "--chains", "1", "--prior-only-acceptance",
                 "--keep-accepted-only", "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "prior-only-acceptance" in text and "keep-accepted-only: accepted states kept per chain" in text
    assert "(no file written; --out RUN.nc saves the run)" in text
    assert set(tmp_path.iterdir()) == before


@pytest.mark.parametrize("extra,msg", [
    (["--burn", "1.0"], "--burn 1: must be a fraction in [0, 1)"),
    (["--chains", "0"], "--chains 0: must be >= 1"),
    (["--iterations", "-5"], "--iterations -5: must be >= 1"),
    (["--bins", "0"], "--bins 0: must be >= 1"),
    (["--seed", "-1"], "--seed -1: must be >= 0"),
    (["--out", "nodir/run.nc"], "--out nodir/run.nc: folder nodir does not exist"),
    (["--draws", "100"], "--draws applies to the PyMC samplers"),
    (["--sampler", "nuts", "--adapt"], "--adapt applies to --sampler mh only"),
    (["--sampler", "nuts", "--iterations", "10"], "--iterations applies to --sampler mh"),
    (["--adapt", "--burn", "0"], "adapt needs a burn-in"),
])
def test_user_errors_exit_2_one_line(tmp_path, capsys, monkeypatch, extra, msg):
    monkeypatch.chdir(tmp_path)
    model = _model(tmp_path)
    assert main(["sample", str(model), "--no-progress", *extra]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tmd-bayes sample: error: ") and msg in err and err.count("\n") == 1, err


def test_initial_point_outside_support_names_the_file(tmp_path, capsys):
    model = _model(tmp_path, m0=-0.01)
    assert main(["sample", str(model), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"{model}: [sampler] initial" in err and "outside the prior's support" in err


def test_pymc_sampler_missing_is_a_clear_error(tmp_path, capsys, monkeypatch):
    model = _model(tmp_path)
    monkeypatch.setitem(sys.modules, "tmd_bayes.inference.pymc_run", None)  # import fails as if not built
    assert main(["sample", str(model), "--sampler", "nuts", "--no-progress"]) == 2
    assert "--sampler nuts: the PyMC samplers are not installed in this build" in capsys.readouterr().err


def test_convergence_warning_thresholds():
    import pandas as pd

    from tmd_bayes.commands.sample import convergence_warning

    ok = pd.DataFrame({"r_hat": [1.0, 1.005], "ess_bulk": [500.0, 2000.0]})
    assert convergence_warning(ok) == ""
    assert "R-hat up to 1.020" in convergence_warning(ok.assign(r_hat=[1.0, 1.02]))
    assert "bulk ESS down to 399" in convergence_warning(ok.assign(ess_bulk=[399.0, 900.0]))


def test_init_points_paper_prior_dispersed(tmp_path):
    """--init: paper = every chain at [sampler] initial; prior / dispersed = one seeded start per chain with a
    finite likelihood, the same for the same seed; dispersed puts the chains in different strata of each
    marginal prior."""
    from tmd_bayes.config import load_model
    from tmd_bayes.inference.likelihood import Likelihood
    from tmd_bayes.inference.mh import initial_points
    from tmd_bayes.inference.priors import JointPrior

    m = load_model(_model(tmp_path))
    L, prior = Likelihood.from_model(m), JointPrior.from_config(m.priors)
    paper = initial_points("paper", prior, L.evaluate, m.sampler.initial, 11, 3)
    np.testing.assert_array_equal(paper, np.tile(m.sampler.initial, (3, 1)))
    for init in ("prior", "dispersed"):
        pts = initial_points(init, prior, L.evaluate, m.sampler.initial, 11, 4)
        assert pts.shape == (4, 3) and len({tuple(r) for r in pts}) == 4
        for th in pts:
            assert np.isfinite(prior.logpdf(th)) and L.evaluate(th)[1] == 0
        np.testing.assert_array_equal(pts, initial_points(init, prior, L.evaluate, m.sampler.initial, 11, 4))
        assert not np.array_equal(pts, initial_points(init, prior, L.evaluate, m.sampler.initial, 12, 4))
    pts = initial_points("dispersed", prior, L.evaluate, m.sampler.initial, 11, 4)
    for j, name in enumerate(prior.names):  # one chain in each quarter of every marginal
        u = prior.priors[name].to_scipy().cdf(pts[:, j])
        assert sorted(np.floor(4 * u).astype(int)) == [0, 1, 2, 3], (name, u)


def test_sample_default_dispersed_with_two_chains_reproducible_whatever_processes(tmp_path, capsys):
    model = _model(tmp_path)
    runs = {}
    for procs in ("1", "2"):
        out = tmp_path / f"run{procs}.nc"
        assert main(["sample", str(model), "--out", str(out), "--processes", procs, "--no-progress"]) == 0
        runs[procs] = az.from_netcdf(str(out))
    text = capsys.readouterr().out
    assert "start (--init dispersed): spread over the prior" in text
    a, b = runs["1"], runs["2"]
    assert a.posterior.attrs["init"] == "dispersed" and len(a.posterior.attrs["initial"]) == 6
    for v in ("m_d", "k_d", "c_d"):
        np.testing.assert_array_equal(a.posterior[v].values, b.posterior[v].values)
    start = np.asarray(a.posterior.attrs["initial"]).reshape(2, 3)
    assert not np.array_equal(start[0], start[1])
    out = tmp_path / "paper.nc"
    assert main(["sample", str(model), "--out", str(out), "--processes", "1", "--no-progress", "--init", "paper"]) == 0
    p = az.from_netcdf(str(out)).posterior
    assert p.attrs["init"] == "paper" and list(p.attrs["initial"]) == [0.03, 3.0, 0.12]
    assert not np.array_equal(p["k_d"].values, a.posterior["k_d"].values)


def test_init_values_fit_the_sampler(tmp_path, capsys):
    """MH starts (paper, prior, dispersed) for mh; PyMC's initialisations for nuts (issue 25); nothing else."""
    model = _model(tmp_path)
    assert main(["sample", str(model), "--sampler", "nuts", "--init", "prior", "--no-progress"]) == 2
    assert "--init prior: an MH start; NUTS takes --init auto, adapt_diag" in capsys.readouterr().err
    assert main(["sample", str(model), "--sampler", "demetropolisz", "--init", "prior", "--no-progress"]) == 2
    assert "--init applies to --sampler mh only" in capsys.readouterr().err
