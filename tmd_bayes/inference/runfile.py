"""Run files: ``arviz.InferenceData`` built from MH chains, saved as netCDF (h5netcdf), loaded back.

Layout (shared by every sampler and the report)
-----------------------------------------------
``posterior``     m_d (fraction of total building mass), k_d (MN/m), c_d (MN·s/m); dims (chain, draw);
                  each variable has attrs ``units``.
``sample_stats``  accepted (bool), lp_data (the log-likelihood of the whole record at the draw: one total
                  per draw), log_prior, lp = lp_data + log_prior, status (int8 likelihood status of the
                  proposal evaluated at that iteration).
no ``log_likelihood`` group for a single record: ArviZ reads that group (and, in older files, a
                  ``sample_stats.log_likelihood``) as *pointwise* values for ``az.loo`` / ``az.waic``, and
                  a per-draw total is one "observation" there, which gives a meaningless LOO with a bad
                  Pareto k and a warning. Pointwise values are kept only where each one means something
                  (one per record of a record suite). Files written before the rename (with
                  ``sample_stats.log_likelihood``) are read by :func:`load_run` with that variable renamed
                  to ``lp_data``.
attrs             model_toml, model_path, seed, sampler, tmd_bayes_version, record_name, record_sha256,
                  iterations, burn, thin, chains, n_unstable, n_nonfinite, n_out_of_support, created, and
                  sampler-specific settings. Written on both groups.

Attribute values are made netCDF-safe: booleans become 0/1, None becomes "", dicts become
JSON text, sequences become numeric arrays (or "; "-joined text for strings).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

import numpy as np

from tmd_bayes.errors import UsageError
from tmd_bayes.fileio import check_input_file, write_bytes_atomic
from tmd_bayes.procs import signals_deferred

__all__ = ["to_inference_data", "save_run", "load_run", "upgrade_layout", "clean_attrs", "run_attrs_of", "LP_DATA",
           "netcdf_bytes", "idata_groups", "MAX_SEED", "check_seed", "run_bytes"]

#: seeds must fit the run file's 64-bit integer attribute
MAX_SEED = 2 ** 63 - 1

STAT_NAMES = ("accepted", "lp_data", "log_prior", "lp", "status")
#: the per-draw log-likelihood total in sample_stats, and its name in files written before 0.1.1
LP_DATA, OLD_LP_DATA = "lp_data", "log_likelihood"


def check_seed(seed, option: str = "--seed") -> None:
    """Refuse a seed the run file cannot store (its attribute is a signed 64-bit integer)."""
    if seed is None:
        return
    if seed < 0:
        raise UsageError(f"{option} {seed}: must be >= 0")
    if seed > MAX_SEED:
        raise UsageError(f"{option} {seed}: must be in 0 .. 2^63-1 = {MAX_SEED} (the run file stores it as a "
                         f"64-bit integer)")


def _units():
    from tmd_bayes.inference.params import PARAM_UNITS

    return PARAM_UNITS


def clean_attrs(attrs: dict) -> dict:
    """Attributes netCDF can store (see the module docstring)."""
    out = {}
    for k, v in attrs.items():
        if v is None:
            v = ""
        elif isinstance(v, (bool, np.bool_)):
            v = int(v)
        elif isinstance(v, dict):
            v = json.dumps(v, default=str)
        elif isinstance(v, (list, tuple, np.ndarray)):
            arr = np.asarray(v)
            if arr.dtype.kind in "biuf":
                v = arr.astype(float if arr.dtype.kind == "f" else np.int64).ravel()
            else:
                v = "; ".join(str(x) for x in np.ravel(arr))
        elif isinstance(v, (np.integer,)):
            v = int(v)
        elif isinstance(v, (np.floating,)):
            v = float(v)
        elif not isinstance(v, (str, int, float)):
            v = str(v)
        out[str(k)] = v
    return out


def to_inference_data(chains: Sequence, attrs: dict, names: Sequence[str] | None = None):
    """Build the run's InferenceData from a list of :class:`~tmd_bayes.inference.mh.ChainResult`.

    Chains of different lengths (only with ``keep_accepted_only``) are truncated to the shortest;
    attrs ``draws_per_chain`` (the original lengths) and ``draws_common`` record it.

    Parameters
    ----------
    chains : list of ChainResult
        Each with ``draws`` (n, d), ``accepted``, ``log_likelihood``, ``log_prior``, ``status`` (n,).
    attrs : dict
        Run attributes (cleaned with :func:`clean_attrs`).
    names : sequence of str, optional
        Parameter names (default m_d, k_d, c_d).

    Raises
    ------
    ValueError
        No chains, or a chain with no kept draws.
    """
    import arviz as az

    from tmd_bayes.inference.params import PARAM_NAMES

    if not chains:
        raise ValueError("no chains")
    names = tuple(names or PARAM_NAMES)
    lengths = [int(c.draws.shape[0]) for c in chains]
    n = min(lengths)
    if n == 0:
        raise ValueError(f"a chain kept no draws (kept per chain: {lengths})")
    d = chains[0].draws.shape[1]
    if d != len(names):
        raise ValueError(f"chains have {d} parameters, names {names}")
    draws = np.stack([c.draws[:n] for c in chains])  # (chain, draw, d)
    post = {nm: draws[:, :, k] for k, nm in enumerate(names)}
    ll = np.stack([c.log_likelihood[:n] for c in chains])
    lp = np.stack([c.log_prior[:n] for c in chains])
    stats = {"accepted": np.stack([c.accepted[:n] for c in chains]).astype(bool), LP_DATA: ll,
             "log_prior": lp, "lp": ll + lp, "status": np.stack([c.status[:n] for c in chains]).astype(np.int8)}
    a = dict(attrs)
    a.setdefault("chains", len(chains))
    a["draws_per_chain"] = lengths
    a["draws_common"] = n
    a = clean_attrs(a)
    idata = az.from_dict(posterior=post, sample_stats=stats, attrs=a)
    units = _units()
    for nm in names:
        idata.posterior[nm].attrs["units"] = units.get(nm, "")
    for g in ("posterior", "sample_stats"):
        idata[g].attrs.update(a)
    return idata


def idata_groups(idata) -> list:
    """``(group, Dataset)`` pairs of an InferenceData, root attributes first (as ArviZ writes them)."""
    import xarray as xr

    out = []
    if getattr(idata, "_attrs", None):
        out.append(("/", xr.Dataset(attrs=dict(idata._attrs))))
    out += [(g, idata[g]) for g in idata.groups()]
    return out


def netcdf_bytes(groups) -> bytes:
    """A netCDF-4 (HDF5) file built in memory from ``(group, Dataset)`` pairs; numeric variables zlib-compressed.

    HDF5 never touches the disk here: a failed write on a full disk cannot leave the library in a state
    that crashes the process later (see :mod:`tmd_bayes.fileio`); the caller writes the bytes with
    :func:`tmd_bayes.fileio.write_bytes_atomic`.
    """
    with _local_scheduler():  # with a Dask client as the default scheduler xarray would take a distributed lock
        return _netcdf_bytes(groups)  # named after the file object, which an in-memory buffer cannot have


def _local_scheduler():
    import contextlib

    try:
        import dask
    except ImportError:  # pragma: no cover - dask comes with arviz/xarray here
        return contextlib.nullcontext()
    return dask.config.set(scheduler="synchronous")


def _netcdf_bytes(groups) -> bytes:
    import io

    buf = io.BytesIO()
    mode = "w"
    for group, ds in groups:
        enc = {name: {"zlib": True} for name, v in ds.variables.items() if v.dtype.kind in "biufc"}
        ds.to_netcdf(buf, mode=mode, group=None if group == "/" else group, engine="h5netcdf", encoding=enc)
        mode = "a"
    if mode == "w":  # nothing to write: an empty file
        import xarray as xr

        xr.Dataset().to_netcdf(buf, engine="h5netcdf")
    return buf.getvalue()


def run_bytes(idata) -> bytes:
    """The bytes of the run file :func:`save_run` writes (netCDF built in memory), for callers that store them
    elsewhere (a study's case file); no output rule applies, nothing is written."""
    _need_idata(idata)
    return netcdf_bytes(idata_groups(idata))


def _need_idata(idata) -> None:
    if not (hasattr(idata, "groups") and callable(idata.groups) and "posterior" in idata.groups()):
        from tmd_bayes.argcheck import describe

        raise TypeError(f"idata must be an arviz.InferenceData with a posterior group (what tb.sample_mh returns), "
                        f"got {describe(idata)}")


def save_run(idata, path: str | Path, *, resumes: str | Path | None = None) -> Path:
    """Write ``idata`` to ``path`` (netCDF via h5netcdf): built in memory, then written atomically
    (temporary file, fsync, rename) with Ctrl-C/SIGTERM/SIGHUP held back until the file is in place.

    The output rules of the commands hold here (:func:`tmd_bayes.fileio.check_output_path` with the run-file
    kind): an existing ``path`` is replaced only when it is a finished tmd-bayes run file, never a model file, a
    record, an interrupted run or anything else; the run's own model file is never the output.

    Parameters
    ----------
    idata : arviz.InferenceData
        A run (:func:`tmd_bayes.sample_mh`, :func:`tmd_bayes.sample_pymc`).
    path : str or Path
    resumes : str or Path, optional
        The interrupted run file this finished run continues (``sample --resume``): the one non-finished run
        file ``path`` may replace.

    Raises
    ------
    TypeError
        ``idata`` is not an InferenceData with a posterior, or ``path`` is not a path.
    UsageError
        ``path`` may not be replaced (one line naming it and why).
    OutputError
        ``no space left writing RUN.nc`` (or another write failure); ``path`` is then left as it was.
    """
    from tmd_bayes.argcheck import need_path
    from tmd_bayes.fileio import RUN, check_output_path

    _need_idata(idata)
    path = Path(need_path("path", path))
    model_path = idata.posterior.attrs.get("model_path")
    check_output_path(path, "path", kind=RUN, inputs=[model_path] if model_path else [], continues=resumes)
    with signals_deferred():
        write_bytes_atomic(path, netcdf_bytes(idata_groups(idata)))
    return path


def load_run(path: str | Path):
    """Open a run file.

    Raises
    ------
    UsageError
        ``RUN.nc: not a netCDF run file (...)`` when it is missing, not netCDF, or has no posterior.
    """
    from tmd_bayes.argcheck import need_path

    p = Path(need_path("path", path))  # before arviz is imported: a wrong type costs nothing
    import arviz as az

    if not p.exists():
        raise UsageError(f"{p}: not a netCDF run file (no such file)")
    check_input_file(p, "netCDF run file", error=UsageError)
    with open(p, "rb") as fh:
        head = fh.read(8)
    if not (head.startswith(b"\x89HDF") or head.startswith(b"CDF")):
        raise UsageError(f"{p}: not a netCDF run file")
    try:
        idata = az.from_netcdf(str(p), engine="h5netcdf")
    except Exception as e:  # noqa: BLE001 - any reader failure is the file's fault here
        raise UsageError(f"{p}: not a netCDF run file ({type(e).__name__})") from None
    if "posterior" not in idata.groups():
        raise UsageError(f"{p}: not a netCDF run file (no posterior group)")
    return upgrade_layout(idata)


def upgrade_layout(idata):
    """A run in an older layout, in today's: ``sample_stats.log_likelihood`` (the per-draw total, before it
    was renamed so that ArviZ does not read it as pointwise values) becomes ``lp_data``. In place; returned."""
    if "sample_stats" in idata.groups():
        ss = idata.sample_stats
        if OLD_LP_DATA in ss and LP_DATA not in ss:
            idata.sample_stats = ss.rename_vars({OLD_LP_DATA: LP_DATA})
    return idata


def run_attrs_of(idata) -> dict:
    """The run attributes (from the posterior group)."""
    return dict(idata.posterior.attrs)
