"""Env speed and memory against Gymnasium's Reacher-v5 (a benchmark, not a test).

Run ``python benchmarks/bench_envs.py`` (a minute or two with the defaults), or
``python benchmarks/bench_envs.py --quick`` for a smoke run (0.5 s per case, vector N of
1 and 64 only). ``--cases paper,reacher`` runs the cases whose name contains one of the
comma-separated words (or matches one of them as a glob, ``'*-vec-*'``); ``--list`` prints
the case names. ``--audit {on,off,both}`` sets ``exact_audit`` for our envs (default
``on``, the env default).

Prints a header (CPU, cores, versions), then one markdown table row per case: the env, the
API, N (envs stepped together), env steps/s (summed over the N envs), simulated seconds
per wall second (env steps/s times the env's simulated seconds per env step), that figure
divided by the matching Reacher-v5 figure (equal simulated time; the footnotes say which
Reacher row each row is compared with), and memory per env. Cases:

* Gymnasium ``Reacher-v5`` (MuJoCo; ``env.unwrapped.dt`` = 0.02 s per step): ``gym.make``
  and ``gym.make_vec(..., vectorization_mode="sync")`` at N = 8 and 64.
* PettingZoo MPE ``simple_spread_v3`` from ``mpe2`` (``simple_spread_v4`` from mpe2 1.2; the
  parallel API, its default discrete actions; ``env.unwrapped.world.dt`` = 0.1 s per step).
* Ours, ``apf_envs/PlanarArms-v0`` with uniform random actions on ``scene="paper"`` (2 arms
  x 4 links, ``task="random"``) and ``scene="arms8x6"`` (8 arms x 6 links, its preset start
  and goals, ``task="paper"``: uniform joint sampling finds no collision-free configuration
  of 48 links in 10^4 draws), ``config.ctrl_dt`` = 0.01 s per step:
  the PettingZoo parallel env, the Gymnasium env (``gym.make``), and the native vector env
  (``gym.make_vec(..., vectorization_mode="vector_entry_point")``) at N = 1, 64 and 1024.

A case that cannot run (MuJoCo or mpe2 missing, a scene preset or the vector entry point not
there yet) prints a note under the table instead of a row.

Two more measurements follow the table (``--no-cold`` and ``--no-train`` skip them):

* Cold start: a fresh process with an empty numba cache (``NUMBA_CACHE_DIR`` a new temporary
  directory) times ``import apf_envs`` + the first ``gym.make`` + reset + step, and another
  the first ``gym.make_vec`` (N = 64) + reset + step; then each again in a fresh process on
  the cache the first left (the cached path).
* Training throughput: SB3 PPO (``train.ppo``'s defaults: 16 envs on the native vector env,
  2 rollouts of 256 steps each, 10 epochs; the crossing task, the APF shield, the safety
  counter on every step), timed for env steps per second of ``learn``, the share of that wall
  time spent in the env (the SB3 adapter's ``step_wait``) and the adapter's info unbatching.

Last, the speed issue's five targets, each with its measured ratio: single env against
Reacher-v5 and the PettingZoo env against the Gymnasium env; the vector env at N = 1024
against Reacher-v5's sync vector env and in us per env step; the 8 x 6 scene's cost per env
step against the paper scene's; training throughput; cold start.

Timing: each case runs in a fresh subprocess (this script re-invoked with ``--child``). It
creates the env, warms up outside the timing (reset + 20 steps, so a numba kernel's JIT
compilation is not timed), pre-samples random actions from the action space into a numpy
array, then steps for ``--seconds`` of wall time (default 3 s) or ``--min-steps`` env steps
(default 200; at least 3 calls of a vector env), whichever is longer. Episode resets of the
single and parallel envs are inside the timing, as in use; vector envs reset themselves
(Gymnasium's sync vector env spends one step call on each reset, its default next-step
autoreset, and that call counts as a step).

Memory per env: the growth of the process's resident set size (RSS, current, from
``/proc/self/statm``; ``resource`` peak RSS where there is no /proc) from just before the
env's package is imported (interpreter, numpy and gymnasium already loaded: that baseline is
excluded) to just after the warm-up (``gc.collect()`` before both readings), divided by N.
It includes loading the env's libraries (MuJoCo, pettingzoo, mpe2, apf_envs with scipy and
numba and its JIT code), which the first env of a process pays, so the per-env figures at
N = 1 are upper bounds; the pre-sampled actions are not included. The Python-heap column is
the same difference measured with ``tracemalloc`` (Python objects and numpy arrays that are
still alive; not MuJoCo's or numba's C allocations), in a second fresh subprocess so that
tracemalloc's own overhead does not enter the RSS figure (``--no-heap`` skips it).
"""

