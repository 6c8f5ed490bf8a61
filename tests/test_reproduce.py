"""``tmd-bayes reproduce --quick`` (issue 5): the whole pipeline runs and writes one complete report."""

from __future__ import annotations

import io
from pathlib import Path
import re
import struct
import warnings

import numpy as np
import pandas as pd
import pytest

with warnings.catch_warnings():
    warnings.simplefilter("ignore", FutureWarning)
    import arviz as az

from tmd_bayes.workflows import reproduce as rp
from tmd_bayes.cli import main
from tmd_bayes.config import load_model
from tmd_bayes.fileio import REPORT_MARKER
from tmd_bayes.physics.records import G

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    """One ``reproduce --quick`` run (the heaviest test of the suite: a few tens of seconds)."""
    d = tmp_path_factory.mktemp("repro")
    out, runs = d / "paper", d / "runs"
    rc = main(["reproduce", "--quick", "--out", str(out), "--runs", str(runs), "--no-progress", "--dpi", "50"])
    assert rc == 0
    return d, out, runs


def test_quick_writes_the_report(quick):
    d, out, runs = quick
    index = out / "index.html"
    text = index.read_text(encoding="utf-8")
    imgs = re.findall(r'<img src="([^"]+)"', text)
    # two-mass + building (time histories, envelopes) + 7 figures per sampler run (MH, adapted MH, listing,
    # and PyMC when installed)
    prefixes = ("mh_", "adapt_", "listing_") + (("pymc_",) if "PyMC run: not available" not in text else ())
    # + the work-precision diagram (section 8)
    assert len(imgs) == 3 + 7 * len(prefixes) + 1
    assert "building_envelopes.png" in imgs and all(f"{p}envelopes.png" in imgs for p in prefixes)
    assert text.count("peak stroke [m]") == 1 + len(prefixes)  # the building section and every run
    for src in imgs:
        data = (out / src).read_bytes()
        assert data[:8] == PNG_SIGNATURE and data[12:16] == b"IHDR", src
        w, h = struct.unpack(">II", data[16:24])
        assert w > 100 and h > 100 and len(data) > 2000, src
    listed = set(imgs) | {"index.html", "results.csv", "work_precision.csv", REPORT_MARKER}
    for prefix in prefixes:
        listed |= {f"{prefix}summary.csv", f"{prefix}designs.csv"}
    assert {p.name for p in out.iterdir()} == listed
    assert sorted(p.name for p in d.iterdir()) == ["paper", "runs"]  # no temporary folder left behind
    from tmd_bayes.report.html import REPO_ROOT

    for absolute in (str(REPO_ROOT), str(d), "/tmp/"):  # no absolute path of this machine in the report
        assert absolute not in text, absolute
    # the paper's published values are set beside ours, with the explanations
    for needle in ("0.0453", "2.7758", "0.2124", "--quick scale", "Overview", "odeint", "literature TMD",
                   "likely explanation", "prior-only acceptance", "samples the prior", "94 % HDI",
                   "with the g values read as m/s^2", "Findings in plain words",
                   "8. Integrators compared", "average-acceleration method"):
        assert needle in text, needle


def test_quick_summary_csvs_equal_arviz_on_the_saved_runs(quick):
    _, out, runs = quick
    for name in ("mh", "adapt", "listing"):
        got = pd.read_csv(out / f"{name}_summary.csv", index_col=0)
        ref = az.summary(az.from_netcdf(runs / f"{name}.nc"), var_names=["m_d", "k_d", "c_d"], round_to="none")
        np.testing.assert_allclose(got.to_numpy(), ref.to_numpy(), rtol=1e-12)


def test_quick_mh_stages_keep_the_papers_start(quick, paper_model):
    """reproduce's MH runs start every chain at Table I's initial guess, as the paper does (sample's default
    with several chains is --init dispersed)."""
    _, _, runs = quick
    for name in ("mh", "adapt", "listing"):
        a = az.from_netcdf(runs / f"{name}.nc").posterior.attrs
        assert a["init"] == "paper" and list(a["initial"]) == list(paper_model.sampler.initial)


