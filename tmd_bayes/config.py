"""The model file (TOML): building, record, TMD cases, likelihood, priors, sampler settings.

Values are written in the paper's units, with the unit in the key name (``floor_mass_t``,
``story_stiffness_MN_per_m``, ...); they are converted to SI once, here. Every section is read
strictly: an unknown key (a typo such as ``sigma`` for ``sd``) is an error naming the file,
the section and the key. See ``models/paper_10story.toml`` for the format.

The sections::

    [building]          floors, floor_mass_t, story_stiffness_MN_per_m, story_damping_MNs_per_m
                        (numbers for a uniform building, or lists of length floors); optional
                        story_height_m (number or list) for drift ratios; or, instead of
                        story_stiffness_MN_per_m, the height rule period_per_floor_s (T1 = period_per_floor_s ·
                        floors, one story stiffness for all stories: Building.with_period)
    [record]            name = "elcentro"  or  path = "...", with optional units, dt, format;  or a suite:
                        suite = "fema-p695-farfield" | "fema-p695-nearfield" | "folder/*.AT2" (glob), with
                        components = "both" | "a" | "b" and scaling = "normalized" | "recorded" (FEMA sets)
    [simulation]        method = "rk4" | "exact" | "newmark" | "newmark-linear" | "central-difference" |
                        "generalized-alpha", substeps, rho_inf (generalized-α's ρ∞ in [0, 1])
    [tmd]               floor (optional, default top); sub-tables are named cases, each with
                        mass_t or mass_fraction, stiffness_MN_per_m, damping_MNs_per_m, source
    [likelihood]        sigma_m (σ_data in m, the paper's top-displacement objective), or
                        quantity = "NAME" | ["NAME", ...] with a table [likelihood.NAME] per quantity holding
                        its σ: sigma_m (top_displacement, displacement, stroke; drift in m), sigma_ratio
                        (drift ratio, needs story_height_m), sigma_m_per_s2 (acceleration), sigma_MN
                        (base_shear); optional stroke_limit_m (peak damper stroke allowed, m);
                        aggregate = "normalized" | "sum" (suites only)
    [priors.NAME]       family + the family's parameters, for NAME in m_d, k_d, c_d
    [structure.NAME]    priors on the building as multipliers of [building]'s values, NAME in stiffness_scale,
                        damping_scale, mass_scale: family + parameters, optional per_story = true (one
                        multiplier per story): tmd_bayes.inference.structure_prior
    [calibration]       noise_sigma_m_per_s2 = {family, ...}: prior of each measured channel's noise σ, m/s^2
                        (tmd-bayes calibrate)
    [ensemble]          draws (S, default 32), seed, from = "prior" | "calib.nc": sample/design the damper over S
                        fixed draws of the [structure] building (tmd_bayes.inference.building_ensemble)
    [sampler]           iterations, burn, thin, chains, seed, adapt, bins, initial.{m_d,k_d,c_d}, step.{...}
"""

from __future__ import annotations

import dataclasses
import difflib
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tmd_bayes.errors import UserError
from tmd_bayes.fileio import read_input_text, require_memory
from tmd_bayes.inference.objective import Objective, Term
from tmd_bayes.inference.params import NUTS_INITS, NUTS_KEYS, PARAM_NAMES, PARAM_UNITS, PYMC_KEYS
from tmd_bayes.physics.quantities import QUANTITIES
from tmd_bayes.inference.priors import PriorError, make_prior
from tmd_bayes.physics.records import GroundMotion, RecordError, load_record, named_record
from tmd_bayes.physics.simulate import METHODS
from tmd_bayes.physics.structural_integrators import DEFAULT_RHO_INF
from tmd_bayes.physics.suites import COMPONENTS, FEMA_SUITES, SCALINGS, RecordSuite, load_suite
from tmd_bayes.physics.structure import MEGA, TONNE, TMD, Building, StructureError

__all__ = ["ConfigError", "ModelConfig", "TMDCase", "SamplerSettings", "load_model", "load_model_text",
           "load_model_dict", "parse_model_text", "apply_overrides", "dump_toml", "model_from_text",
           "default_model_path",
           "PARAM_NAMES", "PARAM_UNITS"]

#: σ_data in m: below a nanometre or above a kilometre it is not a displacement noise (and 1/σ² overflows)
SIGMA_RANGE_M = (1e-9, 1e3)
#: largest model file read
MAX_MODEL_BYTES = 16 * 1024 ** 2


def building_bytes(floors: int) -> float:
    """Memory a building of ``floors`` stories needs, bytes: about twenty dense (2n)² float64 matrices
    (M, C, K, the state matrix, the RK4 map and its powers, the exact discretization)."""
    return 20 * 8 * (2.0 * floors) ** 2


class ConfigError(UserError):
    """The model file is invalid; the message names the file, the field and the problem."""


@dataclass(frozen=True)
class TMDCase:
    """A named damper design, in the paper's units (m_d as a fraction of the building mass)."""

    name: str
    md_frac: float
    kd_MN_m: float
    cd_MNs_m: float
    source: str = ""

    @property
    def theta(self) -> tuple[float, float, float]:
        return (self.md_frac, self.kd_MN_m, self.cd_MNs_m)


