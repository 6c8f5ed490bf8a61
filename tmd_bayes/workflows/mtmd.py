"""Several dampers compared (``tmd-bayes mtmd-report``, ``reports/mtmd/``): 1, 2, 3 and 5 dampers sharing the
same total mass on the paper's 10-story building, under the FEMA P695 far-field suite and an uncertain building;
and a placement study with the floor-acceleration objective on the 20-story model.

Stages (each prints a line):

1. designs. K = 1: the H2-optimal damper of the whole mass ("tuned", :func:`tmd_bayes.design.baselines.h2_optimum`)
   and the Bayesian design; K > 1: the Bayesian design and the classical MTMD rule (:func:`classical_mtmd`). The
   Bayesian design is the paper's top-displacement posterior on El Centro (σ 0.2 m) over the K dampers'
   stiffnesses and dampings, every damper of mass b/K (equal shares, module note), by adapted MH; every draw's
   dampers are sorted by stiffness (the dampers are exchangeable, so the posterior is symmetric under relabelling:
   the sorted draws are its order statistics, which the chains can agree on), and the design is the posterior
   mean of the sorted draws. It is used only where the chains pass the convergence gate
   (:mod:`tmd_bayes.inference.gate`); where they do not, the page says so and only the rule's design stands for K.
2. every design on every suite record: peak and RMS top-floor displacement (the paper's RK4, the dense map of
   the assembled system, :func:`tmd_bayes.physics.multi_outputs.multi_histories`), peak floor acceleration and
   every damper's peak stroke; median and 84th percentile over the records (:class:`~tmd_bayes.design.robust.
   SuiteEvaluation`).
3. the uncertain building: S draws of a lognormal stiffness multiplier (σ 0.15, one for the whole building,
   :mod:`tmd_bayes.inference.structure_prior`) from a seed, El Centro on each: the probability that a design
   makes the peak (or RMS) worse than no damper on the same building, with its Monte Carlo standard error
   sqrt(p (1 - p) / S); and the detuning curve (the nominal building's stiffness times 0.7-1.3).
4. placement: the model ``models/paper_20story_placement.toml`` (one damper whose floor is a parameter, the
   floor-acceleration objective) sampled by the mixed MH of :mod:`tmd_bayes.inference.placement`; the posterior
   over floors (bar chart), gate-checked.

Equal shares: the top-displacement likelihood hardly tells how a fixed total mass is split between dampers of
nearly the same frequency (moving mass between them and retuning leaves the response almost unchanged), so
shares as parameters give a ridge that random-walk MH does not cross in this budget; the classical MTMD designs
(Igusa & Xu 1994) split the mass equally too, so the two designs of each K differ in tuning only.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path

import numpy as np

from tmd_bayes.design.baselines import den_hartog, first_mode, h2_optimum
from tmd_bayes.design.robust import SuiteEvaluation
from tmd_bayes.inference.gate import ESS_MIN, RHAT_MAX, bound_piles, check
from tmd_bayes.inference.likelihood import STATUS_OK, Likelihood
from tmd_bayes.inference.multi import MultiLikelihood
from tmd_bayes.inference.objective import Objective
from tmd_bayes.inference.priors import make_prior
from tmd_bayes.physics.multi_outputs import MultiOutputs, multi_histories
from tmd_bayes.physics.structure import MEGA, TMD, Building

__all__ = ["MTMDSettings", "MTMDDesign", "EqualShareLikelihood", "KCPrior", "classical_mtmd", "sort_blocks",
           "suite_detuning", "p_worse", "worse_indicator", "paired_difference", "reduction_stats", "finding_lines",
           "placement_lines", "mtmd", "write_page", "run_mtmd",
           "DEFAULT_OUT", "PLACEMENT_MODEL", "PAIR_PLACEMENT_MODEL", "sort_placed", "floor_set_table",
           "run_set_placement", "set_placement_lines"]

DEFAULT_OUT = "reports/mtmd"
PLACEMENT_MODEL = "paper_20story_placement.toml"
PAIR_PLACEMENT_MODEL = "paper_20story_two_placement.toml"


@dataclass(frozen=True)
class MTMDSettings:
    """Scale of the report: damper counts, total mass fraction, MH (iterations per chain for K <= 2, times K / 2
    beyond: 2K parameters mix more slowly; burn-in, chains), the uncertain building (draws, σ of the log
    stiffness multiplier), the detuning grids (El Centro: fine; the suite: coarse, every point is the whole suite
    for every design), the placement runs (iterations per chain, chains, the probability of a floor move; the
    two-damper run's burn-in fraction and whether its θ move adapts)."""

    counts: tuple = (1, 2, 3, 5)
    mass_fraction: float = 0.03
    iterations: int = 6_000
    chains: int = 4
    burn: float = 0.25
    seed: int = 20230501
    draws: int = 400
    stiffness_sigma: float = 0.15
    multipliers: tuple = tuple(float(x) for x in np.round(np.linspace(0.7, 1.3, 25), 6))
    suite_multipliers: tuple = (0.7, 0.8, 0.9, 1.0, 1.1, 1.2, 1.3)
    placement_iterations: int = 30_000
    placement_chains: int = 4
    placement_floor_move: float = 0.5
    pair_placement_burn: float = 0.5
    pair_placement_adapt: bool = True
    quick: bool = False
    processes: int | None = None

    def iterations_for(self, k: int) -> int:
        """MH iterations per chain for K dampers."""
        return int(round(self.iterations * max(1.0, k / 2.0)))

    def quick_scale(self) -> "MTMDSettings":
        """A small run (tests, trying things out): nothing of it is a finding unless its gate passes."""
        return replace(self, iterations=1500, draws=40, multipliers=(0.7, 0.85, 1.0, 1.15, 1.3),
                       suite_multipliers=(0.7, 1.0, 1.3),
                       placement_iterations=600, placement_chains=2, quick=True)


# ---- the designs ------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class EqualShareLikelihood:
    """The paper's top-displacement log-likelihood of K dampers on one floor, each of mass ``mass_fraction`` / K
    of the building's, over θ = (k_d,1, c_d,1, ..., k_d,K, c_d,K) in MN/m and MN·s/m.

    K = 1 runs the single-damper :class:`~tmd_bayes.inference.likelihood.Likelihood`, K = 2 the rank-K modal
    path (:class:`~tmd_bayes.inference.multi.MultiLikelihood`), K >= 3 the dense rows of
    :class:`~tmd_bayes.physics.multi_outputs.MultiOutputs` (K dampers of nearly one frequency on one floor have
    nearly repeated eigenvalues, where the modal path falls back to a dense map anyway).
    """

    building: Building
    record: object
    k: int
    floor: int | None = None
    mass_fraction: float = 0.03
    sigma: float = 0.2
    substeps: int = 1
    inner: object = field(init=False, repr=False)

    def __post_init__(self):
        fl = self.building.n_floors if self.floor is None else int(self.floor)
        object.__setattr__(self, "floor", fl)
        if self.k == 1:
            inner = Likelihood(self.building, self.record, self.sigma, fl, self.substeps)
        elif self.k == 2:
            inner = MultiLikelihood(self.building, self.record, (fl,) * self.k, self.sigma, self.substeps)
        else:
            inner = MultiOutputs(self.building, self.record, (fl,) * self.k, Objective.paper(self.sigma),
                                 self.substeps)
        object.__setattr__(self, "inner", inner)

    @property
    def mass_each(self) -> float:
        """Each damper's mass fraction."""
        return self.mass_fraction / self.k

    def full_theta(self, theta) -> np.ndarray:
        """θ (2K,) -> (K, 3) rows (m_d fraction, k_d MN/m, c_d MN·s/m)."""
        kc = np.asarray(theta, dtype=float).reshape(self.k, 2)
        return np.column_stack([np.full(self.k, self.mass_each), kc])

    def evaluate(self, theta) -> tuple[float, int]:
        """(log-likelihood, status) of θ; -inf outside the support (a stiffness <= 0, a damping < 0)."""
        th = self.full_theta(theta)
        if not (np.all(np.isfinite(th)) and np.all(th[:, 1] > 0) and np.all(th[:, 2] >= 0)):
            return -math.inf, 1
        if self.k <= 2:
            return self.inner.evaluate(th.ravel())
        si = th * np.array([self.building.total_mass, MEGA, MEGA])
        ss, _, st = self.inner.run(si)
        if st != STATUS_OK or not math.isfinite(ss):
            return -math.inf, int(st) if st != STATUS_OK else 3
        return -0.5 * ss, STATUS_OK


@dataclass(frozen=True)
class KCPrior:
    """Independent priors on each damper's k_d and c_d (θ of :class:`EqualShareLikelihood`): truncated normals
    with means ``k_mu`` / K and ``c_mu`` / K and standard deviations ``k_rel`` and ``c_rel`` times those means,
    so K = 1 is the paper's prior (3.7 ± 1.5 MN/m, 0.197 ± 0.10 MN·s/m) and K dampers of the same frequency
    share its stiffness and damping."""

    k: int
    k_mu: float = 3.7129
    c_mu: float = 0.197
    k_rel: float = 0.4
    c_rel: float = 0.5

    @cached_property
    def priors(self) -> tuple:
        """The (k_d, c_d) priors of one damper."""
        km, cm = self.k_mu / self.k, self.c_mu / self.k
        return (make_prior("truncnormal", mu=km, sd=self.k_rel * km), make_prior("truncnormal", mu=cm,
                                                                                 sd=self.c_rel * cm))

    def logpdf(self, theta) -> float:
        """log prior density of θ (2K,) (-inf outside the support)."""
        pk, pc = self.priors
        kc = np.asarray(theta, dtype=float).reshape(self.k, 2)
        return float(sum(pk.logpdf1(float(a)) + pc.logpdf1(float(b)) for a, b in kc))

    def names(self) -> tuple:
        return tuple(f"{p}_{i + 1}" for i in range(self.k) for p in ("k_d", "c_d"))

    def supports(self) -> np.ndarray:
        pk, pc = self.priors
        return np.array([pk.support, pc.support] * self.k, dtype=float)


def sort_blocks(draws, k: int) -> np.ndarray:
    """Draws (..., 2K) of (k_d, c_d) blocks with each draw's blocks sorted by k_d (the order statistics of
    exchangeable dampers)."""
    d = np.asarray(draws, dtype=float)
    b = d.reshape(d.shape[:-1] + (k, 2))
    idx = np.argsort(b[..., 0], axis=-1)
    return np.take_along_axis(b, idx[..., None], axis=-2).reshape(d.shape)


def classical_mtmd(building: Building, mass_fraction: float, k: int, floor: int | None = None) -> tuple:
    """The classical MTMD rule of this report: K dampers of equal mass on ``floor``, frequencies spread
    uniformly over ω_c (1 - Δ/2) .. ω_c (1 + Δ/2) around Den Hartog's frequency ω_c = ω_1 / (1 + μ) of the
    total mass ratio μ (to the first mode's modal mass at that floor), total width Δ = sqrt(μ), and each damper
    Den Hartog's damping ratio of its own mass ratio μ / K. The uniform spread is Igusa & Xu (1994)'s and
    Zuo & Nayfeh (2004)'s layout; Δ and the damping are a stated rule, not their optimised values. K = 1 is
    Den Hartog's damper. Returns a tuple of :class:`~tmd_bayes.physics.structure.TMD` (SI), lowest frequency
    first."""
    mode = first_mode(building, floor)
    m_tot = mass_fraction * building.total_mass
    mu = m_tot / mode.modal_mass
    f_c, _ = den_hartog(mu)
    wc = float(f_c) * mode.omega
    _, zeta = den_hartog(mu / k)
    delta = math.sqrt(mu)
    rel = np.zeros(1) if k == 1 else np.linspace(-0.5, 0.5, k) * delta
    mi = m_tot / k
    fl = building.n_floors if floor is None else int(floor)
    return tuple(TMD(mi, mi * (wc * (1 + r)) ** 2, 2.0 * float(zeta) * mi * wc * (1 + r), fl) for r in rel)


@dataclass
class MTMDDesign:
    """One design: label, K, source (``tuned``, ``mh``, ``rule``), its dampers (SI), the gate (MH only) and
    what the page may say of it."""

    label: str
    k: int
    source: str
    tmds: tuple
    gate: object = None
    note: str = ""

    @property
    def usable(self) -> bool:
        """A rule's or an optimiser's design always; an MH design only when its gate is earned."""
        return self.source != "mh" or (self.gate is not None and self.gate.earned)

    def thetas(self, total_mass: float) -> np.ndarray:
        """(K, 3) rows (m_d fraction, k_d MN/m, c_d MN·s/m)."""
        return np.array([[t.mass / total_mass, t.stiffness / MEGA, t.damping / MEGA] for t in self.tmds])


def _summary(idata, names):
    import warnings

    import arviz as az

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return az.summary(idata, var_names=list(names), kind="all", round_to="none")


def mh_design(building, record, k: int, s: MTMDSettings, *, floor=None, sigma: float = 0.2, progress=False):
    """The Bayesian design of K equal-share dampers (module doc): (MTMDDesign, arviz summary, sorted draws)."""
    import arviz as az

    from tmd_bayes.inference.mh import MHSettings, run_chains

    lk = EqualShareLikelihood(building, record, k, floor, s.mass_fraction, sigma)
    prior = KCPrior(k)
    start = np.array([[t.stiffness / MEGA, t.damping / MEGA] for t in classical_mtmd(building, s.mass_fraction, k,
                                                                                        floor)]).ravel()
    pk, pc = prior.priors
    step = np.tile([0.05 * pk.mu, 0.1 * pc.mu], k)
    settings = MHSettings(iterations=s.iterations_for(k), burn=float(s.burn), thin=1, step=tuple(step), adapt=True)
    res = run_chains(lk.evaluate, prior, tuple(start), settings, int(s.seed) + k, int(s.chains),
                     processes=s.processes, progress=progress)
    n = min(r.draws.shape[0] for r in res)
    draws = sort_blocks(np.stack([r.draws[:n] for r in res]), k)
    names = prior.names()
    idata = az.from_dict(posterior={nm: draws[:, :, i] for i, nm in enumerate(names)})
    summ = _summary(idata, names)
    g = check(summ, params=names, sampler="mh", iterations=s.iterations_for(k), adapt=True)
    bounds = tuple(b for b in bound_piles(draws.reshape(-1, len(names)), prior.supports(), names=names))
    g = replace(g, bounds=bounds)
    mean = draws.reshape(-1, len(names)).mean(axis=0).reshape(k, 2)
    fl = building.n_floors if floor is None else int(floor)
    mi = s.mass_fraction / k * building.total_mass
    tmds = tuple(TMD(mi, a * MEGA, b * MEGA, fl) for a, b in mean)
    rate = float(np.mean([r.acceptance_rate for r in res]))
    return MTMDDesign(f"K={k} MH", k, "mh", tmds, g, note=f"acceptance {rate:.2f}"), summ, draws


# ---- evaluation -------------------------------------------------------------------------------------------

def response(building, tmds, record) -> dict:
    """Peak and RMS top-floor displacement (m), the largest peak floor acceleration (m/s^2) and each damper's
    peak stroke (m) of ``tmds`` (a tuple, possibly empty) under ``record``; NaN where RK4 is unstable."""
    names = ["top_displacement", "acceleration"] + (["stroke"] if tmds else [])
    out, st = multi_histories(building, tuple(tmds), record, names)
    if st != STATUS_OK:
        return {"peak": np.nan, "rms": np.nan, "acc": np.nan, "stroke": np.full(len(tmds), np.nan)}
    y = out["top_displacement"][:, 0]
    return {"peak": float(np.max(np.abs(y))), "rms": float(np.sqrt(np.mean(y * y))),
            "acc": float(np.max(np.abs(out["acceleration"]))),
            "stroke": np.max(np.abs(out["stroke"]), axis=0) if tmds else np.zeros(0)}


def _evaluate(building_of, designs, records):
    """peak, rms, acc (D + 1, R) and the largest stroke (D + 1, R) over ``records`` (index r -> building
    ``building_of(r)``), design 0 = no damper."""
    D, R = len(designs) + 1, len(records)
    out = {q: np.full((D, R), np.nan) for q in ("peak", "rms", "acc", "stroke")}
    for r, rec in enumerate(records):
        b = building_of(r)
        for d, tm in enumerate([()] + [x.tmds for x in designs]):
            res = response(b, tm, rec)
            for q in ("peak", "rms", "acc"):
                out[q][d, r] = res[q]
            out["stroke"][d, r] = float(np.max(res["stroke"])) if len(res["stroke"]) else np.nan
    return out


def worse_indicator(with_damper, without) -> np.ndarray:
    """Per draw: True where the response with the damper exceeds the response without it on the same draw (NaN
    draws, RK4 unstable, count as worse)."""
    a = np.asarray(with_damper, dtype=float)
    b = np.asarray(without, dtype=float)
    return ~(a <= b)


def suite_detuning(building: Building, designs, records, multipliers) -> dict:
    """The detuning curve under a record suite: {multiplier: :func:`reduction_stats` rows of the designs (no
    damper's row dropped)} when the building's story stiffnesses are ``multiplier`` times ``building``'s, every
    design (tuned to the nominal building) and no damper on every record."""
    out = {}
    for m in multipliers:
        bm = Building(building.masses, building.stiffnesses * float(m), building.dampings)
        e = _evaluate(lambda r: bm, designs, records)
        out[float(m)] = reduction_stats(e["peak"], e["rms"])[1:]
    return out


def p_worse(with_damper, without) -> tuple[float, float]:
    """(P, its Monte Carlo standard error) that the response with the damper exceeds the response without it on
    the same draw: the fraction of draws, sqrt(P (1 - P) / S); NaN draws (RK4 unstable) count as worse."""
    worse = worse_indicator(with_damper, without)
    p = float(np.mean(worse))
    return p, math.sqrt(p * (1.0 - p) / worse.size)


def paired_difference(worse_a, worse_b) -> tuple[float, float]:
    """(P_a - P_b, its paired Monte Carlo standard error) of two designs' worse-indicators on the SAME draws
    (buildings and records): the mean of the per-draw difference w_a - w_b and sd(w_a - w_b) / sqrt(S) (sd with
    divisor S, as sqrt(P (1 - P) / S)). Designs that fail on the same draws have a difference that varies less
    than the two fractions do, so this is the comparison's standard error, not hypot of the two."""
    a = np.asarray(worse_a, dtype=float)
    b = np.asarray(worse_b, dtype=float)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"paired indicators need one shape (S,): got {a.shape} and {b.shape}")
    d = a - b
    return float(d.mean()), float(d.std() / math.sqrt(d.size))


