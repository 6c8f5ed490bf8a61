"""A placed damper over a record suite (tmd_bayes.inference.placement.SuitePlacementLikelihood): the floor posterior
is the normalised product over the records of each record's likelihood on that floor."""

import dataclasses
import math

import arviz as az
import numpy as np
import pytest

from tmd_bayes.cli import main
from tmd_bayes.config import load_model
from tmd_bayes.design.baselines import classical_tmd, first_mode
from tmd_bayes.inference.multi import MultiSuiteLikelihood
from tmd_bayes.inference.placement import SuitePlacementLikelihood, floor_posterior, run_placement_chain
from tmd_bayes.inference.priors import JointPrior
from tmd_bayes.inference.suite import POINTWISE_VAR
from tmd_bayes.physics.records import GroundMotion
from tmd_bayes.physics.structure import MEGA, TMD
from tmd_bayes.physics.suites import RecordSuite

from test_multi_suite import B6, _dense_ll, _suite_two
from test_placement import _Flat

FLOORS = tuple(range(1, B6.n_floors + 1))


def _narrow_band(seed=3):
    """Three records near the first natural frequency (0.97, 1, 1.03 of it), at different steps and lengths, with
    a little noise: the first mode dominates, and it is largest at the top."""
    f1 = first_mode(B6).omega / (2 * math.pi)
    rng = np.random.default_rng(seed)
    out = []
    for i, (dt, n, r) in enumerate(zip((0.01, 0.02, 0.005), (800, 400, 1600), (0.97, 1.0, 1.03))):
        t = np.arange(n) * dt
        a = np.sin(2 * math.pi * r * f1 * t) * np.minimum(1.0, t) + 0.05 * rng.standard_normal(n)
        out.append(GroundMotion(3.0 * a, dt, f"nb{i}"))
    return RecordSuite("narrow", tuple(out))


def _tuned(frac=0.01):
    """Den Hartog's damper of ``frac`` of the building's mass, tuned at the top floor (m_d, k_d MN/m, c_d MN s/m)."""
    dh = classical_tmd(B6, frac * B6.total_mass, "den_hartog", B6.n_floors)
    return np.array([frac, dh.stiffness / MEGA, dh.damping / MEGA])


def _exact_floor_posterior(suite, theta, sigma, aggregate):
    """p(f | θ) ∝ Π_r L_r(θ, f)^w_r from each record's reference RK4 loop on independently assembled matrices
    (w_r = 1, or 1 / J0_r with J0_r each record's no-damper misfit): (log-likelihood per floor, p)."""
    j0 = np.array([-_dense_ll(B6, [], r, sigma) for r in suite])
    w = np.ones(len(suite)) if aggregate == "sum" else 1.0 / j0
    ll = np.array([sum(wi * _dense_ll(B6, [TMD(theta[0] * B6.total_mass, theta[1] * MEGA, theta[2] * MEGA, f)], r,
                                      sigma) for wi, r in zip(w, suite)) for f in FLOORS])
    p = np.exp(ll - ll.max())
    return ll, p / p.sum()


@pytest.mark.parametrize("aggregate,sigma", [("normalized", 0.05), ("sum", 0.05)])
def test_suite_placement_likelihood_is_the_product_of_the_records_likelihoods_on_each_floor(aggregate, sigma):
    suite = _narrow_band()
    theta = _tuned()
    lk = SuitePlacementLikelihood(B6, suite, sigma, 1, 1, None, aggregate=aggregate, threads=1)
    ll, _ = _exact_floor_posterior(suite, theta, sigma, aggregate)
    got = np.array([lk.evaluate(theta, (f,))[0] for f in FLOORS])
    np.testing.assert_allclose(got, ll, rtol=1e-9)
    # one no-damper misfit per record, shared by every floor's likelihood
    if aggregate == "normalized":
        j0 = [lk.model((f,)).no_tmd_misfit for f in FLOORS]
        assert all(x is j0[0] for x in j0)


def test_floor_moves_over_a_suite_sample_the_exact_floor_posterior_at_fixed_theta():
    """Floor moves only, θ fixed: the chain's floor frequencies are the normalised product of the per-record
    likelihoods (exhaustive enumeration over the six floors); the posterior is spread (the test means something)
    and, the first mode dominating and largest at the top, puts the damper on the top floor."""
    suite = _narrow_band()
    theta = _tuned()
    lk = SuitePlacementLikelihood(B6, suite, 0.05, 1, 1, None, aggregate="normalized", threads=1)
    _, p = _exact_floor_posterior(suite, theta, 0.05, "normalized")
    assert p.min() > 0.03 and int(np.argmax(p)) == len(FLOORS) - 1, p
    ch = run_placement_chain(lk, _Flat(), theta, (3,), [FLOORS], np.zeros(3), 20000, 0.0, 1,
                             np.random.default_rng(2), move_theta=False)
    got = floor_posterior(ch.floors[:, 0], FLOORS)
    for f, pf in zip(FLOORS, p):  # within four Monte Carlo standard errors of each floor's indicator
        ind = (ch.floors[:, 0] == f).astype(float)
        se = float(np.std(ind) / math.sqrt(az.ess(ind)))
        assert abs(got[f] - pf) < 4 * se + 1e-3, (f, got[f], pf, se)
    assert max(got, key=got.get) == FLOORS[-1]


