"""Priors on the building: random multipliers of the model file's nominal values.

The model file's ``[structure]`` section declares which building parameters are uncertain, each as a
multiplier of the nominal value in ``[building]``, with the prior families of
:mod:`tmd_bayes.inference.priors`::

    [structure.stiffness_scale]        # k_j = stiffness_scale * k_j(nominal)
    family = "lognormal"
    mu = 0.0
    sigma = 0.15
    per_story = true                   # one multiplier per story (n of them, each with this prior)

    [structure.damping_scale]          # c_j = damping_scale * c_j(nominal), every story
    family = "lognormal"
    mu = 0.0
    sigma = 0.3

    [structure.mass_scale]             # m_i = mass_scale * m_i(nominal), every floor
    family = "truncnormal"
    mu = 1.0
    sd = 0.05

Each table may set ``per_story = true`` (``stiffness_scale`` and ``damping_scale``: one multiplier per
story; ``mass_scale``: one per floor); the default is one multiplier for the whole building. A
parameter without a table is fixed at its nominal value. The multipliers are dimensionless.

The flat parameter vector orders the multipliers as :data:`SCALE_NAMES` (per-story ones story 1..n);
flat names are ``stiffness_scale`` or ``stiffness_scale[3]`` (story 3, 1-based).

Note that scaling mass, stiffness and damping together leaves the response to a ground acceleration
unchanged (divide the equation of motion by the factor): with all three uncertain, only their ratios
are learnt from a record, and the posterior of ``mass_scale`` is its prior along that ridge.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from tmd_bayes.errors import UserError
from tmd_bayes.inference.priors import JointPrior, PriorError, make_prior
from tmd_bayes.physics.structure import Building

__all__ = ["SCALE_NAMES", "StructurePrior", "StructureGroup", "structure_prior_from_config"]

#: the multipliers a model file may declare, in the flat vector's order
SCALE_NAMES = ("stiffness_scale", "damping_scale", "mass_scale")
_TARGET = {"stiffness_scale": "stiffnesses", "damping_scale": "dampings", "mass_scale": "masses"}


@dataclass(frozen=True)
class StructureGroup:
    """One declared multiplier: ``name``, its prior, whether it is per story, and its slice of the flat vector."""

    name: str
    prior: object
    per_story: bool
    start: int
    size: int

    @property
    def slice(self) -> slice:
        return slice(self.start, self.start + self.size)


@dataclass(frozen=True, eq=False)
class StructurePrior:
    """The uncertain building: nominal values and the priors of the multipliers.

    Parameters
    ----------
    nominal : Building
        The model file's ``[building]`` (SI).
    groups : tuple of StructureGroup
        The declared multipliers (:func:`structure_prior_from_config` builds them).
    """

    nominal: Building
    groups: tuple

    @property
    def names(self) -> tuple[str, ...]:
        """Flat parameter names (``stiffness_scale[3]`` for story 3 of a per-story multiplier)."""
        out = []
        for g in self.groups:
            out.extend([f"{g.name}[{j + 1}]" for j in range(g.size)] if g.per_story else [g.name])
        return tuple(out)

    @property
    def ndim(self) -> int:
        return sum(g.size for g in self.groups)

    def group(self, name: str) -> StructureGroup | None:
        """The group of multiplier ``name``, or None when it is fixed at nominal."""
        for g in self.groups:
            if g.name == name:
                return g
        return None

    def joint(self) -> JointPrior:
        """The independent joint prior over the flat names."""
        return self._joint

    @cached_property
    def _joint(self) -> JointPrior:
        return JointPrior({nm: g.prior for g in self.groups for nm in self._flat(g)})

    def _flat(self, g):
        return [f"{g.name}[{j + 1}]" for j in range(g.size)] if g.per_story else [g.name]

    def multipliers(self, x) -> dict[str, np.ndarray]:
        """Per-story / per-floor factors (n,) of stiffness, damping and mass for the flat vector ``x``."""
        x = np.asarray(x, dtype=float)
        n = self.nominal.n_floors
        out = {nm: np.ones(n) for nm in SCALE_NAMES}
        for g in self.groups:
            v = x[g.slice]
            out[g.name] = v.copy() if g.per_story else np.full(n, float(v[0]))
        return out

    def building(self, x) -> Building:
        """The building of the flat multiplier vector ``x`` (SI).

        Raises
        ------
        StructureError
            A multiplier makes a mass or stiffness <= 0 (outside every prior's support here).
        """
        f = self.multipliers(x)
        b = self.nominal
        return Building(b.masses * f["mass_scale"], b.stiffnesses * f["stiffness_scale"],
                        b.dampings * f["damping_scale"])

    def in_support(self, x) -> bool:
        """True when every multiplier is positive and inside its prior's support."""
        x = np.asarray(x, dtype=float)
        if not np.all(np.isfinite(x)) or np.any(x <= 0):
            return False
        return bool(np.isfinite(self.joint().logpdf(x)))

    def sample(self, rng: np.random.Generator, size: int) -> np.ndarray:
        """``size`` prior draws (size, ndim) from ``rng``."""
        return self.joint().sample(rng, size)

    def derivative_factors(self, x) -> dict[str, np.ndarray]:
        """d(story or floor value)/d(flat parameter) relative to the value: for each of stiffnesses, dampings,
        masses a (ndim, n) array D with d value_j / d x_p = D[p, j] * value_j."""
        x = np.asarray(x, dtype=float)
        n = self.nominal.n_floors
        out = {_TARGET[nm]: np.zeros((self.ndim, n)) for nm in SCALE_NAMES}
        for g in self.groups:
            D = out[_TARGET[g.name]]
            if g.per_story:
                for j in range(n):
                    D[g.start + j, j] = 1.0 / x[g.start + j]
            else:
                D[g.start, :] = 1.0 / x[g.start]
        return out


def structure_prior_from_config(raw: dict, nominal: Building, where: str = "[structure]") -> StructurePrior:
    """A :class:`StructurePrior` from the ``[structure]`` tables (name -> {family, params, per_story}).

    Raises
    ------
    UserError
        An unknown multiplier, a bad ``per_story`` or a bad prior, naming ``where`` and the table.
    """
    groups = []
    start = 0
    n = nominal.n_floors
    for name in raw:
        if name not in SCALE_NAMES:
            raise UserError(f"{where}.{name}: unknown building parameter (known: {', '.join(SCALE_NAMES)})")
    for name in SCALE_NAMES:
        if name not in raw:
            continue
        table = raw[name]
        if not isinstance(table, dict):
            raise UserError(f"{where}.{name}: must be a table with family = ... and its parameters")
        params = dict(table)
        per = params.pop("per_story", False)
        if not isinstance(per, bool):
            raise UserError(f"{where}.{name} per_story = {per!r}: expected true or false")
        fam = params.pop("family", None)
        if fam is None:
            raise UserError(f"{where}.{name} family: missing (required)")
        try:
            prior = make_prior(fam, **params)
        except PriorError as e:
            raise UserError(f"{where}.{name} {e}") from None
        lo, _ = prior.support
        if lo < 0:
            raise UserError(f"{where}.{name}: the prior's support starts at {lo:g}; a multiplier must be > 0 "
                            f"(set lower = 0 or use lognormal / gamma)")
        size = n if per else 1
        groups.append(StructureGroup(name, prior, per, start, size))
        start += size
    if not groups:
        raise UserError(f"{where}: declares no building parameter (give at least one of {', '.join(SCALE_NAMES)})")
    return StructurePrior(nominal, tuple(groups))