@dataclass(frozen=True)
class SamplerSettings:
    """Metropolis-Hastings settings (Table I defaults)."""

    iterations: int = 100_000
    burn: float = 0.1
    thin: int = 1
    chains: int = 2
    seed: int = 20230501
    initial: tuple[float, float, float] = (0.03, 3.0, 0.12)
    step: tuple[float, float, float] = (0.005, 0.005, 0.005)
    adapt: bool = False
    bins: int = 20


@dataclass(frozen=True, eq=False)
class ModelConfig:
    """Everything a run needs, in SI where it is physics."""

    path: str
    text: str
    building: Building
    record_spec: dict
    method: str
    substeps: int
    tmd_floor: int | None
    cases: dict[str, TMDCase]
    sigma: float
    priors: dict[str, dict]
    sampler: SamplerSettings
    extra: dict = field(default_factory=dict)
    rho_inf: float = DEFAULT_RHO_INF
    aggregate: str = "normalized"

    @property
    def is_suite(self) -> bool:
        """True when ``[record] suite`` names a record suite instead of one record."""
        return "suite" in self.record_spec
    objective: Objective | None = None
    story_heights: tuple | None = None
    #: two or more dampers ([dampers], :class:`tmd_bayes.dampers_config.DamperSet`); None for one damper (a
    #: [dampers] section with one damper is read into tmd_floor, cases and priors)
    dampers: Any = None

    def record(self) -> GroundMotion:
        """Load the record this model names (a suite model: see :meth:`suite`)."""
        if self.is_suite:
            raise ConfigError(f"{self.path}: [record] suite = {self.record_spec['suite']!r} names a suite, not one "
                              f"record; this command needs a single record ([record] name or path)")
        return _load_record(self.path, self.record_spec)

    def input_files(self) -> list[Path]:
        """The files this model reads (itself and its record file): no output may replace them."""
        files = [Path(self.path)]
        try:
            if "name" in self.record_spec:
                from tmd_bayes.physics.records import NAMED_RECORDS, data_dir

                files.append(data_dir() / NAMED_RECORDS[self.record_spec["name"]][0])
            elif "path" in self.record_spec:
                rpath = Path(self.record_spec["path"])
                files.append(rpath if rpath.is_absolute() else Path(self.path).resolve().parent / rpath)
            elif "suite" in self.record_spec and self.record_spec["suite"] not in FEMA_SUITES:
                import glob

                pat = Path(self.record_spec["suite"])
                pat = pat if pat.is_absolute() else Path(self.path).resolve().parent / pat
                files.extend(sorted(Path(f) for f in glob.glob(str(pat), recursive=True) if Path(f).is_file()))
        except (KeyError, RecordError):  # pragma: no cover - validated when read
            pass
        ens = self.extra.get("ensemble")
        if ens and ens.get("from") is not None:  # [ensemble] from = "calib.nc"
            files.append(Path(ens["from"]))
        return files

    def suite(self, progress: bool = False) -> RecordSuite:
        """Load the suite this model names (cached per model object)."""
        if not self.is_suite:
            raise ConfigError(f"{self.path}: [record] names one record, not a suite")
        cached = self.__dict__.get("_suite")
        if cached is None:
            sp = self.record_spec
            cached = load_suite(sp["suite"], base=Path(self.path).resolve().parent,
                                components=sp.get("components", "both"), scaling=sp.get("scaling", "normalized"),
                                units=sp.get("units"), dt=sp.get("dt"), fmt=sp.get("format"), progress=progress)
            object.__setattr__(self, "_suite", cached)
        return cached

    def tmd(self, case: str | TMDCase | tuple) -> TMD:
        """A TMD (SI) from a case name, a case, or θ = (m_d fraction, k_d MN/m, c_d MN·s/m)."""
        if isinstance(case, str):
            if case not in self.cases:
                raise ConfigError(f"{self.path}: no TMD case {case!r}; known: {', '.join(self.cases) or 'none'}")
            case = self.cases[case]
        theta = case.theta if isinstance(case, TMDCase) else tuple(case)
        return TMD.from_paper_units(*theta, self.building, floor=self.tmd_floor)

    def damper_tmds(self, case) -> tuple:
        """The dampers (SI, a tuple of TMD) of a model with several dampers, from a design name (a case every
        damper has) or θ (K, 3) in the paper's units."""
        ds = self.dampers
        if ds is None:
            raise ConfigError(f"{self.path}: the model has one damper ([tmd]); use tmd()")
        if isinstance(case, str):
            if case not in ds.case_names:
                raise ConfigError(f"{self.path}: no design {case!r} shared by every damper of [dampers]; known: "
                                  f"{', '.join(ds.case_names) or 'none'}")
            case = ds.thetas(case)
        return ds.tmds(self.building, case)


def default_model_path() -> Path:
    """``models/paper_10story.toml`` of the source checkout."""
    here = Path(__file__).resolve().parent
    for cand in (here.parent / "models" / "paper_10story.toml", here / "models" / "paper_10story.toml"):
        if cand.is_file():
            return cand
    raise ConfigError(f"cannot find models/paper_10story.toml next to {here}")


