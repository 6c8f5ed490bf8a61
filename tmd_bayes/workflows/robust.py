"""Robust damper design over a record suite (``tmd-bayes robust``): the suite posterior, the designs side by
side on every record, and a cross-validation between the two horizontal components.

Stages (each prints a line; the samplers and the suite loading show tqdm bars on a terminal):

1. the suite (default the FEMA P695 far-field set, 44 records) and the single-record model (El Centro);
2. El Centro's posterior (adapted MH on the paper's problem) -> its design: the posterior mean;
3. the suite's posterior (adapted MH on all records, the model's ``[likelihood] aggregate``) -> its design,
   with the per-record log-likelihood of every draw and ``arviz.loo`` over the records;
4. cross-validation: the posterior on the 22 "a" components -> design; evaluated on the 22 "b" components
   beside El Centro's design, the classical designs, and the posterior on "b" itself (the in-sample best);
5. every design (El Centro's, the suite's, the literature TMD, H2, Den Hartog) on every record: peak and RMS
   reduction per record (box plots, record-by-record table), median and 84th percentile over the records.

The posterior design is the posterior mean (the mode-bin pick of the paper is noisy on a broad posterior).

Several dampers (a ``[dampers]`` suite model with K >= 2 dampers on fixed floors): the same stages with the
K-damper posteriors and designs, the model's own designs of the set, the classical MTMD rule and ONE damper of
the same total mass (H2-optimal and Den Hartog's, the single damper's classical designs) instead of the single
damper's literature TMD, H2 and Den Hartog (:class:`_SeveralDampers`); one damper (``[tmd]``, or
``[dampers]`` with one damper on a fixed floor) runs exactly the single-damper calls (:class:`_OneDamper`).
Compute functions return data; :func:`write_page` only writes the page.
"""

from __future__ import annotations

import csv
import sys
import time
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from tmd_bayes.config import ConfigError, ModelConfig, load_model
from tmd_bayes.design.baselines import classical_tmd, h2_optimum
from tmd_bayes.design.robust import SuiteEvaluation, evaluate_designs
from tmd_bayes.fileio import atomic_dir
from tmd_bayes.inference.params import PARAM_NAMES, PARAM_UNITS
from tmd_bayes.inference.suite import POINTWISE_VAR, SuiteLikelihood, attach_pointwise
from tmd_bayes.physics.simulate import simulate
from tmd_bayes.physics.structure import MEGA, TONNE
from tmd_bayes.report.html import Page, save_figure, write_table_csv

__all__ = ["RobustSettings", "RobustResult", "robust", "run_robust", "write_page", "DESIGN_ORDER"]

#: the designs compared, in table order
DESIGN_ORDER = ("El Centro posterior", "suite posterior", "literature TMD", "H2", "Den Hartog")
#: with several dampers: the classical MTMD rule's design (:func:`tmd_bayes.workflows.mtmd.classical_mtmd`)
MTMD_RULE = "MTMD rule"
#: with several dampers: ONE damper of their total mass on the highest of their floors, H2-optimal and Den Hartog
H2_ONE, DEN_HARTOG_ONE = "H2 (one damper)", "Den Hartog (one damper)"


@dataclass(frozen=True)
class RobustSettings:
    """Scale of the study.

    ``iterations`` / ``chains`` / ``burn``: the suite posteriors (all records, "a", "b"); ``elcentro_iterations``:
    El Centro's (one evaluation there costs ~1/100 of a suite's). ``segment``: cut every record at this many
    seconds (None: whole records; tests use a few seconds).
    """

    iterations: int = 12000
    chains: int = 2
    burn: float = 0.25
    elcentro_iterations: int = 40_000
    seed: int = 20230501
    segment: float | None = None
    quick: bool = False
    processes: int | None = None
    threads: int = 2

    @classmethod
    def from_model(cls, model: ModelConfig, *, quick: bool = False, seed: int | None = None) -> "RobustSettings":
        s = model.sampler
        base = cls(iterations=s.iterations, chains=max(2, s.chains), burn=s.burn,
                   seed=s.seed if seed is None else int(seed))
        if quick:
            base = replace(base, iterations=min(base.iterations, 1200), elcentro_iterations=6000, quick=True)
        return base


@dataclass
class RobustResult:
    """Everything the page shows."""

    settings: RobustSettings
    suite_name: str
    n_records: int
    n_samples: int
    steps: list
    aggregate: str
    designs: dict                      # name -> θ (paper units)
    evaluation: SuiteEvaluation        # all records, "none" + DESIGN_ORDER
    elcentro: dict                     # name -> (peak, rms, peak red., rms red.) on El Centro
    posteriors: dict                   # label -> summary DataFrame
    draws: dict                        # label -> pooled draws (n, 3)
    cv: dict                           # cross-validation: designs, evaluation on "b"
    loo: object = None                 # arviz ELPDData (pointwise) of the suite posterior
    timings: dict = field(default_factory=dict)
    gates: dict = field(default_factory=dict)   # label (as posteriors) -> tmd_bayes.inference.gate.Gate
    command: str = "tmd-bayes robust"           # how the run was asked for (the advice adds options to it)
    names: tuple = PARAM_NAMES                  # θ's parameters (several dampers: multi.parameter_names)
    order: tuple = DESIGN_ORDER                 # the designs compared, in table order
    k: int = 1                                  # number of dampers
    damper_labels: list | None = None           # several dampers: d<i>@fl<f>

    @property
    def earned(self) -> bool:
        """Every posterior a design comes from passes the convergence gate and no prior bound decides it."""
        return all(g.earned for g in self.gates.values())


def _log(msg, stream):
    print(msg, file=stream, flush=True)


def _posterior(model, likelihood, s: RobustSettings, *, iterations, seed, progress, step=None):
    from tmd_bayes.inference.mh import sample_mh

    return sample_mh(model, likelihood=likelihood, chains=s.chains, iterations=iterations, burn=s.burn,
                     seed=seed, adapt=True, processes=s.processes, progress=progress, step=step,
                     pointwise=False)  # the suite posterior's is attached below; the others need none


