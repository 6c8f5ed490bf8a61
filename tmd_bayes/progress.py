"""Progress for long runs: a tqdm bar on a terminal, one plain line every few seconds elsewhere.

A run whose stderr is a file, a pipe or a batch system's log (``nohup``, ``sbatch``, CI) gets no tqdm bar (it would
fill the log with carriage returns) but must not stay silent for half an hour either: :class:`LineProgress` prints
``chain 0: 12,000 / 40,000 iterations (30 %), 1,900 it/s, ETA 15 s`` to stderr at most every
:data:`LINE_SECONDS` seconds (and once at the end).
"""

from __future__ import annotations

import os
import sys
import time

__all__ = ["LineProgress", "progress_mode", "make_bar", "LINE_SECONDS"]

#: seconds between two progress lines when stderr is not a terminal (env TMD_BAYES_PROGRESS_SECONDS overrides)
LINE_SECONDS = 5.0


def _interval() -> float:
    try:
        return max(0.0, float(os.environ.get("TMD_BAYES_PROGRESS_SECONDS", LINE_SECONDS)))
    except ValueError:
        return LINE_SECONDS


def _eta(seconds: float) -> str:
    if seconds != seconds or seconds == float("inf"):
        return "?"
    s = int(round(seconds))
    if s < 120:
        return f"{s} s"
    if s < 7200:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {(s % 3600) // 60:02d} min"


class LineProgress:
    """A progress counter that prints one line with rate and ETA at most every ``every`` seconds.

    Parameters
    ----------
    total : int
        Units of work (iterations).
    desc : str
        What is counted (``chain 0``).
    initial : int
        Units already done (a resumed chain).
    unit : str
    every : float, optional
        Seconds between lines (default :data:`LINE_SECONDS`, env ``TMD_BAYES_PROGRESS_SECONDS``).
    stream : file, optional
        Default ``sys.stderr``.
    clock : callable, optional
        Monotonic clock (tests pass a fake one).
    """

    def __init__(self, total: int, desc: str, *, initial: int = 0, unit: str = "iterations", every: float | None = None,
                 stream=None, clock=time.monotonic):
        self.total, self.desc, self.unit = int(total), desc, unit
        self.n = self.n0 = int(initial)
        self.every = _interval() if every is None else float(every)
        self.stream = stream
        self.clock = clock
        self.t0 = self.last = clock()
        self.lines = 0

    def line(self) -> str:
        """The current progress line."""
        dt = self.clock() - self.t0
        rate = (self.n - self.n0) / dt if dt > 0 else float("nan")
        left = (self.total - self.n) / rate if rate and rate == rate and rate > 0 else float("nan")
        pct = 100.0 * self.n / self.total if self.total else 100.0
        r = f"{rate:,.0f}/s" if rate == rate else "?/s"
        return (f"{self.desc}: {self.n:,} / {self.total:,} {self.unit} ({pct:.0f} %), {r}, "
                f"ETA {_eta(left) if self.n < self.total else '0 s'}")

    def _print(self):
        print(self.line(), file=self.stream or sys.stderr, flush=True)
        self.lines += 1

    def update(self, n: int = 1) -> None:
        self.n += int(n)
        now = self.clock()
        if now - self.last >= self.every and self.n < self.total:
            self.last = now
            self._print()

    def close(self) -> None:
        """The last line (only when at least one was printed: a short run says nothing)."""
        if self.lines:
            self._print()


def progress_mode(progress: bool) -> str | None:
    """``"tty"`` (tqdm bars), ``"line"`` (:class:`LineProgress`) or None (quiet) for a run asked to show progress."""
    if not progress:
        return None
    return "tty" if sys.stderr.isatty() else "line"


def make_bar(mode, total: int, desc: str, *, position: int = 0, initial: int = 0, leave: bool = True):
    """A tqdm bar, a :class:`LineProgress`, or None, for ``mode`` from :func:`progress_mode` (``True`` = "tty")."""
    if mode is True or mode == "tty":
        from tqdm import tqdm

        return tqdm(total=total, initial=initial, desc=desc, position=position, file=sys.stderr, leave=leave,
                    mininterval=0.5, unit="it")
    if mode == "line":
        return LineProgress(total, desc, initial=initial)
    return None
