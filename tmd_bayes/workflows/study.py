"""Studies: many cases of one model, each a sampling run, on Dask distributed.

A study file (TOML, see ``models/study_heights.toml``)::

    [study]
    model = "paper_10story.toml"      # relative to the study file
    sampler = "mh"                     # any sampler `tmd-bayes sample` accepts
    seed = 2024                        # optional (default: the model's [sampler] seed)
    zip = false                        # true: pair the axes' values instead of their product
    [study.set]                        # dotted keys of the model file, set for every case
    "sampler.iterations" = 20000
    [study.axes]                       # dotted key -> list of values
    "building.floors" = [10, 20, 50, 100]
    [study.labels]                     # optional: readable labels for an axis' values
    "priors" = ["Gaussian", "uniform"]

The cases are the product of the axes in file order (the last axis varies fastest), or with
``zip = true`` the i-th values of every axis together. Each case is the model file with the ``set``
keys and its axis values applied (:func:`tmd_bayes.config.apply_overrides`) and ``sampler.seed``
set to the case's seed, which comes from the study seed and the case id only
(:func:`case_seed`), so a result does not depend on the number of workers or the order in
which cases finish. Every case is validated before anything runs.

Running (:func:`run_study`): one Dask task per unfinished case, :func:`run_case`, a pure function
of the case's inputs (model text, overrides, sampler, seed) that returns the run file's bytes and
a summary; the client writes ``DIR/cases/<case-id>.nc`` atomically as each case arrives. A case
whose file is there (and was made from the same inputs, attr ``study_case_key``) is not run
again. A worker that dies mid-case is replaced (a nanny restarts it) and the scheduler runs its
case again elsewhere. When every case is done, ``DIR/study.nc`` (:func:`study_dataset`) and
``DIR/index.html`` are written from the case files.

What can go wrong is refused before anything runs, in this process: every file name made from user text is
slugged (axis names and labels become case ids, at most :data:`MAX_ID_CHARS` characters, always inside
``DIR/cases``); a study of more than :data:`MAX_CASES` cases is refused with its size; every case to run passes
``tmd-bayes sample``'s own checks (:func:`check_cases`: the record readable, sizes that fit in memory, a starting
point inside the prior, stable and within the stroke limit, NUTS with RK4 only, SMC with two chains or more). A
case's key (:func:`case_key`) hashes everything it reads: the model text, its overrides, the sampler and seed, the
sha256 of its record or suite files and the package's version; a case file also stores a digest of its summary and
its draws (``study_case_digest``), so an edited file is refused, never trusted. On a cluster every wait is bounded
(:class:`tmd_bayes.workflows.cluster.ClusterWatch`): no workers, workers lost or restarting in a loop, a lost
scheduler are one line and exit status 2, the finished cases kept for ``--resume``. SIGTERM and SIGHUP stop a study
as Ctrl-C does.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import re
import signal
import sys
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tmd_bayes.config import MAX_MODEL_BYTES, ConfigError, load_model_text, parse_model_text
from tmd_bayes.errors import UsageError, UserError
from tmd_bayes.fileio import read_input_text
from tmd_bayes.procs import single_threaded_linalg

__all__ = ["Axis", "Case", "Study", "CaseResult", "load_study", "case_seed", "run_case", "study_dataset",
           "run_study", "StudyOutcome", "SAMPLERS", "STUDY_VERSION", "check_cases", "case_key", "inputs_sha256",
           "MAX_CASES", "MAX_LABEL_CHARS", "MAX_ID_CHARS", "STUDY_MARKER", "StopSignal", "stop_on_signals",
           "local_workers"]

#: the samplers a case can use (as ``tmd-bayes sample --sampler``)
SAMPLERS = ("mh", "nuts", "demetropolisz", "metropolis", "smc", "nutpie")
#: bumped when what a case computes changes (part of every case key)
STUDY_VERSION = 2
#: the most cases a study may have (each is checked in this process before anything runs, then one Dask task)
MAX_CASES = 10_000
#: the longest label a value may have ([study.labels] or the value written out)
MAX_LABEL_CHARS = 100
#: the longest case id (its file name, ``<id>.nc``, and that file's temporaries must fit a file system's 255 bytes)
MAX_ID_CHARS = 200
#: the file that marks a folder as a study folder (a non-empty folder without it, or a study.nc of ours, is refused)
STUDY_MARKER = ".tmd-bayes-study"
_STUDY_KEYS = ("model", "sampler", "seed", "zip", "set", "axes", "labels", "title", "description")
PARAMS = ("m_d", "k_d", "c_d")
DESIGNS = ("mean", "mode_bin")


class StudyError(ConfigError):
    """The study file is invalid; the message names the file, the axis or key, and the case."""


# --------------------------------------------------------------------------- labels and ids


def _num_label(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    s = f"{v:g}"
    return s if float(s) == v else repr(v)


def value_label(v) -> str:
    """A short readable label of an axis value: numbers as written, a prior table as
    ``family(p=..)``, a table of priors that share one family as that family's name."""
    if isinstance(v, dict):
        if "family" in v and isinstance(v["family"], str):
            rest = ", ".join(f"{k}={value_label(x)}" for k, x in v.items() if k != "family")
            return f"{v['family']}({rest})" if rest else v["family"]
        subs = list(v.values())
        if subs and all(isinstance(x, dict) and isinstance(x.get("family"), str) for x in subs):
            fams = {x["family"] for x in subs}
            if len(fams) == 1:
                return fams.pop()
        return ", ".join(f"{k}={value_label(x)}" for k, x in v.items())
    if isinstance(v, list):
        return "[" + ", ".join(value_label(x) for x in v) + "]"
    if isinstance(v, (int, float)):
        return _num_label(v)
    return str(v)


def _full_label(v) -> str:
    return json.dumps(v, sort_keys=False, separators=(",", "="), default=str).replace('"', "")


def _slug(s: str) -> str:
    """A file-name-safe form of user text: letters, digits and ``.+_-`` only, no leading dot (never a path)."""
    s = re.sub(r"[^A-Za-z0-9.+_-]+", "-", str(s)).strip("-.")
    return s or "x"


def case_seed(study_seed: int, case_id: str) -> int:
    """The seed of a case: from the study seed and the case id only (63 bits, so it fits an int64).

    ``SeedSequence(study_seed, spawn_key=<the case id's sha256 as 32-bit words>)``, first 64-bit word,
    shifted right by one.
    """
    words = np.frombuffer(hashlib.sha256(case_id.encode()).digest(), dtype="<u4")
    ss = np.random.SeedSequence(int(study_seed), spawn_key=tuple(int(w) for w in words))
    return int(ss.generate_state(1, np.uint64)[0] >> np.uint64(1))


# --------------------------------------------------------------------------- the study file


@dataclass(frozen=True, eq=False)
class Axis:
    """One axis: a dotted key of the model file and its values.

    ``name`` is the axis' short name (the last part of the key, or more of it when needed to be
    unique): the dimension of ``study.nc`` and the prefix in case ids. ``labels`` are readable
    labels of the values (unique within the axis).
    """

    key: str
    values: tuple
    name: str
    labels: tuple

    @property
    def numeric(self) -> bool:
        return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in self.values)


@dataclass(frozen=True, eq=False)
class Case:
    """One case: its id, its position on the study grid, the overrides that make it, its seed."""

    id: str
    index: tuple
    values: dict
    overrides: dict
    seed: int
    key: str


@dataclass(frozen=True, eq=False)
class Study:
    """A validated study file."""

    path: str
    text: str
    model_path: str
    model_text: str
    sampler: str
    seed: int
    zip: bool
    set: dict
    axes: tuple
    cases: tuple
    title: str = ""
    description: str = ""
    params: tuple = ("m_d", "k_d", "c_d")   # the cases' parameters (several dampers: study_params)
    damper_names: tuple = ()                 # several dampers: their names (the "damper" dimension of study.nc)

    @property
    def dims(self) -> tuple:
        """Dimensions of ``study.nc``: one per axis, or with ``zip`` one shared by all axes (the first's name)."""
        if not self.axes:
            return ("case",)
        return (self.axes[0].name,) if self.zip else tuple(a.name for a in self.axes)

    @property
    def shape(self) -> tuple:
        if not self.axes:
            return (1,)
        return (len(self.axes[0].values),) if self.zip else tuple(len(a.values) for a in self.axes)


