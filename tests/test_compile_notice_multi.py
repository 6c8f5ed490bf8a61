"""The first K-damper evaluation in a process says so on stderr when it compiles the kernels (a fresh numba
cache: NUMBA_CACHE_DIR set to an empty folder, in a fresh interpreter), and says nothing once they are cached."""

import os
import subprocess
import sys

import pytest

CODE = """
import numpy as np
from tmd_bayes.physics.fast_multi import FastMultiModel
from tmd_bayes.physics.records import named_record
from tmd_bayes.physics.structure import Building
b = Building.paper()
fm = FastMultiModel(b, named_record("elcentro").segment(2.0), (10, 8))
th = np.array([[54e3, 1.85e6, 0.1e6], [54e3, 1.85e6, 0.1e6 * 1.2]])
print(fm.run(th)[1])
print(fm.run(th)[1])
"""


@pytest.mark.slow
def test_first_k_damper_evaluation_announces_the_compile(tmp_path):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "cache"))
    run = lambda: subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, env=env,  # noqa: E731
                                 timeout=600)
    cold = run()
    assert cold.returncode == 0, cold.stderr
    assert cold.stdout.split() == ["0", "0"]
    assert cold.stderr.count("compiling the several-dampers kernels") == 1
    assert "the several-dampers kernels ready in" in cold.stderr
    warm = run()
    assert warm.returncode == 0 and "compiling" not in warm.stderr
