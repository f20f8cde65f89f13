"""Binding a batched kernel to its argument types (``Bound``, ``bind``): the owner calls the
compiled entry point directly, skipping numba's dispatcher.
"""

from __future__ import annotations

from .common import PARALLEL_MIN_BATCH, _threads
from .integrator import _report_parallel, _report_serial, _step_parallel, _step_serial
from .audit import _arm_report_parallel, _arm_report_serial
from .observation import _observe_parallel, _observe_serial


class Bound:
    """A batched kernel (its serial and threaded loops) called through the compiled entry
    points, each bound to the argument types of its first call.

    numba's dispatcher types every argument on every call: for these NamedTuple arguments
    that costs about 11 us a call (docs/speed.md), a twentieth of a single env's step. An
    owner (a simulator, an env core) holds one ``Bound`` per kernel and passes arguments of
    the same types on every call, its own arrays; the module-level ``step_batch`` and its
    peers go through the dispatcher and take any types."""

    __slots__ = ("name", "_loops", "_entries")

    def __init__(self, name, serial, parallel):
        self.name = name
        self._loops = (serial, parallel)
        self._entries = [None, None]

    def __reduce__(self):  # pickle and copy by name; the copy binds afresh
        return bind, (self.name,)

    def __call__(self, mask, *args):
        k = int(mask.shape[0] >= PARALLEL_MIN_BATCH and _threads(mask))
        entry = self._entries[k]
        if entry is None:
            fn = self._loops[k]
            types = tuple(fn.typeof_pyval(a) for a in (mask,) + args)
            fn.compile(types)
            entry = self._entries[k] = fn.overloads[types].entry_point
        entry(mask, *args)


def bind(name: str) -> Bound:
    """A ``Bound`` of a batched kernel: ``"step"`` (``step_batch``), ``"report"``
    (``report_batch``), ``"arm_report"`` or ``"observe"`` (``observe_batch``)."""
    loops = {"step": (_step_serial, _step_parallel), "report": (_report_serial, _report_parallel),
             "arm_report": (_arm_report_serial, _arm_report_parallel),
             "observe": (_observe_serial, _observe_parallel)}
    if name not in loops:
        raise ValueError(f"no batched kernel {name!r}; accepted: {sorted(loops)}")
    return Bound(name, *loops[name])
