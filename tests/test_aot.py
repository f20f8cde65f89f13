"""The kernel compiled ahead of time (``apf_envs.kernel.aot``, built by ``pip install``): its entry
points have the envs' own argument types, the envs run through it, and it gives the jitted
path's results bit for bit, serial and over threads."""

import os

import gymnasium as gym
import numba
import numpy as np
import pytest

import apf_envs  # noqa: F401 (registers the envs)
from apf_envs.kernel import aot, bound

from test_capsule import capsule_scene

ID = "apf_envs/PlanarArms-v0"
CONFIGS = {
    "paper apf": {},
    "spheres": dict(shield="spheres"),
    "no shield": dict(shield=None),
    "torque, limits, governor": dict(control="torque", limits=True, governor="braking"),
    "8x6": dict(scene="arms8x6"),
    "capsules": dict(scene=capsule_scene()),
    "disturbed, mismatched, noisy": dict(disturbance=dict(kind="uniform", magnitude=0.5),
                                         mismatch=dict(mass_scale=(0.9, 1.1)), noise=dict(est_q=0.005)),
    "cbf": dict(shield="cbf", control="torque"),
}
needs_module = pytest.mark.skipif(os.environ.get("APF_ENVS_AOT") == "0", reason="APF_ENVS_AOT=0 turns the module off")


def _rollout(steps=60, num_envs=None, seed=3, **kwargs):
    """Every array an env returns over ``steps`` steps of seeded random actions."""
    if num_envs is None:
        env = gym.make(ID, **kwargs)
    else:
        env = gym.make_vec(ID, num_envs=num_envs, vectorization_mode="vector_entry_point", **kwargs)
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    out = [obs]
    for _ in range(steps):
        obs, reward, term, trunc, info = env.step(env.action_space.sample())
        out += [obs, np.asarray(reward), np.asarray(term), np.asarray(trunc)]
        out += [np.asarray(v) for _, v in sorted(info.items()) if isinstance(v, (np.ndarray, float, bool, int))]
        if num_envs is None and (term or trunc):
            obs, _ = env.reset()
    env.close()
    return out


def _stepped_kernel(kwargs):
    """The step kernel of an env stepped once."""
    env = gym.make(ID, **kwargs)
    env.reset(seed=0)
    env.step(env.action_space.sample())
    return env.unwrapped._task.sim._step_kernel


def _jitted(monkeypatch):
    """Bounds made from here on take numba's jitted loops."""
    monkeypatch.setattr(bound, "_AOT", None)


@needs_module
def test_the_module_of_these_sources_is_built():
    """``pip install`` builds it (setup.py); after an edit to a stage, ``python -m
    apf_envs.kernel.aot`` builds it again."""
    assert aot.load() is not None, (f"no {aot.module_name()} in apf_envs/kernel: run `pip install -e .` or "
                                    "`python -m apf_envs.kernel.aot`")


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_entry_types_are_the_envs_own(name, monkeypatch):
    """Every kernel every configuration binds has exactly the types the module is compiled for,
    so no env falls back to a compile (a fallback would be correct, and slow to start)."""
    seen = []
    original = bound.Bound._bind

    def record(self, k, args):
        seen.append((self.name, tuple(numba.typeof(a) for a in args)))
        return original(self, k, args)

    monkeypatch.setattr(bound.Bound, "_bind", record)
    _rollout(steps=2, **CONFIGS[name])
    _rollout(steps=2, num_envs=2, **CONFIGS[name])
    assert {n for n, _ in seen} >= {"step", "report", "observe"}
    expected = aot.entry_types()
    for kernel_name, types in seen:
        assert types == expected[kernel_name], kernel_name


@needs_module
@pytest.mark.parametrize("name", ["paper apf", "torque, limits, governor", "capsules", "disturbed, mismatched, noisy"])
def test_module_equals_the_jitted_loops_bit_for_bit(name, monkeypatch):
    ahead = _rollout(**CONFIGS[name])
    assert _stepped_kernel(CONFIGS[name]).ahead_of_time
    _jitted(monkeypatch)
    assert _stepped_kernel(CONFIGS[name]).ahead_of_time is False
    jitted = _rollout(**CONFIGS[name])
    assert len(ahead) == len(jitted)
    for a, j in zip(ahead, jitted):
        np.testing.assert_array_equal(a, j)


