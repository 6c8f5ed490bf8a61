"""Checkpointed, resumable Metropolis-Hastings runs with several dampers or placed dampers.

The K-damper random walk (:mod:`tmd_bayes.inference.multi`) is the single damper's
:func:`tmd_bayes.inference.mh.run_chain` on θ of 3K (or 3K - 1) parameters; the placement sampler
(:mod:`tmd_bayes.inference.placement`) is its own loop, run through
:class:`~tmd_bayes.inference.placement.PlacementRunner`. Both go through the single damper's rounds and checkpoint
file (:func:`tmd_bayes.inference.checkpoint.sample_mh_resumable`): the file's ``checkpoint`` group holds in
addition the parameter names (attrs ``names``; a resume refuses a model whose names differ: another model or
another number of dampers) and, for placement, the chains' floors (``floors`` (chain, kept, damper), attrs
``floor_names``; each chain's state holds its current floors and move counters).

:class:`MultiRunSpec` is everything a run of a model needs besides seed and chains: likelihood, prior, MH settings,
start, names, the run file's layout. The finished run file is the one :func:`~tmd_bayes.inference.multi.
sample_mh_multi` and :func:`~tmd_bayes.inference.placement.sample_placement` write, whether or not the run was
interrupted: a resumed run is bit-identical to an uninterrupted one of the same seed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

__all__ = ["MultiRunSpec", "multi_run_spec", "run_spec_chains", "sample_multi_resumable", "checkpoint_names_error",
           "sample_mh_multi", "sample_placement", "candidates_text"]


@dataclass(frozen=True, eq=False)
class MultiRunSpec:
    """A K-damper or placement MH run of one model, without seed and chains.

    ``loglike`` is ``evaluate(θ)`` (K dampers) or ``evaluate(θ, floors)`` (placement); ``runner`` None (the
    single damper's :func:`~tmd_bayes.inference.mh.run_chain`) or the placement runner; ``names`` the parameter
    names; ``floor_names`` (placement) ``floor_<name>`` of every damper; ``placed`` which of them are placed."""

    model: object
    likelihood: object
    prior: object
    settings: object
    initial: tuple
    names: tuple
    floor_names: tuple = ()
    placed: tuple = ()
    runner: Callable | None = None
    floor_move: float | None = None
    pointwise: bool = True  # over a record suite: the per-record log-likelihood of every draw in the run file

    @property
    def placement(self) -> bool:
        return self.runner is not None

    @property
    def suite(self) -> bool:
        """Whether the likelihood is over a record suite (a :class:`~tmd_bayes.inference.multi.MultiSuiteLikelihood`,
        or placement's :class:`~tmd_bayes.inference.placement.SuitePlacementLikelihood`)."""
        from tmd_bayes.inference.placement import SuitePlacementLikelihood
        from tmd_bayes.inference.suite import SuiteLikelihood

        return isinstance(self.likelihood, (SuiteLikelihood, SuitePlacementLikelihood))

    @property
    def loglike(self):
        return self.likelihood.evaluate

    # ------------------------------------------------------------------ the run file's layout
    def extra_attrs(self, parts) -> dict:
        """Run attributes besides :func:`~tmd_bayes.inference.mh.run_attrs`' (the damper set; the placement
        sampler's own: its name, floor-move probability, candidates and per-move acceptance rates)."""
        ds = self.model.dampers
        a = {"dampers": ", ".join(f"{d.name}@{d.floor}" for d in ds.dampers),
             "mass_budget": float(ds.mass_budget) if ds.mass_budget is not None else -1.0}
        if self.suite:
            a.update(aggregate=self.likelihood.aggregate, suite_records=len(self.likelihood.record))
        if self.placement:
            a["candidates"] = candidates_text(ds)
            rates = [[m[1] / m[0] if m[0] else float("nan"), m[3] / m[2] if m[2] else float("nan")]
                     for m in (r.state.moves for r in parts)]
            a.update(sampler="mh-placement", floor_move=float(self.floor_move),
                     acceptance_rate=[x[0] for x in rates], floor_acceptance_rate=[x[1] for x in rates])
        return a

    def posterior_extra(self, draws, floors) -> dict:
        """The derived masses of a mass budget (``m_d_<name>``) and each placed damper's ``floor_<name>``."""
        from tmd_bayes.inference.multi import masses_of

        ds = self.model.dampers
        out = {}
        if ds.mass_budget is not None and ds.k > 1:
            m = masses_of(draws, ds.k, ds.mass_budget)
            for i, d in enumerate(ds.dampers):
                out[f"m_d_{d.name}"] = m[..., i]
        if floors is not None:
            for i, nm in enumerate(self.floor_names):
                if self.placed[i]:
                    out[nm] = np.asarray(floors[..., i], dtype=np.int64)
        return out

    def finish(self, parts, attrs):
        """The finished run's InferenceData: the MH run-file layout (:func:`~tmd_bayes.inference.runfile.
        to_inference_data`) under the parameter names, with :meth:`posterior_extra`."""
        from tmd_bayes.inference.runfile import to_inference_data

        idata = to_inference_data(parts, attrs, self.names)
        n = idata.posterior.sizes["draw"]
        draws = np.stack([r.draws[:n] for r in parts])
        floors = np.stack([r.floors[:n] for r in parts]) if self.placement else None
        for nm, v in self.posterior_extra(draws, floors).items():
            idata.posterior[nm] = (("chain", "draw"), v)
        if self.suite and self.pointwise and self.placement:  # each draw on its own floors
            from tmd_bayes.inference.placement import placement_pointwise

            placement_pointwise(idata, self.likelihood, self.model.dampers, self.names)
        elif self.suite and self.pointwise:
            from tmd_bayes.inference.suite import attach_pointwise

            attach_pointwise(idata, self.likelihood, progress=False, names=self.names)
        return idata


def candidates_text(ds) -> str:
    """Each damper's candidate floors (a fixed damper: its floor), as the run's attrs ``candidates`` hold them."""
    return "; ".join(f"{d.name}: {list(d.candidates) if d.candidates else d.floor}" for d in ds.dampers)


def multi_run_spec(model, *, iterations=None, burn=None, thin=None, adapt=None, floor_move=None, likelihood=None,
                   pointwise: bool = True) -> MultiRunSpec:
    """The :class:`MultiRunSpec` of a model with several dampers or placed ones (the model's ``[sampler]`` where an
    argument is None; every chain starts at the dampers' ``initial`` values). ``likelihood``: default
    :func:`~tmd_bayes.inference.multi.likelihood_from_model` (over a ``[record] suite`` a
    :class:`~tmd_bayes.inference.multi.MultiSuiteLikelihood`); over a suite the finished run also holds the
    per-record log-likelihood of every draw (the ``log_likelihood`` group, for ``arviz.loo``) unless
    ``pointwise`` is False.

    Raises
    ------
    MultiDamperError
        The dampers' initial values outside the prior's support or without a finite likelihood; ``adapt`` with
        placed dampers.
    ValueError
        Invalid MH settings (the message names the setting).
    """
    from tmd_bayes.inference.likelihood import STATUS_OK
    from tmd_bayes.inference.mh import MHSettings
    from tmd_bayes.inference.multi import (MultiDamperError, initial_step, initial_theta, likelihood_from_model,
                                           parameter_names, prior_from_model)
    from tmd_bayes.inference.placement import FLOOR_MOVE, PlacementRunner, placement_likelihood
    from tmd_bayes.inference.priors import JointPrior

    ds = model.dampers
    sm = model.sampler
    kw = dict(iterations=sm.iterations if iterations is None else int(iterations),
              burn=sm.burn if burn is None else float(burn), thin=sm.thin if thin is None else int(thin))
    if ds.placed:
        lk = placement_likelihood(model)
        if ds.k == 1:
            prior = JointPrior.from_config(ds.dampers[0].priors)
            names = ("m_d", "k_d", "c_d")
            theta0, step = np.array(ds.dampers[0].initial, dtype=float), np.array(ds.dampers[0].step, dtype=float)
        else:
            prior = prior_from_model(model)
            names = parameter_names(ds)
            theta0, step = initial_theta(ds), initial_step(ds)
        fm = FLOOR_MOVE if floor_move is None else float(floor_move)
        settings = MHSettings(step=tuple(step), **kw)
        lp, (ll, st) = prior.logpdf(theta0), lk.evaluate(theta0, ds.floors)
        if not (np.isfinite(lp) and st == STATUS_OK and np.isfinite(ll)):
            raise MultiDamperError(f"{model.path}: the start θ = {np.round(theta0, 6).tolist()} on floors "
                                   f"{list(ds.floors)} has no finite posterior density")
        return MultiRunSpec(model, lk, prior, settings, tuple(float(x) for x in theta0), tuple(names),
                            tuple(f"floor_{d.name}" for d in ds.dampers),
                            tuple(d.candidates is not None for d in ds.dampers),
                            PlacementRunner(tuple(d.candidates for d in ds.dampers), tuple(ds.floors), fm,
                                            adapt=bool(adapt)), fm)
    lk = likelihood_from_model(model) if likelihood is None else likelihood
    pr = prior_from_model(model)
    settings = MHSettings(step=tuple(initial_step(ds)), adapt=sm.adapt if adapt is None else bool(adapt), **kw)
    start = initial_theta(ds)
    if not np.isfinite(pr.logpdf(start)) or lk.evaluate(start)[1] != STATUS_OK:
        raise MultiDamperError(f"{model.path}: the dampers' initial values (θ = {np.round(start, 6).tolist()}) are "
                               f"outside the prior's support or give no finite likelihood")
    return MultiRunSpec(model, lk, pr, settings, tuple(float(x) for x in start), parameter_names(ds),
                        pointwise=bool(pointwise))


def _attrs(spec: MultiRunSpec, seed, chains, parts) -> dict:
    from datetime import datetime, timezone

    from tmd_bayes._version import __version__
    from tmd_bayes.inference.mh import run_attrs

    a = run_attrs(spec.model, spec.likelihood, spec.prior, spec.settings, seed, chains, spec.initial, parts,
                  init="paper")
    a.update(created=datetime.now(timezone.utc).isoformat(timespec="seconds"), tmd_bayes_version=__version__)
    a.update(spec.extra_attrs(parts))
    return a


def run_spec_chains(spec: MultiRunSpec, *, seed: int, chains: int, processes=None, progress=False):
    """The run of ``spec`` without checkpoints or signal handling (the library's
    :func:`~tmd_bayes.inference.multi.sample_mh_multi`, :func:`~tmd_bayes.inference.placement.sample_placement`):
    the same chains as :func:`sample_multi_resumable`'s; returns the finished InferenceData."""
    from tmd_bayes.inference.checkpoint import run_chains_resumable

    parts, _ = run_chains_resumable(spec.loglike, spec.prior, spec.initial, spec.settings, int(seed), int(chains),
                                    processes=processes, progress=progress, runner=spec.runner)
    return spec.finish(parts, _attrs(spec, seed, chains, parts))


def sample_multi_resumable(spec: MultiRunSpec, *, seed: int, chains: int, out=None, start=None, processes=None,
                           progress=False, checkpoint_every: int = 0, checkpoint_seconds: float | None = None):
    """:func:`tmd_bayes.inference.checkpoint.sample_mh_resumable` for ``spec``: rounds checkpointed to ``out``
    (every ``checkpoint_every`` iterations, every ``checkpoint_seconds`` seconds, on SIGINT/SIGTERM/SIGHUP);
    ``start`` a :class:`~tmd_bayes.inference.checkpoint.Checkpoint` of this model to continue (check it with
    :func:`checkpoint_names_error` first). Returns the :class:`~tmd_bayes.inference.checkpoint.RunOutcome`."""
    from tmd_bayes.inference.checkpoint import DEFAULT_CHECKPOINT_SECONDS, sample_mh_resumable

    sec = DEFAULT_CHECKPOINT_SECONDS if checkpoint_seconds is None else float(checkpoint_seconds)
    return sample_mh_resumable(
        spec.model, spec.likelihood, spec.prior, spec.settings, seed=int(seed), chains=int(chains),
        initial=spec.initial, out=out, start=start, processes=processes, progress=progress,
        checkpoint_every=checkpoint_every, checkpoint_seconds=sec, init="paper", names=spec.names,
        floor_names=spec.floor_names, runner=spec.runner, extra_attrs=spec.extra_attrs,
        posterior_extra=spec.posterior_extra, finish=spec.finish)


def checkpoint_names_error(ck, spec: MultiRunSpec) -> str | None:
    """Why the checkpoint ``ck`` cannot continue a run of ``spec``'s model (None when it can): other parameter
    names (another model, another number of dampers, a mass budget added or removed), floors where the model
    samples none or none where it does, a stored floor that is not among a damper's candidates."""
    if tuple(ck.names) != tuple(spec.names):
        return (f"the checkpoint is of {len(ck.names)} parameters ({', '.join(ck.names)}), the model has "
                f"{len(spec.names)} ({', '.join(spec.names)}): a run of another model or another number of dampers")
    if tuple(ck.floor_names) != tuple(spec.floor_names):
        return ("the checkpoint samples the floors " + (", ".join(ck.floor_names) or "of no damper")
                + ", the model " + (", ".join(spec.floor_names) or "of no damper")
                + ": a run of another model")
    if spec.placement:
        ds = spec.model.dampers
        if "candidates" in ck.attrs and str(ck.attrs["candidates"]) != candidates_text(ds):
            return (f"the checkpoint's dampers take the floors {ck.attrs['candidates']}, the model's "
                    f"{candidates_text(ds)}: a run of another model")
        for k, r in enumerate(ck.partials):
            if r is None:
                continue
            rows = [tuple(r.state.floors)] + ([tuple(x) for x in np.unique(r.floors, axis=0)] if r.n_kept else [])
            for row in rows:
                if len(row) != ds.k:
                    return f"chain {k}: floors of {len(row)} dampers, the model has {ds.k}"
                for d, f in zip(ds.dampers, row):
                    allowed = d.candidates if d.candidates is not None else (d.floor,)
                    if int(f) not in allowed:
                        return f"chain {k}: damper {d.name} on floor {int(f)}, not among its floors {list(allowed)}"
    return None


def sample_mh_multi(model, *, chains=None, iterations=None, burn=None, thin=None, seed=None, adapt=None,
                    processes=None, progress=True, likelihood=None, pointwise=None):
    """Sample a model with several dampers by the hand-written MH (:func:`tmd_bayes.inference.mh.run_chain` per
    chain); returns ``arviz.InferenceData`` (posterior variables :func:`~tmd_bayes.inference.multi.parameter_names`,
    plus the derived ``m_d_<name>`` with a mass budget). Every chain starts at the dampers' ``initial`` values (each
    with its own seed). The same run with checkpoints and resumption: :func:`sample_multi_resumable`."""
    spec = multi_run_spec(model, iterations=iterations, burn=burn, thin=thin, adapt=adapt, likelihood=likelihood,
                          pointwise=pointwise is not False)
    sm = model.sampler
    return run_spec_chains(spec, seed=sm.seed if seed is None else int(seed),
                           chains=sm.chains if chains is None else int(chains), processes=processes,
                           progress=progress)


def sample_placement(model, *, chains=None, iterations=None, burn=None, thin=None, seed=None,
                     floor_move: float | None = None, processes: int | None = 1, progress: bool = False,
                     adapt: bool = False):
    """Sample a model whose dampers' floors are parameters (``[dampers.NAME] floors``) by the placement MH
    (:mod:`tmd_bayes.inference.placement`); returns ``arviz.InferenceData``: the continuous parameters (names of
    :func:`tmd_bayes.inference.multi.parameter_names`, or m_d, k_d, c_d for one damper), the derived masses with a
    budget, and ``floor_<name>`` per placed damper. ``floor_move``: the probability of a floor move (default
    :data:`~tmd_bayes.inference.placement.FLOOR_MOVE`). Chains run one after the other unless ``processes`` says
    otherwise (the result does not depend on it). The same run with checkpoints: :func:`sample_multi_resumable`."""
    spec = multi_run_spec(model, iterations=iterations, burn=burn, thin=thin, floor_move=floor_move, adapt=adapt)
    sm = model.sampler
    return run_spec_chains(spec, seed=sm.seed if seed is None else int(seed),
                           chains=sm.chains if chains is None else int(chains), processes=processes,
                           progress=progress)
