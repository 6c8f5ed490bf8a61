"""The damper's floor as a discrete parameter (tmd_bayes.inference.placement)."""

import numpy as np
import pytest

from tmd_bayes.cli import main
from tmd_bayes.config import ConfigError, load_model_text
from tmd_bayes.inference.placement import PlacementLikelihood, floor_posterior, run_placement_chain
from tmd_bayes.inference.priors import JointPrior
from tmd_bayes.physics.records import GroundMotion
from tmd_bayes.physics.structure import Building

from test_multi import BASE
from test_multi_inference import PRIORS


class _Flat:
    def logpdf(self, theta):
        return 0.0 if np.all(np.asarray(theta) > 0) else -np.inf


def test_floor_moves_sample_the_exact_floor_posterior_at_fixed_theta(elcentro):
    b = Building.uniform(5, 360e3, 650e6, 6.2e6)
    rec = elcentro.segment(6.0)
    lk = PlacementLikelihood(b, rec, 0.25, 1)
    theta = np.array([0.03, 7.0, 0.3])
    ll = np.array([lk.evaluate(theta, (f,))[0] for f in range(1, 6)])
    p = np.exp(ll - ll.max())
    p /= p.sum()
    assert p.min() > 0.02  # a spread posterior: every floor is visited
    ch = run_placement_chain(lk, _Flat(), theta, (3,), [tuple(range(1, 6))], np.zeros(3), 12000, 0.0, 1,
                             np.random.default_rng(1), move_theta=False)
    got = floor_posterior(ch.floors[:, 0], range(1, 6))
    # independent-proposal chain on 5 states: tolerance a few Monte Carlo standard errors
    np.testing.assert_allclose([got[f] for f in range(1, 6)], p, atol=0.025)


def test_placement_posterior_puts_the_damper_on_the_top_floor_in_a_known_case():
    # first mode dominant, largest at the top; a narrow-band record at the first natural frequency
    b = Building.paper()
    w1 = 2 * np.pi / 0.989
    dt = 0.02
    t = np.arange(0, 30, dt)
    rec = GroundMotion(0.5 * np.sin(w1 * t) * np.minimum(1.0, t / 5.0), dt, "sine at the first mode")
    lk = PlacementLikelihood(b, rec, 0.05, 1)
    prior = JointPrior.from_config({"m_d": {"family": "truncnormal", "mu": 0.03, "sd": 0.005},
                                    "k_d": {"family": "truncnormal", "mu": 4.0, "sd": 1.5},
                                    "c_d": {"family": "truncnormal", "mu": 0.2, "sd": 0.1}})
    ch = run_placement_chain(lk, prior, np.array([0.03, 4.0, 0.2]), (4,), [tuple(range(1, 11))],
                             np.array([0.002, 0.1, 0.02]), 8000, 0.5, 1, np.random.default_rng(7))
    post = floor_posterior(ch.floors[:, 0], range(1, 11))
    # the top floors move almost alike in the first mode: the posterior favours the top, with the next floors behind
    assert max(post, key=post.get) == 10 and post[10] > 0.5 and post[10] > 2 * post[9], post
    assert post[10] + post[9] + post[8] > 0.95 and sum(post[f] for f in range(1, 6)) == 0.0, post
    assert ch.rate_floor > 0 and ch.rate_theta > 0.01


PLACED = BASE + """
[dampers.top]
floors = {floors}
{floor}
initial = {{ m_d = 0.03, k_d = 3.7, c_d = 0.2 }}
step = {{ m_d = 0.002, k_d = 0.1, c_d = 0.02 }}
""" + PRIORS.split("[sampler]")[0] + """
[sampler]
iterations = 400
burn = 0.25
chains = 2
seed = 11
"""


@pytest.mark.parametrize("floors,floor,msg", [("[3, 11]", "", "floor 11: no such floor"),
                                              ("[3, 3]", "", "a floor appears twice"),
                                              ("[3, 4]", "floor = 5", "not among the candidate floors [3, 4]"),
                                              ("'top'", "", "expected a list of floor numbers")])
