"""Dask distributed for the package: a client on an existing cluster or on a local one.

``dask_client(scheduler)`` connects to a running ``dask scheduler`` (``tcp://HOST:PORT``, started with
``dask scheduler`` and fed by ``dask worker`` processes); ``dask_client(None, workers=N)`` starts a
``LocalCluster`` of N worker processes on this machine (one thread each: every task is a sampler that
keeps one core busy). Either way the context manager yields ``(client, dashboard_link)``, the link None
when the scheduler serves no dashboard (it needs bokeh), and closes what it started. The client is not made
Dask's default scheduler: tasks go to it explicitly (``client.submit``), and xarray, which would otherwise guard
every netCDF write with a distributed lock, keeps its local locks.
"""

from __future__ import annotations

import contextlib
import logging
import os
import time

from tmd_bayes.errors import UsageError

__all__ = ["dask_client", "dashboard_link", "executing", "dask_mapper"]


def dashboard_link(client) -> str | None:
    """The scheduler's dashboard URL, or None when it serves none."""
    try:
        services = client.scheduler_info().get("services", {})
    except Exception:  # noqa: BLE001
        return None
    if "dashboard" not in services:
        return None
    try:  # without bokeh the scheduler's web server runs (health, metrics) but serves no dashboard
        if not client.run_on_scheduler(_has_bokeh):
            return None
    except Exception:  # noqa: BLE001
        return None
    try:
        return client.dashboard_link
    except Exception:  # noqa: BLE001
        return None


def executing(dask_scheduler=None) -> dict:
    """Run on the scheduler (``client.run_on_scheduler(executing)``): worker address -> keys of the tasks it
    is executing now (as of its last heartbeat; tasks queued on a worker are not counted)."""
    return {w: [str(ts.key) for ts in ws.executing] for w, ws in dask_scheduler.workers.items()}


def _has_bokeh() -> bool:
    import importlib.util

    return importlib.util.find_spec("bokeh") is not None


@contextlib.contextmanager
def dask_client(scheduler: str | None = None, *, workers: int | None = None, default_workers: int = 1,
                timeout: float = 20.0):
    """A ``distributed.Client`` on ``scheduler`` or on a new ``LocalCluster``; yields ``(client, link)``.

    Parameters
    ----------
    scheduler : str or None
        Address of a running scheduler (``tcp://127.0.0.1:8786``); None starts a LocalCluster.
    workers : int, optional
        LocalCluster worker processes (default min(default_workers, CPUs)); not allowed with ``scheduler``.
    timeout : float
        Seconds to wait for the scheduler.

    Raises
    ------
    UsageError
        ``--scheduler ADDRESS: cannot connect ...`` or a bad ``--workers``.
    """
    from distributed import Client

    if scheduler:
        if workers is not None:
            raise UsageError("--workers applies to the local cluster; an existing cluster has its own workers "
                             "(start more with `dask worker ADDRESS`)")
        try:
            client = Client(scheduler, timeout=timeout, set_as_default=False)
        except (OSError, TimeoutError, ValueError) as e:
            raise UsageError(f"--scheduler {scheduler}: cannot connect ({type(e).__name__}: {e})") from None
        try:
            _prepare(client)
            yield client, dashboard_link(client)
        finally:
            client.close()
        return
    from distributed import LocalCluster

    n = workers if workers is not None else max(1, min(int(default_workers), os.cpu_count() or 1))
    if n < 1:
        raise UsageError(f"--workers {n}: must be >= 1")
    from tmd_bayes.physics.fast import THREADS_ENV, available_cores
    from tmd_bayes.procs import LINALG_THREAD_ENV

    # each worker's record-suite evaluations get its share of the cores (workers x threads <= cores), and its
    # BLAS / OpenMP pools one thread (set again by single_threaded_linalg in every task)
    env = {THREADS_ENV: str(max(1, available_cores() // n)), **{k: "1" for k in LINALG_THREAD_ENV}}
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                           dashboard_address="127.0.0.1:0", silence_logs=logging.ERROR,
                           host="127.0.0.1", env=env)
    try:
        client = Client(cluster, set_as_default=False)
        try:
            _prepare(client)
            yield client, dashboard_link(client)
        finally:
            client.close()
    finally:
        cluster.close()


class SingleThreadedLinalg:
    """A Dask worker plugin: the worker's BLAS / OpenMP pools run one thread
    (:func:`tmd_bayes.procs.single_threaded_linalg`), set when the worker takes the plugin — on every worker
    of the cluster, those that join later included — before it runs any of the study's tasks."""

    name = "tmd-bayes-single-threaded-linalg"
    idempotent = True

    def setup(self, worker=None):
        from tmd_bayes.procs import single_threaded_linalg

        single_threaded_linalg()

    def teardown(self, worker=None):  # pragma: no cover - nothing to undo
        pass


def _prepare(client):
    """What every client of the package's clusters does first: the single-threaded-linalg worker plugin."""
    from distributed.diagnostics.plugin import WorkerPlugin

    plugin = type("TmdBayesWorkerPlugin", (SingleThreadedLinalg, WorkerPlugin), {})()
    client.register_plugin(plugin, name=SingleThreadedLinalg.name)
    return client


def dask_mapper(client, poll: float = 0.1):
    """A ``mapper(fn, jobs, stop_event)`` for :func:`tmd_bayes.inference.checkpoint.run_chains_resumable`: each job
    one Dask task (``client.submit(fn, job)``); returns the results in order. When ``stop_event`` is set
    (Ctrl-C) the unfinished tasks are cancelled and their results are None. A task's error is raised."""

    def mapper(fn, jobs, stop_event):
        futures = [client.submit(fn, job, pure=False) for job in jobs]
        try:
            while not all(f.done() for f in futures):
                if stop_event is not None and stop_event.is_set():
                    client.cancel([f for f in futures if not f.done()])
                    break
                time.sleep(poll)
            out = []
            for f in futures:
                if f.status == "finished":
                    out.append(f.result())
                elif f.status == "error":
                    raise f.exception()
                else:
                    out.append(None)
            return out
        finally:
            for f in futures:
                f.release()

    return mapper
