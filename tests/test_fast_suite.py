"""The shared-eigen-solve fast path over a record suite (FastSuite) and its spin-then-sleep worker thread:
bit-identical to each record's own fast path on 1 and 2 threads, the fallback when the modal path gives up,
and the worker's sleep, wake-up, stop and fork."""

import multiprocessing as mp
import threading
import time

import numpy as np
import pytest

from tmd_bayes.inference.likelihood import STATUS_OK, STATUS_UNSTABLE
from tmd_bayes.inference.suite import SuiteLikelihood
from tmd_bayes.physics import _kernels as kern
from tmd_bayes.physics import _spin as spin
from tmd_bayes.physics.fast import FastModel, FastSuite, _SpinWorker
from tmd_bayes.physics.records import GroundMotion
from tmd_bayes.physics.structure import MEGA, Building

SEED = 4242


def _records(rng, k=5):
    """Synthetic records at different steps and lengths (filtered noise, m/s^2)."""
    out = []
    for i, (dt, n) in enumerate(zip((0.01, 0.005, 0.02, 0.01, 0.0025), (700, 1100, 400, 901, 1500))):
        a = np.convolve(rng.standard_normal(n), np.hanning(15), mode="same")
        out.append(GroundMotion(a / np.max(np.abs(a)) * 3.0, dt, f"rec{i}"))
    return tuple(out[:k])


@pytest.fixture(scope="module")
def setup():
    rng = np.random.default_rng(SEED)
    b = Building(rng.uniform(2.5e5, 4.5e5, 6), rng.uniform(4e8, 8e8, 6), rng.uniform(4e6, 8e6, 6))
    recs = _records(rng)
    thetas = np.column_stack([rng.uniform(0.01, 0.08, 25) * b.total_mass, rng.uniform(1, 8, 25) * MEGA,
                              rng.uniform(0.05, 0.5, 25) * MEGA])
    thetas[4] = [0.001 * b.total_mass, 3.0 * MEGA, 1.0 * MEGA]  # damper pole ~ -480/s: RK4-unstable at 0.01 s and up
    return b, recs, thetas


@pytest.mark.parametrize("threads", [1, 2, 3])
@pytest.mark.parametrize("floor", [None, 3])
def test_each_record_is_bit_identical_to_its_own_fast_path(setup, threads, floor):
    b, recs, thetas = setup
    fs = FastSuite(b, recs, floor, 1, threads)
    singles = [FastModel(b, r, floor, 1, threads=1) for r in recs]
    for row, th in enumerate(thetas):
        status, ss, fail = fs.sumsq(th)
        assert fail == 0
        for i, fm in enumerate(singles):
            _, st, s, f1 = fm.run(th, want_y=False)
            assert f1 == 0
            assert status[i] == st
            if st == kern.ST_OK:
                assert ss[i] == s  # the same kernels in the same order: bit for bit
        if row == 4:  # unstable at the longer steps only
            assert set(status.tolist()) == {kern.ST_OK, kern.ST_UNSTABLE}
    fs.close()


def test_the_worker_covers_every_record_once(setup):
    b, recs, _ = setup
    fs = FastSuite(b, recs, None, 1, 2)
    groups = fs.groups
    assert len(groups) == 2
    assert sorted(i for g in groups for i in g) == list(range(len(recs)))


def test_substeps_are_the_records_own(setup):
    b, recs, thetas = setup
    fs = FastSuite(b, recs, None, 3, 2)
    for th in thetas[:5]:
        status, ss, _ = fs.sumsq(th)
        for i, r in enumerate(recs):
            _, st, s, _ = FastModel(b, r, None, 3, threads=1).run(th, want_y=False)
            assert status[i] == st and (st != kern.ST_OK or ss[i] == s)
    fs.close()


def test_a_modal_failure_is_reported_and_the_suite_falls_back(setup, monkeypatch):
    b, recs, thetas = setup
    strict = FastSuite(b, recs, None, 1, 2, tolerances=(10.0, 1e-9, 20.0))  # every pair "nearly repeated"
    status, ss, fail = strict.sumsq(thetas[0])
    assert status is None and fail == kern.FAIL_CLOSE_EIGENVALUES
    assert strict.stats.fallbacks == 1
    strict.close()
    # SuiteLikelihood then evaluates each record on its own Likelihood (fast path + fallback): same numbers
    from tmd_bayes.physics.suites import RecordSuite

    suite = RecordSuite("synthetic", recs)
    L = SuiteLikelihood(b, suite, 0.2, aggregate="sum", threads=2)
    th = np.array([0.04, 3.0, 0.2])
    ll_fast = L.pointwise(th)
    monkeypatch.setattr(FastSuite, "sumsq", lambda self, t: (None, None, kern.FAIL_NOT_CONVERGED))
    ll_members = L.pointwise(th)
    assert ll_fast[1] == ll_members[1] == STATUS_OK
    np.testing.assert_array_equal(ll_fast[0], ll_members[0])
    singles = [m.evaluate(th)[0] for m in L.members]
    np.testing.assert_array_equal(ll_members[0], singles)
    L.close()


