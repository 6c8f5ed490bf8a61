"""3-D mode-bin pick (Fig. 10) and point summaries."""

import numpy as np
import pytest

from tmd_bayes.inference.modebin import mode_bin, point_summaries
from tmd_bayes.inference.runfile import to_inference_data

SEED = 20240611


class _Chain:
    def __init__(self, draws, lp):
        n = draws.shape[0]
        self.draws, self.log_likelihood, self.log_prior = draws, lp, np.zeros(n)
        self.accepted, self.status = np.ones(n, bool), np.zeros(n, np.int8)


def _skewed_3d(rng, n):
    """A known 3-D density whose mode is NOT its mean: independent gamma(2, 1) shifted, mode at shift + 1."""
    shift = np.array([0.04, 2.5, 0.2])
    scale = np.array([0.01, 0.3, 0.05])
    x = shift + scale * rng.gamma(2.0, 1.0, size=(n, 3))
    return x, shift + scale * 1.0, shift + scale * 2.0


def test_mode_bin_finds_known_3d_mode_within_one_bin_width():
    rng = np.random.default_rng(SEED)
    x, mode, mean = _skewed_3d(rng, 400_000)
    mb = mode_bin(x, bins=20)
    assert mb.counts.shape == (20, 20, 20) and mb.counts.sum() == x.shape[0]
    assert mb.count == mb.counts.max() == mb.counts[mb.index]
    assert np.all(np.abs(mb.center - mode) <= mb.widths), (mb.center, mode, mb.widths)
    # and it is not the mean (the test can tell them apart)
    assert np.any(np.abs(mb.center - mean) > mb.widths)
    lo = np.array([e[i] for e, i in zip(mb.edges, mb.index)])
    np.testing.assert_allclose(mb.center, lo + mb.widths / 2)


def test_mode_bin_ties_lowest_flat_index_and_bins_per_axis():
    # two clusters of equal size: the first in C order (smaller m_d) wins, whatever the draw order
    a = np.tile([[0.0, 0.0, 0.0]], (5, 1))
    b = np.tile([[1.0, 1.0, 1.0]], (5, 1))
    for x in (np.vstack([a, b]), np.vstack([b, a])):
        mb = mode_bin(x, bins=2)
        assert mb.index == (0, 0, 0) and mb.count == 5
    mb = mode_bin(np.vstack([a, b]), bins=(2, 3, 4))
    assert mb.counts.shape == (2, 3, 4)
    with pytest.raises(ValueError, match="bins"):
        mode_bin(a, bins=0)
    with pytest.raises(ValueError, match="non-empty"):
        mode_bin(np.empty((0, 3)))


def test_point_summaries_from_inference_data():
    rng = np.random.default_rng(SEED)
    x, mode, mean = _skewed_3d(rng, 40_000)
    lp = -np.sum((x - mode) ** 2 / np.array([0.01, 0.3, 0.05]) ** 2, axis=1)
    lp[1234] = 10.0  # the highest-posterior draw
    chains = [_Chain(x[:20_000], lp[:20_000]), _Chain(x[20_000:], lp[20_000:])]
    idata = to_inference_data(chains, {"sampler": "test"})
    ps = point_summaries(idata, bins=15)
    np.testing.assert_allclose(ps.mean, x.mean(0))
    np.testing.assert_array_equal(ps.max_lp, x[1234])
    assert ps.max_lp_value == 10.0
    assert ps.hdi.shape == (3, 2) and np.all(ps.hdi[:, 0] < ps.mean) and np.all(ps.mean < ps.hdi[:, 1])
    # 94 % HDI of gamma(2,1): about 94 % of the draws inside
    inside = np.mean((x >= ps.hdi[:, 0]) & (x <= ps.hdi[:, 1]), axis=0)
    np.testing.assert_allclose(inside, 0.94, atol=0.01)
    np.testing.assert_array_equal(ps.mode.center, mode_bin(x, bins=15).center)
    assert [r[0] for r in ps.rows()] == ["mean", "hdi 3%", "hdi 97%", "max lp draw", "mode bin"]