def reduction_stats(peak, rms) -> list[dict]:
    """Per design row (row 0 = no damper) of peak and RMS (D, R): the reduction of the median and of the 84th
    percentile over the columns against no damper (:meth:`tmd_bayes.design.robust.SuiteEvaluation.summary`)."""
    ev = SuiteEvaluation(["none"] + [f"d{i}" for i in range(1, len(peak))], [None] * len(peak), [], np.asarray(peak),
                         np.asarray(rms))
    return ev.summary()


@dataclass
class MTMDResult:
    """Everything the page shows."""

    settings: MTMDSettings
    designs: list
    excluded: list
    summaries: dict
    suite_name: str
    n_records: int
    record_ids: list
    suite: dict
    suite_stats: list
    draws: dict
    draw_stats: list
    worse: list
    detuning: dict
    placement: dict | None
    timings: dict = field(default_factory=dict)
    command: str = ""
    suite_detuning: dict = field(default_factory=dict)
    pair_placement: dict | None = None


def _log(msg, stream):
    print(msg, file=stream or sys.stdout, flush=True)


def mtmd(model, s: MTMDSettings, *, placement_model=None, pair_placement_model=None, progress=False,
         stream=None) -> MTMDResult:
    """Run every stage of the module doc for ``model`` (the paper's 10-story model: building and record)."""
    from tmd_bayes.inference.building_ensemble import building_draws
    from tmd_bayes.inference.structure_prior import structure_prior_from_config
    from tmd_bayes.physics.suites import load_fema

    t0 = time.time()
    timings = {}
    b, rec = model.building, model.record()
    designs, excluded, summaries = [], [], {}
    mt = s.mass_fraction * b.total_mass
    h2 = h2_optimum(b, mt)
    designs.append(MTMDDesign("K=1 tuned (H2)", 1, "tuned", (TMD(mt, h2.theta[1] * MEGA, h2.theta[2] * MEGA,
                                                                    b.n_floors),)))
    for k in s.counts:
        t = time.time()
        d, summ, _ = mh_design(b, rec, k, s, progress=progress)
        summaries[k] = summ
        _log(f"K={k}: MH {s.chains} x {s.iterations_for(k):,} iterations in {time.time() - t:.0f} s: {d.gate.verdict()} "
             f"(max R-hat {d.gate.max_rhat:.3f}, min bulk ESS {d.gate.min_ess:.0f})", stream)
        (designs if d.usable else excluded).append(d)
        if k > 1:
            designs.append(MTMDDesign(f"K={k} rule", k, "rule", classical_mtmd(b, s.mass_fraction, k)))
    timings["designs"] = time.time() - t0
    designs.sort(key=lambda x: (x.k, {"tuned": 0, "mh": 1, "rule": 2}[x.source]))

    t = time.time()
    suite = load_fema(progress=progress)
    ev = _evaluate(lambda r: b, designs, suite.records)
    stats = reduction_stats(ev["peak"], ev["rms"])
    timings["suite"] = time.time() - t
    _log(f"suite: {len(designs)} designs on {len(suite.records)} records in {timings['suite']:.0f} s", stream)
    t = time.time()
    sdet = suite_detuning(b, designs, suite.records, s.suite_multipliers)
    timings["suite detuning"] = time.time() - t
    _log(f"suite detuning: {len(s.suite_multipliers)} multipliers x {len(suite.records)} records in "
         f"{timings['suite detuning']:.0f} s", stream)

    t = time.time()
    sp = structure_prior_from_config({"stiffness_scale": {"family": "lognormal", "mu": 0.0,
                                                          "sigma": float(s.stiffness_sigma)}}, b)
    x = building_draws(sp, s.draws, s.seed)
    blds = [sp.building(xi) for xi in x]
    dr = _evaluate(lambda r: blds[r], designs, [rec] * len(blds))
    dstats = reduction_stats(dr["peak"], dr["rms"])
    # each building draw also meets one suite record, drawn uniformly from the same seed (building and ground
    # motion both uncertain)
    pick = np.random.default_rng(np.random.SeedSequence([int(s.seed), 23])).integers(len(suite.records),
                                                                                      size=len(blds))
    ds_ = _evaluate(lambda r: blds[r], designs, [suite.records[i] for i in pick])
    worse = [{"peak": p_worse(dr["peak"][d], dr["peak"][0]), "rms": p_worse(dr["rms"][d], dr["rms"][0]),
              "peak_suite": p_worse(ds_["peak"][d], ds_["peak"][0]), "rms_suite": p_worse(ds_["rms"][d], ds_["rms"][0]),
              "peak_suite_worse": worse_indicator(ds_["peak"][d], ds_["peak"][0])}
             for d in range(1, len(designs) + 1)]
    curve = {}
    for m in s.multipliers:
        bm = Building(b.masses, b.stiffnesses * m, b.dampings)
        e = _evaluate(lambda r: bm, designs, [rec])
        curve[m] = (1.0 - e["peak"][1:, 0] / e["peak"][0, 0], 1.0 - e["rms"][1:, 0] / e["rms"][0, 0])
    timings["uncertain"] = time.time() - t
    _log(f"uncertain building: {s.draws} stiffness draws and {len(s.multipliers)} multipliers in "
         f"{timings['uncertain']:.0f} s", stream)

    placement = None
    if placement_model is not None:
        t = time.time()
        placement = run_placement(placement_model, s)
        timings["placement"] = time.time() - t
        _log(f"placement: {placement['model']} in {timings['placement']:.0f} s: {placement['gate'].verdict()}",
             stream)
    pair = None
    if pair_placement_model is not None:
        t = time.time()
        pair = run_set_placement(pair_placement_model, s)
        timings["placement K=2"] = time.time() - t
        _log(f"placement of {pair['k']} dampers: {pair['model']} in {timings['placement K=2']:.0f} s: "
             f"{pair['gate'].verdict()}", stream)
    timings["total"] = time.time() - t0
    return MTMDResult(s, designs, excluded, summaries, suite.name, len(suite.records),
                      [r.name for r in suite.records], ev, stats,
                      {"x": x, "record": pick, **dr}, dstats, worse, curve, placement, timings,
                      suite_detuning=sdet, pair_placement=pair)


