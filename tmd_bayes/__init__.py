"""tmd-bayes: a shear building with a tuned mass damper under a real earthquake record,
simulated with RK4, and the damper designed by Bayesian sampling.

The names a script needs, without knowing the layers (each is imported on first use, so
``import tmd_bayes`` stays light)::

    import tmd_bayes as tb
    model = tb.load_model("models/paper_10story.toml")
    response = tb.simulate(model.building, model.tmd("reference"), model.record())
    like = tb.Likelihood.from_model(model)
    idata = tb.sample_mh(model, iterations=5000, seed=1)
    tb.save_run(idata, "run.nc")

The layers, lowest first (a module imports only from its own layer or the ones below):
``errors``/``fileio`` → ``physics`` → ``inference`` → ``design`` → ``config`` → ``report`` →
``workflows`` → ``commands``/``cli``.
"""

from __future__ import annotations

import importlib

from tmd_bayes._version import __version__

#: public name -> module that defines it
_EXPORTS = {
    "load_model": "tmd_bayes.config",
    "ModelConfig": "tmd_bayes.config",
    "ConfigError": "tmd_bayes.config",
    "Building": "tmd_bayes.physics.structure",
    "TMD": "tmd_bayes.physics.structure",
    "GroundMotion": "tmd_bayes.physics.records",
    "load_record": "tmd_bayes.physics.records",
    "named_record": "tmd_bayes.physics.records",
    "simulate": "tmd_bayes.physics.simulate",
    "Response": "tmd_bayes.physics.simulate",
    "UnstableIntegrationError": "tmd_bayes.physics.simulate",
    "Likelihood": "tmd_bayes.inference.likelihood",
    "JointPrior": "tmd_bayes.inference.priors",
    "make_prior": "tmd_bayes.inference.priors",
    "sample_mh": "tmd_bayes.inference.mh",
    "MHSettings": "tmd_bayes.inference.mh",
    "sample_pymc": "tmd_bayes.inference.pymc_run",
    "save_run": "tmd_bayes.inference.runfile",
    "load_run": "tmd_bayes.inference.runfile",
    "grid_posterior": "tmd_bayes.inference.grid",
    "baseline_designs": "tmd_bayes.design.baselines",
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'tmd_bayes' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
