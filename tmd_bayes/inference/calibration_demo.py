"""The calibration demonstration (issue 22, item 4): calibrate a building from its simulated "measured" response,
then design the damper on the calibrated posterior and compare it with the design on the nominal model, both
evaluated on the true building.

:func:`run_demo`:

1. "measured" data: the response of the *true* building (the calibration model's nominal building times the
   multipliers ``truth``) to the first ``record_seconds`` of the design model's record at the instrumented
   ``floors``, plus Gaussian noise of ``noise`` × each channel's RMS
   (:func:`~tmd_bayes.inference.calibration.simulate_measurement`, from ``data_seed``);
2. calibration: :func:`~tmd_bayes.inference.calibrate_run.calibrate` (whitened MH), gated;
3. two damper designs on the design model (its full record, objective and priors), the same MH settings for
   both: *nominal* (the model's own likelihood: the building as the model file says) and *calibrated* (the
   objective averaged over ``design_draws`` posterior building draws, common to every θ:
   :class:`~tmd_bayes.inference.building_ensemble.EnsembleLikelihood` of
   :func:`~tmd_bayes.inference.building_ensemble.draws_from_run`); each gated
   (:func:`tmd_bayes.inference.gate.check_run`), its design point the posterior mean of (m_d, k_d, c_d);
4. both design points, and no damper, simulated on the true building under the design record: top-floor peak and
   RMS displacement and their reductions against no damper; and a detuning view: the same on the true building
   with every story's stiffness further multiplied by each factor of ``detuning``.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tmd_bayes.procs import cpu_seconds

__all__ = ["DemoSettings", "DesignOutcome", "DemoResult", "run_demo", "DEMO_TRUTH_10STORY"]

#: the demonstration's true building: every story at 0.9x nominal stiffness, story 3 at 0.7x; nominal damping
DEMO_TRUTH_10STORY = (0.9, 0.9, 0.7, 0.9, 0.9, 0.9, 0.9, 0.9, 0.9, 0.9, 1.0)


@dataclass(frozen=True)
class DemoSettings:
    """What :func:`run_demo` does.

    Parameters
    ----------
    truth : sequence of float
        The true building's flat multipliers (the calibration model's ``[structure]`` order).
    floors : tuple of int
        Instrumented floors (1-based).
    noise : float
        Noise sd as a fraction of each channel's RMS.
    record_seconds : float
        Length of the measured record (the start of the design model's record).
    data_seed : int
    calib_chains, calib_iterations, calib_burn, calib_thin, calib_seed
        The calibration's MH settings.
    design_draws : int
        Posterior building draws S of the calibrated design.
    design_chains, design_iterations, design_burn, design_seed
        MH settings of both designs (adapted during burn-in, thin 1).
    detuning : tuple of float
        Stiffness factors applied on top of the true building in the detuning view.
    processes : int, optional
        Chains' worker processes.
    """

    truth: tuple = DEMO_TRUTH_10STORY
    floors: tuple = (3, 6, 8, 10)
    noise: float = 0.05
    record_seconds: float = 10.0
    data_seed: int = 20261217
    calib_chains: int = 4
    calib_iterations: int = 30000
    calib_burn: float = 0.3
    calib_thin: int = 5
    calib_seed: int = 20261217
    design_draws: int = 16
    design_chains: int = 4
    design_iterations: int = 20000
    design_burn: float = 0.25
    design_seed: int = 20230501
    detuning: tuple = tuple(np.round(np.linspace(0.8, 1.2, 9), 3))
    processes: int | None = None


@dataclass
class DesignOutcome:
    """One design and its performance on the true building.

    Attributes
    ----------
    name : str
    idata : InferenceData
        The design run.
    gate : tmd_bayes.inference.gate.Gate
    theta : ndarray (3,)
        Posterior mean (m_d fraction of the nominal building's mass, k_d MN/m, c_d MN·s/m).
    peak, rms : float
        Top-floor displacement peak and RMS on the true building under the design record, m.
    peak_reduction, rms_reduction : float
        1 - value / (the same without a damper).
    detuning_peak_reduction, detuning_rms_reduction : ndarray
        The reductions on the true building with its stiffness times each :attr:`DemoSettings.detuning` factor.
    wall_time_s, cpu_time_s : float
    """

    name: str
    idata: object
    gate: object
    theta: np.ndarray
    peak: float
    rms: float
    peak_reduction: float
    rms_reduction: float
    detuning_peak_reduction: np.ndarray
    detuning_rms_reduction: np.ndarray
    wall_time_s: float = 0.0
    cpu_time_s: float = 0.0


@dataclass
class DemoResult:
    """What :func:`run_demo` computed.

    Attributes
    ----------
    settings : DemoSettings
    calibration : InferenceData
        The calibration run.
    structure : StructurePrior
    truth : ndarray (P,)
    none_peak, none_rms : float
        The true building without a damper, m.
    none_detuning_peak, none_detuning_rms : ndarray
    designs : list of DesignOutcome
        ``nominal`` then ``calibrated``.
    timings : dict
        Wall and CPU seconds of each stage.
    """

    settings: DemoSettings
    calibration: object
    structure: object
    truth: np.ndarray
    none_peak: float
    none_rms: float
    none_detuning_peak: np.ndarray
    none_detuning_rms: np.ndarray
    designs: list = field(default_factory=list)
    timings: dict = field(default_factory=dict)

    def design(self, name: str) -> DesignOutcome:
        """The design called ``name``."""
        return next(d for d in self.designs if d.name == name)


def _true_response(design_model, building, theta):
    """(peak, rms) of the top floor of ``building`` with the damper θ (None: none) under the design record."""
    from tmd_bayes.inference.likelihood import Likelihood
    from tmd_bayes.physics.simulate import simulate

    lik = Likelihood.from_model(dataclasses.replace(design_model, building=building))
    tmd = None if theta is None else lik.tmd(theta)
    r = simulate(lik.building, tmd, lik.record, method=lik.method if lik.method in ("rk4", "exact") else "rk4",
                 substeps=lik.substeps)
    if not r.stable:
        return np.nan, np.nan
    return float(r.peak()), float(r.rms())


def _detuned(building, factor):
    from tmd_bayes.physics.structure import Building

    return Building(building.masses, building.stiffnesses * float(factor), building.dampings)


def run_demo(calibration_model, design_model, settings: DemoSettings = DemoSettings(), *, workdir,
             progress: bool = False) -> DemoResult:
    """Run the demonstration (see the module docstring).

    Parameters
    ----------
    calibration_model : ModelConfig
        With a ``[structure]`` section (and optionally ``[calibration.noise_sigma_m_per_s2]``).
    design_model : ModelConfig
        The damper design model (record, objective, priors); its building must be the calibration model's
        nominal building.
    settings : DemoSettings
    workdir : path
        Where the calibration run file is written (the calibrated design reads its draws from it).
    progress : bool

    Returns
    -------
    DemoResult
    """
    from tmd_bayes.errors import UserError
    from tmd_bayes.inference.building_ensemble import EnsembleLikelihood, draws_from_run
    from tmd_bayes.inference.calibrate_run import calibrate
    from tmd_bayes.inference.calibration import CalibrationLikelihood, simulate_measurement
    from tmd_bayes.inference.gate import check_run
    from tmd_bayes.inference.mh import sample_mh
    from tmd_bayes.inference.modebin import pooled_draws
    from tmd_bayes.inference.runfile import save_run

    s = settings
    sp = calibration_model.extra.get("structure")
    if sp is None:
        raise UserError(f"{calibration_model.path}: no [structure] section")
    nb, db = sp.nominal, design_model.building
    if nb.n_floors != db.n_floors or not (np.allclose(nb.masses, db.masses) and np.allclose(nb.stiffnesses,
                                                                                          db.stiffnesses)
                                          and np.allclose(nb.dampings, db.dampings)):
        raise UserError(f"{design_model.path}: its building differs from the nominal building of "
                        f"{calibration_model.path}")
    truth = np.asarray(s.truth, dtype=float)
    if truth.size != sp.ndim:
        raise UserError(f"truth has {truth.size} multipliers, {calibration_model.path} declares {sp.ndim}")
    timings = {}
    record = design_model.record()
    t0, c0 = time.perf_counter(), cpu_seconds()
    data = simulate_measurement(sp, truth, record.segment(s.record_seconds), s.floors, s.noise,
                                np.random.default_rng(s.data_seed), method=calibration_model.method,
                                substeps=calibration_model.substeps)
    lik = CalibrationLikelihood(sp, data, calibration_model.method, calibration_model.substeps)
    noise_prior = calibration_model.extra.get("calibration", {}).get("noise")
    attrs = dict(model_path=str(calibration_model.path), model_toml=calibration_model.text,
                 data_file=f"synthetic: truth {list(map(float, truth))}, floors {list(s.floors)}, "
                           f"{s.noise:g} x RMS noise, first {s.record_seconds:g} s of {record.name}")
    cal = calibrate(lik, noise_prior, sampler="mh", chains=s.calib_chains, iterations=s.calib_iterations,
                    burn=s.calib_burn, thin=s.calib_thin, seed=s.calib_seed, progress=progress,
                    processes=s.processes, attrs=attrs)
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    run_path = workdir / "calibration.nc"
    save_run(cal, run_path)
    timings["calibration"] = (time.perf_counter() - t0, cpu_seconds() - c0)

    b_true = sp.building(truth)
    none_peak, none_rms = _true_response(design_model, b_true, None)
    nd = [_true_response(design_model, _detuned(b_true, f), None) for f in s.detuning]
    result = DemoResult(s, cal, sp, truth, none_peak, none_rms, np.array([p for p, _ in nd]),
                        np.array([r for _, r in nd]), timings=timings)
    kw = dict(chains=s.design_chains, iterations=s.design_iterations, burn=s.design_burn, thin=1, adapt=True,
              seed=s.design_seed, progress=progress, processes=s.processes)
    for name in ("nominal", "calibrated"):
        t0, c0 = time.perf_counter(), cpu_seconds()
        if name == "nominal":
            run = sample_mh(design_model, **kw)
        else:
            draws = draws_from_run(sp, run_path, s.design_draws, s.design_seed)
            run = sample_mh(design_model, likelihood=EnsembleLikelihood(design_model, sp, draws),
                            **kw)
        wall, cpu = time.perf_counter() - t0, cpu_seconds() - c0
        theta = pooled_draws(run).mean(axis=0)
        peak, rms = _true_response(design_model, b_true, theta)
        dt = [_true_response(design_model, _detuned(b_true, f), theta) for f in s.detuning]
        result.designs.append(DesignOutcome(
            name, run, check_run(run), theta, peak, rms, 1.0 - peak / none_peak, 1.0 - rms / none_rms,
            1.0 - np.array([p for p, _ in dt]) / result.none_detuning_peak,
            1.0 - np.array([r for _, r in dt]) / result.none_detuning_rms, wall, cpu))
        timings[f"design ({name})"] = (wall, cpu)
    return result
