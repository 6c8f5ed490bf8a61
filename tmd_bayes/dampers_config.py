"""The ``[dampers]`` section of a model file: several tuned mass dampers, each on its own floor.

Format (units in the key names, converted to SI once, when read)::

    [dampers]
    mass_budget = 0.03            # optional: total mass of all dampers, a fraction of the building's (0 < b < 1)
    share_concentration = 1.0     # optional (with mass_budget): Dirichlet concentration of the mass shares

    [dampers.upper]               # one sub-table per damper; its name is the table's name
    floor = 10                    # 1-based floor it hangs from (default: the top floor)
    floors = [6, 7, 8, 9, 10]     # optional: candidate floors ("all": every floor): the floor becomes a discrete
                                  # parameter of the MH sampler (placement), started at ``floor``
    initial = { m_d = 0.015, k_d = 1.8, c_d = 0.06 }   # optional: MH start (default: [sampler] initial)
    step = { m_d = 0.002, k_d = 0.005, c_d = 0.005 }   # optional: MH proposal sd (default: [sampler] step)

    [dampers.upper.cases.tuned]   # named designs, as the cases of [tmd]: mass_t or mass_fraction,
    mass_fraction = 0.015         # stiffness_MN_per_m, damping_MNs_per_m, source
    stiffness_MN_per_m = 1.8
    damping_MNs_per_m = 0.06

    [dampers.upper.priors.m_d]    # optional: this damper's priors (default: the model's [priors])
    family = "truncnormal"
    mu = 0.015
    sd = 0.01

A design of the whole set is a case name that every damper has (``tuned`` above): damper i takes its own
``[dampers.NAME.cases.tuned]``. ``[tmd]`` (one damper) and ``[dampers]`` are exclusive. A ``[dampers]`` section
with one damper is read into the same fields as ``[tmd]`` (floor, cases, priors), so everything downstream runs
the single-damper code unchanged.

Mass budget. With ``mass_budget = b`` the dampers' masses are not free: m_d,i = b s_i M_building with shares
s on the simplex, s ~ Dirichlet(α, ..., α) (α = ``share_concentration``), written by stick-breaking as K - 1
fractions v_1..v_(K-1) in (0, 1): s_1 = v_1, s_i = v_i prod_(j<i) (1 - v_j), s_K = prod_(j<K) (1 - v_j); the
Dirichlet(α) prior is v_i ~ Beta(α, (K - i) α). Each case's total mass must then equal the budget (to 1e-9).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tmd_bayes.physics.structure import MEGA, TMD, Building

__all__ = ["DamperSpec", "DamperSet", "read_dampers", "BUDGET_TOL"]

#: a case's total mass fraction must equal the mass budget to this (absolute) tolerance
BUDGET_TOL = 1e-9


@dataclass(frozen=True)
class DamperSpec:
    """One damper of the model: its name, 1-based floor, cases (name -> TMDCase), priors (as
    ``ModelConfig.priors``), MH start and step in the paper's units (m_d fraction, k_d MN/m, c_d MN s/m)."""

    name: str
    floor: int
    cases: dict
    priors: dict
    initial: tuple
    step: tuple
    candidates: tuple | None = None  # 1-based candidate floors of a placed damper (None: the floor is fixed)


@dataclass(frozen=True)
class DamperSet:
    """The ``[dampers]`` section: the dampers in file order and the optional mass budget."""

    dampers: tuple
    mass_budget: float | None = None
    share_concentration: float = 1.0
    extra: dict = field(default_factory=dict)

    @property
    def k(self) -> int:
        """Number of dampers."""
        return len(self.dampers)

    @property
    def names(self) -> tuple:
        return tuple(d.name for d in self.dampers)

    @property
    def floors(self) -> tuple:
        """1-based floors, in damper order."""
        return tuple(d.floor for d in self.dampers)

    @property
    def placed(self) -> bool:
        """True when some damper's floor is a parameter (``floors`` candidates)."""
        return any(d.candidates is not None for d in self.dampers)

    @property
    def case_names(self) -> tuple:
        """Designs of the whole set: the case names every damper has (in the first damper's order)."""
        first = self.dampers[0].cases
        return tuple(c for c in first if all(c in d.cases for d in self.dampers[1:]))

    def thetas(self, case: str) -> np.ndarray:
        """(K, 3) θ of design ``case`` in the paper's units (m_d fraction, k_d MN/m, c_d MN s/m)."""
        return np.array([d.cases[case].theta for d in self.dampers], dtype=float)

    def tmds(self, building: Building, thetas, floors=None) -> tuple:
        """The dampers (SI) for θ (K, 3) in the paper's units, on their floors (or on ``floors``, 1-based)."""
        th = np.asarray(thetas, dtype=float).reshape(self.k, 3)
        fl = self.floors if floors is None else tuple(int(f) for f in floors)
        return tuple(TMD(float(t[0]) * building.total_mass, float(t[1]) * MEGA, float(t[2]) * MEGA, int(f))
                     for t, f in zip(th, fl))


