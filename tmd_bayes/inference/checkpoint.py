"""Interrupted runs lose nothing: Metropolis-Hastings chains run in rounds, checkpointed to the run file.

A run is driven by :func:`run_chains_resumable`. Each chain runs in *rounds*: a round ends at the next
multiple of ``checkpoint_every`` iterations, after ``checkpoint_seconds`` seconds, at the end of the
chain, or as soon as a stop is requested (SIGINT/SIGTERM, polled every :data:`tmd_bayes.inference.mh.TICK`
iterations). After every round that leaves work to do, the partial chains are handed to a checkpoint
callback, which :func:`sample_mh_resumable` uses to write the run file atomically (temporary file, then
rename). Because :func:`tmd_bayes.inference.mh.run_chain` draws its noise in blocks aligned to absolute iteration
numbers and its :class:`~tmd_bayes.inference.mh.ChainState` holds everything else, where a chain is cut makes no
difference: an interrupted and resumed run is bit-identical to an uninterrupted one, whatever the
number of worker processes.

Signals
-------
:class:`StopOnSignal` (a context manager, main thread) turns SIGINT, SIGTERM and SIGHUP into a shared
``multiprocessing`` event. Worker processes are started with the same event and set it themselves on
those signals (a terminal's Ctrl-C reaches the whole process group), so every worker stops cleanly at
its next poll and returns its partial chain to the parent, which writes the checkpoint. Further signals
within :attr:`StopOnSignal.GRACE` seconds of the first are absorbed (the checkpoint is on its way); a
later one raises ``KeyboardInterrupt`` (the run file is still whole: it is only ever replaced by a
rename, with the signals held back while it is written). Workers die with their parent
(:func:`tmd_bayes.procs.die_with_parent`), so a ``kill -9`` of the run leaves no worker behind.

Checkpoint file layout
----------------------
The run file of an unfinished run is an ordinary run file (``posterior``, ``sample_stats``, attrs) whose
draws are the first ``draws_common`` kept draws that *every* chain has, with attrs ``complete = 0``,
``iterations_done`` (per chain) and ``resume_with``, plus a group ``checkpoint``:

``draws`` (chain, kept, param), ``accepted``, ``log_likelihood``, ``log_prior``, ``status`` (chain, kept)
    every kept draw of every chain so far (padded after ``n_kept``);
``n_kept`` (chain,)
    kept draws per chain;
attrs ``format`` (1), ``states`` (JSON: one :class:`~tmd_bayes.inference.mh.ChainState` per chain, or null for a
    chain not started: iteration, θ, its log-likelihood and log-prior, the bit generator's state,
    proposal Cholesky factor, adaptation mean/M2/count, counters), ``metas`` (JSON), ``settings`` (JSON:
    all :class:`~tmd_bayes.inference.mh.MHSettings` fields), ``seed``, ``chains``, ``initial`` (JSON: one start, or one per chain),
    ``model_path_abs``, ``names`` (JSON: the parameter names; m_d, k_d, c_d for one damper, the K-damper run's
    for several: a resume refuses a model whose names differ);
``floors`` (chain, kept, damper), attrs ``floor_names`` (JSON)
    only in a placement run (:mod:`tmd_bayes.inference.placement`, the floors as parameters): every kept draw's
    floors; its chains' states also hold ``floors`` and ``moves`` (see :class:`~tmd_bayes.inference.mh.ChainState`),
    and their generator state is the exact one where the chain stopped (that sampler draws its noise per
    iteration, so the state is checked as a PCG64 state, not replayed from the seed).

Floats go through JSON as ``repr`` (shortest round-trip), so θ and the log densities are restored
exactly. The finished run file has the usual layout only, with ``complete = 1``.
"""

from __future__ import annotations

import json
import math
import signal
import threading
import time
import warnings
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from tmd_bayes.errors import UsageError
from tmd_bayes.inference.params import PARAM_NAMES
from tmd_bayes.procs import STOP_SIGNALS
from tmd_bayes.inference.mh import (_N_STATUS, ChainResult, ChainState, MHSettings, chain_initial, chain_seeds, run_attrs,
                                    run_chain)

__all__ = ["CHECKPOINT_GROUP", "FORMAT", "state_to_dict", "state_from_dict", "settings_to_dict",
           "settings_from_dict", "Checkpoint", "write_checkpoint", "read_checkpoint", "holds_checkpoint", "StopOnSignal",
           "run_chains_resumable", "RunOutcome", "sample_mh_resumable", "DEFAULT_CHECKPOINT_SECONDS", "verify_checkpoint",
           "checkpoint_from_parts"]

CHECKPOINT_GROUP = "checkpoint"
FORMAT = 1
#: default time between periodic checkpoints, s
DEFAULT_CHECKPOINT_SECONDS = 60.0


# --------------------------------------------------------------------------- state <-> JSON


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    return x


def state_to_dict(state: ChainState) -> dict:
    """A :class:`~tmd_bayes.inference.mh.ChainState` as plain JSON-able values (exact for floats and ints); the
    placement fields (``floors``, ``moves``) only where the chain has them."""
    return {f.name: _jsonable(getattr(state, f.name)) for f in fields(state)
            if not (f.name in _PLACEMENT_FIELDS and getattr(state, f.name) is None)}


#: the fields of a placement chain's state (absent from every other chain's)
_PLACEMENT_FIELDS = ("floors", "moves")


