"""Gymnasium envs: centralized control of every arm with a flat action and observation."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from . import manual
from .base import RENDER_MODES, _ArmsEnvMixin, check_seed
from .core import INFO_COMBINE, PY_FOLDS, ArmsCore, make_config

_FOLDS = PY_FOLDS



class PlanarArmsEnv(_ArmsEnvMixin, gym.Env):
    metadata = {"render_modes": RENDER_MODES, "render_fps": 100.0}

    def __init__(self, **kwargs):
        self._config = make_config(**kwargs)
        self._task = ArmsCore(self._config)
        self._set_metadata()
        self.observation_space = self._task.state_space
        nq = self._task.scene.nq
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(nq,), dtype=np.float32)

    @property
    def max_cycles(self) -> int:
        return self._task.max_cycles

    def observation_layout(self) -> list[tuple[str, int]]:
        """(name, length) blocks of the flat observation (the global state), in order."""
        return self._task.state_layout()

    def arm_observations(self) -> dict:
        """Each arm's own observation (the PettingZoo env's, ``observation_layout`` of
        ``planar_arms_v0``), by agent: what a parameter-sharing policy reads."""
        return {a: self._task.observe(i)[0].copy() for i, a in enumerate(self._task.agents)}

    def _combine(self, info: dict) -> dict:
        """``ArmsCore.combined_info`` of the one env, folded in Python over the per-arm values
        (the same folds, ``INFO_COMBINE``; cheaper than numpy on two numbers)."""
        task = self._task
        cols = task.arm_columns(info, 0)
        out = {key: _FOLDS[fold](cols[key]) for key, fold in INFO_COMBINE.items() if key in cols}
        for key in task.ENV_KEYS:
            if key in cols:
                out[key] = cols[key]
        clearance = cols["clearance"]
        out["closest_pair_index"] = cols["closest_pair_index"][clearance.index(min(clearance))]
        out["arms"] = dict(zip(task.agents, task.arm_infos(info, 0, cols)))
        return out

    def reset(self, *, seed=None, options=None):
        """Start an episode; ``seed`` (None or an int >= 0, numpy integers too) seeds the random
        task. ``options`` is not used."""
        super().reset(seed=check_seed(seed))
        info = self._task.reset([self.np_random])
        if self.render_mode == "human":
            self.render()
        return self._task.state()[0], self._combine(info)

    def step(self, action):
        task = self._task
        if not task._started[0] or task.done[0].all():
            raise RuntimeError("the episode has ended (or not begun); call reset() to start a new one")
        arr = np.asarray(action)
        nq = self.scene.nq
        if arr.shape != (nq,):
            raise ValueError(f"action must have shape ({nq},) (every arm's joints concatenated), got {arr.shape}")
        flat = np.concatenate([task.check_arm_action(i, arr[s]) for i, s in enumerate(self.scene.arm_slices)])
        rewards, terminated, truncated, info = task.step(flat[None])
        if self.render_mode == "human":
            self.render()
        trunc = bool(truncated[0].any())
        done = bool(task.done[0].all())
        return task.state()[0], float(rewards[0].sum()), done and not trunc, trunc, self._combine(info)


PlanarArmsEnv.__doc__ = """Planar multi-arm workspace with an APF shield, all arms under one policy.

    ``gym.make("apf_envs/PlanarArms-v0", **kwargs)``. The action is every arm's action
    concatenated, ``Box(-1, 1, (nq,), float32)``; the observation is the global state (see
    below; ``observation_layout()`` lists it). The reward is the sum over arms still running;
    ``terminated`` once every arm has terminated (an arm that succeeded holds its goal while
    the others go on), ``truncated`` after ``max_cycles``. ``info`` carries every per-arm key
    combined over arms (``cost``, ``shield_torque``: max; ``clearance``,
    ``exact_clearance``, ``certified_floor``, ``certificate``: min; ``success``,
    ``certificate_holds``: all; ``certificate_premises``: bitwise or;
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