class _Section:
    """Strict reader for one TOML table: every key must be used, types are checked."""

    def __init__(self, path, name, table):
        self.path, self.name = path, name
        if not isinstance(table, dict):
            raise ConfigError(f"{path}: [{name}] must be a table")
        self.table = table
        self.used: set[str] = set()

    def where(self, key):
        return f"{self.path}: [{self.name}] {key}"

    def has(self, key):
        return key in self.table

    def missing(self, key):
        """The error for a missing required key, pointing at a likely typo among the other keys."""
        close = difflib.get_close_matches(key, [k for k in self.table if k not in self.used], n=1, cutoff=0.6)
        hint = f" (found unknown key {close[0]!r}: a typo?)" if close else ""
        return ConfigError(f"{self.where(key)}: missing (required){hint}")

    def get(self, key, kind, default=..., *, check=None, what=""):
        self.used.add(key)
        if key not in self.table:
            if default is ...:
                raise self.missing(key)
            return default
        v = self.table[key]
        if kind is float and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        if kind is int and isinstance(v, float) and v.is_integer():
            v = int(v)
        if not isinstance(v, kind) or isinstance(v, bool) and kind is not bool:
            tname = getattr(kind, "__name__", str(kind))
            raise ConfigError(f"{self.where(key)}: expected {tname}, got {v!r}")
        if check is not None and not check(v):
            raise ConfigError(f"{self.where(key)} = {v!r}: {what}")
        return v

    def sub(self, key, required=True):
        self.used.add(key)
        if key not in self.table:
            if required:
                raise ConfigError(f"{self.path}: missing section [{self.name}.{key}]")
            return None
        return _Section(self.path, f"{self.name}.{key}", self.table[key])

    def finish(self, known_extra=()):
        unknown = set(self.table) - self.used - set(known_extra)
        if unknown:
            k = sorted(unknown)[0]
            raise ConfigError(f"{self.where(k)}: unknown key (known: {', '.join(sorted(self.used | set(known_extra)))})")


def _num_or_list(sec: _Section, key: str, n: int, scale: float, positive=True):
    if key not in sec.table:
        raise sec.missing(key)
    sec.used.add(key)
    v = sec.table[key]
    vals = v if isinstance(v, list) else [v] * n
    if len(vals) != n:
        raise ConfigError(f"{sec.where(key)}: list has {len(vals)} values, the building has {n} floors")
    out = []
    for i, x in enumerate(vals):
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            raise ConfigError(f"{sec.where(key)}: expected a number, got {x!r}")
        if positive and not x > 0 or not positive and not x >= 0:
            rel = "> 0" if positive else ">= 0"
            idx = f"[{i}]" if isinstance(v, list) else ""
            raise ConfigError(f"{sec.where(key)}{idx} = {x!r}: must be {rel}")
        out.append(float(x) * scale)
    return out


def _load_record(path, spec: dict) -> GroundMotion:
    try:
        if "name" in spec:
            return named_record(spec["name"])
        rpath = Path(spec["path"])
        if not rpath.is_absolute():
            rpath = Path(path).resolve().parent / rpath
        return load_record(rpath, fmt=spec.get("format"), units=spec.get("units"), dt=spec.get("dt"))
    except RecordError:
        raise
    except (KeyError, TypeError) as e:  # pragma: no cover - guarded by validation
        raise ConfigError(f"{path}: [record] invalid: {e}") from None


def _read_story_heights(path, doc) -> tuple | None:
    """``[building] story_height_m``: a number or one value per story, m (None when absent)."""
    sec = doc.get("building", {})
    if not isinstance(sec, dict) or "story_height_m" not in sec:
        return None
    n = sec.get("floors")
    s = _Section(path, "building", {"story_height_m": sec["story_height_m"]})
    return tuple(_num_or_list(s, "story_height_m", n, 1.0))


#: the σ key of each quantity in [likelihood.NAME] (unit in the key name) and its factor to SI
SIGMA_KEYS = {"top_displacement": {"sigma_m": 1.0}, "displacement": {"sigma_m": 1.0},
              "drift": {"sigma_m": 1.0, "sigma_ratio": 1.0}, "acceleration": {"sigma_m_per_s2": 1.0},
              "base_shear": {"sigma_MN": MEGA}, "stroke": {"sigma_m": 1.0}}


