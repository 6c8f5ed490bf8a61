"""``tmd-bayes reproduce`` compiles (first run) or loads every numba kernel its background processes run before
it forks them (:func:`tmd_bayes.workflows.reproduce.warm_up_kernels`), so that they inherit the compiled kernels
instead of each compiling its own on a fresh clone.

Asserted from the dispatchers' own compiled signatures in a fresh interpreter, never by timing: after the warm-up,
the MH lanes' work on the paper's model adds no signature to any kernel of the package, the PyMC lane's warm-up
of its gradient (before it starts its chains) adds only the gradient's own kernels, and the chains' work
(gradients, the fast path's fallbacks) adds none. The slow test checks, with an empty numba cache, that the helper
process compiled the fallbacks and this process only loaded them, and that the secular solver's callees have
one signature each (a literal argument such as 0, 1 or True would make numba compile another).
"""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

SNAPSHOT = textwrap.dedent('''
    import json, sys
    from numba.core.registry import CPUDispatcher
    from tmd_bayes.inference import _grad_kernels
    from tmd_bayes.physics import _kernels, _pencil, _secular, _stability

    MODULES = (_kernels, _secular, _stability, _pencil, _grad_kernels)


    def snapshot():
        """{module.function: [signature strings]} of every compiled kernel of the package's numba modules."""
        out = {}
        for mod in MODULES:
            for name, obj in vars(mod).items():
                if isinstance(obj, CPUDispatcher) and obj.py_func.__module__ == mod.__name__:
                    out[mod.__name__ + "." + name] = sorted(str(s) for s in obj.signatures)
        return out
''')


def _run(body: str, env_extra=None, timeout=300) -> dict:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    env.update(env_extra or {})
    r = subprocess.run([sys.executable, "-c", SNAPSHOT + textwrap.dedent(body)], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_lanes_compile_nothing_after_the_warm_up():
    res = _run('''
        import numpy as np
        from tmd_bayes.config import load_model
        from tmd_bayes.inference.gradient import value_and_grad
        from tmd_bayes.inference.likelihood import theta_to_si
        from tmd_bayes.inference.mh import sample_mh
        from tmd_bayes.inference.suite import likelihood_for
        from tmd_bayes.workflows.reproduce import warm_up_kernels

        warm_up_kernels()
        before = snapshot()
        model = load_model("models/paper_10story.toml")
        lk = likelihood_for(model)
        theta = np.asarray(model.sampler.initial, dtype=float)
        lk.evaluate(theta)  # the MH lanes
        sample_mh(model, chains=2, iterations=40, processes=1, progress=False, init="paper")
        sample_mh(model, chains=2, iterations=40, processes=1, progress=False, init="paper", adapt=True,
                  prior_only_acceptance=True, keep_accepted_only=True)
        mh = snapshot()
        value_and_grad(lk, theta)  # the PyMC lane's own warm-up of its Op, before it starts its chains
        lane = snapshot()
        value_and_grad(lk, 1.3 * theta)  # PyMC's chain processes
        fm = lk.fast_model
        th = theta_to_si(theta, model.building.total_mass)
        fm.fallback_radius(th)   # the fallbacks PyMC's chain processes ran
        fm.spectral_radius(th)
        fm.eigenvalues(th)
        fm.tridiagonal(th, rho=0.5)
        fm.run(th, force_dense=True)
        print(json.dumps({"before": before, "mh": mh, "lane": lane, "after": snapshot()}))
    ''')

    def added(a, b):
        return {k: sorted(set(v) - set(a.get(k, []))) for k, v in b.items() if set(v) - set(a.get(k, []))}

    mh = added(res["before"], res["mh"])
    assert not mh, f"compiled in an MH lane after the warm-up: {mh}"
    grad = {"tmd_bayes.inference._grad_kernels." + n for n in ("modal_grad", "modal_adjoint", "modal_chain",
                                                               "rk4_scalar_map_d")}
    grad |= {"tmd_bayes.physics._secular." + n for n in ("root_derivatives", "_sums_d2")}
    lane = added(res["mh"], res["lane"])
    assert set(lane) <= grad, f"the PyMC lane's warm-up compiled more than the gradient: {lane}"
    assert res["lane"].get("tmd_bayes.inference._grad_kernels.modal_grad")
    late = added(res["lane"], res["after"])
    assert not late, f"compiled in a PyMC chain process (forked after the lane's warm-up): {late}"
    for name in ("physics._kernels.fast_one", "physics._kernels.fast_batch",
                 "physics._stability.rk4_bound", "physics._stability.damper_root_radius",
                 "physics._kernels.eigenvalues", "physics._kernels.tridiag_rk4", "physics._secular.eigen"):
        assert res["before"].get("tmd_bayes." + name), f"{name} not warmed up"


@pytest.mark.slow
def test_helper_compiles_the_fallbacks_on_an_empty_cache(tmp_path):
    res = _run('''
        import os
        from numba.core import event
        from tmd_bayes.workflows.reproduce import warm_up_kernels

        names = []


        class Listen(event.Listener):
            def on_start(self, ev):
                pass

            def on_end(self, ev):
                names.append(ev.data["dispatcher"].py_func.__qualname__)


        event.register("numba:compile", Listen())
        warm_up_kernels()
        print(json.dumps({"compiled_here": names, "after": snapshot()}))
    ''', env_extra={"NUMBA_CACHE_DIR": str(tmp_path)}, timeout=600)
    here = set(res["compiled_here"])
    assert {"fast_one", "fast_batch"} <= here  # this process compiled the fast path
    for name in ("rk4_bound", "damper_root_radius", "eigenvalues", "tridiag_rk4"):
        assert name not in here, f"{name} compiled here, not loaded from the helper's cache"
        assert any(k.endswith("." + name) and v for k, v in res["after"].items()), name
    # callees compile only on an empty cache (a cached caller is loaded whole): one signature each, no
    # specialisation on a literal argument (or on a step of numba's type inference)
    for name in ("physics._secular._rest_sums", "physics._secular.rest_sums", "physics._secular._all_sums",
                 "physics._secular.limit_shift", "physics._kernels.modal_run"):
        assert len(res["after"]["tmd_bayes." + name]) == 1, (name, res["after"]["tmd_bayes." + name])
