"""Gymnasium envs: centralized control of every arm with a flat action and observation."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from . import manual
from .base import RENDER_MODES, _ArmsEnvMixin
from .core import ArmsTask, make_config

# Per-arm info keys and how the env-level info combines them over arms.
_COMBINE = {"cost": max, "clearance": min, "exact_clearance": min, "certified_floor": min,
            "certificate_holds": all, "shield_torque": max, "shield_active": any, "success": all,
            "action_clipped": any, "reward_error": sum, "reward_effort": sum, "reward_success": sum}


class PlanarArmsEnv(_ArmsEnvMixin, gym.Env):
    metadata = {"render_modes": RENDER_MODES, "render_fps": 100.0}

    def __init__(self, **kwargs):
        self._config = make_config(**kwargs)
        self._task = ArmsTask(self._config)
        self._set_metadata()
        self.observation_space = self._task.state_space
        nq = self._task.scene.nq
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(nq,), dtype=np.float32)

    @property
    def max_cycles(self) -> int:
        return self._task.max_cycles

    def observation_layout(self) -> list[tuple[str, int]]:
        """(name, length) blocks of the flat observation (the global state), in order."""
        own = [(f"arm_{i}.{name}", n) for i in range(self._task.n_arms)
               for name, n in self._task.observation_layout(i)[:6]]  # the six per-arm blocks
        return own + [(f"clearance[{self.scene.pair_name(p)}]", 1) for p in self.scene.pairs()]

    def _combine(self, infos: list[dict]) -> dict:
        out = {key: fold(info[key] for info in infos) for key, fold in _COMBINE.items() if key in infos[0]}
        for key in ("integrator_steps", "rejected_steps", "t"):
            if key in infos[0]:
                out[key] = infos[0][key]
        out["closest_pair"] = min(infos, key=lambda i: i["clearance"])["closest_pair"]
        out["arms"] = {f"arm_{i}": info for i, info in enumerate(infos)}
        return out

    def reset(self, *, seed=None, options=None):
        """Start an episode; ``seed`` seeds the random task. ``options`` is not used."""
        super().reset(seed=seed)
        infos = self._task.reset(self.np_random)
        if self.render_mode == "human":
            self.render()
        return self._task.state(), self._combine(infos)

    def step(self, action):
        if self._task.done.all():
            raise RuntimeError("the episode has ended; call reset() to start a new one")
        arr = np.asarray(action)
        nq = self.scene.nq
        if arr.shape != (nq,):
            raise ValueError(f"action must have shape ({nq},) (every arm's joints concatenated), got {arr.shape}")
        split = [arr[s] if not done else None for s, done in zip(self.scene.arm_slices, self._task.done)]
        rewards, terminated, truncated, infos = self._task.step(split)
        info = self._combine(infos)
        if self.render_mode == "human":
            self.render()
        trunc = bool(truncated.any())
        return self._task.state(), float(rewards.sum()), bool(self._task.done.all()) and not trunc, trunc, info


PlanarArmsEnv.__doc__ = """Planar multi-arm workspace with an APF shield, all arms under one policy.

    ``gym.make("apf_envs/PlanarArms-v0", **kwargs)``. The action is every arm's action
    concatenated, ``Box(-1, 1, (nq,), float32)``; the observation is the global state (see
    below; ``observation_layout()`` lists it). The reward is the sum over arms still running;
    ``terminated`` once every arm has terminated (an arm that succeeded holds its goal while
    the others go on), ``truncated`` after ``max_cycles``. ``info`` carries every per-arm key
    combined over arms (``cost``, ``shield_torque``: max; ``clearance``,
    ``exact_clearance``, ``certified_floor``: min; ``success``, ``certificate_holds``: all;
    ``shield_active``, ``action_clipped``: any; reward terms: sum) and the per-arm infos
    under ``info["arms"][agent]``.
""" + manual.COMMON


class PaperArmsEnv(PlanarArmsEnv):
    """The paper's Section IV-B scene and task, fixed: ``gym.make("apf_envs/PaperArms-v0")``.

    Same as ``PlanarArmsEnv`` with ``scene="paper"`` and ``task="paper"`` (two 4-DOF arms, a
    wall, the paper's goals and our starts of DESIGN.md 2b); those two and
    ``base_separation`` cannot be changed, every other argument can.
    """

    def __init__(self, **kwargs):
        fixed = sorted({"scene", "task", "base_separation"} & set(kwargs))
        if fixed:
            raise TypeError(f"PaperArms-v0 fixes {fixed}; use apf_envs/PlanarArms-v0 to change them")
        super().__init__(scene="paper", task="paper", **kwargs)
