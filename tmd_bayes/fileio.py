"""Inputs and outputs, safely: one rule for every command.

Inputs
------
:func:`check_input_file` refuses what is not a regular file (a FIFO would hang the reader, ``/dev/zero``
never ends, a folder is not a file) and files larger than a bound; :func:`read_input_text` decodes text
inputs (UTF-8 with or without a byte-order mark, UTF-16 with a BOM, else Latin-1 for files without NUL
bytes).

Outputs
-------
:func:`check_output_path` is called once per output, before any work. It refuses, in one line that
names both paths, an output that

* is an input of the same command (the model, its record, the run file being read or resumed; a report
  folder that holds an input),
* exists and is not this program's own output of the same kind (:class:`OutputKind`: a run file replaces
  only a finished run file; a CSV only a CSV with the same header; a report folder only a folder marked
  with :data:`REPORT_MARKER`; a PNG only a PNG we drew; an empty folder may become a report folder),
* is being written by another tmd-bayes process: inside :func:`output_session` (the CLI opens one per
  command) every output is locked with ``fcntl.flock`` on ``.NAME.lock`` beside it, held until the
  command ends; a second writer is refused at once.

Once the lock is held, stale temporaries of ours for that output (``.NAME.<pid>-<random>.tmp`` left by
a killed run) are removed.

:func:`atomic_path`, :func:`write_bytes_atomic` and :func:`atomic_dir` write to a temporary beside the
target, ``fsync`` it and rename it onto the target. A full disk or an I/O error becomes
:class:`OutputError` ("no space left writing RUN.nc"), the temporary is removed and the previous file
stays intact. netCDF/HDF5 is never written to disk directly (a failed HDF5 close on a full disk leaves
the library in a state that segfaults at exit): :func:`tmd_bayes.inference.runfile.netcdf_bytes` builds
the file in memory and :func:`write_bytes_atomic` writes its bytes.

Memory
------
:func:`require_memory` turns a size option into a refusal before the work starts when its estimated
memory exceeds the machine's ("--bins 100000 needs 8.0 PB of memory; this machine has 23 GB").
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import shutil
import stat
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

from tmd_bayes.errors import OutputError, UsageError, UserError, WorkError

__all__ = ["atomic_path", "atomic_dir", "write_bytes_atomic", "check_output_path", "check_output_dir",
           "check_input_file", "read_input_text", "output_session", "release_outputs", "OutputKind", "RUN",
           "PNG", "HTML", "REPORT", "ANY", "csv_kind", "netcdf_kind", "npz_kind", "REPORT_MARKER", "require_memory",
           "format_bytes", "memory_limit", "require_time", "time_limit", "format_seconds", "describe_os_error", "remove_stale_temporaries", "same_file", "same_target",
           "decode_text"]

#: the file that marks a folder as a report written by tmd-bayes (written by :func:`atomic_dir`)
REPORT_MARKER = ".tmd-bayes-report"

_WRITE_ERRNOS = {errno.ENOSPC: "no space left", errno.EDQUOT: "disk quota exceeded", errno.EIO: "input/output error",
                 errno.EFBIG: "file too large", errno.EROFS: "read-only file system"}


def describe_os_error(e: OSError) -> str:
    """Plain words for an OSError ("no space left", "permission denied", ...)."""
    if e.errno in _WRITE_ERRNOS:
        return _WRITE_ERRNOS[e.errno]
    return (e.strerror or str(e) or type(e).__name__).lower()


def _write_failure(e: BaseException, target: Path) -> OutputError | None:
    """An OutputError for a failed write of ``target`` (any errno of the write family), else None."""
    if isinstance(e, OSError) and e.errno in _WRITE_ERRNOS:
        return OutputError(f"{describe_os_error(e)} writing {target}")
    if isinstance(e, OSError) and "errno = 28" in str(e):  # h5py folds the errno into its message
        return OutputError(f"no space left writing {target}")
    return None


# ----------------------------------------------------------------------------------------------- memory

_UNITS = ("B", "kB", "MB", "GB", "TB", "PB", "EB", "ZB", "YB")


def format_bytes(n: float) -> str:
    """``8e15`` -> ``"8.0 PB"`` (powers of 1000)."""
    n = float(n)
    for u in _UNITS:
        if abs(n) < 1000 or u == _UNITS[-1]:
            return f"{n:.0f} {u}" if u == "B" else f"{n:.1f} {u}"
        n /= 1000
    return f"{n:.1f} {_UNITS[-1]}"  # pragma: no cover


def memory_limit() -> int:
    """Bytes a run may use: the machine's physical memory, or the address-space limit if lower."""
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # pragma: no cover - not POSIX
        total = 8 * 1024 ** 3
    try:
        import resource

        soft, _ = resource.getrlimit(resource.RLIMIT_AS)
        if soft not in (resource.RLIM_INFINITY, -1) and soft > 0:
            total = min(total, soft)
    except (ImportError, ValueError, OSError):  # pragma: no cover
        pass
    return int(total)


