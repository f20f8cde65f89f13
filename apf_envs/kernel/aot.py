"""The path an env steps on, compiled ahead of time at install: no compile in a fresh process.

numba compiles the kernel's call tree on the first step of every fresh process with an empty
cache: 46 to 61 s for ``gym.make`` + reset + step, 83 to 122 s for a native vector env
(measured; 30 s of 53 in LLVM, the rest numba's typing and lowering). Every new user, CI run
and cluster worker paid it. ``setup.py`` runs :func:`build` at install (about 80 s), which
compiles the serial loops of the four batched kernels (``step``, ``report``, ``arm_report``,
``observe``; ``bound.bind``) and the three array API loops a reset calls into one extension
module with numba's ahead-of-time compiler (``numba.pycc``). :func:`load` imports it.
``bound.Bound`` and ``bound.Ahead`` call its entry points when the arguments have the types
they were compiled for (:func:`entry_types`, :func:`array_types`: every structure's field
types written out; a test holds them to ``numba.typeof`` of every configuration's own), and
numba's jitted functions otherwise, so a different type costs a compile, never a wrong answer.

The compiled code is the same functions' (each entry point is a one-line call of the jitted
function, which keeps its own options: numpy's error model, no reference counting where it
borrows). The tests compare it with the jitted path bit for bit.

The module's name carries ``CACHE_KEY``, the hash of every stage's source, and the CPU it is
compiled for: by default this machine's model and features, as numba's jitted code is, with a
hash of them in the name, so a machine with another CPU that shares the install does not load
it; ``APF_ENVS_AOT_CPU=generic`` at install compiles for any x86-64. After an edit to a stage,
:func:`load` finds no module of that name and the kernel runs jitted (cached as before) until
the next install, or ``python -m apf_envs.kernel.aot``, builds it again. No module is built
where numba has no ``pycc`` or the build fails (no C compiler): then everything runs jitted.
``APF_ENVS_AOT=0`` turns the module off.

numba's ``prange`` loops cannot be compiled ahead of time. The entry points release the GIL,
so the threaded case starts as Python threads over them, and the ``prange`` loop compiles on
a background thread to replace them (``bound.Bound``, ``APF_ENVS_PRANGE``).
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import os
import pathlib
from numba import types


_CODES = {"i": types.int64, "f": types.float64, "b": types.boolean}
_ARRAYS = {"i": types.int64, "f": types.float64, "g": types.float32, "b": types.boolean}


def _types(spec: str) -> list:
    """numba types of a space-separated spec: ``i``, ``f``, ``b`` a scalar int64, float64 or
    bool; ``f2`` a C-contiguous float64 array of 2 dimensions (``i`` int64, ``g`` float32,
    ``b`` bool)."""
    return [_CODES[s] if len(s) == 1 else types.Array(_ARRAYS[s[0]], int(s[1:]), "C") for s in spec.split()]


def _tuple(cls, spec: str):
    fields = _types(spec)
    if len(fields) != len(cls._fields):
        raise AssertionError(f"{cls.__name__}: {len(fields)} types for {len(cls._fields)} fields")
    return types.NamedTuple(fields, cls)


@functools.cache
def entry_types() -> dict:
    """name -> the argument types each batched kernel's entry point is compiled for: the
    types of the envs' own structures (``tests/test_aot.py`` holds them to ``numba.typeof``)."""
    from .audit import Audit, AuditData
    from .common import Config, Model, State, World
    from .observation import ObsData, ObsIndex

    mask = types.Array(types.boolean, 1, "C")
    model = _tuple(Model, "i1 f1 f1 f1 i2 i1 f1 f1 i2 i1 f1 i2 i2 i f f f f2 f b b f f b b b f")
    world = _tuple(World, "f3 f3 f3 f2 f2 f2 f2 f2 f2 f3 f3 f2 f2 f2")
    cfg = _tuple(Config, "i i i f i f i i i b f b f i")
    state = _tuple(State, "f2 f2 f1 f2 i2 f2 f2 i1 f2 f2 f2 f2 f2 f2 f2 f2")
    audit = _tuple(Audit, "i2 f1 i2 i i2 b b f")
    audit_data = _tuple(AuditData, "f2 f2 f2 f2 f2 f1 f3 i2")
    obs_index = _tuple(ObsIndex, "i2 i2 f f")
    obs_data = _tuple(ObsData, "f2 f2 f2 g2 g2")
    return {"step": (mask, model, world, cfg, state), "report": (mask, model, world, cfg, state),
            "arm_report": (mask, model, world, audit, audit_data), "observe": (mask, model, world, obs_index, obs_data)}


