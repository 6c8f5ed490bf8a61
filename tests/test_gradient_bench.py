"""The gradient's bench lines: the competing load it starts and stops (the line that uses it runs in
``tmd-bayes bench`` by default), NUTS's mass-matrix option, and (slow) the NUTS-against-MH lines on the small
model."""

import time

import numpy as np
import pytest

from small_model import START_AND_STEPS, small_model_text, write_small_model


def test_competing_load_starts_and_stops_real_processes():
    from tmd_bayes.workflows.gradient_bench import competing_load

    with competing_load(2, max_s=60.0) as load:
        procs = list(load.procs)
        assert len(procs) == 2 and all(p.poll() is None for p in procs)  # running, busy
    assert all(p.poll() is not None for p in procs)  # killed and reaped on exit
    # bounded: a load process ends by itself after max_s even if nobody stops it
    with competing_load(1, max_s=0.3) as load:
        p = load.procs[0]
        t0 = time.monotonic()
        while p.poll() is None and time.monotonic() - t0 < 20:
            time.sleep(0.05)
        assert p.poll() == 0


def test_unknown_nuts_metric_is_a_usage_error(tmp_path):
    from tmd_bayes.config import load_model
    from tmd_bayes.errors import UsageError
    from tmd_bayes.inference.pymc_run import sample_pymc

    model = load_model(write_small_model(tmp_path, small_model_text("iterations = 300\n" + START_AND_STEPS)))
    with pytest.raises(UsageError, match="metric 'dense': unknown"):
        sample_pymc(model, metric="dense", chains=1, draws=5, tune=5)


@pytest.mark.slow
def test_bench_nuts_lines_on_the_small_model(tmp_path, capsys):
    from tmd_bayes.cli import main

    path = write_small_model(tmp_path, small_model_text("iterations = 2000\nchains = 2\nseed = 3\n" + START_AND_STEPS))
    assert main(["bench", str(path), "--repeats", "1", "--iterations", "0", "--batch", "10", "--heights", "none",
                 "--batch-sizes", "none", "--suite", "none", "--gradient-heights", "none", "--nuts-draws", "60", "--no-load"]) == 0
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if ln.startswith("NUTS against adapted MH"))
    assert "nuts " in line and "mh-adapt " in line and "full mass matrix" in line and "per CPU second" in line
    ess = [float(x.split(" ESS in")[0].rsplit(" ", 1)[1].replace(",", "")) for x in line.split("; mh-adapt")]
    assert all(np.isfinite(e) and e > 0 for e in ess)
    assert "target NUTS ≥ 100 ESS/s:" in out and "NUTS under load" not in out  # --no-load