def _summary(idata):
    import arviz as az

    return az.summary(idata, var_names=list(PARAM_NAMES), kind="all", hdi_prob=0.94, round_to="none")


def _pooled(idata):
    return np.column_stack([idata.posterior[n].values.ravel() for n in PARAM_NAMES])


def classical_designs(model: ModelConfig) -> dict:
    """The literature TMD (the model's ``reference`` case), H2 and Den Hartog at the same damper mass."""
    ref = model.cases.get("reference")
    md_frac = ref.md_frac if ref is not None else 0.03
    out = {}
    if ref is not None:
        out["literature TMD"] = ref.theta
    out.update(one_damper_designs(model.building, md_frac, model.tmd_floor))
    return out


def one_damper_designs(building, md_frac: float, floor) -> dict:
    """``{"H2": θ, "Den Hartog": θ}``: one damper of mass ``md_frac`` (of the building's) on ``floor``, H2-optimal
    (:func:`~tmd_bayes.design.baselines.h2_optimum`) and Den Hartog's tuning to the first mode (θ in the paper's
    units)."""
    md_kg = md_frac * building.total_mass
    dh = classical_tmd(building, md_kg, "den_hartog", floor)
    return {"H2": tuple(float(x) for x in h2_optimum(building, md_kg, floor).theta),
            "Den Hartog": (md_frac, dh.stiffness / MEGA, dh.damping / MEGA)}


class _OneDamper:
    """What :func:`robust` does with the one damper of a ``[tmd]`` model (and of a one-damper ``[dampers]``
    model, read as ``[tmd]``): θ = (m_d, k_d, c_d), the single-damper likelihoods, MH and gate, the literature
    TMD, H2 and Den Hartog."""

    k = 1
    names = PARAM_NAMES
    order = DESIGN_ORDER
    labels = None

    def __init__(self, model, single):
        self.model, self.single = model, single

    def suite_likelihood(self, suite, threads):
        return SuiteLikelihood.from_model(self.model, suite=suite, threads=threads)

    def elcentro_likelihood(self, rec):
        from tmd_bayes.inference.likelihood import Likelihood

        return Likelihood.from_model(self.single).with_record(rec)  # the single model's objective, stroke limit

    def sample(self, model, likelihood, s, *, iterations, seed, progress, step=None):
        return _posterior(model, likelihood, s, iterations=iterations, seed=seed, progress=progress, step=step)

    def summary(self, idata):
        return _summary(idata)

    def pooled(self, idata):
        return _pooled(idata)

    def design(self, idata):
        return tuple(_pooled(idata).mean(axis=0))

    def baselines(self, designs):
        return classical_designs(self.model)

    def tmds(self, building, th):
        return self.single.tmd(th)

    def gates(self, runs, summaries):
        return posterior_gates(runs, summaries, self.model, self.single)


class _SeveralDampers(_OneDamper):
    """:func:`robust` with the K >= 2 dampers of a ``[dampers]`` suite model: θ of
    :mod:`tmd_bayes.inference.multi` (3K, or 3K - 1 with a mass budget), the K-damper suite likelihood
    (:class:`~tmd_bayes.inference.multi.MultiSuiteLikelihood`) and MH
    (:func:`~tmd_bayes.inference.multi.sample_mh_multi`, adapted), the El Centro posterior of the suite model's dampers and priors on the single-record model's record
    and σ, the posterior-mean design (:func:`~tmd_bayes.inference.multi.mean_design`), the gate of
    :func:`~tmd_bayes.inference.multi.run_gate`, and as baselines the model's own designs of the set and the
    classical MTMD rule (:func:`tmd_bayes.workflows.mtmd.classical_mtmd`)."""

    def __init__(self, model, single):
        from tmd_bayes.inference.multi import parameter_names
        from tmd_bayes.physics.multi import damper_labels

        super().__init__(model, single)
        self.ds = model.dampers
        self.k = self.ds.k
        self.names = parameter_names(self.ds)
        self.order = ("El Centro posterior", "suite posterior", *self.ds.case_names, MTMD_RULE, H2_ONE,
                      DEN_HARTOG_ONE)
        self.labels = damper_labels(model.building, self.ds.tmds(model.building, np.ones((self.k, 3))))

    def suite_likelihood(self, suite, threads):
        from tmd_bayes.inference.multi import MultiSuiteLikelihood

        return MultiSuiteLikelihood.from_model(self.model, suite=suite, threads=threads)

    def elcentro_likelihood(self, rec):
        from tmd_bayes.inference.multi import MultiLikelihood

        sg = self.single
        return MultiLikelihood(self.model.building, rec, self.ds.floors, sg.sigma, sg.substeps, self.ds.mass_budget,
                               sg.objective)

    def sample(self, model, likelihood, s, *, iterations, seed, progress, step=None):
        from tmd_bayes.inference.multi_run import sample_mh_multi

        return sample_mh_multi(self.model, likelihood=likelihood, chains=s.chains, iterations=iterations,
                               burn=s.burn, seed=seed, adapt=True, processes=s.processes, progress=progress,
                               pointwise=False)

    def summary(self, idata):
        import arviz as az

        return az.summary(idata, var_names=list(self.names), kind="all", hdi_prob=0.94, round_to="none")

    def pooled(self, idata):
        return np.column_stack([idata.posterior[n].values.ravel() for n in self.names])

    def design(self, idata):
        from tmd_bayes.inference.multi import mean_design

        return tuple(tuple(float(x) for x in row) for row in mean_design(idata, self.ds)[0])

    def baselines(self, designs):
        """The model's designs of the set; the classical MTMD rule at the mass budget (without one: the suite
        posterior's total mass), computed for the highest of the dampers' floors, damper i (in file order) the
        i-th lowest frequency on its own floor; and ONE damper of that total mass on that highest floor, H2-optimal
        and Den Hartog's (:func:`one_damper_designs`, the single damper's classical designs), written as K rows:
        the first damper on that floor carries it, the other rows are zeros (no damper there,
        :func:`tmd_bayes.design.robust.present_rows`)."""
        from tmd_bayes.workflows.mtmd import classical_mtmd

        b = self.model.building
        out = {c: tuple(tuple(float(x) for x in row) for row in self.ds.thetas(c)) for c in self.ds.case_names}
        mass = self.ds.mass_budget if self.ds.mass_budget is not None else \
            float(sum(t[0] for t in designs["suite posterior"]))
        top = max(self.ds.floors)
        rule = classical_mtmd(b, mass, self.k, top)
        out[MTMD_RULE] = tuple((t.mass / b.total_mass, t.stiffness / MEGA, t.damping / MEGA) for t in rule)
        at = self.ds.floors.index(top)
        for label, th in zip((H2_ONE, DEN_HARTOG_ONE), one_damper_designs(b, mass, top).values()):
            out[label] = tuple(tuple(float(x) for x in th) if j == at else (0.0, 0.0, 0.0) for j in range(self.k))
        return out

    def tmds(self, building, th):
        from tmd_bayes.design.robust import design_dampers

        return design_dampers(building, self.ds.floors, th)

    def gates(self, runs, summaries):
        from tmd_bayes.inference.multi import run_gate

        return {lab: run_gate(idata, self.model, summary=summaries[lab]) for lab, idata in runs.items()}