def test_bad_candidate_floors_are_errors(tmp_path, floors, floor, msg):
    with pytest.raises(ConfigError, match=msg.replace("[", r"\[").replace("]", r"\]")):
        load_model_text(PLACED.format(floors=floors, floor=floor), tmp_path / "m.toml", dampers_ok=True)


@pytest.mark.slow
def test_sample_command_places_the_damper_and_draws_the_bar_chart(tmp_path, capsys):
    p = tmp_path / "m.toml"
    p.write_text(PLACED.format(floors='"all"', floor="floor = 6"))
    m = load_model_text(p.read_text(), p, dampers_ok=True)
    assert m.dampers.placed and m.dampers.dampers[0].candidates == tuple(range(1, 11))
    with pytest.raises(ConfigError, match="places its damper"):
        load_model_text(p.read_text(), p)
    out = tmp_path / "run.nc"
    assert main(["sample", str(p), "--no-progress", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "floor posterior of damper top" in text and "floor  10" in text
    assert text.index("NOT CONVERGED") < text.index("floor posterior")
    png = tmp_path / "run.floors.png"
    assert out.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    import arviz as az

    idata = az.from_netcdf(out)
    fl = idata.posterior["floor_top"].values
    assert fl.shape == (2, 300) and set(np.unique(fl)) <= set(range(1, 11))


class _GaussianFloors:
    """A known joint posterior: floors f (two dampers on 1..3) with log-weights w[f1] + w[f2], and θ | f a
    correlated Gaussian (correlation 0.98) whose mean moves with the floors."""

    w = {1: 0.0, 2: 0.7, 3: 1.2}
    cov = np.array([[1.0, 0.98 * 0.5], [0.98 * 0.5, 0.25]])

    def mean(self, floors):
        return np.array([0.1 * floors[0], -0.05 * floors[1]])

    def evaluate(self, theta, floors):
        r = np.asarray(theta) - self.mean(floors)
        q = float(r @ np.linalg.solve(self.cov, r))
        return self.w[floors[0]] + self.w[floors[1]] - 0.5 * q, 0


class _Everywhere:
    def logpdf(self, theta):
        return 0.0


def test_the_adapted_theta_move_samples_the_known_posterior():
    lk = _GaussianFloors()
    args = (lk, _Everywhere(), np.array([3.0, 3.0]), (1, 1), [(1, 2, 3), (1, 2, 3)], np.array([0.5, 0.5]))
    ch = run_placement_chain(*args, 40000, 0.25, 1, np.random.default_rng(3), floor_move=0.3, adapt=True)
    fixed = run_placement_chain(*args, 10000, 0.25, 1, np.random.default_rng(3), floor_move=0.3)
    p = np.exp(np.array(list(lk.w.values())))
    p /= p.sum()
    for i in (0, 1):  # each floor's marginal: the normalised weights (θ | f integrates to the same constant)
        got = floor_posterior(ch.floors[:, i], (1, 2, 3))
        np.testing.assert_allclose([got[f] for f in (1, 2, 3)], p, atol=0.03)
    mean = np.mean([lk.mean(f) for f in ch.floors], axis=0)
    np.testing.assert_allclose(ch.draws.mean(axis=0), mean, atol=0.1)
    # the draws' covariance: the Gaussian's plus the spread of its mean over the floors
    want = lk.cov + np.cov(np.array([lk.mean(f) for f in ch.floors]).T)
    np.testing.assert_allclose(np.cov(ch.draws.T), want, atol=0.08)
    # the adapted move follows the correlation: the kept draws jump further than with the fixed steps
    jump = [float(np.mean(np.sum(np.diff(c.draws, axis=0) ** 2, axis=1))) for c in (ch, fixed)]
    assert jump[0] > 1.5 * jump[1], jump


def test_adapt_needs_a_burn_in():
    with pytest.raises(ValueError, match="adapt needs a burn-in"):
        run_placement_chain(_GaussianFloors(), _Everywhere(), np.zeros(2), (1, 1), [(1, 2, 3)] * 2, np.ones(2), 100,
                            0.0, 1, np.random.default_rng(0), adapt=True)
