"""Run files: netCDF round trip through arviz.from_netcdf, attrs, truncation, bad files."""

import arviz as az
import numpy as np
import pytest

from tmd_bayes.errors import UsageError
from tmd_bayes.inference.mh import MHSettings, run_chain
from tmd_bayes.inference.priors import paper_priors
from tmd_bayes.inference.runfile import clean_attrs, load_run, save_run, to_inference_data


def _ll(t):
    return -float(np.sum((t - np.array([0.04, 3.0, 0.2])) ** 2 / np.array([0.01, 0.5, 0.05]) ** 2)), 0


@pytest.fixture(scope="module")
def chains():
    s = MHSettings(iterations=1_500, burn=0.2, step=(0.005, 0.2, 0.02))
    return [run_chain(_ll, paper_priors(), (0.03, 3.0, 0.12), s, np.random.default_rng(k)) for k in range(2)]


def test_netcdf_round_trip_same_values_and_attrs(tmp_path, chains):
    attrs = {"sampler": "mh", "seed": 3, "model_toml": "[building]\nfloors = 10\n", "step": [0.005, 0.2, 0.02],
             "adapt": False, "extra": None, "settings": {"a": 1}}
    idata = to_inference_data(chains, attrs)
    path = save_run(idata, tmp_path / "run.nc")
    assert not list(tmp_path.glob(".run.nc.*"))  # no temp file left behind
    back = az.from_netcdf(str(path))
    for v in ("m_d", "k_d", "c_d"):
        np.testing.assert_array_equal(back.posterior[v].values, idata.posterior[v].values)
        assert back.posterior[v].attrs["units"] == idata.posterior[v].attrs["units"]
    for v in ("accepted", "lp_data", "log_prior", "lp", "status"):
        np.testing.assert_array_equal(back.sample_stats[v].values, idata.sample_stats[v].values)
    assert back.sample_stats["status"].dtype == np.int8
    a = back.posterior.attrs
    assert a["sampler"] == "mh" and a["seed"] == 3 and a["model_toml"] == attrs["model_toml"]
    np.testing.assert_array_equal(a["step"], [0.005, 0.2, 0.02])
    assert a["adapt"] == 0 and a["extra"] == "" and a["settings"] == '{"a": 1}'
    assert list(a["draws_per_chain"]) == [1200, 1200] and a["draws_common"] == 1200
    assert back.sample_stats.attrs["seed"] == 3
    loaded = load_run(path)
    np.testing.assert_array_equal(loaded.posterior["k_d"].values, idata.posterior["k_d"].values)


def test_chains_of_different_lengths_truncated_and_recorded(chains):
    short = type(chains[0])(chains[0].draws[:700], chains[0].accepted[:700], chains[0].log_likelihood[:700],
                            chains[0].log_prior[:700], chains[0].status[:700], chains[0].state, chains[0].settings)
    idata = to_inference_data([short, chains[1]], {})
    assert idata.posterior["m_d"].shape == (2, 700)
    assert list(idata.posterior.attrs["draws_per_chain"]) == [700, 1200]
    np.testing.assert_array_equal(idata.posterior["c_d"].values[1], chains[1].draws[:700, 2])
    empty = type(short)(short.draws[:0], short.accepted[:0], short.log_likelihood[:0], short.log_prior[:0],
                        short.status[:0], short.state, short.settings)
    with pytest.raises(ValueError, match="kept no draws"):
        to_inference_data([empty, chains[1]], {})


def test_load_run_rejects_missing_and_non_netcdf(tmp_path):
    with pytest.raises(UsageError, match=r"nope\.nc: not a netCDF run file \(no such file\)"):
        load_run(tmp_path / "nope.nc")
    bad = tmp_path / "bad.nc"
    bad.write_text("time,acc\n0,0\n")
    with pytest.raises(UsageError, match=r"bad\.nc: not a netCDF run file$"):
        load_run(bad)
    trunc = tmp_path / "trunc.nc"
    trunc.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 40)
    with pytest.raises(UsageError, match=r"trunc\.nc: not a netCDF run file"):
        load_run(trunc)


def test_clean_attrs_types():
    a = clean_attrs({"b": True, "n": None, "l": [1, 2], "f": (0.5, 1.5), "s": ["x", "y"], "d": {"k": 1},
                     "np": np.float32(1.5), "i": np.int64(3)})
    assert a["b"] == 1 and a["n"] == "" and a["s"] == "x; y" and a["d"] == '{"k": 1}'
    assert a["l"].dtype == np.int64 and a["f"].dtype == float
    assert type(a["np"]) is float and type(a["i"]) is int


def test_per_draw_totals_are_not_mistaken_for_pointwise_log_likelihood(tmp_path, chains):
    """ArviZ reads sample_stats.log_likelihood / a log_likelihood group as pointwise values; a per-draw total
    there makes az.loo report one observation with a bad Pareto k. The total is lp_data, and ArviZ says plainly
    that the run has no pointwise values."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", PendingDeprecationWarning)  # ArviZ's "log_likelihood in sample_stats"
        idata = to_inference_data(chains, {"sampler": "mh"})
    ss = idata.sample_stats
    assert "log_likelihood" not in ss and "log_likelihood" not in idata.groups()
    np.testing.assert_array_equal(ss["lp_data"].values[0], chains[0].log_likelihood)
    np.testing.assert_allclose(ss["lp"], ss["lp_data"] + ss["log_prior"])
    back = load_run(save_run(idata, tmp_path / "run.nc"))
    with pytest.raises(TypeError, match="log likelihood not found"):
        az.loo(back)


def test_old_run_files_with_sample_stats_log_likelihood_are_read(tmp_path, chains):
    """A run file written before the rename: its sample_stats.log_likelihood is read as lp_data."""
    import warnings

    new = to_inference_data(chains, {"sampler": "mh"})
    ss = new.sample_stats.rename_vars({"lp_data": "log_likelihood"})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PendingDeprecationWarning)
        old = az.InferenceData(posterior=new.posterior, sample_stats=ss)
    path = tmp_path / "old.nc"
    old.to_netcdf(str(path), engine="h5netcdf")
    back = load_run(path)
    assert "log_likelihood" not in back.sample_stats
    np.testing.assert_array_equal(back.sample_stats["lp_data"].values, new.sample_stats["lp_data"].values)
