"""Binding a batched kernel to its argument types (``Bound``, ``bind``): the owner calls the
compiled entry point directly, skipping numba's dispatcher; the entry point compiled ahead of
time (``aot``) where the arguments have its types.
"""

from __future__ import annotations

import concurrent.futures
import os
import queue
import threading
import warnings

import numba
import numpy as np

from . import aot
from .common import PARALLEL_MIN_BATCH, _threads
from .integrator import _report_parallel, _report_serial, _step_parallel, _step_serial
from .audit import _arm_report_parallel, _arm_report_serial
from .observation import _observe_parallel, _observe_serial

_AOT = aot.load()
# Python threads pay off from this many envs: a hand-off to a thread and back costs 60 to 100 us
# on this machine (GIL and futex wake-ups; numba's own pool does without), so below it the serial
# entry point is faster (measured, paper scene, 2 cores: 22.7 serial, 20.7 threaded us per env at
# N = 128; 47 serial, 91 to 112 threaded at N = 16; docs/speed.md)
THREADS_MIN_BATCH = 128
_POOL: list = []
_POOL_LOCK = threading.Lock()
_COMPILES: list = []  # the background compile thread's queue of jobs, once started
PRANGE = ("later", "now", "never")  # APF_ENVS_PRANGE: when the threaded case binds numba's prange loop


def _pool() -> concurrent.futures.ThreadPoolExecutor:
    with _POOL_LOCK:
        if not _POOL:
            _POOL.append(concurrent.futures.ThreadPoolExecutor(max(1, numba.config.NUMBA_NUM_THREADS - 1),
                                                               thread_name_prefix="apf-kernel"))
        return _POOL[0]


class _Threaded:
    """A serial entry point that releases the GIL, run over ``NUMBA_NUM_THREADS`` threads from
    ``THREADS_MIN_BATCH`` masked envs: the masked envs split in contiguous chunks, one mask each
    (every env's rows are its own, so the result is the serial loop's bit for bit)."""

    __slots__ = ("entry",)

    def __init__(self, entry):
        self.entry = entry

    def __call__(self, mask, *args):
        n = numba.config.NUMBA_NUM_THREADS
        idx = np.flatnonzero(mask)
        if n < 2 or idx.shape[0] < THREADS_MIN_BATCH:
            self.entry(mask, *args)
            return
        masks = []
        for part in np.array_split(idx, n):
            m = np.zeros_like(mask)
            m[part] = True
            masks.append(m)
        futures = [_pool().submit(self.entry, m, *args) for m in masks[1:]]
        self.entry(masks[0], *args)
        for f in futures:
            f.result()


class Bound:
    """A batched kernel (its serial and threaded loops) called through the compiled entry
    points, each bound to the argument types of its first call.

    numba's dispatcher types every argument on every call: for these NamedTuple arguments
    that costs about 11 us a call (docs/speed.md), a twentieth of a single env's step. An
    owner (a simulator, an env core) holds one ``Bound`` per kernel and passes arguments of
    the same types on every call, its own arrays; the module-level ``step_batch`` and its
    peers go through the dispatcher and take any types.

    Where the module compiled ahead of time is installed and the arguments have its types
    (``aot.entry_types``), the serial entry point is the module's: nothing is compiled. The
    threaded case (``PARALLEL_MIN_BATCH`` envs or more) starts as Python threads over it, and
    ``APF_ENVS_PRANGE`` says what follows (``PRANGE``): ``"later"`` (the default), numba's
    ``prange`` loop compiles on a background thread (about 110 s once per machine, cached; the
    process steps meanwhile) and replaces the threads when it is done, as it is 1.1 to 1.8
    times faster per env from 16 envs (docs/speed.md); ``"now"``, it compiles before the first
    step; ``"never"``, the threads stay. Every choice gives the same results bit for bit."""

    __slots__ = ("name", "_loops", "_entries")

    def __init__(self, name, serial, parallel):
        self.name = name
        self._loops = (serial, parallel)
        self._entries = [None, None]

    def __reduce__(self):  # pickle and copy by name; the copy binds afresh
        return bind, (self.name,)

    @property
    def ahead_of_time(self) -> bool | None:
        """Whether the bound entry points are the ones compiled ahead of time (None: not bound yet)."""
        entry = self._entries[0] or self._entries[1]
        return None if entry is None else isinstance(entry, _Threaded) or entry is getattr(_AOT, self.name, None)

    def __call__(self, mask, *args):
        k = int(mask.shape[0] >= PARALLEL_MIN_BATCH and _threads(mask))
        entry = self._entries[k]
        if entry is None:
            entry = self._entries[k] = self._bind(k, (mask,) + args)
        entry(mask, *args)

    def _bind(self, k, args):
        fn = self._loops[k]
        types = tuple(fn.typeof_pyval(a) for a in args)
        prange = os.environ.get("APF_ENVS_PRANGE", "later")
        if prange not in PRANGE:
            raise ValueError(f"APF_ENVS_PRANGE must be one of {PRANGE}, got {prange!r}")
        if _AOT is not None and types == aot.entry_types()[self.name] and not (k and prange == "now"):
            entry = getattr(_AOT, self.name)
            if not k:
                return entry
            if prange == "later":
                _compile_later(self, k, fn, types)
            return _Threaded(entry)
        fn.compile(types)
        return fn.overloads[types].entry_point