def test_placement_posterior_over_a_suite_puts_the_damper_on_the_top_floor():
    """θ sampled too (the mixed MH), the chain started on floor 3: under narrow-band records at the first mode
    (the records' misfits summed) the posterior puts the damper on the top floor."""
    suite = _narrow_band()
    lk = SuitePlacementLikelihood(B6, suite, 0.2, 1, 1, None, aggregate="sum", threads=1)
    th0 = _tuned(0.02)
    prior = JointPrior.from_config({"m_d": {"family": "truncnormal", "mu": 0.02, "sd": 0.003},
                                    "k_d": {"family": "truncnormal", "mu": float(th0[1]), "sd": 1.0},
                                    "c_d": {"family": "truncnormal", "mu": float(th0[2]), "sd": 0.1}})
    ch = run_placement_chain(lk, prior, th0, (3,), [FLOORS], np.array([0.001, 0.1, 0.01]), 6000, 0.3, 1,
                             np.random.default_rng(5))
    post = floor_posterior(ch.floors[:, 0], FLOORS)
    assert max(post, key=post.get) == 6 and post[6] > 0.9, post
    assert ch.rate_floor > 0 and ch.rate_theta > 0.05 and ch.floors[0, 0] == 6  # left floor 3 in the burn-in


def test_sample_command_places_a_damper_over_a_suite(tmp_path, capsys):
    """Two dampers over a (two-record) suite, one of them placed on floor 1, 2 or 3: the hand-written MH runs,
    the floor posterior is printed, and the run file's per-record log-likelihood of each draw is that draw's θ on
    its own floors (summed over the records: the sampler's lp_data; the suite likelihood of those floors)."""
    p = _suite_two(tmp_path)
    p.write_text(p.read_text().replace("[dampers.low]\nfloor = 2\n", "[dampers.low]\nfloor = 2\nfloors = [1, 2, 3]\n"))
    out = tmp_path / "run.nc"
    assert main(["sample", str(p), "--iterations", "400", "--no-progress", "--processes", "1", "--out",
                 str(out)]) == 0
    text = capsys.readouterr().out
    assert "damper low on one of floors 1, 2, 3" in text and "floor posterior of damper low" in text
    assert "(a placed damper on its most probable floor) over the 2 records of" in text
    idata = az.from_netcdf(out)
    post = idata.posterior
    floors = post["floor_low"].values
    assert set(np.unique(floors)) == {1, 2, 3}  # the chains visit every floor
    names = ["v_1", "k_d_top", "c_d_top", "k_d_low", "c_d_low"]
    terms = idata.log_likelihood[POINTWISE_VAR].values
    np.testing.assert_allclose(terms.sum(axis=-1), idata.sample_stats["lp_data"].values, rtol=1e-12)
    model = load_model(p, dampers_ok=True)
    for f in (1, 2, 3):
        c, d = map(int, np.argwhere(floors == f)[0])
        th = np.array([post[n].values[c, d] for n in names])
        like = dataclasses.replace(MultiSuiteLikelihood.from_model(model, threads=1), floors=(4, f))
        pw, st = like.pointwise(th)
        np.testing.assert_allclose(terms[c, d], pw, rtol=1e-12)
        like.close()
    assert int(post.attrs["suite_records"]) == 2 and post.attrs["sampler"] == "mh-placement"
    assert (tmp_path / "run.floors.png").read_bytes()[:4] == b"\x89PNG"


def test_a_placement_run_over_a_suite_resumes_bit_identical(tmp_path, capsys):
    """SIGTERM to this process while a placement run over a suite checkpoints every 256 iterations: resumed, it
    is the uninterrupted run of the same seed bit for bit (the floors and the per-record log-likelihood too)."""
    from test_multi_resume import _same
    from test_resume import sigterm_at_first_checkpoint

    p = _suite_two(tmp_path)
    p.write_text(p.read_text().replace("[dampers.low]\nfloor = 2\n", "[dampers.low]\nfloor = 2\nfloors = [1, 2, 3]\n")
                 .replace("iterations = 200", "iterations = 3000"))
    assert load_model(p, dampers_ok=True).sampler.iterations == 3000
    run = tmp_path / "run.nc"

    rc = sigterm_at_first_checkpoint(run, ["sample", str(p), "--out", str(run), "--processes", "1", "--no-progress",
                                           "--checkpoint-every", "256", "--checkpoint-seconds", "0"])
    assert rc == 143, capsys.readouterr().err
    final, full = tmp_path / "final.nc", tmp_path / "full.nc"
    assert main(["sample", "--resume", str(run), "--out", str(final), "--processes", "2", "--no-progress"]) == 0
    assert main(["sample", str(p), "--out", str(full), "--no-progress", "--processes", "1"]) == 0
    capsys.readouterr()
    a, b = az.from_netcdf(str(final)), az.from_netcdf(str(full))
    _same(a, b)
    np.testing.assert_array_equal(a.log_likelihood[POINTWISE_VAR].values, b.log_likelihood[POINTWISE_VAR].values)
    assert int(a.posterior.attrs["resumed"]) == 1 and "floor_low" in a.posterior
