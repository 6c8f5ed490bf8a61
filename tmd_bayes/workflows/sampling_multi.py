"""One hand-written MH run of a model with several or placed dampers, checkpointed and resumable.

The counterpart of :func:`tmd_bayes.workflows.sampling.plan_run` / :func:`~tmd_bayes.workflows.sampling.run_sample`
for ``[dampers]`` models: the same request (:class:`~tmd_bayes.workflows.sampling.SampleRequest`), the same resume
rules (the options given beside ``--resume`` must agree with the run's, the model file's text must be the one stored
in the run, the record's sha256 unchanged, the stored chains re-evaluated), the same checkpoint file
(:mod:`tmd_bayes.inference.multi_run`), and in addition: a checkpoint of another model or another number of
dampers (its parameter names, its sampled floors) is refused with a one-line error naming both.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from tmd_bayes.errors import UsageError, UserError
from tmd_bayes.fileio import RUN, check_output_path

__all__ = ["MultiPlan", "plan_multi", "run_multi_sample", "is_multi_checkpoint", "floor_chart_path"]


@dataclass
class MultiPlan:
    """The resolved run (what the command announces before sampling)."""

    model: object
    spec: object                     # inference.multi_run.MultiRunSpec
    chains: int
    seed: int
    out: Path | None
    plot: Path | None = None         # RUN.floors.png of a placement run with --out
    checkpoint: object = None        # the Checkpoint being resumed
    notes: list = field(default_factory=list)


@dataclass
class MultiResult:
    """A finished or stopped run."""

    plan: MultiPlan
    idata: object = None
    wall: float = 0.0
    finished: bool = True
    signum: int | None = None
    iterations_done: tuple = ()


def is_multi_checkpoint(ck) -> bool:
    """True when the checkpoint ``ck`` is of a run with several or placed dampers (it then resumes here)."""
    return bool(ck.floor_names) or "dampers" in ck.attrs


def floor_chart_path(model, out):
    """RUN.floors.png beside ``--out RUN.nc`` for a placement run (checked before sampling), else None."""
    from tmd_bayes.fileio import PNG

    if out is None or not model.dampers.placed:
        return None
    return check_output_path(str(Path(out).with_suffix(".floors.png")), "--out (its floor bar chart)", kind=PNG,
                             inputs=model.input_files())


def plan_multi(req, model=None) -> MultiPlan:
    """Load and check everything the run needs (``model``: the loaded ``[dampers]`` model of a new run; with
    ``req.resume`` it comes from the run file). Nothing is sampled or written.

    Raises
    ------
    UsageError
        A bad resume (another model or number of dampers, changed settings, record or model text, a damaged
        checkpoint), an output that may not be replaced, MH settings out of range.
    """
    from tmd_bayes.inference.multi_run import checkpoint_names_error, multi_run_spec

    if req.resume:
        from tmd_bayes.inference.checkpoint import read_checkpoint, settings_to_dict, verify_checkpoint
        from tmd_bayes.workflows.sampling import _check_resume, _resume_model

        ck = read_checkpoint(req.resume)
        _check_resume(req, ck)
        model, notes = _resume_model(req, ck, dampers_ok=True)
        if model.dampers is None:
            raise UsageError(f"--resume {ck.path}: the run's model has one damper on a fixed floor, the checkpoint "
                             f"is of several or placed dampers ({', '.join(ck.names)}): a run of another model")
        out = check_output_path(req.out or req.resume, "--out", kind=RUN,
                                inputs=[*model.input_files(), req.resume], continues=req.resume)
        s = ck.settings
        fm = ck.attrs.get("floor_move")
        try:
            spec = multi_run_spec(model, iterations=s.iterations, burn=s.burn, thin=s.thin, adapt=s.adapt,
                                  floor_move=None if fm is None else float(fm))
        except UserError:
            raise
        except ValueError as e:
            raise UsageError(f"--resume {ck.path}: {e}") from None
        why = checkpoint_names_error(ck, spec)
        if why is None and settings_to_dict(spec.settings) != settings_to_dict(s):
            why = "its sampler settings (steps, adaptation) are not the model's"
        if why is not None:
            raise UsageError(f"--resume {ck.path}: {why}; start a new run")
        sha = ck.attrs.get("record_sha256")
        if sha and sha != spec.likelihood.record.sha256:
            raise UsageError(f"{ck.path}: the record {spec.likelihood.record.source} differs from the one the run "
                             f"started with (record_sha256); restore it or start a new run")
        verify_checkpoint(ck, spec.loglike, spec.prior)  # before anything is announced or run
        plan = MultiPlan(model, spec, ck.chains, ck.seed, out, checkpoint=ck, notes=notes)
    else:
        out = check_output_path(req.out, "--out", kind=RUN, inputs=model.input_files()) if req.out else None
        try:
            spec = multi_run_spec(model, iterations=req.iterations, burn=req.burn, thin=req.thin, adapt=req.adapt)
        except UserError:
            raise
        except ValueError as e:  # MHSettings: burn with adapt, ...
            raise UsageError(f"sampler settings: {e}") from None
        plan = MultiPlan(model, spec, req.chains if req.chains is not None else model.sampler.chains,
                         req.seed if req.seed is not None else model.sampler.seed, out)
    plan.plot = floor_chart_path(model, plan.out)
    _check_memory(plan, req)
    return plan


def _check_memory(plan: MultiPlan, req) -> None:
    """Refuse, before any work, a run whose kept draws cannot fit in memory (as
    :func:`tmd_bayes.workflows.sampling.check_sizes` for one damper: five copies of each kept row, θ of d
    parameters, the floors of a placement run, log-likelihood, log-prior, status and the accepted flag)."""
    from tmd_bayes.fileio import require_memory

    s = plan.spec.settings
    row = 8 * (len(plan.spec.names) + len(plan.spec.floor_names)) + 18
    what = (f"--iterations {s.iterations}" if req.iterations is not None
            else f"{plan.model.path}: [sampler] iterations = {s.iterations}")
    require_memory(plan.chains * s.n_keep * 5 * row, f"{what} ({plan.chains} chains x {s.n_keep:,} kept draws)")


def run_multi_sample(plan: MultiPlan, req) -> MultiResult:
    """Run ``plan`` (checkpointed to its ``out``); a finished run is saved there before anything is summarised,
    a stopped one has its checkpoint there."""
    from tmd_bayes.inference.multi_run import sample_multi_resumable

    t0 = time.perf_counter()
    outcome = sample_multi_resumable(plan.spec, seed=plan.seed, chains=plan.chains, out=plan.out,
                                     start=plan.checkpoint, processes=req.processes, progress=req.progress,
                                     checkpoint_every=req.checkpoint_every,
                                     checkpoint_seconds=req.checkpoint_seconds)
    wall = time.perf_counter() - t0
    if not outcome.finished:
        return MultiResult(plan, finished=False, signum=int(outcome.signum),
                           iterations_done=tuple(outcome.iterations_done), wall=wall)
    idata = outcome.idata
    if plan.out is not None:
        from tmd_bayes.inference.runfile import save_run

        idata.posterior.attrs["wall_time_s"] = float(wall)
        save_run(idata, plan.out, resumes=req.resume or plan.out)
    return MultiResult(plan, idata=idata, wall=wall)
