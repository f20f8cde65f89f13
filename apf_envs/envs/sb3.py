"""Stable-Baselines3 ``VecEnv`` over a Gymnasium ``VectorEnv`` (the ``train`` extra).

``SB3VecEnv(vector_env)`` maps the Gymnasium vector API onto SB3's: ``reset()`` returns the
observation only (seeds from ``seed()``, options from ``set_options()``, infos in
``reset_infos``); ``step`` returns ``(obs, rewards float32, dones bool, infos)`` with
``dones = terminated | truncated``, one info dict per env. A finished env's info is its final
step's (``info["final_info"]``), with the final observation (``info["final_obs"]``) as
``terminal_observation`` and ``TimeLimit.truncated = truncated and not terminated``; its reset
info goes to ``reset_infos``. This needs ``AutoresetMode.SAME_STEP`` (the vector env resets a
finished env inside ``step``, as SB3 does); other modes are refused. ``make_sb3_vec_env``
builds one from an env id.

``SharedPolicyVecEnv(parallel_envs)`` is parameter sharing for PettingZoo: every agent of every
``ParallelEnv`` is one entry of an SB3 ``VecEnv``, so one policy acts for all of them. Not
imported by ``apf_envs.envs``.
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import VectorizeMode
from gymnasium.vector import AutoresetMode, VectorEnv

from .._optional import require
from . import register_envs

require("stable_baselines3", "train", "the SB3 VecEnv adapter")

from stable_baselines3.common import env_util  # noqa: E402
from stable_baselines3.common.vec_env import VecEnv  # noqa: E402
from stable_baselines3.common.vec_env.base_vec_env import (  # noqa: E402
    VecEnvIndices,
    VecEnvObs,
    VecEnvStepReturn,
)

__all__ = ["SB3VecEnv", "SharedPolicyVecEnv", "make_sb3_vec_env"]


def _scalar(value: Any) -> Any:
    """A numpy scalar or 0-d array as the Python scalar; an array as a copy; anything else as is."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.item() if value.ndim == 0 else value.copy()
    return value


def _per_env(value: Any, n: int) -> list | None:
    """A batched info value's n entries (``_scalar`` of each: a 1-d array in one ``tolist``), or
    None if it is not batched (not an array, list or tuple of length n)."""
    if isinstance(value, np.ndarray) and value.ndim >= 1 and len(value) == n:
        return value.tolist() if value.ndim == 1 and value.dtype != object else [_scalar(v) for v in value]
    if isinstance(value, (list, tuple)) and len(value) == n:
        return [_scalar(v) for v in value]
    return None


def _unbatch_info(info: dict, n: int) -> list[dict]:
    """Gymnasium's batched info (arrays over envs, ``_key`` masks, nested dicts) as n dicts.

    Env i gets ``key`` where ``info["_key"][i]`` is True; a key without a mask goes to every
    env (indexed when it is an array of length n). Nested dicts are unbatched the same way.
    Keys every env gets are transposed in one ``zip`` (the native vector env's usual case).
    """
    out: list[dict] = [{} for _ in range(n)]
    keys, columns, partial = [], [], []  # keys for every env, their per-env values; (key, values, keep)
    for key, value in info.items():
        if isinstance(key, str) and key.startswith("_") and key[1:] in info:
            continue  # a mask
        mask = info.get(f"_{key}") if isinstance(key, str) else None
        keep = None
        if mask is not None:  # (tolist, then all: a fifth of ndarray.all's cost on 16 entries)
            keep = np.asarray(mask, dtype=bool).tolist()
            keep = None if all(keep) else keep
        if isinstance(value, dict):
            entries = _unbatch_info(value, n)
            keep = keep if keep is not None else [bool(e) for e in entries]  # unmasked: where it is not empty
        else:
            entries = _per_env(value, n)
            if entries is None:  # not batched: every env gets it
                if keep is not None:
                    raise ValueError(f"info[{key!r}] has a mask info['_{key}'] but is not an array of length {n}")
                entries = [value] * n
        if keep is None or all(keep):
            keys.append(key)
            columns.append(entries)
        else:
            partial.append((key, entries, keep))
    if keys:
        for d, row in zip(out, zip(*columns)):
            d.update(zip(keys, row))
    for key, entries, keep in partial:
        for d, v, k in zip(out, entries, keep):
            if k:
                d[key] = v
    return out


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return bool(np.array_equal(a, b))
    try:
        return bool(a == b)
    except (TypeError, ValueError):
        return False


