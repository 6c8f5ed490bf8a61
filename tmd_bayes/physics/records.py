"""Ground-motion records: a small value type and loaders for the formats users have.

Every loader returns a :class:`GroundMotion` whose acceleration is in m/s^2 (SI), sampled
uniformly at ``dt`` seconds, starting at t = 0. Bad input raises :class:`RecordError` with a
one-line message that names the file and the problem.

Supported formats
-----------------
``csv``   header line then ``time,acc`` rows (the shipped Chopra El Centro table; CRLF is fine).
``at2``   PEER NGA AT2: four header lines, the fourth holding ``NPTS=..., DT=... SEC``, then values.
``txt``   plain whitespace/comma separated text, two columns (time, acc) or one column plus ``dt``.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tmd_bayes.errors import UserError
from tmd_bayes.fileio import check_input_file, decode_text, describe_os_error

__all__ = [
    "G",
    "UNITS",
    "GroundMotion",
    "RecordError",
    "load_record",
    "named_record",
    "resolve_record",
    "data_dir",
    "NAMED_RECORDS",
]

#: standard gravity, m/s^2
G = 9.80665

#: factor converting one unit of the named unit to m/s^2
UNITS: dict[str, float] = {"g": G, "m/s2": 1.0, "m/s^2": 1.0, "cm/s2": 0.01, "cm/s^2": 0.01, "gal": 0.01}


class RecordError(UserError):
    """A record file cannot be read; the message names the file and the problem."""


@dataclass(frozen=True, eq=False)
class GroundMotion:
    """A uniformly sampled ground acceleration record.

    Attributes
    ----------
    acc : ndarray, shape (N,)
        Ground acceleration in m/s^2 at t = 0, dt, ..., (N-1) dt.
    dt : float
        Sampling step in s.
    name : str
        Short name (e.g. ``"elcentro"``).
    source : str
        Where the values came from (file path and provenance).
    units_in : str
        Units the file was written in (``"g"``, ``"m/s2"``, ``"cm/s2"``).
    sha256 : str
        Checksum of the file's bytes ('' for records built in memory).
    """

    acc: np.ndarray
    dt: float
    name: str = "record"
    source: str = ""
    units_in: str = "m/s2"
    sha256: str = ""
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        acc = np.ascontiguousarray(self.acc, dtype=float)
        if acc.ndim != 1 or acc.size < 2:
            raise RecordError(f"{self.name}: a record needs at least 2 samples, got shape {acc.shape}")
        if not np.all(np.isfinite(acc)):
            raise RecordError(f"{self.name}: acceleration holds NaN or inf")
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise RecordError(f"{self.name}: time step must be positive, got {self.dt}")
        acc.setflags(write=False)
        object.__setattr__(self, "acc", acc)
        object.__setattr__(self, "dt", float(self.dt))

    @property
    def n(self) -> int:
        """Number of samples."""
        return self.acc.size

    @property
    def time(self) -> np.ndarray:
        """Sample times in s, shape (N,)."""
        return np.arange(self.n) * self.dt

    @property
    def duration(self) -> float:
        """Time of the last sample in s."""
        return (self.n - 1) * self.dt

    @property
    def pga(self) -> float:
        """Peak |acceleration| in m/s^2."""
        return float(np.max(np.abs(self.acc)))

    def segment(self, t_end: float) -> "GroundMotion":
        """The record cut at ``t_end`` seconds (inclusive), for cheap test problems."""
        n = int(round(t_end / self.dt)) + 1
        return GroundMotion(self.acc[:n], self.dt, f"{self.name}[0:{t_end:g}s]", self.source,
                            self.units_in, self.sha256, dict(self.meta))


def data_dir() -> Path:
    """The project's ``data/`` folder (next to the package in a source checkout)."""
    here = Path(__file__).resolve().parents[1]  # the package folder (this file is in physics/)
    for cand in (here.parent / "data", here / "data"):
        if cand.is_dir():
            return cand
    raise RecordError(f"cannot find the project's data/ folder next to {here}")


#: name -> (file name in data/, format, units)
NAMED_RECORDS: dict[str, tuple[str, str, str]] = {
    "elcentro": ("elcentro_1940_ns_chopra.csv", "csv", "g"),
    "elcentro-peer": ("RSN6_IMPVALL.I_I-ELC180-hor1.AT2", "at2", "g"),
}