def test_quick_building_numbers(quick):
    """results.csv holds the building table; the g-as-m/s^2 rows are exactly 1/G of the SI rows."""
    _, out, _ = quick
    res = pd.read_csv(out / "results.csv")
    si = res[res.source == "building"].set_index("design")
    as_g = res[res.source == "building, record in g as m/s^2"].set_index("design")
    assert list(si.index) == ["no TMD", "literature TMD", "paper's optimum"]
    np.testing.assert_allclose(as_g.peak_m.to_numpy() * G, si.peak_m.to_numpy(), rtol=1e-6)
    np.testing.assert_allclose(as_g.misfit_J.to_numpy() * G ** 2, si.misfit_J.to_numpy(), rtol=1e-6)
    assert 0.15 < si.peak_m["no TMD"] < 0.20 and si.peak_m["literature TMD"] < si.peak_m["no TMD"]
    # the grid posterior: the record moves the prior means far less when its g values are read as m/s^2
    prior_mean = np.array([0.0531, 3.729, 0.2029])  # Table I truncated normals (mean of the truncated law)
    prior_sd = np.array([0.0271, 1.46, 0.0939])
    cols = ["m_d", "k_d_MN_per_m", "c_d_MNs_per_m"]
    g_si = res[res.source == "grid"][cols].to_numpy(float)[0]
    g_g = res[res.source == "grid, record in g as m/s^2"][cols].to_numpy(float)[0]
    assert np.all(np.abs(g_g - prior_mean) / prior_sd < 0.1)
    assert np.abs(g_si[1] - prior_mean[1]) / prior_sd[1] > 0.5
    picks = res[res.design == "mode bin"]
    assert set(picks.source) >= {"mh", "adapt", "listing"}


def test_failed_pipeline_leaves_no_half_written_report(tmp_path, monkeypatch):
    out = tmp_path / "paper"
    out.mkdir()
    (out / "index.html").write_text("previous report")

    def boom(*a, **k):
        raise RuntimeError("sampler failed")

    monkeypatch.setattr(rp, "mh_stage", boom)
    model = load_model()
    s = rp.ReproduceSettings.quick_scale(model)
    with pytest.raises(RuntimeError, match="sampler failed"):
        rp.reproduce(model, s, out, progress=False, stream=io.StringIO())
    assert [p.name for p in tmp_path.iterdir()] == ["paper"]
    assert [p.name for p in out.iterdir()] == ["index.html"]  # the previous folder, untouched
    assert (out / "index.html").read_text() == "previous report"


def test_settings_scales():
    model = load_model()
    paper = rp.ReproduceSettings.paper(model)
    assert (paper.iterations, paper.burn, paper.chains, paper.seed) == (100_000, 0.1, 2, model.sampler.seed)
    q = rp.ReproduceSettings.quick_scale(model, seed=7)
    assert q.quick and q.iterations <= 5000 and q.chains >= 2 and q.seed == 7


def test_cli_rejects_bad_options_before_work(tmp_path, capsys):
    (tmp_path / "f").write_text("x")
    assert main(["reproduce", "--quick", "--out", str(tmp_path / "f")]) == 2
    assert "--out" in capsys.readouterr().err
    assert main(["reproduce", "--quick", "--chains", "1", "--out", str(tmp_path / "o")]) == 2
    assert "--chains 1" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="no /proc here")
def test_cli_says_the_outputs_folder_is_not_writable(capsys):
    """--out in a folder nobody can write to (/proc, even for root): the message names that folder, exit 2."""
    assert main(["reproduce", "--quick", "--out", "/proc/nope"]) == 2
    err = capsys.readouterr().err
    assert "--out /proc/nope: the folder it would be written in, /proc, is not writable" in err
    assert "cannot create its lock file" not in err
