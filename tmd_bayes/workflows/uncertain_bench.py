"""The bench line of designs over an uncertain building: per (θ, building draw) cost against one
single-building evaluation (``tmd-bayes bench --buildings``)."""

from __future__ import annotations

import numpy as np

from tmd_bayes.config import load_model_text
from tmd_bayes.inference.building_ensemble import EnsembleLikelihood, building_draws
from tmd_bayes.inference.likelihood import Likelihood

__all__ = ["building_bench", "TARGET_BUILDING_RATIO"]

#: the target of issue 22: per (θ, draw) cost at most 1.2× one single-building evaluation
TARGET_BUILDING_RATIO = 1.2

_MODEL = """
[building]
floors = {n}
floor_mass_t = 360.0
story_stiffness_MN_per_m = 650.0
story_damping_MNs_per_m = 6.2
[structure.stiffness_scale]
family = "lognormal"
mu = 0.0
sigma = 0.15
"""


def building_bench(record, floors=(10, 50), *, timer, fmt, draws: int = 8, sets: int = 50, seed: int = 12345,
                   out=print) -> dict:
    """CPU time per (θ, building draw) of :class:`EnsembleLikelihood` (S = ``draws`` lognormal(0, 0.15)
    stiffness draws, El Centro-style record given) against :meth:`Likelihood.evaluate` on the nominal building,
    the same ``sets`` θ near the paper's optimum, measured interleaved in this process by ``timer``
    (``bench._interleaved_cpu``: median CPU seconds per call of each function) and printed with ``fmt``."""
    _interleaved_cpu, format_time = timer, fmt

    res = {}
    for n in floors:
        m = load_model_text(_MODEL.format(n=n), f"bench-{n}-floors.toml")
        import dataclasses

        m = dataclasses.replace(m, record_spec={"name": "elcentro"})
        sp = m.extra["structure"]
        ens = EnsembleLikelihood(m, sp, building_draws(sp, draws, seed))
        single = Likelihood(m.building, record)
        object.__setattr__(ens, "members", tuple(Likelihood(lk.building, record) for lk in ens.members))
        th0 = np.array([0.03, 3.0 * n / 10.0, 0.15])
        ths = th0 * (1 + 0.01 * np.random.default_rng(seed).standard_normal((sets, 3)))

        def one():
            for t in ths:
                single.evaluate(t)

        def many():
            for t in ths:
                ens.evaluate(t)

        one(), many()
        c1, cS = _interleaved_cpu([one, many])
        per_one, per_draw = c1 / sets, cS / (sets * draws)
        ratio = per_draw / per_one
        res[f"building_ratio_{n}"] = ratio
        out(f"uncertain building, {n} floors: per (θ, building draw) CPU {format_time(per_draw)} vs one "
            f"single-building evaluation {format_time(per_one)} -> {ratio:.2f}× (target ≤ {TARGET_BUILDING_RATIO}×; "
            f"S = {draws} draws, bare modes once per draw)")
    return res