def _compile_later(owner: Bound, k: int, fn, types):
    """Compile fn for types on the background compile thread (one, in order), then make it
    owner's entry point k (a list item's assignment: atomic)."""
    with _POOL_LOCK:
        if not _COMPILES:
            _COMPILES.append(queue.Queue())
            threading.Thread(target=_compile_loop, args=(_COMPILES[0],), daemon=True,
                             name="apf-kernel-compile").start()
    _COMPILES[0].put((owner, k, fn, types))


def _compile_loop(jobs: queue.Queue):
    while True:
        owner, k, fn, types = jobs.get()
        try:
            fn.compile(types)
            owner._entries[k] = fn.overloads[types].entry_point
        except Exception as exc:  # the module's threads stay bound: slower, as correct
            warnings.warn(f"the threaded {owner.name} loop did not compile ({exc!r}); the module's threads run it",
                          RuntimeWarning, stacklevel=1)
        finally:
            jobs.task_done()


def settle():
    """Wait for the background compiles of the threaded loops to finish (a benchmark's warm-up)."""
    if _COMPILES:
        _COMPILES[0].join()


def _forget_threads():
    """In a forked child: the parent's threads are gone, so its pool and compile queue are too."""
    _POOL.clear()
    _COMPILES.clear()


# A fork waits for the background compile: a child would otherwise inherit numba's compiler lock
# held by a thread it does not have, and hang at its first compile (tests/test_aot.py; the names
# are looked up at each fork, so the test's mutant can take them out)
os.register_at_fork(before=lambda: settle(), after_in_child=lambda: _forget_threads())


class Ahead:
    """An array API loop (``kernel.rectangle_distance_batch``, ``safe_distance_batch``,
    ``chain_kinematics``) that calls its entry point compiled ahead of time where the arguments
    have its types (``aot.array_types``: inputs of any writability, outputs writable, every array
    C-contiguous float64), and the jitted function otherwise; any other attribute is the jitted
    function's (``py_func``, ``signatures``)."""

    __slots__ = ("_jitted", "_entry", "_types")

    def __init__(self, name, jitted):
        self._jitted = jitted
        self._entry = getattr(_AOT, name, None)
        self._types = aot.array_types()[name]

    def __getattr__(self, attr):
        return getattr(self._jitted, attr)

    def __call__(self, *args):
        if self._entry is not None and len(args) == len(self._types):
            for a, t in zip(args, self._types):
                got = numba.typeof(a)
                if isinstance(got, numba.types.Array) and t.mutable is False:
                    got = got.copy(readonly=True)
                if got != t:
                    break
            else:
                return self._entry(*args)
        return self._jitted(*args)


def bind(name: str) -> Bound:
    """A ``Bound`` of a batched kernel: ``"step"`` (``step_batch``), ``"report"``
    (``report_batch``), ``"arm_report"`` or ``"observe"`` (``observe_batch``)."""
    loops = {"step": (_step_serial, _step_parallel), "report": (_report_serial, _report_parallel),
             "arm_report": (_arm_report_serial, _arm_report_parallel),
             "observe": (_observe_serial, _observe_parallel)}
    if name not in loops:
        raise ValueError(f"no batched kernel {name!r}; accepted: {sorted(loops)}")
    return Bound(name, *loops[name])