def problem_of(model: ModelConfig, single: ModelConfig) -> _OneDamper:
    """The damper problem of the study: one damper (``[tmd]``, or ``[dampers]`` with one damper on a fixed floor)
    or K >= 2 dampers (``[dampers]``)."""
    if model.dampers is None:
        if single.dampers is not None:
            raise ConfigError(f"{single.path}: the single-record model has several dampers ([dampers]) and the suite "
                              f"model {model.path} one; give a single-record model with one damper (--single)")
        return _OneDamper(model, single)
    if model.dampers.placed:
        raise ConfigError(f"{model.path}: [dampers] places a damper (floors = ...); tmd-bayes robust takes dampers "
                          f"on fixed floors only so far")
    return _SeveralDampers(model, single)


def check_same_building(model: ModelConfig, single: ModelConfig) -> None:
    """Refuse a single-record model of another building than the suite model's: the designs are compared as
    fractions of one building's mass, on one building.

    Raises
    ------
    ConfigError
        Naming the single-record model and what differs (floors, a floor's mass, a story's stiffness or damping,
        the damper's floor).
    """
    a, b = model.building, single.building

    def desc(m):
        return f"{m.building.n_floors} floors, {m.building.total_mass / TONNE:g} t"

    why = None
    if a.n_floors != b.n_floors:
        why = f"{b.n_floors} floors against {a.n_floors}"
    else:
        for name, what in (("masses", "floor mass"), ("stiffnesses", "story stiffness"), ("dampings", "story damping")):
            x, y = getattr(a, name), getattr(b, name)
            bad = ~np.isclose(x, y, rtol=1e-9, atol=0.0)
            if bad.any():
                i = int(np.argmax(bad))
                why = f"{what} {i + 1} is {y[i]:g} against {x[i]:g} (SI)"
                break
        if why is None and model.dampers is None and single.dampers is None and model.tmd_floor != single.tmd_floor:
            why = f"the damper is on floor {single.tmd_floor} against {model.tmd_floor}"
    if why is not None:
        raise ConfigError(f"{single.path}: the single-record model's building ({desc(single)}) is not the suite "
                          f"model's {model.path} ({desc(model)}): {why}; tmd-bayes robust compares designs as fractions "
                          f"of one building's mass, so give a single-record model of the same building (--single)")