def state_from_dict(d: dict) -> ChainState:
    """Inverse of :func:`state_to_dict`."""
    return ChainState(
        iteration=int(d["iteration"]), theta=np.array(d["theta"], dtype=float),
        log_likelihood=float(d["log_likelihood"]), log_prior=float(d["log_prior"]),
        rng_state=d["rng_state"], bit_generator=str(d["bit_generator"]),
        proposal_chol=np.array(d["proposal_chol"], dtype=float), proposal_diagonal=bool(d["proposal_diagonal"]),
        adapt_n=int(d["adapt_n"]), adapt_mean=np.array(d["adapt_mean"], dtype=float),
        adapt_m2=np.array(d["adapt_m2"], dtype=float), n_accepted=int(d["n_accepted"]),
        n_accepted_kept=int(d["n_accepted_kept"]), n_stored=int(d["n_stored"]),
        status_counts=_pad_counts(d["status_counts"]),
        floors=None if d.get("floors") is None else tuple(int(f) for f in d["floors"]),
        moves=None if d.get("moves") is None else tuple(int(m) for m in d["moves"]))


def _pad_counts(counts) -> tuple:
    """Status counts of a checkpoint; one written before the stroke status existed has four."""
    c = [int(x) for x in counts]
    return tuple(c + [0] * (_N_STATUS - len(c)))


def settings_to_dict(s: MHSettings) -> dict:
    """Every :class:`~tmd_bayes.inference.mh.MHSettings` field (``cov`` as nested lists or None)."""
    return {f.name: _jsonable(getattr(s, f.name)) for f in fields(s)}


def settings_from_dict(d: dict) -> MHSettings:
    """Inverse of :func:`settings_to_dict`."""
    kw = dict(d)
    kw["step"] = tuple(kw["step"])
    if kw.get("cov") is not None:
        kw["cov"] = np.array(kw["cov"], dtype=float)
    return MHSettings(**kw)


# --------------------------------------------------------------------------- the file


@dataclass(frozen=True, eq=False)
class Checkpoint:
    """An unfinished run read back from its file.

    Attributes
    ----------
    path : Path
    attrs : dict
        The run attributes (model_toml, model_path, seed, ...).
    settings : MHSettings
    seed, chains : int
    initial : tuple of float, shape (d,), or one such tuple per chain
    partials : list of ChainResult or None, length ``chains``
        None for a chain that had not started.
    model_path_abs : str
    names : tuple of str
        The parameter names (m_d, k_d, c_d for one damper; :func:`tmd_bayes.inference.multi.parameter_names` for
        several), in θ's order.
    floor_names : tuple of str
        ``floor_<name>`` of each damper of a placement run (its chains' states hold every damper's floor, in
        the model's order; empty for every other run).
    """

    path: Path
    attrs: dict
    settings: MHSettings
    seed: int
    chains: int
    initial: tuple
    partials: list
    model_path_abs: str
    names: tuple = ("m_d", "k_d", "c_d")
    floor_names: tuple = ()

    @property
    def placement(self) -> bool:
        """True for a run of the placement sampler (floors as parameters)."""
        return bool(self.floor_names)

    @property
    def iterations_done(self) -> list[int]:
        return [0 if r is None else r.state.iteration for r in self.partials]


class _Rows:
    """The five per-draw arrays of a chain (duck-types ChainResult for ``to_inference_data``)."""

    def __init__(self, draws, accepted, ll, lp, status):
        self.draws, self.accepted, self.log_likelihood, self.log_prior, self.status = draws, accepted, ll, lp, status


def _padded(partials: Sequence[ChainResult | None], d: int, n_max: int) -> dict:
    c = len(partials)
    out = {"draws": np.full((c, n_max, d), np.nan), "accepted": np.zeros((c, n_max), dtype=bool),
           "log_likelihood": np.full((c, n_max), np.nan), "log_prior": np.full((c, n_max), np.nan),
           "status": np.zeros((c, n_max), dtype=np.int8)}
    for k, r in enumerate(partials):
        if r is None:
            continue
        n = r.n_kept
        out["draws"][k, :n] = r.draws
        out["accepted"][k, :n] = r.accepted
        out["log_likelihood"][k, :n] = r.log_likelihood
        out["log_prior"][k, :n] = r.log_prior
        out["status"][k, :n] = r.status
    return out


