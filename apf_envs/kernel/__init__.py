"""The compiled closed-loop kernel: eq. (3) under eq. (6a)/(6b), and the safe integrator step,
for a batch of states at once (numba).

Its data comes in a few named structures, split as MuJoCo splits ``mjModel`` from ``mjData``:

- ``Model``: what is fixed for a simulation and the same in every env (link lengths, gains,
  pair lists, sphere covers, the shield's family and constants), built once by ``pack``;
- ``World``: what may differ from env to env, each field with a leading axis of N (base
  positions, obstacle poses and sizes, link masses and inertias, and the culling bounds that
  depend on them), built by ``world_of`` and rewritten per env by ``set_world``, so a reset
  can draw a new world (domain randomization) without touching the model;
- ``Config``: the integrator's scalars (scheme, rates, tolerances, sizes);
- ``State``: every env's state, scratch and report arrays (N leading);
- ``Work``: one env's views into its scratch row (kinematics, forces, the factor of M, the
  integrator's stages), so the threads allocate nothing.

One function, :func:`_eval`, computes everything the integrator needs at one state: the
kinematics, the mass matrix, ``C(q, dq) dq``, the shield (eq. (7) over eq. (10) pairs, or
over sphere pairs) with its torque ``tau_avoid = -dW/dq`` of eq. (6b), the policy torque,
``ddq``, the Lyapunov function and the guarded gaps ``D - r``. Each equation is written here
once: the array API (``dynamics``, ``safe_distance``, ``safety``) runs these primitives over
its batch, the built-in shields' ``evaluate`` runs the shield part of ``_eval``
(``_avoidance``, eq. (6b), through :func:`shield_batch`), and the Radau reference integrator
runs ``_eval``. The plain numpy implementation is the tests' oracle (``tests/oracle/``,
the shields' eq. (6b) included); the tests hold the kernel to it at 1e-12.

Every body is a rounded rectangle (``apf_envs.shapes``): its core, the rectangle of its size
less twice its rounding radius ``World.rad``, swept by a disc of that radius (a rectangle,
radius 0; a capsule, half its width; a circle, a point core). The geometry takes the cores
with the radii added and branches on no shape code (``geometry._envelope``, ``_exact``,
``_half_extent``; the obstacle row's ``O_SHAPE`` column is the shape's code, for the record):
a pair takes eq. (10) of the cores with beta and gamma grown by the radii (a circle, the circle
envelope ``safe_distance.circle_safe_distance``) in the apf family, the core's exact distance
less the radius in the sphere family, and the cores' exact distance less the radii in the audit.

Broadphase culling (exact): a pair whose centres are at least ``bound + rho`` apart, with
``bound`` the proven upper bound on its ``r`` (``safe_distance_bound`` with the radii; a
link-circle pair, ``circle_safe_distance_bound``; for sphere pairs of a
link pair, the bounding radii of the two covers), has ``V = 0``, zero gradient and
``D - r >= rho > 0``, so skipping it changes no torque, no potential and no safety decision.

:func:`step_batch` advances every state of a batch by one control period with the
rejection rules of ``integrate`` (``_period``: the implicit scheme and RK4), then writes each
env's report; :func:`arm_report` is the per-arm audit of the envs (exact rectangle distance
by the separating-axis theorem, ``rect_distance``, checked against ``safety``), and
:func:`observe_batch` their observations. Batches of ``PARALLEL_MIN_BATCH`` envs or more run
over threads (numba ``prange``). Each batched kernel is a per-env body (a compiled function of
its own) and a serial and a threaded loop that call it; the loops are written out because numba
caches neither closures nor functions that take other compiled functions as arguments (measured:
both recompile in every process), and a compile in every process is what ``cache=True`` is here
to avoid. The bodies are not inlined into the loops: inlined into a ``prange`` body, the step's
came back with every failed period's status OK (numba 0.68; its state not advanced, its report
a discarded trial's), which the serial loop and ``SyncVectorEnv`` do not (tests/test_vector.py).
On one thread the threaded loop ran as fast as the serial loop (8.2 us per env for the paper
scene's step at N = 1024), on the 2 cores in 4.1 us. Python threads over the serial loop would
save the threaded loop's compile, but they cost more to start than ``prange``: 16.3 against
11.4 us per env at N = 16 (SB3's training batch), 7.2 against 5.8 at N = 64 (measured). Every
njit function is compiled with numpy's error model (``_jit``); the functions that take arrays
and return none borrow them (``_jit(borrow=True)``: no reference counting, which had cost more
than the arithmetic of an evaluation).

The stages, one module each, in the order they import one another: ``common`` (constants,
``_jit``, the structures), ``geometry`` (safe distance, potential, exact distance),
``dynamics`` (kinematics, wrenches, the mass matrix), ``shields`` (the shield families and
eq. (6b)), ``governor`` (the braking governor's blend), ``evaluation`` (``_eval``), ``integrator``
(``_period`` and the batched step),
``packing`` (``pack``, ``world_of``), ``batch`` (the array API's loops), ``audit``
(``arm_report``), ``observation`` (``observe_batch``), ``bound`` (``bind``) and ``aot`` (the
batched loops compiled ahead of time). This package re-exports every name, so ``kernel.X`` is
as before the split.

Compiled at install. ``pip install`` compiles the serial loops of the four batched kernels
ahead of time into one extension module (``aot``, numba's ``pycc``; ``setup.py``), so a fresh
process's envs step without compiling anything: 1.3 s to the first step of a fresh install,
against 46.5 s jitted (docs/speed.md). ``Bound`` (and ``Ahead``, for the three array API loops
a reset calls) takes its entry points where the arguments have their types, and runs the
threaded case as Python threads over them (they release the GIL) while numba's ``prange``
loop compiles on a background thread to replace them (``APF_ENVS_PRANGE``); everything else
(the module-level ``step_batch`` and its peers, a stage edited after the install) is jitted
and cached as below. ``APF_ENVS_AOT=0`` turns the module off.

The on-disk cache across files. numba keys a cached function on its own file's time stamp
only, so a caller cached in one stage would keep running a callee edited in another (numba
issue #1833). That is why the kernel used to be one file. Here every stage caches under a
directory named for the hash of all the stages' sources (``CACHE_KEY``). An edit to any stage
gives a fresh directory, and the previous one is removed. ``tests/test_kernel_cache.py`` edits
a callee in a temporary copy and sees the change in a new process. The base directory is
``NUMBA_CACHE_DIR`` if set, else this package's ``__pycache__`` if writable, else
``~/.cache/apf_envs``.
"""