#: names of study.nc's variables and other dimensions, which an axis may not take
_RESERVED = {"param", "design", "units_param", "mean", "sd", "hdi_low", "hdi_high", "mode_bin", "r_hat",
             "ess_bulk", "tuning_ratio", "damping_ratio", "peak_reduction_pct", "rms_reduction_pct", "peak_m",
             "rms_m", "run_time_s", "omega1_rad_s", "total_mass_t", "no_tmd_peak_m", "no_tmd_rms_m", "n_floors",
             "status", "error", "case_id", "case", "damper", "damper_floor", "damper_m_d", "damper_k_d",
             "damper_c_d", "damper_tuning_ratio", "damper_damping_ratio"}


def _short_names(keys: list[str]) -> list[str]:
    parts = [[_slug(x) for x in k.split(".")] for k in keys]  # names become case ids and file names
    depth = [1] * len(keys)
    while True:
        names = ["-".join(p[-d:]) for p, d in zip(parts, depth)]
        names = [n if n not in _RESERVED else "-".join(p) + ("" if "-".join(p) not in _RESERVED else "-axis")
                 for n, p in zip(names, parts)]
        dup = {n for n in names if names.count(n) > 1}
        if not dup:
            return names
        grew = False
        for i, n in enumerate(names):
            if n in dup and depth[i] < len(parts[i]):
                depth[i] += 1
                grew = True
        if not grew:
            return ["-".join(p) + (f"-{i}" if names.count(names[i]) > 1 else "") for i, p in enumerate(parts)]


def _axis_labels(path, key, values, given, unique=True) -> tuple:
    if given is not None:
        if not isinstance(given, list) or not all(isinstance(x, str) for x in given):
            raise StudyError(f'{path}: [study.labels] "{key}": expected a list of strings')
        if len(given) != len(values):
            raise StudyError(f'{path}: [study.labels] "{key}": {len(given)} labels for {len(values)} values')
        labels = list(given)
    else:
        labels = [value_label(v) for v in values]
        if len(set(labels)) < len(labels) and len(set(map(_full_label, values))) > len(set(labels)):
            labels = [_full_label(v) for v in values]
    for lab in labels:
        if len(lab) > MAX_LABEL_CHARS:
            where = "[study.labels]" if given is not None else "[study.axes]"
            raise StudyError(f'{path}: {where} "{key}": the label {lab[:24]!r}... is {len(lab)} characters (at most '
                             f'{MAX_LABEL_CHARS}){"" if given is not None else "; give shorter [study.labels]"}')
    if unique and len(set(labels)) < len(labels):
        dup = next(x for x in labels if labels.count(x) > 1)
        raise StudyError(f'{path}: [study.axes] "{key}": the value {dup!r} appears twice')
    return tuple(labels)


def _table(path, doc, name) -> dict:
    t = doc.get(name, {})
    if not isinstance(t, dict):
        raise StudyError(f"{path}: [{name}] must be a table")
    return t


def case_key(model_text: str, overrides: dict, sampler: str, seed: int, data_sha256: str = "") -> str:
    """sha256 of everything a case's result depends on: the model text, its overrides, the sampler, the seed, the
    data it reads (``data_sha256``, :func:`inputs_sha256`), :data:`STUDY_VERSION` and the package's version."""
    from tmd_bayes._version import __version__

    blob = json.dumps({"model": model_text, "overrides": overrides, "sampler": sampler, "seed": int(seed),
                       "data": data_sha256, "version": STUDY_VERSION, "package": __version__},
                      sort_keys=True, default=repr)
    return hashlib.sha256(blob.encode()).hexdigest()