class SB3VecEnv(VecEnv):
    """SB3 ``VecEnv`` over a Gymnasium ``VectorEnv`` in ``AutoresetMode.SAME_STEP``.

    Spaces are the vector env's ``single_observation_space`` / ``single_action_space``.
    ``get_attr`` / ``set_attr`` / ``env_method`` / ``env_is_wrapped`` act on the selected
    sub-envs when the vector env exposes them (``SyncVectorEnv.envs``), exactly as
    ``DummyVecEnv``; otherwise through the vector env's ``get_attr`` / ``set_attr`` / ``call``
    (which reach every sub-env; the results are then selected), and raise
    ``NotImplementedError`` where it has none. ``vector_env`` is the wrapped env.
    """

    def __init__(self, vector_env: VectorEnv):
        mode = vector_env.metadata.get("autoreset_mode")
        try:
            mode = AutoresetMode(mode) if mode is not None else None
        except ValueError:
            pass
        if mode is not AutoresetMode.SAME_STEP:
            raise ValueError(
                f"SB3VecEnv needs a vector env with autoreset_mode AutoresetMode.SAME_STEP (SB3 "
                f"resets a finished env inside step), but metadata['autoreset_mode'] is {mode!r}. "
                "Pass vector_kwargs={'autoreset_mode': AutoresetMode.SAME_STEP} to gym.make_vec "
                "for 'sync' and 'async', autoreset_mode=AutoresetMode.SAME_STEP for "
                "'vector_entry_point', or use make_sb3_vec_env"
            )
        self.vector_env = vector_env
        self._actions: np.ndarray | None = None
        super().__init__(vector_env.num_envs, vector_env.single_observation_space,
                         vector_env.single_action_space)
        self.metadata = dict(vector_env.metadata)

    # -- reset and step ---------------------------------------------------------------------

    def _reset_seed(self) -> int | list[int | None] | None:
        seeds = list(self._seeds)
        if all(s is None for s in seeds):
            return None
        if all(s is not None for s in seeds):
            seeds = [int(s) for s in seeds]
            if seeds == [seeds[0] + i for i in range(self.num_envs)]:
                return seeds[0]  # Gymnasium seeds sub-env i with seed + i, as SB3's seed() does
        return seeds

    def _reset_options_arg(self) -> dict | None:
        options = self._options
        if all(not o for o in options):
            return None
        if not all(_same(o, options[0]) for o in options):
            raise ValueError(
                "a Gymnasium vector env takes one reset options dict for every sub-env, but "
                "set_options() gave the envs different ones"
            )
        return copy.deepcopy(options[0])

    def reset(self) -> VecEnvObs:
        seed, options = self._reset_seed(), self._reset_options_arg()
        obs, info = self.vector_env.reset(seed=seed, options=options)
        self.reset_infos = _unbatch_info(info, self.num_envs)
        # Seeds and options are only used once
        self._reset_seeds()
        self._reset_options()
        return copy.deepcopy(obs)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, terminated, truncated, info = self.vector_env.step(self._actions)
        terminated = np.asarray(terminated, dtype=bool)
        truncated = np.asarray(truncated, dtype=bool)
        dones = terminated | truncated
        n = self.num_envs
        infos = _unbatch_info(info, n)
        final_infos = (_unbatch_info(info["final_info"], n) if "final_info" in info
                       else [{} for _ in range(n)])
        final_obs = info.get("final_obs")
        for i in range(n):
            infos[i].pop("final_obs", None)
            infos[i].pop("final_info", None)
            if dones[i]:
                if final_obs is None or not info.get("_final_obs", np.ones(n, bool))[i]:
                    raise RuntimeError(
                        f"env {i} ended but the vector env's info has no final_obs for it "
                        "(AutoresetMode.SAME_STEP puts it in info['final_obs'][i])"
                    )
                self.reset_infos[i] = infos[i]  # top level: the reset's info
                infos[i] = final_infos[i]
            infos[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
            if dones[i]:
                infos[i]["terminal_observation"] = copy.deepcopy(final_obs[i])
        return (copy.deepcopy(obs), np.array(rewards, dtype=np.float32), dones, infos)

    def close(self) -> None:
        self.vector_env.close()

    # -- rendering --------------------------------------------------------------------------

    def get_images(self) -> Sequence[np.ndarray | None]:
        if self.render_mode != "rgb_array":
            warnings.warn(
                f"The render mode is {self.render_mode}, but this method assumes it is "
                "`rgb_array` to obtain images.", stacklevel=2
            )
            return [None for _ in range(self.num_envs)]
        frames = self.vector_env.render()
        return [None for _ in range(self.num_envs)] if frames is None else list(frames)

    def render(self, mode: str | None = None) -> np.ndarray | None:
        if self.render_mode == "human" and mode in (None, "human"):
            self.vector_env.render()
            return None
        return super().render(mode=mode)

    # -- sub-env access ---------------------------------------------------------------------

    def _sub_envs(self) -> list[gym.Env] | None:
        for venv in (self.vector_env, self.vector_env.unwrapped):
            envs = getattr(venv, "envs", None)
            if isinstance(envs, (list, tuple)) and len(envs) == self.num_envs and all(
                    isinstance(e, gym.Env) for e in envs):
                return list(envs)
        return None

    def _vector_method(self, name: str, caller: str):
        for venv in (self.vector_env, self.vector_env.unwrapped):
            fn = getattr(venv, name, None)
            if callable(fn):
                return fn
        raise NotImplementedError(
            f"SB3VecEnv.{caller} needs the vector env ({type(self.vector_env).__name__}) to have "
            f"a {name}() method or a list of sub-envs in .envs; it has neither"
        )

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        idx = list(self._get_indices(indices))
        envs = self._sub_envs()
        if envs is not None:
            return [envs[i].get_wrapper_attr(attr_name) for i in idx]
        try:
            fn = self._vector_method("get_attr", "get_attr")
        except NotImplementedError:
            if attr_name == "render_mode":  # asked by VecEnv.__init__
                return [self.vector_env.render_mode for _ in idx]
            raise
        values = fn(attr_name)
        return [values[i] for i in idx]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        idx = list(self._get_indices(indices))
        envs = self._sub_envs()
        if envs is not None:
            for i in idx:
                envs[i].set_wrapper_attr(attr_name, value)
            return
        fn = self._vector_method("set_attr", "set_attr")
        if sorted(idx) == list(range(self.num_envs)):
            values = [value for _ in range(self.num_envs)]
        else:  # keep the others' values
            values = list(self._vector_method("get_attr", "set_attr")(attr_name))
            for i in idx:
                values[i] = value
        fn(attr_name, values)  # a list: one value per env, even when value is a list itself

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None,
                   **method_kwargs) -> list[Any]:
        idx = list(self._get_indices(indices))
        envs = self._sub_envs()
        if envs is not None:
            return [envs[i].get_wrapper_attr(method_name)(*method_args, **method_kwargs)
                    for i in idx]
        results = self._vector_method("call", "env_method")(method_name, *method_args,
                                                            **method_kwargs)
        return [results[i] for i in idx]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper],
                       indices: VecEnvIndices = None) -> list[bool]:
        idx = list(self._get_indices(indices))
        envs = self._sub_envs()
        if envs is None:
            return [False for _ in idx]
        return [env_util.is_wrapped(envs[i], wrapper_class) for i in idx]