@needs_module
def test_threads_over_the_module_equal_its_serial_loop(monkeypatch):
    """At THREADS_MIN_BATCH envs the step, report, audit and observation run over Python
    threads, each on its own envs' rows: bit for bit the serial entry points' result, under
    torque limits and full push, in periods that fail, fall back and run unguarded too (the
    threaded-loop bug of issue 23 hid in those)."""
    from test_vector import LIMITED, _full_push, assert_info_equal, native

    monkeypatch.setattr(numba.config, "NUMBA_NUM_THREADS", 2)
    monkeypatch.setenv("APF_ENVS_PRANGE", "never")  # the threads throughout
    n = bound.THREADS_MIN_BATCH + 64  # threaded while up to 64 envs end their episodes (autoreset)
    handed = []
    pool = bound._pool
    monkeypatch.setattr(bound, "_pool", lambda: handed.append(1) or pool())

    def run():
        env = native(n, **LIMITED)
        out = [env.reset(seed=3)]
        out += [env.step(a) for a in _full_push(n, 25, env.single_action_space.shape[0], seed=5)]
        env.close()
        return out

    threaded = run()
    assert len(handed) >= 3 * 25  # the step, the audit and the observation of every step over threads
    monkeypatch.setattr(bound, "THREADS_MIN_BATCH", 10 * n)  # the serial entry points alone
    serial = run()
    np.testing.assert_array_equal(threaded[0][0], serial[0][0])
    events = 0
    for a, b in zip(threaded[1:], serial[1:]):
        for x, y in zip(a[:4], b[:4]):
            np.testing.assert_array_equal(x, y)
        assert_info_equal(a[4], b[4])
        events += int(a[4]["fallback"].sum() + a[4]["unguarded"].sum())
    assert events > 0, "the run must reach periods that fall back or run unguarded"


FRESH = """
import gymnasium as gym
from numba.core import event
import apf_envs
compiled = []
class Listener(event.Listener):
    def on_start(self, ev):
        pass
    def on_end(self, ev):
        compiled.append(ev.data["dispatcher"].py_func.__qualname__)
event.register("numba:compile", Listener())
for env in (gym.make("apf_envs/PlanarArms-v0"),
            gym.make_vec("apf_envs/PlanarArms-v0", num_envs={n}, vectorization_mode="vector_entry_point")):
    env.reset(seed=0)
    env.step(env.action_space.sample())
print(compiled)
"""