def _read_likelihood(path, doc, story_heights, record_spec) -> tuple[float, Objective, str]:
    """``[likelihood]``: (σ of the top displacement in m, for display; the objective; the suite aggregate)."""
    lk = _Section(path, "likelihood", doc.get("likelihood", {}))
    aggregate = lk.get("aggregate", str, "normalized", check=lambda v: v in ("sum", "normalized"),
                       what="use sum or normalized")
    if lk.has("aggregate") and "suite" not in record_spec:
        raise ConfigError(f"{path}: [likelihood] aggregate: only for a record suite ([record] suite)")
    lk.used.add("quantity")
    q = lk.table.get("quantity", "top_displacement")
    names = [q] if isinstance(q, str) else q
    if not isinstance(names, list) or not names or not all(isinstance(x, str) for x in names):
        raise ConfigError(f"{lk.where('quantity')}: expected a quantity name or a non-empty list of them, got {q!r}")
    for x in names:
        if x not in QUANTITIES:
            raise ConfigError(f"{lk.where('quantity')}: unknown quantity {x!r} (known: {', '.join(QUANTITIES)})")
    if len(set(names)) != len(names):
        raise ConfigError(f"{lk.where('quantity')}: a quantity appears twice in {names}")
    pos = dict(check=lambda v: v > 0, what="must be > 0")
    limit = lk.get("stroke_limit_m", float, None, **pos)
    paper_form = names == ["top_displacement"] and "top_displacement" not in lk.table
    if lk.has("sigma_m") and not paper_form:
        raise ConfigError(f"{lk.where('sigma_m')}: with quantity = {q!r} give each quantity's σ in its own table "
                          f"[likelihood.NAME] (sigma_m here is the paper's top-displacement form only)")
    terms = []
    if paper_form:
        sigma_m = lk.get("sigma_m", float, 0.2, **pos)
        if not SIGMA_RANGE_M[0] <= sigma_m <= SIGMA_RANGE_M[1]:
            raise ConfigError(f"{lk.where('sigma_m')} = {sigma_m!r}: must be in [{SIGMA_RANGE_M[0]:g}, "
                              f"{SIGMA_RANGE_M[1]:g}] m (a data noise sd; 1/sigma^2 must stay finite)")
        terms.append(Term("top_displacement", sigma_m))
    else:
        for name in names:
            sub = lk.sub(name, required=False)
            if sub is None:
                keys = " or ".join(SIGMA_KEYS[name])
                raise ConfigError(f"{path}: missing section [likelihood.{name}] (its σ: {keys})")
            given = [k for k in SIGMA_KEYS[name] if sub.has(k)]
            if len(given) != 1:
                keys = " or ".join(SIGMA_KEYS[name])
                if given:
                    raise ConfigError(f"{path}: [likelihood.{name}] give one of {keys}, not both")
                close = [k for k in sub.table if k not in SIGMA_KEYS[name]]
                hint = f" (found unknown key {close[0]!r})" if close else ""
                raise ConfigError(f"{path}: [likelihood.{name}] {keys}: missing (required){hint}")
            key = given[0]
            sig = sub.get(key, float, check=lambda v: 1e-12 <= v <= 1e12, what="must be in [1e-12, 1e12] "
                          "(a data noise sd; 1/sigma^2 must stay finite)") * SIGMA_KEYS[name][key]
            if key == "sigma_ratio" and story_heights is None:
                raise ConfigError(f"{sub.where(key)}: a drift ratio needs [building] story_height_m")
            sub.finish()
            terms.append(Term(name, sig, ratio=key == "sigma_ratio"))
    extra = [k for k in lk.table if k not in ("quantity", "stroke_limit_m", "sigma_m", "aggregate") and k not in names]
    if extra and extra[0] in QUANTITIES:
        raise ConfigError(f"{path}: [likelihood.{extra[0]}]: {extra[0]!r} is not in [likelihood] quantity = {q!r}")
    lk.finish()
    sigma = next((t.sigma for t in terms if t.quantity == "top_displacement"), 0.2)
    objective = Objective(tuple(terms), limit, story_heights)
    if "suite" in record_spec and not objective.is_paper:
        raise ConfigError(f"{path}: [likelihood] quantity = {q!r}: a record suite's likelihood is the top "
                          f"displacement's only (no other quantity or stroke limit yet); use one record")
    return sigma, objective, aggregate


def _read_building(path, doc) -> Building:
    if "building" not in doc:
        raise ConfigError(f"{path}: missing section [building]")
    sec = _Section(path, "building", doc["building"])
    n = sec.get("floors", int, check=lambda v: v >= 1, what="must be a positive integer")
    require_memory(building_bytes(n), f"{path}: [building] floors = {n}", error=ConfigError)
    m = _num_or_list(sec, "floor_mass_t", n, TONNE)
    rule = sec.has("period_per_floor_s")
    if rule and sec.has("story_stiffness_MN_per_m"):
        raise ConfigError(f"{sec.where('period_per_floor_s')}: give either story_stiffness_MN_per_m or "
                          f"period_per_floor_s (the stiffness rule), not both")
    if rule:
        tpf = sec.get("period_per_floor_s", float, check=lambda v: v > 0, what="must be > 0")
    else:
        k = _num_or_list(sec, "story_stiffness_MN_per_m", n, MEGA)
    c = _num_or_list(sec, "story_damping_MNs_per_m", n, MEGA, positive=False)
    if sec.has("story_height_m"):
        _num_or_list(sec, "story_height_m", n, 1.0)
    sec.finish()
    try:
        if rule:
            return Building.with_period(n, m, tpf * n, c)
        return Building(m, k, c)
    except StructureError as e:
        raise ConfigError(f"{path}: [building] {e}") from None