def make_sb3_vec_env(env_id: str = "apf_envs/PlanarArms-v0", num_envs: int = 8,
                     seed: int | None = None, vectorization_mode: str = "vector_entry_point",
                     **kwargs) -> SB3VecEnv:
    """``gym.make_vec(env_id, num_envs, vectorization_mode, **kwargs)`` in SAME_STEP autoreset,
    as an ``SB3VecEnv``; ``seed`` (sub-env i gets ``seed + i``) applies at the first reset.

    ``kwargs`` are the env's arguments (``task``, ``max_cycles``, ...); ``vector_kwargs`` and
    ``wrappers`` go to ``gym.make_vec`` (``"sync"`` and ``"async"`` only).
    """
    register_envs()  # done by `import apf_envs` already; idempotent
    mode = VectorizeMode(vectorization_mode)
    if mode is VectorizeMode.VECTOR_ENTRY_POINT:
        # make_vec hands a vector entry point the env kwargs; it refuses vector_kwargs there.
        kwargs.setdefault("autoreset_mode", AutoresetMode.SAME_STEP)
    else:
        kwargs["vector_kwargs"] = {"autoreset_mode": AutoresetMode.SAME_STEP,
                                   **(kwargs.get("vector_kwargs") or {})}
    env = SB3VecEnv(gym.make_vec(env_id, num_envs=num_envs, vectorization_mode=mode, **kwargs))
    if seed is not None:
        env.seed(seed)
    return env