def run_placement(model, s: MTMDSettings) -> dict:
    """The placement posterior of ``model`` (its [dampers] with candidate floors): the run, each placed damper's
    floor table, the gate over its continuous parameters and floors."""
    from tmd_bayes.inference.multi_run import sample_placement
    from tmd_bayes.report.placement import floor_tables

    idata = sample_placement(model, chains=s.placement_chains, iterations=s.placement_iterations, seed=s.seed,
                             floor_move=s.placement_floor_move)
    ds = model.dampers
    cands = {d.name: d.candidates for d in ds.dampers if d.candidates}
    names = [v for v in idata.posterior.data_vars if not v.startswith("floor_")]
    floors = [f"floor_{n}" for n in cands]
    summ = _summary(idata, names + floors)
    g = check(summ, params=tuple(names + floors), sampler="mh", iterations=int(s.placement_iterations), adapt=False)
    return {"model": Path(model.path).name, "idata": idata, "tables": floor_tables(idata, cands), "gate": g,
            "summary": summ, "objective": model.objective.describe(), "n_floors": model.building.n_floors,
            "names": names}


def sort_placed(floors, values: dict) -> tuple:
    """Exchangeable placed dampers labelled by order: each draw's K dampers sorted by the first entry of
    ``values`` (the mass), heaviest first, and on equal masses by floor (lowest first). ``floors`` (..., K);
    ``values`` {name: (..., K)}. Returns (the sorted floors, {name: sorted values}). (Sorting by floor instead
    would mix the dampers' roles, a heavy first-mode damper and a light one, wherever both hang high.)"""
    f = np.asarray(floors)
    keys = list(values)
    key = -np.asarray(values[keys[0]], dtype=float) if keys else np.zeros(f.shape)
    idx = np.lexsort((f, key), axis=-1)
    return (np.take_along_axis(f, idx, axis=-1),
            {k: np.take_along_axis(np.asarray(v), idx, axis=-1) for k, v in values.items()})


