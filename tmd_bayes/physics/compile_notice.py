"""Say so when the numba kernels compile.

The compiled kernels (:mod:`tmd_bayes.physics._kernels`, :mod:`tmd_bayes.inference._grad_kernels`) are
compiled by numba the first time they run after a fresh clone (or after their source changed) — 10-20 s on
two cores — and cached on disk beside their source (``tmd_bayes/physics/__pycache__``,
``tmd_bayes/inference/__pycache__``; ``cache=True``), so later runs load them in well under a second.
:func:`compiling` wraps that first use: if it uses more than :data:`NOTICE_AFTER` CPU seconds, one line goes to
stderr while it runs (``compiling the numba kernels (once) ...``) and one with the time when it is done, so a
first run never sits silent. A warm cache prints nothing.
"""

from __future__ import annotations

import sys
import threading
import time
from contextlib import contextmanager

__all__ = ["NOTICE_AFTER", "CACHE_DIRS", "compiling"]

#: CPU seconds after which the notice is printed (loading the cached kernels takes a few tenths)
NOTICE_AFTER = 1.0
#: where numba keeps the compiled kernels (relative to the repository)
CACHE_DIRS = ("tmd_bayes/physics/__pycache__", "tmd_bayes/inference/__pycache__")

_started: set[str] = set()


@contextmanager
def compiling(what: str = "the numba kernels", *, key: str | None = None, stream=None, after: float | None = None):
    """Run the block; if it uses more than ``after`` CPU seconds (default :data:`NOTICE_AFTER`), print to
    ``stream`` (default stderr) that ``what`` compile, once per ``key`` (default ``what``) and process."""
    key = key or what
    if key in _started:
        yield
        return
    _started.add(key)
    out = stream if stream is not None else sys.stderr
    wait = NOTICE_AFTER if after is None else after
    done = threading.Event()
    said: list[float] = []
    t0, c0 = time.perf_counter(), time.process_time()

    def watch():
        # CPU seconds, not wall seconds: on a loaded machine loading the cache can take a while but little CPU
        while not done.wait(0.1):
            if time.process_time() - c0 >= wait:
                break
        else:
            return
        said.append(time.perf_counter())
        print(f"tmd-bayes: compiling {what} (once; numba caches them in {' and '.join(CACHE_DIRS)}) ...",
              file=out, flush=True)

    watcher = threading.Thread(target=watch, name="tmd-bayes-compile-notice", daemon=True)
    watcher.start()
    try:
        yield
    finally:
        done.set()
        watcher.join()
        if said:
            print(f"tmd-bayes: {what} ready in {time.perf_counter() - t0:.1f} s; later runs load them from the "
                  f"cache", file=out, flush=True)