def require_memory(nbytes: float, what: str, *, error: type[UserError] = UsageError) -> None:
    """Refuse (``error``: one line) when ``nbytes`` exceeds :func:`memory_limit`.

    ``what`` names the option or field ("--bins 100000"); the message reads
    ``--bins 100000 needs 8.0 PB of memory; this machine has 23.6 GB``.
    """
    limit = memory_limit()
    if not nbytes <= limit:  # also refuses NaN
        raise error(f"{what} needs {format_bytes(nbytes)} of memory; this machine has {format_bytes(limit)}")


#: the environment variable that sets :func:`time_limit` (seconds)
TIME_LIMIT_ENV = "TMD_BAYES_TIME_LIMIT_S"
#: default bound on one command's estimated work, s
DEFAULT_TIME_LIMIT_S = 600.0


def format_seconds(s: float) -> str:
    """``5400`` -> ``"1.5 h"``; ``3e9`` -> ``"95 years"``."""
    s = float(s)
    if not s < 1e300:
        return "forever"
    for unit, size in (("years", 365.25 * 86400), ("days", 86400), ("h", 3600), ("min", 60)):
        if s >= size:
            v = s / size
            return f"{v:.3g} {unit}" if v < 1e4 else f"{v:.1e} {unit}"
    return f"{s:.3g} s"


def time_limit() -> float:
    """Seconds one command's estimated work may take: ``$TMD_BAYES_TIME_LIMIT_S``, else 600 (10 min)."""
    raw = os.environ.get(TIME_LIMIT_ENV, "")
    try:
        v = float(raw)
    except ValueError:
        return DEFAULT_TIME_LIMIT_S
    return v if v > 0 else DEFAULT_TIME_LIMIT_S


def require_time(seconds: float, what: str, *, error: type[UserError] = WorkError) -> None:
    """Refuse (``error``: one line) work whose estimated run time exceeds :func:`time_limit`.

    ``what`` names the option or field and the work ("--substeps 1000000000: 3 cases of newmark, ...");
    the message reads ``WHAT would take about 95 years (estimated); the limit is 10 min (set
    TMD_BAYES_TIME_LIMIT_S to change it)``.
    """
    limit = time_limit()
    if not seconds <= limit:  # also refuses NaN
        raise error(f"{what} would take about {format_seconds(seconds)} (estimated before starting); the limit is "
                    f"{format_seconds(limit)} (set {TIME_LIMIT_ENV} to change it)")


# ----------------------------------------------------------------------------------------------- inputs