@functools.cache
def array_types() -> dict:
    """name -> the argument types of the array API's loops that an env's reset calls (its start
    and goal checks), compiled too: their inputs typed read-only (a writable array is accepted
    as one), their outputs writable (``bound.Ahead`` compares with the arguments' types)."""
    f1, f2, f3 = (types.Array(types.float64, n, "C", readonly=True) for n in (1, 2, 3))
    o1, o2, o3 = (types.Array(types.float64, n, "C") for n in (1, 2, 3))
    return {"rectangle_distance_batch": (f2, f1, f2, f2, f1, f2, o1),
            "safe_distance_batch": (f2, f1, f2, f2, f1, f2, types.float64, types.float64, types.boolean, o2),
            "chain_kinematics": (f2, f1, f2, o3, o3, o2, o3)}


def _entries():
    """name -> the jitted function each entry point calls: the batched kernels' serial loops,
    then the array API's loops."""
    from .audit import _arm_report_serial
    from .batch import chain_kinematics, rectangle_distance_batch, safe_distance_batch
    from .integrator import _report_serial, _step_serial
    from .observation import _observe_serial

    return {"step": _step_serial, "report": _report_serial, "arm_report": _arm_report_serial,
            "observe": _observe_serial, "rectangle_distance_batch": rectangle_distance_batch,
            "safe_distance_batch": safe_distance_batch, "chain_kinematics": chain_kinematics}


def _caller(fn, n):
    """A one-line function of n arguments calling fn (compiled with fn's own options)."""
    names = ", ".join(f"a{i}" for i in range(n))
    space = {"fn": fn}
    exec(f"def entry({names}):\n    fn({names})\n", space)
    return space["entry"]


def host_cpu() -> tuple[str, str]:
    """This machine's CPU model and ISA features, as LLVM names them (what numba's jitted code is
    compiled for)."""
    import llvmlite.binding as llvm

    return llvm.get_host_cpu_name(), llvm.get_host_cpu_features().flatten()


def build(directory: str | os.PathLike, cpu: str | None = None) -> pathlib.Path:
    """Compile every entry point into ``directory/module_name()`` (an extension module) and return
    its path. cpu: ``"host"`` (the default, or ``APF_ENVS_AOT_CPU``), code for this machine's CPU
    model and features, as numba's jitted code is, which :func:`load` takes on the same CPU only
    (a machine without one of the features would fault); ``"generic"``, code for any x86-64 (10
    to 15 % slower for a single env, measured). The module's name says which (``module_name``).
    Raises ImportError where numba has no ``pycc``."""
    from numba.core import codegen
    from numba.pycc import CC, compiler

    cpu = _cpu(cpu)

    class _Flags(compiler.Flags):  # the entry points release the GIL (the threaded loops)
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self.release_gil = True
            self.error_model = "numpy"

    model, features = host_cpu()
    cc = CC(module_name(cpu))
    cc.output_dir = str(directory)
    cc.verbose = False
    cc.target_cpu = model if cpu == "host" else ""
    signatures = {**entry_types(), **array_types()}
    for name, fn in _entries().items():
        cc.export(name, types.void(*signatures[name]))(_caller(fn, len(signatures[name])))
    saved = compiler.Flags, codegen.AOTCPUCodegen._customize_tm_features
    compiler.Flags = _Flags
    if cpu == "host":  # the host's features too, not only its model's (a virtual machine may lack some)
        codegen.AOTCPUCodegen._customize_tm_features = lambda self: features
    try:
        cc.compile()
    finally:
        compiler.Flags, codegen.AOTCPUCodegen._customize_tm_features = saved
    built = pathlib.Path(directory) / cc.output_file
    for old in built.parent.glob("_aot_*"):  # modules of sources that are gone
        if old != built:
            old.unlink()
    return built


def _cpu(cpu):
    cpu = cpu or os.environ.get("APF_ENVS_AOT_CPU", "host")
    if cpu not in ("host", "generic"):
        raise ValueError(f"APF_ENVS_AOT_CPU must be 'host' or 'generic', got {cpu!r}")
    return cpu


def module_name(cpu: str | None = None) -> str:
    """The module's name: ``_aot_``, ``CACHE_KEY`` and the CPU it is compiled for (a hash of
    ``host_cpu()``, or ``generic``)."""
    from . import CACHE_KEY  # the package's (set before it imports this module)

    target = "generic" if _cpu(cpu) == "generic" else hashlib.sha256(" ".join(host_cpu()).encode()).hexdigest()[:8]
    return f"_aot_{CACHE_KEY}_{target}"


def load():
    """The compiled module of these sources for this CPU (else the generic one), or None (not
    built, or built from other sources or for another CPU)."""
    if os.environ.get("APF_ENVS_AOT", "1") == "0":
        return None
    for cpu in ("host", "generic"):
        try:
            return importlib.import_module(f"{__package__}.{module_name(cpu)}")
        except ImportError:
            pass
    return None


if __name__ == "__main__":  # python -m apf_envs.kernel.aot: rebuild in place after an edit to a stage
    print(build(pathlib.Path(__file__).parent))