def write_checkpoint(path: str | Path, partials: Sequence[ChainResult | None], attrs: dict, *,
                     settings: MHSettings, seed: int, initial, model_path_abs: str = "",
                     names: Sequence[str] | None = None, floor_names: Sequence[str] = (),
                     posterior_extra: Callable | None = None) -> Path:
    """Write an unfinished run to ``path`` atomically (see the module docstring for the layout).

    Parameters
    ----------
    partials : list of ChainResult or None, length chains
        The chains so far (None: not started).
    attrs : dict
        Run attributes (as :func:`tmd_bayes.inference.mh.run_attrs` gives them); ``complete``,
        ``iterations_done``, ``draws_per_chain``, ``draws_common`` and ``resume_with`` are set here.
    settings, seed, initial
        What the chains were started with (stored for the resume).
    model_path_abs : str
        The model file, absolute (where ``--resume`` looks for it).
    names : sequence of str, optional
        Parameter names (default m_d, k_d, c_d); stored (attrs ``names``), so that a resume can refuse a run of
        another model or another number of dampers.
    floor_names : sequence of str
        A placement run: ``floor_<name>`` of every damper (the chains' floors, array ``floors`` (chain, kept, K)
        in the checkpoint group and the placed dampers' ``floor_<name>`` in the posterior).
    posterior_extra : callable(draws (chain, draw, d), floors (chain, draw, K) or None) -> {name: (chain, draw)
        array}, optional
        More posterior variables of the common draws: derived ones (the masses of a mass budget), the placed
        dampers' ``floor_<name>``.
    """
    import xarray as xr

    from tmd_bayes.fileio import write_bytes_atomic
    from tmd_bayes.inference.runfile import clean_attrs, idata_groups, netcdf_bytes, to_inference_data
    from tmd_bayes.procs import signals_deferred

    path = Path(path)
    d = int(np.asarray(initial, dtype=float).shape[-1])
    kept = [0 if r is None else r.n_kept for r in partials]
    n_common, n_max = min(kept), max(kept)
    arrays = _padded(partials, d, n_max + 1)  # one spare row: to_inference_data wants >= 1 draw
    rows = [_Rows(arrays["draws"][k], arrays["accepted"][k], arrays["log_likelihood"][k], arrays["log_prior"][k],
                  arrays["status"][k]) for k in range(len(partials))]
    a = dict(attrs)
    a.update(complete=0, iterations_done=[0 if r is None else int(r.state.iteration) for r in partials],
             resume_with=f"tmd-bayes sample --resume {path}")
    with warnings.catch_warnings():  # "more chains than draws" while few draws are kept: expected here
        warnings.simplefilter("ignore", UserWarning)
        idata = to_inference_data(rows, a, names=names).isel(draw=slice(0, n_common))
    K = len(floor_names)
    floors = np.zeros((len(partials), n_max, K), dtype=np.int64)
    for k, r in enumerate(partials):
        if K and r is not None and r.floors is not None:
            floors[k, :r.n_kept] = r.floors
    if posterior_extra is not None:
        common = arrays["draws"][:, :n_common]
        for nm, v in posterior_extra(common, floors[:, :n_common] if K else None).items():
            idata.posterior[nm] = (("chain", "draw"), np.asarray(v))
    a.update(draws_per_chain=kept, draws_common=n_common)
    a = clean_attrs(a)
    for g in ("posterior", "sample_stats"):
        idata[g].attrs.clear()
        idata[g].attrs.update(a)
    data = {"draws": (("chain", "kept", "param"), arrays["draws"][:, :n_max]),
            "accepted": (("chain", "kept"), arrays["accepted"][:, :n_max]),
            "log_likelihood": (("chain", "kept"), arrays["log_likelihood"][:, :n_max]),
            "log_prior": (("chain", "kept"), arrays["log_prior"][:, :n_max]),
            "status": (("chain", "kept"), arrays["status"][:, :n_max]),
            "n_kept": (("chain",), np.array(kept, dtype=np.int64))}
    # the parameter names (a resume refuses a model whose names differ); unnamed runs of another size store none
    extra = {"names": json.dumps(list(names))} if names is not None else \
        ({"names": json.dumps(list(PARAM_NAMES))} if d == len(PARAM_NAMES) else {})
    if K:
        data["floors"] = (("chain", "kept", "damper"), floors)
        extra["floor_names"] = json.dumps(list(floor_names))
    ck = xr.Dataset(
        data,
        coords={"chain": np.arange(len(partials))},
        attrs={**extra, "format": FORMAT,
               "states": json.dumps([None if r is None else state_to_dict(r.state) for r in partials]),
               "metas": json.dumps([None if r is None else _jsonable(r.meta) for r in partials]),
               "settings": json.dumps(settings_to_dict(settings)), "seed": int(seed), "chains": len(partials),
               "initial": json.dumps(np.asarray(initial, dtype=float).tolist()), "model_path_abs": str(model_path_abs)})
    with signals_deferred():
        write_bytes_atomic(path, netcdf_bytes(idata_groups(idata) + [(CHECKPOINT_GROUP, ck)]))
    return path


def read_checkpoint(path: str | Path) -> Checkpoint:
    """Read an unfinished run written by :func:`write_checkpoint`.

    Raises
    ------
    UsageError
        ``RUN.nc: not a netCDF run file``, ``RUN.nc: the run is complete ...`` (no checkpoint in it), or
        ``RUN.nc: damaged checkpoint (...)``.
    """
    import xarray as xr

    from tmd_bayes.inference.runfile import load_run

    path = Path(path)
    idata = load_run(path)  # UsageError: not a netCDF run file
    attrs = dict(idata.posterior.attrs)
    if CHECKPOINT_GROUP not in idata.groups():
        state = "complete" if int(attrs.get("complete", 1)) else "not resumable"
        raise UsageError(f"{path}: the run is {state} (no checkpoint in it); nothing to resume")
    try:
        ck = xr.open_dataset(str(path), group=CHECKPOINT_GROUP, engine="h5netcdf").load()
        arrays = {k: ck[k].values for k in ("draws", "accepted", "log_likelihood", "log_prior", "status", "n_kept")}
        if "floors" in ck:  # a placement run's floors
            arrays["floors"] = ck["floors"].values
    except (KeyError, ValueError, TypeError, AttributeError, IndexError, OverflowError) as e:
        raise UsageError(f"{path}: damaged checkpoint ({type(e).__name__}: {e})") from None
    return checkpoint_from_parts(path, attrs, dict(ck.attrs), arrays)