from __future__ import annotations

import hashlib
import os
import pathlib
import shutil

import numba

STAGES = ("common", "geometry", "dynamics", "shields", "governor", "evaluation", "integrator", "packing", "batch",
          "audit", "observation", "bound", "aot")
_HERE = pathlib.Path(__file__).parent


def _cache_key() -> str:
    h = hashlib.sha256()
    for name in STAGES:
        h.update((_HERE / f"{name}.py").read_bytes())
    return h.hexdigest()[:16]


def _cache_base() -> pathlib.Path:
    if os.environ.get("NUMBA_CACHE_DIR"):
        return pathlib.Path(os.environ["NUMBA_CACHE_DIR"])
    here = _HERE / "__pycache__"
    try:
        here.mkdir(exist_ok=True)
        if os.access(here, os.W_OK):
            return here
    except OSError:
        pass
    return pathlib.Path.home() / ".cache" / "apf_envs"


CACHE_KEY = _cache_key()
CACHE_DIR = _cache_base() / f"apf-kernel-{CACHE_KEY}"
for _old in CACHE_DIR.parent.glob("apf-kernel-*") if CACHE_DIR.parent.is_dir() else ():
    if _old != CACHE_DIR:  # a cache of sources that are gone
        shutil.rmtree(_old, ignore_errors=True)