class SharedPolicyVecEnv(VecEnv):
    """SB3 ``VecEnv`` of every agent of K PettingZoo ``ParallelEnv``s: entry ``k * n + j`` is
    agent j (``possible_agents`` order) of env k, so a single SB3 policy plays every agent
    (parameter sharing).

    Every agent must have the same observation and action space, and the agents of an env must
    end their episodes together (for ``planar_arms_v0``: ``arm_termination="together"``; an env
    where some agents leave before the others raises ``RuntimeError``). When an env's episode
    ends, each of its entries is done; its info is the final step's, with
    ``terminal_observation`` and ``TimeLimit.truncated``, and the env is reset at once (its
    reset infos in ``reset_infos``). Unlike SuperSuit's vector wrapper, the final step's info
    is kept whole, so ``info["cost"]`` of a colliding step reaches callbacks. Seeding: env k is
    reset with the seed of its first entry (``seed(s)`` gives entry i ``s + i``; env k gets
    ``s + k n``). ``get_attr`` / ``set_attr`` / ``env_method`` reach each entry's env.
    """

    def __init__(self, parallel_envs):
        self.envs = list(parallel_envs)
        if not self.envs:
            raise ValueError("SharedPolicyVecEnv needs at least one ParallelEnv")
        agents = list(self.envs[0].possible_agents)
        for env in self.envs:
            if list(env.possible_agents) != agents:
                raise ValueError(f"every env must have the same possible_agents; got {agents} and "
                                 f"{list(env.possible_agents)}")
        obs_space, act_space = self.envs[0].observation_space(agents[0]), self.envs[0].action_space(agents[0])
        for a in agents:
            if self.envs[0].observation_space(a) != obs_space or self.envs[0].action_space(a) != act_space:
                raise ValueError(
                    f"parameter sharing needs one observation and action space for every agent; {a} has "
                    f"{self.envs[0].observation_space(a)} and {self.envs[0].action_space(a)}, {agents[0]} "
                    f"has {obs_space} and {act_space}")
        self.agents = agents
        self._actions: np.ndarray | None = None
        super().__init__(len(self.envs) * len(agents), obs_space, act_space)
        self.metadata = dict(getattr(self.envs[0], "metadata", {}))

    def _stack(self, per_env: list[dict]) -> np.ndarray:
        return np.stack([d[a] for d in per_env for a in self.agents])

    def _reset_env(self, k: int):
        n = len(self.agents)
        seed = self._seeds[k * n]
        options = self._options[k * n] or None
        obs, infos = self.envs[k].reset(seed=None if seed is None else int(seed), options=options)
        for j, a in enumerate(self.agents):
            self.reset_infos[k * n + j] = dict(infos.get(a, {}))
        return obs

    def reset(self) -> VecEnvObs:
        self.reset_infos = [{} for _ in range(self.num_envs)]
        obs = [self._reset_env(k) for k in range(len(self.envs))]
        self._reset_seeds()  # seeds and options are used once
        self._reset_options()
        return self._stack(obs)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self) -> VecEnvStepReturn:
        n = len(self.agents)
        obs_out, rewards, dones, infos = [], np.zeros(self.num_envs, np.float32), np.zeros(self.num_envs, bool), []
        for k, env in enumerate(self.envs):
            live = list(env.agents)
            actions = {a: self._actions[k * n + j] for j, a in enumerate(self.agents) if a in live}
            obs, rew, term, trunc, info = env.step(actions)
            if env.agents and set(env.agents) != set(live):
                raise RuntimeError(
                    f"env {k}: agents {sorted(set(live) - set(env.agents))} ended before the others; "
                    "parameter sharing needs them to end together (arm_termination='together')")
            done = not env.agents
            for j, a in enumerate(self.agents):
                i = k * n + j
                rewards[i] = rew[a]
                dones[i] = done
                d = dict(info[a])
                d["TimeLimit.truncated"] = bool(trunc[a] and not term[a])
                if done:
                    d["terminal_observation"] = obs[a].copy()
                infos.append(d)
            obs_out.append(self._reset_env(k) if done else obs)
        return self._stack(obs_out), rewards, dones, infos

    def close(self) -> None:
        for env in self.envs:
            env.close()

    def get_images(self) -> Sequence[np.ndarray | None]:
        frames = [env.render() for env in self.envs]
        return [frames[i // len(self.agents)] for i in range(self.num_envs)]

    def _entry_envs(self, indices: VecEnvIndices):
        return [self.envs[i // len(self.agents)] for i in self._get_indices(indices)]

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return [getattr(env, attr_name) for env in self._entry_envs(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        for env in self._entry_envs(indices):
            setattr(env, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None,
                   **method_kwargs) -> list[Any]:
        return [getattr(env, method_name)(*method_args, **method_kwargs) for env in self._entry_envs(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]
