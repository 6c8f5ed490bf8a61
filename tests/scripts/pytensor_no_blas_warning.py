"""Build and compile the PyMC model of a small problem with non-default priors (run by tests/test_first_use.py
in a fresh process, so that PyTensor resolves its BLAS flags here)."""

import sys
sys.path.insert(0, sys.argv[1])
from pathlib import Path
import tempfile
import numpy as np
from small_model import small_model_text, write_small_model
from tmd_bayes.config import load_model
from tmd_bayes.inference.pymc_model import build_model
import pytensor
pri = '[priors.m_d]\nfamily = "lognormal"\nmu = -3.2\nsigma = 0.5\n[priors.k_d]\nfamily = "uniform"\nlower = 1.0\nupper = 8.0\n[priors.c_d]\nfamily = "gamma"\nalpha = 4.0\nbeta = 20.0\n'
m = load_model(write_small_model(Path(tempfile.mkdtemp()), small_model_text("iterations = 100\n", priors=pri)))
pm_model = build_model(m, gradient=True)
ip = pm_model.initial_point()
print(float(pm_model.compile_logp()(ip)), np.asarray(pm_model.compile_dlogp()(ip)).shape)
print("ldflags", repr(pytensor.config.blas__ldflags))
