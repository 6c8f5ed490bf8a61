"""The damper's objective averaged over an uncertain building (records × buildings).

S building draws (from the model's ``[structure]`` prior, or from a calibration run's posterior) are made once,
from a seed, and held fixed for every θ (common random numbers: two designs are compared on the same
buildings, so the Monte Carlo noise of the average does not decide between them). Each draw gets the model's
own likelihood on its building (:func:`~tmd_bayes.inference.suite.likelihood_for`: one record, or a record suite
sharing one eigen-solve per θ across its records), so each draw's bare modes are computed once, when its fast
path is built, and reused for every θ. The objective is the mean over draws::

    log L(θ) = (1/S) sum_s log L_s(θ)

θ is the same physical damper on every draw: m_d is a fraction of the *nominal* building's mass (with
``mass_scale`` uncertain, each draw's fraction is rescaled to the same kilograms).

Default S = :data:`DEFAULT_DRAWS` (32): the average's Monte Carlo standard error is 1/√32 ≈ 18 % of the
between-building sd of log L_s(θ), and with common random numbers the error in the *difference* between two
nearby θ is much smaller still, while the cost is 32 single-building evaluations per θ.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from tmd_bayes.errors import UserError
from tmd_bayes.inference.likelihood import STATUS_OK
from tmd_bayes.inference.structure_prior import StructurePrior

__all__ = ["EnsembleLikelihood", "DEFAULT_DRAWS", "building_draws", "draws_from_run"]

DEFAULT_DRAWS = 32


def building_draws(structure: StructurePrior, draws: int, seed: int) -> np.ndarray:
    """``draws`` prior draws (S, P) of the multipliers from ``SeedSequence(seed)``."""
    return structure.sample(np.random.default_rng(np.random.SeedSequence([int(seed), 22])), int(draws))


def draws_from_run(structure: StructurePrior, path, draws: int, seed: int) -> np.ndarray:
    """``draws`` posterior draws (S, P) of a calibration run file, picked without replacement from ``seed``.

    Raises
    ------
    UserError
        Not a calibration run, or its multipliers differ from the model's ``[structure]``.
    """
    from tmd_bayes.inference.runfile import load_run

    idata = load_run(path)
    post = idata.posterior
    if post.attrs.get("kind") != "calibration":
        raise UserError(f"{path}: not a calibration run (kind = {post.attrs.get('kind')!r})")
    cols = []
    for g in structure.groups:
        if g.name not in post:
            raise UserError(f"{path}: has no {g.name}; the model's [structure] declares it")
        v = post[g.name].values.reshape(post.sizes["chain"] * post.sizes["draw"], -1)
        if v.shape[1] != g.size:
            raise UserError(f"{path}: {g.name} has {v.shape[1]} values per draw, the model's [structure] {g.size}")
        cols.append(v)
    flat = np.concatenate(cols, axis=1)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 23]))
    idx = rng.choice(flat.shape[0], size=min(int(draws), flat.shape[0]), replace=False)
    return flat[np.sort(idx)]


@dataclasses.dataclass(frozen=True, eq=False)
class EnsembleLikelihood:
    """The mean of the model's likelihood over fixed building draws.

    Parameters
    ----------
    model : ModelConfig
        Record(s), damper floor, objective; its building is the nominal one.
    structure : StructurePrior
    draws : ndarray (S, P)
        The building draws (flat multipliers), fixed for every θ.
    """

    model: object
    structure: StructurePrior
    draws: np.ndarray

    def __post_init__(self):
        from tmd_bayes.inference.suite import likelihood_for

        d = np.atleast_2d(np.asarray(self.draws, dtype=float))
        if d.shape[1] != self.structure.ndim:
            raise UserError(f"building draws have {d.shape[1]} values, the model's [structure] {self.structure.ndim}")
        object.__setattr__(self, "draws", d)
        m_nom = self.structure.nominal.total_mass
        members, ratio = [], []
        for x in d:
            b = self.structure.building(x)
            members.append(likelihood_for(dataclasses.replace(self.model, building=b)))
            ratio.append(m_nom / b.total_mass)
        object.__setattr__(self, "members", tuple(members))
        object.__setattr__(self, "_mass_ratio", np.array(ratio))

    @property
    def n_draws(self) -> int:
        return len(self.members)

    def pointwise(self, theta) -> tuple[np.ndarray, int]:
        """Each draw's log-likelihood (S,) at θ (paper units) and the first non-OK status (0 if all OK)."""
        th = np.asarray(theta, dtype=float)
        out = np.empty(self.n_draws)
        for s, (lik, r) in enumerate(zip(self.members, self._mass_ratio)):
            ts = th if r == 1.0 else np.array([th[0] * r, th[1], th[2]])
            v, st = lik.evaluate(ts)
            if st != STATUS_OK:
                out[:] = -np.inf
                return out, st
            out[s] = v
        return out, STATUS_OK

    def evaluate(self, theta) -> tuple[float, int]:
        """(mean log-likelihood over the draws, status): -inf if any draw is not OK (unstable, out of support)."""
        v, st = self.pointwise(theta)
        if st != STATUS_OK:
            return -math.inf, st
        return float(np.mean(v)), STATUS_OK

    def __call__(self, theta) -> float:
        return self.evaluate(theta)[0]