def floor_set_table(floors) -> dict:
    """{(f_1 <= ... <= f_K): posterior probability} of the unordered floor sets of the kept draws (``floors``
    (..., K), the dampers in any order; all chains pooled), most probable first (ties: lower floors first); only
    sets that some draw visited."""
    f = np.sort(np.asarray(floors).reshape(-1, np.shape(floors)[-1]), axis=1)
    sets, counts = np.unique(f, axis=0, return_counts=True)
    order = sorted(range(len(sets)), key=lambda i: (-counts[i], tuple(sets[i])))
    return {tuple(int(x) for x in sets[i]): float(counts[i] / f.shape[0]) for i in order}


ORDER_NAMES = ("heavier", "lighter")


def order_names(k: int) -> tuple:
    """Labels of the sorted dampers: heavier, lighter for two; d1 (heaviest) .. dK beyond."""
    return ORDER_NAMES if k == 2 else tuple(f"d{i + 1}" for i in range(k))


def run_set_placement(model, s: MTMDSettings) -> dict:
    """The joint placement posterior of a model whose K >= 2 dampers all have candidate floors and are
    exchangeable (the same candidates and priors): the mixed MH run (burn-in ``pair_placement_burn`` of the run,
    the θ move adapted in its second half, :func:`tmd_bayes.inference.placement.run_placement_chain`); each draw's
    dampers sorted by mass (:func:`sort_placed`); the table of the unordered floor sets
    (:func:`floor_set_table`); each sorted damper's floor marginal; the gate over the sorted parameters and
    floors (a gate over the labelled ones would fail on label switching, which is no failure)."""
    import arviz as az

    from tmd_bayes.inference.multi_run import sample_placement
    from tmd_bayes.inference.placement import floor_posterior

    ds = model.dampers
    if ds.k < 2 or not all(d.candidates for d in ds.dampers):
        raise ValueError(f"{model.path}: the set placement needs two or more dampers, each with candidate floors")
    d0 = ds.dampers[0]
    if any(d.candidates != d0.candidates or d.priors != d0.priors for d in ds.dampers[1:]):
        raise ValueError(f"{model.path}: the dampers are not exchangeable (their candidate floors or priors "
                         f"differ), so their unordered floor set is not their posterior")
    idata = sample_placement(model, chains=s.placement_chains, iterations=s.placement_iterations, seed=s.seed,
                             floor_move=s.placement_floor_move, burn=s.pair_placement_burn,
                             adapt=s.pair_placement_adapt)
    post = idata.posterior
    nm = [d.name for d in ds.dampers]
    fl = np.stack([post[f"floor_{n}"].values for n in nm], axis=-1)
    vals = {q: np.stack([post[f"{q}_{n}"].values for n in nm], axis=-1) for q in ("m_d", "k_d", "c_d")
            if f"{q}_{nm[0]}" in post}
    sfl, svals = sort_placed(fl, vals)
    labels = order_names(ds.k)
    sp = {f"floor_{lab}": sfl[..., i] for i, lab in enumerate(labels)}
    for q, v in svals.items():
        for i, lab in enumerate(labels):
            sp[f"{q}_{lab}"] = v[..., i]
    sorted_idata = az.from_dict(posterior=sp)
    names = [v for v in sp if not v.startswith("floor_")]
    floors = [f"floor_{lab}" for lab in labels]
    summ = _summary(sorted_idata, names + floors)
    g = check(summ, params=tuple(names + floors), sampler="mh", iterations=int(s.placement_iterations), adapt=False)
    sets = floor_set_table(sfl)
    tables = {lab: floor_posterior(sfl[..., i], d0.candidates) for i, lab in enumerate(labels)}
    # each floor set's conditional posterior means of the sorted dampers' parameters
    flat = sfl.reshape(-1, ds.k)
    cond = {}
    for key in list(sets)[:10]:
        sel = np.all(np.sort(flat, axis=1) == np.array(key), axis=1)
        cond[key] = {q: v.reshape(-1, ds.k)[sel].mean(axis=0) for q, v in svals.items()}
        ordered, n_o = np.unique(flat[sel], axis=0, return_counts=True)  # the heavier damper's floor first
        cond[key]["floor"] = tuple(int(f) for f in ordered[int(np.argmax(n_o))])
    return {"model": Path(model.path).name, "idata": idata, "sorted": sorted_idata, "sets": sets,
            "tables": tables, "conditional": cond, "gate": g, "summary": summ,
            "objective": model.objective.describe(), "n_floors": model.building.n_floors, "k": ds.k,
            "labels": labels, "mass_budget": ds.mass_budget}


