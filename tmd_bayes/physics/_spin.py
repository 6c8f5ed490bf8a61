"""Spin-then-sleep hand-off between the calling thread and one worker thread for compiled (numba) work of
well under a millisecond, where waking a sleeping thread costs as much as the work.

A record-suite evaluation takes about a millisecond of compiled work split over two threads. Handing half of
it to a pool thread through a queue and a future costs two sleeping-thread wake-ups per evaluation (measured
here at about 100 µs each on a 2-vCPU VM), which ate most of the second core's gain. OpenMP runtimes solve
this the same way (``KMP_BLOCKTIME``, ``GOMP_SPINCOUNT``): after a job the worker spins for a while on a
flag before it sleeps, so back-to-back evaluations (a sampler's) hand off in well under a microsecond, and
an idle worker costs nothing once it sleeps.

The control block is an int64 array (see the ``C_*`` indices) read and written with acquire/release atomics
(:func:`load_acquire`, :func:`store_release`), so the hand-off is correct on weakly ordered CPUs too. The
sleep protocol (worker sets ``C_SLEEPING`` and re-checks ``C_POSTED``; the poster posts and then checks
``C_SLEEPING``) runs with the GIL held on both sides, so the two checks cannot miss each other.
"""

from __future__ import annotations

from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

# control block indices
C_POSTED = 0    # sequence number of the last job posted by the caller
C_DONE = 1      # sequence number of the last job the worker finished
C_STOP = 2      # 1: the worker returns
C_SLEEPING = 3  # 1: the worker is (about to be) blocked on its event
C_ARG = 4       # a small integer argument of the posted job
C_SIZE = 8

#: how long a waiting side spins before it sleeps (converted to spins by :func:`spins_per_second`)
SPIN_SECONDS = 2e-3

# return codes of the serving loops
SERVE_TIMEOUT = 0
SERVE_STOP = 1


def _item_pointer(context, builder, signature, args):
    """Pointer to element args[1] of the int64 array args[0] (code generation of the atomics below)."""
    aty = signature.args[0]
    ary = context.make_array(aty)(context, builder, args[0])
    return cgutils.get_item_pointer(context, builder, aty, ary, [args[1]])


@intrinsic
def load_acquire(typingctx, arr, idx):
    """arr[idx] as an atomic load with acquire ordering (int64 arrays): never hoisted out of a loop."""
    if not (isinstance(arr, types.Array) and arr.dtype == types.int64):
        return None

    def codegen(context, builder, signature, args):
        return builder.load_atomic(_item_pointer(context, builder, signature, args), "acquire", 8)

    return types.int64(arr, idx), codegen


@intrinsic
def store_release(typingctx, arr, idx, val):
    """arr[idx] = val as an atomic store with release ordering (int64 arrays)."""
    if not (isinstance(arr, types.Array) and arr.dtype == types.int64):
        return None

    def codegen(context, builder, signature, args):
        v = context.cast(builder, args[2], signature.args[2], types.int64)
        builder.store_atomic(v, _item_pointer(context, builder, signature, args), "release", 8)
        return context.get_dummy_value()

    return types.void(arr, idx, val), codegen


@intrinsic
def cpu_relax(typingctx):
    """The spin-wait hint (x86 ``pause``; nothing elsewhere)."""

    def codegen(context, builder, signature, args):
        import llvmlite.ir as ir

        triple = getattr(context, "target_triple", None) or ""
        if "x86" in triple or "i686" in triple or triple == "":
            try:
                fnty = ir.FunctionType(ir.VoidType(), [])
                fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.x86.sse2.pause")
                builder.call(fn, [])
            except Exception:  # pragma: no cover - other targets
                pass
        return context.get_dummy_value()

    return types.void(), codegen


@njit(cache=True)
def post(ctrl, seq):
    """The caller posts job ``seq`` (with the GIL held: see the module docstring); returns C_SLEEPING."""
    store_release(ctrl, C_POSTED, seq)
    return load_acquire(ctrl, C_SLEEPING)


@njit(cache=True, nogil=True)
def wait_done(ctrl, seq, limit):
    """Spin until the worker has finished job ``seq``: True, or False after ``limit`` spins."""
    for _ in range(limit):
        if load_acquire(ctrl, C_DONE) >= seq:
            return True
        cpu_relax()
    return load_acquire(ctrl, C_DONE) >= seq


@njit(cache=True, nogil=True)
def wait_posted(ctrl, last, limit):
    """The worker spins for a job after ``last``: its sequence number, -1 on C_STOP, 0 after ``limit``
    spins with none."""
    for _ in range(limit):
        j = load_acquire(ctrl, C_POSTED)
        if j != last:
            return j
        if load_acquire(ctrl, C_STOP) != 0:
            return -1
        cpu_relax()
    return 0


def spins_per_second() -> float:
    """Spins of :func:`wait_posted` per second on this machine (timed once, about a millisecond)."""
    import time

    import numpy as np

    ctrl = np.zeros(C_SIZE, dtype=np.int64)
    wait_posted(ctrl, 0, 10)  # compile / load
    k = 20_000
    t0 = time.perf_counter()
    wait_posted(ctrl, 0, k)
    dt = max(time.perf_counter() - t0, 1e-6)
    return k / dt