@needs_module
def test_a_fresh_process_compiles_nothing_to_step(tmp_path):
    """With an empty numba cache, making, resetting and stepping the Gymnasium env and the
    native vector env (serial, and over threads) compiles no function: every compiled call of
    that path is the module's."""
    import subprocess
    import sys

    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path), NUMBA_NUM_THREADS="2", APF_ENVS_PRANGE="never")
    out = subprocess.run([sys.executable, "-c", FRESH.format(n=bound.THREADS_MIN_BATCH)], env=env,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "[]"


@needs_module
def test_array_api_entry_points_equal_the_jitted_loops():
    """The array API's loops (``kernel.Ahead``) give the jitted functions' results bit for bit,
    from the module where the types match (read-only broadcast inputs included) and jitted where
    they do not (a strided input)."""
    from apf_envs import kernel

    rng = np.random.default_rng(0)
    B = 500
    CA, CB = rng.uniform(-1, 1, (B, 2)), rng.uniform(-1, 1, (B, 2))
    AA, AB = rng.uniform(-np.pi, np.pi, B), rng.uniform(-np.pi, np.pi, B)
    SA = np.stack([rng.uniform(0.2, 1, B), rng.uniform(0.05, 0.2, B), np.zeros(B)], -1)
    SB = np.broadcast_to(np.array([0.3, 0.1, 0.05]), (B, 3))  # read-only
    for fn, args, out in [
        (kernel.rectangle_distance_batch, (CA, AA, SA, CB, AB, SB), np.empty(B)),
        (kernel.safe_distance_batch, (CA, AA, SA, CB, AB, SB, 0.1, 0.1, True), np.empty((B, 6))),
    ]:
        assert isinstance(fn, bound.Ahead) and fn._entry is not None
        ahead, jitted = out.copy(), out.copy()
        fn(*args, ahead)
        fn._jitted(*args, jitted)
        np.testing.assert_array_equal(ahead, jitted)
        strided = (np.asfortranarray(CA),) + args[1:]  # not C-contiguous: the jitted function
        again = out.copy()
        fn(*strided, again)
        np.testing.assert_array_equal(again, jitted)
    Q = rng.uniform(-np.pi, np.pi, (B, 3))
    lengths, base = np.array([0.5, 0.4, 0.3]), np.array([[0.1, 0.2]])
    outs = [np.empty((B, 4, 2)), np.empty((B, 3, 2)), np.empty((B, 3)), np.empty((B, 3, 2))]
    ahead, jitted = [o.copy() for o in outs], [o.copy() for o in outs]
    kernel.chain_kinematics(Q, lengths, base, *ahead)
    kernel.chain_kinematics._jitted(Q, lengths, base, *jitted)
    for a, j in zip(ahead, jitted):
        np.testing.assert_array_equal(a, j)


@needs_module
def test_the_prange_loop_compiled_later_takes_over_bit_for_bit(monkeypatch):
    """By default (``APF_ENVS_PRANGE=later``) 16 envs start on the module's entry points and
    numba's threaded loop compiles on a background thread; once it is done (``bound.settle``)
    the step runs it, and the run equals one that never leaves the module, bit for bit."""
    kwargs = dict(control="torque", limits=True, governor="braking")
    monkeypatch.setenv("APF_ENVS_PRANGE", "never")
    never = _rollout(steps=30, num_envs=16, **kwargs)
    monkeypatch.setenv("APF_ENVS_PRANGE", "later")
    env = gym.make_vec(ID, num_envs=16, vectorization_mode="vector_entry_point", **kwargs)
    env.reset(seed=0)
    env.step(env.action_space.sample())
    step = env.unwrapped._task.sim._step_kernel
    assert isinstance(step._entries[1], bound._Threaded)  # the module's, while the loop compiles
    bound.settle()
    assert not isinstance(step._entries[1], bound._Threaded)  # the prange loop took over
    later = _rollout(steps=30, num_envs=16, **kwargs)
    for a, b in zip(never, later):
        np.testing.assert_array_equal(a, b)


def test_a_bad_prange_setting_is_refused(monkeypatch):
    monkeypatch.setenv("APF_ENVS_PRANGE", "sometimes")
    with pytest.raises(ValueError, match="APF_ENVS_PRANGE must be one of"):
        _rollout(steps=1, num_envs=16)


FORK = """
import os, sys, time
import numpy as np
import gymnasium as gym
import apf_envs
from apf_envs import kernel
env = gym.make_vec("apf_envs/PlanarArms-v0", num_envs=16, vectorization_mode="vector_entry_point")
env.reset(seed=0)
env.step(env.action_space.sample())  # the prange loops start compiling in the background
pid = os.fork()
if pid == 0:  # a compile of its own (potential_batch is not in the module) and a step
    out = np.empty((1, 3))
    kernel.potential_batch(np.array([0.5]), np.array([0.1]), np.array([1.0]), out)
    env.step(env.action_space.sample())
    os._exit(0 if out[0, 0] > 0 else 1)
deadline = time.monotonic() + 400
while time.monotonic() < deadline:
    done, status = os.waitpid(pid, os.WNOHANG)
    if done:
        print("child", os.waitstatus_to_exitcode(status))
        sys.exit(0)
    time.sleep(0.2)
os.kill(pid, 9)
print("child hung")
"""


@needs_module
def test_a_fork_during_the_background_compile_does_not_hang_the_child(tmp_path):
    """With an empty cache the background compile holds numba's compiler lock for a minute or
    more; a process forked then (a fork-context AsyncVectorEnv) must not inherit it held: the
    fork waits for the compile, and the child compiles and steps. (Without the fork hook the
    child hung, killed after 400 s.) numba's workqueue threading layer: GNU OpenMP's ends a
    child forked after any ``prange`` use ("fork() called from a process already using GNU
    OpenMP"), numba's own limit, with or without the module."""
    import subprocess
    import sys

    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path), NUMBA_NUM_THREADS="2", APF_ENVS_PRANGE="later",
               NUMBA_THREADING_LAYER="workqueue")
    out = subprocess.run([sys.executable, "-c", FORK], env=env, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "child 0"
