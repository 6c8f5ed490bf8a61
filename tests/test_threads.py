"""No thread fights: every BLAS / OpenMP pool runs one thread wherever a likelihood or gradient is evaluated.

Asserted from threadpoolctl's own report (``threadpool_info()``) inside each kind of process the package
starts, never by timing: the hand-written MH's chain workers, PyMC's chain processes, a record suite's
evaluation, the command line, and (slow) a Dask LocalCluster worker. Each runs in a fresh interpreter whose
environment asks for more threads (OPENBLAS_NUM_THREADS=2, OMP_NUM_THREADS=2), as a user's may.

The probe wraps a real likelihood: on its first call in a process it records the pools' thread counts
before it delegates (what the worker's start-up hook set) and after (what the evaluation ran with).
"""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from small_model import START_AND_STEPS, small_model_text, write_small_model

ROOT = Path(__file__).resolve().parents[1]

PROBE = textwrap.dedent('''
    import json, os, sys
    from pathlib import Path
    from threadpoolctl import threadpool_info


    def pools():
        return [[i["internal_api"], i["num_threads"]] for i in threadpool_info()]


    class Probe:
        """A likelihood that records the thread pools of each process it is evaluated in."""

        def __init__(self, like, folder):
            self.like, self.folder = like, str(folder)

        def __getattr__(self, name):
            if name in ("like", "folder"):
                raise AttributeError(name)
            return getattr(self.like, name)

        def _first(self, call):
            path = Path(self.folder) / f"{os.getpid()}.json"
            if path.exists():
                return call()
            before = pools()
            out = call()
            path.write_text(json.dumps({"before": before, "after": pools()}))
            return out

        def evaluate(self, theta):
            return self._first(lambda: self.like.evaluate(theta))

        def __call__(self, theta):
            return self.evaluate(theta)[0]
''')