def robust(model: ModelConfig, single: ModelConfig, s: RobustSettings, *, progress: bool = True,
           stream=None) -> RobustResult:
    """Run the study (see the module docstring); returns the data of the page.

    ``single`` (the one-record model, El Centro by default) must describe the same building as ``model``
    (:func:`check_same_building`); its likelihood is its own, as written (objective, stroke limit, method).
    A suite without 'a'/'b' components (a folder of files) has no cross-validation (step 4 is skipped).

    With several dampers (``model.dampers``, fixed floors) every posterior is the K-damper one of ``model``'s
    dampers, priors and mass budget (El Centro's on ``single``'s record, σ and objective; ``single``'s own
    damper section plays no part), the designs are the posterior means, the model's designs of the set, the
    classical MTMD rule and one damper of the total mass, H2 and Den Hartog (:class:`_SeveralDampers`).
    """
    check_same_building(model, single)
    pb = problem_of(model, single)
    stream = stream or sys.stderr
    t = {}
    t0 = time.perf_counter()
    _log("[1/5] loading the suite", stream)
    suite = model.suite(progress=progress)
    if s.segment is not None:
        suite = suite.segment(s.segment)
    like = pb.suite_likelihood(suite, s.threads)
    like.weights  # the no-TMD runs of the normalized aggregate, once, before the workers fork
    t["load"] = time.perf_counter() - t0
    _log(f"      {len(suite)} records, {suite.n:,} samples; aggregate {like.aggregate} ({t['load']:.1f} s)", stream)

    t1 = time.perf_counter()
    _log(f"[2/5] El Centro posterior: adapted MH, {s.chains} x {s.elcentro_iterations:,} iterations", stream)
    rec = single.record()
    if s.segment is not None:
        rec = rec.segment(s.segment)
    lk_ec = pb.elcentro_likelihood(rec)
    id_ec = pb.sample(single, lk_ec, s, iterations=s.elcentro_iterations, seed=s.seed, progress=progress,
                      step=model.sampler.step)
    t["elcentro"] = time.perf_counter() - t1

    t1 = time.perf_counter()
    _log(f"[3/5] suite posterior: adapted MH, {s.chains} x {s.iterations:,} iterations over {len(suite)} records",
         stream)
    id_suite = pb.sample(model, like, s, iterations=s.iterations, seed=s.seed + 1, progress=progress)
    attach_pointwise(id_suite, like, progress=progress, names=pb.names)
    loo = None
    try:
        import warnings

        import arviz as az

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            loo = az.loo(id_suite, pointwise=True, var_name=POINTWISE_VAR)
    except Exception as e:  # noqa: BLE001 - a failed diagnostic is reported, not fatal
        _log(f"      arviz.loo failed: {type(e).__name__}: {e}", stream)
    t["suite"] = time.perf_counter() - t1

    t1 = time.perf_counter()
    comps = {r.meta.get("component") for r in suite}
    cv_runs = {}
    if {"a", "b"} <= comps:
        _log("[4/5] cross-validation: posterior on the 'a' components, evaluated on the 'b' components", stream)
        suite_a, suite_b = suite.select(component="a"), suite.select(component="b")
        parts = (("a", suite_a), ("b", suite_b))
    else:
        _log("[4/5] cross-validation: skipped (the suite's records have no 'a'/'b' components)", stream)
        suite_a = suite_b = ()
        parts = ()
    for k, (lab, sub) in enumerate(parts):
        if len(sub) == 0:
            continue
        lk_sub = like.with_suite(sub)
        cv_runs[lab] = pb.sample(model, lk_sub, s, iterations=s.iterations, seed=s.seed + 2 + k, progress=progress)
        lk_sub.close()
    t["cv"] = time.perf_counter() - t1

    t1 = time.perf_counter()
    _log("[5/5] every design on every record", stream)
    designs = {"El Centro posterior": pb.design(id_ec), "suite posterior": pb.design(id_suite)}
    designs.update(pb.baselines(designs))
    ev = evaluate_designs(like, designs, method="rk4", progress=progress)
    ec = {}
    base = simulate(single.building, None, rec, substeps=single.substeps)
    for name, th in designs.items():
        r = simulate(single.building, pb.tmds(single.building, th), rec, substeps=single.substeps)
        ec[name] = (r.peak(), r.rms(), 1 - r.peak() / base.peak(), 1 - r.rms() / base.rms()) if r.stable else None
    ec["none"] = (base.peak(), base.rms(), 0.0, 0.0)
    cv = {}
    if "a" in cv_runs and len(suite_b):
        cv_designs = {"'a' posterior": pb.design(cv_runs["a"]),
                      "El Centro posterior": designs["El Centro posterior"]}
        if "b" in cv_runs:
            cv_designs["'b' posterior (in-sample)"] = pb.design(cv_runs["b"])
        cv_designs.update({n: th for n, th in designs.items() if n not in ("El Centro posterior", "suite posterior")})
        lk_b = like.with_suite(suite_b)
        cv = {"designs": cv_designs, "evaluation": evaluate_designs(lk_b, cv_designs), "n_a": len(suite_a),
              "n_b": len(suite_b)}
        lk_b.close()
    t["designs"] = time.perf_counter() - t1
    like.close()
    t["total"] = time.perf_counter() - t0
    posts = {"El Centro": pb.summary(id_ec), "suite": pb.summary(id_suite)}
    draws = {"El Centro": pb.pooled(id_ec), f"suite ({len(suite)} records)": pb.pooled(id_suite)}
    runs = {"El Centro": id_ec, "suite": id_suite}
    for lab, idata in cv_runs.items():
        posts[f"'{lab}' components"] = pb.summary(idata)
        draws[f"'{lab}' components"] = pb.pooled(idata)
        runs[f"'{lab}' components"] = idata
    gates = pb.gates(runs, posts)
    return RobustResult(s, suite.name, len(suite), suite.n, suite.steps, like.aggregate, designs, ev, ec, posts,
                        draws, cv, loo, t, gates, names=tuple(pb.names), order=tuple(pb.order), k=pb.k,
                        damper_labels=pb.labels)


def posterior_gates(runs: dict, summaries: dict, model: ModelConfig, single: ModelConfig) -> dict:
    """The convergence gate of each posterior (label -> Gate); El Centro's with the single-record model's priors."""
    from tmd_bayes.inference.gate import check_run
    from tmd_bayes.inference.priors import JointPrior

    out = {}
    for lab, idata in runs.items():
        m = single if lab == "El Centro" else model
        out[lab] = check_run(idata, prior=JointPrior.from_config(m.priors), summary=summaries[lab],
                             bins=m.sampler.bins)
    return out


def gate_lines(res: RobustResult) -> list[str]:
    """The warnings for the top of the page (and of the command's output): each posterior that fails the gate,
    with the command that should fix it."""
    out = []
    for lab, g in res.gates.items():
        if g.earned:
            continue
        opt = "--elcentro-iterations" if lab == "El Centro" else "--iterations"
        n = g.iterations_advised
        adv = f" Run `{res.command} {opt} {n}`." if n else ""
        out.append(g.headline(f"the designs and reductions computed from the {lab} posterior").replace(
            "NOT CONVERGED:", f"NOT CONVERGED ({lab} posterior):").replace(
            "THE PRIOR'S BOUND DECIDES:", f"THE PRIOR'S BOUND DECIDES ({lab} posterior):") + adv)
    return out


def _pp(x: float) -> str:
    """A difference of two fractions in percentage points, one decimal, without its sign."""
    return f"{abs(100 * x):.1f}"


def compare_sentence(a_name: str, a: float, b_name: str, b: float, what: str) -> str:
    """``a_name``'s ``what`` (a reduction, a fraction) against ``b_name``'s, the direction taken from the numbers."""
    d = a - b
    if abs(100 * d) < 0.05:
        return f"{a_name} and {b_name} give the same {what} ({_pct(a)})"
    better, worse = (a_name, b_name) if d > 0 else (b_name, a_name)
    return (f"{better} gives {_pp(d)} percentage points more {what} than {worse} ({_pct(max(a, b))} against "
            f"{_pct(min(a, b))})")