# ---- the page's sentences ---------------------------------------------------------------------------------

def _pct(x) -> str:
    return "nan" if not np.isfinite(x) else f"{100 * x:.1f} %"


def _p(pse) -> str:
    """A probability with its Monte Carlo standard error; none of S: the rule-of-three 95 % upper bound."""
    p, se = pse
    if p == 0.0 and se == 0.0:
        return "0 (none of the draws; 95 % upper bound about 3/S)"
    return f"{p:.3f} ± {se:.3f}"


def _pp(x) -> str:
    return f"{100 * x + 0.0:+.1f} points"  # + 0.0: no "-0.0"


def finding_lines(designs, stats, worse, excluded, n_records: int, draws: int) -> list[str]:
    """The page's plain sentences: each design with K > 1 against the single tuned damper (suite median peak and
    RMS reductions, P(worse) on the uncertain building), signs computed; for an MH design excluded by the gate,
    that it is not a finding. ``stats``: :func:`reduction_stats` rows (row 0 no damper), ``worse``: per design
    {"peak_suite": (p, se), "peak_suite_worse": its per-draw worse-indicator (S,)}: the comparison of P(peak
    worse) with the single tuned damper's is paired (:func:`paired_difference`), since both are on the same
    draws."""
    lines = []
    for d in excluded:
        g = d.gate
        lines.append(f"K = {d.k}: the MH design did NOT pass the convergence gate ({g.verdict()}; max R-hat "
                     f"{g.max_rhat:.3f} vs {RHAT_MAX}, min bulk ESS {g.min_ess:.0f} vs {ESS_MIN}); it is not shown "
                     f"and not a finding: K = {d.k} is represented by the classical MTMD rule only.")
    ref = next((i for i, d in enumerate(designs) if d.source == "tuned"), None)
    if ref is None:
        return lines
    r0 = stats[ref + 1]
    for i, d in enumerate(designs):
        if d.k == 1 and d.source == "tuned":
            continue
        r = stats[i + 1]
        dp = round(r["peak_median_reduction"] - r0["peak_median_reduction"], 3)  # as printed: 0.1 points
        dr = round(r["rms_median_reduction"] - r0["rms_median_reduction"], 3)
        word = "more" if dp > 0 else ("less" if dp < 0 else "the same to 0.1 points")
        what = "the MH posterior-mean design (gate passed)" if d.source == "mh" else "the classical MTMD rule"
        pw, pw0 = worse[i]["peak_suite"], worse[ref]["peak_suite"]
        diff, se = paired_difference(worse[i]["peak_suite_worse"], worse[ref]["peak_suite_worse"])
        within = abs(diff) <= 2.0 * se
        cmp_ = ("worse on exactly the same draws (paired difference 0)" if diff == 0.0 and se == 0.0 else
                f"difference {diff:+.3f} ± {se:.3f} (paired: the same draws), "
                + ("within two paired standard errors: not distinguished by these draws" if within else
                   ("lower" if diff < 0 else "higher") + " by more than two paired standard errors"))
        lines.append(f"{d.label} ({what}): over the {n_records} suite records the median peak drops "
                     f"{_pct(r['peak_median_reduction'])} ({_pp(dp)} vs the single tuned damper: {word}), the "
                     f"median RMS {_pct(r['rms_median_reduction'])} ({_pp(dr)}); on {draws} uncertain buildings, "
                     f"each under a suite record, P(peak worse than no damper) = {_p(pw)} (single tuned: "
                     f"{_p(pw0)}; {cmp_}).")
    return lines


def placement_lines(pl: dict) -> list[str]:
    """The placement section's sentences: the gate first; the most probable floor of each placed damper as a
    finding only where the gate is earned."""
    g = pl["gate"]
    out = []
    for name, tab in pl["tables"].items():
        best = max(tab, key=tab.get)
        top = pl["n_floors"]
        if g.earned:
            where = "the top floor" if best == top else f"floor {best}, not the top floor ({top})"
            out.append(f"Damper {name}: the placement posterior puts the most probability on {where}: "
                       f"P(floor {best}) = {tab[best]:.3f}; P(top floor) = {tab.get(top, 0.0):.3f}.")
        else:
            out.append(f"Damper {name}: NOT CONVERGED ({g.verdict()}; max R-hat {g.max_rhat:.3f}, min bulk ESS "
                       f"{g.min_ess:.0f}): the bar chart describes the draws, not the placement posterior; the "
                       f"most-visited floor ({best}, {tab[best]:.3f} of the draws) is not a finding.")
    return out


