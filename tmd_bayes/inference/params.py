"""The damper parameters θ = (m_d, k_d, c_d) in the paper's units, and the PyMC sampler defaults.

Lives in the inference layer (priors, likelihood, sampler and run files all name θ's components); the
model-file reader imports it from here.
"""

#: θ, in the paper's units
PARAM_NAMES = ("m_d", "k_d", "c_d")
PARAM_UNITS = {"m_d": "fraction of total building mass", "k_d": "MN/m", "c_d": "MN·s/m"}

#: the optional [pymc] table of a model file: key -> (default, smallest allowed value)
PYMC_KEYS = {"draws": (1000, 1), "tune": (1000, 0)}
#: NUTS settings of ``[pymc]`` (and ``tmd-bayes sample --target-accept / --max-treedepth / --init``), given only
#: when set: PyMC's defaults are target_accept 0.8, max_treedepth 10, and tmd-bayes starts NUTS at [sampler]
#: initial with PyMC's default mass-matrix adaptation unless an init method is named
NUTS_INITS = ("auto", "adapt_diag", "jitter+adapt_diag", "adapt_full", "jitter+adapt_full")
NUTS_KEYS = ("target_accept", "max_treedepth", "init")