def _read_record(path, doc) -> dict:
    sec = _Section(path, "record", doc.get("record", {"name": "elcentro"}))
    spec: dict[str, Any] = {}
    if sec.has("name") and sec.has("path"):
        raise ConfigError(f"{path}: [record] give either name or path, not both")
    if sec.has("suite") and (sec.has("name") or sec.has("path")):
        raise ConfigError(f"{path}: [record] give one of name, path, suite")
    if sec.has("suite"):
        spec["suite"] = sec.get("suite", str, check=lambda v: bool(v.strip()), what="must not be empty")
        fema = spec["suite"].startswith("fema-p695")
        for key, choices in (("components", COMPONENTS), ("scaling", SCALINGS)):
            if sec.has(key):
                if not fema:
                    raise ConfigError(f"{path}: [record] {key}: only for the FEMA P695 suites, not for files")
                spec[key] = sec.get(key, str, check=lambda v, c=choices: v in c, what=f"use one of {', '.join(choices)}")
        for key, kind in (("units", str), ("format", str)):
            if sec.has(key):
                if fema:
                    raise ConfigError(f"{path}: [record] {key}: not for the FEMA P695 suites (they are in g)")
                spec[key] = sec.get(key, kind)
        if sec.has("dt"):
            spec["dt"] = sec.get("dt", float, check=lambda v: v > 0, what="must be > 0")
    elif sec.has("path"):
        spec["path"] = sec.get("path", str)
        for key, kind in (("units", str), ("format", str)):
            if sec.has(key):
                spec[key] = sec.get(key, kind)
        if sec.has("dt"):
            spec["dt"] = sec.get("dt", float, check=lambda v: v > 0, what="must be > 0")
    else:
        spec["name"] = sec.get("name", str, "elcentro")
    sec.finish()
    return spec


def _read_cases(path, doc, building) -> tuple[int | None, dict[str, TMDCase]]:
    sec = _Section(path, "tmd", doc.get("tmd", {}))
    floor = sec.get("floor", int, None, check=lambda v: 1 <= v <= building.n_floors,
                    what=f"must be a floor number 1..{building.n_floors}")
    cases = {}
    for name in [k for k in sec.table if k != "floor"]:
        cases[name] = _read_case(sec.sub(name), name, building)
    sec.finish()
    return floor, cases


def _read_case(cs: _Section, name: str, building) -> TMDCase:
    """One damper case (a table with mass_t or mass_fraction, stiffness_MN_per_m, damping_MNs_per_m, source)."""
    if cs.has("mass_t") == cs.has("mass_fraction"):
        raise ConfigError(f"{cs.path}: [{cs.name}] give exactly one of mass_t, mass_fraction")
    pos = dict(check=lambda v: v > 0, what="must be > 0")
    if cs.has("mass_t"):
        frac = cs.get("mass_t", float, **pos) * TONNE / building.total_mass
    else:
        frac = cs.get("mass_fraction", float, **pos)
    kd = cs.get("stiffness_MN_per_m", float, **pos)
    cd = cs.get("damping_MNs_per_m", float, check=lambda v: v >= 0, what="must be >= 0")
    src = cs.get("source", str, "")
    cs.finish()
    return TMDCase(name, frac, kd, cd, src)


def _read_priors(path, doc) -> dict[str, dict]:
    if "priors" not in doc:
        return {}
    return _read_priors_table(path, doc["priors"], "priors")


def _read_priors_table(path, table, where: str) -> dict[str, dict]:
    """A priors table (``[priors]``, or a damper's ``[dampers.NAME.priors]``: ``where`` names it)."""
    sec = _Section(path, where, table)
    out = {}
    for name in list(sec.table):
        if name not in PARAM_NAMES:
            raise ConfigError(f"{path}: [{where}.{name}]: unknown parameter (known: {', '.join(PARAM_NAMES)})")
        ps = sec.sub(name)
        params = dict(ps.table)
        if "family" not in params:
            raise ConfigError(f"{path}: [{where}.{name}] family: missing (required)")
        fam = params.pop("family")
        try:
            make_prior(fam, **params)  # validate once; unknown keys and bad values are errors
        except PriorError as e:
            raise ConfigError(f"{path}: [{where}.{name}] {e}") from None
        out[name] = {"family": fam, **params}
    for name in PARAM_NAMES:
        if out and name not in out:
            raise ConfigError(f"{path}: missing section [{where}.{name}]")
    return out


def _triple(sec: _Section, key, default, positive):
    sec.used.add(key)
    if key not in sec.table:
        return default
    v = sec.table[key]
    if not isinstance(v, dict):
        raise ConfigError(f"{sec.where(key)}: expected a table {{m_d = .., k_d = .., c_d = ..}}")
    unknown = set(v) - set(PARAM_NAMES)
    if unknown:
        raise ConfigError(f"{sec.where(key)}.{sorted(unknown)[0]}: unknown parameter (known: {', '.join(PARAM_NAMES)})")
    out = []
    for i, p in enumerate(PARAM_NAMES):
        x = v.get(p, default[i])
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            raise ConfigError(f"{sec.where(key)}.{p}: expected a number, got {x!r}")
        if positive and not x > 0:
            raise ConfigError(f"{sec.where(key)}.{p} = {x!r}: must be > 0")
        out.append(float(x))
    return tuple(out)