# ------------------------------------------------------------------------------------------- tables
def theta_cells(th) -> list:
    """The m_d, k_d, c_d cells of a design: its three numbers (one damper), or with several dampers (θ as K
    rows) the total mass and each damper's k_d and c_d joined by " / " (in the model file's damper order; "-"
    where the design has no damper, a row of zeros)."""
    from tmd_bayes.design.robust import present_rows

    if np.ndim(th) == 1:
        return [th[0], th[1], th[2]]
    rows = np.asarray(th, dtype=float)
    here = present_rows(rows)
    return [float(rows[:, 0].sum()), *(" / ".join(f"{x:.4g}" if j in here else "-" for j, x in enumerate(rows[:, c]))
                                       for c in (1, 2))]


def total_mass(th) -> float:
    """A design's damper mass (fraction of the building's): m_d, or with several dampers the sum."""
    return float(th[0]) if np.ndim(th) == 1 else float(np.sum(np.asarray(th, dtype=float)[:, 0]))


def design_table(res: RobustResult) -> list[list]:
    """The robust-design table: θ, then median / 84th-percentile reductions over the records, then El Centro."""
    rows = []
    summ = {r["design"]: r for r in res.evaluation.summary()}
    for name in ["none", *[d for d in res.order if d in res.designs]]:
        r = summ[name]
        th = r["theta"]
        ec = res.elcentro.get(name)
        rows.append([name, *(["-"] * 3 if th is None else theta_cells(th)),
                     r["peak_median_m"], r["rms_median_m"],
                     "-" if th is None else _pct(r["peak_reduction_median_of_records"]),
                     "-" if th is None else _pct(r["rms_reduction_median_of_records"]),
                     "-" if th is None else _pct(r["peak_p84_reduction"]),
                     "-" if th is None else _pct(r["rms_p84_reduction"]),
                     "-" if ec is None or th is None else _pct(ec[2]), "-" if ec is None or th is None else _pct(ec[3])])
    return rows


DESIGN_HEADER = ["design", "m_d [-]", "k_d [MN/m]", "c_d [MN·s/m]", "peak median [m]", "RMS median [m]",
                 "peak red. (median of records)", "RMS red. (median of records)", "peak red. of the 84th pct.",
                 "RMS red. of the 84th pct.", "El Centro peak red.", "El Centro RMS red."]


def _pct(x):
    return f"{100 * x:.1f} %"


def cv_table(res: RobustResult) -> list[list]:
    if not res.cv:
        return []
    ev = res.cv["evaluation"]
    rows = []
    for r in ev.summary():
        th = r["theta"]
        if th is None:
            continue
        rows.append([r["design"], *theta_cells(th), _pct(r["peak_reduction_median_of_records"]),
                     _pct(r["rms_reduction_median_of_records"]), _pct(r["peak_p84_reduction"]),
                     _pct(r["rms_p84_reduction"])])
    return rows


CV_HEADER = ["design (fitted on)", "m_d [-]", "k_d [MN/m]", "c_d [MN·s/m]", "peak red. on 'b' (median)",
             "RMS red. on 'b' (median)", "peak red. of the 84th pct.", "RMS red. of the 84th pct."]


def plain_words(res: RobustResult) -> list[str]:
    """How much a design for El Centro loses (or gains) on the other earthquakes, in sentences computed from the
    numbers. When a posterior fails the convergence gate the comparisons are given as this run's numbers, not as
    conclusions (:func:`gate_lines` says why first)."""
    summ = {r["design"]: r for r in res.evaluation.summary()}
    e, u = summ["El Centro posterior"], summ["suite posterior"]
    ec = res.elcentro["El Centro posterior"]
    ecu = res.elcentro["suite posterior"]
    earned = res.earned
    ke, ku = "rms_reduction_median_of_records", "peak_reduction_median_of_records"
    out = []
    if not earned:
        out.append("The sentences below are this run's numbers, not conclusions: at least one posterior fails the "
                   "convergence gate or is decided by a prior bound (see the warnings above), so the designs are "
                   "not yet what the records ask.")
    out.append(f"On El Centro itself the El Centro design cuts the top-floor peak by {_pct(ec[2])} and the RMS by "
               f"{_pct(ec[3])}; over the {res.n_records} records of the suite the median cut is {_pct(e[ku])} "
               f"(peak) and {_pct(e[ke])} (RMS).")
    out.append(f"The suite's design gives a median cut of {_pct(u[ku])} (peak) and {_pct(u[ke])} (RMS) over the "
               f"same records, and {_pct(ecu[2])} / {_pct(ecu[3])} on El Centro.")
    rms = compare_sentence("the suite design", u[ke], "the El Centro design", e[ke], "median RMS reduction")
    peak = compare_sentence("the suite design", u[ku], "the El Centro design", e[ku], "median peak reduction")
    out.append(("So over the suite " if earned else "Over the suite, in this run, ") + rms + ", and " + peak + ".")
    if u[ke] < e[ke] - 0.0005:
        out.append("A design fitted to the suite should not do worse on the suite than one fitted to El Centro: "
                   + ("the posterior mean is not the optimum of the median reduction (the likelihood's aggregate "
                      f"'{res.aggregate}' weighs the records differently), so compare the designs record by record "
                      "below." if earned else "here it does, which is what unconverged chains give."))
    if earned:
        out.append(f"Most of the drop from El Centro to the other records is the records, not the tuning: every "
                   f"design cuts El Centro's peak far more than the typical far-field record's (El Centro design "
                   f"{_pct(ec[2])} there against {_pct(e[ku])} on the median record)"
                   if ec[2] > e[ku] else
                   f"The El Centro design cuts El Centro's peak by {_pct(ec[2])}, no more than the median record's "
                   f"{_pct(e[ku])}: El Centro is not an easy record for it")
        out[-1] += "."
    mu, me = total_mass(res.designs["suite posterior"]), total_mass(res.designs["El Centro posterior"])
    if res.k == 1:
        mass = (f"The designs differ in mass too: the suite posterior's mean damper is {mu:.4f} of the building "
                f"mass against El Centro's {me:.4f} (the classical designs are fixed at the literature's mass); the "
                f"misfit rewards mass and only the prior on m_d holds it back")
    else:
        mass = (f"The designs differ in mass too: the suite posterior's {res.k} dampers weigh {mu:.4f} of the "
                f"building mass in all against El Centro's {me:.4f}; the misfit rewards mass and only the priors "
                f"on the dampers' masses hold it back") if abs(mu - me) > 5e-5 else None
    if mass is None:  # several dampers sharing a mass budget: every design has the same total
        out.append(f"Every posterior design's {res.k} dampers share the same total mass ({mu:.4f} of the "
                   f"building's, the mass budget), so the designs differ in the split and the tuning only.")
        return _cv_words(res, out, ke, ku)
    suite_better = u[ke] > e[ke]
    if mu > me and suite_better:
        mass += ", so part of the suite design's advantage may be its heavier damper."
    elif mu > me:
        mass += "; the suite design is heavier and still does not do better."
    elif suite_better:
        mass += "; the suite design's advantage is not bought with a heavier damper."
    else:
        mass += "."
    out.append(mass)
    return _cv_words(res, out, ke, ku)