def read_dampers(path, doc, building, *, section_cls, case_reader, priors_reader, triple_reader, sampler,
                 error) -> DamperSet | None:
    """The ``[dampers]`` section of the TOML document ``doc`` (None when absent).

    The strict readers of :mod:`tmd_bayes.config` are passed in (``section_cls``: its ``_Section``;
    ``case_reader(sec, name)`` one case; ``priors_reader(path, table, where)`` a ``priors`` table;
    ``triple_reader(sec, key, default, positive)``), so that this module and the config reader share every rule
    and message; ``error`` is ``ConfigError``.

    Raises
    ------
    ConfigError
        No damper, a floor the building does not have, a mass budget outside (0, 1), a case over the budget,
        a budget with one damper, both ``[tmd]`` and ``[dampers]``.
    """
    if "dampers" not in doc:
        return None
    if "tmd" in doc:
        raise error(f"{path}: [tmd] and [dampers]: give one of them ([tmd] for one damper, [dampers] for several)")
    sec = section_cls(path, "dampers", doc["dampers"])
    names = [k for k, v in sec.table.items() if isinstance(v, dict)]
    budget = None
    if sec.has("mass_budget"):
        budget = sec.get("mass_budget", float, check=lambda v: 0 < v < 1,
                         what="must be in (0, 1): a fraction of the building's mass shared by the dampers")
    alpha = sec.get("share_concentration", float, 1.0, check=lambda v: v > 0, what="must be > 0")
    if sec.has("share_concentration") and budget is None:
        raise error(f"{sec.where('share_concentration')}: only with mass_budget")
    if not names:
        raise error(f"{path}: [dampers] has no damper: add a table [dampers.NAME] with floor = ... per damper")
    lower = {}
    for nm in names:  # TOML rejects two tables of one name; names differing only in case are refused here
        if nm.lower() in lower:
            raise error(f"{path}: [dampers.{nm}]: duplicate damper name (also [dampers.{lower[nm.lower()]}])")
        lower[nm.lower()] = nm
    n = building.n_floors
    specs = []
    for nm in names:
        ds = sec.sub(nm)
        cand = None
        if ds.has("floors"):
            ds.used.add("floors")
            raw = ds.table["floors"]
            if raw == "all":
                cand = tuple(range(1, n + 1))
            elif isinstance(raw, list) and raw and all(isinstance(x, int) and not isinstance(x, bool) for x in raw):
                bad = [x for x in raw if not 1 <= x <= n]
                if bad:
                    raise error(f"{ds.where('floors')}: floor {bad[0]}: no such floor: the building has floors 1..{n}")
                if len(set(raw)) != len(raw):
                    raise error(f"{ds.where('floors')}: a floor appears twice in {raw}")
                cand = tuple(sorted(raw))
            else:
                raise error(f"{ds.where('floors')}: expected a list of floor numbers or \"all\", got {raw!r}")
        default_floor = n if cand is None else cand[-1]
        floor = ds.get("floor", int, default_floor, check=lambda v: 1 <= v <= n,
                       what=f"no such floor: the building has floors 1..{n}")
        if cand is not None and floor not in cand:
            raise error(f"{ds.where('floor')} = {floor}: not among the candidate floors {list(cand)}")
        cases = {}
        cs_all = ds.sub("cases", required=False)
        if cs_all is not None:
            for cname in list(cs_all.table):
                cases[cname] = case_reader(cs_all.sub(cname), cname)
            cs_all.finish()
        ds.used.add("priors")
        pri = priors_reader(path, ds.table["priors"], f"dampers.{nm}.priors") if "priors" in ds.table else None
        initial = triple_reader(ds, "initial", sampler.initial, False)
        step = triple_reader(ds, "step", sampler.step, True)
        ds.finish()
        specs.append(DamperSpec(nm, floor, cases, pri, initial, step, cand))
    sec.finish()
    if budget is not None and len(specs) < 2:
        raise error(f"{sec.where('mass_budget')}: needs two or more dampers (one damper's mass is its m_d)")
    out = DamperSet(tuple(specs), budget, alpha)
    if budget is not None:
        for c in out.case_names:
            tot = float(out.thetas(c)[:, 0].sum())
            if abs(tot - budget) > BUDGET_TOL:
                raise error(f"{path}: [dampers] case {c!r}: the dampers' masses add up to {tot:.6g} of the "
                            f"building's, not mass_budget = {budget:g}")
    return out