def _read_sampler(path, doc) -> SamplerSettings:
    d = SamplerSettings()
    sec = _Section(path, "sampler", doc.get("sampler", {}))
    s = SamplerSettings(
        iterations=sec.get("iterations", int, d.iterations, check=lambda v: v >= 1, what="must be >= 1"),
        burn=sec.get("burn", float, d.burn, check=lambda v: 0 <= v < 1, what="must be in [0, 1)"),
        thin=sec.get("thin", int, d.thin, check=lambda v: v >= 1, what="must be >= 1"),
        chains=sec.get("chains", int, d.chains, check=lambda v: v >= 1, what="must be >= 1"),
        seed=sec.get("seed", int, d.seed, check=lambda v: 0 <= v <= 2 ** 63 - 1,
                     what="must be in 0 .. 2^63-1 (the run file stores it as a 64-bit integer)"),
        initial=_triple(sec, "initial", d.initial, positive=False),
        step=_triple(sec, "step", d.step, positive=True),
        adapt=sec.get("adapt", bool, d.adapt),
        bins=sec.get("bins", int, d.bins, check=lambda v: v >= 1, what="must be >= 1"),
    )
    sec.finish()
    return s


def check_nuts_setting(key: str, v, where: str):
    """A NUTS setting (``target_accept`` in (0, 1), ``max_treedepth`` an integer >= 1, ``init`` one of
    :data:`~tmd_bayes.inference.params.NUTS_INITS`); ``where`` names it in the error."""
    if key == "target_accept":
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 < float(v) < 1.0:
            raise ConfigError(f"{where} = {v!r}: must be a number between 0 and 1 (PyMC's default 0.8)")
        return float(v)
    if key == "max_treedepth":
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ConfigError(f"{where} = {v!r}: must be an integer >= 1 (PyMC's default 10)")
        return int(v)
    if not isinstance(v, str) or v not in NUTS_INITS:
        raise ConfigError(f"{where} = {v!r}: must be one of {', '.join(NUTS_INITS)}")
    return v


def _read_pymc(path, doc) -> dict:
    """``[pymc]``: draws and tune for the PyMC samplers, defaults filled in."""
    table = doc.get("pymc", {})
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: [pymc] must be a table")
    out = {key: default for key, (default, _) in PYMC_KEYS.items()}
    for key, v in table.items():
        if key in NUTS_KEYS:
            out[key] = check_nuts_setting(key, v, f"{path}: [pymc] {key}")
            continue
        if key not in PYMC_KEYS:
            raise ConfigError(f"{path}: [pymc] {key}: unknown key (known: {', '.join((*PYMC_KEYS, *NUTS_KEYS))})")
        lo = PYMC_KEYS[key][1]
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise ConfigError(f"{path}: [pymc] {key} = {v!r}: must be an integer >= {lo}")
        out[key] = v
    return out


KNOWN_SECTIONS = ("building", "record", "simulation", "tmd", "likelihood", "priors", "sampler", "pymc", "structure",
                  "calibration", "dampers", "ensemble")


def _read_structure(path, doc, building) -> dict:
    """``[structure]`` (priors on the building's multipliers) and ``[calibration]`` (the noise prior):
    ``{"structure": StructurePrior, "calibration": {"noise": prior}}``, entries only for the sections given."""
    from tmd_bayes.inference.structure_prior import structure_prior_from_config

    out = {}
    if "structure" in doc:
        if not isinstance(doc["structure"], dict):
            raise ConfigError(f"{path}: [structure] must be a table")
        try:
            out["structure"] = structure_prior_from_config(doc["structure"], building, where=f"{path}: [structure]")
        except ConfigError:
            raise
        except UserError as e:
            raise ConfigError(str(e)) from None
    if "calibration" in doc:
        sec = _Section(path, "calibration", doc["calibration"])
        cal = {}
        ns = sec.sub("noise_sigma_m_per_s2", required=False)
        if ns is not None:
            params = dict(ns.table)
            fam = params.pop("family", None)
            if fam is None:
                raise ConfigError(f"{path}: [calibration.noise_sigma_m_per_s2] family: missing (required)")
            try:
                prior = make_prior(fam, **params)
            except PriorError as e:
                raise ConfigError(f"{path}: [calibration.noise_sigma_m_per_s2] {e}") from None
            if prior.support[0] < 0:
                raise ConfigError(f"{path}: [calibration.noise_sigma_m_per_s2]: a noise σ must be > 0; the prior's "
                                  f"support starts at {prior.support[0]:g}")
            cal["noise"] = prior
        sec.finish()
        out["calibration"] = cal
    if "ensemble" in doc:
        out["ensemble"] = _read_ensemble(path, doc, out.get("structure"))
    return out