def _set_text(key) -> str:
    return " and ".join(str(f) for f in key) if len(set(key)) > 1 else f"{key[0]} (all {len(key)} dampers)"


def set_placement_lines(pl: dict) -> list[str]:
    """The K-damper placement's sentences: the most probable unordered floor set (and the next ones) as a
    finding only where the gate (over the sorted dampers' parameters and floors) is earned."""
    g = pl["gate"]
    sets = list(pl["sets"].items())
    best, pb = sets[0]
    k = pl["k"]
    if not g.earned:
        return [f"The {k} dampers: NOT CONVERGED ({g.verdict()}; max R-hat {g.max_rhat:.3f}, min bulk ESS "
                f"{g.min_ess:.0f}): the table and bar charts describe the draws, not the placement posterior; the "
                f"most-visited floors ({_set_text(best)}, {pb:.3f} of the draws) are not a finding."]
    nxt = "; ".join(f"floors {_set_text(key)}: {p:.3f}" for key, p in sets[1:4])
    out = [f"The {k} dampers (exchangeable: the posterior of the unordered set of floors): the most probable "
           f"placement is floors {_set_text(best)}, P = {pb:.3f}" + (f"; next {nxt}." if nxt else ".")]
    cond = pl.get("conditional", {}).get(best)
    if cond is not None and "m_d" in cond:
        out.append(f"On floors {_set_text(best)} the posterior-mean masses are "
                   + ", ".join(f"{m:.4f}" for m in cond["m_d"]) + " of the building's (heavier first; floors "
                   + ", ".join(str(f) for f in cond["floor"]) + "), "
                   "stiffnesses " + ", ".join(f"{x:.3f}" for x in cond["k_d"]) + " MN/m.")
    for lab, tab in pl["tables"].items():
        fb = max(tab, key=tab.get)
        out.append(f"The {lab} damper's most probable floor: {fb} (P = {tab[fb]:.3f}).")
    return out


# ---- the page ---------------------------------------------------------------------------------------------

DESIGN_HEADER = ["K", "design", "source", "gate", "floor", "m_d each [-]", "k_d [MN/m]", "c_d [MN·s/m]",
                 "f_d / f_1 [-]"]
TABLE_HEADER = ["K", "design", "source", "suite peak red. (median)", "suite peak red. (84th)",
                "suite RMS red. (median)", "suite RMS red. (84th)", "P(peak worse)", "se", "P(RMS worse)", "se",
                "P(peak worse), El Centro", "se", "uncertain peak red. (median)", "gate",
                "P(peak worse) - tuned's (paired)", "paired se"]


def design_rows(res: MTMDResult, b: Building) -> list[list]:
    w1 = first_mode(b).omega
    rows = []
    for d in res.designs + res.excluded:
        th = d.thetas(b.total_mass)
        gate = "-" if d.gate is None else d.gate.verdict()
        rows.append([d.k, d.label, _source(d), gate + ("" if d.usable else " (excluded)"), d.tmds[0].floor,
                     th[0, 0], "; ".join(f"{x:.4f}" for x in th[:, 1]), "; ".join(f"{x:.4f}" for x in th[:, 2]),
                     "; ".join(f"{math.sqrt(t.stiffness / t.mass) / w1:.4f}" for t in d.tmds)])
    return rows


def _source(d) -> str:
    return {"tuned": "H2 optimum (one damper)", "mh": "Bayesian (MH posterior mean)",
            "rule": "classical MTMD rule (uniform spread)"}[d.source]


def main_table(res: MTMDResult) -> list[list]:
    rows = []
    ref = next((i for i, d in enumerate(res.designs) if d.source == "tuned"), None)
    for i, d in enumerate(res.designs):
        r, u, w = res.suite_stats[i + 1], res.draw_stats[i + 1], res.worse[i]
        pd = (paired_difference(w["peak_suite_worse"], res.worse[ref]["peak_suite_worse"]) if ref is not None
              else (np.nan, np.nan))
        rows.append([d.k, d.label, _source(d), _pct(r["peak_median_reduction"]), _pct(r["peak_p84_reduction"]),
                     _pct(r["rms_median_reduction"]), _pct(r["rms_p84_reduction"]), w["peak_suite"][0],
                     w["peak_suite"][1], w["rms_suite"][0], w["rms_suite"][1], w["peak"][0], w["peak"][1],
                     _pct(u["peak_median_reduction"]),
                     "-" if d.gate is None else d.gate.verdict(), pd[0], pd[1]])
    return rows


def _figures(res: MTMDResult, folder: Path, dpi: int):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tmd_bayes.report.html import save_figure

    labels = [d.label for d in res.designs]
    x = np.arange(len(labels))
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), constrained_layout=True)
    for ax, q in zip(axes, ("peak", "rms")):
        med = [100 * res.suite_stats[i + 1][f"{q}_median_reduction"] for i in range(len(labels))]
        p84 = [100 * res.suite_stats[i + 1][f"{q}_p84_reduction"] for i in range(len(labels))]
        ax.bar(x - 0.2, med, 0.4, label="median")
        ax.bar(x + 0.2, p84, 0.4, label="84th percentile")
        ax.set_xticks(x)
        ax.set_xticklabels(labels, rotation=30, ha="right", fontsize=8)
        ax.set_ylabel(f"{q.upper() if q == 'rms' else q} reduction vs no damper [%]")
        ax.set_title(f"FEMA far-field, {res.n_records} records: top-floor {q}")
        ax.grid(alpha=0.3, axis="y")
        ax.legend(fontsize=8)
    f1 = save_figure(fig, folder, "suite_reductions.png", dpi=dpi)

    ms = np.array(list(res.detuning))
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), constrained_layout=True)
    for ax, j, q in ((axes[0], 0, "peak"), (axes[1], 1, "RMS")):
        for i, lab in enumerate(labels):
            ax.plot(ms, [100 * res.detuning[m][j][i] for m in ms], marker=".", label=lab,
                    ls="-" if res.designs[i].source != "rule" else "--")
        ax.axhline(0, color="k", lw=0.8)
        ax.set_xlabel("building stiffness multiplier [-]")
        ax.set_ylabel(f"El Centro {q} reduction [%]")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7)
    f2 = save_figure(fig, folder, "detuning.png", dpi=dpi)

    fig, ax = plt.subplots(figsize=(7, 3.6), constrained_layout=True)
    for off, key, lab in ((-0.2, "peak_suite", "a suite record each"), (0.2, "peak", "El Centro")):
        ax.bar(x + off, [w[key][0] for w in res.worse], 0.4, yerr=[w[key][1] for w in res.worse], capsize=3,
               label=lab)
    ax.legend(fontsize=8)
    ax.set_xticks(x)
    ax.set_xticklabels(labels, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("P(peak worse than no damper)")
    ax.set_title(f"{res.settings.draws} buildings, stiffness × lognormal(0, {res.settings.stiffness_sigma:g})")
    ax.grid(alpha=0.3, axis="y")
    f3 = save_figure(fig, folder, "p_worse.png", dpi=dpi)

    f4 = None
    if res.suite_detuning:
        ms = np.array(list(res.suite_detuning))
        fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), constrained_layout=True)
        for ax, key, q in ((axes[0], "peak_median_reduction", "median"), (axes[1], "peak_p84_reduction",
                                                                           "84th percentile")):
            for i, lab in enumerate(labels):
                ax.plot(ms, [100 * res.suite_detuning[m][i][key] for m in ms], marker="o", label=lab,
                        ls="-" if res.designs[i].source != "rule" else "--")
            ax.axhline(0, color="k", lw=0.8)
            ax.set_xlabel("building stiffness multiplier [-]")
            ax.set_ylabel(f"suite peak reduction, {q} [%]")
            ax.set_title(f"FEMA far-field ({res.n_records} records): {q} of the peak")
            ax.grid(alpha=0.3)
        axes[1].legend(fontsize=7)
        f4 = save_figure(fig, folder, "detuning_suite.png", dpi=dpi)
    return f1, f2, f3, f4