def checkpoint_from_parts(path: str | Path, attrs: dict, ck_attrs: dict, arrays: dict) -> Checkpoint:
    """The :class:`Checkpoint` of a run file's parts, every field checked against the others and against the
    run's attributes (what :func:`read_checkpoint` does once it has read them).

    Parameters
    ----------
    path : path
        For the messages.
    attrs : dict
        The run's posterior attributes.
    ck_attrs : dict
        The checkpoint group's attributes (``format``, ``states``, ``settings``, ``seed``, ...).
    arrays : dict
        ``draws`` (chain, kept, param), ``accepted``, ``log_likelihood``, ``log_prior``, ``status`` (chain,
        kept) and ``n_kept`` (chain,); a placement run's ``floors`` (chain, kept, damper).

    Raises
    ------
    UsageError
        ``RUN.nc: damaged checkpoint (...)`` naming the field that does not match.
    """
    path = Path(path)
    try:
        if int(ck_attrs["format"]) != FORMAT:
            raise ValueError(f"checkpoint format {ck_attrs['format']}, this version reads {FORMAT}")
        settings = settings_from_dict(json.loads(ck_attrs["settings"]))
        states = json.loads(ck_attrs["states"])
        metas = json.loads(ck_attrs["metas"])
        chains = int(ck_attrs["chains"])
        n_kept = np.asarray(arrays["n_kept"])
        if len(states) != chains or n_kept.shape != (chains,):
            raise ValueError(f"{len(states)} chain states for {chains} chains")
        names = tuple(str(x) for x in json.loads(ck_attrs["names"])) if "names" in ck_attrs else \
            (PARAM_NAMES if settings.ndim == len(PARAM_NAMES) else tuple(f"theta_{i}" for i in range(settings.ndim)))
        floor_names = tuple(str(x) for x in json.loads(ck_attrs["floor_names"])) if "floor_names" in ck_attrs else ()
        if len(names) != settings.ndim:
            raise _Damaged(f"{len(names)} parameter names for {settings.ndim} parameters")
        if bool(floor_names) != ("floors" in arrays):
            raise _Damaged("floor names without floors" if floor_names else "floors without floor names")
        partials = []
        for k, sd in enumerate(states):
            if sd is None:
                partials.append(None)
                continue
            n = int(n_kept[k])
            st = state_from_dict(sd)
            if st.n_stored != n:
                raise ValueError(f"chain {k}: state says {st.n_stored} kept draws, the file holds {n}")
            fl = None
            if floor_names:
                fl = np.asarray(arrays["floors"])[k, :n]
                if fl.shape != (n, len(floor_names)) or not np.issubdtype(fl.dtype, np.integer):
                    raise _Damaged(f"chain {k}: kept floors of shape {fl.shape} ({fl.dtype}), expected "
                                   f"({n}, {len(floor_names)}) integers")
                fl = np.array(fl, dtype=np.int64)
            if bool(floor_names) != (st.floors is not None and st.moves is not None):
                raise _Damaged(f"chain {k}: " + ("a placement run's state without floors or move counts"
                                                 if floor_names else "floors in the state of a run without floors"))
            partials.append(ChainResult(
                np.array(arrays["draws"][k, :n], dtype=float), np.array(arrays["accepted"][k, :n], dtype=bool),
                np.array(arrays["log_likelihood"][k, :n], dtype=float),
                np.array(arrays["log_prior"][k, :n], dtype=float),
                np.array(arrays["status"][k, :n], dtype=np.int8), st, settings, dict(metas[k] or {}), floors=fl))
        ini = np.asarray(json.loads(ck_attrs["initial"]), dtype=float)  # one start (d,) or one per chain (chains, d)
        initial = tuple(float(x) for x in ini) if ini.ndim == 1 else tuple(tuple(float(x) for x in r) for r in ini)
        seed = int(ck_attrs["seed"])
        _check_fields(attrs, settings, seed, chains, ini, partials)
        return Checkpoint(path, attrs, settings, seed, chains, initial, partials,
                          str(ck_attrs.get("model_path_abs", "")), names, floor_names)
    except _Damaged as e:
        raise UsageError(f"{path}: damaged checkpoint ({e})") from None
    except (KeyError, ValueError, TypeError, AttributeError, IndexError, OverflowError) as e:
        raise UsageError(f"{path}: damaged checkpoint ({type(e).__name__}: {e})") from None


class _Damaged(Exception):
    """A checkpoint field that does not match the rest of the run (the text says which)."""