def named_record(name: str) -> GroundMotion:
    """A record shipped in ``data/`` by its short name (``elcentro``, ``elcentro-peer``)."""
    try:
        fname, fmt, units = NAMED_RECORDS[name]
    except KeyError:
        raise RecordError(f"unknown record name {name!r}; known: {', '.join(NAMED_RECORDS)}") from None
    rec = load_record(data_dir() / fname, fmt=fmt, units=units)
    return GroundMotion(rec.acc, rec.dt, name, rec.source, rec.units_in, rec.sha256, rec.meta)


def resolve_record(spec: str | Path, *, units: str | None = None, dt: float | None = None) -> GroundMotion:
    """A record from a short name or a path."""
    if isinstance(spec, str) and spec in NAMED_RECORDS:
        return named_record(spec)
    return load_record(spec, units=units, dt=dt)


def _unit_factor(units: str, path) -> float:
    key = units.strip().lower().replace(" ", "")
    if key not in UNITS:
        raise RecordError(f"{path}: unknown units {units!r}; use one of g, m/s2, cm/s2")
    return UNITS[key]


def _floats(tokens: list[str], path, line_of) -> np.ndarray:
    out = np.empty(len(tokens))
    for i, tok in enumerate(tokens):
        try:
            out[i] = float(tok)
        except ValueError:
            raise RecordError(f"{path}: line {line_of(i)}: non-numeric value {tok!r}") from None
    bad = ~np.isfinite(out)
    if bad.any():
        i = int(np.argmax(bad))
        raise RecordError(f"{path}: line {line_of(i)}: value {tokens[i]!r} is NaN or inf")
    return out


def _check_uniform(t: np.ndarray, path) -> float:
    if t.size < 2:
        raise RecordError(f"{path}: a record needs at least 2 samples")
    d = np.diff(t)
    dt = float((t[-1] - t[0]) / (t.size - 1))
    if np.any(d <= 0):
        raise RecordError(f"{path}: time column is not increasing")
    # relative to dt (plus the rounding of the printed times): 0, 1e-10, 5e-10, ... is irregular
    dev = np.abs(d - dt)
    tol = 1e-3 * dt + 8 * np.finfo(float).eps * float(np.max(np.abs(t)))
    if np.any(dev > tol):
        i = int(np.argmax(dev))
        raise RecordError(f"{path}: irregular time step: {d[i]:g} s between t={t[i]:g} and t={t[i + 1]:g} "
                          f"(expected {dt:g} s)")
    if abs(t[0]) > 1e-3 * dt:
        raise RecordError(f"{path}: time column must start at 0, starts at {t[0]:g} s")
    return float(f"{dt:.12g}")  # 31.18/1559 -> 0.02, not 0.019999999999999574


#: largest record file read (a record of a million samples is about 30 MB of text)
MAX_RECORD_BYTES = 512 * 1024 ** 2


def _read_text(path: Path) -> str:
    if not path.exists():
        raise RecordError(f"{path}: no such file")
    if path.is_dir():
        raise RecordError(f"{path}: is a folder, not a record file")
    check_input_file(path, "record file", max_bytes=MAX_RECORD_BYTES, error=RecordError)  # FIFO, /dev/zero, ...
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise RecordError(f"{path}: cannot read ({describe_os_error(e)})") from None
    if not raw.strip():
        raise RecordError(f"{path}: file is empty")
    text = decode_text(raw)  # a UTF-8 byte-order mark is dropped, not read as part of the first value
    if text is None:
        raise RecordError(f"{path}: not a text file")
    if not text.strip():
        raise RecordError(f"{path}: file is empty")
    return text


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _split(line: str) -> list[str]:
    return [t for t in re.split(r"[,\s;]+", line.strip()) if t]


