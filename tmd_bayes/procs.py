"""Processes: workers that end with their parent, and writes that a signal cannot cut in half.

:func:`die_with_parent` is called first thing in every worker process (the pool initializers of
:mod:`tmd_bayes.inference.checkpoint` and :mod:`tmd_bayes.inference.mh`, PyMC's workers through
:func:`parent_bound_context`; use it for any new pool): on Linux
the kernel sends the worker SIGKILL when its parent dies (``prctl(PR_SET_PDEATHSIG)``), whatever killed
the parent (``kill -9`` included); elsewhere a daemon thread polls ``os.getppid()`` twice a second.

:func:`signals_deferred` holds SIGINT, SIGTERM and SIGHUP back while a file is being written, so a
Ctrl-C never lands inside HDF5 or a half-done rename; the signal is handled as usual when the block ends.

:func:`per_process` keeps an object's threads, pools and locks per process: a forked child makes its own
instead of using its parent's (whose threads do not exist in the child, and whose locks may be held).

:func:`single_threaded_linalg` caps every BLAS / OpenMP thread pool of the process at one thread
(threadpoolctl), whatever the environment says, and sets the thread variables for the processes it starts.
It is called once per process wherever a likelihood or a gradient is evaluated (the likelihoods call it, so
a forked or spawned worker applies it at its first evaluation), in every worker the package starts (the MH
and checkpoint pools' initializers, PyMC's chain processes through :func:`parent_bound_context`, Dask workers
through their tasks) and by the command line. Several chains, suite threads or Dask workers on two cores
then never run BLAS pools of their own on top of each other: with OpenBLAS's default threads, two PyMC
chain processes under load spent 30 ms a gradient instead of 0.9 ms.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time

__all__ = ["cpu_seconds", "die_with_parent", "parent_bound_context", "signals_deferred", "per_process", "STOP_SIGNALS",
           "single_threaded_linalg", "LINALG_THREAD_ENV"]

#: environment variables that size the thread pools of BLAS / OpenMP libraries when they load (set to 1 by
#: :func:`single_threaded_linalg`, so that a library loaded later, or a process started later, starts single-threaded)
LINALG_THREAD_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS",
                     "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")

_SINGLE_THREADED_PID: int | None = None  # the process in which single_threaded_linalg last took effect

#: the signals that stop a run cleanly (a checkpoint is written): Ctrl-C, kill, a closed terminal
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM) + ((signal.SIGHUP,) if hasattr(signal, "SIGHUP") else ())

_PR_SET_PDEATHSIG = 1


def _prctl_pdeathsig(sig: int) -> bool:
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0) == 0
    except (OSError, AttributeError):  # pragma: no cover - no libc prctl
        return False


def _watch_parent(parent_pid: int, interval: float) -> None:
    while True:
        if os.getppid() != parent_pid:
            os._exit(1)
        time.sleep(interval)


def die_with_parent(parent_pid: int | None = None, *, interval: float = 0.5) -> str:
    """Make this (worker) process end when its parent ends; returns the mechanism used.

    Parameters
    ----------
    parent_pid : int, optional
        The parent's pid as the parent saw it (pass ``os.getpid()`` from the parent in the pool's
        ``initargs``); default ``os.getppid()`` now. If the parent is already gone the worker exits at once.
    interval : float
        Polling interval of the fallback watchdog thread, s.
    """
    ppid = os.getppid() if parent_pid is None else int(parent_pid)
    if _prctl_pdeathsig(signal.SIGKILL):
        if os.getppid() != ppid:  # the parent died before the prctl took effect
            os._exit(1)
        return "prctl"
    if os.getppid() != ppid:
        os._exit(1)
    threading.Thread(target=_watch_parent, args=(ppid, interval), daemon=True, name="die-with-parent").start()
    return "watchdog"


def cpu_seconds() -> float:
    """CPU seconds (user + system) of this process and of its finished, waited-for children (MH's and PyMC's
    worker processes): what a timing beside the wall time should report."""
    import resource

    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def single_threaded_linalg() -> bool:
    """Run every linear-algebra thread pool of this process with one thread (once per process; cheap after).

    Sets :data:`LINALG_THREAD_ENV` to ``"1"`` (libraries loaded later, and the processes this one starts, read
    them) and limits the pools of the libraries already loaded — numpy's and scipy's OpenBLAS (scipy.linalg is
    imported first so that its copy is loaded), MKL, OpenMP — with ``threadpoolctl.threadpool_limits(1)``,
    which stays in force for the rest of the process. Returns True when it acted, False when this process was
    already done (a forked child acts again: its pid differs).

    The package's likelihoods call it on every evaluation (a comparison of pids after the first call), so it
    holds in any process that evaluates one — the Python API's included, where it changes the BLAS threads of
    the calling program too (a likelihood evaluation is cheaper single-threaded: the matrices are small).
    """
    global _SINGLE_THREADED_PID
    pid = os.getpid()
    if _SINGLE_THREADED_PID == pid:
        return False
    for name in LINALG_THREAD_ENV:
        os.environ[name] = "1"
    import scipy.linalg  # noqa: F401  (loads scipy's own OpenBLAS, so that it is limited too)
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1)
    _SINGLE_THREADED_PID = pid
    return True


def per_process(obj, name: str, make):
    """``make()``, made once per process and kept in ``obj.__dict__[name]`` as (pid, value) (frozen dataclasses
    too); a forked child makes its own. Drop ``name`` when pickling ``obj``."""
    pid = os.getpid()
    cached = obj.__dict__.get(name)
    if cached is None or cached[0] != pid:
        cached = (pid, make())
        object.__setattr__(obj, name, cached)
    return cached[1]


def parent_bound_context(method: str | None = None, env: dict | None = None):
    """A ``multiprocessing`` context whose processes call :func:`die_with_parent` and
    :func:`single_threaded_linalg` before their target runs.

    For libraries that start their own worker processes and take a context (PyMC's ``pm.sample(mp_ctx=...)``
    and ``pm.sample_smc(mp_ctx=...)``): their workers then end with the run, ``kill -9`` included. ``env``
    (names to strings) is set in each worker's environment before its target runs.
    """
    import multiprocessing as mp

    base = mp.get_context(method)
    extra = {str(k): str(v) for k, v in (env or {}).items()}

    class ParentBoundProcess(base.Process):
        def start(self):
            self._tmd_parent = os.getpid()
            super().start()

        def run(self):
            die_with_parent(getattr(self, "_tmd_parent", None))
            os.environ.update(extra)
            single_threaded_linalg()
            super().run()

    ctx = type(base)()
    ctx.Process = ParentBoundProcess
    return ctx


@contextlib.contextmanager
def signals_deferred(signals=STOP_SIGNALS):
    """Hold ``signals`` back for the duration of the block (main thread only; elsewhere a no-op).

    A signal that arrives meanwhile is recorded and, when the block ends, handed to the handler that was
    installed before (``KeyboardInterrupt`` for Ctrl-C, the stop event of a sampling run, or the default
    action), so the code inside (writing a file) always runs to its end or to its own exception. Done with
    Python-level handlers, not the thread's signal mask: a process-directed signal may be delivered to any
    thread, and Python runs its handler in the main thread wherever that thread is.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []

    def hold(signum, frame):
        pending.append(signum)

    old = {}
    try:
        for s in signals:
            old[s] = signal.signal(s, hold)
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        for s in dict.fromkeys(pending):  # each signal once, in the order they came
            h = old.get(s)
            if callable(h):
                h(s, None)
            elif h == signal.SIG_DFL:
                os.kill(os.getpid(), s)