def _kind_of_mode(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def check_input_file(path: str | Path, what: str = "file", *, max_bytes: int | None = None,
                     error: type[UserError] = UserError) -> Path:
    """``path`` if it is a regular file (symlinks followed) no larger than ``max_bytes``; else ``error``.

    Checked with ``stat`` before anything opens it, so a FIFO or a device never blocks the reader.
    """
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise error(f"{p}: no such file") from None
    except OSError as e:
        raise error(f"{p}: cannot read ({describe_os_error(e)})") from None
    if not stat.S_ISREG(st.st_mode):
        raise error(f"{p}: is {_kind_of_mode(st.st_mode)}, not a {what}")
    if max_bytes is not None and st.st_size > max_bytes:
        raise error(f"{p}: {format_bytes(st.st_size)} is too large for a {what} (at most {format_bytes(max_bytes)})")
    return p


def decode_text(raw: bytes) -> str | None:
    """Text of ``raw``: BOM-aware UTF-8/UTF-16, else UTF-8, else Latin-1 when it has no NUL byte; None for
    binary data."""
    boms = ((b"\xef\xbb\xbf", "utf-8"), (b"\xff\xfe", "utf-16-le"), (b"\xfe\xff", "utf-16-be"))
    for bom, enc in boms:
        if raw.startswith(bom):
            try:
                return raw[len(bom):].decode(enc)
            except UnicodeDecodeError:
                return None
    if b"\x00" in raw:
        return None
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        pass
    text = raw.decode("latin-1")
    printable = sum(ch.isprintable() or ch in "\r\n\t\f" for ch in text)
    return text if printable >= 0.95 * len(text) else None


def read_input_text(path: str | Path, what: str = "file", *, max_bytes: int = 256 * 1024 ** 2,
                    error: type[UserError] = UserError) -> str:
    """The decoded text of a regular file (see :func:`decode_text`); ``error`` for binary data."""
    p = check_input_file(path, what, max_bytes=max_bytes, error=error)
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise error(f"{p}: cannot read ({describe_os_error(e)})") from None
    text = decode_text(raw)
    if text is None:
        raise error(f"{p}: not a text file")
    return text


# ----------------------------------------------------------------------------------------------- kinds

@dataclass(frozen=True)
class OutputKind:
    """What an output is, and how to tell an existing file of ours of that kind.

    ``refusal(path)`` returns None when the existing ``path`` may be replaced, else the reason (the text
    after ``--out PATH:``).
    """

    name: str
    description: str
    refusal: Callable[[Path], str | None]
    folder: bool = False


def _head(path: Path, n: int = 4096) -> bytes:
    try:
        with open(path, "rb") as fh:
            return fh.read(n)
    except OSError:
        return b""


def _hdf5_attrs(path: Path) -> dict | None:
    """Root and posterior-group attributes of an HDF5 file (None when it cannot be read)."""
    if not _head(path, 8).startswith(b"\x89HDF"):
        return None
    try:
        import h5py

        with h5py.File(str(path), "r") as f:
            attrs = {k: f.attrs[k] for k in f.attrs}
            for g in ("posterior",):
                if g in f:
                    attrs.update({k: f[g].attrs[k] for k in f[g].attrs})
            attrs["__groups__"] = set(f.keys())
            return attrs
    except Exception:  # noqa: BLE001 - unreadable: not ours
        return None


def _attr_str(v) -> str:
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    return str(v)


def _run_refusal(path: Path) -> str | None:
    a = _hdf5_attrs(path)
    if a is None or "posterior" not in a["__groups__"] or not ({"tmd_bayes_version", "model_toml"} & set(a)):
        return "exists and is not a tmd-bayes run file; not replacing it (remove it or choose another name)"
    if "checkpoint" in a["__groups__"] or _attr_str(a.get("complete", 1)) in ("0", "False"):
        return (f"holds an interrupted run; continue it with --resume {path}, or remove the file to start over")
    return None


def netcdf_kind(name: str, attr: str, value: str | None = None) -> OutputKind:
    """A netCDF file of ours: its root (or posterior) attribute ``attr`` is present (and equals ``value``)."""

    def refusal(path: Path) -> str | None:
        a = _hdf5_attrs(path)
        if a is None or attr not in a or (value is not None and _attr_str(a[attr]) != value):
            return f"exists and is not a tmd-bayes {name} file; not replacing it (remove it or choose another name)"
        return None

    return OutputKind(name, f"a tmd-bayes {name} file", refusal)


def npz_kind(name: str, keys: tuple[str, ...]) -> OutputKind:
    """A ``.npz`` of ours: a zip holding every array of ``keys``."""

    def refusal(path: Path) -> str | None:
        import zipfile

        try:
            with zipfile.ZipFile(path) as z:
                if {f"{k}.npy" for k in keys} <= set(z.namelist()):
                    return None
        except (OSError, zipfile.BadZipFile):
            pass
        return f"exists and is not a tmd-bayes {name} file; not replacing it (remove it or choose another name)"

    return OutputKind(name, f"a tmd-bayes {name} file", refusal)


def csv_kind(name: str, header: str) -> OutputKind:
    """A CSV of ours: its first line starts with ``header`` (the command's own column names)."""

    def refusal(path: Path) -> str | None:
        first = _head(path, 64 * 1024).split(b"\n", 1)[0].rstrip(b"\r")
        if first.decode("utf-8", "replace").startswith(header):
            return None
        return (f"exists and is not a tmd-bayes {name} CSV (its first line is not {header!r}...); not replacing "
                f"it (remove it or choose another name)")

    return OutputKind(name, f"a tmd-bayes {name} CSV", refusal)


def _png_refusal(path: Path) -> str | None:
    head = _head(path, 64 * 1024)
    if head.startswith(b"\x89PNG\r\n\x1a\n") and (b"tmd-bayes" in head or b"Matplotlib" in head):
        return None
    return "exists and is not a figure drawn by tmd-bayes; not replacing it (remove it or choose another name)"


def _html_refusal(path: Path) -> str | None:
    head = _head(path, 8192)
    if b'<meta name="generator" content="tmd-bayes">' in head or b"<title>tmd-bayes" in head:
        return None
    return "exists and is not a page written by tmd-bayes; not replacing it (remove it or choose another name)"


def _report_refusal(path: Path) -> str | None:
    if not path.is_dir():
        return "exists and is not a folder"
    if (path / REPORT_MARKER).is_file():
        return None
    try:
        empty = not any(path.iterdir())
    except OSError as e:
        return f"cannot be read ({describe_os_error(e)})"
    if empty:
        return None
    return (f"is a folder that does not hold a tmd-bayes report (no {REPORT_MARKER} in it); not replacing it "
            f"(remove it or choose another name)")


def _any_refusal(path: Path) -> str | None:
    return "exists; not replacing it (remove it or choose another name)"


#: a finished run file (``tmd-bayes sample --out``)
RUN = OutputKind("run", "a finished tmd-bayes run file", _run_refusal)
#: a figure saved by a command (PNG written through matplotlib)
PNG = OutputKind("png", "a figure drawn by tmd-bayes", _png_refusal)
#: an HTML page written by :class:`tmd_bayes.report.html.Page` (``<meta name="generator" content="tmd-bayes">``)
HTML = OutputKind("html", "a page written by tmd-bayes", _html_refusal)
#: a report folder (index.html + files), marked with :data:`REPORT_MARKER`
REPORT = OutputKind("report", "a tmd-bayes report folder", _report_refusal, folder=True)
#: anything else: an existing file is never replaced
ANY = OutputKind("file", "a new file", _any_refusal)


def _kind_from_suffix(p: Path) -> OutputKind:
    suf = p.suffix.lower()
    if suf == ".nc":
        return RUN
    if suf == ".png":
        return PNG
    return ANY


# ----------------------------------------------------------------------------------------------- locks


class _Session:
    def __init__(self):
        self.locks: dict[str, tuple[int, Path]] = {}   # resolved target -> (fd, lock path)


_SESSION: _Session | None = None


@contextlib.contextmanager
def output_session():
    """Within it, :func:`check_output_path` locks each output until the block ends (the CLI opens one per
    command). Outside one, outputs are checked but not locked."""
    global _SESSION
    outer = _SESSION
    _SESSION = _Session() if outer is None else outer
    try:
        yield _SESSION
    finally:
        if outer is None:
            release_outputs()
            _SESSION = None


def release_outputs() -> None:
    """Release every output lock of the current session and remove the lock files."""
    if _SESSION is None:
        return
    for fd, lock in list(_SESSION.locks.values()):
        with contextlib.suppress(OSError):
            os.unlink(lock)
        with contextlib.suppress(OSError):
            os.close(fd)  # closing the descriptor drops the flock
    _SESSION.locks.clear()


def _lock_path(target: Path) -> Path:
    return target.parent / f".{target.name}.lock"


def _acquire(target: Path, option: str) -> None:
    import fcntl

    key = str(target.resolve())
    if key in _SESSION.locks:
        return
    lock = _lock_path(target)
    for _ in range(20):
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as e:
            where = lock.parent
            if not where.is_dir():
                raise UsageError(f"{option} {target}: the folder it would be written in, {where}, does not exist") \
                    from None
            raise UsageError(f"{option} {target}: the folder it would be written in, {where}, is not writable "
                             f"(cannot create the lock file {lock.name} there: {describe_os_error(e)}); choose an "
                             f"output in a folder you can write to") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            pid = ""
            with contextlib.suppress(OSError):
                pid = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
            os.close(fd)
            who = f" (pid {pid})" if pid.isdigit() else ""
            raise UsageError(f"{option} {target}: another tmd-bayes process{who} is writing it (lock {lock}); "
                             f"wait for it to finish or choose another name") from None
        try:  # the lock file may have been removed and re-created by a writer that just finished
            same = os.fstat(fd).st_ino == os.stat(lock).st_ino
        except FileNotFoundError:
            same = False
        if same:
            with contextlib.suppress(OSError):  # the pid is for the message only (a full disk may refuse it)
                os.ftruncate(fd, 0)
                os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
            _SESSION.locks[key] = (fd, lock)
            return
        os.close(fd)
    raise UsageError(f"{option} {target}: cannot lock it (lock {lock} keeps changing)")  # pragma: no cover


# ----------------------------------------------------------------------------------------------- temporaries


def _temp_prefix(target: Path) -> str:
    return f".{target.name}.{os.getpid()}-"


def _stale_patterns(target: Path) -> list[re.Pattern]:
    n = re.escape(target.name)
    return [re.compile(rf"^\.{n}\.\d+-[A-Za-z0-9_]{{8}}\.tmp$"),   # this version's temporaries
            re.compile(rf"^\.{n}\.[A-Za-z0-9_]{{8}}\.tmp$"),        # earlier versions' (mkstemp) temporaries
            re.compile(rf"^\.{n}\.old\.\d+$")]                      # a report folder moved aside


def remove_stale_temporaries(target: str | Path) -> list[Path]:
    """Remove the temporaries of ours left beside ``target`` by a run that was killed; returns them.

    Only called while the output's lock is held, so no live writer owns them.
    """
    target = Path(target)
    parent = target.parent if str(target.parent) else Path(".")
    pats = _stale_patterns(target)
    removed = []
    try:
        entries = list(os.scandir(parent))
    except OSError:
        return removed
    for e in entries:
        if any(p.match(e.name) for p in pats):
            path = Path(e.path)
            try:
                if e.is_dir(follow_symlinks=False):
                    shutil.rmtree(path)
                else:
                    os.unlink(path)
                removed.append(path)
            except OSError:
                pass
    return removed


# ----------------------------------------------------------------------------------------------- the rule


def same_file(a: str | Path, b: str | Path) -> bool:
    """True when ``a`` and ``b`` are the same file (same inode, or the same resolved path)."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        try:
            return Path(a).resolve() == Path(b).resolve()
        except OSError:  # pragma: no cover
            return False


def same_target(a: str | Path, b: str | Path) -> bool:
    """True when two output paths name the same file (existing or not)."""
    try:
        return Path(a).resolve() == Path(b).resolve() or (os.path.lexists(a) and same_file(a, b))
    except OSError:  # pragma: no cover
        return False


def _inside(inner: Path, folder: Path) -> bool:
    try:
        inner.resolve().relative_to(folder.resolve())
        return True
    except (ValueError, OSError):
        return False


def _clean_inputs(inputs: Iterable) -> list[Path]:
    return [Path(i) for i in inputs if i is not None and str(i) != ""]


def check_output_path(path: str | Path, option: str = "--out", *, kind: OutputKind | None = None,
                      inputs: Iterable = (), continues: str | Path | None = None) -> Path:
    """Check (before any work) that ``path`` may be written, and lock it inside an :func:`output_session`.

    Parameters
    ----------
    path : path
        The output file (or folder, for a ``folder`` kind).
    option : str
        How the user named it (``--out``, ``--plot``), for the messages.
    kind : OutputKind, optional
        What is written (default from the suffix: ``.nc`` a run file, ``.png`` a figure, else a file that
        must not exist yet).
    inputs : paths
        The command's inputs (model file, record file, run file being read); the output must be none of
        them and, for a folder, hold none of them.
    continues : path, optional
        The run file being resumed: the one input the output may replace (with its own continuation).

    Raises
    ------
    UsageError
        One line naming the option, the path and, for a clash, the input.
    """
    p = Path(path)
    kind = kind or _kind_from_suffix(p)
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise UsageError(f"{option} {p}: folder {parent} does not exist")
    if not kind.folder and p.is_dir():
        raise UsageError(f"{option} {p}: is a folder; give a file name")
    if not os.access(parent, os.W_OK):
        raise UsageError(f"{option} {p}: folder {parent} is not writable")
    exists = os.path.lexists(p)
    if exists:
        try:
            mode = os.stat(p).st_mode
        except OSError:
            mode = 0
        if not (stat.S_ISREG(mode) or (kind.folder and stat.S_ISDIR(mode))):
            raise UsageError(f"{option} {p}: is {_kind_of_mode(mode)}; not writing there")
    cont = Path(continues) if continues is not None else None
    for inp in _clean_inputs(inputs):
        if cont is not None and same_file(inp, cont) and same_file(p, cont):
            continue
        if exists and same_file(p, inp):
            raise UsageError(f"{option} {p}: is the input {inp}; an output never replaces an input")
        if kind.folder and exists and _inside(inp, p):
            raise UsageError(f"{option} {p}: holds the input {inp}; an output never replaces an input")
    if _SESSION is not None:  # a running writer is named as such (its checkpoint would look "not ours" below)
        _acquire(p, option)
    if exists and not (cont is not None and same_file(p, cont)):
        why = kind.refusal(p)
        if why is not None:
            raise UsageError(f"{option} {p}: {why}")
    if _SESSION is not None:
        remove_stale_temporaries(p)
    return p


def check_output_dir(path: str | Path, option: str = "--out", *, inputs: Iterable = ()) -> Path:
    """:func:`check_output_path` for a report folder."""
    return check_output_path(path, option, kind=REPORT, inputs=inputs)


# ----------------------------------------------------------------------------------------------- writing


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _fsync_path(p: Path, directory: bool = False) -> None:
    fd = os.open(p, os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if directory else 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(p: Path) -> None:
    with contextlib.suppress(OSError):  # not every file system lets a folder be fsynced
        _fsync_path(p, directory=True)


@contextlib.contextmanager
def atomic_path(path: str | Path):
    """Yield a temporary path in the target's folder; on success fsync it and rename it onto ``path``.

    On an exception the temporary file is removed and ``path`` is left as it was; a full disk or an I/O
    error (also from the fsync or the rename) becomes :class:`OutputError` naming ``path``.
    """
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    try:
        fd, tmp = tempfile.mkstemp(prefix=_temp_prefix(path), suffix=".tmp", dir=parent)
    except OSError as e:
        err = _write_failure(e, path)
        if err is not None:
            raise err from None
        raise
    os.close(fd)
    os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; the finished file gets the usual permissions
    try:
        yield Path(tmp)
        _fsync_path(Path(tmp))
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        err = _write_failure(e, path)
        if err is not None:
            raise err from None
        raise
    _fsync_dir(parent)


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temporary, fsync, rename); see :func:`atomic_path`."""
    path = Path(path)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            view = memoryview(data)
            while view:
                n = fh.write(view)
                view = view[n:]
            fh.flush()
            os.fsync(fh.fileno())
    return path


@contextlib.contextmanager
def atomic_dir(target: str | Path, *, marker: str = "report"):
    """Yield a fresh temporary folder beside ``target``; on success it replaces ``target``.

    The folder gets :data:`REPORT_MARKER` (holding ``marker``) first, so a later run knows it may replace
    it. On an exception the temporary folder is removed and ``target`` is left as it was. An existing
    ``target`` is moved aside first and deleted only after the new folder is in place. A full disk or an
    I/O error becomes :class:`OutputError` naming ``target``.
    """
    target = Path(target)
    parent = target.parent if str(target.parent) else Path(".")
    tmp = None
    try:
        tmp = Path(tempfile.mkdtemp(prefix=_temp_prefix(target), suffix=".tmp", dir=parent))
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700
        (tmp / REPORT_MARKER).write_text(f"{marker}\n", encoding="utf-8")
    except OSError as e:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        err = _write_failure(e, target)
        if err is not None:
            raise err from None
        raise
    old = None
    try:
        yield tmp
        if not (tmp / REPORT_MARKER).is_file():  # the body may have cleared the folder
            (tmp / REPORT_MARKER).write_text(f"{marker}\n", encoding="utf-8")
        _fsync_dir(tmp)
        if target.exists():
            old = parent / f".{target.name}.old.{os.getpid()}"
            shutil.rmtree(old, ignore_errors=True)
            os.replace(target, old)
        os.replace(tmp, target)
    except BaseException as e:
        if old is not None and not target.exists():  # put the previous folder back
            with contextlib.suppress(OSError):
                os.replace(old, target)
            old = None
        shutil.rmtree(tmp, ignore_errors=True)
        err = _write_failure(e, target)
        if err is not None:
            raise err from None
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    _fsync_dir(parent)