def _file_sha256(path: Path, cache: dict | None) -> str:
    from tmd_bayes.physics.records import MAX_RECORD_BYTES, RecordError
    from tmd_bayes.fileio import check_input_file

    p = check_input_file(path, "record file", max_bytes=MAX_RECORD_BYTES, error=RecordError)  # no FIFO, /dev/zero
    st = p.stat()
    k = (str(p.resolve()), st.st_mtime_ns, st.st_size)
    if cache is not None and k in cache:
        return cache[k]
    h = hashlib.sha256()
    with open(p, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    if cache is not None:
        cache[k] = h.hexdigest()
    return h.hexdigest()


def inputs_sha256(model, cache: dict | None = None) -> str:
    """sha256 over the contents of the files a model reads besides itself (its record, or its suite's records;
    a shipped suite is part of the package's version). ``cache`` keeps file hashes by (path, mtime, size)."""
    h = hashlib.sha256()
    for f in model.input_files()[1:]:
        h.update(_file_sha256(Path(f), cache).encode())
    return h.hexdigest()


def load_study(path: str | Path) -> Study:
    """Read a study file and validate every case (the model with the case's overrides).

    Raises
    ------
    StudyError, ConfigError
        One line naming the file, the axis or key, and the case.
    """
    path = Path(path)
    if not path.is_file():
        raise StudyError(f"{path}: no such file" if not path.exists() else f"{path}: is a folder, not a study file")
    text = read_input_text(path, "study file", max_bytes=MAX_MODEL_BYTES, error=StudyError)
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise StudyError(f"{path}: TOML syntax error: {e}") from None
    extra = sorted(set(doc) - {"study"})
    if extra:
        raise StudyError(f"{path}: [{extra[0]}]: unknown section (a study file has one table, [study])")
    if "study" not in doc:
        raise StudyError(f"{path}: missing section [study]")
    st = _table(path, doc, "study")
    for k in st:
        if k not in _STUDY_KEYS:
            raise StudyError(f"{path}: [study] {k}: unknown key (known: {', '.join(_STUDY_KEYS)})")
    model_rel = st.get("model")
    if not isinstance(model_rel, str) or not model_rel:
        raise StudyError(f"{path}: [study] model: missing (required: the model file, relative to the study file)")
    model_path = Path(model_rel) if Path(model_rel).is_absolute() else path.resolve().parent / model_rel
    if not model_path.is_file():
        raise StudyError(f"{path}: [study] model = {model_rel!r}: no such file ({model_path})")
    model_text = read_input_text(model_path, "model file", max_bytes=MAX_MODEL_BYTES, error=StudyError)
    sampler = st.get("sampler", "mh")
    if sampler not in SAMPLERS:
        raise StudyError(f"{path}: [study] sampler = {sampler!r}: unknown (known: {', '.join(SAMPLERS)})")
    zipped = st.get("zip", False)
    if not isinstance(zipped, bool):
        raise StudyError(f"{path}: [study] zip = {zipped!r}: expected true or false")
    for k in ("title", "description"):
        if not isinstance(st.get(k, ""), str):
            raise StudyError(f"{path}: [study] {k}: expected a string")
    base_doc = parse_model_text(model_text, model_path)
    seed = st.get("seed")
    if seed is None:
        seed = base_doc.get("sampler", {}).get("seed", 20230501) if isinstance(base_doc.get("sampler"), dict) \
            else 20230501
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise StudyError(f"{path}: [study] seed = {seed!r}: must be an integer >= 0")
    sets = _table(path, st, "set")
    axes_t = _table(path, st, "axes")
    labels_t = _table(path, st, "labels")
    for k in labels_t:
        if k not in axes_t:
            raise StudyError(f'{path}: [study.labels] "{k}": not an axis (axes: {", ".join(axes_t) or "none"})')
    for k in sets:
        if k in axes_t:
            raise StudyError(f'{path}: [study.set] "{k}": also an axis; give it in one place')
        if k == "sampler.seed":
            raise StudyError(f'{path}: [study.set] "sampler.seed": the case seeds come from [study] seed')
    keys = list(axes_t)
    names = _short_names(keys)
    axes = []
    for key, name in zip(keys, names):
        if key == "sampler.seed":
            raise StudyError(f'{path}: [study.axes] "sampler.seed": the case seeds come from [study] seed and '
                             f'the case id; vary [study] seed in separate studies')
        vals = _every_floor(path, key, axes_t, sets, base_doc)
        if not isinstance(vals, list) or not vals:
            raise StudyError(f'{path}: [study.axes] "{key}": expected a non-empty list of values')
        axes.append(Axis(key, tuple(vals), name, _axis_labels(path, key, vals, labels_t.get(key), not zipped)))
    if zipped and len({len(a.values) for a in axes}) > 1:
        sizes = ", ".join(f'"{a.key}" {len(a.values)}' for a in axes)
        raise StudyError(f"{path}: [study] zip = true needs axes of equal length ({sizes})")
    n_cases = (len(axes[0].values) if zipped else math.prod(len(a.values) for a in axes)) if axes else 1
    if n_cases > MAX_CASES:
        shape = " x ".join(str(len(a.values)) for a in axes) + (" zipped" if zipped else "")
        raise StudyError(f"{path}: {n_cases:,} cases ({shape}); a study holds at most {MAX_CASES:,}: split it into "
                         f"smaller studies")
    if zipped:
        grid = [tuple([i] * len(axes)) for i in range(len(axes[0].values))] if axes else [()]
        positions = [(i,) for i in range(len(grid))] if axes else [(0,)]
    else:
        grid = [tuple(ix) for ix in np.ndindex(*[len(a.values) for a in axes])] if axes else [()]
        positions = grid if axes else [(0,)]
    id_axes = len(axes)
    if zipped:  # the fewest leading axes whose values tell the cases apart (usually the first alone)
        id_axes = next((k for k in range(1, len(axes) + 1)
                        if len({tuple(a.labels[i] for a in axes[:k]) for i in range(len(grid))}) == len(grid)),
                       len(axes))
    cases = []
    seen = {}
    hashes = {}
    shape_of = None  # (params, damper names, case id) of the first case: every case must have the same
    for ix, pos in zip(grid, positions):
        cid = "__".join(f"{a.name}={_slug(a.labels[i])}" for a, i in zip(axes[:id_axes], ix)) or "base"
        if len(cid.encode()) > MAX_ID_CHARS:
            longest = max(zip(axes[:id_axes], ix), key=lambda t: len(t[0].labels[t[1]]))
            raise StudyError(f'{path}: case id {cid[:40]!r}... is {len(cid.encode())} characters (at most '
                             f'{MAX_ID_CHARS}: it names the case file); give shorter [study.labels] "{longest[0].key}"')
        if cid in seen:
            raise StudyError(f"{path}: cases {seen[cid]} and {pos} have the same id {cid!r}; give [study.labels]")
        seen[cid] = pos
        cseed = case_seed(seed, cid)
        overrides = dict(sets)
        values = {}
        for a, i in zip(axes, ix):
            overrides[a.key] = a.values[i]
            values[a.name] = a.labels[i]
        overrides["sampler.seed"] = cseed
        try:
            cmodel = load_model_text(model_text, model_path, overrides=overrides, dampers_ok=True)
            _check_multi_case(cmodel, sampler)
            data = inputs_sha256(cmodel, hashes)
        except UserError as e:
            culprit = _culprit(str(e), sets, axes, overrides)
            raise StudyError(f"{path}: {culprit} (case {cid}): {_strip_path(str(e), model_path)}") from None
        here = (study_params(cmodel), cmodel.dampers.names if cmodel.dampers is not None else ())
        if shape_of is None:
            shape_of = (*here, cid)
        elif here != shape_of[:2]:
            raise StudyError(f"{path}: case {cid} has the parameters ({', '.join(here[0])}), case {shape_of[2]} "
                             f"({', '.join(shape_of[0])}): the cases of a study share one set of parameters (an axis "
                             f"may not change the number of dampers or add or remove the mass budget)")
        cases.append(Case(cid, pos, values, overrides, cseed, case_key(model_text, overrides, sampler, cseed, data)))
    return Study(str(path), text, str(model_path), model_text, sampler, int(seed), zipped, dict(sets), tuple(axes),
                 tuple(cases), st.get("title", ""), st.get("description", ""), shape_of[0], shape_of[1])


def study_params(model) -> tuple:
    """The parameters a case of ``model`` reports: m_d, k_d, c_d for one damper; with several dampers the run's
    parameters (:func:`tmd_bayes.inference.multi.parameter_names`) and, with a mass budget, the derived masses
    ``m_d_<name>``."""
    ds = model.dampers
    if ds is None:
        return PARAMS
    from tmd_bayes.inference.multi import parameter_names

    return tuple(parameter_names(ds)) + (tuple(f"m_d_{d.name}" for d in ds.dampers)
                                         if ds.mass_budget is not None else ())


def _check_multi_case(model, sampler: str) -> None:
    """A case with several dampers: sampled by the hand-written MH on fixed floors (ConfigError otherwise)."""
    ds = model.dampers
    if ds is None:
        return
    placed = [d.name for d in ds.dampers if d.candidates is not None]
    if placed:
        raise ConfigError(f"{model.path}: [dampers.{placed[0]}] floors: a study compares fixed floors case by case; "
                          f"give the floor as an axis (\"dampers.{placed[0]}.floor\" = [...] or \"all\") instead")
    if sampler != "mh":
        raise ConfigError(f"{model.path}: [dampers]: a study of several dampers runs the hand-written MH "
                          f"(sampler = \"mh\") so far, not {sampler}")


def _every_floor(path, key: str, axes_t: dict, sets: dict, base_doc: dict):
    """An axis' values; a damper's floor axis (``"tmd.floor"`` or ``"dampers.NAME.floor"``) may be ``"all"``:
    every floor of the building, 1 .. ``building.floors`` (which must not itself be an axis)."""
    vals = axes_t[key]
    if vals != "all" or not (key == "tmd.floor" or re.fullmatch(r"dampers\.[^.]+\.floor", key)):
        return vals
    if "building.floors" in axes_t:
        raise StudyError(f'{path}: [study.axes] "{key}" = "all" and the axis "building.floors": give the floors as a '
                         f'list (every building of the axis has its own floors)')
    n = sets.get("building.floors", (base_doc.get("building") or {}).get("floors"))
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise StudyError(f'{path}: [study.axes] "{key}" = "all": the model has no [building] floors = N to count')
    return list(range(1, n + 1))


def _strip_path(msg: str, model_path) -> str:
    p = f"{model_path}: "
    return f"model {Path(model_path).name}: " + msg[len(p):] if msg.startswith(p) else msg


def _culprit(msg: str, sets: dict, axes, overrides: dict) -> str:
    """Which axis or [study.set] key a model error is about (the longest dotted key its message names)."""
    cands = [(a.key, f'[study.axes] "{a.key}" = {value_label(overrides[a.key])}') for a in axes]
    cands += [(k, f'[study.set] "{k}"') for k in sets]

    def mentioned(key):
        parts = key.split(".")
        sec, rest = ".".join(parts[:-1]), parts[-1]
        return (f'"{key}"' in msg or (sec and f"[{sec}] {rest}" in msg) or f"[{key}]" in msg
                or f"[{key}." in msg or (sec and f"[{sec}]" in msg and rest in msg))

    hits = [c for c in cands if mentioned(c[0])]
    if hits:
        return max(hits, key=lambda c: len(c[0]))[1]
    if len(cands) == 1:
        return cands[0][1]
    return "[study.axes]"


# --------------------------------------------------------------------------- one case (runs on a worker)


@dataclass(frozen=True, eq=False)
class CaseResult:
    """What :func:`run_case` returns: the run file's bytes and the case summary (plain floats)."""

    case_id: str
    netcdf: bytes
    summary: dict


def _summary(model, idata, wall: float) -> dict:
    """Posterior mean, sd, 94 % HDI, mode bin, R-hat, bulk ESS; tuning ratio, mass and damping ratio and
    peak / RMS reduction of the mean and mode-bin designs; all plain floats."""
    import arviz as az

    from tmd_bayes.inference.modebin import point_summaries
    from tmd_bayes.physics.structure import modal_analysis

    df = az.summary(idata, var_names=list(PARAMS), kind="all", hdi_prob=0.94, round_to="none")
    ps = point_summaries(idata, bins=model.sampler.bins, hdi_prob=0.94)
    b = model.building
    w1 = float(modal_analysis(b).omega[0])
    out = {"n_floors": int(b.n_floors), "total_mass_t": float(b.total_mass / 1e3), "omega1_rad_s": w1,
           "run_time_s": float(wall), "mean": [float(df.loc[p, "mean"]) for p in PARAMS],
           "sd": [float(df.loc[p, "sd"]) for p in PARAMS],
           "hdi_low": [float(x) for x in ps.hdi[:, 0]], "hdi_high": [float(x) for x in ps.hdi[:, 1]],
           "mode_bin": [float(x) for x in ps.mode.center],
           "r_hat": [float(df.loc[p, "r_hat"]) for p in PARAMS],
           "ess_bulk": [float(df.loc[p, "ess_bulk"]) for p in PARAMS], "designs": {}}
    from tmd_bayes.inference.gate import check_run
    from tmd_bayes.inference.priors import JointPrior

    joint = JointPrior.from_config(model.priors)
    out["gate"] = check_run(idata, prior=joint, summary=df, bins=model.sampler.bins).to_dict()
    out["prior_mean"] = [float(joint.priors[p].to_scipy().mean()) for p in PARAMS]
    out["prior_sd"] = [float(joint.priors[p].to_scipy().std()) for p in PARAMS]
    picks = {name: tuple(float(x) for x in th) for name, th in (("mean", ps.mean), ("mode_bin", ps.mode.center))}
    if model.is_suite:  # medians over the records; the engineering quantities are the single-record report's
        response = {n: (*v, {}) for n, v in _suite_response(model, picks).items()}
    else:
        response = _record_responses(model, picks)
    out["no_tmd_peak_m"], out["no_tmd_rms_m"], out["no_tmd_engineering"] = response.pop("none")
    for name, th in picks.items():
        d = {"tuning_ratio": math.nan, "damping_ratio": math.nan, "peak_reduction_pct": math.nan,
             "rms_reduction_pct": math.nan, "peak_m": math.nan, "rms_m": math.nan}
        if all(x > 0 for x in th):
            tmd = model.tmd(th)
            d["tuning_ratio"] = math.sqrt(tmd.stiffness / tmd.mass) / w1
            d["damping_ratio"] = tmd.damping / (2 * math.sqrt(tmd.stiffness * tmd.mass))
            pk, rm, eng = response[name]
            d["engineering"] = eng
            if math.isfinite(pk):
                d.update(peak_m=pk, rms_m=rm, peak_reduction_pct=100 * (1 - pk / out["no_tmd_peak_m"]),
                         rms_reduction_pct=100 * (1 - rm / out["no_tmd_rms_m"]))
        out["designs"][name] = d
    return out


#: what engineers design for, per design: peak over the stories / floors of the drift (m) and the absolute floor
#: acceleration (m/s^2), the damper's peak stroke (m), and the two envelopes over the height
ENGINEERING = ("peak_drift_m", "peak_accel_m_s2", "peak_stroke_m")


def _engineering(r) -> dict:
    """Peak drift, absolute acceleration and stroke of one stable Response, with the envelopes over the height."""
    drift, acc = r.summary("drift"), r.summary("acceleration")
    out = {"peak_drift_m": drift.peak, "peak_accel_m_s2": acc.peak,
           "drift_envelope_m": [float(v) for v in drift.peak_rows],
           "accel_envelope_m_s2": [float(v) for v in acc.peak_rows],
           "peak_stroke_m": r.summary("stroke").peak if r.tmd is not None else math.nan}
    return out


def _record_responses(model, picks) -> dict:
    """name -> (peak, RMS, engineering dict) under the model's record; "none" = no damper; NaN when unstable."""
    from tmd_bayes.physics.simulate import simulate

    record = model.record()
    kw = dict(method=model.method, substeps=model.substeps, rho_inf=model.rho_inf)
    base = simulate(model.building, None, record, **kw)
    out = {"none": (base.peak(), base.rms(), _engineering(base))}
    for name, th in picks.items():
        out[name] = (math.nan, math.nan, {})
        if all(x > 0 for x in th):
            r = simulate(model.building, model.tmd(th), record, **kw)
            if r.stable:
                out[name] = (r.peak(), r.rms(), _engineering(r))
    return out


def _suite_response(model, picks) -> dict:
    """The same for a record suite: the median over the records of the peak and of the RMS."""
    from tmd_bayes.design.robust import evaluate_designs
    from tmd_bayes.inference.suite import SuiteLikelihood

    like = SuiteLikelihood.from_model(model)
    try:
        ok = {n: th for n, th in picks.items() if all(x > 0 for x in th)}
        ev = evaluate_designs(like, ok, method=model.method)
    finally:
        like.close()
    rows = {r["design"]: r for r in ev.summary()}
    out = {n: (rows[n]["peak_median_m"], rows[n]["rms_median_m"]) if n in rows else (math.nan, math.nan)
           for n in ["none", *picks]}
    return out


def _prior_moments(model, names) -> tuple[list, list]:
    """(prior mean, prior sd) of each of ``names`` (:func:`study_params`) for a model with several dampers: a
    damper's m_d, k_d, c_d from its own priors; a stick-breaking fraction v_i ~ Beta(α, (K - i) α); a derived mass
    m_d,i = b s_i with Dirichlet(α) shares: mean b / K, sd b sqrt((K - 1) / (K^2 (K α + 1)))."""
    from scipy.stats import beta

    from tmd_bayes.inference.priors import JointPrior

    ds = model.dampers
    k, a = ds.k, ds.share_concentration
    mus, sds = [], []
    for n in names:
        if n.startswith("v_"):
            dist = beta(a, (k - int(n[2:])) * a)
            mu, sd = float(dist.mean()), float(dist.std())
        else:
            q, dname = n[:3], n[4:]
            d = ds.dampers[ds.names.index(dname)]
            if q == "m_d" and ds.mass_budget is not None:
                b = ds.mass_budget
                mu, sd = b / k, b * math.sqrt((k - 1) / (k * k * (k * a + 1)))
            else:
                dist = JointPrior.from_config(d.priors).priors[q].to_scipy()
                mu, sd = float(dist.mean()), float(dist.std())
        mus.append(mu)
        sds.append(sd)
    return mus, sds


def _summary_multi(model, idata, wall: float) -> dict:
    """The case summary of a run with several dampers (as :func:`_summary`, keyed by :func:`study_params`): mean,
    sd, 94 % HDI, R-hat, bulk ESS and prior moments per parameter, the gate, and the posterior-mean design
    (:func:`tmd_bayes.inference.multi.mean_design`): its top-floor peak / RMS reduction and engineering quantities
    under the record, each damper's floor, m_d, k_d, c_d, tuning ratio sqrt(k_d/m_d)/ω₁ and damping ratio. A
    mode-bin pick is not made (a histogram of 3K dimensions): its entries are NaN."""
    import arviz as az

    from tmd_bayes.inference.multi import mean_design, run_gate
    from tmd_bayes.physics.simulate import simulate
    from tmd_bayes.physics.structure import modal_analysis

    ds = model.dampers
    names = study_params(model)
    df = az.summary(idata, var_names=list(names), kind="all", hdi_prob=0.94, round_to="none")
    b = model.building
    w1 = float(modal_analysis(b).omega[0])
    col = (lambda c: [float(df.loc[p, c]) for p in names])
    out = {"params": list(names), "n_floors": int(b.n_floors), "total_mass_t": float(b.total_mass / 1e3),
           "omega1_rad_s": w1, "run_time_s": float(wall), "mean": col("mean"), "sd": col("sd"),
           "hdi_low": col("hdi_3%"), "hdi_high": col("hdi_97%"), "mode_bin": [math.nan] * len(names),
           "r_hat": col("r_hat"), "ess_bulk": col("ess_bulk"), "designs": {}}
    out["gate"] = run_gate(idata, model, summary=df).to_dict()
    out["prior_mean"], out["prior_sd"] = _prior_moments(model, names)
    record = model.record()
    kw = dict(method=model.method, substeps=model.substeps, rho_inf=model.rho_inf)
    base = simulate(b, None, record, **kw)
    out["no_tmd_peak_m"], out["no_tmd_rms_m"], out["no_tmd_engineering"] = base.peak(), base.rms(), _engineering(base)
    th, floors = mean_design(idata, ds)
    tmds = ds.tmds(b, th, floors)
    nan = {"tuning_ratio": math.nan, "damping_ratio": math.nan, "peak_reduction_pct": math.nan,
           "rms_reduction_pct": math.nan, "peak_m": math.nan, "rms_m": math.nan}
    mean = dict(nan)
    r = simulate(b, tmds, record, **kw)
    if r.stable:
        pk, rm = r.peak(), r.rms()
        mean.update(peak_m=pk, rms_m=rm, peak_reduction_pct=100 * (1 - pk / out["no_tmd_peak_m"]),
                    rms_reduction_pct=100 * (1 - rm / out["no_tmd_rms_m"]), engineering=_engineering(r))
    out["designs"] = {"mean": mean, "mode_bin": dict(nan)}
    out["dampers"] = {"name": list(ds.names), "floor": [int(f) for f in floors],
                      "m_d": [float(x) for x in th[:, 0]], "k_d": [float(x) for x in th[:, 1]],
                      "c_d": [float(x) for x in th[:, 2]],
                      "tuning_ratio": [math.sqrt(t.stiffness / t.mass) / w1 for t in tmds],
                      "damping_ratio": [t.damping / (2 * math.sqrt(t.stiffness * t.mass)) for t in tmds]}
    return out


def run_case(case_id: str, model_text: str, model_path: str, overrides: dict, sampler: str) -> CaseResult:
    """Run one case: the model text with ``overrides`` (its seed among them) sampled by ``sampler``.

    A pure function of its arguments (the record is read from the path the model names, relative to
    ``model_path``): it runs in a Dask worker process, its chains one after the other, and returns the
    run file (netCDF bytes; posterior attrs ``study_case_id``, ``study_case_key``, ``study_summary``
    (JSON) and ``wall_time_s``) for the client to write.
    """
    from tmd_bayes.inference.runfile import run_bytes

    single_threaded_linalg()  # a Dask worker of any cluster, started by whoever started it
    t0 = time.perf_counter()
    model = load_model_text(model_text, model_path, overrides=overrides, dampers_ok=True)
    params = study_params(model)
    if model.dampers is not None:  # several dampers: the K-damper MH (every chain at the dampers' initial values)
        from tmd_bayes.inference.multi_run import sample_mh_multi

        idata = sample_mh_multi(model, processes=1, progress=False)
    elif sampler == "mh":
        from tmd_bayes.inference.mh import sample_mh
        from tmd_bayes.inference.suite import likelihood_for

        lk = likelihood_for(model)
        try:
            idata = sample_mh(model, likelihood=lk, processes=1, progress=False, init="paper")  # [sampler] initial
        finally:
            getattr(lk, "close", lambda: None)()
    else:
        from tmd_bayes.inference.pymc_run import sample_pymc

        idata = sample_pymc(model, sampler=sampler, cores=1, progress=False)
    sampling = time.perf_counter() - t0
    summary = _summary(model, idata, sampling) if model.dampers is None else _summary_multi(model, idata, sampling)
    key = case_key(model_text, overrides, sampler, int(overrides["sampler.seed"]), inputs_sha256(model))
    summary_json = json.dumps(summary)
    digest = case_digest(key, summary_json, {p: idata.posterior[p].values for p in params}, params)
    extra = {"study_case_id": case_id, "study_case_key": key, "study_summary": summary_json,
             "study_case_digest": digest, "study_overrides": json.dumps(overrides), "wall_time_s": float(sampling)}
    for g in ("posterior", "sample_stats"):
        if g in idata.groups():
            idata[g].attrs.update(extra)
    import dask

    # inside a Dask worker xarray would guard the write with a distributed lock named after the file
    # object, which fails for the in-memory buffer the run file is built in; a local lock is what we need
    with dask.config.set(scheduler="synchronous"):
        data = run_bytes(idata)
    return CaseResult(case_id, data, summary)


# --------------------------------------------------------------------------- the study's files


def case_path(out: Path, case: Case) -> Path:
    """``DIR/cases/<case id>.nc`` (case ids are slugged: never a path of their own)."""
    return Path(out) / "cases" / f"{case.id}.nc"


def case_digest(key: str, summary_json: str, draws: dict, params: tuple = PARAMS) -> str:
    """sha256 of a case file's key, its stored summary (the JSON text) and its posterior draws (float64) of
    ``params``: what ties the summary a study reads to the draws it was computed from."""
    h = hashlib.sha256(key.encode())
    h.update(b"\0" + summary_json.encode() + b"\0")
    for p in params:
        a = np.ascontiguousarray(np.asarray(draws[p], dtype="<f8"))
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def read_case_attrs(path: Path) -> dict | None:
    """``study_case_key`` and ``study_summary`` of a case file, and ``intact``: whether its digest matches its
    summary and draws (None when it is not a finished case file)."""
    try:
        import h5netcdf

        with h5netcdf.File(str(path), "r") as f:
            g = f.groups["posterior"]
            a = dict(g.attrs)
            if "study_case_key" not in a or "study_summary" not in a:
                return None
            params = _summary_params(str(a["study_summary"]))
            draws = {p: np.asarray(g.variables[p][...]) for p in params if p in g.variables}
    except Exception:  # noqa: BLE001 - an unreadable file is not a finished case
        return None
    key, text = str(a["study_case_key"]), str(a["study_summary"])
    intact = len(draws) == len(params) and str(a.get("study_case_digest", "")) == case_digest(key, text, draws,
                                                                                              params)
    try:
        summary = json.loads(text)
    except ValueError:
        summary, intact = {}, False
    return {"key": key, "summary": summary, "intact": intact}


def _summary_params(text: str) -> tuple:
    """The parameters a case summary is of: its ``params`` (several dampers), else m_d, k_d, c_d."""
    try:
        p = json.loads(text).get("params")
    except (ValueError, AttributeError):
        return PARAMS
    return tuple(str(x) for x in p) if isinstance(p, list) and p else PARAMS


def _coord_values(axis: Axis):
    vals = np.array(axis.values)
    return vals.astype(float) if vals.dtype.kind == "f" else vals.astype(np.int64)


def study_dataset(study: Study, summaries: dict, errors: dict | None = None):
    """``study.nc``: one xarray Dataset over the study's dimensions (plus ``param`` and ``design``).

    ``summaries`` maps case id -> :func:`run_case` summary; a case without one is NaN with ``status``
    "failed" (``error`` holds its message) or "missing".
    """
    import xarray as xr

    from tmd_bayes.inference.params import PARAM_UNITS

    errors = errors or {}
    dims, shape = study.dims, study.shape
    params = tuple(study.params)
    P, D = len(params), len(DESIGNS)

    def arr(*extra, dtype=float):
        return np.full(shape + extra, np.nan if dtype is float else "", dtype=dtype)

    per_param = {k: arr(P) for k in ("mean", "sd", "hdi_low", "hdi_high", "mode_bin", "r_hat", "ess_bulk")}
    per_design = {k: arr(D) for k in ("tuning_ratio", "damping_ratio", "peak_reduction_pct", "rms_reduction_pct",
                                      "peak_m", "rms_m")}
    scalars = {k: arr() for k in ("run_time_s", "omega1_rad_s", "total_mass_t", "no_tmd_peak_m", "no_tmd_rms_m",
                                  "n_floors")}
    status, error, cid = arr(dtype=object), arr(dtype=object), arr(dtype=object)
    bound = arr(P, dtype=object)
    prior_stats = {k: arr(P) for k in ("prior_mean", "prior_sd")}
    per_design.update({k: arr(D) for k in ENGINEERING})
    nmax = max([int(s["n_floors"]) for s in summaries.values()] or [1])
    env = {k: arr(D + 1, nmax) for k in ("drift_envelope_m", "accel_envelope_m_s2")}
    n_d = len(study.damper_names)
    per_damper = {k: arr(n_d) for k in ("floor", "m_d", "k_d", "c_d", "tuning_ratio", "damping_ratio")} if n_d else {}
    for c in study.cases:
        pos = c.index
        cid[pos] = c.id
        s = summaries.get(c.id)
        if s is None:
            status[pos] = "failed" if c.id in errors else "missing"
            error[pos] = errors.get(c.id, "")
            continue
        g = case_gate(s)
        status[pos], error[pos] = g.status, ""
        bound[pos] = [next((b.side for b in g.bounds if b.param == p), "") for p in params]
        for k in ("prior_mean", "prior_sd"):
            if k in s:
                prior_stats[k][pos] = s[k]
        for k in per_param:
            per_param[k][pos] = s[k]
        for k in per_design:
            per_design[k][pos] = [s["designs"][d].get(k, s["designs"][d].get("engineering", {}).get(k, np.nan))
                                  for d in DESIGNS]
        engs = [s["designs"][d].get("engineering", {}) for d in DESIGNS] + [s.get("no_tmd_engineering", {})]
        for k in env:
            for j, e in enumerate(engs):
                v = e.get(k, [])
                env[k][pos + (j, slice(0, len(v)))] = v
        for k in scalars:
            scalars[k][pos] = s[k]
        for k in per_damper:
            per_damper[k][pos] = s["dampers"][k]
    units = {"tuning_ratio": "sqrt(k_d/m_d)/omega_1", "damping_ratio": "c_d/(2 sqrt(k_d m_d))",
             "peak_reduction_pct": "% (top floor, vs no TMD)", "rms_reduction_pct": "% (top floor, vs no TMD)",
             "peak_m": "m", "rms_m": "m", "run_time_s": "s (sampling wall time on its worker)",
             "omega1_rad_s": "rad/s (bare building)", "total_mass_t": "t", "no_tmd_peak_m": "m",
             "no_tmd_rms_m": "m", "n_floors": "", "peak_drift_m": "m (largest inter-story drift over the stories)",
             "peak_accel_m_s2": "m/s^2 (largest absolute floor acceleration over the floors)",
             "peak_stroke_m": "m (damper displacement relative to its floor)"}
    desc = {"mean": "posterior mean", "sd": "posterior sd", "hdi_low": "94 % HDI, lower end",
            "hdi_high": "94 % HDI, upper end", "mode_bin": "centre of the most-visited bin (Fig. 10)",
            "r_hat": "rank-normalised R-hat", "ess_bulk": "bulk effective sample size"}
    data = {}
    for k, v in per_param.items():
        data[k] = (dims + ("param",), v, {"description": desc[k], "units": "paper units per param (see units_param)"
                                          if k not in ("r_hat", "ess_bulk") else ""})
    for k, v in per_design.items():
        data[k] = (dims + ("design",), v, {"units": units[k]})
    for k, v in scalars.items():
        data[k] = (dims, v, {"units": units[k]})
    for k, v in env.items():
        data[k] = (dims + ("design_or_none", "story"), v,
                   {"units": "m/s^2" if k.startswith("accel") else "m",
                    "description": "peak over time per story (drift, story 1 at the ground) or floor "
                                   "(acceleration); NaN above a case's top; single-record models only"})
    data["status"] = (dims, status.astype(str),
                      {"description": "ok (the chains pass the convergence gate: R-hat <= 1.01, bulk ESS >= 400) | "
                                      "not converged | failed | missing"})
    data["prior_bound"] = (dims + ("param",), bound.astype(str),
                           {"description": "upper | lower: the posterior piles up at that bound of the prior (the "
                                           "prior's bound decides); empty: it does not"})
    for k, v in prior_stats.items():
        data[k] = (dims + ("param",), v, {"description": k.replace("_", " ") + " of the case's prior"})
    damper_units = {"floor": "1-based floor it hangs from", "m_d": "fraction of the building's mass", "k_d": "MN/m",
                    "c_d": "MN·s/m", "tuning_ratio": "sqrt(k_d/m_d)/omega_1", "damping_ratio": "c_d/(2 sqrt(k_d m_d))"}
    for k, v in per_damper.items():
        data[f"damper_{k}"] = (dims + ("damper",), v, {"units": damper_units[k],
                                                       "description": "of each damper in the posterior-mean design"})
    data["error"] = (dims, error.astype(str), {})
    data["case_id"] = (dims, cid.astype(str), {"description": "file DIR/cases/<case_id>.nc"})
    if n_d:
        from tmd_bayes.inference.multi import parameter_units

        units_param = [parameter_units(params)[p] for p in params]
    else:
        units_param = [PARAM_UNITS.get(p, "") for p in params]
    coords = {"param": list(params), "design": list(DESIGNS), "design_or_none": [*DESIGNS, "none"],
              "story": np.arange(1, nmax + 1), "units_param": ("param", units_param)}
    if n_d:
        coords["damper"] = list(study.damper_names)
    for a in study.axes:
        dim = dims[0] if study.zip else a.name
        coords[a.name] = (dim, _coord_values(a) if a.numeric else np.array(a.labels, dtype=str), {"key": a.key})
        if not a.numeric:
            coords[a.name + "_value"] = (dim, np.array([json.dumps(v) for v in a.values], dtype=str),
                                         {"description": f"the {a.key} value of each label, as JSON"})
    ds = xr.Dataset(data, coords=coords)
    from tmd_bayes._version import __version__

    from tmd_bayes.report.html import shown_path

    # no absolute path of this machine: the study file as the working folder sees it, the model relative to the
    # study file's folder (as its [study] model key is)
    ds.attrs.update(study_path=shown_path(study.path), study_toml=study.text,
                    model_path=_relative_to(study.model_path, Path(study.path).parent),
                    paths="study_path: relative to the folder the study ran from; model_path: relative to the "
                          "study file's folder",
                    model_toml=study.model_text, sampler=study.sampler, seed=int(study.seed), zip=int(study.zip),
                    axes=json.dumps([a.key for a in study.axes]), n_cases=len(study.cases),
                    n_ok=int(sum(1 for c in study.cases if c.id in summaries)),
                    n_converged=int(np.sum(status.astype(str) == "ok")), tmd_bayes_version=__version__,
                    hdi_prob=0.94)
    return ds


def _relative_to(path, base) -> str:
    """``path`` as stored in study.nc: relative to the study file's folder (no absolute path of this machine)."""
    import os

    try:
        return Path(os.path.relpath(Path(path).resolve(), Path(base).resolve())).as_posix()
    except ValueError:  # another drive
        return Path(path).name


def case_gate(summary: dict):
    """The convergence gate of a finished case from its summary (older case files: from R-hat and ESS alone)."""
    from tmd_bayes.inference.gate import check, gate_from_dict

    if "gate" in summary:
        return gate_from_dict(summary["gate"])
    return check({p: {"r_hat": r, "ess_bulk": e} for p, r, e in zip(PARAMS, summary["r_hat"], summary["ess_bulk"])})


def save_dataset(ds, path: Path):
    """Write the study's dataset atomically, built in memory (HDF5 never writes to a disk that may be full)."""
    from tmd_bayes.fileio import write_bytes_atomic
    from tmd_bayes.inference.runfile import netcdf_bytes
    from tmd_bayes.procs import signals_deferred

    with signals_deferred():
        write_bytes_atomic(path, netcdf_bytes([("/", ds)]))


def case_marginals(study: Study, out: Path, summaries: dict, *, bins: int = 40, max_cases: int = 12) -> list:
    """[(case id, {param: (bin edges, posterior density, x, prior density)})] of the finished cases (at most
    ``max_cases``), from their run files: what the report draws as one panel row per case. With several dampers
    the panels are the study's parameters (a derived mass of a mass budget has no prior density of its own: NaN)."""
    from tmd_bayes.inference.priors import JointPrior

    params = tuple(study.params)
    rows = []
    for c in study.cases:
        if c.id not in summaries or len(rows) >= max_cases:
            continue
        try:
            with xr_open(case_path(out, c), "posterior") as post:
                draws = {p: np.asarray(post[p].values, float).ravel() for p in params}
        except Exception:  # noqa: BLE001 - a plot is not worth failing the study
            continue
        model = load_model_text(study.model_text, study.model_path, overrides=c.overrides, dampers_ok=True)
        prior = JointPrior.from_config(model.priors) if model.dampers is None else None
        panel = {}
        for k, p in enumerate(params):
            x = draws[p]
            lo, hi = np.percentile(x, [0.1, 99.9])
            pad = 0.15 * (hi - lo) or 1e-3
            edges = np.linspace(lo, hi, bins + 1)
            dens, _ = np.histogram(x, bins=edges, density=True)
            grid = np.linspace(max(lo - pad, 0.0), hi + pad, 200)
            if prior is not None:
                pp = np.exp(np.asarray(prior.priors[p].logpdf(grid), float))
            else:
                pp = _multi_prior_density(model, p, grid)
            panel[p] = (edges, dens, grid, pp)
        rows.append((c.id, panel))
    return rows


def _multi_prior_density(model, name: str, grid) -> np.ndarray:
    """The prior density of one parameter of a model with several dampers on ``grid`` (NaN for a derived mass)."""
    from scipy.stats import beta

    from tmd_bayes.inference.priors import JointPrior

    ds = model.dampers
    if name.startswith("v_"):
        a = ds.share_concentration
        return beta(a, (ds.k - int(name[2:])) * a).pdf(grid)
    q, dname = name[:3], name[4:]
    if q == "m_d" and ds.mass_budget is not None:
        return np.full(np.shape(grid), np.nan)
    jp = JointPrior.from_config(ds.dampers[ds.names.index(dname)].priors)
    return np.exp(np.asarray(jp.priors[q].logpdf(grid), float))


def xr_open(path, group):
    import xarray as xr

    return xr.open_dataset(path, group=group, engine="h5netcdf")


# --------------------------------------------------------------------------- the client


@dataclass
class StudyOutcome:
    """What :func:`run_study` did."""

    n_cases: int
    skipped: list = field(default_factory=list)
    ran: list = field(default_factory=list)
    failed: dict = field(default_factory=dict)
    interrupted: bool = False
    dashboard: str | None = None
    signum: int | None = None


def _study_dir_refusal(path: Path) -> str | None:
    if not path.is_dir():
        return "is a file; give a folder"
    if (path / STUDY_MARKER).is_file():
        return None
    try:
        entries = [e for e in os.listdir(path) if not (e.startswith(".") and e.endswith(".lock"))]
    except OSError as e:
        from tmd_bayes.fileio import describe_os_error

        return f"cannot be read ({describe_os_error(e)})"
    if not entries:
        return None
    from tmd_bayes.fileio import netcdf_kind

    if (path / "study.nc").is_file() and netcdf_kind("study", "study_toml").refusal(path / "study.nc") is None:
        return None  # a study folder written before folders were marked
    return (f"is a folder that does not hold a tmd-bayes study (no {STUDY_MARKER} in it); not writing into it "
            f"(remove it or choose another name)")


def _study_dir_kind():
    from tmd_bayes.fileio import OutputKind

    return OutputKind("study", "a study folder", _study_dir_refusal, folder=True)


_TMP_NAME = re.compile(r"^\.(?P<target>.+)\.(\d+-)?[A-Za-z0-9_]{8}\.tmp$")


def _remove_stale_case_temporaries(cases: Path) -> list[Path]:
    """The temporaries of case files left in ``cases/`` by a killed run (the study folder's lock is held)."""
    from tmd_bayes.fileio import remove_stale_temporaries

    try:
        targets = {m.group("target") for m in map(_TMP_NAME.match, os.listdir(cases)) if m}
    except OSError:
        return []
    removed = []
    for t in sorted(targets):
        removed += remove_stale_temporaries(cases / t)
    return removed


def check_out_dir(study: Study, out: Path, resume: bool) -> tuple[list, list]:
    """(finished, todo) cases; refuses a DIR whose case files come from other inputs or were edited (nothing
    written), and removes the temporaries a killed run left in ``DIR/cases``."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: is a file; give a folder")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise UsageError(f"--out {out}: folder {parent} does not exist")
    if resume and not (out / "cases").is_dir():
        raise UsageError(f"--resume: {out} holds no study (no {out / 'cases'}); run without --resume to start it")
    for p in (Path(study.path), Path(study.model_path)):
        if p.resolve().parent == out.resolve() or out.resolve() in p.resolve().parents:
            raise UsageError(f"--out {out}: holds the input {p}; give another folder")
    # the output rule (tmd_bayes.fileio): the folder is locked for this run (a second `study --out DIR` is
    # refused while it runs), and its study.nc / index.html are replaced only when they are ours
    from tmd_bayes.fileio import HTML, check_output_path, netcdf_kind

    inputs = [study.path, study.model_path]
    check_output_path(out, "--out", kind=_study_dir_kind(), inputs=inputs)
    if out.is_dir():
        check_output_path(out / "study.nc", "--out", kind=netcdf_kind("study", "study_toml"), inputs=inputs)
        check_output_path(out / "index.html", "--out", kind=HTML, inputs=inputs)
    cases_dir = out / "cases"
    if cases_dir.is_dir():
        _remove_stale_case_temporaries(cases_dir)
    inside = cases_dir.resolve()
    finished, todo = [], []
    for c in study.cases:
        p = case_path(out, c)
        if p.resolve().parent != inside:  # case ids are slugged; this is the guard behind that rule
            raise UsageError(f"case {c.id!r}: its file {p} would lie outside {cases_dir}")
        if not p.exists():
            todo.append(c)
            continue
        a = read_case_attrs(p)
        if a is None:
            raise UsageError(f"{p}: not a finished case file of a study; remove it or use another --out")
        if a["key"] != c.key:
            raise UsageError(f"{p}: made from other inputs (the study, its model file, the record or suite data it "
                             f"reads, or the package's version changed); remove {cases_dir} or use another --out")
        if not a["intact"]:
            raise UsageError(f"{p}: damaged case file (its stored summary does not match its draws); remove it to run "
                             f"the case again")
        finished.append(c)
    return finished, todo


def check_cases(study: Study, cases=None) -> None:
    """``tmd-bayes sample``'s own checks (:func:`tmd_bayes.workflows.sampling.plan_run`) on each case, in this
    process, before anything runs: the record or suite readable, the stored draws and the mode-bin histogram within
    memory, MH settings valid, NUTS with RK4 only, SMC with two chains or more, the case's start inside the prior,
    stable and within the stroke limit.

    Raises
    ------
    StudyError
        One line naming the study file, the axis or key, the case and sample's message.
    """
    from tmd_bayes.workflows.sampling import SampleRequest, plan_run

    cases = study.cases if cases is None else cases
    req = SampleRequest(sampler=study.sampler, progress=False, init="paper" if study.sampler == "mh" else None)
    for c in cases:
        lk = None
        try:
            model = load_model_text(study.model_text, study.model_path, overrides=c.overrides, dampers_ok=True)
            if model.dampers is not None:  # several dampers: sample's own checks of a K-damper MH run
                from tmd_bayes.workflows.sampling_multi import plan_multi

                plan_multi(req, model)
            else:
                lk = plan_run(req, model=model).likelihood
        except UserError as e:
            culprit = _culprit(str(e), study.set, study.axes, c.overrides)
            raise StudyError(f"{study.path}: {culprit} (case {c.id}): {_strip_path(str(e), study.model_path)}") \
                from None
        finally:
            getattr(lk, "close", lambda: None)()


def _worker_bytes() -> float:
    """Resident memory of one LocalCluster worker with its nanny (two processes of ``BYTES_PER_PROCESS`` each)."""
    from tmd_bayes.workflows.sampling import BYTES_PER_PROCESS

    return 2 * BYTES_PER_PROCESS


def local_workers(workers: int | None, n_todo: int) -> int:
    """The LocalCluster's worker count: ``workers`` (default one per core) capped at the cases to run, checked
    against memory as ``sample --processes`` is (a refusal names ``--workers``)."""
    from tmd_bayes.fileio import require_memory

    if workers is not None and workers < 1:
        raise UsageError(f"--workers {workers}: must be >= 1")
    n = max(1, min(workers if workers is not None else (os.cpu_count() or 1), max(1, n_todo)))
    what = (f"--workers {workers} ({n} worker processes and their nannies for {n_todo} cases)" if workers is not None
            else f"{n} local workers (one per core; give fewer with --workers)")
    require_memory(n * _worker_bytes(), what)
    return n


class StopSignal(KeyboardInterrupt):
    """A stop signal (SIGINT, SIGTERM, SIGHUP) during a study."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = int(signum)


@contextlib.contextmanager
def stop_on_signals():
    """Within the block SIGINT, SIGTERM and SIGHUP raise :class:`StopSignal` (a KeyboardInterrupt): a study stops on
    any of them as on Ctrl-C; a second signal during the shutdown is ignored. Main thread only (elsewhere a no-op)."""
    from tmd_bayes.procs import STOP_SIGNALS

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum, frame):
        for s in STOP_SIGNALS:
            with contextlib.suppress(ValueError, OSError):
                signal.signal(s, signal.SIG_IGN)
        raise StopSignal(signum)

    old = {}
    try:
        for s in STOP_SIGNALS:
            old[s] = signal.signal(s, stop)
        yield
    finally:
        for s, h in old.items():
            with contextlib.suppress(ValueError, OSError):
                signal.signal(s, h)