# numba picks a function's cache directory when it is decorated: set it for the stages only
_saved, numba.config.CACHE_DIR = numba.config.CACHE_DIR, str(CACHE_DIR)
try:
    from .common import (  # noqa: F401
        APF, AUDIT_SLACK, BRAKE, CAPSULE, CIRCLE, Config, _copy, COULOMB_SPEED, FLOOR_ROUNDING, IMPEDANCE, IMPLICIT,
        _jit, Kin, Model, NO_SHIELD, O_COS, O_LAG, O_LEN, O_SHAPE, O_SIN, O_SPEED, O_WID, O_X, O_Y, OBS_COLUMNS, OK,
        OUT_ACTIVE, OUT_KE, OUT_W, PARALLEL_MIN_BATCH, RECTANGLE, RK4, SPHERES, ST_ACCEPTED, ST_BLEND, ST_BRAKE_DEMAND,
        ST_EVALUATIONS, ST_MIN_GAP, ST_REJECTED, State, _threads, TORQUE, UNSAFE, Work, World, _world_row,
        governor_arm_columns, governor_columns, G_ALPHA, G_BLEND, G_JOINT_BLEND, G_JOINT_MARGIN, G_KAPPA, G_KAPPA_NET,
        G_KE_SWITCH,
        G_KMAX, G_MARGIN, GV_BRAKE, GV_DEMAND, GV_LAMBDA, GV_MIN, GV_ON
    )
    from .geometry import (  # noqa: F401
        _body, _circle_safe_distance, _circle_safe_distance_grad, _core, _corners, _direction, _envelope,
        _envelope_grad, _exact, _half_extent, _point_rectangle, _potential, _pow, rect_distance, _safe_distance,
        _safe_distance_grad, _segment_d2, _SIGNS, _sphere_obstacle, _varrho, _varrho_only
    )
    from .dynamics import _centre_forces, _kinematics, _mass_block, _new_kin, _wrench  # noqa: F401
    from .shields import _apf, _avoidance, _joint_limits, _note, _spheres  # noqa: F401
    from .governor import _clearances, _govern_terms, _stop_time, _stopping  # noqa: F401
    from .evaluation import _accel, _all_finite, _arm_norms, _eval, _merge_peaks, _state_terms  # noqa: F401
    from .integrator import (  # noqa: F401
        _carve, eval_batch, EvalOut, _fill_report, H_ACTIVE, H_HDAMP, H_KE, H_VALID, H_W, _HEAD, _period,
        _period_at, report_batch, _report_parallel, _report_serial, _reset_at, scratch_size, shield_batch, ShieldOut,
        step_batch, _step_parallel, _step_serial, _take
    )
    from .packing import pack, set_world, _world_fields, world_of  # noqa: F401
    from .batch import (  # noqa: F401
        _arm_kin, _certified_floor, certified_floor_ufunc, chain_bias, chain_kinematics, chain_mass_matrix,
        chain_wrench, circle_safe_distance_batch, point_rectangle_batch, potential_batch, rectangle_distance_batch,
        safe_distance_batch
    )
    from .audit import (  # noqa: F401
        _arm_report, arm_report, _arm_report_parallel, _arm_report_serial, Audit, audit_of, AuditData, CLEARANCE, ERROR,
        EXACT, FLOOR, GUARDED, HOLDS, MOUNT, REPORT_COLUMNS, SHIELD_TORQUE, SPEED
    )
    from .observation import (  # noqa: F401
        F_CLEARANCE, F_COS_GOAL, F_COS_PHI, F_COS_Q, F_DQ, F_ERROR, F_SIN_GOAL, F_SIN_PHI, F_SIN_Q, F_X, F_Y, _fill,
        ObsData, _observe, observe_batch, _observe_parallel, _observe_serial, ObsIndex
    )
    from .bound import Ahead, bind, Bound  # noqa: F401
finally:
    numba.config.CACHE_DIR = _saved
del _saved
# the array API's loops an env's reset calls: compiled ahead of time where the types match (``aot``)
rectangle_distance_batch = Ahead("rectangle_distance_batch", rectangle_distance_batch)
safe_distance_batch = Ahead("safe_distance_batch", safe_distance_batch)
chain_kinematics = Ahead("chain_kinematics", chain_kinematics)