def write_page(res: MTMDResult, model, folder: Path, *, dpi: int = 90, command: str = "") -> Path:
    """index.html with its figures and CSVs in ``folder``."""
    from tmd_bayes.report.html import Page, save_figure, write_table_csv
    from tmd_bayes.report.placement import plot_floor_posterior

    folder = Path(folder)
    s = res.settings
    b = model.building
    page = Page(f"tmd-bayes mtmd-report: {', '.join(str(k) for k in s.counts)} dampers sharing "
                f"{100 * s.mass_fraction:g} % of the building's mass" + (" (--quick scale)" if s.quick else ""))
    for d in res.excluded:
        page.banner(f"K = {d.k}: " + d.gate.headline(f"the K = {d.k} MH design"))
    if res.placement is not None and not res.placement["gate"].earned:
        page.banner("Placement study: " + res.placement["gate"].headline("the placement posterior"))
    if res.pair_placement is not None and not res.pair_placement["gate"].earned:
        page.banner("Placement of two dampers: " + res.pair_placement["gate"].headline("the joint placement posterior"))
    mh_ok = [d for d in res.designs if d.source == "mh"]
    if mh_ok:
        page.ok("Converged (R-hat <= 1.01, bulk ESS >= 400, no prior bound deciding): the MH designs of K = "
                + ", ".join(str(d.k) for d in mh_ok) + ".")
    page.para(f"{b.n_floors}-story building of {Path(model.path).name}; every damper on the top floor; total damper mass "
              f"{100 * s.mass_fraction:g} % of the building's ({s.mass_fraction * b.total_mass / 1e3:.0f} t), shared "
              f"equally. Designs: K = 1 the H2-optimal damper (tuned) and every K the Bayesian design (the paper's "
              f"top-displacement posterior on El Centro, σ 0.2 m, over the dampers' stiffnesses and dampings by "
              f"adapted MH, {s.chains} chains x {s.iterations:,} iterations (x K/2 for K > 2), burn-in {s.burn:g}; each draw's dampers "
              f"sorted by stiffness; the posterior mean), shown only where it passes the gate; K > 1 also the "
              f"classical MTMD rule (frequencies spread uniformly, Igusa & Xu 1994 / Zuo & Nayfeh 2004 layout, "
              f"width sqrt(μ) and Den Hartog damping: a rule, not an optimum). Seed {s.seed}. Whole run "
              f"{res.timings.get('total', 0):.0f} s.")
    if command:
        page.pre(command, summary="command")
    page.heading("In plain words")
    for line in finding_lines(res.designs, res.suite_stats, res.worse, res.excluded, res.n_records, s.draws):
        page.para(line)
    page.heading("The comparison")
    rows = main_table(res)
    page.table(TABLE_HEADER, rows,
               caption=f"suite: FEMA P695 far-field ({res.n_records} records), reduction of the median / 84th "
                       f"percentile over the records of the top-floor peak and RMS vs no damper; P(worse): fraction "
                       f"of {s.draws} buildings (stiffness x lognormal, σ {s.stiffness_sigma:g}), each under one suite "
                       f"record drawn uniformly (and, separately, all under El Centro), where the damper makes the "
                       f"response larger than no damper on the same building and record, with its Monte Carlo "
                       f"standard error sqrt(P (1 - P) / S); 0 means none of the S draws (95 % upper bound about 3/S); "
                       f"uncertain peak red.: of the median peak over the El Centro draws; P(peak worse) - tuned's: "
                       f"the design's P(peak worse) (a suite record each) minus the single tuned damper's, with the "
                       f"paired standard error sd(w - w_tuned) / sqrt(S) of the per-draw worse-indicators (both on "
                       f"the same buildings and records)")
    f1, f2, f3, f4 = _figures(res, folder, dpi)
    page.figure(f1, "suite: median and 84th-percentile reductions per design")
    page.heading("Detuning and the uncertain building")
    page.figure(f2, "El Centro reductions when the building's stiffness is off by the multiplier (dashed: the "
                    "classical rule)")
    if f4 is not None:
        page.figure(f4, f"the detuning curve under the suite: reduction of the median and of the 84th percentile of "
                        f"the top-floor peak over the {res.n_records} records when the building's stiffness is off "
                        f"by the multiplier, on a coarse grid ({len(res.suite_detuning)} multipliers: every point "
                        f"is the whole suite for every design; dashed: the classical rule; detuning_suite.csv)")
    page.figure(f3, "probability of making the peak worse than no damper on the same building, with its Monte "
                    "Carlo standard error: each building draw under one suite record (drawn from the seed), and "
                    "under El Centro")
    page.heading("The designs")
    page.table(DESIGN_HEADER, design_rows(res, b), caption="f_d / f_1: each damper's own frequency over the bare "
                                                           "building's first")
    q_rows = []
    for i, d in enumerate(res.designs):
        q_rows.append([d.label, float(np.nanmedian(res.suite["acc"][i + 1])), float(np.nanmedian(res.suite["stroke"][i + 1])),
                       float(np.nanmax(res.suite["stroke"][i + 1]))])
    page.table(["design", "peak floor acceleration, median [m/s^2]", "largest damper stroke, median [m]",
                "largest damper stroke, max [m]"],
               [["no damper", float(np.nanmedian(res.suite["acc"][0])), "-", "-"]] + q_rows,
               caption="over the suite's records")
    for k, summ in res.summaries.items():
        page.table(["param", "mean", "sd", "ess bulk", "r_hat"],
                   [[n, summ.loc[n, "mean"], summ.loc[n, "sd"], summ.loc[n, "ess_bulk"], summ.loc[n, "r_hat"]]
                    for n in summ.index], caption=f"K = {k}: MH posterior (sorted by k_d)")
    pl = res.placement
    if pl is not None:
        page.heading("Placement: where the damper goes (floor acceleration)")
        page.para(f"Model {pl['model']} ({pl['n_floors']} floors), objective {pl['objective']}; mixed "
                  f"discrete/continuous MH ({s.placement_chains} chains x {s.placement_iterations:,} iterations).")
        for line in placement_lines(pl):
            page.para(line, None if pl["gate"].earned else "warn")
        page.figure(save_figure(plot_floor_posterior(pl["tables"], title="placement posterior"), folder,
                                "placement.png", dpi=dpi), "posterior probability of each floor")
        summ = pl["summary"]
        page.table(["param", "mean", "sd", "ess bulk", "r_hat"],
                   [[n, summ.loc[n, "mean"], summ.loc[n, "sd"], summ.loc[n, "ess_bulk"], summ.loc[n, "r_hat"]]
                    for n in summ.index], caption="placement run")
        write_table_csv(folder / "placement_floors.csv", ["damper", "floor", "posterior_probability"],
                   [[nm, f, p] for nm, tab in pl["tables"].items() for f, p in tab.items()])
    pp = res.pair_placement
    if pp is not None:
        labs = pp["labels"]
        page.heading(f"Placement of {pp['k']} dampers: where they go (floor acceleration)")
        page.para(f"Model {pp['model']} ({pp['n_floors']} floors), objective {pp['objective']}; {pp['k']} dampers "
                  f"sharing {100 * pp['mass_budget']:g} % of the building's mass (Dirichlet shares), each floor a "
                  f"parameter (every floor a candidate, uniform prior); mixed discrete/continuous MH "
                  f"({s.placement_chains} chains x {s.placement_iterations:,} iterations, burn-in "
                  f"{s.pair_placement_burn:g}" + (", the θ move adapted in the burn-in's second half" if
                                                   s.pair_placement_adapt else "") + "). The dampers are "
                  f"exchangeable (the same candidates and priors), so each draw's dampers "
                  f"are sorted by mass ({', '.join(labs)}) and the table gives the unordered set of floors; the gate "
                  f"is over the sorted dampers' parameters and floors.")
        for line in set_placement_lines(pp):
            page.para(line, None if pp["gate"].earned else "warn")
        set_rows = []
        for key, pr in list(pp["sets"].items())[:10]:
            c = pp["conditional"].get(key, {})
            set_rows.append([" & ".join(str(f) for f in key), pr,
                             "; ".join(str(f) for f in c.get("floor", ())),
                             "; ".join(f"{x:.4f}" for x in c.get("m_d", ())),
                             "; ".join(f"{x:.3f}" for x in c.get("k_d", ())),
                             "; ".join(f"{x:.4f}" for x in c.get("c_d", ()))])
        set_head = ["floors (unordered)", "posterior probability", f"floors ({', '.join(labs)})",
                    "m_d [-] (mean)", "k_d [MN/m] (mean)", "c_d [MN·s/m] (mean)"]
        page.table(set_head, set_rows, caption="the 10 most probable floor sets, with the posterior means of the "
                                               "dampers' parameters given the set (heavier first)")
        page.figure(save_figure(plot_floor_posterior(pp["tables"], title=f"placement posterior of {pp['k']} "
                                                                         f"dampers (sorted by mass)"),
                                folder, "placement_pair.png", dpi=dpi),
                    "each damper's marginal posterior over floors (the dampers sorted by mass)")
        summ = pp["summary"]
        page.table(["param", "mean", "sd", "ess bulk", "r_hat"],
                   [[n, summ.loc[n, "mean"], summ.loc[n, "sd"], summ.loc[n, "ess_bulk"], summ.loc[n, "r_hat"]]
                    for n in summ.index], caption="placement run of the dampers (sorted by mass)")
        write_table_csv(folder / "placement_pair_sets.csv",
                        [f"floor_{i + 1}" for i in range(pp["k"])] + ["posterior_probability"],
                        [list(key) + [pr] for key, pr in pp["sets"].items()])
        write_table_csv(folder / "placement_pair_floors.csv", ["damper", "floor", "posterior_probability"],
                        [[nm, f, p] for nm, tab in pp["tables"].items() for f, p in tab.items()])
    # CSVs
    write_table_csv(folder / "comparison.csv", TABLE_HEADER, rows)
    if res.suite_detuning:
        write_table_csv(folder / "detuning_suite.csv",
                        ["multiplier", "design", "peak_median_reduction", "peak_p84_reduction", "rms_median_reduction",
                         "rms_p84_reduction"],
                        [[m, d.label] + [float(v[i][q]) for q in ("peak_median_reduction", "peak_p84_reduction",
                                                                 "rms_median_reduction", "rms_p84_reduction")]
                         for m, v in res.suite_detuning.items() for i, d in enumerate(res.designs)])
    write_table_csv(folder / "designs.csv", DESIGN_HEADER, design_rows(res, b))
    write_table_csv(folder / "detuning.csv", ["multiplier", "design", "peak_reduction", "rms_reduction"],
               [[m, d.label, float(v[0][i]), float(v[1][i])] for m, v in res.detuning.items()
                for i, d in enumerate(res.designs)])
    names = ["none"] + [d.label for d in res.designs]
    write_table_csv(folder / "suite_records.csv", ["record", "design", "peak_m", "rms_m", "peak_acceleration_m_per_s2",
                                              "peak_stroke_m"],
               [[res.record_ids[r], names[d], res.suite["peak"][d, r], res.suite["rms"][d, r], res.suite["acc"][d, r],
                 res.suite["stroke"][d, r]] for d in range(len(names)) for r in range(res.n_records)])
    write_table_csv(folder / "stiffness_draws.csv", ["draw", "stiffness_scale", "suite_record"]
               + [f"peak_m[{n}]" for n in names],
               [[i, float(res.draws["x"][i, 0]), res.record_ids[int(res.draws["record"][i])]]
                + [float(res.draws["peak"][d, i]) for d in range(len(names))]
                for i in range(len(res.draws["x"]))])
    page.para("Files: comparison.csv (the table above), designs.csv, detuning.csv (El Centro), detuning_suite.csv "
              "(the suite's median and 84th-percentile reductions per multiplier), suite_records.csv (one row per "
              "record and design), stiffness_draws.csv (each draw's multiplier, its suite record and El Centro peaks), "
              "placement_floors.csv, placement_pair_sets.csv and placement_pair_floors.csv (the two-damper "
              "placement); timings: " + ", ".join(f"{k} {v:.1f} s" for k, v in res.timings.items()), "note")
    index = folder / "index.html"
    index.write_text(page.render(), encoding="utf-8")
    return index