def test_status_is_the_first_failing_record(setup):
    b, recs, _ = setup
    from tmd_bayes.physics.suites import RecordSuite

    L = SuiteLikelihood(b, RecordSuite("synthetic", recs), 0.2, aggregate="sum", threads=2)
    ll, st = L.pointwise([0.001, 3.0, 5.0])
    assert st == STATUS_UNSTABLE and np.all(ll == -np.inf)
    L.close()


def test_the_worker_sleeps_wakes_and_stops(setup, monkeypatch):
    b, recs, thetas = setup
    ref = FastSuite(b, recs, None, 1, 1)
    monkeypatch.setattr(spin, "SPIN_SECONDS", 1e-6)  # spin about 1000 times: it sleeps between calls
    fs = FastSuite(b, recs, None, 1, 2)
    fs.sumsq(thetas[0])
    w = fs._worker()
    assert w.limit == 1000
    for th in thetas[:6]:
        time.sleep(0.01)
        assert w.ctrl[spin.C_SLEEPING] == 1  # asleep on its event, not spinning
        a, b_ = fs.sumsq(th), ref.sumsq(th)
        np.testing.assert_array_equal(a[0], b_[0])
        np.testing.assert_array_equal(a[1], b_[1])
    thread = w.thread
    fs.close()
    assert not thread.is_alive()
    # a closed suite starts a new worker when used again
    np.testing.assert_array_equal(fs.sumsq(thetas[1])[1], ref.sumsq(thetas[1])[1])
    fs.close()


def test_many_threads_calling_in_turn_and_a_dead_worker_is_an_error(setup):
    b, recs, thetas = setup
    ref = FastSuite(b, recs, None, 1, 1)
    fs = FastSuite(b, recs, None, 1, 2)
    expected = [ref.sumsq(th)[1] for th in thetas[:8]]
    bad = []

    def call(i):
        for _ in range(20):  # concurrent callers take turns inside sumsq
            got = fs.sumsq(thetas[i])[1]
            if not np.array_equal(got, expected[i]):
                bad.append(i)

    ts = [threading.Thread(target=call, args=(i,)) for i in range(8)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert bad == []
    w = fs._worker()
    w.stop()  # the worker is gone but the suite does not know: the next call must not hang
    w.limit = 1000
    with pytest.raises(RuntimeError, match="worker thread stopped"):
        fs.sumsq(thetas[0])


def _child(q, b, recs, th):
    fs_child = _CHILD_FS
    q.put(fs_child.sumsq(th)[1])


_CHILD_FS = None


@pytest.mark.skipif("fork" not in mp.get_all_start_methods(), reason="needs the fork start method")
def test_a_forked_child_gets_its_own_worker(setup):
    global _CHILD_FS
    b, recs, thetas = setup
    fs = FastSuite(b, recs, None, 1, 2)
    expected = fs.sumsq(thetas[2])[1]  # the parent's worker is running when the child forks
    _CHILD_FS = fs
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=_child, args=(q, b, recs, thetas[2]))
    p.start()
    got = q.get(timeout=60)
    p.join(timeout=60)
    assert p.exitcode == 0
    np.testing.assert_array_equal(got, expected)
    fs.close()


def test_spin_primitives_time_out_and_stop():
    ctrl = np.zeros(spin.C_SIZE, dtype=np.int64)
    assert spin.wait_posted(ctrl, 0, 100) == 0          # nothing posted: time-out
    assert spin.wait_done(ctrl, 1, 100) is False
    assert spin.post(ctrl, 7) == 0 and ctrl[spin.C_POSTED] == 7
    assert spin.wait_posted(ctrl, 0, 100) == 7
    ctrl[spin.C_STOP] = 1
    assert spin.wait_posted(ctrl, 7, 100) == -1
    ctrl[spin.C_DONE] = 3
    assert spin.wait_done(ctrl, 3, 1) is True
    assert _SpinWorker._spins is None or _SpinWorker._spins > 1e4