from __future__ import annotations

import argparse
import fnmatch
import gc
import json
import math
import os
import platform
import subprocess
import sys
import time
import tracemalloc
from importlib import metadata

import gymnasium as gym
import numpy as np

OURS_ID = "apf_envs/PlanarArms-v0"
SCENES = {"paper": "2 arms x 4 links", "arms8x6": "8 arms x 6 links"}
REACHER_N = (8, 64)
OURS_N = (1, 64, 1024)
QUICK_N = (1, 64)
WARMUP_STEPS = 20
RESULT_TAG = "@@bench_envs@@"
BANK_BYTES = 16 * 2**20  # the pre-sampled actions: at most this much, 8 to 1024 step calls
MiB = 2**20


class Skip(Exception):
    """The case cannot run here (a missing package, scene preset or entry point)."""


# ---------------------------------------------------------------------------------------
# The cases (a case is a JSON-able dict; its name is what --cases selects on).


def build_cases(quick: bool, audit: str) -> list[dict]:
    audits = {"on": (True,), "off": (False,), "both": (True, False)}[audit]
    reacher_n = tuple(n for n in REACHER_N if n in QUICK_N) if quick else REACHER_N
    ours_n = QUICK_N if quick else OURS_N
    cases = [{"name": "reacher", "family": "reacher", "api": "single", "n": 1}]
    cases += [{"name": f"reacher-sync-{n}", "family": "reacher", "api": "sync", "n": n} for n in reacher_n]
    cases.append({"name": "mpe-spread", "family": "mpe", "api": "parallel", "n": 1})
    for scene in SCENES:
        for on in audits:
            tag = f"audit-{'on' if on else 'off'}"
            base = {"family": "ours", "scene": scene, "audit": on}
            cases.append({**base, "name": f"{scene}-parallel-{tag}", "api": "parallel", "n": 1})
            cases.append({**base, "name": f"{scene}-gym-{tag}", "api": "single", "n": 1})
            cases += [{**base, "name": f"{scene}-vec-{n}-{tag}", "api": "vector", "n": n} for n in ours_n]
    return cases


def select(cases: list[dict], patterns: str | None) -> list[dict]:
    if not patterns:
        return cases
    words = [w.strip() for w in patterns.split(",") if w.strip()]

    def hit(name, word):
        return fnmatch.fnmatchcase(name, word) if any(c in word for c in "*?[") else word in name

    return [c for c in cases if any(hit(c["name"], w) for w in words)]


def env_label(case: dict) -> str:
    if case["family"] == "reacher":
        return "Reacher-v5 (MuJoCo)"
    if case["family"] == "mpe":
        return "MPE simple_spread (mpe2)"
    return f"PlanarArms-v0 `{case['scene']}` ({SCENES[case['scene']]}), audit {'on' if case['audit'] else 'off'}"


API_LABELS = {"single": "Gymnasium (gym.make)", "sync": "Gymnasium sync vector (make_vec)",
              "parallel": "PettingZoo parallel", "vector": "Gymnasium native vector (make_vec)"}


# ---------------------------------------------------------------------------------------
# Child side: build one env, warm it up, measure memory, time it.