def run_mtmd(model_path=None, out_dir=DEFAULT_OUT, *, quick=False, seed=None, iterations=None,
             placement_path=None, pair_placement_path=None, placement=True, progress=False, dpi=90, stream=None,
             command=""):
    """Load the models, run :func:`mtmd`, write the page into ``out_dir`` (replaced only on success).
    Returns (index path, result)."""
    from tmd_bayes.config import default_model_path, load_model
    from tmd_bayes.fileio import atomic_dir

    model = load_model(model_path)
    pm = pm2 = None
    if placement:
        pm = load_model(placement_path or Path(default_model_path()).parent / PLACEMENT_MODEL, dampers_ok=True)
        pm2 = load_model(pair_placement_path or Path(default_model_path()).parent / PAIR_PLACEMENT_MODEL,
                         dampers_ok=True)
    s = MTMDSettings()
    if quick:
        s = s.quick_scale()
    if seed is not None:
        s = replace(s, seed=int(seed))
    if iterations is not None:
        s = replace(s, iterations=int(iterations))
    with atomic_dir(out_dir) as tmp:
        res = mtmd(model, s, placement_model=pm, pair_placement_model=pm2, progress=progress, stream=stream)
        write_page(res, model, tmp, dpi=dpi, command=command)
    return Path(out_dir) / "index.html", res