def _cv_words(res: RobustResult, out: list, ke: str, ku: str) -> list[str]:
    """:func:`plain_words`' cross-validation sentence (appended to ``out``)."""
    if res.cv:
        cvs = {r["design"]: r for r in res.cv["evaluation"].summary()}
        a, ecb = cvs["'a' posterior"], cvs["El Centro posterior"]
        line = (f"Cross-validation: designed on the {res.cv['n_a']} 'a' components and run on the {res.cv['n_b']} "
                f"'b' components it never saw, the 'a' design has a median RMS cut of {_pct(a[ke])} (peak "
                f"{_pct(a[ku])}); El Centro's design gets {_pct(ecb[ke])} (peak {_pct(ecb[ku])}) on the same "
                f"records, so " + compare_sentence("the 'a' design", a[ke], "El Centro's", ecb[ke],
                                                   "median RMS reduction on 'b'"))
        if "'b' posterior (in-sample)" in cvs:
            b = cvs["'b' posterior (in-sample)"]
            line += (f"; a design fitted on the 'b' records themselves gets {_pct(b[ke])} (peak {_pct(b[ku])})")
        out.append(line + ".")
    return out


def loo_rows(res: RobustResult, n: int = 10) -> list[list]:
    """The records with the largest Pareto k (most influential on the posterior), then elpd_i."""
    if res.loo is None:
        return []
    k = np.asarray(res.loo.pareto_k.values)
    elpd = np.asarray(res.loo.loo_i.values)
    recs = res.evaluation.records
    order = np.argsort(-k)[:n]
    return [[recs[i].name, recs[i].meta.get("earthquake", ""), recs[i].meta.get("station", ""), float(k[i]),
             float(elpd[i])] for i in order]


# ------------------------------------------------------------------------------------------- figures
def boxplot_figure(ev: SuiteEvaluation, order, *, title=None):
    """Peak and RMS reduction per design over the records (box plots, two panels)."""
    import matplotlib.pyplot as plt

    names = [d for d in order if d in ev.designs]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    for ax, data, lab in ((axes[0], ev.peak_reduction, "peak"), (axes[1], ev.rms_reduction, "RMS")):
        vals = [100 * data[ev.index(n)][np.isfinite(data[ev.index(n)])] for n in names]
        ax.boxplot(vals, whis=(5, 95), showmeans=True)
        ax.set_xticks(range(1, len(names) + 1), names, rotation=20, ha="right", fontsize=8)
        ax.axhline(0, color="0.6", lw=0.8)
        ax.set_title(f"top-floor {lab} reduction vs no TMD, {ev.peak.shape[1]} records")
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("reduction vs no TMD [%]")
    fig.suptitle((title + ": " if title else "") + "box = quartiles, whiskers = 5-95 %, triangle = mean",
                 fontsize=10)
    fig.tight_layout()
    return fig


def posterior_figure(draws: dict, designs: dict, names=PARAM_NAMES):
    import matplotlib.pyplot as plt

    from tmd_bayes.inference.multi import parameter_units

    units = PARAM_UNITS if tuple(names) == PARAM_NAMES else parameter_units(names)
    cols = min(3, len(names))
    rows = -(-len(names) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(12, 3.4 * rows), squeeze=False)
    for ax in axes.ravel()[len(names):]:
        ax.set_visible(False)
    axes = axes.ravel()
    for k, (ax, n) in enumerate(zip(axes, names)):
        allx = np.concatenate([d[:, k] for d in draws.values()])
        lo, hi = np.quantile(allx, [0.002, 0.998])
        bins = np.linspace(lo, hi, 60)
        for lab, d in draws.items():
            ax.hist(d[:, k], bins=bins, density=True, histtype="step", lw=1.3, label=lab)
        ax.set_xlabel(f"{n} [{units[n]}]")
        if tuple(names) != PARAM_NAMES:  # several dampers: the designs' θ are not in these coordinates
            continue
        shown = [name for name in ("literature TMD", "H2", "Den Hartog") if name in designs]
        for j, name in enumerate(shown):
            ax.axvline(designs[name][k], color="0.4", ls=":", lw=0.9,
                       label="dotted: " + ", ".join(shown) if j == 0 and k == 0 else None)
    axes[0].legend(fontsize=7)
    axes[0].set_ylabel("posterior density")
    fig.tight_layout()
    return fig