class Runner:
    """One env behind four callables: ``reset()``, ``step(action) -> done`` (vector envs
    return False: they reset themselves), ``sample(k) -> list of k actions`` and ``close()``;
    ``dt`` is its simulated seconds per env step."""

    def __init__(self, env, dt, reset, step, sample):
        self.env, self.dt, self.reset, self.step, self.sample = env, float(dt), reset, step, sample

    def close(self):
        try:
            self.env.close()
        except Exception:  # closing is not what is measured
            pass


def _gym_runner(env, dt, seed=0):
    env.action_space.seed(seed)
    first = [True]

    def reset():
        env.reset(seed=seed if first[0] else None)
        first[0] = False

    def step(action):
        _, _, term, trunc, _ = env.step(action)
        return bool(term or trunc)

    def sample(k):
        return list(np.stack([env.action_space.sample() for _ in range(k)]))

    return Runner(env, dt, reset, step, sample)


def _vector_runner(envs, dt, seed=0):
    envs.action_space.seed(seed)

    def reset():
        envs.reset(seed=seed)

    def step(actions):
        envs.step(actions)
        return False

    def sample(k):
        return list(np.stack([envs.action_space.sample() for _ in range(k)]))

    return Runner(envs, dt, reset, step, sample)


def _parallel_runner(env, dt, seed=0):
    agents = list(env.possible_agents)
    spaces = {a: env.action_space(a) for a in agents}
    for i, a in enumerate(agents):
        spaces[a].seed(seed + i)
    first = [True]

    def reset():
        env.reset(seed=seed if first[0] else None)
        first[0] = False

    def step(actions):
        env.step(actions)
        return not env.agents

    def sample(k):
        banks = {a: np.stack([spaces[a].sample() for _ in range(k)]) for a in agents}
        return [{a: banks[a][j] for a in agents} for j in range(k)]

    return Runner(env, dt, reset, step, sample)


def make_reacher(case):
    try:
        if case["api"] == "single":
            env = gym.make("Reacher-v5")
            return _gym_runner(env, env.unwrapped.dt)
        envs = gym.make_vec("Reacher-v5", num_envs=case["n"], vectorization_mode="sync")
        return _vector_runner(envs, envs.envs[0].unwrapped.dt)
    except Exception as err:  # MuJoCo missing or broken
        raise Skip(f"Reacher-v5 unavailable (MuJoCo missing?): {type(err).__name__}: {err}") from err


def make_mpe(case):
    import importlib

    for name in ("mpe2.simple_spread_v3", "mpe2.simple_spread_v4"):  # mpe2 1.2 has v4 only
        try:
            spread = importlib.import_module(name)
            break
        except ImportError as err:
            why = err
    else:
        raise Skip(f"mpe2 not installed (`pip install mpe2`), or without simple_spread: {why}")
    env = spread.parallel_env()
    return _parallel_runner(env, env.unwrapped.world.dt)


def _ours_ctrl_dt(env, kwargs):
    for get in (lambda: env.unwrapped.config.ctrl_dt, lambda: env.unwrapped.ctrl_dt,
                lambda: env.get_attr("config")[0].ctrl_dt):
        try:
            return float(get())
        except Exception:
            pass
    from apf_envs.envs import make_config  # the vector env does not expose it: the config does

    return float(make_config(**kwargs).ctrl_dt)


def make_ours(case):
    import apf_envs  # noqa: F401 - registers the Gymnasium ids
    from apf_envs import planar_arms_v0

    task = "random" if case["scene"] == "paper" else "paper"  # see the module docstring
    kwargs = {"scene": case["scene"], "task": task, "exact_audit": case["audit"]}
    if case["api"] == "vector":
        if gym.spec(OURS_ID).vector_entry_point is None:
            raise Skip(f"{OURS_ID} has no vector entry point yet")
        try:
            envs = gym.make_vec(OURS_ID, num_envs=case["n"], vectorization_mode="vector_entry_point", **kwargs)
        except Exception as err:
            raise Skip(f"gym.make_vec(vectorization_mode='vector_entry_point') raised "
                       f"{type(err).__name__}: {err}") from err
        return _vector_runner(envs, _ours_ctrl_dt(envs, kwargs))
    try:
        if case["api"] == "parallel":
            env = planar_arms_v0.parallel_env(**kwargs)
            return _parallel_runner(env, _ours_ctrl_dt(env, kwargs))
        env = gym.make(OURS_ID, **kwargs)
    except ValueError as err:
        raise Skip(f"scene {case['scene']!r} not available ({err})") from err
    return _gym_runner(env, _ours_ctrl_dt(env, kwargs))


