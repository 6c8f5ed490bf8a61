"""Dask distributed for the package: a client on an existing cluster or on a local one.

``dask_client(scheduler)`` connects to a running ``dask scheduler`` (``tcp://HOST:PORT``, started with
``dask scheduler`` and fed by ``dask worker`` processes); ``dask_client(None, workers=N)`` starts a
``LocalCluster`` of N worker processes on this machine (one thread each: every task is a sampler that
keeps one core busy). Either way the context manager yields ``(client, dashboard_link)``, the link None
when the scheduler serves no dashboard (it needs bokeh), and closes what it started. The client is not made
Dask's default scheduler: tasks go to it explicitly (``client.submit``), and xarray, which would otherwise guard
every netCDF write with a distributed lock, keeps its local locks.

Every wait on a cluster is bounded. :func:`check_scheduler_address` refuses a malformed ``--scheduler`` at once;
before the client is made, :func:`probe_scheduler` asks the address for its identity within ``timeout`` seconds, so
a server that is not Dask, or that accepts a connection and never answers, is one line instead of a hang (Dask's own
connect timeout does not cover its handshake). While tasks run, :class:`ClusterWatch` gives up with one line when the
cluster has had no usable worker for ``timeout`` seconds (none ever came, all were lost, or they keep restarting),
and :class:`ClusterError` names a lost scheduler.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import time

from tmd_bayes.errors import UsageError, UserError
from tmd_bayes.fileio import describe_os_error

__all__ = ["dask_client", "dashboard_link", "executing", "cluster_state", "dask_mapper", "check_scheduler_address", "probe_scheduler",
           "ClusterError", "ClusterWatch", "quiet_distributed", "DEFAULT_TIMEOUT"]

#: seconds a study waits for the scheduler to answer and for a usable worker before it gives up
DEFAULT_TIMEOUT = 60.0
#: the address schemes a remote scheduler can have (``inproc://`` lives in one process only)
SCHEMES = ("tcp", "tls", "ws", "wss")


class ClusterError(UserError):
    """The cluster cannot run the tasks (no scheduler answers, no workers, workers or scheduler lost): one line."""


def check_scheduler_address(address: str, option: str = "--scheduler") -> str:
    """``address`` if it is ``[SCHEME://]HOST:PORT`` with a known scheme and a port in 1..65535, else UsageError.

    Nothing is connected to: a malformed address (``not a url``, ``tcp://``, ``inproc://nothing``, port 99999) is
    refused at once, before any input is read or any output touched.
    """
    text = str(address).strip()
    scheme, sep, rest = text.partition("://")
    if not sep:
        scheme, rest = "tcp", text
    scheme = scheme.lower()
    if scheme not in SCHEMES:
        raise UsageError(f"{option} {address}: unknown scheme {scheme + '://'!r}; give tcp://HOST:PORT (a running "
                         f"`dask scheduler`)" if scheme != "inproc" else
                         f"{option} {address}: an inproc:// scheduler lives inside one process; give tcp://HOST:PORT "
                         f"of a running `dask scheduler`")
    m = re.fullmatch(r"(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9._-]+):([0-9]{1,6})/?", rest)
    if not m:
        raise UsageError(f"{option} {address}: not an address; give {scheme}://HOST:PORT (e.g. tcp://127.0.0.1:8786)")
    port = int(m.group(2))
    if not 1 <= port <= 65535:
        raise UsageError(f"{option} {address}: port {port} is not in 1..65535")
    return f"{scheme}://{m.group(1)}:{port}"


def probe_scheduler(address: str, timeout: float = DEFAULT_TIMEOUT, option: str = "--scheduler") -> dict:
    """The scheduler's identity (``{"type": "Scheduler", "n_workers": ...}``), asked for within ``timeout`` s.

    Raises
    ------
    ClusterError
        One line: nothing listens there, it does not answer in time (a server that is not Dask, or one that
        accepts connections and never replies), or it answers but is not a Dask scheduler.
    """
    import asyncio
    import socket

    from distributed.comm import connect

    host, _, port = address.partition("://")[2].rpartition(":")
    try:  # a plain TCP connect first: "connection refused" at once, where Dask would retry until its timeout
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except socket.timeout:
        raise ClusterError(f"{option} {address}: cannot connect (no answer within {timeout:g} s)") from None
    except OSError as e:
        raise ClusterError(f"{option} {address}: cannot connect ({describe_os_error(e)})") from None

    async def ask():
        comm = await connect(address, timeout=timeout)
        try:
            await comm.write({"op": "identity", "reply": True})
            return await comm.read()
        finally:
            comm.abort()

    async def bounded():
        return await asyncio.wait_for(ask(), timeout)

    def in_a_thread():  # its own event loop, whether or not the caller runs one (Jupyter)
        import threading

        box = {}

        def target():
            try:
                box["ident"] = asyncio.run(bounded())
            except BaseException as e:  # noqa: BLE001 - handed to the caller
                box["error"] = e

        t = threading.Thread(target=target, daemon=True, name="tmd-bayes-probe")
        t.start()
        t.join(timeout + 5.0)
        if "error" in box:
            raise box["error"]
        if "ident" not in box:
            raise TimeoutError
        return box["ident"]

    with quiet_distributed():
        try:
            ident = in_a_thread()
        except (asyncio.TimeoutError, TimeoutError):
            raise ClusterError(f"{option} {address}: no Dask scheduler answered within {timeout:g} s (the server "
                               f"there accepts connections but does not speak Dask's protocol, or is stuck)") from None
        except OSError as e:
            why = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise ClusterError(f"{option} {address}: cannot connect ({why})") from None
        except Exception as e:  # noqa: BLE001 - whatever the far end sent, it is not a scheduler's answer
            raise ClusterError(f"{option} {address}: not a Dask scheduler (its answer could not be read: "
                               f"{type(e).__name__})") from None
    if not isinstance(ident, dict) or ident.get("type") != "Scheduler":
        what = ident.get("type") if isinstance(ident, dict) else type(ident).__name__
        raise ClusterError(f"{option} {address}: not a Dask scheduler (it says it is a {what}); give the "
                           f"scheduler's address, not a worker's")
    return ident


@contextlib.contextmanager
def quiet_distributed(level: int = logging.CRITICAL):
    """distributed's and tornado's loggers at ``level`` within the block (their tracebacks about a lost
    connection would follow the one line that says what is wrong)."""
    roots = ("distributed", "tornado")
    names = set(roots) | {n for n in list(logging.root.manager.loggerDict)
                          if n.split(".")[0] in roots}  # dask's config gives some children levels of their own
    old = {n: logging.getLogger(n).level for n in names}
    try:
        for n in names:
            logging.getLogger(n).setLevel(level)
        yield
    finally:
        for n, lv in old.items():
            logging.getLogger(n).setLevel(lv)


class ClusterWatch:
    """Bounded waits on a cluster: call :meth:`poll` with the workers the scheduler has now, :meth:`progress`
    when a task finishes; :meth:`poll` raises :class:`ClusterError` once ``timeout`` seconds have passed with
    no usable worker.

    A worker is usable once it has stayed connected for ``settle`` seconds (a worker restarting in a loop, for
    instance over its memory limit, never is). The message says which: no worker ever came, all were lost, or
    they keep leaving.
    """

    def __init__(self, address: str, timeout: float = DEFAULT_TIMEOUT, *, settle: float | None = None,
                 clock=time.monotonic):
        self.address, self.timeout, self.clock = address, float(timeout), clock
        self.settle = min(5.0, self.timeout / 3) if settle is None else float(settle)
        self.since: dict[str, float] = {}   # worker address -> when it was first seen (this connection)
        self.joined = 0
        self.join_times: list[float] = []
        self._joins0 = None
        self._polled = False
        self.last_ok = clock()

    def progress(self) -> None:
        """A task finished: the cluster works."""
        self.last_ok = self.clock()

    def poll(self, workers, joins: int = -1) -> None:
        """``workers``: the addresses the scheduler has now; ``joins``: how many workers have joined it so far
        (:func:`cluster_state`; -1 unknown)."""
        now = self.clock()
        workers = set(workers)
        seen = 0
        for w in workers - set(self.since):
            self.since[w] = now
            seen += 1
        for w in set(self.since) - workers:
            del self.since[w]
        if not self._polled:  # the wait starts at the first look at the cluster
            self._polled, self.last_ok = True, now
        if joins >= 0:
            if self._joins0 is None:
                self._joins0 = joins - len(workers)
            seen = max(seen, joins - self._joins0 - self.joined)
        self.joined += seen
        self.join_times += [now] * seen
        if any(now - t >= self.settle for t in self.since.values()):
            self.last_ok = now
            return
        if now - self.last_ok <= self.timeout:
            return
        wait = f"{self.timeout:g} s"
        recent = sum(1 for t in self.join_times if now - t <= self.timeout)
        if not self.joined:
            raise ClusterError(f"no workers: the scheduler {self.address} has had no worker for {wait}; start some "
                               f"with `dask worker {self.address}`")
        if recent >= 2 or workers:
            raise ClusterError(f"workers keep restarting: workers joined {self.address} {recent} time(s) in the last "
                               f"{wait} and none stayed up for {self.settle:g} s (a worker over its memory limit?)")
        raise ClusterError(f"workers lost: all {self.joined} worker(s) of {self.address} left and none came back "
                           f"within {wait}")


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


def cluster_state(dask_scheduler=None) -> tuple[dict, int]:
    """Run on the scheduler: (:func:`executing`, how many workers have joined it so far, from its event log; -1
    when the log cannot be read). A worker restarting in a loop joins again and again, however briefly."""
    try:
        joins = sum(1 for _, msg in dask_scheduler.get_events("all")
                    if isinstance(msg, dict) and msg.get("action") == "add-worker")
    except Exception:  # noqa: BLE001 - another distributed version: the watch counts what it sees itself
        joins = -1
    return executing(dask_scheduler), joins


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
        scheduler = check_scheduler_address(scheduler)
        probe_scheduler(scheduler, timeout)
        with quiet_distributed(logging.ERROR + 5):  # a lost scheduler is our one line, not distributed's tracebacks
            try:
                client = Client(scheduler, timeout=timeout, set_as_default=False)
            except (OSError, TimeoutError, ValueError) as e:
                raise ClusterError(f"--scheduler {scheduler}: cannot connect ({type(e).__name__}: {e})") from None
            try:
                _prepare(client)
                yield client, dashboard_link(client)
            finally:
                close_client(client, timeout)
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
            close_client(client, timeout)
    finally:
        with quiet_distributed():
            cluster.close()


def close_client(client, timeout: float = 20.0) -> None:
    """Close ``client`` within ``timeout`` seconds whatever state its scheduler is in (gone, never answering),
    quietly: no traceback from distributed after the line that said what went wrong, none from
    ``Client.__del__`` at exit."""
    with quiet_distributed():
        try:
            client.close(timeout=timeout)
        except Exception:  # noqa: BLE001 - a client on a lost scheduler cannot close cleanly; it is closed anyway
            pass
        with contextlib.suppress(Exception):
            client.status = "closed"  # Client.__del__ would try (and fail, loudly) to close it again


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


def dask_mapper(client, poll: float = 0.1, *, timeout: float = DEFAULT_TIMEOUT, where: str = "the scheduler"):
    """A ``mapper(fn, jobs, stop_event)`` for :func:`tmd_bayes.inference.checkpoint.run_chains_resumable`: each job
    one Dask task (``client.submit(fn, job)``); returns the results in order. When ``stop_event`` is set
    (Ctrl-C) the unfinished tasks are cancelled and their results are None. A task's error is raised.

    The wait is bounded as a study's is (:class:`ClusterWatch`): :class:`ClusterError` once the cluster has had no
    usable worker for ``timeout`` seconds (none came, all were lost, or they keep restarting), when the
    connection to the scheduler closes, or when a task's worker died each time it ran it (``KilledWorker``).
    """

    def mapper(fn, jobs, stop_event):
        watch = ClusterWatch(where, timeout)
        futures = [client.submit(fn, job, pure=False) for job in jobs]
        try:
            last_poll, n_done = 0.0, 0
            while True:
                done = sum(1 for f in futures if f.done())
                # all done, each with its final status (a result lost with its worker after the task finished is
                # pending again, rerun by the scheduler: the statuses are read below, so wait for the rerun)
                if done == len(futures) and all(f.status in ("finished", "error", "cancelled") for f in futures):
                    break
                if done > n_done:
                    n_done = done
                    watch.progress()
                if stop_event is not None and stop_event.is_set():
                    client.cancel([f for f in futures if not f.done()])
                    break
                now = time.monotonic()
                if now - last_poll > 1.0:
                    last_poll = now
                    if client.status != "running":
                        raise ClusterError(f"scheduler lost: the connection to {where} closed while the chains ran")
                    try:
                        ex, joins = client.run_on_scheduler(cluster_state)
                    except Exception:  # noqa: BLE001 - unreachable now: the next poll or the futures tell
                        pass
                    else:
                        watch.poll(ex.keys(), joins)
                time.sleep(poll)
            out = []
            for f in futures:
                if f.status == "finished":
                    out.append(f.result())
                elif f.status == "error":
                    exc = f.exception()
                    if type(exc).__name__ == "KilledWorker":
                        raise ClusterError("workers lost: a chain's task was running on a worker that died each "
                                           "time it ran it (distributed's KilledWorker)")
                    raise exc
                elif f.status == "cancelled" and (stop_event is None or not stop_event.is_set()):
                    raise ClusterError(f"scheduler lost: the connection to {where} closed while the chains ran")
                else:
                    out.append(None)
            return out
        except BaseException:
            client.cancel([f for f in futures if not f.done()])
            raise
        finally:
            for f in futures:
                f.release()

    return mapper