# ------------------------------------------------------------------------------------------- page
def quantity_section(page: Page, ev: SuiteEvaluation, folder: Path, *, dpi: int = 90) -> None:
    """Drift and floor-acceleration envelopes (medians over the records) and the damper's stroke per design."""
    from tmd_bayes.report.figures import envelope_figure_from

    rows = ev.quantity_summary()
    page.heading("Drift, floor acceleration and the damper's stroke", 3)
    page.table(["design", "peak drift, median [mm]", "peak floor acc., median [m/s²]", "peak stroke, median [m]",
                "peak stroke, largest [m]"],
               [[r["design"], 1e3 * r["drift_median_m"], r["acceleration_median_m_per_s2"],
                 "-" if not np.isfinite(r["stroke_median_m"]) else r["stroke_median_m"],
                 "-" if not np.isfinite(r["stroke_max_m"]) else r["stroke_max_m"]] for r in rows],
               caption=f"per record the largest drift over the stories, the largest absolute acceleration over the "
                       f"floors and the damper's peak travel relative to its floor; median over the {len(ev.records)} "
                       f"records, and the largest stroke any record asks (what the damper's rattle space must hold)")
    page.figure(save_figure(envelope_figure_from(ev.median_envelopes(), title="median over the records"), folder,
                            "envelopes.png", dpi=dpi),
                "Envelopes over the height: each story's peak drift and each floor's peak absolute acceleration, the "
                "median over the records, per design.")


def damper_rows(res: RobustResult) -> list[list]:
    """Several dampers: per design and damper its floor, m_d, k_d, c_d and peak stroke (median and largest over
    the records)."""
    from tmd_bayes.design.robust import present_rows

    ev = res.evaluation
    floors = [int(lab.rsplit("@fl", 1)[1]) for lab in ev.damper_labels]
    rows = []
    for d, name in enumerate(ev.designs):
        th = ev.thetas[d]
        if th is None:
            continue
        here = present_rows(th)  # a one-damper design: only its damper (the others' strokes are NaN)
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN column: a record set RK4-unstable
            med, big = np.nanmedian(ev.strokes[d], axis=0), np.nanmax(ev.strokes[d], axis=0)
        for j, (lab, f, t) in enumerate(zip(ev.damper_labels, floors, th)):
            if j in here:
                rows.append([name, lab, f, t[0], t[1], t[2], float(med[j]), float(big[j])])
    return rows


DAMPER_HEADER = ["design", "damper", "floor", "m_d [-]", "k_d [MN/m]", "c_d [MN·s/m]", "peak stroke, median [m]",
                 "peak stroke, largest [m]"]


def damper_section(page: Page, res: RobustResult) -> None:
    """Several dampers: each design's dampers and their strokes (the design table shows the total mass and the
    k_d / c_d of the dampers joined)."""
    page.heading("Each design's dampers", 3)
    rule = (f" '{MTMD_RULE}': the classical MTMD rule of the mtmd report (frequencies spread uniformly over "
            f"sqrt(μ) around Den Hartog's frequency of the total mass ratio μ, each damper Den Hartog's damping of "
            f"μ/K), computed for the highest of the dampers' floors and each damper on its own floor; a stated "
            f"rule, not an optimum.") if MTMD_RULE in res.designs else ""
    if H2_ONE in res.designs:
        rule += (f" '{H2_ONE}', '{DEN_HARTOG_ONE}': ONE damper of the same total mass on the highest of the "
                 f"dampers' floors, H2-optimal and Den Hartog's tuning to the first mode (the single damper's "
                 f"classical designs); it is the only damper of its design.")
    page.table(DAMPER_HEADER, damper_rows(res),
               caption=f"{res.k} dampers; the posterior designs are the posterior means (with a mass budget the "
                       f"mean of the derived masses, which add up to it)." + rule)