class _Bar:
    """One progress line for the study: done / total, running, failed."""

    def __init__(self, total, done, show):
        self.bar = None
        if show:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=done, desc="cases", unit="case", file=sys.stderr,
                            dynamic_ncols=True, mininterval=0.5)
        self.set(0, 0)

    def set(self, running, failed):
        if self.bar is not None:
            self.bar.set_postfix_str(f"running {running}, failed {failed}", refresh=False)

    def update(self, n=1):
        if self.bar is not None:
            self.bar.update(n)

    def write(self, msg):
        if self.bar is not None:
            self.bar.write(msg, file=sys.stderr)
        else:
            print(msg, file=sys.stderr)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def _write_case(out: Path, case: Case, res: CaseResult):
    from tmd_bayes.fileio import atomic_path

    with atomic_path(case_path(out, case)) as tmp:
        tmp.write_bytes(res.netcdf)


def run_study(study: Study, out: str | Path, *, scheduler: str | None = None, workers: int | None = None,
              resume: bool = False, progress: bool = True, log=print, timeout: float | None = None) -> StudyOutcome:
    """Run the study's unfinished cases on Dask and write ``DIR/study.nc`` and ``DIR/index.html``.

    Parameters
    ----------
    study : Study
        From :func:`load_study`.
    out : path
        The study folder; ``cases/`` inside holds one run file per case.
    scheduler : str, optional
        ``tcp://HOST:PORT`` of a running ``dask scheduler``; default a ``LocalCluster`` of ``workers``
        worker processes (default min(unfinished cases, CPUs)), one thread each.
    resume : bool
        Require that ``out`` holds the study already (a plain run into it also skips finished cases).
    timeout : float, optional
        Seconds to wait for the scheduler to answer and for a usable worker before giving up with
        :class:`tmd_bayes.workflows.cluster.ClusterError` (default
        :data:`tmd_bayes.workflows.cluster.DEFAULT_TIMEOUT`).

    Returns
    -------
    StudyOutcome
        ``interrupted`` (and ``signum``) after Ctrl-C, SIGTERM or SIGHUP (finished case files are kept; nothing
        else is written).

    Raises
    ------
    UserError
        Before anything runs: a bad ``--out``, scheduler address or worker count, a case that ``sample`` would
        refuse (:func:`check_cases`), a case file from other inputs or damaged. While running:
        :class:`tmd_bayes.workflows.cluster.ClusterError` (no workers, workers lost, scheduler lost), the finished
        cases kept for ``--resume``.
    """
    from tmd_bayes.workflows.cluster import DEFAULT_TIMEOUT, ClusterError, check_scheduler_address, probe_scheduler

    timeout = DEFAULT_TIMEOUT if timeout is None else float(timeout)
    if not timeout > 0:
        raise UsageError(f"--timeout {timeout:g}: must be > 0")
    out = Path(out)
    if scheduler:
        scheduler = check_scheduler_address(scheduler)
        if workers is not None:
            raise UsageError("--workers applies to the local cluster; an existing cluster has its own workers")
    finished, todo = check_out_dir(study, out, resume)
    check_cases(study, todo)
    n_workers = local_workers(workers, len(todo)) if not scheduler and todo else None
    if scheduler and todo:  # an address nobody answers at leaves nothing behind
        probe_scheduler(scheduler, timeout)
    outcome = StudyOutcome(len(study.cases), skipped=[c.id for c in finished])
    log(f"study {study.path}: {len(study.cases)} cases ({' x '.join(str(n) for n in study.shape)}"
        f"{', zipped' if study.zip else ''}), sampler {study.sampler}, seed {study.seed}; "
        f"{len(finished)} finished already, {len(todo)} to run")
    with stop_on_signals():
        try:
            out.mkdir(exist_ok=True)
            (out / STUDY_MARKER).write_text("study\n", encoding="utf-8")
            (out / "cases").mkdir(exist_ok=True)
            if todo:
                try:
                    _run_cases(study, out, todo, outcome, scheduler=scheduler, workers=n_workers, progress=progress,
                               log=log, timeout=timeout)
                except ClusterError as e:
                    done = len(outcome.skipped) + len(outcome.ran)
                    raise ClusterError(f"{e}; {done} of {outcome.n_cases} cases finished (kept in {out / 'cases'}); "
                                       f"continue with: tmd-bayes study {study.path} --out {out} --resume") from None
                if outcome.interrupted:
                    return outcome
            summaries = {}
            for c in study.cases:
                if c.id in outcome.failed:
                    continue
                a = read_case_attrs(case_path(out, c))
                if a is not None:
                    summaries[c.id] = a["summary"]
            ds = study_dataset(study, summaries, outcome.failed)
            # the page is never older than study.nc: the old one goes first (it is ours: checked above)
            with contextlib.suppress(FileNotFoundError):
                (out / "index.html").unlink()
            save_dataset(ds, out / "study.nc")
            from tmd_bayes.report.study import write_study_page

            write_study_page(ds, out, title=study.title or f"tmd-bayes study: {Path(study.path).name}",
                             description=study.description, marginals=case_marginals(study, out, summaries))
        except StopSignal as e:
            outcome.interrupted, outcome.signum = True, e.signum
            return outcome
    log(f"wrote {out / 'study.nc'} and {out / 'index.html'} ({len(summaries)} of {len(study.cases)} cases)")
    return outcome