def _expected_kept(iteration: int, s: MHSettings) -> int:
    """Kept draws after ``iteration`` iterations (default mode): iterations i >= n_burn with (i - n_burn) % thin == 0."""
    return max(0, -(-(iteration - s.n_burn) // s.thin))


def _expected_rng_state(seed: int, chains: int, k: int, iteration: int, d: int) -> dict:
    """Chain k's bit-generator state at the start of the noise block holding ``iteration``: the chain's own
    ``SeedSequence(seed).spawn(chains)[k]`` advanced by the blocks before it (see :mod:`~tmd_bayes.inference.mh`)."""
    from tmd_bayes.inference.mh import BLOCK

    rng = np.random.Generator(np.random.PCG64(chain_seeds(seed, chains)[k]))
    for _ in range(iteration // BLOCK):
        rng.standard_normal((BLOCK, d))
        rng.random(BLOCK)
    return rng.bit_generator.state


def _finite(name, a, shape=None):
    a = np.asarray(a, dtype=float)
    if shape is not None and a.shape != shape:
        raise _Damaged(f"{name} has shape {a.shape}, expected {shape}")
    if not np.all(np.isfinite(a)):
        raise _Damaged(f"{name} is not finite")
    return a


def _check_fields(attrs: dict, s: MHSettings, seed: int, chains: int, ini: np.ndarray, partials) -> None:
    """Every field of a checkpoint against the others and the run's attributes (no likelihood needed)."""
    d = s.ndim
    for key, have in (("iterations", s.iterations), ("burn", s.burn), ("thin", s.thin), ("seed", seed),
                      ("chains", chains)):
        if key in attrs and float(np.asarray(attrs[key]).ravel()[0]) != float(have):
            raise _Damaged(f"settings say {key} = {have}, the run's attributes {attrs[key]}")
    if chains < 1:
        raise _Damaged(f"chains = {chains}")
    if not (ini.shape == (d,) or ini.shape == (chains, d)):
        raise _Damaged(f"initial has shape {ini.shape}, expected ({d},) or ({chains}, {d})")
    _finite("initial", ini)
    prop = s.proposal()
    for k, r in enumerate(partials):
        if r is None:
            continue
        st, where = r.state, f"chain {k}"
        i = st.iteration
        if not 0 <= i <= s.iterations:
            raise _Damaged(f"{where}: iteration = {i}, outside [0, {s.iterations}]")
        _finite(f"{where}: theta", st.theta, (d,))
        for name, v in (("log_likelihood", st.log_likelihood), ("log_prior", st.log_prior)):
            if not math.isfinite(v):
                raise _Damaged(f"{where}: {name} = {v!r} is not finite")
        want = (i - s.n_burn) if s.keep_accepted_only else _expected_kept(i, s)
        if (s.keep_accepted_only and not 0 <= st.n_stored <= max(0, want)) or \
                (not s.keep_accepted_only and st.n_stored != want):
            raise _Damaged(f"{where}: {st.n_stored} kept draws after {i} iterations (expected "
                           f"{'at most ' if s.keep_accepted_only else ''}{max(0, want)})")
        counts = np.asarray(st.status_counts)
        if np.any(counts < 0) or int(counts.sum()) != i:
            raise _Damaged(f"{where}: status counts {list(st.status_counts)} do not add up to iteration = {i}")
        if not 0 <= st.n_accepted <= i or not 0 <= st.n_accepted_kept <= min(st.n_accepted, max(0, i - s.n_burn)):
            raise _Damaged(f"{where}: {st.n_accepted} accepted ({st.n_accepted_kept} after burn-in) in {i} iterations")
        chol = _finite(f"{where}: proposal Cholesky factor", st.proposal_chol, (d, d))
        if np.any(np.triu(chol, 1) != 0) or not np.all(np.diag(chol) > 0):
            raise _Damaged(f"{where}: the proposal Cholesky factor is not lower triangular with a positive diagonal")
        if st.proposal_diagonal and np.any(np.tril(chol, -1) != 0):
            raise _Damaged(f"{where}: a diagonal proposal with off-diagonal terms")
        if not s.adapt or i <= min(s.adapt_start, s.n_burn):
            if not np.array_equal(chol, np.asarray(prop.chol)) or bool(st.proposal_diagonal) != bool(prop.diagonal):
                raise _Damaged(f"{where}: the proposal differs from the settings' (no adaptation has happened)")
        if not 0 <= st.adapt_n <= i or (not s.adapt and st.adapt_n != 0):
            raise _Damaged(f"{where}: adaptation count {st.adapt_n} after {i} iterations")
        _finite(f"{where}: adaptation mean", st.adapt_mean, (d,))
        _finite(f"{where}: adaptation M2", st.adapt_m2, (d, d))
        if st.bit_generator != "PCG64":
            raise _Damaged(f"{where}: bit generator {st.bit_generator!r}, the runs use PCG64")
        if st.floors is not None:  # a placement chain: its noise is drawn per iteration, not replayable from the seed
            _check_placement_state(st, r, where)
        else:
            try:
                expect = _expected_rng_state(seed, chains, k, i, d)
            except Exception as e:  # noqa: BLE001 - a seed that cannot seed is damage too
                raise _Damaged(f"{where}: the seed cannot be replayed ({type(e).__name__})") from None
            if json.dumps(_jsonable(st.rng_state), sort_keys=True) != json.dumps(_jsonable(expect), sort_keys=True):
                raise _Damaged(f"{where}: the random generator's state is not the one seed {seed} gives at "
                               f"iteration {i}")
        n = r.n_kept
        _finite(f"{where}: kept draws", r.draws, (n, d))
        _finite(f"{where}: kept log-likelihoods", r.log_likelihood, (n,))
        _finite(f"{where}: kept log-priors", r.log_prior, (n,))
        if np.any((r.status < 0) | (r.status >= _N_STATUS)):
            raise _Damaged(f"{where}: a kept status outside 0..{_N_STATUS - 1}")
        if not s.keep_accepted_only and int(np.sum(r.accepted)) > st.n_accepted_kept:
            raise _Damaged(f"{where}: {int(np.sum(r.accepted))} kept draws marked accepted, but "
                           f"{st.n_accepted_kept} acceptances after burn-in")


def _check_placement_state(st, r, where) -> None:
    """The fields of a placement chain's state (:mod:`tmd_bayes.inference.placement`): floors >= 1, move counts
    that add up (every iteration is one move), a generator state that a PCG64 takes. Which floors a damper may take
    is the model's and is checked on resume (:func:`verify_checkpoint` evaluates the stored floors)."""
    fl = np.asarray(st.floors)
    if fl.ndim != 1 or not np.all(fl >= 1) or (r.floors is not None and r.floors.size and np.any(r.floors < 1)):
        raise _Damaged(f"{where}: floors {list(st.floors)} are not 1-based floor numbers")
    if r.floors is not None and r.floors.shape[1:] != fl.shape:
        raise _Damaged(f"{where}: kept floors of {r.floors.shape[1:]} dampers, the state has {fl.size}")
    m = [int(x) for x in st.moves]
    if len(m) != 4 or min(m) < 0 or m[1] > m[0] or m[3] > m[2] or m[0] + m[2] > st.iteration or \
            m[1] + m[3] != st.n_accepted:
        raise _Damaged(f"{where}: move counts {m} do not fit {st.iteration} iterations and {st.n_accepted} "
                       f"acceptances")
    try:
        np.random.PCG64().state = st.rng_state
    except Exception as e:  # noqa: BLE001 - any refusal of the state is damage
        raise _Damaged(f"{where}: the random generator's state is not a PCG64 state ({type(e).__name__})") from None


def verify_checkpoint(ck: Checkpoint, loglike: Callable, prior, *, n_draws: int = 8) -> None:
    """Recompute, at each chain's stored θ, the log-likelihood and log-prior the checkpoint stores (and the
    log-prior of every kept draw, the log-likelihood of ``n_draws`` of them); refuse a mismatch.

    :func:`read_checkpoint` has checked every field against the others; this checks them against the model:
    a hand-edited θ outside the prior's support, a stored log-likelihood that is not the model's (a chain that
    would never move), draws that are not the model's.

    A placement run's ``loglike`` is ``loglike(theta, floors)``
    (:meth:`~tmd_bayes.inference.placement.PlacementLikelihood.evaluate`): each θ is evaluated on its stored
    floors.

    Raises
    ------
    UsageError
        ``RUN.nc: damaged checkpoint (chain 0: the stored log-likelihood 1000 is not the model's -12.3 at the
        stored θ)``.
    """
    from tmd_bayes.inference.likelihood import STATUS_NAMES, STATUS_OK

    def close(a, b):
        return abs(a - b) <= 1e-9 * max(1.0, abs(a), abs(b))

    def fail(msg):
        raise UsageError(f"{ck.path}: damaged checkpoint ({msg})")

    if getattr(prior, "ndim", ck.settings.ndim) != ck.settings.ndim:
        fail(f"{ck.settings.ndim} parameters, the model's prior has {prior.ndim}")
    for k, r in enumerate(ck.partials):
        if r is None:
            continue
        st, where = r.state, f"chain {k}"
        th = np.asarray(st.theta, dtype=float)
        lp = float(prior.logpdf(th))
        if not lp > -math.inf:
            fail(f"{where}: the stored θ {th.tolist()} is outside the prior's support")
        if not close(lp, st.log_prior):
            fail(f"{where}: the stored log-prior {st.log_prior!r} is not the model's {lp!r} at the stored θ")
        ll, status = loglike(th) if st.floors is None else loglike(th, list(st.floors))
        if status != STATUS_OK or not math.isfinite(float(ll)):
            fail(f"{where}: the stored θ {th.tolist()} has no likelihood ({STATUS_NAMES.get(int(status), status)})")
        if not close(float(ll), st.log_likelihood):
            fail(f"{where}: the stored log-likelihood {st.log_likelihood!r} is not the model's {float(ll)!r} at the "
                 f"stored θ")
        if r.n_kept:
            lps = np.array([prior.logpdf(x) for x in r.draws]) if r.n_kept <= 4096 else \
                np.asarray(prior.logpdf_batch(r.draws), dtype=float)
            bad = np.flatnonzero(~(np.abs(lps - r.log_prior) <= 1e-9 * np.maximum(1.0, np.abs(lps))))
            if bad.size:
                j = int(bad[0])
                fail(f"{where}: kept draw {j} has log-prior {float(r.log_prior[j])!r}, the model's is {float(lps[j])!r}")
            for j in np.unique(np.linspace(0, r.n_kept - 1, min(n_draws, r.n_kept)).astype(int)):
                x = np.asarray(r.draws[j], dtype=float)
                ll_j, st_j = loglike(x) if r.floors is None else loglike(x, [int(f) for f in r.floors[j]])
                if st_j != STATUS_OK or not close(float(ll_j), float(r.log_likelihood[j])):
                    fail(f"{where}: kept draw {j} has log-likelihood {float(r.log_likelihood[j])!r}, the model's is "
                         f"{float(ll_j)!r}")


def holds_checkpoint(path: str | Path) -> bool:
    """True when ``path`` is a run file of an unfinished run (has a ``checkpoint`` group); False for
    anything else (missing, not netCDF, a finished run)."""
    path = Path(path)
    if not path.is_file():
        return False
    try:
        with open(path, "rb") as fh:
            if not fh.read(8).startswith(b"\x89HDF"):
                return False
        import h5netcdf

        with h5netcdf.File(str(path), "r") as f:
            return CHECKPOINT_GROUP in f.groups
    except Exception:  # noqa: BLE001 - unreadable means "not a checkpoint" here
        return False


# --------------------------------------------------------------------------- signals


def _mp_context():
    import multiprocessing as mp

    return mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()


class StopOnSignal:
    """Context manager: SIGINT/SIGTERM set :attr:`event` (a multiprocessing Event) instead of killing.

    ``signum`` is the first signal received (None if none). A second signal raises
    ``KeyboardInterrupt``. Outside the main thread it only provides the event.
    """

    SIGNALS = STOP_SIGNALS  # SIGINT, SIGTERM and SIGHUP (a closed terminal checkpoints like Ctrl-C)

    def __init__(self):
        self.event = _mp_context().Event()
        self.signum: int | None = None
        self._old: dict = {}

    #: s after the first signal during which further signals are absorbed (the checkpoint is being written)
    GRACE = 3.0

    def _handler(self, signum, frame):
        if self.signum is not None:
            if time.monotonic() - self._first < self.GRACE:
                return  # the run is already stopping and writing its checkpoint (well under a second)
            raise KeyboardInterrupt
        self.signum = signum
        self._first = time.monotonic()
        self.event.set()

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for s in self.SIGNALS:
                self._old[s] = signal.signal(s, self._handler)
        return self

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old.clear()
        return False

    @property
    def stopped(self) -> bool:
        return self.event.is_set()


# --------------------------------------------------------------------------- rounds


class _Worker:
    """Runs one round of one chain; holds what is the same for every round (set once per process)."""

    def __init__(self, loglike, prior, initial, settings, event, show_progress, runner=None):
        self.loglike, self.prior, self.initial, self.settings = loglike, prior, initial, settings
        self.event, self.show = event, show_progress
        self.runner = run_chain if runner is None else runner  # run_chain, or a PlacementRunner

    def __call__(self, job):
        k, start, ss, stop_after, seconds = job
        event = self.event  # None on a remote worker (a Dask task): there only the deadline ends a round
        if start is None and event is not None and event.is_set():
            return None  # stopped before this chain began: it stays "not started"
        deadline = time.monotonic() + seconds if seconds and seconds > 0 else math.inf

        def stop():
            return (event is not None and event.is_set()) or time.monotonic() >= deadline

        from tmd_bayes.progress import make_bar

        bar = make_bar(self.show, self.settings.iterations, f"chain {k}", position=k, leave=False,
                       initial=0 if start is None else start.state.iteration)
        try:
            if start is None:
                meta = {"chain": k, "seed_entropy": str(ss.entropy), "spawn_key": list(ss.spawn_key)}
                return self.runner(self.loglike, self.prior, chain_initial(self.initial, k), self.settings,
                                   np.random.Generator(np.random.PCG64(ss)), progress=bar.update if bar else None,
                                   stop=stop, stop_after=stop_after, meta=meta)
            return self.runner(self.loglike, self.prior, None, self.settings, None, start=start,
                               progress=bar.update if bar else None, stop=stop, stop_after=stop_after)
        finally:
            if bar is not None:
                bar.close()


_PROCESS_WORKER: _Worker | None = None  # set only inside pool worker processes, by _init_worker


def _init_worker(worker: _Worker, parent_pid: int | None = None):
    global _PROCESS_WORKER
    from tmd_bayes.procs import die_with_parent, single_threaded_linalg

    die_with_parent(parent_pid)  # a killed parent (kill -9 included) takes its workers with it
    single_threaded_linalg()
    _PROCESS_WORKER = worker
    ev = worker.event

    def _handler(signum, frame):
        ev.set()

    for s in StopOnSignal.SIGNALS:
        signal.signal(s, _handler)


def _pool_round(job):
    return _PROCESS_WORKER(job)


def _next_stop(partial: ChainResult | None, every: int) -> int | None:
    if every <= 0:
        return None
    i = 0 if partial is None else partial.state.iteration
    return (i // every + 1) * every


def run_chains_resumable(loglike: Callable, prior, initial, settings: MHSettings, seed: int, chains: int, *,
                         start: Sequence[ChainResult | None] | None = None, processes: int | None = None,
                         checkpoint: Callable[[list], None] | None = None, checkpoint_every: int = 0,
                         checkpoint_seconds: float = 0.0, stop_event=None,
                         progress: bool = False, mapper: Callable | None = None,
                         runner: Callable | None = None) -> tuple[list, bool]:
    """Run (or continue) ``chains`` MH chains in rounds, checkpointing between rounds.

    Parameters
    ----------
    loglike, prior, initial, settings
        As for :func:`tmd_bayes.inference.mh.run_chain`.
    seed : int
        Chain k uses ``SeedSequence(seed).spawn(chains)[k]`` (as :func:`tmd_bayes.inference.mh.run_chains`).
    start : list of ChainResult or None, optional
        Partial chains to continue (from :func:`read_checkpoint`).
    processes : int, optional
        Worker processes (default min(chains, CPUs)); results do not depend on it.
    checkpoint : callable(list of ChainResult or None)
        Called after every round that leaves work to do, and once more when stopped.
    checkpoint_every : int
        A round ends at the next multiple of this many iterations (0: no iteration limit).
    checkpoint_seconds : float
        A round ends after this many seconds (0: no time limit).
    stop_event : multiprocessing Event, optional
        Set (e.g. by :class:`StopOnSignal`) to stop every chain at its next poll.
    progress : bool
        tqdm bars on stderr when it is a terminal, else a progress line with an ETA every few seconds.
    mapper : callable(fn, jobs, stop_event) -> list, optional
        Runs the round's jobs elsewhere, e.g. as Dask tasks (:func:`tmd_bayes.workflows.cluster.dask_mapper`):
        ``fn`` is a picklable callable of one job returning the chain's partial result; the mapper returns one
        result per job, None for a job it did not finish (stopped). ``processes`` is then ignored.
    runner : callable, optional
        One chain's round, with the signature of :func:`tmd_bayes.inference.mh.run_chain` (the default); the
        placement sampler's :class:`tmd_bayes.inference.placement.PlacementRunner`.

    Returns
    -------
    (list of ChainResult or None, finished : bool)
        ``finished`` is False when stopped by the event (then ``checkpoint`` has been called).
    """
    import os

    seeds = chain_seeds(seed, chains)
    partials = list(start) if start is not None else [None] * chains
    if len(partials) != chains:
        raise ValueError(f"{len(partials)} partial chains for {chains} chains")
    event = stop_event if stop_event is not None else _mp_context().Event()
    from tmd_bayes.progress import progress_mode

    # a tqdm bar on a terminal; elsewhere (a log file, a pipe) a progress line with an ETA every few seconds
    worker = _Worker(loglike, prior, initial, settings, event, progress_mode(progress), runner)
    if processes is None:
        processes = min(chains, os.cpu_count() or 1)
    n_proc = max(1, min(int(processes), chains))

    def todo():
        return [k for k in range(chains) if partials[k] is None or not partials[k].finished]

    def rounds(mapper):
        while todo() and not event.is_set():
            ks = todo()
            jobs = [(k, partials[k], seeds[k], _next_stop(partials[k], checkpoint_every), checkpoint_seconds)
                    for k in ks]
            for k, r in zip(ks, mapper(jobs)):
                if r is not None:
                    partials[k] = r
            if todo() and checkpoint is not None:
                checkpoint(list(partials))

    if mapper is not None:
        remote = _Worker(loglike, prior, initial, settings, None, False, runner)
        rounds(lambda jobs: mapper(remote, jobs, event))
    elif n_proc <= 1:
        rounds(lambda jobs: [worker(j) for j in jobs])
    else:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=n_proc, mp_context=_mp_context(), initializer=_init_worker,
                                 initargs=(worker, os.getpid())) as ex:
            rounds(lambda jobs: list(ex.map(_pool_round, jobs)))
    finished = not todo()
    return partials, finished


# --------------------------------------------------------------------------- a whole run


@dataclass(frozen=True, eq=False)
class RunOutcome:
    """What :func:`sample_mh_resumable` did.

    ``idata`` is the finished run (None when interrupted); ``partials`` the chains as they are;
    ``signum`` the signal that stopped the run (None when finished); ``checkpoint_path`` the file
    written on interruption (None without ``out``).
    """

    idata: object
    partials: list
    finished: bool
    signum: int | None
    checkpoint_path: Path | None

    @property
    def iterations_done(self) -> list[int]:
        return [0 if r is None else r.state.iteration for r in self.partials]


def sample_mh_resumable(model, likelihood, prior, settings: MHSettings, *, seed: int, chains: int, initial,
                        out: str | Path | None = None, start: Checkpoint | None = None, processes=None,
                        progress=False, checkpoint_every: int = 0,
                        checkpoint_seconds: float = DEFAULT_CHECKPOINT_SECONDS, init: str = "paper",
                        mapper=None, names: Sequence[str] | None = None, floor_names: Sequence[str] = (),
                        runner: Callable | None = None, extra_attrs: Callable | None = None,
                        posterior_extra: Callable | None = None, finish: Callable | None = None) -> RunOutcome:
    """Run MH like :func:`tmd_bayes.inference.mh.sample_mh`, checkpointing to ``out`` and stopping cleanly on a signal.

    The finished InferenceData is the one :func:`~tmd_bayes.inference.mh.sample_mh` gives for the same inputs (plus
    attrs ``complete = 1`` and ``resumed``); it is returned, not written (the caller saves it).
    With ``out`` None nothing is written and an interrupted run is lost. ``initial`` is one start for every
    chain or one per chain (:func:`~tmd_bayes.inference.mh.initial_points`); ``init`` names how it was chosen
    (stored in attrs).

    Several dampers (:mod:`tmd_bayes.inference.multi_run`) use the same rounds and the same file with: ``names``
    (the parameter names, stored in the checkpoint), ``floor_names`` and ``runner`` (a placement run: its chains'
    floors, :class:`~tmd_bayes.inference.placement.PlacementRunner`), ``extra_attrs(parts) -> dict`` (more run
    attributes), ``posterior_extra`` (as :func:`write_checkpoint`'s) and ``finish(parts, attrs) -> InferenceData``
    (the finished run's layout; default :func:`~tmd_bayes.inference.runfile.to_inference_data`).
    """
    from datetime import datetime, timezone

    from tmd_bayes._version import __version__
    from tmd_bayes.inference.runfile import to_inference_data

    model_abs = str(Path(model.path).resolve())
    if start is not None:
        verify_checkpoint(start, likelihood.evaluate, prior)
    resumed = int(start.attrs.get("resumed", 0)) + 1 if start is not None else 0
    created = (start.attrs.get("created") if start is not None else None) or \
        datetime.now(timezone.utc).isoformat(timespec="seconds")

    def attrs_of(parts):
        started = [r for r in parts if r is not None]
        a = run_attrs(model, likelihood, prior, settings, seed, chains, initial, started, init=init)
        a["created"] = created
        a["tmd_bayes_version"] = __version__
        a["resumed"] = resumed
        if extra_attrs is not None:
            a.update(extra_attrs(started))
        return a

    def save_checkpoint(parts):
        if out is not None:
            write_checkpoint(out, parts, attrs_of(parts), settings=settings, seed=seed, initial=initial,
                             model_path_abs=model_abs, names=names, floor_names=floor_names,
                             posterior_extra=posterior_extra)

    with StopOnSignal() as stopper:
        parts, finished = run_chains_resumable(
            likelihood.evaluate, prior, initial, settings, seed, chains,
            start=start.partials if start is not None else None, processes=processes,
            checkpoint=save_checkpoint if out is not None else None, checkpoint_every=checkpoint_every,
            checkpoint_seconds=checkpoint_seconds, stop_event=stopper.event, progress=progress, mapper=mapper,
            runner=runner)
    if not finished:
        return RunOutcome(None, parts, False, stopper.signum or signal.SIGINT, Path(out) if out else None)
    a = attrs_of(parts)
    a["complete"] = 1
    return RunOutcome(to_inference_data(parts, a) if finish is None else finish(parts, a), parts, True, None, None)