def _read_ensemble(path, doc, structure) -> dict:
    """``[ensemble]``: design the damper over S fixed draws of the uncertain building
    (:mod:`tmd_bayes.inference.building_ensemble`): ``{"draws": S, "seed": int, "from": None | Path}``
    (``from`` = "prior", the default, is None; else a calibration run file, resolved beside the model file)."""
    from tmd_bayes.inference.building_ensemble import DEFAULT_DRAWS, MAX_DRAWS

    sec = _Section(path, "ensemble", doc["ensemble"])
    if structure is None:
        raise ConfigError(f"{path}: [ensemble]: needs [structure] (the priors of the uncertain building to draw from)")
    draws = sec.get("draws", int, DEFAULT_DRAWS, check=lambda v: 1 <= v <= MAX_DRAWS,
                    what=f"must be between 1 and {MAX_DRAWS}")
    seed = sec.get("seed", int, 0, check=lambda v: v >= 0, what="must be >= 0")
    src = sec.get("from", str, "prior", check=lambda v: v.strip() != "", what="must be \"prior\" or a run file")
    sec.finish()
    if src == "prior":
        return {"draws": draws, "seed": seed, "from": None}
    p = Path(src)
    p = p if p.is_absolute() else Path(path).resolve().parent / p
    if not p.is_file():
        raise ConfigError(f"{path}: [ensemble] from = {src!r}: no such file ({p})")
    return {"draws": draws, "seed": seed, "from": p, "from_text": src}


def load_model(path: str | Path | None = None, *, overrides: dict | None = None,
               dampers_ok: bool = False) -> ModelConfig:
    """Read and validate a model file (default: ``models/paper_10story.toml``).

    Parameters
    ----------
    path : str or Path, optional
        The model file.
    overrides : dict, optional
        Dotted key -> value (``{"building.floors": 20}``), applied before validation
        (see :func:`apply_overrides`).
    dampers_ok : bool
        Accept a model with two or more dampers (``[dampers]``; :attr:`ModelConfig.dampers`).

    Raises
    ------
    ConfigError
        One line naming the file, the field and the problem.
    """
    if path is not None:
        from tmd_bayes.argcheck import need_path

        need_path("path", path)
    if overrides is not None and not isinstance(overrides, dict):
        raise TypeError(f"overrides must be a dict of dotted key -> value, got {type(overrides).__name__}")
    path = Path(path) if path is not None else default_model_path()
    if not path.exists():
        raise ConfigError(f"{path}: no such file")
    if path.is_dir():
        raise ConfigError(f"{path}: is a folder, not a model file")
    text = read_input_text(path, "model file", max_bytes=MAX_MODEL_BYTES, error=ConfigError)  # FIFO, device: refused
    return load_model_text(text, path, overrides=overrides, dampers_ok=dampers_ok)