# ---- processes x threads <= cores: the thread cap of parallel chains and workers --------------------------
def test_suite_threads_caps_by_cores_and_the_environment(monkeypatch):
    from tmd_bayes.physics.fast import THREADS_ENV, available_cores, compute_threads

    monkeypatch.delenv(THREADS_ENV, raising=False)
    assert compute_threads(2) == min(2, available_cores())
    assert compute_threads(64) == available_cores()
    monkeypatch.setenv(THREADS_ENV, "1")
    assert compute_threads(2) == 1
    for junk in ("0", "-3", "two", ""):
        monkeypatch.setenv(THREADS_ENV, junk)
        assert compute_threads(1) == 1 and compute_threads(2) == min(2, available_cores())


def test_a_capped_suite_runs_on_one_thread_with_the_same_numbers(setup, monkeypatch):
    from tmd_bayes.physics.fast import THREADS_ENV

    b, recs, thetas = setup
    free = FastSuite(b, recs, None, 1, 2)
    monkeypatch.setenv(THREADS_ENV, "1")
    capped = FastSuite(b, recs, None, 1, 2)
    assert len(capped.groups) == 1
    for th in thetas[:5]:
        np.testing.assert_array_equal(capped.sumsq(th)[1], free.sumsq(th)[1])
    assert "_spin_worker" not in capped.__dict__  # no worker thread was started
    free.close()


def _env_loglike(theta):
    """(log-likelihood, status) that reports the chain process's thread cap (picklable: module level)."""
    import os

    from tmd_bayes.physics.fast import THREADS_ENV

    return -float(os.environ.get(THREADS_ENV, "0")) - 0.5 * float(np.sum(np.asarray(theta) ** 2)), 0


def test_parallel_chains_share_the_cores(monkeypatch):
    from tmd_bayes.inference.mh import MHSettings, run_chains
    from tmd_bayes.inference.priors import JointPrior
    from tmd_bayes.physics.fast import THREADS_ENV, available_cores

    monkeypatch.delenv(THREADS_ENV, raising=False)
    prior = JointPrior.from_config({"m_d": {"family": "uniform", "lower": 0.0, "upper": 1.0},
                                    "k_d": {"family": "uniform", "lower": 0.0, "upper": 1.0},
                                    "c_d": {"family": "uniform", "lower": 0.0, "upper": 1.0}})
    st = MHSettings(iterations=20, burn=0.0, step=(0.01, 0.01, 0.01))
    res = run_chains(_env_loglike, prior, (0.5, 0.5, 0.5), st, 1, 2, processes=2, progress=False)
    cap = max(1, available_cores() // 2)
    for r in res:
        ll = np.asarray(r.log_likelihood)
        draws = np.asarray(r.draws)
        np.testing.assert_allclose(ll, -cap - 0.5 * np.sum(draws ** 2, axis=-1), rtol=1e-12)


def _report_env(q):
    import os

    from tmd_bayes.physics.fast import THREADS_ENV

    q.put(os.environ.get(THREADS_ENV))


def test_pymc_worker_context_sets_the_thread_share(monkeypatch):
    from tmd_bayes.physics.fast import THREADS_ENV
    from tmd_bayes.procs import parent_bound_context

    monkeypatch.delenv(THREADS_ENV, raising=False)
    ctx = parent_bound_context(env={THREADS_ENV: 1})
    q = ctx.Queue()
    p = ctx.Process(target=_report_env, args=(q,))
    p.start()
    assert q.get(timeout=60) == "1"
    p.join(timeout=60)
    assert p.exitcode == 0
    import os

    assert THREADS_ENV not in os.environ  # the parent's environment is left alone


def test_batches_take_the_same_cap_and_pickle(setup, monkeypatch):
    import pickle

    from tmd_bayes.physics.fast import THREADS_ENV, available_cores

    monkeypatch.delenv(THREADS_ENV, raising=False)
    b, recs, thetas = setup
    fm = FastModel(b, recs[0], threads=2)
    many = np.tile(thetas, (12, 1))  # 300 rows: two threads when allowed
    _, st2, ss2, _ = fm.run_batch(many)
    assert ("_pool" in fm.__dict__) == (available_cores() > 1)
    back = pickle.loads(pickle.dumps(fm))  # the thread pool is not pickled
    np.testing.assert_array_equal(back.run_batch(many)[2], ss2)
    monkeypatch.setenv(THREADS_ENV, "1")
    capped = FastModel(b, recs[0], threads=2)
    _, st1, ss1, _ = capped.run_batch(many)
    assert "_pool" not in capped.__dict__
    np.testing.assert_array_equal(st1, st2)
    np.testing.assert_array_equal(ss1, ss2)