def _failure_message(exc, status) -> str:
    return f"{type(exc).__name__}: {exc}".strip().splitlines()[0] if exc is not None else f"task {status}"


def _run_cases(study, out, todo, outcome, *, scheduler, workers, progress, log, timeout):
    from tmd_bayes.workflows.cluster import ClusterError, ClusterWatch, cluster_state, dask_client

    by_key = {}
    bar = None
    where = scheduler or "the local cluster"
    with dask_client(scheduler, workers=None if scheduler else workers, default_workers=len(todo),
                     timeout=timeout) as (client, link):
        outcome.dashboard = link
        if link:
            log(f"Dask dashboard: {link}")
        watch = ClusterWatch(where, timeout)
        try:
            futures = []
            for c in todo:
                f = client.submit(run_case, c.id, study.model_text, study.model_path, c.overrides, study.sampler,
                                  key=f"tmd-case-{c.id}-{c.key[:16]}", pure=False, retries=0)
                by_key[f.key] = (c, f)
                futures.append(f)
            bar = _Bar(len(study.cases), len(outcome.skipped), progress)
            pending = set(futures)
            last_poll = 0.0
            running = 0
            while pending:
                done = [f for f in pending if f.done()]
                if not done:
                    time.sleep(0.25)
                pending.difference_update(done)
                for f in done:
                    c, _ = by_key[f.key]
                    status = f.status  # read once: it can change under us
                    if status not in ("finished", "error", "cancelled"):
                        # its result was lost with a worker that died after the task finished: the scheduler
                        # runs it again (distributed's "lost" key, pending again); wait for that run
                        pending.add(f)
                        continue
                    if status == "error" and f.exception() is None:
                        status = f.status  # it finished meanwhile (a rerun after such a loss)
                    if status == "finished":
                        res = f.result()
                        _write_case(out, c, res)
                        outcome.ran.append(c.id)
                        watch.progress()
                        bar.update()
                        f.release()
                        continue
                    if f.status == "cancelled":  # not by us: the client lost its scheduler
                        raise ClusterError(f"scheduler lost: the connection to {where} closed mid-study")
                    exc = f.exception()
                    if type(exc).__name__ == "KilledWorker":  # the worker running it died, again and again
                        raise ClusterError(f"workers lost: case {c.id} was running on a worker that died each "
                                           f"time it ran it (distributed's KilledWorker)")
                    msg = _failure_message(exc, f.status)
                    outcome.failed[c.id] = msg
                    bar.write(f"case {c.id} failed: {msg}")
                    bar.update()
                    f.release()
                now = time.monotonic()
                if now - last_poll > 1.0 and pending:
                    last_poll = now
                    if client.status != "running":
                        raise ClusterError(f"scheduler lost: the connection to {where} closed mid-study")
                    try:
                        ex, joins = client.run_on_scheduler(cluster_state)
                    except Exception:  # noqa: BLE001 - unreachable now: the next poll or the futures tell
                        continue
                    watch.poll(ex.keys(), joins)
                    now_running = {k for ks in ex.values() for k in ks}
                    running = sum(1 for f in pending if str(f.key) in now_running)
                bar.set(min(running, len(pending)), len(outcome.failed))
            bar.set(0, len(outcome.failed))
        except KeyboardInterrupt as e:  # Ctrl-C, SIGTERM, SIGHUP (StopSignal)
            outcome.interrupted = True
            outcome.signum = getattr(e, "signum", int(signal.SIGINT))
            _cancel(client, by_key)
        except ClusterError:
            _cancel(client, by_key)
            raise
        finally:
            if bar is not None:
                bar.close()


def _cancel(client, by_key) -> None:
    """Cancel the study's unfinished tasks, quietly and only while the scheduler is there to hear it."""
    from tmd_bayes.workflows.cluster import quiet_distributed

    if client.status != "running":
        return
    with quiet_distributed(), contextlib.suppress(Exception):
        client.cancel([f for _, f in by_key.values() if not f.done()])