def parse_model_text(text: str, path: str | Path) -> dict:
    """The TOML document of a model file's text (``path`` names it in errors)."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: TOML syntax error: {e}") from None


def load_model_text(text: str, path: str | Path, *, overrides: dict | None = None,
                    dampers_ok: bool = False) -> ModelConfig:
    """A model from the text of a model file; ``path`` names it in errors and anchors relative record paths.

    With ``overrides`` (dotted key -> value) the document is changed first and the model's ``text`` is the
    changed document written back as TOML (:func:`dump_toml`), so it describes the model exactly.
    """
    doc = parse_model_text(text, path)
    if overrides:
        doc = apply_overrides(doc, overrides, path)
        text = dump_toml(doc)
    return load_model_dict(doc, path, text=text, dampers_ok=dampers_ok)


def apply_overrides(doc: dict, overrides: dict, path: str | Path = "model") -> dict:
    """A copy of the TOML document ``doc`` with each dotted key set to its value.

    ``"sampler.iterations" = 2000`` sets ``doc["sampler"]["iterations"]``; missing tables on the way are
    created, a value that is in the way and is not a table is an error naming the key. Keys are split on
    dots only (model keys contain none). The result is validated by :func:`load_model_dict`, which names
    any unknown key or bad value.

    Raises
    ------
    ConfigError
        ``path: "a.b.c": ...`` for an empty key part or a non-table in the way.
    """
    import copy

    out = copy.deepcopy(doc)
    for key, value in overrides.items():
        parts = str(key).split(".")
        if not all(p.strip() for p in parts):
            raise ConfigError(f"{path}: {key!r}: not a dotted key of the model file (e.g. \"sampler.iterations\")")
        node = out
        for i, part in enumerate(parts[:-1]):
            nxt = node.setdefault(part, {})
            if not isinstance(nxt, dict):
                where = ".".join(parts[: i + 1])
                raise ConfigError(f"{path}: \"{key}\": {where} is a value ({nxt!r}), not a table")
            node = nxt
        node[parts[-1]] = copy.deepcopy(value)
    return out


def _toml_key(k: str) -> str:
    import re

    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else _toml_str(k)


def _toml_str(s: str) -> str:
    import json

    return json.dumps(s, ensure_ascii=False)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if v != v:
            return "nan"
        if v in (float("inf"), float("-inf")):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return _toml_str(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise ConfigError(f"cannot write {v!r} ({type(v).__name__}) as TOML")


def dump_toml(doc: dict) -> str:
    """TOML text of a document made of tables, arrays, strings, numbers and booleans.

    ``tomllib.loads(dump_toml(doc)) == doc`` (floats are written with ``repr``, so exactly); tables are
    written as ``[a.b]`` headers, a table inside an array inline.
    """
    lines: list[str] = []

    def table(prefix: list[str], t: dict):
        scalars = [(k, v) for k, v in t.items() if not isinstance(v, dict)]
        subs = [(k, v) for k, v in t.items() if isinstance(v, dict)]
        if prefix and (scalars or not subs):
            lines.append("[" + ".".join(_toml_key(p) for p in prefix) + "]")
        for k, v in scalars:
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
        if prefix and (scalars or not subs):
            lines.append("")
        for k, v in subs:
            table(prefix + [k], v)

    top = [(k, v) for k, v in doc.items() if not isinstance(v, dict)]
    for k, v in top:
        lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
    if top:
        lines.append("")
    table([], {k: v for k, v in doc.items() if isinstance(v, dict)})
    return "\n".join(lines).rstrip("\n") + "\n"


def load_model_dict(doc: dict, path: str | Path, *, text: str | None = None, dampers_ok: bool = False) -> ModelConfig:
    """Validate a model file's TOML document (``tomllib`` output); ``path`` names it in errors.

    ``text`` is kept as the model's ``text`` (default: the document written back as TOML). A model with two or
    more dampers (``[dampers]``) is an error unless ``dampers_ok`` (the commands that handle several dampers
    pass it).

    Raises
    ------
    ConfigError
        One line naming the file, the field and the problem.
    """
    path = Path(path)
    if text is None:
        text = dump_toml(doc)
    unknown = set(doc) - set(KNOWN_SECTIONS)
    if unknown:
        raise ConfigError(f"{path}: [{sorted(unknown)[0]}]: unknown section (known: {', '.join(KNOWN_SECTIONS)})")
    building = _read_building(path, doc)
    record_spec = _read_record(path, doc)
    sim = _Section(path, "simulation", doc.get("simulation", {}))
    method = sim.get("method", str, "rk4", check=lambda v: v in METHODS, what="must be one of " + ", ".join(METHODS))
    substeps = sim.get("substeps", int, 1, check=lambda v: v >= 1, what="must be >= 1")
    rho_inf = sim.get("rho_inf", float, DEFAULT_RHO_INF, check=lambda v: 0 <= v <= 1, what="must be in [0, 1]")
    sim.finish()
    floor, cases = _read_cases(path, doc, building)
    story_heights = _read_story_heights(path, doc)
    sigma, objective, aggregate = _read_likelihood(path, doc, story_heights, record_spec)
    priors = _read_priors(path, doc)
    sampler = _read_sampler(path, doc)
    pymc = _read_pymc(path, doc)
    structure = _read_structure(path, doc, building)
    dampers = _read_damper_set(path, doc, building, sampler, priors)
    if dampers is not None and dampers.k == 1 and not dampers.placed:  # one damper: today's single-damper fields
        d = dampers.dampers[0]
        floor, cases, priors = d.floor, dict(d.cases), (d.priors if d.priors is not None else priors)
        sampler = dataclasses.replace(sampler, initial=d.initial, step=d.step)
        dampers = None
    if dampers is not None and not dampers_ok:
        what = f"has {dampers.k} dampers" if dampers.k > 1 else "places its damper (floors = ...)"
        raise ConfigError(f"{path}: [dampers] {what}; this command models one damper on a fixed floor ([tmd]) "
                          f"so far (several or placed dampers: simulate, sample, report, bench; several on fixed floors: "
                          f"robust; a study takes one damper's floor "
                          f"as an axis, \"tmd.floor\" = \"all\")")
    return ModelConfig(str(path), text, building, record_spec, method, substeps, floor, cases, sigma, priors,
                       sampler, {"pymc": pymc, **structure}, rho_inf, aggregate, objective, story_heights,
                       dampers)


def _read_damper_set(path, doc, building, sampler, priors):
    """``[dampers]`` (:mod:`tmd_bayes.dampers_config`), read with this module's strict readers; a damper
    without its own priors takes the model's ``[priors]``."""

    from tmd_bayes.dampers_config import read_dampers

    ds = read_dampers(path, doc, building, section_cls=_Section,
                      case_reader=lambda cs, name: _read_case(cs, name, building),
                      priors_reader=_read_priors_table, triple_reader=_triple, sampler=sampler, error=ConfigError)
    if ds is None:
        return None
    specs = tuple(d if d.priors is not None else dataclasses.replace(d, priors=priors) for d in ds.dampers)
    return dataclasses.replace(ds, dampers=specs)


def model_from_text(text: str, path: str | Path, *, dampers_ok: bool = False) -> ModelConfig:
    """The model whose file text is ``text``, as if it were read from ``path`` (which need not exist any more).

    For a run whose model file has moved or gone (``tmd-bayes sample --resume``, reports): the run file stores
    the model's text (attrs ``model_toml``) and its path. A relative record path still resolves beside ``path``.

    Raises
    ------
    ConfigError
        As :func:`load_model`, naming ``path`` "(as stored in the run)"; ``dampers_ok`` as there.
    """
    import dataclasses
    import tempfile

    path = Path(path)
    with tempfile.TemporaryDirectory(prefix="tmd-bayes-model-") as d:
        tmp = Path(d) / (path.name or "model.toml")
        tmp.write_text(text, encoding="utf-8")
        try:
            model = load_model(tmp, dampers_ok=dampers_ok)
        except ConfigError as e:
            raise ConfigError(str(e).replace(str(tmp), f"{path} (as stored in the run)")) from None
    return dataclasses.replace(model, path=str(path))