def _load_columns(path: Path, text: str, units: str, dt: float | None, skip_header: bool):
    rows, linenos = [], []
    header_done = not skip_header
    for k, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        toks = _split(s)
        if not header_done:
            header_done = True
            try:
                float(toks[0])
            except ValueError:
                continue  # a header line such as "time,acc (g)"
        rows.append(toks)
        linenos.append(k)
    if not rows:
        raise RecordError(f"{path}: no data rows")
    width = len(rows[0])
    for toks, k in zip(rows, linenos):
        if len(toks) != width:
            raise RecordError(f"{path}: line {k}: expected {width} columns, found {len(toks)} (truncated or malformed row)")
    if width > 2:
        raise RecordError(f"{path}: expected 1 or 2 columns, found {width}")
    flat = [t for toks in rows for t in toks]
    vals = _floats(flat, path, lambda i: linenos[i // width]).reshape(-1, width)
    factor = _unit_factor(units, path)
    if width == 2:
        if dt is not None:
            raise RecordError(f"{path}: file has a time column; do not also give dt")
        step = _check_uniform(vals[:, 0], path)
        acc = vals[:, 1]
    else:
        if dt is None:
            raise RecordError(f"{path}: one-column file needs a time step (dt)")
        if not (np.isfinite(dt) and dt > 0):
            raise RecordError(f"{path}: time step must be positive, got {dt}")
        step = float(dt)
        acc = vals[:, 0]
    if acc.size < 2:
        raise RecordError(f"{path}: a record needs at least 2 samples")
    return acc * factor, step


def _load_at2(path: Path, text: str, units: str | None):
    lines = text.splitlines()
    if len(lines) < 4:
        raise RecordError(f"{path}: AT2 header needs 4 lines, file has {len(lines)}")
    m = re.search(r"NPTS\s*=\s*([0-9]+)\s*,?\s*DT\s*=\s*([0-9.eE+-]+)", lines[3], re.IGNORECASE)
    if not m:
        raise RecordError(f"{path}: line 4: AT2 header must read 'NPTS= N, DT= dt SEC', got {lines[3].strip()!r}")
    npts = int(m.group(1))
    try:
        dt = float(m.group(2))
    except ValueError:
        raise RecordError(f"{path}: line 4: DT {m.group(2)!r} is not a number") from None
    if not (np.isfinite(dt) and dt > 0):
        raise RecordError(f"{path}: line 4: DT must be positive, got {dt}")
    if units is None:
        u = lines[2].upper()
        if "UNITS OF G" in u:
            units = "g"
        elif "CM/S" in u or "GAL" in u:
            units = "cm/s2"
        elif "M/S" in u:
            units = "m/s2"
        else:
            raise RecordError(f"{path}: line 3: unknown units in {lines[2].strip()!r}; pass units=")
    factor = _unit_factor(units, path)
    toks, where = [], []
    for k, line in enumerate(lines[4:], start=5):
        for t in _split(line):
            toks.append(t)
            where.append(k)
    vals = _floats(toks, path, lambda i: where[i])
    if vals.size != npts:
        raise RecordError(f"{path}: AT2 header says NPTS={npts} but the file holds {vals.size} values")
    if vals.size < 2:
        raise RecordError(f"{path}: a record needs at least 2 samples")
    return vals * factor, dt, units, {"header": [ln.strip() for ln in lines[:4]]}


def load_record(path: str | Path, *, fmt: str | None = None, units: str | None = None,
                dt: float | None = None, name: str | None = None) -> GroundMotion:
    """Load a ground-acceleration record.

    Parameters
    ----------
    path : str or Path
        The file.
    fmt : {"csv", "at2", "txt"}, optional
        Format; guessed from the extension (``.at2`` -> at2, ``.csv`` -> csv, else txt).
    units : str, optional
        Units of the acceleration values: ``g``, ``m/s2`` or ``cm/s2``. Default ``g`` for csv/txt;
        for AT2, read from the header's third line.
    dt : float, optional
        Time step in s, required for a one-column text file.
    name : str, optional
        Name for the record (default: the file stem).

    Returns
    -------
    GroundMotion
        Acceleration in m/s^2.

    Raises
    ------
    RecordError
        One line naming the file and the problem.
    """
    path = Path(path)
    if fmt is None:
        ext = path.suffix.lower()
        fmt = {".at2": "at2", ".csv": "csv"}.get(ext, "txt")
    fmt = fmt.lower()
    if fmt not in ("csv", "at2", "txt"):
        raise RecordError(f"{path}: unknown record format {fmt!r}; use csv, at2 or txt")
    if units is not None:
        _unit_factor(units, path)
    text = _read_text(path)
    meta: dict = {}
    if fmt == "at2":
        acc, step, units_in, meta = _load_at2(path, text, units)
    else:
        units_in = units or "g"
        acc, step = _load_columns(path, text, units_in, dt, skip_header=True)
    if not np.any(acc):
        raise RecordError(f"{path}: the record has no motion (every acceleration value is 0)")
    return GroundMotion(acc, step, name or path.stem, str(path), units_in, _sha(path), meta)