FAMILIES = {"reacher": make_reacher, "mpe": make_mpe, "ours": make_ours}


def rss_bytes() -> int:
    """The current resident set size (peak RSS where there is no /proc)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:
        import resource

        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return peak if sys.platform == "darwin" else peak * 1024


def _peak_rss_bytes() -> int | None:
    try:
        import resource
    except ImportError:
        return None
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak if sys.platform == "darwin" else peak * 1024


def run_child(case: dict, seconds: float, min_steps: int, heap: bool) -> dict:
    gc.collect()
    if heap:
        tracemalloc.start()
    heap0 = tracemalloc.get_traced_memory()[0] if heap else 0
    rss0 = rss_bytes()
    try:
        runner = FAMILIES[case["family"]](case)
    except Skip as why:
        return {"skip": str(why)}
    runner.reset()
    warm = runner.sample(WARMUP_STEPS)
    for action in warm:
        if runner.step(action):
            runner.reset()
    del warm
    if case["family"] == "ours":  # the threaded loops' background compile done: the steady state is timed
        from apf_envs.kernel import bound

        bound.settle()
    gc.collect()
    rss1 = rss_bytes()
    if heap:
        heap1 = tracemalloc.get_traced_memory()[0]
        tracemalloc.stop()
        runner.close()
        return {"heap_bytes": heap1 - heap0}
    out = {"rss_bytes": rss1 - rss0, "rss_baseline_bytes": rss0, "peak_rss_bytes": _peak_rss_bytes(),
           "dt": runner.dt, "n": case["n"]}

    probe = runner.sample(1)[0]
    per_call = sum(np.asarray(v).nbytes for v in (probe.values() if isinstance(probe, dict) else [probe]))
    bank = runner.sample(int(min(1024, max(8, BANK_BYTES // max(per_call, 1)))))
    k, n = len(bank), case["n"]
    min_calls = max(3, math.ceil(min_steps / n))
    step, reset, clock = runner.step, runner.reset, time.perf_counter
    calls = i = 0
    start = clock()
    while True:
        if step(bank[i]):
            reset()
        calls += 1
        i = i + 1 if i + 1 < k else 0
        wall = clock() - start
        if calls >= min_calls and wall >= seconds:
            break
    runner.close()
    out.update(calls=calls, env_steps=calls * n, wall_s=wall, steps_per_s=calls * n / wall,
               sim_per_wall=calls * n * runner.dt / wall)
    return out


def run_cold(kind: str) -> dict:
    """Seconds from before ``import apf_envs`` to after the first step of a ``kind`` env
    ("single": gym.make; "vector": gym.make_vec N = 64), in this (fresh) process."""
    start = time.perf_counter()
    import apf_envs  # noqa: F401

    if kind == "single":
        env = gym.make(OURS_ID)
    else:
        env = gym.make_vec(OURS_ID, num_envs=64, vectorization_mode="vector_entry_point")
    env.reset(seed=0)
    env.step(env.action_space.sample())
    wall = time.perf_counter() - start
    env.close()
    from apf_envs.kernel import bound

    return {"cold_s": wall, "ahead_of_time": bound._AOT is not None}


def run_train(rollouts: int) -> dict:
    """SB3 PPO with ``train.ppo``'s defaults for ``rollouts`` rollouts: env steps/s of ``learn``, the
    share of its wall time in the env (``SB3VecEnv.step_wait``) and in the info unbatching."""
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repo's train/
    from train.common import SafetyCounter, safety_callback
    from train.ppo import Args, build_model, make_env

    from apf_envs import kernel
    from apf_envs.envs import sb3

    args = Args(total_timesteps=0, progress_bar=False, tensorboard=False)  # the crossing task (TaskArgs)
    clocks = {"env": 0.0, "unbatch": 0.0, "kernel": 0.0}

    depth = {"env": 0, "unbatch": 0, "kernel": 0}

    def timed(fn, key):  # the outermost call only (the unbatching recurses into nested dicts)
        def run(*a, **k):
            depth[key] += 1
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                depth[key] -= 1
                if not depth[key]:
                    clocks[key] += time.perf_counter() - t
        return run

    step_wait, unbatch, call = sb3.SB3VecEnv.step_wait, sb3._unbatch_info, kernel.Bound.__call__
    sb3.SB3VecEnv.step_wait, sb3._unbatch_info = timed(step_wait, "env"), timed(unbatch, "unbatch")
    kernel.Bound.__call__ = timed(call, "kernel")  # the compiled calls (a reset's included)
    try:
        import torch

        torch.set_num_threads(args.torch_threads)
        env = make_env(args)
        model = build_model(env, args)
        model.verbose = 0
        steps = rollouts * args.num_envs * args.n_steps
        model.learn(args.num_envs * 8, callback=safety_callback(SafetyCounter()))  # warm-up: compiles, torch init
        clocks.update(env=0.0, unbatch=0.0, kernel=0.0)
        start = time.perf_counter()
        model.learn(steps, callback=safety_callback(SafetyCounter()), reset_num_timesteps=True)
        wall = time.perf_counter() - start
        env.close()
    finally:
        sb3.SB3VecEnv.step_wait, sb3._unbatch_info, kernel.Bound.__call__ = step_wait, unbatch, call
    # the unbatching and the compiled calls are nested in step_wait (unbatching twice when an episode
    # ends: final_info too); the rest of step_wait is the env's and the adapter's other Python
    other = clocks["env"] - clocks["unbatch"] - clocks["kernel"]
    return {"train_steps": steps, "train_wall_s": wall, "train_steps_per_s": steps / wall,
            "env_share": clocks["env"] / wall, "unbatch_share": clocks["unbatch"] / wall,
            "env_us_per_step": clocks["env"] / steps * 1e6, "unbatch_us_per_step": clocks["unbatch"] / steps * 1e6,
            "kernel_us_per_step": clocks["kernel"] / steps * 1e6, "other_us_per_step": other / steps * 1e6}


# ---------------------------------------------------------------------------------------
# Parent side: one subprocess per case (and one more for the heap figure), then the table.


def spawn(case: dict, args, heap: bool, extra_env: dict | None = None) -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--child", json.dumps(case),
           "--seconds", repr(args.seconds), "--min-steps", str(args.min_steps)]
    if heap:
        cmd.append("--heap")
    env = {**os.environ, "PYGAME_HIDE_SUPPORT_PROMPT": "1", **(extra_env or {})}
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=args.timeout, env=env)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {args.timeout:g} s"}
    for line in reversed(proc.stdout.splitlines()):
        if line.startswith(RESULT_TAG):
            return json.loads(line[len(RESULT_TAG):])
    tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
    return {"error": f"exit status {proc.returncode}: " + " | ".join(tail)}


def versions() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()

    def ver(dist):
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            return "not installed"

    return (f"# Env speed: {cpu}, {os.cpu_count()} cores ({usable} usable), python "
            f"{platform.python_version()}, numpy {np.__version__}, gymnasium {gym.__version__}, "
            f"mujoco {ver('mujoco')}, pettingzoo {ver('pettingzoo')}, mpe2 {ver('mpe2')}, "
            f"apf-envs {ver('apf-envs')}")


def reference(case: dict, results: list[tuple[dict, dict]]):
    """(Reacher figure, footnote) that ``case`` is compared with, or (None, None)."""
    reacher = {(c["api"], c["n"]): r for c, r in results if c["family"] == "reacher" and "sim_per_wall" in r}
    single = reacher.get(("single", 1))
    if case["api"] not in ("sync", "vector"):
        return (single["sim_per_wall"], "Reacher-v5 single env (gym.make)") if single else (None, None)
    sync = {n: r for (api, n), r in reacher.items() if api == "sync"}
    if case["n"] in sync:
        return sync[case["n"]]["sim_per_wall"], f"Reacher-v5 sync vector env at the same N = {case['n']}"
    if sync:
        n = max(sync)
        return sync[n]["sim_per_wall"], f"Reacher-v5 sync vector env at N = {n} (the largest measured)"
    if single:
        return single["sim_per_wall"], "Reacher-v5 single env (no sync vector env measured)"
    return None, None


def _num(x: float) -> str:
    """Three significant digits for small figures, a thousands separator for large ones."""
    return f"{x:,.0f}" if x >= 100 else f"{x:.1f}" if x >= 10 else f"{x:#.3g}"


def table(results: list[tuple[dict, dict]]) -> list[str]:
    lines = ["| env | API | N | env steps/s | simulated s per wall s | x Reacher-v5 (equal simulated "
             "time) | memory per env (MiB) | Python heap per env (MiB) |",
             "|---|---|---:|---:|---:|---:|---:|---:|"]
    notes, skipped = [], []
    for case, res in results:
        if "sim_per_wall" not in res:
            skipped.append(f"- skipped `{case['name']}`: {res.get('skip') or res.get('error')}")
            continue
        ref, why = reference(case, results)
        if ref is None:
            ratio = "n/a"
        else:
            if why not in notes:
                notes.append(why)
            ratio = f"{_num(res['sim_per_wall'] / ref)} [{notes.index(why) + 1}]"
        heap = f"{res['heap_bytes'] / case['n'] / MiB:.2f}" if "heap_bytes" in res else "n/a"
        lines.append(f"| {env_label(case)} | {API_LABELS[case['api']]} | {case['n']} | "
                     f"{_num(res['steps_per_s'])} | {_num(res['sim_per_wall'])} | {ratio} | "
                     f"{res['rss_bytes'] / case['n'] / MiB:.2f} | {heap} |")
    lines.append("")
    lines += [f"[{i + 1}] compared with {why}." for i, why in enumerate(notes)]
    dts = sorted({(env_label(c).split(" ")[0], r["dt"]) for c, r in results if "dt" in r})
    if dts:
        lines.append("Simulated seconds per env step: " + ", ".join(f"{e} {dt:g} s" for e, dt in dts) + ".")
    return lines + skipped


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=None,
                        help="timed wall seconds per case (default 3.0; 0.5 with --quick)")
    parser.add_argument("--min-steps", type=int, default=200,
                        help="at least this many env steps per case (vector envs: at least 3 calls; default 200)")
    parser.add_argument("--quick", action="store_true", help="smoke run: 0.5 s per case, vector N of 1 and 64 only")
    parser.add_argument("--cases", help="comma-separated substrings or globs of case names (see --list)")
    parser.add_argument("--list", action="store_true", help="print the case names and exit")
    parser.add_argument("--audit", choices=("on", "off", "both"), default="on",
                        help="exact_audit for our envs (default on, the env default)")
    parser.add_argument("--no-heap", action="store_true", help="skip the tracemalloc subprocess of each case")
    parser.add_argument("--timeout", type=float, default=900.0, help="seconds before a case's subprocess is killed")
    parser.add_argument("--no-cold", action="store_true", help="skip the cold-start measurement")
    parser.add_argument("--cold-jit", action="store_true",
                        help="also time the cold start without the module compiled at install (APF_ENVS_AOT=0)")
    parser.add_argument("--no-train", action="store_true", help="skip the SB3 PPO training-throughput measurement")
    parser.add_argument("--rollouts", type=int, default=2, help="PPO rollouts timed for the training throughput")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    parser.add_argument("--heap", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.seconds is None:
        args.seconds = 0.5 if args.quick else 3.0

    if args.child:
        try:
            case = json.loads(args.child)
            if case["family"] == "cold":
                result = run_cold(case["api"])
            elif case["family"] == "train":
                result = run_train(case["rollouts"])
            else:
                result = run_child(case, args.seconds, args.min_steps, args.heap)
        except Exception as err:
            result = {"error": f"{type(err).__name__}: {err}"}
        print(RESULT_TAG + json.dumps(result), flush=True)
        return result

    cases = select(build_cases(args.quick, args.audit), args.cases)
    if args.list:
        print("\n".join(c["name"] for c in cases))
        return None
    if not cases:
        parser.error(f"no case matches --cases {args.cases!r} (see --list)")
    start = time.perf_counter()
    print(versions(), flush=True)
    results = []
    for case in cases:
        print(f"running {case['name']} ...", file=sys.stderr, flush=True)
        res = spawn(case, args, heap=False)
        if "sim_per_wall" in res and not args.no_heap:
            res["heap_bytes"] = spawn(case, args, heap=True).get("heap_bytes")
            if res["heap_bytes"] is None:
                del res["heap_bytes"]
        results.append((case, res))
    print(f"{args.seconds:g} s (at least {args.min_steps} env steps) timed per case after a "
          f"{WARMUP_STEPS}-step warm-up; each case in a fresh subprocess.\n")
    print("\n".join(table(results)))
    heap = ("not measured (--no-heap)" if args.no_heap
            else "the same difference under tracemalloc, in its own subprocess")
    print(f"\nMemory per env: RSS growth from before importing the env's package to after the warm-up, "
          f"divided by N (library loads included: N = 1 figures are upper bounds); Python heap: "
          f"{heap}.")
    extra = {}
    if not args.no_cold:
        extra["cold"] = cold_start(args)
    if not args.no_train:
        print("running sb3-ppo training throughput ...", file=sys.stderr, flush=True)
        extra["train"] = spawn({"name": "sb3-ppo", "family": "train", "rollouts": args.rollouts}, args, heap=False)
    print("\n".join(extra_lines(extra)))
    print("\n".join(target_lines(results, extra)))
    print(f"\nTotal wall time of this run: {time.perf_counter() - start:.0f} s.")
    return results, extra


def cold_start(args) -> dict:
    """{kind: (cold seconds, cached seconds)} for the single and the vector env, each in fresh
    processes: first on an empty numba cache, then on the cache that run left."""
    import tempfile

    out = {}
    for kind in ("single", "vector") + (("single-jit", "vector-jit") if args.cold_jit else ()):
        print(f"running cold start ({kind}) ...", file=sys.stderr, flush=True)
        api, _, jit = kind.partition("-")
        with tempfile.TemporaryDirectory(prefix="apf_envs_cold_") as cache:
            case = {"name": f"cold-{kind}", "family": "cold", "api": api}
            extra_env = {"NUMBA_CACHE_DIR": cache, **({"APF_ENVS_AOT": "0"} if jit else {})}
            cold = spawn(case, args, heap=False, extra_env=extra_env)
            warm = spawn(case, args, heap=False, extra_env=extra_env)
        out[kind] = (cold, warm)
    return out


def _cold_what(kind: str, cold: dict) -> str:
    what = "gym.make" if kind.startswith("single") else "gym.make_vec, N = 64"
    how = "the module compiled at install (kernel.aot)" if cold.get("ahead_of_time") else "jitted (no module)"
    return f"{what}, {how}"


def extra_lines(extra: dict) -> list[str]:
    lines = []
    if "cold" in extra:
        lines += ["", "Cold start (a fresh process: import apf_envs + the first make + reset + step):", ""]
        for kind, (cold, warm) in extra["cold"].items():
            what = _cold_what(kind, cold)
            if "cold_s" in cold and "cold_s" in warm:
                lines.append(f"- {what}: {cold['cold_s']:.1f} s on an empty numba cache, {warm['cold_s']:.2f} s cached")
            else:
                lines.append(f"- {what}: {cold.get('error') or warm.get('error')}")
    if "train" in extra:
        t = extra["train"]
        if "train_steps_per_s" in t:
            lines += ["", f"Training throughput (SB3 PPO, train.ppo defaults, {t['train_steps']} env steps timed): "
                      f"{t['train_steps_per_s']:,.0f} env steps/s; the env (SB3VecEnv.step_wait) "
                      f"{100 * t['env_share']:.0f} % of the wall time ({t['env_us_per_step']:.1f} us per env step), "
                      f"of which the compiled kernels {t['kernel_us_per_step']:.1f} us, the info unbatching "
                      f"{t['unbatch_us_per_step']:.1f} us ({100 * t['unbatch_share']:.1f} % of the wall time) and "
                      f"the other Python (the env's and the adapter's) {t['other_us_per_step']:.1f} us."]
        else:
            lines += ["", f"Training throughput: {t.get('error') or t.get('skip')}"]
    return lines


def target_lines(results: list[tuple[dict, dict]], extra: dict) -> list[str]:
    """The speed issue's five targets against this run's figures."""
    by = {c["name"]: r for c, r in results if "sim_per_wall" in r}

    def get(name):
        return by.get(name) or by.get(name + "-audit-on")

    rows = []

    def row(target, measured, ok):
        rows.append(f"| {target} | {measured} | {'met' if ok else 'missed'} |")

    reacher, sync = by.get("reacher"), [by[k] for k in ("reacher-sync-64", "reacher-sync-8") if k in by]
    gym1, par1 = get("paper-gym"), get("paper-parallel")
    if reacher and gym1:
        x = gym1["sim_per_wall"] / reacher["sim_per_wall"]
        row("1a. single env (gym.make) >= Reacher-v5, simulated s per wall s",
            f"{gym1['sim_per_wall']:.1f} against {reacher['sim_per_wall']:.0f}: {x:.3g}x", x >= 1)
    if gym1 and par1:
        x = gym1["steps_per_s"] / par1["steps_per_s"]
        row("1b. PettingZoo parallel env's cost per step <= 1.2x the Gymnasium env's", f"{x:.2f}x", x <= 1.2)
    v = get("paper-vec-1024")
    if v and sync:
        x = v["sim_per_wall"] / sync[0]["sim_per_wall"]
        us = 1e6 / v["steps_per_s"]
        row("2. vector env N = 1024 >= 10x Reacher-v5 sync vector env (largest N), <= 2 us per env step",
            f"{x:.2f}x, {us:.1f} us", x >= 10 and us <= 2)
    big, small = get("arms8x6-vec-1024"), get("paper-vec-1024")  # N = 1024: the compiled work, not Python
    if big and small:
        x = small["steps_per_s"] / big["steps_per_s"]
        row("3. 8 x 6 scene's cost per env step <= 6x the paper scene's (vector env, N = 1024)", f"{x:.1f}x", x <= 6)
    t = extra.get("train", {})
    if "train_steps_per_s" in t:
        row("4. training throughput (SB3 PPO): the info unbatching not the largest Python cost of an env step",
            f"{t['train_steps_per_s']:,.0f} env steps/s, env {100 * t['env_share']:.0f} % of wall; per env step "
            f"unbatching {t['unbatch_us_per_step']:.1f} us, other Python {t['other_us_per_step']:.1f} us, "
            f"kernels {t['kernel_us_per_step']:.1f} us", t["unbatch_us_per_step"] < t["other_us_per_step"])
    for kind, (cold, warm) in extra.get("cold", {}).items():
        if "cold_s" in cold and "cold_s" in warm and not kind.endswith("-jit"):
            limit = 10 if kind == "single" else 15
            row(f"5. cold start <= {limit} s ({_cold_what(kind, cold)})",
                f"{cold['cold_s']:.1f} s (cached {warm['cold_s']:.2f} s)", cold["cold_s"] <= limit)
    if not rows:
        return []
    return ["", "Targets (this run):", "", "| target | measured | |", "|---|---|---|"] + rows


if __name__ == "__main__":
    main()
