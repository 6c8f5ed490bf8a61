"""Output files written atomically: to a temporary file beside the target, then renamed."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

from .errors import UsageError

__all__ = ["atomic_path", "check_output_path"]


def check_output_path(path: str | Path, option: str = "--out") -> Path:
    """Fail early (before any work) when an output file cannot be written there."""
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise UsageError(f"{option} {p}: folder {parent} does not exist")
    if p.is_dir():
        raise UsageError(f"{option} {p}: is a folder; give a file name")
    if not os.access(parent, os.W_OK):
        raise UsageError(f"{option} {p}: folder {parent} is not writable")
    return p


@contextlib.contextmanager
def atomic_path(path: str | Path):
    """Yield a temporary path in the target's folder; on success rename it onto ``path``.

    On an exception the temporary file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent or ".")
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