def write_page(res: RobustResult, folder: Path, *, dpi: int = 90, command: str = "") -> Path:
    """index.html with its figures and CSVs in ``folder``."""
    folder = Path(folder)
    s = res.settings
    page = Page(f"tmd-bayes robust: a damper designed for {res.n_records} records"
                + (" (--quick scale)" if s.quick else ""))
    for line in gate_lines(res):  # the gate's verdict is what a reader sees first
        page.banner(line)
    page.para(f"Suite {res.suite_name}: {res.n_records} records, {res.n_samples:,} samples at steps "
              + ", ".join(f"{x:g}" for x in res.steps) + f" s; likelihood aggregate '{res.aggregate}'. "
              f"Posteriors by adapted Metropolis-Hastings ({s.chains} chains; suite: {s.iterations:,} iterations, "
              f"El Centro: {s.elcentro_iterations:,}; burn-in {s.burn:g}); seed {s.seed}. The posterior design is "
              f"the posterior mean. Whole run {res.timings.get('total', 0):.0f} s.")
    if command:
        page.pre(command, summary="command")
    if res.gates and res.earned:
        page.ok("Every posterior passes the convergence gate (R-hat <= 1.01, bulk ESS >= 400) and no prior bound "
                "decides a design.")
    page.heading("In plain words")
    for line in plain_words(res):
        page.para(line)
    page.heading("The designs side by side, on every record")
    page.table(DESIGN_HEADER, design_table(res),
               caption=f"median over the {res.n_records} records of the per-record reduction vs no TMD; 'of the 84th "
                       f"pct.': reduction of the 84th-percentile response over the records; El Centro: the paper's record")
    page.figure(save_figure(boxplot_figure(res.evaluation, list(res.order)), folder, "boxplots.png", dpi=dpi),
                "peak and RMS reduction per design over the records")
    if res.k > 1:
        damper_section(page, res)
    quantity_section(page, res.evaluation, folder, dpi=dpi)
    page.heading("Cross-validation: design on 'a', evaluate on 'b'")
    if res.cv:
        page.table(CV_HEADER, cv_table(res), caption=f"evaluated on the {res.cv['n_b']} 'b' components")
        page.figure(save_figure(boxplot_figure(res.cv["evaluation"], list(res.cv["designs"]),
                                               title="on the 'b' components"), folder, "cv_boxplots.png", dpi=dpi),
                    "reductions on the 'b' components")
    else:
        page.para("The suite has no 'a'/'b' components (a folder of files): no cross-validation.")
    page.heading("Posteriors")
    for lab, df in res.posteriors.items():
        page.table(["param", "mean", "sd", "hdi 3 %", "hdi 97 %", "ess bulk", "r_hat"],
                   [[n, df.loc[n, "mean"], df.loc[n, "sd"], df.loc[n, "hdi_3%"], df.loc[n, "hdi_97%"],
                     df.loc[n, "ess_bulk"], df.loc[n, "r_hat"]] for n in res.names], caption=lab)
    page.figure(save_figure(posterior_figure(res.draws, res.designs, res.names), folder, "posteriors.png", dpi=dpi),
                "marginal posteriors: El Centro, the suite, each component")
    page.heading("Which records drive the suite design (arviz.loo over the records)")
    if res.loo is not None:
        page.para(f"elpd_loo {res.loo.elpd_loo:.3f} (se {res.loo.se:.3f}), p_loo {res.loo.p_loo:.3f}. The records with "
                  f"the largest Pareto k are the ones whose removal moves the posterior most.")
        page.table(["record", "earthquake", "station", "Pareto k", "elpd_i"], loo_rows(res))
    page.heading("Record by record")
    ev = res.evaluation
    names = ev.designs
    rows = []
    for i, rec in enumerate(ev.records):
        rows.append([rec.name, rec.meta.get("earthquake", ""), rec.meta.get("station", ""), rec.dt, rec.n,
                     ev.peak[0, i], *[_pct(ev.peak_reduction[d, i]) for d in range(1, len(names))],
                     ev.rms[0, i], *[_pct(ev.rms_reduction[d, i]) for d in range(1, len(names))]])
    page.table(["record", "earthquake", "station", "dt [s]", "n", "peak, no TMD [m]",
                *[f"peak red. {n}" for n in names[1:]], "RMS, no TMD [m]", *[f"RMS red. {n}" for n in names[1:]]],
               rows)
    # CSVs
    write_table_csv(folder / "designs.csv", DESIGN_HEADER, design_table(res))
    write_table_csv(folder / "cv.csv", CV_HEADER, cv_table(res))
    if res.k > 1:
        write_table_csv(folder / "dampers.csv", DAMPER_HEADER, damper_rows(res))
    write_table_csv(folder / "loo.csv", ["record", "earthquake", "station", "pareto_k", "elpd_i"], loo_rows(res, 10 ** 6))
    with open(folder / "records.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(ev.columns))
        w.writeheader()
        for row in ev.long_rows():
            w.writerow({k: (f"{v:.9g}" if isinstance(v, float) else v) for k, v in row.items()})
    page.para("Files: designs.csv (the table above), records.csv (one row per record and design, the layout of "
              "`tmd-bayes simulate --out`), cv.csv, loo.csv; timings: "
              + ", ".join(f"{k} {v:.1f} s" for k, v in res.timings.items()), "note")
    index = folder / "index.html"
    index.write_text(page.render(), encoding="utf-8")
    return index


def base_command(model_path=None, single_path=None, *, quick=False, seed=None, segment=None, out_dir=None,
                 iterations=None, elcentro_iterations=None, skip=()) -> str:
    """The ``tmd-bayes robust`` command of a run with paths as a report shows them, without the options in
    ``skip`` (the gate's advice adds ``--iterations N`` / ``--elcentro-iterations N`` itself)."""
    import shlex

    from tmd_bayes.report.html import shown_path

    parts = ["tmd-bayes", "robust"]
    if model_path:
        parts.append(shown_path(model_path))
    for opt, v in (("--single", single_path and shown_path(single_path)), ("--out", out_dir and shown_path(out_dir)),
                   ("--seed", seed), ("--segment", segment)):
        if v is not None and v != "":
            parts += [opt, str(v)]
    if quick:
        parts.append("--quick")
    return " ".join(shlex.quote(p) for p in parts)


def run_robust(model_path=None, out_dir="reports/fema", *, single_path=None, quick=False, seed=None,
               iterations=None, segment=None, progress=True, dpi=90, stream=None, command="",
               elcentro_iterations=None) -> Path:
    """Load the models, run :func:`robust`, write the page into ``out_dir`` (replaced only on success)."""
    from tmd_bayes.config import default_model_path

    model = load_model(model_path or Path(default_model_path()).parent / "fema_farfield.toml", dampers_ok=True)
    if not model.is_suite:
        raise ConfigError(f"{model.path}: [record] names one record; tmd-bayes robust needs a suite ([record] suite)")
    single = load_model(single_path, dampers_ok=True)
    if single.is_suite:
        raise ConfigError(f"{single.path}: the single-record model must name one record, not a suite")
    check_same_building(model, single)
    problem_of(model, single)  # a placed damper is refused here
    model.suite(progress=progress)  # a bad suite fails here, before anything runs
    s = RobustSettings.from_model(model, quick=quick, seed=seed)
    if iterations is not None:
        s = replace(s, iterations=int(iterations))
    if segment is not None:
        s = replace(s, segment=float(segment))
    if elcentro_iterations is not None:
        s = replace(s, elcentro_iterations=int(elcentro_iterations))
    with atomic_dir(out_dir) as tmp:
        res = robust(model, single, s, progress=progress, stream=stream)
        res.command = base_command(model_path, single_path, quick=quick, seed=seed, segment=segment,
                                   out_dir=out_dir, iterations=iterations, elcentro_iterations=elcentro_iterations)
        write_page(res, tmp, dpi=dpi, command=command)
    return Path(out_dir) / "index.html", res
