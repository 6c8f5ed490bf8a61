"""``tmd-bayes`` command line: dispatches to the modules in :mod:`tmd_bayes.commands`.

Every command runs inside :func:`tmd_bayes.fileio.output_session` (its outputs are locked until it ends)
and behind one error mapping: a user error, an OSError, a MemoryError or an encoding error is one line on
stderr (``tmd-bayes CMD: error: ...``) and exit status 2; Ctrl-C is ``interrupted`` and 130, and a second
Ctrl-C during the shutdown is ignored. Standard output survives a closed pipe (``| head -1``: the rest
of the output is dropped, the command finishes and writes its files) and a terminal encoding without
σ or θ (``PYTHONIOENCODING=cp1252``: such characters are spelt out in ASCII).
"""

from __future__ import annotations

import argparse
import codecs
import contextlib
import importlib
import io
import os
import signal
import sys

from tmd_bayes._version import __version__
from tmd_bayes.commands import COMMANDS
from tmd_bayes.errors import USER_ERRORS
from tmd_bayes.fileio import describe_os_error, format_bytes, output_session
from tmd_bayes.procs import single_threaded_linalg

__all__ = ["main", "build_parser"]

#: characters of the output that some terminal encodings lack, and their ASCII spelling
ASCII_SPELLING = {"σ": "sigma", "θ": "theta", "·": ".", "µ": "u", "μ": "u", "²": "^2", "³": "^3", "≥": ">=",
                  "≤": "<=", "−": "-", "×": "x", "–": "-", "—": "-", "±": "+/-", "≈": "~", "→": "->", "Δ": "d",
                  "ω": "omega", "ζ": "zeta", "π": "pi", "√": "sqrt", "∞": "inf", "…": "...", "’": "'", "‘": "'",
                  "“": '"', "”": '"', "°": " deg", "⁻": "^-", "¹": "^1"}


def _ascii_spelling(err: UnicodeEncodeError):
    bad = err.object[err.start:err.end]
    return "".join(ASCII_SPELLING.get(ch, "?") for ch in bad), err.end


codecs.register_error("tmd_bayes_ascii", _ascii_spelling)


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line and exit status 2, like every other input error
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="tmd-bayes", description="Simulate a shear building with a tuned mass damper under an "
                     "earthquake record (RK4) and design the damper by Bayesian sampling.")
    parser.add_argument("--version", action="version", version=f"tmd-bayes {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMANDS:
        try:
            mod = importlib.import_module(f"tmd_bayes.commands.{name}")
        except ModuleNotFoundError as e:
            if e.name == f"tmd_bayes.commands.{name}":
                continue  # command not built yet
            raise
        mod.register(sub)
    return parser


class _PipeSafe(io.TextIOBase):
    """A text stream that stops writing, quietly, once its reader has gone (EPIPE)."""

    def __init__(self, stream):
        self._s = stream
        self.broken = False

    def _drop(self):
        self.broken = True
        with contextlib.suppress(OSError, ValueError, AttributeError):
            fd = os.open(os.devnull, os.O_WRONLY)
            os.dup2(fd, self._s.fileno())  # what is still buffered goes nowhere, at exit too
            os.close(fd)

    def write(self, text):
        if not self.broken:
            try:
                return self._s.write(text)
            except BrokenPipeError:
                self._drop()
        return len(text)

    def writelines(self, lines):
        for line in lines:
            self.write(line)

    def flush(self):
        if not self.broken:
            try:
                self._s.flush()
            except BrokenPipeError:
                self._drop()

    def isatty(self):
        return False if self.broken else self._s.isatty()

    def fileno(self):
        return self._s.fileno()

    @property
    def encoding(self):
        return getattr(self._s, "encoding", "utf-8")

    @property
    def errors(self):
        return getattr(self._s, "errors", "strict")

    def writable(self):
        return True

    def __getattr__(self, name):
        return getattr(self._s, name)


@contextlib.contextmanager
def _safe_streams():
    """stdout/stderr that spell out characters their encoding lacks and survive a closed pipe."""
    saved = sys.stdout, sys.stderr
    for s in saved:
        enc = (getattr(s, "encoding", None) or "utf-8").lower().replace("_", "-")
        if not enc.startswith("utf") and hasattr(s, "reconfigure"):
            with contextlib.suppress(Exception):
                s.reconfigure(errors="tmd_bayes_ascii")
    sys.stdout, sys.stderr = _PipeSafe(saved[0]), _PipeSafe(saved[1])
    try:
        yield
    finally:
        for w in (sys.stdout, sys.stderr):
            if isinstance(w, _PipeSafe):
                w.flush()
        sys.stdout, sys.stderr = saved


def _error_line(command: str, e: BaseException) -> str:
    if isinstance(e, USER_ERRORS):
        return str(e)
    if isinstance(e, MemoryError):
        size = f" ({format_bytes(e.args[0])})" if e.args and isinstance(e.args[0], (int, float)) else ""
        return f"out of memory{size}; use smaller sizes (iterations, bins, grid cells, floors)"
    if isinstance(e, OSError):
        where = " ".join(str(f) for f in (e.filename, e.filename2) if f)
        return f"{describe_os_error(e)}" + (f": {where}" if where else "")
    if isinstance(e, UnicodeError):
        return f"text encoding: {e}"
    return f"{type(e).__name__}: {e}"  # pragma: no cover


def _ignore_interrupts():
    for s in (signal.SIGINT, signal.SIGTERM) + ((signal.SIGHUP,) if hasattr(signal, "SIGHUP") else ()):
        with contextlib.suppress(ValueError, OSError):  # not the main thread
            signal.signal(s, signal.SIG_IGN)


def main(argv: list[str] | None = None) -> int:
    with _safe_streams():
        parser = build_parser()
        args = parser.parse_args(argv)
        args.argv = list(sys.argv[1:] if argv is None else argv)  # as typed (the gate's advice repeats it)
        if not getattr(args, "func", None):
            parser.print_help()
            return 2
        single_threaded_linalg()  # no BLAS pool of this process or of the workers it starts fights for the cores
        try:
            with output_session():
                return int(args.func(args) or 0)
        except KeyboardInterrupt:
            print(f"tmd-bayes {args.command}: interrupted", file=sys.stderr)
            return 130
        except (*USER_ERRORS, OSError, MemoryError, UnicodeError) as e:
            line = _error_line(args.command, e).replace("\r", " ").replace("\n", " ")  # one line, always
            print(f"tmd-bayes {args.command}: error: {line}", file=sys.stderr)
            return 2
        finally:
            if argv is None:  # a real process: no late Ctrl-C may interrupt its shutdown ("Exception ignored")
                _ignore_interrupts()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
