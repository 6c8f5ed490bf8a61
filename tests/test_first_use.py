"""What a first-time user meets: no warning that is not theirs to act on, ..."""

import os
import subprocess
import sys
from pathlib import Path

TESTS = Path(__file__).resolve().parent
REPO = TESTS.parent


def _python(script, *args, env=None):
    e = dict(os.environ)
    e.pop("PYTENSOR_FLAGS", None)
    e.update(env or {})
    return subprocess.run([sys.executable, "-W", "always", str(script), *args], capture_output=True, text=True,
                          env=e, cwd=REPO, timeout=300)


def test_pymc_model_compiles_without_the_pytensor_blas_warning():
    """PyTensor warns in five lines that it 'could not link to a BLAS installation' the first time it compiles,
    on every pip install; the model's graph has no matrix product, so the package tells PyTensor there is no
    BLAS to link and the warning is gone. A fresh process, so PyTensor resolves its flags there."""
    r = _python(TESTS / "scripts" / "pytensor_no_blas_warning.py", str(TESTS))
    assert r.returncode == 0, r.stderr
    assert "ldflags ''" in r.stdout
    assert "BLAS" not in r.stderr and "blas" not in r.stderr.lower(), r.stderr


def test_a_users_own_pytensor_blas_flags_are_kept():
    code = ("from tmd_bayes.inference.pytensor_config import configure_pytensor\nimport pytensor\n"
            "print(configure_pytensor(), repr(pytensor.config.blas__ldflags))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=300,
                       env={**os.environ, "PYTENSOR_FLAGS": "blas__ldflags=-lmyblas"})
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["user", "'-lmyblas'"]


def test_arviz_matplotlib_deprecations_are_filtered_narrowly(pytestconfig):
    """The suite's filterwarnings hide matplotlib's deprecation raised from inside ArviZ's plotting (hundreds per
    run) and nothing else: the same warning raised from elsewhere still shows."""
    import warnings

    import arviz as az
    import matplotlib
    import matplotlib.pyplot as plt
    import numpy as np
    from _pytest.config import apply_warning_filters

    from tmd_bayes.report.figures import trace_figure

    rng = np.random.default_rng(0)
    idata = az.from_dict(posterior={p: rng.normal(size=(2, 60)) for p in ("m_d", "k_d", "c_d")})

    def draw(filters):
        with warnings.catch_warnings(record=True) as rec:
            warnings.simplefilter("always")
            apply_warning_filters(filters, [])
            plt.close(trace_figure(idata))
            warnings.warn("raised outside ArviZ", matplotlib.MatplotlibDeprecationWarning)
        return [str(w.message) for w in rec if issubclass(w.category, matplotlib.MatplotlibDeprecationWarning)]

    unfiltered = draw([])
    filtered = draw(pytestconfig.getini("filterwarnings"))
    assert filtered == ["raised outside ArviZ"]
    assert len(unfiltered) >= len(filtered)  # (ArviZ's own ones, while ArviZ still raises them)


def test_first_use_of_the_kernels_says_when_they_compile():
    """A block that burns CPU past the threshold (as numba's compiler does on a cold cache) is announced on
    the stream, then timed; one that only waits (as loading the cache on a busy machine does) is not; each key
    once per process. The fast path's first use goes through it."""
    import io
    import time

    from tmd_bayes.physics import compile_notice, fast
    from tmd_bayes.physics.compile_notice import compiling

    def burn(seconds):
        c0 = time.process_time()
        while time.process_time() - c0 < seconds:
            sum(i * i for i in range(1000))

    out = io.StringIO()
    with compiling("test kernels", key="test-slow", stream=out, after=0.05):
        burn(0.4)
    text = out.getvalue()
    assert text.startswith("tmd-bayes: compiling test kernels (once; numba caches them in tmd_bayes/physics/__pycache__")
    assert "test kernels ready in" in text and text.count("\n") == 2
    quiet = io.StringIO()
    with compiling("test kernels", key="test-wait", stream=quiet, after=0.05):
        time.sleep(0.4)
    with compiling("test kernels", key="test-slow", stream=quiet, after=0.05):  # once per key
        burn(0.2)
    assert quiet.getvalue() == ""
    from tmd_bayes.inference.likelihood import Likelihood
    from tmd_bayes.config import load_model

    Likelihood.from_model(load_model()).evaluate((0.03, 3.7129, 0.197))
    assert fast._WARM and "fast" in compile_notice._started