def _run(tmp_path, body: str) -> dict:
    """Run PROBE + body in a fresh interpreter asking for 2 BLAS/OpenMP threads; the probe files by pid."""
    (tmp_path / "probe_mod.py").write_text(PROBE)
    out = tmp_path / "pids"
    out.mkdir()
    env = dict(os.environ, OPENBLAS_NUM_THREADS="2", OMP_NUM_THREADS="2", MKL_NUM_THREADS="2",
               PYTHONPATH=os.pathsep.join([str(tmp_path), str(ROOT), os.environ.get("PYTHONPATH", "")]))
    script = "import os, sys\nfrom pathlib import Path\nOUT = Path(sys.argv[1])\n" + textwrap.dedent(body)
    r = subprocess.run([sys.executable, "-c", script, str(out)], cwd=tmp_path, env=env, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    return {int(p.stem): json.loads(p.read_text()) for p in out.glob("*.json")}


def _model(tmp_path):
    return write_small_model(tmp_path, small_model_text("iterations = 300\nchains = 2\nseed = 3\n" + START_AND_STEPS))


def _all_one(state) -> bool:
    return bool(state) and all(n == 1 for _, n in state)


def test_environment_asks_for_more_threads(tmp_path):
    """The check can fail: without the package, the fresh interpreter's pools run 2 threads."""
    seen = _run(tmp_path, """
        import numpy, scipy.linalg
        from probe_mod import pools
        import json
        (OUT / "0.json").write_text(json.dumps({"before": pools(), "after": pools()}))
    """)
    assert seen[0]["before"] and all(n == 2 for _, n in seen[0]["before"]), seen


def test_mh_chain_workers_single_threaded(tmp_path):
    path = _model(tmp_path)
    seen = _run(tmp_path, f"""
        import tmd_bayes as tb
        from tmd_bayes.inference.suite import likelihood_for
        from probe_mod import Probe
        model = tb.load_model({str(path)!r})
        idata = tb.sample_mh(model, likelihood=Probe(likelihood_for(model), OUT), processes=2, progress=False)
        assert idata.posterior.sizes["chain"] == 2
        print(os.getpid())
    """)
    assert len(seen) >= 2, seen  # two chain worker processes (the parent may evaluate too)
    for pid, state in seen.items():
        assert _all_one(state["after"]), (pid, state)
    # the workers are capped by their start-up hook, before their first evaluation
    assert sum(_all_one(s["before"]) for s in seen.values()) >= 2, seen


def test_pymc_chain_processes_single_threaded(tmp_path):
    path = _model(tmp_path)
    seen = _run(tmp_path, f"""
        import tmd_bayes as tb
        from tmd_bayes.inference.suite import likelihood_for
        from probe_mod import Probe
        model = tb.load_model({str(path)!r})
        parent = os.getpid()
        idata = tb.sample_pymc(model, sampler="nuts", chains=2, cores=2, draws=10, tune=10, seed=1,
                               likelihood=Probe(likelihood_for(model), OUT), progress=False)
        assert idata.posterior.sizes["chain"] == 2
        (OUT / "parent").write_text(str(parent))
    """)
    parent = int((tmp_path / "pids" / "parent").read_text())
    workers = {pid: s for pid, s in seen.items() if pid != parent}
    assert len(workers) == 2, seen
    for pid, state in workers.items():
        assert _all_one(state["before"]) and _all_one(state["after"]), (pid, state)


@pytest.mark.slow
def test_nutpie_sampler_threads_single_threaded(tmp_path):
    """nutpie's chains are threads of one process: the gradient each of them calls sees one-thread pools,
    though the environment and the process asked for two before the run."""
    pytest.importorskip("nutpie", reason="nutpie is not installed (.ci/run installs it with the test extra)")
    path = _model(tmp_path)
    seen = _run(tmp_path, f"""
        import json, threading
        import tmd_bayes as tb
        import tmd_bayes.inference.pymc_model as pmod
        from tmd_bayes.inference.suite import likelihood_for
        from probe_mod import pools
        from threadpoolctl import threadpool_limits
        threadpool_limits(2)
        before = pools()
        inner, calls = pmod.value_and_grad, []
        def probe(like, theta):
            if len(calls) < 4:
                calls.append([threading.current_thread().name, pools()])
            return inner(like, theta)
        pmod.value_and_grad = probe
        model = tb.load_model({str(path)!r})
        idata = tb.sample_pymc(model, sampler="nutpie", chains=2, cores=2, draws=10, tune=10, seed=1,
                               likelihood=likelihood_for(model), progress=False)
        assert idata.posterior.sizes["chain"] == 2
        (OUT / "1.json").write_text(json.dumps({{"before": before, "calls": calls, "main": threading.main_thread().name}}))
    """)
    state = seen[1]
    assert state["before"] and not _all_one(state["before"]), state  # the check can fail
    assert len(state["calls"]) == 4, state
    assert all(name != state["main"] for name, _ in state["calls"]), state  # called from nutpie's threads
    assert all(_all_one(p) for _, p in state["calls"]), state


def test_suite_no_damper_misfit_single_threaded(tmp_path):
    """A suite's no-damper misfits (the normalized likelihood's weights) are simulated with one-thread pools
    wherever they are first asked for, so their last bit does not depend on the caller."""
    seen = _run(tmp_path, """
        import json
        from tmd_bayes.config import load_model
        from tmd_bayes.inference.suite import likelihood_for
        from probe_mod import pools
        from threadpoolctl import threadpool_limits
        like = likelihood_for(load_model("%s"))
        threadpool_limits(2)
        before = pools()
        assert like.no_tmd_misfit.size == 44
        (OUT / "1.json").write_text(json.dumps({"before": before, "after": pools()}))
    """ % (ROOT / "models" / "fema_farfield.toml"))
    assert not _all_one(seen[1]["before"]) and _all_one(seen[1]["after"]), seen[1]


def test_suite_and_cli_single_threaded(tmp_path):
    """A record suite's evaluation (its compute threads share the process's pools) and the command line."""
    seen = _run(tmp_path, """
        import json
        import numpy as np
        from tmd_bayes.config import load_model
        from tmd_bayes.inference.suite import likelihood_for
        from probe_mod import pools
        model = load_model("%s")
        like = likelihood_for(model)
        before = pools()
        ll, st = like.evaluate(np.array([0.03, 3.7129, 0.197]))
        assert st == 0 and np.isfinite(ll)
        (OUT / "1.json").write_text(json.dumps({"before": before, "after": pools()}))
        from tmd_bayes import cli
        from tmd_bayes import procs
        procs._SINGLE_THREADED_PID = None  # as in a fresh process
        from threadpoolctl import threadpool_limits
        threadpool_limits(2)
        before = pools()
        rc = cli.main(["simulate", "%s", "--tmd", "reference"])
        assert rc == 0
        (OUT / "2.json").write_text(json.dumps({"before": before, "after": pools()}))
    """ % (ROOT / "models" / "fema_farfield.toml", ROOT / "models" / "paper_10story.toml"))
    assert not _all_one(seen[1]["before"]) and _all_one(seen[1]["after"]), seen[1]
    assert not _all_one(seen[2]["before"]) and _all_one(seen[2]["after"]), seen[2]


def _dask_probe(model_path):
    import numpy as np

    from tmd_bayes.config import load_model
    from tmd_bayes.inference.suite import likelihood_for
    from threadpoolctl import threadpool_info

    def pools():
        return [[i["internal_api"], i["num_threads"]] for i in threadpool_info()]

    before = pools()
    like = likelihood_for(load_model(model_path))
    ll, st = like.evaluate(np.array([0.03, 3.7129, 0.197]))
    return {"before": before, "after": pools(), "status": int(st), "pid": os.getpid()}


@pytest.mark.slow
def test_dask_local_cluster_worker_single_threaded(tmp_path, monkeypatch):
    from tmd_bayes.workflows.cluster import dask_client

    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "2")
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    path = _model(tmp_path)
    with dask_client(None, workers=1) as (client, _):
        got = client.submit(_dask_probe, str(path), pure=False).result(timeout=120)
    assert got["pid"] != os.getpid() and got["status"] == 0
    assert _all_one(got["before"]) and _all_one(got["after"]), got
